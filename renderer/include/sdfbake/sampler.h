/// @file sampler.h
/// @brief Point queries on a GridView: region lookup (tile → node → brick), on-the-fly
///        dequantization, trilinear / tetrahedral (Kuhn 6-tet) interpolation and gradients.
///
/// Everything here works in **voxel units**: voxel position (i, j, k) is sample (i, j, k), i.e.
/// world = origin + voxel_size * voxel; distances are world distances / voxel_size. The domain
/// is the box [0, N]^3. Corner arrays are indexed c[(x << 2) | (y << 1) | z], x, y, z ∈ {0, 1}.
#pragma once

#include <algorithm>
#include <array>
#include <cmath>
#include <limits>
#include <cstdint>
#include <cstdlib>
#include <cstring>

#if defined(__SSE2__)
#include <emmintrin.h>
#include <xmmintrin.h>
#endif

#include "sdfbake/grid.h"

namespace sdfbake {

enum class Interpolation { Trilinear = 0, Tetrahedral = 1 };

/// What holds a point: far tile, far brick (one conservative value each) or a stored brick.
enum class RegionKind : int { FarTile = 1, FarBrick = 2, Brick = 3 };

struct Region {
    RegionKind kind;
    int brick;           ///< stored brick index, −1 for far regions
    float value;         ///< far regions: signed conservative bound, voxel units; bricks: 0
    float lo[3], hi[3];  ///< the region's box, voxel units (a far region's bound holds on it)
    int cell_base[3];    ///< bricks: voxel coordinates of the brick's sample (0, 0, 0)
};

/// Trilinear interpolation of corners c at local (x, y, z) ∈ [0, 1]^3.
inline float trilinear(const float c[8], float x, float y, float z) {
    const float c00 = c[0] + (c[4] - c[0]) * x, c01 = c[1] + (c[5] - c[1]) * x;
    const float c10 = c[2] + (c[6] - c[2]) * x, c11 = c[3] + (c[7] - c[3]) * x;
    const float c0 = c00 + (c10 - c00) * y, c1 = c01 + (c11 - c01) * y;
    return c0 + (c1 - c0) * z;
}

/// Analytic gradient of the trilinear interpolant (per voxel): along each axis the bilinear
/// blend, over the other two coordinates, of the cell's four edge differences on that axis.
inline void trilinear_gradient(const float c[8], float x, float y, float z, float g[3]) {
    auto bilerp = [](float e00, float e01, float e10, float e11, float u, float v) {
        const float a = e00 + (e10 - e00) * u, b = e01 + (e11 - e01) * u;
        return a + (b - a) * v;
    };
    g[0] = bilerp(c[4] - c[0], c[5] - c[1], c[6] - c[2], c[7] - c[3], y, z);  // x-edges over (y, z)
    g[1] = bilerp(c[2] - c[0], c[3] - c[1], c[6] - c[4], c[7] - c[5], x, z);  // y-edges over (x, z)
    g[2] = bilerp(c[1] - c[0], c[3] - c[2], c[5] - c[4], c[7] - c[6], x, y);  // z-edges over (x, y)
}

/// Kuhn split: the tetrahedron of (x, y, z) is chosen by the order of the coordinates. Its
/// vertices are 000 → +e_a → +e_a+e_b → 111 where a, b, c sort the axes by decreasing coordinate.
inline void kuhn_order(float x, float y, float z, int axis[3]) {
    const float f[3] = {x, y, z};
    axis[0] = 0, axis[1] = 1, axis[2] = 2;
    if (f[axis[0]] < f[axis[1]]) std::swap(axis[0], axis[1]);
    if (f[axis[1]] < f[axis[2]]) std::swap(axis[1], axis[2]);
    if (f[axis[0]] < f[axis[1]]) std::swap(axis[0], axis[1]);
}

/// Tetrahedral (Kuhn 6-tet) interpolation; writes the (piecewise constant) gradient if g.
inline float tetrahedral(const float c[8], float x, float y, float z, float* g = nullptr) {
    int ax[3];
    kuhn_order(x, y, z, ax);
    const float f[3] = {x, y, z};
    const int bit[3] = {4, 2, 1};
    const int v1 = bit[ax[0]], v2 = v1 | bit[ax[1]];
    const float a = f[ax[0]], b = f[ax[1]], cc = f[ax[2]];
    if (g) {
        g[ax[0]] = c[v1] - c[0];
        g[ax[1]] = c[v2] - c[v1];
        g[ax[2]] = c[7] - c[v2];
    }
    return (1 - a) * c[0] + (a - b) * c[v1] + (b - cc) * c[v2] + cc * c[7];
}

/// Bound on Σ w_i |p − c_i| for both interpolants (Jensen: ≤ sqrt(Σ w_i |p − c_i|²), which is
/// Σ_axes u(1 − u) for trilinear weights and for Kuhn barycentric weights alike). Used for the
/// 1-Lipschitz error bound |interpolant(p) − d(p)| ≤ spread(p) + quantization error.
inline float corner_spread(float x, float y, float z) {
    return std::sqrt(x * (1 - x) + y * (1 - y) + z * (1 - z));
}

class Sampler {
public:
    explicit Sampler(const GridView& g)
        : g_(g), n_(g.resolution), t_(g.tiles), inv_h_(float(1.0 / g.voxel_size)) {
        max_quant_error_ = 0;
        for (int b = 0; b < g.n_bricks; ++b)
            max_quant_error_ = std::max(max_quant_error_, brick_quant_error(b));
    }

