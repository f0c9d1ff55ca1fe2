// The only file that includes pybind11: argument checks, conversions and GIL release.
// Every array is checked for dtype, shape and C-contiguity (and copied if unaligned), and the
// values the renderer's entry points (the tiles, brute force) rely on (finite, ordered, in
// range, trees that hold their VPLs); bad input raises ValueError (std::invalid_argument)
// naming the argument, expected and actual. The tests' hooks of single bounds
// (bound_terms, box_cos_bound) check the points and materials, not the clusters or boxes:
// they evaluate whatever bounds they are given.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <cfloat>
#include <climits>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <sstream>
#include <stdexcept>
#include <string>
#include <type_traits>
#include <memory>
#include <vector>

#include "brute_force.hpp"
#include "block.hpp"
#include "cut.hpp"

namespace py = pybind11;
using namespace clc;

namespace {

std::string describe(const py::array& a) {
    std::ostringstream s;
    s << py::str(a.dtype()).cast<std::string>() << " (";
    for (py::ssize_t d = 0; d < a.ndim(); ++d) s << (d ? ", " : "") << a.shape(d);
    s << (a.ndim() == 1 ? ",)" : ")");
    return s.str();
}

// A group's row count, bound by the first of its arrays read (which the others' errors name).
struct Rows {
    py::ssize_t n = -1;
    std::string by;
    operator py::ssize_t() const { return n; }
};

// Fetches `group[key]` and checks it is a C-contiguous array of T with the given shape; a -1
// in `shape` is bound to `rows` (the group's element count) on first use. An unaligned array
// is replaced in `group` by an aligned copy.
template <typename T>
const T* field(const py::dict& group, const char* group_name, const char* key,
               std::vector<py::ssize_t> shape, Rows& rows) {
    // ("argument": an array passed alone, named by its parameter.)
    const std::string name =
        std::strcmp(group_name, "argument") == 0 ? std::string(key) : std::string(group_name) + "['" + key + "']";
    if (!group.contains(key)) throw std::invalid_argument(name + " is missing");
    py::object obj = group[key];
    if (!py::isinstance<py::array>(obj)) throw std::invalid_argument(name + " must be a NumPy array");
    py::array a = obj.cast<py::array>();
    const bool bound = !shape.empty() && shape[0] == -1;
    if (bound && rows.n < 0 && a.ndim() >= 1) rows = {a.shape(0), name};
    for (auto& d : shape) if (d == -1) d = rows.n;
    bool ok = py::isinstance<py::array_t<T>>(a) && a.ndim() == static_cast<py::ssize_t>(shape.size());
    for (std::size_t d = 0; ok && d < shape.size(); ++d) ok = a.shape(d) == shape[d];
    if (!ok) {
        std::ostringstream s;
        s << name << ": expected " << py::str(py::dtype::of<T>()).cast<std::string>() << " (";
        for (std::size_t d = 0; d < shape.size(); ++d) s << (d ? ", " : "") << (shape[d] < 0 ? "n" : std::to_string(shape[d]));
        s << (shape.size() == 1 ? ",)" : ")") << ", got " << describe(a);
        if (bound && rows.n >= 0 && rows.by != name && a.ndim() >= 1 && a.shape(0) != rows.n)
            s << " (as many rows as " << rows.by << ")";
        throw std::invalid_argument(s.str());
    }
    if (!(a.flags() & py::array::c_style))
        throw std::invalid_argument(name + " must be C-contiguous");
    if (a.size() && reinterpret_cast<std::uintptr_t>(a.data()) % alignof(T)) {
        // An unpickled array (a Dask worker's) may start anywhere in its buffer, and the core
        // reads through T pointers: it reads an aligned copy, which `group` (a dict of the
        // binding's own, see own()) keeps alive.
        py::array_t<T> copy(std::vector<py::ssize_t>(a.shape(), a.shape() + a.ndim()));
        std::memcpy(copy.mutable_data(), a.data(), static_cast<std::size_t>(a.nbytes()));
        group[key] = copy;
        return copy.data();
    }
    return static_cast<const T*>(a.data());
}

// The same for a shape of fixed rows.
template <typename T>
const T* field(const py::dict& group, const char* group_name, const char* key, std::vector<py::ssize_t> shape,
               py::ssize_t rows) {
    Rows fixed{rows, ""};
    return field<T>(group, group_name, key, std::move(shape), fixed);
}

// The name of `value`'s type, for messages ("list", "NoneType").
std::string type_name(const py::handle& value) {
    return py::str(py::type::of(value).attr("__name__")).cast<std::string>();
}

// A shallow copy of a dict of arrays. The core keeps raw pointers into the arrays, so
// every entry point reads them from, and tiles keep, a dict of their own: replacing an
// entry of the caller's dict (while the GIL is released, or while a tile lives) would
// otherwise free an array still in use. Not a dict: a TypeError naming the argument.
py::dict own(const py::object& d, const std::string& name) {
    if (!py::isinstance<py::dict>(d))
        throw py::type_error(name + " must be a dict of arrays, got " + type_name(d));
    PyObject* copy = PyDict_Copy(d.ptr());
    if (!copy) throw py::error_already_set();
    return py::reinterpret_steal<py::dict>(copy);
}

// Rows of `width` floats: every value finite (and >= 0 if `non_negative`), else a
// ValueError naming the row. The bounds hold for such input only (0 <= estimate <= U needs
// non-negative albedos and intensities); O(n), beside work that is at least as large.
void check_values(const float* p, std::size_t rows, std::size_t width, const std::string& name,
                  bool non_negative) {
    const float lo = non_negative ? 0.f : -FLT_MAX;
    int bad = 0;  // a branch-free pass (it vectorises); the second one only names the row
    for (std::size_t i = 0; i < rows * width; ++i) bad |= !(p[i] >= lo) | !(p[i] <= FLT_MAX);
    for (std::size_t i = 0; bad && i < rows * width; ++i)
        if (!(p[i] >= lo && p[i] <= FLT_MAX))
            throw std::invalid_argument(name + "[" + std::to_string(i / width) + "] holds " + std::to_string(p[i]) +
                                        (non_negative ? ": must be finite and >= 0" : ": must be finite"));
}

// Unit vectors (rows of 3 floats: every row, or those whose `kinds` entry is `kind`): the
// shading and the bounds take them as such, and a normal of length 2 would double a
// point's radiance. The slack on the squared length, 1e-4 (|v| within 1 ± 5e-5), is ~1,000
// times the error of a vector normalised in float64 and stored in float32 (~6e-8), and far
// below a scale that would show in an image.
constexpr float kUnitSlack = 1e-4f;
void check_unit(const float* p, std::size_t count, const std::string& name, const uint8_t* kinds = nullptr,
                uint8_t kind = 0) {
    for (std::size_t i = 0; i < count; ++i) {
        if (kinds && kinds[i] != kind) continue;
        const float x = p[3 * i], y = p[3 * i + 1], z = p[3 * i + 2];
        const float length2 = x * x + y * y + z * z;
        if (!(std::fabs(length2 - 1.f) <= kUnitSlack))
            throw std::invalid_argument(name + "[" + std::to_string(i) + "] has length " +
                                        std::to_string(std::sqrt(length2)) + ": must be a unit vector");
    }
}

// Pixel coordinates: a block or square of them is found by division, which for negative
// ones would fold x = -1 onto x = 1.
void check_pixels(const int32_t* x, const int32_t* y, py::ssize_t n) {
    for (py::ssize_t i = 0; i < n; ++i)
        if (x[i] < 0 || y[i] < 0) throw std::invalid_argument("pixel_x and pixel_y must be >= 0");
}

// Scalar arguments: a TypeError or a ValueError naming the argument, where pybind11's own
// conversion would print the whole signature (with every array's repr).
std::string shown(const py::handle& value) {
    std::string repr = py::repr(value).cast<std::string>();
    if (repr.size() > 60) repr = repr.substr(0, 57) + "...";
    return type_name(value) + " " + repr;
}

// An integer in [lo, hi] (Python and NumPy integers; not bool).
long long integer_arg(const py::object& value, const char* name, long long lo, long long hi, const char* type = "") {
    const auto not_an_integer = [&] { return py::type_error(std::string(name) + " must be an integer, got " + shown(value)); };
    if (py::isinstance<py::bool_>(value) || py::isinstance<py::array>(value) || !PyIndex_Check(value.ptr()))
        throw not_an_integer();
    const py::int_ v = py::reinterpret_steal<py::int_>(PyNumber_Index(value.ptr()));
    if (!v) {
        PyErr_Clear();
        throw not_an_integer();
    }
    int overflow = 0;
    const long long x = PyLong_AsLongLongAndOverflow(v.ptr(), &overflow);
    if (overflow == 0 && x >= lo && x <= hi) return x;
    const std::string got = py::repr(v).cast<std::string>();
    if (overflow < 0 || (overflow == 0 && x < lo))
        throw std::invalid_argument(std::string(name) + " must be >= " + std::to_string(lo) + ", got " + got);
    throw std::invalid_argument(std::string(name) + " must be <= " + std::to_string(hi) + type + ", got " + got);
}

// One held in int32 (the core's cut sizes and block sides).
int32_t int32_arg(const py::object& value, const char* name, int32_t lo) {
    return static_cast<int32_t>(integer_arg(value, name, lo, INT32_MAX, " (int32)"));
}

// A real number (Python and NumPy floats and integers; not bool, str or an array), as float32:
// the callers check the ranges they need (a value beyond float32 is inf).
float float_arg(const py::object& value, const char* name) {
    const bool a_bool = py::isinstance<py::bool_>(value) || type_name(value) == "bool";  // (NumPy's)
    if (a_bool || py::isinstance<py::array>(value) || py::isinstance<py::str>(value) ||
        !(PyFloat_Check(value.ptr()) || PyIndex_Check(value.ptr()) || py::hasattr(value, "__float__")))
        throw py::type_error(std::string(name) + " must be a number, got " + shown(value));
    const double x = PyFloat_AsDouble(value.ptr());
    if (x == -1.0 && PyErr_Occurred()) {
        const bool overflow = PyErr_ExceptionMatches(PyExc_OverflowError);
        PyErr_Clear();
        if (overflow) throw std::invalid_argument(std::string(name) + " is beyond float64, got " + shown(value));
        throw py::type_error(std::string(name) + " must be a number, got " + shown(value));
    }
    return static_cast<float>(x);
}

GatherPoints gather_points(const py::dict& d) {
    Rows n;
    GatherPoints g{};
    g.position = field<float>(d, "points", "position", {-1, 3}, n);
    g.normal = field<float>(d, "points", "normal", {-1, 3}, n);
    g.geo_normal = field<float>(d, "points", "geo_normal", {-1, 3}, n);
    g.wo = field<float>(d, "points", "wo", {-1, 3}, n);
    g.material = field<int32_t>(d, "points", "material", {-1}, n);
    g.count = static_cast<std::size_t>(n);
    check_values(g.position, g.count, 3, "points['position']", false);
    check_values(g.normal, g.count, 3, "points['normal']", false);
    check_values(g.geo_normal, g.count, 3, "points['geo_normal']", false);
    check_values(g.wo, g.count, 3, "points['wo']", false);
    check_unit(g.normal, g.count, "points['normal']");
    check_unit(g.geo_normal, g.count, "points['geo_normal']");
    check_unit(g.wo, g.count, "points['wo']");
    return g;
}

Materials materials(const py::dict& d) {
    Rows m;
    Materials t{};
    t.diffuse = field<float>(d, "materials", "diffuse", {-1, 3}, m);
    t.specular = field<float>(d, "materials", "specular", {-1, 3}, m);
    t.exponent = field<float>(d, "materials", "exponent", {-1}, m);
    t.count = static_cast<std::size_t>(m);
    check_values(t.diffuse, t.count, 3, "materials['diffuse']", true);
    check_values(t.specular, t.count, 3, "materials['specular']", true);
    check_values(t.exponent, t.count, 1, "materials['exponent']", true);
    return t;
}

VPLs vpls(const py::dict& d) {
    Rows k;
    VPLs v{};
    v.kind = field<uint8_t>(d, "vpls", "kind", {-1}, k);
    v.position = field<float>(d, "vpls", "position", {-1, 3}, k);
    v.normal = field<float>(d, "vpls", "normal", {-1, 3}, k);
    v.intensity = field<float>(d, "vpls", "intensity", {-1, 3}, k);
    v.count = static_cast<std::size_t>(k);
    for (std::size_t j = 0; j < v.count; ++j)
        if (v.kind[j] > kDirectional)
            throw std::invalid_argument("vpls['kind'][" + std::to_string(j) + "] = " +
                                        std::to_string(v.kind[j]) + " is not 0, 1 or 2");
    check_values(v.position, v.count, 3, "vpls['position']", false);
    check_values(v.normal, v.count, 3, "vpls['normal']", false);
    check_values(v.intensity, v.count, 3, "vpls['intensity']", true);
    check_unit(v.normal, v.count, "vpls['normal'] (an oriented VPL's)", v.kind, kOriented);
    check_unit(v.position, v.count, "vpls['position'] (a directional VPL's direction)", v.kind, kDirectional);
    return v;
}

void check_materials_in_range(const GatherPoints& g, const Materials& m) {
    for (std::size_t i = 0; i < g.count; ++i)
        if (g.material[i] < 0 || static_cast<std::size_t>(g.material[i]) >= m.count)
            throw std::invalid_argument("points['material'][" + std::to_string(i) + "] = " +
                                        std::to_string(g.material[i]) + " is outside [0, " +
                                        std::to_string(m.count) + ")");
}

ShadingParams shading_params(float min_cos_view, float min_distance2) {
    if (!(min_cos_view > 0.f && min_cos_view <= 1.f))
        throw std::invalid_argument("min_cos_view must be in (0, 1], got " + std::to_string(min_cos_view));
    if (!(min_distance2 >= 0.f && std::isfinite(min_distance2)))
        throw std::invalid_argument("min_distance2 must be finite and >= 0, got " + std::to_string(min_distance2));
    return {min_cos_view, min_distance2};
}

// Moves a std::vector into a NumPy array without copying.
template <typename T>
py::array_t<T> to_numpy(std::vector<T>&& v, std::vector<py::ssize_t> shape) {
    auto heap = std::make_unique<std::vector<T>>(std::move(v));
    py::capsule owner(heap.get(), [](void* p) { delete static_cast<std::vector<T>*>(p); });
    T* data = heap.release()->data();  // the capsule owns the vector once it exists
    return py::array_t<T>(shape, data, owner);
}

py::dict all_pairs_py(const py::object& points_arg, const py::object& mats_arg, const py::object& lights_arg,
                      const py::object& vpl_begin_arg,
                      const py::object& vpl_end_arg, const py::object& min_cos_view_arg,
                      const py::object& min_distance2_arg, const py::object& ray_offset_arg) {
    const long long vpl_begin = integer_arg(vpl_begin_arg, "vpl_begin", LLONG_MIN, LLONG_MAX);
    const long long vpl_end = integer_arg(vpl_end_arg, "vpl_end", LLONG_MIN, LLONG_MAX);
    const float min_cos_view = float_arg(min_cos_view_arg, "min_cos_view");
    const float min_distance2 = float_arg(min_distance2_arg, "min_distance2");
    const float ray_offset = float_arg(ray_offset_arg, "ray_offset");
    const py::dict points = own(points_arg, "points"), mats = own(mats_arg, "materials");
    const py::dict lights = own(lights_arg, "vpls");
    const GatherPoints g = gather_points(points);
    const Materials m = materials(mats);
    const VPLs v = vpls(lights);
    check_materials_in_range(g, m);
    const ShadingParams sp = shading_params(min_cos_view, min_distance2);
    if (vpl_begin < 0 || vpl_end < vpl_begin || static_cast<std::size_t>(vpl_end) > v.count)
        throw std::invalid_argument("VPL range [" + std::to_string(vpl_begin) + ", " +
                                    std::to_string(vpl_end) + ") is outside [0, " +
                                    std::to_string(v.count) + "]");
    if (!(ray_offset >= 0.f && std::isfinite(ray_offset)))
        throw std::invalid_argument("ray_offset must be finite and >= 0");
    ShadowRayBatch b;
    {
        py::gil_scoped_release release;
        b = all_pairs(g, m, v, vpl_begin, vpl_end, sp, ray_offset);
    }
    const auto p = static_cast<py::ssize_t>(b.point.size());
    py::dict out;
    out["point"] = to_numpy(std::move(b.point), {p});
    out["contribution"] = to_numpy(std::move(b.contribution), {p, 3});
    out["origin"] = to_numpy(std::move(b.origin), {p, 3});
    out["direction"] = to_numpy(std::move(b.direction), {p, 3});
    out["tfar"] = to_numpy(std::move(b.tfar), {p});
    return out;
}

py::array_t<double> accumulate_visible_py(const py::object& pairs_arg, const py::object& occluded_arr,
                                          py::ssize_t n_points) {
    const py::dict pairs = own(pairs_arg, "pairs");
    Rows p;
    const int32_t* point = field<int32_t>(pairs, "pairs", "point", {-1}, p);
    const float* contribution = field<float>(pairs, "pairs", "contribution", {-1, 3}, p);
    py::dict wrap;
    wrap["occluded"] = occluded_arr;
    const bool* occluded = field<bool>(wrap, "argument", "occluded", {p}, p);
    if (n_points < 0) throw std::invalid_argument("n_points must be >= 0");
    for (py::ssize_t k = 0; k < p; ++k)
        if (point[k] < 0 || point[k] >= n_points)
            throw std::invalid_argument("pairs['point'][" + std::to_string(k) + "] = " +
                                        std::to_string(point[k]) + " is outside [0, n_points)");
    py::array_t<double> radiance({n_points, static_cast<py::ssize_t>(3)});
    double* out = radiance.mutable_data();
    {
        py::gil_scoped_release release;
        accumulate_visible(point, contribution, reinterpret_cast<const uint8_t*>(occluded),
                           static_cast<std::size_t>(p), out, static_cast<std::size_t>(n_points));
    }
    return radiance;
}

// Slack of the cone checks, radians. A stored cone's cosine is rounded down to float32, which
// near 1 widens a small cone by up to 3.5e-4 rad: a child's may stick out of its parent's by
// that much and still be the builder's (light_tree.py). The check is for trees made wrong.
constexpr double kConeSlack = 1e-3;

// Does the cone (axis a, cos ca) hold the cone (b, cb)? The angle between the axes (atan2 of
// the cross and dot products: exact for near-parallel axes of any length) plus b's half-angle
// is at most a's. A leaf's cone (cos 1) is its VPL's normal; cos -1 holds everything.
bool cone_holds(const float* a, float ca, const float* b, float cb) {
    if (ca <= -1.f) return true;
    const double ax = a[0], ay = a[1], az = a[2], bx = b[0], by = b[1], bz = b[2];
    const double cx = ay * bz - az * by, cy = az * bx - ax * bz, cz = ax * by - ay * bx;
    const double d = std::atan2(std::sqrt(cx * cx + cy * cy + cz * cz), ax * bx + ay * by + az * bz);
    return d + std::acos(std::clamp(double(cb), -1.0, 1.0)) <= std::acos(std::clamp(double(ca), -1.0, 1.0)) + kConeSlack;
}

// Relative slack of a node's intensity against its children's sum: each is its VPLs' sum
// rounded once to float32 (light_tree.py sums in float64), so they differ by ~1.5 float32
// ulps of the sum.
constexpr double kSumSlack = 1e-6;

// Is internal node k's intensity its children's sum? (Else a cut that stops at it estimates
// and bounds some other light: a root of intensity 0 gave a black image, bound 0.)
bool sums_children(const Tree& t, std::size_t k) {
    for (int c = 0; c < 3; ++c) {
        const double sum = double(t.intensity[3 * t.left[k] + c]) + double(t.intensity[3 * t.right[k] + c]);
        if (!(std::fabs(double(t.intensity[3 * k + c]) - sum) <= kSumSlack * sum)) return false;
    }
    return true;
}

// What the bounds rely on, as light_tree.py builds it: each VPL in one leaf of one tree
// (`seen` is shared by a forest's trees), with its own intensity, inside the leaf's box and,
// for an oriented VPL, with its normal in the leaf's cone; every box and cone inside its
// parent's, and every intensity its children's sum. (A VPL's position is its unit direction
// for a directional one.) Else a bound could be below the light it bounds.
void check_tree_bounds(const Tree& t, const VPLs& v, const std::string& name, std::vector<uint8_t>& seen) {
    const auto node = [&name](std::size_t k) { return name + ": node " + std::to_string(k); };
    const auto inside = [&t](std::size_t outer, const float* lo, const float* hi) {
        for (int c = 0; c < 3; ++c)
            if (!(t.box_min[3 * outer + c] <= lo[c] && hi[c] <= t.box_max[3 * outer + c])) return false;
        return true;
    };
    const bool oriented = t.kind == kOriented;
    for (std::size_t k = 0; k < t.count; ++k) {
        if (t.left[k] >= 0) {
            for (const int32_t child : {t.left[k], t.right[k]}) {
                const auto c = static_cast<std::size_t>(child);
                if (!inside(k, t.box_min + 3 * c, t.box_max + 3 * c))
                    throw std::invalid_argument(node(k) + "'s box does not hold its child " + std::to_string(child) + "'s");
                if (oriented && !cone_holds(t.cone_axis + 3 * k, t.cone_cos[k], t.cone_axis + 3 * c, t.cone_cos[c]))
                    throw std::invalid_argument(node(k) + "'s cone does not hold its child " + std::to_string(child) + "'s");
            }
            if (!sums_children(t, k))
                throw std::invalid_argument(node(k) + "'s intensity is not the sum of its children's");
            continue;
        }
        const auto j = static_cast<std::size_t>(t.rep[k]);
        const std::string vpl = "[" + std::to_string(j) + "]";
        if (seen[j]++) throw std::invalid_argument(node(k) + ": the VPL vpls" + vpl + " is in two leaves");
        const float* p = v.position + 3 * j;
        if (!inside(k, p, p)) throw std::invalid_argument(node(k) + "'s box does not hold vpls['position']" + vpl);
        for (int c = 0; c < 3; ++c)
            if (t.intensity[3 * k + c] != v.intensity[3 * j + c])
                throw std::invalid_argument(node(k) + "'s intensity is not vpls['intensity']" + vpl);
        if (oriented && !cone_holds(t.cone_axis + 3 * k, t.cone_cos[k], v.normal + 3 * j, 1.f))
            throw std::invalid_argument(node(k) + "'s cone does not hold vpls['normal']" + vpl);
    }
}

Tree tree(const py::dict& d, std::size_t index, const VPLs& v, std::vector<uint8_t>& seen) {
    const std::string name = "trees[" + std::to_string(index) + "]";
    Rows m;
    Tree t{};
    t.left = field<int32_t>(d, name.c_str(), "left", {-1}, m);
    t.right = field<int32_t>(d, name.c_str(), "right", {-1}, m);
    t.rep = field<int32_t>(d, name.c_str(), "rep", {-1}, m);
    t.intensity = field<float>(d, name.c_str(), "intensity", {-1, 3}, m);
    t.box_min = field<float>(d, name.c_str(), "box_min", {-1, 3}, m);
    t.box_max = field<float>(d, name.c_str(), "box_max", {-1, 3}, m);
    t.cone_axis = field<float>(d, name.c_str(), "cone_axis", {-1, 3}, m);
    t.cone_cos = field<float>(d, name.c_str(), "cone_cos", {-1}, m);
    t.count = static_cast<std::size_t>(m);
    if (m < 1) throw std::invalid_argument(name + " has no nodes");
    // The layout of light_tree.py: leaves first, children before their parent, one parent
    // for every node but the root (the last node), and each internal node's representative
    // exactly one of its children's (so a leaf below it): the engines reuse that child's
    // estimate.
    std::vector<uint8_t> parents(static_cast<std::size_t>(m), 0);
    py::ssize_t first_internal = -1;
    const auto node = [&name](py::ssize_t k) { return name + ": node " + std::to_string(k); };  // for messages
    for (py::ssize_t k = 0; k < m; ++k) {
        const bool leaf = t.left[k] < 0;
        const bool ok = leaf ? (t.left[k] == -1 && t.right[k] == -1)
                             : (t.left[k] < k && t.right[k] >= 0 && t.right[k] < k);
        if (!ok) throw std::invalid_argument(node(k) + " has invalid children");
        if (leaf && first_internal >= 0)
            throw std::invalid_argument(node(k) + " is a leaf after the internal node " + std::to_string(first_internal) +
                                        " (leaves come first)");
        if (!leaf && first_internal < 0) first_internal = k;
        if (t.rep[k] < 0 || static_cast<std::size_t>(t.rep[k]) >= v.count)
            throw std::invalid_argument(node(k) + " has representative " + std::to_string(t.rep[k]) + " outside the VPLs");
        if (k == 0) t.kind = static_cast<VPLKind>(v.kind[t.rep[0]]);
        if (v.kind[t.rep[k]] != t.kind)
            throw std::invalid_argument(name + " mixes VPL kinds (node " + std::to_string(k) + ")");
        if (leaf) continue;
        for (const int32_t child : {t.left[k], t.right[k]})
            if (++parents[child] > 1)
                throw std::invalid_argument(node(child) + " has more than one parent");
        if (t.rep[k] != t.rep[t.left[k]] && t.rep[k] != t.rep[t.right[k]])
            throw std::invalid_argument(node(k) + " has representative " + std::to_string(t.rep[k]) +
                                        ", neither child's (" + std::to_string(t.rep[t.left[k]]) + ", " +
                                        std::to_string(t.rep[t.right[k]]) + ")");
        if (t.rep[t.left[k]] == t.rep[t.right[k]])  // one VPL below both: leaves repeat it
            throw std::invalid_argument(node(k) + ": both children have representative " +
                                        std::to_string(t.rep[t.left[k]]) + " (a VPL in two leaves)");
    }
    for (py::ssize_t k = 0; k + 1 < m; ++k)
        if (!parents[k])
            throw std::invalid_argument(node(k) + " has no parent (the root is the last node, the only one without a parent)");
    check_values(t.intensity, t.count, 3, name + "['intensity']", true);
    check_values(t.box_min, t.count, 3, name + "['box_min']", false);
    check_values(t.box_max, t.count, 3, name + "['box_max']", false);
    check_values(t.cone_axis, t.count, 3, name + "['cone_axis']", false);
    int bad = 0;  // as in check_values: a branch-free pass, then one to name the node
    for (std::size_t i = 0; i < 3 * t.count; ++i) bad |= !(t.box_min[i] <= t.box_max[i]);
    for (std::size_t k = 0; k < t.count; ++k) bad |= !(t.cone_cos[k] >= -1.f) | !(t.cone_cos[k] <= 1.f);
    for (std::size_t k = 0; bad && k < t.count; ++k) {
        for (int c = 0; c < 3; ++c)
            if (!(t.box_min[3 * k + c] <= t.box_max[3 * k + c]))
                throw std::invalid_argument(name + "['box_min'][" + std::to_string(k) + "] exceeds its box_max");
        if (!(t.cone_cos[k] >= -1.f && t.cone_cos[k] <= 1.f))
            throw std::invalid_argument(name + "['cone_cos'][" + std::to_string(k) + "] holds " +
                                        std::to_string(t.cone_cos[k]) + ": must be in [-1, 1]");
    }
    check_tree_bounds(t, v, name, seen);
    return t;
}

// Bounds of every (point, cluster) pair, for tests against their NumPy twins.
py::dict bound_terms_py(const py::object& points_arg, const py::object& mats_arg, const py::object& clusters_arg,
                        float min_cos_view, float min_distance2) {
    const py::dict points = own(points_arg, "points"), mats = own(mats_arg, "materials");
    const py::dict clusters = own(clusters_arg, "clusters");
    const GatherPoints g = gather_points(points);
    const Materials m = materials(mats);
    check_materials_in_range(g, m);
    Rows c;
    const uint8_t* kind = field<uint8_t>(clusters, "clusters", "kind", {-1}, c);
    const float* lo = field<float>(clusters, "clusters", "box_min", {-1, 3}, c);
    const float* hi = field<float>(clusters, "clusters", "box_max", {-1, 3}, c);
    const float* axis = field<float>(clusters, "clusters", "cone_axis", {-1, 3}, c);
    const float* cone = field<float>(clusters, "clusters", "cone_cos", {-1}, c);
    for (py::ssize_t k = 0; k < c; ++k)
        if (kind[k] > kDirectional) throw std::invalid_argument("clusters['kind'] must be 0, 1 or 2");
    const ShadingParams sp = shading_params(min_cos_view, min_distance2);
    const auto n = static_cast<py::ssize_t>(g.count);
    py::array_t<float> material({n, c.n, py::ssize_t(3)}), geometric({n, c.n});
    float* mo = material.mutable_data();
    float* go = geometric.mutable_data();
    {
        py::gil_scoped_release release;
        for (py::ssize_t i = 0; i < n; ++i)
            for (py::ssize_t k = 0; k < c; ++k) {
                const ClusterBounds cb = cluster_bounds(static_cast<VPLKind>(kind[k]), {load3(lo + 3 * k), load3(hi + 3 * k)},
                                                        load3(axis + 3 * k), cone[k]);
                const Vec3 x = load3(g.position + 3 * i);
                const Vec3 mb = material_bound(m, g.material[i], load3(g.normal + 3 * i), load3(g.wo + 3 * i), cb, x, sp);
                float* out = mo + 3 * (i * c + k);
                out[0] = mb.x; out[1] = mb.y; out[2] = mb.z;
                go[i * c + k] = geometric_bound(cb, x, sp);
            }
    }
    py::dict out;
    out["material"] = material;
    out["geometric"] = geometric;
    return out;
}

py::array_t<float> box_cos_bound_py(const py::object& box_min, const py::object& box_max, const py::object& axis,
                                    bool four) {
    py::dict d;
    d["box_min"] = box_min;
    d["box_max"] = box_max;
    d["axis"] = axis;
    Rows c;
    const float* lo = field<float>(d, "argument", "box_min", {-1, 3}, c);
    const float* hi = field<float>(d, "argument", "box_max", {-1, 3}, c);
    const float* ax = field<float>(d, "argument", "axis", {-1, 3}, c);
    py::array_t<float> out(c);
    float* o = out.mutable_data();
    py::ssize_t k = 0;
    for (; four && k + 4 <= c; k += 4) {  // as the Lightcuts engine bounds two children
        Box b[4];
        Frame f[4];
        const Box* bp[4];
        const Frame* fp[4];
        for (int j = 0; j < 4; ++j) {
            b[j] = {load3(lo + 3 * (k + j)), load3(hi + 3 * (k + j))};
            f[j] = frame(load3(ax + 3 * (k + j)));
            bp[j] = &b[j];
            fp[j] = &f[j];
        }
        box_cos_bound4(bp, fp, o + k);
    }
    for (; k < c; ++k) o[k] = box_cos_bound({load3(lo + 3 * k), load3(hi + 3 * k)}, load3(ax + 3 * k));
    return out;
}

// The tiles' settings, each checked by name.
CutParams cut_params(const py::object& error_arg, const py::object& floor_arg, int32_t max_cut,
                     const py::object& min_cos_view, const py::object& min_distance2,
                     const py::object& ray_offset_arg, const py::object& luminance) {
    const float error = float_arg(error_arg, "error"), floor = float_arg(floor_arg, "floor");
    const float ray_offset = float_arg(ray_offset_arg, "ray_offset");
    const ShadingParams shading =
        shading_params(float_arg(min_cos_view, "min_cos_view"), float_arg(min_distance2, "min_distance2"));
    if (!(error >= 0.f && std::isfinite(error))) throw std::invalid_argument("error must be finite and >= 0");
    if (!(floor >= 0.f && std::isfinite(floor))) throw std::invalid_argument("floor must be finite and >= 0");
    if (max_cut < 1) throw std::invalid_argument("max_cut must be >= 1");
    if (!(ray_offset >= 0.f && std::isfinite(ray_offset)))
        throw std::invalid_argument("ray_offset must be finite and >= 0");
    py::dict wrap;
    wrap["luminance"] = luminance;
    py::ssize_t three = 3;
    const float* w = field<float>(wrap, "argument", "luminance", {3}, three);
    check_values(w, 1, 3, "luminance", true);
    if (!(w[0] > 0.f || w[1] > 0.f || w[2] > 0.f))  // (every error would be 0: each cut its roots)
        throw std::invalid_argument("luminance: at least one weight must be > 0, got 0, 0, 0");
    return {error, floor, max_cut, shading, ray_offset, {w[0], w[1], w[2]}};
}

const LightcutsTile& per_point(const LightcutsTile& t) { return t; }
const LightcutsTile& per_point(const CoherentTile& t) { return t.cuts(); }
LightcutsTile& per_point(LightcutsTile& t) { return t; }
LightcutsTile& per_point(CoherentTile& t) { return t.cuts(); }

// The Python face of a tile engine (LightcutsTile or CoherentTile): owns references to the
// NumPy arrays the engine reads, runs its waves with the GIL released, and returns results.
// One call at a time (the engine is not thread-safe and waves run without the GIL), and
// none once a wave has failed (it left the engine half-way): both are RuntimeErrors.
template <typename Engine>
class PyTile {
public:
    PyTile(std::vector<py::object> keep, std::unique_ptr<Engine> engine, py::ssize_t n)
        : keep_(std::move(keep)), engine_(std::move(engine)), n_(n) {}

