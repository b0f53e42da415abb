// drrlab::calib: 3D<->2D pinhole calibration and the film/digitizer model (projection.h).
#include "calib/projection.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <limits>
#include <random>
#include <set>

#include "core/error.h"
#include "core/strict_json.h"
#include "registration/optimizer.h"

// OpenCV 4.6's inline headers mix enum types, which C++20 deprecates (see core/opencv.h).
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wdeprecated-enum-enum-conversion"
#include <opencv2/calib3d.hpp>
#include <opencv2/core.hpp>
#pragma GCC diagnostic pop

namespace drrlab::calib {

namespace {

using nlohmann::json;
using registration::OptimizerKind;
using registration::OptimizerOptions;
using registration::Problem;

constexpr double kRadToDeg = 180.0 / kPi;
// At most this many fiducials (a target has tens; this only bounds memory on a malformed file).
constexpr size_t kMaxFiducials = 100000;
// Fiducials whose spread across their best plane (line) is below this fraction of their spread along
// it are coplanar (collinear): a pointer-measured plate is not exactly planar, yet as useless.
constexpr double kFlatness = 0.01;

std::string str(double v) {
  char b[32];
  std::snprintf(b, sizeof b, "%.6g", v);
  return b;
}

Mat3 skew(const Vec3& v) {
  Mat3 S;
  S << 0, -v.z(), v.y(), v.z(), 0, -v.x(), -v.y(), v.x(), 0;
  return S;
}

Mat3 exp_so3(const Vec3& w) {
  const double a = w.norm();
  if (a == 0) return Mat3::Identity();
  return Eigen::AngleAxisd(a, w / a).toRotationMatrix();
}

// J_l(w): exp([w + d]x) = exp([J_l(w) d]x) exp([w]x) to first order in d.
Mat3 left_jacobian(const Vec3& w) {
  const double a = w.norm();
  const Mat3 W = skew(w);
  if (a < 1e-6) return Mat3::Identity() + 0.5 * W + W * W / 6.0;  // the series to O(a^3)
  return Mat3::Identity() + (1 - std::cos(a)) / (a * a) * W + (a - std::sin(a)) / (a * a * a) * W * W;
}

double rotation_angle_deg(const Mat3& R) {
  // atan2 of the sine and cosine: accurate near 0 (acos loses half the digits there).
  const Eigen::AngleAxisd aa(R);
  return std::abs(aa.angle()) * kRadToDeg;
}

// The used points: indices into the fiducials with a seen image.
struct Correspondences {
  std::vector<size_t> index;
  std::vector<Vec3> q;  // Q frame
  std::vector<Vec2> m;  // imager surface
};

// Singular values of the centred points (descending), for the flatness tests.
template <int D, class V>
Eigen::Matrix<double, D, 1> spread(const std::vector<V>& p) {
  V c = V::Zero();
  for (const V& x : p) c += x;
  c /= static_cast<double>(p.size());
  Eigen::MatrixXd A(p.size(), D);
  for (size_t i = 0; i < p.size(); ++i) A.row(static_cast<Eigen::Index>(i)) = (p[i] - c).transpose();
  return Eigen::JacobiSVD<Eigen::MatrixXd>(A).singularValues();
}

Correspondences correspondences(const std::vector<Vec3>& fiducials, const ProjectionView& view,
                                const std::string& what) {
  if (fiducials.size() > kMaxFiducials)
    fail(what, std::to_string(fiducials.size()) + " fiducials, more than " + std::to_string(kMaxFiducials));
  if (view.points_mm.size() != fiducials.size())
    fail(what, "points_mm: " + std::to_string(view.points_mm.size()) + " points for " +
                   std::to_string(fiducials.size()) + " fiducials (mismatched counts)");
  Correspondences c;
  for (size_t i = 0; i < fiducials.size(); ++i) {
    if (!fiducials[i].allFinite()) fail(what, "fiducials_mm[" + std::to_string(i) + "] is not finite");
    if (!view.points_mm[i]) continue;
    if (!view.points_mm[i]->allFinite()) fail(what, "points_mm[" + std::to_string(i) + "] is not finite");
    c.index.push_back(i);
    c.q.push_back(fiducials[i]);
    c.m.push_back(*view.points_mm[i]);
  }
  if (c.q.size() < 6)
    fail(what, std::to_string(c.q.size()) +
                   " fiducials seen: the projection needs at least 6 (the DLT's 11 unknowns)");
  const Vec3 sq = spread<3>(c.q);
  if (!(sq(0) > 0)) fail(what, "the seen fiducials all coincide");
  if (sq(1) < kFlatness * sq(0))
    fail(what, "the seen fiducials are collinear: a pinhole imager needs points off one plane");
  if (sq(2) < kFlatness * sq(0))
    fail(what, "the seen fiducials are coplanar (spread off their plane " + str(sq(2) / sq(0)) +
                   " of their size): f, r0 and s0 are not identifiable from one plane; use a target with "
                   "points on two or more planes");
  const Vec2 sm = spread<2>(c.m);
  if (!(sm(1) > 1e-6 * sm(0)))
    fail(what, "points_mm: the images are collinear (the fiducials and the source in one plane?)");
  return c;
}

// A pose of Q in S by its parameters: p_s = exp([w]x) R0 (q - c_q) + t_c.
struct PoseFrame {
  Mat3 R0 = Mat3::Identity();
  Vec3 c_q = Vec3::Zero();
  Mat3 rotation(const Vec3& w) const { return exp_so3(w) * R0; }
  Eigen::Isometry3d T_s_q(const Vec3& w, const Vec3& t_c) const {
    Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
    const Mat3 R = rotation(w);
    T.linear() = R;
    T.translation() = t_c - R * c_q;
    return T;
  }
};

// Eq. 6.15 divided by z_i: the least-squares f, r0, s0 for points p_s (all z > 0). False when the
// system is singular (all x/z equal and all y/z equal).
bool solve_intrinsics(const std::vector<Vec3>& p_s, const std::vector<Vec2>& m, Vec3& frs) {
  // Normal equations of rows [x/z, 1, 0] and [y/z, 0, 1], accumulated (3 x 3).
  Mat3 N = Mat3::Zero();
  Vec3 b = Vec3::Zero();
  for (size_t i = 0; i < p_s.size(); ++i) {
    const double a = p_s[i].x() / p_s[i].z(), c = p_s[i].y() / p_s[i].z();
    const Vec3 ra(a, 1, 0), rc(c, 0, 1);
    N += ra * ra.transpose() + rc * rc.transpose();
    b += ra * m[i].x() + rc * m[i].y();
  }
  const Eigen::LDLT<Mat3> ldlt(N);
  if (ldlt.info() != Eigen::Success || !(ldlt.vectorD().minCoeff() > 1e-12 * ldlt.vectorD().maxCoeff()))
    return false;
  frs = ldlt.solve(b);
  return frs.allFinite();
}

double rms_of(const std::vector<Vec3>& p_s, const std::vector<Vec2>& m, const Vec3& frs) {
  double ss = 0;
  for (size_t i = 0; i < p_s.size(); ++i) {
    const Vec2 pred(frs(1) + frs(0) * p_s[i].x() / p_s[i].z(), frs(2) + frs(0) * p_s[i].y() / p_s[i].z());
    ss += (pred - m[i]).squaredNorm();
  }
  return std::sqrt(ss / static_cast<double>(p_s.size()));
}

// Step 1: the DLT, its RQ decomposition, the start pose.
struct DltStart {
  Mat3 R = Mat3::Identity();
  Vec3 t = Vec3::Zero();  // p_s = R q + t
  double condition = 0;   // second smallest / largest singular value of the normalised system
};

DltStart dlt(const Correspondences& c, const std::string& what) {
  const size_t n = c.q.size();
  Vec3 cq = Vec3::Zero();
  Vec2 cm = Vec2::Zero();
  for (size_t i = 0; i < n; ++i) cq += c.q[i], cm += c.m[i];
  cq /= static_cast<double>(n);
  cm /= static_cast<double>(n);
  double dq = 0, dm = 0;
  for (size_t i = 0; i < n; ++i) dq += (c.q[i] - cq).norm(), dm += (c.m[i] - cm).norm();
  const double sq = std::sqrt(3.0) * static_cast<double>(n) / dq,
               sm = std::sqrt(2.0) * static_cast<double>(n) / dm;
  Eigen::MatrixXd A = Eigen::MatrixXd::Zero(2 * static_cast<Eigen::Index>(n), 12);
  for (size_t i = 0; i < n; ++i) {
    Eigen::Vector4d X;
    X << sq * (c.q[i] - cq), 1.0;
    const Vec2 u = sm * (c.m[i] - cm);
    const auto k = static_cast<Eigen::Index>(2 * i);
    A.block<1, 4>(k, 0) = X.transpose();
    A.block<1, 4>(k, 8) = -u.x() * X.transpose();
    A.block<1, 4>(k + 1, 4) = X.transpose();
    A.block<1, 4>(k + 1, 8) = -u.y() * X.transpose();
  }
  const Eigen::JacobiSVD<Eigen::MatrixXd> svd(A, Eigen::ComputeFullV);
  const auto& sv = svd.singularValues();
  DltStart out;
  out.condition = sv(10) / sv(0);
  if (!(out.condition > 1e-9))
    fail(what, "degenerate fiducial configuration: the DLT has no unique solution (condition " +
                   str(out.condition) + ")");
  Eigen::Matrix<double, 3, 4> Pn;
  for (int r = 0; r < 3; ++r)
    for (int k = 0; k < 4; ++k) Pn(r, k) = svd.matrixV()(4 * r + k, 11);
  // Undo the normalisations: P = T_m^-1 Pn T_q.
  Eigen::Matrix4d Tq = Eigen::Matrix4d::Identity();
  Tq.topLeftCorner<3, 3>() *= sq;
  Tq.topRightCorner<3, 1>() = -sq * cq;
  Mat3 Tm_inv = Mat3::Identity();
  Tm_inv.topLeftCorner<2, 2>() /= sm;
  Tm_inv.topRightCorner<2, 1>() = cm;
  Eigen::Matrix<double, 3, 4> P = Tm_inv * Pn * Tq;
  Mat3 M = P.leftCols<3>();
  if (M.determinant() < 0) {
    P = -P;
    M = -M;
  }
  // RQ decomposition M = K R (K upper triangular, positive diagonal) by QR of the flipped transpose.
  Mat3 E;
  E << 0, 0, 1, 0, 1, 0, 1, 0, 0;
  const Eigen::HouseholderQR<Mat3> qr((E * M).transpose());
  const Mat3 Qt = qr.householderQ();
  const Mat3 Rt = qr.matrixQR().triangularView<Eigen::Upper>();
  Mat3 K = E * Rt.transpose() * E, R = E * Qt.transpose();
  const Mat3 D = K.diagonal().cwiseSign().asDiagonal();
  K = K * D;
  R = D * R;
  if (!(R.determinant() > 0) || !(K(2, 2) > 0))
    fail(what, "degenerate fiducial configuration: the DLT camera matrix is singular");
  out.R = R;
  out.t = K.inverse() * P.col(3);
  // Depths z_i = (R q_i + t)_z: all must be positive (in front of the source).
  size_t behind = 0, first_behind = 0;
  for (size_t i = 0; i < n; ++i)
    if (!((R * c.q[i] + out.t).z() > 0) && behind++ == 0) first_behind = i;
  if (behind == n)
    fail(what,
         "the images are mirrored relative to the fiducials (left-handed (r, s) axes): a pinhole imager "
         "has no reflection; flip one image axis");
  if (behind > 0)
    fail(what, "fiducials_mm[" + std::to_string(c.index[first_behind]) +
                   "] is behind the source (the best projection puts " + std::to_string(behind) + " of " +
                   std::to_string(n) + " seen fiducials there)");
  return out;
}

StageSummary stage(const registration::OptimizerSummary& s, double rms_mm) {
  StageSummary out;
  out.termination = s.termination;
  out.detail = s.detail;
  out.evaluations = s.evaluations;
  out.iterations = s.iterations;
  out.rms_mm = rms_mm;
  out.seconds = s.seconds;
  return out;
}

bool residuals_at(const PoseFrame& frame, const Correspondences& c, const double* x, double* r, double* J) {
  return projection_residuals(frame.R0, frame.c_q, c.q, c.m, x, r, J);
}

// The OpenCV cross-check (projection.h OpenCvCheck).
OpenCvCheck opencv_check(const Correspondences& c, const ProjectionFit& fit, const Eigen::Isometry3d& T_s_q,
                         double f_start_mm, const Vec2& c_start_mm) {
  OpenCvCheck out;
  const PinholeImager& im = fit.imager;
  std::vector<cv::Point3d> object;
  std::vector<cv::Point2d> image;
  for (size_t i = 0; i < c.q.size(); ++i) {
    object.emplace_back(c.q[i].x(), c.q[i].y(), c.q[i].z());
    image.emplace_back(c.m[i].x() / im.du_mm, c.m[i].y() / im.dv_mm);
  }
  const cv::Mat K = (cv::Mat_<double>(3, 3) << im.f_mm / im.du_mm, 0, im.r0_mm / im.du_mm, 0,
                     im.f_mm / im.dv_mm, im.s0_mm / im.dv_mm, 0, 0, 1);
  const cv::Mat no_distortion = cv::Mat::zeros(5, 1, CV_64F);
  auto to_eigen = [](const cv::Mat& rvec, const cv::Mat& tvec, Mat3& R, Vec3& t) {
    cv::Mat Rm;
    cv::Rodrigues(rvec, Rm);
    for (int a = 0; a < 3; ++a) {
      for (int b = 0; b < 3; ++b) R(a, b) = Rm.at<double>(a, b);
      t(a) = tvec.at<double>(a);
    }
  };
  auto source_q = [](const Mat3& R, const Vec3& t) -> Vec3 { return -R.transpose() * t; };
  // Reprojection RMS (mm) of a pose and intrinsics (pixels).
  auto rms_mm = [&](const Mat3& R, const Vec3& t, double fx, double fy, double cx, double cy) {
    double ss = 0;
    for (size_t i = 0; i < c.q.size(); ++i) {
      const Vec3 p = R * c.q[i] + t;
      const Vec2 px(cx + fx * p.x() / p.z(), cy + fy * p.y() / p.z());
      ss += Vec2((px.x() - image[i].x) * im.du_mm, (px.y() - image[i].y) * im.dv_mm).squaredNorm();
    }
    return std::sqrt(ss / static_cast<double>(c.q.size()));
  };
  const Mat3 R_ours = T_s_q.linear();
  const Vec3 t_ours = T_s_q.translation();
  try {
    cv::Mat rvec, tvec;
    if (!cv::solvePnP(object, image, K, no_distortion, rvec, tvec, false, cv::SOLVEPNP_ITERATIVE)) {
      out.skipped = "cv::solvePnP found no pose";
      return out;
    }
    Mat3 R;
    Vec3 t;
    to_eigen(rvec, tvec, R, t);
    out.pnp_rotation_deg = rotation_angle_deg(R_ours.transpose() * R);
    out.pnp_translation_mm = (t - t_ours).norm();
    out.pnp_source_mm = (source_q(R, t) - source_q(R_ours, t_ours)).norm();
    out.pnp_rms_mm =
        rms_mm(R, t, im.f_mm / im.du_mm, im.f_mm / im.dv_mm, im.r0_mm / im.du_mm, im.s0_mm / im.dv_mm);

    // calibrateCamera from the DLT's intrinsics: its own estimate.
    cv::Mat K0 = (cv::Mat_<double>(3, 3) << f_start_mm / im.du_mm, 0, c_start_mm.x() / im.du_mm, 0,
                  f_start_mm / im.dv_mm, c_start_mm.y() / im.dv_mm, 0, 0, 1);
    cv::Mat dist = cv::Mat::zeros(5, 1, CV_64F);
    std::vector<std::vector<cv::Point3f>> objects(1);
    std::vector<std::vector<cv::Point2f>> images(1);
    // calibrateCamera takes float points (24 bits: ~1e-5 mm at a target's 100 mm, ~3e-5 px at 440 px).
    for (size_t i = 0; i < c.q.size(); ++i) {
      const Vec3& q = c.q[i];
      objects[0].emplace_back(static_cast<float>(q.x()), static_cast<float>(q.y()),
                              static_cast<float>(q.z()));
      images[0].emplace_back(static_cast<float>(image[i].x), static_cast<float>(image[i].y));
    }
    std::vector<cv::Mat> rvecs, tvecs;
    const int flags = cv::CALIB_USE_INTRINSIC_GUESS | cv::CALIB_FIX_ASPECT_RATIO |
                      cv::CALIB_ZERO_TANGENT_DIST | cv::CALIB_FIX_K1 | cv::CALIB_FIX_K2 | cv::CALIB_FIX_K3;
    const cv::Size size(im.cols, im.rows);
    cv::calibrateCamera(objects, images, size, K0, dist, rvecs, tvecs, flags,
                        cv::TermCriteria(cv::TermCriteria::COUNT + cv::TermCriteria::EPS, 200, 1e-15));
    to_eigen(rvecs[0], tvecs[0], R, t);
    out.cc_f_mm = K0.at<double>(0, 0) * im.du_mm;
    out.cc_r0_mm = K0.at<double>(0, 2) * im.du_mm;
    out.cc_s0_mm = K0.at<double>(1, 2) * im.dv_mm;
    out.cc_df_mm = out.cc_f_mm - im.f_mm;
    out.cc_dr0_mm = out.cc_r0_mm - im.r0_mm;
    out.cc_ds0_mm = out.cc_s0_mm - im.s0_mm;
    out.cc_source_mm = (source_q(R, t) - source_q(R_ours, t_ours)).norm();
    out.cc_rms_mm =
        rms_mm(R, t, K0.at<double>(0, 0), K0.at<double>(1, 1), K0.at<double>(0, 2), K0.at<double>(1, 2));
    out.done = true;
  } catch (const cv::Exception& e) {
    std::string m = e.what();
    std::replace(m.begin(), m.end(), '\n', ' ');
    out.skipped = "OpenCV: " + m;
  }
  return out;
}

}  // namespace

// ---------------------------------------------------------------------------------------------
// Pinhole imagers
// ---------------------------------------------------------------------------------------------

Vec2 PinholeImager::project_w(const Vec3& p_w, const std::string& what) const {
  const Vec3 p = T_w_s.inverse() * p_w;
  if (!(p.z() > 0))
    fail(what, "the point [" + str(p_w.x()) + ", " + str(p_w.y()) + ", " + str(p_w.z()) +
                   "] is behind the source of imager \"" + name + "\" (z = " + str(p.z()) + " mm in S)");
  return Vec2(r0_mm + f_mm * p.x() / p.z(), s0_mm + f_mm * p.y() / p.z());
}

Vec2 PinholeImager::project_px(const Vec3& p_w, const std::string& what) const {
  const Vec2 m = project_w(p_w, what);
  return Vec2(m.x() / du_mm, m.y() / dv_mm);
}

Imager PinholeImager::to_imager(const std::string& what) const {
  return imager_from_pinhole(name, f_mm, r0_mm, s0_mm, cols, rows, du_mm, dv_mm, T_w_s.matrix(), what);
}

PinholeImager pinhole_from_imager(const Imager& im, const std::string& what) {
  if (im.distortion) fail(what, "the imager carries a distortion model: it has no pinhole form");
  PinholeImager p;
  p.name = im.name;
  p.cols = im.cols, p.rows = im.rows, p.du_mm = im.du_mm, p.dv_mm = im.dv_mm;
  const Vec3 n = im.u_w.cross(im.v_w);
  Mat3 R;
  R << im.u_w, im.v_w, n;
  const Vec3 p00 = im.pixel_center_w(0, 0) - im.source_w_mm;
  const Vec3 p00_s = R.transpose() * p00;
  if (!(p00_s.z() > 0))
    fail(what, "u x v points from the detector towards the source: a mirrored imager has no pinhole form");
  p.f_mm = p00_s.z();
  p.r0_mm = -p00_s.x();
  p.s0_mm = -p00_s.y();
  p.T_w_s.linear() = R;
  p.T_w_s.translation() = im.source_w_mm;
  return p;
}

Mat4 relative_pose(const Eigen::Isometry3d& T_w_s0, const Eigen::Isometry3d& T_w_s1) {
  return (T_w_s0.inverse() * T_w_s1).matrix();
}

// ---------------------------------------------------------------------------------------------
// Calibration
// ---------------------------------------------------------------------------------------------

bool projection_residuals(const Mat3& R0, const Vec3& c_q, const std::vector<Vec3>& q_mm,
                          const std::vector<Vec2>& m_mm, const double* x, double* r, double* J) {
  const Vec3 w(x[0], x[1], x[2]), t_c(x[3], x[4], x[5]);
  const double f = x[6], r0 = x[7], s0 = x[8];
  const Mat3 Rw = exp_so3(w);
  const Mat3 Jl = left_jacobian(w);
  for (size_t i = 0; i < q_mm.size(); ++i) {
    const Vec3 v = Rw * (R0 * (q_mm[i] - c_q));  // exp([w]x) R0 (q - c_q)
    const Vec3 p = v + t_c;
    if (!(p.z() > 0)) return false;  // behind the source: outside the model's domain
    const double iz = 1.0 / p.z();
    r[2 * i] = r0 + f * p.x() * iz - m_mm[i].x();
    r[2 * i + 1] = s0 + f * p.y() * iz - m_mm[i].y();
    if (!J) continue;
    Eigen::Matrix<double, 2, 3> dp;  // d(r, s) / dp
    dp << f * iz, 0, -f * p.x() * iz * iz, 0, f * iz, -f * p.y() * iz * iz;
    const Eigen::Matrix<double, 2, 3> dw = dp * (-skew(v) * Jl);
    double* row0 = J + 2 * i * 9;
    double* row1 = row0 + 9;
    for (int k = 0; k < 3; ++k) {
      row0[k] = dw(0, k), row1[k] = dw(1, k);
      row0[3 + k] = dp(0, k), row1[3 + k] = dp(1, k);
    }
    row0[6] = p.x() * iz, row1[6] = p.y() * iz;
    row0[7] = 1, row1[7] = 0;
    row0[8] = 0, row1[8] = 1;
  }
  return true;
}

ProjectionFit calibrate_imager(const std::vector<Vec3>& fiducials_mm, const ProjectionView& view,
                               const ProjectionOptions& options, const std::string& what) {
  if (!(view.du_mm > 0 && view.dv_mm > 0 && std::isfinite(view.du_mm) && std::isfinite(view.dv_mm)))
    fail(what, "detector.spacing must be finite and > 0");
  if (view.cols < 1 || view.rows < 1 || view.cols > 65536 || view.rows > 65536)
    fail(what, "detector.pixels must be 1..65536");
  const Correspondences c = correspondences(fiducials_mm, view, what);
  const size_t n = c.q.size();

  // Step 1.
  const DltStart start = dlt(c, what);
  PoseFrame frame;
  frame.R0 = start.R;
  for (const Vec3& q : c.q) frame.c_q += q;
  frame.c_q /= static_cast<double>(n);
  double radius_mm = 0;  // RMS distance of the fiducials from their centroid
  for (const Vec3& q : c.q) radius_mm += (q - frame.c_q).squaredNorm();
  radius_mm = std::sqrt(radius_mm / static_cast<double>(n));
  const Vec3 t_c0 = start.R * frame.c_q + start.t;

  std::vector<Vec3> p_s(n);
  auto pose_points = [&](const Vec3& w, const Vec3& t_c) {
    const Mat3 R = frame.rotation(w);
    bool front = true;
    for (size_t i = 0; i < n; ++i) {
      p_s[i] = R * (c.q[i] - frame.c_q) + t_c;
      front = front && p_s[i].z() > 0;
    }
    return front;
  };
  // The variable-projection cost of step 2: the RMS distance after the linear f, r0, s0.
  auto projected_cost = [&](const Vec3& w, const Vec3& t_c, Vec3* frs_out) {
    Vec3 frs;
    if (!pose_points(w, t_c) || !solve_intrinsics(p_s, c.m, frs) || !(frs(0) > 0)) return -1.0;
    if (frs_out) *frs_out = frs;
    return rms_of(p_s, c.m, frs);
  };
  ProjectionFit fit;
  Vec3 frs_start;
  fit.dlt_rms_mm = projected_cost(Vec3::Zero(), t_c0, &frs_start);
  if (!(fit.dlt_rms_mm >= 0))
    fail(what, "the DLT start gives no positive focal length f (a mirrored or degenerate configuration)");

  // Step 2: Nelder-Mead over the pose.
  const double rot_unit = 1.0 / radius_mm;  // rad moving a fiducial by ~1 mm
  Problem nm;
  nm.n = 6;
  nm.scale = {rot_unit, rot_unit, rot_unit, 1, 1, 1};
  nm.initial_step = nm.scale;
  nm.cost = [&](const double* x, double* cost, double*) {
    const double e = projected_cost(Vec3(x[0], x[1], x[2]), Vec3(x[3], x[4], x[5]), nullptr);
    if (!(e >= 0)) return false;
    *cost = e;
    return true;
  };
  OptimizerOptions nmo;
  nmo.kind = OptimizerKind::kNelderMead;
  nmo.max_evaluations = options.nelder_mead_evaluations;
  nmo.step_tolerance = 1e-9;
  nmo.cost_tolerance = 1e-15;
  const std::vector<double> x0 = {0, 0, 0, t_c0.x(), t_c0.y(), t_c0.z()};
  const auto t_nm = std::chrono::steady_clock::now();
  const registration::OptimizerSummary s_nm = registration::minimize(nm, x0, nmo);
  if (!s_nm.ok()) fail(what, "Nelder-Mead: " + s_nm.termination + " (" + s_nm.detail + ")");
  Vec3 w(s_nm.x[0], s_nm.x[1], s_nm.x[2]), t_c(s_nm.x[3], s_nm.x[4], s_nm.x[5]), frs;
  fit.nelder_mead = stage(s_nm, projected_cost(w, t_c, &frs));
  fit.nelder_mead.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t_nm).count();
  // Re-centre the rotation on the result: w = 0 from here on.
  frame.R0 = frame.rotation(w);
  w.setZero();

