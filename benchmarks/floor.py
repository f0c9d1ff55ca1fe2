"""The shadow-ray floor (issue #8): each render's time against embreex alone, same run.

Shadow rays are the irreducible work of every method here. The floor of a render is what
embreex alone needs for it: the embree scene's build (the BVH) plus tracing the render's
number of shadow rays, cast from the camera's hit points to VPLs that can light them (a
non-zero unoccluded contribution), built exactly as the core builds its rays (offset
origin, stopping ``ray_offset`` short of a positional VPL). Each point gets the rays toward
a random subset of the VPLs that light it, in point order, traced in batches of
``FLOOR_BATCH``. The floor is measured right after the render it is compared with.

For each scene and size: a Lightcuts render, its floor, a Coherent Lightcuts render, its
floor, on one thread (``--workers 1``); ``--repeat k`` keeps the fastest of k runs of
each. Times are wall seconds of the render (scene loading and VPL generation excluded; the
embree scene, camera rays, light trees and the L_a pre-pass included: each render gets a
freshly loaded scene, which has none of them cached). The split of each render's time:

* ``setup``: the embree scene, camera rays, light trees and the L_a pre-pass;
* ``trace``: the shadow rays in embreex (the same call the floor times);
* ``shading``: the representatives' M·G, the rays' set-up and the estimates' updates in the
  core;
* ``bounds``: error bounds, coherence tests, blocks' geometry and re-estimation;
* ``bookkeeping``: everything else in the tiles (heaps, cut updates, blocks' splits and
  hand-offs, the Python wave loop).

The core times its phases with the steady clock and splits the finer-grained ones by a
sample timed part by part (a point visit in 16, a block selection in 16: csrc/timing.hpp).

What the goal leaves for the core: ``goal × floor − setup − trace``, the time left for
shading, bounds and bookkeeping once the render has built its scene and traced its rays
(at its own rays/s), against what they take now (``core``), in seconds and nanoseconds a
shadow ray; the second table of floor.md. Where it is negative, no core reaches the goal.

Before a row is reported, both images are checked against brute force on every
``--stride``-th pixel: each pixel within its error bound (the sum over its cut of
max(L̂, U − L̂)), which a wrong cut or a wrong estimate would break.

    python benchmarks/floor.py                           # 320x240 and 640x480, three scenes
    python benchmarks/floor.py --quick                   # cornell-direct at 64x48
    python benchmarks/floor.py cornell-direct --sizes 320x240 --repeat 3

Writes OUT/floor.{csv,md} (OUT: benchmarks/results by default).
"""

from __future__ import annotations

import argparse
import csv
import tempfile
import time
from pathlib import Path

import numpy as np

from coherent_lightcuts import _core, load_scene, render, tolerances
from coherent_lightcuts.gather import camera_hits
from coherent_lightcuts.reference import brute_force
from coherent_lightcuts.render import material_arrays
from coherent_lightcuts.visibility import Tracer

#: The scenes of issue #8 (its Cornell box: the direct-only one).
SCENES = ["conference-diffuse", "statues-diffuse", "cornell-direct"]
SIZES = ["320x240", "640x480"]
QUICK = {"scenes": ["cornell-direct"], "sizes": ["64x48"]}
RESULTS = Path(__file__).parent / "results"
#: Rays per embreex call of the floor (a render's waves hold 5,000-10,000 rays; a call costs
#: ~10 us beyond its rays: docs/core-performance.md).
FLOOR_BATCH = 1 << 16
#: Goals of issue #8: render time / floor, one thread.
GOAL = {"lightcuts": 2.0, "coherent": 1.5}
#: The check against brute force: float slack of the bound (see tests/test_lightcuts.py).
RELATIVE_SLACK = 1e-5


