// drrlab: the registration optimizers (optimizer.h) over Ceres (BFGS, L-BFGS, Levenberg-Marquardt) and
// NLopt (Nelder-Mead). docs/optimizers.md describes the choices made here and measures them.
//
// Every library sees the problem only through Evaluator: it maps the library's variables to x (Ceres:
// x = x0 + scale * z; Nelder-Mead: the affine map of class NelderMead), applies the chain rule to the
// gradient and Jacobian, counts calls, refuses calls past the budget, keeps the best point evaluated and
// remembers why a point could not be used. The convergence tests of optimizer.h are ours
// (Monitor, an IterationCallback): Ceres' own tests are relative to |x| (parameter_tolerance) or assume a
// positive cost (function_tolerance), which optimizer.h does not promise, so they are switched off.
#include "registration/optimizer.h"

#include <ceres/cost_function.h>
#include <ceres/first_order_function.h>
#include <ceres/gradient_problem.h>
#include <ceres/gradient_problem_solver.h>
#include <ceres/iteration_callback.h>
#include <ceres/problem.h>
#include <ceres/solver.h>
#include <glog/logging.h>  // Ceres' logging, to quiet it (QuietGlog)

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <exception>
#include <limits>
#include <mutex>
#include <nlopt.hpp>
#include <stdexcept>

#include "core/error.h"

namespace drrlab::registration {

OptimizerKind parse_optimizer(const std::string& name, const std::string& what) {
  if (name == "bfgs") return OptimizerKind::kBFGS;
  if (name == "lbfgs") return OptimizerKind::kLBFGS;
  if (name == "nelder-mead") return OptimizerKind::kNelderMead;
  if (name == "levenberg-marquardt") return OptimizerKind::kLevenbergMarquardt;
  fail(what, "unknown optimizer \"" + name + "\" (bfgs, lbfgs, nelder-mead, levenberg-marquardt)");
}

std::string to_string(OptimizerKind kind) {
  switch (kind) {
    case OptimizerKind::kBFGS:
      return "bfgs";
    case OptimizerKind::kLBFGS:
      return "lbfgs";
    case OptimizerKind::kNelderMead:
      return "nelder-mead";
    case OptimizerKind::kLevenbergMarquardt:
      return "levenberg-marquardt";
  }
  fail("to_string", "invalid OptimizerKind " + std::to_string(static_cast<int>(kind)));
}

bool uses_gradient(OptimizerKind kind) { return kind != OptimizerKind::kNelderMead; }
bool uses_residuals(OptimizerKind kind) { return kind == OptimizerKind::kLevenbergMarquardt; }

namespace {

constexpr double kInf = std::numeric_limits<double>::infinity();
constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

// A number for a message: 3 significant digits.
std::string brief(double v) {
  char buffer[32];
  std::snprintf(buffer, sizeof buffer, "%.3g", v);
  return buffer;
}

void check_positive(const std::vector<double>& v, int n, const std::string& field) {
  if (static_cast<int>(v.size()) != n)
    fail("minimize",
         field + " has " + std::to_string(v.size()) + " values, expected n = " + std::to_string(n));
  for (int i = 0; i < n; ++i)
    if (!(std::isfinite(v[i]) && v[i] > 0))
      fail("minimize",
           field + "[" + std::to_string(i) + "] = " + std::to_string(v[i]) + " must be finite and > 0");
}

void check_tolerance(double value, const std::string& field) {
  if (!(std::isfinite(value) && value >= 0))
    fail("minimize", field + " = " + std::to_string(value) + " must be finite and >= 0");
}

void validate(const Problem& problem, const std::vector<double>& x0, const OptimizerOptions& options) {
  const int n = problem.n;
  if (n <= 0) fail("minimize", "problem.n = " + std::to_string(n) + " must be > 0");
  check_positive(problem.scale, n, "problem.scale");
  check_positive(problem.initial_step, n, "problem.initial_step");
  if (static_cast<int>(x0.size()) != n)
    fail("minimize", "x0 has " + std::to_string(x0.size()) + " values, expected n = " + std::to_string(n));
  for (int i = 0; i < n; ++i)
    if (!std::isfinite(x0[i])) fail("minimize", "x0[" + std::to_string(i) + "] is not finite");
  if (uses_residuals(options.kind)) {
    if (!problem.residuals)
      fail("minimize", "problem.residuals is missing (" + to_string(options.kind) + ")");
    if (problem.residual_count <= 0)
      fail("minimize", "problem.residual_count = " + std::to_string(problem.residual_count) +
                           " must be > 0 (" + to_string(options.kind) + ")");
  } else if (!problem.cost) {
    fail("minimize", "problem.cost is missing (" + to_string(options.kind) + ")");
  }
  if (options.max_evaluations < 1)
    fail("minimize",
         "options.max_evaluations = " + std::to_string(options.max_evaluations) + " must be >= 1");
  check_tolerance(options.step_tolerance, "options.step_tolerance");
  check_tolerance(options.cost_tolerance, "options.cost_tolerance");
  check_tolerance(options.gradient_tolerance, "options.gradient_tolerance");
}

// Ceres logs some numerical notes through glog whatever logging_type says, e.g. polynomial.cc's "Trying to
// extract roots from a constant polynomial" when line-search samples coincide (a cost plateau, an exact
// minimum), and glog, never initialised here, writes them to stderr. While any Ceres solve runs, glog's
// threshold is raised to FATAL (checks still abort); the last solve to end restores it. Counted, so that
// concurrent minimize() calls cannot leave it raised.
class QuietGlog {
 public:
  QuietGlog() {
    const std::lock_guard<std::mutex> lock(mutex_);
    if (depth_++ == 0) {
      saved_ = FLAGS_minloglevel;
      FLAGS_minloglevel = google::GLOG_FATAL;
    }
  }
  ~QuietGlog() {
    const std::lock_guard<std::mutex> lock(mutex_);
    if (--depth_ == 0) FLAGS_minloglevel = saved_;
  }
  QuietGlog(const QuietGlog&) = delete;
  QuietGlog& operator=(const QuietGlog&) = delete;

