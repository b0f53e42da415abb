// drrlab calib pivot | fiducials | backproject | fiducial-registration | bench-fiducials: the fiducial
// measurements of the seed's ground truth (appendix B, 7.2.1; calib/fiducials.h), documented with their
// JSON in docs/calibration-fiducials.md.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <memory>
#include <random>
#include <sstream>

#include "app/bench/plot.h"
#include "app/calib_commands.h"
#include "calib/fiducials.h"
#include "core/atomic_file.h"
#include "core/error.h"
#include "core/scene.h"
#include "core/strict_json.h"
#include "registration/imaging_chain.h"

namespace drrlab::cli {

namespace {

using nlohmann::json;
using namespace strict_json;
using calib::Vec2;

json read_json_file(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) fail(path, "cannot open");
  try {
    return json::parse(in);
  } catch (const json::exception& e) {  // parse_error, and out_of_range for 1e999
    std::string what = e.what();
    for (auto& c : what)
      if (c == '\n') c = ' ';
    fail(path, "not valid JSON: " + what);
  }
}

json vec_json(const Vec3& v) { return json::array({v.x(), v.y(), v.z()}); }
json mat_json(const Mat4& M) {
  json rows = json::array();
  for (int r = 0; r < 4; ++r) rows.push_back({M(r, 0), M(r, 1), M(r, 2), M(r, 3)});
  return rows;
}
// Non-finite numbers are written as null (JSON has no inf).
json num_json(double x) { return std::isfinite(x) ? json(x) : json(nullptr); }

// A 3 x 3 (or, with `rows` 4, the top of a 4 x 4 rigid) matrix from nested arrays.
Eigen::MatrixXd matrix(const json& v, const std::string& file, const std::string& path, int rows, int cols) {
  if (!v.is_array() || v.size() != static_cast<size_t>(rows))
    fail(file, path + ": must be " + std::to_string(rows) + " rows of " + std::to_string(cols) + " numbers");
  Eigen::MatrixXd M(rows, cols);
  for (int r = 0; r < rows; ++r) {
    const auto x = numbers(v[static_cast<size_t>(r)], file, path + "[" + std::to_string(r) + "]",
                           static_cast<size_t>(cols));
    for (int c = 0; c < cols; ++c) M(r, c) = x[static_cast<size_t>(c)];
  }
  return M;
}

// An array of [x, y, z] (null allowed where `nulls`): nullopt entries for nulls.
std::vector<std::optional<Vec3>> point_list(const json& v, const std::string& file, const std::string& path,
                                            bool nulls) {
  if (!v.is_array()) fail(file, path + ": must be an array of [x, y, z] points");
  if (v.size() > 1000000) fail(file, path + ": more than 10^6 points");
  std::vector<std::optional<Vec3>> out;
  for (size_t n = 0; n < v.size(); ++n) {
    const std::string p = path + "[" + std::to_string(n) + "]";
    if (v[n].is_null()) {
      if (!nulls) fail(file, p + ": must be [x, y, z], not null");
      out.emplace_back();
    } else {
      out.emplace_back(vec3(v[n], file, p));
    }
  }
  return out;
}

// Imagers as the scene reads them: the file's "imagers" array put into a scene (the scene's own parser,
// so pinhole and flat-panel forms, distortion models and every message's JSON path are the scene's:
// "IMAGERS.json: imagers[1].pinhole.f: must be finite"). Other keys of the file (rms_mm, S0_T_S1, which
// `calib projection` writes) are not read.
std::vector<Imager> read_imagers(const std::string& path) {
  const json j = read_json_file(path);
  if (!j.is_object()) fail(path, "must be an object with \"imagers\"");
  if (!j.contains("imagers")) fail(path, "imagers: missing required field");
  json scene = default_scene_json();
  scene["imagers"] = j["imagers"];
  return parse_scene(scene, path).imagers;
}

void write_json(const std::string& out, const json& j) {
  write_file_atomically(out, j.dump(2) + "\n", "--out");
}

double seconds_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

// ---------------------------------------------------------------------------------
// calib pivot
// ---------------------------------------------------------------------------------

void add_pivot(CLI::App* calib, Common& common) {
  auto* cmd =
      calib->add_subcommand("pivot", "pointer tip from poses pivoting about it (appendix B, eq. B.4)");
  auto in = std::make_shared<std::string>();
  auto out = std::make_shared<std::string>();
  auto tol = std::make_shared<double>(1e-4);
  cmd->add_option("poses", *in, "POSES.json: {\"poses\": [4x4 T_tracker_pointer | {\"R\", \"t\"}, ...]}")
      ->required();
  cmd->add_option("--out,-o", *out, "TIP.json")->required();
  cmd->add_option("--rotation-tolerance", *tol,
                  "largest |R^T R - I| entry accepted (the rotation is then made exact)")
      ->check(CLI::Range(0.0, 0.1));
  cmd->callback([&common, in, out, tol] {
    const auto guard = apply_common(common);
    check_output_folder(*out);
    const auto t0 = std::chrono::steady_clock::now();
    const json j = read_json_file(*in);
    Fields f(j, "", *in);
    const json& poses = f.required("poses");
    f.finish();
    if (!poses.is_array()) f.error_at("poses", "must be an array of poses");
    if (poses.size() > 1000000) f.error_at("poses", "more than 10^6 poses");
    std::vector<Mat3> R;
    std::vector<Vec3> t;
    for (size_t n = 0; n < poses.size(); ++n) {
      const std::string p = "poses[" + std::to_string(n) + "]";
      Mat3 r;
      Vec3 tv;
      if (poses[n].is_object()) {
        Fields pf(poses[n], p, *in);
        r = matrix(pf.required("R"), *in, p + ".R", 3, 3);
        tv = vec3(pf.required("t"), *in, p + ".t");
        pf.finish();
      } else {
        const Eigen::MatrixXd T = matrix(poses[n], *in, p, 4, 4);
        if ((T.row(3) - Eigen::RowVector4d(0, 0, 0, 1)).cwiseAbs().maxCoeff() > 1e-9)
          fail(*in, p + "[3]: the last row of a rigid 4x4 must be [0, 0, 0, 1]");
        r = T.topLeftCorner<3, 3>();
        tv = T.topRightCorner<3, 1>();
      }
      R.push_back(calib::nearest_rotation(r, *tol, *in + ": " + p + (poses[n].is_object() ? ".R" : "")));
      t.push_back(tv);
    }
    const calib::PivotFit fit = calib::pivot_calibration(R, t, *in + ": poses");
    const std::vector<double> res = calib::pivot_residuals_mm(fit, R, t);
    double max_mm = 0;
    for (double e : res) max_mm = std::max(max_mm, e);
    const json result{{"tip_mm", vec_json(fit.tip_mm)},
                      {"pivot_mm", vec_json(fit.pivot_mm)},
                      {"rms_mm", fit.rms_mm},
                      {"max_mm", max_mm},
                      {"condition", fit.condition},
                      {"poses_used", R.size()},
                      {"residuals_mm", res},
                      {"seconds", seconds_since(t0)}};
    write_json(*out, result);
    if (!common.quiet)
      std::fprintf(stderr, "tip [%.4f, %.4f, %.4f] mm, RMS %.4f mm over %zu poses, condition %.3g\n",
                   fit.tip_mm.x(), fit.tip_mm.y(), fit.tip_mm.z(), fit.rms_mm, R.size(), fit.condition);
    std::printf("wrote %s\n", out->c_str());
  });
}

// ---------------------------------------------------------------------------------
// calib fiducials
// ---------------------------------------------------------------------------------

struct FiducialArgs {
  std::string volume, at, out, weighting = "above-background";
  double radius_mm = 0, search_mm = -1, margin_mm = -1;
  std::optional<double> threshold, upper, background;
};

json centre_json(const calib::FiducialCentre& c) {
  return {{"centre_ct_mm", vec_json(c.centre_ct_mm)},
          {"shift_mm", vec_json(c.shift_mm)},
          {"sigma_ct_mm", vec_json(c.sigma_ct_mm)},
          {"radius_mm", c.radius_mm},
          {"volume_ratio", c.volume_ratio},
          {"voxels_used", c.voxels_used},
          {"voxels_in_ball", c.voxels_in_ball},
          {"background", c.background},
          {"noise_sigma", c.noise_sigma},
          {"threshold", {c.threshold_lo, num_json(c.threshold_hi)}},
          {"plateau", c.plateau},
          {"iterations", c.iterations},
          {"converged", c.converged},
          {"last_step_mm", c.last_step_mm}};
}

void add_fiducials(CLI::App* calib, Common& common) {
  auto* cmd =
      calib->add_subcommand("fiducials", "centres of mass of spherical fiducials in a CT (eq. 7.1-7.2)");
  auto a = std::make_shared<FiducialArgs>();
  cmd->add_option("volume", a->volume, "CT volume (.nii, .nii.gz, .mha, .mhd, .nrrd, .nhdr)")->required();
  cmd->add_option("--at", a->at, "POINTS.json: {\"approx_ct_mm\": [[x, y, z], ...], \"names\": [...]}")
      ->required();
  cmd->add_option("--radius-mm", a->radius_mm, "the spheres' radius (mm)")->required();
  cmd->add_option("--out,-o", a->out, "CENTRES.json")->required();
  cmd->add_option("--threshold", a->threshold, "c0 of eq. 7.2 (volume units; default: automatic)");
  cmd->add_option("--upper", a->upper, "c1 of eq. 7.2, exclusive (default: none)");
  cmd->add_option("--background", a->background, "background value b (default: median around each sphere)");
  cmd->add_option("--search-mm", a->search_mm,
                  "how far the approximate positions may be off (default: radius)");
  cmd->add_option("--margin-mm", a->margin_mm, "ball beyond the sphere (default: 2 x the largest spacing)");
  cmd->add_option("--weighting", a->weighting, "above-background (default) or intensity (eq. 7.1 as written)")
      ->check(CLI::IsMember({"above-background", "intensity"}));
  cmd->callback([&common, a] {
    const auto guard = apply_common(common);
    check_output_folder(a->out);
    if (!(a->radius_mm > 0) || !std::isfinite(a->radius_mm)) fail("--radius-mm", "must be > 0");
    for (const double* v : {&a->search_mm, &a->margin_mm})
      if (*v != -1 && !(*v >= 0 && std::isfinite(*v))) fail("--search-mm/--margin-mm", "must be >= 0");
    // The points first: a malformed POINTS.json should not wait for a large CT to load.
    const json j = read_json_file(a->at);
    Fields f(j, "", a->at);
    const auto approx = point_list(f.required("approx_ct_mm"), a->at, "approx_ct_mm", false);
    if (approx.empty()) f.error_at("approx_ct_mm", "must not be empty");
    std::vector<std::string> names;
    if (const json* nj = f.optional("names")) {
      if (!nj->is_array() || nj->size() != approx.size())
        f.error_at("names",
                   "must be an array of " + std::to_string(approx.size()) + " strings (one per point)");
      for (size_t n = 0; n < nj->size(); ++n)
        names.push_back(string((*nj)[n], a->at, "names[" + std::to_string(n) + "]"));
    }
    f.finish();
    const auto t0 = std::chrono::steady_clock::now();
    const Volume vol = read_volume(a->volume);
    const double read_s = seconds_since(t0);
    calib::FiducialSearch s;
    s.radius_mm = a->radius_mm, s.search_mm = a->search_mm, s.margin_mm = a->margin_mm;
    s.threshold_lo = a->threshold, s.threshold_hi = a->upper, s.background = a->background;
    s.weighting = a->weighting == "intensity" ? calib::FiducialWeighting::Intensity
                                              : calib::FiducialWeighting::AboveBackground;
    const auto t1 = std::chrono::steady_clock::now();
    json centres = json::array(), details = json::array();
    for (size_t n = 0; n < approx.size(); ++n) {
      const std::string what = a->at + ": approx_ct_mm[" + std::to_string(n) + "]" +
                               (names.empty() ? "" : " (\"" + names[n] + "\")");
      const calib::FiducialCentre c = calib::fiducial_centre(vol, *approx[n], s, what);
      centres.push_back(vec_json(c.centre_ct_mm));
      details.push_back(centre_json(c));
    }
    json result{{"centres_ct_mm", centres},    {"fiducials", details},      {"volume", a->volume},
                {"radius_mm", a->radius_mm},   {"weighting", a->weighting}, {"read_seconds", read_s},
                {"seconds", seconds_since(t1)}};
    if (!names.empty()) result["names"] = names;
    write_json(a->out, result);
    if (!common.quiet)
      std::fprintf(stderr, "%zu centres of mass in %.4f s (volume read in %.2f s)\n", approx.size(),
                   seconds_since(t1), read_s);
    std::printf("wrote %s\n", a->out.c_str());
  });
}

// ---------------------------------------------------------------------------------
// calib backproject
// ---------------------------------------------------------------------------------

void add_backproject(CLI::App* calib, Common& common) {
  auto* cmd = calib->add_subcommand("backproject",
                                    "3D points from their images in two or more calibrated views "
                                    "(eq. 7.3-7.6)");
  auto imagers_path = std::make_shared<std::string>();
  auto points_path = std::make_shared<std::string>();
  auto out = std::make_shared<std::string>();
  auto min_angle = std::make_shared<double>(1.0);
  cmd->add_option("imagers", *imagers_path,
                  "IMAGERS.json: {\"imagers\": [scene-v1 imagers]} (calib projection)")
      ->required();
  cmd->add_option(
         "points", *points_path,
         "POINTS.json: {\"points\": [{\"name\", \"image_px\" | \"plate_mm\": {imager: [a, b] | null}}]}")
      ->required();
  cmd->add_option("--out,-o", *out, "POINTS3D.json")->required();
  cmd->add_option("--min-angle-deg", *min_angle, "refuse rays closer to parallel than this (default 1)")
      ->check(CLI::Range(1e-6, 89.0));
  cmd->callback([&common, imagers_path, points_path, out, min_angle] {
    const auto guard = apply_common(common);
    check_output_folder(*out);
    const auto t0 = std::chrono::steady_clock::now();
    const std::vector<Imager> imagers = read_imagers(*imagers_path);
    const std::string& file = *points_path;
    const json j = read_json_file(file);
    Fields f(j, "", file);
    const json& points = f.required("points");
    f.finish();
    if (!points.is_array() || points.empty()) f.error_at("points", "must be a non-empty array");
    if (points.size() > 1000000) f.error_at("points", "more than 10^6 points");
    json results = json::array();
    double se = 0, max_res = 0;
    for (size_t n = 0; n < points.size(); ++n) {
      const std::string p = "points[" + std::to_string(n) + "]";
      Fields pf(points[n], p, file);
      std::string name = std::to_string(n);
      if (const json* nm = pf.optional("name")) name = string(*nm, file, p + ".name");
      const bool px = pf.has("image_px"), plate = pf.has("plate_mm");
      if (px == plate) pf.error("give exactly one of \"image_px\" (pixels) and \"plate_mm\" (mm)");
      const std::string key = px ? "image_px" : "plate_mm";
      const json& obs = pf.required(key);
      pf.finish();
      const std::string op = p + "." + key;
      Fields of(obs, op, file);
      std::vector<calib::Ray> rays;
      std::vector<std::string> seen_by;
      for (const Imager& im : imagers) {
        const json* o = of.optional(im.name);
        if (!o || o->is_null()) continue;
        const auto uv = numbers(*o, file, op + "." + im.name, 2);
        const std::string what = file + ": " + op + "." + im.name;
        rays.push_back(px ? calib::ray_through_pixel(im, Vec2(uv[0], uv[1]), what)
                          : calib::ray_through_plate(im, Vec2(uv[0], uv[1]), what));
        seen_by.push_back(im.name);
      }
      of.finish();  // an imager name not in IMAGERS.json is an unknown field
      if (rays.size() < 2)
        fail(file, op + ": seen by " + std::to_string(rays.size()) + " imager(s); back-projection needs 2");
      const calib::BackProjection bp = calib::back_project(rays, file + ": " + p, *min_angle);
      json views = json::array();
      for (size_t v = 0; v < rays.size(); ++v)
        views.push_back({{"imager", seen_by[v]},
                         {"distance_mm", bp.distance_mm[v]},
                         {"depth_mm", bp.depth_mm[v]},
                         {"detector_error_mm", bp.detector_error_mm[v]}});
      results.push_back({{"name", name},
                         {"point_w_mm", vec_json(bp.point_w_mm)},
                         {"residual_mm", bp.residual_mm},
                         {"angle_deg", bp.angle_deg},
                         {"condition", bp.condition},
                         {"views", views}});
      se += bp.residual_mm * bp.residual_mm, max_res = std::max(max_res, bp.residual_mm);
    }
    const double rms = std::sqrt(se / static_cast<double>(points.size()));
    write_json(*out, {{"points", results},
                      {"rms_residual_mm", rms},
                      {"max_residual_mm", max_res},
                      {"seconds", seconds_since(t0)}});
    if (!common.quiet)
      std::fprintf(stderr, "%zu points, residual RMS %.4f mm, max %.4f mm\n", points.size(), rms, max_res);
    std::printf("wrote %s\n", out->c_str());
  });
}

// ---------------------------------------------------------------------------------
// calib fiducial-registration
// ---------------------------------------------------------------------------------

Pose pose_of(const Eigen::Isometry3d& T_ct_w) {
  const Eigen::Quaterniond q(T_ct_w.linear());
  Pose quat;
  quat.parameterization = PoseParameterization::Quaternion;
  const Vec3 t = T_ct_w.translation();
  quat.values = {t.x(), t.y(), t.z(), q.w(), q.x(), q.y(), q.z()};
  return reparameterize(quat, PoseParameterization::Euler, Vec3::Zero());
}

void add_fiducial_registration(CLI::App* calib, Common& common) {
  auto* cmd =
      calib->add_subcommand("fiducial-registration",
                            "T_ct_w from fiducials located in the CT and in the world (Horn), FRE and TRE");
  auto ct_path = std::make_shared<std::string>();
  auto w_path = std::make_shared<std::string>();
  auto out = std::make_shared<std::string>();
  cmd->add_option("ct_centres", *ct_path, "CT_CENTRES.json: {\"centres_ct_mm\": [...]} (calib fiducials)")
      ->required();
  cmd->add_option("world_points", *w_path,
                  "WORLD_POINTS.json: {\"points_w_mm\": [[x, y, z] | null, ...], \"targets_w_mm\", "
                  "\"targets_ct_mm\"}")
      ->required();
  cmd->add_option("--out,-o", *out, "POSE.json")->required();
  cmd->callback([&common, ct_path, w_path, out] {
    const auto guard = apply_common(common);
    check_output_folder(*out);
    const json cj = read_json_file(*ct_path);
    if (!cj.is_object()) fail(*ct_path, "must be an object with \"centres_ct_mm\"");
    if (!cj.contains("centres_ct_mm")) fail(*ct_path, "centres_ct_mm: missing required field");
    // The other keys are `calib fiducials`' report, not read here.
    const auto ct = point_list(cj["centres_ct_mm"], *ct_path, "centres_ct_mm", true);
    const json wj = read_json_file(*w_path);
    Fields f(wj, "", *w_path);
    const auto w = point_list(f.required("points_w_mm"), *w_path, "points_w_mm", true);
    std::vector<std::optional<Vec3>> targets_w, targets_ct;
    if (const json* t = f.optional("targets_w_mm"))
      targets_w = point_list(*t, *w_path, "targets_w_mm", false);
    if (const json* t = f.optional("targets_ct_mm")) {
      targets_ct = point_list(*t, *w_path, "targets_ct_mm", false);
      if (targets_ct.size() != targets_w.size())
        f.error_at("targets_ct_mm", "must have one point per targets_w_mm (" +
                                        std::to_string(targets_w.size()) + "), got " +
                                        std::to_string(targets_ct.size()));
    }
    f.finish();
    if (ct.size() != w.size())
      fail(*w_path, "points_w_mm: " + std::to_string(w.size()) + " points for the " +
                        std::to_string(ct.size()) + " centres of " + *ct_path +
                        " (matched by index; null for one not measured)");
    std::vector<Vec3> a, b;
    std::vector<size_t> used;
    for (size_t n = 0; n < ct.size(); ++n)
      if (ct[n] && w[n]) b.push_back(*ct[n]), a.push_back(*w[n]), used.push_back(n);
    if (used.size() < 3)
      fail(*w_path, "points_w_mm: " + std::to_string(used.size()) +
                        " fiducials measured in both frames; the registration needs 3 (not collinear)");
    const calib::FiducialRegistration reg = calib::register_fiducials(b, a, *w_path + ": points_w_mm");
    json residuals = json::array();
    for (size_t k = 0; k < used.size(); ++k)
      residuals.push_back({{"index", used[k]},
                           {"residual_ct_mm", vec_json(reg.residual_ct_mm[k])},
                           {"residual_mm", reg.residual_ct_mm[k].norm()}});
    json targets = json::array();
    for (size_t k = 0; k < targets_w.size(); ++k) {
      const Vec3 p_ct = reg.T_ct_w * *targets_w[k];
      json t{{"target_w_mm", vec_json(*targets_w[k])},
             {"target_ct_mm", vec_json(p_ct)},
             {"expected_tre_mm", reg.expected_tre_mm(*targets_w[k])}};
      if (!targets_ct.empty()) t["tre_mm"] = (p_ct - *targets_ct[k]).norm();
      targets.push_back(t);
    }
    const json result{{"T_ct_w", mat_json(reg.T_ct_w.matrix())},
                      {"T_w_ct", mat_json(reg.T_ct_w.inverse().matrix())},
                      {"pose", registration::pose_to_json(pose_of(reg.T_ct_w))},
                      {"fre_mm", reg.fre_mm},
                      {"max_mm", reg.max_mm},
                      {"fle_mm", reg.fle_mm},
                      {"fiducials_used", used.size()},
                      {"residuals", residuals},
                      {"targets", targets}};
    write_json(*out, result);
    if (!common.quiet)
      std::fprintf(stderr, "FRE %.4f mm (max %.4f mm) over %zu fiducials\n", reg.fre_mm, reg.max_mm,
                   used.size());
    std::printf("wrote %s\n", out->c_str());
  });
}

// ---------------------------------------------------------------------------------
// calib bench-fiducials: the figures of docs/calibration-fiducials.md
// ---------------------------------------------------------------------------------

std::string f4(double x) {
  char buf[32];
  std::snprintf(buf, sizeof buf, "%.4f", x);
  return buf;
}

// Centre-of-mass error of a voxelised sphere against voxel size, direction and offset.
std::string bench_com(const std::filesystem::path& dir, int trials, std::mt19937_64& rng) {
  struct Grid {
    std::string label;
    Vec3 spacing;
    Mat3 direction;
  };
  const Mat3 oblique = rotation_euler_deg(17, -23, 31);
  const std::vector<Grid> grids = {{"0.5 x 0.5 x 0.5", Vec3(0.5, 0.5, 0.5), Mat3::Identity()},
                                   {"1 x 1 x 1", Vec3(1, 1, 1), Mat3::Identity()},
                                   {"1 x 1 x 1 oblique", Vec3(1, 1, 1), oblique},
                                   {"2 x 2 x 2", Vec3(2, 2, 2), Mat3::Identity()},
                                   {"0.7 x 0.7 x 3", Vec3(0.7, 0.7, 3), Mat3::Identity()},
                                   {"0.7 x 0.7 x 3 oblique", Vec3(0.7, 0.7, 3), oblique}};
  const double R = 5.0;                             // the seed's 1 cm aluminium spheres
  const double bg = 40, inside = 2500, noise = 20;  // HU: soft tissue, aluminium, CT noise
  std::string md =
      "| voxels (mm) | offset | above-background | above-background, noise 20 HU | intensity "
      "(eq. 7.1 as written), c0 = half max |\n| --- | --- | --- | --- | --- |\n";
  std::string csv = "grid,offset,above_background_mm,above_background_noise_mm,intensity_mm\n";
  std::uniform_real_distribution<double> u(-0.5, 0.5);
  std::normal_distribution<double> g(0, noise);
  for (const Grid& grid : grids) {
    const Mat3 A = grid.direction * grid.spacing.asDiagonal();
    const int64_t n = static_cast<int64_t>(std::ceil(4 * R / grid.spacing.minCoeff())) + 8;
    const std::array<int64_t, 3> dims{n, n, static_cast<int64_t>(std::ceil(4 * R / grid.spacing.z())) + 8};
    const Vec3 mid(0.5 * (dims[0] - 1), 0.5 * (dims[1] - 1), 0.5 * (dims[2] - 1));
    const Vec3 origin = Vec3(-20, 10, 300) - A * mid;
    for (const std::string offset : {"voxel centre", "voxel corner", "random (max)"}) {
      double worst[3] = {0, 0, 0};
      const int reps = offset == "random (max)" ? trials : 1;
      for (int rep = 0; rep < reps; ++rep) {
        Vec3 off = offset == "voxel centre"   ? Vec3(0, 0, 0)
                   : offset == "voxel corner" ? Vec3(0.5, 0.5, 0.5)
                                              : Vec3(u(rng), u(rng), u(rng));
        const Vec3 c = origin + A * (mid + off);
        Volume vol = calib::voxelise_sphere(dims, grid.spacing, grid.direction, origin, c, R, inside, bg, 16);
        Volume noisy = vol;
        for (float& v : noisy.data) v = static_cast<float>(v + g(rng));
        const Vec3 start = c + Vec3(1.3, -0.8, 1.1);  // the a priori position, ~2 mm off
        calib::FiducialSearch s;
        s.radius_mm = R;
        worst[0] =
            std::max(worst[0], (calib::fiducial_centre(vol, start, s, "bench").centre_ct_mm - c).norm());
        worst[1] =
            std::max(worst[1], (calib::fiducial_centre(noisy, start, s, "bench").centre_ct_mm - c).norm());
        s.weighting = calib::FiducialWeighting::Intensity;
        s.threshold_lo = bg + 0.5 * (inside - bg);
        worst[2] =
            std::max(worst[2], (calib::fiducial_centre(vol, start, s, "bench").centre_ct_mm - c).norm());
      }
      const std::string off_label =
          offset == "random (max)" ? "random (max of " + std::to_string(trials) + ")" : offset;
      md += "| " + grid.label + " | " + off_label + " | " + f4(worst[0]) + " | " + f4(worst[1]) + " | " +
            f4(worst[2]) + " |\n";
      csv +=
          grid.label + "," + off_label + "," + f4(worst[0]) + "," + f4(worst[1]) + "," + f4(worst[2]) + "\n";
    }
  }
  write_file_atomically(dir / "com_error.csv", csv, "CSV");
  write_file_atomically(dir / "com_error.md", md, "Markdown");
  return md;
}

// Two views 90 deg (and 15 deg) apart, pinhole f 1500 mm, 0.4 mm pixels, points within 50 mm of the
// isocentre 1000 mm from each source; Gaussian detection noise per pixel coordinate.
std::string bench_backproject(const std::filesystem::path& dir, int trials, std::mt19937_64& rng) {
  auto view = [](const std::string& name, double angle_deg) {
    const Mat3 R = rotation_euler_deg(0, angle_deg, 0);  // S's z axis towards the isocentre
    Mat4 T = Mat4::Identity();
    T.topLeftCorner<3, 3>() = R;
    T.topRightCorner<3, 1>() = -1000.0 * (R * Vec3::UnitZ());
    return imager_from_pinhole(name, 1500, 204.8, 204.8, 1024, 1024, 0.4, 0.4, T, name);
  };
  // Pixel of a world point: intersect source -> point with the detector plane.
  auto project = [](const Imager& im, const Vec3& p) {
    const Vec3 n = im.u_w.cross(im.v_w);
    const Vec3 d = p - im.source_w_mm;
    const double s = (im.center_w_mm - im.source_w_mm).dot(n) / d.dot(n);
    const Vec3 q = im.source_w_mm + s * d - im.center_w_mm;
    return Vec2(q.dot(im.u_w) / im.du_mm + 0.5 * (im.cols - 1),
                q.dot(im.v_w) / im.dv_mm + 0.5 * (im.rows - 1));
  };
  std::string md =
      "| views | noise (px) | residual RMS (mm) | 3D error RMS (mm) | 3D error max (mm) |\n"
      "| --- | --- | --- | --- | --- |\n";
  std::string csv = "separation_deg,noise_px,residual_rms_mm,error_rms_mm,error_max_mm\n";
  std::vector<Series> series;
  std::uniform_real_distribution<double> u(-50, 50);
  for (double sep : {90.0, 15.0}) {
    const Imager a = view("a", -0.5 * sep), b = view("b", 0.5 * sep);
    Series err{"3D error, views " + f4(sep).substr(0, f4(sep).find('.')) + " deg apart", {}, {}, {}, true};
    Series res{"residual, views " + f4(sep).substr(0, f4(sep).find('.')) + " deg apart", {}, {}, {}, true};
    for (double sigma : {0.0, 0.1, 0.3, 1.0, 3.0}) {
      std::normal_distribution<double> g(0, 1);
      double sr = 0, se = 0, emax = 0;
      for (int k = 0; k < trials; ++k) {
        const Vec3 p(u(rng), u(rng), u(rng));
        Vec2 pa = project(a, p), pb = project(b, p);
        pa += sigma * Vec2(g(rng), g(rng)), pb += sigma * Vec2(g(rng), g(rng));
        const calib::BackProjection bp = calib::back_project(
            {calib::ray_through_pixel(a, pa, "a"), calib::ray_through_pixel(b, pb, "b")}, "bench");
        const double e = (bp.point_w_mm - p).norm();
        sr += bp.residual_mm * bp.residual_mm, se += e * e, emax = std::max(emax, e);
      }
      const double rr = std::sqrt(sr / trials), er = std::sqrt(se / trials);
      md += "| " + f4(sep) + " deg | " + f4(sigma) + " | " + f4(rr) + " | " + f4(er) + " | " + f4(emax) +
            " |\n";
      csv += f4(sep) + "," + f4(sigma) + "," + f4(rr) + "," + f4(er) + "," + f4(emax) + "\n";
      err.x.push_back(sigma), err.y.push_back(er), res.x.push_back(sigma), res.y.push_back(rr);
    }
    series.push_back(err), series.push_back(res);
  }
  write_file_atomically(dir / "backproject_noise.csv", csv, "CSV");
  write_file_atomically(dir / "backproject_noise.md", md, "Markdown");
  write_plot_png(dir / "backproject_noise.png", "two-view back-projection against detection noise",
                 "detection noise (px, per coordinate)", "mm (RMS)", series, true, true);
  return md;
}

// A 150 mm pointer pivoting within a cone of +-30 deg (the seed's 70-100 observations: 80), tracker noise
// on the translation (mm, per axis) and on the rotation (the same noise on the LEDs ~50 mm apart).
std::string bench_pivot(const std::filesystem::path& dir, int trials, std::mt19937_64& rng) {
  const Vec3 tip(3, -2, 150), pivot(100, 50, -1500);
  std::string md =
      "| tracker noise (mm) | tip error RMS (mm) | pivot error RMS (mm) | fit RMS (mm) |\n"
      "| --- | --- | --- | --- |\n";
  std::string csv = "noise_mm,tip_error_rms_mm,pivot_error_rms_mm,fit_rms_mm\n";
  Series tip_s{"tip error", {}, {}, {}, true}, pivot_s{"pivot error", {}, {}, {}, true},
      rms_s{"fit RMS", {}, {}, {}, true};
  std::uniform_real_distribution<double> ang(-30, 30);
  for (double sigma : {0.01, 0.05, 0.1, 0.2, 0.5}) {
    std::normal_distribution<double> g(0, sigma);
    double te = 0, pe = 0, fr = 0;
    for (int k = 0; k < trials; ++k) {
      std::vector<Mat3> R;
      std::vector<Vec3> t;
      for (int i = 0; i < 80; ++i) {
        const Mat3 Ri = rotation_euler_deg(ang(rng), ang(rng), ang(rng));
        const Vec3 ti = pivot - Ri * tip;
        const Vec3 w(g(rng) / 50, g(rng) / 50, g(rng) / 50);  // rotation noise (rad): LED noise / 50 mm
        const Mat3 dR = Eigen::AngleAxisd(w.norm(), w.norm() > 0 ? Vec3(w.normalized()) : Vec3::UnitX())
                            .toRotationMatrix();
        R.push_back(dR * Ri);
        t.push_back(ti + Vec3(g(rng), g(rng), g(rng)));
      }
      const calib::PivotFit fit = calib::pivot_calibration(R, t, "bench");
      te += (fit.tip_mm - tip).squaredNorm(), pe += (fit.pivot_mm - pivot).squaredNorm(),
          fr += fit.rms_mm * fit.rms_mm;
    }
    const double tr = std::sqrt(te / trials), prr = std::sqrt(pe / trials), frr = std::sqrt(fr / trials);
    md += "| " + f4(sigma) + " | " + f4(tr) + " | " + f4(prr) + " | " + f4(frr) + " |\n";
    csv += f4(sigma) + "," + f4(tr) + "," + f4(prr) + "," + f4(frr) + "\n";
    tip_s.x.push_back(sigma), tip_s.y.push_back(tr), pivot_s.x.push_back(sigma), pivot_s.y.push_back(prr);
    rms_s.x.push_back(sigma), rms_s.y.push_back(frr);
  }
  write_file_atomically(dir / "pivot_noise.csv", csv, "CSV");
  write_file_atomically(dir / "pivot_noise.md", md, "Markdown");
  write_plot_png(dir / "pivot_noise.png", "pivot calibration (80 poses, +-30 deg) against tracker noise",
                 "tracker noise (mm, per axis)", "mm (RMS)", {tip_s, pivot_s, rms_s}, true, true);
  return md;
}

// Spheres (5 mm radius, 2500 HU) blended into a real CT at random places inside it, found from a priori
// positions up to 2 mm off: accuracy over real anatomy, and the speed on the real volume.
std::string bench_real_ct(const std::string& file, int count, std::mt19937_64& rng) {
  auto t0 = std::chrono::steady_clock::now();
  const Volume ct = read_volume(file);
  const double read_s = seconds_since(t0);
  const double R = 5.0;
  const Mat3 A = ct.direction * ct.spacing_mm.asDiagonal();
  std::vector<double> errors;
  double find_s = 0;
  int refused = 0;
  std::uniform_real_distribution<double> u(0, 1), off(-2 / std::sqrt(3.0), 2 / std::sqrt(3.0));
  for (int n = 0; n < count; ++n) {
    // Inside the middle 60 % of the grid (in the body, next to bone and air alike).
    Vec3 ijk;
    for (int a = 0; a < 3; ++a) ijk(a) = (0.2 + 0.6 * u(rng)) * double(ct.dims[a] - 1);
    const Vec3 c = ct.origin_mm + A * ijk;
    const Volume f =
        calib::voxelise_sphere(ct.dims, ct.spacing_mm, ct.direction, ct.origin_mm, c, R, 1, 0, 8);
    Volume v = ct;
    for (size_t k = 0; k < v.data.size(); ++k)
      if (f.data[k] > 0) v.data[k] = (1 - f.data[k]) * v.data[k] + f.data[k] * 2500.0f;
    calib::FiducialSearch s;
    s.radius_mm = R;
    t0 = std::chrono::steady_clock::now();
    try {
      const calib::FiducialCentre fc =
          calib::fiducial_centre(v, c + Vec3(off(rng), off(rng), off(rng)), s, "bench");
      errors.push_back((fc.centre_ct_mm - c).norm());
    } catch (const Error& e) {
      ++refused;
      std::fprintf(stderr, "%s: sphere at [%.1f, %.1f, %.1f] mm refused: %s\n", file.c_str(), c.x(), c.y(),
                   c.z(), e.what());
    }
    find_s += seconds_since(t0);
  }
  std::sort(errors.begin(), errors.end());
  const double med = errors.empty() ? NAN : errors[errors.size() / 2],
               mx = errors.empty() ? NAN : errors.back();
  char line[512];
  std::snprintf(line, sizeof line, "| %s | %.3g x %.3g x %.3g | %.2f | %.2f | %d | %.4f | %.4f | %d |\n",
                std::filesystem::path(file).filename().string().c_str(), ct.spacing_mm.x(), ct.spacing_mm.y(),
                ct.spacing_mm.z(), read_s, 1e3 * find_s / count, count, med, mx, refused);
  return line;
}

void add_bench(CLI::App* calib, Common& common) {
  auto* cmd = calib->add_subcommand(
      "bench-fiducials", "measure the fiducial tools on synthetic truths (tables, CSV and PNG plots)");
  auto dir = std::make_shared<std::string>();
  auto trials = std::make_shared<int>(50);
  auto seed = std::make_shared<uint64_t>(1);
  cmd->add_option("--out,-o", *dir, "output folder (must exist)")->required();
  cmd->add_option("--trials", *trials, "random trials per row (default 50)")->check(CLI::Range(1, 100000));
  cmd->add_option("--seed", *seed, "random seed (default 1)");
  auto cts = std::make_shared<std::vector<std::string>>();
  cmd->add_option("--ct", *cts,
                  "real CT volumes to blend synthetic spheres into (accuracy over anatomy, speed)");
  cmd->callback([&common, dir, trials, seed, cts] {
    const auto guard = apply_common(common);
    if (!std::filesystem::is_directory(*dir)) fail(*dir, "--out: not a folder");
    std::mt19937_64 rng(*seed);
    auto t0 = std::chrono::steady_clock::now();
    std::string report =
        "## Centre of mass: error (mm) of a 5 mm radius sphere\n\n" + bench_com(*dir, *trials, rng);
    report += "\n(" + f4(seconds_since(t0)) + " s)\n\n## Two-view back-projection\n\n";
    t0 = std::chrono::steady_clock::now();
    report += bench_backproject(*dir, 20 * *trials, rng);
    report += "\n(" + f4(seconds_since(t0)) + " s)\n\n## Pivot calibration\n\n";
    t0 = std::chrono::steady_clock::now();
    report += bench_pivot(*dir, *trials, rng);
    report += "\n(" + f4(seconds_since(t0)) + " s)\n";
    if (!cts->empty()) {
      report +=
          "\n## Spheres blended into real CTs (5 mm radius, 2500 HU, start up to 2 mm off)\n\n"
          "| CT | voxels (mm) | read (s) | per fiducial (ms) | spheres | error median (mm) | error max (mm) "
          "| "
          "refused |\n| --- | --- | --- | --- | --- | --- | --- | --- |\n";
      for (const std::string& f : *cts) report += bench_real_ct(f, *trials, rng);
    }
    write_file_atomically(std::filesystem::path(*dir) / "report.md", report, "Markdown");
    if (!common.quiet) std::fprintf(stderr, "%s", report.c_str());
    std::printf("wrote %s\n", (std::filesystem::path(*dir) / "report.md").string().c_str());
  });
}

}  // namespace

void add_calib_fiducials_commands(CLI::App* calib, Common& common) {
  add_pivot(calib, common);
  add_fiducials(calib, common);
  add_backproject(calib, common);
  add_fiducial_registration(calib, common);
  add_bench(calib, common);
}

}  // namespace drrlab::cli
