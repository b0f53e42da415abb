// Tests of core/phantom: closed-form ellipsoid chords (including the stiff thin-rod
// and near-tangent cases under FP traps), the Kak-Slaney 3-D Shepp-Logan table, and the
// exact-along-rows voxelisation.
#include "core/phantom.h"

#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>
#include <numeric>
#include <random>
#include <string>
#include <vector>

#include "core/error.h"
#include "core/gradient_check.h"
#include "core/imaging_model.h"
#include "tests/test_util.h"

namespace drrlab {
namespace {

using Vec = Eigen::Vector3d;

using test::make;  // an Ellipsoid from centre, semi-axes, density, rotation (tests/test_util.h)

EllipsoidPhantom sphere(const Vec& c, double r, double density) {
  return EllipsoidPhantom({make(c, Vec::Constant(r), density)});
}

// Independent long-double reference: the textbook quadratic |q0 + t w|^2 = 1, whose
// cancellation (relative ~1e9 for the thin rod below) is harmless at 64-bit mantissa.
long double reference_path_length(const Ellipsoid& e, const Vec& a, const Vec& b) {
  using LV = Eigen::Matrix<long double, 3, 1>;
  using LM = Eigen::Matrix<long double, 3, 3>;
  const LM R =
      rotation_euler_deg(e.rotation_deg.x(), e.rotation_deg.y(), e.rotation_deg.z()).cast<long double>();
  const LV inv_semi(1.0L / e.semi_axes_mm.x(), 1.0L / e.semi_axes_mm.y(), 1.0L / e.semi_axes_mm.z());
  const LV al = a.cast<long double>(), bl = b.cast<long double>(), cl = e.center_mm.cast<long double>();
  const LV q0 = inv_semi.asDiagonal() * (R.transpose() * (al - cl));
  const LV w = inv_semi.asDiagonal() * (R.transpose() * (bl - al));
  const long double A = w.squaredNorm(), B = 2.0L * q0.dot(w), C = q0.squaredNorm() - 1.0L;
  const long double disc = B * B - 4.0L * A * C;
  if (!(disc > 0.0L) || A == 0.0L) return 0.0L;
  const long double sq = std::sqrt(disc);
  const long double t0 = std::max(0.0L, (-B - sq) / (2.0L * A));
  const long double t1 = std::min(1.0L, (-B + sq) / (2.0L * A));
  if (!(t1 > t0)) return 0.0L;
  return (bl - al).norm() * (t1 - t0);
}

// ---------------------------------------------------------------------------------
// Chords
// ---------------------------------------------------------------------------------

TEST(PhantomChord, SphereThroughCentre) {
  const Vec c(3.0, -2.0, 7.5);
  const double r = 12.5, mu = 0.019;
  const auto ph = sphere(c, r, mu);
  const Vec dir = Vec(0.3, -0.8, 0.52).normalized();
  const Vec a = c - 40.0 * dir, b = c + 55.0 * dir;
  EXPECT_NEAR(ph.line_integral(a, b), 2.0 * r * mu, 1e-14);
  EXPECT_NEAR(ph.path_length(a, b), 2.0 * r, 1e-12);
  // Direction does not matter.
  EXPECT_NEAR(ph.line_integral(b, a), 2.0 * r * mu, 1e-14);
}

TEST(PhantomChord, ImpactParameter) {
  const double r = 5.0;
  const auto ph = sphere(Vec::Zero(), r, 1.0);
  for (double d : {0.0, 1.0, 2.5, 3.0, 4.0, 4.9, 4.999}) {
    const Vec a(-20.0, d, 0.0), b(20.0, d, 0.0);
    EXPECT_NEAR(ph.path_length(a, b), 2.0 * std::sqrt(r * r - d * d), 1e-12) << "d = " << d;
    // Same impact distance split over y and z.
    const Vec a2(-20.0, d * 0.6, d * 0.8), b2(20.0, d * 0.6, d * 0.8);
    EXPECT_NEAR(ph.path_length(a2, b2), 2.0 * std::sqrt(r * r - d * d), 1e-12) << "d = " << d;
  }
  EXPECT_EQ(ph.path_length(Vec(-20, 5.0001, 0), Vec(20, 5.0001, 0)), 0.0);
  EXPECT_EQ(ph.path_length(Vec(-20, 30, 0), Vec(20, 30, 0)), 0.0);
}

// The textbook double-precision form, kept only to show that the thin-rod case is stiff.
double naive_path_length(const Ellipsoid& e, const Vec& a, const Vec& b) {
  const Eigen::Matrix3d R = rotation_euler_deg(e.rotation_deg.x(), e.rotation_deg.y(), e.rotation_deg.z());
  const Vec inv = e.semi_axes_mm.cwiseInverse();
  const Vec q0 = inv.asDiagonal() * (R.transpose() * (a - e.center_mm));
  const Vec w = inv.asDiagonal() * (R.transpose() * (b - a));
  const double A = w.squaredNorm(), B = 2.0 * q0.dot(w), C = q0.squaredNorm() - 1.0;
  const double disc = B * B - 4.0 * A * C;
  if (!(disc > 0.0)) return 0.0;
  const double t0 = std::max(0.0, (-B - std::sqrt(disc)) / (2.0 * A));
  const double t1 = std::min(1.0, (-B + std::sqrt(disc)) / (2.0 * A));
  return t1 > t0 ? (b - a).norm() * (t1 - t0) : 0.0;
}

// Thin rod (0.1 mm radius, 100 mm long) seen from 1 m: the discriminant of the textbook
// quadratic cancels by ~1e9 in double (errors up to ~1e-7 mm here); the closest-approach
// form must stay within 1e-9 mm (it is at ~5e-11 mm) down to 0.1 um from the surface.
TEST(PhantomChord, ThinRodFromOneMetre) {
  test::FpTrap trap;
  double naive_worst = 0.0;
  for (const Vec& rot : {Vec(0, 0, 0), Vec(17.0, -33.0, 61.0)}) {
    const Ellipsoid rod = make(Vec(1.5, -2.25, 4.0), Vec(0.1, 0.1, 50.0), 0.05, rot);
    const EllipsoidPhantom ph({rod});
    const Eigen::Matrix3d R = rotation_euler_deg(rot.x(), rot.y(), rot.z());
    const Vec axis_x = R.col(0), axis_y = R.col(1), axis_z = R.col(2);
    int hits = 0;
    for (double frac : {0.0, 0.3, 0.617, 0.9, 0.99, 0.999, 0.999999}) {
      for (double along : {-40.0, 0.0, 12.3}) {
        // Source 1 m away perpendicular to the rod, detector 0.5 m beyond the rod; the ray
        // passes at `frac` of the rod's local radius from its axis.
        const double local_radius = 0.1 * std::sqrt(1.0 - (along / 50.0) * (along / 50.0));
        const Vec p = rod.center_mm + frac * local_radius * axis_y + along * axis_z;
        const Vec dir = (axis_x + 1e-3 * axis_z).normalized();
        const Vec a = p - 1000.0 * dir, b = p + 500.0 * dir;
        const double got = ph.path_length(a, b);
        const double want = static_cast<double>(reference_path_length(rod, a, b));
        ASSERT_TRUE(std::isfinite(got));
        // 0.1 nm from tangency the chord's slope 1/sqrt(1 - d^2) ~ 700 amplifies the
        // ~1e-12 (unit-frame) rounding of a point 1 m away: there the bound is 1e-8 mm.
        const double tol = frac < 0.9999 ? 1e-9 : 1e-8;
        EXPECT_NEAR(got, want, tol) << "frac " << frac << " along " << along;
        EXPECT_NEAR(ph.line_integral(a, b), 0.05 * want, 0.05 * tol);
        if (frac < 0.9999) naive_worst = std::max(naive_worst, std::abs(naive_path_length(rod, a, b) - want));
        if (want > 0) ++hits;
      }
    }
    EXPECT_EQ(hits, 21);
  }
  EXPECT_GT(naive_worst, 1e-8);  // the case is stiff: the textbook form misses 1e-9 mm
}

// Near-tangent rays: no NaN and no trap, chords >= 0, and the error is the one expected from
// rounding of the impact distance delta ~ 1e-15: 2 sqrt(2 delta) ~ 1e-7 at r = 1.
TEST(PhantomChord, NearTangentNoNan) {
  test::FpTrap trap;
  const double r = 1.0;
  const Vec c(0.25, -0.5, 2.0);
  const auto ph = sphere(c, r, 1.0);
  std::vector<double> impacts{1.0, std::nextafter(1.0, 2.0), std::nextafter(1.0, 0.0), 1.0 + 1e-15};
  for (int k = 1; k <= 16; ++k) impacts.push_back(1.0 - std::pow(10.0, -k));
  for (double d : impacts) {
    for (const Vec& perp : {Vec(0, 1, 0), Vec(0, 0.6, -0.8)}) {
      const Vec a = c + Vec(-10.0, 0, 0) + d * perp, b = c + Vec(10.0, 0, 0) + d * perp;
      const double got = ph.path_length(a, b);
      const long double want = reference_path_length(make(c, Vec::Constant(r), 1.0), a, b);
      ASSERT_TRUE(std::isfinite(got)) << "d = " << d;
      EXPECT_GE(got, 0.0);
      EXPECT_NEAR(got, static_cast<double>(want), 1e-6 * r) << "d = 1 - " << 1.0 - d;
      EXPECT_TRUE(std::isfinite(ph.line_integral(a, b)));
    }
  }
  // Exactly tangent to an axis-aligned ellipsoid: zero-length chord.
  const EllipsoidPhantom e({make(Vec::Zero(), Vec(2.0, 1.0, 0.5), 1.0)});
  EXPECT_EQ(e.path_length(Vec(-5, 1.0, 0), Vec(5, 1.0, 0)), 0.0);
  EXPECT_EQ(e.path_length(Vec(-5, 0, 0.5), Vec(5, 0, 0.5)), 0.0);
  // Zero-length segments, inside and outside.
  EXPECT_EQ(e.line_integral(Vec(0.1, 0.1, 0.1), Vec(0.1, 0.1, 0.1)), 0.0);
  EXPECT_EQ(e.line_integral(Vec(9, 9, 9), Vec(9, 9, 9)), 0.0);
  // Extremely short and extremely long segments (scaled w, no under/overflow).
  EXPECT_NEAR(e.path_length(Vec(0, 0, 0), Vec(1e-300, 0, 0)), 1e-300, 1e-314);
  // Parameters t live on the whole segment, so a 4 mm chord of a 2 km segment is resolved
  // to ~ulp(0.5) x 2e6 mm.
  EXPECT_NEAR(e.path_length(Vec(-1e6, 0, 0), Vec(1e6, 0, 0)), 4.0, 1e-9);
  EXPECT_NEAR(e.path_length(Vec(-1e300, 0, 0), Vec(1e300, 0, 0)), 0.0, 4.0);  // no NaN, no trap
}

TEST(PhantomChord, RotatedEqualsUnrotatedWithRotatedRay) {
  const Vec c(10.0, -4.0, 3.0), semi(7.0, 2.5, 4.0), rot(30.0, -20.0, 75.0);
  const EllipsoidPhantom rotated({make(c, semi, 0.02, rot)});
  const EllipsoidPhantom plain({make(c, semi, 0.02)});
  const Eigen::Matrix3d R = rotation_euler_deg(rot.x(), rot.y(), rot.z());
  int hits = 0;
  for (int n = 0; n < 50; ++n) {
    // Deterministic spread of rays through points near the centre, in all directions; some
    // segments start or end inside.
    const Vec p = c + Vec(5.0 * std::sin(n * 1.3), 3.0 * std::cos(n * 0.7), 4.0 * std::sin(n * 2.9));
    const Vec dir = Vec(std::cos(n * 2.1), std::sin(n * 0.9), std::cos(n * 0.4 + 1.0)).normalized();
    const Vec a = p - (10.0 + n % 7) * dir, b = p + (3.0 + n % 11) * dir;
    const Vec a0 = c + R.transpose() * (a - c), b0 = c + R.transpose() * (b - c);
    const double want = plain.line_integral(a0, b0);
    EXPECT_NEAR(rotated.line_integral(a, b), want, 1e-13) << "ray " << n;
    if (want > 0) ++hits;
  }
  EXPECT_GT(hits, 15);
  // Axis-aligned check of the convention: columns of R are the ellipsoid axes, so rz = 90
  // puts the 7 mm axis along world y.
  const EllipsoidPhantom turned({make(Vec::Zero(), semi, 1.0, Vec(0, 0, 90))});
  EXPECT_NEAR(turned.path_length(Vec(0, -50, 0), Vec(0, 50, 0)), 14.0, 1e-12);
  EXPECT_NEAR(turned.path_length(Vec(-50, 0, 0), Vec(50, 0, 0)), 5.0, 1e-12);
}

TEST(PhantomChord, SegmentInsideAndEndingInside) {
  const double mu = 0.031;
  const auto ph = sphere(Vec::Zero(), 5.0, mu);
  const Vec a(-1.0, 2.0, 0.5), b(1.5, -1.0, 1.0);
  EXPECT_NEAR(ph.line_integral(a, b), mu * (b - a).norm(), 1e-15);
  EXPECT_NEAR(ph.path_length(a, b), (b - a).norm(), 1e-14);
  // From outside to x = 2 inside: chord [-5, 2].
  EXPECT_NEAR(ph.path_length(Vec(-10, 0, 0), Vec(2, 0, 0)), 7.0, 1e-13);
  EXPECT_NEAR(ph.line_integral(Vec(2, 0, 0), Vec(-10, 0, 0)), 7.0 * mu, 1e-14);
  // Segment ending before the ellipsoid.
  EXPECT_EQ(ph.path_length(Vec(-10, 0, 0), Vec(-6, 0, 0)), 0.0);
}

TEST(PhantomChord, OverlapAddsDensitiesAndPathLengthIsUnion) {
  const EllipsoidPhantom ph(
      {make(Vec::Zero(), Vec::Constant(5.0), 0.01), make(Vec(6, 0, 0), Vec::Constant(5.0), 0.03)});
  const Vec a(-20, 0, 0), b(20, 0, 0);
  EXPECT_NEAR(ph.line_integral(a, b), 10.0 * 0.01 + 10.0 * 0.03, 1e-14);
  EXPECT_NEAR(ph.path_length(a, b), 16.0, 1e-12);  // [-5, 5] u [1, 11]
  EXPECT_NEAR(ph.density_at(Vec(3, 0, 0)), 0.04, 1e-17);
  EXPECT_NEAR(ph.density_at(Vec(-3, 0, 0)), 0.01, 1e-17);
  EXPECT_NEAR(ph.density_at(Vec(10, 0, 0)), 0.03, 1e-17);

  const EllipsoidPhantom apart(
      {make(Vec::Zero(), Vec::Constant(5.0), 1.0), make(Vec(20, 0, 0), Vec::Constant(5.0), 1.0)});
  EXPECT_NEAR(apart.path_length(Vec(-30, 0, 0), Vec(30, 0, 0)), 20.0, 1e-12);
  const EllipsoidPhantom nested({make(Vec::Zero(), Vec::Constant(5.0), 1.0),
                                 make(Vec(1, 0, 0), Vec::Constant(2.0), -0.5),
                                 make(Vec(-1, 0, 0), Vec::Constant(1.0), 2.0)});
  EXPECT_NEAR(nested.path_length(Vec(-30, 0, 0), Vec(30, 0, 0)), 10.0, 1e-12);
  EXPECT_NEAR(nested.line_integral(Vec(-30, 0, 0), Vec(30, 0, 0)), 10.0 - 0.5 * 4.0 + 2.0 * 2.0, 1e-12);
  EXPECT_EQ(EllipsoidPhantom().path_length(a, b), 0.0);
  EXPECT_EQ(EllipsoidPhantom().line_integral(a, b), 0.0);
}

TEST(PhantomChord, ChordsListsParametersInTableOrder) {
  const EllipsoidPhantom ph({make(Vec(6, 0, 0), Vec::Constant(5.0), 0.03),
                             make(Vec(50, 50, 0), Vec::Constant(1.0), 9.0),
                             make(Vec::Zero(), Vec::Constant(5.0), 0.01)});
  std::vector<EllipsoidPhantom::Chord> list{{0.1, 0.2, 7.0}};
  ph.chords(Vec(-20, 0, 0), Vec(20, 0, 0), list);
  ASSERT_EQ(list.size(), 2u);
  EXPECT_NEAR(list[0].t0, 21.0 / 40.0, 1e-15);
  EXPECT_NEAR(list[0].t1, 31.0 / 40.0, 1e-15);
  EXPECT_EQ(list[0].density, 0.03);
  EXPECT_NEAR(list[1].t0, 15.0 / 40.0, 1e-15);
  EXPECT_NEAR(list[1].t1, 25.0 / 40.0, 1e-15);
  EXPECT_EQ(list[1].density, 0.01);
}

TEST(PhantomChord, NonFiniteSegmentThrows) {
  const auto ph = sphere(Vec::Zero(), 1.0, 1.0);
  const double nan = std::numeric_limits<double>::quiet_NaN();
  EXPECT_THROW(ph.line_integral(Vec(nan, 0, 0), Vec(1, 0, 0)), Error);
  EXPECT_THROW(ph.path_length(Vec(0, 0, 0), Vec(INFINITY, 0, 0)), Error);
}

// ---------------------------------------------------------------------------------
// Derivatives of the line integral (header formulas, seed eq. 3.40-3.48)
// ---------------------------------------------------------------------------------

// Unit-frame quantities of one ellipsoid for a segment, computed independently of the class:
// the impact distance d of the line and |q| at both ends. Finite differences are only
// meaningful away from d = 1 (the chord's derivative is unbounded at the silhouette) and away
// from |q| = 1 at an end (the end switches between clipped and free there: a kink).
struct UnitFrame {
  double d, q_a, q_b;
};
UnitFrame unit_frame(const Ellipsoid& e, const Vec& a, const Vec& b) {
  const Eigen::Matrix3d R = rotation_euler_deg(e.rotation_deg.x(), e.rotation_deg.y(), e.rotation_deg.z());
  const Eigen::Matrix3d M = e.semi_axes_mm.cwiseInverse().asDiagonal() * R.transpose();
  const Vec q0 = M * (a - e.center_mm), w = M * (b - a);
  return {q0.cross(w).norm() / w.norm(), q0.norm(), (q0 + w).norm()};
}

bool far_from_kinks(const std::vector<Ellipsoid>& list, const Vec& a, const Vec& b, double margin) {
  for (const Ellipsoid& e : list) {
    const UnitFrame f = unit_frame(e, a, b);
    if (std::abs(f.d - 1.0) < margin || std::abs(f.q_a - 1.0) < margin || std::abs(f.q_b - 1.0) < margin)
      return false;
  }
  return true;
}

// Random segments through rotated, overlapping ellipsoids, many starting or ending inside one
// (clipped ends), random endpoint velocities: the closed form matches Richardson-extrapolated
// central differences of line_integral (the scalar gradient check) to ~1e-10 relative; line_integral_gradient
// returns the line integral bit for bit.
TEST(PhantomDerivative, MatchesFiniteDifferences) {
  const std::vector<Ellipsoid> list{make(Vec(1, -2, 3), Vec(9, 5, 7), 0.02, Vec(30, -20, 75)),
                                    make(Vec(-3, 1, 0), Vec(4, 6, 3), -0.01, Vec(-50, 10, 5)),
                                    make(Vec(4, 3, -2), Vec(2.5, 2.5, 6), 0.05, Vec(0, 80, -35))};
  const EllipsoidPhantom ph(list);
  std::mt19937_64 rng(7);
  std::uniform_real_distribution<double> U(-1.0, 1.0);
  const auto rvec = [&](double s) { return Vec(s * U(rng), s * U(rng), s * U(rng)); };
  int checked = 0, clipped = 0;
  double worst = 0.0;
  for (int n = 0; n < 800; ++n) {
    const Vec p = rvec(6.0);
    const Vec dir = rvec(1.0).normalized();
    // Half of the segments end inside the phantom (short arms), half run through it.
    const double arm_a = n % 2 ? 30.0 : 2.0 + 6.0 * (U(rng) + 1.0), arm_b = 30.0 + 10.0 * U(rng);
    const Vec a = p - arm_a * dir, b = p + arm_b * dir;
    if (!far_from_kinks(list, a, b, 0.05)) continue;
    const Vec da = rvec(1.0), db = rvec(1.0);
    Vec ga, gb;
    const double u = ph.line_integral_gradient(a, b, ga, gb);
    ASSERT_EQ(u, ph.line_integral(a, b)) << "ray " << n;  // bit-identical
    const double got = ph.line_integral_derivative(a, b, da, db);
    EXPECT_EQ(got, ga.dot(da) + gb.dot(db));
    // U(l) = line_integral(a + l da, b + l db) at l = 0 (core/gradient_check.h), relative to the
    // numeric derivative floored at 0.05: the derivative of a chord under O(1) velocities is at
    // most ~ max density * few.
    GradientCheckOptions options;
    options.label = "ray " + std::to_string(n);
    options.names = {"l"};
    options.scale_floor = 0.05;
    const GradientCheckReport report = check_scalar_gradient(
        [&](const std::vector<double>& l) { return ph.line_integral(a + l[0] * da, b + l[0] * db); }, {0.0},
        {1e-3}, {got}, options);
    const double err = report.param(0).rel_rms;
    EXPECT_TRUE(err < 1e-8) << "closed form " << got << "\n" << report.to_string();
    worst = std::max(worst, err);
    ++checked;
    if (ph.density_at(a) != 0.0) ++clipped;
  }
  std::printf("segments checked %d (start inside %d), worst relative error %.3g\n", checked, clipped, worst);
  EXPECT_GT(checked, 400);
  EXPECT_GT(clipped, 50);
}

// Closed forms on a sphere of radius r: a ray at impact y has U = 2 mu sqrt(r^2 - y^2), so
// dU/dy = -2 mu y / sqrt(r^2 - y^2); moving it along itself changes nothing; a segment from the
// centre to beyond the surface has U = mu r: its start (inside, so t0 is clipped at 0 and
// moves only through |b - a|) moving along the ray gives -mu, its free end gives 0.
TEST(PhantomDerivative, SphereClosedForms) {
  const double r = 5.0, mu = 0.031;
  const auto ph = sphere(Vec(1, 2, 3), r, mu);
  const Vec c(1, 2, 3), ey = Vec::UnitY(), ex = Vec::UnitX();
  for (double y : {0.0, 1.0, -2.5, 4.0, 4.9, -4.999}) {
    const Vec a = c + Vec(-20, y, 0), b = c + Vec(25, y, 0);
    const double want = -2.0 * mu * y / std::sqrt(r * r - y * y);
    // Rounding of y (c.y + y - c.y, ~4e-16) is amplified by r^2 / (r^2 - y^2) near the edge.
    const double tol = 1e-14 * (1 + std::abs(want)) * r * r / (r * r - y * y);
    EXPECT_NEAR(ph.line_integral_derivative(a, b, ey, ey), want, tol) << y;
    EXPECT_NEAR(ph.line_integral_derivative(a, b, ex, ex), 0.0, 1e-15) << y;
    // Only one end moving: the same impact change at the sphere is 20/45 of that of b (or a).
    EXPECT_NEAR(ph.line_integral_derivative(a, b, Vec::Zero(), ey), want * 20.0 / 45.0, tol) << y;
  }
  // Start at the centre (inside: t0 clipped), end outside.
  const Vec a = c, b = c + Vec(20, 0, 0);
  EXPECT_NEAR(ph.line_integral(a, b), mu * r, 1e-15);
  EXPECT_NEAR(ph.line_integral_derivative(a, b, ex, Vec::Zero()), -mu, 1e-15);
  EXPECT_NEAR(ph.line_integral_derivative(a, b, Vec::Zero(), ex), 0.0, 1e-16);
  EXPECT_NEAR(ph.line_integral_derivative(a, b, ey, Vec::Zero()), 0.0, 1e-16);  // y = 0 is a stationary point
  // Both ends inside: U = mu |b - a|, and dU = mu u.(db - da).
  const Vec a2 = c + Vec(-1, 1, 0.5), b2 = c + Vec(2, -1, 1);
  const Vec u = (b2 - a2).normalized();
  EXPECT_NEAR(ph.line_integral_derivative(a2, b2, ey, ex), mu * u.dot(ex - ey), 1e-16);
}

// Stiff: exactly tangent rays have an empty chord and derivative exactly 0; near-tangent rays
// give finite derivatives that match the closed form while 1 - d^2 carries digits, and never
// exceed the documented cap 2 mu / sqrt(kTangentFloor) (header) below that. Also the
// extremely short and long segments of NearTangentNoNan: no trap, finite gradients.
TEST(PhantomDerivative, TangentRaysFiniteAndBounded) {
  test::FpTrap trap;
  const double mu = 0.5;
  const double cap = 2.0 * mu / std::sqrt(EllipsoidPhantom::kTangentFloor);
  for (double r : {1.0, 8.0, 0.1}) {
    const auto ph = sphere(Vec::Zero(), r, mu);
    std::vector<double> impacts{1.0, std::nextafter(1.0, 2.0), std::nextafter(1.0, 0.0)};
    for (int k = 1; k <= 17; ++k) impacts.push_back(1.0 - std::pow(10.0, -k));
    for (double d : impacts) {
      const Vec a(-1000.0, d * r, 0.0), b(500.0, d * r, 0.0);
      Vec ga, gb;
      const double u = ph.line_integral_gradient(a, b, ga, gb);
      ASSERT_TRUE(ga.allFinite() && gb.allFinite() && std::isfinite(u)) << "d = " << d;
      const double dy = (ga + gb).y();  // both ends moving along y: the ray's impact changes
      EXPECT_TRUE(std::abs(dy) <= cap * (1.0 + 1e-12)) << "r " << r << " d = 1 - " << 1.0 - d << ": " << dy;
      if (!(d < 1.0)) {
        EXPECT_EQ(u, 0.0);
        EXPECT_EQ(ga, Vec::Zero());
        EXPECT_EQ(gb, Vec::Zero());
        continue;
      }
      const long double dl = d, one = 1.0L;
      const long double want = -2.0L * mu * dl / std::sqrt((one - dl) * (one + dl));
      // 1 - d carries ~1e-16 / (1 - d) relative error from rounding d; keep to digits above it.
      if ((1.0 - d) * (1.0 + d) > 1e3 * EllipsoidPhantom::kTangentFloor) {
        EXPECT_NEAR(dy, static_cast<double>(want), 1e-14 * std::abs(static_cast<double>(want)) / (1.0 - d))
            << "r " << r << " d = 1 - " << 1.0 - d;
      }
    }
  }
  const EllipsoidPhantom e({make(Vec::Zero(), Vec(2.0, 1.0, 0.5), 1.0)});
  Vec ga, gb;
  EXPECT_EQ(e.line_integral_gradient(Vec(-5, 1.0, 0), Vec(5, 1.0, 0), ga, gb), 0.0);
  EXPECT_EQ(ga, Vec::Zero());
  EXPECT_EQ(gb, Vec::Zero());
  // A 1e-300 mm segment inside: U = mu L, and the only derivative is that of L: -mu u, +mu u.
  EXPECT_NEAR(e.line_integral_gradient(Vec(0, 0, 0), Vec(1e-300, 0, 0), ga, gb), 1e-300, 1e-314);
  EXPECT_NEAR(ga.x(), -1.0, 1e-15);
  EXPECT_NEAR(gb.x(), 1.0, 1e-15);
  EXPECT_TRUE(ga.allFinite() && gb.allFinite());
  // A 2e300 mm segment: finite, no trap (its 3.5 mm chord is below the resolution of t).
  e.line_integral_gradient(Vec(-1e300, 0.5, 0), Vec(1e300, 0.5, 0), ga, gb);
  EXPECT_TRUE(ga.allFinite() && gb.allFinite());
}

// ---------------------------------------------------------------------------------
// Point queries, bounding box, validation
// ---------------------------------------------------------------------------------

TEST(Phantom, DensityAtInsideOutsideBoundary) {
  const EllipsoidPhantom ph({make(Vec(1, 2, 3), Vec(4, 2, 1), 0.02, Vec(0, 0, 90))});
  EXPECT_EQ(ph.density_at(Vec(1, 2, 3)), 0.02);
  EXPECT_EQ(ph.density_at(Vec(1, 5.9, 3)), 0.02);  // 4 mm axis along y after rz = 90
  EXPECT_EQ(ph.density_at(Vec(1, 6.1, 3)), 0.0);
  EXPECT_EQ(ph.density_at(Vec(2.9, 2, 3)), 0.02);
  EXPECT_EQ(ph.density_at(Vec(3.1, 2, 3)), 0.0);
  EXPECT_EQ(ph.density_at(Vec(1, 2, 4.0)), 0.02);  // boundary counts as inside
  EXPECT_EQ(ph.density_at(Vec(1, 2, 4.0000001)), 0.0);
}

TEST(Phantom, BoundingBoxIsExactForRotatedEllipsoids) {
  const Vec c(5, -3, 2), semi(9, 3, 1.5), rot(25, 40, -70);
  const EllipsoidPhantom ph({make(c, semi, 1.0, rot), make(Vec(-30, 0, 0), Vec::Constant(1.0), 1.0)});
  const auto [lo, hi] = ph.bounding_box();
  const Eigen::Matrix3d R = rotation_euler_deg(rot.x(), rot.y(), rot.z());
  // Surface points R diag(semi) u for unit u: their extreme world coordinates approach the box.
  Vec smax = Vec::Constant(-1e300), smin = Vec::Constant(1e300);
  const int n = 400;
  for (int i = 0; i <= n; ++i) {
    const double th = kPi * i / n;
    for (int j = 0; j < 2 * n; ++j) {
      const double ph_ = kPi * j / n;
      const Vec u(std::sin(th) * std::cos(ph_), std::sin(th) * std::sin(ph_), std::cos(th));
      const Vec p = c + R * semi.cwiseProduct(u);
      smax = smax.cwiseMax(p);
      smin = smin.cwiseMin(p);
    }
  }
  for (int a = 0; a < 3; ++a) {
    EXPECT_GE(hi[a], smax[a] - 1e-12);
    EXPECT_NEAR(hi[a], smax[a], 1e-3);
  }
  EXPECT_NEAR(lo.x(), -31.0, 1e-12);  // the unit sphere at x = -30
  EXPECT_LE(lo.y(), smin.y() + 1e-12);
  EXPECT_NEAR(lo.y(), smin.y(), 1e-3);
  EXPECT_NEAR(lo.z(), smin.z(), 1e-3);
  const auto [zlo, zhi] = EllipsoidPhantom().bounding_box();
  EXPECT_EQ(zlo, Vec::Zero());
  EXPECT_EQ(zhi, Vec::Zero());
}

std::string error_of(const std::vector<Ellipsoid>& list, const std::string& what) {
  try {
    EllipsoidPhantom ph(list, what);
  } catch (const Error& e) {
    return e.what();
  }
  return "";
}

TEST(Phantom, BadEllipsoidsThrowNamingTheIndex) {
  std::vector<Ellipsoid> ok{make(Vec::Zero(), Vec::Ones(), 1.0), make(Vec::Ones(), Vec::Ones(), 1.0),
                            make(Vec::Zero(), Vec(1, 2, 3), 1.0)};
  EXPECT_EQ(error_of(ok, "scene.json"), "");
  const double nan = std::numeric_limits<double>::quiet_NaN();
  auto with = [&](auto change) {
    auto list = ok;
    change(list[2]);
    return error_of(list, "scene.json: volume.phantom");
  };
  for (const std::string& msg : {with([](Ellipsoid& e) { e.semi_axes_mm.y() = 0.0; }),
                                 with([](Ellipsoid& e) { e.semi_axes_mm.z() = -1.0; }),
                                 with([&](Ellipsoid& e) { e.semi_axes_mm.x() = nan; }),
                                 with([](Ellipsoid& e) { e.semi_axes_mm.x() = INFINITY; }),
                                 with([](Ellipsoid& e) { e.semi_axes_mm.x() = 1e-320; }),
                                 with([&](Ellipsoid& e) { e.center_mm.x() = nan; }),
                                 with([](Ellipsoid& e) { e.rotation_deg.z() = -INFINITY; }),
                                 with([&](Ellipsoid& e) { e.density_per_mm = nan; })}) {
    EXPECT_NE(msg.find("scene.json: volume.phantom"), std::string::npos) << msg;
    EXPECT_NE(msg.find("ellipsoids[2]"), std::string::npos) << msg;
  }
  EXPECT_THROW(EllipsoidPhantom::shepp_logan_3d(0.0), Error);
  EXPECT_THROW(EllipsoidPhantom::shepp_logan_3d(-1.0), Error);
  EXPECT_THROW(EllipsoidPhantom::shepp_logan_3d(100.0, nan), Error);
}

// ---------------------------------------------------------------------------------
// Shepp-Logan (Kak & Slaney 3-D table)
// ---------------------------------------------------------------------------------

TEST(SheppLogan, TableAndScaling) {
  const auto ph = EllipsoidPhantom::shepp_logan_3d(100.0, 0.02);
  ASSERT_EQ(ph.ellipsoids().size(), 10u);
  const auto& e = ph.ellipsoids();
  EXPECT_EQ(e[0].semi_axes_mm, Vec(69.0, 92.0, 90.0));
  EXPECT_DOUBLE_EQ(e[0].density_per_mm, 0.04);
  EXPECT_DOUBLE_EQ(e[1].density_per_mm, -0.98 * 0.02);
  EXPECT_EQ(e[2].rotation_deg, Vec(0, 0, 108));
  EXPECT_EQ(e[8].center_mm, Vec(6.0, -10.5, 62.5));
  // Centre: skull + brain = (2 - 0.98) x 0.02 (water-like).
  EXPECT_NEAR(ph.density_at(Vec::Zero()), 1.02 * 0.02, 1e-15);
  // Outside the skull, inside the skull shell only, inside a ventricle (c at (-22, 0, -25)).
  EXPECT_EQ(ph.density_at(Vec(0, 0, 95)), 0.0);
  EXPECT_NEAR(ph.density_at(Vec(0, 0, 89)), 0.04, 1e-15);
  EXPECT_NEAR(ph.density_at(Vec(-22, 0, -25)), (2.0 - 0.98 - 0.02) * 0.02, 1e-15);
  const auto [lo, hi] = ph.bounding_box();
  EXPECT_LT((hi - Vec(69, 92, 90)).cwiseAbs().maxCoeff(), 1e-12);
  EXPECT_LT((lo + Vec(69, 92, 90)).cwiseAbs().maxCoeff(), 1e-12);
  // density_scale multiplies, scale_mm scales lengths: integrals scale with their product.
  const auto half = EllipsoidPhantom::shepp_logan_3d(50.0, 0.01);
  EXPECT_NEAR(half.line_integral(Vec(-75, 0, -12.5), Vec(75, 0, -12.5)),
              0.25 * ph.line_integral(Vec(-150, 0, -25), Vec(150, 0, -25)), 1e-15);
}

TEST(SheppLogan, CentralRayIntegralsByHand) {
  const double S = 100.0, k = 0.02;
  const auto ph = EllipsoidPhantom::shepp_logan_3d(S, k);
  // (1) Ray along y at x = 0, z = -0.25 (unit cube): crosses a and b off-centre in z, and
  //     e and f through their centres along their B axes; c (x in [-0.418, -0.022]) and d
  //     (x in [0.078, 0.362]) are missed, g-j are off in x or z.
  const double za = 0.25 / 0.9, zb = 0.25 / 0.88;
  const double ray_y = 2.0 * (2 * 0.92 * std::sqrt(1 - za * za)) -
                       0.98 * (2 * 0.874 * std::sqrt(1 - zb * zb)) + 0.02 * (2 * 0.25) + 0.02 * (2 * 0.046);
  EXPECT_NEAR(ph.line_integral(Vec(0, -1.5 * S, -0.25 * S), Vec(0, 1.5 * S, -0.25 * S)), S * k * ray_y,
              1e-14);
  // By hand from the table: 2 x 1.767587 - 0.98 x 1.675978 + 0.01 + 0.00184 = 1.904557.
  EXPECT_NEAR(ray_y, 1.904557, 2e-6);

  // (2) Ray along x at y = 0, z = -0.25: crosses c and d through their centres. A line
  //     through the centre along x has length 2 / |diag(1/A, 1/B) Rz(beta)^T e_x|
  //     = 2 / sqrt((cos beta / A)^2 + (sin beta / B)^2).
  auto through = [](double A, double B, double beta_deg) {
    const double cb = std::cos(beta_deg * kDegToRad), sb = std::sin(beta_deg * kDegToRad);
    return 2.0 / std::sqrt((cb / A) * (cb / A) + (sb / B) * (sb / B));
  };
  const double ray_x = 2.0 * (2 * 0.69 * std::sqrt(1 - za * za)) -
                       0.98 * (2 * 0.6624 * std::sqrt(1 - zb * zb)) - 0.02 * through(0.41, 0.16, 108.0) -
                       0.02 * through(0.31, 0.11, 72.0);
  EXPECT_NEAR(ph.line_integral(Vec(-1.5 * S, 0, -0.25 * S), Vec(1.5 * S, 0, -0.25 * S)), S * k * ray_x,
              1e-14);
  // By hand: 2 x 1.325691 - 0.98 x 1.270215 - 0.02 x (0.333795 + 0.229799) = 1.395299.
  EXPECT_NEAR(ray_x, 1.395299, 2e-6);

  // (3) The z axis: only a and b, through their centres: 2 x 1.8 - 0.98 x 1.76.
  EXPECT_NEAR(ph.line_integral(Vec(0, 0, -1.5 * S), Vec(0, 0, 1.5 * S)), S * k * (3.6 - 0.98 * 1.76), 1e-14);
  EXPECT_NEAR(ph.path_length(Vec(0, 0, -1.5 * S), Vec(0, 0, 1.5 * S)), 180.0, 1e-12);
}

// ---------------------------------------------------------------------------------
// Voxelisation
// ---------------------------------------------------------------------------------

double mass(const Volume& v) {
  const double sum = std::accumulate(v.data.begin(), v.data.end(), 0.0);
  return sum * v.spacing_mm.prod();
}

TEST(Voxelize, GeometryAndMetadata) {
  const auto ph = sphere(Vec::Zero(), 5.0, 0.02);
  const Volume v = voxelize(ph, {8, 6, 4}, Vec(-8, -6, -4), Vec(8, 9, 4), 2);
  EXPECT_EQ(v.dims, (std::array<int64_t, 3>{8, 6, 4}));
  EXPECT_EQ(v.spacing_mm, Vec(2.0, 2.5, 2.0));
  EXPECT_EQ(v.origin_mm, Vec(-7.0, -4.75, -3.0));
  EXPECT_EQ(v.direction, Eigen::Matrix3d::Identity());
  EXPECT_EQ(v.format, "phantom");
  EXPECT_EQ(v.stored_type, "float32");
  EXPECT_EQ(v.data.size(), 8u * 6u * 4u);
}

TEST(Voxelize, SphereMassConvergesToExact) {
  const double r = 10.0, mu = 0.02;
  const double exact = 4.0 / 3.0 * kPi * r * r * r * mu;
  // Off-centre so the sphere does not sit symmetrically on the lattice.
  const auto ph = sphere(Vec(0.37, -0.21, 0.13), r, mu);
  const Vec lo = Vec::Constant(-12.0), hi = Vec::Constant(12.0);
  const double coarse = std::abs(mass(voxelize(ph, {12, 12, 12}, lo, hi, 1)) / exact - 1.0);
  const double medium = std::abs(mass(voxelize(ph, {24, 24, 24}, lo, hi, 2)) / exact - 1.0);
  const Volume fine_vol = voxelize(ph, {48, 48, 48}, lo, hi, 4);
  const double fine = std::abs(mass(fine_vol) / exact - 1.0);
  EXPECT_LT(fine, 1e-3);
  EXPECT_LT(medium, coarse);
  EXPECT_LT(fine, medium);
  // Interior voxels are exactly mu, far outside exactly 0.
  EXPECT_NEAR(fine_vol.at(24, 24, 24), mu, 1e-9);
  EXPECT_EQ(fine_vol.at(0, 0, 0), 0.0f);
  // All values within [0, mu].
  for (float x : fine_vol.data) {
    EXPECT_GE(x, 0.0f);
    EXPECT_LE(x, static_cast<float>(mu) * (1 + 1e-6f));
  }
}

// Along i the chords are integrated exactly: a slab-like ellipsoid (huge in y and z) gives
// the exact partial-volume fraction in the two boundary voxels, even without supersampling.
TEST(Voxelize, ExactAlongRows) {
  const EllipsoidPhantom ph({make(Vec(0.3, 0, 0), Vec(2.45, 1e6, 1e6), 1.0)});
  const Volume v = voxelize(ph, {10, 2, 2}, Vec(-5, -1, -1), Vec(5, 1, 1), 1);
  // Slab x in [-2.15, 2.75]; voxel i covers [-5 + i, -4 + i].
  const std::vector<double> want{0, 0, 0.15, 1, 1, 1, 1, 0.75, 0, 0};
  for (int64_t j = 0; j < 2; ++j)
    for (int64_t k = 0; k < 2; ++k)
      for (int64_t i = 0; i < 10; ++i) EXPECT_NEAR(v.at(i, j, k), want[static_cast<size_t>(i)], 1e-6) << i;
}

TEST(Voxelize, DeterministicAndMatchesLineIntegral) {
  const auto ph = EllipsoidPhantom::shepp_logan_3d(100.0, 0.02);
  const Vec lo(-100, -100, -100), hi(100, 100, 100);
  const Volume a = voxelize(ph, {40, 40, 40}, lo, hi, 1);
  const Volume b = voxelize(ph, {40, 40, 40}, lo, hi, 1);
  EXPECT_EQ(a.data, b.data);
  // With supersampling 1 a row's sum times dx is the line integral along its centre line.
  for (int64_t j : {5, 20, 27}) {
    for (int64_t k : {12, 20, 33}) {
      double sum = 0;
      for (int64_t i = 0; i < 40; ++i) sum += a.at(i, j, k);
      const Vec c = a.origin_mm + Vec(0, j * a.spacing_mm.y(), k * a.spacing_mm.z());
      EXPECT_NEAR(sum * a.spacing_mm.x(), ph.line_integral(Vec(-100, c.y(), c.z()), Vec(100, c.y(), c.z())),
                  1e-5);
    }
  }
}

TEST(Voxelize, BadInputsThrow) {
  const auto ph = sphere(Vec::Zero(), 5.0, 0.02);
  const Vec lo = Vec::Constant(-8), hi = Vec::Constant(8);
  EXPECT_THROW(voxelize(ph, {0, 4, 4}, lo, hi, 1), Error);
  EXPECT_THROW(voxelize(ph, {4, -1, 4}, lo, hi, 1), Error);
  EXPECT_THROW(voxelize(ph, {4, 4, 4}, hi, lo, 1), Error);
  EXPECT_THROW(voxelize(ph, {4, 4, 4}, Vec(-8, 8, -8), hi, 1), Error);
  EXPECT_THROW(voxelize(ph, {4, 4, 4}, Vec(-8, -8, -INFINITY), hi, 1), Error);
  EXPECT_THROW(voxelize(ph, {4, 4, 4}, Vec::Constant(-1e308), Vec::Constant(1e308), 1), Error);
  EXPECT_THROW(voxelize(ph, {4, 4, 4}, lo, hi, 0), Error);
  EXPECT_THROW(voxelize(ph, {4, 4, 4}, lo, hi, 65), Error);
  try {
    voxelize(ph, {4, 4, 0}, lo, hi, 1);
    FAIL();
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("voxels[2]"), std::string::npos) << e.what();
  }
}

}  // namespace
}  // namespace drrlab
