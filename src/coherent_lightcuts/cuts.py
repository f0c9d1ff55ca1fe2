"""Lightcuts per gather point: the Python side of the core's wave loop.

The core (``csrc/cut.cpp``) refines every active point of a tile by one cluster per wave
and returns that wave's shadow rays; this module traces them through embree in one call
and hands the answers back, until every point meets its threshold

    T(L) = error · Y(L) + floor,   floor = f · L_a   (README: The three methods),

or its cut holds ``max_cut`` clusters. No Python runs per point or per ray.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from . import _core, color, tolerances
from .errors import Stopped
from .gather import GatherPoints
from .scene import RenderSettings
from .visibility import Tracer
from .vpl import VPLSet

if TYPE_CHECKING:
    from .light_tree import LightTree


@dataclass(frozen=True)
class CutSettings:
    """error: relative threshold a; floor: absolute luminance floor f·L_a; max_cut ≥ 1."""

    error: float
    floor: float
    max_cut: int
    ray_offset: float
    min_distance: float = 0.0


#: f / a, the threshold's floor f·L_a as a share of the error when none is given (README: The three methods).
FLOOR_PER_ERROR = 0.1


def floor_fraction(error: float, given: float | None = None) -> float:
    """f: ``given``, else the default a/10."""
    return error * FLOOR_PER_ERROR if given is None else given


#: Block sides of Table II.
TABLE2_SIDES = (16, 8, 4, 2)


def core_forest(vpls: VPLSet, trees: list[LightTree]):
    """The trees packed once for the core (``_core.Forest``): the tiles of a render share it,
    read-only, on any thread, instead of each checking and packing the trees again."""
    return _core.forest(vpls.as_core(), [t.as_core() for t in trees])


def _core_trees(trees):
    """A ``core_forest`` as it is, a list of LightTree as the core's dicts."""
    return trees if isinstance(trees, _core.Forest) else [t.as_core() for t in trees]


def lightcuts(points: GatherPoints, materials: dict, vpls: VPLSet, trees: list[LightTree],
              tracer: Tracer, settings: CutSettings, return_cuts: bool = False,
              width: int | None = None, stop: threading.Event | None = None) -> tuple[np.ndarray, dict, dict]:
    """Radiance (n, 3) float64 of each point, per-point arrays, and counters.

    Per-point arrays: ``cut_size`` (n,) int32, ``error_bound`` (n, 3) float64 (Σ over the
    final cut of max(L̂, U − L̂) per channel: |L − L_exact| ≤ it), ``largest_error`` (n,)
    and ``threshold`` (n,) float32 (luminance; largest_error ≤ threshold unless the cut
    reached max_cut). ``trees`` may also be their ``core_forest``. With ``return_cuts``,
    ``counters["remaining"]`` lists the clusters
    left on the final cuts that are not leaves: point (k,), tree (k,), node (k,) int32, and
    from_block (k,) bool, where the point's bound of the cluster is its block's (Coherent
    Lightcuts: a cluster it reads from its block's shared cut; else its own bound).
    Given the image ``width``, also per point: ``common_refinements`` (n, 4) int32, the size
    of the cut common to every pixel of its aligned square of side 16, 8, 4, 2
    (``TABLE2_SIDES``), and ``cut_hash`` (n,) uint64, equal for equal cuts. Once ``stop`` is
    set, the next wave raises ``Stopped``.
    """
    tile = _core.lightcuts_tile(points.as_core(), materials, vpls.as_core(), _core_trees(trees),
                                track_refinements=width is not None, **_core_settings(settings))
    radiance, per_point, counters = _run(tile, tracer, return_cuts, stop)
    if width is not None:
        row, col = np.divmod(points.pixel, width)
        regions = tile.regions(col.astype(np.int32), row.astype(np.int32), list(TABLE2_SIDES))
        per_point["common_refinements"] = regions["common"]
        per_point["cut_hash"] = regions["cut_hash"]
    return radiance, per_point, counters


#: The paper's rule: a block of fewer points hands them to per-point Lightcuts.
MIN_BLOCK_POINTS = 10


def coherent_lightcuts(points: GatherPoints, materials: dict, vpls: VPLSet, trees: list[LightTree],
                       tracer: Tracer, settings: CutSettings, width: int, block: int,
                       min_points: int = MIN_BLOCK_POINTS, min_block: int = RenderSettings.min_block,
                       return_cuts: bool = False, cubemaps: bool = False,
                       stop: threading.Event | None = None) -> tuple[np.ndarray, dict, dict]:
    """Coherent Lightcuts over the points of a tile; blocks are ``block``-pixel squares. A
    block of fewer than ``min_points`` points, or whose quarters would be narrower than
    ``min_block`` pixels, hands its points to per-point Lightcuts instead of splitting
    (``RenderSettings``); so does a block whose cut reaches ``max_cut // 2`` where max_cut is
    below the VPLs' count (the rest of a cut the cap stops goes to each point's own errors).

    Returns what ``lightcuts`` returns, plus per-point ``built_before_split`` (n, levels)
    int32: each point's cut size when it left its last block of side ≥ the level
    (``counters["levels"]``), the data of Table II and Fig. 3. ``cubemaps``: also bound the
    glossy lobe of a block by the paper's per-block cubemap (``benchmarks/cubemaps.py``: on
    the glossy scenes it barely changes the cuts and costs time, hence off; ``render()``
    never builds them).
    """
    row, col = np.divmod(points.pixel, width)
    tile = _core.coherent_tile(points.as_core(), col.astype(np.int32), row.astype(np.int32), materials,
                               vpls.as_core(), _core_trees(trees), block=block, min_points=min_points,
                               min_block=min_block, cubemaps=cubemaps, **_core_settings(settings))
    radiance, per_point, counters = _run(tile, tracer, return_cuts, stop)
    built = tile.built_before_split()
    per_point["built_before_split"] = built["built"]
    counters["levels"] = built["levels"]
    return radiance, per_point, counters


def _core_settings(settings: CutSettings) -> dict:
    return dict(error=settings.error, floor=settings.floor, max_cut=settings.max_cut,
                min_cos_view=tolerances.MIN_COS_VIEW, min_distance2=settings.min_distance**2,
                ray_offset=settings.ray_offset, luminance=color.luminance_weights().astype(np.float32))


def _run(tile, tracer: Tracer, return_cuts: bool = False,
         stop: threading.Event | None = None) -> tuple[np.ndarray, dict, dict]:
    """The wave loop: trace each wave's rays in one embree call, hand the answers back."""
    trace_s, waves = 0.0, 0
    rays = tile.begin()
    while tile.active:
        if stop is not None and stop.is_set():
            raise Stopped
        t0 = time.perf_counter()
        occluded = tracer.occluded(rays["origin"], rays["direction"], rays["tfar"])
        trace_s += time.perf_counter() - t0
        waves += 1
        rays = tile.advance(occluded)
    result = tile.result()
    counters = tile.counters()
    counters["time_trace_s"] = trace_s
    counters["time_estimate_s"] += trace_s
    counters["waves"] = waves
    if return_cuts:
        counters["remaining"] = tile.remaining()
    return result.pop("radiance"), result, counters
