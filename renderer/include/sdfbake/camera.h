/// @file camera.h
/// @brief The camera of renderer/camera.py (pixel centres, py down, depth = t along the unit
///        ray, world units) and its rays: one through any image position, or every pixel
///        centre's at once (what a reference ray caster takes).
#pragma once

namespace sdfbake {

/// The camera of renderer/camera.py, world units.
struct Camera {
    double eye[3] = {0, 0, 1};
    double target[3] = {0, 0, 0};
    double up[3] = {0, 1, 0};
    double fov_deg = 35;  ///< vertical field of view (perspective)
    int width = 512;
    int height = 512;
    bool orthographic = false;
    double ortho_height = 1;  ///< world height of the view (orthographic)
};

/// The ray through continuous image position (xs, ys) (pixel (px, py)'s centre is (px + 0.5,
/// py + 0.5); camera.py conventions), world units, unit direction.
void pixel_ray(const Camera& camera, double xs, double ys, double origin[3], double dir[3]);

/// Every pixel centre's ray, row-major (H, W, 3) each, float32 (computed in double as
/// pixel_ray, then rounded): what a reference ray caster (Embree) takes.
void camera_rays(const Camera& camera, float* origins, float* dirs);

}  // namespace sdfbake
