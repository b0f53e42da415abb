// drrlab CLI: what the benchmarks share. The shared CTs and the phantom they image, the
// standard AP view, timing, statistics of timed repeats, number formatting, CSV text
// (written atomically) and this process's peak RSS.
#pragma once

#include <chrono>
#include <cstdint>
#include <filesystem>
#include <string>
#include <utility>
#include <vector>

#include "core/imaging_model.h"
#include "core/phantom.h"
#include "core/scene.h"
#include "core/volume.h"

namespace drrlab::cli::bench {

// ---------------------------------------------------------------------------------
// Data
// ---------------------------------------------------------------------------------

// The shared CTs, in the order every benchmark reports them.
inline constexpr const char* kSharedCts[] = {"abdomen_pelvis_ct_3mm.nii.gz", "chest_ct_1p5mm.nii.gz"};
inline constexpr double kMuWaterPerMm = 0.02;  // HU -> mu (1/mm)

// --data, else $DRRLAB_DATA_DIR, else ../shared/data (beside the clone).
std::filesystem::path data_folder(const std::string& given);

// Fails naming `file` when it is not a regular file (points at --data and DRRLAB_DATA_DIR).
void require_shared_ct(const std::filesystem::path& file);

// "abdomen_pelvis_ct_3mm.nii.gz" (or a path to it) -> "abdomen_pelvis_ct_3mm": the name up to
// the first '.' of the file name (tables, CSV).
std::string ct_name(const std::filesystem::path& file);
// The short legend name of a case: "pelvis" (abdomen_*), "chest" (chest_*), else "phantom".
std::string ct_tag(const std::string& name);

// The CT `file` read and converted from HU to mu (1/mm, water kMuWaterPerMm).
Volume read_ct_mu(const std::filesystem::path& file);

// The phantom of bench smooth and bench transgraph: three ellipsoids (one of negative
// density), voxelised by voxelize_bench_phantom() into 100^3 voxels of 1.5 mm about the origin.
inline constexpr const char* kPhantomName = "ellipsoids_1.5mm";
EllipsoidPhantom bench_phantom();
Volume voxelize_bench_phantom(const EllipsoidPhantom& phantom);

// Creates `dir` (and its parents); fails naming it when that is impossible.
void make_output_folder(const std::filesystem::path& dir);

// ---------------------------------------------------------------------------------
// Geometry
// ---------------------------------------------------------------------------------

// The benchmarks' AP view of the first issue.
inline constexpr double kApSourceToIsoMm = 1000.0;       // plastimatch --sad
inline constexpr double kApSourceToDetectorMm = 1500.0;  // plastimatch --sid
inline constexpr double kApDetectorMm = 409.6;           // square detector side

// The AP view in LPS of n x n pixels: source kApSourceToIsoMm anterior (-y) of `iso`,
// detector posterior, image rows running from head (+z, row 0) to feet, columns along +x.
Imager ap_imager(const Vec3& iso, int n);
// The same about the volume's centre.
inline Imager ap_imager(const Volume& volume, int n) { return ap_imager(volume.center_ct_mm(), n); }

// A scene asking for `method` (and the sampler's step, in voxels), for make_renderer().
Scene method_scene(const std::string& method, double step_voxels = 0.5);

// ---------------------------------------------------------------------------------
// Timing and statistics
// ---------------------------------------------------------------------------------

using Clock = std::chrono::steady_clock;

inline double seconds_since(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}

// Wall time of one call of f().
template <class F>
double time_call(F&& f) {
  const auto t0 = Clock::now();
  std::forward<F>(f)();
  return seconds_since(t0);
}

// NaN when empty; the mean of the two middle values for an even count.
double median(std::vector<double> v);
// NaN when empty.
double minimum(const std::vector<double>& v);
// The statistic of timed repeats: the minimum (the least disturbed run; these machines are
// shared and noisy), or the median.
double summarise_times(const std::vector<double>& v, bool use_median);

// ---------------------------------------------------------------------------------
// Child processes
// ---------------------------------------------------------------------------------

// This executable (/proc/self/exe resolved); fails when it cannot be read.
std::filesystem::path self_executable();

// Runs argv[0] with `argv` (no shell: nothing is interpreted), its stdout and stderr into `log`
// (truncated first), `env_extra` ("NAME=value") added to this process's environment, and
// returns its wall time from spawning it to reaping it. Fails naming `what` (one line, with the
// last line of the log) when it cannot be started or exits with a non-zero status.
double run_process_timed(const std::vector<std::string>& argv, const std::filesystem::path& log,
                         const std::vector<std::string>& env_extra, const std::string& what);

// The last non-empty line of a text file (at most 300 characters), "" when none.
std::string last_log_line(const std::filesystem::path& log);

// ---------------------------------------------------------------------------------
// Errors
// ---------------------------------------------------------------------------------

// An image's error against a reference: RMS of (a - ref) over RMS of ref, and max |a - ref| over
// max |ref| (each 0 when both are 0, +inf when only the reference is).
struct RelativeErrors {
  double rms = 0, max = 0;
};
RelativeErrors relative_errors(const std::vector<double>& a, const std::vector<double>& ref);

// ---------------------------------------------------------------------------------
// Formatting and CSV
// ---------------------------------------------------------------------------------

// printf of one number ("%.3g").
std::string fmt(const char* format, double v);
// The same, or "-" when v is not finite (table cells).
std::string fmt_or_dash(const char* format, double v);
// The same, or "" when v is not finite (CSV cells: an empty cell is "not measured").
std::string csv_number(double v, const char* format = "%.9g");

// CSV text: a header line, then rows of cells separated by commas. Cells are written as
// given (the benches' cells hold no commas or quotes).
class Csv {
 public:
  explicit Csv(const std::string& header) : text_(header + "\n") {}
  Csv& cell(const std::string& s);
  Csv& cell(const char* s) { return cell(std::string(s)); }
  Csv& cell(int64_t v) { return cell(std::to_string(v)); }
  Csv& cell(int v) { return cell(std::to_string(v)); }
  Csv& number(double v, const char* format = "%.9g") { return cell(csv_number(v, format)); }
  void end_row();
  const std::string& text() const { return text_; }
  // The text as the whole file `path`, written beside it and renamed (whole or absent).
  void write(const std::filesystem::path& path) const;

 private:
  std::string text_;
  bool row_started_ = false;
};

// ---------------------------------------------------------------------------------
// Memory
// ---------------------------------------------------------------------------------

// ru_maxrss of this process in bytes, or -1.
int64_t peak_rss_bytes();
// Starts a new peak-RSS window, so that ru_maxrss afterwards is the peak of what follows
// rather than of the whole run (freed heap goes back to the OS, then the kernel's
// high-water mark is reset to the current RSS: "5" into /proc/self/clear_refs, Linux
// >= 4.0). False where unsupported; the peaks are then monotone over the run.
bool reset_peak_rss();

inline double mib(double bytes) { return bytes / (1024.0 * 1024.0); }
inline double gib(double bytes) { return bytes / (1024.0 * 1024.0 * 1024.0); }

}  // namespace drrlab::cli::bench
