"""The tile engines of the C++ core (csrc/cut.cpp, csrc/block.cpp), driven through their
binding: invariants that a review of csrc/ found broken, each checked against an
independent computation (the NumPy twins of the bounds, hand-built trees, brute-force sums).
"""

from __future__ import annotations

import numpy as np
import pytest

from coherent_lightcuts import _core, bounds, color, tolerances
from coherent_lightcuts.light_tree import build_light_trees
from coherent_lightcuts.vpl import DIRECTIONAL, VPLSet

LUMINANCE = color.luminance_weights().astype(np.float32)
SCALARS = dict(error=0.02, floor=1e-3, max_cut=100, min_cos_view=tolerances.MIN_COS_VIEW, min_distance2=0.0,
               ray_offset=1e-4)
CUT_METHODS = ["lightcuts", "coherent"]


def f32(a) -> np.ndarray:
    return np.ascontiguousarray(a, np.float32)


def make_tile(engine: str, points, materials, vpls, trees, px=None, py=None, block: int = 2, min_points: int = 2,
              **scalars):
    settings = {**SCALARS, **scalars}
    if engine == "lightcuts":
        return _core.lightcuts_tile(points, materials, vpls, trees, luminance=LUMINANCE, **settings)
    return _core.coherent_tile(points, px, py, materials, vpls, trees, block=block, min_points=min_points,
                               luminance=LUMINANCE, **settings)


def run_tile(tile, occluded=lambda n: np.zeros(n, bool), waves: int = 10000) -> dict:
    rays = tile.begin()
    for _ in range(waves):
        if not tile.active:
            return tile.result()
        rays = tile.advance(occluded(len(rays["tfar"])))
    raise AssertionError(f"the tile is still active after {waves} waves")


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