    int resolution() const { return n_; }
    float inv_voxel_size() const { return inv_h_; }
    /// Max over bricks of the rounding error of one sample, voxel units.
    float max_quant_error() const { return max_quant_error_; }
    /// Rounding error bound of one sample of brick b (half a quantization step), voxel units.
    float brick_quant_error(int b) const {
        return 0.5f * std::fabs(g_.brick_scale[b]) * inv_h_ * 1.0001f + 1e-6f;
    }

    /// Region holding voxel point p (clamped into the domain [0, N]^3).
    Region locate(const float p[3]) const {
        int cell[3];
        for (int a = 0; a < 3; ++a) {
            // clamp in float first: int(floor(x)) is undefined for NaN and out-of-range x
            const float x = std::floor(p[a]);
            cell[a] = x >= 0.0f ? (x < float(n_ - 1) ? int(x) : n_ - 1) : 0;
        }
        return locate_cell(cell);
    }

    /// Region holding cell (ix, iy, iz), each in [0, N).
    Region locate_cell(const int cell[3]) const {
        Region r;
        const int bx = cell[0] >> 3, by = cell[1] >> 3, bz = cell[2] >> 3;
        const int tx = bx >> 3, ty = by >> 3, tz = bz >> 3;
        const int64_t tile = (int64_t(tx) * t_ + ty) * t_ + tz;
        const int node = g_.tile_child[tile];
        if (node < 0) {
            r.kind = RegionKind::FarTile;
            r.brick = -1;
            r.value = g_.tile_value[tile] * inv_h_;
            const int tc[3] = {tx, ty, tz};
            for (int a = 0; a < 3; ++a) {
                r.lo[a] = float(tc[a] * 64);
                r.hi[a] = float(std::min(tc[a] * 64 + 64, n_));
            }
            return r;
        }
        const int64_t slot = int64_t(node) * 512 + ((bx & 7) * 8 + (by & 7)) * 8 + (bz & 7);
        const int brick = g_.node_child[slot];
        const int bc[3] = {bx, by, bz};
        for (int a = 0; a < 3; ++a) {
            r.lo[a] = float(bc[a] * 8);
            r.hi[a] = float(bc[a] * 8 + 8);
            r.cell_base[a] = bc[a] * 8;
        }
        r.brick = brick;
        if (brick < 0) {
            r.kind = RegionKind::FarBrick;
            r.value = half_to_float(g_.node_value[slot]) * inv_h_;
        } else {
            r.kind = RegionKind::Brick;
            r.value = 0;
        }
        return r;
    }

    /// Dequantization of brick b, voxel units: sample = offset + scale · code.
    float brick_offset_voxels(int b) const { return g_.brick_offset[b] * inv_h_; }
    float brick_scale_voxels(int b) const { return g_.brick_scale[b] * inv_h_; }

