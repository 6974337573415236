// Scratch memory for the kernels, reused across calls.
//
// A fresh multi-megabyte allocation is a fresh mmap: the kernel then faults in and zeroes every
// page on first touch, which at 960x640 cost about 0.5 ms per plane, a third of the backward
// (docs/design.md, "CPU kernels"). Keeping a few freed blocks around, as torch's CUDA caching
// allocator does for GPU memory, removes that cost after the first call.
#pragma once

#include <cstddef>
#include <memory>

namespace sspn {

// A block of at least `bytes` bytes, uninitialised, returned to the cache when destroyed.
class Workspace {
 public:
  explicit Workspace(size_t bytes);
  ~Workspace();
  Workspace(const Workspace&) = delete;
  Workspace& operator=(const Workspace&) = delete;
  void* data() const { return data_; }

  // Bytes held by the cache right now (not counting blocks in use).
  static size_t cached_bytes();
  // Frees every cached block.
  static void release_cached();

 private:
  void* data_ = nullptr;
  size_t bytes_ = 0;
};

}  // namespace sspn
