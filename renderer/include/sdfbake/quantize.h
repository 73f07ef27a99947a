/// @file quantize.h
/// @brief Per-brick affine quantization of exact samples (the tile stage's core, docs/FORMAT.md)
///        and the measured errors it reports.
///
/// @details Each brick's samples `x` map to codes `q` with `x ≈ offset + scale · q`. The code
/// lattice puts zero half-way between two codes, so rounding to the nearest code keeps every
/// sample's sign and errs by at most scale / 2; where float32 rounding of the map moves that
/// boundary off zero, a code of the wrong sign moves one code toward its side. The statistics
/// (max and RMS error, how far the zero crossing of each sign-change cell edge moved) are
/// measured on the dequantized values. tests/quantize_reference.py is the numpy statement of
/// the same arithmetic, which this file reproduces bit for bit.
#pragma once

#include <cstdint>

namespace sdfbake {

struct QuantStats {
    double max_err = 0, sum_sq = 0;  ///< voxels, over all samples
    int64_t samples = 0;
    double shift_normal = 0;    ///< max |Δt| · |Δd| / h over sign-change edges (voxels)
    double shift_edge = 0;      ///< max |Δt| over those edges within 60° of the normal
    double shift_edge_all = 0;  ///< max |Δt| over all sign-change edges
    int64_t edges = 0, fixes = 0, sign_errors = 0, flat = 0;
};

/// values: (nb, 729) samples (float or double), multiplied by `multiplier` (canonical → world)
/// in double; h: voxel size (world); codes: (nb, 729) of uint8 (bits 8) or uint16 (bits 16).
template <typename In, typename Code>
QuantStats quantize_bricks(const In* values, int64_t nb, double multiplier, double h, int code_max,
                           Code* codes, float* offset, float* scale, int threads);

}  // namespace sdfbake
