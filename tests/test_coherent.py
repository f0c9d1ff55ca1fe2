"""Coherent Lightcuts: the per-pixel Lightcuts criterion everywhere, against brute force.

A block's cut is shared, but each pixel's final cut must still meet the Lightcuts
criterion: every cluster left on it has an error bound at the pixel within T(L_p) unless the
cut reached max_cut (the pixel's own bound, or for a cluster it still reads from its block
the block's, which bounds it at every pixel of the block), and |L_coherent − L_brute| ≤ Σ
of those error bounds. The per-pixel bounds are recomputed here independently: the NumPy
twins of the bounds (``bounds.py``), the NumPy shading twin for the representatives, and
embree for their visibility; tests/oracle.py adds the least bound any method could give
(U*, from brute force per VPL).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from coherent_lightcuts import _core, color, data, load_scene, render
from coherent_lightcuts.cuts import CutSettings, _core_settings, _core_trees, coherent_lightcuts
from coherent_lightcuts.gather import camera_hits
from coherent_lightcuts.light_tree import build_light_trees
from coherent_lightcuts.reference import brute_force
from coherent_lightcuts.render import estimate_adaptation_luminance, material_arrays
from coherent_lightcuts.visibility import Tracer

#: Float slack: estimates are float32 products in a different order than the oracle's,
#: and the twins run in float64 (their agreement with the core: tests/test_bounds.py).
RELATIVE_SLACK = 1e-4


def _has_data() -> bool:
    d = data.data_dir()
    return d is not None and (d / "conference" / "conference.zip").exists()


DATA = ["conference", "conference-diffuse", "conference-diffuse-gi", "statues", "statues-diffuse"]
DATA_MARKS = [pytest.mark.data, pytest.mark.skipif(not _has_data(), reason="no data")]
SCENES = ["cornell-direct", "shirley6"] + [pytest.param(s, marks=DATA_MARKS) for s in DATA]


class Setup:
    """A small render's gather points, trees and settings, as the renderer builds them."""

    def __init__(self, name: str, width: int = 24, height: int = 18, scene=None):
        self.scene = (scene or load_scene(name)).with_resolution(width, height)
        self.width = width
        self.vpls = self.scene.vpls()
        geo = self.scene.geometry
        self.tracer = Tracer(geo.vertices, geo.faces)
        self.points, _ = camera_hits(self.scene, self.tracer)
        self.materials = material_arrays(self.scene)
        self.trees = build_light_trees(self.vpls, seed=0)
        la = estimate_adaptation_luminance(self.points, self.materials, self.vpls, self.tracer,
                                           self.scene.ray_offset, 0)
        self.settings = CutSettings(error=0.02, floor=0.002 * la, max_cut=1000, ray_offset=self.scene.ray_offset)

    def coherent(self, block: int, cubemaps: bool = False):
        return coherent_lightcuts(self.points, self.materials, self.vpls, self.trees, self.tracer, self.settings,
                                  self.width, block, return_cuts=True, cubemaps=cubemaps)

    def brute(self):
        return brute_force(self.points, self.materials, self.vpls, self.tracer, self.scene.ray_offset)[0]


