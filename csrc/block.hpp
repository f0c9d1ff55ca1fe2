// Coherent Lightcuts (De Bodt & Dutre): one shared cut per block of pixels.
//
// A block keeps one cut for all its gather points, with every point's own estimate of
// every cluster. Its error for a cluster bounds the error at every point:
//   E = max_p max(L^_p, Y(U_B) - L^_p),   U_B = M_ub(block) * G_ub(block) * I,
// with box-to-box bounds over the block's points (their box, their cone of normals and,
// for glossy points, optionally a 6x6-per-face cubemap of the glossy lobe built once per
// block: off unless asked (`cubemaps`): on the glossy scenes it changed the mean cut by
// 0.02% at most and cost 6-20% of the time (benchmarks/cubemaps.py)). A
// block of one point takes that point's own bound instead, and every point's estimate
// changes as in LightcutsTile (in double, in the same order: the shared child's estimate
// at once, the other's when its ray is answered): one-pixel blocks are Lightcuts.
// Each wave, a block either
//   * finishes, when E of its worst cluster is at most T(min_p L_p): every point then meets
//     its own Lightcuts criterion, since its error is at most E;
//   * splits, when the refinement is not needed by some point (the coherence test): into
//     4 blocks, or into its points when it has fewer than `min_points` or its quarters would
//     be narrower than `min_block` pixels, which continue as per-point Lightcuts; cluster
//     errors are re-estimated for the smaller block only when the old value exceeds the
//     smaller block's T(min L) (paper eq. 1);
//   * or refines its worst cluster for all its points: one coherent batch of shadow rays,
//     contiguous and in the block's point order.
//
// Glossy blocks: box-to-box glossy bounds are loose, so the worst cluster by E is often not
// needed by any point. When the sample finds a point that does not need it, the per-point
// errors of that cluster are evaluated over the block, up to the first above T(min L): if
// none is, E becomes their maximum (a valid, tighter E) and the cluster is done for the
// block; otherwise some point needs it and a sampled one does not, and it is deferred
// (below) with its E. (Put back on the heap with a tighter E instead, such a cluster almost
// never passed the coherence test later: docs/core-performance.md.)
//
// Deferral (our addition): a cluster that some sampled point does not need is set aside
// rather than splitting the block at once, and the block goes on with the next cluster
// that every sampled point needs. Table II's optimal share counts refinements common to
// all pixels of a block, which need not come first in any pixel's order; the paper's
// split at the first incoherent cluster leaves that coherence to the sub-blocks. The
// block splits when nothing but deferred clusters is left above T(min L), or once
// `kMaxDeferred` clusters wait (a block across an edge would otherwise test in vain).
// Deferred clusters go back on the cut of the sub-blocks and handed-off points, so every
// pixel still meets its own criterion.
//
// The coherence test (paper eq. 2): a block is incoherent if some point may not need the
// refinement. We evaluate it exactly, with per-point bounds, at a fixed sample of the
// block's points (the ones nearest its corners and its centre) instead of the paper's
// box-based minimum upper bound U_min (appendix eq. 8-12). Both are heuristics that only
// decide when to split (the guarantee comes from E alone); the sample costs five bound
// evaluations, like the paper's O(1) estimate, and is exact where it looks, whereas U_min
// from boxes underestimates the bound and splits blocks that are still coherent.
//
// Several refinements a wave (as in cut.hpp): while a block's rays are in flight, it
// refines its next cluster at once if select() would do so whatever the answers: that
// cluster stays on top (no cluster in flight can get a larger E), above T(min L) and needed
// by every sampled point at the largest possible estimates. Clusters are ordered by E, then
// by node id, so that the order depends on the cut alone and not on when a cluster joined
// the heap.
#pragma once
#include <array>
#include <cstdint>
#include <memory>
#include <vector>

#include "cut.hpp"

