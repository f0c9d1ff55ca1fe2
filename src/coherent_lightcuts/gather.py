"""Gather points: the surface points seen through the pixel centres (one per pixel).

Surfaces reflect on both sides: the shading and geometric normals are flipped to face the
viewer. A pixel whose camera ray misses has no gather point; it shows the environment
radiance (or black). A pixel that sees an emitter's front side also shows its radiance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scene import triangle_normals
from .visibility import Tracer

#: Largest distance, as a fraction of the hit distance t, between the point embree's
#: barycentrics give and the point at t along the ray: float32 rounding of either is ~1e-7
#: (at grazing angles t's error grows, and most such hits are recomputed: by rounding only).
RAY_AGREEMENT = 1e-4


@dataclass(frozen=True)
class GatherPoints:
    """Struct of arrays, C-contiguous, in the layout the C++ core reads.

    pixel : (n,) int64, row-major pixel index (row * width + column)
    position : (n, 3) float32, world space, metres
    normal : (n, 3) float32, unit shading normal facing the viewer
    geo_normal : (n, 3) float32, unit geometric normal on the same side
    wo : (n, 3) float32, unit direction toward the camera
    material : (n,) int32, index into Scene.materials
    """

    pixel: np.ndarray
    position: np.ndarray
    normal: np.ndarray
    geo_normal: np.ndarray
    wo: np.ndarray
    material: np.ndarray

    def __len__(self) -> int:
        return len(self.pixel)

    def subset(self, index) -> GatherPoints:
        return GatherPoints(*(np.ascontiguousarray(getattr(self, f)[index]) for f in
                              ("pixel", "position", "normal", "geo_normal", "wo", "material")))

    def as_core(self) -> dict[str, np.ndarray]:
        return {"position": self.position, "normal": self.normal, "geo_normal": self.geo_normal,
                "wo": self.wo, "material": self.material}


def camera_hits(scene, tracer: Tracer) -> tuple[GatherPoints, np.ndarray]:
    """Gather points of the scene's camera, and the radiance (h*w, 3) float32 that pixels
    show directly: the environment where rays miss, emitters' front sides where seen."""
    geo = scene.geometry
    origins, directions = scene.camera.rays()
    hits = tracer.intersect(origins, directions)
    hit = np.flatnonzero(hits.face >= 0)
    direct = np.zeros((len(origins), 3), np.float32)
    missed = hits.face < 0
    if scene.envmaps and missed.any():
        direct[missed] = sum(env.lookup(directions[missed]) for env in scene.envmaps)

    f = hits.face[hit]
    tri = geo.vertices[geo.faces[f]]
    u, v = hits.u[hit].astype(np.float64), hits.v[hit].astype(np.float64)
    bary, position = _on_triangle(u, v, tri)
    # Embree's u, v are float32 and go wrong on triangles with edges below ~1e-8 m (review
    # 21b: pixels off by up to 0.1 of the scene at 1e-8, everywhere at 1e-10), where its t
    # stays right: where the two disagree, the hit is recomputed in float64.
    along = origins[hit] + hits.t[hit, None].astype(np.float64) * directions[hit]
    off = np.flatnonzero(np.sum((position - along) ** 2, axis=1) > (RAY_AGREEMENT * hits.t[hit]) ** 2)
    if len(off):
        k = hit[off]
        u[off], v[off] = _barycentrics(origins[k], directions[k], tri[off].astype(np.float64), u[off], v[off])
        bary[off], position[off] = _on_triangle(u[off], v[off], tri[off])
    geo_n = triangle_normals(tri)  # as Geometry.face_normals, for the faces seen only
    shading = geo_n.copy()
    smooth = geo.face_smooth[f]
    if smooth.any():
        vn = np.einsum("ij,ijk->ik", bary[smooth], geo.vertex_normals[geo.faces[f[smooth]]])
        length = np.linalg.norm(vn, axis=1, keepdims=True)
        ok = length[:, 0] > 1e-6
        shading[np.flatnonzero(smooth)[ok]] = vn[ok] / length[ok]
    wo = -directions[hit]
    front = np.einsum("ij,ij->i", geo_n, wo) >= 0
    emission = geo.face_emission[f]
    direct[hit[front]] += emission[front]
    geo_n = np.where(front[:, None], geo_n, -geo_n)
    shading = np.where((np.einsum("ij,ij->i", shading, wo) >= 0)[:, None], shading, -shading)
    points = GatherPoints(
        pixel=hit.astype(np.int64),
        position=np.ascontiguousarray(position, dtype=np.float32),
        normal=np.ascontiguousarray(shading, dtype=np.float32),
        geo_normal=np.ascontiguousarray(geo_n, dtype=np.float32),
        wo=np.ascontiguousarray(wo, dtype=np.float32),
        material=np.ascontiguousarray(geo.face_material[f], dtype=np.int32),
    )
    return points, direct


def _on_triangle(u, v, tri) -> tuple[np.ndarray, np.ndarray]:
    """The barycentric weights (k, 3) of (u, v) and the point (k, 3) float64 they give on each
    triangle (k, 3, 3)."""
    bary = np.stack([1 - u - v, u, v], axis=1)
    return bary, np.einsum("ij,ijk->ik", bary, tri)


def _barycentrics(origin, direction, tri, u32, v32) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) float64 of each ray's hit on its triangle (k, 3, 3), by Möller–Trumbore in
    float64, clamped onto the triangle; ``u32``, ``v32`` (embree's) stand in where the
    determinant is 0 (a degenerate triangle embree still hit)."""
    # Component columns (3, k): NumPy's cross and einsum cost 3x as much on (k, 3) rows.
    e1, e2 = (tri[:, 1] - tri[:, 0]).T, (tri[:, 2] - tri[:, 0]).T
    d, s = direction.T, (origin - tri[:, 0]).T

    def cross(a, b):
        return a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]

    def dot(a, b):
        return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]

    p, q = cross(d, e2), cross(s, e1)
    det = dot(e1, p)
    ok = det != 0
    inverse = 1.0 / np.where(ok, det, 1.0)
    u = np.where(ok, dot(s, p) * inverse, u32)
    v = np.where(ok, dot(d, q) * inverse, v32)
    u, v = np.clip(u, 0.0, 1.0), np.clip(v, 0.0, 1.0)
    total = np.maximum(u + v, 1.0)  # beyond the third edge: onto it, in proportion
    return u / total, v / total
