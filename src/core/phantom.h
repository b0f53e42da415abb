// drrlab: analytic phantoms (sets of uniform ellipsoids) with closed-form line
// integrals, and their voxelisation.
//
// Ellipsoids live in the CT frame (LPS mm). An ellipsoid with centre c, semi-axes
// (a, b, c) and rotation R = Rz(rz) Ry(ry) Rx(rx) (the euler-pose convention; R's
// columns are its axes) is { p : |diag(1/a,1/b,1/c) R^T (p - c)| <= 1 }. Densities
// are mu in 1/mm and add where ellipsoids overlap.
//
// Chords are computed in each ellipsoid's unit-sphere frame by closest approach
// (impact distance first, then the half chord sqrt((1-d)(1+d))), which stays
// accurate to ~1e-9 mm for thin rods seen from far away, where the textbook
// discriminant b^2 - 4ac cancels catastrophically.
//
// Derivatives of the line integral (the chain rule of seed eq. 3.40-3.48, taken through the
// chord instead of the Transgraph coordinates). In an ellipsoid's unit frame
// q(t) = q0 + t w, q0 = M (a - c), w = M (b - a), M = diag(1/a,1/b,1/c) R^T, the chord is
// [t* - h, t* + h] clipped to [0, 1] with
//     t* = -q0.w / w.w,   p = q0 + t* w (|p| = d, the impact distance),   h = sqrt(1 - d^2) / |w|,
// and U = |b - a| sum_e density_e (t1_e - t0_e). Differentiating (p.w = 0 gives
// d(d^2) = 2 p.(dq0 + t* dw)):
//     dt* = -(w.dq0 + (p + t* w).dw) / w.w
//     dh  = -p.(dq0 + t* dw) / (|w| sqrt(1 - d^2)) - h (w.dw) / w.w
//     dt0 = dt* - dh (0 when t0 is clipped to 0),   dt1 = dt* + dh (0 when t1 is clipped to 1)
//     d|b - a| = u.(db - da),  u = (b - a) / |b - a|,
// with dq0 = M da and dw = M (db - da). Everything is exact (no finite differences).
// Conventions: an empty chord (miss, exactly tangent ray d = 1, segment outside the
// ellipsoid) contributes derivative 0 (so does a clipped end, fixed at t = 0 or 1); near
// tangency 1/sqrt(1 - d^2), which grows without bound, is evaluated with 1 - d^2 clamped below
// at kTangentFloor, so the derivative is never NaN or inf and stays bounded
// (|dh| <= |dq0 + t* dw| / (|w| sqrt(kTangentFloor))). The chord itself is never clamped.
#pragma once

#include <Eigen/Geometry>
#include <array>
#include <string>
#include <utility>
#include <vector>

#include "core/volume.h"

namespace drrlab {

struct Ellipsoid {
  Eigen::Vector3d center_mm = Eigen::Vector3d::Zero();
  Eigen::Vector3d semi_axes_mm = Eigen::Vector3d::Ones();
  Eigen::Vector3d rotation_deg = Eigen::Vector3d::Zero();
  double density_per_mm = 0.0;
};

class EllipsoidPhantom {
 public:
  EllipsoidPhantom() = default;
  // Throws drrlab::Error (naming `what` and the ellipsoid index) on non-finite values or
  // non-positive semi-axes.
  explicit EllipsoidPhantom(std::vector<Ellipsoid> ellipsoids, const std::string& what = "phantom");

  // The 3D Shepp-Logan head phantom of Kak & Slaney (Principles of Computerized
  // Tomographic Imaging, table 3.2 extended to 3D), its unit cube [-1,1]^3 scaled to
  // +-scale_mm, its densities multiplied by density_scale_per_mm.
  static EllipsoidPhantom shepp_logan_3d(double scale_mm = 100.0, double density_scale_per_mm = 0.02);
  // The same geometry with the higher-contrast densities of Yu, Ye & Wang (Katsevich-type
  // algorithms for variable radius spiral cone-beam CT, SPIE 5535, 2004), the "modified" 3D
  // Shepp-Logan of tomography toolkits: 1, -0.8, -0.2, -0.2, 0.2, 0.2, 0.1, 0.1, 0.2, -0.2, so
  // the inner structures show in a DRR (scene phantom "shepp-logan-modified", the main job's).
  static EllipsoidPhantom shepp_logan_3d_modified(double scale_mm = 100.0,
                                                  double density_scale_per_mm = 0.02);

  const std::vector<Ellipsoid>& ellipsoids() const { return ellipsoids_; }

  // Exact line integral of mu along the segment a -> b (CT mm), in mm * 1/mm.
  double line_integral(const Eigen::Vector3d& a_ct, const Eigen::Vector3d& b_ct) const;
  // Floor of 1 - d^2 in the near-tangent factor 1/sqrt(1 - d^2) of the derivative (header),
  // which caps that factor at 2^26 ~ 6.7e7. 2^-52 is the smallest value (1 - d)(1 + d) takes
  // for a double d < 1 (d = 1 - 2^-53), so the clamp never alters a derivative: it is the
  // guarantee, written down, that the derivative stays finite and bounded (below it 1 - d^2
  // would be pure rounding noise of d anyway, whose absolute error is ~1e-16).
  static constexpr double kTangentFloor = 0x1p-52;

