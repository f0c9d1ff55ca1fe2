"""A real peer at equal time (issue 5): Mitsuba 3 against our methods, on the same VPLs.

For each scene: our brute force (the exact VPL sum, the reference), Lightcuts and Coherent
Lightcuts at each error setting, and Mitsuba's ``direct`` integrator (``llvm_ad_rgb``,
emitter sampling ∝ power, one shadow ray per light sample) at 1, 2, 4 ... light samples
per pixel until its time passes the brute-force time (16 samples at least). Mitsuba
shades the same points: it is handed our camera rays (``coherent_lightcuts.mitsuba_peer``).
"Mitsuba's time to the same error" interpolates its ladder, or beyond its slowest render
extrapolates at the Monte Carlo rate, time ∝ error⁻² (marked ≈): below the mismatch floor
(next paragraph) read it as the time for Mitsuba's noise alone to fall that low.

Error: relative RMSE of the luminance from the VPLs over the gather points,
``sqrt(mean((Y − Y_ref)²)) / mean(Y_ref)``, plus the mean and 99th percentile of the
per-point relative error as in ``tradeoff.py``. Times: wall seconds of the render in one
process, with ``--workers`` threads for ours and as many Dr.Jit threads for
Mitsuba (default 1 each, the paper's single-core setting); Mitsuba's kernels are compiled
once in a warm-up before the timed renders (``time_compile_s``: that warm-up), and its
scene load (BVH build) is reported apart. Ours are warm alike: the brute-force render
builds the scene's BVH, light trees, gather points and L_a, which the later renders of the
same scene reuse (``stats["reused"]``), so both sides' timed renders exclude their BVH.

Mitsuba's emitters: ``native`` (omni as ``point``, directional as ``directional``, each
with ``sampling_weight`` = power; oriented VPLs in one Python emitter, Mitsuba having no
cosine-lobe point light) and, where they differ, ``single`` (every VPL in one Python
emitter). The ``mismatch`` rows are the floor of the comparison: ``--mismatch-vpls`` VPLs
drawn at random, each rendered alone by both renderers (deterministic: one light, one
sample), summed: what differs is where the two ray tracers disagree (hit points, shadow
rays grazing edges), not noise.

    python benchmarks/peer.py                      # conference-diffuse, statues-diffuse, 320x240
    python benchmarks/peer.py --quick              # 64x48, two error settings
    python benchmarks/peer.py --scenes cornell-direct --width 160 --height 120 --out /tmp/peer

Needs the ``peers`` extra (``pip install "coherent_lightcuts[peers]"``) and LLVM >= 16
(Debian: ``apt install libllvm19``). Writes OUT/peer.csv, OUT/peer.md (the summary) and
OUT/peer_<scene>.png
(OUT: benchmarks/results by default).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
# the trade-off study's accuracy, timing, options and output code
from tradeoff import (Reference, best_of, log_ticks, output_folder, read_csv, study_arguments,  # noqa: E402
                      study_settings, write_csv)

from coherent_lightcuts import color, load_scene, render  # noqa: E402
from coherent_lightcuts.gather import camera_hits  # noqa: E402
from coherent_lightcuts.mitsuba_peer import MitsubaPeer  # noqa: E402
from coherent_lightcuts.reference import brute_force  # noqa: E402
from coherent_lightcuts.render import material_arrays  # noqa: E402
from coherent_lightcuts.visibility import Tracer  # noqa: E402
from coherent_lightcuts.vpl import DIRECTIONAL, OMNI, VPLSet  # noqa: E402

SCENES = ["conference-diffuse", "statues-diffuse"]
BLOCK = 16
#: Light samples per pixel per pass of Mitsuba's integrator (one camera ray per pass).
PER_PASS = 16
#: Mitsuba's ladder goes this far at least, however fast the brute force.
MIN_LADDER = 16
FIELDS = ["scene", "method", "setting", "width", "height", "vpls", "time_s", "time_load_s", "time_compile_s",
          "samples", "cut_mean", "rel_rmse", "rel_err_mean", "rel_err_p99"]


def rel_rmse(reference: Reference, y: np.ndarray) -> float:
    """sqrt(mean((Y − Y_ref)²)) / mean(Y_ref) over the gather points."""
    return float(np.sqrt(np.mean((y - reference.y) ** 2)) / max(reference.y.mean(), 1e-300))


def errors_of(reference: Reference, y: np.ndarray) -> dict:
    """rel_rmse and the per-point relative error (mean, p99) of luminances ``y`` (n,)."""
    lit = reference.y > 0
    rel = np.abs(y - reference.y)[lit] / reference.y[lit]
    return {"rel_rmse": rel_rmse(reference, y), "rel_err_mean": float(rel.mean()) if rel.size else 0.0,
            "rel_err_p99": float(np.percentile(rel, 99)) if rel.size else 0.0}


def mitsuba_luminance(reference: Reference, image: np.ndarray) -> np.ndarray:
    """Luminance at the gather points of a Mitsuba image (it shows no emitter directly)."""
    return color.luminance(image.reshape(-1, 3)[reference.pixels].astype(np.float64))


def modes(vpls: VPLSet) -> list[str]:
    """Mitsuba emitter layouts worth timing: without omni or directional VPLs, ``native``
    is ``single`` (every VPL is oriented, in the one Python emitter)."""
    native_kinds = np.isin(vpls.kind, (OMNI, DIRECTIONAL)).any()
    return ["native", "single"] if native_kinds else ["single"]


def mismatch(scene, vpls: VPLSet, count: int, seed: int, threads: int) -> float:
    """rel_rmse of Mitsuba against our brute force over ``count`` VPLs, each rendered alone."""
    tracer = Tracer(scene.geometry.vertices, scene.geometry.faces)
    points, _ = camera_hits(scene, tracer)
    materials = material_arrays(scene)
    rng = np.random.default_rng([seed, 0xB0B])
    lit = np.flatnonzero(vpls.power(0.5 * scene.diagonal) > 0)
    chosen = rng.choice(lit, size=min(count, len(lit)), replace=False)
    ours = np.zeros(len(points))
    theirs = np.zeros(len(points))
    for j in chosen:
        one = vpls.subset([j])
        value, _ = brute_force(points, materials, one, tracer, scene.ray_offset)
        ours += color.luminance(value)
        image, _ = MitsubaPeer(scene, one, threads=threads).render(1)
        theirs += color.luminance(image.reshape(-1, 3)[points.pixel].astype(np.float64))
    return float(np.sqrt(np.mean((theirs - ours) ** 2)) / max(ours.mean(), 1e-300))


def measure(name: str, width: int, height: int, errors, workers: int, seed: int, max_samples: int,
            mismatch_vpls: int, bar=None, data_dir=None, repeat: int = 1) -> list[dict]:
    """Every row of one scene: brute force, ours at each error, Mitsuba's ladder, the floor."""
    scene = load_scene(name, data_dir=data_dir).with_resolution(width, height)
    vpls = scene.vpls(seed=seed)
    base = {"scene": name, "width": width, "height": height, "vpls": len(vpls)}
    total = lambda r: r.stats["time_total_s"]  # noqa: E731

    def step(label):
        if bar is not None:
            bar.set_postfix_str(f"{name} {label}", refresh=True)
            bar.update()

    step("brute force")
    brute = best_of(repeat, lambda: render(scene, method="brute", seed=seed, workers=workers), total)
    reference = Reference(scene, brute.image)
    brute_time = brute.stats["time_total_s"]
    rows = [{**base, "method": "brute", "setting": 0, "time_s": brute_time, "cut_mean": len(vpls),
             "rel_rmse": 0.0, "rel_err_mean": 0.0, "rel_err_p99": 0.0}]
    for method in ("lightcuts", "coherent"):
        for a in errors:
            step(f"{method} {a:.1%}")
            result = best_of(repeat, lambda: render(scene, method=method, error=a, block=BLOCK, seed=seed,
                                                    workers=workers), total)
            rows.append({**base, "method": method, "setting": a, "time_s": total(result),
                         "cut_mean": result.stats["cut_size_mean"],
                         **errors_of(reference, reference.luminance(result.image))})
    for mode in modes(vpls):
        step(f"mitsuba {mode}: load and compile")
        peer = MitsubaPeer(scene, vpls, emitters=mode, threads=workers)
        compile_s = sum(peer.render(s, per_pass=PER_PASS, seed=seed + 1)[1]["time_render_s"]
                        for s in warmup_samples(max_samples))
        samples = 1
        while samples <= max_samples:
            step(f"mitsuba {mode} {samples} samples")
            image, st = best_of(repeat, lambda: peer.render(samples, per_pass=PER_PASS, seed=seed),
                                lambda r: r[1]["time_render_s"])
            rows.append({**base, "method": f"mitsuba-{mode}", "setting": samples, "time_s": st["time_render_s"],
                         "time_load_s": peer.time_load_s, "time_compile_s": compile_s, "samples": samples,
                         **errors_of(reference, mitsuba_luminance(reference, image))})
            if st["time_render_s"] > brute_time and samples >= MIN_LADDER:  # past the exact answer's time
                break
            samples *= 2
    step("mismatch floor")
    rows.append({**base, "method": "mismatch", "setting": mismatch_vpls,
                 "rel_rmse": mismatch(scene, vpls, mismatch_vpls, seed, workers)})
    return rows


