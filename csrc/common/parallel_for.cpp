#include "common/parallel_for.h"

#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cstdlib>
#include <cstring>
#include <mutex>
#include <thread>
#include <vector>

#ifdef _OPENMP
#include <omp.h>
#endif

namespace sspn {
namespace {

class Pool {
 public:
  explicit Pool(int workers) {
    for (int i = 0; i < workers; ++i) {
      threads_.emplace_back([this, i] { loop(i + 1); });
      threads_.back().detach();
    }
  }
  // Pools live until the process exits (see get_pool), so there is no destructor to join.
  ~Pool() = delete;
  int workers() const { return static_cast<int>(threads_.size()); }

  // Runs chunk 0 on the caller and chunks 1..chunks-1 on workers 1..chunks-1.
  void run(int chunks, const std::function<void(int)>& chunk_fn) {
    {
      std::lock_guard<std::mutex> lock(mutex_);
      job_ = &chunk_fn;
      active_ = chunks;
      pending_ = chunks - 1;
      ++generation_;
    }
    wake_.notify_all();
    chunk_fn(0);
    std::unique_lock<std::mutex> lock(mutex_);
    done_.wait(lock, [this] { return pending_ == 0; });
    job_ = nullptr;
  }

  std::mutex busy;  // held by the host thread that owns the pool for one parallel_for

 private:
  void loop(int id) {
    uint64_t seen = 0;
    for (;;) {
      const std::function<void(int)>* job;
      {
        std::unique_lock<std::mutex> lock(mutex_);
        wake_.wait(lock, [&] { return generation_ != seen; });
        seen = generation_;
        if (id >= active_) continue;
        job = job_;
      }
      (*job)(id);
      {
        std::lock_guard<std::mutex> lock(mutex_);
        if (--pending_ == 0) done_.notify_one();
      }
    }
  }

  std::vector<std::thread> threads_;
  std::mutex mutex_;
  std::condition_variable wake_, done_;
  const std::function<void(int)>* job_ = nullptr;
  uint64_t generation_ = 0;
  int active_ = 0, pending_ = 0;
};

std::mutex g_pool_mutex;
Pool* g_pool = nullptr;
pid_t g_pool_pid = 0;

// The pool grows to the largest thread count asked for. A replaced pool is leaked on purpose,
// its workers asleep: another host thread may still hold it, and deleting it under that thread
// would be a use-after-free. After fork() the workers do not exist in the child, so the child
// builds its own pool (joining the parent's threads there would hang).
Pool* get_pool(int workers) {
  std::lock_guard<std::mutex> lock(g_pool_mutex);
  if (g_pool == nullptr || g_pool_pid != getpid() || g_pool->workers() < workers) {
    g_pool = new Pool(workers);
    g_pool_pid = getpid();
  }
  return g_pool;
}

bool use_openmp() {
#ifdef _OPENMP
  static const bool forced_pool = [] {
    const char* v = std::getenv("SSPN_OPS_THREADING");
    return v != nullptr && std::strcmp(v, "pool") == 0;
  }();
  return !forced_pool;
#else
  return false;
#endif
}

}  // namespace

const char* threading_backend() { return use_openmp() ? "openmp" : "pool"; }

void parallel_for(int64_t n, int num_threads, const std::function<void(int64_t, int64_t)>& fn) {
  if (n <= 0) return;
  const int64_t chunks = std::min<int64_t>(std::max(num_threads, 1), n);
  if (chunks <= 1) {
    fn(0, n);
    return;
  }
  const int64_t step = (n + chunks - 1) / chunks;
#ifdef _OPENMP
  // Built with OpenMP, this library shares torch's runtime: torch's libgomp has the soname
  // libgomp.so.1, so the loader binds our OpenMP calls to the copy torch already loaded. The
  // same worker threads then serve torch and us, instead of two teams taking turns on the cores
  // (docs/design.md, "CPU kernels"). omp_in_parallel: a call from inside a parallel region
  // (a user's own) runs serially rather than nesting.
  if (use_openmp() && !omp_in_parallel()) {
#pragma omp parallel num_threads(static_cast<int>(chunks))
    {
      // The runtime may grant fewer threads than asked; the chunks stay the same regardless.
      for (int64_t c = omp_get_thread_num(); c < chunks; c += omp_get_num_threads()) {
        const int64_t begin = c * step, end = std::min(n, begin + step);
        if (begin < end) fn(begin, end);
      }
    }
    return;
  }
#endif
  Pool* pool = get_pool(static_cast<int>(chunks) - 1);
  std::unique_lock<std::mutex> owner(pool->busy, std::try_to_lock);
  if (!owner.owns_lock()) {
    fn(0, n);
    return;
  }
  pool->run(static_cast<int>(chunks), [&](int c) {
    const int64_t begin = c * step, end = std::min(n, begin + step);
    if (begin < end) fn(begin, end);
  });
}

}  // namespace sspn
