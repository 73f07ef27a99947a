/// @file tracer.cpp
/// @brief Per-pixel and recursive frustum sphere tracing of a GridView (docs/TRACING.md).
///
/// All marching happens in voxel units (t and distances / voxel_size); the images get world
/// units. The rendered surface is the zero set of (interpolant − offset) inside stored bricks.
#include "sdfbake/tracer.h"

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
#include <cstdlib>
#include <cstring>
#include <limits>
#include <memory>
#include <mutex>
#include <unordered_map>

// The x86-64-v3 kernel: GCC or Clang on x86-64 (target pragmas, __builtin_cpu_supports).
#if !defined(SDFBAKE_KERNEL_V3)
#if defined(__x86_64__) && defined(__GNUC__)
#define SDFBAKE_KERNEL_V3 1
#else
#define SDFBAKE_KERNEL_V3 0
#endif
#endif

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

Cone frustum_cone(const Camera& c, int x0, int y0, int x1, int y1) { return cone_of(RayGen(c), x0, y0, x1, y1); }

namespace {

/// Tables at brick resolution, built once per grid and offset (docs/TRACING.md "Brick map"):
/// which stored brick holds each brick cell, and for cells without one a clearance valid on the
/// whole closed cell box. They replace the tile → node → brick walk in the hot loop.
struct BrickMap {
    int nb = 0, nt = 0;
    std::vector<int32_t> brick;    // (nb, nb, nb) stored brick index, −1: none
    std::vector<float> clear;      // (nb, nb, nb) no brick: clearance on the closed cell box;
                                   //   kInsideSolid where the far bound says "inside the solid"
    std::vector<float> tile_clear; // (T, T, T) far tiles: the same on the tile box; −1: not far
};

/// Lower envelope of parabolas (q − p)² + f[p]: out[q] = min_p of it (Felzenszwalb–Huttenlocher).
/// v, z: scratch of n and n + 1 entries.
void distance_transform_1d(const double* f, int n, double* out, int* v, double* z) {
    int k = 0;
    v[0] = 0;
    z[0] = -kInf;
    z[1] = kInf;
    for (int q = 1; q < n; ++q) {
        double s;
        for (;;) {
            const int p = v[k];
            s = ((f[q] + double(q) * q) - (f[p] + double(p) * p)) / (2.0 * (q - p));
            if (s > z[k] || k == 0) break;
            --k;
        }
        if (s <= z[k]) {  // k == 0 and the new parabola is lower everywhere
            v[0] = q;
            z[1] = kInf;
            continue;
        }
        ++k;
        v[k] = q;
        z[k] = s;
        z[k + 1] = kInf;
    }
    k = 0;
    for (int q = 0; q < n; ++q) {
        while (z[k + 1] < q) ++k;
        const double dq = q - v[k];
        out[q] = dq * dq + f[v[k]];
    }
}

/// offset, e_max: voxel units (the render offset, and E of docs/TRACING.md).
std::shared_ptr<const BrickMap> build_brick_map(const GridView& g, float offset, float e_max) {
    auto m = std::make_shared<BrickMap>();
    const int nb = g.resolution / kBrickCells, nt = g.tiles;
    m->nb = nb, m->nt = nt;
    const size_t cells = size_t(nb) * nb * nb;
    m->brick.assign(cells, -1);
    m->clear.assign(cells, 0.0f);
    m->tile_clear.assign(size_t(nt) * nt * nt, -1.0f);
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
                            m->clear[cell] = b >= 0 ? 0.0f : far_clear(half_to_float(g.node_value[slot]) * inv_h);
                        }
            }
    // Distance from each cell's box to the nearest stored brick's box, in cells: the Euclidean
    // distance transform (separable) of the stored mask dilated by one cell — along an axis the
    // gap between boxes i and j is max(|i − j| − 1, 0), the distance from i to the dilated j.
    // Integer-valued doubles (exact); `big` exceeds every real squared distance.
    const double big = 3.0 * (nb + 2) * (nb + 2);
    std::vector<double> f(cells, big);
    for (int x = 0; x < nb; ++x)
        for (int y = 0; y < nb; ++y)
            for (int z = 0; z < nb; ++z) {
                if (m->brick[index(x, y, z)] < 0) continue;
                for (int i = std::max(x - 1, 0); i <= std::min(x + 1, nb - 1); ++i)
                    for (int j = std::max(y - 1, 0); j <= std::min(y + 1, nb - 1); ++j)
                        for (int k = std::max(z - 1, 0); k <= std::min(z + 1, nb - 1); ++k) f[index(i, j, k)] = 0;
            }
    std::vector<double> line(nb), out(nb), zz(nb + 1);
    std::vector<int> v(nb);
    const size_t stride[3] = {size_t(nb) * nb, size_t(nb), 1};
    for (int axis = 2; axis >= 0; --axis) {
        const int u = (axis + 1) % 3, w = (axis + 2) % 3;
        for (int a = 0; a < nb; ++a)
            for (int b = 0; b < nb; ++b) {
                const size_t base = a * stride[u] + b * stride[w];
                bool any = false;
                for (int q = 0; q < nb; ++q) any |= (line[q] = f[base + q * stride[axis]]) < big;
                if (!any) continue;  // nothing to spread along this line
                distance_transform_1d(line.data(), nb, out.data(), v.data(), zz.data());
                for (int q = 0; q < nb; ++q) f[base + q * stride[axis]] = out[q];
            }
    }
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
    const float params[3] = {offset, e_max, float(g.voxel_size)};
    const int dims[2] = {g.resolution, g.tiles};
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