 private:
  static inline std::mutex mutex_;
  static inline int depth_ = 0;
  static inline int saved_ = 0;
};

// See the file comment. Not thread-safe: one per minimize().
class Evaluator {
 public:
  enum class Start { kNotYet, kUsable, kInfeasible, kNotFinite };

  Evaluator(const Problem& problem, const std::vector<double>& x0, std::vector<double> unit,
            int max_evaluations)
      : problem_(problem), x0_(x0), unit_(std::move(unit)), max_evaluations_(max_evaluations), x_(x0.size()) {
    best_x = x0;
  }

  int n() const { return problem_.n; }
  void to_x(const double* u, double* x) const {
    for (int i = 0; i < n(); ++i) x[i] = x0_[i] + unit_[i] * u[i];
  }
  std::vector<double> to_x(const double* u) const {
    std::vector<double> x(n());
    to_x(u, x.data());
    return x;
  }
  bool budget_spent() const { return evaluations >= max_evaluations_; }
  int budget_left() const { return max_evaluations_ - evaluations; }

  // Evaluates x0 (u = 0) with derivatives before the library starts, so that a start where nothing
  // can be evaluated fails here (Ceres would log it), and serves the library's first call, which is
  // at u = 0 with derivatives, from this result instead of calling the problem twice.
  const std::vector<double>& primed_gradient() const { return primed_g_; }  // d cost / du at x0 (prime)
  bool prime(bool residual_form) {
    const std::vector<double> zero(n(), 0.0);
    bool usable = false;
    if (residual_form) {
      primed_r_.resize(problem_.residual_count);
      primed_J_.resize(static_cast<size_t>(problem_.residual_count) * n());
      usable = residuals(zero.data(), primed_r_.data(), primed_J_.data());
    } else {
      primed_g_.resize(n());
      usable = cost(zero.data(), &primed_f_, primed_g_.data());
    }
    primed_ = usable;
    return usable;
  }

  // The cost (and d cost / du when gradient_u is non-null) at u. False: the point cannot be used
  // (infeasible, not finite, past the budget, or the cost threw).
  bool cost(const double* u, double* cost_out, double* gradient_u) {
    if (serve_primed(u)) {
      *cost_out = primed_f_;
      if (gradient_u) std::copy(primed_g_.begin(), primed_g_.end(), gradient_u);
      return true;
    }
    to_x(u, x_.data());
    gradient_x_.resize(gradient_u ? n() : 0);
    if (!cost_at_x(x_.data(), cost_out, gradient_u ? gradient_x_.data() : nullptr)) return false;
    for (int i = 0; i < n() && gradient_u; ++i)
      gradient_u[i] = gradient_x_[i] * unit_[i];  // d/du = d/dx dx/du
    return true;
  }

