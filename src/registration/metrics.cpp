#include "registration/metrics.h"

#include <algorithm>
#include <cmath>

#include "core/error.h"
#include "core/opencv.h"

namespace drrlab::registration {

namespace {

// Unnormalised w x w window sums centred at every pixel (zero outside the image): O(1) per pixel.
void box(const std::vector<double>& in, int width, int height, int w, std::vector<double>& out) {
  out.resize(in.size());
  const cv::Mat src(height, width, CV_64F, const_cast<double*>(in.data()));
  cv::Mat dst(height, width, CV_64F, out.data());
  cv::boxFilter(src, dst, CV_64F, cv::Size(w, w), cv::Point(-1, -1), false, cv::BORDER_CONSTANT);
}

std::vector<double> box(const std::vector<double>& in, int width, int height, int w) {
  std::vector<double> out;
  box(in, width, height, w, out);
  return out;
}

// Fills v with n zeros, reusing its memory.
void zeros(std::vector<double>& v, size_t n) { v.assign(n, 0.0); }

// The shift every image is centred by, and its flatness floor. The mean (over the mask's pixels, or
// all) is subtracted so that the one-pass sums sum v^2 - (sum v)^2 / N cancel nothing of an offset
// (stiff case: NC(a I + b, I) with b = 1e4, a = 1e-3); every metric is invariant to the shift, and so
// is its derivative image. floor: a variance over N pixels below N max((1e-6 d)^2, (1e-13 m)^2) is
// flat, d the largest deviation from the mean and m the largest |value| before the shift (a window
// flat to a millionth of the image's range is flat; the second term absorbs the rounding of the shift).
struct Shift {
  double mean = 0, floor = 0;
};

Shift shift_of(const std::vector<double>& v, const std::vector<uint8_t>& mask, double N) {
  double sum = 0, count = 0, lo = 0, hi = 0;
  if (!v.empty()) lo = hi = v[0];
  for (size_t p = 0; p < v.size(); ++p) {
    lo = std::min(lo, v[p]), hi = std::max(hi, v[p]);
    if (mask.empty() || mask[p]) sum += v[p], ++count;
  }
  Shift s;
  s.mean = count > 0 ? sum / count : 0.0;
  const double dev = std::max(hi - s.mean, s.mean - lo), raw = std::max(std::abs(lo), std::abs(hi));
  s.floor = N * std::max(1e-12 * dev * dev, 1e-26 * raw * raw);
  return s;
}

// Centres v in place (shift_of); returns the floor.
double centre(std::vector<double>& v, const std::vector<uint8_t>& mask, double N) {
  const Shift s = shift_of(v, mask, N);
  for (double& a : v) a -= s.mean;
  return s.floor;
}

}  // namespace

MetricKind parse_metric(const std::string& name, const std::string& what) {
  if (name == "nc") return MetricKind::kNC;
  if (name == "slnc") return MetricKind::kSLNC;
  if (name == "vlnc") return MetricKind::kVLNC;
  throw Error(what + ": unknown metric \"" + name + "\" (known: nc, slnc, vlnc)");
}

std::string to_string(MetricKind kind) {
  switch (kind) {
    case MetricKind::kNC:
      return "nc";
    case MetricKind::kSLNC:
      return "slnc";
    case MetricKind::kVLNC:
      return "vlnc";
  }
  return "?";
}

Similarity::Similarity(MetricOptions options, std::vector<double> measured, int width, int height,
                       std::vector<uint8_t> mask, const std::string& what)
    : options_(options), width_(width), height_(height), x_(std::move(measured)), mask_(std::move(mask)) {
  const size_t n = static_cast<size_t>(width) * static_cast<size_t>(std::max(height, 0));
  if (width <= 0 || height <= 0 || x_.size() != n)
    throw Error(what + ": the measured image has " + std::to_string(x_.size()) + " values for " +
                std::to_string(width) + " x " + std::to_string(height) + " pixels");
  if (!mask_.empty() && mask_.size() != n) throw Error(what + ": the mask does not match the image size");
  for (size_t p = 0; p < n; ++p)
    if (!std::isfinite(x_[p]))
      throw Error(what + ": the measured image has a non-finite pixel at (" + std::to_string(p % width) +
                  ", " + std::to_string(p / width) + ")");
  const bool masked = !mask_.empty();
  if (options_.kind == MetricKind::kNC) {
    for (size_t p = 0; p < n; ++p) terms_ += !masked || mask_[p];
    if (terms_ == 0) throw Error(what + ": the mask leaves no pixel");
    floor_x_ = centre(x_, mask_, static_cast<double>(terms_));
    double sxx = 0;
    for (size_t p = 0; p < n; ++p)
      if (!masked || mask_[p]) Sx_ += x_[p], sxx += x_[p] * x_[p];
    vx_total_ = sxx - Sx_ * Sx_ / static_cast<double>(terms_);
    return;
  }
  const int w = options_.window;
  if (w < 3 || w % 2 == 0)
    throw Error(what + ": registration.window: must be odd and >= 3, got " + std::to_string(w));
  if (w > width || w > height)
    throw Error(what + ": registration.window: " + std::to_string(w) + " is larger than the image (" +
                std::to_string(width) + " x " + std::to_string(height) + ")");
  const int h = w / 2;
  const double N = static_cast<double>(w) * w;
  std::vector<double> full;
  if (masked) {
    std::vector<double> m(n);
    for (size_t p = 0; p < n; ++p) m[p] = mask_[p] ? 1.0 : 0.0;
    full = box(m, width, height, w);
  }
  in_q_.assign(n, 0);
  for (int r = h; r < height - h; ++r)
    for (int c = h; c < width - h; ++c) {
      const size_t p = static_cast<size_t>(r) * width + c;
      if (masked && full[p] < N - 0.5) continue;
      in_q_[p] = 1;
      ++terms_;
    }
  if (terms_ == 0)
    throw Error(what + ": no window of " + std::to_string(w) + " x " + std::to_string(w) +
                " pixels lies inside the image and the mask");
  floor_x_ = centre(x_, {}, N);
  std::vector<double> xx(n);
  for (size_t p = 0; p < n; ++p) xx[p] = x_[p] * x_[p];
  sx_ = box(x_, width, height, w);
  vx_ = box(xx, width, height, w);
  for (size_t p = 0; p < n; ++p) vx_[p] -= sx_[p] * sx_[p] / N;
}

double Similarity::evaluate(const std::vector<double>& drr,
                            const std::vector<const std::vector<double>*>& derivatives,
                            std::vector<double>* gradient, std::vector<double>* weights) const {
  const size_t n = x_.size();
  DRRLAB_CHECK(drr.size() == n, "DRR size differs from the measured image");
  const bool nc = options_.kind == MetricKind::kNC;
  const double N_terms =
      nc ? static_cast<double>(terms_) : static_cast<double>(options_.window) * options_.window;
  // The DRR centred by its mean (shift_of), written once: the products below read it.
  const Shift shift = shift_of(drr, nc ? mask_ : std::vector<uint8_t>{}, N_terms);
  const double floor_y = shift.floor;
  ws_.yc.resize(n);
  for (size_t p = 0; p < n; ++p) ws_.yc[p] = drr[p] - shift.mean;
  const std::vector<double>& y = ws_.yc;
  const bool want_g = (gradient && !derivatives.empty()) || weights;
  std::vector<double>& g = ws_.g;
  if (want_g) zeros(g, n);
  double value = 0;
  const bool masked = !mask_.empty();

  if (options_.kind == MetricKind::kNC) {
    const double N = static_cast<double>(terms_);
    double sy = 0, syy = 0, sxy = 0;
    for (size_t p = 0; p < n; ++p)
      if (!masked || mask_[p]) sy += y[p], syy += y[p] * y[p], sxy += x_[p] * y[p];
    const double vy = syy - sy * sy / N, cov = sxy - Sx_ * sy / N;
    if (vx_total_ > floor_x_ && vy > floor_y) {
      const double s = std::sqrt(vx_total_ * vy);
      value = cov / s;
      if (want_g) {
        const double mx = Sx_ / N, my = sy / N;
        for (size_t p = 0; p < n; ++p)
          if (!masked || mask_[p]) g[p] = (x_[p] - mx) / s - value * (y[p] - my) / vy;
      }
    }
  } else {
    const int w = options_.window;
    const double N = static_cast<double>(w) * w;
    Workspace& ws = ws_;
    ws.yy.resize(n), ws.xy.resize(n);
    for (size_t p = 0; p < n; ++p) ws.yy[p] = y[p] * y[p], ws.xy[p] = x_[p] * y[p];
    box(y, width_, height_, w, ws.sy);
    box(ws.yy, width_, height_, w, ws.vy);
    box(ws.xy, width_, height_, w, ws.cov);
    const std::vector<double>& sy = ws.sy;
    const std::vector<double>& vy = ws.vy;
    const std::vector<double>& cov = ws.cov;
    // Per-window coefficients of the derivative image (zero outside Q).
    std::vector<double>& a = ws.a;
    std::vector<double>& am = ws.am;
    std::vector<double>& b = ws.b;
    std::vector<double>& bm = ws.bm;
    if (want_g) zeros(a, n), zeros(am, n), zeros(b, n), zeros(bm, n);
    if (options_.kind == MetricKind::kSLNC) {
      double sum = 0;
      for (size_t q = 0; q < n; ++q) {
        if (!in_q_[q]) continue;
        const double vyq = vy[q] - sy[q] * sy[q] / N, covq = cov[q] - sx_[q] * sy[q] / N;
        if (!(vx_[q] > floor_x_) || !(vyq > floor_y)) continue;  // a flat window: NC = 0
        const double s = std::sqrt(vx_[q] * vyq), nc = covq / s;
        sum += nc;
        if (want_g) {
          a[q] = 1.0 / s, am[q] = a[q] * sx_[q] / N;
          b[q] = -nc / vyq, bm[q] = b[q] * sy[q] / N;
        }
      }
      const double inv_q = 1.0 / static_cast<double>(terms_);
      value = sum * inv_q;
      if (want_g) {
        for (auto* v : {&a, &am, &b, &bm})
          for (double& c : *v) c *= inv_q;
      }
    } else {  // VLNC
      double num = 0, den = 0;
      std::vector<double>& alpha = ws.alpha;  // per window, before the value is known
      std::vector<double>& beta = ws.beta;
      if (want_g) zeros(alpha, n), zeros(beta, n);
      for (size_t q = 0; q < n; ++q) {
        if (!in_q_[q]) continue;
        const double vyq = std::max(0.0, vy[q] - sy[q] * sy[q] / N), covq = cov[q] - sx_[q] * sy[q] / N;
        den += vyq / N;
        if (!(vx_[q] > floor_x_)) continue;  // a flat measured window: NC = 0
        const double sx = std::sqrt(vx_[q]), syq = std::sqrt(vyq);
        num += covq * syq / (N * sx);
        if (want_g) {
          alpha[q] = syq / (N * sx);
          beta[q] = vyq > floor_y ? covq / (N * sx * syq) : 0.0;
        }
      }
      if (den > floor_y / N) {
        value = num / den;
        if (want_g) {
          for (size_t q = 0; q < n; ++q) {
            if (!in_q_[q]) continue;
            const double gamma = beta[q] - 2.0 * value / N;
            a[q] = alpha[q] / den, am[q] = a[q] * sx_[q] / N;
            b[q] = gamma / den, bm[q] = b[q] * sy[q] / N;
          }
        }
      } else if (want_g) {
        zeros(a, n), zeros(am, n), zeros(b, n), zeros(bm, n);
      }
    }
    if (want_g) {
      // g_p = x_p sum a - sum a mx + y_p sum b - sum b my, the sums over the windows containing p.
      box(a, width_, height_, w, ws.A);
      box(am, width_, height_, w, ws.AM);
      box(b, width_, height_, w, ws.B);
      box(bm, width_, height_, w, ws.BM);
      for (size_t p = 0; p < n; ++p) g[p] = x_[p] * ws.A[p] - ws.AM[p] + y[p] * ws.B[p] - ws.BM[p];
    }
  }
  if (gradient && !derivatives.empty()) {
    gradient->assign(derivatives.size(), 0.0);
    for (const auto* d : derivatives)
      DRRLAB_CHECK(d->size() == n, "derivative image size differs from the measured image");
    for (size_t k = 0; k < derivatives.size(); ++k) {
      const std::vector<double>& d = *derivatives[k];
      double s = 0;
      for (size_t p = 0; p < n; ++p) s += g[p] * d[p];
      (*gradient)[k] = s;
    }
  }
  if (weights) *weights = g;
  return std::clamp(value, -1.0, 1.0);  // rounding may leave |value| a few ulps above 1
}

}  // namespace drrlab::registration
