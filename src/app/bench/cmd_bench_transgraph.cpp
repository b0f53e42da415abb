// drrlab bench transgraph: size, build time, render time and accuracy of the Transgraph
// (reference/transgraph/transgraph.h) against the exact trilinear integrator (the field it tabulates)
// and the exact caster, on the shared CTs and a voxelised ellipsoid phantom, for several
// sample spacings, over random poses spread across the whole pose range it was built for.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <random>
#include <sstream>

#include "core/phantom.h"
#include "pipeline/pipeline.h"
#include "reference/transgraph/transgraph.h"
#include "app/bench/bench_common.h"
#include "app/commands.h"
#include "core/atomic_file.h"
#include "core/error.h"
#include "app/bench/plot.h"
#include "core/scene.h"

namespace drrlab::cli {

namespace {

namespace fs = std::filesystem;
using bench::ap_imager;
using bench::data_folder;

struct TransgraphBenchOptions {
  std::string data;
  std::string out = "out/bench";
  int size = 256;
  int poses = 8;
  int repeat = 3;  // timed renders per pose (the fastest counts)
  // Multipliers of the default c0 / c1 spacings: the 1 and 0.5, and two coarser ones so that
  // every case has a curve (and a fallback when the finer ones exceed the memory limit).
  // Each "m" (both spacings x m) or "m0:m1" (C0 spacing x m0, C1 spacing x m1).
  std::vector<std::string> spacings{"2", "1.5", "1", "0.5"};
  std::vector<std::string> value_types{"float32", "float16"};
  std::vector<std::string> cases{"pelvis", "chest", "phantom"};
  int valid_poses = 64;  // extra random poses (and the 64 corners of the range) for the valid fraction
  double range_mm = 15.0, range_deg = 10.0;
  double max_memory_gib = 1.5;  // per Transgraph
  double max_build_s = 240.0;   // estimated, per Transgraph
  uint64_t seed = 20240611;
};

constexpr int kPoseParameters = 6;  // euler: tx ty tz rx ry rz



double median(std::vector<double> v) {
  if (v.empty()) return NAN;
  std::sort(v.begin(), v.end());
  const size_t n = v.size();
  return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

// Per pose the fastest of its timed renders; the median of those over the poses.
// Rounds of the exact-caster / float32-lookup comparison (each round: both renderers' loops over the poses).
constexpr int kRatioRounds = 3;

std::string list_ratios(const std::vector<double>& v) {
  std::string out;
  char buf[32];
  for (double x : v) {
    std::snprintf(buf, sizeof buf, "%s%.1fx", out.empty() ? "" : ", ", x);
    out += buf;
  }
  return out;
}

struct PoseTimes {
  std::vector<double> best;
  explicit PoseTimes(size_t n) : best(n, INFINITY) {}
  void add(size_t k, double s) { best[k] = std::min(best[k], s); }
  double median() const { return drrlab::cli::median(best); }
};


// Renders once into `out` and returns the wall time. Every renderer renders into a reused image
// (Renderer::render_into), as a loop over poses does: fresh output buffers would add their page
// faults (about 10 ms for the 3.5 MiB of U + 6 derivative channels at 256^2 on these virtual
// machines) to every timing.
double render_timed(const Renderer& r, const Imager& im, const Pose& pose, bool derivatives, Image& out) {
  RenderRequest req;
  req.derivatives = derivatives;
  const auto t0 = std::chrono::steady_clock::now();
  r.render_into(im, pose, req, out);
  return bench::seconds_since(t0);
}

Scene method_scene(const std::string& method) {
  Scene s;
  s.render.method = method;
  return s;
}

// Errors of one channel over the valid pixels of every pose, each pose's error relative to the
// range (max - min) of that pose's reference channel over its valid pixels.
struct RangeError {
  double sum_sq = 0, max = 0;
  int64_t count = 0;
  void add(const std::vector<double>& got, const std::vector<double>& ref, const std::vector<double>& valid) {
    double lo = INFINITY, hi = -INFINITY;
    for (size_t n = 0; n < ref.size(); ++n)
      if (valid[n] > 0.5) lo = std::min(lo, ref[n]), hi = std::max(hi, ref[n]);
    const double range = hi - lo;
    if (!(range > 0)) return;  // no valid pixel, or a constant channel: nothing to relate to
    for (size_t n = 0; n < ref.size(); ++n) {
      if (valid[n] <= 0.5) continue;
      const double e = std::abs(got[n] - ref[n]) / range;
      sum_sq += e * e;
      max = std::max(max, e);
      ++count;
    }
  }
  double rms() const { return count ? std::sqrt(sum_sq / static_cast<double>(count)) : NAN; }
};

struct Spacing {
  double c0 = 1, c1 = 1;
  std::string label() const {
    std::ostringstream s;
    s << "x" << c0;
    if (c1 != c0) s << ":" << c1;
    return s.str();
  }
};

Spacing parse_spacing(const std::string& text) {
  Spacing sp;
  try {
    size_t used = 0;
    const size_t colon = text.find(':');
    sp.c0 = std::stod(text.substr(0, colon), &used);
    if (used != (colon == std::string::npos ? text.size() : colon)) throw std::invalid_argument(text);
    sp.c1 = sp.c0;
    if (colon != std::string::npos) {
      sp.c1 = std::stod(text.substr(colon + 1), &used);
      if (used != text.size() - colon - 1) throw std::invalid_argument(text);
    }
  } catch (const std::exception&) {
    fail("--spacings", "\"" + text + "\" is not a multiplier m or a pair m0:m1");
  }
  if (!(sp.c0 > 0) || !(sp.c1 > 0) || !std::isfinite(sp.c0) || !std::isfinite(sp.c1))
    fail("--spacings", "multipliers must be positive and finite, got \"" + text + "\"");
  return sp;
}

struct Row {
  std::string ct, note, value_type = "float32";
  Spacing mult;
  double ds_mm = 0, dc_mm = 0;
  int64_t samples = 0;
  double mib = 0, mib_untrimmed = NAN, build_s = NAN;
  double tg_u_s = NAN, tg_d_s = NAN, tri_u_s = NAN, tri_d_s = NAN, exact_s = NAN;
  double naive_u_s = NAN, naive_d_s = NAN;  // the same table in the naive layout
  double blocked_u_s = NAN;                  // and in the blocked layout
  // render.precision "float32" (reference/transgraph/fast_lookup.h): U time, max |U32 - U64| / range of the
  // reference U over pixels valid in both, fraction of pixels whose valid differs.
  double f32_u_s = NAN, f32_err = NAN, f32_valid_diff = NAN;
  std::vector<double> f32_round_ratio;  // exact / float32 lookup per round (kRatioRounds)
  double f32_block_share = NAN;  // blocks of 16 pixels the float32 kernel served by its block path
  double valid = NAN, valid_min = NAN, u_rms = NAN, u_max = NAN;
  std::vector<double> d_rms, d_max;
  bool built = false;
  double worst_d_rms() const {
    double w = d_rms.empty() ? NAN : 0;
    for (double x : d_rms) w = std::max(w, x);
    return w;
  }
  double worst_d_max() const {
    double w = d_max.empty() ? NAN : 0;
    for (double x : d_max) w = std::max(w, x);
    return w;
  }
};

// One imaged object: a CT (HU -> mu) or the voxelised phantom.
struct Case {
  std::string name, tag;
  SceneData data;
};

Case load_ct(const fs::path& file) {
  if (!fs::exists(file)) fail(file.string(), "shared CT not found (use --data or DRRLAB_DATA_DIR)");
  Case c;
  c.name = file.filename().stem().stem().string();
  c.tag = c.name.rfind("abdomen", 0) == 0 ? "pelvis" : "chest";
  c.data.mu = read_volume(file);
  apply_attenuation(*c.data.mu, AttenuationModel::HU, 0.02);
  return c;
}

// The phantom of bench smooth: three ellipsoids, 100^3 voxels of 1.5 mm.
Case make_phantom_case() {
  const EllipsoidPhantom phantom({{Vec3(0, 0, 0), Vec3(60, 45, 50), Vec3(0, 0, 15), 0.02},
                                  {Vec3(15, -10, 8), Vec3(14, 22, 12), Vec3(30, 10, -20), 0.015},
                                  {Vec3(-20, 12, -15), Vec3(9, 9, 25), Vec3(0, 45, 0), -0.008}});
  Case c;
  c.name = "ellipsoids_1.5mm";
  c.tag = "phantom";
  c.data.mu = voxelize(phantom, {100, 100, 100}, Vec3(-75, -75, -75), Vec3(75, 75, 75), 4);
  return c;
}

// The Transgraph settings over +-range about the identity, rotation centre at `iso`.
TransgraphSettings settings_for(const TransgraphBenchOptions& opt, const Volume& mu, const Vec3& iso,
                                const Spacing& mult, const Imager& im) {
  TransgraphSettings st;
  st.nominal_pose.parameterization = PoseParameterization::Euler;
  st.nominal_pose.values.assign(kPoseParameters, 0.0);
  st.nominal_pose.center_w_mm = iso;
  for (int p = 0; p < kPoseParameters; ++p) {
    const double r = p < 3 ? opt.range_mm : opt.range_deg;
    st.pose_range.push_back({-r, r});
  }
  st.integrator = "trilinear";
  // C0: mult.c0 x the smallest voxel spacing; C1: mult.c1 x the default z_t ds0 / R (ds0 the default
  // C0 spacing), i.e. the planner's default for mult.c0 == mult.c1.
  st.c0_spacing_mm = mult.c0 * mu.spacing_mm.minCoeff();
  (void)im;
  double R = 0;  // the planner's R: half the diagonal of the trilinear support box (-1, n)
  for (int n = 0; n < 8; ++n) {
    const Vec3 x((n & 1) ? double(mu.dims[0]) : -1.0, (n & 2) ? double(mu.dims[1]) : -1.0,
                 (n & 4) ? double(mu.dims[2]) : -1.0);
    R = std::max(R, (mu.T_ct_ijk() * x - mu.center_ct_mm()).norm());
  }
  st.c1_spacing_mm = mult.c1 * st.z_t_mm * mu.spacing_mm.minCoeff() / R;
  return st;
}

std::vector<Pose> random_poses(const TransgraphBenchOptions& opt, const Vec3& iso) {
  std::mt19937_64 rng(opt.seed);
  std::vector<Pose> poses;
  for (int k = 0; k < opt.poses; ++k) {
    Pose p;
    p.center_w_mm = iso;
    for (int n = 0; n < kPoseParameters; ++n) {
      const double r = n < 3 ? opt.range_mm : opt.range_deg;
      // Uniform on [-r, r] from 53 random bits (std::uniform_real_distribution is not portable).
      const double u = static_cast<double>(rng() >> 11) * 0x1.0p-53;
      p.values[n] = -r + 2 * r * u;
    }
    poses.push_back(p);
  }
  return poses;
}

std::string fmt(const char* f, double x) {
  if (!std::isfinite(x)) return "-";
  char buf[64];
  std::snprintf(buf, sizeof buf, f, x);
  return buf;
}


void run_bench_transgraph(const TransgraphBenchOptions& opt, const Common& common) {
  const auto start = std::chrono::steady_clock::now();
  if (opt.spacings.empty()) fail("--spacings", "no spacing multipliers given");
  for (const auto& m : opt.spacings) (void)parse_spacing(m);
  for (const auto& vt : opt.value_types) {
    TransgraphValueType type;
    if (!parse_transgraph_value_type(vt, &type)) fail("--value-types", "unknown value type \"" + vt + "\"");
  }
  if (opt.value_types.empty()) fail("--value-types", "no value type given");
  for (const auto& cs : opt.cases)
    if (cs != "pelvis" && cs != "chest" && cs != "phantom")
      fail("--cases", "unknown case \"" + cs + "\" (pelvis, chest, phantom)");
  const fs::path dir = data_folder(opt.data);
  const fs::path out_dir = opt.out;
  fs::create_directories(out_dir);
  const double limit_bytes = opt.max_memory_gib * 1024.0 * 1024.0 * 1024.0;
  std::vector<Row> rows;

  for (int which = 0; which < 3; ++which) {
    const char* tags[3] = {"pelvis", "chest", "phantom"};
    if (std::find(opt.cases.begin(), opt.cases.end(), tags[which]) == opt.cases.end()) continue;
    const Case c = which == 0   ? load_ct(dir / "abdomen_pelvis_ct_3mm.nii.gz")
                   : which == 1 ? load_ct(dir / "chest_ct_1p5mm.nii.gz")
                                : make_phantom_case();
    const Volume& mu = *c.data.mu;
    const Vec3 iso = mu.center_ct_mm();
    const Imager im = ap_imager(iso, opt.size);
    const std::vector<Pose> poses = random_poses(opt, iso);
    std::fprintf(stderr, "bench transgraph: %s (%lld x %lld x %lld voxels), references at %d poses...\n",
                 c.name.c_str(), static_cast<long long>(mu.dims[0]), static_cast<long long>(mu.dims[1]),
                 static_cast<long long>(mu.dims[2]), opt.poses);

    // References, once per case: the trilinear integral (U, and U + derivatives) and the
    // exact caster (U), timed per pose.
    const auto tri = make_renderer(method_scene("trilinear"), c.data);
    const auto exact = make_renderer(method_scene("exact"), c.data);
    std::vector<Image> ref(poses.size());
    PoseTimes t_tri_u(poses.size()), t_tri_d(poses.size()), t_exact(poses.size());
    Image exact_image, tri_u_image, tri_d_image;
    (void)render_timed(*exact, im, poses[0], false, exact_image);
    (void)render_timed(*tri, im, poses[0], true, tri_d_image);
    // Each renderer is timed in its own loop over the poses (as a registration loop runs one renderer
    // pose after pose), so that it does not find its caches filled by another's data.
    for (int rep = 0; rep < opt.repeat; ++rep)
      for (size_t k = 0; k < poses.size(); ++k) {
        t_tri_d.add(k, render_timed(*tri, im, poses[k], true, tri_d_image));
        if (rep == 0) ref[k] = tri_d_image;
      }
    for (int rep = 0; rep < opt.repeat; ++rep)
      for (size_t k = 0; k < poses.size(); ++k) t_tri_u.add(k, render_timed(*tri, im, poses[k], false, tri_u_image));
    for (int rep = 0; rep < opt.repeat; ++rep)
      for (size_t k = 0; k < poses.size(); ++k) t_exact.add(k, render_timed(*exact, im, poses[k], false, exact_image));
    // The cost of one whole-line sample is about that of one trilinear pixel (the same
    // integrator along a line through the volume, TBB over all cores alike).
    const double sample_s = t_tri_u.median() / (static_cast<double>(opt.size) * opt.size);
    const std::vector<std::string> names = poses[0].parameter_names();

    // Random poses for the valid fraction, and the 64 corners of the range.
    std::vector<Pose> valid_poses;
    {
      TransgraphBenchOptions vo = opt;
      vo.poses = opt.valid_poses;
      vo.seed = opt.seed + 1;
      if (opt.valid_poses > 0) valid_poses = random_poses(vo, iso);
      for (int c = 0; c < 64; ++c) {
        Pose p;
        p.center_w_mm = iso;
        for (int n = 0; n < kPoseParameters; ++n)
          p.values[n] = ((c >> n) & 1 ? 1 : -1) * (n < 3 ? opt.range_mm : opt.range_deg);
        valid_poses.push_back(p);
      }
    }

    // Rows of one spacing: one per value type (the 16-bit ones converted from the float32 build).
    auto try_build = [&](const Spacing& mult, const std::string& tag_note) {
      std::vector<Row> out;
      Row row;
      row.ct = c.name;
      row.mult = mult;
      row.tri_u_s = t_tri_u.median();
      row.tri_d_s = t_tri_d.median();
      row.exact_s = t_exact.median();
      const TransgraphSettings st = settings_for(opt, mu, iso, mult, im);
      const TransgraphPlan plan = plan_transgraph(mu, im, st);
      TransgraphSettings st_untrimmed = st;
      st_untrimmed.trim_to_detector = false;
      const int64_t untrimmed = plan_transgraph(mu, im, st_untrimmed).sample_count;
      row.ds_mm = plan.table.ds_mm;
      row.dc_mm = plan.table.dc_mm;
      row.samples = plan.sample_count;
      const double table_bytes = static_cast<double>(plan.table.sub.size() * sizeof(TransgraphSubArray));
      const double bytes = static_cast<double>(plan.sample_count) * sizeof(float) + table_bytes;
      row.mib = bytes / (1024.0 * 1024.0);
      row.mib_untrimmed = (static_cast<double>(untrimmed) * sizeof(float) + table_bytes) / (1024.0 * 1024.0);
      const double est_s = sample_s * static_cast<double>(plan.sample_count);
      std::printf(
          "plan %-18s %-8s C0 %d x %d (%.3g mm), C1 %.4g mm: %.1f M samples (%.1f M untrimmed), %.0f MiB "
          "float32, ~%.0f s to build (bench estimate)\n",
          c.name.c_str(), mult.label().c_str(), plan.table.ns, plan.table.nt, row.ds_mm, row.dc_mm,
          plan.sample_count / 1e6, untrimmed / 1e6, row.mib, est_s);
      std::fflush(stdout);
      row.note = tag_note;
      TransgraphBuildOptions bo;
      bo.max_memory_gib = opt.max_memory_gib;
      bo.progress = !common.quiet;
      bo.verbose = true;  // the builder's own plan and estimate, on stderr
      if (bytes > limit_bytes) {
        try {  // only for its estimates: it refuses past the limit before filling anything
          (void)build_transgraph(mu, {im}, st, bo);
        } catch (const Error& e) {
          std::fprintf(stderr, "  %s\n", e.what());
        }
        row.note = fmt("skipped: needs %.2f GiB", bytes / (1024.0 * 1024.0 * 1024.0)) +
                   fmt(" > %.2g GiB", opt.max_memory_gib);
        out.push_back(row);
        return out;
      }
      if (est_s > opt.max_build_s) {
        row.note = fmt("skipped: build ~%.0f s", est_s) + fmt(" > %.0f s", opt.max_build_s);
        out.push_back(row);
        return out;
      }
      const auto t0 = std::chrono::steady_clock::now();
      const Transgraph tg = build_transgraph(mu, {im}, st, bo);
      row.build_s = bench::seconds_since(t0);
      row.built = true;
      const TransgraphRenderer renderer(tg);
      TransgraphRenderer renderer32(tg);
      renderer32.set_float32(true);
      for (const std::string& vt : opt.value_types) {
        TransgraphValueType type;
        if (!parse_transgraph_value_type(vt, &type)) fail("--value-types", "unknown value type \"" + vt + "\"");
        Row r = row;
        r.value_type = to_string(type);
        const TransgraphTable table = type == TransgraphValueType::kFloat32
                                          ? relayout_transgraph(tg.tables[0], TransgraphLayout::kOffsetMajor)
                                          : relayout_transgraph(convert_transgraph_values(tg.tables[0], type),
                                                                TransgraphLayout::kOffsetMajor);
        const TransgraphTable naive = relayout_transgraph(table, TransgraphLayout::kNaive);
        const TransgraphTable blocked = relayout_transgraph(table, TransgraphLayout::kBlocked);
        const double value_bytes = static_cast<double>(table.value_count) * transgraph_value_bytes(type);
        r.mib = (value_bytes + table_bytes) / (1024.0 * 1024.0);
        r.mib_untrimmed = (static_cast<double>(untrimmed) * transgraph_value_bytes(type) + table_bytes) /
                          (1024.0 * 1024.0);
        // Into reused images (render_timed).
        auto render = [&](const TransgraphTable& tb, const Pose& pose, bool deriv, Image& out,
                          const TransgraphRenderer* with = nullptr) {
          RenderRequest req;
          req.derivatives = deriv;
          const auto t = std::chrono::steady_clock::now();
          (with ? *with : renderer).render_table_into(tb, im, pose, req, out);
          return bench::seconds_since(t);
        };
        Image u, d, nu, nd, bu, u32;
        (void)render(table, poses[0], false, u32, &renderer32);
        double f32_err = 0, f32_vdiff = 0;
        (void)render(table, poses[0], true, d);
        (void)render(naive, poses[0], true, nd);
        (void)render(table, poses[0], false, u);
        (void)render(naive, poses[0], false, nu);
        (void)render(blocked, poses[0], false, bu);
        PoseTimes t_u(poses.size()), t_d(poses.size()), t_nu(poses.size()), t_nd(poses.size()), t_bu(poses.size()),
            t_u32(poses.size());
        double valid_sum = 0;
        RangeError u_err;
        std::vector<RangeError> d_err(names.size());
        // Each renderer and layout in its own timed loop over the poses (see the references above).
        auto time_loop = [&](PoseTimes& t, const TransgraphTable& tb, bool deriv, Image& out,
                             const TransgraphRenderer* with = nullptr) {
          for (int rep = 0; rep < opt.repeat; ++rep)
            for (size_t k = 0; k < poses.size(); ++k) t.add(k, render(tb, poses[k], deriv, out, with));
        };
        time_loop(t_u, table, false, u);
        time_loop(t_d, table, true, d);
        time_loop(t_nu, naive, false, nu);
        time_loop(t_nd, naive, true, nd);
        time_loop(t_bu, blocked, false, bu);
        const int64_t blocks0 = renderer32.fast_counts().block, general0 = renderer32.fast_counts().general;
        // The float32 lookup against the exact caster (the 20x figure): rounds that alternate the two
        // renderers' loops over the poses, so that both times of the ratio come from the same minutes of
        // these noisy machines (the exact caster's first times were taken before the build). Each
        // renderer keeps its own loop; per pose the fastest of every round (and, for the exact caster,
        // of its earlier loops).
        std::vector<double> round_ratio;
        for (int round = 0; round < kRatioRounds; ++round) {
          PoseTimes rx(poses.size()), r32(poses.size());
          for (int rep = 0; rep < opt.repeat; ++rep)
            for (size_t k = 0; k < poses.size(); ++k) rx.add(k, render_timed(*exact, im, poses[k], false, exact_image));
          time_loop(r32, table, false, u32, &renderer32);
          round_ratio.push_back(rx.median() / r32.median());
          for (size_t k = 0; k < poses.size(); ++k) t_exact.add(k, rx.best[k]), t_u32.add(k, r32.best[k]);
        }
        r.exact_s = t_exact.median();
        r.f32_round_ratio = round_ratio;
        {
          const double b = static_cast<double>(renderer32.fast_counts().block - blocks0),
                       g = static_cast<double>(renderer32.fast_counts().general - general0);
          r.f32_block_share = b + g > 0 ? b / (b + g) : NAN;
        }
        // Checks and errors, per pose (deterministic renderers: the images the timed loops made).
        for (size_t k = 0; k < poses.size(); ++k) {
          (void)render(table, poses[k], false, u);
          (void)render(table, poses[k], true, d);
          (void)render(naive, poses[k], false, nu);
          (void)render(naive, poses[k], true, nd);
          (void)render(blocked, poses[k], false, bu);
          (void)render(table, poses[k], false, u32, &renderer32);
          {
              const auto &a = u32.channel("U"), &b = u.channel("U"), &va = u32.channel("valid"),
                         &vb = u.channel("valid");
              const auto& rU = ref[k].channel("U");
              const double range = *std::max_element(rU.begin(), rU.end()) - *std::min_element(rU.begin(), rU.end());
              for (size_t q = 0; q < a.size(); ++q) {
                if ((va[q] > 0.5) != (vb[q] > 0.5)) f32_vdiff += 1.0 / (static_cast<double>(a.size()) * poses.size());
                if (va[q] > 0.5 && vb[q] > 0.5 && range > 0) f32_err = std::max(f32_err, std::abs(a[q] - b[q]) / range);
              }
            }
            if (nu.channel("U") != u.channel("U") || bu.channel("U") != u.channel("U") ||
                nd.channel("dU/d" + names[0]) != d.channel("dU/d" + names[0]))
              fail("bench transgraph", "the layouts render differently (a bug)");
            const auto& valid = d.channel("valid");
            double nv = 0;
            for (double v : valid) nv += v > 0.5;
            valid_sum += nv / static_cast<double>(valid.size());
            u_err.add(u.channel("U"), ref[k].channel("U"), u.channel("valid"));
            for (size_t n = 0; n < names.size(); ++n)
              d_err[n].add(d.channel("dU/d" + names[n]), ref[k].channel("dU/d" + names[n]), valid);
          }
        r.tg_u_s = t_u.median();
        r.tg_d_s = t_d.median();
        r.naive_u_s = t_nu.median();
        r.naive_d_s = t_nd.median();
        r.blocked_u_s = t_bu.median();
        r.f32_u_s = t_u32.median();
        r.f32_err = f32_err;
        r.f32_valid_diff = f32_vdiff;
        r.valid = valid_sum / static_cast<double>(poses.size());
        // Valid fraction over the extra poses (corners of the range included): the worst pose.
        r.valid_min = r.valid;
        for (const Pose& vp : valid_poses) {
          (void)render(table, vp, false, u);
          double nv = 0;
          for (double v : u.channel("valid")) nv += v > 0.5;
          r.valid_min = std::min(r.valid_min, nv / static_cast<double>(u.width * u.height));
        }
        r.u_rms = u_err.rms();
        r.u_max = u_err.max;
        for (size_t n = 0; n < names.size(); ++n) {
          r.d_rms.push_back(d_err[n].rms());
          r.d_max.push_back(d_err[n].count ? d_err[n].max : NAN);
        }
        std::fprintf(stderr,
                     "  %s %s %s: built in %.1f s, U %.2f ms (naive %.2f), U+d %.2f ms (naive %.2f), U rms "
                     "%.3g%%, worst dU rms %.3g%% of range, valid min %.4f; float32 U %.3f ms (%.1fx exact), "
                     "max |U32 - U64| %.2g of range, %.0f%% of its blocks by the block path; exact / float32 per "
                     "round: %s\n",
                     c.name.c_str(), mult.label().c_str(), r.value_type.c_str(), r.build_s, 1e3 * r.tg_u_s,
                     1e3 * r.naive_u_s, 1e3 * r.tg_d_s, 1e3 * r.naive_d_s, 100 * r.u_rms,
                     100 * r.worst_d_rms(), r.valid_min, 1e3 * r.f32_u_s, r.exact_s / r.f32_u_s, r.f32_err,
                     100 * r.f32_block_share, list_ratios(r.f32_round_ratio).c_str());
        out.push_back(r);
      }
      return out;
    };

    bool any = false;
    std::vector<Spacing> mults;
    for (const auto& text : opt.spacings) mults.push_back(parse_spacing(text));
    std::stable_sort(mults.begin(), mults.end(),
                     [](const Spacing& a, const Spacing& b) { return a.c0 * a.c1 > b.c0 * b.c1; });  // coarsest first
    for (const Spacing& m : mults) {
      for (Row& r : try_build(m, "")) {
        any = any || r.built;
        rows.push_back(std::move(r));
      }
    }
    // Nothing requested fits: fall back to coarser spacings (samples shrink about as m^-4).
    for (double m = mults.front().c0 * 1.5; !any && m <= mults.front().c0 * 8; m *= 1.5) {
      std::vector<Row> got = try_build(Spacing{m, m}, "coarser (requested spacings do not fit)");
      any = !got.empty() && got.front().built;
      if (any)
        for (Row& r : got) rows.push_back(std::move(r));
    }
  }

  std::vector<std::string> channels;  // the derivative channels, as in every built row
  for (const auto& n : Pose{}.parameter_names()) channels.push_back("dU/d" + n);

  // Table.
  std::printf(
      "\nTransgraph vs trilinear reference, AP %dx%d, %d random poses over +-%g mm / +-%g deg (times: "
      "medians over poses of the fastest of %d; errors: |TG - ref| / range of the reference channel over "
      "valid pixels; layouts: offset-major (default, tg*), naive (nv*), blocked (blk*), same values; nv/om = naive U "
      "time / offset-major U time)\n",
      opt.size, opt.size, opt.poses, opt.range_mm, opt.range_deg, opt.repeat);
  std::printf(
      "%-22s %-8s %-7s %6s %7s %7s %6s %7s %7s %7s %7s %7s %7s %7s %7s %7s %6s %7s %7s %8s %6s %8s %7s %7s %7s %7s  %s\n",
      "ct", "mult", "type", "ds_mm", "dc_mm", "MiB", "untrMiB", "build_s", "tgU_ms", "tgUd_ms", "nvU_ms", "nvUd_ms",
      "blkU_ms", "nv/om", "triUdms", "exactms", "xexact", "f32U_ms", "xexact32", "f32err", "xtriUd", "validmin", "Urms%", "Umax%", "dUrms%", "dUmax%",
      "note");
  for (const auto& r : rows) {
    std::printf(
        "%-22s %-8s %-7s %6s %7s %7.0f %6.0f %7s %7s %7s %7s %7s %7s %7s %7.1f %7.1f %7s %7s %7s %8s %6s %8s %7s %7s %7s "
        "%7s  "
        "%s\n",
        r.ct.c_str(), r.mult.label().c_str(), r.value_type.c_str(), fmt("%.3g", r.ds_mm).c_str(),
        fmt("%.4f", r.dc_mm).c_str(), r.mib, r.mib_untrimmed, fmt("%.1f", r.build_s).c_str(),
        fmt("%.2f", 1e3 * r.tg_u_s).c_str(), fmt("%.2f", 1e3 * r.tg_d_s).c_str(),
        fmt("%.2f", 1e3 * r.naive_u_s).c_str(), fmt("%.2f", 1e3 * r.naive_d_s).c_str(),
        fmt("%.2f", 1e3 * r.blocked_u_s).c_str(), fmt("%.2f", r.naive_u_s / r.tg_u_s).c_str(), 1e3 * r.tri_d_s, 1e3 * r.exact_s,
        fmt("%.1f", r.exact_s / r.tg_u_s).c_str(), fmt("%.3f", 1e3 * r.f32_u_s).c_str(),
        fmt("%.1f", r.exact_s / r.f32_u_s).c_str(), fmt("%.1e", r.f32_err).c_str(),
        fmt("%.1f", r.tri_d_s / r.tg_d_s).c_str(),
        fmt("%.4f", 100 * r.valid_min).c_str(), fmt("%.3f", 100 * r.u_rms).c_str(),
        fmt("%.2f", 100 * r.u_max).c_str(), fmt("%.3f", 100 * r.worst_d_rms()).c_str(),
        fmt("%.2f", 100 * r.worst_d_max()).c_str(), r.note.c_str());
  }
  std::printf("\nPer derivative channel: rms%% / max%% of the channel's range\n%-22s %-8s %-7s", "ct", "mult",
              "type");
  for (const auto& n : channels) std::printf(" %15s", n.c_str());
  std::printf("\n");
  for (const auto& r : rows) {
    if (!r.built) continue;
    std::printf("%-22s %-8s %-7s", r.ct.c_str(), r.mult.label().c_str(), r.value_type.c_str());
    for (size_t n = 0; n < r.d_rms.size(); ++n)
      std::printf(" %15s", (fmt("%.3f", 100 * r.d_rms[n]) + " / " + fmt("%.2f", 100 * r.d_max[n])).c_str());
    std::printf("\n");
  }
  // The figures, per built Transgraph.
  std::printf(
      "\nTargets: U < 5 ms, U+d < 15 ms, >= 20x exact (U, render.precision float32), U rms < 0.5%%, dU rms < 2%%, <= 200 MB (1e6 bytes), every "
      "pixel valid at every pose\n");
  for (const auto& r : rows) {
    if (!r.built) continue;
    auto mark = [](bool ok) { return ok ? "yes" : "NO"; };
    std::printf(
        "%-22s %-8s %-7s  U<5ms %-3s  Ud<15ms %-3s  20x %-3s  Urms %-3s  dUrms %-3s  200MB %-3s  valid %-3s\n",
        r.ct.c_str(), r.mult.label().c_str(), r.value_type.c_str(), mark(r.tg_u_s < 5e-3), mark(r.tg_d_s < 15e-3),
        mark(r.exact_s / r.f32_u_s >= 20), mark(r.u_rms < 5e-3), mark(r.worst_d_rms() < 2e-2),
        mark(r.mib * 1024 * 1024 <= 200e6), mark(r.valid_min == 1.0));
  }

  // CSV.
  const fs::path csv = out_dir / "bench_transgraph.csv";
  {
    std::ostringstream f;
    f << "ct,spacing_mult,value_type,ds_mm,dc_mm,samples,memory_mib,memory_untrimmed_mib,build_s,tg_U_s,"
         "tg_U_deriv_s,naive_layout_U_s,naive_layout_U_deriv_s,blocked_layout_U_s,float32_U_s,speedup32_vs_exact,"
         "speedup32_vs_exact_per_round,"
         "float32_max_diff_rel_range,float32_valid_diff_fraction,float32_block_path_share,trilinear_U_s,"
         "trilinear_U_deriv_s,exact_U_s,speedup_vs_exact,speedup_deriv_vs_trilinear,valid_fraction,"
         "valid_fraction_min,U_rms_rel_range,"
         "U_max_rel_range";
    for (const auto& n : channels) f << "," << n << "_rms_rel_range," << n << "_max_rel_range";
    f << ",note\n";
    for (const auto& r : rows) {
      auto num = [](double x) { return std::isfinite(x) ? fmt("%.6g", x) : std::string(); };
      f << r.ct << "," << r.mult.label() << "," << r.value_type << "," << num(r.ds_mm) << "," << num(r.dc_mm)
        << "," << r.samples << "," << num(r.mib) << "," << num(r.mib_untrimmed) << "," << num(r.build_s) << ","
        << num(r.tg_u_s) << "," << num(r.tg_d_s) << "," << num(r.naive_u_s) << "," << num(r.naive_d_s) << ","
        << num(r.blocked_u_s) << "," << num(r.f32_u_s) << "," << num(r.exact_s / r.f32_u_s) << ",";
      for (size_t q = 0; q < r.f32_round_ratio.size(); ++q) f << (q ? ";" : "") << num(r.f32_round_ratio[q]);
      f << "," << num(r.f32_err) << "," << num(r.f32_valid_diff) << "," << num(r.f32_block_share) << ","
        << num(r.tri_u_s) << "," << num(r.tri_d_s) << "," << num(r.exact_s) << ","
        << num(r.exact_s / r.tg_u_s) << "," << num(r.tri_d_s / r.tg_d_s) << "," << num(r.valid) << ","
        << num(r.valid_min) << "," << num(r.u_rms) << "," << num(r.u_max);
      for (size_t n = 0; n < channels.size(); ++n)
        f << "," << (n < r.d_rms.size() ? num(r.d_rms[n]) : "") << ","
          << (n < r.d_max.size() ? num(r.d_max[n]) : "");
      f << "," << r.note << "\n";
    }
    write_file_atomically(csv, f.str(), "CSV");
  }

  // Plots: error against memory and against render time, one series per case and quantity.
  std::vector<Series> vs_mem, vs_time;
  for (const std::string& ct : {std::string("abdomen_pelvis_ct_3mm"), std::string("chest_ct_1p5mm"),
                                std::string("ellipsoids_1.5mm")}) {
    const std::string tag = ct.rfind("abdomen", 0) == 0 ? "pelvis"
                            : ct.rfind("chest", 0) == 0 ? "chest"
                                                        : "phantom";
    Series mu_{tag + " U", {}, {}, {}, true}, md{tag + " worst dU/d*", {}, {}, {}, true};
    Series tu{tag + " U", {}, {}, {}, true}, td{tag + " worst dU/d*", {}, {}, {}, true};
    Series t32{tag + " U (f32)", {}, {}, {}, true};
    for (const auto& r : rows) {
      if (r.ct != ct || !r.built) continue;
      const std::string label = r.mult.label() + (r.value_type == "float32" ? "" : " " + r.value_type);
      mu_.x.push_back(r.mib), mu_.y.push_back(r.u_rms), mu_.point_labels.push_back(label);
      md.x.push_back(r.mib), md.y.push_back(r.worst_d_rms()), md.point_labels.push_back(label);
      tu.x.push_back(1e3 * r.tg_u_s), tu.y.push_back(r.u_rms), tu.point_labels.push_back(label);
      td.x.push_back(1e3 * r.tg_d_s), td.y.push_back(r.worst_d_rms()), td.point_labels.push_back(label);
      if (std::isfinite(r.f32_u_s))  // its U error: the float64 lookup's plus at most f32err
        t32.x.push_back(1e3 * r.f32_u_s), t32.y.push_back(r.u_rms + r.f32_err), t32.point_labels.push_back(label);
    }
    if (mu_.x.empty()) continue;
    vs_mem.push_back(mu_), vs_mem.push_back(md);
    vs_time.push_back(tu), vs_time.push_back(td);
    if (!t32.x.empty()) vs_time.push_back(t32);
  }
  const std::string what = "Transgraph, AP " + std::to_string(opt.size) + "x" + std::to_string(opt.size) +
                           ", " + std::to_string(opt.poses) + " poses over +-" + fmt("%g", opt.range_mm) +
                           " mm / +-" + fmt("%g", opt.range_deg) + " deg";
  write_plot_png(out_dir / "bench_transgraph_error_vs_memory.png", what + ": error vs memory", "memory (MiB)",
                 "RMS error / range of the reference channel", vs_mem, true, true);
  write_plot_png(out_dir / "bench_transgraph_error_vs_time.png", what + ": error vs render time",
                 "render time (ms): U-only render for U, U + derivatives render for dU/d*",
                 "RMS error / range of the reference channel", vs_time, true, true);
  std::printf("\nwrote %s, %s and %s (total %.0f s)\n", csv.c_str(),
              (out_dir / "bench_transgraph_error_vs_memory.png").c_str(),
              (out_dir / "bench_transgraph_error_vs_time.png").c_str(), bench::seconds_since(start));
}

}  // namespace

void add_bench_transgraph_command(CLI::App* bench, Common& common) {
  auto opt = std::make_shared<TransgraphBenchOptions>();
  auto* cmd = bench->add_subcommand(
      "transgraph",
      "Transgraph size, build and render time, and accuracy against the trilinear integrator over "
      "random poses of its range (shared CTs and an ellipsoid phantom)");
  cmd->add_option("--data", opt->data,
                  "folder with the shared CTs (default $DRRLAB_DATA_DIR, else ../shared/data)");
  cmd->add_option("--size", opt->size, "detector N (N x N)")
      ->check(CLI::Range(8, 4096))
      ->capture_default_str();
  cmd->add_option("--poses", opt->poses, "random poses across the range")
      ->check(CLI::Range(1, 1000))
      ->capture_default_str();
  cmd->add_option("--repeat", opt->repeat, "timed renders per pose (fastest counts; median over poses)")
      ->check(CLI::Range(1, 100))
      ->capture_default_str();
  cmd->add_option("--spacings", opt->spacings,
                  "multipliers of the default sample spacings (C0: smallest voxel spacing; C1: z_t ds / R), comma "
                  "separated: m (both) or m0:m1 (C0 x m0, C1 x m1)")
      ->delimiter(',')
      ->capture_default_str();
  cmd->add_option("--value-types", opt->value_types,
                  "value types to measure (float32, float16, quantised16; the 16-bit ones converted from the "
                  "float32 build), comma separated")
      ->delimiter(',')
      ->capture_default_str();
  cmd->add_option("--cases", opt->cases, "what to image: pelvis, chest, phantom (comma separated)")
      ->delimiter(',')
      ->capture_default_str();
  cmd->add_option("--valid-poses", opt->valid_poses,
                  "extra random poses (besides the 64 corners of the range) for the worst valid fraction")
      ->check(CLI::Range(0, 100000))
      ->capture_default_str();
  cmd->add_option("--range-mm", opt->range_mm, "translation range +- (mm)")
      ->check(CLI::Range(0.0, 200.0))
      ->capture_default_str();
  cmd->add_option("--range-deg", opt->range_deg, "rotation range +- (degrees)")
      ->check(CLI::Range(0.0, 45.0))
      ->capture_default_str();
  cmd->add_option("--max-memory-gib", opt->max_memory_gib, "skip a Transgraph larger than this")
      ->check(CLI::PositiveNumber)
      ->capture_default_str();
  cmd->add_option("--max-build-s", opt->max_build_s,
                  "skip a Transgraph whose estimated build time exceeds this")
      ->check(CLI::PositiveNumber)
      ->capture_default_str();
  cmd->add_option("--seed", opt->seed, "pose seed")->capture_default_str();
  cmd->add_option("--out", opt->out, "output folder")->capture_default_str();
  cmd->add_option("--threads", common.threads, "worker threads (default: all cores)")
      ->check(CLI::Range(0, 4096));
  cmd->add_flag("--quiet,-q", common.quiet, "no progress bar");
  cmd->footer(
      "Writes OUT/bench_transgraph.csv, OUT/bench_transgraph_error_vs_memory.png and "
      "OUT/bench_transgraph_error_vs_time.png; prints the table on stdout.");
  cmd->callback([opt, &common] {
    const auto guard = apply_common(common);
    run_bench_transgraph(*opt, common);
  });
}

}  // namespace drrlab::cli
