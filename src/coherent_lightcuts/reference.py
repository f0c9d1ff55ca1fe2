"""Brute force: the exact sum over every VPL with visibility, the oracle of the package.

L(x) = Σ_j M_j(x) · G_j(x) · V_j(x) · I_j over all VPLs j (see ``csrc/shading.hpp``).
The C++ core lists every pair with a non-zero unoccluded contribution together with its
shadow ray; embree answers all of them in one call per chunk; sums run in float64 in a
fixed order (VPLs ascending), so the result does not depend on tiling or worker count.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from . import _core, tolerances
from .errors import Stopped
from .gather import GatherPoints
from .visibility import Tracer
from .vpl import DIRECTIONAL, ORIENTED, VPLSet

#: Pairs per core call: bounds memory at ~44 bytes a pair (about 46 MB).
PAIRS_PER_CHUNK = 1 << 20


def brute_force(points: GatherPoints, materials: dict, vpls: VPLSet, tracer: Tracer,
                ray_offset: float, min_distance: float = 0.0,
                stop: threading.Event | None = None) -> tuple[np.ndarray, dict]:
    """Radiance (n, 3) float64 at each gather point, and counters (rays, seconds). Once
    ``stop`` is set, the next chunk of pairs raises ``Stopped``."""
    n, k = len(points), len(vpls)
    radiance = np.zeros((n, 3))
    stats = {"shadow_rays": 0, "time_estimate_s": 0.0, "time_trace_s": 0.0}
    step = max(1, PAIRS_PER_CHUNK // max(k, 1))
    core_points = points.as_core()
    core_vpls = vpls.as_core()
    for begin in range(0, n, step):
        if stop is not None and stop.is_set():
            raise Stopped
        chunk = {key: a[begin:begin + step] for key, a in core_points.items()}
        t0 = time.perf_counter()
        pairs = _core.all_pairs(chunk, materials, core_vpls, 0, k, tolerances.MIN_COS_VIEW,
                                min_distance**2, ray_offset)
        t1 = time.perf_counter()
        occluded = tracer.occluded(pairs["origin"], pairs["direction"], pairs["tfar"])
        t2 = time.perf_counter()
        radiance[begin:begin + step] = _core.accumulate_visible(pairs, occluded, len(chunk["material"]))
        stats["shadow_rays"] += len(occluded)
        stats["time_estimate_s"] += time.perf_counter() - t2 + (t1 - t0)
        stats["time_trace_s"] += t2 - t1
    return radiance, stats


def unoccluded_contributions(points: GatherPoints, materials: dict, vpls: VPLSet,
                             min_distance: float = 0.0) -> np.ndarray:
    """NumPy twin of the core's shading: M·G·I for every pair, (n, k, 3) float64, no shadows."""
    x = points.position.astype(np.float64)[:, None]
    n = points.normal.astype(np.float64)[:, None]
    wo = points.wo.astype(np.float64)[:, None]
    p = vpls.position.astype(np.float64)[None]
    kind = vpls.kind[None]
    d = p - x
    dist2 = np.einsum("ijk,ijk->ij", d, d)
    dist = np.sqrt(dist2)
    with np.errstate(divide="ignore", invalid="ignore"):
        wi = np.where((kind == DIRECTIONAL)[..., None], p, d / dist[..., None])
        g = np.where(kind == DIRECTIONAL, 1.0, 1.0 / np.maximum(dist2, min_distance**2))
        cos_l = np.maximum(0.0, -np.einsum("ijk,jk->ij", wi, vpls.normal.astype(np.float64)))
        g = np.where(kind == ORIENTED, g * cos_l, g)
        g = np.where((kind != DIRECTIONAL) & ~(dist > 0), 0.0, g)
        wi = np.nan_to_num(wi)
    cos_i = np.einsum("ijk,ijk->ij", n, wi)
    mat = points.material
    kd = materials["diffuse"].astype(np.float64)[mat][:, None]
    ks = materials["specular"].astype(np.float64)[mat][:, None]
    e = materials["exponent"].astype(np.float64)[mat][:, None]
    h = wi + wo
    h /= np.maximum(np.linalg.norm(h, axis=-1, keepdims=True), 1e-300)
    nh = np.clip(np.einsum("ijk,ijk->ij", n, h), 0.0, 1.0)
    vh = np.maximum(tolerances.MIN_COS_VIEW_HALF, np.einsum("ijk,ijk->ij", wo, h))
    nv = np.maximum(tolerances.MIN_COS_VIEW, np.einsum("ijk,ijk->ij", n, wo))
    distribution = (e + 2) / (2 * np.pi) * nh**e
    masking = np.minimum(1.0, np.minimum(2 * nh * nv / vh, 2 * nh * cos_i / vh))
    m = kd * (cos_i / np.pi)[..., None] + ks * (distribution * masking / (4 * nv))[..., None]
    m = np.where((cos_i > 0)[..., None], m, 0.0)
    return m * g[..., None] * vpls.intensity.astype(np.float64)[None]


__all__ = ["brute_force", "unoccluded_contributions"]
