"""The verification report: a render's measured error at a sample of its pixels.

A sample of the render's gather points is recomputed exactly, by brute force over every
VPL with the same shading and shadow rays (``reference.brute_force``), and each sampled
pixel's error is measured, in luminance, as

    e = |Y − Y_exact| / (Y_exact + (f/a)·L_a),

with a, f and L_a the render's own ``error``, ``floor_fraction`` and adaptation luminance.
The threshold of the renderer at the exact value is T = a·Y_exact + f·L_a, so

    e ≤ a   ⟺   |Y − Y_exact| ≤ T(Y_exact):

the pixel is within the render's threshold of the exact value. A pixel counts as over a when
e > a + ``ROUNDING``: the core shades in float32, and brute force sums the same terms rounded
another way, so an exact render (a = 0) still differs from it, by e of 2e-8 to 1e-7 (measured,
Blinn exponents up to 10^4 included). With the default f = a/10
the floor term (f/a)·L_a is L_a/10. (At a = 0 the ratio f/a is undefined; the floor is then
L_a/10, and e ≤ a means exact.) Y and Y_exact are the luminance of the VPLs' light only:
what a pixel shows directly (an emitter's front face, the environment) is the same in both
and does not enter the denominator. Pixels without a gather point are exact and not sampled.

The sample is spread over the image: the gather points, ordered along a Z-order curve of
their pixel coordinates (so that a run of the order is a compact patch of the image) and
rotated by a random offset, are cut into as many runs of (nearly) equal length as pixels
are asked for, and one point is drawn uniformly from each run. Every gather point is drawn
with the same probability (the random rotation evens out the runs' lengths), so the
sample's mean and share estimate the image's without bias (and its percentiles the image's
percentiles).

The 95% confidence intervals treat the sample as independent draws: the bias-corrected and
accelerated (BCa) bootstrap for the mean (e is skewed, a long tail of few large errors, and
Student's t then covers too rarely at a hundred pixels), Wilson's score interval for the
share over a, and the distribution-free interval of order statistics
(``scipy.stats.quantile_test``) for the 99th percentile; an upper end the sample cannot
give is None (JSON null), and so is every figure of a render without gather points (no
camera ray hits the scene). Stratification and drawing without replacement only reduce the
true spread, so the intervals err on the wide side (markedly only when the sample is a
sizeable share of the image). When the sample is the whole image, the figures are exact
and each interval is its figure.
"""

from __future__ import annotations

import time

import numpy as np
from scipy import stats as scistats

from . import color
from .cuts import FLOOR_PER_ERROR
from .gather import GatherPoints
from .reference import brute_force
from .visibility import Tracer
from .vpl import VPLSet

#: e within this of a is float32 rounding, not error: a pixel is over a when e > a + ROUNDING.
ROUNDING = 1e-6
#: Confidence level of every interval of the report.
CONFIDENCE = 0.95
#: Resamples of the mean's bootstrap interval (scipy's default; ~0.1 s at 512 pixels).
BOOTSTRAP_RESAMPLES = 9999


def floor_luminance(error: float, floor_fraction: float, adaptation_luminance: float) -> float:
    """The floor term (f/a)·L_a of e's denominator (L_a/10 at a = 0, see the module doc)."""
    ratio = floor_fraction / error if error > 0 else FLOOR_PER_ERROR
    return ratio * adaptation_luminance


def relative_errors(y: np.ndarray, y_exact: np.ndarray, floor: float) -> np.ndarray:
    """e = |y − y_exact| / (y_exact + floor), (n,) float64; 0/0 is 0 and x/0 is inf."""
    diff = np.abs(np.asarray(y, np.float64) - y_exact)
    denominator = np.asarray(y_exact, np.float64) + floor
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(diff > 0, diff / denominator, 0.0)


def sample_points(pixel: np.ndarray, width: int, count: int, rng: np.random.Generator) -> np.ndarray:
    """Indices (count,) int64, sorted, of ``count`` gather points spread over the image.

    pixel : (n,) int64, row-major pixel index of each gather point.
    Every point has probability count/n of being drawn (see the module doc); all of them
    when count ≥ n.
    """
    n = len(pixel)
    if count >= n:
        return np.arange(n, dtype=np.int64)
    row, col = np.divmod(np.asarray(pixel, np.int64), width)
    order = np.argsort(_morton(col, row), kind="stable")
    order = np.roll(order, -int(rng.integers(n)))
    edges = (np.arange(count + 1, dtype=np.int64) * n) // count
    sizes = np.diff(edges)
    picks = edges[:-1] + np.minimum((rng.random(count) * sizes).astype(np.int64), sizes - 1)
    return np.sort(order[picks])


