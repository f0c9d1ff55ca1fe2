"""The cluster bounds (csrc/bounds.hpp): C++ against the NumPy twins (bounds.py), and
every bound ≥ the exact value (csrc/shading.hpp) of every VPL of its cluster.

Clusters are built from their VPLs the way the light tree builds them: box = min/max of
the float32 positions (exact: the min of float32 values is one of them), cone = an axis
and the smallest cosine between it and the normals, rounded down to float32.

Tolerances, once (EPS32 = 2^-23, the float32 epsilon):
* "bound ≥ exact" compares a float32 bound with a float64 evaluation of the float32 VPL
  and point data. Rounding alone can put a tight bound (one VPL, or a receiver on the axis
  of a cone) a few ulps below: the inputs are not exactly unit (|n| = 1 ± 1e-7), and the
  float32 bound itself rounds. So the test allows ``BOUND_RTOL`` = 16 ulps relative, and,
  for the glossy lobe, the amplification of the cosine's rounding by (n·h)^e: relative
  error e·δ with δ a few ulps (``bound_rtol``: 4·e ulps more); M below ``UNDERFLOW_ATOL``
  is float32 underflow. Measured over the sweeps: G at most 2.4 ulps below the exact
  value, Lambert M 0.8 ulps, glossy M 6 ulps at e = 0 and at most 0.85·e ulps above it.
  The bugs these tests found were off by factors of 10³ (or NaN).
* twin agreement: see ``test_*_matches_twin``.

Hypothesis draws the structure of a case (kind, box shape, cone, placement, normal and
view modes, material, clamp) and a seed for its coordinates, and steers toward the
tightest pairs with ``target(exact / bound)``; it runs derandomized, without a database.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, target
from hypothesis import strategies as st

from coherent_lightcuts import _core, bounds, tolerances
from coherent_lightcuts.gather import GatherPoints
from coherent_lightcuts.reference import unoccluded_contributions
from coherent_lightcuts.vpl import DIRECTIONAL, OMNI, ORIENTED, VPLSet

EPS32 = float(np.finfo(np.float32).eps)
KINDS = (OMNI, ORIENTED, DIRECTIONAL)
#: ±x, ±y, ±z: the axes an axis-angle frame gets wrong.
AXES = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.float64)
#: Blinn exponents of the material table (0: a constant lobe; 1e4: a near-mirror).
EXPONENTS = (0.0, 1.0, 10.0, 100.0, 1e3, 1e4)
#: Relative slack of "bound ≥ exact" for float32 rounding (16 ulps), see the module doc.
BOUND_RTOL = 16 * EPS32
#: Absolute slack of "bound ≥ exact" on M for float32 underflow: the C++ (cos_h)^e is
#: subnormal below 1.2e-38 (absolute precision 1.4e-45) and is multiplied by at most
#: (e + 2)/(2π)/(4·MIN_COS_VIEW) ≈ 4e4, so M below ~1e-36 has no float32 precision left.
UNDERFLOW_ATOL = 1e-36

#: Fixed hypothesis settings: reproducible, no deadline (numpy warm-up), no example database.
HYPOTHESIS = settings(deadline=None, derandomize=True, database=None, max_examples=150,
                      suppress_health_check=[HealthCheck.too_slow])


def _f32(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float32)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _round_down32(v) -> np.ndarray:
    """float64 → the largest float32 ≤ v."""
    v = np.asarray(v, np.float64)
    r = v.astype(np.float32)
    return np.where(r.astype(np.float64) > v, np.nextafter(r, np.float32(-np.inf)), r).astype(np.float32)


# --------------------------------------------------------------------------- materials
def material_table() -> dict[str, np.ndarray]:
    """Pure Lambert, pure glossy and mixed materials for every exponent in EXPONENTS."""
    diffuse, specular, exponent = [[0.8, 0.5, 0.2]], [[0, 0, 0]], [1.0]  # 0: pure Lambert
    for e in EXPONENTS:
        diffuse += [[0, 0, 0], [0.3, 0.2, 0.1]]
        specular += [[1, 1, 1], [0.6, 0.0, 0.3]]  # one channel without gloss
        exponent += [e, e]
    return {"diffuse": _f32(diffuse), "specular": _f32(specular), "exponent": _f32(exponent)}


MATERIALS = material_table()


# --------------------------------------------------------------------------- exact terms
def exact_terms(x, n, wo, material, materials, kind, position, normal, min_distance2=0.0):
    """Exact M (n, k, 3) and G (n, k) float64 of every (point, VPL) pair, unoccluded.

    The formulas of csrc/shading.hpp (``sample_vpl``, ``material_term``), evaluated in
    float64 from the float32 data; ``test_exact_terms_match_reference`` ties M·G·I to
    ``reference.unoccluded_contributions``.
    """
    x = np.asarray(x, np.float64)[:, None]
    n = np.asarray(n, np.float64)[:, None]
    wo = np.asarray(wo, np.float64)[:, None]
    p = np.asarray(position, np.float64)[None]
    directional = (kind == DIRECTIONAL)[None]
    d = p - x
    dist2 = np.sum(d * d, axis=-1)
    dist = np.sqrt(dist2)
    with np.errstate(divide="ignore", invalid="ignore"):
        wi = np.where(directional[..., None], p, d / dist[..., None])
        g = np.where(directional, 1.0, 1.0 / np.maximum(dist2, min_distance2))
        cos_l = np.maximum(0.0, -np.sum(wi * np.asarray(normal, np.float64)[None], axis=-1))
    g = np.where((kind == ORIENTED)[None], g * cos_l, g)
    coincident = ~directional & ~(dist > 0)
    g = np.where(coincident, 0.0, g)
    wi = np.where(coincident[..., None], 0.0, wi)
    cos_i = np.sum(n * wi, axis=-1)
    kd = materials["diffuse"].astype(np.float64)[material][:, None]
    ks = materials["specular"].astype(np.float64)[material][:, None]
    e = materials["exponent"].astype(np.float64)[material][:, None]
    hv = wi + wo
    hlen = np.linalg.norm(hv, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = hv / hlen[..., None]
    nh = np.clip(np.sum(n * h, axis=-1), 0.0, 1.0)  # as shading.hpp: cosines never exceed 1
    vh = np.maximum(1e-20, np.sum(wo * h, axis=-1))
    nv = np.maximum(tolerances.MIN_COS_VIEW, np.sum(n * wo, axis=-1))
    distribution = (e + 2) / (2 * np.pi) * nh**e
    masking = np.minimum(1.0, np.minimum(2 * nh * nv / vh, 2 * nh * cos_i / vh))
    spec = np.where((hlen > 0) & (ks.max(axis=-1) > 0), distribution * masking / (4 * nv), 0.0)
    m = kd * (cos_i / np.pi)[..., None] + ks * spec[..., None]
    m = np.where((cos_i > 0)[..., None], m, 0.0)
    return m, g


# --------------------------------------------------------------------------- clusters
def _cap(rng, axis, cos_beta, k) -> np.ndarray:
    """k unit vectors uniform in the cap of half-angle acos(cos_beta) about axis; the first
    on the cap's rim (the cone must be tight for the test to be sharp)."""
    t, s = bounds.basis(axis)
    c = rng.uniform(cos_beta, 1.0, k)
    c[0] = cos_beta
    phi = rng.uniform(0, 2 * np.pi, k)
    r = np.sqrt(np.maximum(0.0, 1 - c * c))
    return _unit(c[:, None] * axis + r[:, None] * (np.cos(phi)[:, None] * t + np.sin(phi)[:, None] * s))


