// The light trees as the refinement loops read them: every node of every tree in one array,
// one 128-byte record a node (two cache lines that the adjacent-line prefetcher fetches
// together), indexed by a global node id: tree k's node n is id offset(k) + n.
//
// A node holds what a bound needs (box, cone with the basis of its axis, intensity), its
// children, and what shading and the shadow ray need (the representative VPL's position
// and normal): a refinement touches two adjacent lines a child instead of the ten arrays of
// the Python layout (light_tree.py) plus the VPL arrays.
#pragma once
#include <cstdint>
#include <cstring>
#include <vector>

#include "bounds.hpp"

namespace clc {

// One light tree in the Python layout (see light_tree.py): m nodes, leaves first, root = m - 1.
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
};

struct alignas(64) Node {
    ClusterBounds cluster;  // kind, box, cone: what the bounds read
    Vec3 intensity;         // summed intensity I_C (RGB)
    int32_t left, right;    // global ids of the children, -1 at leaves
    int32_t rep;            // representative VPL (global VPL index)
    Vec3 rep_position;      // the representative's position, or unit direction toward it
    Vec3 rep_normal;        // its emission normal (oriented)

    bool is_leaf() const { return left < 0; }
    VPLKind kind() const { return cluster.kind; }
    const ClusterBounds& bounds() const { return cluster; }
};
static_assert(sizeof(Node) == 128, "a node is two cache lines");

inline bool same_bits(const Vec3& a, const float* b) { return std::memcmp(&a, b, sizeof a) == 0; }
static_assert(sizeof(Vec3) == 3 * sizeof(float), "a Vec3 is three floats");

class Forest {
public:
    Forest() = default;
    Forest(const std::vector<Tree>& trees, const VPLs& vpls) {
        std::size_t total = 0;
        for (const Tree& t : trees) total += t.count;
        nodes_.resize(total);
        int32_t offset = 0;
        for (const Tree& t : trees) {
            offsets_.push_back(offset);
            for (std::size_t n = 0; n < t.count; ++n) {
                Node& d = nodes_[offset + n];
                d.cluster = cluster_bounds(t.kind, {load3(t.box_min + 3 * n), load3(t.box_max + 3 * n)},
                                           load3(t.cone_axis + 3 * n), t.cone_cos[n]);
                d.intensity = load3(t.intensity + 3 * n);
                d.left = t.left[n] < 0 ? -1 : offset + t.left[n];
                d.right = t.right[n] < 0 ? -1 : offset + t.right[n];
                d.rep = t.rep[n];
                d.rep_position = load3(vpls.position + 3 * static_cast<std::size_t>(d.rep));
                d.rep_normal = load3(vpls.normal + 3 * static_cast<std::size_t>(d.rep));
            }
            offset += static_cast<int32_t>(t.count);
            roots_.push_back(offset - 1);
        }
    }

    const Node& operator[](int32_t id) const { return nodes_[static_cast<std::size_t>(id)]; }
    const std::vector<int32_t>& roots() const { return roots_; }    // one a tree
    std::size_t trees() const { return roots_.size(); }
    std::size_t size() const { return nodes_.size(); }
    // The tree of a node and its index in that tree.
    int32_t tree_of(int32_t id) const {
        int32_t k = 0;
        while (k + 1 < static_cast<int32_t>(offsets_.size()) && offsets_[k + 1] <= id) ++k;
        return k;
    }
    int32_t local(int32_t id) const { return id - offsets_[tree_of(id)]; }
    std::size_t memory_bytes() const { return nodes_.capacity() * sizeof(Node); }
    // The first VPL in which `vpls` differs from those it was built over (its kind, its
    // position or normal bit for bit, its intensity), or -1. Its leaves hold every VPL, each
    // once (the binding checks the trees as they are packed), so a Forest reused with other
    // VPLs of the same count is found in one pass over its nodes.
    int64_t first_other_vpl(const VPLs& vpls) const {
        for (const Node& d : nodes_) {
            if (!d.is_leaf()) continue;
            const std::size_t j = static_cast<std::size_t>(d.rep);
            if (j >= vpls.count || vpls.kind[j] != static_cast<uint8_t>(d.kind()) ||
                !same_bits(d.rep_position, vpls.position + 3 * j) || !same_bits(d.rep_normal, vpls.normal + 3 * j) ||
                !(d.intensity.x == vpls.intensity[3 * j] && d.intensity.y == vpls.intensity[3 * j + 1] &&
                  d.intensity.z == vpls.intensity[3 * j + 2]))  // (as the trees' check compares them)
                return static_cast<int64_t>(j);
        }
        return -1;
    }

private:
    std::vector<Node> nodes_;
    std::vector<int32_t> offsets_, roots_;
};

}  // namespace clc
