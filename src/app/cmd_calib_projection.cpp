// drrlab calib projection, projection-synth, digitize, bench-projection: 3D<->2D calibration of pinhole
// imagers (../shared/calib-v1.md "3D<->2D", seed eq. 6.11-6.15, 6.36-6.41; calib/projection.h).
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>

#include "app/bench/plot.h"
#include "app/calib_commands.h"
#include "calib/projection.h"
#include "core/atomic_file.h"
#include "core/error.h"
#include "core/scene.h"
#include "core/strict_json.h"

namespace drrlab::cli {

namespace {

using nlohmann::json;
namespace fs = std::filesystem;

json read_json(const fs::path& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) fail(path.string(), "cannot open");
  try {
    return json::parse(in);
  } catch (const json::exception& e) {
    std::string what = e.what();
    for (auto& c : what)
      if (c == '\n') c = ' ';
    fail(path.string(), std::string("not valid JSON: ") + what);
  }
}

std::vector<Vec3> named_target(const std::string& name) {
  if (name == "target58") return calib::target58_fiducials_mm();
  if (name == "cube18") return calib::cube18_fiducials_mm();
  fail("--target", "unknown target \"" + name + "\" (target58, cube18)");
}

// The imagers of a scene file or of an IMAGERS.json ({"imagers": [...]}, other keys ignored), each in the
// pinhole form. Read through the scene parser, so every form and check of scene-v1 applies.
std::vector<calib::PinholeImager> read_imagers(const fs::path& path) {
  const json j = read_json(path);
  Scene scene;
  if (j.is_object() && j.contains("scene")) {
    scene = parse_scene(j, path);
  } else {
    if (!j.is_object() || !j.contains("imagers")) fail(path.string(), "imagers: missing required field");
    json wrapped = {{"scene", "drrlab-1"},
                    {"volume", {{"phantom", "shepp-logan-modified"}}},
                    {"imagers", j.at("imagers")},
                    {"poses", json::array({{{"parameterization", "euler"}, {"values", {0, 0, 0, 0, 0, 0}}}})},
                    {"render", {{"method", "analytic"}}},
                    {"output", {{"path", "unused.exr"}}}};
    scene = parse_scene(wrapped, path);
  }
  std::vector<calib::PinholeImager> out;
  for (size_t k = 0; k < scene.imagers.size(); ++k)
    out.push_back(
        calib::pinhole_from_imager(scene.imagers[k], path.string() + ": imagers[" + std::to_string(k) + "]"));
  return out;
}

json truth_json(const std::vector<calib::PinholeImager>& imagers) {
  json ims = json::array();
  for (const auto& im : imagers) ims.push_back(calib::pinhole_to_json(im));
  json j = {{"imagers", ims}};
  j["S0_T_S1"] = imagers.size() >= 2
                     ? calib::mat4_to_json(calib::relative_pose(imagers[0].T_w_s, imagers[1].T_w_s))
                     : json(nullptr);
  return j;
}

std::string g4(double v) {
  char b[32];
  std::snprintf(b, sizeof b, "%.4g", v);
  return b;
}

void add_projection(CLI::App* calib, Common& common) {
  auto* cmd = calib->add_subcommand("projection",
                                    "pinhole imagers (f, r0, s0, T_w_s) from fiducials seen on "
                                    "them (eq. 6.11-6.15): DLT start, Nelder-Mead, Levenberg-Marquardt");
  auto in = std::make_shared<std::string>();
  auto out = std::make_shared<std::string>();
  auto no_refine = std::make_shared<bool>(false);
  auto no_opencv = std::make_shared<bool>(false);
  cmd->add_option("target", *in,
                  "TARGET.json: {\"fiducials_mm\": [[x, y, z], ...], \"imagers\": [{\"name\", \"detector\": "
                  "{\"pixels\", \"spacing\"}, \"points_mm\" (or \"points_px\"): [[r, s] | null, ...]}]}")
      ->required();
  cmd->add_option("--out,-o", *out,
                  "IMAGERS.json: {\"imagers\": [scene-v1 pinhole imagers], \"rms_mm\", "
                  "\"S0_T_S1\", \"report\"}")
      ->required();
  cmd->add_flag("--no-refine", *no_refine,
                "stop after Nelder-Mead (the seed's method), no Levenberg-Marquardt");
  cmd->add_flag("--no-opencv", *no_opencv, "skip the OpenCV cross-check");
  cmd->footer(
      "The world frame of the imagers is the target's: paste \"imagers\" into a scene whose volume is "
      "the target. Exit 1 on bad input (one line naming the file and field; no output file).");
  cmd->callback([&common, in, out, no_refine, no_opencv] {
    const auto guard = apply_common(common);
    check_output_folder(*out);
    const calib::ProjectionTarget target = calib::target_from_json(read_json(*in), *in);
    calib::ProjectionOptions options;
    options.refine = !*no_refine;
    options.opencv_check = !*no_opencv;
    const auto t0 = std::chrono::steady_clock::now();
    const calib::ProjectionCalibration c = calib::calibrate_projection(target, options, *in);
    const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    json j = calib::calibration_to_json(c);
    j["seconds"] = seconds;
    write_file_atomically(*out, j.dump(2) + "\n", "--out");
    if (!common.quiet) {
      for (const auto& f : c.imagers) {
        std::fprintf(stderr,
                     "%s: %d points, rms %.4g mm (max %.4g), f %.6g mm, r0 %.6g mm, s0 %.6g mm "
                     "(sigma %.2g, %.2g, %.2g)",
                     f.imager.name.c_str(), f.points_used, f.rms_mm, f.max_mm, f.imager.f_mm, f.imager.r0_mm,
                     f.imager.s0_mm, f.sigma_f_mm, f.sigma_r0_mm, f.sigma_s0_mm);
        if (f.opencv.done)
          std::fprintf(stderr, "; OpenCV solvePnP source %.2g mm, calibrateCamera df %.2g mm\n",
                       f.opencv.pnp_source_mm, f.opencv.cc_df_mm);
        else
          std::fprintf(stderr, "; OpenCV: %s\n", f.opencv.skipped.c_str());
      }
      std::fprintf(stderr, "%.3f s\n", seconds);
    }
    std::printf("wrote %s\n", out->c_str());
  });
}

void add_synth(CLI::App* calib, Common& common) {
  auto* cmd = calib->add_subcommand(
      "projection-synth",
      "a synthetic TARGET.json: known imagers' images of a target's fiducials, with noise");
  struct Args {
    std::string target = "target58", imagers, out, truth;
    double noise_mm = 0;
    uint64_t seed = 1;
  };
  auto a = std::make_shared<Args>();
  cmd->add_option("--target", a->target,
                  "target58 (the seed's 58-ball box, default) or cube18 (the film cube)");
  cmd->add_option(
      "--imagers", a->imagers,
      "a scene or IMAGERS.json whose imagers see the target (default: two imagers 90 deg apart, 1 m "
      "source to detector, 440 x 440 pixels of 1 mm)");
  cmd->add_option("--noise-mm", a->noise_mm,
                  "Gaussian detection noise on r and on s (mm, standard deviation)")
      ->check(CLI::Range(0.0, 1e3));
  cmd->add_option("--seed", a->seed, "noise seed (default 1)");
  cmd->add_option("--out,-o", a->out, "TARGET.json")->required();
  cmd->add_option("--truth", a->truth, "also write the true imagers (IMAGERS.json form)");
  cmd->callback([&common, a] {
    const auto guard = apply_common(common);
    check_output_folder(a->out);
    if (!a->truth.empty()) check_output_folder(a->truth);
    const auto fiducials = named_target(a->target);
    const auto imagers = a->imagers.empty() ? calib::synthetic_imagers() : read_imagers(a->imagers);
    const calib::ProjectionTarget t =
        calib::synthesize_target(fiducials, imagers, a->noise_mm, a->seed, "synthesize");
    const std::string text = calib::target_to_json(t).dump(2) + "\n";
    if (a->truth.empty()) {
      write_file_atomically(a->out, text, "--out");
    } else {  // both files or neither
      AtomicFile target_file(a->out, "--out"), truth_file(a->truth, "--truth");
      target_file.write(text);
      truth_file.write(truth_json(imagers).dump(2) + "\n");
      target_file.close();
      truth_file.close();
      target_file.rename();
      truth_file.rename();
    }
    std::printf("wrote %s\n", a->out.c_str());
  });
}

void add_digitize(CLI::App* calib, Common& common) {
  auto* cmd = calib->add_subcommand(
      "digitize",
      "the pinhole imager of a digitized film (eq. 6.36-6.40): film imagers composed with a scanner");
  struct Args {
    std::string in, out;
    double theta_deg = 0;
    std::vector<double> offset_mm{0, 0}, pitch_mm{25.4 / 72, 25.4 / 72};
    std::vector<int> pixels;
  };
  auto a = std::make_shared<Args>();
  cmd->add_option("film", a->in, "a scene or IMAGERS.json whose imagers are the films (their (R, S) in mm)")
      ->required();
  cmd->add_option("--theta-deg", a->theta_deg, "the film's rotation on the scanner (deg)");
  cmd->add_option("--offset-mm", a->offset_mm, "u0 v0 (mm)")->expected(2);
  cmd->add_option("--pitch-mm", a->pitch_mm, "pu pv: mm per pixel of the scan (default 72 dpi)")->expected(2);
  cmd->add_option("--pixels", a->pixels, "columns rows of the scanned image")->expected(2)->required();
  cmd->add_option("--out,-o", a->out, "IMAGERS.json of the scanned images")->required();
  cmd->callback([&common, a] {
    const auto guard = apply_common(common);
    check_output_folder(a->out);
    calib::Digitizer d;
    d.theta_deg = a->theta_deg;
    d.offset_mm = Eigen::Vector2d(a->offset_mm[0], a->offset_mm[1]);
    d.pitch_u_mm = a->pitch_mm[0], d.pitch_v_mm = a->pitch_mm[1];
    d.validate("--theta-deg/--offset-mm/--pitch-mm");
    std::vector<calib::PinholeImager> out;
    for (const auto& film : read_imagers(a->in))
      out.push_back(calib::compose_film_digitizer(film, d, a->pixels[0], a->pixels[1], "--pixels"));
    write_file_atomically(a->out, truth_json(out).dump(2) + "\n", "--out");
    std::printf("wrote %s\n", a->out.c_str());
  });
}

// The noise sweep: recovery error against detection noise, both targets, `trials` noise draws each.
void add_bench(CLI::App* calib, Common& common) {
  auto* cmd = calib->add_subcommand(
      "bench-projection", "recovery error of calib projection against detection noise (CSV, Markdown, PNG)");
  struct Args {
    std::string dir;
    int trials = 20;
    std::vector<double> noise_mm{0, 0.01, 0.03, 0.1, 0.3, 1.0};
  };
  auto a = std::make_shared<Args>();
  cmd->add_option("--out,-o", a->dir, "output folder (must exist)")->required();
  cmd->add_option("--trials", a->trials, "noise draws per row (default 20)")->check(CLI::Range(1, 100000));
  cmd->add_option("--noise-mm", a->noise_mm, "noise levels (mm, per coordinate)")->expected(1, 64);
  cmd->callback([&common, a] {
    const auto guard = apply_common(common);
    const fs::path dir(a->dir);
    if (!fs::is_directory(dir)) fail("--out", dir.string() + " is not a folder");
    for (double s : a->noise_mm)
      if (!(s >= 0) || !std::isfinite(s)) fail("--noise-mm", "noise levels must be finite and >= 0");
    const auto truth = calib::synthetic_imagers();
    std::string csv =
        "target,noise_mm,trials,rms_mm,expected_rms_mm,f_mm,r0_mm,s0_mm,source_mm,rotation_deg,image_mm,"
        "S0_T_S1_mm,S0_T_S1_deg,sigma_f_mm,opencv_pnp_source_mm,opencv_cc_df_mm,seconds\n";
    std::string md =
        "| target | noise (mm) | residual RMS (mm) | expected | f (mm) | r0, s0 (mm) | source (mm) | "
        "rotation (deg) | image (mm) | S0_T_S1 (mm, deg) | OpenCV df (mm) | s per imager |\n"
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n";
    std::vector<Series> series;
    for (const std::string target : {"target58", "cube18"}) {
      const auto fid = named_target(target);
      const std::string tag = target == "target58" ? "58" : "18";  // the legend's width is fixed
      Series sf{tag + ": f (mm)", {}, {}, {}, true}, ssrc{tag + ": source (mm)", {}, {}, {}, true},
          simg{tag + ": image (mm)", {}, {}, {}, true}, srot{tag + ": rotation (deg)", {}, {}, {}, true},
          srel{tag + ": S0_T_S1 (mm)", {}, {}, {}, true};
      for (double sigma : a->noise_mm) {
        // RMS over trials and the two imagers.
        std::map<std::string, double> acc;
        int used = 0;
        double expected = 0;
        for (int k = 0; k < a->trials; ++k) {
          const calib::ProjectionTarget t =
              calib::synthesize_target(fid, truth, sigma, 1000003ull * (k + 1) + 17, "bench");
          const auto t0 = std::chrono::steady_clock::now();
          const calib::ProjectionCalibration c = calib::calibrate_projection(t, {}, "bench");
          acc["seconds"] += std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() / 2;
          for (size_t v = 0; v < 2; ++v) {
            const auto& f = c.imagers[v];
            const calib::RecoveryError e = calib::recovery_error(truth[v], f.imager, fid);
            auto add = [&](const char* key, double x) { acc[key] += x * x; };
            add("rms", f.rms_mm), add("f", e.f_mm), add("r0", e.r0_mm), add("s0", e.s0_mm);
            add("source", e.source_mm), add("rot", e.rotation_deg), add("image", e.image_mm);
            add("sigma_f", f.sigma_f_mm), add("pnp", f.opencv.pnp_source_mm), add("cc", f.opencv.cc_df_mm);
            const double n = f.points_used;
            expected += sigma * sigma * 2 * (2 * n - 9) / (2 * n);
            ++used;
          }
          const Mat4 Tt = calib::relative_pose(truth[0].T_w_s, truth[1].T_w_s), Te = *c.S0_T_S1;
          acc["rel_mm"] += (Te.topRightCorner<3, 1>() - Tt.topRightCorner<3, 1>()).squaredNorm();
          const double ang =
              Eigen::AngleAxisd(Mat3(Tt.topLeftCorner<3, 3>().transpose() * Te.topLeftCorner<3, 3>()))
                  .angle() *
              180.0 / kPi;
          acc["rel_deg"] += ang * ang;
        }
        auto rms = [&](const char* key) { return std::sqrt(acc[key] / used); };
        auto rms_trials = [&](const char* key) { return std::sqrt(acc[key] / a->trials); };
        const double secs = acc["seconds"] / a->trials, exp_rms = std::sqrt(expected / used);
        const double pp = std::hypot(rms("r0"), rms("s0"));
        csv += target + "," + g4(sigma) + "," + std::to_string(a->trials) + "," + g4(rms("rms")) + "," +
               g4(exp_rms) + "," + g4(rms("f")) + "," + g4(rms("r0")) + "," + g4(rms("s0")) + "," +
               g4(rms("source")) + "," + g4(rms("rot")) + "," + g4(rms("image")) + "," +
               g4(rms_trials("rel_mm")) + "," + g4(rms_trials("rel_deg")) + "," + g4(rms("sigma_f")) + "," +
               g4(rms("pnp")) + "," + g4(rms("cc")) + "," + g4(secs) + "\n";
        md += "| " + target + " | " + g4(sigma) + " | " + g4(rms("rms")) + " | " + g4(exp_rms) + " | " +
              g4(rms("f")) + " | " + g4(pp) + " | " + g4(rms("source")) + " | " + g4(rms("rot")) + " | " +
              g4(rms("image")) + " | " + g4(rms_trials("rel_mm")) + ", " + g4(rms_trials("rel_deg")) + " | " +
              g4(rms("cc")) + " | " + g4(secs) + " |\n";
        sf.x.push_back(sigma), sf.y.push_back(rms("f"));
        ssrc.x.push_back(sigma), ssrc.y.push_back(rms("source"));
        simg.x.push_back(sigma), simg.y.push_back(rms("image"));
        srot.x.push_back(sigma), srot.y.push_back(rms("rot"));
        srel.x.push_back(sigma), srel.y.push_back(rms_trials("rel_mm"));
        if (!common.quiet)
          std::fprintf(stderr, "%s noise %g mm: f error %.3g mm\n", target.c_str(), sigma, rms("f"));
      }
      for (Series* s : {&sf, &ssrc, &srel, &srot, &simg}) series.push_back(*s);
    }
    write_file_atomically(dir / "projection_noise.csv", csv, "CSV");
    write_file_atomically(dir / "projection_noise.md", md, "Markdown");
    write_plot_png(
        dir / "projection_noise.png",
        "calib projection: recovery error (RMS of " + std::to_string(a->trials) + " draws x 2 imagers)",
        "detection noise (mm, per coordinate); 58: target58, 18: cube18", "error (mm or deg)", series, true,
        true);
    std::printf("%s", md.c_str());
  });
}

}  // namespace

void add_calib_projection_commands(CLI::App* calib, Common& common) {
  add_projection(calib, common);
  add_synth(calib, common);
  add_digitize(calib, common);
  add_bench(calib, common);
}

}  // namespace drrlab::cli
