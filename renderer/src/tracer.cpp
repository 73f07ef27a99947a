/// @file tracer.cpp
/// @brief Per-pixel and recursive frustum sphere tracing of a GridView (docs/TRACING.md):
///        the clearance queries, the per-pixel walk, the frustum march, shading and render().
///        The brick map, the per-brick tables, the cell solve, cameras and the image pool
///        are their own units (brick_map, trace_cache, cell_solve.h, camera, image_pool).
///
/// All marching happens in voxel units (t and distances / voxel_size); the images get world
/// units. The rendered surface is the zero set of (interpolant − offset) inside stored bricks.
#include "sdfbake/tracer.h"

#include "brick_map.h"
#include "cell_solve.h"
#include "ray_gen.h"
#include "trace_cache.h"

#include <tbb/blocked_range.h>
#include <tbb/enumerable_thread_specific.h>
#include <tbb/parallel_for.h>
#include <tbb/task_arena.h>
#if defined(__linux__)
#include <sys/mman.h>
#endif
#if defined(__SSE2__)
#include <emmintrin.h>
#endif

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstring>
#include <limits>
#include <memory>
#include <mutex>
#include <unordered_map>

namespace sdfbake {

namespace {

constexpr float kInf = std::numeric_limits<float>::infinity();
constexpr float kBackground[3] = {0.12f, 0.12f, 0.14f};  // missed pixels' colour
// Ambient occlusion ignores this much of a shortfall (voxels): the trilinear zero set cuts a
// convex edge's corner, and field samples off it fall short by up to 0.48 voxels (a cube at
// 128³; a sphere 0.07).
constexpr float kAoInterpolationError = 0.5f;
constexpr float kSqrtHalf3 = 0.8660254f;  // √3 / 2: max of corner_spread
constexpr float kSqrt3 = 1.7320508f;
constexpr float kSwitch = 0.5f;           // voxels: sphere mode goes cell by cell below this clearance
constexpr float kNudge = 1e-3f;           // voxels: push past a region face
constexpr int kMaxSteps = 4096;
constexpr float kMinAdvance = 0.2f;       // voxels: frustum steps below this split instead
constexpr float kWalkBelow = 2.5f;        // voxels: ≤ 4×4 frustums narrower than this go to pixels

/// The walk's DDA crossings: the ray parameters t where it crosses the next cell face along each
/// axis, their increments, and the choice of the axis to step along: the smallest crossing, ties
/// to the later axis (as in Tracer::cells()). Branch-free: the choice is close to random from
/// cell to cell, a branch on it would mispredict about every other time.
struct Crossings {
#if defined(__SSE2__)
    // lanes x, y, z and a NaN (every comparison with it is false, so its lane is never chosen)
    __m128 t, dt;
    Crossings(const float t3[3], const float dt3[3])
        : t(_mm_setr_ps(t3[0], t3[1], t3[2], std::numeric_limits<float>::quiet_NaN())),
          dt(_mm_setr_ps(dt3[0], dt3[1], dt3[2], 0.0f)) {}
    __m128 yxx() const { return _mm_shuffle_ps(t, t, _MM_SHUFFLE(3, 0, 0, 1)); }
    __m128 zzy() const { return _mm_shuffle_ps(t, t, _MM_SHUFFLE(3, 1, 2, 2)); }
    float next() const { return _mm_cvtss_f32(_mm_min_ss(_mm_min_ss(t, yxx()), zzy())); }
    /// Steps along the chosen axis; returns it as a bit (1 x, 2 y, 4 z).
    int step() {
        // x: tx < ty and tx < tz; y: ty ≤ tx and ty < tz; z: tz ≤ tx and tz ≤ ty
        const __m128 a = yxx(), b = zzy();
        const __m128 first = _mm_castsi128_ps(_mm_setr_epi32(-1, 0, 0, 0));
        const __m128 two = _mm_castsi128_ps(_mm_setr_epi32(-1, -1, 0, 0));
        const __m128 ca = _mm_or_ps(_mm_and_ps(first, _mm_cmplt_ps(t, a)), _mm_andnot_ps(first, _mm_cmple_ps(t, a)));
        const __m128 cb = _mm_or_ps(_mm_and_ps(two, _mm_cmplt_ps(t, b)), _mm_andnot_ps(two, _mm_cmple_ps(t, b)));
        const __m128 m = _mm_and_ps(ca, cb);
        t = _mm_add_ps(t, _mm_and_ps(m, dt));
        return _mm_movemask_ps(m);
    }
#else  // the same choice in scalars (not branch-free where the compiler makes the selects branches)
    float t[3], dt[3];
    Crossings(const float t3[3], const float dt3[3]) {
        for (int a = 0; a < 3; ++a) t[a] = t3[a], dt[a] = dt3[a];
    }
    float next() const { return std::min(std::min(t[0], t[1]), t[2]); }
    int step() {
        const bool lt = t[0] < t[1];
        const bool ax = lt & (t[0] < t[2]), ay = !lt & (t[1] < t[2]), az = !(ax | ay);
        t[0] += ax ? dt[0] : 0.0f, t[1] += ay ? dt[1] : 0.0f, t[2] += az ? dt[2] : 0.0f;
        return int(ax) | int(ay) << 1 | int(az) << 2;
    }
#endif
};

/// min(max(⌊x⌋, 0), hi) (hi ≥ 0, below 2²⁴): the cell index of coordinate x clamped into
/// [0, hi]. Clamped in floats first, so a plain truncation is the floor; NaN gives 0.
inline int clamped_cell(float x, int hi) {
    x = x > 0.0f ? x : 0.0f;  // NaN too
    const float h = float(hi);
    return int(x < h ? x : h);
}

/// A ball free of the rendered surface (a frustum query's, one that reached back to the
/// proven t): centre p, radius r (r ≤ 0: none). Every ball inside it is free too, which lets a frustum's children and pixels start
/// past the parent's stop without a query of their own.
struct Ball {
    float p[3] = {0, 0, 0};
    float r = -1;
    /// How far a point x may move in any direction and stay inside (≤ 0: not inside). The
    /// margin covers the float error of the distance.
    float reach(const float x[3]) const {
        const float d0 = x[0] - p[0], d1 = x[1] - p[1], d2 = x[2] - p[2];
        const float dist = std::sqrt(d0 * d0 + d1 * d1 + d2 * d2);
        return r - dist - 1e-4f * (1 + dist);
    }
    /// How far a point x may move along the unit direction d and stay inside (0 where x is not
    /// inside): the ray's exit from the ball shrunk by 1e-4 (1 + r), which is ≥ r − |x − p| less
    /// that margin, and longer for a ray that does not head away from the centre. Near a tangent
    /// the root is ill-conditioned along the ray but not across it: the point stays in the ball.
    float exit_along(const float x[3], const float d[3]) const {
        const float e0 = x[0] - p[0], e1 = x[1] - p[1], e2 = x[2] - p[2];
        const float rr = r - 1e-4f * (1 + r);
        const float c = e0 * e0 + e1 * e1 + e2 * e2 - rr * rr;  // < 0: x inside
        if (!(rr > 0 && c < 0)) return 0;
        const float b = e0 * d[0] + e1 * d[1] + e2 * d[2];
        return -b + std::sqrt(b * b - c);  // the larger root of s² + 2 b s + c = 0
    }
};

/// Where a frustum of the quadtree stopped (docs/TRACING.md "Anti-aliasing"): its cone is free
/// of the rendered surface up to centre parameter t, and so is `ball`; `split`: its pixels went
/// to four (or two) children, else to per-pixel tracing (or all missed: t beyond the domain).
/// Kept per tile for the anti-aliasing pass, indexed in heap order (root 0, the children of
/// node i at 4 i + 1 + quadrant, quadrants in the order of Tracer::split).
struct FrustumStop {
    Ball ball;
    float t;
    bool split;
};

/// Frustum levels of a tile whose longer side is n pixels: each split halves the sides (the
/// larger half rounded up), and a single pixel is no frustum.
inline int frustum_levels(int n) { return n > 1 ? 1 + frustum_levels((n + 1) / 2) : 0; }

/// The five images of some pixels (a staging tile, or one background row).
struct Pixels {
    std::vector<float> rgb, depth, normal;
    std::vector<uint8_t> mask;
    std::vector<uint32_t> queries;
    void reserve(size_t n) {
        if (depth.size() < n) rgb.resize(3 * n), depth.resize(n), normal.resize(3 * n), mask.resize(n), queries.resize(n);
    }
    /// n missed pixels from index i: no depth (inf), mask 0, normal 0, background colour.
    void background(size_t i, size_t n, const float colour[3]) {
        std::fill_n(depth.data() + i, n, std::numeric_limits<float>::infinity());
        std::memset(mask.data() + i, 0, n);
        std::memset(normal.data() + 3 * i, 0, 3 * n * sizeof(float));
        for (float* c = rgb.data() + 3 * i; c != rgb.data() + 3 * (i + n); c += 3)
            c[0] = colour[0], c[1] = colour[1], c[2] = colour[2];
    }
};

/// One thread's copy of the tile it renders: the tracer writes pixels here (in L1), and the
/// finished tile goes to the images row by row, with streaming stores where the rows are
/// aligned — output that is not read again then neither evicts the grid's bricks from the
/// caches nor has its lines read before they are written.
struct Staging : Pixels {
    int x0 = 0, y0 = 0, w = 0, h = 0;
    bool missed = false;  // the whole tile missed: flush copies background_row to every row
    void begin(int bx0, int by0, int bx1, int by1) {
        x0 = bx0, y0 = by0, w = bx1 - bx0, h = by1 - by0;
        missed = false;
        reserve(size_t(w) * h);
    }
    size_t at(int px, int py) const { return size_t(py - y0) * w + (px - x0); }
    /// One row of w missed pixels (no queries), filled when the width changes.
    const Pixels& background_row(const float colour[3]) {
        if (bg_w != w) {
            bg_w = w;
            bg.reserve(size_t(w));
            bg.background(0, size_t(w), colour);
            std::fill_n(bg.queries.data(), w, 0u);
        }
        return bg;
    }

private:
    Pixels bg;
    int bg_w = -1;
};

/// Counters of one thread (integer sums: the totals do not depend on the thread count).
struct TileCounters {
    Staging* out = nullptr;  // where this thread's pixels go
    FrustumStop* stops = nullptr;  // the frustum stops of the tile it traces (anti-aliasing only)
    uint64_t frustum_queries = 0, frustums = 0, ao_queries = 0, pixel_queries = 0, hits = 0, cell_steps = 0;
    uint64_t aa_pixels = 0, aa_queries = 0;
    uint64_t histogram[kQueryHistogramBins] = {};
    void pixel(uint32_t queries, bool hit) {
        pixel_queries += queries;
        hits += hit;
        histogram[std::min<uint32_t>(queries, kQueryHistogramBins - 1)] += 1;
    }
};

}  // namespace

namespace {

class Tracer {
public:
    Tracer(const GridView& g, const Camera& cam, const RenderOptions& opt, TraceCache* cache)
        : s_(g), g_(g), cam_(cam), rg_(cam), opt_(opt), n_(float(g.resolution)), cells_(opt.interpolation) {
        h_ = g.voxel_size;
        offset_ = float(opt.offset / h_);
        // A point q of the rendered surface has d(q) − offset ≤ spread + quantization error.
        e_max_ = kSqrtHalf3 + s_.max_quant_error();
        ao_range_ = std::max(float(opt.ao_range_voxels) - offset_, 0.5f);
        ao_noise_ = s_.max_quant_error() + kAoInterpolationError;
        Vec3 f, r, u;
        camera_basis(cam, f, r, u);
        fwd_[0] = float(f.x), fwd_[1] = float(f.y), fwd_[2] = float(f.z);
        init_ray_tables();
        if (cam.orthographic) {
            footprint0_ = float(cam.ortho_height / cam.height / h_);
            footprint_slope_ = 0;
        } else {
            footprint0_ = 0;
            footprint_slope_ = float(2 * std::tan(cam.fov_deg * M_PI / 360.0) / cam.height);
        }
        // A TraceCache's grid (arrays that cannot change) keeps its map with its tables; other
        // grids get the map of the arrays' contents.
        table_ = cache ? cache->state().table(g, offset_, e_max_) : std::make_shared<BrickTable>(g.n_bricks, offset_);
        map_ = cache ? table_->map : cached_brick_map(g, offset_, e_max_);
        nb_ = map_->nb;
        brick_ = map_->brick.data(), clear_ = map_->clear.data(), tile_clear_ = map_->tile_clear.data();
        boundary_clearance_ = map_->boundary;
        mask_ = table_->mask, info_ = table_->info, ext_ = table_->ext, stamp_ = table_->stamp;
        jump_ = 6 * s_.max_quant_error();
        brick_bytes_ = 729 * size_t(g.bits / 8);
        // Largest centre-ray parameter at which the frustum can still meet the domain.
        double eye_v[3];
        for (int a = 0; a < 3; ++a) eye_v[a] = (cam.eye[a] - g.origin[a]) / h_;
        t_far_ = 0;
        for (int i = 0; i < 8; ++i) {
            const double corner[3] = {(i & 4) ? n_ : 0.0, (i & 2) ? n_ : 0.0, (i & 1) ? n_ : 0.0};
            const double e[3] = {corner[0] - eye_v[0], corner[1] - eye_v[1], corner[2] - eye_v[2]};
            const double t = cam.orthographic ? e[0] * f.x + e[1] * f.y + e[2] * f.z
                                              : std::sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]);
            t_far_ = std::max(t_far_, float(t));
        }
        t_far_ += 1;
        const int ts = opt.tile_size;
        tiles_x_ = (cam.width + ts - 1) / ts;
        int levels = frustum_levels(std::max(std::min(ts, cam.width), std::min(ts, cam.height)));
        for (tile_stops_ = 0; levels > 0; --levels) tile_stops_ = 4 * tile_stops_ + 1;  // (4^levels − 1) / 3
    }

