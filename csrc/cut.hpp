// Per-point cut refinement (Lightcuts, Walter et al. 2005), in waves of shadow rays.
//
// Every gather point of a tile starts with the cut of the tree roots. A refinement replaces
// the cluster with the largest error bound (paper eq. 6) by its two children: the child that
// shares the parent's representative reuses its M*G*V, the other needs one shadow ray. The
// rays of a wave go to the tracer together; `advance` consumes their answers. A point is
// done when its largest error is at most T = error * Y(L) + floor, or its cut has max_cut
// clusters.
//
// Several refinements a visit. A point waits for its rays only when their answers could
// change what it does next: while rays are in flight, it refines its next cluster at once if
// that cluster comes first whatever the answers (the pending children's error bounds lie
// between their values for an occluded and a visible representative, both known) and the
// point cannot be done under any answer (its estimate lies between its known part and the
// sum with every pending child visible, and T grows with the estimate). Refinements happen
// in the order and number of one refinement a wave; only the rounding of the running sum L
// differs (its terms are added in another order), which a margin on the threshold keeps out
// of every decision taken ahead. A point is visited once a wave: its heap stays in cache for
// all its refinements of the wave, and a tile needs fewer, fuller waves.
#pragma once
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <memory>
#include <vector>

#include "forest.hpp"
#include "timing.hpp"

namespace clc {

struct CutParams {
    float error;            // relative threshold a
    float floor;            // absolute threshold floor f * L_a (luminance)
    int32_t max_cut;        // maximum number of clusters in a cut
    ShadingParams shading;
    float ray_offset;       // metres
    Vec3 luminance;         // weights of Y = w . RGB
};

// Decisions taken ahead of the answers compare the largest error bound with T at the
// largest possible estimate, raised by this factor: L's running sum is rounded in another
// order than it will be when the answers are in (double, ~1e-16 relative a term), and T is a
// float (~6e-8 relative a rounding); 1e-5 covers both with room to spare. Nearer than that,
// the point waits for its answers and decides on its exact L.
constexpr float kAheadMargin = 1.f + 1e-5f;

// An estimate's running sum (double) plus, or minus, a term.
inline void add(double* L, Vec3 v) {
    L[0] += v.x;
    L[1] += v.y;
    L[2] += v.z;
}
inline void subtract(double* L, Vec3 v) {
    L[0] -= v.x;
    L[1] -= v.y;
    L[2] -= v.z;
}

// A wave's shadow rays as embreex reads them: origins and directions (n, 3), tfar (n,). The
// buffers are kept across waves and a ray is appended with one capacity check (seven
// std::vector push_backs, each with its own, would be half the cost of setting up a ray). A
// wave's buffers may be shared with its reader (the binding hands them to NumPy without a
// copy): a wave that starts while the last one is still held is written into a second set,
// the one before it, which the reader has let go of by then (or into fresh buffers).
class ShadowRays {
public:
    using Buffer = std::shared_ptr<float[]>;

    ShadowRays() = default;
    // A copy would share the buffers it writes into.
    ShadowRays(const ShadowRays&) = delete;
    ShadowRays& operator=(const ShadowRays&) = delete;

