"""The speed–accuracy trade (issue 5): time against error for every method, in one run.

For each scene: brute force once (the reference), Lightcuts at each error setting a,
Coherent Lightcuts at each a × initial block size, and a stochastic baseline at equal
shadow-ray budget (below). Each row records the render's wall time, its shadow rays, and
its error against the brute-force image, in luminance, over the gather points:

* relative error |Y − Y_ref| / Y_ref, mean and 99th percentile, over the points whose
  brute-force luminance Y_ref > 0. Y_ref is what the VPLs give, without the radiance the
  pixel sees directly (an emitter's front face, the environment): every method adds the
  same direct term, so it cancels in Y − Y_ref but must not enter the denominator.
* ``over_threshold``: the share of points with |Y − Y_ref| > T = a·Y_ref + f·L_a, the
  Lightcuts criterion at the exact value (f and L_a: the render's ``floor_fraction`` and
  ``adaptation_luminance``). Lightcuts bounds each cluster's error by T, not their sum,
  so this share need not be 0.

The stochastic baseline: each pixel sums ``samples`` VPLs drawn with replacement with
probability p_j ∝ power (``selection_weights``), each drawn VPL's contribution divided by
samples·p_j (unbiased), with ``samples`` = Lightcuts' mean cut size at the same a. Pixels
go in batches of ``BATCH``, scattered over the image at random, that share one draw: each
pixel's estimate has the distribution of an independent per-pixel draw, and the sharing
shows up as noise, not as blocks. It is checked for bias (batch means of Y − Y_ref, a t
statistic, |t| ≤ 8) before its row is reported.

Everything runs on one thread by default (``--workers 1``), as the paper's
single-core times; ``time_vs_lightcuts`` is the ratio to the Lightcuts time at the same
a, measured in the same run. Times are wall seconds of the render (scene loading and VPL
generation excluded; the embree scene, camera rays, light trees and the L_a pre-pass
included, which at small images can dominate); ``--repeat k`` keeps the fastest of k runs,
for a shared or noisy machine. Pareto flags: a row is on the front when no other row of the
scene is both at least as fast and at least as accurate (p99, resp. mean) and better in one.

    python benchmarks/tradeoff.py                        # 320x240, three scenes
    python benchmarks/tradeoff.py --quick                # a tiny run (64x48, 2 errors, 2 blocks)
    python benchmarks/tradeoff.py --scenes cornell-direct --width 160 --height 120 --out /tmp/trade

Writes OUT/tradeoff.csv and OUT/tradeoff_<scene>.png (OUT: benchmarks/results by default).
"""

from __future__ import annotations

import argparse
import csv
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from coherent_lightcuts import color, load_scene, render
from coherent_lightcuts.gather import GatherPoints, camera_hits
from coherent_lightcuts.reference import brute_force
from coherent_lightcuts.render import material_arrays
from coherent_lightcuts.visibility import Tracer
from coherent_lightcuts.vpl import VPLSet

SCENES = ["cornell-direct", "conference-diffuse", "statues-diffuse"]
ERRORS = (0.005, 0.01, 0.02, 0.04, 0.08, 0.16)
BLOCKS = (4, 8, 16, 32, 64)
QUICK = {"width": 64, "height": 48, "errors": (0.02, 0.08), "blocks": (8, 16)}
RESULTS = Path(__file__).parent / "results"
#: Pixels that share one stochastic draw (see the module docstring).
BATCH = 32
#: The stochastic baseline's bias check: |t| of the batch means of Y − Y_ref.
MAX_BIAS_T = 8.0
FIELDS = ["scene", "method", "error", "block", "width", "height", "vpls", "time_s", "time_tree_build_s",
          "shadow_rays", "cut_mean", "samples", "max_cut_pixels", "rel_err_mean", "rel_err_p99",
          "over_threshold", "time_vs_lightcuts", "bias_t", "pareto_p99", "pareto_mean"]


