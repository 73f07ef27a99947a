/// @file brick_map.h
/// @brief The brick map (docs/TRACING.md "Brick map"): per brick cell, the stored brick that
///        holds it or a clearance valid on its whole box, built once per grid and render
///        offset from the grid's far field and the brick-lattice distance transform, and
///        cached by a hash of the arrays it depends on.
#pragma once

#include <cstddef>
#include <cstdint>
#include <memory>
#include <vector>

#include "sdfbake/grid.h"

namespace sdfbake {

constexpr float kInsideSolid = -1.0f;  // clearance marker: a far bound says "inside the solid"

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

/// The brick map of grid g at render offset `offset`; e_max: E of docs/TRACING.md (both voxels).
std::shared_ptr<const BrickMap> build_brick_map(const GridView& g, float offset, float e_max);
/// build_brick_map, re-used while the arrays it depends on hold the same bytes.
std::shared_ptr<const BrickMap> cached_brick_map(const GridView& g, float offset, float e_max);
/// 64-bit hash of a byte range (word-wise multiply–xorshift; a cache key, not cryptographic).
uint64_t hash_bytes(const void* data, size_t n, uint64_t h);

}  // namespace sdfbake
