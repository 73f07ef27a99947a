/// @file cell_solve.h
/// @brief The exact cell solve (docs/TRACING.md "Exact cell solve"): the first root of the
///        interpolant along a ray's segment in one cell — the cubic by nested lerps (four
///        lanes with SSE2), its Bernstein no-root test, breakpoints where it is monotonic or
///        linear, safeguarded Newton — and the hit's gradient. Inline: the walk's hot path.
#pragma once

#include <algorithm>
#include <cmath>
#include <limits>
#if defined(__SSE2__)
#include <emmintrin.h>
#endif

#include "sdfbake/sampler.h"

namespace sdfbake {

constexpr float kBernsteinTol = 1e-5f;  // relative: float error allowance of the Bernstein no-root test
constexpr float kRootTol = 1e-5f;       // voxels: |interpolant| below this at the hit ends the root search

struct Hit {
    bool hit = false;
    float t = std::numeric_limits<float>::infinity();   // voxel units
    float n[3] = {0, 0, 0};  // voxel-space gradient direction (unnormalised)
};

class CellSolver {
public:
    explicit CellSolver(Interpolation interpolation) : interp_(interpolation) {}

    /// The ray's segment in a cell: its entry point x0 in cell coordinates, its length and
    /// (trilinear) the interpolant along it, the cubic k0 + k1 s + k2 s² + k3 s³.
    struct CellSegment {
        float x0[3], len;
        float k0 = 0, k1 = 0, k2 = 0, k3 = 0;
    };

    /// First root of the interpolant (corners c, offset applied) along the ray in
    /// [t_in, t_out] inside `cell`. Fills hit and returns true when there is one. Inline: the
    /// cubic and its Bernstein no-root test, which settles two of three surface cells the walk
    /// reads (its state stays in registers); the rest out of line (solve_segment).
    bool solve_cell(const float o[3], const float d[3], const int cell[3], const float c[8], float t_in,
                    float t_out, Hit& hit) const {
#if defined(__SSE2__)
        return solve_cell(o, d, cell, _mm_loadu_ps(c), _mm_loadu_ps(c + 4), t_in, t_out, hit);
#else
        CellSegment g;
        for (int a = 0; a < 3; ++a) g.x0[a] = o[a] + t_in * d[a] - float(cell[a]);
        g.len = std::max(t_out - t_in, 0.0f);
        if (interp_ == Interpolation::Trilinear) {
            // The trilinear interpolant along p(s) = x0 + s d as nested lerps, one axis at a time:
            // along x each edge is linear in s, along y each face quadratic, along z the cubic
            // (about half the operations of its expanded monomials).
            const float dx = d[0], dy = d[1], dz = d[2], x = g.x0[0], y = g.x0[1], z = g.x0[2];
            float ea[4], eb[4];  // x-edges (y, z) = (j >> 1, j & 1): ea + eb s
            for (int j = 0; j < 4; ++j) {
                const float delta = c[4 + j] - c[j];
                ea[j] = c[j] + delta * x, eb[j] = delta * dx;
            }
            float f[2][3];  // z = 0, 1 faces: f0 + f1 s + f2 s²
            for (int zz = 0; zz < 2; ++zz) {
                const float ga = ea[2 + zz] - ea[zz], gb = eb[2 + zz] - eb[zz];
                f[zz][0] = ea[zz] + y * ga;
                f[zz][1] = eb[zz] + y * gb + dy * ga;
                f[zz][2] = dy * gb;
            }
            const float w0 = f[1][0] - f[0][0], w1 = f[1][1] - f[0][1], w2 = f[1][2] - f[0][2];
            g.k0 = f[0][0] + z * w0;
            g.k1 = f[0][1] + z * w1 + dz * w0;
            g.k2 = f[0][2] + z * w2 + dz * w1;
            g.k3 = dz * w2;
            const float len = g.len;
            if (no_root(g.k0, g.k1 * len, g.k2 * len * len, g.k3 * len * len * len)) return false;
            return solve_segment<Interpolation::Trilinear>(d, c, g, t_in, hit);
        }
        return solve_segment<Interpolation::Tetrahedral>(d, c, g, t_in, hit);
#endif
    }

