/// @file edt.h
/// @brief Exact Euclidean distance transforms on a cubic lattice of boxes (brick maps).
///
/// @details `distance_transform_1d` is Felzenszwalb–Huttenlocher's lower envelope of parabolas;
/// `squared_box_gaps` composes it over the three axes to give, for every cell of an n³ lattice,
/// the squared distance (in cells) from the cell's box to the nearest marked box. Along an axis
/// the gap between boxes i and j is max(|i − j| − 1, 0), the distance from i to j's box dilated
/// by one cell, so the transform runs on the mask dilated by one cell. Values are integer-valued
/// doubles (exact). Used by the tracer's brick map and by the bake's far-field bounds.
#pragma once

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <cstddef>
#include <cstdint>
#include <limits>
#include <vector>

namespace sdfbake {

/// out[q] = min_p (q − p)² + f[p]. v, z: scratch of n and n + 1 entries.
inline void distance_transform_1d(const double* f, int n, double* out, int* v, double* z) {
    constexpr double inf = std::numeric_limits<double>::infinity();
    int k = 0;
    v[0] = 0;
    z[0] = -inf;
    z[1] = inf;
    for (int q = 1; q < n; ++q) {
        double s;
        for (;;) {
            const int p = v[k];
            s = ((f[q] + double(q) * q) - (f[p] + double(p) * p)) / (2.0 * (q - p));
            if (s > z[k] || k == 0) break;
            --k;
        }
        if (s <= z[k]) {  // k == 0 and the new parabola is lower everywhere
            v[0] = q;
            z[1] = inf;
            continue;
        }
        ++k;
        v[k] = q;
        z[k] = s;
        z[k + 1] = inf;
    }
    k = 0;
    for (int q = 0; q < n; ++q) {
        while (z[k + 1] < q) ++k;
        const double dq = q - v[k];
        out[q] = dq * dq + f[v[k]];
    }
}

/// Squared gap (cells) from each cell box of an n³ lattice ([x][y][z], z fastest) to the nearest
/// box with mask != 0; `big` (> 3 (n + 2)²) where no cell is marked.
inline std::vector<double> squared_box_gaps(const std::vector<uint8_t>& mask, int n) {
    const double big = 3.0 * (n + 2) * (n + 2);
    const size_t cells = size_t(n) * n * n;
    auto index = [n](int x, int y, int z) { return (size_t(x) * n + y) * n + z; };
    std::vector<double> f(cells, big);
    for (int x = 0; x < n; ++x)
        for (int y = 0; y < n; ++y)
            for (int z = 0; z < n; ++z) {
                if (!mask[index(x, y, z)]) continue;
                for (int i = std::max(x - 1, 0); i <= std::min(x + 1, n - 1); ++i)
                    for (int j = std::max(y - 1, 0); j <= std::min(y + 1, n - 1); ++j)
                        for (int k = std::max(z - 1, 0); k <= std::min(z + 1, n - 1); ++k) f[index(i, j, k)] = 0;
            }
    const size_t stride[3] = {size_t(n) * n, size_t(n), 1};
    for (int axis = 2; axis >= 0; --axis) {  // lines are independent: the same result on any threads
        const int u = (axis + 1) % 3, w = (axis + 2) % 3;
        tbb::parallel_for(tbb::blocked_range<int>(0, n), [&](const tbb::blocked_range<int>& r) {
            std::vector<double> line(n), out(n), zz(n + 1);
            std::vector<int> v(n);
            for (int a = r.begin(); a < r.end(); ++a)
                for (int b = 0; b < n; ++b) {
                    const size_t base = a * stride[u] + b * stride[w];
                    bool any = false;
                    for (int q = 0; q < n; ++q) any |= (line[q] = f[base + q * stride[axis]]) < big;
                    if (!any) continue;  // nothing to spread along this line
                    distance_transform_1d(line.data(), n, out.data(), v.data(), zz.data());
                    for (int q = 0; q < n; ++q) f[base + q * stride[axis]] = out[q];
                }
        });
    }
    return f;
}

}  // namespace sdfbake
