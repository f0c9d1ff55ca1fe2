#include "block.hpp"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>
#include <map>
#include <stdexcept>
#include <string>
#include <utility>

#include "block_bounds.hpp"
#include "heap.hpp"
#include "shade4.hpp"

namespace clc {

namespace {

// The refinement order: the larger E first, equal E by node id (a total order, so that the
// order depends on the cut alone, not on the history of the heap).
struct ByError {
    bool operator()(const CoherentTile::Entry& a, const CoherentTile::Entry& b) const {
        return a.error < b.error || (a.error == b.error && a.node < b.node);
    }
};
constexpr ByError by_error{};

// The block's cone of normals: no axis where the sum of its unit normals is this short, and
// its cosine lowered by this much (~1e-6 rad at 0), so that float rounding of the axis never
// excludes a normal (as tolerances.CONE_MARGIN does for the VPLs' cones).
constexpr float kMinNormalSum = 1e-6f;
constexpr float kNormalConeSlack = 1e-6f;

// The side of a block's quarters (the last row and column may be narrower: side 3 gives 2).
int64_t quarter_side(int64_t side) { return (side + 1) / 2; }

#ifdef CLC_SSE2
// A block pass's helpers, which GCC would otherwise make functions of (their state through
// memory).
#if defined(__GNUC__) || defined(__clang__)
#define CLC_INLINE inline __attribute__((always_inline))
#else
#define CLC_INLINE inline
#endif

// Four points' RGB values, contiguous (x0 y0 z0 x1 | y1 z1 x2 y2 | z2 x3 y3 z3), as three
// lanes of floats; a factor of every point's channels repeats in them as `repeat` makes it.
struct Four3 {
    __m128 v[3];
};
inline Four3 load_four(const Vec3* p) {
    const float* f = &p->x;
    return {{_mm_loadu_ps(f), _mm_loadu_ps(f + 4), _mm_loadu_ps(f + 8)}};
}
inline Four3 repeat(Vec3 f) {
    return {{_mm_setr_ps(f.x, f.y, f.z, f.x), _mm_setr_ps(f.y, f.z, f.x, f.y), _mm_setr_ps(f.z, f.x, f.y, f.z)}};
}
inline Four3 operator*(const Four3& a, const Four3& b) {
    return {{_mm_mul_ps(a.v[0], b.v[0]), _mm_mul_ps(a.v[1], b.v[1]), _mm_mul_ps(a.v[2], b.v[2])}};
}
// Channels by lanes (x, y, z of points 0..3) as the points' contiguous values.
inline Four3 interleave(__m128 x, __m128 y, __m128 z) {
    const __m128 xy_lo = _mm_unpacklo_ps(x, y), xy_hi = _mm_unpackhi_ps(x, y);  // x0 y0 x1 y1, x2 y2 x3 y3
    const __m128 zx_lo = _mm_unpacklo_ps(z, x), zx_hi = _mm_unpackhi_ps(z, x);  // z0 x0 z1 x1, z2 x2 z3 x3
    const __m128 yz_lo = _mm_unpacklo_ps(y, z), yz_hi = _mm_unpackhi_ps(y, z);  // y0 z0 y1 z1, y2 z2 y3 z3
    return {{_mm_shuffle_ps(xy_lo, zx_lo, _MM_SHUFFLE(3, 0, 1, 0)), _mm_shuffle_ps(yz_lo, xy_hi, _MM_SHUFFLE(1, 0, 3, 2)),
             _mm_shuffle_ps(zx_hi, yz_hi, _MM_SHUFFLE(3, 2, 3, 0))}};
}
// Its c-th pair of values in double (c = 0..5), as the scalar code converts each float.
inline __m128d wide(const Four3& a, int c) {
    const __m128 v = a.v[c / 2];
    return _mm_cvtps_pd(c % 2 ? _mm_movehl_ps(v, v) : v);
}
#endif

}  // namespace

struct CoherentTile::Timed {
    // `part` null: nothing timed.
    Timed(const CoherentTile& tile, uint64_t* part)
        : split_(tile.select_split_), part_(tile.sampling_ ? part : nullptr), t0_(part_ ? ticks() : 0) {}
    ~Timed() {
        if (part_) *part_ += split_.since(t0_);
    }
    Timed(const Timed&) = delete;
    Timed& operator=(const Timed&) = delete;

private:
    const SampledSplit& split_;
    uint64_t* const part_;
    const uint64_t t0_;
};

CoherentTile::CoherentTile(GatherPoints points, const int32_t* px, const int32_t* py, Materials materials,
                           VPLs vpls, const std::vector<Tree>& trees, CutParams params, int32_t block,
                           int32_t min_points, bool cubemaps, int32_t min_block)
    : CoherentTile(points, px, py, materials, std::make_shared<const Forest>(trees, vpls), params, block, min_points,
                   cubemaps, min_block) {}

CoherentTile::CoherentTile(GatherPoints points, const int32_t* px, const int32_t* py, Materials materials,
                           std::shared_ptr<const Forest> forest, CutParams params, int32_t block, int32_t min_points,
                           bool cubemaps, int32_t min_block)
    : point_count_(points.count), px_(px), py_(py), params_(params),
      block_side_(block), min_points_(min_points), min_block_(min_block), cubemaps_(cubemaps),
      cuts_(points, materials, std::move(forest), params, /*roots=*/false) {
    // Where max_cut can stop a point short of its VPLs (a cut of every leaf cannot grow), a
    // block refines for all its points up to half of it: a point the cap stops then spends the
    // other half on its own largest errors, as Lightcuts does, not all of it on its block's.
    const std::size_t leaves = (cuts_.forest().size() + cuts_.forest().trees()) / 2;  // (full binary trees)
    const bool can_stop = static_cast<std::size_t>(params.max_cut) < leaves;
    block_cut_limit_ = can_stop ? std::max<int32_t>(1, params.max_cut / 2) : params.max_cut;
    cuts_.use_rays(&rays_);
    for (int32_t s : {16, 8, 4, 2}) levels_.push_back(s);
    for (int32_t s = block; s > 16; s /= 2) levels_.push_back(s);
    std::sort(levels_.begin(), levels_.end(), std::greater<int32_t>());
    levels_.erase(std::unique(levels_.begin(), levels_.end()), levels_.end());
    built_.assign(points.count * levels_.size(), 0);
}

void CoherentTile::init_geometry(Block& b) const {
    BlockGeometry& g = b.geo;
    g = BlockGeometry{};
    const float inf = INFINITY;
    g.points = {{inf, inf, inf}, {-inf, -inf, -inf}};
    g.wo = g.points;
    Vec3 sum{0.f, 0.f, 0.f};
    g.exponent_min = inf;
    g.exponent_max = 0.f;
    g.cos_view_min = 1.f;
    for (uint32_t i : b.pts) {
        const Receiver& r = cuts_.receiver(i);  // (the tile's copy: the caller's arrays may change)
        const Vec3 x = r.x, n = r.n.axis();
        g.points = {{fmin(g.points.lo.x, x.x), fmin(g.points.lo.y, x.y), fmin(g.points.lo.z, x.z)},
                    {fmax(g.points.hi.x, x.x), fmax(g.points.hi.y, x.y), fmax(g.points.hi.z, x.z)}};
        sum = sum + n;
        const Vec3 kd = r.mat.kd, ks = r.mat.ks;
        g.diffuse_max = {fmax(g.diffuse_max.x, kd.x), fmax(g.diffuse_max.y, kd.y), fmax(g.diffuse_max.z, kd.z)};
        if (max_component(ks) > 0.f) {
            const Vec3 wo = r.wo;
            g.glossy = true;
            g.specular_max = {fmax(g.specular_max.x, ks.x), fmax(g.specular_max.y, ks.y), fmax(g.specular_max.z, ks.z)};
            g.exponent_min = fmin(g.exponent_min, r.mat.exponent);
            g.exponent_max = fmax(g.exponent_max, r.mat.exponent);
            g.cos_view_min = fmin(g.cos_view_min, fmax(params_.shading.min_cos_view, dot(n, wo)));
            g.wo = {{fmin(g.wo.lo.x, wo.x), fmin(g.wo.lo.y, wo.y), fmin(g.wo.lo.z, wo.z)},
                    {fmax(g.wo.hi.x, wo.x), fmax(g.wo.hi.y, wo.y), fmax(g.wo.hi.z, wo.z)}};
        }
    }
    // Normals that (nearly) cancel have no axis: the cone is the sphere.
    const float len = length(sum);
    const bool axis = len > kMinNormalSum;
    g.normal_axis = axis ? sum * (1.f / len) : Vec3{0.f, 0.f, 1.f};
    g.normal_cos = axis ? 1.f : -1.f;
    g.normal = frame(g.normal_axis);
    b.fields.clear();
#ifdef CLC_SSE2
    if (!g.glossy) {  // the receivers' fields that shade4_lanes() reads, each a row of n
        const std::size_t n = b.pts.size();
        b.fields.resize(kReceiverFields * n);
        for (std::size_t k = 0; k < n; ++k) {
            const Receiver& q = cuts_.receiver(b.pts[k]);
            for (int f = 0; f < kReceiverFields; ++f) b.fields[f * n + k] = receiver_field(q, f);
        }
    }
#endif
    if (axis)
        for (uint32_t i : b.pts) g.normal_cos = fmin(g.normal_cos, dot(g.normal_axis, cuts_.receiver(i).n.axis()));
    g.normal_cos = g.normal_cos >= 1.f ? 1.f - kNormalConeSlack : g.normal_cos - kNormalConeSlack;
    if (g.normal_cos <= 0.f) g.normal_cos = -1.f;
    b.cube.reset();
    // The coherence test's sample: the points nearest the block's corners and centre. The
    // block's points lie in its square, so |dx|, |dy| < side < 2^31: dx^2 + dy^2 < 2^63.
    const int64_t last = b.side - 1, half = b.side / 2;
    const std::array<std::pair<int64_t, int64_t>, 5> targets{
        {{0, 0}, {last, 0}, {0, last}, {last, last}, {half, half}}};
    b.samples.clear();
    for (const auto& [tx, ty] : targets) {
        uint32_t best = 0;
        int64_t best_d = INT64_MAX;
        for (std::size_t k = 0; k < b.pts.size(); ++k) {
            const int64_t dx = px_[b.pts[k]] - (b.x0 + tx), dy = py_[b.pts[k]] - (b.y0 + ty);
            if (dx * dx + dy * dy < best_d) best_d = dx * dx + dy * dy, best = static_cast<uint32_t>(k);
        }
        if (std::find(b.samples.begin(), b.samples.end(), best) == b.samples.end()) b.samples.push_back(best);
    }
}

uint32_t CoherentTile::new_slot(Block& b) {
    const std::size_t n = b.pts.size();
    if (!b.free_slots.empty()) {
        const uint32_t s = b.free_slots.back();
        b.free_slots.pop_back();
        return s;
    }
    const auto s = static_cast<uint32_t>(b.mgv.size() / n);
    b.mgv.resize(b.mgv.size() + n);
    return s;
}

Vec3 CoherentTile::block_upper(Block& b, int32_t node) {
    // A block of one point: that point's own bound, tighter than box-to-box, as in
    // LightcutsTile (then E is the point's own error bound: one-point blocks are Lightcuts).
    if (b.pts.size() == 1) return cuts_.entry(b.pts[0], node, {0.f, 0.f, 0.f}).upper;
    const Node& d = cuts_.forest()[node];
    if (cubemaps_ && b.geo.glossy && !b.cube) {
        b.cube = std::make_unique<Cubemap>();
        build_cubemap(*b.cube, b.geo);
        ++stats_.cubemaps_built;
        cuts_.counters_mut().bound_evals += Cubemap::kCells;
    }
    const ClusterBounds& c = d.bounds();
    const Vec3 m = block_material_bound(c, b.geo, b.cube.get());
    const float g = block_geometric_bound(c, b.geo, params_.shading);
    ++cuts_.counters_mut().bound_evals;
    return cluster_upper(m, g, d.intensity);
}

std::vector<Vec3> CoherentTile::block_uppers_of(const std::vector<uint32_t>& points,
                                                const std::vector<int32_t>& nodes) {
    Block b;
    b.x0 = b.y0 = 0, b.side = 1;  // (read by the coherence test's sample only)
    b.pts = points;
    init_geometry(b);
    std::vector<Vec3> out;
    for (int32_t node : nodes) out.push_back(block_upper(b, node));
    return out;
}

// block_upper() of clusters a and c, the same floats: their box-cosine bounds four at a time
// for a diffuse block (a glossy one's material bound has more boxes, and its own path).
void CoherentTile::block_uppers(Block& b, int32_t a, int32_t c, Vec3 out[2]) {
    if (b.pts.size() == 1 || b.geo.glossy) {
        out[0] = block_upper(b, a), out[1] = block_upper(b, c);
        return;
    }
    const Forest& forest = cuts_.forest();
    const Node* const node[2] = {&forest[a], &forest[c]};
    float cos[4];
    block_box_cos_bounds2(node[0]->bounds(), node[1]->bounds(), b.geo, cos);
    for (int k = 0; k < 2; ++k) {
        const ClusterBounds& cb = node[k]->bounds();
        const Vec3 m = block_material_bound(cb, b.geo, nullptr, &cos[2 * k]);
        const float g = block_geometric_bound(cb, b.geo, params_.shading, &cos[2 * k + 1]);
        out[k] = cluster_upper(m, g, node[k]->intensity);
    }
    cuts_.counters_mut().bound_evals += 2;
}

// E = max_p max(L^_p, Y(U_B) - L^_p) over the block's points.
float CoherentTile::block_error(Block& b, int32_t node, uint32_t slot, Vec3* upper) {
    *upper = block_upper(b, node);
    return block_error(b, node, slot, *upper);
}

// The same for a known U_B: four points at a time in SSE lanes, each lane the scalar's
// operations (the maximum does not depend on the order; of equal values only a zero's sign
// could, which no comparison sees).
float CoherentTile::block_error(const Block& b, int32_t node, uint32_t slot, Vec3 upper) const {
    const Vec3 intensity = cuts_.forest()[node].intensity;
    const Vec3 w = params_.luminance;
    const float yu = dot(upper, w);
    const std::size_t n = b.pts.size();
    const Vec3* mgv = &b.mgv[slot * n];
    float e = 0.f;
    std::size_t k = 0;
#ifdef CLC_SSE2
    if (n >= 4) {
        const __m128 ix = _mm_set1_ps(intensity.x), iy = _mm_set1_ps(intensity.y), iz = _mm_set1_ps(intensity.z);
        const __m128 wx = _mm_set1_ps(w.x), wy = _mm_set1_ps(w.y), wz = _mm_set1_ps(w.z), u = _mm_set1_ps(yu);
        static_assert(sizeof(Vec3) == 3 * sizeof(float), "four estimates are 12 contiguous floats");
        __m128 lanes = _mm_setzero_ps();
        for (; k + 4 <= n; k += 4) {
            const float* f = &mgv[k].x;  // x0 y0 z0 x1 | y1 z1 x2 y2 | z2 x3 y3 z3
            const __m128 a0 = _mm_loadu_ps(f), a1 = _mm_loadu_ps(f + 4), a2 = _mm_loadu_ps(f + 8);
            const __m128 xy = _mm_shuffle_ps(a1, a2, _MM_SHUFFLE(2, 1, 3, 2));  // x2 y2 x3 y3
            const __m128 yz = _mm_shuffle_ps(a0, a1, _MM_SHUFFLE(1, 0, 2, 1));  // y0 z0 y1 z1
            const __m128 x = _mm_shuffle_ps(a0, xy, _MM_SHUFFLE(2, 0, 3, 0));
            const __m128 y = _mm_shuffle_ps(yz, xy, _MM_SHUFFLE(3, 1, 2, 0));
            const __m128 z = _mm_shuffle_ps(yz, a2, _MM_SHUFFLE(3, 0, 3, 1));
            const __m128 est = _mm_add_ps(_mm_add_ps(_mm_mul_ps(_mm_mul_ps(x, ix), wx), _mm_mul_ps(_mm_mul_ps(y, iy), wy)),
                                          _mm_mul_ps(_mm_mul_ps(z, iz), wz));
            lanes = _mm_max_ps(lanes, _mm_max_ps(est, _mm_sub_ps(u, est)));  // fmax(a, b) = a > b ? a : b
        }
        alignas(16) float l[4];
        _mm_store_ps(l, lanes);
        e = fmax(fmax(l[0], l[1]), fmax(l[2], l[3]));
    }
#endif
    for (; k < n; ++k) {
        const float est = dot(mgv[k] * intensity, w);
        e = fmax(e, fmax(est, yu - est));
    }
    return e;
}

// E from every point's own bound: the largest per-point error max(L^_p, Y(U_p) - L^_p), or
// +inf as soon as one exceeds `limit` (the caller keeps its E then).
float CoherentTile::tight_error(Block& b, const Entry& e, float limit) {
    const std::size_t n = b.pts.size();
    const Vec3 intensity = cuts_.forest()[e.node].intensity;
    // A point's error is at least its estimate: one above the limit answers without a bound.
    for (std::size_t k = 0; k < n; ++k)
        if (dot(b.mgv[e.slot * n + k] * intensity, params_.luminance) > limit) return INFINITY;
    float error = 0.f;
    for (std::size_t k = 0; k < n; ++k) {
        const float key = cuts_.entry(b.pts[k], e.node, b.mgv[e.slot * n + k]).key;
        if (key > limit) return INFINITY;
        error = fmax(error, key);
    }
    return error;
}

// T at the smallest of the block's estimates L (b.L, or b.L_hi ahead of answers): T grows with Y(L).
float CoherentTile::threshold_min(const Block& b, const std::vector<double>& L) const {
    double y = INFINITY;
    for (std::size_t k = 0; k < b.pts.size(); ++k) y = std::min(y, cuts_.luminance_double(&L[3 * k]));
    return cuts_.threshold(static_cast<float>(y));
}

// Coherence test: does every sampled point need this refinement (its own error > T)?
bool CoherentTile::coherent(Block& b, const Entry& e) {
    for (uint32_t k : b.samples)
        if (!needs(b, e, k, cuts_.threshold_at(&b.L[3 * k]))) return false;
    return true;
}

// Does sampled point k need cluster e, its own error bound above `threshold`?
bool CoherentTile::needs(Block& b, const Entry& e, uint32_t k, float threshold) {
    return cuts_.needs(b.pts[k], e.node, b.mgv[e.slot * b.pts.size() + k], threshold);
}

void CoherentTile::record_built(const Block& b, int64_t child_side) {
    const std::size_t levels = levels_.size();
    for (std::size_t l = 0; l < levels; ++l)
        if (levels_[l] <= b.side && levels_[l] > child_side)
            for (uint32_t i : b.pts) built_[i * levels + l] = b.cut;
}

// The block's points leave it: finished (active = false) or continuing as per-point
// Lightcuts. Their cut keeps the block's clusters with their own estimates. A finished
// point's error under the block bound U_B is within its T (E <= T(min L)) except for glossy
// clusters whose E came from per-point bounds (tight): those get the point's own bound. The
// other clusters stay in one SharedCut of the block (by E, with the block's estimates), which
// a continuing point reads from, evaluating its own bounds only as the clusters come first
// (LightcutsTile::refine): no per-point copy of the block's cut.
void CoherentTile::hand_off(Block& b, bool active) {
    record_built(b, 1);
    const std::size_t n = b.pts.size();
    auto shared = std::make_shared<SharedCut>();
    shared->points = n;
    shared->point = b.pts;
    shared->clusters.reserve(b.heap.size());
    for (const Entry& e : b.heap)
        if (active || !e.tight) shared->clusters.push_back({e.error, e.node, e.upper, e.slot});
    // First the cluster a point's heap would take first (CutEntry's order, which refine
    // compares the view's clusters with).
    const auto key = [](const SharedCut::Cluster& c) { return CutEntry{c.error, c.node, {}, {}}; };
    std::sort(shared->clusters.begin(), shared->clusters.end(),
              [&](const SharedCut::Cluster& a, const SharedCut::Cluster& c) { return key(c) < key(a); });
    shared->mgv = std::move(b.mgv);  // the block ends here
    std::shared_ptr<const SharedCut> view;  // none for a cut without such clusters
    if (!shared->clusters.empty()) view = shared;
    for (std::size_t k = 0; k < n; ++k) {
        std::vector<CutEntry> heap;
        if (!active) {
            const Timed timed(*this, &select_split_.bounds);
            for (const Entry& e : b.heap)
                if (e.tight) heap.push_back(cuts_.entry(b.pts[k], e.node, shared->mgv[e.slot * n + k]));
        }
        const Timed timed(*this, active ? &excluded_ : nullptr);  // an active point refines at once
        cuts_.seed(b.pts[k], std::move(heap), view, static_cast<uint32_t>(k), &b.L[3 * k], b.cut, active);
    }
    if (active) stats_.points_handed_off += static_cast<int64_t>(n);
}

// Four blocks of half the side; each cluster's error is re-estimated for the smaller
// block only if its old value exceeds the smaller block's T(min L) (paper eq. 1).
void CoherentTile::split(std::vector<Block>& out, Block&& b) {
    ++stats_.blocks_split;
    const int64_t h = quarter_side(b.side);
    record_built(b, h);
    const std::size_t n = b.pts.size();
    for (int q = 0; q < 4; ++q) {
        Block c;
        c.x0 = b.x0 + (q % 2) * h;
        c.y0 = b.y0 + (q / 2) * h;
        c.side = h;
        std::vector<std::size_t> local;
        local.reserve(n);
        for (std::size_t k = 0; k < n; ++k) {
            const int64_t x = px_[b.pts[k]], y = py_[b.pts[k]];
            if (x >= c.x0 && x < c.x0 + h && y >= c.y0 && y < c.y0 + h) local.push_back(k);
        }
        if (local.empty()) continue;
        const std::size_t m = local.size();
        c.pts.reserve(m);
        c.L.reserve(3 * m);
        c.heap.reserve(b.heap.size() + 2);
        for (std::size_t k : local) {
            c.pts.push_back(b.pts[k]);
            c.L.insert(c.L.end(), {b.L[3 * k], b.L[3 * k + 1], b.L[3 * k + 2]});
        }
        c.cut = b.cut;
        {
            const Timed timed(*this, &select_split_.bounds);
            init_geometry(c);
        }
        const float t_min = threshold_min(c, c.L);
        // Room for the quarter's refinements too: a slot a refinement (new_slot), each growth a
        // copy of every estimate so far.
        c.mgv.reserve(2 * b.heap.size() * m);
        c.mgv.resize(b.heap.size() * m);
        std::vector<uint32_t> stale;  // eq. 1: the clusters whose E exceeds the quarter's T(min L)
        for (std::size_t e = 0; e < b.heap.size(); ++e) {
            Entry entry = b.heap[e];
            for (std::size_t j = 0; j < m; ++j) c.mgv[e * m + j] = b.mgv[entry.slot * n + local[j]];
            entry.slot = static_cast<uint32_t>(e);
            if (entry.error > t_min) stale.push_back(static_cast<uint32_t>(e));
            c.heap.push_back(entry);
        }
        {
            // Their E re-estimated for the quarter, two U_B at a time; the old E stays a valid
            // bound, the smaller is kept.
            const Timed timed(*this, &select_split_.bounds);
            for (std::size_t s = 0; s < stale.size(); s += 2) {
                Entry* const e[2] = {&c.heap[stale[s]], s + 1 < stale.size() ? &c.heap[stale[s + 1]] : nullptr};
                Vec3 upper[2];
                if (e[1]) block_uppers(c, e[0]->node, e[1]->node, upper);
                else upper[0] = block_upper(c, e[0]->node);
                for (int k = 0; k < 2 && e[k]; ++k) {
                    const float fresh = block_error(c, e[k]->node, e[k]->slot, upper[k]);
                    if (fresh < e[k]->error) *e[k] = {fresh, e[k]->node, upper[k], e[k]->slot, false};
                }
            }
        }
        std::make_heap(c.heap.begin(), c.heap.end(), by_error);
        select(out, std::move(c));
    }
}

// Next step of a block: finish, split, or refine its worst cluster for all its points.
void CoherentTile::undefer(Block& b) {
    for (const Entry& e : b.deferred) heap_push(b.heap, e, by_error);
    b.deferred.clear();
}

// Is there a cluster to refine for the whole block? Clusters above T(min L) that some sampled
// point does not need are set aside until the top one is needed by every sampled point:
// true, it is on top; or none is left, or the deferral limit is reached: false. A loose
// glossy E is first tightened to the largest per-point error, if that is within T(min L): the
// cluster is then done for the block; a point above it makes the cluster incoherent as it is.
bool CoherentTile::coherent_top(Block& b, float t_min) {
    const Timed timed(*this, &select_split_.bounds);
    while (!b.heap.empty() && b.cut < block_cut_limit_ && b.heap.front().error > t_min &&
           b.deferred.size() <= kMaxDeferred) {
        if (coherent(b, b.heap.front())) return true;
        Entry e = heap_pop(b.heap, by_error);
        const float tight = b.geo.glossy && !e.tight ? tight_error(b, e, t_min) : INFINITY;
        if (tight <= t_min) {
            e.error = fmin(e.error, tight);
            e.tight = true;
            heap_push(b.heap, e, by_error);
        } else {
            b.deferred.push_back(e);
        }
    }
    return false;
}

void CoherentTile::select(std::vector<Block>& out, Block&& b) {
    const float t_min = threshold_min(b, b.L);  // (nothing below changes L before the hand-off)
    if (coherent_top(b, t_min)) {
        refine(b);
        while (surely_refines(b)) refine(b);
        out.push_back(std::move(b));
        return;
    }
    const bool incoherent = !b.deferred.empty() && b.cut < params_.max_cut;
    undefer(b);
    const bool limited = b.cut >= block_cut_limit_ && b.cut < params_.max_cut && !b.heap.empty() &&
                         b.heap.front().error > t_min;  // (not finished at the limit)
    if (limited) {
        hand_off(b, true);
    } else if (!incoherent) {  // finished: every cluster within T(min L), or the cut is full
        hand_off(b, false);
    } else if (static_cast<int32_t>(b.pts.size()) < min_points_ || b.side == 1 || quarter_side(b.side) < min_block_) {
        // (a block of one pixel cannot split: its quarter would be itself again, forever. The
        // renderer has one point a pixel; a direct caller of the core may give a pixel several.
        // Quarters narrower than min_block are not made: small blocks cost more than they share.)
        hand_off(b, true);
    } else {
        split(out, std::move(b));  // the quarters select() themselves
    }
}

// Replace the worst cluster by its children for every point: the one sharing the
// representative keeps the per-point M*G*V (its E is known: it joins the heap at once); the
// other needs one shadow ray a point.
void CoherentTile::refine(Block& b) {
    InFlight r{heap_pop(b.heap, by_error), -1, -1, 0, {}, 0.f};
    const Forest& forest = cuts_.forest();
    const Node& p = forest[r.parent.node];
    // The child that shares the parent's representative, left or right (the tree's layout
    // guarantees exactly one does: the binding checks it, and LightcutsTile::refine tests the
    // left child alone).
    if (forest[p.left].rep != p.rep && forest[p.right].rep != p.rep)
        throw std::invalid_argument("tree " + std::to_string(forest.tree_of(r.parent.node)) + ", node " +
                                    std::to_string(forest.local(r.parent.node)) +
                                    ": neither child shares its representative");
    r.share = forest[p.left].rep == p.rep ? p.left : p.right;
    r.other = r.share == p.left ? p.right : p.left;
    r.other_slot = new_slot(b);
    const bool first = b.pending.empty();
    b.ray.resize(b.ray.size() + b.pts.size());
    b.L_hi.resize(3 * b.pts.size());
    float other_max;
    {
        const Timed timed(*this, &select_split_.shading);
        other_max = shade(b, r, first);
    }
    b.cut += 1;
    const Timed timed(*this, &select_split_.bounds);  // (and the heap push, a small part)
    const bool share_inner = !forest[r.share].is_leaf(), other_inner = !forest[r.other].is_leaf();
    Vec3 upper[2];  // U_B of the shared child and of the other
    if (share_inner && other_inner) block_uppers(b, r.share, r.other, upper);
    else if (share_inner) upper[0] = block_upper(b, r.share);
    else if (other_inner) upper[1] = block_upper(b, r.other);
    if (share_inner) {
        Entry e{0.f, r.share, upper[0], r.parent.slot};
        e.error = block_error(b, r.share, r.parent.slot, e.upper);
        heap_push(b.heap, e, by_error);
    }
    if (other_inner) {
        // E = max_p max(L^_p, Y(U_B) - L^_p) <= max(max_p L^_p(visible), Y(U_B)) for any
        // answers; bound() takes E from this U_B once they are in.
        r.other_upper = upper[1];
        r.other_hi = fmax(other_max, dot(r.other_upper, params_.luminance));
    }
    b.pending.push_back(r);
    ++stats_.blocks_refined;
    ++cuts_.counters_mut().refinements;
}

namespace {

// A refinement's pass over a block's n points (CoherentTile::shade): each point's estimate L
// and L_hi (double, (n, 3)) as in LightcutsTile::refine, the other child's M*G (0 where no
// ray) and its shadow ray (-1 for none).
struct BlockPass {
    ShadowRays& rays;
    int64_t& shadow_rays;  // the count of the rays set up
    std::size_t n = 0;
    bool first = false;       // no refinement in flight: L_hi starts from L
    bool share_left = false;  // the children join the estimate left first
    Vec3 i_parent{}, i_share{}, i_other{}, luminance{};
    const Vec3* mgv_parent = nullptr;  // the parent's M*G*V at each point
    Vec3* mgv_other = nullptr;
    double *L = nullptr, *L_hi = nullptr;
    int64_t* ray = nullptr;
    float other_max = 0.f;  // the other child's largest visible estimate (luminance)

