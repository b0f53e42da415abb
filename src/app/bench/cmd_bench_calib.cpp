// drrlab bench calib-distortion: the 2D<->2D calibration (calib/distortion.h) against detection noise:
// a 77-ball plate (11 x 7 balls, 27 mm apart) filling a 1024 x 640 image of 0.3 mm pixels with a -5 %
// radial distortion at 500 px and a mildly projective plate, at noise levels 0 .. 0.4 mm (per axis, at
// the plate), many trials each. Reported per level: the residual RMS against its prediction
// sigma sqrt(2 (1 - 11 / 2n)), the model's recovery error (px) inside the balls' region and over the whole
// detector (extrapolated beyond the outer balls), the seed's fit alone and refined, kappa's and the
// centre's errors, OpenCV's findHomography against H, and the time. CSV, a table and two PNG plots
// (recovery error and residual RMS against noise).
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <random>

#include "app/bench/bench_util.h"
#include "app/bench/plot.h"
#include "app/commands.h"
#include "calib/distortion.h"

namespace drrlab::cli {

namespace {

struct CalibBenchOptions {
  std::string out = "out/bench";
  int trials = 20;
};

constexpr int kCols = 1024, kRows = 640;

Distortion bench_truth() {
  Distortion d;
  d.kappa = -2e-7;  // -5 % at 500 px from the centre; fold radius 1291 px, beyond the corners (724 px)
  d.center_px = Eigen::Vector2d(517.3, 318.6);
  d.H << 0.3, 0.004, -155.0, -0.003, 0.302, -98.0, 1.5e-5, -8e-6, 1.0;
  return d;
}

void run_calib_bench(const CalibBenchOptions& o) {
  bench::make_output_folder(o.out);
  const Distortion truth = bench_truth();
  truth.validate(kCols, kRows, "bench model");
  bench::Csv csv(
      "noise_mm,trials,rms_mm,rms_predicted_mm,recovery_plate_px_median,recovery_plate_px_max,recovery_"
      "detector_px_median,"
      "nelder_mead_recovery_plate_px_median,"
      "kappa_rel_err_median,center_err_px_median,opencv_diff_mm_max,outliers_flagged,seconds_median");
  std::printf("%9s %10s %10s %12s %12s %12s %12s %11s %10s %10s %8s\n", "noise mm", "rms mm", "predicted",
              "plate px med", "plate px max", "detector px", "NM plate px", "kappa rel", "centre px",
              "cv diff mm", "ms");
  Series rec{"plate, LM", {}, {}, {}, true}, rec_nm{"plate, seed NM", {}, {}, {}, true},
      rec_det{"detector, LM", {}, {}, {}, true};
  Series rms{"residual RMS", {}, {}, {}, true}, pred{"predicted", {}, {}, {}, true};
  double noiseless = 0;
  for (double sigma : {0.0, 0.005, 0.01, 0.025, 0.05, 0.1, 0.2, 0.4}) {
    std::vector<double> r_rms, r_rec, r_det, r_nm, r_k, r_c, r_t;
    double cv = 0;
    int flagged = 0;
    const int trials = sigma == 0 ? 1 : o.trials;
    for (int t = 0; t < trials; ++t) {
      std::mt19937_64 rng(1000 + t);
      std::normal_distribution<double> n(0.0, 1.0);
      calib::DistortionPoints pts;
      pts.pixels = std::array<int, 2>{kCols, kRows};
      for (int j = 0; j < 7; ++j)
        for (int i = 0; i < 11; ++i) {
          const Eigen::Vector2d p(-135.0 + 27.0 * i, -81.0 + 27.0 * j);
          const Eigen::Vector2d u = truth.image_px(p + sigma * Eigen::Vector2d(n(rng), n(rng)), "bench");
          pts.plate_mm.push_back(p), pts.image_px.emplace_back(u);
        }
      const calib::DistortionFit fit = calib::fit_distortion(pts, {}, "bench");
      r_rms.push_back(fit.rms_mm);
      // The balls' region: the bounding box of their true image positions.
      double c0 = 1e9, r0 = 1e9, c1 = -1e9, r1 = -1e9;
      for (const auto& p : pts.plate_mm) {
        const Eigen::Vector2d u = truth.image_px(p, "bench");
        c0 = std::min(c0, u.x()), c1 = std::max(c1, u.x()), r0 = std::min(r0, u.y()),
        r1 = std::max(r1, u.y());
      }
      r_rec.push_back(calib::distortion_recovery_error_px(truth, fit.model, c0, r0, c1, r1));
      r_det.push_back(calib::distortion_recovery_error_px(truth, fit.model, kCols, kRows));
      r_nm.push_back(calib::distortion_recovery_error_px(truth, fit.nelder_mead.model, c0, r0, c1, r1));
      r_k.push_back(std::abs(fit.model.kappa / truth.kappa - 1));
      r_c.push_back((fit.model.center_px - truth.center_px).norm());
      r_t.push_back(fit.seconds);
      cv = std::max(cv, fit.opencv_max_difference_mm);
      flagged += static_cast<int>(fit.outliers.size());
    }
    auto median = [](std::vector<double> v) {
      std::sort(v.begin(), v.end());
      return v[v.size() / 2];
    };
    double ms = 0;
    for (double v : r_rms) ms += v * v;
    const double rms_mm = std::sqrt(ms / r_rms.size());
    const double predicted = sigma * std::sqrt(2.0 * (1.0 - 11.0 / 154.0));
    const double rec_med = median(r_rec), rec_max = *std::max_element(r_rec.begin(), r_rec.end());
    std::printf("%9.3f %10.4g %10.4g %12.4g %12.4g %12.4g %12.4g %11.3g %10.4g %10.3g %8.2f\n", sigma, rms_mm,
                predicted, rec_med, rec_max, median(r_det), median(r_nm), median(r_k), median(r_c), cv,
                1e3 * median(r_t));
    csv.number(sigma)
        .cell(trials)
        .number(rms_mm)
        .number(predicted)
        .number(rec_med)
        .number(rec_max)
        .number(median(r_det))
        .number(median(r_nm))
        .number(median(r_k))
        .number(median(r_c))
        .number(cv)
        .cell(flagged)
        .number(median(r_t));
    csv.end_row();
    if (sigma == 0) {  // the noiseless row is in the table and the plot's title, not on the log axes
      noiseless = rec_med;
      continue;
    }
    rec.x.push_back(sigma), rec.y.push_back(rec_med), rec_nm.x.push_back(sigma),
        rec_nm.y.push_back(median(r_nm));
    rec_det.x.push_back(sigma), rec_det.y.push_back(median(r_det));
    rms.x.push_back(sigma), rms.y.push_back(rms_mm), pred.x.push_back(sigma), pred.y.push_back(predicted);
  }
  const std::filesystem::path out(o.out);
  csv.write(out / "calib_distortion.csv");
  write_plot_png(out / "calib_distortion_recovery.png",
                 "2D<->2D calibration: map recovery, median of trials (noiseless: " +
                     bench::fmt("%.2g", noiseless) + " px)",
                 "detection noise per axis at the plate (mm)", "max pixel error (px)", {rec, rec_nm, rec_det},
                 true, true);
  write_plot_png(out / "calib_distortion_residuals.png",
                 "2D<->2D calibration: plate residual RMS against noise",
                 "detection noise per axis at the plate (mm)", "residual RMS (mm)", {rms, pred}, true, true);
  std::printf("wrote %s, calib_distortion_recovery.png, calib_distortion_residuals.png\n",
              (out / "calib_distortion.csv").string().c_str());
}

}  // namespace

void add_bench_calib_command(CLI::App* bench, Common& common) {
  auto opt = std::make_shared<CalibBenchOptions>();
  auto* cmd = bench->add_subcommand(
      "calib-distortion", "2D<->2D distortion calibration: recovery and residuals against detection noise");
  cmd->add_option("--trials", opt->trials, "noisy trials per level")
      ->check(CLI::Range(1, 10000))
      ->capture_default_str();
  cmd->add_option("--out", opt->out, "output folder")->capture_default_str();
  cmd->callback([opt, &common] {
    const auto guard = apply_common(common);
    run_calib_bench(*opt);
  });
}

}  // namespace drrlab::cli
