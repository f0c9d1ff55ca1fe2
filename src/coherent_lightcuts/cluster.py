"""Tiles on a Dask cluster: ``render(scene, executor=client)`` with a ``dask.distributed.Client``.

A Client is not a ``concurrent.futures.Executor`` (its futures live on a scheduler, its
workers are other processes, perhaps other machines), so it has this dispatch of its own.
``distributed`` is imported only here, and this module only when a Client is given.

What goes over the network for one render (measured: ``stats["cluster"]``):

- the scene's triangles (vertices, faces: 24 B per triangle and 12 B per vertex), pushed
  to every worker once per loaded scene and client (``Client.run``) and kept in each worker
  process, outside Dask's memory, for the scene's next renders (the ``KEPT`` most recent):
  Dask's active memory manager keeps one copy of data no task waits for, so scattered
  parts were copied from worker to worker by every later render. A worker that joins (or
  restarts) later gets them when its first tile finds them missing (``PartMissing``);
- the VPLs and light trees, likewise once per scene and seed (keyed by their content);
- per tile, its ``tiles.TileTask`` (the tile's gather points, about 60 B per pixel) and the
  render's settings (method, materials, cut settings: under 1 KB); back, the tile's radiance
  and per-point arrays.

Each worker process builds the embree BVH once per scene (``tiles._TRACERS``) and keeps it
and the trees across the tiles of a render and across renders of the scene. Workers read
nothing from disk: they need the same version of this package (checked before the first
render), not the scene's data directory. Shipping the scene is much cheaper than having
every worker load it and build the VPLs and trees again (``benchmarks/distributed.py``
measures both).

Faults: a worker that dies has its tiles rerun elsewhere by the scheduler (and the tiles
whose results it held); its replacement gets the scene parts with its first tile. Tiles
are deterministic, so the image is the same. A scheduler that cannot be reached
(a port with nothing on it, or with a server that never answers or speaks another protocol),
or one without workers, fails within Dask's connect timeout
(``distributed.comm.timeouts.connect``, default 30 s; e.g. the environment variable
``DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT=120s``). Ctrl-C (or any failure) cancels the
render's tasks on the scheduler and sets its stop flag on every worker, so running tiles
stop within a wave of shadow rays.
"""

from __future__ import annotations

import hashlib
import itertools
import pickle
import threading
import time
import uuid
import weakref
from collections import OrderedDict
import dataclasses
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from . import tiles
from .errors import RenderError

#: Scene parts (triangles; VPLs and trees) this process keeps on each cluster for later
#: renders, per kind: a turntable or a settings sweep of one scene ships it once.
KEPT = 2

#: The SharedRender fields that travel as scene parts; every other field (but the tracer
#: and the stop flag, which stay in their process) is the render's small settings.
_GEOMETRY = ("token", "vertices", "faces")
_LIGHTS = ("vpls", "trees")
_LOCAL = ("tracer", "stop")

#: Prefix of the keys of a render's tile tasks on the scheduler (its dashboard shows them).
KEY_PREFIX = "coherent-lightcuts-tile"


def connect(address: str, timeout: float | None = None):
    """A ``distributed.Client`` of the scheduler at ``address`` (e.g. ``tcp://10.0.0.5:8786``),
    or a ``RenderError`` in one line if it cannot be reached within ``timeout`` seconds
    (default: Dask's ``distributed.comm.timeouts.connect``)."""
    import asyncio

    distributed = _import_distributed()
    timeout = _connect_timeout() if timeout is None else timeout

    async def probe():  # a Client that fails to connect prints tracebacks when collected: look first
        comm = await distributed.comm.connect(address, timeout=timeout)
        await comm.close()

    try:
        # The whole exchange within the timeout: Dask's own bounds the connection, not the
        # handshake's reply, which a server that accepts and never answers would make wait forever.
        asyncio.run(asyncio.wait_for(probe(), timeout))
    except ValueError as e:
        raise RenderError(f"{address!r} is not a Dask scheduler address: {_one_line(e)}") from e
    except (OSError, TimeoutError) as e:
        raise RenderError(f"no Dask scheduler answered at {address} within {timeout:g} s (start one with "
                          f"`dask scheduler`; wait longer with DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT=60s)") from e
    except Exception as e:  # noqa: BLE001 - something else answered: its bytes are no Dask message
        raise RenderError(f"what answered at {address} is not a Dask scheduler ({type(e).__name__}: "
                          f"{_one_line(e)}); check the address and port") from e
    return distributed.Client(address, timeout=timeout, set_as_default=False)