  // Step 3: Levenberg-Marquardt over all 9.
  Problem lm;
  lm.n = 9;
  lm.scale = {rot_unit, rot_unit, rot_unit, 1, 1, 1, 1, 1, 1};
  lm.initial_step = lm.scale;
  lm.residual_count = static_cast<int>(2 * n);
  lm.residuals = [&](const double* x, double* r, double* J) { return residuals_at(frame, c, x, r, J); };
  std::vector<double> x = {0, 0, 0, t_c.x(), t_c.y(), t_c.z(), frs(0), frs(1), frs(2)};
  if (options.refine) {
    OptimizerOptions lmo;
    lmo.kind = OptimizerKind::kLevenbergMarquardt;
    lmo.max_evaluations = options.lm_evaluations;
    lmo.step_tolerance = 1e-12;
    lmo.cost_tolerance = 1e-20;
    lmo.gradient_tolerance = 1e-16;
    const auto t_lm = std::chrono::steady_clock::now();
    const registration::OptimizerSummary s_lm = registration::minimize(lm, x, lmo);
    if (!s_lm.ok()) fail(what, "Levenberg-Marquardt: " + s_lm.termination + " (" + s_lm.detail + ")");
    x = s_lm.x;  // the best point evaluated: never worse than the start
    fit.levenberg_marquardt = stage(s_lm, std::sqrt(2 * s_lm.final_cost / static_cast<double>(n)));
    fit.levenberg_marquardt.seconds =
        std::chrono::duration<double>(std::chrono::steady_clock::now() - t_lm).count();
    frame.R0 = frame.rotation(Vec3(x[0], x[1], x[2]));
    x[0] = x[1] = x[2] = 0;
  }
  t_c = Vec3(x[3], x[4], x[5]);
  if (!(x[6] > 0)) fail(what, "the fit gives f = " + str(x[6]) + " mm <= 0");

