/// @file brick_map.cpp
/// @brief build_brick_map and its cache (brick_map.h).
#include "brick_map.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <mutex>

#include "sdfbake/edt.h"
#include "sdfbake/sampler.h"

namespace sdfbake {

namespace {
constexpr float kInf = std::numeric_limits<float>::infinity();
constexpr float kSqrtHalf3 = 0.8660254f;  // √3 / 2: max of corner_spread
}  // namespace

/// offset, e_max: voxel units (the render offset, and E of docs/TRACING.md).
std::shared_ptr<const BrickMap> build_brick_map(const GridView& g, float offset, float e_max) {
    auto m = std::make_shared<BrickMap>();
    const int nb = g.resolution / kBrickCells, nt = g.tiles;
    m->nb = nb, m->nt = nt;
    const size_t cells = size_t(nb) * nb * nb;
    m->brick.assign(cells, -1);
    m->clear.assign(cells, 0.0f);
    m->tile_clear.assign(size_t(nt) * nt * nt, -1.0f);
    m->brick_cell.assign(size_t(std::max(g.n_bricks, 0)), -1);
    const float inv_h = float(1.0 / g.voxel_size);
    auto far_clear = [&](float value_voxels) {  // the far bound's own clearance
        const float v = value_voxels - offset;
        return v > 0 ? std::max(v - e_max, 0.0f) : kInsideSolid;
    };
    auto index = [nb](int x, int y, int z) { return (size_t(x) * nb + y) * nb + z; };
    for (int tx = 0; tx < nt; ++tx)
        for (int ty = 0; ty < nt; ++ty)
            for (int tz = 0; tz < nt; ++tz) {
                const size_t tile = (size_t(tx) * nt + ty) * nt + tz;
                const int node = g.tile_child[tile];
                const float tile_c = node < 0 ? far_clear(g.tile_value[tile] * inv_h) : 0.0f;
                for (int i = 0; i < 8 && 8 * tx + i < nb; ++i)
                    for (int j = 0; j < 8 && 8 * ty + j < nb; ++j)
                        for (int k = 0; k < 8 && 8 * tz + k < nb; ++k) {
                            const size_t cell = index(8 * tx + i, 8 * ty + j, 8 * tz + k);
                            if (node < 0) {
                                m->clear[cell] = tile_c;
                                continue;
                            }
                            const size_t slot = size_t(node) * 512 + (i * 8 + j) * 8 + k;
                            const int b = g.node_child[slot];
                            m->brick[cell] = b;
                            if (b >= 0) m->brick_cell[b] = m->brick_cell[b] == -1 ? int32_t(cell) : -2;
                            m->clear[cell] = b >= 0 ? 0.0f : far_clear(half_to_float(g.node_value[slot]) * inv_h);
                        }
            }
    // Empty stored bricks: no sample may be ≤ 0 (Sampler::surface_codes, the surface-cell masks'
    // test), so neither interpolant reaches zero in them — they hold no rendered surface and the
    // walk leaves them like far cells. Their box's clearance from the samples' minimum V (offset
    // subtracted): d(x) ≥ I(x) − e − spread(x) ≥ V − e − √3/2 on the box, d(q) ≤ offset + E on
    // the surface (docs/TRACING.md "Brick map").
    const Sampler sampler(g);
    for (size_t c = 0; c < cells; ++c) {
        const int b = m->brick[c];
        if (b < 0) continue;
        const float off = sampler.brick_offset_voxels(b) - offset;
        int lo, hi, cmin, cmax;
        sampler.surface_codes(b, off, lo, hi);
        sampler.code_range(b, cmin, cmax);
        if (hi >= lo && cmax >= lo && cmin <= hi) continue;  // a sample may be ≤ 0
        const double sc = sampler.brick_scale_voxels(b);
        const double v = double(off) + sc * (sc > 0 ? cmin : cmax);
        const double bound = v * (1 - 1e-6) - 1e-6 - sampler.brick_quant_error(b) - kSqrtHalf3 - e_max;
        m->brick[c] = -2 - b;
        m->clear[c] = float(std::max(bound, 0.0));
    }
    // Distance from each cell's box to the nearest box that can hold a hit (a stored brick that is
    // not empty, or a far cell inside the solid), in cells (edt.h: exact, integer-valued).
    std::vector<uint8_t> can_hit(cells);
    for (size_t c = 0; c < cells; ++c) can_hit[c] = m->brick[c] >= 0 || (m->brick[c] == -1 && m->clear[c] < 0);
    const std::vector<double> f = squared_box_gaps(can_hit, nb);
    for (size_t c = 0; c < cells; ++c)
        if (m->brick[c] < 0 && m->clear[c] >= 0)
            m->clear[c] = std::max(m->clear[c], float(kBrickCells * std::sqrt(f[c]) * (1 - 1e-6)));
    for (int tx = 0; tx < nt; ++tx)
        for (int ty = 0; ty < nt; ++ty)
            for (int tz = 0; tz < nt; ++tz) {
                const size_t tile = (size_t(tx) * nt + ty) * nt + tz;
                if (g.tile_child[tile] >= 0) continue;
                float lo = kInf;  // the tile box is the union of its cell boxes
                for (int i = 0; i < 8 && 8 * tx + i < nb; ++i)
                    for (int j = 0; j < 8 && 8 * ty + j < nb; ++j)
                        for (int k = 0; k < 8 && 8 * tz + k < nb; ++k)
                            lo = std::min(lo, m->clear[index(8 * tx + i, 8 * ty + j, 8 * tz + k)]);
                m->tile_clear[tile] = lo < 0 ? -1.0f : lo;
            }
    // the boundary's clearance: the minimum over the boundary cells
    float best = kInf;
    for (int face = 0; face < 6 && best > 0; ++face) {
        const int axis = face / 2, side = face % 2;
        for (int i = 0; i < nb && best > 0; ++i)
            for (int j = 0; j < nb && best > 0; ++j) {
                int bc[3];
                bc[axis] = side ? nb - 1 : 0;
                bc[(axis + 1) % 3] = i;
                bc[(axis + 2) % 3] = j;
                const size_t c = index(bc[0], bc[1], bc[2]);
                best = std::min(best, m->brick[c] >= 0 ? 0.0f : std::max(m->clear[c], 0.0f));
            }
    }
    m->boundary = best;
    return m;
}

uint64_t hash_bytes(const void* data, size_t n, uint64_t h) {
    const unsigned char* p = static_cast<const unsigned char*>(data);
    auto mix = [](uint64_t x) {
        x ^= x >> 33;
        x *= 0xff51afd7ed558ccdULL;
        x ^= x >> 33;
        return x;
    };
    size_t i = 0;
    for (; i + 8 <= n; i += 8) {
        uint64_t w;
        std::memcpy(&w, p + i, 8);
        h = (h ^ mix(w)) * 0x9e3779b97f4a7c15ULL;
    }
    uint64_t tail = 0;
    std::memcpy(&tail, p + i, n - i);
    return mix((h ^ mix(tail ^ n)) * 0x9e3779b97f4a7c15ULL);
}

/// The brick map of (grid, offset, e_max), re-used while the arrays it depends on hold the same
/// bytes (turntables render one grid many times). The key hashes their contents, not their
/// addresses, so arrays edited in place get a fresh map.
std::shared_ptr<const BrickMap> cached_brick_map(const GridView& g, float offset, float e_max) {
    const size_t nt3 = size_t(g.tiles) * g.tiles * g.tiles, slots = size_t(g.n_nodes) * 512;
    uint64_t key = hash_bytes(g.tile_child, nt3 * sizeof(int32_t), 0x1234567);
    key = hash_bytes(g.tile_value, nt3 * sizeof(float), key);
    key = hash_bytes(g.node_child, slots * sizeof(int32_t), key);
    key = hash_bytes(g.node_value, slots * sizeof(uint16_t), key);
    // the bricks too: which of them are empty depends on their codes, offsets and scales
    key = hash_bytes(g.brick_data, size_t(g.n_bricks) * 729 * size_t(g.bits / 8), key);
    key = hash_bytes(g.brick_offset, size_t(g.n_bricks) * sizeof(float), key);
    key = hash_bytes(g.brick_scale, size_t(g.n_bricks) * sizeof(float), key);
    const float params[3] = {offset, e_max, float(g.voxel_size)};
    const int dims[3] = {g.resolution, g.tiles, g.bits};
    key = hash_bytes(params, sizeof(params), key);
    key = hash_bytes(dims, sizeof(dims), key);
    static std::mutex mutex;
    static uint64_t cached_key = 0;
    static std::shared_ptr<const BrickMap> cached;
    {
        std::lock_guard<std::mutex> lock(mutex);
        if (cached && cached_key == key) return cached;
    }
    auto m = build_brick_map(g, offset, e_max);
    std::lock_guard<std::mutex> lock(mutex);
    cached_key = key, cached = m;
    return m;
}

}  // namespace sdfbake
