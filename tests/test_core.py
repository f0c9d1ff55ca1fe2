"""The C++ core (`_core.all_pairs`) against its NumPy twin, brute force against an
independent visibility computation, and the core's argument validation.

Shading model under test (csrc/shading.hpp): Lambert + Torrance–Sparrow/Blinn with F = 1,
V-cavity G, n·v clamped below at tolerances.MIN_COS_VIEW, VPL distance clamp min_distance2.
"""

from __future__ import annotations

import numpy as np
import pytest

from coherent_lightcuts import _core, load_scene, render, tolerances
from coherent_lightcuts.gather import GatherPoints, camera_hits
from coherent_lightcuts.reference import unoccluded_contributions
from coherent_lightcuts.render import material_arrays
from coherent_lightcuts.visibility import Tracer
from coherent_lightcuts.vpl import DIRECTIONAL, OMNI, ORIENTED, VPLSet

#: float32 machine epsilon: the unit of the C++ kernel's rounding error.
EPS32 = float(np.finfo(np.float32).eps)


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _f32(a):
    return np.ascontiguousarray(a, dtype=np.float32)


# --------------------------------------------------------------------------- random setups
def random_setup(seed: int, n: int = 200, k: int = 90):
    """Random gather points, a material table (diffuse, glossy with e in 1..1000, pure
    glossy, pure diffuse) and VPLs of all three kinds, some placed exactly on a gather point."""
    rng = np.random.default_rng(seed)
    position = rng.uniform(-1, 1, (n, 3))
    normal = _unit(rng.normal(size=(n, 3)))
    geo_normal = _unit(normal + 0.3 * rng.normal(size=(n, 3)))
    wo = _unit(normal + rng.normal(size=(n, 3)))
    # A tenth of the points are seen at grazing angles, n·wo in [0, 2·MIN_COS_VIEW): the clamp.
    graze = rng.random(n) < 0.1
    tangent = _unit(np.cross(normal, rng.normal(size=(n, 3))))
    cos_v = rng.uniform(0, 2 * tolerances.MIN_COS_VIEW, n)[:, None]
    wo[graze] = (cos_v * normal + np.sqrt(1 - cos_v**2) * tangent)[graze]
    exponent = np.array([1, 10, 100, 1000, 300, 0, 1000], np.float32)
    m = len(exponent)
    diffuse = rng.uniform(0, 1, (m, 3))
    specular = rng.uniform(0, 1, (m, 3))
    specular[5] = 0  # pure Lambert
    diffuse[6] = 0  # pure glossy, e = 1000
    materials = {"diffuse": _f32(diffuse), "specular": _f32(specular), "exponent": exponent}
    material = rng.integers(0, m, n).astype(np.int32)
    points = GatherPoints(np.arange(n, dtype=np.int64), _f32(position), _f32(normal), _f32(geo_normal),
                          _f32(wo), material)

    kind = rng.integers(0, 3, k).astype(np.uint8)
    kind[:3] = [OMNI, ORIENTED, DIRECTIONAL]
    pos = np.where((kind == DIRECTIONAL)[:, None], _unit(rng.normal(size=(k, 3))), rng.uniform(-2, 2, (k, 3)))
    pos[3] = points.position[0]  # coincident with a gather point: no direction, no light
    kind[3] = OMNI
    nrm = np.where((kind == ORIENTED)[:, None], _unit(rng.normal(size=(k, 3))), 0.0)
    vpls = VPLSet.make(kind, pos, nrm, rng.uniform(0.1, 2.0, (k, 3)))
    return points, materials, vpls


def per_pair(points, materials, vpls, min_distance2, ray_offset):
    """Run the core once per VPL, so every returned pair is known by (point, VPL) index.

    Returns contribution (n, k, 3), returned (n, k) bool, and the rays (n, k, ...) arrays.
    """
    n, k = len(points), len(vpls)
    contribution = np.zeros((n, k, 3))
    returned = np.zeros((n, k), bool)
    origin, direction, tfar = np.full((n, k, 3), np.nan), np.full((n, k, 3), np.nan), np.full((n, k), np.nan)
    for j in range(k):
        out = _core.all_pairs(points.as_core(), materials, vpls.as_core(), j, j + 1,
                              tolerances.MIN_COS_VIEW, min_distance2, ray_offset)
        i = out["point"]
        assert len(np.unique(i)) == len(i)
        contribution[i, j], returned[i, j] = out["contribution"], True
        origin[i, j], direction[i, j], tfar[i, j] = out["origin"], out["direction"], out["tfar"]
    return contribution, returned, origin, direction, tfar