  // The cost (and d cost / dx) at x itself.
  bool cost_at_x(const double* x, double* cost_out, double* gradient_x) {
    if (!admit()) return false;
    std::copy(x, x + n(), x_.begin());
    ++evaluations;
    if (gradient_x) ++gradient_evaluations;
    double f = kNaN;
    // NaN first, so that a gradient the cost forgot to fill reads as not finite, not as stale values.
    if (gradient_x) std::fill(gradient_x, gradient_x + n(), kNaN);
    bool feasible = false;
    try {
      feasible = problem_.cost(x_.data(), &f, gradient_x);
    } catch (...) {
      error = std::current_exception();
      return false;
    }
    bool finite = std::isfinite(f);
    for (int i = 0; i < n() && gradient_x; ++i) finite = finite && std::isfinite(gradient_x[i]);
    if (!note(feasible, finite, f)) return false;
    *cost_out = f;
    return true;
  }

  // The residuals (and d r / du, row-major, when jacobian_u is non-null) at u; cost = 1/2 |r|^2.
  bool residuals(const double* u, double* r, double* jacobian_u) {
    const int m = problem_.residual_count;
    if (serve_primed(u)) {
      std::copy(primed_r_.begin(), primed_r_.end(), r);
      if (jacobian_u) std::copy(primed_J_.begin(), primed_J_.end(), jacobian_u);
      return true;
    }
    if (!admit()) return false;
    to_x(u, x_.data());
    ++evaluations;
    if (jacobian_u) ++gradient_evaluations;
    std::fill(r, r + m, kNaN);
    if (jacobian_u) std::fill(jacobian_u, jacobian_u + static_cast<size_t>(m) * n(), kNaN);
    bool feasible = false;
    try {
      feasible = problem_.residuals(x_.data(), r, jacobian_u);
    } catch (...) {
      error = std::current_exception();
      return false;
    }
    double f = 0;
    for (int k = 0; k < m; ++k) f += 0.5 * r[k] * r[k];
    bool finite = std::isfinite(f);
    for (int k = 0; k < m && jacobian_u; ++k)
      for (int i = 0; i < n(); ++i) {
        double& J = jacobian_u[static_cast<size_t>(k) * n() + i];
        J *= unit_[i];
        finite = finite && std::isfinite(J);
      }
    return note(feasible, finite, f);
  }

  int evaluations = 0, gradient_evaluations = 0;
  bool refused = false;  // a call came after the budget was spent
  Start start = Start::kNotYet;
  int infeasible_points = 0, not_finite_points = 0;
  double best_cost = kInf;
  std::vector<double> best_x;
  int best_evaluation = 0;   // 1-based index of the call that found best_x; 0: none yet
  std::exception_ptr error;  // thrown by the problem's function; minimize rethrows it

 private:
  // Once the budget is spent (or the problem threw) the library gets no more values: the bound on
  // calls is strict whatever the library does next.
  bool admit() {
    if (error) return false;
    if (budget_spent()) {
      refused = true;
      return false;
    }
    return true;
  }

  bool serve_primed(const double* u) {
    if (!primed_) return false;
    primed_ = false;  // only the first call, and only if it is at x0
    return std::all_of(u, u + n(), [](double v) { return v == 0.0; });
  }

  bool note(bool feasible, bool finite, double f) {
    const bool usable = feasible && finite;
    if (evaluations == 1)
      start = !feasible ? Start::kInfeasible : finite ? Start::kUsable : Start::kNotFinite;
    if (!feasible)
      ++infeasible_points;
    else if (!finite)
      ++not_finite_points;
    else if (f < best_cost) {
      best_cost = f;
      best_x = x_;
      best_evaluation = evaluations;
    }
    return usable;
  }

  const Problem& problem_;
  const std::vector<double>& x0_;
  const std::vector<double> unit_;
  const int max_evaluations_;
  std::vector<double> x_, gradient_x_;
  bool primed_ = false;
  double primed_f_ = 0;
  std::vector<double> primed_g_, primed_r_, primed_J_;
};

// The cost in u, multiplied by `factor` (> 0): the line searches see factor * cost.
class ScaledFunction final : public ceres::FirstOrderFunction {
 public:
  ScaledFunction(Evaluator& evaluator, double factor) : evaluator_(evaluator), factor_(factor) {}
  // gradient is null when the line search needs only the value: counted as an evaluation only.
  bool Evaluate(const double* u, double* cost, double* gradient) const override {
    if (!evaluator_.cost(u, cost, gradient)) return false;
    *cost *= factor_;
    for (int i = 0; gradient && i < evaluator_.n(); ++i) gradient[i] *= factor_;
    return true;
  }
  int NumParameters() const override { return evaluator_.n(); }