# ----------------------------------------------------------------------------- the workers' side
def _aligned(value):
    """``value`` with every NumPy array in it aligned to its dtype (copied if it is not).

    Dask hands a worker the arrays it received as views into the network's frames, at any
    offset; the core refuses unaligned arrays (and embree wants aligned vertices). Walks
    dicts, lists, tuples and dataclasses; returns ``value`` itself if nothing was copied.
    """
    if isinstance(value, np.ndarray):
        return value if value.flags.aligned else value.copy()
    if isinstance(value, dict):
        items = {k: _aligned(v) for k, v in value.items()}
        return items if any(items[k] is not value[k] for k in value) else value
    if isinstance(value, (list, tuple)):
        items = [_aligned(v) for v in value]
        return type(value)(items) if any(a is not b for a, b in zip(items, value)) else value
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        changed = {f.name: a for f in fields(value) if f.init
                   and (a := _aligned(getattr(value, f.name))) is not getattr(value, f.name)}
        return dataclasses.replace(value, **changed) if changed else value
    return value


class _Part:
    """A scene part: unpickled (once per worker) with its arrays aligned."""

    def __reduce__(self):
        return _unpickled_part, (type(self), tuple(getattr(self, f.name) for f in fields(self)))


def _unpickled_part(cls, values):
    return cls(*(_aligned(v) for v in values))


@dataclass(frozen=True)
class _Geometry(_Part):
    token: str
    vertices: np.ndarray  # (v, 3) float32, metres
    faces: np.ndarray  # (f, 3) int32


@dataclass(frozen=True)
class _Lights(_Part):
    vpls: object  # vpl.VPLSet
    trees: list


#: Scene parts this worker process holds, by key, as clients pushed them (``_hold``): kept
#: outside Dask's memory, whose active memory manager drops all but one copy of data that no
#: task waits for (its ReduceReplicas policy), so that each later render would copy the scene
#: from worker to worker. The most recent ``_HELD_KEPT`` of each kind (clients drop theirs as
#: they forget them; this bounds what a client that died leaves behind).
_HELD: OrderedDict[str, object] = OrderedDict()
_HELD_LOCK = threading.Lock()
_HELD_KEPT = 8


class PartMissing(Exception):
    """A tile's worker does not hold a scene part: it joined, or restarted, after the part was
    pushed (or evicted it). The client pushes it there and submits the tile again."""

    def __init__(self, key: str, worker: str):
        super().__init__(key, worker)
        self.key, self.worker = key, worker

    def __str__(self) -> str:
        return f"worker {self.worker} does not hold the scene part {self.key}"


def _kind(key: str) -> str:
    return key.split("-")[2]  # coherent-lightcuts-KIND-...


def _hold(key: str, value) -> None:
    """Run on a worker (``Client.run``): keep a scene part."""
    with _HELD_LOCK:
        _HELD[key] = value
        _HELD.move_to_end(key)
        same = [k for k in _HELD if _kind(k) == _kind(key)]
        for old in same[:-_HELD_KEPT]:
            del _HELD[old]


def _drop(key: str) -> None:
    """Run on a worker: forget a scene part its client no longer keeps."""
    with _HELD_LOCK:
        _HELD.pop(key, None)


def _held(key: str):
    from distributed import get_worker

    with _HELD_LOCK:
        if key in _HELD:
            _HELD.move_to_end(key)
            return _HELD[key]
    raise PartMissing(key, get_worker().address)


#: Stop flags of the renders whose tiles this worker process ran, by render id (the most
#: recent ``_STOPS_KEPT``): set by ``_stop`` through ``Client.run``.
_STOPS: OrderedDict[str, threading.Event] = OrderedDict()
_STOPS_LOCK = threading.Lock()
_STOPS_KEPT = 64


def _stop_flag(render_id: str) -> threading.Event:
    with _STOPS_LOCK:
        if render_id not in _STOPS:
            _STOPS[render_id] = threading.Event()
            while len(_STOPS) > _STOPS_KEPT:
                _STOPS.popitem(last=False)
        return _STOPS[render_id]


def _stop(render_id: str) -> None:
    _stop_flag(render_id).set()