    /// Dequantized corner samples (voxel units) of cell (lx, ly, lz) ∈ [0, 8)^3 of brick b.
    void corners(int b, int lx, int ly, int lz, float c[8]) const {
        corners_affine(b, lx, ly, lz, brick_offset_voxels(b), brick_scale_voxels(b), c);
    }

    /// Corner codes of cell (lx, ly, lz) of brick b mapped by off + sc · code (the caller caches
    /// the brick's off / sc, e.g. with the render offset already subtracted).
    void corners_affine(int b, int lx, int ly, int lz, float off, float sc, float c[8]) const {
#if defined(__SSE2__)
        __m128 lo, hi;
        corners_affine(b, lx, ly, lz, off, sc, lo, hi);
        _mm_storeu_ps(c, lo);
        _mm_storeu_ps(c + 4, hi);
#else
        const int64_t base = int64_t(b) * 729 + ((lx * 9 + ly) * 9 + lz);  // the brick's part apart: it waits on b
        static constexpr int kOff[8] = {0, 1, 9, 10, 81, 82, 90, 91};
        if (g_.bits == 8) {
            const uint8_t* q = static_cast<const uint8_t*>(g_.brick_data) + base;
            for (int i = 0; i < 8; ++i) c[i] = off + sc * float(q[kOff[i]]);
        } else {
            const uint16_t* q = static_cast<const uint16_t*>(g_.brick_data) + base;
            for (int i = 0; i < 8; ++i) c[i] = off + sc * float(q[kOff[i]]);
        }
#endif
    }

#if defined(__SSE2__)
    /// The same in two registers: lo the x = 0 corners, hi the x = 1 corners, lanes (y, z) = 00,
    /// 01, 10, 11 (c[0..3] and c[4..7]). The four x-pairs of codes are adjacent in memory: one
    /// 16- or 32-bit load each, widened to 2 × 4 lanes (exact integers, one multiply and one add
    /// each, as in the scalar form).
    __attribute__((always_inline)) void corners_affine(int b, int lx, int ly, int lz, float off, float sc, __m128& lo, __m128& hi) const {
        const int64_t base = int64_t(b) * 729 + ((lx * 9 + ly) * 9 + lz);  // the brick's part apart: it waits on b
        static constexpr int kPair[4] = {0, 9, 81, 90};
        const __m128i zero = _mm_setzero_si128();
        __m128i w32;  // codes as 8 uint16 lanes: c0 … c7
        if (g_.bits == 8) {
            const uint8_t* q = static_cast<const uint8_t*>(g_.brick_data) + base;
            uint16_t pair[4];
            for (int i = 0; i < 4; ++i) std::memcpy(&pair[i], q + kPair[i], 2);
            uint64_t word;
            std::memcpy(&word, pair, 8);
            w32 = _mm_unpacklo_epi8(_mm_cvtsi64_si128(int64_t(word)), zero);
        } else {
            const uint16_t* q = static_cast<const uint16_t*>(g_.brick_data) + base;
            uint32_t pair[4];
            for (int i = 0; i < 4; ++i) std::memcpy(&pair[i], q + kPair[i], 4);
            w32 = _mm_loadu_si128(reinterpret_cast<const __m128i*>(pair));
        }
        const __m128 vsc = _mm_set1_ps(sc), voff = _mm_set1_ps(off);
        lo = _mm_add_ps(voff, _mm_mul_ps(vsc, _mm_cvtepi32_ps(_mm_unpacklo_epi16(w32, zero))));
        hi = _mm_add_ps(voff, _mm_mul_ps(vsc, _mm_cvtepi32_ps(_mm_unpackhi_epi16(w32, zero))));
    }
#endif

