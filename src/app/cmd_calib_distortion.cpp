// drrlab calib distortion | map: 2D<->2D calibration (../shared/calib-v1.md, seed eq. 6.1-6.7).
#include <cmath>
#include <cstdio>
#include <filesystem>

#include "app/calib_commands.h"
#include "calib/distortion.h"
#include "core/atomic_file.h"
#include "core/error.h"
#include "core/image.h"
#include "core/strict_json.h"

namespace drrlab::cli {

using nlohmann::json;

namespace {

// MODEL.json: the contract's fields (others ignored).
Distortion read_model(const std::string& file) {
  return strict_json::distortion_from_json(strict_json::read_json_file(file), file, "", true);
}

void write_json(const std::string& path, const json& j) {
  check_output_folder(path);
  write_file_atomically(path, j.dump(2) + "\n", "--out");
}

}  // namespace

void add_calib_distortion_commands(CLI::App* calib, Common& common) {
  {
    auto* cmd = calib->add_subcommand(
        "distortion",
        "fit the radial distortion and homography of an imager (eq. 6.1-6.7) to a plate's points");
    auto points = std::make_shared<std::string>();
    auto out = std::make_shared<std::string>();
    auto opts = std::make_shared<calib::DistortionFitOptions>();
    auto no_refine = std::make_shared<bool>(false);
    cmd->add_option("points", *points, "POINTS.json: plate_mm and image_px (null: not found)")->required();
    cmd->add_option("--out,-o", *out, "MODEL.json")->required();
    cmd->add_option("--outlier-sigmas", opts->outlier_sigmas,
                    "outlier threshold in robust sigmas (default 5)")
        ->check(CLI::PositiveNumber);
    cmd->add_option("--outlier-floor-mm", opts->outlier_floor_mm,
                    "never reject a point whose residual is below this (default 0.001 mm)")
        ->check(CLI::NonNegativeNumber);
    cmd->add_flag("--no-refine", *no_refine, "the seed's Nelder-Mead fit only (no Levenberg-Marquardt)");
    cmd->footer(
        "Nelder-Mead over (kappa, u0, v0) with the homography solved linearly inside, then "
        "Levenberg-Marquardt "
        "over all 11 parameters; outliers are removed one at a time and listed. MODEL.json's kappa, "
        "center_px "
        "and H can be given as a scene imager's \"distortion\" (or its path).");
    cmd->callback([&common, points, out, opts, no_refine] {
      const auto guard = apply_common(common);
      const calib::DistortionPoints pts =
          calib::parse_distortion_points(strict_json::read_json_file(*points), *points);
      opts->refine = !*no_refine;
      check_output_folder(*out);
      const calib::DistortionFit fit = calib::fit_distortion(pts, *opts, *points);
      write_json(*out, calib::distortion_fit_json(fit, pts));
      if (!common.quiet) {
        std::fprintf(stderr, "%d points used, %zu missing, %zu rejected; rms %.4g mm, max %.4g mm (%.3f s)\n",
                     fit.points_used, fit.missing.size(), fit.outliers.size(), fit.rms_mm, fit.max_mm,
                     fit.seconds);
        for (int i : fit.outliers)
          std::fprintf(stderr, "  rejected image_px[%d]: residual %.4g mm > %.4g mm\n", i,
                       *fit.residual_mm[i], fit.outlier_threshold_mm);
      }
      std::printf("wrote %s\n", out->c_str());
    });
  }
  {
    auto* cmd = calib->add_subcommand(
        "map", "map image pixels to plate mm through a distortion model (or back), or correct an image");
    auto model = std::make_shared<std::string>();
    auto points = std::make_shared<std::string>();
    auto image = std::make_shared<std::string>();
    auto out = std::make_shared<std::string>();
    auto inverse = std::make_shared<bool>(false);
    auto pitch = std::make_shared<double>(0.0);
    cmd->add_option("model", *model, "MODEL.json (from calib distortion)")->required();
    cmd->add_option("--points", *points, "IN.json with image_px (or plate_mm with --inverse)");
    cmd->add_option("--image", *image, "an EXR image to correct: resampled onto the plate's mm grid");
    cmd->add_option("--out,-o", *out, "OUT.json (with --points) or OUT.exr (with --image)")->required();
    cmd->add_flag("--inverse", *inverse, "plate_mm -> image_px (Newton on eq. 6.4 with a closed-form check)");
    cmd->add_option("--pitch-mm", *pitch,
                    "the corrected image's pixel pitch (default: the model's at the centre)")
        ->check(CLI::PositiveNumber);
    cmd->footer(
        "With --points: OUT.json has both arrays (null stays null). --inverse fails, naming the point, "
        "outside the "
        "region where eq. 6.4 is invertible. With --image: every part and channel is resampled by cv::remap "
        "(bilinear) onto the plate region the image sees; channel \"inside\" marks the plate pixels it "
        "covers.");
    cmd->callback([&common, model, points, image, out, inverse, pitch] {
      const auto guard = apply_common(common);
      if (points->empty() == image->empty()) fail("calib map", "give exactly one of --points and --image");
      const Distortion m = read_model(*model);
      if (!points->empty()) {
        const json in = strict_json::read_json_file(*points);
        if (!in.is_object()) fail(*points, "must be a JSON object");
        const std::string from = *inverse ? "plate_mm" : "image_px", to = *inverse ? "image_px" : "plate_mm";
        if (!in.contains(from)) fail(*points, from + ": missing required field");
        const json& a = in.at(from);
        if (!a.is_array()) fail(*points, from + ": must be an array of pairs or null");
        json res = json::array();
        for (size_t i = 0; i < a.size(); ++i) {
          if (a[i].is_null()) {
            res.push_back(nullptr);
            continue;
          }
          const std::string path = from + "[" + std::to_string(i) + "]";
          const auto v = strict_json::numbers(a[i], *points, path, 2);
          const Eigen::Vector2d p(v[0], v[1]);
          const Eigen::Vector2d q =
              *inverse ? m.image_px(p, *points + ": " + path) : m.plate_mm(p.x(), p.y());
          if (!q.allFinite()) fail(*points, path + ": maps to infinity through H");
          res.push_back({q.x(), q.y()});
        }
        json o = in;
        o[to] = res;
        write_json(*out, o);
      } else {
        std::vector<ExrPart> parts = read_exr(*image);
        for (ExrPart& part : parts) {
          m.validate(part.image.width, part.image.height, *model);
          calib::PlateGridSpec g = calib::default_plate_grid(m, part.image.width, part.image.height);
          if (*pitch > 0) {
            g.cols = static_cast<int>(std::ceil(g.cols * g.pitch_mm / *pitch));
            g.rows = static_cast<int>(std::ceil(g.rows * g.pitch_mm / *pitch));
            g.pitch_mm = *pitch;
          }
          part.image = calib::correct_image(part.image, m, g, *image);
          part.attributes["drrlab.plate_origin_mm"] =
              std::to_string(g.r0_mm) + " " + std::to_string(g.s0_mm);  // plate mm of pixel (0, 0)'s corner
          part.attributes["drrlab.plate_pitch_mm"] = std::to_string(g.pitch_mm);
        }
        check_output_folder(*out);
        write_exr(*out, parts);
      }
      std::printf("wrote %s\n", out->c_str());
    });
  }
}

}  // namespace drrlab::cli
