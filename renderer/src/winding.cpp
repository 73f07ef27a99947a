/// @file winding.cpp
/// @brief WindingTree: build (median splits), moments and queries (see winding.h).
#include "sdfbake/winding.h"

#include <algorithm>
#include <cmath>
#include <numeric>

namespace sdfbake {
namespace {

constexpr int kLeafFaces = 8;
constexpr double kInv4Pi = 0.25 / 3.14159265358979323846;

/// ½ (b − a) × (c − a) of the face t = (a, b, c) (9 doubles): its area times its unit normal.
void area_vector(const double* t, double fn[3]) {
    const double e1[3] = {t[3] - t[0], t[4] - t[1], t[5] - t[2]};
    const double e2[3] = {t[6] - t[0], t[7] - t[1], t[8] - t[2]};
    fn[0] = 0.5 * (e1[1] * e2[2] - e1[2] * e2[1]);
    fn[1] = 0.5 * (e1[2] * e2[0] - e1[0] * e2[2]);
    fn[2] = 0.5 * (e1[0] * e2[1] - e1[1] * e2[0]);
}

}  // namespace

double triangle_winding(const double a[3], const double b[3], const double c[3], const double p[3]) {
    const double x[3] = {a[0] - p[0], a[1] - p[1], a[2] - p[2]};
    const double y[3] = {b[0] - p[0], b[1] - p[1], b[2] - p[2]};
    const double z[3] = {c[0] - p[0], c[1] - p[1], c[2] - p[2]};
    const double lx = std::sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2]);
    const double ly = std::sqrt(y[0] * y[0] + y[1] * y[1] + y[2] * y[2]);
    const double lz = std::sqrt(z[0] * z[0] + z[1] * z[1] + z[2] * z[2]);
    const double det = x[0] * (y[1] * z[2] - y[2] * z[1]) - x[1] * (y[0] * z[2] - y[2] * z[0]) +
                       x[2] * (y[0] * z[1] - y[1] * z[0]);
    const double xy = x[0] * y[0] + x[1] * y[1] + x[2] * y[2];
    const double xz = x[0] * z[0] + x[1] * z[1] + x[2] * z[2];
    const double yz = y[0] * z[0] + y[1] * z[1] + y[2] * z[2];
    const double den = lx * ly * lz + xy * lz + xz * ly + yz * lx;
    if (det == 0 && den <= 0) return 0;  // p on the triangle (or its plane behind an edge)
    return 2.0 * std::atan2(det, den) * kInv4Pi;
}

WindingTree::WindingTree(const double* V, const int64_t* F, int64_t nf) {
    std::vector<double> centroid(size_t(nf) * 3);
    for (int64_t f = 0; f < nf; ++f)
        for (int ax = 0; ax < 3; ++ax) {
            double s = 0;
            for (int k = 0; k < 3; ++k) s += V[F[3 * f + k] * 3 + ax];
            centroid[3 * f + ax] = s / 3.0;
        }
    std::vector<int32_t> order(static_cast<size_t>(nf));
    std::iota(order.begin(), order.end(), 0);
    nodes_.reserve(size_t(2 * nf / kLeafFaces + 2));
    if (nf == 0) return;
    build(0, int(nf), order, centroid);
    tri_.resize(size_t(nf) * 9);  // faces in leaf order: a leaf reads one contiguous run
    for (int64_t i = 0; i < nf; ++i)
        for (int k = 0; k < 3; ++k)
            for (int ax = 0; ax < 3; ++ax) tri_[9 * i + 3 * k + ax] = V[F[3 * order[size_t(i)] + k] * 3 + ax];
    moments(0);
}

int WindingTree::build(int first, int count, std::vector<int32_t>& order, const std::vector<double>& centroid) {
    const int id = int(nodes_.size());
    nodes_.push_back(Node{});
    nodes_[size_t(id)].first = first;
    nodes_[size_t(id)].count = count;
    if (count <= kLeafFaces) return id;
    double lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
    for (int i = first; i < first + count; ++i)
        for (int ax = 0; ax < 3; ++ax) {
            lo[ax] = std::min(lo[ax], centroid[3 * size_t(order[size_t(i)]) + ax]);
            hi[ax] = std::max(hi[ax], centroid[3 * size_t(order[size_t(i)]) + ax]);
        }
    int axis = 0;
    for (int ax = 1; ax < 3; ++ax)
        if (hi[ax] - lo[ax] > hi[axis] - lo[axis]) axis = ax;
    const int half = count / 2;
    // ties broken by face index: the tree does not depend on the selection's luck
    std::nth_element(order.begin() + first, order.begin() + first + half, order.begin() + first + count,
                     [&](int32_t a, int32_t b) {
                         const double ca = centroid[3 * size_t(a) + axis], cb = centroid[3 * size_t(b) + axis];
                         return ca < cb || (ca == cb && a < b);
                     });
    const int l = build(first, half, order, centroid);
    const int r = build(first + half, count - half, order, centroid);
    nodes_[size_t(id)].left = l;
    nodes_[size_t(id)].right = r;
    return id;
}

