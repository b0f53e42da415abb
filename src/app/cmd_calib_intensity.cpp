// drrlab calib intensity | intensity-sweep, calib render-target slabs: the intensity calibration of seed
// sec. 6.1.3 (eq. 6.16-6.35; calib/intensity.h, docs/calibration-intensity.md).
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <optional>

#include "app/bench/plot.h"
#include "app/calib_commands.h"
#include "calib/intensity.h"
#include "core/atomic_file.h"
#include "core/error.h"
#include "core/image.h"
#include "core/scene.h"
#include "core/strict_json.h"
#include "drrlab/version.h"
#include "registration/imaging_chain.h"

namespace drrlab::cli {

using nlohmann::json;
namespace fs = std::filesystem;

namespace {

std::string num(double x) { return json(x).dump(); }

// One channel of one part of an EXR: `part` by name, or the file's only part when empty.
struct ChannelImage {
  int width = 0, height = 0;
  std::string part;
  std::vector<double> values;
};
ChannelImage read_channel(const fs::path& path, const std::string& part, const std::string& channel,
                          const std::string& what) {
  std::vector<ExrPart> parts;
  try {
    parts = read_exr(path);
  } catch (const Error& e) {
    fail(what, e.what());
  }
  const ExrPart* found = nullptr;
  if (part.empty()) {
    if (parts.size() != 1)
      fail(what, path.string() + ": has " + std::to_string(parts.size()) + " parts: name one (\"part\")");
    found = &parts[0];
  } else {
    for (const auto& p : parts)
      if (p.name == part) found = &p;
    if (!found) fail(what, path.string() + ": has no part \"" + part + "\"");
  }
  const std::vector<double>* v = found->image.find(channel);
  if (!v) fail(what, path.string() + ": part \"" + found->name + "\" has no channel \"" + channel + "\"");
  return {found->image.width, found->image.height, found->name, *v};
}

// INPUT.json (docs/calibration-intensity.md), strictly.
struct IntensityInput {
  calib::IntensityProblem problem;
  std::vector<std::string> paths;  // per image, as resolved
  std::string part;
};
IntensityInput read_input(const std::string& file) {
  const json j = strict_json::read_json_file(file);
  strict_json::Fields f(j, "", file);
  IntensityInput in;
  calib::IntensityProblem& pb = in.problem;
  pb.what = file;
  pb.mu_per_mm = strict_json::number(f.required("mu_per_mm"), file, "mu_per_mm");
  if (!(pb.mu_per_mm > 0)) f.error_at("mu_per_mm", "must be > 0 (1/mm), got " + num(pb.mu_per_mm));
  std::string channel = "I";
  if (const json* c = f.optional("channel")) channel = strict_json::string(*c, file, "channel");
  if (const json* p = f.optional("part")) in.part = strict_json::string(*p, file, "part");
  std::vector<std::pair<std::string, double>> list;  // (JSON path, thickness)
  std::vector<std::string> values;
  values.push_back(strict_json::string(f.required("flat_field"), file, "flat_field"));
  list.emplace_back("flat_field", 0.0);
  const json& slabs = f.required("slabs");
  if (!slabs.is_array()) f.error_at("slabs", "must be an array of {\"path\", \"thickness_mm\"}");
  for (size_t n = 0; n < slabs.size(); ++n) {
    const std::string path = "slabs[" + std::to_string(n) + "]";
    strict_json::Fields g(slabs[n], path, file);
    values.push_back(strict_json::string(g.required("path"), file, path + ".path"));
    const double t = strict_json::number(g.required("thickness_mm"), file, path + ".thickness_mm");
    if (!(t > 0))
      g.error_at("thickness_mm", "must be > 0 (mm; the flat field is thickness 0), got " + num(t));
    if (!(t > list.back().second))
      g.error_at("thickness_mm", num(t) + " does not increase (the previous is " + num(list.back().second) +
                                     " mm): list the slabs thinnest first, no thickness twice");
    g.finish();
    list.emplace_back(path, t);
  }
  if (list.size() < 4)
    f.error_at("slabs",
               "needs at least 3 slabs besides the flat field (3 unknowns c, k0, beta and one more to "
               "check the fit), got " +
                   std::to_string(list.size() - 1));
  if (const json* g = f.optional("slab_geometry")) {
    strict_json::Fields h(*g, "slab_geometry", file);
    calib::SlabGeometry geo;
    geo.source_to_detector_mm =
        strict_json::number(h.required("source_to_detector_mm"), file, "slab_geometry.source_to_detector_mm");
    if (!(geo.source_to_detector_mm > 0)) h.error_at("source_to_detector_mm", "must be > 0 (mm)");
    const auto pp =
        strict_json::numbers(h.required("principal_point_px"), file, "slab_geometry.principal_point_px", 2);
    const auto sp = strict_json::numbers(h.required("spacing_mm"), file, "slab_geometry.spacing_mm", 2);
    if (!(sp[0] > 0 && sp[1] > 0)) h.error_at("spacing_mm", "must be > 0 (mm)");
    geo.principal_point_px = Eigen::Vector2d(pp[0], pp[1]);
    geo.spacing_mm = Eigen::Vector2d(sp[0], sp[1]);
    h.finish();
    pb.geometry = geo;
  }
  f.finish();
  for (size_t i = 0; i < list.size(); ++i) {
    const fs::path p = resolve_scene_path(file, values[i]);
    const std::string what = file + ": " + list[i].first;
    ChannelImage im = read_channel(p, in.part, channel, what);
    if (i == 0) {
      pb.cols = im.width;
      pb.rows = im.height;
    } else if (im.width != pb.cols || im.height != pb.rows) {
      fail(what, p.string() + " is " + std::to_string(im.width) + " x " + std::to_string(im.height) +
                     ", the flat field " + std::to_string(pb.cols) + " x " + std::to_string(pb.rows));
    }
    if (in.part.empty()) in.part = im.part;
    pb.images.push_back({what + " (" + p.string() + ")", list[i].second, std::move(im.values)});
    in.paths.push_back(p.string());
  }
  return in;
}

// --out P: a folder (existing, or ending in '/') gets intensity.json and intensity.exr; otherwise P.json and
// P.exr (P may end in .json).
std::pair<fs::path, fs::path> output_pair(const std::string& out) {
  fs::path p(out);
  std::error_code ec;
  if (!out.empty() && (out.back() == '/' || fs::is_directory(p, ec))) {
    fs::create_directories(p, ec);
    return {p / "intensity.json", p / "intensity.exr"};
  }
  if (p.extension() == ".json") p.replace_extension();
  fs::path json_path = p, exr_path = p;
  json_path += ".json";
  exr_path += ".exr";
  return {json_path, exr_path};
}

json error_json(const calib::GainMapsError& e) {
  return {{"k0_rel", e.k0_rel},
          {"Ib_rel_rms", e.Ib_rel_rms},
          {"Ib_rel_max", e.Ib_rel_max},
          {"btot_rel_rms", e.btot_rel_rms},
          {"btot_rel_max", e.btot_rel_max},
          {"pixels", e.pixels}};
}

json calibration_summary(const calib::IntensityCalibration& cal, const calib::IntensityProblem& pb,
                         const std::vector<std::string>& paths) {
  json images = json::array();
  for (size_t i = 0; i < pb.images.size(); ++i)
    images.push_back({{"path", i < paths.size() ? paths[i] : pb.images[i].name},
                      {"thickness_mm", pb.images[i].thickness_mm},
                      {"residual_rms", cal.image_rms[i]}});
  return {{"drrlab", kVersion},
          {"input", pb.what},
          {"mu_per_mm", pb.mu_per_mm},
          {"images", images},
          {"line_fit",
           {{"equations", "6.27-6.32"},
            {"c", cal.line.c},
            {"k0", cal.line.k0},
            {"beta", cal.line.beta},
            {"t", cal.line.t},
            {"rms", cal.line.rms},
            {"explained_fraction", cal.line.explained_fraction},
            {"evaluations", cal.line.evaluations},
            {"termination", cal.line.termination}}},
          {"joint_fit",
           {{"k0", cal.maps.k0},
            {"obliquity", pb.geometry.has_value()},
            {"evaluations", cal.evaluations},
            {"termination", cal.termination}}},
          {"residual_rms", cal.rms},
          {"residual_max", cal.max_abs},
          {"residual_rms_relative", cal.rms / cal.flat_mean},
          {"flat_field_mean", cal.flat_mean},
          {"pixels_used", cal.pixels_used},
          {"pixels_rejected", cal.rejected_dead + cal.rejected_no_gain},
          {"rejected", {{"dead", cal.rejected_dead}, {"no_gain", cal.rejected_no_gain}}},
          {"seconds", cal.seconds}};
}

// The scene render-target slabs and intensity-sweep use when none is given: one 512 x 512 imager of
// 0.8 mm pixels, 1.5 m from its source, with a non-trivial gain.
Scene builtin_scene() {
  json j = default_scene_json();
  j["imagers"][0]["detector"]["pixels"] = {512, 512};
  j["imagers"][0]["detector"]["spacing"] = {0.8, 0.8};
  j["simulation"] = {{"method", "analytic"},
                     {"photons_per_pixel", 1e4},
                     {"k0", 0.95},
                     {"vignetting_fraction", 0.25},
                     {"dark_offset_fraction", 0.03}};
  return parse_scene(j, "built-in scene");
}

struct TargetArgs {
  std::string scene, imager, out_dir;
  std::vector<double> thicknesses_mm{0, 10, 20, 40, 80, 120};
  double mu_per_mm = 0.02;
  double test_thickness_mm = 30;
  double photons_per_pixel = 0;  // 0: the scene's
  bool poisson_noise = false;
  uint64_t seed = 1;
};

struct Target {
  Scene scene;
  Imager imager;
  registration::SimulationSettings settings;
};
Target load_target(const TargetArgs& a) {
  Target t{a.scene.empty() ? builtin_scene() : read_scene_file(a.scene), Imager{}, {}};
  if (t.scene.imagers.empty()) fail(t.scene.file.string(), "imagers: the scene has no imager");
  if (a.imager.empty()) {
    t.imager = t.scene.imagers.front();
  } else {
    bool found = false;
    for (const auto& im : t.scene.imagers)
      if (im.name == a.imager) t.imager = im, found = true;
    if (!found)
      fail("--imager", "the scene " + t.scene.file.string() + " has no imager \"" + a.imager + "\"");
  }
  t.settings = registration::parse_simulation_settings(t.scene);
  if (a.photons_per_pixel > 0) t.settings.photons_per_pixel = a.photons_per_pixel;
  if (a.poisson_noise) t.settings.poisson_noise = true;
  const auto& d = a.thicknesses_mm;
  if (d.size() < 4) fail("--thickness-mm", "needs the flat field (0) and at least 3 slabs");
  if (d[0] != 0.0) fail("--thickness-mm", "the first thickness must be 0 (the flat field), got " + num(d[0]));
  for (size_t i = 1; i < d.size(); ++i)
    if (!(d[i] > d[i - 1]) || !std::isfinite(d[i]))
      fail("--thickness-mm", num(d[i]) + " does not increase (the previous is " + num(d[i - 1]) + ")");
  if (!(a.mu_per_mm > 0 && std::isfinite(a.mu_per_mm))) fail("--mu-per-mm", "must be finite and > 0");
  if (!(a.test_thickness_mm >= 0 && std::isfinite(a.test_thickness_mm)))
    fail("--test-thickness-mm", "must be finite and >= 0");
  calib::slab_geometry_of(t.imager, "imager \"" + t.imager.name + "\"");  // a slab can be placed
  return t;
}

json geometry_json(const calib::SlabGeometry& g) {
  return {{"source_to_detector_mm", g.source_to_detector_mm},
          {"principal_point_px", {g.principal_point_px.x(), g.principal_point_px.y()}},
          {"spacing_mm", {g.spacing_mm.x(), g.spacing_mm.y()}}};
}

std::string thickness_name(double d) {
  char buf[64];
  std::snprintf(buf, sizeof buf, "slab_%gmm.exr", d);
  return buf;
}

ExrPart one_part(const Imager& imager, const std::string& channel, std::vector<double> values,
                 std::map<std::string, std::string> attributes) {
  ExrPart part;
  part.name = imager.name;
  part.image = Image(imager.cols, imager.rows);
  part.image.names = {channel};
  part.image.channels = {std::move(values)};
  part.attributes = std::move(attributes);
  part.attributes["drrlab.version"] = kVersion;
  return part;
}

// Values as the EXR files hold them (float32).
std::vector<double> as_float32(std::vector<double> v) {
  for (double& x : v) x = static_cast<double>(static_cast<float>(x));
  return v;
}

void render_target_slabs(const TargetArgs& a, bool quiet) {
  const Target t = load_target(a);
  const fs::path dir(a.out_dir);
  std::error_code ec;
  fs::create_directories(dir, ec);
  check_output_folder(dir / "intensity_input.json");
  const auto t0 = std::chrono::steady_clock::now();
  std::vector<double> thicknesses = a.thicknesses_mm;
  thicknesses.push_back(a.test_thickness_mm);  // the test image, last (its own seed index)
  auto images = calib::render_slab_intensities(t.imager, t.settings, a.mu_per_mm, thicknesses, a.seed);
  const registration::GainMaps truth = registration::imager_gain_maps(t.imager, t.settings);
  const calib::SlabGeometry geo = calib::slab_geometry_of(t.imager, "imager \"" + t.imager.name + "\"");

  // Everything written is removed again when a later file fails: all or nothing.
  std::vector<fs::path> written;
  try {
    json slabs = json::array();
    for (size_t i = 0; i < a.thicknesses_mm.size(); ++i) {
      const std::string name = i == 0 ? "flat.exr" : thickness_name(a.thicknesses_mm[i]);
      const fs::path path = dir / name;
      write_exr(path, {one_part(t.imager, "I", std::move(images[i]),
                                {{"drrlab.thickness_mm", num(a.thicknesses_mm[i])},
                                 {"drrlab.mu_per_mm", num(a.mu_per_mm)},
                                 {"drrlab.simulation", registration::to_json(t.settings).dump()}})});
      written.push_back(path);
      if (i > 0) slabs.push_back({{"path", name}, {"thickness_mm", a.thicknesses_mm[i]}});
    }
    write_exr(dir / "test.exr", {one_part(t.imager, "I", std::move(images.back()),
                                          {{"drrlab.thickness_mm", num(a.test_thickness_mm)}})});
    written.push_back(dir / "test.exr");
    write_exr(dir / "test_U.exr",
              {one_part(t.imager, "U", calib::slab_line_integrals(t.imager, a.mu_per_mm, a.test_thickness_mm),
                        {{"drrlab.thickness_mm", num(a.test_thickness_mm)}})});
    written.push_back(dir / "test_U.exr");
    json truth_summary = {{"drrlab", kVersion},
                          {"truth", true},
                          {"scene", t.scene.file.string()},
                          {"imager", t.imager.name},
                          {"mu_per_mm", a.mu_per_mm},
                          {"thicknesses_mm", a.thicknesses_mm},
                          {"test_thickness_mm", a.test_thickness_mm},
                          {"seed", a.seed},
                          {"simulation", registration::to_json(t.settings)}};
    registration::write_gain_maps(dir / "truth.json", dir / "truth.exr", truth, truth_summary, {},
                                  t.imager.name);
    written.push_back(dir / "truth.exr");
    written.push_back(dir / "truth.json");
    const json input = {{"mu_per_mm", a.mu_per_mm},
                        {"flat_field", "flat.exr"},
                        {"slabs", slabs},
                        {"channel", "I"},
                        {"slab_geometry", geometry_json(geo)}};
    write_file_atomically(dir / "intensity_input.json", input.dump(2) + "\n", "INPUT.json");
  } catch (...) {
    for (const auto& p : written) fs::remove(p, ec);
    throw;
  }
  if (!quiet)
    std::fprintf(stderr, "%zu slab images and a test image of %d x %d pixels (N0 %g, noise %s) in %.3f s\n",
                 a.thicknesses_mm.size(), t.imager.cols, t.imager.rows, t.settings.photons_per_pixel,
                 t.settings.poisson_noise ? "on" : "off",
                 std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
  std::printf("wrote %s (calib intensity's input), truth.json, test.exr, test_U.exr\n",
              (dir / "intensity_input.json").c_str());
}

void add_target_options(CLI::App* cmd, TargetArgs& a) {
  cmd->add_option(
      "scene", a.scene,
      "scene file: its imager and simulation section's gain (absent: a built-in 512 x 512 imager, "
      "N0 1e4, k0 0.95, vignetting 0.25, dark offset 0.03)");
  cmd->add_option("--imager", a.imager, "the scene's imager (default: the first)");
  cmd->add_option("--thickness-mm", a.thicknesses_mm,
                  "slab thicknesses, 0 (the flat field) first, increasing")
      ->delimiter(',');
  cmd->add_option("--mu-per-mm", a.mu_per_mm,
                  "the slabs' linear attenuation (1/mm; default 0.02, solid water)");
  cmd->add_option("--test-thickness-mm", a.test_thickness_mm, "the test image's slab (default 30 mm)");
  cmd->add_option("--seed", a.seed, "noise seed (image i draws with view_seed(seed, i))");
}

struct SweepRow {
  std::string noise;
  double photons = 0;
  calib::GainMapsError error;
  double line_k0_rel = 0;
  double U_rms = 0, U_predicted_rms = 0;
  double residual_rel = 0, seconds = 0;
  int64_t clamped = 0;
};

void intensity_sweep(const TargetArgs& a, const std::vector<double>& photons, const std::string& out_dir,
                     bool quiet) {
  TargetArgs base = a;
  const Target t0 = load_target(base);
  const fs::path dir(out_dir);
  std::error_code ec;
  fs::create_directories(dir, ec);
  check_output_folder(dir / "sweep.csv");
  const Imager& im = t0.imager;
  const calib::SlabGeometry geo = calib::slab_geometry_of(im, "imager \"" + im.name + "\"");
  std::vector<double> thicknesses = a.thicknesses_mm;
  thicknesses.push_back(a.test_thickness_mm);
  const std::vector<double> U_test = calib::slab_line_integrals(im, a.mu_per_mm, a.test_thickness_mm);
  std::vector<SweepRow> rows;
  std::vector<std::pair<double, bool>> cases{{t0.settings.photons_per_pixel, false}};
  for (double n0 : photons) cases.emplace_back(n0, true);
  for (const auto& [n0, noisy] : cases) {
    registration::SimulationSettings s = t0.settings;
    s.photons_per_pixel = n0;
    s.poisson_noise = noisy;
    const registration::GainMaps truth = registration::imager_gain_maps(im, s);
    auto images = calib::render_slab_intensities(im, s, a.mu_per_mm, thicknesses, a.seed);
    calib::IntensityProblem pb;
    pb.cols = im.cols;
    pb.rows = im.rows;
    pb.mu_per_mm = a.mu_per_mm;
    pb.geometry = geo;
    pb.what = "sweep N0 " + num(n0);
    for (size_t i = 0; i < a.thicknesses_mm.size(); ++i)
      pb.images.push_back(
          {"image " + std::to_string(i), a.thicknesses_mm[i], as_float32(std::move(images[i]))});
    const calib::IntensityCalibration cal = calib::calibrate_intensity(pb);
    SweepRow row;
    row.noise = noisy ? "poisson" : "none";
    row.photons = n0;
    row.error = calib::compare_gain_maps(cal.maps, truth, "sweep");
    row.line_k0_rel = std::abs(cal.k0_line - truth.k0) / truth.k0;
    row.residual_rel = cal.rms / cal.flat_mean;
    row.seconds = cal.seconds;
    // The test image through eq. 6.35, against its exact U and the noise's prediction.
    const calib::Inversion inv =
        calib::invert_intensity(as_float32(images.back()), cal.maps, 0.5, "test image");
    row.clamped = inv.clamped_pixels;
    double ss = 0, ss_pred = 0;
    int64_t count = 0;
    std::vector<double> s_i(a.thicknesses_mm.size());
    for (size_t p = 0; p < U_test.size(); ++p) {
      if (!cal.maps.is_valid(p)) continue;
      const double e = inv.U[p] - U_test[p];
      ss += e * e;
      if (noisy) {
        const double q = geo.obliquity(static_cast<double>(p % im.cols), static_cast<double>(p / im.cols));
        for (size_t i = 0; i < s_i.size(); ++i)
          s_i[i] = std::exp(-truth.k0 * a.mu_per_mm * a.thicknesses_mm[i] * q);
        ss_pred += calib::predicted_U_variance(truth.Ib[p], truth.k0, U_test[p], s_i);
      }
      ++count;
    }
    row.U_rms = std::sqrt(ss / static_cast<double>(count));
    row.U_predicted_rms = std::sqrt(ss_pred / static_cast<double>(count));
    rows.push_back(row);
  }
  std::string csv =
      "noise,photons_per_pixel,k0_rel,line_k0_rel,Ib_rel_rms,Ib_rel_max,btot_rel_rms,btot_rel_max,U_rms,"
      "U_predicted_rms,residual_rms_rel,clamped,seconds\n";
  char line[512];
  if (!quiet)
    std::printf("%-8s %9s %10s %10s %10s %10s %10s %10s %10s %10s %7s\n", "noise", "N0", "k0 rel", "line k0",
                "Ib rms", "Ib max", "btot rms", "U rms", "U pred", "resid rel", "s");
  for (const auto& r : rows) {
    std::snprintf(line, sizeof line, "%s,%.6g,%.6g,%.6g,%.6g,%.6g,%.6g,%.6g,%.6g,%.6g,%.6g,%lld,%.4f\n",
                  r.noise.c_str(), r.photons, r.error.k0_rel, r.line_k0_rel, r.error.Ib_rel_rms,
                  r.error.Ib_rel_max, r.error.btot_rel_rms, r.error.btot_rel_max, r.U_rms, r.U_predicted_rms,
                  r.residual_rel, static_cast<long long>(r.clamped), r.seconds);
    csv += line;
    if (!quiet)
      std::printf("%-8s %9.3g %10.3g %10.3g %10.3g %10.3g %10.3g %10.3g %10.3g %10.3g %7.3f\n",
                  r.noise.c_str(), r.photons, r.error.k0_rel, r.line_k0_rel, r.error.Ib_rel_rms,
                  r.error.Ib_rel_max, r.error.btot_rel_rms, r.U_rms, r.U_predicted_rms, r.residual_rel,
                  r.seconds);
  }
  write_file_atomically(dir / "sweep.csv", csv, "CSV");
  std::vector<Series> series(5);
  const char* labels[] = {"k0 relative error", "Ib relative RMS", "btot RMS / Ib", "U RMS (test slab)",
                          "U RMS predicted"};
  for (size_t k = 0; k < series.size(); ++k) {
    series[k].label = labels[k];
    series[k].lines = true;
  }
  for (const auto& r : rows) {
    if (r.noise == "none") continue;
    const double ys[] = {r.error.k0_rel, r.error.Ib_rel_rms, r.error.btot_rel_rms, r.U_rms,
                         r.U_predicted_rms};
    for (size_t k = 0; k < series.size(); ++k) series[k].x.push_back(r.photons), series[k].y.push_back(ys[k]);
  }
  write_plot_png(dir / "sweep.png",
                 "Intensity calibration (eq. 6.22) against Poisson noise, " + std::to_string(im.cols) +
                     " x " + std::to_string(im.rows) + ", " + std::to_string(a.thicknesses_mm.size()) +
                     " images",
                 "photons per pixel at the detector centre (N0)", "error", series, true, true);
  std::printf("wrote %s and %s\n", (dir / "sweep.csv").c_str(), (dir / "sweep.png").c_str());
}

}  // namespace

void add_calib_intensity_commands(CLI::App* calib, CLI::App* render_target, Common& common) {
  {
    auto* cmd = calib->add_subcommand(
        "intensity",
        "fit the gain of eq. 6.22 (per-pixel Ib and btot, global k0) to flat-field and slab images, or "
        "invert an image to U through fitted maps (eq. 6.35)");
    struct Args {
      std::string input, out, truth, invert, maps, part, channel = "I";
      double clamp_counts = 0;
    };
    auto a = std::make_shared<Args>();
    cmd->add_option("input", a->input, "INPUT.json: mu_per_mm, flat_field, slabs [{path, thickness_mm}]");
    cmd->add_option(
           "--out,-o", a->out,
           "fit: MAPS prefix (writes MAPS.json and MAPS.exr) or folder (intensity.json, intensity.exr); "
           "--invert: U.exr")
        ->required();
    cmd->add_option("--truth", a->truth,
                    "fit: the true maps (render-target slabs' truth.json) to report the errors");
    cmd->add_option("--invert", a->invert, "IMAGE.exr to turn into U by eq. 6.35 (with --maps)");
    cmd->add_option("--maps", a->maps, "--invert: the maps' JSON (calib intensity's output)");
    cmd->add_option("--part", a->part, "--invert: the image's part (default: its only one)");
    cmd->add_option("--channel", a->channel, "--invert: the image's channel (default I)");
    cmd->add_option("--clamp-counts", a->clamp_counts,
                    "--invert: floor I - btot at this (intensity units) instead of failing where it is <= 0")
        ->check(CLI::PositiveNumber);
    cmd->footer(
        "Exit status 0 on success; on error one line naming the file and field, status 1, and no output "
        "file. "
        "See docs/calibration-intensity.md.");
    cmd->callback([&common, a] {
      const auto guard = apply_common(common);
      if (!a->invert.empty()) {
        if (!a->input.empty())
          fail("calib intensity", "give INPUT.json (fit) or --invert IMAGE.exr, not both");
        if (a->maps.empty()) fail("--invert", "needs --maps MAPS.json");
        if (fs::path(a->out).extension() != ".exr") fail(a->out, "--out: must end in .exr");
        check_output_folder(a->out);
        const registration::GainMaps maps = registration::read_gain_maps(a->maps, "--maps");
        const ChannelImage im = read_channel(a->invert, a->part, a->channel, "--invert");
        if (im.width != maps.cols || im.height != maps.rows)
          fail("--invert", a->invert + " is " + std::to_string(im.width) + " x " + std::to_string(im.height) +
                               ", the maps " + a->maps + " " + std::to_string(maps.cols) + " x " +
                               std::to_string(maps.rows));
        std::optional<double> clamp;
        if (a->clamp_counts > 0) clamp = a->clamp_counts;
        const calib::Inversion inv = calib::invert_intensity(im.values, maps, clamp, a->invert);
        ExrPart part;
        part.name = im.part;
        part.image = Image(im.width, im.height);
        part.image.names = {"U"};
        part.image.channels = {inv.U};
        part.attributes = {{"drrlab.version", kVersion},
                           {"drrlab.maps", a->maps},
                           {"drrlab.k0", num(maps.k0)},
                           {"drrlab.clamped_pixels", std::to_string(inv.clamped_pixels)},
                           {"drrlab.invalid_pixels", std::to_string(inv.invalid_pixels)}};
        write_exr(a->out, {part});
        if (!common.quiet && (inv.clamped_pixels > 0 || inv.invalid_pixels > 0))
          std::fprintf(stderr, "%lld pixels clamped, %lld rejected by the calibration (U = NaN there)\n",
                       static_cast<long long>(inv.clamped_pixels),
                       static_cast<long long>(inv.invalid_pixels));
        std::printf("wrote %s\n", a->out.c_str());
        return;
      }
      if (a->input.empty())
        fail("calib intensity", "give INPUT.json (fit) or --invert IMAGE.exr (with --maps)");
      if (!a->maps.empty() || a->clamp_counts > 0 || !a->part.empty())
        fail("calib intensity", "--maps, --part and --clamp-counts belong to --invert");
      const auto [json_path, exr_path] = output_pair(a->out);
      check_output_folder(json_path);
      const IntensityInput in = read_input(a->input);
      std::optional<registration::GainMaps> truth;
      if (!a->truth.empty()) truth = registration::read_gain_maps(a->truth, "--truth");
      const calib::IntensityCalibration cal = calib::calibrate_intensity(in.problem);
      json summary = calibration_summary(cal, in.problem, in.paths);
      if (truth) summary["truth_error"] = error_json(calib::compare_gain_maps(cal.maps, *truth, "--truth"));
      registration::write_gain_maps(json_path, exr_path, cal.maps, summary, {{"residual_rms", cal.pixel_rms}},
                                    in.part);
      if (!common.quiet) {
        std::fprintf(stderr,
                     "k0 %.8g (line fit %.8g), residual rms %.4g (%.3g of the flat field), %lld pixels used, "
                     "%lld rejected, %.3f s\n",
                     cal.maps.k0, cal.k0_line, cal.rms, cal.rms / cal.flat_mean,
                     static_cast<long long>(cal.pixels_used),
                     static_cast<long long>(cal.rejected_dead + cal.rejected_no_gain), cal.seconds);
        if (truth) std::fprintf(stderr, "against the truth: %s\n", summary["truth_error"].dump().c_str());
      }
      std::printf("wrote %s and %s\n", json_path.c_str(), exr_path.c_str());
    });
  }
  {
    auto* cmd = render_target->add_subcommand("slabs",
                                              "render flat-field and solid-water slab images with known gain "
                                              "(eq. 6.22), their INPUT.json for calib "
                                              "intensity, the true maps and a test image");
    auto a = std::make_shared<TargetArgs>();
    add_target_options(cmd, *a);
    cmd->add_option("--out-dir", a->out_dir, "folder for the images, intensity_input.json and truth.json")
        ->required();
    cmd->add_option("--photons-per-pixel", a->photons_per_pixel,
                    "N0 (overrides simulation.photons_per_pixel)")
        ->check(CLI::PositiveNumber);
    cmd->add_flag("--poisson-noise", a->poisson_noise,
                  "draw Poisson counts (also on with simulation.poisson_noise)");
    cmd->callback([&common, a] {
      const auto guard = apply_common(common);
      render_target_slabs(*a, common.quiet);
    });
  }
  {
    auto* cmd = calib->add_subcommand(
        "intensity-sweep",
        "the intensity calibration's errors against Poisson noise: slabs rendered at each N0, fitted, "
        "compared "
        "with the truth; a test slab inverted (eq. 6.35) against its exact U and the noise's prediction");
    auto a = std::make_shared<TargetArgs>();
    auto photons = std::make_shared<std::vector<double>>(std::vector<double>{1e2, 1e3, 1e4, 1e5, 1e6});
    auto out_dir = std::make_shared<std::string>();
    add_target_options(cmd, *a);
    cmd->add_option("--photons", *photons, "N0 values (default 1e2,1e3,1e4,1e5,1e6)")->delimiter(',');
    cmd->add_option("--out-dir", *out_dir, "folder for sweep.csv and sweep.png")->required();
    cmd->callback([&common, a, photons, out_dir] {
      const auto guard = apply_common(common);
      for (double n0 : *photons)
        if (!(n0 > 0 && n0 <= 1e15)) fail("--photons", "each must be > 0 and <= 1e15, got " + num(n0));
      intensity_sweep(*a, *photons, *out_dir, common.quiet);
    });
  }
}

}  // namespace drrlab::cli
