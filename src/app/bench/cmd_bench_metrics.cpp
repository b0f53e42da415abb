// drrlab bench metrics: time of the registration similarity metrics (src/registration/metrics.h) on
// 256^2 (or --size) DRRs of the shared CTs, value alone and with the full pose gradient from the 6
// derivative channels, for every metric and window; CSV and a table.
#include <cmath>
#include <cstdio>
#include <string>
#include <vector>

#include "app/bench/bench_util.h"
#include "app/commands.h"
#include "reference/trilinear.h"
#include "registration/metrics.h"

namespace drrlab::cli {

namespace {

namespace fs = std::filesystem;
using registration::MetricKind;

struct MetricsBenchOptions {
  std::string data, out = "out/bench";
  int size = 256, repeat = 50;
};

void run_metrics_bench(const MetricsBenchOptions& o) {
  bench::make_output_folder(o.out);
  const fs::path data = bench::data_folder(o.data);
  bench::Csv csv("ct,metric,window,size,us_value,us_value_and_gradient");
  std::printf("%-24s %-6s %6s %12s %22s\n", "ct", "metric", "window", "value (us)",
              "value + 6 gradients (us)");
  for (const char* file : bench::kSharedCts) {
    bench::require_shared_ct(data / file);
    const Volume mu = bench::read_ct_mu(data / file);
    const TrilinearIntegrator tri(mu);
    const Imager im = bench::ap_imager(mu, o.size);
    Pose truth, at;
    truth.center_w_mm = at.center_w_mm = mu.center_ct_mm();
    truth.values = {2, -3, 1.5, 4, -6, 10};
    at.values = {0, 0, 0, 0, 0, 0};
    const std::vector<double> measured = tri.render(im, truth, {}).channel("U");
    RenderRequest req;
    req.derivatives = true;
    const Image drr = tri.render(im, at, req);
    std::vector<const std::vector<double>*> d;
    for (const auto& p : at.parameter_names()) d.push_back(&drr.channel("dU/d" + p));
    for (auto [kind, window] : {std::pair{MetricKind::kNC, 0},
                                {MetricKind::kSLNC, 7},
                                {MetricKind::kSLNC, 11},
                                {MetricKind::kSLNC, 31},
                                {MetricKind::kVLNC, 7},
                                {MetricKind::kVLNC, 11},
                                {MetricKind::kVLNC, 31},
                                {MetricKind::kGC, 0}}) {
      registration::MetricOptions mo;
      mo.kind = kind;
      mo.window = window;
      const registration::Similarity s(mo, measured, im.cols, im.rows);
      std::vector<double> grad;
      std::vector<double> tv, tg;
      s.evaluate(drr.channel("U"));  // warm
      for (int r = 0; r < o.repeat; ++r) {
        tv.push_back(bench::time_call([&] { s.evaluate(drr.channel("U")); }));
        tg.push_back(bench::time_call([&] { s.evaluate(drr.channel("U"), d, &grad); }));
      }
      const double us_v = 1e6 * bench::median(tv), us_g = 1e6 * bench::median(tg);
      std::printf("%-24s %-6s %6d %12.1f %22.1f\n", bench::ct_name(file).c_str(),
                  registration::to_string(kind).c_str(), window, us_v, us_g);
      csv.cell(bench::ct_name(file))
          .cell(registration::to_string(kind))
          .cell(window)
          .cell(o.size)
          .number(us_v)
          .number(us_g)
          .end_row();
    }
  }
  csv.write(fs::path(o.out) / "bench_metrics.csv");
  std::printf("wrote %s/bench_metrics.csv\n", o.out.c_str());
}

}  // namespace

void add_bench_metrics_command(CLI::App* bench, Common& common) {
  auto opt = std::make_shared<MetricsBenchOptions>();
  auto* cmd =
      bench->add_subcommand("metrics", "Registration similarity metrics: time of value and pose gradient");
  cmd->add_option("--data", opt->data,
                  "folder with the shared CTs (default $DRRLAB_DATA_DIR, else ../shared/data)");
  cmd->add_option("--size", opt->size, "detector N (N x N)")
      ->check(CLI::Range(16, 4096))
      ->capture_default_str();
  cmd->add_option("--repeat", opt->repeat, "timed runs (median)")
      ->check(CLI::Range(1, 10000))
      ->capture_default_str();
  cmd->add_option("--out", opt->out, "output folder")->capture_default_str();
  cmd->add_option("--threads", common.threads, "worker threads (default: all cores)")
      ->check(CLI::Range(0, 4096));
  cmd->callback([opt, &common] {
    const auto guard = apply_common(common);
    run_metrics_bench(*opt);
  });
}

}  // namespace drrlab::cli
