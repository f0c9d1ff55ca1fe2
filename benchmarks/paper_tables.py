"""Table I and Table II of the paper: Lightcuts against Coherent Lightcuts, same run.

For each scene variant, at 640x480, error 2%, max cut 1000, 16x16 initial blocks: a
Lightcuts render (cut sizes, time, time split, Table II optimal shares, rays per second of
its per-point waves) and a Coherent Lightcuts render (cut sizes, time, detected shares,
rays per second of its block batches, memory per block; the Table II detected shares from a
render of blocks split down to 2x2, as the paper's: ``min_block`` 2). Both run on one thread
by default, as the paper's single-core times; the ratio Coherent / Lightcuts is measured in
the same run. Each render gets a freshly loaded scene, so each pays for its own embree
scene, camera rays, light trees and L_a pre-pass (a scene keeps them for its next render). Before reporting, both images are checked against each other
(they must agree within the threshold on 99% of the pixels).

    python benchmarks/paper_tables.py                    # all seven variants (~2 min a pass; --repeat 3 took 6 min here)
    python benchmarks/paper_tables.py --repeat 3         # each time the fastest of 3 (a single run's ratio: up to ±0.07)
    python benchmarks/paper_tables.py cornell-direct --width 320 --height 240
    python benchmarks/paper_tables.py --quick --out /tmp/tables   # a tiny run: 64x48, cornell-direct and shirley6

Writes OUT/table1.{md,csv} and OUT/table2.{md,csv} (OUT: benchmarks/results by default).
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from floor import fresh  # noqa: E402  (a scene as loaded, VPLs generated, nothing else derived yet)

from coherent_lightcuts import _core, color, render  # noqa: E402

SCENES = ["shirley6", "conference", "conference-diffuse", "conference-diffuse-gi", "statues",
          "statues-diffuse", "cornell-direct"]
RESULTS = Path(__file__).parent / "results"
SIDES = (16, 8, 4, 2)
QUICK = {"scenes": ["cornell-direct", "shirley6"], "width": 64, "height": 48}


def fastest(a, b):
    """The faster of two renders (``a`` may be None)."""
    return b if a is None or b.stats["time_total_s"] < a.stats["time_total_s"] else a


def measure(name: str, width: int, height: int, block: int, workers: int, repeat: int = 1) -> dict:
    lc = coh = None
    for _ in range(repeat):  # the two methods in turn: a slow spell of the machine falls on both
        lc = fastest(lc, render(fresh(name, width, height), method="lightcuts", workers=workers))
        scene = fresh(name, width, height)
        coh = fastest(coh, render(scene, method="coherent", block=block, workers=workers))
    if coh.stats["adaptation_luminance"] != lc.stats["adaptation_luminance"]:  # seeded: the same pre-pass
        raise AssertionError(f"{name}: the two renders' L_a differ, so do their thresholds")
    # Table II's optimal shares need every pixel's refinements: tracked in a third render,
    # so that tracking them does not count in the Lightcuts time. Its detected shares come
    # from blocks split down to 2x2 as in the paper (min_block 2): the default, 4, makes no
    # block narrower than 4, so that its 2x2 column would repeat the 4x4 one.
    optimal = render(scene, method="lightcuts", workers=workers, optimal=True).stats["table2_optimal"]
    detected = render(scene, method="coherent", block=block, min_block=2, workers=workers).stats["table2_detected"]
    y_lc, y_coh = color.luminance(lc.image), color.luminance(coh.image)
    threshold = lc.stats["error"] * y_lc + lc.stats["floor_fraction"] * lc.stats["adaptation_luminance"]
    agree = float(np.mean(np.abs(y_coh - y_lc) <= threshold + 1e-12))
    if agree < 0.99:
        raise AssertionError(f"{name}: Coherent and Lightcuts images agree on only {agree:.1%} of the pixels")
    a, b = lc.stats, coh.stats
    busy = a["time_estimate_s"] + a["time_error_s"] + a["time_rest_s"]
    return {
        "scene": name, "polygons": a["polygons"], "lights": sum(v for k, v in a["vpls"].items() if k != "indirect"),
        "lc_cut": a["cut_size_mean"], "lc_time_s": a["time_total_s"],
        "coh_cut": b["cut_size_mean"], "coh_time_s": b["time_total_s"],
        "cut_diff": b["cut_size_mean"] / a["cut_size_mean"] - 1, "time_ratio": b["time_total_s"] / a["time_total_s"],
        "lc_estimate": a["time_estimate_s"] / busy, "lc_error": a["time_error_s"] / busy, "lc_rest": a["time_rest_s"] / busy,
        "lc_bound_evals": a["bound_evals"], "coh_bound_evals": b["bound_evals"],
        "lc_rays_per_s": a["shadow_rays"] / a["time_trace_s"], "coh_rays_per_s": b["shadow_rays"] / b["time_trace_s"],
        "block_memory_MB": b["block_memory_bytes"] / 2**20,
        "agree_within_threshold": agree,
        **{f"optimal_{s}": optimal[s] for s in SIDES},
        **{f"detected_{s}": detected[s] for s in SIDES},
    }


def write(rows: list[dict], args) -> None:
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    for name, keys in (("table1", [k for k in rows[0] if not k.startswith(("optimal", "detected"))]),
                       ("table2", ["scene"] + [f"optimal_{s}" for s in SIDES] + [f"detected_{s}" for s in SIDES])):
        with open(out / f"{name}.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)
    setting = (f"{args.width}x{args.height}, error 2%, max cut 1000, {args.block}x{args.block} initial blocks, "
               f"{args.workers} thread(s), the core's {_core.build} build; times are wall seconds of the render "
               f"(scene and VPLs excluded)" + (f", the fastest of {args.repeat} of each." if args.repeat > 1 else "."))
    t1 = [f"Table I. {setting}", "",
          "| scene | polygons | lights | LC cut | LC time (s) | Coh. cut | Coh. time (s) | cut | time | LC estimate | LC error | LC rest | rays/s LC | rays/s Coh. | MB/block |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        t1.append(f"| {r['scene']} | {r['polygons']:,} | {r['lights']:,} | {r['lc_cut']:.0f} | {r['lc_time_s']:.1f} | "
                  f"{r['coh_cut']:.0f} | {r['coh_time_s']:.1f} | {r['cut_diff']:+.1%} | ×{r['time_ratio']:.2f} | "
                  f"{r['lc_estimate']:.0%} | {r['lc_error']:.0%} | {r['lc_rest']:.0%} | {r['lc_rays_per_s'] / 1e6:.1f} M | "
                  f"{r['coh_rays_per_s'] / 1e6:.1f} M | {r['block_memory_MB']:.1f} |")
    t2 = [f"Table II. Share of the total cut common to s×s blocks of the Lightcuts image (optimal) and built "
          f"before the blocks of that size split (Coherent Lightcuts, detected; blocks split down to 2x2 as in the "
          f"paper: min_block 2), in %. {setting}", "",
          "| scene | " + " | ".join(f"opt. {s}" for s in SIDES) + " | " + " | ".join(f"det. {s}" for s in SIDES) + " |",
          "|---" * (1 + 2 * len(SIDES)) + "|"]
    for r in rows:
        t2.append(f"| {r['scene']} | " + " | ".join(f"{100 * r[f'optimal_{s}']:.0f}" for s in SIDES) + " | "
                  + " | ".join(f"{100 * r[f'detected_{s}']:.0f}" for s in SIDES) + " |")
    (out / "table1.md").write_text("\n".join(t1) + "\n")
    (out / "table2.md").write_text("\n".join(t2) + "\n")
    print("\n".join(t1) + "\n\n" + "\n".join(t2))


def main(argv: list[str] | None = None) -> None:
    from tqdm.auto import tqdm

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenes", nargs="*", help="default: all seven variants (--quick: cornell-direct shirley6)")
    p.add_argument("--width", type=int, help="default 640 (--quick: 64)")
    p.add_argument("--height", type=int, help="default 480 (--quick: 48)")
    p.add_argument("--block", type=int, default=16)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--repeat", type=int, default=1,
                   help="render each scene k times by each method, in turn, and keep the fastest of each")
    p.add_argument("--quick", action="store_true", help="a tiny run: 64x48, cornell-direct and shirley6")
    p.add_argument("--out", type=Path, help="output folder (default: benchmarks/results; with --quick "
                   "a new temporary folder: a tiny run never replaces the committed figures)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    if args.out is None:
        args.out = Path(tempfile.mkdtemp(prefix="paper_tables-quick-")) if args.quick else RESULTS
        print(f"writing to {args.out}")
    if args.repeat < 1:
        p.error(f"--repeat must be >= 1, got {args.repeat}")
    args.scenes = args.scenes or (QUICK["scenes"] if args.quick else SCENES)
    args.width = args.width or (QUICK["width"] if args.quick else 640)
    args.height = args.height or (QUICK["height"] if args.quick else 480)
    rows = []
    with tqdm(args.scenes, desc="paper tables", unit="scene", disable=args.quiet) as bar:
        for name in bar:
            bar.set_postfix_str(name, refresh=True)
            rows.append(measure(name, args.width, args.height, args.block, args.workers, args.repeat))
            r = rows[-1]
            bar.write(f"{name:22s} LC cut {r['lc_cut']:6.1f} {r['lc_time_s']:6.1f} s | Coh cut {r['coh_cut']:6.1f} "
                      f"{r['coh_time_s']:6.1f} s | ratio {r['time_ratio']:.2f}")
            write(rows, args)


if __name__ == "__main__":
    main()
