// Tests for src/imaging_model: euler and quaternion rotations against Eigen and the
// closed forms of the seed, gimbal-lock and quaternion stiff cases, poses (p_ct = R (p_w - c)
// + c + t), flat-panel pixel centres and the pinhole -> flat-panel conversion.
// Every tolerance comparison is written as EXPECT_TRUE(err < tol) so that a NaN fails.
#include "core/imaging_model.h"

#include <gtest/gtest.h>

#include <cmath>
#include <functional>
#include <limits>
#include <random>
#include <string>
#include <vector>

#include "core/error.h"
#include "core/gradient_check.h"
#include "tests/test_util.h"

namespace drrlab {
namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();
constexpr double kInf = std::numeric_limits<double>::infinity();

using test::expect_error;  // one-line drrlab::Error containing every needle (tests/test_util.h)
using test::random_rotation;

// The quaternion matrix entries 1 - 2 (j^2 + k^2), 2 (i j - s k), ... of a normalised q carry
// a few ulps of 1 (Eigen's own toRotationMatrix shows R^T R - I up to ~1.7e-15 on random q),
// so orthonormality and agreement with Eigen are checked to 4e-15.
constexpr double kQuatTol = 4e-15;
// Scaling q by a non-power of two rounds each component (0.5 ulp), which moves the entries
// of R by up to ~6 ulps of 1 (measured max 1.33e-15 over random q); 2e-15 is the bound.
constexpr double kScaleTol = 2e-15;

double max_abs(const Mat3& m) { return m.cwiseAbs().maxCoeff(); }
double orthonormality_error(const Mat3& R) { return max_abs(R.transpose() * R - Mat3::Identity()); }

// Rz(rz) Ry(ry) Rx(rx) from Eigen's angle-axis rotations, angles in degrees.
Mat3 eigen_euler(double rx, double ry, double rz) {
  return (Eigen::AngleAxisd(rz * kDegToRad, Vec3::UnitZ()) *
          Eigen::AngleAxisd(ry * kDegToRad, Vec3::UnitY()) * Eigen::AngleAxisd(rx * kDegToRad, Vec3::UnitX()))
      .toRotationMatrix();
}

// Seed eq. 2.6 written out independently of the library.
Mat3 seed_eq_2_6(double rx, double ry, double rz) {
  const double a = rx * kDegToRad, b = ry * kDegToRad, g = rz * kDegToRad;
  const double sa = std::sin(a), ca = std::cos(a), sb = std::sin(b), cb = std::cos(b), sg = std::sin(g),
               cg = std::cos(g);
  Mat3 R;
  R(0, 0) = cg * cb;
  R(0, 1) = cg * sb * sa - sg * ca;
  R(0, 2) = cg * sb * ca + sg * sa;
  R(1, 0) = sg * cb;
  R(1, 1) = sg * sb * sa + cg * ca;
  R(1, 2) = sg * sb * ca - cg * sa;
  R(2, 0) = -sb;
  R(2, 1) = cb * sa;
  R(2, 2) = cb * ca;
  return R;
}

Mat3 eigen_quaternion(double s, double i, double j, double k) {
  return Eigen::Quaterniond(s, i, j, k).normalized().toRotationMatrix();
}

// ---------------------------------------------------------------------------------
// Euler rotations
// ---------------------------------------------------------------------------------

TEST(RotationEuler, MatchesEigenAngleAxisProduct) {
  std::mt19937_64 rng(1);
  std::uniform_real_distribution<double> angle(-360.0, 360.0);
  for (int n = 0; n < 2000; ++n) {
    const double rx = angle(rng), ry = angle(rng), rz = angle(rng);
    const Mat3 R = rotation_euler_deg(rx, ry, rz);
    const double err = max_abs(R - eigen_euler(rx, ry, rz));
    EXPECT_TRUE(err < 1e-15) << rx << " " << ry << " " << rz << " err " << err;
    EXPECT_TRUE(orthonormality_error(R) < 1e-15) << orthonormality_error(R);
    EXPECT_TRUE(std::abs(R.determinant() - 1.0) < 1e-15) << R.determinant();
  }
}

TEST(RotationEuler, SingleAxesFollowTheRightHandRule) {
  // Rx(90) takes y to z, Ry(90) takes z to x, Rz(90) takes x to y.
  EXPECT_EQ(rotation_euler_deg(90, 0, 0) * Vec3::UnitY(), Vec3::UnitZ());
  EXPECT_EQ(rotation_euler_deg(0, 90, 0) * Vec3::UnitZ(), Vec3::UnitX());
  EXPECT_EQ(rotation_euler_deg(0, 0, 90) * Vec3::UnitX(), Vec3::UnitY());
  // Order: R = Rz Ry Rx (x applied first).
  const Mat3 R = rotation_euler_deg(90, 0, 90);
  EXPECT_EQ(R, rotation_euler_deg(0, 0, 90) * rotation_euler_deg(90, 0, 0));
  EXPECT_NE(R, rotation_euler_deg(90, 0, 0) * rotation_euler_deg(0, 0, 90));
}

TEST(RotationEuler, MatchesSeedClosedFormElementByElement) {
  std::mt19937_64 rng(2);
  std::uniform_real_distribution<double> angle(-180.0, 180.0);
  for (int n = 0; n < 2000; ++n) {
    const double rx = angle(rng), ry = angle(rng), rz = angle(rng);
    const Mat3 R = rotation_euler_deg(rx, ry, rz);
    const Mat3 S = seed_eq_2_6(rx, ry, rz);
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < 3; ++b) {
        const double err = std::abs(R(a, b) - S(a, b));
        EXPECT_TRUE(err < 1e-15) << "R(" << a << "," << b << ") at " << rx << " " << ry << " " << rz;
      }
  }
}

