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
#include <array>
#include <cstdint>
#include <string>
#include <vector>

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
  // The code paths of render() and integrate_grid_packet, all giving the same bits as integrate_grid
  // for every ray (the same IEEE operations in the same order; the file is compiled without FMA
  // contraction):
  //   avx512: eight rays at a time (set-up and traversal) with AVX-512F/VL/DQ;
  //   avx2:   eight rays at a time as two interleaved AVX2 halves (x86-64 CPUs with AVX2 and FMA
  //           but not AVX-512; the FMA is only the explicit error-free product of the set-up);
  //   scalar: one ray at a time, integrate_grid itself (any CPU, AArch64 included).
  // Each traverses slabs of the major axis; a ray whose minor crossings tie into one slab takes the
  // general Amanatides-Woo loop on every path. A new caster takes default_path().
  enum class Path { scalar, avx2, avx512 };
  static const char* path_name(Path p);
  // "scalar", "avx2", "avx512"; fails naming `field` for another name.
  static Path parse_path(const std::string& name, const std::string& field);
  // Whether this build and CPU can run `p` (the packet paths also need < 2^31 voxels).
  static bool path_supported(Path p);
  // The environment variable DRRLAB_EXACT_PATH when set (a name this CPU cannot run fails naming
  // the variable), else the fastest path this CPU runs.
  static Path default_path();
  // Fails naming DRRLAB_EXACT_PATH / the path when this CPU (or this volume's size) cannot run it.
  void set_path(Path p);
  Path path() const { return path_; }
  // Old switch: true = default_path(), false = scalar.
  void set_simd(bool enable) { set_path(enable ? default_path() : Path::scalar); }
  bool simd() const { return path_ != Path::scalar; }

  // Exact empty-space skipping: voxels with mu == 0 add exactly +0 to every sum, and every crossing
  // is computed from its index, so the leading and trailing runs of a ray through bricks of kBrick^3
  // voxels that are all zero can be jumped over without changing a bit (exact_caster.cpp, "Exact
  // empty-space skipping"). It costs two short walks per ray, so a new caster turns it on only when
  // at least kAutoSkipFraction of the bricks are empty (measured: 1.12x faster on a voxelised phantom
  // with 64 % empty bricks, 1.01x to 1.20x slower on the shared CTs, whose air is HU noise around
  // -1000, hence mu > 0, and whose bricks are 0.5 % and 0 % empty). DRRLAB_EXACT_SKIP=0 or 1
  // forces it off or on for new casters ("auto" or unset: the rule above); so does set_skip_empty.
  // `steps` still counts every voxel a ray passes through.
  static constexpr int kBrick = 8;
  static constexpr double kAutoSkipFraction = 0.5;
  void set_skip_empty(bool enable);
  bool skip_empty() const { return skip_; }
  // Share of the bricks that are empty (every voxel of the brick grown by one voxel is 0).
  double empty_brick_fraction() const;

 private:
  const Volume& mu_;
  Eigen::Affine3d T_grid_ct_;
  Path path_ = Path::scalar;
  bool skip_ = false;
  void build_bricks();
  std::array<int64_t, 3> bricks_{};  // bricks per axis
  std::vector<uint8_t> occupied_;  // per brick: chessboard distance (bricks, <= 255) to a brick with mu != 0
};

}  // namespace drrlab
