"""Lightcuts against the brute-force oracle over the same VPLs.

The exact invariant (STYLE.md): for every pixel, |L_lightcuts − L_brute| ≤ Σ over the final
cut of max(L̂, U − L̂), per channel — both the estimate and the true contribution of each
cluster lie in [0, U]. And every cluster left on a cut meets the threshold unless the cut
reached max_cut.
"""

from __future__ import annotations

import numpy as np
import pytest

from coherent_lightcuts import data, load_scene, render

#: Slack for float rounding: leaf estimates are (M·G)·I in float32 where brute force
#: computes (M·I)·G, and images are stored as float32 (2^-24 relative each).
RELATIVE_SLACK = 1e-5


def _has_data() -> bool:
    d = data.data_dir()
    return d is not None and (d / "conference" / "conference.zip").exists()


SMALL = ["cornell-direct", "shirley6"]
DATA = ["conference", "conference-diffuse", "conference-diffuse-gi", "statues", "statues-diffuse"]
SCENES = SMALL + [pytest.param(s, marks=[pytest.mark.data, pytest.mark.skipif(not _has_data(), reason="no data")])
                  for s in DATA]


def _assert_within_bounds(lc, brute) -> None:
    bound = lc.maps["error_bound"]
    diff = np.abs(lc.image.astype(np.float64) - brute.image.astype(np.float64))
    slack = RELATIVE_SLACK * np.maximum(lc.image, brute.image) + 1e-30
    bad = diff > bound + slack
    assert not bad.any(), (
        f"{int(bad.any(axis=2).sum())} pixels exceed their error bound, e.g. at {np.argwhere(bad)[0].tolist()}: "
        f"|diff| {diff[bad][0]:.6g} > bound {bound[bad][0]:.6g}")


def _assert_criterion(lc, max_cut: int) -> None:
    m = lc.maps
    hit = m["cut_size"] > 0
    met = m["largest_error"] <= m["threshold"]
    capped = m["cut_size"] >= max_cut
    assert np.all(met[hit] | capped[hit]), "a cut stopped with a cluster above its threshold"


@pytest.mark.parametrize("name", SCENES)
def test_every_pixel_within_the_error_bound_of_brute_force(name):
    scene = load_scene(name)
    size = dict(width=20, height=15, workers=1)
    lc = render(scene, method="lightcuts", **size)
    brute = render(scene, method="brute", **size)
    _assert_within_bounds(lc, brute)
    _assert_criterion(lc, scene.render.max_cut)
    # The bound is not vacuous: the cut is far smaller than the light count on average.
    assert lc.stats["cut_size_mean"] < 0.5 * len(scene.vpls())


def test_zero_error_reproduces_brute_force():
    scene = load_scene("cornell-direct")
    size = dict(width=16, height=12, workers=1)
    lc = render(scene, method="lightcuts", error=0.0, max_cut=10**6, **size)
    brute = render(scene, method="brute", **size)
    np.testing.assert_allclose(lc.image, brute.image, rtol=1e-5, atol=1e-7)


def test_huge_error_leaves_the_cut_at_the_roots():
    scene = load_scene("shirley6")
    lc = render(scene, method="lightcuts", error=1e9, width=16, height=12, workers=1)
    hit = lc.maps["cut_size"] > 0
    assert lc.stats["adaptation_luminance"] > 0
    assert np.all(lc.maps["cut_size"][hit] == 1)  # one tree (oriented VPLs): its root


def test_tighter_threshold_gives_larger_cuts_and_smaller_error():
    scene = load_scene("cornell-direct")
    size = dict(width=16, height=12, workers=1)
    brute = render(scene, method="brute", **size).image
    previous_cut, previous_err = 0.0, np.inf
    for error in (0.1, 0.02, 0.005):
        lc = render(scene, method="lightcuts", error=error, **size)
        err = np.abs(lc.image - brute).mean()
        assert lc.stats["cut_size_mean"] > previous_cut
        assert err <= previous_err
        previous_cut, previous_err = lc.stats["cut_size_mean"], err


def test_max_cut_is_respected():
    scene = load_scene("cornell-direct")
    lc = render(scene, method="lightcuts", max_cut=5, width=16, height=12, workers=1)
    assert lc.maps["cut_size"].max() <= 5
    assert lc.stats["max_cut_pixels"] == int(np.sum(lc.maps["cut_size"] >= 5))


def test_lightcuts_is_deterministic_and_independent_of_workers():
    scene = load_scene("cornell-direct")
    a = render(scene, method="lightcuts", width=40, height=30, workers=1)
    b = render(scene, method="lightcuts", width=40, height=30, workers=2)
    assert a.image.tobytes() == b.image.tobytes()
    np.testing.assert_array_equal(a.maps["cut_size"], b.maps["cut_size"])