def float32_rtol(points, materials, vpls):
    """(n, k) relative tolerance of a float32 evaluation of M·G·I, from condition numbers.

    Each cosine is computed with an absolute error of a few float32 ulps, so its relative
    error is ~eps/|cos|; (n·h)^e multiplies the relative error of n·h by e; the specular
    term divides by n·v (clamped) and v·h. A safety factor of 8 ulps per term, plus 1e-5 for
    the ordinary accumulation of a few dozen roundings. For non-grazing Lambertian pairs
    this is ~1.2e-5, at e = 1000 ~1e-3/(n·h). Measured over the parametrized cases: the worst
    pair uses 23% of its tolerance (the largest relative errors, 9e-4, are at cos_i ~ 4e-5);
    where the tolerance is below 2e-5 the worst relative error is 6e-7.
    """
    x = points.position.astype(np.float64)[:, None]
    n = points.normal.astype(np.float64)[:, None]
    wo = points.wo.astype(np.float64)[:, None]
    p = vpls.position.astype(np.float64)[None]
    dirl = (vpls.kind == DIRECTIONAL)[None]
    d = p - x
    with np.errstate(divide="ignore", invalid="ignore"):
        wi = np.where(dirl[..., None], p, d / np.linalg.norm(d, axis=-1, keepdims=True))
        cos_i = np.abs(np.sum(n * wi, axis=-1))
        cos_l = np.where((vpls.kind == ORIENTED)[None],
                         np.abs(np.sum(wi * vpls.normal.astype(np.float64)[None], axis=-1)), 1.0)
        h = _unit(wi + wo)
        nh = np.abs(np.sum(n * h, axis=-1))
        vh = np.abs(np.sum(wo * h, axis=-1))
        nv = np.maximum(tolerances.MIN_COS_VIEW, np.sum(n * wo, axis=-1))
        e = materials["exponent"].astype(np.float64)[points.material][:, None]
        glossy = (materials["specular"].max(axis=1) > 0)[points.material][:, None]
        cond = 1 / cos_i + 1 / cos_l + np.where(glossy, e / nh + 1 / nv + 1 / vh, 0.0)
    return 1e-5 + 8 * EPS32 * np.nan_to_num(cond, nan=1e30, posinf=1e30)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("min_distance", [0.0, 0.4])
