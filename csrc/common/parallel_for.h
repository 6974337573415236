// Row parallelism for the kernels of csrc/ (propagate/ and deformable/).
//
// Built with OpenMP (the default on Linux), the work goes to the OpenMP runtime that torch has
// already loaded (see parallel_for.cpp for why that is torch's own). Without OpenMP, or with
// SSPN_OPS_THREADING=pool, a small persistent pool of std::threads runs it: creating threads
// per call would cost more than a pass at the coarse scales, so workers sleep on a condition
// variable between calls. The pool loses to OpenMP inside torch, because torch's OpenMP
// workers keep spinning on the cores for a while after each torch op (docs/design.md, "CPU kernels").
#pragma once

#include <cstdint>
#include <functional>

namespace sspn {

// Calls fn(begin, end) over a static partition of [0, n) into at most num_threads contiguous
// chunks, the caller running the first one, and returns when all are done. The partition
// depends only on n and the chunk count, never on timing. If the pool is already busy (another
// host thread is inside parallel_for), runs serially on the caller instead of waiting.
void parallel_for(int64_t n, int num_threads, const std::function<void(int64_t, int64_t)>& fn);

// "openmp" or "pool": which of the two runs parallel_for in this build and environment.
const char* threading_backend();

}  // namespace sspn