    py::dict begin() {
        const Use use(*this);
        begun_ = true;  // (again: every point restarts)
        return rays(wave("begin()", [this]() -> const ShadowRays& { return engine_->begin(); }));
    }

    py::dict advance(const py::object& occluded) {
        const Use use(*this);
        if (!begun_) throw std::invalid_argument("advance(): call begin() first");
        py::dict wrap;
        wrap["occluded"] = occluded;
        py::ssize_t n = static_cast<py::ssize_t>(last_rays_);
        const auto* occ = reinterpret_cast<const uint8_t*>(field<bool>(wrap, "argument", "occluded", {n}, n));
        return rays(wave("advance()", [&]() -> const ShadowRays& { return engine_->advance(occ, last_rays_); }));
    }

    std::size_t active() const {
        const Use use(*this);
        return engine_->active();
    }

    py::dict result() const {
        const Use use(*this);
        finished("result()");
        const LightcutsTile& t = per_point(*engine_);
        py::array_t<double> radiance({n_, py::ssize_t(3)}), bound({n_, py::ssize_t(3)});
        py::array_t<int32_t> cut(n_);
        py::array_t<float> largest(n_), threshold(n_);
        t.radiance(radiance.mutable_data());
        t.errors(bound.mutable_data(), largest.mutable_data());
        t.cut_size(cut.mutable_data());
        t.threshold(threshold.mutable_data());
        py::dict out;
        out["radiance"] = radiance;
        out["error_bound"] = bound;
        out["cut_size"] = cut;
        out["largest_error"] = largest;
        out["threshold"] = threshold;
        return out;
    }

