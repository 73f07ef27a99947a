/// @file reference.cpp
/// @brief Embree scene of one triangle mesh and its ray cast (reference.h).
#include "sdfbake/reference.h"

#include <embree3/rtcore.h>
#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <tbb/task_arena.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <stdexcept>

namespace sdfbake {
namespace {

std::string device_error(RTCDevice device, const char* what) {
    const RTCError code = rtcGetDeviceError(device);
    return std::string("Embree: ") + what + " failed (error " + std::to_string(int(code)) + ")";
}

}  // namespace

ReferenceScene::ReferenceScene(const float* V, int64_t nv, const int32_t* F, int64_t nf) : faces_(nf) {
    RTCDevice device = rtcNewDevice(nullptr);
    if (!device) throw std::runtime_error("Embree: cannot create a device");
    RTCScene scene = rtcNewScene(device);
    // a constructor that throws runs no destructor: release what was made before throwing
    auto fail = [&](const char* what) {
        const std::string message = device_error(device, what);
        if (scene) rtcReleaseScene(scene);
        rtcReleaseDevice(device);
        throw std::runtime_error(message);
    };
    if (!scene) fail("creating the scene");
    // Robust: rays through edges and vertices are not lost between neighbouring triangles.
    rtcSetSceneFlags(scene, RTC_SCENE_FLAG_ROBUST);
    if (nf > 0) {
        RTCGeometry geom = rtcNewGeometry(device, RTC_GEOMETRY_TYPE_TRIANGLE);
        if (!geom) fail("creating the mesh");
        // Embree's own buffers: padded for its vector loads, alive as long as the scene.
        auto* vb = static_cast<float*>(rtcSetNewGeometryBuffer(geom, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3,
                                                               3 * sizeof(float), size_t(nv)));
        auto* ib = static_cast<uint32_t*>(rtcSetNewGeometryBuffer(geom, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3,
                                                                  3 * sizeof(uint32_t), size_t(nf)));
        if (!vb || !ib) {
            rtcReleaseGeometry(geom);
            fail("allocating the mesh buffers");
        }
        std::memcpy(vb, V, 3 * sizeof(float) * size_t(nv));
        for (int64_t i = 0; i < 3 * nf; ++i) ib[i] = uint32_t(F[i]);
        rtcCommitGeometry(geom);
        rtcAttachGeometry(scene, geom);
        rtcReleaseGeometry(geom);
    }
    rtcCommitScene(scene);
    if (rtcGetDeviceError(device) != RTC_ERROR_NONE) fail("building the scene");
    device_ = device;
    scene_ = scene;
}

ReferenceScene::~ReferenceScene() {
    if (scene_) rtcReleaseScene(static_cast<RTCScene>(scene_));
    if (device_) rtcReleaseDevice(static_cast<RTCDevice>(device_));
}

void ReferenceScene::cast(const float* origins, const float* dirs, size_t n, uint8_t* hit, float* depth,
                          float* normal, int threads) const {
    RTCScene scene = static_cast<RTCScene>(scene_);
    constexpr float kInf = std::numeric_limits<float>::infinity();
    // Packets of 16 consecutive rays (neighbouring pixels of one row): Embree traverses them
    // together, with the same hits as one ray at a time.
    constexpr size_t kPacket = 16;
    auto body = [&](const tbb::blocked_range<size_t>& r) {
        RTCIntersectContext ctx;
        rtcInitIntersectContext(&ctx);
        ctx.flags = RTC_INTERSECT_CONTEXT_FLAG_COHERENT;
        alignas(64) RTCRayHit16 rh;
        alignas(64) int valid[kPacket];
        for (size_t first = r.begin() * kPacket; first < std::min(r.end() * kPacket, n); first += kPacket) {
            const size_t count = std::min(kPacket, n - first);
            for (size_t j = 0; j < kPacket; ++j) {
                const size_t i = first + std::min(j, count - 1);
                valid[j] = j < count ? -1 : 0;
                rh.ray.org_x[j] = origins[3 * i], rh.ray.org_y[j] = origins[3 * i + 1], rh.ray.org_z[j] = origins[3 * i + 2];
                rh.ray.dir_x[j] = dirs[3 * i], rh.ray.dir_y[j] = dirs[3 * i + 1], rh.ray.dir_z[j] = dirs[3 * i + 2];
                rh.ray.tnear[j] = 0.0f, rh.ray.tfar[j] = kInf, rh.ray.time[j] = 0.0f;
                rh.ray.mask[j] = ~0u, rh.ray.id[j] = unsigned(j), rh.ray.flags[j] = 0;
                rh.hit.geomID[j] = RTC_INVALID_GEOMETRY_ID, rh.hit.primID[j] = RTC_INVALID_GEOMETRY_ID;
                rh.hit.instID[0][j] = RTC_INVALID_GEOMETRY_ID;
            }
            rtcIntersect16(valid, scene, &ctx, &rh);
            for (size_t j = 0; j < count; ++j) {
                const size_t i = first + j;
                const float* d = dirs + 3 * i;
                float* nout = normal + 3 * i;
                if (rh.hit.geomID[j] == RTC_INVALID_GEOMETRY_ID) {
                    hit[i] = 0, depth[i] = kInf, nout[0] = nout[1] = nout[2] = 0.0f;
                    continue;
                }
                hit[i] = 1, depth[i] = rh.ray.tfar[j];
                const double ng[3] = {rh.hit.Ng_x[j], rh.hit.Ng_y[j], rh.hit.Ng_z[j]};
                const double len = std::sqrt(ng[0] * ng[0] + ng[1] * ng[1] + ng[2] * ng[2]);
                if (!(len > 0)) {
                    nout[0] = nout[1] = nout[2] = 0.0f;
                    continue;
                }
                const double s = (ng[0] * d[0] + ng[1] * d[1] + ng[2] * d[2] > 0 ? -1.0 : 1.0) / len;
                for (int a = 0; a < 3; ++a) nout[a] = float(ng[a] * s);
            }
        }
    };
    auto run = [&] { tbb::parallel_for(tbb::blocked_range<size_t>(0, (n + kPacket - 1) / kPacket, 64), body); };
    if (threads > 0) {
        tbb::task_arena arena(threads);
        arena.execute(run);
    } else {
        run();
    }
}

}  // namespace sdfbake
