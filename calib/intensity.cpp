#include "calib/intensity.h"

#include <tbb/parallel_for.h>

#include <Eigen/Dense>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <limits>
#include <nlohmann/json.hpp>

#include "core/error.h"
#include "registration/optimizer.h"

namespace drrlab::calib {

namespace {

std::string num(double x) {
  if (std::isnan(x)) return "NaN";
  if (std::isinf(x)) return x > 0 ? "inf" : "-inf";
  return nlohmann::json(x).dump();
}

std::string pixel_name(size_t p, int cols) {
  return "pixel (" + std::to_string(p % static_cast<size_t>(cols)) + ", " +
         std::to_string(p / static_cast<size_t>(cols)) + ")";
}

void validate(const IntensityProblem& pb) {
  const std::string& what = pb.what;
  if (pb.cols <= 0 || pb.rows <= 0 || pb.cols > 65536 || pb.rows > 65536)
    fail(what, "the images must have 1 to 65536 columns and rows, got " + std::to_string(pb.cols) + " x " +
                   std::to_string(pb.rows));
  if (!(pb.mu_per_mm > 0 && std::isfinite(pb.mu_per_mm)))
    fail(what, "mu_per_mm: must be finite and > 0 (1/mm), got " + num(pb.mu_per_mm));
  if (pb.images.size() < 4)
    fail(what,
         "needs at least 4 images (the flat field and 3 slabs: 3 unknowns c, k0, beta and one more "
         "to check the fit), got " +
             std::to_string(pb.images.size()));
  if (pb.images.size() > 64) fail(what, "at most 64 images, got " + std::to_string(pb.images.size()));
  if (pb.images[0].thickness_mm != 0.0)
    fail(what, pb.images[0].name + ": the first image must be the flat field (thickness 0 mm), got " +
                   num(pb.images[0].thickness_mm) + " mm");
  const size_t n = static_cast<size_t>(pb.cols) * static_cast<size_t>(pb.rows);
  for (size_t i = 0; i < pb.images.size(); ++i) {
    const SlabImage& im = pb.images[i];
    if (!std::isfinite(im.thickness_mm) || im.thickness_mm < 0)
      fail(what, im.name + ": thickness_mm must be finite and >= 0, got " + num(im.thickness_mm));
    if (i > 0 && !(im.thickness_mm > pb.images[i - 1].thickness_mm))
      fail(what, im.name + ": thickness_mm " + num(im.thickness_mm) + " does not increase (the previous is " +
                     num(pb.images[i - 1].thickness_mm) +
                     " mm): the slabs must be listed thinnest first, no "
                     "thickness twice");
    if (im.I.size() != n)
      fail(what, im.name + ": has " + std::to_string(im.I.size()) + " pixels, the flat field " +
                     std::to_string(pb.cols) + " x " + std::to_string(pb.rows));
    for (size_t p = 0; p < n; ++p)
      if (!std::isfinite(im.I[p]))
        fail(what, im.name + ": " + pixel_name(p, pb.cols) + " is " + num(im.I[p]));
  }
  if (pb.geometry) {
    const SlabGeometry& g = *pb.geometry;
    if (!(g.source_to_detector_mm > 0 && std::isfinite(g.source_to_detector_mm)))
      fail(what, "slab_geometry.source_to_detector_mm: must be finite and > 0");
    if (!(g.spacing_mm.allFinite() && g.spacing_mm.minCoeff() > 0))
      fail(what, "slab_geometry.spacing_mm: must be finite and > 0");
    if (!g.principal_point_px.allFinite()) fail(what, "slab_geometry.principal_point_px: must be finite");
  }
}

// Linear least squares of y on (s, 1): y ~ A s + B. Returns false when s does not vary.
bool fit_line(const std::vector<double>& s, const std::vector<double>& y, double& A, double& B) {
  const double n = static_cast<double>(s.size());
  double S1 = 0, S2 = 0, Y1 = 0, SY = 0;
  for (size_t i = 0; i < s.size(); ++i) S1 += s[i], S2 += s[i] * s[i], Y1 += y[i], SY += s[i] * y[i];
  const double D = n * S2 - S1 * S1;
  if (!(D > 1e-300)) return false;
  A = (n * SY - S1 * Y1) / D;
  B = (Y1 - A * S1) / n;
  return true;
}

// Stage 1: eq. 6.27-6.34 over the pixels `used`. Fills line, Ib_line (c V) and btot_line (T + beta V).
LineFit line_fit(const IntensityProblem& pb, const std::vector<size_t>& used) {
  const size_t N = pb.images.size(), P = used.size();
  const std::vector<double> d = [&] {
    std::vector<double> x;
    for (const auto& im : pb.images) x.push_back(im.thickness_mm);
    return x;
  }();
  // The centred images X = [T_0 - T | ... | T_N-1 - T] (eq. 6.27-6.28), P x N, and G = X^T X.
  Eigen::MatrixXd X(static_cast<Eigen::Index>(P), static_cast<Eigen::Index>(N));
  tbb::parallel_for(size_t{0}, P, [&](size_t k) {
    const size_t p = used[k];
    double mean = 0;
    for (size_t i = 0; i < N; ++i) mean += pb.images[i].I[p];
    mean /= static_cast<double>(N);
    for (size_t i = 0; i < N; ++i)
      X(static_cast<Eigen::Index>(k), static_cast<Eigen::Index>(i)) = pb.images[i].I[p] - mean;
  });
  const Eigen::MatrixXd G = X.transpose() * X;
  double total = 0;  // sum of T_i(p)^2, the scale of "all equal"
  for (size_t k = 0; k < P; ++k)
    for (size_t i = 0; i < N; ++i) total += pb.images[i].I[used[k]] * pb.images[i].I[used[k]];
  // K = X X^T and G share their non-zero eigenvalues; K's eigenvector is X w / |X w| (eq. 6.29).
  const Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> es(G);
  const double lambda1 = es.eigenvalues()(static_cast<Eigen::Index>(N) - 1);
  if (!(lambda1 > 1e-24 * total))
    fail(pb.what, "the images are all equal: the slabs do not attenuate (no line to fit, eq. 6.29)");
  Eigen::VectorXd w = es.eigenvectors().col(static_cast<Eigen::Index>(N) - 1);
  LineFit fit;
  fit.explained_fraction = lambda1 / std::max(G.trace(), 1e-300);
  // t_i = (T_i - T) . V = (G w)_i / sqrt(lambda1) = sqrt(lambda1) w_i (eq. 6.30); V oriented so that the
  // flat field lies at the bright end (c > 0).
  Eigen::VectorXd t = std::sqrt(lambda1) * w;
  if (t(0) < t(static_cast<Eigen::Index>(N) - 1)) t = -t;
  fit.t.assign(t.data(), t.data() + N);

  // Eq. 6.31-6.32. The start: a grid over a = k0 mu (a d_max in [1e-3, 30]) with c and beta solved linearly.
  const double d_max = d.back(), mu = pb.mu_per_mm;
  double best_cost = std::numeric_limits<double>::infinity(), best_a = 0, best_c = 0, best_beta = 0;
  int best_k = -1;
  constexpr int kGrid = 400;
  std::vector<double> s(N);
  for (int k = 0; k < kGrid; ++k) {
    const double a = std::pow(10.0, -3.0 + (std::log10(30.0) + 3.0) * k / (kGrid - 1)) / d_max;
    for (size_t i = 0; i < N; ++i) s[i] = std::exp(-a * d[i]);
    double c = 0, beta = 0;
    if (!fit_line(s, fit.t, c, beta)) continue;
    double cost = 0;
    for (size_t i = 0; i < N; ++i) cost += (c * s[i] + beta - fit.t[i]) * (c * s[i] + beta - fit.t[i]);
    if (cost < best_cost) best_cost = cost, best_a = a, best_c = c, best_beta = beta, best_k = k;
  }
  if (best_k < 0 || !(best_c > 0))
    fail(pb.what, "the intensities do not fall with the slabs' thickness (eq. 6.31 has no fit with c > 0)");
  if (best_k == 0 || best_k == kGrid - 1)
    fail(pb.what, "the intensities do not fall exponentially with thickness: k0 mu_per_mm d_max would be " +
                      std::string(best_k == 0 ? "below 1e-3" : "above 30") +
                      " (check mu_per_mm and the thicknesses, and that the flat field is the brightest)");

  registration::Problem prob;
  prob.n = 3;
  const double unit_c = 1e-7 * best_c, unit_k0 = 1e-7 * best_a / mu;
  prob.scale = {unit_c, unit_k0, unit_c};
  prob.initial_step = {1e-3 * best_c, 1e-3 * best_a / mu, 1e-3 * best_c};
  prob.residual_count = static_cast<int>(N);
  prob.residuals = [&](const double* x, double* r, double* J) {
    for (size_t i = 0; i < N; ++i) {
      const double e = std::exp(-x[1] * mu * d[i]);
      r[i] = x[0] * e + x[2] - fit.t[i];
      if (J) {
        J[3 * i + 0] = e;
        J[3 * i + 1] = -x[0] * mu * d[i] * e;
        J[3 * i + 2] = 1.0;
      }
    }
    return true;
  };
  registration::OptimizerOptions opt;
  opt.kind = registration::OptimizerKind::kLevenbergMarquardt;
  opt.max_evaluations = 200;
  opt.step_tolerance = 1e-3;
  opt.cost_tolerance = 1e-16;
  opt.gradient_tolerance = 1e-14;
  const auto sum = registration::minimize(prob, {best_c, best_a / mu, best_beta}, opt);
  fit.c = sum.x[0];
  fit.k0 = sum.x[1];
  fit.beta = sum.x[2];
  fit.evaluations = sum.evaluations;
  fit.termination = sum.termination;
  if (!sum.ok() || !(fit.c > 0 && fit.k0 > 0))
    fail(pb.what, "eq. 6.32's fit failed (" + sum.termination + "): c " + num(fit.c) + ", k0 " + num(fit.k0));
  double ss = 0;
  for (size_t i = 0; i < N; ++i) {
    const double r = fit.c * std::exp(-fit.k0 * mu * d[i]) + fit.beta - fit.t[i];
    ss += r * r;
  }
  fit.rms = std::sqrt(ss / static_cast<double>(N));
  return fit;
}

// Stage 2's cost at k0 (the 2 x 2 solutions per pixel in closed form) and its derivative; with
// `out`, also the solutions and residuals.
struct JointLeastSquares {
  const IntensityProblem& pb;
  const std::vector<size_t>& used;
  const std::vector<double>& q;  // per pixel (empty: 1)
  std::vector<double> d;