    /// Lipschitz constant of brick b's interpolant over the whole closed brick box, voxel units:
    /// each partial derivative ∂I/∂x_a of either interpolant (trilinear: a convex blend of the
    /// cell's four a-edge differences; Kuhn: one a-edge difference) is bounded by M_a, the
    /// largest |difference| of two a-neighbour samples in the brick, so |∇I| ≤ sqrt(Σ M_a²)
    /// everywhere in the brick and I is continuous there. Computed from the codes (exact
    /// integers), times |scale|, rounded up for float evaluation. A pure function of the
    /// brick's bytes and scale (~1 µs).
    float brick_gradient_bound(int b) const {
        int m[3] = {0, 0, 0};
        if (g_.bits == 8)
            code_edge_max(static_cast<const uint8_t*>(g_.brick_data) + int64_t(b) * 729, m);
        else
            code_edge_max(static_cast<const uint16_t*>(g_.brick_data) + int64_t(b) * 729, m);
        const double l = std::fabs(double(g_.brick_scale[b])) * double(inv_h_) *
                         std::sqrt(double(m[0]) * m[0] + double(m[1]) * m[1] + double(m[2]) * m[2]);
        return float(l * (1 + 1e-5) + 1e-6);
    }

    /// The field as stored, voxel units: interpolated in bricks, the conservative value in far
    /// regions, the distance to the domain box outside it (the surface is inside the box).
    float value(const float p[3], Interpolation interp) const {
        if (!(std::isfinite(p[0]) && std::isfinite(p[1]) && std::isfinite(p[2])))
            return std::numeric_limits<float>::quiet_NaN();
        float out = 0;
        for (int a = 0; a < 3; ++a) {
            const float e = std::max(-p[a], p[a] - float(n_));
            if (e > 0) out += e * e;
        }
        if (out > 0) return std::sqrt(out);
        const Region r = locate(p);
        if (r.kind != RegionKind::Brick) return r.value;
        int l[3];
        float f[3];
        local(r, p, l, f);
        float c[8];
        corners(r.brick, l[0], l[1], l[2], c);
        return interp == Interpolation::Trilinear ? trilinear(c, f[0], f[1], f[2])
                                                  : tetrahedral(c, f[0], f[1], f[2]);
    }