    std::size_t size() const { return size_; }
    void clear();
    uint32_t push(Vec3 o, Vec3 d, float far) {  // returns the ray's index in the wave
        if (size_ == now_.capacity) grow();
        float* const po = now_.origin.get() + 3 * size_;
        float* const pd = now_.direction.get() + 3 * size_;
        po[0] = o.x, po[1] = o.y, po[2] = o.z;
        pd[0] = d.x, pd[1] = d.y, pd[2] = d.z;
        now_.tfar[size_] = far;
        return static_cast<uint32_t>(size_++);
    }
    // Room for four rays at the end of the wave, for a caller that writes them itself: their
    // origins and directions as 12 floats each (x0 y0 z0 x1 ...), their 4 tfar.
    struct Four {
        float *origin, *direction, *tfar;
        uint32_t first;  // the first one's index in the wave
    };
    Four push4() {
        if (size_ + 4 > now_.capacity) grow();
        const Four f{now_.origin.get() + 3 * size_, now_.direction.get() + 3 * size_, now_.tfar.get() + size_,
                     static_cast<uint32_t>(size_)};
        size_ += 4;
        return f;
    }
    const float* origin() const { return now_.origin.get(); }
    const float* direction() const { return now_.direction.get(); }
    const float* tfar() const { return now_.tfar.get(); }
    // The same buffers, for a reader that keeps them past the next wave (see clear()).
    const Buffer& origin_buffer() const { return now_.origin; }
    const Buffer& direction_buffer() const { return now_.direction; }
    const Buffer& tfar_buffer() const { return now_.tfar; }
    std::size_t memory_bytes() const { return 7 * (now_.capacity + spare_.capacity) * sizeof(float); }

private:
    struct Set {
        Buffer origin, direction, tfar;
        std::size_t capacity = 0;
        bool held() const { return origin.use_count() > 1 || direction.use_count() > 1 || tfar.use_count() > 1; }
    };
    void grow();
    Set now_, spare_;
    std::size_t size_ = 0;
};

// Throws std::invalid_argument unless `count` answers were given for the `rays` of the wave.
void check_answers(std::size_t count, std::size_t rays);

// A gather point as the refinement reads it, with what every bound and shading of it would
// otherwise recompute: one record of two cache lines.
struct alignas(64) Receiver {
    Vec3 x;            // position, metres
    Vec3 origin;       // shadow-ray origin: x offset along the geometric normal
    Vec3 wo;           // unit direction toward the viewer
    float nv;          // max(n.wo, min_cos_view)
    Frame n;           // unit shading normal (facing the viewer) and its basis
    Material mat;
};

std::vector<Receiver> receivers(const GatherPoints& points, const Materials& materials, const CutParams& params);

// The shadow ray from a receiver toward a node's representative: from the offset origin,
// stopping `ray_offset` short of a positional VPL (which lies on a surface that would
// otherwise occlude its own light), unbounded toward a directional one.
struct RayTo {
    Vec3 dir;
    float tfar;
};
inline RayTo shadow_ray(const Receiver& r, const Node& node, float ray_offset) {
    const Vec3 p = node.rep_position;
    if (node.kind() == kDirectional) return {p, INFINITY};  // as in brute_force.cpp
    const Vec3 d = p - r.origin;
    const float len = length(d);
    return {len > 0.f ? d * (1.f / len) : Vec3{0.f, 0.f, 1.f}, fmax(0.f, len - ray_offset)};
}

// Appends it to the wave; returns its index. (Inline: a call of its own in the block loop
// cost more than its set-up.)
inline uint32_t append_shadow_ray(ShadowRays& rays, const Receiver& r, const Node& node, float ray_offset) {
    const RayTo ray = shadow_ray(r, node, ray_offset);
    return rays.push(r.origin, ray.dir, ray.tfar);
}

// M * G of a node's representative at a receiver (RGB, per unit intensity, unoccluded).
inline Vec3 contribution(const Receiver& r, const Node& node, const ShadingParams& sp) {
    const LightSample s = sample_light(node.kind(), node.rep_position, node.rep_normal, r.x, sp);
    if (!(s.geometric > 0.f)) return {0.f, 0.f, 0.f};
    return material_term(r.mat, r.n.axis(), s.wi, r.wo, r.nv) * s.geometric;
}

// One node's representative at W receivers: M * G (per unit intensity, unoccluded) and
// the shadow ray toward it (direction and tfar; its origin is the receiver's), channel by
// channel across the receivers: a coherent block refines one cluster for all its points.
template <int W>
struct ShadingLanes {
    float mg[3][W], dir[3][W], tfar[W];
    Vec3 mg_of(int j) const { return {mg[0][j], mg[1][j], mg[2][j]}; }
    Vec3 dir_of(int j) const { return {dir[0][j], dir[1][j], dir[2][j]}; }
};
using Shading4 = ShadingLanes<4>;
// The same floats as contribution() and shadow_ray() of each receiver (shade4_one_by_one):
// in SSE lanes (a glossy receiver's lobe too, its power one receiver at a time; `diffuse`:
// none is glossy), one receiver at a time where there are none.
void shade4(const Receiver* const r[4], const Node& node, const ShadingParams& sp, float ray_offset, bool diffuse,
            Shading4& out);
void shade4_one_by_one(const Receiver* const r[4], const Node& node, const ShadingParams& sp, float ray_offset,
                       Shading4& out);

struct CutCounters {
    int64_t shadow_rays = 0, bound_evals = 0, refinements = 0;
    double estimate_s = 0, error_s = 0;   // shading (and ray set-up), bounds: seconds
    double points_s = 0;                  // in per-point refinement, split by SampledSplit
};

// A cluster on a point's cut that may still be refined (leaves are exact and leave the heap).
struct CutEntry {
    float key;            // luminance error bound max(L^, Y(U) - L^) (heap key)
    int32_t node;         // global node id (see Forest)
    Vec3 mgv;             // M * G * V at the representative, per unit intensity
    Vec3 upper;           // U = M_ub * G_ub * I (RGB)
};

// Refinement order: the larger key first, equal keys by node id. A total order, so that the
// order of refinements depends on the cut alone, not on the history of its heap.
inline bool operator<(const CutEntry& a, const CutEntry& b) {
    return a.key < b.key || (a.key == b.key && a.node < b.node);
}
// The same order as one integer, for a point's heap (cut.cpp): keys are bounds of
// non-negative estimates' errors, canonical (error_key never gives -0, which equals +0 as a
// float but not as bits), and the bits of non-negative floats order as the floats do; nodes
// are non-negative.
static_assert(offsetof(CutEntry, key) == 0 && offsetof(CutEntry, node) == 4, "heap_rank reads key and node as one");
inline uint64_t heap_rank(const CutEntry& e) {
    uint64_t v;  // key in the low half, node in the high one
    std::memcpy(&v, &e, sizeof v);
    return v << 32 | v >> 32;
}
// The same from a key and a node (for an entry just built: see dary_sift_down).
inline uint64_t heap_rank(float key, int32_t node) {
    uint32_t k;
    std::memcpy(&k, &key, sizeof k);
    return static_cast<uint64_t>(k) << 32 | static_cast<uint32_t>(node);
}

// The error bound max(L^, Y(U) - L^) of an estimate of luminance `est` (paper eq. 6).
inline float error_key(float est, float upper) { return fmax(est, upper - est) + 0.f; }  // (+0: no -0)

// A block's cut as its points take it over (Coherent Lightcuts' hand-off), shared by them
// and read-only: the block's clusters by decreasing (E, node), E bounding the cluster's error
// at every point of the block, and every point's estimates. A point evaluates its own bound
// of a cluster only when the cluster comes first, and of the next one with it, in the same
// lanes (LightcutsTile::refine). (E and a point's own bound are two bounds of one error, and
// neither is always the tighter: the own bound exceeds E at ~1% of the conversions, so when
// a cluster's own bound joins the heap shapes the order of refinements at a few pixels.)
struct SharedCut {
    struct Cluster {
        float error;      // E, luminance
        int32_t node;     // global node id
        Vec3 upper;       // U_B (RGB)
        uint32_t slot;    // its estimates: mgv[slot * points + k] for the block's point k
    };
    std::vector<Cluster> clusters;
    std::vector<Vec3> mgv;
    std::size_t points = 0;
    std::vector<uint32_t> point;  // the tile's index of the block's point k
    Vec3 mgv_of(const Cluster& c, uint32_t k) const { return mgv[c.slot * points + k]; }
    std::size_t memory_bytes() const {
        return sizeof(*this) + clusters.capacity() * sizeof(Cluster) + mgv.capacity() * sizeof(Vec3) +
               point.capacity() * sizeof(uint32_t);
    }
};

class LightcutsTile {
public:
    // `roots`: start every point from the cut of the tree roots; otherwise points are idle
    // until `seed` hands them a cut (Coherent Lightcuts' blocks of < 10 points).
    LightcutsTile(GatherPoints points, Materials materials, VPLs vpls, const std::vector<Tree>& trees,
                  CutParams params, bool roots = true);
    // The same with trees packed once for every tile of a render (read-only: tiles on
    // several threads may share it).
    LightcutsTile(GatherPoints points, Materials materials, std::shared_ptr<const Forest> forest, CutParams params,
                  bool roots = true);
    // It may write into its own ray buffer (see use_rays): not copyable or movable.
    LightcutsTile(const LightcutsTile&) = delete;
    LightcutsTile& operator=(const LightcutsTile&) = delete;

