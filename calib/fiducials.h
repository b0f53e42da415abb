// drrlab::calib: fiducial measurements of the seed's ground truth (appendix B, 7.2.1): where a
// spherical fiducial is in a CT volume (eq. 7.1-7.2), where a point seen by two calibrated imagers is
// in the world (eq. 7.3-7.6), and the rigid transform, with its errors, that fiducials measured in both
// frames give (Horn's method, the seed's C_T_A). The pointer's own calibration (eq. B.4) is
// pivot_calibration in geometry.h; nearest_rotation and pivot_residuals_mm here serve its command.
// Tests: tests/calib_fiducials_test.cpp. Documentation: docs/calibration-fiducials.md.
//
// Centre of mass of a sphere in a CT volume (eq. 7.1-7.2, rebuilt from the garbled text)
//   p = sum_{x in R} w(x) x / sum_{x in R} w(x),   k(x) = 1 if c0 <= v(x) < c1, else 0,
//   with x the CT (LPS mm) centre of voxel x (Volume::T_ct_ijk, any direction matrix and spacing) and
//   R the voxels the sphere can reach: centres within R + h of the current estimate (h below). The
//   seed writes the
//   weight as w = k(x) v(x) (FiducialWeighting::Intensity). The default, AboveBackground, weights
//   w = k(x) (v(x) - b) with b the background: a voxel the sphere's surface cuts holds
//   b + f (v_sphere - b) for the fraction f of it inside, so its weight is proportional to f and the
//   partial-volume voxels pull the estimate exactly as much as the sphere's matter in them (with the
//   seed's weight every voxel above threshold counts with at least c0, which biases the estimate
//   towards the voxel lattice: measured in docs/calibration-fiducials.md).
//   The ball: pass 1 has radius R + h + search_mm around the approximate position (h: the voxel's
//   half-diagonal in mm, so every voxel the sphere touches is in), later passes R + h + margin_mm
//   around the previous estimate, until the estimate moves less than tolerance_mm. Pass 1 sums over
//   its whole ball (the sphere is somewhere in it); later passes over the support only, the shell
//   between R + h and the ball's radius giving the background (so bone beside the sphere in the shell
//   does not pull the centre).
//   b, when not given: the median of the ball's voxels outside the sphere's support (|x - p| > R + h);
//   sigma (the background noise): 1.4826 times their median absolute deviation.
//   c0, when not given: pass 1 b + (max - b) / 2 (the half-maximum region, centred on the sphere
//   whatever its partial volumes); later passes
//   b + min(max(4 sigma, auto_threshold_fraction (plateau - b)), (plateau - b) / 2)
//   with the plateau the median of the voxels wholly inside the sphere (|x - p| < R - h; the maximum
//   when there are none). c1 (exclusive) defaults to +inf.
//   Quality:  sigma_ct_mm    the estimate's standard error along each CT axis from the background
//                            noise alone: dp/dv_i = (x_i - p) / W, so sigma_a = sigma sqrt(sum (x_i - p)_a^2)
//                            / W
//             radius_mm      the radius of the uniform ball with the same second moment,
//                            sqrt(5/3 (sum w |x - p|^2 / W - |A|_F^2 / 12)), corrected for the voxel box
//                            (A = direction diag(spacing)); close to the nominal radius for a clean sphere
//             volume_ratio   sum w V_voxel / (plateau - b) over 4/3 pi R^3 (AboveBackground): 1 for the
//                            sphere of the nominal radius
//   Stiff cases: a sphere whose support (radius R) reaches outside the volume is an error (its centre
//   of mass would be pulled inwards), naming `what`; so are no voxel above c0, an estimate that ends
//   more than search_mm + h from the approximate position, and (automatic c0) a plateau less than
//   3 sigma above the background: without a sphere the estimate wanders after whatever is brightest
//   nearby, which must not pass for a fiducial; anisotropic voxels
//   (0.7 x 0.7 x 3 mm), oblique and non-orthogonal direction matrices and spheres off the voxel centres
//   are handled by working in CT mm throughout.
//
// Back-projection of a point seen in several views (eq. 7.3-7.6)
//   The seed solves alpha r0 = P'0 v, beta r1 = P'1 v (eq. 7.5-7.6) linearly. Here each view's image
//   point gives its ray, from the source o_i through the point's position on the detector in W, d_i
//   unit; the point minimises sum_i |(I - d_i d_i^T)(x - o_i)|^2 (the sum of squared distances to the
//   rays): (sum_i (I - d_i d_i^T)) x = sum_i (I - d_i d_i^T) o_i, solved about the sources' mean. For two
//   rays that is the midpoint of their common perpendicular, and the residual is the length of that
//   perpendicular (the closest-approach distance); for n rays residual_mm = 2 RMS_i distance_i, which
//   is the same number for n = 2. For consistent rays it is eq. 7.5-7.6's solution.
//   Conditioning: for two rays at angle theta the system's eigenvalues are 2, 1 + cos theta and
//   1 - cos theta, so condition = lambda_max / lambda_min ~ 4 / theta^2; a detection error e across a
//   ray moves the point ~ e / sin theta along the other. Rays whose largest pairwise angle is below
//   min_angle_deg are refused, as are points that lie behind a source (depth along a ray < 0).
//
// Registration from fiducials (Horn's method, absolute_orientation in geometry.h)
//   T_ct_w from pairs (p_w, p_ct): p_ct ~ R p_w + t. FRE is the RMS of |T_ct_w p_w - p_ct|. The
//   expected target registration error at a world point r (Fitzpatrick, West & Maurer 1998,
//   IEEE TMI 17(5) 694-702):  TRE^2(r) = FLE^2 / N (1 + 1/3 sum_k d_k^2 / f_k^2),
//   d_k the distance of r from the k-th principal axis of the fiducial configuration, f_k the RMS
//   distance of the fiducials from it, FLE^2 estimated from FRE^2 = (1 - 2 / N) FLE^2 (N >= 3).
#pragma once

