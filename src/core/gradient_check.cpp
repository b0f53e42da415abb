#include "core/gradient_check.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <limits>

#include "core/error.h"

namespace drrlab {

namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();
constexpr double kInf = std::numeric_limits<double>::infinity();

const char* reference_name(GradientReference r) {
  switch (r) {
    case GradientReference::kNumeric:
      return "numeric";
    case GradientReference::kAnalytic:
      return "analytic";
    case GradientReference::kAbsolute:
      return "absolute";
  }
  return "?";
}

// x / s with 0 / 0 = 0 (both derivatives vanish there: agreement) and x / 0 = inf for x > 0.
double ratio(double x, double s) {
  if (s == 0.0 && x == 0.0) return 0.0;
  if (s == 0.0 && x > 0.0) return kInf;
  return x / s;
}

void check_steps(const std::vector<double>& p0, const std::vector<double>& h, size_t analytic_count,
                 const GradientCheckOptions& options) {
  if (h.size() != p0.size())
    fail("check_gradient",
         std::to_string(h.size()) + " steps for " + std::to_string(p0.size()) + " parameters");
  if (analytic_count != p0.size())
    fail("check_gradient", std::to_string(analytic_count) + " analytic derivatives for " +
                               std::to_string(p0.size()) + " parameters");
  if (!options.names.empty() && options.names.size() != p0.size())
    fail("check_gradient",
         std::to_string(options.names.size()) + " names for " + std::to_string(p0.size()) + " parameters");
  for (size_t k = 0; k < h.size(); ++k)
    if (!(h[k] > 0.0 && std::isfinite(h[k])))
      fail("check_gradient", "step " + std::to_string(k) + " is not positive and finite");
}

GradientCheckRow compare(const std::vector<double>& analytic, std::vector<double> numeric,
                         const GradientCheckOptions& options, const std::string& name, double h) {
  GradientCheckRow row;
  row.name = name;
  row.h = h;
  double se = 0, sa = 0, sn = 0, max_ref = 0;
  size_t finite = 0;
  for (size_t i = 0; i < numeric.size(); ++i) {
    if (!options.mask.empty() && !options.mask[i]) continue;
    ++row.compared;
    const double an = analytic[i], nu = numeric[i];
    if (!std::isfinite(an) || !std::isfinite(nu)) {
      if (row.nonfinite++ == 0) row.max_index = i;
      continue;
    }
    const double e = an - nu;
    se += e * e;
    sa += an * an;
    sn += nu * nu;
    ++finite;
    if (row.nonfinite == 0 && (finite == 1 || std::abs(e) > row.max_abs)) row.max_index = i;
    row.max_abs = std::max(row.max_abs, std::abs(e));
    const double ref = options.relative_to == GradientReference::kAnalytic ? an : nu;
    max_ref = std::max(max_ref, std::abs(ref));
  }
  row.numeric = std::move(numeric);
  // Without quiet-NaN arithmetic or comparisons (callers may trap FE_INVALID): NaN is assigned.
  if (row.compared == 0) {  // a vacuous check
    row.rms_diff = row.max_abs = row.scale = row.max_scale = row.rel_rms = row.rel_max = kNaN;
    row.rms_analytic = row.rms_numeric = kNaN;
    return row;
  }
  const double n = static_cast<double>(std::max<size_t>(finite, 1));  // the sums are 0 without finite values
  row.rms_analytic = std::sqrt(sa / n);
  row.rms_numeric = std::sqrt(sn / n);
  if (options.relative_to == GradientReference::kAbsolute) {
    row.scale = row.max_scale = 1.0;
  } else {
    const double rms_ref =
        options.relative_to == GradientReference::kAnalytic ? row.rms_analytic : row.rms_numeric;
    row.scale = std::max(rms_ref, options.scale_floor);
    row.max_scale = std::max(max_ref, options.scale_floor);
  }
  if (row.nonfinite > 0) {
    row.rms_diff = row.max_abs = row.rel_rms = row.rel_max = kNaN;
    return row;
  }
  row.rms_diff = std::sqrt(se / n);
  row.rel_rms = ratio(row.rms_diff, row.scale);
  row.rel_max = ratio(row.max_abs, row.max_scale);
  return row;
}

std::string format(const char* fmt, double v) {
  char buf[64];
  std::snprintf(buf, sizeof buf, fmt, v);
  return buf;
}

}  // namespace

const GradientCheckRow& GradientCheckReport::param(size_t k) const {
  if (k >= rows.size())
    fail("gradient check " + label,
         "no parameter " + std::to_string(k) + " (" + std::to_string(rows.size()) + " parameters)");
  return rows[k];
}

const GradientCheckRow& GradientCheckReport::param(const std::string& name) const {
  for (const GradientCheckRow& row : rows)
    if (row.name == name) return row;
  fail("gradient check " + label, "no parameter named " + name);
}