# ----------------------------------------------------------------------------- accuracy
class Reference:
    """The brute-force image of a scene, without the direct term, at its gather points."""

    def __init__(self, scene, image: np.ndarray):
        tracer = Tracer(scene.geometry.vertices, scene.geometry.faces)
        points, direct = camera_hits(scene, tracer)
        self.pixels = points.pixel
        self.direct = direct[points.pixel].astype(np.float64)
        self.y = self.luminance(image)

    def luminance(self, image: np.ndarray) -> np.ndarray:
        """(n,) float64: luminance from the VPLs at each gather point of ``image`` (h, w, 3)."""
        return color.luminance(image.reshape(-1, 3)[self.pixels].astype(np.float64) - self.direct)

    def accuracy(self, image: np.ndarray, error: float, floor: float) -> dict:
        """Relative error mean / p99 over the lit points, and the share over the threshold."""
        diff = self.luminance(image) - self.y
        lit = self.y > 0
        rel = np.abs(diff[lit]) / self.y[lit]
        over = np.abs(diff) > error * self.y + floor
        return {"rel_err_mean": float(rel.mean()) if rel.size else 0.0,
                "rel_err_p99": float(np.percentile(rel, 99)) if rel.size else 0.0,
                "over_threshold": float(over.mean()) if over.size else 0.0}


# ----------------------------------------------------------------------------- stochastic
def selection_weights(scene, vpls: VPLSet) -> np.ndarray:
    """(n,) float64 sampling weights ∝ emitted power (``VPLSet.power``: directional VPLs
    count what of their beam crosses the disc bounding the scene, so kinds mix fairly)."""
    return vpls.power(0.5 * scene.diagonal)


