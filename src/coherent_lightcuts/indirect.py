"""Indirect VPLs by particle tracing (instant radiosity), through embreex.

Particles leave the scene's direct VPLs, chosen in proportion to their flux (luminance):
oriented VPLs emit cosine-distributed, omni ones uniformly, directional ones as parallel
rays from a disk covering the scene's bounding sphere. At every diffuse hit a particle of
flux Φ deposits an oriented VPL of intensity I = ρ_d·Φ/π about the surface normal, then
continues cosine-distributed with Russian roulette on max(ρ_d). Specular lobes neither
deposit nor scatter particles (the gi scenes are diffuse).

Flux is normalised by the number of paths started, so the estimate is unbiased: paths
are traced until ``count`` VPLs exist, and only the last path is cut short.
"""

from __future__ import annotations

import numpy as np

from . import color
from .shapes import tangents
from .vpl import DIRECTIONAL, OMNI, ORIENTED, VPLSet

#: Hard cap on bounces; Russian roulette ends paths long before in any albedo < 1 scene.
MAX_BOUNCES = 64


def _cosine_directions(n: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    u = rng.random((len(n), 2))
    r, phi = np.sqrt(u[:, 0]), 2 * np.pi * u[:, 1]
    t, s = tangents(n)
    z = np.sqrt(np.maximum(0.0, 1 - u[:, 0]))
    return (r * np.cos(phi))[:, None] * t + (r * np.sin(phi))[:, None] * s + z[:, None] * n


def _emit(scene, direct: VPLSet, count: int, rng: np.random.Generator):
    """Origins, directions and RGB flux of ``count`` particles.

    Each particle carries the one-sample estimate Φ_j / p_j of the total emitted flux;
    the caller divides by the number of paths.
    """
    lo, hi = scene.bounds
    centre, radius = (lo + hi) / 2, np.linalg.norm(hi - lo) / 2
    flux = direct.flux()
    flux[direct.kind == DIRECTIONAL] *= np.pi * radius**2  # E over the covering disk
    weight = np.maximum(color.luminance(flux), 0)
    p = weight / weight.sum()
    j = rng.choice(len(direct), size=count, p=p)
    kind = direct.kind[j]
    pos = direct.position[j].astype(np.float64)
    nrm = direct.normal[j].astype(np.float64)
    d = np.empty((count, 3))
    o = pos.copy()
    ori, omni, dirl = kind == ORIENTED, kind == OMNI, kind == DIRECTIONAL
    d[ori] = _cosine_directions(nrm[ori], rng)
    v = rng.normal(size=(int(omni.sum()), 3))
    d[omni] = v / np.linalg.norm(v, axis=1, keepdims=True)
    if dirl.any():
        toward = pos[dirl]
        t, s = tangents(toward)
        u = rng.random((len(toward), 2))
        r, phi = radius * np.sqrt(u[:, 0]), 2 * np.pi * u[:, 1]
        o[dirl] = centre + toward * radius * 1.01 + (r * np.cos(phi))[:, None] * t + (r * np.sin(phi))[:, None] * s
        d[dirl] = -toward
    particle_flux = flux[j] / p[j][:, None]
    o[ori] += nrm[ori] * scene.ray_offset  # leave the emitter surface
    return o, d, particle_flux


def indirect_vpls(scene, direct: VPLSet, count: int, rng: np.random.Generator,
                  max_bounces: int | None = None) -> VPLSet:
    """``count`` indirect oriented VPLs; ``max_bounces`` limits deposits per path (None: RR)."""
    geo = scene.geometry
    tracer = scene.tracer()
    albedo = np.array([m.diffuse for m in scene.materials], dtype=np.float64)[geo.face_material]
    normals = geo.face_normals
    bounces = MAX_BOUNCES if max_bounces is None else max_bounces
    found_pos, found_nrm, found_int, found_path, found_bounce = [], [], [], [], []
    started, total = 0, 0
    while total < count:
        batch = max(count - total, 1024)
        o, d, phi = _emit(scene, direct, batch, rng)
        path = np.arange(started, started + batch)
        for bounce in range(bounces):
            hits = tracer.intersect(o, d)
            ok = hits.face >= 0
            o, d, phi, path, f, t = o[ok], d[ok], phi[ok], path[ok], hits.face[ok], hits.t[ok]
            if len(o) == 0:
                break
            x = o + d * t[:, None].astype(np.float64)
            n = normals[f] * np.where(np.einsum("ij,ij->i", normals[f], d) < 0, 1.0, -1.0)[:, None]
            rho = albedo[f]
            dep = np.max(rho, axis=1) > 0
            found_pos.append(x[dep]), found_nrm.append(n[dep]), found_int.append(phi[dep] * rho[dep] / np.pi)
            found_path.append(path[dep]), found_bounce.append(np.full(int(dep.sum()), bounce))
            q = np.max(rho, axis=1)
            survive = rng.random(len(q)) < q
            phi = phi[survive] * rho[survive] / q[survive, None]
            n, x, path = n[survive], x[survive], path[survive]
            o, d = x + n * scene.ray_offset, _cosine_directions(n, rng)
        started += batch
        total = sum(len(p) for p in found_path)
        if started > 1000 * count and total == 0:
            raise ValueError(f"{scene.path or scene.name}: indirect_vpls = {count}: particle tracing deposits no "
                             "indirect VPLs: every surface is black or missed")
    path = np.concatenate(found_path)
    order = np.lexsort((np.concatenate(found_bounce), path))[:count]
    paths_used = int(path[order[-1]]) + 1
    intensity = np.concatenate(found_int)[order] / paths_used
    return VPLSet.make(ORIENTED, np.concatenate(found_pos)[order], np.concatenate(found_nrm)[order],
                       intensity, indirect=count)
