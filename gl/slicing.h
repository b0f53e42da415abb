// drrlab: the geometry of 2D-texture slicing (seed ch. 4), computed on the CPU in double.
//
// Index frame x: the continuous voxel index of the volume (voxel centres at integers,
//   T_ijk_ct of core/volume.h). The trilinear field of reference/trilinear.h is zero-padded and
//   its support is [-1, n_k] along each axis k.
// Stacks: stack k slices the volume along index axis k; its planes are x_k = -1 + j/s,
//   j = 1 .. (n_k + 1) s - 1 (s = slices_per_voxel), each covering [-1, n_a] x [-1, n_b] in the
//   other two axes, so that bilinear filtering with a zero border reproduces the field exactly on
//   every plane (s = 1: the voxel planes x_k = 0 .. n_k - 1). The planes at -1 and n_k, where the
//   field is 0, are left out.
// Projection (eq. 4.8-4.17): eye frame E has the source at its origin, x along the detector's u,
//   y along v, z along the detector normal towards the detector, which lies at z = f. Pixel (c, r)
//   of the imaging model (core/imaging_model.h) is the window point (c + 1/2, r + 1/2): with
//       col(p) = (f / du) x/z + c_x,   c_x = (n_c - 1)/2 - ((center - source) . u) / du
//   (and alike for rows), the clip matrix is S P'' of eq. 4.17 with x_min = 0, x_max = n_c,
//   f k_x = f / du, x_0 = c_x + 1/2. The depth row is zero (no depth test is used); the near and far
//   planes z = 1e-6 f and z = f are user clip distances (gl_ClipDistance) computed from the eye z as an
//   affine function of the index, so the far plane is placed to float precision of z (~1e-4 mm), not
//   to that of a perspective depth (a few per cent of f): nothing behind the source or beyond the
//   detector is summed. Rasterisation samples every slice at the
//   pixel centre's ray, so each pixel integrates along exactly the ray of the imaging model.
// Choice of stack (per pixel, seed 4.4): the stack whose slice normal is most nearly parallel to
//   the pixel's ray, score_k = |d_k| / |grad x_k| with d the ray in index units; ties go to the
//   lower axis. Where the best stack changes across the detector the image has a seam: the pixels
//   on either side integrate with different planes (see docs/gl.md for its measured size).
// Path-length factor: along pixel p's ray the planes of stack k are 1/s apart in x_k, so each
//   sample stands for mm_per_index_k / s mm of ray, mm_per_index_k = |b - a| / |d_k| (the seed's
//   d / cos(phi), eq. 4.5). The sum of eq. 4.7 over the planes, with the zero end planes, is the
//   trapezoid rule with all weights equal (the end weights of 1/2 fall on the zero planes).
#pragma once

#include <Eigen/Geometry>
#include <array>
#include <cstdint>
#include <vector>

#include "core/imaging_model.h"
#include "core/volume.h"

namespace drrlab::gl {

struct SliceGeometry {
  Eigen::Matrix4d clip_from_index = Eigen::Matrix4d::Zero();   // P * M of eq. 4.8 (index -> clip)
  Eigen::Vector4d eye_z_from_index = Eigen::Vector4d::Zero();  // z_e = this . (x, 1)
  double near_mm = 0, far_mm = 0;                              // clip distances z_e - near, far - z_e
  Eigen::Vector3d source_index = Eigen::Vector3d::Zero();
  double f_mm = 0;  // source to detector plane
  int cols = 0, rows = 0;
  std::vector<uint8_t> stack;         // per pixel (row-major): the best stack 0..2
  std::vector<double> mm_per_index;   // per pixel: mm of ray per unit of index along its stack's axis
  std::vector<double> chord_mm;       // per pixel: length inside the support box (-1, n)^3 (channel L)
  std::vector<double> planes_inside;  // per pixel: index span of the chord along its stack's axis
  std::array<std::array<int, 4>, 3> scissor{};  // per stack: x, y, width, height (width 0: unused)
  std::array<int64_t, 3> pixels_per_stack{0, 0, 0};
};

// Throws drrlab::Error naming the imager when the source lies in the detector plane (no
// perspective projection exists).
SliceGeometry slice_geometry(const Volume& mu, const Imager& imager, const Pose& pose);

// Planes of stack `axis`: the first plane's x_k, the spacing and the count (see the header comment).
struct StackPlanes {
  double first = 0, spacing = 1;
  int count = 0;
};
// midpoint: the planes halfway between those of the trapezoid rule, x_k = -1 + (j + 1/2)/s,
// j = 0 .. (n_k + 1) s - 1 (render.gl.rule "midpoint"): the midpoint rule over the support, whose
// error constant is half the trapezoid's (h^2/24 against h^2/12 times f'' for a smooth integrand);
// each sample then needs two slices (linear filtering only).
StackPlanes stack_planes(int64_t n_axis, int slices_per_voxel, bool midpoint = false);

}  // namespace drrlab::gl
