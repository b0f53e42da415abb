#include "reference/transgraph/transgraph.h"
#include "reference/transgraph/fast_lookup.h"

#include <fcntl.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <tbb/blocked_range.h>
#include <tbb/info.h>
#include <tbb/parallel_for.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <limits>
#include <set>
#include <string_view>

#include "drrlab/version.h"
#include "reference/exact_caster.h"
#include "reference/trilinear.h"
#include "core/atomic_file.h"
#include "core/error.h"
#include "core/hash.h"
#include "core/numerics.h"
#include "core/strict_json.h"

namespace drrlab {

using nlohmann::json;

namespace {

constexpr double kParallelLimit = 1e-6;  // |dz| / |d| below this: not representable

// Strict JSON reading shared with the scene parser (src/strict_json.h).
using StrictObject = strict_json::Fields;
using strict_json::number;
using strict_json::string;

// Corner n (bit 0: x, bit 1: y, bit 2: z) of the trilinear support box (-1, dims) in CT.
Vec3 support_corner_ct(const Volume& mu, int n) {
  const Vec3 x((n & 1) ? double(mu.dims[0]) : -1.0, (n & 2) ? double(mu.dims[1]) : -1.0,
               (n & 4) ? double(mu.dims[2]) : -1.0);
  return mu.T_ct_ijk() * x;
}

// The poses sampled across the range: `levels` points per parameter, corners included.
std::vector<Pose> sample_poses(const TransgraphSettings& st) {
  const size_t P = st.nominal_pose.values.size();
  const int L = st.pose_samples;
  size_t count = 1;
  for (size_t p = 0; p < P; ++p) count *= static_cast<size_t>(L);
  std::vector<Pose> poses;
  poses.reserve(count);
  for (size_t n = 0; n < count; ++n) {
    Pose pose = st.nominal_pose;
    size_t r = n;
    for (size_t p = 0; p < P; ++p) {
      const int level = static_cast<int>(r % static_cast<size_t>(L));
      r /= static_cast<size_t>(L);
      const auto& range = st.pose_range[p];
      pose.values[p] += range[0] + (range[1] - range[0]) * level / (L - 1);
    }
    poses.push_back(pose);
  }
  return poses;
}

// C0 crossing of the line from src through p (TG). Throws when p is on the source's side
// beyond it (the projection would flip).
Eigen::Vector2d project_to_c0(const Vec3& src, const Vec3& p, const std::string& what) {
  const double denom = p.z() - src.z();
  const double lambda = -src.z() / denom;
  if (!(std::abs(denom) > 1e-9) || !(lambda > 0) || !std::isfinite(lambda))
    fail(what,
         "the source comes too close to the C0 plane of the Transgraph at a pose of the range "
         "(the pose range is too large for one Transgraph)");
  return (src + lambda * (p - src)).head<2>();
}

struct Box2 {
  Eigen::Vector2d lo{std::numeric_limits<double>::infinity(), std::numeric_limits<double>::infinity()};
  Eigen::Vector2d hi = -lo;
  void add(const Eigen::Vector2d& p) {
    lo = lo.cwiseMin(p);
    hi = hi.cwiseMax(p);
  }
};

}  // namespace

bool parse_transgraph_value_type(const std::string& name, TransgraphValueType* type) {
  if (name == "float32")
    *type = TransgraphValueType::kFloat32;
  else if (name == "float16")
    *type = TransgraphValueType::kFloat16;
  else if (name == "quantised16" || name == "quantized16")
    *type = TransgraphValueType::kQuantised16;
  else
    return false;
  return true;
}

const char* to_string(TransgraphValueType type) {
  switch (type) {
    case TransgraphValueType::kFloat32:
      return "float32";
    case TransgraphValueType::kFloat16:
      return "float16";
    case TransgraphValueType::kQuantised16:
      return "quantised16";
  }
  return "?";
}

bool parse_transgraph_layout(const std::string& name, TransgraphLayout* layout) {
  if (name == "naive")
    *layout = TransgraphLayout::kNaive;
  else if (name == "blocked")
    *layout = TransgraphLayout::kBlocked;
  else if (name == "offset-major")
    *layout = TransgraphLayout::kOffsetMajor;
  else
    return false;
  return true;
}

const char* to_string(TransgraphLayout layout) {
  return layout == TransgraphLayout::kBlocked       ? "blocked"
         : layout == TransgraphLayout::kOffsetMajor ? "offset-major"
                                                    : "naive";
}

namespace {

// quantised16 (header "Value types"): the scale and offset from the minimum and maximum of
// finite values (accumulated over parts: shards), and the rounding of one value.
struct QuantRange {
  double lo = std::numeric_limits<double>::infinity(), hi = -std::numeric_limits<double>::infinity();
  void add(const float* v, size_t n) {
    for (size_t i = 0; i < n; ++i)
      if (std::isfinite(v[i])) lo = std::min<double>(lo, v[i]), hi = std::max<double>(hi, v[i]);
  }
  double offset() const { return lo <= hi ? lo : 0.0; }
  double scale() const { return lo < hi ? (hi - lo) / 65535.0 : 0.0; }
};
inline uint16_t quantise(float v, double scale, double offset) {
  if (!(scale > 0)) return 0;
  const double q = std::round((static_cast<double>(v) - offset) / scale);
  if (!(q > 0)) return 0;  // NaN too
  return q >= 65535.0 ? uint16_t{65535} : static_cast<uint16_t>(q);
}
// n values of a 16-bit `type` from float32 into out.
void encode16(TransgraphValueType type, const float* in, size_t n, double scale, double offset,
              uint16_t* out) {
  if (type == TransgraphValueType::kFloat16)
    for (size_t i = 0; i < n; ++i) out[i] = half_from_float(in[i]);
  else
    for (size_t i = 0; i < n; ++i) out[i] = quantise(in[i], scale, offset);
}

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

TransgraphSettings parse_transgraph_settings(const Scene& scene) {
  const std::string file = scene.file.string();
  if (!scene.json.is_object() || !scene.json.contains("transgraph"))
    fail(file, "transgraph: missing (drrlab transgraph build needs the scene's \"transgraph\" section)");
  StrictObject f(scene.json.at("transgraph"), "transgraph", file);
  TransgraphSettings st;
  {
    StrictObject p(f.required("nominal_pose"), "transgraph.nominal_pose", file);
    const std::string kind = string(p.required("parameterization"), file, p.child("parameterization"));
    if (kind == "euler")
      st.nominal_pose.parameterization = PoseParameterization::Euler;
    else if (kind == "quaternion")
      st.nominal_pose.parameterization = PoseParameterization::Quaternion;
    else
      fail(file, p.child("parameterization") + ": must be \"euler\" or \"quaternion\", got \"" + kind + "\"");
    const json& vals = p.required("values");
    if (!vals.is_array()) fail(file, p.child("values") + ": must be an array of numbers");
    st.nominal_pose.values.clear();
    for (size_t n = 0; n < vals.size(); ++n)
      st.nominal_pose.values.push_back(
          number(vals[n], file, p.child("values") + "[" + std::to_string(n) + "]"));
    if (const json* c = p.optional("center")) {
      if (!c->is_array() || c->size() != 3) fail(file, p.child("center") + ": must be an array of 3 numbers");
      for (int n = 0; n < 3; ++n)
        st.nominal_pose.center_w_mm[n] =
            number((*c)[n], file, p.child("center") + "[" + std::to_string(n) + "]");
    }
    p.finish();
    st.nominal_pose.validate(file + ": transgraph.nominal_pose");
  }
  const json& range = f.required("pose_range");
  const size_t P = st.nominal_pose.values.size();
  if (!range.is_array() || range.size() != P)
    fail(file, "transgraph.pose_range: must be an array of " + std::to_string(P) +
                   " [lo, hi] intervals (one per nominal_pose value)");
  for (size_t n = 0; n < P; ++n) {
    const std::string path = "transgraph.pose_range[" + std::to_string(n) + "]";
    if (!range[n].is_array() || range[n].size() != 2) fail(file, path + ": must be [lo, hi]");
    const double lo = number(range[n][0], file, path + "[0]"), hi = number(range[n][1], file, path + "[1]");
    if (lo > hi) fail(file, path + ": lo must not exceed hi");
    st.pose_range.push_back({lo, hi});
  }
  if (const json* z = f.optional("z_t")) {
    st.z_t_mm = number(*z, file, "transgraph.z_t");
    if (!(st.z_t_mm > 0)) fail(file, "transgraph.z_t: must be > 0 (mm)");
  }
  if (const json* i = f.optional("integrator")) {
    st.integrator = string(*i, file, "transgraph.integrator");
    if (st.integrator != "exact" && st.integrator != "trilinear")
      fail(file, "transgraph.integrator: must be \"exact\" or \"trilinear\", got \"" + st.integrator + "\"");
  }
  if (const json* v = f.optional("value_type")) {
    st.value_type = string(*v, file, "transgraph.value_type");
    TransgraphValueType type;
    if (!parse_transgraph_value_type(st.value_type, &type))
      fail(file, "transgraph.value_type: must be \"float32\", \"float16\" or \"quantised16\", got \"" +
                     st.value_type + "\"");
    st.value_type = to_string(type);  // quantized16 -> quantised16
  }
  for (auto [key, out] :
       {std::pair{"c0_spacing_mm", &st.c0_spacing_mm}, std::pair{"c1_spacing_mm", &st.c1_spacing_mm}})
    if (const json* v = f.optional(key)) {
      *out = number(*v, file, f.child(key));
      if (!(*out > 0)) fail(file, f.child(key) + ": must be > 0 (mm)");
    }
  if (const json* v = f.optional("layout")) {
    st.layout = string(*v, file, "transgraph.layout");
    TransgraphLayout layout;
    if (!parse_transgraph_layout(st.layout, &layout))
      fail(file, "transgraph.layout: must be \"offset-major\", \"blocked\" or \"naive\", got \"" + st.layout + "\"");
  }
  if (const json* v = f.optional("path_length")) {
    if (!v->is_boolean()) fail(file, "transgraph.path_length: must be true or false");
    st.path_length = v->get<bool>();
  }
  if (const json* v = f.optional("pose_samples")) {
    if (!v->is_number_integer() || v->get<int64_t>() < 2 || v->get<int64_t>() > 9)
      fail(file, "transgraph.pose_samples: must be an integer from 2 to 9");
    st.pose_samples = v->get<int>();
  }
  f.finish();
  return st;
}

// ---------------------------------------------------------------------------------
// Lookup
// ---------------------------------------------------------------------------------

bool TransgraphTable::interpolate(double s, double t, double u, double v, double* U, double* grad) const {
  return with_table(*this, [&](const auto& values, auto layout) {
    return interpolate_values<decltype(layout)::value>(*this, values, s, t, u, v, U, grad, 1.0 / ds_mm, 1.0 / dc_mm);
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
// Planning and building
// ---------------------------------------------------------------------------------

TransgraphPlan plan_transgraph(const Volume& mu, const Imager& imager, const TransgraphSettings& st) {
  const std::string what = "transgraph (imager \"" + imager.name + "\")";
  if (st.pose_range.size() != st.nominal_pose.values.size())
    fail(what, "pose_range must have one interval per nominal pose value");
  if (st.pose_samples < 2) fail(what, "pose_samples must be >= 2");
  TransgraphPlan plan;
  TransgraphTable& tb = plan.table;
  tb.imager = imager.name;
  tb.z_t_mm = st.z_t_mm;
  tb.dims = mu.dims;
  if (!parse_transgraph_layout(st.layout, &tb.layout)) fail(what, "unknown layout \"" + st.layout + "\"");
  tb.path_length = st.path_length;
  tb.L_pad = st.integrator == "exact" ? 0.5 : 1.0;

  // Frame TG (header): at the nominal pose, expressed in CT.
  const Eigen::Isometry3d T_ct_w0 = st.nominal_pose.T_ct_w();
  const Vec3 src_ct = T_ct_w0 * imager.source_w_mm, det_ct = T_ct_w0 * imager.center_w_mm;
  const Vec3 z = (det_ct - src_ct).normalized();
  const Vec3 u_ct = T_ct_w0.linear() * imager.u_w;
  const Vec3 x_raw = u_ct - u_ct.dot(z) * z;
  if (!(x_raw.norm() > 1e-6)) fail(what, "the detector's u axis is parallel to the central ray");
  const Vec3 x = x_raw.normalized(), y = z.cross(x);
  Mat3 R_tg_ct;
  R_tg_ct.row(0) = x.transpose();
  R_tg_ct.row(1) = y.transpose();
  R_tg_ct.row(2) = z.transpose();
  const Vec3 c_ct = mu.center_ct_mm();
  tb.T_tg_ct.setIdentity();
  tb.T_tg_ct.linear() = R_tg_ct;
  tb.T_tg_ct.translation() = -R_tg_ct * c_ct;
  tb.T_idx_tg = mu.T_ijk_ct() * tb.T_tg_ct.inverse();

  // Spacings (header).
  double R_mm = 0;
  std::array<Vec3, 8> corners_tg;
  for (int n = 0; n < 8; ++n) {
    corners_tg[n] = tb.T_tg_ct * support_corner_ct(mu, n);
    R_mm = std::max(R_mm, corners_tg[n].norm());
  }
  tb.ds_mm = st.c0_spacing_mm > 0 ? st.c0_spacing_mm : mu.spacing_mm.minCoeff();
  tb.dc_mm = st.c1_spacing_mm > 0 ? st.c1_spacing_mm : st.z_t_mm * tb.ds_mm / R_mm;

  // Active region of C0 over the sampled poses (seed sec. 3.3.1).
  const std::vector<Pose> poses = sample_poses(st);
  std::vector<Vec3> sources_tg, det_corners_tg;
  Box2 vol_box, det_box;
  for (const Pose& pose : poses) {
    const Eigen::Isometry3d T_tg_w = tb.T_tg_ct * pose.T_ct_w();
    const Vec3 src = T_tg_w * imager.source_w_mm;
    sources_tg.push_back(src);
    for (const Vec3& c : corners_tg) vol_box.add(project_to_c0(src, c, what));
    for (int n = 0; n < 4; ++n) {
      const Vec3 p_w =
          imager.pixel_center_w((n & 1) ? imager.cols - 0.5 : -0.5, (n & 2) ? imager.rows - 0.5 : -0.5);
      det_box.add(project_to_c0(src, T_tg_w * p_w, what));
      det_corners_tg.push_back(T_tg_w * p_w);
    }
  }
  // Trimming to the detector needs it beyond C0 at every sampled pose (and the source before it).
  bool trim = st.trim_to_detector;
  double min_det_z = std::numeric_limits<double>::infinity();
  for (const Vec3& c : det_corners_tg) min_det_z = std::min(min_det_z, c.z());
  for (const Vec3& src : sources_tg) trim = trim && src.z() < 0;
  trim = trim && min_det_z > 0;
  Eigen::Vector2d lo = vol_box.lo.cwiseMax(det_box.lo), hi = vol_box.hi.cwiseMin(det_box.hi);
  if (!(lo.x() < hi.x() && lo.y() < hi.y()))
    fail(what, "the volume's shadow misses the detector at every pose");
  const Eigen::Vector2d margin = Eigen::Vector2d::Constant(2 * tb.ds_mm) + 0.05 * (hi - lo);
  lo -= margin;
  hi += margin;
  const double ns_f = std::ceil((hi.x() - lo.x()) / tb.ds_mm) + 1,
               nt_f = std::ceil((hi.y() - lo.y()) / tb.ds_mm) + 1;
  if (!(ns_f * nt_f < 2e9)) fail(what, "the C0 grid is too large (increase c0_spacing_mm)");
  tb.ns = static_cast<int32_t>(ns_f);
  tb.nt = static_cast<int32_t>(nt_f);
  tb.s_lo_mm = lo.x();
  tb.t_lo_mm = lo.y();

  // C1 offset boxes per C0 sample.
  double min_abs_z = std::numeric_limits<double>::infinity();
  for (const Vec3& s : sources_tg) min_abs_z = std::min(min_abs_z, std::abs(s.z()));
  const double step_widen = tb.ds_mm * st.z_t_mm / min_abs_z;
  const double det_step_widen = trim ? tb.ds_mm * st.z_t_mm / min_det_z : 0.0;  // the detector box's
  tb.sub.resize(static_cast<size_t>(tb.ns) * tb.nt);
  tbb::parallel_for(
      tbb::blocked_range<int64_t>(0, static_cast<int64_t>(tb.sub.size()), 64),
      [&](const tbb::blocked_range<int64_t>& r) {
        for (int64_t n = r.begin(); n < r.end(); ++n) {
          const double s = tb.s_lo_mm + (n % tb.ns) * tb.ds_mm, t = tb.t_lo_mm + (n / tb.ns) * tb.ds_mm;
          Box2 box;
          for (const Vec3& src : sources_tg)  // a = z_t (s - src_x) / (0 - src_z), alike b
            box.add(Eigen::Vector2d(s - src.x(), t - src.y()) * (st.z_t_mm / -src.z()));
          TransgraphSubArray& sa = tb.sub[static_cast<size_t>(n)];
          if (trim) {  // rays from (s, t, 0) to the detector corners: a = z_t (c_x - s) / c_z, alike b
            Box2 det;
            for (const Vec3& c : det_corners_tg)
              det.add(Eigen::Vector2d(c.x() - s, c.y() - t) * (st.z_t_mm / c.z()));
            // Each box widened by its own change over one C0 step (the source box below): the
            // intersection of the widened boxes holds every ray of both neighbouring samples.
            box.lo = box.lo.cwiseMax(det.lo - Eigen::Vector2d::Constant(det_step_widen - step_widen));
            box.hi = box.hi.cwiseMin(det.hi + Eigen::Vector2d::Constant(det_step_widen - step_widen));
            // The boxes do not meet even one C0 step away: no ray of the range passes here.
            if (!(box.lo.x() <= box.hi.x() + 2 * step_widen && box.lo.y() <= box.hi.y() + 2 * step_widen)) {
              sa = TransgraphSubArray{};
              continue;
            }
            for (int ax = 0; ax < 2; ++ax)  // they nearly meet: keep the gap between them
              if (box.lo[ax] > box.hi[ax]) std::swap(box.lo[ax], box.hi[ax]);
          }
          const Eigen::Vector2d w = Eigen::Vector2d::Constant(step_widen) + 0.05 * (box.hi - box.lo);
          const Eigen::Vector2d a_lo = (box.lo - w) / tb.dc_mm, a_hi = (box.hi + w) / tb.dc_mm;
          sa.k_lo = static_cast<int32_t>(std::floor(a_lo.x())) - 1;
          sa.l_lo = static_cast<int32_t>(std::floor(a_lo.y())) - 1;
          sa.nk = static_cast<int32_t>(std::ceil(a_hi.x())) + 1 - sa.k_lo + 1;
          sa.nl = static_cast<int32_t>(std::ceil(a_hi.y())) + 1 - sa.l_lo + 1;
        }
      });
  int64_t offset = 0;
  for (auto& sa : tb.sub) {
    sa.offset = offset;
    offset += static_cast<int64_t>(sa.nk) * sa.nl;
  }
  tb.value_count = offset;
  plan.sample_count = offset;
  if (tb.layout == TransgraphLayout::kOffsetMajor) index_offset_major(tb, what);
  return plan;
}

namespace {

// Integrates one sample (header "Samples").
class SampleIntegrator {
 public:
  SampleIntegrator(const Volume& mu, const std::string& integrator) : use_exact_(integrator == "exact") {
    if (use_exact_) {
      exact_ = std::make_unique<ExactCaster>(mu);
      T_grid_w_ = exact_->T_grid_w(Pose{});
    } else {
      trilinear_ = std::make_unique<TrilinearIntegrator>(mu);
    }
    half_diag_mm_ = 0;
    for (int n = 0; n < 8; ++n)
      half_diag_mm_ = std::max(half_diag_mm_, (support_corner_ct(mu, n) - mu.center_ct_mm()).norm());
  }
  double value(const TransgraphTable& tb, const Eigen::Isometry3d& T_ct_tg, double s, double t, double a,
               double b) const {
    const Vec3 q0(s, t, 0), q1(s + a, t + b, tb.z_t_mm);
    const Vec3 d = (q1 - q0).normalized();
    const double L = q0.norm() + half_diag_mm_ + 10.0;
    const Vec3 a_ct = T_ct_tg * (q0 - L * d), b_ct = T_ct_tg * (q0 + L * d);  // = world at the identity pose
    if (use_exact_) return exact_->integrate(T_grid_w_, a_ct, b_ct).U;
    return trilinear_->integrate(Pose{}, a_ct, b_ct).U;
  }

 private:
  bool use_exact_;
  std::unique_ptr<ExactCaster> exact_;
  std::unique_ptr<TrilinearIntegrator> trilinear_;
  Eigen::Affine3d T_grid_w_;
  double half_diag_mm_;
};

void fill_sub_array(TransgraphTable& tb, const SampleIntegrator& si, const Eigen::Isometry3d& T_ct_tg,
                    int64_t n) {
  const TransgraphSubArray& sa = tb.sub[static_cast<size_t>(n)];
  const double s = tb.s_lo_mm + (n % tb.ns) * tb.ds_mm, t = tb.t_lo_mm + (n / tb.ns) * tb.ds_mm;
  const int32_t i = static_cast<int32_t>(n % tb.ns), j = static_cast<int32_t>(n / tb.ns);
  float* out = tb.owned_values.data() - tb.value_lo;  // offset-major tables are never partial
  for (int32_t l = 0; l < sa.nl; ++l)
    for (int32_t k = 0; k < sa.nk; ++k)
      out[transgraph_value_index(tb, i, j, k, l)] =
          static_cast<float>(si.value(tb, T_ct_tg, s, t, (sa.k_lo + k) * tb.dc_mm, (sa.l_lo + l) * tb.dc_mm));
}

// First value offset of C0 row j (value_count past the last row).
int64_t row_value_offset(const TransgraphTable& tb, int32_t j) {
  return j >= tb.nt ? tb.value_count : tb.sub[static_cast<size_t>(j) * static_cast<size_t>(tb.ns)].offset;
}

// Fills the sub-arrays of C0 rows [row_lo, row_hi) into owned_values = values [value_lo, value_hi).
void fill_rows(TransgraphTable& tb, const Volume& mu, const std::string& integrator, int32_t row_lo,
               int32_t row_hi, ProgressReporter* progress) {
  DRRLAB_CHECK(0 <= row_lo && row_lo <= row_hi && row_hi <= tb.nt, "row range out of the C0 grid");
  DRRLAB_CHECK(tb.sub.size() == static_cast<size_t>(tb.ns) * static_cast<size_t>(tb.nt), "table not planned");
  const SampleIntegrator si(mu, integrator);
  const Eigen::Isometry3d T_ct_tg = tb.T_tg_ct.inverse();
  tb.row_lo = row_lo;
  tb.row_hi = row_hi;
  tb.value_lo = row_value_offset(tb, row_lo);
  tb.value_hi = row_value_offset(tb, row_hi);
  tb.owned_values.assign(static_cast<size_t>(tb.value_hi - tb.value_lo), 0.0f);
  tb.values = tb.owned_values.data();
  const int64_t n_lo = static_cast<int64_t>(row_lo) * tb.ns, n_hi = static_cast<int64_t>(row_hi) * tb.ns;
  tbb::parallel_for(tbb::blocked_range<int64_t>(n_lo, n_hi, 16), [&](const tbb::blocked_range<int64_t>& r) {
    int64_t work = 0;
    for (int64_t n = r.begin(); n < r.end(); ++n) {
      fill_sub_array(tb, si, T_ct_tg, n);
      work += static_cast<int64_t>(tb.sub[static_cast<size_t>(n)].nk) * tb.sub[static_cast<size_t>(n)].nl;
    }
    if (progress) progress->add(work);
  });
}

}  // namespace

std::array<int32_t, 2> transgraph_shard_rows(int32_t nt, int32_t index, int32_t count) {
  DRRLAB_CHECK(count >= 1 && index >= 0 && index < count && nt >= 0, "bad shard");
  auto edge = [nt, count](int64_t i) { return static_cast<int32_t>(static_cast<int64_t>(nt) * i / count); };
  return {edge(index), edge(index + 1)};
}

std::array<int32_t, 2> parse_transgraph_shard(const std::string& text, const std::string& what) {
  const std::string usage =
      "expected I/N with integers 0 <= I < N (shard I of N, e.g. 0/4), got \"" + text + "\"";
  const size_t slash = text.find('/');
  auto number = [&](const std::string& part) {
    if (part.empty() || part.size() > 9 || part.find_first_not_of("0123456789") != std::string::npos)
      fail(what, usage);
    return static_cast<int32_t>(std::stol(part));
  };
  if (slash == std::string::npos) fail(what, usage);
  const int32_t i = number(text.substr(0, slash)), n = number(text.substr(slash + 1));
  if (n < 1) fail(what, usage + ": N must be >= 1");
  if (i >= n) fail(what, usage + ": I must be below N");
  return {i, n};
}

void fill_transgraph(TransgraphTable& tb, const Volume& mu, const std::string& integrator,
                     ProgressReporter* progress) {
  fill_rows(tb, mu, integrator, 0, tb.nt, progress);
  tb.partial = false;
}

void fill_transgraph_rows(TransgraphTable& tb, const Volume& mu, const std::string& integrator,
                          int32_t row_lo, int32_t row_hi, ProgressReporter* progress) {
  fill_rows(tb, mu, integrator, row_lo, row_hi, progress);
  tb.partial = true;
}

void encode_transgraph_values(TransgraphTable& tb, TransgraphValueType type) {
  if (type == TransgraphValueType::kFloat32) return;
  DRRLAB_CHECK(!tb.partial && tb.value_type == TransgraphValueType::kFloat32 &&
                   static_cast<int64_t>(tb.owned_values.size()) == tb.value_count,
               "encode_transgraph_values needs a complete table of owned float32 values");
  const size_t n = tb.owned_values.size();
  QuantRange range;
  if (type == TransgraphValueType::kQuantised16) range.add(tb.owned_values.data(), n);
  tb.value_scale = range.scale();
  tb.value_offset = range.offset();
  tb.owned_values16.resize(n);
  encode16(type, tb.owned_values.data(), n, tb.value_scale, tb.value_offset, tb.owned_values16.data());
  std::vector<float>().swap(tb.owned_values);
  tb.values = nullptr;
  tb.values16 = tb.owned_values16.data();
  tb.value_type = type;
}

void index_offset_major(TransgraphTable& tb, const std::string& what) {
  const std::string why = ": the sub-array boxes are not separable into per-column and per-row ranges, which "
                          "layout \"offset-major\" needs";
  // Per column i the (k) range and per row j the (l) range, from the first non-empty record.
  std::vector<std::array<int32_t, 2>> K(static_cast<size_t>(tb.ns), {0, 0}), L(static_cast<size_t>(tb.nt), {0, 0});
  for (int32_t j = 0; j < tb.nt; ++j)
    for (int32_t i = 0; i < tb.ns; ++i) {
      const TransgraphSubArray& sa = tb.at(i, j);
      if (sa.nk == 0 || sa.nl == 0) continue;
      if (K[i][1] == 0) K[i] = {sa.k_lo, sa.nk};
      if (L[j][1] == 0) L[j] = {sa.l_lo, sa.nl};
    }
  for (int32_t j = 0; j < tb.nt; ++j)
    for (int32_t i = 0; i < tb.ns; ++i) {
      const TransgraphSubArray& sa = tb.at(i, j);
      const bool empty = sa.nk == 0 || sa.nl == 0;
      if (empty != (K[i][1] == 0 || L[j][1] == 0) ||
          (!empty && (sa.k_lo != K[i][0] || sa.nk != K[i][1] || sa.l_lo != L[j][0] || sa.nl != L[j][1])))
        fail(what, "C0 sample (" + std::to_string(i) + ", " + std::to_string(j) + ")" + why);
    }
  // The samples storing each k (columns) and each l (rows): contiguous intervals.
  auto invert = [&](const std::vector<std::array<int32_t, 2>>& R, int32_t* lo_out, std::vector<int32_t>& first,
                    std::vector<int32_t>& count, const char* axis) {
    int32_t lo = std::numeric_limits<int32_t>::max(), hi = std::numeric_limits<int32_t>::min();
    for (const auto& r : R)
      if (r[1] > 0) lo = std::min(lo, r[0]), hi = std::max(hi, r[0] + r[1]);
    if (lo > hi) lo = hi = 0;
    *lo_out = lo;
    first.assign(static_cast<size_t>(hi - lo), 0);
    count.assign(static_cast<size_t>(hi - lo), 0);
    for (int32_t q = 0; q < static_cast<int32_t>(R.size()); ++q)
      for (int32_t k = R[q][0]; k < R[q][0] + R[q][1]; ++k) {
        const size_t kk = static_cast<size_t>(k - lo);
        if (count[kk] == 0) first[kk] = q;
        if (first[kk] + count[kk] != q)
          fail(what, std::string("the C0 samples storing one ") + axis + " offset are not contiguous" + why);
        ++count[kk];
      }
  };
  TransgraphOffsetMajor& om = tb.om;
  invert(K, &om.k_min, om.i0, om.ni, "a");
  invert(L, &om.l_min, om.j0, om.nj, "b");
  om.pi.assign(om.ni.size() + 1, 0);
  om.pj.assign(om.nj.size() + 1, 0);
  for (size_t k = 0; k < om.ni.size(); ++k) om.pi[k + 1] = om.pi[k] + om.ni[k];
  for (size_t l = 0; l < om.nj.size(); ++l) om.pj[l + 1] = om.pj[l] + om.nj[l];
  om.NI = om.pi.back();
  if (om.NI * om.pj.back() != tb.value_count)
    fail(what, "offset-major index does not cover the table's " + std::to_string(tb.value_count) + " values" + why);
  tgfast::build_index(om);
}

void place_on_huge_pages(TransgraphTable& tb) {
  if (tb.partial || tb.value_count <= 0) return;
  const bool f32 = tb.value_type == TransgraphValueType::kFloat32;
  const void* from = f32 ? static_cast<const void*>(tb.values) : static_cast<const void*>(tb.values16);
  if (!from) return;
  const size_t bytes = static_cast<size_t>(tb.value_count) * transgraph_value_bytes(tb.value_type);
  constexpr size_t kHuge = size_t{2} << 20;
  if (bytes < 4 * kHuge) return;
  const size_t total = bytes + kHuge;
  void* raw = ::mmap(nullptr, total, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
  if (raw == MAP_FAILED) return;
  char* aligned = reinterpret_cast<char*>((reinterpret_cast<uintptr_t>(raw) + kHuge - 1) & ~(uintptr_t{kHuge} - 1));
  (void)::madvise(aligned, (bytes + kHuge - 1) & ~(kHuge - 1), MADV_HUGEPAGE);  // before the first touch
  std::memcpy(aligned, from, bytes);
  tb.huge_values = std::shared_ptr<const void>(aligned, [raw, total](const void*) { ::munmap(raw, total); });
  if (f32)
    tb.values = reinterpret_cast<const float*>(aligned);
  else
    tb.values16 = reinterpret_cast<const uint16_t*>(aligned);
  std::vector<float>().swap(tb.owned_values);
  std::vector<uint16_t>().swap(tb.owned_values16);
}

int64_t transgraph_value_index(const TransgraphTable& tb, int32_t i, int32_t j, int64_t kk, int64_t ll) {
  const TransgraphSubArray& sa = tb.at(i, j);
  if (tb.layout == TransgraphLayout::kOffsetMajor) return tb.om.index(i, j, sa.k_lo + kk, sa.l_lo + ll);
  return transgraph_value_index(sa, tb.layout, kk, ll);
}

TransgraphTable relayout_transgraph(const TransgraphTable& in, TransgraphLayout layout) {
  DRRLAB_CHECK(!in.partial, "relayout_transgraph needs a complete table");
  TransgraphTable out = in;
  out.layout = layout;
  const bool f32 = in.value_type == TransgraphValueType::kFloat32;
  out.owned_values.clear();
  out.owned_values16.clear();
  if (f32)
    out.owned_values.resize(static_cast<size_t>(in.value_count));
  else
    out.owned_values16.resize(static_cast<size_t>(in.value_count));
  if (layout == TransgraphLayout::kOffsetMajor) index_offset_major(out, "relayout_transgraph");
  for (int32_t j = 0; j < in.nt; ++j)
    for (int32_t i = 0; i < in.ns; ++i) {
      const TransgraphSubArray& sa = in.at(i, j);
      for (int32_t l = 0; l < sa.nl; ++l)
        for (int32_t k = 0; k < sa.nk; ++k) {
          const auto from = static_cast<size_t>(transgraph_value_index(in, i, j, k, l));
          const auto to = static_cast<size_t>(transgraph_value_index(out, i, j, k, l));
          if (f32)
            out.owned_values[to] = in.values[from];
          else
            out.owned_values16[to] = in.values16[from];
        }
    }
  out.values = f32 ? out.owned_values.data() : nullptr;
  out.values16 = f32 ? nullptr : out.owned_values16.data();
  out.huge_values.reset();
  place_on_huge_pages(out);
  return out;
}

TransgraphTable convert_transgraph_values(const TransgraphTable& in, TransgraphValueType type) {
  DRRLAB_CHECK(!in.partial && in.value_type == TransgraphValueType::kFloat32,
               "convert_transgraph_values needs a complete float32 table");
  TransgraphTable out = in;
  out.owned_values16.clear();
  out.owned_values.assign(in.values, in.values + in.value_count);
  out.values = out.owned_values.data();
  out.huge_values.reset();
  encode_transgraph_values(out, type);
  place_on_huge_pages(out);
  return out;
}

Transgraph build_transgraph(const Volume& mu, const std::vector<Imager>& imagers,
                            const TransgraphSettings& st, const TransgraphBuildOptions& options) {
  const bool sharded = options.shard_count > 0;
  if (options.shard_count < 0 ||
      (sharded && (options.shard_index < 0 || options.shard_index >= options.shard_count)))
    fail("transgraph", "bad shard " + std::to_string(options.shard_index) + "/" +
                           std::to_string(options.shard_count) + " (need 0 <= I < N)");
  Transgraph tg;
  tg.settings = st;
  if (sharded) {
    tg.shard_index = options.shard_index;
    tg.shard_count = options.shard_count;
  }
  TransgraphValueType type;
  if (!parse_transgraph_value_type(st.value_type, &type))
    fail("transgraph", "unknown value type \"" + st.value_type + "\"");
  std::vector<TransgraphPlan> plans;
  std::vector<std::array<int32_t, 2>> rows;  // per plan: the C0 rows to fill
  int64_t total = 0, table_bytes = 0, largest = 0;
  for (const auto& im : imagers) {
    plans.push_back(plan_transgraph(mu, im, st));
    // A shard's slice of an offset-major table is filled in naive order (its C0 rows are then one
    // run of values); the merge re-orders the whole table (merge_transgraph_shards).
    if (sharded && plans.back().table.layout == TransgraphLayout::kOffsetMajor)
      plans.back().table.layout = TransgraphLayout::kNaive;
    const TransgraphTable& tb = plans.back().table;
    rows.push_back(sharded ? transgraph_shard_rows(tb.nt, options.shard_index, options.shard_count)
                           : std::array<int32_t, 2>{0, tb.nt});
    const int64_t count = row_value_offset(tb, rows.back()[1]) - row_value_offset(tb, rows.back()[0]);
    total += count;
    largest = std::max(largest, count);
    table_bytes += static_cast<int64_t>(tb.sub.size() * sizeof(TransgraphSubArray));
  }
  // Memory: the values in their stored type (a shard's slice stays float32), plus, for a 16-bit
  // type, one table's float32 values while it is filled, before its conversion.
  const size_t value_bytes = sharded ? sizeof(float) : transgraph_value_bytes(type);
  const double stored_bytes = static_cast<double>(total) * value_bytes + static_cast<double>(table_bytes);
  const double bytes =
      stored_bytes + (value_bytes == sizeof(float) ? 0.0 : static_cast<double>(largest) * sizeof(float));
  // Estimated time: a few hundred sample rays of the first plan, spread over its C0 grid.
  double est_s = 0;
  if (!plans.empty() && total > 0 && !plans[0].table.sub.empty()) {
    const SampleIntegrator si(mu, st.integrator);
    const TransgraphTable& tb = plans[0].table;
    const Eigen::Isometry3d T_ct_tg = tb.T_tg_ct.inverse();
    const int kProbe = 256;
    const auto t0 = std::chrono::steady_clock::now();
    double sink = 0;
    for (int p = 0; p < kProbe; ++p) {
      const int64_t n = (static_cast<int64_t>(p) * 7919) % static_cast<int64_t>(tb.sub.size());
      const auto& sa = tb.sub[static_cast<size_t>(n)];
      sink += si.value(tb, T_ct_tg, tb.s_lo_mm + (n % tb.ns) * tb.ds_mm, tb.t_lo_mm + (n / tb.ns) * tb.ds_mm,
                       (sa.k_lo + sa.nk / 2) * tb.dc_mm, (sa.l_lo + sa.nl / 2) * tb.dc_mm);
    }
    const double per_ray =
        std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() / kProbe;
    est_s = per_ray * static_cast<double>(total) / std::max(1, tbb::info::default_concurrency()) + 0.0 * sink;
  }
  if (options.verbose) {
    for (size_t n = 0; n < plans.size(); ++n) {
      const auto& p = plans[n];
      const auto& tb = p.table;
      std::fprintf(
          stderr,
          "transgraph: imager \"%s\": C0 %d x %d samples (%.4g mm), C1 offsets %.4g mm, mean sub-array "
          "%.1f samples, %lld samples\n",
          tb.imager.c_str(), tb.ns, tb.nt, tb.ds_mm, tb.dc_mm,
          static_cast<double>(p.sample_count) / static_cast<double>(tb.sub.size()),
          static_cast<long long>(p.sample_count));
      if (sharded)
        std::fprintf(
            stderr, "transgraph: imager \"%s\": shard %d/%d fills C0 rows [%d, %d) of %d, %lld samples\n",
            tb.imager.c_str(), options.shard_index, options.shard_count, rows[n][0], rows[n][1], tb.nt,
            static_cast<long long>(row_value_offset(tb, rows[n][1]) - row_value_offset(tb, rows[n][0])));
    }
    char peak[96] = "";
    if (bytes > stored_bytes)
      std::snprintf(peak, sizeof peak, ", peak %.1f MiB while building", bytes / (1024.0 * 1024.0));
    std::fprintf(
        stderr,
        "transgraph: %s%lld samples, %.1f MiB (%s values, %zu bytes each%s), estimated build time %.1f s "
        "(%s integrator)\n",
        sharded ? ("shard " + std::to_string(options.shard_index) + "/" +
                   std::to_string(options.shard_count) + ": ")
                      .c_str()
                : "",
        static_cast<long long>(total), stored_bytes / (1024.0 * 1024.0),
        sharded ? "float32 shard" : to_string(type), value_bytes, peak, est_s, st.integrator.c_str());
  }
  if (bytes > options.max_memory_gib * 1024.0 * 1024.0 * 1024.0 && !options.force) {
    char buf[256];
    std::snprintf(buf, sizeof buf,
                  "needs %.4g GiB, above the limit of %.4g GiB (raise --max-memory-gib or --force)",
                  bytes / (1024.0 * 1024.0 * 1024.0), options.max_memory_gib);
    fail("transgraph", buf);
  }
  ProgressReporter bar("transgraph build", total, options.progress);
  for (size_t n = 0; n < plans.size(); ++n) {
    auto& p = plans[n];
    if (sharded)
      fill_transgraph_rows(p.table, mu, st.integrator, rows[n][0], rows[n][1], &bar);
    else
      fill_transgraph(p.table, mu, st.integrator, &bar);
    tg.tables.push_back(std::move(p.table));
    TransgraphTable& tb = tg.tables.back();
    tb.values = tb.owned_values.data();
    if (!sharded) {
      encode_transgraph_values(tb, type);
      place_on_huge_pages(tb);
    }
  }
  bar.done();
  return tg;
}

// ---------------------------------------------------------------------------------
// Rendering
// ---------------------------------------------------------------------------------

void TransgraphRenderer::render_into(const Imager& imager, const Pose& pose, const RenderRequest& request,
                                     Image& out, RenderStats* stats) const {
  render_table_into(tg_.table_for(imager.name), imager, pose, request, out, stats);
}

Image TransgraphRenderer::render_table(const TransgraphTable& tb, const Imager& imager, const Pose& pose,
                                       const RenderRequest& request, RenderStats* stats) const {
  Image image;
  render_table_into(tb, imager, pose, request, image, stats);
  return image;
}

void TransgraphRenderer::render_table_into(const TransgraphTable& tb, const Imager& imager, const Pose& pose,
                                           const RenderRequest& request, Image& image, RenderStats* stats) const {
  if (tb.partial || tg_.shard_count > 0)
    fail("transgraph", "the Transgraph of imager \"" + tb.imager +
                           "\" is one shard of a distributed build (C0 rows [" + std::to_string(tb.row_lo) +
                           ", " + std::to_string(tb.row_hi) +
                           ") only): assemble the shards with `drrlab transgraph merge` before rendering");
  if (request.want_L && !tb.path_length)
    fail("render.channels",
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
  const Vec3 eu = T_tg_w.linear() * (imager.du_mm * imager.u_w), ev = T_tg_w.linear() * (imager.dv_mm * imager.v_w);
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

  // render.precision "float32": U and valid by the AVX-512 float32 kernel (reference/transgraph/fast_lookup.h),
  // which hands the pixels it cannot decide safely in float back to the float64 code below.
  tgfast::Table fast_table;
  const bool fast = float32_ && simd_ && P == 0 && !L_ch && tgfast::available() && tgfast::make_table(tb, &fast_table);
  tgfast::Frame frame{};
  // Tiles of whole rows, at most 16 high: the kernel overlaps up to 16 blocks of a row (a 64-column tile gave it
  // four, and four times the per-call set-up: 10 to 20 % slower), and a pixel row reads about one C0 row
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
          const Vec3 p3 = e0 + col * eu + row * ev;
          const Vec3 d = p3 - p0;
          double U = 0, L = 0, grad[4] = {0, 0, 0, 0};
          bool valid = false, has_dU = false;
          // classify_segment on x(t) = xs + t (x3 - xs), support (-1, n) per axis.
          const Vec3 dx = (x0 + col * xu + row * xv) - xs;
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
                const double ddx = J[0] + col * J[3] + row * J[6], ddy = J[1] + col * J[4] + row * J[7],
                             ddz = J[2] + col * J[5] + row * J[8];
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
      for_each_tile(H, W, request, stats, [&](const auto& rows, const auto& cols) {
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
      }, kFastRowGrain, std::max(W, 1));
      return;
    }
    for_each_tile(H, W, request, stats, [&](const auto& rows, const auto& cols) {
      for (int row = rows.begin(); row < rows.end(); ++row)
        for (int col = cols.begin(); col < cols.end(); ++col) pixel(row, col);
      return int64_t{0};
    });
  });
}

}  // namespace drrlab

// ---------------------------------------------------------------------------------
// Files
// ---------------------------------------------------------------------------------

namespace drrlab {

namespace {

constexpr char kMagic[8] = {'D', 'R', 'R', 'L', 'A', 'B', 'T', 'G'};

json mat_json(const Eigen::Matrix4d& m) {
  json a = json::array();
  for (int r = 0; r < 4; ++r)
    for (int c = 0; c < 4; ++c) a.push_back(m(r, c));
  return a;
}
Eigen::Matrix4d json_mat(const json& a) {
  Eigen::Matrix4d m;
  for (int r = 0; r < 4; ++r)
    for (int c = 0; c < 4; ++c) m(r, c) = a.at(size_t(4 * r + c)).get<double>();
  return m;
}
json vec_json(const Vec3& v) { return json::array({v.x(), v.y(), v.z()}); }

json imager_json(const Imager& im) {
  return {{"name", im.name},
          {"source", vec_json(im.source_w_mm)},
          {"center", vec_json(im.center_w_mm)},
          {"u", vec_json(im.u_w)},
          {"v", vec_json(im.v_w)},
          {"pixels", {im.cols, im.rows}},
          {"spacing", {im.du_mm, im.dv_mm}}};
}
json volume_json(const Volume& mu) {
  json dir = json::array();
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) dir.push_back(mu.direction(r, c));
  return {{"dims", {mu.dims[0], mu.dims[1], mu.dims[2]}},
          {"spacing", vec_json(mu.spacing_mm)},
          {"origin", vec_json(mu.origin_mm)},
          {"direction", dir}};
}
json settings_json(const TransgraphSettings& st) {
  return {{"nominal_pose",
           {{"parameterization", to_string(st.nominal_pose.parameterization)},
            {"values", st.nominal_pose.values},
            {"center", vec_json(st.nominal_pose.center_w_mm)}}},
          {"pose_range", st.pose_range},
          {"z_t", st.z_t_mm},
          {"integrator", st.integrator},
          {"value_type", st.value_type},
          {"c0_spacing_mm", st.c0_spacing_mm},
          {"c1_spacing_mm", st.c1_spacing_mm},
          {"pose_samples", st.pose_samples},
          {"layout", st.layout},
          {"path_length", st.path_length},
          {"trim_to_detector", st.trim_to_detector}};
}

bool close_json(const json& a, const json& b) {
  if (a.is_number() && b.is_number())
    return std::abs(a.get<double>() - b.get<double>()) <= 1e-9 * (1 + std::abs(a.get<double>()));
  if (a.is_array() && b.is_array()) {
    if (a.size() != b.size()) return false;
    for (size_t n = 0; n < a.size(); ++n)
      if (!close_json(a[n], b[n])) return false;
    return true;
  }
  if (a.is_object() && b.is_object()) {
    if (a.size() != b.size()) return false;
    for (auto it = a.begin(); it != a.end(); ++it)
      if (!b.contains(it.key()) || !close_json(*it, b.at(it.key()))) return false;
    return true;
  }
  return a == b;
}

struct Mapping {
  void* addr = nullptr;
  size_t size = 0;
  ~Mapping() {
    if (addr && addr != MAP_FAILED) ::munmap(addr, size);
  }
};

// Maps and checks a file; returns the mapping, the header and the data offset.
// The size in bytes a Transgraph file (complete or shard) must have by its header: per table
// the sub-array records, the values and the padding to 8 bytes, then the 8-byte checksum. Throws
// naming `file` when the header lacks what the size needs.
uint64_t file_bytes_by_header(const json& h, size_t data_offset, const std::string& file) {
  uint64_t bytes = data_offset;
  try {
    const bool shard = h.at("format") == "drrlab transgraph shard";
    const json full = shard ? json::parse(h.at("transgraph_header").get<std::string>()) : json();
    for (const json& t : h.at("tables")) {
      const int64_t ns = t.at("ns").get<int64_t>(), nt = t.at("nt").get<int64_t>();
      int64_t values = 0;
      size_t value_bytes = sizeof(float);  // shards hold float32
      if (shard) {
        const auto range = t.at("values").get<std::array<int64_t, 2>>();
        values = range[1] - range[0];
      } else {
        TransgraphValueType type = TransgraphValueType::kFloat32;
        if (!parse_transgraph_value_type(t.at("value_type").get<std::string>(), &type))
          fail(file, "unknown Transgraph value type " + t.at("value_type").dump());
        value_bytes = transgraph_value_bytes(type);
        values = t.at("value_count").get<int64_t>();
      }
      if (ns < 0 || nt < 0 || values < 0 || ns * nt > (int64_t{1} << 40) || values > (int64_t{1} << 50))
        fail(file, "corrupt Transgraph header (table sizes)");
      bytes += static_cast<uint64_t>(ns * nt) * 24;
      bytes = (bytes + static_cast<uint64_t>(values) * value_bytes + 7) / 8 * 8;
    }
  } catch (const Error&) {
    throw;
  } catch (const std::exception& e) {
    fail(file, std::string("corrupt Transgraph header: ") + e.what());
  }
  return bytes + 8;
}

std::string byte_count(uint64_t n) {
  char buf[64];
  std::snprintf(buf, sizeof buf, "%llu bytes", static_cast<unsigned long long>(n));
  return buf;
}

// Maps a Transgraph file and checks its magic, version, header, size (against the size its header
// describes) and, with verify_checksum, its checksum.
std::shared_ptr<Mapping> map_checked(const std::filesystem::path& path, json* header, size_t* data_offset,
                                     uint32_t* version_out = nullptr, bool verify_checksum = true) {
  const std::string file = path.string();
  const int fd = ::open(file.c_str(), O_RDONLY);
  if (fd < 0) fail(file, "cannot open the Transgraph file");
  struct stat sb {};
  if (::fstat(fd, &sb) != 0) {
    ::close(fd);
    fail(file, "cannot stat the Transgraph file");
  }
  auto m = std::make_shared<Mapping>();
  m->size = static_cast<size_t>(sb.st_size);
  if (m->size < 32) {
    ::close(fd);
    fail(file, "not a Transgraph file (too short: " + std::to_string(m->size) + " bytes)");
  }
  m->addr = ::mmap(nullptr, m->size, PROT_READ, MAP_PRIVATE, fd, 0);
  ::close(fd);
  if (m->addr == MAP_FAILED) fail(file, "cannot map the Transgraph file");
  const auto* p = static_cast<const unsigned char*>(m->addr);
  if (std::memcmp(p, kMagic, 8) != 0) fail(file, "not a Transgraph file (bad magic)");
  uint32_t version;
  std::memcpy(&version, p + 8, 4);
  if (version != kTransgraphFileVersion && version != 1)
    fail(file, "Transgraph file version " + std::to_string(version) + ", this build reads versions 1 and " +
                   std::to_string(kTransgraphFileVersion));
  if (version_out) *version_out = version;
  uint64_t header_len;
  std::memcpy(&header_len, p + 16, 8);
  if (header_len > m->size - 32) fail(file, "truncated Transgraph file (header runs past the end)");
  try {
    *header = json::parse(std::string(reinterpret_cast<const char*>(p + 24), header_len));
  } catch (const std::exception& e) {
    fail(file, std::string("corrupt Transgraph header: ") + e.what());
  }
  *data_offset = (24 + header_len + 7) / 8 * 8;
  if (!header->is_object() || !header->contains("format"))
    fail(file, "corrupt Transgraph header (no format)");
  const uint64_t expect = file_bytes_by_header(*header, *data_offset, file);
  if (m->size < expect)
    fail(file, "truncated Transgraph file: " + byte_count(m->size) + ", its header describes " + byte_count(expect));
  if (m->size > expect)
    fail(file, "corrupt Transgraph file: " + byte_count(m->size) + ", longer than the " + byte_count(expect) +
                   " its header describes");
  if (verify_checksum) {
    uint64_t stored;
    std::memcpy(&stored, p + m->size - 8, 8);
    if (fnv1a(p, m->size - 8) != stored) fail(file, "corrupt Transgraph file (checksum mismatch)");
  }
  return m;
}

}  // namespace

namespace {

constexpr const char* kFormat = "drrlab transgraph";
constexpr const char* kShardFormat = "drrlab transgraph shard";

// Writes a Transgraph file (complete or shard) through an AtomicFile, hashing every byte (FNV-1a
// 64). commit() appends the checksum; the file is renamed into place only when its byte count is
// the one its header describes and it reads back: header, size and checksum (map_checked).
class HashedFileWriter {
 public:
  explicit HashedFileWriter(const std::filesystem::path& path) : out_(path, "Transgraph file") {}
  void put(const void* p, size_t n) {
    if (n == 0) return;
    hash_ = fnv1a(p, n, hash_);
    out_.write(p, n);
  }
  void pad8() {
    static const char kZeros[8] = {};
    put(kZeros, (8 - out_.bytes_written() % 8) % 8);
  }
  // magic | version | 0 | header bytes | header | padding.
  void head(const std::string& header) {
    const uint32_t version = kTransgraphFileVersion, zero = 0;
    const uint64_t header_len = header.size();
    put(kMagic, 8);
    put(&version, 4);
    put(&zero, 4);
    put(&header_len, 8);
    put(header.data(), header.size());
    pad8();
    expected_bytes_ = file_bytes_by_header(json::parse(header), out_.bytes_written(), out_.target().string());
  }
  void commit() {
    const uint64_t sum = hash_;
    out_.write(&sum, 8);
    out_.commit(expected_bytes_, [](const std::filesystem::path& temp) {
      json h;
      size_t off;
      map_checked(temp, &h, &off);
    });
  }

 private:
  AtomicFile out_;
  uint64_t hash_ = kFnv1aSeed;
  uint64_t expected_bytes_ = 0;
};

// The ns * nt sub-array records of a table, as stored (int32 k_lo, l_lo, nk, nl, int64 offset).
std::string sub_records(const TransgraphTable& tb) {
  std::string r;
  r.reserve(tb.sub.size() * 24);
  for (const auto& sa : tb.sub) {
    r.append(reinterpret_cast<const char*>(&sa.k_lo), 4);
    r.append(reinterpret_cast<const char*>(&sa.l_lo), 4);
    r.append(reinterpret_cast<const char*>(&sa.nk), 4);
    r.append(reinterpret_cast<const char*>(&sa.nl), 4);
    r.append(reinterpret_cast<const char*>(&sa.offset), 8);
  }
  return r;
}

// The complete file's header text.
std::string full_header_text(const Transgraph& tg, const std::vector<Imager>& imagers, const Volume& mu) {
  json h;
  h["format"] = kFormat;
  h["drrlab_version"] = kVersion;
  h["settings"] = settings_json(tg.settings);
  h["volume"] = volume_json(mu);
  h["tables"] = json::array();
  for (const auto& tb : tg.tables) {
    const Imager* im = nullptr;
    for (const auto& i : imagers)
      if (i.name == tb.imager) im = &i;
    DRRLAB_CHECK(im != nullptr, "table without its imager");
    h["tables"].push_back({{"imager", imager_json(*im)},
                           {"T_tg_ct", mat_json(tb.T_tg_ct.matrix())},
                           {"T_idx_tg", mat_json(tb.T_idx_tg.matrix())},
                           {"z_t", tb.z_t_mm},
                           {"s_lo", tb.s_lo_mm},
                           {"t_lo", tb.t_lo_mm},
                           {"ds", tb.ds_mm},
                           {"ns", tb.ns},
                           {"nt", tb.nt},
                           {"dc", tb.dc_mm},
                           {"dims", tb.dims},
                           {"value_count", tb.value_count},
                           // A shard's slice may be filled in another order (build_transgraph): the
                           // complete file's layout is the settings'.
                           {"layout", tb.partial ? tg.settings.layout : to_string(tb.layout)},
                           {"path_length", tb.path_length},
                           {"L_pad", tb.L_pad},
                           {"value_type", tb.partial ? tg.settings.value_type : to_string(tb.value_type)}});
  }
  return h.dump();
}

// The header text completed with each quantised16 table's scale and offset ({scale, offset} per
// table); unchanged when no table is quantised16. A single build and a merge both come here.
std::string with_quantisation(const std::string& header_text, const std::vector<std::array<double, 2>>& q) {
  json h = json::parse(header_text);
  json& tables = h.at("tables");
  DRRLAB_CHECK(tables.size() == q.size(), "one scale and offset per table");
  bool any = false;
  for (size_t t = 0; t < tables.size(); ++t)
    if (tables[t].at("value_type") == "quantised16") {
      tables[t]["value_scale"] = q[t][0];
      tables[t]["value_offset"] = q[t][1];
      any = true;
    }
  return any ? h.dump() : header_text;
}

// Writes n float32 values (unaligned bytes allowed) converted to `type`, in chunks.
void put_values(HashedFileWriter& w, TransgraphValueType type, const unsigned char* p, size_t n, double scale,
                double offset) {
  if (type == TransgraphValueType::kFloat32) {
    w.put(p, n * sizeof(float));
    return;
  }
  constexpr size_t kChunk = 1 << 16;
  std::vector<float> in(std::min(n, kChunk));
  std::vector<uint16_t> out(in.size());
  for (size_t i = 0; i < n; i += kChunk) {
    const size_t m = std::min(kChunk, n - i);
    std::memcpy(in.data(), p + i * sizeof(float), m * sizeof(float));
    encode16(type, in.data(), m, scale, offset, out.data());
    w.put(out.data(), m * sizeof(uint16_t));
  }
}

// Shard fingerprint (header "Shard files").
uint64_t shard_fingerprint(const std::string& header_text, const std::vector<std::string_view>& records,
                           uint64_t volume_data_hash) {
  uint64_t h = fnv1a(reinterpret_cast<const unsigned char*>(header_text.data()), header_text.size());
  for (const auto& r : records) h = fnv1a(reinterpret_cast<const unsigned char*>(r.data()), r.size(), h);
  return fnv1a(reinterpret_cast<const unsigned char*>(&volume_data_hash), 8, h);
}

void write_shard(const std::filesystem::path& path, const Transgraph& tg, const std::string& header_text,
                 const Volume& mu) {
  const uint64_t vol_hash =
      fnv1a(reinterpret_cast<const unsigned char*>(mu.data.data()), mu.data.size() * sizeof(float));
  std::vector<std::string> records;
  for (const auto& tb : tg.tables) {
    DRRLAB_CHECK(tb.partial, "a shard Transgraph with a complete table");
    records.push_back(sub_records(tb));
  }
  const uint64_t fp = shard_fingerprint(header_text, {records.begin(), records.end()}, vol_hash);
  json h;
  h["format"] = kShardFormat;
  h["drrlab_version"] = kVersion;
  h["shard"] = {{"index", tg.shard_index}, {"count", tg.shard_count}, {"fingerprint", hex64(fp)}};
  h["volume_data_fnv1a"] = hex64(vol_hash);
  h["transgraph_header"] = header_text;
  h["tables"] = json::array();
  for (const auto& tb : tg.tables)
    h["tables"].push_back({{"imager", tb.imager},
                           {"ns", tb.ns},
                           {"nt", tb.nt},
                           {"value_count", tb.value_count},
                           {"layout", to_string(tb.layout)},
                           {"path_length", tb.path_length},
                           {"L_pad", tb.L_pad},
                           {"rows", {tb.row_lo, tb.row_hi}},
                           {"values", {tb.value_lo, tb.value_hi}}});
  HashedFileWriter w(path);
  w.head(h.dump());
  for (size_t t = 0; t < tg.tables.size(); ++t) {
    const auto& tb = tg.tables[t];
    w.put(records[t].data(), records[t].size());
    w.put(tb.values, static_cast<size_t>(tb.value_hi - tb.value_lo) * sizeof(float));
    w.pad8();
  }
  w.commit();
}

// One shard file, mapped and checked (header "Shard files").
struct ShardFile {
  std::string file;
  std::shared_ptr<Mapping> mapping;
  int32_t index = 0, count = 0;
  std::string fingerprint, header_text;
  struct Table {
    const unsigned char* records = nullptr;
    size_t records_bytes = 0;
    const unsigned char* values = nullptr;
    size_t values_bytes = 0;
  };
  std::vector<Table> tables;
};

ShardFile read_shard(const std::filesystem::path& path) {
  ShardFile sf;
  sf.file = path.string();
  const std::string& file = sf.file;
  json h;
  size_t off;
  uint32_t version = 0;
  sf.mapping = map_checked(path, &h, &off, &version);
  if (version != kTransgraphFileVersion)
    fail(file, "Transgraph shard file version " + std::to_string(version) + ", this build merges version " +
                   std::to_string(kTransgraphFileVersion) + " shards only (rebuild the shards)");
  const auto* base = static_cast<const unsigned char*>(sf.mapping->addr);
  const size_t end = sf.mapping->size - 8;
  const std::string format =
      h.is_object() && h.contains("format") && h["format"].is_string() ? h["format"] : "";
  if (format == kFormat)
    fail(file, "not a Transgraph shard but a complete Transgraph file (nothing to merge)");
  if (format != kShardFormat) fail(file, "not a Transgraph shard file (header format \"" + format + "\")");
  std::vector<std::string_view> records;
  try {
    sf.index = h.at("shard").at("index").get<int32_t>();
    sf.count = h.at("shard").at("count").get<int32_t>();
    sf.fingerprint = h.at("shard").at("fingerprint").get<std::string>();
    sf.header_text = h.at("transgraph_header").get<std::string>();
    const uint64_t vol_hash = std::stoull(h.at("volume_data_fnv1a").get<std::string>(), nullptr, 16);
    if (sf.count < 1 || sf.index < 0 || sf.index >= sf.count)
      fail(file, "corrupt Transgraph shard header (shard " + std::to_string(sf.index) + " of " +
                     std::to_string(sf.count) + ")");
    const json full = json::parse(sf.header_text);
    if (full.at("format") != kFormat) fail(file, "corrupt Transgraph shard header (bad complete header)");
    const json& tables = h.at("tables");
    if (tables.size() != full.at("tables").size())
      fail(file, "corrupt Transgraph shard header (table count)");
    for (size_t t = 0; t < tables.size(); ++t) {
      const json& st = tables[t];
      const json& ft = full.at("tables")[t];
      const int32_t ns = ft.at("ns").get<int32_t>(), nt = ft.at("nt").get<int32_t>();
      const int64_t value_count = ft.at("value_count").get<int64_t>();
      if (ns < 2 || nt < 2 || value_count < 0 || st.at("ns") != ns || st.at("nt") != nt ||
          st.at("value_count") != value_count)
        fail(file, "corrupt Transgraph shard header (grid of table " + std::to_string(t) + ")");
      const auto rows = st.at("rows").get<std::array<int32_t, 2>>();
      const auto vals = st.at("values").get<std::array<int64_t, 2>>();
      if (rows != transgraph_shard_rows(nt, sf.index, sf.count))
        fail(file, "corrupt Transgraph shard header (rows of table " + std::to_string(t) +
                       " are not those of shard " + std::to_string(sf.index) + " of " +
                       std::to_string(sf.count) + ")");
      const size_t n_sub = static_cast<size_t>(ns) * static_cast<size_t>(nt);
      if (off + n_sub * 24 > end) fail(file, "truncated Transgraph shard (sub-array table)");
      ShardFile::Table tb;
      tb.records = base + off;
      tb.records_bytes = n_sub * 24;
      // Offsets must be the running sum of the sub-array sizes, ending at value_count.
      int64_t expect = 0, lo = -1, hi = -1;
      for (size_t n = 0; n < n_sub; ++n) {
        int32_t nk, nl;
        int64_t offset;
        std::memcpy(&nk, tb.records + 24 * n + 8, 4);
        std::memcpy(&nl, tb.records + 24 * n + 12, 4);
        std::memcpy(&offset, tb.records + 24 * n + 16, 8);
        if (nk < 0 || nl < 0 || offset != expect)
          fail(file, "corrupt Transgraph shard sub-array table (entry " + std::to_string(n) + ")");
        if (n == static_cast<size_t>(rows[0]) * ns) lo = offset;
        if (n == static_cast<size_t>(rows[1]) * ns) hi = offset;
        expect += static_cast<int64_t>(nk) * nl;
      }
      if (expect != value_count) fail(file, "corrupt Transgraph shard sub-array table (value count)");
      if (lo < 0) lo = value_count;
      if (hi < 0) hi = value_count;
      if (vals[0] != lo || vals[1] != hi) fail(file, "corrupt Transgraph shard header (value range)");
      off += tb.records_bytes;
      tb.values = base + off;
      tb.values_bytes = static_cast<size_t>(hi - lo) * sizeof(float);
      if (off + tb.values_bytes > end) fail(file, "truncated Transgraph shard (values)");
      off = (off + tb.values_bytes + 7) / 8 * 8;
      records.emplace_back(reinterpret_cast<const char*>(tb.records), tb.records_bytes);
      sf.tables.push_back(tb);
    }
    if (off != end) fail(file, "corrupt Transgraph shard (size does not match its header)");
    if (hex64(shard_fingerprint(sf.header_text, records, vol_hash)) != sf.fingerprint)
      fail(file, "corrupt Transgraph shard (its fingerprint does not match its contents)");
  } catch (const Error&) {
    throw;
  } catch (const std::exception& e) {
    fail(file, std::string("corrupt Transgraph shard header: ") + e.what());
  }
  return sf;
}

std::string shard_name(const ShardFile& s) {
  return "shard " + std::to_string(s.index) + " of " + std::to_string(s.count) + " (" + s.file + ")";
}

}  // namespace

void write_transgraph(const std::filesystem::path& path, const Transgraph& tg,
                      const std::vector<Imager>& imagers, const Volume& mu) {
  const std::string header = full_header_text(tg, imagers, mu);
  if (tg.shard_count > 0) {
    write_shard(path, tg, header, mu);
    return;
  }
  std::vector<std::array<double, 2>> q;
  for (const auto& tb : tg.tables) {
    if (tb.partial)
      fail(path.string(),
           "cannot write a shard's slice of imager \"" + tb.imager + "\" as a complete Transgraph");
    q.push_back({tb.value_scale, tb.value_offset});
  }
  HashedFileWriter w(path);
  w.head(with_quantisation(header, q));
  for (const auto& tb : tg.tables) {
    const std::string records = sub_records(tb);
    w.put(records.data(), records.size());
    if (tb.value_type == TransgraphValueType::kFloat32)
      w.put(tb.values, static_cast<size_t>(tb.value_count) * sizeof(float));
    else
      w.put(tb.values16, static_cast<size_t>(tb.value_count) * sizeof(uint16_t));
    w.pad8();
  }
  w.commit();
}

int32_t merge_transgraph_shards(const std::filesystem::path& out,
                                const std::vector<std::filesystem::path>& shards) {
  const std::string out_file = out.string();
  if (shards.empty()) fail(out_file, "transgraph merge: no shard files given");
  std::vector<ShardFile> sf;
  for (const auto& p : shards) {
    std::error_code ec;
    if (std::filesystem::exists(out, ec) && std::filesystem::equivalent(out, p, ec))
      fail(out_file, "transgraph merge: the output is one of the shard files");
    sf.push_back(read_shard(p));
  }
  const ShardFile& first = sf[0];
  const int32_t N = first.count;
  std::vector<int> by_index(static_cast<size_t>(N), -1);
  for (size_t n = 0; n < sf.size(); ++n) {
    const ShardFile& s = sf[n];
    if (s.fingerprint != first.fingerprint)
      fail(s.file, shard_name(s) + " belongs to another build than " + shard_name(first) +
                       " (different scene, settings or drrlab version: fingerprint " + s.fingerprint +
                       " vs " + first.fingerprint + ")");
    if (s.count != N)
      fail(s.file, shard_name(s) + " is from a build into " + std::to_string(s.count) + " shards, but " +
                       shard_name(first) + " into " + std::to_string(N));
    int& slot = by_index[static_cast<size_t>(s.index)];
    if (slot >= 0)
      fail(s.file, "shard " + std::to_string(s.index) + " of " + std::to_string(N) +
                       " is given twice: " + sf[static_cast<size_t>(slot)].file + " and " + s.file);
    slot = static_cast<int>(n);
  }
  std::string missing;
  for (int32_t i = 0; i < N; ++i)
    if (by_index[static_cast<size_t>(i)] < 0) missing += (missing.empty() ? "" : ", ") + std::to_string(i);
  if (!missing.empty()) {
    std::string given;
    for (const auto& s : sf) given += (given.empty() ? "" : ", ") + s.file + " = " + std::to_string(s.index);
    fail(out_file, "transgraph merge: shard" +
                       std::string(missing.find(',') == std::string::npos ? " " : "s ") + missing + " of " +
                       std::to_string(N) + " missing (given: " + given + ")");
  }
  // Value types (the shards hold float32); quantised16: the scale and offset from the whole table.
  const json full = json::parse(first.header_text);
  std::vector<TransgraphValueType> types;
  std::vector<std::array<double, 2>> q;
  for (size_t t = 0; t < first.tables.size(); ++t) {
    const std::string name = full.at("tables").at(t).at("value_type").get<std::string>();
    TransgraphValueType type;
    if (!parse_transgraph_value_type(name, &type))
      fail(first.file, shard_name(first) + ": unknown Transgraph value type \"" + name + "\"");
    types.push_back(type);
    QuantRange range;
    if (type == TransgraphValueType::kQuantised16)
      for (const ShardFile& s : sf) {
        const ShardFile::Table& part = s.tables[t];
        std::vector<float> v(part.values_bytes / sizeof(float));
        if (!v.empty()) std::memcpy(v.data(), part.values, v.size() * sizeof(float));
        range.add(v.data(), v.size());
      }
    q.push_back({range.scale(), range.offset()});
  }
  HashedFileWriter w(out);
  w.head(with_quantisation(first.header_text, q));
  for (size_t t = 0; t < first.tables.size(); ++t) {
    w.put(first.tables[t].records, first.tables[t].records_bytes);
    const json& ft = full.at("tables").at(t);
    if (ft.value("layout", std::string()) == "offset-major") {
      // The shards hold C0 rows in naive order: the whole table, re-ordered (header "Value layouts").
      TransgraphTable tb;
      tb.ns = ft.at("ns").get<int32_t>();
      tb.nt = ft.at("nt").get<int32_t>();
      tb.value_count = ft.at("value_count").get<int64_t>();
      tb.sub.resize(static_cast<size_t>(tb.ns) * static_cast<size_t>(tb.nt));
      if (first.tables[t].records_bytes != tb.sub.size() * 24)
        fail(first.file, shard_name(first) + ": sub-array table size does not match its header");
      for (size_t n = 0; n < tb.sub.size(); ++n) {
        const unsigned char* r = first.tables[t].records + 24 * n;
        std::memcpy(&tb.sub[n].k_lo, r, 4);
        std::memcpy(&tb.sub[n].l_lo, r + 4, 4);
        std::memcpy(&tb.sub[n].nk, r + 8, 4);
        std::memcpy(&tb.sub[n].nl, r + 12, 4);
        std::memcpy(&tb.sub[n].offset, r + 16, 8);
      }
      tb.owned_values.reserve(static_cast<size_t>(tb.value_count));
      for (int32_t i = 0; i < N; ++i) {
        const ShardFile::Table& part = sf[static_cast<size_t>(by_index[static_cast<size_t>(i)])].tables[t];
        const size_t at = tb.owned_values.size(), n = part.values_bytes / sizeof(float);
        tb.owned_values.resize(at + n);
        if (n) std::memcpy(tb.owned_values.data() + at, part.values, n * sizeof(float));
      }
      if (static_cast<int64_t>(tb.owned_values.size()) != tb.value_count)
        fail(out_file, "transgraph merge: the shards' values do not add up to the table's");
      tb.values = tb.owned_values.data();
      // om.values, not om.owned_values: a table of 8 MiB or more is moved onto huge pages
      // (place_on_huge_pages) and its owned vector is emptied.
      const TransgraphTable om = relayout_transgraph(tb, TransgraphLayout::kOffsetMajor);
      put_values(w, types[t], reinterpret_cast<const unsigned char*>(om.values), static_cast<size_t>(om.value_count),
                 q[t][0], q[t][1]);
    } else {
      for (int32_t i = 0; i < N; ++i) {
        const ShardFile::Table& part = sf[static_cast<size_t>(by_index[static_cast<size_t>(i)])].tables[t];
        put_values(w, types[t], part.values, part.values_bytes / sizeof(float), q[t][0], q[t][1]);
      }
    }
    w.pad8();
  }
  w.commit();
  return N;
}

nlohmann::json read_transgraph_header(const std::filesystem::path& path, bool verify_checksum) {
  json h;
  size_t off;
  map_checked(path, &h, &off, nullptr, verify_checksum);
  return h;
}

Transgraph read_transgraph(const std::filesystem::path& path) {
  const std::string file = path.string();
  json h;
  size_t off;
  uint32_t version = 0;
  auto m = map_checked(path, &h, &off, &version);
  const auto* base = static_cast<const unsigned char*>(m->addr);
  const size_t end = m->size - 8;
  const std::string format =
      h.is_object() && h.contains("format") && h["format"].is_string() ? h["format"] : "";
  if (format == kShardFormat) {
    const json* sh = h.contains("shard") ? &h["shard"] : nullptr;
    const std::string which = sh && sh->is_object() ? "shard " + sh->value("index", json()).dump() + " of " +
                                                          sh->value("count", json()).dump() + " of "
                                                    : "one shard of ";
    fail(file, "is " + which +
                   "a distributed build, not a complete Transgraph: assemble the shards with "
                   "`drrlab transgraph merge OUT SHARDS...`");
  }
  if (format != kFormat) fail(file, "not a Transgraph file (header format \"" + format + "\")");
  Transgraph tg;
  tg.header = h;
  try {
    const json& st = h.at("settings");
    tg.settings.z_t_mm = st.at("z_t").get<double>();
    tg.settings.integrator = st.at("integrator").get<std::string>();
    tg.settings.value_type = st.at("value_type").get<std::string>();
    tg.settings.pose_range = st.at("pose_range").get<std::vector<std::array<double, 2>>>();
    tg.settings.nominal_pose.values = st.at("nominal_pose").at("values").get<std::vector<double>>();
    tg.settings.layout = st.value("layout", std::string("naive"));
    tg.settings.path_length = st.value("path_length", false);
    for (const json& t : h.at("tables")) {
      TransgraphTable tb;
      tb.imager = t.at("imager").at("name").get<std::string>();
      tb.T_tg_ct.matrix() = json_mat(t.at("T_tg_ct"));
      tb.T_idx_tg.matrix() = json_mat(t.at("T_idx_tg"));
      tb.z_t_mm = t.at("z_t").get<double>();
      tb.s_lo_mm = t.at("s_lo").get<double>();
      tb.t_lo_mm = t.at("t_lo").get<double>();
      tb.ds_mm = t.at("ds").get<double>();
      tb.dc_mm = t.at("dc").get<double>();
      tb.ns = t.at("ns").get<int32_t>();
      tb.nt = t.at("nt").get<int32_t>();
      tb.dims = t.at("dims").get<std::array<int64_t, 3>>();
      tb.value_count = t.at("value_count").get<int64_t>();
      if (version >= 2) {  // version 1: naive, no path length
        const std::string layout = t.at("layout").get<std::string>();
        if (!parse_transgraph_layout(layout, &tb.layout))
          fail(file, "unknown Transgraph layout \"" + layout + "\" of imager \"" + tb.imager +
                         "\" (this build reads offset-major, blocked and naive)");
        tb.path_length = t.at("path_length").get<bool>();
        tb.L_pad = t.at("L_pad").get<double>();
        if (!(tb.L_pad == 0.5 || tb.L_pad == 1.0))
          fail(file, "corrupt Transgraph header (L_pad of imager \"" + tb.imager + "\")");
      }
      const std::string type_name = t.at("value_type").get<std::string>();
      if (!parse_transgraph_value_type(type_name, &tb.value_type) || type_name == "quantized16")
        fail(file, "unknown Transgraph value type \"" + type_name + "\" of imager \"" + tb.imager +
                       "\" (this build reads float32, float16 and quantised16)");
      if (tb.value_type == TransgraphValueType::kQuantised16) {
        tb.value_scale = t.at("value_scale").get<double>();
        tb.value_offset = t.at("value_offset").get<double>();
        if (!(tb.value_scale >= 0) || !std::isfinite(tb.value_scale) || !std::isfinite(tb.value_offset))
          fail(file, "corrupt Transgraph header (quantisation of imager \"" + tb.imager + "\")");
      }
      if (tb.ns < 2 || tb.nt < 2 || tb.value_count < 0 || !(tb.ds_mm > 0) || !(tb.dc_mm > 0))
        fail(file, "corrupt Transgraph header (bad grid)");
      const size_t n_sub = static_cast<size_t>(tb.ns) * static_cast<size_t>(tb.nt);
      if (off + n_sub * 24 > end) fail(file, "truncated Transgraph file (sub-array table)");
      tb.sub.resize(n_sub);
      for (size_t n = 0; n < n_sub; ++n) {
        const unsigned char* r = base + off + 24 * n;
        auto& sa = tb.sub[n];
        std::memcpy(&sa.k_lo, r, 4);
        std::memcpy(&sa.l_lo, r + 4, 4);
        std::memcpy(&sa.nk, r + 8, 4);
        std::memcpy(&sa.nl, r + 12, 4);
        std::memcpy(&sa.offset, r + 16, 8);
        if (sa.nk < 0 || sa.nl < 0 || sa.offset < 0 ||
            sa.offset + static_cast<int64_t>(sa.nk) * sa.nl > tb.value_count)
          fail(file, "corrupt Transgraph sub-array table (entry " + std::to_string(n) + ")");
      }
      off += n_sub * 24;
      if (tb.layout == TransgraphLayout::kOffsetMajor) index_offset_major(tb, file);
      const size_t value_bytes = static_cast<size_t>(tb.value_count) * transgraph_value_bytes(tb.value_type);
      if (off + value_bytes > end) fail(file, "truncated Transgraph file (values)");
      if (tb.value_type == TransgraphValueType::kFloat32)  // mapped in place (offsets are 8-aligned)
        tb.values = reinterpret_cast<const float*>(base + off);
      else
        tb.values16 = reinterpret_cast<const uint16_t*>(base + off);
      place_on_huge_pages(tb);
      if (tb.huge_values) {  // the mapping's copy of the values leaves this process's resident set
        const uintptr_t page = static_cast<uintptr_t>(::sysconf(_SC_PAGESIZE));
        const uintptr_t lo = (reinterpret_cast<uintptr_t>(base + off) + page - 1) & ~(page - 1);
        const uintptr_t hi = reinterpret_cast<uintptr_t>(base + off + value_bytes) & ~(page - 1);
        if (hi > lo) (void)::madvise(reinterpret_cast<void*>(lo), hi - lo, MADV_DONTNEED);
      }
      off = (off + value_bytes + 7) / 8 * 8;
      tg.tables.push_back(std::move(tb));
    }
  } catch (const Error&) {
    throw;
  } catch (const std::exception& e) {
    fail(file, std::string("corrupt Transgraph header: ") + e.what());
  }
  if (off != end) fail(file, "corrupt Transgraph file (size does not match its header)");
  tg.mapping = m;
  return tg;
}

void check_transgraph_matches(const Transgraph& tg, const std::filesystem::path& file,
                              const std::vector<Imager>& imagers, const Volume& mu) {
  const std::string f = file.string();
  if (!tg.header.contains("volume") || !close_json(tg.header.at("volume"), volume_json(mu)))
    fail(f, "the Transgraph was built for another volume geometry than the scene's");
  for (const auto& im : imagers) {
    const json* found = nullptr;
    for (const json& t : tg.header.at("tables"))
      if (t.at("imager").at("name") == im.name) found = &t.at("imager");
    if (!found) fail(f, "the Transgraph has no table for imager \"" + im.name + "\"");
    if (!close_json(*found, imager_json(im)))
      fail(f, "the Transgraph was built for another geometry of imager \"" + im.name + "\" than the scene's");
  }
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
