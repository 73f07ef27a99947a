/// @file frustum.h
/// @brief Frustum geometry of recursive frustum tracing (docs/TRACING.md "Recursive frustum
///        tracing"): the bounding cone of a pixel rectangle, the conservative step and back
///        cover of a frustum inside an empty ball, where a child frustum starts, the
///        size-only bound on a perspective cone's slope, and which image points' rays a
///        frustum's cone holds. Pure functions, unit-tested.
#pragma once

#include "sdfbake/camera.h"

namespace sdfbake {

/// The frustum step: a frustum whose cross-section at centre-ray parameter t is a disk of radius
/// ρ(t) = a + k t (k = tan of the bounding cone's half-angle, a = its radius at t = 0, both ≥ 0)
/// may advance by Δ = (R − ρ(t)) / (1 + k) when the ball of radius R around the centre point is
/// empty: the slab [t, t + Δ] of the frustum then lies inside that ball. Negative: do not step.
inline float frustum_step(float R, float a, float k, float t) { return (R - (a + k * t)) / (1 + k); }

/// The backward reach of the same ball: the slab [t − s, t] of the frustum lies inside the empty
/// ball of radius R around the centre point at t when s ≤ R − ρ(t) (a point of the slab is at
/// most s along the centre ray and ρ(t − s) ≤ ρ(t) across it). Over-relaxed steps use it to
/// check that a long step left no gap behind.
inline float frustum_back_cover(float R, float a, float k, float t) { return R - (a + k * t); }

/// Where a perspective child frustum (cone slope k) starts when its parent proved its own
/// frustum free up to centre parameter t. A pixel ray at angles α_c, α_p to the child's and the
/// parent's centre rays is at parent parameter s cos α_p / cos α_c where it is at child
/// parameter s — beyond t for s = t when α_c > α_p (a pixel near the parent's centre). From
/// t (1 − k² / 2) ≤ t cos α_c ≤ t cos α_c / cos α_p on, no part of its pixel rays lies between
/// the parent's proof and the child's (2e-7 t more for float rounding).
inline float frustum_child_start(float t, float k) { return t - t * (0.5f * k * k + 2e-7f); }

/// A bound on the cone slope of a perspective frustum, from its size alone: in the camera's
/// orthonormal frame a ray is (1, a, b); every ray (1, a, b) with |(a, b) − (ca, cb)| ≤ δ makes
/// an angle with c = (1, ca, cb) whose tangent is at most δ / (|c| − δ). (With v = c + e,
/// e = (0, Δa, Δb), |e| ≤ δ: |v × c| = |e × c| ≤ δ |c| and v · c ≥ |c|² − δ |c|.) Nearly tight:
/// within a factor |c| / (|c| − δ) of the largest tangent for e across c. Takes c_len = |c| (the
/// caller has it: the centre ray's length before normalising). Negative (no bound) unless
/// δ < |c| / 2.
inline double cone_slope_bound(double c_len, double delta) {
    return delta < 0.5 * c_len ? delta / (c_len - delta) : -1.0;
}

/// Whether the tracer's bounding cone of the pixel-centre rays of pixels [x0, x1) × [y0, y1)
/// holds the ray through image point (xs, ys) (pixel units, pixel centres at +0.5): the point
/// is in the rectangle of those pixel centres (the cone holds their rays, and its section by the
/// image plane is convex), or within the rectangle's half-diagonal of its centre in the image
/// plane where the cone is made for that disk — the orthographic cylinder, and perspective cones
/// of slope cone_slope_bound, taken here only for δ² < 0.19 |c|², well off its δ < |c| / 2
/// switch to corner rays. sx, sy: image-plane units per pixel along right and up (2 aspect /
/// width, 2 / height); k_fov = tan(fov / 2) (perspective; the camera-frame ray is (1, a, b) with
/// a = k_fov (sx xs − aspect), b = k_fov (1 − sy ys)).
inline bool cone_holds_image_point(int x0, int y0, int x1, int y1, double xs, double ys, double sx, double sy,
                                   double aspect, double k_fov, bool orthographic) {
    const double ux = xs - 0.5 * (x0 + x1), uy = ys - 0.5 * (y0 + y1);
    const double hx = 0.5 * (x1 - x0 - 1), hy = 0.5 * (y1 - y0 - 1);
    if (ux <= hx && -ux <= hx && uy <= hy && -uy <= hy) return true;
    const double r2 = (ux * sx) * (ux * sx) + (uy * sy) * (uy * sy), d2 = (hx * sx) * (hx * sx) + (hy * sy) * (hy * sy);
    if (!(r2 <= d2)) return false;
    if (orthographic) return true;
    const double ca = k_fov * (sx * 0.5 * (x0 + x1) - aspect), cb = k_fov * (1 - sy * 0.5 * (y0 + y1));
    return k_fov * k_fov * d2 < 0.19 * (1 + ca * ca + cb * cb);
}

/// The bounding cone of the pixel-centre rays of pixels [x0, x1) × [y0, y1), world units:
/// centre ray origin + t dir (unit), cross-section radius a + k t at centre parameter t.
struct Cone {
    double origin[3], dir[3];
    double a, k;
};
Cone frustum_cone(const Camera& camera, int x0, int y0, int x1, int y1);

}  // namespace sdfbake
