"""The embreex quirks that visibility.Tracer hides (see its module docstring)."""

from __future__ import annotations

import numpy as np
import pytest

from coherent_lightcuts.visibility import Hits, Tracer

# Two triangles: face 0 in the plane z = 0, face 1 in the plane z = -1 (shifted in x).
VERTICES = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0],
                     [5, 0, -1], [6, 0, -1], [5, 1, -1]], dtype=np.float64)
FACES = np.array([[0, 1, 2], [3, 4, 5]])
DOWN = [0.0, 0.0, -1.0]


@pytest.fixture(scope="module")
def tracer():
    return Tracer(VERTICES, FACES)


def rays(*pairs):
    o = np.array([p[0] for p in pairs], dtype=np.float32)
    d = np.array([p[1] for p in pairs], dtype=np.float32)
    return o, d


# ----------------------------------------------------------------------------- intersect
def test_intersect_hit_distance_and_barycentrics(tracer):
    o, d = rays(((0.2, 0.3, 1.0), DOWN), ((5.1, 0.6, 2.0), DOWN))
    hits = tracer.intersect(o, d)
    assert isinstance(hits, Hits)
    np.testing.assert_array_equal(hits.face, [0, 1])
    np.testing.assert_allclose(hits.t, [1.0, 3.0], rtol=1e-6)
    # P = (1 - u - v) V0 + u V1 + v V2
    np.testing.assert_allclose(hits.u, [0.2, 0.1], atol=1e-6)
    np.testing.assert_allclose(hits.v, [0.3, 0.6], atol=1e-6)
    assert hits.face.dtype == np.int64 and hits.t.dtype == np.float32


def test_intersect_miss_is_minus_one(tracer):
    o, d = rays(((0.2, 0.3, 1.0), (0, 0, 1)),  # pointing away
                ((3.0, 3.0, 1.0), DOWN),  # beside both triangles
                ((0.2, 0.3, 1.0), DOWN))  # a hit, in the same batch
    np.testing.assert_array_equal(tracer.intersect(o, d).face, [-1, -1, 0])


def test_intersect_t_is_in_units_of_the_direction(tracer):
    o, d = rays(((0.2, 0.3, 1.0), (0, 0, -2.0)))
    np.testing.assert_allclose(tracer.intersect(o, d).t, [0.5], rtol=1e-6)


def test_intersect_closest_of_two(tracer):
    """A ray crossing both planes stops at the nearer triangle."""
    t = Tracer(np.concatenate([VERTICES[:3], VERTICES[:3] - [0, 0, 1]]), [[0, 1, 2], [3, 4, 5]])
    from_above = t.intersect(*rays(((0.2, 0.2, 1.0), DOWN)))
    from_below = t.intersect(*rays(((0.2, 0.2, -2.0), (0, 0, 1))))
    assert from_above.face[0] == 0 and from_below.face[0] == 1
    np.testing.assert_allclose([from_above.t[0], from_below.t[0]], [1.0, 1.0], rtol=1e-6)


def test_float64_and_non_contiguous_input_is_converted(tracer):
    o32, d32 = rays(((0.2, 0.3, 1.0), DOWN), ((5.1, 0.6, 2.0), DOWN), ((3.0, 3.0, 1.0), DOWN))
    reference = tracer.intersect(o32, d32)
    o64, d64 = o32.astype(np.float64), d32.astype(np.float64)
    # every other column of a wider array, and Fortran order: neither is (n, 3) C-contiguous
    wide = np.zeros((3, 6))
    wide[:, ::2] = o64
    strided = wide[:, ::2]
    assert not strided.flags.c_contiguous
    for o, d in ((o64, d64), (strided, np.asfortranarray(d64)), (o64.tolist(), d64.tolist())):
        hits = tracer.intersect(o, d)
        np.testing.assert_array_equal(hits.face, reference.face)
        np.testing.assert_array_equal(hits.t, reference.t)
        np.testing.assert_array_equal(hits.u, reference.u)


def test_float64_is_converted_for_occluded(tracer):
    o, d = rays(((0.2, 0.3, 1.0), DOWN), ((0.2, 0.3, 1.0), (0, 0, 1)))
    far = np.array([2.0, 2.0])
    expected = tracer.occluded(o, d, far.astype(np.float32))
    np.testing.assert_array_equal(tracer.occluded(o.astype(np.float64), d.astype(np.float64), far), expected)
    np.testing.assert_array_equal(expected, [True, False])


@pytest.mark.parametrize("shape_o, shape_d", [((4, 2), (4, 2)), ((4, 3), (4, 2)), ((4, 3), (5, 3)),
                                              ((3,), (3,)), ((4, 3, 1), (4, 3, 1)), ((4, 4), (4, 4))])
