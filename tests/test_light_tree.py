"""Light trees: structural invariants, cones, representatives, cuts, and build quality."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from coherent_lightcuts import color
from coherent_lightcuts import light_tree as lt
from coherent_lightcuts.light_tree import LightTree, build_light_trees, build_tree, exact_greedy_tree
from coherent_lightcuts.vpl import DIRECTIONAL, OMNI, ORIENTED, VPLSet

KINDS = (OMNI, ORIENTED, DIRECTIONAL)
SIZES = (1, 2, 3, 17, 500)
LAYOUTS = ("random", "coincident", "plane")


# ----------------------------------------------------------------------------- helpers
def make_vpls(kind: int, n: int, rng: np.random.Generator, layout: str = "random") -> VPLSet:
    """n VPLs of one kind. coincident: a few distinct positions (and normals), repeated;
    plane: every position on z = 0.5 (oriented: one normal, a quarter of them flipped)."""
    if layout == "coincident":
        distinct = max(1, n // 4)
        pick = rng.integers(0, distinct, n)
        pos = rng.uniform(-1, 1, (distinct, 3))[pick]
        nrm = rng.normal(size=(distinct, 3))[pick]
    else:
        pos = rng.uniform(-1, 1, (n, 3))
        nrm = rng.normal(size=(n, 3))
        if layout == "plane":
            pos[:, 2] = 0.5
            nrm[:] = [0.0, 0.0, 1.0]
            nrm[rng.random(n) < 0.25] = [0.0, 0.0, -1.0]
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    if kind == DIRECTIONAL:
        pos = nrm.copy()  # unit directions toward the light
        if layout == "plane":
            pos = np.column_stack([pos[:, :2], np.zeros(n)])
            pos /= np.maximum(np.linalg.norm(pos, axis=1, keepdims=True), 1e-12)
            pos[~np.isfinite(pos).all(1) | (np.linalg.norm(pos, axis=1) < 0.5)] = [1.0, 0.0, 0.0]
    intensity = rng.uniform(0, 2, (n, 3)) * rng.uniform(0.1, 10, (n, 1))
    intensity[rng.random(n) < 0.1] = 0.0  # some black VPLs
    return VPLSet.make(kind, pos, nrm if kind == ORIENTED else None, intensity)


def leaves_below(tree: LightTree, nodes) -> np.ndarray:
    """Leaf node ids below each of ``nodes`` (a node that is a leaf is its own), in one array."""
    out, stack = [], [int(n) for n in np.atleast_1d(nodes)]
    while stack:
        n = stack.pop()
        if tree.left[n] < 0:
            out.append(n)
        else:
            stack += [int(tree.left[n]), int(tree.right[n])]
    return np.array(out, dtype=np.int64)


def check_invariants(tree: LightTree, vpls: VPLSet, index: np.ndarray) -> None:
    k = len(index)
    m = 2 * k - 1
    assert len(tree) == m and tree.root == m - 1 and tree.leaf_count == k
    assert tree.kind == int(vpls.kind[index[0]])
    core = tree.as_core()
    assert sorted(core) == sorted(["left", "right", "rep", "intensity", "box_min", "box_max", "cone_axis", "cone_cos"])
    for name, a in core.items():
        assert a.flags.c_contiguous, name
        assert a.dtype == (np.int32 if name in ("left", "right", "rep") else np.float32), name
    leaf = np.arange(m) < k
    assert np.all(tree.left[leaf] == -1) and np.all(tree.right[leaf] == -1)
    inner = np.flatnonzero(~leaf)
    left, right = tree.left[inner], tree.right[inner]
    assert np.all((left >= 0) & (left < inner) & (right >= 0) & (right < inner) & (left != right))
    # every node but the root has exactly one parent
    parents = np.bincount(np.concatenate([left, right]), minlength=m)
    assert parents[tree.root] == 0 and np.all(parents[:-1] == 1)
    # every VPL appears in exactly one leaf, leaf i is VPL index[i]
    assert np.array_equal(tree.vpl_index, index)
    assert np.array_equal(np.sort(tree.rep[leaves_below(tree, tree.root)]), np.sort(index))
    pos = vpls.position[tree.vpl_index]
    assert np.all(tree.box_min[:k] <= pos) and np.all(pos <= tree.box_max[:k])
    # boxes contain the children's boxes
    for child in (left, right):
        assert np.all(tree.box_min[inner] <= tree.box_min[child])
        assert np.all(tree.box_max[inner] >= tree.box_max[child])
    # intensity = sum of the children (float32 of a float64 sum), root = sum of the VPLs
    summed = tree.intensity[left].astype(np.float64) + tree.intensity[right]
    np.testing.assert_allclose(tree.intensity[inner], summed, rtol=1e-6, atol=1e-30)
    np.testing.assert_allclose(tree.intensity[tree.root], vpls.intensity[index].astype(np.float64).sum(0),
                               rtol=1e-6, atol=1e-30)
    # the representative is one of the children's, hence a leaf below
    assert np.all((tree.rep[inner] == tree.rep[left]) | (tree.rep[inner] == tree.rep[right]))
    # cones
    if tree.kind == ORIENTED:
        np.testing.assert_allclose(np.linalg.norm(tree.cone_axis.astype(np.float64), axis=1), 1.0, atol=1e-6)
        assert np.all(tree.cone_cos[:k] == 1.0)
        assert np.all((tree.cone_cos >= -1) & (tree.cone_cos <= 1))
    else:
        assert np.all(tree.cone_cos == -1.0) and np.all(tree.cone_axis == 0.0)
    # per node: boxes and cones hold every VPL below, the rep is below
    nodes = range(m)
    nrm = vpls.normal.astype(np.float64)
    nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
    for node in nodes:
        below = tree.rep[leaves_below(tree, node)]
        assert tree.rep[node] in below
        p = vpls.position[below]
        assert np.all(tree.box_min[node] <= p) and np.all(p <= tree.box_max[node])
        if tree.kind == ORIENTED:
            axis = tree.cone_axis[node].astype(np.float64)
            cos = nrm[below] @ axis / np.linalg.norm(axis)
            assert np.all(cos >= tree.cone_cos[node] - 1e-6), (node, cos.min(), tree.cone_cos[node])


# ----------------------------------------------------------------------------- invariants
@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("kind", KINDS)
def test_invariants(kind, n, layout):
    rng = np.random.default_rng(1000 * kind + n)
    vpls = make_vpls(kind, n, rng, layout)
    index = np.arange(n)
    tree = build_tree(vpls, index, seed=3)
    check_invariants(tree, vpls, index)
    if n <= 17:
        check_invariants(exact_greedy_tree(vpls, index, seed=3), vpls, index)


def test_invariants_greedy_500():
    for kind in KINDS:
        vpls = make_vpls(kind, 500, np.random.default_rng(kind))
        check_invariants(exact_greedy_tree(vpls, np.arange(500)), vpls, np.arange(500))


def test_subset_index_order_and_global_reps():
    rng = np.random.default_rng(5)
    vpls = VPLSet.concatenate([make_vpls(OMNI, 40, rng), make_vpls(ORIENTED, 60, rng)])
    index = rng.permutation(np.arange(40, 100))[:45]
    for build in (build_tree, exact_greedy_tree):
        tree = build(vpls, index, seed=1)
        assert tree.kind == ORIENTED
        check_invariants(tree, vpls, index)
        assert set(tree.rep.tolist()) <= set(index.tolist())


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 40), kind=st.sampled_from(KINDS),
       grid=st.sampled_from([2, 3, 1000]), normals=st.sampled_from(["axes", "random", "one"]),
       neighbours=st.integers(1, 9))
def test_invariants_property(seed, n, kind, grid, normals, neighbours):
    """Positions on a coarse grid (many coincident VPLs), normals along ±axes (antiparallel
    merges), black VPLs."""
    rng = np.random.default_rng(seed)
    pos = rng.integers(0, grid, (n, 3)) / grid
    if normals == "axes":
        nrm = np.eye(3)[rng.integers(0, 3, n)] * rng.choice([-1.0, 1.0], (n, 1))
    elif normals == "one":
        nrm = np.tile([0.0, 0.0, 1.0], (n, 1))
    else:
        nrm = rng.normal(size=(n, 3))
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    if kind == DIRECTIONAL:
        pos = nrm
    intensity = rng.choice([0.0, 1.0, 7.0], (n, 1)) * rng.uniform(0.5, 1, (n, 3))
    vpls = VPLSet.make(kind, pos, nrm if kind == ORIENTED else None, intensity)
    index = np.arange(n)
    check_invariants(build_tree(vpls, index, seed=seed, neighbours=neighbours), vpls, index)
    check_invariants(build_tree(vpls, index, seed=seed, requery=0.0), vpls, index)
    check_invariants(exact_greedy_tree(vpls, index, seed=seed), vpls, index)


# ----------------------------------------------------------------------------- cones
def _contains(axis, theta, a, t, samples=64):
    """Every direction of cone (a, t) lies in cone (axis, theta) (checked on its rim)."""
    a = a / np.linalg.norm(a)
    u = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
    u /= np.linalg.norm(u)
    w = np.cross(a, u)
    phi = np.linspace(0, 2 * np.pi, samples, endpoint=False)[:, None]
    rim = np.cos(t) * a + np.sin(t) * (np.cos(phi) * u + np.sin(phi) * w)
    return np.all(rim @ axis >= np.cos(theta) - 1e-9)


@pytest.mark.parametrize("build", [build_tree, exact_greedy_tree])
def test_the_size_metric_weighs_the_cone_by_the_square_of_one_minus_its_cosine(build):
    """Three oriented VPLs of unit luminance, c = 1: B at A's place with its normal turned by
    φ = 2 arccos 0.9 (the merged cone's half-angle φ/2, so 1 − cos β = 0.1), C 0.2 m from A
    with A's normal. By I·(α² + c²(1 − cos β)²) merging A with B costs 2·0.01 and A with C
    2·0.04, so A and B merge first; a cone term of (1 − cos β) (2·0.1) would merge A with C."""
    phi = 2 * np.arccos(0.9)
    normal = [[0, 0, 1], [np.sin(phi), 0, np.cos(phi)], [0, 0, 1]]
    vpls = VPLSet.make(ORIENTED, [[0, 0, 0], [0, 0, 0], [0.2, 0, 0]], normal, np.ones((3, 3)))
    tree = build(vpls, np.arange(3), c=1.0)
    first = [int(child) for child in (tree.left[tree.root], tree.right[tree.root]) if tree.left[child] >= 0]
    assert len(first) == 1
    assert sorted(tree.rep[leaves_below(tree, first[0])].tolist()) == [0, 1]


@pytest.mark.parametrize("seed", [0, 1])
def test_stored_cones_hold_every_normal_below_in_exact_arithmetic(seed):
    """The cone a node stores (float32 axis, cos rounded down) holds the stored normal of
    every VPL below it, in exact arithmetic: no slack (test_invariants allows 1e-6 in cos,
    more than the float32 roundings at stake). The widening by tolerances.CONE_MARGIN is what
    covers the axis's rounding to float32; without it some normal lies ~2e-8 rad outside its
    cone and the cone bound can fall below the light it bounds. (Leaves are never bounded.)"""
    rng = np.random.default_rng(seed)
    n = 3000
    nrm = rng.normal(size=(n, 3))
    nrm[:, 2] = 3 * np.abs(nrm[:, 2])  # mostly up: narrow cones, where the rounding matters most
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    vpls = VPLSet.make(ORIENTED, rng.uniform(-1, 1, (n, 3)), nrm, rng.uniform(0.1, 1, (n, 3)))
    tree = build_tree(vpls, np.arange(n), seed=seed)
    inner = np.flatnonzero(tree.left >= 0)
    parent = np.full(len(tree.left), -1)
    parent[tree.left[inner]] = inner
    parent[tree.right[inner]] = inner
    leaves = np.flatnonzero(tree.left < 0)
    normal = vpls.normal[tree.rep[leaves]].astype(np.float64)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    node, pairs = parent[leaves], 0
    while np.any(node >= 0):  # each leaf's normal against every ancestor's cone
        up = node >= 0
        axis = tree.cone_axis[node[up]].astype(np.float64)
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        angle = np.arctan2(np.linalg.norm(np.cross(axis, normal[up]), axis=1),
                           np.einsum("ij,ij->i", axis, normal[up]))
        cone_cos = tree.cone_cos[node[up]].astype(np.float64)
        outside = (cone_cos > -1) & (angle > np.arccos(cone_cos))
        assert not outside.any(), (np.max(angle - np.arccos(cone_cos)), node[up][outside][:5])
        pairs += int(up.sum())
        node[up] = parent[node[up]]
    assert pairs > 10 * n  # every leaf against ~its depth of ancestors


@pytest.mark.parametrize("case", [
    ((0, 0, 1), 0.0, (0, 0, -1), 0.0),                 # antiparallel leaves: half-angle π/2
    ((0, 0, 1), 0.3, (0, 0, -1), 0.2),                 # antiparallel cones
    ((1, 0, 0), 2.0, (0, 1, 0), 1.8),                  # half-angles > 90°: clamped to π
    ((1, 0, 0), 0.5, (1, 0, 0), 0.2),                  # nested
    ((1, 0, 0), 0.1, (np.cos(0.3), np.sin(0.3), 0), 1.0),  # second contains first
    ((0, 0, 1), np.pi, (1, 0, 0), 0.0),                # full sphere already
    ((0, 0, 1), 0.0, (1e-9, 0, 1), 0.0),               # nearly parallel
    ((0, 0, 1), 0.0, (1e-9, 0, -1), 0.0),              # nearly antiparallel
])
def test_merge_cones_cases(case):
    a1, t1, a2, t2 = case
    a1 = np.array([a1], float) / np.linalg.norm(a1)
    a2 = np.array([a2], float) / np.linalg.norm(a2)
    axis, theta = lt._merge_cones(a1, np.array([t1]), a2, np.array([t2]))
    assert 0 <= theta[0] <= np.pi
    assert abs(np.linalg.norm(axis[0]) - 1) < 1e-12
    assert _contains(axis[0], theta[0] + 1e-12, a1[0], t1) and _contains(axis[0], theta[0] + 1e-12, a2[0], t2)
    d = np.arctan2(np.linalg.norm(np.cross(a1[0], a2[0])), a1[0] @ a2[0])
    assert theta[0] <= max(t1, t2, min((t1 + d + t2) / 2, np.pi)) + 1e-12  # the smallest such cone
    assert theta[0] >= max(t1, t2) - 1e-12
    np.testing.assert_allclose(theta, lt._merged_half_angle(a1, np.array([t1]), a2, np.array([t2])), atol=1e-7)


def test_merge_cones_random():
    rng = np.random.default_rng(7)
    n = 2000
    a1, a2 = rng.normal(size=(2, n, 3))
    a1 /= np.linalg.norm(a1, axis=1, keepdims=True)
    a2 /= np.linalg.norm(a2, axis=1, keepdims=True)
    flip = rng.random(n) < 0.2
    a2[flip] = -a1[flip]  # exactly antiparallel
    t1, t2 = rng.uniform(0, np.pi, (2, n)) * rng.choice([0.0, 0.1, 1.0], (2, n))
    axis, theta = lt._merge_cones(a1, t1, a2, t2)
    for i in range(0, n, 7):
        assert _contains(axis[i], theta[i] + 1e-9, a1[i], t1[i]), i
        assert _contains(axis[i], theta[i] + 1e-9, a2[i], t2[i]), i


def test_round_outward():
    x = np.array([0.1, -0.1, 1 / 3, 1e-40, 0.0, 2.0, -np.inf, np.inf])
    lo, hi = lt._round_down(x), lt._round_up(x)
    assert lo.dtype == hi.dtype == np.float32
    assert np.all(lo.astype(np.float64) <= x) and np.all(hi.astype(np.float64) >= x)
    assert lo[5] == hi[5] == 2.0 and lo[4] == hi[4] == 0.0
    assert np.all(np.nextafter(lo[:4], np.float32(np.inf)).astype(np.float64) > x[:4])


# ----------------------------------------------------------------------------- representatives
def test_deterministic_and_seed_changes_reps_only():
    vpls = make_vpls(ORIENTED, 500, np.random.default_rng(11))
    index = np.arange(500)
    a, b = build_tree(vpls, index, seed=4), build_tree(vpls, index, seed=4)
    for name, x in a.as_core().items():
        assert np.array_equal(x, b.as_core()[name]), name
    c = build_tree(vpls, index, seed=5)
    assert not np.array_equal(a.rep, c.rep)
    for name in ("left", "right", "intensity", "box_min", "box_max", "cone_axis", "cone_cos"):
        assert np.array_equal(getattr(a, name), getattr(c, name)), name


def _frequency_check(counts: np.ndarray, p: np.ndarray) -> None:
    trials = counts.sum()
    sigma = np.sqrt(trials * p * (1 - p))
    assert np.all(np.abs(counts - trials * p) <= 4 * sigma + 1e-9), (counts, trials * p, sigma)


@pytest.mark.parametrize("intensities", [[[1, 1, 1], [3, 3, 3]], [[0, 0, 0], [0, 0, 0]], [[0, 2, 0], [1, 0, 0]]])
def test_representative_frequency_two_leaves(intensities):
    vpls = VPLSet.make(OMNI, [[0, 0, 0], [1, 0, 0]], intensity=intensities)
    lum = color.luminance(np.asarray(intensities, float))
    p = lum / lum.sum() if lum.sum() > 0 else np.array([0.5, 0.5])
    seeds = 3000
    reps = np.array([build_tree(vpls, [0, 1], seed=s).rep[2] for s in range(seeds)])
    _frequency_check(np.bincount(reps, minlength=2), p)


def test_representative_zero_luminance_never_chosen():
    vpls = VPLSet.make(OMNI, [[0, 0, 0], [1, 0, 0]], intensity=[[0, 0, 0], [1, 1, 1]])
    assert all(build_tree(vpls, [0, 1], seed=s).rep[2] == 1 for s in range(200))


def test_root_representative_frequency_proportional_to_luminance():
    """By induction the root's representative is VPL i with probability ∝ its luminance."""
    lum = np.array([1.0, 2.0, 3.0, 4.0, 0.0, 6.0])
    vpls = VPLSet.make(DIRECTIONAL, np.eye(3)[[0, 0, 1, 1, 2, 2]] + 0.01 * np.arange(6)[:, None],
                       intensity=np.repeat(lum[:, None], 3, axis=1))
    seeds = 3000
    reps = np.array([build_tree(vpls, np.arange(6), seed=s).rep[-1] for s in range(seeds)])
    counts = np.bincount(reps, minlength=6)
    assert counts[4] == 0
    _frequency_check(counts, color.luminance(vpls.intensity) / color.luminance(vpls.intensity).sum())


# ----------------------------------------------------------------------------- cuts
def test_random_cuts_cover_each_vpl_once():
    rng = np.random.default_rng(2)
    vpls = VPLSet.concatenate([make_vpls(OMNI, 50, rng), make_vpls(ORIENTED, 300, rng, "plane"),
                               make_vpls(DIRECTIONAL, 80, rng, "coincident")])
    trees = build_light_trees(vpls, seed=9)
    assert [t.kind for t in trees] == [OMNI, ORIENTED, DIRECTIONAL]
    for trial in range(30):
        cut = [(j, t.root) for j, t in enumerate(trees)]
        for _ in range(rng.integers(0, 200)):
            inner = [i for i, (j, node) in enumerate(cut) if trees[j].left[node] >= 0]
            if not inner:
                break
            j, node = cut.pop(inner[rng.integers(len(inner))])
            cut += [(j, int(trees[j].left[node])), (j, int(trees[j].right[node]))]
        covered = np.concatenate([trees[j].rep[leaves_below(trees[j], node)] for j, node in cut])
        assert np.array_equal(np.sort(covered), np.arange(len(vpls))), trial


# ----------------------------------------------------------------------------- build_light_trees
def test_build_light_trees_kinds_and_scale():
    rng = np.random.default_rng(3)
    vpls = VPLSet.concatenate([make_vpls(DIRECTIONAL, 10, rng), make_vpls(ORIENTED, 30, rng)])
    trees = build_light_trees(vpls, seed=1)
    assert [t.kind for t in trees] == [ORIENTED, DIRECTIONAL]
    oriented = np.flatnonzero(vpls.kind == ORIENTED)
    c = lt.default_scale(vpls, oriented)
    p = vpls.position[oriented].astype(np.float64)
    assert c == pytest.approx(np.linalg.norm(p.max(0) - p.min(0)))
    expect = build_tree(vpls, oriented, seed=1, c=c)
    assert np.array_equal(trees[0].left, expect.left) and np.array_equal(trees[0].rep, expect.rep)
    assert build_light_trees(VPLSet.make(OMNI, np.zeros((0, 3)), intensity=np.zeros((0, 3)))) == []
    # c only enters the cone term: the directional tree does not depend on it
    other = build_light_trees(vpls, seed=1, c=100 * c)
    assert np.array_equal(other[1].left, trees[1].left)


def test_single_vpl_tree():
    vpls = VPLSet.make(ORIENTED, [[1, 2, 3]], [[0, 0, 2]], [[1, 2, 3]])
    tree = build_tree(vpls, [0])
    assert len(tree) == 1 and tree.root == 0 and tree.rep[0] == 0
    assert tree.cone_cos[0] == 1 and np.allclose(tree.cone_axis[0], [0, 0, 1])


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("index, match", [
    ([], "at least one"), ([0, 0], "repeated"), ([0, 99], r"\[0, 4\)"), ([-1], r"\[0, 4\)"),
    ([0.5], "integer"), ([[0, 1]], "1-D"), ([0, 3], "one kind"),
])
def test_bad_index(index, match):
    vpls = VPLSet.make([OMNI, OMNI, OMNI, DIRECTIONAL], np.eye(4, 3), intensity=np.ones((4, 3)))
    with pytest.raises(ValueError, match=match):
        build_tree(vpls, index)


def test_bad_vpls():
    good = dict(position=np.zeros((2, 3)), normal=[[0, 0, 1], [0, 0, 1]], intensity=np.ones((2, 3)))
    cases = [("position", [[np.nan, 0, 0], [0, 0, 0]], r"vpls\.position"),
             ("intensity", [[1, 1, 1], [-1, 0, 0]], r"vpls\.intensity.*negative"),
             ("normal", [[0, 0, 0], [0, 0, 1]], r"vpls\.normal")]
    for field, value, match in cases:
        args = dict(good, **{field: value})
        vpls = VPLSet.make(ORIENTED, args["position"], args["normal"], args["intensity"])
        for build in (build_tree, exact_greedy_tree):
            with pytest.raises(ValueError, match=match):
                build(vpls, [0, 1])
    with pytest.raises(TypeError, match="VPLSet"):
        build_light_trees({"position": np.zeros((1, 3))})
    with pytest.raises(ValueError, match=r"vpls\.kind: 1 VPLs of no known kind \(first: VPL 1, kind 7"):
        build_light_trees(VPLSet.make([OMNI, 7], np.zeros((2, 3)), intensity=np.ones((2, 3))))  # not dropped
    with pytest.raises(TypeError, match=r"VPLSet\.kind: expected a NumPy array, got list \(VPLSet\.make"):
        VPLSet([0], np.zeros((1, 3), np.float32), np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32))
    vpls = VPLSet.make(OMNI, np.zeros((2, 3)), intensity=np.ones((2, 3)))
    with pytest.raises(ValueError, match="neighbours"):
        build_tree(vpls, [0, 1], neighbours=0)
    with pytest.raises(ValueError, match="c: expected"):
        build_tree(vpls, [0, 1], c=np.nan)
    big = VPLSet.make(OMNI, np.zeros((lt.GREEDY_MAX + 1, 3)), intensity=np.ones((lt.GREEDY_MAX + 1, 3)))
    with pytest.raises(ValueError, match="at most"):
        exact_greedy_tree(big, np.arange(lt.GREEDY_MAX + 1))


