"""The figures of the README's examples, measured: the Cornell box of its first image and the
``verify`` report it quotes.

* **cornell**: ``coherent-lightcuts render cornell`` (640x480, Coherent Lightcuts, every
  core: two on the machine of the results): mean cut, shadow rays and the render's time
  (``time_total_s``: scene loading and VPL generation excluded), the whole command's wall
  time, and the whole command at 320x240 (the README's set-up line). The commands' times are the fastest of ``--repeat`` runs.
* **verify**: conference-diffuse at 320x240, a = 2%, one thread, ``verify=512``: the
  report's mean, p99 and share of pixels over a with their 95% intervals and its share of
  the render's time, against the same figures over the whole image, computed here from a
  brute-force image of the same scene and VPLs (e = |Y - Y_exact| / (Y_exact + (f/a) L_a) on
  the VPLs' light at every gather point).

    python benchmarks/readme_examples.py            # both (verify needs the data directory)
    python benchmarks/readme_examples.py --quick    # cornell at 160x120, verify on cornell-direct 64x48

Writes OUT/readme_examples.{json,md} (OUT: benchmarks/results by default).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from coherent_lightcuts import color, load_scene, render
from coherent_lightcuts.gather import camera_hits
from coherent_lightcuts.verify import ROUNDING

RESULTS = Path(__file__).parent / "results"
FULL = {"cornell": (640, 480), "verify_scene": "conference-diffuse", "verify_size": (320, 240), "verify": 512}
QUICK = {"cornell": (160, 120), "verify_scene": "cornell-direct", "verify_size": (64, 48), "verify": 128}


def command_seconds(args: list[str], repeat: int) -> float:
    """The fastest wall time of ``coherent-lightcuts ARGS`` (a fresh process each time)."""
    exe = shutil.which("coherent-lightcuts")
    cmd = [exe] if exe else [sys.executable, "-m", "coherent_lightcuts"]
    best = float("inf")
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(repeat):
            t0 = time.perf_counter()
            subprocess.run([*cmd, *args, "--out", str(Path(tmp) / "c.exr"), "--png", str(Path(tmp) / "c.png")],
                           check=True, capture_output=True)
            best = min(best, time.perf_counter() - t0)
    return best


def cornell(size: tuple[int, int], repeat: int) -> dict:
    scene = load_scene("cornell").with_resolution(*size)
    scene.vpls()  # generated before, as the caption's time excludes them
    r = render(scene, "coherent")
    s = r.stats
    small = ["--width", "320", "--height", "240"]
    vpls = s["vpls"]  # counts by kind; indirect ones are among the oriented
    return {"width": size[0], "height": size[1], "vpls": vpls["omni"] + vpls["oriented"] + vpls["directional"],
            "indirect_vpls": vpls["indirect"], "workers": s["workers"],
            "error": s["error"], "cut_mean": s["cut_size_mean"], "shadow_rays": s["shadow_rays"],
            "render_s": s["time_total_s"],
            "command_s": command_seconds(["render", "cornell", "--width", str(size[0]), "--height", str(size[1])],
                                         repeat),
            "command_320x240_s": command_seconds(["render", "cornell", *small], repeat)}


def whole_image(scene, result, brute) -> np.ndarray:
    """e at every gather point, from the render's image and the brute-force one."""
    points, direct = camera_hits(scene, scene.tracer())

    def y(image):  # the VPLs' light: what a pixel shows directly is the same in both
        return color.luminance(image.reshape(-1, 3)[points.pixel].astype(np.float64) - direct[points.pixel])

    s = result.stats
    exact = y(brute.image)
    return np.abs(y(result.image) - exact) / (exact + s["floor_fraction"] / s["error"] * s["adaptation_luminance"])


