// drrlab calib render-target plate77 | target58 | cube18, drrlab calib detect, drrlab calib detect-sweep:
// calibration targets rendered with known parameters, and their balls found (docs/calibration-targets.md).
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <map>

#include "app/bench/plot.h"
#include "app/calib_commands.h"
#include "calib/detect.h"
#include "calib/geometry.h"
#include "calib/targets.h"
#include "core/atomic_file.h"
#include "core/error.h"
#include "core/image.h"
#include "core/strict_json.h"
#include "drrlab/version.h"

namespace drrlab::cli {

namespace fs = std::filesystem;
using nlohmann::json;
using Vec2 = Eigen::Vector2d;

namespace {

json vec_json(const Eigen::Vector2d& v) { return {v.x(), v.y()}; }
json vec_json(const Eigen::Vector3d& v) { return {v.x(), v.y(), v.z()}; }
json mat_json(const Eigen::MatrixXd& m) {
  json out = json::array();
  for (Eigen::Index r = 0; r < m.rows(); ++r) {
    json row = json::array();
    for (Eigen::Index c = 0; c < m.cols(); ++c) row.push_back(m(r, c));
    out.push_back(row);
  }
  return out;
}
std::string num(double v) {
  char buf[32];
  std::snprintf(buf, sizeof buf, "%.6g", v);
  return buf;
}

void write_json(const fs::path& path, const json& j) {
  check_output_folder(path);
  write_file_atomically(path, j.dump(2) + "\n", "--out");
}

struct RenderArgs {
  std::string out_dir;
  std::vector<int> pixels;  // [cols, rows] or [n]
  double spacing_mm = 0;
  std::optional<double> kappa;
  std::vector<double> center_px;
  std::vector<double> perspective{0.0, 0.0};
  calib::ImagingSettings imaging;
  std::vector<int> removed;
  int spurious = 0;
  std::vector<double> plate_offset_mm{0.0, 0.0};
  double plate_rotation_deg = 0;
  double expect_error_mm = 5.0, expect_error_deg = 2.0;
};

// A small rigid motion (rotation about a fixed oblique axis, translation along another): the approximate
// imager of the expect files.
Mat4 perturbation(double mm, double deg) {
  Mat4 T = Mat4::Identity();
  T.topLeftCorner<3, 3>() = Eigen::AngleAxisd(deg * kDegToRad, Vec3(1, 2, 3).normalized()).toRotationMatrix();
  T.topRightCorner<3, 1>() = mm * Vec3(1, -1, 1).normalized();
  return T;
}

json points_or_null(const std::vector<std::optional<calib::ProjectedPoint>>& pts, bool pixels) {
  json a = json::array();
  for (const auto& p : pts) {
    if (!p || !p->in_image)
      a.push_back(nullptr);
    else
      a.push_back(vec_json(pixels ? p->image_px : p->detector_mm));
  }
  return a;
}

ExrPart image_part(const calib::RenderedView& v, const std::string& target) {
  ExrPart part;
  part.name = v.name;
  part.image = Image(v.imager.cols, v.imager.rows);
  part.image.names = {"I"};
  part.image.channels = {v.intensity};
  part.attributes["drrlab.version"] = kVersion;
  part.attributes["drrlab.target"] = target;
  part.attributes["drrlab.truth"] = "truth.json";
  return part;
}

void render_target_command(calib::TargetKind kind, const RenderArgs& a, bool quiet) {
  const std::string what = "calib render-target " + calib::to_string(kind);
  const auto t0 = std::chrono::steady_clock::now();
  const calib::TargetDefinition target = calib::make_target(kind);
  if (!(a.pixels.size() == 0 || a.pixels.size() == 1 || a.pixels.size() == 2))
    fail(what, "--pixels: give N or COLS,ROWS");
  const int cols = a.pixels.empty() ? 0 : a.pixels[0], rows = a.pixels.empty() ? 0 : a.pixels.back();
  if (!a.pixels.empty() && (cols < 16 || rows < 16 || cols > 16384 || rows > 16384))
    fail(what, "--pixels: each side must be 16 .. 16384");
  std::vector<calib::PinholeSpec> specs = calib::default_imagers(kind, cols, rows, a.spacing_mm);
  // Distortion: plate77 shows it by default; the 3D targets' points are after the 2D correction.
  const double kappa = a.kappa ? *a.kappa : (kind == calib::TargetKind::kPlate77 ? 2e-8 : 0.0);
  std::vector<Imager> imagers;
  for (const auto& s : specs) {
    Imager im = calib::to_imager(s, what);
    if (kappa != 0 || a.perspective[0] != 0 || a.perspective[1] != 0) {
      Distortion d;
      d.kappa = kappa;
      d.center_px = a.center_px.size() == 2 ? Vec2(a.center_px[0], a.center_px[1])
                                            : Vec2(0.5 * (s.cols - 1) + 7.3, 0.5 * (s.rows - 1) - 4.1);
      d.H << s.du_mm, 0, 0, 0, s.dv_mm, 0, a.perspective[0], a.perspective[1], 1;
      d.origin_w_mm = im.pixel_center_w(0, 0);
      im.distortion = d;
      im.validate(what + ": imager \"" + s.name + "\" with --kappa/--center-px/--perspective");
    }
    imagers.push_back(im);
  }
  const Mat4 T_w_q =
      kind == calib::TargetKind::kPlate77
          ? calib::plate_on_detector(specs[0], Vec2(a.plate_offset_mm[0], a.plate_offset_mm[1]),
                                     a.plate_rotation_deg)
          : Mat4::Identity();
  calib::TargetSceneChanges changes;
  changes.removed = a.removed;
  if (a.spurious < 0 || a.spurious > 20) fail(what, "--spurious: 0 .. 20");
  changes.spurious_q_mm = calib::spurious_positions(target, a.spurious);
  const std::vector<calib::RenderedView> views =
      calib::render_target(target, imagers, T_w_q, a.imaging, changes);

  const fs::path dir(a.out_dir);
  std::error_code ec;
  fs::create_directories(dir, ec);
  check_output_folder(dir / "truth.json");
  json truth = {{"drrlab", kVersion},
                {"truth", true},
                {"target", calib::to_string(kind)},
                {"ball_diameter_mm", 2 * target.ball_radius_mm},
                {"ball_mu_per_mm", target.ball_mu_per_mm},
                {"imaging",
                 {{"gain", a.imaging.gain},
                  {"noise", a.imaging.noise},
                  {"blur_sigma_px", a.imaging.blur_sigma_px},
                  {"seed", a.imaging.seed}}},
                {"T_w_q", mat_json(T_w_q)},
                {"removed", a.removed},
                {"true_centre",
                 "the projection of each ball's centre: the ray source -> centre meets the detector plane at "
                 "points_mm, whose pixel is the imager's distortion inverted (Distortion::image_px)"}};
  json fid = json::array();
  for (const Vec3& c : target.fiducials_q_mm) fid.push_back(vec_json(c));
  truth["fiducials_q_mm"] = fid;
  json spur = json::array();
  for (const Vec3& c : changes.spurious_q_mm) spur.push_back(vec_json(c));
  truth["spurious_q_mm"] = spur;
  json views_json = json::array();
  std::vector<fs::path> written;
  try {
    for (size_t v = 0; v < views.size(); ++v) {
      const auto& view = views[v];
      const fs::path exr = dir / (view.name + ".exr");
      write_exr(exr, {image_part(view, calib::to_string(kind))});
      written.push_back(exr);
      const fs::path png = dir / (view.name + ".png");
      write_png_preview(png, view.intensity, view.imager.cols, view.imager.rows,
                        std::make_pair(0.0, a.imaging.gain * 1.05));
      written.push_back(png);
      json vj = {{"imager", calib::imager_json(specs[v], view.imager.distortion)},
                 {"image", view.name + ".exr"},
                 {"image_px", points_or_null(view.truth, true)},
                 {"points_mm", points_or_null(view.truth, false)},
                 {"spurious_image_px", points_or_null(view.spurious_truth, true)}};
      if (kind != calib::TargetKind::kPlate77) {
        // The expected positions from an approximate imager (the true one moved by a small rigid motion).
        Imager approx = view.imager;
        const Mat4 P = perturbation(a.expect_error_mm, a.expect_error_deg);
        calib::PinholeSpec s = specs[v];
        s.T_w_s = s.T_w_s * P;
        approx = calib::to_imager(s, what);
        if (view.imager.distortion) {
          approx.distortion = view.imager.distortion;
          Imager plain = calib::to_imager(s, what);
          approx.distortion->origin_w_mm = plain.pixel_center_w(0, 0);
        }
        std::vector<std::optional<calib::ProjectedPoint>> e;
        for (const Vec3& c : target.fiducials_q_mm) e.push_back(calib::project_point(approx, c, what));
        const fs::path expect = dir / ("expect_" + view.name + ".json");
        write_json(expect,
                   {{"image_px", points_or_null(e, true)},
                    {"imager", calib::imager_json(s, approx.distortion)},
                    {"note", "the fiducials projected by an approximate imager: the true one moved by " +
                                 num(a.expect_error_mm) + " mm and " + num(a.expect_error_deg) + " deg"}});
        written.push_back(expect);
        vj["expect"] = expect.filename().string();
      }
      views_json.push_back(vj);
    }
    truth["imagers"] = views_json;
    if (kind == calib::TargetKind::kPlate77) {
      // POINTS.json of calib distortion with the TRUE image_px, and the model it should give: the plate
      // frame's plate_mm relate to the detector plane by the similarity M (the panel lies flat; its balls'
      // plane is magnified by f / (f - r) about the principal point), so H_plate = M^-1 H.
      const auto& view = views[0];
      json plate = json::array();
      for (const Vec2& p : target.plate_mm) plate.push_back(vec_json(p));
      const json points = {{"plate_mm", plate},
                           {"image_px", points_or_null(view.truth, true)},
                           {"pixels", {view.imager.cols, view.imager.rows}}};
      write_json(dir / "points.json", points);
      written.push_back(dir / "points.json");
      std::vector<Vec2> from, to;
      for (size_t i = 0; i < target.plate_mm.size(); ++i)
        if (view.truth[i]) from.push_back(target.plate_mm[i]), to.push_back(view.truth[i]->detector_mm);
      const calib::HomographyFit M = calib::fit_homography(from, to, what + ": plate -> detector");
      const Distortion d = view.imager.distortion ? *view.imager.distortion : Distortion{};
      Distortion model = d;
      model.H = calib::homography_h22_one(M.H.inverse() * d.H, what);
      truth["plate_mm"] = plate;
      truth["model_plate"] = strict_json::distortion_to_json(model);
      truth["model_plate_note"] =
          "what calib distortion should recover from points.json: kappa and center_px as rendered, H mapping "
          "corrected pixels to the plate frame's mm (the rendered H maps them to the detector plane)";
    } else {
      json imj = json::array();
      for (const auto& view : views)
        imj.push_back({{"name", view.name},
                       {"detector",
                        {{"pixels", {view.imager.cols, view.imager.rows}},
                         {"spacing", {view.imager.du_mm, view.imager.dv_mm}}}},
                       {"points_mm", points_or_null(view.truth, false)}});
      write_json(dir / "target.json", {{"fiducials_mm", fid}, {"imagers", imj}});
      written.push_back(dir / "target.json");
    }
    write_json(dir / "truth.json", truth);
  } catch (...) {
    for (const auto& p : written) fs::remove(p, ec);
    throw;
  }
  if (!quiet) {
    const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    std::fprintf(stderr, "%s: %zu balls, %zu imager(s), %.2f s\n", calib::to_string(kind).c_str(),
                 target.fiducials_q_mm.size(), views.size(), s);
  }
  std::printf("wrote %s\n", dir.string().c_str());
}

// --expect: {"image_px": [[u, v] | null, ...]}; other keys (plate_mm, pixels, imager, note) are ignored so
// that a POINTS.json or an expect file of render-target serves.
std::vector<std::optional<Vec2>> read_expected(const std::string& file) {
  const json j = strict_json::read_json_file(file);
  if (!j.is_object() || !j.contains("image_px")) fail(file, "image_px: missing required field");
  const json& a = j.at("image_px");
  if (!a.is_array()) fail(file, "image_px: must be an array of [u, v] or null");
  std::vector<std::optional<Vec2>> out;
  for (size_t i = 0; i < a.size(); ++i) {
    if (a[i].is_null()) {
      out.emplace_back(std::nullopt);
      continue;
    }
    const auto v = strict_json::numbers(a[i], file, "image_px[" + std::to_string(i) + "]", 2);
    out.emplace_back(Vec2(v[0], v[1]));
  }
  return out;
}

// The image channel of an EXR part: `channel` if given, else "I", else "U".
struct LoadedImage {
  std::vector<double> values;
  int width = 0, height = 0;
  bool intensity = true;
  std::string part, channel;
};
LoadedImage load_image(const std::string& file, const std::string& part_name, const std::string& channel) {
  const std::vector<ExrPart> parts = read_exr(file);
  const ExrPart* part = nullptr;
  if (part_name.empty()) {
    if (parts.size() != 1) fail(file, std::to_string(parts.size()) + " parts: name one with --part");
    part = &parts[0];
  } else {
    for (const auto& p : parts)
      if (p.name == part_name) part = &p;
    if (!part) fail(file, "no part named \"" + part_name + "\"");
  }
  LoadedImage out;
  out.part = part->name;
  out.channel = channel.empty() ? (part->image.find("I") ? "I" : "U") : channel;
  const std::vector<double>* v = part->image.find(out.channel);
  if (!v) fail(file, "part \"" + part->name + "\" has no channel \"" + out.channel + "\"");
  out.values = *v;
  out.width = part->image.width;
  out.height = part->image.height;
  out.intensity = out.channel != "U";
  return out;
}

json ball_json(const calib::BallMeasurement& m, std::optional<int> index) {
  json j = {{"image_px", vec_json(m.image_px)},
            {"radius_px", m.radius_px},
            {"peak", m.peak},
            {"fit_rms", m.fit_rms},
            {"area_px", m.area_px},
            {"elongation", m.elongation}};
  if (std::isfinite(m.residual_px)) j["residual_px"] = m.residual_px;
  if (index) j["index"] = *index;
  if (!m.reason.empty()) j["reason"] = m.reason;
  return j;
}

// Errors of the detected centres against a truth.json's view (by imager name or the only one).
struct TruthComparison {
  int n = 0;
  double rms_px = 0, max_px = 0;
};
TruthComparison compare_to_truth(const calib::TargetDetection& d,
                                 const std::vector<std::optional<Vec2>>& truth) {
  TruthComparison c;
  double se = 0;
  for (size_t i = 0; i < d.balls.size() && i < truth.size(); ++i) {
    if (!d.balls[i] || !truth[i]) continue;
    const double e = (d.balls[i]->image_px - *truth[i]).norm();
    se += e * e;
    c.max_px = std::max(c.max_px, e);
    ++c.n;
  }
  c.rms_px = c.n ? std::sqrt(se / c.n) : 0;
  return c;
}

std::vector<std::optional<Vec2>> truth_of(const std::string& file, const std::string& view_name) {
  const json j = strict_json::read_json_file(file);
  if (!j.is_object() || !j.contains("imagers") || !j["imagers"].is_array())
    fail(file, "imagers: missing (not a render-target truth.json)");
  for (const json& v : j["imagers"]) {
    if (!v.contains("imager") || !v.contains("image_px")) fail(file, "imagers[]: needs imager and image_px");
    if (j["imagers"].size() == 1 || v["imager"].value("name", "") == view_name) {
      json tmp = {{"image_px", v["image_px"]}};
      std::vector<std::optional<Vec2>> out;
      for (size_t i = 0; i < tmp["image_px"].size(); ++i) {
        const json& p = tmp["image_px"][i];
        if (p.is_null())
          out.emplace_back(std::nullopt);
        else
          out.emplace_back(
              Vec2(strict_json::number(p[0], file, "image_px"), strict_json::number(p[1], file, "image_px")));
      }
      return out;
    }
  }
  fail(file, "no imager named \"" + view_name + "\"");
}

struct DetectArgs {
  std::string image, target, expect, out, report, part, channel, method = "fit", truth;
  int max_diameter_px = 0;
  double threshold = 0;
};

void detect_command(const DetectArgs& a, bool quiet) {
  const auto t0 = std::chrono::steady_clock::now();
  const calib::TargetKind kind = calib::parse_target_kind(a.target, "calib detect: --target");
  const calib::TargetDefinition target = calib::make_target(kind);
  calib::DetectOptions opt;
  opt.method = calib::parse_centre_method(a.method, "calib detect: --method");
  opt.max_diameter_px = a.max_diameter_px;
  opt.threshold = a.threshold;
  std::optional<std::vector<std::optional<Vec2>>> expected;
  if (!a.expect.empty()) expected = read_expected(a.expect);
  const fs::path out(a.out);
  const fs::path report =
      a.report.empty() ? out.parent_path() / (out.stem().string() + ".detection.json") : fs::path(a.report);
  check_output_folder(out);
  check_output_folder(report);
  const LoadedImage img = load_image(a.image, a.part, a.channel);
  opt.intensity = img.intensity;
  const std::string what = a.image + ": part \"" + img.part + "\" channel " + img.channel;
  const calib::TargetDetection d = calib::detect_target(img.values, img.width, img.height, target,
                                                        expected ? &*expected : nullptr, opt, what);
  const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();

  json image_px = json::array(), balls = json::array(), rejected = json::array();
  for (size_t i = 0; i < d.balls.size(); ++i) {
    image_px.push_back(d.balls[i] ? vec_json(d.balls[i]->image_px) : json(nullptr));
    balls.push_back(d.balls[i] ? ball_json(*d.balls[i], static_cast<int>(i)) : json(nullptr));
  }
  for (const auto& m : d.rejected) rejected.push_back(ball_json(m, std::nullopt));
  json points;
  if (kind == calib::TargetKind::kPlate77) {
    json plate = json::array();
    for (const Vec2& p : target.plate_mm) plate.push_back(vec_json(p));
    points = {{"plate_mm", plate}, {"image_px", image_px}, {"pixels", {img.width, img.height}}};
  } else {
    json fid = json::array();
    for (const Vec3& c : target.fiducials_q_mm) fid.push_back(vec_json(c));
    points = {{"fiducials_mm", fid}, {"image_px", image_px}, {"pixels", {img.width, img.height}}};
  }
  json rep = {{"drrlab", kVersion},
              {"image", a.image},
              {"part", img.part},
              {"channel", img.channel},
              {"target", a.target},
              {"method", a.method},
              {"points", out.filename().string()},
              {"candidates", d.candidates},
              {"found", static_cast<int>(d.balls.size() - d.missing.size())},
              {"missing", d.missing},
              {"balls", balls},
              {"rejected", rejected},
              {"seconds", seconds}};
  if (!d.orientation.empty()) rep["orientation"] = d.orientation;
  std::optional<TruthComparison> cmp;
  if (!a.truth.empty()) {
    cmp = compare_to_truth(d, truth_of(a.truth, img.part));
    rep["truth"] = {
        {"file", a.truth}, {"compared", cmp->n}, {"rms_px", cmp->rms_px}, {"max_px", cmp->max_px}};
  }
  // Both files, or neither.
  AtomicFile f_points(out, "--out"), f_report(report, "--report");
  f_points.write(points.dump(2) + "\n");
  f_report.write(rep.dump(2) + "\n");
  f_points.close();
  f_report.close();
  f_points.rename();
  f_report.rename();
  if (!quiet) {
    std::fprintf(stderr, "%s: %d of %zu balls found, %zu candidates rejected, %zu missing (%.2f s)\n",
                 a.target.c_str(), static_cast<int>(d.balls.size() - d.missing.size()), d.balls.size(),
                 d.rejected.size(), d.missing.size(), seconds);
    for (const auto& m : d.rejected)
      std::fprintf(stderr, "  rejected (%.2f, %.2f): %s\n", m.image_px.x(), m.image_px.y(), m.reason.c_str());
    for (int i : d.missing) std::fprintf(stderr, "  missing fiducial %d\n", i);
    if (cmp)
      std::fprintf(stderr, "  against the truth: rms %.4f px, max %.4f px over %d balls\n", cmp->rms_px,
                   cmp->max_px, cmp->n);
  }
  std::printf("wrote %s and %s\n", out.string().c_str(), report.string().c_str());
}

struct SweepArgs {
  std::string target = "plate77", out_dir;
  std::vector<double> noise{0.0, 0.005, 0.01, 0.02, 0.05};
  std::vector<double> blur{0.0, 1.0, 2.0};
  std::vector<std::string> methods{"centroid", "fit"};
  int repeats = 2;
  std::vector<int> pixels;
};

// Error of the detected centres against the truth over noise x blur x method (seeds 1..repeats per cell).
void sweep_command(const SweepArgs& a, bool quiet) {
  const std::string what = "calib detect-sweep";
  const calib::TargetKind kind = calib::parse_target_kind(a.target, what + ": --target");
  const calib::TargetDefinition target = calib::make_target(kind);
  if (a.repeats < 1 || a.repeats > 100) fail(what, "--repeats: 1 .. 100");
  const int cols = a.pixels.empty() ? 0 : a.pixels[0], rows = a.pixels.empty() ? 0 : a.pixels.back();
  std::vector<calib::PinholeSpec> specs = calib::default_imagers(kind, cols, rows, 0);
  Imager im = calib::to_imager(specs[0], what);
  if (kind == calib::TargetKind::kPlate77) {
    Distortion d;
    d.kappa = 2e-8;
    d.center_px = Vec2(0.5 * (im.cols - 1) + 7.3, 0.5 * (im.rows - 1) - 4.1);
    d.H << im.du_mm, 0, 0, 0, im.dv_mm, 0, 0, 0, 1;
    d.origin_w_mm = im.pixel_center_w(0, 0);
    im.distortion = d;
  }
  const Mat4 T_w_q = kind == calib::TargetKind::kPlate77
                         ? calib::plate_on_detector(specs[0], Vec2(3.0, -2.0), 1.5)
                         : Mat4::Identity();
  calib::ImagingSettings clean;
  const calib::RenderedView view = calib::render_target(target, {im}, T_w_q, clean)[0];
  std::vector<std::optional<Vec2>> truth, expected;
  for (const auto& t : view.truth)
    truth.push_back(t && t->in_image ? std::optional<Vec2>(t->image_px) : std::nullopt);
  // The 3D targets' expectation: the truth moved by 6 px (an imager off by a few mm).
  for (const auto& t : truth)
    expected.push_back(t ? std::optional<Vec2>(*t + Vec2(6.0, -4.0)) : std::nullopt);
  const fs::path dir(a.out_dir);
  std::error_code ec;
  fs::create_directories(dir, ec);
  check_output_folder(dir / "sweep.json");
  json rows_json = json::array();
  std::map<std::string, Series> series;
  std::string table =
      "| method | blur sigma px | noise | balls found | rms px | max px | seconds "
      "|\n|---|---|---|---|---|---|---|\n";
  for (const std::string& method : a.methods)
    for (double blur : a.blur)
      for (double noise : a.noise) {
        calib::DetectOptions opt;
        opt.method = calib::parse_centre_method(method, what + ": --methods");
        double se = 0, max = 0, seconds = 0;
        int n = 0, found = 0;
        for (int rep = 0; rep < a.repeats; ++rep) {
          calib::ImagingSettings s;
          s.noise = noise;
          s.blur_sigma_px = blur;
          s.seed = 1 + rep;
          const std::vector<double> I = calib::apply_imaging(view.U, im.cols, im.rows, s, s.seed);
          const auto t0 = std::chrono::steady_clock::now();
          const calib::TargetDetection d =
              calib::detect_target(I, im.cols, im.rows, target, &expected, opt, what);
          seconds += std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
          const TruthComparison c = compare_to_truth(d, truth);
          se += c.rms_px * c.rms_px * c.n;
          n += c.n;
          max = std::max(max, c.max_px);
          found += c.n;
        }
        const double rms = n ? std::sqrt(se / n) : 0;
        rows_json.push_back({{"method", method},
                             {"blur_sigma_px", blur},
                             {"noise", noise},
                             {"balls_found_mean", static_cast<double>(found) / a.repeats},
                             {"rms_px", rms},
                             {"max_px", max},
                             {"seconds_mean", seconds / a.repeats}});
        char line[256];
        std::snprintf(line, sizeof line, "| %s | %g | %g | %.1f | %.4f | %.4f | %.3f |\n", method.c_str(),
                      blur, noise, static_cast<double>(found) / a.repeats, rms, max, seconds / a.repeats);
        table += line;
        auto& sr = series[method + ", blur " + num(blur) + " px"];
        sr.label = method + ", blur " + num(blur) + " px";
        sr.lines = true;
        sr.x.push_back(noise);
        sr.y.push_back(rms);
      }
  std::vector<Series> plot;
  for (auto& [k, s] : series) plot.push_back(s);
  write_json(dir / "sweep.json", {{"drrlab", kVersion},
                                  {"target", a.target},
                                  {"pixels", {im.cols, im.rows}},
                                  {"repeats", a.repeats},
                                  {"noise_unit", "sigma / gain"},
                                  {"rows", rows_json}});
  write_file_atomically(dir / "sweep.md", table, "sweep table");
  write_plot_png(
      dir / "sweep.png",
      "ball centre error, " + a.target + " " + std::to_string(im.cols) + " x " + std::to_string(im.rows),
      "noise sigma / gain", "RMS error (px)", plot, false, true);
  if (!quiet) std::fprintf(stderr, "%s", table.c_str());
  std::printf("wrote %s\n", dir.string().c_str());
}

}  // namespace

void add_calib_detect_commands(CLI::App* calib, CLI::App* render_target, Common& common) {
  for (calib::TargetKind kind :
       {calib::TargetKind::kPlate77, calib::TargetKind::kTarget58, calib::TargetKind::kCube18}) {
    const std::string name = calib::to_string(kind);
    const char* summary = kind == calib::TargetKind::kPlate77
                              ? "the 77-hole distortion plate against the detector (seed fig. 6.2-6.3)"
                          : kind == calib::TargetKind::kTarget58
                              ? "the 58-ball cooler seen by two imagers (seed fig. 6.6-6.7)"
                              : "the 18-ball Lexan cube (seed fig. 6.15)";
    auto* cmd = render_target->add_subcommand(name, summary);
    auto a = std::make_shared<RenderArgs>();
    cmd->add_option("--out,-o", a->out_dir, "output folder")->required();
    cmd->add_option("--pixels", a->pixels, "detector size: N or COLS,ROWS (default 1024)")->delimiter(',');
    cmd->add_option("--spacing", a->spacing_mm, "pixel pitch mm (default: the target's imager)")
        ->check(CLI::PositiveNumber);
    cmd->add_option("--kappa", a->kappa, "eq. 6.4's kappa, 1/px^2 (default 2e-8 for plate77, else 0)");
    cmd->add_option("--center-px", a->center_px,
                    "eq. 6.4's centre u0,v0 (default: image centre + (7.3, -4.1))")
        ->delimiter(',')
        ->expected(2);
    cmd->add_option("--perspective", a->perspective, "H's h20,h21 (1/px; default 0,0)")
        ->delimiter(',')
        ->expected(2);
    cmd->add_option("--noise", a->imaging.noise, "Gaussian noise sigma / gain (default 0)")
        ->check(CLI::NonNegativeNumber);
    cmd->add_option("--blur", a->imaging.blur_sigma_px, "Gaussian blur sigma px (default 0)")
        ->check(CLI::Range(0.0, 100.0));
    cmd->add_option("--gain", a->imaging.gain, "intensity of an unattenuated ray (default 1000)")
        ->check(CLI::PositiveNumber);
    cmd->add_option("--seed", a->imaging.seed, "noise seed (default 1)");
    cmd->add_option("--remove", a->removed,
                    "leave ball I out of the image (repeatable; it stays in the truth)");
    cmd->add_option("--spurious", a->spurious, "add N spurious steel balls that are no fiducial (default 0)");
    if (kind == calib::TargetKind::kPlate77) {
      cmd->add_option("--plate-offset-mm", a->plate_offset_mm,
                      "the panel's centre off the detector's, r,s mm")
          ->delimiter(',')
          ->expected(2);
      cmd->add_option("--plate-rotation-deg", a->plate_rotation_deg,
                      "the panel's rotation on the detector (deg)");
    } else {
      cmd->add_option("--expect-error-mm", a->expect_error_mm,
                      "the expect files' imager: off by this (mm, default 5)");
      cmd->add_option("--expect-error-deg", a->expect_error_deg, "... and this (deg, default 2)");
    }
    cmd->footer(
        "Writes <imager>.exr (channel I) and .png, truth.json (parameters, true centres), and the next "
        "step's "
        "input: points.json (calib distortion, TRUE image_px) for plate77, target.json (calib projection) "
        "and "
        "expect_<imager>.json (calib detect --expect) for target58 and cube18.");
    cmd->callback([&common, kind, a] {
      const auto guard = apply_common(common);
      render_target_command(kind, *a, common.quiet);
    });
  }
  {
    auto* cmd =
        calib->add_subcommand("detect", "find a target's balls in its image (sub-pixel centres, matched)");
    auto a = std::make_shared<DetectArgs>();
    cmd->add_option("image", a->image, "IMAGE.exr (channel I, else U)")->required();
    cmd->add_option("--target", a->target, "plate77 | target58 | cube18")->required();
    cmd->add_option("--expect", a->expect,
                    "EXPECT.json: {\"image_px\": [...]}, approximate positions per fiducial");
    cmd->add_option("--out,-o", a->out, "POINTS.json (calib-v1: image_px, null when not found)")->required();
    cmd->add_option("--report", a->report,
                    "per-ball quality and rejected candidates (default <out>.detection.json)");
    cmd->add_option("--part", a->part, "the EXR part (default: the only one)");
    cmd->add_option("--channel", a->channel, "the channel (default I, else U; U is read as a line integral)");
    cmd->add_option("--method", a->method, "centre: fit (chord-profile LM, default) or centroid");
    cmd->add_option("--max-diameter-px", a->max_diameter_px,
                    "the background filter's side (default min(w, h) / 12)")
        ->check(CLI::Range(3, 4096));
    cmd->add_option("--threshold", a->threshold, "candidate threshold on the attenuation (default automatic)")
        ->check(CLI::NonNegativeNumber);
    cmd->add_option("--truth", a->truth,
                    "a render-target truth.json: report the error against the true centres");
    cmd->footer(
        "Exit 1 with one line on an unreadable image, NaN pixels, an unknown target, or no balls found.");
    cmd->callback([&common, a] {
      const auto guard = apply_common(common);
      detect_command(*a, common.quiet);
    });
  }
  {
    auto* cmd =
        calib->add_subcommand("detect-sweep", "ball-centre error against noise and blur (table and plot)");
    auto a = std::make_shared<SweepArgs>();
    cmd->add_option("--target", a->target, "plate77 (default) | target58 | cube18");
    cmd->add_option("--noise", a->noise, "noise levels (sigma / gain)")->delimiter(',');
    cmd->add_option("--blur", a->blur, "blur sigmas (px)")->delimiter(',');
    cmd->add_option("--methods", a->methods, "centroid,fit")->delimiter(',');
    cmd->add_option("--repeats", a->repeats, "noise seeds per cell (default 2)");
    cmd->add_option("--pixels", a->pixels, "detector size: N or COLS,ROWS (default 1024)")->delimiter(',');
    cmd->add_option("--out,-o", a->out_dir, "folder for sweep.json, sweep.md, sweep.png")->required();
    cmd->callback([&common, a] {
      const auto guard = apply_common(common);
      sweep_command(*a, common.quiet);
    });
  }
}

}  // namespace drrlab::cli
