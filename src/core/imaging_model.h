// drrlab: the imaging model. Frames, pixel centres, rays and pose parameterizations
// are defined here once, next to the code that implements them; every renderer uses
// these functions and nothing else to place rays.
//
// Frames (all millimetres)
//   CT frame      The volume's physical frame in LPS, exactly as ITK reads the file:
//                 NIfTI sform (else qform) mapped RAS->LPS by negating x and y,
//                 MetaImage Offset/TransformMatrix, NRRD space origin/directions.
//                 Voxel (i,j,k) is centred at origin + D diag(spacing) (i,j,k)^T and
//                 covers +-spacing/2 along each axis (src/volume.h).
//   World frame W The room. Imagers (source and detector) are placed in W.
//   Imager frame S (pinhole form only) Source at S's origin, detector plane Z = f.
//
// Pose (seed ch. 2.1)
//   T_ct_w(gamma) maps world points to CT points:
//       p_ct = R (p_w - c) + c + t,
//   with c the rotation centre (world mm, default 0) and t = (tx, ty, tz) in mm.
//   The identity pose makes W and CT coincide.
//   euler      [tx, ty, tz, rx, ry, rz], angles in degrees at the interface,
//              R = Rz(rz) Ry(ry) Rx(rx)                                  (eq. 2.2-2.6)
//   quaternion [tx, ty, tz, s, i, j, k], R = R'_q, the rotation of the explicitly
//              normalised quaternion q/|q|                              (eq. 2.14-2.18)
//              |q| is computed scaled (no under/overflow for |q| from 1e-300 to
//              1e300); |q| = 0 or a non-finite component is an error.
//
// Flat-panel imager (scene-v1 `detector`)
//   Pixel (c, r), column c in [0, nc), row r in [0, nr), is centred at
//       P(c, r) = center + (c - (nc-1)/2) du u + (r - (nr-1)/2) dv v,
//   u, v orthonormal (checked to 1e-9). Row 0 is the first image row (EXR y = 0).
//   The ray of a pixel is the segment source -> P(c, r): attenuation is integrated
//   only between the two (a detector behind the source therefore sees nothing of a
//   volume in front of the source; a source inside the volume integrates from the
//   source on).
//
// Pinhole imager (scene-v1 `pinhole`, seed eq. 6.13)
//   T_w_s places S in W (rigid, checked). Pixel (c, r) has detector coordinates
//   (r_mm, s_mm) = (c du, r dv) and its point in S is (r_mm - r0, s_mm - s0, f).
//   It is converted once to the flat-panel form: source = T_w_s (0,0,0),
//   u = R_w_s e_x, v = R_w_s e_y, center = T_w_s ((nc-1)/2 du - r0, (nr-1)/2 dv - s0, f).
//   Both forms therefore render through the same code; they agree to rounding of the
//   pixel positions (~1e-13 mm).
//
// Image distortion (scene-v1 extension `imagers[].distortion`, seed eq. 6.1-6.5)
//   An image intensifier bends the image: pixel (c, r) of the image does not see the point of
//   the flat panel above. The seed's model, calibrated by `drrlab calib distortion`, maps an
//   image pixel to the imager surface ("plate") in two steps:
//       eq. 6.4  [c', r'] = [u0, v0] + (1 + kappa |d|^2) d,   d = [c, r] - [u0, v0]   (pixels)
//       eq. 6.5  [p, q, w] = H [c', r', 1],  (r_mm, s_mm) = (p / w, q / w)           (mm)
//   and the plate point is placed on the detector plane from the pixel-(0, 0) centre of the
//   undistorted imager: P = P_00 + r_mm u + s_mm v. So the identity model is kappa = 0,
//   H = diag(du, dv, 1), and for the pinhole form (r_mm, s_mm) are eq. 6.13's detector
//   coordinates. Every renderer places its rays through Imager::pixel_center_w and so through
//   the model. The forward map above is explicit; its inverse (plate -> pixel, for corrected
//   images and `calib map --inverse`) solves eq. 6.4 by Newton with a closed-form check and is
//   an error outside the radius 1 / sqrt(-3 kappa) (kappa < 0) where eq. 6.4 stops being
//   one-to-one. A scene whose image reaches past that radius, or whose H sends a pixel of the
//   image to infinity, is rejected when it is read.
//
// Units: mm and degrees at the interface, radians inside, mu in 1/mm.
#pragma once

#include <Eigen/Geometry>
#include <array>
#include <optional>
#include <string>
#include <vector>

