#include "reference/exact_caster.h"

#include <algorithm>
#include <cmath>
#include <limits>

#include "core/error.h"
#include "core/numerics.h"

#if defined(__x86_64__) && defined(__GNUC__)
#define DRRLAB_EXACT_AVX512 1
#include <immintrin.h>
#else
#define DRRLAB_EXACT_AVX512 0
#endif

namespace drrlab {

#if DRRLAB_EXACT_AVX512
namespace {
bool cpu_has_avx512();
}
#endif

ExactCaster::ExactCaster(const Volume& mu) : mu_(mu) {
  DRRLAB_CHECK(mu.voxel_count() > 0 && static_cast<int64_t>(mu.data.size()) == mu.voxel_count(),
               "volume data does not match its dims");
  T_grid_ct_ = Eigen::Translation3d(0.5, 0.5, 0.5) * mu.T_ijk_ct();
  set_simd(true);
}

void ExactCaster::set_simd(bool enable) {
#if DRRLAB_EXACT_AVX512
  // The packet path indexes voxels with int32.
  simd_ = enable && mu_.voxel_count() <= std::numeric_limits<int32_t>::max() && cpu_has_avx512();
#else
  (void)enable;
  simd_ = false;
#endif
}

Eigen::Affine3d ExactCaster::T_grid_w(const Pose& pose) const { return T_grid_ct_ * pose.T_ct_w(); }

RayIntegral ExactCaster::integrate(const Eigen::Affine3d& T_grid_w, const Eigen::Vector3d& a_w,
                                   const Eigen::Vector3d& b_w) const {
  return integrate_grid(T_grid_w * a_w, T_grid_w * b_w, (b_w - a_w).norm());
}

namespace {

constexpr double kInf = std::numeric_limits<double>::infinity();

// a + b = s + *err exactly (Knuth's two-sum).
inline double two_sum(double a, double b, double* err) {
  const double s = a + b, bb = s - a;
  *err = (a - (s - bb)) + (b - bb);
  return s;
}

// Per-ray traversal state, indexed by axis. The k-th crossing along an axis (k = 0, 1,
// ...) is at t = first + k * dt with first = (plane_0 - o) / d and dt = 1 / |d|: each
// crossing is computed from its index (two roundings, ~2e-16), never accumulated.
struct Walk {
  int64_t lin;       // linear index of the current voxel
  int64_t dl[3];     // linear index step along each axis
  int64_t count[3];  // crossings along each axis before t1
  double first[3];   // parameter of the first crossing along each axis
  double dt[3];      // parameter step between crossings along each axis
};

inline double crossing(const Walk& w, int a, int64_t k) {
  return w.first[a] + static_cast<double>(k) * w.dt[a];
}

// The Amanatides-Woo loop, organised around the major axis A (largest |d| in grid
// units): the ray crosses the planes of A most often, so the loop runs over A's
// crossings and handles the (rarer) crossings of B and C between two of them in an
// inner loop that is usually skipped. The template makes every axis index a constant,
// so the state lives in registers. Crossings along one axis increase monotonically and
// start at >= t0, so every segment length is >= 0 without clamping. Ties: B and C
// crossings strictly before A's come first, B before C; a tied crossing then gives a
// zero-length segment, so the order never changes the integral.
template <int A, int B, int C>
double traverse(const float* data, const Walk& w, double t, double t1) {
  int64_t lin = w.lin;
  const int64_t na = w.count[A], nb = w.count[B], nc = w.count[C];
  int64_t kb = 0, kc = 0;
  double tb = nb ? std::max(t, w.first[B]) : kInf;
  double tc = nc ? std::max(t, w.first[C]) : kInf;
  const double fa = w.first[A], fb = w.first[B], fc = w.first[C];
  const double da = w.dt[A], db = w.dt[B], dc = w.dt[C];
  const int64_t la = w.dl[A], lb = w.dl[B], lc = w.dl[C];
  double sum = 0.0;
  // Steps through the B and C crossings that come before t_limit.
  auto minor_until = [&](double t_limit) {
    while (std::min(tb, tc) < t_limit) {
      const double mu = static_cast<double>(data[lin]);
      if (tb <= tc) {
        sum += mu * (tb - t);
        t = tb;
        lin += lb;
        tb = ++kb < nb ? fb + static_cast<double>(kb) * db : kInf;
      } else {
        sum += mu * (tc - t);
        t = tc;
        lin += lc;
        tc = ++kc < nc ? fc + static_cast<double>(kc) * dc : kInf;
      }
    }
  };
  // Only the first A crossing can round to before t (the entry point); later ones are a
  // whole 1/|d| further on, so the loop needs no clamp and t carries no dependency.
  // Two accumulators (even and odd A slabs) halve the addition latency chain.
  if (na > 0) {
    const double ta = std::max(t, fa);
    if (std::min(tb, tc) < ta) minor_until(ta);
    sum += static_cast<double>(data[lin]) * (ta - t);
    t = ta;
    lin += la;
  }
  double sum_odd = 0.0;
  double k = 1.0;  // exact integer index of the next A crossing
  int64_t left = na - 1;
  for (; left >= 2; left -= 2) {
    const double ta = fa + k * da;
    if (std::min(tb, tc) < ta) minor_until(ta);
    sum_odd += static_cast<double>(data[lin]) * (ta - t);
    t = ta;
    lin += la;
    const double tb2 = fa + (k + 1.0) * da;
    if (std::min(tb, tc) < tb2) minor_until(tb2);
    sum += static_cast<double>(data[lin]) * (tb2 - t);
    t = tb2;
    lin += la;
    k += 2.0;
  }
  if (left == 1) {
    const double ta = fa + k * da;
    if (std::min(tb, tc) < ta) minor_until(ta);
    sum_odd += static_cast<double>(data[lin]) * (ta - t);
    t = ta;
    lin += la;
  }
  sum += sum_odd;
  minor_until(kInf);
  return sum + static_cast<double>(data[lin]) * std::max(0.0, t1 - t);
}

// One ray ready to traverse: its walk, its exit parameter T (measured from the entry point)
// and its major axis (0, 1 or 2: the axis order is (0, 1, 2), (1, 0, 2) or (2, 0, 1)).
struct RaySetup {
  Walk w;
  double T = 0.0;
  int major = 0;
};

// Clips the segment a_g -> b_g (grid frame) to the volume box and prepares its traversal;
// false for a miss (or a non-finite ray).
bool setup_ray(const int64_t n[3], const Eigen::Vector3d& a_g, const Eigen::Vector3d& b_g, double length_w_mm,
               RaySetup* ray) {
  const double o[3] = {a_g.x(), a_g.y(), a_g.z()};
  const double d[3] = {b_g.x() - a_g.x(), b_g.y() - a_g.y(), b_g.z() - a_g.z()};
  if (!(std::isfinite(o[0]) && std::isfinite(o[1]) && std::isfinite(o[2]) && std::isfinite(d[0]) &&
        std::isfinite(d[1]) && std::isfinite(d[2]) && std::isfinite(length_w_mm)))
    return false;

  // Clip t in [0, 1] to the box [0, n)^3 (slab method), remembering the entry face.
  double t0 = 0.0, t1 = 1.0;
  int entry_axis = -1;
  double inv_d[3];
  for (int a = 0; a < 3; ++a) {
    const double na = static_cast<double>(n[a]);
    if (d[a] == 0.0) {
      if (!(o[a] >= 0.0 && o[a] < na)) return false;  // parallel and outside (or in the upper face)
      inv_d[a] = 0.0;
    } else {
      inv_d[a] = 1.0 / d[a];
      double ta = (0.0 - o[a]) * inv_d[a], tb = (na - o[a]) * inv_d[a];
      if (ta > tb) std::swap(ta, tb);
      if (ta > t0) t0 = ta, entry_axis = a;
      t1 = std::min(t1, tb);
    }
  }
  if (!(t0 < t1)) return false;

  // Re-origin at the entry point, so that every parameter below is measured from where
  // the ray enters: a crossing's rounding error is then relative to the path inside the
  // volume, not to the (possibly metres long) distance from the source. The entry
  // coordinate is exactly the entry face; the exit parameter is recomputed from the
  // faces in the new origin.
  // The entry point is computed in double-double (once per ray): o + t0 d in double would
  // carry the rounding of |o| (the source may be metres away), which shifts the
  // crossings of shallow axes along the ray by ulp(|o|) / |d_axis|. t0 = (P - o_E) / d_E
  // (P the entry face) and o + t0 d are formed with error-free sums and fused
  // multiply-adds; e is then o + t0 d rounded once (within ~ulp(e)).
  double e[3] = {o[0], o[1], o[2]};
  if (entry_axis >= 0) {
    const int E = entry_axis;
    const double P = d[E] > 0 ? 0.0 : static_cast<double>(n[E]);
    double nl;
    const double nh = two_sum(P, -o[E], &nl);
    const double th = nh / d[E];
    const double tl = (std::fma(-th, d[E], nh) + nl) / d[E];
    for (int a = 0; a < 3; ++a) {
      if (d[a] == 0.0) continue;
      const double ph = th * d[a];
      const double pl = std::fma(th, d[a], -ph) + tl * d[a];
      double sl;
      const double sh = two_sum(o[a], ph, &sl);
      e[a] = sh + (sl + pl);
    }
    e[E] = P;
  }
  double T = 1.0 - t0;  // the pixel end of the segment
  for (int a = 0; a < 3; ++a)
    if (d[a] != 0.0) T = std::min(T, ((d[a] > 0 ? static_cast<double>(n[a]) : 0.0) - e[a]) * inv_d[a]);
  if (!(T > 0.0)) return false;

  // Entry voxel, first crossings and crossing counts per axis. The counts (planes k with
  // crossing(k) < T, computed with the loop's own formula) let the loop run without an
  // exit test or an index range test; they are clamped so that the indices can never
  // leave the grid (a count that rounding makes one short only moves a ~1e-16 sliver of
  // the last segment). The loop therefore runs at most nx + ny + nz times.
  Walk& w = ray->w;
  int64_t idx[3];
  for (int a = 0; a < 3; ++a) {
    const double na = static_cast<double>(n[a]);
    const int64_t stride = a == 0 ? 1 : (a == 1 ? n[0] : n[0] * n[1]);
    if (d[a] == 0.0) {
      idx[a] = floor_small(o[a]);  // half-open convention: coordinate k -> voxel k
      w.dl[a] = 0;
      w.count[a] = 0;
      w.first[a] = kInf;
      w.dt[a] = 0.0;
      continue;
    }
    const int64_t s = d[a] > 0 ? 1 : -1;
    // Entry coordinates of the other axes may round to either side of a face: clamp.
    const int64_t i = std::clamp<int64_t>(floor_small(std::clamp(e[a], -1.0, na + 1.0)), 0, n[a] - 1);
    idx[a] = i;
    w.dl[a] = s * stride;
    w.first[a] = (static_cast<double>(s > 0 ? i + 1 : i) - e[a]) * inv_d[a];
    w.dt[a] = std::abs(inv_d[a]);
    const int64_t last =
        std::clamp<int64_t>(floor_small(std::clamp(e[a] + T * d[a], -1.0, na + 1.0)), 0, n[a] - 1);
    const int64_t room = s > 0 ? n[a] - 1 - i : i;
    int64_t c = std::clamp<int64_t>(s > 0 ? last - i : i - last, 0, room);
    while (c > 0 && !(crossing(w, a, c - 1) < T)) --c;
    while (c < room && crossing(w, a, c) < T) ++c;
    w.count[a] = c;
  }
  w.lin = idx[0] + n[0] * (idx[1] + n[1] * idx[2]);
  const double ad[3] = {std::abs(d[0]), std::abs(d[1]), std::abs(d[2])};
  ray->major = ad[0] >= ad[1] && ad[0] >= ad[2] ? 0 : (ad[1] >= ad[2] ? 1 : 2);
  ray->T = T;
  return true;
}

// ---------------------------------------------------------------------------------
// The slab traversal (the canonical order of the sums; used whenever it applies).
//
// The ray is cut at the crossings of its major axis A into slabs [s0, s1): s = 0, then
// max(0, first_A + m dt_A) for m = 0 .. count_A - 1, then T. Because |d_B|, |d_C| <= |d_A|
// (grid units) each slab holds at most one B and one C crossing, so a slab is at most three
// segments, evaluated without a data-dependent branch: the B crossing x (or s1 when there
// is none), the C crossing y (or s1), ordered B first on ties, and the voxels before,
// between and after them. Crossings are still computed from their index (first + k dt).
// Two crossings of one minor axis in one slab happen only when rounding ties them to the
// slab's ends (|d_B| = |d_A|); the traversal then reports it (`bad`) and the ray is
// integrated by the general loop above. The three segment sums are accumulated apart and
// added as (sum0 + sum1) + sum2. The AVX-512 packet version below performs the same IEEE
// operations in the same order for eight rays at once (this file is compiled with
// -ffp-contract=off), so a pixel's value does not depend on which path computed it.
// ---------------------------------------------------------------------------------
template <int A, int B, int C>
double slab_traverse(const float* data, const Walk& w, double T, bool* bad) {
  const double na = static_cast<double>(w.count[A]), nb = static_cast<double>(w.count[B]),
               nc = static_cast<double>(w.count[C]);
  const double fa = w.first[A], fb = w.first[B], fc = w.first[C];
  const double da = w.dt[A], db = w.dt[B], dc = w.dt[C];
  const int64_t la = w.dl[A], lb = w.dl[B], lc = w.dl[C];
  int64_t lin = w.lin;
  double tb = nb > 0.0 ? std::max(0.0, fb) : kInf;
  double tc = nc > 0.0 ? std::max(0.0, fc) : kInf;
  double kb = 0.0, kc = 0.0, s0 = 0.0;
  double sum0 = 0.0, sum1 = 0.0, sum2 = 0.0;
  for (double m = 0.0; m <= na; m += 1.0) {
    const double s1 = m < na ? std::max(0.0, fa + m * da) : T;
    const bool hb = tb < s1, hc = tc < s1;
    const double x = hb ? tb : s1, y = hc ? tc : s1;
    const bool bf = x <= y;
    const double m1 = bf ? x : y, m2 = bf ? y : x;
    const int64_t dB = hb ? lb : 0, dC = hc ? lc : 0;
    const int64_t vmid = lin + (bf ? dB : dC), vend = lin + dB + dC;
    sum0 += static_cast<double>(data[lin]) * (m1 - s0);
    sum1 += static_cast<double>(data[vmid]) * (m2 - m1);
    sum2 += static_cast<double>(data[vend]) * (s1 - m2);
    if (m < na) lin = vend + la;
    if (hb) {
      kb += 1.0;
      tb = kb < nb ? fb + kb * db : kInf;
    }
    if (hc) {
      kc += 1.0;
      tc = kc < nc ? fc + kc * dc : kInf;
    }
    if (tb < s1 || tc < s1) {
      *bad = true;
      return 0.0;
    }
    s0 = s1;
  }
  return (sum0 + sum1) + sum2;
}

// The line integral (in grid parameter units) of a set-up ray: the slab traversal, or the
// general loop where the slab traversal does not apply.
double traverse_ray(const float* data, const RaySetup& r, bool* general) {
  bool bad = false;
  double sum;
  switch (r.major) {
    case 0:
      sum = slab_traverse<0, 1, 2>(data, r.w, r.T, &bad);
      break;
    case 1:
      sum = slab_traverse<1, 0, 2>(data, r.w, r.T, &bad);
      break;
    default:
      sum = slab_traverse<2, 0, 1>(data, r.w, r.T, &bad);
      break;
  }
  if (!bad) return sum;
  *general = true;
  switch (r.major) {
    case 0:
      return traverse<0, 1, 2>(data, r.w, 0.0, r.T);
    case 1:
      return traverse<1, 0, 2>(data, r.w, 0.0, r.T);
    default:
      return traverse<2, 0, 1>(data, r.w, 0.0, r.T);
  }
}

constexpr int kLanes = 8;

// Eight rays with one major axis, structure of arrays. Unused lanes have na = -1 (no slab).
struct Packet {
  alignas(64) double fa[kLanes], fb[kLanes], fc[kLanes], da[kLanes], db[kLanes], dc[kLanes];
  alignas(64) double T[kLanes], na[kLanes], nb[kLanes], nc[kLanes];
  alignas(32) int32_t lin[kLanes], la[kLanes], lb[kLanes], lc[kLanes];
};

#if DRRLAB_EXACT_AVX512
// GCC 12's avx512fintrin.h trips -W(maybe-)uninitialized in _mm512_setzero_pd / _mm512_cvtps_pd.
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wuninitialized"
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
// slab_traverse for the eight lanes of a packet; bad (bit per lane) as there.
__attribute__((target("avx512f,avx512vl,avx512dq"))) void slab_traverse_packet(const float* data,
                                                                               const Packet& p,
                                                                               double* sum_out,
                                                                               unsigned* bad_out) {
  const __m512d zero = _mm512_setzero_pd(), one = _mm512_set1_pd(1.0), inf = _mm512_set1_pd(kInf);
  const __m512d fa = _mm512_load_pd(p.fa), fb = _mm512_load_pd(p.fb), fc = _mm512_load_pd(p.fc);
  const __m512d da = _mm512_load_pd(p.da), db = _mm512_load_pd(p.db), dc = _mm512_load_pd(p.dc);
  const __m512d T = _mm512_load_pd(p.T), na = _mm512_load_pd(p.na), nb = _mm512_load_pd(p.nb),
                nc = _mm512_load_pd(p.nc);
  const __m256i la = _mm256_load_si256(reinterpret_cast<const __m256i*>(p.la));
  const __m256i lb = _mm256_load_si256(reinterpret_cast<const __m256i*>(p.lb));
  const __m256i lc = _mm256_load_si256(reinterpret_cast<const __m256i*>(p.lc));
  __m256i lin = _mm256_load_si256(reinterpret_cast<const __m256i*>(p.lin));
  __m512d tb = _mm512_mask_blend_pd(_mm512_cmp_pd_mask(nb, zero, _CMP_GT_OQ), inf, _mm512_max_pd(fb, zero));
  __m512d tc = _mm512_mask_blend_pd(_mm512_cmp_pd_mask(nc, zero, _CMP_GT_OQ), inf, _mm512_max_pd(fc, zero));
  __m512d kb = zero, kc = zero, s0 = zero, sum0 = zero, sum1 = zero, sum2 = zero;
  double na_max = -1.0;
  for (int l = 0; l < kLanes; ++l) na_max = std::max(na_max, p.na[l]);
  __mmask8 bad = 0;
  for (double m = 0.0; m <= na_max; m += 1.0) {
    const __m512d md = _mm512_set1_pd(m);
    const __mmask8 act = _mm512_cmp_pd_mask(md, na, _CMP_LE_OQ);
    const __mmask8 in_a = _mm512_cmp_pd_mask(md, na, _CMP_LT_OQ);
    const __m512d s1 =
        _mm512_mask_blend_pd(in_a, T, _mm512_max_pd(_mm512_add_pd(fa, _mm512_mul_pd(md, da)), zero));
    const __mmask8 hb = act & _mm512_cmp_pd_mask(tb, s1, _CMP_LT_OQ);
    const __mmask8 hc = act & _mm512_cmp_pd_mask(tc, s1, _CMP_LT_OQ);
    const __m512d x = _mm512_mask_blend_pd(hb, s1, tb), y = _mm512_mask_blend_pd(hc, s1, tc);
    const __mmask8 bf = _mm512_cmp_pd_mask(x, y, _CMP_LE_OQ);
    const __m512d m1 = _mm512_mask_blend_pd(bf, y, x), m2 = _mm512_mask_blend_pd(bf, x, y);
    const __m256i dB = _mm256_maskz_mov_epi32(hb, lb), dC = _mm256_maskz_mov_epi32(hc, lc);
    const __m256i vmid = _mm256_add_epi32(lin, _mm256_mask_blend_epi32(bf, dC, dB));
    const __m256i vend = _mm256_add_epi32(_mm256_add_epi32(lin, dB), dC);
    // vend = lin without a crossing and vmid = vend without two: load only what differs.
    alignas(32) int32_t i0[8], i2[8];
    _mm256_store_si256(reinterpret_cast<__m256i*>(i0), _mm256_maskz_mov_epi32(act, lin));
    _mm256_store_si256(reinterpret_cast<__m256i*>(i2), _mm256_maskz_mov_epi32(act, vend));
    const __m256 f0 = _mm256_setr_ps(data[i0[0]], data[i0[1]], data[i0[2]], data[i0[3]], data[i0[4]],
                                     data[i0[5]], data[i0[6]], data[i0[7]]);
    const __m256 f2 = _mm256_setr_ps(data[i2[0]], data[i2[1]], data[i2[2]], data[i2[3]], data[i2[4]],
                                     data[i2[5]], data[i2[6]], data[i2[7]]);
    __m256 f1 = f2;
    if (hb & hc) {
      alignas(32) int32_t i1[8];
      _mm256_store_si256(reinterpret_cast<__m256i*>(i1), _mm256_maskz_mov_epi32(act, vmid));
      f1 = _mm256_setr_ps(data[i1[0]], data[i1[1]], data[i1[2]], data[i1[3]], data[i1[4]], data[i1[5]],
                          data[i1[6]], data[i1[7]]);
    }
    const __m512d g0 = _mm512_cvtps_pd(f0), g1 = _mm512_cvtps_pd(f1), g2 = _mm512_cvtps_pd(f2);
    sum0 = _mm512_mask_add_pd(sum0, act, sum0, _mm512_mul_pd(g0, _mm512_sub_pd(m1, s0)));
    sum1 = _mm512_mask_add_pd(sum1, act, sum1, _mm512_mul_pd(g1, _mm512_sub_pd(m2, m1)));
    sum2 = _mm512_mask_add_pd(sum2, act, sum2, _mm512_mul_pd(g2, _mm512_sub_pd(s1, m2)));
    lin = _mm256_mask_add_epi32(lin, in_a, vend, la);
    kb = _mm512_mask_add_pd(kb, hb, kb, one);
    kc = _mm512_mask_add_pd(kc, hc, kc, one);
    const __m512d nb_next = _mm512_mask_blend_pd(_mm512_cmp_pd_mask(kb, nb, _CMP_LT_OQ), inf,
                                                 _mm512_add_pd(fb, _mm512_mul_pd(kb, db)));
    const __m512d nc_next = _mm512_mask_blend_pd(_mm512_cmp_pd_mask(kc, nc, _CMP_LT_OQ), inf,
                                                 _mm512_add_pd(fc, _mm512_mul_pd(kc, dc)));
    tb = _mm512_mask_blend_pd(hb, tb, nb_next);
    tc = _mm512_mask_blend_pd(hc, tc, nc_next);
    bad |= act & (_mm512_cmp_pd_mask(tb, s1, _CMP_LT_OQ) | _mm512_cmp_pd_mask(tc, s1, _CMP_LT_OQ));
    s0 = s1;
  }
  _mm512_storeu_pd(sum_out, _mm512_add_pd(_mm512_add_pd(sum0, sum1), sum2));
  *bad_out = bad;
}

#define DRRLAB_AVX512 __attribute__((target("avx512f,avx512vl,avx512dq"))) inline
// std::clamp(v, lo, hi) lane by lane: v < lo ? lo : (hi < v ? hi : v).
DRRLAB_AVX512 __m512d clamp8(__m512d v, __m512d lo, __m512d hi) {
  return _mm512_mask_blend_pd(_mm512_cmp_pd_mask(v, lo, _CMP_LT_OQ),
                              _mm512_mask_blend_pd(_mm512_cmp_pd_mask(hi, v, _CMP_LT_OQ), v, hi), lo);
}
// floor, with -0 made +0 (as an integer converted to double).
DRRLAB_AVX512 __m512d floor8(__m512d v) {
  return _mm512_add_pd(_mm512_roundscale_pd(v, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC),
                       _mm512_setzero_pd());
}

// setup_ray for eight rays from one source a_g (b = (bx, by, bz)[l], l < count), the same
// IEEE operations lane by lane. Returns the mask of lanes that hit the volume; for those,
// steps[l], T[l] and, when every hit lane has the same major axis (*major >= 0), the packet
// `p` in that axis order (missing lanes: no slab). *major = -1 when the hit lanes disagree
// (the caller then sets the rays up one by one). No floating-point exception is raised for
// lanes that are not used (non-finite inputs are classified, not computed with).
__attribute__((target("avx512f,avx512vl,avx512dq"))) unsigned setup_packet(
    const int64_t n[3], const Eigen::Vector3d& a_g, const double* bx, const double* by, const double* bz,
    const double* len, int count, Packet& p, int* major, double* steps, double* T_out) {
  *major = -1;
  if (!(std::isfinite(a_g.x()) && std::isfinite(a_g.y()) && std::isfinite(a_g.z()))) return 0;
  const __m512d zero = _mm512_setzero_pd(), one = _mm512_set1_pd(1.0), inf = _mm512_set1_pd(kInf);
  const __m512d minus_one = _mm512_set1_pd(-1.0), sign = _mm512_set1_pd(-0.0);
  const __mmask8 lanes = static_cast<__mmask8>((1u << count) - 1u);
  const double ov[3] = {a_g.x(), a_g.y(), a_g.z()};
  const double* bv[3] = {bx, by, bz};
  __m512d o[3], d[3];
  const __m512d L = _mm512_maskz_loadu_pd(lanes, len);
  __mmask8 ok = lanes & ~_mm512_fpclass_pd_mask(L, 0x99);  // 0x99: NaN or infinite
  for (int a = 0; a < 3; ++a) {
    o[a] = _mm512_set1_pd(ov[a]);
    const __m512d b = _mm512_maskz_loadu_pd(lanes, bv[a]);
    ok &= ~_mm512_fpclass_pd_mask(b, 0x99);
    d[a] = _mm512_maskz_sub_pd(ok, b, o[a]);
  }
  for (int a = 0; a < 3; ++a) ok &= ~_mm512_fpclass_pd_mask(d[a], 0x99);
  for (int a = 0; a < 3; ++a) d[a] = _mm512_maskz_mov_pd(ok, d[a]);

  // Clip to the box.
  __m512d t0 = zero, t1 = one, ea = minus_one, inv[3], na[3];
  __mmask8 par[3];
  for (int a = 0; a < 3; ++a) {
    na[a] = _mm512_set1_pd(static_cast<double>(n[a]));
    par[a] = _mm512_cmp_pd_mask(d[a], zero, _CMP_EQ_OQ);
    const bool inside = ov[a] >= 0.0 && ov[a] < static_cast<double>(n[a]);
    if (!inside) ok &= static_cast<__mmask8>(~par[a]);
    const __mmask8 up = static_cast<__mmask8>(~par[a]);
    inv[a] = _mm512_mask_div_pd(zero, up, one, d[a]);
    const __m512d ta = _mm512_mul_pd(_mm512_sub_pd(zero, o[a]), inv[a]);
    const __m512d tb = _mm512_mul_pd(_mm512_sub_pd(na[a], o[a]), inv[a]);
    const __mmask8 sw = _mm512_cmp_pd_mask(ta, tb, _CMP_GT_OQ);
    const __m512d lo = _mm512_mask_blend_pd(sw, ta, tb), hi = _mm512_mask_blend_pd(sw, tb, ta);
    const __mmask8 g = up & _mm512_cmp_pd_mask(lo, t0, _CMP_GT_OQ);
    t0 = _mm512_mask_blend_pd(g, t0, lo);
    ea = _mm512_mask_blend_pd(g, ea, _mm512_set1_pd(static_cast<double>(a)));
    const __mmask8 m = up & _mm512_cmp_pd_mask(hi, t1, _CMP_LT_OQ);
    t1 = _mm512_mask_blend_pd(m, t1, hi);
  }
  ok &= _mm512_cmp_pd_mask(t0, t1, _CMP_LT_OQ);
  if (!ok) return 0;

  // Entry point in double-double (as setup_ray).
  const __mmask8 has_entry = ok & _mm512_cmp_pd_mask(ea, zero, _CMP_GE_OQ);
  __mmask8 is_e[3];
  __m512d oE = o[0], dE = d[0], nE = na[0];
  for (int a = 0; a < 3; ++a) {
    is_e[a] = has_entry & _mm512_cmp_pd_mask(ea, _mm512_set1_pd(static_cast<double>(a)), _CMP_EQ_OQ);
    oE = _mm512_mask_blend_pd(is_e[a], oE, o[a]);
    dE = _mm512_mask_blend_pd(is_e[a], dE, d[a]);
    nE = _mm512_mask_blend_pd(is_e[a], nE, na[a]);
  }
  const __m512d P = _mm512_mask_blend_pd(_mm512_cmp_pd_mask(dE, zero, _CMP_GT_OQ), nE, zero);
  const __m512d neg_oE = _mm512_xor_pd(oE, sign);
  const __m512d nh = _mm512_add_pd(P, neg_oE);
  const __m512d nbb = _mm512_sub_pd(nh, P);
  const __m512d nl = _mm512_add_pd(_mm512_sub_pd(P, _mm512_sub_pd(nh, nbb)), _mm512_sub_pd(neg_oE, nbb));
  const __m512d th = _mm512_mask_div_pd(zero, has_entry, nh, dE);
  const __m512d tl = _mm512_mask_div_pd(zero, has_entry, _mm512_add_pd(_mm512_fnmadd_pd(th, dE, nh), nl), dE);
  __m512d e[3];
  for (int a = 0; a < 3; ++a) {
    const __m512d ph = _mm512_mul_pd(th, d[a]);
    const __m512d pl = _mm512_add_pd(_mm512_fmsub_pd(th, d[a], ph), _mm512_mul_pd(tl, d[a]));
    const __m512d sh = _mm512_add_pd(o[a], ph);
    const __m512d bb = _mm512_sub_pd(sh, o[a]);
    const __m512d sl = _mm512_add_pd(_mm512_sub_pd(o[a], _mm512_sub_pd(sh, bb)), _mm512_sub_pd(ph, bb));
    e[a] = _mm512_mask_blend_pd(has_entry & static_cast<__mmask8>(~par[a]), o[a],
                                _mm512_add_pd(sh, _mm512_add_pd(sl, pl)));
    e[a] = _mm512_mask_blend_pd(is_e[a], e[a], P);
  }
  __m512d T = _mm512_sub_pd(one, t0);
  for (int a = 0; a < 3; ++a) {
    const __m512d face = _mm512_mask_blend_pd(_mm512_cmp_pd_mask(d[a], zero, _CMP_GT_OQ), zero, na[a]);
    const __m512d c = _mm512_mul_pd(_mm512_sub_pd(face, e[a]), inv[a]);
    T = _mm512_mask_blend_pd(static_cast<__mmask8>(~par[a]) & _mm512_cmp_pd_mask(c, T, _CMP_LT_OQ), T, c);
  }
  ok &= _mm512_cmp_pd_mask(T, zero, _CMP_GT_OQ);
  if (!ok) return 0;

  // Entry voxel, first crossings and counts (as setup_ray).
  __m512d first[3], dt[3], cnt[3], idx[3];
  __m256i dl[3];
  for (int a = 0; a < 3; ++a) {
    const __mmask8 up = ok & static_cast<__mmask8>(~par[a]);
    const __mmask8 pos = _mm512_cmp_pd_mask(d[a], zero, _CMP_GT_OQ);
    const __m512d hi1 = _mm512_add_pd(na[a], one), top = _mm512_sub_pd(na[a], one);
    const __m512d i = clamp8(floor8(clamp8(e[a], minus_one, hi1)), zero, top);
    idx[a] = _mm512_mask_blend_pd(up, floor8(o[a]), i);
    first[a] = _mm512_mask_blend_pd(
        up, inf, _mm512_mul_pd(_mm512_sub_pd(_mm512_mask_add_pd(i, pos, i, one), e[a]), inv[a]));
    dt[a] = _mm512_maskz_mov_pd(up, _mm512_andnot_pd(sign, inv[a]));
    const __m512d last =
        clamp8(floor8(clamp8(_mm512_add_pd(e[a], _mm512_mul_pd(T, d[a])), minus_one, hi1)), zero, top);
    const __m512d room = _mm512_mask_blend_pd(pos, i, _mm512_sub_pd(top, i));
    __m512d c = clamp8(_mm512_mask_blend_pd(pos, _mm512_sub_pd(i, last), _mm512_sub_pd(last, i)), zero, room);
    for (;;) {
      const __m512d cm1 = _mm512_sub_pd(c, one);
      const __mmask8 dec =
          up & _mm512_cmp_pd_mask(c, zero, _CMP_GT_OQ) &
          ~_mm512_cmp_pd_mask(_mm512_add_pd(first[a], _mm512_mul_pd(cm1, dt[a])), T, _CMP_LT_OQ);
      if (!dec) break;
      c = _mm512_mask_mov_pd(c, dec, cm1);
    }
    for (;;) {
      const __mmask8 inc =
          up & _mm512_cmp_pd_mask(c, room, _CMP_LT_OQ) &
          _mm512_cmp_pd_mask(_mm512_add_pd(first[a], _mm512_mul_pd(c, dt[a])), T, _CMP_LT_OQ);
      if (!inc) break;
      c = _mm512_mask_add_pd(c, inc, c, one);
    }
    cnt[a] = _mm512_maskz_mov_pd(up, c);
    const int32_t stride = static_cast<int32_t>(a == 0 ? 1 : (a == 1 ? n[0] : n[0] * n[1]));
    dl[a] = _mm256_maskz_mov_epi32(
        up, _mm256_mask_blend_epi32(pos, _mm256_set1_epi32(-stride), _mm256_set1_epi32(stride)));
  }
  const __m512d lin =
      _mm512_add_pd(idx[0], _mm512_mul_pd(na[0], _mm512_add_pd(idx[1], _mm512_mul_pd(na[1], idx[2]))));
  _mm512_storeu_pd(T_out, T);
  _mm512_storeu_pd(steps, _mm512_add_pd(_mm512_add_pd(_mm512_add_pd(cnt[0], cnt[1]), cnt[2]), one));

  // Major axis: one for every hit lane, or the rays are set up one by one.
  const __m512d ad0 = _mm512_andnot_pd(sign, d[0]), ad1 = _mm512_andnot_pd(sign, d[1]),
                ad2 = _mm512_andnot_pd(sign, d[2]);
  const __mmask8 m0 = _mm512_cmp_pd_mask(ad0, ad1, _CMP_GE_OQ) & _mm512_cmp_pd_mask(ad0, ad2, _CMP_GE_OQ);
  const __mmask8 m1 = static_cast<__mmask8>(~m0) & _mm512_cmp_pd_mask(ad1, ad2, _CMP_GE_OQ);
  const __mmask8 m2 = static_cast<__mmask8>(~(m0 | m1));
  int M;
  if ((m0 & ok) == ok)
    M = 0;
  else if ((m1 & ok) == ok)
    M = 1;
  else if ((m2 & ok) == ok)
    M = 2;
  else
    return ok;
  *major = M;
  static constexpr int kAxes[3][3] = {{0, 1, 2}, {1, 0, 2}, {2, 0, 1}};
  const int A = kAxes[M][0], B = kAxes[M][1], C = kAxes[M][2];
  _mm512_store_pd(p.fa, _mm512_maskz_mov_pd(ok, first[A]));
  _mm512_store_pd(p.fb, _mm512_maskz_mov_pd(ok, first[B]));
  _mm512_store_pd(p.fc, _mm512_maskz_mov_pd(ok, first[C]));
  _mm512_store_pd(p.da, dt[A]);
  _mm512_store_pd(p.db, dt[B]);
  _mm512_store_pd(p.dc, dt[C]);
  _mm512_store_pd(p.T, _mm512_maskz_mov_pd(ok, T));
  _mm512_store_pd(p.na, _mm512_mask_blend_pd(ok, minus_one, cnt[A]));
  _mm512_store_pd(p.nb, cnt[B]);
  _mm512_store_pd(p.nc, cnt[C]);
  _mm256_store_si256(reinterpret_cast<__m256i*>(p.lin), _mm512_maskz_cvtpd_epi32(ok, lin));
  _mm256_store_si256(reinterpret_cast<__m256i*>(p.la), dl[A]);
  _mm256_store_si256(reinterpret_cast<__m256i*>(p.lb), dl[B]);
  _mm256_store_si256(reinterpret_cast<__m256i*>(p.lc), dl[C]);
  return ok;
}

#pragma GCC diagnostic pop

bool cpu_has_avx512() {
  __builtin_cpu_init();
  return __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512vl") &&
         __builtin_cpu_supports("avx512dq");
}
#endif

}  // namespace

RayIntegral ExactCaster::integrate_grid(const Eigen::Vector3d& a_g, const Eigen::Vector3d& b_g,
                                        double length_w_mm) const {
  RayIntegral out;
  const int64_t n[3] = {mu_.dims[0], mu_.dims[1], mu_.dims[2]};
  RaySetup r;
  if (!setup_ray(n, a_g, b_g, length_w_mm, &r)) return out;
  if (simd_) {
    out.U = traverse_ray(mu_.data.data(), r, &out.general) * length_w_mm;
  } else {  // one ray at a time: the branchy general loop is the faster scalar code
    out.general = true;
    switch (r.major) {
      case 0:
        out.U = traverse<0, 1, 2>(mu_.data.data(), r.w, 0.0, r.T);
        break;
      case 1:
        out.U = traverse<1, 0, 2>(mu_.data.data(), r.w, 0.0, r.T);
        break;
      default:
        out.U = traverse<2, 0, 1>(mu_.data.data(), r.w, 0.0, r.T);
        break;
    }
    out.U *= length_w_mm;
  }
  out.L_mm = r.T * length_w_mm;
  out.steps = r.w.count[0] + r.w.count[1] + r.w.count[2] + 1;
  return out;
}

void ExactCaster::integrate_grid_packet(const Eigen::Vector3d& a_g, const Eigen::Vector3d* b_g,
                                        const double* length_w_mm, int count, RayIntegral* out) const {
  DRRLAB_CHECK(count >= 0 && count <= kPacketSize, "packet size");
  const int64_t n[3] = {mu_.dims[0], mu_.dims[1], mu_.dims[2]};
  const float* data = mu_.data.data();
  for (int l = 0; l < count; ++l) out[l] = RayIntegral{};
  if (count == 0) return;
#if DRRLAB_EXACT_AVX512
  if (simd_) {
    alignas(64) double bx[kLanes], by[kLanes], bz[kLanes], len[kLanes], steps[kLanes], T[kLanes], sum[kLanes];
    for (int l = 0; l < count; ++l) {
      bx[l] = b_g[l].x();
      by[l] = b_g[l].y();
      bz[l] = b_g[l].z();
      len[l] = length_w_mm[l];
    }
    Packet p;
    int major = -1;
    const unsigned hit = setup_packet(n, a_g, bx, by, bz, len, count, p, &major, steps, T);
    if (hit == 0) return;
    if (major >= 0) {
      unsigned bad = 0;
      slab_traverse_packet(data, p, sum, &bad);
      for (int l = 0; l < count; ++l) {
        if (!((hit >> l) & 1u)) continue;
        double s = sum[l];
        if ((bad >> l) & 1u) {  // the general loop, from the one-ray set-up (identical)
          RaySetup r;
          setup_ray(n, a_g, b_g[l], length_w_mm[l], &r);
          s = traverse_ray(data, r, &out[l].general);
        }
        out[l].U = s * length_w_mm[l];
        out[l].L_mm = T[l] * length_w_mm[l];
        out[l].steps = static_cast<int64_t>(steps[l]);
      }
      return;
    }
    // Mixed major axes: one ray at a time.
  }
#endif
  for (int l = 0; l < count; ++l) out[l] = integrate_grid(a_g, b_g[l], length_w_mm[l]);
}

void ExactCaster::render_into(const Imager& imager, const Pose& pose, const RenderRequest& request,
                              Image& image, RenderStats* stats) const {
  if (request.derivatives)
    fail("render.derivatives",
         "the exact caster integrates a piecewise-constant field, whose pose derivative is a distribution "
         "(jumps at voxel faces), not an image; use method \"trilinear\", \"sampled\" or \"analytic\"");
  image.reset(imager.cols, imager.rows, render_channel_names(request, pose));  // every pixel is written below
  std::vector<double>* U = request.want_U ? image.find("U") : nullptr;
  std::vector<double>* L = request.want_L ? image.find("L") : nullptr;
  const Eigen::Affine3d T = T_grid_w(pose);
  const Eigen::Vector3d a_g = T * imager.source_w_mm;
  const int cols = imager.cols;
  for_each_tile(imager.rows, cols, request, stats, [&](const auto& rows, const auto& tile_cols) {
    int64_t steps = 0;
    Eigen::Vector3d b_g[kPacketSize];
    double length[kPacketSize];
    RayIntegral ray[kPacketSize];
    for (int r = rows.begin(); r < rows.end(); ++r)
      for (int c0 = tile_cols.begin(); c0 < tile_cols.end(); c0 += kPacketSize) {
        // Eight neighbouring pixels of a row at once (the value of a pixel does not
        // depend on its packet: see slab_traverse).
        const int count = std::min(kPacketSize, tile_cols.end() - c0);
        for (int l = 0; l < count; ++l) {
          const Eigen::Vector3d p_w = imager.pixel_center_w(c0 + l, r);
          b_g[l] = T * p_w;
          length[l] = (p_w - imager.source_w_mm).norm();
        }
        integrate_grid_packet(a_g, b_g, length, count, ray);
        for (int l = 0; l < count; ++l) {
          const size_t n = static_cast<size_t>(r) * cols + c0 + l;
          if (U) (*U)[n] = ray[l].U;
          if (L) (*L)[n] = ray[l].L_mm;
          steps += ray[l].steps;
        }
      }
    return steps;
  });
}

}  // namespace drrlab
