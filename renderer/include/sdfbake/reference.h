/// @file reference.h
/// @brief The validation's independent reference: a triangle mesh ray cast by Embree
///        (Debian's libembree 3), every ray's first hit, on TBB threads.
///
/// @details Nothing of the tracer is used: the mesh's own triangles, Embree's BVH and its
/// robust ray-triangle test. The scene is built once per mesh and cast many times; casting
/// is thread-safe (Embree's scenes are read-only once committed).
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>

namespace sdfbake {

class ReferenceScene {
public:
    /// V: (nv, 3) float32 world positions, F: (nf, 3) int32 vertex indices (in range: checked
    /// by the caller). Throws std::runtime_error with Embree's error text if the scene fails.
    ReferenceScene(const float* V, int64_t nv, const int32_t* F, int64_t nf);
    ~ReferenceScene();
    ReferenceScene(const ReferenceScene&) = delete;
    ReferenceScene& operator=(const ReferenceScene&) = delete;

    /// First hits of n rays (origins, unit directions: (n, 3) float32; t from 0): hit (0/1),
    /// depth (t of the hit, +inf where missed) and the geometric unit normal turned against the
    /// ray (0 where missed; normalised and turned in double, then rounded). `threads` 0 = all.
    void cast(const float* origins, const float* dirs, size_t n, uint8_t* hit, float* depth,
              float* normal, int threads) const;

    int64_t faces() const { return faces_; }

private:
    void* device_ = nullptr;  // RTCDevice
    void* scene_ = nullptr;   // RTCScene
    int64_t faces_ = 0;
};

}  // namespace sdfbake