struct Hit {
    bool hit = false;
    float t = kInf;   // voxel units
    float n[3] = {0, 0, 0};  // voxel-space gradient direction (unnormalised)
};

/// One thread's copy of the tile it renders: the tracer writes pixels here (in L1), and the
/// finished tile goes to the images row by row, with streaming stores where the rows are
/// aligned — output that is not read again then neither evicts the grid's bricks from the
/// caches nor has its lines read before they are written.
struct Staging {
    int x0 = 0, y0 = 0, w = 0, h = 0;
    std::vector<float> rgb, depth, normal;
    std::vector<uint8_t> mask;
    std::vector<uint32_t> queries;
    void begin(int bx0, int by0, int bx1, int by1) {
        x0 = bx0, y0 = by0, w = bx1 - bx0, h = by1 - by0;
        const size_t n = size_t(w) * h;
        if (depth.size() < n) rgb.resize(3 * n), depth.resize(n), normal.resize(3 * n), mask.resize(n), queries.resize(n);
    }
    size_t at(int px, int py) const { return size_t(py - y0) * w + (px - x0); }
    /// n missed pixels from index i: no depth (inf), mask 0, normal 0, background colour.
    void background(size_t i, size_t n, const float colour[3]) {
        std::fill_n(depth.data() + i, n, std::numeric_limits<float>::infinity());
        std::memset(mask.data() + i, 0, n);
        std::memset(normal.data() + 3 * i, 0, 3 * n * sizeof(float));
        for (float* c = rgb.data() + 3 * i; c != rgb.data() + 3 * (i + n); c += 3)
            c[0] = colour[0], c[1] = colour[1], c[2] = colour[2];
    }
};

/// Counters of one thread (integer sums: the totals do not depend on the thread count).
struct TileCounters {
    Staging* out = nullptr;  // where this thread's pixels go
    uint64_t frustum_queries = 0, frustums = 0, ao_queries = 0, pixel_queries = 0, hits = 0, cell_steps = 0;
    uint64_t histogram[kQueryHistogramBins] = {};
    void pixel(uint32_t queries, bool hit) {
        pixel_queries += queries;
        hits += hit;
        histogram[std::min<uint32_t>(queries, kQueryHistogramBins - 1)] += 1;
    }
};

/// Per stored brick, computed on first use by whichever thread needs it (the values are pure
/// functions of the brick's codes, its scale and the render offset, so the images do not depend
/// on the thread): the Lipschitz bound of its interpolant and its surface-cell mask
/// (Sampler::surface_cells), valid when the stamp is the table's. Two arrays, so that frustum
/// queries (bound only) and the walk (mask) each read densely packed entries.
struct BrickInfo {  // 8 bytes (8 bricks to a cache line): what frustum queries read
    std::atomic<uint32_t> lip_bits;
    std::atomic<uint32_t> stamp;  // the table's stamp once lip and mask are filled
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
    std::unique_ptr<void, PoolDeleter> block;  // the masks, then the infos
    BrickMask* mask = nullptr;
    BrickInfo* info = nullptr;
    uint32_t stamp = 0;
    float offset = 0;  // voxel units
    explicit BrickTable(int n_bricks, float off) : stamp(next_stamp()), offset(off) {
        const size_t n = size_t(std::max(n_bricks, 1));
        block.reset(image_alloc(n * (sizeof(BrickMask) + sizeof(BrickInfo)), true));
        mask = static_cast<BrickMask*>(block.get());
        info = reinterpret_cast<BrickInfo*>(mask + n);
    }
};
}  // namespace

