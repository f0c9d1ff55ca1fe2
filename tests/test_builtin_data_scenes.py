"""The built-in scenes that need the shared data directory: the conference room
(``conference``, ``conference-diffuse``, ``conference-diffuse-gi``) and the Stanford statues
in Grace Cathedral (``statues``, ``statues-diffuse``).

Every data test is skipped when the data directory (``coherent_lightcuts.data.data_dir()``)
is absent or lacks the scene's files. The counts are those of the files listed, with
checksums, in the data directory's SOURCES.md.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from coherent_lightcuts import color, data, load_scene, render
from coherent_lightcuts.visibility import Tracer

CONFERENCE_FILES = ["conference/conference.zip"]
STATUES_FILES = ["stanford/bunny/bun_zipper.ply", "stanford/dragon/dragon_vrip_res2.ply.gz",
                 "stanford/happy-buddha/buddha_100k.obj", "envmaps/grace/grace_latlong.exr"]

#: Triangles of the files as loaded (SOURCES.md): conference.obj; bunny, dragon, buddha.
CONFERENCE_TRIANGLES = 331_179
SCANS = {"bunny": 69_451, "dragon": 202_520, "buddha": 100_000}
LIGHT_TRIANGLES = 48  # 24 quads

#: File units -> metres of the conference room, and its ceiling (file units).
CONFERENCE_SCALE, CEILING_Y = 0.004, 650.292542


def _data_dir(files: list[str]) -> Path | None:
    folder = data.data_dir()
    return folder if folder is not None and all((folder / f).is_file() for f in files) else None


def _load(name: str, files: list[str]):
    folder = _data_dir(files)
    if folder is None:
        pytest.skip(f"no data directory with {', '.join(files)}")
    return load_scene(name, data_dir=folder)


# Loading the conference room takes a few seconds: once per variant and module.
@pytest.fixture(scope="module")
def conference():
    return _load("conference", CONFERENCE_FILES)


@pytest.fixture(scope="module")
def conference_diffuse():
    return _load("conference-diffuse", CONFERENCE_FILES)


@pytest.fixture(scope="module")
def conference_gi():
    return _load("conference-diffuse-gi", CONFERENCE_FILES)


@pytest.fixture(scope="module")
def statues():
    return _load("statues", STATUES_FILES)


@pytest.fixture(scope="module")
def statues_diffuse():
    return _load("statues-diffuse", STATUES_FILES)


CONFERENCES = ["conference", "conference_diffuse", "conference_gi"]
STATUES = ["statues", "statues_diffuse"]


def _face_materials(scene) -> list:
    """The material of each material index that some face uses."""
    return [scene.materials[i] for i in np.unique(scene.geometry.face_material)]


def _triangles(scene, material: str) -> np.ndarray:
    geo = scene.geometry
    index = [m.name for m in scene.materials].index(material)
    return geo.vertices[geo.faces[geo.face_material == index]]


# --------------------------------------------------------------------------- conference
@pytest.mark.data
@pytest.mark.parametrize("fixture", CONFERENCES)
def test_conference_polygons(fixture, request):
    scene = request.getfixturevalue(fixture)
    emitting = np.any(scene.geometry.face_emission > 0, axis=1)
    assert int(emitting.sum()) == LIGHT_TRIANGLES
    assert scene.polygons - LIGHT_TRIANGLES == CONFERENCE_TRIANGLES
    assert (scene.camera.width, scene.camera.height) == (640, 480)


@pytest.mark.data
@pytest.mark.parametrize("fixture", CONFERENCES)
def test_conference_is_in_metres(fixture, request):
    """Scale 0.004: ceiling 2.60 m above the floor, table top 0.72 m, chair seats 0.45 m."""
    scene = request.getfixturevalue(fixture)
    room = scene.geometry.vertices[scene.geometry.faces[~np.any(scene.geometry.face_emission > 0, axis=1)]]
    lo, hi = room.reshape(-1, 3).min(axis=0), room.reshape(-1, 3).max(axis=0)
    assert hi[1] == pytest.approx(CEILING_Y * CONFERENCE_SCALE, abs=1e-6)
    assert 2.55 < hi[1] - lo[1] < 2.65
    assert 10.0 < hi[0] - lo[0] < 11.0  # the room's long axis is x
    table = _triangles(scene, "mesh29_SG" if fixture == "conference" else "mesh29_SG (diffuse)")
    assert 0.70 < table[..., 1].max() < 0.76


@pytest.mark.data
@pytest.mark.parametrize("fixture", CONFERENCES)
def test_conference_lights_hang_below_the_ceiling_facing_down(fixture, request):
    scene = request.getfixturevalue(fixture)
    [light] = scene.area_lights
    tri = light.triangles
    assert tri.shape == (LIGHT_TRIANGLES, 3, 3)
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = cross / np.linalg.norm(cross, axis=1, keepdims=True)
    np.testing.assert_allclose(normals, np.tile([0.0, -1.0, 0.0], (len(tri), 1)), atol=1e-12)
    area = 0.5 * np.linalg.norm(cross, axis=1)
    assert area.sum() == pytest.approx(24 * 0.6 * 0.6, rel=1e-6)
    gap = CEILING_Y * CONFERENCE_SCALE - tri[..., 1]
    np.testing.assert_allclose(gap, 0.01, atol=2e-4)
    assert light.radiance.tolist() == [1000.0] * 3
    # Every luminaire lights the room: straight down from its centre, the first thing hit is
    # furniture or floor, not the inside of the closet at the -x end (or anything else
    # close below the ceiling).
    centres = tri.reshape(24, 6, 3).mean(axis=1)
    origins = centres - [0.0, 1e-3, 0.0]
    hits = Tracer(scene.geometry.vertices, scene.geometry.faces).intersect(
        origins, np.tile([0.0, -1.0, 0.0], (24, 1)))
    assert np.all(hits.face >= 0)
    assert np.all(hits.t > 1.5), hits.t


@pytest.mark.data
def test_conference_glossy_and_diffuse_materials(conference, conference_diffuse, conference_gi):
    assert any(m.glossy for m in _face_materials(conference))
    glossy = np.array([m.glossy for m in conference.materials])[conference.geometry.face_material]
    assert glossy.mean() > 0.9  # the MTL gives Ks >= 0.2 to all 35 materials
    for scene in (conference_diffuse, conference_gi):
        assert not any(m.glossy for m in scene.materials), [m.name for m in scene.materials if m.glossy]
        # diffuse_only keeps every face's diffuse albedo
        np.testing.assert_array_equal(scene.geometry.face_material.shape, conference.geometry.face_material.shape)
        albedo = np.array([m.diffuse for m in scene.materials])[scene.geometry.face_material]
        expected = np.array([m.diffuse for m in conference.materials])[conference.geometry.face_material]
        np.testing.assert_array_equal(albedo, expected)
        assert {m.name for m in _face_materials(scene)} >= {"mesh29_SG (diffuse)", "mesh9_SG (diffuse)"}


@pytest.mark.data
def test_conference_direct_vpls(conference, conference_diffuse):
    for scene in (conference, conference_diffuse):
        assert scene.render.indirect_vpls == 0
        vpls = scene.vpls()
        assert vpls.counts() == {"omni": 0, "oriented": 4000, "directional": 0, "indirect": 0}
        np.testing.assert_allclose(vpls.normal, np.tile([0.0, -1.0, 0.0], (4000, 1)), atol=1e-6)
        # power: N VPLs of I = L A / N
        np.testing.assert_allclose(vpls.intensity.astype(np.float64).sum(axis=0), 1000.0 * 24 * 0.36, rtol=1e-5)


@pytest.mark.data
def test_conference_gi_vpls(conference_gi):
    """31,000 VPLs as in the paper: 4000 direct, 27,000 traced (takes a few seconds)."""
    assert conference_gi.render.indirect_vpls == 27_000
    vpls = conference_gi.vpls()
    assert vpls.counts() == {"omni": 0, "oriented": 31_000, "directional": 0, "indirect": 27_000}
    assert len(vpls) == 31_000
    indirect = slice(4000, None)
    assert np.all(np.isfinite(vpls.intensity)) and np.all(vpls.intensity >= 0)
    lo, hi = conference_gi.bounds
    assert np.all((vpls.position[indirect] >= lo - 1e-3) & (vpls.position[indirect] <= hi + 1e-3))


# --------------------------------------------------------------------------- statues
@pytest.mark.data
@pytest.mark.parametrize("fixture", STATUES)
def test_statues_polygons_and_vpls(fixture, request):
    scene = request.getfixturevalue(fixture)
    assert scene.polygons == sum(SCANS.values()) + 2  # + the ground quad
    for name, count in SCANS.items():
        assert len(_triangles(scene, name)) == count
    assert len(_triangles(scene, "ground")) == 2
    assert scene.vpls().counts() == {"omni": 0, "oriented": 0, "directional": 4000, "indirect": 0}
    assert (scene.camera.width, scene.camera.height) == (640, 480)
    ground = [m.name for m in scene.materials].index("ground")
    geo = scene.geometry
    assert not geo.face_smooth[geo.face_material == ground].any()
    assert geo.face_smooth[geo.face_material != ground].all()  # the scans shade smooth


@pytest.mark.data
@pytest.mark.parametrize("fixture", STATUES)
def test_statues_stand_on_the_ground_side_by_side(fixture, request):
    scene = request.getfixturevalue(fixture)
    ground = _triangles(scene, "ground")
    np.testing.assert_array_equal(ground[..., 1], 0.0)
    ground_y = 0.0
    extents = []
    for name in SCANS:
        v = _triangles(scene, name).reshape(-1, 3)
        assert v[:, 1].min() == pytest.approx(ground_y, abs=1e-5), name
        height = v[:, 1].max() - v[:, 1].min()
        assert 0.3 < height < 0.5, (name, height)
        assert np.all(np.abs(v[:, [0, 2]]) < 5.0), name  # on the 10 m x 10 m ground
        extents.append((v[:, 0].min(), v[:, 0].max()))
    extents.sort()
    assert all(a[1] < b[0] for a, b in zip(extents, extents[1:]))  # apart along x


@pytest.mark.data
def test_statues_glossy_and_diffuse_materials(statues, statues_diffuse):
    glossy = {m.name for m in _face_materials(statues) if m.glossy}
    assert glossy == {"dragon", "buddha"}
    for m in statues.materials:
        if m.glossy:
            assert 0.3 <= m.specular.max() <= 0.5 and 50 <= m.exponent <= 200
    assert not any(m.glossy for m in statues_diffuse.materials)
    for a, b in zip(statues.materials, statues_diffuse.materials):
        assert a.name == b.name
        np.testing.assert_array_equal(a.diffuse, b.diffuse)


@pytest.mark.data
@pytest.mark.parametrize("fixture", STATUES)
def test_statues_envmap_zenith_is_up(fixture, request):
    """In grace_latlong.exr row 0 is the cathedral floor and the last row its vault:
    rotate_deg = [90, -20, 0] sends them to world -y and +y, so most light comes from above."""
    [env] = request.getfixturevalue(fixture).envmaps
    h, w = env.radiance.shape[:2]
    assert (h, w) == (512, 1024) and env.layout == "pbrt"
    dirs, omega = env.texel_directions()
    first, last = dirs[:w].mean(axis=0), dirs[-w:].mean(axis=0)
    assert first[1] < -0.99 and last[1] > 0.99
    energy = color.luminance(env.radiance.reshape(-1, 3).astype(np.float64)) * omega
    assert energy[dirs[:, 1] > 0].sum() / energy.sum() > 0.75
    nave = dirs[300 * w + 710]  # the nave's far end: behind the statues, seen by the camera
    assert nave[2] < -0.95 and nave[1] > 0


# --------------------------------------------------------------------------- renders
@pytest.mark.data
@pytest.mark.parametrize("fixture", ["conference_diffuse", "statues_diffuse"])
def test_tiny_render(fixture, request):
    scene = request.getfixturevalue(fixture)
    result = render(scene, method="brute", width=16, height=12, workers=2)
    image = result.image
    assert image.shape == (12, 16, 3)
    assert np.all(np.isfinite(image)) and np.all(image >= 0)
    assert image.max() > 0
    # Most pixels lit (direct light only: the conference ceiling, above the lights, is black)
    assert np.mean(image.max(axis=2) > 0) > 0.7
    assert result.stats["shadow_rays"] > 0


# --------------------------------------------------------------------------- diffuse_only
# The scene-file key the diffuse variants use; needs no data.
def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "scene.toml"
    path.write_text(text, encoding="utf-8")
    return path


_DIFFUSE_ONLY_SCENE = """
[camera]
position = [0, 1, 3]
look_at = [0, 0.5, 0]
[materials.shiny]
diffuse = 0.4
specular = 0.5
exponent = 30
[materials.matte]
diffuse = 0.6
[[meshes]]
shape = "box"
min = [-0.5, 0, -0.5]
max = [0.5, 1, 0.5]
material = "shiny"
{flag}
[[meshes]]
shape = "quad"
corners = [[-2, 0, -2], [-2, 0, 2], [2, 0, 2], [2, 0, -2]]
material = "matte"
diffuse_only = true
[[lights]]
type = "point"
position = [0, 2, 0]
intensity = 1
"""


def test_diffuse_only_drops_the_specular_lobe(tmp_path):
    scene = load_scene(_write(tmp_path, _DIFFUSE_ONLY_SCENE.format(flag="diffuse_only = true")))
    used = {m.name: m for m in _face_materials(scene)}
    assert set(used) == {"shiny (diffuse)", "matte"}  # matte has no lobe to drop: kept as is
    np.testing.assert_array_equal(used["shiny (diffuse)"].diffuse, [0.4] * 3)
    assert not used["shiny (diffuse)"].glossy
    plain = load_scene(_write(tmp_path, _DIFFUSE_ONLY_SCENE.format(flag="")))
    assert {m.name for m in _face_materials(plain)} == {"shiny", "matte"}


def test_diffuse_only_must_be_a_boolean(tmp_path):
    from coherent_lightcuts import SceneError

    with pytest.raises(SceneError, match=r"meshes\[0\]\.diffuse_only.*true or false"):
        load_scene(_write(tmp_path, _DIFFUSE_ONLY_SCENE.format(flag='diffuse_only = "yes"')))