def per_pixel_errors(s: Setup, remaining: dict) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel luminance error bound of each remaining cluster (k,) and its per-channel
    error bound (k, 3), from the twins: max(L̂, U − L̂) with U = M_ub·G_ub·I."""
    from oracle import twin_terms

    p = remaining["point"]
    upper, estimate = twin_terms(s.points, s.materials, s.vpls, s.trees, p, remaining["tree"], remaining["node"])
    rep = np.array([s.trees[k].rep[j] for k, j in zip(remaining["tree"], remaining["node"])], np.int64)
    # Visibility of each representative: the shadow ray the renderer traces (offset
    # origin, stopping ray_offset short of a positional VPL), all in one batch.
    offset = np.float32(s.scene.ray_offset)
    origin = s.points.position[p] + s.points.geo_normal[p] * offset
    target = s.vpls.position[rep]
    directional = s.vpls.kind[rep] == 2
    d = np.where(directional[:, None], target, target - origin).astype(np.float64)
    length = np.linalg.norm(d, axis=1)
    far = np.where(directional, np.inf, np.maximum(0.0, length - offset))
    occluded = s.tracer.occluded(origin, d / np.maximum(length, 1e-30)[:, None], far)
    estimate[occluded] = 0.0
    y_est, y_up = color.luminance(estimate), color.luminance(upper)
    return np.maximum(y_est, y_up - y_est), np.maximum(estimate, upper - estimate)


CRITERION_CASES = ([("cornell-direct", False), ("shirley6", False)]
                   + [pytest.param(s, False, marks=DATA_MARKS) for s in DATA]
                   + [pytest.param(s, True, marks=DATA_MARKS) for s in ("conference", "statues")])


@pytest.mark.parametrize("name, cubemaps", CRITERION_CASES)
def test_every_pixel_meets_the_lightcuts_criterion_with_per_pixel_bounds(name, cubemaps):
    s = Setup(name)
    radiance, per_point, counters = s.coherent(block=8, cubemaps=cubemaps)
    assert (counters["cubemaps_built"] > 0) == (cubemaps and s.materials["specular"].max() > 0)
    exact = s.brute()
    key, channel_error = per_pixel_errors(s, counters["remaining"])
    p = counters["remaining"]["point"]
    threshold = s.settings.error * np.maximum(color.luminance(radiance), 0) + s.settings.floor
    capped = per_point["cut_size"][p] >= s.settings.max_cut
    ok = (key <= threshold[p] * (1 + RELATIVE_SLACK) + 1e-30) | capped
    assert ok.all(), f"{int((~ok).sum())} clusters exceed their pixel's threshold, e.g. {key[~ok][:3]} > {threshold[p][~ok][:3]}"
    bound = np.zeros_like(radiance)
    np.add.at(bound, p, channel_error)
    diff = np.abs(radiance - exact)
    bad = diff > bound * (1 + RELATIVE_SLACK) + RELATIVE_SLACK * np.abs(exact) + 1e-30
    assert not bad.any(), f"{int(bad.any(axis=1).sum())} pixels farther from brute force than their bounds"
    assert counters["blocks_refined"] > 0, "no block ever shared a refinement: the test saw no coherence"


@pytest.mark.parametrize("name", ["cornell-direct", "shirley6"])
def test_coherent_image_is_within_the_threshold_of_lightcuts(name):
    scene = load_scene(name)
    size = dict(width=48, height=36, workers=1)
    lc = render(scene, method="lightcuts", **size)
    coh = render(scene, method="coherent", block=16, **size)
    y_lc, y_coh = color.luminance(lc.image), color.luminance(coh.image)
    # Both are within their bound sums of the exact image; each such sum is a few T.
    threshold = coh.stats["error"] * y_lc + coh.stats["floor_fraction"] * coh.stats["adaptation_luminance"]
    assert np.mean(np.abs(y_coh - y_lc) <= threshold + 1e-12) > 0.99
    assert coh.stats["cut_size_mean"] <= 1.1 * lc.stats["cut_size_mean"]


@pytest.mark.parametrize("name", ["cornell-direct", "shirley6"])
def test_block_1_is_exactly_lightcuts(name):
    scene = load_scene(name)
    size = dict(width=40, height=30, workers=1)
    lc = render(scene, method="lightcuts", **size)
    coh = render(scene, method="coherent", block=1, **size)
    assert coh.image.tobytes() == lc.image.tobytes()
    np.testing.assert_array_equal(coh.maps["cut_size"], lc.maps["cut_size"])


@pytest.mark.parametrize("vpls, max_cut, limit", [(1000, 40, 20), (1000, 101, 50), (40, 39, 19), (40, 40, None)])
def test_blocks_refine_for_all_their_points_up_to_half_of_a_cap_that_can_stop_them(vpls, max_cut, limit):
    """Where max_cut is below the VPLs, a block's cut stops at max_cut // 2 and its points go
    on by themselves; where no cap can stop a point (a cut of every VPL), blocks go on."""
    s = Setup("cornell-direct", 48, 36)
    s.vpls = s.vpls.subset(np.arange(vpls))
    s.trees = build_light_trees(s.vpls, seed=0)
    s.settings = dataclasses.replace(s.settings, max_cut=max_cut)
    built = s.coherent(16)[1]["built_before_split"].max()  # the largest cut a point left its blocks with
    if limit is None:
        assert max_cut // 2 < built <= max_cut
    else:
        assert built == limit


def _near_lights_scene(folder, seed: int):
    """A glossy floor under 120 point lights, a third of them 10 µm to 1 cm above it (whose
    bounds stay loose: a = 0.1% with max_cut 100 stops most pixels), and an area light."""
    rng = np.random.default_rng(seed)
    parts = ["[camera]\nposition = [0.0, 0.15, 3.0]\nlook_at = [0.0, 0.0, -1.0]\nup = [0.0, 1.0, 0.0]\n"
             "fov_deg = 60\nwidth = 64\nheight = 48\n",
             "[materials.gloss]\ndiffuse = [0.3, 0.2, 0.1]\nspecular = [0.5, 0.6, 0.7]\nexponent = 100\n",
             '[[meshes]]\nshape = "quad"\ncorners = [[-4, 0, -4], [-4, 0, 4], [4, 0, 4], [4, 0, -4]]\n'
             'material = "gloss"\n',
             '[[lights]]\ntype = "area"\nshape = "quad"\ncorners = [[-1, 1.9, -1], [1, 1.9, -1], [1, 1.9, 0.5], '
             '[-1, 1.9, 0.5]]\nradiance = 3\nvpls = 300\n']
    for i in range(120):
        p = rng.uniform([-3, 0.0005, -3.5], [3, 2.0, 2.5])
        if i % 3 == 0:
            p[1] = 10 ** rng.uniform(-5, -2)
        parts.append(f'[[lights]]\ntype = "point"\nposition = {p.tolist()}\n'
                     f'intensity = {rng.uniform(0.01, 1, 3).tolist()}\n')
    path = folder / f"near{seed}.toml"
    path.write_text("\n".join(parts))
    return load_scene(path)


@pytest.mark.parametrize("seed", range(4))
def test_pixels_the_cap_stops_are_about_as_accurate_as_lightcuts(tmp_path, seed):
    """A pixel max_cut stops meets no criterion, and its error is whatever its cut leaves. A
    block's refinements had spent the whole cut of such pixels on the block's largest errors:
    their p99 error against brute force was 1.3-4.3x Lightcuts' (0.8-1.3x now)."""
    scene = _near_lights_scene(tmp_path, seed)
    exact = color.luminance(render(scene, "brute", workers=1).image.astype(np.float64))
    p99 = {}
    for method in ("lightcuts", "coherent"):
        r = render(scene, method, workers=1, max_cut=100, error=0.001)
        assert r.stats["max_cut_pixels"] > 1000  # of 3,072
        seen = r.maps["cut_size"] > 0
        error = np.abs(color.luminance(r.image.astype(np.float64)) - exact)[seen] / exact[seen]
        p99[method] = np.percentile(error, 99)
    assert p99["coherent"] <= 1.6 * p99["lightcuts"]


