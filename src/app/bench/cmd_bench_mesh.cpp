// drrlab bench mesh: the exact mesh chords (reference/mesh/) against run time.
//   1. A smooth ellipsoid (semi-axes 40, 30, 25 mm, mu 0.02 / mm; its closed form, the analytic renderer,
//      is the truth) tessellated with 1e2 .. 1e6 triangles, rendered as meshes alone (256^2 AP view of
//      160 mm): build time (tessellation, validation, Embree BVH), render time, ns per ray, U's relative
//      RMS and max error against the closed form, the convergence order between sizes, and the render
//      time with the six derivative channels. The peer in the same run: the same ellipsoid voxelised
//      (64^3 .. 256^3, exact integration per voxel row, 4x supersampling) and rendered by the exact
//      caster, the way a mesh would be voxelised without this module.
//   2. The seed's acetabular cup (100k triangles) at the right hip of the shared pelvis CT, 256^2 AP view,
//      exact caster: render time of the CT alone and with the cup (in-process, best of repeats) and
//      whole-process `drrlab drr` of the two scenes (the same executable, default output), with ratios.
// CSV (bench_mesh.csv, bench_mesh_pelvis_cup.csv), a table, and a PNG plot of error against time.
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <memory>

#include "app/bench/bench_util.h"
#include "app/bench/plot.h"
#include "app/commands.h"
#include "core/error.h"
#include "pipeline/pipeline.h"
#include "reference/analytic.h"
#include "reference/exact_caster.h"
#include "reference/mesh/composite.h"