def test_wrong_ray_shapes_are_rejected(tracer, shape_o, shape_d):
    o, d = np.zeros(shape_o), np.ones(shape_d)
    with pytest.raises(ValueError, match=r"origins and directions must both be \(n, 3\)") as info:
        tracer.intersect(o, d)
    assert str(shape_o) in str(info.value) and str(shape_d) in str(info.value)
    with pytest.raises(ValueError, match="origins and directions"):
        tracer.occluded(o, d, np.ones(shape_o[0]))


def test_empty_batch(tracer):
    empty = np.zeros((0, 3))
    hits = tracer.intersect(empty, empty)
    assert hits.face.shape == hits.t.shape == hits.u.shape == hits.v.shape == (0,)
    assert hits.face.dtype == np.int64
    result = tracer.occluded(empty, empty, np.zeros(0))
    assert result.shape == (0,) and result.dtype == bool
    # and the tracer still works afterwards
    assert tracer.intersect(*rays(((0.2, 0.3, 1.0), DOWN))).face[0] == 0


# ----------------------------------------------------------------------------- occluded
def test_occluded_is_bool_with_the_right_sense(tracer):
    o, d = rays(((0.2, 0.3, 1.0), DOWN),  # through face 0 before tfar: occluded
                ((0.2, 0.3, 1.0), DOWN),  # stops short of it (tfar < 1): free
                ((0.2, 0.3, 1.0), (0, 0, 1)),  # pointing away: free
                ((3.0, 3.0, 1.0), DOWN),  # beside both triangles: free
                ((5.1, 0.6, 2.0), DOWN))  # through face 1: occluded
    result = tracer.occluded(o, d, np.array([2.0, 0.9, 2.0, 2.0, 3.5]))
    assert result.dtype == bool
    np.testing.assert_array_equal(result, [True, False, False, False, True])


def test_occluded_tfar_inf(tracer):
    o, d = rays(((0.2, 0.3, 1.0), DOWN), ((0.2, 0.3, 1.0), (0, 0, 1)), ((5.1, 0.6, 1e6), DOWN))
    np.testing.assert_array_equal(tracer.occluded(o, d, np.full(3, np.inf)), [True, False, True])
    np.testing.assert_array_equal(tracer.occluded(o, d, np.full(3, np.inf, np.float32)), [True, False, True])


def test_occluded_does_not_modify_the_callers_tfar(tracer):
    o, d = rays(((0.2, 0.3, 1.0), DOWN), ((0.2, 0.3, 1.0), DOWN), ((0.2, 0.3, 1.0), (0, 0, 1)))
    for dtype in (np.float32, np.float64):
        far = np.array([2.0, np.inf, 0.5], dtype=dtype)
        before = far.copy()
        tracer.occluded(o, d, far)
        tracer.intersect(o, d)
        np.testing.assert_array_equal(far, before)


def test_occluded_tfar_shape_is_checked(tracer):
    o, d = rays(((0.2, 0.3, 1.0), DOWN), ((0.2, 0.3, 1.0), DOWN))
    with pytest.raises(ValueError, match=r"tfar must be \(2,\)"):
        tracer.occluded(o, d, np.ones(3))


def test_occluded_agrees_with_intersect(tracer):
    """On random rays: occluded(tfar) == (closest hit exists and t < tfar)."""
    rng = np.random.default_rng(3)
    n = 2000
    o = rng.uniform([-1, -1, 0.5], [7, 2, 3], (n, 3))
    target = np.where(rng.random((n, 1)) < 0.5, [0, 0, 0], [5, 0, -1]) + rng.uniform(-0.2, 1.0, (n, 3)) * [1, 1, 0]
    d = target - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    far = rng.uniform(0, 8, n)
    hits = tracer.intersect(o, d)
    expected = (hits.face >= 0) & (hits.t < far)
    close = np.abs(hits.t - far) < 1e-4  # too close to call in float32
    result = tracer.occluded(o, d, far)
    assert 300 < expected.sum() < n - 300  # the test exercises both answers
    np.testing.assert_array_equal(result[~close], expected[~close])


# ----------------------------------------------------------------------------- construction
@pytest.mark.parametrize("vertices, faces, match", [
    (np.zeros((3, 2)), [[0, 1, 2]], "vertices must be"),
    (VERTICES, np.zeros((0, 3), int), "faces"),
    (VERTICES, [[0, 1]], "faces"),
    (VERTICES, [[0, 1, 6]], "outside the vertex array"),
    (VERTICES, [[-1, 1, 2]], "outside the vertex array"),
])
def test_bad_mesh_is_rejected(vertices, faces, match):
    with pytest.raises(ValueError, match=match):
        Tracer(vertices, faces)


def test_tracer_keeps_its_own_buffers():
    """embree shares the vertex buffer: changing or dropping the caller's arrays must not
    change the scene."""
    v = VERTICES.astype(np.float32).copy()
    f = FACES.astype(np.int32).copy()
    t = Tracer(v, f)
    v[:] = 100.0
    del v, f
    assert t.intersect(*rays(((0.2, 0.3, 1.0), DOWN))).face[0] == 0
