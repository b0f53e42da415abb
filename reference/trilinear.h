// drrlab: the smooth references. Exact line integrals of the trilinearly interpolated
// voxel field and their analytic pose derivatives (render.method "trilinear"), and the
// usual fixed-step approximation of the same integrals (render.method "sampled").
//
// The trilinear field (scene-v1 "Fields")
//   In the continuous voxel index x = T_ijk_ct * p_ct (voxel centres at integers, exactly
//   the frame of src/volume.h, no half-voxel shift) the field is
//       F(x) = sum_{i,j,k} mu_ijk tent(x0 - i) tent(x1 - j) tent(x2 - k),
//       tent(u) = max(0, 1 - |u|),
//   i.e. trilinear interpolation of the voxel values at the voxel centres with zero
//   padding (a corner outside the grid counts as 0). Interpolation cell (i, j, k), with
//   i in -1..n0-1 (and alike for j, k), is [i, i+1] x [j, j+1] x [k, k+1]; its corners
//   are voxel centres. F is continuous, 0 on the faces of its support, the box
//   [-1, n0] x [-1, n1] x [-1, n2] (one voxel beyond the outermost centres), and each
//   voxel's tent integrates to exactly one voxel volume, so the integral of F over space
//   equals that of the piecewise-constant field of the exact caster (seed eq. 4.1 is the
//   same interpolation between two slices, along one axis).
//
// Consistency with the exact caster (stiff-cases "Smooth (trilinear) integrator")
//   The exact caster works in G = x + 1/2 (voxel v covers [v, v+1) in G). Both renderers
//   take the voxel centres from the one T_ijk_ct, so the value mu_v sits at the same
//   world point in both: a ray through a constant region (more than one voxel inside
//   every face it does not cross) gives the same U, and sums of parallel rays (integrals
//   over space) agree. Tests check both (tests/trilinear_test.cpp).
//
// Cell frame D (internal): D = x + (1, 1, 1). Cell c in 0..n (per axis) of D is
//   interpolation cell c - 1, the support is [0, n+1]^3, and a zero-padded copy of the
//   volume ((n0+2) x (n1+2) x (n2+2) float32, padded voxel c = voxel c - 1) holds the
//   corners, so that no corner lookup needs a range test.
//
// Line integral (TrilinearIntegrator)
//   The segment source a -> pixel b is p(t) = a + t (b - a), t in [0, 1]; the affine map
//   W -> D keeps t, so U = |b - a|_w * integral of F(p_D(t)) dt (seed eq. 3.6). The cells
//   are traversed as in the exact caster (Amanatides-Woo over the dual grid, crossings
//   recomputed from their index, precounted, entry point re-origined in long double,
//   major-axis loop; see exact_caster.h). Inside one cell F is trilinear, so along the
//   line it is a cubic in t, and the 2-point Gauss-Legendre rule on each cell segment
//   (nodes mid +- half/sqrt(3)) is exact (stiff-cases: "2-point Gauss per cell segment
//   is exact"). Accumulation is in double. The result is exact up to rounding (~1e-15
//   relative; tests assert 1e-12 against an independent 20-point long-double quadrature).
//
// Derivatives (request.derivatives; seed ch. 3.4.3 computes them analytically, ch. 4.4.1
//   by finite differences; we do the former)
//   The ray is fixed in the world and the volume moves with the pose: p_ct(t) =
//   T_ct_w(gamma) p_w(t). For every pose parameter gamma_n
//       dU/dgamma_n = |b - a|_w * integral grad_ct F(p_ct(t)) . (d p_ct / d gamma_n)(t) dt,
//   with d p_ct / d gamma_n = dR[n] (p_w - c) + dt[n] from pose_jacobian (seed eq.
//   2.8-2.10 for euler angles per DEGREE, the normalised quaternion of eq. 2.14-2.18 for
//   s, i, j, k; the seed's eq. 3.40-3.43 are the same derivatives of its A_i matrices),
//   and grad_ct F = A^T grad_x F, A = T_ijk_ct.linear() (chain rule through the index
//   map). No boundary terms arise: the limits t in [0, 1] are fixed in the world and F is
//   0 on the faces of its support. d p_ct / d gamma_n is linear in t, so per ray
//       dU/dgamma_n = |b - a|_w (G0 . A (dR[n] (p_e - c) + dt[n]) + G1 . A dR[n] (b - a)),
//       G0 = integral grad_x F dt,   G1 = integral tau grad_x F dt,
//   where p_e is the world entry point into the support and tau = t - t_entry: only the six
//   moments G0, G1 are accumulated along the ray, whatever the number of parameters.
//   The components of grad_x F are bilinear in a cell, so the integrands are cubics in t
//   and the same two Gauss points integrate them exactly; the gradient shares the corner
//   loads and interpolation weights of the value.
//   Channels: "dU/d" + Pose::parameter_names()[n], in that order, after U (and L).
//   Rays lying in a cell face (where grad F jumps, so U(gamma) has a kink) take the
//   gradient of the cell on the + side of the face along each axis (the half-open cells
//   of the exact caster): the one-sided derivative of the ray moved by +epsilon.
//
// L channel (want_L): the length (mm) of the segment inside the open support box
//   (-1, n0) x (-1, n1) x (-1, n2) of x, i.e. where F may be non-zero. This box reaches
//   half a voxel beyond the exact caster's box [-1/2, n - 1/2] on every side, so L is
//   longer than the exact caster's L (by one voxel for a ray along an axis).
//
// Rays in a bounding face of the support (a direction component exactly 0 and the
//   coordinate exactly -1 or n) miss: U = 0 is then the exact value (F = 0 there), L = 0
//   and the derivatives are 0 (the one-sided limit from outside). Rays touching the box
//   in an edge or corner give zero-length segments; no convention is needed.
//   Direction components below 1e-290 cells per unit t are treated as exactly 0 (their
//   effect on the ray is below 1e-290 cells) so that no reciprocal overflows.
//
// Fixed-step sampler (FixedStepSampler, "sampled", render.step_voxels, default 0.5)
//   The usual fast approximation, for comparison. The segment is clipped to the same
//   support box; with step h = step_voxels * min(spacing) mm and chord length C mm inside
//   the box, N = ceil(C / h) steps of h start at the entry point, the last one partial
//   (length C - (N-1) h; a last step shorter than 1e-9 h is merged into the one before,
//   so that rounding of C / h never adds an empty sample). One sample of F per step at
//   the step's centre, weighted by the step's length (midpoint rule):
//       U ~ sum_k w_k F(p(center_k)),   w_k = h (k < N-1), C - (N-1) h (k = N-1).
//   The derivatives use the same gradient formula with the same samples and weights.
//   Error: O(h^2) where F is smooth along the ray plus O(h^2) per crossed cell face for U;
//   O(h) per crossed face for the derivatives (grad F jumps there). Nothing is exact.
//
// Both: TBB-parallel over 8 x 64 pixel tiles, each pixel computed by one task with no
// shared accumulator, so results are bit-identical for any thread count; every loop is
// bounded (traversal: at most n0 + n1 + n2 + 1 cell segments, as the crossings are
// precounted and clamped; sampler: at most ceil(support diagonal / h) + 2 samples); a
// non-finite ray is a miss (all channels 0).
#pragma once