    /// Frustums of one tile's quadtree at most (FrustumStop's heap order).
    size_t tile_stops() const { return tile_stops_; }

    void render_tile(int x0, int y0, int x1, int y1, TileCounters& tc) const {
        if (opt_.mode != TraceMode::Frustum) {
            for (int y = y0; y < y1; ++y)
                for (int x = x0; x < x1; ++x) trace_and_shade(x, y, 0.0f, tc);
        } else {
            frustum(x0, y0, x1, y1, 0.0f, tc);
        }
    }

    /// Pixel (px, py)'s colour from four rotated-grid samples (offsets (±1/8, ±3/8) pixel and
    /// their quarter turns: four distinct rows and columns, so edges near horizontal, vertical
    /// and diagonal each get four coverage levels).
    /// stops: the frame's frustum stops (tile after tile, tile_stops() each), where the samples
    /// start (sample_starts); null: from the eye.
    void antialias(int px, int py, const FrustumStop* stops, float rgb[3], TileCounters& tc) const {
        static constexpr double kOffsets[4][2] = {{-0.125, -0.375}, {0.375, -0.125}, {0.125, 0.375}, {-0.375, 0.125}};
        double xs[4], ys[4];
        for (int j = 0; j < 4; ++j) xs[j] = px + 0.5 + kOffsets[j][0], ys[j] = py + 0.5 + kOffsets[j][1];
        float t[4] = {0, 0, 0, 0};
        Ball ball[4];
        if (stops) sample_starts(px, py, xs, ys, stops, t, ball);
        rgb[0] = rgb[1] = rgb[2] = 0;
        for (int j = 0; j < 4; ++j) {
            float c[3];
            sample_colour(xs[j], ys[j], t[j], ball[j], c, tc);
            for (int a = 0; a < 3; ++a) rgb[a] += 0.25f * c[a];
        }
    }

private:
    // ---- rays -------------------------------------------------------------------------
    /// Pixel (px, py)'s centre ray in voxel units, float: RayGen::ray split into a per-column
    /// and a per-row term precomputed in double (init_ray_tables), summed and normalised in
    /// float. Differs from the double ray by a few ulps (≪ 0.01 voxel along the ray).
    void pixel_voxel_ray(int px, int py, float o[3], float d[3]) const {
        const float* cx = &ray_col_[3 * size_t(px)];
        const float* ry = &ray_row_[3 * size_t(py)];
        if (cam_.orthographic) {
            for (int a = 0; a < 3; ++a) o[a] = cx[a] + ry[a], d[a] = fwd_[a];
        } else {
            const float v0 = cx[0] + ry[0], v1 = cx[1] + ry[1], v2 = cx[2] + ry[2];
            const float inv = 1.0f / std::sqrt(v0 * v0 + v1 * v1 + v2 * v2);
            o[0] = eye_v_[0], o[1] = eye_v_[1], o[2] = eye_v_[2];
            d[0] = v0 * inv, d[1] = v1 * inv, d[2] = v2 * inv;
        }
    }

    /// Perspective: column x → k sx right, row y → fwd + k sy up (the unnormalised direction is
    /// their sum). Orthographic: column x → (half / h) sx right, row y → eye_v + (half / h) sy up
    /// (the origin is their sum), voxel units.
    void init_ray_tables() {
        const Camera& c = cam_;
        ray_col_.resize(3 * size_t(c.width));
        ray_row_.resize(3 * size_t(c.height));
        double ev[3];
        for (int a = 0; a < 3; ++a) ev[a] = (c.eye[a] - g_.origin[a]) / h_, eye_v_[a] = float(ev[a]);
        const double s = c.orthographic ? rg_.half / h_ : rg_.k;
        for (int x = 0; x < c.width; ++x) {
            const double sx = (2.0 * (x + 0.5) / c.width - 1.0) * rg_.aspect;
            for (int a = 0; a < 3; ++a) ray_col_[3 * size_t(x) + a] = float(s * sx * rg_.right[a]);
        }
        for (int y = 0; y < c.height; ++y) {
            const double sy = 1.0 - 2.0 * (y + 0.5) / c.height;
            for (int a = 0; a < 3; ++a)
                ray_row_[3 * size_t(y) + a] = float((c.orthographic ? ev[a] : rg_.fwd[a]) + s * sy * rg_.up[a]);
        }
    }

