// Tests of the Transgraph (reference/transgraph/transgraph.h): quadrilinear interpolation and its
// derivatives, the end-to-end accuracy against the trilinear reference, validity outside
// the stored region, edges of the active region and determinism.
#include "reference/transgraph/transgraph.h"

#include <gtest/gtest.h>

#include <algorithm>
#include <array>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <random>
#include <string>
#include <vector>

#include "reference/exact_caster.h"
#include "core/phantom.h"
#include "pipeline/pipeline.h"
#include "core/image.h"
#include "core/scene.h"
#include "reference/trilinear.h"
#include "core/error.h"
#include "tests/test_util.h"

namespace drrlab {
namespace {

// A hand-made 4 x 3 C0 grid whose sub-arrays have different (a, b) ranges, filled with f. Separable:
// the (a) range depends on the column only and the (b) range on the row only, each shifting
// monotonically (as the planner's; layout offset-major needs it).
template <class F>
TransgraphTable small_table(F f, bool separable = false) {
  TransgraphTable tb;
  tb.ns = 4;
  tb.nt = 3;
  tb.s_lo_mm = -1.5;
  tb.t_lo_mm = 2.0;
  tb.ds_mm = 0.7;
  tb.dc_mm = 0.05;
  tb.z_t_mm = 1.0;
  int64_t offset = 0;
  for (int j = 0; j < tb.nt; ++j)
    for (int i = 0; i < tb.ns; ++i) {
      TransgraphSubArray sa;
      sa.k_lo = separable ? -3 - i : -3 - (i % 2);
      sa.l_lo = -2 - j;
      sa.nk = 7 + i;
      sa.nl = separable ? 6 + j % 3 : 6 + (i + j) % 3;
      sa.offset = offset;
      offset += int64_t(sa.nk) * sa.nl;
      tb.sub.push_back(sa);
    }
  tb.owned_values.resize(size_t(offset));
  for (int j = 0; j < tb.nt; ++j)
    for (int i = 0; i < tb.ns; ++i) {
      const auto& sa = tb.at(i, j);
      for (int l = 0; l < sa.nl; ++l)
        for (int k = 0; k < sa.nk; ++k) {
          const double s = tb.s_lo_mm + i * tb.ds_mm, t = tb.t_lo_mm + j * tb.ds_mm;
          const double a = (sa.k_lo + k) * tb.dc_mm, b = (sa.l_lo + l) * tb.dc_mm;
          tb.owned_values[size_t(sa.offset + k + sa.nk * l)] = float(f(s, t, a, b));
        }
    }
  tb.values = tb.owned_values.data();
  tb.value_count = offset;
  return tb;
}

double multilinear(double s, double t, double a, double b) {
  return 1.0 + 0.3 * s - 0.2 * t + 2.0 * a + 1.5 * b + 0.1 * s * t - 0.7 * s * a + 0.4 * t * b + 3.0 * a * b +
         0.05 * s * t * a - 0.2 * s * a * b + 0.6 * s * t * a * b;
}

// 2000 random lines (s, t, a, b) over the hand-made table's C0 cells and (a, b) ranges, the same
// for every caller; f(s, t, a, b) says whether it checked the line. Returns how many it checked.
template <class F>
int for_random_small_table_rays(F f) {
  std::mt19937_64 rng(7);
  std::uniform_real_distribution<double> us(-1.5, -1.5 + 3 * 0.7), ut(2.0, 2.0 + 2 * 0.7), ua(-0.14, 0.14),
      ub(-0.09, 0.19);
  int checked = 0;
  for (int n = 0; n < 2000; ++n) {
    const double s = us(rng), t = ut(rng), a = ua(rng), b = ub(rng);
    checked += f(s, t, a, b) ? 1 : 0;
  }
  return checked;
}

TEST(TransgraphInterpolation, ReproducesNodesAndMultilinearFunctions) {
  const TransgraphTable tb = small_table(multilinear);
  double U = 0;
  // Nodes (inside every neighbour's box): the stored value.
  ASSERT_TRUE(tb.interpolate(-1.5 + 0.7, 2.0 + 0.7, -1.5 + 0.7 + 0.0, 2.0 + 0.7 + 0.0, &U, nullptr));
  EXPECT_NEAR(U, multilinear(-0.8, 2.7, 0, 0), 1e-6);
  const int checked = for_random_small_table_rays([&](double s, double t, double a, double b) {
    if (!tb.interpolate(s, t, s + a, t + b, &U, nullptr)) return false;
    EXPECT_NEAR(U, multilinear(s, t, a, b), 2e-6 * (1 + std::abs(U))) << s << " " << t << " " << a << " " << b;
    return true;
  });
  EXPECT_GT(checked, 1000);
}

TEST(TransgraphInterpolation, DerivativesMatchFiniteDifferences) {
  std::mt19937_64 fill_rng(3);
  std::uniform_real_distribution<double> val(0, 5);
  // Arbitrary (non-multilinear) node values.
  const TransgraphTable tb = small_table([&](double, double, double, double) { return val(fill_rng); });
  std::mt19937_64 rng(11);
  std::uniform_real_distribution<double> frac(0.1, 0.9);
  std::uniform_int_distribution<int> ci(0, 2), cj(0, 1), ck(-2, 2), cl(-1, 2);
  const double h = 1e-6;
  int checked = 0;
  for (int n = 0; n < 500; ++n) {
    // Stay h away from the cell faces in s, t, a and b.
    const double s = tb.s_lo_mm + (ci(rng) + frac(rng)) * tb.ds_mm, t = tb.t_lo_mm + (cj(rng) + frac(rng)) * tb.ds_mm;
    const double a = (ck(rng) + frac(rng)) * tb.dc_mm, b = (cl(rng) + frac(rng)) * tb.dc_mm;
    double U, g[4];
    if (!tb.interpolate(s, t, s + a, t + b, &U, g)) continue;
    ++checked;
    const double x[4] = {s, t, s + a, t + b};
    for (int c = 0; c < 4; ++c) {
      double xp[4], xm[4];
      std::copy(x, x + 4, xp);
      std::copy(x, x + 4, xm);
      xp[c] += h;
      xm[c] -= h;
      double Up, Um;
      ASSERT_TRUE(tb.interpolate(xp[0], xp[1], xp[2], xp[3], &Up, nullptr));
      ASSERT_TRUE(tb.interpolate(xm[0], xm[1], xm[2], xm[3], &Um, nullptr));
      const double fd = (Up - Um) / (2 * h);
      EXPECT_NEAR(g[c], fd, 1e-6 * (1 + std::abs(fd))) << "component " << c;
    }
  }
  EXPECT_GT(checked, 300);
}

TEST(TransgraphInterpolation, EdgeOfTheC0GridAndSubArrays) {
  const TransgraphTable tb = small_table(multilinear);
  double U;
  const double s_hi = tb.s_lo_mm + (tb.ns - 1) * tb.ds_mm;
  // Inside the last cell: valid; on or past the last sample: invalid (no neighbour i + 1).
  EXPECT_TRUE(tb.interpolate(s_hi - 1e-9, 2.3, s_hi - 1e-9, 2.3, &U, nullptr));
  EXPECT_FALSE(tb.interpolate(s_hi + 1e-9, 2.3, s_hi + 1e-9, 2.3, &U, nullptr));
  EXPECT_TRUE(tb.interpolate(tb.s_lo_mm, 2.3, tb.s_lo_mm, 2.3, &U, nullptr));
  EXPECT_FALSE(tb.interpolate(tb.s_lo_mm - 1e-9, 2.3, tb.s_lo_mm - 1e-9, 2.3, &U, nullptr));
  // Offsets beyond the smallest neighbouring sub-array (k_lo = -3 for even i: a >= -0.15).
  EXPECT_FALSE(tb.interpolate(-1.4, 2.3, -1.4 - 0.2, 2.3, &U, nullptr));
  EXPECT_FALSE(tb.interpolate(NAN, 2.3, 0, 2.3, &U, nullptr));
  EXPECT_FALSE(tb.interpolate(1e300, 2.3, 0, 2.3, &U, nullptr));
}

// The analytic-phantom scene of the end-to-end tests.
struct Fixture {
  Volume mu;
  Imager imager;
  TransgraphSettings settings;
  Transgraph tg;
  double build_s = 0;

