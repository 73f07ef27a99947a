/// @file tracer.h
/// @brief Sphere tracer for GridView: per-pixel tracing and recursive frustum tracing
///        (docs/TRACING.md has the maths), multi-threaded over screen tiles with TBB.
///
/// Cameras follow renderer/camera.py exactly (pixel centres, py down, depth = t along the unit
/// ray direction, world units). Images are row-major (H, W[, 3]), row 0 at the top.
#pragma once

#include <algorithm>
#include <cstddef>
#include <cstdint>
#include <cstdlib>
#include <new>
#include <string>
#include <utility>
#include <vector>

#include "sdfbake/grid.h"
#include "sdfbake/sampler.h"

namespace sdfbake {

/// The camera of renderer/camera.py, world units.
struct Camera {
    double eye[3] = {0, 0, 1};
    double target[3] = {0, 0, 0};
    double up[3] = {0, 1, 0};
    double fov_deg = 35;  ///< vertical field of view (perspective)
    int width = 512;
    int height = 512;
    bool orthographic = false;
    double ortho_height = 1;  ///< world height of the view (orthographic)
};

/// Frustum: recursive frustum tracing, per-pixel tracing below; Pixel: per-pixel tracing with
/// region-exit jumps through the brick map and, inside stored bricks, a cell walk over the
/// bricks' surface-cell masks; Sphere: plain per-pixel sphere tracing (steps of the sampled
/// clearance only, every cell near the surface read), the baseline. All three use the same
/// exact cell solve.
enum class TraceMode { Frustum = 0, Pixel = 1, Sphere = 2 };

struct RenderOptions {
    TraceMode mode = TraceMode::Frustum;
    Interpolation interpolation = Interpolation::Trilinear;
    int threads = 0;           ///< 0: TBB's default
    double offset = 0;         ///< world units; renders d − offset = 0 (keep |offset| < band − 1 voxel)
    bool ambient_occlusion = false;
    /// How far from the surface the grid's values are distances (voxels): the band. Ambient
    /// occlusion samples the field within it and reads any larger value as "at least this far"
    /// (far-field values are lower bounds, docs/TRACING.md "Shading").
    double ao_range_voxels = 3;
    /// 1, or 4: pixels on an edge of the 1-sample image (coverage or shading contrast) get
    /// four rotated-grid samples, averaged (rgb only; depth, normal, mask stay the centre's).
    int samples = 1;
    int tile_size = 16;        ///< screen tile edge (pixels): the unit of threading and top frustum
    float split_margin = 0.25f;  ///< split when R ≤ ρ (1 + margin) + min_advance
    float over_relaxation = 1.3f;  ///< frustum steps: query ω × the safe step ahead (1: plain)
};

constexpr int kQueryHistogramBins = 64;  ///< bins 0 … 62 exact, bin 63: ≥ 63

struct RenderStats {
    uint64_t frustum_queries = 0;  ///< distance queries made by frustums (all levels above pixels)
    uint64_t pixel_queries = 0;    ///< distance queries made by per-pixel tracing (incl. DDA cells)
    uint64_t ao_queries = 0;
    uint64_t aa_pixels = 0;        ///< pixels given four rotated-grid samples (samples = 4)
    uint64_t aa_queries = 0;       ///< distance queries of those samples (not in the histogram)
    uint64_t hits = 0;
    uint64_t frustums = 0;         ///< frustums marched (all levels)
    uint64_t cell_steps = 0;       ///< fast modes: cells the per-pixel DDA crossed (a bit test
                                   ///< each; those that may hold the surface are also queries)
    double wall_s = 0;             ///< tracing + shading, seconds
    std::vector<uint64_t> histogram = std::vector<uint64_t>(kQueryHistogramBins, 0);  ///< pixel-level queries per pixel
};

/// Blocks for output images. Freed blocks go back to a small pool (at most kImagePoolBlocks
/// blocks, kImagePoolBytes in all) and are handed out again for the same size: a turntable
/// renders the same image sizes frame after frame, and a fresh block costs a page fault and a
/// zeroed page per 4 KiB (or 2 MiB huge page) on first touch, as much as a few percent of a
/// frame. Blocks of 2 MiB or more are 2 MiB-aligned and advised for transparent huge pages.
/// Thread-safe. image_free(nullptr) does nothing. zero_fresh: a block that is not reused is
/// zero-filled (a reused one holds what its last owner left).
void* image_alloc(size_t bytes, bool zero_fresh = false);
void image_free(void* p);
constexpr size_t kImagePoolBlocks = 16;
constexpr size_t kImagePoolBytes = size_t(512) << 20;

/// An output image: allocated once, **uninitialised** (the tracer writes every element exactly
/// once), freed with image_free (release() hands the block to e.g. a numpy capsule).
template <class T>
class ImageBuffer {
public:
    ImageBuffer() = default;
    ImageBuffer(const ImageBuffer&) = delete;
    ImageBuffer& operator=(const ImageBuffer&) = delete;
    ImageBuffer(ImageBuffer&& o) noexcept : p_(std::exchange(o.p_, nullptr)), n_(std::exchange(o.n_, 0)) {}
    ImageBuffer& operator=(ImageBuffer&& o) noexcept {
        std::swap(p_, o.p_), std::swap(n_, o.n_);
        return *this;
    }
    ~ImageBuffer() { image_free(p_); }