def warmup_samples(max_samples: int) -> list[int]:
    """Sample counts whose renders compile every kernel the ladder uses: one per pass size
    below ``PER_PASS``, and two full passes (the first pass and the accumulating ones)."""
    small = [s for s in (1, 2, 4, 8) if s < PER_PASS and s <= max_samples]
    return small + ([2 * PER_PASS] if max_samples >= PER_PASS else [])


# ----------------------------------------------------------------------------- summary
def at_time(rows: list[dict], t: float) -> tuple[float | None, bool]:
    """Mitsuba's rel_rmse at time ``t`` on its ladder (log–log interpolation), and whether
    ``t`` lies inside the ladder (outside: the nearest end, flagged)."""
    pts = sorted((r["time_s"], r["rel_rmse"]) for r in rows)
    if not pts:
        return None, False
    times, errs = np.log([p[0] for p in pts]), np.log([max(p[1], 1e-300) for p in pts])
    inside = pts[0][0] <= t <= pts[-1][0]
    return float(np.exp(np.interp(np.log(t), times, errs))), inside


def time_for(rows: list[dict], error: float) -> tuple[float | None, bool]:
    """Mitsuba's time to a rel_rmse of ``error``: log–log interpolation on its ladder, or
    beyond its slowest point the Monte Carlo rate, time ∝ error⁻² (flagged False)."""
    pts = sorted((r["rel_rmse"], r["time_s"]) for r in rows if r["rel_rmse"] > 0)
    if not pts or error <= 0:
        return None, False
    if error < pts[0][0]:
        best_error, best_time = pts[0]
        return best_time * (best_error / error) ** 2, False
    errs, times = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.exp(np.interp(np.log(error), errs, times))), error <= pts[-1][0]