  static Fixture& get() {
    static Fixture f;
    return f;
  }
  Fixture() {
    mu = voxelize(test::transgraph_test_phantom(), {32, 32, 32}, Vec3(-75, -75, -75), Vec3(75, 75, 75), 2);
    imager = test::transgraph_test_imager(64, 64, 4.0);
    settings.pose_range = {{-5, 5}, {-5, 5}, {-5, 5}, {-5, 5}, {-5, 5}, {-5, 5}};
    TransgraphBuildOptions opt;
    opt.progress = false;
    const auto t0 = std::chrono::steady_clock::now();
    tg = build_transgraph(mu, {imager}, settings, opt);
    build_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  }
};

Pose random_pose(std::mt19937_64& rng, double scale = 1.0) {
  std::uniform_real_distribution<double> u(-5 * scale, 5 * scale);
  Pose p;
  for (auto& v : p.values) v = u(rng);
  return p;
}

TEST(TransgraphEndToEnd, MatchesTheTrilinearReferenceInsideThePoseRange) {
  Fixture& f = Fixture::get();
  const TransgraphRenderer tgr(f.tg);
  const TrilinearIntegrator tri(f.mu);
  std::printf("build %.2f s, %lld samples\n", f.build_s, (long long)f.tg.tables[0].value_count);
  std::mt19937_64 rng(1);
  RenderRequest req;
  req.derivatives = true;
  double worst_rms = 0, worst_max = 0, worst_d_rms = 0;
  for (int n = 0; n < 6; ++n) {
    const Pose pose = random_pose(rng);
    const Image a = tgr.render(f.imager, pose, req), b = tri.render(f.imager, pose, req);
    const auto& Ua = a.channel("U");
    const auto& Ub = b.channel("U");
    const auto& valid = a.channel("valid");
    double lo = 1e300, hi = -1e300, sq = 0, mx = 0;
    for (size_t p = 0; p < Ua.size(); ++p) {
      ASSERT_EQ(valid[p], 1.0) << "pixel " << p << " invalid inside the pose range";
      lo = std::min(lo, Ub[p]);
      hi = std::max(hi, Ub[p]);
      sq += (Ua[p] - Ub[p]) * (Ua[p] - Ub[p]);
      mx = std::max(mx, std::abs(Ua[p] - Ub[p]));
    }
    const double range = hi - lo, rms = std::sqrt(sq / Ua.size()) / range, mxr = mx / range;
    worst_rms = std::max(worst_rms, rms);
    worst_max = std::max(worst_max, mxr);
    // Derivatives: RMS difference relative to the RMS of the reference, over all parameters.
    double dsq = 0, ref_sq = 0;
    for (const auto& name : pose.parameter_names()) {
      const auto& da = a.channel("dU/d" + name);
      const auto& db = b.channel("dU/d" + name);
      for (size_t p = 0; p < da.size(); ++p) {
        dsq += (da[p] - db[p]) * (da[p] - db[p]);
        ref_sq += db[p] * db[p];
      }
    }
    worst_d_rms = std::max(worst_d_rms, std::sqrt(dsq / ref_sq));
    std::printf("pose %s: U range %.3f, RMS %.3e, max %.3e of range; derivatives RMS %.3e of reference RMS\n",
                pose.to_string().c_str(), range, rms, mxr, std::sqrt(dsq / ref_sq));
  }
  // Measured at the default spacings (ds = voxel, 4.69 mm): RMS ~0.5%, max ~3.3% of the range
  // of U; derivatives ~26% RMS (the derivative of a piecewise-multilinear interpolant is
  // piecewise constant across cells of one voxel: first-order accurate). Bounds with margin.
  EXPECT_LT(worst_rms, 0.01);
  EXPECT_LT(worst_max, 0.05);
  EXPECT_LT(worst_d_rms, 0.35);
}

// Halving the spacings must shrink both errors (the derivative chain is right, not merely
// close): U second order, derivatives first order.
TEST(TransgraphEndToEnd, ErrorsShrinkWithTheSpacing) {
  Fixture& f = Fixture::get();
  const TrilinearIntegrator tri(f.mu);
  TransgraphSettings fine = f.settings;
  fine.c0_spacing_mm = f.tg.tables[0].ds_mm / 2;
  TransgraphBuildOptions opt;
  opt.progress = false;
  opt.verbose = false;
  const Transgraph tg_fine = build_transgraph(f.mu, {f.imager}, fine, opt);
  RenderRequest req;
  req.derivatives = true;
  std::mt19937_64 rng(2);
  const Pose pose = random_pose(rng);
  const Image ref = tri.render(f.imager, pose, req);
  double err[2][2];
  int n = 0;
  for (const Transgraph* tg : std::array<const Transgraph*, 2>{&f.tg, &tg_fine}) {
    const Image a = TransgraphRenderer(*tg).render(f.imager, pose, req);
    double sq = 0, dsq = 0, dref = 0;
    for (size_t p = 0; p < a.channel("U").size(); ++p) {
      EXPECT_EQ(a.channel("valid")[p], 1.0);
      sq += std::pow(a.channel("U")[p] - ref.channel("U")[p], 2);
      for (const auto& name : pose.parameter_names()) {
        dsq += std::pow(a.channel("dU/d" + name)[p] - ref.channel("dU/d" + name)[p], 2);
        dref += std::pow(ref.channel("dU/d" + name)[p], 2);
      }
    }
    err[n][0] = std::sqrt(sq);
    err[n][1] = std::sqrt(dsq / dref);
    ++n;
  }
  std::printf("U RMS error ratio coarse/fine %.2f, derivative RMS %.3f -> %.3f\n", err[0][0] / err[1][0],
              err[0][1], err[1][1]);
  EXPECT_GT(err[0][0] / err[1][0], 2.0);  // measured 2.58
  EXPECT_GT(err[0][1] / err[1][1], 1.25);  // measured 1.50
}

TEST(TransgraphEndToEnd, OutsideThePoseRangeIsFlaggedNotWrong) {
  Fixture& f = Fixture::get();
  const TransgraphRenderer tgr(f.tg);
  const TrilinearIntegrator tri(f.mu);
  RenderRequest req;
  req.derivatives = true;
  int64_t invalid = 0;
  for (const double big : {40.0, 100.0}) {
    Pose pose;
    pose.values = {big, 0, 0, big / 2, 0, 0};  // rx moves the source sideways
    const Image a = tgr.render(f.imager, pose, req), b = tri.render(f.imager, pose, req);
    const auto& valid = a.channel("valid");
    const auto& Ua = a.channel("U");
    const auto& Ub = b.channel("U");
    double lo = 1e300, hi = -1e300;
    for (double x : Ub) lo = std::min(lo, x), hi = std::max(hi, x);
    for (size_t p = 0; p < Ua.size(); ++p) {
      for (const auto& ch : a.channels) ASSERT_TRUE(std::isfinite(ch[p]));
      if (valid[p] == 0) {
        ++invalid;
        EXPECT_EQ(Ua[p], 0.0);
      } else {
        EXPECT_NEAR(Ua[p], Ub[p], 0.1 * (hi - lo));  // still a faithful value where valid
      }
    }
  }
  EXPECT_GT(invalid, 0);
}

TEST(TransgraphEndToEnd, RaysThatMissTheVolumeAreExactlyZeroAndSourceInsideIsInvalid) {
  Fixture& f = Fixture::get();
  const TransgraphRenderer tgr(f.tg);
  Imager wide = f.imager;
  wide.du_mm = wide.dv_mm = 12.0;  // the corners see past the volume
  RenderRequest req;
  const Image a = tgr.render_table(f.tg.tables[0], wide, Pose{}, req);
  EXPECT_EQ(a.channel("valid")[0], 1.0);
  EXPECT_EQ(a.channel("U")[0], 0.0);
  Imager inside = f.imager;
  inside.source_w_mm = Vec3(0, 0, -10);  // source inside the volume
  const Image b = tgr.render_table(f.tg.tables[0], inside, Pose{}, req);
  EXPECT_EQ(b.channel("valid")[size_t(32 * 64 + 32)], 0.0);
  EXPECT_EQ(b.channel("U")[size_t(32 * 64 + 32)], 0.0);
}

TEST(TransgraphEndToEnd, Deterministic) {
  Fixture& f = Fixture::get();
  TransgraphTable again = plan_transgraph(f.mu, f.imager, f.settings).table;
  fill_transgraph(again, f.mu, f.settings.integrator);
  ASSERT_EQ(again.value_count, f.tg.tables[0].value_count);
  EXPECT_EQ(0, std::memcmp(again.values, f.tg.tables[0].values, size_t(again.value_count) * sizeof(float)));
  const TransgraphRenderer tgr(f.tg);
  std::mt19937_64 rng(5);
  const Pose pose = random_pose(rng);
  RenderRequest req;
  req.derivatives = true;
  const Image a = tgr.render(f.imager, pose, req), b = tgr.render(f.imager, pose, req);
  EXPECT_EQ(a.channels, b.channels);
}

// Stiff case: rays parallel (or nearly) to C0 and C1 have no finite crossings; they are marked
// invalid (U and every derivative 0, all finite), never interpolated. A side view of the fixture
// (its C0/C1 planes are perpendicular to the z axis) with an odd number of rows puts the middle
// row exactly in a plane z = 0; the other rows cross C0 and C1 far outside the stored region.
TEST(TransgraphEndToEnd, RaysParallelToThePlanesAreInvalid) {
  Fixture& f = Fixture::get();
  const TransgraphRenderer tgr(f.tg);
  Imager side = f.imager;
  side.source_w_mm = Vec3(-1000, 0, 0);
  side.center_w_mm = Vec3(500, 0, 0);
  side.u_w = Vec3::UnitY();
  side.v_w = Vec3::UnitZ();
  side.cols = 16;
  side.rows = 15;
  side.du_mm = side.dv_mm = 4.0;
  RenderRequest req;
  req.derivatives = true;
  const Image a = tgr.render_table(f.tg.tables[0], side, Pose{}, req);
  const auto& valid = a.channel("valid");
  for (size_t p = 0; p < valid.size(); ++p) {
    for (const auto& ch : a.channels) ASSERT_TRUE(std::isfinite(ch[p]));
    if (valid[p] == 0) {
      for (const auto& ch : a.channels) EXPECT_EQ(ch[p], 0.0);
    }
  }
  for (int c = 0; c < side.cols; ++c) EXPECT_EQ(valid[static_cast<size_t>(7 * side.cols + c)], 0.0) << c;
}

// render_into reuses the image's buffers and still writes every pixel of every channel: a pose
// with invalid pixels (derivatives 0 there) rendered over an image of a valid pose equals a fresh
// render, and so does the reverse; a different request remakes the channels.
TEST(TransgraphEndToEnd, RenderIntoAReusedImageEqualsAFreshRender) {
  Fixture& f = Fixture::get();
  const TransgraphRenderer tgr(f.tg);
  std::mt19937_64 rng(6);
  Pose inside = random_pose(rng), outside;
  outside.values = {40, 0, 0, 20, 0, 0};  // partly invalid (OutsideThePoseRangeIsFlaggedNotWrong)
  RenderRequest req;
  req.derivatives = true;
  Image reused;
  for (const Pose* pose : {&inside, &outside, &inside}) {
    tgr.render_into(f.imager, *pose, req, reused);
    const Image fresh = tgr.render(f.imager, *pose, req);
    EXPECT_EQ(reused.names, fresh.names);
    EXPECT_EQ(reused.channels, fresh.channels);
  }
  RenderRequest u_only;
  tgr.render_into(f.imager, inside, u_only, reused);
  EXPECT_EQ(reused.names, (std::vector<std::string>{"U", "valid"}));
  EXPECT_EQ(reused.channels, tgr.render(f.imager, inside, u_only).channels);
}

// Against the golden derivative images of golden/ (trilinear, euler and quaternion poses with a
// rotation centre): a Transgraph built around each golden pose renders U and every dU/d<parameter>
// close to the golden channel (interpolation error only), every pixel valid.
TEST(TransgraphEndToEnd, MatchesTheGoldenDerivativeImages) {
  const std::filesystem::path golden = std::filesystem::path(DRRLAB_SOURCE_DIR) / "golden";
  for (const char* name : {"ellipsoids_trilinear_derivatives_euler", "ellipsoids_trilinear_derivatives_quaternion"}) {
    SCOPED_TRACE(name);
    const Scene scene = read_scene_file(golden / "scenes" / (std::string(name) + ".json"));
    const SceneData data = load_scene_data(scene);
    ASSERT_TRUE(data.mu.has_value());
    const std::vector<ExrPart> want = read_exr(golden / (std::string(name) + ".exr"));
    TransgraphSettings st;
    st.nominal_pose = scene.poses[0];
    for (size_t n = 0; n < st.nominal_pose.values.size(); ++n)
      st.pose_range.push_back(st.nominal_pose.parameterization == PoseParameterization::Quaternion ? std::array<double, 2>{-0.02, 0.02}
                                                                                 : std::array<double, 2>{-2, 2});
    st.c0_spacing_mm = 1.0;  // a third of the voxel spacing: the derivatives' accuracy is set by C0
    TransgraphBuildOptions quiet;
    quiet.progress = quiet.verbose = false;
    const Transgraph tg = build_transgraph(*data.mu, scene.imagers, st, quiet);
    const TransgraphRenderer r(tg);
    RenderRequest req;
    req.derivatives = true;
    const Image got = r.render(scene.imagers[0], scene.poses[0], req);
    const Image& ref = want[0].image;
    for (double v : got.channel("valid")) ASSERT_EQ(v, 1.0);
    for (const std::string& ch : ref.names) {
      const auto& a = got.channel(ch);
      const auto& b = ref.channel(ch);
      double lo = 1e300, hi = -1e300, sq = 0;
      for (size_t p = 0; p < b.size(); ++p) {
        lo = std::min(lo, b[p]), hi = std::max(hi, b[p]);
        sq += (a[p] - b[p]) * (a[p] - b[p]);
      }
      const double rms_of_range = std::sqrt(sq / static_cast<double>(b.size())) / (hi - lo);
      std::printf("[ golden ] %s %-10s RMS error %.3f %% of the golden range\n", name, ch.c_str(), 100 * rms_of_range);
      // Measured: U 0.06 %, derivatives 0.7 to 2.3 % (1.4x more at C0 1.5 mm: interpolation error).
      EXPECT_LT(rms_of_range, ch == "U" ? 0.005 : 0.03) << ch;
    }
  }
}

TEST(TransgraphEndToEnd, SpeedAgainstTheExactCaster) {
  Fixture& f = Fixture::get();
  const TransgraphRenderer tgr(f.tg);
  const ExactCaster exact(f.mu);
  Imager im = f.imager;
  im.cols = im.rows = 256;
  im.du_mm = im.dv_mm = 1.0;
  RenderRequest req;
  auto time = [&](const Renderer& r) {
    double best = 1e300;
    for (int n = 0; n < 3; ++n) {
      const auto t0 = std::chrono::steady_clock::now();
      const Image img = r.render(im, Pose{}, req);
      best = std::min(best, std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
    }
    return best;
  };
  const double t_tg = time(tgr), t_ex = time(exact);
  std::printf("256^2 DRR: transgraph %.2f ms, exact caster %.2f ms (32^3 volume)\n", 1e3 * t_tg, 1e3 * t_ex);
}

TEST(TransgraphFile, RoundTripIsBitIdenticalAndRendersTheSame) {
  Fixture& f = Fixture::get();
  const auto path = test::scratch_dir() / "tg.drrtg";
  write_transgraph(path, f.tg, {f.imager}, f.mu);
  const Transgraph loaded = read_transgraph(path);
  ASSERT_EQ(loaded.tables.size(), 1u);
  const auto& a = loaded.tables[0];
  const auto& b = f.tg.tables[0];
  ASSERT_EQ(a.value_count, b.value_count);
  EXPECT_EQ(0, std::memcmp(a.values, b.values, size_t(a.value_count) * sizeof(float)));
  EXPECT_NO_THROW(check_transgraph_matches(loaded, path, {f.imager}, f.mu));
  std::mt19937_64 rng(9);
  const Pose pose = random_pose(rng);
  RenderRequest req;
  req.derivatives = true;
  EXPECT_EQ(TransgraphRenderer(loaded).render(f.imager, pose, req).channels,
            TransgraphRenderer(f.tg).render(f.imager, pose, req).channels);
}

TEST(TransgraphFile, BadFilesAreRefusedNamingTheFile) {
  Fixture& f = Fixture::get();
  const auto dir = test::scratch_dir();
  const auto good = dir / "good.drrtg";
  write_transgraph(good, f.tg, {f.imager}, f.mu);
  const std::string bytes = test::read_text(good);
  auto expect_refused = [&](const std::string& name, const std::string& content, const std::string& needle) {
    const auto p = dir / name;
    test::write_text(p, content);
    try {
      read_transgraph(p);
      ADD_FAILURE() << name << " accepted";
    } catch (const Error& e) {
      const std::string msg = e.what();
      EXPECT_NE(msg.find(p.string()), std::string::npos) << msg;
      EXPECT_NE(msg.find(needle), std::string::npos) << msg;
      EXPECT_EQ(msg.find('\n'), std::string::npos) << msg;
    }
  };
  expect_refused("empty.drrtg", "", "too short");
  expect_refused("magic.drrtg", "NOTATGXX" + bytes.substr(8), "bad magic");
  std::string v = bytes;
  v[8] = 9;
  expect_refused("version.drrtg", v, "version 9");
  expect_refused("truncated.drrtg", bytes.substr(0, bytes.size() / 2), "");
  std::string flipped = bytes;
  flipped[bytes.size() / 2] ^= 0x40;
  expect_refused("flipped.drrtg", flipped, "checksum");
  std::string hdr = bytes;
  hdr[30] ^= 0x01;
  expect_refused("header.drrtg", hdr, "checksum");
  EXPECT_THROW(read_transgraph(dir / "missing.drrtg"), Error);
  // Geometry mismatch with the scene.
  const Transgraph loaded = read_transgraph(good);
  Imager moved = f.imager;
  moved.source_w_mm.x() += 1;
  EXPECT_THROW(check_transgraph_matches(loaded, good, {moved}, f.mu), Error);
  Imager other = f.imager;
  other.name = "lat";
  EXPECT_THROW(check_transgraph_matches(loaded, good, {other}, f.mu), Error);
  Volume mu2 = f.mu;
  mu2.spacing_mm.x() *= 1.01;
  EXPECT_THROW(check_transgraph_matches(loaded, good, {f.imager}, mu2), Error);
}

TEST(TransgraphSettings, ParsedStrictly) {
  Scene scene;
  scene.file = "s.json";
  scene.json = nlohmann::json::parse(R"({"transgraph": {
      "nominal_pose": {"parameterization": "euler", "values": [0, 0, 0, 0, 0, 0]},
      "pose_range": [[-1, 1], [-1, 1], [-1, 1], [-2, 2], [-2, 2], [-2, 2]],
      "z_t": 2.0, "integrator": "exact", "value_type": "float32", "c0_spacing_mm": 1.5}})");
  const auto st = parse_transgraph_settings(scene);
  EXPECT_EQ(st.z_t_mm, 2.0);
  EXPECT_EQ(st.integrator, "exact");
  EXPECT_EQ(st.c0_spacing_mm, 1.5);
  EXPECT_EQ(st.pose_range[3][0], -2.0);
  auto expect_error = [&](const std::string& patch, const std::string& needle) {
    Scene s = scene;
    s.json["transgraph"].merge_patch(nlohmann::json::parse(patch));
    try {
      parse_transgraph_settings(s);
      ADD_FAILURE() << "accepted " << patch;
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find(needle), std::string::npos) << e.what();
    }
  };
  expect_error(R"({"zt": 1})", "transgraph.zt: unknown field");
  expect_error(R"({"z_t": 0})", "transgraph.z_t");
  expect_error(R"({"integrator": "siddon"})", "transgraph.integrator");
  expect_error(R"({"pose_range": [[0, 1]]})", "transgraph.pose_range");
  expect_error(R"({"nominal_pose": {"extra": 1}})", "transgraph.nominal_pose.extra: unknown field");
  expect_error(R"({"value_type": "float64"})", "transgraph.value_type");
}

