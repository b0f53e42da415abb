#include "core/phantom.h"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <sstream>

#include "core/error.h"
#include "core/imaging_model.h"

namespace drrlab {

namespace {

std::string vec_str(const Eigen::Vector3d& v) {
  std::ostringstream os;
  os.precision(17);
  os << "[" << v.x() << ", " << v.y() << ", " << v.z() << "]";
  return os.str();
}

// Half extents of the AABB of the ellipsoid R diag(a) S^2: along world axis i the support
// function of the ellipsoid is |diag(a) R^T e_i| = sqrt(sum_j (R_ij a_j)^2).
Eigen::Vector3d half_extent(const Ellipsoid& e) {
  const Eigen::Matrix3d R = rotation_euler_deg(e.rotation_deg.x(), e.rotation_deg.y(), e.rotation_deg.z());
  const Eigen::Matrix3d RA = R * e.semi_axes_mm.asDiagonal();
  return RA.rowwise().norm();
}

// |v| without the under/overflow of sqrt(v.v) for segments shorter than ~1e-154 mm or
// longer than ~1e154 mm (the scaled norm is only paid for there).
double segment_length(const Eigen::Vector3d& v) {
  const double n2 = v.squaredNorm();
  if (n2 >= std::numeric_limits<double>::min() && n2 <= std::numeric_limits<double>::max())
    return std::sqrt(n2);
  return v.stableNorm();
}

}  // namespace

EllipsoidPhantom::EllipsoidPhantom(std::vector<Ellipsoid> ellipsoids, const std::string& what)
    : ellipsoids_(std::move(ellipsoids)) {
  prepared_.reserve(ellipsoids_.size());
  for (size_t n = 0; n < ellipsoids_.size(); ++n) {
    const Ellipsoid& e = ellipsoids_[n];
    const std::string where = "ellipsoids[" + std::to_string(n) + "]";
    if (!e.center_mm.allFinite())
      fail(what, where + ": center_mm must be finite, got " + vec_str(e.center_mm));
    // 1/a below must be finite and non-zero, so a must be a positive normal-sized number.
    if (!e.semi_axes_mm.allFinite() || !(e.semi_axes_mm.minCoeff() > 0.0) ||
        !std::isfinite(1.0 / e.semi_axes_mm.minCoeff()))
      fail(what, where + ": semi_axes_mm must be finite and > 0, got " + vec_str(e.semi_axes_mm));
    if (!e.rotation_deg.allFinite())
      fail(what, where + ": rotation_deg must be finite, got " + vec_str(e.rotation_deg));
    if (!std::isfinite(e.density_per_mm))
      fail(what, where + ": density_per_mm must be finite, got " + std::to_string(e.density_per_mm));
    const Eigen::Matrix3d R = rotation_euler_deg(e.rotation_deg.x(), e.rotation_deg.y(), e.rotation_deg.z());
    Prepared p;
    // Header: the ellipsoid is |diag(1/a,1/b,1/c) R^T (p - c)| <= 1.
    p.to_unit = e.semi_axes_mm.cwiseInverse().asDiagonal() * R.transpose();
    p.center = e.center_mm;
    p.density = e.density_per_mm;
    prepared_.push_back(p);
  }
}

EllipsoidPhantom EllipsoidPhantom::shepp_logan_3d(double scale_mm, double density_scale_per_mm) {
  if (!std::isfinite(scale_mm) || !(scale_mm > 0.0))
    fail("shepp_logan_3d", "scale_mm must be finite and > 0, got " + std::to_string(scale_mm));
  if (!std::isfinite(density_scale_per_mm))
    fail("shepp_logan_3d",
         "density_scale_per_mm must be finite, got " + std::to_string(density_scale_per_mm));
  // The 3-D head phantom of Kak & Slaney, Principles of Computerized Tomographic Imaging
  // (IEEE Press 1988), ch. 3 p. 102: the 3-D table that extends the 2-D Shepp-Logan table
  // (header: "table 3.2 extended to 3D"), with its original refractive-index values (not
  // the high-contrast Yu-Ye-Wang / Toft "modified" ones). Cross-checked value by value
  // against two independent transcriptions: tsadakane/sl3d kak_slaney() and the Kak3D()
  // table of V. Kulvait's phantom generator; CERN/TIGRE phantom3dAniso yu_ye_wang() has the
  // same geometry with the contrast-scaled densities. (ODL's 3-D table is a different
  // phantom, Schabel's extrusion of the 2-D one, and was not used.)
  //
  // Angle convention: the table's beta is the angle, counter-clockwise about +z from +x,
  // of the first listed axis A (as in the 2-D table, where (A, B, beta) = (0.31, 0.11,
  // 72 deg) is the same ellipse as the Toft/MATLAB (a, b, phi) = (0.11, 0.31, -18 deg)).
  // With R's columns being the ellipsoid axes (header), that is R = Rz(beta) with semi-axes
  // (A, B, C) in table order, i.e. rotation_deg = (0, 0, beta). The sources write it as
  // the passive matrix Rz(phi)^T applied to p - c (sl3d) or in radians (3 pi / 5 = 108 deg).
  // Centres do not rotate (sl3d's "formula 0"; TIGRE's Schabel code rotates them as well,
  // which moves the off-axis ellipsoids c, d, h and i and is not the table's phantom).
  struct Row {
    double x, y, z, a, b, c, beta_deg, index;
  };
  static constexpr Row kTable[10] = {
      {0.0, 0.0, 0.0, 0.69, 0.92, 0.9, 0.0, 2.0},            // a  skull
      {0.0, 0.0, 0.0, 0.6624, 0.874, 0.88, 0.0, -0.98},      // b  brain
      {-0.22, 0.0, -0.25, 0.41, 0.16, 0.21, 108.0, -0.02},   // c  ventricle
      {0.22, 0.0, -0.25, 0.31, 0.11, 0.22, 72.0, -0.02},     // d  ventricle
      {0.0, 0.35, -0.25, 0.21, 0.25, 0.5, 0.0, 0.02},        // e
      {0.0, 0.1, -0.25, 0.046, 0.046, 0.046, 0.0, 0.02},     // f
      {-0.08, -0.65, -0.25, 0.046, 0.023, 0.02, 0.0, 0.01},  // g
      {0.06, -0.65, -0.25, 0.046, 0.023, 0.02, 90.0, 0.01},  // h
      {0.06, -0.105, 0.625, 0.056, 0.04, 0.1, 90.0, 0.02},   // i
      {0.0, 0.1, 0.625, 0.056, 0.056, 0.1, 0.0, -0.02},      // j
  };
  std::vector<Ellipsoid> list;
  list.reserve(10);
  for (const Row& r : kTable) {
    Ellipsoid e;
    e.center_mm = scale_mm * Eigen::Vector3d(r.x, r.y, r.z);
    e.semi_axes_mm = scale_mm * Eigen::Vector3d(r.a, r.b, r.c);
    e.rotation_deg = Eigen::Vector3d(0.0, 0.0, r.beta_deg);
    e.density_per_mm = r.index * density_scale_per_mm;
    list.push_back(e);
  }
  return EllipsoidPhantom(std::move(list), "shepp_logan_3d");
}

EllipsoidPhantom EllipsoidPhantom::shepp_logan_3d_modified(double scale_mm, double density_scale_per_mm) {
  static constexpr double kDensity[10] = {1.0, -0.8, -0.2, -0.2, 0.2, 0.2, 0.1, 0.1, 0.2, -0.2};
  std::vector<Ellipsoid> list = shepp_logan_3d(scale_mm, density_scale_per_mm).ellipsoids();
  for (size_t n = 0; n < list.size(); ++n) list[n].density_per_mm = kDensity[n] * density_scale_per_mm;
  return EllipsoidPhantom(std::move(list), "shepp_logan_3d_modified");
}

bool EllipsoidPhantom::chord_frame(const Prepared& e, const Eigen::Vector3d& a, const Eigen::Vector3d& b,
                                   ChordFrame& f) const {
  f = ChordFrame{};
  // Unit-sphere frame: q(t) = q0 + t w.
  f.q0 = e.to_unit * (a - e.center);
  const Eigen::Vector3d w_raw = e.to_unit * (b - a);
  const double w_max = w_raw.cwiseAbs().maxCoeff();
  if (!(w_max > 0.0)) return false;  // zero-length segment: no chord
  // Scale w by an exact power of two to |w| in [1, 2 sqrt(3)), so w.w cannot under- or
  // overflow for very short or long segments; every t below is scaled back by 2^-e exactly.
  f.ex = std::ilogb(w_max);
  f.w = Eigen::Vector3d(std::scalbn(w_raw.x(), -f.ex), std::scalbn(w_raw.y(), -f.ex),
                        std::scalbn(w_raw.z(), -f.ex));
  f.ww = f.w.squaredNorm();
  f.w_norm = std::sqrt(f.ww);
  // Impact distance from the perpendicular component |q0 x w| / |w|: the cross product has
  // no cancellation against the large along-ray component, unlike |q0|^2 - (q0.w)^2 / w.w
  // or the discriminant b^2 - 4ac.
  f.q0_cross_w = f.q0.cross(f.w);
  f.d = f.q0_cross_w.norm() / f.w_norm;
  if (!(f.d < 1.0)) return false;  // miss, or tangent (zero-length chord)
  f.t_star_s = -f.q0.dot(f.w) / f.ww;
  const double t_star = std::scalbn(f.t_star_s, -f.ex);
  // Half chord in the unit frame sqrt(1 - d^2), written (1 - d)(1 + d) to keep relative
  // accuracy for near-tangent rays.
  f.one_minus_d2 = (1.0 - f.d) * (1.0 + f.d);
  f.h_s = std::sqrt(f.one_minus_d2) / f.w_norm;
  const double h = std::scalbn(f.h_s, -f.ex);
  if (!std::isfinite(t_star) || !std::isfinite(h)) {
    // Only for segments ~1e-300 of the ellipsoid's size: the segment is all in or all out.
    const Eigen::Vector3d mid = f.q0 + 0.5 * w_raw;
    if (!(mid.squaredNorm() <= 1.0)) return false;
    f.t1 = 1.0;
    f.degenerate = true;
    return true;
  }
  f.open0 = t_star - h > 0.0;
  f.open1 = t_star + h < 1.0;
  f.t0 = std::max(0.0, t_star - h);
  f.t1 = std::min(1.0, t_star + h);
  return f.t0 < f.t1;
}

bool EllipsoidPhantom::chord(const Prepared& e, const Eigen::Vector3d& a, const Eigen::Vector3d& b,
                             double& t0, double& t1) const {
  ChordFrame f;
  const bool hit = chord_frame(e, a, b, f);
  t0 = hit ? f.t0 : 0.0;
  t1 = hit ? f.t1 : 0.0;
  return hit;
}

void EllipsoidPhantom::chords(const Eigen::Vector3d& a_ct, const Eigen::Vector3d& b_ct,
                              std::vector<Chord>& out) const {
  out.clear();
  if (!a_ct.allFinite() || !b_ct.allFinite())
    fail("phantom chords", "segment ends must be finite, got " + vec_str(a_ct) + " -> " + vec_str(b_ct));
  for (const Prepared& e : prepared_) {
    Chord c;
    if (chord(e, a_ct, b_ct, c.t0, c.t1)) {
      c.density = e.density;
      out.push_back(c);
    }
  }
}

double EllipsoidPhantom::line_integral(const Eigen::Vector3d& a_ct, const Eigen::Vector3d& b_ct) const {
  if (!a_ct.allFinite() || !b_ct.allFinite())
    fail("phantom line_integral",
         "segment ends must be finite, got " + vec_str(a_ct) + " -> " + vec_str(b_ct));
  double sum = 0.0;  // sum of density * (t1 - t0); the segment length multiplies once at the end
  for (const Prepared& e : prepared_) {
    double t0, t1;
    if (chord(e, a_ct, b_ct, t0, t1)) sum += e.density * (t1 - t0);
  }
  return sum == 0.0 ? 0.0 : segment_length(b_ct - a_ct) * sum;
}

double EllipsoidPhantom::line_integral_gradient(const Eigen::Vector3d& a_ct, const Eigen::Vector3d& b_ct,
                                                Eigen::Vector3d& grad_a, Eigen::Vector3d& grad_b) const {
  if (!a_ct.allFinite() || !b_ct.allFinite())
    fail("phantom line_integral_gradient",
         "segment ends must be finite, got " + vec_str(a_ct) + " -> " + vec_str(b_ct));
  grad_a.setZero();
  grad_b.setZero();
  // U = |b - a| S with S = sum_e density_e (t1_e - t0_e); the derivatives of t0, t1 with
  // respect to the unit-frame q0 and w are pulled back to a and b through q0 = M (a - c),
  // w = M (b - a): dU/da = |b - a| M^T (dS/dq0 - dS/dw) - S u, dU/db = |b - a| M^T dS/dw + S u,
  // u = (b - a) / |b - a| (the chain rule of eq. 3.44-3.48, here through the chord instead of
  // the Transgraph coordinates). S is summed in the same order as line_integral(), so the
  // returned value is bit-identical to it.
  const Eigen::Vector3d ab = b_ct - a_ct;
  const double length = segment_length(ab);
  double sum = 0.0;
  bool any = false;
  Eigen::Vector3d gU_a = Eigen::Vector3d::Zero(), gU_b = Eigen::Vector3d::Zero();  // |b - a| dS/da, dS/db
  for (const Prepared& e : prepared_) {
    ChordFrame f;
    if (!chord_frame(e, a_ct, b_ct, f)) continue;
    any = true;
    sum += e.density * (f.t1 - f.t0);
    // A clipped end sits at t = 0 or 1 whatever the pose: its derivative is 0. A degenerate
    // chord (segment ~1e-300 of the ellipsoid, all inside) has both ends clipped.
    if (f.degenerate || (!f.open0 && !f.open1)) continue;
    // Partials in the scaled frame (w_s = 2^-ex w, tau = 2^ex t), with p = q0 + t* w the point of
    // closest approach, |p| = d, written w x (q0 x w) / w.w to avoid cancelling q0 against t* w:
    //   t*  = -q0.w / w.w            dt*/dq0 = -w / w.w,   dt*/dw = -(p + t* w) / w.w
    //   h   = sqrt(1 - d^2) / |w|    dh/dq0  = -p / (|w| sqrt(1 - d^2)),
    //                                dh/dw   = -t* p / (|w| sqrt(1 - d^2)) - h w / w.w
    // (from d(d^2) = 2 p.(dq0 + t* dw), since p.w = 0). Near tangency 1/sqrt(1 - d^2) grows
    // without bound; it is evaluated with 1 - d^2 clamped at kTangentFloor (header).
    const Eigen::Vector3d p = f.w.cross(f.q0_cross_w) / f.ww;
    const double inv_root = 1.0 / (f.w_norm * std::sqrt(std::max(f.one_minus_d2, kTangentFloor)));
    const Eigen::Vector3d dts_dq0 = -f.w / f.ww;
    const Eigen::Vector3d dts_dw = -(p + f.t_star_s * f.w) / f.ww;
    const Eigen::Vector3d dh_dq0 = -inv_root * p;
    const Eigen::Vector3d dh_dw = -(f.t_star_s * inv_root) * p - (f.h_s / f.ww) * f.w;
    // d(t1 - t0) for the open ends only: t1 = t* + h, t0 = t* - h.
    Eigen::Vector3d g_q0 = Eigen::Vector3d::Zero(), g_w = Eigen::Vector3d::Zero();
    if (f.open1) {
      g_q0 += dts_dq0 + dh_dq0;
      g_w += dts_dw + dh_dw;
    }
    if (f.open0) {
      g_q0 -= dts_dq0 - dh_dq0;
      g_w -= dts_dw - dh_dw;
    }
    // Back to t-units and the raw w: t = 2^-ex tau and w_s = 2^-ex w, so d/dq0 gains 2^-ex and
    // d/dw gains 2^-2ex. The factor |b - a| of U is folded in first: |b - a| 2^-ex is of the
    // order of the ellipsoid's size, so no intermediate under- or overflows for long segments.
    // Only segments ~1e-150 of the ellipsoid's size could overflow here; their ends are then
    // treated as fixed (derivative 0; no physical ray is that short).
    const double k1 = std::scalbn(e.density * length, -f.ex);
    const double k2 = std::scalbn(k1, -f.ex);
    if (!std::isfinite(k1) || !std::isfinite(k2)) continue;
    const Eigen::Vector3d c_q0 = k1 * g_q0, c_w = k2 * g_w;
    if (!c_q0.allFinite() || !c_w.allFinite()) continue;
    gU_a.noalias() += e.to_unit.transpose() * (c_q0 - c_w);
    gU_b.noalias() += e.to_unit.transpose() * c_w;
  }
  if (!any) return 0.0;
  // A chord implies a non-zero length; a length that overflows (ends ~1e308 apart) leaves
  // the gradient 0 rather than inf/inf.
  if (std::isfinite(length)) {
    const Eigen::Vector3d u = ab / length;
    grad_a = gU_a - sum * u;
    grad_b = gU_b + sum * u;
  }
  return sum == 0.0 ? 0.0 : length * sum;
}

double EllipsoidPhantom::line_integral_derivative(const Eigen::Vector3d& a_ct, const Eigen::Vector3d& b_ct,
                                                  const Eigen::Vector3d& da_ct,
                                                  const Eigen::Vector3d& db_ct) const {
  Eigen::Vector3d grad_a, grad_b;
  line_integral_gradient(a_ct, b_ct, grad_a, grad_b);
  return grad_a.dot(da_ct) + grad_b.dot(db_ct);
}

std::vector<std::pair<double, double>> EllipsoidPhantom::support_intervals(
    const Eigen::Vector3d& a_ct, const Eigen::Vector3d& b_ct) const {
  std::vector<Chord> list;
  chords(a_ct, b_ct, list);
  std::vector<std::pair<double, double>> out;
  if (list.empty()) return out;
  // Union of the intervals: sort by start, merge overlapping ones.
  std::sort(list.begin(), list.end(), [](const Chord& l, const Chord& r) { return l.t0 < r.t0; });
  double lo = list.front().t0, hi = list.front().t1;
  for (size_t n = 1; n < list.size(); ++n) {
    if (list[n].t0 <= hi) {
      hi = std::max(hi, list[n].t1);
    } else {
      out.emplace_back(lo, hi);
      lo = list[n].t0;
      hi = list[n].t1;
    }
  }
  out.emplace_back(lo, hi);
  return out;
}

double EllipsoidPhantom::path_length(const Eigen::Vector3d& a_ct, const Eigen::Vector3d& b_ct) const {
  double total = 0.0;
  for (const auto& [lo, hi] : support_intervals(a_ct, b_ct)) total += hi - lo;
  return total == 0.0 ? 0.0 : segment_length(b_ct - a_ct) * total;
}

double EllipsoidPhantom::density_at(const Eigen::Vector3d& p_ct) const {
  double mu = 0.0;
  for (const Prepared& e : prepared_)
    if ((e.to_unit * (p_ct - e.center)).squaredNorm() <= 1.0) mu += e.density;
  return mu;
}

std::pair<Eigen::Vector3d, Eigen::Vector3d> EllipsoidPhantom::bounding_box() const {
  if (ellipsoids_.empty()) return {Eigen::Vector3d::Zero(), Eigen::Vector3d::Zero()};
  Eigen::Vector3d lo = Eigen::Vector3d::Constant(std::numeric_limits<double>::infinity());
  Eigen::Vector3d hi = -lo;
  for (const Ellipsoid& e : ellipsoids_) {
    const Eigen::Vector3d h = half_extent(e);
    lo = lo.cwiseMin(e.center_mm - h);
    hi = hi.cwiseMax(e.center_mm + h);
  }
  return {lo, hi};
}

Volume voxelize(const EllipsoidPhantom& phantom, const std::array<int64_t, 3>& voxels,
                const Eigen::Vector3d& extent_lo, const Eigen::Vector3d& extent_hi, int supersampling) {
  const std::string what = "voxelize";
  for (int a = 0; a < 3; ++a)
    if (voxels[a] < 1)
      fail(what, "voxels[" + std::to_string(a) + "] must be >= 1, got " + std::to_string(voxels[a]));
  if (!extent_lo.allFinite() || !extent_hi.allFinite() || !(extent_hi - extent_lo).allFinite())
    fail(what, "extent must be finite, got " + vec_str(extent_lo) + " .. " + vec_str(extent_hi));
  for (int a = 0; a < 3; ++a)
    if (!(extent_hi[a] > extent_lo[a]))
      fail(what, "extent: the upper corner must exceed the lower one along every axis, got " +
                     vec_str(extent_lo) + " .. " + vec_str(extent_hi));
  if (supersampling < 1 || supersampling > 64)
    fail(what, "supersampling must be in [1, 64], got " + std::to_string(supersampling));

  Volume vol;
  vol.dims = voxels;
  vol.spacing_mm = (extent_hi - extent_lo).cwiseQuotient(Eigen::Vector3d(voxels[0], voxels[1], voxels[2]));
  vol.direction = Eigen::Matrix3d::Identity();
  vol.origin_mm = extent_lo + 0.5 * vol.spacing_mm;  // voxel 0's centre, its outer face at lo
  validate_geometry(what, vol.dims, vol.spacing_mm, vol.direction, vol.origin_mm, sizeof(float));
  vol.format = "phantom";
  vol.stored_type = "float32";
  {
    std::ostringstream os;
    os << "phantom of " << phantom.ellipsoids().size() << " ellipsoids, supersampling " << supersampling;
    vol.source = os.str();
  }
  vol.data.assign(static_cast<size_t>(vol.voxel_count()), 0.0f);

  const int64_t nx = voxels[0], ny = voxels[1], nz = voxels[2];
  const int s = supersampling;
  const double inv_lines = 1.0 / (static_cast<double>(s) * s);
  const double x_lo = extent_lo.x(), x_hi = extent_hi.x();
  const double dy = vol.spacing_mm.y(), dz = vol.spacing_mm.z();
  // Sub-line offsets ((m + 0.5) / s - 0.5) * spacing: the midpoint rule over each voxel's
  // j/k face; along i the chords are integrated exactly, so no sampling there.
  std::vector<double> frac(static_cast<size_t>(s));
  for (int m = 0; m < s; ++m) frac[static_cast<size_t>(m)] = (m + 0.5) / s - 0.5;

  // One task per k slab: each voxel is written by exactly one task in a fixed order, so the
  // result does not depend on the thread count.
  tbb::parallel_for(tbb::blocked_range<int64_t>(0, nz), [&](const tbb::blocked_range<int64_t>& range) {
    std::vector<EllipsoidPhantom::Chord> list;
    std::vector<double> row(static_cast<size_t>(nx));
    const double fnx = static_cast<double>(nx);
    for (int64_t k = range.begin(); k != range.end(); ++k) {
      const double zk = vol.origin_mm.z() + static_cast<double>(k) * dz;
      for (int64_t j = 0; j < ny; ++j) {
        const double yj = vol.origin_mm.y() + static_cast<double>(j) * dy;
        std::fill(row.begin(), row.end(), 0.0);
        for (int mk = 0; mk < s; ++mk) {
          const double z = zk + frac[static_cast<size_t>(mk)] * dz;
          for (int mj = 0; mj < s; ++mj) {
            const double y = yj + frac[static_cast<size_t>(mj)] * dy;
            phantom.chords(Eigen::Vector3d(x_lo, y, z), Eigen::Vector3d(x_hi, y, z), list);
            for (const auto& c : list) {
              // t in [0, 1] spans the row's nx voxels: u = t nx is the voxel coordinate
              // from the lower face, and voxel i covers u in [i, i + 1].
              const double u0 = c.t0 * fnx, u1 = c.t1 * fnx;
              const int64_t i0 = std::clamp(static_cast<int64_t>(std::floor(u0)), int64_t{0}, nx - 1);
              const int64_t i1 = std::clamp(static_cast<int64_t>(std::ceil(u1)) - 1, i0, nx - 1);
              for (int64_t i = i0; i <= i1; ++i) {
                const double overlap =
                    std::min(u1, static_cast<double>(i + 1)) - std::max(u0, static_cast<double>(i));
                if (overlap > 0.0) row[static_cast<size_t>(i)] += c.density * overlap;
              }
            }
          }
        }
        // Voxel mean = (sum of sub-line integrals) / (s^2 dx); the integrals are density *
        // overlap_u * dx, so dx cancels.
        float* out = vol.data.data() + vol.index(0, j, k);
        for (int64_t i = 0; i < nx; ++i) out[i] = static_cast<float>(row[static_cast<size_t>(i)] * inv_lines);
      }
    }
  });
  return vol;
}

}  // namespace drrlab
