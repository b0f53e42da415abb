// Tests of the smooth references (reference/trilinear.h): the exact trilinear line
// integral against an independent long-double quadrature and closed forms, its analytic
// pose derivatives against Richardson-extrapolated finite differences (random smooth
// volumes and both real CTs), the stiff cases of ../shared/stiff-cases.md ("Smooth
// (trilinear) integrator", "Transgraph and poses"), thread-count determinism, and the
// convergence of the fixed-step sampler. Timings are printed, never asserted.
#include "reference/trilinear.h"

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

#include "reference/exact_caster.h"
#include "pipeline/pipeline.h"
#include "core/error.h"
#include "core/scene.h"
#include "core/volume.h"
#include "tests/test_util.h"

namespace drrlab {
namespace {

using Vec = Eigen::Vector3d;
using LD = long double;

// ---------------------------------------------------------------------------------
// Volumes, poses and imagers
// ---------------------------------------------------------------------------------

Volume empty_volume(std::array<int64_t, 3> dims, Vec spacing, Vec origin, Eigen::Matrix3d direction) {
  Volume v;
  v.dims = dims;
  v.spacing_mm = spacing;
  v.origin_mm = origin;
  v.direction = direction;
  v.data.assign(static_cast<size_t>(v.voxel_count()), 0.0f);
  return v;
}

Volume random_volume(std::array<int64_t, 3> dims, Vec spacing, Vec origin, Eigen::Matrix3d direction,
                     std::mt19937_64& rng) {
  Volume v = empty_volume(dims, spacing, origin, direction);
  std::uniform_real_distribution<float> mu(0.0f, 0.05f);
  for (float& x : v.data) x = mu(rng);
  return v;
}

// A smooth volume: two Gaussian blobs (sigma several voxels) sampled at the voxel centres.
// Its trilinear field still has gradient jumps at cell faces, but they are small
// (~ spacing^2 / sigma^2 of the gradient), which keeps finite differences reliable.
Volume blob_volume(std::array<int64_t, 3> dims, Vec spacing, Eigen::Matrix3d direction,
                   Vec shift_mm = Vec::Zero()) {
  Volume v = empty_volume(dims, spacing, Vec::Zero(), direction);
  v.origin_mm = -v.T_ct_ijk().linear() * Vec(0.5 * (dims[0] - 1), 0.5 * (dims[1] - 1), 0.5 * (dims[2] - 1));
  const Vec c1 = v.center_ct_mm() + Vec(2.0, -1.5, 1.0) + shift_mm,
            c2 = v.center_ct_mm() + Vec(-4.0, 3.0, -2.5) - shift_mm;
  const double s1 = 5.0, s2 = 3.5;
  for (int64_t k = 0; k < dims[2]; ++k)
    for (int64_t j = 0; j < dims[1]; ++j)
      for (int64_t i = 0; i < dims[0]; ++i) {
        const Vec p =
            v.T_ct_ijk() * Vec(static_cast<double>(i), static_cast<double>(j), static_cast<double>(k));
        v.data[static_cast<size_t>(v.index(i, j, k))] =
            static_cast<float>(0.03 * std::exp(-(p - c1).squaredNorm() / (2 * s1 * s1)) +
                               0.02 * std::exp(-(p - c2).squaredNorm() / (2 * s2 * s2)));
      }
  return v;
}

Eigen::Matrix3d random_rotation(std::mt19937_64& rng) {
  std::normal_distribution<double> n(0, 1);
  Eigen::Quaterniond q(n(rng), n(rng), n(rng), n(rng));
  return q.normalized().toRotationMatrix();
}

Pose euler_pose(std::vector<double> values, Vec center = Vec::Zero()) {
  Pose p;
  p.parameterization = PoseParameterization::Euler;
  p.values = std::move(values);
  p.center_w_mm = center;
  return p;
}

Pose quaternion_pose(std::vector<double> values, Vec center = Vec::Zero()) {
  Pose p;
  p.parameterization = PoseParameterization::Quaternion;
  p.values = std::move(values);
  p.center_w_mm = center;
  return p;
}

// Source `source_mm` before `iso` along +y, detector `detector_mm` from the source.
Imager ap_imager(const Vec& iso, int n, double width_mm, double source_mm = 1000.0,
                 double detector_mm = 1500.0) {
  Imager im;
  im.name = "ap";
  im.source_w_mm = iso + Vec(0, -source_mm, 0);
  im.center_w_mm = im.source_w_mm + Vec(0, detector_mm, 0);
  im.u_w = Vec::UnitX();
  im.v_w = Vec(0, 0, -1);
  im.cols = im.rows = n;
  im.du_mm = im.dv_mm = width_mm / n;
  return im;
}

// ---------------------------------------------------------------------------------
// The independent reference: a brute-force tent-sum field in long double and 20-point
// Gauss-Legendre on every interval between integer-plane crossings (shares no code with
// reference/trilinear.cpp).
// ---------------------------------------------------------------------------------

struct GaussRule {
  std::vector<LD> x, w;  // nodes and weights on [-1, 1]
};

// Nodes by Newton's method on the Legendre polynomial (three-term recurrence).
GaussRule gauss_legendre(int n) {
  GaussRule g;
  const LD pi = 3.141592653589793238462643383279502884L;
  for (int i = 0; i < n; ++i) {
    LD x = std::cos(pi * (i + 0.75L) / (n + 0.5L)), dp = 0;
    for (int it = 0; it < 100; ++it) {
      LD p0 = 1, p1 = x;
      for (int k = 2; k <= n; ++k) {
        const LD p2 = ((2 * k - 1) * x * p1 - (k - 1) * p0) / k;
        p0 = p1;
        p1 = p2;
      }
      dp = n * (x * p1 - p0) / (x * x - 1);
      const LD dx = p1 / dp;
      x -= dx;
      if (std::abs(dx) < 1e-19L) break;
    }
    g.x.push_back(x);
    g.w.push_back(2 / ((1 - x * x) * dp * dp));
  }
  return g;
}

LD tent(LD u) { return std::max<LD>(0, 1 - std::abs(u)); }

// F(x) = sum over the 8 nearest voxel centres of mu * product of tents (zero outside).
LD field_reference(const Volume& v, LD x, LD y, LD z) {
  const int64_t i0 = static_cast<int64_t>(std::floor(x)), j0 = static_cast<int64_t>(std::floor(y)),
                k0 = static_cast<int64_t>(std::floor(z));
  LD sum = 0;
  for (int64_t k = k0; k <= k0 + 1; ++k)
    for (int64_t j = j0; j <= j0 + 1; ++j)
      for (int64_t i = i0; i <= i0 + 1; ++i) {
        if (i < 0 || j < 0 || k < 0 || i >= v.dims[0] || j >= v.dims[1] || k >= v.dims[2]) continue;
        sum += static_cast<LD>(v.at(i, j, k)) * tent(x - i) * tent(y - j) * tent(z - k);
      }
  return sum;
}

using LMat = Eigen::Matrix<LD, 3, 3>;
using LVec = Eigen::Matrix<LD, 3, 1>;

// U of the world segment a -> b at `pose`, and the length inside the box [-1, n]^3.
LD reference_U(const Volume& v, const Pose& pose, const Vec& a_w, const Vec& b_w, LD* L_mm = nullptr) {
  static const GaussRule g = gauss_legendre(20);
  const Eigen::Affine3d T = v.T_ijk_ct() * pose.T_ct_w();
  const LMat M = T.linear().cast<LD>();
  const LVec tr = T.translation().cast<LD>();
  const LVec a = M * a_w.cast<LD>() + tr, b = M * b_w.cast<LD>() + tr, d = b - a;
  const LD length = (b_w.cast<LD>() - a_w.cast<LD>()).norm();
  std::vector<LD> ts{0, 1};
  LD lo = 0, hi = 1;
  for (int ax = 0; ax < 3; ++ax) {
    const LD n = static_cast<LD>(v.dims[ax]);
    if (d[ax] == 0) {
      if (!(a[ax] > -1 && a[ax] < n)) lo = 1, hi = 0;
      continue;
    }
    for (int64_t k = -1; k <= v.dims[ax]; ++k) {
      const LD t = (k - a[ax]) / d[ax];
      if (t > 0 && t < 1) ts.push_back(t);
    }
    LD t0 = (-1 - a[ax]) / d[ax], t1 = (n - a[ax]) / d[ax];
    if (t0 > t1) std::swap(t0, t1);
    lo = std::max(lo, t0);
    hi = std::min(hi, t1);
  }
  if (L_mm) *L_mm = hi > lo ? (hi - lo) * length : 0;
  std::sort(ts.begin(), ts.end());
  LD sum = 0;
  for (size_t n = 0; n + 1 < ts.size(); ++n) {
    const LD half = (ts[n + 1] - ts[n]) / 2, mid = (ts[n + 1] + ts[n]) / 2;
    for (size_t q = 0; q < g.x.size(); ++q) {
      const LVec p = a + (mid + half * g.x[q]) * d;
      sum += half * g.w[q] * field_reference(v, p[0], p[1], p[2]);
    }
  }
  return sum * length;
}

// Relative error floored at `floor_abs` (one voxel's integral at the largest mu): chords
// clipped at a corner of the support can be arbitrarily short, and their U is then set by
// the rounding of the endpoints (~1e-16 of their coordinates), not by the integrator.
double rel_err(double got, LD want, double floor_abs) {
  return static_cast<double>(std::abs(static_cast<LD>(got) - want) / std::max<LD>(std::abs(want), floor_abs));
}

double voxel_floor(const Volume& v) {
  return static_cast<double>(*std::max_element(v.data.begin(), v.data.end())) * v.spacing_mm.minCoeff();
}

// World point of a continuous voxel index.
Vec world_of_index(const Volume& v, const Vec& x) { return v.T_ct_ijk() * x; }

// ---------------------------------------------------------------------------------
// Finite differences
// ---------------------------------------------------------------------------------

struct ChannelError {
  std::string name;
  double rel_rms = 0, rel_max = 0;
};

Image render_U(const Renderer& r, const Imager& im, const Pose& pose) {
  RenderRequest req;
  return r.render(im, pose, req);
}

// Central differences with Richardson extrapolation, (4 D(h/2) - D(h)) / 3 (error
// O(h^4) where U is smooth), against the analytic channels. Relative RMS is
// RMS(analytic - FD) / RMS(FD), relative max is max|analytic - FD| / max|FD|.
std::vector<ChannelError> check_derivatives(const Renderer& r, const Imager& im, const Pose& pose,
                                            const std::vector<double>& h, const char* label) {
  RenderRequest req;
  req.derivatives = true;
  const Image analytic = r.render(im, pose, req);
  const auto names = pose.parameter_names();
  std::vector<ChannelError> out;
  for (size_t n = 0; n < names.size(); ++n) {
    auto shifted = [&](double delta) {
      Pose p = pose;
      p.values[n] += delta;
      return render_U(r, im, p).channel("U");
    };
    const auto up = shifted(h[n]), down = shifted(-h[n]), up2 = shifted(h[n] / 2), down2 = shifted(-h[n] / 2);
    const auto& a = analytic.channel("dU/d" + names[n]);
    double se = 0, sr = 0, me = 0, mr = 0;
    for (size_t p = 0; p < a.size(); ++p) {
      const double d1 = (up[p] - down[p]) / (2 * h[n]), d2 = (up2[p] - down2[p]) / h[n];
      const double fd = (4 * d2 - d1) / 3;
      const double e = a[p] - fd;
      se += e * e;
      sr += fd * fd;
      me = std::max(me, std::abs(e));
      mr = std::max(mr, std::abs(fd));
    }
    ChannelError c{"dU/d" + names[n], std::sqrt(se / std::max(sr, 1e-300)), me / std::max(mr, 1e-300)};
    if (!(sr > 0)) c.rel_rms = c.rel_max = std::sqrt(se) > 0 ? INFINITY : 0.0;
    std::printf("  %-10s %-8s relative RMS %.3g, relative max %.3g (RMS of FD %.4g)\n", label, c.name.c_str(),
                c.rel_rms, c.rel_max, std::sqrt(sr / static_cast<double>(a.size())));
    out.push_back(c);
  }
  return out;
}

bool all_finite(const Image& img) {
  for (const auto& ch : img.channels)
    for (double x : ch)
      if (!std::isfinite(x)) return false;
  return true;
}

// ---------------------------------------------------------------------------------
// (a) Against the independent high-order quadrature
// ---------------------------------------------------------------------------------

TEST(TrilinearIntegrator, MatchesIndependentHighOrderQuadrature) {
  std::mt19937_64 rng(2024);
  std::uniform_int_distribution<int> dim(1, 14);
  std::uniform_real_distribution<double> sp(0.3, 3.0), u(-1, 1);
  double worst = 0, worst_L = 0;
  int hits = 0;
  for (int trial = 0; trial < 40; ++trial) {
    const Volume v = random_volume({dim(rng), dim(rng), dim(rng)}, Vec(sp(rng), sp(rng), sp(rng)),
                                   Vec(u(rng) * 50, u(rng) * 50, u(rng) * 50), random_rotation(rng), rng);
    const TrilinearIntegrator tri(v);
    const Pose pose =
        trial % 2 ? euler_pose({u(rng) * 10, u(rng) * 10, u(rng) * 10, u(rng) * 30, u(rng) * 30, u(rng) * 30},
                               Vec(u(rng) * 20, u(rng) * 20, u(rng) * 20))
                  : quaternion_pose({u(rng) * 10, u(rng) * 10, u(rng) * 10, 1 + u(rng) * 0.5, u(rng) * 0.5,
                                     u(rng) * 0.5, u(rng) * 0.5},
                                    Vec(u(rng) * 20, u(rng) * 20, u(rng) * 20));
    const Eigen::Isometry3d T_w_ct = pose.T_ct_w().inverse();
    const Vec c = v.center_ct_mm();
    const double r = v.extent_mm().norm() + 2 * v.spacing_mm.maxCoeff();
    for (int n = 0; n < 100; ++n) {
      const Vec a = T_w_ct * (c + Vec(u(rng), u(rng), u(rng)).normalized() * r * (1 + std::abs(u(rng)) * 3));
      const Vec b = T_w_ct * (c + Vec(u(rng), u(rng), u(rng)) * r * 0.4);
      const TrilinearRay got = tri.integrate(pose, a, b);
      LD L_ref;
      const LD want = reference_U(v, pose, a, b, &L_ref);
      const double e = rel_err(got.U, want, voxel_floor(v));
      EXPECT_TRUE(e <= 1e-12) << "trial " << trial << " ray " << n << ": " << got.U << " vs " << (double)want;
      const double eL = std::abs(got.L_mm - static_cast<double>(L_ref)) / r;
      EXPECT_TRUE(eL <= 1e-12) << got.L_mm << " vs " << (double)L_ref;
      worst = std::max(worst, e);
      worst_L = std::max(worst_L, eL);
      hits += want > 0;
    }
  }
  EXPECT_GT(hits, 1000);
  std::printf("worst relative error of U vs 20-point long-double quadrature: %.3g over %d hits (L: %.3g)\n",
              worst, hits, worst_L);
}

// ---------------------------------------------------------------------------------
// (b) Analytic truths
// ---------------------------------------------------------------------------------

// A constant-1 volume: a ray that stays in the plateau (index in [0, n-1]) along every
// axis it does not cross sees ramps of exactly half a voxel at each crossed face, so its U
// equals the exact caster's (the half-voxel offsets of the two renderers agree).
TEST(TrilinearIntegrator, ConstantVolumeInteriorRaysEqualExactCaster) {
  test::FpTrap trap;
  std::mt19937_64 rng(3);
  for (bool oblique_grid : {false, true}) {
    Volume v = empty_volume({12, 10, 9}, Vec(1.3, 0.8, 1.7), Vec(3, -2, 5),
                            oblique_grid ? random_rotation(rng) : Eigen::Matrix3d::Identity());
    std::fill(v.data.begin(), v.data.end(), 1.0f);
    const TrilinearIntegrator tri(v);
    const ExactCaster exact(v);
    const auto T = exact.T_grid_w(Pose{});
    struct Case {
      Vec a, b;
    };
    const Case cases[] = {
        {Vec(-4, 3.3, 4.6), Vec(16, 3.3, 4.6)},    // along i, interior
        {Vec(-3, 3.2, 2.9), Vec(14, 5.7, 4.1)},    // oblique, enters and leaves through the i faces
        {Vec(4.4, -3, 2.2), Vec(6.1, 13, 5.9)},    // oblique through the j faces
        {Vec(6.2, 4.1, -5), Vec(4.3, 5.3, 12.5)},  // oblique through the k faces
        {Vec(5.0, 4.0, -5), Vec(5.0, 4.0, 12)},    // along k on a line of voxel centres (cell edge)
    };
    for (const auto& cs : cases) {
      const Vec a = world_of_index(v, cs.a), b = world_of_index(v, cs.b);
      const RayIntegral want = exact.integrate(T, a, b);
      const TrilinearRay got = tri.integrate(Pose{}, a, b);
      EXPECT_TRUE(std::abs(got.U - want.U) <= 1e-13 * want.U) << got.U << " vs " << want.U;
      EXPECT_GT(want.U, 5.0);
    }
    // Along i the trilinear support is one voxel longer than the exact caster's box.
    const TrilinearRay along =
        tri.integrate(Pose{}, world_of_index(v, Vec(-4, 3.3, 4.6)), world_of_index(v, Vec(16, 3.3, 4.6)));
    EXPECT_NEAR(along.U, 12 * 1.3, 1e-12);
    EXPECT_NEAR(along.L_mm, 13 * 1.3, 1e-12);
  }
}

// The integral over space: parallel rays on a dense grid aligned with the cells (midpoint
// rule on sub-cells, exact for the piecewise-bilinear projection) times their spacing
// equal the voxel sum times the voxel volume, for both renderers.
TEST(TrilinearIntegrator, IntegralOverSpaceEqualsVoxelSum) {
  std::mt19937_64 rng(4);
  const Volume v =
      random_volume({7, 6, 5}, Vec(1.3, 0.7, 2.1), Vec(-3, 2, 1), Eigen::Matrix3d::Identity(), rng);
  const TrilinearIntegrator tri(v);
  const ExactCaster exact(v);
  const auto T = exact.T_grid_w(Pose{});
  double voxel_sum = 0;
  for (float x : v.data) voxel_sum += x;
  const double want = voxel_sum * v.spacing_mm.prod();
  const int M = 4;  // rays per cell and axis; M even puts the exact caster's faces on sub-cell faces
  for (int axis : {2, 0}) {
    const int u = (axis + 1) % 3, w = (axis + 2) % 3;
    double sum_tri = 0, sum_exact = 0;
    for (int64_t p = 0; p < M * (v.dims[u] + 1); ++p)
      for (int64_t q = 0; q < M * (v.dims[w] + 1); ++q) {
        Vec x0, x1;
        x0[u] = x1[u] = -1 + (p + 0.5) / M;
        x0[w] = x1[w] = -1 + (q + 0.5) / M;
        x0[axis] = -5;
        x1[axis] = static_cast<double>(v.dims[axis]) + 4;
        const Vec a = world_of_index(v, x0), b = world_of_index(v, x1);
        sum_tri += tri.integrate(Pose{}, a, b).U;
        sum_exact += exact.integrate(T, a, b).U;
      }
    const double area = v.spacing_mm[u] * v.spacing_mm[w] / (M * M);
    std::printf("axis %d: trilinear %.15g, exact %.15g, voxel sum %.15g (mu mm^3)\n", axis, sum_tri * area,
                sum_exact * area, want);
    EXPECT_TRUE(std::abs(sum_tri * area - want) <= 1e-12 * want);
    EXPECT_TRUE(std::abs(sum_exact * area - want) <= 1e-12 * want);
  }
}

// One non-zero voxel: F is mu times the product of three tents, whose closed-form line
// integrals are mu s_x (1 - |dy|)(1 - |dz|) along i and mu |diag| / 2 along the body
// diagonal of the index frame (integral of (1 - |t|)^3 over [-1, 1] is 1/2).
TEST(TrilinearIntegrator, SingleVoxelGivesTheTentIntegral) {
  test::FpTrap trap;
  Volume v = empty_volume({5, 5, 5}, Vec(1.1, 0.9, 1.3), Vec(10, 20, 30), Eigen::Matrix3d::Identity());
  v.data[static_cast<size_t>(v.index(2, 3, 1))] = 0.7f;
  const double mu = static_cast<double>(0.7f);
  const TrilinearIntegrator tri(v);
  for (double dy : {-0.75, -0.2, 0.0, 0.35, 0.9})
    for (double dz : {-0.6, 0.0, 0.45}) {
      const TrilinearRay r = tri.integrate(Pose{}, world_of_index(v, Vec(-3, 3 + dy, 1 + dz)),
                                           world_of_index(v, Vec(9, 3 + dy, 1 + dz)));
      const double want = mu * 1.1 * (1 - std::abs(dy)) * (1 - std::abs(dz));
      EXPECT_NEAR(r.U, want, 1e-15 * 4) << dy << " " << dz;
    }
  const Vec c(2, 3, 1), diag(1, 1, 1);
  const TrilinearRay r =
      tri.integrate(Pose{}, world_of_index(v, c - 2.5 * diag), world_of_index(v, c + 1.7 * diag));
  const double len = Vec(1.1, 0.9, 1.3).norm();
  EXPECT_NEAR(r.U, mu * len / 2, 1e-14);
}

// ---------------------------------------------------------------------------------
// (c) Derivatives against finite differences on smooth volumes
// ---------------------------------------------------------------------------------

// h: 1e-4 mm, 1e-4 deg, 1e-5 per quaternion component. U(gamma) is C1 but its second
// derivative jumps whenever a ray passes through a cell edge (the gradient of F jumps at
// cell faces); a central difference straddling such an event is only O(h) accurate and
// Richardson does not help there. Small h makes such events rare (a fraction ~h of the
// rays) and the blob keeps their size small; rotated grids and poses keep rays out of
// cell faces, where U itself has a kink. Rounding (1e-16 of U / h ~ 1e-12) is far below.
TEST(TrilinearDerivatives, MatchRichardsonFiniteDifferencesOnSmoothVolumes) {
  std::mt19937_64 rng(5);
  std::uniform_real_distribution<double> u(-1, 1), sp(0.8, 1.6);
  double worst = 0;
  for (int trial = 0; trial < 3; ++trial) {
    // Random grid orientation, spacing and blob placement; random poses near the volume.
    Volume v = blob_volume({28, 26, 30}, Vec(sp(rng), sp(rng), sp(rng)), random_rotation(rng),
                           Vec(u(rng), u(rng), u(rng)) * 4);
    const TrilinearIntegrator tri(v);
    const Vec iso = v.center_ct_mm();
    const Imager im = ap_imager(iso, 24, 60.0, 300.0, 500.0);
    const Vec center = iso + Vec(u(rng), u(rng), u(rng)) * 8;
    const Pose euler =
        euler_pose({u(rng) * 3, u(rng) * 3, u(rng) * 3, u(rng) * 20, u(rng) * 20, u(rng) * 20}, center);
    const Pose quat = quaternion_pose(
        {u(rng) * 3, u(rng) * 3, u(rng) * 3, 1.2 + 0.2 * u(rng), 0.3 * u(rng), 0.3 * u(rng), 0.3 * u(rng)},
        center);
    std::printf("smooth blob %d, %dx%d image:\n", trial, im.cols, im.rows);
    for (const auto& [pose, label] : {std::pair{euler, "euler"}, std::pair{quat, "quaternion"}}) {
      const std::vector<double> h = pose.parameterization == PoseParameterization::Euler
                                        ? std::vector<double>{1e-4, 1e-4, 1e-4, 1e-4, 1e-4, 1e-4}
                                        : std::vector<double>{1e-4, 1e-4, 1e-4, 1e-5, 1e-5, 1e-5, 1e-5};
      for (const auto& c : check_derivatives(tri, im, pose, h, label)) {
        EXPECT_TRUE(c.rel_rms <= 1e-6) << label << " " << c.name << " " << c.rel_rms;
        worst = std::max(worst, c.rel_rms);
      }
    }
  }
  std::printf("worst relative RMS over all channels: %.3g\n", worst);
}

// ---------------------------------------------------------------------------------
// (d) Real CTs
// ---------------------------------------------------------------------------------

// 32x32 AP at the volume centre, source 1000 mm, detector 1500 mm, 409.6 mm wide. Real
// CT fields have large gradient jumps at cell faces (bone edges), so the finite
// differences are the less accurate side; h = 1e-4 mm / deg keeps the events rare.
void check_real_ct(const std::filesystem::path& file) {
  Volume mu = read_volume(file);
  apply_attenuation(mu, AttenuationModel::HU, 0.02);
  const TrilinearIntegrator tri(mu);
  const Vec iso = mu.center_ct_mm();
  const Imager im = ap_imager(iso, 32, 409.6);
  const Pose euler = euler_pose({1, -2, 0.5, 2, -3, 1.5}, iso);
  const Pose quat = quaternion_pose({1, -2, 0.5, 0.99, 0.02, -0.03, 0.015}, iso);
  std::printf("%s, 32x32 AP:\n", file.filename().c_str());
  for (const auto& [pose, label] : {std::pair{euler, "euler"}, std::pair{quat, "quaternion"}}) {
    const std::vector<double> h = pose.parameterization == PoseParameterization::Euler
                                      ? std::vector<double>{1e-4, 1e-4, 1e-4, 1e-4, 1e-4, 1e-4}
                                      : std::vector<double>{1e-4, 1e-4, 1e-4, 1e-6, 1e-6, 1e-6, 1e-6};
    for (const auto& c : check_derivatives(tri, im, pose, h, label))
      EXPECT_TRUE(c.rel_rms <= 1e-4) << label << " " << c.name << " " << c.rel_rms;
  }
}

TEST(TrilinearRealCt, PelvisDerivativesMatchFiniteDifferences) {
  DRRLAB_REQUIRE_DATA(path, "abdomen_pelvis_ct_3mm.nii.gz");
  check_real_ct(path);
}

TEST(TrilinearRealCt, ChestDerivativesMatchFiniteDifferences) {
  DRRLAB_REQUIRE_DATA(path, "chest_ct_1p5mm.nii.gz");
  check_real_ct(path);
}

// ---------------------------------------------------------------------------------
// (e) Stiff cases
// ---------------------------------------------------------------------------------

class TrilinearStiff : public ::testing::Test {
 protected:
  TrilinearStiff()
      : volume_(blob_volume({20, 18, 22}, Vec(1.1, 1.3, 0.9),
                            Eigen::AngleAxisd(0.3, Vec(1, 2, 3).normalized()).toRotationMatrix())),
        tri_(volume_),
        iso_(volume_.center_ct_mm()),
        im_(ap_imager(iso_, 16, 50.0, 300.0, 500.0)) {}
  Image render(const Pose& pose) const {
    RenderRequest req;
    req.want_L = true;
    req.derivatives = true;
    return tri_.render(im_, pose, req);
  }
  Volume volume_;
  TrilinearIntegrator tri_;
  Vec iso_;
  Imager im_;
};

// Gimbal lock, ry = 90 deg exactly and 1e-8, 1e-4 away: finite derivatives that match
// finite differences; at the lock dU/drx and dU/drz are the same rotation (rank loss).
TEST_F(TrilinearStiff, GimbalLockPose) {
  for (double off : {0.0, 1e-8, 1e-4}) {
    const Pose pose = euler_pose({0.5, -1, 0.7, 12, 90 - off, -7}, iso_);
    test::FpTrap trap;
    const Image img = render(pose);
    EXPECT_TRUE(all_finite(img));
    if (off == 0.0) {
      const auto& rx = img.channel("dU/drx");
      const auto& rz = img.channel("dU/drz");
      double plus = 0, minus = 0, norm = 0;
      for (size_t p = 0; p < rx.size(); ++p) {
        plus = std::max(plus, std::abs(rx[p] + rz[p]));
        minus = std::max(minus, std::abs(rx[p] - rz[p]));
        norm = std::max(norm, std::abs(rx[p]));
      }
      EXPECT_GT(norm, 0.0);
      EXPECT_TRUE(std::min(plus, minus) <= 1e-12 * norm) << plus << " " << minus;
    }
  }
  const auto errors = check_derivatives(tri_, im_, euler_pose({0.5, -1, 0.7, 12, 90, -7}, iso_),
                                        {1e-4, 1e-4, 1e-4, 1e-4, 1e-4, 1e-4}, "ry=90");
  for (const auto& c : errors) EXPECT_TRUE(c.rel_rms <= 1e-6) << c.name;
}

// Quaternion scaled by 1e-8 and 1e8: the DRR is unchanged, the s,i,j,k gradient scales
// by 1/s (translations unchanged), and q . grad_q U = 0 (R depends on q/|q| only).
TEST_F(TrilinearStiff, QuaternionScaling) {
  test::FpTrap trap;
  const std::vector<double> q{0.8, 0.3, -0.4, 0.2};
  const Pose base = quaternion_pose({0.5, -1, 0.7, q[0], q[1], q[2], q[3]}, iso_);
  const Image ref = render(base);
  const auto names = base.parameter_names();
  for (double s : {1e-8, 1e8}) {
    Pose p = base;
    for (int n = 0; n < 4; ++n) p.values[3 + n] = q[n] * s;
    const Image img = render(p);
    ASSERT_TRUE(all_finite(img));
    const auto& U0 = ref.channel("U");
    const auto& U1 = img.channel("U");
    double peak = 0;
    for (double x : U0) peak = std::max(peak, x);
    EXPECT_GT(peak, 0.1);
    for (size_t n = 0; n < U0.size(); ++n) EXPECT_TRUE(std::abs(U1[n] - U0[n]) <= 1e-12 * peak);
    for (size_t c = 0; c < names.size(); ++c) {
      const auto& g0 = ref.channel("dU/d" + names[c]);
      const auto& g1 = img.channel("dU/d" + names[c]);
      const double scale = c < 3 ? 1.0 : 1.0 / s;
      double gmax = 0;
      for (double x : g0) gmax = std::max(gmax, std::abs(x));
      for (size_t n = 0; n < g0.size(); ++n)
        EXPECT_TRUE(std::abs(g1[n] - scale * g0[n]) <= 1e-9 * scale * gmax) << names[c] << " s " << s;
    }
    // q . grad_q U = 0 relative to |q| |grad_q U|.
    for (size_t n = 0; n < U1.size(); ++n) {
      double dot = 0, gq = 0;
      for (int m = 0; m < 4; ++m) {
        const double g = img.channel("dU/d" + names[3 + m])[n];
        dot += p.values[3 + m] * g;
        gq += g * g;
      }
      const double qn = scaled_norm4(p.values[3], p.values[4], p.values[5], p.values[6]);
      EXPECT_TRUE(std::abs(dot) <= 1e-10 * qn * std::sqrt(gq) + 1e-300) << dot;
    }
  }
}

// Rotations near 180 deg (euler rz = 180 - 1e-6, a quaternion with s = 1e-7): finite and
// matching finite differences.
TEST_F(TrilinearStiff, RotationNear180Degrees) {
  const Pose euler = euler_pose({0.5, -1, 0.7, 3, -4, 180 - 1e-6}, iso_);
  const Pose quat = quaternion_pose({0.5, -1, 0.7, 1e-7, 0.3, 0.9, -0.2}, iso_);
  {
    test::FpTrap trap;
    EXPECT_TRUE(all_finite(render(euler)));
    EXPECT_TRUE(all_finite(render(quat)));
  }
  for (const auto& c : check_derivatives(tri_, im_, euler, {1e-4, 1e-4, 1e-4, 1e-4, 1e-4, 1e-4}, "rz~180"))
    EXPECT_TRUE(c.rel_rms <= 1e-6) << c.name;
  for (const auto& c :
       check_derivatives(tri_, im_, quat, {1e-4, 1e-4, 1e-4, 1e-5, 1e-5, 1e-5, 1e-5}, "q s~0"))
    EXPECT_TRUE(c.rel_rms <= 1e-6) << c.name;
}

// Translations of 1e4 mm: the volume leaves the field of view; every channel is exactly 0.
TEST_F(TrilinearStiff, HugeTranslationsGiveExactZeros) {
  test::FpTrap trap;
  for (int axis = 0; axis < 3; ++axis)
    for (double t : {1e4, -1e4}) {
      std::vector<double> values{0, 0, 0, 5, -3, 2};
      values[static_cast<size_t>(axis)] = t;
      const Image img = render(euler_pose(values, iso_));
      for (const auto& ch : img.channels)
        for (double x : ch) EXPECT_EQ(x, 0.0);
    }
}

// Rays tangent to the support box [-1, n]^3: in a bounding face (a miss by the convention
// of trilinear.h, and F = 0 there anyway), along an edge, touching a corner, just inside
// (U of order epsilon^2) and grazing at tiny slopes: finite, no NaN, and continuous.
TEST(TrilinearStiffRays, RaysTangentToTheSupportBox) {
  test::FpTrap trap;
  std::mt19937_64 rng(6);
  const Volume v = random_volume({6, 5, 4}, Vec(1, 1, 1), Vec(0, 0, 0), Eigen::Matrix3d::Identity(), rng);
  const TrilinearIntegrator tri(v);  // index = world mm: support [-1, 6] x [-1, 5] x [-1, 4]
  auto ray = [&](const Vec& a, const Vec& b) {
    const TrilinearRay r = tri.integrate(Pose{}, a, b, true);
    EXPECT_TRUE(std::isfinite(r.U) && std::isfinite(r.L_mm));
    for (double d : r.dU) EXPECT_TRUE(std::isfinite(d));
    return r;
  };
  // In the bounding faces: exact misses.
  for (const auto& [a, b] :
       {std::pair{Vec(-5, -1, 1.5), Vec(10, -1, 1.5)}, std::pair{Vec(-5, 5, 1.5), Vec(10, 5, 1.5)},
        std::pair{Vec(2.5, 1.5, -1), Vec(2.5, -7, -1)}, std::pair{Vec(6, 2, -3), Vec(6, 2.5, 9)},
        std::pair{Vec(-1, -1, -5), Vec(-1, -1, 9)},      // along an edge
        std::pair{Vec(-3, -3, -3), Vec(-1, -1, -1)}}) {  // ends at a corner
    const TrilinearRay r = ray(a, b);
    EXPECT_EQ(r.U, 0.0);
    for (double d : r.dU) EXPECT_EQ(d, 0.0);
  }
  // Touching the corner (-1, -1, -1) from outside and passing on.
  EXPECT_EQ(ray(Vec(-3, -3, 1), Vec(1, 1, -3)).U, 0.0);
  // Just inside a face: U is O(eps) (F ramps linearly from 0 there): continuous.
  for (double eps : {1e-6, 1e-9, 1e-12}) {
    const TrilinearRay r = ray(Vec(-5, -1 + eps, 1.5), Vec(10, -1 + eps, 1.5));
    EXPECT_GE(r.U, 0.0);
    EXPECT_LE(r.U, 0.05 * eps * 8 + 1e-300);
  }
  // Grazing the face y = -1 with slopes of 1e-12 .. 1e-6: against the reference.
  for (double slope : {1e-12, 1e-9, 1e-6}) {
    const Vec a(-5, -1 - slope * 5, 1.5), b(10, -1 + slope * 10, 1.5);
    const TrilinearRay r = ray(a, b);
    EXPECT_TRUE(std::abs(r.U - static_cast<double>(reference_U(v, Pose{}, a, b))) <= 1e-15);
  }
}

TEST(TrilinearStiffRays, AllZeroVolumeGivesZeroChannels) {
  test::FpTrap trap;
  const Volume v = empty_volume({9, 8, 7}, Vec(1.2, 1, 0.8), Vec(-5, -4, -3), Eigen::Matrix3d::Identity());
  const TrilinearIntegrator tri(v);
  const Imager im = ap_imager(v.center_ct_mm(), 12, 20.0, 200.0, 300.0);
  for (const Pose& pose :
       {euler_pose({1, 2, 3, 10, 20, 30}), quaternion_pose({1, 2, 3, 0.5, 0.5, 0.1, 0.2})}) {
    RenderRequest req;
    req.derivatives = true;
    const Image img = tri.render(im, pose, req);
    EXPECT_EQ(img.channels.size(), 1 + pose.values.size());
    for (const auto& ch : img.channels)
      for (double x : ch) EXPECT_EQ(x, 0.0);
  }
}

// A one-voxel volume: the field is one tent product (closed forms as for a single voxel)
// and its support is two voxels wide.
TEST(TrilinearStiffRays, OneVoxelVolumeClosedForm) {
  test::FpTrap trap;
  Volume v = empty_volume({1, 1, 1}, Vec(2.0, 0.5, 1.5), Vec(7, -3, 2), Eigen::Matrix3d::Identity());
  v.data[0] = 0.04f;
  const double mu = static_cast<double>(0.04f);
  const TrilinearIntegrator tri(v);
  for (double dy : {0.0, 0.3, -0.8})
    for (double dz : {0.0, -0.25}) {
      const TrilinearRay r =
          tri.integrate(Pose{}, world_of_index(v, Vec(-4, dy, dz)), world_of_index(v, Vec(4, dy, dz)));
      EXPECT_NEAR(r.U, mu * 2.0 * (1 - std::abs(dy)) * (1 - std::abs(dz)), 5e-16);
      EXPECT_NEAR(r.L_mm, 2 * 2.0, 1e-14);
    }
  const TrilinearRay d =
      tri.integrate(Pose{}, world_of_index(v, Vec(-3, -3, -3)), world_of_index(v, Vec(3, 3, 3)));
  EXPECT_NEAR(d.U, mu * Vec(2.0, 0.5, 1.5).norm() / 2, 5e-16);
  // A ray beside the support misses.
  EXPECT_EQ(tri.integrate(Pose{}, world_of_index(v, Vec(-4, 1.0, 0)), world_of_index(v, Vec(4, 1.0, 0))).U,
            0.0);
}

// Axis-parallel rays in cell faces (on planes and lines of voxel centres): U is the sum of
// the voxel row (each tent integrates to one voxel), continuous across the face; the
// derivative across the face is one-sided from the + side (trilinear.h).
TEST(TrilinearStiffRays, AxisParallelRaysInCellFaces) {
  test::FpTrap trap;
  std::mt19937_64 rng(7);
  // Spacings and origin chosen so that index <-> world is exact in binary: the rays lie
  // exactly in the faces.
  const Volume v =
      random_volume({6, 5, 4}, Vec(1.5, 0.5, 0.25), Vec(1, 2, 3), Eigen::Matrix3d::Identity(), rng);
  const TrilinearIntegrator tri(v);
  const Pose pose = euler_pose({0, 0, 0, 0, 0, 0});
  auto along_i = [&](double y, double z) {
    return tri.integrate(pose, world_of_index(v, Vec(-4, y, z)), world_of_index(v, Vec(9, y, z)), true);
  };
  for (int64_t j = 0; j < 4; ++j)
    for (int64_t k = 0; k < 4; ++k) {
      double row = 0, row_up = 0;
      for (int64_t i = 0; i < 6; ++i) {
        row += v.at(i, j, k);
        row_up += v.at(i, j + 1, k);
      }
      const TrilinearRay r = along_i(static_cast<double>(j), static_cast<double>(k));
      EXPECT_NEAR(r.U, 1.5 * row, 1e-14);
      EXPECT_NEAR(r.U, along_i(j + 1e-9, static_cast<double>(k)).U, 1e-9);
      EXPECT_NEAR(r.U, along_i(j - 1e-9, static_cast<double>(k)).U, 1e-9);
      // dU/dty from the + side of the face: with p_ct = p_w + t, dU/dty is the integral
      // of dF/dy_ct = (dF/dy_index) / s_y, and on the + side dF/dy_index = mu(j+1) - mu(j)
      // on the line of centres, so dU/dty = (s_x / s_y) (row_up - row).
      EXPECT_NEAR(r.dU[1], 1.5 / 0.5 * (row_up - row), 1e-13);
      EXPECT_NEAR(r.dU[1], along_i(j + 1e-9, static_cast<double>(k)).dU[1], 1e-7);
    }
  // A ray on a line of voxel centres of a constant volume equals the exact caster's.
  Volume c = empty_volume({6, 5, 4}, Vec(1.5, 0.5, 0.25), Vec(1, 2, 3), Eigen::Matrix3d::Identity());
  std::fill(c.data.begin(), c.data.end(), 1.0f);
  const TrilinearIntegrator tri_c(c);
  const ExactCaster exact(c);
  const Vec a = world_of_index(c, Vec(-4, 2, 1)), b = world_of_index(c, Vec(9, 2, 1));
  EXPECT_NEAR(tri_c.integrate(Pose{}, a, b).U, exact.integrate(exact.T_grid_w(Pose{}), a, b).U, 1e-14);
}

TEST(TrilinearStiffRays, NonFiniteAndDegenerateRaysAreMisses) {
  test::FpTrap trap;
  std::mt19937_64 rng(8);
  const Volume v = random_volume({4, 4, 4}, Vec(1, 1, 1), Vec(0, 0, 0), Eigen::Matrix3d::Identity(), rng);
  const TrilinearIntegrator tri(v);
  const FixedStepSampler sampler(v, 0.5);
  const double nan = std::nan(""), inf = INFINITY;
  for (const auto& [a, b] : {std::pair{Vec(nan, 0, 0), Vec(1, 1, 1)}, std::pair{Vec(0, 0, 0), Vec(inf, 1, 1)},
                             std::pair{Vec(1.5, 1.5, 1.5), Vec(1.5, 1.5, 1.5)}}) {
    EXPECT_EQ(tri.integrate(Pose{}, a, b, true).U, 0.0);
    EXPECT_EQ(sampler.integrate(Pose{}, a, b, true).U, 0.0);
  }
  // Every traversal stays within n0 + n1 + n2 + 1 cell segments (at most n crossings of
  // the n + 1 cells along each axis).
  std::uniform_real_distribution<double> u(-1, 1);
  for (int n = 0; n < 2000; ++n) {
    const TrilinearRay r =
        tri.integrate(Pose{}, Vec(u(rng), u(rng), u(rng)) * 20, Vec(u(rng), u(rng), u(rng)) * 20, true);
    EXPECT_LE(r.steps, 4 + 4 + 4 + 1);
  }
}

// ---------------------------------------------------------------------------------
// (f) Determinism, registration, channel layout
// ---------------------------------------------------------------------------------

TEST(TrilinearIntegrator, ThreadCountDeterminism) {
  std::mt19937_64 rng(9);
  const Volume v =
      random_volume({40, 37, 31}, Vec(1.1, 0.9, 1.3), Vec(-20, -15, -18), random_rotation(rng), rng);
  const TrilinearIntegrator tri(v);
  const FixedStepSampler sampler(v, 0.4);
  Imager im = ap_imager(Vec(0, 0, 0), 97, 120.0, 800.0, 1200.0);
  im.rows = 83;
  RenderRequest req;
  req.want_L = true;
  req.derivatives = true;
  for (const Renderer* r : {static_cast<const Renderer*>(&tri), static_cast<const Renderer*>(&sampler)})
    for (const Pose& pose : {euler_pose({1.5, -2, 3, 10, -20, 5}, Vec(1, 2, 3)),
                             quaternion_pose({1.5, -2, 3, 0.7, 0.1, 0.2, -0.3}, Vec(1, 2, 3))}) {
      std::vector<Image> images;
      for (size_t threads : {1, 2, 3, 8}) {
        tbb::global_control gc(tbb::global_control::max_allowed_parallelism, threads);
        images.push_back(r->render(im, pose, req));
      }
      for (size_t n = 1; n < images.size(); ++n) {
        ASSERT_EQ(images[n].channels.size(), images[0].channels.size());
        for (size_t c = 0; c < images[0].channels.size(); ++c)
          EXPECT_EQ(0, std::memcmp(images[0].channels[c].data(), images[n].channels[c].data(),
                                   images[0].channels[c].size() * sizeof(double)))
              << r->method() << " channel " << images[0].names[c];
      }
    }
}

TEST(TrilinearIntegrator, RegisteredWithChannelsInOrder) {
  std::mt19937_64 rng(10);
  SceneData data;
  data.mu = random_volume({5, 6, 7}, Vec(0.8, 1.2, 1.0), Vec(0, 0, 0), Eigen::Matrix3d::Identity(), rng);
  Scene scene;
  scene.render.method = "trilinear";
  scene.render.derivatives = true;
  const auto tri = make_renderer(scene, data);
  EXPECT_EQ(tri->method(), "trilinear");
  scene.render.method = "sampled";
  scene.render.step_voxels = 0.25;
  const auto sampled = make_renderer(scene, data);
  EXPECT_EQ(sampled->method(), "sampled");
  EXPECT_DOUBLE_EQ(dynamic_cast<const FixedStepSampler&>(*sampled).step_mm(), 0.25 * 0.8);
  const Imager im = ap_imager(data.mu->center_ct_mm(), 4, 4.0, 100.0, 200.0);
  RenderRequest req;
  req.want_L = true;
  req.derivatives = true;
  const Image e = tri->render(im, euler_pose({0, 0, 0, 1, 2, 3}), req);
  EXPECT_EQ(e.names,
            (std::vector<std::string>{"U", "L", "dU/dtx", "dU/dty", "dU/dtz", "dU/drx", "dU/dry", "dU/drz"}));
  req.want_L = false;
  const Image q = sampled->render(im, quaternion_pose({0, 0, 0, 1, 0, 0, 0}), req);
  EXPECT_EQ(q.names, (std::vector<std::string>{"U", "dU/dtx", "dU/dty", "dU/dtz", "dU/ds", "dU/di", "dU/dj",
                                               "dU/dk"}));
  EXPECT_THROW(FixedStepSampler(*data.mu, 0.0), Error);
  EXPECT_THROW(FixedStepSampler(*data.mu, NAN), Error);
}

// ---------------------------------------------------------------------------------
// (g) The fixed-step sampler converges to the exact integral
// ---------------------------------------------------------------------------------

double rel_rms(const std::vector<double>& a, const std::vector<double>& ref) {
  double se = 0, sr = 0;
  for (size_t n = 0; n < a.size(); ++n) {
    se += (a[n] - ref[n]) * (a[n] - ref[n]);
    sr += ref[n] * ref[n];
  }
  return std::sqrt(se / sr);
}

void check_sampler_convergence(const Volume& v, const Imager& im, const Pose& pose, const char* label) {
  const TrilinearIntegrator tri(v);
  RenderRequest req;
  req.derivatives = true;
  const Image ref = tri.render(im, pose, req);
  const auto names = pose.parameter_names();
  std::vector<double> eu, ed;
  const std::vector<double> steps{1.0, 0.5, 0.25, 0.125, 0.0625};
  for (double step : steps) {
    const FixedStepSampler sampler(v, step);
    const Image img = sampler.render(im, pose, req);
    eu.push_back(rel_rms(img.channel("U"), ref.channel("U")));
    double worst = 0;
    for (const auto& n : names)
      worst = std::max(worst, rel_rms(img.channel("dU/d" + n), ref.channel("dU/d" + n)));
    ed.push_back(worst);
  }
  for (size_t n = 0; n < steps.size(); ++n) {
    std::printf("  %s step %.4g voxels: U relative RMS %.3g", label, steps[n], eu[n]);
    if (n > 0) std::printf(" (order %.2f)", std::log2(eu[n - 1] / eu[n]));
    std::printf(", worst dU/d* relative RMS %.3g", ed[n]);
    if (n > 0) std::printf(" (order %.2f)", std::log2(ed[n - 1] / ed[n]));
    std::printf("\n");
  }
  for (size_t n = 1; n < steps.size(); ++n) {
    EXPECT_TRUE(eu[n] < eu[n - 1]) << label << " U at step " << steps[n];
    EXPECT_TRUE(ed[n] < ed[n - 1]) << label << " derivatives at step " << steps[n];
  }
  // Observed over the whole range: U about second order, derivatives at least first.
  EXPECT_TRUE(std::log2(eu.front() / eu.back()) / 4 > 1.5) << label;
  EXPECT_TRUE(std::log2(ed.front() / ed.back()) / 4 > 0.7) << label;
  EXPECT_TRUE(eu.back() < 1e-3) << label;
}

TEST(FixedStepSampler, ConvergesToTheExactTrilinearIntegral) {
  std::mt19937_64 rng(11);
  const Volume blob = blob_volume({28, 26, 30}, Vec(1.2, 1.0, 1.4), random_rotation(rng));
  const Imager im = ap_imager(blob.center_ct_mm(), 24, 60.0, 300.0, 500.0);
  std::printf("fixed-step sampler vs exact trilinear (smooth blob):\n");
  check_sampler_convergence(blob, im, euler_pose({1.5, -2, 1, 7, -11, 5}, blob.center_ct_mm()), "blob");
  const Volume rough =
      random_volume({20, 20, 20}, Vec(1, 1, 1), Vec(-10, -10, -10), random_rotation(rng), rng);
  std::printf("fixed-step sampler vs exact trilinear (random voxels):\n");
  check_sampler_convergence(rough, ap_imager(rough.center_ct_mm(), 24, 40.0, 300.0, 500.0),
                            quaternion_pose({0.5, 1, -1, 0.9, 0.1, 0.3, -0.2}, rough.center_ct_mm()),
                            "random");
}

// The sampler is the midpoint rule on the same field: on a ray along i through a region
// where F is linear along the ray (constant volume away from the faces), it is exact.
TEST(FixedStepSampler, MidpointRuleOnTheSameField) {
  test::FpTrap trap;
  Volume v = empty_volume({10, 4, 4}, Vec(1, 1, 1), Vec(0, 0, 0), Eigen::Matrix3d::Identity());
  for (int64_t k = 0; k < 4; ++k)
    for (int64_t j = 0; j < 4; ++j)
      for (int64_t i = 0; i < 10; ++i) v.data[static_cast<size_t>(v.index(i, j, k))] = 0.01f * (1 + i % 3);
  const TrilinearIntegrator tri(v);
  // Step 1 voxel from the entry x = -1: sample centres at x = -0.5, 0.5, ...; the
  // midpoint rule is exact for F piecewise linear with kinks on step boundaries.
  const FixedStepSampler sampler(v, 1.0);
  const Vec a(-3, 1.4, 2.2), b(14, 1.4, 2.2);
  const TrilinearRay r = sampler.integrate(Pose{}, a, b);
  EXPECT_NEAR(r.U, tri.integrate(Pose{}, a, b).U, 1e-15);
  EXPECT_EQ(r.steps, 11);
  // Step 0.3: 11 / 0.3 = 36.67 -> 37 samples, the last partial.
  const FixedStepSampler fine(v, 0.3);
  EXPECT_EQ(fine.integrate(Pose{}, a, b).steps, 37);
}

// ---------------------------------------------------------------------------------
// (h) Timings (printed, not asserted)
// ---------------------------------------------------------------------------------

double best_seconds(const Renderer& r, const Imager& im, const Pose& pose, bool derivatives, int repeat = 3) {
  RenderRequest req;
  req.derivatives = derivatives;
  double best = 1e300;
  for (int n = 0; n < repeat; ++n) {
    const auto t0 = std::chrono::steady_clock::now();
    const Image img = r.render(im, pose, req);
    best = std::min(best, std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
  }
  return best;
}

TEST(TrilinearTiming, Pelvis256Ap) {
  DRRLAB_REQUIRE_DATA(path, "abdomen_pelvis_ct_3mm.nii.gz");
  Volume mu = read_volume(path);
  apply_attenuation(mu, AttenuationModel::HU, 0.02);
  const Vec iso = mu.center_ct_mm();
  const Imager im = ap_imager(iso, 256, 409.6);
  const ExactCaster exact(mu);
  const TrilinearIntegrator tri(mu);
  const FixedStepSampler sampler(mu, 0.5);
  const Pose euler = euler_pose({1, -2, 0.5, 2, -3, 1.5}, iso);
  const Pose quat = quaternion_pose({1, -2, 0.5, 0.99, 0.02, -0.03, 0.015}, iso);
  const double t_exact = best_seconds(exact, im, euler, false);
  const double t_tri = best_seconds(tri, im, euler, false);
  const double t_e = best_seconds(tri, im, euler, true);
  const double t_q = best_seconds(tri, im, quat, true);
  const double t_s = best_seconds(sampler, im, euler, false);
  const double t_sd = best_seconds(sampler, im, euler, true);
  std::printf("pelvis 256x256 AP (best of 3, %d threads):\n", tbb::info::default_concurrency());
  std::printf("  exact U                 %.4f s\n", t_exact);
  std::printf("  trilinear U             %.4f s (%.2fx exact)\n", t_tri, t_tri / t_exact);
  std::printf("  trilinear U + 6 (euler) %.4f s (%.2fx trilinear U)\n", t_e, t_e / t_tri);
  std::printf("  trilinear U + 7 (quat)  %.4f s (%.2fx trilinear U)\n", t_q, t_q / t_tri);
  std::printf("  sampled 0.5 U           %.4f s, U + 6 %.4f s\n", t_s, t_sd);
}

}  // namespace
}  // namespace drrlab

// ---------------------------------------------------------------------------------
// (i) Derivative images of a voxelised ellipsoid phantom against the closed form
// ---------------------------------------------------------------------------------

#include "reference/analytic.h"
#include "core/phantom.h"

namespace drrlab {
namespace {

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
//       differences over +-Delta (3 mm, 3 deg, 0.025 per quaternion vector component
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
  const Imager im = ap_imager(Vec::Zero(), 48, 216.0, 1000.0, 1500.0);
  const Vec rc(5.0, -3.0, 4.0);
  const std::vector<std::pair<Pose, std::string>> poses{
      {euler_pose({2.0, -3.0, 1.5, 3.0, -4.0, 2.5}, rc), "euler"},
      {quaternion_pose({-1.5, 2.0, 3.0, 0.99, 0.03, -0.025, 0.035}, rc), "quaternion"}};

