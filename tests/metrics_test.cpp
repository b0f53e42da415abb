// Tests of the registration similarity metrics (src/registration/metrics.h, seed 2.2): the invariances
// that define them (NC to a linear intensity change, SLNC to a slowly varying one), flat windows that
// give defined values, their analytic gradients through derivative images against Richardson central
// differences (synthetic images, masks, every metric and window), end to end with the trilinear
// renderer's derivative channels (the 1e-6), and bad input.
#include "registration/metrics.h"

#include <gtest/gtest.h>

#include <cmath>
#include <random>

#include "core/error.h"
#include "core/gradient_check.h"
#include "reference/trilinear.h"
#include "tests/test_util.h"

namespace drrlab::registration {
namespace {

constexpr int kW = 40, kH = 32;

// A smooth random image: a few Gaussian blobs on a ramp.
std::vector<double> smooth_image(std::mt19937_64& rng, int w = kW, int h = kH) {
  std::uniform_real_distribution<double> u(0, 1);
  std::vector<double> img(static_cast<size_t>(w) * h);
  double cx[4], cy[4], s[4], a[4];
  for (int k = 0; k < 4; ++k)
    cx[k] = u(rng) * w, cy[k] = u(rng) * h, s[k] = 3 + 6 * u(rng), a[k] = u(rng) - 0.3;
  const double gx = u(rng) * 0.02, gy = u(rng) * 0.02;
  for (int r = 0; r < h; ++r)
    for (int c = 0; c < w; ++c) {
      double v = 1.0 + gx * c + gy * r;
      for (int k = 0; k < 4; ++k)
        v += a[k] * std::exp(-((c - cx[k]) * (c - cx[k]) + (r - cy[k]) * (r - cy[k])) / (2 * s[k] * s[k]));
      img[static_cast<size_t>(r) * w + c] = v;
    }
  return img;
}

MetricOptions opt(MetricKind k, int window = 11) {
  MetricOptions o;
  o.kind = k;
  o.window = window;
  return o;
}

TEST(Metrics, NcIsInvariantToLinearIntensityChanges) {
  // Stiff case (../shared/stiff-cases.md, "Similarity metrics"): NC(a I + b, I) = 1 to 1e-12 with
  // b = 1e4, a = 1e-3, and the value clamped to [-1, 1].
  std::mt19937_64 rng(1);
  const auto x = smooth_image(rng);
  std::vector<double> y(x.size()), z(x.size()), far(x.size());
  for (size_t p = 0; p < x.size(); ++p) {
    y[p] = 3.5 * x[p] - 2.0, z[p] = -0.5 * x[p] + 7;
    far[p] = 1e-3 * x[p] + 1e4;
  }
  const Similarity nc(opt(MetricKind::kNC), x, kW, kH);
  EXPECT_NEAR(nc.evaluate(y), 1.0, 1e-12);
  EXPECT_NEAR(nc.evaluate(z), -1.0, 1e-12);
  EXPECT_NEAR(nc.evaluate(far), 1.0, 1e-12);
  EXPECT_NEAR(Similarity(opt(MetricKind::kNC), far, kW, kH).evaluate(x), 1.0, 1e-12);
  for (MetricKind k : {MetricKind::kNC, MetricKind::kSLNC, MetricKind::kVLNC}) {
    const Similarity s(opt(k, 7), far, kW, kH);
    for (const std::vector<double>* v :
         {&x, static_cast<const std::vector<double>*>(&y), static_cast<const std::vector<double>*>(&far)}) {
      const double m = s.evaluate(*v);
      EXPECT_NEAR(m, 1.0, 1e-12) << to_string(k);
      EXPECT_LE(m, 1.0) << to_string(k);
    }
    EXPECT_GE(s.evaluate(z), -1.0) << to_string(k);
  }
}

// SLNC and VLNC by a direct two-pass computation in every window (stiff case: the box sums of squares
// against it to 1e-9).
double direct_windowed(MetricKind kind, int w, const std::vector<double>& x, const std::vector<double>& y,
                       int width, int height) {
  const int h = w / 2;
  double sum = 0, weight = 0;
  int64_t windows = 0;
  for (int r = h; r < height - h; ++r)
    for (int c = h; c < width - h; ++c) {
      double mx = 0, my = 0;
      for (int dr = -h; dr <= h; ++dr)
        for (int dc = -h; dc <= h; ++dc) {
          const size_t p = static_cast<size_t>(r + dr) * width + (c + dc);
          mx += x[p], my += y[p];
        }
      mx /= w * w, my /= w * w;
      double vx = 0, vy = 0, cov = 0;
      for (int dr = -h; dr <= h; ++dr)
        for (int dc = -h; dc <= h; ++dc) {
          const size_t p = static_cast<size_t>(r + dr) * width + (c + dc);
          vx += (x[p] - mx) * (x[p] - mx), vy += (y[p] - my) * (y[p] - my), cov += (x[p] - mx) * (y[p] - my);
        }
      const double nc = vx > 0 && vy > 0 ? cov / std::sqrt(vx * vy) : 0.0;
      ++windows;
      if (kind == MetricKind::kSLNC) {
        sum += nc;
      } else {
        sum += vy * nc;
        weight += vy;
      }
    }
  return kind == MetricKind::kSLNC ? sum / static_cast<double>(windows) : sum / weight;
}

TEST(Metrics, WindowSumsMatchADirectTwoPassComputation) {
  // A realistic offset and contrast: a measured image at 1e4 +- 1e-1, a DRR of 0 to 10.
  std::mt19937_64 rng(6);
  auto x = smooth_image(rng);
  const auto y = smooth_image(rng);
  std::normal_distribution<double> noise(0, 0.05);
  for (double& v : x) v = 1e4 + 0.1 * v + 1e-3 * noise(rng);
  for (MetricKind kind : {MetricKind::kSLNC, MetricKind::kVLNC})
    for (int w : {7, 11}) {
      const double got = Similarity(opt(kind, w), x, kW, kH).evaluate(y);
      const double want = direct_windowed(kind, w, x, y, kW, kH);
      EXPECT_NEAR(got, want, 1e-9) << to_string(kind) << " w" << w;
    }
}

TEST(Metrics, SlncToleratesASlowlyVaryingBiasThatNcDoesNot) {
  // Eq. 2.23: I = W(p) I + B(p) with W and B slowly varying (seed fig. 2.8-2.9).
  // An image with structure at the scale of the windows (many small blobs), as anatomy has.
  std::mt19937_64 rng(2);
  std::uniform_real_distribution<double> u(0, 1);
  std::vector<double> x(64 * 64, 1.0);
  for (int b = 0; b < 120; ++b) {
    const double cx = 64 * u(rng), cy = 64 * u(rng), sg = 1.0 + 1.5 * u(rng), a = u(rng);
    for (int r = 0; r < 64; ++r)
      for (int c = 0; c < 64; ++c)
        x[static_cast<size_t>(r) * 64 + c] +=
            a * std::exp(-((c - cx) * (c - cx) + (r - cy) * (r - cy)) / (2 * sg * sg));
  }
  std::vector<double> y(x.size());
  for (int r = 0; r < 64; ++r)
    for (int c = 0; c < 64; ++c) {
      const size_t p = static_cast<size_t>(r) * 64 + c;
      y[p] = (1.0 + 0.6 * c / 63.0) * x[p] + 0.8 * r / 63.0;
    }
  const double nc = Similarity(opt(MetricKind::kNC), x, 64, 64).evaluate(y);
  const double slnc = Similarity(opt(MetricKind::kSLNC, 7), x, 64, 64).evaluate(y);
  std::printf("biased image: NC %.6f, SLNC %.6f\n", nc, slnc);
  // Measured: NC 0.78, SLNC 0.976 (7 x 7 windows: the bias still varies by 7 % across one).
  EXPECT_GT(slnc, 0.95);
  EXPECT_LT(nc, slnc - 0.1);
}

TEST(Metrics, FlatWindowsAreDefined) {
  // The measured image is flat on its left half, the DRR flat on its bottom half: no NaN, values in
  // [-1, 1], NC = 0 where a window is flat.
  std::mt19937_64 rng(3);
  auto x = smooth_image(rng);
  auto y = smooth_image(rng);
  for (int r = 0; r < kH; ++r)
    for (int c = 0; c < kW; ++c) {
      if (c < kW / 2) x[static_cast<size_t>(r) * kW + c] = 2.0;
      if (r >= kH / 2) y[static_cast<size_t>(r) * kW + c] = 0.0;
    }
  for (MetricKind k : {MetricKind::kNC, MetricKind::kSLNC, MetricKind::kVLNC, MetricKind::kGC}) {
    const Similarity s(opt(k, 7), x, kW, kH);
    std::vector<double> w;
    const double v = s.evaluate(y, {}, nullptr, &w);
    EXPECT_TRUE(std::isfinite(v)) << to_string(k);
    EXPECT_LE(std::abs(v), 1.0) << to_string(k);
    for (double g : w) ASSERT_TRUE(std::isfinite(g)) << to_string(k);
  }
  // Both flat everywhere: 0.
  const std::vector<double> flat(x.size(), 1.0);
  for (MetricKind k : {MetricKind::kNC, MetricKind::kSLNC, MetricKind::kVLNC, MetricKind::kGC})
    EXPECT_EQ(Similarity(opt(k, 7), flat, kW, kH).evaluate(flat), 0.0) << to_string(k);
}

TEST(Metrics, GcIsTheMeanNcOfTheSobelGradientImages) {
  // GC ignores an additive ramp that NC does not (its gradient is a constant in the Sobel images that
  // NC of those removes), and equals 1 for a linear intensity change of the image.
  std::mt19937_64 rng(8);
  const auto x = smooth_image(rng);
  std::vector<double> y = x;
  for (size_t p = 0; p < y.size(); ++p) y[p] = 3.0 * x[p] - 7.0;
  EXPECT_NEAR(Similarity(opt(MetricKind::kGC), x, kW, kH).evaluate(y), 1.0, 1e-12);
  std::vector<double> ramp = x;
  for (int r = 0; r < kH; ++r)
    for (int c = 0; c < kW; ++c) ramp[static_cast<size_t>(r) * kW + c] += 0.05 * c + 0.02 * r;
  EXPECT_NEAR(Similarity(opt(MetricKind::kGC), x, kW, kH).evaluate(ramp), 1.0, 1e-12);
  EXPECT_LT(Similarity(opt(MetricKind::kNC), x, kW, kH).evaluate(ramp), 0.99);
  // An unrelated image: well below 1, and symmetric in its arguments.
  const auto z = smooth_image(rng);
  const double a = Similarity(opt(MetricKind::kGC), x, kW, kH).evaluate(z);
  const double b = Similarity(opt(MetricKind::kGC), z, kW, kH).evaluate(x);
  EXPECT_LT(a, 0.9);
  EXPECT_NEAR(a, b, 1e-12);
}

// y(gamma) = y0 + sum_k gamma_k D_k + 1/2 sum_k gamma_k^2 E_k: dy/dgamma_k = D_k + gamma_k E_k.
struct SyntheticDrr {
  std::vector<double> y0;
  std::vector<std::vector<double>> D, E;
  std::vector<double> at(const std::vector<double>& g) const {
    std::vector<double> y = y0;
    for (size_t k = 0; k < g.size(); ++k)
      for (size_t p = 0; p < y.size(); ++p) y[p] += g[k] * D[k][p] + 0.5 * g[k] * g[k] * E[k][p];
    return y;
  }
  std::vector<std::vector<double>> derivatives(const std::vector<double>& g) const {
    std::vector<std::vector<double>> d(g.size(), std::vector<double>(y0.size()));
    for (size_t k = 0; k < g.size(); ++k)
      for (size_t p = 0; p < y0.size(); ++p) d[k][p] = D[k][p] + g[k] * E[k][p];
    return d;
  }
};

TEST(Metrics, AnalyticGradientsMatchRichardsonDifferences) {
  std::mt19937_64 rng(4);
  SyntheticDrr drr;
  drr.y0 = smooth_image(rng);
  for (int k = 0; k < 6; ++k) drr.D.push_back(smooth_image(rng)), drr.E.push_back(smooth_image(rng));
  const auto x = smooth_image(rng);
  std::vector<uint8_t> mask(x.size(), 1);
  for (int r = 5; r < 14; ++r)
    for (int c = 8; c < 20; ++c) mask[static_cast<size_t>(r) * kW + c] = 0;  // a hole
  const std::vector<double> g0 = {0.1, -0.2, 0.05, 0.3, -0.1, 0.2};
  for (bool masked : {false, true})
    for (auto [kind, window] : {std::pair{MetricKind::kNC, 0},
                                {MetricKind::kSLNC, 7},
                                {MetricKind::kSLNC, 11},
                                {MetricKind::kVLNC, 7},
                                {MetricKind::kVLNC, 11},
                                {MetricKind::kGC, 0}}) {
      const Similarity s(opt(kind, window), x, kW, kH, masked ? mask : std::vector<uint8_t>{});
      const auto d = drr.derivatives(g0);
      std::vector<const std::vector<double>*> dp;
      for (const auto& v : d) dp.push_back(&v);
      std::vector<double> grad;
      s.evaluate(drr.at(g0), dp, &grad);
      GradientCheckOptions o;
      o.label = to_string(kind) + " w" + std::to_string(window) + (masked ? " masked" : "");
      const auto report =
          check_scalar_gradient([&](const std::vector<double>& g) { return s.evaluate(drr.at(g)); }, g0,
                                std::vector<double>(6, 1e-2), grad, o);
      for (size_t k = 0; k < 6; ++k) EXPECT_LT(report.param(k).rel_rms, 1e-6) << report.to_string();
    }
}

TEST(Metrics, GradientThroughTrilinearDerivativeChannelsWithinOnePpm) {
  // End to end: the metric of a trilinear DRR against an image of the same volume at another pose;
  // its gradient from the 6 derivative channels against Richardson differences of the metric of DRRs.
  const int64_t n = 24;
  Volume v;
  v.dims = {n, n, n};
  v.spacing_mm = Eigen::Vector3d(4, 4, 4);
  v.origin_mm = Eigen::Vector3d::Constant(-46);
  v.data.resize(static_cast<size_t>(n * n * n));
  for (int64_t k = 0; k < n; ++k)
    for (int64_t j = 0; j < n; ++j)
      for (int64_t i = 0; i < n; ++i) {
        const double dx = i - 10.0, dy = j - 12.5, dz = k - 13.0;
        v.data[static_cast<size_t>(i + n * (j + n * k))] =
            static_cast<float>(0.02 * std::exp(-(dx * dx + dy * dy + dz * dz) / 40.0) +
                               0.01 * std::exp(-((dx - 5) * (dx - 5) + dz * dz) / 10.0));
      }
  const TrilinearIntegrator tri(v);
  const Imager im = test::ap_imager(32, 28, 2.0);  // sees the central part: no flat window
  const Pose truth = test::euler_pose({1.0, 0.5, -1.0, 2.0, -1.0, 3.0});
  const auto measured = tri.render(im, truth, {}).channel("U");
  const Pose at = test::euler_pose({0.3, -0.4, 0.2, 0.5, 0.8, -0.6});
  RenderRequest req;
  req.derivatives = true;
  const Image drr = tri.render(im, at, req);
  for (auto [kind, window] : {std::pair{MetricKind::kNC, 0},
                              {MetricKind::kSLNC, 7},
                              {MetricKind::kVLNC, 7},
                              {MetricKind::kGC, 0}}) {
    const Similarity s(opt(kind, window), measured, im.cols, im.rows);
    std::vector<const std::vector<double>*> d;
    for (const auto& p : at.parameter_names()) d.push_back(&drr.channel("dU/d" + p));
    std::vector<double> grad;
    s.evaluate(drr.channel("U"), d, &grad);
    auto f = [&](const std::vector<double>& values) {
      Pose p = at;
      p.values = values;
      return s.evaluate(tri.render(im, p, {}).channel("U"));
    };
    GradientCheckOptions o;
    o.label = to_string(kind) + " through trilinear";
    o.names = at.parameter_names();
    const auto report = check_scalar_gradient(f, at.values, test::pose_steps(at, 1e-3, 1e-3, 0.0), grad, o);
    std::printf("%s", report.to_string().c_str());
    for (size_t k = 0; k < 6; ++k) EXPECT_LT(report.param(k).rel_rms, 1e-6) << report.to_string();
  }
}

TEST(Metrics, LeastSquaresResidualsMatchTheValueAndTheirJacobianRichardson) {
  // 1/2 |r|^2 = scale^2 (1 - value) for NC and GC, and J against Richardson differences of r.
  std::mt19937_64 rng(9);
  SyntheticDrr drr;
  drr.y0 = smooth_image(rng);
  for (int k = 0; k < 6; ++k) drr.D.push_back(smooth_image(rng)), drr.E.push_back(smooth_image(rng));
  const auto x = smooth_image(rng);
  std::vector<uint8_t> mask(x.size(), 1);
  for (int r = 5; r < 14; ++r)
    for (int c = 8; c < 20; ++c) mask[static_cast<size_t>(r) * kW + c] = 0;
  const std::vector<double> g0 = {0.1, -0.2, 0.05, 0.3, -0.1, 0.2};
  const double scale = 0.7;
  for (bool masked : {false, true})
    for (MetricKind kind : {MetricKind::kNC, MetricKind::kGC}) {
      const Similarity s(opt(kind), x, kW, kH, masked ? mask : std::vector<uint8_t>{});
      const int64_t m = s.residual_count();
      ASSERT_GT(m, 0);
      const auto d = drr.derivatives(g0);
      std::vector<const std::vector<double>*> dp;
      for (const auto& v : d) dp.push_back(&v);
      std::vector<double> r(static_cast<size_t>(m)), J(static_cast<size_t>(m) * 6);
      s.residuals(drr.at(g0), dp, scale, r.data(), J.data());
      double half = 0;
      for (double v : r) half += 0.5 * v * v;
      EXPECT_NEAR(half, scale * scale * (1.0 - s.evaluate(drr.at(g0))), 1e-12) << to_string(kind);
      std::vector<std::vector<double>> analytic(6, std::vector<double>(static_cast<size_t>(m)));
      for (int64_t i = 0; i < m; ++i)
        for (int k = 0; k < 6; ++k) analytic[k][static_cast<size_t>(i)] = J[static_cast<size_t>(i * 6 + k)];
      auto f = [&](const std::vector<double>& g) {
        std::vector<double> out(static_cast<size_t>(m));
        s.residuals(drr.at(g), {}, scale, out.data(), nullptr);
        return out;
      };
      GradientCheckOptions o;
      o.label = to_string(kind) + " residuals" + (masked ? " masked" : "");
      const auto report = check_gradient(f, g0, std::vector<double>(6, 1e-2), analytic, o);
      for (size_t k = 0; k < 6; ++k) EXPECT_LT(report.param(k).rel_rms, 1e-6) << report.to_string();
    }
}

TEST(Metrics, BadInputIsOneLineNamingTheProblem) {
  std::mt19937_64 rng(5);
  const auto x = smooth_image(rng);
  test::expect_error([&] { Similarity(opt(MetricKind::kSLNC, 8), x, kW, kH, {}, "a.exr"); },
                     {"a.exr", "registration.window", "odd"});
  test::expect_error([&] { Similarity(opt(MetricKind::kSLNC, 41), x, kW, kH, {}, "a.exr"); },
                     {"a.exr", "larger than the image"});
  test::expect_error([&] { Similarity(opt(MetricKind::kNC), x, kW + 1, kH, {}, "a.exr"); },
                     {"a.exr", "values for"});
  auto bad = x;
  bad[77] = std::nan("");
  test::expect_error([&] { Similarity(opt(MetricKind::kNC), bad, kW, kH, {}, "a.exr"); },
                     {"a.exr", "non-finite", "(37, 1)"});
  test::expect_error(
      [&] { Similarity(opt(MetricKind::kSLNC, 7), x, kW, kH, std::vector<uint8_t>(x.size(), 0), "a.exr"); },
      {"a.exr", "no window"});
  test::expect_error([] { parse_metric("mi", "s.json: registration.metric"); },
                     {"registration.metric", "mi", "slnc"});
}

}  // namespace
}  // namespace drrlab::registration
