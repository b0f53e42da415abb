// drrlab bench exact: speed and accuracy of the exact caster on the two shared CTs,
// against plastimatch (exact and uniform) and an independent long-double Siddon.
//
// Fairness rules the code keeps:
//   * Both renderers see the same rays. plastimatch is run first and OUR imager is
//     derived from the projection-matrix file it writes beside each image, then checked
//     against the requested geometry (so a misread convention fails loudly).
//   * Both renderers see the same field. plastimatch ignores direction cosines, so it
//     gets the mu volume re-indexed to identity direction (same voxels, same places).
//   * The reference integrates mu computed in double from the file's HU, so the float32
//     storage of our volume is the only loss ours is charged with.
//   * Only the render call is timed for ours (minimum of --repeat, or median with --median).
//     For plastimatch its own "Total time" line is used (the same statistic): it covers the render and
//     writing the image ("I/O time", kept in the CSV) but not process start or reading the volume (checked
//     on 1.9.4: an 8 x 8 DRR of a 5.5 MB volume reports 0.8 ms of a 0.19 s run), so it is the closest to a
//     render-only time we can get from outside.
//   * What a user feels is the whole process (start, read, render, write), so each size is also run as
//     whole processes (unless --no-whole): T(N) = wall time from spawning to reaping one process that
//     renders N images, for N = 1 and N = K (--whole-poses), and per image = (T(K) - T(1)) / (K - 1), which
//     cancels the start and the reading of the volume. Ours: `drrlab -q drr SCENE.json` (this executable),
//     the scene naming the CT file (hu, the same mu_water), the very imager of the in-process rows (exact
//     JSON numbers) and K poses of tiny different translations; its one-pose EXR is checked against the
//     in-process render (equal to float32 rounding). plastimatch: `plastimatch drr` asked for K images in one
//     process (gantry form, plastimatch.h run_plastimatch_views), its image 0 checked against the single
//     view.
#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <filesystem>
#include <limits>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include "app/bench/bench_util.h"
#include "app/bench/plastimatch.h"
#include "app/bench/plot.h"
#include "app/commands.h"
#include "core/atomic_file.h"
#include "core/error.h"
#include "core/image.h"
#include "core/imaging_model.h"
#include "core/progress.h"
#include "core/scene.h"
#include "core/volume.h"
#include "reference/exact_caster.h"
#include "reference/oracle/siddon.h"