    /// The bounding cone (cone_of) of pixels [x0, x1) × [y0, y1) in voxel units: one double
    /// centre ray, and a bound on the pixel rays' angles to it — perspective: from the frustum's
    /// size alone (cone_slope_bound), or for very wide frustums from the corner pixels'
    /// image-plane coordinates; orthographic: from the corner pixels' float origins. The
    /// image-plane footprint of a cone around the centre ray is an ellipse (convex), so the
    /// corner rays bound every pixel ray in between; the bounds are rounded up by more than the
    /// float pixel rays' error.
    void voxel_cone(int x0, int y0, int x1, int y1, float oc[3], float dc[3], float& a0, float& k) const {
        if (!cam_.orthographic) {
            // Every centre ray starts at the eye; in the camera's orthonormal frame a ray is
            // (1, a, b) = fwd + a right + b up. Every pixel centre of the rectangle is within its
            // half-diagonal δ of the centre (ca, cb) in (a, b): cone_slope_bound, one division.
            const double sx = rg_.k * rg_.aspect * (2.0 / cam_.width), sy = rg_.k * (2.0 / cam_.height);
            auto ra = [&](double xs) { return sx * xs - rg_.k * rg_.aspect; };
            auto rb = [&](double ys) { return rg_.k - sy * ys; };
            const double ca = ra(0.5 * (x0 + x1)), cb = rb(0.5 * (y0 + y1));
            double v[3];
            for (int a = 0; a < 3; ++a) v[a] = rg_.fwd[a] + ca * rg_.right[a] + cb * rg_.up[a];
            const double len = std::sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);  // |(1, ca, cb)|
            const double inv = 1.0 / len;
            for (int a = 0; a < 3; ++a) oc[a] = eye_v_[a], dc[a] = float(v[a] * inv);
            a0 = 0;
            const double da = 0.5 * sx * (x1 - x0 - 1), db = 0.5 * sy * (y1 - y0 - 1);
            // len is |c| to ~1e-16 relative, far inside the 1e-5 rounding-up below
            if (const double bound = cone_slope_bound(len, std::sqrt(da * da + db * db)); bound >= 0) {
                k = float(bound * (1 + 1e-5) + 3e-7);  // + the float pixel rays' error (a few 1e-8)
                return;
            }
            // A frustum as wide as the view: tan of the angle between a corner pixel's ray and
            // the centre ray, |v × c| / (v · c) with v × c = (a b0 − b a0, b − b0, a0 − a) — well
            // conditioned for tiny angles, no 3-D rays; the largest tan² by cross-multiplying.
            double num = 0, den = 1;
            for (double xs : {x0 + 0.5, x1 - 0.5})
                for (double ys : {y0 + 0.5, y1 - 0.5}) {
                    const double ax = ra(xs), by = rb(ys);
                    const double c0 = ax * cb - by * ca, c1 = by - cb, c2 = ca - ax;
                    const double dot = std::max(1 + ax * ca + by * cb, 1e-6);
                    const double n = c0 * c0 + c1 * c1 + c2 * c2, d = dot * dot;
                    if (n * den > num * d) num = n, den = d;
                }
            k = float(std::sqrt(num / den) * (1 + 1e-5) + 3e-7);  // + the float pixel rays' error (a few 1e-8)
            return;
        }
        double wo[3], wd[3];
        rg_.ray(0.5 * (x0 + x1), 0.5 * (y0 + y1), wo, wd);
        double co[3];
        for (int a = 0; a < 3; ++a) {
            co[a] = (wo[a] - g_.origin[a]) / h_;
            oc[a] = float(co[a]);
            dc[a] = float(wd[a]);
        }
        // orthographic: parallel rays, a cylinder through the corner pixels' float origins
        double amax = 0;
        for (int x : {x0, x1 - 1})
            for (int y : {y0, y1 - 1}) {
                float o[3], d[3];
                pixel_voxel_ray(x, y, o, d);
                const double e0 = o[0] - co[0], e1 = o[1] - co[1], e2 = o[2] - co[2];
                amax = std::max(amax, e0 * e0 + e1 * e1 + e2 * e2);
            }
        const double tol = 4e-7 * (std::fabs(co[0]) + std::fabs(co[1]) + std::fabs(co[2]) + n_);
        a0 = float(std::sqrt(amax) * (1 + 1e-6) + tol);
        k = 0;
    }

    float footprint(float t) const { return footprint0_ + footprint_slope_ * t; }

    /// Clip the ray to the domain box [0, N]^3.
    /// inv: 1 / d per axis (inverse_direction).
    bool clip(const float o[3], const float d[3], const float inv[3], float& t0, float& t1) const {
        t0 = 0, t1 = kInf;
        for (int a = 0; a < 3; ++a) {
            if (std::fabs(d[a]) < 1e-12f) {
                if (o[a] < 0 || o[a] > n_) return false;
                continue;
            }
            float ta = (0 - o[a]) * inv[a], tb = (n_ - o[a]) * inv[a];
            if (ta > tb) std::swap(ta, tb);
            t0 = std::max(t0, ta);
            t1 = std::min(t1, tb);
        }
        return t0 <= t1;
    }

    /// Ray parameter where it leaves box [lo, hi] (the ray is inside it at t).
    static float exit_t(const float o[3], const float d[3], const float inv[3], const float lo[3], const float hi[3]) {
        float te = kInf;
        for (int a = 0; a < 3; ++a) {
            if (d[a] > 1e-12f) te = std::min(te, (hi[a] - o[a]) * inv[a]);
            else if (d[a] < -1e-12f) te = std::min(te, (lo[a] - o[a]) * inv[a]);
        }
        return te;
    }

    /// 1 / d per axis: the divisions that clipping, far-cell exits and the DDA share.
    static void inverse_direction(const float d[3], float inv[3]) {
        for (int a = 0; a < 3; ++a) inv[a] = 1.0f / d[a];
    }

    size_t cell_index(int bx, int by, int bz) const { return (size_t(bx) * nb_ + by) * nb_ + bz; }
    size_t tile_index(int bx, int by, int bz) const {
        return (size_t(bx >> 3) * g_.tiles + (by >> 3)) * g_.tiles + (bz >> 3);
    }

    // ---- conservative clearance (radius of a ball free of the rendered surface) ---------
#if defined(__SSE2__)
    static __m128 load3(const float p[3]) { return _mm_setr_ps(p[0], p[1], p[2], 0.0f); }
