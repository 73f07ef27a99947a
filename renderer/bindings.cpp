/// @file bindings.cpp
/// @brief The one binding file: checks dtype/shape, releases the GIL, calls the C++ core.
#include <cmath>

#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/array.h>
#include <nanobind/stl/string.h>
#include <tbb/parallel_for.h>

#include <array>
#include <map>
#include <string>
#include <type_traits>
#include <vector>

#include "sdfbake/bake.h"
#include "sdfbake/framing.h"
#include "sdfbake/grid.h"
#include "sdfbake/obj_read.h"
#include "sdfbake/quantize.h"
#include "sdfbake/reference.h"
#include "sdfbake/winding.h"
#include "sdfbake/tracer.h"
#include "sdfbake/vdb_io.h"

namespace nb = nanobind;
using namespace nb::literals;

// ---- Shared helpers: numpy arrays in and out (every section may use them) -----------------
namespace {

/// Any read-only CPU array; dtype, shape and contiguity are checked by `require_array`.
using AnyArray = nb::ndarray<nb::ro, nb::device::cpu>;

template <typename T> const char* dtype_label() {
    if constexpr (std::is_same_v<T, float>) return "float32";
    else if constexpr (std::is_same_v<T, double>) return "float64";
    else if constexpr (std::is_same_v<T, int32_t>) return "int32";
    else if constexpr (std::is_same_v<T, int64_t>) return "int64";
    else if constexpr (std::is_same_v<T, uint8_t>) return "uint8";
    else if constexpr (std::is_same_v<T, uint16_t>) return "uint16";
    else return "?";
}

constexpr nb::dlpack::dtype kFloat16{uint8_t(nb::dlpack::dtype_code::Float), 16, 1};

std::string shape_text(const AnyArray& a) {
    std::string s = "(";
    for (size_t i = 0; i < a.ndim(); ++i) s += (i ? ", " : "") + std::to_string(a.shape(i));
    return s + (a.ndim() == 1 ? ",)" : ")");
}

/// Casts `obj` to a C-contiguous CPU array; `what` names it in errors. `shape`: -1 = any.
/// Raises TypeError (not an array, wrong dtype, not contiguous) or ValueError (shape).
AnyArray require_array(nb::handle obj, const std::string& what,
                       std::initializer_list<nb::dlpack::dtype> dtypes, const char* dtype_names,
                       std::initializer_list<int64_t> shape) {
    AnyArray a;
    if (!nb::try_cast(obj, a, false))
        throw nb::type_error((what + ": expected a numpy array, got " +
                              nb::cast<std::string>(nb::str(obj.type()))).c_str());
    bool dtype_ok = false;
    for (const auto& d : dtypes) dtype_ok = dtype_ok || a.dtype() == d;
    if (!dtype_ok)
        throw nb::type_error((what + ": expected dtype " + dtype_names + " (got a " +
                              std::to_string(a.dtype().bits) + "-bit array of another type)").c_str());
    bool shape_ok = a.ndim() == shape.size();
    size_t i = 0;
    for (int64_t s : shape) {
        if (shape_ok && s >= 0 && int64_t(a.shape(i)) != s) shape_ok = false;
        ++i;
    }
    if (!shape_ok) {
        std::string want = "(";
        i = 0;
        for (int64_t s : shape) want += (i++ ? ", " : "") + (s < 0 ? std::string("*") : std::to_string(s));
        throw nb::value_error((what + ": expected shape " + want + (shape.size() == 1 ? ",)" : ")") +
                               ", got " + shape_text(a)).c_str());
    }
    int64_t expected = 1;
    for (size_t d = 0; d < a.ndim(); ++d)
        if (a.shape(d) == 0) return a;  // no elements: nothing to be out of order (strides arbitrary)
    for (size_t d = a.ndim(); d-- > 0;) {
        if (a.shape(d) > 1 && a.stride(d) != expected)
            throw nb::type_error((what + ": expected a C-contiguous array (use np.ascontiguousarray)").c_str());
        expected *= int64_t(a.shape(d));
    }
    return a;
}

template <typename T>
AnyArray require_array(nb::handle obj, const std::string& what, std::initializer_list<int64_t> shape) {
    return require_array(obj, what, {nb::dtype<T>()}, dtype_label<T>(), shape);
}

/// The faces F (#F by 3, checked by require_array) as indices, each checked to lie in [0, nv).
template <typename I>
const I* require_indices(const AnyArray& F, int64_t nv) {
    const I* f = static_cast<const I*>(F.data());
    for (size_t i = 0; i < 3 * size_t(F.shape(0)); ++i)
        if (f[i] < 0 || int64_t(f[i]) >= nv) throw nb::value_error("F: vertex index out of range");
    return f;
}

/// A GridView plus the arrays it borrows (kept alive, so the view is valid with the GIL off).
struct BorrowedGrid {
    sdfbake::GridView view;
    std::vector<AnyArray> arrays;
};

/// Builds a GridView (docs/FORMAT.md) from a dict of numpy arrays keyed by tensor name
/// (tile_child, tile_value, node_child, node_value, brick_data, brick_offset, brick_scale;
/// node_coord is not needed). `bits` follows brick_data's dtype (uint8 → 8, uint16 → 16).
/// validate: run GridView::validate here (render does its own, once per TraceCache).
BorrowedGrid grid_view_from_arrays(const nb::dict& tensors, int resolution, double voxel_size,
                                   const std::array<double, 3>& origin, bool validate = true) {
    if (resolution <= 0 || resolution % sdfbake::kBrickCells != 0)
        throw nb::value_error(("resolution must be a positive multiple of 8, got " +
                               std::to_string(resolution)).c_str());
    auto get = [&](const char* name) -> nb::handle {
        if (!tensors.contains(name))
            throw nb::value_error((std::string("grid tensors: missing '") + name + "'").c_str());
        return tensors[name];
    };
    const int64_t t = (resolution / sdfbake::kBrickCells + sdfbake::kTileBricks - 1) / sdfbake::kTileBricks;
    BorrowedGrid g;
    auto& v = g.view;
    v.resolution = resolution;
    v.tiles = int(t);
    v.voxel_size = voxel_size;
    for (int ax = 0; ax < 3; ++ax) v.origin[ax] = origin[ax];
    AnyArray tile_child = require_array<int32_t>(get("tile_child"), "tile_child", {t, t, t});
    AnyArray tile_value = require_array<float>(get("tile_value"), "tile_value", {t, t, t});
    AnyArray node_child = require_array<int32_t>(get("node_child"), "node_child", {-1, 8, 8, 8});
    const int64_t nodes = int64_t(node_child.shape(0));
    AnyArray node_value = require_array(get("node_value"), "node_value",
                                        {kFloat16, nb::dtype<uint16_t>()}, "float16",
                                        {nodes, 8, 8, 8});
    AnyArray brick_data = require_array(get("brick_data"), "brick_data",
                                        {nb::dtype<uint8_t>(), nb::dtype<uint16_t>()},
                                        "uint8 or uint16", {-1, 9, 9, 9});
    const int64_t bricks = int64_t(brick_data.shape(0));
    AnyArray brick_offset = require_array<float>(get("brick_offset"), "brick_offset", {bricks});
    AnyArray brick_scale = require_array<float>(get("brick_scale"), "brick_scale", {bricks});
    v.n_nodes = int(nodes);
    v.n_bricks = int(bricks);
    v.bits = brick_data.dtype().bits;
    v.tile_child = static_cast<const int32_t*>(tile_child.data());
    v.tile_value = static_cast<const float*>(tile_value.data());
    v.node_child = static_cast<const int32_t*>(node_child.data());
    v.node_value = static_cast<const uint16_t*>(node_value.data());
    v.brick_data = brick_data.data();
    v.brick_offset = static_cast<const float*>(brick_offset.data());
    v.brick_scale = static_cast<const float*>(brick_scale.data());
    g.arrays = {tile_child, tile_value, node_child, node_value, brick_data, brick_offset, brick_scale};
    if (validate)
        if (const std::string problem = v.validate(); !problem.empty())
            throw nb::value_error(("grid tensors: " + problem).c_str());
    return g;
}

/// A numpy array that owns `values` (moved into the capsule, freed with the array).
template <typename T>
nb::ndarray<nb::numpy, T> to_numpy(std::vector<T>&& values, std::initializer_list<size_t> shape) {
    auto* owner = new std::vector<T>(std::move(values));
    if (owner->empty()) owner->reserve(1);  // a valid data pointer for a zero-size array
    nb::capsule capsule(owner, [](void* p) noexcept { delete static_cast<std::vector<T>*>(p); });
    return nb::ndarray<nb::numpy, T>(owner->data(), shape, capsule);
}

nb::dict string_dict(const std::map<std::string, std::string>& values) {
    nb::dict d;
    for (const auto& kv : values) d[kv.first.c_str()] = kv.second;
    return d;
}

}  // namespace

