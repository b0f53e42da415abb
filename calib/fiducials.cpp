#include "calib/fiducials.h"

#include <algorithm>
#include <cmath>
#include <limits>

#include "core/error.h"

namespace drrlab::calib {

namespace {

std::string fmt(double x) { return number_text(x, 6); }

std::string fmt(const Vec3& p) { return "[" + fmt(p.x()) + ", " + fmt(p.y()) + ", " + fmt(p.z()) + "]"; }

double median(std::vector<double> v) {
  if (v.empty()) return std::numeric_limits<double>::quiet_NaN();
  const size_t m = v.size() / 2;
  std::nth_element(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(m), v.end());
  double hi = v[m];
  if (v.size() % 2 == 1) return hi;
  const double lo = *std::max_element(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(m));
  return 0.5 * (lo + hi);
}

// Largest distance (mm) from a voxel's centre to one of its corners: A (+-1/2, +-1/2, +-1/2).
double half_diagonal_mm(const Mat3& A) {
  double h = 0;
  for (int sy : {-1, 1})
    for (int sz : {-1, 1}) h = std::max(h, (A * Vec3(0.5, 0.5 * sy, 0.5 * sz)).norm());
  return h;
}

// One voxel of the ball: its CT centre and value.
struct BallVoxel {
  Vec3 x_ct;
  double v;
};

// The voxels whose centres lie within `rho` of `c` (CT mm), clipped to the volume.
void gather_ball(const Volume& vol, const Mat3& A_inv, const Vec3& c_ct, double rho,
                 std::vector<BallVoxel>& out) {
  out.clear();
  const Eigen::Affine3d T_ct_ijk = vol.T_ct_ijk();
  const Vec3 c_ijk = A_inv * (c_ct - vol.origin_mm);
  std::array<int64_t, 3> lo{}, hi{};
  for (int a = 0; a < 3; ++a) {
    // The ball's extent along index axis a: rho |row a of A^-1|.
    const double h = rho * A_inv.row(a).norm();
    lo[a] = std::max<int64_t>(0, static_cast<int64_t>(std::ceil(c_ijk(a) - h)));
    hi[a] = std::min<int64_t>(vol.dims[a] - 1, static_cast<int64_t>(std::floor(c_ijk(a) + h)));
  }
  const double rho2 = rho * rho;
  for (int64_t k = lo[2]; k <= hi[2]; ++k)
    for (int64_t j = lo[1]; j <= hi[1]; ++j)
      for (int64_t i = lo[0]; i <= hi[0]; ++i) {
        const Vec3 x = T_ct_ijk * Vec3(double(i), double(j), double(k));
        if ((x - c_ct).squaredNorm() <= rho2) out.push_back({x, static_cast<double>(vol.at(i, j, k))});
      }
}

}  // namespace

FiducialCentre fiducial_centre(const Volume& vol, const Vec3& approx_ct_mm, const FiducialSearch& s,
                               const std::string& what) {
  if (!(s.radius_mm > 0) || !std::isfinite(s.radius_mm)) fail(what, "radius must be > 0 mm");
  if (!approx_ct_mm.allFinite()) fail(what, "the approximate position is not finite");
  if (vol.voxel_count() <= 0 || vol.data.size() != static_cast<size_t>(vol.voxel_count()))
    fail(what, "the volume is empty");
  if (s.threshold_lo && !std::isfinite(*s.threshold_lo)) fail(what, "threshold must be finite");
  if (s.threshold_hi && s.threshold_lo && !(*s.threshold_hi > *s.threshold_lo))
    fail(what, "the upper threshold c1 must be above the lower c0");
  if (s.background && !std::isfinite(*s.background)) fail(what, "background must be finite");
  if (!(s.max_iterations >= 1)) fail(what, "max_iterations must be >= 1");
  const Mat3 A = vol.direction * vol.spacing_mm.asDiagonal();
  const Mat3 A_inv = A.inverse();
  const double h = half_diagonal_mm(A);
  const double R = s.radius_mm;
  const double search = s.search_mm >= 0 ? s.search_mm : R;
  const double margin = s.margin_mm >= 0 ? s.margin_mm : 2.0 * vol.spacing_mm.maxCoeff();
  if (!std::isfinite(search) || !std::isfinite(margin)) fail(what, "search and margin must be finite");
  // A ball larger than ~1e8 voxels is a mistake (radius in the wrong unit), not a fiducial.
  const double ball_voxels =
      4.0 / 3.0 * kPi * std::pow(R + h + std::max(search, margin), 3) / std::abs(A.determinant());
  if (!(ball_voxels < 1e8))
    fail(what, "the search ball (radius " + fmt(R + h + std::max(search, margin)) + " mm) holds ~" +
                   fmt(ball_voxels) + " voxels: is the radius in mm?");
  const double voxel_mm3 = std::abs(A.determinant());
  const double sphere_mm3 = 4.0 / 3.0 * kPi * R * R * R;
  const double box_second_moment = A.squaredNorm() / 12.0;  // trace of the voxel box's covariance

  FiducialCentre out;
  Vec3 c = approx_ct_mm;
  std::vector<BallVoxel> ball;
  std::vector<double> shell, interior;
  for (int pass = 0; pass < s.max_iterations; ++pass) {
    gather_ball(vol, A_inv, c, R + h + (pass == 0 ? search : margin), ball);
    if (ball.empty()) fail(what, "no voxel of the volume lies near " + fmt(c) + " mm (CT)");
    shell.clear(), interior.clear();
    double vmax = -std::numeric_limits<double>::infinity();
    for (const BallVoxel& bv : ball) {
      const double d = (bv.x_ct - c).norm();
      if (d > R + h) shell.push_back(bv.v);
      if (d < R - h) interior.push_back(bv.v);
      vmax = std::max(vmax, bv.v);
    }
    double b = 0, sigma = 0;
    if (!shell.empty()) {
      b = median(shell);
      std::vector<double> dev;
      dev.reserve(shell.size());
      for (double v : shell) dev.push_back(std::abs(v - b));
      sigma = 1.4826 * median(dev);
    }
    if (s.background) b = *s.background;
    if (shell.empty() && !s.background)
      fail(what, "no background voxels around the sphere: give the background value");
    const double plateau = (pass == 0 || interior.empty()) ? vmax : median(interior);
    double c0;
    if (s.threshold_lo)
      c0 = *s.threshold_lo;
    else if (pass == 0)
      c0 = b + 0.5 * (vmax - b);
    else
      // Above the noise, but never above half the sphere's contrast (a heterogeneous shell, half lung
      // and half soft tissue, has a large sigma).
      c0 =
          b + std::min(std::max(4.0 * sigma, s.auto_threshold_fraction * (plateau - b)), 0.5 * (plateau - b));
    const double c1 = s.threshold_hi ? *s.threshold_hi : std::numeric_limits<double>::infinity();
    if (s.weighting == FiducialWeighting::Intensity && !(c0 > 0))
      fail(what, "intensity weighting (eq. 7.1 as written) needs a threshold c0 > 0, got " + fmt(c0));
    if (!s.threshold_lo && !(vmax > b))
      fail(what, "nothing brighter than the background " + fmt(b) + " near " + fmt(c) + " mm (CT)");
    // Eq. 7.1-7.2, accumulated about c to keep the sums small. After pass 0 only voxels the sphere can
    // reach (|x - c| <= R + h) count: the shell beyond gives the background, and bone or another object
    // in it must not pull the centre.
    const double support2 = pass == 0 ? std::numeric_limits<double>::infinity() : (R + h) * (R + h);
    double W = 0;
    Vec3 m1 = Vec3::Zero();
    int64_t used = 0;
    for (const BallVoxel& bv : ball) {
      if (!(bv.v >= c0 && bv.v < c1) || (bv.x_ct - c).squaredNorm() > support2) continue;
      const double w = s.weighting == FiducialWeighting::Intensity ? bv.v : bv.v - b;
      if (!(w > 0)) continue;
      W += w, m1 += w * (bv.x_ct - c), ++used;
    }
    if (used == 0 || !(W > 0))
      fail(what, "no voxel within " + fmt(R + h + (pass == 0 ? search : margin)) + " mm of " + fmt(c) +
                     " mm (CT) passes the threshold " + fmt(c0));
    const Vec3 c_new = c + m1 / W;
    // Second moments about the new centre, and the noise-propagated standard error.
    double m2 = 0;
    Vec3 var_sum = Vec3::Zero();
    for (const BallVoxel& bv : ball) {
      if (!(bv.v >= c0 && bv.v < c1) || (bv.x_ct - c).squaredNorm() > support2) continue;
      const double w = s.weighting == FiducialWeighting::Intensity ? bv.v : bv.v - b;
      if (!(w > 0)) continue;
      const Vec3 d = bv.x_ct - c_new;
      m2 += w * d.squaredNorm();
      var_sum += d.cwiseProduct(d);
    }
    const double step = (c_new - c).norm();
    out.last_step_mm = step;
    c = c_new;
    out.iterations = pass + 1;
    out.background = b, out.noise_sigma = sigma, out.threshold_lo = c0, out.threshold_hi = c1;
    out.plateau = plateau;
    out.voxels_in_ball = static_cast<int64_t>(ball.size()), out.voxels_used = used;
    out.sigma_ct_mm = sigma * var_sum.cwiseSqrt() / W;
    out.radius_mm = std::sqrt(std::max(0.0, 5.0 / 3.0 * (m2 / W - box_second_moment)));
    out.volume_ratio = (s.weighting == FiducialWeighting::AboveBackground && plateau > b)
                           ? W * voxel_mm3 / (plateau - b) / sphere_mm3
                           : 0.0;
    // Pass 0 only locates the sphere; a later pass that no longer moves has converged.
    if (pass > 0 && step < s.tolerance_mm) {
      out.converged = true;
      break;
    }
  }
  out.centre_ct_mm = c;
  out.shift_mm = c - approx_ct_mm;
  // The sphere's support must lie inside the voxels: a clipped sphere's centre of mass moves inwards.
  const Vec3 c_ijk = A_inv * (c - vol.origin_mm);
  for (int a = 0; a < 3; ++a) {
    const double ext = R * A_inv.row(a).norm();  // the sphere's half extent along index axis a (voxels)
    const double below = -0.5 - (c_ijk(a) - ext), above = (c_ijk(a) + ext) - (double(vol.dims[a]) - 0.5);
    const double out_vox = std::max(below, above);
    if (out_vox > 0)
      fail(what, "the sphere (radius " + fmt(R) + " mm at " + fmt(c) + " mm CT) reaches " +
                     fmt(out_vox / A_inv.row(a).norm()) + " mm outside the volume along voxel axis " +
                     "ijk"[a] + ": its centre of mass would be biased");
  }
  // Without a sphere the estimate wanders off after whatever is brightest nearby.
  if (out.shift_mm.norm() > search + h)
    fail(what, "the centre of mass moved " + fmt(out.shift_mm.norm()) + " mm from the approximate position " +
                   fmt(approx_ct_mm) + " mm (CT), more than the search distance " + fmt(search) +
                   " mm: is there a sphere of radius " + fmt(R) + " mm?");
  if (!s.threshold_lo && !(out.plateau - out.background > 3.0 * out.noise_sigma))
    fail(what, "no sphere stands out near " + fmt(approx_ct_mm) + " mm (CT): contrast " +
                   fmt(out.plateau - out.background) + " against a background noise of " +
                   fmt(out.noise_sigma));
  if (!out.converged && out.last_step_mm > 0.25 * vol.spacing_mm.minCoeff())
    fail(what, "the centre of mass did not settle in " + std::to_string(s.max_iterations) +
                   " passes (last at " + fmt(c) +
                   " mm CT): is another bright object within the search ball?");
  return out;
}

Volume voxelise_sphere(const std::array<int64_t, 3>& dims, const Vec3& spacing_mm, const Mat3& direction,
                       const Vec3& origin_mm, const Vec3& centre_ct_mm, double radius_mm, double inside,
                       double background, int supersampling) {
  const std::string what = "voxelise_sphere";
  validate_geometry(what, dims, spacing_mm, direction, origin_mm, 4);
  if (!(radius_mm > 0) || supersampling < 1 || supersampling > 64)
    fail(what, "radius must be > 0 and supersampling 1..64");
  Volume vol;
  vol.dims = dims, vol.spacing_mm = spacing_mm, vol.direction = direction, vol.origin_mm = origin_mm;
  vol.format = "phantom", vol.stored_type = "float32", vol.source = "sphere";
  vol.data.assign(static_cast<size_t>(vol.voxel_count()), static_cast<float>(background));
  const Mat3 A = direction * spacing_mm.asDiagonal();
  const Mat3 A_inv = A.inverse();
  const double h = half_diagonal_mm(A);
  const Vec3 c_ijk = A_inv * (centre_ct_mm - origin_mm);
  std::array<int64_t, 3> lo{}, hi{};
  for (int a = 0; a < 3; ++a) {
    const double e = (radius_mm + h) * A_inv.row(a).norm();
    lo[a] = std::max<int64_t>(0, static_cast<int64_t>(std::floor(c_ijk(a) - e)));
    hi[a] = std::min<int64_t>(dims[a] - 1, static_cast<int64_t>(std::ceil(c_ijk(a) + e)));
  }
  const int n = supersampling;
  const double r2 = radius_mm * radius_mm;
  for (int64_t k = lo[2]; k <= hi[2]; ++k)
    for (int64_t j = lo[1]; j <= hi[1]; ++j)
      for (int64_t i = lo[0]; i <= hi[0]; ++i) {
        const Vec3 x = origin_mm + A * Vec3(double(i), double(j), double(k));
        const double d = (x - centre_ct_mm).norm();
        double f;
        if (d <= radius_mm - h) {
          f = 1;
        } else if (d >= radius_mm + h) {
          continue;
        } else {
          int64_t in = 0;
          for (int c = 0; c < n; ++c)
            for (int b = 0; b < n; ++b)
              for (int a = 0; a < n; ++a) {
                const Vec3 q(i + (a + 0.5) / n - 0.5, j + (b + 0.5) / n - 0.5, k + (c + 0.5) / n - 0.5);
                if ((origin_mm + A * q - centre_ct_mm).squaredNorm() <= r2) ++in;
              }
          f = static_cast<double>(in) / (double(n) * n * n);
        }
        vol.data[static_cast<size_t>(vol.index(i, j, k))] =
            static_cast<float>(background + f * (inside - background));
      }
  return vol;
}

// ---------------------------------------------------------------------------------
// Back-projection
// ---------------------------------------------------------------------------------

namespace {

Ray ray_to(const Imager& im, const Vec3& p_w, const std::string& what) {
  if (!p_w.allFinite() || !im.source_w_mm.allFinite()) fail(what, "the ray is not finite");
  const Vec3 d = p_w - im.source_w_mm;
  const double len = d.norm();
  if (!(len > 0)) fail(what, "the detector point coincides with the source of imager \"" + im.name + "\"");
  Ray r;
  r.origin_w_mm = im.source_w_mm;
  r.direction_w = d / len;
  r.detector_w_mm = p_w;
  return r;
}

}  // namespace

Ray ray_through_pixel(const Imager& im, const Vec2& px, const std::string& what) {
  if (!px.allFinite()) fail(what, "the image position is not finite");
  return ray_to(im, im.pixel_center_w(px.x(), px.y()), what);
}

Ray ray_through_plate(const Imager& im, const Vec2& plate_mm, const std::string& what) {
  if (!plate_mm.allFinite()) fail(what, "the plate position is not finite");
  const Vec3 p00 =
      im.center_w_mm - (0.5 * (im.cols - 1) * im.du_mm) * im.u_w - (0.5 * (im.rows - 1) * im.dv_mm) * im.v_w;
  return ray_to(im, p00 + plate_mm.x() * im.u_w + plate_mm.y() * im.v_w, what);
}

BackProjection back_project(const std::vector<Ray>& rays, const std::string& what, double min_angle_deg) {
  if (rays.size() < 2)
    fail(what, "back-projection needs at least 2 views, got " + std::to_string(rays.size()));
  if (!(min_angle_deg > 0 && min_angle_deg < 90)) fail(what, "min_angle_deg must be in (0, 90)");
  std::vector<Vec3> d(rays.size());
  Vec3 o_mean = Vec3::Zero();
  for (size_t i = 0; i < rays.size(); ++i) {
    const double n = rays[i].direction_w.norm();
    if (!rays[i].origin_w_mm.allFinite() || !(n > 0) || !std::isfinite(n))
      fail(what, "view " + std::to_string(i) + ": the ray is not finite");
    d[i] = rays[i].direction_w / n;
    o_mean += rays[i].origin_w_mm;
  }
  o_mean /= static_cast<double>(rays.size());
  // The largest pairwise angle (atan2 of |cross| and dot: accurate at small angles).
  double angle = 0;
  for (size_t i = 0; i < d.size(); ++i)
    for (size_t j = i + 1; j < d.size(); ++j) {
      const double a = std::atan2(d[i].cross(d[j]).norm(), d[i].dot(d[j]));
      angle = std::max(angle, std::min(a, kPi - a));  // opposed views meet like parallel ones
    }
  BackProjection bp;
  bp.angle_deg = angle / kDegToRad;
  Mat3 M = Mat3::Zero();
  Vec3 rhs = Vec3::Zero();
  for (size_t i = 0; i < d.size(); ++i) {
    const Mat3 P = Mat3::Identity() - d[i] * d[i].transpose();
    M += P;
    rhs += P * (rays[i].origin_w_mm - o_mean);
  }
  const Eigen::SelfAdjointEigenSolver<Mat3> es(M);
  bp.condition = es.eigenvalues()(2) / std::max(es.eigenvalues()(0), 1e-300);
  if (!(bp.angle_deg >= min_angle_deg))
    fail(what, "the rays are (nearly) parallel: " + fmt(bp.angle_deg) + " deg between them (at least " +
                   fmt(min_angle_deg) + " deg needed; condition number " + fmt(bp.condition) + ")");
  // Solve in the eigenbasis (M is symmetric positive definite once the rays are not parallel).
  const Vec3 y = es.eigenvectors().transpose() * rhs;
  bp.point_w_mm = o_mean + es.eigenvectors() * y.cwiseQuotient(es.eigenvalues());
  double se = 0;
  for (size_t i = 0; i < d.size(); ++i) {
    const Vec3 q = bp.point_w_mm - rays[i].origin_w_mm;
    const double depth = q.dot(d[i]);
    const double dist = (q - depth * d[i]).norm();
    bp.depth_mm.push_back(depth);
    bp.distance_mm.push_back(dist);
    const double sdd = (rays[i].detector_w_mm - rays[i].origin_w_mm).norm();
    bp.detector_error_mm.push_back(depth > 0 ? dist * sdd / depth : std::numeric_limits<double>::infinity());
    se += dist * dist;
    if (!(depth > 0))
      fail(what, "view " + std::to_string(i) + ": the rays meet " + fmt(-depth) +
                     " mm behind its source: the image positions cannot be of one point");
  }
  bp.residual_mm = 2.0 * std::sqrt(se / static_cast<double>(d.size()));
  return bp;
}

// ---------------------------------------------------------------------------------
// Registration from fiducials
// ---------------------------------------------------------------------------------

FiducialRegistration register_fiducials(const std::vector<Vec3>& ct_mm, const std::vector<Vec3>& world_mm,
                                        const std::string& what) {
  const RigidFit fit = absolute_orientation(world_mm, ct_mm, what);
  FiducialRegistration reg;
  reg.T_ct_w.linear() = fit.R;
  reg.T_ct_w.translation() = fit.t;
  reg.fre_mm = fit.rms_mm, reg.max_mm = fit.max_mm;
  const double n = static_cast<double>(ct_mm.size());
  for (size_t i = 0; i < ct_mm.size(); ++i) reg.residual_ct_mm.push_back(reg.T_ct_w * world_mm[i] - ct_mm[i]);
  reg.fle_mm = reg.fre_mm * std::sqrt(n / (n - 2.0));
  for (const Vec3& p : world_mm) reg.centroid_w_mm += p;
  reg.centroid_w_mm /= n;
  Mat3 C = Mat3::Zero();
  for (const Vec3& p : world_mm) C += (p - reg.centroid_w_mm) * (p - reg.centroid_w_mm).transpose();
  const Eigen::SelfAdjointEigenSolver<Mat3> es(C);
  reg.axes_w = es.eigenvectors();
  for (int k = 0; k < 3; ++k) {
    double s2 = 0;
    for (const Vec3& p : world_mm) {
      const Vec3 q = p - reg.centroid_w_mm;
      s2 += (q - q.dot(reg.axes_w.col(k)) * reg.axes_w.col(k)).squaredNorm();
    }
    reg.rms_axis_distance_mm(k) = std::sqrt(s2 / n);
  }
  return reg;
}

double FiducialRegistration::expected_tre_mm(const Vec3& target_w_mm) const {
  const double n = static_cast<double>(residual_ct_mm.size());
  const Vec3 q = target_w_mm - centroid_w_mm;
  double sum = 0;
  for (int k = 0; k < 3; ++k) {
    const double dk2 = (q - q.dot(axes_w.col(k)) * axes_w.col(k)).squaredNorm();
    sum += dk2 / std::max(rms_axis_distance_mm(k) * rms_axis_distance_mm(k), 1e-300);
  }
  return fle_mm * std::sqrt((1.0 + sum / 3.0) / n);
}

// ---------------------------------------------------------------------------------
// Pivot helpers
// ---------------------------------------------------------------------------------

Mat3 nearest_rotation(const Mat3& R, double tolerance, const std::string& what) {
  if (!R.allFinite()) fail(what, "the rotation is not finite");
  const double dev = (R.transpose() * R - Mat3::Identity()).cwiseAbs().maxCoeff();
  if (!(dev <= tolerance) || !(R.determinant() > 0))
    fail(what, "not a rotation (|R^T R - I| reaches " + fmt(dev) + ", det " + fmt(R.determinant()) +
                   "; tolerance " + fmt(tolerance) + ")");
  const Eigen::JacobiSVD<Mat3> svd(R, Eigen::ComputeFullU | Eigen::ComputeFullV);
  return svd.matrixU() * svd.matrixV().transpose();
}

std::vector<double> pivot_residuals_mm(const PivotFit& fit, const std::vector<Mat3>& R,
                                       const std::vector<Vec3>& t) {
  std::vector<double> out;
  for (size_t i = 0; i < R.size() && i < t.size(); ++i)
    out.push_back((R[i] * fit.tip_mm + t[i] - fit.pivot_mm).norm());
  return out;
}

}  // namespace drrlab::calib