TEST(RotationEuler, ExactAtMultiplesOf90Degrees) {
  const double angles[] = {-720, -450, -360, -270, -180, -90, 0, 90, 180, 270, 360, 450, 720, 900};
  for (double rx : angles)
    for (double ry : angles)
      for (double rz : angles) {
        const Mat3 R = rotation_euler_deg(rx, ry, rz);
        const Mat3 ref = eigen_euler(rx, ry, rz);
        for (int a = 0; a < 3; ++a)
          for (int b = 0; b < 3; ++b) {
            const double x = R(a, b);
            EXPECT_TRUE(x == 0.0 || x == 1.0 || x == -1.0) << rx << " " << ry << " " << rz << ": " << x;
            EXPECT_EQ(x, std::round(ref(a, b))) << rx << " " << ry << " " << rz;
          }
        EXPECT_EQ(R.transpose() * R, Mat3::Identity());
        EXPECT_EQ(R.determinant(), 1.0);
      }
  // Negative zero angles behave like zero.
  EXPECT_EQ(rotation_euler_deg(-0.0, -0.0, -0.0), Mat3::Identity());
}

TEST(RotationEuler, GimbalLockStiffCasesStayOrthonormal) {
  test::FpTrap trap;
  const double offsets[] = {0.0, 1e-8, -1e-8, 1e-4, -1e-4};
  const double others[] = {0.0, 17.0, -33.5, 90.0, 180.0, 123.456};
  for (double base : {90.0, -90.0})
    for (double off : offsets)
      for (double rx : others)
        for (double rz : others) {
          const double ry = base + off;
          const Mat3 R = rotation_euler_deg(rx, ry, rz);
          ASSERT_TRUE(R.allFinite()) << rx << " " << ry << " " << rz;
          EXPECT_TRUE(orthonormality_error(R) < 1e-15) << ry << ": " << orthonormality_error(R);
          EXPECT_TRUE(std::abs(R.determinant() - 1.0) < 1e-15) << R.determinant();
          EXPECT_TRUE(max_abs(R - eigen_euler(rx, ry, rz)) < 1e-15) << rx << " " << ry << " " << rz;
          // At the lock R(2,0) = -sin(ry) = -+1.
          if (off == 0.0) {
            EXPECT_EQ(R(2, 0), -base / 90.0);
          }
        }
}

TEST(RotationEuler, GimbalLockOnlyDependsOnRxMinusRzAtPlus90) {
  // At ry = +90 deg, Rz(g) Ry(90) Rx(a) depends on a - g only (one degree of freedom lost).
  const Mat3 A = rotation_euler_deg(30, 90, 10);
  const Mat3 B = rotation_euler_deg(50, 90, 30);
  EXPECT_TRUE(max_abs(A - B) < 1e-15) << max_abs(A - B);
  // At ry = -90 deg, on a + g.
  const Mat3 C = rotation_euler_deg(30, -90, 10);
  const Mat3 D = rotation_euler_deg(10, -90, 30);
  EXPECT_TRUE(max_abs(C - D) < 1e-15) << max_abs(C - D);
}

// ---------------------------------------------------------------------------------
// Quaternion rotations
// ---------------------------------------------------------------------------------

TEST(Reparameterize, RoundTripsEveryParameterizationAndCentre) {
  // The same T_ct_w in euler and quaternion form about another centre, and back, for random poses.
  std::mt19937_64 rng(11);
  std::uniform_real_distribution<double> u(-1, 1);
  for (int n = 0; n < 200; ++n) {
    const Pose p =
        test::euler_pose({40 * u(rng), 40 * u(rng), 40 * u(rng), 170 * u(rng), 85 * u(rng), 170 * u(rng)},
                         Vec3(30 * u(rng), 30 * u(rng), 30 * u(rng)));
    const Vec3 c(100 * u(rng), 100 * u(rng), 100 * u(rng));
    const Pose q = reparameterize(p, PoseParameterization::Quaternion, c);
    EXPECT_GE(q.values[3], 0.0);
    EXPECT_EQ(q.center_w_mm, c);
    const Pose e = reparameterize(q, PoseParameterization::Euler, p.center_w_mm);
    EXPECT_LT((q.T_ct_w().matrix() - p.T_ct_w().matrix()).norm(), 1e-11);
    for (int k = 0; k < 6; ++k) EXPECT_NEAR(e.values[k], p.values[k], 1e-9) << k;
  }
}

TEST(Reparameterize, GimbalLockGivesTheSameRotation) {
  // Stiff: ry = +-90 deg, where only rx -+ rz is defined: the rotation is kept, rz = 0.
  for (double ry : {90.0, -90.0}) {
    const Pose p = test::euler_pose({1, 2, 3, 30, ry, 50});
    const Pose e = reparameterize(p, PoseParameterization::Euler, Vec3::Zero());
    EXPECT_EQ(e.values[5], 0.0);
    EXPECT_NEAR(e.values[4], ry, 1e-6);
    EXPECT_LT((e.rotation() - p.rotation()).norm(), 1e-9);
  }
}

