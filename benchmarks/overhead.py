"""Fixed costs and thread scaling (issue #7): threads over one shared scene.

Four measurements, each a ratio within one run:

* **threads**: the same render with 2 threads against 1, in one process, the scene's
  tracer, trees and gather points already built (what every render after the first pays);
  speed-up and per-core efficiency. Images of 1, 2 and 4 threads must be identical, byte
  for byte, before anything is reported.
* **fixed costs**: a 64x48 render of a loaded scene against the 320x240 render before it
  (which built the tracer and the trees), and against a warm 320x240 render.
* **cli**: the command line's fastest warm run (mesh cache filled by a first one; of
  ``--repeat``, at least 2) of a 160x120 render against its
  floor, a Python process that imports numpy and embreex, loads the triangles (one .npy),
  builds the BVH and traces the render's number of shadow rays from the camera's hit points
  to VPLs that can light them (``floor.Floor``), on one thread. The floor's time is its
  process's wall time less the loading of its prepared rays.
* **memory**: peak resident memory of a 2-thread render against a 1-thread render, each in
  a fresh process.

    python benchmarks/overhead.py             # conference-diffuse (needs the data directory)
    python benchmarks/overhead.py --quick     # cornell, small sizes

Writes OUT/overhead.{csv,md} (OUT: benchmarks/results by default).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from floor import Floor  # noqa: E402  (the floor's rays: camera hit points to VPLs that light them)

from coherent_lightcuts import load_scene, render  # noqa: E402

RESULTS = Path(__file__).parent / "results"
GOALS = {"threads_speedup": 1.7, "small_over_large": 0.12, "cli_over_floor": 2.5, "memory_ratio": 1.2}

#: The floor's process: what any renderer of these rays must do at the least.
FLOOR_SCRIPT = r"""
import sys, time
t0 = time.perf_counter()
import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh
vertices, faces = np.load(sys.argv[1]), np.load(sys.argv[2])
scene = rtcore_scene.EmbreeScene()
mesh = TriangleMesh(scene, vertices, faces)
t1 = time.perf_counter()
rays = np.load(sys.argv[3])
origin, direction, tfar = rays["origin"], rays["direction"], rays["tfar"]
t2 = time.perf_counter()
for begin in range(0, len(tfar), 1 << 16):
    end = begin + (1 << 16)
    scene.run(origin[begin:end], direction[begin:end], dists=tfar[begin:end].copy(), query="OCCLUDED")
t3 = time.perf_counter()
print(t3 - t0 - (t2 - t1))
"""

#: One render in a fresh process, its peak resident memory (kB) printed: on Linux VmHWM, the
#: process's own; ru_maxrss there also holds this (parent) process's peak at the spawn, and
#: reported it for both renders (597 MB and 597 MB where they take 346 MB and 361 MB).
MEMORY_SCRIPT = r"""
import resource, sys
from coherent_lightcuts import load_scene, render
scene = load_scene(sys.argv[1])
render(scene, method="coherent", width=int(sys.argv[2]), height=int(sys.argv[3]), workers=int(sys.argv[4]))
try:
    with open("/proc/self/status") as status:
        print(next(int(line.split()[1]) for line in status if line.startswith("VmHWM:")))
