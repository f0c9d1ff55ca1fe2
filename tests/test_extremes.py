"""Numerical stability at the extremes, and bad input (issue 6).

Every extreme is rendered with Lightcuts and Coherent Lightcuts and checked against brute
force over the same VPLs (the oracle), by what must hold at every pixel:

* the image is finite and non-negative (so is brute force's);
* |L − L_brute| ≤ the pixel's error bound (the sum over its final cut of max(L̂, U − L̂)),
  plus float slack;
* every cluster left on the cut has error ≤ the threshold, unless the cut reached max_cut;
* renders are deterministic (same bytes twice), where stated.

The bounds, thresholds and cuts are recomputed from the trees, the points and brute force
per VPL (``tests/oracle.py``), not read from the maps the renderer reports.

Where float32 is not enough. Positions, bounds and single contributions M·G·I are float32
(embree and the core); a pixel's estimate is not. The core accumulates L in double
(``PointState::L`` in cut.hpp, ``Block::L`` in block.hpp), brute force sums in double
(``accumulate_visible``) and the renderer keeps radiance in float64 until the image: a cut
changes L by subtracting a refined cluster's estimate and adding its children's, and with
intensities from 1e-20 to 1e20 in one scene a float32 running sum could keep up to ~6e-8 of
the largest estimate it held (a cluster whose representative is the 1e20 light) as error,
more than the whole value of a pixel that the dim lights light. In double that residue is
1e-16 of it (test_intensities_from_1e_minus20_to_1e20).

Memory of 10⁶ VPLs (test_a_million_vpls_fit_in_the_stated_memory): peak RSS of loading the
scene, building its light tree and rendering 4×3 pixels with Lightcuts and brute force is
bounded by MEMORY_BASE + MEMORY_PER_VPL·VPLs = 1.6 GB; measured 1.0 GB (Linux, Python
3.11: ~60 MB interpreter and libraries, 38 MB of VPLs, 122 MB of tree, the rest the build's
transient float64 arrays and candidate edges).
"""

from __future__ import annotations

import dataclasses
import functools
import gc
import json
import os
import re
import subprocess
import sys
import tomllib
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import coherent_lightcuts
from coherent_lightcuts import SceneError, _core, color, load_scene, render, tolerances
from coherent_lightcuts.gather import camera_hits
from coherent_lightcuts.light_tree import build_light_trees
from coherent_lightcuts.scene import Camera, RenderSettings
from coherent_lightcuts.visibility import Tracer
from coherent_lightcuts.vpl import DIRECTIONAL, OMNI, ORIENTED, VPLSet
from core_tiles import LUMINANCE, make_tile, run_tile
from oracle import Pipeline, check_cuts
from scene_text import load_toml

#: Float slack of the oracle: leaf estimates are (M·G)·I in float32 where brute force
#: computes (M·I)·G, and the image is float32 (as tests/test_lightcuts.py).
RELATIVE_SLACK = 1e-5

