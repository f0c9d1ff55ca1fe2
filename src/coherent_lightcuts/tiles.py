"""Tiles of pixels and their dispatch over a ``concurrent.futures.Executor``.

A render is split into square tiles of gather points (memory per tile stays bounded). What
a tile needs is one small picklable ``TileTask`` (its gather points and pixel square) plus
the ``SharedRender`` every tile of the render reads: the method and its settings, the
VPLs, light trees, materials and the tracer (one embree BVH).

By default the tiles run on a pool of threads in this process, all sharing one
``SharedRender``: embreex releases the GIL while it traces and the core releases it in
every entry point, so threads scale and nothing is copied per worker. Any other executor
works too (a process pool, a cluster's): the shared part is then pickled without its
tracer, which each worker process builds once per scene and keeps (``_TRACERS``).

Threads stop between waves once the render's stop flag is set (Ctrl-C, a failed tile), so
an interrupted render returns within a wave.
"""

from __future__ import annotations

import itertools
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Executor, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field

import numpy as np

from .cuts import CutSettings, coherent_lightcuts, core_forest, lightcuts
from .errors import RenderError, Stopped
from .gather import GatherPoints
from .scene import RenderSettings
from .visibility import Tracer
from .vpl import VPLSet

#: Side of the square pixel tiles (memory: ``tile_memory_bytes_max``) that this process's
#: threads render. A wave visits every point of its tile, so a point's heap has left the
#: caches by its next visit in a large tile; 32x32 against 64x64, one thread, 640x480:
#: Lightcuts 3.5-8% faster, Coherent Lightcuts 0.7-2.5% (docs/core-performance.md).
TILE = {"brute": 32, "lightcuts": 32, "coherent": 32}
#: The squares of an executor's tasks (other processes or machines), each of which costs its
#: own overhead: ~15 ms of CPU a task on Dask (benchmarks/results/distributed.md), a tenth of
#: a 64x64 square's work (but see TASKS_PER_WORKER). A task renders its square as tiles of
#: ``TILE``.
TASK_TILE = {"brute": 32, "lightcuts": 64, "coherent": 64}

#: The cut methods' tasks are squares of twice ``TASK_TILE`` where the image still makes this
#: many of them for each of the executor's workers: a task's overhead then counts a quarter
#: as much, and the workers still have tasks to share out at the end (on Dask, 2 workers,
#: 640x480: speed-up over one thread 1.74 at 64x64, 1.82 at 128x128; distributed.md).
TASKS_PER_WORKER = 8

#: A tile's counters that combine over tiles as their maximum (memory held at once); the
#: other numbers add up.
MAXIMA = ("memory_bytes", "block_memory_bytes")

#: Seconds between two looks at the futures while waiting (how soon Ctrl-C is seen).
_POLL_S = 0.1

#: Tasks handed to the executor per worker at a time: enough that no worker waits for the
#: next, few enough that the tiles not yet running hold no copies of their gather points.
IN_FLIGHT = 2


@dataclass(frozen=True)
class Tile:
    """A square of the image's pixels and the render's gather points in it (``gather``:
    indices into them). Tiles are planned up front; each becomes a ``TileTask`` only when
    it is handed to the executor, so only the tiles in flight hold copies of their points."""

    index: int
    gather: np.ndarray
    x: tuple[int, int]  # first and last pixel column of the square
    y: tuple[int, int]  # first and last pixel row

    def task(self, points: GatherPoints) -> TileTask:
        return TileTask(self.index, points.subset(self.gather), self.x, self.y)

    def describe(self) -> str:
        return (f"tile {self.index} (pixels x {self.x[0]}-{self.x[1]}, y {self.y[0]}-{self.y[1]}; "
                f"{len(self.gather)} gather points)")


@dataclass(frozen=True)
class TileTask:
    """What one tile sends to wherever it runs: its number, gather points and square."""

    index: int
    points: GatherPoints
    x: tuple[int, int]
    y: tuple[int, int]


@dataclass
class SharedRender:
    """What every tile of one render reads. Picklable: the tracer and the stop flag stay in
    the process that made them; another process rebuilds the tracer from ``vertices`` and
    ``faces`` once per ``token``, which names the scene's geometry (the same for every
    render of one loaded scene)."""

    method: str
    materials: dict
    vpls: VPLSet
    trees: list
    cut: CutSettings | None
    ray_offset: float
    width: int
    block: int
    regions: bool
    vertices: np.ndarray  # (v, 3) float32, metres: the tracer's triangles
    faces: np.ndarray  # (f, 3) int32
    token: str
    tracer: Tracer | None = None
    stop: threading.Event = field(default_factory=threading.Event)
    min_distance: float = 0.0  # the VPL singularity clamp of brute force (the cut methods: in ``cut``)
    min_block: int = RenderSettings.min_block  # Coherent Lightcuts' narrowest block (RenderSettings)

    def __getstate__(self):
        state = dict(self.__dict__)
        state["tracer"] = None
        state.pop("_forest", None)
        del state["stop"]
        return state

    def __setstate__(self, state):
        self.__dict__.update(state, stop=threading.Event())

    def get_forest(self):
        """The trees packed once for every tile of this render in this process (the core's
        Forest: read-only, shared by the tiles on every thread)."""
        with _FOREST_LOCK:
            if getattr(self, "_forest", None) is None:
                self._forest = core_forest(self.vpls, self.trees)
            return self._forest

    def get_tracer(self) -> Tracer:
        if self.tracer is None:
            self.tracer = _process_tracer(self.token, self.vertices, self.faces)
        return self.tracer


