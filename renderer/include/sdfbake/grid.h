/// @file grid.h
/// @brief Read-only view of a baked sdfbake grid (docs/FORMAT.md) and its sampling.
///
/// The view borrows the arrays the Python loader holds (zero-copy). Axis order is (x, y, z)
/// everywhere, arrays are C-order indexed [x][y][z]. Positions are world units unless a name
/// says `voxel` (voxel units: sample (i, j, k) sits at voxel position (i, j, k)).
#pragma once

#include <cstdint>
#include <string>

namespace sdfbake {

constexpr int kBrickCells = 8;    ///< cells per brick edge
constexpr int kBrickSamples = 9;  ///< samples per brick edge (one-sample apron)
constexpr int kTileBricks = 8;    ///< bricks per tile edge
constexpr int kMaxResolution = 1 << 16;  ///< largest N a view may have (int arithmetic stays exact)

/// Borrowed arrays of one grid. Owners outlive the view.
struct GridView {
    int resolution = 0;     ///< N, cells per axis (multiple of 8)
    int tiles = 0;          ///< T, tiles per axis
    int n_nodes = 0;
    int n_bricks = 0;
    int bits = 8;           ///< 8 or 16
    double voxel_size = 1;  ///< world units per cell
    double origin[3] = {0, 0, 0};  ///< world position of sample (0, 0, 0)

    const int32_t* tile_child = nullptr;   ///< (T, T, T)
    const float* tile_value = nullptr;     ///< (T, T, T)
    const int32_t* node_child = nullptr;   ///< (n_nodes, 8, 8, 8)
    const uint16_t* node_value = nullptr;  ///< (n_nodes, 8, 8, 8) IEEE half bits
    const void* brick_data = nullptr;      ///< (n_bricks, 9, 9, 9) uint8 or uint16
    const float* brick_offset = nullptr;   ///< (n_bricks,)
    const float* brick_scale = nullptr;    ///< (n_bricks,)

    /// Checks sizes, every index (tile → node → brick) against the array bounds, and the values
    /// the sampler relies on (finite h and origin, no NaN far values, finite brick maps).
    /// The caller guarantees each array holds as many elements as the counts say.
    /// Returns an empty string when the view is consistent, else what is wrong.
    std::string validate() const;
};

/// IEEE 754 binary16 bits → float.
float half_to_float(uint16_t h);

}  // namespace sdfbake