def _tile(geometry_key: str, lights_key: str, settings: dict, task: tiles.TileTask, render_id: str,
          code: str):
    """The task a worker runs: one tile, with the scene parts it holds (by key; ``PartMissing``
    if it has not got one). Returns the tile's result (``tiles.render_tile``) and the worker's
    address. ``code``: the client's ``fingerprint()`` (a worker that joined after the check
    runs the same code, or fails)."""
    from distributed import get_worker

    if code != fingerprint():
        raise RuntimeError(f"this worker runs coherent_lightcuts {fingerprint()}, the client {code}: "
                           f"install the same wheel on every machine")
    geometry, lights = _held(geometry_key), _held(lights_key)
    shared = tiles.SharedRender(**_aligned(settings), vertices=geometry.vertices, faces=geometry.faces,
                                token=geometry.token, vpls=lights.vpls, trees=lights.trees,
                                stop=_stop_flag(render_id))
    return tiles.render_tile(shared, _aligned(task)), get_worker().address


def fingerprint() -> str:
    """This package's version, a digest of its code (Python sources and the compiled core)
    and the versions of the libraries that shade and trace (NumPy, embreex): workers and the
    client must run the same, or images could differ silently. (One wheel installed on every
    machine, or one shared environment, gives the same; the same source compiled by another
    compiler may not.)"""
    global _FINGERPRINT
    if _FINGERPRINT is None:
        from importlib.metadata import version

        from . import __version__, _core

        digest = hashlib.sha256()
        package = Path(__file__).parent
        # Every build of the core (a worker may run another build than the client's: they
        # give the same floats), beside the one loaded (an editable install's are elsewhere).
        cores = sorted(Path(_core.__file__).parent.glob("_core_*"))
        for path in sorted(package.glob("*.py")) + cores:
            digest.update(path.name.encode() + b"\0" + path.read_bytes())
        _FINGERPRINT = (f"{__version__} ({digest.hexdigest()[:12]}; numpy {version('numpy')}, "
                        f"embreex {version('embreex')})")
    return _FINGERPRINT


_FINGERPRINT: str | None = None


def _prepare_worker() -> str:
    """Run on each worker before its first tile: import what tiles unpickle and run (so that
    the imports are not counted as shipping), and say which code the worker runs."""
    from . import light_tree, reference  # noqa: F401

    return fingerprint()


# ----------------------------------------------------------------------------- the client's side
#: How often one worker may be found without a scene part within one render (each time it
#: gets the part and its tile again) before the render gives up.
_RESHIPS = 3


def run(client, shared: tiles.SharedRender, planned: list[tiles.Tile], points, report: dict):
    """Yields each tile's result as it finishes on the cluster of ``client``, like
    ``tiles.run``; fills ``report`` with what the statistics add (``workers``, ``executor``,
    ``cluster``: the workers used, the time and bytes shipped)."""
    t0 = time.perf_counter()
    _check_workers(client)
    dispatch = _Dispatch(client, shared, points)
    dispatch.time_check = time.perf_counter() - t0
    yield from dispatch.run(planned)
    report.update(workers=len(dispatch.workers_used), executor="dask", cluster=dispatch.figures())