// ---- Tracer (helpers) ---------------------------------------------------------------
namespace {

sdfbake::Camera make_camera(std::array<double, 3> eye, std::array<double, 3> target, std::array<double, 3> up,
                            double fov_deg, int width, int height, bool orthographic, double ortho_height) {
    sdfbake::Camera c;
    for (int a = 0; a < 3; ++a) c.eye[a] = eye[a], c.target[a] = target[a], c.up[a] = up[a];
    c.fov_deg = fov_deg, c.width = width, c.height = height;
    c.orthographic = orthographic, c.ortho_height = ortho_height;
    if (width <= 0 || height <= 0) throw nb::value_error("camera: width and height must be positive");
    for (int a = 0; a < 3; ++a)
        if (!std::isfinite(eye[a]) || !std::isfinite(target[a]) || !std::isfinite(up[a]))
            throw nb::value_error("camera: eye, target and up must be finite");
    if (!std::isfinite(fov_deg) || !(fov_deg > 0 && fov_deg < 180))
        throw nb::value_error("camera: fov_deg must be in (0, 180)");
    if (orthographic && !(std::isfinite(ortho_height) && ortho_height > 0))
        throw nb::value_error("camera: ortho_height must be positive");
    const double f[3] = {target[0] - eye[0], target[1] - eye[1], target[2] - eye[2]};
    if (f[0] * f[0] + f[1] * f[1] + f[2] * f[2] == 0) throw nb::value_error("camera: eye equals target");
    return c;
}

/// A tracer output image as a numpy array that owns the block (back to the image pool with it).
template <class T>
nb::ndarray<nb::numpy, T> image_to_numpy(sdfbake::ImageBuffer<T>&& buf, std::initializer_list<size_t> shape) {
    if (buf.data() == nullptr) buf.allocate(1);  // a valid data pointer for a zero-size array
    T* p = buf.release();
    nb::capsule capsule(p, [](void* q) noexcept { sdfbake::image_free(q); });
    return nb::ndarray<nb::numpy, T>(p, shape, capsule);
}

sdfbake::Interpolation parse_interpolation(const std::string& s) {
    if (s == "trilinear") return sdfbake::Interpolation::Trilinear;
    if (s == "tetrahedral") return sdfbake::Interpolation::Tetrahedral;
    throw nb::value_error(("interpolation must be 'trilinear' or 'tetrahedral', got '" + s + "'").c_str());
}

void add_tracer_bindings(nb::module_& m) {
    nb::class_<sdfbake::TraceCache>(m, "TraceCache",
                                    "Per-brick tracer tables (and the grid's validation) kept across renders of one\n"
                                    "grid whose arrays never change while it lives, e.g. a grid memory-mapped\n"
                                    "read-only. Pass it as render(..., cache=).")
        .def(nb::init<>());

    m.def(
        "render",
        [](const nb::dict& tensors, int resolution, double voxel_size, std::array<double, 3> origin, int bits,
           std::array<double, 3> eye, std::array<double, 3> target, std::array<double, 3> up, double fov_deg,
           int width, int height, bool orthographic, double ortho_height, const std::string& mode,
           const std::string& interpolation, int threads, double offset, bool ao, double ao_range_voxels,
           int samples, int tile_size, double over_relaxation, sdfbake::TraceCache* cache, bool aa_from_frustums,
           bool rgb8) {
            BorrowedGrid g = grid_view_from_arrays(tensors, resolution, voxel_size, origin, /*validate=*/false);
            if (bits != 0 && bits != g.view.bits)
                throw nb::value_error(("bits=" + std::to_string(bits) + " but brick_data holds " +
                                       std::to_string(g.view.bits) + "-bit samples").c_str());
            sdfbake::Camera cam = make_camera(eye, target, up, fov_deg, width, height, orthographic, ortho_height);
            sdfbake::RenderOptions opt;
            if (mode == "frustum") opt.mode = sdfbake::TraceMode::Frustum;
            else if (mode == "pixel") opt.mode = sdfbake::TraceMode::Pixel;
            else if (mode == "sphere") opt.mode = sdfbake::TraceMode::Sphere;
            else throw nb::value_error(("mode must be 'frustum', 'pixel' or 'sphere', got '" + mode + "'").c_str());
            opt.interpolation = parse_interpolation(interpolation);
            if (threads < 0) throw nb::value_error("threads must be >= 0 (0: all cores)");
            opt.threads = threads, opt.offset = offset, opt.ambient_occlusion = ao, opt.tile_size = tile_size;
            opt.over_relaxation = float(over_relaxation);
            if (samples != 1 && samples != 4) throw nb::value_error("samples must be 1 or 4");
            if (!(ao_range_voxels > 0)) throw nb::value_error("ao_range_voxels must be positive");
            opt.samples = samples, opt.ao_range_voxels = ao_range_voxels;
            opt.aa_from_frustums = aa_from_frustums, opt.rgb8 = rgb8;
            sdfbake::RenderImages img;
            sdfbake::RenderStats st;
            std::string err;
            {
                nb::gil_scoped_release release;
                err = sdfbake::render(g.view, cam, opt, img, st, cache);
            }
            if (!err.empty()) throw nb::value_error(("render: " + err).c_str());
            const size_t h = size_t(height), w = size_t(width);
            nb::dict d;
            d["rgb"] = image_to_numpy(std::move(img.rgb), {h, w, 3});
            if (rgb8) d["rgb8"] = image_to_numpy(std::move(img.rgb8), {h, w, 3});
            else d["rgb8"] = nb::none();
            d["depth"] = image_to_numpy(std::move(img.depth), {h, w});
            d["normal"] = image_to_numpy(std::move(img.normal), {h, w, 3});
            d["mask"] = image_to_numpy(std::move(img.mask), {h, w});
            d["queries"] = image_to_numpy(std::move(img.queries), {h, w});
            std::vector<uint64_t> hist = st.histogram;
            d["histogram"] = to_numpy(std::move(hist), {hist.size()});
            d["frustum_queries"] = st.frustum_queries;
            d["pixel_queries"] = st.pixel_queries;
            d["ao_queries"] = st.ao_queries;
            d["aa_pixels"] = st.aa_pixels;
            d["aa_queries"] = st.aa_queries;
            d["frustums"] = st.frustums;
            d["cell_steps"] = st.cell_steps;
            d["hits"] = st.hits;
            d["wall_s"] = st.wall_s;
            return d;
        },
        "tensors"_a, "resolution"_a, "voxel_size"_a, "origin"_a, "bits"_a = 0, "eye"_a, "target"_a,
        "up"_a = std::array<double, 3>{0, 1, 0}, "fov_deg"_a = 35.0, "width"_a = 512, "height"_a = 512,
        "orthographic"_a = false, "ortho_height"_a = 1.0, "mode"_a = "frustum", "interpolation"_a = "trilinear",
        "threads"_a = 0, "offset"_a = 0.0, "ao"_a = false, "ao_range_voxels"_a = 3.0, "samples"_a = 1,
        "tile_size"_a = 16,
        "over_relaxation"_a = 1.3, "cache"_a.none() = nb::none(), "aa_from_frustums"_a = true, "rgb8"_a = false,
        "Sphere-trace a grid (dict of FORMAT.md tensors, borrowed zero-copy; resolution N,\n"
        "voxel_size, origin world units; bits 0 = from brick_data's dtype) with the camera of\n"
        "renderer/camera.py. mode 'frustum' | 'pixel' | 'sphere' (plain sphere tracing, the baseline),\n"
        "interpolation 'trilinear' | 'tetrahedral',\n"
        "threads 0 = all cores, offset (world) renders d - offset = 0, ao = ambient occlusion within\n"
        "ao_range_voxels of the surface (the grid's band), samples 1 | 4 (rotated-grid samples on edge pixels),\n"
        "over_relaxation: frustum steps query this many safe steps ahead (1: plain; docs/TRACING.md),\n"
        "cache: a TraceCache for a grid whose arrays never change (tables and validation kept across renders).\n"
        "aa_from_frustums: test hook; False traces the anti-aliasing samples from the eye, the reference\n"
        "for their start where the pixel's frustums proved them free (docs/TRACING.md).\n"
        "rgb8: also return rgb rounded to 8 bits (else None).\n"
        "Returns rgb (H,W,3) float32, rgb8 (H,W,3) uint8 or None, depth (H,W) float32 world t\n"
        "(inf: missed), normal (H,W,3) float32 world unit, mask (H,W) uint8, queries (H,W) uint32\n"
        "pixel-level queries, histogram (64,) uint64 of those (last bin: >= 63),\n"
        "frustum_queries, pixel_queries, cell_steps, ao_queries, aa_pixels, aa_queries, frustums, hits, wall_s.");

    m.def(
        "sample",
        [](const nb::dict& tensors, int resolution, double voxel_size, std::array<double, 3> origin,
           nb::handle points_obj, const std::string& interpolation) {
            BorrowedGrid g = grid_view_from_arrays(tensors, resolution, voxel_size, origin);
            AnyArray pts = require_array<double>(points_obj, "points", {-1, 3});
            const auto interp = parse_interpolation(interpolation);
            const size_t n = pts.shape(0);
            std::vector<float> out(n);
            {
                nb::gil_scoped_release release;
                const sdfbake::Sampler s(g.view);
                const double* p = static_cast<const double*>(pts.data());
                for (size_t i = 0; i < n; ++i) {
                    float v[3];
                    for (int a = 0; a < 3; ++a) v[a] = float((p[3 * i + a] - origin[a]) / voxel_size);
                    out[i] = float(s.value(v, interp) * voxel_size);
                }
            }
            return to_numpy(std::move(out), {n});
        },
        "tensors"_a, "resolution"_a, "voxel_size"_a, "origin"_a, "points"_a, "interpolation"_a = "trilinear",
        "The field as the tracer sees it at world points (n,3) float64 -> (n,) float32 world units:\n"
        "interpolated in stored bricks, the conservative value in far regions, the distance to the\n"
        "domain box outside it.");

    m.def(
        "brick_gradient_bound",
        [](const nb::dict& tensors, int resolution, double voxel_size, std::array<double, 3> origin,
           nb::handle points_obj) {
            BorrowedGrid g = grid_view_from_arrays(tensors, resolution, voxel_size, origin);
            AnyArray pts = require_array<double>(points_obj, "points", {-1, 3});
            const size_t n = pts.shape(0);
            std::vector<int32_t> brick(n, -1);
            std::vector<float> bound(n, 0.0f);
            {
                nb::gil_scoped_release release;
                const sdfbake::Sampler s(g.view);
                const double* p = static_cast<const double*>(pts.data());
                for (size_t i = 0; i < n; ++i) {
                    float v[3];
                    bool inside = true;
                    for (int a = 0; a < 3; ++a) {
                        v[a] = float((p[3 * i + a] - origin[a]) / voxel_size);
                        inside &= v[a] >= 0 && v[a] < float(resolution);
                    }
                    if (!inside) continue;
                    const sdfbake::Region r = s.locate(v);
                    if (r.kind != sdfbake::RegionKind::Brick) continue;
                    brick[i] = r.brick;
                    bound[i] = s.brick_gradient_bound(r.brick);
                }
            }
            return nb::make_tuple(to_numpy(std::move(brick), {n}), to_numpy(std::move(bound), {n}));
        },
        "tensors"_a, "resolution"_a, "voxel_size"_a, "origin"_a, "points"_a,
        "Test hook (tests/test_tracer.py): a pure piece of the tracer, exposed for its tests.\n"
        "For world points (n,3) float64: (stored brick index (n,) int32, -1 where none or outside\n"
        "the domain; that brick's Lipschitz bound (n,) float32 of its interpolant, dimensionless)\n"
        "(docs/TRACING.md, in-brick clearance).");

    m.def(
        "surface_cells",
        [](const nb::dict& tensors, int resolution, double voxel_size, std::array<double, 3> origin,
           nb::handle bricks_obj, double offset) {
            BorrowedGrid g = grid_view_from_arrays(tensors, resolution, voxel_size, origin);
            AnyArray bricks = require_array<int32_t>(bricks_obj, "bricks", {-1});
            const size_t n = bricks.shape(0);
            const int32_t* b = static_cast<const int32_t*>(bricks.data());
            for (size_t i = 0; i < n; ++i)
                if (b[i] < 0 || b[i] >= g.view.n_bricks)
                    throw nb::index_error(("surface_cells: brick " + std::to_string(b[i]) + " out of range").c_str());
            std::vector<uint64_t> out(8 * n);
            {
                nb::gil_scoped_release release;
                const sdfbake::Sampler s(g.view);
                const float off = float(offset / voxel_size);
                for (size_t i = 0; i < n; ++i) s.surface_cells(b[i], s.brick_offset_voxels(b[i]) - off, &out[8 * i]);
            }
            return to_numpy(std::move(out), {n, size_t(8)});
        },
        "tensors"_a, "resolution"_a, "voxel_size"_a, "origin"_a, "bricks"_a, "offset"_a = 0.0,
        "Test hook (tests/test_tracer.py): a pure piece of the tracer, exposed for its tests.\n"
        "Surface-cell masks of stored bricks (n,) int32 -> (n, 8) uint64: word lx, bit (ly << 3) | lz\n"
        "set where cell (lx, ly, lz) has a corner sample <= offset (a superset within float\n"
        "rounding; docs/TRACING.md, surface-cell walk).");

    m.def("frustum_back_cover", &sdfbake::frustum_back_cover, "R"_a, "a"_a, "k"_a, "t"_a,
          "Test hook (tests/test_tracer.py): a pure piece of the tracer, exposed for its tests.\n"
          "Backward reach R - (a + k t) of an empty ball of radius R at centre parameter t: the\n"
          "frustum slab [t - s, t] lies inside it for s up to this (docs/TRACING.md).");
    m.def("frustum_step", &sdfbake::frustum_step, "R"_a, "a"_a, "k"_a, "t"_a,
          "Test hook (tests/test_tracer.py): a pure piece of the tracer, exposed for its tests.\n"
          "Frustum advance (R - (a + k t)) / (1 + k) for an empty ball of radius R at centre\n"
          "parameter t; cross-section radius a + k t (docs/TRACING.md).");
    m.def("frustum_child_start", &sdfbake::frustum_child_start, "t"_a, "k"_a,
          "Test hook (tests/test_tracer.py): a pure piece of the tracer, exposed for its tests.\n"
          "Centre parameter t - t (k^2 / 2 + 2e-7) where a perspective child frustum of cone slope\n"
          "k starts when its parent proved its frustum free up to t (docs/TRACING.md).");
    m.def("cone_slope_bound", &sdfbake::cone_slope_bound, "c_len"_a, "delta"_a,
          "Test hook (tests/test_tracer.py): a pure piece of the tracer, exposed for its tests.\n"
          "Bound delta / (|c| - delta), c_len = |c|, on tan of the angle between the camera-frame ray\n"
          "c = (1, ca, cb) and any ray (1, a, b) within delta of (ca, cb); -1 unless delta < |c| / 2\n"
          "(docs/TRACING.md).");

    m.def(
        "cone_holds_image_point",
        [](std::array<double, 3> eye, std::array<double, 3> target, std::array<double, 3> up, double fov_deg,
           int width, int height, bool orthographic, double ortho_height, int x0, int y0, int x1, int y1, double xs,
           double ys) {
            const sdfbake::Camera cam = make_camera(eye, target, up, fov_deg, width, height, orthographic, ortho_height);
            if (!(0 <= x0 && x0 < x1 && x1 <= width && 0 <= y0 && y0 < y1 && y1 <= height))
                throw nb::value_error("cone_holds_image_point: the pixel rectangle must lie inside the image");
            const double aspect = double(width) / height;
            return sdfbake::cone_holds_image_point(x0, y0, x1, y1, xs, ys, 2.0 * aspect / width, 2.0 / height, aspect,
                                                   std::tan(fov_deg * M_PI / 360.0), orthographic);
        },
        "eye"_a, "target"_a, "up"_a, "fov_deg"_a, "width"_a, "height"_a, "orthographic"_a, "ortho_height"_a,
        "x0"_a, "y0"_a, "x1"_a, "y1"_a, "xs"_a, "ys"_a,
        "Test hook (tests/test_tracer.py): a pure piece of the tracer, exposed for its tests.\n"
        "Whether the tracer's cone of pixels [x0,x1) x [y0,y1) holds the ray through image point\n"
        "(xs, ys) (pixel units): where anti-aliasing samples may start (docs/TRACING.md).");

    m.def(
        "camera_rays",
        [](std::array<double, 3> eye, std::array<double, 3> target, std::array<double, 3> up, double fov_deg,
           int width, int height, bool orthographic, double ortho_height) {
            const sdfbake::Camera cam = make_camera(eye, target, up, fov_deg, width, height, orthographic, ortho_height);
            if (width <= 0 || height <= 0) throw nb::value_error("camera_rays: the image size must be positive");
            const size_t n = 3 * size_t(width) * size_t(height);
            std::vector<float> o(n), d(n);
            {
                nb::gil_scoped_release release;
                sdfbake::camera_rays(cam, o.data(), d.data());
            }
            const size_t h = size_t(height), w = size_t(width);
            return nb::make_tuple(to_numpy(std::move(o), {h, w, 3}), to_numpy(std::move(d), {h, w, 3}));
        },
        "eye"_a, "target"_a, "up"_a, "fov_deg"_a, "width"_a, "height"_a, "orthographic"_a, "ortho_height"_a,
        "Every pixel centre's ray of the camera of renderer/camera.py: origins, unit directions,\n"
        "(H, W, 3) float32 each, world units (computed in double, then rounded).");

    m.def(
        "frustum_cone",
        [](std::array<double, 3> eye, std::array<double, 3> target, std::array<double, 3> up, double fov_deg,
           int width, int height, bool orthographic, double ortho_height, int x0, int y0, int x1, int y1) {
            const sdfbake::Camera cam = make_camera(eye, target, up, fov_deg, width, height, orthographic, ortho_height);
            if (!(0 <= x0 && x0 < x1 && x1 <= width && 0 <= y0 && y0 < y1 && y1 <= height))
                throw nb::value_error("frustum_cone: the pixel rectangle must lie inside the image");
            const sdfbake::Cone c = sdfbake::frustum_cone(cam, x0, y0, x1, y1);
            return nb::make_tuple(nb::make_tuple(c.origin[0], c.origin[1], c.origin[2]),
                                  nb::make_tuple(c.dir[0], c.dir[1], c.dir[2]), c.a, c.k);
        },
        "eye"_a, "target"_a, "up"_a, "fov_deg"_a, "width"_a, "height"_a, "orthographic"_a, "ortho_height"_a,
        "x0"_a, "y0"_a, "x1"_a, "y1"_a,
        "Test hook (tests/test_tracer.py): a pure piece of the tracer, exposed for its tests.\n"
        "Bounding cone of the pixel-centre rays of pixels [x0,x1) x [y0,y1): (origin, unit dir, a, k),\n"
        "world units; cross-section radius a + k t at centre-ray parameter t.");
}

}  // namespace

