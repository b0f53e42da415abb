#include "reference/exact_caster.h"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <limits>
#include <string>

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
bool cpu_has_avx2();
}  // namespace
#endif

ExactCaster::ExactCaster(const Volume& mu) : mu_(mu) {
  DRRLAB_CHECK(mu.voxel_count() > 0 && static_cast<int64_t>(mu.data.size()) == mu.voxel_count(),
               "volume data does not match its dims");
  T_grid_ct_ = Eigen::Translation3d(0.5, 0.5, 0.5) * mu.T_ijk_ct();
  set_path(default_path());
  const std::string skip = std::getenv("DRRLAB_EXACT_SKIP") ? std::getenv("DRRLAB_EXACT_SKIP") : "auto";
  if (skip == "1") {
    set_skip_empty(true);
  } else if (skip == "auto" || skip.empty()) {
    build_bricks();
    skip_ = empty_brick_fraction() >= kAutoSkipFraction;
  } else if (skip != "0") {
    fail("DRRLAB_EXACT_SKIP", "expected 0, 1 or auto, got \"" + skip + "\"");
  }
}

const char* ExactCaster::path_name(Path p) {
  switch (p) {
    case Path::avx512:
      return "avx512";
    case Path::avx2:
      return "avx2";
    default:
      return "scalar";
  }
}

ExactCaster::Path ExactCaster::parse_path(const std::string& name, const std::string& field) {
  for (Path p : {Path::scalar, Path::avx2, Path::avx512})
    if (name == path_name(p)) return p;
  fail(field, "unknown exact-caster path \"" + name + "\" (expected scalar, avx2 or avx512)");
}

bool ExactCaster::path_supported(Path p) {
  switch (p) {
    case Path::scalar:
      return true;
#if DRRLAB_EXACT_AVX512
    case Path::avx2:
      return cpu_has_avx2();
    case Path::avx512:
      return cpu_has_avx512();
#endif
    default:
      return false;
  }
}

ExactCaster::Path ExactCaster::default_path() {
  if (const char* env = std::getenv("DRRLAB_EXACT_PATH"); env && *env) {
    const Path p = parse_path(env, "DRRLAB_EXACT_PATH");
    if (!path_supported(p))
      fail("DRRLAB_EXACT_PATH", std::string("this CPU cannot run the ") + env + " path");
    return p;
  }
  for (Path p : {Path::avx512, Path::avx2})
    if (path_supported(p)) return p;
  return Path::scalar;
}