class _Dispatch:
    """One render's tiles on the cluster: at most ``tiles.IN_FLIGHT`` tasks per worker thread
    at a time (only those hold copies of their gather points, here and on the scheduler)."""

    def __init__(self, client, shared: tiles.SharedRender, points):
        self.client, self.points = client, points
        self.render_id = uuid.uuid4().hex[:16]
        self.parts = _Parts(client, shared)
        self.settings = {f.name: getattr(shared, f.name) for f in fields(shared)
                         if f.name not in _GEOMETRY + _LIGHTS + _LOCAL}
        self.code = fingerprint()
        self.futures: dict = {}  # future -> tile
        self.attempts: dict[int, int] = {}  # tile index -> submissions after the first
        self.missing: dict[str, int] = {}  # worker -> tiles it ran without a scene part
        self.workers_used: set[str] = set()
        self.time_check = self.time_submit = self.time_fetch = 0.0
        self.tiles = self.bytes_tiles = self.bytes_results = self.resubmitted = 0
        self._threads, self._threads_at = 1, -float("inf")

    def run(self, planned: list[tiles.Tile]):
        from distributed import as_completed

        self.tiles = len(planned)
        queue = iter(planned)
        finished = False
        try:
            pending = as_completed([self.submit(t) for t in itertools.islice(queue, self.in_flight())],
                                   loop=self.client.loop)
            for future in pending:
                result = self.result(future, pending)
                for tile in itertools.islice(queue, max(0, self.in_flight() - len(self.futures))):
                    pending.add(self.submit(tile))  # keep the workers fed
                if result is not None:
                    yield result
            finished = True
        finally:
            if not finished:  # Ctrl-C, a failed tile, or the caller gave up: stop the rest on the cluster
                _cancel(self.client, list(self.futures), self.render_id)

    def submit(self, tile: tiles.Tile):
        t0 = time.perf_counter()
        task = tile.task(self.points)
        used = (self.parts.geometry, self.parts.lights)
        attempt = self.attempts.get(tile.index, 0)
        future = self.client.submit(_tile, *used, self.settings, task, self.render_id, self.code, pure=False,
                                    key=f"{KEY_PREFIX}-{self.render_id}-{tile.index}-{attempt}")
        self.futures[future] = tile
        self.bytes_tiles += _pickled_size((self.settings, task))
        self.time_submit += time.perf_counter() - t0
        return future

    def result(self, future, pending):
        """The tile's result; None if it was submitted again (its scene part was lost)."""
        tile = self.futures.pop(future)
        t0 = time.perf_counter()
        try:
            result, worker = future.result()
        except PartMissing as e:
            self.missing[e.worker] = self.missing.get(e.worker, 0) + 1
            if self.missing[e.worker] > _RESHIPS:
                raise RenderError(f"{tile.describe()}: Dask worker {e.worker} still does not hold the scene after "
                                  f"it was sent {_RESHIPS} times") from e
            self.parts.push([e.worker], lost=True)
            self.attempts[tile.index] = self.attempts.get(tile.index, 0) + 1
            pending.add(self.submit(tile))
            self.resubmitted += 1
            return None
        except Exception as e:  # noqa: BLE001 - a failed tile fails the render, naming the tile
            raise RenderError(f"{tile.describe()} failed on the Dask cluster: {type(e).__name__}: "
                              f"{_one_line(e)}") from e
        finally:
            future.release()  # the result may leave the worker's memory
        self.time_fetch += time.perf_counter() - t0
        self.workers_used.add(worker)
        self.bytes_results += _pickled_size(result)
        return result

    def in_flight(self) -> int:
        """Tasks to keep on the cluster: ``IN_FLIGHT`` per worker thread (asked every 2 s:
        workers come and go)."""
        if time.monotonic() - self._threads_at > 2.0:
            self._threads = max(1, sum(self.client.nthreads().values()))
            self._threads_at = time.monotonic()
        return tiles.IN_FLIGHT * self._threads

    def figures(self) -> dict:
        return {
            "scheduler": self.client.scheduler.address,
            "workers_used": sorted(self.workers_used),
            "tiles": self.tiles,
            "tiles_resubmitted": self.resubmitted,
            "time_check_s": self.time_check,
            "time_ship_s": self.parts.time_s + self.time_submit,
            "time_fetch_s": self.time_fetch,
            "bytes_shipped": {"scene": self.parts.bytes, "tiles": self.bytes_tiles, "results": self.bytes_results},
            "scene_reused": self.parts.reused,
        }


def _cancel(client, futures: list, render_id: str) -> None:
    """Forget the render's tasks on the scheduler, and stop its running tiles (a running task
    cannot be cancelled in Dask: its worker sets the render's stop flag, seen within a wave)."""
    try:
        client.cancel(futures)
        client.run(_stop, render_id, on_error="ignore")
    except Exception:  # noqa: BLE001 - the scheduler is gone: nothing is left running there
        pass


