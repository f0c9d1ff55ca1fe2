// The representative of a node at four receivers in SSE lanes: what shade4() computes
// (cut.hpp), from receivers or from a block's points stored by field.
#pragma once

#include <cmath>
#include <cstddef>

#include "cut.hpp"

#ifdef CLC_SSE2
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

// Four receivers, lane j from r[j] (glossy ones too).
struct ReceiverLanes {
    static constexpr bool kGlossy = true;
    const Receiver* const* r;
    __m128 field(int f) const {
        return _mm_setr_ps(receiver_field(*r[0], f), receiver_field(*r[1], f), receiver_field(*r[2], f),
                           receiver_field(*r[3], f));
    }
};

// Four consecutive points of a block whose fields are stored apart, field f of point k at
// base[f * stride + k] (base: the first point's): diffuse points only.
struct FieldLanes {
    static constexpr bool kGlossy = false;
    const float* base;
    std::size_t stride;
    __m128 field(int f) const { return _mm_loadu_ps(base + f * stride); }
};

// The lanes' arithmetic, each operation the scalar code's (dot: (x + y) + z).
namespace sse4 {
inline __m128 add(__m128 a, __m128 b) { return _mm_add_ps(a, b); }
inline __m128 mul(__m128 a, __m128 b) { return _mm_mul_ps(a, b); }
inline __m128 dot(const __m128 a[3], const __m128 b[3]) {
    return add(add(mul(a[0], b[0]), mul(a[1], b[1])), mul(a[2], b[2]));
}
inline __m128 select(__m128 mask, __m128 a, __m128 b) { return _mm_or_ps(_mm_and_ps(mask, a), _mm_andnot_ps(mask, b)); }
}  // namespace sse4

// material_term()'s lobe at the glossy receivers among r (wi: toward the light, n: the
// normals, cos_i = n.wi; lit and facing: as in shade4_lanes), added to their terms.
inline void add_lobes(const Receiver* const r[4], const __m128 wi[3], const __m128 n[3], __m128 cos_i, __m128 lit,
                      __m128 facing, __m128 term[3]) {
    using namespace sse4;
    const __m128 zero = _mm_setzero_ps(), one = _mm_set1_ps(1.f);
    const auto lanes = [&](auto field) { return _mm_setr_ps(field(*r[0]), field(*r[1]), field(*r[2]), field(*r[3])); };
    // hv = wi + wo, h = hv / |hv| where |hv| > 0; nh = fmin(1, fmax(0, n.h)), vh =
    // fmax(1e-20, wo.h); term += ks * (D * masking / (4 nv)) at the glossy receivers.
    const __m128 wo[3] = {lanes([](const Receiver& q) { return q.wo.x; }),
                          lanes([](const Receiver& q) { return q.wo.y; }),
                          lanes([](const Receiver& q) { return q.wo.z; })};
    const __m128 hv[3] = {add(wi[0], wo[0]), add(wi[1], wo[1]), add(wi[2], wo[2])};
    const __m128 hlen = _mm_sqrt_ps(dot(hv, hv)), hinv = _mm_div_ps(one, hlen);
    const __m128 h[3] = {mul(hv[0], hinv), mul(hv[1], hinv), mul(hv[2], hinv)};
    const __m128 nh = _mm_min_ps(one, _mm_max_ps(zero, dot(n, h)));
    const __m128 vh = _mm_max_ps(_mm_set1_ps(1e-20f), dot(wo, h));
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
        const float e = r[j]->mat.exponent;
        d4[j] = (e + 2.f) / (2.f * kPi) * std::pow(nh4[j], e);
    }
    const __m128 two_nh = mul(_mm_set1_ps(2.f), nh);
    const __m128 masking =
        _mm_min_ps(one, _mm_min_ps(_mm_div_ps(mul(two_nh, nv), vh), _mm_div_ps(mul(two_nh, cos_i), vh)));
    const __m128 spec = _mm_div_ps(mul(_mm_load_ps(d4), masking), mul(_mm_set1_ps(4.f), nv));
    const __m128 ks[3] = {lanes([](const Receiver& q) { return q.mat.ks.x; }),
                          lanes([](const Receiver& q) { return q.mat.ks.y; }),
                          lanes([](const Receiver& q) { return q.mat.ks.z; })};
    for (int c = 0; c < 3; ++c) term[c] = select(lobe_lanes, add(term[c], mul(ks[c], spec)), term[c]);
}

