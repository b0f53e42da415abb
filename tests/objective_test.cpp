// Tests of the registration loop (src/registration/objective.h): the multi-view objective's pose
// gradient for every metric against Richardson differences through the trilinear renderer (the issue's
// 1e-6), its least-squares Jacobian, the pyramid's binned views (geometry and values), pixels the renderer
// marks invalid left out, poses it does not cover refused, and two-view registrations from displaced
// starts with every optimizer, the measured images made by another renderer (the exact caster).
#include "registration/objective.h"

#include <gtest/gtest.h>

#include <cmath>

#include "core/error.h"
#include "core/gradient_check.h"
#include "reference/exact_caster.h"
#include "reference/trilinear.h"
#include "tests/test_util.h"

namespace drrlab::registration {
namespace {

// A smooth, asymmetric 24^3 volume (4 mm voxels) around the origin: blobs of several sizes.
Volume blob_volume() {
  const int64_t n = 24;
  Volume v;
  v.dims = {n, n, n};
  v.spacing_mm = Vec3(4, 4, 4);
  v.origin_mm = Vec3::Constant(-46);
  v.data.resize(static_cast<size_t>(n * n * n));
  for (int64_t k = 0; k < n; ++k)
    for (int64_t j = 0; j < n; ++j)
      for (int64_t i = 0; i < n; ++i) {
        const double dx = i - 11.0, dy = j - 12.5, dz = k - 12.0;
        v.data[static_cast<size_t>(i + n * (j + n * k))] = static_cast<float>(
            0.02 * std::exp(-(dx * dx + dy * dy + dz * dz) / 30.0) +
            0.015 * std::exp(-((dx - 5) * (dx - 5) + (dz + 2) * (dz + 2) + dy * dy) / 6.0) +
            0.01 * std::exp(-((dx + 3) * (dx + 3) + (dy - 4) * (dy - 4) + (dz - 5) * (dz - 5)) / 4.0));
      }
  return v;
}

// The AP view and a lateral one (looking along +x), both seeing the volume's middle.
std::vector<Imager> two_imagers(int n, double spacing_mm) {
  Imager ap = test::ap_imager(n, n, spacing_mm);
  Imager lat = ap;
  lat.name = "lat";
  lat.source_w_mm = Vec3(-1000, 0, 0);
  lat.center_w_mm = Vec3(500, 0, 0);
  lat.u_w = Vec3(0, 1, 0);
  lat.v_w = Vec3(0, 0, -1);
  return {ap, lat};
}

std::vector<MeasuredView> views_at(const Renderer& r, const std::vector<Imager>& imagers, const Pose& truth) {
  std::vector<MeasuredView> views;
  for (const Imager& im : imagers) {
    MeasuredView v;
    v.imager = im;
    v.measured = r.render(im, truth, {}).channel("U");
    v.what = im.name + ".exr";
    views.push_back(v);
  }
  return views;
}

MetricOptions metric(MetricKind k, int window = 7) {
  MetricOptions o;
  o.kind = k;
  o.window = window;
  return o;
}

TEST(Objective, PoseGradientOfEveryMetricMatchesRichardsonWithinOnePpm) {
  const Volume v = blob_volume();
  const TrilinearIntegrator tri(v);
  const auto imagers = two_imagers(32, 2.0);
  auto views = views_at(tri, imagers, test::euler_pose({1.0, 0.5, -1.0, 2.0, -1.0, 3.0}));
  views[0].weight = 2.0, views[1].weight = 0.5;
  views[1].mask.assign(views[1].measured.size(), 1);
  for (int r = 0; r < 10; ++r)
    for (int c = 0; c < 12; ++c) views[1].mask[static_cast<size_t>(r) * 32 + c] = 0;  // a region left out
  const std::vector<double> x0 = {0.3, -0.4, 0.2, 0.5, 0.8, -0.6};
  for (MetricKind kind : {MetricKind::kNC, MetricKind::kSLNC, MetricKind::kVLNC, MetricKind::kGC}) {
    PoseObjective obj(tri, views, metric(kind), Vec3::Zero());
    double c = 0;
    std::vector<double> g(6);
    ASSERT_TRUE(obj.cost(x0.data(), &c, g.data()));
    EXPECT_EQ(obj.evaluations(), 1);
    EXPECT_EQ(obj.gradient_evaluations(), 1);
    auto f = [&](const std::vector<double>& x) {
      double cc = 0;
      EXPECT_TRUE(obj.cost(x.data(), &cc, nullptr));
      return cc;
    };
    GradientCheckOptions o;
    o.label = to_string(kind) + ", two weighted views, trilinear";
    o.names = {"tx", "ty", "tz", "rx", "ry", "rz"};
    const auto report = check_scalar_gradient(f, x0, std::vector<double>(6, 1e-3), g, o);
    for (size_t k = 0; k < 6; ++k) EXPECT_LT(report.param(k).rel_rms, 1e-6) << report.to_string();
    EXPECT_EQ(obj.gradient_evaluations(), 1);  // value-only evaluations render no derivative channel
    EXPECT_GT(obj.evaluations(), 1);
  }
}

TEST(Objective, LeastSquaresFormIsOnePlusTheCostWithARichardsonJacobian) {
  const Volume v = blob_volume();
  const TrilinearIntegrator tri(v);
  const auto imagers = two_imagers(24, 2.5);
  auto views = views_at(tri, imagers, test::euler_pose({1.0, 0.5, -1.0, 2.0, -1.0, 3.0}));
  views[1].weight = 3.0;
  const std::vector<double> x0 = {0.3, -0.4, 0.2, 0.5, 0.8, -0.6};
  for (MetricKind kind : {MetricKind::kNC, MetricKind::kGC}) {
    PoseObjective obj(tri, views, metric(kind), Vec3::Zero());
    const int64_t m = obj.residual_count();
    std::vector<double> r(static_cast<size_t>(m)), J(static_cast<size_t>(m) * 6);
    ASSERT_TRUE(obj.residuals(x0.data(), r.data(), J.data()));
    double half = 0, c = 0;
    for (double e : r) half += 0.5 * e * e;
    ASSERT_TRUE(obj.cost(x0.data(), &c, nullptr));
    EXPECT_NEAR(half, 1.0 + c, 1e-12) << to_string(kind);
    std::vector<std::vector<double>> analytic(6, std::vector<double>(static_cast<size_t>(m)));
    for (int64_t i = 0; i < m; ++i)
      for (int k = 0; k < 6; ++k) analytic[k][static_cast<size_t>(i)] = J[static_cast<size_t>(i * 6 + k)];
    auto f = [&](const std::vector<double>& x) {
      std::vector<double> out(static_cast<size_t>(m));
      EXPECT_TRUE(obj.residuals(x.data(), out.data(), nullptr));
      return out;
    };
    GradientCheckOptions o;
    o.label = to_string(kind) + " residuals";
    const auto report = check_gradient(f, x0, std::vector<double>(6, 1e-3), analytic, o);
    for (size_t k = 0; k < 6; ++k) EXPECT_LT(report.param(k).rel_rms, 1e-6) << report.to_string();
  }
}

TEST(Objective, BinnedViewsAverageBlocksAndCentreTheirPixelsOnThem) {
  MeasuredView v;
  v.imager = test::ap_imager(7, 5, 1.5);  // odd sizes: the last column and row of blocks are dropped
  v.measured.resize(35);
  for (size_t p = 0; p < 35; ++p) v.measured[p] = static_cast<double>(p * p % 11);
  v.mask.assign(35, 1);
  v.mask[7 * 2 + 3] = 0;  // pixel (3, 2): block (1, 1) is then left out
  const MeasuredView b = bin_view(v, 2);
  ASSERT_EQ(b.imager.cols, 3);
  ASSERT_EQ(b.imager.rows, 2);
  EXPECT_EQ(b.imager.du_mm, 3.0);
  for (int R = 0; R < 2; ++R)
    for (int C = 0; C < 3; ++C) {
      Vec3 centre = Vec3::Zero();
      double mean = 0;
      for (int r = 2 * R; r < 2 * R + 2; ++r)
        for (int c = 2 * C; c < 2 * C + 2; ++c) {
          centre += 0.25 * v.imager.pixel_center_w(c, r);
          mean += 0.25 * v.measured[static_cast<size_t>(r) * 7 + c];
        }
      EXPECT_LT((b.imager.pixel_center_w(C, R) - centre).norm(), 1e-12) << C << ", " << R;
      EXPECT_NEAR(b.measured[static_cast<size_t>(R) * 3 + C], mean, 1e-12);
      EXPECT_EQ(b.mask[static_cast<size_t>(R) * 3 + C], (C == 1 && R == 1) ? 0 : 1);
    }
  EXPECT_EQ(bin_view(v, 1).measured, v.measured);
  test::expect_error([&] { bin_view(v, 8); }, {"registration.pyramid", "no pixel"});
}

// The trilinear renderer with a "valid" channel that marks a corner invalid, and a pose range.
class ValidCornerRenderer : public Renderer {
 public:
  explicit ValidCornerRenderer(const Volume& v) : tri_(v) {}
  std::string method() const override { return "valid-corner"; }
  void render_into(const Imager& im, const Pose& pose, const RenderRequest& req, Image& out,
                   RenderStats* stats) const override {
    tri_.render_into(im, pose, req, out, stats);
    auto& valid = out.add_channel("valid", 1.0);
    for (int r = 0; r < im.rows / 3; ++r)
      for (int c = 0; c < im.cols / 3; ++c) valid[static_cast<size_t>(r) * im.cols + c] = 0.0;
  }
  bool covers_pose(const Pose& pose, std::string* why) const override {
    if (std::abs(pose.values[0]) <= 5) return true;
    if (why) *why = "tx outside [-5, 5]";
    return false;
  }

