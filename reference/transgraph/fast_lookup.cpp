// drrlab: the Transgraph's float32 AVX-512 lookup (reference/transgraph/fast_lookup.h).
#include "reference/transgraph/fast_lookup.h"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdio>
#include <limits>

#include "reference/transgraph/transgraph.h"

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define DRRLAB_TGFAST_AVX512 1
#include <immintrin.h>
#else
#define DRRLAB_TGFAST_AVX512 0
#endif

namespace drrlab::tgfast {

void build_index(TransgraphOffsetMajor& om) {
  constexpr int64_t kMax = std::numeric_limits<int32_t>::max() - 64;
  const size_t nK = om.ni.size(), nL = om.nj.size();
  om.fast_ok = false;
  for (auto* v : {&om.colA, &om.colN, &om.colM, &om.colP, &om.rowA, &om.rowN, &om.rowM, &om.rowP, &om.E,
                  &om.colG, &om.rowG})
    v->clear();
  om.E_pitch = 0;
  if (nK < 2 || nL < 2 || om.i0.size() != nK || om.j0.size() != nL || om.pi.size() < nK || om.pj.size() < nL)
    return;
  auto fill = [](std::vector<int32_t>& v, size_t n, auto&& f) {
    v.assign(n + 16, 0);
    for (size_t q = 0; q < n; ++q) {
      const int64_t x = f(q);
      if (x < 0 || x > kMax) return false;
      v[q] = static_cast<int32_t>(x);
    }
    return true;
  };
  bool ok = fill(om.colA, nK, [&](size_t q) { return int64_t{om.i0[q]}; }) &&
            fill(om.colN, nK, [&](size_t q) { return int64_t{om.ni[q]}; }) &&
            fill(om.colM, nK, [&](size_t q) { return std::max<int64_t>(om.ni[q] - 1, 0); }) &&
            fill(om.colP, nK, [&](size_t q) { return om.pi[q]; }) &&
            fill(om.rowA, nL, [&](size_t q) { return int64_t{om.j0[q]}; }) &&
            fill(om.rowN, nL, [&](size_t q) { return int64_t{om.nj[q]}; }) &&
            fill(om.rowM, nL, [&](size_t q) { return std::max<int64_t>(om.nj[q] - 1, 0); }) &&
            fill(om.rowP, nL, [&](size_t q) { return om.pj[q] * om.NI; });
  if (ok) {
    om.E_pitch = static_cast<int64_t>(nL) + 3;
    om.E.assign((nK + 3) * static_cast<size_t>(om.E_pitch), 0);
    for (size_t k = 0; k < nK && ok; ++k)
      for (size_t l = 0; l < nL; ++l) {
        const int64_t E = int64_t{om.rowP[l]} + int64_t{om.rowN[l]} * om.colP[k] - om.colA[k] -
                          int64_t{om.colN[k]} * om.rowA[l];
        if (E < -kMax || E > kMax) {
          ok = false;
          break;
        }
        om.E[k * static_cast<size_t>(om.E_pitch) + l] = static_cast<int32_t>(E);
      }
  }
  // Groups of n consecutive offsets: the columns (rows) storing all of them. Past the padded arrays: empty.
  auto groups = [](const std::vector<int32_t>& A, const std::vector<int32_t>& N, int nmax,
                   std::vector<int32_t>& G) {
    const size_t pitch = A.size();
    G.assign(2 * pitch * static_cast<size_t>(nmax - 1), 0);
    for (int n = 2; n <= nmax; ++n)
      for (size_t q = 0; q < pitch; ++q) {
        int64_t lo = 0, hi = -1;
        if (q + n <= pitch) {
          lo = std::numeric_limits<int64_t>::min(), hi = std::numeric_limits<int64_t>::max();
          for (int d = 0; d < n; ++d)
            lo = std::max<int64_t>(lo, A[q + d]), hi = std::min<int64_t>(hi, int64_t{A[q + d]} + N[q + d]);
        }
        G[2 * ((n - 2) * pitch + q)] = static_cast<int32_t>(lo);
        G[2 * ((n - 2) * pitch + q) + 1] = static_cast<int32_t>(std::max<int64_t>(hi, -1));
      }
  };
  if (ok) {
    groups(om.colA, om.colN, 4, om.colG);
    groups(om.rowA, om.rowN, 3, om.rowG);
  }
  if (!ok) {
    for (auto* v : {&om.colA, &om.colN, &om.colM, &om.colP, &om.rowA, &om.rowN, &om.rowM, &om.rowP, &om.E,
                    &om.colG, &om.rowG})
      v->clear();
    om.E_pitch = 0;
    return;
  }
  om.fast_ok = true;
}

bool make_table(const TransgraphTable& tb, Table* out) {
  if (tb.layout != TransgraphLayout::kOffsetMajor || tb.partial || !tb.om.fast_ok) return false;
  constexpr int64_t kMax = std::numeric_limits<int32_t>::max() - 64;
  // ns < 32000: the 16-bit kernels permute by column in 16-bit words.
  if (tb.value_count > kMax || tb.ns < 2 || tb.nt < 2 || tb.ns >= 32000) return false;
  const TransgraphOffsetMajor& om = tb.om;
  Table t;
  t.count = tb.value_count;
  t.ns = tb.ns, t.nt = tb.nt;
  t.nK = static_cast<int32_t>(om.ni.size()), t.nL = static_cast<int32_t>(om.nj.size());
  switch (tb.value_type) {
    case TransgraphValueType::kFloat32:
      t.type = 0, t.v32 = tb.values;
      break;
    case TransgraphValueType::kFloat16:
      t.type = 1, t.v16 = tb.values16;
      break;
    case TransgraphValueType::kQuantised16:
      t.type = 2, t.v16 = tb.values16;
      t.q_scale = static_cast<float>(tb.value_scale), t.q_offset = static_cast<float>(tb.value_offset);
      break;
  }
  if ((t.type == 0 && !t.v32) || (t.type != 0 && !t.v16)) return false;
  t.colA = om.colA.data(), t.colN = om.colN.data(), t.colM = om.colM.data(), t.colP = om.colP.data();
  t.rowA = om.rowA.data(), t.rowN = om.rowN.data(), t.rowM = om.rowM.data(), t.rowP = om.rowP.data();
  t.E = om.E.data(), t.E_pitch = om.E_pitch;
  t.colG = om.colG.data(), t.rowG = om.rowG.data();
  t.G_pitch_k = static_cast<int64_t>(om.colA.size()), t.G_pitch_l = static_cast<int64_t>(om.rowA.size());
  *out = t;
  return true;
}

namespace {

// The t margin of the float32 support-box test (render_row).
constexpr float kMarginT = 2e-5f;

double det3(const double* a, const double* b, const double* d) {
  return a[0] * (b[1] * d[2] - b[2] * d[1]) - a[1] * (b[0] * d[2] - b[2] * d[0]) +
         a[2] * (b[0] * d[1] - b[1] * d[0]);
}

// The silhouette of the box [lo, hi] (relative to the source) through the pixel frame c = [X0 Xu Xv]
// (det: its determinant); false (n = 0) when a corner is not at t > 1e-6. t_lo, t_hi: the corners'
// extreme t (a point's t along every pixel's segment is an affine function of the point, so the box's
// points lie in [t_lo, t_hi]).
bool silhouette(const double* const c[3], double det, const double lo[3], const double hi[3],
                Frame::Silhouette* s, double* t_lo, double* t_hi) {
  s->n = 0;
  double pc[8], pr[8];
  *t_lo = std::numeric_limits<double>::infinity(), *t_hi = -*t_lo;
  for (int n = 0; n < 8; ++n) {
    double Y[3];
    for (int a = 0; a < 3; ++a) Y[a] = (n >> a) & 1 ? hi[a] : lo[a];
    // Y = t (X0 + col Xu + row Xv): M (t, t col, t row) = Y, Cramer's rule.
    const double t = det3(Y, c[1], c[2]) / det;
    // In front of the source with room to spare: the projection is then a projective map of the box, and
    // the box's image is the convex hull of its corners' images.
    if (!(t > 1e-6)) return false;
    *t_lo = std::min(*t_lo, t), *t_hi = std::max(*t_hi, t);
    pc[n] = det3(c[0], Y, c[2]) / det / t;
    pr[n] = det3(c[0], c[1], Y) / det / t;
    if (!std::isfinite(pc[n]) || !std::isfinite(pr[n])) return false;
  }
  // Convex hull (Andrew's monotone chain), counter-clockwise.
  int order[8];
  for (int n = 0; n < 8; ++n) order[n] = n;
  std::sort(order, order + 8,
            [&](int a, int b) { return pc[a] < pc[b] || (pc[a] == pc[b] && pr[a] < pr[b]); });
  auto cross = [&](int o, int a, int b) {
    return (pc[a] - pc[o]) * (pr[b] - pr[o]) - (pr[a] - pr[o]) * (pc[b] - pc[o]);
  };
  int h[16], m = 0;
  for (int q = 0; q < 8; ++q) {
    while (m >= 2 && cross(h[m - 2], h[m - 1], order[q]) <= 0) --m;
    h[m++] = order[q];
  }
  for (int q = 6, lower = m + 1; q >= 0; --q) {
    while (m >= lower && cross(h[m - 2], h[m - 1], order[q]) <= 0) --m;
    h[m++] = order[q];
  }
  --m;  // the last point is the first
  if (m < 3 || m > 8) return false;
  s->ne = 0;
  for (int q = 0; q < m; ++q) {
    const int p = q + 1 == m ? 0 : q + 1;
    double ra = pr[h[q]], rb = pr[h[p]], ca = pc[h[q]], cb = pc[h[p]];
    if (ra == rb) continue;
    if (ra > rb) std::swap(ra, rb), std::swap(ca, cb);
    s->r_lo[s->ne] = ra, s->r_hi[s->ne] = rb, s->c_lo[s->ne] = ca, s->slope[s->ne] = (cb - ca) / (rb - ra);
    ++s->ne;
  }
  s->n = m;
  return true;
}

}  // namespace

void row_span(const Frame::Silhouette& s, int row, double* lo, double* hi) {
  // (A horizontal edge's ends are ends of its neighbours: the edges that cross the row bound the span.)
  double a = std::numeric_limits<double>::infinity(), b = -a;
  for (int q = 0; q < s.ne; ++q) {
    const double col = s.c_lo[q] + (row - s.r_lo[q]) * s.slope[q];
    const bool in = s.r_lo[q] <= row && row <= s.r_hi[q];
    a = in ? std::min(a, col) : a;
    b = in ? std::max(b, col) : b;
  }
  *lo = a, *hi = b;
}

void set_silhouette(Frame& fr, const double box_lo[3], const double box_hi[3], const double X0[3],
                    const double Xu[3], const double Xv[3], int cols, int rows) {
  fr.outer.n = fr.inner.n = 0;
  const double* c[3] = {X0, Xu, Xv};
  const double det = det3(c[0], c[1], c[2]);
  auto norm = [](const double* a) { return std::sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]); };
  if (!std::isfinite(det) || std::abs(det) <= 1e-12 * norm(X0) * norm(Xu) * norm(Xv)) return;
  double lo[3], hi[3], t_lo, t_hi;
  constexpr double kWiden = 0.01;  // voxels
  for (int a = 0; a < 3; ++a) lo[a] = box_lo[a] - kWiden, hi[a] = box_hi[a] + kWiden;
  if (!silhouette(c, det, lo, hi, &fr.outer, &t_lo, &t_hi)) return;
  // Inner: the longest segment (|x3 - xs| is convex in the pixel, so at a detector corner) sets delta.
  double len = 0;
  for (int n = 0; n < 4; ++n) {
    const double u = (n & 1) ? cols - 1 : 0, v = (n & 2) ? rows - 1 : 0;
    const double X[3] = {X0[0] + u * Xu[0] + v * Xv[0], X0[1] + u * Xu[1] + v * Xv[1],
                         X0[2] + u * Xu[2] + v * Xv[2]};
    len = std::max(len, norm(X));
  }
  const double delta = 0.05 + 2.0 * kMarginT * len;
  for (int a = 0; a < 3; ++a) {
    lo[a] = box_lo[a], hi[a] = box_hi[a];
    if (hi[a] - lo[a] <= 4 * delta) return;
  }
  double box_t_lo, box_t_hi;
  Frame::Silhouette whole;
  if (!silhouette(c, det, lo, hi, &whole, &box_t_lo, &box_t_hi) || !(box_t_lo > 1e-3 && box_t_hi < 1 - 1e-3))
    return;
  for (int a = 0; a < 3; ++a) lo[a] += delta, hi[a] -= delta;
  (void)silhouette(c, det, lo, hi, &fr.inner, &t_lo, &t_hi);
}

