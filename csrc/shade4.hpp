// The representative of a node at several receivers in SIMD lanes (four SSE lanes, or eight
// AVX lanes in the x86-64-v3 build): what shade4() computes (cut.hpp), from receivers or
// from a block's points stored by field.
#pragma once

#include <cmath>
#include <cstddef>

#include "cut.hpp"

#ifdef CLC_SSE2
#ifdef __AVX__
#include <immintrin.h>  // the x86-64-v3 build
#endif
namespace clc {

// The receivers' fields shade4_lanes() reads in every case, by index: position, shading
// normal, diffuse albedo and ray origin, x y z each.
enum ReceiverField : int { kPositionX = 0, kNormalX = 3, kDiffuseX = 6, kOriginX = 9, kReceiverFields = 12 };

inline float receiver_field(const Receiver& q, int f) {
    switch (f) {
        case kPositionX: return q.x.x;
        case kPositionX + 1: return q.x.y;
        case kPositionX + 2: return q.x.z;
        case kNormalX: return q.n.col[2];
        case kNormalX + 1: return q.n.col[5];
        case kNormalX + 2: return q.n.col[8];
        case kDiffuseX: return q.mat.kd.x;
        case kDiffuseX + 1: return q.mat.kd.y;
        case kDiffuseX + 2: return q.mat.kd.z;
        case kOriginX: return q.origin.x;
        case kOriginX + 1: return q.origin.y;
        default: return q.origin.z;
    }
}

// The operations shade_lanes() takes, on four SSE lanes or, where the build has AVX (the
// x86-64-v3 one), eight: each the scalar's (max(a, b) is clc::fmax(a, b): a > b ? a : b;
// gt(a, b) is a > b, false for NaN; select(m, a, b) is m ? a : b).
struct Lanes4 {
    using V = __m128;
    static constexpr int kWidth = 4;
    static V set1(float x) { return _mm_set1_ps(x); }
    static V zero() { return _mm_setzero_ps(); }
    static V all() { return _mm_castsi128_ps(_mm_set1_epi32(-1)); }
    static V load(const float* p) { return _mm_loadu_ps(p); }
    static void store(float* p, V v) { _mm_storeu_ps(p, v); }
    static V add(V a, V b) { return _mm_add_ps(a, b); }
    static V sub(V a, V b) { return _mm_sub_ps(a, b); }
    static V mul(V a, V b) { return _mm_mul_ps(a, b); }
    static V div(V a, V b) { return _mm_div_ps(a, b); }
    static V sqrt(V a) { return _mm_sqrt_ps(a); }
    static V max(V a, V b) { return _mm_max_ps(a, b); }
    static V gt(V a, V b) { return _mm_cmpgt_ps(a, b); }
    static V both(V a, V b) { return _mm_and_ps(a, b); }
    static V flip(V a, V b) { return _mm_xor_ps(a, b); }
    static V select(V m, V a, V b) { return _mm_or_ps(_mm_and_ps(m, a), _mm_andnot_ps(m, b)); }
};
#ifdef __AVX__
struct Lanes8 {
    using V = __m256;
    static constexpr int kWidth = 8;
    static V set1(float x) { return _mm256_set1_ps(x); }
    static V zero() { return _mm256_setzero_ps(); }
    static V all() { return _mm256_castsi256_ps(_mm256_set1_epi32(-1)); }
    static V load(const float* p) { return _mm256_loadu_ps(p); }
    static void store(float* p, V v) { _mm256_storeu_ps(p, v); }
    static V add(V a, V b) { return _mm256_add_ps(a, b); }
    static V sub(V a, V b) { return _mm256_sub_ps(a, b); }
    static V mul(V a, V b) { return _mm256_mul_ps(a, b); }
    static V div(V a, V b) { return _mm256_div_ps(a, b); }
    static V sqrt(V a) { return _mm256_sqrt_ps(a); }
    static V max(V a, V b) { return _mm256_max_ps(a, b); }
    static V gt(V a, V b) { return _mm256_cmp_ps(a, b, _CMP_GT_OQ); }
    static V both(V a, V b) { return _mm256_and_ps(a, b); }
    static V flip(V a, V b) { return _mm256_xor_ps(a, b); }
    static V select(V m, V a, V b) { return _mm256_or_ps(_mm256_and_ps(m, a), _mm256_andnot_ps(m, b)); }
};
#endif

// Four receivers, lane j from r[j] (glossy ones too).
struct ReceiverLanes {
    static constexpr bool kGlossy = true;
    const Receiver* const* r;
    __m128 field(int f) const {
        return _mm_setr_ps(receiver_field(*r[0], f), receiver_field(*r[1], f), receiver_field(*r[2], f),
                           receiver_field(*r[3], f));
    }
};

// Consecutive points of a block whose fields are stored apart (four, or eight for Lanes8),
// field f of point k at base[f * stride + k] (base: the first point's): diffuse points only.
template <typename O>
struct FieldLanes {
    static constexpr bool kGlossy = false;
    const float* base;
    std::size_t stride;
    typename O::V field(int f) const { return O::load(base + f * stride); }
};

// material_term()'s lobe at the glossy receivers among r (wi: toward the light, n: the
// normals, cos_i = n.wi; lit and facing: as in shade4_lanes), added to their terms.
inline void add_lobes(const Receiver* const r[4], const __m128 wi[3], const __m128 n[3], __m128 cos_i, __m128 lit,
                      __m128 facing, __m128 term[3]) {
    using O = Lanes4;
    const auto dot = [&](const __m128 a[3], const __m128 b[3]) {
        return O::add(O::add(O::mul(a[0], b[0]), O::mul(a[1], b[1])), O::mul(a[2], b[2]));
    };
    const __m128 zero = _mm_setzero_ps(), one = _mm_set1_ps(1.f);
    const auto lanes = [&](auto field) { return _mm_setr_ps(field(*r[0]), field(*r[1]), field(*r[2]), field(*r[3])); };
    // hv = wi + wo, h = hv / |hv| where |hv| > 0; nh = fmin(1, fmax(0, n.h)), vh =
    // fmax(kMinViewHalfCos, wo.h); term += ks * (D * masking / (4 nv)) at the glossy receivers.
    const __m128 wo[3] = {lanes([](const Receiver& q) { return q.wo.x; }),
                          lanes([](const Receiver& q) { return q.wo.y; }),
                          lanes([](const Receiver& q) { return q.wo.z; })};
    const __m128 hv[3] = {O::add(wi[0], wo[0]), O::add(wi[1], wo[1]), O::add(wi[2], wo[2])};
    const __m128 hlen = _mm_sqrt_ps(dot(hv, hv)), hinv = _mm_div_ps(one, hlen);
    const __m128 h[3] = {O::mul(hv[0], hinv), O::mul(hv[1], hinv), O::mul(hv[2], hinv)};
    const __m128 nh = _mm_min_ps(one, _mm_max_ps(zero, dot(n, h)));
    const __m128 vh = _mm_max_ps(_mm_set1_ps(kMinViewHalfCos), dot(wo, h));
    const __m128 nv = lanes([](const Receiver& q) { return q.nv; });
    const __m128 glossy_lanes = _mm_castsi128_ps(_mm_setr_epi32(-r[0]->mat.glossy, -r[1]->mat.glossy,
                                                                -r[2]->mat.glossy, -r[3]->mat.glossy));
    const __m128 lobe_lanes = _mm_and_ps(_mm_and_ps(glossy_lanes, _mm_cmpgt_ps(hlen, zero)),
                                         _mm_and_ps(lit, facing));
    const int lobes = _mm_movemask_ps(lobe_lanes);
    alignas(16) float nh4[4], d4[4] = {0.f, 0.f, 0.f, 0.f};
    _mm_store_ps(nh4, nh);
    for (int j = 0; j < 4; ++j) {
        if (!(lobes >> j & 1)) continue;
        d4[j] = blinn(r[j]->mat.exponent, nh4[j]);
    }
    const __m128 two_nh = O::mul(_mm_set1_ps(2.f), nh);
    const __m128 masking =
        _mm_min_ps(one, _mm_min_ps(_mm_div_ps(O::mul(two_nh, nv), vh), _mm_div_ps(O::mul(two_nh, cos_i), vh)));
    const __m128 spec = _mm_div_ps(O::mul(_mm_load_ps(d4), masking), O::mul(_mm_set1_ps(4.f), nv));
    const __m128 ks[3] = {lanes([](const Receiver& q) { return q.mat.ks.x; }),
                          lanes([](const Receiver& q) { return q.mat.ks.y; }),
                          lanes([](const Receiver& q) { return q.mat.ks.z; })};
    for (int c = 0; c < 3; ++c) term[c] = O::select(lobe_lanes, O::add(term[c], O::mul(ks[c], spec)), term[c]);
}

// shade4() in lanes: contribution() and shadow_ray() with the same operations in the same
// order, receiver j in lane j, and their branches as masks; where `glossy` (some receiver
// is: four receivers only), material_term()'s lobe too, its power one lit glossy receiver at
// a time. `src.field(f)` gives field f of the W receivers.
template <typename O, typename Source, typename Out>
inline void shade_lanes(const Source& src, const Node& node, const ShadingParams& sp, float ray_offset, bool glossy,
                        Out& out) {
    using V = typename O::V;
    const auto dot = [](const V a[3], const V b[3]) {
        return O::add(O::add(O::mul(a[0], b[0]), O::mul(a[1], b[1])), O::mul(a[2], b[2]));
    };
    const auto fields = [&](int f, V v[3]) {
        for (int c = 0; c < 3; ++c) v[c] = src.field(f + c);
    };
    const V zero = O::zero(), one = O::set1(1.f);
    const V p[3] = {O::set1(node.rep_position.x), O::set1(node.rep_position.y), O::set1(node.rep_position.z)};
    const bool directional = node.kind() == kDirectional;  // p is the unit direction toward it
    // sample_light(): toward the representative, and G (1 for a directional one).
    V wi[3] = {p[0], p[1], p[2]}, geometric = one, lit = O::all();
    if (!directional) {
        V d[3];
        fields(kPositionX, d);
        for (int c = 0; c < 3; ++c) d[c] = O::sub(p[c], d[c]);
        const V dist2 = dot(d, d), dist = O::sqrt(dist2), inv = O::div(one, dist);
        for (int c = 0; c < 3; ++c) wi[c] = O::mul(d[c], inv);
        V cosine = one;
        if (node.kind() == kOriented) {
            const V nl[3] = {O::set1(node.rep_normal.x), O::set1(node.rep_normal.y), O::set1(node.rep_normal.z)};
            cosine = O::max(zero, O::flip(dot(nl, wi), O::set1(-0.f)));
        }
        geometric = O::div(cosine, O::max(dist2, O::set1(sp.min_distance2)));
        lit = O::both(O::gt(dist, zero), O::gt(geometric, zero));
    }
    // material_term() (its diffuse part, then a glossy receiver's lobe), times G.
    V n[3], kd[3];
    fields(kNormalX, n);
    fields(kDiffuseX, kd);
    const V cos_i = dot(n, wi), facing = O::gt(cos_i, zero);
    const V s = O::div(cos_i, O::set1(kPi));
    V term[3] = {O::mul(kd[0], s), O::mul(kd[1], s), O::mul(kd[2], s)};
    if constexpr (Source::kGlossy) {
        if (glossy) add_lobes(src.r, wi, n, cos_i, lit, facing, term);
    }
    for (int c = 0; c < 3; ++c)
        O::store(out.mg[c], O::select(lit, O::mul(O::select(facing, term[c], zero), geometric), zero));
    // shadow_ray(): toward a directional representative p itself, unbounded
    if (directional) {
        for (int c = 0; c < 3; ++c) O::store(out.dir[c], p[c]);
        O::store(out.tfar, O::set1(INFINITY));
        return;
    }
    V e[3];
    fields(kOriginX, e);
    for (int c = 0; c < 3; ++c) e[c] = O::sub(p[c], e[c]);
    const V len = O::sqrt(dot(e, e)), rinv = O::div(one, len), away = O::gt(len, zero);
    const V fallback[3] = {zero, zero, one};
    for (int c = 0; c < 3; ++c) O::store(out.dir[c], O::select(away, O::mul(e[c], rinv), fallback[c]));
    O::store(out.tfar, O::max(zero, O::sub(len, O::set1(ray_offset))));
}

template <typename Source>
inline void shade4_lanes(const Source& src, const Node& node, const ShadingParams& sp, float ray_offset, bool glossy,
                         Shading4& out) {
    shade_lanes<Lanes4>(src, node, sp, ray_offset, glossy, out);
}

}  // namespace clc
#endif
