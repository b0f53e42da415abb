// drrlab: the GL method's settings, render.gl in a scene (README "render.gl").
//
//   context             "auto" (default), "osmesa" or "egl" (gl/context.h)
//   accumulator         "float32" (default): float textures, a float framebuffer, additive blending;
//                       "0-4-4", "2-3-3", "0-3-5": the seed's channel-distributed 8-bit accumulator
//                       (gl/accumulator.h) in an RGBA8 framebuffer
//   feed                8-bit accumulators only: "after-interpolation" (default; 8-bit mu codes are
//                       filtered, then split into channels: the seed's GeForce3 path) or
//                       "before-interpolation" (the texture holds the distributed colours; nearest
//                       filtering, seed 5.2.1 direct specification / paletted textures)
//   filter              "linear" (default; bilinear within a slice, linear between slices) or
//                       "nearest" (implied by, and required with, feed "before-interpolation")
//   slices_per_voxel    1 (default), 2 or 4 planes per voxel along the slicing axis
//   rule                "trapezoid" (default): planes on the voxel planes, eq. 4.7, one slice per
//                       sample; "midpoint": planes halfway between, two slices per sample (filter
//                       "linear" only), half the error constant (gl/slicing.h)
//   mu_max_per_mm       8-bit accumulators only: mu mapped to code 255 (default: the volume's
//                       largest mu); larger mu clamp to 255 and are counted
//   derivative_step     {"translation_mm": 0.5, "rotation_deg": 0.25, "quaternion": 0.0025}: the
//                       central-difference steps of the derivative images (render.derivatives)
// Every field is optional; unknown fields are errors naming them.
#pragma once

#include <nlohmann/json.hpp>
#include <optional>
#include <string>

namespace drrlab::gl {

struct GlSettings {
  std::string context = "auto";
  std::string accumulator = "float32";
  std::string feed = "after-interpolation";
  std::string filter = "linear";
  int slices_per_voxel = 1;
  std::string rule = "trapezoid";
  std::optional<double> mu_max_per_mm;
  double step_translation_mm = 0.5;
  double step_rotation_deg = 0.25;
  double step_quaternion = 0.0025;

  // Hooks for tests and benches (never read from a scene file):
  // > 0 carries every that many planes instead of at the scheme's limits; < 0 never carries.
  int carry_every_override = 0;
  // Allows feed "before-interpolation" with filter "linear": the interpolation artifact of seed
  // fig. 5.9, which drrlab bench gl shows.
  bool allow_interpolated_distribution = false;

  bool eight_bit() const { return accumulator != "float32"; }
  bool nearest() const { return filter == "nearest"; }
  bool midpoint() const { return rule == "midpoint"; }
  // One line, e.g. "0-4-4 after-interpolation linear x1".
  std::string describe() const;
};

// Parses render.gl strictly; `file` names the scene in messages ("<file>: render.gl.feed: ...").
GlSettings parse_gl_settings(const nlohmann::json& j, const std::string& file);
// Checks settings however they were made (the renderer calls it; benches and tests build settings in
// code): known names, slices_per_voxel 1, 2 or 4, before-interpolation with nearest filtering (unless
// allow_interpolated_distribution), midpoint with linear filtering, positive window and steps.
// Throws drrlab::Error "<what>: render.gl.<field>: ...".
void validate_gl_settings(const GlSettings& s, const std::string& what);

}  // namespace drrlab::gl
