// drrlab bench gl: error against run time of render.method "gl" (gl/gl_renderer.h) on the shared CTs
// and the golden phantom cases, for every accumulator, feed, rule and slices-per-voxel setting, with
// the exact caster, the trilinear integrator and (given a file) the Transgraph float32 lookup timed in
// the same run; the derivative images' error against the central-difference step; and the seed's
// interpolation artifacts (fig. 5.9, 5.10) as PNGs.
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <map>
#include <optional>
#include <string>
#include <tuple>
#include <vector>

#include "app/bench/bench_util.h"
#include "app/bench/plot.h"
#include "app/commands.h"
#include "core/error.h"
#include "core/scene.h"
#include "gl/gl_renderer.h"
#include "pipeline/pipeline.h"
#include "reference/analytic.h"
#include "reference/exact_caster.h"
#include "reference/trilinear.h"

namespace drrlab::cli {

namespace {

namespace fs = std::filesystem;
using gl::GlRenderer;
using gl::GlSettings;

struct GlBenchOptions {
  std::string data, out = "out/bench", golden = "golden/scenes", context = "osmesa";
  std::vector<int> sizes{256, 512};
  std::vector<std::string> cases{"pelvis", "chest", "golden"};
  std::vector<std::string> transgraphs;  // tag=file
  int repeat = 5;
  bool quick = false;  // the float32 and 0-4-4 modes at 1 slice per voxel only
};

struct Case {
  std::string name, tag;
  Volume mu;
  Imager imager;  // its size is replaced per --sizes
  Pose pose;
  std::string transgraph;
  std::optional<EllipsoidPhantom> phantom;  // golden cases: the closed form the voxels sample
};

Imager resized(Imager im, int n) {
  // The same detector area, n x n pixels.
  const double w = im.du_mm * im.cols, h = im.dv_mm * im.rows;
  im.cols = im.rows = n;
  im.du_mm = w / n;
  im.dv_mm = h / n;
  return im;
}

std::vector<GlSettings> modes(const GlBenchOptions& o) {
  std::vector<GlSettings> out;
  auto add = [&](const std::string& acc, const std::string& feed, const std::string& filter,
                 const std::string& rule, int s) {
    GlSettings g;
    g.context = o.context;
    g.accumulator = acc;
    g.feed = feed;
    g.filter = filter;
    g.rule = rule;
    g.slices_per_voxel = s;
    out.push_back(g);
  };
  for (int s : {1, 2, 4}) {
    if (o.quick && s > 1) continue;
    add("float32", "after-interpolation", "linear", "trapezoid", s);  // the float twins come first
    add("float32", "after-interpolation", "nearest", "trapezoid", s);
    add("float32", "after-interpolation", "linear", "midpoint", s);
    for (const auto& acc : gl::bit_scheme_names()) {
      if (o.quick && acc != "0-4-4") continue;
      add(acc, "after-interpolation", "linear", "trapezoid", s);
      add(acc, "before-interpolation", "nearest", "trapezoid", s);
    }
  }
  return out;
}

template <class F>
double time_per_call(int repeat, F&& f) {
  f();  // warm (shader JIT, page faults)
  std::vector<double> t;
  for (int r = 0; r < repeat; ++r) t.push_back(bench::time_call(f));
  return bench::median(t);
}

std::vector<Case> load_cases(const GlBenchOptions& o) {
  std::vector<Case> out;
  const fs::path data = bench::data_folder(o.data);
  for (const char* file : bench::kSharedCts) {
    const std::string tag = bench::ct_tag(bench::ct_name(file));
    if (std::find(o.cases.begin(), o.cases.end(), tag) == o.cases.end()) continue;
    bench::require_shared_ct(data / file);
    Case c;
    c.name = bench::ct_name(file);
    c.tag = tag;
    c.mu = bench::read_ct_mu(data / file);
    c.imager = bench::ap_imager(c.mu, 256);
    // A registration-sized perturbation of the AP pose: oblique rays, a non-trivial stack choice.
    c.pose.values = {2.0, -3.0, 1.5, 4.0, -6.0, 10.0};
    c.pose.center_w_mm = c.mu.center_ct_mm();
    for (const auto& t : o.transgraphs)
      if (t.rfind(tag + "=", 0) == 0) c.transgraph = t.substr(tag.size() + 1);
    out.push_back(std::move(c));
  }
  if (std::find(o.cases.begin(), o.cases.end(), "golden") != o.cases.end()) {
    for (const char* name : {"ellipsoids_exact_euler", "ellipsoids_trilinear_derivatives_euler"}) {
      const fs::path file = fs::path(o.golden) / (std::string(name) + ".json");
      if (!fs::exists(file))
        fail(file.string(), "golden scene not found (run from the source folder or give --golden)");
      const Scene scene = read_scene_file(file);
      SceneData d = load_scene_data(scene);
      if (!d.mu) continue;
      Case c;
      c.name = name;
      c.tag = "golden";
      c.mu = std::move(*d.mu);
      c.imager = scene.imagers.front();
      c.pose = scene.poses.front();
      c.phantom = make_phantom(scene.volume);
      out.push_back(std::move(c));
    }
  }
  return out;
}

struct Row {
  std::string ct, mode, accumulator, feed, filter, rule;
  int spv = 1, size = 0;
  double ms = NAN;
  bench::RelativeErrors vs_exact, vs_tri;
  double within_bound = NAN;  // share of pixels within the quantisation bound of the float twin
  int64_t saturated = 0, clamped = 0, carries = 0;
};

// The quantisation bound per pixel (docs/gl.md): per sample 1/2 code (texel rounding), + 1/2 (rounding of
// the filtered value) + 1/2 (8-bit weights of the texture filter) after interpolation.
double share_within_bound(const GlRenderer& g, const gl::RawRender& raw, const std::vector<double>& U,
                          const std::vector<double>& twin) {
  const double per_sample = g.settings().feed == "before-interpolation" ? 0.5 : 1.5;
  int64_t in = 0;
  for (size_t p = 0; p < U.size(); ++p) {
    const double w = raw.geometry.mm_per_index[p] / g.settings().slices_per_voxel;
    const double samples = raw.geometry.planes_inside[p] * g.settings().slices_per_voxel + 1;
    in += std::abs(U[p] - twin[p]) <= per_sample * samples * w / g.codes_per_mu() + 1e-5 * std::abs(twin[p]);
  }
  return static_cast<double>(in) / static_cast<double>(U.size());
}

void error_map_png(const fs::path& path, const std::vector<double>& a, const std::vector<double>& ref,
                   int n) {
  std::vector<double> d(a.size());
  double top = 0;
  for (size_t i = 0; i < a.size(); ++i) d[i] = std::abs(a[i] - ref[i]), top = std::max(top, d[i]);
  write_png_preview(path, d, n, n, std::make_pair(0.0, std::max(top, 1e-12)));
}

// Seed fig. 5.9: one quadrilateral whose grey level falls by one code from left to right, rendered with
// the distributed colours interpolated (before-interpolation with linear filtering) and split after
// interpolation; the recovered values as PNGs (stretched over [mean - 8, mean + 8] codes).
void artifact_pngs(const fs::path& out, const std::string& context, std::vector<std::string>& written) {
  Volume v;
  v.dims = {2, 1, 1};
  v.spacing_mm = Vec3(100, 100, 1);
  v.origin_mm = Vec3(-50, 0, 0);
  v.data = {128.0f / 255.0f, 127.0f / 255.0f};  // codes 0x80 and 0x7f: every bit of the low nibble flips
  Imager im;
  im.name = "quad";
  im.source_w_mm = Vec3(0, 0, -1e5);
  im.center_w_mm = Vec3(0, 0, 1.0);
  im.cols = 256, im.rows = 64;
  im.du_mm = 100.0 / 256, im.dv_mm = 50.0 / 64;
  const Pose pose;
  for (const char* feed : {"before-interpolation", "after-interpolation"}) {
    GlSettings s;
    s.context = context;
    s.accumulator = "0-4-4";
    s.feed = feed;
    s.filter = "linear";
    s.allow_interpolated_distribution = std::string(feed) == "before-interpolation";
    s.mu_max_per_mm = 1.0;
    const GlRenderer g(v, s);
    const gl::RawRender raw = g.render_raw(im, pose);
    std::vector<double> x(raw.rgb.size());
    for (size_t p = 0; p < x.size(); ++p) x[p] = static_cast<double>(g.scheme()->recover(raw.rgb[p]));
    const fs::path png = out / (std::string("bench_gl_fig5_9_") + feed + ".png");
    write_png_preview(png, x, im.cols, im.rows, std::make_pair(119.5, 135.5));
    written.push_back(png.string());
  }
}

void run_gl_bench(const GlBenchOptions& o) {
  bench::make_output_folder(o.out);
  const fs::path out = o.out;
  std::vector<Case> cases = load_cases(o);
  std::vector<Row> rows;
  std::vector<std::string> written;
  std::vector<std::string> peers;  // lines of the peer table
  bench::Csv peer_csv("ct,size,method,ms_per_drr,rel_rms_vs_trilinear");
  const std::vector<GlSettings> all = modes(o);
  for (Case& c : cases) {
    const ExactCaster exact(c.mu);
    const TrilinearIntegrator tri(c.mu);
    SceneData tg_data;
    std::unique_ptr<Renderer> tg;
    if (!c.transgraph.empty()) {
      Scene s = bench::method_scene("transgraph");
      s.render.transgraph = c.transgraph;
      s.render.precision = "float32";
      tg_data.mu = c.mu;  // the method reads the file; the pipeline hands it the volume too
      tg = make_renderer(s, tg_data);
    }
    std::map<int, std::vector<double>> ref_exact, ref_tri;
    for (int n : o.sizes) {
      const Imager im = resized(c.imager, n);
      Image img;
      const double t_exact =
          time_per_call(std::max(1, o.repeat / 2), [&] { exact.render_into(im, c.pose, {}, img); });
      ref_exact[n] = img.channel("U");
      const double t_tri =
          time_per_call(std::max(1, o.repeat / 2), [&] { tri.render_into(im, c.pose, {}, img); });
      ref_tri[n] = img.channel("U");
      double t_tg = NAN, e_tg = NAN;
      if (tg) {
        t_tg = time_per_call(o.repeat, [&] { tg->render_into(im, c.pose, {}, img); });
        e_tg = bench::relative_errors(img.channel("U"), ref_tri[n]).rms;
      }
      const double e_exact = bench::relative_errors(ref_exact[n], ref_tri[n]).rms;
      for (auto [name, t, e] : {std::tuple<const char*, double, double>{"exact", t_exact, e_exact},
                                {"trilinear", t_tri, 0.0},
                                {"transgraph-float32", t_tg, e_tg}}) {
        if (!std::isfinite(t)) continue;
        peer_csv.cell(c.name).cell(n).cell(name).number(1e3 * t).number(e).end_row();
        peers.push_back(c.name + "  " + std::to_string(n) + "^2  " + name + "  " +
                        bench::fmt("%.2f", 1e3 * t) + " ms  U rel RMS vs trilinear " + bench::fmt("%.2e", e));
      }
    }
    std::map<std::string, std::vector<double>> twins;  // float32 U by filter/rule/spv/size
    std::printf("\n%s: %lld x %lld x %lld voxels\n", c.name.c_str(), static_cast<long long>(c.mu.dims[0]),
                static_cast<long long>(c.mu.dims[1]), static_cast<long long>(c.mu.dims[2]));
    for (const GlSettings& s : all) {
      const GlRenderer g(c.mu, s);
      for (int n : o.sizes) {
        const Imager im = resized(c.imager, n);
        Row r;
        r.ct = c.name, r.mode = s.describe(), r.accumulator = s.accumulator,
        r.feed = s.eight_bit() ? s.feed : "-";
        r.filter = s.filter, r.rule = s.rule, r.spv = s.slices_per_voxel, r.size = n;
        Image img;
        RenderStats stats;
        r.ms = 1e3 * time_per_call(o.repeat, [&] { g.render_into(im, c.pose, {}, img, &stats); });
        const std::vector<double> U = img.channel("U");
        r.vs_exact = bench::relative_errors(U, ref_exact[n]);
        r.vs_tri = bench::relative_errors(U, ref_tri[n]);
        r.clamped = g.clamped_voxels();
        const std::string key =
            s.filter + s.rule + std::to_string(s.slices_per_voxel) + "/" + std::to_string(n);
        if (!s.eight_bit()) {
          twins[key] = U;
        } else {
          const gl::RawRender raw = g.render_raw(im, c.pose);
          r.carries = raw.carries;
          for (const auto& px : raw.rgb) r.saturated += px.r == 255;
          if (twins.count(key)) r.within_bound = share_within_bound(g, raw, U, twins[key]);
        }
        if (n == o.sizes.front()) {
          std::string file = "bench_gl_errmap_" + c.name + "_" + s.describe() + ".png";
          std::replace(file.begin(), file.end(), ' ', '_');
          error_map_png(out / file, U, ref_tri[n], n);
          written.push_back((out / file).string());
        }
        std::printf("  %-46s %4d^2 %8.2f ms  vs trilinear rms %.2e max %.2e  vs exact rms %.2e",
                    r.mode.c_str(), n, r.ms, r.vs_tri.rms, r.vs_tri.max, r.vs_exact.rms);
        if (s.eight_bit())
          std::printf("  in bound %.4f%%  saturated %lld", 100 * r.within_bound,
                      static_cast<long long>(r.saturated));
        std::printf("\n");
        rows.push_back(r);
      }
    }
    // Fig. 5.10: the DRR without (nearest) and with bilinear interpolation, 8-bit 0-4-4.
    if (c.tag != "golden") {
      for (const char* feed : {"before-interpolation", "after-interpolation"}) {
        GlSettings s;
        s.context = o.context;
        s.accumulator = "0-4-4";
        s.feed = feed;
        s.filter = std::string(feed) == "before-interpolation" ? "nearest" : "linear";
        const GlRenderer g(c.mu, s);
        const Imager im = resized(c.imager, 512);
        const Image img = g.render(im, c.pose, {});
        const fs::path png = out / ("bench_gl_fig5_10_" + c.name + "_" + feed + ".png");
        write_png_preview(png, img.channel("U"), im.cols, im.rows);
        written.push_back(png.string());
      }
    }
  }
  artifact_pngs(out, o.context, written);

  // CSV and plots.
  bench::Csv csv(
      "ct,mode,accumulator,feed,filter,rule,slices_per_voxel,size,ms_per_drr,rel_rms_vs_trilinear,rel_max_vs_"
      "trilinear,"
      "rel_rms_vs_exact,rel_max_vs_exact,share_within_quantisation_bound,saturated_pixels,clamped_voxels,"
      "carries");
  for (const Row& r : rows)
    csv.cell(r.ct)
        .cell(r.mode)
        .cell(r.accumulator)
        .cell(r.feed)
        .cell(r.filter)
        .cell(r.rule)
        .cell(r.spv)
        .cell(r.size)
        .number(r.ms)
        .number(r.vs_tri.rms)
        .number(r.vs_tri.max)
        .number(r.vs_exact.rms)
        .number(r.vs_exact.max)
        .number(r.within_bound)
        .cell(r.saturated)
        .cell(r.clamped)
        .cell(r.carries)
        .end_row();
  csv.write(out / "bench_gl.csv");
  peer_csv.write(out / "bench_gl_peers.csv");
  written.push_back((out / "bench_gl.csv").string());
  written.push_back((out / "bench_gl_peers.csv").string());
  for (const Case& c : cases)
    for (int n : o.sizes) {
      std::map<std::string, Series> series;
      for (const Row& r : rows) {
        if (r.ct != c.name || r.size != n) continue;
        const std::string family =
            r.accumulator + (r.accumulator == "float32" ? " " + r.filter + " " + r.rule : " " + r.feed);
        Series& s = series[family];
        s.label = family;
        s.lines = true;
        s.x.push_back(r.ms);
        s.y.push_back(r.vs_tri.rms);
        s.point_labels.push_back("x" + std::to_string(r.spv));
      }
      std::vector<Series> list;
      for (auto& [k, s] : series) list.push_back(s);
      const fs::path png = out / ("bench_gl_" + c.name + "_" + std::to_string(n) + "_error_vs_time.png");
      write_plot_png(
          png, "gl: U error vs time per DRR, " + c.name + " " + std::to_string(n) + "^2 (" + o.context + ")",
          "time per DRR (ms)", "U relative RMS vs trilinear", list, true, true);
      written.push_back(png.string());
    }
  std::printf("\npeers in the same run:\n");
  for (const auto& p : peers) std::printf("  %s\n", p.c_str());
  std::printf(
      "\nwrote %zu files in %s (bench_gl.csv, bench_gl_peers.csv, plots, error maps, fig. 5.9/5.10)\n",
      written.size(), o.out.c_str());
}

// Derivative images by central differences (seed 4.4.1) against the analytic trilinear ones, by step.
struct DerivOptions {
  std::string data, out = "out/bench", context = "osmesa", golden = "golden/scenes";
  int size = 256;
};

void run_gl_derivative_bench(const DerivOptions& o) {
  bench::make_output_folder(o.out);
  GlBenchOptions go;
  go.data = o.data;
  go.cases = {"pelvis", "chest", "golden"};
  go.golden = o.golden;
  std::vector<Case> cases = load_cases(go);
  bench::Csv csv(
      "ct,reference,accumulator,slices_per_voxel,translation_step_mm,rotation_step_deg,worst_rel_rms,tx,ty,"
      "tz,rx,"
      "ry,rz");
  std::vector<Series> plot;
  for (Case& c : cases) {
    if (c.pose.parameterization != PoseParameterization::Euler) continue;
    const Imager im = resized(c.imager, o.size);
    RenderRequest req;
    req.derivatives = true;
    // References: the analytic derivatives of the trilinear field, and for the golden phantom cases also
    // those of the closed-form phantom the voxels sample.
    std::vector<std::pair<std::string, Image>> refs;
    refs.emplace_back("trilinear", TrilinearIntegrator(c.mu).render(im, c.pose, req));
    if (c.phantom) {
      refs.emplace_back("analytic", AnalyticRenderer(*c.phantom).render(im, c.pose, req));
      // The floor: the voxels' own exact derivatives against the closed form (edges of the ellipsoids,
      // where the analytic derivative is singular, dominate).
      csv.cell(c.name).cell("analytic").cell("trilinear").cell(0).number(NAN).number(NAN);
      double worst = 0;
      std::vector<double> per;
      for (const auto& p : c.pose.parameter_names()) {
        per.push_back(
            bench::relative_errors(refs[0].second.channel("dU/d" + p), refs[1].second.channel("dU/d" + p))
                .rms);
        worst = std::max(worst, per.back());
      }
      csv.number(worst);
      for (double e : per) csv.number(e);
      csv.end_row();
      std::printf("%-40s trilinear (the voxels' exact derivatives) vs analytic: worst relative RMS %.3e\n",
                  c.name.c_str(), worst);
    }
    for (const char* acc : {"float32", "0-4-4"})
      for (int spv : {1, 2}) {
        std::vector<Series> series(refs.size());
        for (size_t k = 0; k < refs.size(); ++k) {
          series[k].label = c.tag + " " + acc + " x" + std::to_string(spv) + " vs " + refs[k].first;
          series[k].lines = true;
        }
        for (double h : {0.03125, 0.0625, 0.125, 0.25, 0.5, 1.0, 2.0, 4.0}) {
          GlSettings g;
          g.context = o.context;
          g.accumulator = acc;
          g.slices_per_voxel = spv;
          g.step_translation_mm = h;
          g.step_rotation_deg = h / 2;
          const GlRenderer r(c.mu, g);
          const Image img = r.render(im, c.pose, req);
          for (size_t k = 0; k < refs.size(); ++k) {
            csv.cell(c.name).cell(refs[k].first).cell(acc).cell(spv).number(h).number(h / 2);
            double worst = 0;
            std::vector<double> per;
            for (const auto& p : c.pose.parameter_names()) {
              const bench::RelativeErrors e =
                  bench::relative_errors(img.channel("dU/d" + p), refs[k].second.channel("dU/d" + p));
              per.push_back(e.rms);
              worst = std::max(worst, e.rms);
            }
            csv.number(worst);
            for (double e : per) csv.number(e);
            csv.end_row();
            series[k].x.push_back(h);
            series[k].y.push_back(worst);
            series[k].point_labels.push_back("");
            std::printf("%-40s %-8s x%d  step %.3g mm / %.3g deg: worst dU relative RMS vs %s %.3e\n",
                        c.name.c_str(), acc, spv, h, h / 2, refs[k].first.c_str(), worst);
          }
        }
        for (auto& sr : series) plot.push_back(sr);
      }
  }
  csv.write(fs::path(o.out) / "bench_gl_derivatives.csv");
  write_plot_png(fs::path(o.out) / "bench_gl_derivatives_vs_step.png",
                 "gl: central-difference derivative images vs analytic ones",
                 "translation step (mm; rotation step = half, deg)",
                 "worst relative RMS over the 6 parameters", plot, true, true);
  std::printf("wrote %s/bench_gl_derivatives.csv and bench_gl_derivatives_vs_step.png\n", o.out.c_str());
}

}  // namespace

void add_bench_gl_command(CLI::App* bench, Common& common) {
  auto opt = std::make_shared<GlBenchOptions>();
  auto* cmd = bench->add_subcommand(
      "gl", "OpenGL slicing renderer: error vs time for every accumulator, feed, rule and slices per voxel");
  cmd->add_option("--data", opt->data,
                  "folder with the shared CTs (default $DRRLAB_DATA_DIR, else ../shared/data)");
  cmd->add_option("--golden", opt->golden, "folder of the golden scenes")->capture_default_str();
  cmd->add_option("--cases", opt->cases, "pelvis, chest, golden")->delimiter(',')->capture_default_str();
  cmd->add_option("--sizes", opt->sizes, "detector sizes N (N x N)")->delimiter(',')->capture_default_str();
  cmd->add_option("--repeat", opt->repeat, "timed renders per setting (median)")
      ->check(CLI::Range(1, 100))
      ->capture_default_str();
  cmd->add_option("--context", opt->context, "osmesa, egl or auto")->capture_default_str();
  cmd->add_option("--transgraph", opt->transgraphs,
                  "TAG=FILE: time the Transgraph float32 lookup of FILE for case TAG");
  cmd->add_flag("--quick", opt->quick, "float32 and 0-4-4 at 1 slice per voxel only");
  cmd->add_option("--out", opt->out, "output folder")->capture_default_str();
  cmd->add_option("--threads", common.threads, "worker threads (default: all cores)")
      ->check(CLI::Range(0, 4096));
  cmd->add_flag("--quiet,-q", common.quiet, "no progress bar");
  cmd->footer(
      "Writes OUT/bench_gl.csv, OUT/bench_gl_peers.csv, OUT/bench_gl_*_error_vs_time.png, error maps and the "
      "fig. 5.9 / 5.10 artifacts.");
  cmd->callback([opt, &common] {
    const auto guard = apply_common(common);
    run_gl_bench(*opt);
  });
  auto dopt = std::make_shared<DerivOptions>();
  auto* d = bench->add_subcommand("gl-derivatives",
                                  "OpenGL derivative images by central differences: error vs step");
  d->add_option("--data", dopt->data, "folder with the shared CTs");
  d->add_option("--golden", dopt->golden, "folder of the golden scenes")->capture_default_str();
  d->add_option("--size", dopt->size, "detector N")->capture_default_str();
  d->add_option("--context", dopt->context, "osmesa, egl or auto")->capture_default_str();
  d->add_option("--out", dopt->out, "output folder")->capture_default_str();
  d->callback([dopt, &common] {
    const auto guard = apply_common(common);
    run_gl_derivative_bench(*dopt);
  });
}

}  // namespace drrlab::cli