def summary(rows: list[dict]) -> str:
    """Markdown: for each of our renders, Mitsuba's error at the same time and its time to
    the same error (≈: extrapolated as time ∝ error⁻², beyond its ladder)."""
    lines = ["| scene | method | a | time (s) | rel. RMSE | Mitsuba emitters | Mitsuba rel. RMSE, same time "
             "| Mitsuba time, same error (s) | its time / ours |", "|---" * 9 + "|"]
    for name in dict.fromkeys(r["scene"] for r in rows):
        mine = [r for r in rows if r["scene"] == name]
        for mode in [m for m in ("native", "single") if any(r["method"] == f"mitsuba-{m}" for r in mine)]:
            ladder = [r for r in mine if r["method"] == f"mitsuba-{mode}"]
            for r in (r for r in mine if r["method"] in ("lightcuts", "coherent")):
                theirs, inside = at_time(ladder, r["time_s"])
                needed, measured = time_for(ladder, r["rel_rmse"])
                approx = "" if measured else "≈"
                lines.append(f"| {name} | {r['method']} | {r['setting']:.1%} | {r['time_s']:.2f} | "
                             f"{r['rel_rmse']:.2%} | {mode} | {theirs:.2%}{'' if inside else ' (ladder end)'} | "
                             f"{approx}{needed:.3g} | {approx}{needed / r['time_s']:.3g} |")
        floor = next((r for r in mine if r["method"] == "mismatch"), None)
        if floor:
            lines.append(f"| {name} | mismatch floor ({floor['setting']} VPLs alone) | | | {floor['rel_rmse']:.2%} "
                         "| | | | |")
    return "\n".join(lines)


