// Conservative upper bounds on the contribution of a cluster of VPLs to a gather point.
//
// Everything is built on one primitive, `box_cos_bound`: an upper bound on the cosine of
// the angle between a unit axis and every vector of an axis-aligned box. It projects the
// box on an orthonormal basis built around the axis (Duff et al. 2017; never an
// axis-angle rotation, which is singular for axes along +-z).
//
// For a cluster C with box B, cone (axis, cos beta) and intensity I_C, seen from point x:
//   U = M_ub * G_ub * I_C            (visibility <= 1)           [per channel]
//   error = max(L_hat, U - L_hat)    (paper eq. 6: 0 <= L, L_hat <= U)
// Every bound uses the same clamps as the evaluation in shading.hpp (min_cos_view,
// min_distance2), so that the estimate always lies in [0, U].
#pragma once
#include <algorithm>
#include <cmath>
#include <cstddef>

// CLC_NO_SIMD (the CMake option of that name) builds the portable scalar code, which other
// architectures run, on x86-64 too: tests/test_portable_core.py checks it gives the same floats.
#if (defined(__SSE2__) || defined(_M_X64)) && !defined(CLC_NO_SIMD)
#define CLC_SSE2 1  // x86-64's baseline: SSE2 without -march flags
#include <emmintrin.h>
#endif

#include "shading.hpp"

namespace clc {

struct Box {
    Vec3 lo, hi;
};
static_assert(sizeof(Box) == 6 * sizeof(float), "a box is read as six contiguous floats");

// Orthonormal t, s with (t, s, n) right-handed, for unit n (Duff et al. 2017).
inline void basis(Vec3 n, Vec3& t, Vec3& s) {
    const float sign = std::copysign(1.f, n.z);
    const float a = -1.f / (sign + n.z);
    const float b = n.x * n.y * a;
    t = {1.f + sign * n.x * n.x * a, sign * b, -sign * n.x};
    s = {b, sign + n.y * n.y * a, -n.y};
}

// Range [lo, hi] of dot(u, v) over the box (extremes of a linear function: at corners).
inline void project(const Box& b, Vec3 u, float& lo, float& hi) {
    const float x0 = u.x * b.lo.x, x1 = u.x * b.hi.x;
    const float y0 = u.y * b.lo.y, y1 = u.y * b.hi.y;
    const float z0 = u.z * b.lo.z, z1 = u.z * b.hi.z;
    lo = fmin(x0, x1) + fmin(y0, y1) + fmin(z0, z1);
    hi = fmax(x0, x1) + fmax(y0, y1) + fmax(z0, z1);
}

// A unit axis with its orthonormal basis (t, s, axis): computed once per gather point (its
// normal) and per light-tree node (its cone axis) rather than in every bound. Stored by
// columns, col[3k .. 3k+2] = (t_k, s_k, axis_k) for k = x, y, z, so that the three
// projections of a box run side by side in SIMD lanes.
struct Frame {
    float col[9];
    float spare = 0.f;  // the last column is read as four floats (the fourth is ignored)

