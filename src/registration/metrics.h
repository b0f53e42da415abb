// drrlab: image similarity metrics of 2D/3D registration (seed 2.2) with their analytic gradients
// with respect to the pose (seed 2.3.2, eq. 2.33-2.40), through the DRR's derivative channels.
//
// I0 is the measured image (x), I1 the DRR (y, the control image of VLNC). Sums run over the pixels
// of a region P; with N = |P|:
//     Sx = sum x, Sy = sum y, vx = sum x^2 - Sx^2/N, vy = sum y^2 - Sy^2/N, cov = sum xy - Sx Sy/N.
//   NC   (eq. 2.22)  cov / sqrt(vx vy) over the whole image (the masked pixels left out).
//   SLNC (eq. 2.27)  the mean of NC over the windows P(q), w x w pixels centred at every pixel q whose
//                    window lies inside the image and the mask (the set Q).
//   VLNC (eq. 2.28-2.30)  sum_q C_q NC_q / sum_q C_q, C_q = vy_q / N the DRR's variance in the window:
//                    = sum_q cov_q sqrt(vy_q) / (N sqrt(vx_q)) / sum_q vy_q / N.
// All window sums are separable running sums (O(1) per pixel whatever the window); the measured
// image's are computed once (the seed caches them too). Both passes run in fixed blocks of rows on the
// TBB threads, with results independent of the thread count to the last bit.
//
// Flat windows. A window where the measured image is flat (vx <= floor) has NC = 0 with zero gradient
// (the seed's convention). A window where the DRR is flat (vy <= floor) also counts NC = 0 with zero
// gradient in NC and SLNC: the metric then has a kink where a window turns flat, instead of the seed's
// small-noise device (which makes the value random); in VLNC such a window's term vanishes
// continuously (sqrt(vy) -> 0), as the seed shows with eq. 2.30. Both images are first shifted by
// their mean (the metrics and their derivative images are shift-invariant), so that the one-pass
// window sums cancel no offset; "flat" is a variance below N max((1e-6 d)^2, (1e-13 m)^2), d the
// image's largest deviation from its mean and m its largest |value|. Values are clamped to [-1, 1].
//
//   GC   (beyond the seed; Penney et al. 1998, the metric the 2D/3D literature favours for its
//        insensitivity to soft-tissue bias and truncation) the mean of the NC of the two Sobel gradient
//        images, d/dcol and d/drow (3 x 3 kernels, OpenCV), over the pixels whose 3 x 3 neighbourhood
//        lies inside the image and the mask. Its derivative image is the Sobel filters' transposes
//        applied to the two NC derivative images (the filters are linear), so the gradient costs two
//        more filters and no filtering of the derivative channels.
//
// Least-squares form (Levenberg-Marquardt; NC and GC). NC(x, y) = xhat . yhat with
// zhat = (z - mean z) / |z - mean z| over the metric's pixels, so the residuals r_p = yhat_p - xhat_p
// have 1/2 |r|^2 = 1 - NC; GC has those of its two NC terms scaled by 1/sqrt(2): 1/2 |r|^2 = 1 - GC.
// Jacobian: d yhat_p / d gamma = (d_p - mean d - yhat_p (yhat . d)) / |y - mean y|, d = dy/dgamma.
//
// Gradient. Each metric is a function of the DRR's pixels; its derivative image g_p = dM/dy_p is
// assembled from box filters of per-window coefficients (for SLNC:
//     g_p = (1/|Q|) sum_{q : p in P(q)} [(x_p - mx_q) / sqrt(vx_q vy_q) - NC_q (y_p - my_q) / vy_q]),
// and dM/dgamma_n = sum_p g_p dy_p/dgamma_n for every derivative channel (the chain rule of eq.
// 2.33-2.40). Pixels outside the mask have g = 0 for NC; a window touching them is left out of Q.
#pragma once

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

