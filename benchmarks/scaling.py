"""Scaling with the number of VPLs: Lightcuts time, cut size and tree build from 10³ to 10⁶.

The conference room (diffuse variant) with its area light sampled by N VPLs (the scene's
area light with ``vpls`` replaced: a copy that derives everything afresh), N = 10³, 3·10³,
..., 10⁶, rendered by Lightcuts at 2% (max cut 1000) at a small resolution, 80x60 by
default, on one thread. Per N: the render's wall time (``time_s``: tree build, embree
scene, camera rays, L_a pre-pass and cuts), the tree build (``time_tree_build_s``), the cuts themselves
(``time_cuts_s``: shading, shadow rays and bounds, the render's ``time_estimate_s`` +
``time_error_s``), the mean cut size, shadow rays and bound evaluations. VPL generation is
outside the timings (as scene loading); an untimed warm-up render at the smallest N comes
first, so that the first row does not pay for imports and caches.

Before a row is reported, the Lightcuts image is checked against brute force over the
same N VPLs on a sparse grid of pixels (every ``--stride``-th in x and y): its mean relative
luminance error (direct radiance taken out) must stay below 5·a, a gross-failure check; the
value is in the row. The exponents k of time ∝ N^k and cut ∝ N^k are least-squares fits in
log–log over all N (Lightcuts' claim: sublinear, cut size growing roughly like log N).

    python benchmarks/scaling.py                         # 80x60, N = 1e3 ... 1e6 (~5 min)
    python benchmarks/scaling.py --quick                 # 40x30, N = 1e3, 1e4, 1e5

Writes OUT/scaling.csv, OUT/scaling.md and OUT/scaling.png (OUT: benchmarks/results).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

from coherent_lightcuts import color, load_scene, render
from coherent_lightcuts.gather import camera_hits
from coherent_lightcuts.reference import brute_force
from coherent_lightcuts.render import material_arrays
from coherent_lightcuts.visibility import Tracer

COUNTS = (1_000, 3_000, 10_000, 30_000, 100_000, 300_000, 1_000_000)
QUICK = {"width": 40, "height": 30, "counts": (1_000, 10_000, 100_000)}
RESULTS = Path(__file__).parent / "results"
ERROR = 0.02
FIELDS = ["scene", "vpls", "width", "height", "time_s", "time_tree_build_s", "time_cuts_s", "time_vpls_s",
          "cut_mean", "shadow_rays", "bound_evals", "max_cut_pixels", "checked_pixels", "rel_err_mean"]
FITS = [("time_s", "time (tree build included)"), ("time_cuts_s", "cuts: shading, shadow rays, bounds"),
        ("time_tree_build_s", "tree build"), ("cut_mean", "mean cut size")]


def with_vpls(scene, count: int):
    """A copy of the scene with its (first) area light sampled by ``count`` VPLs."""
    lights = [dataclasses.replace(scene.area_lights[0], vpls=count), *scene.area_lights[1:]]
    return dataclasses.replace(scene, area_lights=lights)


def measure(base, n: int, stride: int, workers: int, seed: int) -> dict:
    scene = with_vpls(base, n)
    t0 = time.perf_counter()
    vpls = scene.vpls(seed=seed)
    t_vpls = time.perf_counter() - t0
    lc = render(scene, method="lightcuts", error=ERROR, seed=seed, workers=workers)
    s = lc.stats

    tracer = Tracer(scene.geometry.vertices, scene.geometry.faces)
    points, direct = camera_hits(scene, tracer)
    row, col = np.divmod(points.pixel, scene.camera.width)
    subset = points.subset(np.flatnonzero((row % stride == stride // 2) & (col % stride == stride // 2)))
    exact, _ = brute_force(subset, material_arrays(scene), vpls, tracer, scene.ray_offset, scene.render.min_distance)
    y_exact = color.luminance(exact)
    seen = lc.image.reshape(-1, 3)[subset.pixel].astype(np.float64) - direct[subset.pixel]
    lit = y_exact > 0
    rel = np.abs(color.luminance(seen)[lit] - y_exact[lit]) / y_exact[lit]
    rel_mean = float(rel.mean()) if rel.size else 0.0
    if rel_mean > 5 * ERROR:
        raise AssertionError(f"{scene.name}, {n:,} VPLs: Lightcuts' mean relative error {rel_mean:.2%} against "
                             f"brute force on {len(subset)} pixels exceeds 5 x {ERROR:.0%}")
    return {"scene": scene.name, "vpls": len(vpls), "width": s["width"], "height": s["height"],
            "time_s": s["time_total_s"], "time_tree_build_s": s["time_tree_build_s"],
            "time_cuts_s": s["time_estimate_s"] + s["time_error_s"], "time_vpls_s": t_vpls,
            "cut_mean": s["cut_size_mean"], "shadow_rays": s["shadow_rays"], "bound_evals": s["bound_evals"],
            "max_cut_pixels": s["max_cut_pixels"], "checked_pixels": len(subset), "rel_err_mean": rel_mean}


def exponents(rows: list[dict]) -> dict[str, float]:
    """Least-squares slope of log(value) against log(N) for each fitted column."""
    n = np.log([r["vpls"] for r in rows])
    out = {}
    for key, _ in FITS:
        y = np.array([r[key] for r in rows], float)
        out[key] = float(np.polyfit(n, np.log(y), 1)[0]) if len(rows) >= 2 and np.all(y > 0) else float("nan")
    return out


def figure(rows: list[dict], fit: dict):
    """Log–log: the times (s) and the mean cut size against N, with the fitted exponents."""
    from matplotlib import ticker
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4.2), layout="constrained")
    ax_t, ax_c = fig.subplots(1, 2)
    n = np.array([r["vpls"] for r in rows], float)
    for key, label in FITS:
        ax = ax_c if key == "cut_mean" else ax_t
        ax.plot(n, [r[key] for r in rows], "o-", ms=4, label=f"{label}: N^{fit[key]:.2f}")
    ax_t.set(ylabel="seconds")
    ax_c.set(ylabel="clusters per pixel")
    for ax in (ax_t, ax_c):
        ax.set(xscale="log", yscale="log", xlabel="VPLs (N)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    plain = ticker.FuncFormatter(lambda v, _: f"{v:g}")  # the cut size spans less than a decade
    ax_c.yaxis.set_major_formatter(plain)
    ax_c.yaxis.set_minor_formatter(plain)
    r0 = rows[0]
    fig.suptitle(f"{r0['scene']}: Lightcuts {ERROR:.0%} against the number of VPLs, {r0['width']}x{r0['height']}, "
                 f"one process")
    return fig


def main(argv: list[str] | None = None) -> None:
    from tqdm.auto import tqdm

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="conference-diffuse")
    p.add_argument("--width", type=int, help="default 80 (--quick: 40)")
    p.add_argument("--height", type=int, help="default 60 (--quick: 30)")
    p.add_argument("--counts", type=int, nargs="+", help="VPL counts (default 1e3, 3e3, ..., 1e6)")
    p.add_argument("--stride", type=int, default=10, help="brute-force check on every stride-th pixel")
    p.add_argument("--quick", action="store_true", help="a tiny run: 40x30, N = 1e3, 1e4, 1e5")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data-dir", help="folder of external scene data")
    p.add_argument("--out", type=Path, help="output folder (default: benchmarks/results; with --quick "
                   "a new temporary folder: a tiny run never replaces the committed figures)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    if args.out is None:
        args.out = Path(tempfile.mkdtemp(prefix="scaling-quick-")) if args.quick else RESULTS
        print(f"writing to {args.out}")
    width = args.width or (QUICK["width"] if args.quick else 80)
    height = args.height or (QUICK["height"] if args.quick else 60)
    counts = sorted(args.counts or (QUICK["counts"] if args.quick else COUNTS))
    args.out.mkdir(parents=True, exist_ok=True)
    base = load_scene(args.scene, data_dir=args.data_dir).with_resolution(width, height)
    if not base.area_lights:
        raise SystemExit(f"{args.scene} has no area light whose VPL count could be varied")
    render(with_vpls(base, counts[0]), method="lightcuts", error=ERROR, seed=args.seed, workers=args.workers)
    render(with_vpls(base, counts[0]), method="lightcuts", error=ERROR, seed=args.seed, workers=args.workers)
    rows = []
    with tqdm(counts, desc="scaling", unit="render", disable=args.quiet) as bar:
        for n in bar:
            bar.set_postfix_str(f"{n:,} VPLs", refresh=True)
            rows.append(measure(base, n, args.stride, args.workers, args.seed))
    fit = exponents(rows)
    with open(args.out / "scaling.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS)
        w.writeheader()
        w.writerows(rows)
    lines = [f"Lightcuts {ERROR:.0%} on {args.scene}, {width}x{height}, {args.workers} thread(s); "
             f"times in wall seconds (VPL generation excluded).", "",
             "| VPLs | time (s) | tree build (s) | cuts (s) | cut mean | shadow rays | rel. err. (checked) |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['vpls']:,} | {r['time_s']:.2f} | {r['time_tree_build_s']:.2f} | {r['time_cuts_s']:.2f} | "
                     f"{r['cut_mean']:.1f} | {r['shadow_rays']:,} | {r['rel_err_mean']:.2%} ({r['checked_pixels']} px) |")
    lines += ["", "Fitted exponents k (value ∝ N^k, least squares in log–log over all N):", ""]
    lines += [f"- {label}: k = {fit[key]:.3f}" for key, label in FITS]
    (args.out / "scaling.md").write_text("\n".join(lines) + "\n")
    figure(rows, fit).savefig(args.out / "scaling.png", dpi=110)
    print("\n".join(lines))
    print(f"{args.out}: scaling.csv, scaling.md, scaling.png")


if __name__ == "__main__":
    main()
