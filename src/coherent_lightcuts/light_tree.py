"""Light trees: binary cluster hierarchies over the VPLs of one kind, as flat node arrays.

Lightcuts (Walter et al. 2005, §3) clusters the VPLs bottom-up by the size metric of a
merged cluster C,

    size(C) = I_C · (α_C² + c² · (1 − cos β_C)²),

with I_C the luminance of the summed intensity, α_C the diagonal of the bounding box of
the positions (directional VPLs: of their unit directions), β_C the half-angle of the cone
bounding the normals (0 for omni and directional VPLs) and c a scene-scale constant.

Two builds:

* :func:`build_tree` (used by the renderer) is vectorised *locally-ordered* clustering
  (Walter et al. 2008, "Fast agglomerative clustering for rendering"): each round, every
  active cluster finds its best partner among its candidate pairs and all mutually best
  pairs merge at once. Since merging never makes a pair cheaper (I, the box and the cone
  only grow), this gives the greedy tree whenever the true best partner of each cluster
  is among its candidates. The candidates are the edges of a k-nearest-neighbour graph
  (cKDTree over box centres, plus the scaled cone axis for oriented VPLs, as Ou/Pellacini
  do); between k-d tree queries the graph is contracted along the merges (a parent
  inherits its children's edges), and it is queried again each time the number of
  clusters has halved, or when a cluster is left without candidates.
* :func:`exact_greedy_tree` repeatedly merges the globally cheapest pair: the O(k²)
  reference that the fast build is measured against (small sets only).

Ties: pairs are compared by a strict total order, the cost quantised to 31 mantissa bits
(a relative 5e-10, far below the rounding of the cost itself) and then a hash of the two
node ids. Without it, sets of equal costs (coincident or black VPLs) would merge one pair
per round; with it, about half of them merge in each round.

Node layout (what the C++ core reads): leaves first, in the order of the given VPL
indices, internal nodes in creation order, so each child has a smaller index than its
parent and the root is the last node.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from . import color, tolerances
from .vpl import DIRECTIONAL, KIND_NAMES, OMNI, ORIENTED, Float32Overflow, VPLSet

#: The k of the k-nearest-neighbour candidate graph. Its edges are used in both
#: directions, so a cluster has at least this many candidates. (k = 2..8 all gave mean
#: cut sizes within 5% of the greedy build in benchmarks/tree_build.py; 8 within ~1%.)
NEIGHBOURS = 8

#: Weight of the cone axis in the oriented k-d tree, times c: two clusters with opposite
#: normals are as far apart as clusters 0.5·c apart. c·(1 − cos β)² equals c² at β = π
#: (axes antiparallel), i.e. a distance of c; 0.5·c is a middle ground between that and
#: the small-angle regime, where the cone term is negligible.
AXIS_WEIGHT = 0.5

#: The candidate graph is rebuilt by a new k-d tree query when the number of active
#: clusters has fallen to this fraction of its value at the last query; in between it is
#: contracted along the merges.
REQUERY_FRACTION = 0.5

#: Jitter added to the k-d tree coordinates, relative to their extent: it spreads
#: coincident clusters apart (so their candidate graph is not a star) and is far below
#: any distance that separates distinct VPLs. It only picks candidates, never costs.
JITTER = 1e-6

#: Largest set exact_greedy_tree accepts (its memory and time grow as k²).
GREEDY_MAX = 4000

_INDEX_DTYPE = np.int64
_KEY_MANTISSA_DROP = 21  # bits of the float64 cost replaced by the tie-break hash
_KEY_HASH_MASK = np.int64((1 << _KEY_MANTISSA_DROP) - 1)
_PARALLEL_QUERY = 1 << 14  # smaller k-d tree queries run on one thread (threads cost ~0.5 ms)
_EDGE_CHUNK = 1 << 19  # candidate pairs costed at once (bounds temporaries to ~100 MB)


@dataclass(frozen=True)
class LightTree:
    """One binary light tree over the VPLs of one kind. m = 2k − 1 nodes for k VPLs.

    Nodes 0..k−1 are the leaves, in the order of the VPL indices given to the build (leaf
    i is VPL ``vpl_index[i]``); internal nodes follow in creation order, so both children of
    a node have smaller indices; the root is node m − 1 (for k = 1 the root is leaf 0).

    kind : OMNI / ORIENTED / DIRECTIONAL
    left, right : (m,) int32, child node indices, −1 at leaves
    rep : (m,) int32, global index into the VPLSet of the node's representative VPL (a
        leaf's own VPL; one of the VPLs below an internal node)
    intensity : (m, 3) float32, summed intensity of the VPLs below, W/sr or W/m², RGB
    box_min, box_max : (m, 3) float32, bounding box of the positions below (metres), or of
        the unit directions toward the light (directional); rounded outward to float32
    cone_axis : (m, 3) float32, unit axis of the cone of normals (oriented), zeros otherwise
    cone_cos : (m,) float32, cos of the cone half-angle (oriented: 1 at leaves, rounded
        down, so the cone contains every normal below); −1 for omni and directional
    """

    kind: int
    left: np.ndarray
    right: np.ndarray
    rep: np.ndarray
    intensity: np.ndarray
    box_min: np.ndarray
    box_max: np.ndarray
    cone_axis: np.ndarray
    cone_cos: np.ndarray

    def __post_init__(self):
        m = len(self.left)
        if m < 1 or m % 2 != 1:
            raise ValueError(f"LightTree: expected an odd number of nodes (2k - 1), got {m}")
        spec = {"left": (np.int32, (m,)), "right": (np.int32, (m,)), "rep": (np.int32, (m,)),
                "intensity": (np.float32, (m, 3)), "box_min": (np.float32, (m, 3)),
                "box_max": (np.float32, (m, 3)), "cone_axis": (np.float32, (m, 3)),
                "cone_cos": (np.float32, (m,))}
        for name, (dtype, shape) in spec.items():
            a = getattr(self, name)
            if not isinstance(a, np.ndarray) or a.dtype != dtype or a.shape != shape or not a.flags.c_contiguous:
                got = f"{a.dtype} {a.shape}" if isinstance(a, np.ndarray) else type(a).__name__
                raise ValueError(f"LightTree.{name}: expected C-contiguous {np.dtype(dtype)} {shape}, got {got}")
        if self.kind not in KIND_NAMES:
            raise ValueError(f"LightTree.kind: expected one of {sorted(KIND_NAMES)}, got {self.kind!r}")
        self._check_layout()

    def _check_layout(self) -> None:
        """The node layout the core relies on (it checks the same): leaves first, both children
        of a node before it, one parent for every node but the root, and the representative of
        an internal node one of its children's (so a leaf below it)."""
        m, k = len(self.left), self.leaf_count
        node = np.arange(m)
        leaf = node < k
        if not (np.all(self.left[leaf] == -1) and np.all(self.right[leaf] == -1)):
            bad = int(np.argmax((self.left[leaf] != -1) | (self.right[leaf] != -1)))
            raise ValueError(f"LightTree: node {bad} must be a leaf (left = right = -1): the {k} leaves come first")
        inner = node[~leaf]
        left, right = self.left[inner], self.right[inner]
        bad = ~((left >= 0) & (left < inner) & (right >= 0) & (right < inner))
        if bad.any():
            raise ValueError(f"LightTree: node {int(inner[np.argmax(bad)])} has invalid children "
                             "(internal nodes have two children of smaller index)")
        parents = np.bincount(np.concatenate([left, right]), minlength=m)
        if parents[-1] or np.any(parents[:-1] != 1):
            bad = int(np.argmax(parents[:-1] != 1)) if np.any(parents[:-1] != 1) else m - 1
            raise ValueError(f"LightTree: node {bad} has {parents[bad]} parents (every node but the root, the last, "
                             "has exactly one)")
        if np.any(self.rep < 0):
            raise ValueError(f"LightTree: node {int(np.argmax(self.rep < 0))} has a negative representative")
        bad = (self.rep[inner] != self.rep[left]) & (self.rep[inner] != self.rep[right])
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(f"LightTree: node {int(inner[i])} has representative {int(self.rep[inner[i]])}, "
                             f"neither child's ({int(self.rep[left[i]])}, {int(self.rep[right[i]])})")
        both = self.rep[left] == self.rep[right]  # one VPL in two leaves: the cuts take one child by it
        if both.any():
            i = int(np.argmax(both))
            raise ValueError(f"LightTree: node {int(inner[i])}: both children have representative "
                             f"{int(self.rep[left[i]])} (a VPL in two leaves)")

    def __len__(self) -> int:
        return len(self.left)

    @property
    def root(self) -> int:
        return len(self.left) - 1

    @property
    def leaf_count(self) -> int:
        return (len(self.left) + 1) // 2

    @property
    def vpl_index(self) -> np.ndarray:
        """(k,) int32: the VPL of each leaf (global index into the VPLSet)."""
        return self.rep[: self.leaf_count]

    def as_core(self) -> dict[str, np.ndarray]:
        return {"left": self.left, "right": self.right, "rep": self.rep, "intensity": self.intensity,
                "box_min": self.box_min, "box_max": self.box_max, "cone_axis": self.cone_axis,
                "cone_cos": self.cone_cos}


