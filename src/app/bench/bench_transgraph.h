// drrlab bench transgraph: what its measurement (cmd_bench_transgraph.cpp) and its report
// (bench_transgraph_report.cpp: tables, CSV, plots) share.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <filesystem>
#include <sstream>
#include <string>
#include <vector>

namespace drrlab::cli::bench::transgraph {

// drrlab bench transgraph's options (see add_bench_transgraph_command).
struct TransgraphBenchOptions {
  std::string data;
  std::string out = "out/bench";
  int size = 256;
  int poses = 8;
  int repeat = 3;  // timed renders per pose (the fastest counts)
  // Multipliers of the default c0 / c1 spacings: the 1 and 0.5, and two coarser ones so that
  // every case has a curve (and a fallback when the finer ones exceed the memory limit).
  // Each "m" (both spacings x m) or "m0:m1" (C0 spacing x m0, C1 spacing x m1).
  std::vector<std::string> spacings{"2", "1.5", "1", "0.5"};
  std::vector<std::string> value_types{"float32", "float16"};
  std::vector<std::string> cases{"pelvis", "chest", "phantom"};
  int valid_poses = 64;  // extra random poses (and the 64 corners of the range) for the valid fraction
  double range_mm = 15.0, range_deg = 10.0;
  double max_memory_gib = 1.5;  // per Transgraph
  double max_build_s = 240.0;   // estimated, per Transgraph
  uint64_t seed = 20240611;
};

// Rounds of the exact-caster / float32-lookup comparison (each round: both renderers' loops over the poses).
constexpr int kRatioRounds = 3;

// Multipliers of the default C0 and C1 sample spacings ("x2", "x1:0.5").
struct Spacing {
  double c0 = 1, c1 = 1;
  std::string label() const {
    std::ostringstream s;
    s << "x" << c0;
    if (c1 != c0) s << ":" << c1;
    return s.str();
  }
};

// The largest of non-negative errors (NaN ones ignored); NaN when there are none.
inline double worst_of(const std::vector<double>& v) {
  double w = v.empty() ? NAN : 0;
  for (double x : v) w = std::max(w, x);
  return w;
}

// One Transgraph (one spacing, one value type), or one that was skipped (built == false).
struct Row {
  std::string ct, note, value_type = "float32";
  Spacing mult;
  double ds_mm = 0, dc_mm = 0;
  int64_t samples = 0;
  double mib = 0, mib_untrimmed = NAN, build_s = NAN;
  double tg_u_s = NAN, tg_d_s = NAN, tri_u_s = NAN, tri_d_s = NAN, exact_s = NAN;
  double naive_u_s = NAN, naive_d_s = NAN;  // the same table in the naive layout
  double blocked_u_s = NAN;                 // and in the blocked layout
  // render.precision "float32" (reference/transgraph/fast_lookup.h): U time, max |U32 - U64| / range of the
  // reference U over pixels valid in both, fraction of pixels whose valid differs.
  double f32_u_s = NAN, f32_err = NAN, f32_valid_diff = NAN;
  std::vector<double> f32_round_ratio;  // exact / float32 lookup per round (kRatioRounds)
  double f32_block_share = NAN;         // blocks of 16 pixels the float32 kernel served by its block path
  double valid = NAN, valid_min = NAN, u_rms = NAN, u_max = NAN;
  std::vector<double> d_rms, d_max;
  bool built = false;
  double worst_d_rms() const { return worst_of(d_rms); }
  double worst_d_max() const { return worst_of(d_max); }
};

// ---------------------------------------------------------------------------------
// Report (bench_transgraph_report.cpp)
// ---------------------------------------------------------------------------------

// The main table, the per-channel table and the targets, on stdout.
void print_tables(const TransgraphBenchOptions& opt, const std::vector<Row>& rows,
                  const std::vector<std::string>& channels);
// One line per row, one column pair per derivative channel.
void write_csv(const std::filesystem::path& path, const std::vector<Row>& rows,
               const std::vector<std::string>& channels);
// Error against memory and against render time, one series per case and quantity.
void write_plots(const TransgraphBenchOptions& opt, const std::vector<Row>& rows,
                 const std::filesystem::path& vs_memory_png, const std::filesystem::path& vs_time_png);

}  // namespace drrlab::cli::bench::transgraph