TEST(RotationQuaternion, MatchesEigenNormalizedQuaternion) {
  std::mt19937_64 rng(3);
  std::normal_distribution<double> n(0.0, 2.0);
  for (int t = 0; t < 2000; ++t) {
    const double s = n(rng), i = n(rng), j = n(rng), k = n(rng);
    const Mat3 R = rotation_quaternion(s, i, j, k);
    const double err = max_abs(R - eigen_quaternion(s, i, j, k));
    EXPECT_TRUE(err < kQuatTol) << s << " " << i << " " << j << " " << k << " err " << err;
    EXPECT_TRUE(orthonormality_error(R) < kQuatTol) << orthonormality_error(R);
    EXPECT_TRUE(std::abs(R.determinant() - 1.0) < kQuatTol) << R.determinant() - 1.0;
  }
  EXPECT_EQ(rotation_quaternion(1, 0, 0, 0), Mat3::Identity());
  EXPECT_EQ(rotation_quaternion(5, 0, 0, 0), Mat3::Identity());
}

TEST(RotationQuaternion, AgreesWithEulerForAxisRotations) {
  // q = (cos(a/2), sin(a/2) axis).
  for (double deg : {10.0, 45.0, 90.0, 170.0, -60.0}) {
    const double h = 0.5 * deg * kDegToRad;
    const double c = std::cos(h), s = std::sin(h);
    EXPECT_TRUE(max_abs(rotation_quaternion(c, s, 0, 0) - rotation_euler_deg(deg, 0, 0)) < 1e-15);
    EXPECT_TRUE(max_abs(rotation_quaternion(c, 0, s, 0) - rotation_euler_deg(0, deg, 0)) < 1e-15);
    EXPECT_TRUE(max_abs(rotation_quaternion(c, 0, 0, s) - rotation_euler_deg(0, 0, deg)) < 1e-15);
  }
}

TEST(RotationQuaternion, ScaleInvariantFromTinyToHugeNorms) {
  test::FpTrap trap;
  std::mt19937_64 rng(4);
  std::normal_distribution<double> n(0.0, 1.0);
  for (int t = 0; t < 200; ++t) {
    const double s = n(rng), i = n(rng), j = n(rng), k = n(rng);
    const Mat3 R = rotation_quaternion(s, i, j, k);
    for (double scale : {1e-8, 1e8, 1e-200, 1e200, 1e-300, 1e300}) {
      const Mat3 Rs = rotation_quaternion(s * scale, i * scale, j * scale, k * scale);
      ASSERT_TRUE(Rs.allFinite()) << scale;
      const double err = max_abs(Rs - R);
      EXPECT_TRUE(err < kScaleTol) << "scale " << scale << " err " << err;
    }
    // Power-of-two scales are exact: the result is bit-identical.
    for (double scale : {0x1p-900, 0x1p-27, 0x1p27, 0x1p900})
      EXPECT_EQ(rotation_quaternion(s * scale, i * scale, j * scale, k * scale), R) << scale;
  }
}

TEST(RotationQuaternion, ScaledNorm4HasNoUnderflowOrOverflow) {
  test::FpTrap trap;
  for (double scale : {1.0, 1e-8, 1e8, 1e-154, 1e-200, 1e200, 1e-300, 1e300}) {
    const double n1 = scaled_norm4(3 * scale, 4 * scale, 0, 0);
    EXPECT_TRUE(std::abs(n1 / (5 * scale) - 1.0) < 1e-15) << scale << ": " << n1;
    const double n2 = scaled_norm4(scale, -scale, scale, -scale);
    EXPECT_TRUE(std::abs(n2 / (2 * scale) - 1.0) < 1e-15) << scale << ": " << n2;
    const double n3 = scaled_norm4(0, 0, -2 * scale, 0);
    EXPECT_TRUE(std::abs(n3 / (2 * scale) - 1.0) < 1e-15) << scale << ": " << n3;
  }
  // Mixed magnitudes: the tiny components vanish without underflow trouble.
  EXPECT_EQ(scaled_norm4(1e300, 1e-300, 0, 0), 1e300);
  EXPECT_EQ(scaled_norm4(0, 0, 0, 0), 0.0);
  // The largest finite values still give a finite norm.
  const double big = std::numeric_limits<double>::max() / 4;
  const double nb = scaled_norm4(big, big, big, big);
  EXPECT_TRUE(std::isfinite(nb));
  EXPECT_TRUE(std::abs(nb / (2 * big) - 1.0) < 1e-15);
  // Subnormal components.
  const double tiny = std::numeric_limits<double>::denorm_min() * 3;
  const double nt = scaled_norm4(tiny, 0, 0, 0);
  EXPECT_EQ(nt, tiny);
}

TEST(RotationQuaternion, ZeroQuaternionThrows) {
  expect_error([] { rotation_quaternion(0, 0, 0, 0, "poses[3].values"); }, {"zero norm", "poses[3].values"});
  expect_error([] { rotation_quaternion(-0.0, 0, -0.0, 0); }, {"zero norm"});
}