class Floor:
    """The floor's rays for one scene: pairs (point, VPL) that can light, in point order."""

    def __init__(self, scene, seed: int = 0):
        self.scene = scene
        geo = scene.geometry
        self.tracer = Tracer(geo.vertices, geo.faces)
        self.points, self.direct = camera_hits(scene, self.tracer)
        self.materials = material_arrays(scene)
        self.vpls = scene.vpls()
        self.rng = np.random.default_rng(seed)
        # Mean number of VPLs that light a point, from a sample of points.
        sample = self.rng.choice(len(self.points), size=min(256, len(self.points)), replace=False)
        self.lit_per_point = len(self._pairs(np.sort(sample), len(self.vpls))["tfar"]) / max(len(sample), 1)

    def _pairs(self, index: np.ndarray, k: int, order: np.ndarray | None = None) -> dict:
        vpls = self.vpls.as_core()
        if order is not None:
            vpls = {key: np.ascontiguousarray(a[order]) for key, a in vpls.items()}
        return _core.all_pairs(self.points.subset(index).as_core(), self.materials, vpls, 0, k,
                               tolerances.MIN_COS_VIEW, 0.0, self.scene.ray_offset)

    def rays(self, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``count`` shadow rays: each point toward a random subset of the VPLs lighting it."""
        n, k = len(self.points), len(self.vpls)
        if count == 0 or n == 0:
            e = np.zeros((0, 3), np.float32)
            return e, e, np.zeros(0, np.float32)
        # Each point toward the lit VPLs among the first `take` of a random VPL order, with
        # `take` set so that the total slightly exceeds `count`; then `count` of them, in order.
        take = min(k, int(np.ceil(1.2 * k * count / max(n * self.lit_per_point, 1))) + 1)
        parts, total = [], 0
        step = max(1, (1 << 20) // take)
        while total < count:
            order = self.rng.permutation(k)
            for begin in range(0, n, step):
                p = self._pairs(np.arange(begin, min(n, begin + step)), take, order)
                parts.append((p["origin"], p["direction"], p["tfar"]))
                total += len(p["tfar"])
            take = k
        origin, direction, tfar = (np.concatenate([p[i] for p in parts]) for i in range(3))
        keep = np.sort(self.rng.choice(len(tfar), size=count, replace=False))
        return origin[keep], direction[keep], tfar[keep]

    def measure(self, count: int) -> dict:
        """Seconds to build the embree scene and to trace ``count`` rays (prepared untimed)."""
        origin, direction, tfar = self.rays(count)
        geo = self.scene.geometry
        t0 = time.perf_counter()
        tracer = Tracer(geo.vertices, geo.faces)
        t1 = time.perf_counter()
        for begin in range(0, count, FLOOR_BATCH):
            end = begin + FLOOR_BATCH
            tracer.occluded(origin[begin:end], direction[begin:end], tfar[begin:end])
        t2 = time.perf_counter()
        return {"bvh_s": t1 - t0, "trace_s": t2 - t1, "floor_s": t2 - t0}


def check_against_brute_force(floor: Floor, result, stride: int) -> None:
    """Every stride-th pixel (in x and y) within its error bound of brute force (over the
    floor's scene: its gather points, VPLs and tracer)."""
    scene, points = floor.scene, floor.points
    row, col = np.divmod(points.pixel, scene.camera.width)
    pick = np.flatnonzero((row % stride == 0) & (col % stride == 0))
    subset = points.subset(pick)
    exact, _ = brute_force(subset, floor.materials, floor.vpls, floor.tracer, scene.ray_offset,
                           scene.render.min_distance)
    seen = result.image.reshape(-1, 3)[subset.pixel].astype(np.float64) - floor.direct[subset.pixel]
    bound = result.maps["error_bound"].reshape(-1, 3)[subset.pixel]
    slack = RELATIVE_SLACK * np.maximum(np.abs(seen), np.abs(exact)) + 1e-30
    bad = np.abs(seen - exact) > bound + slack
    if bad.any():
        raise AssertionError(f"{scene.name} {result.stats['method']}: {int(bad.any(axis=1).sum())} of "
                             f"{len(pick)} checked pixels lie outside their error bound of brute force")


def split(stats: dict) -> dict:
    """The render's time in setup, trace, shading, bounds and bookkeeping (seconds)."""
    setup = stats["time_setup_s"]
    trace = stats["time_trace_s"]
    shading = stats["time_estimate_s"] - trace
    bounds = stats["time_error_s"]
    return {"setup_s": setup, "trace_s": trace, "shading_s": shading, "bounds_s": bounds,
            "bookkeeping_s": max(0.0, stats["time_total_s"] - setup - trace - shading - bounds)}


def core_budget(row: dict) -> dict:
    """The core's time now and what the goal leaves for it (seconds; may be negative)."""
    core = row["shading_s"] + row["bounds_s"] + row["bookkeeping_s"]
    return {"core_s": core, "core_budget_s": row["goal"] * row["floor_s"] - row["setup_s"] - row["trace_s"]}


def fresh(name: str, width: int, height: int):
    """The scene as loaded, with its VPLs: nothing derived from it yet (a scene keeps its
    tracer, trees, gather points and L_a for its next render, which would then skip them)."""
    scene = load_scene(name).with_resolution(width, height)
    scene.vpls()  # outside the timings (as scene loading)
    scene._derived.forget("tracer")  # which indirect VPLs are traced through: the render builds its own
    return scene


def measure(name: str, width: int, height: int, workers: int, repeat: int, stride: int) -> list[dict]:
    scene = fresh(name, width, height)
    floor = Floor(scene)
    best: dict[str, dict] = {}
    for _ in range(repeat):
        for method in ("lightcuts", "coherent"):
            result = render(fresh(name, width, height), method=method, workers=workers)
            s = result.stats
            f = floor.measure(s["shadow_rays"])
            if method not in best or s["time_total_s"] < best[method]["stats"]["time_total_s"]:
                best.setdefault(method, {}).update(result=result, stats=s)
            if "floor" not in best[method] or f["floor_s"] < best[method]["floor"]["floor_s"]:
                best[method]["floor"] = f
    rows = []
    for method, b in best.items():
        check_against_brute_force(floor, b["result"], stride)
        s, f = b["stats"], b["floor"]
        rows.append({
            "scene": name, "width": width, "height": height, "method": method,
            "time_s": s["time_total_s"], "floor_s": f["floor_s"], "ratio": s["time_total_s"] / f["floor_s"],
            "goal": GOAL[method], "shadow_rays": s["shadow_rays"], "cut_mean": s["cut_size_mean"],
            "floor_bvh_s": f["bvh_s"], "floor_trace_s": f["trace_s"],
            "floor_rays_per_s": s["shadow_rays"] / max(f["trace_s"], 1e-12),
            "render_rays_per_s": s["shadow_rays"] / max(s["time_trace_s"], 1e-12),
            **split(s),
        })
        rows[-1].update(core_budget(rows[-1]))
    lc, coh = rows
    coh["coh_over_lc"] = coh["time_s"] / lc["time_s"]
    lc["coh_over_lc"] = ""
    return rows


FIELDS = ["scene", "width", "height", "method", "time_s", "floor_s", "ratio", "goal", "coh_over_lc", "shadow_rays",
          "cut_mean", "floor_bvh_s", "floor_trace_s", "floor_rays_per_s", "render_rays_per_s", "setup_s", "trace_s",
          "shading_s", "bounds_s", "bookkeeping_s", "core_s", "core_budget_s"]


def write(rows: list[dict], args, load: str) -> None:
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "floor.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS)
        w.writeheader()
        w.writerows(rows)
    lines = [f"Render time against the shadow-ray floor (embreex alone: BVH build + the render's shadow rays), "
             f"{args.workers} thread(s), error 2%, max cut 1000, 16x16 blocks; fastest of {args.repeat}; "
             f"the core's {_core.build} build; load average at the start {load}.", "",
             "| scene | size | method | time (s) | floor (s) | × floor | goal | Coh./LC | rays | cut | "
             "setup | trace | shading | bounds | bookkeeping |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ratio = f"{r['coh_over_lc']:.2f}" if r["coh_over_lc"] != "" else ""
        t = r["time_s"]
        lines.append(f"| {r['scene']} | {r['width']}×{r['height']} | {r['method']} | {t:.2f} | {r['floor_s']:.2f} | "
                     f"{r['ratio']:.2f} | ≤ {r['goal']} | {ratio} | {r['shadow_rays'] / 1e6:.2f} M | {r['cut_mean']:.1f} | "
                     + " | ".join(f"{r[k] / t:.0%}" for k in ("setup_s", "trace_s", "shading_s", "bounds_s",
                                                            "bookkeeping_s")) + " |")
    lines += ["", "What the goal leaves for the core (shading, bounds, bookkeeping): goal × floor − setup − trace, "
              "against its time now; per shadow ray of the render.", "",
              "| scene | size | method | core now (s) | goal leaves (s) | now (ns/ray) | goal leaves (ns/ray) | "
              "core × faster needed |",
              "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        core, budget, ns = r["core_s"], r["core_budget_s"], 1e9 / max(r["shadow_rays"], 1)
        need = f"{core / budget:.1f}" if budget > 0 else "no core reaches it"
        lines.append(f"| {r['scene']} | {r['width']}×{r['height']} | {r['method']} | {core:.2f} | {budget:.2f} | "
                     f"{core * ns:.0f} | {budget * ns:.0f} | {need} |")
    (args.out / "floor.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main(argv: list[str] | None = None) -> None:
    import os

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenes", nargs="*", help=f"default: {' '.join(SCENES)} (--quick: cornell-direct)")
    p.add_argument("--sizes", nargs="+", help="WxH each (default: 320x240 640x480; --quick: 64x48)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--repeat", type=int, default=1, help="keep the fastest of this many runs of each")
    p.add_argument("--stride", type=int, default=8, help="brute-force check on every stride-th pixel")
    p.add_argument("--quick", action="store_true", help="a tiny run: cornell-direct at 64x48")
    p.add_argument("--out", type=Path, help="output folder (default: benchmarks/results; with --quick "
                   "a new temporary folder: a tiny run never replaces the committed figures)")
    p.add_argument("--quiet", action="store_true", help="print the table only")
    args = p.parse_args(argv)
    if args.out is None:
        args.out = Path(tempfile.mkdtemp(prefix="floor-quick-")) if args.quick else RESULTS
        print(f"writing to {args.out}")
    args.scenes = args.scenes or (QUICK["scenes"] if args.quick else SCENES)
    args.sizes = args.sizes or (QUICK["sizes"] if args.quick else SIZES)
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    # Imports and first-call costs (SciPy, the core's module) stay out of the first row.
    render(load_scene("cornell-direct"), method="coherent", width=16, height=12, workers=1)
    rows = []
    for name in args.scenes:
        for size in args.sizes:
            width, height = (int(v) for v in size.lower().split("x"))
            rows += measure(name, width, height, args.workers, args.repeat, args.stride)
            if not args.quiet:
                for r in rows[-2:]:
                    print(f"{name:20s} {size:8s} {r['method']:10s} {r['time_s']:6.2f} s  floor {r['floor_s']:6.2f} s  "
                          f"×{r['ratio']:.2f}", flush=True)
    write(rows, args, load)


if __name__ == "__main__":
    main()