 private:
  Evaluator& evaluator_;
  double factor_;
};

// One parameter block of n values, residual_count residuals, both known only at run time.
class ScaledResiduals final : public ceres::CostFunction {
 public:
  ScaledResiduals(Evaluator& evaluator, int residual_count) : evaluator_(evaluator) {
    set_num_residuals(residual_count);
    mutable_parameter_block_sizes()->push_back(evaluator.n());
  }
  bool Evaluate(double const* const* parameters, double* residuals, double** jacobians) const override {
    return evaluator_.residuals(parameters[0], residuals, jacobians ? jacobians[0] : nullptr);
  }

 private:
  Evaluator& evaluator_;
};

// optimizer.h's convergence tests, in u, after every Ceres iteration; the budget; the trace.
class Monitor final : public ceres::IterationCallback {
 public:
  // evaluations_per_iteration: the most one more iteration may need. Levenberg-Marquardt needs 2 (the
  // candidate, then its Jacobian): Ceres logs an error when the Jacobian of an accepted step cannot be
  // evaluated, so the run stops before the budget could refuse it.
  Monitor(Evaluator& evaluator, const OptimizerOptions& options, const double* u,
          int evaluations_per_iteration, std::vector<IterationRecord>* trace)
      : evaluator_(evaluator),
        options_(options),
        u_(u),
        evaluations_per_iteration_(evaluations_per_iteration),
        trace_(trace) {}

  ceres::CallbackReturnType operator()(const ceres::IterationSummary& s) override {
    // For a rejected trust-region step Ceres reports the candidate's cost; the iterate stays where it was.
    if (s.iteration == 0 || s.step_is_successful) current_cost_ = s.cost / cost_factor;
    if (trace_) {
      // update_state_every_iteration: u_ holds the iterate of this iteration.
      trace_->push_back({s.iteration, current_cost_, evaluator_.evaluations, evaluator_.gradient_evaluations,
                         evaluator_.to_x(u_)});
    }
    if (evaluator_.error) return ceres::SOLVER_ABORT;
    if (converged(s)) {
      converged_ = true;
      return ceres::SOLVER_TERMINATE_SUCCESSFULLY;
    }
    if (evaluator_.budget_left() < evaluations_per_iteration_) {
      budget_stopped_ = true;
      detail_ = std::to_string(evaluator_.evaluations) + " of max_evaluations " +
                std::to_string(evaluator_.evaluations + evaluator_.budget_left()) + " spent";
      if (evaluator_.budget_left() > 0) detail_ += " (an iteration needs up to 2)";
      return ceres::SOLVER_TERMINATE_SUCCESSFULLY;
    }
    return ceres::SOLVER_CONTINUE;
  }

  bool converged_ = false, budget_stopped_ = false;
  std::string detail_;
  double cost_factor = 1.0;  // what the library's costs are multiplied by (ScaledFunction)

 private:
  bool converged(const ceres::IterationSummary& s) {
    if (s.gradient_max_norm <= options_.gradient_tolerance) {  // |grad_u|_inf
      detail_ = "gradient max norm " + brief(s.gradient_max_norm) + " <= gradient_tolerance " +
                brief(options_.gradient_tolerance);
      return true;
    }
    if (s.iteration == 0 || !s.step_is_valid) return false;
    // A trust-region step that was rejected but is already shorter than the tolerance counts too: the
    // radius has shrunk below it around the current point.
    // Not after a line search's first step, whose length only reflects the initial inverse Hessian (the
    // identity in z) and so the cost's scale.
    // A quasi-Newton step is short also where its inverse-Hessian estimate is poor (a kink or noise in the
    // cost seen by a short step): line searches need two short steps in a row.
    const bool line_search = options_.kind == OptimizerKind::kBFGS || options_.kind == OptimizerKind::kLBFGS;
    const bool first_line_search_step = s.iteration == 1 && line_search;
    short_steps_ = s.step_norm < options_.step_tolerance && !first_line_search_step ? short_steps_ + 1 : 0;
    if (short_steps_ >= (line_search ? 2 : 1)) {
      detail_ = "step " + brief(s.step_norm) + " < step_tolerance " + brief(options_.step_tolerance);
      return true;
    }
    const double previous_cost = s.cost + s.cost_change;
    if (s.step_is_successful &&
        std::abs(s.cost_change) <= options_.cost_tolerance * std::abs(previous_cost)) {
      detail_ = "cost change " + brief(s.cost_change) + " <= cost_tolerance " +
                brief(options_.cost_tolerance) + " x |cost| " + brief(std::abs(previous_cost));
      return true;
    }
    return false;
  }

