#include "reference/trilinear.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <string>

#include "core/error.h"
#include "core/numerics.h"

namespace drrlab {

namespace {

constexpr double kInf = std::numeric_limits<double>::infinity();
// Gauss-Legendre nodes on [-1, 1] are +-1/sqrt(3); both weights are 1 (exact for cubics).
constexpr double kGaussNode = 0.57735026918962576450914878050195746;
// Direction components below this (cells per unit t) are treated as exactly 0 (trilinear.h).
constexpr double kTinyDirection = 1e-290;
// Pose parameters: 6 (euler) or 7 (quaternion).
constexpr int kMaxParameters = 7;

// What is accumulated along one ray, in the cell frame, with tau the parameter measured
// from the entry point: U = integral F dtau, g0 = integral grad F dtau, g1 = integral tau
// grad F dtau (the moments of trilinear.h, "Derivatives").
struct Moments {
  double U = 0.0;
  double g0[3] = {0.0, 0.0, 0.0};
  double g1[3] = {0.0, 0.0, 0.0};
};

// The eight corners of one cell, arranged for interpolation: the four corners at the
// lower x and their differences along x (shared by the value, the gradient and both
// Gauss points of a segment).
struct Corners {
  double c00, c10, c01, c11;  // corners (x0, y0 + a, z0 + b) as c_ab
  double e00, e10, e01, e11;  // corner (x0 + 1, ...) minus corner (x0, ...)
};

inline Corners load_corners(const float* P, int64_t lin, int64_t sy, int64_t sz) {
  Corners k;
  const float* p = P + lin;
  k.c00 = static_cast<double>(p[0]);
  k.c10 = static_cast<double>(p[sy]);
  k.c01 = static_cast<double>(p[sz]);
  k.c11 = static_cast<double>(p[sy + sz]);
  k.e00 = static_cast<double>(p[1]) - k.c00;
  k.e10 = static_cast<double>(p[sy + 1]) - k.c10;
  k.e01 = static_cast<double>(p[sz + 1]) - k.c01;
  k.e11 = static_cast<double>(p[sy + sz + 1]) - k.c11;
  return k;
}

// The trilinear value at local coordinates (fx, fy, fz) of the cell and, with kGrad, its
// gradient in cell units: interpolate along x, then y, then z; the gradient reuses the
// partial interpolants (d/dz is the last difference, d/dy the z-interpolated y
// difference, d/dx the bilinear interpolation of the x differences).
template <bool kGrad>
inline double interpolate(const Corners& k, double fx, double fy, double fz, double g[3]) {
  const double a00 = k.c00 + fx * k.e00, a10 = k.c10 + fx * k.e10;
  const double a01 = k.c01 + fx * k.e01, a11 = k.c11 + fx * k.e11;
  const double y0 = a10 - a00, y1 = a11 - a01;
  const double b0 = a00 + fy * y0, b1 = a01 + fy * y1;
  const double z = b1 - b0;
  if constexpr (kGrad) {
    const double x0 = k.e00 + fy * (k.e10 - k.e00), x1 = k.e01 + fy * (k.e11 - k.e01);
    g[0] = x0 + fz * (x1 - x0);
    g[1] = y0 + fz * (y1 - y0);
    g[2] = z;
  }
  return b0 + fz * z;
}

// The exact integral over [ta, tb] of one cell by 2-point Gauss-Legendre: the field along
// the line is a cubic in tau, the gradient times tau too. q is the entry point minus the
// cell's lower corner, so the local coordinates at tau are q + tau d.
template <bool kGrad>
inline void gauss_segment(const Corners& k, const double q[3], const double d[3], double ta, double tb,
                          Moments& s) {
  const double h = 0.5 * (tb - ta);
  const double mid = 0.5 * (ta + tb);
  const double off = h * kGaussNode;
  const double t1 = mid - off, t2 = mid + off;
  double g1[3], g2[3];
  const double F1 = interpolate<kGrad>(k, q[0] + t1 * d[0], q[1] + t1 * d[1], q[2] + t1 * d[2], g1);
  const double F2 = interpolate<kGrad>(k, q[0] + t2 * d[0], q[1] + t2 * d[1], q[2] + t2 * d[2], g2);
  s.U += h * (F1 + F2);
  if constexpr (kGrad) {
    for (int a = 0; a < 3; ++a) {
      s.g0[a] += h * (g1[a] + g2[a]);
      s.g1[a] += h * (t1 * g1[a] + t2 * g2[a]);
    }
  }
}

// A segment clipped to the open support box (0, n+1)^3 of the cell frame and re-origined
// at its entry point.
struct Clipped {
  double e[3];      // entry point (cell frame)
  double d[3];      // direction per unit t (tiny components zeroed)
  double inv_d[3];  // 1 / d (0 where d = 0)
  double t0;        // entry parameter on the original segment [0, 1]
  double T;         // parameter length inside the box
};

// Mirrors ExactCaster::integrate_grid's clipping (slab method, entry point in long
// double, exit recomputed from the faces in the new origin), with two differences: the
// box has n + 1 cells per axis, and it is open (a ray in a bounding face misses, see
// trilinear.h). Returns false for a miss or a non-finite ray.
bool clip_to_support(const Eigen::Vector3d& a_c, const Eigen::Vector3d& b_c, const std::array<int64_t, 3>& n,
                     Clipped& c) {
  const double o[3] = {a_c.x(), a_c.y(), a_c.z()};
  double* d = c.d;
  d[0] = b_c.x() - a_c.x(), d[1] = b_c.y() - a_c.y(), d[2] = b_c.z() - a_c.z();
  if (!(std::isfinite(o[0]) && std::isfinite(o[1]) && std::isfinite(o[2]) && std::isfinite(d[0]) &&
        std::isfinite(d[1]) && std::isfinite(d[2])))
    return false;
  double t0 = 0.0, t1 = 1.0;
  int entry_axis = -1;
  for (int a = 0; a < 3; ++a) {
    const double m = static_cast<double>(n[a] + 1);
    if (std::abs(d[a]) < kTinyDirection) d[a] = 0.0;
    if (d[a] == 0.0) {
      if (!(o[a] > 0.0 && o[a] < m)) return false;  // parallel and outside or in a bounding face
      c.inv_d[a] = 0.0;
    } else {
      c.inv_d[a] = 1.0 / d[a];
      double ta = (0.0 - o[a]) * c.inv_d[a], tb = (m - o[a]) * c.inv_d[a];
      if (ta > tb) std::swap(ta, tb);
      if (ta > t0) t0 = ta, entry_axis = a;
      t1 = std::min(t1, tb);
    }
  }
  if (!(t0 < t1)) return false;
  // Entry point in long double (once per ray): o + t0 d in double would carry the
  // rounding of |o| (the source is far away) into every crossing of shallow axes.
  long double t0_l = 0.0L;
  if (entry_axis >= 0)
    t0_l = ((d[entry_axis] > 0 ? 0.0L : static_cast<long double>(n[entry_axis] + 1)) - o[entry_axis]) /
           static_cast<long double>(d[entry_axis]);
  for (int a = 0; a < 3; ++a)
    c.e[a] =
        d[a] == 0.0
            ? o[a]
            : static_cast<double>(static_cast<long double>(o[a]) + t0_l * static_cast<long double>(d[a]));
  if (entry_axis >= 0) c.e[entry_axis] = d[entry_axis] > 0 ? 0.0 : static_cast<double>(n[entry_axis] + 1);
  double T = 1.0 - t0;
  for (int a = 0; a < 3; ++a)
    if (d[a] != 0.0)
      T = std::min(T, ((d[a] > 0 ? static_cast<double>(n[a] + 1) : 0.0) - c.e[a]) * c.inv_d[a]);
  if (!(T > 0.0)) return false;
  c.t0 = t0;
  c.T = T;
  return true;
}

// Per-ray traversal state of the dual grid, indexed by axis (as the exact caster's Walk):
// the k-th crossing along an axis is at tau = first + k * dt, computed from its index.
struct Walk {
  int64_t lin;       // padded linear index of the current cell's lower corner
  int64_t dl[3];     // linear index step along each axis
  int64_t count[3];  // crossings along each axis before T
  double first[3];   // parameter of the first crossing along each axis
  double dt[3];      // parameter step between crossings along each axis
  double q[3];       // entry point minus the current cell's lower corner
  double step[3];    // +1 or -1 (0 for a parallel axis): how q changes per crossing, negated
};

inline double crossing(const Walk& w, int a, int64_t k) {
  return w.first[a] + static_cast<double>(k) * w.dt[a];
}

// The major-axis loop of the exact caster (exact_caster.cpp, traverse()), with the
// per-cell work of a Gauss segment instead of one multiply-add: A is the axis of largest
// |d|, the loop runs over its crossings and handles those of B and C in between. Ties give
// zero-length segments (h = 0), which add exactly 0. Returns the cell segments visited.
template <int A, int B, int C, bool kGrad>
int64_t traverse(const float* P, int64_t sy, int64_t sz, const Walk& w, const double d[3], double T,
                 Moments& s) {
  int64_t lin = w.lin;
  double q[3] = {w.q[0], w.q[1], w.q[2]};
  const int64_t na = w.count[A], nb = w.count[B], nc = w.count[C];
  int64_t kb = 0, kc = 0;
  double t = 0.0;
  double tb = nb ? std::max(t, w.first[B]) : kInf;
  double tc = nc ? std::max(t, w.first[C]) : kInf;
  const double fa = w.first[A], fb = w.first[B], fc = w.first[C];
  const double da = w.dt[A], db = w.dt[B], dc = w.dt[C];
  const int64_t la = w.dl[A], lb = w.dl[B], lc = w.dl[C];
  const double sa = w.step[A], sb = w.step[B], sc = w.step[C];
  auto segment = [&](double t_end) {
    gauss_segment<kGrad>(load_corners(P, lin, sy, sz), q, d, t, t_end, s);
    t = t_end;
  };
  auto minor_until = [&](double t_limit) {
    while (std::min(tb, tc) < t_limit) {
      if (tb <= tc) {
        segment(tb);
        lin += lb;
        q[B] -= sb;
        tb = ++kb < nb ? fb + static_cast<double>(kb) * db : kInf;
      } else {
        segment(tc);
        lin += lc;
        q[C] -= sc;
        tc = ++kc < nc ? fc + static_cast<double>(kc) * dc : kInf;
      }
    }
  };
  // Only the first A crossing can round to before t = 0 (the entry point).
  for (int64_t k = 0; k < na; ++k) {
    const double ta = k == 0 ? std::max(t, fa) : fa + static_cast<double>(k) * da;
    minor_until(ta);
    segment(ta);
    lin += la;
    q[A] -= sa;
  }
  minor_until(kInf);
  if (T > t) segment(T);
  return na + nb + nc + 1;
}

// Cell walk of one clipped ray; the counts are computed and clamped exactly as in the
// exact caster, so the loop needs no index range test and runs at most
// (n0 + 1) + (n1 + 1) + (n2 + 1) + 1 times.
template <bool kGrad>
int64_t integrate_cells(const TrilinearField& field, const Clipped& c, Moments& s) {
  const auto& n = field.dims();
  const int64_t strides[3] = {1, field.stride_y(), field.stride_z()};
  Walk w;
  int64_t idx[3];
  for (int a = 0; a < 3; ++a) {
    const int64_t m = n[a] + 1;  // cells along this axis
    const double md = static_cast<double>(m);
    if (c.d[a] == 0.0) {
      idx[a] = std::clamp<int64_t>(floor_small(c.e[a]), 0, m - 1);  // + side of a cell face
      w.dl[a] = 0;
      w.count[a] = 0;
      w.first[a] = kInf;
      w.dt[a] = 0.0;
      w.step[a] = 0.0;
      w.q[a] = c.e[a] - static_cast<double>(idx[a]);
      continue;
    }
    const int64_t sgn = c.d[a] > 0 ? 1 : -1;
    const int64_t i = std::clamp<int64_t>(floor_small(std::clamp(c.e[a], -1.0, md + 1.0)), 0, m - 1);
    idx[a] = i;
    w.dl[a] = sgn * strides[a];
    w.step[a] = static_cast<double>(sgn);
    w.q[a] = c.e[a] - static_cast<double>(i);
    w.first[a] = (static_cast<double>(sgn > 0 ? i + 1 : i) - c.e[a]) * c.inv_d[a];
    w.dt[a] = std::abs(c.inv_d[a]);
    const int64_t last =
        std::clamp<int64_t>(floor_small(std::clamp(c.e[a] + c.T * c.d[a], -1.0, md + 1.0)), 0, m - 1);
    const int64_t room = sgn > 0 ? m - 1 - i : i;
    int64_t k = std::clamp<int64_t>(sgn > 0 ? last - i : i - last, 0, room);
    while (k > 0 && !(crossing(w, a, k - 1) < c.T)) --k;
    while (k < room && crossing(w, a, k) < c.T) ++k;
    w.count[a] = k;
  }
  w.lin = idx[0] + strides[1] * idx[1] + strides[2] * idx[2];
  const float* P = field.padded();
  const double ad[3] = {std::abs(c.d[0]), std::abs(c.d[1]), std::abs(c.d[2])};
  const int64_t sy = strides[1], sz = strides[2];
  if (ad[0] >= ad[1] && ad[0] >= ad[2]) return traverse<0, 1, 2, kGrad>(P, sy, sz, w, c.d, c.T, s);
  if (ad[1] >= ad[2]) return traverse<1, 0, 2, kGrad>(P, sy, sz, w, c.d, c.T, s);
  return traverse<2, 0, 1, kGrad>(P, sy, sz, w, c.d, c.T, s);
}

// Midpoint samples of one clipped ray (trilinear.h, "Fixed-step sampler").
template <bool kGrad>
int64_t sample_ray(const TrilinearField& field, const Clipped& c, double length_w_mm, double step_mm,
                   int64_t max_samples, Moments& s) {
  const auto& n = field.dims();
  const double dt = step_mm / length_w_mm;  // parameter per step
  // A final sliver shorter than 1e-9 steps (rounding of T / dt) joins the last step.
  const double steps = std::ceil(c.T / dt - 1e-9);
  const int64_t count = std::clamp<int64_t>(static_cast<int64_t>(std::min(steps, 9e18)), 1, max_samples);
  const float* P = field.padded();
  const int64_t sy = field.stride_y(), sz = field.stride_z();
  const double hi[3] = {static_cast<double>(n[0]), static_cast<double>(n[1]), static_cast<double>(n[2])};
  for (int64_t k = 0; k < count; ++k) {
    const double ta = static_cast<double>(k) * dt;
    const double w = k + 1 < count ? dt : std::max(0.0, c.T - ta);
    const double tm = ta + 0.5 * w;
    double f[3];
    int64_t lin = 0;
    for (int a = 0; a < 3; ++a) {
      const double p = c.e[a] + tm * c.d[a];
      // Cells 0..n; the clamps only catch rounding at the box faces.
      const int64_t cell =
          std::clamp<int64_t>(floor_small(std::clamp(p, -1.0, hi[a] + 2.0)), 0, static_cast<int64_t>(hi[a]));
      f[a] = p - static_cast<double>(cell);
      lin += cell * (a == 0 ? 1 : (a == 1 ? sy : sz));
    }
    double g[3];
    const double F = interpolate<kGrad>(load_corners(P, lin, sy, sz), f[0], f[1], f[2], g);
    s.U += w * F;
    if constexpr (kGrad) {
      for (int a = 0; a < 3; ++a) {
        s.g0[a] += w * g[a];
        s.g1[a] += w * tm * g[a];
      }
    }
  }
  return count;
}

// One ray's channels, before they are written to an image or a TrilinearRay.
struct RayOut {
  double U = 0.0;
  double L_mm = 0.0;
  int64_t steps = 0;
  double dU[kMaxParameters] = {};
};

// dU/dgamma_n = |b - a| (g0 . A (dR[n] (p_e - c) + dt[n]) + g1 . A dR[n] (b - a)), with
// p_e the world entry point (trilinear.h, "Derivatives").
void finish(const Moments& s, const Clipped& c, const TrilinearField::Frame& fr, const Eigen::Vector3d& a_w,
            const Eigen::Vector3d& b_w, double length_w_mm, bool derivatives, RayOut& out) {
  out.U = s.U * length_w_mm;
  out.L_mm = c.T * length_w_mm;
  if (!derivatives) return;
  const Eigen::Vector3d delta_w = b_w - a_w;
  const Eigen::Vector3d arm_w = a_w + c.t0 * delta_w - fr.center_w_mm;
  const Eigen::Vector3d g0(s.g0[0], s.g0[1], s.g0[2]), g1(s.g1[0], s.g1[1], s.g1[2]);
  for (size_t p = 0; p < fr.M.size(); ++p)
    out.dU[p] = length_w_mm * (g0.dot(fr.M[p] * arm_w + fr.m[p]) + g1.dot(fr.M[p] * delta_w));
}

// The shared render loop: channels U, L, dU/d*, 8 x 64 tiles, one ray per pixel.
// Into `image`, reusing its buffers when it already holds these channels (Image::reset; every
// pixel is written).
template <typename RayFn>
void render_image(const Imager& imager, const Pose& pose, const RenderRequest& request, RenderStats* stats,
                  const RayFn& ray, Image& image) {
  const std::vector<std::string> params = pose.parameter_names();
  image.reset(imager.cols, imager.rows, render_channel_names(request, pose));
  std::vector<double>* U = request.want_U ? image.find("U") : nullptr;
  std::vector<double>* L = request.want_L ? image.find("L") : nullptr;
  std::vector<std::vector<double>*> dU;
  if (request.derivatives)
    for (const auto& name : params) dU.push_back(image.find("dU/d" + name));
  const int cols = imager.cols;
  for_each_tile(imager.rows, cols, request, stats, [&](const auto& rows, const auto& tile_cols) {
    int64_t steps = 0;
    for (int r = rows.begin(); r < rows.end(); ++r)
      for (int c = tile_cols.begin(); c < tile_cols.end(); ++c) {
        const RayOut out = ray(imager.pixel_center_w(c, r));
        const size_t n = static_cast<size_t>(r) * cols + c;
        if (U) (*U)[n] = out.U;
        if (L) (*L)[n] = out.L_mm;
        for (size_t p = 0; p < dU.size(); ++p) (*dU[p])[n] = out.dU[p];
        steps += out.steps;
      }
    return steps;
  });
}

// Component-wise (Eigen's allFinite() computes x - x, which raises FE_INVALID on inf).
inline bool finite(const Eigen::Vector3d& v) {
  return std::isfinite(v.x()) && std::isfinite(v.y()) && std::isfinite(v.z());
}

TrilinearRay to_ray(const RayOut& out, size_t parameters, bool derivatives) {
  TrilinearRay r;
  r.U = out.U;
  r.L_mm = out.L_mm;
  r.steps = out.steps;
  if (derivatives) r.dU.assign(out.dU, out.dU + parameters);
  return r;
}

}  // namespace

// ---------------------------------------------------------------------------------
// TrilinearField
// ---------------------------------------------------------------------------------

TrilinearField::TrilinearField(const Volume& mu) : dims_(mu.dims) {
  DRRLAB_CHECK(mu.voxel_count() > 0 && static_cast<int64_t>(mu.data.size()) == mu.voxel_count(),
               "volume data does not match its dims");
  const int64_t px = dims_[0] + 2, py = dims_[1] + 2, pz = dims_[2] + 2;
  padded_.assign(static_cast<size_t>(px * py * pz), 0.0f);
  for (int64_t k = 0; k < dims_[2]; ++k)
    for (int64_t j = 0; j < dims_[1]; ++j) {
      const float* src = mu.data.data() + mu.index(0, j, k);
      std::copy(src, src + dims_[0], padded_.begin() + ((k + 1) * py + (j + 1)) * px + 1);
    }
  T_cell_ct_ = Eigen::Translation3d(1.0, 1.0, 1.0) * mu.T_ijk_ct();
  min_spacing_mm_ = mu.spacing_mm.minCoeff();
  // An upper bound of the support's diagonal (the box [-1, n] spans n + 1 spacings per axis).
  for (int a = 0; a < 3; ++a)
    support_diagonal_mm_ += static_cast<double>(dims_[a] + 1) * mu.spacing_mm[a] * mu.direction.col(a).norm();
}

TrilinearField::Frame TrilinearField::frame(const Pose& pose) const {
  Frame f;
  f.T_cell_w = T_cell_ct_ * pose.T_ct_w();
  const PoseJacobian J = pose_jacobian(pose);
  const Eigen::Matrix3d A = T_cell_ct_.linear();
  for (size_t n = 0; n < J.dR.size(); ++n) {
    f.M.push_back(A * J.dR[n]);
    f.m.push_back(A * J.dt[n]);
  }
  f.center_w_mm = J.center_w_mm;
  return f;
}

// ---------------------------------------------------------------------------------
// TrilinearIntegrator
// ---------------------------------------------------------------------------------

namespace {

// The part every ray shares: finite checks, clipping to the support, the moments
// integrated by `walk` (the exact cell integration or the fixed-step sampler), and the
// final U / L / derivative assembly.
template <typename Walk>
RayOut smooth_ray(const TrilinearField& field, const TrilinearField::Frame& fr, const Eigen::Vector3d& a_c,
                  const Eigen::Vector3d& a_w, const Eigen::Vector3d& b_w, bool derivatives, Walk&& walk) {
  RayOut out;
  // Checked before any arithmetic, so that a non-finite ray raises no FP exception.
  if (!finite(b_w)) return out;
  const double length_w_mm = (b_w - a_w).norm();
  Clipped c;
  if (!std::isfinite(length_w_mm) || !(length_w_mm > 0.0) ||
      !clip_to_support(a_c, fr.T_cell_w * b_w, field.dims(), c))
    return out;
  Moments s;
  out.steps = walk(c, length_w_mm, s);
  finish(s, c, fr, a_w, b_w, length_w_mm, derivatives, out);
  return out;
}

RayOut integrator_ray(const TrilinearField& field, const TrilinearField::Frame& fr,
                      const Eigen::Vector3d& a_c, const Eigen::Vector3d& a_w, const Eigen::Vector3d& b_w,
                      bool derivatives) {
  return smooth_ray(field, fr, a_c, a_w, b_w, derivatives, [&](const Clipped& c, double, Moments& s) {
    return derivatives ? integrate_cells<true>(field, c, s) : integrate_cells<false>(field, c, s);
  });
}

}  // namespace

void TrilinearIntegrator::render_into(const Imager& imager, const Pose& pose, const RenderRequest& request,
                                      Image& out, RenderStats* stats) const {
  const TrilinearField::Frame fr = field_.frame(pose);
  const Eigen::Vector3d a_c = fr.T_cell_w * imager.source_w_mm;
  render_image(
      imager, pose, request, stats,
      [&](const Eigen::Vector3d& p_w) {
        return integrator_ray(field_, fr, a_c, imager.source_w_mm, p_w, request.derivatives);
      },
      out);
}

TrilinearRay TrilinearIntegrator::integrate(const Pose& pose, const Eigen::Vector3d& a_w,
                                            const Eigen::Vector3d& b_w, bool derivatives) const {
  const TrilinearField::Frame fr = field_.frame(pose);
  if (!finite(a_w) || !finite(b_w)) return to_ray(RayOut{}, fr.M.size(), derivatives);
  return to_ray(integrator_ray(field_, fr, fr.T_cell_w * a_w, a_w, b_w, derivatives), fr.M.size(),
                derivatives);
}

// ---------------------------------------------------------------------------------
// FixedStepSampler
// ---------------------------------------------------------------------------------

FixedStepSampler::FixedStepSampler(const Volume& mu, double step_voxels) : field_(mu) {
  if (!(step_voxels > 0.0) || !std::isfinite(step_voxels))
    fail("render.step_voxels", "must be finite and > 0 (got " + std::to_string(step_voxels) + ")");
  step_mm_ = step_voxels * field_.min_spacing_mm();
  const double bound = std::ceil(field_.support_diagonal_mm() / step_mm_) + 2.0;
  if (!(bound < 1e12))
    fail("render.step_voxels", "step of " + std::to_string(step_voxels) +
                                   " voxels gives more than 1e12 samples per ray across this volume");
  max_samples_ = static_cast<int64_t>(bound);
}

namespace {

RayOut sampler_ray(const TrilinearField& field, const TrilinearField::Frame& fr, const Eigen::Vector3d& a_c,
                   const Eigen::Vector3d& a_w, const Eigen::Vector3d& b_w, bool derivatives, double step_mm,
                   int64_t max_samples) {
  return smooth_ray(field, fr, a_c, a_w, b_w, derivatives,
                    [&](const Clipped& c, double length_w_mm, Moments& s) {
                      return derivatives ? sample_ray<true>(field, c, length_w_mm, step_mm, max_samples, s)
                                         : sample_ray<false>(field, c, length_w_mm, step_mm, max_samples, s);
                    });
}

}  // namespace

void FixedStepSampler::render_into(const Imager& imager, const Pose& pose, const RenderRequest& request,
                                   Image& out, RenderStats* stats) const {
  const TrilinearField::Frame fr = field_.frame(pose);
  const Eigen::Vector3d a_c = fr.T_cell_w * imager.source_w_mm;
  render_image(
      imager, pose, request, stats,
      [&](const Eigen::Vector3d& p_w) {
        return sampler_ray(field_, fr, a_c, imager.source_w_mm, p_w, request.derivatives, step_mm_,
                           max_samples_);
      },
      out);
}

TrilinearRay FixedStepSampler::integrate(const Pose& pose, const Eigen::Vector3d& a_w,
                                         const Eigen::Vector3d& b_w, bool derivatives) const {
  const TrilinearField::Frame fr = field_.frame(pose);
  if (!finite(a_w) || !finite(b_w)) return to_ray(RayOut{}, fr.M.size(), derivatives);
  return to_ray(sampler_ray(field_, fr, fr.T_cell_w * a_w, a_w, b_w, derivatives, step_mm_, max_samples_),
                fr.M.size(), derivatives);
}

}  // namespace drrlab