#endif

    /// Cell of voxel point p, clamped into [0, N). (Scalar: its result starts the next loads; a
    /// four-lane form adds shuffles, a store and reloads to that chain.)
    void cell_of(const float p[3], int cell[3]) const {
        for (int a = 0; a < 3; ++a) cell[a] = clamped_cell(p[a], nb_ * 8 - 1);
    }

    /// Distance from p to the faces of box [lo, lo + size]³ (0 outside it).
    static float inner_distance(const float p[3], const float lo[3], float size) {
#if defined(__SSE2__)
        const __m128 P = load3(p), L = load3(lo);
        const __m128 m = _mm_min_ps(_mm_sub_ps(P, L), _mm_sub_ps(_mm_add_ps(L, _mm_set1_ps(size)), P));
        const __m128 m3 = _mm_min_ss(_mm_min_ss(m, _mm_shuffle_ps(m, m, 1)), _mm_shuffle_ps(m, m, 2));
        return std::max(_mm_cvtss_f32(m3), 0.0f);
#else
        float inner = kInf;
        for (int a = 0; a < 3; ++a) inner = std::min(inner, std::min(p[a] - lo[a], lo[a] + size - p[a]));
        return std::max(inner, 0.0f);
#endif
    }

    /// Whether p is in the closed domain box [0, N]³.
    bool in_domain(const float p[3]) const {
#if defined(__SSE2__)
        const __m128 P = load3(p);
        const __m128 in = _mm_and_ps(_mm_cmpge_ps(P, _mm_setzero_ps()), _mm_cmple_ps(P, _mm_set1_ps(n_)));
        return (_mm_movemask_ps(in) & 7) == 7;
#else
        return p[0] >= 0 && p[0] <= n_ && p[1] >= 0 && p[1] <= n_ && p[2] >= 0 && p[2] <= n_;
#endif
    }

    float ball(const float p[3]) const {
        // In the closed domain box (most queries): the projection below would be p itself.
        if (in_domain(p)) return inside_ball(p);
        float out = 0;
        float pc[3];  // p projected onto the domain box
        for (int a = 0; a < 3; ++a) {
            const float e = std::max(-p[a], p[a] - n_);
            if (e > 0) out += e * e;
            pc[a] = std::min(std::max(p[a], 0.0f), n_);
        }
        if (out > 0) {
            // Projection onto a convex set: |p − q|² ≥ |p − pc|² + |pc − q|² for every domain
            // point q, and |pc − q| ≥ C(pc) for every surface point q.
            const float c = std::max(inside_ball(pc), boundary_clearance_);
            return std::sqrt(out + c * c);
        }
        return inside_ball(p);
    }

    /// Clearance of a point of the closed domain box.
    float inside_ball(const float p[3]) const {
        int cell[3];
        cell_of(p, cell);
        const int bx = cell[0] >> 3, by = cell[1] >> 3, bz = cell[2] >> 3;
        const size_t ci = cell_index(bx, by, bz);
        const int b = brick_[ci];
        const float base[3] = {float(bx * 8), float(by * 8), float(bz * 8)};
        if (b >= 0) return std::max(brick_clearance(b, base, p), 0.0f);
        const float c = clear_[ci];
        if (c < 0) return 0;  // inside the solid (or the offset swallows the bound)
        // The segment to a surface point first leaves the closed box, whose points all have
        // clearance ≥ c: |p − q| ≥ dist(p, ∂box) + c.
        float r = inner_distance(p, base, 8.0f) + c;
        if (b <= -2) return std::max(r, sample_bound(-2 - b, base, p));  // an empty brick (in a node tile)
        const float tcl = tile_clear_[tile_index(bx, by, bz)];
        if (tcl >= 0) {
            const float tlo[3] = {float((bx >> 3) * 64), float((by >> 3) * 64), float((bz >> 3) * 64)};
            // Unclipped tile box: a segment to a surface point stays in the (convex) domain, so it
            // leaves the tile through a face inside the domain, which the 64³ box shares.
            r = std::max(r, inner_distance(p, tlo, 64.0f) + tcl);
        }
        return r;
    }

    /// Brick b's surface-cell mask (Sampler::surface_cells) and Lipschitz bound
    /// (Sampler::brick_gradient_bound), both filled on first use (tens of ns with SSE2);
    /// returns the bound.
    float fill(int b) const {
        const BrickInfo& e = info_[b];
        if (__builtin_expect(e.stamp.load(std::memory_order_acquire) == stamp_, 1)) return load_float(e.lip_bits);
        return fill_now(b);
    }
    /// fill's first use of brick b (out of line: the hot callers keep only the stamp check).
    __attribute__((noinline)) float fill_now(int b) const {
        BrickInfo& e = info_[b];
        uint64_t mask[8];
        s_.surface_cells(b, s_.brick_offset_voxels(b) - offset_, mask);
        for (int i = 0; i < 8; ++i) mask_[b].word[i].store(mask[i], std::memory_order_relaxed);
        const float lip = s_.brick_gradient_bound(b);
        store_float(e.lip_bits, lip);
        e.stamp.store(stamp_, std::memory_order_release);
        return lip;
    }
    const BrickMask& surface_cells(int b) const {
        fill(b);
        return mask_[b];
    }

    /// Brick b's entry for frustum queries (BrickExt), filled on first use.
    const BrickExt& extent(int b) const {
        const BrickExt& x = ext_[b];
        if (__builtin_expect(x.stamp.load(std::memory_order_acquire) == stamp_, 1)) return x;
        return extent_now(b);
    }
    /// extent's first use of brick b: its own bound and mask (fill), its stored neighbours'
    /// bounds (their fills), the least clearance of the neighbour cells without a brick (inside
    /// the domain: a segment between domain points stays in it).
    __attribute__((noinline)) const BrickExt& extent_now(int b) const {
        BrickExt& x = ext_[b];
        const float lip = fill(b);
        float l_ext = lip, reach = 8;
        const int cell = map_->brick_cell[b];
        if (cell < 0) {
            reach = 0, l_ext = kInf;  // not in the map once: no neighbourhood bound
        } else {
            const int cx = cell / (nb_ * nb_), cy = (cell / nb_) % nb_, cz = cell % nb_;
            for (int i = std::max(cx - 1, 0); i <= std::min(cx + 1, nb_ - 1); ++i)
                for (int j = std::max(cy - 1, 0); j <= std::min(cy + 1, nb_ - 1); ++j)
                    for (int k = std::max(cz - 1, 0); k <= std::min(cz + 1, nb_ - 1); ++k) {
                        const size_t ci = cell_index(i, j, k);
                        const int nb = stored_brick(brick_[ci]);
                        if (nb >= 0) l_ext = std::max(l_ext, fill(nb));
                        else reach = std::min(reach, std::max(clear_[ci], 0.0f));
                    }
        }
        store_float(x.inv_lip_bits, 1.0f / lip);
        store_float(x.inv_l_bits, 1.0f / l_ext);
        store_float(x.reach_bits, reach);
        x.stamp.store(stamp_, std::memory_order_release);
        return x;
    }

    /// The interpolant at p (in stored brick b, sample (0,0,0) at base) less the render offset;
    /// f: p's position in its cell. Trilinear with SSE2: the eight corner weights first (they
    /// wait only on p, not on the brick's bytes), then one dot product with the corners — a
    /// shorter chain after the corner loads than three rounds of lerps (frustum queries wait on
    /// it). The same interpolant as trilinear() up to float rounding.
    float brick_value(int b, const float base[3], const float p[3], float f[3]) const {
        int l[3];
        for (int a = 0; a < 3; ++a) {
            const float x = std::min(std::max(p[a] - base[a], 0.0f), 8.0f);
            l[a] = std::min(int(x), 7);
            f[a] = x - float(l[a]);
        }
#if defined(__SSE2__)
        if (opt_.interpolation == Interpolation::Trilinear) {
            const float x = f[0], y = f[1], z = f[2];
            // lanes (y, z) = 00, 01, 10, 11 as in Sampler::corners_affine
            const __m128 wyz = _mm_mul_ps(_mm_setr_ps(1 - y, 1 - y, y, y), _mm_setr_ps(1 - z, z, 1 - z, z));
            const __m128 w1 = _mm_mul_ps(wyz, _mm_set1_ps(x)), w0 = _mm_mul_ps(wyz, _mm_set1_ps(1 - x));
            __m128 lo, hi;
            s_.corners_affine(b, l[0], l[1], l[2], s_.brick_offset_voxels(b), s_.brick_scale_voxels(b), lo, hi);
            const __m128 v = _mm_add_ps(_mm_mul_ps(lo, w0), _mm_mul_ps(hi, w1));
            const __m128 v2 = _mm_add_ps(v, _mm_movehl_ps(v, v));
            return _mm_cvtss_f32(_mm_add_ss(v2, _mm_shuffle_ps(v2, v2, 1))) - offset_;
        }
#endif
        float c[8];
        s_.corners(b, l[0], l[1], l[2], c);
        return interp(c, f) - offset_;
    }

    /// The larger of a Lipschitz bound and bound (1): 1-Lipschitz d, the interpolant (value v at
    /// cell position f) within spread + e of it, the surface within E — valid anywhere. (1) is at
    /// most v − e − E (spread ≥ 0): its square root is skipped when it cannot win.
    float with_sample_bound(int b, float v, const float f[3], float via_lipschitz) const {
        const float via_d_max = v - s_.brick_quant_error(b) - e_max_;
        if (!(via_d_max > via_lipschitz)) return via_lipschitz;
        return std::max(via_d_max - corner_spread(f[0], f[1], f[2]), via_lipschitz);
    }

    /// The clearance of docs/TRACING.md for the fast modes: bounds (1) and (2) with the brick's
    /// own Lipschitz bound, and (3) across its faces with its neighbourhood's.
    float brick_clearance(int b, const float base[3], const float p[3]) const {
        const BrickExt& x = extent(b);
        float f[3];
        const float v = brick_value(b, base, p, f);
        const float inner = inner_distance(p, base, 8.0f);
        // (2) inside the brick (a surface point beyond its faces is further than they are); (3) in
        // the 3×3×3 bricks around it: the interpolant is continuous but for jumps of ≤ 2 e_max
        // at ≤ 3 faces (J), Lipschitz with L_ext; a segment into a cell without a brick first
        // leaves the box (inner) and then has at least M to go.
        const float via_lipschitz = std::max(std::min(v * load_float(x.inv_lip_bits), inner),
                                             std::min((v - jump_) * load_float(x.inv_l_bits), inner + load_float(x.reach_bits)));
        return with_sample_bound(b, v, f, via_lipschitz);
    }

    /// The same with the a-priori gradient bound √3 (1 + 2e) (1-Lipschitz samples) and bounds
    /// (1), (2) only: the plain sphere-tracing baseline, kept as it was so its query counts stay
    /// comparable.
    float brick_clearance_apriori(int b, const float base[3], const float p[3]) const {
        float f[3];
        const float v = brick_value(b, base, p, f);
        // (2) Inside one brick the interpolant itself is Lipschitz with constant lip (its partial
        // derivatives are blends of edge differences); valid for a surface point in this brick
        // (the segment stays in the convex box), and one outside is further than the box face.
        const float lip = kSqrt3 * (1 + 2 * s_.brick_quant_error(b));
        return with_sample_bound(b, v, f, std::min(v / lip, inner_distance(p, base, 8.0f)));
    }

    /// Bound (1) alone, for a point p in stored brick b (an empty one: (2) needs a surface in it).
    float sample_bound(int b, const float base[3], const float p[3]) const {
        float f[3];
        const float v = brick_value(b, base, p, f);
        return with_sample_bound(b, v, f, -kInf);
    }

    float interp(const float c[8], const float f[3]) const {
        return opt_.interpolation == Interpolation::Trilinear ? trilinear(c, f[0], f[1], f[2])
                                                              : tetrahedral(c, f[0], f[1], f[2]);
    }

    // ---- per-pixel tracing ----------------------------------------------------------------
    /// Per-pixel tracing: far cells are left at their exit plus their clearance (one query),
    /// stored bricks are walked cell by cell over their surface-cell masks (walk).
    Hit trace(const float o[3], const float d[3], float t_start, uint32_t& queries, TileCounters& tc) const {
        Hit hit;
        float inv[3], t0, t1;
        inverse_direction(d, inv);
        if (!clip(o, d, inv, t0, t1)) return hit;
        float t = std::max(t_start, t0);
        for (int step = 0; step < kMaxSteps && t <= t1; ++step) {
            float p[3];
            for (int a = 0; a < 3; ++a) p[a] = o[a] + t * d[a];
            int cell[3];
            cell_of(p, cell);
            const int bx = cell[0] >> 3, by = cell[1] >> 3, bz = cell[2] >> 3;
            const size_t ci = cell_index(bx, by, bz);
            if (const int b = brick_[ci]; b >= 0) {
                const int status = walk(o, d, inv, t, t1, b, cell, queries, tc, hit);
                if (status != kResume) return hit;
                continue;
            }
            ++queries;
            const float c = clear_[ci];
            if (c < 0) {  // the ray is inside the solid
                hit.hit = true, hit.t = t;
                for (int a = 0; a < 3; ++a) hit.n[a] = -d[a];
                return hit;
            }
            // No stored brick here, so no rendered surface: leave the cell box, then the exit
            // point's own ball (every point of the closed box has clearance ≥ c).
            const float base[3] = {float(bx * 8), float(by * 8), float(bz * 8)};
            const float hi[3] = {base[0] + 8, base[1] + 8, base[2] + 8};
            float t_next = exit_t(o, d, inv, base, hi) + c;
            const float tcl = tile_clear_[tile_index(bx, by, bz)];
            if (tcl >= 0) {  // a far tile: its box may be left further on
                const float tlo[3] = {float((bx >> 3) * 64), float((by >> 3) * 64), float((bz >> 3) * 64)};
                const float thi[3] = {tlo[0] + 64, tlo[1] + 64, tlo[2] + 64};
                t_next = std::max(t_next, exit_t(o, d, inv, tlo, thi) + tcl);
            }
            t = std::max(t_next, t) + kNudge;
        }
        return hit;
    }

    /// Plain sphere tracing (the baseline of docs/TRACING.md "Modes"): every step is the sampled
    /// clearance C(p) of the point itself (the Sampler's region lookup, no region-exit jumps, no
    /// brick map); the same cell-by-cell traversal near the surface.
    Hit trace_sphere(const float o[3], const float d[3], uint32_t& queries) const {
        Hit hit;
        float inv[3], t0, t1;
        inverse_direction(d, inv);
        if (!clip(o, d, inv, t0, t1)) return hit;
        float t = t0;
        for (int step = 0; step < kMaxSteps && t <= t1; ++step) {
            float p[3];
            for (int a = 0; a < 3; ++a) p[a] = o[a] + t * d[a];
            const Region r = s_.locate(p);
            ++queries;
            if (r.kind != RegionKind::Brick) {
                const float v = r.value - offset_;
                if (!(v > 0)) {
                    hit.hit = true, hit.t = t;
                    for (int a = 0; a < 3; ++a) hit.n[a] = -d[a];
                    return hit;
                }
                float inner = kInf;
                for (int a = 0; a < 3; ++a) inner = std::min(inner, std::min(p[a] - r.lo[a], r.hi[a] - p[a]));
                t += std::max(std::max(inner, 0.0f) + std::max(v - e_max_, 0.0f), kNudge);
                continue;
            }
            const float base[3] = {r.lo[0], r.lo[1], r.lo[2]};
            const float clearance = brick_clearance_apriori(r.brick, base, p);
            if (clearance > std::max(kSwitch, footprint(t))) {
                t += clearance;
                continue;
            }
            const int status = cells(o, d, inv, t, t1, queries, hit);
            if (status != kResume) return hit;
        }
        return hit;
    }

    static constexpr int kHit = 0, kMiss = 1, kResume = 2;

    /// 3D DDA state of the ray at t: its cell, the steps and the crossing parameters.
    /// cell_given: cell already holds the cell of o + t d (clamped_cell of the same floats).
    void dda_init(const float o[3], const float d[3], const float inv3[3], float t, int cell[3], int stepc[3],
                  float tmax[3], float tdelta[3], bool cell_given = false) const {
        const int N = g_.resolution;
        for (int a = 0; a < 3; ++a) {
            if (!cell_given) cell[a] = clamped_cell(o[a] + t * d[a], N - 1);
            const float inv = inv3[a];
            if (d[a] > 1e-12f) {
                stepc[a] = 1, tdelta[a] = inv, tmax[a] = (float(cell[a] + 1) - o[a]) * inv;
            } else if (d[a] < -1e-12f) {
                stepc[a] = -1, tdelta[a] = -inv, tmax[a] = (float(cell[a]) - o[a]) * inv;
            } else {
                stepc[a] = 0, tdelta[a] = kInf, tmax[a] = kInf;
            }
        }
    }

    /// The fast modes' walk (docs/TRACING.md "Surface-cell walk"): 3D DDA from t through stored
    /// bricks. A cell is read (one query) and solved exactly only where the brick's surface-cell
    /// mask has its bit; every other cell has all corners > 0, so no root, and is crossed with a
    /// bit test. Returns kHit (hit filled), kMiss (left the domain) or kResume (entered a brick
    /// cell without stored samples; t is just inside it).
    /// b_first: the stored brick holding the ray's point at t, whose cell is cell_first (the
    /// caller looked them up).
    int walk(const float o[3], const float d[3], const float inv[3], float& t, float t_end, int b_first,
             const int cell_first[3], uint32_t& queries, TileCounters& tc, Hit& hit) const {
        const int N = g_.resolution;
        int cell[3] = {cell_first[0], cell_first[1], cell_first[2]}, stepc[3];
        float tmax[3], tdelta[3];
        dda_init(o, d, inv, t, cell, stepc, tmax, tdelta, /*cell_given=*/true);
        // Inside a brick the cell is its local index li = 64 lx + 8 ly + lz (the mask's bit), and
        // the cells left along each axis (this one included) are the bytes of `left`: the brick
        // is left when one of them runs out. An axis the ray does not move along keeps 0x7f.
        Crossings cross(tmax, tdelta);
        const int sx = stepc[0], sy = stepc[1], sz = stepc[2];
        const int dli[5] = {0, 64 * sx, 8 * sy, 0, sz};        // by Crossings::step()'s bit
        const uint32_t dleft[5] = {0, 1u, 1u << 8, 0, 1u << 16};
        int bx = cell[0] & ~7, by = cell[1] & ~7, bz = cell[2] & ~7;  // the brick's first cell
        auto cells_left = [](int l, int s) { return uint32_t(s > 0 ? 8 - l : s < 0 ? l + 1 : 0x7f); };
        uint32_t left = cells_left(cell[0] & 7, sx) | cells_left(cell[1] & 7, sy) << 8 |
                        cells_left(cell[2] & 7, sz) << 16 | 0x7fu << 24;
        int li = ((cell[0] & 7) << 6) | ((cell[1] & 7) << 3) | (cell[2] & 7);
        int b = b_first;
        float off, sc;
        const std::atomic<uint64_t>* mask = enter_brick(b, off, sc);
        const float t_call = t;
        float t_in = t;
        uint64_t steps = 0;
        int status = kResume;
        for (int iter = 0; iter < 3 * N + 3; ++iter) {
            const float t_out = std::min(cross.next(), t_end);
            ++steps;
            if ((mask[li >> 6].load(std::memory_order_relaxed) >> (li & 63)) & 1) {
                ++queries;
                const int lx = li >> 6, ly = (li >> 3) & 7, lz = li & 7;
                const int here[3] = {bx + lx, by + ly, bz + lz};
#if defined(__SSE2__)
                __m128 lo, hi;  // the corners in registers
                s_.corners_affine(b, lx, ly, lz, off, sc, lo, hi);
                const bool found = cells_.solve_cell(o, d, here, lo, hi, t_in, t_out, hit);
#else
                float c[8];
                s_.corners_affine(b, lx, ly, lz, off, sc, c);
                const bool found = cells_.solve_cell(o, d, here, c, t_in, t_out, hit);
#endif
                if (found) {
                    status = kHit;
                    break;
                }
            }
            if (t_out >= t_end) {
                t = t_end;
                status = kMiss;
                break;
            }
            const int axis = cross.step();
            li += dli[axis];
            left -= dleft[axis];
            t_in = t_out;
            if ((left - 0x01010101u) & ~left & 0x80808080u) {  // a byte ran out: into the next brick
                if (!(left & 0xffu)) bx += 8 * sx, left |= 8u, li -= 512 * sx;  // li: back into [0, 512)
                if (!(left & 0xff00u)) by += 8 * sy, left |= 8u << 8, li -= 64 * sy;
                if (!(left & 0xff0000u)) bz += 8 * sz, left |= 8u << 16, li -= 8 * sz;
                if (unsigned(bx) >= unsigned(N) || unsigned(by) >= unsigned(N) || unsigned(bz) >= unsigned(N)) {
                    t = t_end;
                    status = kMiss;
                    break;
                }
                b = brick_[cell_index(bx >> 3, by >> 3, bz >> 3)];
                if (b < 0) {
                    t = std::max(t_in, t_call) + kNudge;
                    break;
                }
                mask = enter_brick(b, off, sc);
            }
        }
        if (status == kResume && b >= 0) t = std::max(t_in, t_call) + kNudge;  // out of iterations
        tc.cell_steps += steps;
        return status;
    }

    /// Entering stored brick b: its lines are fetched in parallel (the cells this ray reads next
    /// are in it), its surface-cell mask is filled if it is not yet and returned, and off / sc
    /// get its dequantization in voxels with the render offset subtracted.
    const std::atomic<uint64_t>* enter_brick(int b, float& off, float& sc) const {
        off = s_.brick_offset_voxels(b) - offset_, sc = s_.brick_scale_voxels(b);
        const char* q = static_cast<const char*>(g_.brick_data) + size_t(b) * brick_bytes_;
        if (brick_bytes_ == 729) {  // 8 bits: 12 or 13 lines, unrolled
#pragma GCC unroll 12
            for (int i = 0; i < 12; ++i) __builtin_prefetch(q + 64 * i);
            __builtin_prefetch(q + 728);
        } else {
            for (size_t i = 0; i < brick_bytes_; i += 64) __builtin_prefetch(q + i);
            __builtin_prefetch(q + brick_bytes_ - 1);
        }
        return surface_cells(b).word;
    }

    /// Plain sphere tracing's cell-by-cell traversal (3D DDA) from t: every cell is read (one
    /// query each; not the first, which the caller's query just read) and solved exactly when a
    /// corner is ≤ 0. Returns kHit (hit filled), kMiss (left the domain) or kResume (a cell well
    /// above the surface, or a brick without samples: back to sphere steps from t).
    int cells(const float o[3], const float d[3], const float inv[3], float& t, float t_end, uint32_t& queries,
              Hit& hit) const {
        const int N = g_.resolution;
        int cell[3], stepc[3];
        float tmax[3], tdelta[3];
        dda_init(o, d, inv, t, cell, stepc, tmax, tdelta);
        const float resume_above = kSwitch + 2 * e_max_ + 1;
        size_t brick_key = ~size_t(0);
        int b = -1;
        float off = 0, sc = 0;
        float t_in = t;
        for (int iter = 0; iter < 3 * N + 3; ++iter) {
            const float t_out = std::min(std::min(tmax[0], tmax[1]), std::min(tmax[2], t_end));
            const size_t key = cell_index(cell[0] >> 3, cell[1] >> 3, cell[2] >> 3);
            if (key != brick_key) {  // the brick is looked up once per brick, not per cell
                b = stored_brick(brick_[key]);  // plain sphere tracing walks empty bricks too
                brick_key = key;
                if (b >= 0) off = s_.brick_offset_voxels(b) - offset_, sc = s_.brick_scale_voxels(b);
            }
            if (iter > 0) ++queries;
            if (b < 0) {
                t = t_in;
                return kResume;
            }
            float c[8];
            s_.corners_affine(b, cell[0] & 7, cell[1] & 7, cell[2] & 7, off, sc, c);
            const float cmin = std::min(std::min(std::min(c[0], c[1]), std::min(c[2], c[3])),
                                        std::min(std::min(c[4], c[5]), std::min(c[6], c[7])));
            if (cmin <= 0 && cells_.solve_cell(o, d, cell, c, t_in, t_out, hit)) return kHit;
            if (t_out >= t_end) {
                t = t_end;
                return kMiss;
            }
            if (cmin > resume_above) {
                t = t_out;
                return kResume;
            }
            const int axis = (tmax[0] < tmax[1]) ? (tmax[0] < tmax[2] ? 0 : 2) : (tmax[1] < tmax[2] ? 1 : 2);
            cell[axis] += stepc[axis];
            if (cell[axis] < 0 || cell[axis] >= N) {
                t = t_end;
                return kMiss;
            }
            tmax[axis] += tdelta[axis];
            t_in = t_out;
        }
        t = t_in;
        return kResume;
    }


    // ---- shading ----------------------------------------------------------------------
    /// Pixel (px, py) traced from t_start, or further where `free_ball` holds the ray's point
    /// at t_start (the segment up to where the ray leaves the ball is free).
    void trace_and_shade(int px, int py, float t_start, TileCounters& tc, const Ball& free_ball = Ball()) const {
        float o[3], d[3];
        pixel_voxel_ray(px, py, o, d);
        if (free_ball.r > 0) {
            const float p[3] = {o[0] + t_start * d[0], o[1] + t_start * d[1], o[2] + t_start * d[2]};
            t_start += free_ball.exit_along(p, d);
        }
        uint32_t q = 0;
        const Hit hit = opt_.mode == TraceMode::Sphere ? trace_sphere(o, d, q) : trace(o, d, t_start, q, tc);
        Staging& img = *tc.out;
        const size_t i = img.at(px, py);
        img.queries[i] = q;
        tc.pixel(q, hit.hit);
        if (!hit.hit) {
            img.background(i, 1, kBackground);
            return;
        }
        float n[3];
        const float shade = shade_hit(o, d, hit, n, tc.ao_queries);
        img.depth[i] = float(hit.t * h_);
        img.mask[i] = 1;
        for (int a = 0; a < 3; ++a) img.normal[3 * i + a] = n[a];
        for (int a = 0; a < 3; ++a) img.rgb[3 * i + a] = kAlbedo[a] * shade;
    }

    /// The colour of image point (xs, ys) (pixel units, pixel centres at +0.5) traced on its
    /// own from t_start, or further where `free_ball` holds the ray's point there (as
    /// trace_and_shade): one sample of the anti-aliasing pass.
    void sample_colour(double xs, double ys, float t_start, const Ball& free_ball, float rgb[3],
                       TileCounters& tc) const {
        double wo[3], wd[3];
        rg_.ray(xs, ys, wo, wd);
        float o[3], d[3];
        for (int a = 0; a < 3; ++a) o[a] = float((wo[a] - g_.origin[a]) / h_), d[a] = float(wd[a]);
        if (free_ball.r > 0) {
            const float p[3] = {o[0] + t_start * d[0], o[1] + t_start * d[1], o[2] + t_start * d[2]};
            t_start += free_ball.exit_along(p, d);
        }
        uint32_t q = 0;
        const Hit hit = opt_.mode == TraceMode::Sphere ? trace_sphere(o, d, q) : trace(o, d, t_start, q, tc);
        tc.aa_queries += q;
        if (!hit.hit) {
            for (int a = 0; a < 3; ++a) rgb[a] = kBackground[a];
            return;
        }
        float n[3];
        const float shade = shade_hit(o, d, hit, n, tc.ao_queries);
        for (int a = 0; a < 3; ++a) rgb[a] = kAlbedo[a] * shade;
    }

    /// Headlight Lambert × ambient occlusion of a hit of ray (o, d) (voxel units); n: the unit
    /// normal (the interpolant's gradient direction; −d where it vanishes).
    float shade_hit(const float o[3], const float d[3], const Hit& hit, float n[3], uint64_t& ao_queries) const {
        for (int a = 0; a < 3; ++a) n[a] = hit.n[a];
        float len = std::sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
        if (!(len > 0)) n[0] = -d[0], n[1] = -d[1], n[2] = -d[2], len = 1;
        const float inv_len = 1.0f / len;
        for (int a = 0; a < 3; ++a) n[a] *= inv_len;
        const float lambert = std::fabs(n[0] * d[0] + n[1] * d[1] + n[2] * d[2]);
        if (!opt_.ambient_occlusion) return 0.12f + 0.88f * lambert;
        // Four field samples along the outward normal, at k/4 of the range where the grid's
        // values are distances (the band, less the render offset): a sample closer to some
        // surface than to this point is occluded by it (Quilez-style, weights halving). Values
        // beyond the band are lower bounds (the clamp, far-field bounds), so each read is capped
        // at the range: a bound reads as "unoccluded", never as an occluder. The first
        // ao_noise_ of a shortfall is the interpolant's error, not occlusion: at a convex edge
        // the zero set cuts the corner and the samples fall short by up to half a voxel.
        // The four points are independent: one value4 call overlaps their lookups.
        float p[4][3], value[4];
        for (int k = 0; k < 4; ++k)
            for (int a = 0; a < 3; ++a) p[k][a] = o[a] + hit.t * d[a] + n[a] * (0.25f * float(k + 1) * ao_range_);
        s_.value4(p, opt_.interpolation, value);
        ao_queries += 4;
        float occ = 0, w = 0.5f;
        for (int k = 1; k <= 4; ++k, w *= 0.5f) {
            const float dist = 0.25f * k * ao_range_;
            const float v = std::min(value[k - 1] - offset_, ao_range_);
            occ += w * std::min(std::max((dist - v - ao_noise_) / dist, 0.0f), 1.0f);
        }
        const float ao = std::min(std::max(1.0f - 1.6f * occ, 0.0f), 1.0f);
        return (0.12f + 0.88f * lambert) * ao;
    }

    // ---- where anti-aliasing samples start -----------------------------------------------
    /// Where each of pixel (px, py)'s samples at image points (xs[j], ys[j]) may start: the stop
    /// t (and ball) of the deepest frustum of the pixel's quadtree path whose cone, and its
    /// ancestors' cones, hold the sample's ray (docs/TRACING.md "Anti-aliasing"); t stays 0
    /// for a sample outside the tile's cone. The path ends at the frustum that handed the pixel
    /// to per-pixel tracing (or missed).
    void sample_starts(int px, int py, const double xs[4], const double ys[4], const FrustumStop* stops, float t[4],
                       Ball ball[4]) const {
        const int ts = opt_.tile_size, tx = px / ts, ty = py / ts;
        const FrustumStop* tile = stops + (size_t(ty) * tiles_x_ + tx) * tile_stops_;
        int x0 = tx * ts, y0 = ty * ts, x1 = std::min(x0 + ts, cam_.width), y1 = std::min(y0 + ts, cam_.height);
        bool inside[4] = {true, true, true, true};
        for (int node = 0; x1 - x0 > 1 || y1 - y0 > 1;) {
            const FrustumStop& stop = tile[node];
            bool any = false;
            for (int j = 0; j < 4; ++j)
                if (inside[j] && (inside[j] = cone_holds(x0, y0, x1, y1, xs[j], ys[j])))
                    t[j] = stop.t, ball[j] = stop.ball, any = true;
            if (!any || !stop.split) return;
            // the child holding the pixel, as split() makes them
            const int xm = (x1 - x0) > 1 ? (x0 + x1) / 2 : x1, ym = (y1 - y0) > 1 ? (y0 + y1) / 2 : y1;
            node = 4 * node + 1 + (px >= xm) + 2 * (py >= ym);
            (px >= xm ? x0 : x1) = xm;
            (py >= ym ? y0 : y1) = ym;
        }
    }

    /// Whether voxel_cone(x0, y0, x1, y1) holds the ray through image point (xs, ys).
    bool cone_holds(int x0, int y0, int x1, int y1, double xs, double ys) const {
        return cone_holds_image_point(x0, y0, x1, y1, xs, ys, 2.0 * rg_.aspect / cam_.width, 2.0 / cam_.height,
                                      rg_.aspect, rg_.k, cam_.orthographic);
    }

    // ---- recursive frustum tracing --------------------------------------------------------
    /// One frustum's march along its centre ray (docs/TRACING.md, "Recursive frustum tracing").
    struct March {
        int x0, y0, x1, y1;
        int node;                   // its index among the tile's frustums (FrustumStop)
        float oc[3], dc[3], a0, k;  // voxel_cone
        float t, tq;                // proven empty up to t; the next query point
        Ball last;                  // the last ball that reached back to t (passed to children)
        int steps;
        enum { kGoing, kStopped, kMissed } state = kStopped;  // (set by march_begin)
    };

    /// Frustum [x0, x1) × [y0, y1) from t; where the parent's free ball holds its centre point
    /// at t, its first step comes from the ball inside that one (no query).
    void march_begin(March& m, int x0, int y0, int x1, int y1, int node, float t, const Ball& parent,
                     TileCounters& tc) const {
        ++tc.frustums;
        m.x0 = x0, m.y0 = y0, m.x1 = x1, m.y1 = y1, m.node = node;
        voxel_cone(x0, y0, x1, y1, m.oc, m.dc, m.a0, m.k);
        // Perspective: a little before the parent's t, so that every pixel ray's part before the
        // child's proof lies in the parent's (frustum_child_start); orthographic centre rays
        // are parallel, with origins in one plane normal to them: the same parameters.
        if (!cam_.orthographic) t = frustum_child_start(t, m.k);
        // No domain point (so no surface) projects on the centre ray before the nearest box
        // corner's projection: a linear function over the box is smallest at a vertex. (Where
        // the centre point at t is in the box, that projection is at most t: children inside.)
        float p[3];
        for (int a = 0; a < 3; ++a) p[a] = m.oc[a] + t * m.dc[a];
        m.t = t;
        if (!in_domain(p)) {
            float t_box = kInf;
            for (int i = 0; i < 8; ++i) {
                const float corner[3] = {(i & 4) ? n_ : 0.0f, (i & 2) ? n_ : 0.0f, (i & 1) ? n_ : 0.0f};
                t_box = std::min(t_box, (corner[0] - m.oc[0]) * m.dc[0] + (corner[1] - m.oc[1]) * m.dc[1] +
                                            (corner[2] - m.oc[2]) * m.dc[2]);
            }
            if (t_box - kNudge > t) {
                m.t = t_box - kNudge;
                for (int a = 0; a < 3; ++a) p[a] = m.oc[a] + m.t * m.dc[a];
            }
        }
        m.tq = m.t;
        m.steps = 0;
        m.state = March::kGoing;
        m.last = Ball();
        if (parent.r > 0) {
            const float dt = frustum_step(parent.reach(p), m.a0, m.k, m.t);
            if (dt > 0) {
                m.tq = m.t + opt_.over_relaxation * dt;
                m.t += dt;
                m.last = parent;
            }
        }
    }

    /// One query of the march. Over-relaxed stepping (Keinert et al. 2014, "Enhanced sphere
    /// tracing"): query ω steps ahead; where that ball does not reach back to the proven-empty t,
    /// fall back to t.
    void march_step(March& m, TileCounters& tc) const {
        if (m.steps++ >= kMaxSteps) {
            m.state = March::kStopped;
            return;
        }
        if (m.t > t_far_) {  // the whole frustum is past the domain: every pixel misses
            m.state = March::kMissed;
            return;
        }
        float p[3];
        for (int a = 0; a < 3; ++a) p[a] = m.oc[a] + m.tq * m.dc[a];
        const float R = ball(p);
        ++tc.frustum_queries;
        const float rho = m.a0 + m.k * m.tq;
        const bool near = R <= rho * (1 + opt_.split_margin) + kMinAdvance;
        if (m.tq > m.t && !(frustum_back_cover(R, m.a0, m.k, m.tq) >= m.tq - m.t)) {
            // The over-relaxed step went too far: the ball at tq does not reach back to t.
            if (near) m.state = March::kStopped;  // the surface is close ahead: split at t
            m.tq = m.t;
            return;
        }
        m.t = m.tq;  // empty up to tq (covered, or tq was t)
        for (int a = 0; a < 3; ++a) m.last.p[a] = p[a];
        m.last.r = R;
        if (near) {
            m.state = March::kStopped;
            return;
        }
        const float dt = frustum_step(R, m.a0, m.k, m.tq);
        m.tq = m.t + opt_.over_relaxation * dt;
        m.t += dt;
    }

    /// Recursive frustum tracing of pixels [x0, x1) × [y0, y1) from t (the tile: one frustum).
    void frustum(int x0, int y0, int x1, int y1, float t, TileCounters& tc) const {
        const int rect[4] = {x0, y0, x1, y1}, root = 0;
        march_all(&rect, &root, 1, t, Ball(), tc);
    }

    /// Frustums for rectangles {x0, y0, x1, y1} (single pixels are traced at once), all from t.
    /// Their marches are independent chains of queries (each query waits for the last one's
    /// result): stepping them in turn lets the core overlap them.
    /// parent: the free ball the rectangles' frustum stopped with (r ≤ 0: none); nodes: their
    /// indices among the tile's frustums.
    void march_all(const int (*rects)[4], const int* nodes, int n_rects, float t, const Ball& parent,
                   TileCounters& tc) const {
        March m[4];
        int n = 0;
        for (int r = 0; r < n_rects; ++r) {
            const int x0 = rects[r][0], y0 = rects[r][1], x1 = rects[r][2], y1 = rects[r][3];
            if (x1 - x0 == 1 && y1 - y0 == 1) trace_and_shade(x0, y0, t, tc, parent);
            else march_begin(m[n++], x0, y0, x1, y1, nodes[r], t, parent, tc);
        }
        for (bool going = true; going;) {
            going = false;
            for (int i = 0; i < n; ++i)
                if (m[i].state == March::kGoing) {
                    march_step(m[i], tc);
                    going = true;
                }
        }
        for (int i = 0; i < n; ++i) finish_march(m[i], tc);
    }

    /// A stopped march: its pixels miss, go to the walk, or to 4 children.
    void finish_march(const March& m, TileCounters& tc) const {
        const bool walk = m.state == March::kMissed ||
                          (m.x1 - m.x0 <= 4 && m.y1 - m.y0 <= 4 && m.a0 + m.k * m.t < kWalkBelow);
        if (tc.stops) tc.stops[m.node] = {m.last, m.t, !walk};
        if (m.state == March::kMissed) {
            miss(m.x0, m.y0, m.x1, m.y1, tc);
            return;
        }
        // A small frustum (≤ 4×4 pixels) whose cross-section is already narrow (fine pixels) hands
        // its pixels to the walk here rather than to 2×2 frustums: they cross a few more cells
        // (bit tests), which costs less than the 2×2 level's queries near the surface.
        if (walk) {
            for (int y = m.y0; y < m.y1; ++y)
                for (int x = m.x0; x < m.x1; ++x) trace_and_shade(x, y, m.t, tc, m.last);
            return;
        }
        split(m.x0, m.y0, m.x1, m.y1, m.node, m.t, m.last, tc);
    }

    /// The (up to 4) children of [x0, x1) × [y0, y1) (2 when one side is a single pixel),
    /// starting where the parent stopped: its frustum up to t is free.
    void split(int x0, int y0, int x1, int y1, int node, float t, const Ball& parent, TileCounters& tc) const {
        const int xm = (x1 - x0) > 1 ? (x0 + x1) / 2 : x1, ym = (y1 - y0) > 1 ? (y0 + y1) / 2 : y1;
        int kids[4][4], nodes[4];
        int n = 0;
        auto add = [&](int quadrant, int a0, int b0, int a1, int b1) {
            if (a0 >= a1 || b0 >= b1) return;
            kids[n][0] = a0, kids[n][1] = b0, kids[n][2] = a1, kids[n][3] = b1;
            nodes[n++] = 4 * node + 1 + quadrant;
        };
        add(0, x0, y0, xm, ym), add(1, xm, y0, x1, ym), add(2, x0, ym, xm, y1), add(3, xm, ym, x1, y1);
        march_all(kids, nodes, n, t, parent, tc);
    }

    /// Pixels [x0, x1) × [y0, y1) miss (no queries): row by row.
    void miss(int x0, int y0, int x1, int y1, TileCounters& tc) const {
        const size_t w = size_t(x1 - x0);
        Staging& img = *tc.out;
        tc.histogram[0] += w * size_t(y1 - y0);
        if (x0 == img.x0 && y0 == img.y0 && int(w) == img.w && y1 - y0 == img.h) {
            img.missed = true;  // the whole tile: flush writes the background row to every row
            return;
        }
        for (int y = y0; y < y1; ++y) {
            const size_t i = img.at(x0, y);
            std::memset(img.queries.data() + i, 0, w * sizeof(uint32_t));
            img.background(i, w, kBackground);
        }
    }

    static constexpr float kAlbedo[3] = {0.85f, 0.80f, 0.72f};

    Sampler s_;
    const GridView& g_;
    const Camera& cam_;
    const RayGen rg_;
    const RenderOptions& opt_;
    float n_;
    CellSolver cells_;               // the exact cell solve (cell_solve.h)
    double h_;
    float offset_, e_max_;
    float ao_range_, ao_noise_;      // shade_hit: voxels
    float fwd_[3];
    float eye_v_[3];                 // eye, voxel units
    std::vector<float> ray_col_, ray_row_;  // init_ray_tables
    float footprint0_, footprint_slope_;
    float boundary_clearance_;
    float t_far_;
    int tiles_x_ = 0;                // screen tiles per row
    size_t tile_stops_ = 0;          // frustums of one tile's quadtree at most
    int nb_ = 0;                     // brick cells per axis
    std::shared_ptr<const BrickMap> map_;
    const int32_t* brick_ = nullptr;      // map_'s arrays
    const float* clear_ = nullptr;
    const float* tile_clear_ = nullptr;
    std::shared_ptr<BrickTable> table_;  // per stored brick, filled on first use
    BrickMask* mask_ = nullptr;          // table_'s entries
    BrickInfo* info_ = nullptr;
    BrickExt* ext_ = nullptr;
    float jump_ = 0;                     // J of docs/TRACING.md: 6 e_max
    uint32_t stamp_ = 0;                 // table_'s stamp
    size_t brick_bytes_ = 0;             // one brick's samples
};

