// Independent tasks of an FFI handler on XLA's intra-op thread pool, run deterministically.
//
// RunTasks(pool, num_tasks, task) calls task(t) once for every t in [0, num_tasks), on the
// calling thread and on up to num_threads - 1 pool threads. A task must write only its own
// outputs, so results do not depend on which thread ran it or on the number of threads. A
// helper that starts after the work is gone returns without calling `task`, and the caller
// waits only for helpers that hold a task: a pool busy elsewhere delays but cannot deadlock.

#ifndef DRS_VPT_JAX_KERNELS_TASKS_H_
#define DRS_VPT_JAX_KERNELS_TASKS_H_

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <functional>
#include <memory>
#include <mutex>

#include "xla/ffi/api/ffi.h"

namespace drs_vpt {

struct TaskQueue {
  std::function<void(int64_t)> task;
  int64_t num_tasks = 0;
  std::atomic<int64_t> next{0};
  std::atomic<int64_t> active{0};
  std::mutex mutex;
  std::condition_variable done;

  void Run() {
    for (;;) {
      active.fetch_add(1);
      const int64_t t = next.fetch_add(1);
      if (t < num_tasks) task(t);
      if (active.fetch_sub(1) == 1) {
        std::lock_guard<std::mutex> lock(mutex);
        done.notify_all();
      }
      if (t >= num_tasks) return;
    }
  }
};

inline void RunTasks(xla::ffi::ThreadPool& pool, int64_t num_tasks,
                     std::function<void(int64_t)> task) {
  auto queue = std::make_shared<TaskQueue>();
  queue->task = std::move(task);
  queue->num_tasks = num_tasks;
  const int64_t helpers = std::min(pool.num_threads(), num_tasks) - 1;
  for (int64_t i = 0; i < helpers; ++i) pool.Schedule([queue] { queue->Run(); });
  queue->Run();
  std::unique_lock<std::mutex> lock(queue->mutex);
  queue->done.wait(lock, [&] { return queue->active.load() == 0; });
}

}  // namespace drs_vpt

#endif  // DRS_VPT_JAX_KERNELS_TASKS_H_