    // Starts point i from the cut of the tree roots (its rays join the current wave).
    void start(std::size_t i);
    // Gives point i a cut to continue from (or to keep, if !active): `heap` with the point's
    // own error bounds, in any order, and the clusters of `shared` (the point is its
    // `member`-th point), whose own bounds are evaluated only as they come first. An active
    // point refines at once: its rays join the current wave.
    void seed(std::size_t i, std::vector<CutEntry> heap, std::shared_ptr<const SharedCut> shared, uint32_t member,
              const double L[3], int32_t cut, bool active);

    // The rays of the initial cuts (tree roots).
    const ShadowRays& begin();
    // Consumes the answers to the last wave (one bool a ray, `count` its size, else
    // std::invalid_argument and no change) and returns the next wave.
    const ShadowRays& advance(const uint8_t* occluded, std::size_t count);
    // The same, appending the next wave's rays to the current ray buffer (cleared by its
    // owner): for an engine that shares one buffer with this one (see use_rays).
    void step(const uint8_t* occluded);
    // Emit rays into `rays` (owned by the caller) instead of this tile's own buffer.
    void use_rays(ShadowRays* rays) { rays_ = rays; }
    std::size_t active() const { return active_.size(); }

    // Results, valid once active() == 0; each (n,) or (n, 3), written into the buffers.
    void radiance(double* out) const;             // (n, 3)
    // (n, 3) sum over the cut of max(L^, U - L^) per channel, and (n,) the luminance error
    // of the worst cluster left (<= T unless the cut reached max_cut). A cluster a point still
    // reads from its block's shared cut counts with the block's U_B (RGB) and with the smaller
    // of E and its error under U_B (luminance).
    void errors(double* bound, float* largest) const;
    // The same, point by point over the tile (each point's heap, then what it still reads of
    // its shared cut): the reference errors() is tested against.
    void errors_point_by_point(double* bound, float* largest) const;
    void cut_size(int32_t* out) const;            // (n,)
    void threshold(float* out) const;             // (n,) T at the final estimate
    // Record every point's refined clusters (for Fig. 1 and Table II, optimal).
    void track_refinements() { track_ = true; }
    bool tracking() const { return track_; }
    // For aligned squares of each side in `sides`: per point, the size of the cut formed by
    // the refinements common to every point of its square (out (n, sides)), and a hash of
    // its own set of refinements (equal cuts, equal hashes; hash (n,)).
    void common_refinements(const int32_t* px, const int32_t* py, const std::vector<int32_t>& sides,
                            int32_t* out, uint64_t* hash) const;
    // The clusters left on every cut that are not leaves: (point, tree, node) triples, and
    // whether the point still reads the cluster from its block's shared cut (its bound there
    // is the block's; 0: the point's own bound).
    void remaining(std::vector<int32_t>& point, std::vector<int32_t>& tree, std::vector<int32_t>& node,
                   std::vector<uint8_t>& from_block) const;

