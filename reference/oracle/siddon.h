// drrlab: an independent, slow Siddon-style line integral for verification.
//
// Siddon (1985): all plane crossings of the segment are computed directly (no
// incremental stepping) in long double, sorted, and each segment is assigned to the
// voxel holding its midpoint (the half-open cells of exact_caster.h); the sum is in
// long double. It shares no code with ExactCaster (own world -> index map, own
// clipping), so agreement between the two is evidence, not tautology. Used by the
// tests and by `drrlab bench` as the float64 reference on the real CTs.
#pragma once

#include <Eigen/Geometry>
#include <vector>

#include "core/volume.h"

namespace drrlab {

// Line integral of the piecewise-constant field of `v` along the world segment
// a_w -> b_w at pose T_ct_w. With `values` (one double per voxel) those are integrated
// instead of the volume's float32 data; `length_inside` receives the length inside the
// grid box.
long double siddon_reference(const Volume& v, const Eigen::Vector3d& a_w, const Eigen::Vector3d& b_w,
                             const Eigen::Isometry3d& T_ct_w, const std::vector<double>* values = nullptr,
                             long double* length_inside = nullptr);

}  // namespace drrlab
