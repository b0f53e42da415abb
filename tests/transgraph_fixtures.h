// Shared fixtures of the Transgraph tests (transgraph_test.cpp, transgraph_file_test.cpp,
// transgraph_layout_test.cpp): a hand-made table, the end-to-end phantom scene, the shard scene
// and the render comparisons.
#pragma once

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

#include "core/error.h"
#include "core/gradient_check.h"
#include "core/image.h"
#include "core/phantom.h"
#include "core/scene.h"
#include "pipeline/pipeline.h"
#include "reference/exact_caster.h"
#include "reference/transgraph/transgraph.h"
#include "reference/trilinear.h"
#include "tests/test_util.h"

namespace drrlab::transgraph_fixtures {

// A hand-made 4 x 3 C0 grid whose sub-arrays have different (a, b) ranges, filled with f. Separable:
// the (a) range depends on the column only and the (b) range on the row only, each shifting
// monotonically (as the planner's; layout offset-major needs it).
template <class F>
inline TransgraphTable small_table(F f, bool separable = false) {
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

inline double multilinear(double s, double t, double a, double b) {
  return 1.0 + 0.3 * s - 0.2 * t + 2.0 * a + 1.5 * b + 0.1 * s * t - 0.7 * s * a + 0.4 * t * b + 3.0 * a * b +
         0.05 * s * t * a - 0.2 * s * a * b + 0.6 * s * t * a * b;
}

// 2000 random lines (s, t, a, b) over the hand-made table's C0 cells and (a, b) ranges, the same
// for every caller; f(s, t, a, b) says whether it checked the line. Returns how many it checked.
template <class F>
inline int for_random_small_table_rays(F f) {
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

// Inside the pose range: every value uniform in [-5, 5] (tests/test_util.h).
inline Pose random_pose(std::mt19937_64& rng) { return test::random_euler_pose(rng, 5.0); }

// Distributed builds: shards and merge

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
    const Imager ap =
        test::ap_imager(24, 20, 3.0, 500.0, 800.0);  // source (0, -500, 0), detector (0, 300, 0)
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

using test::expect_error;  // one one-line drrlab::Error containing every needle (tests/test_util.h)

// A loaded (merged) Transgraph renders, all channels and derivatives, exactly like the
// single-machine build it must equal.
inline void expect_renders_like(const Transgraph& loaded, const Transgraph& single,
                                const std::vector<Imager>& imagers) {
  RenderRequest req;
  req.derivatives = true;
  Pose pose;
  pose.values = {1, -1, 0.5, 2, -1, 1};
  for (const auto& im : imagers)
    EXPECT_EQ(TransgraphRenderer(loaded).render(im, pose, req).channels,
              TransgraphRenderer(single).render(im, pose, req).channels);
}

// The fixture's Transgraph in another value type (converted from its float32 values: the same
// as building it with that value_type, which the shard test checks).
inline Transgraph converted(const Transgraph& tg, TransgraphValueType type) {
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

// Layouts, path length, version-1 files

// Two layouts of the fixture's table render identically (U, derivatives, valid) at random poses.
inline void expect_same_renders(Fixture& f, const TransgraphTable& x, const TransgraphTable& y,
                                uint64_t seed) {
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
inline void expect_same_interpolation(const TransgraphTable& x, const TransgraphTable& y) {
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

}  // namespace drrlab::transgraph_fixtures
