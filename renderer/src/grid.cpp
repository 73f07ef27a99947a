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
    // Branch-free reductions (they vectorize); the loops run on every render.
    const int64_t n_tiles = int64_t(tiles) * tiles * tiles;
    const int64_t n_slots = int64_t(n_nodes) * kTileBricks * kTileBricks * kTileBricks;
    auto any_out_of_range = [](const int32_t* c, int64_t n, int32_t limit) {
        // c < −1 or c ≥ limit, as one unsigned compare of c + 1 against limit + 1
        const uint32_t bound = uint32_t(limit) + 1u;
        uint32_t bad = 0;
        for (int64_t i = 0; i < n; ++i) bad |= uint32_t(uint32_t(c[i]) + 1u >= bound);
        return bad != 0;
    };
    if (any_out_of_range(tile_child, n_tiles, n_nodes)) return "tile_child index out of range";
    if (any_out_of_range(node_child, n_slots, n_bricks)) return "node_child index out of range";
    // NaN far values or brick maps turn every step of a sphere tracer into NaN
    auto float_bits = [](const float* v, int64_t i) {
        uint32_t b;
        std::memcpy(&b, v + i, 4);
        return b;
    };
    uint32_t nan = 0;
    for (int64_t t = 0; t < n_tiles; ++t) nan |= uint32_t((float_bits(tile_value, t) & 0x7fffffffu) > 0x7f800000u);
    if (nan) return "tile_value contains NaN";
    for (int64_t s = 0; s < n_slots; ++s) nan |= uint32_t((node_value[s] & 0x7fffu) > 0x7c00u);
    if (nan) return "node_value contains NaN";
    uint32_t nonfinite = 0, negative = 0;
    for (int64_t b = 0; b < n_bricks; ++b) {
        const uint32_t o = float_bits(brick_offset, b), sc = float_bits(brick_scale, b);
        nonfinite |= uint32_t((o & 0x7f800000u) == 0x7f800000u) | uint32_t((sc & 0x7f800000u) == 0x7f800000u);
        negative |= uint32_t(sc > 0x80000000u);  // below −0 (−0 itself is a zero scale)
    }
    if (nonfinite) return "brick_offset / brick_scale contain non-finite values";
    if (negative) return "brick_scale has negative entries";
    return {};
}

}  // namespace sdfbake
