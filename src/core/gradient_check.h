// drrlab: a gradient checker for analytic derivatives (Ceres' GradientChecker in spirit).
//
// It differentiates a function of a parameter vector numerically, by Richardson-extrapolated
// central differences, compares the result per parameter with the analytic derivative, and
// returns a report (not a verdict): tests assert on its rows and print its table on failure,
//     EXPECT_LT(report.param(k).rel_rms, tol) << report.to_string();
//
// Numeric derivative of every output of f along parameter k, step h = h_k, e_k the k-th unit vector:
//     D(h) = (f(p + h e_k) - f(p - h e_k)) / 2h                 error O(h^2)
//     R    = (4 D(h/2) - D(h)) / 3                              error O(h^4)
// (the h^2 terms of the two Taylor series cancel; four evaluations of f per parameter). The
// error is O(h^4) only where f is smooth (C^5) within +-h of p; across a kink, an edge or a cell
// face R is O(h) accurate at best, and the mask leaves such outputs out. Rounding adds about
// eps |f| / h, so h trades truncation (h^4) against rounding (1/h).
//
// Per parameter, over the compared outputs i (mask[i] != 0; all of them when the mask is empty),
// with e_i = analytic_i - numeric_i and ref_i the reference of the scale (options.relative_to):
//     rms_diff  = sqrt(mean_i e_i^2)          max_abs = max_i |e_i|, at output max_index
//     scale     = max(sqrt(mean_i ref_i^2), scale_floor)          (1 for kAbsolute)
//     max_scale = max(max_i |ref_i|, scale_floor)                  (1 for kAbsolute)
//     rel_rms   = rms_diff / scale            rel_max = max_abs / max_scale
// so rel_rms = |analytic - numeric|_2 / |ref|_2 (the relative RMS) without a floor, and for a
// single output |e| / max(|ref|, scale_floor). A zero scale gives 0 where the difference is 0
// too and +inf otherwise; a non-finite analytic or numeric value among the compared outputs
// makes rms_diff, max_abs, rel_rms and rel_max NaN (so every `<` tolerance test fails; the
// scale and the RMS values are then those of the finite outputs), and no compared output at
// all makes every statistic NaN (a vacuous check fails). The checker itself does no arithmetic
// on NaN, so it runs under FE_INVALID traps as long as f and the analytic values are finite.
#pragma once

#include <cstddef>
#include <functional>
#include <string>
#include <vector>

namespace drrlab {

// f: R^n -> R^m (an image of m pixels, a point, several channels concatenated).
using GradientFunction = std::function<std::vector<double>(const std::vector<double>& params)>;
// f: R^n -> R.
using ScalarGradientFunction = std::function<double(const std::vector<double>& params)>;

// What the relative errors are relative to.
enum class GradientReference {
  kNumeric,   // the numeric derivative (default)
  kAnalytic,  // the analytic derivative
  kAbsolute,  // nothing: rel_rms = rms_diff, rel_max = max_abs
};

struct GradientCheckOptions {
  std::string label;               // names the check in to_string()
  std::vector<std::string> names;  // one per parameter; empty: p0, p1, ...
  std::vector<char> mask;          // one per output, non-zero: compared; empty: all compared
  GradientReference relative_to = GradientReference::kNumeric;
  double scale_floor = 0.0;  // lower bound of scale and max_scale (see above)
  int cols = 0;              // > 0: outputs are images of `cols` columns; to_string gives (col, row)
};

// One parameter's comparison (the formulas above).
struct GradientCheckRow {
  std::string name;
  double h = 0.0;               // the step
  size_t compared = 0;          // outputs compared (the mask's count)
  size_t nonfinite = 0;         // compared outputs with a non-finite analytic or numeric value
  double rms_diff = 0.0;        // RMS of analytic - numeric
  double max_abs = 0.0;         // max |analytic - numeric|
  size_t max_index = 0;         // the output where max_abs is (the first non-finite one if any)
  double scale = 0.0;           // the denominator of rel_rms
  double max_scale = 0.0;       // the denominator of rel_max
  double rel_rms = 0.0;         // rms_diff / scale
  double rel_max = 0.0;         // max_abs / max_scale
  double rms_analytic = 0.0;    // RMS of the analytic derivative over the compared finite outputs
  double rms_numeric = 0.0;     // RMS of the numeric derivative over the compared finite outputs
  std::vector<double> numeric;  // R for every output (compared or not)
};

struct GradientCheckReport {
  std::string label;
  GradientReference relative_to = GradientReference::kNumeric;
  double scale_floor = 0.0;
  int cols = 0;
  size_t outputs = 0;                  // m
  std::vector<GradientCheckRow> rows;  // one per parameter, in order

  size_t size() const { return rows.size(); }
  // Row of parameter k, or of the parameter named `name`; throws drrlab::Error if there is none.
  const GradientCheckRow& param(size_t k) const;
  const GradientCheckRow& param(const std::string& name) const;
  // The row with the largest rel_rms (a NaN counts as the largest); throws if there are no rows.
  const GradientCheckRow& worst() const;
  // A table, one line per parameter: name, h, compared, rel RMS, rel max, max |diff| and where,
  // scale, RMS of the analytic and numeric derivatives; headed by the label and the scale's reference.
  std::string to_string() const;
};

// D(h) (above) for every output of f at p0 along parameter k, f evaluated at p0 +- h e_k.
std::vector<double> central_difference(const GradientFunction& f, const std::vector<double>& p0, size_t k,
                                       double h);

// R (above) for every output of f at p0 along parameter k with step h.
std::vector<double> richardson_derivative(const GradientFunction& f, const std::vector<double>& p0, size_t k,
                                          double h);

// Compares analytic[k] (the derivative of every output along parameter k; one per parameter,
// each of f's output size) with R at p0 with step h[k] (one per parameter, > 0). Throws
// drrlab::Error on mismatched sizes or a step that is not positive and finite.
GradientCheckReport check_gradient(const GradientFunction& f, const std::vector<double>& p0,
                                   const std::vector<double>& h,
                                   const std::vector<std::vector<double>>& analytic,
                                   const GradientCheckOptions& options = {});

// The scalar form, f: R^n -> R against its analytic gradient (one value per parameter): every
// row compares one output (rel_rms = rel_max = |e| / max(|ref|, scale_floor)).
GradientCheckReport check_scalar_gradient(const ScalarGradientFunction& f, const std::vector<double>& p0,
                                          const std::vector<double>& h,
                                          const std::vector<double>& analytic_gradient,
                                          const GradientCheckOptions& options = {});

}  // namespace drrlab