TEST(RotationQuaternion, NonFiniteComponentThrows) {
  expect_error([] { rotation_quaternion(kNaN, 0, 0, 0, "q"); }, {"q", "non-finite"});
  expect_error([] { rotation_quaternion(1, kNaN, 0, 0); }, {"non-finite"});
  expect_error([] { rotation_quaternion(1, 0, kNaN, 0); }, {"non-finite"});
  expect_error([] { rotation_quaternion(1, 0, 0, kNaN); }, {"non-finite"});
  expect_error([] { rotation_quaternion(1, 0, 0, kInf); }, {"non-finite"});
  expect_error([] { rotation_quaternion(-kInf, 0, 0, 0); }, {"non-finite"});
}

TEST(RotationQuaternion, OppositeQuaternionsGiveTheSameRotation) {
  std::mt19937_64 rng(5);
  std::normal_distribution<double> n(0.0, 1.0);
  for (int t = 0; t < 500; ++t) {
    const double s = n(rng), i = n(rng), j = n(rng), k = n(rng);
    // Negation is exact, so the two are bit-identical.
    EXPECT_EQ(rotation_quaternion(s, i, j, k), rotation_quaternion(-s, -i, -j, -k));
  }
}

TEST(RotationQuaternion, NearHalfTurn) {
  test::FpTrap trap;
  std::mt19937_64 rng(6);
  std::normal_distribution<double> n(0.0, 1.0);
  for (int t = 0; t < 200; ++t) {
    const Vec3 axis = Vec3(n(rng), n(rng), n(rng)).normalized();
    const double s = 1e-9;
    const double w = std::sqrt(1.0 - s * s);
    const Mat3 R = rotation_quaternion(s, w * axis.x(), w * axis.y(), w * axis.z());
    ASSERT_TRUE(R.allFinite());
    EXPECT_TRUE(orthonormality_error(R) < kQuatTol) << orthonormality_error(R);
    EXPECT_TRUE(std::abs(R.determinant() - 1.0) < kQuatTol);
    // The rotation by 2 acos(s) (just under 180 deg) about the axis.
    const Mat3 ref = Eigen::AngleAxisd(2.0 * std::acos(s), axis).toRotationMatrix();
    EXPECT_TRUE(max_abs(R - ref) < kQuatTol) << max_abs(R - ref);
    EXPECT_TRUE(max_abs(R - eigen_quaternion(s, w * axis.x(), w * axis.y(), w * axis.z())) < kQuatTol);
    // Close to 2 a a^T - I, the axis is fixed and R is nearly symmetric (antisymmetric part ~ 2 s).
    EXPECT_TRUE((R * axis - axis).norm() < 1e-15);
    const Mat3 half_turn = 2.0 * axis * axis.transpose() - Mat3::Identity();
    EXPECT_TRUE(max_abs(R - half_turn) < 3e-9) << max_abs(R - half_turn);
    const double antisym = max_abs(R - R.transpose());
    EXPECT_TRUE(antisym > 0.0 && antisym < 4.1e-9) << antisym;
  }
  // Exactly 180 deg about z.
  const Mat3 Z = rotation_quaternion(0, 0, 0, 1);
  EXPECT_EQ(Z, rotation_euler_deg(0, 0, 180));
}

// ---------------------------------------------------------------------------------
// Poses
// ---------------------------------------------------------------------------------

using test::euler_pose;
using test::quaternion_pose;

TEST(Pose, TctwMatchesDefinitionOnRandomPoints) {
  std::mt19937_64 rng(7);
  std::uniform_real_distribution<double> mm(-500.0, 500.0), deg(-180.0, 180.0);
  std::normal_distribution<double> n(0.0, 1.0);
  for (int t = 0; t < 200; ++t) {
    const Vec3 c(mm(rng), mm(rng), mm(rng));
    const Vec3 tr(mm(rng), mm(rng), mm(rng));
    const double rx = deg(rng), ry = deg(rng), rz = deg(rng);
    const double s = n(rng), i = n(rng), j = n(rng), k = n(rng);
    const Pose euler = euler_pose({tr.x(), tr.y(), tr.z(), rx, ry, rz}, c);
    const Pose quat = quaternion_pose({tr.x(), tr.y(), tr.z(), s, i, j, k}, c);
    euler.validate("euler");
    quat.validate("quat");
    const Mat3 Re = eigen_euler(rx, ry, rz), Rq = eigen_quaternion(s, i, j, k);
    const Eigen::Isometry3d Te = euler.T_ct_w(), Tq = quat.T_ct_w();
    EXPECT_TRUE(max_abs(euler.rotation() - Re) < 1e-15);
    EXPECT_TRUE(max_abs(quat.rotation() - Rq) < kQuatTol);
    EXPECT_EQ(euler.translation_mm(), tr);
    for (int p = 0; p < 10; ++p) {
      const Vec3 pw(mm(rng), mm(rng), mm(rng));
      const Vec3 want_e = Re * (pw - c) + c + tr;
      const Vec3 want_q = Rq * (pw - c) + c + tr;
      const double err_e = (Te * pw - want_e).norm(), err_q = (Tq * pw - want_q).norm();
      EXPECT_TRUE(err_e < 1e-11) << err_e;
      EXPECT_TRUE(err_q < 1e-11) << err_q;
    }
    // The isometry's inverse maps back.
    const Vec3 pw(mm(rng), mm(rng), mm(rng));
    EXPECT_TRUE((Te.inverse() * (Te * pw) - pw).norm() < 1e-11);
  }
}