  // line_integral(a, b) (bit-identical) and its gradient with respect to the segment's ends,
  // grad_a = dU/da and grad_b = dU/db (per CT mm), by the closed form of the
  // header. Any number of directional derivatives then cost two dot products each:
  // dU = grad_a.da + grad_b.db (the batched form: one per pose parameter).
  double line_integral_gradient(const Eigen::Vector3d& a_ct, const Eigen::Vector3d& b_ct,
                                Eigen::Vector3d& grad_a, Eigen::Vector3d& grad_b) const;
  // d/dlambda of line_integral(a(lambda), b(lambda)) given the endpoint velocities
  // da_ct = da/dlambda and db_ct = db/dlambda (CT mm per unit parameter).
  double line_integral_derivative(const Eigen::Vector3d& a_ct, const Eigen::Vector3d& b_ct,
                                  const Eigen::Vector3d& da_ct, const Eigen::Vector3d& db_ct) const;
  // The segment parameters t in [0, 1] (a + t (b - a)) inside the union of the ellipsoids: sorted,
  // disjoint intervals (t0, t1) (path_length is |b - a| times their total).
  std::vector<std::pair<double, double>> support_intervals(const Eigen::Vector3d& a_ct,
                                                           const Eigen::Vector3d& b_ct) const;
  // Length (mm) of the segment a -> b inside the union of the ellipsoids.
  double path_length(const Eigen::Vector3d& a_ct, const Eigen::Vector3d& b_ct) const;
  // mu at a point (boundary counts as inside).
  double density_at(const Eigen::Vector3d& p_ct) const;
  // Axis-aligned CT bounding box of all ellipsoids.
  std::pair<Eigen::Vector3d, Eigen::Vector3d> bounding_box() const;

  // One ellipsoid's part of the segment p(t) = a + t (b - a): 0 <= t0 < t1 <= 1.
  struct Chord {
    double t0 = 0.0, t1 = 0.0;
    double density = 0.0;
  };
  // The non-empty chords of the segment a -> b, in table order (`out` is cleared first).
  // voxelize() integrates these exactly into the voxels of a row.
  void chords(const Eigen::Vector3d& a_ct, const Eigen::Vector3d& b_ct, std::vector<Chord>& out) const;

 private:
  struct Prepared {
    Eigen::Matrix3d to_unit;  // diag(1/a,1/b,1/c) R^T
    Eigen::Vector3d center;
    double density;
  };
  // The unit-frame quantities of one chord, kept for the derivatives. Suffix _s: in the
  // scaled frame w_s = 2^-ex w, where t = 2^-ex tau.
  struct ChordFrame {
    Eigen::Vector3d q0 = Eigen::Vector3d::Zero();          // M (a - c)
    Eigen::Vector3d w = Eigen::Vector3d::Zero();           // w_s = 2^-ex M (b - a)
    Eigen::Vector3d q0_cross_w = Eigen::Vector3d::Zero();  // q0 x w_s (|.| / |w_s| = d)
    int ex = 0;
    double ww = 0.0, w_norm = 0.0, d = 0.0, one_minus_d2 = 0.0, t_star_s = 0.0, h_s = 0.0;
    double t0 = 0.0, t1 = 0.0;
    bool open0 = false, open1 = false;  // t0 = t* - h > 0, t1 = t* + h < 1 (not clipped)
    bool degenerate = false;            // segment ~1e-300 of the ellipsoid, all inside
  };
  // Fills f; true when the chord is non-empty (f.t0 < f.t1).
  bool chord_frame(const Prepared& e, const Eigen::Vector3d& a, const Eigen::Vector3d& b,
                   ChordFrame& f) const;
  // Parameter interval [t0, t1] of the segment inside ellipsoid e (empty: t0 >= t1).
  bool chord(const Prepared& e, const Eigen::Vector3d& a, const Eigen::Vector3d& b, double& t0,
             double& t1) const;
  std::vector<Ellipsoid> ellipsoids_;
  std::vector<Prepared> prepared_;
};

// Voxelises the phantom on an axis-aligned grid of `voxels` whose outer faces are the
// box [extent_lo, extent_hi] (so spacing = (hi - lo) / voxels, voxel 0 centred at
// lo + spacing / 2). Each voxel is the mean density over supersampling^2 lines along i
// through it, each integrated exactly (closed-form chords), so only the j/k directions
// are sampled. Throws on bad sizes or supersampling < 1.
Volume voxelize(const EllipsoidPhantom& phantom, const std::array<int64_t, 3>& voxels,
                const Eigen::Vector3d& extent_lo, const Eigen::Vector3d& extent_hi, int supersampling);

}  // namespace drrlab