#include <Eigen/Geometry>
#include <array>
#include <cstdint>
#include <vector>

#include "core/renderer.h"
#include "core/volume.h"

namespace drrlab {

// One ray's result (U in mu * mm, L in mm, dU in 1/mm or 1/deg or unitless per parameter).
struct TrilinearRay {
  double U = 0.0;
  double L_mm = 0.0;
  int64_t steps = 0;       // cell segments (integrator) or samples (sampler)
  std::vector<double> dU;  // one per pose parameter when derivatives were asked
};

// The zero-padded field and the per-pose frame shared by both renderers.
class TrilinearField {
 public:
  // Copies `mu` (1/mm) into a zero-padded grid; `mu` need not outlive the field.
  explicit TrilinearField(const Volume& mu);

  // Everything that depends on the pose only, prepared once per render.
  struct Frame {
    Eigen::Affine3d T_cell_w;        // world -> cell frame D
    std::vector<Eigen::Matrix3d> M;  // A dR[n]: cell units per world mm per parameter unit
    std::vector<Eigen::Vector3d> m;  // A dt[n]
    Eigen::Vector3d center_w_mm = Eigen::Vector3d::Zero();
  };
  Frame frame(const Pose& pose) const;

  const std::array<int64_t, 3>& dims() const { return dims_; }  // voxels per axis (n)
  const float* padded() const { return padded_.data(); }        // (n0+2)(n1+2)(n2+2)
  int64_t stride_y() const { return dims_[0] + 2; }
  int64_t stride_z() const { return (dims_[0] + 2) * (dims_[1] + 2); }
  double min_spacing_mm() const { return min_spacing_mm_; }
  double support_diagonal_mm() const { return support_diagonal_mm_; }

 private:
  std::array<int64_t, 3> dims_{0, 0, 0};
  std::vector<float> padded_;
  Eigen::Affine3d T_cell_ct_;  // T_ijk_ct shifted by +1
  double min_spacing_mm_ = 1.0;
  double support_diagonal_mm_ = 0.0;
};

class TrilinearIntegrator : public Renderer {
 public:
  explicit TrilinearIntegrator(const Volume& mu) : field_(mu) {}
  std::string method() const override { return "trilinear"; }
  // Channels: U (want_U), L (want_L), then dU/d<parameter> (derivatives).
  void render_into(const Imager& imager, const Pose& pose, const RenderRequest& request, Image& out,
                   RenderStats* stats = nullptr) const override;

  // One world segment a -> b at a pose (for tests and tools; render() is the fast path).
  TrilinearRay integrate(const Pose& pose, const Eigen::Vector3d& a_w, const Eigen::Vector3d& b_w,
                         bool derivatives = false) const;

  const TrilinearField& field() const { return field_; }

 private:
  TrilinearField field_;
};

class FixedStepSampler : public Renderer {
 public:
  // step_voxels: the step in units of the smallest voxel spacing (> 0 and finite).
  FixedStepSampler(const Volume& mu, double step_voxels);
  std::string method() const override { return "sampled"; }
  void render_into(const Imager& imager, const Pose& pose, const RenderRequest& request, Image& out,
                   RenderStats* stats = nullptr) const override;
  TrilinearRay integrate(const Pose& pose, const Eigen::Vector3d& a_w, const Eigen::Vector3d& b_w,
                         bool derivatives = false) const;
  double step_mm() const { return step_mm_; }

 private:
  TrilinearField field_;
  double step_mm_;
  int64_t max_samples_;
};

}  // namespace drrlab
