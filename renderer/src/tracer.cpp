/// @file tracer.cpp
/// @brief Per-pixel and recursive frustum sphere tracing of a GridView (docs/TRACING.md).
///
/// All marching happens in voxel units (t and distances / voxel_size); the images get world
/// units. The rendered surface is the zero set of (interpolant − offset) inside stored bricks.
#include "sdfbake/tracer.h"
#include "sdfbake/edt.h"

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
struct ImagePool {
    std::mutex mutex;
    std::unordered_map<void*, size_t> live;      // block → its (rounded) size
    std::vector<std::pair<void*, size_t>> idle;  // freed blocks kept for reuse
    size_t idle_bytes = 0;
};
ImagePool& image_pool() {
    static ImagePool* pool = new ImagePool;  // never destroyed: numpy may free blocks at exit
    return *pool;
}
}  // namespace

void* image_alloc(size_t bytes, bool zero_fresh) {
    constexpr size_t kHuge = size_t(2) << 20;
    bytes = std::max<size_t>(bytes, 1);
    const size_t size = bytes >= kHuge ? (bytes + kHuge - 1) / kHuge * kHuge : (bytes + 63) / 64 * 64;
    ImagePool& pool = image_pool();
    {
        std::lock_guard<std::mutex> lock(pool.mutex);
        for (size_t i = pool.idle.size(); i-- > 0;)
            if (pool.idle[i].second == size) {
                void* p = pool.idle[i].first;
                pool.idle.erase(pool.idle.begin() + std::ptrdiff_t(i));
                pool.idle_bytes -= size;
                pool.live.emplace(p, size);
                return p;
            }
    }
    void* p = std::aligned_alloc(size >= kHuge ? kHuge : 64, size);
    if (!p) throw std::bad_alloc();
    if (zero_fresh) std::memset(p, 0, size);
#if defined(__linux__) && defined(MADV_HUGEPAGE)
    if (size >= kHuge) madvise(p, size, MADV_HUGEPAGE);  // advice only
#endif
    std::lock_guard<std::mutex> lock(pool.mutex);
    pool.live.emplace(p, size);
    return p;
}

void image_free(void* p) {
    if (!p) return;
    ImagePool& pool = image_pool();
    std::unique_lock<std::mutex> lock(pool.mutex);
    const auto it = pool.live.find(p);
    const size_t size = it == pool.live.end() ? 0 : it->second;
    if (it != pool.live.end()) pool.live.erase(it);
    if (size == 0 || size > kImagePoolBytes) {
        lock.unlock();
        std::free(p);
        return;
    }
    pool.idle.emplace_back(p, size);
    pool.idle_bytes += size;
    std::vector<void*> drop;  // oldest first, until the pool is within its limits
    while (pool.idle.size() > kImagePoolBlocks || pool.idle_bytes > kImagePoolBytes) {
        drop.push_back(pool.idle.front().first);
        pool.idle_bytes -= pool.idle.front().second;
        pool.idle.erase(pool.idle.begin());
    }
    lock.unlock();
    for (void* q : drop) std::free(q);
}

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
constexpr float kBernsteinTol = 1e-5f;   // relative: float error allowance of the Bernstein no-root test
constexpr float kRootTol = 1e-5f;        // voxels: |interpolant| below this at the hit ends the root search
constexpr float kNudge = 1e-3f;           // voxels: push past a region face
constexpr int kMaxSteps = 4096;
constexpr float kMinAdvance = 0.2f;       // voxels: frustum steps below this split instead
constexpr float kWalkBelow = 2.5f;        // voxels: ≤ 4×4 frustums narrower than this go to pixels
constexpr float kInsideSolid = -1.0f;     // clearance marker: a far bound says "inside the solid"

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

struct Vec3 {
    double x, y, z;
};
Vec3 sub(const double a[3], const double b[3]) { return {a[0] - b[0], a[1] - b[1], a[2] - b[2]}; }
Vec3 cross(Vec3 a, Vec3 b) { return {a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x}; }
double norm(Vec3 a) { return std::sqrt(a.x * a.x + a.y * a.y + a.z * a.z); }
Vec3 scale(Vec3 a, double s) { return {a.x * s, a.y * s, a.z * s}; }

/// (forward, right, true_up), exactly as Camera.basis() in camera.py.
void camera_basis(const Camera& c, Vec3& fwd, Vec3& right, Vec3& up) {
    fwd = sub(c.target, c.eye);
    fwd = scale(fwd, 1.0 / norm(fwd));
    right = cross(fwd, {c.up[0], c.up[1], c.up[2]});
    double n = norm(right);
    if (n < 1e-12) {
        right = cross(fwd, std::fabs(fwd.x) < 0.9 ? Vec3{1, 0, 0} : Vec3{0, 0, 1});
        n = norm(right);
    }
    right = scale(right, 1.0 / n);
    up = cross(right, fwd);
}

/// pixel_ray with the camera basis computed once (the per-ray part only).
struct RayGen {
    explicit RayGen(const Camera& c) : cam(c) {
        Vec3 f, r, u;
        camera_basis(c, f, r, u);
        fwd[0] = f.x, fwd[1] = f.y, fwd[2] = f.z;
        right[0] = r.x, right[1] = r.y, right[2] = r.z;
        up[0] = u.x, up[1] = u.y, up[2] = u.z;
        aspect = double(c.width) / c.height;
        half = c.ortho_height / 2;
        k = std::tan(c.fov_deg * M_PI / 360.0);
    }
    void ray(double xs, double ys, double o[3], double d[3]) const {
        const double sx = (2.0 * xs / cam.width - 1.0) * aspect, sy = 1.0 - 2.0 * ys / cam.height;
        if (cam.orthographic) {
            for (int a = 0; a < 3; ++a) o[a] = cam.eye[a] + half * (sx * right[a] + sy * up[a]), d[a] = fwd[a];
        } else {
            double v[3];
            for (int a = 0; a < 3; ++a) v[a] = fwd[a] + k * (sx * right[a] + sy * up[a]);
            const double inv = 1.0 / std::sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
            for (int a = 0; a < 3; ++a) o[a] = cam.eye[a], d[a] = v[a] * inv;
        }
    }
    const Camera& cam;
    double fwd[3], right[3], up[3];
    double aspect, half, k;
};

