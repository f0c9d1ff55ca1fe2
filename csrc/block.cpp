#include "block.hpp"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <map>
#include <stdexcept>
#include <string>
#include <utility>

#include "block_bounds.hpp"

namespace clc {

namespace {

using Clock = std::chrono::steady_clock;
double seconds_since(Clock::time_point t0) {
    return std::chrono::duration<double>(Clock::now() - t0).count();
}

bool by_error(const CoherentTile::Entry& a, const CoherentTile::Entry& b) { return a.error < b.error; }

}  // namespace

CoherentTile::CoherentTile(GatherPoints points, const int32_t* px, const int32_t* py, Materials materials,
                           VPLs vpls, std::vector<Tree> trees, CutParams params, int32_t block,
                           int32_t min_points, bool cubemaps)
    : points_(points), px_(px), py_(py), materials_(materials), vpls_(vpls), params_(params),
      block_side_(block), min_points_(min_points), cubemaps_(cubemaps),
      cuts_(points, materials, vpls, std::move(trees), params, /*roots=*/false) {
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
        const Vec3 x = load3(points_.position + 3 * i), n = load3(points_.normal + 3 * i);
        g.points = {{fmin(g.points.lo.x, x.x), fmin(g.points.lo.y, x.y), fmin(g.points.lo.z, x.z)},
                    {fmax(g.points.hi.x, x.x), fmax(g.points.hi.y, x.y), fmax(g.points.hi.z, x.z)}};
        sum = sum + n;
        const int32_t m = points_.material[i];
        const Vec3 kd = load3(materials_.diffuse + 3 * m), ks = load3(materials_.specular + 3 * m);
        g.diffuse_max = {fmax(g.diffuse_max.x, kd.x), fmax(g.diffuse_max.y, kd.y), fmax(g.diffuse_max.z, kd.z)};
        if (max_component(ks) > 0.f) {
            const Vec3 wo = load3(points_.wo + 3 * i);
            g.glossy = true;
            g.specular_max = {fmax(g.specular_max.x, ks.x), fmax(g.specular_max.y, ks.y), fmax(g.specular_max.z, ks.z)};
            g.exponent_min = fmin(g.exponent_min, materials_.exponent[m]);
            g.exponent_max = fmax(g.exponent_max, materials_.exponent[m]);
            g.cos_view_min = fmin(g.cos_view_min, fmax(params_.shading.min_cos_view, dot(n, wo)));
            g.wo = {{fmin(g.wo.lo.x, wo.x), fmin(g.wo.lo.y, wo.y), fmin(g.wo.lo.z, wo.z)},
                    {fmax(g.wo.hi.x, wo.x), fmax(g.wo.hi.y, wo.y), fmax(g.wo.hi.z, wo.z)}};
        }
    }
    const float len = length(sum);
    g.normal_axis = len > 1e-6f ? sum * (1.f / len) : Vec3{0.f, 0.f, 1.f};
    g.normal_cos = len > 1e-6f ? 1.f : -1.f;
    if (len > 1e-6f)
        for (uint32_t i : b.pts) g.normal_cos = fmin(g.normal_cos, dot(g.normal_axis, load3(points_.normal + 3 * i)));
    // Widen the cone by ~1e-6 rad so float rounding of the axis never excludes a normal.
    g.normal_cos = g.normal_cos >= 1.f ? 1.f - 1e-6f : g.normal_cos - 1e-6f;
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

Vec3 CoherentTile::block_upper(Block& b, int32_t tree, int32_t node) {
    const Tree& t = cuts_.trees()[tree];
    if (cubemaps_ && b.geo.glossy && !b.cube) {
        b.cube = std::make_unique<Cubemap>();
        build_cubemap(*b.cube, b.geo);
        ++stats_.cubemaps_built;
        cuts_.counters_mut().bound_evals += Cubemap::kCells;
    }
    const ClusterBounds c = t.bounds(node);
    const Vec3 m = block_material_bound(c, b.geo, b.cube.get());
    const float g = block_geometric_bound(c, b.geo, params_.shading);
    const Vec3 intensity = load3(t.intensity + 3 * node);
    ++cuts_.counters_mut().bound_evals;
    return cluster_upper(m, g, intensity);
}

// E = max_p max(L^_p, Y(U_B) - L^_p) over the block's points.
float CoherentTile::block_error(Block& b, int32_t tree, int32_t node, uint32_t slot, Vec3* upper) {
    if (b.pts.size() == 1) {  // the point's own bound, tighter than box-to-box: as Lightcuts
        const CutEntry own = cuts_.entry(b.pts[0], tree, node, b.mgv[slot]);
        *upper = own.upper;
        return own.key;
    }
    *upper = block_upper(b, tree, node);
    const Vec3 intensity = load3(cuts_.trees()[tree].intensity + 3 * node);
    const float yu = dot(*upper, params_.luminance);
    const std::size_t n = b.pts.size();
    float e = 0.f;
    for (std::size_t k = 0; k < n; ++k) {
        const float est = dot(b.mgv[slot * n + k] * intensity, params_.luminance);
        e = fmax(e, fmax(est, yu - est));
    }
    return e;
}

// T at the block's smallest estimate (T grows with Y(L)).
// E from every point's own bound: the largest per-point error max(L^_p, Y(U_p) - L^_p).
float CoherentTile::tight_error(Block& b, const Entry& e) {
    const std::size_t n = b.pts.size();
    float error = 0.f;
    for (std::size_t k = 0; k < n; ++k)
        error = fmax(error, cuts_.entry(b.pts[k], e.tree, e.node, b.mgv[e.slot * n + k]).key);
    return error;
}

float CoherentTile::threshold_min(const Block& b) const {
    double y = INFINITY;
    for (std::size_t k = 0; k < b.pts.size(); ++k) {
        const double* L = &b.L[3 * k];
        y = std::min(y, L[0] * params_.luminance.x + L[1] * params_.luminance.y + L[2] * params_.luminance.z);
    }
    return params_.error * fmax(0.f, static_cast<float>(y)) + params_.floor;
}

// Coherence test: does every sampled point need this refinement (its own error > T)?
bool CoherentTile::coherent(Block& b, const Entry& e) {
    const std::size_t n = b.pts.size();
    for (uint32_t k : b.samples) {
        const CutEntry own = cuts_.entry(b.pts[k], e.tree, e.node, b.mgv[e.slot * n + k]);
        if (!(own.key > cuts_.threshold_at(&b.L[3 * k]))) return false;
    }
    return true;
}

void CoherentTile::record_built(const Block& b, int64_t child_side) {
    const std::size_t levels = levels_.size();
    for (std::size_t l = 0; l < levels; ++l)
        if (levels_[l] <= b.side && levels_[l] > child_side)
            for (uint32_t i : b.pts) built_[i * levels + l] = b.cut;
}

// The block's points leave it: finished (active = false) or continuing as per-point
// Lightcuts. Their cut keeps the block's clusters with their own estimates; a cluster's
// error is re-estimated per point only if the block's error exceeds the point's T (eq. 1),
// otherwise it is the point's error under the block bound U_B.
void CoherentTile::hand_off(Block& b, bool active) {
    record_built(b, 1);
    const std::size_t n = b.pts.size();
    for (std::size_t k = 0; k < n; ++k) {
        const std::size_t i = b.pts[k];
        const double* L = &b.L[3 * k];
        const float threshold = cuts_.threshold_at(L);
        std::vector<CutEntry> heap;
        heap.reserve(b.heap.size());
        for (const Entry& e : b.heap) {
            const Vec3 mgv = b.mgv[e.slot * n + k];
            if (e.tight || (active && e.error > threshold)) {
                heap.push_back(cuts_.entry(i, e.tree, e.node, mgv));
            } else {
                const Vec3 intensity = load3(cuts_.trees()[e.tree].intensity + 3 * e.node);
                const float est = dot(mgv * intensity, params_.luminance);
                heap.push_back({fmax(est, dot(e.upper, params_.luminance) - est), e.tree, e.node, mgv, e.upper});
            }
        }
        cuts_.seed(i, std::move(heap), L, b.cut, active);
    }
    if (active) stats_.points_handed_off += static_cast<int64_t>(n);
}

// Four blocks of half the side; each cluster's error is re-estimated for the smaller
// block only if its old value exceeds the smaller block's T(min L) (paper eq. 1).
void CoherentTile::split(std::vector<Block>& out, Block&& b) {
    ++stats_.blocks_split;
    const int64_t h = (b.side + 1) / 2;
    record_built(b, h);
    const std::size_t n = b.pts.size();
    for (int q = 0; q < 4; ++q) {
        Block c;
        c.x0 = b.x0 + (q % 2) * h;
        c.y0 = b.y0 + (q / 2) * h;
        c.side = h;
        std::vector<std::size_t> local;
        for (std::size_t k = 0; k < n; ++k) {
            const int64_t x = px_[b.pts[k]], y = py_[b.pts[k]];
            if (x >= c.x0 && x < c.x0 + h && y >= c.y0 && y < c.y0 + h) local.push_back(k);
        }
        if (local.empty()) continue;
        const std::size_t m = local.size();
        for (std::size_t k : local) {
            c.pts.push_back(b.pts[k]);
            c.L.insert(c.L.end(), {b.L[3 * k], b.L[3 * k + 1], b.L[3 * k + 2]});
        }
        c.cut = b.cut;
        init_geometry(c);
        const float t_min = threshold_min(c);
        c.mgv.resize(b.heap.size() * m);
        for (std::size_t e = 0; e < b.heap.size(); ++e) {
            Entry entry = b.heap[e];
            for (std::size_t j = 0; j < m; ++j) c.mgv[e * m + j] = b.mgv[entry.slot * n + local[j]];
            entry.slot = static_cast<uint32_t>(e);
            if (entry.error > t_min) {  // eq. 1; the old E stays a valid bound, keep the smaller
                Vec3 upper;
                const float fresh = block_error(c, entry.tree, entry.node, entry.slot, &upper);
                if (fresh < entry.error) entry = {fresh, entry.tree, entry.node, upper, entry.slot, false};
            }
            c.heap.push_back(entry);
        }
        std::make_heap(c.heap.begin(), c.heap.end(), by_error);
        select(out, std::move(c));
    }
}

// Next step of a block: finish, split, or refine its worst cluster for all its points.
void CoherentTile::undefer(Block& b) {
    for (const Entry& e : b.deferred) {
        b.heap.push_back(e);
        std::push_heap(b.heap.begin(), b.heap.end(), by_error);
    }
    b.deferred.clear();
}

void CoherentTile::select(std::vector<Block>& out, Block&& b) {
    const auto t0 = Clock::now();
    const float t_min = threshold_min(b);
    bool refine_top = false;
    while (!b.heap.empty() && b.cut < params_.max_cut && b.heap.front().error > t_min &&
           b.deferred.size() <= kMaxDeferred) {
        if (coherent(b, b.heap.front())) {
            refine_top = true;
            break;
        }
        std::pop_heap(b.heap.begin(), b.heap.end(), by_error);
        Entry e = b.heap.back();
        b.heap.pop_back();
        if (b.geo.glossy && !e.tight) {  // a loose glossy E: tighten, then look again
            e.error = fmin(e.error, tight_error(b, e));
            e.tight = true;
            b.heap.push_back(e);
            std::push_heap(b.heap.begin(), b.heap.end(), by_error);
        } else {
            b.deferred.push_back(e);
        }
    }
    cuts_.counters_mut().error_s += seconds_since(t0);
    if (refine_top) {
        refine(b);
        out.push_back(std::move(b));
        return;
    }
    const bool incoherent = !b.deferred.empty() && b.cut < params_.max_cut;
    undefer(b);
    if (!incoherent) {  // finished: every cluster within T(min L), or the cut is full
        hand_off(b, false);
    } else if (static_cast<int32_t>(b.pts.size()) < min_points_ || b.side == 1) {
        // (a block of one pixel cannot split: its quarter would be itself again, forever. The
        // renderer has one point a pixel; a direct caller of the core may give a pixel several.)
        hand_off(b, true);
    } else {
        const auto t1 = Clock::now();
        split(out, std::move(b));
        cuts_.counters_mut().error_s += seconds_since(t1);
    }
}

// Replace the worst cluster by its children for every point: the one sharing the
// representative keeps the per-point M*G*V; the other needs one shadow ray a point.
void CoherentTile::refine(Block& b) {
    std::pop_heap(b.heap.begin(), b.heap.end(), by_error);
    b.parent = b.heap.back();
    b.heap.pop_back();
    const Tree& t = cuts_.trees()[b.parent.tree];
    const int32_t left = t.left[b.parent.node], right = t.right[b.parent.node];
    // The child that shares the parent's representative, left or right (the tree's layout
    // guarantees one does: the binding checks it; LightcutsTile::select tests both alike).
    const int32_t rep = t.rep[b.parent.node];
    if (t.rep[left] != rep && t.rep[right] != rep)
        throw std::invalid_argument("tree " + std::to_string(b.parent.tree) + ", node " +
                                    std::to_string(b.parent.node) + ": neither child shares its representative");
    b.share = t.rep[left] == rep ? left : right;
    b.other = b.share == left ? right : left;
    b.other_slot = new_slot(b);
    const std::size_t n = b.pts.size();
    const Vec3 i_parent = load3(t.intensity + 3 * b.parent.node);
    const Vec3 i_other = load3(t.intensity + 3 * b.other);
    b.ray.assign(n, -1);
    for (std::size_t k = 0; k < n; ++k) {
        double* L = &b.L[3 * k];
        const Vec3 est = b.mgv[b.parent.slot * n + k] * i_parent;
        L[0] -= est.x;
        L[1] -= est.y;
        L[2] -= est.z;
        Vec3 mg = cuts_.contribution_mg(b.pts[k], t, b.other);
        if (max_component(mg * i_other) > 0.f) {
            b.ray[k] = static_cast<int64_t>(rays_.size());
            append_shadow_ray(rays_, points_, vpls_, b.pts[k], t.rep[b.other], params_.ray_offset);
        } else {
            mg = {0.f, 0.f, 0.f};
        }
        b.mgv[b.other_slot * n + k] = mg;
    }
    b.pending = true;
    ++stats_.blocks_refined;
    ++cuts_.counters_mut().refinements;
}

// Estimate phase: the other child's visibility; both children join every point's estimate,
// one at a time and the left child first, as in LightcutsTile (so one-point blocks are it).
void CoherentTile::consume(Block& b, const uint8_t* occluded) {
    if (!b.pending) return;
    const Tree& t = cuts_.trees()[b.parent.tree];
    const std::size_t n = b.pts.size();
    const bool share_left = b.share == t.left[b.parent.node];
    const Vec3 i_share = load3(t.intensity + 3 * b.share), i_other = load3(t.intensity + 3 * b.other);
    for (std::size_t k = 0; k < n; ++k) {
        Vec3& other = b.mgv[b.other_slot * n + k];
        if (b.ray[k] >= 0 && occluded[b.ray[k]]) other = {0.f, 0.f, 0.f};
        const Vec3 shared = b.mgv[b.parent.slot * n + k] * i_share, own = other * i_other;
        double* L = &b.L[3 * k];
        for (const Vec3& est : {share_left ? shared : own, share_left ? own : shared}) {
            L[0] += est.x;
            L[1] += est.y;
            L[2] += est.z;
        }
    }
    b.cut += 1;
}

// Error phase: block errors of the new clusters; leaves are exact and leave the heap.
void CoherentTile::bound(Block& b) {
    if (!b.pending) return;
    const Tree& t = cuts_.trees()[b.parent.tree];
    const std::pair<int32_t, uint32_t> share{b.share, b.parent.slot}, other{b.other, b.other_slot};
    const bool share_left = b.share == t.left[b.parent.node];
    for (const auto& [node, slot] : {share_left ? share : other, share_left ? other : share}) {  // left first
        if (t.is_leaf(node)) {
            b.free_slots.push_back(slot);
            continue;
        }
        Entry e{0.f, b.parent.tree, node, {}, slot};
        e.error = block_error(b, e.tree, node, slot, &e.upper);
        b.heap.push_back(e);
        std::push_heap(b.heap.begin(), b.heap.end(), by_error);
    }
    b.pending = false;
    stats_.block_memory_max = std::max(stats_.block_memory_max, memory_bytes(b));
}

std::size_t CoherentTile::memory_bytes(const Block& b) const {
    return sizeof(Block) + (b.samples.capacity() + b.pts.capacity() + b.free_slots.capacity()) * sizeof(uint32_t) +
           b.L.capacity() * sizeof(double) + (b.heap.capacity() + b.deferred.capacity()) * sizeof(Entry) +
           b.mgv.capacity() * sizeof(Vec3) + b.ray.capacity() * sizeof(int64_t) + (b.cube ? sizeof(Cubemap) : 0);
}

const ShadowRays& CoherentTile::begin() {
    const auto t0 = Clock::now();
    cuts_.begin();
    rays_.clear();
    // Initial blocks: aligned squares of side block_side_, in raster order.
    std::map<std::pair<int32_t, int32_t>, std::vector<uint32_t>> groups;
    for (std::size_t i = 0; i < points_.count; ++i)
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
    std::vector<std::vector<int64_t>> root_rays;
    for (Block& b : initial) {
        const std::size_t n = b.pts.size();
        for (std::size_t k = 0; k < cuts_.trees().size(); ++k) {
            const Tree& t = cuts_.trees()[k];
            const auto root = static_cast<int32_t>(t.count) - 1;
            const uint32_t slot = new_slot(b);
            std::vector<int64_t> ray(n, -1);
            for (std::size_t j = 0; j < n; ++j) {
                Vec3 mg = cuts_.contribution_mg(b.pts[j], t, root);
                if (max_component(mg * load3(t.intensity + 3 * root)) > 0.f) {
                    ray[j] = static_cast<int64_t>(rays_.size());
                    append_shadow_ray(rays_, points_, vpls_, b.pts[j], t.rep[root], params_.ray_offset);
                } else {
                    mg = {0.f, 0.f, 0.f};
                }
                b.mgv[slot * n + j] = mg;
            }
            b.heap.push_back({0.f, static_cast<int32_t>(k), root, {}, slot});
            b.ray.insert(b.ray.end(), ray.begin(), ray.end());
        }
        b.cut = static_cast<int32_t>(cuts_.trees().size());
        blocks_.push_back(std::move(b));
    }
    block_rays_ = rays_.size();
    const ShadowRays& point_rays = cuts_.rays();
    rays_.origin.insert(rays_.origin.end(), point_rays.origin.begin(), point_rays.origin.end());
    rays_.direction.insert(rays_.direction.end(), point_rays.direction.begin(), point_rays.direction.end());
    rays_.tfar.insert(rays_.tfar.end(), point_rays.tfar.begin(), point_rays.tfar.end());
    started_ = false;
    cuts_.counters_mut().shadow_rays += static_cast<int64_t>(block_rays_);
    cuts_.counters_mut().estimate_s += seconds_since(t0);
    return rays_;
}

const ShadowRays& CoherentTile::advance(const uint8_t* occluded, std::size_t count) {
    check_answers(count, rays_.size());  // so count - block_rays_ (below) cannot wrap around
    auto t0 = Clock::now();
    if (!started_) {
        // The roots' answers: estimates and block errors of the initial cuts.
        for (Block& b : blocks_) {
            const std::size_t n = b.pts.size();
            for (std::size_t r = 0; r < b.heap.size(); ++r) {
                const Entry& e = b.heap[r];
                const Vec3 intensity = load3(cuts_.trees()[e.tree].intensity + 3 * e.node);
                for (std::size_t k = 0; k < n; ++k) {
                    Vec3& mgv = b.mgv[e.slot * n + k];
                    const int64_t ray = b.ray[r * n + k];
                    if (ray >= 0 && occluded[ray]) mgv = {0.f, 0.f, 0.f};
                    const Vec3 est = mgv * intensity;
                    b.L[3 * k] += est.x;
                    b.L[3 * k + 1] += est.y;
                    b.L[3 * k + 2] += est.z;
                }
            }
        }
        cuts_.counters_mut().estimate_s += seconds_since(t0);
        t0 = Clock::now();
        for (Block& b : blocks_) {
            std::vector<Entry> roots;
            roots.swap(b.heap);
            for (Entry& e : roots) {
                if (cuts_.trees()[e.tree].is_leaf(e.node)) {
                    b.free_slots.push_back(e.slot);
                    continue;
                }
                e.error = block_error(b, e.tree, e.node, e.slot, &e.upper);
                b.heap.push_back(e);  // one by one, as LightcutsTile's heaps grow
                std::push_heap(b.heap.begin(), b.heap.end(), by_error);
            }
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
    // Per-point cuts consume their answers (after the blocks' rays) and pick their next step.
    cuts_.advance(occluded + block_rays_, count - block_rays_);

    // Selection: its coherence tests and splits count as error (select adds them to
    // error_s itself); the rest, refinement set-up and hand-offs, as estimate.
    t0 = Clock::now();
    const double error_before = cuts_.counters().error_s;
    rays_.clear();
    std::vector<Block> next;
    next.reserve(blocks_.size());
    for (Block& b : blocks_) select(next, std::move(b));
    blocks_ = std::move(next);
    block_rays_ = rays_.size();
    cuts_.counters_mut().shadow_rays += static_cast<int64_t>(block_rays_);
    // Points handed off in this wave start refining in the next one.
    const ShadowRays& point_rays = cuts_.rays();
    rays_.origin.insert(rays_.origin.end(), point_rays.origin.begin(), point_rays.origin.end());
    rays_.direction.insert(rays_.direction.end(), point_rays.direction.begin(), point_rays.direction.end());
    rays_.tfar.insert(rays_.tfar.end(), point_rays.tfar.begin(), point_rays.tfar.end());
    cuts_.counters_mut().estimate_s += seconds_since(t0) - (cuts_.counters().error_s - error_before);
    return rays_;
}

}  // namespace clc
