// Tests of calib/detect.h: sub-pixel centres on closed-form sphere profiles, the three targets rendered
// exactly and detected to <= 0.05 px RMS against the true projected centres (1024 x 1024 for plate77),
// the plate's orientation read from its empty hole (rotated 90 and 180 deg), a missing ball and a spurious
// blob reported rather than averaged in, an ambiguous orientation refused, and `drrlab calib detect` with
// its bad input (unreadable image, unknown target, NaN pixels, no balls): one line, exit 1, no file.
#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <nlohmann/json.hpp>

#include "calib/detect.h"
#include "core/error.h"
#include "core/image.h"
#include "tests/test_util.h"

namespace drrlab::calib {
namespace {

using drrlab::test::expect_error;
using drrlab::test::run_cli;
using drrlab::test::scratch_dir;
using nlohmann::json;

struct Rendered {
  TargetDefinition target;
  RenderedView view;
  std::vector<std::optional<Vec2>> truth;
};

Rendered render(TargetKind kind, int n, double spacing, double kappa, const ImagingSettings& s,
                const TargetSceneChanges& changes = {}, double plate_rotation_deg = 1.5, size_t imager = 0) {
  Rendered out;
  out.target = make_target(kind);
  const PinholeSpec spec = default_imagers(kind, n, n, spacing)[imager];
  Imager im = to_imager(spec, "test");
  if (kappa != 0)
    im.distortion = radial_distortion_on(im, kappa, Vec2(0.5 * (n - 1) + 7.3, 0.5 * (n - 1) - 4.1));
  const Mat4 T_w_q = kind == TargetKind::kPlate77
                         ? plate_on_detector(spec, Vec2(3.0, -2.0), plate_rotation_deg)
                         : Mat4::Identity();
  out.view = render_target(out.target, {im}, T_w_q, s, changes)[0];
  for (const auto& t : out.view.truth)
    out.truth.push_back(t && t->in_image ? std::optional<Vec2>(t->image_px) : std::nullopt);
  return out;
}

double rms_error(const TargetDetection& d, const std::vector<std::optional<Vec2>>& truth, int* n = nullptr,
                 double* max = nullptr) {
  double se = 0;
  int count = 0;
  double worst = 0;
  for (size_t i = 0; i < d.balls.size(); ++i) {
    if (!d.balls[i] || !truth[i]) continue;
    const double e = (d.balls[i]->image_px - *truth[i]).norm();
    se += e * e, ++count, worst = std::max(worst, e);
  }
  if (n) *n = count;
  if (max) *max = worst;
  return count ? std::sqrt(se / count) : 1e9;
}

// A closed-form sphere profile A = a sqrt(1 - d^2 / rho^2) at a sub-pixel centre: both methods find it.
TEST(RefineBall, ClosedFormChordProfileAtSubPixelCentres) {
  const int n = 64;
  for (const Vec2& c : {Vec2(31.0, 30.0), Vec2(30.37, 33.81), Vec2(32.5, 29.5)}) {
    AttenuationImage img;
    img.width = img.height = n;
    img.A.assign(n * n, 0.0);
    const double rho = 9.3, a = 3.0, b = 0.05;
    for (int r = 0; r < n; ++r)
      for (int col = 0; col < n; ++col) {
        const double q = 1 - (Vec2(col, r) - c).squaredNorm() / (rho * rho);
        img.A[static_cast<size_t>(r) * n + col] = b + a * std::sqrt(std::max(0.0, q));
      }
    const auto fit = refine_ball(img, c + Vec2(1.2, -0.8), 8.0, CentreMethod::kFit);
    const auto cen = refine_ball(img, c + Vec2(1.2, -0.8), 8.0, CentreMethod::kCentroid);
    ASSERT_TRUE(fit && cen);
    EXPECT_LT((fit->image_px - c).norm(), 1e-4);
    EXPECT_NEAR(fit->radius_px, rho, 1e-3);
    EXPECT_NEAR(fit->peak, a, 1e-3);
    EXPECT_LT((cen->image_px - c).norm(), 0.03);
  }
  // A window that leaves the image.
  AttenuationImage img;
  img.width = img.height = 32;
  img.A.assign(32 * 32, 1.0);
  EXPECT_FALSE(refine_ball(img, Vec2(2, 2), 8.0, CentreMethod::kFit));
}

// The figure: <= 0.05 px RMS without noise, at 1024 x 1024, with eq. 6.4 distortion (7 px at the
// corners) and the plate rotated 1.5 deg. Exact truth: the projection of each ball's centre.
TEST(DetectPlate77, NoNoise1024AllBallsWithin005PxRms) {
  const Rendered r = render(TargetKind::kPlate77, 1024, 0.3, 2e-8, ImagingSettings{});
  DetectOptions opt;
  const TargetDetection d = detect_target(r.view.intensity, 1024, 1024, r.target, nullptr, opt, "test");
  int n = 0;
  double max = 0;
  const double rms = rms_error(d, r.truth, &n, &max);
  EXPECT_EQ(n, 76);
  EXPECT_TRUE(d.missing.empty());
  EXPECT_TRUE(d.rejected.empty());
  EXPECT_LE(rms, 0.05);
  std::printf("plate77 1024^2 fit: rms %.4f px, max %.4f px\n", rms, max);
  opt.method = CentreMethod::kCentroid;
  const TargetDetection c = detect_target(r.view.intensity, 1024, 1024, r.target, nullptr, opt, "test");
  std::printf("plate77 1024^2 centroid: rms %.4f px\n", rms_error(c, r.truth));
  EXPECT_LE(rms_error(c, r.truth), 0.1);
  // Each ball's grid residual (its neighbours' affine prediction) is small for real balls.
  for (const auto& b : d.balls) EXPECT_LT(b->residual_px, 1.0);
}

// The orientation comes from the empty hole: a plate turned by 90 or 180 deg gives every ball its own index.
TEST(DetectPlate77, OrientationFromTheEmptyHole) {
  for (double rotation : {90.0, 180.0}) {
    const Rendered r = render(TargetKind::kPlate77, 512, 0.6, 0, ImagingSettings{}, {}, rotation);
    const TargetDetection d = detect_target(r.view.intensity, 512, 512, r.target, nullptr, {}, "test");
    int n = 0;
    EXPECT_LE(rms_error(d, r.truth, &n), 0.05) << rotation;
    EXPECT_EQ(n, 76) << rotation << " " << d.orientation;
  }
}

// A missing ball is null and listed; a spurious blob (a steel ball lying on the panel between holes) is
// rejected as off the grid: neither is averaged in.
TEST(DetectPlate77, MissingBallAndSpuriousBlobReported) {
  TargetSceneChanges ch;
  ch.removed = {30};
  ch.spurious_q_mm = spurious_positions(make_target(TargetKind::kPlate77), 1);
  const Rendered r = render(TargetKind::kPlate77, 512, 0.6, 2e-8 * 4, ImagingSettings{}, ch);
  const TargetDetection d = detect_target(r.view.intensity, 512, 512, r.target, nullptr, {}, "test");
  EXPECT_EQ(d.missing, std::vector<int>{30});
  EXPECT_FALSE(d.balls[30]);
  ASSERT_EQ(d.rejected.size(), 1u);
  EXPECT_NE(d.rejected[0].reason.find("off the plate's grid"), std::string::npos);
  EXPECT_LT((d.rejected[0].image_px - r.view.spurious_truth[0]->image_px).norm(), 1.0);
  int n = 0;
  EXPECT_LE(rms_error(d, r.truth, &n), 0.05);
  EXPECT_EQ(n, 75);
}

// Removing the ball at the empty hole's 180-degree image leaves two readings of the grid: refused, unless
// approximate positions decide.
TEST(DetectPlate77, AmbiguousOrientationIsAnErrorUnlessExpected) {
  const TargetDefinition t = make_target(TargetKind::kPlate77);
  TargetSceneChanges ch;
  ch.removed = {t.ball_at(10 - t.empty_col, 6 - t.empty_row)};
  const Rendered r = render(TargetKind::kPlate77, 512, 0.6, 0, ImagingSettings{}, ch, 0.0);
  expect_error([&] { detect_target(r.view.intensity, 512, 512, r.target, nullptr, {}, "img"); },
               {"img", "ambiguous", "--expect"});
  std::vector<std::optional<Vec2>> expected = r.truth;
  for (auto& e : expected) *e += Vec2(4.0, -3.0);
  const TargetDetection d = detect_target(r.view.intensity, 512, 512, r.target, &expected, {}, "img");
  EXPECT_LE(rms_error(d, r.truth), 0.05);
}

TEST(DetectPlate77, NoiseAndBlurStillFindEveryBall) {
  ImagingSettings s;
  s.noise = 0.02;
  s.blur_sigma_px = 1.0;
  const Rendered r = render(TargetKind::kPlate77, 512, 0.6, 0, s);
  const TargetDetection d = detect_target(r.view.intensity, 512, 512, r.target, nullptr, {}, "test");
  int n = 0;
  const double rms = rms_error(d, r.truth, &n);
  EXPECT_EQ(n, 76);
  EXPECT_LT(rms, 0.3);
  std::printf("plate77 512^2 noise 0.02 blur 1: rms %.4f px\n", rms);
}

// The 3D targets, matched to expected positions from an imager that is off by several pixels; a spurious
// ball on the cooler's lid matches no fiducial.
TEST(Detect3D, Target58AndCube18Within005PxRmsSpuriousRejected) {
  TargetSceneChanges ch;
  ch.spurious_q_mm = spurious_positions(make_target(TargetKind::kTarget58), 1);
  for (size_t imager : {0u, 1u}) {
    const Rendered r =
        render(TargetKind::kTarget58, 768, 0.5 * 1024 / 768, 0, ImagingSettings{}, ch, 0, imager);
    std::vector<std::optional<Vec2>> expected = r.truth;
    for (size_t i = 0; i < expected.size(); ++i)
      if (expected[i]) *expected[i] += Vec2(9.0, -6.0) + 0.01 * (*expected[i] - Vec2(384, 384));
    const TargetDetection d = detect_target(r.view.intensity, 768, 768, r.target, &expected, {}, "test");
    int n = 0;
    const double rms = rms_error(d, r.truth, &n);
    EXPECT_EQ(n, 58);
    EXPECT_LE(rms, 0.05) << imager;
    ASSERT_EQ(d.rejected.size(), 1u);
    EXPECT_NE(d.rejected[0].reason.find("matches no expected fiducial"), std::string::npos);
    std::printf("target58 %s 768^2: rms %.4f px\n", r.view.name.c_str(), rms);
  }
  const Rendered c = render(TargetKind::kCube18, 1280, 0, 0, ImagingSettings{});
  std::vector<std::optional<Vec2>> expected = c.truth;
  for (auto& e : expected) *e += Vec2(-5.0, 7.0);
  const TargetDetection d = detect_target(c.view.intensity, 1280, 1280, c.target, &expected, {}, "test");
  int n = 0;
  EXPECT_LE(rms_error(d, c.truth, &n), 0.05);
  // One bottom ball's image falls on the grazing edge of a side wall (a thin dark line): their merged
  // component is not round, so the ball is reported missing (and the component rejected), not averaged in.
  EXPECT_GE(n, 17);
  EXPECT_EQ(d.missing.size(), 18u - n);
  expect_error([&] { detect_target(c.view.intensity, 1280, 1280, c.target, nullptr, {}, "img"); },
               {"img", "cube18", "--expect"});
}

// A U image (bright balls) is read as a line integral.
TEST(Detect, LineIntegralImage) {
  const Rendered r = render(TargetKind::kPlate77, 512, 0.6, 0, ImagingSettings{});
  DetectOptions opt;
  opt.intensity = false;
  const TargetDetection d = detect_target(r.view.U, 512, 512, r.target, nullptr, opt, "test");
  EXPECT_LE(rms_error(d, r.truth), 0.05);
}

TEST(DetectBadInput, NaNPixelsNoBallsWrongSizes) {
  std::vector<double> flat(64 * 64, 1000.0);
  expect_error(
      [&] { detect_target(flat, 64, 64, make_target(TargetKind::kPlate77), nullptr, {}, "img.exr"); },
      {"img.exr", "no balls found"});
  flat[5 * 64 + 7] = std::nan("");
  expect_error(
      [&] { detect_target(flat, 64, 64, make_target(TargetKind::kPlate77), nullptr, {}, "img.exr"); },
      {"img.exr", "pixel (7, 5) is not finite"});
  expect_error([&] { attenuation_image(flat, 64, 32, {}, "img.exr"); }, {"img.exr", "64 x 32"});
  std::vector<double> zeros(64 * 64, 0.0);
  expect_error([&] { attenuation_image(zeros, 64, 64, {}, "img.exr"); },
               {"img.exr", "no positive background"});
  expect_error([] { parse_centre_method("hough", "--method"); }, {"--method", "centroid, fit"});
}

// ---------------------------------------------------------------------------------
// drrlab calib detect
// ---------------------------------------------------------------------------------

TEST(DetectCli, Plate77PointsReportAndTruth) {
  const auto dir = scratch_dir();
  ASSERT_EQ(
      run_cli("-q calib render-target plate77 --pixels 512 --spacing 0.6 --remove 3 --spurious 1 --out " +
              (dir / "p").string())
          .exit_code,
      0);
  const auto r =
      run_cli("-q calib detect " + (dir / "p" / "plate.exr").string() + " --target plate77 --truth " +
              (dir / "p" / "truth.json").string() + " --out " + (dir / "points.json").string());
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const json points = json::parse(drrlab::test::read_text(dir / "points.json"));
  EXPECT_EQ(points.size(), 3u);  // plate_mm, image_px, pixels: calib distortion reads it as it is
  EXPECT_TRUE(points["image_px"][3].is_null());
  const json rep = json::parse(drrlab::test::read_text(dir / "points.detection.json"));
  EXPECT_EQ(rep["missing"], json({3}));
  EXPECT_EQ(rep["rejected"].size(), 1u);
  EXPECT_EQ(rep["balls"].size(), 76u);
  EXPECT_TRUE(rep["balls"][3].is_null());
  EXPECT_LT(rep["truth"]["rms_px"].get<double>(), 0.05);
  EXPECT_TRUE(rep["balls"][0].contains("residual_px"));
}

TEST(DetectCli, Target58WithItsExpectFile) {
  const auto dir = scratch_dir();
  ASSERT_EQ(
      run_cli("-q calib render-target target58 --pixels 640 --spacing 0.8 --out " + (dir / "t").string())
          .exit_code,
      0);
  const auto r =
      run_cli("-q calib detect " + (dir / "t" / "b.exr").string() + " --target target58 --expect " +
              (dir / "t" / "expect_b.json").string() + " --truth " + (dir / "t" / "truth.json").string() +
              " --out " + (dir / "b.json").string());
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const json rep = json::parse(drrlab::test::read_text(dir / "b.detection.json"));
  EXPECT_EQ(rep["found"], 58);
  EXPECT_LT(rep["truth"]["rms_px"].get<double>(), 0.05);
}

TEST(DetectCli, BadInputOneLineExitOneNoFile) {
  const auto dir = scratch_dir();
  auto check = [&](const std::string& args, const std::string& needle) {
    const auto r = run_cli(args + " --out " + (dir / "out.json").string());
    EXPECT_EQ(r.exit_code, 1) << args << "\n" << r.output;
    EXPECT_NE(r.output.find("drrlab: error:"), std::string::npos) << r.output;
    EXPECT_EQ(r.output.find('\n'), r.output.size() - 1) << r.output;
    EXPECT_NE(r.output.find(needle), std::string::npos) << r.output;
    EXPECT_FALSE(std::filesystem::exists(dir / "out.json"));
    EXPECT_FALSE(std::filesystem::exists(dir / "out.detection.json"));
  };
  drrlab::test::write_text(dir / "garbage.exr", "not an exr");
  check("calib detect " + (dir / "garbage.exr").string() + " --target plate77", "garbage.exr");
  check("calib detect " + (dir / "missing.exr").string() + " --target plate77", "missing.exr");
  Image nan_image(32, 32);
  nan_image.add_channel("I", 1000.0)[40] = std::nan("");
  write_exr(dir / "nan.exr", {ExrPart{"plate", nan_image, {}}});
  check("calib detect " + (dir / "nan.exr").string() + " --target plate77", "pixel (8, 1) is not finite");
  Image flat(64, 64);
  flat.add_channel("I", 1000.0);
  write_exr(dir / "flat.exr", {ExrPart{"plate", flat, {}}});
  check("calib detect " + (dir / "flat.exr").string() + " --target plate77", "no balls found");
  check("calib detect " + (dir / "flat.exr").string() + " --target plate78", "unknown target \"plate78\"");
  check("calib detect " + (dir / "flat.exr").string() + " --target target58", "--expect");
}

}  // namespace
}  // namespace drrlab::calib