namespace drrlab {

using Vec3 = Eigen::Vector3d;
using Mat3 = Eigen::Matrix3d;
using Mat4 = Eigen::Matrix4d;

inline constexpr double kPi = 3.14159265358979323846;
inline constexpr double kDegToRad = kPi / 180.0;

// ---------------------------------------------------------------------------------
// Rotations
// ---------------------------------------------------------------------------------

// R = Rz(rz) Ry(ry) Rx(rx), angles in degrees (eq. 2.5). Exact for multiples of 90 deg
// (sin/cos of those are snapped to 0/+-1 so that axis-aligned poses stay exactly
// axis-aligned and lattice-tie tests are meaningful).
Mat3 rotation_euler_deg(double rx_deg, double ry_deg, double rz_deg);

// R'_q of eq. 2.17 for a quaternion (s, i, j, k) of any non-zero finite norm.
// `what` names the field for the error message.
Mat3 rotation_quaternion(double s, double i, double j, double k, const std::string& what = "quaternion");

// Scaled Euclidean norm of a 4-vector (no overflow or underflow).
double scaled_norm4(double a, double b, double c, double d);

// ---------------------------------------------------------------------------------
// Poses
// ---------------------------------------------------------------------------------

enum class PoseParameterization { Euler, Quaternion };

struct Pose {
  PoseParameterization parameterization = PoseParameterization::Euler;
  std::vector<double> values{0, 0, 0, 0, 0, 0};  // 6 (euler) or 7 (quaternion)
  Vec3 center_w_mm = Vec3::Zero();               // rotation centre c

  // Throws drrlab::Error naming `what` on a wrong count, non-finite values or a zero quaternion.
  void validate(const std::string& what) const;
  Mat3 rotation() const;
  Vec3 translation_mm() const { return Vec3(values[0], values[1], values[2]); }
  // p_ct = R (p_w - c) + c + t.
  Eigen::Isometry3d T_ct_w() const;
  // Channel suffixes of the parameters: tx ty tz rx ry rz | tx ty tz s i j k.
  std::vector<std::string> parameter_names() const;
  // One line, e.g. "euler [0, 0, 0, 0, 0, 0] center [0, 0, 0]" (EXR drrlab.pose).
  std::string to_string() const;
};

std::string to_string(PoseParameterization p);

// The same transform T_ct_w in another parameterization and rotation centre: t = T_ct_w(c') - c'.
// Euler angles of R = Rz Ry Rx with ry in [-90, 90] deg and rx, rz in (-180, 180] (at ry = +-90 deg,
// gimbal lock, rx takes the whole rotation about the locked axis and rz = 0); the quaternion has s >= 0.
Pose reparameterize(const Pose& pose, PoseParameterization to, const Vec3& center_w_mm);

// Pose derivatives (seed eq. 2.8-2.12 for euler; eq. 2.17 differentiated through the
// normalisation for quaternions). For a world point p_w,
//     d p_ct / d gamma_n = dR[n] (p_w - c) + dt[n],
// with angles per DEGREE (matching the dU/drx channels) and quaternion components
// unitless. For the quaternion, dR[n] = sum_m dR/du_m (u) (I - u u^T)_mn / |q| with
// u = q/|q|, so q . grad_q = 0 and scaling q by s scales the gradient by 1/s.
struct PoseJacobian {
  std::vector<Mat3> dR;  // one per parameter (zero for translations)
  std::vector<Vec3> dt;  // one per parameter (unit vectors for translations)
  Vec3 center_w_mm = Vec3::Zero();
  Vec3 dp_ct(size_t n, const Vec3& p_w) const { return dR[n] * (p_w - center_w_mm) + dt[n]; }
};
PoseJacobian pose_jacobian(const Pose& pose);

// Condition number of the map from the three rotation parameters' rates to the
// angular velocity (columns vee(dR_n R^T)). 1 for a well-conditioned quaternion-like
// parameterisation; it grows without bound towards euler gimbal lock (ry = +-90 deg),
// where the euler Jacobian loses rank; +inf when it has exactly lost rank. For the
// quaternion (4 parameters, 3 rotations) the ratio of the largest to the third singular
// value is returned (the fourth, along q, is 0 by construction).
double rotation_jacobian_condition(const Pose& pose);

// ---------------------------------------------------------------------------------
// Imagers
// ---------------------------------------------------------------------------------

// Eq. 6.4 applied to pixel position u about `center` (the seed's correction of a measured
// position: distorted image -> undistorted).
Eigen::Vector2d radial1_distort(const Eigen::Vector2d& u, const Eigen::Vector2d& center, double kappa);
// The radius |u' - c| beyond which eq. 6.4 has no inverse: (2/3) / sqrt(-3 kappa) for kappa < 0,
// +inf otherwise. The corresponding radius of u is 1 / sqrt(-3 kappa) (radial1_fold_radius).
double radial1_max_radius(double kappa);
double radial1_fold_radius(double kappa);
// Eq. 6.4 inverted: u with radial1_distort(u) = u_distorted (Newton, checked against Cardano's
// closed form). Throws naming `what` beyond radial1_max_radius or when the two disagree.
Eigen::Vector2d radial1_undistort(const Eigen::Vector2d& u_distorted, const Eigen::Vector2d& center,
                                  double kappa, const std::string& what);

struct Distortion {
  double kappa = 0;                                     // 1 / px^2
  Eigen::Vector2d center_px = Eigen::Vector2d::Zero();  // (u0, v0): column, row
  Eigen::Matrix3d H = Eigen::Matrix3d::Identity();      // corrected pixel -> plate mm, H(2, 2) = 1
  // The plate's origin: the undistorted pixel-(0, 0) centre (set from the imager when it is read).
  Vec3 origin_w_mm = Vec3::Zero();
  // An image binned b-fold (registration pyramids) sees pixel (c, r) of the calibrated image at
  // (px_scale c + px_offset, px_scale r + px_offset) with px_scale = b, px_offset = (b - 1) / 2.
  double px_scale = 1, px_offset = 0;