// ---- Bake (helpers) -----------------------------------------------------------------
namespace {

void add_bake_bindings(nb::module_& m) {
    m.def(
        "bake_sdf",
        [](nb::handle V_obj, nb::handle F_obj, int resolution, double band_voxels, double far_min_step_voxels,
           int threads, const std::string& simd) {
            AnyArray V = require_array<double>(V_obj, "V", {-1, 3});
            AnyArray F = require_array<int64_t>(F_obj, "F", {-1, 3});
            sdfbake::BakeParams p;
            p.resolution = resolution, p.band_voxels = band_voxels, p.far_min_step_voxels = far_min_step_voxels;
            p.threads = threads;
            if (simd == "auto") p.simd = -1;
            else if (simd == "portable") p.simd = 0;
            else if (simd == "avx2") p.simd = 1;
            else throw nb::value_error(("simd must be 'auto', 'portable' or 'avx2', got '" + simd + "'").c_str());
            sdfbake::BakeResult r;
            {
                nb::gil_scoped_release release;
                try {
                    r = sdfbake::bake_sdf(static_cast<const double*>(V.data()), int64_t(V.shape(0)),
                                          static_cast<const int64_t*>(F.data()), int64_t(F.shape(0)), p);
                } catch (const std::invalid_argument& e) {
                    nb::gil_scoped_acquire acquire;
                    throw nb::value_error(e.what());
                }
            }
            const size_t t = size_t(r.tiles), nodes = r.node_coord.size() / 3, bricks = r.brick_coord.size() / 3;
            nb::dict d;
            d["tile_child"] = to_numpy(std::move(r.tile_child), {t, t, t});
            d["tile_value"] = to_numpy(std::move(r.tile_value), {t, t, t});
            d["node_coord"] = to_numpy(std::move(r.node_coord), {nodes, 3});
            d["node_child"] = to_numpy(std::move(r.node_child), {nodes, 8, 8, 8});
            d["node_value"] = to_numpy(std::move(r.node_value), {nodes, 8, 8, 8});
            d["brick_coord"] = to_numpy(std::move(r.brick_coord), {bricks, 3});
            d["brick_values"] = to_numpy(std::move(r.brick_values), {bricks, 9, 9, 9});
            const sdfbake::BakeStats& st = r.stats;
            nb::dict s;
            s["seconds_prepare"] = st.seconds_prepare, s["seconds_bin"] = st.seconds_bin;
            s["seconds_distance"] = st.seconds_distance, s["seconds_sign"] = st.seconds_sign;
            s["seconds_far"] = st.seconds_far;
            s["candidate_pairs"] = st.candidate_pairs, s["bricks_candidate"] = st.bricks_candidate;
            s["bricks_active"] = st.bricks_active, s["corner_queries"] = st.corner_queries;
            s["bricks_sign_fallback"] = st.bricks_sign_fallback, s["sample_queries"] = st.sample_queries;
            s["far_queries"] = st.far_queries, s["boundary_edges"] = st.boundary_edges;
            s["tiles_far"] = st.tiles_far, s["tiles_node"] = st.tiles_node, s["bricks_far"] = st.bricks_far;
            s["clamp_voxels"] = st.clamp_voxels, s["threads"] = st.threads, s["simd"] = st.simd;
            d["stats"] = s;
            return d;
        },
        "V"_a, "F"_a, "resolution"_a, "band_voxels"_a = 3.0, "far_min_step_voxels"_a = 8.0, "threads"_a = 0,
        "simd"_a = "auto",
        "Exact narrow-band signed distances of a mesh on the sparse grid (docs/BAKE.md).\n"
        "V  #V by 3 float64 canonical positions (the unit cube), F  #F by 3 int64 indices.\n"
        "Returns a dict of SparseSdf arrays (canonical units) and 'stats' (seconds, counts).\n"
        "threads 0 = all cores; simd 'auto' | 'portable' | 'avx2' (the same bits either way).");
    m.def(
        "quantize_bricks",
        [](nb::handle values_obj, double multiplier, double voxel_size, int bits, int threads) {
            AnyArray values = require_array(values_obj, "values", {nb::dtype<float>(), nb::dtype<double>()},
                                            "float32 or float64", {-1, 729});
            if (bits != 8 && bits != 16) throw nb::value_error("bits must be 8 or 16");
            if (!(voxel_size > 0)) throw nb::value_error("voxel_size must be > 0");
            const size_t nb_ = values.shape(0);
            std::vector<float> offset(nb_), scale(nb_);
            std::vector<uint8_t> c8(bits == 8 ? nb_ * 729 : 0);
            std::vector<uint16_t> c16(bits == 16 ? nb_ * 729 : 0);
            sdfbake::QuantStats st;
            {
                nb::gil_scoped_release release;
                const int code_max = (1 << bits) - 1;
                const bool f32 = values.dtype() == nb::dtype<float>();
                const int64_t n = int64_t(nb_);
                if (f32 && bits == 8)
                    st = sdfbake::quantize_bricks(static_cast<const float*>(values.data()), n, multiplier, voxel_size,
                                                  code_max, c8.data(), offset.data(), scale.data(), threads);
                else if (f32)
                    st = sdfbake::quantize_bricks(static_cast<const float*>(values.data()), n, multiplier, voxel_size,
                                                  code_max, c16.data(), offset.data(), scale.data(), threads);
                else if (bits == 8)
                    st = sdfbake::quantize_bricks(static_cast<const double*>(values.data()), n, multiplier, voxel_size,
                                                  code_max, c8.data(), offset.data(), scale.data(), threads);
                else
                    st = sdfbake::quantize_bricks(static_cast<const double*>(values.data()), n, multiplier, voxel_size,
                                                  code_max, c16.data(), offset.data(), scale.data(), threads);
            }
            nb::dict s;
            s["max_err"] = st.max_err, s["sum_sq"] = st.sum_sq, s["samples"] = st.samples;
            s["shift_normal"] = st.shift_normal, s["shift_edge"] = st.shift_edge;
            s["shift_edge_all"] = st.shift_edge_all, s["edges"] = st.edges, s["fixes"] = st.fixes;
            s["sign_errors"] = st.sign_errors, s["flat"] = st.flat;
            nb::object codes = bits == 8 ? nb::cast(to_numpy(std::move(c8), {nb_, 729}))
                                         : nb::cast(to_numpy(std::move(c16), {nb_, 729}));
            return nb::make_tuple(codes, to_numpy(std::move(offset), {nb_}), to_numpy(std::move(scale), {nb_}), s);
        },
        "values"_a, "multiplier"_a, "voxel_size"_a, "bits"_a, "threads"_a = 0,
        "Per-brick affine quantization (the tile stage's core, quantize.h).\n"
        "values  #B by 729 float32/float64 samples, times `multiplier` (→ world units);\n"
        "voxel_size world units. Returns (codes #B by 729 uint8/uint16, offset #B float32,\n"
        "scale #B float32, stats dict: max_err, sum_sq (voxels), samples, shift_normal,\n"
        "shift_edge, shift_edge_all, edges, fixes, sign_errors, flat).");
    m.def(
        "winding_number",
        [](nb::handle V_obj, nb::handle F_obj, nb::handle P_obj, double beta) {
            AnyArray V = require_array<double>(V_obj, "V", {-1, 3});
            AnyArray F = require_array<int64_t>(F_obj, "F", {-1, 3});
            AnyArray P = require_array<double>(P_obj, "P", {-1, 3});
            const int64_t nv = int64_t(V.shape(0)), nf = int64_t(F.shape(0));
            const int64_t* f = require_indices<int64_t>(F, nv);
            if (!(beta > 0)) throw nb::value_error("beta must be > 0");
            const size_t n = P.shape(0);
            std::vector<double> w(n);
            {
                nb::gil_scoped_release release;
                const sdfbake::WindingTree tree(static_cast<const double*>(V.data()), f, nf);
                const double* p = static_cast<const double*>(P.data());
                tbb::parallel_for(size_t(0), n, [&](size_t i) {
                    w[i] = std::isinf(beta) ? tree.exact(p + 3 * i) : tree.winding(p + 3 * i, beta);
                });
            }
            return to_numpy(std::move(w), {n});
        },
        "V"_a, "F"_a, "P"_a, "beta"_a = 2.0,
        "Generalized winding number of mesh (V, F) at points P (winding.h): the bake's sign oracle.\n"
        "V  #V by 3 float64, F  #F by 3 int64, P  #P by 3 float64 → #P float64. beta: opening\n"
        "angle of the dipole far field (2: the bake's; inf: every face summed exactly).");
    m.def(
        "surface_column_extremes",
        [](const nb::dict& tensors, int resolution, double voxel_size, const std::array<double, 3>& origin, double lo,
           double hi) {
            const BorrowedGrid g = grid_view_from_arrays(tensors, resolution, voxel_size, origin);
            std::vector<int32_t> pts;
            {
                nb::gil_scoped_release release;
                pts = sdfbake::surface_column_extremes(g.view, lo, hi);
            }
            const size_t n = pts.size() / 3;
            return to_numpy(std::move(pts), {n, 3});
        },
        "tensors"_a, "resolution"_a, "voxel_size"_a, "origin"_a, "lo"_a, "hi"_a,
        "The framing's input (framing.h): lattice points (k by 3 int32, voxel units, sorted) of the\n"
        "stored samples with values in [lo, hi] (world units), reduced to their columns' extremes\n"
        "along z, then x, then y (the convex hull is kept).");
    m.def(
        "read_plain_obj",
        [](nb::bytes data) -> nb::object {
            std::vector<double> V;
            std::vector<int64_t> F;
            bool ok;
            {
                nb::gil_scoped_release release;  // the bytes object is immutable and held by the caller
                ok = sdfbake::read_plain_obj(data.c_str(), data.size(), V, F);
            }
            if (!ok) return nb::none();
            const size_t nv = V.size() / 3, nf = F.size() / 3;
            return nb::make_tuple(to_numpy(std::move(V), {nv, 3}), to_numpy(std::move(F), {nf, 3}));
        },
        "data"_a,
        "The plain OBJ (obj_read.h) in one pass: (V #V by 3 float64, F #F by 3 int64, zero-based),\n"
        "or None for any other file (the line-by-line parser of pipeline/meshio.py then reads it).");
    nb::class_<sdfbake::ReferenceScene>(
        m, "ReferenceScene",
        "Validation's reference: Embree's scene of one triangle mesh (reference.h), built once,\n"
        "cast many times. V  #V by 3 float32 world positions, F  #F by 3 int32.")
        .def(
            "__init__",
            [](sdfbake::ReferenceScene* self, nb::handle V_obj, nb::handle F_obj) {
                AnyArray V = require_array<float>(V_obj, "V", {-1, 3});
                AnyArray F = require_array<int32_t>(F_obj, "F", {-1, 3});
                const int64_t nv = int64_t(V.shape(0)), nf = int64_t(F.shape(0));
                const int32_t* f = require_indices<int32_t>(F, nv);
                nb::gil_scoped_release release;
                new (self) sdfbake::ReferenceScene(static_cast<const float*>(V.data()), nv, f, nf);
            },
            "V"_a, "F"_a)
        .def_prop_ro("faces", &sdfbake::ReferenceScene::faces)
        .def(
            "cast",
            [](const sdfbake::ReferenceScene& self, nb::handle O_obj, nb::handle D_obj, int threads) {
                AnyArray O = require_array<float>(O_obj, "origins", {-1, 3});
                const int64_t n = int64_t(O.shape(0));
                AnyArray D = require_array<float>(D_obj, "dirs", {n, 3});
                if (threads < 0) throw nb::value_error("threads must be >= 0 (0: all cores)");
                const size_t rows = static_cast<size_t>(n);
                std::vector<uint8_t> hit(rows);
                std::vector<float> depth(rows), normal(3 * rows);
                {
                    nb::gil_scoped_release release;
                    self.cast(static_cast<const float*>(O.data()), static_cast<const float*>(D.data()), rows,
                              hit.data(), depth.data(), normal.data(), threads);
                }
                return nb::make_tuple(to_numpy(std::move(hit), {rows}), to_numpy(std::move(depth), {rows}),
                                      to_numpy(std::move(normal), {rows, 3}));
            },
            "origins"_a, "dirs"_a, "threads"_a = 0,
            "First hits of rays (origins, unit dirs: #R by 3 float32, t from 0), on `threads` TBB\n"
            "threads (0: all), the GIL released: (hit #R uint8, depth #R float32 (inf where missed),\n"
            "normal #R by 3 float32: the geometric unit normal turned against the ray, 0 where missed).");
    m.def("bake_has_avx2", &sdfbake::bake_has_avx2,
          "Test hook (tests/test_bake.py): whether the bake's AVX2 kernel runs on this CPU.");
    m.def("bake_clamp_voxels", &sdfbake::bake_clamp_voxels, "band_voxels"_a,
          "Test hook (tests/test_bake.py): stored samples are exact up to this many voxels from\n"
          "the surface, a bound beyond.");
}

}  // namespace

