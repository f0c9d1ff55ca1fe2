"""The verification report against full brute-force images.

Every figure of the report estimates the same figure over the whole image; the oracle is
the brute-force image of the same scene, its errors computed here, inline, from the two
images. The intervals must cover the whole image's figures at their stated rate over
many draws, and be no wider than the spread of the sample requires.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy import stats as scistats

from coherent_lightcuts import color, load_scene, render, verify
from coherent_lightcuts.gather import camera_hits
from coherent_lightcuts.visibility import Tracer


def _full_image_errors(scene, result, brute) -> tuple[np.ndarray, np.ndarray]:
    """(pixel index (n,), e (n,)) at every gather point, from the render and brute-force images."""
    points, direct = camera_hits(scene, Tracer(scene.geometry.vertices, scene.geometry.faces))

    def y(image):  # the VPLs' light only: what the pixel shows directly is the same in both
        return color.luminance(image.reshape(-1, 3)[points.pixel].astype(np.float64) - direct[points.pixel])

    s = result.stats
    a, f, la = s["error"], s["floor_fraction"], s["adaptation_luminance"]
    exact = y(brute.image)
    # e <= a exactly when |Y - Y_exact| <= a Y_exact + f L_a, the threshold at the exact value
    # (at a = 0 the floor is L_a / 10, the default f's).
    return points.pixel, np.abs(y(result.image) - exact) / (exact + (f / a if a > 0 else 0.1) * la)


@pytest.fixture(scope="module")
def cornell():
    scene = load_scene("cornell-direct").with_resolution(64, 48)
    result = render(scene, "lightcuts", error=0.01, workers=1)
    return scene, result, render(scene, "brute", workers=1)


@pytest.fixture(scope="module")
def shirley6():
    scene = load_scene("shirley6").with_resolution(48, 36)
    result = render(scene, "coherent", error=0.02, block=8, workers=1)
    return scene, result, render(scene, "brute", workers=1)


# ----------------------------------------------------------------------------- the error e
def test_e_at_most_a_means_within_the_threshold_of_the_exact_value():
    rng = np.random.default_rng(1)
    exact = rng.exponential(size=20000) * rng.choice([0, 1], size=20000, p=[0.1, 0.9])
    y = exact * (1 + rng.normal(0, 0.05, size=exact.size)) + rng.normal(0, 0.01, size=exact.size).clip(0)
    for a, f, la in [(0.02, 0.002, 0.7), (0.05, 0.02, 0.3), (0.01, 0.0, 1.0)]:
        e = verify.relative_errors(y, exact, verify.floor_luminance(a, f, la))
        within = np.abs(y - exact) <= a * exact + f * la
        margin = np.abs(np.abs(y - exact) - (a * exact + f * la)) > 1e-12  # off the boundary
        assert np.array_equal((e <= a)[margin], within[margin])
    assert verify.floor_luminance(0.02, 0.002, 0.5) == pytest.approx(0.05)  # the default f: L_a/10
    assert verify.floor_luminance(0.0, 0.0, 0.5) == pytest.approx(0.05)
    assert list(verify.relative_errors(np.array([0.0, 1.0]), np.zeros(2), 0.0)) == [0.0, np.inf]


# ----------------------------------------------------------------------------- the sample
def test_every_point_is_drawn_with_the_same_probability():
    # 10 points in 4 runs: without the random rotation, runs of 2 and 3 would draw their
    # points with probability 1/2 and 1/3.
    pixel = np.arange(10, dtype=np.int64) * 7
    rng = np.random.default_rng(2)
    draws = 5000
    counts = np.zeros(10)
    for _ in range(draws):
        index = verify.sample_points(pixel, 5, 4, rng)
        assert len(np.unique(index)) == 4 and np.all(np.diff(index) > 0)
        counts[index] += 1
    # Each count is binomial(draws, 0.4); the test fails on a deviation of over ~4.4 sigma.
    expected = draws * 0.4
    assert np.all(np.abs(counts - expected) < 4.4 * np.sqrt(expected * 0.6)), counts / draws
    assert list(verify.sample_points(pixel, 5, 10, rng)) == list(range(10))
    assert list(verify.sample_points(pixel, 5, 99, rng)) == list(range(10))


def test_sample_is_spread_over_the_image():
    width, height, count = 64, 48, 48
    pixel = np.arange(width * height, dtype=np.int64)
    rng = np.random.default_rng(3)
    for _ in range(50):
        row, col = np.divmod(pixel[verify.sample_points(pixel, width, count, rng)], width)
        quadrant = (row >= height // 2) * 2 + (col >= width // 2)
        # A simple random sample puts 12 ± 3 in each quadrant, and some quadrant is off by more
        # than 3 in 36 of these 50 draws; the strata (runs of 64 points) never are.
        assert np.all(np.abs(np.bincount(quadrant, minlength=4) - 12) <= 3)


# ----------------------------------------------------------------------------- the intervals
@pytest.mark.parametrize("case", ["cornell", "shirley6"])  # the fixtures (cornell: cornell-direct)
def test_intervals_cover_the_full_image_at_their_stated_rate(case, request, monkeypatch):
    scene, result, brute = request.getfixturevalue(case)
    pixel, e = _full_image_errors(scene, result, brute)
    a = result.stats["error"]
    truth = {"mean": e.mean(), "p99": np.percentile(e, 99), "over_error": np.mean(e > a)}
    assert 0.01 < truth["over_error"] < 0.5  # a share the test can see
    monkeypatch.setattr(verify, "BOOTSTRAP_RESAMPLES", 999)  # the same interval, resampled less finely
    count, draws = 400, 200  # 400: above the 368 pixels a finite upper bound on p99 at 95% needs
    covered = dict.fromkeys(truth, 0)
    width = dict.fromkeys(truth, 0.0)
    for seed in range(draws):
        rng = np.random.default_rng([seed, 7])
        index = verify.sample_points(pixel, scene.camera.width, count, rng)
        report = verify.summarise(e[index], a, len(e), rng)
        for key, value in truth.items():
            lo, hi = report[f"{key}_ci"]
            assert hi is not None, key
            covered[key] += lo <= value <= hi
            width[key] += (hi - lo) / draws
    # Under a true rate of 95%, fewer than 180 of 200 happens with probability < 0.1%.
    assert all(c >= 180 for c in covered.values()), covered
    # Not wider than needed: the width of an interval from 400 independent draws, with slack.
    z = scistats.norm.ppf(0.975)
    p = truth["over_error"]
    assert width["mean"] < 1.3 * 2 * z * e.std() / np.sqrt(count)
    assert width["over_error"] < 1.3 * 2 * z * np.sqrt(p * (1 - p) / count)


# ----------------------------------------------------------------------------- in a render
@pytest.mark.parametrize("method", ["lightcuts", "coherent"])
def test_report_of_every_pixel_is_the_full_image(method):
    scene = load_scene("cornell-direct").with_resolution(40, 30)
    brute = render(scene, "brute", workers=1)
    # A floor fraction other than a/10: e's floor is (f/a) L_a.
    result = render(scene, method, error=0.02, floor_fraction=0.005, verify=10**6, workers=1)
    _, e = _full_image_errors(scene, result, brute)
    report = result.stats["verify"]
    assert report["pixels"] == len(e)
    assert report["floor_luminance"] == pytest.approx(0.25 * result.stats["adaptation_luminance"])
    tol = dict(rel=1e-6, abs=1e-6)  # the image is float32 (2^-24 of Y), the report's radiance float64
    for key, value in [("mean", e.mean()), ("p50", np.median(e)), ("p99", np.percentile(e, 99)),
                       ("max", e.max()), ("over_error", np.mean(e > 0.02 + verify.ROUNDING))]:
        assert report[key] == pytest.approx(value, **tol), key
        assert report[f"{key}_ci"] == pytest.approx([value, value], **tol) if f"{key}_ci" in report else True
    assert report["over_error"] > 0


@pytest.mark.parametrize("method", ["lightcuts", "coherent"])
def test_an_exact_render_has_no_pixel_over_a(method):
    """At a = 0 the cuts refine until every bound left is 0: the image is brute force's up to
    float32 rounding, which is not error (review 21b: 98% of the pixels counted over a = 0).
    But a render off by more than rounding still counts."""
    scene = load_scene("cornell-direct").with_resolution(24, 18)
    brute = render(scene, "brute", workers=1)
    result = render(scene, method, error=0.0, max_cut=10**6, verify=10**6, workers=1)
    _, e = _full_image_errors(scene, result, brute)
    assert e.max() < verify.ROUNDING / 10  # the images differ by rounding at most
    report = result.stats["verify"]
    assert report["pixels"] == len(e) and report["over_error"] == 0
    off = verify.summarise(e + 3 * verify.ROUNDING, 0.0, len(e), np.random.default_rng(0))
    assert off["over_error"] == 1


def test_verify_changes_nothing_else_and_is_deterministic(cornell):
    scene, plain, _ = cornell
    first = render(scene, "lightcuts", error=0.01, verify=64, workers=1)
    second = render(scene, "lightcuts", error=0.01, verify=64, workers=1)
    assert np.array_equal(first.image, plain.image)
    assert "verify" not in plain.stats
    a, b = dict(first.stats["verify"]), dict(second.stats["verify"])
    assert a.pop("time_s") >= 0 and b.pop("time_s") >= 0
    assert a == b and a["pixels"] == 64 and a["shadow_rays"] > 0
    assert a["mean_ci"][0] <= a["mean"] <= a["mean_ci"][1]
    assert a["over_error_ci"][0] <= a["over_error"] <= a["over_error_ci"][1]
    assert "verified 64 pixels" in verify.summary_line(a | {"time_s": 0.0})


@pytest.mark.parametrize("value", [-1, 2.5, True, "64"])
def test_bad_verify_is_a_value_error_naming_it(value):
    scene = load_scene("cornell-direct").with_resolution(8, 6)
    with pytest.raises(ValueError, match="verify"):
        render(scene, "lightcuts", verify=value, workers=1)


def test_brute_force_is_not_verified_against_itself():
    with pytest.raises(ValueError, match="verify.*brute"):
        render(load_scene("cornell-direct").with_resolution(8, 6), "brute", verify=10, workers=1)


def test_a_render_without_gather_points_reports_no_figure():
    # Every camera ray misses: no pixel to measure, so no figure (a mean of 0.00% would claim
    # a measurement), and the summary says why.
    scene = load_scene("cornell-direct").with_resolution(8, 6)
    cam = scene.camera
    away = replace(cam, look_at=2 * cam.position - cam.look_at)  # the box is behind the camera
    result = render(replace(scene, camera=away), "lightcuts", verify=10, workers=1)
    report = result.stats["verify"]
    assert report["pixels"] == 0 and report["mean"] is None and report["over_error_ci"] == [None, None]
    assert verify.summary_line(report).startswith("verified no pixel: no camera ray hits the scene")
