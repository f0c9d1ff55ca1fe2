"""One entry point for the three methods: scene -> VPLs -> gather points -> tiles -> image.

Tiles of pixels bound memory and are spread over worker processes (embreex holds the GIL,
so threads would not scale). Dispatch goes through a ``concurrent.futures.Executor``; any
executor with ``submit`` (e.g. Dask's ``Client.get_executor()``) can be passed instead.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import signal
import time
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field

import numpy as np

from . import color
from .coherence import coherence_statistics, optimal_shares
from .cuts import CutSettings, coherent_lightcuts, lightcuts
from .errors import RenderError
from .gather import GatherPoints, camera_hits
from .scene import CORE_INT_MAX, METHODS, Scene
from .visibility import Tracer
from .vpl import VPLSet

#: Side of the square pixel tiles handed to workers: brute force sends more, smaller
#: tasks; cut methods need fewer waves per pixel with larger tiles (memory: see stats).
TILE = {"brute": 32, "lightcuts": 64, "coherent": 64}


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
@dataclass(frozen=True)
class _Job:
    """What every tile of one render needs; sent once to each worker process."""

    method: str
    vertices: np.ndarray
    faces: np.ndarray
    materials: dict
    vpls: VPLSet
    trees: list
    cut: CutSettings | None
    ray_offset: float
    width: int = 0
    block: int = 16
    regions: bool = False


_WORKER: dict = {}


def _init_worker(job: _Job, tracer: Tracer | None = None, started=None) -> None:
    """``started``: given in worker processes only, a shared (tiles,) int64 array into which
    each worker writes its pid at the slot of every tile it starts."""
    if started is not None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is for the parent, which ends the workers
    _WORKER.update(job=job, tracer=tracer or Tracer(job.vertices, job.faces), started=started)


def _render_tile(points: GatherPoints, tile: int = 0):
    """(radiance (n, 3), per-point arrays, counters) of tile number ``tile``, in the worker."""
    from .reference import brute_force

    job, tracer = _WORKER["job"], _WORKER["tracer"]
    if _WORKER["started"] is not None:
        _WORKER["started"][tile] = os.getpid()
    t0 = time.perf_counter()
    if job.method == "brute":
        radiance, counters = brute_force(points, job.materials, job.vpls, tracer, job.ray_offset)
        per_point = {"cut_size": np.full(len(points), len(job.vpls), np.int32)}
        counters["time_estimate_s"] += counters["time_trace_s"]
    elif job.method == "lightcuts":
        radiance, per_point, counters = lightcuts(points, job.materials, job.vpls, job.trees, tracer, job.cut,
                                                  width=job.width if job.regions else None)
    else:
        radiance, per_point, counters = coherent_lightcuts(points, job.materials, job.vpls, job.trees, tracer,
                                                           job.cut, job.width, job.block)
    counters["time_tile_s"] = time.perf_counter() - t0
    return radiance, per_point, counters


def tile_side(method: str, block: int) -> int:
    """Tiles are unions of whole blocks (Coherent Lightcuts): a multiple of ``block``."""
    side = TILE[method]
    return block * -(-side // block) if method == "coherent" else side


def _tiles(points: GatherPoints, width: int, side: int) -> list[np.ndarray]:
    """Indices of the gather points of each side x side square of pixels, in raster order.

    An image without gather points (every camera ray missed) is one empty tile, so that
    every method still returns its per-point arrays and statistics (with 0 rows).
    """
    row, col = np.divmod(points.pixel, width)
    tiles_per_row = -(-width // side)
    key = (row // side) * tiles_per_row + col // side
    order = np.argsort(key, kind="stable")
    bounds = np.flatnonzero(np.diff(key[order])) + 1
    return np.split(order, bounds)


# ----------------------------------------------------------------------------- entry point
def render(scene: Scene, method: str | None = None, *, error: float | None = None,
           max_cut: int | None = None, block: int | None = None, seed: int | None = None,
           width: int | None = None, height: int | None = None, workers: int | None = None,
           floor_fraction: float | None = None, adaptation_luminance: float | None = None,
           optimal: bool = False, progress: bool = False, verify: int = 0) -> RenderResult:
    """Render ``scene`` with ``method`` (``brute``, ``lightcuts`` or ``coherent``).

    Unset settings come from the scene's ``[render]`` table. The threshold of a point of
    estimate L is ``error·Y(L) + floor_fraction·L_a`` (default floor_fraction = error/10),
    with L_a the adaptation luminance (default: the log-average luminance of a sparse
    stochastic pre-pass). ``workers`` processes (default: every core; 1 renders in this
    process) share the tiles. ``optimal`` adds Table II's optimal shares and the Fig. 1
    map: for Lightcuts from its own cuts, for Coherent Lightcuts from an extra Lightcuts
    render with the same settings. ``verify`` = N > 0 adds ``stats["verify"]``, the
    measured error at N pixels recomputed by brute force (``verify.py``; not in the times).
    """
    method = method or scene.render.method
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    _check_settings(error=error, max_cut=max_cut, block=block, seed=seed, width=width, height=height,
                    workers=workers, floor_fraction=floor_fraction, adaptation_luminance=adaptation_luminance,
                    verify=verify)
    if verify and method == "brute":
        raise ValueError("verify: brute force is the reference itself; verify a lightcuts or coherent render")
    seed = scene.render.seed if seed is None else seed
    error = scene.render.error if error is None else error
    max_cut = scene.render.max_cut if max_cut is None else max_cut
    block = scene.render.block if block is None else block
    scene = scene.with_resolution(width, height)
    cam = scene.camera
    vpls = scene.vpls(seed=seed)

    t_start = time.perf_counter()
    geo = scene.geometry
    tracer = Tracer(geo.vertices, geo.faces)
    points, direct = camera_hits(scene, tracer)
    materials = material_arrays(scene)
    trees, cut, extra = [], None, {}
    if method != "brute":
        trees, cut, extra = _prepare_cuts(scene, points, materials, vpls, tracer, seed, error, max_cut,
                                          floor_fraction, adaptation_luminance)
    if method == "coherent":
        extra["block"] = block
    job = _Job(method, geo.vertices.astype(np.float32), geo.faces.astype(np.int32), materials, vpls, trees, cut,
               scene.ray_offset, cam.width, block, regions=optimal and method == "lightcuts")
    radiance, per_point, counters = _run_tiles(job, scene, points, tracer, workers or default_workers(), progress)
    image = direct.astype(np.float64)
    image[points.pixel] += radiance
    image = image.reshape(cam.height, cam.width, 3).astype(np.float32)
    total = time.perf_counter() - t_start
    if method == "coherent":
        extra.update(coherence_statistics(per_point, counters))
    if job.regions:
        extra["table2_optimal"] = optimal_shares(per_point)
    stats = _statistics(method, scene, vpls, points, per_point, counters, total, max_cut)
    stats.update(seed=seed, **extra)
    if verify:
        from .verify import verification_report  # scipy.stats: imported only when asked for

        stats["verify"] = verification_report(points, radiance, materials, vpls, tracer, scene.ray_offset, cam.width,
                                              pixels=verify, error=error, floor_fraction=extra["floor_fraction"],
                                              adaptation_luminance=extra["adaptation_luminance"], seed=seed)
    result = RenderResult(image, stats, _maps(cam, points, per_point))
    if optimal and method == "coherent":
        lc = render(scene, "lightcuts", error=error, max_cut=max_cut, seed=seed, workers=workers,
                    floor_fraction=floor_fraction, adaptation_luminance=stats["adaptation_luminance"],
                    optimal=True, progress=progress)
        stats["table2_optimal"] = lc.stats["table2_optimal"]
        stats["lightcuts_cut_size_mean"] = lc.stats["cut_size_mean"]
        stats["lightcuts_time_total_s"] = lc.stats["time_total_s"]
        result.maps["fig1_regions"] = lc.maps["fig1_regions"]
    return result


def _prepare_cuts(scene, points, materials, vpls, tracer, seed, error, max_cut, floor_fraction,
                  adaptation_luminance):
    """Light trees, the threshold's floor (from L_a) and the cut settings of the cut methods."""
    from .light_tree import build_light_trees

    t0 = time.perf_counter()
    trees = build_light_trees(vpls, seed=seed)
    extra = {"time_tree_build_s": time.perf_counter() - t0}
    if adaptation_luminance is None:
        adaptation_luminance = estimate_adaptation_luminance(points, materials, vpls, tracer, scene.ray_offset, seed)
    f = error / 10 if floor_fraction is None else floor_fraction
    cut = CutSettings(error=error, floor=f * adaptation_luminance, max_cut=max_cut, ray_offset=scene.ray_offset)
    extra.update(error=error, max_cut=max_cut, floor_fraction=f, adaptation_luminance=adaptation_luminance)
    return trees, cut, extra