def _morton(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Z-order code (uint64) of non-negative coordinates below 2^32, bits interleaved."""
    def spread(v):
        v = v.astype(np.uint64) & np.uint64(0xFFFFFFFF)
        for shift, mask in ((16, 0x0000FFFF0000FFFF), (8, 0x00FF00FF00FF00FF), (4, 0x0F0F0F0F0F0F0F0F),
                            (2, 0x3333333333333333), (1, 0x5555555555555555)):
            v = (v | (v << np.uint64(shift))) & np.uint64(mask)
        return v

    return spread(x) | (spread(y) << np.uint64(1))


def summarise(e: np.ndarray, error: float, population: int, rng: np.random.Generator) -> dict:
    """The report's figures for errors ``e`` (k,) sampled from ``population`` gather points
    (``rng``: the bootstrap's resampling)."""
    k = len(e)
    out = {"pixels": k}
    if k == 0:  # no gather point (no camera ray hits the scene): nothing measured, no figure
        return {**out, "mean": None, "mean_ci": [None, None], "p50": None, "p99": None, "p99_ci": [None, None],
                "max": None, "over_error": None, "over_error_ci": [None, None]}
    over = int(np.count_nonzero(e > error + ROUNDING))
    mean, p99 = float(np.mean(e)), float(np.percentile(e, 99))
    out.update(mean=mean, p50=float(np.percentile(e, 50)), p99=p99, max=float(np.max(e)), over_error=over / k)
    if k >= population:  # the whole image: exact figures
        return {**out, "mean_ci": [mean, mean], "p99_ci": [p99, p99], "over_error_ci": [over / k] * 2}
    out["mean_ci"] = _mean_interval(e, rng)
    ci = scistats.quantile_test(e, p=0.99).confidence_interval(CONFIDENCE)
    # nan: too few pixels for that side (no order statistic is far enough out; above: fewer
    # than 368, as 0.99^367 > 0.025).
    out["p99_ci"] = [0.0 if np.isnan(ci.low) else float(ci.low), None if np.isnan(ci.high) else float(ci.high)]
    ci = scistats.binomtest(over, k).proportion_ci(CONFIDENCE, method="wilson")
    out["over_error_ci"] = [float(ci.low), float(ci.high)]
    return out


def _mean_interval(e: np.ndarray, rng: np.random.Generator) -> list[float]:
    """BCa bootstrap interval of the mean: [0, None] (no upper bound) from one pixel, or when an
    e is infinite (a pixel of exact value 0 under a floor of 0 that is not 0); [m, m] when
    every e is the same (the bootstrap sees no spread)."""
    if len(e) < 2 or not np.all(np.isfinite(e)):
        return [0.0, None]
    if np.ptp(e) == 0:
        return [float(e[0])] * 2
    ci = scistats.bootstrap((e,), np.mean, confidence_level=CONFIDENCE, n_resamples=BOOTSTRAP_RESAMPLES,
                            batch=1000, method="BCa", rng=rng).confidence_interval
    return [float(ci.low), float(ci.high)]


def verification_report(points: GatherPoints, radiance: np.ndarray, materials: dict, vpls: VPLSet,
                        tracer: Tracer, ray_offset: float, width: int, *, pixels: int, error: float,
                        floor_fraction: float, adaptation_luminance: float, seed: int,
                        min_distance: float = 0.0) -> dict:
    """``stats["verify"]`` of a render (the module doc says what each figure is).

    points : the render's gather points; radiance : (n, 3) its VPL radiance at each of them.
    pixels : how many to verify (all of them if there are fewer). Seeded by ``seed``.
    min_distance : the render's VPL singularity clamp (metres), applied to the brute force too.
    """
    t0 = time.perf_counter()
    rng = np.random.default_rng([seed, 0x7E51F7])
    index = sample_points(points.pixel, width, pixels, rng)
    exact, counters = brute_force(points.subset(index), materials, vpls, tracer, ray_offset, min_distance)
    floor = floor_luminance(error, floor_fraction, adaptation_luminance)
    e = relative_errors(color.luminance(np.asarray(radiance, np.float64)[index]), color.luminance(exact), floor)
    report = summarise(e, error, len(points), rng)
    report.update(error=error, floor_luminance=floor, confidence=CONFIDENCE, shadow_rays=counters["shadow_rays"],
                  time_s=time.perf_counter() - t0)
    return report


def summary_line(report: dict) -> str:
    """One line for the command line: mean and p99 of e, and the share over a."""
    a = report["error"]
    if report["pixels"] == 0:
        return "verified no pixel: no camera ray hits the scene (every pixel is exact)"
    lo, hi = report["over_error_ci"]
    return (f"verified {report['pixels']:,} pixels against brute force: e mean {report['mean']:.2%}, "
            f"p99 {report['p99']:.2%}, {report['over_error']:.1%} over a = {a:.2%} "
            f"(95% CI {lo:.1%}–{hi:.1%}), {report['time_s']:.2f} s")


__all__ = ["CONFIDENCE", "floor_luminance", "relative_errors", "sample_points", "summarise", "summary_line",
           "verification_report"]