def test_light_tree_validates_arrays():
    tree = build_tree(VPLSet.make(OMNI, np.eye(3), intensity=np.ones((3, 3))), [0, 1, 2])
    fields = tree.as_core()
    with pytest.raises(ValueError, match=r"LightTree\.rep.*int32"):
        LightTree(kind=OMNI, **{**fields, "rep": fields["rep"].astype(np.int64)})
    with pytest.raises(ValueError, match=r"LightTree\.box_min"):
        LightTree(kind=OMNI, **{**fields, "box_min": np.asfortranarray(fields["box_min"])})
    with pytest.raises(ValueError, match="odd number"):
        LightTree(kind=OMNI, **{k: v[:2] for k, v in fields.items()})
    with pytest.raises(ValueError, match="kind"):
        LightTree(kind=7, **fields)


@pytest.mark.parametrize("field, node, value, message", [
    ("left", 0, 1, r"node 0 must be a leaf"),                              # leaves come first
    ("left", 4, 4, r"node 4 has invalid children"),                        # a child after its parent
    ("right", 4, -1, r"node 4 has invalid children"),
    ("right", 4, 0, r"node 0 has 2 parents"),                              # a child of two nodes
    ("rep", 4, 99, r"node 4 has representative 99, neither child's"),      # not a leaf below it
    ("rep", -1, -1, r"node 4 has a negative representative"),
    ("rep", 0, 1, r"node 3: both children have representative 1 \(a VPL in two leaves\)"),  # VPL 1 twice
])
def test_light_tree_validates_its_layout(field, node, value, message):
    """Leaves first, children before parents, one parent each, the root last, and every
    representative one of its children's: what the core relies on (it checks the same)."""
    tree = build_tree(VPLSet.make(OMNI, np.eye(3), intensity=np.ones((3, 3))), [0, 1, 2])
    fields = {k: v.copy() for k, v in tree.as_core().items()}
    LightTree(kind=OMNI, **fields)
    fields[field][node] = value
    with pytest.raises(ValueError, match=r"LightTree: " + message):
        LightTree(kind=OMNI, **fields)