    // LightcutsTile::entries_three_ways (tests): keys (3, 2) float32 and uppers (3, 2, 3) of
    // clusters a, b at `point`, by entries(), entry() and the scalar bounds.
    py::dict entries_three_ways(py::ssize_t point, int32_t a, int32_t b, std::array<float, 3> mgv_a,
                                std::array<float, 3> mgv_b) {
        const Use use(*this);
        LightcutsTile& t = per_point(*engine_);
        if (point < 0 || point >= n_) throw std::invalid_argument("point " + std::to_string(point) + " out of range");
        for (int32_t id : {a, b})
            if (id < 0 || static_cast<std::size_t>(id) >= t.forest().size())
                throw std::invalid_argument("node " + std::to_string(id) + " out of range");
        CutEntry e[6];
        t.entries_three_ways(static_cast<std::size_t>(point), a, {mgv_a[0], mgv_a[1], mgv_a[2]}, b,
                             {mgv_b[0], mgv_b[1], mgv_b[2]}, e);
        py::array_t<float> keys({py::ssize_t(3), py::ssize_t(2)}), uppers({py::ssize_t(3), py::ssize_t(2), py::ssize_t(3)});
        for (int k = 0; k < 6; ++k) {
            keys.mutable_data()[k] = e[k].key;
            const float u[3] = {e[k].upper.x, e[k].upper.y, e[k].upper.z};
            std::copy(u, u + 3, uppers.mutable_data() + 3 * k);
        }
        py::dict out;
        out["keys"] = keys;
        out["uppers"] = uppers;
        return out;
    }