  // The result, its residuals and covariance (at w = 0).
  const Eigen::Isometry3d T_s_q = frame.T_s_q(Vec3::Zero(), t_c);
  fit.imager.name = view.name;
  fit.imager.f_mm = x[6];
  fit.imager.r0_mm = x[7];
  fit.imager.s0_mm = x[8];
  fit.imager.cols = view.cols, fit.imager.rows = view.rows;
  fit.imager.du_mm = view.du_mm, fit.imager.dv_mm = view.dv_mm;
  fit.imager.T_w_s = T_s_q.inverse();
  fit.points_used = static_cast<int>(n);
  std::vector<double> r(2 * n), J(2 * n * 9);
  if (!residuals_at(frame, c, x.data(), r.data(), J.data()))
    fail(what, "a seen fiducial is behind the fitted source");
  fit.residuals_mm.assign(fiducials_mm.size(), std::nullopt);
  double ss = 0;
  for (size_t i = 0; i < n; ++i) {
    const Vec2 e(r[2 * i], r[2 * i + 1]);
    fit.residuals_mm[c.index[i]] = e;
    ss += e.squaredNorm();
    fit.max_mm = std::max(fit.max_mm, e.norm());
  }
  fit.rms_mm = std::sqrt(ss / static_cast<double>(n));
  const Eigen::Map<const Eigen::Matrix<double, Eigen::Dynamic, 9, Eigen::RowMajor>> Jm(
      J.data(), static_cast<Eigen::Index>(2 * n), 9);
  Eigen::Matrix<double, 9, 1> unit;
  unit << rot_unit, rot_unit, rot_unit, 1, 1, 1, 1, 1, 1;
  const Eigen::JacobiSVD<Eigen::MatrixXd> jsvd(Jm * unit.asDiagonal());
  fit.condition = jsvd.singularValues()(0) / jsvd.singularValues()(8);
  if (2 * n > 9) {
    const double sigma2 = ss / static_cast<double>(2 * n - 9);
    const Eigen::Matrix<double, 9, 9> C = sigma2 * (Jm.transpose() * Jm).inverse();
    fit.sigma_f_mm = std::sqrt(std::max(0.0, C(6, 6)));
    fit.sigma_r0_mm = std::sqrt(std::max(0.0, C(7, 7)));
    fit.sigma_s0_mm = std::sqrt(std::max(0.0, C(8, 8)));
    // The source in Q: c_q - R^T t_c, with R = exp([w]x) R0 at w = 0.
    const Mat3 R = frame.R0;
    Eigen::Matrix<double, 3, 9> G = Eigen::Matrix<double, 3, 9>::Zero();
    G.leftCols<3>() = -R.transpose() * skew(t_c);
    G.block<3, 3>(0, 3) = -R.transpose();
    fit.sigma_source_mm = std::sqrt(std::max(0.0, (G * C * G.transpose()).trace() / 3.0));
  }
  if (options.opencv_check)
    fit.opencv = opencv_check(c, fit, T_s_q, frs_start(0), Vec2(frs_start(1), frs_start(2)));
  else
    fit.opencv.skipped = "not asked for";
  return fit;
}