namespace drrlab::cli {

namespace {

struct MeshBenchOptions {
  std::string out = "out/bench";
  std::string data;
  int repeats = 5;
  int process_repeats = 3;
  bool no_ct = false;
};

constexpr double kSemiX = 40, kSemiY = 30, kSemiZ = 25, kMu = 0.02;

// The cup and its placement of tests/mesh_composite_test.cpp (the femoral head's centre in the pelvis
// CT, the opening 45 degrees lateral and down), at 100k triangles.
nlohmann::json pelvis_scene(const std::filesystem::path& ct, bool with_cup,
                            const std::filesystem::path& out_exr) {
  const Imager im = bench::ap_imager(Vec3(-3.54, -161.32, 180.0), 256);
  nlohmann::json volume = {{"file", ct.string()}};
  if (with_cup) {
    const double c = std::sqrt(0.5);
    volume["meshes"] = {{{"shape",
                          {{"type", "cup"},
                           {"outer_radius_mm", 27},
                           {"thickness_mm", 4},
                           {"rim_height_mm", 2},
                           {"n_azimuth", 256},
                           {"n_polar", 96}}},
                         {"mu_per_mm", 0.12},
                         {"T_ct_mesh", {-c, 0, c, 88.0, 0, 1, 0, -134.3, -c, 0, -c, 112.3, 0, 0, 0, 1}}}};
  }
  auto v3 = [](const Vec3& v) { return nlohmann::json::array({v.x(), v.y(), v.z()}); };
  return {{"scene", "drrlab-1"},
          {"volume", volume},
          {"attenuation", {{"model", "hu"}, {"mu_water", bench::kMuWaterPerMm}}},
          {"imagers",
           {{{"name", "ap"},
             {"source", v3(im.source_w_mm)},
             {"detector",
              {{"center", v3(im.center_w_mm)},
               {"u", v3(im.u_w)},
               {"v", v3(im.v_w)},
               {"pixels", {im.cols, im.rows}},
               {"spacing", {im.du_mm, im.dv_mm}}}}}}},
          {"poses", {{{"parameterization", "euler"}, {"values", {0, 0, 0, 0, 0, 0}}}}},
          {"render", {{"method", "exact"}}},
          {"output", {{"path", out_exr.string()}}}};
}

template <class F>
double best_of(int repeats, F&& f) {
  std::vector<double> t;
  for (int r = 0; r < repeats; ++r) t.push_back(bench::time_call(f));
  return bench::minimum(t);
}

void run_ellipsoid_sweep(const MeshBenchOptions& o, const std::filesystem::path& out,
                         std::vector<Series>& series) {
  const EllipsoidPhantom smooth({{Vec3::Zero(), Vec3(kSemiX, kSemiY, kSemiZ), Vec3::Zero(), kMu}},
                                "ellipsoid");
  Imager im = bench::ap_imager(Vec3::Zero(), 256);
  im.du_mm = im.dv_mm = 160.0 / 256;
  const Pose pose;
  RenderRequest req;
  req.want_U = true;
  const AnalyticRenderer analytic(smooth);
  Image truth;
  const double t_analytic = best_of(o.repeats, [&] { analytic.render_into(im, pose, req, truth); });
  const std::vector<double>& U0 = truth.channel("U");
  int64_t hit_rays = 0;
  for (double u : U0) hit_rays += u > 0;
  auto errors = [&](const std::vector<double>& U) {
    double e2 = 0, r2 = 0, emax = 0;
    for (size_t n = 0; n < U.size(); ++n) {
      e2 += (U[n] - U0[n]) * (U[n] - U0[n]), r2 += U0[n] * U0[n];
      emax = std::max(emax, std::abs(U[n] - U0[n]));
    }
    return std::pair{std::sqrt(e2 / r2), emax / kMu};  // relative RMS of U; max chord error in mm
  };
  std::printf(
      "\nSmooth ellipsoid (%.0f x %.0f x %.0f mm), %dx%d AP view, %lld rays hit it; closed form %.2f ms\n",
      kSemiX, kSemiY, kSemiZ, im.cols, im.rows, static_cast<long long>(hit_rays), 1e3 * t_analytic);
  std::printf("%-10s %10s %10s %10s %10s %12s %12s %7s %12s\n", "renderer", "size", "setup ms", "render ms",
              "ns/hit ray", "U rel rms", "max err mm", "order", "ms with dU");
  bench::Csv csv(
      "renderer,size,triangles_or_voxels,setup_ms,render_ms,ns_per_hit_ray,u_rel_rms,max_chord_err_mm,order,"
      "render_with_derivatives_ms,analytic_ms");
  Series mesh{"mesh chords", {}, {}, {}, true}, vox{"voxelised, exact", {}, {}, {}, true};
  double prev_err = 0, prev_h = 0;
  for (int n : {5, 8, 16, 25, 50, 80, 158, 250, 500}) {
    std::unique_ptr<MeshCompositor> r;
    int64_t triangles = 0;
    const double setup = bench::time_call([&] {
      TriangleMesh m = make_ellipsoid(kSemiX, kSemiY, kSemiZ, 2 * n, n);
      triangles = static_cast<int64_t>(m.triangles.size());
      std::vector<SceneMesh> list;
      list.push_back(make_scene_mesh(std::move(m), kMu, "ellipsoid"));
      r = std::make_unique<MeshCompositor>("analytic", nullptr, std::move(list), nullptr);
    });
    Image img;
    const double t = best_of(o.repeats, [&] { r->render_into(im, pose, req, img); });
    RenderRequest dreq = req;
    dreq.derivatives = true;
    Image dimg;
    const double td = best_of(std::max(1, o.repeats / 2), [&] { r->render_into(im, pose, dreq, dimg); });
    const auto [rel, emax] = errors(img.channel("U"));
    const double h = 1.0 / n;
    const double order = prev_err > 0 ? std::log(prev_err / rel) / std::log(prev_h / h) : NAN;
    prev_err = rel, prev_h = h;
    std::printf("%-10s %10lld %10.1f %10.2f %10.0f %12.3e %12.3e %7s %12.2f\n", "mesh",
                static_cast<long long>(triangles), 1e3 * setup, 1e3 * t,
                1e9 * t / static_cast<double>(hit_rays), rel, emax, bench::fmt_or_dash("%.2f", order).c_str(),
                1e3 * td);
    csv.cell("mesh").cell(triangles).cell(triangles).number(1e3 * setup).number(1e3 * t);
    csv.number(1e9 * t / static_cast<double>(hit_rays))
        .number(rel)
        .number(emax)
        .number(order)
        .number(1e3 * td);
    csv.number(1e3 * t_analytic).end_row();
    mesh.x.push_back(1e3 * t), mesh.y.push_back(rel);
    const double decade = std::round(std::log10(static_cast<double>(triangles)));
    const bool at_decade = std::abs(std::log10(static_cast<double>(triangles)) - decade) < 0.1;
    mesh.point_labels.push_back(at_decade ? "1e" + std::to_string(static_cast<int>(decade)) + " tri" : "");
  }
  prev_err = 0;
  for (int m : {64, 96, 128, 192, 256}) {
    Volume v;
    const Vec3 lo(-kSemiX - 2, -kSemiY - 2, -kSemiZ - 2);
    const double setup = bench::time_call([&] { v = voxelize(smooth, {m, m, m}, lo, -lo, 4); });
    const ExactCaster caster(v);
    Image img;
    const double t = best_of(o.repeats, [&] { caster.render_into(im, pose, req, img); });
    const auto [rel, emax] = errors(img.channel("U"));
    const double h = 1.0 / m;
    const double order = prev_err > 0 ? std::log(prev_err / rel) / std::log(prev_h / h) : NAN;
    prev_err = rel, prev_h = h;
    std::printf("%-10s %10s %10.1f %10.2f %10.0f %12.3e %12.3e %7s %12s\n", "voxels",
                (std::to_string(m) + "^3").c_str(), 1e3 * setup, 1e3 * t,
                1e9 * t / static_cast<double>(hit_rays), rel, emax, bench::fmt_or_dash("%.2f", order).c_str(),
                "-");
    csv.cell("voxelised")
        .cell(std::to_string(m) + "^3")
        .cell(int64_t{m} * m * m)
        .number(1e3 * setup)
        .number(1e3 * t);
    csv.number(1e9 * t / static_cast<double>(hit_rays)).number(rel).number(emax).number(order).cell("");
    csv.number(1e3 * t_analytic).end_row();
    vox.x.push_back(1e3 * t), vox.y.push_back(rel);
    vox.point_labels.push_back(std::to_string(m) + "^3");
  }
  csv.write(out / "bench_mesh.csv");
  series = {mesh, vox};
  write_plot_png(out / "bench_mesh_error_vs_time.png",
                 "Ellipsoid 40x30x25 mm, 256^2 view: U error against the closed form vs render time",
                 "render time (ms, this machine)", "relative RMS error of U", series, true, true);
}

void run_pelvis_cup(const MeshBenchOptions& o, const std::filesystem::path& out) {
  const std::filesystem::path ct =
      std::filesystem::absolute(bench::data_folder(o.data) / "abdomen_pelvis_ct_3mm.nii.gz");
  bench::require_shared_ct(ct);
  const std::filesystem::path scratch = out / "bench_mesh_scratch";
  bench::make_output_folder(scratch);
  const nlohmann::json j_ct = pelvis_scene(ct, false, scratch / "pelvis.exr");
  const nlohmann::json j_cup = pelvis_scene(ct, true, scratch / "pelvis_cup.exr");
  const Scene s_ct = parse_scene(j_ct, scratch / "pelvis.json"),
              s_cup = parse_scene(j_cup, scratch / "pelvis_cup.json");
  const SceneData data = load_scene_data(s_ct);
  std::unique_ptr<Renderer> ct_alone = make_renderer(s_ct, data), with_cup;
  const double setup = bench::time_call([&] { with_cup = make_renderer(s_cup, data); });
  const auto* comp = dynamic_cast<const MeshCompositor*>(with_cup.get());
  DRRLAB_CHECK(comp, "the cup scene has no compositor");
  const size_t triangles = comp->meshes()[0].chords->mesh().triangles.size();
  RenderRequest req;
  Image a, b;
  const double t_ct =
      best_of(o.repeats, [&] { ct_alone->render_into(s_ct.imagers[0], s_ct.poses[0], req, a); });
  const double t_cup =
      best_of(o.repeats, [&] { with_cup->render_into(s_cup.imagers[0], s_cup.poses[0], req, b); });
  int64_t covered = 0;
  for (size_t n = 0; n < a.channel("U").size(); ++n) covered += b.channel("U")[n] != a.channel("U")[n];
  // Whole process: the same executable on the two scene files.
  std::vector<double> p_ct, p_cup;
  const std::string exe = std::filesystem::read_symlink("/proc/self/exe").string();
  for (const auto& [j, file] :
       {std::pair{j_ct, scratch / "pelvis.json"}, std::pair{j_cup, scratch / "pelvis_cup.json"}}) {
    std::ofstream(file) << j.dump(2);
  }
  for (int r = 0; r < o.process_repeats; ++r)
    for (const auto& [file, times] :
         {std::pair{scratch / "pelvis.json", &p_ct}, std::pair{scratch / "pelvis_cup.json", &p_cup}}) {
      const std::string cmd = "'" + exe + "' drr '" + file.string() + "' --quiet > /dev/null";
      const double t = bench::time_call([&] {
        if (std::system(cmd.c_str()) != 0) fail(file.string(), "drrlab drr failed in the benchmark");
      });
      times->push_back(t);
    }
  const double w_ct = bench::minimum(p_ct), w_cup = bench::minimum(p_cup);
  std::printf(
      "\nPelvis CT (%s) + cup of %zu triangles, 256x256 AP view, exact caster; %lld pixels see the cup\n",
      ct.filename().string().c_str(), triangles, static_cast<long long>(covered));
  std::printf("%-28s %12s %12s %8s\n", "", "CT alone", "CT + cup", "ratio");
  std::printf("%-28s %12.2f %12.2f %8.3f\n", "render in-process (ms)", 1e3 * t_ct, 1e3 * t_cup, t_cup / t_ct);
  std::printf("%-28s %12.1f %12.1f %8.3f\n", "drrlab drr whole (ms)", 1e3 * w_ct, 1e3 * w_cup, w_cup / w_ct);
  std::printf("%-28s %12s %12.1f\n", "cup setup (ms)", "-", 1e3 * setup);
  bench::Csv csv(
      "ct,cup_triangles,pixels,pixels_with_cup,ct_render_ms,ct_cup_render_ms,render_ratio,ct_process_ms,ct_"
      "cup_"
      "process_ms,process_ratio,cup_setup_ms");
  csv.cell(bench::ct_name(ct)).cell(static_cast<int64_t>(triangles)).cell(256 * 256).cell(covered);
  csv.number(1e3 * t_ct).number(1e3 * t_cup).number(t_cup / t_ct).number(1e3 * w_ct).number(1e3 * w_cup);
  csv.number(w_cup / w_ct).number(1e3 * setup).end_row();
  csv.write(out / "bench_mesh_pelvis_cup.csv");
}

}  // namespace

void add_bench_mesh_command(CLI::App* bench, Common& common) {
  auto opt = std::make_shared<MeshBenchOptions>();
  auto* cmd = bench->add_subcommand(
      "mesh",
      "mesh chords: error and time against triangle count (1e2..1e6), a cup composited with the pelvis CT");
  cmd->add_option("--out", opt->out, "output folder")->capture_default_str();
  cmd->add_option("--data", opt->data,
                  "folder of the shared CTs (default: $DRRLAB_DATA_DIR, else ../shared/data)");
  cmd->add_option("--repeats", opt->repeats, "timed repeats per row (the best is reported)")
      ->check(CLI::Range(1, 1000))
      ->capture_default_str();
  cmd->add_option("--process-repeats", opt->process_repeats, "whole-process runs per scene")
      ->check(CLI::Range(1, 100))
      ->capture_default_str();
  cmd->add_flag("--no-ct", opt->no_ct, "skip the pelvis + cup part");
  cmd->add_option("--threads", common.threads, "worker threads (default: all cores)")
      ->check(CLI::Range(0, 4096));
  cmd->add_flag("--quiet,-q", common.quiet, "no progress bar");
  cmd->footer(
      "Writes OUT/bench_mesh.csv, OUT/bench_mesh_pelvis_cup.csv and OUT/bench_mesh_error_vs_time.png.");
  cmd->callback([opt, &common] {
    const auto guard = apply_common(common);
    const std::filesystem::path out(opt->out);
    bench::make_output_folder(out);
    std::vector<Series> series;
    run_ellipsoid_sweep(*opt, out, series);
    if (!opt->no_ct) run_pelvis_cup(*opt, out);
    std::printf("wrote %s, bench_mesh_error_vs_time.png%s\n", (out / "bench_mesh.csv").string().c_str(),
                opt->no_ct ? "" : ", bench_mesh_pelvis_cup.csv");
  });
}

}  // namespace drrlab::cli