namespace clc {

// What the block bounds need to know about a set of gather points.
struct BlockGeometry {
    Box points;                 // box of positions
    Vec3 normal_axis;           // cone of shading normals
    Frame normal;               // its axis and basis
    float normal_cos;           // cos of its half-angle (<= -1: the whole sphere)
    Vec3 diffuse_max;           // per channel, over the points
    Vec3 specular_max;          // per channel, over the glossy points
    bool glossy = false;
    float exponent_min = 0, exponent_max = 0, cos_view_min = 1;
    Box wo;                     // box of view directions of the glossy points
};

// Upper bound of the glossy term k_s D / (4 n.v) per direction cell of a cube map
// (6 faces x 6 x 6 cells), over every glossy point of a block.
struct Cubemap {
    static constexpr int kSide = 6, kCells = 6 * kSide * kSide;
    std::array<Vec3, kCells> bound;
};

struct BlockStats {
    int64_t cubemaps_built = 0, blocks_refined = 0, blocks_split = 0, points_handed_off = 0;
    std::size_t block_memory_max = 0;
};

class CoherentTile {
public:
    // `px`, `py`: pixel coordinates of each point; blocks are aligned squares of side
    // `block` in pixel space (the tile is a union of such squares). `min_block` 1: blocks
    // split down to single pixels (but for `min_points`).
    CoherentTile(GatherPoints points, const int32_t* px, const int32_t* py, Materials materials,
                 VPLs vpls, const std::vector<Tree>& trees, CutParams params, int32_t block,
                 int32_t min_points, bool cubemaps = false, int32_t min_block = 1);
    // The same with trees packed once for every tile of a render (see LightcutsTile).
    CoherentTile(GatherPoints points, const int32_t* px, const int32_t* py, Materials materials,
                 std::shared_ptr<const Forest> forest, CutParams params, int32_t block, int32_t min_points,
                 bool cubemaps = false, int32_t min_block = 1);
    // The per-point engine writes into this tile's ray buffer: not copyable or movable.
    CoherentTile(const CoherentTile&) = delete;
    CoherentTile& operator=(const CoherentTile&) = delete;

    const ShadowRays& begin();
    // As LightcutsTile::advance: `count` must be the size of the last wave.
    const ShadowRays& advance(const uint8_t* occluded, std::size_t count);
    std::size_t active() const { return blocks_.size() + cuts_.active(); }

    LightcutsTile& cuts() { return cuts_; }   // per-point results once active() == 0
    const LightcutsTile& cuts() const { return cuts_; }
    // (n, levels) cut size of each point when it left its last block of side >= levels[k].
    const std::vector<int32_t>& built_before_split() const { return built_; }
    const std::vector<int32_t>& levels() const { return levels_; }
    const BlockStats& block_stats() const { return stats_; }
    // cuts().counters() with the blocks' selection phase split into shading and bounds.
    CutCounters counters() const;

    static constexpr std::size_t kMaxDeferred = 8;

    // U_B (RGB) of each global node of `nodes` over one block of the tile's points `points`,
    // with a cube map where the tile builds them (tests: the bound against each point's truth).
    std::vector<Vec3> block_uppers_of(const std::vector<uint32_t>& points, const std::vector<int32_t>& nodes);