    // The error bound of a cluster at point i (per-point bounds), with its estimate mgv * I.
    CutEntry entry(std::size_t i, int32_t node, Vec3 mgv);
    // entry(i, node, mgv).key > threshold, with the bound evaluated only where the estimates
    // cannot answer (Coherent Lightcuts' coherence test).
    bool needs(std::size_t i, int32_t node, Vec3 mgv, float threshold);
    // For the tests: shade4() at points i[0..3] toward a node's representative (in lanes)
    // into out[0], shade4_one_by_one() into out[1], and where the four are diffuse, the lanes
    // from a block's rows of their fields into out[2], and in the x86-64-v3 build's eight
    // lanes into out[3] (else out[1] again): the same floats.
    void shade4_each_way(const std::size_t i[4], int32_t node, Shading4 out[4]) const;
    // For the tests: two clusters' entries at point i three ways, into out[0..5]: entries()
    // (a refinement's pair, in SSE lanes where it can be), entry() of each, and the scalar
    // bounds of each; the three must be the same floats. Counters unchanged.
    void entries_three_ways(std::size_t i, int32_t a, Vec3 mgv_a, int32_t b, Vec3 mgv_b, CutEntry out[6]);
    Vec3 contribution(std::size_t i, int32_t node) const {
        return clc::contribution(receivers_[i], forest_[node], params_.shading);
    }
    // The threshold T = error * Y + floor at an estimate L, or at its luminance Y.
    float threshold_at(const double L[3]) const { return threshold(luminance(L)); }
    float threshold(float y) const { return params_.error * fmax(0.f, y) + params_.floor; }
    // Y of a double estimate, in double, and rounded once to float.
    double luminance_double(const double* c) const {
        return c[0] * params_.luminance.x + c[1] * params_.luminance.y + c[2] * params_.luminance.z;
    }
    float luminance(const double* c) const { return static_cast<float>(luminance_double(c)); }
    const Forest& forest() const { return forest_; }
    const Receiver& receiver(std::size_t i) const { return receivers_[i]; }
    CutCounters& counters_mut() { return counters_; }
    // With the time in per-point refinement split into estimate and error (the rest of it,
    // heap and cut bookkeeping, is neither).
    CutCounters counters() const;
    std::size_t memory_bytes() const;

private:
    // A cluster that joined a cut with its representative's shadow ray in the wave.
    struct InFlight {
        int32_t node;
        uint32_t ray;          // index in the wave
        Vec3 mg;               // M * G at its representative (unoccluded)
        Vec3 est;              // mg * I
        Vec3 upper;            // U (RGB; non-leaves)
        float key_visible;     // its error bound if the ray is not occluded
        float key_occluded;    // and if it is
        bool leaf;
    };
    struct PointState {
        double L[3] = {0, 0, 0};
        int32_t cut = 0;
        uint32_t first = 0, count = 0;  // its clusters in flight: records_[first, first + count)
        bool active = false;
        std::vector<CutEntry> heap;
        std::shared_ptr<const SharedCut> shared;  // clusters not yet on the heap: from `next` on
        uint32_t member = 0, next = 0;
        std::vector<int32_t> refined;   // global node ids (when tracking)
    };

