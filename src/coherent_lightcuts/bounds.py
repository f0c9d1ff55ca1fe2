"""NumPy twins of the cluster bounds in ``csrc/bounds.hpp``, in float64.

One function per C++ function, with the same formula and the same branches, so that the
C++ float32 kernels can be tested against them (``tests/test_bounds.py``). Everything
broadcasts: pass ``x[:, None]`` and ``box_min[None]`` to get every (point, cluster) pair.

For a cluster C with box B, cone (axis, cos β) and intensity I_C, seen from point x:
``U = M_ub · G_ub · I_C`` bounds Σ_{j∈C} M_j G_j V_j I_j (visibility ≤ 1), and the
error of the cluster is ``max(L̂, U − L̂)`` (paper eq. 6). The exact terms M_j, G_j are
those of ``csrc/shading.hpp`` (twin: ``reference.unoccluded_contributions``); the bounds
use the same clamps (``min_cos_view`` on n·v, ``min_distance2`` on d²).

Conventions: ``(..., 3)`` arrays are world-space vectors (metres for positions, unit
vectors for directions); ``kind`` is OMNI / ORIENTED / DIRECTIONAL (``vpl.py``); for a
directional cluster the box holds unit directions *toward* the light. A box contains
every point of its cluster; a box with lo = hi (one VPL, or coincident VPLs) or with one
flat axis (coplanar VPLs) is fine. Cosines are stored as cosines (``cone_cos``); a cone
with ``cone_cos <= 0`` (half-angle ≥ 90°) carries no useful information and is ignored.
"""

from __future__ import annotations

import numpy as np

from .vpl import DIRECTIONAL, ORIENTED

#: The C++ widens the projected box by this fraction of Σ|projection extremes| so that
#: float32 rounding of the projections never makes ``box_cos_bound`` optimistic. The twin
#: keeps the same slack (it is part of the formula, not a float64 need) so both agree.
PROJECTION_SLACK = 1e-6

#: Absolute widening of the half-vector box H = (unit directions) + wo: 8 float32 ulps of
#: 1 (``kUnitSlack``). The box of unit directions carries the rounding of a normalisation
#: (≤ ~3 ulps, here and in the evaluation's w) while ``PROJECTION_SLACK`` is relative to
#: |H|; where w + wo nearly cancels (grazing light from straight behind a grazing view)
#: |H| ≪ 1 and that rounding alone sets the direction of h.
UNIT_SLACK = 8 * 2.0**-23


def _f64(a) -> np.ndarray:
    return np.asarray(a, dtype=np.float64)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sum(a * b, axis=-1)


