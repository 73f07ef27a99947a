/// @file framing.cpp
/// @brief surface_column_extremes (framing.h): the z extremes per tile column on a small dense
///        table while the stored bricks are scanned, then sorted passes along z, x and y over
///        what is left. Memory follows the points, not the resolution.
#include "sdfbake/framing.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <limits>

namespace sdfbake {

namespace {

using Point = std::array<int32_t, 3>;
constexpr int kTileLattice = 8 * kTileBricks;  // lattice points a tile spans along an axis, less one
constexpr int kSide = kTileLattice + 1;        // with the far face (the bricks' apron)

/// Scans every stored brick of scale > 0 tile column by tile column (tx, ty), keeping for each
/// lattice column (x, y) of the tile column the lowest and highest z of a sample whose code is
/// in [first, last] (its value in [lo, hi]); appends those points. A lattice column on a tile
/// column's far face is kept by both tile columns (the z pass below merges them).
template <class Code>
void tile_column_extremes(const GridView& g, double lo, double hi, std::vector<Point>& out) {
    const Code* data = static_cast<const Code*>(g.brick_data);
    const int t = g.tiles;
    std::vector<int32_t> zlo(kSide * kSide), zhi(kSide * kSide);
    for (int tx = 0; tx < t; ++tx)
        for (int ty = 0; ty < t; ++ty) {
            bool any = false;
            for (int tz = 0; tz < t; ++tz) {
                const int node = g.tile_child[(size_t(tx) * t + ty) * t + tz];
                if (node < 0) continue;
                for (int l = 0; l < 512; ++l) {
                    const int b = g.node_child[size_t(node) * 512 + l];
                    if (b < 0) continue;
                    const double off = g.brick_offset[b], sc = g.brick_scale[b];
                    if (!(sc > 0)) continue;
                    // codes in [first, last] dequantize into [lo, hi] (grid.py codes_in_range)
                    const double first = std::ceil((lo - off) / sc), last = std::floor((hi - off) / sc);
                    const double code_max = double(std::numeric_limits<Code>::max());
                    if (!(last >= 0 && first <= code_max)) continue;
                    const int c0 = int(std::max(first, 0.0)), c1 = int(std::min(last, code_max));
                    if (!any) {  // the tile column's first brick with such codes: fresh tables
                        std::fill(zlo.begin(), zlo.end(), std::numeric_limits<int32_t>::max());
                        std::fill(zhi.begin(), zhi.end(), std::numeric_limits<int32_t>::min());
                        any = true;
                    }
                    const int x0 = 8 * (l >> 6), y0 = 8 * ((l >> 3) & 7);
                    const int z0 = tz * kTileLattice + 8 * (l & 7);
                    const Code* q = data + size_t(b) * 729;
                    const unsigned width = unsigned(c1 - c0);
                    auto in = [&](Code code) { return unsigned(int(code) - c0) <= width; };
                    for (int i = 0; i < 9; ++i)
                        for (int j = 0; j < 9; ++j) {
                            const Code* row = q + (i * 9 + j) * 9;
                            int k = 0;
                            while (k < 9 && !in(row[k])) ++k;
                            if (k == 9) continue;
                            int m = 8;
                            while (!in(row[m])) --m;
                            const size_t c = size_t(x0 + i) * kSide + (y0 + j);
                            zlo[c] = std::min(zlo[c], z0 + k);
                            zhi[c] = std::max(zhi[c], z0 + m);
                        }
                }
            }
            if (!any) continue;
            for (int i = 0; i < kSide; ++i)
                for (int j = 0; j < kSide; ++j) {
                    const size_t c = size_t(i) * kSide + j;
                    if (zlo[c] > zhi[c]) continue;
                    const int32_t x = tx * kTileLattice + i, y = ty * kTileLattice + j;
                    out.push_back({x, y, zlo[c]});
                    if (zhi[c] != zlo[c]) out.push_back({x, y, zhi[c]});
                }
        }
}

/// Keeps, of each column along `along` (the points sharing the other two coordinates), its
/// lowest and highest point: one sort of 64-bit keys (21 bits a coordinate, the column's
/// coordinates first).
void column_pass(std::vector<Point>& pts, int along) {
    const int u = along == 0 ? 1 : 0, v = along == 2 ? 1 : 2;
    std::vector<uint64_t> keys(pts.size());
    for (size_t i = 0; i < pts.size(); ++i)
        keys[i] = (uint64_t(pts[i][u]) << 42) | (uint64_t(pts[i][v]) << 21) | uint64_t(pts[i][along]);
    std::sort(keys.begin(), keys.end());
    keys.erase(std::unique(keys.begin(), keys.end()), keys.end());
    pts.clear();
    constexpr uint64_t kMask = (uint64_t(1) << 21) - 1;
    for (size_t i = 0; i < keys.size(); ++i) {
        const uint64_t column = keys[i] >> 21;
        const bool first = i == 0 || (keys[i - 1] >> 21) != column;
        const bool last = i + 1 == keys.size() || (keys[i + 1] >> 21) != column;
        if (!first && !last) continue;
        Point p;
        p[u] = int32_t(keys[i] >> 42), p[v] = int32_t((keys[i] >> 21) & kMask), p[along] = int32_t(keys[i] & kMask);
        pts.push_back(p);
    }
}

}  // namespace

std::vector<int32_t> surface_column_extremes(const GridView& g, double lo, double hi) {
    std::vector<Point> pts;
    if (g.bits == 8)
        tile_column_extremes<uint8_t>(g, lo, hi, pts);
    else
        tile_column_extremes<uint16_t>(g, lo, hi, pts);
    for (int along : {2, 0, 1}) column_pass(pts, along);
    std::sort(pts.begin(), pts.end());
    std::vector<int32_t> out;
    out.reserve(3 * pts.size());
    for (const Point& p : pts) out.insert(out.end(), p.begin(), p.end());
    return out;
}

}  // namespace sdfbake