def cluster_of(kind, position, normal, axis=None) -> dict:
    """Box and cone of a cluster from its VPLs (float32), as the light tree builds them.

    box: min/max of the float32 positions (directions for directional VPLs): exact.
    cone (oriented): ``axis`` (default: the normalised mean normal) and cos β = the
    smallest cosine between the axis and the normals, rounded down to float32; omni and
    directional clusters carry axis +z and cos β = −1.
    """
    position, normal = _f32(position), _f32(normal)
    cone_axis, cone_cos = np.array([0.0, 0.0, 1.0]), -1.0
    if kind == ORIENTED:
        nrm = normal.astype(np.float64)
        cone_axis = _unit(nrm.sum(axis=0) if axis is None else axis)
        if not np.all(np.isfinite(cone_axis)):  # normals that cancel: any axis will do
            cone_axis = np.array([0.0, 0.0, 1.0])
        cone_axis = _f32(cone_axis).astype(np.float64)
        cos = nrm @ cone_axis / (np.linalg.norm(nrm, axis=1) * np.linalg.norm(cone_axis))
        cone_cos = min(1.0, float(_round_down32(cos.min())))
    return {"kind": np.uint8(kind), "box_min": position.min(axis=0), "box_max": position.max(axis=0),
            "cone_axis": _f32(cone_axis), "cone_cos": np.float32(cone_cos)}


def random_vpls(rng, kind, *, count=None, shape=None, axis=None, cos_beta=None):
    """A random VPL set of one kind: position (k, 3), normal (k, 3) float32, and the axis
    (3,) float64 of its normals (oriented) or directions (directional).

    shape: "box" (a 3-d box), "plane" (one flat axis: coplanar VPLs), "line", "point"
    (coincident VPLs: a zero-size box). Oriented normals lie in a cap of cos_beta about
    axis; directional VPLs are unit directions spread about a random (or given) direction.
    """
    k = int(rng.integers(1, 9)) if count is None else count
    shape = shape or str(rng.choice(["box", "box", "plane", "line", "point"]))
    if axis is None:
        axis = AXES[rng.integers(6)] if rng.random() < 0.3 else _unit(rng.normal(size=3))
    if kind == DIRECTIONAL:
        spread = 10 ** rng.uniform(-4, 0)
        jitter = rng.normal(size=(k, 3)) * spread
        if shape == "point":
            jitter[:] = 0
        elif shape == "plane":
            jitter[:, rng.integers(3)] = 0
        position = _f32(_unit(axis + jitter))
        return position, np.zeros((k, 3), np.float32), np.asarray(axis, np.float64)
    centre = rng.uniform(-2, 2, 3)
    extent = 10 ** rng.uniform(-3, 0.3, 3)
    if shape == "plane":
        extent[rng.integers(3)] = 0
    elif shape == "line":
        extent[rng.choice(3, 2, replace=False)] = 0
    elif shape == "point":
        extent[:] = 0
    position = _f32(centre + rng.uniform(-0.5, 0.5, (k, 3)) * extent)
    normal = np.zeros((k, 3), np.float32)
    if kind == ORIENTED:
        if cos_beta is None:
            cos_beta = float(rng.choice([1.0, np.cos(rng.uniform(0, 0.3)), rng.uniform(0, 1),
                                         rng.uniform(-1, 0)]))
        normal = _f32(_cap(rng, np.asarray(axis, np.float64), cos_beta, k))
    return position, normal, np.asarray(axis, np.float64)


PLACEMENTS = ("far", "far", "inside", "on_vpl", "near")
NORMALS = ("random", "axis", "toward", "away", "tangent")
VIEWS = ("random", "grazing", "mirror")
#: n·wo of grazing views: exactly 0, below, at and above the clamp, and slightly negative
#: (a shading normal that leans away from the viewer).
GRAZING = (0.0, 1e-4, 0.5 * tolerances.MIN_COS_VIEW, tolerances.MIN_COS_VIEW,
           2 * tolerances.MIN_COS_VIEW, -1e-3)


def random_receivers(rng, cluster, position, m, *, placement=None, normal=None, view=None,
                     material=None, elevation=None):
    """m gather points (x, n, wo (m, 3) float32, material (m,) int32) around one cluster.

    placement: "far" (anywhere around it), "inside" its box (d_min = 0), "on_vpl" (at a
    VPL), "near" (just outside a face, 1e-7 … 1e-2 of the box size away); for directional
    clusters every placement is "far". normal: "random", "axis" (±x, ±y, ±z), "toward" /
    "away" from the cluster (lights in front of / behind the surface), "tangent" (light
    grazing the surface, `elevation` or 1e-7 … 1e-1 rad from its plane). view: "random" (upper
    hemisphere), "grazing" (n·wo in GRAZING), "mirror" (wo = a VPL's direction mirrored
    about n: the peak of the glossy lobe; with "tangent", wo ≈ −w, where h ∝ w + wo cancels).
    """
    kind = int(cluster["kind"])
    lo, hi = cluster["box_min"].astype(np.float64), cluster["box_max"].astype(np.float64)
    centre, size = 0.5 * (lo + hi), max(float(np.max(hi - lo)), 1e-3)
    pos64 = position.astype(np.float64)
    x = np.empty((m, 3))
    for i in range(m):
        how = placement or str(rng.choice(PLACEMENTS))
        if kind == DIRECTIONAL:
            how = "far"
        if how == "far":
            x[i] = centre + _unit(rng.normal(size=3)) * size * 10 ** rng.uniform(-0.5, 1.5)
        elif how == "inside":
            x[i] = lo + rng.uniform(0, 1, 3) * (hi - lo)
        elif how == "on_vpl":
            x[i] = pos64[rng.integers(len(pos64))]
        else:  # near a face
            a = rng.integers(3)
            x[i] = lo + rng.uniform(0, 1, 3) * (hi - lo)
            side = rng.integers(2)
            x[i, a] = (hi[a] if side else lo[a]) + (1 if side else -1) * size * 10 ** rng.uniform(-7, -2)
    x = _f32(x).astype(np.float64)
    n = np.empty((m, 3))
    for i in range(m):
        how = normal or str(rng.choice(NORMALS))
        d = pos64[rng.integers(len(pos64))] if kind == DIRECTIONAL else centre - x[i]
        d = _unit(d) if np.linalg.norm(d) > 0 else _unit(rng.normal(size=3))
        if how == "random":
            n[i] = _unit(rng.normal(size=3))
        elif how == "axis":
            n[i] = AXES[rng.integers(6)]
        elif how == "toward":
            n[i] = _unit(d + 0.3 * rng.normal(size=3))
        elif how == "away":
            n[i] = _unit(-d + 0.3 * rng.normal(size=3))
        else:  # the light 1e-7 … 1e-1 rad above or below the horizon
            t = _unit(np.cross(d, rng.normal(size=3)))
            el = 10 ** rng.uniform(-7, -1) if elevation is None else elevation
            n[i] = _unit(t + rng.choice([-1, 1]) * el * d)
    n = _f32(n).astype(np.float64)
    wo = np.empty((m, 3))
    for i in range(m):
        how = view or str(rng.choice(VIEWS))
        t, s = bounds.basis(_unit(n[i]))
        phi = rng.uniform(0, 2 * np.pi)
        tangent = np.cos(phi) * t + np.sin(phi) * s
        if how == "random":
            c = rng.uniform(0, 1)
        elif how == "grazing":
            c = float(rng.choice(GRAZING))
        else:
            j = rng.integers(len(pos64))
            w = pos64[j] if kind == DIRECTIONAL else pos64[j] - x[i]
            if np.linalg.norm(w) > 0:
                w = _unit(w)
                wo[i] = 2 * np.dot(n[i], w) * n[i] - w
                continue
            c = rng.uniform(0, 1)
        wo[i] = c * n[i] + np.sqrt(1 - c * c) * tangent
    mat = rng.integers(0, len(MATERIALS["exponent"]), m) if material is None else np.full(m, material)
    return _f32(x), _f32(n), _f32(_unit(wo)), mat.astype(np.int32)