#: Fixed hypothesis settings: reproducible, no deadline, no example database.
FUZZ = settings(deadline=None, derandomize=True, database=None, max_examples=150,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

CUT_METHODS = ["lightcuts", "coherent"]


# ----------------------------------------------------------------------------- helpers
def camera(position=(0, -3, 2), look_at=(0, 0, 0), up=(0, 0, 1), width=16, height=12, fov=50) -> str:
    return (f"[camera]\nposition = {list(map(float, position))}\nlook_at = {list(map(float, look_at))}\n"
            f"up = {list(map(float, up))}\nfov_deg = {fov}\nwidth = {width}\nheight = {height}\n")


MATERIALS = """
[materials.white]
diffuse = 0.7
[materials.gloss]
diffuse = 0.1
specular = 0.7
exponent = 40
"""

#: A floor with a glossy box on it.
FLOOR = MATERIALS + """
[[meshes]]
shape = "quad"
corners = [[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0]]
material = "white"
[[meshes]]
shape = "box"
min = [-0.4, -0.4, 0]
max = [0.4, 0.4, 0.6]
material = "gloss"
"""

#: The same with the box moved off the centre (views from straight above see the floor at 0).
FLOOR_ASIDE = FLOOR.replace("min = [-0.4, -0.4, 0]", "min = [1.4, 1.4, 0]").replace("max = [0.4, 0.4, 0.6]",
                                                                                     "max = [1.8, 1.8, 0.6]")

#: Inside a 4 m box room with a glossy sphere.
ROOM = MATERIALS + """
[[meshes]]
shape = "box"
min = [-2, -2, -2]
max = [2, 2, 2]
material = "white"
[[meshes]]
shape = "sphere"
center = [0.9, 0.6, -1.4]
radius = 0.5
subdivisions = 2
material = "gloss"
"""
ROOM_CAMERA = camera((1.5, -1.8, 1.2), (0, 0, -0.5))


def point(position, intensity) -> str:
    return f'[[lights]]\ntype = "point"\nposition = {list(map(float, position))}\nintensity = {intensity!r}\n'


def area(corners, radiance=3.0, vpls=64) -> str:
    """A quad emitter; it faces (c1 − c0) × (c2 − c0)."""
    return (f'[[lights]]\ntype = "area"\nshape = "quad"\ncorners = {[list(map(float, c)) for c in corners]}\n'
            f"radiance = {radiance!r}\nvpls = {vpls}\n")


DOWN_LIGHT = area([[-0.5, -0.5, 2], [-0.5, 0.5, 2], [0.5, 0.5, 2], [0.5, -0.5, 2]])


def with_vpls(scene, vpls: VPLSet):
    """The scene lit by ``vpls`` instead of its lights: render() takes scene.vpls(seed), which
    comes from the scene's cache of derived data, keyed by (seed, indirect count); a copy
    starts with an empty cache."""
    copy = dataclasses.replace(scene)
    copy._derived.get("vpls", (scene.render.seed, scene.render.indirect_vpls), lambda: vpls)
    return copy


def assert_oracle(scene, method: str, result, brute, max_cut: int, **kwargs) -> None:
    """The invariants of the module docstring for one cut-method render, recomputed
    independently of the renderer's bounds and maps (``tests/oracle.py``): the same cuts are
    run directly on the engine, and render()'s image must be theirs bit for bit."""
    image, exact = result.image.astype(np.float64), brute.image.astype(np.float64)
    assert np.all(np.isfinite(exact)) and np.all(exact >= 0), "brute force is not finite and non-negative"
    assert np.all(np.isfinite(image)) and np.all(image >= 0), "the image is not finite and non-negative"
    settings_ = {k: kwargs[k] for k in ("width", "height", "seed", "error") if k in kwargs}
    pipe = Pipeline.of(scene, max_cut=max_cut, **settings_)
    assert result.stats["adaptation_luminance"] == pipe.adaptation_luminance
    cuts = pipe.lightcuts() if method == "lightcuts" else pipe.coherent(
        kwargs.get("block", scene.render.block), min_block=kwargs.get("min_block", scene.render.min_block))
    assert pipe.image(cuts.radiance).tobytes() == result.image.tobytes(), "render() is not the engine's cuts"
    np.testing.assert_array_equal(result.maps["cut_size"].reshape(-1)[pipe.points.pixel], cuts.per_point["cut_size"])
    check_cuts(pipe, cuts)
    np.testing.assert_allclose(brute.image, pipe.image(pipe.brute), rtol=1e-4, atol=1e-30,
                               err_msg="brute force is not the sum over the VPLs of M·G·V·I")


def oracle(scene, method: str, max_cut: int = 1000, **kwargs):
    """Render with ``method`` and brute force (same size and seed); check; return both."""
    kwargs.setdefault("workers", 1)
    result = render(scene, method, max_cut=max_cut, **kwargs)
    size = {k: kwargs[k] for k in ("width", "height", "workers", "seed") if k in kwargs}
    brute = render(scene, "brute", **size)
    assert_oracle(scene, method, result, brute, max_cut, **kwargs)
    return result, brute


# ----------------------------------------------------------------------------- geometry
@pytest.mark.parametrize("method", CUT_METHODS)
def test_vpls_on_and_within_1e_6_of_the_receiving_surface(tmp_path, method):
    """Point lights 1e-6 m and 1e-7 m above the floor and exactly on it, and an area light
    1e-6 m above the floor facing up (its VPLs graze every floor point: cos → 0)."""
    lights = (point((0.3, 0.2, 1e-6), 1.0) + point((-0.5, 0.7, 1e-7), 1.0) + point((0.9, -0.6, 0.0), 2.0)
              + point((1.0, 1.0, 1.5), 1.0)
              + area([[-1.5, -1.5, 1e-6], [-1.0, -1.5, 1e-6], [-1.0, -1.0, 1e-6], [-1.5, -1.0, 1e-6]]))
    scene = load_toml(tmp_path, camera(width=32, height=24) + FLOOR + lights)
    result, brute = oracle(scene, method)
    assert brute.image.max() > 0
    again = render(scene, method, workers=1)
    assert again.image.tobytes() == result.image.tobytes()  # deterministic
    # 1e-6 m above the floor over the gather point of the centre pixel (a 15×15 view from
    # above): L = ρ/π · I·h/d³ there (≈ 0.7/π · 1e12; the rest, lit by the area light, is
    # 1e-12 of it). The point is where embree's float u, v put the hit: ~1e-7 m off the axis
    # on some machines, which at h = 1e-6 m is 4% of L, so d is taken from it.
    scene = load_toml(tmp_path, camera((0, 0, 3), (0, 0, 0), up=(0, 1, 0), width=15, height=15) + FLOOR_ASIDE
                     + point((0, 0, 1e-6), 1.0) + area([[2.5, -0.5, 2], [2.5, 0.5, 2], [3.5, 0.5, 2], [3.5, -0.5, 2]]),
                     "above")
    result, brute = oracle(scene, method)
    points, _ = camera_hits(scene, scene.tracer())
    x = points.position[points.pixel == 7 * 15 + 7][0].astype(np.float64)
    to_light = np.array([0.0, 0.0, 1e-6]) - x
    distance = np.linalg.norm(to_light)
    assert np.hypot(x[0], x[1]) < 1e-6 and x[2] == 0.0  # under the light, on the floor
    np.testing.assert_allclose(result.image[7, 7], 0.7 / np.pi * to_light[2] / distance**3, rtol=1e-4)


@pytest.mark.parametrize("method", CUT_METHODS)
def test_receivers_inside_a_cluster_box(tmp_path, method):
    """Lights below and above the floor and just over it: the floor lies inside the root's
    box (d_min = 0, G_ub = ∞), so cuts refine until the boxes leave the receivers."""
    lights = "".join(point(p, 0.5) for p in [(-1.5, -1.5, -0.5), (1.5, 1.5, 1.2), (0.1, -1.0, 0.05),
                                               (-1, 1, 0.3), (1.5, -1.5, 0.01)])
    scene = load_toml(tmp_path, camera(width=24, height=18) + FLOOR + lights)
    tree = build_light_trees(scene.vpls())[0]
    assert tree.box_min[tree.root, 2] < 0 < tree.box_max[tree.root, 2]  # the floor z = 0 is inside
    oracle(scene, method)


@pytest.mark.parametrize("method", CUT_METHODS)
def test_coincident_vpls(tmp_path, method):
    """Zero-size boxes: point lights sharing a position, and 40 oriented VPLs in one place
    with one normal (a cluster with a zero-size box and a cone of half-angle 0)."""
    scene = load_toml(tmp_path, camera(width=24, height=18) + FLOOR + DOWN_LIGHT)
    oriented = VPLSet.make(ORIENTED, np.tile([0.3, -0.2, 1.5], (40, 1)), np.tile([0.0, 0.0, -1.0], (40, 1)),
                           np.linspace(0.01, 0.1, 120).reshape(40, 3))
    omni = VPLSet.make(OMNI, np.repeat([[0.5, -0.8, 1.0], [-0.7, 0.3, 0.9]], [6, 7], axis=0),
                       intensity=np.full((13, 3), 0.2))
    scene = with_vpls(scene, VPLSet.concatenate([omni, oriented]))
    trees = build_light_trees(scene.vpls())
    assert any(np.all(t.box_min[t.root] == t.box_max[t.root]) for t in trees)  # a zero-size root box
    oracle(scene, method)


@pytest.mark.parametrize("method", CUT_METHODS)
def test_all_vpls_on_one_plane(tmp_path, method):
    """A flat box axis: point lights all at z = 1, and all on the floor plane z = 0 (where
    they light the floor at cos = 0) — the plane holds receivers."""
    rng = np.random.default_rng(1)
    for z, name in ((1.0, "above"), (0.0, "in_the_floor")):
        lights = "".join(point((x, y, z), 0.3) for x, y in rng.uniform(-1.5, 1.5, (25, 2)))
        scene = load_toml(tmp_path, camera(width=24, height=18) + FLOOR + lights, name)
        tree = build_light_trees(scene.vpls())[0]
        assert tree.box_min[tree.root, 2] == tree.box_max[tree.root, 2] == z
        oracle(scene, method)


# ----------------------------------------------------------------------------- cones
def _quad_facing(axis: int, sign: int, offset: float = 1.2, half: float = 0.25):
    corners = []
    for a, b in [(-half, -half), (half, -half), (half, half), (-half, half)]:
        c = [0.0, 0.0, 0.0]
        c[axis], c[(axis + 1) % 3], c[(axis + 2) % 3] = sign * offset, a, b
        corners.append(c)
    return corners if sign > 0 else corners[::-1]


CONE_LIGHTS = {
    # name: (lights, the root cone's half-angle: "0°", "90°", "180°", or "axes": at least that
    # of the smallest cone holding the six axis directions, arccos(−1/√3) = 125.3°)
    "0 degrees (one quad)": (area([[-0.4, -0.4, 0.8], [-0.4, 0.4, 0.8], [0.4, 0.4, 0.8], [0.4, -0.4, 0.8]], vpls=60), "0°"),
    "90 degrees (back-to-back quads)": (
        area([[-0.4, -0.4, 0.8], [-0.4, 0.4, 0.8], [0.4, 0.4, 0.8], [0.4, -0.4, 0.8]], vpls=40)
        + area([[-0.4, -0.4, 0.8], [0.4, -0.4, 0.8], [0.4, 0.4, 0.8], [-0.4, 0.4, 0.8]], vpls=40), "90°"),
    "180 degrees (a sphere)": ('[[lights]]\ntype = "area"\nshape = "sphere"\ncenter = [-0.5, 0.2, 0.6]\n'
                               'radius = 0.3\nsubdivisions = 1\nradiance = 2\nvpls = 100\n', "180°"),
    "axes +-x, +-y, +-z (a box)": ('[[lights]]\ntype = "area"\nshape = "box"\nmin = [-0.3, -0.3, 0.5]\n'
                                  'max = [0.3, 0.3, 0.9]\nradiance = 2\nvpls = 100\n', "axes"),
    "axes +-x, +-y, +-z (six quads)": ("".join(area(_quad_facing(a, s), vpls=16) for a in range(3) for s in (1, -1)), "axes"),
}


@pytest.mark.parametrize("method", CUT_METHODS)
@pytest.mark.parametrize("name", CONE_LIGHTS)
def test_normal_cones_of_every_width_and_along_every_axis(tmp_path, name, method):
    lights, root_cos = CONE_LIGHTS[name]
    scene = load_toml(tmp_path, ROOM_CAMERA.replace("width = 16", "width = 24").replace("height = 12", "height = 18")
                     + ROOM + lights)
    vpls = scene.vpls()
    (tree,) = build_light_trees(vpls)
    cos = tree.cone_cos[tree.root]
    assert {"0°": cos > 1 - 1e-6, "90°": abs(cos) < 1e-5, "180°": cos < -0.99,
            "axes": cos <= -1 / np.sqrt(3) + 1e-6}[root_cos], cos
    if "axes" in name:  # every leaf normal lies exactly along a coordinate axis
        n = vpls.normal[vpls.kind == ORIENTED]
        assert np.all(np.sum(np.abs(n) == 1, axis=1) == 1) and len(np.unique(n, axis=0)) == 6
    oracle(scene, method)


# ----------------------------------------------------------------------------- materials
GRAZING = """
[materials.sharp]
specular = 0.9
exponent = 1e4
[materials.broad]
diffuse = 0.2
specular = 0.8
exponent = 1
[[meshes]]
shape = "quad"
corners = [[-20, -20, 0], [0, -20, 0], [0, 20, 0], [-20, 20, 0]]
material = "sharp"
[[meshes]]
shape = "quad"
corners = [[0, -20, 0], [20, -20, 0], [20, 20, 0], [0, 20, 0]]
material = "broad"
"""


@pytest.mark.parametrize("method", CUT_METHODS)
def test_grazing_views_of_glossy_surfaces_with_blinn_exponents_1_and_1e4(tmp_path, method):
    """A camera 2 cm above a glossy floor looking along it (n·v down to ~1e-3, below the
    clamp MIN_COS_VIEW), half Blinn e = 10⁴ (pure specular), half e = 1; a light facing the
    camera beyond the floor and two point lights near the floor's plane."""
    lights = (area([[-2, 8, 0.3], [2, 8, 0.3], [2, 8, 1.3], [-2, 8, 1.3]], vpls=100)
              + point((0, 12, 0.05), 5.0) + point((3, 3, 0.01), 0.2))
    scene = load_toml(tmp_path, camera((0, -3, 0.02), (0, 10, 0), fov=10, width=32, height=24) + GRAZING + lights)
    geo = scene.with_resolution(32, 24)
    points, _ = camera_hits(geo, Tracer(geo.geometry.vertices, geo.geometry.faces))
    floor = points.material < 2  # 0: e = 10⁴, 1: e = 1 (2: the emitter, seen beyond the floor)
    cos_view = np.einsum("ij,ij->i", points.normal, points.wo)[floor]
    assert cos_view.min() < tolerances.MIN_COS_VIEW and cos_view.max() < 0.1  # every view of the floor grazes
    assert set(np.unique(points.material[floor])) == {0, 1}  # both exponents are seen
    _, brute = oracle(scene, method, width=32, height=24)
    assert brute.image.max() > 0


# ----------------------------------------------------------------------------- intensities
@pytest.mark.parametrize("method", CUT_METHODS)
def test_intensities_from_1e_minus20_to_1e20(tmp_path, method):
    """Point lights of 1e-20, 1e-10, 1, 1e10 and 1e20 W/sr and an area light of radiance
    1e-15 in one scene: the pixels span ~30 orders of magnitude; every one is within its
    bound of brute force (the double accumulators of the module docstring)."""
    lights = (point((1, -1, 1), 1e-20) + point((-1, -1, 1), 1e-10) + point((0, 1, 1.2), 1.0)
              + point((1.3, 1.3, 0.8), 1e10) + point((-1.5, 1.0, 0.5), 1e20)
              + area([[-0.5, -0.5, 2], [-0.5, 0.5, 2], [0.5, 0.5, 2], [0.5, -0.5, 2]], radiance=1e-15, vpls=30))
    scene = load_toml(tmp_path, camera(width=24, height=18) + FLOOR + lights)
    _, brute = oracle(scene, method)
    lit = brute.image[brute.image > 0]
    assert lit.max() / lit.min() > 1e25


def test_lights_whose_summed_intensity_exceeds_float32_are_refused_by_the_cut_methods(tmp_path):
    """Two point lights of 2e38 W/sr each pass the reader's float32 check one by one, but a
    light tree's root holds their sum (float32): the cut methods name the scene and the sum
    (review 21b: inf in the tree, then a tile's ValueError), where brute force renders them."""
    scene = load_toml(tmp_path, camera(width=8, height=6) + FLOOR + point((1, -1, 1), 2e38) + point((-1, 1, 1), 2e38))
    assert np.isfinite(render(scene, "brute", workers=1).image).all()
    for method in CUT_METHODS:
        with pytest.raises(SceneError, match=r"omni VPLs' summed intensity reaches 4e\+38, beyond float32") as info:
            render(scene, method, workers=1)
        assert str(scene.path) in str(info.value)
    render(load_toml(tmp_path, camera(width=8, height=6) + FLOOR + point((1, -1, 1), 1.7e38)
                     + point((-1, 1, 1), 1.7e38)), "lightcuts", workers=1)  # 3.4e38: within float32


@pytest.mark.parametrize("light, culprit", [
    (area([[-2, -2, 2], [-2, 2, 2], [2, 2, 2], [2, -2, 2]], radiance=3e38, vpls=4),
     r"area light 0 \(radiance \[3e\+38, 3e\+38, 3e\+38\] W m\^-2 sr\^-1, 4 VPLs\)"),
])
def test_a_light_whose_vpls_exceed_float32_one_by_one_is_named(tmp_path, light, culprit):
    """Radiance 3e38 over 16 m² in 4 VPLs: each I = L·A/N = 1.2e39 (review 21c: NumPy's cast
    warning, then 'vpls.intensity: 4 rows are not finite' from the cut methods and a tile's
    error from brute force). Every method names the scene, the light and what to change."""
    scene = load_toml(tmp_path, camera(width=8, height=6) + FLOOR + light)
    for method in ["brute", *CUT_METHODS]:
        with pytest.raises(SceneError, match=rf"{culprit}: a VPL intensity of 1.2e\+39 is beyond float32's "
                                             rf"3.402823e\+38: lower its radiance or give it more VPLs") as info:
            render(scene, method, workers=1)
        assert str(scene.path) in str(info.value)


@pytest.mark.parametrize("method", CUT_METHODS)
@pytest.mark.parametrize("why", ["occluded", "facing away", "zero intensity"])
def test_a_scene_whose_pixels_are_all_black(tmp_path, method, why):
    """L = 0 everywhere, so the adaptation luminance and the threshold's floor are 0 and
    T = 0: a cut stops only once every cluster on it has a zero bound or it holds max_cut
    clusters. Facing away or of zero intensity, the roots' bounds are 0 already (cut = 1,
    the one tree's root); occluded (an emitter shut in a box), bounds cannot see shadows and
    cuts refine to leaves: up to all 40 VPLs, or max_cut = 16."""
    box = '[[meshes]]\nshape = "box"\nmin = [-1.2, -1.2, 1.0]\nmax = [-0.6, -0.6, 1.6]\nmaterial = "white"\n'
    lights = {
        "occluded": box + area([[-1, -1, 1.3], [-1, -0.8, 1.3], [-0.8, -0.8, 1.3], [-0.8, -1, 1.3]], vpls=40),
        "facing away": area([[-0.5, -0.5, 2], [0.5, -0.5, 2], [0.5, 0.5, 2], [-0.5, 0.5, 2]], vpls=40),
        "zero intensity": point((0, 0, 1), 0.0) + point((1, 0, 1), [0.0, 0.0, 0.0]),
    }[why]
    scene = load_toml(tmp_path, camera() + FLOOR + lights)
    for max_cut in (1000, 16):
        result, brute = oracle(scene, method, max_cut=max_cut)
        assert not result.image.any() and not brute.image.any()
        assert result.stats["adaptation_luminance"] == 0
        cut = result.maps["cut_size"][result.maps["cut_size"] > 0]
        if why == "occluded":
            assert cut.max() == min(40, max_cut) and cut.min() >= 1
            done = cut < max_cut
            assert np.all(result.maps["largest_error"][result.maps["cut_size"] > 0][done] == 0)
        else:
            assert np.all(cut == 1)


@pytest.mark.parametrize("method", CUT_METHODS)
def test_one_pixel_a_million_times_brighter_than_the_rest(tmp_path, method):
    """A point light 1 mm above the floor point seen by the centre pixel of a 15×15 image
    from straight above (E = I/h² = 2·10⁶ there, ~0.2 a pixel away) over a uniformly lit floor:
    the log-average adaptation luminance (the floor of the threshold) stays that of the
    other pixels, and every pixel meets the criterion."""
    lights = (point((0, 0, 1e-3), 2.0) + '[[lights]]\ntype = "directional"\ndirection = [0.2, 0.1, 1]\nirradiance = 1\n'
              + area([[2.5, -0.5, 2], [2.5, 0.5, 2], [3.5, 0.5, 2], [3.5, -0.5, 2]], radiance=0.3, vpls=30))
    scene = load_toml(tmp_path, camera((0, 0, 3), (0, 0, 0), up=(0, 1, 0), width=15, height=15) + FLOOR_ASIDE + lights)
    result, brute = oracle(scene, method)
    y = color.luminance(brute.image)
    assert np.unravel_index(np.argmax(y), y.shape) == (7, 7)
    assert y[7, 7] > 1e6 * np.median(y)
    la = result.stats["adaptation_luminance"]
    assert 0.1 * np.median(y) < la < 10 * np.median(y)


# ----------------------------------------------------------------------------- settings
@pytest.fixture(scope="module")
def cornell():
    return load_scene("cornell-direct")


@pytest.mark.parametrize("method", CUT_METHODS)
@pytest.mark.parametrize("error", [0.0, 0.5, 1.0, 3.0, 1e30])
def test_error_from_0_to_1_and_beyond(cornell, method, error):
    max_cut = 10**6 if error == 0 else 1000
    result, brute = oracle(cornell, method, error=error, max_cut=max_cut, width=12, height=9)
    cut = result.maps["cut_size"][result.maps["cut_size"] > 0]
    if error == 0:  # T = 0 (the floor is error/10 · L_a): brute force up to float rounding
        np.testing.assert_allclose(result.image, brute.image, rtol=1e-5, atol=1e-7)
    if error == 1e30:  # nothing needs refining: the cut is the tree's root
        assert np.all(cut == 1)


@pytest.mark.parametrize("method", CUT_METHODS)
@pytest.mark.parametrize("max_cut", [1, 2, 10**6])
def test_max_cut_1_and_1e6(tmp_path, method, max_cut):
    """Two trees (omni and oriented VPLs): with max_cut = 1 the cut is the two roots (a cut
    cannot be smaller than the number of trees); with 10⁶ no cut is capped."""
    scene = load_toml(tmp_path, camera() + FLOOR + DOWN_LIGHT + point((1, -1, 1), 0.5))
    result, _ = oracle(scene, method, max_cut=max_cut)
    cut = result.maps["cut_size"][result.maps["cut_size"] > 0]
    if max_cut <= 2:
        assert np.all(cut == 2)
    else:
        assert cut.max() < max_cut and result.stats["max_cut_pixels"] == 0


@pytest.mark.parametrize("block", [1, 2, 3, 5, 128, 1000, 2**31 - 1])
def test_block_sizes_including_larger_than_the_image(cornell, block):
    """Block 3 and 5 are not powers of two (quarters of side 2 and 3 cover 4 and 6 pixels);
    1000 and 2³¹ − 1 exceed the image (one block for the whole tile; 2³¹ − 1 used to wrap
    the int32 side of the split to a negative number and drop every point: a black image)."""
    result, _ = oracle(cornell, "coherent", block=block, width=21, height=13)
    assert result.stats["block"] == block
    assert np.sum(result.maps["cut_size"] > 0) == result.stats["gather_points"] > 0


@pytest.mark.parametrize("method", ["brute", *CUT_METHODS])
@pytest.mark.parametrize("width, height, block", [(1, 1, 16), (1, 9, 4), (17, 1, 4), (7, 5, 4), (33, 17, 16)])
def test_image_sizes_1x1_and_not_multiples_of_the_block(cornell, method, width, height, block):
    kwargs = {"block": block} if method == "coherent" else {}
    if method == "brute":
        a = render(cornell, "brute", width=width, height=height, workers=1)
        assert a.image.shape == (height, width, 3) and np.all(np.isfinite(a.image))
        return
    result, _ = oracle(cornell, method, width=width, height=height, **kwargs)
    assert result.image.shape == (height, width, 3)


@pytest.mark.parametrize("method", ["brute", *CUT_METHODS])
@pytest.mark.parametrize("optimal", [False, True])
def test_an_image_without_gather_points(tmp_path, method, optimal):
    """Every camera ray misses: the image is black and every statistic and map exists (the
    cut methods used to raise KeyError: 'built_before_split' / 'common_refinements')."""
    scene = load_toml(tmp_path, camera((0, -3, 2), (0, -6, 4)) + FLOOR + point((0, 0, 1), 1.0))
    result = render(scene, method, workers=1, optimal=optimal)
    assert not result.image.any() and result.stats["gather_points"] == 0
    assert result.stats["cut_size_mean"] == 0.0
    assert result.maps["cut_size"].shape == (12, 16) and not result.maps["cut_size"].any()
    if method == "coherent":
        assert result.stats["table2_detected"] == {16: 0.0, 8: 0.0, 4: 0.0, 2: 0.0}


@pytest.mark.parametrize("method", CUT_METHODS)
@pytest.mark.parametrize("light", ["point", "area"])
def test_a_single_vpl(tmp_path, method, light):
    """One VPL: a tree of one node, a leaf; the cut is it, exact, with a zero error bound."""
    lights = point((0.3, -0.2, 1.5), 2.0) if light == "point" else DOWN_LIGHT.replace("vpls = 64", "vpls = 1")
    scene = load_toml(tmp_path, camera() + FLOOR + lights)
    assert len(scene.vpls()) == 1
    result, brute = oracle(scene, method)
    hit = result.maps["cut_size"] > 0
    assert np.all(result.maps["cut_size"][hit] == 1) and not result.maps["error_bound"].any()
    np.testing.assert_allclose(result.image, brute.image, rtol=1e-6, atol=0)


def test_render_settings_outside_the_cores_range_are_value_errors(cornell):
    """The core takes max_cut, block and the image's sides as int32 and every integer setting as
    an integer (a width of 10**12 was a NumPy MemoryError naming no setting)."""
    for name, value in [("max_cut", 2**31), ("block", 2**31), ("block", 2**40), ("max_cut", 100.0),
                        ("width", 10**12), ("height", 65537), ("error", 1e39), ("floor_fraction", 1e300),
                        ("adaptation_luminance", 1e300), ("min_distance", 1e20),
                        ("block", 16.0), ("width", 16.0), ("seed", 1.0), ("workers", 1.0), ("error", 2**2000),
                        ("min_distance", -1.0), ("min_distance", float("inf")), ("min_block", 0),
                        ("min_block", 2**31), ("min_block", 4.0)]:
        with pytest.raises(ValueError, match=rf"^{name} must be "):
            render(cornell, "coherent", **{"workers": 1, "width": 4, "height": 3, name: value})
    render(cornell, "lightcuts", max_cut=2**31 - 1, width=4, height=3, workers=1, seed=2**70)  # the largest: fine


def test_a_floor_beyond_float32_is_a_value_error_naming_its_factors(cornell):
    """floor_fraction and L_a each within float32, their product not: the core said only
    "floor must be finite", from inside a tile."""
    with pytest.raises(ValueError, match=r"floor_fraction × adaptation_luminance = 1e\+20 × 1e\+20 exceeds float32"):
        render(cornell, "lightcuts", width=4, height=3, workers=1, floor_fraction=1e20, adaptation_luminance=1e20)


@pytest.mark.parametrize("field, value, message", [("width", 0, r"camera\.width must be an integer in \[1, 65536\]"),
                                                   ("width", 4.5, r"camera\.width must be an integer"),
                                                   ("fov_deg", float("nan"), r"camera\.fov_deg must be in \(0, 180\)"),
                                                   ("fov_deg", 180.0, r"camera\.fov_deg"),
                                                   ("position", np.array([0, np.nan, 0]), r"camera\.position must be"),
                                                   ("up", np.array([0.0, 0, 0]), r"camera\.up must not be zero or parallel")])
def test_a_camera_changed_in_code_is_checked_by_render(cornell, field, value, message):
    """A scene file's camera is checked as it loads; one changed by dataclasses.replace was
    not: width 0 rendered a (h, 0, 3) image, fov NaN a black one, width 4.5 a TypeError."""
    scene = dataclasses.replace(cornell, camera=dataclasses.replace(cornell.camera, **{field: value}))
    with pytest.raises(ValueError, match=message):
        render(scene, "lightcuts", workers=1)


@pytest.mark.parametrize("offset, usable", [(0.0, False), (9e-13, False), (1e-12, True)])
def test_a_camera_must_look_away_from_its_position(cornell, offset, usable):
    """The readers' rule for a direction (shapes.direction) holds for the viewing direction."""
    camera = dataclasses.replace(cornell.camera, position=np.zeros(3), look_at=np.array([0.0, 0.0, offset]))
    problem = camera.problem()
    assert problem is None if usable else problem == ("look_at", "must differ from position by at least 1e-12 m in some coordinate")


#: Cameras at the edges of the rules: (field, its value, the error's words or None: usable).
CAMERA_EDGES = [("fov_deg", 179.5, None), ("fov_deg", 1e-4, None), ("fov_deg", 180.0, "must be in (0, 180) degrees"),
                ("width", 65537, "must be an integer in [1, 65536]"),
                ("position", (0.0, -1e13, 2.0), "must lie within ±1e+12 m"),
                ("up", (1e-13, 3.0, -2.0), "must not be zero or parallel")]  # (along the view, camera())


@pytest.mark.parametrize("field, value, words", CAMERA_EDGES)
def test_scene_files_and_code_share_the_camera_rules(tmp_path, field, value, words):
    """One set of camera rules (Camera.problem): TOML's reader had its own, fov in
    [1e-3, 179] where a camera made in code got (0, 180); a position beyond ±1e12 m or an up
    1e-13 off the view passed in code. Each side is asked here: the file names its key."""
    fields = dict(position=(0, -3, 2), up=(0, 0, 1), width=16, fov=50)
    fields["fov" if field == "fov_deg" else field] = value
    text = camera(**fields) + FLOOR + point((0.0, 0.0, 1.5), 1.0)
    base = load_toml(tmp_path, camera() + FLOOR + point((0.0, 0.0, 1.5), 1.0), "base")
    changed = dataclasses.replace(base.camera, **{field: np.asarray(value) if isinstance(value, tuple) else value})
    if words is None:
        assert load_toml(tmp_path, text).camera.problem() is None
        render(dataclasses.replace(base, camera=dataclasses.replace(changed, width=4, height=3)), "brute", workers=1)
        return
    with pytest.raises(SceneError, match=rf"scene\.toml: scene\.camera\.{field}: {re.escape(words)}"):
        load_toml(tmp_path, text)
    with pytest.raises(ValueError, match=rf"^camera\.{field} {re.escape(words)}"):
        render(dataclasses.replace(base, camera=changed), "brute", workers=1)


@pytest.mark.parametrize("distance", [1e160, 1e300, 1.7e308])
def test_a_camera_looking_at_a_far_point_sees_what_it_sees_looking_at_a_near_one(tmp_path, distance):
    """Only the direction to look_at counts, and no rule bounds its distance. Beyond ~1e154 m
    the norm of position → look_at overflowed: the rays were NaN and the image black."""
    lights = FLOOR + point((0.0, 0.0, 1.5), 1.0)
    near = load_toml(tmp_path, camera(look_at=(0, 0, 0)) + lights, "near")  # from (0, -3, 2): along (0, 3, -2)
    far = load_toml(tmp_path, camera(look_at=(0, distance, -distance / 3 * 2)) + lights, "far")
    (o1, d1), (o2, d2) = near.camera.rays(), far.camera.rays()
    np.testing.assert_array_equal(o1, o2)
    np.testing.assert_allclose(d2, d1, rtol=0, atol=1e-15)
    lit = render(far, "brute", workers=1).image
    np.testing.assert_allclose(lit, render(near, "brute", workers=1).image, rtol=1e-6)
    assert lit.max() > 0


@pytest.mark.parametrize("scale", [1e-300, 1e200, 1.7e308])
def test_a_cameras_up_may_have_any_length(scale):
    """The rules take an up of any finite length; one beyond ~1e154 made NaN rays (its cross
    product with the view overflowed)."""
    cam = Camera(np.array([0.0, -3, 2]), np.zeros(3), np.array([0.0, 1, 1]), 50.0, 8, 6)
    scaled = dataclasses.replace(cam, up=cam.up * scale)
    assert scaled.problem() is None
    np.testing.assert_allclose(scaled.rays()[1], cam.rays()[1], rtol=0, atol=1e-15)


@pytest.mark.parametrize("name, value", [("error", -1), ("block", 16.0), ("max_cut", 0), ("min_block", 2**31),
                                         ("seed", -1), ("indirect_vpls", -5), ("indirect_vpls", 2.5),
                                         ("min_distance", float("nan"))])
def test_a_scenes_bad_render_settings_are_value_errors_as_keywords_are(cornell, name, value):
    """render() checks the settings it uses, not only its keywords: a bad RenderSettings used
    to fail in a tile (a RenderError, for block=16.0 wrapping pybind11's signature dump)."""
    scene = dataclasses.replace(cornell, render=RenderSettings(**{name: value}))
    with pytest.raises(ValueError, match=rf"^{name} must be .*, got {re.escape(repr(value))}$"):
        render(scene, "coherent", width=4, height=3, workers=1)
    if name == "block":  # a keyword overrides the scene's value, and is the one named when bad itself
        render(scene, "coherent", width=4, height=3, workers=1, block=8)
        with pytest.raises(ValueError, match=r"^block must be .*, got 0$"):
            render(scene, "coherent", width=4, height=3, workers=1, block=0)


def test_a_scene_that_is_not_a_scene_is_a_type_error():
    with pytest.raises(TypeError, match=r"^scene must be a Scene \(from load_scene\), got str 'cornell'$"):
        render("cornell")


# ----------------------------------------------------------------------------- 10^6 VPLs
MEMORY_BASE = 200e6  # bytes: interpreter, NumPy, SciPy, trimesh, embree, the scene
MEMORY_PER_VPL = 1400  # bytes: VPL 37, tree 122, the build's transient arrays ~800, slack

MILLION = """
import json, resource, sys
import numpy as np
from coherent_lightcuts import load_scene, render

def peak_bytes():
    # Linux: VmHWM, this process's own peak; ru_maxrss also counts the parent's at the
    # spawn (a test process of 1.8 GB made a fresh one report 1.8 GB).
    try:
        with open("/proc/self/status") as status:
            return next(int(line.split()[1]) * 1024 for line in status if line.startswith("VmHWM:"))
    except (OSError, StopIteration):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * (1 if sys.platform == "darwin" else 1024)

scene = load_scene(sys.argv[1])
lc = render(scene, "lightcuts", workers=1)
brute = render(scene, "brute", workers=1)
print(json.dumps({"vpls": len(scene.vpls()), "peak_bytes": peak_bytes(),
                  "lightcuts": lc.image.tolist(), "brute": brute.image.tolist(),
                  "bound": lc.maps["error_bound"].tolist(), "cut_size_mean": lc.stats["cut_size_mean"]}))
"""


def test_a_million_vpls_fit_in_the_stated_memory(tmp_path):
    """10⁶ oriented VPLs from one area light: tree build and a 4×3 render in a fresh
    interpreter (so that the peak RSS is this render's), within the bound of the module
    docstring, and the Lightcuts pixels within their bounds of brute force."""
    path = tmp_path / "million.toml"
    path.write_text(camera(width=4, height=3) + FLOOR + DOWN_LIGHT.replace("vpls = 64", "vpls = 1000000"))
    env = dict(os.environ)
    package_parent = str(Path(coherent_lightcuts.__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (package_parent, env.get("PYTHONPATH")) if p)
    run = subprocess.run([sys.executable, "-c", MILLION, str(path)], env=env, capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout)
    assert out["vpls"] == 10**6
    bound = MEMORY_BASE + MEMORY_PER_VPL * out["vpls"]
    assert out["peak_bytes"] < bound, f"peak RSS {out['peak_bytes'] / 1e9:.2f} GB > {bound / 1e9:.2f} GB"
    lc, exact, err = (np.array(out[k]) for k in ("lightcuts", "brute", "bound"))
    assert np.all(np.abs(lc - exact) <= err + RELATIVE_SLACK * np.maximum(lc, exact))
    assert out["cut_size_mean"] < 1000  # not brute force in disguise


# ----------------------------------------------------------------------------- scale
def scaled_scene(s: float) -> str:
    """ROOM lit by a box emitter, a point light and a directional light, every length times s.
    Radiance is scale-free (area lights: I = L·A/N ∝ s², G ∝ 1/s²); the point light's
    intensity goes with s² to match."""
    f = lambda v: [x * s for x in v]  # noqa: E731
    return f"""
[camera]
position = {f([1.5, -1.8, 1.2])}
look_at = {f([0, 0, -0.5])}
up = [0, 0, 1]
fov_deg = 50
width = 24
height = 18
{MATERIALS}
[[meshes]]
shape = "box"
min = {f([-2, -2, -2])}
max = {f([2, 2, 2])}
material = "white"
[[meshes]]
shape = "sphere"
center = {f([0.9, 0.6, -1.4])}
radius = {0.5 * s}
subdivisions = 5
material = "gloss"
[[meshes]]
shape = "box"
min = {f([-0.8, -0.5, -2])}
max = {f([-0.2, 0.3, -1.0])}
material = "gloss"
[[lights]]
type = "area"
shape = "box"
min = {f([-0.3, -0.3, 0.5])}
max = {f([0.3, 0.3, 0.9])}
radiance = 2
vpls = 60
[[lights]]
type = "point"
position = {f([1.2, 1.0, 0.3])}
intensity = {0.5 * s * s}
[[lights]]
type = "directional"
direction = [0.3, 0.2, 1]
irradiance = 0.5
"""


@pytest.fixture(scope="module")
def unit_renders(tmp_path_factory):
    path = tmp_path_factory.mktemp("scale") / "unit.toml"
    path.write_text(scaled_scene(1.0))
    scene = load_scene(path)
    return scene, {m: render(scene, m, workers=1) for m in ("brute", "lightcuts", "coherent")}


@pytest.mark.parametrize("s", [2.0**-10, 2.0**13, 2.0**-20, 1e-3, 1e4, 1e-8, 1e-9],
                         ids=["2^-10", "2^13", "2^-20", "1e-3", "1e4", "1e-8", "1e-9"])
def test_the_same_scene_scaled_gives_the_same_image(tmp_path, unit_renders, s):
    """A 4 m room scaled to 4 mm and 40 km (and to 4 µm), for all three methods: ray offsets
    and every tolerance are relative to the scene diagonal. By powers of two every float
    operation scales exactly: the same bytes. By 1e-3 and 1e4 the positions round otherwise:
    float tolerance, and a cut decision that flips stays within the two renders' bounds.
    At 2^-20 the sphere's 20480 triangles have cross products of ~3e-16 m²: an absolute
    floor of 1e-12 on their length (ZERO_LENGTH) used to shrink their normals, and the shading
    with them (pixels off by 0.24). At 1e-8 and below embree's float32 barycentrics of the
    camera's hits went wrong (review 21b): gather points off the surface by up to 0.1 of the
    scene."""
    base, expected = unit_renders
    path = tmp_path / "scaled.toml"
    path.write_text(scaled_scene(s))
    scene = load_scene(path)
    assert scene.ray_offset == pytest.approx(base.ray_offset * s, rel=1e-12)
    exact_scaling = float(np.log2(s)).is_integer()
    for method, a in expected.items():
        b = render(scene, method, workers=1)
        if exact_scaling:
            assert b.image.tobytes() == a.image.tobytes(), method
            continue
        slack = 1e-5 * np.maximum(a.image, b.image) + 1e-6
        if method != "brute":
            slack = slack + a.maps["error_bound"] + b.maps["error_bound"]
        bad = np.abs(a.image - b.image) > slack
        assert not bad.any(), f"{method}: {int(bad.any(axis=2).sum())} pixels differ at scale {s}"
        assert a.stats["cut_size_mean"] == pytest.approx(b.stats["cut_size_mean"], rel=0.01)


# ----------------------------------------------------------------------------- bad input: core
SCALARS = dict(error=0.02, floor=0.0, max_cut=100, min_cos_view=tolerances.MIN_COS_VIEW, min_distance2=0.0,
               ray_offset=1e-4)
make_tile = functools.partial(make_tile, defaults=SCALARS)


def core_setup(seed: int = 0, n: int = 12, k: int = 20):
    """Gather points over z = 0 (a diffuse and a glossy material), k VPLs of all three kinds
    above them, their trees, and pixel coordinates of a 4-wide image: core-layout dicts."""
    rng = np.random.default_rng(seed)
    f32 = lambda a: np.ascontiguousarray(a, np.float32)  # noqa: E731
    up = np.tile([0, 0, 1.0], (n, 1))
    points = {"position": f32(np.c_[rng.uniform(-1, 1, (n, 2)), np.zeros(n)]), "normal": f32(up),
              "geo_normal": f32(up), "wo": f32(np.tile([0, 0.6, 0.8], (n, 1))),
              "material": (np.arange(n) % 2).astype(np.int32)}
    materials = {"diffuse": f32([[0.5] * 3, [0.2] * 3]), "specular": f32([[0, 0, 0], [0.5] * 3]),
                 "exponent": f32([1, 50])}
    kind = (np.arange(k) % 3).astype(np.uint8)
    pos = np.c_[rng.uniform(-1, 1, (k, 2)), rng.uniform(0.5, 2, k)]
    pos[kind == DIRECTIONAL] /= np.linalg.norm(pos[kind == DIRECTIONAL], axis=1, keepdims=True)
    vpls = VPLSet.make(kind, pos, np.where((kind == ORIENTED)[:, None], [0, 0, -1.0], 0.0),
                       rng.uniform(0.1, 1, (k, 3)))
    trees = [t.as_core() for t in build_light_trees(vpls)]
    px, py = (np.arange(n) % 4).astype(np.int32), (np.arange(n) // 4).astype(np.int32)
    return points, materials, vpls.as_core(), trees, px, py


@pytest.mark.parametrize("engine", CUT_METHODS)
def test_tiles_keep_their_arrays_when_the_callers_dicts_change(engine):
    """The core keeps pointers into the arrays: replacing the entries of the dicts it was given
    (and collecting the old arrays) used to leave it reading freed memory (a segfault)."""
    expected = run_tile(make_tile(engine, *core_setup()))
    points, materials, vpls, trees, px, py = core_setup()  # the same, in arrays only these dicts hold
    tile = make_tile(engine, points, materials, vpls, trees, px, py)
    for group in (points, materials, vpls, *trees):
        for key in group:
            group[key] = None
    gc.collect()
    clutter = [np.full(1000, 1e30, np.float32) for _ in range(2000)]  # reuse the freed memory
    result = run_tile(tile)
    del clutter
    for key in ("radiance", "cut_size", "error_bound"):
        np.testing.assert_array_equal(result[key], expected[key])


@pytest.mark.parametrize("engine", CUT_METHODS)
@pytest.mark.parametrize("bad, message", [
    (1, r"trees\[0\] must be a dict of arrays, got int"),
    ("x", r"trees\[0\] must be a dict of arrays, got str"),
    (None, r"trees\[0\] must be a dict of arrays, got NoneType"),
    ([("left", 1)], r"trees\[0\] must be a dict of arrays, got list"),
])
def test_trees_that_are_not_dicts(engine, bad, message):
    points, materials, vpls, _, px, py = core_setup()
    with pytest.raises(ValueError, match=message):
        make_tile(engine, points, materials, vpls, [bad], px, py)


def _tree_with(field: str, node: int, value: int):
    points, materials, vpls, trees, px, py = core_setup()
    tree = {k: v.copy() for k, v in trees[0].items()}
    tree[field][node] = value
    return (points, materials, vpls, [tree, *trees[1:]], px, py), tree


@pytest.mark.parametrize("engine", CUT_METHODS)
@pytest.mark.parametrize("field, node, value, message", [
    ("left", -1, -1, r"trees\[0\]: node \d+ has invalid children"),  # root: one child missing
    ("right", -1, 10**6, r"trees\[0\]: node \d+ has invalid children"),
    ("left", -1, -2**31, r"trees\[0\]: node \d+ has invalid children"),
    ("left", 0, 0, r"trees\[0\]: node 0 has invalid children"),  # a leaf with a child
    ("right", -1, -5, r"trees\[0\]: node \d+ has invalid children"),
    ("rep", 2, 20, r"trees\[0\]: node 2 has representative 20 outside the VPLs"),
    ("rep", 2, -1, r"trees\[0\]: node 2 has representative -1 outside the VPLs"),
    ("rep", 2, 1, r"trees\[0\] mixes VPL kinds \(node 2\)"),  # VPL 1 is oriented, tree 0 omni
])
def test_trees_with_invalid_children_or_representatives(engine, field, node, value, message):
    setup, _ = _tree_with(field, node, value)  # node -1: the root (the last node)
    with pytest.raises(ValueError, match=message):
        make_tile(engine, *setup)


@pytest.mark.parametrize("engine", CUT_METHODS)
def test_a_child_shared_by_two_parents_is_a_value_error(engine):
    """Memory-safe, but not a tree (the VPLs below the shared child would count twice): it
    used to run; the layout check now gives every node but the root exactly one parent."""
    setup, tree = _tree_with("right", -1, 0)
    tree["left"][-1] = 0
    with pytest.raises(ValueError, match=r"trees\[0\]: node 0 has more than one parent"):
        make_tile(engine, *setup)


@pytest.mark.parametrize("engine", CUT_METHODS)
def test_advance_with_wrong_answers_is_a_value_error_and_the_tile_goes_on(engine):
    setup = core_setup()
    expected = run_tile(make_tile(engine, *setup))
    tile = make_tile(engine, *setup)
    rays = tile.begin()
    n = len(rays["tfar"])
    for bad, message in [(np.zeros(n + 1, bool), rf"occluded: expected bool \({n},\), got bool \({n + 1},\)"),
                         (np.zeros(max(n - 1, 0), bool), r"occluded: expected bool"),
                         (np.zeros(n, np.int32), r"occluded: expected bool .* got int32"),
                         (np.zeros(n, np.uint8), r"occluded: expected bool .* got uint8"),
                         (np.zeros((n, 1), bool), r"occluded: expected bool"),
                         (np.zeros(2 * n, bool)[::2], r"occluded must be C-contiguous"),
                         (np.zeros(n, bool).tolist(), r"occluded must be a NumPy array"),
                         (None, r"occluded must be a NumPy array")]:
        with pytest.raises((ValueError, TypeError), match=message):
            tile.advance(bad)
    while tile.active:  # the rejected answers changed nothing
        rays = tile.advance(np.zeros(len(rays["tfar"]), bool))
    result = tile.result()
    np.testing.assert_array_equal(result["radiance"], expected["radiance"])


@pytest.mark.parametrize("engine", CUT_METHODS)
def test_a_tile_answers_only_in_order(engine):
    """advance(), result() and the other results before begin(), and regions() of a tile that
    did not track its refinements, answered with zeros or the roots' counts."""
    tile = make_tile(engine, *core_setup())
    calls = {"advance": lambda: tile.advance(np.zeros(0, bool)), "result": tile.result}
    if engine == "coherent":
        calls["built_before_split"] = tile.built_before_split
    for name, call in calls.items():
        with pytest.raises(ValueError, match=r"call begin\(\)"):
            call()
            pytest.fail(name)
    run_tile(tile)
    if engine == "lightcuts":
        n = len(core_setup()[0]["material"])
        pixels = np.arange(n, dtype=np.int32)
        with pytest.raises(ValueError, match=r"made without track_refinements=True"):
            tile.regions(pixels, pixels, [2])
        tracked = make_tile(engine, *core_setup(), track_refinements=True)
        run_tile(tracked)
        with pytest.raises(ValueError, match=r"pixel_x and pixel_y must be >= 0"):
            tracked.regions(pixels - 1, pixels, [2])
        assert tracked.regions(pixels, pixels, [2])["common"].shape == (n, 1)
        for sides, error, words in [([2**31], ValueError, "sides must be <= 2147483647 (int32), got 2147483648"),
                                    ([0], ValueError, "sides must be >= 1, got 0"),
                                    ("16", TypeError, "sides must be a list of block sides, got str")]:
            with pytest.raises(error, match=f"^{re.escape(words)}$"):  # (pybind11 printed its signature)
                tracked.regions(pixels, pixels, sides)
        assert tracked.regions(pixels, pixels, (np.int64(4), 2))["common"].shape == (n, 2)


@pytest.mark.parametrize("engine", CUT_METHODS)
def test_begin_twice_starts_afresh(engine):
    """begin() again (mid-way or after the end) restarts every point: Lightcuts tiles used to
    add the tree roots a second time (doubled estimates and cut sizes)."""
    setup = core_setup()
    expected = run_tile(make_tile(engine, *setup))
    tile = make_tile(engine, *setup)
    tile.begin()
    tile.advance(np.zeros(len(tile.begin()["tfar"]), bool))
    again = run_tile(tile)
    np.testing.assert_array_equal(again["cut_size"], expected["cut_size"])
    np.testing.assert_array_equal(again["radiance"], expected["radiance"])
    np.testing.assert_array_equal(run_tile(tile)["radiance"], expected["radiance"])


@pytest.mark.parametrize("name", ["block", "min_points", "min_block"])
def test_the_cores_block_sizes_below_1_are_value_errors(name):
    points, materials, vpls, trees, px, py = core_setup()
    with pytest.raises(ValueError, match=rf"^{name} must be >= 1, got 0$"):
        make_tile("coherent", points, materials, vpls, trees, px, py, **{"block": 2, "min_points": 2, name: 0})


@pytest.mark.parametrize("block", [1, 2, 16, 2**31 - 1])
def test_several_points_in_one_pixel(block):
    """The renderer has one gather point a pixel, a direct caller of the core may not: a
    block of one pixel with several points used to split into itself forever (a stack
    overflow). It hands its points over to per-point Lightcuts instead."""
    points, materials, vpls, trees, px, py = core_setup()
    px, py = np.zeros_like(px), np.zeros_like(py)  # all twelve in pixel (0, 0)
    result = run_tile(make_tile("coherent", points, materials, vpls, trees, px, py, block=block),
                      lambda n: np.arange(n) % 3 == 0)
    assert np.all(np.isfinite(result["radiance"])) and np.all(result["radiance"] >= 0)
    assert np.all((result["largest_error"] <= result["threshold"] * (1 + 1e-6)) | (result["cut_size"] >= 100))


MUTATIONS = ("dtype", "shape", "layout", "list", "missing", "nan", "inf", "huge", "negative", "index")
GROUPS = ("points", "materials", "vpls", "trees", "pixel_x", "pixel_y", "luminance")


@functools.lru_cache(maxsize=None)
def _pristine(seed: int):
    return core_setup(seed)


def _mutable(seed: int, group: str, tree: int = 0):
    """The arguments of a valid tile, and the dict (or the dict of the lone arrays) that holds
    ``group``'s arrays, for a mutation in place."""
    points, materials, vpls, trees, px, py = _pristine(seed)
    copy = lambda d: {k: v.copy() for k, v in d.items()}  # noqa: E731
    points, materials, vpls, trees = copy(points), copy(materials), copy(vpls), [copy(t) for t in trees]
    arrays = {"pixel_x": px.copy(), "pixel_y": py.copy(), "luminance": LUMINANCE.copy()}
    holder = {"points": points, "materials": materials, "vpls": vpls, "trees": trees[tree % len(trees)]}.get(group)
    return (points, materials, vpls, trees, arrays), holder if holder is not None else arrays


def _mutate(target: dict, key: str, mutation: str, value, i: int) -> bool:
    """Breaks ``target[key]`` by ``mutation`` (element i, ``value`` for integer and "index"
    mutations); False if the mutation does not apply (nothing changed)."""
    a = target[key]
    if mutation == "dtype":
        target[key] = a.astype(np.float64 if a.dtype != np.float64 else np.float32)
    elif mutation == "shape":
        target[key] = a[:-1].copy() if i % 2 else np.concatenate([a, a[:1]])
    elif mutation == "layout":
        target[key] = np.asfortranarray(a) if a.ndim > 1 and a.shape[1] > 1 else np.repeat(a, 2)[::2]
    elif mutation == "list":
        target[key] = a.tolist()
    elif mutation == "missing":
        if key in ("pixel_x", "pixel_y", "luminance"):
            return False  # an argument, not a dict entry
        del target[key]
    elif a.size:
        a = target[key] = a.copy()
        flat = a.reshape(-1)
        i %= flat.size
        if np.issubdtype(a.dtype, np.floating):
            flat[i] = {"nan": np.nan, "inf": np.inf, "huge": 3e38, "negative": -1.0}.get(mutation, value)
        elif mutation in ("index", "huge", "negative"):
            flat[i] = np.array(value).astype(a.dtype)
        else:
            return False  # NaN or inf in an integer array
    return True


def _run_mutated(args, engine: str, block: int = 2, occlusion: float = 0.3, seed: int = 0):
    """Builds the tile (its exceptions propagate) and runs it to its end."""
    points, materials, vpls, trees, arrays = args
    tile = make_tile(engine, points, materials, vpls, trees, arrays["pixel_x"], arrays["pixel_y"], block=block,
                     luminance=arrays["luminance"])
    rng = np.random.default_rng(seed)
    result = run_tile(tile, lambda n: rng.random(n) < occlusion)
    tile.remaining(), tile.counters()
    return result


@FUZZ
@given(seed=st.integers(0, 3), group=st.sampled_from(GROUPS),
       mutation=st.sampled_from(MUTATIONS), which=st.integers(0, 40),
       value=st.sampled_from([-1, -2, 3, 7, 100, 2**31 - 1, -2**31]), engine=st.sampled_from(CUT_METHODS),
       block=st.sampled_from([1, 2, 3, 16, 2**31 - 1]), occlusion=st.sampled_from([0.0, 0.3, 1.0]))
def test_fuzz_the_core_entry_points(seed, group, mutation, which, value, engine, block, occlusion):
    """One array of a valid tile is broken (dtype, shape, layout, type, a missing key, a NaN,
    inf, a huge or negative value, an index out of range): either ValueError (TypeError for an
    argument of the wrong Python type) at construction, or the tile runs to its end — and
    with finite input its results are finite and non-negative. Never a crash. (Every group
    and mutation, each once: test_every_mutation_of_every_core_argument.)"""
    args, holder = _mutable(seed, group, which)
    key = sorted(holder)[which % len(holder)] if group not in ("pixel_x", "pixel_y", "luminance") else group
    _mutate(holder, key, mutation, value, which)
    try:
        result = _run_mutated(args, engine, block, occlusion, seed)
    except (ValueError, TypeError) as e:
        named = key if group not in ("pixel_x", "pixel_y", "luminance") else group
        assert isinstance(e, ValueError) or mutation == "list", e
        if isinstance(e, ValueError) and mutation not in ("index", "negative", "huge"):
            assert named in str(e) or "['" in str(e), e  # names the culprit (or its sibling of another length)
        return
    if mutation not in ("nan", "inf", "huge"):
        for name in ("radiance", "error_bound"):
            assert np.all(np.isfinite(result[name])) and np.all(result[name] >= 0), name


#: Float arrays the core checks for finite values, and those that must also be >= 0
#: (albedos, intensities and luminance weights: the bounds hold for such input only).
CHECKED_FINITE = {"points": {"position", "normal", "geo_normal", "wo"}, "materials": {"diffuse", "specular", "exponent"},
                  "vpls": {"position", "normal", "intensity"},
                  "trees": {"intensity", "box_min", "box_max", "cone_axis", "cone_cos"}, "luminance": {"luminance"}}
CHECKED_NON_NEGATIVE = {"materials": {"diffuse", "specular", "exponent"}, "vpls": {"intensity"},
                        "trees": {"intensity"}, "luminance": {"luminance"}}
INDEX_VALUES = (-1, -2, 3, 7, 100, 2**31 - 1, -2**31)


def _core_cases():
    """Every (group, key, mutation) of the core's arguments, integer ones with every value, for
    both engines (pixel coordinates: Coherent Lightcuts only)."""
    args, _ = _mutable(0, "points")
    points, materials, vpls, trees, arrays = args
    keys = {"points": sorted(points), "materials": sorted(materials), "vpls": sorted(vpls), "trees": sorted(trees[0]),
            "pixel_x": ["pixel_x"], "pixel_y": ["pixel_y"], "luminance": ["luminance"]}
    holders = {"points": points, "materials": materials, "vpls": vpls, "trees": trees[0], **arrays}
    for group, names in keys.items():
        for key in names:
            integer = np.issubdtype((holders[group] if group in arrays else holders[group][key]).dtype, np.integer)
            for mutation in MUTATIONS:
                if integer and mutation in ("nan", "inf", "huge", "negative"):
                    continue  # no such value in an integer array; "index" takes every value
                if mutation == "missing" and group in arrays:
                    continue
                for value in (INDEX_VALUES if integer and mutation == "index" else (7.0,)):
                    for engine in CUT_METHODS if group not in ("pixel_x", "pixel_y") else ["coherent"]:
                        yield pytest.param(group, key, mutation, value, engine,
                                           id=f"{engine}-{group}-{key}-{mutation}-{value}")


def _must_fail(group: str, key: str, mutation: str, value, node: int, count: int) -> bool:
    """Is the mutated input invalid (not merely unusual), so that a ValueError is owed?
    ``node``: the mutated element (the last: a tree's root); ``count``: VPLs."""
    if mutation in ("dtype", "shape", "layout", "list", "missing"):
        return True
    if mutation in ("nan", "inf"):
        return key in CHECKED_FINITE.get(group, ())
    if key == "cone_cos":  # a cosine: huge (3e38) and 7 are none
        return mutation in ("huge", "index")
    if mutation == "negative" or (mutation == "index" and isinstance(value, float)):
        return key in CHECKED_NON_NEGATIVE.get(group, ()) and (mutation == "negative" or value < 0)
    if mutation != "index":
        return False  # huge: finite
    v = int(value)
    if group == "points":  # material: two materials
        return not 0 <= v < 2
    if group in ("pixel_x", "pixel_y"):
        return v < 0
    if group == "vpls":  # kind, stored as uint8
        return np.array(v).astype(np.uint8) > 2
    if key in ("left", "right"):  # of the root: both children >= 0 and below it
        return not 0 <= v < node
    return key == "rep" and not 0 <= v < count


@pytest.mark.parametrize("group, key, mutation, value, engine", list(_core_cases()))
def test_every_mutation_of_every_core_argument(group, key, mutation, value, engine):
    """Each mutation of test_fuzz_the_core_entry_points on each array, at its last element (a
    tree's root): invalid input is a ValueError (TypeError for a list where the core takes an
    array) naming the argument; anything else runs to its end, and with finite values gives
    finite, non-negative results."""
    args, holder = _mutable(0, group)
    node, count = len(args[3][0]["left"]) - 1, len(args[2]["kind"])
    assert _mutate(holder, key, mutation, value, -1)
    if _must_fail(group, key, mutation, value, node, count):
        errors = (ValueError, TypeError) if mutation == "list" and group in ("pixel_x", "pixel_y", "luminance") \
            else ValueError
        with pytest.raises(errors) as info:
            _run_mutated(args, engine)
        if info.type is ValueError:
            message = str(info.value)
            assert key in message or group in message, message
        return
    try:
        result = _run_mutated(args, engine)
    except ValueError as e:  # unusual but not invalid: a VPL moved to a tree of another kind, say
        assert key in str(e) or group in str(e), e
        return
    if mutation not in ("nan", "inf", "huge"):
        for name in ("radiance", "error_bound"):
            assert np.all(np.isfinite(result[name])) and np.all(result[name] >= 0), name


# ----------------------------------------------------------------------------- bad input: scene files
def _toml(value) -> str:
    """A TOML value (inline tables and arrays), enough to write any fuzzed scene."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return "nan" if np.isnan(value) else ("inf" if value > 0 else "-inf") if np.isinf(value) else repr(value)
    if isinstance(value, (int, str)):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return "{" + ", ".join(f"{json.dumps(k)} = {_toml(v)}" for k, v in value.items()) + "}"


BASE_SCENE = tomllib.loads(camera(width=8, height=6) + MATERIALS + """
[[meshes]]
shape = "quad"
corners = [[-2.0, -2.0, 0.0], [2.0, -2.0, 0.0], [2.0, 2.0, 0.0], [-2.0, 2.0, 0.0]]
material = "white"
[[meshes]]
shape = "box"
min = [-0.4, -0.4, 0.0]
max = [0.4, 0.4, 0.6]
material = "gloss"
transform = { scale = 1.5, rotate_deg = [0.0, 0.0, 30.0], translate = [0.1, 0.0, 0.0] }
[[meshes]]
shape = "sphere"
center = [1.0, 1.0, 0.5]
radius = 0.3
subdivisions = 1
material = "gloss"
[[lights]]
type = "point"
position = [1.0, 1.0, 1.5]
intensity = [1.0, 2.0, 3.0]
[[lights]]
type = "area"
shape = "quad"
corners = [[-0.5, -0.5, 2.0], [-0.5, 0.5, 2.0], [0.5, 0.5, 2.0], [0.5, -0.5, 2.0]]
radiance = 3.0
vpls = 16
[[lights]]
type = "directional"
direction = [0.3, 0.2, 1.0]
irradiance = { wavelengths_nm = [400.0, 550.0, 700.0], values = [1.0, 1.0, 1.0] }
[render]
method = "lightcuts"
max_cut = 100
block = 8
""")

_NUMBERS = st.one_of(st.integers(-3, 3), st.sampled_from([0, -1, 2**31, 2**63 - 1, 10**30]),
                     st.floats(allow_nan=True, allow_infinity=True),
                     st.sampled_from([-0.0, 1e-320, 1e13, 1e30, 1e39, 1e300, 1.7e308]))
_SCALARS = st.one_of(_NUMBERS, st.booleans(),
                     st.sampled_from(["", "quad", "box", "sphere", "point", "area", "envmap", "white",
                                      "data:nothing.obj", "missing.obj", "pbrt"]))
_VALUES = st.recursive(_SCALARS, lambda inner: st.one_of(
    st.lists(inner, max_size=5),
    st.dictionaries(st.sampled_from(["shape", "corners", "min", "x", "wavelengths_nm", "values", "scale"]), inner,
                    max_size=3)), max_leaves=12)


def _paths(node, prefix=()):
    yield prefix
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for k, v in items:
        yield from _paths(v, prefix + (k,))


def _at(doc, path):
    for k in path:
        doc = doc[k]
    return doc


@st.composite
def mutated_scenes(draw):
    """The base scene with 1 to 3 mutations: a number made extreme, any value replaced by a
    random one (nested lists and tables included), a key deleted, an unknown or optional key
    added."""
    import copy

    doc = copy.deepcopy(BASE_SCENE)
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(doc) if p]
        op = draw(st.sampled_from(["number", "number", "replace", "replace", "delete", "add"]))
        if op == "number":
            numbers = [p for p in paths if isinstance(_at(doc, p), (int, float)) and not isinstance(_at(doc, p), bool)]
            path = draw(st.sampled_from(numbers))
            _at(doc, path[:-1])[path[-1]] = draw(_NUMBERS)
            continue
        path = draw(st.sampled_from(paths))
        parent = _at(doc, path[:-1])
        if op == "replace":
            parent[path[-1]] = draw(_VALUES)
        elif op == "delete":
            del parent[path[-1]]
        elif isinstance(parent, dict):
            parent[draw(st.sampled_from(["extra", "vpls", "member", "smooth", "fallback", "file"]))] = draw(_VALUES)
        else:
            parent.append(draw(_VALUES))
    return doc


@FUZZ
@given(doc=mutated_scenes())
def test_fuzz_the_scene_parser(tmp_path, doc):
    """A loaded scene or a SceneError, nothing else: no other exception, no NumPy warning
    (overflow in a camera of 1e212 m, a light at 1.7e308 m, a radiance beyond float32 and a
    spectrum holding a table were found this way). Loaded scenes generate their VPLs."""
    path = tmp_path / "fuzz.toml"
    path.write_text("\n".join(f"{json.dumps(k)} = {_toml(v)}" for k, v in doc.items()) + "\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            scene = load_scene(path)
        except SceneError:
            return
        if sum(scene.info()["vpls"][k] for k in ("omni", "oriented", "directional")) <= 10**4:
            assert len(scene.vpls()) > 0


@pytest.mark.parametrize("text, culprit, message", [
    ("camera.position", "camera.position", r"must lie within ±1e\+12 m"),
    ("lights[0].position", "lights[0].position", r"must lie within ±1e\+12 m"),
    ("meshes[0].corners", "meshes[0].shape", r"vertex \d+ lies outside ±1e\+12 m"),
    ("lights[0].intensity", "lights[0].intensity", r"must be <= 3.402823e\+38 \(float32\)"),
    ("lights[1].radiance", "lights[1].radiance", r"must be <= 3.402823e\+38 \(float32\)"),
    ("lights[1].vpls", "lights[1].vpls", r"must be <= 1073741824"),
    ("lights[2].irradiance", "lights[2].irradiance", r"wavelengths_nm and values must be lists of numbers"),
])
def test_scene_values_beyond_what_the_renderer_holds(tmp_path, text, culprit, message):
    doc = json.loads(json.dumps(BASE_SCENE))
    value = {"camera.position": [0.0, -3e12, 2.0], "lights[0].position": [1.0, 1.7e308, 1.5],
             "meshes[0].corners": [[-2.0, -2.0, 0.0], [2e13, -2.0, 0.0], [2.0, 2.0, 0.0], [-2.0, 2.0, 0.0]],
             "lights[0].intensity": 1e39, "lights[1].radiance": [1.0, 4e38, 1.0], "lights[1].vpls": 2**30 + 1,
             "lights[2].irradiance": {"wavelengths_nm": [400.0, 550.0, {"x": 1}], "values": [1.0, 1.0, 1.0]}}[text]
    table, key = text.rsplit(".", 1)
    owner = doc[table.split("[")[0]]
    if "[" in table:
        owner = owner[int(table.split("[")[1][:-1])]
    owner[key] = value
    path = tmp_path / "scene.toml"
    path.write_text("\n".join(f"{json.dumps(k)} = {_toml(v)}" for k, v in doc.items()) + "\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(SceneError, match=message) as info:
            load_scene(path)
    assert culprit in str(info.value) and str(path) in str(info.value)


def test_directions_and_up_vectors_of_any_length(tmp_path):
    """A directional light's direction and the camera's up are directions: 1e300 or 1e-300
    long they mean the same as 1 (their squares used to overflow or vanish)."""
    def directional(d, up):
        doc = json.loads(json.dumps(BASE_SCENE))
        doc["lights"][2]["direction"] = d
        doc["camera"]["up"] = up
        path = tmp_path / f"d{len(list(tmp_path.iterdir()))}.toml"
        path.write_text("\n".join(f"{json.dumps(k)} = {_toml(v)}" for k, v in doc.items()) + "\n")
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            return load_scene(path)

    unit = directional([0.3, 0.2, 1.0], [0.0, 0.0, 1.0])
    for scale in (1e300, 1e150, 1e13, 1e-6):
        s = directional([0.3 * scale, 0.2 * scale, scale], [0.0, 0.0, scale])
        np.testing.assert_allclose(s.directional_lights[0].direction, unit.directional_lights[0].direction, rtol=1e-15)
        for a, b in zip(s.camera.basis(), unit.camera.basis()):
            np.testing.assert_allclose(a, b, rtol=1e-15, atol=1e-15)



def test_vpls_beyond_the_machines_memory_are_refused_before_they_are_made(tmp_path):
    """A billion indirect VPLs passed every check (the limit is 2^30) and the out-of-memory
    killer ended the process without a word. The refusal is checked in a process whose address
    space is capped at 4 GiB, so that were the VPLs made again it fails (NumPy's MemoryError,
    not this one) rather than bring down the machine."""
    import resource
    import subprocess
    import sys

    from coherent_lightcuts.data import builtin_scenes_dir
    from coherent_lightcuts.scene import _physical_memory

    count = 2**30  # 800 GiB at BYTES_PER_VPL
    if not 0 < _physical_memory() < count * 800:
        pytest.skip("this machine's memory is unknown or holds 800 GiB")
    path = tmp_path / "many.toml"
    path.write_text(f'extends = "{builtin_scenes_dir() / "cornell-direct.toml"}"\n[render]\nindirect_vpls = {count}\n')

    def capped():
        resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))

    api = subprocess.run([sys.executable, "-c", f"import coherent_lightcuts as c; c.load_scene({str(path)!r}).vpls()"],
                         capture_output=True, text=True, preexec_fn=capped, timeout=300)
    assert api.returncode == 1 and re.search(r"MemoryError: 1,073,742,824 VPLs \(1,073,741,824 of them "
                                             r"indirect\) need about 800 GiB", api.stderr), api.stderr
    cli = subprocess.run([sys.executable, "-m", "coherent_lightcuts", "render", str(path), "--out",
                          str(tmp_path / "a.exr"), "--width", "4", "--height", "3", "--quiet"],
                         capture_output=True, text=True, preexec_fn=capped, timeout=300)
    assert cli.returncode == 2 and cli.stderr.count("\n") == 1 and "out of memory: 1,073,742,824 VPLs" in cli.stderr, \
        cli.stderr


def test_an_image_beyond_the_machines_memory_is_refused_before_the_render():
    """65536 × 65536 (each side within the limit) asked NumPy for 32 GiB of camera rays first.
    In a process capped at 4 GiB, as the VPLs' test above."""
    import resource
    import subprocess
    import sys

    from coherent_lightcuts.scene import _physical_memory

    if not 0 < _physical_memory() < 65536**2 * 150:
        pytest.skip("this machine's memory is unknown or holds 600 GiB")

    def capped():
        resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))

    code = ("import numpy as np, coherent_lightcuts as c\n"
            "c.render(c.load_scene('cornell-direct'), 'lightcuts', width=np.int16(30000), height=65536, workers=1)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, preexec_fn=capped, timeout=300)
    assert done.returncode == 1 and "MemoryError: 30000×65536 pixels need at least" in done.stderr, done.stderr


def _tree_mutations():
    """(name, mutate(tree, vpls), message): trees that pass the layout checks but break what
    the bounds rely on (a review found each accepted, the VPL of the first summed twice)."""
    def twice(t, v):  # a leaf not its parent's representative takes a VPL of another subtree
        left, right, rep = t["left"], t["right"], t["rep"]
        k = next(int(c) for p in range(len(left)) if left[p] >= 0 for c in (left[p], right[p])
                 if left[c] < 0 and rep[c] != rep[p])
        other = next(j for j in range(len(left)) if left[j] < 0 and rep[j] != rep[k])
        rep[k] = rep[other]
        t["box_min"][k], t["box_max"][k] = t["box_min"][other], t["box_max"][other]
        t["intensity"][k] = t["intensity"][other]

    def outside(t, v):
        t["box_min"][0] += 100.0
        t["box_max"][0] += 100.0

    def intensity(t, v):
        t["intensity"][0] *= 2.0

    def parent(t, v):
        t["box_max"][-1] = t["box_min"][-1]  # the root's box shrunk to its corner

    def cones(t, v):  # every internal cone along +z, of half-angle 0: the normals point down
        internal = t["left"] >= 0
        t["cone_axis"][internal] = [0, 0, 1]
        t["cone_cos"][internal] = 1.0

    def leaf_cone(t, v):
        t["cone_axis"][0] = [1, 0, 0]

    def root_sum(t, v):  # every cut stops at the root: a black image with a bound of 0 (review 18a)
        t["intensity"][-1] = 0.0

    def low_sum(t, v):  # an internal node a little below its children's sum
        t["intensity"][-1] *= np.float32(1 - 1e-5)

    return [(0, "twice", twice, r"is in two leaves"), (0, "outside", outside, r"box does not hold vpls\['position'\]"),
            (0, "intensity", intensity, r"intensity is not vpls\['intensity'\]"),
            (0, "parent", parent, r"box does not hold its child"),
            (1, "cones", cones, r"cone does not hold its child"),
            (1, "leaf cone", leaf_cone, r"cone does not hold vpls\['normal'\]"),
            (0, "root sum", root_sum, r"intensity is not the sum of its children's"),
            (2, "low sum", low_sum, r"intensity is not the sum of its children's")]


@pytest.mark.parametrize("index, name, mutate, message", _tree_mutations(), ids=[m[1] for m in _tree_mutations()])
@pytest.mark.parametrize("engine", CUT_METHODS)
def test_trees_whose_boxes_or_leaves_disagree_with_their_vpls_are_refused(engine, index, name, mutate, message):
    points, materials, vpls, trees, px, py = core_setup()
    assert trees[1]["cone_cos"].min() > -1  # trees[1]: the oriented VPLs'
    tree = {key: np.array(a) for key, a in trees[index].items()}
    mutate(tree, vpls)
    trees[index] = tree
    with pytest.raises(ValueError, match=rf"trees\[{index}\]: node \d+.*{message}"):
        make_tile(engine, points, materials, vpls, trees, px, py)


@pytest.mark.parametrize("engine", CUT_METHODS)
def test_a_vpl_in_two_trees_is_refused(engine):
    """Each tree's leaves were checked alone: a tree given twice summed its VPLs twice."""
    points, materials, vpls, trees, px, py = core_setup()
    with pytest.raises(ValueError, match=r"trees\[3\]: node \d+: the VPL vpls\[\d+\] is in two leaves"):
        make_tile(engine, points, materials, vpls, [*trees, trees[0]], px, py)


@pytest.mark.parametrize("name, value, error, words", [
    ("max_cut", 2**31, ValueError, "max_cut must be <= 2147483647 (int32), got 2147483648"),
    ("max_cut", 2**70, ValueError, "max_cut must be <= 2147483647 (int32), got 1180591620717411303424"),
    ("max_cut", -2**70, ValueError, "max_cut must be >= 1, got -1180591620717411303424"),
    ("max_cut", 1.5, TypeError, "max_cut must be an integer, got float 1.5"),
    ("max_cut", True, TypeError, "max_cut must be an integer, got bool True"),
    ("block", 2**31, ValueError, "block must be <= 2147483647 (int32), got 2147483648"),
    ("min_points", 0, ValueError, "min_points must be >= 1, got 0"),
    ("min_block", "4", TypeError, "min_block must be an integer, got str '4'"),
])
def test_the_cores_integer_arguments_are_checked_by_name(name, value, error, words):
    """pybind11's own conversion refused these with the whole signature, naming no argument
    (review 18a); NumPy integers are integers."""
    points, materials, vpls, trees, px, py = core_setup()
    engine = "lightcuts" if name == "max_cut" and isinstance(value, float) else "coherent"
    with pytest.raises(error, match=f"^{re.escape(words)}$"):
        make_tile(engine, points, materials, vpls, trees, px, py, **{name: value})
    run_tile(make_tile("lightcuts", points, materials, vpls, trees, max_cut=np.int64(5)))
    run_tile(make_tile("coherent", points, materials, vpls, trees, px, py, block=np.int32(2), min_block=np.uint8(1)))


@pytest.mark.parametrize("name, value, words", [
    ("error", "0.1", "error must be a number, got str '0.1'"),
    ("floor", None, "floor must be a number, got NoneType None"),
    ("ray_offset", True, "ray_offset must be a number, got bool True"),
    ("min_cos_view", np.array([0.01]), "min_cos_view must be a number, got ndarray"),
    ("error", np.True_, "error must be a number, got bool"),
    ("floor", 10**400, "floor is beyond float64, got int 1" + "0" * 56 + "..."),
    ("max_cut", np.array([8]), "max_cut must be an integer, got ndarray"),
    ("luminance", [0.2, 0.7, 0.1], "luminance must be a NumPy array"),
    ("pixel_x", [0] * 12, "pixel_x must be a NumPy array"),
])
def test_the_cores_other_arguments_are_checked_by_name(name, value, words):
    """pybind11 refused these with the whole signature and every array's repr (3–6 KB, naming
    no argument), NumPy's words for max_cut (review 20a). NumPy floats are numbers."""
    points, materials, vpls, trees, px, py = core_setup()
    if name == "pixel_x":
        px = value
    settings = {} if name == "pixel_x" else {name: value}
    with pytest.raises((TypeError, ValueError), match=f"^{re.escape(words)}"):
        make_tile("coherent", points, materials, vpls, trees, px, py, **settings)
    run_tile(make_tile("lightcuts", points, materials, vpls, trees, error=np.float32(0.02), floor=0))
    with pytest.raises(TypeError, match=r"^trees must be a list of dicts, got tuple$"):
        _core.forest(vpls, tuple(trees))
    with pytest.raises(TypeError, match=r"^points must be a dict of arrays, got list$"):
        make_tile("coherent", list(points), materials, vpls, trees, px, py)
    with pytest.raises(TypeError, match=r"^vpls must be a dict of arrays, got NoneType$"):
        _core.forest(None, trees)
    with pytest.raises(TypeError, match=r"^vpl_end must be an integer, got float 8\.0$"):
        _core.all_pairs(points, materials, vpls, 0, 8.0, 0.01, 0.0, 1e-5)


def test_a_groups_arrays_of_other_lengths_name_the_one_that_set_it():
    """The group's length is the first array's: a short first array blamed the second, with
    no word of the first (review 20a); a 0-d array printed an expected length of -1."""
    points, materials, vpls, trees, px, py = core_setup()
    short = {**points, "position": points["position"][:11].copy()}
    with pytest.raises(ValueError, match=re.escape("points['normal']: expected float32 (11, 3), got float32 (12, 3) "
                                                   "(as many rows as points['position'])")):
        make_tile("lightcuts", short, materials, vpls, trees)
    with pytest.raises(ValueError, match=re.escape("vpls['kind']: expected uint8 (n,), got uint8 ()")):
        make_tile("lightcuts", points, materials, {**vpls, "kind": np.array(0, np.uint8)}, trees)


@pytest.mark.parametrize("group, key, row, scale", [("points", "normal", 0, 2.0), ("points", "geo_normal", 3, 0.5),
                                                    ("points", "wo", 5, 1.001), ("vpls", "normal", 1, 0.5),
                                                    ("vpls", "position", 2, 1.1)])
def test_vectors_the_core_takes_as_unit_must_be(group, key, row, scale):
    """A normal of length 2 doubled the point's radiance, the bounds agreeing, with no word
    (review 20a): the shading takes normals, views, an oriented VPL's normal and a directional
    one's direction (its position) as unit vectors. Rows 1, 2 of the VPLs are oriented and
    directional; an omni VPL's normal and position are not directions."""
    points, materials, vpls, trees, px, py = core_setup()
    arrays = {"points": points, "vpls": vpls}
    arrays[group] = {**arrays[group], key: arrays[group][key].copy()}
    arrays[group][key][row] *= scale
    with pytest.raises(ValueError, match=rf"^{group}\['{key}'\]( \(.*\))?\[{row}\] has length [0-9.]+: must be a unit"):
        make_tile("lightcuts", arrays["points"], materials, arrays["vpls"], trees)
    loose = {**vpls, "position": vpls["position"].copy()}
    loose["position"][0] *= 3.0  # omni
    make_tile("lightcuts", points, materials, loose, [t.as_core() for t in build_light_trees(VPLSet(**loose))])


@pytest.mark.parametrize("engine", CUT_METHODS)
def test_luminance_weights_all_zero_are_refused(engine):
    """Every error bound is 0 under them: each cut stopped at its roots (review 18a)."""
    points, materials, vpls, trees, px, py = core_setup()
    with pytest.raises(ValueError, match=r"^luminance: at least one weight must be > 0"):
        make_tile(engine, points, materials, vpls, trees, px, py, luminance=np.zeros(3, np.float32))


@pytest.mark.parametrize("engine", CUT_METHODS)
def test_a_vpl_in_no_tree_is_refused(engine):
    """Trees without the directional VPLs' were accepted, and those VPLs left out of every
    cut: a third of the light missing, every pixel outside its error bound (review 18a)."""
    points, materials, vpls, trees, px, py = core_setup()
    first = int(np.flatnonzero(vpls["kind"] == DIRECTIONAL)[0])
    with pytest.raises(ValueError, match=rf"^trees: vpls\[{first}\] is in no tree$"):
        make_tile(engine, points, materials, vpls, trees[:2], px, py)
    with pytest.raises(ValueError, match=rf"^trees: vpls\[{first}\] is in no tree$"):
        _core.forest(vpls, trees[:2])


@pytest.mark.parametrize("change", ["none", "position", "normal", "intensity", "count"])
@pytest.mark.parametrize("engine", CUT_METHODS)
def test_a_forest_is_used_only_with_the_vpls_it_was_built_over(engine, change):
    """A Forest (the trees packed once a render) holds its own copy of the VPLs, which the
    tiles shade with: reused with other VPLs of the same count, it was accepted, and the
    image was of its VPLs, not of those the tile was given. A copy of the same VPLs is fine."""
    points, materials, vpls, trees, px, py = core_setup()
    forest = _core.forest(vpls, trees)
    other = {key: np.array(a) for key, a in vpls.items()}
    j = int(np.flatnonzero(other["kind"] == ORIENTED)[3])
    if change == "count":
        other = {key: a[:-1].copy() for key, a in other.items()}
    elif change != "none":
        other[change][j] = np.nextafter(other[change][j], np.float32(2.0))  # one float32 step
    if change == "none":
        got = run_tile(make_tile(engine, points, materials, other, forest, px, py))["radiance"]
        np.testing.assert_array_equal(got, run_tile(make_tile(engine, points, materials, vpls, trees, px, py))["radiance"])
        return
    message = (rf"a Forest of {len(vpls['kind'])} VPLs for tiles of {len(vpls['kind']) - 1}" if change == "count" else
               rf"a Forest built over other VPLs: vpls\[{j}\] is not the one it was built with")
    with pytest.raises(ValueError, match=rf"^trees: {message}"):
        make_tile(engine, points, materials, other, forest, px, py)


@pytest.mark.parametrize("name", ["optimal", "progress"])
@pytest.mark.parametrize("value", ["no", 1, 0.0])
def test_flags_must_be_bools(cornell, name, value):
    with pytest.raises(TypeError, match=rf"{name} must be True or False"):
        render(cornell, "coherent", width=4, height=3, workers=1, **{name: value})