  // Per used pixel k: Ib, btot and the sum of squared residuals.
  struct Solution {
    std::vector<double> Ib, btot, ss;
  };

  double evaluate(double k0, double* gradient, Solution* out) const {
    const size_t N = pb.images.size(), P = used.size();
    const double a = k0 * pb.mu_per_mm;
    const double n = static_cast<double>(N);
    // Blocks of pixels, each summed in order and the blocks in order: the same result on any thread count.
    constexpr size_t kBlock = 4096;
    const size_t blocks = (P + kBlock - 1) / kBlock;
    std::vector<double> cost_blocks(blocks, 0.0), grad_blocks(blocks, 0.0);
    std::vector<double> s_shared(N);
    if (q.empty())
      for (size_t i = 0; i < N; ++i) s_shared[i] = std::exp(-a * d[i]);
    tbb::parallel_for(size_t{0}, blocks, [&](size_t b) {
      double s_local[64], T[64];
      double cost = 0, grad = 0;
      for (size_t k = b * kBlock; k < std::min(P, (b + 1) * kBlock); ++k) {
        const size_t p = used[k];
        const double qp = q.empty() ? 1.0 : q[p];
        double S1 = 0, S2 = 0, Y1 = 0, SY = 0;
        for (size_t i = 0; i < N; ++i) {
          const double s = q.empty() ? s_shared[i] : std::exp(-a * d[i] * qp);
          s_local[i] = s;
          T[i] = pb.images[i].I[p];
          S1 += s, S2 += s * s, Y1 += T[i], SY += s * T[i];
        }
        const double D = n * S2 - S1 * S1;  // > 0: the thicknesses differ
        const double Ib = (n * SY - S1 * Y1) / D, btot = (Y1 - Ib * S1) / n;
        double ss = 0, g = 0;
        for (size_t i = 0; i < N; ++i) {
          const double r = T[i] - Ib * s_local[i] - btot;
          ss += r * r;
          g += 2.0 * r * Ib * pb.mu_per_mm * d[i] * qp * s_local[i];  // envelope theorem
        }
        cost += ss;
        grad += g;
        if (out) out->Ib[k] = Ib, out->btot[k] = btot, out->ss[k] = ss;
      }
      cost_blocks[b] = cost;
      grad_blocks[b] = grad;
    });
    double cost = 0, grad = 0;
    for (size_t b = 0; b < blocks; ++b) cost += cost_blocks[b], grad += grad_blocks[b];
    if (gradient) *gradient = grad;
    return cost;
  }
};

}  // namespace

double SlabGeometry::obliquity(double c, double r) const {
  const double x = (c - principal_point_px.x()) * spacing_mm.x(),
               y = (r - principal_point_px.y()) * spacing_mm.y();
  const double l = source_to_detector_mm;
  return std::sqrt(l * l + x * x + y * y) / l;
}

SlabGeometry slab_geometry_of(const Imager& imager, const std::string& what) {
  const Vec3 n = imager.u_w.cross(imager.v_w).normalized();
  const double h = (imager.center_w_mm - imager.source_w_mm).dot(n);
  if (!(std::abs(h) > 1e-9)) fail(what, "the source lies in the detector plane: no slab can be placed");
  const Vec3 foot = imager.source_w_mm + h * n;
  SlabGeometry g;
  g.source_to_detector_mm = std::abs(h);
  g.principal_point_px =
      Eigen::Vector2d((foot - imager.center_w_mm).dot(imager.u_w) / imager.du_mm + 0.5 * (imager.cols - 1),
                      (foot - imager.center_w_mm).dot(imager.v_w) / imager.dv_mm + 0.5 * (imager.rows - 1));
  g.spacing_mm = Eigen::Vector2d(imager.du_mm, imager.dv_mm);
  return g;
}

IntensityCalibration calibrate_intensity(const IntensityProblem& pb) {
  const auto t0 = std::chrono::steady_clock::now();
  validate(pb);
  const size_t N = pb.images.size();
  const size_t n = static_cast<size_t>(pb.cols) * static_cast<size_t>(pb.rows);
  IntensityCalibration cal;
  // Dead pixels: a flat field <= 0 (stiff case: never a logarithm of a value <= 0 in eq. 6.35).
  std::vector<size_t> used;
  used.reserve(n);
  for (size_t p = 0; p < n; ++p)
    if (pb.images[0].I[p] > 0) used.push_back(p);
  cal.rejected_dead = static_cast<int64_t>(n - used.size());
  if (used.empty())
    fail(pb.what, pb.images[0].name + ": every flat-field pixel is <= 0: no pixel to calibrate");

  // Stage 1.
  cal.line = line_fit(pb, used);
  cal.k0_line = cal.line.k0;

  // Stage 2 from stage 1's k0.
  std::vector<double> q;
  if (pb.geometry) {
    q.resize(n);
    for (size_t p = 0; p < n; ++p)
      q[p] = pb.geometry->obliquity(static_cast<double>(p % pb.cols), static_cast<double>(p / pb.cols));
  }
  JointLeastSquares jls{pb, used, q, {}};
  for (const auto& im : pb.images) jls.d.push_back(im.thickness_mm);
  registration::Problem prob;
  prob.n = 1;
  prob.scale = {1e-7 * cal.k0_line};
  prob.initial_step = {1e-3 * cal.k0_line};
  prob.cost = [&](const double* x, double* cost, double* gradient) {
    if (!(x[0] > 0)) return false;
    *cost = jls.evaluate(x[0], gradient, nullptr);
    return std::isfinite(*cost);
  };
  registration::OptimizerOptions opt;
  opt.kind = registration::OptimizerKind::kBFGS;
  opt.max_evaluations = 200;
  opt.step_tolerance = 1e-3;
  opt.cost_tolerance = 1e-15;
  opt.gradient_tolerance = 1e-12;
  const auto sum = registration::minimize(prob, {cal.k0_line}, opt);
  cal.evaluations = sum.evaluations;
  cal.termination = sum.termination;
  if (!sum.ok() || !(sum.x[0] > 0))
    fail(pb.what, "the joint least squares of eq. 6.22 failed (" + sum.termination + "): " + sum.detail);
  const double k0 = sum.x[0];

  JointLeastSquares::Solution sol;
  sol.Ib.resize(used.size());
  sol.btot.resize(used.size());
  sol.ss.resize(used.size());
  jls.evaluate(k0, nullptr, &sol);

  GainMaps& m = cal.maps;
  m.cols = pb.cols;
  m.rows = pb.rows;
  m.k0 = k0;
  m.Ib.assign(n, 0.0);
  m.btot.assign(n, 0.0);
  m.valid.assign(n, 0);
  cal.pixel_rms.assign(n, 0.0);
  // A pixel that responds less than 1e-3 of the mean gain does not respond (stuck): rounding leaves its
  // fitted Ib at ~1e-12 of either sign, and eq. 6.35 would divide by it.
  double mean_Ib = 0;
  for (double x : sol.Ib) mean_Ib += std::isfinite(x) ? x : 0.0;
  mean_Ib /= static_cast<double>(used.size());
  for (size_t k = 0; k < used.size(); ++k) {
    const size_t p = used[k];
    if (!(sol.Ib[k] > 1e-3 * mean_Ib && std::isfinite(sol.Ib[k]) && std::isfinite(sol.btot[k]))) {
      ++cal.rejected_no_gain;
      continue;
    }
    m.Ib[p] = sol.Ib[k];
    m.btot[p] = sol.btot[k];
    m.valid[p] = 1;
    cal.pixel_rms[p] = std::sqrt(sol.ss[k] / static_cast<double>(N));
  }
  cal.pixels_used = static_cast<int64_t>(used.size()) - cal.rejected_no_gain;
  if (cal.pixels_used == 0) fail(pb.what, "no pixel responds to the slabs (fitted Ib <= 0 everywhere)");

  // Residuals over the valid pixels.
  cal.image_rms.assign(N, 0.0);
  double ss_all = 0, flat = 0;
  for (size_t p = 0; p < n; ++p) {
    if (!m.valid[p]) continue;
    flat += pb.images[0].I[p];
    for (size_t i = 0; i < N; ++i) {
      const double s = std::exp(-k0 * pb.mu_per_mm * jls.d[i] * (q.empty() ? 1.0 : q[p]));
      const double r = pb.images[i].I[p] - (m.Ib[p] * s + m.btot[p]);
      cal.image_rms[i] += r * r;
      ss_all += r * r;
      cal.max_abs = std::max(cal.max_abs, std::abs(r));
    }
  }
  const double used_px = static_cast<double>(cal.pixels_used);
  for (double& x : cal.image_rms) x = std::sqrt(x / used_px);
  cal.rms = std::sqrt(ss_all / (used_px * static_cast<double>(N)));
  cal.flat_mean = flat / used_px;
  cal.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return cal;
}

GainMapsError compare_gain_maps(const GainMaps& est, const GainMaps& truth, const std::string& what) {
  if (est.cols != truth.cols || est.rows != truth.rows)
    fail(what, "the maps are " + std::to_string(est.cols) + " x " + std::to_string(est.rows) +
                   ", the truth " + std::to_string(truth.cols) + " x " + std::to_string(truth.rows));
  GainMapsError e;
  e.k0_rel = std::abs(est.k0 - truth.k0) / truth.k0;
  double ss_Ib = 0, ss_b = 0;
  for (size_t p = 0; p < est.pixels(); ++p) {
    if (!est.is_valid(p) || !truth.is_valid(p) || !(truth.Ib[p] > 0)) continue;
    const double eI = std::abs(est.Ib[p] - truth.Ib[p]) / truth.Ib[p];
    const double eb = std::abs(est.btot[p] - truth.btot[p]) / truth.Ib[p];
    ss_Ib += eI * eI;
    ss_b += eb * eb;
    e.Ib_rel_max = std::max(e.Ib_rel_max, eI);
    e.btot_rel_max = std::max(e.btot_rel_max, eb);
    ++e.pixels;
  }
  if (e.pixels > 0) {
    e.Ib_rel_rms = std::sqrt(ss_Ib / static_cast<double>(e.pixels));
    e.btot_rel_rms = std::sqrt(ss_b / static_cast<double>(e.pixels));
  }
  return e;
}

Inversion invert_intensity(const std::vector<double>& I, const GainMaps& maps,
                           std::optional<double> clamp_counts, const std::string& what) {
  if (I.size() != maps.pixels())
    fail(what, "has " + std::to_string(I.size()) + " pixels, the maps " + std::to_string(maps.cols) + " x " +
                   std::to_string(maps.rows));
  if (clamp_counts && !(*clamp_counts > 0 && std::isfinite(*clamp_counts)))
    fail(what, "the clamp must be finite and > 0, got " + num(*clamp_counts));
  Inversion out;
  out.U.assign(I.size(), std::numeric_limits<double>::quiet_NaN());
  for (size_t p = 0; p < I.size(); ++p) {
    if (!std::isfinite(I[p])) fail(what, pixel_name(p, maps.cols) + " is " + num(I[p]));
    if (!maps.is_valid(p)) {
      ++out.invalid_pixels;
      continue;
    }
    double signal = I[p] - maps.btot[p];
    if (!(signal > 0) || (clamp_counts && signal < *clamp_counts)) {
      if (!clamp_counts)
        fail(what, pixel_name(p, maps.cols) + ": I - btot = " + num(I[p]) + " - " + num(maps.btot[p]) +
                       " is <= 0: eq. 6.35 takes its logarithm (give a clamp to floor it)");
      signal = *clamp_counts;
      ++out.clamped_pixels;
    }
    out.U[p] = registration::gain_line_integral(signal, maps.Ib[p], 0.0, maps.k0);
  }
  return out;
}

double predicted_U_variance(double Ib, double k0, double U, const std::vector<double>& s) {
  Eigen::Matrix2d M = Eigen::Matrix2d::Zero(), B = Eigen::Matrix2d::Zero();
  for (double si : s) {
    const Eigen::Vector2d a(si, 1.0);
    M += a * a.transpose();
    B += (Ib * si) * a * a.transpose();  // Poisson: the variance of T_i is its mean count Ib s_i
  }
  const Eigen::Matrix2d Minv = M.inverse();
  const Eigen::Matrix2d cov = Minv * B * Minv;
  const double e = std::exp(-k0 * U), lambda = Ib * e;
  const Eigen::Vector2d a(e, 1.0);
  return (lambda + a.dot(cov * a)) / ((k0 * lambda) * (k0 * lambda));
}

std::vector<double> slab_line_integrals(const Imager& imager, double mu_per_mm, double thickness_mm) {
  const Vec3 n = imager.u_w.cross(imager.v_w).normalized();
  std::vector<double> U(static_cast<size_t>(imager.cols) * imager.rows);
  tbb::parallel_for(0, imager.rows, [&](int r) {
    for (int c = 0; c < imager.cols; ++c) {
      const Vec3 ray = imager.pixel_center_w(c, r) - imager.source_w_mm;
      const double along = std::abs(ray.dot(n));
      DRRLAB_CHECK(along > 1e-12 * ray.norm(), "a pixel ray parallel to the slab");
      U[static_cast<size_t>(r) * imager.cols + c] =
          mu_per_mm * thickness_mm * ray.norm() / along;  // eq. 6.23
    }
  });
  return U;
}

std::vector<std::vector<double>> render_slab_intensities(const Imager& imager,
                                                         const registration::SimulationSettings& settings,
                                                         double mu_per_mm,
                                                         const std::vector<double>& thicknesses_mm,
                                                         uint64_t seed) {
  registration::SimulationSettings s = settings;
  s.bias = false;
  s.clutter = false;
  std::vector<std::vector<double>> out;
  registration::SimulatedView view;
  for (size_t i = 0; i < thicknesses_mm.size(); ++i) {
    const std::vector<double> U = slab_line_integrals(imager, mu_per_mm, thicknesses_mm[i]);
    registration::simulate_view(U, imager, s, registration::view_seed(seed, i), view, true);
    out.push_back(view.intensity);
  }
  return out;
}

}  // namespace drrlab::calib
