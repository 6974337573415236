#include "parallel_for.h"

#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <mutex>
#include <thread>
#include <vector>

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

}  // namespace

void parallel_for(int64_t n, int num_threads, const std::function<void(int64_t, int64_t)>& fn) {
  if (n <= 0) return;
  const int64_t chunks = std::min<int64_t>(std::max(num_threads, 1), n);
  if (chunks <= 1) {
    fn(0, n);
    return;
  }
  Pool* pool = get_pool(static_cast<int>(chunks) - 1);
  std::unique_lock<std::mutex> owner(pool->busy, std::try_to_lock);
  if (!owner.owns_lock()) {
    fn(0, n);
    return;
  }
  const int64_t step = (n + chunks - 1) / chunks;
  pool->run(static_cast<int>(chunks), [&](int c) {
    const int64_t begin = c * step, end = std::min(n, begin + step);
    if (begin < end) fn(begin, end);
  });
}

}  // namespace sspn
