#include "registration/metrics.h"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <tbb/partitioner.h>

#include <algorithm>
#include <array>
#include <cfloat>
#include <cmath>

#include "core/error.h"
#include "core/opencv.h"

#if defined(__SSE2__)
#include <emmintrin.h>
#endif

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

// The 3 x 3 Sobel derivative along columns (dx) or rows (dy) of `in` (correlation, zero outside the
// image). With `transpose`, the adjoint: correlation with the flipped kernel, which for a Sobel kernel
// (odd along its axis, even across) is the negated kernel.
void sobel(const std::vector<double>& in, int width, int height, bool along_rows, bool transpose,
           std::vector<double>& out) {
  out.resize(in.size());
  cv::Mat kx, ky;
  cv::getDerivKernels(kx, ky, along_rows ? 0 : 1, along_rows ? 1 : 0, 3, false, CV_64F);
  const cv::Mat src(height, width, CV_64F, const_cast<double*>(in.data()));
  cv::Mat dst(height, width, CV_64F, out.data());
  cv::sepFilter2D(src, dst, CV_64F, kx, ky, cv::Point(-1, -1), 0.0, cv::BORDER_CONSTANT);
  if (transpose)
    for (double& v : out) v = -v;
}

// Work is split into fixed blocks of rows (at most kMaxBlocks): the partition depends on the image
// and the window only, never on the thread count, and the blocks' partial sums are added in block
// order, so every result is the same to the last bit with any number of threads.
constexpr int kMaxBlocks = 8;

#if LDBL_MANT_DIG >= 64
using Wide = long double;
#else
using Wide = double;
#endif

struct Blocks {
  int rows = 0, size = 1, count = 0;
  int begin(int b) const { return b * size; }
  int end(int b) const { return std::min(rows, (b + 1) * size); }
};

// Blocks of at least min_size rows (a block's set-up, such as priming its running sums, is paid once
// per block).
Blocks blocks_of(int rows, int min_size) {
  Blocks b;
  b.rows = rows;
  b.size = std::max({1, min_size, (rows + kMaxBlocks - 1) / kMaxBlocks});
  b.count = (rows + b.size - 1) / b.size;
  return b;
}

template <class F>
void for_each_block(const Blocks& b, const F& f) {
  if (b.count == 1) return f(0);
  tbb::parallel_for(
      tbb::blocked_range<int>(0, b.count, 1),
      [&](const tbb::blocked_range<int>& r) {
        for (int k = r.begin(); k < r.end(); ++k) f(k);
      },
      tbb::simple_partitioner());
}

// acc[k] += sum_{p < n} g[p] d_k[offset + p] for every derivative image d_k. Four partial sums per k:
// independent chains of additions, so the loop runs at the rate of its loads rather than at the
// latency of one chain (the order of the additions is fixed, so the result is reproducible).
void add_dots(const double* g, const std::vector<const std::vector<double>*>& d, size_t offset, size_t n,
              double* acc) {
  for (size_t k = 0; k < d.size(); ++k) {
    const double* dk = d[k]->data() + offset;
    double s0 = 0, s1 = 0, s2 = 0, s3 = 0;
    size_t p = 0;
    for (; p + 4 <= n; p += 4) {
      s0 += g[p] * dk[p], s1 += g[p + 1] * dk[p + 1];
      s2 += g[p + 2] * dk[p + 2], s3 += g[p + 3] * dk[p + 3];
    }
    for (; p < n; ++p) s0 += g[p] * dk[p];
    acc[k] += (s0 + s1) + (s2 + s3);
  }
}

// Pixel blocks of whole images as flat arrays: chunks of kChunk pixels, grouped into Blocks.
constexpr size_t kChunk = 4096;

Blocks pixel_blocks(size_t n) { return blocks_of(static_cast<int>((n + kChunk - 1) / kChunk), 1); }

// The shift every image is centred by, and its flatness floor. The mean (over the mask's pixels, or
// all) is subtracted so that the one-pass sums sum v^2 - (sum v)^2 / N cancel nothing of an offset
// (stiff case: NC(a I + b, I) with b = 1e4, a = 1e-3); every metric is invariant to the shift, and so
// is its derivative image. floor: a variance over N pixels below N max((1e-6 d)^2, (1e-13 m)^2) is
// flat, d the largest deviation from the mean and m the largest |value| before the shift (a window
// flat to a millionth of the image's range is flat; the second term absorbs the rounding of the shift).
struct Shift {
  double mean = 0, floor = 0;
};

