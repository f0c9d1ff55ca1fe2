"""Do the glossy cubemaps pay (issue #8)? Coherent Lightcuts with and without them, same run.

A glossy block bounds its material term by the smaller of two bounds: the direct half-angle
bound from the box of view directions, and a 6x6-per-face cubemap of the glossy lobe built
once per block (``csrc/block_bounds.hpp``). Both are valid, so switching the cubemap off
changes only which clusters a block refines and when it splits, never the criterion each
pixel meets. For each glossy scene, the same gather points, VPLs and trees, one call over
the whole image (one thread), with ``cubemaps`` on and off: the core's wall time (fastest of
``--repeat``), bound evaluations (a cubemap counts its 216 cells), cubemaps built, shadow
rays, mean cut, blocks split and the share of the cut built in 16x16 blocks.

    python benchmarks/cubemaps.py                  # conference and statues at 320x240
    python benchmarks/cubemaps.py --quick          # conference at 48x36: a tiny run

Writes OUT/cubemaps.{csv,md} (OUT: benchmarks/results by default).
"""
from __future__ import annotations

import argparse
import csv
import tempfile
import time
from pathlib import Path


from coherent_lightcuts import load_scene
from coherent_lightcuts.cuts import CutSettings, coherent_lightcuts, floor_fraction
from coherent_lightcuts.gather import camera_hits
from coherent_lightcuts.light_tree import build_light_trees
from coherent_lightcuts.render import estimate_adaptation_luminance, material_arrays

SCENES = ["conference", "statues"]
RESULTS = Path(__file__).parent / "results"
QUICK = {"scenes": ["conference"], "width": 48, "height": 36}
FIELDS = ["scene", "width", "height", "cubemaps", "time_s", "bound_evals", "cubemaps_built", "shadow_rays",
          "cut_mean", "blocks_split", "built_16"]


def prepare(name: str, width: int, height: int):
    scene = load_scene(name).with_resolution(width, height)
    r = scene.render
    tracer = scene.tracer()
    points, _ = camera_hits(scene, tracer)
    materials = material_arrays(scene)
    vpls = scene.vpls(seed=r.seed)
    trees = build_light_trees(vpls, seed=r.seed)
    la = estimate_adaptation_luminance(points, materials, vpls, tracer, scene.ray_offset, r.seed,
                                       min_distance=r.min_distance)
    settings = CutSettings(error=r.error, floor=floor_fraction(r.error) * la, max_cut=r.max_cut,
                           ray_offset=scene.ray_offset, min_distance=r.min_distance)
    return scene, (points, materials, vpls, trees, tracer, settings, width, r.block)


def measure(name: str, width: int, height: int, repeat: int, quiet: bool = False) -> list[dict]:
    scene, args = prepare(name, width, height)
    if not any(m.glossy for m in scene.materials):
        raise SystemExit(f"{name}: no glossy material, the cubemaps are never built")
    rows = []
    for cubemaps in (True, False):
        best = None
        for _ in range(repeat):
            t0 = time.perf_counter()
            _, per_point, c = coherent_lightcuts(*args, cubemaps=cubemaps)
            elapsed = time.perf_counter() - t0
            best = elapsed if best is None else min(best, elapsed)
        levels = list(c["levels"])
        built16 = per_point["built_before_split"][:, levels.index(16)].sum() / per_point["cut_size"].sum()
        rows.append({"scene": name, "width": width, "height": height, "cubemaps": cubemaps, "time_s": best,
                     "bound_evals": c["bound_evals"], "cubemaps_built": c["cubemaps_built"],
                     "shadow_rays": c["shadow_rays"], "cut_mean": float(per_point["cut_size"].mean()),
                     "blocks_split": c["blocks_split"], "built_16": float(built16)})
        if not quiet:
            print(f"{name:12s} {width}x{height} cubemaps {'on ' if cubemaps else 'off'} {best:6.2f} s  "
                  f"bound evals {c['bound_evals']:>12,}  rays {c['shadow_rays']:>11,}  "
                  f"cut {rows[-1]['cut_mean']:.2f}", flush=True)
    return rows


def write(rows: list[dict], out: Path, repeat: int) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "cubemaps.csv", "w", newline="") as f:
        w = csv.DictWriter(f, FIELDS)
        w.writeheader()
        w.writerows(rows)
    lines = [f"Coherent Lightcuts on glossy scenes with and without the glossy cubemaps: one thread, the "
             f"scenes' settings, core wall time (fastest of {repeat}; camera rays, trees and L_a excluded). "
             "Ratios: off / on.", "",
             "| scene | size | time on (s) | time off (s) | time | bound evals | cubemaps | shadow rays | "
             "cut on | cut off | built in 16×16 on / off |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for on, off in zip(rows[::2], rows[1::2]):
        lines.append(f"| {on['scene']} | {on['width']}×{on['height']} | {on['time_s']:.2f} | {off['time_s']:.2f} | "
                     f"×{off['time_s'] / on['time_s']:.2f} | ×{off['bound_evals'] / on['bound_evals']:.2f} | "
                     f"{on['cubemaps_built']:,} | ×{off['shadow_rays'] / on['shadow_rays']:.3f} | "
                     f"{on['cut_mean']:.2f} | {off['cut_mean']:.2f} | {on['built_16']:.0%} / {off['built_16']:.0%} |")
    (out / "cubemaps.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenes", nargs="*", help=f"default: {' '.join(SCENES)}")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--repeat", type=int, default=2, help="keep the fastest of this many runs of each")
    p.add_argument("--quick", action="store_true", help="a tiny run: conference at 48x36")
    p.add_argument("--out", type=Path, help="output folder (default: benchmarks/results; with --quick "
                   "a new temporary folder: a tiny run never replaces the committed figures)")
    p.add_argument("--quiet", action="store_true", help="print the table only")
    args = p.parse_args(argv)
    if args.out is None:
        args.out = Path(tempfile.mkdtemp(prefix="cubemaps-quick-")) if args.quick else RESULTS
        print(f"writing to {args.out}")
    if args.quick:
        args.scenes, args.width, args.height, args.repeat = QUICK["scenes"], QUICK["width"], QUICK["height"], 1
    rows = [row for name in (args.scenes or SCENES) for row in measure(name, args.width, args.height, args.repeat,
                                                                          args.quiet)]
    write(rows, args.out, args.repeat)


if __name__ == "__main__":
    main()
