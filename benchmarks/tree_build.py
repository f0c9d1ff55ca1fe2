"""Light-tree build: time of the fast (locally-ordered) build, and its quality against the
exact greedy build.

Timing: oriented VPLs of a room (24 ceiling area lights, indirect VPLs on the six walls
with the wall normals, and a set on the floor with random upper-hemisphere normals) and
directional VPLs (random unit directions, a bright "sun" lobe on a dim sky), at 31 000 and
1 000 000 VPLs. Each tree is checked (root intensity = sum of the VPLs, every VPL in one
leaf, boxes contain the positions) before its time is reported.

Quality: the cut-refinement code is separate, so quality is measured with a proxy, a
plain NumPy Lightcuts on a few random diffuse receivers without visibility: cluster error
bound = luminance(I_C) · cos-bound at the receiver · G-bound (omni 1/d_min², oriented the
cone trick over d_min², directional 1), leaves exact, refine the largest bound until every
bound ≤ 2% of the exact total (brute force); the cut size is the number of clusters then.
The mean cut size of the fast build is compared with that of the greedy build (ratio in
the same run).

    python benchmarks/tree_build.py              # everything
    python benchmarks/tree_build.py --no-1m      # skip the 1 000 000-VPL builds
    python benchmarks/tree_build.py --quick      # a tiny run: 3 000 VPLs, one quality comparison a kind
"""

from __future__ import annotations

import argparse
import heapq
import os
import resource
import time

import numpy as np

from coherent_lightcuts import color
from coherent_lightcuts.light_tree import LightTree, build_tree, exact_greedy_tree
from coherent_lightcuts.vpl import DIRECTIONAL, OMNI, ORIENTED, VPLSet

ROOM = np.array([[-5.0, -4.0, 0.0], [5.0, 4.0, 3.0]])  # metres