    /// value() of four independent points, v[k] = value(p[k], interp) bit for bit. The points
    /// inside the domain box (the common case: ambient-occlusion samples beside a hit) are
    /// looked up side by side, each level of the tile → node → brick chain for all four before
    /// the next, so the four chains' loads overlap instead of following one another; the others
    /// go through value().
    void value4(const float p[4][3], Interpolation interp, float v[4]) const {
#if defined(__SSE2__)
        if (interp == Interpolation::Trilinear && trilinear4_stored(p, v)) return;
#endif
        bool inside[4];
        int cell[4][3];
        int64_t tile[4];
        for (int k = 0; k < 4; ++k) {
            // p in [0, N]^3 (false for NaN): value()'s box distance is 0 and locate's clamp
            // reduces to the upper bound
            inside[k] = p[k][0] >= 0.0f && p[k][0] <= float(n_) && p[k][1] >= 0.0f && p[k][1] <= float(n_) &&
                        p[k][2] >= 0.0f && p[k][2] <= float(n_);
            for (int a = 0; a < 3; ++a) {
                const float x = std::floor(p[k][a]);
                cell[k][a] = inside[k] ? std::min(int(x), n_ - 1) : 0;
            }
            tile[k] = (int64_t(cell[k][0] >> 6) * t_ + (cell[k][1] >> 6)) * t_ + (cell[k][2] >> 6);
        }
        int node[4];
        for (int k = 0; k < 4; ++k) node[k] = g_.tile_child[tile[k]];
        int64_t slot[4];
        int brick[4];
        for (int k = 0; k < 4; ++k) {
            const int bx = cell[k][0] >> 3, by = cell[k][1] >> 3, bz = cell[k][2] >> 3;
            slot[k] = int64_t(node[k]) * 512 + ((bx & 7) * 8 + (by & 7)) * 8 + (bz & 7);
            brick[k] = node[k] >= 0 ? g_.node_child[slot[k]] : -1;
        }
        // point k's cell (l, in [0, 8)) and fraction in its brick, as local() computes them
        auto in_brick = [&](int k, int l[3], float f[3]) {
            for (int a = 0; a < 3; ++a) {
                const float x = std::min(std::max(p[k][a] - float((cell[k][a] >> 3) * 8), 0.0f), 8.0f);
                l[a] = std::min(int(x), 7);
                f[a] = x - float(l[a]);
            }
        };
        for (int k = 0; k < 4; ++k) {
            if (!inside[k]) {
                v[k] = value(p[k], interp);
            } else if (node[k] < 0) {
                v[k] = g_.tile_value[tile[k]] * inv_h_;
            } else if (brick[k] < 0) {
                v[k] = half_to_float(g_.node_value[slot[k]]) * inv_h_;
            } else {
                int l[3];
                float f[3];
                in_brick(k, l, f);
                float c[8];
                corners(brick[k], l[0], l[1], l[2], c);
                v[k] = interp == Interpolation::Trilinear ? trilinear(c, f[0], f[1], f[2])
                                                          : tetrahedral(c, f[0], f[1], f[2]);
            }
        }
    }

#if defined(__SSE2__)
    /// value4's common case: trilinear, all four points in the domain box and in stored bricks.
    /// Their cells and in-brick fractions are computed in the four lanes (the scalar form's
    /// operations: floor is truncation for x ≥ 0, the clamps in float are exact on integers
    /// below 2^24), the tile → node → brick lookups and the corner loads one point at a time,
    /// then the blends in the lanes — value() bit for bit. False (v untouched) otherwise.
    bool trilinear4_stored(const float p[4][3], float v[4]) const {
        const __m128 x = _mm_setr_ps(p[0][0], p[1][0], p[2][0], p[3][0]);
        const __m128 y = _mm_setr_ps(p[0][1], p[1][1], p[2][1], p[3][1]);
        const __m128 z = _mm_setr_ps(p[0][2], p[1][2], p[2][2], p[3][2]);
        const __m128 zero = _mm_setzero_ps(), n = _mm_set1_ps(float(n_));
        // in [0, N]^3 (ordered compares: false for NaN)
        const __m128 in = _mm_and_ps(_mm_and_ps(_mm_and_ps(_mm_cmpge_ps(x, zero), _mm_cmple_ps(x, n)),
                                                _mm_and_ps(_mm_cmpge_ps(y, zero), _mm_cmple_ps(y, n))),
                                     _mm_and_ps(_mm_cmpge_ps(z, zero), _mm_cmple_ps(z, n)));
        if (_mm_movemask_ps(in) != 15) return false;
        const __m128 top = _mm_set1_ps(float(n_ - 1));
        auto cell_of = [&](__m128 c) { return _mm_cvttps_epi32(_mm_min_ps(_mm_cvtepi32_ps(_mm_cvttps_epi32(c)), top)); };
        const __m128i cx = cell_of(x), cy = cell_of(y), cz = cell_of(z);
        alignas(16) int32_t ix[4], iy[4], iz[4];
        _mm_store_si128(reinterpret_cast<__m128i*>(ix), cx);
        _mm_store_si128(reinterpret_cast<__m128i*>(iy), cy);
        _mm_store_si128(reinterpret_cast<__m128i*>(iz), cz);
        int node[4], brick[4];
        for (int k = 0; k < 4; ++k) node[k] = g_.tile_child[(int64_t(ix[k] >> 6) * t_ + (iy[k] >> 6)) * t_ + (iz[k] >> 6)];
        for (int k = 0; k < 4; ++k) {
            if (node[k] < 0) return false;
            brick[k] = g_.node_child[int64_t(node[k]) * 512 + (((ix[k] >> 3) & 7) * 8 + ((iy[k] >> 3) & 7)) * 8 + ((iz[k] >> 3) & 7)];
            if (brick[k] < 0) return false;
        }
        // in_brick in the lanes: the point less its brick's corner, clamped to [0, 8]; its cell
        // min(trunc, 7) and the fraction left
        const __m128 eight = _mm_set1_ps(8.0f), seven = _mm_set1_ps(7.0f);
        auto local = [&](__m128 c, __m128i cell, __m128& frac) {
            const __m128 base = _mm_cvtepi32_ps(_mm_slli_epi32(_mm_srli_epi32(cell, 3), 3));
            const __m128 u = _mm_min_ps(_mm_max_ps(_mm_sub_ps(c, base), zero), eight);
            const __m128 l = _mm_min_ps(_mm_cvtepi32_ps(_mm_cvttps_epi32(u)), seven);
            frac = _mm_sub_ps(u, l);
            return _mm_cvttps_epi32(l);
        };
        __m128 fx, fy, fz;
        alignas(16) int32_t lx[4], ly[4], lz[4];
        _mm_store_si128(reinterpret_cast<__m128i*>(lx), local(x, cx, fx));
        _mm_store_si128(reinterpret_cast<__m128i*>(ly), local(y, cy, fy));
        _mm_store_si128(reinterpret_cast<__m128i*>(lz), local(z, cz, fz));
        __m128 lo[4], hi[4];
        for (int k = 0; k < 4; ++k)
            corners_affine(brick[k], lx[k], ly[k], lz[k], brick_offset_voxels(brick[k]), brick_scale_voxels(brick[k]),
                           lo[k], hi[k]);
        _MM_TRANSPOSE4_PS(lo[0], lo[1], lo[2], lo[3]);  // lo[i]: corner i of the four points
        _MM_TRANSPOSE4_PS(hi[0], hi[1], hi[2], hi[3]);  // hi[i]: corner 4 + i
        auto lerp = [](__m128 a, __m128 b, __m128 t) { return _mm_add_ps(a, _mm_mul_ps(_mm_sub_ps(b, a), t)); };
        const __m128 c00 = lerp(lo[0], hi[0], fx), c01 = lerp(lo[1], hi[1], fx);
        const __m128 c10 = lerp(lo[2], hi[2], fx), c11 = lerp(lo[3], hi[3], fx);
        _mm_storeu_ps(v, lerp(lerp(c00, c10, fy), lerp(c01, c11, fy), fz));
        return true;
    }
#endif