def test_pixels_the_cap_stops_report_their_own_bounds(tmp_path):
    """Points max_cut stops after their blocks (most of them here) report their own bounds in
    both maps, as Lightcuts' do, not their block's (review 21b: 876 pixels counted as stopped
    above their threshold against Lightcuts' 873 on the same cuts): the oracle checks that no
    capped cut reads a cluster from its block and that their maps are the per-point twins'."""
    from oracle import Pipeline, check_cuts

    pipe = Pipeline.of(_near_lights_scene(tmp_path, 0), width=32, height=24, error=0.001, max_cut=100)
    for block in (16, 8):
        cuts = pipe.coherent(block)
        assert np.mean(cuts.per_point["cut_size"] >= 100) > 0.5
        check_cuts(pipe, cuts)


#: A glossy floor seen at grazing angles (n·v from 0.06 at the top row to 0.26 at the bottom)
#: and two point lights beyond it: one in the mirror direction of the top rows (intensity 1),
#: the other 23° above it (3, so most likely the representative).
GRAZING = """
[camera]
position = [0, -3, 0.5]
look_at = [0, 0, 0]
up = [0, 0, 1]
fov_deg = 12
width = 32
height = 32
[materials.gloss]
diffuse = 0.05
specular = 0.8
exponent = 60
[[meshes]]
shape = "quad"
corners = [[-10, -10, 0], [10, -10, 0], [10, 10, 0], [-10, 10, 0]]
material = "gloss"
[[lights]]
type = "point"
position = [0, 8.3, 0.18]
intensity = 1
[[lights]]
type = "point"
position = [0, 7.95, 1.34]
intensity = 3
"""