def stochastic(scene, vpls: VPLSet, samples: int, seed: int, batch: int = BATCH):
    """Image (h, w, 3) float32 of the power-sampled estimator, and its statistics."""
    t_start = time.perf_counter()
    tracer = Tracer(scene.geometry.vertices, scene.geometry.faces)
    points, direct = camera_hits(scene, tracer)
    materials = material_arrays(scene)
    p = selection_weights(scene, vpls)
    p = p / p.sum()
    cdf = np.cumsum(p)
    cdf[-1] = 1.0
    rng = np.random.default_rng([seed, 0x5A3, samples])
    order = rng.permutation(len(points))
    shuffled = points.subset(order)
    n_batches = -(-len(points) // batch)
    picks = np.minimum(np.searchsorted(cdf, rng.random((n_batches, samples)), side="right"), len(vpls) - 1)
    scale = 1.0 / (samples * np.maximum(p, 1e-300))  # drawn VPLs have p > 0
    radiance = np.zeros((len(points), 3))
    rays = 0
    fields = ("pixel", "position", "normal", "geo_normal", "wo", "material")
    for b in range(n_batches):
        lo, hi = b * batch, min((b + 1) * batch, len(points))
        j = picks[b]
        drawn = VPLSet(vpls.kind[j], vpls.position[j], vpls.normal[j],
                       np.ascontiguousarray(vpls.intensity[j] * scale[j, None], dtype=np.float32))
        chunk = GatherPoints(*(getattr(shuffled, f)[lo:hi] for f in fields))
        value, counters = brute_force(chunk, materials, drawn, tracer, scene.ray_offset, scene.render.min_distance)
        radiance[order[lo:hi]] = value
        rays += counters["shadow_rays"]
    image = direct.astype(np.float64)
    image[points.pixel] += radiance
    cam = scene.camera
    stats = {"time_total_s": time.perf_counter() - t_start, "shadow_rays": rays, "samples": samples,
             "order": order, "batch": batch}
    return image.reshape(cam.height, cam.width, 3).astype(np.float32), stats


def bias_t(reference: Reference, image: np.ndarray, order: np.ndarray, batch: int) -> float:
    """t statistic of the mean of Y − Y_ref over independent batches (0 when unbiased)."""
    diff = (reference.luminance(image) - reference.y)[order]
    starts = np.arange(0, len(diff), batch)
    means = np.add.reduceat(diff, starts) / np.diff(np.append(starts, len(diff)))
    if len(means) < 2:
        return 0.0
    spread = means.std(ddof=1) / math.sqrt(len(means))
    return float(means.mean() / spread) if spread > 0 else 0.0


# ----------------------------------------------------------------------------- the sweep
def best_of(repeat: int, run, seconds):
    """The result of the fastest of ``repeat`` runs of ``run()`` (``seconds(result)``: its
    time): on a shared machine the minimum is the least disturbed measurement."""
    return min((run() for _ in range(max(1, repeat))), key=seconds)


def measure(name: str, width: int, height: int, errors, blocks, workers: int, seed: int, bar=None,
            data_dir=None, repeat: int = 1) -> list[dict]:
    """Every row of one scene (brute force first); times are the best of ``repeat`` runs."""
    def fresh():
        """The scene as loaded, with its VPLs (outside the timings, as scene loading): each
        timed render pays for its own embree scene, camera rays, light trees and L_a (a
        scene keeps them for its next render)."""
        loaded = load_scene(name, data_dir=data_dir).with_resolution(width, height)
        loaded.vpls(seed=seed)
        loaded._derived.forget("tracer")  # which indirect VPLs are traced through
        return loaded

    scene = fresh()
    vpls = scene.vpls(seed=seed)
    n_vpls = len(vpls)
    base = {"scene": name, "width": width, "height": height, "vpls": n_vpls}

    def step(label):
        if bar is not None:
            bar.set_postfix_str(f"{name} {label}", refresh=True)

    def done():
        if bar is not None:
            bar.update()

    step("brute force")
    total = lambda r: r.stats["time_total_s"]  # noqa: E731
    brute = best_of(repeat, lambda: render(fresh(), method="brute", seed=seed, workers=workers), total)
    reference = Reference(scene, brute.image)
    s = brute.stats
    rows = [{**base, "method": "brute", "error": 0.0, "time_s": s["time_total_s"], "shadow_rays": s["shadow_rays"],
             "cut_mean": s["cut_size_mean"], "rel_err_mean": 0.0, "rel_err_p99": 0.0, "over_threshold": 0.0}]
    done()
    for a in errors:
        step(f"lightcuts {a:.1%}")
        lc = best_of(repeat, lambda: render(fresh(), method="lightcuts", error=a, seed=seed, workers=workers), total)
        s = lc.stats
        floor = s["floor_fraction"] * s["adaptation_luminance"]
        lc_time = s["time_total_s"]
        rows.append({**base, "method": "lightcuts", "error": a, "time_s": lc_time,
                     "time_tree_build_s": s["time_tree_build_s"], "shadow_rays": s["shadow_rays"],
                     "cut_mean": s["cut_size_mean"], "max_cut_pixels": s["max_cut_pixels"],
                     "time_vs_lightcuts": 1.0, **reference.accuracy(lc.image, a, floor)})
        done()
        for b in blocks:
            step(f"coherent {a:.1%} block {b}")
            coh = best_of(repeat, lambda: render(fresh(), method="coherent", error=a, block=b, seed=seed,
                                                 workers=workers), total)
            c = coh.stats
            rows.append({**base, "method": "coherent", "error": a, "block": b, "time_s": c["time_total_s"],
                         "time_tree_build_s": c["time_tree_build_s"], "shadow_rays": c["shadow_rays"],
                         "cut_mean": c["cut_size_mean"], "max_cut_pixels": c["max_cut_pixels"],
                         "time_vs_lightcuts": c["time_total_s"] / lc_time, **reference.accuracy(coh.image, a, floor)})
            done()
        step(f"stochastic {a:.1%}")
        samples = max(1, round(s["cut_size_mean"]))
        image, st = best_of(repeat, lambda: stochastic(scene, vpls, samples, seed), lambda r: r[1]["time_total_s"])
        t = bias_t(reference, image, st["order"], st["batch"])
        if abs(t) > MAX_BIAS_T:
            raise AssertionError(f"{name}: the stochastic baseline ({samples} samples) looks biased: "
                                 f"t = {t:.1f} over {len(st['batches']) // st['batch']} batches")
        rows.append({**base, "method": "stochastic", "error": a, "time_s": st["time_total_s"],
                     "shadow_rays": st["shadow_rays"], "cut_mean": samples, "samples": samples, "bias_t": t,
                     "time_vs_lightcuts": st["time_total_s"] / lc_time, **reference.accuracy(image, a, floor)})
        done()
    for key in ("p99", "mean"):
        for row, flag in zip(rows, pareto([r["time_s"] for r in rows], [r[f"rel_err_{key}"] for r in rows])):
            row[f"pareto_{key}"] = flag
    return rows


def pareto(times, errors) -> list[bool]:
    """Per point: True when no other point is at least as fast and as accurate, and better in one."""
    t, e = np.asarray(times, float), np.asarray(errors, float)
    out = []
    for i in range(len(t)):
        dominated = (t <= t[i]) & (e <= e[i]) & ((t < t[i]) | (e < e[i]))
        out.append(not dominated.any())
    return out


# ----------------------------------------------------------------------------- output
def read_csv(path) -> list[dict]:
    """Rows of a tradeoff CSV with numbers and flags converted (empty cells: None)."""
    def value(v: str):
        if v == "":
            return None
        if v in ("True", "False"):
            return v == "True"
        try:
            return int(v)
        except ValueError:
            try:
                return float(v)
            except ValueError:
                return v

    with open(path, newline="") as f:
        return [{k: value(v) for k, v in row.items()} for row in csv.DictReader(f)]


def write_csv(rows: list[dict], path, fields=FIELDS) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, restval="")
        w.writeheader()
        w.writerows(rows)


