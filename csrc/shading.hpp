// Exact contribution of one VPL to one gather point, unoccluded: M * G * I.
//
// Conventions (stated once, see README "Conventions"):
//   * linear RGB, Rec. 709 primaries; metres; directions are unit vectors;
//   * omni VPL: intensity I in W/sr; oriented VPL: I * max(0, cos) about its normal;
//     directional VPL: `position` holds the unit direction *toward* the light and
//     `intensity` the irradiance E in W/m^2 on a surface facing it;
//   * the gather point's shading normal already faces the viewer (two-sided surfaces).
//
// Material: Lambertian  rho_d / pi  plus Torrance-Sparrow with Blinn's distribution,
//   f_s = k_s * D(h) * G / (4 cos_i cos_o),   D(h) = (e + 2) / (2 pi) * (n.h)^e,
// with the Fresnel factor folded into k_s (F = 1) and G the V-cavity masking term
// min(1, 2(n.h)(n.v)/(v.h), 2(n.h)(n.l)/(v.h)). The bounds use F <= 1, G <= 1.
// cos_o = n.v is clamped below at `min_cos_view` in evaluation and bound alike.
#pragma once
#include <cmath>
#include <cstdint>
#include <cstddef>

#include "vec.hpp"

namespace clc {

constexpr float kPi = 3.14159265358979323846f;

// The floor of v.h in the masking term's divisions (tolerances.MIN_COS_VIEW_HALF): v.h is
// |v + l| / 2 > 0 wherever there is a half vector; the floor keeps the division finite under
// rounding.
constexpr float kMinViewHalfCos = 1e-20f;

// Blinn's normalised distribution D = (e + 2) / (2 pi) * c^e at c = n.h in [0, 1]
// (pow(1, e) is 1 exactly: skipped there, as it often is in bounds).
inline float blinn(float e, float c) { return (e + 2.f) / (2.f * kPi) * (c == 1.f ? 1.f : std::pow(c, e)); }

enum VPLKind : uint8_t { kOmni = 0, kOriented = 1, kDirectional = 2 };

struct GatherPoints {
    const float* position;    // (n, 3) world space, metres
    const float* normal;      // (n, 3) unit shading normal, facing the viewer
    const float* geo_normal;  // (n, 3) unit geometric normal, same side as `normal`
    const float* wo;          // (n, 3) unit direction toward the viewer
    const int32_t* material;  // (n,) index into Materials
    std::size_t count;
};

struct Materials {
    const float* diffuse;   // (m, 3) albedo rho_d in [0, 1]
    const float* specular;  // (m, 3) k_s
    const float* exponent;  // (m,) Blinn exponent e >= 0
    std::size_t count;
};

struct VPLs {
    const uint8_t* kind;      // (k,) VPLKind
    const float* position;    // (k, 3) position, or unit direction toward the light
    const float* normal;      // (k, 3) emission normal of oriented VPLs (unused otherwise)
    const float* intensity;   // (k, 3) W/sr (omni, oriented) or W/m^2 (directional)
    std::size_t count;
};

struct ShadingParams {
    float min_cos_view;    // clamp of n.v in the specular term
    float min_distance2;   // VPL singularity clamp: d^2 >= this (0 disables), metres^2
};

// Direction toward VPL `j` from point `x`, its distance (infinity for directional VPLs)
// and the geometric term G (1/d^2, cos/d^2 or 1).
struct LightSample {
    Vec3 wi;
    float distance;
    float geometric;
};

// The same for a VPL of `kind` at `p` (position, or unit direction toward the light) with
// emission normal `normal` (oriented VPLs only).
inline LightSample sample_light(VPLKind kind, Vec3 p, Vec3 normal, Vec3 x, const ShadingParams& sp) {
    if (kind == kDirectional) return {p, INFINITY, 1.f};
    const Vec3 d = p - x;
    const float dist2 = dot(d, d);
    const float dist = std::sqrt(dist2);
    if (!(dist > 0.f)) return {{0.f, 0.f, 0.f}, 0.f, 0.f};  // coincident: no direction
    const Vec3 wi = d * (1.f / dist);
    // The cosine divides rather than multiplies 1/d^2, which overflows to inf below
    // d ~ 5e-20 m: inf * 0 would be NaN for a point just behind an oriented VPL.
    const float cosine = kind == kOriented ? fmax(0.f, -dot(normal, wi)) : 1.f;
    return {wi, dist, cosine / fmax(dist2, sp.min_distance2)};
}

inline LightSample sample_vpl(const VPLs& vpls, std::size_t j, Vec3 x, const ShadingParams& sp) {
    const auto kind = static_cast<VPLKind>(vpls.kind[j]);
    const Vec3 normal = kind == kOriented ? load3(vpls.normal + 3 * j) : Vec3{};
    return sample_light(kind, load3(vpls.position + 3 * j), normal, x, sp);
}

// One material, as the shading and the bounds read it.
struct Material {
    Vec3 kd, ks;      // rho_d, k_s
    float exponent;   // Blinn e
    bool glossy;      // k_s > 0 in some channel
};

inline Material material(const Materials& m, int32_t id) {
    const Vec3 ks = load3(m.specular + 3 * id);
    return {load3(m.diffuse + 3 * id), ks, m.exponent[id], max_component(ks) > 0.f};
}

// Material term M = f_r * cos_i (RGB) for unit directions wi (to light) and wo (to viewer);
// `nv` = max(n.wo, min_cos_view), the clamped cos_o.
inline Vec3 material_term(const Material& mat, Vec3 n, Vec3 wi, Vec3 wo, float nv) {
    const float cos_i = dot(n, wi);
    if (!(cos_i > 0.f)) return {0.f, 0.f, 0.f};
    Vec3 result = mat.kd * (cos_i / kPi);
    if (mat.glossy) {
        const Vec3 hv = wi + wo;
        const float hlen = length(hv);
        if (hlen > 0.f) {
            const Vec3 h = hv * (1.f / hlen);
            // Clamped to [0, 1]: normals are unit only to ~1e-7, and (n.h)^e at e = 1e4
            // would otherwise exceed any bound built on cosines <= 1.
            const float nh = fmin(1.f, fmax(0.f, dot(n, h)));
            const float vh = fmax(kMinViewHalfCos, dot(wo, h));
            const float distribution = blinn(mat.exponent, nh);
            const float masking = fmin(1.f, fmin(2.f * nh * nv / vh, 2.f * nh * cos_i / vh));
            result = result + mat.ks * (distribution * masking / (4.f * nv));
        }
    }
    return result;
}

inline float clamped_cos_view(Vec3 n, Vec3 wo, const ShadingParams& sp) { return fmax(sp.min_cos_view, dot(n, wo)); }

inline Vec3 material_term(const Materials& m, int32_t id, Vec3 n, Vec3 wi, Vec3 wo, const ShadingParams& sp) {
    return material_term(material(m, id), n, wi, wo, clamped_cos_view(n, wo, sp));
}

}  // namespace clc