// ---------------------------------------------------------------------------------
// Distributed builds: shards and merge
// ---------------------------------------------------------------------------------

// A small two-imager phantom scene (two tables, so a shard holds a slice of each).
struct ShardScene {
  Volume mu;
  std::vector<Imager> imagers;
  TransgraphSettings settings;

  ShardScene() {
    const EllipsoidPhantom phantom({{Vec3(0, 0, 0), Vec3(20, 15, 18), Vec3(0, 0, 0), 0.02},
                                    {Vec3(5, -4, 3), Vec3(8, 6, 9), Vec3(10, 20, 30), 0.01}},
                                   "shard phantom");
    mu = voxelize(phantom, {16, 16, 16}, Vec3(-24, -24, -24), Vec3(24, 24, 24), 2);
    Imager ap;
    ap.name = "ap";
    ap.source_w_mm = Vec3(0, -500, 0);
    ap.center_w_mm = Vec3(0, 300, 0);
    ap.u_w = Vec3::UnitX();
    ap.v_w = -Vec3::UnitZ();
    ap.cols = 24;
    ap.rows = 20;
    ap.du_mm = ap.dv_mm = 3.0;
    Imager lat = ap;
    lat.name = "lat";
    lat.source_w_mm = Vec3(-500, 0, 0);
    lat.center_w_mm = Vec3(300, 0, 0);
    lat.u_w = Vec3::UnitY();
    imagers = {ap, lat};
    settings.pose_range = {{-2, 2}, {-2, 2}, {-2, 2}, {-3, 3}, {-3, 3}, {-3, 3}};
  }
  Transgraph build(int32_t index = 0, int32_t count = 0, const TransgraphSettings* st = nullptr,
                   const Volume* volume = nullptr) const {
    TransgraphBuildOptions opt;
    opt.progress = false;
    opt.verbose = false;
    opt.shard_index = index;
    opt.shard_count = count;
    return build_transgraph(volume ? *volume : mu, imagers, st ? *st : settings, opt);
  }
  // Builds and writes shards 0..N-1 as dir/<prefix><I>.tgs.
  std::vector<std::filesystem::path> write_shards(const std::filesystem::path& dir, int32_t count,
                                                  const std::string& prefix = "shard",
                                                  const TransgraphSettings* st = nullptr,
                                                  const Volume* volume = nullptr) const {
    std::vector<std::filesystem::path> files;
    for (int32_t i = 0; i < count; ++i) {
      files.push_back(dir / (prefix + std::to_string(i) + ".tgs"));
      write_transgraph(files.back(), build(i, count, st, volume), imagers, volume ? *volume : mu);
    }
    return files;
  }
};

