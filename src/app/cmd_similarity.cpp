// drrlab similarity SCENE.json --out-dir DIR: the similarity curves of seed fig. 2.8-2.10. Each of the
// 6 euler parameters of the truth pose (poses[0]) is offset over +-range (the others fixed); the DRR
// rendered with render.method at each offset is compared, by every metric, with the simulated measured
// image of each image type (registration/imaging_chain.h: clean, biased, noisy, cluttered; simulated
// once per type with simulation.method at the truth pose, fixed seed). Each DRR is rendered once and
// every metric evaluated on it.
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <sstream>

#include "app/bench/bench_util.h"
#include "app/bench/plot.h"
#include "app/commands.h"
#include "core/atomic_file.h"
#include "core/error.h"
#include "core/progress.h"
#include "core/scene.h"
#include "pipeline/pipeline.h"
#include "registration/imaging_chain.h"
#include "registration/metrics.h"

namespace drrlab::cli {

namespace {

namespace fs = std::filesystem;
using registration::ImageType;
using registration::MetricKind;

std::vector<MetricKind> parse_metric_list(const std::string& text) {
  std::vector<MetricKind> out;
  std::stringstream in(text);
  std::string name;
  while (std::getline(in, name, ','))
    if (!name.empty()) out.push_back(registration::parse_metric(name, "--metrics"));
  if (out.empty()) fail("--metrics", "names no metric");
  return out;
}

struct Curve {
  std::vector<double> value;  // one per offset
};

}  // namespace

void add_similarity_command(CLI::App& app, Common& common) {
  auto* cmd = app.add_subcommand(
      "similarity",
      "Similarity curves about the truth pose (seed fig. 2.8-2.10): each euler parameter offset in turn, "
      "DRRs (render.method) against simulated clean, biased, noisy and cluttered images (simulation.method)");
  struct Args {
    std::string scene, out_dir, metrics = "nc,slnc,vlnc,gc";
    double range_mm = 5.0, range_deg = 5.0;
    int steps = 21, window = 11;
    uint64_t seed = 0;
    CLI::Option* seed_option = nullptr;
  };
  auto args = std::make_shared<Args>();
  cmd->add_option("scene", args->scene, "scene file; poses[0] is the truth pose")->required();
  cmd->add_option("--out-dir", args->out_dir,
                  "output folder (similarity.csv, peaks.csv, one PNG per curve set)")
      ->required();
  cmd->add_option("--range-mm", args->range_mm, "translation offsets over +-range (mm, default 5)")
      ->check(CLI::PositiveNumber);
  cmd->add_option("--range-deg", args->range_deg, "rotation offsets over +-range (deg, default 5)")
      ->check(CLI::PositiveNumber);
  cmd->add_option("--steps", args->steps, "offsets per parameter, odd so that 0 is one (default 21)");
  cmd->add_option("--window", args->window, "SLNC / VLNC window (pixels, odd, default 11)");
  cmd->add_option("--metrics", args->metrics, "comma-separated metrics (default nc,slnc,vlnc,gc)");
  args->seed_option =
      cmd->add_option("--seed", args->seed, "noise seed (overrides simulation.seed), 0 to 2^53 - 1")
          ->check(CLI::Range(uint64_t{0}, (uint64_t{1} << 53) - 1));
  cmd->footer(
      "Offsets are added to poses[0]'s euler values (a quaternion truth pose is converted about its "
      "centre). Exit status 0 on success; on error one line on stderr naming the file or option, status 1.");
  cmd->callback([&common, args] {
    const auto guard = apply_common(common);
    if (args->steps < 3 || args->steps % 2 == 0 || args->steps > 100001)
      fail("--steps",
           "must be odd and >= 3 (so that offset 0 is sampled), got " + std::to_string(args->steps));
    if (args->window < 3 || args->window % 2 == 0)
      fail("--window", "must be odd and >= 3, got " + std::to_string(args->window));
    const std::vector<MetricKind> metrics = parse_metric_list(args->metrics);
    const Scene scene = read_scene_file(args->scene);
    registration::SimulationSettings base = registration::parse_simulation_settings(scene);
    if (args->seed_option->count() > 0) base.seed = args->seed;
    registration::require_distinct_model(scene, base);
    const fs::path dir = args->out_dir;
    bench::make_output_folder(dir);
    { AtomicFile probe(dir / "similarity.csv", "CSV"); }  // writable, before any rendering

    Pose truth = scene.poses.front();
    if (truth.parameterization != PoseParameterization::Euler)
      truth = reparameterize(truth, PoseParameterization::Euler, truth.center_w_mm);
    const std::vector<std::string> params = truth.parameter_names();

    const auto t0 = std::chrono::steady_clock::now();
    const SceneData data = load_scene_data(scene);
    Scene model_scene = scene;
    model_scene.render.derivatives = false;
    const auto model = make_renderer(model_scene, data);
    const registration::SimulationRenderer truth_renderer(scene, base, data);
    const double prepare_s = bench::seconds_since(t0);

    const int S = args->steps;
    std::vector<double> offsets_mm(S), offsets_deg(S);
    for (int i = 0; i < S; ++i) {
      const double f = -1.0 + 2.0 * i / (S - 1);
      offsets_mm[i] = f * args->range_mm;
      offsets_deg[i] = f * args->range_deg;
    }
    offsets_mm[S / 2] = offsets_deg[S / 2] = 0.0;
    auto offset_of = [&](size_t k, int i) { return k < 3 ? offsets_mm[i] : offsets_deg[i]; };

    int64_t total = 0;
    for (const auto& im : scene.imagers) total += static_cast<int64_t>(im.cols) * im.rows * 6 * S;
    ProgressReporter bar("similarity " + scene.render.method, total, !common.quiet);
    RenderRequest request;
    request.want_U = true;
    request.want_L = scene.mu_air_per_mm != 0.0;
    request.progress = &bar;

    const size_t T = std::size(registration::kImageTypes), M = metrics.size();
    // curves[imager][type][metric][parameter]
    std::vector<std::vector<std::vector<std::vector<Curve>>>> curves(scene.imagers.size());
    std::vector<std::vector<int64_t>> clamped(scene.imagers.size(), std::vector<int64_t>(T, 0));
    double simulate_s = 0, render_s = 0, metric_s = 0;
    Image drr;
    for (size_t n = 0; n < scene.imagers.size(); ++n) {
      const Imager& im = scene.imagers[n];
      auto ts = std::chrono::steady_clock::now();
      std::vector<double> U_ct;
      truth_renderer.render_U(im, truth, U_ct);
      std::vector<std::vector<registration::Similarity>> sims(T);
      for (size_t t = 0; t < T; ++t) {
        const auto settings = registration::preset(registration::kImageTypes[t], base);
        auto view = registration::simulate_view(U_ct, im, settings, registration::view_seed(base.seed, n));
        clamped[n][t] = view.clamped_pixels;
        for (MetricKind kind : metrics) {
          registration::MetricOptions options;
          options.kind = kind;
          options.window = args->window;
          sims[t].emplace_back(options, view.U, im.cols, im.rows, std::vector<uint8_t>{},
                               "similarity (imager " + im.name + ")");
        }
      }
      simulate_s += bench::seconds_since(ts);
      curves[n].assign(T, std::vector<std::vector<Curve>>(M, std::vector<Curve>(6)));
      for (size_t k = 0; k < 6; ++k)
        for (int i = 0; i < S; ++i) {
          Pose pose = truth;
          pose.values[k] += offset_of(k, i);
          auto tr = std::chrono::steady_clock::now();
          model->render_into(im, pose, request, drr);
          if (request.want_L) add_air_attenuation(drr, im, scene.mu_air_per_mm, false);
          render_s += bench::seconds_since(tr);
          tr = std::chrono::steady_clock::now();
          const std::vector<double>& y = drr.channel("U");
          for (size_t t = 0; t < T; ++t)
            for (size_t m = 0; m < M; ++m) curves[n][t][m][k].value.push_back(sims[t][m].evaluate(y));
          metric_s += bench::seconds_since(tr);
        }
    }
    bar.done();

    // Outputs: the CSV, the peaks, one plot per (imager, image type, metric).
    bench::Csv csv("imager,image_type,metric,parameter,offset,value");
    bench::Csv peaks("imager,image_type,metric,parameter,peak_offset,peak_value,peak_to_side_drop");
    std::printf(
        "\nPeak offset (mm or deg; ideally 0) and peak-to-side drop of each curve, %s DRRs against "
        "%s images, +-%g mm, +-%g deg, %d steps:\n",
        scene.render.method.c_str(), base.method.c_str(), args->range_mm, args->range_deg, S);
    std::printf("%-10s %-10s %-6s", "imager", "image", "metric");
    for (const auto& p : params) std::printf(" %17s", p.c_str());
    std::printf("\n");
    for (size_t n = 0; n < scene.imagers.size(); ++n)
      for (size_t t = 0; t < T; ++t)
        for (size_t m = 0; m < M; ++m) {
          const std::string type = registration::to_string(registration::kImageTypes[t]);
          const std::string metric = registration::to_string(metrics[m]);
          std::printf("%-10s %-10s %-6s", scene.imagers[n].name.c_str(), type.c_str(), metric.c_str());
          std::vector<Series> series;
          for (size_t k = 0; k < 6; ++k) {
            const auto& v = curves[n][t][m][k].value;
            Series s;
            s.label = params[k] + (k < 3 ? " (mm)" : " (deg)");
            s.lines = true;
            for (int i = 0; i < S; ++i) {
              csv.cell(scene.imagers[n].name).cell(type).cell(metric).cell(params[k]);
              csv.number(offset_of(k, i)).number(v[i]);
              csv.end_row();
              s.x.push_back(offset_of(k, i));
              s.y.push_back(v[i]);
            }
            const int peak = static_cast<int>(std::max_element(v.begin(), v.end()) - v.begin());
            const double drop = v[peak] - 0.5 * (v.front() + v.back());
            peaks.cell(scene.imagers[n].name).cell(type).cell(metric).cell(params[k]);
            peaks.number(offset_of(k, peak)).number(v[peak]).number(drop);
            peaks.end_row();
            std::printf(" %+7.2f (%7.4f)", offset_of(k, peak), drop);
            series.push_back(std::move(s));
          }
          std::printf("\n");
          write_plot_png(dir / (scene.imagers[n].name + "_" + type + "_" + metric + ".png"),
                         metric + " of " + scene.render.method + " DRRs against the " + type + " image (" +
                             scene.imagers[n].name + ")",
                         "offset from the truth pose (mm for tx ty tz, deg for rx ry rz)", metric + " value",
                         series, false, false);
        }
    csv.write(dir / "similarity.csv");
    peaks.write(dir / "peaks.csv");
    for (size_t n = 0; n < scene.imagers.size(); ++n)
      for (size_t t = 0; t < T; ++t)
        if (clamped[n][t] > 0)
          std::printf("imager %s, %s image: %lld pixels clamped (simulation.clamp_counts)\n",
                      scene.imagers[n].name.c_str(),
                      registration::to_string(registration::kImageTypes[t]).c_str(),
                      static_cast<long long>(clamped[n][t]));
    const int64_t renders = static_cast<int64_t>(scene.imagers.size()) * 6 * S;
    std::printf(
        "prepare %.3f s; simulate %.3f s; %lld renders %.3f s (%.1f ms each); metrics %.3f s (%.2f ms "
        "per DRR for %zu)\nwrote %s/similarity.csv, peaks.csv and %zu PNGs\n",
        prepare_s, simulate_s, static_cast<long long>(renders), render_s, 1e3 * render_s / renders, metric_s,
        1e3 * metric_s / renders, T * M, dir.string().c_str(), scene.imagers.size() * T * M);
  });
}

}  // namespace drrlab::cli
