// Tests of reference/analytic: the analytic renderer's U/L channels and its exact pose
// derivatives (closed form through the ellipsoid chord, seed eq. 3.40-3.48) against
// Richardson-extrapolated finite differences, closed forms on spheres and a thin rod, and the
// stiff cases of ../shared/stiff-cases.md ("Analytic phantoms", "Transgraph and poses").
#include "reference/analytic.h"

#include <gtest/gtest.h>
#include <tbb/global_control.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <string>
#include <vector>

#include "core/gradient_check.h"
#include "core/imaging_model.h"
#include "pipeline/pipeline.h"
#include "tests/test_util.h"

namespace drrlab {
namespace {

using Vec = Eigen::Vector3d;

// From tests/test_util.h: an Ellipsoid from centre, semi-axes, density, rotation; poses from
// their values and rotation centre; the AP imager (source 1 m before the origin, detector 0.5 m
// behind it: magnification 1.5).
using test::ap_imager;
using test::euler_pose;
using test::make;
using test::quaternion_pose;

// A few overlapping rotated ellipsoids (one negative density) around (5, -10, 15).
EllipsoidPhantom rotated_set() {
  return EllipsoidPhantom({make(Vec(5, -10, 15), Vec(45, 25, 35), 0.02, Vec(30, -20, 75)),
                           make(Vec(-15, 5, 0), Vec(20, 30, 15), -0.01, Vec(-50, 10, 5)),
                           make(Vec(20, 15, -10), Vec(12, 12, 30), 0.05, Vec(0, 80, -35))});
}

// One pixel whose ray runs exactly source -> pixel.
Imager single_ray(const Vec& source, const Vec& pixel) {
  Imager im;
  im.name = "ray";
  im.source_w_mm = source;
  im.center_w_mm = pixel;
  const Vec dir = (pixel - source).normalized();
  im.u_w = dir.unitOrthogonal();
  im.v_w = dir.cross(im.u_w);
  im.cols = im.rows = 1;
  return im;
}

RenderRequest with_derivatives() {
  RenderRequest req;
  req.derivatives = true;
  return req;
}

std::string channel(const Pose& pose, size_t n) { return "dU/d" + pose.parameter_names()[n]; }

std::string num(double v) {
  char buf[32];
  std::snprintf(buf, sizeof buf, "%.10g", v);
  return buf;
}

// ---------------------------------------------------------------------------------
// Finite differences (core/gradient_check.h)
// ---------------------------------------------------------------------------------

// Unit-frame impact distance of the CT segment a -> b for one ellipsoid, computed here
// independently of the phantom class.
double impact_distance(const Ellipsoid& e, const Vec& a, const Vec& b) {
  const Eigen::Matrix3d R = rotation_euler_deg(e.rotation_deg.x(), e.rotation_deg.y(), e.rotation_deg.z());
  const Eigen::Matrix3d M = e.semi_axes_mm.cwiseInverse().asDiagonal() * R.transpose();
  const Vec q0 = M * (a - e.center_mm), w = M * (b - a);
  return q0.cross(w).norm() / w.norm();
}

// Finite differences across a silhouette are meaningless: U has a square-root edge there
// (dU ~ 1/sqrt(1 - d^2) is unbounded, and a step of the FD stencil can cross the edge), so the
// check keeps only pixels whose ray stays at least `margin` away from d = 1 in the unit frame
// of every ellipsoid. With steps moving rays by ~1e-3 of the smallest semi-axis and margin
// 0.05, the Richardson error ~ (step / distance)^4 stays far below the tolerance.
std::vector<char> far_from_silhouettes(const EllipsoidPhantom& ph, const Imager& im, const Pose& pose,
                                       double margin) {
  const Eigen::Isometry3d T = pose.T_ct_w();
  const Vec a = T * im.source_w_mm;
  std::vector<char> keep(static_cast<size_t>(im.cols) * im.rows, 1);
  for (int r = 0; r < im.rows; ++r)
    for (int c = 0; c < im.cols; ++c) {
      const Vec b = T * im.pixel_center_w(c, r);
      for (const Ellipsoid& e : ph.ellipsoids())
        if (std::abs(impact_distance(e, a, b) - 1.0) < margin) keep[static_cast<size_t>(r) * im.cols + c] = 0;
    }
  return keep;
}

// Richardson-extrapolated central differences of the analytic U against the analytic channels
// on the pixels far from silhouettes (tests/test_util.h, core/gradient_check.h), relative to the
// numeric derivative: rel_rms = |an - fd|_2 / |fd|_2, rel_max = max |an - fd| / max |fd|.
// Steps: 1e-3 mm, 1e-3 deg, 1e-5 |q|.
GradientCheckReport fd_check(const EllipsoidPhantom& ph, const Imager& im, const Pose& pose,
                             const std::string& label, double margin = 0.05) {
  const bool quat = pose.parameterization == PoseParameterization::Quaternion;
  const double qn = quat ? scaled_norm4(pose.values[3], pose.values[4], pose.values[5], pose.values[6]) : 1.0;
  GradientCheckOptions options;
  options.label = label;
  options.mask = far_from_silhouettes(ph, im, pose, margin);
  return test::check_pose_derivatives(AnalyticRenderer(ph), im, pose,
                                      test::pose_steps(pose, 1e-3, 1e-3, 1e-5 * qn), options);
}

void expect_fd_match(const EllipsoidPhantom& ph, const Imager& im, const Pose& pose,
                     const std::string& label) {
  const GradientCheckReport report = fd_check(ph, im, pose, label);
  for (const GradientCheckRow& row : report.rows) {
    EXPECT_GT(row.scale, 0.0) << label << " " << row.name
                              << ": the numeric derivative is 0 on every kept pixel";
    EXPECT_TRUE(row.rel_rms <= 1e-6) << label << " " << row.name << ": relative RMS " << row.rel_rms << "\n"
                                     << report.to_string();
    EXPECT_TRUE(row.rel_max <= 1e-5) << label << " " << row.name << ": relative max " << row.rel_max << "\n"
                                     << report.to_string();
  }
}

// ---------------------------------------------------------------------------------
// Channels
// ---------------------------------------------------------------------------------

TEST(AnalyticRenderer, ChannelsInOrderAndUUnchangedByDerivatives) {
  const EllipsoidPhantom ph = rotated_set();
  const Imager im = ap_imager(24, 24, 6.0);
  const AnalyticRenderer renderer(ph);
  EXPECT_EQ(renderer.method(), "analytic");
  for (const Pose& pose :
       {euler_pose({3, -2, 5, 10, -20, 30}), quaternion_pose({3, -2, 5, 0.9, 0.2, -0.3, 0.25})}) {
    RenderRequest plain;
    plain.want_L = true;
    RenderRequest full = plain;
    full.derivatives = true;
    const Image a = renderer.render(im, pose, plain), b = renderer.render(im, pose, full);
    std::vector<std::string> want{"U", "L"};
    for (const std::string& n : pose.parameter_names()) want.push_back("dU/d" + n);
    EXPECT_EQ(b.names, want);
    EXPECT_EQ(a.channel("U"), b.channel("U"));  // bit for bit
    EXPECT_EQ(a.channel("L"), b.channel("L"));
    // Derivatives without U or L.
    RenderRequest only;
    only.want_U = false;
    only.derivatives = true;
    const Image c = renderer.render(im, pose, only);
    EXPECT_EQ(c.names, std::vector<std::string>(want.begin() + 2, want.end()));
    for (size_t n = 2; n < want.size(); ++n) EXPECT_EQ(c.channel(want[n]), b.channel(want[n]));
  }
}

// ---------------------------------------------------------------------------------
// Derivatives against finite differences
// ---------------------------------------------------------------------------------

TEST(AnalyticDerivatives, RotatedEllipsoidsMatchFiniteDifferences) {
  const EllipsoidPhantom ph = rotated_set();
  const Imager im = ap_imager(48, 48, 4.0);
  const Vec c(5, -10, 15);
  expect_fd_match(ph, im, euler_pose({3, -2, 5, 10, -20, 30}, c), "ellipsoids euler");
  expect_fd_match(ph, im, quaternion_pose({3, -2, 5, 0.9, 0.2, -0.3, 0.25}, c), "ellipsoids quaternion");
}

TEST(AnalyticDerivatives, SheppLoganMatchesFiniteDifferences) {
  const EllipsoidPhantom ph = EllipsoidPhantom::shepp_logan_3d(100.0, 0.02);
  const Imager im = ap_imager(64, 64, 5.0);
  const Vec c(2, 30, -10);
  expect_fd_match(ph, im, euler_pose({-4, 6, 2.5, -7, 12, 25}, c), "shepp-logan euler");
  expect_fd_match(ph, im, quaternion_pose({-4, 6, 2.5, 0.95, -0.1, 0.15, 0.2}, c), "shepp-logan quaternion");
}

// ---------------------------------------------------------------------------------
// Closed forms
// ---------------------------------------------------------------------------------

// A sphere of radius r at CT c moves in the world to c - t under a pure translation; a ray at
// distance D from it has U = 2 mu sqrt(r^2 - D^2), so dU/dt_k = -2 mu D dD/dt_k / sqrt(r^2 - D^2)
// with dD/dt_k = ((c_w - a) x e).((-e_k) x e) / D (e the ray direction): the closed form of
// d/dx 2 mu sqrt(r^2 - x^2) for every ray of a perspective image.
TEST(AnalyticDerivatives, TranslatedSphereClosedForm) {
  const double r = 20.0, mu = 0.02;
  const Vec c_ct(10, 0, -5);
  const EllipsoidPhantom ph({make(c_ct, Vec::Constant(r), mu)});
  const Imager im = ap_imager(40, 40, 1.5);
  const AnalyticRenderer renderer(ph);
  int checked = 0;
  for (const Vec& t : {Vec(0, 0, 0), Vec(3.5, 0, 0), Vec(-7, 0, 0), Vec(3.5, -2, 1)}) {
    const Pose pose = euler_pose({t.x(), t.y(), t.z(), 0, 0, 0});
    const Image img = renderer.render(im, pose, with_derivatives());
    using LV = Eigen::Matrix<long double, 3, 1>;
    const LV a = im.source_w_mm.cast<long double>();
    const LV cw = (c_ct - t).cast<long double>();
    for (int row = 0; row < im.rows; ++row)
      for (int col = 0; col < im.cols; ++col) {
        const LV e = (im.pixel_center_w(col, row).cast<long double>() - a).normalized();
        const LV m = (cw - a).cross(e);
        const long double D = m.norm(), rl = r;
        const size_t k = static_cast<size_t>(row) * im.cols + col;
        if (!(D < rl * (1 - 1e-3L))) continue;  // the closed form's edge
        const long double root = std::sqrt((rl - D) * (rl + D));
        EXPECT_NEAR(img.channel("U")[k], static_cast<double>(2 * mu * root), 1e-13);
        for (int ax = 0; ax < 3; ++ax) {
          const LV ek = -LV::Unit(ax);
          const long double dD = D > 0 ? m.dot(ek.cross(e)) / D : 0.0L;
          const double want = static_cast<double>(-2 * mu * D * dD / root);
          const double got = img.channel(channel(pose, static_cast<size_t>(ax)))[k];
          EXPECT_NEAR(got, want, 1e-12 * (1.0 + std::abs(want))) << "t " << t.transpose() << " pixel " << k;
        }
        ++checked;
      }
  }
  EXPECT_GT(checked, 2000);
  // The brief's 1-D form: rays parallel to y at world x, the sphere at CT x = 0 shifted by tx:
  // U = 2 mu sqrt(r^2 - (x + tx)^2), dU/dtx = -2 mu (x + tx) / sqrt(r^2 - (x + tx)^2).
  const EllipsoidPhantom origin({make(Vec::Zero(), Vec::Constant(r), mu)});
  const AnalyticRenderer r0(origin);
  for (double tx : {0.0, 2.5, -6.0})
    for (double x = -19.5; x <= 19.5; x += 1.5) {
      const double X = x + tx;
      if (!(std::abs(X) < r * 0.999)) continue;
      const Image img = r0.render(single_ray(Vec(x, -1000, 0), Vec(x, 500, 0)),
                                  euler_pose({tx, 0, 0, 0, 0, 0}), with_derivatives());
      const double root = std::sqrt((r - X) * (r + X));
      EXPECT_NEAR(img.channel("U")[0], 2 * mu * root, 1e-14);
      EXPECT_NEAR(img.channel("dU/dtx")[0], -2 * mu * X / root, 1e-13 * (1 + std::abs(X / root))) << X;
      EXPECT_NEAR(img.channel("dU/dty")[0], 0.0, 1e-15);  // along the ray
      EXPECT_NEAR(img.channel("dU/dtz")[0], 0.0, 1e-15);  // z = 0 is stationary
    }
}

// Rotating about the sphere's own centre (t = 0) leaves it where it is: every rotational
// derivative vanishes (to rounding), the translational ones do not.
TEST(AnalyticDerivatives, RotationAboutSphereCentreIsZero) {
  const Vec c(10, 0, -5);
  const EllipsoidPhantom ph({make(c, Vec::Constant(20.0), 0.02)});
  const Imager im = ap_imager(32, 32, 2.0);
  const AnalyticRenderer renderer(ph);
  for (const Pose& pose :
       {euler_pose({0, 0, 0, 10, -20, 30}, c), quaternion_pose({0, 0, 0, 0.9, 0.2, -0.3, 0.25}, c)}) {
    const Image img = renderer.render(im, pose, with_derivatives());
    double trans = 0, rot = 0;
    for (size_t n = 0; n < pose.values.size(); ++n) {
      double& worst = n < 3 ? trans : rot;
      for (double v : img.channel(channel(pose, n))) worst = std::max(worst, std::abs(v));
    }
    std::printf("%s: max |translational| %.3e, max |rotational| %.3e\n",
                to_string(pose.parameterization).c_str(), trans, rot);
    // Rounding scale of a rotational channel: trans x lever (~1 m) x radians per unit parameter
    // (pi/180 per degree; 2/|q| per quaternion component).
    const double rad_per_unit = pose.parameterization == PoseParameterization::Euler ? kDegToRad : 2.0;
    EXPECT_GT(trans, 1e-3);
    EXPECT_TRUE(rot <= 1e-14 * trans * 1000.0 * rad_per_unit) << rot;
  }
}

// Thin rod (0.1 mm radius, 100 mm long) seen from 1 m, rays tilted 1e-3 rad off the normal:
// the closed form of the chord in the rod's frame, rays (s cos a, y, z0 + s sin a):
// A = cos^2 a / r^2 + sin^2 a / c^2, B = z0 sin a / c^2, C = y^2 / r^2 + z0^2 / c^2 - 1,
// chord 2 sqrt(B^2 - AC) / A, whose y and z0 derivatives are -(2y / r^2) / sqrt(B^2 - AC) and
// (2 B sin a / c^2 - 2 A z0 / c^2) / (A sqrt(B^2 - AC)); a shift along x equals z0 -> z0 - x tan a.
// dU/dt = mu R grad_local (the CT ray moves by +t).
TEST(AnalyticStiff, ThinRodFromOneMetre) {
  test::FpTrap trap;
  const long double rr = 0.1L, cc = 50.0L, mu = 0.05L, alpha = 1e-3L;
  double worst = 0, worst_u = 0;
  int hits = 0;
  for (const Vec& rot : {Vec(0, 0, 0), Vec(17.0, -33.0, 61.0)}) {
    const Vec center(1.5, -2.25, 4.0);
    const EllipsoidPhantom ph({make(center, Vec(0.1, 0.1, 50.0), 0.05, rot)});
    const AnalyticRenderer renderer(ph);
    const Eigen::Matrix3d R = rotation_euler_deg(rot.x(), rot.y(), rot.z());
    for (double frac : {0.0, 0.3, 0.617, 0.9, 0.99, 0.999}) {
      for (double z0 : {-40.0, 0.0, 12.3}) {
        const double y = frac * 0.1 * std::sqrt(1.0 - (z0 / 50.0) * (z0 / 50.0));
        const Vec p_w = center + R * Vec(0, y, z0);
        const Vec dir = R * Vec(std::cos(1e-3), 0, std::sin(1e-3));
        const Image img = renderer.render(single_ray(p_w - 1000.0 * dir, p_w + 500.0 * dir),
                                          euler_pose({0, 0, 0, 0, 0, 0}), with_derivatives());
        const long double sa = std::sin(alpha), ca = std::cos(alpha), yl = y, zl = z0;
        const long double A = ca * ca / (rr * rr) + sa * sa / (cc * cc), B = zl * sa / (cc * cc);
        const long double C = yl * yl / (rr * rr) + zl * zl / (cc * cc) - 1;
        const long double D = B * B - A * C, sq = std::sqrt(D);
        const long double dy = -(2 * yl / (rr * rr)) / sq;
        const long double dz = (2 * B * sa / (cc * cc) - 2 * A * zl / (cc * cc)) / (A * sq);
        const long double dx = -(sa / ca) * dz;
        const Vec grad_local(static_cast<double>(mu * dx), static_cast<double>(mu * dy),
                             static_cast<double>(mu * dz));
        const Vec want = R * grad_local;
        const Vec got(img.channel("dU/dtx")[0], img.channel("dU/dty")[0], img.channel("dU/dtz")[0]);
        // Relative to |want|, but not below mu: at the rod's centre (y = z0 = 0) want = 0.
        const double err = (got - want).norm() / std::max(want.norm(), 0.05);
        const double u_err = std::abs(img.channel("U")[0] - static_cast<double>(2 * mu * sq / A));
        EXPECT_TRUE(err < 1e-9) << "rot " << rot.transpose() << " frac " << frac << " z0 " << z0 << ": got "
                                << got.transpose() << " want " << want.transpose();
        EXPECT_TRUE(u_err < 1e-11) << u_err;
        worst = std::max(worst, err);
        worst_u = std::max(worst_u, u_err);
        ++hits;
      }
    }
  }
  std::printf("thin rod: %d rays, worst relative error of (dU/dtx, dU/dty, dU/dtz) %.3e, of U %.3e\n", hits,
              worst, worst_u);
}

// ---------------------------------------------------------------------------------
// Stiff cases
// ---------------------------------------------------------------------------------

// Euler gimbal lock: at ry = +90 deg exactly R = Rz(rz - rx) Ry(90), at -90 deg
// R = Rz(rz + rx) Ry(-90), so the Jacobian loses rank (dU/drx = -+ dU/drz) but stays finite
// and matches finite differences; also 1e-8 and 1e-4 deg away.
TEST(AnalyticStiff, GimbalLock) {
  test::FpTrap trap;
  const EllipsoidPhantom ph = rotated_set();
  const Imager im = ap_imager(40, 40, 4.0);
  const AnalyticRenderer renderer(ph);
  const Vec c(5, -10, 15);
  for (double ry : {90.0, -90.0, 90.0 - 1e-8, -90.0 + 1e-4}) {
    const Pose pose = euler_pose({3, -2, 5, 15, ry, -25}, c);
    const Image img = renderer.render(im, pose, with_derivatives());
    for (const auto& ch : img.channels)
      for (double v : ch) ASSERT_TRUE(std::isfinite(v));
    expect_fd_match(ph, im, pose, "gimbal ry " + num(ry));
    if (std::abs(ry) == 90.0) {
      const auto& drx = img.channel("dU/drx");
      const auto& drz = img.channel("dU/drz");
      const double sign = ry > 0 ? -1.0 : 1.0;
      double scale = 0, diff = 0;
      for (size_t k = 0; k < drx.size(); ++k) {
        scale = std::max(scale, std::abs(drz[k]));
        diff = std::max(diff, std::abs(drx[k] - sign * drz[k]));
      }
      std::printf("ry %+g: max |dU/drx %s dU/drz| = %.3e (max |dU/drz| %.3e): rank lost\n", ry,
                  ry > 0 ? "+" : "-", diff, scale);
      EXPECT_GT(scale, 1e-3);
      EXPECT_TRUE(diff <= 1e-12 * scale) << diff;
    }
  }
}

// Quaternion scale: R(q/|q|) makes U independent of |q| and the q-gradient scale as 1/s, with
// q . grad_q U = 0 per pixel; down to 1e-200 and up to 1e200 (|q|^2 would under/overflow).
// Powers of two scale exactly (bit-identical U, gradient times s exactly); other factors
// round q/|q| differently at ~1e-16, which near-silhouette pixels amplify in the gradient
// (~1e-12 of the channel's maximum).
TEST(AnalyticStiff, QuaternionScale) {
  test::FpTrap trap;
  const EllipsoidPhantom ph = rotated_set();
  const Imager im = ap_imager(32, 32, 5.0);
  const AnalyticRenderer renderer(ph);
  const Vec c(5, -10, 15);
  const std::vector<double> q{0.9, 0.2, -0.3, 0.25};
  const Pose base = quaternion_pose({3, -2, 5, q[0], q[1], q[2], q[3]}, c);
  const Image ref = renderer.render(im, base, with_derivatives());
  double umax = 0;
  for (double v : ref.channel("U")) umax = std::max(umax, std::abs(v));
  for (double s : {1.0, 0x1p-27, 0x1p+27, 1e-8, 1e8, 1e-200, 1e200}) {
    const bool exact = s == std::scalbn(1.0, std::ilogb(s));  // a power of two
    const Pose pose = quaternion_pose({3, -2, 5, s * q[0], s * q[1], s * q[2], s * q[3]}, c);
    const Image img = renderer.render(im, pose, with_derivatives());
    double du = 0, dt = 0, dq = 0, dot = 0;
    std::vector<double> chmax(7, 0.0);
    for (size_t n = 0; n < 7; ++n)
      for (double v : ref.channel(channel(pose, n))) chmax[n] = std::max(chmax[n], std::abs(v));
    for (size_t k = 0; k < img.channel("U").size(); ++k) {
      du = std::max(du, std::abs(img.channel("U")[k] - ref.channel("U")[k]));
      for (size_t n = 0; n < 3; ++n)
        dt = std::max(
            dt, std::abs(img.channel(channel(pose, n))[k] - ref.channel(channel(pose, n))[k]) / chmax[n]);
      double qg = 0, gnorm = 0;
      for (size_t n = 3; n < 7; ++n) {
        const double g = img.channel(channel(pose, n))[k];
        dq = std::max(dq, std::abs(g * s - ref.channel(channel(pose, n))[k]) / chmax[n]);
        qg += pose.values[n] * g;  // ~ (s q) (g / s): no overflow
        gnorm = std::max(gnorm, std::abs(g * s));
      }
      dot = std::max(dot, std::abs(qg) / std::max(gnorm, 1e-300));
    }
    std::printf(
        "s = %g: max |dU| %.3e, translational grad rel %.3e, s * grad_q rel %.3e, |q.grad_q| rel %.3e\n", s,
        du, dt, dq, dot);
    if (exact) {
      EXPECT_EQ(du, 0.0) << s;
      EXPECT_EQ(dt, 0.0) << s;
      EXPECT_EQ(dq, 0.0) << s;
    }
    EXPECT_TRUE(du <= 1e-13 * umax) << s;
    EXPECT_TRUE(dt <= 1e-11) << s;
    EXPECT_TRUE(dq <= 1e-11) << s;
    EXPECT_TRUE(dot <= 1e-13) << s;
  }
}

// Rotations near 180 deg (quaternion s -> 0, euler angles at and near 180): finite,
// matching finite differences. The rotation centre keeps the phantom in view.
TEST(AnalyticStiff, RotationNear180) {
  test::FpTrap trap;
  const EllipsoidPhantom ph = rotated_set();
  const Imager im = ap_imager(40, 40, 4.0);
  const Vec c(5, -10, 15);
  const Vec axis = Vec(1, 0.3, -0.2).normalized();
  for (double s : {0.0, 1e-9, 1e-6})
    expect_fd_match(ph, im, quaternion_pose({3, -2, 5, s, axis.x(), axis.y(), axis.z()}, c),
                    "quaternion 180 s " + num(s));
  expect_fd_match(ph, im, euler_pose({3, -2, 5, 0, 0, 180}, c), "euler rz 180");
  expect_fd_match(ph, im, euler_pose({3, -2, 5, 180 - 1e-6, 10, 0}, c), "euler rx 180 - 1e-6");
}

// A 1e4 mm translation takes the phantom out of every ray (across it or along it): every
// channel, U and all derivatives, is exactly 0.
TEST(AnalyticStiff, FarTranslationGivesExactZeros) {
  test::FpTrap trap;
  const EllipsoidPhantom ph = EllipsoidPhantom::shepp_logan_3d();
  const Imager im = ap_imager(32, 32, 8.0);
  const AnalyticRenderer renderer(ph);
  for (const Pose& pose : {euler_pose({1e4, 0, 0, 10, -20, 30}), euler_pose({0, 1e4, 0, 0, 0, 0}),
                           quaternion_pose({0, 0, -1e4, 0.9, 0.2, -0.3, 0.25})}) {
    RenderRequest req = with_derivatives();
    req.want_L = true;
    const Image img = renderer.render(im, pose, req);
    for (size_t n = 0; n < img.names.size(); ++n)
      for (double v : img.channels[n]) ASSERT_EQ(v, 0.0) << img.names[n] << " at " << pose.to_string();
  }
}

// Rays tangent and nearly tangent to an ellipsoid: no NaN, no inf, no trap. Exactly tangent:
// empty chord, every channel exactly 0. Translational derivatives never exceed the documented
// cap 2 mu (a_max / a_min) / sqrt(kTangentFloor) per ellipsoid (phantom.h).
TEST(AnalyticStiff, TangentRaysFiniteAndBounded) {
  test::FpTrap trap;
  const double r = 8.0, mu = 0.03;
  const double cap1 = 2.0 * mu / std::sqrt(EllipsoidPhantom::kTangentFloor);
  const EllipsoidPhantom sphere({make(Vec::Zero(), Vec::Constant(r), mu)});
  const AnalyticRenderer renderer(sphere);
  std::vector<double> impacts{1.0, std::nextafter(1.0, 0.0), std::nextafter(1.0, 2.0)};
  for (int k = 2; k <= 17; k += 3) impacts.push_back(1.0 - std::pow(10.0, -k));
  for (const Pose& pose : {euler_pose({0, 0, 0, 0, 0, 0}), quaternion_pose({0, 0, 0, 1, 0, 0, 0})}) {
    for (double d : impacts) {
      const Image img =
          renderer.render(single_ray(Vec(-1000, d * r, 0), Vec(500, d * r, 0)), pose, with_derivatives());
      for (size_t n = 0; n < img.names.size(); ++n)
        ASSERT_TRUE(std::isfinite(img.channels[n][0])) << img.names[n];
      if (!(d < 1.0)) {
        for (size_t n = 0; n < img.names.size(); ++n) EXPECT_EQ(img.channels[n][0], 0.0) << img.names[n];
      }
      EXPECT_TRUE(std::abs(img.channel("dU/dty")[0]) <= cap1 * (1 + 1e-12)) << d;
    }
  }
  // A whole image of rotated ellipsoids at a fine pitch: many rays graze silhouettes.
  const EllipsoidPhantom ph = rotated_set();
  double cap = 0;
  for (const Ellipsoid& e : ph.ellipsoids())
    cap += 2.0 * std::abs(e.density_per_mm) * e.semi_axes_mm.maxCoeff() / e.semi_axes_mm.minCoeff() /
           std::sqrt(EllipsoidPhantom::kTangentFloor);
  const Imager im = ap_imager(200, 200, 0.75);
  const Image img = AnalyticRenderer(ph).render(im, euler_pose({3, -2, 5, 10, -20, 30}, Vec(5, -10, 15)),
                                                with_derivatives());
  double tmax = 0;
  for (size_t n = 0; n < img.names.size(); ++n)
    for (double v : img.channels[n]) ASSERT_TRUE(std::isfinite(v)) << img.names[n];
  for (const char* name : {"dU/dtx", "dU/dty", "dU/dtz"})
    for (double v : img.channel(name)) tmax = std::max(tmax, std::abs(v));
  std::printf("grazing image: max |dU/dt| %.3e (cap %.3e)\n", tmax, cap);
  EXPECT_TRUE(tmax <= cap);
}

TEST(AnalyticStiff, ThreadCountDeterminism) {
  const EllipsoidPhantom ph = EllipsoidPhantom::shepp_logan_3d();
  const Imager im = ap_imager(97, 97, 2.3);
  const AnalyticRenderer renderer(ph);
  RenderRequest req = with_derivatives();
  req.want_L = true;
  for (const Pose& pose : {euler_pose({1.5, -2, 3, 10, -20, 5}, Vec(0, 10, 0)),
                           quaternion_pose({1.5, -2, 3, 0.9, 0.2, -0.3, 0.25}, Vec(0, 10, 0))}) {
    std::vector<Image> images;
    for (size_t threads : {1, 2, 3, 8}) {
      tbb::global_control gc(tbb::global_control::max_allowed_parallelism, threads);
      images.push_back(renderer.render(im, pose, req));
    }
    for (size_t n = 1; n < images.size(); ++n) {
      ASSERT_EQ(images[n].names, images[0].names);
      for (size_t c = 0; c < images[0].channels.size(); ++c)
        EXPECT_EQ(0, std::memcmp(images[0].channels[c].data(), images[n].channels[c].data(),
                                 images[0].channels[c].size() * sizeof(double)))
            << images[0].names[c];
    }
  }
}

}  // namespace
}  // namespace drrlab