# ----------------------------------------------------------------------------- public builds
def build_light_trees(vpls: VPLSet, seed: int = 0, c: float | None = None) -> list[LightTree]:
    """One tree per VPL kind present, in kind order (omni, oriented, directional).

    c : scene-scale constant of the size metric, metres (default: the diagonal of the
        bounding box of the oriented VPL positions; irrelevant for omni and directional
        trees, whose cone term is 0)
    seed : seeds the representative choice; the tree structure does not depend on it.
    """
    _check_vpls(vpls)
    if c is None:
        c = default_scale(vpls, np.flatnonzero(vpls.kind == ORIENTED))
    trees = []
    for kind in (OMNI, ORIENTED, DIRECTIONAL):
        index = np.flatnonzero(vpls.kind == kind)
        if len(index):
            trees.append(build_tree(vpls, index, seed=seed, c=c))
    return trees


def build_tree(vpls: VPLSet, index, seed: int = 0, c: float | None = None,
               neighbours: int = NEIGHBOURS, requery: float = REQUERY_FRACTION) -> LightTree:
    """Light tree over ``vpls[index]`` (all of one kind) by locally-ordered clustering.

    index : (k,) integers, distinct indices into ``vpls``, k >= 1; leaf i is VPL index[i]
    c : scale constant of the cone term, metres (default :func:`default_scale` of these VPLs)
    neighbours : nearest neighbours per cluster in the candidate graph
    requery : rebuild the candidate graph when the active clusters have shrunk to this
        fraction of their number at the last rebuild (1: every round)
    Deterministic for a given seed. Each round merges at least one pair (the cheapest
    candidate pair is mutually best), so at most k − 1 rounds are needed; in practice a
    fraction of the clusters merges every round and there are O(log k) rounds.

    Candidate pairs are the edges of a k-nearest-neighbour graph over the active clusters;
    between rebuilds it is contracted along the merges (a parent inherits its children's
    edges), which keeps every cluster's neighbourhood without a new k-d tree query.
    """
    _check_vpls(vpls)
    index = _check_index(vpls, index)
    if not (isinstance(neighbours, (int, np.integer)) and not isinstance(neighbours, bool) and neighbours >= 1):
        raise ValueError(f"neighbours must be an integer >= 1, got {neighbours!r}")
    if not (0 <= requery <= 1):
        raise ValueError(f"requery must lie in [0, 1], got {requery!r}")
    k = len(index)
    m = 2 * k - 1
    clusters = _Clusters(vpls, index, c)
    rng = np.random.default_rng(seed)
    active = np.arange(k, dtype=_INDEX_DTYPE)  # node ids, ascending
    merged = np.zeros(m, bool)
    up = np.arange(m, dtype=_INDEX_DTYPE)  # a node's parent once it has merged
    u = v = None
    queried_at = k
    for _ in range(k):
        if len(active) == 1:
            break
        if u is None or len(active) <= requery * queried_at or not _covers(u, v, active, m):
            u, v = _knn_edges(clusters, active, int(neighbours), m)
            queried_at = len(active)
        a, b = _mutual_pairs(clusters, u, v, m)
        new = clusters.merge(a, b, rng)
        merged[a] = merged[b] = True
        up[a] = up[b] = new
        active = np.concatenate([active[~merged[active]], new])
        u, v = _unique_edges(up[u], up[v], m)
    if len(active) != 1:  # unreachable: every round merges at least one pair
        raise RuntimeError(f"light tree build did not converge: {len(active)} clusters left after {k} rounds")
    return clusters.finish()


