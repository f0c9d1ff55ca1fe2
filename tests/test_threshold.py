"""The threshold T(L) = a·Y(L) + f·L_a (DESIGN.md §5): the default floor fraction f = a/10,
the settings ``floor_fraction`` and ``adaptation_luminance``, and the pre-pass that gives L_a.

The effective threshold is the one the cuts were built with: ``render()``'s image must be,
bit for bit, that of the cut engine run directly with the floor this file computes (and
not that of another floor), and its cuts must meet the criterion under that T, checked by
``tests/oracle.py`` from brute force per VPL.
"""

from __future__ import annotations

import numpy as np
import pytest

from coherent_lightcuts import color, load_scene, render
from coherent_lightcuts.render import estimate_adaptation_luminance
from coherent_lightcuts.visibility import Tracer
from oracle import Pipeline, check_cuts

SCENE = """
[camera]
position = [0, -3, 2]
look_at = [0, 0, 0.3]
up = [0, 0, 1]
fov_deg = 50
width = 24
height = 18

[materials.white]
diffuse = 0.7
[materials.dark]
diffuse = [0.1, 0.05, 0.02]

[[meshes]]
shape = "quad"
corners = [[-3, -3, 0], [3, -3, 0], [3, 3, 0], [-3, 3, 0]]
material = "white"
[[meshes]]
shape = "box"
min = [-0.6, -0.3, 0]
max = [0.2, 0.5, 0.8]
material = "dark"

[[lights]]
type = "area"
shape = "quad"
corners = [[-1, -0.5, 2], [-1, 0.5, 2], [0, 0.5, 2], [0, -0.5, 2]]
radiance = 3
vpls = 200

[[lights]]
type = "point"
position = [2, -1, 0.5]
intensity = 0.3
"""

METHODS = ["lightcuts", "coherent"]
SIZE = dict(width=24, height=18)
ERROR = 0.04


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    path = tmp_path_factory.mktemp("threshold") / "scene.toml"
    path.write_text(SCENE)
    return load_scene(path)


def _engine(pipe: Pipeline, method: str, floor: float):
    return pipe.lightcuts(floor=floor) if method == "lightcuts" else pipe.coherent(16, floor=floor)


@pytest.mark.parametrize("method", METHODS)
def test_the_default_floor_is_a_tenth_of_the_error(scene, method):
    """With L_a given (10× the image's, so that the floor decides most cuts) and no floor
    fraction, the floor is a/10 · L_a: not a · L_a, not 0."""
    la = 10 * estimate_adaptation_luminance(*_prepass(scene))
    result = render(scene, method, error=ERROR, adaptation_luminance=la, workers=1, **SIZE)
    assert result.stats["floor_fraction"] == ERROR / 10 and result.stats["adaptation_luminance"] == la
    pipe = Pipeline.of(scene, error=ERROR, adaptation_luminance=la, floor_fraction=ERROR / 10, **SIZE)
    cuts = _engine(pipe, method, ERROR / 10 * la)
    assert result.image.tobytes() == pipe.image(cuts.radiance).tobytes()
    report = check_cuts(pipe, cuts)
    assert report["worst_error_over_threshold"] > 0.9  # some cut stopped just under this T
    for floor in (ERROR * la, 0.0):  # the floor matters: other floors give other images
        assert pipe.image(_engine(pipe, method, floor).radiance).tobytes() != result.image.tobytes(), floor