def test_all_pairs_matches_numpy_twin(seed, min_distance):
    points, materials, vpls = random_setup(seed)
    ray_offset = 1e-3
    ref = unoccluded_contributions(points, materials, vpls, min_distance=min_distance)
    got, returned, origin, direction, tfar = per_pair(points, materials, vpls, min_distance**2, ray_offset)
    assert returned.sum() > 0.2 * returned.size  # the configuration does light things
    assert not returned[0, 3]  # the VPL coincident with point 0

    # Returned pairs: the C++ float32 value equals the float64 twin within rounding.
    # atol 1e-30: values near float32 underflow ((n·h)^1000) keep no relative precision.
    rtol = float32_rtol(points, materials, vpls)
    err = np.abs(got - ref).max(axis=-1)
    bad = returned & ~(err <= rtol * np.abs(ref).max(axis=-1) + 1e-30)
    assert not bad.any(), (f"{bad.sum()} pairs differ, e.g. point/vpl {np.argwhere(bad)[0]}: "
                           f"{got[bad][0]} vs {ref[bad][0]}")

    # Pairs not returned have zero contribution, except where float32 cannot decide the
    # sign of a cosine (|cos| within 1e-5 of 0, ~100 ulps) or underflows to zero.
    missing = ~returned & (ref.max(axis=-1) > 1e-30)
    x = points.position.astype(np.float64)[:, None]
    d = vpls.position.astype(np.float64)[None] - x
    wi = np.where((vpls.kind == DIRECTIONAL)[None, :, None], vpls.position[None],
                  d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-300))
    cos_i = np.sum(points.normal.astype(np.float64)[:, None] * wi, axis=-1)
    cos_l = np.where(vpls.kind[None] == ORIENTED, -np.sum(wi * vpls.normal[None], axis=-1), 1.0)
    grazing = (np.abs(cos_i) < 1e-5) | (np.abs(cos_l) < 1e-5)
    assert not (missing & ~grazing).any(), f"pairs with light left out: {np.argwhere(missing & ~grazing)[:5]}"

    # Shadow rays: from the point offset along the geometric normal, unit, aimed at the VPL
    # (from the offset origin), stopping ray_offset short; unbounded toward directional VPLs.
    i, j = np.nonzero(returned)
    o = points.position.astype(np.float64)[i] + ray_offset * points.geo_normal.astype(np.float64)[i]
    np.testing.assert_allclose(origin[i, j], o, rtol=0, atol=4 * EPS32 * 2.0)  # |coords| <= 2
    np.testing.assert_allclose(np.linalg.norm(direction[i, j], axis=1), 1.0, rtol=0, atol=4 * EPS32)
    dirl = vpls.kind[j] == DIRECTIONAL
    assert np.all(np.isinf(tfar[i[dirl], j[dirl]])) and np.all(tfar[i[dirl], j[dirl]] > 0)
    np.testing.assert_allclose(direction[i[dirl], j[dirl]], vpls.position[j[dirl]], rtol=0, atol=4 * EPS32)
    to_vpl = vpls.position.astype(np.float64)[j[~dirl]] - o[~dirl]
    length = np.linalg.norm(to_vpl, axis=1)
    # Direction error: the float32 rounding of origin and VPL (a few ulps of |coords| <= 2 m)
    # over the distance, plus the normalisation's few ulps.
    deviation = np.linalg.norm(direction[i[~dirl], j[~dirl]] - to_vpl / length[:, None], axis=1)
    assert np.all(deviation <= 8 * EPS32 * (1 + 2.0 / length)), deviation.max()
    np.testing.assert_allclose(tfar[i[~dirl], j[~dirl]], length - ray_offset, rtol=1e-5, atol=1e-6)


def test_all_pairs_order_and_range():
    """One call over all VPLs = the per-VPL calls in point-major order, VPLs ascending;
    a sub-range [b, e) returns exactly the pairs of those VPLs."""
    points, materials, vpls = random_setup(11, n=60, k=40)
    got, returned, *_ = per_pair(points, materials, vpls, 0.0, 1e-3)
    full = _core.all_pairs(points.as_core(), materials, vpls.as_core(), 0, len(vpls),
                           tolerances.MIN_COS_VIEW, 0.0, 1e-3)
    i, j = np.nonzero(returned)  # np.nonzero is row-major: point-major, VPLs ascending
    np.testing.assert_array_equal(full["point"], i)
    np.testing.assert_array_equal(full["contribution"], got[i, j].astype(np.float32))
    for key, dtype in (("point", np.int32), ("contribution", np.float32), ("origin", np.float32),
                       ("direction", np.float32), ("tfar", np.float32)):
        assert full[key].dtype == dtype, key
    part = _core.all_pairs(points.as_core(), materials, vpls.as_core(), 10, 25,
                           tolerances.MIN_COS_VIEW, 0.0, 1e-3)
    sub = returned[:, 10:25]
    np.testing.assert_array_equal(part["point"], np.nonzero(sub)[0])
    empty = _core.all_pairs(points.as_core(), materials, vpls.as_core(), 7, 7,
                            tolerances.MIN_COS_VIEW, 0.0, 1e-3)
    assert all(len(a) == 0 for a in empty.values())