    // LightcutsTile::needs (tests): its answer and whether it evaluated the cluster's bound
    // (counters unchanged).
    py::dict needs(py::ssize_t point, int32_t node, std::array<float, 3> mgv, float threshold) {
        const Use use(*this);
        LightcutsTile& t = per_point(*engine_);
        if (point < 0 || point >= n_) throw std::invalid_argument("point " + std::to_string(point) + " out of range");
        if (node < 0 || static_cast<std::size_t>(node) >= t.forest().size())
            throw std::invalid_argument("node " + std::to_string(node) + " out of range");
        const int64_t evals = t.counters_mut().bound_evals;
        py::dict out;
        out["needs"] = t.needs(static_cast<std::size_t>(point), node, {mgv[0], mgv[1], mgv[2]}, threshold);
        out["bound_evaluated"] = t.counters_mut().bound_evals != evals;
        t.counters_mut().bound_evals = evals;
        return out;
    }

    // LightcutsTile::shade4_each_way (tests): M*G (4, 4, 3), ray directions (4, 4, 3) and tfar
    // (4, 4) float32 of a node's representative at four points, by shade4(), point by point and
    // from a diffuse block's rows in four lanes and in eight.
    py::dict shade4_each_way(std::array<py::ssize_t, 4> points, int32_t node) {
        const Use use(*this);
        const LightcutsTile& t = per_point(*engine_);
        std::size_t i[4];
        for (int j = 0; j < 4; ++j) {
            if (points[j] < 0 || points[j] >= n_)
                throw std::invalid_argument("point " + std::to_string(points[j]) + " out of range");
            i[j] = static_cast<std::size_t>(points[j]);
        }
        if (node < 0 || static_cast<std::size_t>(node) >= t.forest().size())
            throw std::invalid_argument("node " + std::to_string(node) + " out of range");
        Shading4 s[4];
        t.shade4_each_way(i, node, s);
        py::array_t<float> mg({py::ssize_t(4), py::ssize_t(4), py::ssize_t(3)}),
            dir({py::ssize_t(4), py::ssize_t(4), py::ssize_t(3)}), tfar({py::ssize_t(4), py::ssize_t(4)});
        for (int w = 0; w < 4; ++w)
            for (int j = 0; j < 4; ++j) {
                for (int c = 0; c < 3; ++c) {
                    mg.mutable_data()[(w * 4 + j) * 3 + c] = s[w].mg[c][j];
                    dir.mutable_data()[(w * 4 + j) * 3 + c] = s[w].dir[c][j];
                }
                tfar.mutable_data()[w * 4 + j] = s[w].tfar[j];
            }
        py::dict out;
        out["mg"] = mg;
        out["dir"] = dir;
        out["tfar"] = tfar;
        return out;
    }