def _statistics(method, scene, vpls, points, per_point, counters, total, max_cut) -> dict:
    """The DESIGN §7 statistics. Times: total is wall-clock; the split estimate / error /
    rest is of the core-seconds spent (summed over worker processes)."""
    cut_size = per_point.get("cut_size", np.zeros(0))
    busy = counters["time_tile_s"] + (total - counters["time_tiles_wall_s"])
    return {
        "method": method,
        "width": scene.camera.width,
        "height": scene.camera.height,
        "vpls": vpls.counts(),
        "polygons": scene.polygons,
        "gather_points": len(points),
        "time_total_s": total,
        "time_estimate_s": counters["time_estimate_s"],
        "time_error_s": counters["time_error_s"],
        "time_rest_s": max(0.0, busy - counters["time_estimate_s"] - counters["time_error_s"]),
        "time_trace_s": counters["time_trace_s"],
        "cut_size_mean": float(cut_size.mean()) if len(cut_size) else 0.0,
        "shadow_rays": counters["shadow_rays"],
        "shadow_rays_per_s_per_core": counters["shadow_rays"] / max(counters["time_trace_s"], 1e-12),
        "bound_evals": counters["bound_evals"],
        "max_cut_pixels": int(np.sum(cut_size >= max_cut)) if method != "brute" else 0,
        "tile_memory_bytes_max": counters["memory_bytes"],
        "workers": counters["workers"],
    }