def stack_clusters(clusters: list[dict]) -> dict[str, np.ndarray]:
    return {key: np.ascontiguousarray(np.stack([c[key] for c in clusters]))
            for key in ("kind", "box_min", "box_max", "cone_axis", "cone_cos")}


def core_bounds(x, n, wo, material, clusters, min_distance2=0.0):
    """C++ bounds: material (n, c, 3), geometric (n, c) float32."""
    points = {"position": _f32(x), "normal": _f32(n), "geo_normal": _f32(n), "wo": _f32(wo),
              "material": np.ascontiguousarray(material, dtype=np.int32)}
    out = _core.bound_terms(points, MATERIALS, clusters, tolerances.MIN_COS_VIEW, min_distance2)
    return out["material"], out["geometric"]


def bound_rtol(material) -> np.ndarray:
    """(n,) relative slack of "bound ≥ exact": 16 ulps, plus 4·e ulps for glossy lobes
    ((n·h)^e turns a cosine's relative rounding δ into e·δ)."""
    e = MATERIALS["exponent"].astype(np.float64)[material]
    glossy = MATERIALS["specular"].max(axis=1)[material] > 0
    return BOUND_RTOL + np.where(glossy, 4 * EPS32 * e, 0.0)


def violations(x, n, wo, material, clusters, owner, kind, position, normal, min_distance2=0.0,
               rtol=True):
    """Every (point, VPL) pair whose exact M or G exceeds its cluster's C++ bound.

    Returns a list of dicts (empty when the bounds hold), each with the indices, the
    exact value and the bound. NaN bounds count as violations.
    """
    m_ub, g_ub = core_bounds(x, n, wo, material, clusters, min_distance2)
    m, g = exact_terms(x, n, wo, material, MATERIALS, kind, position, normal, min_distance2)
    m_ub, g_ub = m_ub[:, owner].astype(np.float64), g_ub[:, owner].astype(np.float64)
    tol = bound_rtol(material)[:, None] if rtol else np.zeros((len(x), 1))
    bad_m = ~(m <= m_ub * (1 + tol[..., None]) + UNDERFLOW_ATOL).all(axis=-1)
    bad_g = ~(g <= g_ub * (1 + BOUND_RTOL * bool(rtol)))
    out = []
    for term, bad, exact, ub in (("M", bad_m, m, m_ub), ("G", bad_g, g, g_ub)):
        for i, j in np.argwhere(bad):
            out.append({"term": term, "point": int(i), "vpl": int(j), "cluster": int(owner[j]),
                        "exact": exact[i, j], "bound": ub[i, j]})
    return out


class Scene:
    """Random clusters of every kind with their VPLs, and receivers around each cluster.

    Every receiver is checked against every cluster, not only the one it was placed for.
    """

    def __init__(self, seed, clusters_per_kind=40, receivers=3, kinds=KINDS, **options):
        """Cone axes: the axis the normals were drawn about when `axis` or `cos_beta` is
        given (so the cone is the intended one), else that or the mean normal, at random."""
        rng = np.random.default_rng(seed)
        vpl_options = {k: options.pop(k) for k in ("count", "shape", "axis", "cos_beta") if k in options}
        exact_axis = "axis" in vpl_options or "cos_beta" in vpl_options
        clusters, position, normal, kind, owner, points = [], [], [], [], [], []
        for c in range(clusters_per_kind * len(kinds)):
            k = kinds[c % len(kinds)]
            p, nrm, axis = random_vpls(rng, k, **vpl_options)
            cluster = cluster_of(k, p, nrm, axis if exact_axis or rng.random() < 0.5 else None)
            clusters.append(cluster)
            position.append(p)
            normal.append(nrm)
            kind.append(np.full(len(p), k, np.uint8))
            owner.append(np.full(len(p), c))
            points.append(random_receivers(rng, cluster, p, receivers, **options))
        self.clusters = stack_clusters(clusters)
        self.position, self.normal = np.concatenate(position), np.concatenate(normal)
        self.kind, self.owner = np.concatenate(kind), np.concatenate(owner)
        self.x, self.n, self.wo, self.material = (np.concatenate([p[i] for p in points]) for i in range(4))

    def violations(self, min_distance2=0.0):
        return violations(self.x, self.n, self.wo, self.material, self.clusters, self.owner, self.kind,
                          self.position, self.normal, min_distance2)

    def twins(self, min_distance2=0.0):
        """NumPy twin bounds for every (receiver, cluster) pair: material (n, c, 3), geometric (n, c)."""
        c, mat = self.clusters, self.material
        geometric = bounds.geometric_bound(c["kind"][None], c["box_min"][None], c["box_max"][None],
                                           c["cone_axis"][None], c["cone_cos"][None], self.x[:, None],
                                           min_distance2)
        material = bounds.material_bound(
            MATERIALS["diffuse"][mat][:, None], MATERIALS["specular"][mat][:, None],
            MATERIALS["exponent"][mat][:, None], self.n[:, None], self.wo[:, None], c["kind"][None],
            c["box_min"][None], c["box_max"][None], self.x[:, None], tolerances.MIN_COS_VIEW)
        return material, geometric


def _report(bad: list[dict], limit=3) -> str:
    return f"{len(bad)} bound violations, e.g. " + "; ".join(
        f"{d['term']} point {d['point']} vpl {d['vpl']} (cluster {d['cluster']}): "
        f"exact {d['exact']} > bound {d['bound']}" for d in bad[:limit])