  Evaluator& evaluator_;
  const OptimizerOptions& options_;
  const double* u_;
  const int evaluations_per_iteration_;
  std::vector<IterationRecord>* trace_;
  double current_cost_ = 0;
  int short_steps_ = 0;  // consecutive iterations with a step below step_tolerance
};

std::string one_line(std::string s) {
  std::replace(s.begin(), s.end(), '\n', ' ');
  return s;
}

// What made the points unusable, for a failure message ("" when nothing did).
std::string unusable_points(const Evaluator& e) {
  std::string s;
  if (e.infeasible_points > 0) s += std::to_string(e.infeasible_points) + " infeasible";
  if (e.not_finite_points > 0)
    s += (s.empty() ? "" : ", ") + std::to_string(e.not_finite_points) + " not finite (NaN)";
  return s.empty() ? s : " [points: " + s + "]";
}

// The reasons every optimizer shares, in order of precedence; "" when the library's own reason decides.
std::string common_termination(const Evaluator& e, bool converged, bool budget_stopped) {
  if (e.start == Evaluator::Start::kInfeasible)
    return "failed: cost could not be evaluated at x0 (infeasible)";
  if (e.start == Evaluator::Start::kNotFinite)
    return "failed: cost or its derivative is not finite (NaN) at x0";
  if (converged) return "converged";
  if (budget_stopped || e.refused) return "max_evaluations";
  return "";
}

template <typename CeresSummary>
std::string ceres_termination(const Evaluator& e, const Monitor& monitor, const CeresSummary& s,
                              const std::string& method) {
  std::string t = common_termination(e, monitor.converged_, monitor.budget_stopped_);
  if (!t.empty()) return t;
  switch (s.termination_type) {
    case ceres::CONVERGENCE:  // Ceres' remaining internal tests, e.g. the trust region collapsing
    case ceres::USER_SUCCESS:
      return "converged";
    case ceres::NO_CONVERGENCE:
      return e.budget_spent() ? "max_evaluations" : "failed: " + method + ": " + one_line(s.message);
    default:
      return "failed: " + method + ": " + one_line(s.message) + unusable_points(e);
  }
}

void fill(const Evaluator& e, OptimizerSummary& out) {
  out.evaluations = e.evaluations;
  out.gradient_evaluations = e.gradient_evaluations;
  out.x = e.best_x;              // x0 when nothing could be evaluated,
  out.final_cost = e.best_cost;  // and then +inf
}

template <typename CeresSummary>
void finish_ceres(const Evaluator& e, const Monitor& monitor, const CeresSummary& s,
                  const std::string& method, const OptimizerOptions& options, OptimizerSummary& out) {
  out.termination = ceres_termination(e, monitor, s, method);
  if (!monitor.detail_.empty())
    out.detail = monitor.detail_;
  else if (out.termination == "max_evaluations")
    out.detail = std::to_string(e.evaluations) + " of max_evaluations " +
                 std::to_string(options.max_evaluations) + " spent; further calls refused (" +
                 one_line(s.message) + ")";
  else
    out.detail = one_line(s.message);
  out.iterations = s.iterations.empty() ? 0 : s.iterations.back().iteration;
  fill(e, out);
}

void run_line_search(const Problem& problem, const std::vector<double>& x0, const OptimizerOptions& options,
                     OptimizerSummary& out) {
  Evaluator evaluator(problem, x0, problem.scale, options.max_evaluations);
  const bool start_usable = evaluator.prime(false);
  if (evaluator.error) std::rethrow_exception(evaluator.error);
  if (!start_usable) {
    out.termination = out.detail = common_termination(evaluator, false, false);
    return fill(evaluator, out);
  }
  std::vector<double> u(problem.n, 0.0);
  Monitor monitor(evaluator, options, u.data(), 1, options.trace ? &out.trace : nullptr);

  ceres::GradientProblemSolver::Options o;
  o.line_search_direction_type = options.kind == OptimizerKind::kBFGS ? ceres::BFGS : ceres::LBFGS;
  o.line_search_type = ceres::WOLFE;
  // The inverse Hessian rescaled by s.y / y.y after the first step (Nocedal & Wright eq. 6.20; see the
  // cost factor below).
  o.use_approximate_eigenvalue_bfgs_scaling = true;
  // Every iteration evaluates at least once, so the budget binds before the iteration limit.
  o.max_num_iterations = options.max_evaluations + 1;
  o.function_tolerance = 0;  // the tests are Monitor's
  o.gradient_tolerance = 0;
  o.parameter_tolerance = 0;
  o.logging_type = ceres::SILENT;
  o.minimizer_progress_to_stdout = false;
  o.update_state_every_iteration = true;
  o.callbacks.push_back(&monitor);
  std::string invalid;
  DRRLAB_CHECK(o.IsValid(&invalid), invalid);

  // The line search's first trial step is -grad in u (the initial inverse Hessian is the identity), whose
  // length is the cost's scale, not the distance to the minimum (a registration cost changes by ~1e-3 per
  // mm): the cost is divided by |grad_u(x0)| so that the first trial moves 1 unit of u, one physical
  // step. Ceres then rescales its inverse Hessian from the first step (approximate eigenvalue scaling).
  // The gradient tolerance therefore applies to grad_u / |grad_u(x0)|.
  double gnorm = 0;
  for (double g : evaluator.primed_gradient()) gnorm += g * g;
  gnorm = std::sqrt(gnorm);
  const double factor = std::isfinite(gnorm) && gnorm > 0 ? 1.0 / gnorm : 1.0;
  monitor.cost_factor = factor;
  ceres::GradientProblem gradient_problem(new ScaledFunction(evaluator, factor));  // owns the function
  ceres::GradientProblemSolver::Summary s;
  {
    const QuietGlog quiet;
    ceres::Solve(o, gradient_problem, u.data(), &s);
  }
  if (evaluator.error) std::rethrow_exception(evaluator.error);

  finish_ceres(evaluator, monitor, s, "line search", options, out);
}

void run_levenberg_marquardt(const Problem& problem, const std::vector<double>& x0,
                             const OptimizerOptions& options, OptimizerSummary& out) {
  Evaluator evaluator(problem, x0, problem.scale, options.max_evaluations);
  const bool start_usable = evaluator.prime(true);
  if (evaluator.error) std::rethrow_exception(evaluator.error);
  if (!start_usable) {
    out.termination = out.detail = common_termination(evaluator, false, false);
    return fill(evaluator, out);
  }
  std::vector<double> u(problem.n, 0.0);
  Monitor monitor(evaluator, options, u.data(), 2, options.trace ? &out.trace : nullptr);

  ceres::Problem ceres_problem;  // owns the cost function
  ceres_problem.AddResidualBlock(new ScaledResiduals(evaluator, problem.residual_count), nullptr, u.data());

  ceres::Solver::Options o;
  o.minimizer_type = ceres::TRUST_REGION;
  o.trust_region_strategy_type = ceres::LEVENBERG_MARQUARDT;
  o.linear_solver_type = ceres::DENSE_NORMAL_CHOLESKY;
  o.max_num_iterations = options.max_evaluations + 1;  // as above: the budget binds first
  o.function_tolerance = 0;
  o.gradient_tolerance = 0;
  o.parameter_tolerance = 0;
  o.num_threads = 1;
  o.logging_type = ceres::SILENT;
  o.minimizer_progress_to_stdout = false;
  o.update_state_every_iteration = true;
  o.callbacks.push_back(&monitor);
  std::string invalid;
  DRRLAB_CHECK(o.IsValid(&invalid), invalid);

  ceres::Solver::Summary s;
  {
    const QuietGlog quiet;
    ceres::Solve(o, &ceres_problem, &s);
  }
  if (evaluator.error) std::rethrow_exception(evaluator.error);

  finish_ceres(evaluator, monitor, s, "levenberg-marquardt", options, out);
}

// Nelder-Mead. NLopt (nldrmd.c) builds vertex k of its initial simplex from its best point so far, not
// from x0: once a vertex improves on x0 the simplex becomes a staircase. To make the simplex exactly
// {x0, x0 + initial_step_k e_k}, the vertices are evaluated here first, NLopt's rule is replayed on their
// values to learn which earlier vertex j = from[k] (or x0: -1) NLopt will start vertex k from, and NLopt
// runs in variables w with unit steps and the affine map
//   x = x0 + M w,   M e_k = s_k e_k - s_j e_j (j = from[k]; no second term for x0),
// which takes NLopt's staircase vertex v_k = v_j + e_k to x0 + s_k e_k. Its first n + 1 calls, at those
// vertices, are answered from the values already computed (not counted twice). Reflection, expansion,
// contraction and shrinking are affine combinations of vertices compared by cost, so the run in x is
// the textbook one from the textbook simplex.
class NelderMead {
 public:
  NelderMead(const Problem& problem, const std::vector<double>& x0, const OptimizerOptions& options,
             OptimizerSummary& out)
      : problem_(problem),
        x0_(x0),
        options_(options),
        out_(out),
        n_(problem.n),
        evaluator_(problem, x0, problem.scale, options.max_evaluations),
        x_(x0) {}

