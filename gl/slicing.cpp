#include "gl/slicing.h"

#include <algorithm>
#include <cmath>
#include <limits>

#include "core/error.h"

namespace drrlab::gl {

StackPlanes stack_planes(int64_t n_axis, int slices_per_voxel, bool midpoint) {
  StackPlanes p;
  p.spacing = 1.0 / slices_per_voxel;
  p.first = -1.0 + (midpoint ? 0.5 : 1.0) * p.spacing;
  p.count = static_cast<int>((n_axis + 1) * slices_per_voxel - (midpoint ? 0 : 1));
  return p;
}

namespace {

// [t0, t1] of a + t d (t in [0, 1]) inside the open box (-1, n)^3; t0 >= t1 when it misses.
void clip_to_support(const Eigen::Vector3d& a, const Eigen::Vector3d& d, const std::array<int64_t, 3>& n,
                     double& t0, double& t1) {
  t0 = 0.0, t1 = 1.0;
  for (int k = 0; k < 3; ++k) {
    const double lo = -1.0, hi = static_cast<double>(n[k]);
    if (std::abs(d[k]) < 1e-300) {
      if (!(a[k] > lo && a[k] < hi)) t0 = 1.0, t1 = 0.0;
      continue;
    }
    double ta = (lo - a[k]) / d[k], tb = (hi - a[k]) / d[k];
    if (ta > tb) std::swap(ta, tb);
    t0 = std::max(t0, ta);
    t1 = std::min(t1, tb);
  }
}

}  // namespace

SliceGeometry slice_geometry(const Volume& mu, const Imager& im, const Pose& pose) {
  SliceGeometry g;
  g.cols = im.cols;
  g.rows = im.rows;
  const Eigen::Affine3d T_ijk_w = mu.T_ijk_ct() * pose.T_ct_w();
  const Eigen::Affine3d T_w_ijk = T_ijk_w.inverse();
  const Eigen::Matrix3d L = T_ijk_w.linear();
  const Eigen::Matrix3d L_ct = mu.T_ijk_ct().linear();
  Eigen::Vector3d grad_norm;
  for (int k = 0; k < 3; ++k) grad_norm[k] = L_ct.row(k).norm();

  // Eye frame and projection (eq. 4.14-4.17).
  Eigen::Vector3d n = im.u_w.cross(im.v_w).normalized();
  double f = (im.center_w_mm - im.source_w_mm).dot(n);
  if (f < 0) n = -n, f = -f;
  const double scale = std::max({1.0, (im.center_w_mm - im.source_w_mm).norm()});
  if (!(f > 1e-9 * scale))
    throw Error("gl: imager \"" + im.name +
                "\": the source lies in the detector plane, where no perspective projection exists");
  g.f_mm = f;
  Eigen::Matrix4d E = Eigen::Matrix4d::Identity();
  E.block<1, 3>(0, 0) = im.u_w.transpose();
  E.block<1, 3>(1, 0) = im.v_w.transpose();
  E.block<1, 3>(2, 0) = n.transpose();
  E.block<3, 1>(0, 3) = -E.block<3, 3>(0, 0) * im.source_w_mm;
  const Eigen::Vector3d ca = im.center_w_mm - im.source_w_mm;
  const double cx = 0.5 * (im.cols - 1) - ca.dot(im.u_w) / im.du_mm;
  const double cy = 0.5 * (im.rows - 1) - ca.dot(im.v_w) / im.dv_mm;
  const double near = 1e-6 * f, far = f;
  Eigen::Matrix4d C = Eigen::Matrix4d::Zero();
  C(0, 0) = (2.0 / im.cols) * (f / im.du_mm);
  C(0, 2) = (2.0 / im.cols) * (cx + 0.5) - 1.0;
  C(1, 1) = (2.0 / im.rows) * (f / im.dv_mm);
  C(1, 2) = (2.0 / im.rows) * (cy + 0.5) - 1.0;
  C(3, 2) = 1.0;  // the depth row stays zero: near and far are clip distances
  g.clip_from_index = C * E * T_w_ijk.matrix();
  g.eye_z_from_index = (E * T_w_ijk.matrix()).row(2).transpose();
  g.near_mm = near;
  g.far_mm = far;
  g.source_index = T_ijk_w * im.source_w_mm;

  // Per pixel: best stack, path-length factor, chord.
  const size_t pixels = static_cast<size_t>(im.cols) * static_cast<size_t>(im.rows);
  g.stack.assign(pixels, 0);
  g.mm_per_index.assign(pixels, 0.0);
  g.chord_mm.assign(pixels, 0.0);
  g.planes_inside.assign(pixels, 0.0);
  std::array<std::array<int, 4>, 3> box;  // x0, y0, x1, y1 per stack
  for (auto& b : box) b = {std::numeric_limits<int>::max(), std::numeric_limits<int>::max(), -1, -1};
  const Eigen::Vector3d a = g.source_index;
  for (int r = 0; r < im.rows; ++r)
    for (int c = 0; c < im.cols; ++c) {
      const size_t p = static_cast<size_t>(r) * im.cols + c;
      const Eigen::Vector3d dw = im.pixel_center_w(c, r) - im.source_w_mm;
      const Eigen::Vector3d d = L * dw;
      int best = 0;
      double best_score = -1;
      for (int k = 0; k < 3; ++k) {
        const double score = std::abs(d[k]) / grad_norm[k];
        if (score > best_score) best_score = score, best = k;
      }
      g.stack[p] = static_cast<uint8_t>(best);
      const double len = dw.norm();
      g.mm_per_index[p] = std::abs(d[best]) > 0 ? len / std::abs(d[best]) : 0.0;
      double t0, t1;
      clip_to_support(a, d, mu.dims, t0, t1);
      if (t1 > t0) {
        g.chord_mm[p] = (t1 - t0) * len;
        g.planes_inside[p] = (t1 - t0) * std::abs(d[best]);
      }
      auto& b = box[best];
      b[0] = std::min(b[0], c), b[1] = std::min(b[1], r), b[2] = std::max(b[2], c), b[3] = std::max(b[3], r);
      ++g.pixels_per_stack[best];
    }
  for (int k = 0; k < 3; ++k) {
    if (box[k][2] < 0)
      g.scissor[k] = {0, 0, 0, 0};
    else
      g.scissor[k] = {box[k][0], box[k][1], box[k][2] - box[k][0] + 1, box[k][3] - box[k][1] + 1};
  }
  return g;
}

}  // namespace drrlab::gl
