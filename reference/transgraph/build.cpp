// drrlab: planning a Transgraph (plan_transgraph: frame TG, spacings, active region, C1 boxes) and
// filling it (fill_transgraph, fill_transgraph_rows, build_transgraph).
#include <tbb/blocked_range.h>
#include <tbb/info.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <limits>
#include <memory>
#include <string>

#include "core/error.h"
#include "reference/exact_caster.h"
#include "reference/transgraph/transgraph.h"
#include "reference/trilinear.h"

namespace drrlab {

namespace {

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
    // A distorted detector's edges are curves (eq. 6.4 then H): barrel correction bulges them past the
    // corners, so the whole border decides its extent.
    if (imager.distortion) {
      constexpr int kEdge = 16;  // the build's 2 ds + 5 % margin covers the curve between samples
      for (int k = 1; k < kEdge; ++k) {
        const double a = static_cast<double>(k) / kEdge;
        const double c = -0.5 + a * imager.cols, r = -0.5 + a * imager.rows;
        for (const Vec3& p_w :
             {imager.pixel_center_w(c, -0.5), imager.pixel_center_w(c, imager.rows - 0.5),
              imager.pixel_center_w(-0.5, r), imager.pixel_center_w(imager.cols - 0.5, r)}) {
          det_box.add(project_to_c0(src, T_tg_w * p_w, what));
          det_corners_tg.push_back(T_tg_w * p_w);
        }
      }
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

}  // namespace drrlab
