// The only file that includes pybind11: argument checks, conversions and GIL release.
// Every array is checked for dtype, shape and C-contiguity; bad input raises ValueError
// (std::invalid_argument) naming the argument, expected and actual.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <sstream>
#include <stdexcept>
#include <string>
#include <memory>
#include <vector>

#include "brute_force.hpp"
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

// Fetches `group[key]` and checks it is a C-contiguous array of T with the given shape;
// a -1 in `shape` is bound to `count` (the group's element count) on first use.
template <typename T>
const T* field(const py::dict& group, const char* group_name, const char* key,
               std::vector<py::ssize_t> shape, py::ssize_t& count) {
    const std::string name = std::string(group_name) + "['" + key + "']";
    if (!group.contains(key)) throw std::invalid_argument(name + " is missing");
    py::object obj = group[key];
    if (!py::isinstance<py::array>(obj)) throw std::invalid_argument(name + " must be a NumPy array");
    py::array a = obj.cast<py::array>();
    if (count < 0 && !shape.empty() && shape[0] == -1 && a.ndim() >= 1) count = a.shape(0);
    for (auto& d : shape) if (d == -1) d = count;
    bool ok = py::isinstance<py::array_t<T>>(a) && a.ndim() == static_cast<py::ssize_t>(shape.size());
    for (std::size_t d = 0; ok && d < shape.size(); ++d) ok = a.shape(d) == shape[d];
    if (!ok) {
        std::ostringstream s;
        s << name << ": expected " << py::str(py::dtype::of<T>()).cast<std::string>() << " (";
        for (std::size_t d = 0; d < shape.size(); ++d) s << (d ? ", " : "") << shape[d];
        s << (shape.size() == 1 ? ",)" : ")") << ", got " << describe(a);
        throw std::invalid_argument(s.str());
    }
    if (!(a.flags() & py::array::c_style))
        throw std::invalid_argument(name + " must be C-contiguous");
    return static_cast<const T*>(a.data());
}

GatherPoints gather_points(const py::dict& d) {
    py::ssize_t n = -1;
    GatherPoints g{};
    g.position = field<float>(d, "points", "position", {-1, 3}, n);
    g.normal = field<float>(d, "points", "normal", {-1, 3}, n);
    g.geo_normal = field<float>(d, "points", "geo_normal", {-1, 3}, n);
    g.wo = field<float>(d, "points", "wo", {-1, 3}, n);
    g.material = field<int32_t>(d, "points", "material", {-1}, n);
    g.count = static_cast<std::size_t>(n);
    return g;
}

Materials materials(const py::dict& d) {
    py::ssize_t m = -1;
    Materials t{};
    t.diffuse = field<float>(d, "materials", "diffuse", {-1, 3}, m);
    t.specular = field<float>(d, "materials", "specular", {-1, 3}, m);
    t.exponent = field<float>(d, "materials", "exponent", {-1}, m);
    t.count = static_cast<std::size_t>(m);
    return t;
}

VPLs vpls(const py::dict& d) {
    py::ssize_t k = -1;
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
    auto* heap = new std::vector<T>(std::move(v));
    py::capsule owner(heap, [](void* p) { delete static_cast<std::vector<T>*>(p); });
    return py::array_t<T>(shape, heap->data(), owner);
}

