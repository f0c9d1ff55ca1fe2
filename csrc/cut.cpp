#include "cut.hpp"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <iterator>
#include <map>
#include <stdexcept>
#include <string>

namespace clc {

namespace {

using Clock = std::chrono::steady_clock;
double seconds_since(Clock::time_point t0) {
    return std::chrono::duration<double>(Clock::now() - t0).count();
}

}  // namespace

LightcutsTile::LightcutsTile(GatherPoints points, Materials materials, VPLs vpls,
                             std::vector<Tree> trees, CutParams params, bool roots)
    : points_(points), materials_(materials), vpls_(vpls), trees_(std::move(trees)),
      params_(params), state_(points.count), roots_(roots) {
    int32_t offset = 0;
    for (const Tree& t : trees_) {
        node_offset_.push_back(offset);
        offset += static_cast<int32_t>(t.count);
    }
}

float LightcutsTile::threshold_at(const double L[3]) const {
    return params_.error * fmax(0.f, luminance(L)) + params_.floor;
}

void LightcutsTile::seed(std::size_t i, std::vector<CutEntry> heap, const double L[3], int32_t cut,
                         bool active) {
    PointState& st = state_[i];
    st.heap = std::move(heap);
    std::make_heap(st.heap.begin(), st.heap.end());
    st.pending.clear();
    for (int c = 0; c < 3; ++c) st.L[c] = L[c];
    st.cut = cut;
    if (active && !st.active) ++active_;
    if (!active && st.active) --active_;
    st.active = active;
}

// The per-point error bound of a cluster with estimate mgv * I at point i.
CutEntry LightcutsTile::entry(std::size_t i, int32_t tree, int32_t node, Vec3 mgv) {
    const Tree& t = trees_[tree];
    const Vec3 x = load3(points_.position + 3 * i);
    const ClusterBounds c = t.bounds(node);
    const Vec3 intensity = load3(t.intensity + 3 * node);
    const Vec3 m = material_bound(materials_, points_.material[i], load3(points_.normal + 3 * i),
                                  load3(points_.wo + 3 * i), c, x, params_.shading);
    const float g = geometric_bound(c, x, params_.shading);
    const Vec3 upper = cluster_upper(m, g, intensity);
    const float est = luminance(mgv * intensity);
    ++counters_.bound_evals;
    return {fmax(est, luminance(upper) - est), tree, node, mgv, upper};  // paper eq. 6
}

void LightcutsTile::common_refinements(const int32_t* px, const int32_t* py, const std::vector<int32_t>& sides,
                                       int32_t* out, uint64_t* hash) const {
    const std::size_t n = state_.size(), levels = sides.size();
    const auto roots = static_cast<int32_t>(trees_.size());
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

void LightcutsTile::remaining(std::vector<int32_t>& point, std::vector<int32_t>& tree,
                              std::vector<int32_t>& node) const {
    for (std::size_t i = 0; i < state_.size(); ++i)
        for (const CutEntry& e : state_[i].heap) {
            point.push_back(static_cast<int32_t>(i));
            tree.push_back(e.tree);
            node.push_back(e.node);
        }
}

float LightcutsTile::luminance(const double* c) const {
    return static_cast<float>(c[0] * params_.luminance.x + c[1] * params_.luminance.y +
                              c[2] * params_.luminance.z);
}

// M * G of the node's representative VPL at the point (RGB, per unit intensity).
Vec3 LightcutsTile::contribution_mg(std::size_t i, const Tree& t, int32_t node) const {
    const int32_t j = t.rep[node];
    const Vec3 x = load3(points_.position + 3 * i);
    const LightSample s = sample_vpl(vpls_, j, x, params_.shading);
    if (!(s.geometric > 0.f)) return {0.f, 0.f, 0.f};
    const Vec3 m = material_term(materials_, points_.material[i], load3(points_.normal + 3 * i), s.wi,
                                 load3(points_.wo + 3 * i), params_.shading);
    return m * s.geometric;
}

// A cluster joins the point's cut: queue its shadow ray if its estimate can be non-zero.
void LightcutsTile::add_pending(std::size_t i, int32_t tree, int32_t node, Vec3 mg, bool reuse) {
    const Tree& t = trees_[tree];
    int64_t ray = -1;
    if (!reuse && max_component(mg * load3(t.intensity + 3 * node)) > 0.f) {
        ray = static_cast<int64_t>(rays_.size());
        append_shadow_ray(rays_, points_, vpls_, i, t.rep[node], params_.ray_offset);
    } else if (!reuse) {
        mg = {0.f, 0.f, 0.f};  // nothing to see: no ray, estimate 0
    }
    state_[i].pending.push_back({tree, node, mg, ray, reuse});
}

void append_shadow_ray(ShadowRays& rays, const GatherPoints& points, const VPLs& vpls, std::size_t i,
                       int32_t j, float ray_offset) {
    const Vec3 x = load3(points.position + 3 * i);
    const Vec3 origin = x + load3(points.geo_normal + 3 * i) * ray_offset;
    const Vec3 p = load3(vpls.position + 3 * j);
    Vec3 dir = p;
    float tfar = INFINITY;
    if (vpls.kind[j] != kDirectional) {  // as in brute_force.cpp
        const Vec3 d = p - origin;
        const float len = length(d);
        dir = len > 0.f ? d * (1.f / len) : Vec3{0.f, 0.f, 1.f};
        tfar = fmax(0.f, len - ray_offset);
    }
    rays.origin.insert(rays.origin.end(), {origin.x, origin.y, origin.z});
    rays.direction.insert(rays.direction.end(), {dir.x, dir.y, dir.z});
    rays.tfar.push_back(tfar);
}

void LightcutsTile::start(std::size_t i) {
    PointState& st = state_[i];
    if (!st.active) ++active_;
    st.active = true;
    const std::size_t before = rays_.size();
    for (std::size_t k = 0; k < trees_.size(); ++k) {
        const int32_t root = static_cast<int32_t>(trees_[k].count) - 1;
        add_pending(i, static_cast<int32_t>(k), root, contribution_mg(i, trees_[k], root), false);
    }
    counters_.shadow_rays += static_cast<int64_t>(rays_.size() - before);
}

const ShadowRays& LightcutsTile::begin() {
    const auto t0 = Clock::now();
    rays_.clear();
    // A fresh start, also when called again: begin() twice used to add the roots twice.
    state_.assign(points_.count, PointState{});
    active_ = 0;
    if (roots_)
        for (std::size_t i = 0; i < points_.count; ++i) start(i);
    counters_.estimate_s += seconds_since(t0);
    return rays_;
}

// Estimate phase: visibility answers turn pending clusters into estimates.
void LightcutsTile::consume(std::size_t i, const uint8_t* occluded) {
    PointState& st = state_[i];
    for (Pending& p : st.pending) {
        if (p.ray >= 0 && occluded[p.ray]) p.mg = {0.f, 0.f, 0.f};
        const Vec3 est = p.mg * load3(trees_[p.tree].intensity + 3 * p.node);
        st.L[0] += est.x;
        st.L[1] += est.y;
        st.L[2] += est.z;
        st.cut += 1;
    }
}

// Error phase: bound each new cluster; leaves are exact and leave the heap.
void LightcutsTile::bound(std::size_t i) {
    PointState& st = state_[i];
    for (const Pending& p : st.pending) {
        if (trees_[p.tree].is_leaf(p.node)) continue;
        st.heap.push_back(entry(i, p.tree, p.node, p.mg));
        std::push_heap(st.heap.begin(), st.heap.end());
    }
    st.pending.clear();
}

// Pick the next refinement, or finish the point.
void LightcutsTile::select(std::size_t i) {
    PointState& st = state_[i];
    const float threshold = threshold_at(st.L);
    if (st.heap.empty() || st.cut >= params_.max_cut || !(st.heap.front().key > threshold)) {
        st.active = false;
        --active_;
        return;
    }
    std::pop_heap(st.heap.begin(), st.heap.end());
    const CutEntry parent = st.heap.back();
    st.heap.pop_back();
    const Tree& t = trees_[parent.tree];
    const Vec3 est = parent.mgv * load3(t.intensity + 3 * parent.node);
    st.L[0] -= est.x;
    st.L[1] -= est.y;
    st.L[2] -= est.z;
    st.cut -= 1;
    ++counters_.refinements;
    if (track_) st.refined.push_back(node_offset_[parent.tree] + parent.node);
    for (const int32_t child : {t.left[parent.node], t.right[parent.node]}) {
        if (t.rep[child] == t.rep[parent.node])
            add_pending(i, parent.tree, child, parent.mgv, true);
        else
            add_pending(i, parent.tree, child, contribution_mg(i, t, child), false);
    }
}

void check_answers(std::size_t count, std::size_t rays) {
    if (count != rays)
        throw std::invalid_argument("advance(): " + std::to_string(count) + " answers for the " +
                                    std::to_string(rays) + " rays of the last wave");
}

const ShadowRays& LightcutsTile::advance(const uint8_t* occluded, std::size_t count) {
    check_answers(count, rays_.size());
    auto t0 = Clock::now();
    for (std::size_t i = 0; i < points_.count; ++i)
        if (state_[i].active) consume(i, occluded);
    counters_.estimate_s += seconds_since(t0);

    t0 = Clock::now();
    for (std::size_t i = 0; i < points_.count; ++i)
        if (state_[i].active) bound(i);
    counters_.error_s += seconds_since(t0);

    t0 = Clock::now();
    rays_.clear();
    for (std::size_t i = 0; i < points_.count; ++i)
        if (state_[i].active) select(i);
    counters_.shadow_rays += static_cast<int64_t>(rays_.size());
    counters_.estimate_s += seconds_since(t0);
    return rays_;
}

void LightcutsTile::radiance(double* out) const {
    for (std::size_t i = 0; i < state_.size(); ++i)
        for (int c = 0; c < 3; ++c) out[3 * i + c] = std::max(0.0, state_[i].L[c]);
}

void LightcutsTile::error_bound(double* out) const {
    for (std::size_t i = 0; i < state_.size(); ++i) {
        double e[3] = {0, 0, 0};
        for (const CutEntry& h : state_[i].heap) {
            const Vec3 est = h.mgv * load3(trees_[h.tree].intensity + 3 * h.node);
            e[0] += fmax(est.x, h.upper.x - est.x);
            e[1] += fmax(est.y, h.upper.y - est.y);
            e[2] += fmax(est.z, h.upper.z - est.z);
        }
        for (int c = 0; c < 3; ++c) out[3 * i + c] = e[c];
    }
}

void LightcutsTile::cut_size(int32_t* out) const {
    for (std::size_t i = 0; i < state_.size(); ++i) out[i] = state_[i].cut;
}

void LightcutsTile::largest_error(float* out) const {
    for (std::size_t i = 0; i < state_.size(); ++i)
        out[i] = state_[i].heap.empty() ? 0.f : state_[i].heap.front().key;
}

void LightcutsTile::threshold(float* out) const {
    for (std::size_t i = 0; i < state_.size(); ++i)
        out[i] = threshold_at(state_[i].L);
}

std::size_t LightcutsTile::memory_bytes() const {
    std::size_t bytes = sizeof(*this) + state_.capacity() * sizeof(PointState) + trees_.capacity() * sizeof(Tree) +
                        node_offset_.capacity() * sizeof(int32_t);
    for (const PointState& s : state_)
        bytes += s.heap.capacity() * sizeof(CutEntry) + s.pending.capacity() * sizeof(Pending) +
                 s.refined.capacity() * sizeof(int32_t);
    return bytes + (rays_.origin.capacity() + rays_.direction.capacity() + rays_.tfar.capacity()) * sizeof(float);
}

}  // namespace clc
