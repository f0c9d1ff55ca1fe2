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
    bary = np.stack([1 - u - v, u, v], axis=1)
    position = np.einsum("ij,ijk->ik", bary, tri)  # on the triangle, in float64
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
