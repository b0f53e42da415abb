// Tests of the distortion model (core/imaging_model.h: Distortion, rendered through by every method),
// its 2D<->2D calibration (calib/distortion.h) and the `drrlab calib distortion | map` commands.
// Stiff cases (../shared/stiff-cases.md, "Calibration"): the inverse near and beyond the fold radius of
// eq. 6.4, a model that folds the image or sends it through H's horizon, too few / collinear / NaN /
// mismatched points, a misdetected ball (outlier), a missing one (null), kappa = 0 (centre not
// identifiable), binned images (registration pyramids).
#include <gtest/gtest.h>

#include <cmath>
#include <random>

#include "calib/distortion.h"
#include "core/error.h"
#include "core/image.h"
#include "core/phantom.h"
#include "core/scene.h"
#include "core/strict_json.h"
#include "pipeline/pipeline.h"
#include "reference/transgraph/transgraph.h"
#include "tests/test_util.h"

namespace drrlab {
namespace {

using nlohmann::json;
using Vec2 = Eigen::Vector2d;

// An image intensifier-like model on a 640 x 480 image: 4.6 % pincushion correction at the corners and a
// mildly projective H (0.5 mm pixels on a tilted plate).
Distortion truth_model() {
  Distortion d;
  d.kappa = 3e-7;
  d.center_px = Vec2(331.7, 236.2);
  d.H << 0.5, 0.012, -160.0, -0.008, 0.49, -118.0, 2e-5, -1e-5, 1.0;
  return d;
}

// The 77-ball plate: 11 x 7 balls 25 mm apart about the plate centre, seen through `m` (true centres).
calib::DistortionPoints plate_points(const Distortion& m, double noise_mm = 0, uint64_t seed = 1) {
  calib::DistortionPoints pts;
  std::mt19937_64 rng(seed);
  std::normal_distribution<double> n(0.0, 1.0);
  // The plate point -> pixel through the true model; noise is added on the plate's scale (mm) through the
  // local pixel pitch, so that 0.1 mm of noise is 0.1 mm at the plate.
  for (int j = 0; j < 7; ++j)
    for (int i = 0; i < 11; ++i) {
      const Vec2 p(-125.0 + 25.0 * i, -75.0 + 25.0 * j);
      Vec2 u = m.image_px(p, "plate");
      if (noise_mm > 0) u += Vec2(n(rng), n(rng)) * (noise_mm / 0.5);
      pts.plate_mm.push_back(p);
      pts.image_px.emplace_back(u);
    }
  pts.pixels = std::array<int, 2>{640, 480};
  return pts;
}

TEST(DistortionModel, InverseRoundTripsOverTheImageAndFailsBeyondTheFold) {
  for (double kappa : {3e-7, -3e-7, 0.0}) {
    Distortion d = truth_model();
    d.kappa = kappa;
    d.validate(640, 480, "model");
    for (int r = 0; r < 480; r += 37)
      for (int c = 0; c < 640; c += 41) {
        const Vec2 back = d.image_px(d.plate_mm(c, r), "round trip");
        EXPECT_LT((back - Vec2(c, r)).norm(), 1e-9) << kappa << " at " << c << ", " << r;
      }
  }
  // kappa < 0: eq. 6.4 folds at |d| = 1/sqrt(-3 kappa); just inside, the inverse is still exact, and a
  // corrected point beyond (2/3)/sqrt(-3 kappa) has no inverse at all: a one-line error, not a wrong point.
  const double kappa = -1e-5, fold = radial1_fold_radius(kappa);
  const Vec2 c(0, 0);
  const Vec2 near = radial1_distort(Vec2(0.999 * fold, 0), c, kappa);
  EXPECT_NEAR(radial1_undistort(near, c, kappa, "near").x(), 0.999 * fold, 1e-6 * fold);
  test::expect_error([&] { radial1_undistort(Vec2(1.001 * radial1_max_radius(kappa), 0), c, kappa, "far"); },
                     {"far", "invertible"});
}

TEST(DistortionModel, ValidateRejectsAFoldedImageAndAHorizonCrossing) {
  Distortion d = truth_model();
  d.kappa = -1.8e-6;  // fold radius 430 px: the corners of 640 x 480 lie <= 411 px from the centre
  EXPECT_NO_THROW(d.validate(640, 480, "m"));
  test::expect_error([&] { d.validate(1000, 1000, "imagers[0].distortion"); },
                     {"imagers[0].distortion", "folds the image"});
  Distortion h = truth_model();
  h.H(2, 0) = -1.0 / 300;  // w = 0 on the column c' = 300
  test::expect_error([&] { h.validate(640, 480, "imagers[1].distortion"); },
                     {"imagers[1].distortion", "infinity"});
  Distortion n = truth_model();
  n.kappa = NAN;
  test::expect_error([&] { n.validate(640, 480, "m"); }, {"kappa", "not finite"});
  Distortion s = truth_model();
  s.H.row(1) = s.H.row(0);
  test::expect_error([&] { s.validate(640, 480, "m"); }, {"singular"});
}

TEST(DistortionModel, BinnedModelSeesTheBlockCentres) {
  const Distortion d = truth_model();
  for (int b : {2, 3, 4}) {
    const Distortion db = d.binned(b);
    for (int r = 0; r < 480 / b; r += 7)
      for (int c = 0; c < 640 / b; c += 9)
        EXPECT_LT((db.plate_mm(c, r) - d.plate_mm(b * c + 0.5 * (b - 1), b * r + 0.5 * (b - 1))).norm(),
                  1e-12);
    // binned twice = binned once by the product
    EXPECT_LT((d.binned(2).binned(b).plate_mm(3, 5) - d.binned(2 * b).plate_mm(3, 5)).norm(), 1e-12);
  }
}

// Scenes: inline and by path; bad models are one-line errors naming the field.
TEST(DistortionScene, ParsesInlineAndFromAModelFileAndRejectsBadOnes) {
  const auto dir = test::scratch_dir();
  json model = strict_json::distortion_to_json(truth_model());
  model["rms_mm"] = 0.01;  // a MODEL.json's report fields are ignored through the path form
  test::write_text(dir / "model.json", model.dump());
  json scene = default_scene_json();
  scene["imagers"][0]["detector"]["pixels"] = {640, 480};
  scene["imagers"][0]["distortion"] = "model.json";
  test::write_text(dir / "a.json", scene.dump());
  const Scene a = read_scene_file(dir / "a.json");
  ASSERT_TRUE(a.imagers[0].distortion.has_value());
  EXPECT_DOUBLE_EQ(a.imagers[0].distortion->kappa, 3e-7);
  // origin: the undistorted pixel (0, 0); the identity model H = diag(du, dv, 1) gives the flat panel back.
  Imager flat = a.imagers[0];
  flat.distortion.reset();
  EXPECT_LT((a.imagers[0].distortion->origin_w_mm - flat.pixel_center_w(0, 0)).norm(), 1e-12);
  Imager id = flat;
  id.distortion = radial_distortion_on(flat, 0.0, Vec2::Zero());
  for (int r = 0; r < 480; r += 53)
    for (int c = 0; c < 640; c += 71)
      EXPECT_LT((id.pixel_center_w(c, r) - flat.pixel_center_w(c, r)).norm(), 1e-10);

  json inline_scene = scene;
  inline_scene["imagers"][0]["distortion"] = strict_json::distortion_to_json(truth_model());
  test::write_text(dir / "b.json", inline_scene.dump());
  EXPECT_TRUE(read_scene_file(dir / "b.json").imagers[0].distortion.has_value());
  auto bad = [&](const std::function<void(json&)>& edit, const std::vector<std::string>& needles) {
    json s = inline_scene;
    edit(s["imagers"][0]["distortion"]);
    test::write_text(dir / "bad.json", s.dump());
    test::expect_error([&] { read_scene_file(dir / "bad.json"); }, needles);
  };
  bad([](json& d) { d["H"][2][2] = 2.0; }, {"bad.json", "imagers[0].distortion.H[2][2]", "must be 1"});
  bad([](json& d) { d["kappa"] = -1e-5; }, {"bad.json", "imagers[0]", "folds the image"});
  bad([](json& d) { d["kappa"] = "x"; }, {"bad.json", "imagers[0].distortion.kappa"});
  bad([](json& d) { d["rms_mm"] = 1; }, {"bad.json", "rms_mm"});  // inline: strict
  bad([](json& d) { d["model"] = "brown-conrady"; }, {"bad.json", "unknown distortion model"});
  json missing = scene;
  missing["imagers"][0]["distortion"] = "nope.json";
  test::write_text(dir / "c.json", missing.dump());
  test::expect_error([&] { read_scene_file(dir / "c.json"); }, {"imagers[0].distortion", "nope.json"});
}

// Every renderer projects through the model. Truth: with kappa = 0 and H = diag(2 du, 2 dv, 1), pixel (c, r)
// sees exactly the plate point of undistorted pixel (2c, 2r), so the distorted half-size image is every
// other pixel of the undistorted one, derivatives included, for every method.
TEST(DistortionRenderers, ZoomModelPicksEveryOtherPixelForEveryMethod) {
  const EllipsoidPhantom phantom({{Vec3(0, 0, 0), Vec3(40, 30, 35), Vec3(0, 0, 0), 0.02},
                                  {Vec3(8, -6, 5), Vec3(12, 9, 14), Vec3(10, 20, 30), 0.015}},
                                 "zoom phantom");
  SceneData data;
  data.mu = voxelize(phantom, {24, 24, 24}, Vec3(-60, -60, -60), Vec3(60, 60, 60), 2);
  data.phantom = phantom;
  const Imager full = test::ap_imager(48, 40, 3.0, 500.0, 800.0);
  Imager half = full;
  half.cols = 24, half.rows = 20;
  Distortion zoom;
  zoom.H = Eigen::Vector3d(2 * full.du_mm, 2 * full.dv_mm, 1.0).asDiagonal();
  zoom.origin_w_mm = full.pixel_center_w(0, 0);
  half.distortion = zoom;
  half.validate("half");
  const Pose pose = test::euler_pose({2, -3, 1, 4, -2, 3});
  for (const char* method : {"analytic", "exact", "trilinear"}) {
    Scene scene;
    scene.render.method = method;
    const bool derivs = std::string(method) == "trilinear";
    scene.render.derivatives = derivs;
    const auto r = make_renderer(scene, data);
    RenderRequest req;
    req.derivatives = derivs;
    const Image a = r->render(full, pose, req), b = r->render(half, pose, req);
    ASSERT_EQ(a.names, b.names);
    for (size_t ch = 0; ch < a.names.size(); ++ch)
      for (int row = 0; row < half.rows; ++row)
        for (int col = 0; col < half.cols; ++col)
          EXPECT_NEAR(b.channels[ch][row * half.cols + col], a.channels[ch][2 * row * full.cols + 2 * col],
                      1e-12)
              << method << " " << a.names[ch] << " at " << col << ", " << row;
  }
}

// The Transgraph (its own pixel loop, affine without a model): with the model, per pixel; the identity
// model renders the undistorted image bit for bit, and a real model agrees with trilinear as closely as
// the undistorted imager does.
TEST(DistortionRenderers, TransgraphProjectsThroughTheModel) {
  // A body and a ball near the edge of the field, where the model moves the image most.
  const EllipsoidPhantom phantom({{Vec3(0, 0, 0), Vec3(40, 30, 35), Vec3(0, 0, 0), 0.02},
                                  {Vec3(34, 30, 0), Vec3(8, 8, 8), Vec3(0, 0, 0), 0.05}},
                                 "tg phantom");
  const Volume mu = voxelize(phantom, {24, 24, 24}, Vec3(-48, -48, -48), Vec3(48, 48, 48), 2);
  Imager im = test::ap_imager(32, 32, 4.0, 500.0, 800.0);
  Distortion d;
  d.kappa = 2e-4;  // 10 % at the centre of an edge (radius 16 px), 19 % at the corners
  d.center_px = Vec2(15.2, 16.1);
  d.H = Eigen::Vector3d(im.du_mm, im.dv_mm, 1.0).asDiagonal();
  d.H(0, 2) = -0.3, d.H(1, 2) = 0.2;
  d.origin_w_mm = im.pixel_center_w(0, 0);
  Imager dist = im;
  dist.distortion = d;
  TransgraphSettings st;
  st.pose_range = {{-3, 3}, {-3, 3}, {-3, 3}, {-3, 3}, {-3, 3}, {-3, 3}};
  st.c0_spacing_mm = 2.0;
  TransgraphBuildOptions opt;
  opt.progress = false;
  const Transgraph tg = build_transgraph(mu, {dist}, st, opt);
  const TransgraphRenderer tgr(tg);
  SceneData data;
  data.mu = mu;
  Scene scene;
  scene.render.method = "trilinear";
  scene.render.derivatives = true;
  const auto tri = make_renderer(scene, data);
  RenderRequest req;
  req.derivatives = true;
  const Pose pose = test::euler_pose({1, -1, 0.5, 1, -2, 1.5});
  const Image t = tgr.render(dist, pose, req), ref = tri->render(dist, pose, req);
  const Image t0 = tgr.render(im, pose, req), ref0 = tri->render(im, pose, req);
  const auto* valid = t.find("valid");
  ASSERT_NE(valid, nullptr);
  double err = 0, err0 = 0, scale = 0;
  int n_valid = 0;
  for (size_t p = 0; p < t.channel("U").size(); ++p) {
    if ((*valid)[p] == 0 || (*t0.find("valid"))[p] == 0) continue;
    ++n_valid;
    err = std::max(err, std::abs(t.channel("U")[p] - ref.channel("U")[p]));
    err0 = std::max(err0, std::abs(t0.channel("U")[p] - ref0.channel("U")[p]));
    scale = std::max(scale, std::abs(ref.channel("U")[p]));
  }
  EXPECT_GT(n_valid, 900);
  EXPECT_GT(scale, 1.0);
  EXPECT_LT(err, 2 * err0 + 1e-3 * scale) << "distorted " << err << " undistorted " << err0;
  // The model moves the image: the distorted and undistorted renders differ by far more than that.
  double moved = 0;
  for (size_t p = 0; p < ref.channel("U").size(); ++p)
    moved = std::max(moved, std::abs(ref.channel("U")[p] - ref0.channel("U")[p]));
  EXPECT_GT(moved, 5 * err) << "moved " << moved << " error " << err;
}

#ifdef DRRLAB_WITH_GL
// gl: rendered on the flat panel around the plate points, then resampled (bilinear): close to trilinear
// through the same model, not exact.
TEST(DistortionRenderers, GlResamplesOntoTheModel) {
  const EllipsoidPhantom phantom({{Vec3(0, 0, 0), Vec3(40, 30, 35), Vec3(0, 0, 0), 0.02}}, "gl phantom");
  SceneData data;
  data.mu = voxelize(phantom, {32, 32, 32}, Vec3(-48, -48, -48), Vec3(48, 48, 48), 2);
  Imager im = test::ap_imager(64, 64, 2.0, 500.0, 800.0);
  im.distortion = radial_distortion_on(im, 5e-6, Vec2(30.5, 33.0));
  Scene scene;
  scene.render.method = "trilinear";
  const auto tri = make_renderer(scene, data);
  scene.render.method = "gl";
  const auto gl = make_renderer(scene, data);
  const Pose pose = test::euler_pose({1, 2, -1, 3, -2, 1});
  const Image a = gl->render(im, pose, {}), b = tri->render(im, pose, {});
  EXPECT_LT(test::relative_rms(a.channel("U"), b.channel("U")), 0.02);
}
#endif

// ------------------------------------------------------------------------------------------------------
// Calibration
// ------------------------------------------------------------------------------------------------------

TEST(DistortionFit, NoiselessPlateRecoversTheModelToAThousandthOfAPixel) {
  const Distortion truth = truth_model();
  const auto pts = plate_points(truth);
  const calib::DistortionFit fit = calib::fit_distortion(pts, {}, "plate");
  EXPECT_EQ(fit.points_used, 77);
  EXPECT_TRUE(fit.outliers.empty());
  EXPECT_LT(fit.rms_mm, 1e-6);
  EXPECT_LT(calib::distortion_recovery_error_px(truth, fit.model, 640, 480), 1e-3);
  EXPECT_NEAR(fit.model.kappa, truth.kappa, 1e-5 * truth.kappa);
  EXPECT_LT((fit.model.center_px - truth.center_px).norm(), 1e-3);
  // The seed's fit alone (Nelder-Mead, DLT inside) already gets there; OpenCV's findHomography on the
  // corrected points agrees with H.
  EXPECT_LT(calib::distortion_recovery_error_px(truth, fit.nelder_mead.model, 640, 480), 1e-2);
  EXPECT_LT(fit.opencv_max_difference_mm, 1e-5);  // its own LM refinement stops at ~1e-6 mm
  EXPECT_TRUE(fit.center_identified);
}

TEST(DistortionFit, NoisyPlateResidualsMatchTheNoise) {
  const Distortion truth = truth_model();
  for (double sigma : {0.05, 0.1, 0.2}) {
    double rms2 = 0, rec = 0;
    const int trials = 5;
    for (int t = 0; t < trials; ++t) {
      const calib::DistortionFit fit =
          calib::fit_distortion(plate_points(truth, sigma, 100 + t), {}, "noisy");
      rms2 += fit.rms_mm * fit.rms_mm / trials;
      rec = std::max(rec, calib::distortion_recovery_error_px(truth, fit.model, 640, 480));
      EXPECT_TRUE(fit.outliers.empty()) << sigma;
    }
    // E |r|^2 = 2 sigma^2 (1 - 11 / (2 n)) for n points and 11 parameters (per-axis sigma).
    const double expected = sigma * std::sqrt(2.0 * (1.0 - 11.0 / 154.0));
    EXPECT_NEAR(std::sqrt(rms2), expected, 0.2 * expected) << sigma;
    EXPECT_LT(rec, 10 * sigma / 0.5) << sigma;  // px: a few noise sigmas at worst, at the corners
  }
}

TEST(DistortionFit, MisdetectedBallIsRejectedAndMissingBallSkipped) {
  const Distortion truth = truth_model();
  auto pts = plate_points(truth);
  *pts.image_px[40] += Vec2(6.0, -4.0);  // a ball found 7 px off (a neighbouring blob)
  pts.image_px[12].reset();              // not found
  const calib::DistortionFit fit = calib::fit_distortion(pts, {}, "plate");
  ASSERT_EQ(fit.outliers, std::vector<int>{40});
  EXPECT_EQ(fit.missing, std::vector<int>{12});
  EXPECT_EQ(fit.points_used, 75);
  EXPECT_GT(*fit.residual_mm[40], 2.0);
  EXPECT_FALSE(fit.residual_mm[12].has_value());
  EXPECT_LT(calib::distortion_recovery_error_px(truth, fit.model, 640, 480), 1e-3);
  const json j = calib::distortion_fit_json(fit, pts);
  EXPECT_EQ(j.at("outliers").at(0).at("index"), 40);
  EXPECT_TRUE(j.at("residuals_mm").at(12).is_null());
}

TEST(DistortionFit, NoDistortionLeavesTheCentreUnidentifiedButTheMapExact) {
  Distortion truth = truth_model();
  truth.kappa = 0;
  const calib::DistortionFit fit = calib::fit_distortion(plate_points(truth), {}, "flat");
  EXPECT_LT(calib::distortion_recovery_error_px(truth, fit.model, 640, 480), 1e-3);
  EXPECT_FALSE(fit.center_identified);
}

TEST(DistortionFit, BadPointSetsAreOneLineErrors) {
  auto pts = plate_points(truth_model());
  auto few = pts;
  few.plate_mm.resize(5), few.image_px.resize(5);
  test::expect_error([&] { calib::fit_distortion(few, {}, "few.json"); }, {"few.json", "at least 6"});
  auto line = pts;  // every point on one row of the plate: collinear
  line.plate_mm.resize(11), line.image_px.resize(11);
  test::expect_error([&] { calib::fit_distortion(line, {}, "line.json"); }, {"line.json"});
  auto nan = pts;
  nan.image_px[3] = Vec2(NAN, 1);
  test::expect_error([&] { calib::fit_distortion(nan, {}, "nan.json"); }, {"nan.json", "image_px[3]"});
  const json mismatched = {{"plate_mm", {{0, 0}, {1, 0}}}, {"image_px", {{0, 0}}}};
  test::expect_error([&] { calib::parse_distortion_points(mismatched, "m.json"); }, {"m.json", "mismatched"});
  const json typo = {{"plate_mm", {{0, 0}}}, {"image_px", {{0, 0}}}, {"imagepx", 1}};
  test::expect_error([&] { calib::parse_distortion_points(typo, "t.json"); }, {"t.json", "imagepx"});
}

TEST(DistortionCorrection, CorrectedImageOfAPlateShowsTheBallsOnTheGrid) {
  // A synthetic "image": a Gaussian blob at each ball's true pixel; corrected, each lands on its plate mm.
  const Distortion truth = truth_model();
  const auto pts = plate_points(truth);
  Image im(640, 480);
  auto& ch = im.add_channel("U");
  for (const auto& u : pts.image_px)
    for (int r = std::max(0, int(u->y()) - 8); r < std::min(480, int(u->y()) + 9); ++r)
      for (int c = std::max(0, int(u->x()) - 8); c < std::min(640, int(u->x()) + 9); ++c)
        ch[r * 640 + c] += std::exp(-((c - u->x()) * (c - u->x()) + (r - u->y()) * (r - u->y())) / 8.0);
  const calib::PlateGridSpec g = calib::default_plate_grid(truth, 640, 480);
  EXPECT_NEAR(g.pitch_mm, 0.5, 0.05);
  const Image out = calib::correct_image(im, truth, g, "img");
  ASSERT_EQ(out.names, (std::vector<std::string>{"U", "inside"}));
  // Centroid of the corrected blob around a ball near the plate centre (plate (0, 0) is ball 38).
  const auto& U = out.channel("U");
  double sw = 0, sx = 0, sy = 0;
  for (int r = 0; r < g.rows; ++r)
    for (int c = 0; c < g.cols; ++c) {
      const double x = g.r0_mm + (c + 0.5) * g.pitch_mm, y = g.s0_mm + (r + 0.5) * g.pitch_mm;
      if (std::hypot(x, y) > 6.0) continue;
      const double w = U[r * g.cols + c];
      sw += w, sx += w * x, sy += w * y;
    }
  ASSERT_GT(sw, 0);
  EXPECT_NEAR(sx / sw, 0.0, 0.05);
  EXPECT_NEAR(sy / sw, 0.0, 0.05);
}

// ------------------------------------------------------------------------------------------------------
// The CLI
// ------------------------------------------------------------------------------------------------------

json points_json(const calib::DistortionPoints& pts) {
  json j = {{"plate_mm", json::array()}, {"image_px", json::array()}, {"pixels", {640, 480}}};
  for (size_t i = 0; i < pts.plate_mm.size(); ++i) {
    j["plate_mm"].push_back({pts.plate_mm[i].x(), pts.plate_mm[i].y()});
    j["image_px"].push_back(pts.image_px[i] ? json{pts.image_px[i]->x(), pts.image_px[i]->y()}
                                            : json(nullptr));
  }
  return j;
}

TEST(CalibDistortionCli, FitsMapsForwardAndBackAndRejectsBadInput) {
  const auto dir = test::scratch_dir();
  auto pts = plate_points(truth_model());
  pts.image_px[5].reset();
  test::write_text(dir / "points.json", points_json(pts).dump());
  const auto fit = test::run_cli("-q calib distortion " + (dir / "points.json").string() + " --out " +
                                 (dir / "model.json").string());
  ASSERT_EQ(fit.exit_code, 0) << fit.output;
  const json model = json::parse(test::read_text(dir / "model.json"));
  EXPECT_EQ(model.at("model"), "radial1-homography");
  EXPECT_EQ(model.at("points_used"), 76);
  EXPECT_LT(model.at("rms_mm").get<double>(), 1e-6);
  EXPECT_EQ(model.at("H").at(2).at(2).get<double>(), 1.0);
  EXPECT_TRUE(model.at("residuals_mm").at(5).is_null());

  // forward: image_px -> plate_mm reproduces the plate; inverse: back to the pixels
  const auto fwd = test::run_cli("-q calib map " + (dir / "model.json").string() + " --points " +
                                 (dir / "points.json").string() + " --out " + (dir / "fwd.json").string());
  ASSERT_EQ(fwd.exit_code, 0) << fwd.output;
  const json f = json::parse(test::read_text(dir / "fwd.json"));
  for (size_t i = 0; i < pts.plate_mm.size(); ++i) {
    if (i == 5) {
      EXPECT_TRUE(f.at("plate_mm").at(i).is_null());
      continue;
    }
    EXPECT_NEAR(f.at("plate_mm").at(i).at(0).get<double>(), pts.plate_mm[i].x(), 1e-6);
    EXPECT_NEAR(f.at("plate_mm").at(i).at(1).get<double>(), pts.plate_mm[i].y(), 1e-6);
  }
  json plate_only = {{"plate_mm", points_json(pts)["plate_mm"]}};
  test::write_text(dir / "plate.json", plate_only.dump());
  const auto inv = test::run_cli("-q calib map " + (dir / "model.json").string() + " --inverse --points " +
                                 (dir / "plate.json").string() + " --out " + (dir / "inv.json").string());
  ASSERT_EQ(inv.exit_code, 0) << inv.output;
  const json b = json::parse(test::read_text(dir / "inv.json"));
  EXPECT_NEAR(b.at("image_px").at(0).at(0).get<double>(), plate_points(truth_model()).image_px[0]->x(), 1e-5);

  // --inverse beyond the fold radius: the point is named, exit 1, no output
  json barrel = strict_json::distortion_to_json(truth_model());
  barrel["kappa"] = -1e-5;  // fold radius 183 px
  test::write_text(dir / "barrel.json", barrel.dump());
  test::write_text(dir / "far.json", json{{"plate_mm", {{0, 0}, {5000, 0}}}}.dump());
  const auto far = test::run_cli("-q calib map " + (dir / "barrel.json").string() + " --inverse --points " +
                                 (dir / "far.json").string() + " --out " + (dir / "far_out.json").string());
  EXPECT_EQ(far.exit_code, 1);
  EXPECT_NE(far.output.find("plate_mm[1]"), std::string::npos) << far.output;
  EXPECT_NE(far.output.find("invertible"), std::string::npos) << far.output;
  EXPECT_FALSE(std::filesystem::exists(dir / "far_out.json"));

  // bad POINTS.json: too few points, malformed JSON, NaN-like strings; each one line, exit 1, no model
  test::write_text(dir / "few.json",
                   json{{"plate_mm", {{0, 0}, {1, 1}}}, {"image_px", {{0, 0}, {1, 1}}}}.dump());
  test::write_text(dir / "broken.json", "{\"plate_mm\": [");
  test::write_text(dir / "str.json", json{{"plate_mm", {{0, "NaN"}}}, {"image_px", {{0, 0}}}}.dump());
  for (const char* bad : {"few.json", "broken.json", "str.json"}) {
    const auto r = test::run_cli("-q calib distortion " + (dir / bad).string() + " --out " +
                                 (dir / "bad_model.json").string());
    EXPECT_EQ(r.exit_code, 1) << bad << ": " << r.output;
    EXPECT_NE(r.output.find(bad), std::string::npos) << r.output;
    EXPECT_EQ(std::count(r.output.begin(), r.output.end(), '\n'), 1) << r.output;
    EXPECT_FALSE(std::filesystem::exists(dir / "bad_model.json"));
  }
}

TEST(CalibDistortionCli, CorrectsAnImageByRemapping) {
  const auto dir = test::scratch_dir();
  Image im(640, 480);
  auto& ch = im.add_channel("U");
  for (int r = 0; r < 480; ++r)
    for (int c = 0; c < 640; ++c) ch[r * 640 + c] = 1.0;
  write_exr(dir / "in.exr", {{"ap", im, {}}});
  test::write_text(dir / "model.json", strict_json::distortion_to_json(truth_model()).dump());
  const auto r =
      test::run_cli("-q calib map " + (dir / "model.json").string() + " --image " +
                    (dir / "in.exr").string() + " --pitch-mm 1 --out " + (dir / "out.exr").string());
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const auto parts = read_exr(dir / "out.exr");
  ASSERT_EQ(parts.size(), 1u);
  const Image& out = parts[0].image;
  const auto& U = out.channel("U");
  const auto& inside = out.channel("inside");
  size_t in_count = 0;
  for (size_t p = 0; p < U.size(); ++p)
    if (inside[p] > 0) {
      ++in_count;
      EXPECT_NEAR(U[p], 1.0, 1e-6);
    }
  // The plate region seen: about 320 x 240 mm at 1 mm.
  EXPECT_GT(in_count, 0.8 * 320 * 240);
  EXPECT_LT(out.width, 400);
}

}  // namespace
}  // namespace drrlab
