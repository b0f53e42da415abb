// drrlab: one progress reporter that TBB tasks can update concurrently.
//
// Silent for the first second (short renders print nothing), then a bar with rate
// and ETA on stderr, redrawn at most 10 times a second; silent altogether when
// disabled (--quiet) or when stderr is not a terminal and DRRLAB_PROGRESS is unset.
#pragma once

#include <atomic>
#include <chrono>
#include <cstdint>
#include <mutex>
#include <string>

namespace drrlab {

class ProgressReporter {
 public:
  ProgressReporter(std::string label, int64_t total, bool enabled = true);
  ~ProgressReporter();
  ProgressReporter(const ProgressReporter&) = delete;
  ProgressReporter& operator=(const ProgressReporter&) = delete;

  void add(int64_t work);  // thread-safe
  void done();             // final line (only if a bar was shown)
  double elapsed_s() const;

  static void set_globally_enabled(bool enabled);

 private:
  void draw(int64_t now_done, bool final);
  std::string label_;
  int64_t total_;
  bool enabled_;
  std::atomic<int64_t> done_{0};
  std::atomic<int64_t> next_draw_ns_{0};
  std::chrono::steady_clock::time_point start_;
  std::mutex draw_mutex_;
  bool shown_ = false, finished_ = false;
};

}  // namespace drrlab
