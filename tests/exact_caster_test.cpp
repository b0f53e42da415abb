// Tests of the exact Amanatides-Woo caster (reference/exact_caster.h) against an
// independent Siddon-style reference, closed-form chords and the stiff cases of
// ../shared/stiff-cases.md ("Exact voxel caster").
#include "reference/exact_caster.h"

#include <gtest/gtest.h>
#include <tbb/global_control.h>

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <random>
#include <string>
#include <vector>

#include "core/error.h"
#include "core/phantom.h"
#include "core/volume.h"
#include "pipeline/pipeline.h"
#include "reference/analytic.h"
#include "reference/oracle/siddon.h"
#include "tests/test_util.h"

namespace drrlab {
namespace {

using Vec = Eigen::Vector3d;

Volume make_volume(std::array<int64_t, 3> dims, Vec spacing, Vec origin, Eigen::Matrix3d direction,
                   std::mt19937_64& rng, bool checkerboard = false) {
  Volume v;
  v.dims = dims;
  v.spacing_mm = spacing;
  v.origin_mm = origin;
  v.direction = direction;
  v.data.resize(static_cast<size_t>(v.voxel_count()));
  std::uniform_real_distribution<float> mu(0.0f, 0.05f);
  for (int64_t k = 0; k < dims[2]; ++k)
    for (int64_t j = 0; j < dims[1]; ++j)
      for (int64_t i = 0; i < dims[0]; ++i)
        v.data[v.index(i, j, k)] = checkerboard ? ((i + j + k) % 2 ? 0.03f : 0.01f) : mu(rng);
  return v;
}

// The integral over one voxel (smallest spacing) at the largest mu of the volume.
double voxel_floor(const Volume& v) {
  return static_cast<double>(*std::max_element(v.data.begin(), v.data.end())) * v.spacing_mm.minCoeff();
}

using test::random_rotation;  // tests/test_util.h

Volume unit_grid(std::array<int64_t, 3> dims, std::mt19937_64& rng) {
  // Voxel faces at integer mm: voxel i covers [i, i+1] mm.
  return make_volume(dims, Vec(1, 1, 1), Vec(0.5, 0.5, 0.5), Eigen::Matrix3d::Identity(), rng);
}

double ray(const ExactCaster& caster, const Vec& a, const Vec& b, double* L = nullptr) {
  const RayIntegral r = caster.integrate(caster.T_grid_w(Pose{}), a, b);
  if (L) *L = r.L_mm;
  return r.U;
}

// Relative error of `got`, floored at `floor_abs` (tests pass the integral over one
// voxel at the largest mu): a chord clipped at a corner or grazing a face can be
// arbitrarily short, and its length is then set by the rounding of the ray's endpoints
// in double (~1e-16 of their coordinates), not by the caster; so 1e-12 is asserted
// relative to max(U, one voxel's integral).
double rel_err(double got, long double want, double floor_abs) {
  return static_cast<double>(std::abs(static_cast<long double>(got) - want) /
                             std::max<long double>(std::abs(want), floor_abs));
}

// ---------------------------------------------------------------------------------

TEST(ExactCaster, MatchesIndependentReferenceOnRandomVolumesAndRays) {
  std::mt19937_64 rng(12345);
  std::uniform_int_distribution<int> dim(1, 24);
  std::uniform_real_distribution<double> sp(0.2, 4.0), u(-1, 1);
  double worst = 0;
  int hits = 0;
  for (int trial = 0; trial < 60; ++trial) {
    const Volume v = make_volume({dim(rng), dim(rng), dim(rng)}, Vec(sp(rng), sp(rng), sp(rng)),
                                 Vec(u(rng) * 50, u(rng) * 50, u(rng) * 50), random_rotation(rng), rng);
    ExactCaster caster(v);
    Pose pose;
    pose.values = {u(rng) * 10, u(rng) * 10, u(rng) * 10, u(rng) * 30, u(rng) * 30, u(rng) * 30};
    pose.center_w_mm = Vec(u(rng) * 20, u(rng) * 20, u(rng) * 20);
    const auto T = caster.T_grid_w(pose);
    const Eigen::Isometry3d T_w_ct = pose.T_ct_w().inverse();
    const Vec c = v.center_ct_mm();
    const double r = v.extent_mm().norm();
    for (int n = 0; n < 200; ++n) {
      // Rays drawn around the volume in the CT frame, then placed in the world.
      const Vec a = T_w_ct * (c + Vec(u(rng), u(rng), u(rng)).normalized() * r * (1 + std::abs(u(rng)) * 3));
      const Vec b = T_w_ct * (c + Vec(u(rng), u(rng), u(rng)) * r * 0.3);
      const RayIntegral got = caster.integrate(T, a, b);
      long double L_ref;
      const long double want = siddon_reference(v, a, b, pose.T_ct_w(), nullptr, &L_ref);
      const double e = rel_err(got.U, want, voxel_floor(v));
      EXPECT_TRUE(e <= 1e-12) << "trial " << trial << " ray " << n << ": " << got.U << " vs " << (double)want;
      EXPECT_TRUE(std::abs(got.L_mm - (double)L_ref) <= 1e-11 * r) << got.L_mm << " vs " << (double)L_ref;
      worst = std::max(worst, e);
      hits += want > 0;
    }
  }
  EXPECT_GT(hits, 5000);  // about half of the random rays reach the volume
  std::printf("worst relative error vs independent long-double reference: %.3g over %d hits\n", worst, hits);
}

// Stiff case: axis-parallel rays inside a slab, in an interior face, on an edge, in
// each bounding face and just outside; the half-open convention of exact_caster.h.
TEST(ExactCasterStiff, AxisParallelRaysAndHalfOpenConvention) {
  test::FpTrap trap;
  std::mt19937_64 rng(7);
  const Volume v = unit_grid({4, 5, 6}, rng);
  ExactCaster caster(v);
  auto row_x = [&](int64_t j, int64_t k) {
    double s = 0;
    for (int64_t i = 0; i < 4; ++i) s += v.at(i, j, k);
    return s;  // 1 mm per voxel
  };
  auto along_x = [&](double y, double z) { return ray(caster, Vec(-10, y, z), Vec(20, y, z)); };
  EXPECT_NEAR(along_x(1.5, 2.5), row_x(1, 2), 1e-15);
  // Interior face y = 2 belongs to row j = 2 (the + side), the limit from +1e-9 mm.
  EXPECT_NEAR(along_x(2.0, 2.5), row_x(2, 2), 1e-15);
  EXPECT_NEAR(along_x(2.0, 2.5), along_x(2.0 + 1e-9, 2.5), 1e-15);
  EXPECT_NE(along_x(2.0, 2.5), along_x(2.0 - 1e-9, 2.5));
  // Edge y = 2, z = 3: voxel row (2, 3), the (+, +) limit.
  EXPECT_NEAR(along_x(2.0, 3.0), row_x(2, 3), 1e-15);
  EXPECT_NEAR(along_x(2.0, 3.0), along_x(2.0 + 1e-9, 3.0 + 1e-9), 1e-15);
  // Lower bounding faces integrate the first layer, upper ones miss exactly.
  EXPECT_NEAR(along_x(0.0, 2.5), row_x(0, 2), 1e-15);
  EXPECT_NEAR(along_x(1.5, 0.0), row_x(1, 0), 1e-15);
  EXPECT_EQ(along_x(5.0, 2.5), 0.0);
  EXPECT_EQ(along_x(1.5, 6.0), 0.0);
  // Just outside: exactly 0.
  EXPECT_EQ(along_x(-1e-9, 2.5), 0.0);
  EXPECT_EQ(along_x(5.0 + 1e-9, 2.5), 0.0);
  EXPECT_EQ(along_x(1.5, -1e-9), 0.0);
  // The same along y and z (two direction components exactly 0).
  double col = 0;
  for (int64_t j = 0; j < 5; ++j) col += v.at(3, j, 1);
  EXPECT_NEAR(ray(caster, Vec(3.0, -3, 1.0), Vec(3.0, 9, 1.0)), col, 1e-15);
  double pillar = 0;
  for (int64_t k = 0; k < 6; ++k) pillar += v.at(1, 4, k);
  EXPECT_NEAR(ray(caster, Vec(1.25, 4.0, -7), Vec(1.25, 4.0, 17)), pillar, 1e-15);
  EXPECT_EQ(ray(caster, Vec(4.0, 2.5, -7), Vec(4.0, 2.5, 17)), 0.0);  // upper x face
}

// Stiff case: lattice ties. Body and face diagonals through voxel corners on 1 mm grids.
TEST(ExactCasterStiff, DiagonalsThroughVoxelCorners) {
  test::FpTrap trap;
  std::mt19937_64 rng(8);
  const Volume v = unit_grid({5, 5, 5}, rng);
  ExactCaster caster(v);
  double diag = 0, face = 0, anti = 0;
  for (int64_t k = 0; k < 5; ++k) {
    diag += v.at(k, k, k);
    face += v.at(k, k, 2);
    anti += v.at(k, 4 - k, k);
  }
  EXPECT_NEAR(ray(caster, Vec(-1, -1, -1), Vec(6, 6, 6)), std::sqrt(3.0) * diag, 1e-14);
  EXPECT_NEAR(ray(caster, Vec(-2, -2, 2.5), Vec(7, 7, 2.5)), std::sqrt(2.0) * face, 1e-14);
  EXPECT_NEAR(ray(caster, Vec(-1, 6, -1), Vec(6, -1, 6)), std::sqrt(3.0) * anti, 1e-14);
  // Reversed direction gives the same integral.
  EXPECT_NEAR(ray(caster, Vec(6, 6, 6), Vec(-1, -1, -1)), std::sqrt(3.0) * diag, 1e-14);
  // A face diagonal lying in the interior plane z = 2 integrates layer k = 2.
  EXPECT_NEAR(ray(caster, Vec(-2, -2, 2.0), Vec(7, 7, 2.0)), std::sqrt(2.0) * face, 1e-14);
}

// Stiff case: entry and exit. Constant 1- and 10-voxel volumes integrate to exactly 1 and
// 10 voxel lengths (the off-by-half-a-voxel bug), at any spacing.
TEST(ExactCasterStiff, ConstantVolumesIntegrateToWholeVoxelLengths) {
  test::FpTrap trap;
  for (double spacing : {1.0, 0.7, 0.01, 50.0}) {
    for (int64_t n : {1, 10}) {
      Volume v;
      v.dims = {n, 1, 1};
      v.spacing_mm = Vec(spacing, spacing, spacing);
      v.origin_mm = Vec(3.0, -2.0, 1.0);
      v.data.assign(static_cast<size_t>(n), 1.0f);
      ExactCaster caster(v);
      const double y = -2.0, z = 1.0;
      double L = 0;
      const double U = ray(caster, Vec(-1e3 * spacing, y, z), Vec(1e3 * spacing, y, z), &L);
      EXPECT_NEAR(U, n * spacing, 1e-13 * n * spacing) << "spacing " << spacing << " n " << n;
      EXPECT_NEAR(L, n * spacing, 1e-13 * n * spacing);
      // An oblique ray through the 1-voxel-thick slab (along z: thickness `spacing`).
      const Vec a(3.0 + 0.3 * spacing, y + 0.1 * spacing, z - 5 * spacing);
      const Vec b(3.0 + 0.2 * spacing, y - 0.2 * spacing, z + 5 * spacing);
      const double chord = (b - a).norm() / 10.0;  // the ray spends 1/10 of its parameter in the slab
      EXPECT_NEAR(ray(caster, a, b), chord, 1e-13 * chord);
    }
  }
}

// Stiff case: source or detector inside the volume, detector behind the source.
TEST(ExactCasterStiff, SourceInsideDetectorInsideAndBehind) {
  test::FpTrap trap;
  std::mt19937_64 rng(9);
  const Volume v = unit_grid({8, 8, 8}, rng);
  ExactCaster caster(v);
  const Eigen::Isometry3d I = Eigen::Isometry3d::Identity();
  // Source inside: integrates from the source on.
  const Vec s(4.3, 4.1, 3.7), p(4.6, 30, 4.2);
  EXPECT_TRUE(rel_err(ray(caster, s, p), siddon_reference(v, s, p, I), 1e-300) < 1e-13);
  double from_source = 0;
  for (int64_t j = 4; j < 8; ++j) from_source += v.at(2, j, 3);
  EXPECT_NEAR(ray(caster, Vec(2.5, 4.0, 3.5), Vec(2.5, 40, 3.5)), from_source, 1e-15);
  // Detector inside: integrates up to the pixel.
  double to_pixel = 0;
  for (int64_t j = 0; j < 3; ++j) to_pixel += v.at(2, j, 3);
  to_pixel += 0.5 * v.at(2, 3, 3);
  EXPECT_NEAR(ray(caster, Vec(2.5, -40, 3.5), Vec(2.5, 3.5, 3.5)), to_pixel, 1e-14);
  // Detector behind the source: the segment source -> pixel points away from the volume.
  Imager im;
  im.source_w_mm = Vec(4, -100, 4);
  im.center_w_mm = Vec(4, -300, 4);  // behind the source
  im.cols = im.rows = 8;
  im.u_w = Vec::UnitX();
  im.v_w = Vec::UnitZ();
  const Image img = caster.render(im, Pose{}, RenderRequest{});
  for (double x : img.channel("U")) EXPECT_EQ(x, 0.0);
}

// Stiff case: detector offsets in half-pixel steps that put rays exactly on voxel
// planes; the whole image against the independent reference.
TEST(ExactCasterStiff, HalfPixelDetectorOffsetsOnVoxelPlanes) {
  test::FpTrap trap;
  std::mt19937_64 rng(10);
  const Volume v = unit_grid({6, 6, 6}, rng);
  ExactCaster caster(v);
  for (int shift = 0; shift < 4; ++shift) {
    Imager im;
    im.source_w_mm = Vec(3, -1000, 3);
    // Pixel x = 3 + shift/2 + (c - 4): for even shifts one column (and one row) has
    // x = 3 (z = 3) like the source, so its ray lies exactly in the voxel plane x = 3.
    im.center_w_mm = Vec(3 + 0.5 * shift, 1006, 3 + 0.5 * shift);
    im.u_w = Vec::UnitX();
    im.v_w = Vec::UnitZ();
    im.cols = im.rows = 9;
    im.du_mm = im.dv_mm = 1.0;
    const Image img = caster.render(im, Pose{}, RenderRequest{});
    for (int r = 0; r < im.rows; ++r)
      for (int c = 0; c < im.cols; ++c) {
        const long double want =
            siddon_reference(v, im.source_w_mm, im.pixel_center_w(c, r), Eigen::Isometry3d::Identity());
        EXPECT_TRUE(rel_err(img.channel("U")[static_cast<size_t>(r * im.cols + c)], want, 1e-300) < 1e-12)
            << "shift " << shift << " pixel " << c << "," << r;
      }
  }
  // The central ray of shift 0 lies in the planes x = 3 and z = 3 exactly: voxel column (3, *, 3).
  Imager im;
  im.source_w_mm = Vec(3, -1000, 3);
  im.center_w_mm = Vec(3, 1006, 3);
  im.u_w = Vec::UnitX();
  im.v_w = Vec::UnitZ();
  im.cols = im.rows = 1;
  double col = 0;
  for (int64_t j = 0; j < 6; ++j) col += v.at(3, j, 3);
  EXPECT_NEAR(caster.render(im, Pose{}, RenderRequest{}).channel("U")[0], col, 1e-15);
}

// Stiff case: long rays (10 m) on random and checkerboard volumes (boundary errors do
// not cancel as they would on constant volumes). Double keeps ~1e-12 or better.
TEST(ExactCasterStiff, LongRaysKeepDoublePrecision) {
  test::FpTrap trap;
  std::mt19937_64 rng(11);
  std::uniform_real_distribution<double> u(-1, 1);
  for (bool checker : {false, true}) {
    const Volume v = make_volume({64, 64, 64}, Vec(0.5, 0.5, 0.5), Vec(-16, -16, -16),
                                 Eigen::Matrix3d::Identity(), rng, checker);
    ExactCaster caster(v);
    double worst = 0;
    for (int n = 0; n < 300; ++n) {
      const Vec a = Vec(u(rng), u(rng), u(rng)).normalized() * 10000.0;
      const Vec b = -a * 0.5 + Vec(u(rng), u(rng), u(rng)) * 15;
      const long double want = siddon_reference(v, a, b, Eigen::Isometry3d::Identity());
      if (want == 0) continue;
      worst = std::max(worst, rel_err(ray(caster, a, b), want, 1e-300));
    }
    EXPECT_TRUE(worst < 1e-12) << "checkerboard " << checker << " worst " << worst;
  }
}

// Stiff case: extreme spacings (0.01 mm and 50 mm), oblique directions.
TEST(ExactCasterStiff, ExtremeSpacings) {
  test::FpTrap trap;
  std::mt19937_64 rng(12);
  std::uniform_real_distribution<double> u(-1, 1);
  for (double spacing : {0.01, 50.0}) {
    const Volume v = make_volume({17, 9, 13}, Vec(spacing, spacing * 1.5, spacing), Vec(1, 2, 3) * spacing,
                                 random_rotation(rng), rng);
    ExactCaster caster(v);
    const Vec c = v.center_ct_mm();
    const double r = v.extent_mm().norm();
    for (int n = 0; n < 300; ++n) {
      const Vec a = c + Vec(u(rng), u(rng), u(rng)).normalized() * r * 50;
      const Vec b = c + Vec(u(rng), u(rng), u(rng)) * r * 0.5;
      const long double want = siddon_reference(v, a, b, Eigen::Isometry3d::Identity());
      EXPECT_TRUE(rel_err(ray(caster, a, b), want, voxel_floor(v)) < 1e-12) << "spacing " << spacing;
    }
  }
}

// Stiff case: 1-voxel-thick volumes and rays in / grazing their faces.
TEST(ExactCasterStiff, OneVoxelThickVolumesAndGrazingRays) {
  test::FpTrap trap;
  std::mt19937_64 rng(13);
  std::uniform_real_distribution<double> u(-1, 1);
  const Volume v = unit_grid({20, 20, 1}, rng);  // z in [0, 1]
  ExactCaster caster(v);
  for (int n = 0; n < 300; ++n) {
    const Vec a(u(rng) * 30 + 10, u(rng) * 30 + 10, -5 + u(rng));
    const Vec b(u(rng) * 30 + 10, u(rng) * 30 + 10, 6 + u(rng));
    EXPECT_TRUE(rel_err(ray(caster, a, b), siddon_reference(v, a, b, Eigen::Isometry3d::Identity()),
                        voxel_floor(v)) < 1e-12);
  }
  double layer = 0;
  for (int64_t i = 0; i < 20; ++i) layer += v.at(i, 7, 0);
  EXPECT_NEAR(ray(caster, Vec(-5, 7.5, 0.0), Vec(25, 7.5, 0.0)), layer, 1e-14);  // lower face: inside
  EXPECT_EQ(ray(caster, Vec(-5, 7.5, 1.0), Vec(25, 7.5, 1.0)), 0.0);             // upper face: miss
  // Grazing: slopes of 1e-12 across the slab agree with the reference.
  for (double eps : {1e-12, 1e-9, 1e-6}) {
    const Vec a(-5, 7.5, 0.5 - eps * 15), b(25, 7.5, 0.5 + eps * 15);
    const long double want = siddon_reference(v, a, b, Eigen::Isometry3d::Identity());
    EXPECT_TRUE(rel_err(ray(caster, a, b), want, voxel_floor(v)) < 1e-12) << eps;
    // Crossing the upper face at a grazing angle: where it crosses is ill-conditioned
    // (a rounding of z by ulp(1) moves the crossing by ulp(1) / slope along the ray), so
    // the error is asserted against that bound, 10 x over, and must be finite.
    const Vec g0(-5, 7.5, 1.0 - eps), g1(25, 7.5, 1.0 + eps);
    const double slope = 2 * eps / 30.0;
    const double bound = 10 * voxel_floor(v) * 2.2e-16 / slope;
    const double got = ray(caster, g0, g1);
    const double want_g = static_cast<double>(siddon_reference(v, g0, g1, Eigen::Isometry3d::Identity()));
    EXPECT_TRUE(std::abs(got - want_g) <= bound)
        << eps << ": " << got << " vs " << want_g << " bound " << bound;
  }
}

TEST(ExactCasterStiff, MissesAreExactlyZeroAndNonFiniteRaysAreBounded) {
  test::FpTrap trap;
  std::mt19937_64 rng(14);
  const Volume v = unit_grid({4, 4, 4}, rng);
  ExactCaster caster(v);
  double L = -1;
  EXPECT_EQ(ray(caster, Vec(-10, 10, 2), Vec(10, 10, 2), &L), 0.0);
  EXPECT_EQ(L, 0.0);
  EXPECT_EQ(ray(caster, Vec(-10, -10, -10), Vec(-1, -1, -1)), 0.0);  // stops short of the box
  EXPECT_EQ(ray(caster, Vec(2, 2, 2), Vec(2, 2, 2)), 0.0);           // zero-length segment
  const double nan = std::numeric_limits<double>::quiet_NaN();
  const RayIntegral r = caster.integrate_grid(Vec(nan, 0, 0), Vec(1, 1, 1), 1.0);
  EXPECT_EQ(r.U, 0.0);
  EXPECT_EQ(r.steps, 0);
  // Every traversal stays within nx + ny + nz + 3 steps.
  std::uniform_real_distribution<double> u(-1, 1);
  for (int n = 0; n < 1000; ++n) {
    const RayIntegral x = caster.integrate(caster.T_grid_w(Pose{}), Vec(u(rng), u(rng), u(rng)) * 20,
                                           Vec(u(rng), u(rng), u(rng)) * 20);
    EXPECT_LE(x.steps, 4 + 4 + 4 + 3);
  }
}

// Results are identical bit for bit for any thread count.
TEST(ExactCaster, ThreadCountDeterminism) {
  std::mt19937_64 rng(15);
  const Volume v =
      make_volume({40, 37, 31}, Vec(1.1, 0.9, 1.3), Vec(-20, -15, -18), random_rotation(rng), rng);
  ExactCaster caster(v);
  const Imager im = test::ap_imager(97, 83, 1.3, 800.0, 1200.0);
  const Pose pose = test::euler_pose({1.5, -2, 3, 10, -20, 5});
  RenderRequest req;
  req.want_L = true;
  std::vector<Image> images;
  for (size_t threads : {1, 2, 3, 8}) {
    tbb::global_control gc(tbb::global_control::max_allowed_parallelism, threads);
    images.push_back(caster.render(im, pose, req));
  }
  for (size_t n = 1; n < images.size(); ++n)
    for (size_t c = 0; c < 2; ++c)
      EXPECT_EQ(0, std::memcmp(images[0].channels[c].data(), images[n].channels[c].data(),
                               images[0].channels[c].size() * sizeof(double)));
}

// The packet (AVX-512) path gives the one-ray values bit for bit: random oblique volumes and
// rays, and the stiff rays of the slab traversal (45-degree ties that fall back to the general
// loop, axis-parallel rays, misses, sources and pixels inside the volume, mixed major axes).
TEST(ExactCaster, PacketPathMatchesOneRayPathBitForBit) {
  test::FpTrap trap;
  std::mt19937_64 rng(31);
  std::uniform_real_distribution<double> u(-1, 1);
  int64_t rays = 0, general = 0;
  for (int trial = 0; trial < 12; ++trial) {
    const std::array<int64_t, 3> dims{1 + static_cast<int64_t>(rng() % 17),
                                      1 + static_cast<int64_t>(rng() % 17),
                                      1 + static_cast<int64_t>(rng() % 17)};
    const bool unit = trial % 3 == 0;  // 1 mm axis-aligned grid: lattice ties
    const Volume v =
        unit ? unit_grid({10, 10, 10}, rng)
             : make_volume(dims, Vec(0.5 + std::abs(u(rng)), 0.5 + std::abs(u(rng)), 0.5 + std::abs(u(rng))),
                           Vec(u(rng), u(rng), u(rng)), random_rotation(rng), rng);
    ExactCaster packet(v), scalar(v);  // packets vs one ray of the same caster; vs scalar
    scalar.set_simd(false);
    const Eigen::Affine3d T = packet.T_grid_w(Pose{});
    const Vec c = v.center_ct_mm();  // world = CT at the identity pose
    for (int batch = 0; batch < 100; ++batch) {
      const int count = 1 + static_cast<int>(rng() % ExactCaster::kPacketSize);
      Vec a_w = c + 40.0 * Vec(u(rng), u(rng), u(rng));
      if (batch % 10 == 3) a_w = c;  // source inside the volume
      Vec b_w[ExactCaster::kPacketSize], b_g[ExactCaster::kPacketSize];
      double len[ExactCaster::kPacketSize];
      const Vec dir = Vec(u(rng), u(rng), u(rng)).normalized();
      for (int l = 0; l < count; ++l) {
        switch (batch % 5) {
          case 0:  // neighbouring pixels of a cone beam
            b_w[l] = a_w + 60.0 * dir + 0.3 * l * Vec(1, 0.2, -0.1);
            break;
          case 1:  // 45-degree rays whose x and y crossings are a few ulps apart: ties
            if (l == 0) {
              const double phase = 0.05 + 0.9 * std::abs(u(rng));
              const double ulps = static_cast<double>(static_cast<int>(rng() % 41) - 20);
              a_w = Vec(-3 + phase, -3 + phase + ulps * 0x1p-52, 0.3 + 0.4 * std::abs(u(rng)));
            }
            b_w[l] = a_w + Vec(20, 20, 3 * std::abs(u(rng)));
            break;
          case 2:  // axis-parallel and in-plane rays
            b_w[l] = a_w + Vec(l % 3 == 0 ? 50 : 0, l % 3 == 1 ? 50 : 0, l % 3 == 2 ? 50 : 0) +
                     Vec(0, 0, l > 4 ? 3 : 0);
            break;
          case 3:  // mixed major axes and misses in one packet
            b_w[l] = a_w + 50.0 * Vec(u(rng), u(rng), u(rng));
            break;
          default:  // short segments ending inside the volume
            b_w[l] = c + 2.0 * Vec(u(rng), u(rng), u(rng));
        }
        b_g[l] = T * b_w[l];
        len[l] = (b_w[l] - a_w).norm();
      }
      RayIntegral got[ExactCaster::kPacketSize];
      packet.integrate_grid_packet(T * a_w, b_g, len, count, got);
      for (int l = 0; l < count; ++l) {
        const RayIntegral want = packet.integrate_grid(T * a_w, b_g[l], len[l]);
        ASSERT_EQ(std::memcmp(&got[l].U, &want.U, sizeof(double)), 0)
            << "trial " << trial << " batch " << batch << " lane " << l << ": " << got[l].U << " vs "
            << want.U;
        ASSERT_EQ(std::memcmp(&got[l].L_mm, &want.L_mm, sizeof(double)), 0);
        ASSERT_EQ(got[l].steps, want.steps);
        ASSERT_EQ(got[l].general, want.general);
        general += want.general;
        // The scalar traversal differs only in the order of the sums.
        const RayIntegral other = scalar.integrate_grid(T * a_w, b_g[l], len[l]);
        ASSERT_LE(std::abs(other.U - want.U), 1e-14 * std::max(std::abs(want.U), voxel_floor(v)));
        ASSERT_EQ(other.L_mm, want.L_mm);
        ASSERT_EQ(other.steps, want.steps);
        ++rays;
      }
    }
  }
  if (ExactCaster(unit_grid({1, 1, 1}, rng)).simd()) {
    EXPECT_GT(general, 0) << "no ray exercised the general loop";
  }
  std::printf("[ packet ] %lld rays bit-identical, %lld by the general loop (AVX-512 packets: %s)\n",
              static_cast<long long>(rays), static_cast<long long>(general),
              ExactCaster(unit_grid({1, 1, 1}, rng)).simd() ? "yes" : "no, scalar path on this CPU");
}

// The packet path on the stiff geometries of ExactCasterStiff.*: extreme spacings (0.01 mm,
// 50 mm), 1-voxel-thick volumes, distant sources, detectors behind the source, grazing rays
// along a face: every path bit-identical to the one-ray path, and within 1e-12 of the Siddon reference.
TEST(ExactCaster, PacketPathOnStiffGeometries) {
  test::FpTrap trap;
  std::mt19937_64 rng(33);
  std::uniform_real_distribution<double> u(-1, 1);
  struct Case {
    std::array<int64_t, 3> dims;
    double spacing, source_mm;
  };
  double worst = 0;
  // Sources 3e3 to 1e4 voxels away: the grid coordinates of a source D voxels away carry ~D 1e-16
  // voxel of rounding in double (the representation's limit, not the caster's), which a ray
  // crossing one voxel of a thin volume sees whole.
  for (const Case& k : {Case{{9, 7, 8}, 0.01, 1e2}, Case{{9, 7, 8}, 50.0, 5e5}, Case{{1, 6, 5}, 1.0, 3e3},
                        Case{{6, 1, 1}, 2.0, 6e3}}) {
    const Volume v =
        make_volume(k.dims, Vec(k.spacing, k.spacing, k.spacing), Vec::Zero(), random_rotation(rng), rng);
    ExactCaster caster(v);
    const Eigen::Affine3d T = caster.T_grid_w(Pose{});
    const Vec c = v.center_ct_mm();
    const double size = k.spacing * 10;
    for (int batch = 0; batch < 40; ++batch) {
      const Vec dir = Vec(u(rng), u(rng), u(rng)).normalized();
      const Vec a_w = c - k.source_mm * dir;
      Vec b_g[ExactCaster::kPacketSize], bw[ExactCaster::kPacketSize];
      double len[ExactCaster::kPacketSize];
      for (int l = 0; l < ExactCaster::kPacketSize; ++l) {
        Vec& b_w = bw[l];
        b_w = c + 0.5 * size * Vec(u(rng), u(rng), u(rng)) + 3.0 * size * dir;
        if (batch % 4 == 1) b_w = a_w - (b_w - a_w);  // detector behind the source
        if (batch % 4 == 2) b_w = a_w + 2.0 * k.source_mm * Vec(dir.x(), dir.y(), 0.0);  // grazing / parallel
        b_g[l] = T * b_w;
        len[l] = (b_w - a_w).norm();
      }
      // Every packet path this CPU runs (and the scalar one) against the one-ray path.
      for (ExactCaster::Path path :
           {ExactCaster::Path::avx512, ExactCaster::Path::avx2, ExactCaster::Path::scalar}) {
        if (!ExactCaster::path_supported(path)) continue;
        caster.set_path(path);
        RayIntegral got[ExactCaster::kPacketSize];
        caster.integrate_grid_packet(T * a_w, b_g, len, ExactCaster::kPacketSize, got);
        for (int l = 0; l < ExactCaster::kPacketSize; ++l) {
          const RayIntegral want = caster.integrate_grid(T * a_w, b_g[l], len[l]);
          ASSERT_EQ(std::memcmp(&got[l].U, &want.U, sizeof(double)), 0)
              << ExactCaster::path_name(path) << ", " << k.spacing << " batch " << batch;
          ASSERT_EQ(std::memcmp(&got[l].L_mm, &want.L_mm, sizeof(double)), 0);
          if (path == ExactCaster::Path::scalar)
            worst = std::max(worst,
                             rel_err(got[l].U, siddon_reference(v, a_w, bw[l], Eigen::Isometry3d::Identity()),
                                     voxel_floor(v)));
        }
      }
    }
  }
  EXPECT_LE(worst, 1e-12);
  std::printf("[ packet ] stiff geometries: worst relative error vs Siddon %.2e\n", worst);
}

// render() (packets) equals one integrate_grid per pixel, SIMD on and off.
TEST(ExactCaster, RenderEqualsOneRayPerPixel) {
  std::mt19937_64 rng(32);
  const Volume v =
      make_volume({23, 19, 29}, Vec(1.2, 0.8, 1.0), Vec(-12, -8, -15), random_rotation(rng), rng);
  Imager im = test::ap_imager(45, 37, 1.7, 300.0, 500.0);  // 45: not a multiple of 8
  im.source_w_mm = Vec(5, -300, 2);                        // off the detector's axis
  const Pose pose = test::euler_pose({2.5, -1, 3, 12, -7, 4});
  RenderRequest req;
  req.want_L = true;
  Image reused;  // render_into over a previous image of another pose equals a fresh render
  for (bool simd : {true, false}) {
    ExactCaster caster(v);
    caster.set_simd(simd);
    const Image image = caster.render(im, pose, req);
    caster.render_into(im, Pose{}, req, reused);
    caster.render_into(im, pose, req, reused);
    EXPECT_EQ(reused.channels, image.channels);
    const Eigen::Affine3d T = caster.T_grid_w(pose);
    for (int r = 0; r < im.rows; ++r)
      for (int c = 0; c < im.cols; ++c) {
        const Vec p = im.pixel_center_w(c, r);
        const RayIntegral want =
            caster.integrate_grid(T * im.source_w_mm, T * p, (p - im.source_w_mm).norm());
        const size_t n = static_cast<size_t>(r) * im.cols + c;
        ASSERT_EQ(std::memcmp(&image.find("U")->at(n), &want.U, sizeof(double)), 0) << c << "," << r;
        ASSERT_EQ(std::memcmp(&image.find("L")->at(n), &want.L_mm, sizeof(double)), 0) << c << "," << r;
      }
  }
}

TEST(ExactCaster, DerivativesAreRefusedWithAReason) {
  std::mt19937_64 rng(16);
  const Volume v = unit_grid({2, 2, 2}, rng);
  ExactCaster caster(v);
  Imager im;
  im.cols = im.rows = 2;
  RenderRequest req;
  req.derivatives = true;
  try {
    caster.render(im, Pose{}, req);
    FAIL() << "no error";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("piecewise-constant"), std::string::npos) << e.what();
  }
}

// Voxelised phantom DRRs converge to the analytic ones as the voxels shrink; the
// observed order is printed (about 1 for the RMS over the image: boundary voxels).
TEST(ExactCaster, VoxelisedPhantomConvergesToAnalytic) {
  const EllipsoidPhantom phantom({{Vec(1, -2, 3), Vec(30, 22, 26), Vec(10, 20, 30), 0.02},
                                  {Vec(-5, 4, 0), Vec(8, 12, 6), Vec(0, 0, 45), 0.01}});
  const Imager im = test::ap_imager(64, 64, 1.4);  // source 1 m before the origin, detector 0.5 m behind
  const AnalyticRenderer analytic(phantom);
  const Image truth = analytic.render(im, Pose{}, RenderRequest{});
  std::vector<double> rms;
  for (int64_t n : {16, 32, 64}) {
    const Volume v = voxelize(phantom, {n, n, n}, Vec(-40, -40, -40), Vec(40, 40, 40), 4);
    ExactCaster caster(v);
    const Image img = caster.render(im, Pose{}, RenderRequest{});
    double s = 0;
    for (size_t p = 0; p < truth.channel("U").size(); ++p) {
      const double d = img.channel("U")[p] - truth.channel("U")[p];
      s += d * d;
    }
    rms.push_back(std::sqrt(s / static_cast<double>(truth.channel("U").size())));
  }
  for (size_t n = 1; n < rms.size(); ++n) {
    const double order = std::log2(rms[n - 1] / rms[n]);
    std::printf("voxel %g mm -> %g mm: RMS %.4g -> %.4g, observed order %.2f\n", 80.0 / (8 << n),
                80.0 / (16 << n), rms[n - 1], rms[n], order);
    EXPECT_TRUE(order > 0.7) << order;
  }
  EXPECT_TRUE(rms.back() < 0.02);  // ~1.6% of the central line integral (1.2) at 1.25 mm voxels
}

}  // namespace
}  // namespace drrlab