 private:
  TrilinearIntegrator tri_;
};

TEST(Objective, InvalidPixelsAreLeftOutAndUncoveredPosesRefused) {
  const Volume v = blob_volume();
  const ValidCornerRenderer renderer(v);
  const TrilinearIntegrator tri(v);
  const auto imagers = two_imagers(30, 2.0);
  const auto views = views_at(tri, imagers, test::euler_pose({1.0, 0.5, -1.0, 2.0, -1.0, 3.0}));
  const std::vector<double> x0 = {0.3, -0.4, 0.2, 0.5, 0.8, -0.6};
  PoseObjective obj(renderer, views, metric(MetricKind::kSLNC), Vec3::Zero());
  double c = 0;
  ASSERT_TRUE(obj.cost(x0.data(), &c, nullptr));
  // The same as the metric with the corner masked out by hand.
  double expected = 0;
  for (const MeasuredView& view : views) {
    std::vector<uint8_t> mask(view.measured.size(), 1);
    for (int r = 0; r < 10; ++r)
      for (int col = 0; col < 10; ++col) mask[static_cast<size_t>(r) * 30 + col] = 0;
    const Similarity s(metric(MetricKind::kSLNC), view.measured, 30, 30, mask);
    expected -= 0.5 * s.evaluate(tri.render(view.imager, obj.pose(x0.data()), {}).channel("U"));
  }
  EXPECT_NEAR(c, expected, 1e-14);
  const std::vector<double> outside = {6.0, 0, 0, 0, 0, 0};
  EXPECT_FALSE(obj.cost(outside.data(), &c, nullptr));
  RegistrationSettings s;
  test::expect_error(
      [&] {
        register_views(renderer, true, views, test::euler_pose({7, 0, 0, 0, 0, 0}), s);
      },
      {"poses[0]", "tx outside"});
}

struct Case {
  OptimizerKind optimizer;
  MetricKind metric;
};

TEST(Objective, TwoViewRegistrationRecoversThePoseWithEveryOptimizer) {
  // Measured images from the fixed-step sampler at 1/20 voxel (another renderer of the trilinear model)
  // at a truth pose; the loop renders with the trilinear integrator from a start 4 mm / 3 deg away. With
  // the exact caster's voxel boxes instead, the optimum itself moves (by 0.35 mm at the corners for NC,
  // 1 mm for VLNC, with these 4 mm voxels): TwoViewRegistrationAgainstTheExactCasterShowsTheModelError.
  const Volume v = blob_volume();
  const TrilinearIntegrator tri(v);
  const FixedStepSampler sampled(v, 0.05);
  const auto imagers = two_imagers(40, 2.0);
  const Pose truth = test::euler_pose({2.0, -1.0, 1.5, 2.0, -1.5, 1.0});
  const auto views = views_at(sampled, imagers, truth);
  const Pose start = test::euler_pose({4.0, -3.5, 4.0, 4.0, 1.5, -1.0});
  double best_nc = 0;
  std::vector<std::pair<std::string, double>> nc_costs;
  for (const Case& k :
       {Case{OptimizerKind::kBFGS, MetricKind::kNC}, Case{OptimizerKind::kLBFGS, MetricKind::kNC},
        Case{OptimizerKind::kNelderMead, MetricKind::kNC},
        Case{OptimizerKind::kLevenbergMarquardt, MetricKind::kNC},
        Case{OptimizerKind::kBFGS, MetricKind::kGC}, Case{OptimizerKind::kBFGS, MetricKind::kSLNC},
        Case{OptimizerKind::kBFGS, MetricKind::kVLNC}}) {
    RegistrationSettings s;
    s.optimizer = k.optimizer;
    s.metric = metric(k.metric, 7);
    s.max_evaluations = 300;
    s.pyramid = {2, 1};
    const RegistrationResult r = register_views(tri, true, views, start, s);
    const std::string label = to_string(k.optimizer) + " " + to_string(k.metric);
    for (const auto& l : r.levels)
      std::printf("  level %d: %s, %d evaluations, %d iterations, cost %.8f (%s)\n", l.binning,
                  l.summary.termination.c_str(), l.summary.evaluations, l.summary.iterations,
                  l.summary.final_cost, l.summary.detail.c_str());
    EXPECT_TRUE(r.ok()) << label << ": " << r.termination;
    // The displacement of the corners of a 40 mm cube about the centre.
    double worst = 0;
    const auto Tr = r.pose.T_ct_w(), Tt = truth.T_ct_w();
    for (double a : {-20.0, 20.0})
      for (double b : {-20.0, 20.0})
        for (double c : {-20.0, 20.0})
          worst = std::max(worst, (Tr * Vec3(a, b, c) - Tt * Vec3(a, b, c)).norm());
    std::printf("%-28s %-16s cost %.8f evaluations %3d gradient %3d worst corner error %.4f mm\n",
                label.c_str(), r.termination.c_str(), r.final_cost, r.evaluations, r.gradient_evaluations,
                worst);
    EXPECT_LT(worst, 0.1) << label;
    EXPECT_LE(r.evaluations, s.max_evaluations) << label;
    if (k.optimizer == OptimizerKind::kNelderMead) {
      EXPECT_EQ(r.gradient_evaluations, 0);
    }
    if (k.metric == MetricKind::kNC) {
      best_nc = std::min(best_nc, r.final_cost);
      nc_costs.push_back({label, r.final_cost});
    }
  }
  // Every optimizer reaches the same NC optimum (its cost is flat: 1e-6 is about 0.1 mm here).
  for (const auto& [label, cost] : nc_costs) EXPECT_LT(cost - best_nc, 2e-6) << label;
}

TEST(Objective, TwoViewRegistrationAgainstTheExactCasterShowsTheModelError) {
  // The exact caster's piecewise-constant voxels against the trilinear model: every optimizer converges
  // to the same optimum of a metric, which is off the truth by the model's difference (printed).
  const Volume v = blob_volume();
  const TrilinearIntegrator tri(v);
  const ExactCaster exact(v);
  const auto imagers = two_imagers(40, 2.0);
  const Pose truth = test::euler_pose({2.0, -1.0, 1.5, 2.0, -1.5, 1.0});
  const auto views = views_at(exact, imagers, truth);
  const Pose start = test::euler_pose({4.0, -3.5, 4.0, 4.0, 1.5, -1.0});
  std::vector<Pose> ends;
  for (OptimizerKind o : {OptimizerKind::kBFGS, OptimizerKind::kLevenbergMarquardt}) {
    RegistrationSettings s;
    s.optimizer = o;
    s.metric = metric(MetricKind::kNC);
    const RegistrationResult r = register_views(tri, true, views, start, s);
    ASSERT_TRUE(r.ok()) << r.termination;
    ends.push_back(r.pose);
  }
  double model = 0, between = 0;
  for (double a : {-20.0, 20.0})
    for (double b : {-20.0, 20.0})
      for (double c : {-20.0, 20.0}) {
        const Vec3 p(a, b, c);
        model = std::max(model, (ends[1].T_ct_w() * p - truth.T_ct_w() * p).norm());
        between = std::max(between, (ends[0].T_ct_w() * p - ends[1].T_ct_w() * p).norm());
      }
  std::printf(
      "exact-caster images, trilinear DRRs, NC: optimum %.3f mm from the truth, bfgs %.3f mm from lm\n",
      model, between);
  EXPECT_LT(model, 0.6);
  EXPECT_LT(between, 0.15);
}

TEST(Objective, QuaternionStartPosesComeBackAsQuaternionsAboutTheSameCentre) {
  const Volume v = blob_volume();
  const TrilinearIntegrator tri(v);
  const auto imagers = two_imagers(32, 2.5);
  const Pose truth = test::euler_pose({1.0, -1.0, 0.5, 1.0, -1.0, 2.0}, Vec3(5, -3, 2));
  const auto views = views_at(tri, imagers, truth);
  const Pose start_e = test::euler_pose({2.0, 0.0, 1.5, 0.0, 0.0, 0.0}, Vec3(5, -3, 2));
  const Pose start = reparameterize(start_e, PoseParameterization::Quaternion, start_e.center_w_mm);
  RegistrationSettings s;
  s.metric = metric(MetricKind::kNC);
  const RegistrationResult r = register_views(tri, true, views, start, s);
  ASSERT_TRUE(r.ok()) << r.termination;
  EXPECT_EQ(r.pose.parameterization, PoseParameterization::Quaternion);
  EXPECT_EQ(r.pose.center_w_mm, start.center_w_mm);
  EXPECT_LT((r.pose.T_ct_w().matrix() - truth.T_ct_w().matrix()).norm(), 0.05);
}

}  // namespace
}  // namespace drrlab::registration
