"""Lightcuts against brute force on the built-in scenes (issue 3's benchmark).

For each scene: a full Lightcuts render, and brute force on a regular subset of its
pixels (every ``--stride``-th pixel in x and y) whose time is scaled to the whole image.
Both run on one thread here (``--workers 1``) so that the ratio compares like with like.
Relative error per pixel is |L_lc − L_brute| / L_brute in luminance, over the subset's
pixels with L_brute > 0; a mean above 5·a fails the run before anything is reported.
Results go to OUT/lightcuts.{md,csv} (``--out``, default benchmarks/results).

    python benchmarks/lightcuts.py                       # 640x480, the six scenes of SCENES
    python benchmarks/lightcuts.py cornell-direct --width 160 --height 120
    python benchmarks/lightcuts.py --quick --out /tmp/lc   # a tiny run: 64x48, cornell-direct and shirley6
"""

from __future__ import annotations

import argparse
import csv
import tempfile
import time
from pathlib import Path

import numpy as np

from coherent_lightcuts import color, load_scene, render
from coherent_lightcuts.gather import camera_hits
from coherent_lightcuts.reference import brute_force
from coherent_lightcuts.render import material_arrays

SCENES = ["cornell-direct", "shirley6", "conference", "conference-diffuse", "statues", "statues-diffuse"]
QUICK = {"scenes": ["cornell-direct", "shirley6"], "width": 64, "height": 48, "stride": 4}
RESULTS = Path(__file__).parent / "results"


def measure(name: str, width: int, height: int, stride: int, workers: int) -> dict:
    scene = load_scene(name).with_resolution(width, height)
    vpls = scene.vpls()
    lc = render(scene, method="lightcuts", workers=workers)

    tracer = scene.tracer()  # the render's (built once per scene)
    points, direct = camera_hits(scene, tracer)
    row, col = np.divmod(points.pixel, width)
    pick = np.flatnonzero((row % stride == 0) & (col % stride == 0))
    subset = points.subset(pick)
    t0 = time.perf_counter()
    exact, _ = brute_force(subset, material_arrays(scene), vpls, tracer, scene.ray_offset, scene.render.min_distance)
    brute_s = (time.perf_counter() - t0) * len(points) / max(len(pick), 1)

    # The image also holds what pixels see directly (emitters, environment): take it out.
    seen = lc.image.reshape(-1, 3)[subset.pixel].astype(np.float64)
    approx = seen - direct[subset.pixel]
    y_exact, y_lc = color.luminance(exact), color.luminance(approx)
    lit = y_exact > 0
    rel = np.abs(y_lc[lit] - y_exact[lit]) / y_exact[lit]
    # A gross-failure check before anything is reported (as scaling.py): a mean relative
    # error of 5·a means the cuts are broken, not merely coarse.
    if rel.size and rel.mean() > 5 * lc.stats["error"]:
        raise AssertionError(f"{name}: Lightcuts' mean relative error {rel.mean():.2%} against brute force "
                             f"exceeds 5 x the error setting {lc.stats['error']:.0%}")
    # The criterion itself: |error| <= T(L) = a·Y(L) + f·L_a at the exact L.
    s0 = lc.stats
    threshold = s0["error"] * y_exact + s0["floor_fraction"] * s0["adaptation_luminance"]
    over = float(np.mean(np.abs(y_lc - y_exact) > threshold))
    s = lc.stats
    busy = s["time_estimate_s"] + s["time_error_s"] + s["time_rest_s"]
    return {
        "scene": name, "polygons": s["polygons"], "vpls": len(vpls), "cut_mean": s["cut_size_mean"],
        "lightcuts_s": s["time_total_s"], "estimate": s["time_estimate_s"] / busy,
        "error": s["time_error_s"] / busy, "rest": s["time_rest_s"] / busy,
        "brute_s_scaled": brute_s, "ratio_lc_brute": s["time_total_s"] * s["workers"] / brute_s,
        "rel_err_mean": float(rel.mean()) if rel.size else 0.0,
        "rel_err_p99": float(np.percentile(rel, 99)) if rel.size else 0.0,
        "over_threshold": over,
        "max_cut_pixels": s["max_cut_pixels"], "shadow_rays": s["shadow_rays"],
        "tile_memory_MB": s["tile_memory_bytes_max"] / 2**20,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenes", nargs="*", help=f"default: {' '.join(SCENES)} (--quick: cornell-direct shirley6)")
    p.add_argument("--width", type=int, help="default 640 (--quick: 64)")
    p.add_argument("--height", type=int, help="default 480 (--quick: 48)")
    p.add_argument("--stride", type=int, help="brute force on every stride-th pixel (default 8, --quick: 4)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--quick", action="store_true", help="a tiny run: 64x48, cornell-direct and shirley6")
    p.add_argument("--out", type=Path, help="output folder (default: benchmarks/results; with --quick "
                   "a new temporary folder: a tiny run never replaces the committed figures)")
    args = p.parse_args()
    if args.out is None:
        args.out = Path(tempfile.mkdtemp(prefix="lightcuts-quick-")) if args.quick else RESULTS
        print(f"writing to {args.out}")
    args.scenes = args.scenes or (QUICK["scenes"] if args.quick else SCENES)
    args.width = args.width or (QUICK["width"] if args.quick else 640)
    args.height = args.height or (QUICK["height"] if args.quick else 480)
    args.stride = args.stride or (QUICK["stride"] if args.quick else 8)
    rows = []
    for name in args.scenes:
        rows.append(measure(name, args.width, args.height, args.stride, args.workers))
        r = rows[-1]
        print(f"{name:22s} cut {r['cut_mean']:7.1f}  LC {r['lightcuts_s']:7.1f} s  brute~{r['brute_s_scaled']:8.1f} s  "
              f"ratio {r['ratio_lc_brute']:.3f}  split {r['estimate']:.0%}/{r['error']:.0%}/{r['rest']:.0%}  "
              f"rel.err mean {r['rel_err_mean']:.4f} p99 {r['rel_err_p99']:.4f} over T {r['over_threshold']:.4f}",
              flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "lightcuts.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    lines = [f"Lightcuts vs brute force, {args.width}x{args.height}, error 2%, max cut 1000, "
             f"{args.workers} worker(s); brute force on every {args.stride}th pixel, scaled.", "",
             "| scene | polygons | VPLs | cut | LC time (s) | estimate | error | rest | LC/brute | rel. err. mean | p99 | error > T | max-cut px | tile MB |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['polygons']} | {r['vpls']} | {r['cut_mean']:.1f} | {r['lightcuts_s']:.1f} | "
                     f"{r['estimate']:.0%} | {r['error']:.0%} | {r['rest']:.0%} | {r['ratio_lc_brute']:.3f} | "
                     f"{r['rel_err_mean']:.4f} | {r['rel_err_p99']:.4f} | {r['over_threshold']:.2%} | "
                     f"{r['max_cut_pixels']} | {r['tile_memory_MB']:.1f} |")
    (args.out / "lightcuts.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