// Sum, count (of the mask's pixels), min and max (of all) of v[p0, p1), p1 > p0: four lanes, independent
// chains (two SSE2 registers without a mask).
std::array<double, 4> moments(const double* v, const uint8_t* mask, size_t p0, size_t p1) {
  size_t p = p0;
  double sum = 0, cnt = 0, lo = v[p0], hi = v[p0];
#if defined(__SSE2__)
  if (!mask) {
    __m128d s0 = _mm_setzero_pd(), s1 = s0, l0 = _mm_set1_pd(lo), l1 = l0, h0 = l0, h1 = l0;
    for (; p + 4 <= p1; p += 4) {
      const __m128d a = _mm_loadu_pd(v + p), b = _mm_loadu_pd(v + p + 2);
      s0 = _mm_add_pd(s0, a), s1 = _mm_add_pd(s1, b);
      l0 = _mm_min_pd(l0, a), l1 = _mm_min_pd(l1, b), h0 = _mm_max_pd(h0, a), h1 = _mm_max_pd(h1, b);
    }
    double t[2];
    _mm_storeu_pd(t, _mm_add_pd(s0, s1)), sum = t[0] + t[1];
    _mm_storeu_pd(t, _mm_min_pd(l0, l1)), lo = std::min(t[0], t[1]);
    _mm_storeu_pd(t, _mm_max_pd(h0, h1)), hi = std::max(t[0], t[1]);
    cnt = static_cast<double>(p - p0);
  }
#endif
  double s4[4] = {0, 0, 0, 0}, c4[4] = {0, 0, 0, 0}, l4[4] = {lo, lo, lo, lo}, h4[4] = {hi, hi, hi, hi};
  for (; p + 4 <= p1; p += 4)
    for (int l = 0; l < 4; ++l) {
      const double a = v[p + l];
      const bool in = !mask || mask[p + l];
      l4[l] = std::min(l4[l], a), h4[l] = std::max(h4[l], a);
      s4[l] += in ? a : 0.0, c4[l] += in ? 1.0 : 0.0;
    }
  for (; p < p1; ++p) {
    l4[0] = std::min(l4[0], v[p]), h4[0] = std::max(h4[0], v[p]);
    if (!mask || mask[p]) s4[0] += v[p], c4[0] += 1.0;
  }
  return {sum + ((s4[0] + s4[1]) + (s4[2] + s4[3])), cnt + ((c4[0] + c4[1]) + (c4[2] + c4[3])),
          std::min(std::min(l4[0], l4[1]), std::min(l4[2], l4[3])),
          std::max(std::max(h4[0], h4[1]), std::max(h4[2], h4[3]))};
}

