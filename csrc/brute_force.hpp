// Brute force: every (gather point, VPL) pair with a non-zero unoccluded contribution,
// as one batch of shadow rays for the tracer. The oracle for every approximation.
#pragma once
#include <cstdint>
#include <vector>

#include "shading.hpp"

namespace clc {

struct ShadowRayBatch {
    std::vector<int32_t> point;        // (p,) gather point of each pair
    std::vector<float> contribution;   // (p, 3) unoccluded M * G * I
    std::vector<float> origin;         // (p, 3) offset along the geometric normal
    std::vector<float> direction;      // (p, 3) unit
    std::vector<float> tfar;           // (p,) stops short of the VPL (inf: directional)
};

// Pairs of points [0, n) with VPLs [vpl_begin, vpl_end), in point-major order.
// `ray_offset` is in metres and scales with the scene (see tolerances.py).
ShadowRayBatch all_pairs(const GatherPoints& points, const Materials& materials,
                         const VPLs& vpls, std::size_t vpl_begin, std::size_t vpl_end,
                         const ShadingParams& sp, float ray_offset);

// Sum of the unoccluded pairs' contributions per point, in pair order, in double.
// `occluded` is one byte per pair (NumPy bool). Writes (n_points, 3) into `radiance`.
void accumulate_visible(const int32_t* point, const float* contribution, const uint8_t* occluded,
                        std::size_t pairs, double* radiance, std::size_t n_points);

}  // namespace clc
