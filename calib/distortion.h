// drrlab::calib: 2D<->2D calibration of an imager's distortion (seed 6.1, eq. 6.1-6.7;
// ../shared/calib-v1.md, "2D<->2D"). The model is the imaging model's Distortion
// (core/imaging_model.h): first-order radial distortion about (u0, v0) (eq. 6.4), then a homography
// to the plate's millimetres (eq. 6.5).
//
// The fit, as the seed does it and then refined:
//   1. Nelder-Mead over (kappa, u0, v0) only; for each trial the points are corrected by eq. 6.4 and
//      H is solved linearly (eq. 6.6-6.7: the DLT, Hartley-normalised, calib/geometry.h). The cost
//      is the sum of squared plate residuals |H(u'_i) - p_i|^2 in mm^2. kappa is searched in the
//      scaled unit 1 / R^3 (a change of 1 moves a point at the points' largest radius R by 1 px) and
//      the centre in pixels, starting from kappa = 0 at the points' centroid (or a given centre).
//   2. Levenberg-Marquardt over all 11 parameters (kappa, u0, v0, h00 .. h21) from that start, with
//      the analytic Jacobian: the geometric least-squares estimate in plate mm.
//   3. Cross-check: OpenCV's findHomography (plain least squares) on the points corrected with the
//      final kappa and centre, compared with the final H at the points.
// Outliers: after each fit the residual of every point is compared with a robust threshold
// (max(outlier_sigmas x sigma, the floor), sigma the Rayleigh scale from the median residual norm);
// the worst point above it is removed and the fit repeated, one point at a time, so that a missing
// or misdetected ball is reported and never averaged in. Points given as null are missing.
// Identifiability: with kappa ~ 0 the centre has no effect on the map (reported as
// center_identified = false, not an error).
#pragma once

#include <Eigen/Dense>
#include <filesystem>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>
#include <vector>

#include "core/image.h"
#include "core/imaging_model.h"

namespace drrlab::calib {

// POINTS.json of the contract: plate_mm[i] <-> image_px[i] (null: not found). Optional additions:
// "pixels": [nc, nr] (the image size; the default centre guess is its centre, else the points'
// centroid), "center_px": [u0, v0] (a start for the centre).
struct DistortionPoints {
  std::vector<Eigen::Vector2d> plate_mm;
  std::vector<std::optional<Eigen::Vector2d>> image_px;
  std::optional<std::array<int, 2>> pixels;
  std::optional<Eigen::Vector2d> center_guess_px;
};
// Strict: every error names `file` and the JSON path; counts must match; non-null entries finite.
DistortionPoints parse_distortion_points(const nlohmann::json& j, const std::string& file);

struct DistortionFitOptions {
  double outlier_sigmas = 5.0;     // the threshold in robust sigmas
  double outlier_floor_mm = 1e-3;  // never flag a point whose residual is below this
  int max_evaluations = 4000;      // Nelder-Mead's budget per fit
  bool refine = true;              // step 2 (Levenberg-Marquardt); false: the seed's fit alone
};

struct DistortionStage {
  Distortion model;
  double rms_mm = 0, max_mm = 0;
  int evaluations = 0;
  std::string termination;
};

struct DistortionFit {
  Distortion model;  // the final model (origin_w_mm unused: 0)
  double rms_mm = 0, max_mm = 0;
  int points_used = 0;
  std::vector<std::optional<double>> residual_mm;  // per point: |H(u') - p| (null: missing)
  std::vector<int> missing;                        // indices given as null
  std::vector<int> outliers;                       // indices rejected, in the order found
  double outlier_threshold_mm = 0;                 // the last threshold applied
  bool center_identified = true;
  DistortionStage nelder_mead, levenberg_marquardt;  // the two stages on the final point set
  Eigen::Matrix3d opencv_H = Eigen::Matrix3d::Identity();
  double opencv_max_difference_mm = 0;  // max over the points of |H_cv(u') - H(u')|
  double homography_condition = 0;
  double seconds = 0;
};

// Throws naming `what` with fewer than 6 usable points (11 parameters), collinear points, or a fit
// that cannot be made.
DistortionFit fit_distortion(const DistortionPoints& points, const DistortionFitOptions& options,
                             const std::string& what);

// MODEL.json (the contract's fields first, then the fit's report).
nlohmann::json distortion_fit_json(const DistortionFit& fit, const DistortionPoints& points);

// The largest distance (px) over a grid of the cols x rows image between a pixel and where `estimate`
// puts the plate point that `truth` gives it: the recovery error of a calibration over the detector.
double distortion_recovery_error_px(const Distortion& truth, const Distortion& estimate, int cols, int rows,
                                    int grid = 33);
// The same over the pixel rectangle [c0, c1] x [r0, r1] (e.g. the region the plate's balls cover).
double distortion_recovery_error_px(const Distortion& truth, const Distortion& estimate, double c0, double r0,
                                    double c1, double r1, int grid = 33);

// A geometry-corrected image: the plate region [r0, r0 + nc pitch) x [s0, s0 + nr pitch) in mm sampled
// at pixel centres r0 + (i + 1/2) pitch, each output pixel taken from the input image where the model
// sees that plate point (inverse map, cv::remap, bilinear). Plate points outside the input image or
// outside the invertible region are 0 (and listed in the "inside" channel as 0).
struct PlateGridSpec {
  double r0_mm = 0, s0_mm = 0, pitch_mm = 1;
  int cols = 0, rows = 0;
};
// The plate region the image's pixels see (the bounding box of its border's plate points), at the
// model's mean pitch at the centre.
PlateGridSpec default_plate_grid(const Distortion& model, int cols, int rows);
Image correct_image(const Image& in, const Distortion& model, const PlateGridSpec& grid,
                    const std::string& what);

}  // namespace drrlab::calib