const GradientCheckRow& GradientCheckReport::worst() const {
  if (rows.empty()) fail("gradient check " + label, "no parameters");
  const GradientCheckRow* w = &rows.front();
  for (const GradientCheckRow& row : rows) {
    if (std::isnan(w->rel_rms)) break;
    if (std::isnan(row.rel_rms) || row.rel_rms > w->rel_rms) w = &row;
  }
  return *w;
}

std::string GradientCheckReport::to_string() const {
  std::string out = "gradient check";
  if (!label.empty()) out += " " + label;
  out += ": Richardson central differences, " + std::to_string(outputs) + " outputs, relative to " +
         reference_name(relative_to);
  if (scale_floor > 0) out += format(" (floor %.3g)", scale_floor);
  out += "\n";
  char line[256];
  std::snprintf(line, sizeof line, "  %-10s %9s %8s %10s %10s %10s %-13s %10s %10s %10s\n", "parameter", "h",
                "compared", "rel RMS", "rel max", "max |diff|", "at", "scale", "RMS an", "RMS num");
  out += line;
  for (const GradientCheckRow& r : rows) {
    std::string at = std::to_string(r.max_index);
    if (cols > 0)
      at = "(" + std::to_string(r.max_index % static_cast<size_t>(cols)) + ", " +
           std::to_string(r.max_index / static_cast<size_t>(cols)) + ")";
    std::snprintf(line, sizeof line, "  %-10s %9.3g %8zu %10.3e %10.3e %10.3e %-13s %10.3e %10.3e %10.3e",
                  r.name.c_str(), r.h, r.compared, r.rel_rms, r.rel_max, r.max_abs, at.c_str(), r.scale,
                  r.rms_analytic, r.rms_numeric);
    out += line;
    if (r.nonfinite > 0) out += " (" + std::to_string(r.nonfinite) + " non-finite)";
    out += "\n";
  }
  return out;
}

std::vector<double> central_difference(const GradientFunction& f, const std::vector<double>& p0, size_t k,
                                       double h) {
  if (k >= p0.size())
    fail("central_difference",
         "no parameter " + std::to_string(k) + " (" + std::to_string(p0.size()) + " parameters)");
  const auto at = [&](double step) {
    std::vector<double> p = p0;
    p[k] += step;
    return f(p);
  };
  const std::vector<double> up = at(h), um = at(-h);
  if (um.size() != up.size())
    fail("central_difference", "the function's output size changes with its parameters");
  std::vector<double> d(up.size());
  for (size_t i = 0; i < d.size(); ++i) d[i] = (up[i] - um[i]) / (2.0 * h);
  return d;
}

std::vector<double> richardson_derivative(const GradientFunction& f, const std::vector<double>& p0, size_t k,
                                          double h) {
  const std::vector<double> d1 = central_difference(f, p0, k, h);        // D(h)
  const std::vector<double> d2 = central_difference(f, p0, k, 0.5 * h);  // D(h/2)
  if (d2.size() != d1.size())
    fail("richardson_derivative", "the function's output size changes with its parameters");
  std::vector<double> r(d1.size());
  for (size_t i = 0; i < r.size(); ++i) r[i] = (4.0 * d2[i] - d1[i]) / 3.0;
  return r;
}

GradientCheckReport check_gradient(const GradientFunction& f, const std::vector<double>& p0,
                                   const std::vector<double>& h,
                                   const std::vector<std::vector<double>>& analytic,
                                   const GradientCheckOptions& options) {
  check_steps(p0, h, analytic.size(), options);
  GradientCheckReport report;
  report.label = options.label;
  report.relative_to = options.relative_to;
  report.scale_floor = options.scale_floor;
  report.cols = options.cols;
  for (size_t k = 0; k < p0.size(); ++k) {
    std::vector<double> numeric = richardson_derivative(f, p0, k, h[k]);
    if (k == 0) report.outputs = numeric.size();
    if (numeric.size() != report.outputs)
      fail("check_gradient", "the function's output size changes with its parameters");
    if (analytic[k].size() != numeric.size())
      fail("check_gradient " + options.label, "analytic derivative " + std::to_string(k) + " has " +
                                                  std::to_string(analytic[k].size()) + " values for " +
                                                  std::to_string(numeric.size()) + " outputs");
    if (!options.mask.empty() && options.mask.size() != numeric.size())
      fail("check_gradient " + options.label, "mask of " + std::to_string(options.mask.size()) +
                                                  " values for " + std::to_string(numeric.size()) +
                                                  " outputs");
    const std::string name = options.names.empty() ? "p" + std::to_string(k) : options.names[k];
    report.rows.push_back(compare(analytic[k], std::move(numeric), options, name, h[k]));
  }
  return report;
}

GradientCheckReport check_scalar_gradient(const ScalarGradientFunction& f, const std::vector<double>& p0,
                                          const std::vector<double>& h,
                                          const std::vector<double>& analytic_gradient,
                                          const GradientCheckOptions& options) {
  std::vector<std::vector<double>> analytic;
  for (double g : analytic_gradient) analytic.push_back({g});
  return check_gradient([&](const std::vector<double>& p) { return std::vector<double>{f(p)}; }, p0, h,
                        analytic, options);
}

}  // namespace drrlab