void ExactCaster::set_path(Path p) {
  if (!path_supported(p)) fail(path_name(p), "this CPU cannot run this exact-caster path");
  // The packet paths index voxels with int32; larger volumes take the scalar path.
  path_ = mu_.voxel_count() <= std::numeric_limits<int32_t>::max() ? p : Path::scalar;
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

// The axis order A, B, C of a ray whose major axis is A = 0, 1 or 2.
constexpr int kAxisOrder[3][3] = {{0, 1, 2}, {1, 0, 2}, {2, 0, 1}};

// One ray ready to traverse: its walk, its exit parameter T (measured from the entry point)
// and its major axis (0, 1 or 2: the axis order is kAxisOrder[major]).
struct RaySetup {
  Walk w;
  double T = 0.0;
  int major = 0;
  double e[3], d[3], inv_d[3];  // entry point, direction and 1 / d (0 where d = 0), grid frame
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
  for (int a = 0; a < 3; ++a) {
    ray->e[a] = e[a];
    ray->d[a] = d[a];
    ray->inv_d[a] = inv_d[a];
  }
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
// The slabs a traversal runs: m0 .. m1 (inclusive; m1 = na for the whole ray, m1 < m0 for none),
// with kb and kc the minor crossings of the slabs before m0 (see "Exact empty-space skipping").
struct SlabRange {
  double m0 = 0.0, m1 = -1.0, kb = 0.0, kc = 0.0;
};

inline SlabRange whole_ray(double na) { return SlabRange{0.0, na, 0.0, 0.0}; }

// The end of slab q (q <= na) and the j-th crossing of a minor axis, as the slab traversal computes them.
inline double slab_end(double q, double na, double fa, double da, double T) {
  return q < na ? std::max(0.0, fa + q * da) : T;
}
inline double minor_crossing(double j, double f, double dt) {
  return j == 0.0 ? std::max(0.0, f) : f + j * dt;
}

template <int A, int B, int C>
double slab_traverse(const float* data, const Walk& w, double T, const SlabRange& g, bool* bad) {
  const double na = static_cast<double>(w.count[A]), nb = static_cast<double>(w.count[B]),
               nc = static_cast<double>(w.count[C]);
  const double fa = w.first[A], fb = w.first[B], fc = w.first[C];
  const double da = w.dt[A], db = w.dt[B], dc = w.dt[C];
  const int64_t la = w.dl[A], lb = w.dl[B], lc = w.dl[C];
  double kb = g.kb, kc = g.kc;
  int64_t lin =
      w.lin + static_cast<int64_t>(g.m0) * la + static_cast<int64_t>(kb) * lb + static_cast<int64_t>(kc) * lc;
  double tb = kb < nb ? minor_crossing(kb, fb, db) : kInf;
  double tc = kc < nc ? minor_crossing(kc, fc, dc) : kInf;
  double s0 = g.m0 > 0.0 ? slab_end(g.m0 - 1.0, na, fa, da, T) : 0.0;
  double sum0 = 0.0, sum1 = 0.0, sum2 = 0.0;
  for (double m = g.m0; m <= g.m1; m += 1.0) {
    const double s1 = slab_end(m, na, fa, da, T);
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

// The line integral (in grid parameter units) of a set-up ray over the slabs of `g`: the slab
// traversal, or the general loop (over the whole ray) where the slab traversal does not apply.
double traverse_ray(const float* data, const RaySetup& r, const SlabRange& g, bool* general) {
  bool bad = false;
  double sum;
  switch (r.major) {
    case 0:
      sum = slab_traverse<0, 1, 2>(data, r.w, r.T, g, &bad);
      break;
    case 1:
      sum = slab_traverse<1, 0, 2>(data, r.w, r.T, g, &bad);
      break;
    default:
      sum = slab_traverse<2, 0, 1>(data, r.w, r.T, g, &bad);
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

// ---------------------------------------------------------------------------------
// Exact empty-space skipping.
//
// A voxel with mu = 0 adds exactly +0 to every sum of the slab traversal (sums start at +0 and
// every segment length is >= 0), and every crossing is computed from its index, not accumulated:
// starting the traversal at slab m0 with the state a full traversal would have there (m0 A
// crossings, kb = #{j : crossing_B(j) < end of slab m0 - 1}, kc likewise, the linear index they
// imply) and stopping it after slab m1 gives the same bits, as long as every voxel of the slabs left
// out is 0 and none of them would have sent the ray to the general loop. The second holds for
// every ray whose minor steps are longer than its major step by a margin (dt_B, dt_C > dt_A +
// 2^-40: two crossings of one minor axis then cannot fall into one slab, whose length is dt_A up to
// a few ulps of the parameter range [0, 1]); rays without that margin are not skipped.
//
// The first: bricks of kBrick^3 voxels are marked empty when every voxel of the brick grown by one
// voxel on each side is 0 (NaN counts as not 0), and each brick stores its chessboard distance D
// (in bricks, capped at 255) to the nearest brick that is not empty. From a point of the ray in a
// brick b with D > 0, the ray is inside the empty box of bricks b - (D - 1) .. b + (D - 1) until it
// leaves that box; walking such boxes from the entry forward gives t_in, from the exit backward
// t_out. The traversal's voxel at a parameter is the geometric one up to the ~1e-16 rounding of
// the crossings, hence at most one index away per axis, which the grown bricks cover. Slabs that
// end before t_in and slabs that start after t_out are left out (strict comparisons: a zero-length
// segment at t_in or t_out is kept).
// ---------------------------------------------------------------------------------
constexpr int kMaxWalk = 64;  // boxes per walk: a bound on the cost, not on correctness

// The ray in its axis order A, B, C, as the slab traversal sees it.
struct SlabRay {
  double na, nb, nc, fa, fb, fc, da, db, dc, T;
  double ad_a, ad_b, ad_c;  // |d| per axis, ~1 / dt (for estimates only)
};

// #{q in [0, na) : slab_end(q) < t} (strict) or <= t: an estimate, then exact by monotonicity.
inline double count_slabs(const SlabRay& r, double t, bool strict) {
  auto before = [&](double q) {
    const double e = slab_end(q, r.na, r.fa, r.da, r.T);
    return strict ? e < t : e <= t;
  };
  double q = std::clamp(std::floor((t - r.fa) * r.ad_a) + 1.0, 0.0, r.na);
  while (q > 0.0 && !before(q - 1.0)) q -= 1.0;
  while (q < r.na && before(q)) q += 1.0;
  return q;
}
// #{j in [0, n) : minor_crossing(j) < s}.
inline double count_minor(double s, double n, double f, double dt, double ad) {
  if (n <= 0.0) return 0.0;
  double j = std::clamp(std::floor((s - f) * ad) + 1.0, 0.0, n);
  while (j > 0.0 && !(minor_crossing(j - 1.0, f, dt) < s)) j -= 1.0;
  while (j < n && minor_crossing(j, f, dt) < s) j += 1.0;
  return j;
}

struct BrickField {
  int64_t n[3];         // bricks per axis
  const uint8_t* dist;  // chessboard distance to the nearest non-empty brick (0: not empty)
};

// The box walk from t (forward: towards T, else towards 0) until a brick that is not empty;
// returns where it stopped (t_stop when it got there).
double empty_walk(const BrickField& f, const double e[3], const double d[3], const double inv_d[3], double t,
                  double t_stop, bool forward) {
  constexpr double kInvBrick = 1.0 / ExactCaster::kBrick, kBrick = ExactCaster::kBrick;
  for (int it = 0; it < kMaxWalk; ++it) {
    int64_t b[3];
    for (int a = 0; a < 3; ++a) {
      const double q = (e[a] + t * d[a]) * kInvBrick;
      const bool down = forward ? d[a] < 0.0 : d[a] > 0.0;  // moving towards lower indices
      // The brick the ray enters from this point (on a face: the one it moves into).
      const double fq = std::floor(q);
      const double bq = down ? (fq == q ? q - 1.0 : fq) : fq;
      b[a] = std::clamp<int64_t>(static_cast<int64_t>(std::clamp(bq, -1.0, static_cast<double>(f.n[a]))), 0,
                                 f.n[a] - 1);
    }
    const uint8_t D = f.dist[b[0] + f.n[0] * (b[1] + f.n[1] * b[2])];
    if (D == 0) return t;
    double next = forward ? kInf : -kInf;
    for (int a = 0; a < 3; ++a) {
      if (d[a] == 0.0) continue;
      const bool down = forward ? d[a] < 0.0 : d[a] > 0.0;
      const double face = kBrick * static_cast<double>(down ? b[a] - (D - 1) : b[a] + D);
      const double tt = (face - e[a]) * inv_d[a];
      next = forward ? std::min(next, tt) : std::max(next, tt);
    }
    if (forward ? !(next > t) : !(next < t)) return t;  // no progress (a face rounded behind the point)
    t = next;
    if (forward ? t >= t_stop : t <= t_stop) return t_stop;
  }
  return t;
}

// The slabs of a ray that can hold a voxel with mu != 0 (whole_ray when the ray lacks the margin).
SlabRange skip_range(const BrickField& f, const SlabRay& r, const double e[3], const double d[3],
                     const double inv_d[3]) {
  constexpr double kMargin = 0x1p-40;
  if (!(r.ad_a > 0.0)) return whole_ray(r.na);  // a zero-length segment
  if ((r.nb > 0.0 && !(r.db > r.da + kMargin)) || (r.nc > 0.0 && !(r.dc > r.da + kMargin)))
    return whole_ray(r.na);
  const double t_in = empty_walk(f, e, d, inv_d, 0.0, r.T, true);
  SlabRange g;
  if (t_in >= r.T) return g;  // every voxel of the ray is 0: no slab
  const double t_out = empty_walk(f, e, d, inv_d, r.T, t_in, false);
  g.m0 = count_slabs(r, t_in, true);
  g.m1 = count_slabs(r, t_out, false);
  if (g.m1 < g.m0) return SlabRange{};
  if (g.m0 > 0.0) {
    const double s0 = slab_end(g.m0 - 1.0, r.na, r.fa, r.da, r.T);
    g.kb = count_minor(s0, r.nb, r.fb, r.db, r.ad_b);
    g.kc = count_minor(s0, r.nc, r.fc, r.dc, r.ad_c);
  }
  return g;
}

SlabRay slab_ray(const RaySetup& r) {
  const int A = kAxisOrder[r.major][0], B = kAxisOrder[r.major][1], C = kAxisOrder[r.major][2];
  const Walk& w = r.w;
  return SlabRay{static_cast<double>(w.count[A]),
                 static_cast<double>(w.count[B]),
                 static_cast<double>(w.count[C]),
                 w.first[A],
                 w.first[B],
                 w.first[C],
                 w.dt[A],
                 w.dt[B],
                 w.dt[C],
                 r.T,
                 std::abs(r.d[A]),
                 std::abs(r.d[B]),
                 std::abs(r.d[C])};
}

constexpr int kLanes = 8;

// Eight rays with one major axis, structure of arrays. Unused lanes have na = -1 (no slab).
// Each lane runs the slabs m0 .. m1 of its SlabRange (unused lanes: m1 = -1), from the linear index
// `lin` of slab m0's first voxel. e, d, inv: the rays' entry points, directions and 1 / d (x, y, z).
struct Packet {
  alignas(64) double fa[kLanes], fb[kLanes], fc[kLanes], da[kLanes], db[kLanes], dc[kLanes];
  alignas(64) double T[kLanes], na[kLanes], nb[kLanes], nc[kLanes];
  alignas(64) double m0[kLanes], m1[kLanes], kb[kLanes], kc[kLanes];
  alignas(64) double e[3][kLanes], d[3][kLanes], inv[3][kLanes];
  alignas(32) int32_t lin[kLanes], la[kLanes], lb[kLanes], lc[kLanes];
};

#if DRRLAB_EXACT_AVX512  // x86-64: the packet paths
// Lane l of a packet as the slab traversal sees it.
SlabRay lane_ray(const Packet& p, int l, int major) {
  return SlabRay{p.na[l],
                 p.nb[l],
                 p.nc[l],
                 p.fa[l],
                 p.fb[l],
                 p.fc[l],
                 p.da[l],
                 p.db[l],
                 p.dc[l],
                 p.T[l],
                 std::abs(p.d[kAxisOrder[major][0]][l]),
                 std::abs(p.d[kAxisOrder[major][1]][l]),
                 std::abs(p.d[kAxisOrder[major][2]][l])};
}

// Sets lane l's slab range (and moves its linear index to slab m0's first voxel).
void set_lane_range(Packet& p, int l, const SlabRange& g) {
  p.m0[l] = g.m0;
  p.m1[l] = g.m1;
  p.kb[l] = g.kb;
  p.kc[l] = g.kc;
  if (g.m1 >= g.m0)
    p.lin[l] +=
        static_cast<int32_t>(static_cast<int64_t>(g.m0) * p.la[l] + static_cast<int64_t>(g.kb) * p.lb[l] +
                             static_cast<int64_t>(g.kc) * p.lc[l]);
}

// Empty-space skipping for the hit lanes of a packet.
void skip_lanes(const BrickField& f, Packet& p, unsigned hit, int major) {
  for (int l = 0; l < kLanes; ++l) {
    if (!((hit >> l) & 1u)) continue;
    const double e[3] = {p.e[0][l], p.e[1][l], p.e[2][l]}, d[3] = {p.d[0][l], p.d[1][l], p.d[2][l]},
                 inv[3] = {p.inv[0][l], p.inv[1][l], p.inv[2][l]};
    set_lane_range(p, l, skip_range(f, lane_ray(p, l, major), e, d, inv));
  }
}

// An unused lane: no slab, index 0.
void empty_lane(Packet& p, int l) {
  p.fa[l] = p.fb[l] = p.fc[l] = p.da[l] = p.db[l] = p.dc[l] = p.T[l] = 0.0;
  p.na[l] = -1.0;
  p.nb[l] = p.nc[l] = 0.0;
  p.m0[l] = 0.0;
  p.m1[l] = -1.0;
  p.kb[l] = p.kc[l] = 0.0;
  for (int a = 0; a < 3; ++a) p.e[a][l] = p.d[a][l] = p.inv[a][l] = 0.0;
  p.lin[l] = p.la[l] = p.lb[l] = p.lc[l] = 0;
}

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
  const __m512d m0 = _mm512_load_pd(p.m0), m_last = _mm512_load_pd(p.m1);
  __m512d kb = _mm512_load_pd(p.kb), kc = _mm512_load_pd(p.kc);
  // minor_crossing(k) where k < n, else inf.
  __m512d tb = _mm512_mask_blend_pd(
      _mm512_cmp_pd_mask(kb, nb, _CMP_LT_OQ), inf,
      _mm512_mask_blend_pd(_mm512_cmp_pd_mask(kb, zero, _CMP_EQ_OQ), _mm512_add_pd(fb, _mm512_mul_pd(kb, db)),
                           _mm512_max_pd(fb, zero)));
  __m512d tc = _mm512_mask_blend_pd(
      _mm512_cmp_pd_mask(kc, nc, _CMP_LT_OQ), inf,
      _mm512_mask_blend_pd(_mm512_cmp_pd_mask(kc, zero, _CMP_EQ_OQ), _mm512_add_pd(fc, _mm512_mul_pd(kc, dc)),
                           _mm512_max_pd(fc, zero)));
  __m512d s0 =
      _mm512_mask_blend_pd(_mm512_cmp_pd_mask(m0, zero, _CMP_GT_OQ), zero,
                           _mm512_max_pd(_mm512_add_pd(fa, _mm512_mul_pd(_mm512_sub_pd(m0, one), da)), zero));
  __m512d sum0 = zero, sum1 = zero, sum2 = zero;
  double it_max = -1.0;
  for (int l = 0; l < kLanes; ++l) it_max = std::max(it_max, p.m1[l] - p.m0[l]);
  __mmask8 bad = 0;
  for (double it = 0.0; it <= it_max; it += 1.0) {
    const __m512d md = _mm512_add_pd(m0, _mm512_set1_pd(it));
    const __mmask8 act = _mm512_cmp_pd_mask(md, m_last, _CMP_LE_OQ);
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

// slab_traverse_packet with AVX2 (no FMA: the same IEEE operations as slab_traverse, lane by lane):
// the packet's eight lanes as two halves of four, interleaved. Linear indices are carried as
// doubles (exact below 2^53). Lanes that are not active compute only finite values (no
// floating-point exception), as their results are blended away.
#define DRRLAB_AVX2 __attribute__((target("avx2"))) inline
DRRLAB_AVX2 __m256d i32(const int32_t* v) {
  return _mm256_cvtepi32_pd(_mm_load_si128(reinterpret_cast<const __m128i*>(v)));
}
DRRLAB_AVX2 __m256d sel(__m256d mask, __m256d if_false, __m256d if_true) {
  return _mm256_blendv_pd(if_false, if_true, mask);
}

DRRLAB_AVX2 __m256d finite4(__m256d v) {
  return _mm256_cmp_pd(_mm256_andnot_pd(_mm256_set1_pd(-0.0), v), _mm256_set1_pd(kInf), _CMP_LT_OQ);
}
DRRLAB_AVX2 __m256d lt(__m256d a, __m256d b) { return _mm256_cmp_pd(a, b, _CMP_LT_OQ); }
DRRLAB_AVX2 __m256d land(__m256d a, __m256d b) { return _mm256_and_pd(a, b); }
DRRLAB_AVX2 __m256d lnot(__m256d a) { return _mm256_xor_pd(a, _mm256_castsi256_pd(_mm256_set1_epi64x(-1))); }
// floor, with -0 made +0 (as an integer converted to double).
DRRLAB_AVX2 __m256d floor4(__m256d v) {
  return _mm256_add_pd(_mm256_round_pd(v, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC), _mm256_setzero_pd());
}
// std::clamp(v, lo, hi) lane by lane.
DRRLAB_AVX2 __m256d clamp4(__m256d v, __m256d lo, __m256d hi) {
  return sel(lt(v, lo), sel(lt(hi, v), v, hi), lo);
}

// The state of four lanes of slab_traverse_packet_avx2.
struct Lanes4 {
  __m256d fa, fb, fc, da, db, dc, T, na, nb, nc, m0, m_last, la, lb, lc, lin, kb, kc, tb, tc, s0, sum0, sum1,
      sum2;
};

// One slab of every lane of H halves. kAll: every lane is active and before its last slab (md < m_last
// <= na), so the masks of the general step are all true and left out (the same operations on the lanes).
template <bool kAll, int H>
__attribute__((target("avx2"), always_inline)) inline void slab_step_avx2(const float* data, Lanes4* q,
                                                                          double it, int* bad) {
  const __m256d zero = _mm256_setzero_pd(), one = _mm256_set1_pd(1.0), inf = _mm256_set1_pd(kInf);
  const __m256d itv = _mm256_set1_pd(it);
  __m256d act[H], in_a[H], s1[H], hb[H], hc[H], mA[H], mB[H], vmid[H], vend[H];
  alignas(16) int32_t i0[H][4], i1[H][4], i2[H][4];
  int both = 0;
  for (int h = 0; h < H; ++h) {
    Lanes4& r = q[h];
    const __m256d md = _mm256_add_pd(r.m0, itv);
    const __m256d s1a = _mm256_max_pd(_mm256_add_pd(r.fa, _mm256_mul_pd(md, r.da)), zero);
    if constexpr (kAll) {
      s1[h] = s1a;
      hb[h] = _mm256_cmp_pd(r.tb, s1[h], _CMP_LT_OQ);
      hc[h] = _mm256_cmp_pd(r.tc, s1[h], _CMP_LT_OQ);
    } else {
      act[h] = _mm256_cmp_pd(md, r.m_last, _CMP_LE_OQ);
      in_a[h] = _mm256_cmp_pd(md, r.na, _CMP_LT_OQ);
      s1[h] = sel(in_a[h], r.T, s1a);
      hb[h] = _mm256_and_pd(act[h], _mm256_cmp_pd(r.tb, s1[h], _CMP_LT_OQ));
      hc[h] = _mm256_and_pd(act[h], _mm256_cmp_pd(r.tc, s1[h], _CMP_LT_OQ));
    }
    const __m256d x = sel(hb[h], s1[h], r.tb), y = sel(hc[h], s1[h], r.tc);
    const __m256d bf = _mm256_cmp_pd(x, y, _CMP_LE_OQ);
    mA[h] = sel(bf, y, x);
    mB[h] = sel(bf, x, y);
    const __m256d dB = _mm256_and_pd(hb[h], r.lb), dC = _mm256_and_pd(hc[h], r.lc);
    vmid[h] = _mm256_add_pd(r.lin, sel(bf, dC, dB));
    vend[h] = _mm256_add_pd(_mm256_add_pd(r.lin, dB), dC);
    if constexpr (kAll) {
      _mm_store_si128(reinterpret_cast<__m128i*>(i0[h]), _mm256_cvttpd_epi32(r.lin));
      _mm_store_si128(reinterpret_cast<__m128i*>(i2[h]), _mm256_cvttpd_epi32(vend[h]));
    } else {
      _mm_store_si128(reinterpret_cast<__m128i*>(i0[h]), _mm256_cvttpd_epi32(_mm256_and_pd(act[h], r.lin)));
      _mm_store_si128(reinterpret_cast<__m128i*>(i2[h]), _mm256_cvttpd_epi32(_mm256_and_pd(act[h], vend[h])));
    }
    both |= _mm256_movemask_pd(_mm256_and_pd(hb[h], hc[h]));
  }
  for (int h = 0; h < H; ++h) {
    Lanes4& r = q[h];
    const __m256d g0 =
        _mm256_cvtps_pd(_mm_setr_ps(data[i0[h][0]], data[i0[h][1]], data[i0[h][2]], data[i0[h][3]]));
    const __m256d g2 =
        _mm256_cvtps_pd(_mm_setr_ps(data[i2[h][0]], data[i2[h][1]], data[i2[h][2]], data[i2[h][3]]));
    __m256d g1 = g2;  // vend = lin without a crossing and vmid = vend without two: load only what differs
    if (both) {
      const __m256d v1 = kAll ? vmid[h] : _mm256_and_pd(act[h], vmid[h]);
      _mm_store_si128(reinterpret_cast<__m128i*>(i1[h]), _mm256_cvttpd_epi32(v1));
      g1 = _mm256_cvtps_pd(_mm_setr_ps(data[i1[h][0]], data[i1[h][1]], data[i1[h][2]], data[i1[h][3]]));
    }
    const __m256d t0 = _mm256_add_pd(r.sum0, _mm256_mul_pd(g0, _mm256_sub_pd(mA[h], r.s0)));
    const __m256d t1 = _mm256_add_pd(r.sum1, _mm256_mul_pd(g1, _mm256_sub_pd(mB[h], mA[h])));
    const __m256d t2 = _mm256_add_pd(r.sum2, _mm256_mul_pd(g2, _mm256_sub_pd(s1[h], mB[h])));
    const __m256d next = _mm256_add_pd(vend[h], r.la);
    if constexpr (kAll) {
      r.sum0 = t0, r.sum1 = t1, r.sum2 = t2, r.lin = next;
    } else {
      r.sum0 = sel(act[h], r.sum0, t0), r.sum1 = sel(act[h], r.sum1, t1), r.sum2 = sel(act[h], r.sum2, t2);
      r.lin = sel(in_a[h], r.lin, next);
    }
    r.kb = sel(hb[h], r.kb, _mm256_add_pd(r.kb, one));
    r.kc = sel(hc[h], r.kc, _mm256_add_pd(r.kc, one));
    const __m256d nb_next =
        sel(_mm256_cmp_pd(r.kb, r.nb, _CMP_LT_OQ), inf, _mm256_add_pd(r.fb, _mm256_mul_pd(r.kb, r.db)));
    const __m256d nc_next =
        sel(_mm256_cmp_pd(r.kc, r.nc, _CMP_LT_OQ), inf, _mm256_add_pd(r.fc, _mm256_mul_pd(r.kc, r.dc)));
    r.tb = sel(hb[h], r.tb, nb_next);
    r.tc = sel(hc[h], r.tc, nc_next);
    const __m256d late =
        _mm256_or_pd(_mm256_cmp_pd(r.tb, s1[h], _CMP_LT_OQ), _mm256_cmp_pd(r.tc, s1[h], _CMP_LT_OQ));
    *bad |= _mm256_movemask_pd(kAll ? late : _mm256_and_pd(act[h], late)) << (4 * h);
    r.s0 = s1[h];
  }
}

template <int H>
__attribute__((target("avx2"))) void slab_traverse_lanes_avx2(const float* data, const Packet& p, int lane0,
                                                              double* sum_out, unsigned* bad_out) {
  const __m256d zero = _mm256_setzero_pd(), one = _mm256_set1_pd(1.0), inf = _mm256_set1_pd(kInf);
  Lanes4 q[H];
  for (int h = 0; h < H; ++h) {
    const int o = lane0 + 4 * h;
    Lanes4& r = q[h];
    r.fa = _mm256_load_pd(p.fa + o), r.fb = _mm256_load_pd(p.fb + o), r.fc = _mm256_load_pd(p.fc + o);
    r.da = _mm256_load_pd(p.da + o), r.db = _mm256_load_pd(p.db + o), r.dc = _mm256_load_pd(p.dc + o);
    r.T = _mm256_load_pd(p.T + o), r.na = _mm256_load_pd(p.na + o), r.nb = _mm256_load_pd(p.nb + o);
    r.nc = _mm256_load_pd(p.nc + o), r.m0 = _mm256_load_pd(p.m0 + o), r.m_last = _mm256_load_pd(p.m1 + o);
    r.la = i32(p.la + o), r.lb = i32(p.lb + o), r.lc = i32(p.lc + o), r.lin = i32(p.lin + o);
    r.kb = _mm256_load_pd(p.kb + o), r.kc = _mm256_load_pd(p.kc + o);
    r.tb = sel(_mm256_cmp_pd(r.kb, r.nb, _CMP_LT_OQ), inf,
               sel(_mm256_cmp_pd(r.kb, zero, _CMP_EQ_OQ), _mm256_add_pd(r.fb, _mm256_mul_pd(r.kb, r.db)),
                   _mm256_max_pd(r.fb, zero)));
    r.tc = sel(_mm256_cmp_pd(r.kc, r.nc, _CMP_LT_OQ), inf,
               sel(_mm256_cmp_pd(r.kc, zero, _CMP_EQ_OQ), _mm256_add_pd(r.fc, _mm256_mul_pd(r.kc, r.dc)),
                   _mm256_max_pd(r.fc, zero)));
    r.s0 = sel(_mm256_cmp_pd(r.m0, zero, _CMP_GT_OQ), zero,
               _mm256_max_pd(_mm256_add_pd(r.fa, _mm256_mul_pd(_mm256_sub_pd(r.m0, one), r.da)), zero));
    r.sum0 = r.sum1 = r.sum2 = zero;
  }
  // Iterations it < it_all have every lane active and before its last slab (an unused lane: none).
  double it_max = -1.0, it_all = kInf;
  for (int l = lane0; l < lane0 + 4 * H; ++l) {
    it_max = std::max(it_max, p.m1[l] - p.m0[l]);
    it_all = std::min(it_all, p.m1[l] - p.m0[l]);
  }
  int bad = 0;
  double it = 0.0;
  for (; it < it_all; it += 1.0) slab_step_avx2<true, H>(data, q, it, &bad);
  for (; it <= it_max; it += 1.0) slab_step_avx2<false, H>(data, q, it, &bad);
  for (int h = 0; h < H; ++h)
    _mm256_storeu_pd(sum_out + lane0 + 4 * h, _mm256_add_pd(_mm256_add_pd(q[h].sum0, q[h].sum1), q[h].sum2));
  *bad_out |= static_cast<unsigned>(bad) << lane0;
}

// The two halves interleaved: the four-lane dependency chains overlap (faster than one half after the other).
void slab_traverse_packet_avx2(const float* data, const Packet& p, double* sum_out, unsigned* bad_out) {
  *bad_out = 0;
  slab_traverse_lanes_avx2<2>(data, p, 0, sum_out, bad_out);
}

// setup_packet for four lanes (lane0 .. lane0 + 3 of the packet's rays) with AVX2 and the explicit
// fused multiply-adds of the double-double entry point (std::fma in setup_ray; nothing is contracted:
// -ffp-contract=off): the same IEEE operations as setup_ray, lane by lane. Masked AVX-512 operations
// become selects, with 1 as the divisor of unused lanes and finite values everywhere, so no
// floating-point exception is raised for lanes that are not used. Writes the per-axis results
// (x, y, z) of the hit lanes to `ax` and their major axes to major[l]; returns the hit lanes (bit l).
struct AxisLanes {
  alignas(32) double first[3][kLanes], dt[3][kLanes], cnt[3][kLanes], dl[3][kLanes], lin[kLanes];
};

__attribute__((target("avx2,fma"))) unsigned setup_half_avx2(const int64_t n[3], const Eigen::Vector3d& a_g,
                                                             const double* bx, const double* by,
                                                             const double* bz, const double* len, int lane0,
                                                             int count, Packet& p, AxisLanes& ax, int* major,
                                                             double* steps, double* T_out) {
  const __m256d zero = _mm256_setzero_pd(), one = _mm256_set1_pd(1.0), inf = _mm256_set1_pd(kInf);
  const __m256d minus_one = _mm256_set1_pd(-1.0), sign = _mm256_set1_pd(-0.0);
  const int used = std::clamp(count - lane0, 0, 4);
  if (used == 0) return 0;
  // Lanes l < used, with 0 in the others (no load past count).
  alignas(32) double bv[3][4] = {}, lv[4] = {};
  for (int l = 0; l < used; ++l) {
    bv[0][l] = bx[lane0 + l];
    bv[1][l] = by[lane0 + l];
    bv[2][l] = bz[lane0 + l];
    lv[l] = len[lane0 + l];
  }
  const __m256d lanes =
      _mm256_castsi256_pd(_mm256_cmpgt_epi64(_mm256_set1_epi64x(used), _mm256_setr_epi64x(0, 1, 2, 3)));
  const double ov[3] = {a_g.x(), a_g.y(), a_g.z()};
  __m256d o[3], d[3];
  const __m256d L = _mm256_load_pd(lv);
  __m256d ok = land(lanes, finite4(L));
  for (int a = 0; a < 3; ++a) {
    o[a] = _mm256_set1_pd(ov[a]);
    const __m256d b = _mm256_load_pd(bv[a]);
    ok = land(ok, finite4(b));
    d[a] = land(ok, _mm256_sub_pd(land(ok, b), o[a]));
  }
  for (int a = 0; a < 3; ++a) ok = land(ok, finite4(d[a]));
  for (int a = 0; a < 3; ++a) d[a] = land(ok, d[a]);

  // Clip to the box.
  __m256d t0 = zero, t1 = one, ea = minus_one, inv[3], na[3], par[3];
  for (int a = 0; a < 3; ++a) {
    na[a] = _mm256_set1_pd(static_cast<double>(n[a]));
    par[a] = _mm256_cmp_pd(d[a], zero, _CMP_EQ_OQ);
    const bool inside = ov[a] >= 0.0 && ov[a] < static_cast<double>(n[a]);
    if (!inside) ok = _mm256_andnot_pd(par[a], ok);
    const __m256d up = lnot(par[a]);
    inv[a] = land(up, _mm256_div_pd(one, sel(up, one, d[a])));
    const __m256d ta = _mm256_mul_pd(_mm256_sub_pd(zero, o[a]), inv[a]);
    const __m256d tb = _mm256_mul_pd(_mm256_sub_pd(na[a], o[a]), inv[a]);
    const __m256d sw = _mm256_cmp_pd(ta, tb, _CMP_GT_OQ);
    const __m256d lo = sel(sw, ta, tb), hi = sel(sw, tb, ta);
    const __m256d g = land(up, _mm256_cmp_pd(lo, t0, _CMP_GT_OQ));
    t0 = sel(g, t0, lo);
    ea = sel(g, ea, _mm256_set1_pd(static_cast<double>(a)));
    const __m256d m = land(up, lt(hi, t1));
    t1 = sel(m, t1, hi);
  }
  ok = land(ok, lt(t0, t1));
  if (_mm256_movemask_pd(ok) == 0) return 0;

  // Entry point in double-double (as setup_ray).
  const __m256d has_entry = land(ok, _mm256_cmp_pd(ea, zero, _CMP_GE_OQ));
  __m256d is_e[3];
  __m256d oE = o[0], dE = d[0], nE = na[0];
  for (int a = 0; a < 3; ++a) {
    is_e[a] = land(has_entry, _mm256_cmp_pd(ea, _mm256_set1_pd(static_cast<double>(a)), _CMP_EQ_OQ));
    oE = sel(is_e[a], oE, o[a]);
    dE = sel(is_e[a], dE, d[a]);
    nE = sel(is_e[a], nE, na[a]);
  }
  const __m256d P = sel(_mm256_cmp_pd(dE, zero, _CMP_GT_OQ), nE, zero);
  const __m256d neg_oE = _mm256_xor_pd(oE, sign);
  const __m256d nh = _mm256_add_pd(P, neg_oE);
  const __m256d nbb = _mm256_sub_pd(nh, P);
  const __m256d nl = _mm256_add_pd(_mm256_sub_pd(P, _mm256_sub_pd(nh, nbb)), _mm256_sub_pd(neg_oE, nbb));
  const __m256d dEs = sel(has_entry, one, dE);  // 1 in lanes without an entry face (then masked to 0)
  const __m256d th = land(has_entry, _mm256_div_pd(nh, dEs));
  const __m256d tl = land(has_entry, _mm256_div_pd(_mm256_add_pd(_mm256_fnmadd_pd(th, dE, nh), nl), dEs));
  __m256d e[3];
  for (int a = 0; a < 3; ++a) {
    const __m256d ph = _mm256_mul_pd(th, d[a]);
    const __m256d pl = _mm256_add_pd(_mm256_fmsub_pd(th, d[a], ph), _mm256_mul_pd(tl, d[a]));
    const __m256d sh = _mm256_add_pd(o[a], ph);
    const __m256d bb = _mm256_sub_pd(sh, o[a]);
    const __m256d sl = _mm256_add_pd(_mm256_sub_pd(o[a], _mm256_sub_pd(sh, bb)), _mm256_sub_pd(ph, bb));
    e[a] = sel(_mm256_andnot_pd(par[a], has_entry), o[a], _mm256_add_pd(sh, _mm256_add_pd(sl, pl)));
    e[a] = sel(is_e[a], e[a], P);
  }
  __m256d T = _mm256_sub_pd(one, t0);
  for (int a = 0; a < 3; ++a) {
    const __m256d face = sel(_mm256_cmp_pd(d[a], zero, _CMP_GT_OQ), zero, na[a]);
    const __m256d c = _mm256_mul_pd(_mm256_sub_pd(face, e[a]), inv[a]);
    T = sel(_mm256_andnot_pd(par[a], lt(c, T)), T, c);
  }
  ok = land(ok, _mm256_cmp_pd(T, zero, _CMP_GT_OQ));
  if (_mm256_movemask_pd(ok) == 0) return 0;

  // Entry voxel, first crossings and counts (as setup_ray).
  __m256d idx[3];
  for (int a = 0; a < 3; ++a) {
    const __m256d up = _mm256_andnot_pd(par[a], ok);
    const __m256d pos = _mm256_cmp_pd(d[a], zero, _CMP_GT_OQ);
    const __m256d hi1 = _mm256_add_pd(na[a], one), top = _mm256_sub_pd(na[a], one);
    const __m256d i = clamp4(floor4(clamp4(e[a], minus_one, hi1)), zero, top);
    idx[a] = sel(up, floor4(o[a]), i);
    const __m256d first =
        sel(up, inf, _mm256_mul_pd(_mm256_sub_pd(sel(pos, i, _mm256_add_pd(i, one)), e[a]), inv[a]));
    const __m256d dt = land(up, _mm256_andnot_pd(sign, inv[a]));
    const __m256d last =
        clamp4(floor4(clamp4(_mm256_add_pd(e[a], _mm256_mul_pd(T, d[a])), minus_one, hi1)), zero, top);
    const __m256d room = sel(pos, i, _mm256_sub_pd(top, i));
    __m256d c = clamp4(sel(pos, _mm256_sub_pd(i, last), _mm256_sub_pd(last, i)), zero, room);
    for (;;) {
      const __m256d cm1 = _mm256_sub_pd(c, one);
      const __m256d dec = land(land(up, _mm256_cmp_pd(c, zero, _CMP_GT_OQ)),
                               lnot(lt(_mm256_add_pd(first, _mm256_mul_pd(cm1, dt)), T)));
      if (_mm256_movemask_pd(dec) == 0) break;
      c = sel(dec, c, cm1);
    }
    for (;;) {
      const __m256d inc = land(land(up, lt(c, room)), lt(_mm256_add_pd(first, _mm256_mul_pd(c, dt)), T));
      if (_mm256_movemask_pd(inc) == 0) break;
      c = sel(inc, c, _mm256_add_pd(c, one));
    }
    const double stride = static_cast<double>(a == 0 ? 1 : (a == 1 ? n[0] : n[0] * n[1]));
    _mm256_store_pd(ax.first[a] + lane0, first);
    _mm256_store_pd(ax.dt[a] + lane0, dt);
    _mm256_store_pd(ax.cnt[a] + lane0, land(up, c));
    _mm256_store_pd(ax.dl[a] + lane0, land(up, sel(pos, _mm256_set1_pd(-stride), _mm256_set1_pd(stride))));
    _mm256_store_pd(p.e[a] + lane0, e[a]);
    _mm256_store_pd(p.d[a] + lane0, d[a]);
    _mm256_store_pd(p.inv[a] + lane0, inv[a]);
  }
  const __m256d lin =
      _mm256_add_pd(idx[0], _mm256_mul_pd(na[0], _mm256_add_pd(idx[1], _mm256_mul_pd(na[1], idx[2]))));
  _mm256_store_pd(ax.lin + lane0, land(ok, lin));
  _mm256_store_pd(T_out + lane0, T);
  alignas(32) double cnt_sum[4];
  _mm256_store_pd(cnt_sum, _mm256_add_pd(_mm256_add_pd(_mm256_add_pd(_mm256_load_pd(ax.cnt[0] + lane0),
                                                                     _mm256_load_pd(ax.cnt[1] + lane0)),
                                                       _mm256_load_pd(ax.cnt[2] + lane0)),
                                         one));
  for (int l = 0; l < 4; ++l) steps[lane0 + l] = cnt_sum[l];

  // Major axis per lane.
  const __m256d ad0 = _mm256_andnot_pd(sign, d[0]), ad1 = _mm256_andnot_pd(sign, d[1]),
                ad2 = _mm256_andnot_pd(sign, d[2]);
  const int m0 =
      _mm256_movemask_pd(land(_mm256_cmp_pd(ad0, ad1, _CMP_GE_OQ), _mm256_cmp_pd(ad0, ad2, _CMP_GE_OQ)));
  const int m1 = ~m0 & _mm256_movemask_pd(_mm256_cmp_pd(ad1, ad2, _CMP_GE_OQ));
  const int hit = _mm256_movemask_pd(ok);
  for (int l = 0; l < 4; ++l) major[lane0 + l] = (m0 >> l) & 1 ? 0 : ((m1 >> l) & 1 ? 1 : 2);
  return static_cast<unsigned>(hit) << lane0;
}

// setup_packet with AVX2: both halves, then the packet in the hit lanes' common axis order
// (*major = -1 when they disagree).
unsigned setup_packet_avx2(const int64_t n[3], const Eigen::Vector3d& a_g, const double* bx, const double* by,
                           const double* bz, const double* len, int count, Packet& p, int* major,
                           double* steps, double* T_out) {
  *major = -1;
  if (!(std::isfinite(a_g.x()) && std::isfinite(a_g.y()) && std::isfinite(a_g.z()))) return 0;
  AxisLanes ax;
  int majors[kLanes];
  const unsigned hit = setup_half_avx2(n, a_g, bx, by, bz, len, 0, count, p, ax, majors, steps, T_out) |
                       setup_half_avx2(n, a_g, bx, by, bz, len, 4, count, p, ax, majors, steps, T_out);
  if (hit == 0) return 0;
  int M = -1;
  for (int l = 0; l < kLanes; ++l) {
    if (!((hit >> l) & 1u)) continue;
    if (M < 0) M = majors[l];
    if (majors[l] != M) return hit;
  }
  *major = M;
  const int A = kAxisOrder[M][0], B = kAxisOrder[M][1], C = kAxisOrder[M][2];
  for (int l = 0; l < kLanes; ++l) {
    if (!((hit >> l) & 1u)) {
      empty_lane(p, l);
      continue;
    }
    p.fa[l] = ax.first[A][l];
    p.fb[l] = ax.first[B][l];
    p.fc[l] = ax.first[C][l];
    p.da[l] = ax.dt[A][l];
    p.db[l] = ax.dt[B][l];
    p.dc[l] = ax.dt[C][l];
    p.T[l] = T_out[l];
    p.na[l] = ax.cnt[A][l];
    p.nb[l] = ax.cnt[B][l];
    p.nc[l] = ax.cnt[C][l];
    p.m0[l] = 0.0;
    p.m1[l] = p.na[l];
    p.kb[l] = p.kc[l] = 0.0;
    p.lin[l] = static_cast<int32_t>(ax.lin[l]);
    p.la[l] = static_cast<int32_t>(ax.dl[A][l]);
    p.lb[l] = static_cast<int32_t>(ax.dl[B][l]);
    p.lc[l] = static_cast<int32_t>(ax.dl[C][l]);
  }
  return hit;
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
  const int A = kAxisOrder[M][0], B = kAxisOrder[M][1], C = kAxisOrder[M][2];
  _mm512_store_pd(p.fa, _mm512_maskz_mov_pd(ok, first[A]));
  _mm512_store_pd(p.fb, _mm512_maskz_mov_pd(ok, first[B]));
  _mm512_store_pd(p.fc, _mm512_maskz_mov_pd(ok, first[C]));
  _mm512_store_pd(p.da, dt[A]);
  _mm512_store_pd(p.db, dt[B]);
  _mm512_store_pd(p.dc, dt[C]);
  _mm512_store_pd(p.T, _mm512_maskz_mov_pd(ok, T));
  _mm512_store_pd(p.na, _mm512_mask_blend_pd(ok, minus_one, cnt[A]));
  _mm512_store_pd(p.m0, zero);
  _mm512_store_pd(p.m1, _mm512_mask_blend_pd(ok, minus_one, cnt[A]));
  _mm512_store_pd(p.kb, zero);
  _mm512_store_pd(p.kc, zero);
  for (int a = 0; a < 3; ++a) {
    _mm512_store_pd(p.e[a], e[a]);
    _mm512_store_pd(p.d[a], d[a]);
    _mm512_store_pd(p.inv[a], inv[a]);
  }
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

bool cpu_has_avx2() {
  __builtin_cpu_init();
  return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
}
#endif

}  // namespace

RayIntegral ExactCaster::integrate_grid(const Eigen::Vector3d& a_g, const Eigen::Vector3d& b_g,
                                        double length_w_mm) const {
  RayIntegral out;
  const int64_t n[3] = {mu_.dims[0], mu_.dims[1], mu_.dims[2]};
  RaySetup r;
  if (!setup_ray(n, a_g, b_g, length_w_mm, &r)) return out;
  const SlabRange g = skip_ ? skip_range(BrickField{{bricks_[0], bricks_[1], bricks_[2]}, occupied_.data()},
                                         slab_ray(r), r.e, r.d, r.inv_d)
                            : whole_ray(static_cast<double>(r.w.count[r.major]));
  out.U = traverse_ray(mu_.data.data(), r, g, &out.general) * length_w_mm;
  out.L_mm = r.T * length_w_mm;
  out.steps = r.w.count[0] + r.w.count[1] + r.w.count[2] + 1;
  return out;
}

void ExactCaster::integrate_grid_packet(const Eigen::Vector3d& a_g, const Eigen::Vector3d* b_g,
                                        const double* length_w_mm, int count, RayIntegral* out) const {
  DRRLAB_CHECK(count >= 0 && count <= kPacketSize, "packet size");
  for (int l = 0; l < count; ++l) out[l] = RayIntegral{};
  if (count == 0) return;
#if DRRLAB_EXACT_AVX512
  if (path_ != Path::scalar) {
    const int64_t n[3] = {mu_.dims[0], mu_.dims[1], mu_.dims[2]};
    const float* data = mu_.data.data();
    const BrickField field{{bricks_[0], bricks_[1], bricks_[2]}, occupied_.data()};
    alignas(64) double steps[kLanes], T[kLanes], sum[kLanes];
    Packet p;
    int major = -1;
    unsigned hit = 0;
    if (path_ == Path::avx512) {
      alignas(64) double bx[kLanes], by[kLanes], bz[kLanes], len[kLanes];
      for (int l = 0; l < count; ++l) {
        bx[l] = b_g[l].x();
        by[l] = b_g[l].y();
        bz[l] = b_g[l].z();
        len[l] = length_w_mm[l];
      }
      hit = setup_packet(n, a_g, bx, by, bz, len, count, p, &major, steps, T);
    } else {
      alignas(64) double bx[kLanes], by[kLanes], bz[kLanes], len[kLanes];
      for (int l = 0; l < count; ++l) {
        bx[l] = b_g[l].x();
        by[l] = b_g[l].y();
        bz[l] = b_g[l].z();
        len[l] = length_w_mm[l];
      }
      hit = setup_packet_avx2(n, a_g, bx, by, bz, len, count, p, &major, steps, T);
    }
    if (hit == 0) return;
    if (major >= 0) {
      if (skip_) skip_lanes(field, p, hit, major);
      unsigned bad = 0;
      if (path_ == Path::avx512)
        slab_traverse_packet(data, p, sum, &bad);
      else
        slab_traverse_packet_avx2(data, p, sum, &bad);
      for (int l = 0; l < count; ++l) {
        if (!((hit >> l) & 1u)) continue;
        if ((bad >> l) & 1u) {  // the general loop, from the one-ray path (identical)
          out[l] = integrate_grid(a_g, b_g[l], length_w_mm[l]);
          continue;
        }
        out[l].U = sum[l] * length_w_mm[l];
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

void ExactCaster::set_skip_empty(bool enable) {
  if (enable) build_bricks();
  skip_ = enable;
}

void ExactCaster::build_bricks() {
  if (!occupied_.empty()) return;
  // Bricks: kBrick^3 voxels, grown by one voxel on each side; empty when every voxel is 0.
  const int64_t n[3] = {mu_.dims[0], mu_.dims[1], mu_.dims[2]};
  for (int a = 0; a < 3; ++a) bricks_[a] = (n[a] + kBrick - 1) / kBrick;
  const int64_t bx = bricks_[0], by = bricks_[1], bz = bricks_[2];
  occupied_.assign(static_cast<size_t>(bx * by * bz), 0);
  const float* data = mu_.data.data();
  tbb::parallel_for(tbb::blocked_range<int64_t>(0, by * bz), [&](const tbb::blocked_range<int64_t>& range) {
    for (int64_t row = range.begin(); row < range.end(); ++row) {
      const int64_t j = row % by, k = row / by;
      const int64_t y0 = std::max<int64_t>(0, j * kBrick - 1), y1 = std::min(n[1], (j + 1) * kBrick + 1);
      const int64_t z0 = std::max<int64_t>(0, k * kBrick - 1), z1 = std::min(n[2], (k + 1) * kBrick + 1);
      for (int64_t i = 0; i < bx; ++i) {
        const int64_t x0 = std::max<int64_t>(0, i * kBrick - 1), x1 = std::min(n[0], (i + 1) * kBrick + 1);
        bool any = false;
        for (int64_t z = z0; z < z1 && !any; ++z)
          for (int64_t y = y0; y < y1 && !any; ++y) {
            const float* v = data + n[0] * (y + n[1] * z);
            for (int64_t x = x0; x < x1; ++x) any |= !(v[x] == 0.0f);  // NaN is not 0
          }
        occupied_[static_cast<size_t>(i + bx * row)] = any ? 0 : 255;
      }
    }
  });
  // Chessboard distance to the nearest non-empty brick (0 for those), capped at 255: the two raster
  // passes of the 26-neighbour chamfer, which is exact for this metric.
  auto at = [&](int64_t i, int64_t j, int64_t k) -> uint8_t& {
    return occupied_[static_cast<size_t>(i + bx * (j + by * k))];
  };
  for (int pass = 0; pass < 2; ++pass) {
    const int64_t s = pass == 0 ? 1 : -1;
    for (int64_t kk = 0; kk < bz; ++kk)
      for (int64_t jj = 0; jj < by; ++jj)
        for (int64_t ii = 0; ii < bx; ++ii) {
          const int64_t i = pass == 0 ? ii : bx - 1 - ii, j = pass == 0 ? jj : by - 1 - jj,
                        k = pass == 0 ? kk : bz - 1 - kk;
          uint8_t& v = at(i, j, k);
          if (v == 0) continue;
          int best = v;
          // The 13 neighbours that come before (i, j, k) in this pass's raster order.
          for (int64_t dk = -1; dk <= 0; ++dk)
            for (int64_t dj = -1; dj <= 1; ++dj)
              for (int64_t di = -1; di <= 1; ++di) {
                if (dk == 0 && (dj > 0 || (dj == 0 && di >= 0))) continue;
                const int64_t ni = i + s * di, nj = j + s * dj, nk = k + s * dk;
                if (ni < 0 || nj < 0 || nk < 0 || ni >= bx || nj >= by || nk >= bz) continue;
                best = std::min(best, at(ni, nj, nk) + 1);
              }
          v = static_cast<uint8_t>(std::min(best, 255));
        }
  }
}

double ExactCaster::empty_brick_fraction() const {
  if (occupied_.empty()) return 0.0;
  const auto empty = std::count_if(occupied_.begin(), occupied_.end(), [](uint8_t v) { return v > 0; });
  return static_cast<double>(empty) / static_cast<double>(occupied_.size());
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
