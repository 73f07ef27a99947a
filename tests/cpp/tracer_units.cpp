/// @file tracer_units.cpp
/// @brief Unit tests of the tracer's pure pieces against slow, obvious references.
///
/// - the exact cell solve (renderer/src/cell_solve.h): CellSolver::solve_cell on random cells
///   and rays, both interpolants, against a double-precision reference interpolant (trilinear
///   weights; Kuhn simplex by sorting the coordinates) sampled densely along the segment; and on
///   affine fields, where both interpolants are exact and the root has a closed form;
/// - the Bernstein no-root test (CellSolver::no_root) against dense sampling of the cubic;
/// - the brick lattice's distance transforms (sdfbake/edt.h) against brute force, exactly;
/// - the image pool (sdfbake/image.h): alignment, reuse of a freed block, zeroed fresh blocks,
///   the pool's block limit;
/// - the sampler's four-point lookup (Sampler::value4, ambient occlusion's) against value(),
///   bit for bit, on a grid of stored, far and missing regions, points inside and outside it.
///
/// Usage: tracer_units [--self-test]. Prints one `PASS name: ...` or `FAIL name: ...` line a
/// test and exits 1 if any failed. --self-test instead hands every checker answers that are
/// wrong on purpose (a root moved, a root reported where there is none and none where there is
/// one, a gradient turned, one distance off by one, a pointer misaligned, a value one ulp off) and exits 1 unless
/// each checker rejects them: the tests can fail. Built by tests/test_tracer_units.py.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <functional>
#include <limits>
#include <random>
#include <set>
#include <string>
#include <vector>

#include "cell_solve.h"
#include "sdfbake/edt.h"
#include "sdfbake/image.h"

using namespace sdfbake;

