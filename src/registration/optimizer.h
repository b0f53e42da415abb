// drrlab: the optimizers of 2D/3D registration (seed 2.3; 9.3 for Levenberg-Marquardt), over a
// generic problem in n parameters, with physical scaling.
//
//   bfgs                 Ceres GradientProblemSolver, BFGS directions, Wolfe line search (the seed's choice)
//   lbfgs                the same with L-BFGS directions
//   nelder-mead          NLopt's Nelder-Mead (derivative free); the initial simplex is x0 plus one
//                        physical step per parameter (Problem::initial_step), never a fraction of x0
//   levenberg-marquardt  Ceres' trust-region LM on a least-squares form (Problem::residuals)
//
// Scaling. Every optimizer works in the scaled variables z = (x - x0) / scale (one physical unit
// per parameter, e.g. 1 mm for a translation and the angle that moves a point at the anatomy's
// radius by 1 mm for a rotation); tolerances are in z. Expressing x in other units (metres and
// milliradians) with the scales converted alike therefore gives the same iterates, up to rounding
// (../shared/stiff-cases.md, "Optimisers").
//
// Counting. evaluations counts every call of the cost (or residuals), gradient_evaluations the calls
// that asked for the gradient (or Jacobian): a line-search step that needs only the value asks for no
// gradient.
#pragma once

#include <functional>
#include <string>
#include <vector>

namespace drrlab::registration {

enum class OptimizerKind { kBFGS, kLBFGS, kNelderMead, kLevenbergMarquardt };

// "bfgs", "lbfgs", "nelder-mead", "levenberg-marquardt"; throws drrlab::Error naming `what` otherwise.
OptimizerKind parse_optimizer(const std::string& name, const std::string& what);
std::string to_string(OptimizerKind kind);
// Whether the optimizer asks for derivatives (the gradient of Problem::cost; for levenberg-marquardt the
// Jacobian of Problem::residuals) / needs Problem::residuals.
bool uses_gradient(OptimizerKind kind);
bool uses_residuals(OptimizerKind kind);

struct Problem {
  int n = 0;                         // parameters
  std::vector<double> scale;         // per parameter, > 0: the physical unit of z (see above)
  std::vector<double> initial_step;  // per parameter, > 0: Nelder-Mead's simplex step (units of x)
  // The cost to minimise at x (n values). When gradient is non-null, also d cost / dx (n values).
  // Returns false when the cost cannot be evaluated there (outside the renderer's domain): the
  // optimizer treats the point as infeasible (a line search shortens its step, Nelder-Mead sees +inf).
  std::function<bool(const double* x, double* cost, double* gradient)> cost;
  // Least-squares form (levenberg-marquardt only): cost = 1/2 sum_i r_i^2 with residual_count residuals.
  // When jacobian is non-null, also J (residual_count x n, row-major) = d r / dx.
  int residual_count = 0;
  std::function<bool(const double* x, double* residuals, double* jacobian)> residuals;
};

struct OptimizerOptions {
  OptimizerKind kind = OptimizerKind::kBFGS;
  int max_evaluations = 200;  // cost (or residual) calls; the run stops at the budget
  // Convergence in the scaled variables z: a step shorter than step_tolerance, or a relative cost
  // decrease below cost_tolerance (gradient-based: also |grad_z| below gradient_tolerance).
  double step_tolerance = 1e-3;
  double cost_tolerance = 1e-9;
  double gradient_tolerance = 1e-8;
  bool trace = false;  // record OptimizerSummary::trace
};

struct IterationRecord {
  int iteration = 0;
  double cost = 0;
  int evaluations = 0, gradient_evaluations = 0;  // so far
  std::vector<double> x;
};

struct OptimizerSummary {
  std::vector<double> x;  // the best point evaluated (Nelder-Mead: the best vertex)
  double final_cost = 0;  // the cost at x
  int evaluations = 0;
  int gradient_evaluations = 0;
  int iterations = 0;
  // "converged", "max_evaluations", or "failed: <why>" (e.g. "failed: line search" or a cost that
  // could not be evaluated at x0).
  std::string termination;
  // The same in words, for a log: which test converged (e.g. "step 4.2e-11 < step_tolerance 1e-10"),
  // what the budget stopped, or the library's message. Not meant to be parsed.
  std::string detail;
  std::vector<IterationRecord> trace;  // options.trace only
  double seconds = 0;
  bool ok() const { return termination == "converged" || termination == "max_evaluations"; }
};

// Minimises problem.cost (or 1/2 |residuals|^2) from x0. Throws drrlab::Error on an inconsistent
// problem (sizes, non-positive scales or steps, a missing function for the optimizer).
OptimizerSummary minimize(const Problem& problem, const std::vector<double>& x0,
                          const OptimizerOptions& options);

}  // namespace drrlab::registration
