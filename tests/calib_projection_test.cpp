// Tests of calib/projection.h: 3D<->2D pinhole calibration (seed eq. 6.11-6.15), the relative pose of
// two imagers, the film/digitizer model (eq. 6.36-6.41) and `drrlab calib projection` end to end.
// Analytic truths first (projection against the renderer's pixel centres, the Jacobian against finite
// differences, noiseless recovery), then noise, OpenCV, the stiff and bad-input cases, the CLI.
#include <gtest/gtest.h>

#include <cmath>
#include <nlohmann/json.hpp>

#include "calib/projection.h"
#include "core/error.h"
#include "core/gradient_check.h"
#include "core/image.h"
#include "test_util.h"

namespace drrlab {
namespace {

namespace fs = std::filesystem;
using calib::PinholeImager;
using calib::ProjectionTarget;
using nlohmann::json;
using Vec2 = Eigen::Vector2d;

calib::ProjectionOptions fast_options() {
  calib::ProjectionOptions o;
  o.opencv_check = false;
  return o;
}

double rotation_deg(const Mat3& R) { return Eigen::AngleAxisd(R).angle() * 180.0 / kPi; }

// --- The model -----------------------------------------------------------------------------------------

// Eq. 6.11-6.12 against the renderer's own geometry: a point on the ray source -> pixel centre (c, r)
// projects to (c du, r dv).
TEST(PinholeModel, ProjectionMatchesRenderedPixelCentres) {
  for (const PinholeImager& p : calib::synthetic_imagers()) {
    const Imager im = p.to_imager(p.name);
    for (const auto& [c, r] :
         std::vector<std::pair<double, double>>{{0, 0}, {439, 0}, {17.25, 301.5}, {219.5, 219.5}}) {
      const Vec3 pc = im.pixel_center_w(c, r);
      for (double t : {0.3, 0.7, 1.0}) {
        const Vec2 m = p.project_w(im.source_w_mm + t * (pc - im.source_w_mm), "test");
        EXPECT_NEAR(m.x(), c * p.du_mm, 1e-9);
        EXPECT_NEAR(m.y(), r * p.dv_mm, 1e-9);
      }
    }
  }
}

TEST(PinholeModel, FlatPanelRoundTrip) {
  for (const PinholeImager& p : calib::synthetic_imagers()) {
    const PinholeImager q = calib::pinhole_from_imager(p.to_imager("t"), "t");
    EXPECT_NEAR(q.f_mm, p.f_mm, 1e-9);
    EXPECT_NEAR(q.r0_mm, p.r0_mm, 1e-9);
    EXPECT_NEAR(q.s0_mm, p.s0_mm, 1e-9);
    EXPECT_LT((q.T_w_s.matrix() - p.T_w_s.matrix()).cwiseAbs().maxCoeff(), 1e-9);
  }
}

// A point behind the source has no image (stiff case: a fiducial behind the source).
TEST(PinholeModel, BehindSourceIsAnError) {
  const PinholeImager p = calib::synthetic_imagers()[0];
  const Vec3 behind = p.T_w_s * Vec3(0, 0, -10);
  test::expect_error([&] { p.project_w(behind, "fid"); }, {"fid", "behind the source"});
}

// The analytic Jacobian of step 3 against Richardson differences, at a rotation far from 0 (the left
// Jacobian's closed form) and at 1e-8 rad (its series branch).
TEST(PinholeModel, ResidualJacobianMatchesFiniteDifferences) {
  const auto q = calib::target58_fiducials_mm();
  const PinholeImager truth = calib::synthetic_imagers()[0];
  std::vector<Vec2> m;
  for (const Vec3& p : q) m.push_back(truth.project_w(p, "t"));
  const Mat3 R0 = truth.T_w_s.inverse().linear();
  const Vec3 c_q(3, -2, 5);
  for (double angle : {0.3, 1e-8}) {
    const Vec3 w = angle * Vec3(0.6, -0.48, 0.64);
    const std::vector<double> x0 = {w.x(), w.y(), w.z(), 10, -20, 700, 1000, 200, 210};
    const size_t n = q.size();
    auto f = [&](const std::vector<double>& x) {
      std::vector<double> r(2 * n);
      EXPECT_TRUE(calib::projection_residuals(R0, c_q, q, m, x.data(), r.data(), nullptr));
      return r;
    };
    std::vector<double> r(2 * n), J(2 * n * 9);
    ASSERT_TRUE(calib::projection_residuals(R0, c_q, q, m, x0.data(), r.data(), J.data()));
    std::vector<std::vector<double>> analytic(9, std::vector<double>(2 * n));
    for (size_t k = 0; k < 9; ++k)
      for (size_t i = 0; i < 2 * n; ++i) analytic[k][i] = J[i * 9 + k];
    GradientCheckOptions o;
    o.label = "projection residuals, |w| = " + std::to_string(angle);
    o.names = {"wx", "wy", "wz", "tx", "ty", "tz", "f", "r0", "s0"};
    const auto report = check_gradient(f, x0, {1e-3, 1e-3, 1e-3, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1}, analytic, o);
    EXPECT_LT(report.worst().rel_rms, 1e-8) << report.to_string();
  }
}

// --- Noiseless recovery (the figure: <= 1e-4 mm and 1e-5 deg) ---------------------------------

void expect_recovered(const std::vector<Vec3>& fid, const calib::ProjectionCalibration& c,
                      const std::vector<PinholeImager>& truth) {
  ASSERT_EQ(c.imagers.size(), truth.size());
  for (size_t v = 0; v < truth.size(); ++v) {
    const auto e = calib::recovery_error(truth[v], c.imagers[v].imager, fid);
    EXPECT_LT(e.f_mm, 1e-4) << truth[v].name;
    EXPECT_LT(e.r0_mm, 1e-4);
    EXPECT_LT(e.s0_mm, 1e-4);
    EXPECT_LT(e.source_mm, 1e-4);
    EXPECT_LT(e.rotation_deg, 1e-5);
    EXPECT_LT(e.image_mm, 1e-6);
    EXPECT_LT(c.imagers[v].rms_mm, 1e-7);
  }
  ASSERT_TRUE(c.S0_T_S1);
  const Mat4 Tt = calib::relative_pose(truth[0].T_w_s, truth[1].T_w_s);
  EXPECT_LT((c.S0_T_S1->topRightCorner<3, 1>() - Tt.topRightCorner<3, 1>()).norm(), 1e-4);
  EXPECT_LT(rotation_deg(Mat3(Tt.topLeftCorner<3, 3>().transpose() * c.S0_T_S1->topLeftCorner<3, 3>())),
            1e-5);
}

TEST(ProjectionCalibration, NoiselessTarget58RecoversEveryParameter) {
  const auto fid = calib::target58_fiducials_mm();
  ASSERT_EQ(fid.size(), 58u);
  const auto truth = calib::synthetic_imagers();
  const ProjectionTarget t = calib::synthesize_target(fid, truth, 0.0, 1, "t");
  for (const auto& v : t.imagers)
    for (const auto& p : v.points_mm) EXPECT_TRUE(p.has_value());  // all 58 on both detectors
  const auto c = calib::calibrate_projection(t, fast_options(), "t");
  expect_recovered(fid, c, truth);
  for (const auto& f : c.imagers) {
    EXPECT_EQ(f.points_used, 58);
    EXPECT_EQ(f.nelder_mead.termination, "converged") << f.nelder_mead.detail;
    EXPECT_EQ(f.levenberg_marquardt.termination, "converged") << f.levenberg_marquardt.detail;
  }
}

// The film system's cube: two parallel planes of 9 balls are enough (not coplanar).
TEST(ProjectionCalibration, NoiselessCube18TwoPlanesRecoversEveryParameter) {
  const auto fid = calib::cube18_fiducials_mm();
  const auto truth = calib::synthetic_imagers();
  const auto c =
      calib::calibrate_projection(calib::synthesize_target(fid, truth, 0.0, 1, "t"), fast_options(), "t");
  expect_recovered(fid, c, truth);
}

// The seed's method alone (Nelder-Mead with the linear f, r0, s0, no joint refinement) reaches the
// optimum too, only less tightly.
TEST(ProjectionCalibration, NelderMeadAloneConverges) {
  const auto fid = calib::target58_fiducials_mm();
  const auto truth = calib::synthetic_imagers();
  auto o = fast_options();
  o.refine = false;
  const auto c = calib::calibrate_projection(calib::synthesize_target(fid, truth, 0.0, 1, "t"), o, "t");
  for (size_t v = 0; v < 2; ++v) {
    const auto e = calib::recovery_error(truth[v], c.imagers[v].imager, fid);
    EXPECT_LT(e.f_mm, 1e-3);
    EXPECT_LT(e.image_mm, 1e-5);
  }
}

// Stiff case: the target's frame 1e3 mm (and 1e4 mm) from its fiducials changes nothing (the pose is
// parameterised about the fiducials' centroid).
TEST(ProjectionCalibration, TargetFrameFarFromFiducials) {
  const auto truth0 = calib::synthetic_imagers();
  for (double d : {1e3, 1e4}) {
    const Vec3 shift(d, -0.7 * d, 0.4 * d);
    auto fid = calib::target58_fiducials_mm();
    for (Vec3& q : fid) q += shift;
    auto truth = truth0;
    for (auto& p : truth) p.T_w_s.pretranslate(shift);
    const auto c =
        calib::calibrate_projection(calib::synthesize_target(fid, truth, 0.0, 1, "t"), fast_options(), "t");
    expect_recovered(fid, c, truth);
  }
}

// Unseen fiducials (null) are left out; a narrow detector that sees only part of the target.
TEST(ProjectionCalibration, UnseenFiducials) {
  const auto fid = calib::target58_fiducials_mm();
  auto truth = calib::synthetic_imagers();
  for (auto& p : truth) p.cols = 300;  // columns 300..439 cut off
  const ProjectionTarget t = calib::synthesize_target(fid, truth, 0.0, 1, "t");
  size_t unseen = 0;
  for (const auto& p : t.imagers[0].points_mm) unseen += !p.has_value();
  EXPECT_GT(unseen, 5u);
  const auto c = calib::calibrate_projection(t, fast_options(), "t");
  EXPECT_EQ(c.imagers[0].points_used, static_cast<int>(58 - unseen));
  EXPECT_FALSE(c.imagers[0].residuals_mm[0].has_value() != t.imagers[0].points_mm[0].has_value());
  expect_recovered(fid, c, truth);
}

// --- Noise ------------------------------------------------------------------------------------------

// 0.1 mm per coordinate: the residual RMS is sigma sqrt(2 (2n - 9) / 2n) (~0.136 mm for 58 points), the
// estimates lie within a few of their own standard deviations of the truth, and those are small.
TEST(ProjectionCalibration, NoiseOfOneTenthMillimetre) {
  const auto fid = calib::target58_fiducials_mm();
  const auto truth = calib::synthetic_imagers();
  const double sigma = 0.1, n = 58;
  const double expected = sigma * std::sqrt(2 * (2 * n - 9) / (2 * n));
  double worst_z = 0;
  for (uint64_t seed = 1; seed <= 5; ++seed) {
    const auto c = calib::calibrate_projection(calib::synthesize_target(fid, truth, sigma, seed, "t"),
                                               fast_options(), "t");
    for (size_t v = 0; v < 2; ++v) {
      const auto& f = c.imagers[v];
      EXPECT_NEAR(f.rms_mm, expected, 0.25 * expected);
      const auto e = calib::recovery_error(truth[v], f.imager, fid);
      worst_z = std::max({worst_z, e.f_mm / f.sigma_f_mm, e.r0_mm / f.sigma_r0_mm, e.s0_mm / f.sigma_s0_mm});
      EXPECT_LT(f.sigma_f_mm, 2.0);
      EXPECT_LT(e.image_mm, 0.4);  // the projection itself is far better determined than f
    }
  }
  EXPECT_LT(worst_z, 4.5);
}

// --- OpenCV -----------------------------------------------------------------------------------------

TEST(ProjectionCalibration, OpenCvAgrees) {
  const auto fid = calib::target58_fiducials_mm();
  const auto truth = calib::synthetic_imagers();
  for (double sigma : {0.0, 0.1}) {
    const auto c = calib::calibrate_projection(calib::synthesize_target(fid, truth, sigma, 3, "t"), {}, "t");
    for (const auto& f : c.imagers) {
      ASSERT_TRUE(f.opencv.done) << f.opencv.skipped;
      // solvePnP with our intrinsics finds our pose (double precision throughout).
      EXPECT_LT(f.opencv.pnp_rotation_deg, 1e-6) << sigma;
      EXPECT_LT(f.opencv.pnp_source_mm, 1e-4) << sigma;
      EXPECT_NEAR(f.opencv.pnp_rms_mm, f.rms_mm, 1e-6 + 1e-6 * f.rms_mm);
      // calibrateCamera (float points, its own LM from the DLT's intrinsics) finds our minimum.
      EXPECT_LT(std::abs(f.opencv.cc_df_mm), 0.02 + 0.02 * f.sigma_f_mm) << sigma;
      EXPECT_LT(std::abs(f.opencv.cc_dr0_mm), 0.02 + 0.02 * f.sigma_r0_mm);
      EXPECT_LT(std::abs(f.opencv.cc_ds0_mm), 0.02 + 0.02 * f.sigma_s0_mm);
      EXPECT_GE(f.opencv.cc_rms_mm, f.rms_mm - 1e-4);  // ours is the least-squares optimum
    }
  }
}

// --- Bad input (each a one-line error naming the place) -----------------------------------------------

calib::ProjectionView view_of(const PinholeImager& p, const std::vector<Vec3>& fid) {
  return calib::synthesize_target(fid, {p}, 0.0, 1, "t").imagers[0];
}

TEST(ProjectionBadInput, TooFewPoints) {
  auto fid = calib::target58_fiducials_mm();
  fid.resize(5);
  const auto v = view_of(calib::synthetic_imagers()[0], fid);
  test::expect_error([&] { calib::calibrate_imager(fid, v, fast_options(), "T.json: imagers[0]"); },
                     {"T.json: imagers[0]", "5 fiducials seen", "at least 6"});
}

TEST(ProjectionBadInput, CoplanarPlate) {
  std::vector<Vec3> plate;
  for (int i = 0; i < 7; ++i)
    for (int j = 0; j < 7; ++j) plate.emplace_back(30.0 * i - 90, 30.0 * j - 90, 0);
  const auto v = view_of(calib::synthetic_imagers()[0], plate);
  test::expect_error([&] { calib::calibrate_imager(plate, v, fast_options(), "plate"); },
                     {"plate", "coplanar", "not identifiable"});
  // A measured plate is not exactly flat: 0.2 mm out of plane on 180 mm is still refused.
  for (size_t i = 0; i < plate.size(); ++i) plate[i].z() = 0.2 * std::sin(1.7 * i);
  const auto v2 = view_of(calib::synthetic_imagers()[0], plate);
  test::expect_error([&] { calib::calibrate_imager(plate, v2, fast_options(), "plate"); }, {"coplanar"});
}

TEST(ProjectionBadInput, Collinear) {
  std::vector<Vec3> line;
  for (int i = 0; i < 10; ++i) line.emplace_back(10.0 * i, 5.0 * i, -3.0 * i);
  const auto v = view_of(calib::synthetic_imagers()[0], line);
  test::expect_error([&] { calib::calibrate_imager(line, v, fast_options(), "line"); },
                     {"line", "collinear"});
}

TEST(ProjectionBadInput, NaNAndMismatchedCounts) {
  auto fid = calib::target58_fiducials_mm();
  auto v = view_of(calib::synthetic_imagers()[0], fid);
  auto bad = v;
  bad.points_mm[7] = Vec2(std::nan(""), 3);
  test::expect_error([&] { calib::calibrate_imager(fid, bad, fast_options(), "w"); },
                     {"w", "points_mm[7]", "not finite"});
  auto badf = fid;
  badf[3].y() = std::numeric_limits<double>::infinity();
  test::expect_error([&] { calib::calibrate_imager(badf, v, fast_options(), "w"); },
                     {"fiducials_mm[3]", "not finite"});
  v.points_mm.pop_back();
  test::expect_error([&] { calib::calibrate_imager(fid, v, fast_options(), "w"); },
                     {"57 points for 58", "mismatched"});
}

// Stiff case: one fiducial behind the source (its image measured where the pinhole would put it).
TEST(ProjectionBadInput, FiducialBehindSource) {
  const PinholeImager p = calib::synthetic_imagers()[0];
  auto fid = calib::target58_fiducials_mm();
  auto v = view_of(p, fid);
  const Vec3 behind_s(40, -30, -200);  // 200 mm behind the source
  fid[11] = p.T_w_s * behind_s;
  v.points_mm[11] =
      Vec2(p.r0_mm + p.f_mm * behind_s.x() / behind_s.z(), p.s0_mm + p.f_mm * behind_s.y() / behind_s.z());
  test::expect_error([&] { calib::calibrate_imager(fid, v, fast_options(), "w"); },
                     {"fiducials_mm[11]", "behind the source"});
}

// A mirrored image ((r, s) left-handed) is no pinhole imager.
TEST(ProjectionBadInput, MirroredImage) {
  const auto fid = calib::target58_fiducials_mm();
  auto v = view_of(calib::synthetic_imagers()[0], fid);
  for (auto& p : v.points_mm) p->x() = 440 - p->x();
  test::expect_error([&] { calib::calibrate_imager(fid, v, fast_options(), "w"); }, {"mirrored"});
}

TEST(ProjectionBadInput, StrictTargetJson) {
  const json good = calib::target_to_json(
      calib::synthesize_target(calib::cube18_fiducials_mm(), calib::synthetic_imagers(), 0, 1, "t"));
  EXPECT_EQ(calib::target_from_json(good, "T.json").imagers.size(), 2u);
  auto check = [&](const std::function<void(json&)>& edit, const std::vector<std::string>& needles) {
    json j = good;
    edit(j);
    test::expect_error([&] { calib::target_from_json(j, "T.json"); }, needles);
  };
  check([](json& j) { j["imagers"][1]["points_mm"].erase(0); },
        {"T.json", "imagers[1].points_mm", "17 points for 18"});
  check([](json& j) { j["imagers"][0]["points_mm"][2] = {1, "x"}; }, {"imagers[0].points_mm[2]"});
  check([](json& j) { j["fiducials_mm"][4] = {1, 2}; }, {"fiducials_mm[4]"});
  check(
      [](json& j) {
        j["imagers"][0]["detector"]["spacing"] = {1, 0};
      },
      {"imagers[0].detector.spacing", "> 0"});
  check([](json& j) { j["imagers"][0]["detector"]["pixels"] = {0, 10}; }, {"imagers[0].detector.pixels[0]"});
  check([](json& j) { j["imagers"][1]["name"] = "a"; }, {"imagers[1].name", "duplicate"});
  check([](json& j) { j["imagers"][0]["colour"] = 1; }, {"imagers[0]", "colour"});
  check([](json& j) { j["imagers"][0]["points_px"] = j["imagers"][0]["points_mm"]; }, {"exactly one of"});
  check([](json& j) { j.erase("fiducials_mm"); }, {"fiducials_mm", "missing"});
  check([](json& j) { j["imagers"] = json::array(); }, {"imagers", "non-empty"});
}

// --- Film/digitizer (eq. 6.36-6.41) -------------------------------------------------------------------

TEST(FilmDigitizer, PixelFilmRoundTripAndClosedForm) {
  calib::Digitizer d;
  d.theta_deg = 90;
  d.offset_mm = Vec2(300, -20);
  d.pitch_u_mm = 0.5, d.pitch_v_mm = 0.25;
  // theta = 90 deg: (r, s) -> (-s, r), then the offset, then the pitch.
  const Vec2 px = calib::digitizer_px_from_film_mm(d, Vec2(10, 40));
  EXPECT_NEAR(px.x(), (-40 + 300) / 0.5, 1e-12);
  EXPECT_NEAR(px.y(), (10 - 20) / 0.25, 1e-12);
  d.theta_deg = -3.7;
  for (const Vec2& f : {Vec2(0, 0), Vec2(123.4, -56.7), Vec2(350, 430)}) {
    const Vec2 back = calib::digitizer_film_mm_from_px(d, calib::digitizer_px_from_film_mm(d, f));
    EXPECT_LT((back - f).norm(), 1e-12);
  }
}

// Eq. 6.38-6.40: film projection followed by the scanner equals the composed pinhole imager, and
// calibrating from the scan's pixels (eq. 6.41, "points_px") recovers it.
TEST(FilmDigitizer, CompositionIsOnePinholeImagerAndCalibrates) {
  const PinholeImager film = calib::synthetic_imagers()[1];
  calib::Digitizer d;
  d.theta_deg = 4.5;
  d.offset_mm = Vec2(12.5, -8.25);  // 72 dpi by default
  const PinholeImager scan = calib::compose_film_digitizer(film, d, 1300, 1300, "t");
  const auto fid = calib::target58_fiducials_mm();
  for (const Vec3& q : fid) {
    const Vec2 want = calib::digitizer_px_from_film_mm(d, film.project_w(q, "t"));
    EXPECT_LT((scan.project_px(q, "t") - want).norm(), 1e-9);
  }
  // The film-frame calibration file in pixels, through the JSON reader.
  json j = calib::target_to_json(calib::synthesize_target(fid, {scan}, 0.0, 1, "t"));
  json& im = j["imagers"][0];
  json px = json::array();
  for (const auto& p : im["points_mm"])
    px.push_back({p[0].get<double>() / d.pitch_u_mm, p[1].get<double>() / d.pitch_v_mm});
  im.erase("points_mm");
  im["points_px"] = px;
  const auto c =
      calib::calibrate_projection(calib::target_from_json(j, "film.json"), fast_options(), "film.json");
  const auto e = calib::recovery_error(scan, c.imagers[0].imager, fid);
  EXPECT_LT(e.f_mm, 1e-4);
  EXPECT_LT(e.source_mm, 1e-4);
  EXPECT_LT(e.rotation_deg, 1e-5);
  EXPECT_LT(std::abs(c.imagers[0].imager.r0_mm - scan.r0_mm), 1e-4);
}

// --- The CLI, end to end --------------------------------------------------------------------------------

// calib projection-synth -> calib projection -> IMAGERS.json pasted into a scene with a small sphere at a
// fiducial -> drrlab drr (analytic) -> the sphere's image lands where the fiducial was measured.
// A 4 mm ball made of 8 concentric balls (1/8 of the density each): its shadow's profile is smoother
// than one ball's sqrt edge, so that its centroid sampled at 1 mm pixels is good to ~0.015 px (one ball:
// ~0.04 px, whatever its radius; a bigger ball adds the perspective shift of its shadow's centre).
json balls(const json& q, double rad) {
  json b = json::array();
  for (int k = 1; k <= 8; ++k)
    b.push_back({{"center", q}, {"semi_axes", {rad * k / 8, rad * k / 8, rad * k / 8}}, {"density", 0.01}});
  return b;
}
TEST(ProjectionCli, EndToEndRenderLandsOnMeasuredPoint) {
  const fs::path dir = test::scratch_dir();
  const fs::path target = dir / "target.json", imagers = dir / "imagers.json";
  auto r = test::run_cli("-q calib projection-synth --target target58 --noise-mm 0 --out " + target.string() +
                         " --truth " + (dir / "truth.json").string());
  ASSERT_EQ(r.exit_code, 0) << r.output;
  r = test::run_cli("-q calib projection " + target.string() + " --out " + imagers.string());
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const json out = json::parse(test::read_text(imagers));
  ASSERT_EQ(out["imagers"].size(), 2u);
  EXPECT_LT(out["rms_mm"]["a"].get<double>(), 1e-6);
  EXPECT_TRUE(out["S0_T_S1"].is_array());
  EXPECT_TRUE(out["report"]["b"]["opencv"]["done"].get<bool>());
  const json tj = json::parse(test::read_text(target));
  // The calibrated imagers, read back as the synthesizer's --imagers, reproduce the measured points.
  r = test::run_cli("-q calib projection-synth --imagers " + imagers.string() + " --out " +
                    (dir / "again.json").string());
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const json again = json::parse(test::read_text(dir / "again.json"));
  for (size_t v = 0; v < 2; ++v)
    for (size_t i = 0; i < 58; ++i)
      for (size_t k = 0; k < 2; ++k)
        EXPECT_NEAR(again["imagers"][v]["points_mm"][i][k].get<double>(),
                    tj["imagers"][v]["points_mm"][i][k].get<double>(), 1e-7);

  for (int k : {0, 41}) {
    const json q = tj["fiducials_mm"][k];
    json scene = {{"scene", "drrlab-1"},
                  {"volume", {{"phantom", {{"ellipsoids", balls(q, 4.0)}}}}},
                  {"imagers", out["imagers"]},  // pasted as written
                  {"poses", json::array({{{"parameterization", "euler"}, {"values", {0, 0, 0, 0, 0, 0}}}})},
                  {"render", {{"method", "analytic"}}},
                  {"output", {{"path", "ball.exr"}}}};
    const fs::path scene_path = dir / ("scene" + std::to_string(k) + ".json");
    test::write_text(scene_path, scene.dump(2));
    r = test::run_cli("-q drr " + scene_path.string());
    ASSERT_EQ(r.exit_code, 0) << r.output;
    const auto parts = read_exr(dir / "ball.exr");
    ASSERT_EQ(parts.size(), 2u);
    for (size_t v = 0; v < 2; ++v) {
      const Image& im = parts[v].image;
      const auto& U = im.channel("U");
      double sw = 0, sc = 0, sr = 0;
      for (int row = 0; row < im.height; ++row)
        for (int col = 0; col < im.width; ++col) {
          const double u = U[static_cast<size_t>(row) * im.width + col];
          sw += u, sc += u * col, sr += u * row;
        }
      ASSERT_GT(sw, 0) << "the ball is not in view " << v;
      const json m = tj["imagers"][v]["points_mm"][k];
      const double spacing = tj["imagers"][v]["detector"]["spacing"][0];
      // The U-weighted centroid of the ball's shadow against the measured point (measured: < 0.016 px).
      EXPECT_NEAR(sc / sw, m[0].get<double>() / spacing, 0.03) << parts[v].name << " fiducial " << k;
      EXPECT_NEAR(sr / sw, m[1].get<double>() / spacing, 0.03) << parts[v].name << " fiducial " << k;
    }
  }
}

TEST(ProjectionCli, BadInputOneLineExitOneNoOutput) {
  const fs::path dir = test::scratch_dir();
  const fs::path out = dir / "imagers.json";
  json good = calib::target_to_json(
      calib::synthesize_target(calib::target58_fiducials_mm(), calib::synthetic_imagers(), 0, 1, "t"));
  auto run = [&](const json& j, const std::vector<std::string>& needles) {
    const fs::path in = dir / "bad.json";
    test::write_text(in, j.dump());
    const auto r = test::run_cli("-q calib projection " + in.string() + " --out " + out.string());
    EXPECT_EQ(r.exit_code, 1) << r.output;
    EXPECT_EQ(std::count(r.output.begin(), r.output.end(), '\n'), 1) << r.output;
    for (const auto& n : needles) EXPECT_NE(r.output.find(n), std::string::npos) << n << " in " << r.output;
    EXPECT_FALSE(fs::exists(out));
  };
  json few = good;  // too few points: only 4 seen by imager b
  for (size_t i = 4; i < few["imagers"][1]["points_mm"].size(); ++i)
    few["imagers"][1]["points_mm"][i] = nullptr;
  run(few, {"bad.json: imagers[1]", "4 fiducials seen"});
  json plate = good;  // coplanar: every fiducial on z = 75 (images as measured, the geometry is what counts)
  for (auto& q : plate["fiducials_mm"]) q[2] = 75.0;
  run(plate, {"bad.json: imagers[0]", "coplanar"});
  json line = good;
  for (size_t i = 0; i < line["fiducials_mm"].size(); ++i)
    line["fiducials_mm"][i] = {1.0 * i, 2.0 * i, 3.0 * i};
  run(line, {"collinear"});
  json mismatch = good;
  mismatch["imagers"][0]["points_mm"].erase(3);
  run(mismatch, {"imagers[0].points_mm", "mismatched"});
  // NaN is not JSON: the reader refuses it, naming the file.
  const fs::path nan = dir / "nan.json";
  std::string text = good.dump();
  text.replace(text.find("[", text.find("points_mm") + 12), 1, "[NaN, ");
  test::write_text(nan, text);
  const auto r = test::run_cli("-q calib projection " + nan.string() + " --out " + out.string());
  EXPECT_EQ(r.exit_code, 1);
  EXPECT_NE(r.output.find("nan.json"), std::string::npos) << r.output;
  EXPECT_FALSE(fs::exists(out));
}

// The noise sweep writes its table and plot (two noise levels, one draw: seconds).
TEST(ProjectionCli, BenchWritesCsvAndPng) {
  const fs::path dir = test::scratch_dir();
  const auto r = test::run_cli("-q calib bench-projection --trials 1 --noise-mm 0 0.1 --out " + dir.string());
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const std::string csv = test::read_text(dir / "projection_noise.csv");
  EXPECT_EQ(std::count(csv.begin(), csv.end(), '\n'), 5);  // header + 2 targets x 2 levels
  EXPECT_NE(csv.find("target58,0.1,"), std::string::npos);
  EXPECT_GT(fs::file_size(dir / "projection_noise.png"), 1000u);
}

// calib digitize composes a film imager with the scanner (eq. 6.40) as the library does.
TEST(ProjectionCli, Digitize) {
  const fs::path dir = test::scratch_dir();
  const auto truth = calib::synthetic_imagers();
  json film = {{"imagers", json::array({calib::pinhole_to_json(truth[0])})}};
  test::write_text(dir / "film.json", film.dump());
  const auto r =
      test::run_cli("-q calib digitize " + (dir / "film.json").string() +
                    " --theta-deg 4.5 --offset-mm 12.5 -8.25 --pitch-mm 0.35 0.35 --pixels 1300 1300 --out " +
                    (dir / "scan.json").string());
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const json scan = json::parse(test::read_text(dir / "scan.json"));
  calib::Digitizer d;
  d.theta_deg = 4.5, d.offset_mm = Vec2(12.5, -8.25), d.pitch_u_mm = d.pitch_v_mm = 0.35;
  const PinholeImager want = calib::compose_film_digitizer(truth[0], d, 1300, 1300, "t");
  EXPECT_NEAR(scan["imagers"][0]["pinhole"]["r0"].get<double>(), want.r0_mm, 1e-9);
  EXPECT_NEAR(scan["imagers"][0]["pinhole"]["s0"].get<double>(), want.s0_mm, 1e-9);
  EXPECT_NEAR(scan["imagers"][0]["T_w_s"][0][1].get<double>(), want.T_w_s.matrix()(0, 1), 1e-12);
}

}  // namespace
}  // namespace drrlab