_FOREST_LOCK = threading.Lock()

#: Tracers built in this process for shared renders that arrived pickled, by token: a
#: worker process of a process pool builds the BVH of a scene once, not once per tile.
_TRACERS: dict[str, Tracer] = {}
_TRACERS_LOCK = threading.Lock()
_TRACERS_KEPT = 2


def _process_tracer(token: str, vertices: np.ndarray, faces: np.ndarray) -> Tracer:
    with _TRACERS_LOCK:
        if token not in _TRACERS:
            while len(_TRACERS) >= _TRACERS_KEPT:
                _TRACERS.pop(next(iter(_TRACERS)))
            _TRACERS[token] = Tracer(vertices, faces)
        return _TRACERS[token]


def tile_side(method: str, block: int, executor: Executor | None = None, width: int = 0, height: int = 0,
              workers: int = 1) -> int:
    """The tiles' side in pixels: ``TILE``; for an ``executor``'s tasks, ``TASK_TILE`` or twice
    that where an image of ``width`` x ``height`` pixels still makes ``TASKS_PER_WORKER`` tasks
    for each of its ``workers``. A multiple of ``block`` for Coherent Lightcuts (its tiles are
    unions of whole blocks)."""
    def fit(side: int) -> int:
        return block * -(-side // block) if method == "coherent" else side

    if executor is None:
        return fit(TILE[method])
    side = fit(TASK_TILE[method])
    twice = fit(2 * TASK_TILE[method])
    many = -(-width // twice) * -(-height // twice) >= TASKS_PER_WORKER * max(1, workers)
    return twice if method != "brute" and many else side


def executor_workers(executor, default: int) -> int:
    """How many tasks ``executor`` runs at once: a Dask client's worker threads, a pool's
    ``_max_workers``, else ``default``."""
    if is_dask_client(executor):
        return max(1, sum(executor.nthreads().values()))
    return getattr(executor, "_max_workers", None) or default


def plan(points: GatherPoints, width: int, height: int, side: int) -> list[Tile]:
    """The side x side squares of pixels that hold gather points, in raster order.

    An image without gather points (every camera ray missed) is one empty tile, so that
    every method still returns its per-point arrays and statistics (with 0 rows).
    """
    row, col = np.divmod(points.pixel, width)
    tiles_per_row = -(-width // side)
    key = (row // side) * tiles_per_row + col // side
    order = np.argsort(key, kind="stable")
    bounds = np.flatnonzero(np.diff(key[order])) + 1
    tiles = []
    for k, gather in enumerate(np.split(order, bounds)):
        ty, tx = divmod(int(key[gather[0]]), tiles_per_row) if len(gather) else (0, 0)
        x0, y0 = tx * side, ty * side
        tiles.append(Tile(k, gather, (x0, min(x0 + side, width) - 1), (y0, min(y0 + side, height) - 1)))
    return tiles


def render_tile(shared: SharedRender, task: TileTask):
    """(task number, radiance (n, 3), per-point arrays, counters) of one task: its square as
    tiles of ``TILE`` side (an executor's tasks are larger squares; a thread's, one tile).
    A point's result does not depend on its tile, nor a block's on its tile (tiles are
    unions of blocks), so a task gives the floats its tiles give when run one by one."""
    t0 = time.perf_counter()
    side = tile_side(shared.method, shared.block)
    within = task.x[1] - task.x[0] < side and task.y[1] - task.y[0] < side  # a thread's tile
    parts = [] if within else plan(task.points, shared.width, task.y[1] + 1, side)
    if len(parts) <= 1:
        radiance, per_point, counters = _render_points(shared, task.points)
    else:
        radiance, per_point, counters = np.zeros((len(task.points), 3)), {}, {}
        for part in parts:
            value, arrays, stats = _render_points(shared, task.points.subset(part.gather))
            radiance[part.gather] = value
            scatter(per_point, arrays, part.gather, len(task.points))
            add_counters(counters, stats)
    counters["time_tile_s"] = time.perf_counter() - t0
    return task.index, radiance, per_point, counters


def scatter(out: dict, arrays: dict, index: np.ndarray, n: int) -> None:
    """Puts a tile's per-point ``arrays`` at rows ``index`` of ``out``'s arrays of ``n`` rows
    (each made, zero, on its first tile)."""
    for name, a in arrays.items():
        if name not in out:
            out[name] = np.zeros((n, *a.shape[1:]), a.dtype)
        out[name][index] = a


def add_counters(total: dict, stats: dict) -> None:
    """Adds one tile's counters into ``total``: sums, and maxima for ``MAXIMA``; the block
    sides of Table II's levels (the same for every tile) are kept."""
    for key, value in stats.items():
        if key in MAXIMA:
            total[key] = max(total.get(key, 0), int(value))
        elif key == "levels":
            total[key] = value
        else:
            total[key] = total.get(key, 0) + value


def _render_points(shared: SharedRender, points: GatherPoints):
    """(radiance (n, 3), per-point arrays, counters) of one tile's gather points."""
    from .reference import brute_force

    stop = shared.stop
    tracer = shared.get_tracer()
    if stop.is_set():
        raise Stopped
    if shared.method == "brute":
        radiance, counters = brute_force(points, shared.materials, shared.vpls, tracer, shared.ray_offset,
                                         shared.min_distance, stop=stop)
        per_point = {"cut_size": np.full(len(points), len(shared.vpls), np.int32)}
        counters["time_estimate_s"] += counters["time_trace_s"]
    elif shared.method == "lightcuts":
        radiance, per_point, counters = lightcuts(points, shared.materials, shared.vpls, shared.get_forest(), tracer,
                                                  shared.cut, width=shared.width if shared.regions else None,
                                                  stop=stop)
    else:
        radiance, per_point, counters = coherent_lightcuts(points, shared.materials, shared.vpls, shared.get_forest(),
                                                           tracer, shared.cut, shared.width, shared.block,
                                                           min_block=shared.min_block, stop=stop)
    return radiance, per_point, counters


def run(shared: SharedRender, tiles: list[Tile], points: GatherPoints, workers: int,
        executor: Executor | None = None, report: dict | None = None):
    """Yields each tile's result as it finishes.

    ``executor`` None: ``workers`` threads of a pool owned by this call (1: in this thread);
    a ``dask.distributed.Client``: the tiles are tasks on its cluster (``cluster.py``), which
    puts what the statistics add into ``report``.
    At most ``IN_FLIGHT`` tasks per worker are handed out at a time. A failed tile raises
    ``RenderError`` naming it and its cause; the other tiles stop. On Ctrl-C (or the caller
    closing the generator) the tiles stop within a wave.
    """
    if is_dask_client(executor):
        from . import cluster

        yield from cluster.run(executor, shared, tiles, points, {} if report is None else report)
        return
    if executor is None and (workers == 1 or len(tiles) <= 1):
        for tile in tiles:
            yield _checked(lambda t=tile: render_tile(shared, t.task(points)), tile)
        return
    own = executor is None
    if own:
        executor = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="clc-tile")
    futures: dict[Future, Tile] = {}
    queue = iter(tiles)
    try:
        for tile in itertools.islice(queue, IN_FLIGHT * workers):
            futures[executor.submit(render_tile, shared, tile.task(points))] = tile
        pending = set(futures)
        while pending:
            done, pending = wait(pending, timeout=_POLL_S, return_when=FIRST_COMPLETED)
            for future in sorted(done, key=lambda f: futures[f].index):
                result = _checked(future.result, futures.pop(future))
                for tile in itertools.islice(queue, 1):  # keep the executor fed
                    future = executor.submit(render_tile, shared, tile.task(points))
                    futures[future] = tile
                    pending.add(future)
                yield result
    finally:  # a failed tile, Ctrl-C, or the caller gave up: stop the other tiles
        shared.stop.set()
        for future in futures:
            future.cancel()
        if own:
            executor.shutdown(wait=True)  # threads see the stop flag within a wave
        else:
            wait(futures, timeout=5.0)  # a foreign executor's running tiles: do not wait for ever


def is_dask_client(executor) -> bool:
    """Is ``executor`` a ``distributed.Client``? Asked without importing ``cluster`` (or Dask):
    a render on threads imports nothing more once it has started. (A Ctrl-C that lands
    inside an import that builds a dataclass leaves CPython 3.11 exiting by SIGINT, not
    with the CLI's status 130, however the KeyboardInterrupt was handled.)"""
    module = sys.modules.get("distributed")
    return executor is not None and module is not None and isinstance(executor, module.Client)


def _checked(call, tile: Tile):
    try:
        return call()
    except Stopped:
        raise
    except Exception as e:  # noqa: BLE001 - any failure in a tile fails the render, naming the tile
        raise RenderError(f"{tile.describe()} failed: {type(e).__name__}: {e}") from e