    /// Cell (l, in [0, 8)) and fraction (f, in [0, 1]) of voxel point p inside brick region r.
    static void local(const Region& r, const float p[3], int l[3], float f[3]) {
        for (int a = 0; a < 3; ++a) {
            const float x = std::min(std::max(p[a] - float(r.cell_base[a]), 0.0f), 8.0f);
            l[a] = std::min(int(x), 7);
            f[a] = x - float(l[a]);
        }
    }

private:
    /// Largest |q[i] − q[j]| over sample pairs of a 9³ brick that are neighbours along x, y, z.
    /// Straight loops over the 729 codes (x pairs: i, i + 81; y pairs: i, i + 9 inside a plane;
    /// z pairs: i, i + 1 inside a row, the pairs across rows masked out), so they vectorize.
    template <class Q>
    static void code_edge_max(const Q* q, int m[3]) {
        static const auto z_keep = [] {  // all-ones where (i, i + 1) is a z pair
            std::array<Q, 728> k{};
            for (int i = 0; i < 728; ++i) k[i] = i % 9 != 8 ? Q(~Q(0)) : Q(0);
            return k;
        }();
        auto absdiff = [](Q a, Q b) { return Q(a > b ? a - b : b - a); };
        Q mx = 0, my = 0, mz = 0;
        for (int i = 0; i < 648; ++i) mx = std::max(mx, absdiff(q[i], q[i + 81]));
        for (int x = 0; x < 9; ++x) {
            const Q* p = q + x * 81;
            for (int i = 0; i < 72; ++i) my = std::max(my, absdiff(p[i], p[i + 9]));
        }
        for (int i = 0; i < 728; ++i) mz = std::max(mz, Q(absdiff(q[i], q[i + 1]) & z_keep[i]));
        m[0] = mx, m[1] = my, m[2] = mz;
    }

public:
    /// Cells of brick b (word lx, bit (ly << 3) | lz) with a corner sample whose value
    /// off + scale · code (voxel units, off: the brick offset minus the render offset) may be
    /// ≤ 0: a superset (codes within float rounding of the threshold count as ≤ 0) of the
    /// cells whose interpolant can reach zero, since either interpolant stays within its
    /// corners' range on a cell.
    void surface_cells(int b, float off, uint64_t mask[8]) const {
        int lo, hi;
        surface_codes(b, off, lo, hi);
        if (hi < lo) {  // no sample can be ≤ 0: no cell may hold the surface
            for (int i = 0; i < 8; ++i) mask[i] = 0;
            return;
        }
        if (g_.bits == 8)
            cell_mask(static_cast<const uint8_t*>(g_.brick_data) + int64_t(b) * 729, uint8_t(lo), uint8_t(hi), mask);
        else
            cell_mask(static_cast<const uint16_t*>(g_.brick_data) + int64_t(b) * 729, uint16_t(lo), uint16_t(hi), mask);
    }