# --------------------------------------------------------------------------- the exact terms
def test_exact_terms_match_reference():
    """M·G·I of the test's exact evaluation is the package oracle's unoccluded contribution."""
    scene = Scene(0, clusters_per_kind=10)
    intensity = _f32(np.random.default_rng(1).uniform(0.1, 2, (len(scene.kind), 3)))
    for min_distance in (0.0, 0.3):
        m, g = exact_terms(scene.x, scene.n, scene.wo, scene.material, MATERIALS, scene.kind,
                           scene.position, scene.normal, min_distance**2)
        points = GatherPoints(np.arange(len(scene.x)), scene.x, scene.n, scene.n, scene.wo, scene.material)
        vpls = VPLSet(scene.kind, scene.position, scene.normal, intensity)
        ref = unoccluded_contributions(points, MATERIALS, vpls, min_distance)
        # rtol: (n·h)^e turns a float64 rounding of n·h (1e-16) into e·1e-16 = 1e-12 at e = 1e4.
        np.testing.assert_allclose(m * g[..., None] * intensity[None], ref, rtol=1e-10, atol=1e-300)
        assert np.count_nonzero(ref) > 0.2 * ref.size


# --------------------------------------------------------------------------- box_cos_bound
def random_boxes(rng, c):
    """c boxes of vectors: far from, near, touching and holding the origin; flat and point
    boxes; extents from 1e-6 to 10. Axes: ±x, ±y, ±z first, then random."""
    centre = _unit(rng.normal(size=(c, 3))) * 10 ** rng.uniform(-3, 1, (c, 1))
    extent = 10 ** rng.uniform(-6, 1, (c, 3)) * rng.choice([0, 1, 1, 1], (c, 3))
    lo = centre - rng.uniform(0, 1, (c, 3)) * extent
    hi = lo + extent
    axis = _unit(rng.normal(size=(c, 3)))
    axis[: 6 * (c // 12)] = np.repeat(AXES, c // 12, axis=0)
    return _f32(lo), _f32(hi), _f32(axis)


def box_samples(lo, hi, k=7):
    """(c, k³ + 8 + 64, 3) float64 points of each box: a k×k×k grid (corners, edges and faces
    included), the 8 corners again, and random points on random faces."""
    rng = np.random.default_rng(7)
    u = np.linspace(0, 1, k)
    grid = np.stack(np.meshgrid(u, u, u, indexing="ij"), -1).reshape(-1, 3)
    face = rng.uniform(0, 1, (64, 3))
    face[np.arange(64), rng.integers(0, 3, 64)] = rng.integers(0, 2, 64)
    t = np.concatenate([grid, np.array(np.meshgrid([0, 1], [0, 1], [0, 1])).reshape(3, -1).T, face])
    lo, hi = lo.astype(np.float64)[:, None], hi.astype(np.float64)[:, None]
    return lo + t[None] * (hi - lo)


def max_sampled_cos(lo, hi, axis):
    v = box_samples(lo, hi)
    a = _unit(axis.astype(np.float64))[:, None]
    norm = np.linalg.norm(v, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.where(norm > 0, np.sum(v * a, axis=-1) / norm, -np.inf)
    return cos.max(axis=1)


#: box_cos_bound ≥ the exact cosine: the projections are widened by PROJECTION_SLACK, the
#: final division and square root still round (≤ 2 ulps) and the float32 axis is unit only
#: to ~1 ulp: 4 ulps absolute.
COS_ATOL = 4 * EPS32


@pytest.mark.parametrize("seed", range(3))
def test_box_cos_bound_dominates_sampled_cosines(seed):
    rng = np.random.default_rng(seed)
    lo, hi, axis = random_boxes(rng, 1200)
    got = _core.box_cos_bound(lo, hi, axis).astype(np.float64)
    sampled = max_sampled_cos(lo, hi, axis)
    assert np.all(got >= sampled - COS_ATOL), np.argwhere(got < sampled - COS_ATOL)[:5]
    assert np.all(got <= 1.0)
    # The bound is not vacuous: away from the origin it is close to the sampled maximum.
    far = np.linalg.norm(0.5 * (lo + hi), axis=1) > 10 * np.linalg.norm(hi - lo, axis=1)
    assert np.median((got - sampled)[far]) < 1e-3


@settings(HYPOTHESIS, max_examples=500)
@given(corner=st.tuples(*[st.floats(-10, 10, width=32)] * 3),
       extent=st.tuples(*[st.sampled_from([0.0, 1e-6, 1e-3, 0.1, 1.0, 5.0])] * 3),
       axis=st.one_of(st.sampled_from([tuple(a) for a in AXES]),
                      st.tuples(*[st.floats(-1, 1, width=32)] * 3)))
def test_box_cos_bound_dominates_sampled_cosines_hypothesis(corner, extent, axis):
    lo = _f32([corner])
    hi = _f32(lo.astype(np.float64) + np.array(extent))
    a = np.array(axis, np.float64)
    if np.linalg.norm(a) < 1e-3:
        a = np.array([0.0, 0.0, 1.0])
    a = _f32([_unit(a)])
    got = float(_core.box_cos_bound(lo, hi, a)[0])
    sampled = float(max_sampled_cos(lo, hi, a)[0])
    if np.isfinite(sampled):  # -inf: the box is the single vector 0
        target(sampled - got, label="sampled cos - bound")  # steer toward the tightest boxes
    assert got >= sampled - COS_ATOL
    assert got <= 1.0


@pytest.mark.parametrize("power", [0, -140, -100, -70, -40, 40, 70, 100, 120])
def test_four_boxes_at_a_time_are_the_scalar_bound_bit_for_bit(power):
    """The Lightcuts engine bounds a refinement's two children four box-cosine bounds at a
    time (SSE lanes, each the scalar's operations, and the scalar path for any box that
    needs rescaling): the same floats as one at a time, at every scale."""
    rng = np.random.default_rng(100 + abs(power))
    lo, hi, axis = random_boxes(rng, 2001)  # not a multiple of 4: the tail runs scalar
    with np.errstate(under="ignore"):
        lo, hi = _f32(lo * 2.0**power), _f32(hi * 2.0**power)
    # Mixed scales within a group of four: one box that needs rescaling sends all four
    # through the scalar path.
    lo[::7], hi[::7] = _f32(lo[::7] * 2.0**-60), _f32(hi[::7] * 2.0**-60)
    one = _core.box_cos_bound(lo, hi, axis)
    four = _core.box_cos_bound(lo, hi, axis, four=True)
    assert four.tobytes() == one.tobytes(), np.flatnonzero(four != one)[:5]


@pytest.mark.parametrize("four", [False, True])
@pytest.mark.parametrize("power", [-140, -100, -70, -40, 40, 70, 100, 120])
def test_box_cos_bound_at_every_scale(power, four):
    """The cosine is scale-invariant, and so is the bound: boxes scaled by 2^power (exactly,
    into subnormal or near-overflow float32) still bound the sampled cosines. Before the
    C++ rescaled tiny and huge boxes, squares underflowed below |v| ~ 1e-19 (the bound came
    out −inf, or below the true cosine) and overflowed above ~1e19 (it came out 0)."""
    rng = np.random.default_rng(abs(power))
    lo, hi, axis = random_boxes(rng, 2000)
    unscaled = _core.box_cos_bound(lo, hi, axis).astype(np.float64)
    factor = 2.0**power
    with np.errstate(under="ignore"):
        slo, shi = _f32(lo * factor), _f32(hi * factor)
    got = _core.box_cos_bound(slo, shi, axis, four=four).astype(np.float64)
    assert np.all(np.isfinite(got)) and np.all(got <= 1.0)
    # Against the cosines of the float32 boxes actually passed (subnormals lose bits).
    assert np.all(got >= max_sampled_cos(slo, shi, axis) - COS_ATOL)
    # Where the scaling lost no bits, the bound is the unit-scale one (up to rounding).
    exact = np.all((slo / factor == lo) & (shi / factor == hi), axis=1)
    assert exact.mean() > 0.5 or power < -126
    np.testing.assert_allclose(got[exact], unscaled[exact], rtol=0, atol=1e-5)


@pytest.mark.parametrize("axis", [tuple(a) for a in AXES] + [(0.6, 0.0, -0.8), (0.0, 0.28, 0.96)])
def test_box_cos_bound_is_one_when_the_box_holds_the_origin(axis):
    rng = np.random.default_rng(3)
    c = 300
    lo = -10 ** rng.uniform(-6, 1, (c, 3)) * rng.choice([0, 1, 1], (c, 3))  # 0 on a face/edge/corner
    hi = 10 ** rng.uniform(-6, 1, (c, 3)) * rng.choice([0, 1, 1], (c, 3))
    a = _f32(np.broadcast_to(_unit(axis), (c, 3)))
    assert np.all(_core.box_cos_bound(_f32(lo), _f32(hi), a) == 1.0)
    assert np.all(bounds.box_cos_bound(_f32(lo), _f32(hi), a) == 1.0)


@pytest.mark.parametrize("axis", [tuple(a) for a in AXES])
def test_box_cos_bound_along_the_axes(axis):
    """Exact values for axes along ±x, ±y, ±z (where an axis-angle frame breaks down): a
    point at angle θ from the axis gives cos θ; the same point mirrored gives −cos θ."""
    a = np.array(axis, np.float64)
    other = np.roll(np.abs(a), 1)  # a unit vector orthogonal to a
    theta = np.array([0.0, 0.1, 0.7, np.pi / 2, 2.0, np.pi])
    v = np.cos(theta)[:, None] * a + np.sin(theta)[:, None] * other
    for sign in (1, -1):
        got = _core.box_cos_bound(_f32(sign * v), _f32(sign * v), _f32(np.broadcast_to(a, v.shape)))
        # atol: the slack widens each projection by 1e-6·Σ|extremes| ≤ 6e-6 here.
        np.testing.assert_allclose(got, sign * np.cos(theta), rtol=0, atol=1e-5)
        assert np.all(got >= sign * np.cos(theta) - COS_ATOL)


def test_box_cos_bound_matches_twin():
    """C++ float32 vs the float64 twin. Each projection extreme carries an absolute rounding
    error of a few ulps of P = Σ_i max(|lo_i|, |hi_i|) (dot products and the float32
    basis), and |∂cos/∂extreme| ≤ 1/|v_min| with |v_min| = sqrt(min x² + min y² + z_hi²),
    the twin's denominator: |Δ| ≤ 8·EPS32·P/|v_min| + 1 ulp. Boxes near the origin (|v_min|
    at the level of the slack) are ill-conditioned and get a large tolerance; they are
    covered by the dominance and containment tests instead."""
    rng = np.random.default_rng(11)
    lo, hi, axis = random_boxes(rng, 20000)
    got = _core.box_cos_bound(lo, hi, axis).astype(np.float64)
    want = bounds.box_cos_bound(lo, hi, axis)
    lo64, hi64 = lo.astype(np.float64), hi.astype(np.float64)
    p = np.sum(np.fmax(np.abs(lo64), np.abs(hi64)), axis=1)
    near = np.min(np.abs(np.stack([lo64, hi64])), axis=0) * ~((lo64 <= 0) & (hi64 >= 0))
    v_min = np.linalg.norm(near, axis=1)  # ≤ |v| for every v of the box: a safe stand-in
    with np.errstate(divide="ignore"):
        tol = EPS32 + 8 * EPS32 * p / v_min
    assert np.all(np.abs(got - want) <= tol), np.abs(got - want)[np.abs(got - want) > tol][:5]
    well = tol < 1e-5
    assert well.mean() > 0.5
    assert np.abs(got - want)[well].max() < 2e-6


# --------------------------------------------------------------------------- twins
@pytest.mark.parametrize("min_distance2", [0.0, 0.01])
def test_geometric_bound_matches_twin(min_distance2):
    """Same inf pattern (x in a positional box, no clamp), no NaN; elsewhere the C++ float32
    value within 1e-5 relative of the twin, plus an absolute 4e-6 (32 ulps) on the cone
    factor cos(θ − β) ∈ [0, 1], i.e. 4e-6/d² on G: the factor is the difference of float32
    projections and loses relative precision as it goes to 0. Measured: 2.3e-7 relative
    (omni), 7.8e-7 absolute on the factor (oriented); directional is exactly 1."""
    scene = Scene(5, clusters_per_kind=60)
    _, got = core_bounds(scene.x, scene.n, scene.wo, scene.material, scene.clusters, min_distance2)
    _, want = scene.twins(min_distance2)
    assert not np.isnan(got).any() and not np.isnan(want).any()
    np.testing.assert_array_equal(np.isinf(got), np.isinf(want))
    if min_distance2 == 0:
        assert np.isinf(want).sum() > 20  # receivers inside boxes and on VPLs
    finite = np.isfinite(want)
    d2 = np.fmax(bounds.box_distance2(scene.clusters["box_min"][None], scene.clusters["box_max"][None],
                                      scene.x[:, None]), min_distance2)
    tol = 1e-5 * want + 4e-6 / np.where(d2 > 0, d2, 1.0)
    err = np.abs(np.where(finite, got, 0.0) - np.where(finite, want, 0.0))
    assert np.all(err[finite] <= tol[finite]), err[finite][err[finite] > tol[finite]][:5]
    assert np.all(got[:, scene.clusters["kind"] == DIRECTIONAL] == 1.0)


@pytest.mark.parametrize("min_distance2", [0.0, 0.01])
def test_material_bound_matches_twin(min_distance2):
    """Same inf pattern (glossy material, x in a positional box), no NaN; zero where the twin
    is zero, except where float32 cannot decide the sign of cos_ub (|cos_ub| < 1e-5) or
    underflows (twin < UNDERFLOW_ATOL); and
    |C++ − twin| ≤ rtol·twin + 1e-5·scale, with
      rtol = 1e-4 + 4·EPS32·e  ((n·h)^e turns the few-ulp rounding of cos_h into e·δ), and
      scale = ρ_d/π + k_s (e + 2)/(2π)/(4 n·v), the bound at cos = 1: the cosines carry an
      absolute rounding of a few ulps, which is all the precision a cos near 0 has.
    Measured (values > 1e-3): Lambert 5e-8 median, 9e-6 max; glossy 1e-4 max up to e = 1e3,
    8e-4 at e = 1e4 (0.7 ulp · e)."""
    scene = Scene(6, clusters_per_kind=60)
    got, _ = core_bounds(scene.x, scene.n, scene.wo, scene.material, scene.clusters, min_distance2)
    want, _ = scene.twins(min_distance2)
    got = got.astype(np.float64)
    assert not np.isnan(got).any() and not np.isnan(want).any()
    np.testing.assert_array_equal(np.isinf(got), np.isinf(want))

    c = scene.clusters
    directional = (c["kind"] == DIRECTIONAL)[None, :, None]
    toward_lo = np.where(directional, c["box_min"][None], c["box_min"][None] - scene.x[:, None])
    toward_hi = np.where(directional, c["box_max"][None], c["box_max"][None] - scene.x[:, None])
    cos_ub = bounds.box_cos_bound(toward_lo, toward_hi, scene.n[:, None])
    undecided = np.abs(cos_ub) < 1e-5
    assert undecided.mean() < 0.01
    zero_mismatch = (got == 0) != (want == 0)
    assert not (zero_mismatch & ~undecided[..., None] & ~(want < UNDERFLOW_ATOL)).any()

    mat = scene.material
    e = MATERIALS["exponent"].astype(np.float64)[mat][:, None, None]
    nv = np.fmax(tolerances.MIN_COS_VIEW, np.sum(scene.n.astype(np.float64) * scene.wo, axis=-1))
    scale = (MATERIALS["diffuse"][mat] / np.pi + MATERIALS["specular"][mat]
             * ((e[:, 0] + 2) / (2 * np.pi) / (4 * nv[:, None])))[:, None]
    check = np.isfinite(want) & ~undecided[..., None]
    tol = (1e-4 + 4 * EPS32 * e) * want + 1e-5 * scale
    err = np.abs(np.where(check, got, 0.0) - np.where(check, want, 0.0))
    assert np.all(err[check] <= tol[check]), err[check][err[check] > tol[check]][:5]
    lambert = (MATERIALS["specular"].max(axis=1) == 0)[mat]
    sharp = check & lambert[:, None, None] & (want > 1e-3)
    assert np.max(err[sharp] / want[sharp]) < 1e-5


# --------------------------------------------------------------------------- bound ≥ exact
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("min_distance2", [0.0, 0.01])
@pytest.mark.parametrize("seed", range(3))
def test_bounds_dominate_exact_terms_random_sweep(kind, min_distance2, seed):
    """Seeded sweep: 60 random clusters of one kind, 4 receivers each, every pair checked."""
    scene = Scene(100 * seed + kind, clusters_per_kind=60, receivers=4, kinds=(kind,))
    bad = scene.violations(min_distance2)
    assert not bad, _report(bad)


@settings(HYPOTHESIS, max_examples=1500)
@given(kind=st.sampled_from(KINDS),
       shape=st.sampled_from(["box", "plane", "line", "point"]),
       count=st.integers(1, 8),
       axis=st.one_of(st.integers(0, 5), st.none()),
       cone=st.sampled_from(["zero", "narrow", "acute", "wide", "full"]),
       placement=st.sampled_from(["far", "inside", "on_vpl", "near"]),
       normal=st.sampled_from(NORMALS),
       view=st.sampled_from(VIEWS),
       material=st.integers(0, len(MATERIALS["exponent"]) - 1),
       elevation=st.sampled_from([3e-7, 1e-6, 1e-5, 1e-3, 0.1]),
       min_distance2=st.sampled_from([0.0, 1e-4, 0.01]),
       seed=st.integers(0, 2**32 - 1))
def test_bounds_dominate_exact_terms_hypothesis(kind, shape, count, axis, cone, placement, normal, view,
                                                material, elevation, min_distance2, seed):
    """One cluster (its structure drawn by hypothesis, its coordinates from the seed) and 6
    receivers sharing one placement, normal mode (with `elevation` for "tangent"), view mode
    and material."""
    rng = np.random.default_rng(seed)
    cos_beta = {"zero": 1.0, "narrow": np.cos(0.05), "acute": np.cos(1.2), "wide": np.cos(2.0),
                "full": -1.0}[cone]
    position, nrm, drawn_axis = random_vpls(rng, kind, count=count, shape=shape,
                                            axis=None if axis is None else AXES[axis], cos_beta=cos_beta)
    cluster = cluster_of(kind, position, nrm, axis=drawn_axis if axis is not None or seed % 2 else None)
    x, n, wo, mat = random_receivers(rng, cluster, position, 6, placement=placement, normal=normal,
                                     view=view, material=material, elevation=elevation)
    clusters = stack_clusters([cluster])
    # Steer the search toward the tightest pairs: the largest exact/bound ratio.
    m_ub, g_ub = core_bounds(x, n, wo, mat, clusters, min_distance2)
    m, g = exact_terms(x, n, wo, mat, MATERIALS, np.full(count, kind, np.uint8), position, nrm, min_distance2)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.nan_to_num(np.concatenate([(m / m_ub).ravel(), (g / g_ub).ravel()]), nan=0.0, posinf=1e3)
    target(float(np.clip(ratio, 0, 1e3).max()), label="exact / bound")
    bad = violations(x, n, wo, mat, clusters, np.zeros(count, int), np.full(count, kind, np.uint8),
                     position, nrm, min_distance2)
    assert not bad, _report(bad)


def test_bounds_dominate_the_float32_evaluation():
    """The renderer's invariant: the C++ estimate M_j·G_j (``_core.all_pairs``, float32, unit
    intensity) of every VPL of a cluster lies in [0, M_ub·G_ub] (per channel). Twice the
    rounding slack: the float32 evaluation rounds as much as the bound does."""
    scene = Scene(21, clusters_per_kind=30, receivers=4)
    scene_graze = Scene(22, clusters_per_kind=30, receivers=4, normal="tangent", view="mirror")
    for s in (scene, scene_graze):
        m_ub, g_ub = core_bounds(s.x, s.n, s.wo, s.material, s.clusters)
        u = m_ub.astype(np.float64) * g_ub[..., None]
        points = {"position": s.x, "normal": s.n, "geo_normal": s.n, "wo": s.wo, "material": s.material}
        vpls = {"kind": s.kind, "position": s.position, "normal": s.normal,
                "intensity": np.ones((len(s.kind), 3), np.float32)}
        e = MATERIALS["exponent"].astype(np.float64)[s.material]
        rtol = bound_rtol(s.material)
        pairs = 0
        for c in range(len(s.clusters["kind"])):
            begin, end = np.flatnonzero(s.owner == c)[[0, -1]]
            out = _core.all_pairs(points, MATERIALS, vpls, int(begin), int(end) + 1, tolerances.MIN_COS_VIEW,
                                  0.0, 0.0)
            i = out["point"]
            ok = out["contribution"] <= u[i, c] * (1 + 2 * rtol[i, None]) + UNDERFLOW_ATOL
            assert ok.all(), (c, i[~ok.all(axis=1)], out["contribution"][~ok.all(axis=1)],
                              u[i, c][~ok.all(axis=1)], e[i][~ok.all(axis=1)])
            pairs += len(i)
        assert pairs > 500


# --------------------------------------------------------------------------- required cases
@pytest.mark.parametrize("axis", range(6))
@pytest.mark.parametrize("kind", [ORIENTED, DIRECTIONAL])
def test_cone_and_direction_axes_along_coordinate_axes(axis, kind):
    """Cone axes (oriented) and direction boxes (directional) exactly along ±x, ±y, ±z, with
    narrow and zero-angle cones and receivers whose normals are ±x, ±y, ±z too."""
    for cos_beta, normal in ((1.0, "axis"), (np.cos(0.05), "random"), (np.cos(0.5), "toward")):
        scene = Scene(axis + 10 * kind, clusters_per_kind=15, receivers=4, kinds=(kind,),
                      axis=AXES[axis], cos_beta=cos_beta, normal=normal)
        assert np.all(scene.clusters["cone_cos"][scene.clusters["kind"] == ORIENTED] >= cos_beta - 1e-6)
        bad = scene.violations()
        assert not bad, _report(bad)


@pytest.mark.parametrize("cone", [1.0, np.cos(0.05), np.cos(1.2), 0.0, np.cos(2.0), -1.0],
                         ids=["0deg", "3deg", "69deg", "90deg", "115deg", "180deg"])
def test_cones_of_every_width(cone):
    """Half-angle 0 (cos β = 1), acute, exactly 90° (no cone), wider than 90° (cos β < 0)."""
    scene = Scene(int(1000 * (cone + 2)), clusters_per_kind=40, receivers=4, kinds=(ORIENTED,), cos_beta=cone)
    cos = scene.clusters["cone_cos"]
    assert np.all(cos <= 1) and np.all(cos >= cone - 1e-6)
    bad = scene.violations()
    assert not bad, _report(bad)
    # No useful cone (cos β ≤ 0; at 90° rounding may leave cos β a hair above 0): G_ub is the
    # omni bound 1 / d_min².
    wide = cos <= 0
    assert wide.any() == (cone < 0) or cone == 0
    _, g = core_bounds(scene.x, scene.n, scene.wo, scene.material, scene.clusters)
    d2 = bounds.box_distance2(scene.clusters["box_min"][None], scene.clusters["box_max"][None],
                              scene.x[:, None])
    with np.errstate(divide="ignore"):
        np.testing.assert_allclose(g[:, wide], 1 / d2[:, wide], rtol=1e-6)


@pytest.mark.parametrize("shape", ["point", "line", "plane"])
@pytest.mark.parametrize("kind", KINDS)
def test_degenerate_boxes(shape, kind):
    """Coincident VPLs (a zero-size box), VPLs on a line, VPLs on one plane (a flat axis)."""
    scene = Scene(7 + kind, clusters_per_kind=40, receivers=4, kinds=(kind,), shape=shape, count=4)
    if kind != DIRECTIONAL:
        flat = np.sum(scene.clusters["box_max"] == scene.clusters["box_min"], axis=1)
        assert np.all(flat >= {"point": 3, "line": 2, "plane": 1}[shape])
    bad = scene.violations()
    assert not bad, _report(bad)


@pytest.mark.parametrize("kind", [OMNI, ORIENTED])
def test_receivers_inside_the_cluster_box(kind):
    """d_min = 0: without a distance clamp G_ub = inf, and M_ub = inf for glossy materials,
    ρ_d/π (cos_ub = 1) for Lambert; with a clamp G_ub = 1/clamp (omni) and every bound ≥
    every exact value."""
    scene = Scene(31 + kind, clusters_per_kind=40, receivers=5, kinds=(kind,), placement="inside",
                  shape="box")
    m, g = core_bounds(scene.x, scene.n, scene.wo, scene.material, scene.clusters)
    own = np.repeat(np.arange(len(scene.clusters["kind"])), 5)
    rows = np.arange(len(scene.x))
    assert np.all(np.isinf(g[rows, own]))
    glossy = MATERIALS["specular"].max(axis=1)[scene.material] > 0
    assert np.all(np.isinf(m[rows, own][glossy]))
    np.testing.assert_allclose(m[rows, own][~glossy], MATERIALS["diffuse"][scene.material[~glossy]] / np.pi,
                               rtol=1e-6)
    for clamp in (0.0, 1e-4, 0.01):
        bad = scene.violations(clamp)
        assert not bad, _report(bad)
    _, g = core_bounds(scene.x, scene.n, scene.wo, scene.material, scene.clusters, 0.01)
    if kind == OMNI:
        np.testing.assert_allclose(g[rows, own], 100.0, rtol=1e-6)
    assert np.all(g[rows, own] <= 100.0 * (1 + 1e-6))


@pytest.mark.parametrize("material", [i for i, e in enumerate(MATERIALS["exponent"]) if e in (1.0, 1e4)])
@pytest.mark.parametrize("view", ["grazing", "mirror"])
def test_glossy_at_grazing_views_and_extreme_exponents(material, view):
    """Blinn exponents 1 and 10⁴ (pure and mixed), n·v from slightly negative to 2× the clamp,
    and mirror views (the peak of the lobe)."""
    scene = Scene(40 + material, clusters_per_kind=25, receivers=4, view=view, material=material)
    bad = scene.violations()
    assert not bad, _report(bad)


@pytest.mark.parametrize("kind", KINDS)
def test_half_vector_cancellation_sweep(kind):
    """Grazing light from straight behind a grazing view: w ≈ −wo, so w + wo nearly cancels
    and float32 rounding sets the direction of h. The glossy bound must still hold (it did
    not before the half-vector box was widened by kUnitSlack)."""
    scene = Scene(50 + kind, clusters_per_kind=60, receivers=4, kinds=(kind,), normal="tangent",
                  view="mirror")
    bad = scene.violations()
    assert not bad, _report(bad)


@pytest.mark.parametrize("elevation", [1e-3, 1e-4, 1e-5, 1e-6, 3e-7])
@pytest.mark.parametrize("kind", [OMNI, DIRECTIONAL])
def test_half_vector_cancellation_reproducer(elevation, kind):
    """Minimal reproducer of the half-vector bug: one VPL seen from the origin with n = +z,
    at azimuth 1 rad and `elevation` rad above the horizon; the viewer at the same elevation
    on the opposite side (wo = mirror of w). e = 1e4, k_s = 1. Before the fix, at elevation
    1e-6 the C++ bound was 5.58 and the exact M 5.7e3 (the peak of the lobe: h = n)."""
    w = np.array([np.cos(1.0), np.sin(1.0), elevation])
    w /= np.linalg.norm(w)
    wo = _f32([[-w[0], -w[1], w[2]]])
    p = _f32([w])
    position, normal = (p, np.zeros((1, 3), np.float32))
    cluster = stack_clusters([cluster_of(kind, position, normal)])
    x, n = _f32([[0, 0, 0]]), _f32([[0, 0, 1]])
    material = np.array([list(MATERIALS["exponent"]).index(1e4)], np.int32)  # the first e = 1e4: pure glossy
    assert MATERIALS["diffuse"][material[0]].max() == 0 and np.all(MATERIALS["specular"][material[0]] == 1)
    bad = violations(x, n, wo, material, cluster, np.zeros(1, int), np.full(1, kind, np.uint8),
                     position, normal)
    assert not bad, _report(bad)
    m, _ = exact_terms(x, n, wo, material, MATERIALS, np.full(1, kind, np.uint8), position, normal)
    assert m[0, 0, 0] > 1e3 or elevation < 1e-6  # the configuration is at the lobe's peak


def test_geometric_bound_behind_a_cone_is_zero_not_nan():
    """An oriented VPL at the origin emitting along +z (cone of half-angle 0) and a receiver
    1e-20 m behind it: d² = 1e-40 (1/d² overflows float32), cos(θ − β) = cos π → 0. The
    bound was NaN (inf · 0); it is 0, and so is the exact value."""
    p = _f32([[0, 0, 0]])
    cluster = stack_clusters([cluster_of(ORIENTED, p, _f32([[0, 0, 1]]))])
    x, n = _f32([[0, 0, -1e-20]]), _f32([[0, 0, 1]])
    m, g = core_bounds(x, n, n, np.zeros(1, np.int32), cluster)
    assert g[0, 0] == 0.0
    assert not np.isnan(m).any()
    _, g_exact = exact_terms(x, n, n, np.zeros(1, np.int32), MATERIALS, np.full(1, ORIENTED, np.uint8), p,
                             _f32([[0, 0, 1]]))
    assert g_exact[0, 0] == 0.0
    # In front of it (1e-20 m above): inf, not NaN.
    _, g = core_bounds(-x, n, n, np.zeros(1, np.int32), cluster)
    assert np.isinf(g[0, 0])


@pytest.mark.parametrize("kind", KINDS)
def test_lights_behind_the_receiver(kind):
    """The cluster's whole box strictly below the receiver's tangent plane: M_ub = 0 exactly
    (the cluster is culled), and every exact M is 0. Oriented VPLs facing away from the
    receiver (a cone of 20° about d, the receiver behind their plane): G_ub = 0, and every
    exact G = 0. (A bound may be 0 only where every exact value is 0.)"""
    rng = np.random.default_rng(60 + kind)
    corners = np.array(np.meshgrid([0, 1], [0, 1], [0, 1])).reshape(3, -1).T
    clusters, position, normal, owner, n = [], [], [], [], []
    while len(clusters) < 60:
        d = _unit(rng.normal(size=3))  # from the receiver (at the origin) toward the cluster
        p, nrm, axis = random_vpls(rng, kind, axis=d, cos_beta=np.cos(0.35))
        if kind != DIRECTIONAL:  # move the cluster along d, 1 … 10 box diagonals away
            lo, hi = p.min(axis=0).astype(np.float64), p.max(axis=0).astype(np.float64)
            size = max(float(np.linalg.norm(hi - lo)), 1e-3)
            p = _f32(p - 0.5 * (lo + hi) + d * size * rng.uniform(1.5, 10))
        cluster = cluster_of(kind, p, nrm, axis)
        lo, hi = cluster["box_min"].astype(np.float64), cluster["box_max"].astype(np.float64)
        box = _unit(lo + corners * (hi - lo))
        nn = _unit(-box.mean(axis=0))
        if np.max(box @ nn) > -1e-3:  # the box reaches above every plane through 0: skip it
            continue
        clusters.append(cluster)
        position.append(p)
        normal.append(nrm)
        owner.append(np.full(len(p), len(clusters) - 1))
        n.append(nn)
    n = _f32(n)
    x = np.zeros_like(n)
    wo = _f32(_unit(n + 0.5 * rng.normal(size=n.shape)))
    mat = rng.integers(0, len(MATERIALS["exponent"]), len(x)).astype(np.int32)
    cl = stack_clusters(clusters)
    position, normal, owner = np.concatenate(position), np.concatenate(normal), np.concatenate(owner)
    kinds = np.full(len(owner), kind, np.uint8)
    m_ub, g_ub = core_bounds(x, n, wo, mat, cl)
    own = np.arange(len(x))
    assert np.all(m_ub[own, own] == 0)
    m, g = exact_terms(x, n, wo, mat, MATERIALS, kinds, position, normal)
    assert np.all(m[owner, np.arange(len(owner))] == 0)
    if kind == ORIENTED:
        assert np.all(g_ub[own, own] == 0) and np.all(g[owner, np.arange(len(owner))] == 0)
    bad = violations(x, n, wo, mat, cl, owner, kinds, position, normal)
    assert not bad, _report(bad)


def test_bounds_are_tight_for_single_vpls():
    """The comparisons above are sharp: for one omni VPL G_ub equals G, and for Lambert
    M_ub equals M up to the projection slack (≤ 1e-6 absolute, 1e-4 relative)."""
    scene = Scene(70, clusters_per_kind=100, receivers=3, kinds=(OMNI,), count=1, placement="far")
    m_ub, g_ub = core_bounds(scene.x, scene.n, scene.wo, scene.material, scene.clusters)
    m, g = exact_terms(scene.x, scene.n, scene.wo, scene.material, MATERIALS, scene.kind, scene.position,
                       scene.normal)
    np.testing.assert_allclose(g_ub, g, rtol=1e-6)
    lambert = (MATERIALS["specular"].max(axis=1) == 0)[scene.material]
    lit = lambert[:, None] & (m[..., 0] > 1e-3)
    assert lit.sum() > 100
    np.testing.assert_allclose(m_ub[lit], m[lit], rtol=1e-4, atol=1e-6)


# The twin at an axis whose z is −0 (review 22b): The bounds' twin at an axis whose z is −0: bounds.basis must take the sign bit's branch,
# as the core's ``basis`` (std::copysign) does, or the twin, the C++ kernels' oracle, builds
# another frame there and its box_cos_bound differs from the core's by up to ~0.6.
#
# (tests/test_bounds.py draws its axes at random and from ±x, ±y, ±z with +0 components: none
# has z = −0, so a twin taking −0 as positive, as shapes.tangents rightly does for Mitsuba,
# passed every test.)
def test_basis_at_negative_zero_z_is_the_negative_branch():
    # Duff et al.'s frame with sign = −1, a = −1/(sign + n_z) = 1, b = n_x n_y a, by hand:
    # t = (1 − n_x², −n_x n_y, n_x), s = (n_x n_y, −1 + n_y², −n_y).
    t, s = bounds.basis(np.array([0.6, 0.8, -0.0]))
    np.testing.assert_allclose(t, [0.64, -0.48, 0.6], atol=1e-15)
    np.testing.assert_allclose(s, [0.48, -0.36, -0.8], atol=1e-15)
    np.testing.assert_allclose(np.cross(t, s), [0.6, 0.8, 0.0], atol=1e-15)  # right-handed
    t, s = bounds.basis(np.array([0.6, 0.8, 0.0]))  # +0: the positive branch
    np.testing.assert_allclose(t, [0.64, -0.48, -0.6], atol=1e-15)


def test_box_cos_bound_twin_matches_the_core_at_negative_zero_z():
    rng = np.random.default_rng(5)
    k = 2000
    axis = np.broadcast_to(np.float32([0.6, 0.8, -0.0]), (k, 3)).copy()
    centre, half = rng.normal(size=(k, 3)), rng.uniform(0.05, 0.5, (k, 3))
    lo, hi = (centre - half).astype(np.float32), (centre + half).astype(np.float32)
    got = _core.box_cos_bound(lo, hi, axis).astype(np.float64)
    want = bounds.box_cos_bound(lo, hi, axis)
    far = np.all((lo > 0.05) | (hi < -0.05), axis=1)  # away from the origin: well conditioned
    assert far.sum() > 100
    assert np.abs(got - want)[far].max() < 1e-5
