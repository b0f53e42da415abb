#include "core/imaging_model.h"

#include <Eigen/SVD>
#include <algorithm>
#include <cmath>
#include <limits>
#include <sstream>

#include "core/error.h"

namespace drrlab {

namespace {

// sin and cos of an angle in degrees, exact at multiples of 90 degrees.
void sincos_deg(double angle_deg, double& s, double& c) {
  const double quarter = angle_deg / 90.0;
  if (quarter == std::floor(quarter) && std::abs(quarter) < 1e15) {
    const long long q = static_cast<long long>(quarter) % 4;
    const int m = static_cast<int>((q + 4) % 4);
    static constexpr double kSin[4] = {0, 1, 0, -1};
    static constexpr double kCos[4] = {1, 0, -1, 0};
    s = kSin[m];
    c = kCos[m];
    return;
  }
  const double a = angle_deg * kDegToRad;
  s = std::sin(a);
  c = std::cos(a);
}

bool all_finite(const Vec3& v) { return v.allFinite(); }

std::string vec_str(const Vec3& v) {
  std::ostringstream os;
  os.precision(17);
  os << "[" << v.x() << ", " << v.y() << ", " << v.z() << "]";
  return os.str();
}

}  // namespace

Mat3 rotation_euler_deg(double rx_deg, double ry_deg, double rz_deg) {
  double sx, cx, sy, cy, sz, cz;
  sincos_deg(rx_deg, sx, cx);
  sincos_deg(ry_deg, sy, cy);
  sincos_deg(rz_deg, sz, cz);
  Mat3 R;                                                        // eq. 2.6
  R << cy * cz, sx * sy * cz - cx * sz, cx * sy * cz + sx * sz,  //
      cy * sz, sx * sy * sz + cx * cz, cx * sy * sz - sx * cz,   //
      -sy, sx * cy, cx * cy;
  return R;
}

double scaled_norm4(double a, double b, double c, double d) {
  const double m = std::max(std::max(std::abs(a), std::abs(b)), std::max(std::abs(c), std::abs(d)));
  if (m == 0.0 || !std::isfinite(m)) return m;
  a /= m, b /= m, c /= m, d /= m;
  return m * std::sqrt(a * a + b * b + c * c + d * d);
}

Mat3 rotation_quaternion(double s, double i, double j, double k, const std::string& what) {
  if (!std::isfinite(s) || !std::isfinite(i) || !std::isfinite(j) || !std::isfinite(k))
    fail(what, "quaternion has a non-finite component");
  const double n = scaled_norm4(s, i, j, k);
  if (!(n > 0.0)) fail(what, "quaternion has zero norm (s = i = j = k = 0): no rotation is defined");
  s /= n, i /= n, j /= n, k /= n;  // eq. 2.15-2.16
  Mat3 R;                          // eq. 2.14 with the normalised components
  R << 1 - 2 * (j * j + k * k), 2 * (i * j - s * k), 2 * (i * k + s * j),  //
      2 * (i * j + s * k), 1 - 2 * (i * i + k * k), 2 * (j * k - s * i),   //
      2 * (i * k - s * j), 2 * (j * k + s * i), 1 - 2 * (i * i + j * j);
  return R;
}

std::string to_string(PoseParameterization p) {
  return p == PoseParameterization::Euler ? "euler" : "quaternion";
}

void Pose::validate(const std::string& what) const {
  const size_t expected = parameterization == PoseParameterization::Euler ? 6 : 7;
  if (values.size() != expected)
    fail(what, "values: " + drrlab::to_string(parameterization) + " pose needs " + std::to_string(expected) +
                   " values, got " + std::to_string(values.size()));
  for (size_t n = 0; n < values.size(); ++n)
    if (!std::isfinite(values[n])) fail(what, "values[" + std::to_string(n) + "] is not finite");
  if (!all_finite(center_w_mm)) fail(what, "center is not finite");
  if (parameterization == PoseParameterization::Quaternion)
    rotation_quaternion(values[3], values[4], values[5], values[6], what + ".values");
}

Mat3 Pose::rotation() const {
  if (parameterization == PoseParameterization::Euler)
    return rotation_euler_deg(values[3], values[4], values[5]);
  return rotation_quaternion(values[3], values[4], values[5], values[6]);
}

Eigen::Isometry3d Pose::T_ct_w() const {
  const Mat3 R = rotation();
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.linear() = R;
  T.translation() = center_w_mm - R * center_w_mm + translation_mm();
  return T;
}

Pose reparameterize(const Pose& pose, PoseParameterization to, const Vec3& center_w_mm) {
  const Eigen::Isometry3d T = pose.T_ct_w();
  const Mat3 R = T.linear();
  const Vec3 t = T * center_w_mm - center_w_mm;
  Pose out;
  out.parameterization = to;
  out.center_w_mm = center_w_mm;
  if (to == PoseParameterization::Euler) {
    // R = Rz Ry Rx: R(2,0) = -sin ry, R(2,1) = cos ry sin rx, R(2,2) = cos ry cos rx,
    // R(1,0) = cos ry sin rz, R(0,0) = cos ry cos rz.
    const double s_ry = std::clamp(-R(2, 0), -1.0, 1.0);
    double rx, ry, rz;
    if (std::abs(s_ry) < 1.0 - 1e-12) {
      ry = std::asin(s_ry);
      rx = std::atan2(R(2, 1), R(2, 2));
      rz = std::atan2(R(1, 0), R(0, 0));
    } else {  // gimbal lock: only rx -+ rz is defined
      ry = s_ry > 0 ? kPi / 2 : -kPi / 2;
      rz = 0;
      rx = std::atan2(s_ry > 0 ? R(0, 1) : -R(0, 1), R(1, 1));
    }
    out.values = {t.x(), t.y(), t.z(), rx / kDegToRad, ry / kDegToRad, rz / kDegToRad};
  } else {
    Eigen::Quaterniond q(R);
    q.normalize();
    if (q.w() < 0) q.coeffs() = -q.coeffs();
    out.values = {t.x(), t.y(), t.z(), q.w(), q.x(), q.y(), q.z()};
  }
  return out;
}

std::vector<std::string> Pose::parameter_names() const {
  if (parameterization == PoseParameterization::Euler) return {"tx", "ty", "tz", "rx", "ry", "rz"};
  return {"tx", "ty", "tz", "s", "i", "j", "k"};
}

std::string Pose::to_string() const {
  std::ostringstream os;
  os.precision(17);
  os << drrlab::to_string(parameterization) << " [";
  for (size_t n = 0; n < values.size(); ++n) os << (n ? ", " : "") << values[n];
  os << "] center " << vec_str(center_w_mm);
  return os.str();
}

PoseJacobian pose_jacobian(const Pose& pose) {
  PoseJacobian J;
  J.center_w_mm = pose.center_w_mm;
  const size_t count = pose.parameterization == PoseParameterization::Euler ? 6 : 7;
  J.dR.assign(count, Mat3::Zero());
  J.dt.assign(count, Vec3::Zero());
  for (int a = 0; a < 3; ++a) J.dt[a][a] = 1.0;
  if (pose.parameterization == PoseParameterization::Euler) {
    double sx, cx, sy, cy, sz, cz;
    sincos_deg(pose.values[3], sx, cx);
    sincos_deg(pose.values[4], sy, cy);
    sincos_deg(pose.values[5], sz, cz);
    Mat3 Rx, Ry, Rz, dRx, dRy, dRz;
    Rx << 1, 0, 0, 0, cx, -sx, 0, sx, cx;
    Ry << cy, 0, sy, 0, 1, 0, -sy, 0, cy;
    Rz << cz, -sz, 0, sz, cz, 0, 0, 0, 1;
    dRx << 0, 0, 0, 0, -sx, -cx, 0, cx, -sx;
    dRy << -sy, 0, cy, 0, 0, 0, -cy, 0, -sy;
    dRz << -sz, -cz, 0, cz, -sz, 0, 0, 0, 0;
    J.dR[3] = kDegToRad * (Rz * Ry * dRx);  // eq. 2.8
    J.dR[4] = kDegToRad * (Rz * dRy * Rx);  // eq. 2.9
    J.dR[5] = kDegToRad * (dRz * Ry * Rx);  // eq. 2.10
    return J;
  }
  const double qs = pose.values[3], qi = pose.values[4], qj = pose.values[5], qk = pose.values[6];
  const double n = scaled_norm4(qs, qi, qj, qk);
  if (!(n > 0.0) || !std::isfinite(n)) fail("pose", "quaternion has zero norm (s = i = j = k = 0)");
  const Eigen::Vector4d u(qs / n, qi / n, qj / n, qk / n);
  const double s = u[0], i = u[1], j = u[2], k = u[3];
  Mat3 dU[4];  // dR/du_m of eq. 2.14 at the unit quaternion u
  dU[0] << 0, -2 * k, 2 * j, 2 * k, 0, -2 * i, -2 * j, 2 * i, 0;
  dU[1] << 0, 2 * j, 2 * k, 2 * j, -4 * i, -2 * s, 2 * k, 2 * s, -4 * i;
  dU[2] << -4 * j, 2 * i, 2 * s, 2 * i, 0, 2 * k, -2 * s, 2 * k, -4 * j;
  dU[3] << -4 * k, -2 * s, 2 * i, 2 * s, -4 * k, 2 * j, 2 * i, 2 * j, 0;
  const Eigen::Matrix4d P = (Eigen::Matrix4d::Identity() - u * u.transpose()) / n;  // du/dq
  for (int q = 0; q < 4; ++q) {
    Mat3 d = Mat3::Zero();
    for (int m = 0; m < 4; ++m) d += P(m, q) * dU[m];
    J.dR[3 + q] = d;
  }
  return J;
}

double rotation_jacobian_condition(const Pose& pose) {
  const PoseJacobian J = pose_jacobian(pose);
  const Mat3 R = pose.rotation();
  const size_t count = J.dR.size() - 3;
  Eigen::MatrixXd W(3, static_cast<Eigen::Index>(count));
  for (size_t n = 0; n < count; ++n) {
    const Mat3 S = J.dR[3 + n] * R.transpose();  // skew-symmetric: the angular velocity per unit rate
    W.col(static_cast<Eigen::Index>(n)) = Vec3(S(2, 1) - S(1, 2), S(0, 2) - S(2, 0), S(1, 0) - S(0, 1)) * 0.5;
  }
  const Eigen::JacobiSVD<Eigen::MatrixXd> svd(W);
  const auto& sv = svd.singularValues();  // descending, 3 of them
  if (!(sv[2] > 0.0)) return std::numeric_limits<double>::infinity();
  return sv[0] / sv[2];
}

Eigen::Vector2d radial1_distort(const Eigen::Vector2d& u, const Eigen::Vector2d& center, double kappa) {
  const Eigen::Vector2d d = u - center;
  return center + (1.0 + kappa * d.squaredNorm()) * d;
}

double radial1_max_radius(double kappa) {
  if (kappa >= 0) return std::numeric_limits<double>::infinity();
  return (2.0 / 3.0) / std::sqrt(-3.0 * kappa);
}

double radial1_fold_radius(double kappa) {
  if (kappa >= 0) return std::numeric_limits<double>::infinity();
  return 1.0 / std::sqrt(-3.0 * kappa);
}

Eigen::Vector2d radial1_undistort(const Eigen::Vector2d& u_distorted, const Eigen::Vector2d& center,
                                  double kappa, const std::string& what) {
  if (!u_distorted.allFinite() || !center.allFinite() || !std::isfinite(kappa)) fail(what, "not finite");
  const Eigen::Vector2d dp = u_distorted - center;
  const double rp = dp.norm();
  if (rp == 0 || kappa == 0) return u_distorted;
  const double r_max = radial1_max_radius(kappa);
  if (rp > r_max)
    fail(what, "outside the region where eq. 6.4 is invertible: radius " + std::to_string(rp) + " > " +
                   std::to_string(r_max) + " (kappa " + std::to_string(kappa) + ")");
  // Newton on f(rho) = rho + kappa rho^3 - rho' from rho = rho'. kappa > 0: f is convex and increasing and
  // rho' is right of the root, so the iterates decrease monotonically to it. kappa < 0: f is concave and
  // increasing on [0, 1/sqrt(-3 kappa)], rho' is left of the root (f(rho') = kappa rho'^3 < 0) and below
  // 2/3 of that bound (f' > 0 there), so the iterates increase monotonically to it.
  double rho = rp;
  for (int it = 0; it < 100; ++it) {
    const double f = rho + kappa * rho * rho * rho - rp, df = 1.0 + 3.0 * kappa * rho * rho;
    if (!(df > 0)) break;
    const double step = f / df;
    rho -= step;
    if (std::abs(step) <= 1e-15 * std::max(rho, 1e-300)) break;
  }
  // Closed form: the root of kappa rho^3 + rho - rho' = 0 in the monotonic branch, in the hyperbolic
  // (kappa > 0, one real root) and trigonometric (kappa < 0, the root of least magnitude) forms of
  // Cardano's solution, written in kappa and rho' so that they keep full relative accuracy for any
  // |kappa| rho'^2 (the textbook sum of two cube roots cancels catastrophically when it is small):
  //   kappa > 0:  rho = 2 / sqrt(3 kappa) sinh(asinh(3/2 rho' sqrt(3 kappa)) / 3)
  //   kappa < 0:  rho = 2 / sqrt(-3 kappa) sin(asin(3/2 rho' sqrt(-3 kappa)) / 3), the asin argument
  //               reaching 1 exactly at rho' = radial1_max_radius.
  double closed;
  if (kappa > 0) {
    const double s = std::sqrt(3.0 * kappa);
    closed = (2.0 / s) * std::sinh(std::asinh(1.5 * rp * s) / 3.0);
  } else {
    const double s = std::sqrt(-3.0 * kappa);
    closed = (2.0 / s) * std::sin(std::asin(std::min(1.0, 1.5 * rp * s)) / 3.0);
  }
  if (!(std::abs(closed - rho) <= 1e-9 * std::max(1.0, rp)))
    fail(what, "Newton's inverse of eq. 6.4 (" + std::to_string(rho) + ") disagrees with the closed form (" +
                   std::to_string(closed) + ")");
  return center + (rho / rp) * dp;
}

Eigen::Vector2d Distortion::image_px(const Eigen::Vector2d& plate, const std::string& what) const {
  if (!plate.allFinite()) fail(what, "the plate point is not finite");
  const Eigen::Vector3d h = H.inverse() * Eigen::Vector3d(plate.x(), plate.y(), 1.0);
  if (!(std::abs(h.z()) > 1e-12 * h.head<2>().norm()))
    fail(what, "the plate point maps to infinity through H^-1");
  const Eigen::Vector2d up = h.head<2>() / h.z();
  const Eigen::Vector2d u = radial1_undistort(up, center_px, kappa, what);
  return (u - Eigen::Vector2d::Constant(px_offset)) / px_scale;
}

Distortion Distortion::binned(int b) const {
  Distortion out = *this;
  out.px_offset = px_offset + px_scale * 0.5 * (b - 1);
  out.px_scale = px_scale * b;
  return out;
}

void Distortion::validate(int cols, int rows, const std::string& what) const {
  if (!std::isfinite(kappa)) fail(what, "kappa: not finite");
  if (!center_px.allFinite()) fail(what, "center_px: not finite");
  if (!H.allFinite()) fail(what, "H: not finite");
  if (!origin_w_mm.allFinite()) fail(what, "the plate origin is not finite");
  if (!(std::abs(H(2, 2) - 1.0) <= 1e-12)) fail(what, "H: H[2][2] must be 1 (the contract's scale)");
  const Eigen::JacobiSVD<Eigen::Matrix3d> svd(H);
  const Eigen::Vector3d sv = svd.singularValues();
  if (!(sv(2) > 1e-12 * sv(0))) fail(what, "H: singular (no inverse)");
  if (!(std::isfinite(px_scale) && px_scale > 0 && std::isfinite(px_offset)))
    fail(what, "the pixel binning is not usable");
  // The image's extreme pixels, in the calibrated image's pixels: eq. 6.4 must be one-to-one there
  // (|d| below the fold radius: the corner farthest from the centre decides), and H must keep every
  // corrected pixel on the finite side of its horizon (w > 0; w is affine in the corrected position,
  // whose image of the rectangle is star-shaped about the centre, so the border decides).
  const double c0 = px_offset, c1 = px_scale * (cols - 1) + px_offset;
  const double r0 = px_offset, r1 = px_scale * (rows - 1) + px_offset;
  const double fold = radial1_fold_radius(kappa);
  for (double c : {c0, c1})
    for (double r : {r0, r1}) {
      const double rho = (Eigen::Vector2d(c, r) - center_px).norm();
      if (!(rho < fold))
        fail(what, "kappa " + std::to_string(kappa) + " folds the image: pixel (" + std::to_string(c) + ", " +
                       std::to_string(r) + ") lies " + std::to_string(rho) +
                       " px from center_px, beyond 1/sqrt(-3 kappa) = " + std::to_string(fold) +
                       " px where eq. 6.4 stops being one-to-one");
    }
  auto w_at = [&](double c, double r) {
    const Eigen::Vector2d up = radial1_distort(Eigen::Vector2d(c, r), center_px, kappa);
    return H(2, 0) * up.x() + H(2, 1) * up.y() + H(2, 2);
  };
  const int steps = 64;
  for (int n = 0; n <= steps; ++n) {
    const double a = static_cast<double>(n) / steps;
    const double c = c0 + a * (c1 - c0), r = r0 + a * (r1 - r0);
    for (double w : {w_at(c, r0), w_at(c, r1), w_at(c0, r), w_at(c1, r)})
      if (!(w > 0)) fail(what, "H sends part of the image to infinity or behind it (w <= 0 on the border)");
  }
}

void Imager::validate(const std::string& what) const {
  if (!all_finite(source_w_mm)) fail(what, "source is not finite");
  if (!all_finite(center_w_mm)) fail(what, "detector.center is not finite");
  if (!all_finite(u_w) || !all_finite(v_w)) fail(what, "detector u/v are not finite");
  const double tol = 1e-9;
  if (std::abs(u_w.norm() - 1.0) > tol)
    fail(what, "detector.u must have unit norm (|u| = " + std::to_string(u_w.norm()) + ")");
  if (std::abs(v_w.norm() - 1.0) > tol)
    fail(what, "detector.v must have unit norm (|v| = " + std::to_string(v_w.norm()) + ")");
  if (std::abs(u_w.dot(v_w)) > tol)
    fail(what, "detector.u and detector.v must be orthogonal (u.v = " + std::to_string(u_w.dot(v_w)) + ")");
  if (cols < 1 || rows < 1 || cols > 65536 || rows > 65536)
    fail(what, "pixels must be between 1 and 65536 per side (got " + std::to_string(cols) + " x " +
                   std::to_string(rows) + ")");
  if (!(du_mm > 0.0) || !(dv_mm > 0.0) || !std::isfinite(du_mm) || !std::isfinite(dv_mm))
    fail(what, "spacing must be finite and positive");
  if (distortion) distortion->validate(cols, rows, what + ".distortion");
}

Distortion radial_distortion_on(const Imager& im, double kappa, const Eigen::Vector2d& center_px) {
  Distortion d;
  d.kappa = kappa;
  d.center_px = center_px;
  d.H = Eigen::Vector3d(im.du_mm, im.dv_mm, 1.0).asDiagonal();
  Imager flat = im;
  flat.distortion.reset();
  d.origin_w_mm = flat.pixel_center_w(0, 0);
  return d;
}

Imager imager_from_pinhole(const std::string& name, double f_mm, double r0_mm, double s0_mm, int cols,
                           int rows, double du_mm, double dv_mm, const Mat4& T_w_s, const std::string& what) {
  if (!(f_mm > 0.0) || !std::isfinite(f_mm)) fail(what, "pinhole.f must be finite and > 0");
  if (!std::isfinite(r0_mm) || !std::isfinite(s0_mm)) fail(what, "pinhole.r0/s0 must be finite");
  if (!T_w_s.allFinite()) fail(what, "T_w_s is not finite");
  const Mat3 R = T_w_s.topLeftCorner<3, 3>();
  if ((R.transpose() * R - Mat3::Identity()).cwiseAbs().maxCoeff() > 1e-9 || R.determinant() < 0.0)
    fail(what, "T_w_s must be rigid: its rotation part is not orthonormal with det +1");
  if (T_w_s(3, 0) != 0.0 || T_w_s(3, 1) != 0.0 || T_w_s(3, 2) != 0.0 || T_w_s(3, 3) != 1.0)
    fail(what, "T_w_s must have last row [0, 0, 0, 1]");
  Imager im;
  im.name = name;
  im.cols = cols;
  im.rows = rows;
  im.du_mm = du_mm;
  im.dv_mm = dv_mm;
  const Vec3 t = T_w_s.topRightCorner<3, 1>();
  im.source_w_mm = t;
  im.u_w = R.col(0);
  im.v_w = R.col(1);
  const Vec3 center_s(0.5 * (cols - 1) * du_mm - r0_mm, 0.5 * (rows - 1) * dv_mm - s0_mm, f_mm);
  im.center_w_mm = R * center_s + t;
  return im;
}

}  // namespace drrlab