Cone cone_of(const RayGen& rg, int x0, int y0, int x1, int y1) {
    const Camera& c = rg.cam;
    Cone cone;
    rg.ray(0.5 * (x0 + x1), 0.5 * (y0 + y1), cone.origin, cone.dir);
    const double xs[2] = {x0 + 0.5, x1 - 0.5}, ys[2] = {y0 + 0.5, y1 - 0.5};
    cone.a = 0;
    cone.k = 0;
    double min_cos = 1;
    for (double x : xs)
        for (double y : ys) {
            double o[3], d[3];
            rg.ray(x, y, o, d);
            if (c.orthographic) {  // parallel rays: a cylinder of the corners' distance
                const double e[3] = {o[0] - cone.origin[0], o[1] - cone.origin[1], o[2] - cone.origin[2]};
                cone.a = std::max(cone.a, std::sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]));
            } else {
                min_cos = std::min(min_cos, d[0] * cone.dir[0] + d[1] * cone.dir[1] + d[2] * cone.dir[2]);
            }
        }
    if (!c.orthographic) {
        min_cos = std::min(std::max(min_cos, 1e-6), 1.0);
        cone.k = std::sqrt(std::max(0.0, 1 - min_cos * min_cos)) / min_cos;
    }
    // Round the bounds up a little: float marching must never see a tighter cone than this.
    cone.a = cone.a * (1 + 1e-6) + 1e-9;
    cone.k = cone.k * (1 + 1e-6) + 1e-9;
    return cone;
}

}  // namespace

void pixel_ray(const Camera& c, double xs, double ys, double o[3], double d[3]) { RayGen(c).ray(xs, ys, o, d); }

void camera_rays(const Camera& c, float* origins, float* dirs) {
    const RayGen rg(c);
    for (int y = 0; y < c.height; ++y)
        for (int x = 0; x < c.width; ++x) {
            double o[3], d[3];
            rg.ray(x + 0.5, y + 0.5, o, d);
            const size_t i = 3 * (size_t(y) * c.width + x);
            for (int a = 0; a < 3; ++a) origins[i + a] = float(o[a]), dirs[i + a] = float(d[a]);
        }
}

Cone frustum_cone(const Camera& c, int x0, int y0, int x1, int y1) { return cone_of(RayGen(c), x0, y0, x1, y1); }

