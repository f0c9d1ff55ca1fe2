"""Mitsuba 3's glossy BSDFs as this project's material (Lambertian + Torrance–Sparrow with
Blinn's distribution, ``scene.Material``): the roughness mapping, the Fresnel factors and the
plastic coating's diffuse term. How close each is to Mitsuba's own BSDF is measured in
``tests/test_mitsuba_xml.py``."""

from __future__ import annotations

import numpy as np

from .scene import Material


def blinn_exponent(alpha: float) -> float:
    """Blinn exponent e of a Beckmann roughness α: e = 2/α² − 2 (Walter et al. 2007, eq. 28).

    The two distributions then agree in the peak and in the second moment of the slope;
    Blinn's (n·h)^e and Beckmann's exp(−tan²θ/α²) differ by O(α²) in the lobe. The GGX
    distribution gets the same mapping (its α is close to Beckmann's for the same
    highlight width, but its long tail has no Blinn counterpart). The error of the whole
    lobe, measured against Mitsuba's microfacet models, is in ``tests/test_mitsuba_xml.py``.
    """
    return 2.0 / alpha**2 - 2.0


def fresnel_dielectric(cos_i: np.ndarray, eta: float) -> np.ndarray:
    """Unpolarised Fresnel reflectance of a dielectric interface of relative IOR ``eta``
    (transmitted / incident side), for cosines of incidence ``cos_i`` in [0, 1]."""
    cos_i = np.asarray(cos_i, dtype=np.float64)
    sin_t2 = (1 - cos_i**2) / eta**2
    tir = sin_t2 >= 1
    cos_t = np.sqrt(np.maximum(0.0, 1 - sin_t2))
    rs = (cos_i - eta * cos_t) / (cos_i + eta * cos_t)
    rp = (eta * cos_i - cos_t) / (eta * cos_i + cos_t)
    return np.where(tir, 1.0, 0.5 * (rs**2 + rp**2))


def diffuse_fresnel_reflectance(eta: float, samples: int = 4096) -> float:
    """Hemispherical (cosine-weighted) average of the Fresnel reflectance: 2∫F(cos)cos dcos,
    by the midpoint rule (error < 1e-6 at 4096 samples)."""
    mu = (np.arange(samples) + 0.5) / samples
    return float(np.mean(2 * mu * fresnel_dielectric(mu, eta)))


def plastic_material(name: str, diffuse: np.ndarray, specular: np.ndarray, eta: float, alpha: float,
                     nonlinear: bool) -> Material:
    """Mitsuba's (rough)plastic as Lambertian + Blinn lobe.

    Mitsuba's diffuse term is ρ·t(θ_i)·t(θ_o) / (π η² (1 − r_int)), with t the coating's
    transmittance and r_int its internal diffuse reflectance (ρ·r_int if ``nonlinear``).
    Here each t is its cosine-weighted mean over the hemisphere, 1 − r_ext (the external
    diffuse Fresnel reflectance), so that the albedo is right on average over directions;
    the angular falloff of t is lost (measured against Mitsuba in the tests). The coating's
    lobe: k_s = specular_reflectance · F0 (the Fresnel factor at normal incidence), exponent
    ``blinn_exponent(alpha)``. The interface is taken as smooth for t and r_int.
    """
    f0 = float(fresnel_dielectric(1.0, eta))
    t = 1 - diffuse_fresnel_reflectance(eta)
    r_int = diffuse_fresnel_reflectance(1.0 / eta)
    denominator = 1 - (diffuse * r_int if nonlinear else r_int)
    kd = diffuse * t**2 / (eta**2 * denominator)
    return Material(name, np.clip(kd, 0.0, 1.0), np.clip(specular * f0, 0.0, 1.0), blinn_exponent(alpha))


def conductor_f0(eta: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Normal-incidence reflectance of a conductor of complex IOR η + ik, per channel."""
    return ((eta - 1) ** 2 + k**2) / ((eta + 1) ** 2 + k**2)


def conductor_material(name: str, eta: np.ndarray, k: np.ndarray, specular: np.ndarray, alpha: float) -> Material:
    """Mitsuba's (rough)conductor as a Blinn lobe: k_s = specular_reflectance · F0(η, k)
    (the Fresnel factor at normal incidence, folded into k_s as this project's material
    does), exponent ``blinn_exponent(alpha)``, no diffuse part."""
    return Material(name, np.zeros(3), np.clip(specular * conductor_f0(eta, k), 0.0, 1.0), blinn_exponent(alpha))