    // result()'s error_bound and largest_error from LightcutsTile::errors_point_by_point (tests).
    py::dict error_maps_point_by_point() const {
        const Use use(*this);
        finished("_error_maps_point_by_point()");
        py::array_t<double> bound({n_, py::ssize_t(3)});
        py::array_t<float> largest(n_);
        per_point(*engine_).errors_point_by_point(bound.mutable_data(), largest.mutable_data());
        py::dict out;
        out["error_bound"] = bound;
        out["largest_error"] = largest;
        return out;
    }

    // The clusters left on the final cuts that are not leaves, as (point, tree, node), and
    // from_block: 1 where the point's bound of it is its block's (a shared cut's).
    py::dict remaining() const {
        const Use use(*this);
        finished("remaining()");
        std::vector<int32_t> point, tree, node;
        std::vector<uint8_t> from_block;
        per_point(*engine_).remaining(point, tree, node, from_block);
        const auto k = static_cast<py::ssize_t>(point.size());
        py::dict out;
        out["point"] = to_numpy(std::move(point), {k});
        out["tree"] = to_numpy(std::move(tree), {k});
        out["node"] = to_numpy(std::move(node), {k});
        out["from_block"] = to_numpy(std::move(from_block), {k}).attr("astype")("bool");
        return out;
    }