ProjectionCalibration calibrate_projection(const ProjectionTarget& target, const ProjectionOptions& options,
                                           const std::string& what) {
  if (target.imagers.empty()) fail(what, "imagers: no imager to calibrate");
  ProjectionCalibration out;
  for (size_t k = 0; k < target.imagers.size(); ++k)
    out.imagers.push_back(calibrate_imager(target.fiducials_mm, target.imagers[k], options,
                                           what + ": imagers[" + std::to_string(k) + "]"));
  if (out.imagers.size() >= 2)
    out.S0_T_S1 = relative_pose(out.imagers[0].imager.T_w_s, out.imagers[1].imager.T_w_s);
  return out;
}

// ---------------------------------------------------------------------------------------------
// JSON
// ---------------------------------------------------------------------------------------------

ProjectionTarget target_from_json(const json& j, const std::string& file) {
  using namespace strict_json;
  Fields top(j, "", file);
  ProjectionTarget t;
  const json& fid = top.required("fiducials_mm");
  if (!fid.is_array()) fail(file, "fiducials_mm: must be an array of [x, y, z]");
  if (fid.size() > kMaxFiducials)
    fail(file, "fiducials_mm: " + std::to_string(fid.size()) + " fiducials, more than " +
                   std::to_string(kMaxFiducials));
  for (size_t i = 0; i < fid.size(); ++i)
    t.fiducials_mm.push_back(vec3(fid[i], file, "fiducials_mm[" + std::to_string(i) + "]"));
  const json& ims = top.required("imagers");
  if (!ims.is_array() || ims.empty()) fail(file, "imagers: must be a non-empty array");
  if (ims.size() > 64) fail(file, "imagers: " + std::to_string(ims.size()) + " imagers, more than 64");
  std::set<std::string> names;
  for (size_t k = 0; k < ims.size(); ++k) {
    const std::string path = "imagers[" + std::to_string(k) + "]";
    Fields f(ims[k], path, file);
    ProjectionView v;
    v.name = string(f.required("name"), file, path + ".name");
    if (v.name.empty()) f.error_at("name", "must not be empty");
    if (!names.insert(v.name).second) f.error_at("name", "duplicate imager name \"" + v.name + "\"");
    const std::string dp = path + ".detector";
    Fields d(f.required("detector"), dp, file);
    const json& px = d.required("pixels");
    if (!px.is_array() || px.size() != 2) fail(file, dp + ".pixels: must be [columns, rows]");
    v.cols = static_cast<int>(integer(px[0], file, dp + ".pixels[0]", 1, 65536));
    v.rows = static_cast<int>(integer(px[1], file, dp + ".pixels[1]", 1, 65536));
    const auto sp = numbers(d.required("spacing"), file, dp + ".spacing", 2);
    if (!(sp[0] > 0) || !(sp[1] > 0)) fail(file, dp + ".spacing: must be > 0");
    v.du_mm = sp[0], v.dv_mm = sp[1];
    d.finish();
    const bool mm = f.has("points_mm"), pxl = f.has("points_px");
    if (mm == pxl) f.error("give exactly one of \"points_mm\" and \"points_px\"");
    const std::string key = mm ? "points_mm" : "points_px";
    const json& pts = f.required(key);
    if (!pts.is_array()) f.error_at(key, "must be an array of [r, s] or null");
    if (pts.size() != t.fiducials_mm.size())
      f.error_at(key, std::to_string(pts.size()) + " points for " + std::to_string(t.fiducials_mm.size()) +
                          " fiducials (mismatched counts)");
    for (size_t i = 0; i < pts.size(); ++i) {
      if (pts[i].is_null()) {
        v.points_mm.emplace_back(std::nullopt);
        continue;
      }
      const auto p = numbers(pts[i], file, path + "." + key + "[" + std::to_string(i) + "]", 2);
      // eq. 6.41: pixels times the known pitch are imager-surface mm.
      v.points_mm.emplace_back(mm ? Vec2(p[0], p[1]) : Vec2(p[0] * v.du_mm, p[1] * v.dv_mm));
    }
    f.finish();
    t.imagers.push_back(std::move(v));
  }
  top.finish();
  return t;
}