def _check_settings(**values) -> None:
    rules = {"error": (0, None, False), "max_cut": (1, CORE_INT_MAX, True), "block": (1, CORE_INT_MAX, True),
             "seed": (0, None, True), "width": (1, None, True), "height": (1, None, True),
             "workers": (1, None, True), "floor_fraction": (0, None, False), "adaptation_luminance": (0, None, False),
             "verify": (0, None, True)}
    for name, value in values.items():
        if value is None:
            continue
        lo, hi, integer = rules[name]
        # Integer settings must be integers (16.0 would reach the core, which takes int32, as a
        # TypeError); bools are not numbers here.
        types = (int, np.integer) if integer else (int, float, np.integer, np.floating)
        ok = isinstance(value, types) and not isinstance(value, bool)
        ok = ok and (integer or _finite(value)) and value >= lo and (hi is None or value <= hi)
        if not ok:
            kind = "an integer" if integer else "a finite number"
            limit = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
            raise ValueError(f"{name} must be {kind} {limit}, got {value!r}")


def _finite(value) -> bool:
    """Is ``value`` a finite float? (An int too large for a float is not: np.isfinite raised
    TypeError on it and math.isfinite OverflowError.)"""
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def _maps(cam, points: GatherPoints, per_point: dict) -> dict:
    """(h, w) maps of the per-point arrays; pixels without a gather point hold 0."""
    maps = {}
    for name, values in per_point.items():
        full = np.zeros((cam.width * cam.height, *values.shape[1:]), values.dtype)
        full[points.pixel] = values
        maps[name] = full.reshape(cam.height, cam.width, *values.shape[1:])
    return maps