def test_a_blocks_glossy_bound_holds_at_its_most_grazing_view(tmp_path):
    """At a huge error the one 32×32 block stops at the root (its only cluster) and every
    point keeps it under the block's bound U_B, which its error_bound map then reads
    (max(L̂, U_B − L̂)). The oracle checks that against U* = I·max_j M_j·G_j, brute force per
    VPL: U_B must bound the glossy lobe's 1/(4 n·v) at the block's smallest n·v, not at some
    other point's (4× smaller here, where the light in the mirror direction dominates U*)."""
    from oracle import Pipeline, check_cuts

    path = tmp_path / "grazing.toml"
    path.write_text(GRAZING)
    pipe = Pipeline.of(load_scene(path), error=1e6)
    nv = np.einsum("ij,ij->i", pipe.points.normal.astype(np.float64), pipe.points.wo)
    assert len(pipe.points) == 32 * 32 and nv.max() > 4 * nv.min()
    cuts = pipe.coherent(32)
    assert np.all(cuts.per_point["cut_size"] == 1)  # the root, read from the block
    check_cuts(pipe, cuts)


def _halves_scene(tmp_path, seed: int = 5):
    """A glossy floor of two halves, Blinn exponents 2 and 1000, seen at grazing angles (as
    GRAZING), under 16 point lights scattered over the far half-space."""
    rng = np.random.default_rng(seed)
    text = GRAZING.split("[materials.gloss]")[0] + """
[materials.broad]
diffuse = 0.05
specular = 0.8
exponent = 2
[materials.sharp]
diffuse = 0.05
specular = 0.8
exponent = 1000
[[meshes]]
shape = "quad"
corners = [[-10, -10, 0], [0, -10, 0], [0, 10, 0], [-10, 10, 0]]
material = "broad"
[[meshes]]
shape = "quad"
corners = [[0, -10, 0], [10, -10, 0], [10, 10, 0], [0, 10, 0]]
material = "sharp"
"""
    for p in rng.uniform([-4, 1, 0.2], [4, 9, 6], size=(16, 3)):
        text += f'[[lights]]\ntype = "point"\nposition = {p.tolist()}\nintensity = {rng.uniform(0.2, 2):.3f}\n'
    path = tmp_path / "halves.toml"
    path.write_text(text)
    return load_scene(path)


