"""Triangle meshes of the scene-file primitives, the placement transform, unit vectors and
directions.

The mesh functions return ``(vertices (v, 3) float64, faces (f, 3) int64)``. Faces wind
counter-clockwise seen from the side their normal points to (right-hand rule).
"""

from __future__ import annotations

import math

import numpy as np

from . import tolerances


def quads(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Planar quads from ``corners (n, 4, 3)``; normal = (c1 - c0) x (c2 - c0)."""
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 3)
    base = 4 * np.arange(len(corners))[:, None]
    # (0, 1, 2), (2, 3, 0): the split trimesh applies to an OBJ's quads, so that a quad
    # written inline and the same quad read from a file give identical triangles.
    faces = np.concatenate([base + [0, 1, 2], base + [2, 3, 0]], axis=1).reshape(-1, 3)
    return corners.reshape(-1, 3), faces


def box(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box with outward normals."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    faces = [
        [[x0, y0, z0], [x0, y1, z0], [x1, y1, z0], [x1, y0, z0]],  # -z
        [[x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]],  # +z
        [[x0, y0, z0], [x1, y0, z0], [x1, y0, z1], [x0, y0, z1]],  # -y
        [[x0, y1, z0], [x0, y1, z1], [x1, y1, z1], [x1, y1, z0]],  # +y
        [[x0, y0, z0], [x0, y0, z1], [x0, y1, z1], [x0, y1, z0]],  # -x
        [[x1, y0, z0], [x1, y1, z0], [x1, y1, z1], [x1, y0, z1]],  # +x
    ]
    return quads(np.array(faces))


def sphere(center: np.ndarray, radius: float, subdivisions: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Icosphere with outward normals (trimesh's), its vertices on the sphere: what rests on the
    sphere touches it. Its area, and so a sphere light's power, falls short of the sphere's:
    by 7.2%, 1.9%, 0.48%, 0.12%, 0.03% at 1 to 5 subdivisions."""
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(mesh.vertices) + np.asarray(center, dtype=np.float64), np.asarray(mesh.faces)


def disk(segments: int) -> tuple[np.ndarray, np.ndarray]:
    """A regular polygon in z = 0 of the unit disk's area π, normal +z (a triangle fan)."""
    radius = math.sqrt(2 * math.pi / (segments * math.sin(2 * math.pi / segments)))
    phi = 2 * math.pi * np.arange(segments) / segments
    rim = np.stack([radius * np.cos(phi), radius * np.sin(phi), np.zeros(segments)], axis=1)
    vertices = np.concatenate([np.zeros((1, 3)), rim])
    k = np.arange(segments)
    faces = np.stack([np.zeros(segments, np.int64), 1 + k, 1 + (k + 1) % segments], axis=1)
    return vertices, faces


#: Vectors whose largest |component| lies within this range square, and take products with
#: unit vectors, without overflow or underflow in float64.
_SAFE_RANGE = (1e-150, 1e150)


def unit(v) -> np.ndarray:
    """The finite 3-vector ``v`` at unit length, zero if it is zero. Outside ``_SAFE_RANGE``
    the norm's squares overflow (or underflow), where ``v / |v|`` would be zero or NaN, so
    such a ``v`` is scaled by its largest component first."""
    v = np.asarray(v, dtype=np.float64)
    largest = np.abs(v).max()
    if not largest > 0:
        return np.zeros(3)
    if not _SAFE_RANGE[0] < largest < _SAFE_RANGE[1]:
        v = v / largest
    return v / np.linalg.norm(v)


def direction(v) -> np.ndarray | None:
    """The direction of the finite 3-vector ``v`` (unit length), or None where it has none: its
    largest |component| below tolerances.ZERO_LENGTH (a scene file's "non-zero", in metres or
    unitless; no norm, whose squares may overflow)."""
    v = np.asarray(v, dtype=np.float64)
    return unit(v) if np.abs(v).max() >= tolerances.ZERO_LENGTH else None


def unit_rows(v: np.ndarray) -> np.ndarray:
    """Rows of ``v`` (n, 3) scaled to unit length; zero rows stay zero. Unlike ``unit``, for
    vectors of bounded size (edges' cross products of a scene within MAX_COORDINATE).

    Cross products of edges have units of m², so no absolute floor on their length is
    scale-free: a floor such as ZERO_LENGTH would shrink the normals of the fine triangles of a
    millimetre-sized scene. Degenerate faces are dropped beforehand, relative to the scene
    diagonal (DEGENERATE_AREA_RELATIVE); only exact zeros are guarded here.
    """
    length = np.linalg.norm(v, axis=1, keepdims=True)
    return v / np.where(length > 0, length, 1.0)


def tame(v) -> np.ndarray:
    """``v`` itself, or at unit length where it is too long for products (a cross product with
    a unit vector) to stay finite: the direction is what such products need of it."""
    v = np.asarray(v, dtype=np.float64)
    return v if np.abs(v).max() < _SAFE_RANGE[1] else unit(v)


def tangents(n) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal tangents t, s of unit normals ``n`` (..., 3), with (t, s, n) right-handed:
    Mitsuba 3's ``coordinate_system`` (Duff et al. 2017), whose branch is n_z >= 0 (−0 too).
    No singularity, so n = ±z works. (The bounds' frames follow the core's ``basis``, whose
    branch is the sign bit: ``bounds.basis``.)"""
    n = np.asarray(n, dtype=np.float64)
    nx, ny, nz = n[..., 0], n[..., 1], n[..., 2]
    sign = np.where(nz >= 0, 1.0, -1.0)
    a = -1.0 / (sign + nz)
    b = nx * ny * a
    return (np.stack([1 + sign * nx ** 2 * a, sign * b, -sign * nx], axis=-1),
            np.stack([b, sign + ny ** 2 * a, -ny], axis=-1))


def rotation_matrix(rotate_deg) -> np.ndarray:
    """(3, 3) rotation about x, then y, then z (world axes), angles in degrees."""
    ax, ay, az = np.radians(np.asarray(rotate_deg, dtype=np.float64))
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def is_rotation(m: np.ndarray) -> bool:
    """Is the (3, 3) ``m`` a proper rotation: orthonormal (RᵀR = I within
    ``tolerances.ROTATION``) with determinant +1 (no mirror)?"""
    m = np.asarray(m, dtype=np.float64)
    return bool(np.allclose(m.T @ m, np.eye(3), atol=tolerances.ROTATION) and np.linalg.det(m) > 0)


def row_times(rows: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """``rows (n, 3) @ matrix (3, k)`` in float64, each row on its own.

    Not ``@``: NumPy hands a large (n, 3) @ (3, 3) to OpenBLAS, whose threads then spin for
    ~0.2 s on the cores a render's threads and embree's BVH build need, and whose rounding
    of a row depends on n. ``einsum`` rounds each row alike and starts no thread."""
    return np.einsum("ij,jk->ik", np.asarray(rows, dtype=np.float64), np.asarray(matrix, dtype=np.float64))


def apply_matrix(vertices: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Vertices (v, 3) through the affine (4, 4) ``matrix`` (row-major, last row 0 0 0 1)."""
    m = np.asarray(matrix, dtype=np.float64)
    return row_times(vertices, m[:3, :3].T) + m[:3, 3]


def transform(vertices: np.ndarray, scale=1.0, rotate_deg=(0.0, 0.0, 0.0), translate=(0.0, 0.0, 0.0)):
    """Scale (scalar or per axis), then rotate, then translate."""
    placed = np.asarray(vertices, dtype=np.float64) * np.asarray(scale, dtype=np.float64)
    if np.any(np.asarray(rotate_deg) != 0):
        placed = row_times(placed, rotation_matrix(rotate_deg).T)
    return placed + np.asarray(translate, dtype=np.float64)
