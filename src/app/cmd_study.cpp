// drrlab study SCENE.json --out-dir DIR: the chapter-7 experiment. Truth poses drawn over a range about
// poses[0], measured images simulated at each (simulation section, another renderer than the loop's),
// registrations from starts displaced from the truth, for every optimizer and metric asked for; pose
// errors, mTRE over a cube at the anatomy, failures flagged as the seed does (final cost above
// mean + 3 sigma) and by mTRE > 2 mm; a table, CSV files and PNG plots.
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <map>
#include <random>
#include <sstream>

#include "app/bench/bench_util.h"
#include "app/bench/plot.h"
#include "app/commands.h"
#include "core/error.h"
#include "core/progress.h"
#include "core/renderer_registry.h"
#include "core/scene.h"
#include "pipeline/pipeline.h"
#include "registration/imaging_chain.h"
#include "registration/objective.h"

namespace drrlab::cli {

namespace {

using namespace registration;

struct StudyOptions {
  std::string scene, out_dir, optimizers = "bfgs,lbfgs,nelder-mead,levenberg-marquardt",
                              metrics = "nc,slnc,vlnc,gc", image_type = "noisy", compare_method;
  int poses = 200;
  uint64_t seed = 1;
  double truth_mm = 15, truth_deg = 10, start_mm = 10, start_deg = 6, cube_mm = 60;
  int cube_points = 5;
};

std::vector<std::string> split(const std::string& s) {
  std::vector<std::string> out;
  std::stringstream in(s);
  std::string item;
  while (std::getline(in, item, ','))
    if (!item.empty()) out.push_back(item);
  return out;
}

// A random vector of uniform direction and length uniform in [0, r].
Vec3 random_offset(std::mt19937_64& rng, double r) {
  std::normal_distribution<double> n;
  Vec3 d(n(rng), n(rng), n(rng));
  while (d.norm() < 1e-12) d = Vec3(n(rng), n(rng), n(rng));
  return d.normalized() * (r * std::uniform_real_distribution<double>(0, 1)(rng));
}

struct Trial {
  Pose truth, start;
  double start_mtre_mm = 0;
  std::vector<MeasuredView> views;
};

struct Outcome {
  std::vector<double> error;  // pose values - truth values (mm, deg)
  double mtre_rms_mm = 0, mtre_max_mm = 0, final_cost = 0, seconds = 0;
  int evaluations = 0, gradient_evaluations = 0;
  std::string termination;
  double vs_compare_mm = NAN;  // RMS distance to the compare method's final pose over the cube
};

// RMS and max distance between the images of the cube's points under two poses.
std::pair<double, double> cube_distance(const Pose& a, const Pose& b, const std::vector<Vec3>& points) {
  const auto Ta = a.T_ct_w(), Tb = b.T_ct_w();
  double s = 0, m = 0;
  for (const Vec3& p : points) {
    const double d = (Ta * p - Tb * p).norm();
    s += d * d, m = std::max(m, d);
  }
  return {std::sqrt(s / static_cast<double>(points.size())), m};
}

double percentile(std::vector<double> v, double q) {
  if (v.empty()) return NAN;
  std::sort(v.begin(), v.end());
  const double at = q * static_cast<double>(v.size() - 1);
  const size_t lo = static_cast<size_t>(std::floor(at)), hi = std::min(lo + 1, v.size() - 1);
  return v[lo] + (at - static_cast<double>(lo)) * (v[hi] - v[lo]);
}

void run_study(const StudyOptions& o, const Common& common) {
  Scene scene = read_scene_file(o.scene);
  const std::string file = scene.file.string();
  const RegistrationSettings base = parse_registration_settings(scene, false);
  const SimulationSettings sim =
      preset(parse_image_type(o.image_type, "--image-type"), parse_simulation_settings(scene));
  require_distinct_model(scene, sim);
  std::vector<OptimizerKind> optimizers;
  for (const auto& s : split(o.optimizers)) optimizers.push_back(parse_optimizer(s, "--optimizers"));
  std::vector<MetricKind> metrics;
  for (const auto& s : split(o.metrics)) metrics.push_back(parse_metric(s, "--metrics"));
  if (optimizers.empty() || metrics.empty()) fail("--optimizers/--metrics", "nothing to run");
  if (o.poses < 1) fail("--poses", "must be >= 1");
  bench::make_output_folder(o.out_dir);
  const std::filesystem::path dir(o.out_dir);

  // The data: the voxel volume the simulation's renderer (and a compare method) needs, and the loop's
  // renderer.
  Scene sim_scene = scene;
  sim_scene.render.method = sim.method;
  sim_scene.render.method_settings = nullptr;
  sim_scene.render.derivatives = false;
  const SceneData data = load_scene_data(sim_scene);
  scene.render.derivatives = false;
  const auto renderer = make_renderer(scene, data);
  const bool has_derivatives = RendererRegistry::global().find(scene.render.method)->capabilities.derivatives;
  std::unique_ptr<Renderer> compare;
  if (!o.compare_method.empty()) {
    Scene c = scene;
    c.render.method = o.compare_method;
    c.render.method_settings = nullptr;
    c.render.precision = "float64";
    compare = make_renderer(c, data);
  }
  const SimulationRenderer truth_renderer(scene, sim, data);

  // The cube of mTRE points: cube_points^3 points over cube_mm about the rotation centre (the anatomy).
  const Pose& centre_pose = scene.poses[0];
  std::vector<Vec3> cube;
  for (int i = 0; i < o.cube_points; ++i)
    for (int j = 0; j < o.cube_points; ++j)
      for (int k = 0; k < o.cube_points; ++k) {
        const auto at = [&](int n) { return o.cube_mm * (n / double(o.cube_points - 1) - 0.5); };
        cube.push_back(centre_pose.center_w_mm + Vec3(at(i), at(j), at(k)));
      }

  // Trials: truth poses about poses[0] and starts about each truth (resampled while the renderer does not
  // cover the start: a Transgraph's range).
  std::mt19937_64 rng(o.seed);
  std::uniform_real_distribution<double> u(-1, 1);
  const Pose centre = reparameterize(centre_pose, PoseParameterization::Euler, centre_pose.center_w_mm);
  std::vector<Trial> trials(static_cast<size_t>(o.poses));
  int resampled = 0;
  {
    ProgressReporter progress("simulating measured images", o.poses, !common.quiet);
    for (int t = 0; t < o.poses; ++t) {
      Trial& trial = trials[static_cast<size_t>(t)];
      for (;;) {
        trial.truth = centre;
        for (int k = 0; k < 6; ++k) trial.truth.values[k] += (k < 3 ? o.truth_mm : o.truth_deg) * u(rng);
        trial.start = trial.truth;
        const Vec3 dt = random_offset(rng, o.start_mm), dr = random_offset(rng, o.start_deg);
        for (int k = 0; k < 3; ++k) trial.start.values[k] += dt[k], trial.start.values[k + 3] += dr[k];
        if (renderer->covers_pose(trial.start) && renderer->covers_pose(trial.truth)) break;
        ++resampled;
      }
      trial.start_mtre_mm = cube_distance(trial.start, trial.truth, cube).first;
      std::vector<double> U;
      for (size_t n = 0; n < scene.imagers.size(); ++n) {
        truth_renderer.render_U(scene.imagers[n], trial.truth, U);
        const SimulatedView v =
            simulate_view(U, scene.imagers[n], sim, view_seed(o.seed + 1000003ull * t, n));
        MeasuredView m;
        m.imager = scene.imagers[n];
        m.measured = v.U;
        m.what = "simulated " + scene.imagers[n].name + " view " + std::to_string(t);
        trial.views.push_back(std::move(m));
      }
      progress.add(1);
    }
    progress.done();
  }
  if (resampled > 0)
    std::fprintf(stderr,
                 "study: %d drawn starts or truths outside the renderer's pose range were drawn again\n",
                 resampled);

  struct Combo {
    OptimizerKind optimizer;
    MetricKind metric;
    std::vector<Outcome> outcomes;
  };
  std::vector<Combo> combos;
  for (OptimizerKind opt : optimizers)
    for (MetricKind m : metrics) {
      if (uses_residuals(opt) && !has_residuals(m)) continue;  // no least-squares form
      if (uses_gradient(opt) && !has_derivatives) continue;
      combos.push_back({opt, m, {}});
    }
  if (combos.empty())
    fail("--optimizers",
         "no optimizer and metric pair can run with render.method \"" + scene.render.method + "\"");
  bench::Csv rows(
      "optimizer,metric,trial,start_mtre_mm,err_tx_mm,err_ty_mm,err_tz_mm,err_rx_deg,err_ry_deg,err_rz_deg,"
      "mtre_rms_mm,"
      "mtre_max_mm,final_cost,evaluations,gradient_evaluations,seconds,termination,vs_compare_mm");
  {
    ProgressReporter progress("registering", static_cast<int64_t>(combos.size()) * o.poses, !common.quiet);
    for (Combo& combo : combos) {
      RegistrationSettings s = base;
      s.optimizer = combo.optimizer;
      s.metric.kind = combo.metric;
      for (size_t t = 0; t < trials.size(); ++t) {
        const Trial& trial = trials[t];
        const RegistrationResult r = register_views(*renderer, has_derivatives, trial.views, trial.start, s);
        Outcome out;
        const Pose p = reparameterize(r.pose, PoseParameterization::Euler, centre.center_w_mm);
        for (int k = 0; k < 6; ++k) out.error.push_back(p.values[k] - trial.truth.values[k]);
        std::tie(out.mtre_rms_mm, out.mtre_max_mm) = cube_distance(r.pose, trial.truth, cube);
        out.final_cost = r.final_cost, out.seconds = r.seconds;
        out.evaluations = r.evaluations, out.gradient_evaluations = r.gradient_evaluations;
        out.termination = r.termination;
        if (compare) {
          const RegistrationResult rc = register_views(*compare, true, trial.views, trial.start, s);
          out.vs_compare_mm = cube_distance(r.pose, rc.pose, cube).first;
        }
        rows.cell(to_string(combo.optimizer)).cell(to_string(combo.metric)).cell(static_cast<int>(t));
        rows.number(trial.start_mtre_mm);
        for (double e : out.error) rows.number(e);
        rows.number(out.mtre_rms_mm).number(out.mtre_max_mm).number(out.final_cost).cell(out.evaluations);
        rows.cell(out.gradient_evaluations)
            .number(out.seconds)
            .cell(out.termination)
            .number(out.vs_compare_mm);
        rows.end_row();
        combo.outcomes.push_back(out);
        progress.add(1);
      }
    }
    progress.done();
  }
  rows.write(dir / "study.csv");

  // The summary per combination.
  bench::Csv summary(
      "optimizer,metric,trials,success_rate,median_mtre_mm,p95_mtre_mm,cost_failures,mtre_failures,median_"
      "evaluations,"
      "median_gradient_evaluations,median_seconds,median_vs_compare_mm,max_vs_compare_mm");
  std::printf(
      "\nstudy: %d truth poses (+-%g mm, +-%g deg), starts up to %g mm / %g deg away, %s images, %s; mTRE "
      "over %d^3 points of a %g mm cube\n",
      o.poses, o.truth_mm, o.truth_deg, o.start_mm, o.start_deg, o.image_type.c_str(),
      scene.render.method.c_str(), o.cube_points, o.cube_mm);
  std::printf("%-20s %-5s %8s %9s %9s %8s %8s %7s %7s %8s %10s\n", "optimizer", "metric", "success",
              "med mTRE", "p95 mTRE", "fail:3s", "fail:2mm", "med ev", "med gr", "med s", "vs compare");
  std::vector<Series> cdf, hist, scatter;
  for (const Combo& c : combos) {
    std::vector<double> mtre, cost, ev, gr, sec, vs;
    for (const Outcome& out : c.outcomes) {
      mtre.push_back(out.mtre_rms_mm), cost.push_back(out.final_cost), ev.push_back(out.evaluations);
      gr.push_back(out.gradient_evaluations), sec.push_back(out.seconds);
      if (std::isfinite(out.vs_compare_mm)) vs.push_back(out.vs_compare_mm);
    }
    double mean = 0, var = 0;
    for (double v : cost) mean += v / static_cast<double>(cost.size());
    for (double v : cost)
      var += (v - mean) * (v - mean) / std::max<double>(1.0, static_cast<double>(cost.size()) - 1);
    const double flag = mean + 3 * std::sqrt(var);
    int cost_fail = 0, mtre_fail = 0, success = 0;
    for (const Outcome& out : c.outcomes) {
      cost_fail += out.final_cost > flag;
      mtre_fail += out.mtre_rms_mm > 2.0;
      success += out.mtre_rms_mm < 1.0;
    }
    const double rate = static_cast<double>(success) / static_cast<double>(c.outcomes.size());
    const double max_vs = vs.empty() ? NAN : *std::max_element(vs.begin(), vs.end());
    std::printf("%-20s %-5s %7.1f%% %9.3f %9.3f %8d %8d %7.0f %7.0f %8.3f %10s\n",
                to_string(c.optimizer).c_str(), to_string(c.metric).c_str(), 100 * rate, bench::median(mtre),
                percentile(mtre, 0.95), cost_fail, mtre_fail, bench::median(ev), bench::median(gr),
                bench::median(sec), vs.empty() ? "-" : bench::fmt("%.3f", bench::median(vs)).c_str());
    summary.cell(to_string(c.optimizer)).cell(to_string(c.metric)).cell(static_cast<int>(c.outcomes.size()));
    summary.number(rate)
        .number(bench::median(mtre))
        .number(percentile(mtre, 0.95))
        .cell(cost_fail)
        .cell(mtre_fail);
    summary.number(bench::median(ev)).number(bench::median(gr)).number(bench::median(sec));
    summary.number(vs.empty() ? NAN : bench::median(vs)).number(max_vs);
    summary.end_row();
    const std::string label = to_string(c.optimizer) + " " + to_string(c.metric);
    // mTRE CDF.
    Series s{label, {}, {}, {}, true};
    std::vector<double> sorted = mtre;
    std::sort(sorted.begin(), sorted.end());
    for (size_t k = 0; k < sorted.size(); ++k)
      s.x.push_back(std::max(sorted[k], 1e-4)), s.y.push_back(static_cast<double>(k + 1) / sorted.size());
    cdf.push_back(s);
    // Histogram of mTRE over log-spaced bins from 0.01 to 100 mm.
    Series h{label, {}, {}, {}, true};
    const int bins = 24;
    std::vector<double> count(bins, 0);
    for (double v : mtre) {
      const int b = static_cast<int>(std::floor((std::log10(std::max(v, 1e-2)) + 2) / 4 * bins));
      count[static_cast<size_t>(std::clamp(b, 0, bins - 1))] += 1;
    }
    for (int b = 0; b < bins; ++b)
      h.x.push_back(std::pow(10.0, -2 + 4 * (b + 0.5) / bins)), h.y.push_back(count[static_cast<size_t>(b)]);
    hist.push_back(h);
    Series sc{label, {}, {}, {}, false};
    for (size_t t = 0; t < c.outcomes.size(); ++t)
      sc.x.push_back(trials[t].start_mtre_mm), sc.y.push_back(std::max(c.outcomes[t].mtre_rms_mm, 1e-4));
    scatter.push_back(sc);
  }
  summary.write(dir / "summary.csv");
  write_plot_png(dir / "mtre_cdf.png", "mTRE CDF (" + o.image_type + " images, " + scene.render.method + ")",
                 "mTRE RMS over the cube (mm)", "fraction of registrations", cdf, true, false);
  write_plot_png(dir / "mtre_histogram.png", "mTRE histogram (" + o.image_type + " images)",
                 "mTRE RMS over the cube (mm)", "registrations", hist, true, false);
  write_plot_png(dir / "error_vs_start.png", "final mTRE against the start's mTRE", "start mTRE (mm)",
                 "final mTRE (mm)", scatter, false, true);
  std::printf("wrote %s, %s, %s, %s, %s\n", (dir / "study.csv").c_str(), (dir / "summary.csv").c_str(),
              (dir / "mtre_cdf.png").c_str(), (dir / "mtre_histogram.png").c_str(),
              (dir / "error_vs_start.png").c_str());
}

}  // namespace

void add_study_command(CLI::App& app, Common& common) {
  auto* cmd = app.add_subcommand("study",
                                 "The chapter-7 registration study: simulated truth poses, displaced "
                                 "starts, every optimizer and metric, mTRE tables and plots");
  auto o = std::make_shared<StudyOptions>();
  cmd->add_option("scene", o->scene,
                  "scene file (registration and simulation sections; poses[0] is the centre)")
      ->required();
  cmd->add_option("--out-dir", o->out_dir, "folder for study.csv, summary.csv and the PNG plots")->required();
  cmd->add_option("--poses", o->poses, "truth poses (default 200)");
  cmd->add_option("--seed", o->seed, "random seed of the poses and the noise (default 1)");
  cmd->add_option("--optimizers", o->optimizers, "comma-separated optimizers (default all)");
  cmd->add_option("--metrics", o->metrics, "comma-separated metrics (default nc,slnc,vlnc,gc)");
  cmd->add_option("--image-type", o->image_type, "clean, biased, noisy (default) or cluttered");
  cmd->add_option("--truth-mm", o->truth_mm, "truth translations uniform in +-this (default 15)");
  cmd->add_option("--truth-deg", o->truth_deg, "truth rotations uniform in +-this (default 10)");
  cmd->add_option("--start-mm", o->start_mm, "start translation offset up to this (default 10)");
  cmd->add_option("--start-deg", o->start_deg, "start rotation offset up to this (default 6)");
  cmd->add_option("--compare-method", o->compare_method,
                  "also register each trial with this render method (e.g. trilinear, the gradient truth) and "
                  "report the distance between the final poses");
  cmd->callback([&common, o] {
    const auto guard = apply_common(common);
    run_study(*o, common);
  });
}

}  // namespace drrlab::cli
