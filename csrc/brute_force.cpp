#include "brute_force.hpp"

#include <algorithm>
#include <cmath>

namespace clc {

ShadowRayBatch all_pairs(const GatherPoints& points, const Materials& materials,
                         const VPLs& vpls, std::size_t vpl_begin, std::size_t vpl_end,
                         const ShadingParams& sp, float ray_offset) {
    ShadowRayBatch batch;
    const std::size_t capacity = points.count * (vpl_end - vpl_begin);
    batch.point.reserve(capacity);
    batch.contribution.reserve(3 * capacity);
    batch.origin.reserve(3 * capacity);
    batch.direction.reserve(3 * capacity);
    batch.tfar.reserve(capacity);
    for (std::size_t i = 0; i < points.count; ++i) {
        const Vec3 x = load3(points.position + 3 * i);
        const Vec3 n = load3(points.normal + 3 * i);
        const Vec3 wo = load3(points.wo + 3 * i);
        const Vec3 origin = x + load3(points.geo_normal + 3 * i) * ray_offset;
        const int32_t mat = points.material[i];
        for (std::size_t j = vpl_begin; j < vpl_end; ++j) {
            const LightSample s = sample_vpl(vpls, j, x, sp);
            if (!(s.geometric > 0.f)) continue;
            const Vec3 m = material_term(materials, mat, n, s.wi, wo, sp);
            const Vec3 c = m * load3(vpls.intensity + 3 * j) * s.geometric;
            if (!(max_component(c) > 0.f)) continue;
            Vec3 dir = s.wi;
            float tfar = INFINITY;
            if (vpls.kind[j] != kDirectional) {
                // Aim from the offset origin; stop `ray_offset` short of the VPL, which
                // lies on a surface that would otherwise occlude its own light.
                const Vec3 d = load3(vpls.position + 3 * j) - origin;
                const float len = length(d);
                if (!(len > 0.f)) continue;
                dir = d * (1.f / len);
                tfar = fmax(0.f, len - ray_offset);
            }
            batch.point.push_back(static_cast<int32_t>(i));
            batch.contribution.insert(batch.contribution.end(), {c.x, c.y, c.z});
            batch.origin.insert(batch.origin.end(), {origin.x, origin.y, origin.z});
            batch.direction.insert(batch.direction.end(), {dir.x, dir.y, dir.z});
            batch.tfar.push_back(tfar);
        }
    }
    return batch;
}

void accumulate_visible(const int32_t* point, const float* contribution, const uint8_t* occluded,
                        std::size_t pairs, double* radiance, std::size_t n_points) {
    std::fill(radiance, radiance + 3 * n_points, 0.0);
    for (std::size_t p = 0; p < pairs; ++p) {
        if (occluded[p]) continue;
        double* out = radiance + 3 * static_cast<std::size_t>(point[p]);
        for (int c = 0; c < 3; ++c) out[c] += contribution[3 * p + c];
    }
}

}  // namespace clc
