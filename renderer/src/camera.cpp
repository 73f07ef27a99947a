/// @file camera.cpp
/// @brief Rays of a camera (camera.h) and the bounding cone of a pixel rectangle (frustum.h).
#include <algorithm>
#include <cmath>

#include "ray_gen.h"
#include "sdfbake/camera.h"
#include "sdfbake/frustum.h"

namespace sdfbake {

namespace {
Cone cone_of(const RayGen& rg, int x0, int y0, int x1, int y1) {
    const Camera& c = rg.cam;
    Cone cone;
    rg.ray(0.5 * (x0 + x1), 0.5 * (y0 + y1), cone.origin, cone.dir);
    const double xs[2] = {x0 + 0.5, x1 - 0.5}, ys[2] = {y0 + 0.5, y1 - 0.5};
    cone.a = 0;
    cone.k = 0;
    double min_cos = 1;
    for (double x : xs)
        for (double y : ys) {
            double o[3], d[3];
            rg.ray(x, y, o, d);
            if (c.orthographic) {  // parallel rays: a cylinder of the corners' distance
                const double e[3] = {o[0] - cone.origin[0], o[1] - cone.origin[1], o[2] - cone.origin[2]};
                cone.a = std::max(cone.a, std::sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]));
            } else {
                min_cos = std::min(min_cos, d[0] * cone.dir[0] + d[1] * cone.dir[1] + d[2] * cone.dir[2]);
            }
        }
    if (!c.orthographic) {
        min_cos = std::min(std::max(min_cos, 1e-6), 1.0);
        cone.k = std::sqrt(std::max(0.0, 1 - min_cos * min_cos)) / min_cos;
    }
    // Round the bounds up a little: float marching must never see a tighter cone than this.
    cone.a = cone.a * (1 + 1e-6) + 1e-9;
    cone.k = cone.k * (1 + 1e-6) + 1e-9;
    return cone;
}
}  // namespace

void pixel_ray(const Camera& c, double xs, double ys, double o[3], double d[3]) { RayGen(c).ray(xs, ys, o, d); }

void camera_rays(const Camera& c, float* origins, float* dirs) {
    const RayGen rg(c);
    for (int y = 0; y < c.height; ++y)
        for (int x = 0; x < c.width; ++x) {
            double o[3], d[3];
            rg.ray(x + 0.5, y + 0.5, o, d);
            const size_t i = 3 * (size_t(y) * c.width + x);
            for (int a = 0; a < 3; ++a) origins[i + a] = float(o[a]), dirs[i + a] = float(d[a]);
        }
}

Cone frustum_cone(const Camera& c, int x0, int y0, int x1, int y1) { return cone_of(RayGen(c), x0, y0, x1, y1); }

}  // namespace sdfbake