@pytest.mark.parametrize("name, cubemaps", [("halves", False), ("halves", True), ("cornell-direct", False)])
def test_a_blocks_bound_holds_at_each_of_its_points(tmp_path, name, cubemaps):
    """U_B of every cluster, over the blocks of 2×2, 4×4, 8×8 and 32×32 pixels, at or above
    max_p Σ_{j∈C} M_j·G_j·I_j over the block's points: brute force per VPL. On a glossy floor
    of two Blinn exponents (2 and 1000), with and without cube maps (review 21a: mutants that
    bounded the top exponent's lobe only, or scaled the cube map's cells by 1/8 for 1/4,
    passed every test, as the maps read max(L̂, U_B − L̂), which the estimate often decides),
    and on cornell-direct, whose ceiling lies behind its light's VPLs (U_B had been negative
    there: the cone's cos(θ − γ) unclamped)."""
    from oracle import Pipeline

    pipe = (Pipeline.of(_halves_scene(tmp_path)) if name == "halves" else
            Pipeline.of(load_scene(name), width=16, height=12))
    col, row = pipe.pixel_xy()
    assert name != "halves" or len(np.unique(pipe.points.material)) == 2  # both halves seen
    tile = _core.coherent_tile(pipe.points.as_core(), col.astype(np.int32), row.astype(np.int32), pipe.materials,
                               pipe.vpls.as_core(), _core_trees(pipe.trees), block=32, min_points=10,
                               cubemaps=cubemaps, **_core_settings(pipe.settings()))
    order, lo, hi = pipe.leaf_ranges
    inner = np.flatnonzero(hi - lo > 1)
    # Each inner node's sum over its VPLs' range at every point: reduceat over [lo0, hi0, lo1,
    # hi1, ...], every other result (a zero row ends the last range).
    per_vpl = pipe.mg.astype(np.float64) * pipe.vpls.intensity.astype(np.float64)[None]  # (n, k, 3)
    padded = np.concatenate([per_vpl[:, order], np.zeros((len(col), 1, 3))], axis=1)
    below = np.add.reduceat(padded, np.stack([lo[inner], hi[inner]], axis=1).reshape(-1), axis=1)[:, ::2]
    glossy_lobes = 0
    for side in (2, 4, 8, 32):
        _, block_of = np.unique((row // side) * pipe.width + col // side, return_inverse=True)
        for b in range(block_of.max() + 1):
            pts = np.flatnonzero(block_of == b)
            if len(pts) < 2:
                continue
            exponents = np.unique(pipe.materials["exponent"][pipe.points.material[pts]])
            truth = below[pts].max(axis=0)  # (nodes, 3)
            upper = tile._block_uppers(pts.tolist(), inner.tolist()).astype(np.float64)
            low = np.flatnonzero(np.any(upper < truth * (1 - 1e-4) - 1e-30, axis=1))
            assert not len(low), (f"side {side}, block of {len(pts)} points, exponents {exponents}: node "
                                  f"{inner[low[0]]}: U_B {upper[low[0]]} below the largest contribution "
                                  f"{truth[low[0]]}")
            glossy_lobes += len(exponents) == 2
    assert name != "halves" or glossy_lobes > 0  # blocks that mix the exponents were checked


def test_a_plane_under_one_area_light_is_coherent_almost_everywhere(tmp_path):
    path = tmp_path / "plane.toml"
    path.write_text("""
[camera]
position = [0, 3, 0.01]
look_at = [0, 0, 0]
up = [0, 0, -1]
fov_deg = 60
width = 64
height = 64

[materials.grey]
diffuse = 0.5

[[meshes]]
shape = "quad"
corners = [[-20, 0, -20], [-20, 0, 20], [20, 0, 20], [20, 0, -20]]
material = "grey"

[[lights]]
type = "area"
shape = "quad"
corners = [[-0.5, 4, -0.5], [0.5, 4, -0.5], [0.5, 4, 0.5], [-0.5, 4, 0.5]]
radiance = 10
vpls = 1000
""")
    result = render(load_scene(path), method="coherent", block=16, workers=1)
    assert result.stats["table2_detected"][16] > 0.9


@pytest.mark.parametrize("name", SCENES)
def test_table2_shares_lie_in_0_1_and_fall_as_blocks_grow(name):
    result = render(load_scene(name), method="coherent", width=64, height=48, workers=1, optimal=True)
    for table in ("table2_detected", "table2_optimal"):
        shares = result.stats[table]
        values = [shares[s] for s in (2, 4, 8, 16)]
        assert all(0.0 <= v <= 1.0 for v in values), (table, values)
        assert values == sorted(values, reverse=True), (table, values)
    fig3 = result.maps["fig3_share"]
    assert fig3.min() >= 0 and fig3.max() <= 1
    # Fig. 1: one label per distinct Lightcuts cut; equal cuts have equal sizes.
    labels = result.maps["fig1_regions"]
    lc = render(load_scene(name), method="lightcuts", width=64, height=48, workers=1, optimal=True)
    np.testing.assert_array_equal(labels, lc.maps["fig1_regions"])
    for label in np.unique(labels[labels > 0])[:50]:
        assert len(np.unique(lc.maps["cut_size"][labels == label])) == 1


def test_optimal_share_of_a_uniform_block_is_one_and_of_no_common_refinement_is_the_roots():
    """The optimal share counts exactly the refinements common to a block (plus its roots)."""
    from coherent_lightcuts.coherence import optimal_shares

    cut = np.array([10, 10, 10, 10], np.int32)
    common = np.array([[10, 10, 10, 10]] * 4, np.int32)
    assert optimal_shares({"cut_size": cut, "common_refinements": common,
                           "cut_hash": np.zeros(4, np.uint64)}) == {16: 1.0, 8: 1.0, 4: 1.0, 2: 1.0}
    common = np.array([[1, 1, 1, 10]] * 4, np.int32)
    shares = optimal_shares({"cut_size": cut, "common_refinements": common, "cut_hash": np.arange(4, dtype=np.uint64)})
    assert shares[16] == pytest.approx(0.1) and shares[2] == 1.0


def test_coherent_is_deterministic_and_independent_of_workers():
    scene = load_scene("cornell-direct")
    a = render(scene, method="coherent", width=80, height=60, workers=1)
    b = render(scene, method="coherent", width=80, height=60, workers=2)
    assert a.image.tobytes() == b.image.tobytes()
    assert a.stats["table2_detected"] == b.stats["table2_detected"]


def test_cubemaps_only_when_asked_and_only_for_glossy_blocks():
    s = Setup("cornell-direct", 32, 24)
    assert s.coherent(block=8, cubemaps=True)[2]["cubemaps_built"] == 0  # the Cornell box is diffuse
    shiny = [m if m.name != "white" else type(m)(m.name, m.diffuse * 0.5, np.full(3, 0.4), 50.0)
             for m in s.scene.materials]
    s.scene.materials[:] = shiny
    s.materials = material_arrays(s.scene)
    assert render(s.scene, method="coherent", workers=1).stats["cubemaps_built"] == 0  # off in render()
    _, _, off = s.coherent(block=8)
    _, _, on = s.coherent(block=8, cubemaps=True)
    assert off["cubemaps_built"] == 0 and on["cubemaps_built"] > 0
    # Each cubemap counts its 216 cells; the cubemap can only tighten a block's glossy bound.
    assert on["bound_evals"] >= 216 * on["cubemaps_built"]


#: Random scenes (tests/random_scenes.py) and the settings each is cut with: (seed, a, block,
#: min_block). Seeds 32 and 146 are a review's: glossy blocks whose clusters their points
#: kept under the block's bound, with the points' own bounds above T (146: a directional
#: cluster, 10.8× T by the own bound) or the reported largest_error far above T (32: 7,052×,
#: under U_B where E, the points' own bounds' maximum, was the one within T).
RANDOM_CASES = [(32, 0.1, 4, 1), (146, 0.02, 16, 4)] + [(seed, a, block, min_block) for seed in range(10)
                                                        for a, block, min_block in ((0.02, 16, 4), (0.1, 4, 1))]


@pytest.mark.parametrize("seed, a, block, min_block", RANDOM_CASES)
def test_random_scenes_meet_the_criterion_by_the_oracle(tmp_path, seed, a, block, min_block):
    """Every final cut of both methods against brute force per VPL (tests/oracle.py): each
    cluster left within T under the least bound any method could give, and under the
    points' own bound twins wherever that bound is the one the point kept; the error bound
    against the true error; and the reported largest_error within T on every uncapped cut."""
    from oracle import Pipeline, check_cuts
    from random_scenes import random_scene

    path = tmp_path / f"random{seed}.toml"
    path.write_text(random_scene(seed))
    pipe = Pipeline.of(load_scene(path), width=32, height=24, error=a, max_cut=1000)
    check_cuts(pipe, pipe.lightcuts())
    check_cuts(pipe, pipe.coherent(block=block, min_block=min_block))
