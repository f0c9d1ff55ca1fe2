"""Lightcuts against the brute-force oracle over the same VPLs.

The exact invariant (STYLE.md): for every pixel, |L_lightcuts − L_brute| ≤ Σ over the final
cut of max(L̂, U − L̂), per channel — both the estimate and the true contribution of each
cluster lie in [0, U]. And every cluster left on a cut meets the threshold unless the cut
reached max_cut. Both are checked by ``tests/oracle.py`` on the final cuts themselves, from
brute force per VPL, never from the bounds or thresholds the renderer reports.
"""

from __future__ import annotations

import numpy as np
import pytest

from coherent_lightcuts import data, load_scene, render
from oracle import Pipeline, check_cuts


def _has_data() -> bool:
    d = data.data_dir()
    return d is not None and (d / "conference" / "conference.zip").exists()


SMALL = ["cornell-direct", "shirley6"]
DATA = ["conference", "conference-diffuse", "conference-diffuse-gi", "statues", "statues-diffuse"]
SCENES = SMALL + ["cornell"] + [
    pytest.param(s, marks=[pytest.mark.data, pytest.mark.skipif(not _has_data(), reason="no data")]) for s in DATA]


@pytest.mark.parametrize("name", SCENES)
def test_every_pixel_within_the_error_bound_of_brute_force(name):
    """The invariants of the module docstring, recomputed from the trees, the points and
    brute force per VPL (tests/oracle.py), on the cuts render() makes."""
    scene = load_scene(name)
    size = dict(width=20, height=15) if name in SMALL else dict(width=10, height=8)  # indirect: 2-3·10⁴ VPLs
    pipe = Pipeline.of(scene, **size)
    lc = pipe.lightcuts()
    report = check_cuts(pipe, lc)
    result = render(scene, method="lightcuts", workers=1, **size)
    assert result.image.tobytes() == pipe.image(lc.radiance).tobytes()
    assert result.stats["adaptation_luminance"] == pipe.adaptation_luminance
    assert result.stats["floor_fraction"] == scene.render.error / 10
    # The check has teeth: many clusters were left, some within 10% of their threshold;
    # and the bound is not vacuous: the cut is far smaller than the light count on average.
    assert report["clusters"] > 10 * report["points"] and report["worst_error_over_threshold"] > 0.9
    assert result.stats["cut_size_mean"] < 0.5 * len(scene.vpls())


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
    capped = (lc.maps["cut_size"] >= 5) & (lc.maps["largest_error"] > lc.maps["threshold"])
    assert lc.stats["max_cut_pixels"] == int(np.sum(capped)) > 0


def test_a_cut_of_every_vpl_is_exact_and_not_counted_as_capped():
    """At a = 0 and no floor every cut refines to single VPLs: with max_cut the VPL count the
    cuts that reach it hold every VPL, exact (brute force's image), which the cap did not stop
    short; one cluster less, the cap stops them."""
    scene = load_scene("cornell-direct")
    n = len(scene.vpls())
    exact = dict(method="lightcuts", error=0.0, floor_fraction=0.0, width=8, height=6, workers=1)
    full = render(scene, max_cut=n, **exact)
    brute = render(scene, method="brute", width=8, height=6, workers=1)
    np.testing.assert_allclose(full.image, brute.image, rtol=1e-5, atol=1e-12)
    assert np.sum(full.maps["cut_size"] >= n) > 0 and full.stats["max_cut_pixels"] == 0
    short = render(scene, max_cut=n - 1, **exact)
    assert short.stats["max_cut_pixels"] == np.sum(short.maps["cut_size"] >= n - 1) > 0


def test_lightcuts_is_deterministic_and_independent_of_workers():
    scene = load_scene("cornell-direct")
    a = render(scene, method="lightcuts", width=40, height=30, workers=1)
    b = render(scene, method="lightcuts", width=40, height=30, workers=2)
    assert a.image.tobytes() == b.image.tobytes()
    np.testing.assert_array_equal(a.maps["cut_size"], b.maps["cut_size"])
