/// @file bake.cpp
/// @brief bake_sdf (bake.h): binning, the 8-lane distance kernel, winding-number signs, far field.
#include "sdfbake/bake.h"

#include "sdfbake/edt.h"
#include "sdfbake/winding.h"

#include <tbb/blocked_range.h>
#include <tbb/enumerable_thread_specific.h>
#include <tbb/parallel_for.h>
#include <tbb/parallel_sort.h>
#include <tbb/task_arena.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <chrono>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <thread>

namespace sdfbake {
namespace {

constexpr int kB = 8;            // cells per brick edge
constexpr int kS = 9;            // samples per brick edge
constexpr int kSamples = 729;    // samples per brick
constexpr int kGroups = 5;       // 2×2×2 lane groups per brick axis (samples 0 … 9, 9 = padding)
constexpr int kTile = 8;         // bricks per tile edge
constexpr double kHalfDiag = 0.8660254037844386;  // √3 / 2: a cell's centre-to-corner
constexpr int kFixBits = 18;     // crossing tests: vertices snapped to 2^-18 voxel
constexpr double kFix = double(1 << kFixBits);

using Clock = std::chrono::steady_clock;
double since(Clock::time_point t0) { return std::chrono::duration<double>(Clock::now() - t0).count(); }

// ---- the 8-lane point–triangle kernel ---------------------------------------------------------
// GCC vector extensions: one source, compiled for AVX2 and for the baseline ISA. Contraction
// into FMA is off for this file (CMakeLists.txt), so both paths round alike: the same bits.
typedef float v8f __attribute__((vector_size(32)));
typedef int32_t v8i __attribute__((vector_size(32)));

/// The samples of lane group g = (gx * 5 + gy) * 5 + gz: (2 gx + dx, 2 gy + dy, 2 gz + dz) with
/// lane (dx, dy, dz) = (l >> 2 & 1, l >> 1 & 1, l & 1). Compact groups let a face skip the
/// groups it cannot improve (see distance_kernel).
struct LaneTable {
    alignas(32) float x[125][8], y[125][8], z[125][8];
    LaneTable() {
        for (int g = 0; g < 125; ++g)
            for (int l = 0; l < 8; ++l)
                x[g][l] = float(2 * (g / 25) + (l >> 2 & 1)), y[g][l] = float(2 * (g / 5 % 5) + (l >> 1 & 1)),
                z[g][l] = float(2 * (g % 5) + (l & 1));
    }
};
const LaneTable kLanes;

/// One candidate face in brick-local voxel coordinates, with the groups it can reach.
struct LocalTri {
    float a[3], b[3], c[3];
    float box_lo[3], box_hi[3];  // the face's box
    int lo[3], hi[3];            // the lane groups within `clamp` of that box, per axis
};

#define SDF_ALWAYS_INLINE __attribute__((always_inline)) inline

SDF_ALWAYS_INLINE v8f splat(float s) { return v8f{s, s, s, s, s, s, s, s}; }
SDF_ALWAYS_INLINE v8f vmin(v8f a, v8f b) { return a < b ? a : b; }
SDF_ALWAYS_INLINE v8f vmax(v8f a, v8f b) { return a > b ? a : b; }

/// best2[f] = min(clamp², squared distance from sample f to the nearest of `tris`). A face visits
/// the lane groups within `clamp` of its box and skips those where the distance between the
/// boxes is no less than the group's largest lane: it cannot lower any lane there, so the result
/// does not depend on the order of the faces (callers sort them near to far, so most skip).
template <int Isa>
SDF_ALWAYS_INLINE void distance_kernel(const LocalTri* tris, int n, float clamp, float* best2) {
    v8f best[125];
    float worst[125];  // the largest lane of best[g]
    for (int g = 0; g < 125; ++g) best[g] = splat(clamp * clamp), worst[g] = clamp * clamp;
    const v8f zero = splat(0.0f), one = splat(1.0f);
    for (int t = 0; t < n; ++t) {
        const LocalTri& T = tris[t];
        float e0[3], e1[3], e2[3], ac[3], nrm[3], m0[3], m1[3], m2[3];
        for (int k = 0; k < 3; ++k)
            e0[k] = T.b[k] - T.a[k], e1[k] = T.c[k] - T.b[k], e2[k] = T.a[k] - T.c[k], ac[k] = T.c[k] - T.a[k];
        auto cross = [](const float* u, const float* w, float* o) {
            o[0] = u[1] * w[2] - u[2] * w[1], o[1] = u[2] * w[0] - u[0] * w[2], o[2] = u[0] * w[1] - u[1] * w[0];
        };
        cross(e0, ac, nrm);
        cross(nrm, e0, m0), cross(nrm, e1, m1), cross(nrm, e2, m2);  // point into the face
        const float nn = nrm[0] * nrm[0] + nrm[1] * nrm[1] + nrm[2] * nrm[2];
        auto inv = [](float s) { return s > 0 ? 1.0f / s : 0.0f; };  // zero-length edge: its vertex
        const float ie0 = inv(e0[0] * e0[0] + e0[1] * e0[1] + e0[2] * e0[2]);
        const float ie1 = inv(e1[0] * e1[0] + e1[1] * e1[1] + e1[2] * e1[2]);
        const float ie2 = inv(e2[0] * e2[0] + e2[1] * e2[1] + e2[2] * e2[2]);
        const float inn = inv(nn);
        const int32_t ok = nn > 0 ? -1 : 0;  // a degenerate face is its edges
        const v8i okv = v8i{ok, ok, ok, ok, ok, ok, ok, ok};
        auto gap = [](int g, float lo, float hi) {  // group [2g, 2g + 1] to [lo, hi]
            return std::max({lo - float(2 * g + 1), float(2 * g) - hi, 0.0f});
        };
        for (int gx = T.lo[0]; gx <= T.hi[0]; ++gx) {
            const float dx = gap(gx, T.box_lo[0], T.box_hi[0]);
            for (int gy = T.lo[1]; gy <= T.hi[1]; ++gy) {
                const float dy = gap(gy, T.box_lo[1], T.box_hi[1]);
                for (int gz = T.lo[2]; gz <= T.hi[2]; ++gz) {
                    const float dz = gap(gz, T.box_lo[2], T.box_hi[2]);
                    const int v = (gx * kGroups + gy) * kGroups + gz;
                    if (dx * dx + dy * dy + dz * dz >= worst[v]) continue;
                    const v8f px = *reinterpret_cast<const v8f*>(kLanes.x[v]);
                    const v8f py = *reinterpret_cast<const v8f*>(kLanes.y[v]);
                    const v8f pz = *reinterpret_cast<const v8f*>(kLanes.z[v]);
                    const v8f ax = px - T.a[0], ay = py - T.a[1], az = pz - T.a[2];
                    const v8f bx = px - T.b[0], by = py - T.b[1], bz = pz - T.b[2];
                    const v8f cx = px - T.c[0], cy = py - T.c[1], cz = pz - T.c[2];
                    v8f s = vmin(vmax((ax * e0[0] + ay * e0[1] + az * e0[2]) * ie0, zero), one);
                    v8f qx = ax - s * e0[0], qy = ay - s * e0[1], qz = az - s * e0[2];
                    v8f d = qx * qx + qy * qy + qz * qz;
                    s = vmin(vmax((bx * e1[0] + by * e1[1] + bz * e1[2]) * ie1, zero), one);
                    qx = bx - s * e1[0], qy = by - s * e1[1], qz = bz - s * e1[2];
                    d = vmin(d, qx * qx + qy * qy + qz * qz);
                    s = vmin(vmax((cx * e2[0] + cy * e2[1] + cz * e2[2]) * ie2, zero), one);
                    qx = cx - s * e2[0], qy = cy - s * e2[1], qz = cz - s * e2[2];
                    d = vmin(d, qx * qx + qy * qy + qz * qz);
                    const v8i inside = (ax * m0[0] + ay * m0[1] + az * m0[2] >= zero) &
                                       (bx * m1[0] + by * m1[1] + bz * m1[2] >= zero) &
                                       (cx * m2[0] + cy * m2[1] + cz * m2[2] >= zero) & okv;
                    const v8f pd = ax * nrm[0] + ay * nrm[1] + az * nrm[2];
                    d = inside ? pd * pd * inn : d;
                    v8f m = vmin(best[v], d);
                    best[v] = m;
                    m = vmax(m, __builtin_shuffle(m, v8i{4, 5, 6, 7, 0, 1, 2, 3}));
                    m = vmax(m, __builtin_shuffle(m, v8i{2, 3, 0, 1, 6, 7, 4, 5}));
                    m = vmax(m, __builtin_shuffle(m, v8i{1, 0, 3, 2, 5, 4, 7, 6}));
                    worst[v] = m[0];
                }
            }
        }
    }
    for (int g = 0; g < 125; ++g)
        for (int l = 0; l < 8; ++l) {
            const int x = 2 * (g / 25) + (l >> 2 & 1), y = 2 * (g / 5 % 5) + (l >> 1 & 1), z = 2 * (g % 5) + (l & 1);
            if (x < kS && y < kS && z < kS) best2[(x * kS + y) * kS + z] = best[g][l];
        }
}

void distances_portable(const LocalTri* tris, int n, float clamp, float* best2) {
    distance_kernel<0>(tris, n, clamp, best2);
}

__attribute__((target("avx2"))) void distances_avx2(const LocalTri* tris, int n, float clamp, float* best2) {
    distance_kernel<1>(tris, n, clamp, best2);
}

// ---- exact crossing counts along lattice lines (signs) ----------------------------------------
using i128 = __int128;

/// A face snapped to the fixed-point lattice, brick-local (units 2^-kFixBits voxel).
struct FixTri {
    int64_t v[3][3];
};

/// Owner of a point exactly on the directed edge a → b of a counter-clockwise triangle: the
/// triangle the point moves into under the perturbation (+1, +ε). Antisymmetric, so a point on
/// a shared edge or vertex belongs to exactly one face of a fan (the rasterization tie rule).
inline bool owns(int64_t au, int64_t av, int64_t bu, int64_t bv) { return bv < av || (bv == av && bu > au); }

/// One face's jumps along the lines parallel to `axis` (see line_jumps). `Wide` holds the edge
/// functions exactly: int64 while the face's coordinates stay below 2^29 (products below 2^61),
/// __int128 beyond.
template <typename Wide>
void face_jumps(const FixTri& t, int axis, int nu, int nv, int* jump) {
    const int au = (axis + 1) % 3, av = (axis + 2) % 3;
    const int64_t one = int64_t(1) << kFixBits;
    int64_t pu[3], pv[3], pa[3];
    for (int k = 0; k < 3; ++k) pu[k] = t.v[k][au], pv[k] = t.v[k][av], pa[k] = t.v[k][axis];
    const Wide area = Wide(pu[1] - pu[0]) * (pv[2] - pv[0]) - Wide(pu[2] - pu[0]) * (pv[1] - pv[0]);
    if (area == 0) return;  // parallel to the lines: no crossing under the perturbation
    // moving along +axis through a face whose normal has a positive axis component leaves its
    // back (inside): w drops by one
    const int delta = area > 0 ? -1 : 1;
    if (area < 0) std::swap(pu[1], pu[2]), std::swap(pv[1], pv[2]), std::swap(pa[1], pa[2]);
    const int64_t umin = std::min({pu[0], pu[1], pu[2]}), umax = std::max({pu[0], pu[1], pu[2]});
    const int64_t vmin_ = std::min({pv[0], pv[1], pv[2]}), vmax_ = std::max({pv[0], pv[1], pv[2]});
    auto ceil_div = [one](int64_t a) { return a >= 0 ? (a + one - 1) / one : -((-a) / one); };
    auto floor_div = [one](int64_t a) { return a >= 0 ? a / one : -((-a + one - 1) / one); };
    const int64_t u0 = std::max<int64_t>(ceil_div(umin), 0), u1 = std::min<int64_t>(floor_div(umax), nu - 1);
    const int64_t v0 = std::max<int64_t>(ceil_div(vmin_), 0), v1 = std::min<int64_t>(floor_div(vmax_), nv - 1);
    for (int64_t u = u0; u <= u1; ++u)
        for (int64_t v = v0; v <= v1; ++v) {
            const int64_t qu = u * one, qv = v * one;
            Wide e[3];  // e[k]: edge opposite vertex k, so e[k] / Σ e is k's barycentric weight
            bool in = true;
            for (int k = 0; k < 3 && in; ++k) {
                const int i = (k + 1) % 3, j = (k + 2) % 3;
                e[k] = Wide(pu[j] - pu[i]) * (qv - pv[i]) - Wide(pv[j] - pv[i]) * (qu - pu[i]);
                in = e[k] > 0 || (e[k] == 0 && owns(pu[i], pv[i], pu[j], pv[j]));
            }
            if (!in) continue;
            const double sum = double(e[0] + e[1] + e[2]);
            const double hit = (double(e[0]) * double(pa[0]) + double(e[1]) * double(pa[1]) +
                                double(e[2]) * double(pa[2])) / (sum * double(one));
            if (!(hit > 0) || hit > kB) continue;  // outside (0, 8]: not between two samples
            const int k = std::max(1, int(std::ceil(hit)));
            jump[(u * nv + v) * kS + k] += delta;
        }
}

/// Adds each face's jumps of the winding number along the lines parallel to `axis` through
/// the lattice points (u, v) with u in [0, nu), v in [0, nv) (u = axis + 1, v = axis + 2, cyclic):
/// jump[(u * nv + v) * 9 + k] += change of w from sample k − 1 to sample k (k = 1 … 8).
void line_jumps(const std::vector<FixTri>& tris, int axis, int nu, int nv, int* jump) {
    constexpr int64_t narrow = int64_t(1) << 29;
    for (const FixTri& t : tris) {
        int64_t m = 0;
        for (const auto& v : t.v) m = std::max({m, std::abs(v[0]), std::abs(v[1]), std::abs(v[2])});
        if (m < narrow) face_jumps<int64_t>(t, axis, nu, nv, jump);
        else face_jumps<i128>(t, axis, nu, nv, jump);
    }
}

/// Winding number at every sample from w0 at sample (0, 0, 0) plus the jumps along x at
/// (y, z) = (0, 0), along y at z = 0, along z everywhere. w[(x * 9 + y) * 9 + z].
void walk_winding(const std::vector<FixTri>& tris, double w0, double* w) {
    int jx[kS] = {}, jy[kS * kS] = {}, jz[kS * kS * kS] = {};
    line_jumps(tris, 0, 1, 1, jx);    // x-lines: (u, v) = (y, z) = (0, 0)
    line_jumps(tris, 1, 1, kS, jy);   // y-lines: (u, v) = (z, x), z = 0
    line_jumps(tris, 2, kS, kS, jz);  // z-lines: (u, v) = (x, y)
    for (int x = 0; x < kS; ++x) {
        const double wx = x == 0 ? w0 : w[((x - 1) * kS) * kS] + jx[x];
        w[(x * kS) * kS] = wx;
        for (int y = 1; y < kS; ++y) w[(x * kS + y) * kS] = w[(x * kS + y - 1) * kS] + jy[x * kS + y];
        for (int y = 0; y < kS; ++y)
            for (int z = 1; z < kS; ++z) w[(x * kS + y) * kS + z] = w[(x * kS + y) * kS + z - 1] + jz[(x * kS + y) * kS + z];
    }
}

// ---- small helpers -----------------------------------------------------------------------------
/// Opening angles of the tree's queries. Against libigl's exact winding number (near the
/// bunny's surface and around a sphere's hole, tests/test_bake.py) β = 3 errs by ≤ 0.03 and
/// β = 8 by ≤ 0.004, so each margin below is at least three times the error it guards.
constexpr double kBeta = 3.0, kBetaFine = 8.0;

/// w(p) > ½, asking the tree more exactly the closer its answer is to ½: β = 3 first, β = 8
/// within 0.1 of ½, and within 0.02 of ½ every face summed exactly.
bool winding_inside(const WindingTree& tree, const double p[3]) {
    double w = tree.winding(p, kBeta);
    if (std::fabs(w - 0.5) < 0.1) w = tree.winding(p, kBetaFine);
    if (std::fabs(w - 0.5) < 0.02) w = tree.exact(p);
    return w > 0.5;
}

float round_toward_zero(double v) {
    float f = float(v);
    if (std::fabs(double(f)) > std::fabs(v)) f = std::nextafter(f, 0.0f);
    return f;
}

struct EdgeKey {
    int64_t a, b;
    bool operator<(const EdgeKey& o) const { return a < o.a || (a == o.a && b < o.b); }
    bool operator==(const EdgeKey& o) const { return a == o.a && b == o.b; }
};

/// Per face: does it have an edge whose two orientations are not used equally often (vertices
/// welded by exact position)? Those are holes, open sheets, flipped patches' rims.
std::vector<uint8_t> boundary_faces(const double* V, int64_t nv, const int64_t* F, int64_t nf, int64_t& edges) {
    std::vector<int64_t> order(static_cast<size_t>(nv));
    for (int64_t i = 0; i < nv; ++i) order[size_t(i)] = i;
    auto less = [V](int64_t a, int64_t b) {
        for (int k = 0; k < 3; ++k)
            if (V[3 * a + k] != V[3 * b + k]) return V[3 * a + k] < V[3 * b + k];
        return a < b;
    };
    std::sort(order.begin(), order.end(), less);
    std::vector<int64_t> weld(static_cast<size_t>(nv));
    for (size_t i = 0; i < order.size(); ++i) {
        const int64_t v = order[i];
        const bool same = i > 0 && V[3 * v] == V[3 * order[i - 1]] && V[3 * v + 1] == V[3 * order[i - 1] + 1] &&
                          V[3 * v + 2] == V[3 * order[i - 1] + 2];
        weld[size_t(v)] = same ? weld[size_t(order[i - 1])] : v;
    }
    struct Use {
        EdgeKey key;
        int sign;
        int64_t face;
    };
    std::vector<Use> uses;
    uses.reserve(size_t(3 * nf));
    for (int64_t f = 0; f < nf; ++f)
        for (int k = 0; k < 3; ++k) {
            const int64_t a = weld[size_t(F[3 * f + k])], b = weld[size_t(F[3 * f + (k + 1) % 3])];
            if (a == b) continue;  // a collapsed edge bounds nothing
            uses.push_back(a < b ? Use{{a, b}, 1, f} : Use{{b, a}, -1, f});
        }
    tbb::parallel_sort(uses.begin(), uses.end(), [](const Use& p, const Use& q) {
        return p.key < q.key || (p.key == q.key && p.face < q.face);
    });
    std::vector<uint8_t> flag(size_t(nf), 0);
    edges = 0;
    for (size_t i = 0; i < uses.size();) {
        size_t j = i;
        int balance = 0;
        while (j < uses.size() && uses[j].key == uses[i].key) balance += uses[j++].sign;
        if (balance != 0) {
            ++edges;
            for (size_t k = i; k < j; ++k) flag[size_t(uses[k].face)] = 1;
        }
        i = j;
    }
    return flag;
}

}  // namespace

bool bake_has_avx2() { return __builtin_cpu_supports("avx2"); }

BakeResult bake_sdf(const double* V, int64_t nv, const int64_t* F, int64_t nf, const BakeParams& params) {
    const int N = params.resolution;
    if (N <= 0 || N % kB != 0 || N > 8192)
        throw std::invalid_argument("resolution must be a positive multiple of 8 (≤ 8192), got " + std::to_string(N));
    if (!(params.band_voxels > 0) || !std::isfinite(params.band_voxels))
        throw std::invalid_argument("band_voxels must be > 0");
    if (nf <= 0) throw std::invalid_argument("the mesh has no faces");
    if (nf >= (int64_t(1) << 31)) throw std::invalid_argument("more than 2^31 − 1 faces");
    for (int64_t i = 0; i < 3 * nf; ++i)
        if (F[i] < 0 || F[i] >= nv)
            throw std::invalid_argument("face " + std::to_string(i / 3) + " has vertex index " +
                                        std::to_string(F[i]) + " outside [0, " + std::to_string(nv) + ")");
    // the surface must lie in the grid: far-field bounds count only the surface in its bricks
    for (int64_t i = 0; i < 3 * nv; ++i)
        if (!std::isfinite(V[i]))
            throw std::invalid_argument("vertex " + std::to_string(i / 3) + " is not finite");
        else if (V[i] < 0 || V[i] > 1)
            throw std::invalid_argument("vertex " + std::to_string(i / 3) +
                                        " lies outside the canonical unit cube [0, 1]³");
    const bool avx2 = params.simd < 0 ? bake_has_avx2() : params.simd == 1;
    if (avx2 && !bake_has_avx2()) throw std::invalid_argument("simd: this CPU has no AVX2");
    const int threads = params.threads > 0 ? params.threads : int(std::max(1u, std::thread::hardware_concurrency()));
    tbb::task_arena arena(threads);

    BakeResult out;
    BakeStats& st = out.stats;
    st.threads = threads;
    st.simd = avx2 ? "avx2" : "portable";
    const int B = N / kB, T = (B + kTile - 1) / kTile;
    out.tiles = T;
    const double band = params.band_voxels;
    const double clamp = bake_clamp_voxels(band);
    st.clamp_voxels = clamp;
    const double far_step = std::max(band, params.far_min_step_voxels);
    const size_t nbricks = size_t(B) * B * B;
    auto brick_index = [B](int64_t x, int64_t y, int64_t z) { return (size_t(x) * B + size_t(y)) * B + size_t(z); };
    // Bricks are kept in file order (docs/FORMAT.md: node by node, x, y, z inside a node), so the
    // stored ones end up in place: key = tile index · 512 + index inside the tile.
    auto file_key = [T](int x, int y, int z) {
        const uint32_t tile = (uint32_t(x / kTile) * uint32_t(T) + uint32_t(y / kTile)) * uint32_t(T) + uint32_t(z / kTile);
        return tile << 9 | uint32_t(((x % kTile) * kTile + y % kTile) * kTile + z % kTile);
    };

    arena.execute([&] {
        // ==== prepare: voxel-unit positions, fixed-point copies, boundary faces, winding tree ====
        auto t0 = Clock::now();
        std::vector<double> Vv(size_t(3 * nv));
        std::vector<int64_t> Vfix(size_t(3 * nv));
        for (int64_t i = 0; i < 3 * nv; ++i) {
            Vv[size_t(i)] = V[i] * N;
            Vfix[size_t(i)] = int64_t(std::llround(Vv[size_t(i)] * kFix));
        }
        const std::vector<uint8_t> open_face = boundary_faces(V, nv, F, nf, st.boundary_edges);
        const WindingTree tree(Vv.data(), F, nf);
        st.seconds_prepare = since(t0);

        // ==== bin: (brick, face) pairs for faces within `clamp` of the brick's box ====
        t0 = Clock::now();
        tbb::enumerable_thread_specific<std::vector<uint64_t>> local_pairs;
        tbb::parallel_for(tbb::blocked_range<int64_t>(0, nf, 1024), [&](const tbb::blocked_range<int64_t>& r) {
            auto& pairs = local_pairs.local();
            for (int64_t f = r.begin(); f < r.end(); ++f) {
                const double* p[3] = {&Vv[size_t(3 * F[3 * f])], &Vv[size_t(3 * F[3 * f + 1])], &Vv[size_t(3 * F[3 * f + 2])]};
                int lo[3], hi[3];
                for (int ax = 0; ax < 3; ++ax) {
                    const double mn = std::min({p[0][ax], p[1][ax], p[2][ax]}) - clamp;
                    const double mx = std::max({p[0][ax], p[1][ax], p[2][ax]}) + clamp;
                    lo[ax] = std::max(0, int(std::ceil((mn - kB) / kB)));  // brick b spans [8b, 8b + 8]
                    hi[ax] = std::min(B - 1, int(std::floor(mx / kB)));
                }
                const double e1[3] = {p[1][0] - p[0][0], p[1][1] - p[0][1], p[1][2] - p[0][2]};
                const double e2[3] = {p[2][0] - p[0][0], p[2][1] - p[0][1], p[2][2] - p[0][2]};
                double n[3] = {e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]};
                const double len = std::sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
                const bool plane_test = len > 0;
                if (plane_test)
                    for (double& c : n) c /= len;
                const double reach = 0.5 * kB * (std::fabs(n[0]) + std::fabs(n[1]) + std::fabs(n[2]));
                for (int x = lo[0]; x <= hi[0]; ++x)
                    for (int y = lo[1]; y <= hi[1]; ++y)
                        for (int z = lo[2]; z <= hi[2]; ++z) {
                            if (plane_test) {  // the brick box's distance to the face's plane
                                const double c[3] = {kB * (x + 0.5) - p[0][0], kB * (y + 0.5) - p[0][1], kB * (z + 0.5) - p[0][2]};
                                if (std::fabs(c[0] * n[0] + c[1] * n[1] + c[2] * n[2]) - reach > clamp * (1 + 1e-9)) continue;
                            }
                            pairs.push_back(uint64_t(file_key(x, y, z)) << 32 | uint64_t(f));
                        }
            }
        });
        std::vector<uint64_t> pairs;
        size_t total = 0;
        for (const auto& v : local_pairs) total += v.size();
        pairs.reserve(total);
        for (auto& v : local_pairs) pairs.insert(pairs.end(), v.begin(), v.end()), std::vector<uint64_t>().swap(v);
        tbb::parallel_sort(pairs.begin(), pairs.end());
        st.candidate_pairs = int64_t(pairs.size());
        std::vector<size_t> cand_start;  // candidate brick c: pairs [cand_start[c], cand_start[c + 1])
        std::vector<uint32_t> cand_brick;
        for (size_t i = 0; i < pairs.size(); ++i)
            if (i == 0 || (pairs[i] >> 32) != (pairs[i - 1] >> 32)) {
                cand_start.push_back(i);
                cand_brick.push_back(uint32_t(pairs[i] >> 32));
            }
        cand_start.push_back(pairs.size());
        const size_t nc = cand_brick.size();
        st.bricks_candidate = int64_t(nc);
        auto coord_of = [T](uint32_t key, int c[3]) {
            const uint32_t tile = key >> 9, local = key & 511u;
            const uint32_t t[3] = {tile / (uint32_t(T) * T), (tile / uint32_t(T)) % uint32_t(T), tile % uint32_t(T)};
            const uint32_t l[3] = {local >> 6, (local >> 3) & 7u, local & 7u};
            for (int ax = 0; ax < 3; ++ax) c[ax] = int(kTile * t[ax] + l[ax]);
        };
        auto dense_of = [&](uint32_t key) {
            int c[3];
            coord_of(key, c);
            return brick_index(c[0], c[1], c[2]);
        };
        st.seconds_bin = since(t0);

        // ==== distances: every sample of every candidate brick ====
        t0 = Clock::now();
        std::vector<float> dist(nc * kSamples);  // unsigned, voxels, ≤ clamp
        struct KernelScratch {
            std::vector<LocalTri> tris, sorted;
            std::vector<std::pair<float, uint32_t>> keys;
        };
        tbb::enumerable_thread_specific<KernelScratch> local_scratch;
        const auto kernel = avx2 ? distances_avx2 : distances_portable;
        tbb::parallel_for(tbb::blocked_range<size_t>(0, nc, 4), [&](const tbb::blocked_range<size_t>& r) {
            KernelScratch& scratch = local_scratch.local();
            auto& tris = scratch.tris;
            auto& sorted = scratch.sorted;
            auto& keys = scratch.keys;
            for (size_t c = r.begin(); c < r.end(); ++c) {
                int bc[3];
                coord_of(cand_brick[c], bc);
                const double o[3] = {double(kB * bc[0]), double(kB * bc[1]), double(kB * bc[2])};
                tris.clear();
                keys.clear();
                for (size_t i = cand_start[c]; i < cand_start[c + 1]; ++i) {
                    const int64_t f = int64_t(pairs[i] & 0xffffffffu);
                    LocalTri t;
                    float* dst[3] = {t.a, t.b, t.c};
                    for (int k = 0; k < 3; ++k)
                        for (int ax = 0; ax < 3; ++ax) dst[k][ax] = float(Vv[size_t(3 * F[3 * f + k] + ax)] - o[ax]);
                    bool empty = false;
                    float centre_gap2 = 0;  // from the brick's centre to the face's box: the sort key
                    for (int ax = 0; ax < 3; ++ax) {
                        t.box_lo[ax] = std::min({t.a[ax], t.b[ax], t.c[ax]});
                        t.box_hi[ax] = std::max({t.a[ax], t.b[ax], t.c[ax]});
                        const int lo = std::max(0, int(std::ceil(t.box_lo[ax] - float(clamp))));
                        const int hi = std::min(kB, int(std::floor(t.box_hi[ax] + float(clamp))));
                        empty |= lo > hi;
                        t.lo[ax] = lo / 2, t.hi[ax] = hi / 2;
                        const float g = std::max({t.box_lo[ax] - 4.0f, 4.0f - t.box_hi[ax], 0.0f});
                        centre_gap2 += g * g;
                    }
                    if (!empty) keys.push_back({centre_gap2, uint32_t(tris.size())}), tris.push_back(t);
                }
                std::sort(keys.begin(), keys.end());
                sorted.clear();
                for (const auto& k : keys) sorted.push_back(tris[k.second]);
                float* d = &dist[c * kSamples];
                kernel(sorted.data(), int(sorted.size()), float(clamp), d);
                for (int s = 0; s < kSamples; ++s) d[s] = std::sqrt(d[s]);
            }
        });
        // a brick is stored when one of its points may be within the band: every point is within
        // √3/2 voxel of a sample, and d is 1-Lipschitz
        std::vector<float> cand_min(nc);
        std::vector<uint8_t> active(nc);
        for (size_t c = 0; c < nc; ++c) {
            const float* d = &dist[c * kSamples];
            cand_min[c] = *std::min_element(d, d + kSamples);
            active[c] = double(cand_min[c]) - kHalfDiag <= band;
        }
        st.seconds_distance = since(t0);

        // ==== signs: crossings inside bricks, winding numbers where they start ====
        t0 = Clock::now();
        std::vector<size_t> act;  // candidate indices of the stored bricks, in file order
        for (size_t c = 0; c < nc; ++c)
            if (active[c]) act.push_back(c);
        st.bricks_active = int64_t(act.size());
        std::vector<int32_t> act_of_brick(nbricks, -1);
        for (size_t ai = 0; ai < act.size(); ++ai) act_of_brick[dense_of(cand_brick[act[ai]])] = int32_t(ai);
        const bool closed = st.boundary_edges == 0;
        auto corner_sample = [](int k) { return ((k >> 2 & 1) * 8 * kS + (k >> 1 & 1) * 8) * kS + (k & 1) * 8; };
        // faces of a stored brick, snapped and brick-local; true if one has a boundary edge
        auto gather = [&](size_t c, const int bc[3], std::vector<FixTri>& fix) {
            bool open = false;
            fix.clear();
            const int64_t o[3] = {int64_t(kB * bc[0]) << kFixBits, int64_t(kB * bc[1]) << kFixBits, int64_t(kB * bc[2]) << kFixBits};
            for (size_t i = cand_start[c]; i < cand_start[c + 1]; ++i) {
                const int64_t f = int64_t(pairs[i] & 0xffffffffu);
                open |= open_face[size_t(f)] != 0;
                FixTri t;
                for (int k = 0; k < 3; ++k)
                    for (int ax = 0; ax < 3; ++ax) t.v[k][ax] = Vfix[size_t(3 * F[3 * f + k] + ax)] - o[ax];
                fix.push_back(t);
            }
            return open;
        };
        auto corner_point = [](const int bc[3], int k, double p[3]) {
            for (int ax = 0; ax < 3; ++ax) p[ax] = double(kB * (bc[ax] + (k >> (2 - ax) & 1)));
        };
        std::atomic<int64_t> corner_queries{0};
        // w at the brick's corner farthest from the surface, rounded to the integer it must be on
        // a closed mesh; false where that corner is on the surface or the tree is unsure
        auto anchor = [&](const int bc[3], const float* d, const double* rel, double& offset) {
            int far_k = 0;
            for (int k = 1; k < 8; ++k)
                if (d[corner_sample(k)] > d[corner_sample(far_k)]) far_k = k;
            double p[3];
            corner_point(bc, far_k, p);
            corner_queries.fetch_add(1, std::memory_order_relaxed);
            const double wk = tree.winding(p, kBeta) - rel[corner_sample(far_k)];
            offset = std::round(wk);
            return d[corner_sample(far_k)] > 0.01 && std::fabs(wk - offset) < 0.1;
        };
        // Closed meshes: w is an integer that changes only across faces, so the crossings carry it
        // from brick to brick (one tree query per connected set of stored bricks). offset[ai]:
        // w at sample 0 of the brick; known[ai] where it was carried consistently.
        std::vector<double> offset(act.size(), 0.0);
        std::vector<uint8_t> known(act.size(), 0);
        std::vector<int8_t> rel8;        // closed meshes: w − w(sample 0) of every sample
        std::vector<uint8_t> have_rel;   //   where it fitted
        if (closed) {
            std::vector<std::array<int16_t, 8>> corner_rel(act.size());
            rel8.resize(act.size() * kSamples);
            have_rel.assign(act.size(), 0);
            tbb::enumerable_thread_specific<std::vector<FixTri>> local_fix;
            tbb::parallel_for(tbb::blocked_range<size_t>(0, act.size(), 4), [&](const tbb::blocked_range<size_t>& r) {
                auto& fix = local_fix.local();
                double w[kSamples];
                for (size_t ai = r.begin(); ai < r.end(); ++ai) {
                    int bc[3];
                    coord_of(cand_brick[act[ai]], bc);
                    gather(act[ai], bc, fix);
                    walk_winding(fix, 0.0, w);
                    for (int k = 0; k < 8; ++k) corner_rel[ai][size_t(k)] = int16_t(w[corner_sample(k)]);
                    // kept for the signing pass when it fits a byte (it always does but for
                    // stacks of more than a hundred sheets)
                    bool fits = true;
                    for (int s = 0; s < kSamples; ++s) fits &= std::fabs(w[s]) <= 127;
                    if (fits)
                        for (int s = 0; s < kSamples; ++s) rel8[ai * kSamples + size_t(s)] = int8_t(w[s]);
                    have_rel[ai] = fits;
                }
            });
            std::vector<size_t> queue;
            bool consistent = true;
            for (size_t root = 0; root < act.size() && consistent; ++root) {
                if (known[root]) continue;
                int bc[3];
                coord_of(cand_brick[act[root]], bc);
                double rel[kSamples] = {};
                for (int k = 0; k < 8; ++k) rel[corner_sample(k)] = corner_rel[root][size_t(k)];
                if (!anchor(bc, &dist[act[root] * kSamples], rel, offset[root])) continue;  // left to the general path
                known[root] = 1;
                queue.assign(1, root);
                for (size_t qi = 0; qi < queue.size() && consistent; ++qi) {
                    const size_t ai = queue[qi];
                    coord_of(cand_brick[act[ai]], bc);
                    for (int dir = 0; dir < 6; ++dir) {
                        const int ax = dir >> 1, step = dir & 1 ? 1 : -1;
                        int nc3[3] = {bc[0], bc[1], bc[2]};
                        nc3[ax] += step;
                        if (nc3[ax] < 0 || nc3[ax] >= B) continue;
                        const int32_t nb = act_of_brick[brick_index(nc3[0], nc3[1], nc3[2])];
                        if (nb < 0) continue;
                        // the shared corner: (bit ax set in the lower brick) = (corner 0 of the upper)
                        const int bit = 1 << (2 - ax);
                        const int k_here = step > 0 ? bit : 0, k_there = step > 0 ? 0 : bit;
                        const double want = offset[ai] + corner_rel[ai][size_t(k_here)] - corner_rel[size_t(nb)][size_t(k_there)];
                        if (known[size_t(nb)]) {
                            consistent = offset[size_t(nb)] == want;
                        } else {
                            known[size_t(nb)] = 1;
                            offset[size_t(nb)] = want;
                            queue.push_back(size_t(nb));
                        }
                        if (!consistent) break;
                    }
                }
            }
            if (!consistent) std::fill(known.begin(), known.end(), 0);  // every brick on its own
        }
        std::vector<uint8_t> fallback(act.size());
        std::vector<int64_t> fallback_queries(act.size());
        tbb::enumerable_thread_specific<std::vector<FixTri>> local_fix;
        tbb::parallel_for(tbb::blocked_range<size_t>(0, act.size(), 2), [&](const tbb::blocked_range<size_t>& r) {
            auto& fix = local_fix.local();
            double w[kSamples];
            for (size_t ai = r.begin(); ai < r.end(); ++ai) {
                const size_t c = act[ai];
                int bc[3];
                coord_of(cand_brick[c], bc);
                float d[kSamples];
                std::copy_n(&dist[c * kSamples], kSamples, d);
                const bool reuse = closed && known[ai] && have_rel[ai];
                const bool open = !reuse && gather(c, bc, fix);
                bool ok = !open;
                if (ok) {
                    if (reuse)  // w − w(sample 0), walked in the carrying pass
                        for (int s = 0; s < kSamples; ++s) w[s] = rel8[ai * kSamples + size_t(s)];
                    else
                        walk_winding(fix, 0.0, w);
                    double w0 = offset[ai];
                    ok = known[ai] || anchor(bc, d, w, w0);
                    // without a carried offset, every corner off the surface must agree with the tree
                    for (int k = 0; k < 8 && ok && !known[ai]; ++k) {
                        const int s = corner_sample(k);
                        if (d[s] <= 0.01) continue;
                        double p[3];
                        corner_point(bc, k, p);
                        corner_queries.fetch_add(1, std::memory_order_relaxed);
                        ok = std::fabs(w0 + w[s] - tree.winding(p, kBeta)) < 0.1;
                    }
                    if (ok)
                        for (int s = 0; s < kSamples; ++s) w[s] += w0;
                }
                if (!ok) {  // near a hole, an open sheet or a flipped patch: the tree per sample
                    fallback[ai] = 1;
                    for (int s = 0; s < kSamples; ++s) {
                        if (d[s] == 0) {
                            w[s] = 0;
                            continue;
                        }
                        const double p[3] = {double(kB * bc[0] + s / 81), double(kB * bc[1] + (s / 9) % 9), double(kB * bc[2] + s % 9)};
                        w[s] = winding_inside(tree, p) ? 1.0 : 0.0;
                        ++fallback_queries[ai];
                    }
                }
                float* outv = &dist[c * kSamples];  // signed, canonical units, in place
                for (int s = 0; s < kSamples; ++s) {
                    const double v = double(d[s]) / N;
                    outv[s] = float(w[s] > 0.5 ? -v : v);
                }
            }
        });
        for (size_t ai = 0; ai < act.size(); ++ai) {
            st.bricks_sign_fallback += fallback[ai];
            st.sample_queries += fallback_queries[ai];
        }
        st.corner_queries = corner_queries.load();
        st.seconds_sign = since(t0);

        // ==== far field: bounds from the candidate lists and the brick-lattice gaps ====
        t0 = Clock::now();
        std::vector<uint8_t> mask(nbricks, 0);
        std::vector<float> local_bound(nbricks, float(clamp));  // voxels; no face within clamp
        for (size_t c = 0; c < nc; ++c) {
            if (active[c]) mask[dense_of(cand_brick[c])] = 1;
            else local_bound[dense_of(cand_brick[c])] = float(double(cand_min[c]) - kHalfDiag);
        }
        const std::vector<double> gap2 = squared_box_gaps(mask, B);
        auto bound_of = [&](size_t b) {  // voxels; every point of the brick is at least this far
            return std::max(double(local_bound[b]), kB * std::sqrt(gap2[b]) * (1 - 1e-7));
        };
        std::atomic<int64_t> far_queries{0};
        auto centre_inside = [&](const double p[3]) {
            far_queries.fetch_add(1, std::memory_order_relaxed);
            return winding_inside(tree, p);
        };
        // tiles: a node when it holds a stored brick, a bound under far_step, or (open meshes) sides
        // that differ between its bricks; else one far value
        const size_t ntiles = size_t(T) * T * T;
        out.tile_child.assign(ntiles, -1);
        out.tile_value.assign(ntiles, 0.0f);
        std::vector<uint8_t> tile_active(ntiles, 0);
        for (size_t c : act) tile_active[cand_brick[c] >> 9] = 1;
        std::vector<int8_t> tile_side(ntiles, 0);  // far tiles: −1 inside, +1 outside
        std::vector<double> tile_bound(ntiles, 0);
        std::vector<uint8_t> tile_far(ntiles, 0);
        tbb::parallel_for(size_t(0), ntiles, [&](size_t t) {
            if (tile_active[t]) return;
            const int tx = int(t / (size_t(T) * T)), ty = int((t / size_t(T)) % size_t(T)), tz = int(t % size_t(T));
            double lo = std::numeric_limits<double>::infinity();
            for (int i = 0; i < kTile && kTile * tx + i < B; ++i)
                for (int j = 0; j < kTile && kTile * ty + j < B; ++j)
                    for (int k = 0; k < kTile && kTile * tz + k < B; ++k)
                        lo = std::min(lo, bound_of(brick_index(kTile * tx + i, kTile * ty + j, kTile * tz + k)));
            if (!(lo >= far_step && lo > band)) return;
            const double half = 0.5 * kB * kTile;
            const double pc[3] = {std::min(kB * kTile * tx + half, 0.5 * (kB * kTile * tx + N)),
                                  std::min(kB * kTile * ty + half, 0.5 * (kB * kTile * ty + N)),
                                  std::min(kB * kTile * tz + half, 0.5 * (kB * kTile * tz + N))};
            const bool inside = centre_inside(pc);
            if (!closed) {  // the winding number may cross ½ away from the surface (holes)
                for (int i = 0; i < kTile && kTile * tx + i < B; ++i)
                    for (int j = 0; j < kTile && kTile * ty + j < B; ++j)
                        for (int k = 0; k < kTile && kTile * tz + k < B; ++k) {
                            const double p[3] = {kB * (kTile * tx + i + 0.5), kB * (kTile * ty + j + 0.5), kB * (kTile * tz + k + 0.5)};
                            if (centre_inside(p) != inside) return;
                        }
            }
            tile_far[t] = 1;
            tile_side[t] = inside ? -1 : 1;
            tile_bound[t] = lo;
        });
        int32_t nodes = 0;
        for (size_t t = 0; t < ntiles; ++t) {
            if (tile_far[t]) {
                out.tile_value[t] = round_toward_zero(tile_side[t] * tile_bound[t] / N);
                ++st.tiles_far;
            } else {
                out.tile_child[t] = nodes++;
            }
        }
        st.tiles_node = nodes;
        out.node_coord.resize(size_t(nodes) * 3);
        out.node_child.assign(size_t(nodes) * 512, -1);
        out.node_value.assign(size_t(nodes) * 512, std::numeric_limits<float>::infinity());
        // stored bricks in node order, then x, y, z inside the node (docs/FORMAT.md)
        std::vector<size_t> far_slot, far_brick;  // far bricks of node tiles: their slot and brick
        std::vector<std::array<int16_t, 3>> far_xyz;  //   and its coordinates
        for (size_t t = 0; t < ntiles; ++t) {
            const int32_t node = out.tile_child[t];
            if (node < 0) continue;
            const int tx = int(t / (size_t(T) * T)), ty = int((t / size_t(T)) % size_t(T)), tz = int(t % size_t(T));
            out.node_coord[3 * size_t(node)] = tx, out.node_coord[3 * size_t(node) + 1] = ty, out.node_coord[3 * size_t(node) + 2] = tz;
            for (int i = 0; i < kTile; ++i)
                for (int j = 0; j < kTile; ++j)
                    for (int k = 0; k < kTile; ++k) {
                        const int bx = kTile * tx + i, by = kTile * ty + j, bz = kTile * tz + k;
                        const size_t slot = size_t(node) * 512 + size_t((i * kTile + j) * kTile + k);
                        if (bx >= B || by >= B || bz >= B) continue;  // outside the grid: +inf
                        const size_t b = brick_index(bx, by, bz);
                        if (act_of_brick[b] >= 0) {  // stored bricks are numbered in this order
                            out.node_child[slot] = act_of_brick[b];
                            out.node_value[slot] = 0.0f;
                        } else {
                            far_slot.push_back(slot);
                            far_brick.push_back(b);
                            far_xyz.push_back({int16_t(bx), int16_t(by), int16_t(bz)});
                        }
                    }
        }
        // far bricks of node tiles: their bound and side. On a closed mesh w is constant on the
        // surface-free union of far bricks, so a side spreads from the stored brick samples on a
        // shared face (|d| > band there) through face-adjacent far bricks; the rest (and every far
        // brick of an open mesh) take the winding number at their centre.
        std::vector<int8_t> far_side(far_brick.size(), 0);
        if (closed) {
            std::vector<int32_t> far_of_brick(nbricks, -1);
            for (size_t i = 0; i < far_brick.size(); ++i) far_of_brick[far_brick[i]] = int32_t(i);
            std::vector<size_t> queue;
            const size_t step[3] = {size_t(B) * B, size_t(B), 1};
            auto neighbour = [&](size_t i, int dir, size_t& nbidx) {  // of far brick i, across face dir
                const int ax = dir >> 1, c = far_xyz[i][size_t(ax)] + (dir & 1 ? 1 : -1);
                if (c < 0 || c >= B) return false;
                nbidx = dir & 1 ? far_brick[i] + step[ax] : far_brick[i] - step[ax];
                return true;
            };
            for (size_t i = 0; i < far_brick.size(); ++i)
                for (int dir = 0; dir < 6 && !far_side[i]; ++dir) {
                    size_t nbidx;
                    if (!neighbour(i, dir, nbidx) || act_of_brick[nbidx] < 0) continue;
                    int loc[3] = {4, 4, 4};
                    loc[dir >> 1] = dir & 1 ? 0 : 8;  // the stored brick's face that touches this one
                    const float v = dist[act[size_t(act_of_brick[nbidx])] * kSamples + size_t((loc[0] * kS + loc[1]) * kS + loc[2])];
                    far_side[i] = v < 0 ? -1 : 1;
                    queue.push_back(i);
                }
            for (size_t qi = 0; qi < queue.size(); ++qi)
                for (int dir = 0; dir < 6; ++dir) {
                    size_t nbidx;
                    if (!neighbour(queue[qi], dir, nbidx)) continue;
                    const int32_t j = far_of_brick[nbidx];
                    if (j < 0 || far_side[size_t(j)]) continue;
                    far_side[size_t(j)] = far_side[queue[qi]];
                    queue.push_back(size_t(j));
                }
        }
        tbb::parallel_for(size_t(0), far_brick.size(), [&](size_t i) {
            const size_t b = far_brick[i];
            const double p[3] = {kB * (double(b / (size_t(B) * B)) + 0.5), kB * (double((b / size_t(B)) % size_t(B)) + 0.5),
                                 kB * (double(b % size_t(B)) + 0.5)};
            const double v = bound_of(b) / N;
            const bool inside = far_side[i] ? far_side[i] < 0 : centre_inside(p);
            out.node_value[far_slot[i]] = round_toward_zero(inside ? -v : v);
        });
        st.far_queries = far_queries.load();
        st.bricks_far = int64_t(far_brick.size());
        // the stored bricks' samples, moved forward over the candidates that were not stored
        out.brick_coord.resize(act.size() * 3);
        for (size_t ai = 0; ai < act.size(); ++ai) {
            if (act[ai] != ai) std::copy_n(&dist[act[ai] * kSamples], kSamples, &dist[ai * kSamples]);
            int bc[3];
            coord_of(cand_brick[act[ai]], bc);
            for (int ax = 0; ax < 3; ++ax) out.brick_coord[3 * ai + size_t(ax)] = bc[ax];
        }
        dist.resize(act.size() * kSamples);
        out.brick_values = std::move(dist);
        st.seconds_far = since(t0);
    });
    return out;
}

}  // namespace sdfbake