#if DRRLAB_TGFAST_AVX512

bool available() {
  __builtin_cpu_init();
  return __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") &&
         __builtin_cpu_supports("avx512vl") && __builtin_cpu_supports("avx512dq") &&
         __builtin_cpu_supports("f16c");
}

// GCC 12's avx512fintrin.h trips -W(maybe-)uninitialized in _mm512_undefined_* helpers.
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wuninitialized"
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"

#define DRRLAB_TGFAST_TARGET __attribute__((target("avx512f,avx512bw,avx512vl,avx512dq,f16c")))
// Helpers of the row loop: always inlined (a call would spill every vector register around it).
#define DRRLAB_TGFAST_INLINE DRRLAB_TGFAST_TARGET inline __attribute__((always_inline))
// Loops over windows, images and rows: fully unrolled, so that their arrays live in registers (GCC
// otherwise keeps them as loops over stack arrays: measured twice the instructions of the fetch).
#define DRRLAB_TGFAST_UNROLL _Pragma("GCC unroll 64")

namespace {

// Where element e of `base` would be, for a prefetch (which does not fault): e may lie past the table, so
// the address is computed as an integer, not by pointer arithmetic.
template <class T>
inline const char* prefetch_address(const T* base, int64_t e) {
  return reinterpret_cast<const char*>(reinterpret_cast<uintptr_t>(base) +
                                       static_cast<uintptr_t>(e * int64_t{sizeof(T)}));
}

// The lane of v that the broadcast index `lane` names (a permute, not a store and reload: a wide store
// does not forward to narrow loads).
DRRLAB_TGFAST_INLINE int32_t lane_of(__m512i v, __m512i lane) {
  return _mm_cvtsi128_si32(_mm512_castsi512_si128(_mm512_permutexvar_epi32(lane, v)));
}

// The words x (low half) and x + 1 (high half) of 16 lanes (x < 32767): permute indices of pairs.
DRRLAB_TGFAST_INLINE __m512i word_pairs(__m512i x) {
  const __m256i w = _mm512_cvtepi32_epi16(x);
  return _mm512_inserti64x4(_mm512_castsi256_si512(w), _mm256_add_epi16(w, _mm256_set1_epi16(1)), 1);
}

// The 16 entries of `table` at k (per lane) and k + 1: a window permute when the lanes' k span
// at most 15 entries, gathers otherwise.
struct PairLookup {
  bool window;
  __m512i rel0, rel1;  // window: k - w and k + 1 - w
  __m512i k0, k1;      // gathers: k and k + 1
  __mmask16 m;
  int32_t w;
};

// Along a row the crossings are monotone in the column (each is a ratio of affine functions of it), so
// the lanes' extremes are (up to rounding) at the first and last lane of m; the window is used only if
// every lane of m then falls inside it (checked).
DRRLAB_TGFAST_INLINE PairLookup pair_lookup(__m512i k, __mmask16 m) {
  PairLookup p;
  p.m = m;
  const int32_t a = lane_of(k, _mm512_set1_epi32(__builtin_ctz(m)));
  const int32_t b = lane_of(k, _mm512_set1_epi32(31 - __builtin_clz(m)));
  const int32_t kmin = std::min(a, b);
  p.w = kmin;
  p.rel0 = _mm512_sub_epi32(k, _mm512_set1_epi32(kmin));
  p.rel1 = _mm512_add_epi32(p.rel0, _mm512_set1_epi32(1));
  p.window = std::max(a, b) - kmin <= 14 && _mm512_mask_cmpgt_epu32_mask(m, p.rel0, _mm512_set1_epi32(14)) ==
                                                0;  // unsigned: rel0 < 0 fails too
  p.k0 = k;
  p.k1 = _mm512_add_epi32(k, _mm512_set1_epi32(1));
  return p;
}

DRRLAB_TGFAST_INLINE void lookup(const PairLookup& p, const int32_t* table, __m512i* at0, __m512i* at1) {
  if (p.window) {
    const __m512i win = _mm512_loadu_si512(table + p.w);
    *at0 = _mm512_permutexvar_epi32(p.rel0, win);
    *at1 = _mm512_permutexvar_epi32(p.rel1, win);
  } else {
    *at0 = _mm512_mask_i32gather_epi32(_mm512_setzero_si512(), p.m, p.k0, table, 4);
    *at1 = _mm512_mask_i32gather_epi32(_mm512_setzero_si512(), p.m, p.k1, table, 4);
  }
}

// 32 16-bit values from element e of a 16-bit table (the elements outside the table read as 0).
DRRLAB_TGFAST_INLINE __m512i load32(const Table& tb, int64_t e) {
  if (e >= 0 && e + 32 <= tb.count) return _mm512_loadu_si512(tb.v16 + e);
  const int64_t lo = std::max<int64_t>(0, -e), hi = std::min<int64_t>(32, tb.count - e);
  if (hi <= lo) return _mm512_setzero_si512();
  const uint64_t bits = ((hi == 32 ? ~uint64_t{0} : (uint64_t{1} << hi) - 1) & ~((uint64_t{1} << lo) - 1));
  return _mm512_maskz_loadu_epi16(static_cast<__mmask32>(bits), tb.v16 + e);
}

DRRLAB_TGFAST_INLINE void decode16(const Table& tb, __m512i w, __m512* lo, __m512* hi) {
  const __m256i a = _mm512_castsi512_si256(w), b = _mm512_extracti64x4_epi64(w, 1);
  if (tb.type == 1) {
    *lo = _mm512_cvtph_ps(a);
    *hi = _mm512_cvtph_ps(b);
  } else {
    const __m512 scale = _mm512_set1_ps(tb.q_scale), offset = _mm512_set1_ps(tb.q_offset);
    *lo = _mm512_fmadd_ps(scale, _mm512_cvtepi32_ps(_mm512_cvtepu16_epi32(a)), offset);
    *hi = _mm512_fmadd_ps(scale, _mm512_cvtepi32_ps(_mm512_cvtepu16_epi32(b)), offset);
  }
}

// 16-bit tables: the sixteen values of the lanes ok, as w[b][0] = words (i, j) (low half) and
// (i + 1, j) (high half) of (a, b) image b = dk + 2 dl, w[b][1] the same for row j + 1; value (i, j) of
// image b is at element rb[b] + i, row j + 1 at rb[b] + cn[dk] + i. Lanes with the same (k, l, j) whose
// i lie within 15 of the first one's form a group that reads one window of 32 values per image and row
// (eight loads and eight word permutes; neighbouring pixels usually share (k, l, j), about two groups
// per 16 pixels). iw2: the words i (low half) and i + 1 (high half) of the lanes.
DRRLAB_TGFAST_INLINE void load_cells16(const Table& tb, __mmask16 ok, const __m512i* rb, const __m512i* cn,
                                       __m512i i, __m512i k, __m512i l, __m512i j, __m512i iw2,
                                       __m512i w[4][2]) {
  for (int b = 0; b < 4; ++b) w[b][0] = w[b][1] = _mm512_setzero_si512();
  for (__mmask16 rem = ok; rem;) {
    const __m512i lane = _mm512_set1_epi32(__builtin_ctz(rem));
    __mmask16 g = _mm512_mask_cmpeq_epi32_mask(rem, k, _mm512_permutexvar_epi32(lane, k));
    g = _mm512_mask_cmpeq_epi32_mask(g, l, _mm512_permutexvar_epi32(lane, l));
    g = _mm512_mask_cmpeq_epi32_mask(g, j, _mm512_permutexvar_epi32(lane, j));
    const int32_t start = _mm_cvtsi128_si32(_mm512_castsi512_si128(_mm512_permutexvar_epi32(lane, i))) - 15;
    const __m512i perm = _mm512_sub_epi16(iw2, _mm512_set1_epi16(static_cast<int16_t>(start)));
    g = _mm256_mask_cmple_epu16_mask(g, _mm512_castsi512_si256(perm), _mm256_set1_epi16(30));
    const __mmask32 g32 = static_cast<__mmask32>(g) | (static_cast<__mmask32>(g) << 16);
    for (int b = 0; b < 4; ++b) {
      const int64_t e0 = int64_t{lane_of(rb[b], lane)} + start, stride = lane_of(cn[b & 1], lane);
      w[b][0] = _mm512_mask_mov_epi16(w[b][0], g32, _mm512_permutexvar_epi16(perm, load32(tb, e0)));
      w[b][1] = _mm512_mask_mov_epi16(w[b][1], g32, _mm512_permutexvar_epi16(perm, load32(tb, e0 + stride)));
      // The next pixel row reads about one C0 row further: fetch row j + 2 of this window now (a
      // prefetch does not fault, wherever it points).
      const char* next = prefetch_address(tb.v16, e0 + 2 * stride);
      _mm_prefetch(next, _MM_HINT_T0);
      _mm_prefetch(next + 62, _MM_HINT_T0);
    }
    rem = static_cast<__mmask16>(rem & ~g);
  }
}

// The usual case: the lanes m (crossings monotone along the row) span at most three
// offsets k, two offsets l and three C0 rows j (k in [k0, k0 + sk], l in [l0, l0 + sl], j in [j0, j0 + sj];
// sk, sj <= 2, sl <= 1) and at most 31 columns i, and every column and row they can read is stored. Then
// one window of 32 values per (a, b) image (k0 .. k0 + 1 + sk) x (l0 .. l0 + 1 + sl) and row
// (j0 .. j0 + 1 + sj) serves all lanes (8 to 48 loads and word permutes, and blends by the lanes'
// k - k0, l - l0, j - j0), with no per-lane index data. The (sj, sl, sk) shape is a template argument
// of the fetch (fetch_block): no data-dependent branch inside a block.
enum LaneSet { kK1, kK2, kL1, kJ1, kJ2 };
struct BlockPlan {
  __m512i perm;                   // words i - i0 (low half) and i + 1 - i0 (high half)
  alignas(64) int32_t e[16];      // e[4 a + b] (b < 3): element of value (i0, j0) of image (k0 + a, l0 + b)
  alignas(16) int32_t stride[4];  // row stride of the images of offset k0 + a
  __m512i rel;                    // i - i0 (float32 tables)
  // The lanes at k0 + 1 or more, k0 + 2, l0 + 1, j0 + 1 or more, j0 + 2 (index kK1 ... kJ2): as lanes (q)
  // and on both word halves (w, 16-bit tables).
  __mmask16 q[5];
  __mmask32 w[5];
  int shape;  // sj + 3 sl + 6 sk
  // Element of row j0 + r of image (k0 + a, l0 + b) at column i0.
  int64_t at(int a, int b, int r) const { return int64_t{e[4 * a + b]} + int64_t{r} * stride[a]; }
};

// A block's pass-1 results, kept for passes 2 and 3 (the lanes as int32 arrays: pass 2 reads the first
// and last lane with scalar loads).
struct Front {
  alignas(64) int32_t i[16], j[16], k[16], l[16];
  __m512 A, B, C, D;
  __mmask16 lanes, m, miss_ok;
  int c;  // first column
};

// The plan of a block; false when the block is not such a case. (float32 tables: the same windows of 32
// values, as two registers permuted lane-wise.)
DRRLAB_TGFAST_INLINE bool plan_block(const Table& tb, const Front& F, bool is16, BlockPlan* p) {
  const __mmask16 m = F.m;
  const int f = __builtin_ctz(m), L = 31 - __builtin_clz(m);
  // (i, j, k, l) of the first and last lane: their minimum, and the spans.
  const __m128i first = _mm_setr_epi32(F.i[f], F.j[f], F.k[f], F.l[f]);
  const __m128i last = _mm_setr_epi32(F.i[L], F.j[L], F.k[L], F.l[L]);
  const __m128i lo = _mm_min_epi32(first, last), span = _mm_sub_epi32(_mm_max_epi32(first, last), lo);
  if (_mm_movemask_ps(_mm_castsi128_ps(_mm_cmpgt_epi32(span, _mm_setr_epi32(30, 2, 2, 1))))) return false;
  const int32_t i0 = _mm_cvtsi128_si32(lo), j0 = _mm_extract_epi32(lo, 1), k0 = _mm_extract_epi32(lo, 2),
                l0 = _mm_extract_epi32(lo, 3);
  const int32_t si = _mm_cvtsi128_si32(span), sj = _mm_extract_epi32(span, 1),
                sk = _mm_extract_epi32(span, 2), sl = _mm_extract_epi32(span, 3);
  // Stored: columns i0 .. i0 + si + 1 of offsets k0 .. k0 + 1 + sk, rows j0 .. j0 + 1 + sj of l0 .. l0 + 1 +
  // sl (the group tables).
  const int32_t* gk = tb.colG + 2 * (sk * tb.G_pitch_k + k0);
  const int32_t* gl = tb.rowG + 2 * (sl * tb.G_pitch_l + l0);
  if ((i0 < gk[0]) | (i0 + si + 1 >= gk[1]) | (j0 < gl[0]) | (j0 + 1 + sj >= gl[1])) return false;
  const __m512i i = _mm512_load_si512(F.i), j = _mm512_load_si512(F.j), k = _mm512_load_si512(F.k),
                l = _mm512_load_si512(F.l);
  const __m512i rel = _mm512_sub_epi32(i, _mm512_set1_epi32(i0));
  // Every lane inside (monotone up to rounding: checked).
  const __mmask16 out =
      _mm512_mask_cmpgt_epu32_mask(m, rel, _mm512_set1_epi32(si)) |
      _mm512_mask_cmpgt_epu32_mask(m, _mm512_sub_epi32(k, _mm512_set1_epi32(k0)), _mm512_set1_epi32(sk)) |
      _mm512_mask_cmpgt_epu32_mask(m, _mm512_sub_epi32(l, _mm512_set1_epi32(l0)), _mm512_set1_epi32(sl)) |
      _mm512_mask_cmpgt_epu32_mask(m, _mm512_sub_epi32(j, _mm512_set1_epi32(j0)), _mm512_set1_epi32(sj));
  if (out) return false;
  // e[4 a + b] = E[k0 + a][l0 + b] + i0 + colN[k0 + a] j0 (Table::E; rows padded by 3 in l, and by 3 in k).
  const int32_t* E = tb.E + static_cast<size_t>(k0) * tb.E_pitch + l0;
  __m512i Ev = _mm512_castsi128_si512(_mm_loadu_si128(reinterpret_cast<const __m128i*>(E)));
  Ev = _mm512_inserti32x4(Ev, _mm_loadu_si128(reinterpret_cast<const __m128i*>(E + tb.E_pitch)), 1);
  Ev = _mm512_inserti32x4(Ev, _mm_loadu_si128(reinterpret_cast<const __m128i*>(E + 2 * tb.E_pitch)), 2);
  Ev = _mm512_inserti32x4(Ev, _mm_loadu_si128(reinterpret_cast<const __m128i*>(E + 3 * tb.E_pitch)), 3);
  const __m128i stride = _mm_loadu_si128(reinterpret_cast<const __m128i*>(tb.colN + k0));  // padded by 16
  const __m512i by_a = _mm512_setr_epi32(0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3);
  const __m512i stride_a = _mm512_permutexvar_epi32(by_a, _mm512_castsi128_si512(stride));
  const __m512i e = _mm512_add_epi32(
      Ev, _mm512_add_epi32(_mm512_set1_epi32(i0), _mm512_mullo_epi32(stride_a, _mm512_set1_epi32(j0))));
  // Every window the fetch loads (a < 2 + sk, b < 2 + sl, rows to j0 + 1 + sj) inside the table: they start
  // at stored values, so only the last can run past the end; such a block takes the general path. (Values
  // fit in int32: make_table.)
  const __mmask16 used = static_cast<__mmask16>((sl ? 0x7 : 0x3) * (sk == 2   ? 0x1111
                                                                    : sk == 1 ? 0x0111
                                                                              : 0x0011));
  const __m512i end = _mm512_add_epi32(e, _mm512_mullo_epi32(stride_a, _mm512_set1_epi32(1 + sj)));
  if (_mm512_mask_cmpgt_epi32_mask(used, end, _mm512_set1_epi32(static_cast<int32_t>(tb.count - 32))))
    return false;
  _mm512_store_si512(p->e, e);
  _mm_store_si128(reinterpret_cast<__m128i*>(p->stride), stride);
  p->rel = rel;
  p->q[kK1] = _mm512_mask_cmpneq_epi32_mask(m, k, _mm512_set1_epi32(k0));
  p->q[kK2] = _mm512_mask_cmpeq_epi32_mask(m, k, _mm512_set1_epi32(k0 + 2));
  p->q[kL1] = _mm512_mask_cmpneq_epi32_mask(m, l, _mm512_set1_epi32(l0));
  p->q[kJ1] = _mm512_mask_cmpneq_epi32_mask(m, j, _mm512_set1_epi32(j0));
  p->q[kJ2] = _mm512_mask_cmpeq_epi32_mask(m, j, _mm512_set1_epi32(j0 + 2));
  if (is16) {
    p->perm = word_pairs(rel);
    for (int n = 0; n < 5; ++n) p->w[n] = _mm512_kunpackw(p->q[n], p->q[n]);
  }
  p->shape = sj + 3 * sl + 6 * sk;
  return true;
}

// Masked moves of words (16-bit windows, lane masks on both word halves) and of floats.
struct Words {
  using V = __m512i;
  using M = __mmask32;
  DRRLAB_TGFAST_INLINE static V blend(V a, M m, V b) { return _mm512_mask_mov_epi16(a, m, b); }
  static M mask(const BlockPlan& p, LaneSet n) { return p.w[n]; }
};
struct Floats {
  using V = __m512;
  using M = __mmask16;
  DRRLAB_TGFAST_INLINE static V blend(V a, M m, V b) { return _mm512_mask_mov_ps(a, m, b); }
  static M mask(const BlockPlan& p, LaneSet n) { return p.q[n]; }
};

// Window (a, b, c) of an array W[a][b][c] of nl x nr of T::V.
template <class T>
struct WindowAt {
  const typename T::V* w;
  int nl, nr;
  DRRLAB_TGFAST_INLINE typename T::V operator()(int a, int b, int c) const {
    return w[(a * nl + b) * nr + c];
  }
};

// Each lane's window for corner (dk, dl) and row r: W(dk + (k - k0), dl + (l - l0), r + (j - j0)),
// blended from the windows W(a, b, c) (at(a, b, c) returns it) by the plan's lane masks.
template <int SJ, int SL, int SK, class T, class At>
DRRLAB_TGFAST_INLINE typename T::V select_window(const BlockPlan& p, const At& at, int dk, int dl, int r) {
  typename T::V y[1 + SK];
  DRRLAB_TGFAST_UNROLL
  for (int a = 0; a <= SK; ++a) {
    typename T::V x[2];
    DRRLAB_TGFAST_UNROLL
    for (int b = 0; b <= SL; ++b) {
      x[b] = at(dk + a, dl + b, r);
      if constexpr (SJ >= 1) x[b] = T::blend(x[b], T::mask(p, kJ1), at(dk + a, dl + b, r + 1));
      if constexpr (SJ == 2) x[b] = T::blend(x[b], T::mask(p, kJ2), at(dk + a, dl + b, r + 2));
    }
    if constexpr (SL)
      y[a] = T::blend(x[0], T::mask(p, kL1), x[1]);
    else
      y[a] = x[0];
  }
  typename T::V z = y[0];
  if constexpr (SK >= 1) z = T::blend(z, T::mask(p, kK1), y[1]);
  if constexpr (SK == 2) z = T::blend(z, T::mask(p, kK2), y[2]);
  return z;
}

// 16-bit tables: the words of a planned block of shape (SJ, SL, SK), as load_cells16 fills them.
// Where two windows are the only choice along one axis, one two-source word permute (index bit 5: the
// second window) both gathers and selects: along j for SJ = 1 (rows r and r + 1), along k for SJ = 0 and
// SK = 1 (images dk and dk + 1); otherwise each window is permuted and the lanes' windows are blended.
struct Fetch16 {
  template <int SJ, int SL, int SK>
  DRRLAB_TGFAST_INLINE static void run(const Table& tb, const BlockPlan& p, __m512i (*w)[2]) {
    constexpr int NK = 2 + SK, NL = 2 + SL, NR = 2 + SJ;
    __m512i R[NK][NL][NR];  // the raw windows
    DRRLAB_TGFAST_UNROLL
    for (int a = 0; a < NK; ++a) DRRLAB_TGFAST_UNROLL
    for (int b = 0; b < NL; ++b) {
      DRRLAB_TGFAST_UNROLL
      for (int r = 0; r < NR; ++r) R[a][b][r] = _mm512_loadu_si512(tb.v16 + p.at(a, b, r));
      // The next pixel row reads about one C0 row further: fetch it now (a prefetch does not fault).
      const char* next = prefetch_address(tb.v16, p.at(a, b, NR));
      _mm_prefetch(next, _MM_HINT_T0);
      _mm_prefetch(next + 62, _MM_HINT_T0);
    }
    const __m512i second = _mm512_set1_epi16(32);
    if constexpr (SJ == 1) {
      const __m512i idx = _mm512_mask_add_epi16(p.perm, p.w[kJ1], p.perm, second);
      __m512i W[NK][NL][2];
      DRRLAB_TGFAST_UNROLL
      for (int a = 0; a < NK; ++a) DRRLAB_TGFAST_UNROLL
      for (int b = 0; b < NL; ++b) DRRLAB_TGFAST_UNROLL
      for (int r = 0; r < 2; ++r) W[a][b][r] = _mm512_permutex2var_epi16(R[a][b][r], idx, R[a][b][r + 1]);
      const WindowAt<Words> at{&W[0][0][0], NL, 2};
      DRRLAB_TGFAST_UNROLL
      for (int dk = 0; dk < 2; ++dk) DRRLAB_TGFAST_UNROLL
      for (int dl = 0; dl < 2; ++dl) DRRLAB_TGFAST_UNROLL
      for (int r = 0; r < 2; ++r) w[dk + 2 * dl][r] = select_window<0, SL, SK, Words>(p, at, dk, dl, r);
    } else if constexpr (SJ == 0 && SK == 1) {
      const __m512i idx = _mm512_mask_add_epi16(p.perm, p.w[kK1], p.perm, second);
      DRRLAB_TGFAST_UNROLL
      for (int dk = 0; dk < 2; ++dk) DRRLAB_TGFAST_UNROLL
      for (int dl = 0; dl < 2; ++dl) DRRLAB_TGFAST_UNROLL
      for (int r = 0; r < 2; ++r) {
        __m512i x = _mm512_permutex2var_epi16(R[dk][dl][r], idx, R[dk + 1][dl][r]);
        if constexpr (SL)
          x = Words::blend(x, p.w[kL1],
                           _mm512_permutex2var_epi16(R[dk][dl + 1][r], idx, R[dk + 1][dl + 1][r]));
        w[dk + 2 * dl][r] = x;
      }
    } else {
      __m512i W[NK][NL][NR];
      DRRLAB_TGFAST_UNROLL
      for (int a = 0; a < NK; ++a) DRRLAB_TGFAST_UNROLL
      for (int b = 0; b < NL; ++b) DRRLAB_TGFAST_UNROLL
      for (int r = 0; r < NR; ++r) W[a][b][r] = _mm512_permutexvar_epi16(p.perm, R[a][b][r]);
      const WindowAt<Words> at{&W[0][0][0], NL, NR};
      DRRLAB_TGFAST_UNROLL
      for (int dk = 0; dk < 2; ++dk) DRRLAB_TGFAST_UNROLL
      for (int dl = 0; dl < 2; ++dl) DRRLAB_TGFAST_UNROLL
      for (int r = 0; r < 2; ++r) w[dk + 2 * dl][r] = select_window<SJ, SL, SK, Words>(p, at, dk, dl, r);
    }
  }
};

// float32 tables: the values of a planned block, v[b][r][0] = (i, j + r) and v[b][r][1] = (i + 1, j + r)
// of image b = dk + 2 dl for each lane.
struct Fetch32 {
  template <int SJ, int SL, int SK>
  DRRLAB_TGFAST_INLINE static void run(const Table& tb, const BlockPlan& p, __m512 (*v)[2][2]) {
    constexpr int NK = 2 + SK, NL = 2 + SL, NR = 2 + SJ;
    const __m512i rel1 = _mm512_add_epi32(p.rel, _mm512_set1_epi32(1));
    __m512 W[2][NK][NL][NR];
    DRRLAB_TGFAST_UNROLL
    for (int a = 0; a < NK; ++a) DRRLAB_TGFAST_UNROLL
    for (int b = 0; b < NL; ++b) {
      DRRLAB_TGFAST_UNROLL
      for (int r = 0; r < NR; ++r) {
        const float* at = tb.v32 + p.at(a, b, r);
        const __m512 x0 = _mm512_loadu_ps(at), x1 = _mm512_loadu_ps(at + 16);
        W[0][a][b][r] = _mm512_permutex2var_ps(x0, p.rel, x1);
        W[1][a][b][r] = _mm512_permutex2var_ps(x0, rel1, x1);
      }
      const char* next = prefetch_address(tb.v32, p.at(a, b, NR));
      _mm_prefetch(next, _MM_HINT_T0);
      _mm_prefetch(next + 64, _MM_HINT_T0);
      _mm_prefetch(next + 124, _MM_HINT_T0);
    }
    DRRLAB_TGFAST_UNROLL
    for (int h = 0; h < 2; ++h) {
      const WindowAt<Floats> at{&W[h][0][0][0], NL, NR};
      DRRLAB_TGFAST_UNROLL
      for (int dk = 0; dk < 2; ++dk) DRRLAB_TGFAST_UNROLL
      for (int dl = 0; dl < 2; ++dl) DRRLAB_TGFAST_UNROLL
      for (int r = 0; r < 2; ++r) v[dk + 2 * dl][r][h] = select_window<SJ, SL, SK, Floats>(p, at, dk, dl, r);
    }
  }
};

// F::run<SJ, SL, SK>(tb, p, out) for the plan's shape.
template <class F, class Out>
DRRLAB_TGFAST_INLINE void fetch_block(const Table& tb, const BlockPlan& p, Out out) {
  switch (p.shape) {
    case 0:
      return F::template run<0, 0, 0>(tb, p, out);
    case 1:
      return F::template run<1, 0, 0>(tb, p, out);
    case 2:
      return F::template run<2, 0, 0>(tb, p, out);
    case 3:
      return F::template run<0, 1, 0>(tb, p, out);
    case 4:
      return F::template run<1, 1, 0>(tb, p, out);
    case 5:
      return F::template run<2, 1, 0>(tb, p, out);
    case 6:
      return F::template run<0, 0, 1>(tb, p, out);
    case 7:
      return F::template run<1, 0, 1>(tb, p, out);
    case 8:
      return F::template run<2, 0, 1>(tb, p, out);
    case 9:
      return F::template run<0, 1, 1>(tb, p, out);
    case 10:
      return F::template run<1, 1, 1>(tb, p, out);
    case 11:
      return F::template run<2, 1, 1>(tb, p, out);
    case 12:
      return F::template run<0, 0, 2>(tb, p, out);
    case 13:
      return F::template run<1, 0, 2>(tb, p, out);
    case 14:
      return F::template run<2, 0, 2>(tb, p, out);
    case 15:
      return F::template run<0, 1, 2>(tb, p, out);
    case 16:
      return F::template run<1, 1, 2>(tb, p, out);
    default:
      return F::template run<2, 1, 2>(tb, p, out);
  }
}

DRRLAB_TGFAST_INLINE __m512 lerp(__m512 f, __m512 a, __m512 b) {
  return _mm512_fmadd_ps(f, _mm512_sub_ps(b, a), a);
}

// 16-bit tables: g[b] = the bilinear interpolation over C0 (eq. 3.11-3.12) of image b's words w[b].
DRRLAB_TGFAST_INLINE void c0_lerp16(const Table& tb, const __m512i (*w)[2], __m512 A, __m512 B, __m512* g) {
  DRRLAB_TGFAST_UNROLL
  for (int b = 0; b < 4; ++b) {
    __m512 v00, v10, v01, v11;
    decode16(tb, w[b][0], &v00, &v10);
    decode16(tb, w[b][1], &v01, &v11);
    g[b] = lerp(B, lerp(A, v00, v10), lerp(A, v01, v11));
  }
}

DRRLAB_TGFAST_INLINE void store_row(double* dst, int c, __mmask16 lanes, __m512 v) {
  _mm512_mask_storeu_pd(dst + c, static_cast<__mmask8>(lanes & 0xFF),
                        _mm512_cvtps_pd(_mm512_castps512_ps256(v)));
  _mm512_mask_storeu_pd(dst + c + 8, static_cast<__mmask8>(lanes >> 8),
                        _mm512_cvtps_pd(_mm256_castpd_ps(_mm512_extractf64x4_pd(_mm512_castps_pd(v), 1))));
}

// Lanes with no lookup: U = 0, valid = 1 where `valid` (misses), else 0 (the caller rewrites lanes it
// was handed back).
DRRLAB_TGFAST_INLINE void store_empty(double* U_row, double* valid_row, int c, __mmask16 lanes,
                                      __mmask16 valid) {
  const __m512d zero = _mm512_setzero_pd(), one = _mm512_set1_pd(1.0);
  if (U_row) {
    _mm512_mask_storeu_pd(U_row + c, static_cast<__mmask8>(lanes & 0xFF), zero);
    _mm512_mask_storeu_pd(U_row + c + 8, static_cast<__mmask8>(lanes >> 8), zero);
  }
  const __mmask16 v = lanes & valid;
  _mm512_mask_storeu_pd(valid_row + c, static_cast<__mmask8>(lanes & 0xFF),
                        _mm512_maskz_mov_pd(static_cast<__mmask8>(v & 0xFF), one));
  _mm512_mask_storeu_pd(valid_row + c + 8, static_cast<__mmask8>(lanes >> 8),
                        _mm512_maskz_mov_pd(static_cast<__mmask8>(v >> 8), one));
}

constexpr int kMaxBlocks = 16;

// Passes 2 and 3 of a chunk of nb blocks from column c_chunk (render_row). A function of its own: the
// fetch then has the whole register file (inlined into the row loop, whose pass-1 constants stay live,
// it spilled its windows to the stack).
__attribute__((noinline)) DRRLAB_TGFAST_TARGET void finish_blocks(const Table& tb, const Front* fb, int nb,
                                                                  double* U_row, double* valid_row,
                                                                  PathCounts* counts) {
  const bool is16 = tb.type != 0;
  const __m512 zero = _mm512_setzero_ps(), one = _mm512_set1_ps(1.0f);
  const int32_t *colA = tb.colA, *colN = tb.colN, *colM = tb.colM, *colP = tb.colP, *rowA = tb.rowA,
                *rowN = tb.rowN, *rowM = tb.rowM, *rowP = tb.rowP;
  alignas(64) BlockPlan plan[kMaxBlocks];
  bool planned[kMaxBlocks];
  // Pass 2.
  for (int q = 0; q < nb; ++q) {
    planned[q] = plan_block(tb, fb[q], is16, &plan[q]);
  }
  // Pass 3.
  for (int q = 0; q < nb; ++q) {
    const Front& F = fb[q];
    const int c = F.c;
    const __m512 A = F.A, B = F.B, C = F.C, D = F.D;
    const __mmask16 m = F.m, lanes = F.lanes;
    __m512 U = zero;
    __mmask16 ok = 0;
    __m512 g[4];
    __m512i w[4][2];
    if (planned[q]) {
      ++counts->block;
      ok = m;
      if (is16) {
        fetch_block<Fetch16>(tb, plan[q], w);
        c0_lerp16(tb, w, A, B, g);
      } else {
        __m512 v[4][2][2];
        fetch_block<Fetch32>(tb, plan[q], v);
        for (int b = 0; b < 4; ++b)
          g[b] = lerp(B, lerp(A, v[b][0][0], v[b][0][1]), lerp(A, v[b][1][0], v[b][1][1]));
      }
      U = _mm512_maskz_mov_ps(ok, lerp(D, lerp(C, g[0], g[1]), lerp(C, g[2], g[3])));
    } else if (m) {
      ++counts->general;
      const __m512i i = _mm512_load_si512(F.i), j = _mm512_load_si512(F.j), k = _mm512_load_si512(F.k),
                    l = _mm512_load_si512(F.l);
      const __m512i iw2 = is16 ? word_pairs(i) : _mm512_setzero_si512();
      // General case: per-lane index data and validity, then groups of lanes (16-bit) or gathers.
      const PairLookup pk = pair_lookup(k, m), pl = pair_lookup(l, m);
      __m512i cA[2], cN[2], cM[2], cP[2], rA[2], rN[2], rM[2], rP[2];
      lookup(pk, colA, &cA[0], &cA[1]);
      lookup(pk, colN, &cN[0], &cN[1]);
      lookup(pk, colM, &cM[0], &cM[1]);
      lookup(pk, colP, &cP[0], &cP[1]);
      lookup(pl, rowA, &rA[0], &rA[1]);
      lookup(pl, rowN, &rN[0], &rN[1]);
      lookup(pl, rowM, &rM[0], &rM[1]);
      lookup(pl, rowP, &rP[0], &rP[1]);
      // Columns i, i + 1 store offsets k and k + 1 and rows j, j + 1 store l and l + 1:
      // 0 <= i - colA <= colN - 2, i.e. (unsigned) (i - colA) < colM = max(colN - 1, 0); alike j.
      const __m512i di0 = _mm512_sub_epi32(i, cA[0]), di1 = _mm512_sub_epi32(i, cA[1]);
      const __m512i dj0 = _mm512_sub_epi32(j, rA[0]), dj1 = _mm512_sub_epi32(j, rA[1]);
      ok = m & (_mm512_cmplt_epu32_mask(di0, cM[0]) & _mm512_cmplt_epu32_mask(di1, cM[1])) &
           (_mm512_cmplt_epu32_mask(dj0, rM[0]) & _mm512_cmplt_epu32_mask(dj1, rM[1]));
      if (ok) {
        // index (i, j, k + dk, l + dl) = rb + i, rb = rowP + rowN colP - colA + colN (j - rowA)
        __m512i rb[4];
        for (int b = 0; b < 4; ++b) {
          const int dk = b & 1, dl = b >> 1;
          rb[b] = _mm512_add_epi32(_mm512_add_epi32(rP[dl], _mm512_mullo_epi32(rN[dl], cP[dk])),
                                   _mm512_sub_epi32(_mm512_mullo_epi32(cN[dk], dl ? dj1 : dj0), cA[dk]));
        }
        if (is16) {
          load_cells16(tb, ok, rb, cN, i, k, l, j, iw2, w);
          c0_lerp16(tb, w, A, B, g);
        } else {
          const __m512i one_i = _mm512_set1_epi32(1);
          for (int b = 0; b < 4; ++b) {
            const __m512i idx = _mm512_add_epi32(rb[b], i),
                          idx1 = _mm512_add_epi32(idx, cN[b & 1]);  // rows j, j + 1
            const __m512 v00 = _mm512_mask_i32gather_ps(zero, ok, idx, tb.v32, 4);
            const __m512 v10 = _mm512_mask_i32gather_ps(zero, ok, _mm512_add_epi32(idx, one_i), tb.v32, 4);
            const __m512 v01 = _mm512_mask_i32gather_ps(zero, ok, idx1, tb.v32, 4);
            const __m512 v11 = _mm512_mask_i32gather_ps(zero, ok, _mm512_add_epi32(idx1, one_i), tb.v32, 4);
            g[b] = lerp(B, lerp(A, v00, v10), lerp(A, v01, v11));
          }
        }
        U = _mm512_maskz_mov_ps(ok, lerp(D, lerp(C, g[0], g[1]), lerp(C, g[2], g[3])));
      }
    }
    if (U_row) store_row(U_row, c, lanes, U);
    store_row(valid_row, c, lanes, _mm512_maskz_mov_ps(ok | F.miss_ok, one));
  }
}

}  // namespace

