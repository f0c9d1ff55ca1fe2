"""VPL convergence: which error dominates, the VPLs' or the cut's?

For the Cornell box, brute force with N = 10², 10³, 10⁴, 10⁵ VPLs on its area light (the
scene's area light with ``vpls`` replaced), and the difference of each
image from the 10⁵ one, in luminance over the gather points, without the radiance the
pixels see directly (the luminaire: the same in every image):

* ``rel_rms``: sqrt(Σ (Y_N − Y_ref)²) / sqrt(Σ Y_ref²), the relative RMS difference;
* ``rel_err_mean``: the mean of |Y_N − Y_ref| / Y_ref over the points with Y_ref > 0,
  the measure of the tradeoff study (``benchmarks/tradeoff.py``).

The reference has an error of its own: ``reference_self`` rows compare it with a 10⁵ VPL
image of another seed (their difference, /√2, estimates the error of one such image). For
comparison, the same run renders Lightcuts at 2% with the scene's own 1000 VPLs against
brute force over those VPLs (``lightcuts`` row): where the VPL error at N = 1000 is larger
than that, the VPLs, not the cut, limit the image's accuracy. The resolution is small so
that 10⁵ VPLs stay affordable (64x48: 3.1·10⁸ point-VPL pairs, of which the lit ones,
1.5·10⁸, cost a shadow ray each).

    python benchmarks/vpl_convergence.py                     # 64x48, N up to 1e5
    python benchmarks/vpl_convergence.py --quick             # 32x24, N up to 1e4

Writes OUT/vpl_convergence.csv and OUT/vpl_convergence.png (OUT: benchmarks/results).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import tempfile
from pathlib import Path

import numpy as np

from coherent_lightcuts import color, load_scene, render
from coherent_lightcuts.gather import camera_hits
from coherent_lightcuts.visibility import Tracer

COUNTS = (100, 1_000, 10_000, 100_000)
QUICK = {"width": 32, "height": 24, "counts": (100, 1_000, 10_000)}
RESULTS = Path(__file__).parent / "results"
FIELDS = ["scene", "kind", "vpls", "width", "height", "seed", "time_s", "shadow_rays", "rel_rms", "rel_err_mean",
          "rel_err_p99"]


def with_vpls(scene, count: int):
    """A copy of the scene with its (first) area light sampled by ``count`` VPLs (a copy by
    ``dataclasses.replace`` derives its VPLs afresh: nothing cached is shared)."""
    lights = [dataclasses.replace(scene.area_lights[0], vpls=count), *scene.area_lights[1:]]
    return dataclasses.replace(scene, area_lights=lights)


def differences(y: np.ndarray, ref: np.ndarray) -> dict:
    """Relative RMS, mean and p99 relative difference of luminances y against ref (n,)."""
    lit = ref > 0
    rel = np.abs(y[lit] - ref[lit]) / ref[lit]
    return {"rel_rms": float(np.sqrt(np.sum((y - ref) ** 2) / max(np.sum(ref**2), 1e-300))),
            "rel_err_mean": float(rel.mean()) if rel.size else 0.0,
            "rel_err_p99": float(np.percentile(rel, 99)) if rel.size else 0.0}


def run(name: str, width: int, height: int, counts, workers: int, seed: int, bar=None) -> list[dict]:
    base = load_scene(name).with_resolution(width, height)
    if not base.area_lights:
        raise ValueError(f"{name} has no area light whose VPL count could be varied")
    tracer = Tracer(base.geometry.vertices, base.geometry.faces)
    points, direct = camera_hits(base, tracer)
    direct = direct[points.pixel].astype(np.float64)

    def luminance(image):
        return color.luminance(image.reshape(-1, 3)[points.pixel].astype(np.float64) - direct)

    images = {}
    for n in sorted(counts) + [max(counts)]:
        s = seed if (n, seed) not in images else seed + 1  # the largest N twice: another seed
        if bar is not None:
            bar.set_postfix_str(f"{n:,} VPLs, seed {s}", refresh=True)
        result = render(with_vpls(base, n), method="brute", seed=s, workers=workers)
        images[(n, s)] = (luminance(result.image), result.stats)
        if bar is not None:
            bar.update()
    n_ref = max(counts)
    ref = images[(n_ref, seed)][0]
    rows = []
    for (n, s), (y, st) in images.items():
        kind = "brute" if s == seed else "reference_self"
        d = differences(y, ref)
        if kind == "reference_self":  # the difference of two independent images, per image
            d = {k: v / math.sqrt(2) for k, v in d.items()}
        rows.append({"scene": name, "kind": kind, "vpls": n, "width": width, "height": height, "seed": s,
                     "time_s": st["time_total_s"], "shadow_rays": st["shadow_rays"], **d})
    # Lightcuts at 2% over the scene's own VPLs, against brute force over the same VPLs.
    own = base.area_lights[0].vpls
    scene = with_vpls(base, own)
    exact = images.get((own, seed))
    if exact is None:
        exact = (luminance(render(scene, method="brute", seed=seed, workers=workers).image), None)
    lc = render(scene, method="lightcuts", error=0.02, seed=seed, workers=workers)
    rows.append({"scene": name, "kind": "lightcuts", "vpls": own, "width": width, "height": height, "seed": seed,
                 "time_s": lc.stats["time_total_s"], "shadow_rays": lc.stats["shadow_rays"],
                 **differences(luminance(lc.image), exact[0])})
    if bar is not None:
        bar.update()
    return rows


def figure(rows: list[dict]):
    """Relative difference from the 10⁵ image against N (log–log), with the N^-1/2 and N^-1
    slopes, the reference's own error and the Lightcuts 2% error for comparison."""
    from matplotlib.figure import Figure

    brute = sorted((r for r in rows if r["kind"] == "brute" and r["rel_rms"] > 0), key=lambda r: r["vpls"])
    fig = Figure(figsize=(6.4, 4.4), layout="constrained")
    ax = fig.subplots()
    n = np.array([r["vpls"] for r in brute], float)
    for key, label, marker in (("rel_rms", "relative RMS", "o"), ("rel_err_mean", "mean relative", "s")):
        y = np.array([r[key] for r in brute])
        ax.plot(n, 100 * y, marker=marker, label=f"brute force, {label}")
    if len(n):
        for power, style in ((0.5, ":"), (1.0, "-.")):
            ax.plot(n, 100 * brute[0]["rel_rms"] * (n / n[0]) ** -power, "k", ls=style, lw=0.8,
                    label=f"N^-{power:g}")
    for r in rows:
        if r["kind"] == "reference_self":
            ax.axhline(100 * r["rel_rms"], color="tab:gray", ls="--", lw=1,
                       label=f"reference's own error ({r['vpls']:,} VPLs, RMS)")
        if r["kind"] == "lightcuts":
            for key, style, what in (("rel_rms", "-.", "RMS"), ("rel_err_mean", "--", "mean")):
                ax.axhline(100 * r[key], color="tab:red", ls=style, lw=1,
                           label=f"Lightcuts 2% vs brute, {r['vpls']:,} VPLs ({what})")
    ax.set(xscale="log", yscale="log", xlabel="VPLs on the area light",
           ylabel=f"difference from the {int(max(r['vpls'] for r in rows)):,}-VPL image (%)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    r0 = rows[0]
    fig.suptitle(f"{r0['scene']}: VPL convergence, brute force, {r0['width']}x{r0['height']}")
    return fig


def main(argv: list[str] | None = None) -> None:
    from tqdm.auto import tqdm

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="cornell-direct")
    p.add_argument("--width", type=int, help="default 64 (--quick: 32)")
    p.add_argument("--height", type=int, help="default 48 (--quick: 24)")
    p.add_argument("--counts", type=int, nargs="+", help="VPL counts (default 100 1000 10000 100000)")
    p.add_argument("--quick", action="store_true", help="a tiny run: 32x24, up to 10 000 VPLs")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, help="output folder (default: benchmarks/results; with --quick "
                   "a new temporary folder: a tiny run never replaces the committed figures)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    if args.out is None:
        args.out = Path(tempfile.mkdtemp(prefix="vpl_convergence-quick-")) if args.quick else RESULTS
        print(f"writing to {args.out}")
    width = args.width or (QUICK["width"] if args.quick else 64)
    height = args.height or (QUICK["height"] if args.quick else 48)
    counts = tuple(args.counts or (QUICK["counts"] if args.quick else COUNTS))
    args.out.mkdir(parents=True, exist_ok=True)
    with tqdm(total=len(counts) + 2, desc="vpl convergence", unit="render", disable=args.quiet) as bar:
        rows = run(args.scene, width, height, counts, args.workers, args.seed, bar)
    with open(args.out / "vpl_convergence.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS)
        w.writeheader()
        w.writerows(rows)
    figure(rows).savefig(args.out / "vpl_convergence.png", dpi=110)
    print("| kind | VPLs | time (s) | rel. RMS | rel. err. mean | p99 |\n|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['kind']} | {r['vpls']:,} | {r['time_s']:.2f} | {r['rel_rms']:.4%} | {r['rel_err_mean']:.4%} | "
              f"{r['rel_err_p99']:.4%} |")
    print(f"{args.out}: vpl_convergence.csv, vpl_convergence.png")


if __name__ == "__main__":
    main()