    py::dict counters() const {
        const Use use(*this);
        const CutCounters c = engine_->counters();  // a Coherent tile adds its blocks' split
        py::dict out;
        out["shadow_rays"] = c.shadow_rays;
        out["bound_evals"] = c.bound_evals;
        out["refinements"] = c.refinements;
        out["time_estimate_s"] = c.estimate_s;
        out["time_error_s"] = c.error_s;
        out["memory_bytes"] = per_point(*engine_).memory_bytes();
        if constexpr (std::is_same_v<Engine, CoherentTile>) {
            const BlockStats& b = engine_->block_stats();
            out["cubemaps_built"] = b.cubemaps_built;
            out["blocks_refined"] = b.blocks_refined;
            out["blocks_split"] = b.blocks_split;
            out["points_handed_off"] = b.points_handed_off;
            out["block_memory_bytes"] = b.block_memory_max;
        }
        return out;
    }

    // Fig. 1 and Table II (optimal) data of a Lightcuts tile; see common_refinements.
    py::dict regions(const py::object& pixel_x, const py::object& pixel_y, const py::object& sides_arg) const {
        static_assert(std::is_same_v<Engine, LightcutsTile>, "regions() is bound for Lightcuts tiles only");
        const Use use(*this);
        finished("regions()");
        if (!engine_->tracking())
            throw std::invalid_argument("regions(): the tile was made without track_refinements=True");
        py::dict px;
        px["pixel_x"] = pixel_x;
        px["pixel_y"] = pixel_y;
        py::ssize_t n = n_;
        const int32_t* x = field<int32_t>(px, "argument", "pixel_x", {n}, n);
        const int32_t* y = field<int32_t>(px, "argument", "pixel_y", {n}, n);
        check_pixels(x, y, n);
        if (!py::isinstance<py::list>(sides_arg) && !py::isinstance<py::tuple>(sides_arg))
            throw py::type_error("sides must be a list of block sides, got " + type_name(sides_arg));
        std::vector<int32_t> sides;
        for (const py::handle side : sides_arg) sides.push_back(int32_arg(py::reinterpret_borrow<py::object>(side), "sides", 1));
        const auto l = static_cast<py::ssize_t>(sides.size());
        py::array_t<int32_t> common({n_, l});
        py::array_t<uint64_t> hash(n_);
        engine_->common_refinements(x, y, sides, common.mutable_data(), hash.mutable_data());
        py::dict out;
        out["common"] = common;
        out["cut_hash"] = hash;
        return out;
    }

    // (n, levels) cut size of each point when it left its last block of side >= level.
    py::dict built_before_split() const {
        const Use use(*this);
        finished("built_before_split()");
        const auto& levels = engine_->levels();
        std::vector<int32_t> built = engine_->built_before_split();
        const auto l = static_cast<py::ssize_t>(levels.size());
        py::dict out;
        out["levels"] = to_numpy(std::vector<int32_t>(levels), {l});
        out["built"] = to_numpy(std::move(built), {n_, l});
        return out;
    }

    // CoherentTile::block_uppers_of (tests): U_B (len(nodes), 3) float32 of global nodes `nodes`
    // over one block of the tile's points `points` (distinct, at least one).
    py::array_t<float> block_uppers(const std::vector<int64_t>& points, const std::vector<int64_t>& nodes) {
        const Use use(*this);
        if (points.empty()) throw std::invalid_argument("points: a block needs at least one point");
        std::vector<uint32_t> pts;
        for (int64_t p : points) {
            if (p < 0 || p >= n_) throw std::invalid_argument("point " + std::to_string(p) + " out of range");
            pts.push_back(static_cast<uint32_t>(p));
        }
        std::vector<uint32_t> sorted = pts;
        std::sort(sorted.begin(), sorted.end());
        if (std::adjacent_find(sorted.begin(), sorted.end()) != sorted.end())
            throw std::invalid_argument("points: each at most once");
        std::vector<int32_t> ids;
        for (int64_t node : nodes) {
            if (node < 0 || static_cast<std::size_t>(node) >= engine_->cuts().forest().size())
                throw std::invalid_argument("node " + std::to_string(node) + " out of range");
            ids.push_back(static_cast<int32_t>(node));
        }
        std::vector<float> out;
        for (const Vec3& u : engine_->block_uppers_of(pts, ids)) out.insert(out.end(), {u.x, u.y, u.z});
        return to_numpy(std::move(out), {static_cast<py::ssize_t>(ids.size()), 3});
    }

private:
    // Results exist once the waves have run: begun, and no point active.
    void finished(const char* name) const {
        if (!begun_) throw std::invalid_argument(std::string(name) + ": call begin() and run the waves first");
        if (engine_->active()) throw std::invalid_argument(std::string(name) + ": the tile still has active points");
    }

    // Holds the tile for one call, or throws: another thread holds it, or a wave failed.
    class Use {
    public:
        explicit Use(const PyTile& tile) : tile_(tile) {
            if (tile_.busy_.exchange(true)) throw std::runtime_error("tile is in use by another thread");
            if (!tile_.failed_.empty()) {
                tile_.busy_ = false;
                throw std::runtime_error("tile is unusable after an error in " + tile_.failed_ + "; make a new tile");
            }
        }
        ~Use() { tile_.busy_ = false; }
        Use(const Use&) = delete;
        Use& operator=(const Use&) = delete;

    private:
        const PyTile& tile_;
    };

    // Runs a wave of the engine with the GIL released. An exception out of it (bad_alloc, an
    // engine's own check) leaves the engine half-way through the wave: the tile is failed.
    template <typename Wave>
    const ShadowRays& wave(const char* name, Wave&& run) {
        py::gil_scoped_release release;
        try {
            return run();
        } catch (const std::exception& e) {
            failed_ = std::string(name) + ": " + e.what();
            throw;
        } catch (...) {
            failed_ = std::string(name) + ": an unknown exception";
            throw;
        }
    }

