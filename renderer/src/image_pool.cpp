/// @file image_pool.cpp
/// @brief image_alloc / image_free: aligned output blocks, a few kept for reuse (image.h).
#include "sdfbake/image.h"

#if defined(__linux__)
#include <sys/mman.h>
#endif

#include <cstdlib>
#include <cstring>
#include <mutex>
#include <new>
#include <unordered_map>
#include <vector>

namespace sdfbake {

namespace {
struct ImagePool {
    std::mutex mutex;
    std::unordered_map<void*, size_t> live;      // block → its (rounded) size
    std::vector<std::pair<void*, size_t>> idle;  // freed blocks kept for reuse
    size_t idle_bytes = 0;
};
ImagePool& image_pool() {
    static ImagePool* pool = new ImagePool;  // never destroyed: numpy may free blocks at exit
    return *pool;
}
}  // namespace

void* image_alloc(size_t bytes, bool zero_fresh) {
    constexpr size_t kHuge = size_t(2) << 20;
    bytes = std::max<size_t>(bytes, 1);
    const size_t size = bytes >= kHuge ? (bytes + kHuge - 1) / kHuge * kHuge : (bytes + 63) / 64 * 64;
    ImagePool& pool = image_pool();
    {
        std::lock_guard<std::mutex> lock(pool.mutex);
        for (size_t i = pool.idle.size(); i-- > 0;)
            if (pool.idle[i].second == size) {
                void* p = pool.idle[i].first;
                pool.idle.erase(pool.idle.begin() + std::ptrdiff_t(i));
                pool.idle_bytes -= size;
                pool.live.emplace(p, size);
                return p;
            }
    }
    void* p = std::aligned_alloc(size >= kHuge ? kHuge : 64, size);
    if (!p) throw std::bad_alloc();
    if (zero_fresh) std::memset(p, 0, size);
#if defined(__linux__) && defined(MADV_HUGEPAGE)
    if (size >= kHuge) madvise(p, size, MADV_HUGEPAGE);  // advice only
#endif
    std::lock_guard<std::mutex> lock(pool.mutex);
    pool.live.emplace(p, size);
    return p;
}

void image_free(void* p) {
    if (!p) return;
    ImagePool& pool = image_pool();
    std::unique_lock<std::mutex> lock(pool.mutex);
    const auto it = pool.live.find(p);
    const size_t size = it == pool.live.end() ? 0 : it->second;
    if (it != pool.live.end()) pool.live.erase(it);
    if (size == 0 || size > kImagePoolBytes) {
        lock.unlock();
        std::free(p);
        return;
    }
    pool.idle.emplace_back(p, size);
    pool.idle_bytes += size;
    std::vector<void*> drop;  // oldest first, until the pool is within its limits
    while (pool.idle.size() > kImagePoolBlocks || pool.idle_bytes > kImagePoolBytes) {
        drop.push_back(pool.idle.front().first);
        pool.idle_bytes -= pool.idle.front().second;
        pool.idle.erase(pool.idle.begin());
    }
    lock.unlock();
    for (void* q : drop) std::free(q);
}

}  // namespace sdfbake
