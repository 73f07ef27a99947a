/// @file trace_cache.cpp
/// @brief Table stamps and the TraceCache handle (trace_cache.h, tracer.h).
#include "trace_cache.h"

#include "sdfbake/tracer.h"

namespace sdfbake {

std::atomic<uint32_t> g_table_stamp{0};
uint32_t next_stamp() {
    uint32_t s;
    do s = g_table_stamp.fetch_add(1) + 1;
    while (s == 0);
    return s;
}

TraceCache::TraceCache() : state_(new TraceCacheState) {}
TraceCache::~TraceCache() { delete state_; }

}  // namespace sdfbake