// shade4(): contribution() and shadow_ray() with the same operations in the same order,
// receiver j in lane j, and their branches as masks (_mm_max_ps(a, b) is clc::fmax(a, b):
// a > b ? a : b); where `glossy` (some receiver is), material_term()'s lobe too, its power
// one lit glossy receiver at a time.
template <typename Source>
inline void shade4_lanes(const Source& src, const Node& node, const ShadingParams& sp, float ray_offset, bool glossy,
                         Shading4& out) {
    using namespace sse4;
    const __m128 zero = _mm_setzero_ps(), one = _mm_set1_ps(1.f);
    const __m128 p[3] = {_mm_set1_ps(node.rep_position.x), _mm_set1_ps(node.rep_position.y),
                         _mm_set1_ps(node.rep_position.z)};
    const bool directional = node.kind() == kDirectional;  // p is the unit direction toward it
    // sample_light(): toward the representative, and G (1 for a directional one).
    __m128 wi[3] = {p[0], p[1], p[2]}, geometric = one, lit = _mm_cmpeq_ps(zero, zero);
    if (!directional) {
        const __m128 d[3] = {_mm_sub_ps(p[0], src.field(kPositionX)),
                             _mm_sub_ps(p[1], src.field(kPositionX + 1)),
                             _mm_sub_ps(p[2], src.field(kPositionX + 2))};
        const __m128 dist2 = dot(d, d), dist = _mm_sqrt_ps(dist2), inv = _mm_div_ps(one, dist);
        for (int c = 0; c < 3; ++c) wi[c] = mul(d[c], inv);
        __m128 cosine = one;
        if (node.kind() == kOriented) {
            const __m128 nl[3] = {_mm_set1_ps(node.rep_normal.x), _mm_set1_ps(node.rep_normal.y),
                                  _mm_set1_ps(node.rep_normal.z)};
            cosine = _mm_max_ps(zero, _mm_xor_ps(dot(nl, wi), _mm_set1_ps(-0.f)));
        }
        geometric = _mm_div_ps(cosine, _mm_max_ps(dist2, _mm_set1_ps(sp.min_distance2)));
        lit = _mm_and_ps(_mm_cmpgt_ps(dist, zero), _mm_cmpgt_ps(geometric, zero));
    }
    // material_term() (its diffuse part, then a glossy receiver's lobe), times G.
    const __m128 n[3] = {src.field(kNormalX),
                         src.field(kNormalX + 1),
                         src.field(kNormalX + 2)};
    const __m128 cos_i = dot(n, wi), facing = _mm_cmpgt_ps(cos_i, zero);
    const __m128 s = _mm_div_ps(cos_i, _mm_set1_ps(kPi));
    const __m128 kd[3] = {src.field(kDiffuseX),
                          src.field(kDiffuseX + 1),
                          src.field(kDiffuseX + 2)};
    __m128 term[3] = {mul(kd[0], s), mul(kd[1], s), mul(kd[2], s)};
    if constexpr (Source::kGlossy) {
        if (glossy) add_lobes(src.r, wi, n, cos_i, lit, facing, term);
    }
    for (int c = 0; c < 3; ++c)
        _mm_storeu_ps(out.mg[c], select(lit, mul(select(facing, term[c], zero), geometric), zero));
    // shadow_ray(): toward a directional representative p itself, unbounded
    if (directional) {
        for (int c = 0; c < 3; ++c) _mm_storeu_ps(out.dir[c], p[c]);
        _mm_storeu_ps(out.tfar, _mm_set1_ps(INFINITY));
        return;
    }
    const __m128 e[3] = {_mm_sub_ps(p[0], src.field(kOriginX)),
                         _mm_sub_ps(p[1], src.field(kOriginX + 1)),
                         _mm_sub_ps(p[2], src.field(kOriginX + 2))};
    const __m128 len = _mm_sqrt_ps(dot(e, e)), rinv = _mm_div_ps(one, len), away = _mm_cmpgt_ps(len, zero);
    const __m128 fallback[3] = {zero, zero, one};
    for (int c = 0; c < 3; ++c) _mm_storeu_ps(out.dir[c], select(away, mul(e[c], rinv), fallback[c]));
    _mm_storeu_ps(out.tfar, _mm_max_ps(zero, _mm_sub_ps(len, _mm_set1_ps(ray_offset))));
}


}  // namespace clc
#endif