DRRLAB_TGFAST_TARGET int render_row(const Table& tb, const Frame& fr, int row, int c_begin, int c_end,
                                    double* U_row, double* valid_row, int* fallback, PathCounts* counts) {
  // Everything the loop reads, in locals (the compiler cannot keep fields of tb and fr in registers
  // across the stores to the rows and to `fallback`).
  __m512 vDu[3], vDr[3], vXu[3], vXr[3], vlo[3], vhi[3];
  bool face_plane = false;  // the source lies on a face plane of the box (0 / 0 possible)
  for (int a = 0; a < 3; ++a) {
    vDu[a] = _mm512_set1_ps(fr.Du[a]);
    vDr[a] = _mm512_set1_ps(static_cast<float>(fr.D0[a] + row * fr.Dv[a]));
    vXu[a] = _mm512_set1_ps(fr.Xu[a]);
    vXr[a] = _mm512_set1_ps(static_cast<float>(fr.X0[a] + row * fr.Xv[a]));
    vlo[a] = _mm512_set1_ps(fr.box_lo[a]);
    vhi[a] = _mm512_set1_ps(fr.box_hi[a]);
    face_plane = face_plane || fr.box_lo[a] == 0.0f || fr.box_hi[a] == 0.0f;
  }
  const __m512 Ks = _mm512_set1_ps(fr.Ks), Ka = _mm512_set1_ps(fr.Ka), Cs = _mm512_set1_ps(fr.Cs),
               Ct = _mm512_set1_ps(fr.Ct), Ck = _mm512_set1_ps(fr.Ck), Cl = _mm512_set1_ps(fr.Cl);
  const __m512 ns1 = _mm512_set1_ps(static_cast<float>(tb.ns - 1)),
               nt1 = _mm512_set1_ps(static_cast<float>(tb.nt - 1)),
               nK1 = _mm512_set1_ps(static_cast<float>(tb.nK - 1)),
               nL1 = _mm512_set1_ps(static_cast<float>(tb.nL - 1));
  const __m512 iota = _mm512_setr_ps(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
  const __m512 zero = _mm512_setzero_ps(), two = _mm512_set1_ps(2.0f);
  // Margin of the support-box decisions, in t (the segment source -> pixel is t in [0, 1]): 2e-5 (0.03 mm
  // of a 1.5 m segment) against float32 errors of t of a few 1e-7.
  const float e = kMarginT;
  const __m512 ve = _mm512_set1_ps(e), vme = _mm512_set1_ps(-e), v1pe = _mm512_set1_ps(1 + e),
               v1me = _mm512_set1_ps(1 - e);
  // |dz| >= parallel_limit |d| of the float64 path, decided with a 1 % margin on dz^2 / |d|^2.
  const float lim2 = static_cast<float>(fr.parallel_limit * fr.parallel_limit);
  const __m512 par_hi = _mm512_set1_ps(1.01f * lim2), par_lo = _mm512_set1_ps(0.99f * lim2);
  const __m512 fmax = _mm512_set1_ps(std::numeric_limits<float>::max());
  int nfb = 0;
  // The columns of this row inside the outer silhouette (every column when there is none), widened by
  // one, and inside the inner one, narrowed by one (none when there is none).
  double hit_lo = -std::numeric_limits<double>::infinity(), hit_hi = std::numeric_limits<double>::infinity();
  double thr_lo = 1, thr_hi = 0;
  if (fr.outer.n) {
    row_span(fr.outer, row, &hit_lo, &hit_hi);
    hit_lo -= 1, hit_hi += 1;
  }
  if (fr.inner.n) {
    row_span(fr.inner, row, &thr_lo, &thr_hi);
    thr_lo += 1, thr_hi -= 1;
  }
  // Three passes over the row's blocks of 16 pixels (at most kMaxBlocks at a time), so that the out-of-order
  // core overlaps blocks instead of waiting on each one's long chain (crossings -> lookup plan -> loads ->
  // interpolation): 1. crossings, grid coordinates and the lanes to look up (blocks with none are written
  // here); 2. (finish_blocks) the plans of the others; 3. their loads and interpolation, by the block path
  // or the general path.
  alignas(64) Front fb[kMaxBlocks];
  for (int c_chunk = c_begin; c_chunk < c_end; c_chunk += 16 * kMaxBlocks) {
    const int c_chunk_end = std::min(c_end, c_chunk + 16 * kMaxBlocks);
    const int nb = (c_chunk_end - c_chunk + 15) / 16;
    int nlook = 0;  // blocks with lanes to look up, in fb
    // Pass 1.
    for (int q = 0; q < nb; ++q) {
      const int c = c_chunk + 16 * q;
      const int n = std::min(16, c_chunk_end - c);
      const __mmask16 lanes = n == 16 ? __mmask16(0xFFFF) : __mmask16((1u << n) - 1);
      if (c + n - 1 < hit_lo || c > hit_hi) {  // outside the silhouette: every line misses the box
        store_empty(U_row, valid_row, c, lanes, lanes);
        continue;
      }
      const __m512 cf = _mm512_add_ps(_mm512_set1_ps(static_cast<float>(c)), iota);
      const __m512 dx = _mm512_fmadd_ps(cf, vDu[0], vDr[0]);
      const __m512 dy = _mm512_fmadd_ps(cf, vDu[1], vDr[1]);
      const __m512 dz = _mm512_fmadd_ps(cf, vDu[2], vDr[2]);
      const __m512 dz2 = _mm512_mul_ps(dz, dz);
      const __m512 n2 = _mm512_fmadd_ps(dx, dx, _mm512_fmadd_ps(dy, dy, dz2));
      __mmask16 amb = _mm512_cmp_ps_mask(n2, fmax, _CMP_NLE_UQ);  // inf, NaN
      __mmask16 miss = 0, thr = lanes, part = 0;
      if (!(c >= thr_lo && c + n - 1 <= thr_hi)) {  // not inside the inner silhouette: the support-box test
        // t_in, t_out of x(t) = xs + t (x3 - xs).
        __m512 tmin[3], tmax[3];
        for (int a = 0; a < 3; ++a) {
          const __m512 X = _mm512_fmadd_ps(cf, vXu[a], vXr[a]);
          // 1 / X: rcp14 and one Newton step (relative error ~ 2^-23: well inside the margin e)
          // (X = 0 or tiny: r is +-inf and stays so; the step would make 0 * inf = NaN.)
          const __m512 r = _mm512_rcp14_ps(X);
          const __m512 inv = _mm512_mask_mov_ps(_mm512_mul_ps(r, _mm512_fnmadd_ps(X, r, two)),
                                                _mm512_fpclass_ps_mask(r, 0x18), r);
          const __m512 ta = _mm512_mul_ps(vlo[a], inv), tb2 = _mm512_mul_ps(vhi[a], inv);
          tmin[a] = _mm512_min_ps(ta, tb2);
          tmax[a] = _mm512_max_ps(ta, tb2);
          if (face_plane) amb |= _mm512_cmp_ps_mask(X, zero, _CMP_EQ_OQ);
        }
        const __m512 t_in = _mm512_max_ps(_mm512_max_ps(tmin[0], tmin[1]), tmin[2]);
        const __m512 t_out = _mm512_min_ps(_mm512_min_ps(tmax[0], tmax[1]), tmax[2]);
        miss = _mm512_cmp_ps_mask(t_out, _mm512_sub_ps(t_in, ve), _CMP_LT_OQ) |
               _mm512_cmp_ps_mask(t_out, vme, _CMP_LT_OQ) | _mm512_cmp_ps_mask(t_in, v1pe, _CMP_GT_OQ);
        const __mmask16 chord = _mm512_cmp_ps_mask(t_out, _mm512_add_ps(t_in, ve), _CMP_GT_OQ);
        const __mmask16 in_lo = _mm512_cmp_ps_mask(t_in, ve, _CMP_GT_OQ),
                        out_hi = _mm512_cmp_ps_mask(t_out, v1me, _CMP_LT_OQ);
        thr = chord & in_lo & out_hi;
        part = chord & _mm512_cmp_ps_mask(t_out, ve, _CMP_GT_OQ) &
               _mm512_cmp_ps_mask(t_in, v1me, _CMP_LT_OQ) &
               (_mm512_cmp_ps_mask(t_in, vme, _CMP_LT_OQ) | _mm512_cmp_ps_mask(t_out, v1pe, _CMP_GT_OQ));
      }
      const __mmask16 par_ok = _mm512_cmp_ps_mask(dz2, _mm512_mul_ps(par_hi, n2), _CMP_GE_OQ);
      const __mmask16 par_bad = _mm512_cmp_ps_mask(dz2, _mm512_mul_ps(par_lo, n2), _CMP_LE_OQ);
      amb = (amb | ~(miss | thr | part) | (thr & ~(par_ok | par_bad))) & lanes;
      const __mmask16 miss_ok = miss & lanes & ~amb;

      for (unsigned bits = amb; bits; bits &= bits - 1) fallback[nfb++] = c + __builtin_ctz(bits);
      const __mmask16 look = thr & par_ok & lanes & ~amb;
      if (!look) {  // every lane misses the volume, or is handed back
        store_empty(U_row, valid_row, c, lanes, miss_ok);
        continue;
      }
      // Crossings and grid coordinates (every lane; only those of m are used).
      const __m512 r0 = _mm512_rcp14_ps(dz);  // 1 / dz: rcp14 and one Newton step (relative error ~ 2^-23)
      const __m512 inv_dz = _mm512_mul_ps(r0, _mm512_fnmadd_ps(dz, r0, two));
      const __m512 rx = _mm512_mul_ps(dx, inv_dz), ry = _mm512_mul_ps(dy, inv_dz);
      const __m512 fs = _mm512_fmadd_ps(Ks, rx, Cs), ft = _mm512_fmadd_ps(Ks, ry, Ct);
      const __m512 fk = _mm512_fmadd_ps(Ka, rx, Ck), fl = _mm512_fmadd_ps(Ka, ry, Cl);
      // 0 <= f < count - 1 for the four (ordered compares: NaN fails), as a tree.
      const __mmask16 g_s =
          _mm512_cmp_ps_mask(fs, zero, _CMP_GE_OQ) & _mm512_cmp_ps_mask(fs, ns1, _CMP_LT_OQ);
      const __mmask16 g_t =
          _mm512_cmp_ps_mask(ft, zero, _CMP_GE_OQ) & _mm512_cmp_ps_mask(ft, nt1, _CMP_LT_OQ);
      const __mmask16 g_k =
          _mm512_cmp_ps_mask(fk, zero, _CMP_GE_OQ) & _mm512_cmp_ps_mask(fk, nK1, _CMP_LT_OQ);
      const __mmask16 g_l =
          _mm512_cmp_ps_mask(fl, zero, _CMP_GE_OQ) & _mm512_cmp_ps_mask(fl, nL1, _CMP_LT_OQ);
      const __mmask16 m = look & (g_s & g_t) & (g_k & g_l);  // lanes to look up
      if (!m) {
        store_empty(U_row, valid_row, c, lanes, miss_ok);
        continue;
      }
      Front& F = fb[nlook++];  // passes 2 and 3
      F.c = c, F.lanes = lanes, F.m = m, F.miss_ok = miss_ok;
      const __m512i i = _mm512_cvttps_epi32(fs), j = _mm512_cvttps_epi32(ft);
      const __m512i k = _mm512_cvttps_epi32(fk), l = _mm512_cvttps_epi32(fl);
      _mm512_store_si512(F.i, i), _mm512_store_si512(F.j, j), _mm512_store_si512(F.k, k),
          _mm512_store_si512(F.l, l);
      F.A = _mm512_sub_ps(fs, _mm512_cvtepi32_ps(i)), F.B = _mm512_sub_ps(ft, _mm512_cvtepi32_ps(j));
      F.C = _mm512_sub_ps(fk, _mm512_cvtepi32_ps(k)), F.D = _mm512_sub_ps(fl, _mm512_cvtepi32_ps(l));
    }
    if (nlook) finish_blocks(tb, fb, nlook, U_row, valid_row, counts);
  }
  return nfb;
}

#pragma GCC diagnostic pop

#else

bool available() { return false; }
int render_row(const Table&, const Frame&, int, int, int, double*, double*, int*, PathCounts*) { return 0; }

#endif

}  // namespace drrlab::tgfast
