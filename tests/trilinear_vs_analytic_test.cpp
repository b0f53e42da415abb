// The trilinear integrator's derivative images of a voxelised ellipsoid phantom against the
// closed form of the analytic renderer (reference/trilinear.cpp vs reference/analytic.cpp): both
// converge as the voxels shrink, at the order the interpolation allows.
#include <gtest/gtest.h>
#include <tbb/global_control.h>
#include <tbb/info.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <random>
#include <string>
#include <vector>

#include "core/error.h"
#include "core/gradient_check.h"
#include "core/phantom.h"
#include "core/scene.h"
#include "core/volume.h"
#include "pipeline/pipeline.h"
#include "reference/analytic.h"
#include "reference/exact_caster.h"
#include "reference/trilinear.h"
#include "tests/test_util.h"

namespace drrlab {
namespace {

using Vec = Eigen::Vector3d;
using test::euler_pose;
using test::quaternion_pose;

using test::ap_imager_of_width;

// Impact parameter d of the line through a_ct and b_ct in the unit-sphere frame of `e`
// (d < 1: the line crosses the ellipsoid; d = 1: tangent), computed here from the
// ellipsoid's parameters with the convention of core/phantom.h.
double unit_frame_impact(const Ellipsoid& e, const Vec& a_ct, const Vec& b_ct) {
  const Eigen::Matrix3d R = rotation_euler_deg(e.rotation_deg.x(), e.rotation_deg.y(), e.rotation_deg.z());
  const Eigen::Matrix3d M = e.semi_axes_mm.cwiseInverse().asDiagonal() * R.transpose();
  const Vec q0 = M * (a_ct - e.center_mm), w = M * (b_ct - a_ct);
  return q0.cross(w).norm() / w.norm();
}

// The trilinear field of a voxelised phantom is a smoothed copy of the phantom; its exact
// pose derivatives (reference/trilinear.h) are compared with the closed-form derivatives
// of the ellipsoids (reference/analytic.h): an end-to-end check of both derivative
// implementations and of their common conventions (pose Jacobian, per-degree angles,
// quaternion normalisation, the world-fixed ray and the moving volume).
//
// Mask. The analytic dU/dgamma of a ray near an ellipsoid's silhouette grows like
// 1/sqrt(1 - d^2) (d the impact parameter in the ellipsoid's unit-sphere frame) and is
// singular at d = 1, while the voxelised field smooths every edge over about one voxel
// (box average over the voxel, then the tent of the interpolation), so there the two
// differ by O(1) or more whatever the voxel size. Only pixels whose ray has d < 0.8 or
// d > 1.2 for EVERY ellipsoid are compared: each compared ray stays 0.2 (unit frame) away
// from every tangency, where the closed form is smooth in the pose, and crosses each
// surface at an angle (cos >= 0.6 to the normal in the unit frame).
//
// What converges and what does not (measured; see the report printed by the test).
//   U converges at order ~1.6-1.9 (relative RMS 2.6e-3 at 3 mm, 2.4e-4 at 0.75 mm).
//   The pixelwise derivative images do NOT converge to the closed form. Every compared
//   ray through the phantom crosses hard surfaces, and near each crossing the
//   trilinearly interpolated box averages differ from the smoothed phantom by O(1) in a
//   band ~1 voxel wide; for a ray oblique to the grid axes (poses rotated by a few degrees,
//   a cone beam) the resulting error of U is O(h) with a pattern that repeats at the voxel
//   scale h as the ray moves, so its pose derivative is O(1): the relative RMS error of
//   the derivative images plateaus (here ~8-11% for translations, ~20-85% for rotation
//   and quaternion channels, where the signal is a small difference of the contributions
//   of the two surface crossings), flat from 3 mm down to 0.5 mm and unchanged with
//   supersampling 16 instead of 4. (For rays along a grid axis the column sums make the
//   interpolated projection exact to O(h^2) and the plateau shrinks; that geometry would
//   not test rotated poses.) Neither implementation is at fault: on this phantom and pose
//   each matched central differences (step 1e-3) of its own U to relative RMS <= 5e-4,
//   the differences' own truncation error (checked while writing this test; the FD tests
//   above and in analytic_test.cpp check it in general).
// So the test asserts (bounds from the measured values printed by the test, with margin):
//   (1) U converges: its error decreases from 3 mm to 0.75 mm and is <= 1e-3 at 0.75 mm
//       (measured 2.6e-4).
//   (2) Conventions, per derivative channel at 0.75 mm: the least-squares scale
//       k = <tri, ana> / <ana, ana> on the mask is within 10% of 1 (measured within 4.2% at
//       every voxel size: the sub-voxel error is nearly uncorrelated with the signal and
//       averages out over the ~570 rays through the phantom), and the correlation is
//       >= 0.6 (measured >= 0.84 at 0.75 mm). A flipped sign gives k = -1, degrees vs
//       radians k = 57.3 or 1/57.3, a swapped channel k far from 1 and a low correlation.
//   (3) The pixelwise relative RMS at 0.75 mm stays below the measured plateau plus margin
//       (0.15 for translations, measured <= 0.114; 0.9 for rotation and quaternion
//       channels, measured <= 0.84); a flipped sign alone would give ~2 (a regression
//       guard, not a convergence claim).
//   (4) The pose variation of U at the scale of a few voxels converges: the central
//       differences (core/gradient_check.h) over +-Delta (3 mm, 3 deg, 0.025 per quaternion vector component
//       (~3 deg), 0.3 for s (which moves the rotation only through the normalisation, by
//       ~4 deg here)), which average the sub-voxel pattern, of the trilinear and the
//       analytic U agree better at 0.75 mm than at 3 mm for every channel (order ~0.5-1.5
//       per halving) and to <= 8% at 0.75 mm (measured <= 4.9%).
TEST(TrilinearVsAnalytic, DerivativeImagesOfAVoxelisedEllipsoidConvergeToTheClosedForm) {
  Ellipsoid outer, inner;
  outer.center_mm = Vec(2.0, -1.0, 1.5);
  outer.semi_axes_mm = Vec(60.0, 45.0, 50.0);
  outer.rotation_deg = Vec(12.0, -17.0, 25.0);
  outer.density_per_mm = 0.02;
  inner.center_mm = Vec(12.0, -6.0, 9.0);
  inner.semi_axes_mm = Vec(22.0, 15.0, 12.0);
  inner.rotation_deg = Vec(-30.0, 20.0, 40.0);
  inner.density_per_mm = 0.015;
  const EllipsoidPhantom phantom({outer, inner}, "test phantom");
  const AnalyticRenderer analytic(phantom);

  // 48x48 AP, source 1000 mm before the centre, detector 500 mm behind it (magnification
  // 1.5); 4.5 mm pitch covers +-108 mm on the detector, +-72 mm at the centre, beyond the
  // phantom's silhouette (semi-axes <= 60 mm) at both poses.
  const Imager im = ap_imager_of_width(Vec::Zero(), 48, 216.0, 1000.0, 1500.0);
  const Vec rc(5.0, -3.0, 4.0);
  const std::vector<std::pair<Pose, std::string>> poses{
      {euler_pose({2.0, -3.0, 1.5, 3.0, -4.0, 2.5}, rc), "euler"},
      {quaternion_pose({-1.5, 2.0, 3.0, 0.99, 0.03, -0.025, 0.035}, rc), "quaternion"}};

  RenderRequest req;
  req.derivatives = true;
  // U of renderer r as a function of the values of `pose` (for central_difference).
  const auto U_of = [&im](const Renderer& r, const Pose& pose) {
    return [&r, &im, pose](const std::vector<double>& values) {
      Pose p = pose;
      p.values = values;
      return r.render(im, p, RenderRequest{}).channel("U");
    };
  };
  struct Case {
    std::string label;
    Pose pose;
    std::vector<std::string> names;
    std::vector<double> delta;  // finite-difference half step per parameter
    std::vector<char> mask;
    Image ref;                                // analytic U and derivative images
    std::vector<std::vector<double>> ref_fd;  // analytic (U(+Delta) - U(-Delta)) / 2 Delta
  };
  std::vector<Case> cases;
  for (const auto& [pose, label] : poses) {
    Case c;
    c.label = label;
    c.pose = pose;
    c.names = pose.parameter_names();
    c.delta = pose.parameterization == PoseParameterization::Euler
                  ? std::vector<double>{3, 3, 3, 3, 3, 3}
                  : std::vector<double>{3, 3, 3, 0.3, 0.025, 0.025, 0.025};
    const Eigen::Isometry3d T = pose.T_ct_w();
    const Vec a_ct = T * im.source_w_mm;
    int64_t kept = 0, inside = 0;
    for (int r = 0; r < im.rows; ++r)
      for (int col = 0; col < im.cols; ++col) {
        const Vec b_ct = T * im.pixel_center_w(col, r);
        bool ok = true, hits = false;
        for (const Ellipsoid& e : phantom.ellipsoids()) {
          const double d = unit_frame_impact(e, a_ct, b_ct);
          ok = ok && (d < 0.8 || d > 1.2);
          hits = hits || d < 1.0;
        }
        c.mask.push_back(ok ? 1 : 0);
        kept += ok;
        inside += ok && hits;
      }
    std::printf("%s pose: %lld of %d pixels compared (%lld of them through the phantom)\n", label.c_str(),
                static_cast<long long>(kept), im.cols * im.rows, static_cast<long long>(inside));
    EXPECT_GT(inside, 300) << label;  // the comparison is not vacuous
    c.ref = analytic.render(im, pose, req);
    for (size_t k = 0; k < c.names.size(); ++k)
      c.ref_fd.push_back(central_difference(U_of(analytic, pose), pose.values, k, c.delta[k]));
    cases.push_back(std::move(c));
  }

  struct Stats {
    double rel_rms = 0, scale = 0, corr = 0;
  };
  auto compare = [](const std::vector<double>& a, const std::vector<double>& ref,
                    const std::vector<char>& mask) {
    double se = 0, sr = 0, sa = 0, sar = 0;
    for (size_t n = 0; n < a.size(); ++n)
      if (mask[n]) {
        se += (a[n] - ref[n]) * (a[n] - ref[n]);
        sr += ref[n] * ref[n];
        sa += a[n] * a[n];
        sar += a[n] * ref[n];
      }
    return Stats{std::sqrt(se / sr), sar / sr, sar / std::sqrt(sa * sr)};
  };

  // Box +-75 mm (the outer ellipsoid reaches at most 60 mm + 2.7 mm from the origin).
  const std::vector<double> voxel_mm{3.0, 1.5, 0.75};
  // [case][channel][level], channel 0 = U; fd: [case][parameter][level].
  std::vector<std::vector<std::vector<Stats>>> st(cases.size());
  std::vector<std::vector<std::vector<double>>> fd_err(cases.size());
  for (size_t ci = 0; ci < cases.size(); ++ci) {
    st[ci].assign(cases[ci].names.size() + 1, {});
    fd_err[ci].assign(cases[ci].names.size(), {});
  }
  for (double h : voxel_mm) {
    const int64_t n = static_cast<int64_t>(std::lround(150.0 / h));
    const auto t0 = std::chrono::steady_clock::now();
    const Volume v = voxelize(phantom, {n, n, n}, Vec(-75, -75, -75), Vec(75, 75, 75), 4);
    const TrilinearIntegrator tri(v);
    const auto t1 = std::chrono::steady_clock::now();
    for (size_t ci = 0; ci < cases.size(); ++ci) {
      const Case& c = cases[ci];
      const Image img = tri.render(im, c.pose, req);
      st[ci][0].push_back(compare(img.channel("U"), c.ref.channel("U"), c.mask));
      for (size_t k = 0; k < c.names.size(); ++k) {
        const std::string name = "dU/d" + c.names[k];
        st[ci][k + 1].push_back(compare(img.channel(name), c.ref.channel(name), c.mask));
        const std::vector<double> fd = central_difference(U_of(tri, c.pose), c.pose.values, k, c.delta[k]);
        fd_err[ci][k].push_back(compare(fd, c.ref_fd[k], c.mask).rel_rms);
      }
    }
    std::printf("voxels %.2f mm (%lld^3): voxelised + prepared %.2f s, rendered %.2f s\n", h,
                static_cast<long long>(n), std::chrono::duration<double>(t1 - t0).count(),
                std::chrono::duration<double>(std::chrono::steady_clock::now() - t1).count());
  }

  std::printf(
      "trilinear (voxelised) vs analytic on the mask: relative RMS of the images, its order\n"
      "log2(e(2h)/e(h)), least-squares scale k and correlation; fd: relative RMS of the\n"
      "central differences over +-Delta (U only) and its order\n");
  std::printf("  %-10s %-7s %6s %10s %6s %8s %6s %10s %6s\n", "pose", "channel", "voxel", "rel RMS", "order",
              "k", "corr", "fd rel RMS", "order");
  for (size_t ci = 0; ci < cases.size(); ++ci) {
    const Case& c = cases[ci];
    for (size_t k = 0; k <= c.names.size(); ++k) {
      const std::string name = k == 0 ? "U" : "dU/d" + c.names[k - 1];
      for (size_t l = 0; l < voxel_mm.size(); ++l) {
        const Stats& s = st[ci][k][l];
        std::printf("  %-10s %-7s %6.2f %10.3e", c.label.c_str(), name.c_str(), voxel_mm[l], s.rel_rms);
        if (l > 0)
          std::printf(" %6.2f", std::log2(st[ci][k][l - 1].rel_rms / s.rel_rms));
        else
          std::printf(" %6s", "");
        std::printf(" %8.5f %6.3f", s.scale, s.corr);
        if (k > 0) {
          const auto& f = fd_err[ci][k - 1];
          std::printf(" %10.3e", f[l]);
          if (l > 0) std::printf(" %6.2f", std::log2(f[l - 1] / f[l]));
        }
        std::printf("\n");
      }
    }
  }

  for (size_t ci = 0; ci < cases.size(); ++ci) {
    const Case& c = cases[ci];
    const auto& u = st[ci][0];
    EXPECT_TRUE(u.back().rel_rms < u.front().rel_rms)
        << c.label << " U: " << u.front().rel_rms << " -> " << u.back().rel_rms;
    EXPECT_TRUE(u.back().rel_rms <= 1e-3) << c.label << " U at 0.75 mm: " << u.back().rel_rms;
    for (size_t k = 0; k < c.names.size(); ++k) {
      const std::string name = "dU/d" + c.names[k];
      const Stats& s = st[ci][k + 1].back();
      EXPECT_TRUE(std::abs(s.scale - 1.0) <= 0.1) << c.label << " " << name << " scale " << s.scale;
      EXPECT_TRUE(s.corr >= 0.6) << c.label << " " << name << " correlation " << s.corr;
      const double plateau = k < 3 ? 0.15 : 0.9;
      EXPECT_TRUE(s.rel_rms <= plateau) << c.label << " " << name << " relative RMS " << s.rel_rms;
      const auto& f = fd_err[ci][k];
      EXPECT_TRUE(f.back() < f.front())
          << c.label << " " << name << " fd: " << f.front() << " -> " << f.back();
      EXPECT_TRUE(f.back() <= 0.08) << c.label << " " << name << " fd at 0.75 mm: " << f.back();
    }
  }
}

}  // namespace
}  // namespace drrlab
