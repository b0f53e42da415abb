// Tests of the intensity calibration (calib/intensity.h, docs/calibration-intensity.md): the seed's line
// fit and the joint least squares recover a known gain exactly without noise (with and without the slabs'
// obliquity), eq. 6.35 inverts eq. 6.22, the U error under Poisson noise matches its prediction, the
// stiff cases (dead and stuck pixels, zero counts, I - btot <= 0 where eq. 6.35 takes a logarithm), bad
// input, and the commands calib render-target slabs -> calib intensity -> --invert and drrlab simulate
// with the fitted maps, end to end.
#include <gtest/gtest.h>

#include <cmath>
#include <limits>
#include <nlohmann/json.hpp>
#include <random>

#include "calib/intensity.h"
#include "core/error.h"
#include "core/image.h"
#include "core/scene.h"
#include "registration/imaging_chain.h"
#include "tests/test_util.h"

namespace drrlab::calib {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;
using registration::SimulationSettings;

// An AP imager 1.5 m from its source with pitch `spacing_mm`.
Imager imager(int cols, int rows, double spacing_mm) {
  return test::ap_imager(cols, rows, spacing_mm, 1000.0, 1500.0, Eigen::Vector3d::Zero());
}

SimulationSettings gain_settings(double N0 = 1e4) {
  SimulationSettings s;
  s.photons_per_pixel = N0;
  s.k0 = 0.93;
  s.vignetting_fraction = 0.3;
  s.dark_offset_fraction = 0.04;
  return s;
}

const std::vector<double> kThicknesses{0, 10, 20, 40, 80, 120};
constexpr double kMu = 0.02;

IntensityProblem problem_of(const Imager& im, const std::vector<std::vector<double>>& images,
                            bool with_geometry) {
  IntensityProblem pb;
  pb.cols = im.cols;
  pb.rows = im.rows;
  pb.mu_per_mm = kMu;
  pb.what = "test";
  for (size_t i = 0; i < images.size(); ++i)
    pb.images.push_back({"image " + std::to_string(i), kThicknesses[i], images[i]});
  if (with_geometry) pb.geometry = slab_geometry_of(im, "test");
  return pb;
}

// The slab target's scene made simulable: a small analytic phantom, exact DRRs, the analytic truth.
json simulation_scene(const std::filesystem::path& scene) {
  json s = json::parse(test::read_text(scene));
  s["render"] = {{"method", "exact"}};
  s["volume"] = {{"phantom", "shepp-logan-modified"},
                 {"voxels", {16, 16, 16}},
                 {"extent", {{-100, -100, -100}, {100, 100, 100}}}};
  s["simulation"]["method"] = "analytic";
  return s;
}

TEST(CalibIntensity, SlabGeometryIsTheRaysObliquity) {
  // q(r) = |p3 - p0| / l (eq. 6.23) against the rays themselves, also for an off-centre source.
  Imager im = imager(33, 21, 2.0);
  im.source_w_mm += Eigen::Vector3d(40, 0, -25);
  const SlabGeometry g = slab_geometry_of(im, "t");
  EXPECT_NEAR(g.source_to_detector_mm, 1500.0, 1e-9);
  const Vec3 n(0, 1, 0);
  for (int r = 0; r < im.rows; r += 5)
    for (int c = 0; c < im.cols; c += 4) {
      const Vec3 ray = im.pixel_center_w(c, r) - im.source_w_mm;
      EXPECT_NEAR(g.obliquity(c, r), ray.norm() / std::abs(ray.dot(n)), 1e-12);
    }
  // The slab's U is mu d q.
  const auto U = slab_line_integrals(im, kMu, 30.0);
  EXPECT_NEAR(U[5 * im.cols + 7], kMu * 30.0 * g.obliquity(7, 5), 1e-12);
}

TEST(CalibIntensity, NoiselessSlabsRecoverTheGainExactly) {
  // 512 x 512 (the realistic size), obliquity up to 1.8 %: stage 2 with the slab geometry recovers k0, Ib
  // and btot to rounding; the target was 0.1 %.
  const Imager im = imager(512, 512, 0.8);
  const SimulationSettings s = gain_settings();
  const auto images = render_slab_intensities(im, s, kMu, kThicknesses, 1);
  const IntensityCalibration cal = calibrate_intensity(problem_of(im, images, true));
  const auto truth = registration::imager_gain_maps(im, s);
  const GainMapsError e = compare_gain_maps(cal.maps, truth, "t");
  EXPECT_LT(e.k0_rel, 1e-9);
  EXPECT_LT(e.Ib_rel_max, 1e-8);
  EXPECT_LT(e.btot_rel_max, 1e-8);
  EXPECT_EQ(e.pixels, 512 * 512);
  EXPECT_EQ(cal.pixels_used, 512 * 512);
  EXPECT_EQ(cal.rejected_dead + cal.rejected_no_gain, 0);
  EXPECT_LT(cal.rms / cal.flat_mean, 1e-10);
  EXPECT_EQ(cal.termination, "converged");
  // The seed's line fit assumes q = 1 (eq. 6.24): here it is off by the obliquity, far above 0.1 %... of
  // k0 it sees the mean path, about 1 % longer.
  EXPECT_GT(std::abs(cal.k0_line - s.k0) / s.k0, 1e-3);
}

TEST(CalibIntensity, SeedsLineFitIsExactForUniformSlabs) {
  // U_i = mu d_i at every pixel (eq. 6.24 holds): the PCA line fit of eq. 6.27-6.34 alone is exact, and
  // its Ib = c V, btot = T + beta V are the truth (not the seed's printed Ib = T + c V).
  const Imager im = imager(200, 150, 2.0);
  const SimulationSettings s = gain_settings();
  const auto truth = registration::imager_gain_maps(im, s);
  std::vector<std::vector<double>> images;
  for (double d : kThicknesses) {
    std::vector<double> I(truth.pixels());
    for (size_t p = 0; p < I.size(); ++p)
      I[p] = registration::gain_intensity(truth.Ib[p], truth.btot[p], s.k0, kMu * d);
    images.push_back(I);
  }
  const IntensityCalibration cal = calibrate_intensity(problem_of(im, images, false));
  EXPECT_NEAR(cal.k0_line, s.k0, 1e-9 * s.k0);
  EXPECT_NEAR(cal.line.explained_fraction, 1.0, 1e-12);
  EXPECT_LT(cal.line.rms, 1e-9 * cal.flat_mean);
  const GainMapsError e = compare_gain_maps(cal.maps, truth, "t");
  EXPECT_LT(e.k0_rel, 1e-10);
  EXPECT_LT(e.Ib_rel_max, 1e-9);
  EXPECT_LT(e.btot_rel_max, 1e-9);
  // eq. 6.31 holds at the fitted c, k0, beta for every image.
  for (size_t i = 0; i < kThicknesses.size(); ++i)
    EXPECT_NEAR(cal.line.c * std::exp(-cal.line.k0 * kMu * kThicknesses[i]) + cal.line.beta, cal.line.t[i],
                1e-9 * cal.line.c);
}

TEST(CalibIntensity, InversionUndoesTheGainEquation) {
  // Eq. 6.35 of eq. 6.22 is U again, for U from 0 to 8 (the maps' own k0, Ib and btot).
  const Imager im = imager(64, 48, 4.0);
  const auto maps = registration::imager_gain_maps(im, gain_settings());
  std::mt19937_64 rng(3);
  std::uniform_real_distribution<double> u(0.0, 8.0);
  std::vector<double> U(maps.pixels()), I(maps.pixels());
  for (size_t p = 0; p < U.size(); ++p) {
    U[p] = u(rng);
    I[p] = registration::gain_intensity(maps.Ib[p], maps.btot[p], maps.k0, U[p]);
  }
  const Inversion inv = invert_intensity(I, maps, std::nullopt, "t");
  for (size_t p = 0; p < U.size(); ++p) ASSERT_NEAR(inv.U[p], U[p], 1e-9 * std::max(1.0, U[p]));
  EXPECT_EQ(inv.clamped_pixels, 0);
}

TEST(CalibIntensity, PoissonUErrorMatchesTheNoisesPrediction) {
  // N0 = 1e4 (realistic counts), 256 x 256: the RMS of U after calibration and inversion against the
  // linearised prediction (the test image's counts plus the calibration's), to 5 %; the maps' errors shrink
  // as 1 / sqrt(N0).
  const Imager im = imager(256, 256, 1.6);
  std::vector<double> thick = kThicknesses;
  thick.push_back(30.0);  // the test image
  double Ib_err_prev = 0;
  for (double N0 : {1e4, 1e6}) {
    SimulationSettings s = gain_settings(N0);
    s.poisson_noise = true;
    auto images = render_slab_intensities(im, s, kMu, thick, 11);
    const std::vector<double> test_I = images.back();
    images.pop_back();
    const IntensityCalibration cal = calibrate_intensity(problem_of(im, images, true));
    const auto truth = registration::imager_gain_maps(im, s);
    const SlabGeometry g = slab_geometry_of(im, "t");
    const auto U_true = slab_line_integrals(im, kMu, 30.0);
    const Inversion inv = invert_intensity(test_I, cal.maps, std::nullopt, "t");
    double ss = 0, ss_pred = 0;
    std::vector<double> si(kThicknesses.size());
    for (size_t p = 0; p < U_true.size(); ++p) {
      ss += (inv.U[p] - U_true[p]) * (inv.U[p] - U_true[p]);
      const double q = g.obliquity(p % im.cols, p / im.cols);
      for (size_t i = 0; i < si.size(); ++i) si[i] = std::exp(-s.k0 * kMu * kThicknesses[i] * q);
      ss_pred += predicted_U_variance(truth.Ib[p], s.k0, U_true[p], si);
    }
    const double rms = std::sqrt(ss / U_true.size()), pred = std::sqrt(ss_pred / U_true.size());
    EXPECT_NEAR(rms / pred, 1.0, 0.05) << "N0 " << N0 << ": U rms " << rms << ", predicted " << pred;
    const GainMapsError e = compare_gain_maps(cal.maps, truth, "t");
    if (Ib_err_prev > 0) {
      EXPECT_NEAR(Ib_err_prev / e.Ib_rel_rms, 10.0, 1.0);  // 100x the counts
    }
    Ib_err_prev = e.Ib_rel_rms;
    EXPECT_LT(e.k0_rel, N0 == 1e4 ? 1e-3 : 1e-4);
  }
}

TEST(CalibIntensityStiff, DeadAndStuckPixelsAreRejectedZeroCountsKept) {
  // Stiff case "exclude non-positive intensities before logarithms": a flat field <= 0 (dead) is rejected
  // before anything, a stuck pixel (the same value in every image) has no gain and is rejected, a zero count
  // behind the thickest slab is data. Under floating-point traps: no log(0), no 0/0.
  const Imager im = imager(96, 64, 3.0);
  const SimulationSettings s = gain_settings(50.0);
  auto images = render_slab_intensities(im, s, kMu, kThicknesses, 1);
  const size_t dead0 = 5, dead1 = 700, stuck = 1234, zero = 2000;
  images[0][dead0] = 0.0;
  images[0][dead1] = -3.0;
  for (auto& I : images) I[stuck] = 17.0;
  images.back()[zero] = 0.0;
  test::FpTrap trap;
  const IntensityCalibration cal = calibrate_intensity(problem_of(im, images, true));
  EXPECT_EQ(cal.rejected_dead, 2);
  EXPECT_EQ(cal.rejected_no_gain, 1);
  EXPECT_EQ(cal.pixels_used, 96 * 64 - 3);
  EXPECT_FALSE(cal.maps.is_valid(dead0));
  EXPECT_FALSE(cal.maps.is_valid(dead1));
  EXPECT_FALSE(cal.maps.is_valid(stuck));
  EXPECT_TRUE(cal.maps.is_valid(zero));
  EXPECT_EQ(cal.maps.invalid_count(), 3);
  // The others are still recovered (the changed pixel carries its own error only).
  const auto truth = registration::imager_gain_maps(im, s);
  // (the zeroed count, 7 counts below its expectation, is the only error left: 1e-4 of k0)
  EXPECT_LT(std::abs(cal.maps.k0 - s.k0) / s.k0, 1e-3);
  EXPECT_LT(std::abs(cal.maps.Ib[zero + 1] - truth.Ib[zero + 1]) / truth.Ib[zero + 1], 1e-3);
  // Inversion: NaN at the rejected pixels, counted.
  const Inversion inv = invert_intensity(images[2], cal.maps, std::nullopt, "t");
  EXPECT_EQ(inv.invalid_pixels, 3);
  EXPECT_TRUE(std::isnan(inv.U[stuck]));
}

TEST(CalibIntensityStiff, InversionRefusesOrClampsNonPositiveSignal) {
  // I - btot <= 0 where eq. 6.35 takes the logarithm: an error naming the pixel, or floored when asked.
  const Imager im = imager(16, 8, 4.0);
  const auto maps = registration::imager_gain_maps(im, gain_settings());
  std::vector<double> I(maps.pixels());
  for (size_t p = 0; p < I.size(); ++p) I[p] = maps.btot[p] + 100.0;
  I[3 * 16 + 9] = maps.btot[3 * 16 + 9];         // I - btot = 0
  I[5 * 16 + 2] = maps.btot[5 * 16 + 2] - 20.0;  // < 0
  test::expect_error([&] { invert_intensity(I, maps, std::nullopt, "m.exr"); },
                     {"m.exr", "pixel (9, 3)", "<= 0", "logarithm"});
  test::FpTrap trap;
  const Inversion inv = invert_intensity(I, maps, 0.5, "m.exr");
  EXPECT_EQ(inv.clamped_pixels, 2);
  EXPECT_NEAR(inv.U[3 * 16 + 9], std::log(maps.Ib[3 * 16 + 9] / 0.5) / maps.k0, 1e-12);
  I[7] = std::numeric_limits<double>::quiet_NaN();
  test::expect_error([&] { invert_intensity(I, maps, 0.5, "m.exr"); }, {"m.exr", "pixel (7, 0)", "NaN"});
}

TEST(CalibIntensityBadInput, ProblemsNameTheImageAndPixel) {
  const Imager im = imager(20, 10, 4.0);
  const auto images = render_slab_intensities(im, gain_settings(), kMu, kThicknesses, 1);
  const IntensityProblem good = problem_of(im, images, false);
  auto expect = [&](auto&& change, const std::vector<std::string>& needles) {
    IntensityProblem pb = good;
    change(pb);
    test::expect_error([&] { calibrate_intensity(pb); }, needles);
  };
  expect([](IntensityProblem& pb) { pb.images.resize(3); }, {"test", "at least 4 images", "got 3"});
  expect([](IntensityProblem& pb) { pb.images[2].I.pop_back(); }, {"image 2", "199 pixels"});
  expect([](IntensityProblem& pb) { pb.images[3].I[45] = std::nan(""); }, {"image 3", "pixel (5, 2)", "NaN"});
  expect([](IntensityProblem& pb) { pb.images[1].I[0] = INFINITY; }, {"image 1", "pixel (0, 0)", "inf"});
  expect([](IntensityProblem& pb) { pb.images[3].thickness_mm = 20; }, {"image 3", "does not increase"});
  expect([](IntensityProblem& pb) { pb.images[0].thickness_mm = 5; }, {"image 0", "flat field"});
  expect([](IntensityProblem& pb) { pb.mu_per_mm = 0; }, {"mu_per_mm", "> 0"});
  expect(
      [](IntensityProblem& pb) {
        for (auto& x : pb.images[0].I) x = 0;
      },
      {"every flat-field pixel"});
  expect(
      [](IntensityProblem& pb) {
        for (auto& im : pb.images) im.I = pb.images[0].I;
      },
      {"all equal"});
  // Brighter behind thicker slabs: no exponential fall.
  expect([](IntensityProblem& pb) { std::swap(pb.images[0].I, pb.images[5].I); }, {"do not fall"});
}

// ---------------------------------------------------------------------------------
// The commands
// ---------------------------------------------------------------------------------

// A 64 x 48 imager scene with a gain (the volume is never loaded by these commands).
fs::path write_scene(const fs::path& dir, const json& simulation_extra = json::object()) {
  json j = default_scene_json();
  j["imagers"][0]["detector"]["pixels"] = {64, 48};
  j["imagers"][0]["detector"]["spacing"] = {6.0, 6.0};
  j["simulation"] = {{"method", "analytic"},
                     {"photons_per_pixel", 2e4},
                     {"k0", 1.07},
                     {"vignetting_fraction", 0.2},
                     {"dark_offset_fraction", 0.05}};
  for (auto it = simulation_extra.begin(); it != simulation_extra.end(); ++it)
    j["simulation"][it.key()] = it.value();
  const fs::path p = dir / "scene.json";
  test::write_text(p, j.dump(2));
  return p;
}

TEST(CalibIntensityCli, RenderFitInvertAndSimulateEndToEnd) {
  const fs::path dir = test::scratch_dir();
  const fs::path scene = write_scene(dir);
  const fs::path target = dir / "target";
  auto r = test::run_cli("-q calib render-target slabs " + scene.string() + " --out-dir " + target.string());
  ASSERT_EQ(r.exit_code, 0) << r.output;
  for (const char* f : {"flat.exr", "slab_10mm.exr", "slab_120mm.exr", "intensity_input.json", "truth.json",
                        "truth.exr", "test.exr", "test_U.exr"})
    EXPECT_TRUE(fs::exists(target / f)) << f;
  const json input = json::parse(test::read_text(target / "intensity_input.json"));
  EXPECT_EQ(input["slabs"].size(), 5u);
  EXPECT_NEAR(input["slab_geometry"]["source_to_detector_mm"].get<double>(), 1500.0, 1e-9);

  // Fit, with the truth: float32 images, so the errors are ~1e-7.
  r = test::run_cli("-q calib intensity " + (target / "intensity_input.json").string() + " --out " +
                    (dir / "cal").string() + " --truth " + (target / "truth.json").string());
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const json summary = json::parse(test::read_text(dir / "cal.json"));
  EXPECT_EQ(summary["model"], "gain-maps-1");
  EXPECT_EQ(summary["maps"], "cal.exr");
  EXPECT_NEAR(summary["k0"].get<double>(), 1.07, 1e-5);
  EXPECT_LT(summary["truth_error"]["k0_rel"].get<double>(), 1e-5);
  EXPECT_LT(summary["truth_error"]["Ib_rel_max"].get<double>(), 1e-5);
  EXPECT_LT(summary["truth_error"]["btot_rel_max"].get<double>(), 1e-5);
  EXPECT_EQ(summary["pixels_used"], 64 * 48);
  EXPECT_EQ(summary["pixels_rejected"], 0);
  EXPECT_EQ(summary["images"].size(), 6u);
  const auto maps_parts = read_exr(dir / "cal.exr");
  ASSERT_EQ(maps_parts.size(), 1u);
  for (const char* channel : {"Ib", "btot", "valid", "residual_rms"})
    EXPECT_NE(maps_parts[0].image.find(channel), nullptr) << channel;

  // Invert the test image: U = mu d q to float32.
  r = test::run_cli("-q calib intensity --invert " + (target / "test.exr").string() + " --maps " +
                    (dir / "cal.json").string() + " --out " + (dir / "U.exr").string());
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const auto U = read_exr(dir / "U.exr")[0].image.channel("U");
  const auto U_true = read_exr(target / "test_U.exr")[0].image.channel("U");
  ASSERT_EQ(U.size(), U_true.size());
  for (size_t p = 0; p < U.size(); ++p) ASSERT_NEAR(U[p], U_true[p], 2e-5);

  // drrlab simulate with the fitted maps as the calibration (role "calibration"): the imager is the
  // parametric one, the maps equal it to ~1e-7, so U_meas is the clean image to ~1e-5. Role "imager" too.
  for (const char* role : {"calibration", "imager"}) {
    json sim_scene = simulation_scene(scene);
    sim_scene["simulation"]["gain_maps"] = {{"role", role}, {"imagers", {{"ap", "cal.json"}}}};
    test::write_text(dir / "sim.json", sim_scene.dump());
    r = test::run_cli("simulate " + (dir / "sim.json").string() + " --out " + (dir / "sim.exr").string());
    ASSERT_EQ(r.exit_code, 0) << r.output;
    json plain = sim_scene;
    plain["simulation"].erase("gain_maps");
    test::write_text(dir / "plain.json", plain.dump());
    r = test::run_cli("simulate " + (dir / "plain.json").string() + " --out " + (dir / "plain.exr").string());
    ASSERT_EQ(r.exit_code, 0) << r.output;
    const auto a = read_exr(dir / "sim.exr")[0];
    const auto b = read_exr(dir / "plain.exr")[0].image.channel("U");
    const auto& ua = a.image.channel("U");
    for (size_t p = 0; p < ua.size(); ++p) ASSERT_NEAR(ua[p], b[p], 1e-4) << role;
    const json sim = json::parse(a.attributes.at("drrlab.simulation"));
    EXPECT_EQ(sim["gain_maps"]["role"], role);
  }
}

TEST(CalibIntensityCli, SweepWritesTheTableAndPlot) {
  const fs::path dir = test::scratch_dir();
  const fs::path scene = write_scene(dir);
  const auto r = test::run_cli("-q calib intensity-sweep " + scene.string() +
                               " --photons 1e3,1e5 --out-dir " + (dir / "sweep").string());
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const std::string csv = test::read_text(dir / "sweep" / "sweep.csv");
  EXPECT_EQ(std::count(csv.begin(), csv.end(), '\n'), 4);  // header, noiseless, 2 noisy
  EXPECT_NE(csv.find("none,20000,"), std::string::npos) << csv;
  EXPECT_TRUE(fs::exists(dir / "sweep" / "sweep.png"));
}

TEST(CalibIntensityCliBadInput, OneLineExitOneNoFile) {
  const fs::path dir = test::scratch_dir();
  const fs::path scene = write_scene(dir);
  const fs::path target = dir / "t";
  ASSERT_EQ(test::run_cli("-q calib render-target slabs " + scene.string() + " --out-dir " + target.string())
                .exit_code,
            0);
  const json good = json::parse(test::read_text(target / "intensity_input.json"));
  int n = 0;
  auto expect_fail = [&](const json& input, const std::vector<std::string>& needles) {
    const fs::path in = target / ("bad" + std::to_string(n++) + ".json");
    test::write_text(in, input.dump());
    const fs::path out = dir / "out";
    const auto r = test::run_cli("-q calib intensity " + in.string() + " --out " + out.string() + " 2>&1");
    EXPECT_EQ(r.exit_code, 1) << r.output;
    EXPECT_EQ(std::count(r.output.begin(), r.output.end(), '\n'), 1) << r.output;
    for (const auto& s : needles) EXPECT_NE(r.output.find(s), std::string::npos) << s << " in " << r.output;
    EXPECT_FALSE(fs::exists(dir / "out.json"));
    EXPECT_FALSE(fs::exists(dir / "out.exr"));
  };
  json j = good;
  j["slabs"].erase(j["slabs"].begin(), j["slabs"].begin() + 3);  // 2 slabs left
  expect_fail(j, {"slabs", "at least 3 slabs", "got 2"});
  j = good;
  j["slabs"][2]["thickness_mm"] = 15;  // 10, 20, 15
  expect_fail(j, {"slabs[2].thickness_mm", "does not increase"});
  j = good;
  j["slabs"][0]["thickness_mm"] = 0;
  expect_fail(j, {"slabs[0].thickness_mm", "> 0"});
  j = good;
  j["mu"] = 0.02;
  expect_fail(j, {"mu"});
  j = good;
  j.erase("mu_per_mm");
  expect_fail(j, {"mu_per_mm", "missing"});
  j = good;
  j["slab_geometry"]["spacing_mm"] = {1.0};
  expect_fail(j, {"slab_geometry.spacing_mm"});
  j = good;
  j["slabs"][1]["path"] = "missing.exr";
  expect_fail(j, {"slabs[1]", "missing.exr"});
  j = good;
  j["channel"] = "U";
  expect_fail(j, {"flat_field", "no channel \"U\""});
  // Mismatched sizes, a NaN pixel, a non-positive flat field everywhere.
  {
    Image small(10, 10);
    small.add_channel("I", 100.0);
    write_exr(target / "small.exr", {{"ap", small, {}}});
    j = good;
    j["slabs"][1]["path"] = "small.exr";
    expect_fail(j, {"slabs[1]", "10 x 10", "64 x 48"});
    auto parts = read_exr(target / "slab_20mm.exr");
    parts[0].image.channels[0][64 * 3 + 4] = std::nan("");
    write_exr(target / "nan.exr", parts);
    j = good;
    j["slabs"][1]["path"] = "nan.exr";
    expect_fail(j, {"slabs[1]", "pixel (4, 3)", "NaN"});
    Image dark(64, 48);
    dark.add_channel("I", 0.0);
    write_exr(target / "dark.exr", {{"ap", dark, {}}});
    j = good;
    j["flat_field"] = "dark.exr";
    expect_fail(j, {"every flat-field pixel is <= 0"});
  }
  // --invert where I - btot <= 0 (a dark image), and without --maps.
  {
    ASSERT_EQ(test::run_cli("-q calib intensity " + (target / "intensity_input.json").string() + " --out " +
                            (dir / "cal").string())
                  .exit_code,
              0);
    auto r = test::run_cli("-q calib intensity --invert " + (target / "dark.exr").string() + " --maps " +
                           (dir / "cal.json").string() + " --out " + (dir / "U.exr").string() + " 2>&1");
    EXPECT_EQ(r.exit_code, 1);
    EXPECT_NE(r.output.find("pixel (0, 0)"), std::string::npos) << r.output;
    EXPECT_NE(r.output.find("<= 0"), std::string::npos) << r.output;
    EXPECT_FALSE(fs::exists(dir / "U.exr"));
    r = test::run_cli("-q calib intensity --invert " + (target / "dark.exr").string() + " --maps " +
                      (dir / "cal.json").string() + " --out " + (dir / "U.exr").string() +
                      " --clamp-counts 0.5");
    EXPECT_EQ(r.exit_code, 0) << r.output;
    r = test::run_cli("-q calib intensity --invert " + (target / "dark.exr").string() + " --out " +
                      (dir / "U2.exr").string() + " 2>&1");
    EXPECT_EQ(r.exit_code, 1);
    EXPECT_NE(r.output.find("--maps"), std::string::npos) << r.output;
  }
  // render-target slabs: a thickness list that does not start at 0 or does not increase.
  auto r = test::run_cli("-q calib render-target slabs " + scene.string() +
                         " --thickness-mm 0,10,10,20 --out-dir " + (dir / "t2").string() + " 2>&1");
  EXPECT_EQ(r.exit_code, 1);
  EXPECT_NE(r.output.find("--thickness-mm"), std::string::npos) << r.output;
  EXPECT_FALSE(fs::exists(dir / "t2" / "intensity_input.json"));
  // simulate: gain maps of the wrong size, or for an imager the scene lacks.
  {
    json sim_scene = simulation_scene(scene);
    sim_scene["simulation"]["gain_maps"] = {{"imagers", {{"lat", "cal.json"}}}};
    test::write_text(dir / "sim.json", sim_scene.dump());
    r = test::run_cli("simulate " + (dir / "sim.json").string() + " --out " + (dir / "s.exr").string() +
                      " 2>&1");
    EXPECT_EQ(r.exit_code, 1);
    EXPECT_NE(r.output.find("simulation.gain_maps.imagers.lat"), std::string::npos) << r.output;
    sim_scene["imagers"][0]["detector"]["pixels"] = {32, 48};
    sim_scene["simulation"]["gain_maps"] = {{"imagers", {{"ap", "cal.json"}}}};
    test::write_text(dir / "sim.json", sim_scene.dump());
    r = test::run_cli("simulate " + (dir / "sim.json").string() + " --out " + (dir / "s.exr").string() +
                      " 2>&1");
    EXPECT_EQ(r.exit_code, 1);
    EXPECT_NE(r.output.find("64 x 48 maps"), std::string::npos) << r.output;
    sim_scene["simulation"]["gain_maps"] = {{"role", "both"}, {"imagers", {{"ap", "cal.json"}}}};
    test::write_text(dir / "sim.json", sim_scene.dump());
    r = test::run_cli("simulate " + (dir / "sim.json").string() + " --out " + (dir / "s.exr").string() +
                      " 2>&1");
    EXPECT_EQ(r.exit_code, 1);
    EXPECT_NE(r.output.find("simulation.gain_maps.role"), std::string::npos) << r.output;
    EXPECT_FALSE(fs::exists(dir / "s.exr"));
  }
}

}  // namespace
}  // namespace drrlab::calib
