// drrlab bench smooth: error against run time of the smooth renderers (fixed-step
// sampler at several steps, exact trilinear integrator) for U and the derivative
// channels, and the finite-difference figure that shows why the exact caster's DRRs
// cannot be differentiated numerically.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <sstream>

#include "reference/analytic.h"
#include "core/phantom.h"
#include "pipeline/pipeline.h"
#include "app/bench/bench_common.h"
#include "app/commands.h"
#include "core/atomic_file.h"
#include "core/error.h"
#include "app/bench/plot.h"
#include "core/scene.h"

namespace drrlab::cli {

namespace {

namespace fs = std::filesystem;
using bench::ap_imager;
using bench::data_folder;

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

Timed render_timed(const Renderer& r, const Imager& im, const Pose& pose, bool derivatives, int repeat) {
  RenderRequest req;
  req.derivatives = derivatives;
  std::vector<double> times;
  Timed out;
  for (int k = 0; k < repeat; ++k) {
    const auto t0 = std::chrono::steady_clock::now();
    out.image = r.render(im, pose, req);
    times.push_back(bench::seconds_since(t0));
  }
  std::sort(times.begin(), times.end());
  out.seconds = times[times.size() / 2];
  return out;
}

// RMS of (a - b) over RMS of b, and max |a - b| over max |b|.
std::pair<double, double> rel_errors(const std::vector<double>& a, const std::vector<double>& b) {
  double se = 0, sb = 0, me = 0, mb = 0;
  for (size_t n = 0; n < a.size(); ++n) {
    const double e = a[n] - b[n];
    se += e * e;
    sb += b[n] * b[n];
    me = std::max(me, std::abs(e));
    mb = std::max(mb, std::abs(b[n]));
  }
  if (sb == 0) return {se == 0 ? 0.0 : INFINITY, me == 0 ? 0.0 : INFINITY};
  return {std::sqrt(se / sb), me / mb};
}

Scene method_scene(const std::string& method, double step_voxels = 0.5) {
  Scene s;
  s.render.method = method;
  s.render.step_voxels = step_voxels;
  return s;
}

struct Row {
  std::string ct, renderer, channel;
  double step = 0, seconds = 0, rel_rms = 0, rel_max = 0;
};

void run_smooth(const SmoothOptions& opt, const Common& common) {
  const fs::path dir = data_folder(opt.data);
  const fs::path out_dir = opt.out;
  fs::create_directories(out_dir);
  std::vector<Row> rows;
  std::vector<Series> u_series, d_series;
  const char* kCts[] = {"abdomen_pelvis_ct_3mm.nii.gz", "chest_ct_1p5mm.nii.gz"};
  Pose pose;  // a pose away from the identity, with a rotation centre at the isocentre
  pose.values = {2.0, -3.0, 1.5, 3.0, -2.0, 4.0};
  for (const char* name : kCts) {
    const fs::path file = dir / name;
    if (!fs::exists(file)) fail(file.string(), "shared CT not found (use --data or DRRLAB_DATA_DIR)");
    SceneData data;
    data.mu = read_volume(file);
    apply_attenuation(*data.mu, AttenuationModel::HU, 0.02);
    const Vec3 iso = data.mu->center_ct_mm();
    pose.center_w_mm = iso;
    const Imager im = ap_imager(iso, opt.size);
    const std::string ct = fs::path(name).stem().stem().string();
    const std::string tag = ct.rfind("abdomen", 0) == 0 ? "pelvis" : "chest";  // short legend names
    // Reference: the exact trilinear integral and its analytic derivatives.
    const auto tri = make_renderer(method_scene("trilinear"), data);
    const Timed ref = render_timed(*tri, im, pose, true, opt.repeat);
    const Timed ref_u = render_timed(*tri, im, pose, false, opt.repeat);
    const auto exact = make_renderer(method_scene("exact"), data);
    const Timed ex = render_timed(*exact, im, pose, false, opt.repeat);
    rows.push_back({ct, "exact (piecewise constant)", "U", 0, ex.seconds, NAN, NAN});
    rows.push_back({ct, "trilinear", "U", 0, ref_u.seconds, 0, 0});
    rows.push_back({ct, "trilinear", "U+derivatives", 0, ref.seconds, 0, 0});
    Series su{tag + " sampled", {}, {}, {}, true}, sd{tag + " sampled (worst dU/d*)", {}, {}, {}, true};
    for (double step : opt.steps) {
      const auto sampler = make_renderer(method_scene("sampled", step), data);
      const Timed u = render_timed(*sampler, im, pose, false, opt.repeat);
      const Timed d = render_timed(*sampler, im, pose, true, opt.repeat);
      const auto [urms, umax] = rel_errors(u.image.channel("U"), ref.image.channel("U"));
      rows.push_back({ct, "sampled", "U", step, u.seconds, urms, umax});
      su.x.push_back(u.seconds);
      su.y.push_back(urms);
      su.point_labels.push_back(std::to_string(step).substr(0, 4) + " vx");
      double worst = 0;
      for (const auto& ch : ref.image.names) {
        if (ch == "U") continue;
        const auto [drms, dmax] = rel_errors(d.image.channel(ch), ref.image.channel(ch));
        rows.push_back({ct, "sampled", ch, step, d.seconds, drms, dmax});
        worst = std::max(worst, drms);
      }
      sd.x.push_back(d.seconds);
      sd.y.push_back(worst);
      sd.point_labels.push_back(std::to_string(step).substr(0, 4) + " vx");
    }
    u_series.push_back(su);
    d_series.push_back(sd);
    // The trilinear integral is exact (error vs high-order quadrature <= 1e-12 in the
    // tests): plotted at 1e-12 so that it shows on the log axis.
    u_series.push_back({tag + " trilinear (at 1e-12)", {ref_u.seconds}, {1e-12}, {"exact"}, false});
    d_series.push_back({tag + " trilinear (at 1e-12)", {ref.seconds}, {1e-12}, {"exact"}, false});

    // Finite differences of dU/dtx with step h, for the exact caster and for the
    // trilinear field, against the trilinear field's analytic derivative.
    Series fd_exact{"FD of exact caster U", {}, {}, {}, true}, fd_tri{"FD of trilinear U", {}, {}, {}, true};
    const Imager small = ap_imager(iso, 64);
    const Image truth = tri->render(small, pose, RenderRequest{true, false, true, nullptr});
    const auto& dtx = truth.channel("dU/dtx");
    for (double h : {1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0, 3.0}) {
      for (int which = 0; which < 2; ++which) {
        const Renderer& r = which ? *tri : *exact;
        Pose p = pose, m = pose;
        p.values[0] += h;
        m.values[0] -= h;
        const Image ip = r.render(small, p, RenderRequest{}), im_ = r.render(small, m, RenderRequest{});
        const auto& up = ip.channel("U");
        const auto& um = im_.channel("U");
        std::vector<double> fd(up.size());
        for (size_t n = 0; n < fd.size(); ++n) fd[n] = (up[n] - um[n]) / (2 * h);
        const double e = rel_errors(fd, dtx).first;
        (which ? fd_tri : fd_exact).x.push_back(h);
        (which ? fd_tri : fd_exact).y.push_back(e);
        rows.push_back({ct, which ? "FD of trilinear U" : "FD of exact U", "dU/dtx", h, 0, e, NAN});
      }
    }
    write_plot_png(out_dir / ("bench_fd_" + ct + ".png"),
                   "FD of dU/dtx vs analytic trilinear dU/dtx (" + tag + ")",
                   "finite-difference step h (mm)", "relative RMS error", {fd_exact, fd_tri}, true, true);
  }
  // An analytic phantom: voxelised ellipsoids against their closed-form U and derivative
  // images. Every renderer then carries the voxelisation error too (the field is not the
  // phantom), so the curves flatten at the trilinear integrator's error: past that, a
  // finer sampler step buys nothing.
  {
    const EllipsoidPhantom phantom({{Vec3(0, 0, 0), Vec3(60, 45, 50), Vec3(0, 0, 15), 0.02},
                                    {Vec3(15, -10, 8), Vec3(14, 22, 12), Vec3(30, 10, -20), 0.015},
                                    {Vec3(-20, 12, -15), Vec3(9, 9, 25), Vec3(0, 45, 0), -0.008}});
    SceneData data;
    data.mu = voxelize(phantom, {100, 100, 100}, Vec3(-75, -75, -75), Vec3(75, 75, 75), 4);
    const Imager im = ap_imager(Vec3::Zero(), opt.size);
    Pose p = pose;
    p.center_w_mm = Vec3::Zero();
    const AnalyticRenderer analytic(phantom);
    const Timed truth = render_timed(analytic, im, p, true, 1);
    rows.push_back({"ellipsoids_1.5mm", "analytic (truth)", "U+derivatives", 0, truth.seconds, 0, 0});
    Series su{"phantom sampled", {}, {}, {}, true}, sd{"phantom sampled (worst dU/d*)", {}, {}, {}, true};
    Series tu{"phantom trilinear", {}, {}, {}, false}, td{"phantom trilinear", {}, {}, {}, false};
    auto measure = [&](const std::string& label, const Renderer& r, double step, Series& s_u, Series& s_d) {
      const Timed u = render_timed(r, im, p, false, opt.repeat);
      const Timed d = render_timed(r, im, p, true, opt.repeat);
      const auto [urms, umax] = rel_errors(u.image.channel("U"), truth.image.channel("U"));
      rows.push_back({"ellipsoids_1.5mm", label, "U", step, u.seconds, urms, umax});
      double worst = 0;
      for (const auto& ch : truth.image.names) {
        if (ch == "U") continue;
        const auto [drms, dmax] = rel_errors(d.image.channel(ch), truth.image.channel(ch));
        rows.push_back({"ellipsoids_1.5mm", label, ch, step, d.seconds, drms, dmax});
        worst = std::max(worst, drms);
      }
      const std::string point = step > 0 ? std::to_string(step).substr(0, 4) + " vx" : "exact";
      s_u.x.push_back(u.seconds), s_u.y.push_back(urms), s_u.point_labels.push_back(point);
      s_d.x.push_back(d.seconds), s_d.y.push_back(worst), s_d.point_labels.push_back(point);
    };
    measure("trilinear", *make_renderer(method_scene("trilinear"), data), 0, tu, td);
    for (double step : opt.steps) measure("sampled", *make_renderer(method_scene("sampled", step), data), step, su, sd);
    u_series.push_back(su), u_series.push_back(tu);
    d_series.push_back(sd), d_series.push_back(td);
  }

  // Table and CSV.
  std::printf("%-24s %-28s %-14s %8s %10s %12s %12s\n", "ct", "renderer", "channel", "step", "time_s", "rel_rms",
              "rel_max");
  const fs::path csv = out_dir / "bench_smooth.csv";
  std::ostringstream c;
  c << "ct,renderer,channel,step,time_s,rel_rms,rel_max\n";
  for (const auto& r : rows) {
    std::printf("%-24s %-28s %-14s %8.4g %10.4f %12.3e %12.3e\n", r.ct.c_str(), r.renderer.c_str(),
                r.channel.c_str(), r.step, r.seconds, r.rel_rms, r.rel_max);
    c << r.ct << "," << r.renderer << "," << r.channel << "," << r.step << "," << r.seconds << "," << r.rel_rms << ","
      << r.rel_max << "\n";
  }
  write_file_atomically(csv, c.str(), "CSV");
  write_plot_png(out_dir / "bench_smooth_U_error_vs_time.png",
                 "U: sampled vs exact trilinear, " + std::to_string(opt.size) + "^2",
                 "render time (s)", "relative RMS error (CTs: vs exact trilinear; phantom: vs analytic)", u_series,
                 true, true);
  write_plot_png(out_dir / "bench_smooth_derivative_error_vs_time.png",
                 "U + derivatives: sampled vs exact trilinear",
                 "render time (s)", "worst channel relative RMS error (as left)", d_series, true, true);
  std::printf("\nwrote %s and PNG plots in %s\n", csv.c_str(), out_dir.c_str());
  (void)common;
}

}  // namespace

void add_bench_smooth_command(CLI::App* bench, Common& common) {
  auto opt = std::make_shared<SmoothOptions>();
  auto* cmd = bench->add_subcommand(
      "smooth", "Fixed-step sampler vs exact trilinear integrator (U and derivatives) on the shared CTs, and the "
                "finite-difference figure");
  cmd->add_option("--data", opt->data, "folder with the shared CTs (default $DRRLAB_DATA_DIR, else ../shared/data)");
  cmd->add_option("--size", opt->size, "detector N (N x N)")->check(CLI::Range(8, 4096))->capture_default_str();
  cmd->add_option("--repeat", opt->repeat, "timed runs (median)")->check(CLI::Range(1, 100))->capture_default_str();
  cmd->add_option("--steps", opt->steps, "sampler steps in voxels, comma separated")->delimiter(',');
  cmd->add_option("--out", opt->out, "output folder")->capture_default_str();
  cmd->add_option("--threads", common.threads, "worker threads (default: all cores)")->check(CLI::Range(0, 4096));
  cmd->add_flag("--quiet,-q", common.quiet, "no progress bar");
  cmd->footer("Writes OUT/bench_smooth.csv, OUT/bench_smooth_*_error_vs_time.png and OUT/bench_fd_*.png.");
  cmd->callback([opt, &common] {
    const auto guard = apply_common(common);
    run_smooth(*opt, common);
  });
}

}  // namespace drrlab::cli
