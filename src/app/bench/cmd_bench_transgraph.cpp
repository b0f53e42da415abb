// drrlab bench transgraph: size, build time, render time and accuracy of the Transgraph
// (reference/transgraph/transgraph.h) against the exact trilinear integrator (the field it tabulates)
// and the exact caster, on the shared CTs and a voxelised ellipsoid phantom, for several
// sample spacings, over random poses spread across the whole pose range it was built for.
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <memory>
#include <random>
#include <sstream>
#include <string>
#include <vector>

#include "app/bench/bench_transgraph.h"
#include "app/bench/bench_util.h"
#include "app/bench/plot.h"
#include "app/commands.h"
#include "core/error.h"
#include "core/phantom.h"
#include "core/scene.h"
#include "pipeline/pipeline.h"
#include "reference/transgraph/transgraph.h"

namespace drrlab::cli {

namespace {

namespace fs = std::filesystem;
using namespace bench::transgraph;
using bench::fmt_or_dash;
using bench::method_scene;

constexpr int kPoseParameters = 6;  // euler: tx ty tz rx ry rz

std::string list_ratios(const std::vector<double>& v) {
  std::string out;
  char buf[32];
  for (double x : v) {
    std::snprintf(buf, sizeof buf, "%s%.1fx", out.empty() ? "" : ", ", x);
    out += buf;
  }
  return out;
}

// Per pose the fastest of its timed renders; the median of those over the poses.
struct PoseTimes {
  std::vector<double> best;
  explicit PoseTimes(size_t n) : best(n, INFINITY) {}
  void add(size_t k, double s) { best[k] = std::min(best[k], s); }
  double median() const { return bench::median(best); }
};

// Renders once into `out` and returns the wall time. Every renderer renders into a reused image
// (Renderer::render_into), as a loop over poses does: fresh output buffers would add their page
// faults (about 10 ms for the 3.5 MiB of U + 6 derivative channels at 256^2 on these virtual
// machines) to every timing.
double render_timed(const Renderer& r, const Imager& im, const Pose& pose, bool derivatives, Image& out) {
  RenderRequest req;
  req.derivatives = derivatives;
  return bench::time_call([&] { r.render_into(im, pose, req, out); });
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

// ---------------------------------------------------------------------------------
// Cases, poses, settings
// ---------------------------------------------------------------------------------

// One imaged object: a CT (HU -> mu) or the voxelised phantom.
struct Case {
  std::string name, tag;
  SceneData data;
};

Case load_ct(const fs::path& file) {
  bench::require_shared_ct(file);
  Case c;
  c.name = bench::ct_name(file);
  c.tag = bench::ct_tag(c.name);
  c.data.mu = bench::read_ct_mu(file);
  return c;
}

// The phantom of bench smooth: three ellipsoids, 100^3 voxels of 1.5 mm.
Case make_phantom_case() {
  Case c;
  c.name = bench::kPhantomName;
  c.tag = "phantom";
  c.data.mu = bench::voxelize_bench_phantom(bench::bench_phantom());
  return c;
}

// The Transgraph settings over +-range about the identity, rotation centre at `iso`.
TransgraphSettings settings_for(const TransgraphBenchOptions& opt, const Volume& mu, const Vec3& iso,
                                const Spacing& mult) {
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

// Random poses for the valid fraction (seed + 1), and the 64 corners of the range.
std::vector<Pose> valid_fraction_poses(const TransgraphBenchOptions& opt, const Vec3& iso) {
  std::vector<Pose> valid_poses;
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
  return valid_poses;
}

// ---------------------------------------------------------------------------------
// One case
// ---------------------------------------------------------------------------------

// The references of one case, measured once: the trilinear integral (U, and U + derivatives)
// and the exact caster (U), timed per pose.
struct References {
  explicit References(size_t poses) : ref(poses), t_tri_u(poses), t_tri_d(poses), t_exact(poses) {}
  std::unique_ptr<Renderer> tri, exact;
  std::vector<Image> ref;               // the trilinear U + derivatives at every pose
  PoseTimes t_tri_u, t_tri_d, t_exact;  // t_exact also gathers the float32 comparison's rounds
  Image exact_image;                    // the exact caster's reused image
  double sample_s = 0;                  // estimated build cost of one whole-line sample
};

// What measuring the Transgraphs of one case needs.
struct CaseBench {
  const TransgraphBenchOptions& opt;
  const Common& common;
  const Case& c;
  const Volume& mu;
  Vec3 iso;
  Imager im;
  std::vector<Pose> poses, valid_poses;
  std::vector<std::string> names;  // the pose parameters
  References refs;
};

References measure_references(const TransgraphBenchOptions& opt, const Case& c, const Imager& im,
                              const std::vector<Pose>& poses) {
  References refs(poses.size());
  refs.tri = make_renderer(method_scene("trilinear"), c.data);
  refs.exact = make_renderer(method_scene("exact"), c.data);
  Image tri_u_image, tri_d_image;
  (void)render_timed(*refs.exact, im, poses[0], false, refs.exact_image);
  (void)render_timed(*refs.tri, im, poses[0], true, tri_d_image);
  // Each renderer is timed in its own loop over the poses (as a registration loop runs one renderer
  // pose after pose), so that it does not find its caches filled by another's data.
  for (int rep = 0; rep < opt.repeat; ++rep)
    for (size_t k = 0; k < poses.size(); ++k) {
      refs.t_tri_d.add(k, render_timed(*refs.tri, im, poses[k], true, tri_d_image));
      if (rep == 0) refs.ref[k] = tri_d_image;
    }
  for (int rep = 0; rep < opt.repeat; ++rep)
    for (size_t k = 0; k < poses.size(); ++k)
      refs.t_tri_u.add(k, render_timed(*refs.tri, im, poses[k], false, tri_u_image));
  for (int rep = 0; rep < opt.repeat; ++rep)
    for (size_t k = 0; k < poses.size(); ++k)
      refs.t_exact.add(k, render_timed(*refs.exact, im, poses[k], false, refs.exact_image));
  // The cost of one whole-line sample is about that of one trilinear pixel (the same
  // integrator along a line through the volume, TBB over all cores alike).
  refs.sample_s = refs.t_tri_u.median() / (static_cast<double>(opt.size) * opt.size);
  return refs;
}

// One spacing's plan: the settings, the row so far (sizes, reference times), and what the
// build would cost.
struct Planned {
  TransgraphSettings st;
  Row row;
  int64_t untrimmed = 0;  // samples without trimming to the detector
  double table_bytes = 0, bytes = 0, est_s = 0;
};

Planned plan_spacing(const CaseBench& cb, const Spacing& mult, const std::string& tag_note) {
  Planned p;
  Row& row = p.row;
  row.ct = cb.c.name;
  row.mult = mult;
  row.tri_u_s = cb.refs.t_tri_u.median();
  row.tri_d_s = cb.refs.t_tri_d.median();
  row.exact_s = cb.refs.t_exact.median();
  p.st = settings_for(cb.opt, cb.mu, cb.iso, mult);
  const TransgraphPlan plan = plan_transgraph(cb.mu, cb.im, p.st);
  TransgraphSettings st_untrimmed = p.st;
  st_untrimmed.trim_to_detector = false;
  p.untrimmed = plan_transgraph(cb.mu, cb.im, st_untrimmed).sample_count;
  row.ds_mm = plan.table.ds_mm;
  row.dc_mm = plan.table.dc_mm;
  row.samples = plan.sample_count;
  p.table_bytes = static_cast<double>(plan.table.sub.size() * sizeof(TransgraphSubArray));
  p.bytes = static_cast<double>(plan.sample_count) * sizeof(float) + p.table_bytes;
  row.mib = bench::mib(p.bytes);
  row.mib_untrimmed = bench::mib(static_cast<double>(p.untrimmed) * sizeof(float) + p.table_bytes);
  p.est_s = cb.refs.sample_s * static_cast<double>(plan.sample_count);
  std::printf(
      "plan %-18s %-8s C0 %d x %d (%.3g mm), C1 %.4g mm: %.1f M samples (%.1f M untrimmed), %.0f MiB "
      "float32, ~%.0f s to build (bench estimate)\n",
      cb.c.name.c_str(), mult.label().c_str(), plan.table.ns, plan.table.nt, row.ds_mm, row.dc_mm,
      plan.sample_count / 1e6, p.untrimmed / 1e6, row.mib, p.est_s);
  std::fflush(stdout);
  row.note = tag_note;
  return p;
}

// The three layouts of one value type's table (same values).
struct Tables {
  TransgraphTable table, naive, blocked;  // offset-major (the default), naive, blocked
};

Tables make_tables(const Transgraph& tg, TransgraphValueType type) {
  Tables t;
  t.table = type == TransgraphValueType::kFloat32
                ? relayout_transgraph(tg.tables[0], TransgraphLayout::kOffsetMajor)
                : relayout_transgraph(convert_transgraph_values(tg.tables[0], type),
                                      TransgraphLayout::kOffsetMajor);
  t.naive = relayout_transgraph(t.table, TransgraphLayout::kNaive);
  t.blocked = relayout_transgraph(t.table, TransgraphLayout::kBlocked);
  return t;
}

// The Transgraph renderers of one build: the float64 lookup and the float32 one.
struct Lookups {
  const TransgraphRenderer& f64;
  const TransgraphRenderer& f32;
  // Renders `tb` into the reused image `out` (render_timed) and returns the wall time.
  double render(const TransgraphTable& tb, const Imager& im, const Pose& pose, bool deriv, Image& out,
                bool float32 = false) const {
    RenderRequest req;
    req.derivatives = deriv;
    return bench::time_call([&] { (float32 ? f32 : f64).render_table_into(tb, im, pose, req, out); });
  }
};

// The reused images of each layout and lookup, and their times per pose.
struct LayoutImages {
  Image u, d, nu, nd, bu, u32;
};
struct LayoutTimes {
  explicit LayoutTimes(size_t n) : u(n), d(n), nu(n), nd(n), bu(n), u32(n) {}
  PoseTimes u, d, nu, nd, bu, u32;
};

// Each renderer and layout in its own timed loop over the poses (see measure_references()),
// after one untimed render of each.
void time_layouts(const CaseBench& cb, const Lookups& lk, const Tables& t, LayoutImages& img,
                  LayoutTimes& times) {
  const Pose& p0 = cb.poses[0];
  (void)lk.render(t.table, cb.im, p0, false, img.u32, true);
  (void)lk.render(t.table, cb.im, p0, true, img.d);
  (void)lk.render(t.naive, cb.im, p0, true, img.nd);
  (void)lk.render(t.table, cb.im, p0, false, img.u);
  (void)lk.render(t.naive, cb.im, p0, false, img.nu);
  (void)lk.render(t.blocked, cb.im, p0, false, img.bu);
  auto time_loop = [&](PoseTimes& pt, const TransgraphTable& tb, bool deriv, Image& out) {
    for (int rep = 0; rep < cb.opt.repeat; ++rep)
      for (size_t k = 0; k < cb.poses.size(); ++k) pt.add(k, lk.render(tb, cb.im, cb.poses[k], deriv, out));
  };
  time_loop(times.u, t.table, false, img.u);
  time_loop(times.d, t.table, true, img.d);
  time_loop(times.nu, t.naive, false, img.nu);
  time_loop(times.nd, t.naive, true, img.nd);
  time_loop(times.bu, t.blocked, false, img.bu);
}

// The float32 lookup against the exact caster (the 20x figure): rounds that alternate the two
// renderers' loops over the poses, so that both times of the ratio come from the same minutes of
// these noisy machines (the exact caster's first times were taken before the build). Each
// renderer keeps its own loop; per pose the fastest of every round (and, for the exact caster,
// of its earlier loops). Returns the exact / float32 ratio of each round.
std::vector<double> float32_rounds(CaseBench& cb, const Lookups& lk, const TransgraphTable& table, Image& u32,
                                   PoseTimes& t_u32) {
  std::vector<double> round_ratio;
  const size_t n = cb.poses.size();
  for (int round = 0; round < kRatioRounds; ++round) {
    PoseTimes rx(n), r32(n);
    for (int rep = 0; rep < cb.opt.repeat; ++rep)
      for (size_t k = 0; k < n; ++k)
        rx.add(k, render_timed(*cb.refs.exact, cb.im, cb.poses[k], false, cb.refs.exact_image));
    for (int rep = 0; rep < cb.opt.repeat; ++rep)
      for (size_t k = 0; k < n; ++k) r32.add(k, lk.render(table, cb.im, cb.poses[k], false, u32, true));
    round_ratio.push_back(rx.median() / r32.median());
    for (size_t k = 0; k < n; ++k) cb.refs.t_exact.add(k, rx.best[k]), t_u32.add(k, r32.best[k]);
  }
  return round_ratio;
}

// The errors gathered over the poses.
struct Accuracy {
  double f32_err = 0, f32_vdiff = 0, valid_sum = 0;
  RangeError u_err;
  std::vector<RangeError> d_err;
};

// Checks and errors, per pose (deterministic renderers: the images the timed loops made): the
// float32 lookup against the float64 one, the layouts against each other (a bug if they
// differ), the valid fraction and the errors against the trilinear reference.
Accuracy check_poses(const CaseBench& cb, const Lookups& lk, const Tables& t, LayoutImages& img) {
  Accuracy acc;
  acc.d_err.resize(cb.names.size());
  const size_t poses = cb.poses.size();
  for (size_t k = 0; k < poses; ++k) {
    const Pose& pose = cb.poses[k];
    (void)lk.render(t.table, cb.im, pose, false, img.u);
    (void)lk.render(t.table, cb.im, pose, true, img.d);
    (void)lk.render(t.naive, cb.im, pose, false, img.nu);
    (void)lk.render(t.naive, cb.im, pose, true, img.nd);
    (void)lk.render(t.blocked, cb.im, pose, false, img.bu);
    (void)lk.render(t.table, cb.im, pose, false, img.u32, true);
    const Image& ref = cb.refs.ref[k];
    {
      const auto &a = img.u32.channel("U"), &b = img.u.channel("U"), &va = img.u32.channel("valid"),
                 &vb = img.u.channel("valid");
      const auto& rU = ref.channel("U");
      const double range = *std::max_element(rU.begin(), rU.end()) - *std::min_element(rU.begin(), rU.end());
      for (size_t q = 0; q < a.size(); ++q) {
        if ((va[q] > 0.5) != (vb[q] > 0.5)) acc.f32_vdiff += 1.0 / (static_cast<double>(a.size()) * poses);
        if (va[q] > 0.5 && vb[q] > 0.5 && range > 0)
          acc.f32_err = std::max(acc.f32_err, std::abs(a[q] - b[q]) / range);
      }
    }
    const std::string d0 = "dU/d" + cb.names[0];
    if (img.nu.channel("U") != img.u.channel("U") || img.bu.channel("U") != img.u.channel("U") ||
        img.nd.channel(d0) != img.d.channel(d0))
      fail("bench transgraph", "the layouts render differently (a bug)");
    const auto& valid = img.d.channel("valid");
    double nv = 0;
    for (double v : valid) nv += v > 0.5;
    acc.valid_sum += nv / static_cast<double>(valid.size());
    acc.u_err.add(img.u.channel("U"), ref.channel("U"), img.u.channel("valid"));
    for (size_t n = 0; n < cb.names.size(); ++n)
      acc.d_err[n].add(img.d.channel("dU/d" + cb.names[n]), ref.channel("dU/d" + cb.names[n]), valid);
  }
  return acc;
}

// The worst valid fraction over the extra poses (corners of the range included) and `start`.
double worst_valid_fraction(const CaseBench& cb, const Lookups& lk, const TransgraphTable& table, Image& u,
                            double start) {
  double worst = start;
  for (const Pose& vp : cb.valid_poses) {
    (void)lk.render(table, cb.im, vp, false, u);
    double nv = 0;
    for (double v : u.channel("valid")) nv += v > 0.5;
    worst = std::min(worst, nv / static_cast<double>(u.width * u.height));
  }
  return worst;
}

void print_row_summary(const Row& r) {
  std::fprintf(stderr,
               "  %s %s %s: built in %.1f s, U %.2f ms (naive %.2f), U+d %.2f ms (naive %.2f), U rms "
               "%.3g%%, worst dU rms %.3g%% of range, valid min %.4f; float32 U %.3f ms (%.1fx exact), "
               "max |U32 - U64| %.2g of range, %.0f%% of its blocks by the block path; exact / float32 per "
               "round: %s\n",
               r.ct.c_str(), r.mult.label().c_str(), r.value_type.c_str(), r.build_s, 1e3 * r.tg_u_s,
               1e3 * r.naive_u_s, 1e3 * r.tg_d_s, 1e3 * r.naive_d_s, 100 * r.u_rms, 100 * r.worst_d_rms(),
               r.valid_min, 1e3 * r.f32_u_s, r.exact_s / r.f32_u_s, r.f32_err, 100 * r.f32_block_share,
               list_ratios(r.f32_round_ratio).c_str());
}

// One value type of a built Transgraph (the 16-bit ones converted from the float32 build):
// memory, timings of every layout and of the float32 lookup, errors and valid fractions.
Row measure_value_type(CaseBench& cb, const Planned& p, const Transgraph& tg, const Lookups& lk,
                       TransgraphValueType type) {
  Row r = p.row;
  r.value_type = to_string(type);
  const Tables t = make_tables(tg, type);
  const double value_bytes = static_cast<double>(t.table.value_count) * transgraph_value_bytes(type);
  r.mib = bench::mib(value_bytes + p.table_bytes);
  r.mib_untrimmed =
      bench::mib(static_cast<double>(p.untrimmed) * transgraph_value_bytes(type) + p.table_bytes);
  LayoutImages img;
  LayoutTimes times(cb.poses.size());
  time_layouts(cb, lk, t, img, times);
  const int64_t blocks0 = lk.f32.fast_counts().block, general0 = lk.f32.fast_counts().general;
  r.f32_round_ratio = float32_rounds(cb, lk, t.table, img.u32, times.u32);
  r.exact_s = cb.refs.t_exact.median();
  {
    const double b = static_cast<double>(lk.f32.fast_counts().block - blocks0),
                 g = static_cast<double>(lk.f32.fast_counts().general - general0);
    r.f32_block_share = b + g > 0 ? b / (b + g) : NAN;
  }
  const Accuracy acc = check_poses(cb, lk, t, img);
  r.tg_u_s = times.u.median();
  r.tg_d_s = times.d.median();
  r.naive_u_s = times.nu.median();
  r.naive_d_s = times.nd.median();
  r.blocked_u_s = times.bu.median();
  r.f32_u_s = times.u32.median();
  r.f32_err = acc.f32_err;
  r.f32_valid_diff = acc.f32_vdiff;
  r.valid = acc.valid_sum / static_cast<double>(cb.poses.size());
  r.valid_min = worst_valid_fraction(cb, lk, t.table, img.u, r.valid);
  r.u_rms = acc.u_err.rms();
  r.u_max = acc.u_err.max;
  for (const RangeError& e : acc.d_err) {
    r.d_rms.push_back(e.rms());
    r.d_max.push_back(e.count ? e.max : NAN);
  }
  print_row_summary(r);
  return r;
}

// Rows of one spacing: one per value type, or one skipped row when the Transgraph would
// exceed --max-memory-gib or --max-build-s.
std::vector<Row> measure_spacing(CaseBench& cb, const Spacing& mult, const std::string& tag_note) {
  Planned p = plan_spacing(cb, mult, tag_note);
  Row& row = p.row;
  TransgraphBuildOptions bo;
  bo.max_memory_gib = cb.opt.max_memory_gib;
  bo.progress = !cb.common.quiet;
  bo.verbose = true;  // the builder's own plan and estimate, on stderr
  const double limit_bytes = cb.opt.max_memory_gib * 1024.0 * 1024.0 * 1024.0;
  if (p.bytes > limit_bytes) {
    try {  // only for its estimates: it refuses past the limit before filling anything
      (void)build_transgraph(cb.mu, {cb.im}, p.st, bo);
    } catch (const Error& e) {
      std::fprintf(stderr, "  %s\n", e.what());
    }
    row.note = fmt_or_dash("skipped: needs %.2f GiB", bench::gib(p.bytes)) +
               fmt_or_dash(" > %.2g GiB", cb.opt.max_memory_gib);
    return {row};
  }
  if (p.est_s > cb.opt.max_build_s) {
    row.note = fmt_or_dash("skipped: build ~%.0f s", p.est_s) + fmt_or_dash(" > %.0f s", cb.opt.max_build_s);
    return {row};
  }
  const auto t0 = bench::Clock::now();
  const Transgraph tg = build_transgraph(cb.mu, {cb.im}, p.st, bo);
  row.build_s = bench::seconds_since(t0);
  row.built = true;
  const TransgraphRenderer renderer(tg);
  TransgraphRenderer renderer32(tg);
  renderer32.set_float32(true);
  const Lookups lk{renderer, renderer32};
  std::vector<Row> out;
  for (const std::string& vt : cb.opt.value_types) {
    TransgraphValueType type;
    if (!parse_transgraph_value_type(vt, &type)) fail("--value-types", "unknown value type \"" + vt + "\"");
    out.push_back(measure_value_type(cb, p, tg, lk, type));
  }
  return out;
}

// Every requested spacing, coarsest first; when none fits, coarser ones until one does
// (samples shrink about as m^-4).
void measure_spacings(CaseBench& cb, std::vector<Row>& rows) {
  bool any = false;
  std::vector<Spacing> mults;
  for (const auto& text : cb.opt.spacings) mults.push_back(parse_spacing(text));
  std::stable_sort(mults.begin(), mults.end(), [](const Spacing& a, const Spacing& b) {
    return a.c0 * a.c1 > b.c0 * b.c1;
  });  // coarsest first
  for (const Spacing& m : mults) {
    for (Row& r : measure_spacing(cb, m, "")) {
      any = any || r.built;
      rows.push_back(std::move(r));
    }
  }
  for (double m = mults.front().c0 * 1.5; !any && m <= mults.front().c0 * 8; m *= 1.5) {
    std::vector<Row> got = measure_spacing(cb, Spacing{m, m}, "coarser (requested spacings do not fit)");
    any = !got.empty() && got.front().built;
    if (any)
      for (Row& r : got) rows.push_back(std::move(r));
  }
}

// One case: its references at the random poses, then its Transgraphs.
void measure_case(const TransgraphBenchOptions& opt, const Common& common, const Case& c,
                  std::vector<Row>& rows) {
  const Volume& mu = *c.data.mu;
  const Vec3 iso = mu.center_ct_mm();
  const Imager im = bench::ap_imager(iso, opt.size);
  std::vector<Pose> poses = random_poses(opt, iso);
  std::fprintf(stderr, "bench transgraph: %s (%lld x %lld x %lld voxels), references at %d poses...\n",
               c.name.c_str(), static_cast<long long>(mu.dims[0]), static_cast<long long>(mu.dims[1]),
               static_cast<long long>(mu.dims[2]), opt.poses);
  References refs = measure_references(opt, c, im, poses);
  std::vector<std::string> names = poses[0].parameter_names();
  CaseBench cb{opt,
               common,
               c,
               mu,
               iso,
               im,
               std::move(poses),
               valid_fraction_poses(opt, iso),
               std::move(names),
               std::move(refs)};
  measure_spacings(cb, rows);
}

void check_options(const TransgraphBenchOptions& opt) {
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
}

void run_bench_transgraph(const TransgraphBenchOptions& opt, const Common& common) {
  const auto start = bench::Clock::now();
  check_options(opt);
  const fs::path dir = bench::data_folder(opt.data);
  const fs::path out_dir = opt.out;
  bench::make_output_folder(out_dir);
  std::vector<Row> rows;
  const char* const tags[3] = {"pelvis", "chest", "phantom"};
  for (int which = 0; which < 3; ++which) {
    if (std::find(opt.cases.begin(), opt.cases.end(), tags[which]) == opt.cases.end()) continue;
    const Case c = which < 2 ? load_ct(dir / bench::kSharedCts[which]) : make_phantom_case();
    measure_case(opt, common, c, rows);
  }

  std::vector<std::string> channels;  // the derivative channels, as in every built row
  for (const auto& n : Pose{}.parameter_names()) channels.push_back("dU/d" + n);
  print_tables(opt, rows, channels);
  const fs::path csv = out_dir / "bench_transgraph.csv";
  write_csv(csv, rows, channels);
  const fs::path vs_memory = out_dir / "bench_transgraph_error_vs_memory.png";
  const fs::path vs_time = out_dir / "bench_transgraph_error_vs_time.png";
  write_plots(opt, rows, vs_memory, vs_time);
  std::printf("\nwrote %s, %s and %s (total %.0f s)\n", csv.c_str(), vs_memory.c_str(), vs_time.c_str(),
              bench::seconds_since(start));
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
  cmd->add_option(
         "--spacings", opt->spacings,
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
