// Tests of core/gradient_check: the Richardson central difference against closed-form
// derivatives (to ~1e-10) and its O(h^4) convergence, wrong analytic derivatives reported
// against the right parameter, the mask, the scale (numeric, analytic, absolute, floor), zero
// and non-finite channels, the scalar form and the report's accessors and table.
#include "core/gradient_check.h"

#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>
#include <limits>
#include <string>
#include <vector>

#include "core/error.h"
#include "tests/test_util.h"

namespace drrlab {
namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

// f: R^3 -> R^4 with closed-form derivatives.
std::vector<double> f(const std::vector<double>& p) {
  const double a = p[0], b = p[1], c = p[2];
  return {std::sin(a) * std::exp(b), a * a * a * b * b + c, std::cos(a * c), std::exp(-b * b) + 2.0 * c};
}

// Column k of f's Jacobian.
std::vector<std::vector<double>> jacobian(const std::vector<double>& p) {
  const double a = p[0], b = p[1], c = p[2];
  return {{std::cos(a) * std::exp(b), 3 * a * a * b * b, -c * std::sin(a * c), 0.0},
          {std::sin(a) * std::exp(b), 2 * a * a * a * b, 0.0, -2 * b * std::exp(-b * b)},
          {0.0, 1.0, -a * std::sin(a * c), 2.0}};
}

const std::vector<double> kP0{0.7, -0.4, 1.3};
const std::vector<double> kSteps{1e-3, 1e-3, 1e-3};

GradientCheckOptions named(const std::string& label) {
  GradientCheckOptions o;
  o.label = label;
  o.names = {"a", "b", "c"};
  return o;
}

TEST(GradientCheck, ClosedFormDerivativesMatchToRounding) {
  const GradientCheckReport report = check_gradient(f, kP0, kSteps, jacobian(kP0), named("closed form"));
  ASSERT_EQ(report.size(), 3u);
  EXPECT_EQ(report.outputs, 4u);
  const auto J = jacobian(kP0);
  for (size_t k = 0; k < 3; ++k) {
    const GradientCheckRow& row = report.param(k);
    EXPECT_EQ(row.name, std::string(1, static_cast<char>('a' + k)));
    EXPECT_EQ(row.h, 1e-3);
    EXPECT_EQ(row.compared, 4u);
    EXPECT_EQ(row.nonfinite, 0u);
    EXPECT_LT(row.rel_rms, 1e-10) << report.to_string();
    EXPECT_LT(row.rel_max, 1e-10) << report.to_string();
    EXPECT_LT(row.max_abs, 1e-10) << report.to_string();
    ASSERT_EQ(row.numeric.size(), 4u);
    for (size_t i = 0; i < 4; ++i) EXPECT_NEAR(row.numeric[i], J[k][i], 1e-10) << k << " " << i;
    EXPECT_EQ(row.numeric, richardson_derivative(f, kP0, k, 1e-3));
  }
  EXPECT_EQ(&report.param("b"), &report.param(1));
  EXPECT_LT(report.worst().rel_rms, 1e-10);
}

// D(h) = (f(p + h e_k) - f(p - h e_k)) / 2h and R = (4 D(h/2) - D(h)) / 3, exactly as documented.
TEST(GradientCheck, RichardsonIsTheDocumentedCombination) {
  const auto g = [](const std::vector<double>& p) { return std::vector<double>{std::exp(p[0]) * p[1]}; };
  const std::vector<double> p0{0.3, 2.0};
  const double h = 0.25, x = p0[0];
  const double d1 = (std::exp(x + h) * 2.0 - std::exp(x - h) * 2.0) / (2.0 * h);
  const double d2 = (std::exp(x + 0.5 * h) * 2.0 - std::exp(x - 0.5 * h) * 2.0) / h;
  EXPECT_EQ(central_difference(g, p0, 0, h)[0], d1);
  EXPECT_EQ(central_difference(g, p0, 0, 0.5 * h)[0], d2);
  EXPECT_EQ(richardson_derivative(g, p0, 0, h)[0], (4.0 * d2 - d1) / 3.0);
  EXPECT_NEAR(central_difference(g, p0, 1, h)[0], std::exp(x), 1e-15);  // linear in p1: no truncation
}

// Halving h shrinks the error of R by ~2^4 = 16 where rounding is negligible.
TEST(GradientCheck, ConvergesAtOrderFour) {
  const auto g = [](const std::vector<double>& p) {
    return std::vector<double>{std::exp(p[0]) * std::sin(2.0 * p[1]), std::cos(3.0 * p[0] + p[1])};
  };
  const std::vector<double> p0{0.4, 0.9};
  const std::vector<std::vector<double>> exact{{std::exp(0.4) * std::sin(1.8), -3.0 * std::sin(1.2 + 0.9)},
                                               {2.0 * std::exp(0.4) * std::cos(1.8), -std::sin(1.2 + 0.9)}};
  for (size_t k = 0; k < 2; ++k) {
    std::vector<double> err;
    for (double h : {0.2, 0.1, 0.05}) {
      err.push_back(check_gradient(g, p0, {h, h}, exact).param(k).rms_diff);
    }
    for (size_t n = 1; n < err.size(); ++n) {
      const double shrink = err[n - 1] / err[n];
      EXPECT_TRUE(shrink > 13.0 && shrink < 19.0)
          << "parameter " << k << ": error " << err[n - 1] << " -> " << err[n] << " (x" << shrink << ")";
    }
    EXPECT_LT(err.back(), 1e-5);
  }
}

TEST(GradientCheck, WrongAnalyticDerivativeIsReportedForItsParameter) {
  auto J = jacobian(kP0);
  for (double& v : J[1]) v *= -1.0;  // a flipped sign on b
  const GradientCheckReport report = check_gradient(f, kP0, kSteps, J, named("flipped b"));
  EXPECT_LT(report.param("a").rel_rms, 1e-10);
  EXPECT_LT(report.param("c").rel_rms, 1e-10);
  EXPECT_NEAR(report.param("b").rel_rms, 2.0, 1e-9);  // |-x - x| / |x|
  EXPECT_NEAR(report.param("b").rel_max, 2.0, 1e-9);
  EXPECT_EQ(report.worst().name, "b");
  const std::string table = report.to_string();
  EXPECT_NE(table.find("flipped b"), std::string::npos) << table;
  EXPECT_NE(table.find("\n  b "), std::string::npos) << table;

  // A wrong value at one output: found there.
  auto K = jacobian(kP0);
  K[2][1] += 0.5;
  const GradientCheckReport one = check_gradient(f, kP0, kSteps, K, named("one output"));
  EXPECT_EQ(one.worst().name, "c");
  std::printf("%s", one.to_string().c_str());
  EXPECT_EQ(one.param("c").max_index, 1u);
  EXPECT_NEAR(one.param("c").max_abs, 0.5, 1e-9);
  EXPECT_GT(one.param("c").rel_rms, 0.1);
}

// Masked-out outputs are not compared: a kink (|x| at 0) and garbage analytic values there
// change nothing; without the mask they dominate.
TEST(GradientCheck, MaskIsHonoured) {
  const auto g = [](const std::vector<double>& p) {
    return std::vector<double>{p[0] * p[0], std::abs(p[0] - 1.0), std::sin(p[1]), std::abs(p[1] - 2.0)};
  };
  const std::vector<double> p0{1.0, 2.0};  // both kinks at p0
  const std::vector<std::vector<double>> an{{2.0, 1e6, 0.0, 0.0}, {0.0, 0.0, std::cos(2.0), -1e6}};
  GradientCheckOptions o;
  o.mask = {1, 0, 1, 0};
  const GradientCheckReport masked = check_gradient(g, p0, {1e-3, 1e-3}, an, o);
  for (size_t k = 0; k < 2; ++k) {
    EXPECT_EQ(masked.param(k).compared, 2u);
    EXPECT_LT(masked.param(k).rel_rms, 1e-10) << masked.to_string();
    EXPECT_TRUE(masked.param(k).max_index == 0 || masked.param(k).max_index == 2);
  }
  const GradientCheckReport all = check_gradient(g, p0, {1e-3, 1e-3}, an);
  EXPECT_EQ(all.param(0).compared, 4u);
  EXPECT_GT(all.param(0).rel_rms, 1e3);
  EXPECT_EQ(all.param(0).max_index, 1u);
  EXPECT_EQ(all.param(1).max_index, 3u);
  // A mask that compares nothing is a failed (NaN) check, not a pass.
  o.mask = {0, 0, 0, 0};
  const GradientCheckReport none = check_gradient(g, p0, {1e-3, 1e-3}, an, o);
  EXPECT_EQ(none.param(0).compared, 0u);
  EXPECT_FALSE(none.param(0).rel_rms < 1.0);
  EXPECT_FALSE(none.param(0).rel_max < 1.0);
}

TEST(GradientCheck, ScaleReferenceAndFloor) {
  // f = (x, 3 x): numeric derivative (1, 3); analytic (1.1, 3.3), 10% high.
  const auto g = [](const std::vector<double>& p) { return std::vector<double>{p[0], 3.0 * p[0]}; };
  const std::vector<std::vector<double>> an{{1.1, 3.3}};
  const double rms_e = std::sqrt((0.01 + 0.09) / 2), rms_num = std::sqrt((1.0 + 9.0) / 2);
  GradientCheckOptions o;
  const GradientCheckReport num = check_gradient(g, {0.5}, {0.1}, an, o);
  EXPECT_NEAR(num.param(0).rms_diff, rms_e, 1e-14);
  EXPECT_NEAR(num.param(0).scale, rms_num, 1e-14);
  EXPECT_NEAR(num.param(0).rel_rms, 0.1, 1e-13);
  EXPECT_NEAR(num.param(0).rel_max, 0.3 / 3.0, 1e-13);
  EXPECT_NEAR(num.param(0).rms_analytic, 1.1 * rms_num, 1e-13);
  o.relative_to = GradientReference::kAnalytic;
  EXPECT_NEAR(check_gradient(g, {0.5}, {0.1}, an, o).param(0).rel_rms, 0.1 / 1.1, 1e-13);
  o.relative_to = GradientReference::kAbsolute;
  const GradientCheckReport abs = check_gradient(g, {0.5}, {0.1}, an, o);
  EXPECT_NEAR(abs.param(0).rel_rms, rms_e, 1e-14);
  EXPECT_NEAR(abs.param(0).rel_max, 0.3, 1e-13);
  EXPECT_EQ(abs.param(0).scale, 1.0);
  o.relative_to = GradientReference::kNumeric;
  o.scale_floor = 10.0;
  const GradientCheckReport floored = check_gradient(g, {0.5}, {0.1}, an, o);
  EXPECT_EQ(floored.param(0).scale, 10.0);
  EXPECT_NEAR(floored.param(0).rel_rms, rms_e / 10.0, 1e-14);
  EXPECT_NEAR(floored.param(0).rel_max, 0.03, 1e-13);
  EXPECT_NE(floored.to_string().find("floor 10"), std::string::npos) << floored.to_string();
}

// Both derivatives zero: agreement (0); a non-zero analytic against a zero numeric: inf; a
// non-finite value among the compared outputs: NaN, located.
TEST(GradientCheck, ZeroAndNonFiniteChannels) {
  const auto g = [](const std::vector<double>& p) { return std::vector<double>{1.0, 2.0, p[1]}; };
  const GradientCheckReport zero = check_gradient(g, {0.0, 0.0}, {1e-3, 1e-3}, {{0, 0, 0}, {0, 0, 1}});
  EXPECT_EQ(zero.param(0).rel_rms, 0.0);
  EXPECT_EQ(zero.param(0).rel_max, 0.0);
  const GradientCheckReport inf = check_gradient(g, {0.0, 0.0}, {1e-3, 1e-3}, {{0, 1e-9, 0}, {0, 0, 1}});
  EXPECT_TRUE(std::isinf(inf.param(0).rel_rms));
  EXPECT_EQ(inf.worst().name, "p0");
  const GradientCheckReport nan = check_gradient(g, {0.0, 0.0}, {1e-3, 1e-3}, {{0, 0, 0}, {0, kNaN, 1}});
  EXPECT_EQ(nan.param(1).nonfinite, 1u);
  EXPECT_EQ(nan.param(1).max_index, 1u);
  EXPECT_TRUE(std::isnan(nan.param(1).rel_rms));
  EXPECT_TRUE(std::isnan(nan.param(1).max_abs));
  EXPECT_FALSE(nan.param(1).rel_rms < 1.0);
  EXPECT_EQ(nan.worst().name, "p1");
  EXPECT_NE(nan.to_string().find("1 non-finite"), std::string::npos) << nan.to_string();
  // The checker does no NaN arithmetic of its own: vacuous and zero-scale checks run under traps.
  {
    test::FpTrap trap;
    GradientCheckOptions o;
    o.mask = {0, 0, 0};
    const GradientCheckReport vacuous =
        check_gradient(g, {0.0, 0.0}, {1e-3, 1e-3}, {{0, 0, 0}, {0, 0, 1}}, o);
    EXPECT_TRUE(std::isnan(vacuous.param(0).rel_rms));
    EXPECT_TRUE(std::isnan(vacuous.worst().rel_rms));
    EXPECT_FALSE(vacuous.to_string().empty());
    const GradientCheckReport z = check_gradient(g, {0.0, 0.0}, {1e-3, 1e-3}, {{0, 1e-9, 0}, {0, 0, 1}});
    EXPECT_TRUE(std::isinf(z.param(0).rel_rms));
  }
  // A non-finite function value (an invalid output) as well.
  const auto h = [](const std::vector<double>& p) {
    return std::vector<double>{p[0] > 0.0005 ? kNaN : p[0]};
  };
  EXPECT_TRUE(std::isnan(check_gradient(h, {0.0}, {1e-3}, {{1.0}}).param(0).rel_rms));
}

// The scalar form: one output per row, |e| / max(|numeric|, floor).
TEST(GradientCheck, ScalarForm) {
  const auto s = [](const std::vector<double>& p) { return p[0] * p[0] * p[1] + std::sin(p[2]); };
  const std::vector<double> p0{1.5, -2.0, 0.3};
  const std::vector<double> grad{2 * 1.5 * -2.0, 1.5 * 1.5, std::cos(0.3)};
  GradientCheckOptions o;
  o.names = {"x", "y", "z"};
  const GradientCheckReport r = check_scalar_gradient(s, p0, {1e-3, 1e-3, 1e-3}, grad, o);
  ASSERT_EQ(r.size(), 3u);
  EXPECT_EQ(r.outputs, 1u);
  for (const GradientCheckRow& row : r.rows) {
    EXPECT_EQ(row.compared, 1u);
    EXPECT_LT(row.rel_rms, 1e-10) << r.to_string();
    EXPECT_EQ(row.rel_rms, row.rel_max);
  }
  o.scale_floor = 0.05;
  std::vector<double> off = grad;
  off[2] += 1e-3;
  const GradientCheckReport w = check_scalar_gradient(s, p0, {1e-3, 1e-3, 1e-3}, off, o);
  EXPECT_EQ(w.worst().name, "z");
  EXPECT_NEAR(w.param("z").rel_rms, 1e-3 / std::cos(0.3), 1e-9);
}

TEST(GradientCheck, ReportTableAndErrors) {
  // Outputs as a 2 x 2 image: the location is printed as (col, row).
  auto J = jacobian(kP0);
  J[0][3] += 1.0;
  GradientCheckOptions o = named("image");
  o.cols = 2;
  const GradientCheckReport r = check_gradient(f, kP0, kSteps, J, o);
  const std::string table = r.to_string();
  EXPECT_NE(table.find("(1, 1)"), std::string::npos) << table;
  EXPECT_NE(table.find("relative to numeric"), std::string::npos) << table;
  EXPECT_THROW(r.param(3), Error);
  EXPECT_THROW(r.param("d"), Error);
  EXPECT_THROW(check_gradient(f, kP0, {1e-3, 1e-3}, jacobian(kP0)), Error);                // steps
  EXPECT_THROW(check_gradient(f, kP0, {1e-3, 0.0, 1e-3}, jacobian(kP0)), Error);           // zero step
  EXPECT_THROW(check_gradient(f, kP0, {1e-3, kNaN, 1e-3}, jacobian(kP0)), Error);          // NaN step
  EXPECT_THROW(check_gradient(f, kP0, kSteps, {{0, 0, 0, 0}}), Error);                     // channels
  EXPECT_THROW(check_gradient(f, kP0, kSteps, {{0, 0, 0}, {0, 0, 0}, {0, 0, 0}}), Error);  // outputs
  GradientCheckOptions bad_mask;
  bad_mask.mask = {1, 1};
  EXPECT_THROW(check_gradient(f, kP0, kSteps, jacobian(kP0), bad_mask), Error);
  GradientCheckOptions bad_names;
  bad_names.names = {"a"};
  EXPECT_THROW(check_gradient(f, kP0, kSteps, jacobian(kP0), bad_names), Error);
  EXPECT_THROW(richardson_derivative(f, kP0, 3, 1e-3), Error);
  EXPECT_THROW(central_difference(f, kP0, 3, 1e-3), Error);
  EXPECT_THROW(GradientCheckReport{}.worst(), Error);
}

}  // namespace
}  // namespace drrlab