    struct Entry {               // a cluster on a block's cut that may still be refined
        float error;             // E (luminance), the heap key
        int32_t node;            // global node id (see Forest)
        Vec3 upper;              // U_B (RGB)
        uint32_t slot;           // its per-point estimates: mgv_[slot * n + k]
        bool tight = false;      // error is the max of the per-point errors, not from U_B
    };

private:
    // A refinement whose `other` child (the one with a new representative) awaits its rays;
    // the `share` child (the parent's representative) is on the heap already.
    struct InFlight {
        Entry parent;
        int32_t share, other;    // global node ids
        uint32_t other_slot;
        Vec3 other_upper;        // its U_B
        float other_hi;          // the largest E it can get, whatever the answers
    };
    struct Block {
        // int64: x0 + side reaches 2^32 for int32 pixel coordinates and block sides.
        int64_t x0, y0, side;
        std::vector<uint32_t> samples;  // coherence-test points (local indices)
        std::vector<uint32_t> pts;
        std::vector<double> L;   // (n, 3)
        std::vector<Entry> heap;
        std::vector<Entry> deferred;  // clusters some sampled point does not need: not refined here
        std::vector<Vec3> mgv;   // (slots, n)
        std::vector<uint32_t> free_slots;
        int32_t cut = 0;
        BlockGeometry geo;
        std::unique_ptr<Cubemap> cube;
        // The refinements in flight, in order: their `other` children's rays are in the wave.
        std::vector<InFlight> pending;
        std::vector<int64_t> ray;  // (pending, n) ray index in the wave, -1 for none
        std::vector<double> L_hi;  // (n, 3) the estimates if every ray in flight is unoccluded
        std::vector<float> fields;  // a diffuse block's points by field, for shade4_lanes (FieldLanes)
    };

    void init_geometry(Block& b) const;  // also picks the coherence-test sample
    uint32_t new_slot(Block& b);
    float block_error(Block& b, int32_t node, uint32_t slot, Vec3* upper);
    float block_error(const Block& b, int32_t node, uint32_t slot, Vec3 upper) const;
    float tight_error(Block& b, const Entry& e, float limit);
    Vec3 block_upper(Block& b, int32_t node);
    void block_uppers(Block& b, int32_t a, int32_t c, Vec3 out[2]);  // of two clusters at once
    float threshold_min(const Block& b, const std::vector<double>& L) const;
    bool coherent(Block& b, const Entry& e);
    bool coherent_top(Block& b, float t_min);  // defers clusters until the top one is coherent
    bool needs(Block& b, const Entry& e, uint32_t k, float threshold);
    bool surely_refines(Block& b);  // with refinements in flight: the next step is certain
    void refine(Block& b);
    float shade(Block& b, const InFlight& r, bool first);  // refine()'s pass over the points
    void consume(Block& b, const uint8_t* occluded);
    void bound(Block& b);
    // Finishes the block, splits it (children go to `out` or to per-point cuts), or
    // refines it (it goes to `out` with its rays in the wave).
    void select(std::vector<Block>& out, Block&& b);
    void split(std::vector<Block>& out, Block&& b);
    void hand_off(Block& b, bool active);
    void undefer(Block& b);  // deferred clusters back on the heap
    void record_built(const Block& b, int64_t child_side);
    std::size_t memory_bytes(const Block& b) const;
    // Adds the ticks of its scope to one part of a sampled selection (see select_split_).
    struct Timed;

    // The points' fields are read from cuts_' receivers, its copy made with the tile (the
    // caller's arrays may change in place once it is made); the pixels are read where they
    // are, and begin() checks them again.
    std::size_t point_count_;
    const int32_t* px_;
    const int32_t* py_;
    CutParams params_;
    int32_t block_side_, min_points_, min_block_;
    bool cubemaps_;
    int32_t block_cut_limit_;  // the largest cut a block refines for all its points
    LightcutsTile cuts_;
    std::vector<Block> blocks_;
    ShadowRays rays_;          // the wave: blocks' rays and the per-point cuts' rays
    bool started_ = false;
    std::vector<int32_t> levels_;
    std::vector<int32_t> built_;
    BlockStats stats_;
    // The selection phase (coherence tests, block refinements, splits and hand-offs) is timed
    // as a whole, its per-point refinements excluded (their own engine times them); one
    // top-level selection in SampledSplit::kSampleEvery is timed part by part (shading:
    // the refinements' loops over the points; bounds: block errors and bounds, coherence
    // tests, block geometry and re-estimation; the rest, heaps and the cuts' copies, is
    // bookkeeping), and the phase's time is split in the sampled proportions (timing.hpp).
    SampledSplit select_split_;
    double select_s_ = 0;
    bool sampling_ = false;
    uint64_t excluded_ = 0;  // ticks of per-point refinement inside the sampled selection
};

}  // namespace clc
