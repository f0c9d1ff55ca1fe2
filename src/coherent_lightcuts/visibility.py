"""Ray queries through embreex: the only module that imports it.

embreex quirks handled here, and tested in tests/test_visibility.py:
* it wants C-contiguous float32 (n, 3) origins and directions and checks neither the
  second dimension nor the layout, so we coerce and check;
* ``OCCLUDED`` answers int32 sentinels, 0 for occluded and -1 for free: converted to bool;
* ``tnear`` is fixed at 0: callers offset origins (``Scene.ray_offset``);
* it may write into the ``dists`` array it is given: we pass a private copy;
* an empty batch is answered without calling it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_EMBREE_DTYPE = np.float32
#: embreex's own "no far limit": a finite float32 that embree treats as unbounded.
_FAR = np.float32(1e37)


@dataclass
class Hits:
    """Closest hits: ``face`` (n,) int64, -1 on a miss; ``t`` (n,) float32 distance along the
    unit direction; ``u``, ``v`` (n,) float32 barycentrics of vertices 1 and 2."""

    face: np.ndarray
    t: np.ndarray
    u: np.ndarray
    v: np.ndarray


def _rays(origins, directions) -> tuple[np.ndarray, np.ndarray]:
    o = np.ascontiguousarray(origins, dtype=_EMBREE_DTYPE)
    d = np.ascontiguousarray(directions, dtype=_EMBREE_DTYPE)
    if o.ndim != 2 or o.shape[1] != 3 or o.shape != d.shape:
        raise ValueError(f"origins and directions must both be (n, 3), got {o.shape} and {d.shape}")
    return o, d


class Tracer:
    """An embree scene over one triangle mesh (the whole scene, emitters included).

    vertices : (v, 3) float, world space, metres (kept as float32, the copy embree reads)
    faces : (f, 3) int, indices into vertices (kept as int32)

    Thread-safe: any number of threads may trace through one tracer at once (embreex keeps
    no state per call in the scene and releases the GIL while it traces).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self._scene = rtcore_scene.EmbreeScene()
        v = np.ascontiguousarray(vertices, dtype=_EMBREE_DTYPE)
        f = np.ascontiguousarray(faces, dtype=np.int32)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise ValueError(f"vertices must be (v, 3) and faces (f >= 1, 3), got {v.shape} and {f.shape}")
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError("faces index outside the vertex array")
        self._mesh = TriangleMesh(self._scene, v, f)  # keep a reference: embree shares the buffers
        self.vertices, self.faces = v, f
        # embree builds the BVH at the first query, in whichever call comes first and holding
        # the GIL: build it here, where its cost belongs.
        self._scene.run(np.zeros((1, 3), _EMBREE_DTYPE), np.array([[0, 0, 1]], _EMBREE_DTYPE), query="OCCLUDED")

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """Closest hit of each ray (directions need not be unit; t is in their units)."""
        o, d = _rays(origins, directions)
        if len(o) == 0:
            e = np.zeros(0, np.float32)
            return Hits(np.zeros(0, np.int64), e, e, e)
        out = self._scene.run(o, d, output=1)
        face = out["primID"].astype(np.int64)
        return Hits(face, out["tfar"].astype(np.float32), out["u"], out["v"])

    def occluded(self, origins: np.ndarray, directions: np.ndarray, tfar: np.ndarray) -> np.ndarray:
        """(n,) bool: is anything hit on (0, tfar)? tfar (n,) float, inf allowed."""
        o, d = _rays(origins, directions)
        far = np.array(tfar, dtype=_EMBREE_DTYPE, copy=True).reshape(-1)
        if far.shape != (len(o),):
            raise ValueError(f"tfar must be ({len(o)},), got {np.shape(tfar)}")
        if len(o) == 0:
            return np.zeros(0, dtype=bool)
        np.minimum(far, _FAR, out=far)
        return self._scene.run(o, d, dists=far, query="OCCLUDED") == 0
