/// @file vdb_io.h
/// @brief OpenVDB level-set I/O and OpenVDB's own mesh → level set (the speed peer).
///
/// Geometry: a VDB voxel (i, j, k) *is* our sample (i, j, k) on write (transform = uniform
/// scale `voxel_size`, then translate `origin`), so the world position of both is
/// `origin + voxel_size * (i, j, k)`. Distances are world units, negative inside. Every
/// function throws `VdbError` (a `std::runtime_error`) whose message starts with the file.
#pragma once

#include <array>
#include <cstdint>
#include <map>
#include <stdexcept>
#include <string>
#include <vector>

#include "sdfbake/grid.h"

namespace sdfbake {

/// A file-level problem (missing file, no float grid, not a level set, bad transform, ...).
class VdbError : public std::runtime_error {
public:
    using std::runtime_error::runtime_error;
};

/// OpenVDB library version string, e.g. "10.0.1".
std::string openvdb_version();

/// Calls `openvdb::initialize()` once (thread-safe); every function below calls it.
void ensure_openvdb_initialized();

/// Counts of a written or built VDB grid.
struct VdbStats {
    int64_t active_voxels = 0;
    int64_t leaf_count = 0;
    double seconds = 0;        ///< wall seconds of the main work (build / meshToLevelSet)
    double write_seconds = 0;  ///< wall seconds spent writing the file (0: not written)
};

/// Writes `g` as an OpenVDB FloatGrid of class level set named "sdf" to `path` (directly;
/// the caller renames atomically).
///
/// background = `background_voxels * voxel_size` (world units). Every stored brick's samples
/// (dequantized, d = offset + scale * q) with |d| < background become active voxels; the
/// others, and the far field (from our far signs: inside stays negative), are inactive at
/// ±background. Values are saved as half floats, compressed (blosc if built in, else zip).
/// `metadata` becomes string metadata on the grid (names OpenVDB reserves are refused).
VdbStats write_level_set(const std::string& path, const GridView& g, double background_voxels,
                         const std::map<std::string, std::string>& metadata);

/// Our grid arrays rebuilt from a VDB level set (float32 values, not yet quantized).
///
/// Sample (i, j, k) is VDB voxel `index_offset + (i, j, k)`. The far field is
/// `sign * far_bound` with `far_bound = background - (sqrt(3)/2) * voxel_size`: in a proper
/// level set every inactive voxel has |d| >= background, every point of a far brick is within
/// sqrt(3)/2 voxels of one of its (inactive) corner samples, so by the 1-Lipschitz bound
/// |d| >= far_bound there. Inactive samples inside stored bricks read ±background, an
/// underestimate of |d| with the right sign.
struct LevelSetArrays {
    std::string grid_name;
    int resolution = 0;  ///< N, a multiple of 8
    int tiles = 0;       ///< T = ceil(N / 64)
    int n_nodes = 0;
    int n_bricks = 0;
    double voxel_size = 0;
    std::array<double, 3> origin{0, 0, 0};  ///< world position of sample (0, 0, 0)
    std::array<int32_t, 3> index_offset{0, 0, 0};
    double background = 0;  ///< world units
    double far_bound = 0;   ///< |far value|, world units
    int64_t active_voxels = 0;
    std::vector<int32_t> tile_child;   ///< (T, T, T)
    std::vector<float> tile_value;     ///< (T, T, T)
    std::vector<int32_t> node_coord;   ///< (n_nodes, 3)
    std::vector<int32_t> node_child;   ///< (n_nodes, 8, 8, 8)
    std::vector<float> node_value;     ///< (n_nodes, 8, 8, 8); +inf outside [0, N/8)
    std::vector<float> brick_values;   ///< (n_bricks, 9, 9, 9) world units
    std::map<std::string, std::string> metadata;  ///< the grid's metadata, as strings
};

/// Reads the first FloatGrid of `path` (or the one named `grid_name`) into our layout.
///
/// Requires a level set (a fog volume is refused) with an axis-aligned, uniform-scale linear
/// transform. Origin: the active-voxel bbox min minus at least one voxel, floored to a
/// multiple of 8 in index space (bricks align with VDB leaves); N covers the bbox plus one
/// margin sample. A brick is stored when any of its 9³ samples is active. Nodes are numbered
/// in x, y, z order of their tile coordinates, bricks in node order then x, y, z.
LevelSetArrays read_level_set(const std::string& path, const std::string& grid_name = "");

/// What OpenVDB itself says about a grid in a file (for checks and tests).
struct VdbInfo {
    std::string grid_name;
    std::string grid_class;  ///< "level set", "fog volume", ...
    std::string value_type;  ///< "float", ...
    bool save_float_as_half = false;
    double background = 0;
    std::array<double, 16> index_to_world{};  ///< 4×4, column-vector convention, row-major
    int64_t active_voxels = 0;
    int64_t leaf_count = 0;
    std::array<int32_t, 6> active_bbox{};  ///< index min (x, y, z), max (x, y, z), inclusive
    std::map<std::string, std::string> metadata;
};

/// Grid-level facts of the first FloatGrid (or the named one) of `path`.
VdbInfo inspect_level_set(const std::string& path, const std::string& grid_name = "");

/// Values and active states of the first FloatGrid (or the named one) at `n` index
/// coordinates `ijk` (n, 3), read through OpenVDB's accessor; `world` (n, 3) gets each
/// voxel's world position through the grid's transform.
void probe_level_set(const std::string& path, const std::string& grid_name, const int32_t* ijk,
                     int64_t n, float* values, uint8_t* active, double* world);

/// A borrowed triangle mesh: vertices (n_vertices, 3) float32 or float64, faces
/// (n_faces, 3) int32 or int64, C-order.
struct MeshView {
    const void* vertices = nullptr;
    bool vertices_double = false;
    int64_t n_vertices = 0;
    const void* faces = nullptr;
    bool faces_int64 = false;
    int64_t n_faces = 0;
};

/// OpenVDB's `tools::meshToLevelSet` at `voxel_size` (world units, transform = plain scale,
/// voxel (i, j, k) at world voxel_size * (i, j, k)) with a ±`half_width_voxels` band.
/// `seconds` times meshToLevelSet alone (not the input conversion). When `path` is not
/// empty the grid is written there (named "sdf", half floats, compressed).
VdbStats mesh_to_level_set(const MeshView& mesh, double voxel_size, double half_width_voxels,
                           const std::string& path = "");

/// Writes a small VDB file that our reader must refuse, for tests: `kind` is "fog" (a float
/// fog volume), "int" (an Int32Grid only) or "rotated" (a level set with a rotated transform).
void write_test_fixture(const std::string& path, const std::string& kind);

}  // namespace sdfbake
