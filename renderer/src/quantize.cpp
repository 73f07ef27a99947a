/// @file quantize.cpp
/// @brief quantize_bricks (quantize.h). Compiled without FP contraction, so that every
///        operation rounds as numpy's does (the reference in tests/quantize_reference.py).
#include "sdfbake/quantize.h"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <tbb/task_arena.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <thread>
#include <vector>

namespace sdfbake {
namespace {

constexpr int kS = 9, kN = 729;
constexpr double kConditionedSlope = 0.5;  // |Δd| ≥ h/2 along the edge: within 60° of the normal

/// Round to nearest, ties to even (numpy's rint) without a libm call: adding and subtracting
/// 1.5 · 2^52 leaves the integer part for |v| < 2^51 under the default rounding mode.
inline double rint_even(double v) {
    constexpr double magic = 6755399441055744.0;
    return std::fabs(v) < 2251799813685248.0 ? (v + magic) - magic : v;
}

template <typename In, typename Code>
void quantize_one(const In* in, double multiplier, double h, int code_max, Code* codes, float& offset_out,
                  float& scale_out, QuantStats& st) {
    double x[kN], deq[kN];
    double lo = std::numeric_limits<double>::infinity(), hi = -lo;
    for (int s = 0; s < kN; ++s) {
        x[s] = double(in[s]) * multiplier;
        lo = std::min(lo, x[s]), hi = std::max(hi, x[s]);
    }
    const double step = (hi - lo) / double(code_max - 1);
    const bool flat = step == 0;
    const double k = flat ? 0.0 : std::ceil(-lo / step - 0.5);
    float offset = float(flat ? lo : -(k + 0.5) * step);
    if (double(offset) > lo) offset = std::nextafter(offset, -std::numeric_limits<float>::infinity());
    const double off64 = offset;
    float scale = float(flat ? 0.0 : step);
    for (int i = 0; i < 8 && off64 + double(scale) * code_max < hi; ++i)
        scale = std::nextafter(scale, std::numeric_limits<float>::infinity());
    const double sc64 = scale;
    for (int s = 0; s < kN; ++s) {
        double c = sc64 > 0 ? rint_even((x[s] - off64) / sc64) : 0.0;
        c = std::min(std::max(c, 0.0), double(code_max));
        int64_t q = int64_t(c);
        for (int i = 0; i < 4; ++i) {  // a code of the wrong sign moves toward its side
            const double d = off64 + sc64 * double(q);
            const bool up = !(x[s] < 0) && d < 0, down = x[s] < 0 && !(d < 0);
            if (!up && !down) break;
            ++st.fixes;
            q = std::min<int64_t>(std::max<int64_t>(q + (up ? 1 : -1), 0), code_max);
        }
        codes[s] = Code(q);
        deq[s] = off64 + sc64 * double(q);
        const double err = std::fabs(deq[s] - x[s]) / h;
        st.max_err = std::max(st.max_err, err);
        st.sum_sq += err * err;
        st.sign_errors += (x[s] < 0) != (deq[s] < 0);
    }
    st.samples += kN;
    st.flat += scale == 0;
    offset_out = offset, scale_out = scale;
    const int stride[3] = {kS * kS, kS, 1};
    for (int axis = 0; axis < 3; ++axis)
        for (int i = 0; i < kS; ++i)
            for (int j = 0; j < kS; ++j)
                for (int k = 0; k < kS; ++k) {
                    const int coord[3] = {i, j, k};
                    if (coord[axis] == kS - 1) continue;
                    const int s0 = (i * kS + j) * kS + k, t = s0 + stride[axis];
                    const double a0 = x[s0], a1 = x[t];
                    if ((a0 < 0) == (a1 < 0)) continue;
                    const double b0 = deq[s0], b1 = deq[t];
                    const double shift = std::fabs(b0 / (b0 - b1) - a0 / (a0 - a1));  // edge lengths
                    const double slope = std::fabs(a1 - a0) / h;
                    ++st.edges;
                    st.shift_edge_all = std::max(st.shift_edge_all, shift);
                    st.shift_normal = std::max(st.shift_normal, shift * slope);
                    if (slope >= kConditionedSlope) st.shift_edge = std::max(st.shift_edge, shift);
                }
}

}  // namespace

template <typename In, typename Code>
QuantStats quantize_bricks(const In* values, int64_t nb, double multiplier, double h, int code_max, Code* codes,
                           float* offset, float* scale, int threads) {
    std::vector<QuantStats> part(size_t(std::max<int64_t>(nb, 0)));
    const int n_threads = threads > 0 ? threads : int(std::max(1u, std::thread::hardware_concurrency()));
    tbb::task_arena arena(n_threads);
    arena.execute([&] {
        tbb::parallel_for(tbb::blocked_range<int64_t>(0, nb, 16), [&](const tbb::blocked_range<int64_t>& r) {
            for (int64_t b = r.begin(); b < r.end(); ++b)
                quantize_one(values + b * kN, multiplier, h, code_max, codes + b * kN, offset[b], scale[b],
                             part[size_t(b)]);
        });
    });
    QuantStats st;  // reduced in brick order: the same sums on any number of threads
    for (const QuantStats& p : part) {
        st.max_err = std::max(st.max_err, p.max_err);
        st.sum_sq += p.sum_sq;
        st.samples += p.samples;
        st.shift_normal = std::max(st.shift_normal, p.shift_normal);
        st.shift_edge = std::max(st.shift_edge, p.shift_edge);
        st.shift_edge_all = std::max(st.shift_edge_all, p.shift_edge_all);
        st.edges += p.edges, st.fixes += p.fixes, st.sign_errors += p.sign_errors, st.flat += p.flat;
    }
    return st;
}

template QuantStats quantize_bricks<float, uint8_t>(const float*, int64_t, double, double, int, uint8_t*, float*,
                                                    float*, int);
template QuantStats quantize_bricks<float, uint16_t>(const float*, int64_t, double, double, int, uint16_t*, float*,
                                                     float*, int);
template QuantStats quantize_bricks<double, uint8_t>(const double*, int64_t, double, double, int, uint8_t*, float*,
                                                     float*, int);
template QuantStats quantize_bricks<double, uint16_t>(const double*, int64_t, double, double, int, uint16_t*,
                                                      float*, float*, int);

}  // namespace sdfbake