    // Point k, the other child's M*G, ray direction and tfar in lane j of `s`; `o` its ray's
    // origin.
    void point(std::size_t k, const Shading4& s, int j, Vec3 o) {
        double* l = &L[3 * k];
        double* hi = &L_hi[3 * k];
        if (first) hi[0] = l[0], hi[1] = l[1], hi[2] = l[2];
        const Vec3 mgv = mgv_parent[k];
        const Vec3 est = mgv * i_parent;
        subtract(l, est);
        subtract(hi, est);
        Vec3 mg = s.mg_of(j);
        const Vec3 own = mg * i_other;
        ray[k] = -1;
        if (max_component(own) > 0.f) {
            ray[k] = rays.push(o, s.dir_of(j), s.tfar[j]);
            ++shadow_rays;
            other_max = fmax(other_max, dot(own, luminance));
        } else {
            mg = {0.f, 0.f, 0.f};
        }
        mgv_other[k] = mg;
        const Vec3 shared = mgv * i_share;
        if (share_left) add(l, shared), add(hi, shared);
        if (ray[k] >= 0) add(hi, own);
        if (!share_left) add(l, shared), add(hi, shared);
    }
};

#ifdef CLC_SSE2
// The same pass four points at a time: each value the scalar point()'s operations in the
// same order, in lanes; their RGB values contiguous, so that no lane is packed.
struct BlockPass4 {
    BlockPass& p;
    const float* origin;  // the rays' origins as rows (3, n), or null (read from the receivers)
    Four3 i_parent, i_share, i_other;
    __m128 y_max = _mm_setzero_ps();

