#include "cut.hpp"

#include "heap.hpp"
#include "shade4.hpp"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstddef>
#include <functional>
#include <iterator>
#include <map>
#include <stdexcept>
#include <string>
#include <unordered_set>

namespace clc {

namespace {

// needs() takes a representative's unoccluded estimate for a lower bound of the cluster's
// error bound only above the threshold by this factor: the two are rounded in different
// operations (a few float roundings each, ~1e-7 relative).
constexpr float kBelowBoundMargin = 1.f + 1e-5f;

// Clusters a point's heap has room for from the start: at a = 2% the final heaps' median is
// 67-86 clusters and their 90th percentile 77-148 (Lightcuts at 320x240 on the three floor
// scenes), so with room for 64 most points copied their heap once.
constexpr std::size_t kHeapReserve = 128;

// Clusters in flight a Lightcuts tile's wave has room for, per point: a tile's largest wave
// has a median of 13-15 rays a point (conference-diffuse, cornell-direct at 320x240).
constexpr std::size_t kRecordsReserve = 16;

// A point's cut: a max-heap of four children a slot by heap_rank (heap.hpp).
constexpr std::size_t kArity = 4;
constexpr auto rank_of = [](const CutEntry& e) { return heap_rank(e); };
// An entry to place was just built: its rank from its fields.
void heap_add(std::vector<CutEntry>& h, const CutEntry& e) {
    dary_push<kArity>(h, e, heap_rank(e.key, e.node), rank_of);
}
void heap_replace(std::vector<CutEntry>& h, const CutEntry& e) {
    dary_replace_top<kArity>(h, e, heap_rank(e.key, e.node), rank_of);
}
void heap_remove_top(std::vector<CutEntry>& h) { dary_pop<kArity>(h, rank_of); }
void heap_make(std::vector<CutEntry>& h) { dary_make<kArity>(h, rank_of); }

}  // namespace

std::vector<Receiver> receivers(const GatherPoints& points, const Materials& materials, const CutParams& params) {
    std::vector<Receiver> out(points.count);
    for (std::size_t i = 0; i < points.count; ++i) {
        Receiver& r = out[i];
        r.x = load3(points.position + 3 * i);
        r.origin = r.x + load3(points.geo_normal + 3 * i) * params.ray_offset;
        r.wo = load3(points.wo + 3 * i);
        r.n = frame(load3(points.normal + 3 * i));
        r.nv = clamped_cos_view(load3(points.normal + 3 * i), r.wo, params.shading);
        r.mat = material(materials, points.material[i]);
    }
    return out;
}


void shade4_one_by_one(const Receiver* const r[4], const Node& node, const ShadingParams& sp, float ray_offset,
                       Shading4& out) {
    for (int j = 0; j < 4; ++j) {
        const Vec3 mg = contribution(*r[j], node, sp);
        const RayTo ray = shadow_ray(*r[j], node, ray_offset);
        out.mg[0][j] = mg.x, out.mg[1][j] = mg.y, out.mg[2][j] = mg.z;
        out.dir[0][j] = ray.dir.x, out.dir[1][j] = ray.dir.y, out.dir[2][j] = ray.dir.z;
        out.tfar[j] = ray.tfar;
    }
}

void shade4(const Receiver* const r[4], const Node& node, const ShadingParams& sp, float ray_offset, bool diffuse,
            Shading4& out) {
#ifdef CLC_SSE2
    shade4_lanes(ReceiverLanes{r}, node, sp, ray_offset, !diffuse, out);
#else
    shade4_one_by_one(r, node, sp, ray_offset, out);
#endif
}

void ShadowRays::clear() {
    size_ = 0;
    if (!now_.held()) return;
    std::swap(now_, spare_);
    if (now_.held()) now_ = Set{};  // both held: fresh buffers (grown at the first push)
}

void ShadowRays::grow() {
    const std::size_t capacity = std::max<std::size_t>({4096, 2 * now_.capacity, spare_.capacity});
    const auto moved = [&](Buffer& old, std::size_t width) {
        Buffer fresh(new float[width * capacity]);
        if (size_ > 0) std::copy(old.get(), old.get() + width * size_, fresh.get());
        old = std::move(fresh);
    };
    moved(now_.origin, 3);
    moved(now_.direction, 3);
    moved(now_.tfar, 1);
    now_.capacity = capacity;
}

LightcutsTile::LightcutsTile(GatherPoints points, Materials materials, VPLs vpls, const std::vector<Tree>& trees,
                             CutParams params, bool roots)
    : LightcutsTile(points, materials, std::make_shared<const Forest>(trees, vpls), params, roots) {
    owns_forest_ = true;
}

LightcutsTile::LightcutsTile(GatherPoints points, Materials materials, std::shared_ptr<const Forest> forest,
                             CutParams params, bool roots)
    : shared_forest_(std::move(forest)), forest_(*shared_forest_), receivers_(clc::receivers(points, materials, params)),
      params_(params), state_(points.count), settled_bound_(3 * points.count), settled_largest_(points.count),
      roots_(roots) {}

bool LightcutsTile::surely_continues(const PointState& st, float top_key, const double L_hi[3]) const {
    return st.cut < params_.max_cut && top_key > threshold_at(L_hi) * kAheadMargin;
}

CutEntry LightcutsTile::scalar_entry(const Receiver& r, int32_t node, Vec3 mgv) const {
    const Node& d = forest_[node];
    // U = M_ub * G_ub * I is 0 where M_ub is (cluster_upper), whatever G_ub: skip G_ub then.
    const Vec3 m = material_bound(r.mat, r.n, r.wo, r.nv, d.cluster, r.x);
    const bool dark = m.x == 0.f && m.y == 0.f && m.z == 0.f;
    const Vec3 upper =
        dark ? Vec3{0.f, 0.f, 0.f} : cluster_upper(m, geometric_bound(d.cluster, r.x, params_.shading), d.intensity);
    return {error_key(luminance(mgv * d.intensity), luminance(upper)), node, mgv, upper};
}

void LightcutsTile::entries_three_ways(std::size_t i, int32_t a, Vec3 mgv_a, int32_t b, Vec3 mgv_b, CutEntry out[6]) {
    const CutCounters kept = counters_;
    entries(i, a, mgv_a, b, mgv_b, out[0], out[1]);
    out[2] = entry(i, a, mgv_a);
    out[3] = entry(i, b, mgv_b);
    out[4] = scalar_entry(receivers_[i], a, mgv_a);
    out[5] = scalar_entry(receivers_[i], b, mgv_b);
    counters_ = kept;
}

void LightcutsTile::shade4_each_way(const std::size_t i[4], int32_t node, Shading4 out[4]) const {
    const Receiver* r[4];
    bool diffuse = true;
    for (int j = 0; j < 4; ++j) r[j] = &receivers_[i[j]], diffuse = diffuse && !r[j]->mat.glossy;
    shade4(r, forest_[node], params_.shading, params_.ray_offset, diffuse, out[0]);
    shade4_one_by_one(r, forest_[node], params_.shading, params_.ray_offset, out[1]);
    out[2] = out[3] = out[1];
#ifdef CLC_SSE2
    if (!diffuse) return;
    // As a diffuse block's rows hold them (CoherentTile::init_geometry): four points, and the
    // same four twice in eight lanes (the second four into out[3]).
    float rows[kReceiverFields * 8];
    for (int f = 0; f < kReceiverFields; ++f)
        for (int j = 0; j < 8; ++j) rows[f * 8 + j] = receiver_field(*r[j % 4], f);
    shade4_lanes(FieldLanes<Lanes4>{rows, 8}, forest_[node], params_.shading, params_.ray_offset, false, out[2]);
#ifdef __AVX__
    ShadingLanes<8> eight;
    shade_lanes<Lanes8>(FieldLanes<Lanes8>{rows, 8}, forest_[node], params_.shading, params_.ray_offset, false, eight);
    for (int c = 0; c < 3; ++c)
        for (int j = 0; j < 4; ++j) out[3].mg[c][j] = eight.mg[c][4 + j], out[3].dir[c][j] = eight.dir[c][4 + j];
    for (int j = 0; j < 4; ++j) out[3].tfar[j] = eight.tfar[4 + j];
#endif
#endif
}

// The error bound max(L^, Y(U) - L^) is at least the estimate L^, and for an occluded
// representative (L^ = 0, bound Y(U)) at least its unoccluded estimate, as U bounds M * G
// over the cluster, the representative's included. That second test costs a shading, a
// fraction of a bound, and answers 54-87% of the questions of the coherence test that
// would otherwise evaluate a bound (docs/core-performance.md).
bool LightcutsTile::needs(std::size_t i, int32_t node, Vec3 mgv, float threshold) {
    const Vec3 intensity = forest_[node].intensity;
    if (luminance(mgv * intensity) > threshold) return true;
    if (mgv.x == 0.f && mgv.y == 0.f && mgv.z == 0.f &&
        luminance(contribution(i, node) * intensity) > threshold * kBelowBoundMargin)
        return true;
    return entry(i, node, mgv).key > threshold;
}

// The per-point error bound of a cluster with estimate mgv * I at point i.
CutEntry LightcutsTile::entry(std::size_t i, int32_t node, Vec3 mgv) {
    const uint64_t t0 = part_start();
    const Receiver& r = receivers_[i];
    CutEntry e;
    bool done = false;
#ifdef CLC_SSE2
    done = entry_sse(r, node, mgv, e);
#endif
    if (!done) e = scalar_entry(r, node, mgv);
    ++counters_.bound_evals;
    part_end(split_.bounds, t0);
    return e;
}

#ifdef CLC_SSE2
namespace {

template <int k>
__m128 lane(__m128 v) { return _mm_shuffle_ps(v, v, _MM_SHUFFLE(k, k, k, k)); }

__m128 lanes3(const Vec3& v) {  // (x, y, z, 0)
    return _mm_movelh_ps(_mm_loadl_pi(_mm_setzero_ps(), reinterpret_cast<const __m64*>(&v.x)), _mm_load_ss(&v.z));
}

Vec3 vec3(__m128 v) {
    alignas(16) float f[4];
    _mm_store_ps(f, v);
    return {f[0], f[1], f[2]};
}

// error_key(Y(e), Y(u)) of (e, u) = (mgv * I, U) of a and b, keys in lanes 0 and 2: the four
// luminances side by side (the vectors as columns), each ((x w.x + y w.y) + z w.z) as dot().
__m128 error_keys(__m128 ea, __m128 ua, __m128 eb, __m128 ub, Vec3 w) {
    __m128 c[3];
    columns3(ea, ua, eb, ub, c);
    const __m128 y = _mm_add_ps(_mm_add_ps(_mm_mul_ps(c[0], _mm_set1_ps(w.x)), _mm_mul_ps(c[1], _mm_set1_ps(w.y))),
                                _mm_mul_ps(c[2], _mm_set1_ps(w.z)));
    const __m128 key = _mm_max_ps(y, _mm_sub_ps(_mm_shuffle_ps(y, y, _MM_SHUFFLE(2, 3, 0, 1)), y));
    return _mm_add_ps(key, _mm_setzero_ps());  // fmax(est, upper - est) + 0
}

// The bounds of two clusters a, b of one kind at a diffuse receiver: box_cos_bound4 of the
// lanes (material bound of a, cone bound of a, the same of b) in `cos`, their geometric
// bounds in lanes 1 and 3 of `g`. False where a box needs rescaling.
struct PairBounds {
    __m128 cos, g;
    BoxLanes boxes;  // toward_away_lanes (a glossy receiver's lobe bound reads the toward boxes)
};

[[gnu::always_inline]] inline bool pair_bounds(const Receiver& r, const ClusterBounds& a, const ClusterBounds& b,
                                               const ShadingParams& sp, PairBounds& out) {
    // r.x and the float after it (r.origin.x, ignored)
    static_assert(offsetof(Receiver, origin) == offsetof(Receiver, x) + sizeof(Vec3), "x is read as four floats");
    out.boxes = toward_away_lanes(a, b, _mm_loadu_ps(&r.x.x));
    const auto rows = [&](int j, __m128 col[3]) { frame_rows(r.n, a.cone, b.cone, j, col); };
    if (!box_cos_bound4(out.boxes, rows, out.cos)) [[unlikely]] return false;
    out.g = geometric_bounds(a, b, out.boxes, out.cos, sp);
    return true;
}

// The glossy lobe's part of material_bound() for the pair's clusters a and b (of one kind)
// at a glossy receiver, d_ub / (4 nv), into lobe[0] and lobe[1], with the scalar's
// operations lane by lane: the toward boxes (lanes 0 and 2 of the pair's) normalised by
// the distances to the box, H = unit + wo widened by kUnitSlack, box_cos_bound(H, n) in
// box_cos_bound4's lanes (a, b, a, b), then the power, one cluster at a time, where `lit`
// (its cos_ub > 0). `inside[k]`: a positional cluster's box holds the receiver
// (material_bound() is infinite there; the lanes use a harmless stand-in). False where H
// needs rescaling (the scalar path then).
bool lobe_bounds(const Receiver& r, const BoxLanes& boxes, bool positional, const bool lit[2], float lobe[2],
                 bool inside[2]) {
    const __m128 zero = _mm_setzero_ps(), one = _mm_set1_ps(1.f), sign = _mm_set1_ps(-0.f);
    // Coordinate c of both toward boxes as (a.lo, b.lo, a.hi, b.hi): one division a
    // coordinate normalises both boxes.
    __m128 v[3];
    for (int c = 0; c < 3; ++c) v[c] = _mm_shuffle_ps(boxes.lo[c], boxes.hi[c], _MM_SHUFFLE(2, 0, 2, 0));
    const auto los = [](__m128 x) { return _mm_movelh_ps(x, x); };  // (a.lo, b.lo) in both halves
    const auto his = [](__m128 x) { return _mm_movehl_ps(x, x); };
    const __m128 high = _mm_castsi128_ps(_mm_setr_epi32(0, 0, -1, -1));  // the hi lanes
    int outside = 0xf;
    if (positional) {
        // box_distance2 (lo - x and x - hi, the latter the toward box's hi negated: exact) and
        // box_max_distance, summed as the scalar sums them, in lanes (a, b, a, b)
        __m128 d2 = zero, m2 = zero;
        for (int c = 0; c < 3; ++c) {
            const __m128 lo = los(v[c]), hi = his(v[c]);
            const __m128 d = _mm_max_ps(zero, _mm_max_ps(lo, _mm_xor_ps(hi, sign)));
            const __m128 m = _mm_max_ps(_mm_andnot_ps(sign, lo), _mm_andnot_ps(sign, hi));
            d2 = c ? _mm_add_ps(d2, _mm_mul_ps(d, d)) : _mm_mul_ps(d, d);
            m2 = c ? _mm_add_ps(m2, _mm_mul_ps(m, m)) : _mm_mul_ps(m, m);
        }
        // (dmin_a, dmin_b, dmax_a, dmax_b) in one square root
        const __m128 dist = _mm_sqrt_ps(_mm_movelh_ps(d2, m2));
        const __m128 out = _mm_cmpgt_ps(los(dist), zero);
        outside = _mm_movemask_ps(out);
        const __m128 near = blend(out, los(dist), one), far = blend(out, his(dist), one);
        // normalized_box: lo >= 0 ? lo / dmax : lo / dmin, hi <= 0 ? hi / dmax : hi / dmin,
        // clamped to [-1, 1]
        for (int c = 0; c < 3; ++c) {
            const __m128 to_far = blend(high, _mm_cmple_ps(v[c], zero), _mm_cmpge_ps(v[c], zero));
            const __m128 u = _mm_div_ps(v[c], blend(to_far, far, near));
            v[c] = blend(high, _mm_min_ps(u, one), _mm_max_ps(u, _mm_set1_ps(-1.f)));
        }
    }
    inside[0] = !(outside & 1), inside[1] = !(outside & 2);
    // H = unit + wo, lo - kUnitSlack and hi + kUnitSlack, as boxes (a, b, a, b)
    const float w[3] = {r.wo.x, r.wo.y, r.wo.z};
    const __m128 slack = _mm_setr_ps(-kUnitSlack, -kUnitSlack, kUnitSlack, kUnitSlack);
    BoxLanes h;
    for (int c = 0; c < 3; ++c) {
        const __m128 t = _mm_add_ps(_mm_add_ps(v[c], _mm_set1_ps(w[c])), slack);
        h.lo[c] = los(t), h.hi[c] = his(t);
    }
    const auto rows = [&](int j, __m128 col[3]) {
        for (int u = 0; u < 3; ++u) col[u] = _mm_set1_ps(r.n.col[3 * j + u]);
    };
    __m128 cos_h;
    if (!box_cos_bound4(h, rows, cos_h)) [[unlikely]] return false;
    alignas(16) float ch[4];
    _mm_store_ps(ch, cos_h);
    for (int k = 0; k < 2; ++k) {
        // The power (the lanes' costliest part) only where the bound reads it: not where no
        // direction toward the cluster is above the surface (cluster_upper drops the material
        // bound) or the receiver is inside the box.
        if (!lit[k] || inside[k]) {
            lobe[k] = 0.f;
            continue;
        }
        lobe[k] = blinn(r.mat.exponent, fmax(0.f, ch[k])) / (4.f * r.nv);
    }
    return true;
}

// The material bound of the cluster of lanes k, k + 1, as in material_bound(): kd * (cos_ub /
// pi), to which glossy_upper() adds a glossy receiver's ks * lobe (infinite for a receiver
// inside a positional cluster's box); where cos_ub <= 0 cluster_upper drops it.
template <int k>
__m128 material_upper(const PairBounds& p, __m128 kd) {
    return _mm_mul_ps(kd, _mm_div_ps(lane<k>(p.cos), _mm_set1_ps(kPi)));
}
inline __m128 glossy_upper(__m128 diffuse, __m128 ks, float lobe, bool inside) {
    return inside ? _mm_set1_ps(INFINITY) : _mm_add_ps(diffuse, _mm_mul_ps(ks, _mm_set1_ps(lobe)));
}

// U of the cluster of lanes k, k + 1 from its material bound m, where cos_ub > 0, through
// cluster_upper.
template <int k>
__m128 upper(const PairBounds& p, __m128 m, __m128 intensity) {
    return cluster_upper(m, _mm_cmpgt_ps(lane<k>(p.cos), _mm_setzero_ps()), lane<k + 1>(p.g), intensity);
}

}  // namespace

// entries() in SSE lanes: the four box-cosine bounds, then both clusters' geometric bounds,
// upper bounds and keys. False, with nothing written, for clusters of two kinds or boxes
// that need rescaling.
[[gnu::always_inline]] inline bool LightcutsTile::entries_sse(const Receiver& r, int32_t a, const Vec3& mgv_a,
                                                              int32_t b, const Vec3& mgv_b, CutEntry& ea,
                                                              CutEntry& eb) const {
    const Node& na = forest_[a];
    const Node& nb = forest_[b];
    PairBounds p;
    if (na.kind() != nb.kind() || !pair_bounds(r, na.cluster, nb.cluster, params_.shading, p)) return false;
    const __m128 kd = lanes3(r.mat.kd), ia = lanes3(na.intensity), ib = lanes3(nb.intensity);
    __m128 ma = material_upper<0>(p, kd), mb = material_upper<2>(p, kd);
    const int lit = _mm_movemask_ps(_mm_cmpgt_ps(p.cos, _mm_setzero_ps()));
    if (r.mat.glossy && (lit & 5)) {
        float lobe[2];
        bool inside[2];
        const bool lit2[2] = {(lit & 1) != 0, (lit & 4) != 0};
        if (!lobe_bounds(r, p.boxes, na.kind() != kDirectional, lit2, lobe, inside)) return false;
        const __m128 ks = lanes3(r.mat.ks);
        ma = glossy_upper(ma, ks, lobe[0], inside[0]);
        mb = glossy_upper(mb, ks, lobe[1], inside[1]);
    }
    const __m128 ua = upper<0>(p, ma, ia), ub = upper<2>(p, mb, ib);
    const __m128 keys =
        error_keys(_mm_mul_ps(lanes3(mgv_a), ia), ua, _mm_mul_ps(lanes3(mgv_b), ib), ub, params_.luminance);
    ea = {_mm_cvtss_f32(keys), a, mgv_a, vec3(ua)};
    eb = {_mm_cvtss_f32(_mm_movehl_ps(keys, keys)), b, mgv_b, vec3(ub)};
    return true;
}

// entry() in SSE lanes: a pair's, with the cluster twice (fewer instructions than the scalar
// bounds one after the other).
[[gnu::always_inline]] inline bool LightcutsTile::entry_sse(const Receiver& r, int32_t node, const Vec3& mgv,
                                                            CutEntry& e) const {
    const Node& d = forest_[node];
    PairBounds p;
    if (!pair_bounds(r, d.cluster, d.cluster, params_.shading, p)) return false;
    __m128 m = material_upper<0>(p, lanes3(r.mat.kd));
    if (r.mat.glossy && _mm_cvtss_f32(p.cos) > 0.f) {
        float lobe[2];
        bool inside[2];
        const bool lit[2] = {true, false};
        if (!lobe_bounds(r, p.boxes, d.kind() != kDirectional, lit, lobe, inside)) return false;
        m = glossy_upper(m, lanes3(r.mat.ks), lobe[0], inside[0]);
    }
    const __m128 i = lanes3(d.intensity), u = upper<0>(p, m, i);
    const __m128 none = _mm_setzero_ps();  // the pair's second cluster (its key is not read)
    e = {_mm_cvtss_f32(error_keys(_mm_mul_ps(lanes3(mgv), i), u, none, none, params_.luminance)), node, mgv, vec3(u)};
    return true;
}
#endif

// entry() for two clusters at once (the children of a refinement): the same values, in SSE
// lanes. (Inlined into refine(), its one caller: as calls of their own they spilled their
// lanes and cost more than they saved.)
[[gnu::always_inline]] inline void LightcutsTile::entries(std::size_t i, int32_t a, const Vec3& mgv_a, int32_t b,
                                                          const Vec3& mgv_b, CutEntry& ea, CutEntry& eb) {
#ifdef CLC_SSE2
    {
        const uint64_t t0 = part_start();
        if (entries_sse(receivers_[i], a, mgv_a, b, mgv_b, ea, eb)) [[likely]] {
            counters_.bound_evals += 2;
            part_end(split_.bounds, t0);
            return;
        }
    }
#endif
    ea = entry(i, a, mgv_a);
    eb = entry(i, b, mgv_b);
}

// Runs `work` (one point's visit); one visit in SampledSplit::kSampleEvery is timed part by
// part (entry() and send() add their parts while timing_ is set).
template <typename F>
void LightcutsTile::sampled(F&& work) {
    timing_ = split_.sample();
    if (!timing_) return work();
    reads_ = 0;
    const uint64_t t0 = ticks();
    work();
    const uint64_t inner = 2ull * reads_ * split_.read_cost, d = split_.since(t0);
    split_.total += d > inner ? d - inner : 0;
    timing_ = false;
}

CutCounters LightcutsTile::counters() const {
    CutCounters c = counters_;
    c.estimate_s += c.points_s * split_.shading_share();
    c.error_s += c.points_s * split_.bounds_share();
    return c;
}

void LightcutsTile::push(PointState& st, const CutEntry& e) { heap_add(st.heap, e); }

void LightcutsTile::seed(std::size_t i, std::vector<CutEntry> heap, std::shared_ptr<const SharedCut> shared,
                         uint32_t member, const double L[3], int32_t cut, bool active) {
    PointState& st = state_[i];
    st.heap = std::move(heap);
    heap_make(st.heap);
    st.shared = std::move(shared);
    // An active point's heap takes shared clusters and refinements' children next: room for
    // them, as begin() makes for a Lightcuts point, rather than growing from a few entries.
    if (active) st.heap.reserve(kHeapReserve);
    st.member = member;
    st.next = 0;
    for (int c = 0; c < 3; ++c) st.L[c] = L[c];
    st.cut = cut;
    st.count = 0;
    st.active = active;
    if (active) {
        const auto t0 = Clock::now();
        sampled([&] { refine(i); });
        counters_.points_s += seconds_since(t0);
    } else {
        settle(i);
    }
}

// Point i starts from the tree roots; it refines once their rays are answered (at once if
// none is needed).
void LightcutsTile::start(std::size_t i) {
    PointState& st = state_[i];
    st.active = true;
    st.first = static_cast<uint32_t>(records_.size());
    for (int32_t root : forest_.roots()) {
        st.cut += 1;
        if (!send(i, root)) {
            if (!forest_[root].is_leaf()) push(st, entry(i, root, {0.f, 0.f, 0.f}));  // nothing to see
        }
    }
    st.count = static_cast<uint32_t>(records_.size()) - st.first;
    if (st.count == 0) {
        refine(i);
    } else {
        active_.push_back(static_cast<uint32_t>(i));
    }
}

// A cluster in flight joins this wave's records (built in place: a copy from the stack,
// stored field by field and loaded back in wider pieces, stalled on store forwarding), with
// `bound`, its error bound if its ray is not occluded (not read for a leaf). Returns the
// heap_rank of the largest error bound it may get (0 for a leaf).
[[gnu::always_inline]] inline uint64_t LightcutsTile::record(int32_t node, uint32_t ray, const Vec3& mg,
                                                             const Vec3& est, bool leaf, const CutEntry& bound) {
    InFlight& f = records_.emplace_back();
    f.node = node;
    f.ray = ray;
    f.mg = mg;
    f.est = est;
    f.leaf = leaf;
    ++counters_.shadow_rays;
    if (leaf) return 0;
    f.upper = bound.upper;
    f.key_visible = bound.key;
    f.key_occluded = error_key(0.f, luminance(bound.upper));
    return heap_rank(fmax(f.key_visible, f.key_occluded), node);
}

// A cluster with a new representative joins point i's cut: if its estimate can be non-zero,
// its shadow ray joins the wave (returns true); otherwise its estimate is 0 and no ray is needed.
bool LightcutsTile::send(std::size_t i, int32_t node) {
    const uint64_t t0 = part_start();
    const Node& d = forest_[node];
    const Vec3 mg = contribution(i, node);
    const Vec3 e = mg * d.intensity;
    const bool seen = max_component(e) > 0.f;
    const uint32_t ray = seen ? append_shadow_ray(*rays_, receivers_[i], d, params_.ray_offset) : 0;
    part_end(split_.shading, t0);
    if (!seen) return false;
    record(node, ray, mg, e, d.is_leaf(), d.is_leaf() ? CutEntry{} : entry(i, node, mg));
    return true;
}

const ShadowRays& LightcutsTile::begin() {
    const auto t0 = Clock::now();
    rays_->clear();
    // A fresh start, also when called again (each point takes the roots once).
    state_.assign(receivers_.size(), PointState{});
    std::fill(settled_bound_.begin(), settled_bound_.end(), 0.0);
    std::fill(settled_largest_.begin(), settled_largest_.end(), 0.f);
    records_.clear();
    active_.clear();
    if (roots_) {
        // Room for the usual cuts and waves, so that the vectors rarely grow (each growth a
        // copy, and fresh pages for the kernel to zero). The two sets of records swap each wave.
        records_.reserve(kRecordsReserve * receivers_.size());
        answered_.reserve(kRecordsReserve * receivers_.size());
        for (PointState& st : state_) st.heap.reserve(kHeapReserve);
        for (std::size_t i = 0; i < receivers_.size(); ++i) sampled([&] { start(i); });
    }
    counters_.points_s += seconds_since(t0);
    return *rays_;
}

// The answers to point i's rays join its estimate and its heap; then it refines.
void LightcutsTile::visit(std::size_t i, const uint8_t* occluded) {
    PointState& st = state_[i];
    for (uint32_t k = st.first; k < st.first + st.count; ++k) {
        const InFlight& f = answered_[k];
        const bool visible = !occluded[f.ray];
        if (visible) add(st.L, f.est);
        if (!f.leaf)
            push(st, {visible ? f.key_visible : f.key_occluded, f.node, visible ? f.mg : Vec3{0.f, 0.f, 0.f}, f.upper});
    }
    st.count = 0;
    refine(i);
}

// `a` if `first`, else `b`, without a branch on `first` (a coin toss in refine()).
inline Vec3 in_order(bool first, const Vec3& a, const Vec3& b) {
#ifdef CLC_SSE2
    const __m128 mask = _mm_castsi128_ps(_mm_set1_epi32(-static_cast<int>(first)));
    return vec3(blend(mask, lanes3(a), lanes3(b)));
#else
    return first ? a : b;
#endif
}

// Point i's next shared cluster (it comes first) joins its heap under its own bound.
[[gnu::always_inline]] inline void LightcutsTile::take_shared(std::size_t i, PointState& st) {
    const SharedCut::Cluster& c = st.shared->clusters[st.next];
    if (st.next + 1 < st.shared->clusters.size()) {
        // With the next shared cluster, in the same lanes (a pair costs what one does): the
        // next to come first, mostly. Its own bound joins the heap early, which moves it in
        // the order where that bound exceeds its E (see SharedCut), and tightens the error
        // maps where it is below.
        const SharedCut::Cluster& d = st.shared->clusters[st.next + 1];
        CutEntry ec, ed;
        entries(i, c.node, st.shared->mgv_of(c, st.member), d.node, st.shared->mgv_of(d, st.member), ec, ed);
        push(st, ec);
        push(st, ed);
        st.next += 2;
    } else {
        push(st, entry(i, c.node, st.shared->mgv_of(c, st.member)));
        ++st.next;
    }
    if (st.next == st.shared->clusters.size()) st.shared.reset();
}

// Point i refines the top of its heap: the parent leaves its cut and estimates, its children
// join them, the one that needs a shadow ray in flight (then `pending` is raised to the
// largest error bound it may get, and true returned).
[[gnu::always_inline]] inline bool LightcutsTile::refine_top(std::size_t i, PointState& st, double L_hi[3],
                                                             uint64_t& pending) {
    const CutEntry parent = st.heap.front();
    const Node& p = forest_[parent.node];
    const Vec3 est = parent.mgv * p.intensity;
    subtract(st.L, est);
    subtract(L_hi, est);
    st.cut += 1;
    ++counters_.refinements;
    if (track_) st.refined.push_back(parent.node);
    // The children: one shares the parent's representative (its M*G*V is known), the other
    // needs its M*G and, if its estimate can be non-zero, a shadow ray. Which is left and
    // which right is a coin toss: they are taken by role (the binding checks that exactly one
    // shares), with selects rather than branches on which.
    const uint64_t t0 = part_start();
    const bool right_shares = forest_[p.left].rep != p.rep;
    const int32_t shared = right_shares ? p.right : p.left, other = right_shares ? p.left : p.right;
    const Node& ds = forest_[shared];
    const Node& dother = forest_[other];
    const bool shared_leaf = ds.is_leaf(), other_leaf = dother.is_leaf();
    const Vec3 shared_est = parent.mgv * ds.intensity;
    Vec3 other_mgv = contribution(i, other);
    const Vec3 other_est = other_mgv * dother.intensity;
    const bool sent = max_component(other_est) > 0.f;
    uint32_t ray = 0;
    if (sent) ray = append_shadow_ray(*rays_, receivers_[i], dother, params_.ray_offset);
    else other_mgv = {0.f, 0.f, 0.f};  // nothing to see: no ray, estimate 0
    part_end(split_.shading, t0);
    // Their bounds (the same floats in either lane of a pair).
    CutEntry shared_bound, other_bound;
    if (!shared_leaf && !other_leaf)
        entries(i, shared, parent.mgv, other, other_mgv, shared_bound, other_bound);
    else if (!shared_leaf)
        shared_bound = entry(i, shared, parent.mgv);
    else if (!other_leaf)
        other_bound = entry(i, other, other_mgv);
    add(st.L, shared_est);
    // L_hi takes the shared child's estimate and the sent one's in left-to-right order, the
    // order of its rounding before (+0 where no ray was sent: x + 0 is x).
    const Vec3 sent_est = sent ? other_est : Vec3{0.f, 0.f, 0.f};
    add(L_hi, in_order(right_shares, sent_est, shared_est));
    add(L_hi, in_order(right_shares, shared_est, sent_est));
    // The parent leaves the heap with the first child that joins it, left to right (one sift
    // instead of a pop's and a push's), or alone.
    if (!sent && !other_leaf) [[unlikely]] {  // an unlit cluster joins it too
        if (shared_leaf) {
            heap_replace(st.heap, other_bound);
        } else {
            heap_replace(st.heap, right_shares ? other_bound : shared_bound);
            push(st, right_shares ? shared_bound : other_bound);
        }
    } else if (!shared_leaf) {
        heap_replace(st.heap, shared_bound);
    } else {
        heap_remove_top(st.heap);
    }
    if (!sent) return false;
    const uint64_t worst = record(other, ray, other_mgv, other_est, other_leaf, other_bound);
    pending = pending < worst ? worst : pending;
    return true;
}

// Refine point i until it is done, or until what it does next depends on rays in flight.
void LightcutsTile::refine(std::size_t i) {
    PointState& st = state_[i];
    st.first = static_cast<uint32_t>(records_.size());
    double L_hi[3] = {st.L[0], st.L[1], st.L[2]};  // the estimate if every ray in flight is unoccluded
    bool waiting = false;
    // The heap_rank of the largest error bound a cluster in flight may get: 0 (below any
    // cluster that could be refined) while there is none.
    uint64_t pending = 0;
    while (!st.heap.empty() || shared_left(st) > 0) {
        if (shared_left(st) > 0) {
            const SharedCut::Cluster& c = st.shared->clusters[st.next];
            if (st.heap.empty() || st.heap.front() < CutEntry{c.error, c.node, {}, {}}) {
                // A shared cluster first: the point's own bound decides, unless the point is
                // done even at E (which bounds its error too).
                if (!waiting && done(st, c.error)) break;
                take_shared(i, st);
                continue;
            }
        }
        const CutEntry& top = st.heap.front();
        if (waiting ? !(pending < heap_rank(top) && surely_continues(st, top.key, L_hi)) : done(st, top.key)) break;
        waiting |= refine_top(i, st, L_hi, pending);
    }
    st.count = static_cast<uint32_t>(records_.size()) - st.first;
    if (st.count > 0) {
        active_.push_back(static_cast<uint32_t>(i));
    } else {
        st.active = false;
        settle(i);
    }
}

void LightcutsTile::step(const uint8_t* occluded) {
    answered_.swap(records_);
    records_.clear();
    visiting_.swap(active_);
    active_.clear();
    const auto t0 = Clock::now();
    for (uint32_t i : visiting_) sampled([&] { visit(i, occluded); });
    counters_.points_s += seconds_since(t0);
}

void check_answers(std::size_t count, std::size_t rays) {
    if (count != rays)
        throw std::invalid_argument("advance(): " + std::to_string(count) + " answers for the " +
                                    std::to_string(rays) + " rays of the last wave");
}

const ShadowRays& LightcutsTile::advance(const uint8_t* occluded, std::size_t count) {
    check_answers(count, rays_->size());
    rays_->clear();
    step(occluded);
    return *rays_;
}

void LightcutsTile::common_refinements(const int32_t* px, const int32_t* py, const std::vector<int32_t>& sides,
                                       int32_t* out, uint64_t* hash) const {
    const std::size_t n = state_.size(), levels = sides.size();
    const auto roots = static_cast<int32_t>(forest_.trees());
    std::vector<std::vector<int32_t>> sets(n);
    for (std::size_t i = 0; i < n; ++i) {
        sets[i] = state_[i].refined;
        std::sort(sets[i].begin(), sets[i].end());
        uint64_t h = 0x9E3779B97F4A7C15ull;  // order-free: a sum of mixed ids (splitmix64)
        for (int32_t id : sets[i]) {
            uint64_t z = static_cast<uint64_t>(id) + 0x9E3779B97F4A7C15ull;
            z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
            z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
            h += z ^ (z >> 31);
        }
        hash[i] = h;
    }
    for (std::size_t l = 0; l < levels; ++l) {
        std::map<std::pair<int32_t, int32_t>, std::vector<std::size_t>> squares;
        for (std::size_t i = 0; i < n; ++i) squares[{py[i] / sides[l], px[i] / sides[l]}].push_back(i);
        for (const auto& [key, members] : squares) {
            std::vector<int32_t> common = sets[members[0]], next;
            for (std::size_t m = 1; m < members.size() && !common.empty(); ++m) {
                next.clear();
                std::set_intersection(common.begin(), common.end(), sets[members[m]].begin(),
                                      sets[members[m]].end(), std::back_inserter(next));
                common.swap(next);
            }
            for (std::size_t i : members) out[i * levels + l] = static_cast<int32_t>(common.size()) + roots;
        }
    }
}

void LightcutsTile::remaining(std::vector<int32_t>& point, std::vector<int32_t>& tree, std::vector<int32_t>& node,
                              std::vector<uint8_t>& from_block) const {
    const auto append = [&](std::size_t i, int32_t id, bool shared) {
        point.push_back(static_cast<int32_t>(i));
        tree.push_back(forest_.tree_of(id));
        node.push_back(forest_.local(id));
        from_block.push_back(shared);
    };
    for (std::size_t i = 0; i < state_.size(); ++i) {
        const PointState& st = state_[i];
        for (const CutEntry& e : st.heap) append(i, e.node, false);
        for (std::size_t k = st.next; k < st.next + shared_left(st); ++k) append(i, st.shared->clusters[k].node, true);
    }
}

void LightcutsTile::radiance(double* out) const {
    for (std::size_t i = 0; i < state_.size(); ++i)
        for (int c = 0; c < 3; ++c) out[3 * i + c] = std::max(0.0, state_[i].L[c]);
}

// Both error maps in one pass: each point's own clusters first, then the shared clusters it has
// not taken, view by view (a view's estimates read while in cache), adding to each point's
// sums in the order of its clusters as a pass point by point would.
namespace {

// A view's estimates were written in its block's phase and are cold by now, and the loop over
// its clusters reads them slot by slot in no order of address: asking for them in address
// order first lets them stream in (conference-diffuse 640x480 Coherent: result() of its 80 tiles
// 0.31-0.37 -> 0.24-0.27 s).
void prefetch(const void* data, std::size_t bytes) {
#if defined(__GNUC__)
    const char* p = static_cast<const char*>(data);
    for (std::size_t b = 0; b < bytes; b += 64) __builtin_prefetch(p + b);
#else
    (void)data, (void)bytes;
#endif
}

// The luminance error bound at a point of a cluster it still reads from its block's shared
// cut: under U_B, or E where that is tighter (a glossy cluster's E can be the largest of the
// points' own bounds, below what U_B gives: the point stopped because E was within its T).
float shared_error(const SharedCut::Cluster& c, float y_est, float y_upper) {
    return fmin(c.error, error_key(y_est, y_upper));
}

// e += max(L^, U - L^) per channel: a cluster's error bound in RGB (paper eq. 6).
void add_error(double* e, Vec3 est, Vec3 upper) {
    e[0] += fmax(est.x, upper.x - est.x);
    e[1] += fmax(est.y, upper.y - est.y);
    e[2] += fmax(est.z, upper.z - est.z);
}

}  // namespace

void LightcutsTile::settle(std::size_t i) {
    PointState& st = state_[i];
    // A point max_cut stopped reports its own bounds, as a Lightcuts point does: the E and U_B
    // of the shared clusters it did not take bound it too, but loosely, and would report it
    // as stopped above its threshold where its own bounds are within it.
    if (st.cut >= params_.max_cut)
        while (shared_left(st) > 0) take_shared(i, st);
    double* e = &settled_bound_[3 * i];
    e[0] = e[1] = e[2] = 0.0;
    for (const CutEntry& h : st.heap) add_error(e, h.mgv * forest_[h.node].intensity, h.upper);
    settled_largest_[i] = st.heap.empty() ? 0.f : st.heap.front().key;
}

void LightcutsTile::errors(double* bound, float* largest) const {
    std::copy(settled_bound_.begin(), settled_bound_.end(), bound);
    std::copy(settled_largest_.begin(), settled_largest_.end(), largest);
    std::vector<const SharedCut*> views;
    for (const PointState& st : state_)
        if (shared_left(st) > 0) views.push_back(st.shared.get());
    std::sort(views.begin(), views.end(), std::less<const SharedCut*>());  // (< does not order unrelated pointers)
    views.erase(std::unique(views.begin(), views.end()), views.end());
    // A view's points one by one, each point's sums kept in registers over its clusters (a
    // pass cluster by cluster loaded and stored them, and tested every point, for each
    // cluster), with what every point reads of cluster j in terms[j].
    struct Terms {
        Vec3 intensity;
        float y_upper;
    };
    std::vector<Terms> terms;
    for (const SharedCut* view : views) {
        prefetch(view->mgv.data(), view->mgv.size() * sizeof(Vec3));
        terms.clear();
        for (const SharedCut::Cluster& c : view->clusters)
            terms.push_back({forest_[c.node].intensity, luminance(c.upper)});
        for (uint32_t k = 0; k < view->points; ++k) {
            const uint32_t i = view->point[k];
            const PointState& st = state_[i];
            if (st.shared.get() != view) continue;  // no longer shared
            double e[3] = {bound[3 * i], bound[3 * i + 1], bound[3 * i + 2]};
            float worst = largest[i];
            for (std::size_t j = st.next; j < terms.size(); ++j) {
                const SharedCut::Cluster& c = view->clusters[j];
                const Vec3 est = view->mgv_of(c, k) * terms[j].intensity;
                add_error(e, est, c.upper);
                worst = fmax(worst, shared_error(c, luminance(est), terms[j].y_upper));
            }
            std::copy(e, e + 3, bound + 3 * i);
            largest[i] = worst;
        }
    }
}

void LightcutsTile::errors_point_by_point(double* bound, float* largest) const {
    for (std::size_t i = 0; i < state_.size(); ++i) {
        const PointState& st = state_[i];
        double* e = bound + 3 * i;
        e[0] = e[1] = e[2] = 0.0;
        largest[i] = st.heap.empty() ? 0.f : st.heap.front().key;
        for (const CutEntry& h : st.heap) add_error(e, h.mgv * forest_[h.node].intensity, h.upper);
        for (std::size_t k = st.next; k < st.next + shared_left(st); ++k) {
            const SharedCut::Cluster& c = st.shared->clusters[k];
            const Vec3 est = st.shared->mgv_of(c, st.member) * forest_[c.node].intensity;
            add_error(e, est, c.upper);
            largest[i] = fmax(largest[i], shared_error(c, luminance(est), luminance(c.upper)));
        }
    }
}

void LightcutsTile::cut_size(int32_t* out) const {
    for (std::size_t i = 0; i < state_.size(); ++i) out[i] = state_[i].cut;
}

void LightcutsTile::threshold(float* out) const {
    for (std::size_t i = 0; i < state_.size(); ++i) out[i] = threshold_at(state_[i].L);
}

std::size_t LightcutsTile::memory_bytes() const {
    std::size_t bytes = sizeof(*this) + state_.capacity() * sizeof(PointState) +
                        receivers_.capacity() * sizeof(Receiver) + (owns_forest_ ? forest_.memory_bytes() : 0) +
                        (records_.capacity() + answered_.capacity()) * sizeof(InFlight) +
                        (active_.capacity() + visiting_.capacity()) * sizeof(uint32_t) +
                        settled_bound_.capacity() * sizeof(double) + settled_largest_.capacity() * sizeof(float);
    std::unordered_set<const SharedCut*> shared;
    for (const PointState& s : state_) {
        bytes += s.heap.capacity() * sizeof(CutEntry) + s.refined.capacity() * sizeof(int32_t);
        if (s.shared && shared.insert(s.shared.get()).second) bytes += s.shared->memory_bytes();
    }
    return bytes + own_rays_.memory_bytes();
}

}  // namespace clc