  // Pixel of this image -> pixel of the calibrated image -> eq. 6.4 -> eq. 6.5.
  Eigen::Vector2d plate_mm(double c, double r) const {
    const Eigen::Vector2d u(px_scale * c + px_offset, px_scale * r + px_offset);
    const Eigen::Vector2d up = radial1_distort(u, center_px, kappa);
    const Eigen::Vector3d h = H * Eigen::Vector3d(up.x(), up.y(), 1.0);
    return Eigen::Vector2d(h.x() / h.z(), h.y() / h.z());
  }
  // The inverse: the pixel of this image that sees plate point `plate`. Throws naming `what`
  // outside the invertible region or where H^-1 sends the point to infinity.
  Eigen::Vector2d image_px(const Eigen::Vector2d& plate, const std::string& what) const;
  // The same model for the b-fold binned image (b >= 1).
  Distortion binned(int b) const;
  // Throws naming `what` unless the model is usable over a cols x rows image: finite, H
  // invertible with H(2, 2) = 1, every pixel inside the fold radius, w > 0 over the image.
  void validate(int cols, int rows, const std::string& what) const;
};

struct Imager {
  std::string name;
  Vec3 source_w_mm = Vec3::Zero();
  Vec3 center_w_mm = Vec3::Zero();  // detector centre
  Vec3 u_w = Vec3::UnitX();         // direction of increasing column
  Vec3 v_w = Vec3::UnitY();         // direction of increasing row
  int cols = 0, rows = 0;
  double du_mm = 1.0, dv_mm = 1.0;  // pixel pitch along u and v

  // Throws drrlab::Error naming `what` (the JSON path) unless the geometry is usable:
  // finite, u and v orthonormal to 1e-9, positive pitch, 1..65536 pixels per side,
  // source off the detector plane is NOT required (a source in the plane gives rays
  // lying in it; they are still well defined).
  void validate(const std::string& what) const;

  std::optional<Distortion> distortion;  // none: the ideal flat panel

  // Centre of pixel (c, r) in W (see the header comment), through the distortion if any.
  Vec3 pixel_center_w(double c, double r) const {
    if (distortion) {
      const Eigen::Vector2d p = distortion->plate_mm(c, r);
      return distortion->origin_w_mm + p.x() * u_w + p.y() * v_w;
    }
    return center_w_mm + ((c - 0.5 * (cols - 1)) * du_mm) * u_w + ((r - 0.5 * (rows - 1)) * dv_mm) * v_w;
  }
};

// Eq. 6.4 alone on an imager's own pixel grid: kappa about center_px, H = diag(du, dv, 1), the plate's
// origin at the imager's (undistorted) pixel (0, 0). A synthetic image intensifier for tests and targets.
Distortion radial_distortion_on(const Imager& im, double kappa, const Eigen::Vector2d& center_px);

// Pinhole form of eq. 6.13 converted to a flat-panel imager (see the header comment).
// Throws naming `what` if f <= 0 or T_w_s is not rigid (rotation orthonormal to 1e-9,
// det +1, last row 0 0 0 1).
Imager imager_from_pinhole(const std::string& name, double f_mm, double r0_mm, double s0_mm, int cols,
                           int rows, double du_mm, double dv_mm, const Mat4& T_w_s, const std::string& what);

}  // namespace drrlab