    BlockPass4(BlockPass& pass, const float* origin_rows)
        : p(pass), origin(origin_rows), i_parent(repeat(pass.i_parent)), i_share(repeat(pass.i_share)),
          i_other(repeat(pass.i_other)) {}

    // Points k..k+3, the other child's M*G, ray directions and tfar in lanes (`s`, from lane
    // j0 on); `four` their receivers where there are no rows of origins.
    template <class S>
    CLC_INLINE void group(std::size_t k, const S& s, int j0, const Receiver* const* four) {
        // own = M*G * I_other; a ray where max_component(own) > 0, else M*G is 0.
        __m128 mg[3], own[3];
        for (int c = 0; c < 3; ++c) mg[c] = _mm_loadu_ps(s.mg[c] + j0);
        own[0] = _mm_mul_ps(mg[0], _mm_set1_ps(p.i_other.x));
        own[1] = _mm_mul_ps(mg[1], _mm_set1_ps(p.i_other.y));
        own[2] = _mm_mul_ps(mg[2], _mm_set1_ps(p.i_other.z));
        const __m128 sent = _mm_cmpgt_ps(_mm_max_ps(own[0], _mm_max_ps(own[1], own[2])), _mm_setzero_ps());
        const Four3 mg_kept = interleave(_mm_and_ps(sent, mg[0]), _mm_and_ps(sent, mg[1]), _mm_and_ps(sent, mg[2]));
        for (int c = 0; c < 3; ++c) _mm_storeu_ps(&p.mgv_other[k].x + 4 * c, mg_kept.v[c]);
        estimates(k, mg_kept);
        // dot(own, luminance) of the lit points, +0 elsewhere (all are >= +0: their largest is
        // the scalar loop's, whatever the order).
        const __m128 y = _mm_add_ps(_mm_add_ps(_mm_mul_ps(own[0], _mm_set1_ps(p.luminance.x)),
                                               _mm_mul_ps(own[1], _mm_set1_ps(p.luminance.y))),
                                    _mm_mul_ps(own[2], _mm_set1_ps(p.luminance.z)));
        y_max = _mm_max_ps(y_max, _mm_and_ps(sent, y));
        const int sent_bits = _mm_movemask_ps(sent);
        if (sent_bits == 0xf && origin) return rays4(k, s, j0);  // the usual case
        for (int j = 0; j < 4; ++j) {
            p.ray[k + j] = -1;
            if (!(sent_bits >> j & 1)) continue;
            const std::size_t q = k + static_cast<std::size_t>(j);
            const Vec3 o = origin ? Vec3{origin[q], origin[p.n + q], origin[2 * p.n + q]} : four[j]->origin;
            p.ray[q] = p.rays.push(o, {s.dir[0][j0 + j], s.dir[1][j0 + j], s.dir[2][j0 + j]}, s.tfar[j0 + j]);
            ++p.shadow_rays;
        }
    }