namespace {

/// Tables at brick resolution, built once per grid and offset (docs/TRACING.md "Brick map"):
/// which stored brick holds each brick cell, and for cells without one a clearance valid on the
/// whole closed cell box. They replace the tile → node → brick walk in the hot loop.
struct BrickMap {
    int nb = 0, nt = 0;
    std::vector<int32_t> brick;    // (nb, nb, nb) stored brick index, −1: none, −2 − b: stored
                                   //   brick b with every sample above the surface (empty)
    std::vector<float> clear;      // (nb, nb, nb) no brick or empty: clearance on the closed cell
                                   //   box; kInsideSolid where the far bound says "inside the solid"
    std::vector<float> tile_clear; // (T, T, T) far tiles: the same on the tile box; −1: not far
    std::vector<int32_t> brick_cell; // (n_bricks) the cell holding each stored brick; −1: none,
                                     //   −2: more than one
    float boundary = 0;              // clearance of every point of the domain's boundary
};

/// A brick map entry's stored brick (empty or not), −1 where there is none.
inline int stored_brick(int32_t entry) { return entry <= -2 ? -2 - entry : entry; }


/// offset, e_max: voxel units (the render offset, and E of docs/TRACING.md).
std::shared_ptr<const BrickMap> build_brick_map(const GridView& g, float offset, float e_max) {
    auto m = std::make_shared<BrickMap>();
    const int nb = g.resolution / kBrickCells, nt = g.tiles;
    m->nb = nb, m->nt = nt;
    const size_t cells = size_t(nb) * nb * nb;
    m->brick.assign(cells, -1);
    m->clear.assign(cells, 0.0f);
    m->tile_clear.assign(size_t(nt) * nt * nt, -1.0f);
    m->brick_cell.assign(size_t(std::max(g.n_bricks, 0)), -1);
    const float inv_h = float(1.0 / g.voxel_size);
    auto far_clear = [&](float value_voxels) {  // the far bound's own clearance
        const float v = value_voxels - offset;
        return v > 0 ? std::max(v - e_max, 0.0f) : kInsideSolid;
    };
    auto index = [nb](int x, int y, int z) { return (size_t(x) * nb + y) * nb + z; };
    for (int tx = 0; tx < nt; ++tx)
        for (int ty = 0; ty < nt; ++ty)
            for (int tz = 0; tz < nt; ++tz) {
                const size_t tile = (size_t(tx) * nt + ty) * nt + tz;
                const int node = g.tile_child[tile];
                const float tile_c = node < 0 ? far_clear(g.tile_value[tile] * inv_h) : 0.0f;
                for (int i = 0; i < 8 && 8 * tx + i < nb; ++i)
                    for (int j = 0; j < 8 && 8 * ty + j < nb; ++j)
                        for (int k = 0; k < 8 && 8 * tz + k < nb; ++k) {
                            const size_t cell = index(8 * tx + i, 8 * ty + j, 8 * tz + k);
                            if (node < 0) {
                                m->clear[cell] = tile_c;
                                continue;
                            }
                            const size_t slot = size_t(node) * 512 + (i * 8 + j) * 8 + k;
                            const int b = g.node_child[slot];
                            m->brick[cell] = b;
                            if (b >= 0) m->brick_cell[b] = m->brick_cell[b] == -1 ? int32_t(cell) : -2;
                            m->clear[cell] = b >= 0 ? 0.0f : far_clear(half_to_float(g.node_value[slot]) * inv_h);
                        }
            }
    // Empty stored bricks: no sample may be ≤ 0 (Sampler::surface_codes, the surface-cell masks'
    // test), so neither interpolant reaches zero in them — they hold no rendered surface and the
    // walk leaves them like far cells. Their box's clearance from the samples' minimum V (offset
    // subtracted): d(x) ≥ I(x) − e − spread(x) ≥ V − e − √3/2 on the box, d(q) ≤ offset + E on
    // the surface (docs/TRACING.md "Brick map").
    const Sampler sampler(g);
    for (size_t c = 0; c < cells; ++c) {
        const int b = m->brick[c];
        if (b < 0) continue;
        const float off = sampler.brick_offset_voxels(b) - offset;
        int lo, hi, cmin, cmax;
        sampler.surface_codes(b, off, lo, hi);
        sampler.code_range(b, cmin, cmax);
        if (hi >= lo && cmax >= lo && cmin <= hi) continue;  // a sample may be ≤ 0
        const double sc = sampler.brick_scale_voxels(b);
        const double v = double(off) + sc * (sc > 0 ? cmin : cmax);
        const double bound = v * (1 - 1e-6) - 1e-6 - sampler.brick_quant_error(b) - kSqrtHalf3 - e_max;
        m->brick[c] = -2 - b;
        m->clear[c] = float(std::max(bound, 0.0));
    }
    // Distance from each cell's box to the nearest box that can hold a hit (a stored brick that is
    // not empty, or a far cell inside the solid), in cells (edt.h: exact, integer-valued).
    std::vector<uint8_t> can_hit(cells);
    for (size_t c = 0; c < cells; ++c) can_hit[c] = m->brick[c] >= 0 || (m->brick[c] == -1 && m->clear[c] < 0);
    const std::vector<double> f = squared_box_gaps(can_hit, nb);
    for (size_t c = 0; c < cells; ++c)
        if (m->brick[c] < 0 && m->clear[c] >= 0)
            m->clear[c] = std::max(m->clear[c], float(kBrickCells * std::sqrt(f[c]) * (1 - 1e-6)));
    for (int tx = 0; tx < nt; ++tx)
        for (int ty = 0; ty < nt; ++ty)
            for (int tz = 0; tz < nt; ++tz) {
                const size_t tile = (size_t(tx) * nt + ty) * nt + tz;
                if (g.tile_child[tile] >= 0) continue;
                float lo = kInf;  // the tile box is the union of its cell boxes
                for (int i = 0; i < 8 && 8 * tx + i < nb; ++i)
                    for (int j = 0; j < 8 && 8 * ty + j < nb; ++j)
                        for (int k = 0; k < 8 && 8 * tz + k < nb; ++k)
                            lo = std::min(lo, m->clear[index(8 * tx + i, 8 * ty + j, 8 * tz + k)]);
                m->tile_clear[tile] = lo < 0 ? -1.0f : lo;
            }
    // the boundary's clearance: the minimum over the boundary cells
    float best = kInf;
    for (int face = 0; face < 6 && best > 0; ++face) {
        const int axis = face / 2, side = face % 2;
        for (int i = 0; i < nb && best > 0; ++i)
            for (int j = 0; j < nb && best > 0; ++j) {
                int bc[3];
                bc[axis] = side ? nb - 1 : 0;
                bc[(axis + 1) % 3] = i;
                bc[(axis + 2) % 3] = j;
                const size_t c = index(bc[0], bc[1], bc[2]);
                best = std::min(best, m->brick[c] >= 0 ? 0.0f : std::max(m->clear[c], 0.0f));
            }
    }
    m->boundary = best;
    return m;
}

/// 64-bit hash of a byte range (word-wise multiply–xorshift; a cache key, not cryptographic).
uint64_t hash_bytes(const void* data, size_t n, uint64_t h) {
    const unsigned char* p = static_cast<const unsigned char*>(data);
    auto mix = [](uint64_t x) {
        x ^= x >> 33;
        x *= 0xff51afd7ed558ccdULL;
        x ^= x >> 33;
        return x;
    };
    size_t i = 0;
    for (; i + 8 <= n; i += 8) {
        uint64_t w;
        std::memcpy(&w, p + i, 8);
        h = (h ^ mix(w)) * 0x9e3779b97f4a7c15ULL;
    }
    uint64_t tail = 0;
    std::memcpy(&tail, p + i, n - i);
    return mix((h ^ mix(tail ^ n)) * 0x9e3779b97f4a7c15ULL);
}

/// The brick map of (grid, offset, e_max), re-used while the arrays it depends on hold the same
/// bytes (turntables render one grid many times). The key hashes their contents, not their
/// addresses, so arrays edited in place get a fresh map.
std::shared_ptr<const BrickMap> cached_brick_map(const GridView& g, float offset, float e_max) {
    const size_t nt3 = size_t(g.tiles) * g.tiles * g.tiles, slots = size_t(g.n_nodes) * 512;
    uint64_t key = hash_bytes(g.tile_child, nt3 * sizeof(int32_t), 0x1234567);
    key = hash_bytes(g.tile_value, nt3 * sizeof(float), key);
    key = hash_bytes(g.node_child, slots * sizeof(int32_t), key);
    key = hash_bytes(g.node_value, slots * sizeof(uint16_t), key);
    // the bricks too: which of them are empty depends on their codes, offsets and scales
    key = hash_bytes(g.brick_data, size_t(g.n_bricks) * 729 * size_t(g.bits / 8), key);
    key = hash_bytes(g.brick_offset, size_t(g.n_bricks) * sizeof(float), key);
    key = hash_bytes(g.brick_scale, size_t(g.n_bricks) * sizeof(float), key);
    const float params[3] = {offset, e_max, float(g.voxel_size)};
    const int dims[3] = {g.resolution, g.tiles, g.bits};
    key = hash_bytes(params, sizeof(params), key);
    key = hash_bytes(dims, sizeof(dims), key);
    static std::mutex mutex;
    static uint64_t cached_key = 0;
    static std::shared_ptr<const BrickMap> cached;
    {
        std::lock_guard<std::mutex> lock(mutex);
        if (cached && cached_key == key) return cached;
    }
    auto m = build_brick_map(g, offset, e_max);
    std::lock_guard<std::mutex> lock(mutex);
    cached_key = key, cached = m;
    return m;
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

struct Hit {
    bool hit = false;
    float t = kInf;   // voxel units
    float n[3] = {0, 0, 0};  // voxel-space gradient direction (unnormalised)
};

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
    uint64_t frustum_queries = 0, frustums = 0, ao_queries = 0, pixel_queries = 0, hits = 0, cell_steps = 0;
    uint64_t aa_pixels = 0, aa_queries = 0;
    uint64_t histogram[kQueryHistogramBins] = {};
    void pixel(uint32_t queries, bool hit) {
        pixel_queries += queries;
        hits += hit;
        histogram[std::min<uint32_t>(queries, kQueryHistogramBins - 1)] += 1;
    }
};

/// A float kept in an atomic word (relaxed: the entry's stamp, stored last with release,
/// orders the entry's words).
float load_float(const std::atomic<uint32_t>& a) {
    const uint32_t u = a.load(std::memory_order_relaxed);
    float v;
    std::memcpy(&v, &u, 4);
    return v;
}
void store_float(std::atomic<uint32_t>& a, float v) {
    uint32_t u;
    std::memcpy(&u, &v, 4);
    a.store(u, std::memory_order_relaxed);
}

/// Per stored brick, computed on first use by whichever thread needs it (the values are pure
/// functions of the bricks' codes, scales and the render offset, so the images do not depend
/// on the thread): the Lipschitz bound of its interpolant and its surface-cell mask
/// (Sampler::surface_cells), and for frustum queries the neighbourhood bounds (BrickExt), each
/// valid when its stamp is the table's. Separate arrays, so that frustum queries (BrickExt) and
/// the walk (mask, BrickInfo) each read densely packed entries.
struct BrickInfo {  // 8 bytes (8 bricks to a cache line): the walk's fill check
    std::atomic<uint32_t> lip_bits;
    std::atomic<uint32_t> stamp;  // the table's stamp once lip and mask are filled
};
struct BrickExt {  // 16 bytes: what frustum queries read (brick_clearance)
    std::atomic<uint32_t> inv_lip_bits;  // 1 / L_b (L_b as in BrickInfo; a product is shorter than a division)
    std::atomic<uint32_t> inv_l_bits;  // 1 / L_ext: L_ext the largest L_b of b and its stored neighbours
    std::atomic<uint32_t> reach_bits;  // M: the least clearance of its neighbours without a brick (≤ 8)
    std::atomic<uint32_t> stamp;       // the table's stamp once the three are filled
};
struct BrickMask {  // what the walk reads
    std::atomic<uint64_t> word[8];
};
struct PoolDeleter {
    void operator()(void* p) const { image_free(p); }
};
/// Tables get distinct stamps (never 0): a pooled block (zeroed when fresh, then reused as it
/// is) only ever holds other tables' stamps, so it needs no clearing. (32 bits: a block would
/// have to outlive 4 billion tables for a stamp to come round again.)
std::atomic<uint32_t> g_table_stamp{0};
uint32_t next_stamp() {
    uint32_t s;
    do s = g_table_stamp.fetch_add(1) + 1;
    while (s == 0);
    return s;
}

/// One BrickInfo table: for one grid's bricks and one render offset.
struct BrickTable {
    std::shared_ptr<const BrickMap> map;       // a TraceCache's: built once with the table
    std::unique_ptr<void, PoolDeleter> block;  // the masks, then the infos
    BrickMask* mask = nullptr;
    BrickInfo* info = nullptr;
    BrickExt* ext = nullptr;
    uint32_t stamp = 0;
    float offset = 0;  // voxel units
    explicit BrickTable(int n_bricks, float off) : stamp(next_stamp()), offset(off) {
        const size_t n = size_t(std::max(n_bricks, 1));
        block.reset(image_alloc(n * (sizeof(BrickMask) + sizeof(BrickExt) + sizeof(BrickInfo)), true));
        mask = static_cast<BrickMask*>(block.get());
        ext = reinterpret_cast<BrickExt*>(mask + n);
        info = reinterpret_cast<BrickInfo*>(ext + n);
    }
};
}  // namespace

