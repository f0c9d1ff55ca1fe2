"""Tiles on a Dask cluster against one local thread: speed-up, overhead per tile, bytes shipped.

conference-diffuse-gi at 640x480, Coherent Lightcuts (the scene's settings: a = 2%, max cut
1000, 16x16 blocks), rendered

- locally on 1 thread: a first render (it builds the tracer, VPLs, trees, gather points and
  L_a, which the scene keeps) and a second one, the reference time; then on 2 threads, the
  parallelism of the cluster without Dask (what this machine gives two tiles at once);
- on a ``distributed.LocalCluster`` of 2 single-threaded worker processes on this machine:
  a first render (the scene shipped to both workers, each building its BVH) and a second
  one (nothing of the scene shipped: a frame of a turntable, a step of a sweep).

Before anything is reported, every image and map must equal the 1-thread render's bit for
bit. Reported: wall and CPU seconds (of every process taking part), the speed-up of the
second cluster render over 1 thread, the overhead per tile — in wall seconds against 1
thread, (2·T_cluster − T_1) / tiles, and against 2 threads, 2·(T_cluster − T_2) / tiles,
idle tail included; in CPU seconds; and from Dask's own task stream, the time a worker
waits between two tasks — Dask's idle CPU per second (a cost per second, not per tile), the
bytes shipped per render (pickled sizes: scene parts, tiles, results; and the loopback
traffic of the machine meanwhile, an upper bound that includes Dask's own messages and
anything else on lo), and the alternative to shipping the scene: a worker loading it from
its file and data directory and building the VPLs and trees itself (timed on a worker,
mesh cache warm).

Two cores are shared with whatever else runs: the load average is written beside the figures;
a speed-up near 2 needs a quiet machine (load below 1).

    python benchmarks/distributed.py            # conference-diffuse-gi 640x480 (~5 min on a quiet machine)
    python benchmarks/distributed.py --quick    # cornell 160x120 (under a minute)

Writes OUT/distributed.md and OUT/distributed.json (OUT: benchmarks/results).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

# This script is named as Dask's package: run as a script, its folder comes first on sys.path
# and would shadow that package.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

RESULTS = Path(__file__).parent / "results"
QUICK = {"scene": "cornell", "width": 160, "height": 120}


def _load_on_worker(name: str, data_dir: str | None, seed: int) -> float:
    """On a worker: what it would do instead of receiving the scene (the BVH it builds either way)."""
    from coherent_lightcuts import load_scene

    t0 = time.perf_counter()
    scene = load_scene(name, data_dir=data_dir)
    scene.vpls(seed)
    scene.light_trees(seed)
    return time.perf_counter() - t0


def _cpu_s() -> float:
    return time.process_time()


def _loopback_bytes() -> int | None:
    import psutil  # a dependency of distributed

    lo = [v for k, v in psutil.net_io_counters(pernic=True).items() if k == "lo" or k.startswith("lo")]
    return sum(v.bytes_sent for v in lo) if lo else None


def _same(a, b) -> bool:
    return a.image.tobytes() == b.image.tobytes() and a.maps.keys() == b.maps.keys() and all(
        a.maps[k].tobytes() == b.maps[k].tobytes() for k in a.maps)


def timed(call, client=None) -> dict:
    """Runs ``call()``; wall, CPU seconds of this process and of the workers, loopback bytes,
    and on a cluster Dask's task stream (when each task computed, on which worker)."""
    import contextlib

    from distributed import get_task_stream

    workers_cpu = (lambda: sum(client.run(_cpu_s).values())) if client else (lambda: 0.0)
    load, lo, cpu, wcpu = os.getloadavg()[0], _loopback_bytes(), _cpu_s(), workers_cpu()
    stream = get_task_stream(client=client) if client else contextlib.nullcontext()
    t0 = time.perf_counter()
    with stream as tasks:
        result = call()
    wall = time.perf_counter() - t0
    lo_after = _loopback_bytes()
    return {"result": result, "wall_s": wall, "cpu_s": _cpu_s() - cpu, "workers_cpu_s": workers_cpu() - wcpu,
            "loopback_bytes": None if lo is None else lo_after - lo, "load_before": load,
            "load_after": os.getloadavg()[0], "tasks": tasks.data if client else []}


def idle_cpu(client, seconds: float = 5.0) -> dict:
    """CPU milliseconds per second that Dask's processes spend with nothing to compute (their
    event loops: heartbeats, monitors): this process (client and scheduler), each worker."""
    cpu, workers = _cpu_s(), client.run(_cpu_s)
    time.sleep(seconds)
    after = client.run(_cpu_s)
    return {"client and scheduler": (_cpu_s() - cpu) / seconds * 1e3,
            "per worker": sum(after[w] - workers[w] for w in workers) / len(workers) / seconds * 1e3}