NB_MODULE(_core, m) {
    m.doc() = "sdfbake C++ core: exact bake, grid sampling, OpenVDB I/O, frustum sphere tracer";
    add_bake_bindings(m);

    // ---- OpenVDB ----------------------------------------------------------------------
    m.def("openvdb_version", &sdfbake::openvdb_version, "OpenVDB library version string.");
    nb::exception<sdfbake::VdbError>(m, "VdbError", PyExc_RuntimeError);

    m.def(
        "write_level_set",
        [](const std::string& path, const nb::dict& tensors, int resolution, double voxel_size,
           std::array<double, 3> origin, double background_voxels, const nb::dict& metadata) {
            BorrowedGrid g = grid_view_from_arrays(tensors, resolution, voxel_size, origin);
            std::map<std::string, std::string> meta;
            for (auto [key, value] : metadata)
                meta[nb::cast<std::string>(nb::str(key))] = nb::cast<std::string>(nb::str(value));
            sdfbake::VdbStats s;
            {
                nb::gil_scoped_release release;
                s = sdfbake::write_level_set(path, g.view, background_voxels, meta);
            }
            nb::dict d;
            d["active_voxels"] = s.active_voxels;
            d["leaf_count"] = s.leaf_count;
            d["build_seconds"] = s.seconds;
            d["write_seconds"] = s.write_seconds;
            return d;
        },
        "path"_a, "tensors"_a, "resolution"_a, "voxel_size"_a, "origin"_a, "background_voxels"_a,
        "metadata"_a = nb::dict(),
        "Write a grid (dict of FORMAT.md tensors; resolution N, voxel_size and origin in world\n"
        "units) to `path` as an OpenVDB level set named 'sdf' with background\n"
        "background_voxels * voxel_size. Returns {active_voxels, leaf_count, build_seconds,\n"
        "write_seconds}. Raises VdbError naming the file.");

    m.def(
        "read_level_set",
        [](const std::string& path, const std::string& grid_name) {
            sdfbake::LevelSetArrays a;
            {
                nb::gil_scoped_release release;
                a = sdfbake::read_level_set(path, grid_name);
            }
            const size_t t = size_t(a.tiles), nn = size_t(a.n_nodes), nbr = size_t(a.n_bricks);
            nb::dict d;
            d["grid_name"] = a.grid_name;
            d["resolution"] = a.resolution;
            d["voxel_size"] = a.voxel_size;
            d["origin"] = nb::make_tuple(a.origin[0], a.origin[1], a.origin[2]);
            d["index_offset"] = nb::make_tuple(a.index_offset[0], a.index_offset[1], a.index_offset[2]);
            d["background"] = a.background;
            d["far_bound"] = a.far_bound;
            d["active_voxels"] = a.active_voxels;
            d["tile_child"] = to_numpy(std::move(a.tile_child), {t, t, t});
            d["tile_value"] = to_numpy(std::move(a.tile_value), {t, t, t});
            d["node_coord"] = to_numpy(std::move(a.node_coord), {nn, 3});
            d["node_child"] = to_numpy(std::move(a.node_child), {nn, 8, 8, 8});
            d["node_value"] = to_numpy(std::move(a.node_value), {nn, 8, 8, 8});
            d["brick_values"] = to_numpy(std::move(a.brick_values), {nbr, 9, 9, 9});
            d["metadata"] = string_dict(a.metadata);
            return d;
        },
        "path"_a, "grid_name"_a = "",
        "Read the first FloatGrid (or `grid_name`) of a .vdb level set into our layout: a dict\n"
        "with tile_child (T,T,T) int32, tile_value (T,T,T) float32, node_coord (n,3) int32,\n"
        "node_child (n,8,8,8) int32, node_value (n,8,8,8) float32, brick_values (b,9,9,9)\n"
        "float32 (world units), resolution, voxel_size, origin (world position of sample 0),\n"
        "index_offset (VDB voxel of sample 0), background, far_bound, active_voxels,\n"
        "grid_name, metadata. Raises VdbError naming the file.");

    m.def(
        "inspect_level_set",
        [](const std::string& path, const std::string& grid_name) {
            sdfbake::VdbInfo i;
            {
                nb::gil_scoped_release release;
                i = sdfbake::inspect_level_set(path, grid_name);
            }
            std::vector<double> m44(i.index_to_world.begin(), i.index_to_world.end());
            std::vector<int32_t> bbox(i.active_bbox.begin(), i.active_bbox.end());
            nb::dict d;
            d["grid_name"] = i.grid_name;
            d["grid_class"] = i.grid_class;
            d["value_type"] = i.value_type;
            d["save_float_as_half"] = i.save_float_as_half;
            d["background"] = i.background;
            d["index_to_world"] = to_numpy(std::move(m44), {4, 4});
            d["active_voxels"] = i.active_voxels;
            d["leaf_count"] = i.leaf_count;
            d["active_bbox"] = to_numpy(std::move(bbox), {2, 3});
            d["metadata"] = string_dict(i.metadata);
            return d;
        },
        "path"_a, "grid_name"_a = "",
        "What OpenVDB says about the first FloatGrid (or `grid_name`) of `path`: grid_class,\n"
        "value_type, save_float_as_half, background, index_to_world (4,4) (column vectors),\n"
        "active_voxels, leaf_count, active_bbox (2,3) inclusive index bounds, metadata.");

    m.def(
        "probe_level_set",
        [](const std::string& path, nb::handle ijk_obj, const std::string& grid_name) {
            AnyArray ijk = require_array<int32_t>(ijk_obj, "ijk", {-1, 3});
            const size_t n = ijk.shape(0);
            std::vector<float> values(n);
            std::vector<uint8_t> active(n);
            std::vector<double> world(n * 3);
            {
                nb::gil_scoped_release release;
                sdfbake::probe_level_set(path, grid_name, static_cast<const int32_t*>(ijk.data()),
                                         int64_t(n), values.data(), active.data(), world.data());
            }
            return nb::make_tuple(to_numpy(std::move(values), {n}),
                                  to_numpy(std::move(active), {n}),
                                  to_numpy(std::move(world), {n, 3}));
        },
        "path"_a, "ijk"_a, "grid_name"_a = "",
        "OpenVDB's own accessor at index coordinates ijk (n,3) int32: returns (values (n,)\n"
        "float32, active (n,) uint8, world (n,3) float64 = the grid transform of each voxel).");

    m.def(
        "mesh_to_level_set",
        [](nb::handle vertices, nb::handle faces, double voxel_size, double half_width_voxels,
           const std::string& path) {
            AnyArray v = require_array(vertices, "vertices", {nb::dtype<float>(), nb::dtype<double>()},
                                       "float32 or float64", {-1, 3});
            AnyArray f = require_array(faces, "faces", {nb::dtype<int32_t>(), nb::dtype<int64_t>()},
                                       "int32 or int64", {-1, 3});
            sdfbake::MeshView mesh;
            mesh.vertices = v.data();
            mesh.vertices_double = v.dtype() == nb::dtype<double>();
            mesh.n_vertices = int64_t(v.shape(0));
            mesh.faces = f.data();
            mesh.faces_int64 = f.dtype() == nb::dtype<int64_t>();
            mesh.n_faces = int64_t(f.shape(0));
            sdfbake::VdbStats s;
            {
                nb::gil_scoped_release release;
                s = sdfbake::mesh_to_level_set(mesh, voxel_size, half_width_voxels, path);
            }
            nb::dict d;
            d["active_voxels"] = s.active_voxels;
            d["leaf_count"] = s.leaf_count;
            d["seconds"] = s.seconds;
            d["write_seconds"] = s.write_seconds;
            return d;
        },
        "vertices"_a, "faces"_a, "voxel_size"_a, "half_width_voxels"_a = 3.0, "path"_a = "",
        "Benchmark peer (bench/bench_bake.py), not used by the pipeline.\n"
        "OpenVDB's tools::meshToLevelSet: vertices (n,3) float32/64 world units, faces (m,3)\n"
        "int32/64, voxel_size world units, band +-half_width_voxels. Returns {active_voxels,\n"
        "leaf_count, seconds (meshToLevelSet alone), write_seconds}; writes `path` if given.");

    m.def("_write_test_fixture", &sdfbake::write_test_fixture, "path"_a, "kind"_a,
          "Test helper: a .vdb our reader must refuse (kind: fog, int, rotated).");

    // ---- Tracer ------------------------------------------------------------------------
    add_tracer_bindings(m);
}
