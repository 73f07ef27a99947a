/// @file image.h
/// @brief Output image blocks: a small pool of aligned allocations handed out again for the
///        same size (image_alloc / image_free), and ImageBuffer, the owning view the tracer
///        fills and the bindings hand to numpy.
#pragma once

#include <algorithm>
#include <cstddef>
#include <utility>

namespace sdfbake {

/// Blocks for output images. Freed blocks go back to a small pool (at most kImagePoolBlocks
/// blocks, kImagePoolBytes in all) and are handed out again for the same size: a turntable
/// renders the same image sizes frame after frame, and a fresh block costs a page fault and a
/// zeroed page per 4 KiB (or 2 MiB huge page) on first touch, as much as a few percent of a
/// frame. Blocks of 2 MiB or more are 2 MiB-aligned and advised for transparent huge pages.
/// Thread-safe. image_free(nullptr) does nothing. zero_fresh: a block that is not reused is
/// zero-filled (a reused one holds what its last owner left).
void* image_alloc(size_t bytes, bool zero_fresh = false);
void image_free(void* p);
constexpr size_t kImagePoolBlocks = 16;
constexpr size_t kImagePoolBytes = size_t(512) << 20;

/// An output image: allocated once, **uninitialised** (the tracer writes every element exactly
/// once), freed with image_free (release() hands the block to e.g. a numpy capsule).
template <class T>
class ImageBuffer {
public:
    ImageBuffer() = default;
    ImageBuffer(const ImageBuffer&) = delete;
    ImageBuffer& operator=(const ImageBuffer&) = delete;
    ImageBuffer(ImageBuffer&& o) noexcept : p_(std::exchange(o.p_, nullptr)), n_(std::exchange(o.n_, 0)) {}
    ImageBuffer& operator=(ImageBuffer&& o) noexcept {
        std::swap(p_, o.p_), std::swap(n_, o.n_);
        return *this;
    }
    ~ImageBuffer() { image_free(p_); }

    void allocate(size_t n) {
        image_free(p_);
        p_ = nullptr, n_ = 0;
        p_ = static_cast<T*>(image_alloc(std::max<size_t>(n, 1) * sizeof(T)));
        n_ = n;
    }
    T* data() { return p_; }
    const T* data() const { return p_; }
    size_t size() const { return n_; }
    T& operator[](size_t i) { return p_[i]; }
    const T& operator[](size_t i) const { return p_[i]; }
    /// Gives up ownership (free the result with image_free).
    T* release() {
        n_ = 0;
        return std::exchange(p_, nullptr);
    }

private:
    T* p_ = nullptr;
    size_t n_ = 0;
};

}  // namespace sdfbake
