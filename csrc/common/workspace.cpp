#include "common/workspace.h"

#include <cstdlib>
#include <mutex>
#include <new>
#include <vector>

namespace sspn {
namespace {

// At most this much is kept cached; a block that does not fit is freed on release.
constexpr size_t kCacheLimit = size_t(512) << 20;

struct Block {
  void* ptr;
  size_t bytes;
};

std::mutex g_mutex;
std::vector<Block> g_free;
size_t g_cached = 0;

}  // namespace

Workspace::Workspace(size_t bytes) : bytes_(bytes == 0 ? 64 : bytes) {
  {
    std::lock_guard<std::mutex> lock(g_mutex);
    // Best fit among cached blocks at least as large, but not wastefully larger (<= 2x).
    size_t best = g_free.size();
    for (size_t i = 0; i < g_free.size(); ++i) {
      if (g_free[i].bytes >= bytes_ && g_free[i].bytes <= 2 * bytes_ &&
          (best == g_free.size() || g_free[i].bytes < g_free[best].bytes))
        best = i;
    }
    if (best != g_free.size()) {
      data_ = g_free[best].ptr;
      bytes_ = g_free[best].bytes;
      g_cached -= bytes_;
      g_free.erase(g_free.begin() + static_cast<std::ptrdiff_t>(best));
      return;
    }
  }
  data_ = std::malloc(bytes_);
  if (data_ == nullptr) throw std::bad_alloc();
}

Workspace::~Workspace() {
  std::lock_guard<std::mutex> lock(g_mutex);
  // Evict the oldest blocks until this one fits under the limit.
  while (!g_free.empty() && g_cached + bytes_ > kCacheLimit) {
    std::free(g_free.front().ptr);
    g_cached -= g_free.front().bytes;
    g_free.erase(g_free.begin());
  }
  if (bytes_ > kCacheLimit) {
    std::free(data_);
    return;
  }
  g_free.push_back({data_, bytes_});
  g_cached += bytes_;
}

size_t Workspace::cached_bytes() {
  std::lock_guard<std::mutex> lock(g_mutex);
  return g_cached;
}

void Workspace::release_cached() {
  std::lock_guard<std::mutex> lock(g_mutex);
  for (const Block& b : g_free) std::free(b.ptr);
  g_free.clear();
  g_cached = 0;
}

}  // namespace sspn