struct TraceCacheState {
    std::mutex mutex;
    const void* brick_data = nullptr;
    const float *brick_offset = nullptr, *brick_scale = nullptr;
    const void *tile_child = nullptr, *tile_value = nullptr, *node_child = nullptr, *node_value = nullptr;
    int n_bricks = -1, n_nodes = -1, bits = 0, resolution = 0, tiles = 0;
    double voxel_size = 0, origin[3] = {0, 0, 0};
    std::vector<std::shared_ptr<BrickTable>> tables;  // most recent last, a few offsets
    bool valid = false;                               // the grid passed GridView::validate

    /// Starts over (no tables, not validated) when g is not the grid these are for.
    void adopt(const GridView& g) {
        if (brick_data == g.brick_data && brick_offset == g.brick_offset && brick_scale == g.brick_scale &&
            tile_child == g.tile_child && tile_value == g.tile_value && node_child == g.node_child &&
            node_value == g.node_value && n_bricks == g.n_bricks && n_nodes == g.n_nodes && bits == g.bits &&
            resolution == g.resolution && tiles == g.tiles && voxel_size == g.voxel_size &&
            std::memcmp(origin, g.origin, sizeof origin) == 0)
            return;
        tables.clear();
        valid = false;
        brick_data = g.brick_data, brick_offset = g.brick_offset, brick_scale = g.brick_scale;
        tile_child = g.tile_child, tile_value = g.tile_value, node_child = g.node_child, node_value = g.node_value;
        n_bricks = g.n_bricks, n_nodes = g.n_nodes, bits = g.bits, resolution = g.resolution, tiles = g.tiles;
        voxel_size = g.voxel_size;
        std::memcpy(origin, g.origin, sizeof origin);
    }