  RenderRequest req;
  req.derivatives = true;
  RenderRequest req_u;  // U only
  struct Case {
    std::string label;
    Pose pose;
    std::vector<std::string> names;
    std::vector<double> delta;  // finite-difference half step per parameter
    std::vector<char> mask;
    Image ref;                               // analytic U and derivative images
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
    for (size_t k = 0; k < c.names.size(); ++k) {
      Pose plus = pose, minus = pose;
      plus.values[k] += c.delta[k];
      minus.values[k] -= c.delta[k];
      const auto up = analytic.render(im, plus, req_u).channel("U");
      const auto um = analytic.render(im, minus, req_u).channel("U");
      std::vector<double> fd(up.size());
      for (size_t n = 0; n < fd.size(); ++n) fd[n] = (up[n] - um[n]) / (2 * c.delta[k]);
      c.ref_fd.push_back(std::move(fd));
    }
    cases.push_back(std::move(c));
  }

  struct Stats {
    double rel_rms = 0, scale = 0, corr = 0;
  };
  auto compare = [](const std::vector<double>& a, const std::vector<double>& ref, const std::vector<char>& mask) {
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
        Pose plus = c.pose, minus = c.pose;
        plus.values[k] += c.delta[k];
        minus.values[k] -= c.delta[k];
        const auto up = tri.render(im, plus, req_u).channel("U");
        const auto um = tri.render(im, minus, req_u).channel("U");
        std::vector<double> fd(up.size());
        for (size_t p = 0; p < fd.size(); ++p) fd[p] = (up[p] - um[p]) / (2 * c.delta[k]);
        fd_err[ci][k].push_back(compare(fd, c.ref_fd[k], c.mask).rel_rms);
      }
    }
    std::printf("voxels %.2f mm (%lld^3): voxelised + prepared %.2f s, rendered %.2f s\n", h,
                static_cast<long long>(n), std::chrono::duration<double>(t1 - t0).count(),
                std::chrono::duration<double>(std::chrono::steady_clock::now() - t1).count());
  }

