// Per-point cut refinement (Lightcuts, Walter et al. 2005), in waves of shadow rays.
//
// Every gather point of a tile starts with the cut of the tree roots. A wave advances
// every active point by one refinement: the cluster with the largest error bound
// (paper eq. 6) is replaced by its two children. The child that shares the parent's
// representative reuses its M*G*V; the other needs one shadow ray. The rays of a wave
// go to the tracer together; `advance` consumes their answers. A point is done when its
// largest error is at most T = error * Y(L) + floor, or its cut has max_cut clusters.
#pragma once
#include <cstdint>
#include <vector>

#include "bounds.hpp"

namespace clc {

// One light tree (see light_tree.py): m nodes, leaves first, root = m - 1.
struct Tree {
    VPLKind kind;
    const int32_t* left;       // (m,) -1 at leaves
    const int32_t* right;      // (m,)
    const int32_t* rep;        // (m,) representative VPL (global index), one of the children's
    const float* intensity;    // (m, 3)
    const float* box_min;      // (m, 3)
    const float* box_max;      // (m, 3)
    const float* cone_axis;    // (m, 3)
    const float* cone_cos;     // (m,)
    std::size_t count;

    bool is_leaf(int32_t n) const { return left[n] < 0; }
    ClusterBounds bounds(int32_t n) const {
        return {kind, {load3(box_min + 3 * n), load3(box_max + 3 * n)}, load3(cone_axis + 3 * n), cone_cos[n]};
    }
};

struct CutParams {
    float error;            // relative threshold a
    float floor;            // absolute threshold floor f * L_a (luminance)
    int32_t max_cut;        // maximum number of clusters in a cut
    ShadingParams shading;
    float ray_offset;       // metres
    Vec3 luminance;         // weights of Y = w . RGB
};

struct ShadowRays {
    std::vector<float> origin, direction, tfar;
    std::size_t size() const { return tfar.size(); }
    void clear() { origin.clear(); direction.clear(); tfar.clear(); }
};

// Throws std::invalid_argument unless `count` answers were given for the `rays` of the wave.
void check_answers(std::size_t count, std::size_t rays);

// Appends the shadow ray from gather point i toward VPL j: from the point offset along
// its geometric normal, stopping `ray_offset` short of a positional VPL (which lies on a
// surface that would otherwise occlude its own light), unbounded toward a directional one.
void append_shadow_ray(ShadowRays& rays, const GatherPoints& points, const VPLs& vpls, std::size_t i,
                       int32_t j, float ray_offset);

struct CutCounters {
    int64_t shadow_rays = 0, bound_evals = 0, refinements = 0;
    double estimate_s = 0, error_s = 0, rest_s = 0;
};

// A cluster on a cut that may still be refined (leaves are exact and leave the heap).
struct CutEntry {
    float key;            // luminance error bound max(L^, Y(U) - L^) (heap key)
    int32_t tree, node;
    Vec3 mgv;             // M * G * V at the representative, per unit intensity
    Vec3 upper;           // U = M_ub * G_ub * I (RGB)
};

inline bool operator<(const CutEntry& a, const CutEntry& b) { return a.key < b.key; }

class LightcutsTile {
public:
    // `roots`: start every point from the cut of the tree roots; otherwise points are idle
    // until `seed` hands them a cut (Coherent Lightcuts' blocks of < 10 points).
    LightcutsTile(GatherPoints points, Materials materials, VPLs vpls, std::vector<Tree> trees,
                  CutParams params, bool roots = true);

    // Starts point i from the cut of the tree roots (its rays join the current wave).
    void start(std::size_t i);
    // Gives point i a cut to continue from (or to keep, if !active); `heap` in any order.
    void seed(std::size_t i, std::vector<CutEntry> heap, const double L[3], int32_t cut, bool active);

    // The rays of the initial cuts (tree roots).
    const ShadowRays& begin();
    const ShadowRays& rays() const { return rays_; }
    // Consumes the answers to the last wave (one bool a ray, `count` == rays().size(), else
    // std::invalid_argument and no change) and returns the next wave.
    const ShadowRays& advance(const uint8_t* occluded, std::size_t count);
    std::size_t active() const { return active_; }

    // Results, valid once active() == 0; each (n,) or (n, 3), written into the buffers.
    void radiance(double* out) const;             // (n, 3)
    void error_bound(double* out) const;          // (n, 3): sum over the cut of max(L^, U - L^)
    void cut_size(int32_t* out) const;            // (n,)
    void largest_error(float* out) const;         // (n,) luminance error of the worst cluster left
    void threshold(float* out) const;             // (n,) T at the final estimate
    // Record every point's refined clusters (for Fig. 1 and Table II, optimal).
    void track_refinements() { track_ = true; }
    // For aligned squares of each side in `sides`: per point, the size of the cut formed by
    // the refinements common to every point of its square (out (n, sides)), and a hash of
    // its own set of refinements (equal cuts, equal hashes; hash (n,)).
    void common_refinements(const int32_t* px, const int32_t* py, const std::vector<int32_t>& sides,
                            int32_t* out, uint64_t* hash) const;
    // The clusters left on every cut that are not leaves: (point, tree, node) triples.
    void remaining(std::vector<int32_t>& point, std::vector<int32_t>& tree, std::vector<int32_t>& node) const;
    // The error bound of a cluster at point i (per-point bounds), and its estimate.
    CutEntry entry(std::size_t i, int32_t tree, int32_t node, Vec3 mgv);
    Vec3 contribution_mg(std::size_t point, const Tree& t, int32_t node) const;
    float threshold_at(const double L[3]) const;
    const std::vector<Tree>& trees() const { return trees_; }
    CutCounters& counters_mut() { return counters_; }
    const CutCounters& counters() const { return counters_; }
    std::size_t memory_bytes() const;

private:
    struct Pending {          // a cluster that joined the cut in the last wave
        int32_t tree, node;
        Vec3 mg;              // M * G at its representative (unoccluded)
        int64_t ray;          // index of its shadow ray in the wave, -1 for none
        bool reuse;           // shares the parent's representative: mg already includes V
    };
    struct PointState {
        std::vector<CutEntry> heap;
        std::vector<Pending> pending;
        double L[3] = {0, 0, 0};
        int32_t cut = 0;
        bool active = false;
        std::vector<int32_t> refined;  // node ids offset by tree (when tracking)
    };

    void add_pending(std::size_t point, int32_t tree, int32_t node, Vec3 mg, bool reuse);
    void consume(std::size_t point, const uint8_t* occluded);  // estimate phase
    void bound(std::size_t point);                              // error phase
    void select(std::size_t point);                             // next refinement
    float luminance(Vec3 c) const { return dot(c, params_.luminance); }
    float luminance(const double* c) const;

    GatherPoints points_;
    Materials materials_;
    VPLs vpls_;
    std::vector<Tree> trees_;
    CutParams params_;
    std::vector<PointState> state_;
    ShadowRays rays_;
    std::size_t active_ = 0;
    CutCounters counters_;
    bool roots_;
    bool track_ = false;
    std::vector<int32_t> node_offset_;  // first global node id of each tree
};

}  // namespace clc