# ----------------------------------------------------------------------------- VPL sets
def room_vpls(n: int, rng: np.random.Generator) -> VPLSet:
    """Oriented VPLs in a 10 x 8 x 3 m room: 30% on 24 ceiling lights (normal down), 50%
    on the six walls (inward normals, lognormal intensities), 20% on the floor with random
    upper-hemisphere normals."""
    lo, hi = ROOM
    n_lights, n_walls = int(0.3 * n), int(0.5 * n)
    n_floor = n - n_lights - n_walls
    # ceiling lights: a 6 x 4 grid of 0.6 x 0.6 m quads, each with its own brightness
    quad = rng.integers(0, 24, n_lights)
    centre = np.stack([-4.2 + 1.68 * (quad % 6), -3.0 + 2.0 * (quad // 6), np.full(n_lights, hi[2])], axis=1)
    p_light = centre + np.column_stack([rng.uniform(-0.3, 0.3, (n_lights, 2)), np.zeros(n_lights)])
    n_light = np.tile([0.0, 0.0, -1.0], (n_lights, 1))
    i_light = (rng.uniform(0.5, 2.0, 24)[quad] * 40.0 / max(n_lights, 1))[:, None] * np.array([1.0, 0.95, 0.85])
    # walls: pick a wall ∝ area, uniform on it
    walls = [(2, lo[2], 1.0), (2, hi[2], -1.0), (0, lo[0], 1.0), (0, hi[0], -1.0), (1, lo[1], 1.0), (1, hi[1], -1.0)]
    size = hi - lo
    area = np.array([np.prod(np.delete(size, ax)) for ax, _, _ in walls])
    w = rng.choice(6, n_walls, p=area / area.sum())
    p_wall = rng.uniform(lo, hi, (n_walls, 3))
    n_wall = np.zeros((n_walls, 3))
    for j, (ax, v, s) in enumerate(walls):
        sel = w == j
        p_wall[sel, ax] = v
        n_wall[sel, ax] = s
    albedo = np.array([[0.8, 0.8, 0.8], [0.8, 0.8, 0.8], [0.8, 0.2, 0.2], [0.2, 0.8, 0.2], [0.7, 0.7, 0.7], [0.5, 0.5, 0.8]])
    i_wall = albedo[w] * rng.lognormal(0.0, 0.7, (n_walls, 1)) * 10.0 / max(n_walls, 1)
    # floor set with random upper-hemisphere normals (a rough surface)
    p_floor = np.column_stack([rng.uniform(lo[:2], hi[:2], (n_floor, 2)), np.full(n_floor, lo[2] + 0.01)])
    n_floor_v = rng.normal(size=(n_floor, 3))
    n_floor_v[:, 2] = np.abs(n_floor_v[:, 2])
    n_floor_v /= np.linalg.norm(n_floor_v, axis=1, keepdims=True)
    i_floor = rng.lognormal(0.0, 0.5, (n_floor, 1)) * np.array([0.6, 0.5, 0.4]) * 5.0 / max(n_floor, 1)
    return VPLSet.make(ORIENTED, np.concatenate([p_light, p_wall, p_floor]),
                       np.concatenate([n_light, n_wall, n_floor_v]), np.concatenate([i_light, i_wall, i_floor]))


def sky_vpls(n: int, rng: np.random.Generator) -> VPLSet:
    """Directional VPLs: random unit directions; a sun lobe (5% of them) 50x brighter."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    sun = np.array([0.3, 0.2, 0.93])
    sun /= np.linalg.norm(sun)
    lum = 1.0 + 50.0 * (d @ sun > 0.995)
    sky = np.where(d[:, 2:3] > 0, [0.4, 0.6, 1.0], [0.2, 0.18, 0.15])
    return VPLSet.make(DIRECTIONAL, d, intensity=sky * lum[:, None] * rng.uniform(0.5, 1.5, (n, 1)) / n)


def omni_vpls(n: int, rng: np.random.Generator) -> VPLSet:
    """Omni VPLs in 12 Gaussian clumps of different sizes and brightnesses in the room."""
    centre = rng.uniform(ROOM[0] + 0.5, ROOM[1] - 0.5, (12, 3))
    which = rng.integers(0, 12, n)
    p = centre[which] + rng.normal(size=(n, 3)) * rng.uniform(0.05, 0.8, 12)[which, None]
    return VPLSet.make(OMNI, p, intensity=rng.uniform(0.2, 1.0, (n, 3)) * rng.uniform(0.1, 3, 12)[which, None] / n)


# ----------------------------------------------------------------------------- checks
def check_tree(tree: LightTree, vpls: VPLSet, index: np.ndarray) -> None:
    """Cheap whole-tree checks run before a time is reported."""
    k = len(index)
    assert len(tree) == 2 * k - 1 and tree.root == 2 * k - 2
    np.testing.assert_allclose(tree.intensity[tree.root], vpls.intensity[index].astype(np.float64).sum(0), rtol=1e-5)
    assert np.array_equal(np.sort(tree.vpl_index), np.sort(index))
    p = vpls.position[tree.vpl_index]
    assert np.all(tree.box_min[:k] <= p) and np.all(p <= tree.box_max[:k])
    assert np.all(tree.box_min[tree.root] <= vpls.position[index]) and np.all(vpls.position[index] <= tree.box_max[tree.root])
    inner = np.arange(k, len(tree))
    assert np.all((tree.left[inner] < inner) & (tree.right[inner] < inner))


# ----------------------------------------------------------------------------- quality proxy
def box_cos_bound(lo: np.ndarray, hi: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Upper bound of cos(angle(axis, v)) over the vectors v of boxes [lo, hi] (Walter's
    rotated box). lo, hi : (m, 3); axis : (m, 3) or (3,), unit. 1 if a box holds 0."""
    axis = np.broadcast_to(axis, lo.shape)
    helper = np.where(np.abs(axis[:, :1]) > 0.9, [0.0, 1.0, 0.0], [1.0, 0.0, 0.0])
    t = np.cross(axis, helper)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    b = np.cross(axis, t)
    corners = np.stack([np.where(np.array(bits, bool), hi, lo) for bits in np.ndindex(2, 2, 2)], axis=1)  # (m, 8, 3)
    x = np.einsum("mcj,mj->mc", corners, t)
    y = np.einsum("mcj,mj->mc", corners, b)
    z = np.einsum("mcj,mj->mc", corners, axis)
    zmax = z.max(1)

    def min_sq(v):
        lo_, hi_ = v.min(1), v.max(1)
        return np.where((lo_ <= 0) & (hi_ >= 0), 0.0, np.minimum(lo_**2, hi_**2))

    def max_sq(v):
        return np.maximum(v.min(1) ** 2, v.max(1) ** 2)

    tang = np.where(zmax >= 0, min_sq(x) + min_sq(y), max_sq(x) + max_sq(y))
    den = np.sqrt(tang + zmax**2)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, np.clip(zmax / den, -1.0, 1.0), 1.0)


def node_bounds(tree: LightTree, x: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(m,) error bound of every node at a diffuse receiver (x, n); 0 at leaves."""
    lo, hi = tree.box_min.astype(np.float64), tree.box_max.astype(np.float64)
    lum = np.maximum(color.luminance(tree.intensity), 0.0)
    if tree.kind == DIRECTIONAL:
        bound = lum * np.maximum(box_cos_bound(lo, hi, n), 0.0)
    else:
        cos_r = np.maximum(box_cos_bound(lo - x, hi - x, n), 0.0)
        d2 = np.sum((np.clip(x, lo, hi) - x) ** 2, axis=1)
        g = np.ones(len(tree))
        if tree.kind == ORIENTED:
            axis = tree.cone_axis.astype(np.float64)
            cos_t = box_cos_bound(x - hi, x - lo, axis)
            cos_b = tree.cone_cos.astype(np.float64)
            sin_t, sin_b = np.sqrt(np.maximum(0, 1 - cos_t**2)), np.sqrt(np.maximum(0, 1 - cos_b**2))
            trick = np.clip(cos_t * cos_b + sin_t * sin_b, 0.0, 1.0)
            g = np.where((cos_b <= 0) | (cos_t >= cos_b), 1.0, trick)
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = np.where(d2 > 0, lum * cos_r * g / d2, np.inf)
            bound = np.where(cos_r * g * lum == 0, 0.0, bound)
    bound[tree.left < 0] = 0.0
    return bound


def exact_total(vpls: VPLSet, x: np.ndarray, n: np.ndarray) -> float:
    """Brute-force luminance at a diffuse receiver (no visibility, no ρ/π)."""
    p = vpls.position.astype(np.float64)
    lum = color.luminance(vpls.intensity)
    d = p - x
    r2 = np.sum(d * d, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        wi = np.where((vpls.kind == DIRECTIONAL)[:, None], p, d / np.sqrt(r2)[:, None])
        g = np.where(vpls.kind == DIRECTIONAL, 1.0, 1.0 / r2)
        cos_l = np.maximum(0.0, -np.sum(wi * vpls.normal, axis=1))
        g = np.where(vpls.kind == ORIENTED, g * cos_l, g)
        g = np.where((vpls.kind != DIRECTIONAL) & ~(r2 > 0), 0.0, g)
    return float(np.sum(lum * np.maximum(0.0, wi @ n) * g))


def proxy_cut_size(trees: list[LightTree], vpls: VPLSet, x: np.ndarray, n: np.ndarray, error: float = 0.02) -> int:
    """Lightcuts cut size at one receiver: refine the largest bound until all <= error·total."""
    threshold = error * exact_total(vpls, x, n)
    bounds = [node_bounds(t, x, n) for t in trees]
    heap = [(-bounds[j][t.root], j, t.root) for j, t in enumerate(trees)]
    heapq.heapify(heap)
    while heap and -heap[0][0] > threshold:
        _, j, node = heapq.heappop(heap)
        t = trees[j]
        for child in (int(t.left[node]), int(t.right[node])):
            heapq.heappush(heap, (-bounds[j][child], j, child))
    return len(heap)


def receivers(kind: int, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Random receiver points inside the room (away from the walls) with random normals."""
    x = rng.uniform(ROOM[0] + 0.3, ROOM[1] - 0.3, (count, 3))
    if kind == DIRECTIONAL:
        x[:] = 0.0
    nrm = rng.normal(size=(count, 3))
    return x, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)


def mean_cut_size(tree: LightTree, vpls: VPLSet, xs: np.ndarray, ns: np.ndarray) -> float:
    return float(np.mean([proxy_cut_size([tree], vpls, x, n) for x, n in zip(xs, ns)]))


def quality(make, k: int, seed: int, n_receivers: int = 24) -> tuple[float, float, float, float]:
    """(fast mean cut, greedy mean cut, fast build s, greedy build s) on one set."""
    rng = np.random.default_rng(seed)
    vpls = make(k, rng)
    index = np.arange(k)
    t0 = time.perf_counter()
    fast = build_tree(vpls, index, seed=seed)
    t1 = time.perf_counter()
    greedy = exact_greedy_tree(vpls, index, seed=seed)
    t2 = time.perf_counter()
    check_tree(fast, vpls, index)
    check_tree(greedy, vpls, index)
    xs, ns = receivers(int(vpls.kind[0]), n_receivers, rng)
    return mean_cut_size(fast, vpls, xs, ns), mean_cut_size(greedy, vpls, xs, ns), t1 - t0, t2 - t1


# ----------------------------------------------------------------------------- main
def time_build(make, n: int, seed: int = 0) -> float:
    vpls = make(n, np.random.default_rng(seed))
    index = np.arange(n)
    build_tree(vpls, index[: min(n, 1000)], seed=seed)  # warm-up (imports, colour-science)
    t0 = time.perf_counter()
    tree = build_tree(vpls, index, seed=seed)
    dt = time.perf_counter() - t0
    check_tree(tree, vpls, index)
    return dt


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--no-1m", action="store_true", help="skip the 1 000 000-VPL builds")
    p.add_argument("--no-quality", action="store_true", help="skip the fast-vs-greedy comparison")
    p.add_argument("--quick", action="store_true", help="a tiny run: 3 000 VPLs, one quality comparison a kind")
    args = p.parse_args()

    sizes = [3_000] if args.quick else [31_000] if args.no_1m else [31_000, 1_000_000]
    print(f"build time (fast, locally-ordered); {os.cpu_count()} cores, load average "
          f"{os.getloadavg()[0]:.2f} at the start (the machine is shared: times vary)")
    for name, make in (("oriented", room_vpls), ("directional", sky_vpls)):
        for n in sizes:
            print(f"  {name:11s} {n:>9,} VPLs: {time_build(make, n):6.2f} s", flush=True)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"  peak resident memory {peak:.0f} MB; load average now {os.getloadavg()[0]:.2f}")

    if args.no_quality:
        return
    print("quality: mean proxy cut size over 24 receivers (2% threshold), fast vs exact greedy")
    ratios = []
    sets = (("oriented", room_vpls, 2000), ("oriented", room_vpls, 1000), ("directional", sky_vpls, 2000),
            ("omni", omni_vpls, 2000))
    if args.quick:
        sets = (("oriented", room_vpls, 300), ("directional", sky_vpls, 300), ("omni", omni_vpls, 300))
    for name, make, k in sets:
        for seed in (1,) if args.quick else (1, 2):
            fast, greedy, tf, tg = quality(make, k, seed)
            ratios.append(fast / greedy)
            print(f"  {name:11s} k={k:5d} seed {seed}: fast {fast:7.1f}  greedy {greedy:7.1f}  "
                  f"ratio {fast / greedy:5.3f}   (build {tf:.2f} s vs {tg:.2f} s)", flush=True)
    print(f"  ratio fast/greedy: mean {np.mean(ratios):.3f}, max {np.max(ratios):.3f}")


if __name__ == "__main__":
    main()