TEST(Pose, IdentityPoseIsIdentity) {
  const Pose def;  // euler zeros, centre 0
  EXPECT_EQ(def.T_ct_w().matrix(), Mat4::Identity());
  const Vec3 c(-3.54, -161.32, 260.80);
  const Pose euler = euler_pose({0, 0, 0, 0, 0, 0}, c);
  EXPECT_EQ(euler.T_ct_w().matrix(), Mat4::Identity());
  const Pose quat = quaternion_pose({0, 0, 0, 1, 0, 0, 0}, c);
  EXPECT_EQ(quat.T_ct_w().matrix(), Mat4::Identity());
  const Pose quat_scaled = quaternion_pose({0, 0, 0, 1e-100, 0, 0, 0}, c);
  EXPECT_EQ(quat_scaled.T_ct_w().matrix(), Mat4::Identity());
  const Vec3 p(12.5, -1e3, 7.25);
  EXPECT_EQ(euler.T_ct_w() * p, p);
}

TEST(Pose, RotationCentreIsAFixedPointOfAPureRotation) {
  std::mt19937_64 rng(8);
  std::uniform_real_distribution<double> mm(-1000.0, 1000.0), deg(-180.0, 180.0);
  std::normal_distribution<double> n(0.0, 1.0);
  for (int t = 0; t < 200; ++t) {
    const Vec3 c(mm(rng), mm(rng), mm(rng));
    const Pose euler = euler_pose({0, 0, 0, deg(rng), deg(rng), deg(rng)}, c);
    const Pose quat = quaternion_pose({0, 0, 0, n(rng), n(rng), n(rng), n(rng)}, c);
    const double err_e = (euler.T_ct_w() * c - c).norm(), err_q = (quat.T_ct_w() * c - c).norm();
    EXPECT_TRUE(err_e < 1e-12) << err_e;
    EXPECT_TRUE(err_q < 1e-12) << err_q;
    // Distances to the centre are kept.
    const Vec3 p(mm(rng), mm(rng), mm(rng));
    const double d = (p - c).norm();
    EXPECT_TRUE(std::abs((euler.T_ct_w() * p - c).norm() - d) < 1e-11);
  }
}

TEST(Pose, LargeTranslations) {
  const Vec3 c(100, -200, 300);
  for (const Vec3& tr : {Vec3(1e4, 0, 0), Vec3(0, -1e4, 0), Vec3(0, 0, 1e4), Vec3(1e4, -1e4, 1e4)}) {
    const Pose euler = euler_pose({tr.x(), tr.y(), tr.z(), 0, 0, 0}, c);
    const Pose quat = quaternion_pose({tr.x(), tr.y(), tr.z(), 2, 0, 0, 0}, c);
    for (const Vec3& p : {Vec3(0, 0, 0), Vec3(-3.54, -161.32, 260.8), Vec3(1e4, 1e4, -1e4)}) {
      EXPECT_TRUE((euler.T_ct_w() * p - (p + tr)).norm() < 1e-11);
      EXPECT_TRUE((quat.T_ct_w() * p - (p + tr)).norm() < 1e-11);
    }
    // With a rotation too.
    const Pose rot = euler_pose({tr.x(), tr.y(), tr.z(), 10, -20, 30}, c);
    const Mat3 R = eigen_euler(10, -20, 30);
    const Vec3 p(250, -40, 75);
    const double err = (rot.T_ct_w() * p - (R * (p - c) + c + tr)).norm();
    EXPECT_TRUE(err < 1e-11) << err;
  }
}

TEST(Pose, ValidateRejectsWrongCountsAndNonFiniteValues) {
  expect_error([] { euler_pose({0, 0, 0, 0, 0, 0, 0}, Vec3::Zero()).validate("p"); }, {"p", "6", "7"});
  expect_error([] { euler_pose({0, 0, 0, 0, 0}, Vec3::Zero()).validate("p"); }, {"p", "6", "5"});
  expect_error([] { quaternion_pose({0, 0, 0, 1, 0, 0}, Vec3::Zero()).validate("p"); }, {"p", "7", "6"});
  expect_error([] { euler_pose({}, Vec3::Zero()).validate("p"); }, {"p"});
  expect_error(
      [] {
        euler_pose({0, kNaN, 0, 0, 0, 0}, Vec3::Zero()).validate("p");
      },
      {"p", "values[1]", "finite"});
  expect_error(
      [] {
        euler_pose({0, 0, 0, 0, 0, kInf}, Vec3::Zero()).validate("p");
      },
      {"p", "values[5]", "finite"});
  expect_error(
      [] {
        quaternion_pose({0, 0, 0, 1, 0, kNaN, 0}, Vec3::Zero()).validate("p");
      },
      {"p", "values[5]"});
  expect_error([] { euler_pose({0, 0, 0, 0, 0, 0}, Vec3(0, kNaN, 0)).validate("p"); }, {"p", "center"});
  expect_error(
      [] {
        quaternion_pose({0, 0, 0, 0, 0, 0, 0}, Vec3::Zero()).validate("p");
      },
      {"p", "zero norm"});
  // Valid poses pass.
  euler_pose({1, 2, 3, 90, 90, 90}, Vec3(1, 2, 3)).validate("p");
  quaternion_pose({1, 2, 3, 1e-300, 0, 0, 0}, Vec3(1, 2, 3)).validate("p");
}

