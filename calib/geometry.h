// drrlab::calib: the closed-form and linear estimators the imager calibrations are built from
// (seed chapter 6, appendix B, 7.2.1), each with the stiff cases of ../shared/stiff-cases.md
// ("Calibration") handled and tested (tests/calib_geometry_test.cpp).
//
//   fit_homography        2D projective map by the DLT (eq. 6.6-6.7) on Hartley-normalised points
//                         (centroid at 0, mean distance sqrt 2), the matrix normalised by its Frobenius
//                         norm, not by h22 = 1 (which fails when h22 ~ 0).
//   radial1_distort /     first-order radial distortion about c (eq. 6.4):
//   radial1_undistort       u' = c + (1 + kappa |d|^2) d, d = u - c.
//                         The inverse solves rho (1 + kappa rho^2) = rho' along the same direction by
//                         Newton, checked against the closed-form (Cardano) root. For kappa < 0 the map
//                         is monotonic only for rho < 1 / sqrt(-3 kappa), where rho' reaches its maximum
//                         (2/3) / sqrt(-3 kappa): beyond it there is no inverse, and that is reported.
//   absolute_orientation  Horn's closed form (1987, unit quaternions): b = R a + t minimising
//                         sum |R a_i + t - b_i|^2; R is always a rotation (det +1, no reflection), also for
//                         coplanar points and 180 deg rotations; points far from the origin are centred.
//   pivot_calibration     the pointer tip (appendix B): R_i p + t_i = q for every tracked pose (R_i, t_i),
//                         solved for the tip p (pointer frame) and the pivot q (world) by linear least
//                         squares; the conditioning is reported and poses that do not rotate are an error.
//
// Every function throws drrlab::Error with one line naming `what` on bad input: too few points,
// mismatched counts, NaN, degenerate (collinear) configurations.
#pragma once

#include <Eigen/Dense>
#include <Eigen/Geometry>
#include <string>
#include <vector>

#include "core/imaging_model.h"

namespace drrlab::calib {

using Vec2 = Eigen::Vector2d;
using Vec3 = Eigen::Vector3d;
using Mat3 = Eigen::Matrix3d;

struct HomographyFit {
  Mat3 H;          // to ~ H from (projective), |H|_F = 1, H(2, 2) >= 0
  double rms = 0;  // RMS of |H(from_i) - to_i| over the points (units of `to`)
  double max = 0;
  double condition = 0;  // the ratio of the DLT matrix's two smallest singular values (large: well posed)
};
// At least 4 point pairs, no three of the normalised points collinear in a way that leaves the DLT
// rank-deficient (reported).
HomographyFit fit_homography(const std::vector<Vec2>& from, const std::vector<Vec2>& to,
                             const std::string& what);
// H applied to p (dehomogenised). Throws naming `what` when p maps to infinity.
Vec2 apply_homography(const Mat3& H, const Vec2& p, const std::string& what = "homography");
// The same matrix scaled so that H(2, 2) = 1 (the contract's form); throws when |H(2, 2)| is tiny.
Mat3 homography_h22_one(const Mat3& H, const std::string& what);

// Eq. 6.4 and its inverse live in the imaging model (core/imaging_model.h), which renders through them.
using drrlab::radial1_distort;
using drrlab::radial1_fold_radius;
using drrlab::radial1_max_radius;
using drrlab::radial1_undistort;

struct RigidFit {
  Mat3 R = Mat3::Identity();
  Vec3 t = Vec3::Zero();
  double rms_mm = 0, max_mm = 0;
};
// b_i ~ R a_i + t from at least 3 non-collinear pairs.
RigidFit absolute_orientation(const std::vector<Vec3>& a, const std::vector<Vec3>& b,
                              const std::string& what);

struct PivotFit {
  Vec3 tip_mm = Vec3::Zero();    // p, in the pointer's frame
  Vec3 pivot_mm = Vec3::Zero();  // q, in the tracker's (world) frame
  double rms_mm = 0;             // RMS of |R_i p + t_i - q|
  double condition = 0;          // condition number of the 3n x 6 system
};
// At least 3 poses whose rotations differ about two axes; identical (or one-axis) rotations are an error
// naming `what`, not a perfect fit.
PivotFit pivot_calibration(const std::vector<Mat3>& R, const std::vector<Vec3>& t, const std::string& what);

}  // namespace drrlab::calib