# ----------------------------------------------------------------------------- quality
def _benchmark():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "tree_build.py"
    spec = importlib.util.spec_from_file_location("tree_build_benchmark", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("set_name, k", [("room_vpls", 1500), ("sky_vpls", 1500), ("omni_vpls", 1500)])
def test_quality_against_greedy(set_name, k):
    """Mean proxy cut size (benchmarks/tree_build.py) of the fast build within 5% of the
    exact greedy build's, on 16 receivers. Measured ratios are within ~2% on these sets."""
    bench = _benchmark()
    fast, greedy, _, _ = bench.quality(getattr(bench, set_name), k, seed=1, n_receivers=16)
    assert fast <= 1.05 * greedy, (fast, greedy)


def test_fast_build_matches_greedy_when_candidates_are_complete():
    """With every cluster a candidate of every other (neighbours >= k, graph rebuilt every
    round), locally-ordered clustering reproduces the greedy tree's merges exactly, since
    the size metric is reducible (a merge never makes a pair cheaper). Black VPLs are left
    out: pairs of them tie at cost 0 and the hash that breaks ties is not reducible."""
    rng = np.random.default_rng(8)
    for kind in KINDS:
        vpls = make_vpls(kind, 40, rng)
        vpls = VPLSet.make(kind, vpls.position, vpls.normal, np.maximum(vpls.intensity, 0.01))
        fast = build_tree(vpls, np.arange(40), neighbours=40, requery=1.0)
        greedy = exact_greedy_tree(vpls, np.arange(40))

        def merges(t):
            below = [frozenset(t.rep[leaves_below(t, n)].tolist()) for n in range(40, len(t))]
            return set(below)

        assert merges(fast) == merges(greedy)


@pytest.mark.parametrize("kind", KINDS)
def test_coincident_vpls_merge_in_few_rounds(kind, monkeypatch):
    """Duplicates must not degrade the build to ~k pairs a round (a star-shaped candidate
    graph): 5000 coincident VPLs, half of them black, take O(log k) rounds."""
    rounds = []
    real = lt._mutual_pairs
    monkeypatch.setattr(lt, "_mutual_pairs", lambda *a: rounds.append(1) or real(*a))
    n = 5000
    nrm = np.tile([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]], (n // 2, 1))
    pos = nrm if kind == DIRECTIONAL else np.zeros((n, 3))
    intensity = np.repeat([[0.0], [1.0]], n // 2, axis=0) * np.ones((1, 3))
    vpls = VPLSet.make(kind, pos, nrm if kind == ORIENTED else None, intensity)
    tree = build_tree(vpls, np.arange(n))
    assert tree.root == 2 * n - 2
    assert len(rounds) < 80, len(rounds)


@pytest.mark.parametrize("build", [build_tree, exact_greedy_tree])
def test_the_first_merge_is_the_pair_of_least_summed_intensity_times_diagonal_squared(build):
    """The size metric sums the intensities of the two clusters it merges (Walter et al. 2005,
    §3: I_C is the cluster's total intensity), checked on three omni VPLs whose first merge
    the sum and, say, the larger of the two intensities order differently.
    
    A (x = −1, I = 1), B (x = 0, I = 1), C (x = √1.5, I = 0.01), grey, so Y(I) = I:
        size(A+B) = (1 + 1) · 1²      = 2
        size(B+C) = (1 + 0.01) · 1.5  = 1.515   (the cheapest: B and C merge first)
        size(A+C) = 1.01 · (1 + √1.5)² ≈ 5.0
    With max(I) in place of the sum, A+B would cost 1 < 1.5 and merge first.
    """
    position = [[-1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [np.sqrt(1.5), 0.0, 0.0]]
    intensity = np.array([1.0, 1.0, 0.01])[:, None] * np.ones(3)
    vpls = VPLSet.make(OMNI, position, intensity=intensity)
    tree = build(vpls, np.arange(3))
    assert {int(tree.left[3]), int(tree.right[3])} == {1, 2}  # B + C first
    assert {int(tree.left[4]), int(tree.right[4])} == {0, 3}
    np.testing.assert_allclose(tree.intensity[3], 1.01, rtol=1e-6)