  void run() {
    if (!evaluate_simplex()) return finish("");
    nlopt::opt opt(nlopt::LN_NELDERMEAD, static_cast<unsigned>(n_));
    opt_ = &opt;
    opt.set_min_objective(&NelderMead::objective, this);
    opt.set_initial_step(std::vector<double>(n_, 1.0));
    opt.set_xtol_abs(step_tolerance_in_w());
    opt.set_ftol_rel(options_.cost_tolerance);
    opt.set_maxeval(options_.max_evaluations);
    std::vector<double> w(n_, 0.0);
    double f = 0;
    std::string reason;
    try {
      const nlopt::result r = opt.optimize(w, f);
      if (r == nlopt::MAXEVAL_REACHED) {
        reason = "max_evaluations";
      } else if (r == nlopt::SUCCESS || r == nlopt::FTOL_REACHED || r == nlopt::XTOL_REACHED) {
        reason = "converged";
        out_.detail =
            r == nlopt::FTOL_REACHED
                ? "simplex costs within cost_tolerance " + brief(options_.cost_tolerance) + " (relative)"
                : "simplex within step_tolerance " + brief(options_.step_tolerance) +
                      " of its centroid in every parameter (or collapsed to rounding)";
      } else {
        reason = "failed: nelder-mead: nlopt result " + std::to_string(static_cast<int>(r));
      }
    } catch (const nlopt::forced_stop&) {
      // objective() stopped it: the problem threw (rethrown in finish) or a call came past the budget.
      reason = "failed: nelder-mead: stopped";
    } catch (const nlopt::roundoff_limited&) {
      reason = "failed: nelder-mead: roundoff limited";
    } catch (const std::runtime_error& e) {
      reason = "failed: nelder-mead: " + one_line(e.what());
    }
    finish(reason);
  }