#include <Eigen/Dense>
#include <Eigen/Geometry>
#include <array>
#include <optional>
#include <string>
#include <vector>

#include "calib/geometry.h"
#include "core/imaging_model.h"
#include "core/volume.h"

namespace drrlab::calib {

// ---------------------------------------------------------------------------------
// Centre of mass of a spherical fiducial (eq. 7.1-7.2)
// ---------------------------------------------------------------------------------

enum class FiducialWeighting {
  AboveBackground,  // w = k(x) (v(x) - b): partial volumes weighted by their content (default)
  Intensity,        // w = k(x) v(x): eq. 7.1 as the seed writes it (needs c0 > 0)
};

struct FiducialSearch {
  double radius_mm = 0;                // the sphere's nominal radius (> 0)
  double search_mm = -1;               // how far the approximate position may be off (default: radius_mm)
  double margin_mm = -1;               // ball beyond the sphere's support (default: 2 x the largest spacing)
  std::optional<double> threshold_lo;  // c0 (default: see the header)
  std::optional<double> threshold_hi;  // c1, exclusive (default: +inf)
  std::optional<double> background;    // b (default: the median of the ball's shell)
  FiducialWeighting weighting = FiducialWeighting::AboveBackground;
  double auto_threshold_fraction = 0.05;  // of the plateau above b, for the default c0
  int max_iterations = 30;
  double tolerance_mm = 1e-6;
};

struct FiducialCentre {
  Vec3 centre_ct_mm = Vec3::Zero();  // eq. 7.1, CT (LPS) mm
  Vec3 shift_mm = Vec3::Zero();      // centre - approximate position
  Vec3 sigma_ct_mm = Vec3::Zero();   // standard error per CT axis from the background noise
  double background = 0, noise_sigma = 0, threshold_lo = 0, threshold_hi = 0, plateau = 0;
  int64_t voxels_in_ball = 0, voxels_used = 0;  // in R; passing k(x)
  double radius_mm = 0;                         // from the second moment (header)
  double volume_ratio = 0;                      // equivalent volume / (4/3 pi R^3); 0 for Intensity weighting
  int iterations = 0;
  bool converged = false;   // the last pass moved less than tolerance_mm
  double last_step_mm = 0;  // how far the last pass moved the estimate
};

// Throws drrlab::Error naming `what` on bad options (radius <= 0, c1 <= c0, ...), a non-finite
// position, a sphere reaching outside the volume, no voxel above c0, or an estimate still moving by
// more than a quarter of the smallest spacing after max_iterations passes (a smaller last step, a
// ball membership flipping between two states, is reported as converged = false).
FiducialCentre fiducial_centre(const Volume& volume, const Vec3& approx_ct_mm, const FiducialSearch& search,
                               const std::string& what);

// A synthetic scan of one sphere: each voxel holds background + f (inside - background), f the
// fraction of its box (in CT mm, through direction and spacing) inside the sphere, by supersampling
// the voxels the surface crosses (`supersampling`^3 points; wholly inside or outside voxels exactly).
// For tests and the bench, where the centre of mass must come out at `centre_ct_mm`.
Volume voxelise_sphere(const std::array<int64_t, 3>& dims, const Vec3& spacing_mm, const Mat3& direction,
                       const Vec3& origin_mm, const Vec3& centre_ct_mm, double radius_mm, double inside,
                       double background, int supersampling);

// ---------------------------------------------------------------------------------
// Back-projection (eq. 7.3-7.6)
// ---------------------------------------------------------------------------------

struct Ray {
  Vec3 origin_w_mm = Vec3::Zero();    // the imager's source
  Vec3 direction_w = Vec3::UnitZ();   // unit, towards the detector
  Vec3 detector_w_mm = Vec3::Zero();  // where the point's image lies on the detector
};

// The ray of pixel (c, r) (column, row; pixel centres at integers): through Imager::pixel_center_w, so
// through the imager's distortion model when it has one. Throws naming `what` on non-finite values
// or a detector point at the source.
Ray ray_through_pixel(const Imager& imager, const Vec2& image_px, const std::string& what);
// The ray of the plate point (r_mm, s_mm): eq. 6.13's detector coordinates, P = P_00 + r_mm u + s_mm v
// with P_00 the undistorted pixel-(0, 0) centre (the calib-v1 `points_mm`, after the 2D<->2D
// correction; core/imaging_model.h "Image distortion").
Ray ray_through_plate(const Imager& imager, const Vec2& plate_mm, const std::string& what);

struct BackProjection {
  Vec3 point_w_mm = Vec3::Zero();
  double residual_mm = 0;                 // two rays: closest-approach distance; n: 2 RMS distance
  std::vector<double> distance_mm;        // from the point to each ray
  std::vector<double> depth_mm;           // along each ray from its source (> 0: in front of it)
  std::vector<double> detector_error_mm;  // distance_mm magnified to the detector plane
  double angle_deg = 0;                   // the largest angle between two of the rays
  double condition = 0;                   // of sum (I - d d^T): ~ 4 / theta^2 for two rays
};

// At least two rays whose largest pairwise angle is at least min_angle_deg; a point behind a source is
// an error. Every error names `what` (and the view index).
BackProjection back_project(const std::vector<Ray>& rays, const std::string& what,
                            double min_angle_deg = 1.0);

// ---------------------------------------------------------------------------------
// Registration from fiducials (7.2.1: C_T_A by Horn's method) and the expected TRE
// ---------------------------------------------------------------------------------

struct FiducialRegistration {
  Eigen::Isometry3d T_ct_w = Eigen::Isometry3d::Identity();  // p_ct = T_ct_w p_w
  double fre_mm = 0, max_mm = 0;
  std::vector<Vec3> residual_ct_mm;  // T_ct_w p_w - p_ct, per fiducial
  double fle_mm = 0;                 // FRE sqrt(N / (N - 2)); 0 for N = 3 with FRE = 0
  Vec3 centroid_w_mm = Vec3::Zero();
  Mat3 axes_w = Mat3::Identity();            // principal axes of the fiducials (columns)
  Vec3 rms_axis_distance_mm = Vec3::Zero();  // f_k: RMS distance of the fiducials from axis k
  // Fitzpatrick's expected TRE at a world point (header).
  double expected_tre_mm(const Vec3& target_w_mm) const;
};

// At least 3 non-collinear pairs, equal counts, finite; errors name `what`.
FiducialRegistration register_fiducials(const std::vector<Vec3>& ct_mm, const std::vector<Vec3>& world_mm,
                                        const std::string& what);

// ---------------------------------------------------------------------------------
// Pointer pivot (appendix B) helpers; the fit is pivot_calibration (geometry.h)
// ---------------------------------------------------------------------------------

// The rotation nearest to R (polar decomposition by SVD) when R is one to `tolerance` (max |R^T R - I|
// entry, det > 0): tracker matrices printed to a few digits are not orthonormal to 1e-6. Throws naming
// `what` otherwise.
Mat3 nearest_rotation(const Mat3& R, double tolerance, const std::string& what);
// |R_i tip + t_i - pivot| per pose.
std::vector<double> pivot_residuals_mm(const PivotFit& fit, const std::vector<Mat3>& R,
                                       const std::vector<Vec3>& t);

}  // namespace drrlab::calib