Shift shift_of(const std::vector<double>& v, const std::vector<uint8_t>& mask, double N) {
  const size_t n = v.size();
  const Blocks bl = pixel_blocks(n);
  std::array<std::array<double, 4>, kMaxBlocks> part{};  // per block: sum, count, lo, hi
  for_each_block(bl, [&](int b) {
    const size_t p0 = static_cast<size_t>(bl.begin(b)) * kChunk, p1 = std::min(n, bl.end(b) * kChunk);
    part[b] = moments(v.data(), mask.empty() ? nullptr : mask.data(), p0, p1);
  });
  double sum = 0, count = 0, lo = 0, hi = 0;
  for (int b = 0; b < bl.count; ++b) {
    sum += part[b][0], count += part[b][1];
    lo = b == 0 ? part[b][2] : std::min(lo, part[b][2]);
    hi = b == 0 ? part[b][3] : std::max(hi, part[b][3]);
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

// ---- SLNC and VLNC ------------------------------------------------------------------------------
// Windows are indexed by their top-left pixel (i, j), i < nwr = height - w + 1, j < nwc = width - w + 1
// (the window centred at pixel (i + h, j + h)). Two passes of separable running sums written by hand
// instead of seven OpenCV box filters:
//   pass 1  the windows' sums of y, y^2, x y (the products formed on the fly, no image-sized
//           temporaries) and, per window, NC and the derivative image's coefficients;
//   pass 2  the sums of those coefficients over the windows containing each pixel, then g and its dot
//           products with the derivative images, a row at a time.
// Each is a vertical running sum per column (add the row entering the windows, subtract the row leaving
// them: independent across columns, so it vectorises) and a horizontal one along the row: O(1) per
// pixel and channel whatever the window, several channels in one sweep, only the rows and columns
// needed. Work goes in fixed blocks of rows (Blocks); a block primes its vertical sums with a fresh
// w-row sum, which also bounds their rounding drift to the block.
// Precision: near-flat windows far from the image's mean (the air beside the body) cancel most of
// sum y^2 in vy = sum y^2 - (sum y)^2 / N, and 1/vy amplifies what is left. Pass 1's horizontal sums,
// the largest (w^2 products each), therefore run in Wide precision (x87's 64-bit significand: 11 more
// bits; one rounding per window sum instead of a drift along the row), as do the measured image's sums
// in the constructor; the chest CT's SLNC gradient then stays within 3e-7 of a long-double two-pass
// reference (5e-7 with the OpenCV box filters), VLNC's within 1e-11 (3e-8).

// Pass 1 input: the DRR, its shift, the measured image (centred) and its per-window constants.
struct WindowPass {
  const double* y;
  double mean;
  const double* x;
  int width, w, nwc;
  double inv_n, floor_y;
  const double *mx, *rx, *qw;
  double *c0, *c1, *c2, *c3;  // per window, when the gradient is wanted
};

// One row of windows from its sums sy, syy, sxy (per window column); returns {sum of NC or of
// cov sqrt(vy) / (N sqrt(vx)), sum over Q of vy} and, with kStore, the derivative image's per-window
// coefficients: SLNC  c0 = 1/sqrt(vx vy), c1 = c0 mx, c2 = -NC / vy, c3 = my;
//               VLNC  c0 = sqrt(vy) / (N sqrt(vx)) (alpha), c1 = c0 mx, c2 = cov / (N sqrt(vx vy)) (beta),
//                     c3 = my.
// Every window is evaluated branch-free (a flat or left-out window gets rx = 0 or 1/sqrt(vy) = 0, and a
// safe 1 under the square root), so SSE2 does two windows per instruction.
template <bool kVlnc, bool kStore>
std::array<double, 2> window_row(const WindowPass& s, size_t k0, const double* sy, const double* syy,
                                 const double* sxy) {
  const int n = s.nwc;
  const double* mx = s.mx + k0;
  const double* rx = s.rx + k0;
  const double* qw = s.qw + k0;
  double acc0 = 0, acc1 = 0;
  int j = 0;
#if defined(__SSE2__)
  {
    const __m128d inv_n = _mm_set1_pd(s.inv_n), floor_y = _mm_set1_pd(s.floor_y), one = _mm_set1_pd(1.0),
                  zero = _mm_setzero_pd();
    __m128d a0 = zero, a1 = zero;
    for (; j + 2 <= n; j += 2) {
      const __m128d Sy = _mm_loadu_pd(sy + j), Syy = _mm_loadu_pd(syy + j), Sxy = _mm_loadu_pd(sxy + j);
      const __m128d Mx = _mm_loadu_pd(mx + j), Rx = _mm_loadu_pd(rx + j);
      const __m128d m = _mm_mul_pd(Sy, inv_n);
      __m128d v = _mm_sub_pd(Syy, _mm_mul_pd(Sy, m));
      const __m128d cv = _mm_sub_pd(Sxy, _mm_mul_pd(Mx, Sy));
      const __m128d ok = _mm_cmpgt_pd(v, floor_y);
      if constexpr (kVlnc) {
        v = _mm_max_pd(v, zero);
        a1 = _mm_add_pd(a1, _mm_mul_pd(_mm_loadu_pd(qw + j), v));
        const __m128d sq = _mm_sqrt_pd(v);
        const __m128d ry =
            _mm_and_pd(ok, _mm_div_pd(one, _mm_or_pd(_mm_and_pd(ok, sq), _mm_andnot_pd(ok, one))));
        const __m128d alpha = _mm_mul_pd(sq, Rx);
        a0 = _mm_add_pd(a0, _mm_mul_pd(cv, alpha));
        if constexpr (kStore) {
          _mm_storeu_pd(s.c0 + k0 + j, alpha);
          _mm_storeu_pd(s.c1 + k0 + j, _mm_mul_pd(alpha, Mx));
          _mm_storeu_pd(s.c2 + k0 + j, _mm_mul_pd(_mm_mul_pd(cv, Rx), ry));
          _mm_storeu_pd(s.c3 + k0 + j, m);
        }
      } else {
        const __m128d sq = _mm_sqrt_pd(_mm_or_pd(_mm_and_pd(ok, v), _mm_andnot_pd(ok, one)));
        const __m128d ry = _mm_and_pd(ok, _mm_div_pd(one, sq));
        const __m128d r = _mm_mul_pd(Rx, ry), nc = _mm_mul_pd(cv, r);
        a0 = _mm_add_pd(a0, nc);
        if constexpr (kStore) {
          _mm_storeu_pd(s.c0 + k0 + j, r);
          _mm_storeu_pd(s.c1 + k0 + j, _mm_mul_pd(r, Mx));
          _mm_storeu_pd(s.c2 + k0 + j, _mm_sub_pd(zero, _mm_mul_pd(_mm_mul_pd(nc, ry), ry)));
          _mm_storeu_pd(s.c3 + k0 + j, m);
        }
      }
    }
    double t[2];
    _mm_storeu_pd(t, a0), acc0 = t[0] + t[1];
    _mm_storeu_pd(t, a1), acc1 = t[0] + t[1];
  }
#endif
  for (; j < n; ++j) {  // the same arithmetic, one window at a time
    const double m = sy[j] * s.inv_n;
    double v = syy[j] - sy[j] * m;
    const double cv = sxy[j] - mx[j] * sy[j];
    const bool ok = v > s.floor_y;
    if constexpr (kVlnc) {
      v = std::max(v, 0.0);
      acc1 += qw[j] * v;
      const double sq = std::sqrt(v), ry = ok ? 1.0 / sq : 0.0, alpha = sq * rx[j];
      acc0 += cv * alpha;
      if constexpr (kStore)
        s.c0[k0 + j] = alpha, s.c1[k0 + j] = alpha * mx[j], s.c2[k0 + j] = cv * rx[j] * ry, s.c3[k0 + j] = m;
    } else {
      const double ry = ok ? 1.0 / std::sqrt(v) : 0.0, r = rx[j] * ry, nc = cv * r;
      acc0 += nc;
      if constexpr (kStore)
        s.c0[k0 + j] = r, s.c1[k0 + j] = r * mx[j], s.c2[k0 + j] = 0.0 - nc * ry * ry, s.c3[k0 + j] = m;
    }
  }
  return {acc0, acc1};
}

// Pass 1's vertical running sums: adds the products y, y^2, x y of pixel row `in` and subtracts those of
// row `out` (-1: none), y = drr - mean formed on the fly.
void slide_products(const WindowPass& s, int in, int out, double* __restrict cy, double* __restrict cyy,
                    double* __restrict cxy) {
  const int W = s.width;
  const double mean = s.mean;
  const double* __restrict ya = s.y + static_cast<size_t>(in) * W;
  const double* __restrict xa = s.x + static_cast<size_t>(in) * W;
  if (out < 0) {
    for (int c = 0; c < W; ++c) {
      const double p = ya[c] - mean;
      cy[c] += p, cyy[c] += p * p, cxy[c] += xa[c] * p;
    }
    return;
  }
  const double* __restrict yb = s.y + static_cast<size_t>(out) * W;
  const double* __restrict xb = s.x + static_cast<size_t>(out) * W;
  for (int c = 0; c < W; ++c) {
    const double p = ya[c] - mean, q = yb[c] - mean;
    cy[c] += p - q, cyy[c] += p * p - q * q, cxy[c] += xa[c] * p - xb[c] * q;
  }
}

// Pass 1 over window rows [i0, i1): the windows' sums of y, y^2, x y (y the centred DRR).
template <bool kVlnc, bool kStore>
std::array<double, 2> window_rows(const WindowPass& s, int i0, int i1, double* scratch) {
  const int W = s.width, w = s.w, nwc = s.nwc;
  double* cy = scratch;  // per column: the window rows' sums
  double* cyy = cy + W;
  double* cxy = cyy + W;
  double* hy = cxy + W;  // per window column: the windows' sums
  double* hyy = hy + nwc;
  double* hxy = hyy + nwc;
  std::fill(cy, cy + 3 * static_cast<size_t>(W), 0.0);
  for (int r = i0; r < i0 + w; ++r) slide_products(s, r, -1, cy, cyy, cxy);
  std::array<double, 2> acc = {0, 0};
  for (int i = i0; i < i1; ++i) {
    if (i > i0) slide_products(s, i + w - 1, i - 1, cy, cyy, cxy);  // a row enters the windows, one leaves
    Wide a = 0, b = 0, c = 0;
    for (int k = 0; k < w; ++k) a += cy[k], b += cyy[k], c += cxy[k];
    hy[0] = double(a), hyy[0] = double(b), hxy[0] = double(c);
    for (int j = 1; j < nwc; ++j) {  // three independent chains of one addition each
      a += Wide(cy[j + w - 1]) - cy[j - 1], b += Wide(cyy[j + w - 1]) - cyy[j - 1],
          c += Wide(cxy[j + w - 1]) - cxy[j - 1];
      hy[j] = double(a), hyy[j] = double(b), hxy[j] = double(c);
    }
    const auto row = window_row<kVlnc, kStore>(s, static_cast<size_t>(i) * nwc, hy, hyy, hxy);
    acc[0] += row[0], acc[1] += row[1];
  }
  return acc;
}

// Pass 2 input: the per-window coefficients of pass 1 and how they combine.
struct GradientPass {
  const double* y;
  double mean;
  const double* x;
  int width, w, nwr, nwc;
  const double *c0, *c1, *c2, *c3, *qw;
  double cq;     // VLNC: b = c2 - cq in Q (the -2 VLNC / N of d den)
  double scale;  // SLNC 1/|Q|, VLNC 1/den
  const std::vector<const std::vector<double>*>* d;
  double* g;  // the derivative image, or null
};

// Pass 2's vertical running sums: adds window row `in` and subtracts window row `out` (either -1: none)
// of the four coefficient channels a = c0, am = c1, b, bm = b c3 (the subtracted values are the very
// values added w rows before, recomputed identically).
template <bool kVlnc>
void slide_coefficients(const GradientPass& s, int in, int out, double* __restrict a, double* __restrict am,
                        double* __restrict b, double* __restrict bm) {
  const int nwc = s.nwc;
  const double cq = s.cq;
  const size_t ki = static_cast<size_t>(std::max(in, 0)) * nwc,
               ko = static_cast<size_t>(std::max(out, 0)) * nwc;
  const double* __restrict i0 = s.c0 + ki;
  const double* __restrict i1 = s.c1 + ki;
  const double* __restrict i2 = s.c2 + ki;
  const double* __restrict i3 = s.c3 + ki;
  const double* __restrict iq = s.qw + ki;
  const double* __restrict o0 = s.c0 + ko;
  const double* __restrict o1 = s.c1 + ko;
  const double* __restrict o2 = s.c2 + ko;
  const double* __restrict o3 = s.c3 + ko;
  const double* __restrict oq = s.qw + ko;
  if (in >= 0 && out >= 0) {
    for (int j = 0; j < nwc; ++j) {
      const double bi = kVlnc ? i2[j] - cq * iq[j] : i2[j], bo = kVlnc ? o2[j] - cq * oq[j] : o2[j];
      a[j] += i0[j] - o0[j], am[j] += i1[j] - o1[j], b[j] += bi - bo, bm[j] += bi * i3[j] - bo * o3[j];
    }
  } else if (in >= 0) {
    for (int j = 0; j < nwc; ++j) {
      const double bi = kVlnc ? i2[j] - cq * iq[j] : i2[j];
      a[j] += i0[j], am[j] += i1[j], b[j] += bi, bm[j] += bi * i3[j];
    }
  } else if (out >= 0) {
    for (int j = 0; j < nwc; ++j) {
      const double bo = kVlnc ? o2[j] - cq * oq[j] : o2[j];
      a[j] -= o0[j], am[j] -= o1[j], b[j] -= bo, bm[j] -= bo * o3[j];
    }
  }
}

// Pass 2 over pixel rows [r0, r1): the box sums over the windows containing each pixel of
// a = c0, am = c1, b, bm = b c3, then g = scale (x A - AM + y B - BM) (g_p = sum over those windows of
// a (x_p - mx) + b (y_p - my)) and its dot products with the derivative images, a row at a time while
// the row is in the L1 cache.
template <bool kVlnc>
void gradient_rows(const GradientPass& s, int r0, int r1, double* scratch, double* acc) {
  const int W = s.width, w = s.w, nwr = s.nwr, nwc = s.nwc;
  // Column sums over the window rows containing the pixel row, padded by w zeros on both sides so
  // that the horizontal running sum needs no tests at the image's edges.
  const size_t L = static_cast<size_t>(nwc) + 2 * static_cast<size_t>(w);
  double* A = scratch;
  double* AM = A + L;
  double* B = AM + L;
  double* BM = B + L;
  double* row = BM + L;
  std::fill(A, A + 4 * L, 0.0);
  for (int i = std::max(0, r0 - w + 1); i <= std::min(nwr - 1, r0); ++i)
    slide_coefficients<kVlnc>(s, i, -1, A + w, AM + w, B + w, BM + w);
  const double mean = s.mean, scale = s.scale;
  for (int r = r0; r < r1; ++r) {
    if (r > r0)  // window row r starts covering pixel row r, window row r - w stops
      slide_coefficients<kVlnc>(s, r < nwr ? r : -1, r - w, A + w, AM + w, B + w, BM + w);
    const double* yr = s.y + static_cast<size_t>(r) * W;
    const double* xr = s.x + static_cast<size_t>(r) * W;
    double* g = s.g ? s.g + static_cast<size_t>(r) * W : row;
    double sa = 0, sam = 0, sb = 0, sbm = 0;
    for (int c = 0; c < W; ++c) {  // window columns c - w + 1 .. c: padded indices c + 1 .. c + w
      sa += A[c + w] - A[c], sam += AM[c + w] - AM[c], sb += B[c + w] - B[c], sbm += BM[c + w] - BM[c];
      g[c] = ((xr[c] * sa - sam) + ((yr[c] - mean) * sb - sbm)) * scale;
    }
    add_dots(g, *s.d, static_cast<size_t>(r) * W, static_cast<size_t>(W), acc);
  }
}

}  // namespace

MetricKind parse_metric(const std::string& name, const std::string& what) {
  if (name == "nc") return MetricKind::kNC;
  if (name == "slnc") return MetricKind::kSLNC;
  if (name == "vlnc") return MetricKind::kVLNC;
  if (name == "gc") return MetricKind::kGC;
  throw Error(what + ": unknown metric \"" + name + "\" (known: nc, slnc, vlnc, gc)");
}

bool has_residuals(MetricKind kind) { return kind == MetricKind::kNC || kind == MetricKind::kGC; }

std::string to_string(MetricKind kind) {
  switch (kind) {
    case MetricKind::kNC:
      return "nc";
    case MetricKind::kSLNC:
      return "slnc";
    case MetricKind::kVLNC:
      return "vlnc";
    case MetricKind::kGC:
      return "gc";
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
  if (options_.kind == MetricKind::kGC) {
    if (width < 3 || height < 3)
      throw Error(what + ": gc needs an image of at least 3 x 3 pixels, got " + std::to_string(width) +
                  " x " + std::to_string(height));
    // The pixels whose 3 x 3 neighbourhood is inside the image and the mask.
    std::vector<uint8_t> inner(n, 0);
    for (int r = 1; r < height - 1; ++r)
      for (int c = 1; c < width - 1; ++c) {
        bool in = true;
        for (int dr = -1; dr <= 1 && in; ++dr)
          for (int dc = -1; dc <= 1 && in; ++dc)
            in = !masked || mask_[static_cast<size_t>(r + dr) * width + (c + dc)];
        inner[static_cast<size_t>(r) * width + c] = in;
      }
    if (std::find(inner.begin(), inner.end(), 1) == inner.end())
      throw Error(what + ": the mask leaves no pixel with its 3 x 3 neighbourhood for gc");
    for (bool along_rows : {false, true}) {
      std::vector<double> grad;
      sobel(x_, width, height, along_rows, false, grad);
      parts_.push_back(std::make_shared<Similarity>(MetricOptions{MetricKind::kNC, options_.window},
                                                    std::move(grad), width, height, inner, what));
    }
    terms_ = parts_[0]->terms();
    return;
  }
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
  // The windows in Q, indexed by their top-left pixel (see WindowPass).
  const int nwr = height - w + 1, nwc = width - w + 1;
  std::vector<uint8_t> in_q(static_cast<size_t>(nwr) * nwc, 0);
  for (int i = 0; i < nwr; ++i)
    for (int j = 0; j < nwc; ++j) {
      if (masked && full[static_cast<size_t>(i + h) * width + (j + h)] < N - 0.5) continue;
      in_q[static_cast<size_t>(i) * nwc + j] = 1;
      ++terms_;
    }
  if (terms_ == 0)
    throw Error(what + ": no window of " + std::to_string(w) + " x " + std::to_string(w) +
                " pixels lies inside the image and the mask");
  floor_x_ = centre(x_, {}, N);
  // The measured image's window sums, once: running sums in Wide precision (the products too), so
  // that the one-pass vx = sum x^2 - (sum x)^2 / N keeps 11 more bits where a window is nearly flat
  // far from the image's mean (the windows whose 1/sqrt(vx) amplify every rounding).
  const bool vlnc = options_.kind == MetricKind::kVLNC;
  const size_t windows = in_q.size();
  mx_.resize(windows), rx_.resize(windows), qw_.resize(windows);
  std::vector<Wide> cs(static_cast<size_t>(width), 0), css(static_cast<size_t>(width), 0);
  const Wide Nw = N;
  auto add_row = [&](int r, Wide sign) {  // column sums over the window rows
    for (int c = 0; c < width; ++c) {
      const Wide v = x_[static_cast<size_t>(r) * width + c];
      cs[c] += sign * v, css[c] += sign * (v * v);
    }
  };
  for (int i = 0; i < nwr; ++i) {
    if (i == 0)
      for (int r = 0; r < w; ++r) add_row(r, 1);
    else
      add_row(i + w - 1, 1), add_row(i - 1, -1);  // the row entering the windows, the row leaving them
    Wide a = 0, b = 0;
    for (int j = 0; j < nwc; ++j) {
      if (j == 0)
        for (int c = 0; c < w; ++c) a += cs[c], b += css[c];
      else
        a += cs[j + w - 1] - cs[j - 1], b += css[j + w - 1] - css[j - 1];
      const size_t k = static_cast<size_t>(i) * nwc + j;
      const double vx = static_cast<double>(b - a * a / Nw);
      const bool live = in_q[k] && vx > floor_x_;  // a flat measured window has NC = 0 and no gradient
      mx_[k] = static_cast<double>(a / Nw);
      rx_[k] = !live ? 0.0 : vlnc ? 1.0 / (N * std::sqrt(vx)) : 1.0 / std::sqrt(vx);
      qw_[k] = in_q[k] ? 1.0 : 0.0;
    }
  }
}

double Similarity::evaluate(const std::vector<double>& drr,
                            const std::vector<const std::vector<double>*>& derivatives,
                            std::vector<double>* gradient, std::vector<double>* weights) const {
  const size_t n = x_.size();
  DRRLAB_CHECK(drr.size() == n, "DRR size differs from the measured image");
  if (options_.kind == MetricKind::kGC) {
    const bool want_g = (gradient && !derivatives.empty()) || weights;
    Workspace& ws = ws_;
    sobel(drr, width_, height_, false, false, ws.gx);
    sobel(drr, width_, height_, true, false, ws.gy);
    const double value = 0.5 * (parts_[0]->evaluate(ws.gx, {}, nullptr, want_g ? &ws.wx : nullptr) +
                                parts_[1]->evaluate(ws.gy, {}, nullptr, want_g ? &ws.wy : nullptr));
    if (want_g) {
      // g = (Sx^T wx + Sy^T wy) / 2 (the chain rule through the linear filters).
      sobel(ws.wx, width_, height_, false, true, ws.g);
      sobel(ws.wy, width_, height_, true, true, ws.t);
      for (size_t p = 0; p < n; ++p) ws.g[p] = 0.5 * (ws.g[p] + ws.t[p]);
    }
    return finish(value, derivatives, gradient, weights);
  }
  const bool want_grad = gradient && !derivatives.empty();
  const bool want_g = want_grad || weights;
  if (want_grad)
    for (const auto* d : derivatives)
      DRRLAB_CHECK(d->size() == n, "derivative image size differs from the measured image");
  static const std::vector<const std::vector<double>*> kNone;
  const auto& dots = want_grad ? derivatives : kNone;
  const size_t K = dots.size();
  Workspace& ws = ws_;
  // Stores the gradient from the blocks' partial dot products (in block order) and, when asked, g.
  auto deliver = [&](const Blocks& bl) {
    if (want_grad) {
      gradient->assign(K, 0.0);
      for (int b = 0; b < bl.count; ++b)
        for (size_t k = 0; k < K; ++k) (*gradient)[k] += ws.partial[static_cast<size_t>(b) * K + k];
    }
    if (weights) *weights = ws.g;
  };
  // No derivative image (a flat DRR, or VLNC's weights vanishing): g = 0.
  auto deliver_zero = [&] {
    if (want_grad) gradient->assign(K, 0.0);
    if (weights) weights->assign(n, 0.0);
  };
  const bool nc = options_.kind == MetricKind::kNC;
  const double N_terms =
      nc ? static_cast<double>(terms_) : static_cast<double>(options_.window) * options_.window;
  // The DRR is centred by its mean (shift_of) on the fly: y_p = drr_p - mean wherever it is read.
  const Shift shift = shift_of(drr, nc ? mask_ : std::vector<uint8_t>{}, N_terms);
  const double mean = shift.mean, floor_y = shift.floor;
  const double* yp = drr.data();
  const double* xp = x_.data();

  if (nc) {
    const bool masked = !mask_.empty();
    const uint8_t* mk = mask_.data();
    const Blocks bl = pixel_blocks(n);
    std::array<std::array<double, 3>, kMaxBlocks> part{};
    for_each_block(bl, [&](int b) {
      const size_t p0 = static_cast<size_t>(bl.begin(b)) * kChunk, p1 = std::min(n, bl.end(b) * kChunk);
      double sy[2] = {0, 0}, syy[2] = {0, 0}, sxy[2] = {0, 0};  // two lanes: independent chains
      size_t p = p0;
      for (; p + 2 <= p1; p += 2)
        for (int l = 0; l < 2; ++l) {
          const double y = masked && !mk[p + l] ? 0.0 : yp[p + l] - mean;
          sy[l] += y, syy[l] += y * y, sxy[l] += xp[p + l] * y;
        }
      for (; p < p1; ++p) {
        const double y = masked && !mk[p] ? 0.0 : yp[p] - mean;
        sy[0] += y, syy[0] += y * y, sxy[0] += xp[p] * y;
      }
      part[b] = {sy[0] + sy[1], syy[0] + syy[1], sxy[0] + sxy[1]};
    });
    double sy = 0, syy = 0, sxy = 0;
    for (int b = 0; b < bl.count; ++b) sy += part[b][0], syy += part[b][1], sxy += part[b][2];
    const double N = static_cast<double>(terms_);
    const double vy = syy - sy * sy / N, cov = sxy - Sx_ * sy / N;
    if (!(vx_total_ > floor_x_ && vy > floor_y)) {
      if (want_g) deliver_zero();
      return 0.0;
    }
    const double s = std::sqrt(vx_total_ * vy), value = cov / s;
    if (want_g) {
      // g_p = (x_p - mx) / s - NC (y_p - my) / vy over the mask, and its dot products, a chunk at a
      // time while it is in the L1 cache.
      const double mx = Sx_ / N, my = sy / N, ia = 1.0 / s, ib = value / vy;
      if (weights) ws.g.resize(n);
      ws.partial.assign(static_cast<size_t>(bl.count) * K, 0.0);
      for_each_block(bl, [&](int b) {
        const size_t p0 = static_cast<size_t>(bl.begin(b)) * kChunk, p1 = std::min(n, bl.end(b) * kChunk);
        double buf[512];
        for (size_t c0 = p0; c0 < p1; c0 += 512) {
          const size_t len = std::min<size_t>(512, p1 - c0);
          double* g = weights ? ws.g.data() + c0 : buf;
          for (size_t p = 0; p < len; ++p)
            g[p] = masked && !mk[c0 + p] ? 0.0 : (xp[c0 + p] - mx) * ia - ((yp[c0 + p] - mean) - my) * ib;
          add_dots(g, dots, c0, len, ws.partial.data() + static_cast<size_t>(b) * K);
        }
      });
      deliver(bl);
    }
    return std::clamp(value, -1.0, 1.0);  // rounding may leave |value| a few ulps above 1
  }

  // SLNC, VLNC.
  const bool vlnc = options_.kind == MetricKind::kVLNC;
  const int w = options_.window, W = width_, nwr = height_ - w + 1, nwc = width_ - w + 1;
  const double N = static_cast<double>(w) * w;
  const size_t windows = static_cast<size_t>(nwr) * nwc;
  if (want_g) ws.c0.resize(windows), ws.c1.resize(windows), ws.c2.resize(windows), ws.c3.resize(windows);
  // Per block: pass 1 needs 3 W + 3 nwc values, pass 2 4 (nwc + 2 w) + W = 5 W + 4 w + 4.
  const size_t stride = (6 * static_cast<size_t>(W) + 4 * static_cast<size_t>(w) + 15) / 8 * 8;
  ws.scratch.resize(stride * kMaxBlocks);
  const WindowPass wp{.y = yp,
                      .mean = mean,
                      .x = xp,
                      .width = W,
                      .w = w,
                      .nwc = nwc,
                      .inv_n = 1.0 / N,
                      .floor_y = floor_y,
                      .mx = mx_.data(),
                      .rx = rx_.data(),
                      .qw = qw_.data(),
                      .c0 = ws.c0.data(),
                      .c1 = ws.c1.data(),
                      .c2 = ws.c2.data(),
                      .c3 = ws.c3.data()};
  const Blocks b1 = blocks_of(nwr, 2 * w);
  std::array<std::array<double, 2>, kMaxBlocks> part{};
  for_each_block(b1, [&](int b) {
    double* scratch = ws.scratch.data() + static_cast<size_t>(b) * stride;
    const int i0 = b1.begin(b), i1 = b1.end(b);
    part[b] = vlnc ? (want_g ? window_rows<true, true>(wp, i0, i1, scratch)
                             : window_rows<true, false>(wp, i0, i1, scratch))
                   : (want_g ? window_rows<false, true>(wp, i0, i1, scratch)
                             : window_rows<false, false>(wp, i0, i1, scratch));
  });
  double acc0 = 0, acc1 = 0;
  for (int b = 0; b < b1.count; ++b) acc0 += part[b][0], acc1 += part[b][1];
  double value = 0, scale = 0, cq = 0;
  if (vlnc) {
    // VLNC = sum_q cov sqrt(vy) / (N sqrt(vx)) / sum_q vy / N; its derivative image has
    // a = alpha / den and b = (beta - 2 VLNC / N) / den in Q: the common 1/den is applied to g.
    const double den = acc1 / N;
    if (!(den > floor_y / N)) {
      if (want_g) deliver_zero();
      return 0.0;
    }
    value = acc0 / den, scale = 1.0 / den, cq = 2.0 * value / N;
  } else {
    value = acc0 / static_cast<double>(terms_), scale = 1.0 / static_cast<double>(terms_);
  }
  if (want_g) {
    if (weights) ws.g.resize(n);
    const Blocks b2 = blocks_of(height_, 2 * w);
    ws.partial.assign(static_cast<size_t>(b2.count) * K, 0.0);
    const GradientPass gp{.y = yp,
                          .mean = mean,
                          .x = xp,
                          .width = W,
                          .w = w,
                          .nwr = nwr,
                          .nwc = nwc,
                          .c0 = ws.c0.data(),
                          .c1 = ws.c1.data(),
                          .c2 = ws.c2.data(),
                          .c3 = ws.c3.data(),
                          .qw = qw_.data(),
                          .cq = cq,
                          .scale = scale,
                          .d = &dots,
                          .g = weights ? ws.g.data() : nullptr};
    for_each_block(b2, [&](int b) {
      double* scratch = ws.scratch.data() + static_cast<size_t>(b) * stride;
      double* acc = ws.partial.data() + static_cast<size_t>(b) * K;
      if (vlnc)
        gradient_rows<true>(gp, b2.begin(b), b2.end(b), scratch, acc);
      else
        gradient_rows<false>(gp, b2.begin(b), b2.end(b), scratch, acc);
    });
    deliver(b2);
  }
  return std::clamp(value, -1.0, 1.0);  // rounding may leave |value| a few ulps above 1
}

double Similarity::finish(double value, const std::vector<const std::vector<double>*>& derivatives,
                          std::vector<double>* gradient, std::vector<double>* weights) const {
  const size_t n = x_.size();
  const std::vector<double>& g = ws_.g;
  if (gradient && !derivatives.empty()) {
    const size_t K = derivatives.size();
    for (const auto* d : derivatives)
      DRRLAB_CHECK(d->size() == n, "derivative image size differs from the measured image");
    // The K dot products in one pass over g, in fixed blocks (their partial sums added in order).
    const Blocks bl = pixel_blocks(n);
    ws_.partial.assign(static_cast<size_t>(bl.count) * K, 0.0);
    for_each_block(bl, [&](int b) {
      const size_t p0 = static_cast<size_t>(bl.begin(b)) * kChunk, p1 = std::min(n, bl.end(b) * kChunk);
      for (size_t c0 = p0; c0 < p1; c0 += 512)
        add_dots(g.data() + c0, derivatives, c0, std::min<size_t>(512, p1 - c0),
                 ws_.partial.data() + static_cast<size_t>(b) * K);
    });
    gradient->assign(K, 0.0);
    for (int b = 0; b < bl.count; ++b)
      for (size_t k = 0; k < K; ++k) (*gradient)[k] += ws_.partial[static_cast<size_t>(b) * K + k];
  }
  if (weights) *weights = g;
  return std::clamp(value, -1.0, 1.0);  // rounding may leave |value| a few ulps above 1
}

int64_t Similarity::residual_count() const {
  if (options_.kind == MetricKind::kGC) return parts_[0]->residual_count() + parts_[1]->residual_count();
  return options_.kind == MetricKind::kNC ? terms_ : 0;
}

void Similarity::residuals(const std::vector<double>& drr,
                           const std::vector<const std::vector<double>*>& derivatives, double scale,
                           double* r, double* jacobian) const {
  const size_t n = x_.size();
  DRRLAB_CHECK(drr.size() == n, "DRR size differs from the measured image");
  DRRLAB_CHECK(has_residuals(options_.kind), "the metric has no least-squares form");
  const size_t K = jacobian ? derivatives.size() : 0;
  Workspace& ws = ws_;
  if (options_.kind == MetricKind::kGC) {
    const double s = scale / std::sqrt(2.0);
    ws.dgx.resize(K), ws.dgy.resize(K);
    std::vector<const std::vector<double>*> dx(K), dy(K);
    for (size_t k = 0; k < K; ++k) {
      sobel(*derivatives[k], width_, height_, false, false, ws.dgx[k]);
      sobel(*derivatives[k], width_, height_, true, false, ws.dgy[k]);
      dx[k] = &ws.dgx[k], dy[k] = &ws.dgy[k];
    }
    sobel(drr, width_, height_, false, false, ws.gx);
    sobel(drr, width_, height_, true, false, ws.gy);
    const int64_t m0 = parts_[0]->residual_count();
    parts_[0]->residuals(ws.gx, dx, s, r, jacobian);
    parts_[1]->residuals(ws.gy, dy, s, r + m0, jacobian ? jacobian + m0 * static_cast<int64_t>(K) : nullptr);
    return;
  }
  // NC: yhat - xhat over the mask's pixels, in pixel order.
  const bool masked = !mask_.empty();
  const double N = static_cast<double>(terms_);
  const Shift shift = shift_of(drr, mask_, N);
  double sy = 0, syy = 0;
  for (size_t p = 0; p < n; ++p)
    if (!masked || mask_[p]) {
      const double y = drr[p] - shift.mean;
      sy += y, syy += y * y;
    }
  const double my = sy / N, vy = syy - sy * sy / N, mx = Sx_ / N;
  const double inv_y = vy > shift.floor ? 1.0 / std::sqrt(vy) : 0.0;  // a flat DRR: yhat = 0, J = 0
  const double inv_x = vx_total_ > floor_x_ ? 1.0 / std::sqrt(vx_total_) : 0.0;
  std::vector<double> mean_d(K, 0.0), dot(K, 0.0);
  for (size_t k = 0; k < K; ++k) {
    const std::vector<double>& d = *derivatives[k];
    double sd = 0, syd = 0;
    for (size_t p = 0; p < n; ++p)
      if (!masked || mask_[p]) sd += d[p], syd += (drr[p] - shift.mean - my) * d[p];
    mean_d[k] = sd / N;
    dot[k] = syd * inv_y;  // yhat . (d - mean d), yhat having zero mean
  }
  int64_t i = 0;
  for (size_t p = 0; p < n; ++p) {
    if (masked && !mask_[p]) continue;
    const double yhat = (drr[p] - shift.mean - my) * inv_y;
    r[i] = scale * (yhat - (x_[p] - mx) * inv_x);
    for (size_t k = 0; k < K; ++k)
      jacobian[i * static_cast<int64_t>(K) + static_cast<int64_t>(k)] =
          scale * ((*derivatives[k])[p] - mean_d[k] - yhat * dot[k]) * inv_y;
    ++i;
  }
}

}  // namespace drrlab::registration
