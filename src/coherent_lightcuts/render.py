"""One entry point for the three methods: scene -> VPLs -> gather points -> tiles -> image.

Tiles of pixels bound memory and are spread over worker processes (embreex holds the GIL,
so threads would not scale). Dispatch goes through a ``concurrent.futures.Executor``; any
executor with ``submit`` (e.g. Dask's ``Client.get_executor()``) can be passed instead.
"""

from __future__ import annotations

import multiprocessing
import os
import time
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field

import numpy as np

from .errors import RenderError
from .gather import GatherPoints, camera_hits
from .scene import METHODS, Scene
from .visibility import Tracer
from .vpl import VPLSet

#: Side of the square pixel tiles handed to workers.
TILE = 32


@dataclass
class RenderResult:
    """``image`` (h, w, 3) float32 linear RGB radiance, ``stats`` (see README, DESIGN §7),
    ``maps``: (h, w) arrays, at least ``cut_size`` (VPLs or clusters summed per pixel)."""

    image: np.ndarray
    stats: dict
    maps: dict = field(default_factory=dict)


def material_arrays(scene: Scene) -> dict[str, np.ndarray]:
    """The material table in the core's layout: diffuse, specular (m, 3), exponent (m,)."""
    return {
        "diffuse": np.ascontiguousarray([m.diffuse for m in scene.materials], dtype=np.float32),
        "specular": np.ascontiguousarray([m.specular for m in scene.materials], dtype=np.float32),
        "exponent": np.ascontiguousarray([m.exponent for m in scene.materials], dtype=np.float32),
    }


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


# ----------------------------------------------------------------------------- workers
_WORKER: dict = {}


def _init_worker(vertices, faces, materials, vpls, ray_offset) -> None:
    _WORKER.update(tracer=Tracer(vertices, faces), materials=materials, vpls=vpls, ray_offset=ray_offset)


def _render_tile(method: str, points: GatherPoints):
    from .reference import brute_force

    w = _WORKER
    if method == "brute":
        return brute_force(points, w["materials"], w["vpls"], w["tracer"], w["ray_offset"])
    raise NotImplementedError(f"method {method!r} is not implemented yet")