def basis(n) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal t, s with (t, s, n) right-handed, for unit n (Duff et al. 2017).

    n : (..., 3) unit vectors. Returns t, s : (..., 3) float64. No singularity: the sign
    of n_z (−0 counts as negative, as ``std::copysign`` in the core's ``basis``, which this
    twins; Mitsuba's ``shapes.tangents`` takes −0 as positive) picks the branch, so n = ±z works.
    """
    n = _f64(n)
    nx, ny, nz = n[..., 0], n[..., 1], n[..., 2]
    sign = np.copysign(1.0, nz)
    a = -1.0 / (sign + nz)
    b = nx * ny * a
    t = np.stack([1.0 + sign * nx * nx * a, sign * b, -sign * nx], axis=-1)
    s = np.stack([b, sign + ny * ny * a, -ny], axis=-1)
    return t, s


def project(box_min, box_max, u) -> tuple[np.ndarray, np.ndarray]:
    """Range [lo, hi] of dot(u, v) over the box: the extremes of a linear function, attained
    at corners, Σ_i min/max(u_i·lo_i, u_i·hi_i). Shapes (..., 3) → (...), (...)."""
    x0, x1 = u * box_min, u * box_max
    return np.sum(np.fmin(x0, x1), axis=-1), np.sum(np.fmax(x0, x1), axis=-1)


def box_cos_bound(box_min, box_max, axis) -> np.ndarray:
    """Upper bound of cos(angle(axis, v)) over every non-zero v in the box; 1 if it holds 0.

    box_min, box_max : (..., 3) corners of an axis-aligned box of vectors (any unit)
    axis : (..., 3) unit vector

    In the frame (t, s, axis) of ``basis`` the box maps into [x] × [y] × [z] (``project``,
    each range widened by ``PROJECTION_SLACK`` · Σ|extremes|). With z_hi ≥ 0,
        cos ≤ z_hi / sqrt(min x² + min y² + z_hi²)   (min x² = 0 if [x] straddles 0),
    since z / |v| grows with z for z > 0 and is ≤ 0 otherwise; 1 when the denominator is 0.
    With z_hi < 0 every vector points away and
        cos ≤ z_hi / sqrt(max x² + max y² + z_hi²)   (< 0).
    Returns (...) float64 in [−1, 1]. (The C++ first rescales boxes beyond 1e∓15 by a power
    of two, a no-op for the formula; float64 squares of float32 data cannot under- or
    overflow, so the twin needs no rescaling.)
    """
    lo, hi, axis = _f64(box_min), _f64(box_max), _f64(axis)
    t, s = basis(axis)
    xl, xh = project(lo, hi, t)
    yl, yh = project(lo, hi, s)
    zl, zh = project(lo, hi, axis)
    slack = PROJECTION_SLACK * (np.abs(xl) + np.abs(xh) + np.abs(yl) + np.abs(yh) + np.abs(zl) + np.abs(zh))
    xl, xh, yl, yh, zh = xl - slack, xh + slack, yl - slack, yh + slack, zh + slack
    with np.errstate(divide="ignore", invalid="ignore"):
        mx = np.where((xl <= 0) & (xh >= 0), 0.0, np.fmin(xl * xl, xh * xh))
        my = np.where((yl <= 0) & (yh >= 0), 0.0, np.fmin(yl * yl, yh * yh))
        den = np.sqrt(mx + my + zh * zh)
        toward = np.where(den > 0, np.fmin(1.0, zh / den), 1.0)
        mx = np.fmax(xl * xl, xh * xh)
        my = np.fmax(yl * yl, yh * yh)
        away = zh / np.sqrt(mx + my + zh * zh)
    return np.where(zh >= 0, toward, away)


def box_distance2(box_min, box_max, x) -> np.ndarray:
    """Squared distance (...) from points x (..., 3) to the box; 0 inside or on it."""
    d = np.fmax(0.0, np.fmax(_f64(box_min) - x, x - _f64(box_max)))
    return _dot(d, d)


def box_max_distance(box_min, box_max, x) -> np.ndarray:
    """Largest distance (...) from x (..., 3) to a point of the box (its farthest corner)."""
    d = np.fmax(np.abs(_f64(box_min) - x), np.abs(_f64(box_max) - x))
    return np.sqrt(_dot(d, d))


def normalized_box(box_min, box_max, dmin, dmax) -> tuple[np.ndarray, np.ndarray]:
    """Box of the unit vectors v/|v| for v in the box, given dmin ≤ |v| ≤ dmax (dmin > 0).

    Component-wise: v_i/|v| ≥ lo_i/dmax if lo_i ≥ 0, else ≥ lo_i/dmin; v_i/|v| ≤ hi_i/dmax
    if hi_i ≤ 0, else ≤ hi_i/dmin; clamped to [−1, 1]. dmin, dmax : (...) broadcast
    against (..., 3). With dmin = 0 the result is meaningless (the callers return inf).
    """
    lo, hi = _f64(box_min), _f64(box_max)
    dmin, dmax = _f64(dmin)[..., None], _f64(dmax)[..., None]
    with np.errstate(divide="ignore", invalid="ignore"):
        out_lo = np.where(lo >= 0, lo / dmax, lo / dmin)
        out_hi = np.where(hi <= 0, hi / dmax, hi / dmin)
    return np.fmax(-1.0, out_lo), np.fmin(1.0, out_hi)


def geometric_bound(kind, box_min, box_max, cone_axis, cone_cos, x, min_distance2) -> np.ndarray:
    """Upper bound (...) float64 of the geometric term G over the cluster, seen from x.

    kind : (...) uint8; box_min, box_max : (..., 3) positions (metres), or unit directions
    toward the light for DIRECTIONAL; cone_axis : (..., 3) unit; cone_cos : (...) cos β;
    x : (..., 3) point, metres; min_distance2 : the d² clamp of the evaluation (0: none).

        omni:        G ≤ 1 / max(d_min², clamp)            (inf if that is 0: x in the box)
        oriented:    G ≤ cos_ub / max(d_min², clamp), the cone trick: θ_min, the smallest
                     angle between the cone axis and x − y (y in the box), is bounded below
                     through cos θ ≤ box_cos_bound(x − B, axis); cos_ub = 1 if θ ≤ β, else
                     cos(θ − β) = cos θ cos β + sin θ sin β clamped to [0, 1]; only when
                     cos β > 0 (a cone of half-angle ≥ 90° bounds nothing)
        directional: G = 1
    The factor is divided by d² (not multiplied by 1/d²): in float32 1/d² overflows for
    d² < 3e-39, and inf · 0 would give NaN just behind a cone.
    """
    kind = np.asarray(kind)
    lo, hi, x = _f64(box_min), _f64(box_max), _f64(x)
    cos_beta = _f64(cone_cos)
    d2 = np.fmax(box_distance2(lo, hi, x), float(min_distance2))
    cos_theta = box_cos_bound(x - hi, x - lo, cone_axis)
    sin_theta = np.sqrt(np.fmax(0.0, 1.0 - cos_theta * cos_theta))
    sin_beta = np.sqrt(np.fmax(0.0, 1.0 - cos_beta * cos_beta))
    factor = np.fmax(0.0, np.fmin(1.0, cos_theta * cos_beta + sin_theta * sin_beta))
    use_cone = (kind == ORIENTED) & (cos_beta > 0) & (cos_theta < cos_beta)
    factor = np.where(use_cone, factor, 1.0)
    with np.errstate(divide="ignore"):
        g = np.where(d2 > 0, factor / np.where(d2 > 0, d2, 1.0), np.inf)
    return np.where(kind == DIRECTIONAL, 1.0, g)


def material_bound(diffuse, specular, exponent, n, wo, kind, box_min, box_max, x,
                   min_cos_view) -> np.ndarray:
    """Upper bound (..., 3) float64 of the material term M = f_r·cos_i over every
    direction toward the cluster, at a point x with shading normal n and view direction wo.

    diffuse, specular : (..., 3) ρ_d and k_s; exponent : (...) Blinn exponent e ≥ 0;
    n, wo : (..., 3) unit vectors (n faces the viewer); kind, box_min, box_max, x : as in
    ``geometric_bound``; min_cos_view : the clamp of n·v (``tolerances.MIN_COS_VIEW``).

    With W the box of directions toward the cluster (B − x, or B for DIRECTIONAL) and
    cos_ub = box_cos_bound(W, n):
        diffuse:  ρ_d / π · cos_ub
        glossy:   k_s · D_ub / (4 max(n·v, min_cos_view)), using F ≤ 1 and G ≤ 1, with
                  D_ub = (e + 2) / (2π) · max(0, cos_h)^e, cos_h = box_cos_bound(H, n) and
                  H = (box of unit vectors of W, ``normalized_box``) + wo, widened by
                  ``UNIT_SLACK``: the half-angle bound, since h ∝ w + wo. Only where
                  max(k_s) > 0.
    Zero where cos_ub ≤ 0 (no direction toward the cluster is above the surface); inf for
    a glossy material when x is in a positional box (d_min = 0: no bound on directions).
    """
    kind = np.asarray(kind)
    lo, hi, x = _f64(box_min), _f64(box_max), _f64(x)
    n, wo = _f64(n), _f64(wo)
    kd, ks, e = _f64(diffuse), _f64(specular), _f64(exponent)
    directional = (kind == DIRECTIONAL)[..., None]
    toward_lo = np.where(directional, lo, lo - x)
    toward_hi = np.where(directional, hi, hi - x)
    cos_ub = box_cos_bound(toward_lo, toward_hi, n)
    result = kd * (cos_ub / np.pi)[..., None]

    dmin = np.sqrt(box_distance2(lo, hi, x))
    unit_lo, unit_hi = normalized_box(toward_lo, toward_hi, dmin, box_max_distance(lo, hi, x))
    unit_lo = np.where(directional, lo, unit_lo)
    unit_hi = np.where(directional, hi, unit_hi)
    cos_h = box_cos_bound(unit_lo + wo - UNIT_SLACK, unit_hi + wo + UNIT_SLACK, n)
    d_ub = (e + 2.0) / (2.0 * np.pi) * np.fmax(0.0, cos_h) ** e
    nv = np.fmax(float(min_cos_view), _dot(n, wo))
    glossy = np.broadcast_to(np.max(ks, axis=-1) > 0, cos_ub.shape)
    with np.errstate(invalid="ignore"):
        result = np.where(glossy[..., None], result + ks * (d_ub / (4.0 * nv))[..., None], result)
    inside = glossy & ~directional[..., 0] & ~(dmin > 0)
    result = np.where(inside[..., None], np.inf, result)
    return np.where((cos_ub > 0)[..., None], result, 0.0)


__all__ = ["PROJECTION_SLACK", "UNIT_SLACK", "basis", "box_cos_bound", "box_distance2", "box_max_distance",
           "geometric_bound", "material_bound", "normalized_box", "project"]