json target_to_json(const ProjectionTarget& t) {
  json fid = json::array();
  for (const Vec3& q : t.fiducials_mm) fid.push_back({q.x(), q.y(), q.z()});
  json ims = json::array();
  for (const ProjectionView& v : t.imagers) {
    json pts = json::array();
    for (const auto& p : v.points_mm) pts.push_back(p ? json{p->x(), p->y()} : json(nullptr));
    ims.push_back({{"name", v.name},
                   {"detector", {{"pixels", {v.cols, v.rows}}, {"spacing", {v.du_mm, v.dv_mm}}}},
                   {"points_mm", pts}});
  }
  return {{"fiducials_mm", fid}, {"imagers", ims}};
}

json mat4_to_json(const Mat4& T) {
  json rows = json::array();
  for (int r = 0; r < 4; ++r) rows.push_back({T(r, 0), T(r, 1), T(r, 2), T(r, 3)});
  return rows;
}

json pinhole_to_json(const PinholeImager& im) {
  Mat4 T = im.T_w_s.matrix();
  T.row(3) << 0, 0, 0, 1;  // exactly (Isometry3d keeps it, but a pasted scene checks it)
  return {{"name", im.name},
          {"pinhole",
           {{"f", im.f_mm},
            {"r0", im.r0_mm},
            {"s0", im.s0_mm},
            {"pixels", {im.cols, im.rows}},
            {"spacing", {im.du_mm, im.dv_mm}}}},
          {"T_w_s", mat4_to_json(T)}};
}

