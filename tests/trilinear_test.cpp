// Tests of the smooth references (reference/trilinear.h): the exact trilinear line
// integral against an independent long-double quadrature and closed forms, its analytic
// pose derivatives against Richardson-extrapolated finite differences (random smooth
// volumes and both real CTs), the stiff cases of ../shared/stiff-cases.md ("Smooth
// (trilinear) integrator", "Transgraph and poses"), thread-count determinism, and the
// convergence of the fixed-step sampler. Timings are measured by `drrlab bench smooth`, not here.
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

#include "core/error.h"
#include "core/gradient_check.h"
#include "core/scene.h"
#include "core/volume.h"
#include "pipeline/pipeline.h"
#include "reference/exact_caster.h"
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

// From tests/test_util.h: poses from their values and rotation centre, random rotations.
using test::euler_pose;
using test::quaternion_pose;
using test::random_rotation;

using test::ap_imager_of_width;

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

// Central differences with Richardson extrapolation, (4 D(h/2) - D(h)) / 3 (error O(h^4)
// where U is smooth; core/gradient_check.h), against the analytic channels, relative to the
// numeric derivative: rel_rms = RMS(analytic - FD) / RMS(FD), rel_max = max|analytic - FD| / max|FD|.
GradientCheckReport check_derivatives(const Renderer& r, const Imager& im, const Pose& pose,
                                      const std::vector<double>& h, const char* label) {
  GradientCheckOptions options;
  options.label = label;
  return test::check_pose_derivatives(r, im, pose, h, options);
}

// Steps 1e-4 mm and 1e-4 deg, `quaternion_h` per quaternion component.
std::vector<double> steps(const Pose& pose, double quaternion_h = 1e-5) {
  return test::pose_steps(pose, 1e-4, 1e-4, quaternion_h);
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
    const Imager im = ap_imager_of_width(iso, 24, 60.0, 300.0, 500.0);
    const Vec center = iso + Vec(u(rng), u(rng), u(rng)) * 8;
    const Pose euler =
        euler_pose({u(rng) * 3, u(rng) * 3, u(rng) * 3, u(rng) * 20, u(rng) * 20, u(rng) * 20}, center);
    const Pose quat = quaternion_pose(
        {u(rng) * 3, u(rng) * 3, u(rng) * 3, 1.2 + 0.2 * u(rng), 0.3 * u(rng), 0.3 * u(rng), 0.3 * u(rng)},
        center);
    std::printf("smooth blob %d, %dx%d image:\n", trial, im.cols, im.rows);
    for (const auto& [pose, label] : {std::pair{euler, "euler"}, std::pair{quat, "quaternion"}}) {
      const GradientCheckReport report = check_derivatives(tri, im, pose, steps(pose), label);
      for (const GradientCheckRow& c : report.rows)
        EXPECT_TRUE(c.rel_rms <= 1e-6) << label << " " << c.name << " " << c.rel_rms << "\n"
                                       << report.to_string();
      worst = std::max(worst, report.worst().rel_rms);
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
  const Imager im = ap_imager_of_width(iso, 32, 409.6);
  const Pose euler = euler_pose({1, -2, 0.5, 2, -3, 1.5}, iso);
  const Pose quat = quaternion_pose({1, -2, 0.5, 0.99, 0.02, -0.03, 0.015}, iso);
  std::printf("%s, 32x32 AP:\n", file.filename().c_str());
  for (const auto& [pose, label] : {std::pair{euler, "euler"}, std::pair{quat, "quaternion"}}) {
    const GradientCheckReport report = check_derivatives(tri, im, pose, steps(pose, 1e-6), label);
    for (const GradientCheckRow& c : report.rows)
      EXPECT_TRUE(c.rel_rms <= 1e-4) << label << " " << c.name << " " << c.rel_rms << "\n"
                                     << report.to_string();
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
        im_(ap_imager_of_width(iso_, 16, 50.0, 300.0, 500.0)) {}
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
  const Pose lock = euler_pose({0.5, -1, 0.7, 12, 90, -7}, iso_);
  const GradientCheckReport report = check_derivatives(tri_, im_, lock, steps(lock), "ry=90");
  for (const GradientCheckRow& c : report.rows)
    EXPECT_TRUE(c.rel_rms <= 1e-6) << c.name << "\n" << report.to_string();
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
  const GradientCheckReport e = check_derivatives(tri_, im_, euler, steps(euler), "rz~180");
  for (const GradientCheckRow& c : e.rows) EXPECT_TRUE(c.rel_rms <= 1e-6) << c.name << "\n" << e.to_string();
  const GradientCheckReport q = check_derivatives(tri_, im_, quat, steps(quat), "q s~0");
  for (const GradientCheckRow& c : q.rows) EXPECT_TRUE(c.rel_rms <= 1e-6) << c.name << "\n" << q.to_string();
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
  const Imager im = ap_imager_of_width(v.center_ct_mm(), 12, 20.0, 200.0, 300.0);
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
  Imager im = ap_imager_of_width(Vec(0, 0, 0), 97, 120.0, 800.0, 1200.0);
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
  const Imager im = ap_imager_of_width(data.mu->center_ct_mm(), 4, 4.0, 100.0, 200.0);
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
    eu.push_back(test::relative_rms(img.channel("U"), ref.channel("U")));
    double worst = 0;
    for (const auto& n : names)
      worst = std::max(worst, test::relative_rms(img.channel("dU/d" + n), ref.channel("dU/d" + n)));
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
  const Imager im = ap_imager_of_width(blob.center_ct_mm(), 24, 60.0, 300.0, 500.0);
  std::printf("fixed-step sampler vs exact trilinear (smooth blob):\n");
  check_sampler_convergence(blob, im, euler_pose({1.5, -2, 1, 7, -11, 5}, blob.center_ct_mm()), "blob");
  const Volume rough =
      random_volume({20, 20, 20}, Vec(1, 1, 1), Vec(-10, -10, -10), random_rotation(rng), rng);
  std::printf("fixed-step sampler vs exact trilinear (random voxels):\n");
  check_sampler_convergence(rough, ap_imager_of_width(rough.center_ct_mm(), 24, 40.0, 300.0, 500.0),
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

}  // namespace
}  // namespace drrlab
