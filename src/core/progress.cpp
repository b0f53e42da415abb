#include "core/progress.h"

#include <unistd.h>

#include <cstdio>
#include <cstdlib>

namespace drrlab {

namespace {
std::atomic<bool> g_enabled{true};
constexpr int64_t kQuietNs = 1'000'000'000;  // nothing is shown during the first second
constexpr int64_t kRedrawNs = 100'000'000;
}  // namespace

void ProgressReporter::set_globally_enabled(bool enabled) { g_enabled = enabled; }

ProgressReporter::ProgressReporter(std::string label, int64_t total, bool enabled)
    : label_(std::move(label)), total_(total > 0 ? total : 1), start_(std::chrono::steady_clock::now()) {
  enabled_ = enabled && g_enabled && (isatty(STDERR_FILENO) || std::getenv("DRRLAB_PROGRESS"));
  next_draw_ns_ = kQuietNs;
}

ProgressReporter::~ProgressReporter() { done(); }

double ProgressReporter::elapsed_s() const {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - start_).count();
}

void ProgressReporter::add(int64_t work) {
  const int64_t now_done = done_.fetch_add(work, std::memory_order_relaxed) + work;
  if (!enabled_) return;
  const int64_t ns =
      std::chrono::duration_cast<std::chrono::nanoseconds>(std::chrono::steady_clock::now() - start_).count();
  int64_t next = next_draw_ns_.load(std::memory_order_relaxed);
  if (ns < next) return;
  if (!next_draw_ns_.compare_exchange_strong(next, ns + kRedrawNs)) return;  // another thread draws
  draw(now_done, false);
}

void ProgressReporter::draw(int64_t now_done, bool final) {
  std::lock_guard<std::mutex> lock(draw_mutex_);
  if (finished_) return;
  const double fraction = std::min(1.0, static_cast<double>(now_done) / static_cast<double>(total_));
  const double t = elapsed_s();
  const double eta = fraction > 0 ? t * (1 - fraction) / fraction : 0;
  constexpr int kWidth = 30;
  const int filled = static_cast<int>(fraction * kWidth);
  char bar[kWidth + 1];
  for (int n = 0; n < kWidth; ++n) bar[n] = n < filled ? '#' : '.';
  bar[kWidth] = 0;
  std::fprintf(stderr, "\r%s [%s] %5.1f%%  %.1fs elapsed  ETA %.1fs ", label_.c_str(), bar, 100 * fraction, t,
               final ? 0.0 : eta);
  if (final) std::fputc('\n', stderr);
  std::fflush(stderr);
  shown_ = true;
}

void ProgressReporter::done() {
  if (finished_) return;
  if (enabled_ && shown_) draw(total_, true);
  finished_ = true;
}

}  // namespace drrlab
