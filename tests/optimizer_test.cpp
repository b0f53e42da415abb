// Tests of src/registration/optimizer.h: analytic truths first (quadratics and Rosenbrock with known
// minima), then the stiff cases of ../shared/stiff-cases.md "Optimisers", one named test each, then the
// contract (counting, budget, infeasible points, trace, silence) and the bad arguments.
#include "registration/optimizer.h"

#include <gtest/gtest.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdio>
#include <functional>
#include <limits>
#include <memory>
#include <string>
#include <vector>

#include "core/error.h"

namespace drrlab::registration {
namespace {

const std::vector<OptimizerKind> kAll = {OptimizerKind::kBFGS, OptimizerKind::kLBFGS,
                                         OptimizerKind::kNelderMead, OptimizerKind::kLevenbergMarquardt};
const std::vector<OptimizerKind> kLineSearch = {OptimizerKind::kBFGS, OptimizerKind::kLBFGS};

// A least-squares problem r(x) (m residuals, J row-major m x n); cost = 1/2 |r|^2, gradient = J^T r, so that
// every optimizer, Levenberg-Marquardt included, minimises the same function. Returns false: infeasible.
struct LeastSquares {
  int n = 0, m = 0;
  std::function<bool(const double* x, double* r, double* J)> f;
};

Problem make_problem(const LeastSquares& ls, std::vector<double> scale, std::vector<double> initial_step) {
  Problem p;
  p.n = ls.n;
  p.scale = std::move(scale);
  p.initial_step = std::move(initial_step);
  p.residual_count = ls.m;
  p.residuals = ls.f;
  p.cost = [ls](const double* x, double* cost, double* gradient) {
    std::vector<double> r(ls.m), J(gradient ? static_cast<size_t>(ls.m) * ls.n : 0);
    if (!ls.f(x, r.data(), gradient ? J.data() : nullptr)) return false;
    *cost = 0;
    for (double v : r) *cost += 0.5 * v * v;
    if (gradient)
      for (int i = 0; i < ls.n; ++i) {
        gradient[i] = 0;
        for (int k = 0; k < ls.m; ++k) gradient[i] += J[static_cast<size_t>(k) * ls.n + i] * r[k];
      }
    return true;
  };
  return p;
}

// r_i = sqrt(c_i) (x_i - a_i): cost 1/2 sum c_i (x_i - a_i)^2, curvatures c_i.
LeastSquares quadratic(std::vector<double> curvature, std::vector<double> minimum) {
  const int n = static_cast<int>(curvature.size());
  return {n, n, [=](const double* x, double* r, double* J) {
            for (int i = 0; i < n; ++i) {
              r[i] = std::sqrt(curvature[i]) * (x[i] - minimum[i]);
              if (J)
                for (int k = 0; k < n; ++k) J[i * n + k] = k == i ? std::sqrt(curvature[i]) : 0.0;
            }
            return true;
          }};
}

// Chained Rosenbrock: r_2i = 10 (x_i+1 - x_i^2), r_2i+1 = 1 - x_i; n = 2 is the classic one (cost half of
// 100 (y - x^2)^2 + (1 - x)^2). Minimum: all ones, cost 0.
LeastSquares rosenbrock(int n) {
  return {n, 2 * (n - 1), [n](const double* x, double* r, double* J) {
            if (J) std::fill(J, J + 2 * (n - 1) * n, 0.0);
            for (int i = 0; i + 1 < n; ++i) {
              r[2 * i] = 10 * (x[i + 1] - x[i] * x[i]);
              r[2 * i + 1] = 1 - x[i];
              if (J) {
                J[(2 * i) * n + i] = -20 * x[i];
                J[(2 * i) * n + i + 1] = 10;
                J[(2 * i + 1) * n + i] = -1;
              }
            }
            return true;
          }};
}

// A pose-like problem: x = (tx, ty, tz in mm, rx, ry, rz in rad), R = Rz(rz) Ry(ry) Rx(rx); residuals
// R p_j + t - q_j (mm) over 8 points at ~100 mm, q_j from the true pose.
using Mat3 = std::array<std::array<double, 3>, 3>;
Mat3 mul(const Mat3& a, const Mat3& b) {
  Mat3 c{};
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      for (int k = 0; k < 3; ++k) c[i][j] += a[i][k] * b[k][j];
  return c;
}
Mat3 rot(int axis, double angle_rad, bool derivative) {
  const double c = std::cos(angle_rad), s = std::sin(angle_rad);
  Mat3 m{};
  const int a = (axis + 1) % 3, b = (axis + 2) % 3;
  if (!derivative) m[axis][axis] = 1;
  m[a][a] = derivative ? -s : c, m[a][b] = derivative ? -c : -s;
  m[b][a] = derivative ? c : s, m[b][b] = derivative ? -s : c;
  return m;
}
const std::vector<double> kTruePose = {5, -3, 8, 0.05, -0.08, 0.12};

LeastSquares pose_problem() {
  std::vector<std::array<double, 3>> points;
  for (int k = 0; k < 8; ++k)
    points.push_back({k & 1 ? 60.0 : -60.0, k & 2 ? 50.0 : -50.0, k & 4 ? 70.0 : -70.0});
  auto model = [points](const double* x, double* r, double* J) {
    const Mat3 Rx = rot(0, x[3], false), Ry = rot(1, x[4], false), Rz = rot(2, x[5], false);
    const Mat3 R = mul(Rz, mul(Ry, Rx));
    const Mat3 dR[3] = {mul(Rz, mul(Ry, rot(0, x[3], true))), mul(Rz, mul(rot(1, x[4], true), Rx)),
                        mul(rot(2, x[5], true), mul(Ry, Rx))};
    for (size_t j = 0; j < points.size(); ++j)
      for (int i = 0; i < 3; ++i) {
        const size_t row = 3 * j + i;
        r[row] = x[i];
        for (int k = 0; k < 3; ++k) r[row] += R[i][k] * points[j][k];
        if (J)
          for (int c = 0; c < 6; ++c) {
            double d = c < 3 ? (c == i ? 1.0 : 0.0) : 0.0;
            if (c >= 3)
              for (int k = 0; k < 3; ++k) d += dR[c - 3][i][k] * points[j][k];
            J[row * 6 + c] = d;
          }
      }
  };
  std::vector<double> target(24);
  model(kTruePose.data(), target.data(), nullptr);
  return {6, 24, [model, target](const double* x, double* r, double* J) {
            model(x, r, J);
            for (int k = 0; k < 24; ++k) r[k] -= target[k];
            return true;
          }};
}

// The same problem in other units: x_old = factor * x_new (e.g. mm = 1e3 m, rad = 1e-3 mrad).
LeastSquares in_units(const LeastSquares& ls, std::vector<double> factor) {
  return {ls.n, ls.m, [ls, factor](const double* x_new, double* r, double* J) {
            std::vector<double> x_old(ls.n);
            for (int i = 0; i < ls.n; ++i) x_old[i] = factor[i] * x_new[i];
            if (!ls.f(x_old.data(), r, J)) return false;
            if (J)
              for (int k = 0; k < ls.m; ++k)
                for (int i = 0; i < ls.n; ++i) J[k * ls.n + i] *= factor[i];
            return true;
          }};
}

// Every call of the problem's functions, as the optimizer made it.
struct Calls {
  std::vector<std::vector<double>> x;
  std::vector<double> cost;  // NaN where the call returned false
  int with_derivative = 0;
};

Problem recorded(Problem p, const std::shared_ptr<Calls>& calls) {
  const int n = p.n;
  if (p.cost)
    p.cost = [calls, n, f = p.cost](const double* x, double* cost, double* gradient) {
      calls->x.emplace_back(x, x + n);
      calls->with_derivative += gradient != nullptr;
      const bool ok = f(x, cost, gradient);
      calls->cost.push_back(ok ? *cost : std::numeric_limits<double>::quiet_NaN());
      return ok;
    };
  if (p.residuals)
    p.residuals = [calls, n, m = p.residual_count, f = p.residuals](const double* x, double* r, double* J) {
      calls->x.emplace_back(x, x + n);
      calls->with_derivative += J != nullptr;
      const bool ok = f(x, r, J);
      double cost = 0;
      for (int k = 0; k < m; ++k) cost += 0.5 * r[k] * r[k];
      calls->cost.push_back(ok ? cost : std::numeric_limits<double>::quiet_NaN());
      return ok;
    };
  return p;
}

OptimizerOptions tight(OptimizerKind kind, int max_evaluations = 20000) {
  OptimizerOptions o;
  o.kind = kind;
  o.max_evaluations = max_evaluations;
  o.step_tolerance = 1e-10;
  o.cost_tolerance = 1e-15;
  o.gradient_tolerance = 1e-10;
  return o;
}

double max_abs_diff(const std::vector<double>& a, const std::vector<double>& b) {
  double d = 0;
  for (size_t i = 0; i < a.size(); ++i) d = std::max(d, std::abs(a[i] - b[i]));
  return d;
}

bool all_finite(const std::vector<double>& v) {
  return std::all_of(v.begin(), v.end(), [](double a) { return std::isfinite(a); });
}

std::string brief_number(double v) {
  char buffer[32];
  std::snprintf(buffer, sizeof buffer, "%g", v);
  return buffer;
}

// The measured counts for docs/optimizers.md.
void report(const std::string& problem, OptimizerKind kind, const OptimizerSummary& s) {
  std::printf("[counts] %-28s %-20s evaluations %5d gradient %5d iterations %5d cost %.3e  %s (%s)\n",
              problem.c_str(), to_string(kind).c_str(), s.evaluations, s.gradient_evaluations, s.iterations,
              s.final_cost, s.termination.c_str(), s.detail.c_str());
}

// ---------------------------------------------------------------------------------------------------
// Names.

TEST(OptimizerNames, ParseAndPrintRoundTrip) {
  for (OptimizerKind kind : kAll) EXPECT_EQ(parse_optimizer(to_string(kind), "optimizer"), kind);
  EXPECT_TRUE(uses_gradient(OptimizerKind::kBFGS));
  EXPECT_TRUE(uses_gradient(OptimizerKind::kLBFGS));
  EXPECT_FALSE(uses_gradient(OptimizerKind::kNelderMead));
  EXPECT_TRUE(uses_gradient(OptimizerKind::kLevenbergMarquardt));  // the Jacobian: derivatives all the same
  EXPECT_TRUE(uses_residuals(OptimizerKind::kLevenbergMarquardt));
  EXPECT_FALSE(uses_residuals(OptimizerKind::kBFGS));
}

TEST(OptimizerNamesBadArg, UnknownNameNamesTheField) {
  try {
    parse_optimizer("simplex", "register.optimizer");
    FAIL() << "no throw";
  } catch (const drrlab::Error& e) {
    EXPECT_NE(std::string(e.what()).find("register.optimizer"), std::string::npos) << e.what();
    EXPECT_NE(std::string(e.what()).find("simplex"), std::string::npos) << e.what();
  }
}

// ---------------------------------------------------------------------------------------------------
// Analytic truths.

// Curvatures 1e-2 .. 1e5 in x; the scales (physical units) bring them to 1 .. 1e3 in z, still stiff.
const std::vector<double> kCurvature = {1e-2, 1e-1, 1e1, 1e2, 1e4, 1e5};
const std::vector<double> kQuadraticScale = {3, 1, 1, 0.3, 0.1, 0.1};
const std::vector<double> kQuadraticMinimum = {1.5, -2, 3, 0.5, -0.25, 0.125};

TEST(OptimizerAnalytic, EveryOptimizerConvergesOnStiffQuadratic) {
  const Problem p =
      make_problem(quadratic(kCurvature, kQuadraticMinimum), kQuadraticScale, {1, 1, 1, 0.1, 0.1, 0.1});
  const std::vector<double> x0(6, 0.0);
  for (OptimizerKind kind : kAll) {
    SCOPED_TRACE(to_string(kind));
    auto calls = std::make_shared<Calls>();
    const OptimizerSummary s = minimize(recorded(p, calls), x0, tight(kind));
    report("quadratic-6d", kind, s);
    EXPECT_TRUE(s.ok()) << s.termination;
    EXPECT_LE(max_abs_diff(s.x, kQuadraticMinimum), 1e-6);
    EXPECT_LE(s.final_cost, 1e-11);
    EXPECT_GT(s.evaluations, 0);
    EXPECT_EQ(s.evaluations, static_cast<int>(calls->x.size()));
    EXPECT_EQ(s.gradient_evaluations, calls->with_derivative);
    EXPECT_LE(s.gradient_evaluations, s.evaluations);
    if (kind == OptimizerKind::kNelderMead) {
      EXPECT_EQ(s.gradient_evaluations, 0);
    }
    EXPECT_GE(s.seconds, 0.0);
  }
}

TEST(OptimizerAnalytic, Rosenbrock2dAndChained6dLineSearch) {
  for (int n : {2, 6}) {
    std::vector<double> x0(n);
    for (int i = 0; i < n; ++i) x0[i] = i % 2 == 0 ? -1.2 : 1.0;
    const Problem p = make_problem(rosenbrock(n), std::vector<double>(n, 1.0), std::vector<double>(n, 0.5));
    for (OptimizerKind kind : kLineSearch) {
      SCOPED_TRACE(to_string(kind) + " n = " + std::to_string(n));
      const OptimizerSummary s = minimize(p, x0, tight(kind));
      report("rosenbrock-" + std::to_string(n) + "d", kind, s);
      EXPECT_TRUE(s.ok()) << s.termination;
      EXPECT_LE(max_abs_diff(s.x, std::vector<double>(n, 1.0)), 1e-6);
      EXPECT_LE(s.gradient_evaluations, s.evaluations);
    }
  }
}

TEST(OptimizerAnalytic, LevenbergMarquardtOnRosenbrockLeastSquares) {
  // r1 = 10 (y - x^2), r2 = 1 - x.
  const Problem p = make_problem(rosenbrock(2), {1, 1}, {0.5, 0.5});
  const OptimizerSummary s = minimize(p, {-1.2, 1}, tight(OptimizerKind::kLevenbergMarquardt));
  report("rosenbrock-2d", OptimizerKind::kLevenbergMarquardt, s);
  EXPECT_TRUE(s.ok()) << s.termination;
  EXPECT_LE(max_abs_diff(s.x, {1, 1}), 1e-6);
  EXPECT_LE(s.final_cost, 1e-12);
  EXPECT_LE(s.gradient_evaluations, s.evaluations);
}

// sqrt(1 + |x - a|^2) with a far from x0: nearly linear along the way (the gradient barely changes, so
// s.y is tiny), then a unit-curvature bowl at a. Minimum a, cost 1.
Problem pseudo_huber(double distance) {
  Problem p;
  p.n = 3;
  p.scale = {1, 1, 1};
  p.initial_step = {1, 1, 1};
  p.cost = [distance](const double* x, double* cost, double* gradient) {
    const double a[3] = {distance, -2 * distance, 0.5 * distance};
    double q = 1;
    for (int i = 0; i < 3; ++i) q += (x[i] - a[i]) * (x[i] - a[i]);
    *cost = std::sqrt(q);
    if (gradient)
      for (int i = 0; i < 3; ++i) gradient[i] = (x[i] - a[i]) / *cost;
    return true;
  };
  return p;
}

TEST(OptimizerAnalytic, NearlyLinearFarFromTheMinimum) {
  for (double distance : {1e2, 1e4, 1e6})
    for (OptimizerKind kind : kLineSearch) {
      SCOPED_TRACE(to_string(kind) + " distance " + std::to_string(distance));
      const OptimizerSummary s = minimize(pseudo_huber(distance), {0, 0, 0}, tight(kind, 500));
      report("pseudo-huber-" + brief_number(distance), kind, s);
      EXPECT_TRUE(s.ok()) << s.termination;
      EXPECT_LE(max_abs_diff(s.x, {distance, -2 * distance, 0.5 * distance}), 1e-6 * distance);
      EXPECT_NEAR(s.final_cost, 1.0, 1e-9);
    }
}

// ---------------------------------------------------------------------------------------------------
// Stiff cases (../shared/stiff-cases.md, "Optimisers").

TEST(OptimizerStiff, MixedUnitsMmRadiansVsMetresMilliradians) {
  // mm, rad: scale 1 mm and 0.01 rad (1 mm at the points' ~100 mm radius).
  const LeastSquares mm_rad = pose_problem();
  const std::vector<double> scale_mm = {1, 1, 1, 0.01, 0.01, 0.01}, step_mm = {2, 2, 2, 0.02, 0.02, 0.02};
  const std::vector<double> x0_mm = {1, -2, 0.5, 0.01, -0.02, 0.03};
  // m, mrad: x_mm = 1e3 x_m, x_rad = 1e-3 x_mrad; scales and steps converted alike.
  const std::vector<double> to_mm = {1e3, 1e3, 1e3, 1e-3, 1e-3, 1e-3};
  std::vector<double> scale_m(6), step_m(6), x0_m(6);
  for (int i = 0; i < 6; ++i)
    scale_m[i] = scale_mm[i] / to_mm[i], step_m[i] = step_mm[i] / to_mm[i], x0_m[i] = x0_mm[i] / to_mm[i];
  const Problem p_mm = make_problem(mm_rad, scale_mm, step_mm);
  const Problem p_m = make_problem(in_units(mm_rad, to_mm), scale_m, step_m);
  for (OptimizerKind kind : kAll) {
    SCOPED_TRACE(to_string(kind));
    OptimizerOptions o;  // the defaults: the runs stop short of the exact minimum, so equal results mean
    o.kind = kind;       // equal iterates, not merely the same limit
    o.max_evaluations = 2000;
    const OptimizerSummary a = minimize(p_mm, x0_mm, o), b = minimize(p_m, x0_m, o);
    report("pose-mm-rad", kind, a);
    report("pose-m-mrad", kind, b);
    EXPECT_TRUE(a.ok()) << a.termination;
    EXPECT_EQ(a.termination, b.termination);
    EXPECT_EQ(a.evaluations, b.evaluations);
    EXPECT_EQ(a.gradient_evaluations, b.gradient_evaluations);
    EXPECT_EQ(a.iterations, b.iterations);
    for (int i = 0; i < 6; ++i) {
      const double converted = b.x[i] * to_mm[i];
      EXPECT_NEAR(a.x[i], converted, 1e-9 * (std::abs(a.x[i]) + scale_mm[i])) << "parameter " << i;
      EXPECT_NEAR(a.x[i], kTruePose[i], 1e-2 * scale_mm[i]) << "parameter " << i;
    }
    // The costs themselves agree to rounding of the residuals (relative to the cost at x0, not to a cost
    // that is itself the square of rounding-sized residuals).
    std::vector<double> r(24);
    mm_rad.f(x0_mm.data(), r.data(), nullptr);
    double f0 = 0;
    for (double v : r) f0 += 0.5 * v * v;
    EXPECT_NEAR(a.final_cost, b.final_cost, 1e-12 * f0);
  }
}

// f = sum w_i |x_i - a_i| + (eps / 2) |x - a|^2: kinks at the minimum, where no Wolfe step exists.
Problem kinked_sum() {
  Problem p;
  p.n = 4;
  p.scale = {1, 1, 1, 1};
  p.initial_step = {0.5, 0.5, 0.5, 0.5};
  p.cost = [](const double* x, double* cost, double* gradient) {
    const double w[4] = {1, 3, 0.5, 2}, a[4] = {0.3, -0.7, 1.1, 0.2}, eps = 1e-3;
    *cost = 0;
    for (int i = 0; i < 4; ++i) {
      const double d = x[i] - a[i];
      *cost += w[i] * std::abs(d) + 0.5 * eps * d * d;
      if (gradient) gradient[i] = w[i] * ((d > 0) - (d < 0)) + eps * d;
    }
    return true;
  };
  return p;
}

// f = max_i |x_i - a_i| + (eps / 2) |x|^2: a max-type kink along whole lines.
Problem kinked_max() {
  Problem p;
  p.n = 3;
  p.scale = {1, 1, 1};
  p.initial_step = {0.5, 0.5, 0.5};
  p.cost = [](const double* x, double* cost, double* gradient) {
    const double a[3] = {1, -2, 0.5}, eps = 1e-2;
    int arg = 0;
    for (int i = 1; i < 3; ++i)
      if (std::abs(x[i] - a[i]) > std::abs(x[arg] - a[arg])) arg = i;
    const double d = x[arg] - a[arg];
    *cost = std::abs(d);
    for (int i = 0; i < 3; ++i) *cost += 0.5 * eps * x[i] * x[i];
    if (gradient)
      for (int i = 0; i < 3; ++i) gradient[i] = eps * x[i] + (i == arg ? (d > 0) - (d < 0) : 0.0);
    return true;
  };
  return p;
}

TEST(OptimizerStiff, BfgsOnKinkedObjective) {
  struct Case {
    std::string name;
    Problem problem;
    std::vector<double> x0;
  };
  const std::vector<Case> cases = {{"kinked-sum", kinked_sum(), {2, 2, -2, -1}},
                                   {"kinked-max", kinked_max(), {0, 0, 0}}};
  for (const Case& c : cases)
    for (OptimizerKind kind : kLineSearch) {
      SCOPED_TRACE(c.name + " " + to_string(kind));
      OptimizerOptions o = tight(kind, 500);
      o.trace = true;
      double f0 = 0;
      ASSERT_TRUE(c.problem.cost(c.x0.data(), &f0, nullptr));
      const OptimizerSummary s = minimize(c.problem, c.x0, o);
      report(c.name, kind, s);
      // Terminates within the budget with a reason, a decreased cost and no NaN anywhere.
      EXPECT_LE(s.evaluations, 500);
      EXPECT_FALSE(s.termination.empty());
      EXPECT_TRUE(s.ok() || s.termination.rfind("failed: ", 0) == 0) << s.termination;
      EXPECT_LT(s.final_cost, f0);
      EXPECT_TRUE(std::isfinite(s.final_cost));
      EXPECT_TRUE(all_finite(s.x));
      for (size_t k = 1; k < s.trace.size(); ++k)
        EXPECT_LE(s.trace[k].cost, s.trace[k - 1].cost);  // sufficient decrease
    }
}

// Double well per coordinate, f = sum (x_i^2 - 1)^2 + 0.3 x_i, started in the concave band |x_i| < 1/sqrt(3)
// of each well: steps there can see s.y <= 0, where BFGS must skip (or damp) its update.
Problem double_well() {
  Problem p;
  p.n = 3;
  p.scale = {1, 1, 1};
  p.initial_step = {0.2, 0.2, 0.2};
  p.cost = [](const double* x, double* cost, double* gradient) {
    *cost = 0;
    for (int i = 0; i < 3; ++i) {
      const double q = x[i] * x[i] - 1;
      *cost += q * q + 0.3 * x[i];
      if (gradient) gradient[i] = 4 * x[i] * q + 0.3;
    }
    return true;
  };
  return p;
}

TEST(OptimizerStiff, BfgsWhereCurvatureConditionCanFail) {
  const Problem p = double_well();
  const std::vector<double> x0 = {0.05, -0.1, 0.2};
  auto gradient_at = [&](const std::vector<double>& x) {
    double f = 0;
    std::vector<double> g(3);
    p.cost(x.data(), &f, g.data());
    return g;
  };
  for (OptimizerKind kind : kLineSearch) {
    SCOPED_TRACE(to_string(kind));
    OptimizerOptions o = tight(kind, 500);
    o.trace = true;
    const OptimizerSummary s = minimize(p, x0, o);
    report("double-well-3d", kind, s);
    EXPECT_TRUE(s.ok()) << s.termination;
    double f0 = 0;
    p.cost(x0.data(), &f0, nullptr);
    EXPECT_LT(s.final_cost, f0);
    ASSERT_GE(s.trace.size(), 2u);
    int non_positive_sy = 0;
    for (size_t k = 1; k < s.trace.size(); ++k) {
      EXPECT_LE(s.trace[k].cost, s.trace[k - 1].cost);
      const auto g1 = gradient_at(s.trace[k].x), g0 = gradient_at(s.trace[k - 1].x);
      double sy = 0;
      for (int i = 0; i < 3; ++i) sy += (s.trace[k].x[i] - s.trace[k - 1].x[i]) * (g1[i] - g0[i]);
      non_positive_sy += sy <= 0;
    }
    std::printf("[s.y] %s: %d of %zu steps with s.y <= 0\n", to_string(kind).c_str(), non_positive_sy,
                s.trace.size() - 1);
    // A local minimum: every coordinate in a well (|x| > 1/sqrt(3)), the gradient vanishing.
    for (double v : s.x) EXPECT_GT(std::abs(v), 1 / std::sqrt(3.0));
    for (double g : gradient_at(s.x)) EXPECT_LE(std::abs(g), 1e-6);
  }
}

TEST(OptimizerStiff, NelderMeadFromIdentityPose) {
  // x0 = 0, where a simplex of 5% of x0 would be degenerate: the vertices must be x0 + initial_step_k e_k,
  // exactly, with steps unlike the scales (so neither is mistaken for the other).
  const std::vector<double> step = {2, 1.5, 3, 0.02, 0.03, 0.015};
  for (const std::vector<double>& x0 :
       {std::vector<double>(6, 0.0), std::vector<double>{0.3, -1.7, 2.9, 0.011, 0, -0.07}}) {
    auto calls = std::make_shared<Calls>();
    const Problem p = recorded(make_problem(pose_problem(), {1, 1, 1, 0.01, 0.01, 0.01}, step), calls);
    OptimizerOptions o;
    o.kind = OptimizerKind::kNelderMead;
    o.max_evaluations = 3000;
    o.trace = true;
    const OptimizerSummary s = minimize(p, x0, o);
    report("pose-nelder-mead", o.kind, s);
    EXPECT_TRUE(s.ok()) << s.termination;
    ASSERT_GE(calls->x.size(), 7u);
    EXPECT_EQ(calls->x[0], x0);
    for (int k = 0; k < 6; ++k) {
      std::vector<double> vertex = x0;
      vertex[k] = x0[k] + step[k];
      EXPECT_EQ(calls->x[k + 1], vertex) << "vertex " << k + 1;
    }
    // The best evaluated vertex is returned, with its own cost.
    const auto best = std::min_element(calls->cost.begin(), calls->cost.end());
    EXPECT_EQ(s.final_cost, *best);
    EXPECT_EQ(s.x, calls->x[best - calls->cost.begin()]);
    EXPECT_EQ(s.gradient_evaluations, 0);
    EXPECT_EQ(s.evaluations, static_cast<int>(calls->x.size()));
    // The trace holds the improvements of the best vertex.
    ASSERT_FALSE(s.trace.empty());
    EXPECT_EQ(s.trace.front().x, x0);
    EXPECT_EQ(s.trace.back().cost, s.final_cost);
    for (size_t k = 1; k < s.trace.size(); ++k) EXPECT_LT(s.trace[k].cost, s.trace[k - 1].cost);
    for (int i = 0; i < 6; ++i) EXPECT_NEAR(s.x[i], kTruePose[i], i < 3 ? 0.05 : 5e-4) << "parameter " << i;
  }
}

// ---------------------------------------------------------------------------------------------------
// The contract: budget, counting, infeasible points, NaN, trace, exceptions, silence.

TEST(OptimizerContract, MaxEvaluationsIsAStrictBound) {
  const std::vector<double> x0 = {-1.2, 1, -1.2, 1, -1.2, 1};
  for (OptimizerKind kind : kAll)
    for (int budget : {1, 2, 3, 5, 8, 13, 21, 34}) {
      SCOPED_TRACE(to_string(kind) + " budget " + std::to_string(budget));
      auto calls = std::make_shared<Calls>();
      const Problem p = recorded(
          make_problem(rosenbrock(6), std::vector<double>(6, 1.0), std::vector<double>(6, 0.5)), calls);
      OptimizerOptions o = tight(kind, budget);
      const OptimizerSummary s = minimize(p, x0, o);
      EXPECT_LE(static_cast<int>(calls->x.size()), budget);
      EXPECT_EQ(s.evaluations, static_cast<int>(calls->x.size()));
      EXPECT_EQ(s.termination, "max_evaluations");  // Rosenbrock-6 takes more than 34 evaluations
      EXPECT_TRUE(s.ok());
      EXPECT_TRUE(all_finite(s.x));
      // The best point evaluated, whichever call found it.
      EXPECT_EQ(s.final_cost, *std::min_element(calls->cost.begin(), calls->cost.end()));
    }
}

TEST(OptimizerContract, CountsFollowWhatTheLibraryAsks) {
  // Each call with a derivative counts once as an evaluation and once as a gradient evaluation, each
  // without only as an evaluation. Levenberg-Marquardt tries candidates without the Jacobian; Ceres' Wolfe
  // line search asks for the gradient at every trial point (it needs it for the curvature condition), so
  // there the two counts are equal; Nelder-Mead never asks.
  for (OptimizerKind kind : kAll) {
    SCOPED_TRACE(to_string(kind));
    auto calls = std::make_shared<Calls>();
    const Problem p = recorded(make_problem(rosenbrock(2), {1, 1}, {0.5, 0.5}), calls);
    const OptimizerSummary s = minimize(p, {-1.2, 1}, tight(kind));
    EXPECT_EQ(s.evaluations, static_cast<int>(calls->x.size()));
    EXPECT_EQ(s.gradient_evaluations, calls->with_derivative);
    if (kind == OptimizerKind::kLevenbergMarquardt) {
      EXPECT_LT(s.gradient_evaluations, s.evaluations);
    } else if (kind == OptimizerKind::kNelderMead) {
      EXPECT_EQ(s.gradient_evaluations, 0);
    } else {
      EXPECT_LE(s.gradient_evaluations, s.evaluations);
    }
  }
}

// Feasible inside the unit ball only; the minimum (inside, near the edge) of a stiff quadratic. With a unit
// of 3 (scale), the first line-search steps (one unit of z) leave the ball.
const std::vector<double> kBallMinimum = {0.8, 0.3};
Problem in_ball() {
  Problem p = make_problem(quadratic({1, 400}, kBallMinimum), {3, 3}, {0.5, 0.5});
  auto inside = [](const double* x) { return x[0] * x[0] + x[1] * x[1] < 1; };
  p.cost = [inside, f = p.cost](const double* x, double* cost, double* g) {
    return inside(x) && f(x, cost, g);
  };
  p.residuals = [inside, f = p.residuals](const double* x, double* r, double* J) {
    return inside(x) && f(x, r, J);
  };
  return p;
}

TEST(OptimizerContract, InfeasiblePointsShortenTheStep) {
  for (OptimizerKind kind : kAll) {
    SCOPED_TRACE(to_string(kind));
    auto calls = std::make_shared<Calls>();
    OptimizerOptions o = tight(kind);
    o.trace = true;
    const OptimizerSummary s = minimize(recorded(in_ball(), calls), {-0.5, -0.6}, o);
    report("quadratic-in-ball", kind, s);
    EXPECT_TRUE(s.ok()) << s.termination;
    const int outside = static_cast<int>(
        std::count_if(calls->cost.begin(), calls->cost.end(), [](double c) { return std::isnan(c); }));
    std::printf("[ball] %s: %d of %zu evaluations outside\n", to_string(kind).c_str(), outside,
                calls->x.size());
    EXPECT_LE(max_abs_diff(s.x, kBallMinimum), 1e-6);
    for (const IterationRecord& r : s.trace) EXPECT_LT(r.x[0] * r.x[0] + r.x[1] * r.x[1], 1.0);
    if (kind != OptimizerKind::kLevenbergMarquardt) {  // LM's first (Gauss-Newton) step lands inside
      EXPECT_GT(outside, 0) << "the test should make the optimizer try points outside";
    }
  }
}

TEST(OptimizerContract, StartOutsideTheDomainFailsWithoutThrowing) {
  for (OptimizerKind kind : kAll) {
    SCOPED_TRACE(to_string(kind));
    OptimizerSummary s;
    ASSERT_NO_THROW(s = minimize(in_ball(), {1.5, 0}, tight(kind)));
    EXPECT_FALSE(s.ok());
    EXPECT_EQ(s.termination.rfind("failed: ", 0), 0u) << s.termination;
    EXPECT_NE(s.termination.find("x0"), std::string::npos) << s.termination;
    EXPECT_EQ(s.evaluations, 1);
    EXPECT_EQ(s.x, (std::vector<double>{1.5, 0}));
  }
}

// NaN beyond x_0 = 1.2, from a cost that returns true.
Problem nan_beyond() {
  Problem p = make_problem(quadratic({1, 10}, {2, 1}), {1, 1}, {0.5, 0.5});
  p.cost = [f = p.cost](const double* x, double* cost, double* g) {
    const bool ok = f(x, cost, g);
    if (x[0] > 1.2) *cost = std::numeric_limits<double>::quiet_NaN();
    return ok;
  };
  p.residuals = [f = p.residuals](const double* x, double* r, double* J) {
    const bool ok = f(x, r, J);
    if (x[0] > 1.2) r[0] = std::numeric_limits<double>::quiet_NaN();
    return ok;
  };
  return p;
}

TEST(OptimizerContract, NaNCostIsUnusable) {
  // A NaN cost is treated as infeasible; NaN at x0 fails.
  const Problem p = nan_beyond();
  for (OptimizerKind kind : kAll) {
    SCOPED_TRACE(to_string(kind));
    const OptimizerSummary s = minimize(p, {0, 0}, tight(kind, 2000));
    EXPECT_FALSE(s.termination.empty());
    EXPECT_TRUE(all_finite(s.x));
    EXPECT_TRUE(std::isfinite(s.final_cost));
    EXPECT_LE(s.x[0], 1.2);
    EXPECT_LT(s.final_cost, 2.5);  // the cost at x0 is 1/2 (4 + 10) = 7
    const OptimizerSummary bad = minimize(p, {1.5, 0}, tight(kind));
    EXPECT_EQ(bad.termination.rfind("failed: ", 0), 0u) << bad.termination;
    EXPECT_NE(bad.termination.find("NaN"), std::string::npos) << bad.termination;
  }
}

TEST(OptimizerContract, TraceHasOneRecordPerIteration) {
  const Problem p = make_problem(rosenbrock(2), {1, 1}, {0.5, 0.5});
  for (OptimizerKind kind : kAll) {
    SCOPED_TRACE(to_string(kind));
    OptimizerOptions o = tight(kind);
    o.trace = true;
    const OptimizerSummary s = minimize(p, {-1.2, 1}, o);
    ASSERT_FALSE(s.trace.empty());
    EXPECT_EQ(s.trace.front().iteration, 0);
    EXPECT_EQ(s.trace.front().x, (std::vector<double>{-1.2, 1}));
    EXPECT_EQ(s.trace.back().iteration, s.iterations);
    if (kind != OptimizerKind::kNelderMead) {
      EXPECT_EQ(static_cast<int>(s.trace.size()), s.iterations + 1);
    }
    for (size_t k = 0; k < s.trace.size(); ++k) {
      EXPECT_EQ(s.trace[k].iteration, static_cast<int>(k));
      EXPECT_LE(s.trace[k].evaluations, s.evaluations);
      EXPECT_LE(s.trace[k].gradient_evaluations, s.trace[k].evaluations);
      if (k > 0) {
        EXPECT_GE(s.trace[k].evaluations, s.trace[k - 1].evaluations);
      }
      EXPECT_GE(s.trace[k].cost, s.final_cost);
      if (kind != OptimizerKind::kNelderMead) {  // the record's x is the iterate whose cost it gives
        double c = 0;
        ASSERT_TRUE(p.cost(s.trace[k].x.data(), &c, nullptr));
        EXPECT_NEAR(c, s.trace[k].cost, 1e-12 * (1 + c)) << "iteration " << k;
      }
    }
    EXPECT_FALSE(s.detail.empty());
    // Without trace, no records.
    o.trace = false;
    EXPECT_TRUE(minimize(p, {-1.2, 1}, o).trace.empty());
  }
}

TEST(OptimizerContract, ExceptionFromTheCostPropagates) {
  Problem p = make_problem(rosenbrock(2), {1, 1}, {0.5, 0.5});
  auto calls = std::make_shared<int>(0);
  p.cost = [calls, f = p.cost](const double* x, double* c, double* g) {
    if (++*calls == 5) drrlab::fail("renderer", "lost the GPU");
    return f(x, c, g);
  };
  p.residuals = [calls, f = p.residuals](const double* x, double* r, double* J) {
    if (++*calls == 5) drrlab::fail("renderer", "lost the GPU");
    return f(x, r, J);
  };
  for (OptimizerKind kind : kAll) {
    SCOPED_TRACE(to_string(kind));
    *calls = 0;
    try {
      minimize(p, {-1.2, 1}, tight(kind));
      FAIL() << "no throw";
    } catch (const drrlab::Error& e) {
      EXPECT_STREQ(e.what(), "renderer: lost the GPU");
    }
    EXPECT_EQ(*calls, 5);  // nothing called after the throw
  }
}

TEST(OptimizerContract, NothingOnStderr) {
  // Ceres logs through glog; every run, failing ones included, must stay silent.
  testing::internal::CaptureStderr();
  for (OptimizerKind kind : kAll) {
    for (int budget = 1; budget <= 40; ++budget)
      minimize(make_problem(rosenbrock(6), std::vector<double>(6, 1.0), std::vector<double>(6, 0.5)),
               {-1.2, 1, -1.2, 1, -1.2, 1}, tight(kind, budget));
    minimize(in_ball(), {-0.5, -0.6}, tight(kind));
    minimize(in_ball(), {1.5, 0}, tight(kind));
    minimize(nan_beyond(), {0, 0}, tight(kind, 2000));
    minimize(nan_beyond(), {1.5, 0}, tight(kind));
    if (kind != OptimizerKind::kLevenbergMarquardt) {
      minimize(kinked_sum(), {2, 2, -2, -1}, tight(kind, 500));
      minimize(kinked_max(), {0, 0, 0}, tight(kind, 500));
      minimize(double_well(), {0.05, -0.1, 0.2}, tight(kind, 500));
      // Line-search samples that coincide near the exact minimum: Ceres' polynomial.cc warns through glog.
      for (double distance : {1e2, 1e4, 1e6}) minimize(pseudo_huber(distance), {0, 0, 0}, tight(kind, 500));
    }
  }
  EXPECT_EQ(testing::internal::GetCapturedStderr(), "");
}

// ---------------------------------------------------------------------------------------------------
// Bad arguments: drrlab::Error, one line, naming the field.

void expect_error(const Problem& p, const std::vector<double>& x0, const OptimizerOptions& o,
                  const std::string& field) {
  try {
    minimize(p, x0, o);
    ADD_FAILURE() << "no throw for " << field;
  } catch (const drrlab::Error& e) {
    const std::string what = e.what();
    EXPECT_NE(what.find(field), std::string::npos) << what;
    EXPECT_EQ(what.find('\n'), std::string::npos) << what;
  }
}

TEST(OptimizerBadArg, InconsistentProblemsThrow) {
  const Problem good = make_problem(rosenbrock(2), {1, 1}, {0.5, 0.5});
  const std::vector<double> x0 = {-1.2, 1};
  const OptimizerOptions bfgs = tight(OptimizerKind::kBFGS), lm = tight(OptimizerKind::kLevenbergMarquardt);
  Problem p = good;
  p.scale = {1, 0};
  expect_error(p, x0, bfgs, "problem.scale[1]");
  p.scale = {1, std::numeric_limits<double>::quiet_NaN()};
  expect_error(p, x0, bfgs, "problem.scale[1]");
  p.scale = {1};
  expect_error(p, x0, bfgs, "problem.scale");
  p = good;
  p.initial_step = {-1, 1};
  expect_error(p, x0, tight(OptimizerKind::kNelderMead), "problem.initial_step[0]");
  p.initial_step = {1, std::numeric_limits<double>::infinity()};
  expect_error(p, x0, bfgs, "problem.initial_step[1]");
  expect_error(good, {std::numeric_limits<double>::quiet_NaN(), 1}, bfgs, "x0[0]");
  expect_error(good, {1, 2, 3}, bfgs, "x0");
  p = good;
  p.n = 0;
  expect_error(p, {}, bfgs, "problem.n");
  p = good;
  p.residuals = nullptr;
  expect_error(p, x0, lm, "problem.residuals");
  p = good;
  p.residual_count = 0;
  expect_error(p, x0, lm, "problem.residual_count");
  p = good;
  p.cost = nullptr;
  expect_error(p, x0, bfgs, "problem.cost");
  expect_error(p, x0, tight(OptimizerKind::kNelderMead), "problem.cost");
  EXPECT_NO_THROW(minimize(p, x0, lm));  // Levenberg-Marquardt needs only the residuals
  OptimizerOptions o = bfgs;
  o.max_evaluations = 0;
  expect_error(good, x0, o, "options.max_evaluations");
  o = bfgs;
  o.step_tolerance = -1;
  expect_error(good, x0, o, "options.step_tolerance");
}

}  // namespace
}  // namespace drrlab::registration