def task_gaps(tasks: list[dict]) -> dict:
    """From Dask's task stream of the render's tile tasks: per worker thread, the time
    between its first task's start and last task's end not spent computing a task (waiting
    for the next one, receiving its data), summed, and the tasks' own deserialization."""
    from coherent_lightcuts.cluster import KEY_PREFIX

    tiles = [t for t in tasks if str(t["key"]).startswith(KEY_PREFIX)]
    by_thread: dict = {}
    deserialize = 0.0
    for t in tiles:
        for s in t["startstops"]:
            if s["action"] == "compute":
                by_thread.setdefault((t["worker"], t.get("thread")), []).append((s["start"], s["stop"]))
            elif s["action"] == "deserialize":
                deserialize += s["stop"] - s["start"]
    gaps = sum(max(e for _, e in spans) - min(b for b, _ in spans) - sum(e - b for b, e in spans)
               for spans in by_thread.values())
    return {"tasks": len(tiles), "gaps_s": gaps, "deserialize_s": deserialize}


def main(argv: list[str] | None = None) -> None:
    from distributed import Client, LocalCluster

    from coherent_lightcuts import load_scene, render

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", help="default conference-diffuse-gi (--quick: cornell)")
    p.add_argument("--width", type=int, help="default 640 (--quick: 160)")
    p.add_argument("--height", type=int, help="default 480 (--quick: 120)")
    p.add_argument("--method", default="coherent", choices=["brute", "lightcuts", "coherent"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data-dir", help="folder of external scene data")
    p.add_argument("--quick", action="store_true", help="cornell at 160x120")
    p.add_argument("--out", type=Path, help="output folder (default: benchmarks/results; with --quick "
                   "a new temporary folder: a tiny run never replaces the committed figures)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    if args.out is None:
        args.out = Path(tempfile.mkdtemp(prefix="distributed-quick-")) if args.quick else RESULTS
        print(f"writing to {args.out}")
    name = args.scene or (QUICK["scene"] if args.quick else "conference-diffuse-gi")
    width = args.width or (QUICK["width"] if args.quick else 640)
    height = args.height or (QUICK["height"] if args.quick else 480)
    args.out.mkdir(parents=True, exist_ok=True)
    settings = dict(method=args.method, width=width, height=height, seed=args.seed, progress=not args.quiet)

    scene = load_scene(name, data_dir=args.data_dir)
    scene.vpls(args.seed)  # outside the timings, as scene loading
    scene._derived.forget("tracer")  # which indirect VPLs are traced through: the first render builds it
    runs = {"local 1 thread, first": timed(lambda: render(scene, workers=1, **settings))}
    runs["local 1 thread"] = timed(lambda: render(scene, workers=1, **settings))
    runs["local 2 threads"] = timed(lambda: render(scene, workers=2, **settings))
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                      silence_logs=40) as cluster, Client(cluster, set_as_default=False) as client:
        client.wait_for_workers(2)
        runs["cluster, first"] = timed(lambda: render(scene, executor=client, **settings), client)
        runs["cluster"] = timed(lambda: render(scene, executor=client, **settings), client)
        load_s = client.submit(_load_on_worker, name, args.data_dir, args.seed, pure=False).result()
        idle = idle_cpu(client)
    local = runs["local 1 thread"]["result"]
    for label, run in runs.items():
        if not _same(run["result"], local):
            raise AssertionError(f"{label}: the image or maps differ from the local render's")
    report = summary(runs, load_s, name, width, height, args.method)
    report["idle_cpu_ms_per_s"] = idle
    (args.out / "distributed.json").write_text(json.dumps(report, indent=2) + "\n")
    text = markdown(report)
    (args.out / "distributed.md").write_text(text + "\n")
    print(text)
    print(f"{args.out}: distributed.md, distributed.json")


def summary(runs: dict, load_s: float, name: str, width: int, height: int, method: str) -> dict:
    """The figures: T = wall seconds, C = CPU seconds of every process taking part."""
    info = runs["cluster"]["result"].stats["cluster"]
    tasks = info["tiles"]
    t1, t2, tc = (runs[k]["wall_s"] for k in ("local 1 thread", "local 2 threads", "cluster"))
    c1, c2 = runs["local 1 thread"]["cpu_s"], runs["local 2 threads"]["cpu_s"]
    cc = runs["cluster"]["cpu_s"] + runs["cluster"]["workers_cpu_s"]
    cluster_runs = ("cluster, first", "cluster")
    return {
        "scene": name, "width": width, "height": height, "method": method, "tiles": tasks,
        "tile_side": runs["cluster"]["result"].stats["tile_side"],
        "task_side": runs["cluster"]["result"].stats["task_side"],
        "time_s": {k: v["wall_s"] for k, v in runs.items()},
        "cpu_s": {k: v["cpu_s"] + v["workers_cpu_s"] for k, v in runs.items()},
        "load_average": {k: [round(v["load_before"], 2), round(v["load_after"], 2)] for k, v in runs.items()},
        "speed_up": t1 / tc,
        "speed_up_first": t1 / runs["cluster, first"]["wall_s"],
        "speed_up_threads": t1 / t2,
        "tile_s": t1 / tasks,
        "overhead_per_tile_s": (2 * tc - t1) / tasks,
        "overhead_share": 1 - t1 / (2 * tc),
        "overhead_per_tile_vs_threads_s": 2 * (tc - t2) / tasks,
        "overhead_share_vs_threads": 1 - t2 / tc,
        "cpu_overhead_per_tile_s": (cc - c1) / tasks,
        "cpu_overhead_per_tile_vs_threads_s": (cc - c2) / tasks,
        "cpu_overhead_share_vs_threads": 1 - c2 / cc,
        "task_stream": task_gaps(runs["cluster"]["tasks"]),
        "bytes_shipped": {k: runs[k]["result"].stats["cluster"]["bytes_shipped"] for k in cluster_runs},
        "loopback_bytes": {k: runs[k]["loopback_bytes"] for k in cluster_runs},
        "time_ship_s": {k: runs[k]["result"].stats["cluster"]["time_ship_s"] for k in cluster_runs},
        "load_on_worker_instead_s": load_s,
        "workers_used": {k: runs[k]["result"].stats["workers"] for k in cluster_runs},
        "identical": True,
    }


def markdown(r: dict) -> str:
    mb = 2 ** 20
    b1, b2 = r["bytes_shipped"]["cluster, first"], r["bytes_shipped"]["cluster"]
    lo1, lo2 = r["loopback_bytes"]["cluster, first"], r["loopback_bytes"]["cluster"]
    lo = (f"{lo1 / mb:.1f} MB and {lo2 / mb:.1f} MB" if lo1 is not None else "not measured")
    gap = r["task_stream"]["gaps_s"] / max(1, r["task_stream"]["tasks"])
    rows = "\n".join(f"| {k} | {r['time_s'][k]:.2f} | {r['cpu_s'][k]:.2f} | "
                     f"{r['load_average'][k][0]:.2f} → {r['load_average'][k][1]:.2f} |" for k in r["time_s"])
    return f"""{r['scene']} {r['width']}x{r['height']}, {r['method']}: 1 local thread against a LocalCluster of 2 \
single-threaded worker processes on this machine (and 2 local threads, the same parallelism without Dask); \
{r['tiles']} tasks of {r['task_side']}x{r['task_side']} pixels (the tiles below; each rendered as the threads' tiles \
of {r['tile_side']}x{r['tile_side']}). Every image and map equals the 1-thread render's, \
bit for bit. CPU: seconds of every process taking part (this one, with the scheduler; the workers).

| render | wall (s) | CPU (s) | load average (before → after) |
|---|---|---|---|
{rows}

- Speed-up over 1 local thread, second renders (scene kept on the workers): **{r['speed_up']:.2f}** \
(first cluster render, scene shipped and BVHs built: {r['speed_up_first']:.2f}; 2 local threads: \
{r['speed_up_threads']:.2f}, what this machine gives two tiles at once).
- Overhead per tile (a tile takes {r['tile_s']:.2f} s on 1 thread): (2·T_cluster − T_1 thread) / tiles = \
**{r['overhead_per_tile_s'] * 1e3:.0f} ms** wall ({r['overhead_share']:.1%} of the 2 workers' time, idle tail \
included); against 2 local threads, 2·(T_cluster − T_2 threads) / tiles = \
**{r['overhead_per_tile_vs_threads_s'] * 1e3:.0f} ms** ({r['overhead_share_vs_threads']:.1%}); in CPU seconds \
against 2 local threads {r['cpu_overhead_per_tile_vs_threads_s'] * 1e3:.0f} ms per tile \
({r['cpu_overhead_share_vs_threads']:.1%}), against 1 thread {r['cpu_overhead_per_tile_s'] * 1e3:.0f} ms. \
Dask's task stream: between two tasks a worker waited {gap * 1e3:.1f} ms on average (dispatch, receiving the \
tile), and spent {r['task_stream']['deserialize_s'] / max(1, r['task_stream']['tasks']) * 1e3:.1f} ms \
deserializing it. Idle, with nothing to compute, Dask's processes spend \
{r['idle_cpu_ms_per_s']['client and scheduler']:.0f} ms of CPU per second (client and scheduler) and \
{r['idle_cpu_ms_per_s']['per worker']:.0f} ms per worker (event loops: heartbeats, monitors), a cost per second, \
not per tile.
- Bytes shipped, first render: scene {b1['scene'] / mb:.1f} MB (triangles, VPLs and trees, a copy on each worker), \
tiles {b1['tiles'] / mb:.1f} MB (gather points and settings), results {b1['results'] / mb:.1f} MB; second render: \
scene {b2['scene'] / mb:.1f} MB, tiles {b2['tiles'] / mb:.1f} MB, results {b2['results'] / mb:.1f} MB. \
Loopback traffic of the machine during each: {lo}.
- Shipping the scene took {r['time_ship_s']['cluster, first']:.2f} s (sent to both workers, and the tasks' \
submission); a worker loading it from its file instead (scene, VPLs, trees; mesh cache warm) takes \
{r['load_on_worker_instead_s']:.2f} s, so the scene is shipped.
- Workers used: {r['workers_used']['cluster, first']} and {r['workers_used']['cluster']}."""


if __name__ == "__main__":
    main()