// Expects `f` to throw one one-line drrlab::Error containing every needle.
template <class F>
void expect_error(F f, const std::vector<std::string>& needles) {
  try {
    f();
    ADD_FAILURE() << "accepted; expected an error with \"" << needles[0] << "\"";
  } catch (const Error& e) {
    const std::string msg = e.what();
    for (const auto& n : needles)
      EXPECT_NE(msg.find(n), std::string::npos) << "missing \"" << n << "\" in: " << msg;
    EXPECT_EQ(msg.find('\n'), std::string::npos) << msg;
  }
}

// A loaded (merged) Transgraph renders, all channels and derivatives, exactly like the
// single-machine build it must equal.
void expect_renders_like(const Transgraph& loaded, const Transgraph& single, const std::vector<Imager>& imagers) {
  RenderRequest req;
  req.derivatives = true;
  Pose pose;
  pose.values = {1, -1, 0.5, 2, -1, 1};
  for (const auto& im : imagers)
    EXPECT_EQ(TransgraphRenderer(loaded).render(im, pose, req).channels,
              TransgraphRenderer(single).render(im, pose, req).channels);
}

TEST(TransgraphShards, RowsSplitIntoContiguousNearlyEqualParts) {
  for (int32_t nt : {2, 7, 22, 100})
    for (int32_t count : {1, 2, 3, 5, 30, 150}) {
      int32_t next = 0, smallest = nt, largest = 0;
      for (int32_t i = 0; i < count; ++i) {
        const auto r = transgraph_shard_rows(nt, i, count);
        EXPECT_EQ(r[0], next);
        EXPECT_LE(r[0], r[1]);
        next = r[1];
        smallest = std::min(smallest, r[1] - r[0]);
        largest = std::max(largest, r[1] - r[0]);
      }
      EXPECT_EQ(next, nt);
      EXPECT_LE(largest - smallest, 1) << nt << " rows in " << count;
    }
  EXPECT_EQ(parse_transgraph_shard("0/1"), (std::array<int32_t, 2>{0, 1}));
  EXPECT_EQ(parse_transgraph_shard("7/12"), (std::array<int32_t, 2>{7, 12}));
  for (const char* bad : {"", "3", "3/3", "1/0", "-1/2", "a/b", "1/2/3", "1 /2", "/2", "1/", "99999999999/1"})
    expect_error([&] { parse_transgraph_shard(bad); }, {"--shard", "I/N"});
}

TEST(TransgraphShards, MergedShardsAreByteIdenticalToASingleBuild) {
  const ShardScene sc;
  const auto dir = test::scratch_dir();
  const Transgraph single = sc.build();
  const auto single_file = dir / "single.tg";
  write_transgraph(single_file, single, sc.imagers, sc.mu);
  const std::string single_bytes = test::read_text(single_file);
  const int32_t nt = single.tables[0].nt;
  ASSERT_GT(nt, 3);
  std::mt19937_64 rng(42);
  for (const int32_t count : {1, 3, nt + 3}) {  // nt + 3: more shards than C0 rows (some empty)
    SCOPED_TRACE("N = " + std::to_string(count));
    auto files = sc.write_shards(dir, count, "n" + std::to_string(count) + "_");
    // A shard holds its slice only (C0 rows in naive order: the default layout offset-major is
    // re-ordered by the merge), and its memory is that of the slice.
    const Transgraph s1 = sc.build(count - 1, count);
    for (size_t t = 0; t < s1.tables.size(); ++t) {
      const auto& tb = s1.tables[t];
      const TransgraphTable naive = relayout_transgraph(single.tables[t], TransgraphLayout::kNaive);
      EXPECT_TRUE(tb.partial);
      EXPECT_EQ(tb.value_count, single.tables[t].value_count);
      EXPECT_EQ(int64_t(tb.owned_values.size()), tb.value_hi - tb.value_lo);
      EXPECT_EQ(0, std::memcmp(tb.values, naive.values + tb.value_lo, size_t(tb.value_hi - tb.value_lo) * sizeof(float)));
    }
    std::shuffle(files.begin(), files.end(), rng);
    const auto merged = dir / ("merged" + std::to_string(count) + ".tg");
    EXPECT_EQ(merge_transgraph_shards(merged, files), count);
    const std::string merged_bytes = test::read_text(merged);
    ASSERT_EQ(merged_bytes.size(), single_bytes.size());
    EXPECT_TRUE(merged_bytes == single_bytes) << "merged file differs from the single-machine build";
    // It is a normal Transgraph file: loads, matches the scene and renders like the single build.
    const Transgraph loaded = read_transgraph(merged);
    EXPECT_NO_THROW(check_transgraph_matches(loaded, merged, sc.imagers, sc.mu));
    expect_renders_like(loaded, single, sc.imagers);
  }
  // No temporary files left beside the outputs.
  for (const auto& e : std::filesystem::directory_iterator(dir))
    EXPECT_EQ(e.path().string().find(".tmp"), std::string::npos) << e.path();
}

// Issue 10's data loss: tables of 8 MiB and more are moved onto huge pages, and the merge wrote
// the emptied vector of the re-laid-out table (0 values) instead of the table. Tables here are
// ~11 MiB each (23 MB as float32), above that size, for every value type and layout, in 2 and 3
// shards given out of order; the merge must be byte-identical to the single-machine build.
class TransgraphShardsLarge : public ::testing::TestWithParam<std::tuple<std::string, std::string>> {};

TEST_P(TransgraphShardsLarge, MergesAreByteIdenticalToASingleBuild) {
  const auto& [value_type, layout] = GetParam();
  const ShardScene sc;
  TransgraphSettings st = sc.settings;
  st.c0_spacing_mm = 1.0;
  st.c1_spacing_mm = 0.005;
  st.value_type = value_type;
  st.layout = layout;
  const auto dir = test::scratch_dir();
  const auto single_file = dir / "single.tg";
  {
    const Transgraph single = sc.build(0, 0, &st);
    for (const auto& tb : single.tables)
      EXPECT_GT(tb.value_count * int64_t(sizeof(float)), int64_t{8} << 20) << "table below the failing size";
    write_transgraph(single_file, single, sc.imagers, sc.mu);
  }
  const std::string single_bytes = test::read_text(single_file);
  EXPECT_GT(single_bytes.size(), size_t{11} << 20);
  for (const int32_t count : {2, 3}) {
    SCOPED_TRACE("N = " + std::to_string(count));
    auto files = sc.write_shards(dir, count, "n" + std::to_string(count) + "_", &st);
    std::reverse(files.begin(), files.end());
    const auto merged = dir / ("merged" + std::to_string(count) + ".tg");
    EXPECT_EQ(merge_transgraph_shards(merged, files), count);
    const std::string merged_bytes = test::read_text(merged);
    ASSERT_EQ(merged_bytes.size(), single_bytes.size());
    EXPECT_TRUE(merged_bytes == single_bytes) << "merged file differs from the single-machine build";
    EXPECT_NO_THROW(read_transgraph(merged));
  }
}

