"""The core's material term M = f_r · cos θ_i (csrc/shading.hpp) against properties every
physically based BRDF has, by numerical integration of the core's own values, not by a
copy of its formula:

* reciprocity: f_r(ω_i, ω_o) = f_r(ω_o, ω_i), off the peak too;
* energy: the albedo ∫ f_r cos θ_i dω_i is at most 1 (k_s = 1, Fresnel folded in as 1) for
  every view, grazing ones included, and the Lambertian lobe's is exactly ρ_d;
* the lobe's normalisation: seen head-on, the albedo of Blinn's lobe with V-cavity masking
  is the 1D integral 2π ∫ D(θ_h) G(θ_h) cos θ_h sin θ_h dθ_h, with D(θ) = (e+2)/(2π) cos^e θ
  (∫ D cos θ_h dω_h = 1) and G = min(1, 2 cos θ_i) for a head-on view: → 1 for sharp lobes.

The core is evaluated through ``_core.all_pairs`` with one directional VPL of unit
irradiance straight "up" and one gather point per direction, rotated so that the
direction to the light is the one wanted: then the contribution is M itself.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import quad

from coherent_lightcuts import _core, tolerances

EXPONENTS = [1, 10, 100, 1000]


def _to_z(w: np.ndarray) -> np.ndarray:
    """Rotations R (s, 3, 3) with R·w = +z for unit w (s, 3) (Rodrigues' formula)."""
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(w, z)
    s, c = np.linalg.norm(axis, axis=1), w @ z
    k = np.where(s[:, None] > 1e-12, axis / np.maximum(s, 1e-300)[:, None], [1.0, 0.0, 0.0])
    cross = np.zeros((len(w), 3, 3))
    cross[:, 0, 1], cross[:, 0, 2], cross[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    cross[:, 1, 0], cross[:, 2, 0], cross[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    return np.eye(3)[None] + s[:, None, None] * cross + (1 - c)[:, None, None] * (cross @ cross)


def material_term(wi: np.ndarray, wo: np.ndarray, diffuse, specular, exponent: float) -> np.ndarray:
    """(s,) M(ω_i, ω_o) of the core, red channel, for directions ω_i (s, 3) and ω_o (3,) or
    (s, 3) in a frame whose normal is +z: each configuration is rotated so that ω_i points
    at the VPL."""
    n = len(wi)
    rot = _to_z(wi)
    f32 = lambda a: np.ascontiguousarray(a, np.float32)  # noqa: E731
    normal = rot[:, :, 2]
    points = {"position": f32(np.zeros((n, 3))), "normal": f32(normal), "geo_normal": f32(normal),
              "wo": f32(np.einsum("sij,sj->si", rot, np.broadcast_to(wo, (n, 3)))), "material": np.zeros(n, np.int32)}
    materials = {"diffuse": f32([[diffuse] * 3]), "specular": f32([[specular] * 3]), "exponent": f32([exponent])}
    light = {"kind": np.array([2], np.uint8), "position": f32([[0, 0, 1]]), "normal": f32([[0, 0, 0]]),
             "intensity": f32([[1, 1, 1]])}
    out = _core.all_pairs(points, materials, light, 0, 1, tolerances.MIN_COS_VIEW, 0.0, 0.0)
    m = np.zeros(n)
    m[out["point"]] = out["contribution"][:, 0]
    return m


def _half_vectors(exponent: float, nodes: int = 100, turns: int = 128):
    """Gauss–Legendre nodes in θ_h (up to where cos^e θ_h is negligible, e^−72) times a
    uniform rule in φ: half vectors (m, 3) around +z and their solid-angle weights (m,)."""
    top = min(np.pi / 2, 12 / np.sqrt(exponent))
    x, w = np.polynomial.legendre.leggauss(nodes)
    theta, weight = (x + 1) * top / 2, w * top / 2
    phi = (np.arange(turns) + 0.5) * 2 * np.pi / turns
    t, p = np.meshgrid(theta, phi, indexing="ij")
    h = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1).reshape(-1, 3)
    return h, (weight[:, None] * np.sin(t) * (2 * np.pi / turns)).reshape(-1)


def glossy_albedo(wo: np.ndarray, exponent: float) -> float:
    """∫ M dω_i of the pure glossy lobe (k_s = 1), over half vectors: ω_i = 2(ω_o·h)h − ω_o,
    dω_i = 4 (ω_o·h) dω_h. Directions below the surface contribute 0."""
    h, dw = _half_vectors(exponent)
    cos_oh = h @ wo
    wi = 2 * cos_oh[:, None] * h - wo
    up = (cos_oh > 0) & (wi[:, 2] > 0)
    m = np.zeros(len(h))
    m[up] = material_term(wi[up], wo, 0.0, 1.0, exponent)
    return float(np.sum(m * 4 * np.where(up, cos_oh, 0.0) * dw))


def _view(deg: float) -> np.ndarray:
    return np.array([np.sin(np.radians(deg)), 0.0, np.cos(np.radians(deg))])


@pytest.mark.parametrize("exponent", EXPONENTS)
def test_head_on_albedo_of_the_glossy_lobe_is_its_normalised_integral(exponent):
    def integrand(t):
        d = (exponent + 2) / (2 * np.pi) * np.cos(t) ** exponent
        g = min(1.0, 2 * (2 * np.cos(t) ** 2 - 1))  # head-on: 2(n·h)(n·v)/(v·h) = 2 ≥ 1
        return d * g * np.cos(t) * np.sin(t)

    expected = 2 * np.pi * quad(integrand, 0, np.pi / 4, points=[np.pi / 6], limit=200)[0]
    got = glossy_albedo(_view(0), exponent)
    np.testing.assert_allclose(got, expected, rtol=3e-4)  # measured: 6e-5 (e = 1) to 4e-6
    if exponent >= 100:  # the lobe lies within 30° of the normal, where G = 1: ∫ D cos = 1
        np.testing.assert_allclose(got, 1.0, rtol=3e-4)


@pytest.mark.parametrize("exponent", EXPONENTS)
def test_glossy_albedo_is_at_most_one_at_every_view(exponent):
    """Down to 89.7°, below the n·v clamp (MIN_COS_VIEW = 0.01, at 89.43°)."""
    albedo = np.array([glossy_albedo(_view(deg), exponent) for deg in (0, 30, 60, 80, 89, 89.7)])
    # Quadrature error: ~1e-4, up to 2.5e-3 at the grazing views (twice the nodes: measured).
    assert np.all(albedo <= 1 + np.array([3e-4] * 4 + [3e-3] * 2)), albedo
    assert np.all(albedo > 0.45), albedo  # measured ≥ 0.50 (e = 1, head-on: a broad lobe loses to the horizon)


def test_lambertian_albedo_is_rho():
    x, w = np.polynomial.legendre.leggauss(64)
    cos_t, weight = (x + 1) / 2, w / 2  # cos θ_i over [0, 1]: dω = d(cos θ) dφ
    phi = (np.arange(64) + 0.5) * 2 * np.pi / 64
    c, p = np.meshgrid(cos_t, phi, indexing="ij")
    s = np.sqrt(1 - c * c)
    wi = np.stack([s * np.cos(p), s * np.sin(p), c], axis=-1).reshape(-1, 3)
    m = material_term(wi, _view(35), 0.6, 0.0, 1.0)
    np.testing.assert_allclose(np.sum(m * np.repeat(weight, 64) * 2 * np.pi / 64), 0.6, rtol=1e-5)


@pytest.mark.parametrize("exponent", [1, 10, 100])
@pytest.mark.parametrize("diffuse", [0.0, 0.3])
def test_the_brdf_is_reciprocal(exponent, diffuse):
    """f_r = M / cos θ_i at random pairs of directions, both above 6° over the horizon (the
    n·v clamp is not reciprocal), on and far off the peak; float32: ~e ulps."""
    rng = np.random.default_rng(exponent)
    def directions(k):
        v = rng.normal(size=(k, 3))
        v[:, 2] = np.abs(v[:, 2]) + 0.1
        return v / np.linalg.norm(v, axis=1, keepdims=True)
    a, b = directions(400), directions(400)
    b[:100] = np.array([-1, -1, 1]) * a[:100]  # mirror pairs: the peak
    f_ab = material_term(a, b, diffuse, 0.7, exponent) / a[:, 2]
    f_ba = material_term(b, a, diffuse, 0.7, exponent) / b[:, 2]
    assert np.all(f_ab[:100] > 0.05) and np.mean(f_ab > 0) > 0.5  # (far off a sharp peak: underflow)
    np.testing.assert_allclose(f_ab, f_ba, rtol=1e-5 + 32 * exponent * np.finfo(np.float32).eps, atol=1e-30)