def verify(name: str, size: tuple[int, int], pixels: int) -> dict:
    scene = load_scene(name).with_resolution(*size)
    result = render(scene, "coherent", error=0.02, workers=1, verify=pixels)
    brute = render(scene, "brute")
    e = whole_image(scene, result, brute)
    report = result.stats["verify"]
    keys = ("pixels", "mean", "mean_ci", "p99", "p99_ci", "over_error", "over_error_ci")
    return {"scene": name, "width": size[0], "height": size[1], "error": 0.02,
            "report": {k: report[k] for k in keys},
            "report_share_of_render": report["time_s"] / result.stats["time_total_s"],
            "image": {"pixels": int(e.size), "mean": float(e.mean()), "p99": float(np.percentile(e, 99)),
                      "over_error": float(np.mean(e > 0.02 + ROUNDING))}}


def _pct(x) -> str:
    return "–" if x is None else f"{100 * x:.2f}%"


def _interval(ci) -> str:
    """A 95% interval; an open upper end (too few pixels for that order statistic) as ≥ lo."""
    lo, hi = ci
    return f"≥ {_pct(lo)}" if hi is None else f"{_pct(lo)}–{_pct(hi)}"


def markdown(c: dict, v: dict, load: str) -> str:
    r, i = v["report"], v["image"]
    return "\n".join([
        f"The README's examples, measured (`benchmarks/readme_examples.py`); load average at the start {load}.", "",
        f"**cornell** {c['width']}×{c['height']}, Coherent Lightcuts at a = {c['error']:.0%}, {c['vpls']:,} VPLs "
        f"({c['indirect_vpls']:,} indirect), "
        f"{c['workers']} threads: mean cut {c['cut_mean']:.1f}, {c['shadow_rays'] / 1e6:.1f} M shadow rays, render "
        f"{c['render_s']:.1f} s (scene loading and VPL generation excluded), the whole command {c['command_s']:.1f} s; "
        f"at 320×240 the whole command {c['command_320x240_s']:.1f} s.", "",
        f"**verify** {v['scene']} {v['width']}×{v['height']}, Coherent Lightcuts at a = {v['error']:.0%}, one thread: "
        f"the report of {r['pixels']} pixels against the whole image ({i['pixels']:,} gather points, from a "
        f"brute-force image); the report took {v['report_share_of_render']:.1%} of the render's time.", "",
        "| figure | report | its 95% interval | whole image |", "|---|---|---|---|",
        f"| mean e | {_pct(r['mean'])} | {_interval(r['mean_ci'])} | {_pct(i['mean'])} |",
        f"| p99 e | {_pct(r['p99'])} | {_interval(r['p99_ci'])} | {_pct(i['p99'])} |",
        f"| pixels over a | {_pct(r['over_error'])} | {_interval(r['over_error_ci'])} | {_pct(i['over_error'])} |",
        ""])


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=3, help="the commands' fastest of this many runs")
    p.add_argument("--quick", action="store_true", help="cornell at 160x120, verify on cornell-direct 64x48")
    p.add_argument("--out", type=Path, help="output folder (default: benchmarks/results; with --quick "
                   "a new temporary folder: a tiny run never replaces the committed figures)")
    p.add_argument("--quiet", action="store_true", help="print the table only")
    args = p.parse_args(argv)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))
    if args.repeat < 1:
        p.error("--repeat must be >= 1")
    if args.out is None:
        args.out = Path(tempfile.mkdtemp(prefix="readme_examples-quick-")) if args.quick else RESULTS
        say(f"writing to {args.out}")
    plan = QUICK if args.quick else FULL
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    say("cornell: the caption's render and the README's commands ...")
    c = cornell(plan["cornell"], 1 if args.quick else args.repeat)
    say(f"verify: {plan['verify_scene']}, the report against a brute-force image ...")
    v = verify(plan["verify_scene"], plan["verify_size"], plan["verify"])
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "readme_examples.json").write_text(json.dumps({"cornell": c, "verify": v, "load": load}, indent=1)
                                                   + "\n")
    text = markdown(c, v, load)
    (args.out / "readme_examples.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