TEST(Pose, ParameterNamesAndToString) {
  const Pose euler;
  EXPECT_EQ(euler.parameter_names(), (std::vector<std::string>{"tx", "ty", "tz", "rx", "ry", "rz"}));
  const Pose quat = quaternion_pose({0, 0, 0, 1, 0, 0, 0}, Vec3::Zero());
  EXPECT_EQ(quat.parameter_names(), (std::vector<std::string>{"tx", "ty", "tz", "s", "i", "j", "k"}));
  EXPECT_EQ(euler.to_string(), "euler [0, 0, 0, 0, 0, 0] center [0, 0, 0]");
  EXPECT_EQ(to_string(PoseParameterization::Quaternion), "quaternion");
}

// ---------------------------------------------------------------------------------
// Flat-panel imagers
// ---------------------------------------------------------------------------------

Imager ap_imager(int cols, int rows) {
  Imager im;
  im.name = "ap";
  im.source_w_mm = Vec3(-3.54, -1161.32, 260.80);
  im.center_w_mm = Vec3(-3.54, 338.68, 260.80);
  im.u_w = Vec3(1, 0, 0);
  im.v_w = Vec3(0, 0, -1);
  im.cols = cols;
  im.rows = rows;
  im.du_mm = 1.6;
  im.dv_mm = 0.8;
  return im;
}

TEST(Imager, PixelCenterFormula) {
  for (int cols : {1, 2, 5, 256, 257})
    for (int rows : {1, 3, 4, 255}) {
      const Imager im = ap_imager(cols, rows);
      im.validate("ap");
      // Odd sizes: the middle pixel is the detector centre exactly.
      if (cols % 2 == 1 && rows % 2 == 1) {
        EXPECT_EQ(im.pixel_center_w((cols - 1) / 2, (rows - 1) / 2), im.center_w_mm);
      }
      // Fractional (c, r) = ((nc-1)/2, (nr-1)/2) is the centre for every size.
      EXPECT_EQ(im.pixel_center_w(0.5 * (cols - 1), 0.5 * (rows - 1)), im.center_w_mm);
      const Vec3 p00 =
          im.center_w_mm - 0.5 * (cols - 1) * im.du_mm * im.u_w - 0.5 * (rows - 1) * im.dv_mm * im.v_w;
      EXPECT_TRUE((im.pixel_center_w(0, 0) - p00).norm() < 1e-12);
      for (int c = 0; c < cols; c += std::max(1, cols / 7))
        for (int r = 0; r < rows; r += std::max(1, rows / 7)) {
          const Vec3 want = p00 + c * im.du_mm * im.u_w + r * im.dv_mm * im.v_w;
          EXPECT_TRUE((im.pixel_center_w(c, r) - want).norm() < 1e-12) << c << " " << r;
        }
      // Neighbours are one pitch apart along u and v.
      if (cols > 1) {
        EXPECT_TRUE(std::abs((im.pixel_center_w(1, 0) - im.pixel_center_w(0, 0)).norm() - 1.6) < 1e-12);
      }
      if (rows > 1) {
        EXPECT_TRUE(std::abs((im.pixel_center_w(0, 1) - im.pixel_center_w(0, 0)).norm() - 0.8) < 1e-12);
      }
    }
  // Row 0 is at the top for v = -z: larger rows go down in z.
  const Imager im = ap_imager(256, 256);
  EXPECT_GT(im.pixel_center_w(0, 0).z(), im.pixel_center_w(0, 255).z());
  EXPECT_LT(im.pixel_center_w(0, 0).x(), im.pixel_center_w(255, 0).x());
}

TEST(Imager, ValidateRejectsBadGeometry) {
  {
    Imager im = ap_imager(4, 4);
    im.u_w = Vec3(1.001, 0, 0);
    expect_error([&] { im.validate("imagers[0]"); }, {"imagers[0]", "unit norm"});
  }
  {
    Imager im = ap_imager(4, 4);
    im.v_w = Vec3(0, 0, -1.001);
    expect_error([&] { im.validate("imagers[0]"); }, {"imagers[0]", "unit norm"});
  }
  {
    Imager im = ap_imager(4, 4);
    im.u_w = Vec3(1, 0, 0);
    im.v_w = Vec3(0.01, 0, -std::sqrt(1.0 - 1e-4));  // unit, u.v = 0.01
    expect_error([&] { im.validate("imagers[0]"); }, {"imagers[0]", "orthogonal"});
  }
  {
    Imager im = ap_imager(4, 4);
    im.v_w = im.u_w;
    expect_error([&] { im.validate("x"); }, {"x", "orthogonal"});
  }
  for (auto [c, r] : {std::pair{0, 4}, std::pair{4, 0}, std::pair{-1, 4}, std::pair{65537, 1}}) {
    Imager im = ap_imager(c, r);
    expect_error([&] { im.validate("imagers[1]"); }, {"imagers[1]", "pixels"});
  }
  for (double bad : {0.0, -1.0, kNaN, kInf}) {
    Imager im = ap_imager(4, 4);
    im.du_mm = bad;
    expect_error([&] { im.validate("d"); }, {"d", "spacing"});
    Imager im2 = ap_imager(4, 4);
    im2.dv_mm = bad;
    expect_error([&] { im2.validate("d"); }, {"d", "spacing"});
  }
  {
    Imager im = ap_imager(4, 4);
    im.source_w_mm.y() = kNaN;
    expect_error([&] { im.validate("s"); }, {"s", "source"});
  }
  {
    Imager im = ap_imager(4, 4);
    im.center_w_mm.x() = kNaN;
    expect_error([&] { im.validate("s"); }, {"s", "center"});
  }
  {
    Imager im = ap_imager(4, 4);
    im.u_w.z() = kNaN;
    expect_error([&] { im.validate("s"); }, {"s", "finite"});
  }
  // Within 1e-9 passes.
  Imager ok = ap_imager(4, 4);
  ok.u_w = Vec3(1 + 1e-12, 0, 0);
  ok.validate("ok");
}

