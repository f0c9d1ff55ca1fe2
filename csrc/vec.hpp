// Minimal 3-vector used by the core. Plain value type, no dependencies.
#pragma once
#include <cmath>

namespace clc {

struct Vec3 {
    float x = 0.f, y = 0.f, z = 0.f;
};

inline Vec3 load3(const float* p) { return {p[0], p[1], p[2]}; }
inline Vec3 operator+(Vec3 a, Vec3 b) { return {a.x + b.x, a.y + b.y, a.z + b.z}; }
inline Vec3 operator-(Vec3 a, Vec3 b) { return {a.x - b.x, a.y - b.y, a.z - b.z}; }
inline Vec3 operator*(Vec3 a, float s) { return {a.x * s, a.y * s, a.z * s}; }
inline Vec3 operator*(Vec3 a, Vec3 b) { return {a.x * b.x, a.y * b.y, a.z * b.z}; }
inline float dot(Vec3 a, Vec3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
// Branch-free min/max (one instruction each): std::fmin/fmax are library calls unless
// -ffinite-math-only, and the core never feeds them NaN (inputs are checked).
inline float fmax(float a, float b) { return a > b ? a : b; }
inline float fmin(float a, float b) { return a < b ? a : b; }
inline float max_component(Vec3 a) { return fmax(a.x, fmax(a.y, a.z)); }
inline float length(Vec3 a) { return std::sqrt(dot(a, a)); }

}  // namespace clc