@pytest.mark.parametrize("method", METHODS)
def test_floor_fraction_and_adaptation_luminance_are_those_given(scene, method):
    f, la = 0.3, 0.05  # floor 0.015: far above a/10 · L_a of this scene
    result = render(scene, method, error=ERROR, floor_fraction=f, adaptation_luminance=la, workers=1, **SIZE)
    assert result.stats["floor_fraction"] == f and result.stats["adaptation_luminance"] == la
    pipe = Pipeline.of(scene, error=ERROR, floor_fraction=f, adaptation_luminance=la, **SIZE)
    cuts = _engine(pipe, method, f * la)
    assert result.image.tobytes() == pipe.image(cuts.radiance).tobytes()
    check_cuts(pipe, cuts)
    y = color.luminance(result.image).reshape(-1)[pipe.points.pixel].astype(np.float64)
    np.testing.assert_allclose(result.maps["threshold"].reshape(-1)[pipe.points.pixel], ERROR * y + f * la,
                               rtol=1e-5)
    default = render(scene, method, error=ERROR, workers=1, **SIZE)
    assert default.image.tobytes() != result.image.tobytes()
    assert default.stats["cut_size_mean"] > result.stats["cut_size_mean"]  # a higher floor: smaller cuts


def _prepass(scene, seed: int = 0):
    pipe = Pipeline.of(scene, seed=seed, **SIZE)
    return pipe.points, pipe.materials, pipe.vpls, pipe.tracer, pipe.scene.ray_offset, seed


def test_the_adaptation_luminance_is_the_log_average_of_brute_force(scene):
    """The pre-pass over every point and every VPL is exact: the log-average luminance of
    the lit pixels of brute force. Its default (one point in 64, 256 VPLs) is near it, and
    render() uses it."""
    points, materials, vpls, tracer, offset, seed = _prepass(scene)
    pipe = Pipeline.of(scene, **SIZE)
    y = pipe.brute @ color.luminance_weights().astype(np.float64)
    exact = float(np.exp(np.mean(np.log(y[y > 0]))))
    full = estimate_adaptation_luminance(points, materials, vpls, tracer, offset, seed, stride=1, samples=len(vpls))
    np.testing.assert_allclose(full, exact, rtol=1e-5)
    sparse = estimate_adaptation_luminance(points, materials, vpls, tracer, offset, seed)
    assert 0.5 * exact < sparse < 2 * exact, (sparse, exact)
    assert render(scene, "lightcuts", workers=1, **SIZE).stats["adaptation_luminance"] == sparse


def test_the_pre_pass_scales_its_sample_of_vpls_to_all_of_them(scene):
    """The pre-pass sums ``samples`` of the N VPLs, scaled by N/samples, an unbiased estimate
    of each point's radiance: with 48 of this scene's 201 VPLs, its log-average is that of
    brute force within the sampling noise, over every seed (the default 256 samples take every
    VPL of this scene, so the test above cannot see the scale; without it L_a is 48/201 of it)."""
    points, materials, vpls, tracer, offset, _ = _prepass(scene)
    y = Pipeline.of(scene, **SIZE).brute @ color.luminance_weights().astype(np.float64)
    exact = float(np.exp(np.mean(np.log(y[y > 0]))))
    assert len(vpls) == 201
    ratio = np.array([estimate_adaptation_luminance(points, materials, vpls, tracer, offset, seed, stride=1,
                                                    samples=48) / exact for seed in range(8)])
    assert np.all((ratio > 0.5) & (ratio < 2)), ratio
    assert 0.8 < np.exp(np.mean(np.log(ratio))) < 1.25, ratio


def test_the_pre_pass_stops_growing_with_the_image(scene, monkeypatch):
    """One point in ``stride``, but at most ``max_points``: the pre-pass traces at most
    max_points x samples rays, whatever the image's size."""
    points, materials, vpls, tracer, offset, seed = _prepass(scene)
    traced = []
    occluded = Tracer.occluded

    def counting(self, origins, directions, tfar):
        traced.append(len(tfar))
        return occluded(self, origins, directions, tfar)

    monkeypatch.setattr(Tracer, "occluded", counting)
    samples = 16
    capped = estimate_adaptation_luminance(points, materials, vpls, tracer, offset, seed, stride=1, samples=samples,
                                           max_points=50)
    assert 0 < sum(traced) <= 50 * samples
    traced.clear()
    full = estimate_adaptation_luminance(points, materials, vpls, tracer, offset, seed, stride=1, samples=samples)
    assert len(points) > 50 and sum(traced) > 50 * samples  # (below the default cap: every point)
    assert capped != full