INSTANTIATE_TEST_SUITE_P(EveryValueTypeAndLayout, TransgraphShardsLarge,
                         ::testing::Combine(::testing::Values("float32", "float16", "quantised16"),
                                            ::testing::Values("offset-major", "blocked", "naive")),
                         [](const auto& info) {
                           std::string name = std::get<0>(info.param) + "_" + std::get<1>(info.param);
                           for (char& c : name)
                             if (c == '-') c = '_';
                           return name;
                         });

// A truncated or altered file is reported as such by the header check (`transgraph info`): the
// size against the header's, and the checksum with verify_checksum.
TEST(TransgraphFile, TruncatedAndCorruptFilesAreReportedAsSuch) {
  const ShardScene sc;
  const auto dir = test::scratch_dir();
  const auto full = dir / "full.tg";
  write_transgraph(full, sc.build(), sc.imagers, sc.mu);
  const auto shards = sc.write_shards(dir, 2);
  for (const auto& good : {full, shards[0]}) {
    SCOPED_TRACE(good.string());
    const std::string bytes = test::read_text(good);
    EXPECT_NO_THROW(read_transgraph_header(good, false));
    EXPECT_NO_THROW(read_transgraph_header(good, true));
    // Cut anywhere after the header (the merge bug cut after the sub-array records).
    for (const size_t keep : {bytes.size() - 1, bytes.size() / 2, bytes.size() / 10}) {
      const auto cut = dir / "cut.tg";
      test::write_text(cut, bytes.substr(0, keep));
      expect_error([&] { read_transgraph_header(cut, false); },
                   {cut.string(), "truncated Transgraph file", std::to_string(keep) + " bytes",
                    "its header describes " + std::to_string(bytes.size()) + " bytes"});
    }
    const auto longer = dir / "longer.tg";
    test::write_text(longer, bytes + std::string(8, '\0'));
    expect_error([&] { read_transgraph_header(longer, false); }, {longer.string(), "longer than"});
    // One byte changed inside the values: the size is right, the checksum is not.
    std::string flipped = bytes;
    flipped[bytes.size() - 100] ^= 0x10;
    const auto bad = dir / "flipped.tg";
    test::write_text(bad, flipped);
    EXPECT_NO_THROW(read_transgraph_header(bad, false));
    expect_error([&] { read_transgraph_header(bad, true); }, {bad.string(), "checksum mismatch"});
  }
}

TEST(TransgraphShards, BadShardSetsAreRefusedNamingTheFile) {
  const ShardScene sc;
  const auto dir = test::scratch_dir();
  const auto files = sc.write_shards(dir, 3);
  const auto out = dir / "out.tg";
  auto refused = [&](const std::vector<std::filesystem::path>& shards,
                     const std::vector<std::string>& needles) {
    expect_error([&] { merge_transgraph_shards(out, shards); }, needles);
    EXPECT_FALSE(std::filesystem::exists(out));
  };
  // Missing: names the missing shard and the files given.
  refused({files[2], files[0]}, {out.string(), "shard 1 of 3 missing", files[0].string(), files[2].string()});
  refused({files[1]}, {"shards 0, 2 of 3 missing"});
  // Duplicate (also under another name): names the shard and both files.
  const auto copy = dir / "copy_of_1.tgs";
  std::filesystem::copy_file(files[1], copy);
  refused({files[0], files[1], copy, files[2]},
          {"shard 1 of 3 is given twice", files[1].string(), copy.string()});
  refused({}, {"no shard files"});
  // Wrong N: a shard of a 4-way split of the same build.
  const auto four = sc.write_shards(dir, 4, "four");
  refused({files[0], files[1], four[2]}, {four[2].string(), "shard 2 of 4", "4 shards", "into 3"});
  // Another build: other settings, and the same geometry with other voxel values.
  TransgraphSettings other = sc.settings;
  other.z_t_mm = 2.0;
  const auto z2 = sc.write_shards(dir, 3, "z2_", &other);
  refused({files[0], z2[1], files[2]}, {z2[1].string(), "another build"});
  TransgraphSettings range = sc.settings;
  range.pose_range[0] = {-3, 3};
  const auto r3 = sc.write_shards(dir, 3, "range_", &range);
  refused({r3[0], files[1], files[2]}, {"another build"});
  Volume mu2 = sc.mu;
  mu2.data[mu2.data.size() / 2] += 0.5f;
  const auto v2 = sc.write_shards(dir, 3, "mu2_", nullptr, &mu2);
  refused({files[0], files[1], v2[2]}, {v2[2].string(), "another build"});
  // Corrupt and truncated shards.
  const std::string bytes = test::read_text(files[1]);
  std::string flipped = bytes;
  flipped[bytes.size() - 100] ^= 0x10;
  const auto bad = dir / "flipped.tgs";
  test::write_text(bad, flipped);
  refused({files[0], bad, files[2]}, {bad.string(), "checksum"});
  const auto cut = dir / "cut.tgs";
  test::write_text(cut, bytes.substr(0, bytes.size() - 16));
  refused({files[0], cut, files[2]}, {cut.string()});
  std::string v = bytes;
  v[8] = 9;
  const auto ver = dir / "version.tgs";
  test::write_text(ver, v);
  refused({files[0], ver, files[2]}, {ver.string(), "version 9"});
  refused({files[0], dir / "nonexistent.tgs", files[2]}, {(dir / "nonexistent.tgs").string()});
  // A complete Transgraph is not a shard.
  const auto full = dir / "full.tg";
  write_transgraph(full, sc.build(), sc.imagers, sc.mu);
  refused({full}, {full.string(), "not a Transgraph shard"});
  // The output must not be one of the shards.
  expect_error([&] { merge_transgraph_shards(files[0], files); }, {"one of the shard files"});
  // The good set still merges.
  EXPECT_EQ(merge_transgraph_shards(out, {files[1], files[2], files[0]}), 3);
}

TEST(TransgraphShards, AShardCannotBeLoadedOrRendered) {
  const ShardScene sc;
  const auto dir = test::scratch_dir();
  const Transgraph shard = sc.build(1, 3);
  const auto file = dir / "s1.tgs";
  write_transgraph(file, shard, sc.imagers, sc.mu);
  expect_error([&] { read_transgraph(file); }, {file.string(), "shard 1 of 3", "transgraph merge"});
  // `info` still describes it.
  const auto h = read_transgraph_header(file);
  EXPECT_EQ(h.at("format"), "drrlab transgraph shard");
  EXPECT_EQ(h.at("shard").at("index"), 1);
  EXPECT_EQ(h.at("shard").at("count"), 3);
  // In memory: the renderer refuses it.
  RenderRequest req;
  expect_error([&] { TransgraphRenderer(shard).render(sc.imagers[0], Pose{}, req); }, {"shard", "merge"});
  expect_error(
      [&] { TransgraphRenderer(sc.build()).render_table(shard.tables[0], sc.imagers[0], Pose{}, req); },
      {"shard"});
  // Bad shard options.
  expect_error([&] { sc.build(3, 3); }, {"shard"});
  expect_error([&] { sc.build(-1, 2); }, {"shard"});
}


// ---------------------------------------------------------------------------------
// Value types: float16 and quantised16
// ---------------------------------------------------------------------------------

TEST(TransgraphValueTypes, HalfConversionRoundTripsEveryFiniteHalfAndRoundsToNearestEven) {
  int finite = 0;
  for (uint32_t h = 0; h < 65536; ++h) {
    const float f = half_to_float(uint16_t(h));
    if ((h & 0x7c00u) == 0x7c00u) {  // inf / NaN
      if ((h & 0x3ffu) == 0) {
        EXPECT_TRUE(std::isinf(f) && std::signbit(f) == bool(h & 0x8000u)) << h;
        EXPECT_EQ(half_from_float(f), h);
      } else {
        EXPECT_TRUE(std::isnan(f)) << h;
        const uint16_t back = half_from_float(f);
        EXPECT_EQ(back & 0x7c00u, 0x7c00u);
        EXPECT_NE(back & 0x3ffu, 0u);  // still a NaN, never inf
      }
      continue;
    }
    ++finite;
    ASSERT_EQ(half_from_float(f), h) << h;
    EXPECT_EQ(std::signbit(f), bool(h & 0x8000u));
    // The value: (-1)^s 2^(e - 15) (1 + m / 1024), subnormal 2^-14 m / 1024.
    const int e = int(h >> 10) & 31, m = int(h & 0x3ffu);
    const double expect = (h & 0x8000u ? -1 : 1) * (e ? std::ldexp(1024 + m, e - 25) : std::ldexp(m, -24));
    EXPECT_EQ(double(f), expect) << h;
  }
  EXPECT_EQ(finite, 63488);
  // Midpoints of consecutive finite halves round to the even one, anything off them to the nearer.
  for (uint32_t h = 0; h < 0x7bffu; ++h) {
    const float a = half_to_float(uint16_t(h)), b = half_to_float(uint16_t(h + 1));
    const float mid = (a + b) / 2;  // exact in float (11 significant bits)
    const uint16_t even = (h & 1u) ? uint16_t(h + 1) : uint16_t(h);
    ASSERT_EQ(half_from_float(mid), even) << h;
    ASSERT_EQ(half_from_float(-mid), even | 0x8000u) << h;
    ASSERT_EQ(half_from_float(std::nextafter(mid, 0.0f)), h) << h;
    ASSERT_EQ(half_from_float(std::nextafter(mid, 1e9f)), h + 1) << h;
  }
  // Beyond the range: the largest finite half (65504), never inf; below half the smallest subnormal: 0.
  for (const float big : {65504.0f, 65519.99f, 65520.0f, 70000.0f, 1e10f, std::numeric_limits<float>::max()}) {
    EXPECT_EQ(half_from_float(big), 0x7bffu) << big;
    EXPECT_EQ(half_from_float(-big), 0xfbffu) << big;
  }
  EXPECT_EQ(half_from_float(std::ldexp(1.0f, -25)), 0u);  // tie with 2^-24: to even (0)
  EXPECT_EQ(half_from_float(std::nextafter(std::ldexp(1.0f, -25), 1.0f)), 1u);
  EXPECT_EQ(half_from_float(1e-30f), 0u);
  EXPECT_EQ(half_from_float(-1e-30f), 0x8000u);
  EXPECT_EQ(half_from_float(std::numeric_limits<float>::denorm_min()), 0u);
}