def exact_greedy_tree(vpls: VPLSet, index, seed: int = 0, c: float | None = None) -> LightTree:
    """Reference build: repeatedly merge the globally cheapest pair.

    Each cluster keeps its best partner; after a merge only the clusters whose partner
    was merged rescan (O(k) each), so it takes about O(k²) time and O(k) memory. Same cost,
    tie-break and representative rule as :func:`build_tree`; only for k <= GREEDY_MAX,
    for tests and the quality benchmark."""
    _check_vpls(vpls)
    index = _check_index(vpls, index)
    k = len(index)
    if k > GREEDY_MAX:
        raise ValueError(f"exact_greedy_tree: at most {GREEDY_MAX} VPLs, got {k}")
    clusters = _Clusters(vpls, index, c)
    rng = np.random.default_rng(seed)
    slot_node = np.arange(k, dtype=_INDEX_DTYPE)  # node held by each slot; slots die on merge
    alive = np.ones(k, bool)
    no_key = np.iinfo(np.int64).max
    best_key = np.full(k, no_key, np.int64)
    best_slot = np.full(k, -1, _INDEX_DTYPE)

    def row(s: int) -> np.ndarray:
        """Keys of slot s against every slot (no_key for itself and dead slots)."""
        others = np.flatnonzero(alive)
        others = others[others != s]
        keys = np.full(k, no_key, np.int64)
        if len(others):
            cost = clusters.cost(clusters.take(slot_node[s]), clusters.take(slot_node[others]))
            keys[others] = _keys(cost, np.full(len(others), slot_node[s]), slot_node[others])
        return keys

    def refresh(s: int) -> None:
        keys = row(s)
        j = int(np.argmin(keys))
        best_key[s], best_slot[s] = keys[j], j

    for s in range(k):
        refresh(s)
    for _ in range(k - 1):
        s = int(np.argmin(np.where(alive, best_key, no_key)))
        t = int(best_slot[s])
        s, t = min(s, t), max(s, t)
        pair = np.sort(slot_node[[s, t]])
        new = clusters.merge(pair[:1], pair[1:], rng)
        slot_node[s] = new[0]
        alive[t] = False
        best_key[t] = no_key
        keys = row(s)
        j = int(np.argmin(keys))
        best_key[s], best_slot[s] = keys[j], j
        # Rows that pointed at a merged slot lose their partner: recompute them. The others
        # keep their best (merging never makes a pair cheaper) unless the new one is better.
        stale = np.flatnonzero(alive & ((best_slot == s) | (best_slot == t)))
        for r in stale[stale != s]:
            refresh(int(r))
        better = alive & (keys < best_key)
        best_key[better] = keys[better]
        best_slot[better] = s
    return clusters.finish()


