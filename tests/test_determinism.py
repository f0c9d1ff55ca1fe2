"""Same scene, settings and seed: the same bytes, in-process, across worker processes and in
the EXR file; another seed: other VPLs and another image."""

from __future__ import annotations

import numpy as np
import pytest

from coherent_lightcuts import film
from coherent_lightcuts.render import render
from coherent_lightcuts.tiles import TILE
from coherent_lightcuts.scene import load_scene

WIDTH, HEIGHT = 40, 30  # two 32 x 32 tiles: enough to share between two workers
assert WIDTH > TILE["brute"]  # more than one tile, so that workers share the image

SCENE = """
[camera]
position = [0, -2.5, 2.5]
look_at = [0, 0, 0]
up = [0, 0, 1]
fov_deg = 50
width = 40
height = 30

[materials.white]
diffuse = 0.8

[materials.glossy]
diffuse = [0.3, 0.5, 0.2]
specular = 0.4
exponent = 30

[[meshes]]
shape = "quad"
corners = [[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0]]
material = "white"

[[meshes]]
shape = "sphere"
center = [0.3, 0.2, 0.4]
radius = 0.4
subdivisions = 2
material = "glossy"

[[lights]]
type = "area"
shape = "quad"
corners = [[-0.6, -0.6, 2], [-0.6, 0.6, 2], [0.6, 0.6, 2], [0.6, -0.6, 2]]
radiance = 3.0
vpls = 24

[[lights]]
type = "point"
position = [1.5, -1, 1]
intensity = 0.4
"""


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("determinism") / "scene.toml"
    path.write_text(SCENE)
    return path


def brute(path, **kwargs):
    """A render of a freshly loaded scene (no VPL cache shared between runs)."""
    settings = {"method": "brute", "width": WIDTH, "height": HEIGHT, "workers": 1, **kwargs}
    return render(load_scene(path), **settings)


def test_same_seed_same_image_bytes_in_process(scene_file):
    a, b = brute(scene_file, seed=5), brute(scene_file, seed=5)
    assert a.image.max() > 0
    assert a.image.tobytes() == b.image.tobytes()
    assert a.stats["shadow_rays"] == b.stats["shadow_rays"]


def test_same_scene_object_rendered_twice(scene_file):
    scene = load_scene(scene_file)
    a = render(scene, method="brute", width=WIDTH, height=HEIGHT, workers=1, seed=2)
    b = render(scene, method="brute", width=WIDTH, height=HEIGHT, workers=1, seed=2)
    assert a.image.tobytes() == b.image.tobytes()


def test_one_worker_and_two_workers_give_the_same_bytes(scene_file):
    one = brute(scene_file, seed=1, workers=1)
    two = brute(scene_file, seed=1, workers=2)
    assert two.stats["workers"] == 2  # more than one tile: the pool was really used
    assert one.image.tobytes() == two.image.tobytes()
    assert one.stats["shadow_rays"] == two.stats["shadow_rays"]


def test_other_seed_moves_the_area_light_vpls(scene_file):
    scene = load_scene(scene_file)
    a, b = scene.vpls(seed=0), scene.vpls(seed=1)
    assert len(a) == len(b) == 25
    oriented = a.kind == 1
    assert not np.allclose(a.position[oriented], b.position[oriented])
    # the point light is not sampled: it stays where it is, and the power is unchanged
    np.testing.assert_array_equal(a.position[~oriented], b.position[~oriented])
    np.testing.assert_allclose(a.intensity.sum(axis=0), b.intensity.sum(axis=0), rtol=1e-6)
    # and a fresh scene generates the same VPLs for the same seed
    again = load_scene(scene_file).vpls(seed=1)
    assert again.position.tobytes() == b.position.tobytes()


def test_other_seed_gives_another_image(scene_file):
    a, b = brute(scene_file, seed=0), brute(scene_file, seed=1)
    assert a.image.tobytes() != b.image.tobytes()
    # ... of the same scene: the two estimates agree on average
    np.testing.assert_allclose(a.image.mean(), b.image.mean(), rtol=0.1)


def test_seed_from_the_render_table_equals_the_seed_argument(scene_file, tmp_path):
    seeded = tmp_path / "seeded.toml"
    seeded.write_text(SCENE + "\n[render]\nseed = 4\n")
    from_file = render(load_scene(seeded), method="brute", width=WIDTH, height=HEIGHT, workers=1)
    from_argument = brute(scene_file, seed=4)
    assert from_file.stats["seed"] == 4
    assert from_file.image.tobytes() == from_argument.image.tobytes()


def test_exr_files_of_two_runs_are_identical(scene_file, tmp_path):
    film.write_exr(tmp_path / "a.exr", brute(scene_file, seed=3).image)
    film.write_exr(tmp_path / "b.exr", brute(scene_file, seed=3).image)
    assert (tmp_path / "a.exr").read_bytes() == (tmp_path / "b.exr").read_bytes()


def test_cli_exr_files_of_two_processes_are_identical(scene_file, tmp_path):
    """Separate interpreters (other hash seeds, other addresses), two workers: the same file."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    import coherent_lightcuts

    env = dict(os.environ)
    package_parent = str(Path(coherent_lightcuts.__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (package_parent, env.get("PYTHONPATH")) if p)
    for name, workers in (("a.exr", 1), ("b.exr", 2)):
        subprocess.run([sys.executable, "-m", "coherent_lightcuts.cli", "render", str(scene_file),
                        "--out", str(tmp_path / name), "--method", "brute", "--seed", "6", "--workers", str(workers),
                        "--quiet"],
                       env=env, check=True, capture_output=True, timeout=120)
    assert (tmp_path / "a.exr").read_bytes() == (tmp_path / "b.exr").read_bytes()
    film.write_exr(tmp_path / "c.exr", brute(scene_file, seed=6).image)
    assert (tmp_path / "a.exr").read_bytes() == (tmp_path / "c.exr").read_bytes()