py::dict all_pairs_py(const py::dict& points, const py::dict& mats, const py::dict& lights,
                      py::ssize_t vpl_begin, py::ssize_t vpl_end, float min_cos_view,
                      float min_distance2, float ray_offset) {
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

py::array_t<double> accumulate_visible_py(const py::dict& pairs, const py::array& occluded_arr,
                                          py::ssize_t n_points) {
    py::ssize_t p = -1;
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

Tree tree(const py::dict& d, std::size_t index, const VPLs& v) {
    const std::string name = "trees[" + std::to_string(index) + "]";
    py::ssize_t m = -1;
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
    for (py::ssize_t k = 0; k < m; ++k) {
        const bool leaf = t.left[k] < 0;
        const bool ok = leaf ? (t.left[k] == -1 && t.right[k] == -1)
                             : (t.left[k] < k && t.right[k] >= 0 && t.right[k] < k);
        if (!ok) throw std::invalid_argument(name + ": node " + std::to_string(k) + " has invalid children");
        if (t.rep[k] < 0 || static_cast<std::size_t>(t.rep[k]) >= v.count)
            throw std::invalid_argument(name + ": node " + std::to_string(k) + " has representative " +
                                        std::to_string(t.rep[k]) + " outside the VPLs");
    }
    t.kind = static_cast<VPLKind>(v.kind[t.rep[0]]);
    for (py::ssize_t k = 0; k < m; ++k)
        if (v.kind[t.rep[k]] != t.kind)
            throw std::invalid_argument(name + " mixes VPL kinds (node " + std::to_string(k) + ")");
    return t;
}

// Owns the arrays it reads (references to the NumPy objects) and the C++ tile state.
class PyLightcutsTile {
public:
    PyLightcutsTile(py::dict points, py::dict mats, py::dict lights, py::list trees, float error,
                    float floor, int32_t max_cut, float min_cos_view, float min_distance2,
                    float ray_offset, py::array luminance)
        : keep_{points, mats, lights, trees} {
        const GatherPoints g = gather_points(points);
        const Materials m = materials(mats);
        const VPLs v = vpls(lights);
        check_materials_in_range(g, m);
        std::vector<Tree> ts;
        for (std::size_t k = 0; k < trees.size(); ++k) ts.push_back(tree(trees[k].cast<py::dict>(), k, v));
        if (ts.empty()) throw std::invalid_argument("trees: at least one light tree is needed");
        if (!(error >= 0.f && std::isfinite(error))) throw std::invalid_argument("error must be finite and >= 0");
        if (!(floor >= 0.f && std::isfinite(floor))) throw std::invalid_argument("floor must be finite and >= 0");
        if (max_cut < 1) throw std::invalid_argument("max_cut must be >= 1");
        if (!(ray_offset >= 0.f && std::isfinite(ray_offset))) throw std::invalid_argument("ray_offset must be finite and >= 0");
        py::dict wrap;
        wrap["luminance"] = luminance;
        py::ssize_t three = 3;
        const float* w = field<float>(wrap, "argument", "luminance", {3}, three);
        CutParams params{error, floor, max_cut, shading_params(min_cos_view, min_distance2), ray_offset,
                         {w[0], w[1], w[2]}};
        tile_ = std::make_unique<LightcutsTile>(g, m, v, std::move(ts), params);
    }

    py::dict begin() {
        const ShadowRays* r;
        {
            py::gil_scoped_release release;
            r = &tile_->begin();
        }
        return rays(*r);
    }

    py::dict advance(const py::array& occluded) {
        py::dict wrap;
        wrap["occluded"] = occluded;
        py::ssize_t n = static_cast<py::ssize_t>(last_rays_);
        const bool* occ = field<bool>(wrap, "argument", "occluded", {n}, n);
        const ShadowRays* r;
        {
            py::gil_scoped_release release;
            r = &tile_->advance(reinterpret_cast<const uint8_t*>(occ), last_rays_);
        }
        return rays(*r);
    }

    std::size_t active() const { return tile_->active(); }

    py::dict result() const {
        if (tile_->active()) throw std::invalid_argument("result(): the tile still has active points");
        const auto n = static_cast<py::ssize_t>(keep_[0].cast<py::dict>()["material"].cast<py::array>().shape(0));
        py::array_t<double> radiance({n, py::ssize_t(3)}), bound({n, py::ssize_t(3)});
        py::array_t<int32_t> cut(n);
        py::array_t<float> largest(n), threshold(n);
        tile_->radiance(radiance.mutable_data());
        tile_->error_bound(bound.mutable_data());
        tile_->cut_size(cut.mutable_data());
        tile_->largest_error(largest.mutable_data());
        tile_->threshold(threshold.mutable_data());
        py::dict out;
        out["radiance"] = radiance;
        out["error_bound"] = bound;
        out["cut_size"] = cut;
        out["largest_error"] = largest;
        out["threshold"] = threshold;
        return out;
    }

    py::dict counters() const {
        const CutCounters& c = tile_->counters();
        py::dict out;
        out["shadow_rays"] = c.shadow_rays;
        out["bound_evals"] = c.bound_evals;
        out["refinements"] = c.refinements;
        out["time_estimate_s"] = c.estimate_s;
        out["time_error_s"] = c.error_s;
        out["memory_bytes"] = tile_->memory_bytes();
        return out;
    }

private:
    py::dict rays(const ShadowRays& r) {
        last_rays_ = r.size();
        const auto p = static_cast<py::ssize_t>(r.size());
        py::dict out;
        out["origin"] = py::array_t<float>({p, py::ssize_t(3)}, r.origin.data());
        out["direction"] = py::array_t<float>({p, py::ssize_t(3)}, r.direction.data());
        out["tfar"] = py::array_t<float>({p}, r.tfar.data());
        return out;
    }

    std::vector<py::object> keep_;
    std::unique_ptr<LightcutsTile> tile_;
    std::size_t last_rays_ = 0;
};

}  // namespace

PYBIND11_MODULE(_core, mod) {
    mod.doc() = "coherent_lightcuts core: shading kernels and cut refinement (C++).";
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
    py::class_<PyLightcutsTile>(mod, "LightcutsTile", R"doc(Per-point Lightcuts over a tile of gather points.

Usage: rays = tile.begin(); while tile.active: rays = tile.advance(occluded(rays));
then tile.result() and tile.counters(). Rays are dicts of origin (p, 3), direction (p, 3)
and tfar (p,) float32; `occluded` is (p,) bool for the last rays returned.)doc")
        .def(py::init<py::dict, py::dict, py::dict, py::list, float, float, int32_t, float, float, float, py::array>(),
             py::arg("points"), py::arg("materials"), py::arg("vpls"), py::arg("trees"), py::arg("error"),
             py::arg("floor"), py::arg("max_cut"), py::arg("min_cos_view"), py::arg("min_distance2"),
             py::arg("ray_offset"), py::arg("luminance"))
        .def("begin", &PyLightcutsTile::begin)
        .def("advance", &PyLightcutsTile::advance, py::arg("occluded"))
        .def_property_readonly("active", &PyLightcutsTile::active)
        .def("result", &PyLightcutsTile::result)
        .def("counters", &PyLightcutsTile::counters);
}
