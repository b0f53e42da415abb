// drrlab: the exact reference caster (seed ch. 3.1, eq. 3.3-3.6).
//
// Computes, for every source -> pixel segment, the exact line integral of the
// piecewise-constant voxel field by Amanatides-Woo traversal (Amanatides & Woo 1987,
// "A fast voxel traversal algorithm"), accumulating in double.
//
// Grid frame G: the continuous voxel index shifted by +1/2, so that voxel i covers the
// half-open cell [i, i+1) along each axis and the volume is the box [0, n)^3:
//     p_G = T_ijk_ct * T_ct_w(pose) * p_w + (1/2, 1/2, 1/2).
// The segment p(t) = a + t (b - a), t in [0, 1], keeps its parameter through this
// affine map, so the integral is |b - a|_w * sum_voxels mu_v * (t_exit,v - t_enter,v).
//
// Precision: every plane crossing t is recomputed from its plane index,
// t = (plane - o) / d (as a product with the precomputed 1/d), never accumulated as
// t += dt, so the error does not grow with the number of steps or the ray length
// (~1e-16 in t on every crossing).
//
// Rays on voxel planes (documented convention): cells are half-open. A ray lying
// exactly in the plane between voxels k-1 and k (a direction component exactly 0 and
// the coordinate exactly k) integrates voxel k: it equals the limit of rays moved by
// +epsilon along that axis. A ray in the lower bounding face (coordinate 0) integrates
// the first layer; a ray in the upper bounding face (coordinate n) misses (U = 0).
// Rays through edges and corners need no convention: the segments they would assign
// ambiguously have zero length.
//
// Every traversal is bounded by nx + ny + nz + 3 steps; a non-finite ray is a miss.
#pragma once

#include <Eigen/Geometry>

#include "core/renderer.h"
#include "core/volume.h"

namespace drrlab {

struct RayIntegral {
  double U = 0.0;        // line integral of mu (mu * mm)
  double L_mm = 0.0;     // length of the segment inside the volume box
  int64_t steps = 0;     // voxels visited
  bool general = false;  // integrated by the general loop (two minor crossings tied into one slab)
};

class ExactCaster : public Renderer {
 public:
  // Keeps a reference to `mu` (1/mm), which must outlive the caster.
  explicit ExactCaster(const Volume& mu);
  std::string method() const override { return "exact"; }
  void render_into(const Imager& imager, const Pose& pose, const RenderRequest& request, Image& out,
                   RenderStats* stats = nullptr) const override;

  // World -> grid frame for a pose.
  Eigen::Affine3d T_grid_w(const Pose& pose) const;
  // One segment a -> b, both in the grid frame; length_w_mm = |b - a| in world mm.
  RayIntegral integrate_grid(const Eigen::Vector3d& a_g, const Eigen::Vector3d& b_g,
                             double length_w_mm) const;
  // One world segment at a pose.
  RayIntegral integrate(const Eigen::Affine3d& T_grid_w, const Eigen::Vector3d& a_w,
                        const Eigen::Vector3d& b_w) const;
  // Up to kPacketSize segments a_g -> b_g[l] from one source (grid frame): the same values,
  // bit for bit, as integrate_grid for each (render() uses this).
  static constexpr int kPacketSize = 8;
  void integrate_grid_packet(const Eigen::Vector3d& a_g, const Eigen::Vector3d* b_g,
                             const double* length_w_mm, int count, RayIntegral* out) const;
  // Two traversals give the same integral up to the order of the sums (~1e-16 relative):
  //   SIMD (default where the CPU has AVX-512F/VL/DQ and the volume has < 2^31 voxels): the
  //     slab traversal, eight rays at a time (set-up and traversal), and its one-ray copy in
  //     integrate_grid; a ray whose minor crossings tie into one slab takes the general loop;
  //   scalar (set_simd(false), or no AVX-512): the general Amanatides-Woo loop for every ray.
  // Within one caster every path gives identical bits.
  void set_simd(bool enable);
  bool simd() const { return simd_; }

 private:
  const Volume& mu_;
  Eigen::Affine3d T_grid_ct_;
  bool simd_ = false;
};

}  // namespace drrlab
