// drrlab calib: the calibration commands (../shared/calib-v1.md). cmd_calib.cpp makes the `calib`
// command and its `render-target` group; each file below adds its own subcommands.
#pragma once

#include "app/commands.h"

namespace drrlab::cli {

// cmd_calib_distortion.cpp: calib distortion, calib map (2D<->2D, eq. 6.1-6.7)
void add_calib_distortion_commands(CLI::App* calib, Common& common);
// cmd_calib_projection.cpp: calib projection (3D<->2D, eq. 6.8-6.15, 6.36-6.41)
void add_calib_projection_commands(CLI::App* calib, Common& common);
// cmd_calib_intensity.cpp: calib intensity (eq. 6.22-6.35); render-target slabs
void add_calib_intensity_commands(CLI::App* calib, CLI::App* render_target, Common& common);
// cmd_calib_fiducials.cpp: calib pivot (appendix B), calib fiducials (eq. 7.1-7.2), calib backproject
// (eq. 7.3-7.6)
void add_calib_fiducials_commands(CLI::App* calib, Common& common);
// cmd_calib_detect.cpp: calib detect (ball centres); render-target plate77, target58, cube18
void add_calib_detect_commands(CLI::App* calib, CLI::App* render_target, Common& common);

}  // namespace drrlab::cli