void WindingTree::moments(int id) {
    Node& nd = nodes_[size_t(id)];
    double n[3] = {0, 0, 0}, c[3] = {0, 0, 0}, area = 0;
    for (int f = nd.first; f < nd.first + nd.count; ++f) {
        const double* t = &tri_[9 * size_t(f)];
        double fn[3];
        area_vector(t, fn);
        const double a = std::sqrt(fn[0] * fn[0] + fn[1] * fn[1] + fn[2] * fn[2]);
        for (int ax = 0; ax < 3; ++ax) {
            n[ax] += fn[ax];
            c[ax] += a * (t[ax] + t[3 + ax] + t[6 + ax]) / 3.0;
        }
        area += a;
    }
    for (int ax = 0; ax < 3; ++ax) {
        nd.n[ax] = n[ax];
        if (area > 0) {
            nd.c[ax] = c[ax] / area;
        } else {  // every face degenerate: the vertex mean
            double s = 0;
            for (int f = nd.first; f < nd.first + nd.count; ++f)
                for (int k = 0; k < 3; ++k) s += tri_[9 * size_t(f) + 3 * k + ax];
            nd.c[ax] = s / (3.0 * nd.count);
        }
    }
    for (double& v : nd.m) v = 0;
    for (int f = nd.first; f < nd.first + nd.count; ++f) {
        const double* t = &tri_[9 * size_t(f)];
        double fn[3];
        area_vector(t, fn);
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j) nd.m[3 * i + j] += fn[i] * ((t[j] + t[3 + j] + t[6 + j]) / 3.0 - nd.c[j]);
    }
    double r2 = 0;
    for (int f = nd.first; f < nd.first + nd.count; ++f)
        for (int k = 0; k < 3; ++k) {
            const double* v = &tri_[9 * size_t(f) + 3 * k];
            const double d[3] = {v[0] - nd.c[0], v[1] - nd.c[1], v[2] - nd.c[2]};
            r2 = std::max(r2, d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
        }
    nd.r2 = r2;
    if (nd.left >= 0) {
        moments(nd.left);
        moments(nodes_[size_t(id)].right);
    }
}

double WindingTree::winding(const double p[3], double beta) const {
    if (nodes_.empty()) return 0;
    const double b2 = beta * beta;
    double far = 0, near = 0;
    int stack[128];
    int top = 0;
    stack[top++] = 0;
    while (top > 0) {
        const Node& nd = nodes_[size_t(stack[--top])];
        const double d[3] = {nd.c[0] - p[0], nd.c[1] - p[1], nd.c[2] - p[2]};
        const double d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
        if (d2 > b2 * nd.r2) {
            const double inv_r = 1.0 / std::sqrt(d2), inv_r3 = inv_r / d2;
            const double* m = nd.m;
            const double rmr = d[0] * (m[0] * d[0] + m[1] * d[1] + m[2] * d[2]) +
                               d[1] * (m[3] * d[0] + m[4] * d[1] + m[5] * d[2]) +
                               d[2] * (m[6] * d[0] + m[7] * d[1] + m[8] * d[2]);
            far += (nd.n[0] * d[0] + nd.n[1] * d[1] + nd.n[2] * d[2]) * inv_r3 +
                   (m[0] + m[4] + m[8]) * inv_r3 - 3.0 * rmr * inv_r3 / d2;
        } else if (nd.left < 0) {
            for (int f = nd.first; f < nd.first + nd.count; ++f) {
                const double* t = &tri_[9 * size_t(f)];
                near += triangle_winding(t, t + 3, t + 6, p);
            }
        } else {
            stack[top++] = nd.right;
            stack[top++] = nd.left;
        }
    }
    return near + far * kInv4Pi;
}

double WindingTree::exact(const double p[3]) const {
    double w = 0;
    for (size_t f = 0; f < tri_.size() / 9; ++f) {
        const double* t = &tri_[9 * f];
        w += triangle_winding(t, t + 3, t + 6, p);
    }
    return w;
}

}  // namespace sdfbake
