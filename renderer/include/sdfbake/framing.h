/// @file framing.h
/// @brief The turntable's framing input (renderer/turntable.py `surface_hull`): the lattice
///        samples near the surface, reduced to what their convex hull needs.
#pragma once

#include <cstdint>
#include <vector>

#include "sdfbake/grid.h"

namespace sdfbake {

/// Lattice points (i, j, k), voxel units, of every sample of a stored brick of scale > 0 whose
/// value offset + scale · code (world units, double) lies in [lo, hi] — the same integer code
/// bounds as pipeline/grid.py `codes_in_range` — reduced to the lowest and highest along z of
/// each (x, y) column, then along x of each (y, z) column, then along y of each (z, x) column.
/// A point between two others of its column lies on the segment between them, so each pass
/// keeps the convex hull. Returned as 3 ints a point, ordered by (x, y, z). Memory follows the
/// points kept, not the resolution (a sparse grid of any N the view allows). The view must be
/// valid (GridView::validate).
std::vector<int32_t> surface_column_extremes(const GridView& g, double lo, double hi);

}  // namespace sdfbake
