// drrlab: Transgraph lookup (quadrilinear interpolation, segment classes, path lengths) and
// rendering (TransgraphRenderer, render.method "transgraph": make_transgraph_renderer).
#include <algorithm>
#include <cmath>
#include <limits>
#include <memory>
#include <sstream>
#include <string>
#include <type_traits>
#include <vector>

#include "core/error.h"
#include "core/numerics.h"
#include "reference/transgraph/fast_lookup.h"
#include "reference/transgraph/transgraph.h"

namespace drrlab {

namespace {

constexpr double kParallelLimit = 1e-6;  // |dz| / |d| below this: not representable

// Decoders of the stored values, one per value type: the lookup is templated on them.
struct Float32Values {
  const float* v;
  double operator()(int64_t i) const { return v[i]; }
};
// Every binary16 value as a float (256 KiB, built once): one load per decoded value instead of
// half_to_float's branches on the hot path (16 decodes a pixel).
const float* half_table() {
  static const std::vector<float> table = [] {
    std::vector<float> t(65536);
    for (uint32_t h = 0; h < 65536; ++h) t[h] = half_to_float(static_cast<uint16_t>(h));
    return t;
  }();
  return table.data();
}
struct Float16Values {
  const uint16_t* v;
  const float* table = half_table();
  double operator()(int64_t i) const { return table[v[i]]; }
};
struct Quantised16Values {
  const uint16_t* v;
  double scale, offset;
  double operator()(int64_t i) const { return offset + scale * v[i]; }
};

// Calls f with the table's decoder (one branch per call, none per sample).
template <class F>
decltype(auto) with_values(const TransgraphTable& tb, F&& f) {
  switch (tb.value_type) {
    case TransgraphValueType::kFloat16:
      return f(Float16Values{tb.values16});
    case TransgraphValueType::kQuantised16:
      return f(Quantised16Values{tb.values16, tb.value_scale, tb.value_offset});
    case TransgraphValueType::kFloat32:
      break;
  }
  return f(Float32Values{tb.values});
}

template <TransgraphLayout kLayout, class Values>
bool interpolate_values(const TransgraphTable& tb, const Values& values, double s, double t, double u,
                        double v, double* U, double* grad, double inv_ds, double inv_dc);

// Calls f(values, layout tag) with the table's decoder and layout as compile-time choices.
template <class F>
decltype(auto) with_table(const TransgraphTable& tb, F&& f) {
  return with_values(tb, [&](const auto& values) {
    if (tb.layout == TransgraphLayout::kBlocked)
      return f(values, std::integral_constant<TransgraphLayout, TransgraphLayout::kBlocked>{});
    if (tb.layout == TransgraphLayout::kOffsetMajor)
      return f(values, std::integral_constant<TransgraphLayout, TransgraphLayout::kOffsetMajor>{});
    return f(values, std::integral_constant<TransgraphLayout, TransgraphLayout::kNaive>{});
  });
}

}  // namespace

// ---------------------------------------------------------------------------------
// Lookup
// ---------------------------------------------------------------------------------

bool TransgraphTable::interpolate(double s, double t, double u, double v, double* U, double* grad) const {
  return with_table(*this, [&](const auto& values, auto layout) {
    return interpolate_values<decltype(layout)::value>(*this, values, s, t, u, v, U, grad, 1.0 / ds_mm,
                                                       1.0 / dc_mm);
  });
}

namespace {

// inv_ds = 1 / ds_mm and inv_dc = 1 / dc_mm (computed once per render by the renderer).
template <TransgraphLayout kLayout, class Values>
bool interpolate_values(const TransgraphTable& tb, const Values& values, double s, double t, double u,
                        double v, double* U, double* grad, double inv_ds, double inv_dc) {
  const double s_lo_mm = tb.s_lo_mm, t_lo_mm = tb.t_lo_mm;
  const int32_t ns = tb.ns, nt = tb.nt;
  const double fs = (s - s_lo_mm) * inv_ds, ft = (t - t_lo_mm) * inv_ds;
  const double fa = (u - s) * inv_dc, fb = (v - t) * inv_dc;
  if (!(std::abs(fs) < 1e9 && std::abs(ft) < 1e9 && std::abs(fa) < 1e9 && std::abs(fb) < 1e9)) return false;
  const int64_t i = floor_small(fs), j = floor_small(ft), k = floor_small(fa), l = floor_small(fb);
  const double i_f = static_cast<double>(i), j_f = static_cast<double>(j), k_f = static_cast<double>(k),
               l_f = static_cast<double>(l);
  if (i < 0 || j < 0 || i + 1 >= ns || j + 1 >= nt) return false;
  // Interpolation coefficients of eq. 3.9 in (s, t, a, b).
  const double A = fs - i_f, B = ft - j_f, C = fa - k_f, D = fb - l_f;
  // Per C0 neighbour n = di + 2 dj: the bilinear value in (a, b) (eq. 3.13-3.14) and its
  // derivatives along C and D (eq. 3.18-3.19).
  double g[4], gc[4], gd[4];
  // Offset-major: the four C0 images (k + dk, l + dl) as base + i + stride j (header "Value layouts").
  [[maybe_unused]] int64_t base[4] = {0, 0, 0, 0}, stride[4] = {0, 0, 0, 0};
  if constexpr (kLayout == TransgraphLayout::kOffsetMajor) {
    const TransgraphOffsetMajor& om = tb.om;
    const int64_t k0 = k - om.k_min, l0 = l - om.l_min;
    if (k0 < 0 || l0 < 0 || k0 + 1 >= static_cast<int64_t>(om.ni.size()) ||
        l0 + 1 >= static_cast<int64_t>(om.nj.size()))
      return false;
    for (int b = 0; b < 4; ++b) {
      const size_t kk = static_cast<size_t>(k0 + (b & 1)), ll = static_cast<size_t>(l0 + (b >> 1));
      stride[b] = om.ni[kk];
      base[b] = om.pj[ll] * om.NI + om.nj[ll] * om.pi[kk] - om.i0[kk] - stride[b] * om.j0[ll];
    }
  }
  for (int n = 0; n < 4; ++n) {
    const TransgraphSubArray& sa =
        tb.at(static_cast<int32_t>(i + (n & 1)), static_cast<int32_t>(j + (n >> 1)));
    const int64_t kk = k - sa.k_lo, ll = l - sa.l_lo;
    if (kk < 0 || ll < 0 || kk + 1 >= sa.nk || ll + 1 >= sa.nl) return false;
    double o00, o10, o01, o11;  // the cell's corners (eq. 3.15)
    if constexpr (kLayout == TransgraphLayout::kOffsetMajor) {
      const int64_t ii = i + (n & 1), jj = j + (n >> 1);
      o00 = values(base[0] + ii + stride[0] * jj), o10 = values(base[1] + ii + stride[1] * jj);
      o01 = values(base[2] + ii + stride[2] * jj), o11 = values(base[3] + ii + stride[3] * jj);
    } else if constexpr (kLayout == TransgraphLayout::kNaive) {
      const int64_t o = sa.offset + kk + sa.nk * ll;  // o, o + 1, o + nk, o + nk + 1
      o00 = values(o), o10 = values(o + 1), o01 = values(o + sa.nk), o11 = values(o + sa.nk + 1);
    } else {  // rows ll and ll + 1: the same band of 4 unless ll is its last row
      const int64_t band = ll & ~int64_t{3}, w = std::min<int64_t>(4, sa.nl - band);
      const int64_t o = sa.offset + band * sa.nk + kk * w + (ll & 3);
      o00 = values(o), o10 = values(o + w);
      if ((ll & 3) != 3) {
        o01 = values(o + 1), o11 = values(o + w + 1);
      } else {
        const int64_t w1 = std::min<int64_t>(4, sa.nl - band - 4);
        const int64_t o1 = sa.offset + (band + 4) * sa.nk + kk * w1;
        o01 = values(o1), o11 = values(o1 + w1);
      }
    }
    const double p0 = C * (o10 - o00) + o00, p1 = C * (o11 - o01) + o01;  // eq. 3.10 form
    g[n] = D * (p1 - p0) + p0;
    gc[n] = D * ((o11 - o01) - (o10 - o00)) + (o10 - o00);
    gd[n] = p1 - p0;
  }
  // eq. 3.11-3.12 over the four C0 neighbours, and eq. 3.16-3.17.
  auto bilerp = [A, B](const double* q) {
    const double r0 = A * (q[1] - q[0]) + q[0], r1 = A * (q[3] - q[2]) + q[2];
    return B * (r1 - r0) + r0;
  };
  *U = bilerp(g);
  if (grad) {
    const double r0 = A * (g[1] - g[0]) + g[0], r1 = A * (g[3] - g[2]) + g[2];
    const double f_A = B * ((g[3] - g[2]) - (g[1] - g[0])) + (g[1] - g[0]);
    const double f_B = r1 - r0;
    const double f_s = f_A * inv_ds, f_t = f_B * inv_ds;
    const double f_a = bilerp(gc) * inv_dc, f_b = bilerp(gd) * inv_dc;
    // a = u - s, b = v - t: dU/ds = f_s - f_a, dU/dt = f_t - f_b, dU/du = f_a, dU/dv = f_b.
    grad[0] = f_s - f_a;
    grad[1] = f_t - f_b;
    grad[2] = f_a;
    grad[3] = f_b;
  }
  return true;
}

}  // namespace

TransgraphTable::SegmentClass TransgraphTable::classify_segment(const Vec3& a_tg, const Vec3& b_tg) const {
  const Vec3 a = T_idx_tg * a_tg, d = T_idx_tg.linear() * (b_tg - a_tg);
  double t_in = -std::numeric_limits<double>::infinity(), t_out = std::numeric_limits<double>::infinity();
  for (int ax = 0; ax < 3; ++ax) {
    const double lo = -1.0, hi = static_cast<double>(dims[ax]);
    if (std::abs(d[ax]) < 1e-300) {
      if (!(a[ax] > lo && a[ax] < hi)) return kMisses;
      continue;
    }
    double t0 = (lo - a[ax]) / d[ax], t1 = (hi - a[ax]) / d[ax];
    if (t0 > t1) std::swap(t0, t1);
    t_in = std::max(t_in, t0);
    t_out = std::min(t_out, t1);
  }
  if (!(t_in < t_out)) return kMisses;
  if (t_out <= 0.0 || t_in >= 1.0) return kMisses;
  if (t_in >= 0.0 && t_out <= 1.0) return kThrough;
  return kPartial;
}

double TransgraphTable::path_length_mm(const Vec3& a_tg, const Vec3& b_tg) const {
  const Vec3 a = T_idx_tg * a_tg, d = T_idx_tg.linear() * (b_tg - a_tg);
  double t_in = 0.0, t_out = 1.0;
  for (int ax = 0; ax < 3; ++ax) {
    const double lo = -L_pad, hi = static_cast<double>(dims[ax]) - 1.0 + L_pad;
    if (std::abs(d[ax]) < 1e-300) {
      if (!(a[ax] > lo && a[ax] < hi)) return 0.0;
      continue;
    }
    double t0 = (lo - a[ax]) / d[ax], t1 = (hi - a[ax]) / d[ax];
    if (t0 > t1) std::swap(t0, t1);
    t_in = std::max(t_in, t0);
    t_out = std::min(t_out, t1);
  }
  return t_out > t_in ? (t_out - t_in) * (b_tg - a_tg).norm() : 0.0;
}

const TransgraphTable& Transgraph::table_for(const std::string& imager) const {
  for (const auto& t : tables)
    if (t.imager == imager) return t;
  fail("transgraph", "no Transgraph for imager \"" + imager + "\"");
}

// ---------------------------------------------------------------------------------
// Rendering
// ---------------------------------------------------------------------------------

void TransgraphRenderer::render_into(const Imager& imager, const Pose& pose, const RenderRequest& request,
                                     Image& out, RenderStats* stats) const {
  render_table_into(tg_.table_for(imager.name), imager, pose, request, out, stats);
}

bool TransgraphRenderer::covers_pose(const Pose& pose, std::string* why) const {
  const Pose& nominal = tg_.settings.nominal_pose;
  const auto& range = tg_.settings.pose_range;
  if (range.size() != nominal.values.size()) return true;  // no range recorded: nothing to check
  const Pose p = reparameterize(pose, nominal.parameterization, nominal.center_w_mm);
  const auto names = nominal.parameter_names();
  for (size_t n = 0; n < range.size(); ++n) {
    double d = p.values[n] - nominal.values[n];
    if (nominal.parameterization == PoseParameterization::Euler && n >= 3) d = std::remainder(d, 360.0);
    if (d < range[n][0] - 1e-9 || d > range[n][1] + 1e-9) {
      if (why) {
        std::ostringstream o;
        o << "the pose is outside the Transgraph's pose range: " << names[n] << " is " << d
          << " from the nominal pose, the range is [" << range[n][0] << ", " << range[n][1] << "]";
        *why = o.str();
      }
      return false;
    }
  }
  return true;
}

Image TransgraphRenderer::render_table(const TransgraphTable& tb, const Imager& imager, const Pose& pose,
                                       const RenderRequest& request, RenderStats* stats) const {
  Image image;
  render_table_into(tb, imager, pose, request, image, stats);
  return image;
}

void TransgraphRenderer::render_table_into(const TransgraphTable& tb, const Imager& imager, const Pose& pose,
                                           const RenderRequest& request, Image& image,
                                           RenderStats* stats) const {
  if (tb.partial || tg_.shard_count > 0)
    fail("transgraph", "the Transgraph of imager \"" + tb.imager +
                           "\" is one shard of a distributed build (C0 rows [" + std::to_string(tb.row_lo) +
                           ", " + std::to_string(tb.row_hi) +
                           ") only): assemble the shards with `drrlab transgraph merge` before rendering");
  if (request.want_L && !tb.path_length)
    fail(
        "render.channels",
        "channel \"L\" (needed by \"L\" and by attenuation.mu_air_per_mm != 0): the Transgraph of imager \"" +
            tb.imager + "\" was built without transgraph.path_length: true");
  pose.validate("pose");
  const int W = imager.cols, H = imager.rows;
  const auto names = pose.parameter_names();
  const size_t P = request.derivatives ? names.size() : 0;
  std::vector<std::string> channel_names = render_channel_names(request, pose);
  channel_names.push_back("valid");
  image.reset(W, H, channel_names);  // every pixel of every channel is written below
  // Pointers only once every channel exists (adding one may move the others).
  double* U_ch = request.want_U ? image.find("U")->data() : nullptr;
  double* L_ch = request.want_L ? image.find("L")->data() : nullptr;
  std::vector<double*> dU_ch;
  for (size_t n = 0; n < P; ++n) dU_ch.push_back(image.find("dU/d" + names[n])->data());
  double* valid_ch = image.find("valid")->data();

  const Eigen::Isometry3d T_tg_w = tb.T_tg_ct * pose.T_ct_w();
  const Mat3 R_tg_ct = tb.T_tg_ct.linear();
  const PoseJacobian jac = pose_jacobian(pose);
  const Vec3 p0 = T_tg_w * imager.source_w_mm;
  std::vector<Vec3> dp0(P);
  for (size_t n = 0; n < P; ++n) dp0[n] = R_tg_ct * jac.dp_ct(n, imager.source_w_mm);
  // Pixel centres are affine in (col, row): in TG p3 = e0 + col eu + row ev, and in the index frame of
  // the support box x3 = x0 + col xu + row xv (classify_segment, per pixel without matrix products).
  const Vec3 e0 = T_tg_w * imager.pixel_center_w(0, 0);
  const Vec3 eu = T_tg_w.linear() * (imager.du_mm * imager.u_w),
             ev = T_tg_w.linear() * (imager.dv_mm * imager.v_w);
  const Mat3 A_idx = tb.T_idx_tg.linear();
  const Vec3 xs = tb.T_idx_tg * p0, x0 = tb.T_idx_tg * e0, xu = A_idx * eu, xv = A_idx * ev;
  const double box_hi[3] = {static_cast<double>(tb.dims[0]), static_cast<double>(tb.dims[1]),
                            static_cast<double>(tb.dims[2])};
  // The pixel end's derivative in TG, dd_n = R_tg_ct dp_ct(n, p3_w) - dp0_n, is affine in (col, row) too:
  // dd_n = D0_n + col Du_n + row Dv_n. Per parameter, 12 plain doubles: D0, Du, Dv, dp0.
  std::vector<double> dJ(12 * P);
  for (size_t n = 0; n < P; ++n) {
    const Vec3 part[4] = {R_tg_ct * jac.dp_ct(n, imager.pixel_center_w(0, 0)) - dp0[n],
                          R_tg_ct * (jac.dR[n] * (imager.du_mm * imager.u_w)),
                          R_tg_ct * (jac.dR[n] * (imager.dv_mm * imager.v_w)), dp0[n]};
    for (int q = 0; q < 4; ++q)
      for (int c = 0; c < 3; ++c) dJ[12 * n + 3 * q + c] = part[q][c];
  }
  const double inv_ds = 1.0 / tb.ds_mm, inv_dc = 1.0 / tb.dc_mm;

  // render.precision "float32": U and valid by the AVX-512 float32 kernel
  // (reference/transgraph/fast_lookup.h), which hands the pixels it cannot decide safely in float back to the
  // float64 code below.
  tgfast::Table fast_table;
  const bool distorted = imager.distortion.has_value();
  const bool fast = float32_ && simd_ && P == 0 && !L_ch && !distorted && tgfast::available() &&
                    tgfast::make_table(tb, &fast_table);
  tgfast::Frame frame{};
  // Tiles of whole rows, at most 16 high: the kernel overlaps up to 16 blocks of a row (a 64-column tile gave
  // it four, and four times the per-call set-up: 10 to 20 % slower), and a pixel row reads about one C0 row
  // beyond the one before (the kernel prefetches it), so fewer tiles start cold.
  constexpr int kFastRowGrain = 16;
  if (fast) {
    const Vec3 D0 = e0 - p0, X0 = x0 - xs;
    double lo[3], hi[3];  // the support box relative to the source
    for (int a = 0; a < 3; ++a) {
      frame.D0[a] = D0[a], frame.Dv[a] = ev[a], frame.Du[a] = static_cast<float>(eu[a]);
      frame.X0[a] = X0[a], frame.Xv[a] = xv[a], frame.Xu[a] = static_cast<float>(xu[a]);
      lo[a] = -1.0 - xs[a], hi[a] = box_hi[a] - xs[a];
      frame.box_lo[a] = static_cast<float>(lo[a]);
      frame.box_hi[a] = static_cast<float>(hi[a]);
    }
    frame.Cs = static_cast<float>((p0.x() - tb.s_lo_mm) * inv_ds);
    frame.Ct = static_cast<float>((p0.y() - tb.t_lo_mm) * inv_ds);
    frame.Ks = static_cast<float>(-p0.z() * inv_ds);
    frame.Ka = static_cast<float>(tb.z_t_mm * inv_dc);
    frame.Ck = static_cast<float>(-tb.om.k_min);
    frame.Cl = static_cast<float>(-tb.om.l_min);
    frame.parallel_limit = kParallelLimit;
    tgfast::set_silhouette(frame, lo, hi, X0.data(), xu.data(), xv.data(), W, H);
  }

  // Templated on the value type and layout (with_table): no per-sample branch on them.
  with_table(tb, [&](const auto& values, auto layout_tag) {
    constexpr TransgraphLayout kLayout = decltype(layout_tag)::value;
    auto pixel = [&](int row, int col) {
      const size_t px = static_cast<size_t>(row) * W + col;
      // A distorted imager (core/imaging_model.h, Distortion) has no affine pixel centres: each is placed
      // through the model, and so is its derivative below.
      const Vec3 p3_w = distorted ? imager.pixel_center_w(col, row) : Vec3::Zero();
      const Vec3 p3 = distorted ? Vec3(T_tg_w * p3_w) : Vec3(e0 + col * eu + row * ev);
      const Vec3 d = p3 - p0;
      double U = 0, L = 0, grad[4] = {0, 0, 0, 0};
      bool valid = false, has_dU = false;
      // classify_segment on x(t) = xs + t (x3 - xs), support (-1, n) per axis.
      const Vec3 dx = distorted ? Vec3(tb.T_idx_tg * p3 - xs) : Vec3((x0 + col * xu + row * xv) - xs);
      double t_in = -std::numeric_limits<double>::infinity(), t_out = std::numeric_limits<double>::infinity();
      bool misses = false;
      for (int ax = 0; ax < 3; ++ax) {
        if (std::abs(dx[ax]) < 1e-300) {
          misses = misses || !(xs[ax] > -1.0 && xs[ax] < box_hi[ax]);
          continue;
        }
        const double inv = 1.0 / dx[ax];
        double t0 = (-1.0 - xs[ax]) * inv, t1 = (box_hi[ax] - xs[ax]) * inv;
        if (t0 > t1) std::swap(t0, t1);
        t_in = std::max(t_in, t0);
        t_out = std::min(t_out, t1);
      }
      misses = misses || !(t_in < t_out) || t_out <= 0.0 || t_in >= 1.0;
      if (misses) {
        valid = std::isfinite(d.squaredNorm());
      } else if (t_in >= 0.0 && t_out <= 1.0 && std::abs(d.z()) >= kParallelLimit * d.norm()) {
        // eq. 3.33 and 3.35: lambda at z = 0 and z = z_t; eq. 3.36-3.37: the crossings.
        const double inv_dz = 1.0 / d.z();
        const double lam0 = -p0.z() * inv_dz, lam1 = (tb.z_t_mm - p0.z()) * inv_dz;
        const Vec3 q0 = p0 + lam0 * d, q1 = p0 + lam1 * d;
        valid = interpolate_values<kLayout>(tb, values, q0.x(), q0.y(), q1.x(), q1.y(), &U,
                                            P ? grad : nullptr, inv_ds, inv_dc);
        if (valid && P) {
          // Per parameter (plain doubles: this runs 6 or 7 times a pixel):
          // dq = dp0 + dlam d + lam dd, dU = grad . (dq0.xy, dq1.xy).
          for (size_t n = 0; n < P; ++n) {
            const double* J = dJ.data() + 12 * n;  // D0 xyz, Du xyz, Dv xyz, dp0 xyz
            double ddx = J[0] + col * J[3] + row * J[6], ddy = J[1] + col * J[4] + row * J[7],
                   ddz = J[2] + col * J[5] + row * J[8];
            if (distorted) {
              const Vec3 dd = R_tg_ct * jac.dp_ct(n, p3_w) - dp0[n];
              ddx = dd.x(), ddy = dd.y(), ddz = dd.z();
            }
            const double dlam0 = (-J[11] - lam0 * ddz) * inv_dz, dlam1 = (-J[11] - lam1 * ddz) * inv_dz;
            const double dq0x = J[9] + dlam0 * d.x() + lam0 * ddx, dq0y = J[10] + dlam0 * d.y() + lam0 * ddy;
            const double dq1x = J[9] + dlam1 * d.x() + lam1 * ddx, dq1y = J[10] + dlam1 * d.y() + lam1 * ddy;
            dU_ch[n][px] = grad[0] * dq0x + grad[1] * dq0y + grad[2] * dq1x + grad[3] * dq1y;
          }
          has_dU = true;
        }
        if (valid && L_ch) L = tb.path_length_mm(p0, p3);
        if (!valid) U = 0;
      }
      if (U_ch) U_ch[px] = U;
      if (L_ch) L_ch[px] = L;
      if (!has_dU)
        for (size_t n = 0; n < P; ++n) dU_ch[n][px] = 0.0;
      valid_ch[px] = valid ? 1.0 : 0.0;
    };
    if (fast) {
      for_each_tile(
          H, W, request, stats,
          [&](const auto& rows, const auto& cols) {
            constexpr int kChunk = 256;
            int handed_back[kChunk];
            tgfast::PathCounts counts;
            int64_t handed = 0;
            for (int row = rows.begin(); row < rows.end(); ++row)
              for (int c = cols.begin(); c < cols.end(); c += kChunk) {
                const int c_end = std::min(c + kChunk, cols.end());
                const size_t px = static_cast<size_t>(row) * W;
                const int n = tgfast::render_row(fast_table, frame, row, c, c_end, U_ch ? U_ch + px : nullptr,
                                                 valid_ch + px, handed_back, &counts);
                for (int q = 0; q < n; ++q) pixel(row, handed_back[q]);
                handed += n;
              }
            fast_counts_.block += counts.block;
            fast_counts_.general += counts.general;
            fast_counts_.handed_back += handed;
            return int64_t{0};
          },
          kFastRowGrain, std::max(W, 1));
      return;
    }
    for_each_tile(H, W, request, stats, [&](const auto& rows, const auto& cols) {
      for (int row = rows.begin(); row < rows.end(); ++row)
        for (int col = cols.begin(); col < cols.end(); ++col) pixel(row, col);
      return int64_t{0};
    });
  });
}

namespace {
struct TransgraphHolder {
  std::unique_ptr<Transgraph> held;
};
class OwningTransgraphRenderer : private TransgraphHolder, public TransgraphRenderer {
 public:
  explicit OwningTransgraphRenderer(std::unique_ptr<Transgraph> tg)
      : TransgraphHolder{std::move(tg)}, TransgraphRenderer(*held) {}
};
}  // namespace

std::unique_ptr<Renderer> make_transgraph_renderer(const Scene& scene, const Volume& mu) {
  auto tg = std::make_unique<Transgraph>(read_transgraph(scene.render.transgraph));
  check_transgraph_matches(*tg, scene.render.transgraph, scene.imagers, mu);
  const bool want_L = scene.render.wants("L"), air = scene.mu_air_per_mm != 0.0;
  if (want_L || air)
    for (const auto& tb : tg->tables)
      if (!tb.path_length)
        fail(scene.render.transgraph.string(),
             std::string(want_L ? "render.channels \"L\"" : "attenuation.mu_air_per_mm != 0") +
                 " needs path lengths, but the Transgraph of imager \"" + tb.imager +
                 "\" was built without transgraph.path_length: true (rebuild it with it)");
  auto renderer = std::make_unique<OwningTransgraphRenderer>(std::move(tg));
  renderer->set_float32(scene.render.precision == "float32");
  return renderer;
}

}  // namespace drrlab