    /// The codes [lo, hi] of brick b whose value off + scale · code (voxel units) may be ≤ 0,
    /// with float rounding of the threshold counted as ≤ 0 (hi < lo: none).
    void surface_codes(int b, float off, int& lo, int& hi) const {
        const double sc = double(brick_scale_voxels(b));
        const double qmax = g_.bits == 8 ? 255.0 : 65535.0;
        lo = 0, hi = -1;
        if (sc == 0) {
            if (off <= 0) hi = int(qmax);
            return;
        }
        // float evaluation error of off + sc · code, in codes, plus one for the floor
        const double slack = (std::fabs(double(off)) + std::fabs(sc) * qmax) * 3e-7 / std::fabs(sc) + 1;
        const double x = -double(off) / sc;  // the real threshold, in codes
        if (sc > 0) hi = int(std::min(std::max(std::floor(x + slack), -1.0), qmax));
        else lo = int(std::min(std::max(std::ceil(x - slack), 0.0), qmax + 1)), hi = int(qmax);
        if (lo > int(qmax)) hi = -1;
    }

    /// Smallest and largest code of brick b's samples.
    void code_range(int b, int& lo, int& hi) const {
        if (g_.bits == 8) {
            const uint8_t* q = static_cast<const uint8_t*>(g_.brick_data) + int64_t(b) * 729;
            uint8_t a = 255, z = 0;
            for (int i = 0; i < 729; ++i) a = std::min(a, q[i]), z = std::max(z, q[i]);
            lo = a, hi = z;
        } else {
            const uint16_t* q = static_cast<const uint16_t*>(g_.brick_data) + int64_t(b) * 729;
            uint16_t a = 65535, z = 0;
            for (int i = 0; i < 729; ++i) a = std::min(a, q[i]), z = std::max(z, q[i]);
            lo = a, hi = z;
        }
    }

private:
    /// Cell bits of the samples with codes in [lo, hi]: per-sample bytes, OR-ed over each cell's
    /// corners along z, y, x in place (entry i then covers the cell whose corner 000 is sample
    /// i), 8 bytes of a row packed into 8 bits with one multiply.
    template <class Q>
    static void cell_mask(const Q* q, Q lo, Q hi, uint64_t mask[8]) {
        uint8_t n[729];
        for (int i = 0; i < 729; ++i) n[i] = uint8_t(q[i] >= lo) & uint8_t(q[i] <= hi);
        for (int i = 0; i < 728; ++i) n[i] |= n[i + 1];
        for (int i = 0; i < 720; ++i) n[i] |= n[i + 9];
        for (int i = 0; i < 648; ++i) n[i] |= n[i + 81];
        for (int lx = 0; lx < 8; ++lx) {
            uint64_t w = 0;
            for (int ly = 0; ly < 8; ++ly) {
                uint64_t v;
                std::memcpy(&v, n + lx * 81 + ly * 9, 8);  // bytes lz = 0 … 7, each 0 or 1
                w |= ((v * 0x0102040810204080ULL) >> 56) << (8 * ly);  // byte k → bit k
            }
            mask[lx] = w;
        }
    }

#if defined(__SSE2__)
    // 8-bit bricks (the default) with SSE2 (every x86-64): the same results as the templates
    // above (tests/test_tracer.py checks both widths against numpy), ~10× faster. The brick is
    // copied into a zero-padded buffer so that 16-byte loads stay inside it.
    struct PaddedBrick {
        alignas(16) uint8_t q[768];
        explicit PaddedBrick(const uint8_t* src) {
            std::memcpy(q, src, 729);
            std::memset(q + 729, 0, sizeof(q) - 729);
        }
    };
    static __m128i load16(const uint8_t* p) { return _mm_loadu_si128(reinterpret_cast<const __m128i*>(p)); }
    static __m128i absdiff16(__m128i a, __m128i b) { return _mm_or_si128(_mm_subs_epu8(a, b), _mm_subs_epu8(b, a)); }
    static int hmax16(__m128i v) {
        alignas(16) uint8_t b[16];
        _mm_store_si128(reinterpret_cast<__m128i*>(b), v);
        uint8_t m = 0;
        for (uint8_t x : b) m = std::max(m, x);
        return m;
    }

