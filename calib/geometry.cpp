#include "calib/geometry.h"

#include <algorithm>
#include <cmath>
#include <complex>
#include <limits>

#include "core/error.h"

namespace drrlab::calib {

namespace {

template <class V>
void check_finite(const std::vector<V>& points, const std::string& what, const std::string& name) {
  for (size_t i = 0; i < points.size(); ++i)
    if (!points[i].allFinite()) fail(what, name + "[" + std::to_string(i) + "] is not finite");
}

// Hartley's normalisation: the similarity moving the points' centroid to 0 and their mean distance to
// sqrt(2).
Mat3 hartley(const std::vector<Vec2>& p, const std::string& what) {
  Vec2 c = Vec2::Zero();
  for (const Vec2& q : p) c += q;
  c /= static_cast<double>(p.size());
  double d = 0;
  for (const Vec2& q : p) d += (q - c).norm();
  d /= static_cast<double>(p.size());
  if (!(d > 0)) fail(what, "all points coincide");
  const double s = std::sqrt(2.0) / d;
  Mat3 T;
  T << s, 0, -s * c.x(), 0, s, -s * c.y(), 0, 0, 1;
  return T;
}

}  // namespace

Vec2 apply_homography(const Mat3& H, const Vec2& p, const std::string& what) {
  const Vec3 q = H * Vec3(p.x(), p.y(), 1.0);
  const double scale = std::max({std::abs(q.x()), std::abs(q.y()), 1e-300});
  if (!(std::abs(q.z()) > 1e-14 * scale))
    fail(what, "the point maps to infinity (on the homography's vanishing line)");
  return Vec2(q.x() / q.z(), q.y() / q.z());
}

Mat3 homography_h22_one(const Mat3& H, const std::string& what) {
  if (!(std::abs(H(2, 2)) > 1e-12 * H.norm()))
    fail(what, "H[2][2] is 0: the homography cannot be written with h22 = 1");
  return H / H(2, 2);
}

HomographyFit fit_homography(const std::vector<Vec2>& from, const std::vector<Vec2>& to,
                             const std::string& what) {
  if (from.size() != to.size())
    fail(what,
         "mismatched point counts: " + std::to_string(from.size()) + " and " + std::to_string(to.size()));
  if (from.size() < 4) fail(what, "a homography needs at least 4 points, got " + std::to_string(from.size()));
  check_finite(from, what, "from");
  check_finite(to, what, "to");
  const Mat3 Tf = hartley(from, what), Tt = hartley(to, what);
  const int n = static_cast<int>(from.size());
  Eigen::MatrixXd A(2 * n, 9);
  for (int i = 0; i < n; ++i) {
    const Vec2 a = (Tf * Vec3(from[i].x(), from[i].y(), 1)).head<2>();
    const Vec2 b = (Tt * Vec3(to[i].x(), to[i].y(), 1)).head<2>();
    // b x (H a) = 0: two independent rows per point.
    A.row(2 * i) << 0, 0, 0, -a.x(), -a.y(), -1, b.y() * a.x(), b.y() * a.y(), b.y();
    A.row(2 * i + 1) << a.x(), a.y(), 1, 0, 0, 0, -b.x() * a.x(), -b.x() * a.y(), -b.x();
  }
  const Eigen::JacobiSVD<Eigen::MatrixXd> svd(A, Eigen::ComputeFullV);
  const auto& sv = svd.singularValues();
  HomographyFit fit;
  // The smallest singular value is ~0 at a fit; the next one must stand clear of it (rank 8).
  fit.condition = sv(7) / std::max(sv(8), 1e-300);
  if (!(sv(7) > 1e-10 * sv(0)))
    fail(what, "degenerate point configuration (collinear points): the homography is not determined");
  const Eigen::VectorXd h = svd.matrixV().col(8);
  Mat3 Hn;
  Hn << h(0), h(1), h(2), h(3), h(4), h(5), h(6), h(7), h(8);
  Mat3 H = Tt.inverse() * Hn * Tf;
  H /= H.norm();
  if (H(2, 2) < 0) H = -H;
  fit.H = H;
  double se = 0;
  for (int i = 0; i < n; ++i) {
    const double e = (apply_homography(H, from[i], what) - to[i]).norm();
    se += e * e, fit.max = std::max(fit.max, e);
  }
  fit.rms = std::sqrt(se / n);
  return fit;
}

RigidFit absolute_orientation(const std::vector<Vec3>& a, const std::vector<Vec3>& b,
                              const std::string& what) {
  if (a.size() != b.size())
    fail(what, "mismatched point counts: " + std::to_string(a.size()) + " and " + std::to_string(b.size()));
  if (a.size() < 3)
    fail(what, "absolute orientation needs at least 3 points, got " + std::to_string(a.size()));
  check_finite(a, what, "a");
  check_finite(b, what, "b");
  const double n = static_cast<double>(a.size());
  Vec3 ca = Vec3::Zero(), cb = Vec3::Zero();
  for (size_t i = 0; i < a.size(); ++i) ca += a[i], cb += b[i];
  ca /= n, cb /= n;
  Mat3 M = Mat3::Zero();  // sum (a_i - ca)(b_i - cb)^T
  double spread = 0;
  for (size_t i = 0; i < a.size(); ++i)
    M += (a[i] - ca) * (b[i] - cb).transpose(), spread += (a[i] - ca).squaredNorm();
  // Collinear points leave the rotation about their line free.
  {
    Mat3 C = Mat3::Zero();
    for (size_t i = 0; i < a.size(); ++i) C += (a[i] - ca) * (a[i] - ca).transpose();
    const Eigen::SelfAdjointEigenSolver<Mat3> es(C);
    if (!(es.eigenvalues()(1) > 1e-12 * std::max(es.eigenvalues()(2), 1e-300)) || !(spread > 0))
      fail(what, "the points are collinear (or coincide): the rotation is not determined");
  }
  // Horn's 4 x 4 symmetric matrix; the unit quaternion of the best rotation is the eigenvector of its
  // largest eigenvalue.
  const double Sxx = M(0, 0), Sxy = M(0, 1), Sxz = M(0, 2), Syx = M(1, 0), Syy = M(1, 1), Syz = M(1, 2),
               Szx = M(2, 0), Szy = M(2, 1), Szz = M(2, 2);
  Eigen::Matrix4d N;
  N << Sxx + Syy + Szz, Syz - Szy, Szx - Sxz, Sxy - Syx,  //
      Syz - Szy, Sxx - Syy - Szz, Sxy + Syx, Szx + Sxz,   //
      Szx - Sxz, Sxy + Syx, -Sxx + Syy - Szz, Syz + Szy,  //
      Sxy - Syx, Szx + Sxz, Syz + Szy, -Sxx - Syy + Szz;
  const Eigen::SelfAdjointEigenSolver<Eigen::Matrix4d> es(N);
  const Eigen::Vector4d q = es.eigenvectors().col(3);
  RigidFit fit;
  fit.R = Eigen::Quaterniond(q(0), q(1), q(2), q(3)).normalized().toRotationMatrix();
  fit.t = cb - fit.R * ca;
  double se = 0;
  for (size_t i = 0; i < a.size(); ++i) {
    const double e = (fit.R * a[i] + fit.t - b[i]).norm();
    se += e * e, fit.max_mm = std::max(fit.max_mm, e);
  }
  fit.rms_mm = std::sqrt(se / n);
  return fit;
}

PivotFit pivot_calibration(const std::vector<Mat3>& R, const std::vector<Vec3>& t, const std::string& what) {
  if (R.size() != t.size())
    fail(what, "mismatched counts: " + std::to_string(R.size()) + " rotations and " +
                   std::to_string(t.size()) + " translations");
  if (R.size() < 3) fail(what, "pivot calibration needs at least 3 poses, got " + std::to_string(R.size()));
  check_finite(t, what, "t");
  for (size_t i = 0; i < R.size(); ++i)
    if (!R[i].allFinite() || (R[i].transpose() * R[i] - Mat3::Identity()).norm() > 1e-6 ||
        R[i].determinant() < 0)
      fail(what, "R[" + std::to_string(i) + "] is not a rotation");
  const int n = static_cast<int>(R.size());
  Eigen::MatrixXd A(3 * n, 6);
  Eigen::VectorXd rhs(3 * n);
  for (int i = 0; i < n; ++i) {
    A.block<3, 3>(3 * i, 0) = R[static_cast<size_t>(i)];
    A.block<3, 3>(3 * i, 3) = -Mat3::Identity();
    rhs.segment<3>(3 * i) = -t[static_cast<size_t>(i)];
  }
  const Eigen::JacobiSVD<Eigen::MatrixXd> svd(A, Eigen::ComputeThinU | Eigen::ComputeThinV);
  const auto& sv = svd.singularValues();
  PivotFit fit;
  fit.condition = sv(0) / std::max(sv(5), 1e-300);
  if (!(sv(5) > 1e-6 * sv(0)))
    fail(what, "the poses do not rotate about two different axes (condition number " +
                   std::to_string(fit.condition) + "): the tip is not determined");
  const Eigen::VectorXd x = svd.solve(rhs);
  fit.tip_mm = x.head<3>();
  fit.pivot_mm = x.tail<3>();
  double se = 0;
  for (int i = 0; i < n; ++i)
    se += (R[static_cast<size_t>(i)] * fit.tip_mm + t[static_cast<size_t>(i)] - fit.pivot_mm).squaredNorm();
  fit.rms_mm = std::sqrt(se / n);
  return fit;
}

}  // namespace drrlab::calib