    py::dict rays(const ShadowRays& r) {
        last_rays_ = r.size();
        const auto p = static_cast<py::ssize_t>(r.size());
        py::dict out;
        // Read-only views that keep the wave's buffers alive: the engine writes its next wave
        // into fresh ones while these are held (ShadowRays::clear), so nothing is copied here.
        const auto view = [p](const ShadowRays::Buffer& buffer, std::vector<py::ssize_t> shape) {
            py::array_t<float> a;
            if (p == 0) {  // nothing to share (and no buffer set to pin)
                a = py::array_t<float>(std::move(shape));
            } else {
                py::capsule owner(new ShadowRays::Buffer(buffer),
                                  [](void* b) { delete static_cast<ShadowRays::Buffer*>(b); });
                a = py::array_t<float>(std::move(shape), buffer.get(), owner);
            }
            a.attr("flags").attr("writeable") = false;
            return a;
        };
        out["origin"] = view(r.origin_buffer(), {p, py::ssize_t(3)});
        out["direction"] = view(r.direction_buffer(), {p, py::ssize_t(3)});
        out["tfar"] = view(r.tfar_buffer(), {p});
        return out;
    }

    std::vector<py::object> keep_;
    std::unique_ptr<Engine> engine_;
    py::ssize_t n_;
    std::size_t last_rays_ = 0;
    bool begun_ = false;
    mutable std::atomic<bool> busy_{false};
    std::string failed_;  // the first failed wave and its error
};

// The trees, read from `kept` (filled with a copy of each tree's dict, see own()).
std::vector<Tree> trees_of(const py::list& trees, const VPLs& v, py::list& kept) {
    std::vector<Tree> ts;
    std::vector<uint8_t> seen(v.count, 0);  // each VPL in one leaf of one tree
    for (std::size_t k = 0; k < trees.size(); ++k) {
        py::object item = trees[k];
        if (!py::isinstance<py::dict>(item))
            throw std::invalid_argument("trees[" + std::to_string(k) + "] must be a dict of arrays, got " +
                                        type_name(item));
        kept.append(own(item, "trees[" + std::to_string(k) + "]"));
        ts.push_back(tree(kept[k].cast<py::dict>(), k, v, seen));
    }
    if (ts.empty()) throw std::invalid_argument("trees: at least one light tree is needed");
    for (std::size_t j = 0; j < v.count; ++j)  // (else it would be left out of every cut, unseen)
        if (!seen[j]) throw std::invalid_argument("trees: vpls[" + std::to_string(j) + "] is in no tree");
    return ts;
}

// Light trees packed once (forest.hpp) for every tile of a render: the tiles share it,
// read-only, on any thread, and skip the trees' checks and packing. It copies what it needs.
struct PyForest {
    std::shared_ptr<const Forest> forest;
    std::size_t vpls;          // the number of VPLs it was built over
    py::dict arrays;           // their arrays, as given (a tile given these same ones is not compared)
};

constexpr const char* kVPLKeys[] = {"kind", "position", "normal", "intensity"};

PyForest make_forest(const py::object& lights_arg, const py::object& trees) {
    if (!py::isinstance<py::list>(trees)) throw py::type_error("trees must be a list of dicts, got " + type_name(trees));
    const py::dict lights = own(lights_arg, "vpls");
    const VPLs v = vpls(lights);
    py::list kept;
    const std::vector<Tree> ts = trees_of(trees.cast<py::list>(), v, kept);
    std::shared_ptr<const Forest> forest;
    {
        py::gil_scoped_release release;
        forest = std::make_shared<const Forest>(ts, v);
    }
    return {std::move(forest), v.count, lights};
}

// Are the VPL arrays of `lights` the very objects the forest was built over?
bool same_arrays(const PyForest& f, const py::dict& lights) {
    for (const char* key : kVPLKeys)
        if (!lights.contains(key) || !f.arrays.contains(key) || !lights[key].is(f.arrays[key])) return false;
    return true;
}

// The trees a tile factory was given: a Forest (checked against the VPLs), or a list of
// dicts of arrays, packed for this tile alone.
std::shared_ptr<const Forest> forest_of(const py::object& trees, const py::dict& lights, const VPLs& v) {
    if (py::isinstance<PyForest>(trees)) {
        const PyForest& f = trees.cast<const PyForest&>();
        if (f.vpls != v.count)
            throw std::invalid_argument("trees: a Forest of " + std::to_string(f.vpls) + " VPLs for tiles of " +
                                        std::to_string(v.count));
        // Other arrays are compared with the VPLs it holds (a render's tiles get its own: O(1)).
        const int64_t other = same_arrays(f, lights) ? -1 : f.forest->first_other_vpl(v);
        if (other >= 0)
            throw std::invalid_argument("trees: a Forest built over other VPLs: vpls[" + std::to_string(other) +
                                        "] is not the one it was built with (its kind, position, normal or intensity)");
        return f.forest;
    }
    if (!py::isinstance<py::list>(trees))
        throw std::invalid_argument("trees must be a list of dicts of arrays or a Forest, got " + type_name(trees));
    py::list kept;
    return std::make_shared<const Forest>(trees_of(trees.cast<py::list>(), v, kept), v);
}

// What every tile engine reads: copies of the argument dicts that the tile owns (the engine
// keeps pointers into their arrays) and their validated views.
struct TileInputs {
    py::dict points, mats, lights;
    GatherPoints g;
    Materials m;
    VPLs v;
};

TileInputs tile_inputs(const py::object& points, const py::object& mats, const py::object& lights) {
    TileInputs in{own(points, "points"), own(mats, "materials"), own(lights, "vpls"), {}, {}, {}};
    in.g = gather_points(in.points);
    in.m = materials(in.mats);
    in.v = vpls(in.lights);
    check_materials_in_range(in.g, in.m);
    return in;
}

std::unique_ptr<PyTile<LightcutsTile>> make_lightcuts_tile(const py::object& points, const py::object& mats,
                                                           const py::object& lights,
                                                           py::object trees, const py::object& error,
                                                           const py::object& floor, const py::object& max_cut,
                                                           const py::object& min_cos_view,
                                                           const py::object& min_distance2,
                                                           const py::object& ray_offset, const py::object& luminance,
                                                           bool track_refinements) {
    const int32_t cut = int32_arg(max_cut, "max_cut", 1);
    const TileInputs in = tile_inputs(points, mats, lights);
    std::shared_ptr<const Forest> forest = forest_of(trees, in.lights, in.v);
    const CutParams params = cut_params(error, floor, cut, min_cos_view, min_distance2, ray_offset, luminance);
    auto engine = std::make_unique<LightcutsTile>(in.g, in.m, std::move(forest), params);
    if (track_refinements) engine->track_refinements();
    return std::make_unique<PyTile<LightcutsTile>>(std::vector<py::object>{in.points, in.mats, in.lights},
                                                   std::move(engine), static_cast<py::ssize_t>(in.g.count));
}

std::unique_ptr<PyTile<CoherentTile>> make_coherent_tile(const py::object& points, const py::object& pixel_x,
                                                         const py::object& pixel_y, const py::object& mats,
                                                         const py::object& lights,
                                                         py::object trees, const py::object& error,
                                                         const py::object& floor, const py::object& max_cut_arg,
                                                         const py::object& block_arg, const py::object& min_points_arg,
                                                         const py::object& min_cos_view,
                                                         const py::object& min_distance2,
                                                         const py::object& ray_offset, const py::object& luminance,
                                                         bool cubemaps, const py::object& min_block_arg) {
    const int32_t max_cut = int32_arg(max_cut_arg, "max_cut", 1), block = int32_arg(block_arg, "block", 1);
    const int32_t min_points = int32_arg(min_points_arg, "min_points", 1);
    const int32_t min_block = int32_arg(min_block_arg, "min_block", 1);
    const TileInputs in = tile_inputs(points, mats, lights);
    std::shared_ptr<const Forest> forest = forest_of(trees, in.lights, in.v);
    py::dict px;
    px["pixel_x"] = pixel_x;
    px["pixel_y"] = pixel_y;
    py::ssize_t n = static_cast<py::ssize_t>(in.g.count);
    const int32_t* x = field<int32_t>(px, "argument", "pixel_x", {n}, n);
    const int32_t* y = field<int32_t>(px, "argument", "pixel_y", {n}, n);
    check_pixels(x, y, n);
    auto engine = std::make_unique<CoherentTile>(
        in.g, x, y, in.m, std::move(forest),
        cut_params(error, floor, max_cut, min_cos_view, min_distance2, ray_offset, luminance), block, min_points,
        cubemaps, min_block);
    return std::make_unique<PyTile<CoherentTile>>(std::vector<py::object>{in.points, px, in.mats, in.lights},
                                                  std::move(engine), n);
}

// The methods both tile engines share.
template <typename Engine>
py::class_<PyTile<Engine>> bind_tile(py::module_& mod, const char* name, const char* doc) {
    using T = PyTile<Engine>;
    return std::move(py::class_<T>(mod, name, doc)
                         .def("begin", &T::begin)
                         .def("advance", &T::advance, py::arg("occluded"))
                         .def_property_readonly("active", &T::active)
                         .def("result", &T::result)
                         .def("_error_maps_point_by_point", &T::error_maps_point_by_point)
                         .def("_entries_three_ways", &T::entries_three_ways, py::arg("point"), py::arg("a"),
                              py::arg("b"), py::arg("mgv_a"), py::arg("mgv_b"))
                         .def("_needs", &T::needs, py::arg("point"), py::arg("node"), py::arg("mgv"),
                              py::arg("threshold"))
                         .def("_shade4_each_way", &T::shade4_each_way, py::arg("points"), py::arg("node"))
                         .def("remaining", &T::remaining)
                         .def("counters", &T::counters));
}

}  // namespace

