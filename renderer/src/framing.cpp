/// @file framing.cpp
/// @brief surface_column_extremes (framing.h): one pass over the stored bricks, then three
///        passes of per-column extremes on dense (N + 1)² tables.
#include "sdfbake/framing.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <limits>

namespace sdfbake {

namespace {

/// Per-column lowest and highest coordinate along one axis, over a dense (N + 1)² table of
/// columns (lattice coordinates run 0 … N).
struct ColumnExtremes {
    int side;
    std::vector<int32_t> lo, hi;
    explicit ColumnExtremes(int n)
        : side(n + 1), lo(size_t(n + 1) * (n + 1), std::numeric_limits<int32_t>::max()),
          hi(size_t(n + 1) * (n + 1), std::numeric_limits<int32_t>::min()) {}
    void add(int u, int v, int w) {
        const size_t c = size_t(u) * side + v;
        lo[c] = std::min(lo[c], w);
        hi[c] = std::max(hi[c], w);
    }
};

/// The survivors of one pass as points, axis `along` taking the extremes of the other two
/// (u, v) = the remaining axes in increasing order.
void emit(const ColumnExtremes& e, int along, std::vector<std::array<int32_t, 3>>& out) {
    out.clear();
    const int u_axis = along == 0 ? 1 : 0, v_axis = along == 2 ? 1 : 2;
    for (int u = 0; u < e.side; ++u)
        for (int v = 0; v < e.side; ++v) {
            const size_t c = size_t(u) * e.side + v;
            if (e.lo[c] > e.hi[c]) continue;
            for (int32_t w : {e.lo[c], e.hi[c]}) {
                std::array<int32_t, 3> p;
                p[u_axis] = u, p[v_axis] = v, p[along] = w;
                out.push_back(p);
                if (e.lo[c] == e.hi[c]) break;
            }
        }
}

template <class Code>
void scan_bricks(const GridView& g, double lo, double hi, ColumnExtremes& z_columns) {
    const Code* data = static_cast<const Code*>(g.brick_data);
    const int t = g.tiles;
    for (int tx = 0; tx < t; ++tx)
        for (int ty = 0; ty < t; ++ty)
            for (int tz = 0; tz < t; ++tz) {
                const int node = g.tile_child[(size_t(tx) * t + ty) * t + tz];
                if (node < 0) continue;
                for (int l = 0; l < 512; ++l) {
                    const int b = g.node_child[size_t(node) * 512 + l];
                    if (b < 0) continue;
                    const double off = g.brick_offset[b], sc = g.brick_scale[b];
                    if (!(sc > 0)) continue;
                    // codes in [first, last] dequantize into [lo, hi] (codes_in_range)
                    const double first = std::ceil((lo - off) / sc), last = std::floor((hi - off) / sc);
                    const double code_max = double(std::numeric_limits<Code>::max());
                    if (last < 0 || first > code_max) continue;
                    const int c0 = int(std::max(first, 0.0)), c1 = int(std::min(last, code_max));
                    const int x0 = (tx * 8 + (l >> 6)) * 8, y0 = (ty * 8 + ((l >> 3) & 7)) * 8, z0 = (tz * 8 + (l & 7)) * 8;
                    const Code* q = data + size_t(b) * 729;
                    for (int i = 0; i < 9; ++i)
                        for (int j = 0; j < 9; ++j)
                            for (int k = 0; k < 9; ++k) {
                                const int c = q[(i * 9 + j) * 9 + k];
                                if (c >= c0 && c <= c1) z_columns.add(x0 + i, y0 + j, z0 + k);
                            }
                }
            }
}

}  // namespace

std::vector<int32_t> surface_column_extremes(const GridView& g, double lo, double hi) {
    const int n = g.resolution;
    ColumnExtremes z_columns(n);
    if (g.bits == 8)
        scan_bricks<uint8_t>(g, lo, hi, z_columns);
    else
        scan_bricks<uint16_t>(g, lo, hi, z_columns);
    std::vector<std::array<int32_t, 3>> pts;
    emit(z_columns, 2, pts);
    for (int along : {0, 1}) {
        ColumnExtremes e(n);
        const int u_axis = along == 0 ? 1 : 0, v_axis = along == 2 ? 1 : 2;
        for (const auto& p : pts) e.add(p[u_axis], p[v_axis], p[along]);
        emit(e, along, pts);
    }
    std::sort(pts.begin(), pts.end());
    std::vector<int32_t> out;
    out.reserve(3 * pts.size());
    for (const auto& p : pts) out.insert(out.end(), p.begin(), p.end());
    return out;
}

}  // namespace sdfbake
