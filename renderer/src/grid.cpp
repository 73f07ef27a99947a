/// @file grid.cpp
/// @brief GridView consistency checks and half-float decoding.
#include "sdfbake/grid.h"

#include <cmath>
#include <cstring>

namespace sdfbake {

float half_to_float(uint16_t h) {
    const uint32_t sign = (h & 0x8000u) << 16;
    const uint32_t exp = (h >> 10) & 0x1fu;
    const uint32_t man = h & 0x3ffu;
    uint32_t bits;
    if (exp == 0) {
        if (man == 0) {
            bits = sign;
        } else {  // subnormal: renormalise
            int e = -1;
            uint32_t m = man;
            do {
                ++e;
                m <<= 1;
            } while ((m & 0x400u) == 0);
            bits = sign | (uint32_t(127 - 15 - e) << 23) | ((m & 0x3ffu) << 13);
        }
    } else if (exp == 0x1f) {
        bits = sign | 0x7f800000u | (man << 13);
    } else {
        bits = sign | ((exp + 127 - 15) << 23) | (man << 13);
    }
    float f;
    std::memcpy(&f, &bits, sizeof f);
    return f;
}

std::string GridView::validate() const {
    if (resolution <= 0 || resolution % kBrickCells != 0)
        return "resolution must be a positive multiple of 8";
    const int bricks_per_axis = resolution / kBrickCells;
    if (tiles != (bricks_per_axis + kTileBricks - 1) / kTileBricks)
        return "tile count does not match the resolution";
    if (bits != 8 && bits != 16) return "bits must be 8 or 16";
    if (!(voxel_size > 0) || !std::isfinite(voxel_size)) return "voxel size must be positive";
    if (!tile_child || !tile_value) return "missing tile arrays";
    if (n_nodes < 0 || n_bricks < 0) return "negative counts";
    if (n_nodes > 0 && (!node_child || !node_value)) return "missing node arrays";
    if (n_bricks > 0 && (!brick_data || !brick_offset || !brick_scale))
        return "missing brick arrays";
    const int64_t n_tiles = int64_t(tiles) * tiles * tiles;
    for (int64_t t = 0; t < n_tiles; ++t) {
        const int32_t c = tile_child[t];
        if (c < -1 || c >= n_nodes) return "tile_child index out of range";
    }
    const int64_t n_slots = int64_t(n_nodes) * kTileBricks * kTileBricks * kTileBricks;
    for (int64_t s = 0; s < n_slots; ++s) {
        const int32_t c = node_child[s];
        if (c < -1 || c >= n_bricks) return "node_child index out of range";
    }
    return {};
}

}  // namespace sdfbake