// The build's name (CMakeLists.txt): _core_baseline, or _core_v3 for x86-64-v3.
#ifndef CLC_MODULE
#define CLC_MODULE _core_baseline
#endif

PYBIND11_MODULE(CLC_MODULE, mod) {
    mod.doc() = "coherent_lightcuts core: shading kernels and cut refinement (C++).";
#ifdef __AVX2__
    mod.attr("build") = "x86-64-v3";  // compiled for it (CMakeLists.txt): AVX2, VEX encoding
#else
    mod.attr("build") = "baseline";
#endif
#ifdef CLC_SSE2
    mod.attr("simd") = "sse2";  // the bounds' lanes (bounds.hpp)
#else
    mod.attr("simd") = "none";
#endif
    mod.def("all_pairs", &all_pairs_py, py::arg("points"), py::arg("materials"), py::arg("vpls"),
            py::arg("vpl_begin"), py::arg("vpl_end"), py::arg("min_cos_view"),
            py::arg("min_distance2"), py::arg("ray_offset"),
            R"doc(Shadow rays and unoccluded contributions of every (point, VPL) pair.

Pairs with zero contribution (light behind the surface or the emitter) are skipped.
Returns a dict: point (p,) int32, contribution (p, 3) float32, origin (p, 3) float32,
direction (p, 3) float32, tfar (p,) float32. Point-major order, VPLs ascending.)doc");
    mod.def("accumulate_visible", &accumulate_visible_py, py::arg("pairs"), py::arg("occluded"),
            py::arg("n_points"),
            R"doc(Radiance (n_points, 3) float64: the sum, in pair order, of the contributions of
the pairs (``all_pairs`` output) whose shadow ray is not occluded ((p,) bool).)doc");
    mod.def("bound_terms", &bound_terms_py, py::arg("points"), py::arg("materials"), py::arg("clusters"),
            py::arg("min_cos_view"), py::arg("min_distance2"),
            R"doc(Upper bounds for every (point, cluster) pair: material (n, c, 3) and geometric (n, c),
float32. `clusters` holds kind (c,) uint8, box_min, box_max, cone_axis (c, 3), cone_cos (c,).)doc");
    mod.def("box_cos_bound", &box_cos_bound_py, py::arg("box_min"), py::arg("box_max"), py::arg("axis"),
            py::arg("four") = false,
            R"doc(Upper bound of cos(angle(axis, v)) over every v in each box: (c,) float32. four: four boxes
at a time, as the Lightcuts engine bounds a refinement's two children (the same floats).)doc");
    const char* tile_doc = R"doc(A tile of gather points refined in waves of shadow rays.

Usage: rays = tile.begin(); while tile.active: rays = tile.advance(occluded(rays));
then tile.result(), tile.counters() and tile.remaining(). Rays are dicts of origin (p, 3),
direction (p, 3) and tfar (p,) float32; `occluded` is (p,) bool for the last rays returned.
The tile copies the points, materials, VPLs and trees as it is made; it holds the arrays it
was given (replacing entries of the caller's dicts is safe) and reads a coherent tile's pixel
coordinates until it is freed: those must not be modified in place meanwhile. One thread at a
time: a call while another thread is in begin() or advance() (which run without the GIL) is a
RuntimeError, and so is every call once begin() or advance() has raised.)doc";
    py::class_<PyForest>(mod, "Forest", R"doc(Light trees packed once for every tile of a render (``forest``).

Pass it as the ``trees`` of ``lightcuts_tile`` and ``coherent_tile``: the tiles share it,
read-only, on any thread. It holds its own copy of what it needs from the trees and VPLs, so
a tile takes it only with those VPLs: the same arrays (not changed since), or equal ones.)doc")
        .def_property_readonly("vpls", [](const PyForest& f) { return f.vpls; })
        .def_property_readonly("nodes", [](const PyForest& f) { return f.forest->size(); })
        .def_property_readonly("memory_bytes", [](const PyForest& f) { return f.forest->memory_bytes(); });
    mod.def("forest", &make_forest, py::arg("vpls"), py::arg("trees"),
            "The trees (a list of dicts of arrays, checked as a tile checks them) packed for the tiles: a Forest.");
    bind_tile<LightcutsTile>(mod, "LightcutsTile", tile_doc)
        .def("regions", &PyTile<LightcutsTile>::regions, py::arg("pixel_x"), py::arg("pixel_y"), py::arg("sides"));
    bind_tile<CoherentTile>(mod, "CoherentTile", tile_doc)
        .def("built_before_split", &PyTile<CoherentTile>::built_before_split)
        .def("_block_uppers", &PyTile<CoherentTile>::block_uppers, py::arg("points"), py::arg("nodes"));
    mod.def("lightcuts_tile", &make_lightcuts_tile, py::arg("points"), py::arg("materials"), py::arg("vpls"),
            py::arg("trees"), py::arg("error"), py::arg("floor"), py::arg("max_cut"), py::arg("min_cos_view"),
            py::arg("min_distance2"), py::arg("ray_offset"), py::arg("luminance"),
            py::arg("track_refinements") = false,
            "Per-point Lightcuts over a tile of gather points (see LightcutsTile).");
    mod.def("coherent_tile", &make_coherent_tile, py::arg("points"), py::arg("pixel_x"), py::arg("pixel_y"),
            py::arg("materials"), py::arg("vpls"), py::arg("trees"), py::arg("error"), py::arg("floor"),
            py::arg("max_cut"), py::arg("block"), py::arg("min_points"), py::arg("min_cos_view"),
            py::arg("min_distance2"), py::arg("ray_offset"), py::arg("luminance"), py::arg("cubemaps") = false,
            py::arg("min_block") = 1,
            "Coherent Lightcuts over a tile of gather points: blocks of block x block pixels, split no narrower "
            "than min_block (see CoherentTile).");
}