 private:
  // x0 and x0 + s_k e_k, in order; false when the run ends here (x0 unusable, budget, exception).
  bool evaluate_simplex() {
    const double* s = problem_.initial_step.data();
    vertex_cost_.assign(n_ + 1, HUGE_VAL);
    from_.assign(n_, -1);
    if (!evaluate(x0_.data(), vertex_cost_[0])) return false;
    if (evaluator_.start != Evaluator::Start::kUsable) return false;
    int best = -1;  // NLopt's current point: x0
    for (int k = 0; k < n_; ++k) {
      if (evaluator_.budget_spent()) return false;
      std::vector<double> vertex = x0_;
      vertex[k] = x0_[k] + s[k];
      if (!evaluate(vertex.data(), vertex_cost_[k + 1]) && evaluator_.error) return false;
      from_[k] = best;
      if (vertex_cost_[k + 1] <= vertex_cost_[best + 1]) best = k;  // CHECK_EVAL's "fc <= *minf"
    }
    // NLopt's w-coordinates of each vertex: v_k = v_from[k] + e_k.
    expected_w_.assign(n_ + 1, std::vector<double>(n_, 0.0));
    for (int k = 0; k < n_; ++k) {
      expected_w_[k + 1] = expected_w_[from_[k] + 1];
      expected_w_[k + 1][k] += 1.0;
    }
    return true;
  }