namespace {

int g_failed = 0;

void report(const char* name, const std::string& error, const std::string& detail) {
    if (error.empty()) {
        std::printf("PASS %s: %s\n", name, detail.c_str());
    } else {
        ++g_failed;
        std::printf("FAIL %s: %s\n", name, error.c_str());
    }
}

std::string fmt(const char* f, double a = 0, double b = 0, double c = 0, double d = 0) {
    char buf[256];
    std::snprintf(buf, sizeof buf, f, a, b, c, d);
    return buf;
}

// ---- the reference interpolants (double, written from their definitions) -------------------

/// Trilinear: Σ corners × their weights.
double ref_trilinear(const float c[8], const double p[3]) {
    double v = 0;
    for (int i = 0; i < 8; ++i) {
        const int b[3] = {(i >> 2) & 1, (i >> 1) & 1, i & 1};
        double w = 1;
        for (int a = 0; a < 3; ++a) w *= b[a] ? p[a] : 1 - p[a];
        v += w * c[i];
    }
    return v;
}

/// Kuhn simplex of p: the corners 000 → +e_a → +e_a+e_b → 111 for the axes sorted by decreasing
/// coordinate; value by barycentric weights, gradient the simplex's (constant) one.
double ref_tetrahedral(const float c[8], const double p[3], double g[3] = nullptr) {
    int ax[3] = {0, 1, 2};
    std::sort(ax, ax + 3, [&](int i, int j) { return p[i] > p[j]; });
    const int bit[3] = {4, 2, 1};
    const int v[4] = {0, bit[ax[0]], bit[ax[0]] | bit[ax[1]], 7};
    const double u[3] = {p[ax[0]], p[ax[1]], p[ax[2]]};
    if (g)
        for (int k = 0; k < 3; ++k) g[ax[k]] = double(c[v[k + 1]]) - c[v[k]];
    return (1 - u[0]) * c[v[0]] + (u[0] - u[1]) * c[v[1]] + (u[1] - u[2]) * c[v[2]] + u[2] * c[v[3]];
}

double ref_value(Interpolation I, const float c[8], const double p[3]) {
    return I == Interpolation::Trilinear ? ref_trilinear(c, p) : ref_tetrahedral(c, p);
}

// ---- the exact cell solve ------------------------------------------------------------------

struct CellCase {
    float o[3], d[3];  // voxel units, |d| = 1
    int cell[3];
    float t_in, t_out;
    float c[8];
};

/// The reference's view of a segment: f at n + 1 evenly spaced points of [0, len], in double,
/// at the segment's points clamped to the cell (as the solver clamps its hit point).
struct Dense {
    double len;
    std::vector<double> f;
};

void cell_point(const CellCase& k, double s, double p[3]) {
    for (int a = 0; a < 3; ++a) {
        const double x0 = double(k.o[a]) + double(k.t_in) * k.d[a] - k.cell[a];
        p[a] = std::min(std::max(x0 + s * k.d[a], 0.0), 1.0);
    }
}

Dense dense(Interpolation I, const CellCase& k, int n = 2000) {
    Dense r{std::max(double(k.t_out) - k.t_in, 0.0), {}};
    r.f.resize(size_t(n) + 1);
    for (int i = 0; i <= n; ++i) {
        double p[3];
        cell_point(k, r.len * i / n, p);
        r.f[size_t(i)] = ref_value(I, k.c, p);
    }
    return r;
}

/// Empty when `hit` (the solver's answer, hit.hit false for none) is right for case k by the
/// dense reference: a hit has its t in [t_in, t_out], the interpolant ≈ 0 there (or ≤ 0 at the
/// segment's entry), no clearly negative sample before it, and the interpolant's gradient; no
/// hit means no clearly negative sample on the whole segment.
std::string check_cell(Interpolation I, const CellCase& k, const Dense& ref, const Hit& hit) {
    constexpr double kTolF = 1e-3;   // voxels: |f| at a hit (Newton's stop, float coefficients)
    constexpr double kTolS = 2e-3;   // voxels: how far before the hit a sample may dip below
    const int n = int(ref.f.size()) - 1;
    if (!hit.hit) {
        for (int i = 0; i <= n; ++i)
            if (ref.f[size_t(i)] < -kTolF)
                return fmt("missed: f = %.6g at s = %.6g of %.6g", ref.f[size_t(i)], ref.len * i / n, ref.len);
        return "";
    }
    const double s = double(hit.t) - k.t_in;
    if (!(s >= -1e-6 && s <= ref.len + 1e-5)) return fmt("hit at s = %.6g outside [0, %.6g]", s, ref.len);
    double p[3];
    cell_point(k, s, p);
    const double f = ref_value(I, k.c, p);
    // the first point with f ≤ 0: a root, or the segment's entry where it starts inside
    if (f > kTolF || (s > 1e-6 && f < -kTolF)) return fmt("hit at s = %.6g where f = %.6g", s, f);
    for (int i = 0; i <= n; ++i) {
        const double si = ref.len * i / n;
        if (si < s - kTolS && ref.f[size_t(i)] < -kTolF)
            return fmt("hit at s = %.6g, but f = %.6g already at s = %.6g", s, ref.f[size_t(i)], si);
    }
    double g[3];
    if (I == Interpolation::Trilinear) {
        for (int a = 0; a < 3; ++a) {  // central differences (exact up to rounding: f is multilinear)
            double lo[3] = {p[0], p[1], p[2]}, hi[3] = {p[0], p[1], p[2]};
            lo[a] -= 1e-4, hi[a] += 1e-4;
            g[a] = (ref_trilinear(k.c, hi) - ref_trilinear(k.c, lo)) / 2e-4;
        }
    } else {
        ref_tetrahedral(k.c, p, g);
    }
    for (int a = 0; a < 3; ++a) {
        // a hit on a Kuhn plane (x = y, ...) may take either simplex's gradient
        if (I == Interpolation::Tetrahedral && (std::fabs(p[0] - p[1]) < 1e-5 || std::fabs(p[1] - p[2]) < 1e-5 ||
                                                std::fabs(p[0] - p[2]) < 1e-5))
            break;
        if (std::fabs(hit.n[a] - g[a]) > 1e-4 * (1 + std::fabs(g[a])))
            return fmt("gradient[%g] %.7g, the interpolant's %.7g", a, hit.n[a], g[a]);
    }
    return "";
}

/// A random ray through a random cell, and the cell's corners: `kind` 0 random values about a
/// random level, shifted in most cases so that interpolant I is a little above zero where the
/// ray enters (roots inside the segment); 1 an affine field (both interpolants exact).
CellCase random_case(std::mt19937& rng, Interpolation I, int kind, float* plane = nullptr) {
    std::uniform_real_distribution<float> u(0, 1), sym(-1, 1);
    CellCase k;
    for (;;) {
        for (int a = 0; a < 3; ++a) k.cell[a] = int(std::floor(sym(rng) * 6));
        float d[3], n2 = 0;
        do {
            n2 = 0;
            for (int a = 0; a < 3; ++a) d[a] = sym(rng), n2 += d[a] * d[a];
        } while (n2 < 1e-4f || n2 > 1);
        for (int a = 0; a < 3; ++a) k.d[a] = d[a] / std::sqrt(n2);
        // aim at a point of the cell from a few voxels away
        const float dist = 0.5f + 4 * u(rng);
        for (int a = 0; a < 3; ++a) k.o[a] = float(k.cell[a]) + u(rng) - dist * k.d[a];
        double t0 = -1e30, t1 = 1e30;  // slab test, double
        for (int a = 0; a < 3; ++a) {
            if (std::fabs(k.d[a]) < 1e-12) {
                if (k.o[a] < k.cell[a] || k.o[a] > k.cell[a] + 1) t0 = 1, t1 = 0;
                continue;
            }
            double ta = (k.cell[a] - double(k.o[a])) / k.d[a], tb = (k.cell[a] + 1 - double(k.o[a])) / k.d[a];
            if (ta > tb) std::swap(ta, tb);
            t0 = std::max(t0, ta), t1 = std::min(t1, tb);
        }
        if (t1 - t0 < 1e-3) continue;
        k.t_in = float(std::max(t0, 0.0)), k.t_out = float(t1);
        break;
    }
    if (kind == 0) {
        const float level = 0.8f * sym(rng), spread = 0.05f + 1.5f * u(rng);
        for (float& v : k.c) v = level + spread * sym(rng);
        double p[3];
        cell_point(k, 0, p);
        const double f0 = ref_value(I, k.c, p);
        if (f0 <= 0 && u(rng) < 0.85f) {
            const float shift = float(-f0) + 0.3f * u(rng) * spread + 1e-3f;
            for (float& v : k.c) v += shift;
        }
    } else {
        float n[3], b = sym(rng);
        for (float& v : n) v = sym(rng);
        for (int i = 0; i < 8; ++i) k.c[i] = b + n[0] * float((i >> 2) & 1) + n[1] * float((i >> 1) & 1) + n[2] * float(i & 1);
        if (plane) plane[0] = n[0], plane[1] = n[1], plane[2] = n[2], plane[3] = b;
    }
    return k;
}

void test_cell_solve(bool self_test) {
    for (Interpolation I : {Interpolation::Trilinear, Interpolation::Tetrahedral}) {
        const char* name = I == Interpolation::Trilinear ? "cell_solve_trilinear" : "cell_solve_tetrahedral";
        const CellSolver solver(I);
        std::mt19937 rng(I == Interpolation::Trilinear ? 11 : 12);
        int hits = 0, inner = 0, misses = 0, rejected = 0, tried = 0;
        std::string error;
        for (int i = 0; i < 4000 && error.empty(); ++i) {
            const CellCase k = random_case(rng, I, 0);
            Hit hit;
            solver.solve_cell(k.o, k.d, k.cell, k.c, k.t_in, k.t_out, hit);
            const Dense ref = dense(I, k);
            if (!self_test) {
                error = check_cell(I, k, ref, hit);
                (hit.hit ? hits : misses)++;
                inner += hit.hit && hit.t > k.t_in;
                continue;
            }
            // wrong on purpose, where the reference can see it: the root moved 0.05 voxels
            // earlier, a hit dropped, the gradient changed, a hit invented mid-segment
            auto f_at = [&](double s) {
                double p[3];
                cell_point(k, s, p);
                return ref_value(I, k.c, p);
            };
            const double s_hit = double(hit.t) - k.t_in, f_min = *std::min_element(ref.f.begin(), ref.f.end());
            Hit wrong = hit;
            bool visible;
            if (!hit.hit) {
                wrong.hit = true, wrong.t = k.t_in + 0.5f * float(ref.len);
                visible = f_at(0.5 * ref.len) > 2e-3;
            } else if (i % 3 == 0) {
                wrong.t -= 0.05f;
                visible = s_hit > 0.06 && f_at(s_hit - 0.05) > 2e-3;
            } else if (i % 3 == 1) {
                wrong.hit = false;
                visible = f_min < -2e-3;
            } else {
                wrong.n[2] += 0.5f;
                double p[3];
                cell_point(k, s_hit, p);
                visible = I == Interpolation::Trilinear ||
                          (std::fabs(p[0] - p[1]) > 1e-4 && std::fabs(p[1] - p[2]) > 1e-4 && std::fabs(p[0] - p[2]) > 1e-4);
            }
            if (!visible) continue;
            ++tried;
            rejected += !check_cell(I, k, ref, wrong).empty();
        }
        if (self_test) {
            report(name, rejected == tried && tried > 1000 ? "" : fmt("rejected %g of %g wrong answers", rejected, tried),
                   fmt("rejected all %g wrong answers", tried));
        } else {
            if (error.empty() && (inner < 500 || misses < 500))
                error = fmt("too one-sided to test: %g hits inside the segment, %g misses", inner, misses);
            report(name, error,
                   fmt("%g hits (%g inside the segment) and %g misses agree with a dense double reference", hits,
                       inner, misses));
        }
    }
    // Affine fields: both interpolants are the field itself; the root is -(n·x0 + b) / (n·d).
    for (Interpolation I : {Interpolation::Trilinear, Interpolation::Tetrahedral}) {
        const char* name = I == Interpolation::Trilinear ? "cell_solve_plane_trilinear" : "cell_solve_plane_tetrahedral";
        const CellSolver solver(I);
        std::mt19937 rng(I == Interpolation::Trilinear ? 21 : 22);
        int hits = 0, rejected = 0, tried = 0;
        std::string error;
        for (int i = 0; i < 4000 && error.empty(); ++i) {
            float pl[4];
            const CellCase k = random_case(rng, I, 1, pl);
            double x0[3], nd = 0, f0 = pl[3];
            for (int a = 0; a < 3; ++a) {
                x0[a] = double(k.o[a]) + double(k.t_in) * k.d[a] - k.cell[a];
                f0 += pl[a] * x0[a], nd += double(pl[a]) * k.d[a];
            }
            const double len = double(k.t_out) - k.t_in;
            double s_exact = -1;  // the first s ∈ [0, len] with f ≤ 0; −1: none
            if (f0 <= 0) s_exact = 0;
            else if (nd < 0 && -f0 / nd <= len) s_exact = -f0 / nd;
            if (s_exact >= 0 && f0 > 0 && std::fabs(nd) < 1e-3) continue;  // grazing: ill-conditioned
            if (s_exact < 0 && f0 + std::min(nd, 0.0) * len < 1e-4) continue;  // within rounding of a root
            Hit hit;
            solver.solve_cell(k.o, k.d, k.cell, k.c, k.t_in, k.t_out, hit);
            const double tol = 1e-4 * (1 + 1 / std::fabs(nd + 1e-30));  // the root's conditioning
            if (self_test && hit.hit) hit.t += 0.01f;
            std::string e;
            if (hit.hit != (s_exact >= 0)) {
                e = fmt("hit %g, exact root at s = %.6g (len %.6g)", hit.hit, s_exact, len);
            } else if (hit.hit) {
                ++hits;
                const double s = double(hit.t) - k.t_in;
                if (std::fabs(s - s_exact) > tol)
                    e = fmt("root at s = %.7g, exact %.7g", s, s_exact);
            }
            if (self_test) {
                if (hit.hit && tol < 0.005) ++tried, rejected += !e.empty();
            } else {
                error = e;
            }
        }
        if (self_test)
            report(name, rejected == tried && tried > 500 ? "" : fmt("rejected %g of %g moved roots", rejected, tried),
                   fmt("rejected all %g moved roots", tried));
        else
            report(name, error.empty() && hits < 500 ? fmt("only %g hits", hits) : error,
                   fmt("%g roots at the closed form's s", hits));
    }
}

/// no_root(k0, a1, a2, a3) true must mean k0 + a1 u + a2 u² + a3 u³ > 0 on [0, 1].
void test_no_root(bool self_test) {
    std::mt19937 rng(31);
    std::uniform_real_distribution<float> sym(-1, 1);
    int claimed = 0, wrong = 0;
    for (int i = 0; i < 200000; ++i) {
        const float k0 = 0.02f + std::fabs(sym(rng)), a1 = 2 * sym(rng), a2 = 2 * sym(rng), a3 = 2 * sym(rng);
        bool says = CellSolver::no_root(k0, a1, a2, a3);
        if (self_test) says = !says;  // the opposite answer: must be caught where it matters
        if (!says) continue;
        ++claimed;
        for (int j = 0; j <= 400; ++j) {
            const double u = j / 400.0;
            if (((double(a3) * u + a2) * u + a1) * u + k0 <= 0) {
                ++wrong;
                break;
            }
        }
    }
    if (self_test)
        report("no_root", wrong > 1000 ? "" : fmt("inverted answers caught only %g times", wrong),
               fmt("inverted answers caught %g times", wrong));
    else
        report("no_root", wrong || claimed < 10000 ? fmt("%g of %g 'no root' claims have a root", wrong, claimed) : "",
               fmt("%g 'no root' claims, each positive on dense samples", claimed));
}

// ---- the brick lattice's distance transforms -----------------------------------------------

void test_distance_transform_1d(bool self_test) {
    std::mt19937 rng(41);
    std::uniform_int_distribution<int> len(1, 40), val(0, 200);
    std::string error;
    int cases = 0;
    for (int i = 0; i < 3000 && error.empty(); ++i) {
        const int n = len(rng);
        const size_t m = size_t(n);
        std::vector<double> f(m), out(m), z(m + 1);
        std::vector<int> v(m);
        for (double& x : f) x = i % 4 == 0 ? 1e9 : double(val(rng));  // integers: exact in double
        distance_transform_1d(f.data(), n, out.data(), v.data(), z.data());
        if (self_test) out[size_t(i) % size_t(n)] += 1;
        for (int q = 0; q < n && error.empty(); ++q) {
            double best = std::numeric_limits<double>::infinity();
            for (int p = 0; p < n; ++p) best = std::min(best, double(q - p) * (q - p) + f[size_t(p)]);
            if (out[size_t(q)] != best) error = fmt("n %g, q %g: %.17g, brute force %.17g", n, q, out[size_t(q)], best);
        }
        ++cases;
    }
    if (self_test)
        report("distance_transform_1d", error.empty() ? "an off-by-one went unnoticed" : "", "an off-by-one caught");
    else
        report("distance_transform_1d", error, fmt("%g lines equal to brute force", cases));
}

void test_squared_box_gaps(bool self_test) {
    std::mt19937 rng(42);
    std::uniform_real_distribution<double> u(0, 1);
    std::string error;
    int lattices = 0;
    for (int n : {1, 2, 3, 4, 5, 7, 9, 12}) {
        for (double density : {0.0, 0.002, 0.02, 0.1, 0.5}) {
            const size_t cells = size_t(n) * n * n;
            std::vector<uint8_t> mask(cells);
            for (auto& m : mask) m = u(rng) < density;
            std::vector<double> got = squared_box_gaps(mask, n);
            if (self_test) got[size_t(lattices) % cells] += 1;
            const double big = 3.0 * (n + 2) * (n + 2);
            for (int x = 0; x < n && error.empty(); ++x)
                for (int y = 0; y < n && error.empty(); ++y)
                    for (int z = 0; z < n && error.empty(); ++z) {
                        // the squared distance between the boxes of two cells: per axis, the gap
                        // max(|i − j| − 1, 0) cells
                        double best = std::numeric_limits<double>::infinity();
                        for (size_t m = 0; m < cells; ++m) {
                            if (!mask[m]) continue;
                            const int c[3] = {int(m / (size_t(n) * n)), int(m / size_t(n) % size_t(n)), int(m % size_t(n))};
                            const int p[3] = {x, y, z};
                            double s = 0;
                            for (int a = 0; a < 3; ++a) {
                                const double gap = std::max(std::abs(p[a] - c[a]) - 1, 0);
                                s += gap * gap;
                            }
                            best = std::min(best, s);
                        }
                        const double v = got[(size_t(x) * n + y) * n + z];
                        const bool ok = std::isinf(best) ? v >= big : v == best;
                        if (!ok) error = fmt("n %g, cell (%g, %g, %g): ", n, x, y, z) + fmt("%.17g, brute force %.17g", v, best);
                    }
            ++lattices;
        }
    }
    if (self_test)
        report("squared_box_gaps", error.empty() ? "an off-by-one went unnoticed" : "", "an off-by-one caught");
    else
        report("squared_box_gaps", error, fmt("%g lattices equal to brute force", lattices));
}

// ---- the image pool --------------------------------------------------------------------------

std::string check_aligned(const void* p, size_t alignment) {
    return reinterpret_cast<uintptr_t>(p) % alignment ? fmt("%g-byte block not %g-aligned", 0, double(alignment)) : "";
}

void test_image_pool(bool self_test) {
    std::string error;
    auto expect = [&](bool ok, const char* what) {
        if (error.empty() && !ok) error = what;
    };
    // alignment: 64 bytes, 2 MiB from 2 MiB on
    for (size_t bytes : {size_t(1), size_t(100), size_t(4096), size_t(3) << 20}) {
        void* p = image_alloc(bytes, true);
        const size_t alignment = bytes >= (size_t(2) << 20) ? size_t(2) << 20 : 64;
        const std::string e = check_aligned(self_test ? static_cast<char*>(p) + 1 : p, alignment);
        if (error.empty()) error = e;
        bool zero = true;
        for (size_t i = 0; i < bytes; ++i) zero &= static_cast<unsigned char*>(p)[i] == 0;
        expect(zero, "a fresh block with zero_fresh is not zeroed");
        image_free(p);
    }
    // a freed block comes back for the same size (its contents as left), not for another size
    const size_t size = 12345;
    void* a = image_alloc(size);
    std::memset(a, 0xab, size);
    image_free(a);
    void* b = image_alloc(size, true);
    expect(b == a, "a freed block is not reused for the same size");
    expect(static_cast<unsigned char*>(b)[size - 1] == 0xab, "a reused block was cleared");
    void* c = image_alloc(2 * size);
    expect(c != a, "a block was reused for another size");
    image_free(b);
    image_free(c);
    image_free(nullptr);
    // at most kImagePoolBlocks idle blocks: of kImagePoolBlocks + 4 freed, 4 are given back
    std::vector<void*> blocks, again;
    for (size_t i = 0; i < kImagePoolBlocks + 4; ++i) blocks.push_back(image_alloc(777));
    for (void* p : blocks) image_free(p);
    for (size_t i = 0; i < kImagePoolBlocks + 4; ++i) again.push_back(image_alloc(777));
    const std::set<void*> first(blocks.begin(), blocks.end());
    size_t reused = 0;
    for (void* p : again) reused += first.count(p);
    expect(reused == kImagePoolBlocks || (self_test && reused != kImagePoolBlocks),
           "the pool keeps a number of idle blocks other than kImagePoolBlocks");
    for (void* p : again) image_free(p);
    // ImageBuffer: allocate, move, release
    ImageBuffer<float> img;
    img.allocate(10);
    for (size_t i = 0; i < 10; ++i) img[i] = float(i);
    ImageBuffer<float> moved(std::move(img));
    expect(img.data() == nullptr && img.size() == 0 && moved.size() == 10 && moved[9] == 9.0f, "ImageBuffer move");
    float* raw = moved.release();
    expect(moved.data() == nullptr && raw != nullptr, "ImageBuffer release");
    image_free(raw);
    if (self_test)
        report("image_pool", error.empty() ? "a misaligned block went unnoticed" : "", "a misaligned block caught");
    else
        report("image_pool", error, "alignment, zeroed fresh blocks, reuse by size, the idle limit, ImageBuffer");
}

// ---- the sampler's four-point lookup ------------------------------------------------------------

/// A 24³ grid in one tile: node 0 holds the 2×2×2 bricks of [0, 16)³ (seven stored, random codes,
/// offsets and scales; one far), the tile's other slots are far bricks; 8 or 16 bits.
struct SmallGrid {
    std::vector<int32_t> tile_child{0};
    std::vector<float> tile_value{5.0f};
    std::vector<int32_t> node_child = std::vector<int32_t>(512, -1);
    std::vector<uint16_t> node_value = std::vector<uint16_t>(512, 0x4400);  // 4.0 as a half
    std::vector<uint8_t> d8;
    std::vector<uint16_t> d16;
    std::vector<float> offset, scale;
    GridView view;