json calibration_to_json(const ProjectionCalibration& c) {
  json ims = json::array(), rms = json::object(), report = json::object();
  auto stage_json = [](const StageSummary& s) {
    return json{{"termination", s.termination}, {"detail", s.detail}, {"evaluations", s.evaluations},
                {"iterations", s.iterations},   {"rms_mm", s.rms_mm}, {"seconds", s.seconds}};
  };
  for (const ProjectionFit& f : c.imagers) {
    ims.push_back(pinhole_to_json(f.imager));
    rms[f.imager.name] = f.rms_mm;
    json res = json::array();
    for (const auto& e : f.residuals_mm) res.push_back(e ? json{e->x(), e->y()} : json(nullptr));
    json cv = {{"done", f.opencv.done}};
    if (f.opencv.done) {
      cv["solvePnP"] = {{"rotation_deg", f.opencv.pnp_rotation_deg},
                        {"translation_mm", f.opencv.pnp_translation_mm},
                        {"source_mm", f.opencv.pnp_source_mm},
                        {"rms_mm", f.opencv.pnp_rms_mm}};
      cv["calibrateCamera"] = {{"f_mm", f.opencv.cc_f_mm},           {"r0_mm", f.opencv.cc_r0_mm},
                               {"s0_mm", f.opencv.cc_s0_mm},         {"df_mm", f.opencv.cc_df_mm},
                               {"dr0_mm", f.opencv.cc_dr0_mm},       {"ds0_mm", f.opencv.cc_ds0_mm},
                               {"source_mm", f.opencv.cc_source_mm}, {"rms_mm", f.opencv.cc_rms_mm}};
    } else {
      cv["skipped"] = f.opencv.skipped;
    }
    report[f.imager.name] = {{"points_used", f.points_used},
                             {"rms_mm", f.rms_mm},
                             {"max_mm", f.max_mm},
                             {"residuals_mm", res},
                             {"dlt_rms_mm", f.dlt_rms_mm},
                             {"nelder_mead", stage_json(f.nelder_mead)},
                             {"levenberg_marquardt", stage_json(f.levenberg_marquardt)},
                             {"sigma",
                              {{"f_mm", f.sigma_f_mm},
                               {"r0_mm", f.sigma_r0_mm},
                               {"s0_mm", f.sigma_s0_mm},
                               {"source_mm", f.sigma_source_mm}}},
                             {"condition", f.condition},
                             {"opencv", cv}};
  }
  return {{"imagers", ims},
          {"rms_mm", rms},
          {"S0_T_S1", c.S0_T_S1 ? mat4_to_json(*c.S0_T_S1) : json(nullptr)},
          {"report", report}};
}