    void allocate(size_t n) {
        image_free(p_);
        p_ = nullptr, n_ = 0;
        p_ = static_cast<T*>(image_alloc(std::max<size_t>(n, 1) * sizeof(T)));
        n_ = n;
    }
    T* data() { return p_; }
    const T* data() const { return p_; }
    size_t size() const { return n_; }
    T& operator[](size_t i) { return p_[i]; }
    const T& operator[](size_t i) const { return p_[i]; }
    /// Gives up ownership (free the result with image_free).
    T* release() {
        n_ = 0;
        return std::exchange(p_, nullptr);
    }

private:
    T* p_ = nullptr;
    size_t n_ = 0;
};

struct RenderImages {
    int width = 0, height = 0;
    ImageBuffer<float> rgb;          ///< (H, W, 3) headlight Lambert (× AO), display [0, 1]
    ImageBuffer<float> depth;        ///< (H, W) t along the unit ray, world units; +inf missed
    ImageBuffer<float> normal;       ///< (H, W, 3) world unit normal; 0 where missed
    ImageBuffer<uint8_t> mask;       ///< (H, W) 1 where hit
    ImageBuffer<uint32_t> queries;   ///< (H, W) pixel-level distance queries of each pixel
};

struct TraceCacheState;

/// Per-brick tables (surface-cell masks, Lipschitz bounds, the brick map) and the grid's
/// validation (GridView::validate) kept across renders of one grid whose arrays cannot change —
/// the Python loader's grids, memory-mapped read-only — the way a ray caster keeps its BVH: a
/// turntable computes each brick's tables and checks the arrays once, not once per frame. The
/// cache remembers the arrays it was filled for (addresses, counts, bits, voxel size, origin)
/// and starts over when handed other ones. Thread-safe; renders may share it.
class TraceCache {
public:
    TraceCache();
    ~TraceCache();
    TraceCache(const TraceCache&) = delete;
    TraceCache& operator=(const TraceCache&) = delete;
    TraceCacheState& state() const { return *state_; }

private:
    TraceCacheState* state_;
};

/// Renders the grid. Returns an empty string on success, else what is wrong (the view is
/// validated first). Thread-count independent: the output is bitwise the same for any threads
/// and with or without a cache. `cache` (optional): only for grids whose arrays stay unchanged
/// while the cache lives.
std::string render(const GridView& grid, const Camera& camera, const RenderOptions& options,
                   RenderImages& images, RenderStats& stats, TraceCache* cache = nullptr);

/// The frustum step: a frustum whose cross-section at centre-ray parameter t is a disk of radius
/// ρ(t) = a + k t (k = tan of the bounding cone's half-angle, a = its radius at t = 0, both ≥ 0)
/// may advance by Δ = (R − ρ(t)) / (1 + k) when the ball of radius R around the centre point is
/// empty: the slab [t, t + Δ] of the frustum then lies inside that ball. Negative: do not step.
inline float frustum_step(float R, float a, float k, float t) { return (R - (a + k * t)) / (1 + k); }

/// The backward reach of the same ball: the slab [t − s, t] of the frustum lies inside the empty
/// ball of radius R around the centre point at t when s ≤ R − ρ(t) (a point of the slab is at
/// most s along the centre ray and ρ(t − s) ≤ ρ(t) across it). Over-relaxed steps use it to
/// check that a long step left no gap behind.
inline float frustum_back_cover(float R, float a, float k, float t) { return R - (a + k * t); }

/// Where a perspective child frustum (cone slope k) starts when its parent proved its own
/// frustum free up to centre parameter t. A pixel ray at angles α_c, α_p to the child's and the
/// parent's centre rays is at parent parameter s cos α_p / cos α_c where it is at child
/// parameter s — beyond t for s = t when α_c > α_p (a pixel near the parent's centre). From
/// t (1 − k² / 2) ≤ t cos α_c ≤ t cos α_c / cos α_p on, no part of its pixel rays lies between
/// the parent's proof and the child's (2e-7 t more for float rounding).
inline float frustum_child_start(float t, float k) { return t - t * (0.5f * k * k + 2e-7f); }

/// A bound on the cone slope of a perspective frustum, from its size alone: in the camera's
/// orthonormal frame a ray is (1, a, b); every ray (1, a, b) with |(a, b) − (ca, cb)| ≤ δ makes
/// an angle with c = (1, ca, cb) whose tangent is at most δ / (|c| − δ). (With v = c + e,
/// e = (0, Δa, Δb), |e| ≤ δ: |v × c| = |e × c| ≤ δ |c| and v · c ≥ |c|² − δ |c|.) Nearly tight:
/// within a factor |c| / (|c| − δ) of the largest tangent for e across c. Takes c_len = |c| (the
/// caller has it: the centre ray's length before normalising). Negative (no bound) unless
/// δ < |c| / 2.
inline double cone_slope_bound(double c_len, double delta) {
    return delta < 0.5 * c_len ? delta / (c_len - delta) : -1.0;
}

/// The bounding cone of the pixel-centre rays of pixels [x0, x1) × [y0, y1), world units:
/// centre ray origin + t dir (unit), cross-section radius a + k t at centre parameter t.
struct Cone {
    double origin[3], dir[3];
    double a, k;
};
Cone frustum_cone(const Camera& camera, int x0, int y0, int x1, int y1);

/// The ray through continuous image position (xs, ys) (pixel (px, py)'s centre is (px + 0.5,
/// py + 0.5); camera.py conventions), world units, unit direction.
void pixel_ray(const Camera& camera, double xs, double ys, double origin[3], double dir[3]);

/// Every pixel centre's ray, row-major (H, W, 3) each, float32 (computed in double as
/// pixel_ray, then rounded): what a reference ray caster (Embree) takes.
void camera_rays(const Camera& camera, float* origins, float* dirs);

}  // namespace sdfbake