namespace drrlab {
namespace {

// The figure of the first issue: on the real CTs, the exact caster (float32 mu storage,
// double accumulation) agrees with an independent long-double Siddon over double mu
// computed from the raw HU to <= 1e-6 relative (float32 storage is the only loss).
void check_real_ct(const std::filesystem::path& file) {
  Volume hu = read_volume(file);
  std::vector<double> mu_double(hu.data.size());
  for (size_t n = 0; n < hu.data.size(); ++n)
    mu_double[n] = std::max(0.0, 0.02 * (1.0 + hu.data[n] / 1000.0));
  Volume mu = hu;
  apply_attenuation(mu, AttenuationModel::HU, 0.02);
  ExactCaster caster(mu);
  const Vec iso = mu.center_ct_mm();
  // AP: source 1000 mm before the isocentre, detector 500 mm behind it, 409.6 mm wide.
  const Imager im = test::ap_imager(48, 48, 409.6 / 48, 1000.0, 1500.0, iso);
  const Pose pose = test::euler_pose({0, 0, 0, 0, 0, 0});
  const Image img = caster.render(im, pose, RenderRequest{});
  const Eigen::Isometry3d I = Eigen::Isometry3d::Identity();
  double worst = 0, peak = 0;
  int compared = 0;
  for (int r = 0; r < im.rows; ++r)
    for (int c = 0; c < im.cols; ++c) {
      const long double want = siddon_reference(mu, im.source_w_mm, im.pixel_center_w(c, r), I, &mu_double);
      peak = std::max(peak, static_cast<double>(want));
      if (want <= 0) continue;
      worst = std::max(worst, rel_err(img.channel("U")[static_cast<size_t>(r * im.cols + c)], want, 1e-300));
      ++compared;
    }
  std::printf("%s: max relative error of U vs float64 Siddon over %d rays: %.3g (peak U %.3f)\n",
              file.filename().c_str(), compared, worst, peak);
  EXPECT_TRUE(worst <= 1e-6) << worst;
  EXPECT_GT(compared, 1000);
  EXPECT_TRUE(peak > 2.0) << "rays must cross the body";
}

TEST(ExactCasterRealCt, PelvisMatchesFloat64SiddonTo1e6) {
  DRRLAB_REQUIRE_DATA(path, "abdomen_pelvis_ct_3mm.nii.gz");
  check_real_ct(path);
}

TEST(ExactCasterRealCt, ChestMatchesFloat64SiddonTo1e6) {
  DRRLAB_REQUIRE_DATA(path, "chest_ct_1p5mm.nii.gz");
  check_real_ct(path);
}

// ---------------------------------------------------------------------------------
// Code paths and exact empty-space skipping: every path this CPU runs (avx512, avx2, scalar),
// with skipping on and off, gives the bits of the one-ray scalar path without skipping: U, L,
// steps and the general-loop flag, ray by ray and pixel by pixel. Stiff cases: rays in brick
// faces and through brick corners, axis-parallel rays in air, 45-degree rays (no skipping margin:
// the general loop), sources and pixels inside air, rays wholly in air (U = +0), NaN voxels.
// ---------------------------------------------------------------------------------

std::vector<ExactCaster::Path> supported_paths() {
  std::vector<ExactCaster::Path> paths;
  for (ExactCaster::Path p : {ExactCaster::Path::scalar, ExactCaster::Path::avx2, ExactCaster::Path::avx512})
    if (ExactCaster::path_supported(p)) paths.push_back(p);
  return paths;
}

// A volume with air: mu = 0 outside an off-centre ellipsoid (the body), random mu inside it, with
// zero pockets (gas) and scattered zero voxels.
Volume air_volume(std::array<int64_t, 3> dims, Vec spacing, Eigen::Matrix3d direction, std::mt19937_64& rng) {
  Volume v = make_volume(dims, spacing, Vec(-3, 2, -1), direction, rng);
  std::uniform_real_distribution<double> u(0, 1);
  const Vec c(0.45 * dims[0], 0.55 * dims[1], 0.5 * dims[2]),
      r(0.3 * dims[0], 0.28 * dims[1], 0.35 * dims[2]);
  for (int64_t k = 0; k < dims[2]; ++k)
    for (int64_t j = 0; j < dims[1]; ++j)
      for (int64_t i = 0; i < dims[0]; ++i) {
        const Vec q((i + 0.5 - c[0]) / r[0], (j + 0.5 - c[1]) / r[1], (k + 0.5 - c[2]) / r[2]);
        const Vec gas(q[0] - 0.3, q[1] + 0.2, q[2]);
        if (q.squaredNorm() > 1.0 || gas.squaredNorm() < 0.06 || u(rng) < 0.02)
          v.data[v.index(i, j, k)] = 0.0f;
      }
  return v;
}

struct PathConfig {
  ExactCaster::Path path;
  bool skip;
};

std::vector<PathConfig> path_configs() {
  std::vector<PathConfig> configs;
  for (ExactCaster::Path p : supported_paths())
    for (bool skip : {false, true}) configs.push_back({p, skip});
  return configs;
}

std::string config_name(const PathConfig& c) {
  return std::string(ExactCaster::path_name(c.path)) + (c.skip ? " + skipping" : "");
}

void expect_same_ray(const RayIntegral& got, const RayIntegral& want, const std::string& what) {
  ASSERT_EQ(std::memcmp(&got.U, &want.U, sizeof(double)), 0) << what << ": " << got.U << " vs " << want.U;
  ASSERT_EQ(std::memcmp(&got.L_mm, &want.L_mm, sizeof(double)), 0) << what;
  ASSERT_EQ(got.steps, want.steps) << what;
  ASSERT_EQ(got.general, want.general) << what;
}

TEST(ExactCasterPaths, EveryPathAndSkippingGiveTheOneRayBits) {
  test::FpTrap trap;
  std::mt19937_64 rng(41);
  std::uniform_real_distribution<double> u(-1, 1);
  int64_t rays = 0, in_air = 0, general = 0;
  double empty_share = 1;
  for (int trial = 0; trial < 6; ++trial) {
    const bool unit = trial % 2 == 0;  // 1 mm axis-aligned grid: brick faces at integer coordinates
    const std::array<int64_t, 3> dims{40 + static_cast<int64_t>(rng() % 17),
                                      36 + static_cast<int64_t>(rng() % 17),
                                      44 + static_cast<int64_t>(rng() % 17)};
    const Volume v = air_volume(dims, unit ? Vec(1, 1, 1) : Vec(0.7, 1.3, 0.9),
                                unit ? Eigen::Matrix3d::Identity() : random_rotation(rng), rng);
    ExactCaster ref(v);
    ref.set_path(ExactCaster::Path::scalar);
    ref.set_skip_empty(false);
    empty_share = std::min(empty_share, ref.empty_brick_fraction());
    std::vector<ExactCaster> casters;
    casters.reserve(8);
    const std::vector<PathConfig> configs = path_configs();
    for (const PathConfig& c : configs) {
      casters.emplace_back(v);
      casters.back().set_path(c.path);
      casters.back().set_skip_empty(c.skip);
    }
    const Vec n(static_cast<double>(dims[0]), static_cast<double>(dims[1]), static_cast<double>(dims[2]));
    for (int batch = 0; batch < 120; ++batch) {
      // Grid-frame segments (voxel i covers [i, i + 1) along each axis).
      const int count = 1 + static_cast<int>(rng() % ExactCaster::kPacketSize);
      Vec a = n.cwiseProduct(Vec(0.5, 0.5, 0.5)) + 60.0 * Vec(u(rng), u(rng), u(rng));
      Vec b[ExactCaster::kPacketSize];
      double len[ExactCaster::kPacketSize];
      const Vec dir = Vec(u(rng), u(rng), u(rng)).normalized();
      for (int l = 0; l < count; ++l) {
        switch (batch % 8) {
          case 0:  // neighbouring pixels of a cone beam
            b[l] = a + 120.0 * dir + 0.4 * l * Vec(1, 0.3, -0.2);
            break;
          case 1:  // in a brick face (x = 8 or 16), oblique in y and z
            if (l == 0) a = Vec(8.0 * (1 + rng() % 2), -5.0 + u(rng), -7.0 + u(rng));
            b[l] = Vec(a.x(), n.y() + 5 + l, n.z() + 3 * u(rng));
            break;
          case 2:  // 45-degree rays whose x and y crossings are a few ulps apart (no margin: ties, the
                   // general loop), and rays through brick corners
            if (l == 0) {
              const double phase = 0.05 + 0.9 * std::abs(u(rng)),
                           ulps = static_cast<double>(int(rng() % 41) - 20);
              a = Vec(-8 + phase, -8 + phase + ulps * 0x1p-49, 0.3 + 0.4 * std::abs(u(rng)));
            }
            b[l] = l % 2 ? Vec(64, 64, 64 + l) : a + Vec(70, 70, 35.0 + 0.5 * l);
            break;
          case 3:  // axis-parallel through air and body
            b[l] = a + Vec(l % 3 == 0 ? 90 : 0, l % 3 == 1 ? 90 : 0, l % 3 == 2 ? 90 : 0);
            if (l == 0) a = Vec(1.5 + (rng() % 30), 2.0 + (rng() % 30), -20);
            break;
          case 4:  // source inside the air of the volume box, pixels around it
            if (l == 0) a = Vec(1.0 + u(rng), 1.0 + std::abs(u(rng)), 2.0);
            b[l] = a + 80.0 * Vec(u(rng), u(rng), u(rng));
            break;
          case 5:  // short segments ending in air or in the body
            b[l] = n.cwiseProduct(Vec(0.5 + 0.45 * u(rng), 0.5 + 0.45 * u(rng), 0.5 + 0.45 * u(rng)));
            break;
          case 6:  // wholly in air: a corner of the box
            if (l == 0) a = Vec(-3, 0.5, 0.5);
            b[l] = Vec(6.0 + l * 0.5, 0.5 + 0.3 * l, 3.0);
            break;
          default:  // mixed major axes and misses in one packet
            b[l] = a + 90.0 * Vec(u(rng), u(rng), u(rng));
        }
        len[l] = (b[l] - a).norm() * 0.9;
      }
      for (size_t k = 0; k < casters.size(); ++k) {
        RayIntegral got[ExactCaster::kPacketSize];
        casters[k].integrate_grid_packet(a, b, len, count, got);
        for (int l = 0; l < count; ++l) {
          const RayIntegral want = ref.integrate_grid(a, b[l], len[l]);
          const std::string what = config_name(configs[k]) + ", trial " + std::to_string(trial) + " batch " +
                                   std::to_string(batch) + " lane " + std::to_string(l);
          expect_same_ray(got[l], want, what + " (packet)");
          expect_same_ray(casters[k].integrate_grid(a, b[l], len[l]), want, what + " (one ray)");
          if (k == 0) {
            ++rays;
            in_air += want.L_mm > 0 && want.U == 0.0;
            general += want.general;
          }
        }
      }
    }
  }
  EXPECT_GT(empty_share, 0.2) << "the volumes must have empty bricks";
  EXPECT_GT(in_air, 20) << "rays wholly in air";
  EXPECT_GT(general, 0) << "no ray took the general loop";
  std::printf(
      "[ paths ] %zu configurations x %lld rays bit-identical (%lld wholly in air, %lld general loop)\n",
      path_configs().size(), static_cast<long long>(rays), static_cast<long long>(in_air),
      static_cast<long long>(general));
}

// Whole images at oblique poses, at a size users run (512 x 384 on a 128 x 112 x 120 volume with air):
// every configuration renders the reference's bits, and skipping leaves out most of the air.
TEST(ExactCasterPaths, EveryPathRendersTheSameImage) {
  std::mt19937_64 rng(42);
  const Volume v = air_volume({128, 112, 120}, Vec(1.1, 0.9, 1.0), random_rotation(rng), rng);
  Imager im = test::ap_imager(512, 384, 0.6, 400.0, 600.0);
  im.source_w_mm = Vec(7, -400, -3);
  RenderRequest req;
  req.want_L = true;
  ExactCaster ref(v);
  ref.set_path(ExactCaster::Path::scalar);
  ref.set_skip_empty(false);
  EXPECT_GT(ref.empty_brick_fraction(), 0.3);
  for (const Pose& pose :
       {test::euler_pose({3, -2, 5, 20, -10, 30}), test::euler_pose({0, 0, 0, 90, 0, 0})}) {
    const Image want = ref.render(im, pose, req);
    for (const PathConfig& c : path_configs()) {
      ExactCaster caster(v);
      caster.set_path(c.path);
      caster.set_skip_empty(c.skip);
      RenderStats stats;
      const Image got = caster.render(im, pose, req, &stats);
      ASSERT_EQ(got.names, want.names);
      for (size_t ch = 0; ch < want.channels.size(); ++ch)
        ASSERT_EQ(std::memcmp(got.channels[ch].data(), want.channels[ch].data(),
                              want.channels[ch].size() * sizeof(double)),
                  0)
            << config_name(c) << ", channel " << want.names[ch];
    }
  }
}

TEST(ExactCasterPaths, AllZeroVolumeGivesPositiveZeroAndNanVoxelsStayNan) {
  std::mt19937_64 rng(43);
  Volume v = make_volume({30, 26, 34}, Vec(1, 1, 1), Vec::Zero(), Eigen::Matrix3d::Identity(), rng);
  std::fill(v.data.begin(), v.data.end(), 0.0f);
  for (const PathConfig& c : path_configs()) {
    ExactCaster caster(v);
    caster.set_path(c.path);
    caster.set_skip_empty(c.skip);
    EXPECT_EQ(caster.empty_brick_fraction(), 1.0);
    const Vec a(-20, 13, 17);
    const Vec b[2] = {Vec(50, 14, 18), Vec(50, 30, -5)};
    const double len[2] = {70, 70};
    RayIntegral out[2];
    caster.integrate_grid_packet(a, b, len, 2, out);
    for (const RayIntegral& r : out) {
      EXPECT_EQ(r.U, 0.0) << config_name(c);
      EXPECT_FALSE(std::signbit(r.U)) << config_name(c);
      EXPECT_GT(r.L_mm, 0.0);
    }
  }
  // A NaN voxel (a corrupt volume): its brick is not empty, so every configuration carries it.
  v.data[v.index(15, 13, 17)] = std::numeric_limits<float>::quiet_NaN();
  for (const PathConfig& c : path_configs()) {
    ExactCaster caster(v);
    caster.set_path(c.path);
    caster.set_skip_empty(c.skip);
    EXPECT_TRUE(std::isnan(caster.integrate_grid(Vec(-20, 13.5, 17.5), Vec(50, 13.5, 17.5), 70).U))
        << config_name(c);
    EXPECT_EQ(caster.integrate_grid(Vec(-20, 3.5, 27.5), Vec(50, 3.5, 27.5), 70).U, 0.0) << config_name(c);
  }
}

// Skipping is chosen by measurement: on for a volume with empty bricks, off for one without; the
// environment variables force a path or the skipping, and a bad value fails naming the variable.
TEST(ExactCasterPaths, AutomaticSkippingAndEnvironmentVariables) {
  std::mt19937_64 rng(44);
  const Volume air = air_volume({48, 48, 48}, Vec(1, 1, 1), Eigen::Matrix3d::Identity(), rng);
  const Volume dense = make_volume({48, 48, 48}, Vec(1, 1, 1), Vec::Zero(), Eigen::Matrix3d::Identity(), rng);
  const char* saved_path = std::getenv("DRRLAB_EXACT_PATH");
  const char* saved_skip = std::getenv("DRRLAB_EXACT_SKIP");
  const std::string keep_path = saved_path ? saved_path : "", keep_skip = saved_skip ? saved_skip : "";
  unsetenv("DRRLAB_EXACT_PATH");
  unsetenv("DRRLAB_EXACT_SKIP");
  EXPECT_TRUE(ExactCaster(air).skip_empty());
  EXPECT_FALSE(ExactCaster(dense).skip_empty());
  EXPECT_EQ(ExactCaster(dense).empty_brick_fraction(), 0.0);
  setenv("DRRLAB_EXACT_SKIP", "0", 1);
  EXPECT_FALSE(ExactCaster(air).skip_empty());
  setenv("DRRLAB_EXACT_SKIP", "1", 1);
  EXPECT_TRUE(ExactCaster(dense).skip_empty());
  setenv("DRRLAB_EXACT_SKIP", "yes", 1);
  EXPECT_THROW(
      {
        try {
          ExactCaster c(air);
        } catch (const Error& e) {
          EXPECT_NE(std::string(e.what()).find("DRRLAB_EXACT_SKIP"), std::string::npos) << e.what();
          throw;
        }
      },
      Error);
  unsetenv("DRRLAB_EXACT_SKIP");
  setenv("DRRLAB_EXACT_PATH", "scalar", 1);
  EXPECT_EQ(ExactCaster(air).path(), ExactCaster::Path::scalar);
  for (ExactCaster::Path p : supported_paths()) {
    setenv("DRRLAB_EXACT_PATH", ExactCaster::path_name(p), 1);
    EXPECT_EQ(ExactCaster(air).path(), p);
  }
  setenv("DRRLAB_EXACT_PATH", "neon", 1);
  try {
    ExactCaster c(air);
    ADD_FAILURE() << "no error";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("DRRLAB_EXACT_PATH"), std::string::npos) << e.what();
  }
  if (keep_path.empty())
    unsetenv("DRRLAB_EXACT_PATH");
  else
    setenv("DRRLAB_EXACT_PATH", keep_path.c_str(), 1);
  if (keep_skip.empty())
    unsetenv("DRRLAB_EXACT_SKIP");
  else
    setenv("DRRLAB_EXACT_SKIP", keep_skip.c_str(), 1);
  std::printf("[ paths ] this CPU runs:");
  for (ExactCaster::Path p : supported_paths()) std::printf(" %s", ExactCaster::path_name(p));
  std::printf(" (default %s)\n", ExactCaster::path_name(ExactCaster::default_path()));
}

}  // namespace
}  // namespace drrlab
