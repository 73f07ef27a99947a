/// @file ray_gen.h
/// @brief The camera basis and the ray through an image position, in double, exactly as
///        renderer/camera.py computes them (private to the tracer's units).
#pragma once

#include <cmath>

#include "sdfbake/camera.h"

namespace sdfbake {

struct Vec3 {
    double x, y, z;
};
inline Vec3 sub(const double a[3], const double b[3]) { return {a[0] - b[0], a[1] - b[1], a[2] - b[2]}; }
inline Vec3 cross(Vec3 a, Vec3 b) { return {a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x}; }
inline double norm(Vec3 a) { return std::sqrt(a.x * a.x + a.y * a.y + a.z * a.z); }
inline Vec3 scale(Vec3 a, double s) { return {a.x * s, a.y * s, a.z * s}; }

/// (forward, right, true_up), exactly as Camera.basis() in camera.py.
inline void camera_basis(const Camera& c, Vec3& fwd, Vec3& right, Vec3& up) {
    fwd = sub(c.target, c.eye);
    fwd = scale(fwd, 1.0 / norm(fwd));
    right = cross(fwd, {c.up[0], c.up[1], c.up[2]});
    double n = norm(right);
    if (n < 1e-12) {
        right = cross(fwd, std::fabs(fwd.x) < 0.9 ? Vec3{1, 0, 0} : Vec3{0, 0, 1});
        n = norm(right);
    }
    right = scale(right, 1.0 / n);
    up = cross(right, fwd);
}

/// pixel_ray with the camera basis computed once (the per-ray part only).
struct RayGen {
    explicit RayGen(const Camera& c) : cam(c) {
        Vec3 f, r, u;
        camera_basis(c, f, r, u);
        fwd[0] = f.x, fwd[1] = f.y, fwd[2] = f.z;
        right[0] = r.x, right[1] = r.y, right[2] = r.z;
        up[0] = u.x, up[1] = u.y, up[2] = u.z;
        aspect = double(c.width) / c.height;
        half = c.ortho_height / 2;
        k = std::tan(c.fov_deg * M_PI / 360.0);
    }
    void ray(double xs, double ys, double o[3], double d[3]) const {
        const double sx = (2.0 * xs / cam.width - 1.0) * aspect, sy = 1.0 - 2.0 * ys / cam.height;
        if (cam.orthographic) {
            for (int a = 0; a < 3; ++a) o[a] = cam.eye[a] + half * (sx * right[a] + sy * up[a]), d[a] = fwd[a];
        } else {
            double v[3];
            for (int a = 0; a < 3; ++a) v[a] = fwd[a] + k * (sx * right[a] + sy * up[a]);
            const double inv = 1.0 / std::sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
            for (int a = 0; a < 3; ++a) o[a] = cam.eye[a], d[a] = v[a] * inv;
        }
    }
    const Camera& cam;
    double fwd[3], right[3], up[3];
    double aspect, half, k;
};

}  // namespace sdfbake