    /// GridView::validate of grid g, run once: its arrays do not change while the cache lives.
    std::string validate(const GridView& g) {
        std::lock_guard<std::mutex> lock(mutex);
        adopt(g);
        if (valid) return {};
        std::string err = g.validate();
        valid = err.empty();
        return err;
    }

    /// The tables (and brick map) of grid g at this offset; e_max: E of docs/TRACING.md.
    std::shared_ptr<BrickTable> table(const GridView& g, float offset, float e_max) {
        std::lock_guard<std::mutex> lock(mutex);
        adopt(g);
        for (size_t i = 0; i < tables.size(); ++i)
            if (tables[i]->offset == offset) {
                auto t = tables[i];
                tables.erase(tables.begin() + std::ptrdiff_t(i));
                tables.push_back(t);
                return t;
            }
        tables.push_back(std::make_shared<BrickTable>(g.n_bricks, offset));
        tables.back()->map = build_brick_map(g, offset, e_max);
        if (tables.size() > 4) tables.erase(tables.begin());
        return tables.back();
    }
};

TraceCache::TraceCache() : state_(new TraceCacheState) {}
TraceCache::~TraceCache() { delete state_; }

namespace {

class Tracer {
public:
    Tracer(const GridView& g, const Camera& cam, const RenderOptions& opt, TraceCache* cache)
        : s_(g), g_(g), cam_(cam), rg_(cam), opt_(opt), n_(float(g.resolution)) {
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
    }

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
    void antialias(int px, int py, float rgb[3], TileCounters& tc) const {
        static constexpr double kOffsets[4][2] = {{-0.125, -0.375}, {0.375, -0.125}, {0.125, 0.375}, {-0.375, 0.125}};
        rgb[0] = rgb[1] = rgb[2] = 0;
        for (const auto& off : kOffsets) {
            float c[3];
            sample_colour(px + 0.5 + off[0], py + 0.5 + off[1], c, tc);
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
                const bool found = solve_cell(o, d, here, lo, hi, t_in, t_out, hit);
#else
                float c[8];
                s_.corners_affine(b, lx, ly, lz, off, sc, c);
                const bool found = solve_cell(o, d, here, c, t_in, t_out, hit);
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
            if (cmin <= 0 && solve_cell(o, d, cell, c, t_in, t_out, hit)) return kHit;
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

    /// The ray's segment in a cell: its entry point x0 in cell coordinates, its length and
    /// (trilinear) the interpolant along it, the cubic k0 + k1 s + k2 s² + k3 s³.
    struct CellSegment {
        float x0[3], len;
        float k0 = 0, k1 = 0, k2 = 0, k3 = 0;
    };

    /// First root of the interpolant (corners c, offset applied) along the ray in
    /// [t_in, t_out] inside `cell`. Fills hit and returns true when there is one. Inline: the
    /// cubic and its Bernstein no-root test, which settles two of three surface cells the walk
    /// reads (its state stays in registers); the rest out of line (solve_segment).
    bool solve_cell(const float o[3], const float d[3], const int cell[3], const float c[8], float t_in,
                    float t_out, Hit& hit) const {
#if defined(__SSE2__)
        return solve_cell(o, d, cell, _mm_loadu_ps(c), _mm_loadu_ps(c + 4), t_in, t_out, hit);
#else
        CellSegment g;
        for (int a = 0; a < 3; ++a) g.x0[a] = o[a] + t_in * d[a] - float(cell[a]);
        g.len = std::max(t_out - t_in, 0.0f);
        if (opt_.interpolation == Interpolation::Trilinear) {
            // The trilinear interpolant along p(s) = x0 + s d as nested lerps, one axis at a time:
            // along x each edge is linear in s, along y each face quadratic, along z the cubic
            // (about half the operations of its expanded monomials).
            const float dx = d[0], dy = d[1], dz = d[2], x = g.x0[0], y = g.x0[1], z = g.x0[2];
            float ea[4], eb[4];  // x-edges (y, z) = (j >> 1, j & 1): ea + eb s
            for (int j = 0; j < 4; ++j) {
                const float delta = c[4 + j] - c[j];
                ea[j] = c[j] + delta * x, eb[j] = delta * dx;
            }
            float f[2][3];  // z = 0, 1 faces: f0 + f1 s + f2 s²
            for (int zz = 0; zz < 2; ++zz) {
                const float ga = ea[2 + zz] - ea[zz], gb = eb[2 + zz] - eb[zz];
                f[zz][0] = ea[zz] + y * ga;
                f[zz][1] = eb[zz] + y * gb + dy * ga;
                f[zz][2] = dy * gb;
            }
            const float w0 = f[1][0] - f[0][0], w1 = f[1][1] - f[0][1], w2 = f[1][2] - f[0][2];
            g.k0 = f[0][0] + z * w0;
            g.k1 = f[0][1] + z * w1 + dz * w0;
            g.k2 = f[0][2] + z * w2 + dz * w1;
            g.k3 = dz * w2;
            const float len = g.len;
            if (no_root(g.k0, g.k1 * len, g.k2 * len * len, g.k3 * len * len * len)) return false;
        }
        return solve_segment(o, d, cell, c, g, t_in, hit);
#endif
    }

    /// Bernstein form on [0, len] of the cubic k0 + a1 u + a2 u² + a3 u³ (u = s / len): the cubic
    /// lies in the hull of its control values, so all of them clearly positive means no root.
    static bool no_root(float k0, float a1, float a2, float a3) {
        const float b1 = k0 + a1 * (1.0f / 3), b2 = k0 + (2 * a1 + a2) * (1.0f / 3), b3 = k0 + a1 + a2 + a3;
        const float tol = kBernsteinTol * (1 + std::fabs(k0) + std::fabs(a1) + std::fabs(a2) + std::fabs(a3));
        return std::min(std::min(k0, b1), std::min(b2, b3)) > tol;
    }

#if defined(__SSE2__)
    /// solve_cell with the corners in two registers (Sampler::corners_affine): the same nested
    /// lerps four lanes at a time, lane j of an edge vector the x-edge (y, z) = (j >> 1, j & 1).
    /// The operations and their order are the scalar form's, so the coefficients are the same
    /// floats (but for the sign of a zero, where a lane adds a product with 0).
    bool solve_cell(const float o[3], const float d[3], const int cell[3], __m128 lo, __m128 hi, float t_in,
                    float t_out, Hit& hit) const {
        CellSegment g;
        for (int a = 0; a < 3; ++a) g.x0[a] = o[a] + t_in * d[a] - float(cell[a]);
        g.len = std::max(t_out - t_in, 0.0f);
        if (opt_.interpolation == Interpolation::Trilinear) {
            const __m128 zero = _mm_setzero_ps(), dy = _mm_set1_ps(d[1]);
            const __m128 delta = _mm_sub_ps(hi, lo);
            const __m128 ea = _mm_add_ps(lo, _mm_mul_ps(delta, _mm_set1_ps(g.x0[0])));  // edges: ea + eb s
            const __m128 eb = _mm_mul_ps(delta, _mm_set1_ps(d[0]));
            const __m128 e0 = _mm_movelh_ps(ea, eb);               // (ea, eb) of the y = 0 edges, z = 0, 1
            const __m128 gab = _mm_sub_ps(_mm_movehl_ps(eb, ea), e0);  // (ga, gb): y = 1 edges less y = 0
            // faces z = 0, 1: (f00, f10, f01, f11) and (f02, f12, 0, 0)
            const __m128 f01 = _mm_add_ps(_mm_add_ps(e0, _mm_mul_ps(_mm_set1_ps(g.x0[1]), gab)),
                                          _mm_mul_ps(dy, _mm_movelh_ps(zero, gab)));
            const __m128 f2 = _mm_mul_ps(dy, _mm_movehl_ps(zero, gab));
            const __m128 p = _mm_shuffle_ps(f01, f2, _MM_SHUFFLE(2, 0, 2, 0));  // face z = 0: (f0, f1, f2, 0)
            const __m128 q = _mm_shuffle_ps(f01, f2, _MM_SHUFFLE(3, 1, 3, 1));  // face z = 1
            const __m128 w = _mm_sub_ps(q, p);
            const __m128 w_up = _mm_castsi128_ps(_mm_slli_si128(_mm_castps_si128(w), 4));  // (0, w0, w1, w2)
            const __m128 k = _mm_add_ps(_mm_add_ps(p, _mm_mul_ps(_mm_set1_ps(g.x0[2]), w)), _mm_mul_ps(_mm_set1_ps(d[2]), w_up));
            // (k0, k1 len, k2 len len, k3 len len len), the products in the scalar form's order
            const __m128 len1 = _mm_move_ss(_mm_set1_ps(g.len), _mm_set1_ps(1.0f));  // (1, len, len, len)
            const __m128 ones = _mm_set1_ps(1.0f);
            __m128 a = _mm_mul_ps(k, len1);
            a = _mm_mul_ps(a, _mm_shuffle_ps(ones, len1, _MM_SHUFFLE(1, 1, 0, 0)));  // (1, 1, len, len)
            a = _mm_mul_ps(a, _mm_shuffle_ps(ones, len1, _MM_SHUFFLE(1, 0, 0, 0)));  // (1, 1, 1, len)
            alignas(16) float kk[4], aa[4];
            _mm_store_ps(kk, k);
            _mm_store_ps(aa, a);
            g.k0 = kk[0], g.k1 = kk[1], g.k2 = kk[2], g.k3 = kk[3];
            if (no_root(aa[0], aa[1], aa[2], aa[3])) return false;
        }
        alignas(16) float c[8];
        _mm_store_ps(c, lo);
        _mm_store_ps(c + 4, hi);
        return solve_segment(o, d, cell, c, g, t_in, hit);
    }
#endif

    /// solve_cell past the Bernstein test: the first sign change of the interpolant on the
    /// segment, bracketed exactly between breakpoints where it is monotonic (trilinear: the
    /// roots of the cubic's derivative) or linear (tetrahedral: the Kuhn planes x = y, y = z,
    /// x = z).
    __attribute__((noinline)) bool solve_segment(const float o[3], const float d[3], const int cell[3],
                                                 const float c[8], const CellSegment& g, float t_in,
                                                 Hit& hit) const {
        const float* x0 = g.x0;
        const float len = g.len, k0 = g.k0, k1 = g.k1, k2 = g.k2, k3 = g.k3;
        auto at = [&](float s, float f[3]) {
            for (int a = 0; a < 3; ++a) f[a] = std::min(std::max(x0[a] + s * d[a], 0.0f), 1.0f);
        };
        float bp[5];
        int nb = 0;
        bp[nb++] = 0;
        if (opt_.interpolation == Interpolation::Trilinear) {
            // The derivative's Bernstein coefficients (u = s / len) of one sign: the cubic is
            // monotonic on the whole segment, so no breakpoints are needed.
            const float a1 = k1 * len, a2 = k2 * len * len, a3 = k3 * len * len * len;
            const float d0 = a1, d1 = a1 + a2, d2 = a1 + 2 * a2 + 3 * a3;
            if ((d0 >= 0 && d1 >= 0 && d2 >= 0) || (d0 <= 0 && d1 <= 0 && d2 <= 0)) {
                if (k0 <= 0) return finish(o, d, cell, c, x0, 0.0f, t_in, hit);
                const float f_len = ((k3 * len + k2) * len + k1) * len + k0;
                if (f_len > 0) return false;
                return finish(o, d, cell, c, x0, newton(k0, k1, k2, k3, 0.0f, len, k0, f_len), t_in, hit);
            }
            // f'(s) = 3 k3 s² + 2 k2 s + k1
            const float qa = 3 * k3, qb = 2 * k2, qc = k1;
            float r[2];
            int nr = 0;
            if (std::fabs(qa) > 1e-12f) {
                const float disc = qb * qb - 4 * qa * qc;
                if (disc >= 0) {
                    const float sq = std::sqrt(disc);
                    const float q = -0.5f * (qb + std::copysign(sq, qb));  // stable quadratic
                    r[nr++] = q / qa;
                    if (q != 0) r[nr++] = qc / q;
                }
            } else if (std::fabs(qb) > 1e-12f) {
                r[nr++] = -qc / qb;
            }
            if (nr == 2 && r[0] > r[1]) std::swap(r[0], r[1]);
            for (int i = 0; i < nr; ++i)
                if (r[i] > 0 && r[i] < len) bp[nb++] = r[i];
        } else {
            float r[3];
            int nr = 0;
            const int pairs[3][2] = {{0, 1}, {1, 2}, {0, 2}};
            for (auto& pr : pairs) {
                const float dd = d[pr[0]] - d[pr[1]];
                if (std::fabs(dd) > 1e-12f) {
                    const float s = (x0[pr[1]] - x0[pr[0]]) / dd;
                    if (s > 0 && s < len) r[nr++] = s;
                }
            }
            for (int i = 1; i < nr; ++i)  // at most 3: insertion sort
                for (int j = i; j > 0 && r[j - 1] > r[j]; --j) std::swap(r[j - 1], r[j]);
            for (int i = 0; i < nr; ++i) bp[nb++] = r[i];
        }
        bp[nb++] = len;
        auto eval = [&](float s) {
            if (opt_.interpolation == Interpolation::Trilinear) return ((k3 * s + k2) * s + k1) * s + k0;
            float f[3];
            at(s, f);
            return interp(c, f);
        };
        float sa = bp[0], fa = eval(sa);
        if (fa <= 0) return finish(o, d, cell, c, x0, 0.0f, t_in, hit);
        for (int i = 1; i < nb; ++i) {
            const float sb = bp[i], fb = eval(sb);
            if (fb <= 0) {
                float s;
                if (opt_.interpolation == Interpolation::Tetrahedral) {
                    s = sa + (sb - sa) * (fa / (fa - fb));  // linear on this piece: exact
                } else {
                    s = newton(k0, k1, k2, k3, sa, sb, fa, fb);
                }
                return finish(o, d, cell, c, x0, s, t_in, hit);
            }
            sa = sb, fa = fb;
        }
        return false;
    }

    /// The root of the cubic k0 + k1 s + k2 s² + k3 s³ (the trilinear interpolant along the ray)
    /// in [sa, sb], where it is monotonic and brackets one (fa > 0 ≥ fb): safeguarded Newton
    /// (Horner), regula falsi to start and bisection when a step leaves the bracket. Stops at
    /// |f| < kRootTol or a step below 1e-4 voxels: 1–2 steps for 99 % of the hits of the 512³
    /// bench frame, at most 5 (the step test alone took 4–15 steps at grazing hits).
    static float newton(float k0, float k1, float k2, float k3, float sa, float sb, float fa, float fb) {
        float lo = sa, hi = sb;
        float s = sa + (sb - sa) * (fa / (fa - fb));
        if (!(s > lo && s < hi)) s = 0.5f * (lo + hi);
        for (int it = 0; it < 24; ++it) {
            const float p = ((k3 * s + k2) * s + k1) * s + k0;
            if (p > 0) lo = s;
            else hi = s;
            // On the zero set to 1e-5 voxels (|∇f| ≈ 1): done. Where the ray grazes the surface
            // (f' ≈ 0 at the root, a near-double root) Newton converges only linearly and the
            // step test below would take 4–15 more steps to pin down an ill-conditioned t.
            if (std::fabs(p) < kRootTol) break;
            const float dp = (3 * k3 * s + 2 * k2) * s + k1;
            float sn = dp != 0 ? s - p / dp : 0.5f * (lo + hi);
            if (!(sn > lo && sn < hi)) sn = 0.5f * (lo + hi);
            const float step = std::fabs(sn - s);
            s = sn;
            if (step < 1e-4f || hi - lo < 1e-4f) break;
        }
        return std::min(std::max(s, lo), hi);
    }

    bool finish(const float[3], const float d[3], const int[3], const float c[8], const float x0[3], float s,
                float t_in, Hit& hit) const {
        float f[3];
        for (int a = 0; a < 3; ++a) f[a] = std::min(std::max(x0[a] + s * d[a], 0.0f), 1.0f);
        float g[3];
        if (opt_.interpolation == Interpolation::Trilinear)
            trilinear_gradient(c, f[0], f[1], f[2], g);
        else
            tetrahedral(c, f[0], f[1], f[2], g);
        hit.hit = true;
        hit.t = t_in + s;
        for (int a = 0; a < 3; ++a) hit.n[a] = g[a];
        return true;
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
    /// own from the eye: one sample of the anti-aliasing pass.
    void sample_colour(double xs, double ys, float rgb[3], TileCounters& tc) const {
        double wo[3], wd[3];
        rg_.ray(xs, ys, wo, wd);
        float o[3], d[3];
        for (int a = 0; a < 3; ++a) o[a] = float((wo[a] - g_.origin[a]) / h_), d[a] = float(wd[a]);
        uint32_t q = 0;
        const Hit hit = opt_.mode == TraceMode::Sphere ? trace_sphere(o, d, q) : trace(o, d, 0.0f, q, tc);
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
        float occ = 0, w = 0.5f;
        for (int k = 1; k <= 4; ++k, w *= 0.5f) {
            const float dist = 0.25f * k * ao_range_;
            float p[3];
            for (int a = 0; a < 3; ++a) p[a] = o[a] + hit.t * d[a] + n[a] * dist;
            const float v = std::min(s_.value(p, opt_.interpolation) - offset_, ao_range_);
            ++ao_queries;
            occ += w * std::min(std::max((dist - v - ao_noise_) / dist, 0.0f), 1.0f);
        }
        const float ao = std::min(std::max(1.0f - 1.6f * occ, 0.0f), 1.0f);
        return (0.12f + 0.88f * lambert) * ao;
    }

    // ---- recursive frustum tracing --------------------------------------------------------
    /// One frustum's march along its centre ray (docs/TRACING.md, "Recursive frustum tracing").
    struct March {
        int x0, y0, x1, y1;
        float oc[3], dc[3], a0, k;  // voxel_cone
        float t, tq;                // proven empty up to t; the next query point
        Ball last;                  // the last ball that reached back to t (passed to children)
        int steps;
        enum { kGoing, kStopped, kMissed } state = kStopped;  // (set by march_begin)
    };

    /// Frustum [x0, x1) × [y0, y1) from t; where the parent's free ball holds its centre point
    /// at t, its first step comes from the ball inside that one (no query).
    void march_begin(March& m, int x0, int y0, int x1, int y1, float t, const Ball& parent, TileCounters& tc) const {
        ++tc.frustums;
        m.x0 = x0, m.y0 = y0, m.x1 = x1, m.y1 = y1;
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
        const int rect[4] = {x0, y0, x1, y1};
        march_all(&rect, 1, t, Ball(), tc);
    }

    /// Frustums for rectangles {x0, y0, x1, y1} (single pixels are traced at once), all from t.
    /// Their marches are independent chains of queries (each query waits for the last one's
    /// result): stepping them in turn lets the core overlap them.
    /// parent: the free ball the rectangles' frustum stopped with (r ≤ 0: none).
    void march_all(const int (*rects)[4], int n_rects, float t, const Ball& parent, TileCounters& tc) const {
        March m[4];
        int n = 0;
        for (int r = 0; r < n_rects; ++r) {
            const int x0 = rects[r][0], y0 = rects[r][1], x1 = rects[r][2], y1 = rects[r][3];
            if (x1 - x0 == 1 && y1 - y0 == 1) trace_and_shade(x0, y0, t, tc, parent);
            else march_begin(m[n++], x0, y0, x1, y1, t, parent, tc);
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
        if (m.state == March::kMissed) {
            miss(m.x0, m.y0, m.x1, m.y1, tc);
            return;
        }
        // A small frustum (≤ 4×4 pixels) whose cross-section is already narrow (fine pixels) hands
        // its pixels to the walk here rather than to 2×2 frustums: they cross a few more cells
        // (bit tests), which costs less than the 2×2 level's queries near the surface.
        if (m.x1 - m.x0 <= 4 && m.y1 - m.y0 <= 4 && m.a0 + m.k * m.t < kWalkBelow) {
            for (int y = m.y0; y < m.y1; ++y)
                for (int x = m.x0; x < m.x1; ++x) trace_and_shade(x, y, m.t, tc, m.last);
            return;
        }
        split(m.x0, m.y0, m.x1, m.y1, m.t, m.last, tc);
    }

    /// The (up to 4) children of [x0, x1) × [y0, y1) (2 when one side is a single pixel),
    /// starting where the parent stopped: its frustum up to t is free.
    void split(int x0, int y0, int x1, int y1, float t, const Ball& parent, TileCounters& tc) const {
        const int xm = (x1 - x0) > 1 ? (x0 + x1) / 2 : x1, ym = (y1 - y0) > 1 ? (y0 + y1) / 2 : y1;
        int kids[4][4];
        int n = 0;
        auto add = [&](int a0, int b0, int a1, int b1) {
            if (a0 >= a1 || b0 >= b1) return;
            kids[n][0] = a0, kids[n][1] = b0, kids[n][2] = a1, kids[n][3] = b1;
            ++n;
        };
        add(x0, y0, xm, ym), add(xm, y0, x1, ym), add(x0, ym, xm, y1), add(xm, ym, x1, y1);
        march_all(kids, n, t, parent, tc);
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
    double h_;
    float offset_, e_max_;
    float ao_range_, ao_noise_;      // shade_hit: voxels
    float fwd_[3];
    float eye_v_[3];                 // eye, voxel units
    std::vector<float> ray_col_, ray_row_;  // init_ray_tables
    float footprint0_, footprint_slope_;
    float boundary_clearance_;
    float t_far_;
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
    img.depth.allocate(np);
    img.normal.allocate(3 * np);
    img.mask.allocate(np);
    img.queries.allocate(np);

    const Tracer tracer(grid, cam, opt, cache);
    const int ts = opt.tile_size;
    const int ntx = (cam.width + ts - 1) / ts, nty = (cam.height + ts - 1) / ts;
    tbb::enumerable_thread_specific<TileCounters> counters;
    tbb::enumerable_thread_specific<Staging> staging;
    auto body = [&](const tbb::blocked_range<int>& range) {
        TileCounters& tc = counters.local();
        Staging& out = staging.local();
        tc.out = &out;
        for (int i = range.begin(); i != range.end(); ++i) {
            const int tx = i % ntx, ty = i / ntx;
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
            for (int x = 0; x < cam.width; ++x) edge[size_t(y) * cam.width + x] = is_edge(img, x, y);
    };
    tbb::enumerable_thread_specific<TileCounters> aa_counters;
    auto resample = [&](const tbb::blocked_range<int>& rows) {
        TileCounters& tc = aa_counters.local();
        for (int y = rows.begin(); y != rows.end(); ++y)
            for (int x = 0; x < cam.width; ++x) {
                const size_t i = size_t(y) * cam.width + x;
                if (!edge[i]) continue;
                ++tc.aa_pixels;
                tracer.antialias(x, y, img.rgb.data() + 3 * i, tc);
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