except (OSError, StopIteration):  # not Linux: ru_maxrss, in kB except on macOS (bytes)
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // (1024 if sys.platform == "darwin" else 1))
"""


def best_time(call, repeat: int) -> tuple[float, object]:
    best, result = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = call()
        best = min(best, time.perf_counter() - t0)
    return best, result


def threads(name: str, width: int, height: int, repeat: int) -> dict:
    scene = load_scene(name)
    first = render(scene, method="coherent", width=width, height=height, workers=1)  # builds what renders reuse
    images = {}
    for workers in (1, 2, 4):
        images[workers] = render(scene, method="coherent", width=width, height=height, workers=workers)
    for workers, result in images.items():
        assert result.image.tobytes() == first.image.tobytes(), f"{workers} threads: another image"
        for key, value in first.maps.items():
            assert np.array_equal(result.maps[key], value), f"{workers} threads: another {key} map"
    one, _ = best_time(lambda: render(scene, method="coherent", width=width, height=height, workers=1), repeat)
    two, _ = best_time(lambda: render(scene, method="coherent", width=width, height=height, workers=2), repeat)
    return {"threads_1_s": one, "threads_2_s": two, "threads_speedup": one / two, "per_core_efficiency": one / two / 2}


def fixed_costs(name: str, large: tuple[int, int], small: tuple[int, int], repeat: int) -> dict:
    scene = load_scene(name)
    t0 = time.perf_counter()
    render(scene, method="coherent", width=large[0], height=large[1])
    cold = time.perf_counter() - t0
    t_small, _ = best_time(lambda: render(scene, method="coherent", width=small[0], height=small[1]), 1)
    warm, _ = best_time(lambda: render(scene, method="coherent", width=large[0], height=large[1]), repeat)
    return {"large_first_s": cold, "large_warm_s": warm, "small_s": t_small, "small_over_large": t_small / cold,
            "small_over_large_warm": t_small / warm}


def cli(name: str, width: int, height: int, folder: Path, repeat: int) -> dict:
    command = [sys.executable, "-m", "coherent_lightcuts.cli", "render", name, "--method", "coherent",
               "--width", str(width), "--height", str(height), "--out", str(folder / "cli.exr"),
               "--stats", str(folder / "cli.json"), "--quiet"]
    subprocess.run(command, check=True, capture_output=True)  # fills the mesh cache
    # The fastest of `repeat` runs, as the floor's is of two: one run's wall time read
    # 2.14-2.51x the floor over three runs of this benchmark in an hour.
    wall, _ = best_time(lambda: subprocess.run(command, check=True, capture_output=True), max(repeat, 2))
    stats = json.loads((folder / "cli.json").read_text())

    scene = load_scene(name).with_resolution(width, height)
    np.save(folder / "vertices.npy", scene.geometry.vertices.astype(np.float32))
    np.save(folder / "faces.npy", scene.geometry.faces.astype(np.int32))
    origin, direction, tfar = Floor(scene).rays(stats["shadow_rays"])
    np.savez(folder / "rays.npz", origin=origin, direction=direction, tfar=tfar)
    floors = [float(subprocess.run([sys.executable, "-c", FLOOR_SCRIPT, str(folder / "vertices.npy"),
                                    str(folder / "faces.npy"), str(folder / "rays.npz")],
                                   check=True, capture_output=True, text=True).stdout) for _ in range(2)]
    floor = min(floors)
    return {"cli_wall_s": wall, "cli_floor_s": floor, "cli_over_floor": wall / floor,
            "cli_shadow_rays": stats["shadow_rays"]}


def memory(name: str, width: int, height: int) -> dict:
    peak = {w: int(subprocess.run([sys.executable, "-c", MEMORY_SCRIPT, name, str(width), str(height), str(w)],
                                  check=True, capture_output=True, text=True).stdout) for w in (1, 2)}
    return {"peak_1_MB": peak[1] / 1024, "peak_2_MB": peak[2] / 1024, "memory_ratio": peak[2] / peak[1]}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", nargs="?", default="conference-diffuse")
    p.add_argument("--quick", action="store_true", help="cornell at small sizes (seconds)")
    p.add_argument("--repeat", type=int, default=3, help="keep the fastest of this many renders")
    p.add_argument("--out", type=Path, help="output folder (default: benchmarks/results; with --quick "
                   "a new temporary folder: a tiny run never replaces the committed figures)")
    p.add_argument("--quiet", action="store_true", help="(no progress bars to silence)")
    args = p.parse_args(argv)
    if args.out is None:
        args.out = Path(tempfile.mkdtemp(prefix="overhead-quick-")) if args.quick else RESULTS
        print(f"writing to {args.out}")
    name = "cornell" if args.quick else args.scene
    large, small, cli_size = ((96, 72), (24, 18), (48, 36)) if args.quick else ((320, 240), (64, 48), (160, 120))
    repeat = 1 if args.quick else args.repeat
    load = os.getloadavg()
    row = {"scene": name, "cores": len(os.sched_getaffinity(0)), "load_at_start": f"{load[0]:.2f}"}
    row.update(threads(name, *large, repeat))
    row.update(fixed_costs(name, large, small, repeat))
    with tempfile.TemporaryDirectory() as folder:
        row.update(cli(name, *cli_size, Path(folder), repeat))
    row.update(memory(name, *large))
    write(row, large, small, cli_size, args.out)


def write(row: dict, large, small, cli_size, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "overhead.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row))
        w.writeheader()
        w.writerow({k: f"{v:.4g}" if isinstance(v, float) else v for k, v in row.items()})
    r = row
    lines = [
        f"Threads over one shared scene, {r['scene']}, Coherent Lightcuts, {r['cores']} cores "
        f"(load average {r['load_at_start']} at the start). Images of 1, 2 and 4 threads identical (checked).", "",
        "| measure | value | goal |", "|---|---|---|",
        f"| {large[0]}×{large[1]}, 2 threads vs 1 (warm) | ×{r['threads_speedup']:.2f} "
        f"({r['threads_1_s']:.2f} s → {r['threads_2_s']:.2f} s; {100 * r['per_core_efficiency']:.0f}% per core) "
        f"| ≥ ×{GOALS['threads_speedup']} |",
        f"| {small[0]}×{small[1]} / the first {large[0]}×{large[1]} render | {r['small_over_large']:.3f} "
        f"({r['small_s']:.3f} s / {r['large_first_s']:.2f} s; against a warm one {r['small_over_large_warm']:.3f}) "
        f"| ≤ {GOALS['small_over_large']} |",
        f"| CLI {cli_size[0]}×{cli_size[1]}, warm run / floor | {r['cli_over_floor']:.2f} "
        f"({r['cli_wall_s']:.2f} s / {r['cli_floor_s']:.2f} s; {r['cli_shadow_rays']:,} shadow rays) "
        f"| ≤ {GOALS['cli_over_floor']} |",
        f"| peak memory, 2 threads / 1 | {r['memory_ratio']:.3f} ({r['peak_2_MB']:.0f} MB / {r['peak_1_MB']:.0f} MB) "
        f"| ≤ {GOALS['memory_ratio']} |",
    ]
    (out / "overhead.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