def default_scale(vpls: VPLSet, index) -> float:
    """Diagonal of the bounding box of ``vpls.position[index]``, metres; 1 if that is 0 or
    the set is empty (then every cluster has α = 0 and any c > 0 orders merges alike)."""
    p = vpls.position[np.asarray(index, dtype=_INDEX_DTYPE)].astype(np.float64)
    if len(p) == 0:
        return 1.0
    diag = float(np.linalg.norm(p.max(axis=0) - p.min(axis=0)))
    return diag if diag > 0 else 1.0


# ----------------------------------------------------------------------------- validation
def _check_vpls(vpls) -> None:
    if not isinstance(vpls, VPLSet):
        raise TypeError(f"vpls: expected a VPLSet, got {type(vpls).__name__}")
    unknown = ~np.isin(vpls.kind, list(KIND_NAMES))  # no tree would hold them: their light lost
    if unknown.any():
        i = int(np.argmax(unknown))
        raise ValueError(f"vpls.kind: {int(unknown.sum())} VPLs of no known kind (first: VPL {i}, kind "
                         f"{int(vpls.kind[i])}; kinds are {', '.join(f'{k} {n}' for k, n in KIND_NAMES.items())})")
    for name in ("position", "intensity"):
        a = getattr(vpls, name)
        bad = ~np.isfinite(a).all(axis=1)
        if bad.any():
            raise ValueError(f"vpls.{name}: {int(bad.sum())} rows are not finite (first: VPL {int(np.argmax(bad))})")
    neg = (vpls.intensity < 0).any(axis=1)
    if neg.any():
        raise ValueError(f"vpls.intensity: {int(neg.sum())} VPLs have a negative channel "
                         f"(first: VPL {int(np.argmax(neg))}); intensities must be >= 0")
    check_summed_intensity(vpls)


