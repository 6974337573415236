// A small persistent thread pool for the kernels in this folder.
//
// Why not OpenMP: torch ships its own OpenMP runtime, and a second one in this library would
// oversubscribe the cores and fight it (see README, "Threads"). Why not std::thread per call:
// the SSPN schedule makes ~100 short passes, and creating threads each time costs more than
// a pass at the coarse scales. Workers sleep on a condition variable between calls.
#pragma once

#include <cstdint>
#include <functional>

namespace sspn {

// Calls fn(begin, end) over a static partition of [0, n) into at most num_threads contiguous
// chunks, the caller running the first one, and returns when all are done. The partition
// depends only on n and the chunk count, never on timing. If the pool is already busy (another
// host thread is inside parallel_for), runs serially on the caller instead of waiting.
void parallel_for(int64_t n, int num_threads, const std::function<void(int64_t, int64_t)>& fn);

}  // namespace sspn