  // NLopt stops when every coordinate of every vertex lies within xtol_w of the centroid, in w. With
  // t_k = tol min_i (scale_i / s_i) / (1 + |K_i|) over the rows i that column k of M touches (K_i: the
  // vertices started from vertex i), every vertex then lies within step_tolerance of the centroid in every
  // z_i: the test of optimizer.h, exactly when no vertex of the initial simplex improved (M diagonal), and
  // up to (1 + max |K_i|) times stricter otherwise.
  std::vector<double> step_tolerance_in_w() const {
    std::vector<int> started_from(n_, 0);
    for (int k = 0; k < n_; ++k)
      if (from_[k] >= 0) ++started_from[from_[k]];
    auto row_bound = [&](int i) {
      return problem_.scale[i] / problem_.initial_step[i] / (1.0 + started_from[i]);
    };
    std::vector<double> t(n_);
    for (int k = 0; k < n_; ++k) {
      double bound = row_bound(k);
      if (from_[k] >= 0) bound = std::min(bound, row_bound(from_[k]));
      t[k] = options_.step_tolerance * bound;
    }
    return t;
  }

  static double objective(unsigned /*n*/, const double* w, double* /*gradient: always null*/, void* data) {
    auto& self = *static_cast<NelderMead*>(data);
    const int call = self.calls_++;
    if (call <= self.n_ && std::equal(w, w + self.n_, self.expected_w_[call].begin()))
      return self.vertex_cost_[call];  // evaluated in evaluate_simplex
    const double* s = self.problem_.initial_step.data();
    for (int i = 0; i < self.n_; ++i) self.x_[i] = self.x0_[i];
    for (int k = 0; k < self.n_; ++k) {
      self.x_[k] += s[k] * w[k];
      if (self.from_[k] >= 0) self.x_[self.from_[k]] -= s[self.from_[k]] * w[k];
    }
    double f = HUGE_VAL;
    self.evaluate(self.x_.data(), f);
    // An exception must not cross NLopt's C frames; nor may NLopt go on past the budget.
    if (self.evaluator_.error || self.evaluator_.refused) self.opt_->force_stop();
    return f;
  }

  // f: the cost, or HUGE_VAL where it cannot be used. Records improvements of the best vertex.
  bool evaluate(const double* x, double& f) {
    const int best_before = evaluator_.best_evaluation;
    double value = 0;
    const bool usable = evaluator_.cost_at_x(x, &value, nullptr);
    f = usable ? value : HUGE_VAL;
    if (evaluator_.best_evaluation != best_before) {
      if (options_.trace)
        out_.trace.push_back({improvements_, value, evaluator_.evaluations, 0, evaluator_.best_x});
      ++improvements_;
    }
    return usable;
  }

  void finish(const std::string& nlopt_reason) {
    if (evaluator_.error) std::rethrow_exception(evaluator_.error);
    const std::string common = common_termination(evaluator_, false, false);
    if (!common.empty())
      out_.termination = common;
    else if (nlopt_reason.empty())  // evaluate_simplex stopped: only the budget can have done that
      out_.termination = "max_evaluations";
    else
      out_.termination = nlopt_reason;
    if (out_.termination == "max_evaluations")
      out_.detail = std::to_string(evaluator_.evaluations) + " of max_evaluations " +
                    std::to_string(options_.max_evaluations) + " spent";
    else if (out_.termination.rfind("failed", 0) == 0 && out_.detail.empty())
      out_.detail = out_.termination + unusable_points(evaluator_);
    out_.iterations = std::max(0, improvements_ - 1);
    fill(evaluator_, out_);
    out_.gradient_evaluations = 0;
  }

  const Problem& problem_;
  const std::vector<double>& x0_;
  const OptimizerOptions& options_;
  OptimizerSummary& out_;
  const int n_;
  Evaluator evaluator_;
  nlopt::opt* opt_ = nullptr;
  std::vector<double> x_;
  std::vector<double> vertex_cost_;
  std::vector<int> from_;
  std::vector<std::vector<double>> expected_w_;
  int calls_ = 0, improvements_ = 0;
};

}  // namespace

OptimizerSummary minimize(const Problem& problem, const std::vector<double>& x0,
                          const OptimizerOptions& options) {
  const auto t0 = std::chrono::steady_clock::now();
  validate(problem, x0, options);
  OptimizerSummary out;
  switch (options.kind) {
    case OptimizerKind::kBFGS:
    case OptimizerKind::kLBFGS:
      run_line_search(problem, x0, options, out);
      break;
    case OptimizerKind::kNelderMead:
      NelderMead(problem, x0, options, out).run();
      break;
    case OptimizerKind::kLevenbergMarquardt:
      run_levenberg_marquardt(problem, x0, options, out);
      break;
  }
  out.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return out;
}

}  // namespace drrlab::registration