TEST(TransgraphValueTypes, SettingsAcceptTheThreeTypes) {
  Scene scene;
  scene.file = "s.json";
  for (const auto& [given, stored] : std::vector<std::pair<std::string, std::string>>{
           {"float32", "float32"}, {"float16", "float16"}, {"quantised16", "quantised16"},
           {"quantized16", "quantised16"}}) {
    scene.json = nlohmann::json::parse(R"({"transgraph": {
      "nominal_pose": {"parameterization": "euler", "values": [0, 0, 0, 0, 0, 0]},
      "pose_range": [[-1, 1], [-1, 1], [-1, 1], [-2, 2], [-2, 2], [-2, 2]]}})");
    scene.json["transgraph"]["value_type"] = given;
    EXPECT_EQ(parse_transgraph_settings(scene).value_type, stored);
  }
}

TEST(TransgraphValueTypes, MultilinearTableReproducesNodesToThePrecisionOfTheType) {
  const TransgraphTable ref = small_table(multilinear);
  for (const auto type : {TransgraphValueType::kFloat16, TransgraphValueType::kQuantised16}) {
    SCOPED_TRACE(to_string(type));
    TransgraphTable tb = small_table(multilinear);
    encode_transgraph_values(tb, type);
    EXPECT_EQ(tb.value_type, type);
    EXPECT_TRUE(tb.owned_values.empty());
    ASSERT_EQ(int64_t(tb.owned_values16.size()), tb.value_count);
    float lo = 1e30f, hi = -1e30f;
    for (int64_t n = 0; n < ref.value_count; ++n) lo = std::min(lo, ref.values[n]), hi = std::max(hi, ref.values[n]);
    if (type == TransgraphValueType::kQuantised16) {
      EXPECT_DOUBLE_EQ(tb.value_offset, lo);
      EXPECT_DOUBLE_EQ(tb.value_scale, (double(hi) - lo) / 65535);
    }
    // Bound on each stored node's error (float16: relative 2^-11; quantised: scale / 2 absolute).
    auto bound = [&](double x) {
      return type == TransgraphValueType::kFloat16 ? std::max(std::ldexp(std::abs(x), -11), std::ldexp(1.0, -25))
                                                   : tb.value_scale / 2 * (1 + 1e-9);
    };
    // Every node, looked up at its own (s, t, a, b) where its neighbours exist.
    int nodes = 0;
    for (int j = 0; j + 1 < tb.nt; ++j)
      for (int i = 0; i + 1 < tb.ns; ++i) {
        const auto& sa = tb.at(i, j);
        for (int l = 0; l < sa.nl; ++l)
          for (int k = 0; k < sa.nk; ++k) {
            const double s = tb.s_lo_mm + i * tb.ds_mm, t = tb.t_lo_mm + j * tb.ds_mm;
            const double a = (sa.k_lo + k) * tb.dc_mm, b = (sa.l_lo + l) * tb.dc_mm;
            double U, Uref;
            if (!ref.interpolate(s, t, s + a, t + b, &Uref, nullptr)) continue;
            ASSERT_TRUE(tb.interpolate(s, t, s + a, t + b, &U, nullptr));
            const double node = ref.values[sa.offset + k + sa.nk * l];
            EXPECT_NEAR(Uref, node, 1e-12 * (1 + std::abs(node)));
            EXPECT_LE(std::abs(U - node), bound(node) + 1e-12) << i << " " << j << " " << k << " " << l;
            ++nodes;
          }
      }
    EXPECT_GT(nodes, 100);
    // Between nodes: a convex combination of node errors, so within the largest node bound.
    const double worst = std::max(bound(lo), bound(hi));
    const int checked = for_random_small_table_rays([&](double s, double t, double a, double b) {
      double U, Uref;
      if (!ref.interpolate(s, t, s + a, t + b, &Uref, nullptr)) return false;
      const bool stored = tb.interpolate(s, t, s + a, t + b, &U, nullptr);
      EXPECT_TRUE(stored);
      if (!stored) return false;
      EXPECT_LE(std::abs(U - Uref), worst * (1 + 1e-9) + 1e-12);
      EXPECT_NEAR(U, multilinear(s, t, a, b), worst + 2e-6 * (1 + std::abs(U)));
      return true;
    });
    EXPECT_GT(checked, 1000);
  }
}

// The fixture's Transgraph in another value type (converted from its float32 values: the same
// as building it with that value_type, which the shard test checks).
Transgraph converted(const Transgraph& tg, TransgraphValueType type) {
  Transgraph out;
  out.settings = tg.settings;
  out.settings.value_type = to_string(type);
  for (const auto& t : tg.tables) {
    TransgraphTable tb = t;
    tb.owned_values.assign(t.values, t.values + t.value_count);
    tb.values = tb.owned_values.data();
    encode_transgraph_values(tb, type);
    out.tables.push_back(std::move(tb));
  }
  return out;
}