# --------------------------------------------------------------------------- brute force
OCCLUDED_SCENE = """
[camera]
position = [0.8, -2.2, 1.6]
look_at = [0, 0, 0.3]
up = [0, 0, 1]
fov_deg = 50
width = 16
height = 12
[materials.floor]
diffuse = [0.7, 0.5, 0.3]
[materials.gloss]
diffuse = 0.2
specular = 0.5
exponent = 40
[[meshes]]
shape = "quad"
corners = [[-2,-2,0],[2,-2,0],[2,2,0],[-2,2,0]]
material = "floor"
[[meshes]]
shape = "box"
min = [-0.4, -0.3, 0.2]
max = [0.3, 0.5, 0.9]
material = "gloss"
[[lights]]
type = "area"
shape = "quad"
corners = [[-0.5,-0.5,2],[-0.5,0.5,2],[0.5,0.5,2],[0.5,-0.5,2]]
radiance = 4
vpls = 300
[[lights]]
type = "point"
position = [1.2, 0.8, 1.2]
intensity = [1, 2, 3]
[[lights]]
type = "directional"
direction = [-0.5, 0.3, 1]
irradiance = 0.8
"""


def test_brute_force_equals_numpy_sum_with_independent_visibility(tmp_path):
    file = tmp_path / "occluded.toml"
    file.write_text(OCCLUDED_SCENE)
    scene = load_scene(file)
    result = render(scene, method="brute", workers=1)

    tracer = Tracer(scene.geometry.vertices, scene.geometry.faces)
    points, direct = camera_hits(scene, tracer)
    vpls = scene.vpls()
    contribution = unoccluded_contributions(points, material_arrays(scene), vpls)  # (n, k, 3)
    n, k = contribution.shape[:2]
    # Visibility of every pair, built here in float64 from the documented convention:
    # origin offset by ray_offset along the geometric normal, stop ray_offset short.
    offset = scene.ray_offset
    origin = points.position.astype(np.float64) + offset * points.geo_normal.astype(np.float64)
    target = vpls.position.astype(np.float64)
    directional = vpls.kind == DIRECTIONAL
    to_vpl = target[None] - origin[:, None]
    length = np.linalg.norm(to_vpl, axis=-1)
    direction = np.where(directional[None, :, None], target[None], to_vpl / length[..., None])
    tfar = np.where(directional[None], np.inf, length - offset)
    occluded = tracer.occluded(np.repeat(origin, k, axis=0), direction.reshape(-1, 3),
                               tfar.reshape(-1)).reshape(n, k)
    expected = np.sum(contribution * ~occluded[..., None], axis=1)

    # The test discriminates: shadows remove much light, and pixels lie in penumbrae.
    visible_share = expected.sum(axis=1) / np.maximum(contribution.sum(axis=(1, 2)), 1e-300)
    assert np.abs(contribution.sum(axis=1) - expected).max() > 0.5 * expected.max()
    assert np.sum((visible_share > 0.05) & (visible_share < 0.95)) >= 10

    image = result.image.reshape(-1, 3).astype(np.float64)
    assert not np.any(direct)  # no emitter or envmap seen: the image is reflected light only
    # float32 image of float32 contributions summed in float64: rtol 1e-5. atol: pixels in
    # full shadow are 0; measured max deviation 1.7e-7 of the brightest pixel. A single
    # disagreeing shadow ray moves a pixel by ~1/300 of its value, far above this tolerance.
    np.testing.assert_allclose(image[points.pixel], expected, rtol=1e-5, atol=1e-6 * expected.max())
    unlit = np.setdiff1d(np.arange(len(image)), points.pixel)
    assert len(unlit) > 0 and not np.any(image[unlit])
    assert result.stats["shadow_rays"] == np.sum(contribution.max(axis=-1) > 0)


# --------------------------------------------------------------------------- validation
def _valid(n=5, k=4, m=2):
    rng = np.random.default_rng(0)
    points = {
        "position": _f32(rng.uniform(-1, 1, (n, 3))),
        "normal": _f32(np.tile([0, 0, 1], (n, 1))),
        "geo_normal": _f32(np.tile([0, 0, 1], (n, 1))),
        "wo": _f32(np.tile([0, 0, 1], (n, 1))),
        "material": np.zeros(n, np.int32),
    }
    materials = {"diffuse": _f32(np.full((m, 3), 0.5)), "specular": _f32(np.zeros((m, 3))),
                 "exponent": np.ones(m, np.float32)}
    vpls = {"kind": np.zeros(k, np.uint8), "position": _f32(rng.uniform(-1, 1, (k, 3)) + [0, 0, 3]),
            "normal": _f32(np.zeros((k, 3))), "intensity": _f32(np.ones((k, 3)))}
    return points, materials, vpls


