// drrlab::calib: 3D<->2D calibration of pinhole imagers (seed 6.1.2, eq. 6.11-6.15) and the
// film/digitizer model (seed 6.2.1, eq. 6.36-6.41). The contract is ../shared/calib-v1.md
// ("3D<->2D"); docs/calibration-projection.md describes the commands and what was measured.
//
// Frames (mm)
//   Q  the target's frame: the fiducials' known positions. It is the world frame W of the output, so
//      that the imagers can be pasted into a scene whose volume is the target.
//   S  one imager's frame (core/imaging_model.h, pinhole form): source at the origin, detector plane
//      Z = f > 0, the imager surface's (R, S) axes along X and Y. A point p_s = (x, y, z) projects to
//          r = r0 + f x / z,   s = s0 + f y / z                             (eq. 6.11-6.13)
//      with (r, s) the imager-surface coordinates (the scene's (c du, r dv): pixel (0, 0) at 0).
//   T_s_q places Q in S (the seed's S_j T_Q); the output's T_w_s is its inverse.
//
// Calibration of one imager from fiducials q_i (Q) and their images m_i = (r_i, s_i) (mm):
//   1. Start: the DLT (Hartley-normalised 3D and 2D points, the 3 x 4 camera matrix as the null vector of
//      the 2n x 12 system), its left 3 x 3 block split by an RQ decomposition into K R with det R = +1;
//      t = K^-1 p_4. All fiducials must lie in front of the source (z > 0): mixed signs name the fiducial
//      behind it, all negative means a mirrored image (no reflection is a pinhole imager).
//   2. Nelder-Mead (registration/optimizer.h) over the pose alone, 6 parameters
//          p_s = exp([w]x) R_0 (q - c_q) + t_c,
//      w the rotation vector (rad) about the DLT rotation R_0, applied about the fiducials' centroid c_q,
//      and t_c (mm) the centroid's position in S. Rotating about the centroid decouples rotation from
//      translation (rotating about S's origin would swing the target ~1 m), and the rotation vector is
//      the minimal, well-conditioned equivalent of the seed's 7-parameter quaternion form (no gauge
//      direction along |q|, no gimbal lock within |w| < pi). For each pose, f, r0 and s0 are solved
//      linearly (eq. 6.15): the seed's rows [x_i, z_i, 0; y_i, 0, z_i] [f, r0, s0]^T = [r_i z_i; s_i z_i]
//      divided by z_i, i.e. the seed's 1/z_i reweighting, which needs no iteration here because the
//      weights do not depend on f, r0, s0: the linear solution is then the exact least-squares optimum
//      of the reprojection error for that pose. The cost is the RMS reprojection distance (mm).
//   3. Levenberg-Marquardt (Ceres, registration/optimizer.h) jointly over the 9 parameters (w, t_c, f,
//      r0, s0), residuals r_pred - r_i and s_pred - s_i, analytic Jacobian:
//          d(exp([w]x) v)/dw = -[exp([w]x) v]x J_l(w),
//          J_l(w) = I + (1 - cos a)/a^2 [w]x + (a - sin a)/a^3 [w]x^2,  a = |w|   (left Jacobian of SO(3))
//      The covariance sigma^2 (J^T J)^-1, sigma^2 = SSR / (2n - 9), gives the parameters' standard
//      deviations.
//   Coplanar fiducials are refused: a plane's image is a homography (8 numbers) and cannot fix the 9
//   parameters (6 pose + f, r0, s0): Zhang's two constraints per plane on K^-T K^-1 leave a
//   one-parameter family of (f, r0, s0). A target needs points off one plane (the 58-ball box; the
//   18-ball cube's two faces).
//
// The relative pose of two imagers (seed fig. 6.4): S0_T_S1 = T_w_s0^-1 T_w_s1 (S1 points to S0).
//
// Film/digitizer (eq. 6.36-6.41). The film is an imager surface (R, S) of a pinhole imager (eq. 6.36);
// the scanner rotates the film by theta, shifts it by (u0, v0) (mm) and samples it at pitch (pu, pv)
// (mm per pixel, the inverse of the seed's k_u, k_v), eq. 6.37:
//     [c pu, v pv] = R(theta) [r, s] + [u0, v0],   R(theta) = [cos -sin; sin cos]
// for pixel (c, v) (column, row; pixel centres at integers). Composed with eq. 6.36 (eq. 6.38-6.40),
// the rotation moves into the imager frame (S' = Rz(theta) S, T_w_s' = T_w_s Rz(theta)^T) and the
// digitized image is itself a pinhole imager of spacing (pu, pv) with the same f and the effective
// centre of projection (r0', s0') = R(theta) [r0, s0] + [u0, v0] (the seed's du, dv). Calibrating it
// from pixel positions is eq. 6.41: the pixels times the known pitch are imager-surface mm
// ("points_px" in TARGET.json), and the rest is the fixed imager's procedure above. A scan of the
// film's back (a mirror) has no pinhole form: flip the image first.
#pragma once