TEST(TransgraphValueTypes, RenderErrorAgainstFloat32FileSizeAndTime) {
  Fixture& f = Fixture::get();
  const auto dir = test::scratch_dir();
  RenderRequest req;
  req.derivatives = true;
  std::mt19937_64 rng(21);
  std::vector<Pose> poses;
  for (int n = 0; n < 4; ++n) poses.push_back(random_pose(rng));
  const TransgraphRenderer r32(f.tg);
  Imager big = f.imager;
  big.cols = big.rows = 256;
  big.du_mm = big.dv_mm = 1.0;
  auto time = [&](const TransgraphRenderer& r) {
    double best = 1e300;
    for (int n = 0; n < 5; ++n) {
      const auto t0 = std::chrono::steady_clock::now();
      const Image img = r.render(big, Pose{}, RenderRequest{});
      best = std::min(best, std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
    }
    return best;
  };
  double U_max = 0;
  for (float v : f.tg.tables[0].owned_values) U_max = std::max(U_max, double(std::abs(v)));
  const auto f32_file = dir / "vt_float32.tg";
  write_transgraph(f32_file, f.tg, {f.imager}, f.mu);
  std::printf("float32: file %lld bytes, 256^2 render %.2f ms, max |value| %.4g\n",
              (long long)std::filesystem::file_size(f32_file), 1e3 * time(r32), U_max);
  for (const auto type : {TransgraphValueType::kFloat16, TransgraphValueType::kQuantised16}) {
    SCOPED_TRACE(to_string(type));
    const Transgraph tg = converted(f.tg, type);
    const auto file = dir / (std::string("vt_") + to_string(type) + ".tg");
    write_transgraph(file, tg, {f.imager}, f.mu);
    const Transgraph loaded = read_transgraph(file);
    ASSERT_EQ(loaded.tables[0].value_type, type);
    EXPECT_EQ(loaded.tables[0].values, nullptr);
    // Mapped, not copied: the values point into the file mapping.
    EXPECT_TRUE(loaded.tables[0].owned_values16.empty());
    EXPECT_EQ(0, std::memcmp(loaded.tables[0].values16, tg.tables[0].values16,
                             size_t(tg.tables[0].value_count) * sizeof(uint16_t)));
    EXPECT_EQ(loaded.tables[0].value_scale, tg.tables[0].value_scale);
    EXPECT_EQ(loaded.tables[0].value_offset, tg.tables[0].value_offset);
    const TransgraphRenderer r16(loaded);
    double worst_U = 0, worst_dU = 0, d_ref = 0;
    for (const Pose& pose : poses) {
      const Image a = r16.render(f.imager, pose, req), b = r32.render(f.imager, pose, req);
      EXPECT_EQ(a.channel("valid"), b.channel("valid"));
      EXPECT_EQ(TransgraphRenderer(tg).render(f.imager, pose, req).channels, a.channels);  // file = memory
      for (size_t p = 0; p < a.channel("U").size(); ++p) {
        worst_U = std::max(worst_U, std::abs(a.channel("U")[p] - b.channel("U")[p]));
        for (const auto& name : pose.parameter_names()) {
          worst_dU = std::max(worst_dU, std::abs(a.channel("dU/d" + name)[p] - b.channel("dU/d" + name)[p]));
          d_ref = std::max(d_ref, std::abs(b.channel("dU/d" + name)[p]));
        }
      }
    }
    // U is a convex combination of 16 stored values, so |U16 - U32| <= the largest node error:
    // float16 2^-11 max|value| (relative rounding), quantised16 scale / 2.
    const double node_bound = type == TransgraphValueType::kFloat16 ? std::ldexp(U_max, -11)
                                                                    : tg.tables[0].value_scale / 2;
    std::printf("%s: file %lld bytes, 256^2 render %.2f ms, max |U - U_float32| %.3e (%.3e of max U, node "
                "bound %.3e), max |dU - dU_float32| %.3e of max |dU|\n",
                to_string(type), (long long)std::filesystem::file_size(file), 1e3 * time(r16), worst_U,
                worst_U / U_max, node_bound, worst_dU / d_ref);
    EXPECT_LE(worst_U, node_bound * (1 + 1e-6));
    // Derivatives: differences of neighbouring nodes over one cell; node errors of one bound each
    // enter over a spacing, a few percent of the derivatives' scale at most (measured well below).
    EXPECT_LT(worst_dU / d_ref, 0.02);  // measured 4.4e-3 (float16), 1.3e-4 (quantised16)
    EXPECT_LT(std::filesystem::file_size(file), std::filesystem::file_size(f32_file) * 0.6);
  }
}

// Every value type (in the default layout, offset-major) and the sub-array layouts (whose shard
// slices are runs of values; float32): merged shards are byte-identical to a single build.
TEST(TransgraphValueTypes, ShardsMergeByteIdenticallyForEveryValueTypeAndLayout) {
  const ShardScene sc;
  const auto dir = test::scratch_dir();
  for (const auto& [type, layout] : {std::pair{"float16", "offset-major"}, std::pair{"quantised16", "offset-major"},
                                     std::pair{"float32", "blocked"}, std::pair{"float32", "naive"}}) {
    const std::string name = std::string(type) + "_" + layout;
    SCOPED_TRACE(name);
    TransgraphSettings st = sc.settings;
    st.value_type = type;
    st.layout = layout;
    const Transgraph single = sc.build(0, 0, &st);
    for (const auto& tb : single.tables) {
      EXPECT_EQ(std::string(to_string(tb.value_type)), type);
      EXPECT_EQ(std::string(to_string(tb.layout)), layout);
    }
    if (std::string(type) != "float32") {  // the same values as converting the float32 build
      const Transgraph conv = converted(sc.build(), single.tables[0].value_type);
      for (size_t t = 0; t < single.tables.size(); ++t) {
        EXPECT_EQ(single.tables[t].value_scale, conv.tables[t].value_scale);
        EXPECT_EQ(0, std::memcmp(single.tables[t].values16, conv.tables[t].values16,
                                 size_t(single.tables[t].value_count) * sizeof(uint16_t)));
      }
    }
    const auto single_file = dir / ("single_" + name + ".tg");
    write_transgraph(single_file, single, sc.imagers, sc.mu);
    const std::string single_bytes = test::read_text(single_file);
    for (const int32_t count : {1, 3, single.tables[0].nt + 3}) {
      SCOPED_TRACE("N = " + std::to_string(count));
      const auto files = sc.write_shards(dir, count, name + std::to_string(count) + "_", &st);
      const auto merged = dir / ("merged_" + name + std::to_string(count) + ".tg");
      EXPECT_EQ(merge_transgraph_shards(merged, files), count);
      EXPECT_TRUE(test::read_text(merged) == single_bytes) << "merged file differs from the single build";
    }
    const Transgraph loaded = read_transgraph(single_file);
    EXPECT_NO_THROW(check_transgraph_matches(loaded, single_file, sc.imagers, sc.mu));
    expect_renders_like(loaded, single, sc.imagers);
  }
}

TEST(TransgraphValueTypes, AFileWithAnUnknownValueTypeIsRefused) {
  Fixture& f = Fixture::get();
  const auto dir = test::scratch_dir();
  const auto good = dir / "vt_good.tg";
  write_transgraph(good, f.tg, {f.imager}, f.mu);
  std::string bytes = test::read_text(good);
  // "float32" -> "float64" (same length) in the header, and a valid checksum again.
  uint64_t header_len;
  std::memcpy(&header_len, bytes.data() + 16, 8);
  for (size_t at = bytes.find("\"float32\""); at != std::string::npos && at < 24 + header_len;
       at = bytes.find("\"float32\"", at + 1))
    bytes.replace(at, 9, "\"float64\"");
  uint64_t h = 1469598103934665603ull;
  for (size_t i = 0; i + 8 < bytes.size(); ++i) h = (h ^ uint8_t(bytes[i])) * 1099511628211ull;
  std::memcpy(bytes.data() + bytes.size() - 8, &h, 8);
  const auto bad = dir / "vt_unknown.tg";
  test::write_text(bad, bytes);
  expect_error([&] { read_transgraph(bad); }, {bad.string(), "unknown Transgraph value type \"float64\""});
}

// ---------------------------------------------------------------------------------
// Layouts, path length, version-1 files
// ---------------------------------------------------------------------------------

// Two layouts of the fixture's table render identically (U, derivatives, valid) at random poses.
void expect_same_renders(Fixture& f, const TransgraphTable& x, const TransgraphTable& y, uint64_t seed) {
  const TransgraphRenderer r(f.tg);
  RenderRequest req;
  req.derivatives = true;
  std::mt19937_64 rng(seed);
  for (int n = 0; n < 3; ++n) {
    const Pose pose = random_pose(rng);
    const Image a = r.render_table(x, f.imager, pose, req), b = r.render_table(y, f.imager, pose, req);
    for (const auto& name : a.names) EXPECT_EQ(a.channel(name), b.channel(name)) << name;
  }
}

// Two layouts of one hand-made table interpolate identically (U and gradient) inside it.
void expect_same_interpolation(const TransgraphTable& x, const TransgraphTable& y) {
  for (double s : {-1.2, -0.4, 0.3})
    for (double a : {-0.1, 0.0, 0.07}) {
      double u1, u2, g1[4], g2[4];
      const double t = 2.5, u = s + a, v = t + 0.02;
      ASSERT_TRUE(x.interpolate(s, t, u, v, &u1, g1));
      ASSERT_TRUE(y.interpolate(s, t, u, v, &u2, g2));
      EXPECT_EQ(u1, u2);
      for (int k = 0; k < 4; ++k) EXPECT_EQ(g1[k], g2[k]);
    }
}

TEST(TransgraphLayout, BlockedIndexIsABijectionWithoutPadding) {
  for (int nk : {1, 2, 3, 7, 50})
    for (int nl : {1, 2, 3, 4, 5, 8, 9, 51}) {
      TransgraphSubArray sa;
      sa.nk = nk;
      sa.nl = nl;
      sa.offset = 17;
      std::vector<int> hit(size_t(nk) * nl, 0);
      for (int l = 0; l < nl; ++l)
        for (int k = 0; k < nk; ++k) {
          const int64_t i = transgraph_value_index(sa, TransgraphLayout::kBlocked, k, l) - 17;
          ASSERT_TRUE(i >= 0 && i < int64_t(hit.size())) << nk << " " << nl;
          ++hit[size_t(i)];
        }
      for (int h : hit) ASSERT_EQ(h, 1) << nk << " x " << nl;
    }
}

TEST(TransgraphLayout, BlockedAndNaiveRenderBitIdenticallyAndTheBuildIsOffsetMajor) {
  Fixture& f = Fixture::get();
  EXPECT_EQ(f.tg.tables[0].layout, TransgraphLayout::kOffsetMajor);  // the default
  const TransgraphTable blocked = relayout_transgraph(f.tg.tables[0], TransgraphLayout::kBlocked);
  const TransgraphTable naive = relayout_transgraph(blocked, TransgraphLayout::kNaive);
  const TransgraphTable back = relayout_transgraph(naive, TransgraphLayout::kBlocked);
  ASSERT_EQ(0, std::memcmp(back.values, blocked.values, size_t(blocked.value_count) * sizeof(float)));
  expect_same_renders(f, blocked, naive, 7);
  // The multilinear table: both layouts reproduce it (the hand-made table is naive).
  TransgraphTable tb = small_table(multilinear);
  const TransgraphTable tbb = relayout_transgraph(tb, TransgraphLayout::kBlocked);
  expect_same_interpolation(tb, tbb);
}

// Offset-major (header "Value layouts"): the index is a bijection onto the values, the table renders
// bit-identically to the sub-array layouts (U and derivatives), survives a file round trip, and
// records that are not separable, or a sharded build, are refused.
TEST(TransgraphLayout, OffsetMajorIsABijectionAndRendersBitIdentically) {
  Fixture& f = Fixture::get();
  const TransgraphTable& built = f.tg.tables[0];
  const TransgraphTable om = relayout_transgraph(built, TransgraphLayout::kOffsetMajor);
  ASSERT_EQ(om.layout, TransgraphLayout::kOffsetMajor);
  std::vector<uint8_t> hit(static_cast<size_t>(om.value_count), 0);
  for (int32_t j = 0; j < om.nt; ++j)
    for (int32_t i = 0; i < om.ns; ++i)
      for (int32_t l = 0; l < om.at(i, j).nl; ++l)
        for (int32_t k = 0; k < om.at(i, j).nk; ++k) {
          const int64_t x = transgraph_value_index(om, i, j, k, l);
          ASSERT_TRUE(x >= 0 && x < om.value_count);
          ASSERT_EQ(hit[static_cast<size_t>(x)]++, 0);
        }
  expect_same_renders(f, built, om, 8);
  const TransgraphRenderer r(f.tg);
  RenderRequest req;
  req.derivatives = true;
  std::mt19937_64 rng(8);
  // Back to the sub-array layout: the same bytes.
  const TransgraphTable back = relayout_transgraph(om, built.layout);
  ASSERT_EQ(0, std::memcmp(back.values, built.values, size_t(built.value_count) * sizeof(float)));
  // The multilinear table (hand-made, naive) reproduced alike.
  TransgraphTable tb = small_table(multilinear, true);
  const TransgraphTable tom = relayout_transgraph(tb, TransgraphLayout::kOffsetMajor);
  expect_same_interpolation(tb, tom);
  // A build in the layout, written and read back (the index is rebuilt on load).
  TransgraphSettings st = f.settings;
  st.layout = "offset-major";
  TransgraphBuildOptions quiet;
  quiet.progress = quiet.verbose = false;
  const Transgraph tg = build_transgraph(f.mu, {f.imager}, st, quiet);
  ASSERT_EQ(tg.tables[0].layout, TransgraphLayout::kOffsetMajor);
  const auto dir = test::scratch_dir();
  write_transgraph(dir / "om.drrtg", tg, {f.imager}, f.mu);
  const Transgraph loaded = read_transgraph(dir / "om.drrtg");
  EXPECT_EQ(read_transgraph_header(dir / "om.drrtg")["tables"][0]["layout"], "offset-major");
  const TransgraphRenderer rl(loaded);
  const Pose pose = random_pose(rng);
  const Image a = r.render_table(built, f.imager, pose, req), b = rl.render(f.imager, pose, req);
  for (const auto& name : a.names) EXPECT_EQ(a.channel(name), b.channel(name)) << name;
  // Not separable: one record's (a) range moved; the (b) ranges of the general hand-made table.
  TransgraphTable broken = built;
  broken.sub[static_cast<size_t>(broken.ns) * 3 + 2].k_lo += 1;
  broken.layout = TransgraphLayout::kOffsetMajor;
  for (TransgraphTable* t : {&broken, &tb}) {
    TransgraphTable general = small_table(multilinear);
    try {
      if (t == &broken)
        index_offset_major(broken, "t.drrtg");
      else
        (void)relayout_transgraph(general, TransgraphLayout::kOffsetMajor);
      ADD_FAILURE() << "accepted a non-separable table";
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find("separable"), std::string::npos) << e.what();
    }
  }
}