// ---------------------------------------------------------------------------------
// Pinhole imagers
// ---------------------------------------------------------------------------------

Mat4 rigid(const Mat3& R, const Vec3& t) {
  Mat4 T = Mat4::Identity();
  T.topLeftCorner<3, 3>() = R;
  T.topRightCorner<3, 1>() = t;
  return T;
}

TEST(Pinhole, PixelsLieAtTheirPointInS) {
  std::mt19937_64 rng(9);
  std::uniform_real_distribution<double> mm(-500.0, 500.0), pitch(0.1, 2.0), fl(100.0, 1500.0);
  std::uniform_int_distribution<int> size(1, 600);
  for (int t = 0; t < 100; ++t) {
    const Mat4 T = rigid(random_rotation(rng), Vec3(mm(rng), mm(rng), mm(rng)));
    const double f = fl(rng), r0 = mm(rng) * 0.5, s0 = mm(rng) * 0.5, du = pitch(rng), dv = pitch(rng);
    const int nc = size(rng), nr = size(rng);
    const Imager im = imager_from_pinhole("lat", f, r0, s0, nc, nr, du, dv, T, "imagers[0]");
    im.validate("imagers[0]");
    EXPECT_EQ(im.name, "lat");
    EXPECT_EQ(im.cols, nc);
    EXPECT_EQ(im.rows, nr);
    EXPECT_EQ(im.du_mm, du);
    EXPECT_EQ(im.dv_mm, dv);
    EXPECT_EQ(im.source_w_mm, Vec3(T.topRightCorner<3, 1>()));
    EXPECT_TRUE((im.u_w - T.block<3, 1>(0, 0)).norm() < 1e-15);
    EXPECT_TRUE((im.v_w - T.block<3, 1>(0, 1)).norm() < 1e-15);
    for (int c : {0, nc / 3, nc - 1})
      for (int r : {0, nr / 2, nr - 1}) {
        const Eigen::Vector4d p_s(c * du - r0, r * dv - s0, f, 1.0);
        const Vec3 want = (T * p_s).head<3>();
        const double err = (im.pixel_center_w(c, r) - want).norm();
        EXPECT_TRUE(err < 1e-12) << c << " " << r << " err " << err;
      }
  }
}

TEST(Pinhole, IdentityFrameGivesTheDetectorPlaneZEqualsF) {
  const Imager im = imager_from_pinhole("s", 1000.0, 10.0, 20.0, 101, 51, 0.5, 0.25, Mat4::Identity(), "s");
  EXPECT_EQ(im.source_w_mm, Vec3::Zero());
  EXPECT_EQ(im.u_w, Vec3::UnitX());
  EXPECT_EQ(im.v_w, Vec3::UnitY());
  EXPECT_EQ(im.pixel_center_w(0, 0), Vec3(-10.0, -20.0, 1000.0));
  EXPECT_EQ(im.pixel_center_w(100, 50), Vec3(50.0 - 10.0, 12.5 - 20.0, 1000.0));
  EXPECT_EQ(im.center_w_mm, Vec3(25.0 - 10.0, 6.25 - 20.0, 1000.0));
}

TEST(Pinhole, RejectsBadFocalLengthAndNonRigidFrames) {
  std::mt19937_64 rng(10);
  const Mat3 R = random_rotation(rng);
  const Mat4 T = rigid(R, Vec3(10, 20, 30));
  auto make = [&](double f, const Mat4& M) {
    return imager_from_pinhole("p", f, 0, 0, 8, 8, 1, 1, M, "imagers[2]");
  };
  make(500, T);  // the valid one
  for (double f : {0.0, -0.0, -1.0, -1e-300, kNaN, kInf})
    expect_error([&] { make(f, T); }, {"imagers[2]", "pinhole.f"});
  expect_error([&] { make(500, rigid(1.01 * R, Vec3::Zero())); }, {"imagers[2]", "rigid"});
  expect_error([&] { make(500, rigid(0.5 * R, Vec3::Zero())); }, {"imagers[2]", "rigid"});
  const Mat3 reflect = R * Eigen::Vector3d(1, 1, -1).asDiagonal();
  ASSERT_TRUE(std::abs(reflect.determinant() + 1.0) < 1e-12);
  expect_error([&] { make(500, rigid(reflect, Vec3::Zero())); }, {"imagers[2]", "rigid"});
  expect_error([&] { make(500, rigid(-Mat3::Identity(), Vec3::Zero())); }, {"imagers[2]", "rigid"});
  Mat3 shear = Mat3::Identity();
  shear(0, 1) = 0.01;
  expect_error([&] { make(500, rigid(shear, Vec3::Zero())); }, {"imagers[2]", "rigid"});
  for (int col = 0; col < 4; ++col) {
    Mat4 M = T;
    M(3, col) += 0.5;
    expect_error([&] { make(500, M); }, {"imagers[2]", "last row"});
  }
  Mat4 N = T;
  N(1, 3) = kNaN;
  expect_error([&] { make(500, N); }, {"imagers[2]", "finite"});
  expect_error([&] { imager_from_pinhole("p", 500, kNaN, 0, 8, 8, 1, 1, T, "imagers[2]"); },
               {"imagers[2]", "r0"});
}

}  // namespace
}  // namespace drrlab

