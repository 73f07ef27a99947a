/// @file tracer.h
/// @brief Sphere tracer for GridView: per-pixel tracing and recursive frustum tracing
///        (docs/TRACING.md has the maths), multi-threaded over screen tiles with TBB: the render
///        API (options, statistics, images, the trace cache). Cameras are camera.h's, frustum
///        geometry frustum.h's, output blocks image.h's.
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

#include "sdfbake/camera.h"
#include "sdfbake/frustum.h"
#include "sdfbake/grid.h"
#include "sdfbake/image.h"
#include "sdfbake/sampler.h"

namespace sdfbake {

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
    /// Anti-aliasing samples start where the frustums of their pixel proved their rays free
    /// (false: traced from the eye; a test hook, the reference for that head start).
    bool aa_from_frustums = true;
    /// Also write RenderImages::rgb8 (the turntable's PNG frames); false leaves it empty.
    bool rgb8 = false;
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

struct RenderImages {
    int width = 0, height = 0;
    ImageBuffer<float> rgb;          ///< (H, W, 3) headlight Lambert (× AO), display [0, 1]
    ImageBuffer<uint8_t> rgb8;       ///< (H, W, 3) rgb in 8 bits, ⌊255 clamp(rgb, 0, 1) + ½⌋ (NaN: 0),
                                     ///< with RenderOptions::rgb8; else empty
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

}  // namespace sdfbake