    // L and L_hi of points k..k+3: the parent's estimate leaves, the shared child's joins, and
    // the other's (`mg_kept`, 0 where no ray: x + 0 is x) joins L_hi.
    CLC_INLINE void estimates(std::size_t k, const Four3& mg_kept) {
        const Four3 parent_mgv = load_four(p.mgv_parent + k);
        const Four3 est = parent_mgv * i_parent, shared = parent_mgv * i_share;
        const Four3 own_sent = mg_kept * i_other;
        double* L = &p.L[3 * k];
        double* hi = &p.L_hi[3 * k];
        for (int c = 0; c < 6; ++c) {
            const __m128d e = wide(est, c), sh = wide(shared, c), o = wide(own_sent, c);
            const __m128d l = _mm_loadu_pd(L + 2 * c);
            __m128d h = p.first ? l : _mm_loadu_pd(hi + 2 * c);
            h = _mm_sub_pd(h, e);
            h = p.share_left ? _mm_add_pd(_mm_add_pd(h, sh), o) : _mm_add_pd(_mm_add_pd(h, o), sh);
            _mm_storeu_pd(L + 2 * c, _mm_add_pd(_mm_sub_pd(l, e), sh));
            _mm_storeu_pd(hi + 2 * c, h);
        }
    }

    // Four lit points' rays, their origins from the rows: one store a field.
    template <class S>
    CLC_INLINE void rays4(std::size_t k, const S& s, int j0) {
        const ShadowRays::Four to = p.rays.push4();
        const Four3 o = interleave(_mm_loadu_ps(origin + k), _mm_loadu_ps(origin + p.n + k),
                                   _mm_loadu_ps(origin + 2 * p.n + k));
        const Four3 d = interleave(_mm_loadu_ps(s.dir[0] + j0), _mm_loadu_ps(s.dir[1] + j0), _mm_loadu_ps(s.dir[2] + j0));
        for (int c = 0; c < 3; ++c) _mm_storeu_ps(to.origin + 4 * c, o.v[c]), _mm_storeu_ps(to.direction + 4 * c, d.v[c]);
        _mm_storeu_ps(to.tfar, _mm_loadu_ps(s.tfar + j0));
        for (int j = 0; j < 4; ++j) p.ray[k + j] = to.first + j;
        p.shadow_rays += 4;
    }