def check_summed_intensity(vpls: VPLSet) -> None:
    """A cluster's intensity is its VPLs' sum, stored as float32: Float32Overflow where a
    tree's root would overflow (a light may fit float32 alone, not with the others)."""
    for kind, name in KIND_NAMES.items():
        total = vpls.intensity[vpls.kind == kind].astype(np.float64).sum(axis=0)
        if np.any(total > tolerances.FLOAT32_MAX):
            raise Float32Overflow(f"vpls.intensity: the {name} VPLs' summed intensity reaches {total.max():.7g}, "
                                  f"beyond float32's {tolerances.FLOAT32_MAX:.7g}, which the light tree's clusters "
                                  f"store: scale the lights down (their units)")


def _check_index(vpls: VPLSet, index) -> np.ndarray:
    index = np.asarray(index)
    if index.ndim != 1 or not (np.issubdtype(index.dtype, np.integer) or index.size == 0):
        raise ValueError(f"index: expected a 1-D integer array, got {index.dtype} {index.shape}")
    index = index.astype(_INDEX_DTYPE)
    n = len(vpls)
    if len(index) == 0:
        raise ValueError("index: a light tree needs at least one VPL, got none")
    if len(index) > (np.iinfo(np.int32).max + 1) // 2:
        raise ValueError(f"index: at most 2^30 VPLs per tree (int32 node ids), got {len(index)}")
    if index.min() < 0 or index.max() >= n:
        raise ValueError(f"index: values must lie in [0, {n}), got [{index.min()}, {index.max()}]")
    if np.bincount(index, minlength=n).max() > 1:
        raise ValueError("index: contains repeated VPLs; each VPL must appear in exactly one leaf")
    kinds = np.unique(vpls.kind[index])
    if len(kinds) != 1:
        raise ValueError(f"index: VPLs of one kind expected, got kinds {[KIND_NAMES.get(int(k), int(k)) for k in kinds]}")
    if kinds[0] == ORIENTED:
        length = np.linalg.norm(vpls.normal[index].astype(np.float64), axis=1)
        bad = ~(length > tolerances.ZERO_LENGTH)
        if bad.any():
            raise ValueError(f"vpls.normal: {int(bad.sum())} oriented VPLs have a zero or non-finite normal "
                             f"(first: VPL {int(index[np.argmax(bad)])})")
    return index


# ----------------------------------------------------------------------------- clusters
class _State:
    """What the size metric reads of some clusters, packed in one (..., 7 or 11) float64
    array: box min, box max, luminance, and (oriented) cone axis and half-angle."""

    __slots__ = ("data",)

    def __init__(self, data: np.ndarray):
        self.data = data

    bmin = property(lambda self: self.data[..., 0:3])
    bmax = property(lambda self: self.data[..., 3:6])
    lum = property(lambda self: self.data[..., 6])
    axis = property(lambda self: self.data[..., 7:10])
    theta = property(lambda self: self.data[..., 10])