def _tiles(points: GatherPoints, width: int) -> list[np.ndarray]:
    """Indices of the gather points of each TILE x TILE block of pixels, in raster order."""
    row, col = np.divmod(points.pixel, width)
    tiles_per_row = -(-width // TILE)
    key = (row // TILE) * tiles_per_row + col // TILE
    order = np.argsort(key, kind="stable")
    bounds = np.flatnonzero(np.diff(key[order])) + 1
    return np.split(order, bounds)


# ----------------------------------------------------------------------------- entry point
def render(scene: Scene, method: str | None = None, *, error: float | None = None,
           max_cut: int | None = None, block: int | None = None, seed: int | None = None,
           width: int | None = None, height: int | None = None, workers: int | None = None,
           progress: bool = False) -> RenderResult:
    """Render ``scene`` with ``method`` (``brute``, ``lightcuts`` or ``coherent``).

    Unset settings come from the scene's ``[render]`` table. ``workers`` processes
    (default: every core; 1 renders in this process) share the tiles.
    """
    method = method or scene.render.method
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if method != "brute":
        raise NotImplementedError(f"method {method!r} is not implemented yet; use method='brute'")
    settings = {"error": error, "max_cut": max_cut, "block": block}
    for name, value in settings.items():
        if value is not None and (not np.isfinite(value) or value < (0 if name == "error" else 1)):
            raise ValueError(f"{name} must be {'>= 0' if name == 'error' else '>= 1'}, got {value!r}")
    for name, value in (("width", width), ("height", height), ("workers", workers)):
        if value is not None and (int(value) != value or value < 1):
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if seed is not None and (int(seed) != seed or seed < 0):
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    scene = scene.with_resolution(width, height)
    cam = scene.camera
    vpls = scene.vpls(seed=seed)
    t_start = time.perf_counter()
    geo = scene.geometry
    tracer = Tracer(geo.vertices, geo.faces)
    points, direct = camera_hits(scene, tracer)
    materials = material_arrays(scene)
    radiance, counters = _run_tiles(method, scene, points, materials, vpls, tracer,
                                    workers or default_workers(), progress)
    image = direct.astype(np.float64)
    image[points.pixel] += radiance
    image = image.reshape(cam.height, cam.width, 3).astype(np.float32)
    total = time.perf_counter() - t_start
    cut = np.zeros(cam.width * cam.height, np.int32)
    cut[points.pixel] = len(vpls)
    worker_time = counters["time_estimate_s"] + counters["time_trace_s"]
    stats = {
        "method": method,
        "width": cam.width,
        "height": cam.height,
        "vpls": vpls.counts(),
        "polygons": scene.polygons,
        "gather_points": len(points),
        "time_total_s": total,
        "time_estimate_s": worker_time,
        "time_error_s": 0.0,
        "time_rest_s": max(0.0, total * counters["workers"] - worker_time),
        "time_trace_s": counters["time_trace_s"],
        "cut_size_mean": float(len(vpls)) if len(points) else 0.0,
        "shadow_rays": counters["shadow_rays"],
        "shadow_rays_per_s_per_core": counters["shadow_rays"] / max(counters["time_trace_s"], 1e-12),
        "bound_evals": 0,
        "max_cut_pixels": 0,
        "workers": counters["workers"],
        "seed": scene.render.seed if seed is None else seed,
    }
    return RenderResult(image, stats, {"cut_size": cut.reshape(cam.height, cam.width)})


def _run_tiles(method, scene, points, materials, vpls: VPLSet, tracer, workers, progress):
    """Render every tile, in this process (workers == 1) or in a pool of processes."""
    from tqdm.auto import tqdm

    tiles = _tiles(points, scene.camera.width)
    radiance = np.zeros((len(points), 3))
    counters = {"shadow_rays": 0, "time_estimate_s": 0.0, "time_trace_s": 0.0, "workers": 1}
    with tqdm(total=len(tiles), desc=f"{method} {scene.name}", unit="tile", disable=not progress) as bar:
        for index, (value, stats) in _tile_results(method, scene, points, materials, vpls, tracer, tiles, workers):
            radiance[index] = value
            for key in ("shadow_rays", "time_estimate_s", "time_trace_s"):
                counters[key] += stats[key]
            bar.update()
    counters["workers"] = 1 if workers == 1 or len(tiles) <= 1 else workers
    return radiance, counters


def _tile_results(method, scene, points, materials, vpls, tracer, tiles, workers):
    """Yields (gather-point indices, tile result) as tiles finish."""
    if workers == 1 or len(tiles) <= 1:
        _WORKER.update(tracer=tracer, materials=materials, vpls=vpls, ray_offset=scene.ray_offset)
        for index in tiles:
            yield index, _render_tile(method, points.subset(index))
        return
    geo = scene.geometry
    init = (geo.vertices.astype(np.float32), geo.faces.astype(np.int32), materials, vpls, scene.ray_offset)
    executor: Executor = ProcessPoolExecutor(max_workers=workers, initializer=_init_worker, initargs=init,
                                             mp_context=multiprocessing.get_context("spawn"))
    with executor:
        futures = {executor.submit(_render_tile, method, points.subset(index)): (k, index)
                   for k, index in enumerate(tiles)}
        try:
            for future in as_completed(futures):
                k, index = futures[future]
                try:
                    result = future.result()
                except BrokenProcessPool as e:
                    raise RenderError(f"a worker process died while rendering tile {k} "
                                      f"({len(index)} gather points)") from e
                yield index, result
        except BaseException:
            executor.shutdown(wait=False, cancel_futures=True)
            raise