// ---------------------------------------------------------------------------------------------
// Synthetic targets
// ---------------------------------------------------------------------------------------------

std::vector<Vec3> target58_fiducials_mm() {
  // The R2 low-discrepancy sequence (Roberts 2018) on each face, 15 mm from its edges.
  const double g = 1.32471795724474602596;  // the plastic number
  const double a1 = 1.0 / g, a2 = 1.0 / (g * g);
  const double hx = 115, hy = 100, hz = 75, margin = 15;
  std::vector<Vec3> out;
  int n = 0;
  auto face = [&](int count, auto place) {
    for (int k = 0; k < count; ++k, ++n) {
      const double u = std::fmod(0.5 + a1 * (n + 1), 1.0), v = std::fmod(0.5 + a2 * (n + 1), 1.0);
      out.push_back(place(u, v));
    }
  };
  auto lerp = [&](double h, double t) { return -h + margin + t * (2 * (h - margin)); };
  face(14, [&](double u, double v) { return Vec3(lerp(hx, u), lerp(hy, v), hz); });   // top
  face(11, [&](double u, double v) { return Vec3(lerp(hx, u), -hy, lerp(hz, v)); });  // front
  face(11, [&](double u, double v) { return Vec3(lerp(hx, u), hy, lerp(hz, v)); });   // back
  face(11, [&](double u, double v) { return Vec3(-hx, lerp(hy, u), lerp(hz, v)); });  // left
  face(11, [&](double u, double v) { return Vec3(hx, lerp(hy, u), lerp(hz, v)); });   // right
  return out;
}

std::vector<Vec3> cube18_fiducials_mm() {
  const double half = 0.5 * 228.6, pitch = 92.075;
  std::vector<Vec3> out;
  for (double z : {-half, half})
    for (int i = -1; i <= 1; ++i)
      for (int j = -1; j <= 1; ++j) out.emplace_back(i * pitch, j * pitch, z);
  return out;
}

std::vector<PinholeImager> synthetic_imagers() {
  // S from the source, a point the Z axis aims at and the world direction of the image's X axis.
  auto make = [](const std::string& name, const Vec3& source, const Vec3& aim, const Vec3& x_hint, double f,
                 double r0, double s0) {
    PinholeImager p;
    p.name = name;
    p.f_mm = f, p.r0_mm = r0, p.s0_mm = s0;
    p.cols = p.rows = 440;
    p.du_mm = p.dv_mm = 1.0;
    const Vec3 z = (aim - source).normalized();
    const Vec3 y = z.cross(x_hint).normalized();
    const Vec3 x = y.cross(z);
    p.T_w_s.linear() << x, y, z;
    p.T_w_s.translation() = source;
    return p;
  };
  return {make("a", Vec3(-40, -700, 60), Vec3(15, 0, -10), Vec3(1, 0, 0.05), 1000.0, 223.7, 216.2),
          make("b", Vec3(-700, 30, -50), Vec3(0, 12, 8), Vec3(0.03, 1, -0.04), 1012.5, 215.3, 224.8)};
}