def figure(rows: list[dict], scene: str):
    """A matplotlib Figure (no pyplot, so any backend or none): time against the error
    setting, and against the measured p99 and mean relative error with the Pareto fronts."""
    from matplotlib import colormaps
    from matplotlib.figure import Figure

    rows = [r for r in rows if r["scene"] == scene]
    fig = Figure(figsize=(15, 4.6), layout="constrained")
    axes = fig.subplots(1, 3)
    brute = next(r for r in rows if r["method"] == "brute")
    blocks = sorted({r["block"] for r in rows if r["method"] == "coherent"})
    shades = colormaps["viridis"](np.linspace(0.15, 0.85, max(len(blocks), 1)))
    curves = [("lightcuts", None, "Lightcuts", "tab:red", "o"),
              *[("coherent", b, f"Coherent, block {b}", shades[k], "s") for k, b in enumerate(blocks)],
              ("stochastic", None, "power sampling, equal rays", "tab:gray", "^")]
    for ax, x_key, label in zip(axes, ("error", "rel_err_p99", "rel_err_mean"),
                                ("error setting a (%)", "relative error, 99th percentile (%)",
                                 "relative error, mean (%)")):
        for method, block, name, colour, marker in curves:
            pts = sorted((r for r in rows if r["method"] == method and (block is None or r["block"] == block)),
                         key=lambda r: r["error"])
            if pts:
                ax.plot([100 * r[x_key] for r in pts], [r["time_s"] for r in pts], marker=marker, ms=4,
                        color=colour, label=name, lw=1)
        ax.axhline(brute["time_s"], color="k", ls="--", lw=1, label=f"brute force ({brute['time_s']:.1f} s)")
        if x_key != "error":
            key = "pareto_" + x_key.split("_")[-1]
            front = sorted((r for r in rows if r.get(key) and r[x_key] > 0), key=lambda r: r[x_key])
            ax.plot([100 * r[x_key] for r in front], [r["time_s"] for r in front], "o", mfc="none", mec="k",
                    ms=9, mew=1.3, label="Pareto front")
        ax.set(xscale="log", yscale="log", xlabel=label, ylabel="time (s)")
        log_ticks(ax)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7)
    w, h = brute["width"], brute["height"]
    fig.suptitle(f"{scene}: time against error, {w}x{h}, {brute['vpls']:,} VPLs")
    return fig


def log_ticks(ax) -> None:
    """Plain numbers on log axes (0.5, 1, 2, 5, 10 ...), labelling 2x and 5x minor ticks too."""
    from matplotlib import ticker

    def plain(v, _):
        return f"{v:g}"

    def some(v, _):
        lead = round(v / 10 ** np.floor(np.log10(v))) if v > 0 else 0
        return f"{v:g}" if lead in (2, 5) else ""

    for axis in (ax.xaxis, ax.yaxis):
        axis.set_major_formatter(ticker.FuncFormatter(plain))
        axis.set_minor_formatter(ticker.FuncFormatter(some))