#include <Eigen/Dense>
#include <Eigen/Geometry>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>
#include <vector>

#include "core/imaging_model.h"

namespace drrlab::calib {

using Vec2 = Eigen::Vector2d;
using Vec3 = Eigen::Vector3d;
using Mat3 = Eigen::Matrix3d;
using Mat4 = Eigen::Matrix4d;

// A pinhole imager in the scene-v1 form (`pinhole` with `T_w_s`).
struct PinholeImager {
  std::string name;
  double f_mm = 1000, r0_mm = 0, s0_mm = 0;
  int cols = 1, rows = 1;
  double du_mm = 1, dv_mm = 1;
  Eigen::Isometry3d T_w_s = Eigen::Isometry3d::Identity();

  // Eq. 6.11-6.12: the imager-surface point of p_w (mm). Throws naming `what` when p_w is not in front
  // of the source (z <= 0 in S).
  Vec2 project_w(const Vec3& p_w, const std::string& what) const;
  // The same in pixels (c, r) = (r / du, s / dv).
  Vec2 project_px(const Vec3& p_w, const std::string& what) const;
  // The flat-panel form every renderer uses (core/imaging_model.h imager_from_pinhole).
  Imager to_imager(const std::string& what) const;
};

// The pinhole form of a flat-panel imager: S at the source, X = u, Y = v, f the source's distance to
// the detector plane. Throws naming `what` when u x v points from the detector to the source (f <= 0:
// a mirrored imager) or the imager carries a distortion model.
PinholeImager pinhole_from_imager(const Imager& imager, const std::string& what);

// One imager's view of the target: its detector (pixels and pitch, for the output) and the images of
// the fiducials on its surface (mm), one per fiducial, nullopt for one not seen.
struct ProjectionView {
  std::string name;
  int cols = 1, rows = 1;
  double du_mm = 1, dv_mm = 1;
  std::vector<std::optional<Vec2>> points_mm;
};

struct ProjectionTarget {
  std::vector<Vec3> fiducials_mm;  // Q frame
  std::vector<ProjectionView> imagers;
};

struct ProjectionOptions {
  int nelder_mead_evaluations = 6000;
  int lm_evaluations = 200;
  bool refine = true;        // step 3 (Levenberg-Marquardt)
  bool opencv_check = true;  // the OpenCV cross-check (ProjectionFit::opencv)
};

// One optimizer stage (registration::OptimizerSummary in brief).
struct StageSummary {
  std::string termination, detail;
  int evaluations = 0, iterations = 0;
  double rms_mm = 0;  // the RMS reprojection distance after the stage
  double seconds = 0;
};

// The same points and pose estimated by OpenCV (calib3d), in the units of this header.
struct OpenCvCheck {
  bool done = false;
  std::string skipped;  // why not, when !done
  // cv::solvePnP (SOLVEPNP_ITERATIVE, its own start) with the camera matrix of our f, r0, s0:
  // [f / du, 0, r0 / du; 0, f / dv, s0 / dv; 0, 0, 1] on the points (r / du, s / dv) px.
  double pnp_rotation_deg = 0;    // angle of R_ours^T R_opencv
  double pnp_translation_mm = 0;  // |t_ours - t_opencv| of T_s_q
  double pnp_source_mm = 0;       // distance of the two source positions in Q
  double pnp_rms_mm = 0;          // OpenCV's pose's reprojection RMS with our intrinsics
  // cv::calibrateCamera on the one view, from the DLT's intrinsics, aspect ratio fixed to dv / du
  // (one f), no distortion: its own estimate of f, r0, s0 and the pose.
  double cc_f_mm = 0, cc_r0_mm = 0, cc_s0_mm = 0;     // OpenCV's values
  double cc_df_mm = 0, cc_dr0_mm = 0, cc_ds0_mm = 0;  // OpenCV's minus ours
  double cc_source_mm = 0;                            // distance of the two source positions in Q
  double cc_rms_mm = 0;                               // its reprojection RMS (mm)
};

struct ProjectionFit {
  PinholeImager imager;  // T_w_s with W = Q
  int points_used = 0;
  double rms_mm = 0, max_mm = 0;  // reprojection distance over the points used
  // Per fiducial r_pred - r, s_pred - s (mm), nullopt for one not seen.
  std::vector<std::optional<Vec2>> residuals_mm;
  double dlt_rms_mm = 0;  // of the DLT start projected onto the model (one f, no skew)
  StageSummary nelder_mead, levenberg_marquardt;
  // Standard deviations from the covariance (0 without refinement or with 2n = 9).
  double sigma_f_mm = 0, sigma_r0_mm = 0, sigma_s0_mm = 0;
  double sigma_source_mm = 0;  // RMS over the three axes of the source position in Q
  double condition = 0;        // of the scaled Jacobian (largest / smallest singular value)
  OpenCvCheck opencv;
};

// Calibrates one imager (steps 1-3). Throws drrlab::Error naming `what` (e.g. "TARGET.json:
// imagers[0]") on: mismatched counts, non-finite values, fewer than 6 points seen, coplanar or
// collinear fiducials, collinear images, a fiducial behind the source, a mirrored image, an optimizer
// that fails.
ProjectionFit calibrate_imager(const std::vector<Vec3>& fiducials_mm, const ProjectionView& view,
                               const ProjectionOptions& options, const std::string& what);

// The residuals of step 3 at x = (w [3] rad, t_c [3] mm, f, r0, s0) for the pose frame (R0, c_q):
// r (2n) = (r_pred - r_i, s_pred - s_i), and when J is non-null its Jacobian (2n x 9, row-major; the
// left Jacobian of SO(3) above). False when a point is not in front of the source (z <= 0).
bool projection_residuals(const Mat3& R0, const Vec3& c_q, const std::vector<Vec3>& q_mm,
                          const std::vector<Vec2>& m_mm, const double* x, double* r, double* J);

struct ProjectionCalibration {
  std::vector<ProjectionFit> imagers;
  std::optional<Mat4> S0_T_S1;  // with at least two imagers: imagers[0] and imagers[1]
};
// Every imager of the target; `what` names the file.
ProjectionCalibration calibrate_projection(const ProjectionTarget& target, const ProjectionOptions& options,
                                           const std::string& what);

// S0_T_S1 = T_w_s0^-1 T_w_s1: S1 points to S0.
Mat4 relative_pose(const Eigen::Isometry3d& T_w_s0, const Eigen::Isometry3d& T_w_s1);

// --- JSON (../shared/calib-v1.md) ---

// TARGET.json, strictly (every error names `file` and the JSON path). Besides the contract's
// `points_mm`, an imager may give `points_px` ([c, r] pixels, null for unseen), converted with the
// detector's spacing (the film/digitizer's eq. 6.41).
ProjectionTarget target_from_json(const nlohmann::json& j, const std::string& file);
nlohmann::json target_to_json(const ProjectionTarget& target);
// IMAGERS.json: {"imagers": [...], "rms_mm": {name: e}, "S0_T_S1": [[4 x 4]] or null, "report": {...}}.
nlohmann::json calibration_to_json(const ProjectionCalibration& c);
// One imager in the scene-v1 pinhole form: {"name", "pinhole": {...}, "T_w_s": [[4 x 4]]}.
nlohmann::json pinhole_to_json(const PinholeImager& imager);
nlohmann::json mat4_to_json(const Mat4& T);

// --- Synthetic targets (tests, `drrlab calib projection-synth`, the noise sweep) ---

// The seed's 58-ball target: balls on the top and four sides of a 230 x 200 x 150 mm box (a six-pack
// cooler, fig. 6.6), centred on Q's origin, placed by a fixed low-discrepancy sequence (the same on
// every platform).
std::vector<Vec3> target58_fiducials_mm();
// The film system's cube (fig. 6.15): 9 balls on a 3 x 3 grid of 3.625" (92.075 mm) on the top and on
// the bottom face of a 9" (228.6 mm) cube centred on Q's origin.
std::vector<Vec3> cube18_fiducials_mm();
// Two imagers viewing Q's origin about 90 degrees apart (the seed's fig. 6.4 room): source 700 mm and
// detector 300 mm beyond the target's centre, 400 x 400 pixels of 1 mm, the principal point a few mm
// off the detector's centre and the axes slightly tilted.
std::vector<PinholeImager> synthetic_imagers();
// The images of `fiducials_mm` on each imager with independent Gaussian noise of standard deviation
// noise_mm on r and on s (a fixed generator: the same numbers on every platform for a seed). A fiducial
// whose image falls outside the detector is unseen (null). Throws naming `what` when one is behind a
// source.
ProjectionTarget synthesize_target(const std::vector<Vec3>& fiducials_mm,
                                   const std::vector<PinholeImager>& imagers, double noise_mm, uint64_t seed,
                                   const std::string& what);

// How far an estimate is from the truth.
struct RecoveryError {
  double f_mm = 0, r0_mm = 0, s0_mm = 0;
  double source_mm = 0;     // source position (T_w_s translation)
  double rotation_deg = 0;  // angle of R_true^T R_est
  // The largest distance between the true and the estimated image (mm on the imager surface) of the
  // points of a 5 x 5 x 5 grid over the fiducials' bounding box: what a registration would see.
  double image_mm = 0;
};
RecoveryError recovery_error(const PinholeImager& truth, const PinholeImager& estimate,
                             const std::vector<Vec3>& fiducials_mm);

// --- Film/digitizer (eq. 6.36-6.41) ---

struct Digitizer {
  double theta_deg = 0;             // the film's rotation on the scanner
  Vec2 offset_mm = Vec2::Zero();    // (u0, v0)
  double pitch_u_mm = 25.4 / 72.0;  // mm per pixel along the image's columns (the seed's 72 dpi)
  double pitch_v_mm = 25.4 / 72.0;  // and rows
  void validate(const std::string& what) const;
};
// Eq. 6.37: the pixel (c, v) of the film point (r, s), and its inverse.
Vec2 digitizer_px_from_film_mm(const Digitizer& d, const Vec2& film_mm);
Vec2 digitizer_film_mm_from_px(const Digitizer& d, const Vec2& px);
// Eq. 6.38-6.40: the digitized image of the film imager `film` (its f, r0, s0, T_w_s; its pixels and
// spacing unused) as one pinhole imager of cols x rows pixels of the digitizer's pitch.
PinholeImager compose_film_digitizer(const PinholeImager& film, const Digitizer& d, int cols, int rows,
                                     const std::string& what);

}  // namespace drrlab::calib