    // entry() by the scalar bounds (non-SSE builds, boxes that need rescaling, pairs of two kinds).
    CutEntry scalar_entry(const Receiver& r, int32_t node, Vec3 mgv) const;
    // entry() for two clusters at once (refine()'s children; the same values).
    void entries(std::size_t i, int32_t a, const Vec3& mgv_a, int32_t b, const Vec3& mgv_b, CutEntry& ea, CutEntry& eb);
    // entries() and entry() in SSE lanes, diffuse or glossy receiver (false, with nothing written,
    // where they cannot be; see there).
    bool entries_sse(const Receiver& r, int32_t a, const Vec3& mgv_a, int32_t b, const Vec3& mgv_b, CutEntry& ea,
                     CutEntry& eb) const;
    bool entry_sse(const Receiver& r, int32_t node, const Vec3& mgv, CutEntry& e) const;

    // The stop criterion, in one place: done when the cut is full or its largest error
    // bound is within T(L). `surely_continues`: not done under any answer to the rays in
    // flight, for an estimate of at most L_hi (T grows with L).
    bool done(const PointState& st, float top_key) const {
        return st.cut >= params_.max_cut || !(top_key > threshold_at(st.L));
    }
    bool surely_continues(const PointState& st, float top_key, const double L_hi[3]) const;

    void visit(std::size_t i, const uint8_t* occluded);  // consume the answers, then refine
    template <typename F> void sampled(F&& work);        // runs a visit, timed if sampled
    void refine(std::size_t i);                          // as far as the answers allow
    void take_shared(std::size_t i, PointState& st);  // refine()'s parts
    bool refine_top(std::size_t i, PointState& st, double L_hi[3], uint64_t& pending);
    bool send(std::size_t i, int32_t node);              // a new representative's ray
    uint64_t record(int32_t node, uint32_t ray, const Vec3& mg, const Vec3& est, bool leaf,
                    const CutEntry& bound);              // a cluster in flight
    void push(PointState& st, const CutEntry& e);
    void settle(std::size_t i);                          // a finished point's heap terms of errors()
    // The shared clusters a point has not taken yet.
    static std::size_t shared_left(const PointState& st) {
        return st.shared ? st.shared->clusters.size() - st.next : 0;
    }
    float luminance(Vec3 c) const { return dot(c, params_.luminance); }

    std::shared_ptr<const Forest> shared_forest_;
    const Forest& forest_;
    bool owns_forest_ = false;  // built for this tile alone (counted in memory_bytes)
    std::vector<Receiver> receivers_;
    CutParams params_;
    std::vector<PointState> state_;
    // errors()'s terms of each finished point's heap, summed as it finishes, while its heap is
    // in cache (at the end of a tile its heaps are not: 1024 points' are ~3 MB).
    std::vector<double> settled_bound_;  // (n, 3)
    std::vector<float> settled_largest_;  // (n,)
    std::vector<InFlight> records_, answered_;  // this wave's clusters in flight, the last wave's
    std::vector<uint32_t> active_, visiting_;   // points with clusters in flight, this wave's and the last's
    ShadowRays own_rays_;
    ShadowRays* rays_ = &own_rays_;
    CutCounters counters_;
    SampledSplit split_;
    bool timing_ = false;    // the current visit is sampled
    uint32_t reads_ = 0;     // inner intervals timed in it
    // An inner interval of a sampled visit (entry()'s bounds, a ray's set-up), added to `part`.
    uint64_t part_start() const { return timing_ ? ticks() : 0; }
    void part_end(uint64_t& part, uint64_t t0) {
        if (!timing_) return;
        part += split_.since(t0);
        ++reads_;
    }
    bool roots_;
    bool track_ = false;
};

}  // namespace clc