    float max_estimate() const {
        alignas(16) float y4[4];
        _mm_store_ps(y4, y_max);
        float m = 0.f;
        for (float y : y4) m = fmax(m, y);
        return m;
    }
};
#endif

}  // namespace

// A refinement's pass over the block's points (BlockPass): the other child's M*G and shadow
// ray (into the block's last n ray slots), and every point's estimate as in
// LightcutsTile::refine, in the same order and in double: the parent's leaves it; the children
// join it left first, the shared one now and the other when its ray is answered (consume());
// L_hi as if every ray is unoccluded (`first`: no refinement in flight, L_hi starts from L).
// Returns the other child's largest visible estimate (luminance).
float CoherentTile::shade(Block& b, const InFlight& r, bool first) {
    const Forest& forest = cuts_.forest();
    const Node& p = forest[r.parent.node];
    const Node& other = forest[r.other];
    const std::size_t n = b.pts.size();
    BlockPass pass{rays_, cuts_.counters_mut().shadow_rays};
    pass.n = n;
    pass.first = first;
    pass.share_left = r.share == p.left;
    pass.i_parent = p.intensity;
    pass.i_share = forest[r.share].intensity;
    pass.i_other = other.intensity;
    pass.luminance = params_.luminance;
    pass.mgv_parent = &b.mgv[r.parent.slot * n];
    pass.mgv_other = &b.mgv[r.other_slot * n];
    pass.L = b.L.data();
    pass.L_hi = b.L_hi.data();
    pass.ray = b.ray.data() + b.ray.size() - n;
    Shading4 lanes;
    const Receiver* four[4];
    std::size_t k = 0;
#ifdef CLC_SSE2
    BlockPass4 pass4(pass, b.fields.empty() ? nullptr : &b.fields[kOriginX * n]);
    if (pass4.origin) {  // a diffuse block: its points' fields as rows
#ifdef __AVX__
        ShadingLanes<8> eight;  // eight points' shading in the x86-64-v3 build's lanes
        for (; k + 8 <= n; k += 8) {
            shade_lanes<Lanes8>(FieldLanes<Lanes8>{&b.fields[k], n}, other, params_.shading, params_.ray_offset,
                                false, eight);
            pass4.group(k, eight, 0, four);
            pass4.group(k + 4, eight, 4, four);
        }
#endif
        for (; k + 4 <= n; k += 4) {
            shade4_lanes(FieldLanes<Lanes4>{&b.fields[k], n}, other, params_.shading, params_.ray_offset, false, lanes);
            pass4.group(k, lanes, 0, four);
        }
    } else {
        for (; k + 4 <= n; k += 4) {
            for (std::size_t q = 0; q < 4; ++q) four[q] = &cuts_.receiver(b.pts[k + q]);
            shade4(four, other, params_.shading, params_.ray_offset, !b.geo.glossy, lanes);
            pass4.group(k, lanes, 0, four);
        }
    }
    pass.other_max = pass4.max_estimate();
#endif
    for (; k < n; ++k) {
        const std::size_t j = k % 4;
        if (j == 0) {  // the other child's M*G and rays at the next four points (the last repeated)
            for (std::size_t q = 0; q < 4; ++q) four[q] = &cuts_.receiver(b.pts[std::min(k + q, n - 1)]);
            shade4(four, other, params_.shading, params_.ray_offset, !b.geo.glossy, lanes);
        }
        pass.point(k, lanes, static_cast<int>(j), four[j]->origin);
    }
    return pass.other_max;
}

// With refinements in flight, is the block's next step to refine its top cluster whatever the
// answers? Then select() would do so once they are in: the top stays on top (no cluster in
// flight can get a larger E), stays above T(min L) at the largest possible estimates, and
// every sampled point needs it there too.
bool CoherentTile::surely_refines(Block& b) {
    if (b.heap.empty() || b.cut >= block_cut_limit_) return false;
    const Timed timed(*this, &select_split_.bounds);
    const Entry& top = b.heap.front();
    for (const InFlight& r : b.pending)
        if (!cuts_.forest()[r.other].is_leaf() && !by_error(Entry{r.other_hi, r.other, {}, 0}, top)) return false;
    if (!(top.error > threshold_min(b, b.L_hi) * kAheadMargin)) return false;
    for (uint32_t k : b.samples)
        if (!needs(b, top, k, cuts_.threshold_at(&b.L_hi[3 * k]) * kAheadMargin)) return false;
    return true;
}

// Estimate phase: the other children's visibility; their estimates join the points' (the
// shared children's joined at refine()).
void CoherentTile::consume(Block& b, const uint8_t* occluded) {
    const std::size_t n = b.pts.size();
    const int64_t* ray = b.ray.data();
    for (const InFlight& r : b.pending) {
        const Vec3 i_other = cuts_.forest()[r.other].intensity;
        Vec3* mgv = &b.mgv[r.other_slot * n];
        const auto one = [&](std::size_t k) {
            if (ray[k] < 0) return;  // nothing to see: its estimate is 0
            if (occluded[ray[k]]) {
                mgv[k] = {0.f, 0.f, 0.f};
                return;
            }
            add(&b.L[3 * k], mgv[k] * i_other);
        };
        std::size_t k = 0;
#ifdef CLC_SSE2
        // Four lit points whose rays are consecutive (push4's): their answers in one load, then
        // as shade() does, an occluded point's M*G 0 and its estimate + 0 (x + 0 is x). A
        // refinement's rays increase with k, so ray[k + 3] == ray[k] + 3 means all four are lit.
        const Four3 i_four = repeat(i_other);
        for (; k + 4 <= n; k += 4) {
            if (ray[k] < 0 || ray[k + 3] != ray[k] + 3) {
                for (std::size_t q = k; q < k + 4; ++q) one(q);
                continue;
            }
            int32_t answers;
            std::memcpy(&answers, occluded + ray[k], 4);
            const __m128i bytes = _mm_cvtsi32_si128(answers), z = _mm_setzero_si128();
            const __m128 seen = _mm_castsi128_ps(_mm_cmpeq_epi32(_mm_unpacklo_epi16(_mm_unpacklo_epi8(bytes, z), z), z));
            const Four3 keep = interleave(seen, seen, seen);
            Four3 mg = load_four(mgv + k);
            for (int c = 0; c < 3; ++c) _mm_storeu_ps(&mgv[k].x + 4 * c, mg.v[c] = _mm_and_ps(keep.v[c], mg.v[c]));
            const Four3 est = mg * i_four;
            double* L = &b.L[3 * k];
            for (int c = 0; c < 6; ++c) _mm_storeu_pd(L + 2 * c, _mm_add_pd(_mm_loadu_pd(L + 2 * c), wide(est, c)));
        }
#endif
        for (; k < n; ++k) one(k);
        ray += n;
    }
}

// Error phase: block errors of the other children; leaves are exact and leave the heap.
void CoherentTile::bound(Block& b) {
    if (b.pending.empty()) return;
    const Forest& forest = cuts_.forest();
    for (const InFlight& r : b.pending) {
        if (forest[r.share].is_leaf()) b.free_slots.push_back(r.parent.slot);
        if (forest[r.other].is_leaf()) {
            b.free_slots.push_back(r.other_slot);
            continue;
        }
        Entry e{0.f, r.other, r.other_upper, r.other_slot};
        e.error = block_error(b, r.other, r.other_slot, r.other_upper);
        heap_push(b.heap, e, by_error);
    }
    stats_.block_memory_max = std::max(stats_.block_memory_max, memory_bytes(b));
    b.pending.clear();
    b.ray.clear();
}

std::size_t CoherentTile::memory_bytes(const Block& b) const {
    return sizeof(Block) + (b.samples.capacity() + b.pts.capacity() + b.free_slots.capacity()) * sizeof(uint32_t) +
           (b.L.capacity() + b.L_hi.capacity()) * sizeof(double) +
           (b.heap.capacity() + b.deferred.capacity()) * sizeof(Entry) + b.mgv.capacity() * sizeof(Vec3) +
           b.ray.capacity() * sizeof(int64_t) + b.pending.capacity() * sizeof(InFlight) +
           b.fields.capacity() * sizeof(float) +
           (b.cube ? sizeof(Cubemap) : 0);
}

const ShadowRays& CoherentTile::begin() {
    // The engine's own precondition (the binding checks it when the tile is made): blocks are
    // squares of non-negative pixel coordinates.
    for (std::size_t i = 0; i < point_count_; ++i)
        if (px_[i] < 0 || py_[i] < 0)
            throw std::invalid_argument("pixel_x and pixel_y must be >= 0 (point " + std::to_string(i) + ")");
    cuts_.begin();  // clears rays_ (the per-point cuts' ray buffer)
    const auto t0 = Clock::now();
    // Initial blocks: aligned squares of side block_side_, in raster order.
    std::map<std::pair<int32_t, int32_t>, std::vector<uint32_t>> groups;
    for (std::size_t i = 0; i < point_count_; ++i)
        groups[{py_[i] / block_side_, px_[i] / block_side_}].push_back(static_cast<uint32_t>(i));
    std::vector<Block> initial;
    for (auto& [key, pts] : groups) {
        if (static_cast<int32_t>(pts.size()) < min_points_) {  // too small to share: Lightcuts
            for (uint32_t i : pts) cuts_.start(i);
            continue;
        }
        Block b;
        b.y0 = static_cast<int64_t>(key.first) * block_side_;
        b.x0 = static_cast<int64_t>(key.second) * block_side_;
        b.side = block_side_;
        b.pts = std::move(pts);
        b.L.assign(3 * b.pts.size(), 0.0);
        init_geometry(b);
        initial.push_back(std::move(b));
    }
    // Each block starts from the tree roots: per-point estimates, one ray a point a root.
    blocks_.clear();
    const Forest& forest = cuts_.forest();
    for (Block& b : initial) {
        const std::size_t n = b.pts.size();
        for (int32_t root : forest.roots()) {
            const Node& d = forest[root];
            const uint32_t slot = new_slot(b);
            for (std::size_t j = 0; j < n; ++j) {
                Vec3 mg = cuts_.contribution(b.pts[j], root);
                int64_t ray = -1;
                if (max_component(mg * d.intensity) > 0.f) {
                    ray = append_shadow_ray(rays_, cuts_.receiver(b.pts[j]), d, params_.ray_offset);
                    ++cuts_.counters_mut().shadow_rays;
                } else {
                    mg = {0.f, 0.f, 0.f};
                }
                b.mgv[slot * n + j] = mg;
                b.ray.push_back(ray);
            }
            b.heap.push_back({0.f, root, {}, slot});
        }
        b.cut = static_cast<int32_t>(forest.trees());
        blocks_.push_back(std::move(b));
    }
    started_ = false;
    cuts_.counters_mut().estimate_s += seconds_since(t0);
    return rays_;
}

const ShadowRays& CoherentTile::advance(const uint8_t* occluded, std::size_t count) {
    check_answers(count, rays_.size());
    auto t0 = Clock::now();
    if (!started_) {
        // The roots' answers: estimates and block errors of the initial cuts.
        for (Block& b : blocks_) {
            const std::size_t n = b.pts.size();
            for (std::size_t r = 0; r < b.heap.size(); ++r) {
                const Entry& e = b.heap[r];
                const Vec3 intensity = cuts_.forest()[e.node].intensity;
                for (std::size_t k = 0; k < n; ++k) {
                    Vec3& mgv = b.mgv[e.slot * n + k];
                    const int64_t ray = b.ray[r * n + k];
                    if (ray >= 0 && occluded[ray]) mgv = {0.f, 0.f, 0.f};
                    add(&b.L[3 * k], mgv * intensity);
                }
            }
        }
        cuts_.counters_mut().estimate_s += seconds_since(t0);
        t0 = Clock::now();
        for (Block& b : blocks_) {
            std::vector<Entry> roots;
            roots.swap(b.heap);
            for (Entry& e : roots) {
                if (cuts_.forest()[e.node].is_leaf()) {
                    b.free_slots.push_back(e.slot);
                    continue;
                }
                e.error = block_error(b, e.node, e.slot, &e.upper);
                b.heap.push_back(e);
            }
            std::make_heap(b.heap.begin(), b.heap.end(), by_error);
            b.ray.clear();  // the roots' rays: answered
        }
        cuts_.counters_mut().error_s += seconds_since(t0);
        started_ = true;
    } else {
        for (Block& b : blocks_) consume(b, occluded);
        cuts_.counters_mut().estimate_s += seconds_since(t0);
        t0 = Clock::now();
        for (Block& b : blocks_) bound(b);
        cuts_.counters_mut().error_s += seconds_since(t0);
    }
    // Per-point cuts consume their answers and refine: their rays start the next wave.
    rays_.clear();
    cuts_.step(occluded);  // timed by the per-point engine

    // Selection, timed as a whole and split by a sample (see select_split_).
    t0 = Clock::now();
    const double points_before = cuts_.counters().points_s;
    std::vector<Block> next;
    next.reserve(blocks_.size());
    for (Block& b : blocks_) {
        sampling_ = select_split_.sample();
        excluded_ = 0;
        const uint64_t t = sampling_ ? ticks() : 0;
        select(next, std::move(b));
        if (sampling_) {
            const uint64_t d = select_split_.since(t);
            select_split_.total += d > excluded_ ? d - excluded_ : 0;
        }
        sampling_ = false;
    }
    blocks_ = std::move(next);
    select_s_ += seconds_since(t0) - (cuts_.counters().points_s - points_before);
    return rays_;
}

CutCounters CoherentTile::counters() const {
    CutCounters c = cuts_.counters();
    c.estimate_s += select_s_ * select_split_.shading_share();
    c.error_s += select_s_ * select_split_.bounds_share();
    return c;
}

}  // namespace clc
