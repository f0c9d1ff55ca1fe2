// Box-to-box bounds (Multidimensional Lightcuts): a cluster's contribution to any gather
// point of a block. Built on box_cos_bound, like the per-point bounds in bounds.hpp, and
// never smaller than them for any point of the block (tests/test_coherent.py recomputes
// every pixel's bounds and checks the final cuts against them).
#pragma once
#include <cmath>

#include "block.hpp"
#include "bounds.hpp"

namespace clc {

inline bool contains_origin(const Box& b) {
    return b.lo.x <= 0.f && b.hi.x >= 0.f && b.lo.y <= 0.f && b.hi.y >= 0.f && b.lo.z <= 0.f && b.hi.z >= 0.f;
}

// Upper bound of cos(angle(n, v)) for every n in the cone (axis, cos gamma) and v in box w:
// with theta_min the smallest angle between the axis and w, cos(max(0, theta_min - gamma)).
// Its last step, from cos_theta = box_cos_bound(w, axis), for cos_gamma > 0.
inline float widened_by_cone(float cos_theta, float cos_gamma) {
    if (cos_theta >= cos_gamma) return 1.f;
    const float sin_theta = sin_from_cos(cos_theta);
    const float sin_gamma = sin_from_cos(cos_gamma);
    return fmin(1.f, cos_theta * cos_gamma + sin_theta * sin_gamma);
}

inline float cone_box_cos_bound(const Box& w, const Frame& axis, float cos_gamma) {
    if (!(cos_gamma > 0.f)) return 1.f;  // a cone of 90 degrees or more: no useful bound
    return widened_by_cone(box_cos_bound(w, axis), cos_gamma);
}

inline float box_box_distance2(const Box& a, const Box& b) {
    const float dx = fmax(0.f, fmax(a.lo.x - b.hi.x, b.lo.x - a.hi.x));
    const float dy = fmax(0.f, fmax(a.lo.y - b.hi.y, b.lo.y - a.hi.y));
    const float dz = fmax(0.f, fmax(a.lo.z - b.hi.z, b.lo.z - a.hi.z));
    return dx * dx + dy * dy + dz * dz;
}

inline float box_box_max_distance(const Box& a, const Box& b) {
    const float dx = fmax(a.hi.x - b.lo.x, b.hi.x - a.lo.x);
    const float dy = fmax(a.hi.y - b.lo.y, b.hi.y - a.lo.y);
    const float dz = fmax(a.hi.z - b.lo.z, b.hi.z - a.lo.z);
    return std::sqrt(dx * dx + dy * dy + dz * dz);
}

// Directions (unnormalised) from the cluster's VPLs toward the block's points.
inline Box away_from_cluster(const ClusterBounds& c, const BlockGeometry& g) {
    return {g.points.lo - c.box.hi, g.points.hi - c.box.lo};
}

// G over every (point of the block, VPL of the cluster) pair; see geometric_bound. `cos_away`:
// box_cos_bound(away_from_cluster(c, g), c.cone) if known, else computed here when needed.
inline float block_geometric_bound(const ClusterBounds& c, const BlockGeometry& g, const ShadingParams& sp,
                                   const float* cos_away = nullptr) {
    if (c.kind == kDirectional) return 1.f;
    const float d2 = fmax(box_box_distance2(c.box, g.points), sp.min_distance2);
    if (!(d2 > 0.f)) return INFINITY;
    float cosine = 1.f;
    // (0 where the block lies beyond 90 degrees of every normal of the cone: cos(theta - gamma)
    // is negative there, and U_B would be too, below the truth, 0)
    if (c.kind == kOriented && c.cone_cos > 0.f)
        cosine = fmax(0.f, widened_by_cone(cos_away ? *cos_away : box_cos_bound(away_from_cluster(c, g), c.cone),
                                           c.cone_cos));
    return cosine / d2;
}

// Directions (unnormalised) from the block's points toward the cluster.
inline Box toward_cluster(const ClusterBounds& c, const BlockGeometry& g) {
    if (c.kind == kDirectional) return c.box;
    return {c.box.lo - g.points.hi, c.box.hi - g.points.lo};
}

// (e + 2) / (2 pi) * c^e maximised over exponents e in [lo, hi]: the maximum of
// (e + 2) c^e is at e* = -1/ln c - 2 (for c < 1).
inline float blinn_max(float c, float lo, float hi) {
    if (!(c > 0.f)) return lo == 0.f ? 2.f / (2.f * kPi) : 0.f;
    float e = hi;
    if (c < 1.f) e = fmin(hi, fmax(lo, -1.f / std::log(c) - 2.f));
    return blinn(e, c);
}

// Unit-vector box of cube-map cell k: face f = k / 36 (+x, -x, +y, -y, +z, -z).
inline Box cube_cell(int k) {
    const int face = k / (Cubemap::kSide * Cubemap::kSide);
    const int i = (k / Cubemap::kSide) % Cubemap::kSide, j = k % Cubemap::kSide;
    const float step = 2.f / Cubemap::kSide;
    const float u0 = -1.f + step * i, u1 = u0 + step, v0 = -1.f + step * j, v1 = v0 + step;
    const float major = (face % 2 == 0) ? 1.f : -1.f;
    Box b;
    switch (face / 2) {
        case 0: b = {{major, u0, v0}, {major, u1, v1}}; break;
        case 1: b = {{u0, major, v0}, {u1, major, v1}}; break;
        default: b = {{u0, v0, major}, {u1, v1, major}}; break;
    }
    const Vec3 zero{0.f, 0.f, 0.f};
    const float dmin = std::sqrt(box_distance2(b, zero)), dmax = box_max_distance(b, zero);
    return normalized_box(b, dmin, dmax);
}

// The 216 cell boxes, computed once.
inline const std::array<Box, Cubemap::kCells>& cube_cells() {
    static const std::array<Box, Cubemap::kCells> cells = [] {
        std::array<Box, Cubemap::kCells> c;
        for (int k = 0; k < Cubemap::kCells; ++k) c[k] = cube_cell(k);
        return c;
    }();
    return cells;
}

inline bool overlaps(const Box& a, const Box& b) {
    return a.lo.x <= b.hi.x && b.lo.x <= a.hi.x && a.lo.y <= b.hi.y && b.lo.y <= a.hi.y &&
           a.lo.z <= b.hi.z && b.lo.z <= a.hi.z;
}

// The glossy bound of every cell, over the block's glossy points: 216 bound evaluations.
inline void build_cubemap(Cubemap& cube, const BlockGeometry& g) {
    const Vec3 slack{kUnitSlack, kUnitSlack, kUnitSlack};  // as material_bound's H
    const float scale = 1.f / (4.f * g.cos_view_min);
    for (int k = 0; k < Cubemap::kCells; ++k) {
        const Box& cell = cube_cells()[k];
        Box h{cell.lo + g.wo.lo - slack, cell.hi + g.wo.hi + slack};
        const float cos_h = contains_origin(h) ? 1.f : cone_box_cos_bound(h, g.normal, g.normal_cos);
        cube.bound[k] = g.specular_max * (blinn_max(cos_h, g.exponent_min, g.exponent_max) * scale);
    }
}

// M over every (point of the block, direction toward the cluster) pair (RGB). `cos_toward`:
// box_cos_bound(toward_cluster(c, g), g.normal) if known, else computed here when needed.
inline Vec3 block_material_bound(const ClusterBounds& c, const BlockGeometry& g, const Cubemap* cube,
                                 const float* cos_toward = nullptr) {
    const Box w = toward_cluster(c, g);
    const bool everywhere = contains_origin(w);
    const float cos_ub = everywhere || !(g.normal_cos > 0.f) ? 1.f
                         : widened_by_cone(cos_toward ? *cos_toward : box_cos_bound(w, g.normal), g.normal_cos);
    if (!(cos_ub > 0.f)) return {0.f, 0.f, 0.f};
    Vec3 result = g.diffuse_max * (cos_ub / kPi);
    if (g.glossy) {
        // Walter's half-angle bound over the whole block, evaluated directly: the unit
        // directions toward the cluster plus the block's view directions.
        Box unit = w;
        if (!everywhere && c.kind != kDirectional) {
            const Vec3 zero{0.f, 0.f, 0.f};
            unit = normalized_box(w, std::sqrt(box_distance2(w, zero)), box_max_distance(w, zero));
        }
        const Vec3 slack{kUnitSlack, kUnitSlack, kUnitSlack};  // as material_bound's H
        Box h{unit.lo + g.wo.lo - slack, unit.hi + g.wo.hi + slack};
        const float cos_h = (everywhere || contains_origin(h)) ? 1.f : cone_box_cos_bound(h, g.normal, g.normal_cos);
        Vec3 direct = g.specular_max * (blinn_max(cos_h, g.exponent_min, g.exponent_max) / (4.f * g.cos_view_min));
        if (cube) {
            Box u{{-1.f, -1.f, -1.f}, {1.f, 1.f, 1.f}};
            if (!everywhere) u = {unit.lo - slack, unit.hi + slack};
            Vec3 cells{0.f, 0.f, 0.f};
            for (int k = 0; k < Cubemap::kCells; ++k)
                if (overlaps(u, cube_cells()[k])) {
                    const Vec3 b = cube->bound[k];
                    cells = {fmax(cells.x, b.x), fmax(cells.y, b.y), fmax(cells.z, b.z)};
                }
            direct = {fmin(direct.x, cells.x), fmin(direct.y, cells.y), fmin(direct.z, cells.z)};
        }
        result = result + direct;
    }
    return result;
}

// The box-cosine bounds of two clusters' M and G over a block, in the order (toward a,
// away from a, toward b, away from b), four at a time (box_cos_bound4: the same floats as
// box_cos_bound), for block_material_bound and block_geometric_bound to finish. A lane that
// one of them will not read (a box containing the origin, an omni cluster) costs nothing.
inline void block_box_cos_bounds2(const ClusterBounds& a, const ClusterBounds& b, const BlockGeometry& g,
                                  float out[4]) {
    const Box boxes[4] = {toward_cluster(a, g), away_from_cluster(a, g), toward_cluster(b, g), away_from_cluster(b, g)};
    const Box* const box[4] = {&boxes[0], &boxes[1], &boxes[2], &boxes[3]};
    const Frame* const frame[4] = {&g.normal, &a.cone, &g.normal, &b.cone};
    box_cos_bound4(box, frame, out);
}

}  // namespace clc