    /// Bernstein form on [0, len] of the cubic k0 + a1 u + a2 u² + a3 u³ (u = s / len): the cubic
    /// lies in the hull of its control values, so all of them clearly positive means no root.
    static bool no_root(float k0, float a1, float a2, float a3) {
        const float b1 = k0 + a1 * (1.0f / 3), b2 = k0 + (2 * a1 + a2) * (1.0f / 3), b3 = k0 + a1 + a2 + a3;
        const float tol = kBernsteinTol * (1 + std::fabs(k0) + std::fabs(a1) + std::fabs(a2) + std::fabs(a3));
        return std::min(std::min(k0, b1), std::min(b2, b3)) > tol;
    }

#if defined(__SSE2__)
    /// solve_cell with the corners in two registers (Sampler::corners_affine): the same nested
    /// lerps four lanes at a time, lane j of an edge vector the x-edge (y, z) = (j >> 1, j & 1).
    /// The operations and their order are the scalar form's, so the coefficients are the same
    /// floats (but for the sign of a zero, where a lane adds a product with 0).
    __attribute__((always_inline)) bool solve_cell(const float o[3], const float d[3], const int cell[3], __m128 lo, __m128 hi, float t_in,
                    float t_out, Hit& hit) const {
        CellSegment g;
        for (int a = 0; a < 3; ++a) g.x0[a] = o[a] + t_in * d[a] - float(cell[a]);
        g.len = std::max(t_out - t_in, 0.0f);
        if (interp_ == Interpolation::Trilinear) {
            const __m128 zero = _mm_setzero_ps(), dy = _mm_set1_ps(d[1]);
            const __m128 delta = _mm_sub_ps(hi, lo);
            const __m128 ea = _mm_add_ps(lo, _mm_mul_ps(delta, _mm_set1_ps(g.x0[0])));  // edges: ea + eb s
            const __m128 eb = _mm_mul_ps(delta, _mm_set1_ps(d[0]));
            const __m128 e0 = _mm_movelh_ps(ea, eb);               // (ea, eb) of the y = 0 edges, z = 0, 1
            const __m128 gab = _mm_sub_ps(_mm_movehl_ps(eb, ea), e0);  // (ga, gb): y = 1 edges less y = 0
            // faces z = 0, 1: (f00, f10, f01, f11) and (f02, f12, 0, 0)
            const __m128 f01 = _mm_add_ps(_mm_add_ps(e0, _mm_mul_ps(_mm_set1_ps(g.x0[1]), gab)),
                                          _mm_mul_ps(dy, _mm_movelh_ps(zero, gab)));
            const __m128 f2 = _mm_mul_ps(dy, _mm_movehl_ps(zero, gab));
            const __m128 p = _mm_shuffle_ps(f01, f2, _MM_SHUFFLE(2, 0, 2, 0));  // face z = 0: (f0, f1, f2, 0)
            const __m128 q = _mm_shuffle_ps(f01, f2, _MM_SHUFFLE(3, 1, 3, 1));  // face z = 1
            const __m128 w = _mm_sub_ps(q, p);
            const __m128 w_up = _mm_castsi128_ps(_mm_slli_si128(_mm_castps_si128(w), 4));  // (0, w0, w1, w2)
            const __m128 k = _mm_add_ps(_mm_add_ps(p, _mm_mul_ps(_mm_set1_ps(g.x0[2]), w)), _mm_mul_ps(_mm_set1_ps(d[2]), w_up));
            // (k0, k1 len, k2 len len, k3 len len len), the products in the scalar form's order
            const __m128 len1 = _mm_move_ss(_mm_set1_ps(g.len), _mm_set1_ps(1.0f));  // (1, len, len, len)
            const __m128 ones = _mm_set1_ps(1.0f);
            __m128 a = _mm_mul_ps(k, len1);
            a = _mm_mul_ps(a, _mm_shuffle_ps(ones, len1, _MM_SHUFFLE(1, 1, 0, 0)));  // (1, 1, len, len)
            a = _mm_mul_ps(a, _mm_shuffle_ps(ones, len1, _MM_SHUFFLE(1, 0, 0, 0)));  // (1, 1, 1, len)
            alignas(16) float kk[4], aa[4];
            _mm_store_ps(kk, k);
            _mm_store_ps(aa, a);
            g.k0 = kk[0], g.k1 = kk[1], g.k2 = kk[2], g.k3 = kk[3];
            if (no_root(aa[0], aa[1], aa[2], aa[3])) return false;
            alignas(16) float c[8];
            _mm_store_ps(c, lo);
            _mm_store_ps(c + 4, hi);
            return solve_segment<Interpolation::Trilinear>(d, c, g, t_in, hit);
        }
        alignas(16) float c[8];
        _mm_store_ps(c, lo);
        _mm_store_ps(c + 4, hi);
        return solve_segment<Interpolation::Tetrahedral>(d, c, g, t_in, hit);
    }
#endif