def figure(rows: list[dict], scene: str):
    """Relative RMSE against wall time, one curve per method (matplotlib Figure, no pyplot)."""
    from matplotlib.figure import Figure

    rows = [r for r in rows if r["scene"] == scene]
    fig = Figure(figsize=(7.5, 5), layout="constrained")
    ax = fig.subplots()
    styles = {"lightcuts": ("Lightcuts", "tab:red", "o"),
              "coherent": (f"Coherent Lightcuts, block {BLOCK}", "tab:blue", "s"),
              "mitsuba-native": ("Mitsuba 3 direct, point/directional plugins", "tab:green", "^"),
              "mitsuba-single": ("Mitsuba 3 direct, one VPL emitter", "tab:olive", "v")}
    for method, (label, colour, marker) in styles.items():
        pts = sorted((r for r in rows if r["method"] == method), key=lambda r: r["time_s"])
        if pts:
            ax.plot([r["time_s"] for r in pts], [100 * r["rel_rmse"] for r in pts], marker=marker, ms=4, lw=1,
                    color=colour, label=label)
            if method == "coherent":  # Lightcuts' labels would sit on top of these
                for r in pts:
                    ax.annotate(f"{r['setting']:.1%}", (r["time_s"], 100 * r["rel_rmse"]), fontsize=6,
                                xytext=(3, 3), textcoords="offset points", color=colour)
    brute = next(r for r in rows if r["method"] == "brute")
    ax.axvline(brute["time_s"], color="k", ls="--", lw=1, label=f"brute force, exact ({brute['time_s']:.1f} s)")
    floor = next((r for r in rows if r["method"] == "mismatch"), None)
    if floor and floor["rel_rmse"] > 0:
        ax.axhline(100 * floor["rel_rmse"], color="gray", ls=":", lw=1,
                   label=f"Mitsuba vs ours, same lights ({100 * floor['rel_rmse']:.2g}%)")
    ax.set(xscale="log", yscale="log", xlabel="wall time (s)", ylabel="relative RMSE against the VPL sum (%)",
           title=f"{scene}: {brute['width']}x{brute['height']}, {brute['vpls']:,} VPLs (labels: error setting a)")
    log_ticks(ax)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    return fig


def main(argv: list[str] | None = None) -> None:
    from tqdm.auto import tqdm

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    study_arguments(p, SCENES, quick="a tiny run: 64x48, errors 2%% and 8%%",
                    workers="our threads and Mitsuba's threads")
    p.add_argument("--max-samples", type=int, default=1 << 14, help="Mitsuba's largest light-sample count")
    p.add_argument("--mismatch-vpls", type=int, default=8, help="VPLs rendered alone for the mismatch floor")
    p.add_argument("--summary", type=Path, metavar="CSV",
                   help="render nothing: print the summary of a peer.csv and redraw its plots into --out")
    args = p.parse_args(argv)
    args.out = output_folder(args, "peer")
    if args.summary:
        rows = read_csv(args.summary)
        args.out.mkdir(parents=True, exist_ok=True)
        for name in dict.fromkeys(r["scene"] for r in rows):
            figure(rows, name).savefig(args.out / f"peer_{name}.png", dpi=110)
        print(summary(rows))
        return
    width, height, errors = study_settings(args)
    args.out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    with tqdm(desc="peer", unit="step", disable=args.quiet) as bar:
        for name in args.scenes:
            rows += measure(name, width, height, errors, args.workers, args.seed, args.max_samples,
                            args.mismatch_vpls, bar, args.data_dir, args.repeat)
            write_csv(rows, args.out / "peer.csv", FIELDS)  # after every scene: a partial run keeps its rows
            figure(rows, name).savefig(args.out / f"peer_{name}.png", dpi=110)
    text = summary(rows)
    (args.out / "peer.md").write_text(f"# Mitsuba 3 at equal time (`python benchmarks/peer.py`, {width}x{height}, "
                                      f"{args.workers} core(s) each)\n\n{text}\n")
    print(text)
    print(f"{args.out}: peer.csv, peer.md, " + ", ".join(f"peer_{n}.png" for n in args.scenes))


if __name__ == "__main__":
    main()
