// Tests of the Transgraph's float32 lookup (reference/transgraph/fast_lookup.h, render.precision "float32"):
// agreement with the float64 path for every value type, both of its paths (block and general),
// masked tails, the stiff cases (axis-parallel rays, rays parallel to C0 and C1, a source inside the
// support box, rays grazing it, poses outside the range), the support box's silhouettes that let blocks
// skip the per-pixel box test, determinism and the scene setting.
// The float64 path is the reference here: its own accuracy is tested in transgraph_test.cpp.
#include <gtest/gtest.h>
#include <tbb/global_control.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <random>
#include <string>
#include <vector>

#include "core/error.h"
#include "core/phantom.h"
#include "core/scene.h"
#include "pipeline/pipeline.h"
#include "reference/transgraph/fast_lookup.h"
#include "reference/transgraph/transgraph.h"
#include "tests/test_util.h"

namespace drrlab {
namespace {

// A voxelised phantom, an imager of odd size (masked tails in every row) and its Transgraph in the
// three value types (offset-major, the layout the kernel reads).
struct FastFixture {
  Volume mu;
  Imager imager;
  TransgraphSettings settings;
  Transgraph tg;
  std::vector<TransgraphTable> tables;  // float32, float16, quantised16
  static FastFixture& get() {
    static FastFixture f;
    return f;
  }
  FastFixture() {
    mu = voxelize(test::transgraph_test_phantom(), {40, 36, 44}, Vec3(-75, -70, -80), Vec3(75, 70, 80), 2);
    // 101 columns (odd): column 50 is exactly on the central ray (axis-parallel in x).
    imager = test::transgraph_test_imager(101, 77, 3.0);
    settings.pose_range = {{-5, 5}, {-5, 5}, {-5, 5}, {-5, 5}, {-5, 5}, {-5, 5}};
    settings.value_type = "float32";
    TransgraphBuildOptions opt;
    opt.progress = false;
    tg = build_transgraph(mu, {imager}, settings, opt);
    tables.push_back(tg.tables[0]);
    for (auto type : {TransgraphValueType::kFloat16, TransgraphValueType::kQuantised16})
      tables.push_back(
          relayout_transgraph(convert_transgraph_values(tg.tables[0], type), TransgraphLayout::kOffsetMajor));
  }
};

using test::random_euler_pose;  // every value uniform in [-half_range, half_range] (tests/test_util.h)

struct Agreement {
  double max_rel = 0;      // max |U32 - U64| / range of U64 over pixels valid in both
  int64_t valid_diff = 0;  // pixels valid in one path only
  int64_t pixels = 0, valid_both = 0;
};

// Renders with both precisions and compares; every channel must be finite and invalid pixels 0.
Agreement compare_precisions(const TransgraphRenderer& r64, const TransgraphRenderer& r32,
                             const TransgraphTable& tb, const Imager& im, const Pose& pose) {
  RenderRequest req;
  const Image a = r32.render_table(tb, im, pose, req), b = r64.render_table(tb, im, pose, req);
  const auto &Ua = a.channel("U"), &Ub = b.channel("U"), &va = a.channel("valid"), &vb = b.channel("valid");
  double lo = 0, hi = 0;
  for (double x : Ub) lo = std::min(lo, x), hi = std::max(hi, x);
  Agreement g;
  g.pixels = static_cast<int64_t>(Ua.size());
  for (size_t p = 0; p < Ua.size(); ++p) {
    EXPECT_TRUE(std::isfinite(Ua[p]) && std::isfinite(va[p])) << p;
    EXPECT_TRUE(va[p] == 0.0 || va[p] == 1.0) << p;
    if (va[p] == 0.0) {
      EXPECT_EQ(Ua[p], 0.0) << p;
    }
    if ((va[p] > 0.5) != (vb[p] > 0.5)) {
      ++g.valid_diff;
    } else if (va[p] > 0.5) {
      ++g.valid_both;
      if (hi > lo) g.max_rel = std::max(g.max_rel, std::abs(Ua[p] - Ub[p]) / (hi - lo));
    }
  }
  return g;
}

// A Transgraph renderer with render.precision "float32".
struct Float32Renderer : TransgraphRenderer {
  explicit Float32Renderer(const Transgraph& tg) : TransgraphRenderer(tg) { set_float32(true); }
};

TEST(TransgraphFast, MatchesTheFloat64PathForEveryValueType) {
  FastFixture& f = FastFixture::get();
  const TransgraphRenderer r64(f.tg);
  const char* names[3] = {"float32", "float16", "quantised16"};
  for (size_t t = 0; t < f.tables.size(); ++t) {
    const Float32Renderer r32(f.tg);
    std::mt19937_64 rng(11 + t);
    Agreement worst;
    for (int n = 0; n < 14; ++n) {
      // 12 poses inside the range, 2 outside it (invalid pixels).
      const Agreement g =
          compare_precisions(r64, r32, f.tables[t], f.imager, random_euler_pose(rng, n < 12 ? 5.0 : 12.0));
      worst.max_rel = std::max(worst.max_rel, g.max_rel);
      worst.valid_diff += g.valid_diff;
      worst.pixels += g.pixels;
      worst.valid_both += g.valid_both;
    }
    std::printf(
        "%-12s max |U32 - U64| %.2e of range, valid differs at %lld of %lld pixels; blocks %lld by the "
        "block path, %lld general, %lld pixels handed back\n",
        names[t], worst.max_rel, (long long)worst.valid_diff, (long long)worst.pixels,
        (long long)r32.fast_counts().block, (long long)r32.fast_counts().general,
        (long long)r32.fast_counts().handed_back);
    EXPECT_LT(worst.max_rel, 2e-5) << names[t];
    EXPECT_LE(worst.valid_diff, worst.pixels / 1000) << names[t];  // region borders only
    EXPECT_GT(worst.valid_both, worst.pixels / 2) << names[t];
    if (tgfast::available()) {
      EXPECT_GT(r32.fast_counts().block + r32.fast_counts().general, 0) << names[t];
      EXPECT_GT(r32.fast_counts().block, 0) << names[t];  // the block path serves most blocks
    }
  }
}

// Rows that are not along the C0 axes (the detector turned 30 degrees about the beam) cross several C0
// rows per block of 16 pixels: the general path serves them, and agrees as well.
TEST(TransgraphFast, TheGeneralPathServesTiltedRowsAndAgrees) {
  FastFixture& f = FastFixture::get();
  Imager tilted = f.imager;
  const double c = std::cos(30 * M_PI / 180), s = std::sin(30 * M_PI / 180);
  tilted.u_w = Vec3(c, s, 0);
  tilted.v_w = Vec3(-s, c, 0);
  tilted.du_mm = tilted.dv_mm = 2.0;
  const TransgraphRenderer r64(f.tg);
  for (size_t t = 0; t < f.tables.size(); ++t) {
    const Float32Renderer r32(f.tg);
    std::mt19937_64 rng(3);
    for (int n = 0; n < 4; ++n) {
      const Agreement g = compare_precisions(r64, r32, f.tables[t], tilted, random_euler_pose(rng, 3.0));
      EXPECT_LT(g.max_rel, 2e-5) << t;
      EXPECT_LE(g.valid_diff, g.pixels / 500) << t;
    }
    if (tgfast::available()) {
      EXPECT_GT(r32.fast_counts().general, 0) << t;
    }
  }
}

// Image sizes that leave partial blocks of 16 in every row, and single pixels.
TEST(TransgraphFast, OddSizesAndMaskedTails) {
  FastFixture& f = FastFixture::get();
  const TransgraphRenderer r64(f.tg);
  const Float32Renderer r32(f.tg);
  for (auto [cols, rows] :
       {std::pair{37, 23}, std::pair{1, 1}, std::pair{17, 1}, std::pair{16, 3}, std::pair{300, 2}}) {
    Imager im = f.imager;
    im.cols = cols, im.rows = rows;
    im.du_mm = im.dv_mm = 300.0 / std::max(cols, rows);
    const Agreement g = compare_precisions(r64, r32, f.tables[1], im, Pose{});
    EXPECT_LT(g.max_rel, 2e-5) << cols << "x" << rows;
    EXPECT_EQ(g.valid_diff, 0) << cols << "x" << rows;
  }
}

// Stiff cases: the central column is exactly parallel to an index axis of the volume (1 / 0 in the
// support-box test); rays exactly in a plane z = 0 are parallel to C0 and C1 (invalid); rays grazing the
// support box (undecidable in float: handed back to the float64 code); a source inside the volume
// (partial segments: invalid, as in float64).
TEST(TransgraphFast, StiffGeometries) {
  FastFixture& f = FastFixture::get();
  const TransgraphRenderer r64(f.tg);
  const TransgraphTable& tb = f.tables[1];
  {  // axis-parallel: column 50 of 101 at x = 0
    const Float32Renderer r32(f.tg);
    const Agreement g = compare_precisions(r64, r32, tb, f.imager, Pose{});
    EXPECT_LT(g.max_rel, 2e-5);
    EXPECT_EQ(g.valid_diff, 0);
    if (tgfast::available()) {
      EXPECT_GT(r32.fast_counts().block, 0);
    }
  }
  {  // side view: the middle row lies in the plane z = 0
    Imager side = f.imager;
    side.source_w_mm = Vec3(-1000, 0, 0);
    side.center_w_mm = Vec3(500, 0, 0);
    side.u_w = Vec3::UnitY();
    side.v_w = Vec3::UnitZ();
    side.cols = 33;
    side.rows = 15;
    side.du_mm = side.dv_mm = 4.0;
    const Float32Renderer r32(f.tg);
    const Agreement g = compare_precisions(r64, r32, tb, side, Pose{});
    EXPECT_EQ(g.valid_diff, 0);
    const Image a = r32.render_table(tb, side, Pose{}, RenderRequest{});
    for (int c = 0; c < side.cols; ++c) EXPECT_EQ(a.channel("valid")[size_t(7 * side.cols + c)], 0.0) << c;
  }
  {  // grazing: a wide detector whose rays sweep across the support box's silhouette
    Imager wide = f.imager;
    wide.cols = 160, wide.rows = 40;
    wide.du_mm = wide.dv_mm = 2.5;
    const Float32Renderer r32(f.tg);
    RenderRequest req;
    const Image a = r32.render_table(tb, wide, Pose{}, req), b = r64.render_table(tb, wide, Pose{}, req);
    const Agreement g = compare_precisions(r64, r32, tb, wide, Pose{});
    EXPECT_LT(g.max_rel, 2e-5);
    EXPECT_EQ(g.valid_diff, 0);
    // Misses are exactly 0 and valid in both.
    for (size_t p = 0; p < a.channel("U").size(); ++p)
      if (b.channel("U")[p] == 0.0 && b.channel("valid")[p] == 1.0) {
        EXPECT_EQ(a.channel("valid")[p], 1.0) << p;
      }
  }
  {  // source inside the volume: every pixel is handed back or decided as the float64 path decides
    Imager inside = f.imager;
    inside.source_w_mm = Vec3(0, 0, -10);
    const Float32Renderer r32(f.tg);
    RenderRequest req;
    const Image a = r32.render_table(tb, inside, Pose{}, req), b = r64.render_table(tb, inside, Pose{}, req);
    EXPECT_EQ(a.channel("valid"), b.channel("valid"));
    EXPECT_EQ(a.channel("U"), b.channel("U"));  // all invalid (0) or handed back (float64 values)
  }
}

// The support box's silhouettes (Frame::outer, inner; set_silhouette), against an exact float64 slab
// test of each pixel's line: outside the outer one (widened by a column, as render_row uses it) every line
// misses the box; inside the inner one (narrowed by a column) every segment enters after the source,
// leaves before the pixel and crosses more than 2 e in t. Geometries: an AP view, oblique views, a near
// source; stiff cases: the source inside the box, a detector cutting the box, a source beside the box
// along the detector plane, a degenerate pixel frame.
namespace {

struct SilhouetteCase {
  double xs[3], X0[3], Xu[3], Xv[3];
  int cols, rows;
};

// Source at `src`, detector centre `det`, unit axes u, v (pixel pitch 1.6), in the index frame of the box
// [0, 100]^3 (its support box [-1, n] minus the source).
SilhouetteCase view(const Vec3& src, const Vec3& det, const Vec3& u, const Vec3& v, int cols, int rows) {
  SilhouetteCase c{};
  const double pitch = 1.6;
  const Vec3 p00 = det - (cols - 1) / 2.0 * pitch * u - (rows - 1) / 2.0 * pitch * v;
  for (int a = 0; a < 3; ++a) {
    c.xs[a] = src[a];
    c.X0[a] = p00[a] - src[a];
    c.Xu[a] = pitch * u[a];
    c.Xv[a] = pitch * v[a];
  }
  c.cols = cols, c.rows = rows;
  return c;
}

tgfast::Frame silhouette_frame(const SilhouetteCase& c) {
  tgfast::Frame fr{};
  double lo[3], hi[3];
  for (int a = 0; a < 3; ++a) {
    lo[a] = -1.0 - c.xs[a], hi[a] = 100.0 - c.xs[a];
    fr.box_lo[a] = static_cast<float>(lo[a]);
    fr.box_hi[a] = static_cast<float>(hi[a]);
  }
  tgfast::set_silhouette(fr, lo, hi, c.X0, c.Xu, c.Xv, c.cols, c.rows);
  return fr;
}

// t_in, t_out of the line xs + t X through the support box (float64 slabs, exact bounds); t_in > t_out:
// it misses.
void line_box(const SilhouetteCase& c, const double X[3], double* t_in, double* t_out) {
  *t_in = -INFINITY, *t_out = INFINITY;
  for (int a = 0; a < 3; ++a) {
    const double lo = -1.0 - c.xs[a], hi = 100.0 - c.xs[a];
    if (X[a] == 0) {
      if (!(lo < 0 && hi > 0)) *t_in = INFINITY, *t_out = -INFINITY;
      continue;
    }
    double t0 = lo / X[a], t1 = hi / X[a];
    if (t0 > t1) std::swap(t0, t1);
    *t_in = std::max(*t_in, t0), *t_out = std::min(*t_out, t1);
  }
}

}  // namespace

TEST(TransgraphFast, SilhouettesBoundTheSupportBox) {
  const Vec3 centre(50, 50, 50);
  struct Named {
    const char* name;
    SilhouetteCase c;
  };
  std::vector<Named> views;
  views.push_back({"AP", view(centre + Vec3(0, -1000, 0), centre + Vec3(0, 500, 0), Vec3::UnitX(),
                              -Vec3::UnitZ(), 200, 180)});
  for (const auto& [a, b] : std::vector<std::pair<double, double>>{{0.35, 0.2}, {-0.7, 0.5}, {1.2, -0.9}}) {
    const Eigen::Matrix3d R =
        (Eigen::AngleAxisd(a, Vec3::UnitZ()) * Eigen::AngleAxisd(b, Vec3::UnitX())).toRotationMatrix();
    views.push_back({"oblique", view(centre + R * Vec3(0, -1000, 0), centre + R * Vec3(0, 500, 0),
                                     R * Vec3::UnitX(), R * -Vec3::UnitZ(), 200, 180)});
  }
  // Near source: the box fills most of the detector (magnification about 3).
  views.push_back({"near", view(centre + Vec3(0, -250, 0), centre + Vec3(0, 400, 0), Vec3::UnitX(),
                                -Vec3::UnitZ(), 256, 256)});
  for (const Named& v : views) {
    const tgfast::Frame fr = silhouette_frame(v.c);
    ASSERT_GT(fr.outer.n, 2) << v.name;
    ASSERT_GT(fr.inner.n, 2) << v.name;
    int outside = 0, inside = 0, between = 0;
    for (int row = -3; row < v.c.rows + 3; ++row) {
      double olo, ohi, ilo, ihi;
      tgfast::row_span(fr.outer, row, &olo, &ohi);
      tgfast::row_span(fr.inner, row, &ilo, &ihi);
      for (int col = -3; col < v.c.cols + 3; ++col) {
        double X[3], t_in, t_out;
        for (int a = 0; a < 3; ++a) X[a] = v.c.X0[a] + col * v.c.Xu[a] + row * v.c.Xv[a];
        line_box(v.c, X, &t_in, &t_out);
        if (col < olo - 1 || col > ohi + 1) {
          ++outside;
          EXPECT_LT(t_out, t_in) << v.name << " row " << row << " col " << col;
        } else if (col >= ilo + 1 && col <= ihi - 1) {
          ++inside;
          EXPECT_GT(t_in, 1e-3) << v.name << " row " << row << " col " << col;
          EXPECT_LT(t_out, 1 - 1e-3) << v.name << " row " << row << " col " << col;
          EXPECT_GT(t_out - t_in, 4e-5) << v.name << " row " << row << " col " << col;
        } else {
          ++between;
        }
      }
    }
    EXPECT_GT(outside, 0) << v.name;
    EXPECT_GT(inside, outside / 10) << v.name;
    EXPECT_GT(between, 0) << v.name;  // the per-pixel test still decides the edge
  }
  {  // source inside the box: no silhouette
    SilhouetteCase c = view(centre, centre + Vec3(0, 500, 0), Vec3::UnitX(), -Vec3::UnitZ(), 64, 64);
    const tgfast::Frame fr = silhouette_frame(c);
    EXPECT_EQ(fr.outer.n, 0);
    EXPECT_EQ(fr.inner.n, 0);
  }
  {  // detector cutting the box (pixels inside it): an outer silhouette only
    SilhouetteCase c =
        view(centre + Vec3(0, -1000, 0), centre + Vec3(0, 20, 0), Vec3::UnitX(), -Vec3::UnitZ(), 64, 64);
    const tgfast::Frame fr = silhouette_frame(c);
    EXPECT_GT(fr.outer.n, 2);
    EXPECT_EQ(fr.inner.n, 0);
  }
  {  // source beside the box, level with it along the detector plane (corners at t <= 0): none
    SilhouetteCase c = view(Vec3(-300, 50, 50), Vec3(-300, 1500, 50), Vec3::UnitX(), -Vec3::UnitZ(), 64, 64);
    const tgfast::Frame fr = silhouette_frame(c);
    EXPECT_EQ(fr.outer.n, 0);
    EXPECT_EQ(fr.inner.n, 0);
  }
  {  // degenerate pixel frame (rows parallel to columns): none
    SilhouetteCase c =
        view(centre + Vec3(0, -1000, 0), centre + Vec3(0, 500, 0), Vec3::UnitX(), Vec3::UnitX(), 64, 64);
    const tgfast::Frame fr = silhouette_frame(c);
    EXPECT_EQ(fr.outer.n, 0);
    EXPECT_EQ(fr.inner.n, 0);
  }
}

// Stiff case (quaternion poses): scaling q by 1e-8 or 1e8 leaves the float32 DRR unchanged (R(q / |q|)
// with a scaled norm), and a zero quaternion is refused, not rendered.
TEST(TransgraphFast, QuaternionScaleDoesNotChangeTheImageAndZeroIsRefused) {
  FastFixture& f = FastFixture::get();
  const Float32Renderer r32(f.tg);
  auto pose_at = [](double scale) {
    Pose p;
    p.parameterization = PoseParameterization::Quaternion;
    p.values = {1.5, -2.0, 0.5, 0.999 * scale, 0.02 * scale, -0.01 * scale, 0.015 * scale};
    return p;
  };
  const Image ref = r32.render_table(f.tables[1], f.imager, pose_at(1.0), RenderRequest{});
  double lo = 0, hi = 0;
  for (double x : ref.channel("U")) lo = std::min(lo, x), hi = std::max(hi, x);
  ASSERT_GT(hi, lo);
  for (const double scale : {1e-8, 1e8}) {
    const Image a = r32.render_table(f.tables[1], f.imager, pose_at(scale), RenderRequest{});
    EXPECT_EQ(a.channel("valid"), ref.channel("valid")) << scale;
    double worst = 0;
    for (size_t p = 0; p < a.channel("U").size(); ++p)
      worst = std::max(worst, std::abs(a.channel("U")[p] - ref.channel("U")[p]));
    EXPECT_LT(worst, 1e-6 * (hi - lo)) << scale;
  }
  EXPECT_THROW((void)r32.render_table(f.tables[1], f.imager, pose_at(0.0), RenderRequest{}), Error);
}

// L and derivative channels are not the kernel's: such requests run the float64 path, bit for bit.
TEST(TransgraphFast, DerivativeRequestsKeepTheFloat64Path) {
  FastFixture& f = FastFixture::get();
  const TransgraphRenderer r64(f.tg);
  const Float32Renderer r32(f.tg);
  RenderRequest req;
  req.derivatives = true;
  std::mt19937_64 rng(8);
  const Pose pose = random_euler_pose(rng, 4.0);
  for (const auto& tb : f.tables) {
    const Image a = r32.render_table(tb, f.imager, pose, req), b = r64.render_table(tb, f.imager, pose, req);
    EXPECT_EQ(a.names, b.names);
    EXPECT_EQ(a.channels, b.channels);
  }
  EXPECT_EQ(r32.fast_counts().block + r32.fast_counts().general, 0);
}

TEST(TransgraphFast, ThreadCountDoesNotChangeTheImage) {
  FastFixture& f = FastFixture::get();
  const Float32Renderer r32(f.tg);
  std::mt19937_64 rng(21);
  const Pose pose = random_euler_pose(rng, 5.0);
  Image one;
  {
    tbb::global_control gc(tbb::global_control::max_allowed_parallelism, 1);
    one = r32.render_table(f.tables[1], f.imager, pose, RenderRequest{});
  }
  const Image all = r32.render_table(f.tables[1], f.imager, pose, RenderRequest{});
  EXPECT_EQ(one.channels, all.channels);
}

// Without AVX-512 (or with the kernel switched off, as here) the float32 request renders with the
// float64 code: the same image.
TEST(TransgraphFast, WithoutTheKernelFloat32IsTheFloat64Path) {
  FastFixture& f = FastFixture::get();
  const TransgraphRenderer r64(f.tg);
  Float32Renderer r32(f.tg);
  r32.set_simd(false);
  const Image a = r32.render_table(f.tables[1], f.imager, Pose{}, RenderRequest{});
  const Image b = r64.render_table(f.tables[1], f.imager, Pose{}, RenderRequest{});
  EXPECT_EQ(a.channels, b.channels);
  EXPECT_EQ(r32.fast_counts().block + r32.fast_counts().general, 0);
}

// The scene's render.precision reaches the renderer (make_renderer on a written Transgraph file).
TEST(TransgraphFast, SceneSettingSelectsTheKernel) {
  FastFixture& f = FastFixture::get();
  const auto dir = test::scratch_dir();
  Transgraph tg16 = f.tg;
  tg16.tables = {f.tables[1]};
  tg16.settings.value_type = "float16";
  write_transgraph(dir / "phantom.tg", tg16, {f.imager}, f.mu);
  const Transgraph loaded = read_transgraph(dir / "phantom.tg");
  SceneData data;
  data.mu = f.mu;
  nlohmann::json j = {
      {"scene", "drrlab-1"},
      {"volume", {{"file", "unused.nii"}}},
      {"imagers", nlohmann::json::array({{{"name", "ap"},
                                          {"source", {0, 0, -1000}},
                                          {"detector",
                                           {{"center", {0, 0, 500}},
                                            {"u", {1, 0, 0}},
                                            {"v", {0, 1, 0}},
                                            {"pixels", {101, 77}},
                                            {"spacing", {3.0, 3.0}}}}}})},
      {"poses", nlohmann::json::array({{{"parameterization", "euler"}, {"values", {1, -2, 0.5, 2, -1, 3}}}})},
      {"render",
       {{"method", "transgraph"}, {"transgraph", (dir / "phantom.tg").string()}, {"precision", "float32"}}},
      {"output", {{"path", (dir / "out.exr").string()}}}};
  const Scene scene = parse_scene(j, dir / "scene.json");
  const auto renderer = make_renderer(scene, data);
  const Image a = renderer->render(scene.imagers[0], scene.poses[0], RenderRequest{});
  const Float32Renderer r32(loaded);
  const Image b = r32.render(scene.imagers[0], scene.poses[0], RenderRequest{});
  EXPECT_EQ(a.channels, b.channels);
  j["render"]["precision"] = "float64";
  const Scene scene64 = parse_scene(j, dir / "scene.json");
  const Image c = make_renderer(scene64, data)->render(scene64.imagers[0], scene64.poses[0], RenderRequest{});
  const Image d = TransgraphRenderer(loaded).render(scene64.imagers[0], scene64.poses[0], RenderRequest{});
  EXPECT_EQ(c.channels, d.channels);
}

}  // namespace
}  // namespace drrlab