def _call(points, materials, vpls, begin=0, end=None, min_cos_view=tolerances.MIN_COS_VIEW,
          min_distance2=0.0, ray_offset=1e-4):
    end = len(vpls["kind"]) if end is None else end
    return _core.all_pairs(points, materials, vpls, begin, end, min_cos_view, min_distance2, ray_offset)


def test_valid_input_works():
    out = _call(*_valid())
    assert len(out["point"]) == 5 * 4  # every light above every upward-facing point
    out = _call(*_valid(n=0, k=0))  # empty arrays are valid, not an error
    assert all(len(a) == 0 for a in out.values())


def _transposed(a):
    return np.ascontiguousarray(a.T).T  # same shape and dtype, Fortran order


def _sliced(a):
    return np.repeat(a, 2, axis=0)[::2]  # same shape and dtype, strided


CASES = {
    # name: (mutation of (points, materials, vpls), regex the message must match)
    "float64 position": (lambda p, m, v: p.update(position=p["position"].astype(np.float64)),
                         r"points\['position'\].*float32.*float64"),
    "shape (n, 2)": (lambda p, m, v: p.update(normal=p["normal"][:, :2].copy()), r"points\['normal'\].*\(5, 3\)"),
    "transposed": (lambda p, m, v: p.update(wo=_transposed(p["wo"])), r"points\['wo'\].*C-contiguous"),
    "sliced": (lambda p, m, v: v.update(position=_sliced(v["position"])), r"vpls\['position'\].*C-contiguous"),
    "missing key": (lambda p, m, v: p.pop("geo_normal"), r"points\['geo_normal'\].*missing"),
    "missing vpl key": (lambda p, m, v: v.pop("normal"), r"vpls\['normal'\].*missing"),
    "not an array": (lambda p, m, v: m.update(exponent=[1.0, 1.0]), r"materials\['exponent'\].*NumPy array"),
    "length mismatch": (lambda p, m, v: p.update(material=np.zeros(6, np.int32)), r"points\['material'\].*\(5,\)"),
    "vpl length mismatch": (lambda p, m, v: v.update(intensity=_f32(np.ones((3, 3)))), r"vpls\['intensity'\].*\(4, 3\)"),
    "material dtype": (lambda p, m, v: p.update(material=np.zeros(5, np.int64)), r"points\['material'\].*int32"),
    "material out of range": (lambda p, m, v: p["material"].__setitem__(2, 2), r"points\['material'\]\[2\] = 2"),
    "negative material": (lambda p, m, v: p["material"].__setitem__(4, -1), r"points\['material'\]\[4\] = -1"),
    "vpl kind 7": (lambda p, m, v: v["kind"].__setitem__(1, 7), r"vpls\['kind'\]\[1\] = 7"),
    "kind dtype": (lambda p, m, v: v.update(kind=v["kind"].astype(np.int64)), r"vpls\['kind'\].*uint8"),
}


@pytest.mark.parametrize("case", CASES)
def test_bad_arrays_raise_value_error_naming_them(case):
    points, materials, vpls = _valid()
    mutate, message = CASES[case]
    mutate(points, materials, vpls)
    with pytest.raises(ValueError, match=message):
        _call(points, materials, vpls)


@pytest.mark.parametrize("kwargs, message", [
    ({"begin": -1}, r"VPL range \[-1, 4\)"),
    ({"end": 5}, r"VPL range \[0, 5\).*\[0, 4\]"),
    ({"begin": 3, "end": 2}, r"VPL range \[3, 2\)"),
    ({"ray_offset": -1e-4}, r"ray_offset"),
    ({"ray_offset": float("nan")}, r"ray_offset"),
    ({"ray_offset": float("inf")}, r"ray_offset"),
    ({"min_cos_view": 0.0}, r"min_cos_view"),
    ({"min_cos_view": 1.5}, r"min_cos_view"),
    ({"min_distance2": -1.0}, r"min_distance2"),
    ({"min_distance2": float("nan")}, r"min_distance2"),
])
def test_bad_scalars_raise_value_error_naming_them(kwargs, message):
    with pytest.raises(ValueError, match=message):
        _call(*_valid(), **kwargs)