    Vec3 t() const { return {col[0], col[3], col[6]}; }
    Vec3 s() const { return {col[1], col[4], col[7]}; }
    Vec3 axis() const { return {col[2], col[5], col[8]}; }
};

inline Frame frame(Vec3 axis) {
    Vec3 t, s;
    basis(axis, t, s);
    return {{t.x, s.x, axis.x, t.y, s.y, axis.y, t.z, s.z, axis.z}};
}

// The ranges [lo, hi] of the box's projections on t, s and the axis (see project()).
inline void project(const Box& b, const Frame& f, float lo[3], float hi[3]) {
#ifdef CLC_SSE2
    // Lane k holds the projection on (t, s, axis)[k], with the very operations of the scalar
    // project(): products, then (min_x + min_y) + min_z. Lane 3 is masked out.
    const __m128 keep = _mm_castsi128_ps(_mm_set_epi32(0, -1, -1, -1));
    const __m128 cx = _mm_and_ps(_mm_loadu_ps(f.col), keep);
    const __m128 cy = _mm_and_ps(_mm_loadu_ps(f.col + 3), keep);
    const __m128 cz = _mm_and_ps(_mm_loadu_ps(f.col + 6), keep);
    const __m128 x0 = _mm_mul_ps(cx, _mm_set1_ps(b.lo.x)), x1 = _mm_mul_ps(cx, _mm_set1_ps(b.hi.x));
    const __m128 y0 = _mm_mul_ps(cy, _mm_set1_ps(b.lo.y)), y1 = _mm_mul_ps(cy, _mm_set1_ps(b.hi.y));
    const __m128 z0 = _mm_mul_ps(cz, _mm_set1_ps(b.lo.z)), z1 = _mm_mul_ps(cz, _mm_set1_ps(b.hi.z));
    // _mm_min_ps(a, b) is a < b ? a : b, exactly fmin() above (also for NaN).
    const __m128 l = _mm_add_ps(_mm_add_ps(_mm_min_ps(x0, x1), _mm_min_ps(y0, y1)), _mm_min_ps(z0, z1));
    const __m128 h = _mm_add_ps(_mm_add_ps(_mm_max_ps(x0, x1), _mm_max_ps(y0, y1)), _mm_max_ps(z0, z1));
    alignas(16) float lv[4], hv[4];
    _mm_store_ps(lv, l);
    _mm_store_ps(hv, h);
    for (int k = 0; k < 3; ++k) lo[k] = lv[k], hi[k] = hv[k];
#else
    project(b, f.t(), lo[0], hi[0]);
    project(b, f.s(), lo[1], hi[1]);
    project(b, f.axis(), lo[2], hi[2]);
#endif
}

// box_cos_bound widens the projected box by this fraction of the sum of the |extremes| of
// its projections (bounds.py's PROJECTION_SLACK), so that their float rounding never makes
// it optimistic.
constexpr float kProjectionSlack = 1e-6f;

// Boxes whose largest |coordinate| lies outside [kRescaleBelow, kRescaleAbove] are brought
// to unit scale before box_cos_bound squares their projections (see there).
constexpr float kRescaleBelow = 1e-15f, kRescaleAbove = 1e15f;

inline float largest_coordinate(const Box& b) {
    return fmax(fmax(fmax(std::fabs(b.lo.x), std::fabs(b.hi.x)), fmax(std::fabs(b.lo.y), std::fabs(b.hi.y))),
                fmax(std::fabs(b.lo.z), std::fabs(b.hi.z)));
}

inline bool needs_rescale(float largest) {
    return largest > 0.f && (largest < kRescaleBelow || largest > kRescaleAbove) && std::isfinite(largest);
}

// Upper bound of cos(angle(axis, v)) over every non-zero v in box b; 1 if b holds 0.
// In the frame (t, s, axis) the box maps into [x] x [y] x [z]; with z_hi >= 0,
//   cos <= z_hi / sqrt(min x^2 + min y^2 + z_hi^2),
// and with z_hi < 0 (every vector points away), cos <= z_hi / sqrt(max x^2 + max y^2 + z_hi^2).
// The projections are widened by a few ulps so float rounding never makes it optimistic.
inline float box_cos_bound(const Box& box, const Frame& f) {
    // The formula is scale-invariant. Bring very small or very large boxes to unit scale, by
    // a power of two (exact), so that the squares below neither underflow (|v| < ~1e-19:
    // the bound came out -inf, or below the true cosine) nor overflow (|v| > ~1e19: it came
    // out 0). Boxes of ordinary size skip this.
    Box b = box;
    const float m = largest_coordinate(b);
    if (needs_rescale(m)) [[unlikely]] {
        int ex;
        std::frexp(m, &ex);
        auto scale = [ex](Vec3 v) {
            return Vec3{std::ldexp(v.x, -ex), std::ldexp(v.y, -ex), std::ldexp(v.z, -ex)};
        };
        b = {scale(b.lo), scale(b.hi)};
    }
    float lo[3], hi[3];
    project(b, f, lo, hi);
    float xl = lo[0], xh = hi[0], yl = lo[1], yh = hi[1], zl = lo[2], zh = hi[2];
    const float slack = kProjectionSlack * (std::fabs(xl) + std::fabs(xh) + std::fabs(yl) + std::fabs(yh) +
                                 std::fabs(zl) + std::fabs(zh));
    xl -= slack; xh += slack; yl -= slack; yh += slack; zh += slack;
    if (zh >= 0.f) {
        const float mx = (xl <= 0.f && xh >= 0.f) ? 0.f : fmin(xl * xl, xh * xh);
        const float my = (yl <= 0.f && yh >= 0.f) ? 0.f : fmin(yl * yl, yh * yh);
        const float den = std::sqrt(mx + my + zh * zh);
        return den > 0.f ? fmin(1.f, zh / den) : 1.f;
    }
    const float mx = fmax(xl * xl, xh * xh), my = fmax(yl * yl, yh * yh);
    return zh / std::sqrt(mx + my + zh * zh);
}

inline float box_cos_bound(const Box& box, Vec3 axis) { return box_cos_bound(box, frame(axis)); }


#ifdef CLC_SSE2
// mask ? a : b lane by lane (masks from compares: all bits or none)
inline __m128 blend(__m128 mask, __m128 a, __m128 b) { return _mm_or_ps(_mm_and_ps(mask, a), _mm_andnot_ps(mask, b)); }

// Four rows (x, y, z, any) as their columns: col[c] = (r0[c], r1[c], r2[c], r3[c]).
inline void columns3(__m128 r0, __m128 r1, __m128 r2, __m128 r3, __m128 col[3]) {
    _MM_TRANSPOSE4_PS(r0, r1, r2, r3);
    col[0] = r0, col[1] = r1, col[2] = r2;
}

// Four boxes in SSE lanes, lane k for box_cos_bound(box_k, frame_k): lo[c], hi[c] for c = x, y, z.
struct BoxLanes {
    __m128 lo[3], hi[3];
};

// box_cos_bound of each lane: lane k runs the scalar's very operations (so the same floats),
// and the long-latency square roots and divisions of the four overlap. The frames come from
// rows(j, col): the lanes of Frame::col[3j], col[3j + 1], col[3j + 2], asked for in the order
// j = x, y, z, each just before the projections use it (nine columns held at once spilled).
// False, with `out` untouched, if a box may need rescaling: the caller takes the scalar path.
template <typename Rows>
inline bool box_cos_bound4(const BoxLanes& b, Rows&& rows, __m128& out) {
    const __m128 sign = _mm_set1_ps(-0.f);
    const auto abs = [&](__m128 v) { return _mm_andnot_ps(sign, v); };
    {
        // Each lane's largest |coordinate| outside [kRescaleBelow, kRescaleAbove]: a superset
        // of needs_rescale() (0 and inf too, which the scalar path handles alike).
        const __m128 m = _mm_max_ps(_mm_max_ps(_mm_max_ps(abs(b.lo[0]), abs(b.hi[0])),
                                               _mm_max_ps(abs(b.lo[1]), abs(b.hi[1]))),
                                    _mm_max_ps(abs(b.lo[2]), abs(b.hi[2])));
        const __m128 odd = _mm_or_ps(_mm_cmplt_ps(m, _mm_set1_ps(kRescaleBelow)),
                                     _mm_cmpgt_ps(m, _mm_set1_ps(kRescaleAbove)));
        if (_mm_movemask_ps(odd)) [[unlikely]] return false;
    }
    // project(b, u) on u = t, s, axis: (min(u.x lo.x, u.x hi.x) + min(u.y lo.y, u.y hi.y)) +
    // min(u.z lo.z, u.z hi.z), summed row by row in that order.
    __m128 l[3], h[3];
    for (int j = 0; j < 3; ++j) {
        __m128 col[3];
        rows(j, col);
        for (int u = 0; u < 3; ++u) {
            const __m128 p0 = _mm_mul_ps(col[u], b.lo[j]), p1 = _mm_mul_ps(col[u], b.hi[j]);
            l[u] = j ? _mm_add_ps(l[u], _mm_min_ps(p0, p1)) : _mm_min_ps(p0, p1);
            h[u] = j ? _mm_add_ps(h[u], _mm_max_ps(p0, p1)) : _mm_max_ps(p0, p1);
        }
    }
    __m128 xl = l[0], xh = h[0], yl = l[1], yh = h[1], zl = l[2], zh = h[2];
    const __m128 sum = _mm_add_ps(_mm_add_ps(_mm_add_ps(_mm_add_ps(_mm_add_ps(abs(xl), abs(xh)), abs(yl)), abs(yh)),
                                             abs(zl)), abs(zh));
    const __m128 slack = _mm_mul_ps(_mm_set1_ps(kProjectionSlack), sum);
    xl = _mm_sub_ps(xl, slack), xh = _mm_add_ps(xh, slack);
    yl = _mm_sub_ps(yl, slack), yh = _mm_add_ps(yh, slack);
    zh = _mm_add_ps(zh, slack);
    const __m128 zero = _mm_setzero_ps(), one = _mm_set1_ps(1.f);
    const __m128 xl2 = _mm_mul_ps(xl, xl), xh2 = _mm_mul_ps(xh, xh), yl2 = _mm_mul_ps(yl, yl), yh2 = _mm_mul_ps(yh, yh);
    const __m128 zh2 = _mm_mul_ps(zh, zh);
    // zh >= 0: mx = (xl <= 0 && xh >= 0) ? 0 : fmin(xl^2, xh^2), likewise my;
    //          den = sqrt(mx + my + zh^2), den > 0 ? fmin(1, zh / den) : 1
    const __m128 x_in = _mm_and_ps(_mm_cmple_ps(xl, zero), _mm_cmpge_ps(xh, zero));
    const __m128 y_in = _mm_and_ps(_mm_cmple_ps(yl, zero), _mm_cmpge_ps(yh, zero));
    const __m128 mx = _mm_andnot_ps(x_in, _mm_min_ps(xl2, xh2)), my = _mm_andnot_ps(y_in, _mm_min_ps(yl2, yh2));
    const __m128 den = _mm_sqrt_ps(_mm_add_ps(_mm_add_ps(mx, my), zh2));
    const __m128 facing = _mm_min_ps(one, _mm_div_ps(zh, den));
    const __m128 pos = _mm_cmpgt_ps(den, zero);
    const __m128 r1 = blend(pos, facing, one);
    // zh < 0: zh / sqrt(fmax(xl^2, xh^2) + fmax(yl^2, yh^2) + zh^2)
    const __m128 r2 = _mm_div_ps(zh, _mm_sqrt_ps(_mm_add_ps(_mm_add_ps(_mm_max_ps(xl2, xh2), _mm_max_ps(yl2, yh2)), zh2)));
    out = blend(_mm_cmpge_ps(zh, zero), r1, r2);
    return true;
}

// The lanes of four boxes anywhere in memory: two loads inside each Box (lo.x lo.y lo.z hi.x
// and lo.z hi.x hi.y hi.z) and transposes, rather than 24 scalar inserts.
inline BoxLanes box_lanes(const Box* const box[4]) {
    const auto at = [&](int k, int i) { return _mm_loadu_ps(reinterpret_cast<const float*>(box[k]) + i); };
    __m128 r0 = at(0, 0), r1 = at(1, 0), r2 = at(2, 0), r3 = at(3, 0);
    _MM_TRANSPOSE4_PS(r0, r1, r2, r3);
    const __m128 t0 = _mm_unpackhi_ps(at(0, 2), at(1, 2)), t1 = _mm_unpackhi_ps(at(2, 2), at(3, 2));
    return {{r0, r1, r2}, {r3, _mm_movelh_ps(t0, t1), _mm_movehl_ps(t1, t0)}};
}
#endif

// Four box_cos_bound(box[k], frame[k]) side by side (see the lanes' box_cos_bound4); boxes
// that need rescaling take the scalar path.
inline void box_cos_bound4(const Box* const box[4], const Frame* const f[4], float out[4]) {
#ifdef CLC_SSE2
    // Row j of the frames: their col[3j .. 3j + 3] (the fourth float is the next row's, or
    // Frame::spare) as columns.
    const auto rows = [&](int j, __m128 col[3]) {
        const auto row = [&](int k) { return _mm_loadu_ps(f[k]->col + 3 * j); };
        columns3(row(0), row(1), row(2), row(3), col);
    };
    __m128 c;
    if (box_cos_bound4(box_lanes(box), rows, c)) {
        _mm_storeu_ps(out, c);
        return;
    }
#endif
    for (int k = 0; k < 4; ++k) out[k] = box_cos_bound(*box[k], *f[k]);
}

inline Box translate(const Box& b, Vec3 d) { return {b.lo + d, b.hi + d}; }
inline Box negate(const Box& b) { return {b.lo * -1.f, b.hi * -1.f}; }

// Squared distance from x to the box (0 inside).
inline float box_distance2(const Box& b, Vec3 x) {
    const float dx = fmax(0.f, fmax(b.lo.x - x.x, x.x - b.hi.x));
    const float dy = fmax(0.f, fmax(b.lo.y - x.y, x.y - b.hi.y));
    const float dz = fmax(0.f, fmax(b.lo.z - x.z, x.z - b.hi.z));
    return dx * dx + dy * dy + dz * dz;
}

// Box of the unit vectors v/|v| for v in `b` (b must not hold 0): component-wise
// extremes of v_i/|v| with |v| in [dmin, dmax], clamped to [-1, 1].
inline Box normalized_box(const Box& b, float dmin, float dmax) {
    auto range = [&](float lo, float hi, float& out_lo, float& out_hi) {
        out_lo = lo >= 0.f ? lo / dmax : lo / dmin;
        out_hi = hi <= 0.f ? hi / dmax : hi / dmin;
        out_lo = fmax(-1.f, out_lo);
        out_hi = fmin(1.f, out_hi);
    };
    Box u;
    range(b.lo.x, b.hi.x, u.lo.x, u.hi.x);
    range(b.lo.y, b.hi.y, u.lo.y, u.hi.y);
    range(b.lo.z, b.hi.z, u.lo.z, u.hi.z);
    return u;
}

inline float box_max_distance(const Box& b, Vec3 x) {
    const float dx = fmax(std::fabs(b.lo.x - x.x), std::fabs(b.hi.x - x.x));
    const float dy = fmax(std::fabs(b.lo.y - x.y), std::fabs(b.hi.y - x.y));
    const float dz = fmax(std::fabs(b.lo.z - x.z), std::fabs(b.hi.z - x.z));
    return std::sqrt(dx * dx + dy * dy + dz * dz);
}

// Absolute widening of boxes of unit vectors (8 float32 ulps of 1, ~1e-6): covers the
// rounding of a normalisation (<= ~3 ulps), here and in the evaluation, with room to spare.
constexpr float kUnitSlack = 8.f * 1.1920929e-7f;

// A cluster as the bounds see it.
struct ClusterBounds {
    VPLKind kind;
    Box box;            // positions, or unit directions toward the light (directional)
    Frame cone;         // cone axis with its basis (oriented only)
    float cone_cos;     // cos of the cone half-angle; <= 0: no useful cone
    float cone_sin;     // sqrt(max(0, 1 - cone_cos^2))
};

static_assert(offsetof(ClusterBounds, cone_sin) == offsetof(ClusterBounds, cone_cos) + sizeof(float),
              "cone_cos and cone_sin are read as a pair");

inline float sin_from_cos(float c) { return std::sqrt(fmax(0.f, 1.f - c * c)); }

inline ClusterBounds cluster_bounds(VPLKind kind, const Box& box, Vec3 cone_axis, float cone_cos) {
    return {kind, box, frame(cone_axis), cone_cos, sin_from_cos(cone_cos)};
}

// Upper bound of the geometric term G over the cluster, seen from x, and the box of
// directions from x toward the cluster (unnormalised for positional kinds).
//   omni:        G <= 1 / max(d_min^2, clamp^2)
//   oriented:    G <= cos_ub / max(d_min^2, clamp^2), the cone trick: with theta_min the
//                smallest angle between the cone axis and x - y (y in the box),
//                cos_ub = 1 if theta_min <= beta, else cos(theta_min - beta)
//   directional: G = 1
// The same, given cos_theta = box_cos_bound of the box (x - hi, x - lo) on the cone's frame
// (oriented clusters with a cone only).
inline float geometric_bound(const ClusterBounds& c, Vec3 x, const ShadingParams& sp, float cos_theta) {
    if (c.kind == kDirectional) return 1.f;
    const float d2 = fmax(box_distance2(c.box, x), sp.min_distance2);
    if (!(d2 > 0.f)) return INFINITY;
    // The cosine factor divides (rather than multiplies 1 / d2): 1 / d2 overflows to inf
    // for d2 < ~3e-39, and inf * 0 would make the bound NaN for a point just behind a cone.
    float g = 1.f;
    if (c.kind == kOriented && c.cone_cos > 0.f) {
        const float cos_beta = c.cone_cos;
        if (cos_theta < cos_beta) {  // theta_min > beta
            const float sin_theta = sin_from_cos(cos_theta);
            const float sin_beta = c.cone_sin;
            // cos(theta - beta); theta in (beta, pi]
            g = fmax(0.f, fmin(1.f, cos_theta * cos_beta + sin_theta * sin_beta));
        }
    }
    return g / d2;
}

// vectors from the light to the point: x - y, y in box  ->  box (x - hi, x - lo)
inline Box away_from(const ClusterBounds& c, Vec3 x) { return {x - c.box.hi, x - c.box.lo}; }

inline float geometric_bound(const ClusterBounds& c, Vec3 x, const ShadingParams& sp) {
    const bool cone = c.kind == kOriented && c.cone_cos > 0.f;
    return geometric_bound(c, x, sp, cone ? box_cos_bound(away_from(c, x), c.cone) : 1.f);
}

// The box of (unnormalised) directions from x toward the cluster.
inline Box toward_from(const ClusterBounds& c, Vec3 x) {
    return c.kind == kDirectional ? c.box : translate(c.box, x * -1.f);
}

#ifdef CLC_SSE2
// The boxes of two clusters a, b seen from x = (x, y, z, ignored) in lanes (toward_from(a, x),
// away_from(a, x), toward_from(b, x), away_from(b, x)), each coordinate with the one
// subtraction of translate() (lo + (-x) is lo - x) or away_from(); a directional cluster's
// toward box is its box minus 0 (exact). Pairs of a and b are interleaved once, then each
// coordinate's two operands take one unpack each.
inline BoxLanes toward_away_lanes(const ClusterBounds& a, const ClusterBounds& b, __m128 x) {
    const auto row = [](const Box& box, int i) { return _mm_loadu_ps(reinterpret_cast<const float*>(&box) + i); };
    const __m128 a0 = row(a.box, 0), a1 = row(a.box, 2), b0 = row(b.box, 0), b1 = row(b.box, 2);
    const __m128 p0 = _mm_unpacklo_ps(a0, b0);  // a.lo.x b.lo.x a.lo.y b.lo.y
    const __m128 p1 = _mm_unpackhi_ps(a0, b0);  // a.lo.z b.lo.z a.hi.x b.hi.x
    const __m128 p2 = _mm_unpackhi_ps(a1, b1);  // a.hi.y b.hi.y a.hi.z b.hi.z
    // x in each pair's place: x0 = (x x y y), x1 = (z z x x), x2 = (y y z z)
    const __m128 x0 = _mm_unpacklo_ps(x, x);
    const __m128 x1 = _mm_shuffle_ps(x, x, _MM_SHUFFLE(0, 0, 2, 2)), x2 = _mm_shuffle_ps(x, x, _MM_SHUFFLE(2, 2, 1, 1));
    // what the toward boxes subtract (0 for a directional cluster), likewise paired
    const __m128 zero = _mm_setzero_ps();
    const __m128 va = a.kind == kDirectional ? zero : x, vb = b.kind == kDirectional ? zero : x;
    const __m128 t0 = _mm_unpacklo_ps(va, vb), tz = _mm_unpackhi_ps(va, vb);  // xa xb ya yb, za zb . .
    const __m128 t1 = _mm_shuffle_ps(tz, t0, _MM_SHUFFLE(1, 0, 1, 0));         // za zb xa xb
    const __m128 t2 = _mm_shuffle_ps(t0, tz, _MM_SHUFFLE(1, 0, 3, 2));         // ya yb za zb
    // lanes (a.lo - xa, x - a.hi, b.lo - xb, x - b.hi) and (a.hi - xa, x - a.lo, b.hi - xb, x - b.lo)
    const auto lanes = [](__m128 l, __m128 y, __m128 t, __m128 h, bool low_l, bool low_h) {
        return _mm_sub_ps(low_l ? _mm_unpacklo_ps(l, y) : _mm_unpackhi_ps(l, y),
                          low_h ? _mm_unpacklo_ps(t, h) : _mm_unpackhi_ps(t, h));
    };
    return {{lanes(p0, x0, t1, p1, true, false), lanes(p0, x0, t2, p2, false, true), lanes(p1, x1, t2, p2, true, false)},
            {lanes(p1, x1, t0, p0, false, true), lanes(p2, x2, t0, p0, true, false), lanes(p2, x2, t1, p1, false, true)}};
}

// Row j (see box_cos_bound4) of the frames (n, a, n, b): a's and b's interleaved, then each
// column's n put beside them.
inline void frame_rows(const Frame& n, const Frame& a, const Frame& b, int j, __m128 col[3]) {
    const __m128 rn = _mm_loadu_ps(n.col + 3 * j), ra = _mm_loadu_ps(a.col + 3 * j), rb = _mm_loadu_ps(b.col + 3 * j);
    const __m128 lo = _mm_unpacklo_ps(ra, rb), hi = _mm_unpackhi_ps(ra, rb), n01 = _mm_unpacklo_ps(rn, rn);
    col[0] = _mm_unpacklo_ps(n01, lo);
    col[1] = _mm_unpackhi_ps(n01, lo);
    col[2] = _mm_unpacklo_ps(_mm_unpackhi_ps(rn, rn), hi);
}
#endif

// Upper bound of the material term M = f_r * cos_i (RGB) over every direction toward
// the cluster, at a point with shading normal n and view direction wo:
//   diffuse:  rho_d / pi * cos_ub(n, W)
//   glossy:   k_s * D_ub / (4 max(n.v, min_cos_view)), F <= 1, G <= 1, with
//             D_ub = (e + 2) / (2 pi) * cos_ub(n, H)^e and H = box of (w + wo), w in the
//             box of unit directions toward the cluster (Walter's half-angle bound),
//             widened by kUnitSlack.
// Zero when no direction toward the cluster is above the surface (cos_ub <= 0).
// `n`: the shading normal's frame; `nv` = max(n.wo, min_cos_view), as in material_term.
inline Vec3 material_bound(const Material& mat, const Frame& n, Vec3 wo, float nv, const ClusterBounds& c, Vec3 x) {
    const Box toward = toward_from(c, x);
    const float cos_ub = box_cos_bound(toward, n);
    if (!(cos_ub > 0.f)) return {0.f, 0.f, 0.f};
    Vec3 result = mat.kd * (cos_ub / kPi);
    if (mat.glossy) {
        Box unit = c.box;
        if (c.kind != kDirectional) {
            const float dmin = std::sqrt(box_distance2(c.box, x));
            if (!(dmin > 0.f)) return {INFINITY, INFINITY, INFINITY};
            unit = normalized_box(toward, dmin, box_max_distance(c.box, x));
        }
        // H = unit + wo, widened by an absolute kUnitSlack: `unit` carries the rounding of
        // the normalisation (a few ulps of 1) and so does the evaluation's w, while
        // box_cos_bound's slack is relative to |H|. Where w + wo nearly cancels (grazing light
        // from straight behind a grazing view) |H| << 1 and that rounding decides the
        // direction of h; without the widening the bound fell far below the exact value.
        Box h = translate(unit, wo);
        h.lo = h.lo - Vec3{kUnitSlack, kUnitSlack, kUnitSlack};
        h.hi = h.hi + Vec3{kUnitSlack, kUnitSlack, kUnitSlack};
        const float cos_h = box_cos_bound(h, n);
        result = result + mat.ks * (blinn(mat.exponent, fmax(0.f, cos_h)) / (4.f * nv));
    }
    return result;
}

inline Vec3 material_bound(const Materials& m, int32_t id, Vec3 n, Vec3 wo, const ClusterBounds& c, Vec3 x,
                           const ShadingParams& sp) {
    return material_bound(material(m, id), frame(n), wo, clamped_cos_view(n, wo, sp), c, x);
}

#ifdef CLC_SSE2
// cluster_upper(lit ? m : 0, g, intensity) with channels in lanes (compare masks for the
// scalar's selects: the same floats).
inline __m128 cluster_upper(__m128 m, __m128 lit, __m128 g, __m128 intensity) {
    const __m128 zero = _mm_setzero_ps();
    const __m128 keep = _mm_and_ps(lit, _mm_and_ps(_mm_cmpneq_ps(m, zero), _mm_cmpneq_ps(intensity, zero)));
    return _mm_and_ps(keep, _mm_mul_ps(_mm_mul_ps(m, g), intensity));
}
#endif

// U = M_ub * G_ub * I per channel, 0 wherever the material or the intensity is 0 (even
// where G_ub is infinite: a receiver inside the cluster's box).
inline Vec3 cluster_upper(Vec3 m, float g, Vec3 intensity) {
#ifdef CLC_SSE2
    // In lanes: fewer instructions than three scalar selects.
    const auto v = [](Vec3 a) { return _mm_setr_ps(a.x, a.y, a.z, 0.f); };
    alignas(16) float u[4];
    _mm_store_ps(u, cluster_upper(v(m), _mm_castsi128_ps(_mm_set1_epi32(-1)), _mm_set1_ps(g), v(intensity)));
    return {u[0], u[1], u[2]};
#else
    const auto times = [g](float mc, float ic) {
        const float u = mc * g * ic;  // computed either way (branch-free), NaN for 0 * inf, then dropped
        return (mc == 0.f) | (ic == 0.f) ? 0.f : u;
    };
    return {times(m.x, intensity.x), times(m.y, intensity.y), times(m.z, intensity.z)};
#endif
}

#ifdef CLC_SSE2
// geometric_bound(c, x, sp, cos_theta) of two clusters a, b of one kind in lanes 1 and 3:
// `boxes` are their toward_away_lanes (box_distance2's lo - x and x - hi are the toward and
// the away box's lo), `cos` has their cone bounds in lanes 1 and 3 (box_cos_bound4's).
inline __m128 geometric_bounds(const ClusterBounds& a, const ClusterBounds& b, const BoxLanes& boxes, __m128 cos,
                               const ShadingParams& sp) {
    const __m128 zero = _mm_setzero_ps(), one = _mm_set1_ps(1.f);
    if (a.kind == kDirectional) return one;
    // fmax(0, fmax(lo - x, x - hi))^2: the toward lane beside the away lane, first as in fmax
    const auto d = [&](int c) {
        const __m128 l = boxes.lo[c];
        const __m128 v = _mm_max_ps(zero, _mm_max_ps(_mm_shuffle_ps(l, l, _MM_SHUFFLE(2, 3, 0, 1)), l));
        return _mm_mul_ps(v, v);
    };
    const __m128 d2 = _mm_max_ps(_mm_add_ps(_mm_add_ps(d(0), d(1)), d(2)), _mm_set1_ps(sp.min_distance2));
    __m128 g = one;
    if (a.kind == kOriented) {
        // cone_cos and cone_sin of a and b in lanes 0-1 and 2-3, cone_cos also in 1 and 3
        const auto pair = [](const ClusterBounds& c) { return reinterpret_cast<const __m64*>(&c.cone_cos); };
        const __m128 cs = _mm_loadh_pi(_mm_loadl_pi(zero, pair(a)), pair(b));
        const __m128 cc = _mm_shuffle_ps(cs, cs, _MM_SHUFFLE(2, 2, 0, 0));
        const __m128 sin_theta = _mm_sqrt_ps(_mm_max_ps(zero, _mm_sub_ps(one, _mm_mul_ps(cos, cos))));
        const __m128 cone = _mm_max_ps(zero, _mm_min_ps(one, _mm_add_ps(_mm_mul_ps(cos, cc), _mm_mul_ps(sin_theta, cs))));
        g = blend(_mm_and_ps(_mm_cmpgt_ps(cc, zero), _mm_cmplt_ps(cos, cc)), cone, one);
    }
    return blend(_mm_cmpgt_ps(d2, zero), _mm_div_ps(g, d2), _mm_set1_ps(INFINITY));
}
#endif

}  // namespace clc