def estimate_adaptation_luminance(points: GatherPoints, materials: dict, vpls: VPLSet, tracer: Tracer,
                                  ray_offset: float, seed: int, stride: int = 64, samples: int = 256) -> float:
    """Log-average luminance of a sparse, unbiased pre-pass (the image's L_a).

    One gather point in ``stride``, drawn at random over the whole image (a regular stride
    in raster order would see one column when the width divides it), sums ``samples`` VPLs
    drawn uniformly, scaled by N/samples; points whose estimate is 0 are left out of the
    log-average. Seeded: the same scene and seed give the same L_a.
    """
    from .reference import brute_force

    if len(points) == 0:
        return 0.0
    rng = np.random.default_rng([seed, 0x1A])
    count = max(1, min(len(points), -(-len(points) // stride)))
    sparse = points.subset(np.sort(rng.choice(len(points), size=count, replace=False)))
    k = min(samples, len(vpls))
    pick = np.sort(rng.choice(len(vpls), size=k, replace=False))
    subset = VPLSet(vpls.kind[pick], vpls.position[pick], vpls.normal[pick],
                    np.ascontiguousarray(vpls.intensity[pick] * np.float32(len(vpls) / k)))
    radiance, _ = brute_force(sparse, materials, subset, tracer, ray_offset)
    y = color.luminance(radiance)
    lit = y[y > 0]
    return float(np.exp(np.mean(np.log(lit)))) if lit.size else 0.0


def _run_tiles(job: _Job, scene, points, tracer, workers, progress):
    """Render every tile, in this process (workers == 1) or in a pool of processes."""
    from tqdm.auto import tqdm

    tiles = _tiles(points, scene.camera.width, tile_side(job.method, job.block))
    radiance = np.zeros((len(points), 3))
    per_point: dict = {}
    counters = {"shadow_rays": 0, "bound_evals": 0, "time_estimate_s": 0.0, "time_error_s": 0.0,
                "time_trace_s": 0.0, "time_tile_s": 0.0, "memory_bytes": 0, "cubemaps_built": 0,
                "blocks_split": 0, "block_memory_bytes": 0}
    maxima = ("memory_bytes", "block_memory_bytes")
    summed = [k for k in counters if k not in maxima]
    t0 = time.perf_counter()
    with tqdm(total=len(tiles), desc=f"{job.method} {scene.name}", unit="tile", disable=not progress) as bar:
        for index, (value, arrays, stats) in _tile_results(job, points, tracer, tiles, workers):
            radiance[index] = value
            for name, a in arrays.items():
                if name not in per_point:
                    per_point[name] = np.zeros((len(points), *a.shape[1:]), a.dtype)
                per_point[name][index] = a
            for key in summed:
                counters[key] += stats.get(key, 0)
            for key in maxima:
                counters[key] = max(counters[key], int(stats.get(key, 0)))
            if "levels" in stats:
                counters["levels"] = stats["levels"]
            bar.update()
    counters["time_tiles_wall_s"] = time.perf_counter() - t0
    counters["workers"] = 1 if workers == 1 or len(tiles) <= 1 else workers
    return radiance, per_point, counters


def _tile_results(job: _Job, points, tracer, tiles, workers):
    """Yields (gather-point indices, tile result) as tiles finish."""
    if workers == 1 or len(tiles) <= 1:
        _init_worker(job, tracer)
        for index in tiles:
            yield index, _render_tile(points.subset(index))
        return
    context = multiprocessing.get_context("spawn")
    # The pid of the worker that started each tile: when one dies, the executor fails every
    # pending future alike, and this tells which tile it was rendering.
    started = context.RawArray("q", len(tiles))
    others = set(multiprocessing.active_children())
    executor: Executor = ProcessPoolExecutor(max_workers=workers, initializer=_init_worker,
                                             initargs=(job, None, started), mp_context=context)
    pool: set = set()  # the workers' Process objects, for their exit codes
    finished: set[int] = set()
    starting = True
    try:
        with executor:
            try:
                futures = {}
                for k, index in enumerate(tiles):
                    # The workers start during the first submits: one may die (and break the pool)
                    # already here. Each is kept as soon as it exists, for its exit code.
                    futures[executor.submit(_render_tile, points.subset(index), k)] = (k, index)
                    if len(pool) < workers:
                        pool |= set(multiprocessing.active_children()) - others
                starting = False
                for future in as_completed(futures):
                    k, index = futures[future]
                    result = future.result()
                    finished.add(k)
                    yield index, result
            except BaseException:  # a dead worker, an error in a tile, Ctrl-C, or the caller gave up
                executor.shutdown(wait=False, cancel_futures=True)
                # End the workers rather than wait for their tiles (shutdown runs the ones already
                # queued to completion). This also ends a worker the executor missed, one spawned
                # while another died (CPython 3.11): shutdown would have waited for it forever.
                pool |= set(multiprocessing.active_children()) - others
                for process in pool:
                    process.terminate()
                raise
    except Exception as e:  # every worker has been told to end
        dead = {pid: code for pid, code in _exit_codes(pool).items() if code not in (None, -signal.SIGTERM)}
        if isinstance(e, BrokenProcessPool) or dead or starting:
            # (a pool that breaks while starting a worker may raise other errors from submit,
            # e.g. ValueError "bad value(s) in fds_to_keep")
            raise RenderError(_worker_died(started, finished, tiles, points, job.width, dead, e)) from e
        raise


def _exit_codes(processes: set, timeout: float = 5.0) -> dict:
    """pid -> exit code of each ended process (None if still running after ``timeout`` s).
    Polled: the executor's own thread may be the one that reaps them."""
    deadline = time.monotonic() + timeout
    while any(p.exitcode is None for p in processes) and time.monotonic() < deadline:
        time.sleep(0.01)
    return {p.pid: p.exitcode for p in processes}


def _worker_died(started, finished: set, tiles: list, points: GatherPoints, width: int, dead: dict,
                 error: BaseException) -> str:
    """The message for a dead worker: its pid, how it ended and the tile it was rendering.

    ``dead`` maps the pids of the workers that did not end by our SIGTERM to their exit codes.
    Unless exactly one did, every tile in flight (started, not finished) is named instead.
    """
    def tile(k: int) -> str:
        row, col = np.divmod(points.pixel[tiles[k]], width)
        return (f"tile {k} ({len(tiles[k])} gather points, pixels x {col.min()}-{col.max()}, "
                f"y {row.min()}-{row.max()})")

    def how(code: int) -> str:
        if code >= 0:
            return f"exit status {code}"
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"

    running = {started[k]: k for k in range(len(tiles)) if started[k] and k not in finished}
    if len(dead) == 1:
        ((pid, code),) = dead.items()
        who = f"a worker process (pid {pid}, {how(code)}) died"
        return f"{who} while rendering {tile(running[pid])}" if pid in running else \
            f"{who} while it was not rendering a tile (setting up, or between two tiles)"
    if not running:
        return f"a worker process died or could not start, before any tile was rendered ({type(error).__name__}: {error})"
    return "a worker process died; the tiles in flight were " + ", ".join(
        f"{tile(k)} in worker pid {pid}" for pid, k in running.items())