struct TraceCacheState {
    std::mutex mutex;
    const void* brick_data = nullptr;
    const float *brick_offset = nullptr, *brick_scale = nullptr;
    int n_bricks = -1, bits = 0;
    double voxel_size = 0;
    std::vector<std::shared_ptr<BrickTable>> tables;  // most recent last, a few offsets

    std::shared_ptr<BrickTable> table(const GridView& g, float offset) {
        std::lock_guard<std::mutex> lock(mutex);
        if (brick_data != g.brick_data || brick_offset != g.brick_offset || brick_scale != g.brick_scale ||
            n_bricks != g.n_bricks || bits != g.bits || voxel_size != g.voxel_size) {
            tables.clear();
            brick_data = g.brick_data, brick_offset = g.brick_offset, brick_scale = g.brick_scale;
            n_bricks = g.n_bricks, bits = g.bits, voxel_size = g.voxel_size;
        }
        for (size_t i = 0; i < tables.size(); ++i)
            if (tables[i]->offset == offset) {
                auto t = tables[i];
                tables.erase(tables.begin() + std::ptrdiff_t(i));
                tables.push_back(t);
                return t;
            }
        tables.push_back(std::make_shared<BrickTable>(g.n_bricks, offset));
        if (tables.size() > 4) tables.erase(tables.begin());
        return tables.back();
    }
};

TraceCache::TraceCache() : state_(new TraceCacheState) {}
TraceCache::~TraceCache() { delete state_; }

// ---- the kernel, once per instruction set, and the dispatch ---------------------------------
namespace kernel_baseline {
#include "tracer_kernel.inc"
}  // namespace kernel_baseline

#if SDFBAKE_KERNEL_V3
#pragma GCC push_options
#pragma GCC target("avx2,bmi,bmi2,lzcnt,popcnt")
namespace kernel_x86_64_v3 {
#include "tracer_kernel.inc"
}  // namespace kernel_x86_64_v3
#pragma GCC pop_options
#endif

namespace {
enum Kernel : int { kBaseline = 0, kV3 = 1 };
constexpr const char* kKernelNames[2] = {"baseline", "x86-64-v3"};

bool cpu_has_v3() {
#if SDFBAKE_KERNEL_V3
    __builtin_cpu_init();
    return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("bmi") && __builtin_cpu_supports("bmi2") &&
           __builtin_cpu_supports("popcnt") && __builtin_cpu_supports("lzcnt");
#else
    return false;
#endif
}

int kernel_by_name(const std::string& name) {
    for (int k = 0; k < 2; ++k)
        if (name == kKernelNames[k]) return k;
    return -1;
}

/// The kernel in use: the best the CPU runs, unless SDFBAKE_TRACER_ISA (read once) or
/// set_tracer_isa chose another.
std::atomic<int>& current_kernel() {
    static std::atomic<int> k([] {
        const int best = cpu_has_v3() ? kV3 : kBaseline;
        const char* env = std::getenv("SDFBAKE_TRACER_ISA");
        if (!env || !*env || std::string(env) == "auto") return best;
        const int want = kernel_by_name(env);
        return want >= 0 && want <= best ? want : best;  // unknown or unsupported: the best
    }());
    return k;
}
}  // namespace

std::vector<std::string> tracer_isas() {
    std::vector<std::string> out{kKernelNames[kBaseline]};
    if (cpu_has_v3()) out.emplace_back(kKernelNames[kV3]);
    return out;
}

std::string tracer_isa() { return kKernelNames[current_kernel().load()]; }

std::string set_tracer_isa(const std::string& name) {
    const bool has_v3 = cpu_has_v3();
    const int k = name == "auto" ? (has_v3 ? kV3 : kBaseline) : kernel_by_name(name);
    if (k < 0) return "unknown tracer instruction set '" + name + "' (baseline, x86-64-v3 or auto)";
    if (k == kV3 && !has_v3) return "this CPU cannot run the x86-64-v3 tracer (AVX2, BMI1/2, LZCNT, POPCNT)";
    current_kernel().store(k);
    return {};
}

std::string render(const GridView& grid, const Camera& cam, const RenderOptions& opt, RenderImages& img,
                   RenderStats& stats, TraceCache* cache) {
    const int k = current_kernel().load();
#if SDFBAKE_KERNEL_V3
    if (k == kV3) {
        std::string err = kernel_x86_64_v3::render_kernel(grid, cam, opt, img, stats, cache);
        stats.isa = kKernelNames[k];
        return err;
    }
#endif
    std::string err = kernel_baseline::render_kernel(grid, cam, opt, img, stats, cache);
    stats.isa = kKernelNames[kBaseline];
    return err;
}

}  // namespace sdfbake
