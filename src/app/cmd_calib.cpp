// drrlab calib: imager calibration (../shared/calib-v1.md, seed chapter 6, appendix B, 7.2.1).
#include "app/calib_commands.h"

namespace drrlab::cli {

void add_calib_command(CLI::App& app, Common& common) {
  CLI::App* calib = app.add_subcommand(
      "calib", "imager calibration: distortion, projection, intensity, pointer pivot, fiducials, targets");
  calib->require_subcommand(1);
  CLI::App* render_target =
      calib->add_subcommand("render-target", "render a calibration target's images with known parameters");
  render_target->require_subcommand(1);
  add_calib_distortion_commands(calib, common);
  add_calib_projection_commands(calib, common);
  add_calib_intensity_commands(calib, render_target, common);
  add_calib_fiducials_commands(calib, common);
  add_calib_detect_commands(calib, render_target, common);
}

}  // namespace drrlab::cli
