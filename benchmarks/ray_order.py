"""Does the order of a wave's shadow rays matter to embreex (issue #8)?

The core emits each wave's rays point by point: for Lightcuts the rays of one gather point
together, points in tile order; for Coherent Lightcuts a block's rays together (one
representative, the block's points in order), then the per-point cuts' rays. This records
every wave of a one-thread render of each method (the render's own waves: the scene's
tracer is wrapped while it renders, after a first render that leaves the L_a pre-pass
done) and traces the same waves again through that tracer,
each wave in one embreex call:

* ``emitted``: as the core emits them;
* ``by target``: the rays toward one representative together (sorted by their end point,
  stable, so by point within a target);
* ``by direction``: sorted by a 4x4x4 grid of the direction's components, stable;
* ``shuffled``: a random order (how much order matters at all);

and, to split a render's tracing against ``floor.py``'s (which traces other rays, toward
random VPLs that light a point, in calls of 65,536):

* ``in the render``: the rays per second of the render's own tracing (``time_trace_s`` of a
  render of the same waves, unwrapped), where the core's work runs between the calls;
* ``batched``: the same rays in emitted order, in calls of ``BATCH`` as the floor's.

The permutations are computed outside the timings (a renderer would pay for them too), and
every order must give the same answers as the emitted one before a row is reported. Rays
per second are the fastest of ``--repeat`` passes over all waves; ratios are to the emitted
order of the same run.

    python benchmarks/ray_order.py                 # conference-diffuse, statues-diffuse, cornell-direct at 320x240
    python benchmarks/ray_order.py --quick         # cornell-direct at 64x48

Writes OUT/ray_order.{csv,md} (OUT: benchmarks/results by default).
"""
from __future__ import annotations

import argparse
import csv
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from coherent_lightcuts import load_scene, render

SCENES = ["conference-diffuse", "statues-diffuse", "cornell-direct"]
METHODS = ["lightcuts", "coherent"]
RESULTS = Path(__file__).parent / "results"
QUICK = {"scenes": ["cornell-direct"], "width": 64, "height": 48}
ORDERS = ("emitted", "by target", "by direction", "shuffled")
#: Rays per call of the ``batched`` row: floor.py's FLOOR_BATCH.
BATCH = 1 << 16
FIELDS = ["scene", "width", "height", "method", "order", "waves", "rays", "rays_per_s", "ratio"]


def recorded_waves(scene, method: str) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Every wave (origin, direction, tfar) of a one-thread render, as the core emitted it."""
    tracer = scene.tracer()
    waves = []

    def occluded(origin, direction, tfar):
        waves.append((np.array(origin), np.array(direction), np.array(tfar)))
        return type(tracer).occluded(tracer, origin, direction, tfar)

    tracer.occluded = occluded  # this instance only, for this render
    try:
        render(scene, method=method, workers=1)
    finally:
        del tracer.occluded
    return waves


def orders(origin: np.ndarray, direction: np.ndarray, tfar: np.ndarray, rng) -> dict:
    """Permutations of one wave's rays (None: as emitted)."""
    finite = np.isfinite(tfar)
    end = np.where(finite[:, None], origin + direction * np.where(finite, tfar, 0)[:, None], direction)
    cell = np.clip(np.floor((direction + 1) * 2), 0, 3).astype(np.int64) @ np.array([16, 4, 1])
    return {
        "emitted": None,
        "by target": np.lexsort((end[:, 2], end[:, 1], end[:, 0], finite)),
        "by direction": np.argsort(cell, kind="stable"),
        "shuffled": rng.permutation(len(tfar)),
    }