    SmallGrid(int bits, std::mt19937& rng) {
        int nb = 0;
        for (int b = 0; b < 8; ++b)
            if (b != 7) node_child[((b >> 2) * 8 + ((b >> 1) & 1)) * 8 + (b & 1)] = nb++;
        std::uniform_int_distribution<int> code(0, bits == 8 ? 255 : 65535);
        std::uniform_real_distribution<float> off(-3.0f, 0.0f), sc(0.001f, 0.03f);
        for (int i = 0; i < 729 * nb; ++i) (bits == 8 ? d8.push_back(uint8_t(code(rng))) : d16.push_back(uint16_t(code(rng))));
        for (int b = 0; b < nb; ++b) offset.push_back(off(rng)), scale.push_back(sc(rng) * (bits == 8 ? 1.0f : 0.004f));
        view.resolution = 24, view.tiles = 1, view.n_nodes = 1, view.n_bricks = nb, view.bits = bits;
        view.voxel_size = 0.5;
        view.tile_child = tile_child.data(), view.tile_value = tile_value.data();
        view.node_child = node_child.data(), view.node_value = node_value.data();
        view.brick_data = bits == 8 ? static_cast<const void*>(d8.data()) : static_cast<const void*>(d16.data());
        view.brick_offset = offset.data(), view.brick_scale = scale.data();
    }
};

void test_value4(bool self_test) {
    std::mt19937 rng(11);
    std::string error;
    size_t lookups = 0, all_stored = 0;
    for (int bits : {8, 16}) {
        const SmallGrid grid(bits, rng);
        if (const std::string e = grid.view.validate(); !e.empty() && error.empty()) error = "the test grid: " + e;
        const Sampler s(grid.view);
        std::uniform_real_distribution<float> in(0.0f, 16.0f), wide(-2.0f, 26.0f), unit(0.0f, 1.0f);
        for (int trial = 0; trial < 20000 && error.empty(); ++trial) {
            float p[4][3];
            for (auto& q : p)
                for (float& x : q) {
                    x = trial % 3 == 0 ? wide(rng) : in(rng);    // most in node 0's bricks
                    if (unit(rng) < 0.1f) x = std::round(x);     // on cell and brick faces
                }
            if (trial % 97 == 0) p[trial % 4][trial % 3] = std::numeric_limits<float>::quiet_NaN();
            for (Interpolation interp : {Interpolation::Trilinear, Interpolation::Tetrahedral}) {
                float v[4];
                s.value4(p, interp, v);
                if (self_test && trial == 5) v[1] = std::nextafter(v[1], 1e9f);
                bool stored = true;
                for (int k = 0; k < 4; ++k) {
                    const float want = s.value(p[k], interp);
                    stored &= s.locate(p[k]).kind == RegionKind::Brick;
                    ++lookups;
                    if (std::memcmp(&want, &v[k], sizeof(float)) != 0 && error.empty())
                        error = fmt("value4 differs from value() at (%g, %g, %g): ", p[k][0], p[k][1], p[k][2]) +
                                fmt("%.9g against %.9g", v[k], want);
                }
                all_stored += stored;
            }
        }
    }
    if (self_test)
        report("value4", error.empty() ? "a value one ulp off went unnoticed" : "", "a value one ulp off caught");
    else
        report("value4", error, fmt("%g lookups bit for bit value()'s, %g quadruples all in stored bricks",
                                    double(lookups), double(all_stored)));
}

}  // namespace

int main(int argc, char** argv) {
    const bool self_test = argc > 1 && std::strcmp(argv[1], "--self-test") == 0;
    test_cell_solve(self_test);
    test_no_root(self_test);
    test_distance_transform_1d(self_test);
    test_squared_box_gaps(self_test);
    test_image_pool(self_test);
    test_value4(self_test);
    return g_failed ? 1 : 0;
}