constexpr float Tracer::kAlbedo[3];

}  // namespace

namespace {
/// Copies n bytes to dst; streaming stores when both ends are 16-byte aligned and n is a
/// multiple of 16 (dst lines are not read first and not kept in the caches).
void copy_out(void* dst, const void* src, size_t n) {
#if defined(__SSE2__)
    if ((reinterpret_cast<uintptr_t>(dst) & 15) == 0 && (n & 15) == 0) {
        auto* d = static_cast<__m128i*>(dst);
        const auto* s = static_cast<const unsigned char*>(src);
        for (size_t i = 0; i < n / 16; ++i) _mm_stream_si128(d + i, _mm_loadu_si128(reinterpret_cast<const __m128i*>(s + 16 * i)));
        return;
    }
#endif
    std::memcpy(dst, src, n);
}
void stream_fence() {
#if defined(__SSE2__)
    _mm_sfence();
#endif
}
/// n colour values as 8 bits (RenderImages::rgb8), in float as numpy's
/// (clip(rgb, 0, 1) * 255 + 0.5).astype(uint8) computes them; NaN gives 0. With SSE2 sixteen at
/// a time (the same float operations; GCC leaves the scalar loop unvectorised, 1.3 ns a value).
void to_8_bits(const float* c, size_t n, uint8_t* out) {
    size_t i = 0;
#if defined(__SSE2__)
    const __m128 zero = _mm_setzero_ps(), one = _mm_set1_ps(1.0f), k = _mm_set1_ps(255.0f), half = _mm_set1_ps(0.5f);
    auto four = [&](const float* p) {
        const __m128 v = _mm_min_ps(_mm_max_ps(_mm_loadu_ps(p), zero), one);  // max(NaN, 0) is 0
        return _mm_cvttps_epi32(_mm_add_ps(_mm_mul_ps(v, k), half));
    };
    for (; i + 16 <= n; i += 16) {
        const __m128i lo = _mm_packs_epi32(four(c + i), four(c + i + 4));
        const __m128i hi = _mm_packs_epi32(four(c + i + 8), four(c + i + 12));
        _mm_storeu_si128(reinterpret_cast<__m128i*>(out + i), _mm_packus_epi16(lo, hi));
    }
#endif
    for (; i < n; ++i) {
        const float v = c[i] > 0.0f ? (c[i] < 1.0f ? c[i] : 1.0f) : 0.0f;
        out[i] = uint8_t(v * 255.0f + 0.5f);
    }
}
/// The staged tile into the images (its 8-bit colours from the staged ones, still in L1).
void flush(Staging& t, RenderImages& img, const float background[3]) {
    const size_t w = size_t(t.w);
    // a tile that missed whole: every row from the background row (source stride 0)
    const Pixels& src_px = t.missed ? t.background_row(background) : t;
    const size_t stride = t.missed ? 0 : w;
    for (int r = 0; r < t.h; ++r) {
        const size_t src = size_t(r) * stride, dst = size_t(t.y0 + r) * img.width + t.x0;
        copy_out(img.depth.data() + dst, src_px.depth.data() + src, w * sizeof(float));
        copy_out(img.queries.data() + dst, src_px.queries.data() + src, w * sizeof(uint32_t));
        copy_out(img.rgb.data() + 3 * dst, src_px.rgb.data() + 3 * src, 3 * w * sizeof(float));
        copy_out(img.normal.data() + 3 * dst, src_px.normal.data() + 3 * src, 3 * w * sizeof(float));
        std::memcpy(img.mask.data() + dst, src_px.mask.data() + src, w);
        if (img.rgb8.size()) to_8_bits(src_px.rgb.data() + 3 * src, 3 * w, img.rgb8.data() + 3 * dst);
    }
}
/// Pixel (x, y) of the one-sample image is on an edge: a neighbour (of 8) differs in coverage,
/// or one of its 4 neighbours differs in shade by more than kEdgeContrast in some channel.
constexpr float kEdgeContrast = 0.1f;
bool is_edge(const RenderImages& img, int x, int y) {
    const int w = img.width, h = img.height;
    const size_t i = size_t(y) * w + x;
    for (int dy = -1; dy <= 1; ++dy)
        for (int dx = -1; dx <= 1; ++dx) {
            const int xn = x + dx, yn = y + dy;
            if ((dx == 0 && dy == 0) || xn < 0 || yn < 0 || xn >= w || yn >= h) continue;
            const size_t j = size_t(yn) * w + xn;
            if (img.mask[j] != img.mask[i]) return true;
            if (dx != 0 && dy != 0) continue;
            for (int a = 0; a < 3; ++a)
                if (std::fabs(img.rgb[3 * j + a] - img.rgb[3 * i + a]) > kEdgeContrast) return true;
        }
    return false;
}

/// is_edge of every pixel of row y, into out[0, width). Inner pixels without its bounds checks:
/// the eight coverage tests at once, then, where all nine are missed, no shade test (a missed
/// pixel holds the background colour, one for all), else the four neighbours' shade tests.
void edge_row(const RenderImages& img, int y, uint8_t* out) {
    const int w = img.width, h = img.height;
    if (y == 0 || y == h - 1 || w < 3) {
        for (int x = 0; x < w; ++x) out[x] = is_edge(img, x, y);
        return;
    }
    out[0] = is_edge(img, 0, y), out[w - 1] = is_edge(img, w - 1, y);
    const uint8_t* m0 = img.mask.data() + size_t(y - 1) * w;  // rows y − 1, y, y + 1
    const uint8_t* m1 = m0 + w;
    const uint8_t* m2 = m1 + w;
    const float* c = img.rgb.data() + 3 * size_t(y) * w;
    const float* up = c - 3 * size_t(w);
    const float* down = c + 3 * size_t(w);
    for (int x = 1; x < w - 1; ++x) {
        const uint8_t m = m1[x];
        const int coverage = (m0[x - 1] ^ m) | (m0[x] ^ m) | (m0[x + 1] ^ m) | (m1[x - 1] ^ m) | (m1[x + 1] ^ m) |
                             (m2[x - 1] ^ m) | (m2[x] ^ m) | (m2[x + 1] ^ m);
        if (coverage != 0 || m == 0) {
            out[x] = coverage != 0;
            continue;
        }
        bool shade = false;
        for (int a = 0; a < 3; ++a) {
            const size_t i = 3 * size_t(x) + a;
            const float v = c[i];
            shade |= (std::fabs(up[i] - v) > kEdgeContrast) | (std::fabs(c[i - 3] - v) > kEdgeContrast) |
                     (std::fabs(c[i + 3] - v) > kEdgeContrast) | (std::fabs(down[i] - v) > kEdgeContrast);
        }
        out[x] = shade;
    }
}
}  // namespace

