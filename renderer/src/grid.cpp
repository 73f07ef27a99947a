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
    // the sampler and tracer do cell and tile arithmetic in int (tile * 64 + 64, T³ slots):
    // keep N where that cannot overflow (the Python loader's limit too)
    if (resolution > kMaxResolution) return "resolution exceeds 65536";
    const int bricks_per_axis = resolution / kBrickCells;
    if (tiles != (bricks_per_axis + kTileBricks - 1) / kTileBricks)
        return "tile count does not match the resolution";
    if (bits != 8 && bits != 16) return "bits must be 8 or 16";
    if (!(voxel_size > 0) || !std::isfinite(voxel_size)) return "voxel size must be positive";
    // the sampler keeps 1 / h as a float: it must be a finite, non-zero float
    if (voxel_size < 1e-30 || voxel_size > 1e30) return "voxel size is out of range [1e-30, 1e30]";
    for (int a = 0; a < 3; ++a)
        if (!std::isfinite(origin[a]) || std::fabs(origin[a]) > 1e30) return "origin must be finite";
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
    // NaN far values or brick maps turn every step of a sphere tracer into NaN
    for (int64_t t = 0; t < n_tiles; ++t)
        if (std::isnan(tile_value[t])) return "tile_value contains NaN";
    for (int64_t s = 0; s < n_slots; ++s)
        if ((node_value[s] & 0x7fffu) > 0x7c00u) return "node_value contains NaN";
    for (int64_t b = 0; b < n_bricks; ++b) {
        if (!std::isfinite(brick_offset[b]) || !std::isfinite(brick_scale[b]))
            return "brick_offset / brick_scale contain non-finite values";
        if (brick_scale[b] < 0) return "brick_scale has negative entries";
    }
    return {};
}

}  // namespace sdfbake
