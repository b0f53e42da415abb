// Tests of calib/targets.h: the targets' geometry from the seed (fig. 6.2, 6.6, 6.15), the projection of
// ball centres (the truth) against the imaging model, the exact rendering (a ball's peak is mu x diameter,
// the panel's level mu x thickness), the imaging (gain, blur, seeded noise), and `drrlab calib
// render-target` with its bad input.
#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <nlohmann/json.hpp>

#include "calib/targets.h"
#include "core/error.h"
#include "core/image.h"
#include "tests/test_util.h"

namespace drrlab::calib {
namespace {

using drrlab::test::expect_error;
using drrlab::test::run_cli;
using drrlab::test::scratch_dir;
using nlohmann::json;

Imager plate_imager(int n, double kappa) {
  const PinholeSpec spec = default_imagers(TargetKind::kPlate77, n, n)[0];
  Imager im = to_imager(spec, "test");
  if (kappa != 0)
    im.distortion = radial_distortion_on(im, kappa, Vec2(0.5 * (n - 1) + 7.3, 0.5 * (n - 1) - 4.1));
  return im;
}

TEST(Plate77, SeedGeometry77HolesOneEmpty) {
  const TargetDefinition t = make_target(TargetKind::kPlate77);
  EXPECT_EQ(t.plastic.wires.size(), 77u);   // 77 holes drilled
  EXPECT_EQ(t.fiducials_q_mm.size(), 76u);  // one left empty (seed: "each of the 76 ball bearings")
  ASSERT_EQ(t.plastic.boxes.size(), 1u);
  EXPECT_NEAR(t.plastic.boxes[0].size_mm.x(), 11.25 * 25.4, 1e-12);
  EXPECT_NEAR(t.plastic.boxes[0].size_mm.y(), 10.5 * 25.4, 1e-12);
  EXPECT_NEAR(t.plastic.boxes[0].size_mm.z(), 0.375 * 25.4, 1e-12);
  EXPECT_NEAR(2 * t.ball_radius_mm, 6.35, 1e-12);
  EXPECT_EQ(t.ball_at(t.empty_col, t.empty_row), -1);
  EXPECT_EQ(t.ball_at(-1, 0), -1);
  EXPECT_EQ(t.ball_at(11, 0), -1);
  for (size_t i = 0; i < t.fiducials_q_mm.size(); ++i) {
    EXPECT_EQ(t.ball_at(t.ball_hole[i].x(), t.ball_hole[i].y()), static_cast<int>(i));
    // Each ball rests on the imager face (z = 0) against the +s edge of its hole.
    EXPECT_NEAR(t.fiducials_q_mm[i].z(), -t.ball_radius_mm, 1e-12);
    const auto& w = t.plastic.wires[static_cast<size_t>(t.ball_hole[i].y() * 11 + t.ball_hole[i].x())];
    EXPECT_NEAR(t.fiducials_q_mm[i].y() - w.a_w_mm.y(), w.radius_mm - t.ball_radius_mm, 1e-12);
    EXPECT_NEAR(t.fiducials_q_mm[i].x(), w.a_w_mm.x(), 1e-12);
    EXPECT_EQ(t.plate_mm[i], t.fiducials_q_mm[i].head<2>());
  }
  // The empty hole's images under the rectangle's symmetries are all ball holes: the orientation is readable.
  EXPECT_GE(t.ball_at(10 - t.empty_col, t.empty_row), 0);
  EXPECT_GE(t.ball_at(t.empty_col, 6 - t.empty_row), 0);
  EXPECT_GE(t.ball_at(10 - t.empty_col, 6 - t.empty_row), 0);
}

TEST(Target58, FiftyEightBallsOnTheCoolerSeparatedInBothViews) {
  const TargetDefinition t = make_target(TargetKind::kTarget58);
  ASSERT_EQ(t.fiducials_q_mm.size(), 58u);
  EXPECT_NEAR(2 * t.ball_radius_mm, 12.7, 1e-12);
  const Vec3 half(115, 100, 75);
  for (size_t i = 0; i < 58; ++i) {
    const Vec3& c = t.fiducials_q_mm[i];
    // Touching one face from outside: one coordinate at half + R, the others within the face.
    int on_face = 0;
    for (int k = 0; k < 3; ++k) {
      if (std::abs(std::abs(c[k]) - (half[k] + t.ball_radius_mm)) < 1e-9)
        ++on_face;
      else
        EXPECT_LT(std::abs(c[k]), half[k]);
    }
    EXPECT_EQ(on_face, 1) << i;
    EXPECT_GE(c.z(), -75.0);  // nothing on the bottom
    for (size_t j = 0; j < i; ++j) EXPECT_GE((c - t.fiducials_q_mm[j]).norm(), 4 * t.ball_radius_mm);
  }
  for (const PinholeSpec& s : default_imagers(TargetKind::kTarget58)) {
    const Imager im = to_imager(s, "test");
    std::vector<Vec2> px;
    for (const Vec3& c : t.fiducials_q_mm) {
      const auto p = project_point(im, c, "test");
      ASSERT_TRUE(p && p->in_image);
      px.push_back(p->image_px);
    }
    const double diameter_px = 12.7 * 1300.0 / 1200.0 / 0.5;  // the farthest ball's image, lower bound
    for (size_t i = 0; i < px.size(); ++i)
      for (size_t j = 0; j < i; ++j)
        EXPECT_GE((px[i] - px[j]).norm(), 1.2 * diameter_px) << s.name << i << " " << j;
  }
}

TEST(Cube18, NineBallsPerFaceOn3625InchCentres) {
  const TargetDefinition t = make_target(TargetKind::kCube18);
  ASSERT_EQ(t.fiducials_q_mm.size(), 18u);
  EXPECT_NEAR(2 * t.ball_radius_mm, 0.125 * 25.4, 1e-12);
  int top = 0;
  for (const Vec3& c : t.fiducials_q_mm) {
    top += c.z() > 0;
    EXPECT_NEAR(std::abs(c.z()), 4.5 * 25.4 - 0.1875 * 25.4, 1e-12);  // mid-sheet
    EXPECT_NEAR(std::remainder(c.x(), 3.625 * 25.4), 0.0, 1e-9);
    EXPECT_NEAR(std::remainder(c.y(), 3.625 * 25.4), 0.0, 1e-9);
  }
  EXPECT_EQ(top, 9);
  // Every ball's image is inside the default film and no two overlap.
  const Imager im = to_imager(default_imagers(TargetKind::kCube18)[0], "test");
  std::vector<Vec2> px;
  for (const Vec3& c : t.fiducials_q_mm) {
    const auto p = project_point(im, c, "test");
    ASSERT_TRUE(p && p->in_image);
    px.push_back(p->image_px);
  }
  for (size_t i = 0; i < px.size(); ++i)
    for (size_t j = 0; j < i; ++j) EXPECT_GT((px[i] - px[j]).norm(), 40.0);
}

// The truth's projection inverts the imaging model: the world point of pixel (c, r) projects back onto
// (c, r), through the distortion too (eq. 6.4-6.5 inverted).
TEST(ProjectPoint, InvertsPixelCenterWithAndWithoutDistortion) {
  for (double kappa : {0.0, 2e-8, -1e-7}) {
    const Imager im = plate_imager(512, kappa);
    for (const Vec2& px :
         {Vec2(0, 0), Vec2(511, 0), Vec2(255.5, 300.25), Vec2(511, 511), Vec2(17.3, 480.9)}) {
      const Vec3 on_detector = im.pixel_center_w(px.x(), px.y());
      // A point halfway along the ray projects to the same pixel.
      const Vec3 mid = 0.5 * (on_detector + im.source_w_mm);
      const auto p = project_point(im, mid, "test");
      ASSERT_TRUE(p);
      EXPECT_LT((p->image_px - px).norm(), 1e-8) << kappa;
      EXPECT_TRUE(p->in_image);
    }
    // Behind the source: no projection.
    EXPECT_FALSE(project_point(im, im.source_w_mm - (im.center_w_mm - im.source_w_mm), "test"));
  }
}

// A window of the image has the image's rays (the renderer draws each ball over its window only).
TEST(WindowImager, SameRaysAsTheImageWithAndWithoutDistortion) {
  for (double kappa : {0.0, 2e-7}) {
    Imager im = plate_imager(512, kappa);
    if (im.distortion) im.distortion->H(2, 0) = 1e-5;  // a projective part too
    const Imager w = window_imager(im, 100, 37, 40, 25);
    EXPECT_EQ(w.cols, 40);
    for (const Vec2& px : {Vec2(0, 0), Vec2(39, 24), Vec2(12.5, 3.25)})
      EXPECT_LT((w.pixel_center_w(px.x(), px.y()) - im.pixel_center_w(px.x() + 100, px.y() + 37)).norm(),
                1e-9);
  }
}

// Rendered exactly: a ball's peak U is mu x its diameter (a chord through the centre), the panel's level is
// mu x thickness, and under distortion the peak sits at the true (projected, distorted) centre.
TEST(RenderTarget, Plate77PeaksAndLevelsAreExactAndFollowTheDistortion) {
  const TargetDefinition t = make_target(TargetKind::kPlate77);
  const Imager im = plate_imager(512, 2e-7);  // strong: ~10 px at the corners
  const PinholeSpec spec = default_imagers(TargetKind::kPlate77, 512, 512, 0.6)[0];
  Imager wide = to_imager(spec, "test");
  wide.distortion = im.distortion;
  wide.distortion->H << 0.6, 0, 0, 0, 0.6, 0, 0, 0, 1;
  wide.distortion->origin_w_mm = to_imager(spec, "test").pixel_center_w(0, 0);
  const Mat4 T_w_q = plate_on_detector(spec, Vec2::Zero(), 0.0);
  ImagingSettings clean;
  const RenderedView v = render_target(t, {wide}, T_w_q, clean)[0];
  ASSERT_EQ(v.truth.size(), 76u);
  double largest_shift = 0;
  for (size_t i = 0; i < v.truth.size(); ++i) {
    ASSERT_TRUE(v.truth[i] && v.truth[i]->in_image);
    const Vec2 px = v.truth[i]->image_px;
    // The undistorted position: detector mm / pitch.
    largest_shift = std::max(largest_shift, (px - v.truth[i]->detector_mm / 0.6).norm());
    double peak = 0;
    Vec2 at = Vec2::Zero();
    for (int r = static_cast<int>(px.y()) - 4; r <= static_cast<int>(px.y()) + 4; ++r)
      for (int c = static_cast<int>(px.x()) - 4; c <= static_cast<int>(px.x()) + 4; ++c)
        if (v.U[static_cast<size_t>(r) * 512 + c] > peak)
          peak = v.U[static_cast<size_t>(r) * 512 + c], at = Vec2(c, r);
    EXPECT_LT((at - px).norm(), 0.75) << i;
    EXPECT_LE(peak, kMuSteelPerMm * 6.35 * (1 + 1e-12));
    EXPECT_GT(peak, kMuSteelPerMm * 6.35 * 0.98);
    EXPECT_EQ(v.intensity[static_cast<size_t>(at.y()) * 512 + at.x()],
              clean.gain * std::exp(-v.U[static_cast<size_t>(at.y()) * 512 + at.x()]));
  }
  EXPECT_GT(largest_shift, 4.0);  // the test sees the distortion
  // The panel between holes near the centre: mu x thickness / cos(theta) (theta ~ 0 there).
  const auto c = project_point(
      wide, T_w_q.topLeftCorner<3, 3>() * Vec3(12.7, 0, -5) + T_w_q.topRightCorner<3, 1>(), "t");
  ASSERT_TRUE(c);
  const double level =
      v.U[static_cast<size_t>(std::lround(c->image_px.y())) * 512 + std::lround(c->image_px.x())];
  EXPECT_NEAR(level, kMuPolycarbonatePerMm * 0.375 * 25.4, 2e-5);
  EXPECT_EQ(v.U[0], 0.0);  // the image's corner sees past the panel (153.6 mm off the centre)
}

TEST(ApplyImaging, GainBlurAndSeededNoise) {
  const int n = 128;
  std::vector<double> U(n * n, 0.0);
  for (int r = 40; r < 80; ++r)
    for (int c = 50; c < 70; ++c) U[static_cast<size_t>(r) * n + c] = 2.0;
  ImagingSettings s;
  s.gain = 500;
  const std::vector<double> I = apply_imaging(U, n, n, s, 1);
  EXPECT_EQ(I[0], 500.0);
  EXPECT_EQ(I[60 * n + 60], 500.0 * std::exp(-2.0));
  s.blur_sigma_px = 2.0;
  const std::vector<double> B = apply_imaging(U, n, n, s, 1);
  double deficit_I = 0, deficit_B = 0;
  for (size_t p = 0; p < I.size(); ++p) deficit_I += 500 - I[p], deficit_B += 500 - B[p];
  EXPECT_NEAR(deficit_B / deficit_I, 1.0, 1e-9);  // the blur keeps the shadow's integral (away from borders)
  EXPECT_LT(B[60 * n + 48], I[60 * n + 48]);      // the shadow spreads out
  s.blur_sigma_px = 0;
  s.noise = 0.02;
  const std::vector<double> N1 = apply_imaging(U, n, n, s, 7), N2 = apply_imaging(U, n, n, s, 7),
                            N3 = apply_imaging(U, n, n, s, 8);
  EXPECT_EQ(N1, N2);  // seeded
  EXPECT_NE(N1, N3);
  double se = 0;
  for (size_t p = 0; p < I.size(); ++p) se += (N1[p] - I[p]) * (N1[p] - I[p]);
  EXPECT_NEAR(std::sqrt(se / I.size()) / (0.02 * 500), 1.0, 0.03);
}

TEST(RenderTarget, RemovedAndSpuriousBalls) {
  const TargetDefinition t = make_target(TargetKind::kPlate77);
  const std::vector<Vec3> spurious = spurious_positions(t, 2);
  ASSERT_EQ(spurious.size(), 2u);
  for (const Vec3& s : spurious)
    for (const Vec3& f : t.fiducials_q_mm) EXPECT_GT((s - f).head<2>().norm(), 0.4 * 25.4);
  const TargetDefinition t58 = make_target(TargetKind::kTarget58);
  for (const Vec3& s : spurious_positions(t58, 1))
    for (const Vec3& f : t58.fiducials_q_mm) EXPECT_GT((s - f).norm(), 3 * t58.ball_radius_mm);
  const PinholeSpec spec = default_imagers(TargetKind::kPlate77, 256, 256, 1.2)[0];
  const Imager wide = to_imager(spec, "test");
  TargetSceneChanges changes;
  changes.removed = {40};
  changes.spurious_q_mm = spurious;
  const RenderedView v = render_target(t, {wide}, plate_on_detector(spec, Vec2::Zero(), 0), {}, changes)[0];
  const Vec2 gone = v.truth[40]->image_px;
  EXPECT_LT(v.U[static_cast<size_t>(std::lround(gone.y())) * 256 + std::lround(gone.x())], 0.1);  // no steel
  ASSERT_EQ(v.spurious_truth.size(), 2u);
  const Vec2 extra = v.spurious_truth[0]->image_px;
  EXPECT_GT(v.U[static_cast<size_t>(std::lround(extra.y())) * 256 + std::lround(extra.x())], 2.0);
  changes.removed = {76};
  expect_error([&] { render_target(t, {wide}, Mat4::Identity(), {}, changes); },
               {"removed ball 76", "0..75"});
}

TEST(TargetsBadInput, NamesAndSettings) {
  expect_error([] { parse_target_kind("plate76", "--target"); },
               {"--target", "plate76", "plate77, target58, cube18"});
  ImagingSettings s;
  s.gain = std::nan("");
  expect_error([&] { s.validate("imaging"); }, {"imaging", "gain"});
  s.gain = 1;
  s.noise = -1;
  expect_error([&] { s.validate("imaging"); }, {"noise"});
}

// ---------------------------------------------------------------------------------
// drrlab calib render-target
// ---------------------------------------------------------------------------------

TEST(RenderTargetCli, Plate77WritesImagesTruthAndPoints) {
  const auto dir = scratch_dir() / "plate";
  const auto r = run_cli(
      "calib render-target plate77 --pixels 384 --spacing 0.8 --noise 0.01 --blur 1 --spurious 1 "
      "--remove 5 --plate-rotation-deg 2 --out " +
      dir.string());
  ASSERT_EQ(r.exit_code, 0) << r.output;
  for (const char* f : {"plate.exr", "plate.png", "truth.json", "points.json"})
    EXPECT_TRUE(std::filesystem::exists(dir / f)) << f;
  const json points = json::parse(drrlab::test::read_text(dir / "points.json"));
  EXPECT_EQ(points.size(), 3u);  // the contract's plate_mm, image_px, and pixels
  EXPECT_EQ(points["plate_mm"].size(), 76u);
  EXPECT_EQ(points["image_px"].size(), 76u);
  EXPECT_FALSE(points["image_px"][5].is_null());  // the truth keeps the removed ball
  const json truth = json::parse(drrlab::test::read_text(dir / "truth.json"));
  EXPECT_EQ(truth["target"], "plate77");
  EXPECT_EQ(truth["removed"], json({5}));
  EXPECT_EQ(truth["imagers"][0]["imager"]["distortion"]["kappa"], 2e-8);
  EXPECT_TRUE(truth.contains("model_plate"));
  EXPECT_EQ(truth["imagers"][0]["spurious_image_px"].size(), 1u);
  const auto parts = read_exr(dir / "plate.exr");
  ASSERT_EQ(parts.size(), 1u);
  EXPECT_EQ(parts[0].image.width, 384);
  EXPECT_TRUE(parts[0].image.find("I"));
}

TEST(RenderTargetCli, Target58WritesTheProjectionInput) {
  const auto dir = scratch_dir() / "t58";
  const auto r = run_cli("-q calib render-target target58 --pixels 512 --spacing 1.0 --out " + dir.string());
  ASSERT_EQ(r.exit_code, 0) << r.output;
  for (const char* f :
       {"a.exr", "b.exr", "a.png", "truth.json", "target.json", "expect_a.json", "expect_b.json"})
    EXPECT_TRUE(std::filesystem::exists(dir / f)) << f;
  const json target = json::parse(drrlab::test::read_text(dir / "target.json"));
  EXPECT_EQ(target["fiducials_mm"].size(), 58u);
  ASSERT_EQ(target["imagers"].size(), 2u);
  EXPECT_EQ(target["imagers"][0]["name"], "a");
  EXPECT_EQ(target["imagers"][0]["detector"]["pixels"], json({512, 512}));
  EXPECT_EQ(target["imagers"][0]["points_mm"].size(), 58u);
  // points_mm are eq. 6.13's (r, s) = pixel x spacing without distortion.
  const json truth = json::parse(drrlab::test::read_text(dir / "truth.json"));
  for (size_t i = 0; i < 58; ++i) {
    const json& p = target["imagers"][1]["points_mm"][i];
    const json& q = truth["imagers"][1]["image_px"][i];
    ASSERT_FALSE(p.is_null());
    EXPECT_NEAR(p[0].get<double>(), q[0].get<double>() * 1.0, 1e-9);
    EXPECT_NEAR(p[1].get<double>(), q[1].get<double>() * 1.0, 1e-9);
  }
  const auto cube = scratch_dir() / "cube";
  EXPECT_EQ(
      run_cli("-q calib render-target cube18 --pixels 256 --spacing 1.4 --out " + cube.string()).exit_code,
      0);
  EXPECT_TRUE(std::filesystem::exists(cube / "film.exr"));
}

TEST(RenderTargetCli, BadInputOneLineExitOneNoFiles) {
  const auto dir = scratch_dir() / "bad";
  auto one_line = [](const std::string& out) {
    return out.find("drrlab: error:") != std::string::npos && out.find('\n') == out.size() - 1;
  };
  auto r = run_cli("-q calib render-target plate77 --kappa -1e-4 --out " + dir.string());  // folds the image
  EXPECT_EQ(r.exit_code, 1) << r.output;
  EXPECT_TRUE(one_line(r.output)) << r.output;
  EXPECT_NE(r.output.find("kappa"), std::string::npos) << r.output;
  EXPECT_FALSE(std::filesystem::exists(dir / "truth.json"));
  r = run_cli("-q calib render-target plate77 --remove 99 --out " + dir.string());
  EXPECT_EQ(r.exit_code, 1);
  EXPECT_TRUE(one_line(r.output)) << r.output;
  r = run_cli("-q calib render-target plate77 --pixels 8 --out " + dir.string());
  EXPECT_EQ(r.exit_code, 1);
  EXPECT_TRUE(one_line(r.output)) << r.output;
  EXPECT_NE(run_cli("-q calib render-target plate76 --out " + dir.string()).exit_code, 0);
  EXPECT_FALSE(std::filesystem::exists(dir / "plate.exr"));
}

}  // namespace
}  // namespace drrlab::calib