TEST(TransgraphLayout, SettingParsedAndRecordedInTheFile) {
  Scene scene;
  scene.file = "s.json";
  scene.json = nlohmann::json::parse(R"({"transgraph": {
      "nominal_pose": {"parameterization": "euler", "values": [0, 0, 0, 0, 0, 0]},
      "pose_range": [[-1, 1], [-1, 1], [-1, 1], [-2, 2], [-2, 2], [-2, 2]], "layout": "naive",
      "path_length": true}})");
  const auto st = parse_transgraph_settings(scene);
  EXPECT_EQ(st.layout, "naive");
  EXPECT_TRUE(st.path_length);
  for (const char* bad : {R"({"layout": "morton"})", R"({"path_length": 1})"}) {
    Scene s = scene;
    s.json["transgraph"].merge_patch(nlohmann::json::parse(bad));
    try {
      parse_transgraph_settings(s);
      ADD_FAILURE() << "accepted " << bad;
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find(std::string("transgraph.") + (bad[2] == 'l' ? "layout" : "path_length")),
                std::string::npos)
          << e.what();
    }
  }
  Fixture& f = Fixture::get();
  const auto dir = test::scratch_dir();
  write_transgraph(dir / "b.drrtg", f.tg, {f.imager}, f.mu);
  const Transgraph loaded = read_transgraph(dir / "b.drrtg");
  EXPECT_EQ(loaded.tables[0].layout, TransgraphLayout::kOffsetMajor);
  EXPECT_EQ(read_transgraph_header(dir / "b.drrtg")["tables"][0]["layout"], "offset-major");
}

// A version-1 file (written before layouts and path lengths) is read as layout naive.
TEST(TransgraphLayout, VersionOneFilesStayReadable) {
  Fixture& f = Fixture::get();
  Transgraph tg = f.tg;
  tg.tables[0] = relayout_transgraph(f.tg.tables[0], TransgraphLayout::kNaive);
  const auto dir = test::scratch_dir();
  write_transgraph(dir / "v2.drrtg", tg, {f.imager}, f.mu);
  const std::string bytes = test::read_text(dir / "v2.drrtg");
  uint64_t header_len;
  std::memcpy(&header_len, bytes.data() + 16, 8);
  nlohmann::json h = nlohmann::json::parse(bytes.substr(24, header_len));
  for (auto& t : h["tables"]) t.erase("layout"), t.erase("path_length"), t.erase("L_pad");
  for (const char* k : {"layout", "path_length", "trim_to_detector"}) h["settings"].erase(k);
  const size_t data = (24 + header_len + 7) / 8 * 8;
  std::string head = h.dump();
  std::string v1(24, '\0');
  std::memcpy(v1.data(), bytes.data(), 8);
  const uint32_t version = 1;
  const uint64_t len = head.size();
  std::memcpy(v1.data() + 8, &version, 4);
  std::memcpy(v1.data() + 16, &len, 8);
  v1 += head;
  v1.append((8 - v1.size() % 8) % 8, '\0');
  v1 += bytes.substr(data, bytes.size() - 8 - data);
  uint64_t hash = 1469598103934665603ull;
  for (unsigned char c : v1) hash = (hash ^ c) * 1099511628211ull;
  v1.append(reinterpret_cast<const char*>(&hash), 8);
  test::write_text(dir / "v1.drrtg", v1);
  const Transgraph old = read_transgraph(dir / "v1.drrtg");
  EXPECT_EQ(old.tables[0].layout, TransgraphLayout::kNaive);
  EXPECT_FALSE(old.tables[0].path_length);
  const TransgraphRenderer a(f.tg), b(old);
  Pose pose;
  pose.values = {1, -2, 0.5, 2, -1, 3};
  EXPECT_EQ(a.render(f.imager, pose, {}).channel("U"), b.render(f.imager, pose, {}).channel("U"));
}

// transgraph.path_length: L equals the matching reference renderer's L (the same box chord, closed form).
TEST(TransgraphPathLength, MatchesTheReferenceRenderersL) {
  Fixture& f = Fixture::get();
  TransgraphSettings st = f.settings;
  st.path_length = true;
  st.c0_spacing_mm = 3 * f.mu.spacing_mm.minCoeff();  // L does not depend on the spacings: keep it small
  TransgraphBuildOptions opt;
  opt.progress = opt.verbose = false;
  RenderRequest req;
  req.want_L = true;
  std::mt19937_64 rng(3);
  for (const std::string integrator : {"trilinear", "exact"}) {
    st.integrator = integrator;
    const Transgraph tg = build_transgraph(f.mu, {f.imager}, st, opt);
    const TransgraphRenderer r(tg);
    std::unique_ptr<Renderer> ref;
    if (integrator == "exact")
      ref = std::make_unique<ExactCaster>(f.mu);
    else
      ref = std::make_unique<TrilinearIntegrator>(f.mu);
    double worst = 0, Lmax = 0;
    for (int n = 0; n < 3; ++n) {
      const Pose pose = random_pose(rng);
      const Image a = r.render(f.imager, pose, req), b = ref->render(f.imager, pose, req);
      const auto &La = a.channel("L"), &Lb = b.channel("L"), &valid = a.channel("valid");
      for (size_t p = 0; p < La.size(); ++p) {
        ASSERT_EQ(valid[p], 1.0);
        worst = std::max(worst, std::abs(La[p] - Lb[p]));
        Lmax = std::max(Lmax, Lb[p]);
      }
    }
    std::printf("%s: max |L_tg - L_ref| %.3e mm (L up to %.1f mm)\n", integrator.c_str(), worst, Lmax);
    EXPECT_GT(Lmax, 100.0);
    EXPECT_LT(worst, 1e-9 * Lmax);
  }
}

TEST(TransgraphPathLength, WithoutTheChannelLAndMuAirAreRefused) {
  Fixture& f = Fixture::get();
  RenderRequest req;
  req.want_L = true;
  try {
    (void)TransgraphRenderer(f.tg).render(f.imager, Pose{}, req);
    ADD_FAILURE() << "L served without path_length";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("transgraph.path_length"), std::string::npos) << e.what();
  }
  const auto dir = test::scratch_dir();
  write_transgraph(dir / "t.drrtg", f.tg, {f.imager}, f.mu);
  Scene scene;
  scene.file = dir / "s.json";
  scene.imagers = {f.imager};
  scene.render.method = "transgraph";
  scene.render.transgraph = dir / "t.drrtg";
  EXPECT_NO_THROW(make_transgraph_renderer(scene, f.mu));
  for (int which = 0; which < 2; ++which) {
    Scene s = scene;
    if (which == 0)
      s.render.channels = {"U", "L"};
    else
      s.mu_air_per_mm = 1e-4;
    try {
      (void)make_transgraph_renderer(s, f.mu);
      ADD_FAILURE() << "accepted";
    } catch (const Error& e) {
      const std::string msg = e.what();
      EXPECT_NE(msg.find((dir / "t.drrtg").string()), std::string::npos) << msg;
      EXPECT_NE(msg.find(which == 0 ? "\"L\"" : "mu_air_per_mm"), std::string::npos) << msg;
      EXPECT_NE(msg.find("transgraph.path_length"), std::string::npos) << msg;
    }
  }
}

TEST(TransgraphTrimming, TrimmedBoxesAreSmallerAndEveryPixelStaysValid) {
  Fixture& f = Fixture::get();
  TransgraphSettings untrimmed = f.settings;
  untrimmed.trim_to_detector = false;
  const int64_t n_trim = plan_transgraph(f.mu, f.imager, f.settings).sample_count;
  const int64_t n_full = plan_transgraph(f.mu, f.imager, untrimmed).sample_count;
  std::printf("samples: %lld trimmed, %lld untrimmed\n", (long long)n_trim, (long long)n_full);
  EXPECT_LE(n_trim, n_full);
  // Every pixel valid at the 64 corners of the pose range.
  const TransgraphRenderer r(f.tg);
  for (int c = 0; c < 64; ++c) {
    Pose pose;
    for (int n = 0; n < 6; ++n) pose.values[size_t(n)] = (c >> n) & 1 ? 5.0 : -5.0;
    const Image img = r.render(f.imager, pose, {});
    for (double v : img.channel("valid")) ASSERT_EQ(v, 1.0) << pose.to_string();
  }
}

}  // namespace
}  // namespace drrlab