namespace drrlab {
namespace {

// d p_ct / d gamma (PoseJacobian::dp_ct) at the world point p against Richardson-extrapolated
// central differences of p_ct = T_ct_w(gamma) p (steps 1e-3; core/gradient_check.h). The
// scale is the analytic derivative's RMS over the three coordinates floored at 0.5, so
// rel_rms <= tol means |fd - an| <= tol max(|an|, 0.87): stricter than tol max(|an|, 1).
GradientCheckReport check_dp_ct(const Pose& pose, const Vec3& p) {
  const PoseJacobian J = pose_jacobian(pose);
  std::vector<std::vector<double>> analytic;
  for (size_t n = 0; n < pose.values.size(); ++n) {
    const Vec3 an = J.dp_ct(n, p);
    analytic.push_back({an.x(), an.y(), an.z()});
  }
  const auto p_ct = [&](const std::vector<double>& values) {
    Pose q = pose;
    q.values = values;
    const Vec3 x = q.T_ct_w() * p;
    return std::vector<double>{x.x(), x.y(), x.z()};
  };
  GradientCheckOptions options;
  options.label = pose.to_string();
  options.names = pose.parameter_names();
  options.relative_to = GradientReference::kAnalytic;
  options.scale_floor = 0.5;
  return check_gradient(p_ct, pose.values, std::vector<double>(pose.values.size(), 1e-3), analytic, options);
}

TEST(PoseJacobian, MatchesRichardsonFiniteDifferencesForBothParameterizations) {
  const Vec3 c(10, -20, 30), p(120, -80, 60);
  for (const Pose& pose :
       {euler_pose({3, -4, 5, 12, -25, 40}, c), quaternion_pose({3, -4, 5, 2.0, 0.3, -0.4, 0.5}, c)}) {
    const GradientCheckReport report = check_dp_ct(pose, p);
    for (const GradientCheckRow& row : report.rows)
      EXPECT_TRUE(row.rel_rms <= 1e-7) << row.name << "\n" << report.to_string();
  }
}

// Stiff case: quaternion gradients are tangent (q . dR/dq = 0) and scale as 1/s.
TEST(PoseJacobian, QuaternionGradientIsTangentAndScalesInversely) {
  Pose q;
  q.parameterization = PoseParameterization::Quaternion;
  q.values = {0, 0, 0, 0.9, -0.2, 0.3, 0.1};
  const PoseJacobian J = pose_jacobian(q);
  Mat3 radial = Mat3::Zero();
  for (int m = 0; m < 4; ++m) radial += q.values[3 + m] * J.dR[3 + m];
  EXPECT_TRUE(radial.cwiseAbs().maxCoeff() < 1e-15);
  for (double scale : {1e-8, 1e8}) {
    Pose s = q;
    for (int m = 3; m < 7; ++m) s.values[m] *= scale;
    const PoseJacobian Js = pose_jacobian(s);
    for (int m = 0; m < 4; ++m)
      EXPECT_TRUE((Js.dR[3 + m] * scale - J.dR[3 + m]).cwiseAbs().maxCoeff() < 1e-14) << scale;
  }
}

// Stiff case: gimbal lock. At ry = +-90 deg the euler Jacobian loses rank (condition
// number +inf or huge), near it the condition grows like 1/cos(ry), and the quaternion
// is unaffected; the derivatives stay finite and match finite differences.
TEST(PoseJacobian, GimbalLockIsReportedThroughTheConditionNumber) {
  test::FpTrap trap;
  Pose e;
  e.values = {0, 0, 0, 10, 0, 20};
  const double well = rotation_jacobian_condition(e);
  EXPECT_TRUE(well < 1.1) << well;
  for (double ry : {90.0, -90.0}) {
    e.values[4] = ry;
    EXPECT_TRUE(rotation_jacobian_condition(e) > 1e15) << rotation_jacobian_condition(e);
    for (double off : {1e-8, 1e-4}) {
      e.values[4] = ry - off;
      const double c = rotation_jacobian_condition(e);
      const double expect = 1.0 / std::sin(off * kDegToRad);  // ~ 1 / cos(ry)
      EXPECT_TRUE(c > 0.5 * expect && c < 4 * expect) << ry << " " << off << ": " << c;
      const PoseJacobian J = pose_jacobian(e);
      for (const auto& d : J.dR) EXPECT_TRUE(d.allFinite());
      const GradientCheckReport report = check_dp_ct(e, Vec3(120, -80, 60));
      for (const GradientCheckRow& row : report.rows)
        EXPECT_TRUE(row.rel_rms <= 1e-7) << row.name << "\n" << report.to_string();
    }
  }
  Pose q;
  q.parameterization = PoseParameterization::Quaternion;
  const Eigen::Quaterniond lock(Eigen::AngleAxisd(kPi / 2, Vec3::UnitY()));
  q.values = {0, 0, 0, lock.w(), lock.x(), lock.y(), lock.z()};
  EXPECT_TRUE(rotation_jacobian_condition(q) < 1.0 + 1e-9) << rotation_jacobian_condition(q);
}

}  // namespace
}  // namespace drrlab