    /// solve_cell past the Bernstein test: the first root on the segment and the hit there. One
    /// instance per interpolant and no solver object: nothing to branch on or keep live, and
    /// first_root and finish, each called once, inline into it.
    template <Interpolation I>
    __attribute__((noinline)) static bool solve_segment(const float d[3], const float c[8], const CellSegment& g,
                                                        float t_in, Hit& hit) {
        float s;
        if (!first_root<I>(d, c, g, s)) return false;
        finish<I>(d, c, g.x0, s, t_in, hit);
        return true;
    }

    /// The first sign change (f ≤ 0) of interpolant I of corners c along segment g (direction d):
    /// its parameter root ∈ [0, g.len] (voxels from the segment's entry), or false where f > 0 on the
    /// whole segment. Bracketed exactly between breakpoints where the interpolant is monotonic
    /// (trilinear: the roots of the cubic's derivative) or linear (tetrahedral: the Kuhn planes
    /// x = y, y = z, x = z); the trilinear cubic's root by newton().
    template <Interpolation I>
    static bool first_root(const float d[3], const float c[8], const CellSegment& g, float& root) {
        const float* x0 = g.x0;
        const float len = g.len, k0 = g.k0, k1 = g.k1, k2 = g.k2, k3 = g.k3;
        auto at = [&](float s, float f[3]) {
            for (int a = 0; a < 3; ++a) f[a] = std::min(std::max(x0[a] + s * d[a], 0.0f), 1.0f);
        };
        float bp[5];
        int nb = 0;
        bp[nb++] = 0;
        if constexpr (I == Interpolation::Trilinear) {
            // The derivative's Bernstein coefficients (u = s / len) of one sign: the cubic is
            // monotonic on the whole segment, so no breakpoints are needed.
            const float a1 = k1 * len, a2 = k2 * len * len, a3 = k3 * len * len * len;
            const float d0 = a1, d1 = a1 + a2, d2 = a1 + 2 * a2 + 3 * a3;
            if ((d0 >= 0 && d1 >= 0 && d2 >= 0) || (d0 <= 0 && d1 <= 0 && d2 <= 0)) {
                if (k0 <= 0) {
                    root = 0;
                    return true;
                }
                const float f_len = ((k3 * len + k2) * len + k1) * len + k0;
                if (f_len > 0) return false;
                root = newton(k0, k1, k2, k3, 0.0f, len, k0, f_len);
                return true;
            }
            // f'(s) = 3 k3 s² + 2 k2 s + k1
            const float qa = 3 * k3, qb = 2 * k2, qc = k1;
            float r[2];
            int nr = 0;
            if (std::fabs(qa) > 1e-12f) {
                const float disc = qb * qb - 4 * qa * qc;
                if (disc >= 0) {
                    const float sq = std::sqrt(disc);
                    const float q = -0.5f * (qb + std::copysign(sq, qb));  // stable quadratic
                    r[nr++] = q / qa;
                    if (q != 0) r[nr++] = qc / q;
                }
            } else if (std::fabs(qb) > 1e-12f) {
                r[nr++] = -qc / qb;
            }
            if (nr == 2 && r[0] > r[1]) std::swap(r[0], r[1]);
            for (int i = 0; i < nr; ++i)
                if (r[i] > 0 && r[i] < len) bp[nb++] = r[i];
        } else {
            float r[3];
            int nr = 0;
            const int pairs[3][2] = {{0, 1}, {1, 2}, {0, 2}};
            for (auto& pr : pairs) {
                const float dd = d[pr[0]] - d[pr[1]];
                if (std::fabs(dd) > 1e-12f) {
                    const float s = (x0[pr[1]] - x0[pr[0]]) / dd;
                    if (s > 0 && s < len) r[nr++] = s;
                }
            }
            for (int i = 1; i < nr; ++i)  // at most 3: insertion sort
                for (int j = i; j > 0 && r[j - 1] > r[j]; --j) std::swap(r[j - 1], r[j]);
            for (int i = 0; i < nr; ++i) bp[nb++] = r[i];
        }
        bp[nb++] = len;
        auto eval = [&](float s) {
            if constexpr (I == Interpolation::Trilinear) {
                return ((k3 * s + k2) * s + k1) * s + k0;
            } else {
                float f[3];
                at(s, f);
                return tetrahedral(c, f[0], f[1], f[2]);
            }
        };
        float sa = bp[0], fa = eval(sa);
        if (fa <= 0) {
            root = 0;
            return true;
        }
        for (int i = 1; i < nb; ++i) {
            const float sb = bp[i], fb = eval(sb);
            if (fb <= 0) {
                if constexpr (I == Interpolation::Tetrahedral) {
                    root = sa + (sb - sa) * (fa / (fa - fb));  // linear on this piece: exact
                } else {
                    root = newton(k0, k1, k2, k3, sa, sb, fa, fb);
                }
                return true;
            }
            sa = sb, fa = fb;
        }
        return false;
    }