namespace drrlab::registration {

enum class MetricKind { kNC, kSLNC, kVLNC, kGC };

// Whether the metric has a least-squares form (residuals()).
bool has_residuals(MetricKind kind);

// "nc", "slnc", "vlnc", "gc"; throws drrlab::Error "<what>: unknown metric ..." otherwise.
MetricKind parse_metric(const std::string& name, const std::string& what);
std::string to_string(MetricKind kind);

struct MetricOptions {
  MetricKind kind = MetricKind::kSLNC;
  int window = 11;  // odd, >= 3 (SLNC, VLNC)
};

// The metric of one imager: the measured image and its window sums, ready for any number of DRRs.
class Similarity {
 public:
  // measured: width x height, row-major, finite. mask: empty, or one byte per pixel (0 = left out).
  // Throws drrlab::Error naming `what` on a bad size, a non-finite pixel, an even or too large window
  // (larger than the image), or a mask that leaves no window (or, for NC, no pixel).
  Similarity(MetricOptions options, std::vector<double> measured, int width, int height,
             std::vector<uint8_t> mask = {}, const std::string& what = "registration");

  // The metric of `drr` (width x height) against the measured image, in [-1, 1]; 1 is a perfect match.
  // Not thread-safe: the working images are kept between calls (fresh ones cost a page fault per
  // 4 KiB, more than the arithmetic); use one Similarity per thread.
  // With `derivatives` (one image per pose parameter, dy/dgamma_n) and `gradient` non-null, also
  // gradient[n] = dM/dgamma_n. With `weights` non-null, the derivative image g_p = dM/dy_p.
  double evaluate(const std::vector<double>& drr,
                  const std::vector<const std::vector<double>*>& derivatives = {},
                  std::vector<double>* gradient = nullptr, std::vector<double>* weights = nullptr) const;

  // Least-squares form (has_residuals): residual_count() residuals into r and, when `jacobian` is
  // non-null, their derivatives along each derivative image (residual_count() x derivatives.size(),
  // row-major), all multiplied by `scale` (a view's sqrt(weight)). 1/2 |r|^2 = scale^2 (1 - value).
  int64_t residual_count() const;
  void residuals(const std::vector<double>& drr, const std::vector<const std::vector<double>*>& derivatives,
                 double scale, double* r, double* jacobian) const;

  const MetricOptions& options() const { return options_; }
  int width() const { return width_; }
  int height() const { return height_; }
  // Windows (SLNC, VLNC) or pixels (NC) the metric sums over.
  int64_t terms() const { return terms_; }

 private:
  double finish(double value, const std::vector<const std::vector<double>*>& derivatives,
                std::vector<double>* gradient, std::vector<double>* weights) const;
  MetricOptions options_;
  int width_ = 0, height_ = 0;
  std::vector<double> x_;
  std::vector<uint8_t> mask_;
  // SLNC, VLNC, per window (row-major over the (height - w + 1) x (width - w + 1) window centres):
  // the measured image's mean, 1/sqrt(vx) (SLNC) or 1/(N sqrt(vx)) (VLNC), 0 where the window is
  // flat or not in Q, and 1 in Q, 0 outside.
  std::vector<double> mx_, rx_, qw_;
  double Sx_ = 0, vx_total_ = 0;  // NC
  double floor_x_ = 0;            // the flat floor of the measured image's variance
  int64_t terms_ = 0;
  // GC: the NC terms of the two gradient images (their measured images and masks), or empty.
  std::vector<std::shared_ptr<Similarity>> parts_;
  struct Workspace {
    std::vector<double> c0, c1, c2, c3;         // SLNC, VLNC: per window, the derivative image's coefficients
    std::vector<double> scratch;                // per row block: running sums and row buffers
    std::vector<double> partial;                // per row block: its partial sums (added in block order)
    std::vector<double> g;                      // the derivative image, where it is kept
    std::vector<double> gx, gy, wx, wy, t;      // GC: filtered DRR, NC derivative images
    std::vector<std::vector<double>> dgx, dgy;  // GC residuals: filtered derivative images
  };
  mutable Workspace ws_;
};

}  // namespace drrlab::registration