namespace {
// A fixed Gaussian generator: mt19937_64 is specified bit for bit; the uniform and Box-Muller steps
// are written out (std::normal_distribution differs between standard libraries).
class Gaussian {
 public:
  explicit Gaussian(uint64_t seed) : rng_(seed) {}
  double operator()() {
    if (has_) {
      has_ = false;
      return spare_;
    }
    const double u1 = (static_cast<double>(rng_() >> 11) + 1.0) * 0x1.0p-53;  // (0, 1]
    const double u2 = static_cast<double>(rng_() >> 11) * 0x1.0p-53;
    const double r = std::sqrt(-2.0 * std::log(u1));
    spare_ = r * std::sin(2 * kPi * u2);
    has_ = true;
    return r * std::cos(2 * kPi * u2);
  }

 private:
  std::mt19937_64 rng_;
  bool has_ = false;
  double spare_ = 0;
};
}  // namespace

ProjectionTarget synthesize_target(const std::vector<Vec3>& fiducials_mm,
                                   const std::vector<PinholeImager>& imagers, double noise_mm, uint64_t seed,
                                   const std::string& what) {
  if (!(noise_mm >= 0) || !std::isfinite(noise_mm)) fail(what, "noise must be finite and >= 0");
  ProjectionTarget t;
  t.fiducials_mm = fiducials_mm;
  Gaussian gauss(seed);
  for (size_t k = 0; k < imagers.size(); ++k) {
    const PinholeImager& im = imagers[k];
    ProjectionView v;
    v.name = im.name;
    v.cols = im.cols, v.rows = im.rows, v.du_mm = im.du_mm, v.dv_mm = im.dv_mm;
    for (size_t i = 0; i < fiducials_mm.size(); ++i) {
      const Vec2 m = im.project_w(fiducials_mm[i], what + ": imagers[" + std::to_string(k) +
                                                       "]: fiducials_mm[" + std::to_string(i) + "]");
      const double nr = gauss(), ns = gauss();  // drawn for every fiducial: the same noise whatever is seen
      const Vec2 px(m.x() / im.du_mm, m.y() / im.dv_mm);
      const bool inside =
          px.x() >= -0.5 && px.y() >= -0.5 && px.x() <= im.cols - 0.5 && px.y() <= im.rows - 0.5;
      v.points_mm.emplace_back(inside ? std::optional<Vec2>(m + noise_mm * Vec2(nr, ns)) : std::nullopt);
    }
    t.imagers.push_back(std::move(v));
  }
  return t;
}

RecoveryError recovery_error(const PinholeImager& truth, const PinholeImager& est,
                             const std::vector<Vec3>& fiducials_mm) {
  RecoveryError e;
  e.f_mm = std::abs(est.f_mm - truth.f_mm);
  e.r0_mm = std::abs(est.r0_mm - truth.r0_mm);
  e.s0_mm = std::abs(est.s0_mm - truth.s0_mm);
  e.source_mm = (est.T_w_s.translation() - truth.T_w_s.translation()).norm();
  e.rotation_deg = rotation_angle_deg(truth.T_w_s.linear().transpose() * est.T_w_s.linear());
  Vec3 lo = Vec3::Constant(std::numeric_limits<double>::infinity()), hi = -lo;
  for (const Vec3& q : fiducials_mm) lo = lo.cwiseMin(q), hi = hi.cwiseMax(q);
  for (int i = 0; i < 5; ++i)
    for (int j = 0; j < 5; ++j)
      for (int k = 0; k < 5; ++k) {
        const Vec3 p = lo + (hi - lo).cwiseProduct(Vec3(i, j, k) / 4.0);
        e.image_mm = std::max(
            e.image_mm, (est.project_w(p, "recovery_error") - truth.project_w(p, "recovery_error")).norm());
      }
  return e;
}

// ---------------------------------------------------------------------------------------------
// Film/digitizer
// ---------------------------------------------------------------------------------------------

void Digitizer::validate(const std::string& what) const {
  if (!std::isfinite(theta_deg) || !offset_mm.allFinite()) fail(what, "theta and the offset must be finite");
  if (!(pitch_u_mm > 0 && pitch_v_mm > 0 && std::isfinite(pitch_u_mm) && std::isfinite(pitch_v_mm)))
    fail(what, "the pitch must be finite and > 0");
}

namespace {
Eigen::Matrix2d rot2(double theta_deg) {
  const double t = theta_deg * kDegToRad;
  Eigen::Matrix2d R;
  R << std::cos(t), -std::sin(t), std::sin(t), std::cos(t);
  return R;
}
}  // namespace

Vec2 digitizer_px_from_film_mm(const Digitizer& d, const Vec2& film_mm) {
  const Vec2 scanned = rot2(d.theta_deg) * film_mm + d.offset_mm;  // eq. 6.37, before the scaling
  return Vec2(scanned.x() / d.pitch_u_mm, scanned.y() / d.pitch_v_mm);
}

Vec2 digitizer_film_mm_from_px(const Digitizer& d, const Vec2& px) {
  return rot2(d.theta_deg).transpose() * (Vec2(px.x() * d.pitch_u_mm, px.y() * d.pitch_v_mm) - d.offset_mm);
}

PinholeImager compose_film_digitizer(const PinholeImager& film, const Digitizer& d, int cols, int rows,
                                     const std::string& what) {
  d.validate(what);
  if (cols < 1 || rows < 1 || cols > 65536 || rows > 65536) fail(what, "pixels must be 1..65536");
  PinholeImager out = film;
  out.cols = cols, out.rows = rows;
  out.du_mm = d.pitch_u_mm, out.dv_mm = d.pitch_v_mm;
  // eq. 6.39-6.40: S' = Rz(theta) S; the effective centre of projection R(theta) (r0, s0) + (u0, v0).
  const Vec2 c = rot2(d.theta_deg) * Vec2(film.r0_mm, film.s0_mm) + d.offset_mm;
  out.r0_mm = c.x(), out.s0_mm = c.y();
  Mat3 Rz = Mat3::Identity();
  Rz.topLeftCorner<2, 2>() = rot2(d.theta_deg);
  out.T_w_s.linear() = film.T_w_s.linear() * Rz.transpose();
  return out;
}

}  // namespace drrlab::calib
