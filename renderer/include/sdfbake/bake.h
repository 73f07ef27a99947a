/// @file bake.h
/// @brief Exact narrow-band signed distances of a triangle mesh on the sparse grid of
///        docs/FORMAT.md (canonical frame), parallel over 8³ bricks.
///
/// @details The algorithm and its correctness argument are in docs/BAKE.md. In short:
/// faces are binned to the bricks whose box they come within `clamp` voxels of; every sample of
/// such a brick gets its exact unsigned distance from an 8-lane point–triangle kernel over the
/// brick's list (AVX2 where the CPU has it, a portable path with bit-identical results
/// otherwise), clamped at `clamp = band + √3` voxels (a lower bound beyond). Signs come from
/// the generalized winding number: exact crossing counts along the brick's lattice lines from
/// one corner whose winding number the dipole tree gives, checked against the other corners;
/// bricks near a boundary edge (holes) or failing the check query the tree per sample. Far
/// bricks and tiles take conservative bounds from the candidate lists and a distance transform
/// over the brick lattice, their side from the winding number at their centre.
/// Units: the mesh is in the canonical unit cube; outputs are canonical units (h = 1/N).
#pragma once

#include <cstdint>
#include <string>
#include <vector>

namespace sdfbake {

struct BakeParams {
    int resolution = 256;             ///< N, cells per axis (multiple of 8)
    double band_voxels = 3.0;         ///< every point with |d| ≤ band lies in a stored brick
    double far_min_step_voxels = 8.0; ///< a far tile's bound is at least this (else: a node)
    int threads = 0;                  ///< 0: all cores
    int simd = -1;                    ///< −1: best the CPU has; 0: portable; 1: AVX2
};

/// Seconds per phase and counts, for the stage report and the benchmark.
struct BakeStats {
    double seconds_prepare = 0, seconds_bin = 0, seconds_distance = 0, seconds_sign = 0, seconds_far = 0;
    int64_t candidate_pairs = 0;    ///< (brick, face) pairs after binning
    int64_t bricks_candidate = 0;   ///< bricks with at least one face within `clamp`
    int64_t bricks_active = 0;      ///< stored bricks
    int64_t corner_queries = 0;     ///< winding-number queries at brick corners
    int64_t bricks_sign_fallback = 0;  ///< bricks signed per sample (boundary edges, failed check)
    int64_t sample_queries = 0;     ///< winding-number queries at samples of those bricks
    int64_t far_queries = 0;        ///< winding-number queries at far brick and tile centres
    int64_t boundary_edges = 0;     ///< edges (welded by position) with unbalanced orientation
    int64_t tiles_far = 0, tiles_node = 0, bricks_far = 0;
    double clamp_voxels = 0;
    int threads = 0;
    std::string simd;               ///< "avx2" or "portable"
};

/// The sparse SDF (shapes and meaning as pipeline/sdf.py's SparseSdf, canonical units).
struct BakeResult {
    int tiles = 0;                       ///< T = ceil(N / 64)
    std::vector<int32_t> tile_child;     ///< (T, T, T)
    std::vector<float> tile_value;       ///< (T, T, T)
    std::vector<int32_t> node_coord;     ///< (n_nodes, 3)
    std::vector<int32_t> node_child;     ///< (n_nodes, 8, 8, 8)
    std::vector<float> node_value;       ///< (n_nodes, 8, 8, 8)
    std::vector<int32_t> brick_coord;    ///< (n_bricks, 3)
    std::vector<float> brick_values;     ///< (n_bricks, 9, 9, 9)
    BakeStats stats;
};

/// Stored samples are exact up to this many voxels from the surface, ± it beyond.
inline double bake_clamp_voxels(double band_voxels) { return band_voxels + 1.7320508075688772; }

/// V: (nv, 3) canonical positions, F: (nf, 3) indices < nv. Throws std::invalid_argument for
/// bad sizes, indices out of range or non-finite positions. Deterministic: the same bytes for
/// any `threads` and either `simd` path.
BakeResult bake_sdf(const double* V, int64_t nv, const int64_t* F, int64_t nf, const BakeParams& params);

/// Whether this CPU runs the AVX2 path.
bool bake_has_avx2();

}  // namespace sdfbake