namespace drrlab::cli {

namespace {

namespace fs = std::filesystem;
using bench::Csv;
using bench::fmt;
using bench::median;
using bench::mib;
using bench::peak_rss_bytes;
using bench::reset_peak_rss;
using bench::seconds_since;
using bench::summarise_times;
using bench::time_call;

// At most kMaxReferenceSide^2 = 16384 reference rays per image when --reference-stride
// is not given: the long-double Siddon (all plane crossings, sorted) costs far more per
// ray than a traversal, and 16k pixels already give a stable median and a telling maximum.
constexpr int kMaxReferenceSide = 128;
// Pixels whose reference is below this fraction of the image maximum are left out of
// the relative errors: they are rays grazing air, where |x - ref| / ref divides by ~0.
constexpr double kSignificantFraction = 1e-3;
// Whole-process runs: pose k of ours is translated by k * kWholePoseStepMm along x (so that no two
// images are the same request; pose 0 is the identity of the in-process rows), and plastimatch's image
// k is k * kWholeGantryStepDeg further round: both "nearly the same view", with the same rays' cost.
constexpr double kWholePoseStepMm = 1e-3;
constexpr double kWholeGantryStepDeg = 1e-4;
// plastimatch's gantry-form image 0 against its -n/--vup image, and its camera against our imager:
// beyond these the gantry form is not the benchmarked view. Not bit-equal: -y pi/2 in float moves the
// source ~4e-5 mm, which is enough to flip the voxel plastimatch drops at the end of a few rays (seen:
// abdomen max 4e-6 of the image maximum, chest 65 of 65536 pixels at N = 256 off by up to 6e-3 of it,
// median 7e-8), so the median relative difference and the share of pixels off by more than 1e-4 of the
// maximum are bounded, not the maximum (which is reported).
constexpr double kWholeImage0MedianTolerance = 1e-5;
constexpr double kWholeImage0OffShare = 0.01;
constexpr double kWholeGeometryToleranceMm = 1e-2;

struct BenchOptions {
  std::string data;
  std::vector<int> sizes{256, 512, 1024};
  int repeat = 3;
  bool median = false;  // summarise the repeats by their median instead of their minimum
  std::string out = "out/bench";
  bool no_plastimatch = false;
  int reference_stride = 0;        // 0: automatic
  std::string plastimatch;         // empty: searched on PATH
  bool no_whole = false;           // skip the whole-process runs
  int whole_poses = 8;             // K of the whole-process runs
  std::vector<std::string> paths;  // ExactCaster paths to time (empty: every supported one)
};

// "abdomen_pelvis_ct_3mm.nii.gz" -> "abdomen" (plot labels, progress).
std::string ct_short_name(const std::string& file) { return file.substr(0, file.find('_')); }

// ---------------------------------------------------------------------------------
// Accuracy
// ---------------------------------------------------------------------------------

struct ErrorStats {
  double max_rel = std::numeric_limits<double>::quiet_NaN();
  double median_rel = std::numeric_limits<double>::quiet_NaN();
  double rms_rel = std::numeric_limits<double>::quiet_NaN();
  int64_t significant = 0;
};

// x and ref over the sampled pixels (same order).
ErrorStats error_stats(const std::vector<double>& x, const std::vector<double>& ref) {
  ErrorStats s;
  double ref_max = 0;
  for (double r : ref) ref_max = std::max(ref_max, r);
  if (!(ref_max > 0) || x.empty()) return s;
  std::vector<double> rel;
  double sq = 0;
  for (size_t i = 0; i < ref.size(); ++i) {
    const double d = x[i] - ref[i];
    sq += d * d;
    if (ref[i] > kSignificantFraction * ref_max) rel.push_back(std::abs(d) / ref[i]);
  }
  s.significant = static_cast<int64_t>(rel.size());
  s.rms_rel = std::sqrt(sq / static_cast<double>(ref.size())) / ref_max;
  if (!rel.empty()) {
    s.max_rel = *std::max_element(rel.begin(), rel.end());
    s.median_rel = median(std::move(rel));
  }
  return s;
}

// Median of |x - y| / y over the pixels where y > kSignificantFraction * max(y).
double median_relative_difference(const std::vector<double>& x, const std::vector<double>& y) {
  double y_max = 0;
  for (double v : y) y_max = std::max(y_max, v);
  std::vector<double> rel;
  for (size_t i = 0; i < y.size() && i < x.size(); ++i)
    if (y[i] > kSignificantFraction * y_max) rel.push_back(std::abs(x[i] - y[i]) / y[i]);
  return median(std::move(rel));
}

// ---------------------------------------------------------------------------------
// Results
// ---------------------------------------------------------------------------------

struct Row {
  std::string ct, ct_short, renderer, renderer_id;
  int n = 0;
  double time_s = 0;
  int64_t rays = 0, voxel_steps = -1;  // -1: not known
  double speedup = std::numeric_limits<double>::quiet_NaN();
  ErrorStats err;
  bool is_reference = false;
  int64_t ref_pixels = 0;
  int stride = 1;
  int64_t peak_rss = 0, volume_bytes = 0, image_bytes = 0;
  double io_s = std::numeric_limits<double>::quiet_NaN();
  // Whole-process runs (NaN / 0: not run for this row): T(1), T(K), K, per image = (T(K) - T(1)) / (K - 1).
  double whole_t1_s = std::numeric_limits<double>::quiet_NaN();
  double whole_tk_s = std::numeric_limits<double>::quiet_NaN();
  int whole_k = 0;
  double whole_per_image_s = std::numeric_limits<double>::quiet_NaN();
  double whole_speedup = std::numeric_limits<double>::quiet_NaN();  // plastimatch exact's / this row's
  double whole_vs_in_process() const { return whole_per_image_s / time_s; }
};

Csv csv_table(const std::vector<Row>& rows) {
  Csv csv(
      "ct,n,renderer,time_s,rays,rays_per_s,voxel_steps,voxel_steps_per_s,speedup_vs_plastimatch_exact,"
      "max_rel,median_rel,rms_rel,ref_pixels,ref_significant_pixels,reference_stride,peak_rss_bytes,"
      "volume_bytes,image_bytes,plastimatch_io_s,in_process_s,whole_process_per_image_s,whole_vs_in_process,"
      "whole_speedup_vs_plastimatch,whole_process_1_image_s,whole_process_k_images_s,whole_process_k");
  for (const Row& r : rows) {
    const bool steps = r.voxel_steps >= 0;
    csv.cell(r.ct).cell(r.n).cell(r.renderer_id).number(r.time_s).cell(r.rays).number(r.rays / r.time_s);
    csv.cell(steps ? std::to_string(r.voxel_steps) : "")
        .cell(steps ? bench::csv_number(r.voxel_steps / r.time_s) : "")
        .number(r.speedup);
    if (r.is_reference)
      csv.cell("").cell("").cell("");
    else
      csv.number(r.err.max_rel).number(r.err.median_rel).number(r.err.rms_rel);
    csv.cell(r.ref_pixels)
        .cell(r.is_reference ? "" : std::to_string(r.err.significant))
        .cell(r.stride)
        .cell(r.peak_rss >= 0 ? std::to_string(r.peak_rss) : std::string())
        .cell(r.volume_bytes)
        .cell(r.image_bytes)
        .number(r.io_s)
        .number(r.time_s)
        .number(r.whole_per_image_s)
        .number(r.whole_vs_in_process())
        .number(r.whole_speedup)
        .number(r.whole_t1_s)
        .number(r.whole_tk_s)
        .cell(r.whole_k > 0 ? std::to_string(r.whole_k) : std::string());
    csv.end_row();
  }
  return csv;
}

void print_table(const std::vector<Row>& rows) {
  std::printf("%-22s %5s  %-26s %9s %10s %10s %8s %10s %10s %10s %11s %8s %9s\n", "ct", "N", "renderer",
              "in_proc_s", "rays/s", "vsteps/s", "speedup", "max_rel", "median_rel", "rms_rel", "whole_s/img",
              "whole/in", "whole_spd");
  std::string last;
  for (const Row& r : rows) {
    const std::string block = r.ct + std::to_string(r.n);
    if (!last.empty() && block != last) std::printf("\n");
    last = block;
    std::printf("%-22s %5d  %-26s %9.4f %10.3g %10s %8s ", r.ct.c_str(), r.n, r.renderer.c_str(), r.time_s,
                r.rays / r.time_s, r.voxel_steps >= 0 ? fmt("%.3g", r.voxel_steps / r.time_s).c_str() : "-",
                std::isfinite(r.speedup) ? fmt("%.2f", r.speedup).c_str() : "-");
    if (r.is_reference)
      std::printf("%10s %10s %10s", "(ref)", "(ref)", "(ref)");
    else
      std::printf("%10.3g %10.3g %10.3g", r.err.max_rel, r.err.median_rel, r.err.rms_rel);
    std::printf(" %11s %8s %9s\n", bench::fmt_or_dash("%.4f", r.whole_per_image_s).c_str(),
                bench::fmt_or_dash("%.2f", r.whole_vs_in_process()).c_str(),
                bench::fmt_or_dash("%.2f", r.whole_speedup).c_str());
  }
}

// ---------------------------------------------------------------------------------
// The benchmark
// ---------------------------------------------------------------------------------

// One detector size of one CT. Phase 1 renders and times everything and keeps only the
// sampled pixels; phase 2 computes the reference for them. The reference's double mu
// (8 bytes a voxel) is thus allocated only after every render of ours was measured,
// and no full image outlives its size: the peak RSS of each of our rows is our own.
struct Case {
  std::string file, name, short_name;
  int n = 0, stride = 1;
  Imager imager;
  std::vector<int64_t> pixels;               // sampled pixels, r * n + c
  std::vector<std::vector<double>> sampled;  // one per row in `rows`, at `pixels`
  std::vector<Row> rows;                     // ours, then plastimatch exact and uniform when run
  double pm_exact_s = std::numeric_limits<double>::quiet_NaN();
};

// What one run of the benchmark carries from step to step.
struct ExactBench {
  ExactBench(const BenchOptions& o, const Common& c) : opt(o), common(c) {}
  const BenchOptions& opt;
  const Common& common;
  fs::path data_dir, out_dir;
  bench::PlastimatchPeer peer;
  std::optional<bench::ScratchDir> scratch;  // plastimatch's and the whole-process runs' files
  bool rss_windows = false;                  // every peak-RSS window could be reset
  int64_t rss_start = 0;
  std::vector<std::pair<std::string, int64_t>> load_peaks;  // per CT: reading + preparing
  double max_geometry_mm = 0;                               // derived imagers vs the requested view
  const Pose pose;                                          // identity: world = CT frame
  std::vector<Case> cases;
  ExactCaster::Path default_path = ExactCaster::Path::scalar;  // the path of the "ours (exact)" rows
  bool default_skip = true;           // its empty-space skipping (as a new caster has it: DRRLAB_EXACT_SKIP)
  double empty_bricks[2] = {-1, -1};  // per CT (kSharedCts order): the share of empty bricks
  std::vector<ExactCaster::Path> paths;                 // the other paths timed (--paths)
  fs::path self_exe;                                    // this executable (whole-process runs)
  double whole_exr_max_abs = 0, whole_exr_max_rel = 0;  // ours: 1-pose EXR vs the in-process render
  // plastimatch: gantry form vs -n/--vup (image 0: max |a - b| / max |b|, share of pixels off by more
  // than 1e-4 of the maximum, median relative difference; camera distance)
  double whole_pm_image0_rel = 0, whole_pm_image0_share = 0, whole_pm_image0_median = 0;
  double whole_pm_geometry_mm = 0;