class _Parts:
    """The keys of the scene parts that tiles of this render read, pushed to every worker that
    this process has not pushed them to (``_hold``, through ``Client.run``: one copy a worker,
    straight from here)."""

    def __init__(self, client, shared: tiles.SharedRender):
        from dask.base import tokenize

        t0 = time.perf_counter()
        self._client = client
        lights = _Lights(*(getattr(shared, n) for n in _LIGHTS))
        self.geometry = f"coherent-lightcuts-geometry-{shared.token}"
        self.lights = f"coherent-lightcuts-lights-{tokenize(lights)}"  # (by content: VPLs and trees of a seed)
        self._values = {self.geometry: _Geometry(*(getattr(shared, n) for n in _GEOMETRY)), self.lights: lights}
        self.time_s, self.bytes = 0.0, 0
        self.reused = {"geometry": True, "lights": True}
        workers = set(client.scheduler_info(n_workers=-1)["workers"])
        kept = _pushed(client)
        for holders in kept.values():
            holders &= workers  # (a worker that left comes back under another address)
        for key in self._values:
            kept.setdefault(key, set())
            kept.move_to_end(key)
            same = [k for k in kept if _kind(k) == _kind(key)]
            for old in same[:-KEPT]:  # this process forgets it: so do the workers
                holders = kept.pop(old)
                if holders:
                    client.run(_drop, old, workers=sorted(holders), on_error="ignore")
        self.time_s += time.perf_counter() - t0
        self.push(sorted(workers))

    def push(self, workers: list[str], lost: bool = False) -> None:
        """Each part to those of ``workers`` that have not got it from this process (``lost``:
        they said they had not)."""
        t0 = time.perf_counter()
        kept = _pushed(self._client)
        for key, value in self._values.items():
            holders = kept.setdefault(key, set())  # (another render of this process may have dropped it)
            if lost:
                holders.difference_update(workers)
            missing = sorted(set(workers) - holders)
            if not missing:
                continue
            self.reused[_kind(key)] = False
            answers = self._client.run(_hold, key, value, workers=missing, on_error="return")
            done = [w for w, answer in answers.items() if not isinstance(answer, BaseException)]
            holders.update(done)  # (a worker that failed to take it says so with its first tile)
            self.bytes += _pickled_size(value) * len(done)
        self.time_s += time.perf_counter() - t0


#: Scene parts this process pushed to each cluster, by client id: key -> the workers that
#: took it (the ``KEPT`` most recent of each kind).
_PUSHED: dict[str, OrderedDict] = {}


def _pushed(client) -> OrderedDict:
    if client.id not in _PUSHED:
        _PUSHED[client.id] = OrderedDict()
        weakref.finalize(client, _PUSHED.pop, client.id, None)  # (a new client pushes anew)
    return _PUSHED[client.id]


def check_client(client) -> None:
    """Before a render's set-up: the client is open and synchronous, and its scheduler has a
    worker running this package's code (else the BVH, trees and L_a would be built in vain)."""
    if client.asynchronous:
        raise ValueError("executor: render() waits for its tiles; pass a Client made with asynchronous=False")
    if client.status != "running":
        raise ValueError(f"executor: the Dask client is {client.status}; pass an open one "
                         f"(cluster.connect(address) or distributed.Client)")
    _check_workers(client)


def _check_workers(client) -> None:
    """At least one worker within the connect timeout, each running this package's code
    (asked again as a render's tiles go out: workers come and go)."""
    distributed = _import_distributed()
    timeout = _connect_timeout()
    try:
        client.wait_for_workers(1, timeout=timeout)
    except (TimeoutError, distributed.TimeoutError, OSError) as e:
        raise RenderError(f"the Dask scheduler at {client.scheduler.address} has no workers after {timeout:g} s "
                          f"(start some with `dask worker {client.scheduler.address}`; wait longer with "
                          f"DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT=60s)") from e
    mine = fingerprint()
    theirs = client.run(_prepare_worker, on_error="return")
    wrong = {w: v for w, v in theirs.items() if v != mine}
    if wrong:
        worker, value = next(iter(wrong.items()))
        found = f"{type(value).__name__}: {_one_line(value)}" if isinstance(value, BaseException) else value
        raise RenderError(f"Dask worker {worker} (and {len(wrong) - 1} more) does not run this process's "
                          f"coherent_lightcuts {mine}: it has {found}; install the same wheel on every machine")


def _pickled_size(obj) -> int:
    """Bytes of ``obj`` pickled as Dask sends it (protocol 5, arrays out of band, not copied)."""
    buffers: list[pickle.PickleBuffer] = []
    head = pickle.dumps(obj, protocol=5, buffer_callback=buffers.append)
    return len(head) + sum(b.raw().nbytes for b in buffers)


def _connect_timeout() -> float:
    import dask.config
    from dask.utils import parse_timedelta

    return float(parse_timedelta(dask.config.get("distributed.comm.timeouts.connect"), default="s"))


def _import_distributed():
    try:
        import distributed
    except ImportError as e:
        raise RenderError('rendering on a Dask cluster needs Dask\'s distributed: '
                          'pip install "coherent_lightcuts[distributed]"') from e
    return distributed


def _one_line(e) -> str:
    return " ".join(str(e).split())
