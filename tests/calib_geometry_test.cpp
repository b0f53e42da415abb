// Tests of the calibration estimators (calib/geometry.h) on analytic truths, with the stiff cases of
// ../shared/stiff-cases.md "Calibration": the Hartley-normalised DLT invariant to a 1e4 px translation
// of both point sets, and with h22 = 0; radial distortion with kappa < 0 invertible only inside its
// radius (Newton against the closed-form cubic inside, failure outside); Horn's absolute orientation
// with det R = +1 for coplanar points, 180 deg rotations and points 1e3 mm from the origin; pivot
// calibration refusing identical poses.
#include <gtest/gtest.h>

#include <cmath>
#include <random>

#include "calib/geometry.h"
#include "core/error.h"
#include "tests/test_util.h"

namespace drrlab::calib {
namespace {

std::vector<Vec2> grid(int n, double step, const Vec2& origin = Vec2::Zero()) {
  std::vector<Vec2> p;
  for (int i = 0; i < n; ++i)
    for (int j = 0; j < n; ++j) p.push_back(origin + Vec2(i * step, j * step));
  return p;
}

std::vector<Vec2> mapped(const Mat3& H, const std::vector<Vec2>& p) {
  std::vector<Vec2> out;
  for (const Vec2& q : p) out.push_back(apply_homography(H, q));
  return out;
}

TEST(Homography, RecoversAKnownProjectiveMapExactly) {
  Mat3 H;
  H << 0.9, 0.05, 12.0, -0.03, 1.1, -7.0, 1e-4, -2e-4, 1.0;
  const auto from = grid(7, 50.0);
  const HomographyFit fit = fit_homography(from, mapped(H, from), "plate");
  EXPECT_LT((homography_h22_one(fit.H, "plate") - H).norm(), 1e-10);
  EXPECT_LT(fit.rms, 1e-9);
  EXPECT_NEAR(fit.H.norm(), 1.0, 1e-14);
}

TEST(Homography, StiffTranslatingBothPointSetsBy1e4PxChangesNothing) {
  // Hartley normalisation: the same map between point sets moved by 1e4 px keeps its reprojection error.
  std::mt19937_64 rng(1);
  std::normal_distribution<double> noise(0.0, 0.1);
  Mat3 H;
  H << 1.02, 0.01, 3.0, -0.02, 0.98, 5.0, 2e-5, 1e-5, 1.0;
  const auto from = grid(9, 40.0);
  auto to = mapped(H, from);
  for (Vec2& q : to) q += Vec2(noise(rng), noise(rng));
  const double base = fit_homography(from, to, "plate").rms;
  const Vec2 shift(1e4, 1e4);
  std::vector<Vec2> from2, to2;
  for (size_t i = 0; i < from.size(); ++i) from2.push_back(from[i] + shift), to2.push_back(to[i] + shift);
  const double moved = fit_homography(from2, to2, "plate").rms;
  EXPECT_NEAR(moved, base, 1e-9 * base) << base << " vs " << moved;
  EXPECT_GT(base, 0.05);  // the noise is there
}

TEST(Homography, StiffH22ZeroIsRepresentedAndRefusedOnlyInTheH22OneForm) {
  // A map whose h22 is 0: normalising by h22 = 1 would divide by zero; the norm-normalised H fits.
  Mat3 H;
  H << 1.0, 0.2, 5.0, 0.1, 1.0, 3.0, 1e-3, 2e-3, 0.0;
  const auto from = grid(6, 30.0, Vec2(10, 10));
  const HomographyFit fit = fit_homography(from, mapped(H, from), "plate");
  EXPECT_LT(fit.rms, 1e-8);
  EXPECT_LT(std::abs(fit.H(2, 2)), 1e-10);
  test::expect_error([&] { homography_h22_one(fit.H, "model.json: H"); }, {"model.json: H", "h22"});
}

TEST(Homography, BadInputIsOneLine) {
  const auto from = grid(3, 10.0);
  test::expect_error(
      [&] {
        fit_homography({from[0], from[1], from[2]}, {from[0], from[1], from[2]}, "p.json");
      },
      {"p.json", "at least 4"});
  test::expect_error([&] { fit_homography(from, {from[0]}, "p.json"); }, {"p.json", "mismatched"});
  std::vector<Vec2> line;
  for (int i = 0; i < 8; ++i) line.push_back(Vec2(i, 2.0 * i));
  test::expect_error([&] { fit_homography(line, line, "p.json"); }, {"p.json", "collinear"});
  auto bad = from;
  bad[4].x() = std::nan("");
  test::expect_error([&] { fit_homography(bad, from, "p.json"); }, {"p.json", "from[4]", "not finite"});
}

TEST(Radial1, InverseMatchesTheClosedFormInsideAndFailsOutsideTheRadius) {
  const Vec2 c(256.3, 240.7);
  for (double kappa : {-2e-6, -1e-7, 3e-7, 1e-5}) {
    const double r_max = radial1_max_radius(kappa);
    for (double r : {0.0, 1.0, 50.0, 200.0, 400.0}) {
      for (double angle : {0.0, 1.0, 2.5}) {
        const Vec2 u = c + r * Vec2(std::cos(angle), std::sin(angle));
        const Vec2 ud = radial1_distort(u, c, kappa);
        if ((ud - c).norm() > r_max) continue;
        if (kappa < 0 && r > 1.0 / std::sqrt(-3.0 * kappa)) continue;  // the other branch: not the inverse
        const Vec2 back = radial1_undistort(ud, c, kappa, "model");
        EXPECT_LT((back - u).norm(), 1e-9 * std::max(1.0, r)) << kappa << " " << r;
      }
    }
  }
  // kappa < 0: beyond (2/3) / sqrt(-3 kappa) there is no inverse.
  const double kappa = -2e-6;
  const double r_max = radial1_max_radius(kappa);
  EXPECT_NEAR(r_max, (2.0 / 3.0) / std::sqrt(6e-6), 1e-9);
  const Vec2 inside = c + Vec2(0.999 * r_max, 0), outside = c + Vec2(1.001 * r_max, 0);
  const Vec2 u = radial1_undistort(inside, c, kappa, "model");
  EXPECT_LT((radial1_distort(u, c, kappa) - inside).norm(), 1e-8);
  test::expect_error([&] { radial1_undistort(outside, c, kappa, "points.json: image_px[3]"); },
                     {"points.json: image_px[3]", "invertible"});
}

Mat3 rot(const Vec3& axis, double deg) {
  return Eigen::AngleAxisd(deg * M_PI / 180, axis.normalized()).matrix();
}

TEST(AbsoluteOrientation, StiffCoplanarFarAnd180DegreeCasesGiveProperRotations) {
  std::mt19937_64 rng(3);
  std::uniform_real_distribution<double> u(-50, 50);
  struct Case {
    std::string name;
    Mat3 R;
    Vec3 offset;
    bool coplanar;
  };
  const std::vector<Case> cases = {
      {"general", rot(Vec3(1, 2, 3), 37), Vec3(10, -20, 5), false},
      {"coplanar", rot(Vec3(0, 1, 1), -63), Vec3(1, 2, 3), true},
      {"180 deg about x", rot(Vec3(1, 0, 0), 180), Vec3::Zero(), false},
      {"180 deg about (1,1,0)", rot(Vec3(1, 1, 0), 180), Vec3(5, 5, 5), true},
      {"1e3 mm from the origin", rot(Vec3(-1, 0.5, 2), 12), Vec3(1000, -1000, 1000), false},
  };
  for (const Case& k : cases) {
    std::vector<Vec3> a, b;
    for (int i = 0; i < 12; ++i) {
      Vec3 p(u(rng), u(rng), k.coplanar ? 0.0 : u(rng));
      if (k.name == "1e3 mm from the origin") p += Vec3(1000, 1000, 1000);
      a.push_back(p);
      b.push_back(k.R * p + k.offset);
    }
    const RigidFit fit = absolute_orientation(a, b, k.name);
    EXPECT_NEAR(fit.R.determinant(), 1.0, 1e-12) << k.name;
    EXPECT_LT((fit.R - k.R).norm(), 1e-10) << k.name;
    EXPECT_LT((fit.t - k.offset).norm(), 1e-8) << k.name;
    EXPECT_LT(fit.rms_mm, 1e-9) << k.name;
  }
  // A reflection of coplanar points fits exactly as a reflection; Horn returns the best rotation instead.
  std::vector<Vec3> a, b;
  for (int i = 0; i < 8; ++i) {
    a.push_back(Vec3(u(rng), u(rng), u(rng)));
    b.push_back(Vec3(a.back().x(), a.back().y(), -a.back().z()));
  }
  EXPECT_NEAR(absolute_orientation(a, b, "mirror").R.determinant(), 1.0, 1e-12);
}

TEST(AbsoluteOrientation, BadInputIsOneLine) {
  const std::vector<Vec3> line = {Vec3(0, 0, 0), Vec3(1, 1, 1), Vec3(2, 2, 2), Vec3(5, 5, 5)};
  test::expect_error([&] { absolute_orientation(line, line, "fiducials"); }, {"fiducials", "collinear"});
  test::expect_error(
      [&] {
        absolute_orientation({line[0], line[1]}, {line[0], line[1]}, "fiducials");
      },
      {"fiducials", "at least 3"});
  test::expect_error([&] { absolute_orientation(line, {line[0]}, "fiducials"); },
                     {"fiducials", "mismatched"});
}

TEST(Pivot, RecoversTipAndPivotAndRefusesIdenticalPoses) {
  std::mt19937_64 rng(5);
  std::uniform_real_distribution<double> u(-1, 1);
  const Vec3 tip(3.0, -2.0, 150.0), pivot(100.0, 50.0, -20.0);
  std::vector<Mat3> R;
  std::vector<Vec3> t;
  for (int i = 0; i < 20; ++i) {
    R.push_back(rot(Vec3(u(rng), u(rng), u(rng)), 30 * u(rng)));
    t.push_back(pivot - R.back() * tip);
  }
  const PivotFit fit = pivot_calibration(R, t, "pivot.json");
  EXPECT_LT((fit.tip_mm - tip).norm(), 1e-9);
  EXPECT_LT((fit.pivot_mm - pivot).norm(), 1e-9);
  EXPECT_LT(fit.rms_mm, 1e-9);
  EXPECT_GT(fit.condition, 1.0);
  // Stiff: identical poses are an error, not a perfect fit; so are rotations about one axis only.
  const std::vector<Mat3> same(10, R[0]);
  const std::vector<Vec3> same_t(10, t[0]);
  test::expect_error([&] { pivot_calibration(same, same_t, "pivot.json"); }, {"pivot.json", "do not rotate"});
  std::vector<Mat3> one_axis;
  std::vector<Vec3> one_axis_t;
  for (int i = 0; i < 10; ++i) {
    one_axis.push_back(rot(Vec3(0, 0, 1), 10.0 * i));
    one_axis_t.push_back(pivot - one_axis.back() * tip);
  }
  test::expect_error([&] { pivot_calibration(one_axis, one_axis_t, "pivot.json"); },
                     {"pivot.json", "do not rotate"});
  test::expect_error(
      [&] {
        pivot_calibration({R[0], R[1]}, {t[0], t[1]}, "pivot.json");
      },
      {"pivot.json", "at least 3"});
}

}  // namespace
}  // namespace drrlab::calib