    /// The root of the cubic k0 + k1 s + k2 s² + k3 s³ (the trilinear interpolant along the ray)
    /// in [sa, sb], where it is monotonic and brackets one (fa > 0 ≥ fb): safeguarded Newton
    /// (Horner), regula falsi to start and bisection when a step leaves the bracket. Stops at
    /// |f| < kRootTol or a step below 1e-4 voxels: 1–2 steps for 99 % of the hits of the 512³
    /// bench frame, at most 5 (the step test alone took 4–15 steps at grazing hits).
    static float newton(float k0, float k1, float k2, float k3, float sa, float sb, float fa, float fb) {
        float lo = sa, hi = sb;
        float s = sa + (sb - sa) * (fa / (fa - fb));
        if (!(s > lo && s < hi)) s = 0.5f * (lo + hi);
        for (int it = 0; it < 24; ++it) {
            const float p = ((k3 * s + k2) * s + k1) * s + k0;
            if (p > 0) lo = s;
            else hi = s;
            // On the zero set to 1e-5 voxels (|∇f| ≈ 1): done. Where the ray grazes the surface
            // (f' ≈ 0 at the root, a near-double root) Newton converges only linearly and the
            // step test below would take 4–15 more steps to pin down an ill-conditioned t.
            if (std::fabs(p) < kRootTol) break;
            const float dp = (3 * k3 * s + 2 * k2) * s + k1;
            float sn = dp != 0 ? s - p / dp : 0.5f * (lo + hi);
            if (!(sn > lo && sn < hi)) sn = 0.5f * (lo + hi);
            const float step = std::fabs(sn - s);
            s = sn;
            if (step < 1e-4f || hi - lo < 1e-4f) break;
        }
        return std::min(std::max(s, lo), hi);
    }

    /// The hit at segment parameter s: t and the interpolant's gradient there.
    template <Interpolation I>
    static void finish(const float d[3], const float c[8], const float x0[3], float s, float t_in, Hit& hit) {
        float f[3];
        for (int a = 0; a < 3; ++a) f[a] = std::min(std::max(x0[a] + s * d[a], 0.0f), 1.0f);
        float g[3];
        if constexpr (I == Interpolation::Trilinear)
            trilinear_gradient(c, f[0], f[1], f[2], g);
        else
            tetrahedral(c, f[0], f[1], f[2], g);
        hit.hit = true;
        hit.t = t_in + s;
        for (int a = 0; a < 3; ++a) hit.n[a] = g[a];
    }

private:
    Interpolation interp_;
};

}  // namespace sdfbake
