// drrlab bench smooth: error against run time of the smooth renderers (fixed-step
// sampler at several steps, exact trilinear integrator) for U and the derivative
// channels, and the finite-difference figure that shows why the exact caster's DRRs
// cannot be differentiated numerically.
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <string>
#include <utility>
#include <vector>

#include "app/bench/bench_util.h"
#include "app/bench/plot.h"
#include "app/commands.h"
#include "core/error.h"
#include "core/phantom.h"
#include "core/scene.h"
#include "pipeline/pipeline.h"
#include "reference/analytic.h"

namespace drrlab::cli {

namespace {

namespace fs = std::filesystem;
using bench::ap_imager;
using bench::method_scene;

struct SmoothOptions {
  std::string data;
  std::string out = "out/bench";
  int size = 256;
  int repeat = 3;
  std::vector<double> steps{2.0, 1.0, 0.5, 0.25, 0.1};
};

struct Timed {
  Image image;
  double seconds = 0;
};

// `repeat` fresh renders; the image of the last, the median time.
Timed render_timed(const Renderer& r, const Imager& im, const Pose& pose, bool derivatives, int repeat) {
  RenderRequest req;
  req.derivatives = derivatives;
  std::vector<double> times;
  Timed out;
  for (int k = 0; k < repeat; ++k)
    times.push_back(bench::time_call([&] { out.image = r.render(im, pose, req); }));
  out.seconds = bench::median(std::move(times));
  return out;
}

struct Row {
  std::string ct, renderer, channel;
  double step = 0, seconds = 0, rel_rms = 0, rel_max = 0;
};

// Everything the benchmark reports: the table's rows and the two error-vs-time plots.
struct SmoothReport {
  std::vector<Row> rows;
  std::vector<Series> u_series, d_series;
};

// A renderer (at sampler step `step`, 0 for none) against `truth` (U + derivatives): a U
// render and a U + derivatives render, timed; one row per channel, and one point on s_u
// (U's relative RMS error) and on s_d (the worst derivative channel's).
void measure_against(SmoothReport& rep, const std::string& ct, const std::string& label, const Renderer& r,
                     double step, const Imager& im, const Pose& pose, const Image& truth, int repeat,
                     Series& s_u, Series& s_d) {
  const Timed u = render_timed(r, im, pose, false, repeat);
  const Timed d = render_timed(r, im, pose, true, repeat);
  const auto [urms, umax] = bench::relative_errors(u.image.channel("U"), truth.channel("U"));
  rep.rows.push_back({ct, label, "U", step, u.seconds, urms, umax});
  double worst = 0;
  for (const auto& ch : truth.names) {
    if (ch == "U") continue;
    const auto [drms, dmax] = bench::relative_errors(d.image.channel(ch), truth.channel(ch));
    rep.rows.push_back({ct, label, ch, step, d.seconds, drms, dmax});
    worst = std::max(worst, drms);
  }
  const std::string point = step > 0 ? std::to_string(step).substr(0, 4) + " vx" : "exact";
  s_u.x.push_back(u.seconds), s_u.y.push_back(urms), s_u.point_labels.push_back(point);
  s_d.x.push_back(d.seconds), s_d.y.push_back(worst), s_d.point_labels.push_back(point);
}

// Finite differences of dU/dtx with step h, for the exact caster and for the trilinear
// field, against the trilinear field's analytic derivative (64 x 64 AP view): rows and
// the figure OUT/bench_fd_<ct>.png.
void fd_figure(SmoothReport& rep, const std::string& ct, const std::string& tag, const Vec3& iso,
               const Pose& pose, const Renderer& tri, const Renderer& exact, const fs::path& out_dir) {
  Series fd_exact{"FD of exact caster U", {}, {}, {}, true}, fd_tri{"FD of trilinear U", {}, {}, {}, true};
  const Imager small = ap_imager(iso, 64);
  const Image truth = tri.render(small, pose, RenderRequest{true, false, true, nullptr});
  const auto& dtx = truth.channel("dU/dtx");
  for (double h : {1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0, 3.0}) {
    for (int which = 0; which < 2; ++which) {
      const Renderer& r = which ? tri : exact;
      Pose p = pose, m = pose;
      p.values[0] += h;
      m.values[0] -= h;
      const Image ip = r.render(small, p, RenderRequest{}), im_ = r.render(small, m, RenderRequest{});
      const auto& up = ip.channel("U");
      const auto& um = im_.channel("U");
      std::vector<double> fd(up.size());
      for (size_t n = 0; n < fd.size(); ++n) fd[n] = (up[n] - um[n]) / (2 * h);
      const double e = bench::relative_errors(fd, dtx).rms;
      (which ? fd_tri : fd_exact).x.push_back(h);
      (which ? fd_tri : fd_exact).y.push_back(e);
      rep.rows.push_back({ct, which ? "FD of trilinear U" : "FD of exact U", "dU/dtx", h, 0, e, NAN});
    }
  }
  write_plot_png(out_dir / ("bench_fd_" + ct + ".png"),
                 "FD of dU/dtx vs analytic trilinear dU/dtx (" + tag + ")", "finite-difference step h (mm)",
                 "relative RMS error", {fd_exact, fd_tri}, true, true);
}

// One shared CT: the exact caster, the trilinear integral (the reference: exact for its
// field, with analytic derivatives) and the sampler at every step; then the FD figure.
void measure_ct(SmoothReport& rep, const SmoothOptions& opt, const fs::path& file, Pose& pose,
                const fs::path& out_dir) {
  bench::require_shared_ct(file);
  SceneData data;
  data.mu = bench::read_ct_mu(file);
  const Vec3 iso = data.mu->center_ct_mm();
  pose.center_w_mm = iso;
  const Imager im = ap_imager(iso, opt.size);
  const std::string ct = bench::ct_name(file);
  const std::string tag = bench::ct_tag(ct);  // short legend names
  const auto tri = make_renderer(method_scene("trilinear"), data);
  const Timed ref = render_timed(*tri, im, pose, true, opt.repeat);
  const Timed ref_u = render_timed(*tri, im, pose, false, opt.repeat);
  const auto exact = make_renderer(method_scene("exact"), data);
  const Timed ex = render_timed(*exact, im, pose, false, opt.repeat);
  rep.rows.push_back({ct, "exact (piecewise constant)", "U", 0, ex.seconds, NAN, NAN});
  rep.rows.push_back({ct, "trilinear", "U", 0, ref_u.seconds, 0, 0});
  rep.rows.push_back({ct, "trilinear", "U+derivatives", 0, ref.seconds, 0, 0});
  Series su{tag + " sampled", {}, {}, {}, true}, sd{tag + " sampled (worst dU/d*)", {}, {}, {}, true};
  for (double step : opt.steps)
    measure_against(rep, ct, "sampled", *make_renderer(method_scene("sampled", step), data), step, im, pose,
                    ref.image, opt.repeat, su, sd);
  rep.u_series.push_back(su);
  rep.d_series.push_back(sd);
  // The trilinear integral is exact (error vs high-order quadrature <= 1e-12 in the
  // tests): plotted at 1e-12 so that it shows on the log axis.
  rep.u_series.push_back({tag + " trilinear (at 1e-12)", {ref_u.seconds}, {1e-12}, {"exact"}, false});
  rep.d_series.push_back({tag + " trilinear (at 1e-12)", {ref.seconds}, {1e-12}, {"exact"}, false});
  fd_figure(rep, ct, tag, iso, pose, *tri, *exact, out_dir);
}

// An analytic phantom: voxelised ellipsoids against their closed-form U and derivative
// images. Every renderer then carries the voxelisation error too (the field is not the
// phantom), so the curves flatten at the trilinear integrator's error: past that, a
// finer sampler step buys nothing.
void measure_phantom(SmoothReport& rep, const SmoothOptions& opt, const Pose& pose) {
  const EllipsoidPhantom phantom = bench::bench_phantom();
  SceneData data;
  data.mu = bench::voxelize_bench_phantom(phantom);
  const Imager im = ap_imager(Vec3::Zero(), opt.size);
  Pose p = pose;
  p.center_w_mm = Vec3::Zero();
  const AnalyticRenderer analytic(phantom);
  const Timed truth = render_timed(analytic, im, p, true, 1);
  rep.rows.push_back({bench::kPhantomName, "analytic (truth)", "U+derivatives", 0, truth.seconds, 0, 0});
  Series su{"phantom sampled", {}, {}, {}, true}, sd{"phantom sampled (worst dU/d*)", {}, {}, {}, true};
  Series tu{"phantom trilinear", {}, {}, {}, false}, td{"phantom trilinear", {}, {}, {}, false};
  measure_against(rep, bench::kPhantomName, "trilinear", *make_renderer(method_scene("trilinear"), data), 0,
                  im, p, truth.image, opt.repeat, tu, td);
  for (double step : opt.steps)
    measure_against(rep, bench::kPhantomName, "sampled", *make_renderer(method_scene("sampled", step), data),
                    step, im, p, truth.image, opt.repeat, su, sd);
  rep.u_series.push_back(su), rep.u_series.push_back(tu);
  rep.d_series.push_back(sd), rep.d_series.push_back(td);
}

// The table on stdout, OUT/bench_smooth.csv and the two error-vs-time plots.
void report(const SmoothReport& rep, const SmoothOptions& opt, const fs::path& out_dir) {
  std::printf("%-24s %-28s %-14s %8s %10s %12s %12s\n", "ct", "renderer", "channel", "step", "time_s",
              "rel_rms", "rel_max");
  const fs::path csv_path = out_dir / "bench_smooth.csv";
  bench::Csv csv("ct,renderer,channel,step,time_s,rel_rms,rel_max");
  for (const auto& r : rep.rows) {
    std::printf("%-24s %-28s %-14s %8.4g %10.4f %12.3e %12.3e\n", r.ct.c_str(), r.renderer.c_str(),
                r.channel.c_str(), r.step, r.seconds, r.rel_rms, r.rel_max);
    // %.6g: as an ostream writes a double by default (non-finite values as nan / inf).
    csv.cell(r.ct).cell(r.renderer).cell(r.channel);
    for (double v : {r.step, r.seconds, r.rel_rms, r.rel_max}) csv.cell(bench::fmt("%.6g", v));
    csv.end_row();
  }
  csv.write(csv_path);
  write_plot_png(out_dir / "bench_smooth_U_error_vs_time.png",
                 "U: sampled vs exact trilinear, " + std::to_string(opt.size) + "^2", "render time (s)",
                 "relative RMS error (CTs: vs exact trilinear; phantom: vs analytic)", rep.u_series, true,
                 true);
  write_plot_png(out_dir / "bench_smooth_derivative_error_vs_time.png",
                 "U + derivatives: sampled vs exact trilinear", "render time (s)",
                 "worst channel relative RMS error (as left)", rep.d_series, true, true);
  std::printf("\nwrote %s and PNG plots in %s\n", csv_path.c_str(), out_dir.c_str());
}

void run_smooth(const SmoothOptions& opt) {
  const fs::path dir = bench::data_folder(opt.data);
  const fs::path out_dir = opt.out;
  bench::make_output_folder(out_dir);
  SmoothReport rep;
  Pose pose;  // a pose away from the identity, with a rotation centre at the isocentre
  pose.values = {2.0, -3.0, 1.5, 3.0, -2.0, 4.0};
  for (const char* name : bench::kSharedCts) measure_ct(rep, opt, dir / name, pose, out_dir);
  measure_phantom(rep, opt, pose);
  report(rep, opt, out_dir);
}

}  // namespace

void add_bench_smooth_command(CLI::App* bench, Common& common) {
  auto opt = std::make_shared<SmoothOptions>();
  auto* cmd = bench->add_subcommand(
      "smooth",
      "Fixed-step sampler vs exact trilinear integrator (U and derivatives) on the shared CTs, and the "
      "finite-difference figure");
  cmd->add_option("--data", opt->data,
                  "folder with the shared CTs (default $DRRLAB_DATA_DIR, else ../shared/data)");
  cmd->add_option("--size", opt->size, "detector N (N x N)")
      ->check(CLI::Range(8, 4096))
      ->capture_default_str();
  cmd->add_option("--repeat", opt->repeat, "timed runs (median)")
      ->check(CLI::Range(1, 100))
      ->capture_default_str();
  cmd->add_option("--steps", opt->steps, "sampler steps in voxels, comma separated")->delimiter(',');
  cmd->add_option("--out", opt->out, "output folder")->capture_default_str();
  cmd->add_option("--threads", common.threads, "worker threads (default: all cores)")
      ->check(CLI::Range(0, 4096));
  cmd->add_flag("--quiet,-q", common.quiet, "no progress bar");
  cmd->footer("Writes OUT/bench_smooth.csv, OUT/bench_smooth_*_error_vs_time.png and OUT/bench_fd_*.png.");
  cmd->callback([opt, &common] {
    const auto guard = apply_common(common);
    run_smooth(*opt);
  });
}

}  // namespace drrlab::cli
