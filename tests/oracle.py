"""The independent oracle of the cut methods: every final cut checked against brute force
per VPL, without the bounds, thresholds or maps the renderer reports.

``Pipeline`` builds what ``render()`` builds (gather points, VPLs, light trees, the
threshold's floor) and runs the cut engines directly, so that their final cuts
(``remaining()``: the non-leaf clusters left on each cut) can be read. ``check_cuts`` then
recomputes, for every gather point p and every cluster C of its final cut:

* the exact contribution of every VPL, c_pj = M·G·V·I (the NumPy shading twin, and embree
  for the visibility of the shadow ray the renderer traces), and so brute force
  L_ref = Σ_j c_pj and the true cluster contribution Σ_{j∈C} c_pj;
* the cut itself: the non-leaf clusters left plus every leaf not below one of them; the
  clusters are disjoint, their number is the reported cut size;
* the estimate L̂_C = M·G·V of the representative times I_C, and Σ_C L̂_C = the radiance;
* a lower bound on any valid cluster bound, U*_C = I_C · max_{j∈C} M_j·G_j (each factor of
  U = M_ub·G_ub·I_C bounds its term for every VPL of C), which needs no bound code at all;
* the threshold T(L_p) = a·Y(L_p) + f·L_a from the settings the test chose.

What must hold: every cluster left on a cut that did not reach max_cut has error
max(L̂, Y(U*) − L̂) ≤ T(L_p) — its error under the renderer's bound is at least that — and
also under the NumPy bound twins (``bounds.py``); the true contribution and the estimate
both lie in [0, U]; |L_p − L_ref| ≤ Σ_C max(L̂_C, U_C − L̂_C). The reported maps are then
checked against these recomputations (``threshold`` always; ``error_bound`` and
``largest_error`` of Lightcuts, whose bounds are the per-point twins, and of Coherent
Lightcuts' points that max_cut stopped, which report their own bounds too; of its other
points, that neither is below what U* allows).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from coherent_lightcuts import _core, bounds, color, tolerances
from coherent_lightcuts.cuts import CutSettings, coherent_lightcuts, floor_fraction as floor_fraction_of, lightcuts
from coherent_lightcuts.gather import camera_hits
from coherent_lightcuts.light_tree import build_light_trees
from coherent_lightcuts.render import estimate_adaptation_luminance, material_arrays
from coherent_lightcuts.scene import RenderSettings
from coherent_lightcuts.visibility import Tracer
from coherent_lightcuts.vpl import VPLSet

#: Relative float slack: the core works in float32 (estimates, bounds, T), the oracle in
#: float64 with the same formulas in another order; embree's answers are the same rays'.
RELATIVE_SLACK = 1e-4

EPS32 = float(np.finfo(np.float32).eps)


_RECENT: dict = {}


@dataclass
class Cuts:
    """What a cut engine returned: radiance (n, 3), per-point arrays, counters (with
    ``remaining``), and the settings it ran with."""

    radiance: np.ndarray
    per_point: dict
    counters: dict
    settings: CutSettings
    coherent: bool


@dataclass
class Pipeline:
    """A scene's render inputs, built as ``render()`` builds them."""

    scene: object
    seed: int
    error: float
    max_cut: int
    floor_fraction: float
    adaptation_luminance: float
    tracer: Tracer = field(repr=False)
    points: object = field(repr=False)
    direct: np.ndarray = field(repr=False)
    materials: dict = field(repr=False)
    vpls: VPLSet = field(repr=False)
    trees: list = field(repr=False)
    min_distance: float = 0.0  # metres: the VPL singularity clamp (the scene's [render] min_distance)
    source: object = field(default=None, repr=False)  # the scene given to of()

    @classmethod
    def of(cls, scene, *, width: int | None = None, height: int | None = None, seed: int | None = None,
           error: float | None = None, max_cut: int | None = None, floor_fraction: float | None = None,
           adaptation_luminance: float | None = None, min_distance: float | None = None) -> Pipeline:
        """Unset settings as ``render()`` takes them: the scene's ``[render]`` table, the floor
        fraction a/10 (DESIGN.md §5) and L_a from the pre-pass. The last few pipelines are
        kept (their per-VPL brute force is the costly part), by scene object and settings."""
        key = (id(scene), width, height, seed, error, max_cut, floor_fraction, adaptation_luminance, min_distance)
        if key in _RECENT and _RECENT[key].source is scene:
            return _RECENT[key]
        source, scene = scene, scene.with_resolution(width, height)
        seed = scene.render.seed if seed is None else seed
        error = scene.render.error if error is None else error
        max_cut = scene.render.max_cut if max_cut is None else max_cut
        min_distance = scene.render.min_distance if min_distance is None else min_distance
        geo = scene.geometry
        tracer = Tracer(geo.vertices, geo.faces)
        points, direct = camera_hits(scene, tracer)
        materials = material_arrays(scene)
        vpls = scene.vpls(seed=seed)
        if adaptation_luminance is None:
            adaptation_luminance = estimate_adaptation_luminance(points, materials, vpls, tracer, scene.ray_offset,
                                                                 seed, min_distance=min_distance)
        pipe = cls(scene, seed, error, max_cut, floor_fraction_of(error, floor_fraction),
                   adaptation_luminance, tracer, points, direct, materials, vpls, build_light_trees(vpls, seed=seed),
                   min_distance)
        pipe.source = source
        _RECENT[key] = pipe
        while len(_RECENT) > 8:
            del _RECENT[next(iter(_RECENT))]
        return pipe

    @property
    def width(self) -> int:
        return self.scene.camera.width

    @property
    def height(self) -> int:
        return self.scene.camera.height

    def settings(self, floor: float | None = None) -> CutSettings:
        floor = self.floor_fraction * self.adaptation_luminance if floor is None else floor
        return CutSettings(error=self.error, floor=floor, max_cut=self.max_cut, ray_offset=self.scene.ray_offset,
                           min_distance=self.min_distance)

    def lightcuts(self, floor: float | None = None, regions: bool = False) -> Cuts:
        """Every gather point in one tile (``render()`` splits the image into 32×32 tiles)."""
        s = self.settings(floor)
        out = lightcuts(self.points, self.materials, self.vpls, self.trees, self.tracer, s, return_cuts=True,
                        width=self.width if regions else None)
        return Cuts(*out, s, coherent=False)

    def coherent(self, block: int, min_points: int = 10, floor: float | None = None,
                 cubemaps: bool = False, min_block: int = RenderSettings.min_block) -> Cuts:
        s = self.settings(floor)
        out = coherent_lightcuts(self.points, self.materials, self.vpls, self.trees, self.tracer, s, self.width,
                                 block, min_points=min_points, return_cuts=True, cubemaps=cubemaps,
                                 min_block=min_block)
        return Cuts(*out, s, coherent=True)

    def image(self, radiance: np.ndarray) -> np.ndarray:
        """(h, w, 3) float32, assembled as ``render()`` assembles it."""
        image = self.direct.astype(np.float64)
        image[self.points.pixel] += radiance
        return image.reshape(self.height, self.width, 3).astype(np.float32)

    def pixel_xy(self) -> tuple[np.ndarray, np.ndarray]:
        row, col = np.divmod(self.points.pixel, self.width)
        return col, row

    # ------------------------------------------------------------------ brute force per VPL
    @cached_property
    def _pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """M·G (n, k, 3) float32 of every (point, VPL) pair, unoccluded, per unit intensity,
        and its visibility (n, k) bool: brute force's kernel (``_core.all_pairs``, one VPL a
        call, so that every pair is known by its indices) and embree for the shadow rays it
        returns. Pairs it skips (M·G = 0) are not visible."""
        n, k = len(self.points), len(self.vpls)
        v = self.vpls
        ones = np.ones((1, 3), np.float32)
        points = self.points.as_core()
        mg = np.zeros((n, k, 3), np.float32)
        rays = {"point": [], "vpl": [], "origin": [], "direction": [], "tfar": []}
        for j in range(k):  # (the core validates every VPL it is given: pass one at a time)
            unit = {"kind": v.kind[j:j + 1], "position": v.position[j:j + 1], "normal": v.normal[j:j + 1],
                    "intensity": ones}
            out = _core.all_pairs(points, self.materials, unit, 0, 1, tolerances.MIN_COS_VIEW, self.min_distance**2,
                                  self.scene.ray_offset)
            mg[out["point"], j] = out["contribution"]
            rays["vpl"].append(np.full(len(out["point"]), j))
            for key in ("point", "origin", "direction", "tfar"):
                rays[key].append(out[key])
        rays = {key: np.concatenate(v) for key, v in rays.items()}
        visible = np.zeros((n, k), bool)
        visible[rays["point"], rays["vpl"]] = ~self.tracer.occluded(rays["origin"], rays["direction"], rays["tfar"])
        return mg, visible

    @property
    def mg(self) -> np.ndarray:
        return self._pairs[0]

    @property
    def visible(self) -> np.ndarray:
        return self._pairs[1]

    @cached_property
    def contribution(self) -> np.ndarray:
        """(n, k, 3) float64: M·G·V·I of every pair; brute force is its sum over VPLs."""
        return self.mg * self.visible[..., None] * self.vpls.intensity.astype(np.float64)[None]

    @cached_property
    def brute(self) -> np.ndarray:
        return self.contribution.sum(axis=1)

    @cached_property
    def node_offset(self) -> np.ndarray:
        return np.cumsum([0] + [len(t) for t in self.trees])[:-1]

    @cached_property
    def leaf_ranges(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The VPLs below each node, from the trees' children alone, as ranges of one order:
        ``order`` (k,) lists the VPLs tree by tree, each tree's leaves depth first, so that
        the VPLs below global node g are order[lo[g]:hi[g]] (global node id =
        node_offset[tree] + node)."""
        order, lo, hi = [], [], []
        start = 0
        for t in self.trees:
            first, last = np.zeros(len(t), np.int64), np.zeros(len(t), np.int64)
            stack, position = [(t.root, False)], start
            while stack:  # iterative post-order: a node's range is known after its children's
                node, done = stack.pop()
                if t.left[node] < 0:
                    first[node], last[node] = position, position + 1
                    order.append(t.rep[node])
                    position += 1
                elif done:
                    first[node], last[node] = first[t.left[node]], last[t.right[node]]
                else:
                    stack += [(node, True), (t.right[node], False), (t.left[node], False)]
            lo.append(first), hi.append(last)
            start = position
        order = np.asarray(order, np.int64)
        assert np.array_equal(np.sort(order), np.arange(len(self.vpls))), "the trees do not hold every VPL once"
        return order, np.concatenate(lo), np.concatenate(hi)


Y = color.luminance_weights().astype(np.float64)


def _lum(rgb: np.ndarray) -> np.ndarray:
    return rgb @ Y


def _from_block(pipe: Pipeline, cuts: Cuts, point: np.ndarray, gid: np.ndarray) -> np.ndarray:
    """(k,) bool: does ``point`` read cluster ``gid`` from its block (``remaining``'s from_block)?"""
    rem = cuts.counters["remaining"]
    nodes = int(pipe.node_offset[-1]) + len(pipe.trees[-1])
    keys = rem["point"].astype(np.int64) * nodes + pipe.node_offset[rem["tree"]] + rem["node"]
    return np.isin(point.astype(np.int64) * nodes + gid, keys[rem["from_block"]])


def final_cuts(pipe: Pipeline, cuts: Cuts) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per gather point: (global node ids of its non-leaf clusters, sorted by their range,
    and the VPLs of its leaves: those below none of them). Asserts they do not overlap."""
    order, lo, hi = pipe.leaf_ranges
    k = len(order)
    rem = cuts.counters["remaining"]
    gid = pipe.node_offset[rem["tree"]] + rem["node"]
    by_point = np.argsort(rem["point"], kind="stable")
    split = np.searchsorted(rem["point"][by_point], np.arange(len(pipe.points) + 1))
    out = []
    for p in range(len(pipe.points)):
        nodes = gid[by_point[split[p]:split[p + 1]]]
        nodes = nodes[np.argsort(lo[nodes], kind="stable")]
        assert np.all(hi[nodes][:-1] <= lo[nodes][1:]), f"point {p}: the clusters of its cut overlap"
        covered = np.zeros(k + 1, np.int64)
        np.add.at(covered, lo[nodes], 1)
        np.add.at(covered, hi[nodes], -1)
        out.append((nodes, order[np.cumsum(covered[:k]) == 0]))
    return out


def check_cuts(pipe: Pipeline, cuts: Cuts) -> dict:
    """Asserts the invariants of the module docstring for every gather point; returns how
    many clusters were checked and how close the tightest came to its threshold."""
    n = len(pipe.points)
    s = cuts.settings
    radiance, pp = cuts.radiance, cuts.per_point
    tree_of = np.repeat(np.arange(len(pipe.trees)), [len(t) for t in pipe.trees])
    rep = np.concatenate([t.rep for t in pipe.trees])
    intensity = np.concatenate([t.intensity for t in pipe.trees]).astype(np.float64)
    cuts_of = final_cuts(pipe, cuts)
    sizes = np.array([len(nodes) + len(leaves) for nodes, leaves in cuts_of])
    bad = np.flatnonzero(sizes != pp["cut_size"])
    assert not len(bad), f"point {bad[0]}: its cut holds {sizes[bad[0]]} clusters, cut_size says {pp['cut_size'][bad[0]]}"

    # Per non-leaf cluster left (k of them): its point, node, true contribution, estimate, U*.
    point = np.repeat(np.arange(n), [len(nodes) for nodes, _ in cuts_of])
    gid = np.concatenate([nodes for nodes, _ in cuts_of] + [np.zeros(0, np.int64)])
    true, u_star = np.zeros((len(gid), 3)), np.zeros((len(gid), 3))
    leaf_sum = np.zeros((n, 3))
    order, lo, hi = pipe.leaf_ranges
    begin = 0
    for p, (nodes, leaves) in enumerate(cuts_of):
        leaf_sum[p] = pipe.contribution[p, leaves].sum(axis=0)
        if len(nodes):
            here = slice(begin, begin + len(nodes))
            # Sums and maxima over each cluster's range: reduceat over [lo0, hi0, lo1, hi1, ...]
            # (the ranges are sorted and disjoint), every other result; a sentinel row ends the
            # last. (Not differences of a cumulative sum: pixels span 30 orders of magnitude.)
            edges = np.stack([lo[nodes], hi[nodes]], axis=1).reshape(-1)
            c = np.concatenate([pipe.contribution[p, order], np.zeros((1, 3))])
            true[here] = np.add.reduceat(c, edges, axis=0)[::2]
            mg = np.concatenate([pipe.mg[p, order], np.zeros((1, 3))])
            u_star[here] = intensity[nodes] * np.maximum.reduceat(mg, edges, axis=0)[::2]
            begin += len(nodes)
    r = rep[gid]
    est = pipe.mg[point, r] * pipe.visible[point, r][:, None] * intensity[gid]
    u = _twin_upper(pipe, point, gid, tree_of, intensity)

    def per_point(values):  # (k, 3) summed per point -> (n, 3)
        out = np.zeros((n, 3))
        np.add.at(out, point, values)
        return out

    np.testing.assert_allclose(radiance, leaf_sum + per_point(est), rtol=RELATIVE_SLACK, atol=1e-30,
                               err_msg="the radiance is not the sum of its cut's estimates")
    # The float32 evaluation of (n·h)^e carries a relative error ~e·ulp (test_core.py).
    glossy = pipe.materials["specular"].max(axis=1) > 0
    e = np.where(glossy, pipe.materials["exponent"], 0.0)[pipe.points.material].astype(np.float64)
    rel = RELATIVE_SLACK + 16 * EPS32 * e  # (n,)
    slack = rel[point, None] * np.maximum(u, np.abs(true)) + 1e-30
    low = np.flatnonzero(np.any((true > u + slack) | (est > u + slack), axis=1))
    assert not len(low), f"point {point[low[0]]}: a twin bound {u[low[0]]} is below the truth {true[low[0]]}"

    # The criterion: every cluster left on an uncapped cut has error <= T(L_p), under U* (no
    # bound can be below it) and under the per-point bound twins, except a cluster a point of
    # Coherent Lightcuts still reads from its block (its bound there is the block's, which no
    # twin recomputes; it may be below the point's own, which is then not what decided).
    threshold = s.error * np.maximum(0.0, _lum(radiance)) + s.floor
    open_ = pp["cut_size"][point] < s.max_cut
    limit = threshold[point] * (1 + rel[point]) + 1e-30
    y_est = _lum(est)
    e_star = np.maximum(y_est, _lum(u_star) - y_est)
    e_twin = np.maximum(y_est, _lum(u) - y_est)
    own = ~_from_block(pipe, cuts, point, gid)
    assert cuts.coherent or own.all(), "a Lightcuts cut holds a cluster read from a block"
    # A point max_cut stopped reports its own bounds (as a Lightcuts point does), not its block's.
    capped = pp["cut_size"] >= s.max_cut
    read = np.flatnonzero(capped[point] & ~own)
    assert not len(read), (f"{len(read)} clusters of capped cuts are read from a block, e.g. at point "
                           f"{point[read[0]]}: its maps hold the block's bounds, not its own")
    for name, e, which in (("error", e_star, open_), ("per-point twin error", e_twin, open_ & own)):
        over = np.flatnonzero(which & (e > limit))
        assert not len(over), (f"{len(over)} clusters left on cuts exceed T, e.g. at point {point[over[0]]}: "
                               f"{name} {e[over[0]]:.6g} > T = {threshold[point[over[0]]]:.6g}")
    # The map's contract: the largest error left is within T wherever the cut was not capped.
    over = np.flatnonzero(~capped & (pp["largest_error"] > threshold * (1 + rel) + 1e-30))
    assert not len(over), (f"{len(over)} uncapped points report a largest_error above T, e.g. point {over[0]}: "
                           f"{pp['largest_error'][over[0]]:.6g} > {threshold[over[0]]:.6g}")
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(open_ & (threshold[point] > 0), e_star / threshold[point], 0.0)

    # The pixel against brute force, and the reported error bound against both.
    bound = per_point(np.maximum(est, u - est))
    diff = np.abs(radiance - pipe.brute)
    far = np.flatnonzero(np.any(diff > bound * (1 + rel[:, None]) + RELATIVE_SLACK * pipe.brute + 1e-30, axis=1))
    assert not len(far), f"point {far[0]}: |L - L_brute| = {diff[far[0]]} exceeds the error bound {bound[far[0]]}"
    lower = np.maximum(per_point(np.maximum(est, u_star - est)), diff - RELATIVE_SLACK * pipe.brute)
    under = np.flatnonzero(np.any(pp["error_bound"] < lower * (1 - RELATIVE_SLACK) - 1e-30, axis=1))
    assert not len(under), (f"point {under[0]}: the reported error_bound {pp['error_bound'][under[0]]} is below "
                            f"the true error or the least possible bound {lower[under[0]]}")
    least = np.zeros(n)  # the largest error left under U*, which no bound can be below
    np.maximum.at(least, point, e_star)
    under = np.flatnonzero(pp["largest_error"] < least * (1 - RELATIVE_SLACK) - 1e-30)
    assert not len(under), (f"point {under[0]}: the reported largest_error {pp['largest_error'][under[0]]:.6g} is "
                            f"below the least possible bound of a cluster left, {least[under[0]]:.6g}")
    np.testing.assert_allclose(pp["threshold"], threshold, rtol=1e-5, atol=1e-30,
                               err_msg="the threshold map is not a·Y(L) + f·L_a")
    # Lightcuts' bounds are the per-point ones, and those of Coherent Lightcuts' capped points:
    # their maps are the twins' (which agree with the core's float32 bounds to ~1e-6, or ~e·ulp
    # for glossy points).
    twins = capped if cuts.coherent else np.ones(n, bool)
    if twins.any():
        tol = 10 * rel
        off = (~(np.abs(pp["error_bound"] - bound) <= tol[:, None] * bound + 1e-30) & np.isfinite(bound)
               & twins[:, None])
        assert not off.any(), (f"{int(off.any(axis=1).sum())} points: the error_bound map is not the sum of "
                               f"max(L̂, U − L̂) over the cut, e.g. {pp['error_bound'][off][0]:.6g} against "
                               f"{bound[off][0]:.6g}")
        largest = np.zeros(n)
        np.maximum.at(largest, point, e_twin)
        off = ~(np.abs(pp["largest_error"] - largest) <= tol * largest + 1e-30) & np.isfinite(largest) & twins
        assert not off.any(), (f"{int(off.sum())} points: the largest_error map is not the largest cluster "
                               f"error left, e.g. {pp['largest_error'][off][0]:.6g} against {largest[off][0]:.6g}")
    return {"points": n, "clusters": len(gid), "worst_error_over_threshold": float(ratio.max(initial=0.0))}


def _twin_upper(pipe: Pipeline, point, gid, tree_of, intensity) -> np.ndarray:
    """U = M_ub·G_ub·I_C (k, 3) of the clusters ``gid`` at points ``point``: bounds.py."""
    if len(gid) == 0:
        return np.zeros((0, 3))
    trees = pipe.trees
    t = tree_of[gid]
    local = gid - pipe.node_offset[t]
    kind = np.array([trees[i].kind for i in t], np.uint8)
    stack = lambda name: np.stack([getattr(trees[i], name)[j] for i, j in zip(t, local)])  # noqa: E731
    lo, hi, axis, cos = stack("box_min"), stack("box_max"), stack("cone_axis"), stack("cone_cos")
    pts, m = pipe.points, pipe.materials
    mat = pts.material[point]
    g_ub = bounds.geometric_bound(kind, lo, hi, axis, cos, pts.position[point], pipe.min_distance**2)
    m_ub = bounds.material_bound(m["diffuse"][mat], m["specular"][mat], m["exponent"][mat], pts.normal[point],
                                 pts.wo[point], kind, lo, hi, pts.position[point], tolerances.MIN_COS_VIEW)
    with np.errstate(invalid="ignore"):
        return np.where((m_ub == 0) | (intensity[gid] == 0), 0.0, m_ub * g_ub[:, None] * intensity[gid])


def twin_terms(points, materials: dict, vpls: VPLSet, trees: list, point, tree, node) -> tuple[np.ndarray, np.ndarray]:
    """(U, L̂) (k, 3) float64 of clusters (tree, node) (k,) at ``points[point]`` by the NumPy
    twins: U = M_ub·G_ub·I (no distance clamp), L̂ = the representative's M·G·I, unoccluded."""
    from coherent_lightcuts.reference import unoccluded_contributions

    if len(tree) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    kind = np.array([trees[k].kind for k in tree], np.uint8)
    field = {name: np.stack([getattr(trees[k], name)[j] for k, j in zip(tree, node)])
             for name in ("box_min", "box_max", "cone_axis", "cone_cos", "intensity", "rep")}
    x, mat = points.position[point], points.material[point]
    g_ub = bounds.geometric_bound(kind, field["box_min"], field["box_max"], field["cone_axis"], field["cone_cos"],
                                  x, 0.0)
    m_ub = bounds.material_bound(materials["diffuse"][mat], materials["specular"][mat], materials["exponent"][mat],
                                 points.normal[point], points.wo[point], kind, field["box_min"], field["box_max"], x,
                                 tolerances.MIN_COS_VIEW)
    intensity = field["intensity"].astype(np.float64)
    with np.errstate(invalid="ignore"):
        upper = np.where((m_ub == 0) | (intensity == 0), 0.0, m_ub * g_ub[:, None] * intensity)
    rep = field["rep"]
    estimate = np.zeros((len(point), 3))
    for q in np.unique(point):  # one twin call per point, over the representatives of its clusters
        here = np.flatnonzero(point == q)
        light = VPLSet(vpls.kind[rep[here]], vpls.position[rep[here]], vpls.normal[rep[here]],
                       np.ones((len(here), 3), np.float32))
        estimate[here] = unoccluded_contributions(points.subset([q]), materials, light)[0]
    return upper, estimate * intensity


# ----------------------------------------------------------------------------- refinements
def tree_arrays(pipe: Pipeline) -> dict:
    """Global node arrays of all trees: left, right (global ids, −1 at leaves), parent (−1 at
    roots), rep (VPL), intensity (float32), and the global ids of the roots."""
    left, right, parent, rep, intensity, roots = [], [], [], [], [], []
    for t, o in zip(pipe.trees, pipe.node_offset):
        inner = t.left >= 0
        left.append(np.where(inner, t.left + o, -1)), right.append(np.where(inner, t.right + o, -1))
        up = np.full(len(t), -1, np.int64)
        up[t.left[inner]], up[t.right[inner]] = np.flatnonzero(inner) + o, np.flatnonzero(inner) + o
        parent.append(up), rep.append(t.rep), intensity.append(t.intensity), roots.append(o + t.root)
    return {"left": np.concatenate(left), "right": np.concatenate(right), "parent": np.concatenate(parent),
            "rep": np.concatenate(rep), "intensity": np.concatenate(intensity), "roots": np.array(roots)}


def refined_sets(pipe: Pipeline, cuts: Cuts) -> np.ndarray:
    """(n, nodes) bool: the clusters each point's cut refined, from its final cut alone — the
    inner nodes whose VPLs span more than one cluster of the cut (the strict ancestors of
    the cut)."""
    order, lo, hi = pipe.leaf_ranges
    arrays = tree_arrays(pipe)
    inner = arrays["left"] >= 0
    out = np.zeros((len(pipe.points), len(lo)), bool)
    for p, (nodes, _) in enumerate(final_cuts(pipe, cuts)):
        segment = np.arange(len(order))  # the cut cluster of each VPL position: leaves their own
        for a, b in zip(lo[nodes], hi[nodes]):
            segment[a:b] = a
        out[p] = inner & (segment[lo] != segment[hi - 1])
    assert np.array_equal(out.sum(axis=1), cuts.per_point["cut_size"] - len(pipe.trees)), \
        "a cut does not grow by one cluster a refinement"
    return out


def shadow_rays_per_point(pipe: Pipeline, cuts: Cuts) -> np.ndarray:
    """(n,) the shadow rays each point's cut needed, from its final cut alone: one for each
    cluster that was ever on it (the roots, the children of every refined cluster) whose
    estimate can be non-zero (max over RGB of M·G·I > 0, in float32 as the core), except a
    child that shares its parent's representative (it reuses the parent's ray)."""
    arrays = tree_arrays(pipe)
    refined = refined_sets(pipe, cuts)
    rays = np.zeros(len(pipe.points), np.int64)
    for p in range(len(pipe.points)):
        inner = np.flatnonzero(refined[p])
        children = np.concatenate([arrays["left"][inner], arrays["right"][inner]])
        children = children[arrays["rep"][children] != arrays["rep"][arrays["parent"][children]]]
        ever = np.concatenate([arrays["roots"], children])
        value = pipe.mg[p, arrays["rep"][ever]] * arrays["intensity"][ever]  # float32 products
        rays[p] = int(np.sum(value.max(axis=1) > 0))
    return rays