std::string render(const GridView& grid, const Camera& cam, const RenderOptions& opt, RenderImages& img,
                   RenderStats& stats, TraceCache* cache) {
    if (std::string err = cache ? cache->state().validate(grid) : grid.validate(); !err.empty())
        return "invalid grid: " + err;
    if (cam.width <= 0 || cam.height <= 0) return "image size must be positive";
    if (cam.orthographic ? !(cam.ortho_height > 0) : !(cam.fov_deg > 0 && cam.fov_deg < 180))
        return cam.orthographic ? "ortho_height must be positive" : "fov must be in (0, 180) degrees";
    if (opt.tile_size < 1) return "tile_size must be ≥ 1";
    if (!(opt.over_relaxation >= 1 && opt.over_relaxation <= 2)) return "over_relaxation must be in [1, 2]";
    if (opt.samples != 1 && opt.samples != 4) return "samples must be 1 or 4";
    if (!(opt.ao_range_voxels > 0)) return "ao_range_voxels must be positive";
    const auto start = std::chrono::steady_clock::now();
    const size_t np = size_t(cam.width) * cam.height;
    img.width = cam.width, img.height = cam.height;
    // Allocated once, not zero-filled: every pixel is written exactly once (trace_and_shade or
    // miss), by the tile that owns it.
    img.rgb.allocate(3 * np);
    if (opt.rgb8) img.rgb8.allocate(3 * np);
    img.depth.allocate(np);
    img.normal.allocate(3 * np);
    img.mask.allocate(np);
    img.queries.allocate(np);

    const Tracer tracer(grid, cam, opt, cache);
    const int ts = opt.tile_size;
    const int ntx = (cam.width + ts - 1) / ts, nty = (cam.height + ts - 1) / ts;
    // Where each tile's frustums stopped, for the anti-aliasing samples' start: written by the
    // tile's march for every frustum it makes (and read only along such frustums' paths).
    ImageBuffer<FrustumStop> stops;
    if (opt.samples > 1 && opt.mode == TraceMode::Frustum && opt.aa_from_frustums)
        stops.allocate(size_t(ntx) * nty * tracer.tile_stops());
    tbb::enumerable_thread_specific<TileCounters> counters;
    tbb::enumerable_thread_specific<Staging> staging;
    auto body = [&](const tbb::blocked_range<int>& range) {
        TileCounters& tc = counters.local();
        Staging& out = staging.local();
        tc.out = &out;
        for (int i = range.begin(); i != range.end(); ++i) {
            const int tx = i % ntx, ty = i / ntx;
            tc.stops = stops.size() ? stops.data() + size_t(i) * tracer.tile_stops() : nullptr;
            const int x0 = tx * ts, y0 = ty * ts, x1 = std::min(x0 + ts, cam.width), y1 = std::min(y0 + ts, cam.height);
            out.begin(x0, y0, x1, y1);
            tracer.render_tile(x0, y0, x1, y1, tc);
            flush(out, img, kBackground);
        }
        stream_fence();  // this thread's streaming stores are visible before the render returns
    };
    // Anti-aliasing: pixels on an edge of the one-sample image get four samples. The edges are
    // found on the finished image first, then resampled: the result does not depend on the
    // order the threads take the rows in.
    std::vector<uint8_t> edge;
    auto find_edges = [&](const tbb::blocked_range<int>& rows) {
        for (int y = rows.begin(); y != rows.end(); ++y)
            edge_row(img, y, edge.data() + size_t(y) * cam.width);
    };
    tbb::enumerable_thread_specific<TileCounters> aa_counters;
    auto resample = [&](const tbb::blocked_range<int>& rows) {
        TileCounters& tc = aa_counters.local();
        for (int y = rows.begin(); y != rows.end(); ++y)
            for (int x = 0; x < cam.width; ++x) {
                const size_t i = size_t(y) * cam.width + x;
                if (!edge[i]) continue;
                ++tc.aa_pixels;
                tracer.antialias(x, y, stops.size() ? stops.data() : nullptr, img.rgb.data() + 3 * i, tc);
                if (img.rgb8.size()) to_8_bits(img.rgb.data() + 3 * i, 3, img.rgb8.data() + 3 * i);
            }
    };
    auto run = [&] {
        tbb::parallel_for(tbb::blocked_range<int>(0, ntx * nty, 1), body);
        if (opt.samples > 1) {
            edge.assign(np, 0);
            tbb::parallel_for(tbb::blocked_range<int>(0, cam.height, 8), find_edges);
            tbb::parallel_for(tbb::blocked_range<int>(0, cam.height, 4), resample);
        }
    };
    if (opt.threads > 0) {
        tbb::task_arena arena(opt.threads);
        arena.execute(run);
    } else {
        run();
    }

    stats = RenderStats();
    for (const TileCounters& c : counters) {  // integer sums: independent of the thread count
        stats.frustum_queries += c.frustum_queries;
        stats.frustums += c.frustums;
        stats.ao_queries += c.ao_queries;
        stats.pixel_queries += c.pixel_queries;
        stats.hits += c.hits;
        stats.cell_steps += c.cell_steps;
        for (int b = 0; b < kQueryHistogramBins; ++b) stats.histogram[b] += c.histogram[b];
    }
    for (const TileCounters& c : aa_counters) {
        stats.aa_pixels += c.aa_pixels;
        stats.aa_queries += c.aa_queries;
        stats.ao_queries += c.ao_queries;
        stats.cell_steps += c.cell_steps;
    }
    stats.wall_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
    return {};
}

}  // namespace sdfbake
