"""The tile engines of the C++ core (csrc/cut.cpp, csrc/block.cpp), driven through their
binding: invariants that a review of csrc/ found broken, each checked against an
independent computation (the NumPy twins of the bounds, hand-built trees, brute-force sums).
"""

from __future__ import annotations

import functools
import gc

import numpy as np
import pytest

from coherent_lightcuts import bounds, color, tolerances
from coherent_lightcuts.gather import GatherPoints
from coherent_lightcuts.light_tree import build_light_trees
from coherent_lightcuts.reference import unoccluded_contributions
from coherent_lightcuts.vpl import DIRECTIONAL, VPLSet
from core_tiles import f32, make_tile, run_tile

SCALARS = dict(error=0.02, floor=1e-3, max_cut=100, min_cos_view=tolerances.MIN_COS_VIEW, min_distance2=0.0,
               ray_offset=1e-4)
CUT_METHODS = ["lightcuts", "coherent"]
make_tile = functools.partial(make_tile, defaults=SCALARS)


def square(side: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates of a side x side square, row by row."""
    return ((np.arange(side * side) % side).astype(np.int32), (np.arange(side * side) // side).astype(np.int32))


# ----------------------------------------------------------------------------- block bounds
def test_grazing_glossy_block_bound_is_not_below_the_per_point_bound():
    """Light grazing a glossy surface from straight behind a grazing view: w + wo nearly
    cancels (here h = (8.5e-7, 0, 0..1e-7) before widening), so only the absolute widening
    kUnitSlack = 9.54e-7 of the half-vector box decides whether it may point along n. The
    block bounds widened by 8e-7 instead: their box missed the origin, the block bound of
    the glossy lobe was 0, the block finished at once with the root on every point's cut,
    and every pixel broke its own criterion (per-point bound 203 against T = 1e-3)."""
    n = 4
    normal = np.tile([-1.0, 0, 0], (n, 1))  # the view wo lies 9.5e-7 below the shading plane
    points = {"position": f32(np.zeros((n, 3))), "normal": f32(normal), "geo_normal": f32(normal),
              "wo": f32(np.tile([9.5e-7, 1, 0], (n, 1))), "material": np.zeros(n, np.int32)}
    materials = {"diffuse": f32([[0, 0, 0]]), "specular": f32([[0.5] * 3]), "exponent": f32([100])}
    directions = f32([[-1e-7, -1, 0], [-1e-7, -1, 1e-7]])  # toward the lights: 1e-7 above the surface
    vpls = VPLSet.make(np.full(2, DIRECTIONAL, np.uint8), directions, np.zeros((2, 3)), np.ones((2, 3)))
    trees = [t.as_core() for t in build_light_trees(vpls)]
    root = len(trees[0]["left"]) - 1
    # The per-point bound of the root, from the NumPy twin: every pixel must refine it.
    upper = bounds.material_bound(materials["diffuse"][0], materials["specular"][0], materials["exponent"][0],
                                  points["normal"][0], points["wo"][0], DIRECTIONAL, trees[0]["box_min"][root],
                                  trees[0]["box_max"][root], points["position"][0], tolerances.MIN_COS_VIEW)
    assert color.luminance(upper) / 2 > SCALARS["floor"]  # max(L^, U - L^) >= U / 2 > T, whatever L^ is
    px, py = square(2)
    for engine in CUT_METHODS:
        tile = make_tile(engine, points, materials, vpls.as_core(), trees, px, py)
        result = run_tile(tile)
        left = tile.remaining()
        assert len(left["node"]) == 0, (engine, left)  # the root was refined at every point
        np.testing.assert_array_equal(result["cut_size"], 2)


# ----------------------------------------------------------------------------- representatives
def lit_floor(n: int = 4):
    """n diffuse points on z = 0 facing up, in a 2 x 2 block, and 3 omni VPLs above them."""
    px, py = square(2)
    up = np.tile([0, 0, 1.0], (n, 1))
    points = {"position": f32(np.c_[0.3 * px, 0.3 * py, np.zeros(n)]), "normal": f32(up), "geo_normal": f32(up),
              "wo": f32(up), "material": np.zeros(n, np.int32)}
    materials = {"diffuse": f32([[0.5, 0.4, 0.3]]), "specular": f32([[0, 0, 0]]), "exponent": f32([1])}
    position = f32([[-0.5, 0.1, 1.0], [0.6, -0.2, 1.5], [0.2, 0.9, 0.8]])
    intensity = f32([[1, 2, 3], [3, 1, 1], [0.5, 0.5, 2]])
    vpls = {"kind": np.zeros(3, np.uint8), "position": position, "normal": f32(np.zeros((3, 3))),
            "intensity": intensity}
    # Brute force in float64: rho / pi * cos / d^2 * I summed over the VPLs (no occluders).
    d = position[None].astype(np.float64) - points["position"][:, None]
    dist2 = np.einsum("pkj,pkj->pk", d, d)
    cosine = d[..., 2] / np.sqrt(dist2)
    exact = (materials["diffuse"][0] / np.pi) * np.einsum("pk,kc->pc", cosine / dist2, intensity.astype(np.float64))
    return points, materials, vpls, px, py, exact


def hand_built_tree(rep: list[int], vpls: dict) -> dict:
    """Leaves 0, 1, 2 (VPLs 0, 1, 2); node 3 = (0, 1); root 4 = (3, 2); `rep` of nodes 3, 4."""
    position, intensity = vpls["position"], vpls["intensity"]
    below = [[0], [1], [2], [0, 1], [0, 1, 2]]
    return {"left": np.array([-1, -1, -1, 0, 3], np.int32), "right": np.array([-1, -1, -1, 1, 2], np.int32),
            "rep": np.array([0, 1, 2, *rep], np.int32),
            "intensity": f32([intensity[b].sum(axis=0) for b in below]),
            "box_min": f32([position[b].min(axis=0) for b in below]),
            "box_max": f32([position[b].max(axis=0) for b in below]),
            "cone_axis": f32(np.zeros((5, 3))), "cone_cos": f32(np.full(5, -1))}


@pytest.mark.parametrize("engine", CUT_METHODS)
@pytest.mark.parametrize("rep", [[0, 0], [1, 1], [1, 2], [0, 2]], ids=["left-left", "right-left", "right-right",
                                                                      "left-right"])
def test_either_child_may_share_the_representative(engine, rep):
    """Refined to its leaves (a = 0, no floor) the cut is the exact sum whichever child of
    each node shares its representative: a child that does not share it needs its own
    estimate, and one reusing the parent's would count the wrong VPL."""
    points, materials, vpls, px, py, exact = lit_floor()
    tile = make_tile(engine, points, materials, vpls, [hand_built_tree(rep, vpls)], px, py, error=0.0, floor=0.0)
    result = run_tile(tile)
    np.testing.assert_array_equal(result["cut_size"], 3)
    np.testing.assert_allclose(result["radiance"], exact, rtol=1e-5)
    if engine == "coherent":  # the block engine did the refining, not per-point Lightcuts
        assert tile.counters()["blocks_refined"] == 2 and tile.counters()["points_handed_off"] == 0


@pytest.mark.parametrize("engine", CUT_METHODS)
@pytest.mark.parametrize("rep, message", [
    ([0, 1], r"trees\[0\]: node 4 has representative 1, neither child's \(0, 2\)"),  # VPL 1 is below, not a child's
    ([2, 2], r"trees\[0\]: node 3 has representative 2, neither child's \(0, 1\)"),  # not below node 3 at all
])
def test_a_representative_neither_child_shares_is_a_value_error(engine, rep, message):
    """The block engine took the right child for the sharer whenever the left was not, and
    reused the parent's estimate for it: such a tree rendered a wrong image."""
    points, materials, vpls, px, py, _ = lit_floor()
    with pytest.raises(ValueError, match=message):
        make_tile(engine, points, materials, vpls, [hand_built_tree(rep, vpls)], px, py)


@pytest.mark.parametrize("engine", CUT_METHODS)
def test_a_vpl_in_two_leaves_below_one_node_is_a_value_error(engine):
    """Both children of node 3 represented by VPL 0 (leaves 0 and 1 both VPL 0): the cuts
    take the child that shares the parent's representative as the one whose estimate they
    reuse, and exactly one must."""
    points, materials, vpls, px, py, _ = lit_floor()
    tree = hand_built_tree([0, 0], vpls)
    tree["rep"][1] = 0
    with pytest.raises(ValueError, match=r"trees\[0\]: node 3: both children have representative 0"):
        make_tile(engine, points, materials, vpls, [tree], px, py)


@pytest.mark.parametrize("engine", CUT_METHODS)
@pytest.mark.parametrize("left, right, message", [
    ([-1, -1, 0, -1, 2], [-1, -1, 1, -1, 3], r"node 3 is a leaf after the internal node 2 \(leaves come first\)"),
    ([-1, -1, -1, 0, 0], [-1, -1, -1, 1, 2], r"node 0 has more than one parent"),
    ([-1, -1, -1, 0, 3], [-1, -1, -1, 1, 3], r"node 3 has more than one parent"),
    ([-1, -1, -1, 0, 1], [-1, -1, -1, 1, 0], r"node 1 has more than one parent"),
    ([-1, -1, -1, 0, 0], [-1, -1, -1, 2, 1], r"node 0 has more than one parent"),
    ([-1, -1, -1, -1, 0], [-1, -1, -1, -1, 1], r"node 2 has no parent \(the root is the last node"),
])
def test_tree_layouts_other_than_leaves_first_root_last_are_value_errors(engine, left, right, message):
    """Memory-safe before too (indices in range, children before parents), but not trees: a
    VPL below two parents counts twice, one below none never."""
    points, materials, vpls, px, py, _ = lit_floor()
    tree = hand_built_tree([0, 0], vpls)
    tree["left"], tree["right"] = np.array(left, np.int32), np.array(right, np.int32)
    for node in np.flatnonzero(tree["left"] >= 0):  # representatives valid for this layout
        tree["rep"][node] = tree["rep"][tree["left"][node]]
    with pytest.raises(ValueError, match=r"trees\[0\]: " + message):
        make_tile(engine, points, materials, vpls, [tree], px, py)


# ----------------------------------------------------------------------------- one thread a tile
def test_a_tile_that_failed_mid_wave_refuses_every_later_call():
    """An exception out of a wave (here the block engine's own check of its pixel coordinates
    in begin(), reached by changing them in place, which the tile's documentation rules out;
    a bad_alloc takes the same path) leaves the engine half-way through a wave, its rays and
    the binding's count of them out of step: the next advance() read answers past the end of
    its array. Every later call is now a RuntimeError that names the first failure. (The
    engines pack their own copy of the trees, points and materials: changing those in place
    changes nothing.)"""
    points, materials, vpls, px, py, _ = lit_floor()
    tree = hand_built_tree([0, 0], vpls)
    tile = make_tile("coherent", points, materials, vpls, [tree], px, py, error=0.0, floor=0.0)
    answers = np.zeros(4, bool)
    px[1] = -1  # read again by begin()
    with pytest.raises(ValueError, match=r"pixel_x and pixel_y must be >= 0 \(point 1\)"):
        tile.begin()
    calls = {"advance": lambda: tile.advance(answers), "begin": tile.begin, "result": tile.result,
             "remaining": tile.remaining, "counters": tile.counters, "active": lambda: tile.active,
             "built_before_split": tile.built_before_split}
    for name, call in calls.items():
        with pytest.raises(RuntimeError, match=r"unusable after an error in begin\(\): pixel_x and pixel_y"):
            call()
            pytest.fail(name)


@pytest.mark.parametrize("engine", CUT_METHODS)
def test_a_tile_reads_its_own_copy_of_the_points_and_materials(engine):
    """The block engine read its blocks' positions, normals, views and materials from the
    caller's arrays in begin() and at every split: an index changed in place after the tile
    was made (and checked) read outside the materials (a segfault at 10**6). Changed in place
    to other valid values, they now change nothing."""
    rng = np.random.default_rng(3)
    n, k, side = 256, 120, 16
    px, py = (np.arange(n) % side).astype(np.int32), (np.arange(n) // side).astype(np.int32)
    up = np.tile([0, 0, 1.0], (n, 1))

    def inputs():
        points = {"position": f32(np.c_[px / side, py / side, np.zeros(n)]), "normal": f32(up), "geo_normal": f32(up),
                  "wo": f32(np.tile([0.0, 0.6, 0.8], (n, 1))), "material": np.zeros(n, np.int32)}
        materials = {"diffuse": f32([[0.5, 0.4, 0.3], [0.9, 0.9, 0.9]]), "specular": f32([[0.2, 0.2, 0.2], [0, 0, 0]]),
                     "exponent": f32([40, 1])}
        return points, materials

    vpls = VPLSet.make(np.zeros(k, np.uint8), np.c_[rng.uniform(-1, 2, (k, 2)), rng.uniform(0.05, 1.0, k)],
                       intensity=rng.uniform(0.01, 0.1, (k, 3)))
    trees = [t.as_core() for t in build_light_trees(vpls)]
    results = []
    for change in (False, True):
        points, materials = inputs()
        tile = make_tile(engine, points, materials, vpls.as_core(), trees, px, py, block=16, min_points=2,
                         error=0.01, floor=0.0)
        if change:
            points["position"] += 5.0
            points["normal"] *= -1.0
            points["wo"][:] = [1.0, 0.0, 0.0]
            points["material"][:] = 1
            materials["diffuse"] *= 0.1
            materials["exponent"][:] = 3.0
        results.append(run_tile(tile))
    assert results[0].keys() == results[1].keys()
    for key in results[0]:
        np.testing.assert_array_equal(results[0][key], results[1][key], err_msg=key)


def busy_scene(n: int = 4096, k: int = 500, seed: int = 0, heights=(0.2, 1.0), exponent: float = 0,
               wo=(0, 0, 1), extent: float = 1.0):
    """(points, materials, vpls, trees, px, py) of busy_tile: n points on z = 0, a square of
    side `extent`, under k omni VPLs at `heights` (VPLs near the plane make blocks
    incoherent), seen from `wo`; `exponent` > 0: a Phong lobe of that exponent too."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    px, py = (np.arange(n) % side).astype(np.int32), (np.arange(n) // side).astype(np.int32)
    up = f32(np.tile([0, 0, 1.0], (n, 1)))
    view = f32(np.tile(np.asarray(wo, float) / np.linalg.norm(wo), (n, 1)))
    points = GatherPoints(np.arange(n, dtype=np.int64), f32(np.c_[extent * px / side, extent * py / side, np.zeros(n)]),
                          up, up, view, np.zeros(n, np.int32))
    materials = {"diffuse": f32([[0.5, 0.5, 0.5]]), "specular": f32([[0.3, 0.3, 0.3] if exponent else [0, 0, 0]]),
                 "exponent": f32([exponent or 1])}
    vpls = VPLSet.make(np.zeros(k, np.uint8), np.c_[rng.uniform(-1, 2, (k, 2)), rng.uniform(*heights, k)],
                       intensity=rng.uniform(0.01, 0.1, (k, 3)))
    return points, materials, vpls, build_light_trees(vpls), px, py


def busy_tile(engine: str, n: int = 4096, k: int = 500, seed: int = 0, heights=(0.2, 1.0), exponent: float = 0,
              wo=(0, 0, 1), extent: float = 1.0, **settings):
    """A tile big enough that its waves take milliseconds (busy_scene's), in blocks of 16."""
    points, materials, vpls, trees, px, py = busy_scene(n, k, seed, heights, exponent, wo, extent)
    return make_tile(engine, points.as_core(), materials, vpls.as_core(), [t.as_core() for t in trees], px, py,
                     block=16, **settings)


@pytest.mark.parametrize("engine", CUT_METHODS)
def test_a_tile_driven_by_two_threads_is_a_runtime_error(engine):
    """begin() and advance() release the GIL: while one thread is inside, any call from
    another thread used to run on the same engine at once (a data race). It is refused."""
    import threading

    expected = run_tile(busy_tile(engine))
    tile = busy_tile(engine)
    out = {}
    worker = threading.Thread(target=lambda: out.update(result=run_tile(tile)))
    refused = 0
    worker.start()
    while worker.is_alive():
        try:
            tile.active
        except RuntimeError as e:
            assert "tile is in use by another thread" in str(e)
            refused += 1
    worker.join()
    assert refused > 0
    for key in ("radiance", "cut_size"):  # the driving thread was not disturbed
        np.testing.assert_array_equal(out["result"][key], expected[key])


@pytest.mark.parametrize("min_distance2", [0.0, 0.04])
def test_the_bounds_in_sse_lanes_are_the_scalar_bounds_bit_for_bit(min_distance2):
    """A refinement's two children's entries (key and U) in SSE lanes (entries()), one at a
    time (entry(), the same lanes) and by the scalar bounds: the same floats, for every kind,
    points inside and around the clusters' boxes (where a glossy point's lobe bound is
    infinite, and U too unless the distance is clamped), tilted normals and views, zero
    channels of albedo, specular colour and intensity, glossy exponents from 1 to 1000 and a
    cluster of lights 1e-20 m across beside points as close to it."""
    rng = np.random.default_rng(3)
    tile, pairs, n = _bounds_tile(rng, min_distance2=min_distance2)
    checked = 0
    for i in range(n):
        for a, b in pairs:
            mgv = rng.uniform(0, 0.05, (2, 3)) * (rng.random() < 0.9)
            got = tile._entries_three_ways(i, int(a), int(b), mgv[0].tolist(), mgv[1].tolist())
            for key in ("keys", "uppers"):
                ways = got[key]
                assert ways[0].tobytes() == ways[2].tobytes() and ways[1].tobytes() == ways[2].tobytes(), (
                    f"point {i}, clusters {a} and {b}: {key} by entries(), entry() and the scalar bounds:\n{ways}")
            checked += 1
    assert checked > 1000


def test_the_coherence_tests_shortcuts_answer_as_the_bound_does():
    """needs() (Coherent's coherence test at one point) answers "own error bound above the
    threshold?" from the estimate, or for an occluded representative from its unoccluded
    estimate, before it evaluates the bound: its answers must be the bound's at thresholds
    around the bound, for every kind of cluster and leaf, visible or occluded, and the
    shortcuts must answer some of the occluded questions themselves."""
    rng = np.random.default_rng(4)
    tile, pairs, n = _bounds_tile(rng)
    nodes = np.unique(np.asarray(pairs).ravel())
    factors = [0.0, 0.01, 0.3, 0.6, 0.9, 1 - 1e-6, 1.0, 1 + 1e-6, 1.1, 2.0]
    shortcuts = checked = 0
    for i in range(0, n, 4):
        for node in nodes.tolist():
            occluded = rng.random() < 0.5
            mgv = [0.0, 0.0, 0.0] if occluded else rng.uniform(0, 0.05, 3).tolist()
            key = float(tile._entries_three_ways(i, node, node, mgv, mgv)["keys"][1][0])  # entry()
            for f in factors:
                threshold = float(np.float32(key * f))
                got = tile._needs(i, node, mgv, threshold)
                assert got["needs"] == (key > threshold), (
                    f"point {i}, node {node}, mgv {mgv}: own bound {key!r}, threshold {threshold!r}, "
                    f"needs() said {got['needs']}")
                shortcuts += occluded and not got["bound_evaluated"]
                checked += 1
    assert checked > 5000 and shortcuts > checked // 20, (checked, shortcuts)


@pytest.mark.parametrize("min_distance2, ray_offset", [(0.0, 1e-4), (0.04, 0.0)])
def test_a_blocks_shading_in_lanes_is_that_of_each_point(min_distance2, ray_offset):
    """A coherent block shades the refined cluster's representative at four points at a time
    (shade4: SSE lanes, from the receivers or, for diffuse points, from the block's rows of
    their fields, in eight AVX lanes in the x86-64-v3 build). M*G, the ray direction and tfar
    must be the floats that contribution() and shadow_ray() give point by point, for every
    kind of VPL, lit and unlit, behind an oriented VPL, inside the singularity clamp, for a point at the
    representative itself (no direction: unlit; with no ray offset, the ray's fallback
    direction), and for diffuse, glossy and mixed fours (exponents 1 to 1000, coloured and
    one-channel specular, views away from the normal)."""
    rng = np.random.default_rng(7)
    n, k = 64, 120
    normals = rng.normal(size=(n, 3)) + [0, 0, 1.0]
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    position = rng.uniform(-0.5, 1.5, (n, 3)) * [1, 1, 0.3]
    kind = np.repeat([0, 1, 2], k // 3).astype(np.uint8)
    lights = rng.uniform(0, 1, (k, 3))
    towards = rng.normal(size=(k, 3))  # oriented VPLs facing every way
    towards /= np.linalg.norm(towards, axis=1, keepdims=True)
    lights[kind == 2] = towards[kind == 2]
    vpls = VPLSet.make(kind, lights, normal=towards, intensity=rng.uniform(0.01, 0.1, (k, 3)))
    trees = build_light_trees(vpls)
    position[:8] = lights[[t.rep[-1] for t in trees] * 4][:8]  # at a root's representative
    materials = {"diffuse": f32([[0.5, 0.4, 0.3], [0.7, 0.0, 0.2], [0.3, 0.3, 0.3], [0.1, 0.2, 0.0],
                                 [0.0, 0.0, 0.0]]),
                 "specular": f32([[0, 0, 0], [0, 0, 0], [0.2, 0.2, 0.2], [0.0, 0.5, 0.0], [0.3, 0.2, 0.1]]),
                 "exponent": f32([1, 1, 20, 1000, 1])}
    # diffuse fours, then mixed ones (glossy every third point), then the last 16 glossy
    index = np.arange(n)
    material = np.where(index < 24, index % 2, 2 + index % 3)
    material[24:48] = np.where(index[24:48] % 3 == 0, 2 + index[24:48] % 2, 0)
    views = normals.copy()
    views[24:56] += rng.normal(scale=0.5, size=(32, 3))
    views /= np.linalg.norm(views, axis=1, keepdims=True)
    # the last 8 (glossy) straight below a root's representative along their normal, viewed
    # along it: the half vector is the normal, n.h rounds to either side of 1
    reps = lights[[t.rep[-1] for t in trees if kind[t.rep[-1]] != 2]][:1]
    position[56:] = reps - f32(normals[56:]) * rng.uniform(0.1, 0.5, (8, 1))
    points = {"position": f32(position), "normal": f32(normals), "geo_normal": f32(normals),
              "wo": f32(views), "material": material.astype(np.int32)}
    tile = make_tile("lightcuts", points, materials, vpls.as_core(), [t.as_core() for t in trees],
                     min_distance2=min_distance2, ray_offset=ray_offset)
    nodes = sum(len(t.left) for t in trees)
    lit = unlit = 0
    for first in range(0, n, 4):
        four = [first, first + 1, first + 2, first + 3]
        for node in range(nodes):
            got = tile._shade4_each_way(four, node)
            for name in ("mg", "dir", "tfar"):
                scalar = got[name][1]
                for way, lanes in zip(("in lanes", "from a block's rows", "from the rows in 8 lanes"),
                                      got[name][[0, 2, 3]]):
                    assert lanes.tobytes() == scalar.tobytes(), (
                        f"points {four}, node {node}: {name} {way}\n{lanes}\npoint by point\n{scalar}")
            lit += int((got["mg"][1].max(axis=1) > 0).sum())
            unlit += int((got["mg"][1].max(axis=1) == 0).sum())
    assert lit > 1000 and unlit > 1000, (lit, unlit)


def _bounds_tile(rng, **settings):
    """A per-point tile over every kind of light, and its trees' refinements (child pairs)."""
    n, k = 96, 120
    normals = rng.normal(size=(n, 3)) + [0, 0, 2.0]
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    views = normals + rng.normal(scale=0.5, size=(n, 3))
    views /= np.linalg.norm(views, axis=1, keepdims=True)
    position = rng.uniform(-0.5, 1.5, (n, 3)) * [1, 1, 0.3]
    position[:6] *= 1e-20  # near the origin, where tiny clusters' boxes need rescaling
    points = {"position": f32(position), "normal": f32(normals), "geo_normal": f32(normals),
              "wo": f32(views), "material": (np.arange(n) % 6).astype(np.int32)}
    materials = {"diffuse": f32([[0.5, 0.4, 0.3], [0.7, 0.0, 0.2], [0.3, 0.3, 0.3], [0.1, 0.2, 0.0],
                                 [0.0, 0.0, 0.0], [0.4, 0.4, 0.4]]),
                 "specular": f32([[0, 0, 0], [0, 0, 0], [0.2, 0.2, 0.2], [0.0, 0.5, 0.0], [0.3, 0.2, 0.1],
                                  [0.05, 0.05, 0.05]]),
                 "exponent": f32([1, 1, 20, 1000, 1, 150])}
    kind = np.repeat([0, 1, 2], k // 3).astype(np.uint8)
    lights = rng.uniform(0, 1, (k, 3))
    lights[:8] *= 1e-20  # a tiny cluster of omni lights at the origin
    towards = -rng.normal(size=(k, 3)) + [0, 0, -2.0]
    towards /= np.linalg.norm(towards, axis=1, keepdims=True)
    lights[kind == 2] = -towards[kind == 2]  # directional: the unit direction toward the light
    intensity = rng.uniform(0.01, 0.1, (k, 3))
    intensity[::7, 1] = 0.0
    vpls = VPLSet.make(kind, lights, normal=towards, intensity=intensity)
    trees = build_light_trees(vpls)
    tile = make_tile("lightcuts", points, materials, vpls.as_core(), [t.as_core() for t in trees], **settings)
    offset, pairs = 0, []
    for tree in trees:
        inner = np.flatnonzero(tree.left >= 0)
        pairs += [(offset + tree.left[p], offset + tree.right[p]) for p in inner]
        offset += len(tree.left)
    return tile, pairs, n


# Busy tiles and the share of their rays occluded. In the first two, many of Coherent's
# points finish in their blocks (a max_cut that stops no block; far VPLs and every ray
# unoccluded, or 16 VPLs); in the last, blocks also finish with clusters of their own (glossy
# ones, whose E was tightened per point: a tilted view of a small tile, every ray unoccluded).
ERROR_MAP_TILES = [
    (dict(seed=0, n=4096, k=500, heights=(1.0, 3.0), max_cut=500), 0.0),
    (dict(seed=0, n=4096, k=16, heights=(0.01, 0.1), max_cut=16), 0.2),
    (dict(seed=0, n=1024, k=300, heights=(0.01, 0.1)), 0.2),
    (dict(seed=1, n=1024, k=300, heights=(0.01, 0.3)), 0.2),
    (dict(seed=2, n=1024, k=300, heights=(0.01, 3.0)), 0.2),
    (dict(seed=0, n=1024, k=300, heights=(0.5, 2.0), exponent=100, wo=(1, 0, 1), extent=0.3, max_cut=1000), 0.0),
]


@pytest.mark.parametrize("engine", CUT_METHODS)
@pytest.mark.parametrize("case, occluded", ERROR_MAP_TILES)
def test_the_error_maps_read_off_shared_cuts_are_those_of_each_point(engine, case, occluded):
    """result() sums a point's errors over its own clusters as the point finishes (a point
    finished in its block: as the block leaves it), then over the shared cut of its block
    that it has not taken, view by view (a view: its block's shared cut). Point by point over
    the tile at the end (its reference) must give the same floats: a cluster counted twice,
    or one skipped, did not fail the oracle, which checks Coherent's maps from below only."""
    settings = {"min_points": 10} if engine == "coherent" else {}
    tile = busy_tile(engine, **case, **settings)
    rng = np.random.default_rng(case["seed"])
    result = run_tile(tile, occluded=lambda n: rng.random(n) < occluded)
    if engine == "coherent":
        handed_off = tile.counters()["points_handed_off"]
        assert handed_off > 0  # some go on from a shared cut
        assert case["n"] < 4096 or handed_off < 0.8 * case["n"]  # the first: many finish in their block
    reference = tile._error_maps_point_by_point()
    for key in ("error_bound", "largest_error"):
        assert result[key].tobytes() == reference[key].tobytes(), key


#: The NumPy twins agree with the core's float32 bounds to ~1e-6, and to ~e·ulp for a
#: glossy lobe of exponent e (test_bounds.py): 100 in the glossy busy tile.
TWIN_SLACK = 1e-3


def _own_cluster_errors(points: GatherPoints, materials, vpls, trees, remaining):
    """(point, max(L̂, Y(U) − L̂)) of each cluster left on a cut under the point's own bound,
    from the NumPy twins of the bounds and the shading (every ray unoccluded)."""
    from oracle import twin_terms

    own = ~remaining["from_block"]
    p = remaining["point"][own]
    upper, estimate = twin_terms(points, materials, vpls, trees, p, remaining["tree"][own], remaining["node"][own])
    y_est, y_up = color.luminance(estimate), color.luminance(upper)
    return p, np.maximum(y_est, y_up - y_est)


def test_largest_error_is_at_least_each_own_cluster_bound_of_points_finished_in_glossy_blocks():
    """A glossy block whose E of a cluster was tightened to the largest per-point error hands
    that cluster to each finished point under the point's own bound: seed() takes them in
    any order and makes a heap (dary_make), whose top largest_error reads. A heap made
    wrongly (dary_make one slot short: review 22a) reported some cluster's bound, not the
    largest, and only the C++ heap check saw it (the oracle checks largest_error from below,
    and the point-by-point maps read the same heap top)."""
    points, materials, vpls, trees, px, py = busy_scene(n=1024, k=300, heights=(0.5, 2.0), exponent=100,
                                                        wo=(1, 0, 1), extent=0.3)
    tile = make_tile("coherent", points.as_core(), materials, vpls.as_core(), [t.as_core() for t in trees],
                     px, py, block=16, min_points=10, max_cut=1000)
    result = run_tile(tile)
    point, error = _own_cluster_errors(points, materials, vpls, trees, tile.remaining())
    assert np.count_nonzero(np.bincount(point, minlength=len(points)) >= 2) > 100  # several own clusters
    largest = np.zeros(len(points))
    np.maximum.at(largest, point, error)
    low = np.flatnonzero(result["largest_error"] < largest * (1 - TWIN_SLACK) - 1e-30)
    assert not len(low), (f"{len(low)} points report a largest_error below the bound of a cluster they hold, "
                          f"e.g. point {low[0]}: {result['largest_error'][low[0]]:.6g} < {largest[low[0]]:.6g}")


@pytest.mark.parametrize("exponents", [(2.0, 1000.0), (1.0, 300.0), (20.0, 1000.0)])
@pytest.mark.parametrize("offset_deg", [0.0, 1.0, 2.0, 4.0, 6.0, 10.0, 20.0])
def test_a_blocks_glossy_bound_covers_its_sharpest_lobe_near_the_mirror_direction(exponents, offset_deg):
    """blinn_max (block_bounds.hpp) maximises (e + 2)/(2π)·c^e over the block's exponents
    [lo, hi] at e* = −1/ln c − 2 clamped into [lo, hi]. Near the mirror direction of a tight
    block (c close to 1) e* is far above lo, and a bound taken at lo (``fmax(lo, e*)``
    written ``fmin``: review 22a) falls ~60× below the sharp lobe of the block's
    high-exponent point. test_coherent's halves scene mixes exponents only in blocks whose
    H cone is wide, where the lobe of exponent 2 dominates, and let that through."""
    # Two points 1 mm apart on a floor (normal +z) viewed at 45°, one of each exponent; two
    # omni lights 1 mm apart 5 m away, `offset_deg` beyond the mirror direction of the view.
    wo = np.array([0.0, -1.0, 1.0]) / np.sqrt(2.0)
    angle = np.radians(45.0 + offset_deg)
    toward = np.array([0.0, np.sin(angle), np.cos(angle)])
    lights = np.stack([5.0 * toward, 5.0 * toward + [1e-3, 0.0, 0.0]])
    vpls = VPLSet.make(np.zeros(2, np.uint8), lights, normal=np.tile([0.0, 0.0, -1.0], (2, 1)),
                       intensity=np.ones((2, 3)))
    trees = build_light_trees(vpls)
    assert len(trees) == 1 and len(trees[0].left) == 3  # two leaves and their root
    root = int(np.flatnonzero(trees[0].left >= 0)[0])
    normal = f32([[0.0, 0.0, 1.0]] * 2)
    points = GatherPoints(np.arange(2, dtype=np.int64), f32([[0.0, 0.0, 0.0], [1e-3, 0.0, 0.0]]), normal, normal,
                          f32([wo, wo]), np.array([0, 1], np.int32))
    materials = {"diffuse": f32([[0.05] * 3] * 2), "specular": f32([[0.8] * 3] * 2), "exponent": f32(exponents)}
    tile = make_tile("coherent", points.as_core(), materials, vpls.as_core(), [t.as_core() for t in trees],
                     np.array([0, 1], np.int32), np.array([0, 0], np.int32), block=2, min_points=2)
    upper = tile._block_uppers([0, 1], [root]).astype(np.float64)[0]  # U_B of the root over both points
    truth = unoccluded_contributions(points, materials, vpls).sum(axis=1).max(axis=0)  # max_p Σ_j M·G·I
    assert truth.max() > 0
    assert np.all(upper >= truth * (1 - 1e-4)), (
        f"exponents {exponents}, {offset_deg}° off the mirror direction: U_B {upper} below the "
        f"largest contribution of the block's points {truth}")


def test_a_block_finished_as_it_reaches_the_cut_limit_finishes_in_it():
    """Below the VPLs' count, max_cut 144 lets blocks refine for all their points up to 72
    clusters. Blocks of this tile finish at 70-79 (with no limit); those done at 72 finish
    there rather than being handed on (all 4,096 points had been counted handed off)."""
    tile = busy_tile("coherent", n=4096, k=500, heights=(1.0, 3.0), max_cut=144, min_points=10)
    run_tile(tile)
    assert tile.counters()["points_handed_off"] < 4096


@pytest.mark.parametrize("engine", CUT_METHODS)
def test_a_wave_held_by_the_caller_is_not_overwritten_by_the_next(engine):
    """The rays of a wave are NumPy views of the engine's buffers (no copy): every wave
    kept stays as it was returned while later waves are made, and none can be written."""
    tile = busy_tile(engine, n=1024, k=200)
    rng = np.random.default_rng(1)
    kept = [tile.begin()]
    copies = [{key: a.copy() for key, a in kept[0].items()}]
    while tile.active:
        occluded = rng.random(len(kept[-1]["tfar"])) < 0.3
        kept.append(tile.advance(occluded))
        copies.append({key: a.copy() for key, a in kept[-1].items()})
        if len(kept) > 3:  # some waves released, so that their buffers may be reused
            del kept[1], copies[1]
            gc.collect()
        for wave, copy in zip(kept, copies):
            for key, a in wave.items():
                np.testing.assert_array_equal(a, copy[key], err_msg=f"a kept wave's {key} changed")
    assert len(kept[-1]["tfar"]) == 0
    for wave in (kept[0], kept[-1]):  # the last wave is empty: not a view, read-only all the same
        for a in wave.values():
            assert not a.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        kept[0]["origin"][0, 0] = 1.0


@pytest.mark.parametrize("engine", CUT_METHODS)
def test_tiles_in_threads_of_their_own_run_at_once_as_alone(engine):
    """One thread a tile (the renderer's thread pool): no tile is refused, and each gives
    the image it gives alone."""
    from concurrent.futures import ThreadPoolExecutor

    expected = [run_tile(busy_tile(engine, seed=s))["radiance"] for s in (0, 1)]
    with ThreadPoolExecutor(2) as pool:
        got = list(pool.map(lambda s: run_tile(busy_tile(engine, seed=s))["radiance"], (0, 1)))
    for g, e in zip(got, expected):
        np.testing.assert_array_equal(g, e)


# ----------------------------------------------------------------------------- memory
def test_memory_bytes_count_the_refinements_a_tracking_tile_records():
    """With track_refinements every refinement appends a node id (int32) to its point's
    record, so the tile holds at least 4 bytes a refinement more than the same tile without
    tracking: the reported memory used to leave the records out (and the blocks' samples,
    deferred clusters and free slots)."""
    plain, tracked = busy_tile("lightcuts", n=2000, k=500), busy_tile("lightcuts", n=2000, k=500,
                                                                      track_refinements=True)
    run_tile(plain), run_tile(tracked)
    a, b = plain.counters(), tracked.counters()
    assert a["refinements"] == b["refinements"] > 2000
    assert b["memory_bytes"] - a["memory_bytes"] >= 4 * b["refinements"]


# ----------------------------------------------------------------------------- bad values
def _nan(a, index):
    a = a.copy()
    a.reshape(-1)[index] = np.nan
    return a


@pytest.mark.parametrize("engine", CUT_METHODS)
@pytest.mark.parametrize("group, key, change, message", [
    ("vpls", "normal", lambda a: _nan(a, 4), r"vpls\['normal'\]\[1\] holds nan: must be finite"),
    ("tree", "box_min", lambda a: _nan(a, 7), r"trees\[0\]\['box_min'\]\[2\] holds nan: must be finite"),
    ("tree", "box_max", lambda a: np.where(np.arange(a.size).reshape(a.shape) == 14, np.inf, a).astype(np.float32),
     r"trees\[0\]\['box_max'\]\[4\] holds inf"),
    ("tree", "box_max", lambda a: a - 10, r"trees\[0\]\['box_min'\]\[0\] exceeds its box_max"),
    ("tree", "cone_axis", lambda a: _nan(a, 0), r"trees\[0\]\['cone_axis'\]\[0\] holds nan"),
    ("tree", "cone_cos", lambda a: np.full_like(a, 1.5), r"trees\[0\]\['cone_cos'\]\[0\] holds 1.5.*\[-1, 1\]"),
    ("tree", "cone_cos", lambda a: _nan(a, 3), r"trees\[0\]\['cone_cos'\]\[3\] holds nan"),
])
def test_tree_and_vpl_values_the_bounds_rely_on_are_checked(engine, group, key, change, message):
    """A NaN box or cone made every bound NaN (a heap of NaN keys, a cut that stops
    anywhere); an inverted box or a cone cosine outside [-1, 1] made the bounds optimistic."""
    points, materials, vpls, px, py, _ = lit_floor()
    tree = hand_built_tree([0, 0], vpls)
    target = vpls if group == "vpls" else tree
    target[key] = np.ascontiguousarray(change(target[key]))
    with pytest.raises(ValueError, match=message):
        make_tile(engine, points, materials, vpls, [tree], px, py)


def unaligned(a: np.ndarray) -> np.ndarray:
    """The same values, C-contiguous, at an address one byte off the dtype's alignment."""
    raw = np.zeros(a.nbytes + 1, np.uint8)
    view = np.frombuffer(raw.data, a.dtype, count=a.size, offset=1).reshape(a.shape)
    view[...] = a
    assert view.flags.c_contiguous and (a.dtype.itemsize == 1 or not view.flags.aligned)
    return view


@pytest.mark.parametrize("engine", CUT_METHODS)
def test_unaligned_arrays_are_read_from_aligned_copies(engine):
    """A C-contiguous array need not be aligned (unpickled on a Dask worker, np.frombuffer
    at an offset), and the core reads through float and int32 pointers, which C++ requires
    aligned (vectorised loops may assume it): the binding reads aligned copies, and the tile
    keeps them."""
    points, materials, vpls, px, py, exact = lit_floor()
    expected = run_tile(make_tile(engine, points, materials, vpls, [hand_built_tree([1, 1], vpls)], px, py,
                                  error=0.0, floor=0.0))
    tree = {k: unaligned(v) for k, v in hand_built_tree([1, 1], vpls).items()}
    args = [{k: unaligned(v) for k, v in group.items()} for group in (points, materials, vpls)]
    tile = make_tile(engine, *args, [tree], unaligned(px), unaligned(py), error=0.0, floor=0.0)
    del tree, args
    gc.collect()
    result = run_tile(tile)
    for key in ("radiance", "cut_size", "error_bound"):
        assert result[key].tobytes() == expected[key].tobytes(), key
    np.testing.assert_allclose(result["radiance"], exact, rtol=1e-5)


# ----------------------------------------------------------------------------- block 1
def scattered_setup(n: int = 64, k: int = 60, seed: int = 0):
    """n points on z = 0 (diffuse and glossy) in an 8-wide image, k VPLs of every kind above."""
    rng = np.random.default_rng(seed)
    up = np.tile([0, 0, 1.0], (n, 1))
    wo = rng.normal(size=(n, 3)) * [1, 1, 0] + [0, 0, 1.5]
    points = {"position": f32(np.c_[rng.uniform(-1, 1, (n, 2)), np.zeros(n)]), "normal": f32(up),
              "geo_normal": f32(up), "wo": f32(wo / np.linalg.norm(wo, axis=1, keepdims=True)),
              "material": (np.arange(n) % 2).astype(np.int32)}
    materials = {"diffuse": f32([[0.5, 0.4, 0.3], [0.2, 0.2, 0.2]]), "specular": f32([[0, 0, 0], [0.5] * 3]),
                 "exponent": f32([1, 30])}
    kind = (np.arange(k) % 3).astype(np.uint8)
    pos = np.c_[rng.uniform(-1.5, 1.5, (k, 2)), rng.uniform(0.3, 2, k)]
    pos[kind == DIRECTIONAL] /= np.linalg.norm(pos[kind == DIRECTIONAL], axis=1, keepdims=True)
    normal = np.where((kind == 1)[:, None], [0, 0, -1.0], 0.0)
    vpls = VPLSet.make(kind, pos, normal, rng.uniform(0.05, 1, (k, 3)))
    trees = [t.as_core() for t in build_light_trees(vpls)]
    px, py = (np.arange(n) % 8).astype(np.int32), (np.arange(n) // 8).astype(np.int32)
    return points, materials, vpls.as_core(), trees, px, py


def occluded_by_hash(rays) -> np.ndarray:
    """Visibility as a function of each ray alone (engines order their rays differently)."""
    bits = np.frombuffer(rays["direction"].tobytes(), np.uint32).reshape(-1, 3).astype(np.uint64)
    return (bits.sum(axis=1) % 5) == 0


def run_with(tile, occluded) -> dict:
    rays = tile.begin()
    while tile.active:
        rays = tile.advance(occluded(rays))
    return tile.result()


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("error", [0.0, 0.01, 0.1])
def test_one_point_blocks_through_the_block_engine_are_lightcuts(seed, error):
    """Blocks of one pixel (min_points = 1) run the block engine, and must give per-pixel
    Lightcuts bit for bit: the block bound of one point is its own bound (the box-to-box
    bound ordered the refinements differently), and the children's estimates join L one at
    a time in double, left child first (they were summed in float32 first)."""
    points, materials, vpls, trees, px, py = scattered_setup(seed=seed)
    reference = run_with(make_tile("lightcuts", points, materials, vpls, trees, error=error),
                         occluded_by_hash)
    tile = make_tile("coherent", points, materials, vpls, trees, px, py, block=1, min_points=1, error=error)
    result = run_with(tile, occluded_by_hash)
    assert tile.counters()["blocks_refined"] > 0 and tile.counters()["points_handed_off"] == 0
    for key in ("cut_size", "radiance", "error_bound", "largest_error", "threshold"):
        assert result[key].tobytes() == reference[key].tobytes(), key