  bool with_peer() const { return peer.found(); }
  bool with_whole() const { return !opt.no_whole; }
  // Starts a new peak-RSS window; remembers whether every one could be.
  void new_rss_window() { rss_windows = reset_peak_rss() && rss_windows; }
};

std::vector<double> sample(const std::vector<double>& image, const std::vector<int64_t>& pixels) {
  std::vector<double> v(pixels.size());
  for (size_t i = 0; i < pixels.size(); ++i) v[i] = image[static_cast<size_t>(pixels[i])];
  return v;
}

void check_options(const BenchOptions& opt, const fs::path& data_dir) {
  for (int n : opt.sizes)
    if (n < 1 || n > 16384) fail("--sizes", "detector size " + std::to_string(n) + " is outside 1..16384");
  if (opt.sizes.empty()) fail("--sizes", "no detector sizes given");
  for (const char* file : bench::kSharedCts) bench::require_shared_ct(data_dir / file);
}

// A case of `file` at size n: its sampled pixels and the requested view.
Case new_case(const BenchOptions& opt, const char* file, int n, const Vec3& iso) {
  Case c;
  c.file = file;
  c.name = bench::ct_name(file);
  c.short_name = ct_short_name(file);
  c.n = n;
  // Automatic: the smallest K with ceil(n / K) <= kMaxReferenceSide.
  c.stride = opt.reference_stride > 0 ? opt.reference_stride
                                      : std::max(1, (n + kMaxReferenceSide - 1) / kMaxReferenceSide);
  for (int r = 0; r < n; r += c.stride)
    for (int col = 0; col < n; col += c.stride) c.pixels.push_back(int64_t{r} * n + col);
  c.imager = bench::ap_imager(iso, n);
  return c;
}

// Our imager from plastimatch's projection file, checked against the requested view: if
// this fails, the options or the reading of its camera model are wrong, not the renderers.
void adopt_plastimatch_geometry(ExactBench& b, Case& c, const bench::PlastimatchRun& pm_exact,
                                const Vec3& iso) {
  const std::string ctx = c.name + " N=" + std::to_string(c.n) + ": plastimatch projection file";
  c.imager = bench::imager_from_projection(pm_exact.projection, c.n, c.n, ctx);
  const double d = bench::imager_distance_mm(c.imager, bench::ap_imager(iso, c.n));
  b.max_geometry_mm = std::max(b.max_geometry_mm, d);
  if (d > 1e-3)
    fail(ctx, "plastimatch's geometry is " + fmt("%.3g", d) + " mm away from the requested AP view");
  c.pm_exact_s = pm_exact.total_s;
}

// --repeat renders of the case, each into a fresh image (the previous one released first, so that two
// never coexist) with only the call timed, in a new peak-RSS window (the renders on top of what is
// resident: the volume): the times, the last image, its rays and voxel steps.
struct FreshRenders {
  std::vector<double> times;
  Image image;
  int64_t rays = 0, steps = 0;
};
FreshRenders time_fresh_renders(ExactBench& b, const ExactCaster& caster, const Case& c) {
  FreshRenders f;
  b.new_rss_window();
  for (int k = 0; k < b.opt.repeat; ++k) {
    f.image = Image();
    RenderStats stats;
    f.times.push_back(time_call([&] { f.image = caster.render(c.imager, b.pose, RenderRequest{}, &stats); }));
    f.rays = stats.rays;
    f.steps = stats.voxel_steps;
  }
  return f;
}

// Ours: only the render call is timed; the previous image is released first so that two
// never coexist. Then the same renders into the one image kept from the last
// (Renderer::render_into), as a batch or registration loop renders: the fresh output
// buffer's page faults (about 10 us per 4 KiB on these virtual machines) are then not part
// of the time. Same pixels. Appends both rows (and their samples) to `c`; returns our U.
std::vector<double> measure_ours(ExactBench& b, const ExactCaster& caster, Case& c, int64_t volume_bytes) {
  auto [times, image, rays, steps] = time_fresh_renders(b, caster, c);
  Row r;
  r.ct = c.name;
  r.ct_short = c.short_name;
  r.n = c.n;
  r.renderer = "ours (exact)";
  r.renderer_id = "ours";
  r.time_s = summarise_times(times, b.opt.median);
  r.rays = rays;
  r.voxel_steps = steps;
  r.stride = c.stride;
  r.ref_pixels = static_cast<int64_t>(c.pixels.size());
  r.volume_bytes = volume_bytes;
  r.image_bytes = static_cast<int64_t>(image.channels.size()) * image.width * image.height *
                  static_cast<int64_t>(sizeof(double));
  r.peak_rss = peak_rss_bytes();
  std::vector<double> reuse_times;
  for (int k = 0; k < b.opt.repeat; ++k)
    reuse_times.push_back(time_call([&] { caster.render_into(c.imager, b.pose, RenderRequest{}, image); }));
  Row reused = r;
  reused.renderer = "ours, reused image";
  reused.renderer_id = "ours_reused";
  reused.time_s = summarise_times(reuse_times, b.opt.median);
  std::vector<double> ours = std::move(*image.find("U"));
  image = Image();
  c.sampled.push_back(sample(ours, c.pixels));
  c.rows.push_back(r);
  c.sampled.push_back(c.sampled.back());
  c.rows.push_back(reused);
  return ours;
}

// The same as the "ours (exact)" row (fresh image per render, only the call timed) for the caster as
// it is now set (another path, or no skipping), appended with its samples. Every path and the skipping
// are meant to give the same bits: a difference is reported on stderr, its errors are in the row.
void measure_variant(ExactBench& b, const ExactCaster& caster, Case& c, const std::vector<double>& ours,
                     const std::string& label, const std::string& id) {
  const auto [times, image, rays, steps] = time_fresh_renders(b, caster, c);
  Row r = c.rows.front();
  r.renderer = label;
  r.renderer_id = id;
  r.time_s = summarise_times(times, b.opt.median);
  r.rays = rays;
  r.voxel_steps = steps;
  r.peak_rss = peak_rss_bytes();
  const std::vector<double>& U = image.channel("U");
  double max_diff = 0;
  int64_t differing = 0;
  for (size_t i = 0; i < U.size() && i < ours.size(); ++i)
    if (U[i] != ours[i]) {
      ++differing;
      max_diff = std::max(max_diff, std::abs(U[i] - ours[i]));
    }
  if (differing > 0)
    std::fprintf(stderr,
                 "drrlab: warning: %s N=%d: %s differs from ours (exact) in %lld pixels (max abs %.3g); "
                 "the paths are meant to give the same bits\n",
                 c.name.c_str(), c.n, label.c_str(), static_cast<long long>(differing), max_diff);
  c.sampled.push_back(sample(U, c.pixels));
  c.rows.push_back(r);
}

// The per-path rows (b.paths) and the row of the other skipping choice (on the default path); the
// caster is left as it was.
void measure_paths(ExactBench& b, ExactCaster& caster, Case& c, const std::vector<double>& ours) {
  for (ExactCaster::Path p : b.paths) {
    caster.set_path(p);
    measure_variant(b, caster, c, ours, std::string("ours (exact, ") + ExactCaster::path_name(p) + ")",
                    std::string("ours_") + ExactCaster::path_name(p));
  }
  // The other side of the empty-space skipping (a new caster chooses it by the share of empty bricks).
  caster.set_path(b.default_path);
  caster.set_skip_empty(!b.default_skip);
  measure_variant(b, caster, c, ours, b.default_skip ? "ours (exact, no skipping)" : "ours (exact, skipping)",
                  b.default_skip ? "ours_no_skip" : "ours_skip");
  caster.set_skip_empty(b.default_skip);
}

// ---------------------------------------------------------------------------------
// Whole-process runs
// ---------------------------------------------------------------------------------

struct WholeTimes {
  double t1 = std::numeric_limits<double>::quiet_NaN(), tk = std::numeric_limits<double>::quiet_NaN();
  int k = 0;
  double per_image() const { return (tk - t1) / (k - 1); }
};

void set_whole(Row& r, const WholeTimes& w) {
  r.whole_t1_s = w.t1;
  r.whole_tk_s = w.tk;
  r.whole_k = w.k;
  r.whole_per_image_s = w.per_image();
}

// A scene-v1 file: the CT `ct` (hu, the bench's mu_water: the same mu as bench::read_ct_mu), the
// imager `im` (JSON numbers round-trip exactly), `count` poses (pose k translated by k * kWholePoseStepMm
// in x), method exact, output `exr` with the default compression.
void write_whole_scene(const fs::path& path, const fs::path& ct, const Imager& im, int count,
                       const fs::path& exr) {
  const auto vec = [](const Vec3& v) { return nlohmann::json::array({v[0], v[1], v[2]}); };
  nlohmann::json poses = nlohmann::json::array();
  for (int k = 0; k < count; ++k)
    poses.push_back({{"parameterization", "euler"}, {"values", {k * kWholePoseStepMm, 0, 0, 0, 0, 0}}});
  const nlohmann::json scene = {{"scene", "drrlab-1"},
                                {"volume", {{"file", ct.string()}}},
                                {"attenuation", {{"model", "hu"}, {"mu_water", bench::kMuWaterPerMm}}},
                                {"imagers",
                                 {{{"name", "ap"},
                                   {"source", vec(im.source_w_mm)},
                                   {"detector",
                                    {{"center", vec(im.center_w_mm)},
                                     {"u", vec(im.u_w)},
                                     {"v", vec(im.v_w)},
                                     {"pixels", {im.cols, im.rows}},
                                     {"spacing", {im.du_mm, im.dv_mm}}}}}}},
                                {"poses", poses},
                                {"render", {{"method", "exact"}, {"derivatives", false}}},
                                {"output", {{"path", exr.string()}}}};
  write_file_atomically(path, scene.dump(2) + "\n", "whole-process scene");
}

// The one-pose run's EXR against the in-process render: equal to float32 rounding, else the
// scene does not give the bench's mu or rays.
void check_whole_exr(ExactBench& b, const Case& c, const fs::path& exr, const std::vector<double>& ours) {
  const std::vector<ExrPart> parts = read_exr(exr);
  const ExrPart* part = nullptr;
  for (const ExrPart& p : parts)
    if (p.name == "ap") part = &p;
  if (!part) fail(exr.string(), "no part \"ap\" in the whole-process run's image");
  if (part->image.width != c.n || part->image.height != c.n)
    fail(exr.string(), "whole-process image is " + std::to_string(part->image.width) + " x " +
                           std::to_string(part->image.height) + ", expected " + std::to_string(c.n) + " x " +
                           std::to_string(c.n));
  const std::vector<double>& U = part->image.channel("U");
  double max_abs = 0, max_rel = 0;
  for (size_t i = 0; i < U.size(); ++i) {
    const double d = std::abs(U[i] - ours[i]);
    max_abs = std::max(max_abs, d);
    if (ours[i] != 0) max_rel = std::max(max_rel, d / std::abs(ours[i]));
    // Rounding a double to float32 moves it by at most 2^-24 of itself (normal range).
    if (d > 0x1p-23 * std::abs(ours[i]) + 1e-37)
      fail(exr.string(), fmt("U differs from the in-process render by %.3g", d) + " at pixel " +
                             std::to_string(i) +
                             " (more than float32 rounding): the scene does not give the bench's mu or rays");
  }
  b.whole_exr_max_abs = std::max(b.whole_exr_max_abs, max_abs);
  b.whole_exr_max_rel = std::max(b.whole_exr_max_rel, max_rel);
}

// Ours as whole processes: `this-executable -q [--threads T] drr SCENE.json` for 1 and K poses.
WholeTimes measure_whole_ours(ExactBench& b, const Case& c, const std::vector<double>& ours) {
  WholeTimes w;
  w.k = b.opt.whole_poses;
  const fs::path dir = b.scratch->path();
  const fs::path ct = fs::absolute(b.data_dir / c.file);
  for (const int count : {1, w.k}) {
    const std::string tag = "whole_" + c.name + "_" + std::to_string(c.n) + "_" + std::to_string(count);
    const fs::path scene = dir / (tag + ".json"), exr = dir / (tag + ".exr"), log = dir / (tag + ".log");
    write_whole_scene(scene, ct, c.imager, count, exr);
    std::vector<std::string> argv{b.self_exe.string(), "-q"};
    if (b.common.threads > 0) argv.insert(argv.end(), {"--threads", std::to_string(b.common.threads)});
    argv.insert(argv.end(), {"drr", scene.string()});
    std::vector<double> times;
    for (int r = 0; r < b.opt.repeat; ++r) {
      times.push_back(
          bench::run_process_timed(argv, log, {}, "drrlab drr (whole-process run of " + tag + ")"));
      std::error_code ec;
      for (int p = 0; p < count; ++p) {
        const fs::path f = output_path_for_pose(exr, static_cast<size_t>(p), static_cast<size_t>(count));
        if (!fs::is_regular_file(f, ec))
          fail(f.string(), "the whole-process run wrote no such image (" + std::to_string(count) + " poses)");
      }
      if (count == 1 && r == 0) check_whole_exr(b, c, exr, ours);
      for (int p = 0; p < count; ++p)
        fs::remove(output_path_for_pose(exr, static_cast<size_t>(p), static_cast<size_t>(count)), ec);
    }
    std::error_code ec;
    fs::remove(scene, ec);
    fs::remove(log, ec);
    (count == 1 ? w.t1 : w.tk) = summarise_times(times, b.opt.median);
  }
  return w;
}

// plastimatch exact as whole processes of 1 and K images (gantry form), image 0 and its camera
// checked against the in-process (-n/--vup) run.
WholeTimes measure_whole_plastimatch(ExactBench& b, const Case& c, const bench::PlastimatchRun& pm_exact,
                                     const Vec3& iso, const fs::path& mha) {
  WholeTimes w;
  w.k = b.opt.whole_poses;
  const std::vector<double> single = bench::load_plastimatch_image(pm_exact.pfm, c.n);
  double single_max = 0;
  for (double v : single) single_max = std::max(single_max, std::abs(v));
  for (const int count : {1, w.k}) {
    const bench::PlastimatchViewsRun run =
        bench::run_plastimatch_views(b.peer.exe, "exact", c.n, iso, mha, b.scratch->path(), count,
                                     kWholeGantryStepDeg, b.opt.repeat, b.common.threads, b.opt.median);
    const std::string ctx = c.name + " N=" + std::to_string(c.n) + ": plastimatch gantry-form image 0 of " +
                            std::to_string(count);
    const Imager im = bench::imager_from_projection(run.projection0, c.n, c.n, ctx);
    const double d_mm = bench::imager_distance_mm(im, c.imager);
    if (d_mm > kWholeGeometryToleranceMm)
      fail(ctx, fmt("its camera is %.3g mm away from the -n/--vup view", d_mm));
    const std::vector<double> U = bench::load_plastimatch_image(run.pfm0, c.n);
    double max_diff = 0;
    int64_t off = 0;
    for (size_t i = 0; i < U.size(); ++i) {
      max_diff = std::max(max_diff, std::abs(U[i] - single[i]));
      if (std::abs(U[i] - single[i]) > 1e-4 * single_max) ++off;
    }
    const double rel = single_max > 0 ? max_diff / single_max : max_diff;
    const double share = static_cast<double>(off) / static_cast<double>(U.size());
    const double med = median_relative_difference(U, single);
    if (!(med <= kWholeImage0MedianTolerance) || !(share <= kWholeImage0OffShare))
      fail(ctx, fmt("differs from the -n/--vup image: median relative difference %.3g", med) +
                    fmt(", %.3g of the pixels off by more than 1e-4 of its maximum", share));
    b.whole_pm_image0_rel = std::max(b.whole_pm_image0_rel, rel);
    b.whole_pm_image0_share = std::max(b.whole_pm_image0_share, share);
    b.whole_pm_image0_median = std::max(b.whole_pm_image0_median, med);
    b.whole_pm_geometry_mm = std::max(b.whole_pm_geometry_mm, d_mm);
    std::error_code ec;
    fs::remove(run.pfm0, ec);
    fs::remove(fs::path(run.pfm0).replace_extension(".txt"), ec);
    (count == 1 ? w.t1 : w.tk) = run.wall_s;
  }
  return w;
}

// plastimatch uniform, then both plastimatch images sampled and their rows (after ours,
// whose row they copy); every row's speedup against plastimatch exact.
void add_plastimatch_rows(ExactBench& b, Case& c, const bench::PlastimatchRun& pm_exact, const Vec3& iso,
                          const fs::path& mha, const std::vector<double>& ours) {
  const int n = c.n;
  const bench::PlastimatchRun pm_uniform = bench::run_plastimatch(
      b.peer.exe, "uniform", n, iso, mha, b.scratch->path(), b.opt.repeat, b.common.threads, b.opt.median);
  {
    const std::vector<double> U = bench::load_plastimatch_image(pm_exact.pfm, n);
    // Guard against a plastimatch whose conventions differ from the one verified
    // in load_plastimatch_image(): a wrong flip showed a median of 2.7e-2 or more.
    const double m = median_relative_difference(U, ours);
    if (!(m < 0.02))
      std::fprintf(stderr,
                   "drrlab: warning: %s N=%d: plastimatch exact differs from ours by a median %.3g; "
                   "its image orientation may not be the one this benchmark assumes\n",
                   c.name.c_str(), n, m);
    c.sampled.push_back(sample(U, c.pixels));
  }
  c.sampled.push_back(sample(bench::load_plastimatch_image(pm_uniform.pfm, n), c.pixels));
  const Row ours_row = c.rows.front();
  for (const bench::PlastimatchRun* pm : {&pm_exact, &pm_uniform}) {
    Row q = ours_row;
    const bool is_exact = pm == &pm_exact;
    q.renderer = is_exact ? "plastimatch exact" : "plastimatch uniform";
    q.renderer_id = is_exact ? "plastimatch_exact" : "plastimatch_uniform";
    q.time_s = pm->total_s;
    q.io_s = pm->io_s;
    q.rays = int64_t{n} * n;
    q.voxel_steps = -1;
    q.image_bytes = int64_t{n} * n * static_cast<int64_t>(sizeof(float));
    // Not measured: RUSAGE_CHILDREN's ru_maxrss counts the RSS each child had as
    // a fork of this process before exec, so it reports ours, not plastimatch's.
    q.peak_rss = -1;
    c.rows.push_back(q);
  }
  for (Row& row : c.rows) row.speedup = c.pm_exact_s / row.time_s;
}

// Phase 1 for one size of one CT: plastimatch exact first (our imager is derived from its
// projection file), ours, then plastimatch uniform.
Case measure_case(ExactBench& b, ExactCaster& caster, const char* file, int n, const Vec3& iso,
                  const fs::path& mha, int64_t volume_bytes) {
  Case c = new_case(b.opt, file, n, iso);
  bench::PlastimatchRun pm_exact;
  if (b.with_peer()) {
    pm_exact = bench::run_plastimatch(b.peer.exe, "exact", n, iso, mha, b.scratch->path(), b.opt.repeat,
                                      b.common.threads, b.opt.median);
    adopt_plastimatch_geometry(b, c, pm_exact, iso);
  }
  const std::vector<double> ours = measure_ours(b, caster, c, volume_bytes);
  measure_paths(b, caster, c, ours);
  if (b.with_peer()) add_plastimatch_rows(b, c, pm_exact, iso, mha, ours);
  if (b.with_whole()) {
    Row* ours_row = nullptr;
    Row* pm_row = nullptr;
    for (Row& r : c.rows) {
      if (r.renderer_id == "ours") ours_row = &r;
      if (r.renderer_id == "plastimatch_exact") pm_row = &r;
    }
    set_whole(*ours_row, measure_whole_ours(b, c, ours));
    if (pm_row) {
      set_whole(*pm_row, measure_whole_plastimatch(b, c, pm_exact, iso, mha));
      ours_row->whole_speedup = pm_row->whole_per_image_s / ours_row->whole_per_image_s;
      pm_row->whole_speedup = 1.0;
    }
  }
  return c;
}

// Phase 1 for one CT: read and prepared (and written for plastimatch) in its own peak-RSS
// window, then every size.
void measure_ct(ExactBench& b, const char* file) {
  b.new_rss_window();
  const Volume mu = bench::read_ct_mu(b.data_dir / file);
  const Vec3 iso = mu.center_ct_mm();
  const int64_t volume_bytes = mu.voxel_count() * static_cast<int64_t>(sizeof(float));
  fs::path mha;
  if (b.with_peer()) {
    mha = b.scratch->path() / (bench::ct_name(file) + "_mu.mha");
    bench::write_identity_mha(mha, mu, bench::identity_reindex(mu));
  }
  ExactCaster caster(mu);  // as a new caster is: the default path and skipping (DRRLAB_EXACT_*)
  b.default_path = caster.path();
  b.default_skip = caster.skip_empty();
  b.empty_bricks[b.empty_bricks[0] < 0 ? 0 : 1] = caster.empty_brick_fraction();
  b.load_peaks.emplace_back(bench::ct_name(file), peak_rss_bytes());
  for (int n : b.opt.sizes) b.cases.push_back(measure_case(b, caster, file, n, iso, mha, volume_bytes));
  if (b.with_peer()) {
    std::error_code ec;
    fs::remove(mha, ec);
  }
}

// The reference over the case's sampled pixels; returns its wall time.
double reference_values(const Case& c, const Volume& geometry, const std::vector<double>& mu_ref,
                        const Eigen::Isometry3d& T_ct_w, std::vector<double>& ref) {
  const int n = c.n;
  ref.assign(c.pixels.size(), 0.0);
  ProgressReporter progress("reference " + c.short_name + " " + std::to_string(n),
                            static_cast<int64_t>(c.pixels.size()));
  const auto t0 = bench::Clock::now();
  tbb::parallel_for(
      tbb::blocked_range<size_t>(0, c.pixels.size(), 64), [&](const tbb::blocked_range<size_t>& r) {
        for (size_t i = r.begin(); i != r.end(); ++i) {
          const int col = static_cast<int>(c.pixels[i] % n);
          const int row = static_cast<int>(c.pixels[i] / n);
          ref[i] = static_cast<double>(siddon_reference(geometry, c.imager.source_w_mm,
                                                        c.imager.pixel_center_w(col, row), T_ct_w, &mu_ref));
        }
        progress.add(static_cast<int64_t>(r.size()));
      });
  const double ref_time = seconds_since(t0);
  progress.done();
  return ref_time;
}

Row reference_row(const Case& c, double ref_time) {
  Row q = c.rows.front();
  q.renderer = "reference (Siddon)";
  q.renderer_id = "reference";
  q.is_reference = true;
  q.time_s = ref_time;
  q.rays = static_cast<int64_t>(c.pixels.size());
  q.voxel_steps = -1;
  q.speedup = std::numeric_limits<double>::quiet_NaN();  // a sample of the rays: not comparable
  q.err = ErrorStats();
  q.image_bytes = q.rays * static_cast<int64_t>(sizeof(double));
  q.peak_rss = peak_rss_bytes();
  const Row none;  // not run as whole processes
  q.whole_t1_s = none.whole_t1_s;
  q.whole_tk_s = none.whole_tk_s;
  q.whole_k = none.whole_k;
  q.whole_per_image_s = none.whole_per_image_s;
  q.whole_speedup = none.whole_speedup;
  return q;
}

// Phase 2 for one CT: mu in double from the file's HU (read again, attenuation model Mu:
// values as stored), so that ours is charged only with its float32 storage; the errors
// of every row of its cases, and the reference's own row.
void reference_for_ct(ExactBench& b, const char* file) {
  b.new_rss_window();
  Volume geometry = read_volume(b.data_dir / file);
  apply_attenuation(geometry, AttenuationModel::Mu, bench::kMuWaterPerMm);
  std::vector<double> mu_ref(geometry.data.size());
  for (size_t i = 0; i < mu_ref.size(); ++i)
    mu_ref[i] = std::max(0.0, bench::kMuWaterPerMm * (1.0 + static_cast<double>(geometry.data[i]) / 1000.0));
  // siddon_reference() reads `values` instead of the float data when given them.
  geometry.data = std::vector<float>();
  const Eigen::Isometry3d T_ct_w = b.pose.T_ct_w();
  for (Case& c : b.cases) {
    if (c.file != file) continue;
    std::vector<double> ref;
    const double ref_time = reference_values(c, geometry, mu_ref, T_ct_w, ref);
    for (size_t k = 0; k < c.rows.size(); ++k) c.rows[k].err = error_stats(c.sampled[k], ref);
    c.rows.push_back(reference_row(c, ref_time));
  }
}

void print_report_header(const ExactBench& b) {
  std::printf(
      "drrlab bench exact: AP view, source %.0f mm from the volume centre, detector at %.0f mm, "
      "%.1f mm square; %s of %d run(s)\n",
      bench::kApSourceToIsoMm, bench::kApSourceToDetectorMm, bench::kApDetectorMm,
      b.opt.median ? "median" : "minimum", b.opt.repeat);
  std::printf(
      "reference: independent long-double Siddon on mu computed in double from HU, every K-th pixel "
      "(K = reference_stride in the CSV); errors over pixels with ref > %.0e * max(ref), RMS relative to "
      "max(ref)\n",
      kSignificantFraction);
  if (!b.peer.note.empty())
    std::printf("%s\n", b.peer.note.c_str());
  else
    std::printf(
        "plastimatch: %s (%s); in_proc_s (CSV time_s, in_process_s) = its \"Total time\" (render + writing "
        "its image, not reading the volume), ours: the render call; speedup = plastimatch exact in_proc_s / "
        "row in_proc_s\n",
        b.peer.exe.c_str(), bench::plastimatch_version(b.peer.exe).c_str());
  std::printf(
      "ours (exact): the default path %s, empty-space skipping as a new caster chooses it (on for a CT with "
      ">= %.0f%% empty bricks: abdomen %.1f%%, chest %.1f%%); rows \"ours (exact, PATH)\" time the other "
      "paths (--paths), \"ours (exact, skipping)\" / \"no skipping\" the other choice on the default path\n",
      ExactCaster::path_name(b.default_path), 100 * ExactCaster::kAutoSkipFraction, 100 * b.empty_bricks[0],
      100 * b.empty_bricks[1]);
  if (b.with_whole()) {
    std::printf(
        "whole process: whole_s/img = (T(K) - T(1)) / (K - 1), K = %d, T(N) the wall time from spawning to "
        "reaping one process that renders N images (%s of %d run(s)); whole/in = that / in_proc_s; "
        "whole_spd = plastimatch exact's whole_s/img / ours\n",
        b.opt.whole_poses, b.opt.median ? "median" : "minimum", b.opt.repeat);
    std::printf(
        "  ours: %s -q drr SCENE.json (the CT file, attenuation hu mu_water %.17g, the same imager, its "
        "numbers exact, pose k = translation k * %g mm in x, method exact, default output compression); its "
        "1-pose "
        "EXR equals the in-process render to float32 rounding (max abs diff %.3g, max rel %.3g)\n",
        b.self_exe.c_str(), bench::kMuWaterPerMm, kWholePoseStepMm, b.whole_exr_max_abs, b.whole_exr_max_rel);
    if (b.with_peer())
      std::printf(
          "  plastimatch: drr -i exact in one process of N images via its gantry form (it ignores -a with "
          "-n/--vup): -y pi/2 (1.9.4 reads it in radians) -N %g (degrees) -a N on the re-indexed mu MHA; "
          "image 0 vs the -n/--vup image: median rel diff %.2g, %.2g%% of pixels off by > 1e-4 of the "
          "maximum (up to %.2g of it: rays whose dropped last voxel flips); its camera within %.2g mm of our "
          "imager\n",
          kWholeGantryStepDeg, b.whole_pm_image0_median, 100 * b.whole_pm_image0_share, b.whole_pm_image0_rel,
          b.whole_pm_geometry_mm);
  }
  if (b.with_peer())
    std::printf(
        "geometry: our imager is derived from plastimatch's projection-matrix files; it lies within %.2g mm "
        "of the requested view (source and corner pixel centres)\n",
        b.max_geometry_mm);
  std::printf("\n");
}

void print_memory(const ExactBench& b, const std::vector<Row>& rows) {
  if (b.rss_windows)
    std::printf(
        "\nmemory: peak RSS (ru_maxrss) of this process, the high-water mark reset before each CT's load and "
        "each size's renders; %.1f MiB before any CT was read (libraries, thread pool)\n",
        mib(b.rss_start));
  else
    std::printf(
        "\nmemory: peak RSS (ru_maxrss) of this process, monotone over the run (the high-water mark could "
        "not be reset); %.1f MiB before any CT was read\n",
        mib(b.rss_start));
  for (const auto& [name, peak] : b.load_peaks)
    std::printf("  %-22s        load peak %7.1f MiB (reading the CT, mu, caster)\n", name.c_str(), mib(peak));
  for (const Row& r : rows)
    if (r.renderer_id == "ours")
      std::printf(
          "  %-22s %5d  render peak %7.1f MiB = start %.1f + %6.1f MiB; volume %5.1f MiB + image "
          "%5.1f MiB = %5.1f MiB\n",
          r.ct.c_str(), r.n, mib(r.peak_rss), mib(b.rss_start), mib(r.peak_rss - b.rss_start),
          mib(r.volume_bytes), mib(r.image_bytes), mib(r.volume_bytes + r.image_bytes));
}

void print_whole(const ExactBench& b, const std::vector<Row>& rows) {
  if (!b.with_whole()) return;
  std::printf("\nwhole process (wall time of one process: T(1) image, T(K) images, K = %d):\n",
              b.opt.whole_poses);
  std::printf("  %-22s %5s  %-20s %9s %9s %11s %9s\n", "ct", "N", "renderer", "T(1)_s", "T(K)_s",
              "whole_s/img", "in_proc_s");
  for (const Row& r : rows)
    if (r.whole_k > 0)
      std::printf("  %-22s %5d  %-20s %9.3f %9.3f %11.4f %9.4f\n", r.ct.c_str(), r.n, r.renderer.c_str(),
                  r.whole_t1_s, r.whole_tk_s, r.whole_per_image_s, r.time_s);
}

void write_error_plot(const fs::path& png, const std::vector<Row>& rows) {
  std::vector<Series> series;
  for (const char* id : {"ours", "ours_reused", "plastimatch_exact", "plastimatch_uniform"}) {
    Series s;
    for (const Row& r : rows) {
      if (r.renderer_id != id) continue;
      s.label = r.renderer;
      s.x.push_back(r.time_s);
      s.y.push_back(r.err.max_rel);
      s.point_labels.push_back(r.ct_short + " " + std::to_string(r.n));
    }
    if (!s.x.empty()) series.push_back(std::move(s));
  }
  write_plot_png(png, "drrlab bench exact: max relative error vs run time", "run time (s)",
                 "max relative error vs long-double Siddon", series, true, true);
}

// --paths: the named paths (each must be supported), else every supported one; less the default
// path, whose rows are "ours (exact)".
std::vector<ExactCaster::Path> chosen_paths(const std::vector<std::string>& names,
                                            ExactCaster::Path default_path) {
  std::vector<ExactCaster::Path> wanted;
  if (names.empty()) {
    for (ExactCaster::Path p :
         {ExactCaster::Path::scalar, ExactCaster::Path::avx2, ExactCaster::Path::avx512})
      if (ExactCaster::path_supported(p)) wanted.push_back(p);
  } else {
    for (const std::string& name : names) {
      const ExactCaster::Path p = ExactCaster::parse_path(name, "--paths");
      if (!ExactCaster::path_supported(p))
        fail("--paths", "path \"" + name + "\" is not supported by this build or CPU");
      if (std::find(wanted.begin(), wanted.end(), p) == wanted.end()) wanted.push_back(p);
    }
  }
  std::erase(wanted, default_path);
  return wanted;
}

void run_bench_exact(const BenchOptions& opt, const Common& common) {
  const auto guard = apply_common(common);
  const auto start = bench::Clock::now();
  ExactBench b(opt, common);
  b.data_dir = bench::data_folder(opt.data);
  check_options(opt, b.data_dir);
  b.peer = bench::locate_plastimatch(opt.no_plastimatch, opt.plastimatch);
  b.default_path = ExactCaster::default_path();
  b.paths = chosen_paths(opt.paths, b.default_path);
  if (b.with_whole()) b.self_exe = bench::self_executable();
  b.out_dir = opt.out;
  bench::make_output_folder(b.out_dir);
  if (b.with_peer() || b.with_whole())
    b.scratch.emplace(b.out_dir / ("tmp-bench-exact-" + std::to_string(getpid())));

  b.rss_windows = reset_peak_rss();
  b.rss_start = peak_rss_bytes();
  for (const char* file : bench::kSharedCts) measure_ct(b, file);
  for (const char* file : bench::kSharedCts) reference_for_ct(b, file);
  std::vector<Row> rows;
  for (const Case& c : b.cases) rows.insert(rows.end(), c.rows.begin(), c.rows.end());

  print_report_header(b);
  print_table(rows);
  print_whole(b, rows);
  print_memory(b, rows);
  const fs::path csv = b.out_dir / "bench_exact.csv";
  csv_table(rows).write(csv);
  const fs::path png = b.out_dir / "bench_exact_error_vs_time.png";
  write_error_plot(png, rows);
  std::printf("\nwrote %s\nwrote %s\n(total %.1f s)\n", csv.c_str(), png.c_str(), seconds_since(start));
}

}  // namespace

void add_bench_command(CLI::App& app, Common& common) {
  auto* bench = app.add_subcommand("bench", "Benchmarks: speed and accuracy against peers and references");
  bench->require_subcommand(1);
  auto opt = std::make_shared<BenchOptions>();
  auto* exact = bench->add_subcommand(
      "exact", "Exact caster vs plastimatch (exact, uniform) and a long-double Siddon on the shared CTs");
  exact->add_option("--data", opt->data,
                    "folder with abdomen_pelvis_ct_3mm.nii.gz and chest_ct_1p5mm.nii.gz (default: "
                    "$DRRLAB_DATA_DIR, else ../shared/data)");
  exact->add_option("--sizes", opt->sizes, "detector sizes N (N x N pixels), comma separated")
      ->delimiter(',')
      ->capture_default_str();
  exact->add_flag("--median", opt->median, "summarise the timed runs by their median (default: minimum)");
  exact->add_option("--repeat", opt->repeat, "timed runs per renderer (minimum, or median with --median)")
      ->check(CLI::Range(1, 1000))
      ->capture_default_str();
  exact->add_option("--out", opt->out, "output folder (CSV, PNG, scratch)")->capture_default_str();
  exact->add_flag("--no-plastimatch", opt->no_plastimatch, "do not run plastimatch");
  exact->add_flag("--no-whole", opt->no_whole,
                  "skip the whole-process runs (drrlab drr and plastimatch drr as separate processes)");
  exact
      ->add_option("--whole-poses", opt->whole_poses,
                   "K: the whole-process runs render 1 and K images; per image = (T(K) - T(1)) / (K - 1)")
      ->check(CLI::Range(2, 1000))
      ->capture_default_str();
  exact
      ->add_option("--paths", opt->paths,
                   "exact-caster code paths to time besides the default one (scalar, avx2, avx512; comma "
                   "separated; default: every one this build and CPU run)")
      ->delimiter(',');
  exact->add_option("--plastimatch", opt->plastimatch, "plastimatch executable (default: found on PATH)");
  exact
      ->add_option("--reference-stride", opt->reference_stride,
                   "reference on every K-th pixel in both directions (default: at most 16384 rays per image)")
      ->check(CLI::Range(1, 65536));
  // The global options also after the sub-subcommand (drrlab bench exact --threads 2).
  exact->add_option("--threads", common.threads, "worker threads (default: all cores)")
      ->check(CLI::Range(0, 4096));
  exact->add_flag("--quiet,-q", common.quiet, "no progress bar");
  exact->footer(
      "Writes OUT/bench_exact.csv and OUT/bench_exact_error_vs_time.png; prints the table on stdout.");
  exact->callback([opt, &common] { run_bench_exact(*opt, common); });
  add_bench_smooth_command(bench, common);
  add_bench_metrics_command(bench, common);
  add_bench_calib_command(bench, common);
#if DRRLAB_WITH_EMBREE
  add_bench_mesh_command(bench, common);
#endif
#ifdef DRRLAB_WITH_GL
  add_bench_gl_command(bench, common);
#endif
  add_bench_transgraph_command(bench, common);
}

}  // namespace drrlab::cli