    static void code_edge_max(const uint8_t* src, int m[3]) {
        static const auto z_keep = [] {  // 0xFF where (i, i + 1) is a z pair
            std::array<uint8_t, 768> k{};
            for (int i = 0; i < 728; ++i) k[i] = i % 9 != 8 ? 0xFF : 0;
            return k;
        }();
        const PaddedBrick b(src);
        const uint8_t* q = b.q;
        __m128i mx = _mm_setzero_si128(), my = mx, mz = mx;
        // Chunks of 16 pairs; the last chunk of each run overlaps the one before (max is idempotent).
        for (int i = 0;; i = std::min(i + 16, 632)) {  // x pairs (i, i + 81), i < 648
            mx = _mm_max_epu8(mx, absdiff16(load16(q + i), load16(q + i + 81)));
            if (i == 632) break;
        }
        for (int x = 0; x < 9; ++x)  // y pairs (i, i + 9), i < 72 inside plane x
            for (int i : {0, 16, 32, 48, 56})
                my = _mm_max_epu8(my, absdiff16(load16(q + 81 * x + i), load16(q + 81 * x + i + 9)));
        for (int i = 0;; i = std::min(i + 16, 712)) {  // z pairs (i, i + 1), i < 728, inside a row
            mz = _mm_max_epu8(mz, _mm_and_si128(absdiff16(load16(q + i), load16(q + i + 1)), load16(z_keep.data() + i)));
            if (i == 712) break;
        }
        m[0] = hmax16(mx), m[1] = hmax16(my), m[2] = hmax16(mz);
    }

    static void cell_mask(const uint8_t* src, uint8_t lo, uint8_t hi, uint64_t mask[8]) {
        const PaddedBrick b(src);
        alignas(16) uint8_t n[768 + 16];
        const __m128i vlo = _mm_set1_epi8(char(lo)), vhi = _mm_set1_epi8(char(hi));
        for (int i = 0; i < 768; i += 16) {  // 0xFF where lo ≤ code ≤ hi (entries ≥ 729: padding)
            const __m128i v = load16(b.q + i);
            const __m128i in = _mm_and_si128(_mm_cmpeq_epi8(_mm_max_epu8(v, vlo), v), _mm_cmpeq_epi8(_mm_min_epu8(v, vhi), v));
            _mm_store_si128(reinterpret_cast<__m128i*>(n + i), in);
        }
        std::memset(n + 768, 0, 16);
        // In place and forward, as in the template: z, y, x passes over the entries the next
        // pass reads (a cell is an entry ≤ 637; it reads y-pass entries ≤ 718, which read z-pass
        // entries ≤ 727, which read samples ≤ 728: the padding never reaches a cell).
        const int pass[3][2] = {{1, 736}, {9, 720}, {81, 640}};
        for (const auto& p : pass)
            for (int i = 0; i < p[1]; i += 16)
                _mm_storeu_si128(reinterpret_cast<__m128i*>(n + i), _mm_or_si128(load16(n + i), load16(n + i + p[0])));
        for (int lx = 0; lx < 8; ++lx) {
            uint64_t w = 0;
            for (int ly = 0; ly < 8; ++ly) {
                const __m128i row = _mm_loadl_epi64(reinterpret_cast<const __m128i*>(n + lx * 81 + ly * 9));
                w |= uint64_t(_mm_movemask_epi8(row) & 0xFF) << (8 * ly);
            }
            mask[lx] = w;
        }
    }
#endif

    GridView g_;
    int n_, t_;
    float inv_h_;
    float max_quant_error_;
};

}  // namespace sdfbake