def study_arguments(p: argparse.ArgumentParser, scenes, quick: str, workers: str = "threads") -> None:
    """The options of the studies at 320×240 over error settings (this script, peer.py)."""
    p.add_argument("--scenes", nargs="+", default=scenes)
    p.add_argument("--width", type=int, help="default 320 (--quick: 64)")
    p.add_argument("--height", type=int, help="default 240 (--quick: 48)")
    p.add_argument("--errors", type=float, nargs="+", help="error settings a (default: 0.005 ... 0.16)")
    p.add_argument("--quick", action="store_true", help=quick)
    p.add_argument("--workers", type=int, default=1, help=workers)
    p.add_argument("--repeat", type=int, default=1, help="time each run this many times, keep the fastest")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data-dir", help="folder of external scene data")
    p.add_argument("--out", type=Path, help="output folder (default: benchmarks/results; with --quick "
                   "a new temporary folder: a tiny run never replaces the committed figures)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def output_folder(args, name: str) -> Path:
    """``--out``; else benchmarks/results, or with ``--quick`` a new temporary folder (said)."""
    if args.out is not None:
        return args.out
    out = Path(tempfile.mkdtemp(prefix=f"{name}-quick-")) if args.quick else RESULTS
    print(f"writing to {out}")
    return out


def study_settings(args) -> tuple[int, int, tuple]:
    """Width, height and error settings: as given, else --quick's, else the full study's."""
    width = args.width or (QUICK["width"] if args.quick else 320)
    height = args.height or (QUICK["height"] if args.quick else 240)
    errors = args.errors or (QUICK["errors"] if args.quick else ERRORS)
    return width, height, errors


def main(argv: list[str] | None = None) -> None:
    from tqdm.auto import tqdm

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    study_arguments(p, SCENES, quick="a tiny run: 64x48, errors 2%% and 8%%, blocks 8 and 16")
    p.add_argument("--blocks", type=int, nargs="+", help="initial block sides (default: 4 ... 64)")
    args = p.parse_args(argv)
    args.out = output_folder(args, "tradeoff")
    width, height, errors = study_settings(args)
    blocks = args.blocks or (QUICK["blocks"] if args.quick else BLOCKS)
    args.out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    total = len(args.scenes) * (1 + len(errors) * (2 + len(blocks)))
    with tqdm(total=total, desc="tradeoff", unit="render", disable=args.quiet) as bar:
        for name in args.scenes:
            rows += measure(name, width, height, errors, blocks, args.workers, args.seed, bar, args.data_dir,
                            args.repeat)
            write_csv(rows, args.out / "tradeoff.csv")  # after every scene: a partial run keeps its rows
            figure(rows, name).savefig(args.out / f"tradeoff_{name}.png", dpi=110)
    print(summary(rows))
    print(f"{args.out}: tradeoff.csv, " + ", ".join(f"tradeoff_{n}.png" for n in args.scenes))


def summary(rows: list[dict]) -> str:
    """A markdown table: per scene and error, Lightcuts, the best Coherent block, stochastic."""
    lines = ["| scene | a | brute (s) | LC (s) | LC p99 | best Coh. block | Coh. (s) | Coh./LC | Coh. p99 "
             "| stoch. (s) | stoch. p99 | stoch. over T |", "|---" * 12 + "|"]
    for name in dict.fromkeys(r["scene"] for r in rows):
        mine = [r for r in rows if r["scene"] == name]
        brute = next(r for r in mine if r["method"] == "brute")
        for a in sorted({r["error"] for r in mine if r["method"] == "lightcuts"}):
            lc = next(r for r in mine if r["method"] == "lightcuts" and r["error"] == a)
            coh = min((r for r in mine if r["method"] == "coherent" and r["error"] == a), key=lambda r: r["time_s"])
            st = next(r for r in mine if r["method"] == "stochastic" and r["error"] == a)
            lines.append(f"| {name} | {a:.1%} | {brute['time_s']:.2f} | {lc['time_s']:.2f} | {lc['rel_err_p99']:.2%} | "
                         f"{coh['block']} | {coh['time_s']:.2f} | {coh['time_vs_lightcuts']:.2f} | "
                         f"{coh['rel_err_p99']:.2%} | {st['time_s']:.2f} | {st['rel_err_p99']:.2%} | "
                         f"{st['over_threshold']:.1%} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