  std::printf("trilinear (voxelised) vs analytic on the mask: relative RMS of the images, its order\n"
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
    EXPECT_TRUE(u.back().rel_rms < u.front().rel_rms) << c.label << " U: " << u.front().rel_rms << " -> "
                                                      << u.back().rel_rms;
    EXPECT_TRUE(u.back().rel_rms <= 1e-3) << c.label << " U at 0.75 mm: " << u.back().rel_rms;
    for (size_t k = 0; k < c.names.size(); ++k) {
      const std::string name = "dU/d" + c.names[k];
      const Stats& s = st[ci][k + 1].back();
      EXPECT_TRUE(std::abs(s.scale - 1.0) <= 0.1) << c.label << " " << name << " scale " << s.scale;
      EXPECT_TRUE(s.corr >= 0.6) << c.label << " " << name << " correlation " << s.corr;
      const double plateau = k < 3 ? 0.15 : 0.9;
      EXPECT_TRUE(s.rel_rms <= plateau) << c.label << " " << name << " relative RMS " << s.rel_rms;
      const auto& f = fd_err[ci][k];
      EXPECT_TRUE(f.back() < f.front()) << c.label << " " << name << " fd: " << f.front() << " -> " << f.back();
      EXPECT_TRUE(f.back() <= 0.08) << c.label << " " << name << " fd at 0.75 mm: " << f.back();
    }
  }
}

}  // namespace
}  // namespace drrlab
