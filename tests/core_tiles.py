"""The core's tile engines driven directly, without the Python wave loop (``cuts.py``) or
a tracer: make a ``lightcuts_tile`` or ``coherent_tile`` from core-layout dicts, run its
waves with made-up shadow-ray answers."""

from __future__ import annotations

import numpy as np

from coherent_lightcuts import _core, color

#: (3,) float32: the luminance weights the core takes (``cuts._core_settings``).
LUMINANCE = color.luminance_weights().astype(np.float32)


def f32(a) -> np.ndarray:
    return np.ascontiguousarray(a, np.float32)


def make_tile(engine: str, points, materials, vpls, trees, px=None, py=None, block: int = 2, min_points: int = 2,
              luminance=LUMINANCE, *, defaults: dict, **scalars):
    """A tile of ``engine`` ("lightcuts" or "coherent"; px, py: the points' pixel columns and
    rows, coherent only); the scalar settings are ``defaults`` updated by ``scalars``."""
    settings = {**defaults, **scalars}
    if engine == "lightcuts":
        return _core.lightcuts_tile(points, materials, vpls, trees, luminance=luminance, **settings)
    return _core.coherent_tile(points, px, py, materials, vpls, trees, block=block, min_points=min_points,
                               luminance=luminance, **settings)


def run_tile(tile, occluded=lambda n: np.zeros(n, bool), waves: int = 10000) -> dict:
    """The tile's result once no point is active; ``occluded(n)``: the answers to n rays
    (default: none occluded). Fails if it is still active after ``waves`` waves."""
    rays = tile.begin()
    for _ in range(waves):
        if not tile.active:
            return tile.result()
        rays = tile.advance(occluded(len(rays["tfar"])))
    raise AssertionError(f"the tile is still active after {waves} waves")