def measure(name: str, width: int, height: int, repeat: int, seed: int = 0) -> list[dict]:
    scene = load_scene(name).with_resolution(width, height)
    # The tiles' waves alone: the scene keeps its L_a from this first render, whose pre-pass
    # would otherwise be recorded as one more (large) wave.
    render(scene, method="lightcuts", workers=1)
    rows = []
    for method in METHODS:
        waves = recorded_waves(scene, method)
        tracer = scene.tracer()
        rng = np.random.default_rng(seed)
        prepared = [(w, orders(*w, rng)) for w in waves]
        reference = [tracer.occluded(*w) for w in waves]
        rays = sum(len(w[2]) for w in waves)
        speeds = {}
        for order in ORDERS:
            batches = [(w if ps[order] is None else tuple(a[ps[order]] for a in w), ps[order]) for w, ps in prepared]
            best = np.inf
            for _ in range(repeat):
                t0 = time.perf_counter()
                answers = [tracer.occluded(*b) for b, _ in batches]
                best = min(best, time.perf_counter() - t0)
            for (_, p), got, want in zip(batches, answers, reference):
                if p is not None:
                    got = got[np.argsort(p)]
                if not np.array_equal(got, want):
                    raise AssertionError(f"{name} {method}: the {order} order changed the answers")
            speeds[order] = rays / best
        speeds["in the render"] = rays / own_trace_s(scene, method, rays)
        speeds["batched"] = rays / batched_s(tracer, waves, reference, repeat)
        for order, speed in speeds.items():
            rows.append({"scene": name, "width": width, "height": height, "method": method, "order": order,
                         "waves": len(waves), "rays": rays, "rays_per_s": speed,
                         "ratio": speed / speeds["emitted"]})
    return rows


def own_trace_s(scene, method: str, rays: int) -> float:
    """Seconds the render spends in its tracer, rendered again without the recording wrapper."""
    stats = render(scene, method=method, workers=1).stats
    if stats["shadow_rays"] != rays:
        raise AssertionError(f"{method}: {stats['shadow_rays']} rays rendered again, {rays} recorded")
    return stats["time_trace_s"]


def batched_s(tracer, waves, reference, repeat: int) -> float:
    """Seconds to trace every wave's rays in emitted order, in calls of BATCH rays."""
    origin, direction, tfar = (np.concatenate([w[i] for w in waves]) for i in range(3))
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        answers = [tracer.occluded(origin[b:b + BATCH], direction[b:b + BATCH], tfar[b:b + BATCH])
                   for b in range(0, len(tfar), BATCH)]
        best = min(best, time.perf_counter() - t0)
    if not np.array_equal(np.concatenate(answers), np.concatenate(reference)):
        raise AssertionError("the batched calls changed the answers")
    return best


def write(rows: list[dict], args, load: str) -> None:
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "ray_order.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS)
        w.writeheader()
        w.writerows(rows)
    lines = [f"Shadow rays per second of a render's recorded waves traced in other orders (one embreex call a "
             f"wave), in the render itself and in calls of {BATCH:,} (one thread; fastest of {args.repeat}; load "
             f"average at the start {load}). Ratio: to the order the core emits, same run.", "",
             "| scene | size | method | order | waves | rays | M rays/s | ratio |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['width']}×{r['height']} | {r['method']} | {r['order']} | {r['waves']} | "
                     f"{r['rays'] / 1e6:.2f} M | {r['rays_per_s'] / 1e6:.2f} | {r['ratio']:.2f} |")
    (args.out / "ray_order.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenes", nargs="*", help=f"default: {' '.join(SCENES)} (--quick: cornell-direct)")
    p.add_argument("--size", default="320x240", help="WxH (default 320x240; --quick: 64x48)")
    p.add_argument("--repeat", type=int, default=3, help="keep the fastest of this many passes of each order")
    p.add_argument("--quick", action="store_true", help="a tiny run: cornell-direct at 64x48")
    p.add_argument("--out", type=Path, help="output folder (default: benchmarks/results; with --quick "
                   "a new temporary folder: a tiny run never replaces the committed figures)")
    p.add_argument("--quiet", action="store_true", help="print the table only")
    args = p.parse_args(argv)
    if args.out is None:
        args.out = Path(tempfile.mkdtemp(prefix="ray_order-quick-")) if args.quick else RESULTS
        print(f"writing to {args.out}")
    scenes = args.scenes or (QUICK["scenes"] if args.quick else SCENES)
    width, height = ((QUICK["width"], QUICK["height"]) if args.quick and args.size == "320x240"
                     else (int(v) for v in args.size.lower().split("x")))
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    rows = []
    for name in scenes:
        rows += measure(name, width, height, args.repeat)
        if not args.quiet:
            print(f"{name}: done", flush=True)
    write(rows, args, load)


if __name__ == "__main__":
    main()