class _Clusters:
    """Per-node float64 state of a build (all m = 2k − 1 nodes allocated up front)."""

    def __init__(self, vpls: VPLSet, index: np.ndarray, c: float | None):
        k = len(index)
        m = 2 * k - 1
        self.kind = int(vpls.kind[index[0]])
        self.oriented = self.kind == ORIENTED
        self.index = index
        if c is None:
            c = default_scale(vpls, index)
        if not (np.isfinite(c) and c >= 0):
            raise ValueError(f"c: expected a finite scale >= 0 (metres), got {c!r}")
        self.c2 = float(c) ** 2
        self.axis_weight = AXIS_WEIGHT * float(c)
        self.count = k  # nodes created so far
        self.bmin = np.empty((m, 3))
        self.bmax = np.empty((m, 3))
        self.intensity = np.empty((m, 3))
        self.lum = np.empty(m)
        self.rep = np.empty(m, _INDEX_DTYPE)  # leaf id of the representative
        self.left = np.full(m, -1, _INDEX_DTYPE)
        self.right = np.full(m, -1, _INDEX_DTYPE)
        p = vpls.position[index].astype(np.float64)
        self.bmin[:k] = p
        self.bmax[:k] = p
        self.intensity[:k] = vpls.intensity[index]
        self.lum[:k] = color.luminance(self.intensity[:k])
        self.rep[:k] = np.arange(k)
        if self.oriented:
            self.axis = np.empty((m, 3))
            self.theta = np.empty(m)  # cone half-angle, radians in [0, π]
            nrm = vpls.normal[index].astype(np.float64)
            self.axis[:k] = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
            self.theta[:k] = 0.0

    def features(self, nodes: np.ndarray) -> np.ndarray:
        """k-d tree coordinates: box centre, plus the weighted cone axis (oriented). The
        centre gets a deterministic jitter of JITTER times the extent (see _jitter)."""
        feat = 0.5 * (self.bmin[nodes] + self.bmax[nodes])
        if self.oriented:
            feat = np.concatenate([feat, self.axis_weight * self.axis[nodes]], axis=1)
        extent = float(np.linalg.norm(feat.max(axis=0) - feat.min(axis=0)))
        feat[:, :3] += _jitter(nodes, 3) * (JITTER * (extent if extent > 0 else 1.0))
        return feat

    def take(self, nodes: np.ndarray) -> _State:
        """The state of ``nodes`` that the size metric reads."""
        data = np.empty(np.shape(nodes) + (11 if self.oriented else 7,))
        data[..., 0:3] = self.bmin[nodes]
        data[..., 3:6] = self.bmax[nodes]
        data[..., 6] = self.lum[nodes]
        if self.oriented:
            data[..., 7:10] = self.axis[nodes]
            data[..., 10] = self.theta[nodes]
        return _State(data)

    def cost(self, p: _State, q: _State) -> np.ndarray:
        """Size metric of merging p with q (float64; broadcasts; exactly symmetric in p, q,
        so a pair seen from either side gets the same key)."""
        ext = np.maximum(p.bmax, q.bmax) - np.minimum(p.bmin, q.bmin)
        size = np.einsum("...j,...j->...", ext, ext)
        if self.oriented:
            diff = p.axis - q.axis
            chord = np.sqrt(np.einsum("...j,...j->...", diff, diff))
            d = 2.0 * np.arcsin(np.minimum(0.5 * chord, 1.0))  # angle between the axes
            theta = np.maximum(np.maximum(p.theta, q.theta), np.minimum(0.5 * (p.theta + q.theta) + 0.5 * d, np.pi))
            size += self.c2 * (1.0 - np.cos(theta)) ** 2
        return (p.lum + q.lum) * size + 0.0  # + 0.0 turns −0 into 0

    def merge(self, a: np.ndarray, b: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Create one parent per pair, left a[i], right b[i]; return their node ids."""
        p = len(a)
        new = np.arange(self.count, self.count + p, dtype=_INDEX_DTYPE)
        self.count += p
        self.left[new], self.right[new] = a, b
        self.bmin[new] = np.minimum(self.bmin[a], self.bmin[b])
        self.bmax[new] = np.maximum(self.bmax[a], self.bmax[b])
        self.intensity[new] = self.intensity[a] + self.intensity[b]
        self.lum[new] = color.luminance(self.intensity[new])
        if self.oriented:
            self.axis[new], self.theta[new] = _merge_cones(self.axis[a], self.theta[a], self.axis[b], self.theta[b])
        # Representative: a child's, with probability ∝ the child's luminance (50/50 if both 0).
        la, lb = np.maximum(self.lum[a], 0.0), np.maximum(self.lum[b], 0.0)
        total = la + lb
        with np.errstate(invalid="ignore", divide="ignore"):
            p_left = np.where(total > 0, la / total, 0.5)
        self.rep[new] = np.where(rng.random(p) < p_left, self.rep[a], self.rep[b])
        return new

    def finish(self) -> LightTree:
        m = self.count
        assert m == len(self.left)
        f32 = np.float32
        if self.oriented:
            axis = self.axis / np.linalg.norm(self.axis, axis=1, keepdims=True)
            widened = np.where(self.theta > 0, np.minimum(self.theta + tolerances.CONE_MARGIN, np.pi), 0.0)
            cone_cos = _round_down(np.cos(widened))
            cone_axis = axis.astype(f32)
        else:
            cone_cos = np.full(m, -1.0, f32)
            cone_axis = np.zeros((m, 3), f32)
        return LightTree(
            kind=self.kind,
            left=self.left.astype(np.int32), right=self.right.astype(np.int32),
            rep=self.index[self.rep].astype(np.int32),
            intensity=self.intensity.astype(f32),
            box_min=_round_down(self.bmin), box_max=_round_up(self.bmax),
            cone_axis=np.ascontiguousarray(cone_axis), cone_cos=cone_cos)


def _round_down(x: np.ndarray) -> np.ndarray:
    """float64 → the largest float32 <= x."""
    y = x.astype(np.float32)
    return np.where(y > x, np.nextafter(y, np.float32(-np.inf)), y)


def _round_up(x: np.ndarray) -> np.ndarray:
    """float64 → the smallest float32 >= x."""
    y = x.astype(np.float32)
    return np.where(y < x, np.nextafter(y, np.float32(np.inf)), y)


# ----------------------------------------------------------------------------- cones
def _axis_angle(a1: np.ndarray, a2: np.ndarray) -> np.ndarray:
    """Angle between unit vectors, radians in [0, π], accurate near 0 and π (atan2 form)."""
    cross = np.cross(a1, a2)
    return np.arctan2(np.sqrt(np.einsum("ij,ij->i", cross, cross)), np.einsum("ij,ij->i", a1, a2))


def _merged_half_angle(a1, t1, a2, t2) -> np.ndarray:
    """Half-angle of the smallest cone containing cones (a1, t1) and (a2, t2).

    If one cone contains the other (d + t_small <= t_big, d the angle between the axes)
    it is the bigger one; otherwise (t1 + d + t2)/2, clamped to π. max(...) covers both.
    """
    d = _axis_angle(a1, a2)
    return np.maximum(np.maximum(t1, t2), np.minimum(0.5 * (t1 + d + t2), np.pi))


def _merge_cones(a1, t1, a2, t2) -> tuple[np.ndarray, np.ndarray]:
    """Axis and half-angle of the smallest cone containing cones (a1, t1) and (a2, t2).

    a1, a2 : (p, 3) float64 unit axes; t1, t2 : (p,) half-angles in [0, π].
    In the general case the new axis is a1 turned toward a2 by r = θ − t1 ∈ [0, d]: the
    far edge of cone 1 is then at r + t1 = θ and that of cone 2 at d − r + t2 = θ. For
    antiparallel axes any direction perpendicular to a1 is a valid plane of rotation.
    """
    dot = np.einsum("ij,ij->i", a1, a2)
    d = _axis_angle(a1, a2)
    theta = _merged_half_angle(a1, t1, a2, t2)
    inside1 = d + t2 <= t1  # cone 2 is inside cone 1
    inside2 = ~inside1 & (d + t1 <= t2)
    r = np.clip(theta - t1, 0.0, d)
    w = a2 - a1 * dot[:, None]  # component of a2 orthogonal to a1, length sin d
    wn = np.linalg.norm(w, axis=1)
    tiny = ~(wn > 1e-12)
    if tiny.any():
        w[tiny] = _perpendicular(a1[tiny])
        wn[tiny] = 1.0
    w /= wn[:, None]
    axis = a1 * np.cos(r)[:, None] + w * np.sin(r)[:, None]
    axis = np.where(inside1[:, None], a1, np.where(inside2[:, None], a2, axis))
    full = theta >= np.pi
    axis[full] = a1[full]
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis, theta


def _perpendicular(v: np.ndarray) -> np.ndarray:
    """Unit vectors perpendicular to the unit vectors v (p, 3)."""
    e = np.zeros_like(v)
    use_y = np.abs(v[:, 0]) > 0.9
    e[~use_y, 0] = 1.0
    e[use_y, 1] = 1.0
    w = e - v * np.einsum("ij,ij->i", v, e)[:, None]
    return w / np.linalg.norm(w, axis=1, keepdims=True)


# ----------------------------------------------------------------------------- pairing
def _pair_hash(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """A well-mixed int64 from an unordered pair of node ids (splitmix64 finaliser)."""
    x = lo.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15) + hi.astype(np.uint64)
    x ^= x >> np.uint64(30)
    x *= np.uint64(0xBF58476D1CE4E5B9)
    x ^= x >> np.uint64(27)
    x *= np.uint64(0x94D049BB133111EB)
    x ^= x >> np.uint64(31)
    return x.view(np.int64)


def _jitter(nodes: np.ndarray, dims: int) -> np.ndarray:
    """(n, dims) values in [-0.5, 0.5) hashed from the node ids.

    Coincident clusters (duplicate VPLs) otherwise all get the same few neighbours from
    the k-d tree, a star graph in which each round merges only about k pairs.
    """
    out = np.empty((len(nodes), dims))
    for d in range(dims):
        h = _pair_hash(nodes, np.full(len(nodes), d + 1)).view(np.uint64) >> np.uint64(11)
        out[:, d] = h * 2.0**-53 - 0.5
    return out


def _keys(cost: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Strict total order of pairs (a, b) of node ids as int64: quantised cost, then a hash.

    A non-negative float64's bit pattern read as int64 is monotone in its value, so the
    top bits order by cost and the low bits, replaced by the pair hash, break (near-)ties.
    """
    bits = cost.view(np.int64)
    h = _pair_hash(np.minimum(a, b), np.maximum(a, b))
    return ((bits >> _KEY_MANTISSA_DROP) << _KEY_MANTISSA_DROP) | (h & _KEY_HASH_MASK)


def _unique_edges(a: np.ndarray, b: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edges (lo, hi), lo < hi, without self-loops or repeats, sorted by lo."""
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    keep = lo != hi
    code = np.sort(lo[keep] * m + hi[keep])  # < m² < 2^62; sort + diff beats np.unique here
    code = code[np.concatenate([[True], code[1:] != code[:-1]])] if len(code) else code
    return code // m, code % m


def _covers(u: np.ndarray, v: np.ndarray, active: np.ndarray, m: int) -> bool:
    """Whether every active cluster has at least one candidate edge."""
    seen = np.zeros(m, bool)
    seen[u] = seen[v] = True
    return bool(seen[active].all())


def _knn_edges(clusters: _Clusters, active: np.ndarray, neighbours: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Edges of the k-nearest-neighbour graph of the active clusters in feature space
    (queried in the k-d tree's own order, which keeps memory access local)."""
    n = len(active)
    feat = clusters.features(active)
    q = min(neighbours + 1, n)
    tree = cKDTree(feat, leafsize=16, balanced_tree=False)
    order = tree.indices.astype(_INDEX_DTYPE)
    if n >= _PARALLEL_QUERY:
        _, nb = _query_on_all_cores(tree, feat[order], q)
    else:
        _, nb = tree.query(feat[order], k=q, workers=1)
    return _unique_edges(np.repeat(active[order], q), active[nb.reshape(-1)], m)


def _query_on_all_cores(tree: cKDTree, points: np.ndarray, k: int):
    """``tree.query`` on every core, called from a thread of its own. SciPy's parallel query
    (1.17) stops at an interrupt of the thread that called it while its own threads still
    write into the buffers it then frees: Ctrl-C there was a segmentation fault. Only the
    main thread sees Ctrl-C; it waits here, interruptibly, and the query ends on its own."""
    with ThreadPoolExecutor(1, thread_name_prefix="clc-knn") as pool:
        return pool.submit(tree.query, points, k=k, workers=-1).result()


def _mutual_pairs(clusters: _Clusters, u: np.ndarray, v: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """The candidate edges (a, b), a < b, that are the best edge of both their ends.

    The cheapest edge is always one, so at least one pair is returned; each cluster is in
    at most one pair. Sorted by a.
    """
    keys = np.empty(len(u), np.int64)
    for s in range(0, len(u), _EDGE_CHUNK):
        uu, vv = u[s:s + _EDGE_CHUNK], v[s:s + _EDGE_CHUNK]
        keys[s:s + _EDGE_CHUNK] = _keys(clusters.cost(clusters.take(uu), clusters.take(vv)), uu, vv)
    best = np.full(m, np.iinfo(np.int64).max, np.int64)
    np.minimum.at(best, u, keys)
    np.minimum.at(best, v, keys)
    sel = (keys == best[u]) & (keys == best[v])
    a, b = u[sel], v[sel]
    # Two different edges can share a key only through a hash collision between equal
    # costs; then a cluster could be in two pairs: drop such pairs.
    count = np.bincount(np.concatenate([a, b]), minlength=m)
    ok = (count[a] == 1) & (count[b] == 1)
    if not ok.any():
        e = int(np.argmin(keys))
        return u[e:e + 1], v[e:e + 1]
    return a[ok], b[ok]  # u is sorted, so a is


__all__ = ["GREEDY_MAX", "LightTree", "build_light_trees", "build_tree", "default_scale", "exact_greedy_tree"]

