/// @file trace_cache.h
/// @brief Per-brick tables of the tracer (surface-cell masks, Lipschitz bounds, frustum-query
///        bounds), filled on first use with a stamp, and TraceCacheState: the tables, brick
///        map and validation kept across renders of one unchanging grid (tracer.h TraceCache).
#pragma once

#include <algorithm>
#include <atomic>
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "brick_map.h"
#include "sdfbake/grid.h"
#include "sdfbake/image.h"

namespace sdfbake {

/// A float kept in an atomic word (relaxed: the entry's stamp, stored last with release,
/// orders the entry's words).
inline float load_float(const std::atomic<uint32_t>& a) {
    const uint32_t u = a.load(std::memory_order_relaxed);
    float v;
    std::memcpy(&v, &u, 4);
    return v;
}
inline void store_float(std::atomic<uint32_t>& a, float v) {
    uint32_t u;
    std::memcpy(&u, &v, 4);
    a.store(u, std::memory_order_relaxed);
}

/// Per stored brick, computed on first use by whichever thread needs it (the values are pure
/// functions of the bricks' codes, scales and the render offset, so the images do not depend
/// on the thread): the Lipschitz bound of its interpolant and its surface-cell mask
/// (Sampler::surface_cells), and for frustum queries the neighbourhood bounds (BrickExt), each
/// valid when its stamp is the table's. Separate arrays, so that frustum queries (BrickExt) and
/// the walk (mask, BrickInfo) each read densely packed entries.
struct BrickInfo {  // 8 bytes (8 bricks to a cache line): the walk's fill check
    std::atomic<uint32_t> lip_bits;
    std::atomic<uint32_t> stamp;  // the table's stamp once lip and mask are filled
};
struct BrickExt {  // 16 bytes: what frustum queries read (brick_clearance)
    std::atomic<uint32_t> inv_lip_bits;  // 1 / L_b (L_b as in BrickInfo; a product is shorter than a division)
    std::atomic<uint32_t> inv_l_bits;  // 1 / L_ext: L_ext the largest L_b of b and its stored neighbours
    std::atomic<uint32_t> reach_bits;  // M: the least clearance of its neighbours without a brick (≤ 8)
    std::atomic<uint32_t> stamp;       // the table's stamp once the three are filled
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
uint32_t next_stamp();

/// One BrickInfo table: for one grid's bricks and one render offset.
struct BrickTable {
    std::shared_ptr<const BrickMap> map;       // a TraceCache's: built once with the table
    std::unique_ptr<void, PoolDeleter> block;  // the masks, then the infos
    BrickMask* mask = nullptr;
    BrickInfo* info = nullptr;
    BrickExt* ext = nullptr;
    uint32_t stamp = 0;
    float offset = 0;  // voxel units
    explicit BrickTable(int n_bricks, float off) : stamp(next_stamp()), offset(off) {
        const size_t n = size_t(std::max(n_bricks, 1));
        block.reset(image_alloc(n * (sizeof(BrickMask) + sizeof(BrickExt) + sizeof(BrickInfo)), true));
        mask = static_cast<BrickMask*>(block.get());
        ext = reinterpret_cast<BrickExt*>(mask + n);
        info = reinterpret_cast<BrickInfo*>(ext + n);
    }
};

struct TraceCacheState {
    std::mutex mutex;
    const void* brick_data = nullptr;
    const float *brick_offset = nullptr, *brick_scale = nullptr;
    const void *tile_child = nullptr, *tile_value = nullptr, *node_child = nullptr, *node_value = nullptr;
    int n_bricks = -1, n_nodes = -1, bits = 0, resolution = 0, tiles = 0;
    double voxel_size = 0, origin[3] = {0, 0, 0};
    std::vector<std::shared_ptr<BrickTable>> tables;  // most recent last, a few offsets
    bool valid = false;                               // the grid passed GridView::validate

    /// Starts over (no tables, not validated) when g is not the grid these are for.
    void adopt(const GridView& g) {
        if (brick_data == g.brick_data && brick_offset == g.brick_offset && brick_scale == g.brick_scale &&
            tile_child == g.tile_child && tile_value == g.tile_value && node_child == g.node_child &&
            node_value == g.node_value && n_bricks == g.n_bricks && n_nodes == g.n_nodes && bits == g.bits &&
            resolution == g.resolution && tiles == g.tiles && voxel_size == g.voxel_size &&
            std::memcmp(origin, g.origin, sizeof origin) == 0)
            return;
        tables.clear();
        valid = false;
        brick_data = g.brick_data, brick_offset = g.brick_offset, brick_scale = g.brick_scale;
        tile_child = g.tile_child, tile_value = g.tile_value, node_child = g.node_child, node_value = g.node_value;
        n_bricks = g.n_bricks, n_nodes = g.n_nodes, bits = g.bits, resolution = g.resolution, tiles = g.tiles;
        voxel_size = g.voxel_size;
        std::memcpy(origin, g.origin, sizeof origin);
    }

    /// GridView::validate of grid g, run once: its arrays do not change while the cache lives.
    std::string validate(const GridView& g) {
        std::lock_guard<std::mutex> lock(mutex);
        adopt(g);
        if (valid) return {};
        std::string err = g.validate();
        valid = err.empty();
        return err;
    }

    /// The tables (and brick map) of grid g at this offset; e_max: E of docs/TRACING.md.
    std::shared_ptr<BrickTable> table(const GridView& g, float offset, float e_max) {
        std::lock_guard<std::mutex> lock(mutex);
        adopt(g);
        for (size_t i = 0; i < tables.size(); ++i)
            if (tables[i]->offset == offset) {
                auto t = tables[i];
                tables.erase(tables.begin() + std::ptrdiff_t(i));
                tables.push_back(t);
                return t;
            }
        tables.push_back(std::make_shared<BrickTable>(g.n_bricks, offset));
        tables.back()->map = build_brick_map(g, offset, e_max);
        if (tables.size() > 4) tables.erase(tables.begin());
        return tables.back();
    }
};

}  // namespace sdfbake
