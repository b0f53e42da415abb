#include "gl/settings.h"

#include "core/error.h"
#include "core/strict_json.h"
#include "gl/accumulator.h"

namespace drrlab::gl {

using namespace drrlab::strict_json;

std::string GlSettings::describe() const {
  std::string s = accumulator;
  if (eight_bit()) s += " " + feed;
  return s + " " + filter + " " + rule + " x" + std::to_string(slices_per_voxel);
}

void validate_gl_settings(const GlSettings& s, const std::string& what) {
  auto bad = [&](const std::string& field, const std::string& msg) {
    throw Error(what + ": render.gl." + field + ": " + msg);
  };
  auto known = [&](const std::string& field, const std::string& v, std::initializer_list<const char*> names) {
    for (const char* n : names)
      if (v == n) return;
    bad(field, "unknown value \"" + v + "\"");
  };
  known("context", s.context, {"auto", "osmesa", "egl"});
  known("accumulator", s.accumulator, {"float32", "0-4-4", "2-3-3", "0-3-5"});
  known("feed", s.feed, {"after-interpolation", "before-interpolation"});
  known("filter", s.filter, {"linear", "nearest"});
  known("rule", s.rule, {"trapezoid", "midpoint"});
  if (s.slices_per_voxel != 1 && s.slices_per_voxel != 2 && s.slices_per_voxel != 4)
    bad("slices_per_voxel", "must be 1, 2 or 4");
  if (s.eight_bit() && s.feed == "before-interpolation" && !s.nearest() && !s.allow_interpolated_distribution)
    bad("filter", "feed \"before-interpolation\" needs \"nearest\" (seed 5.2.2, fig. 5.9)");
  if (s.midpoint() && s.nearest())
    bad("rule", "\"midpoint\" interpolates between slices and needs filter \"linear\"");
  if (s.mu_max_per_mm && !(*s.mu_max_per_mm > 0)) bad("mu_max_per_mm", "must be > 0");
  if (!(s.step_translation_mm > 0) || !(s.step_rotation_deg > 0) || !(s.step_quaternion > 0))
    bad("derivative_step", "steps must be > 0");
}

GlSettings parse_gl_settings(const nlohmann::json& j, const std::string& file) {
  Fields f(j, "render.gl", file);
  GlSettings s;
  auto one_of = [&](const char* key, std::string& out, std::initializer_list<const char*> known) {
    const json* v = f.optional(key);
    if (!v) return false;
    out = string(*v, file, std::string("render.gl.") + key);
    std::string list;
    for (const char* k : known) {
      if (out == k) return true;
      list += (list.empty() ? "" : ", ") + std::string(k);
    }
    f.error_at(key, "unknown value \"" + out + "\" (known: " + list + ")");
  };
  one_of("context", s.context, {"auto", "osmesa", "egl"});
  one_of("accumulator", s.accumulator, {"float32", "0-4-4", "2-3-3", "0-3-5"});
  const bool feed_given = one_of("feed", s.feed, {"after-interpolation", "before-interpolation"});
  const bool filter_given = one_of("filter", s.filter, {"linear", "nearest"});
  if (feed_given && !s.eight_bit())
    f.error_at("feed", "applies to the 8-bit accumulators only (accumulator is \"float32\")");
  if (s.feed == "before-interpolation") {
    if (filter_given && s.filter == "linear")
      f.error_at("filter",
                 "\"linear\" would interpolate the channel-distributed colours channel by channel (seed "
                 "5.2.2, fig. 5.9); feed \"before-interpolation\" needs \"nearest\"");
    s.filter = "nearest";
  }
  one_of("rule", s.rule, {"trapezoid", "midpoint"});
  if (s.midpoint() && s.nearest())
    f.error_at("rule", "\"midpoint\" interpolates between slices and needs filter \"linear\"");
  if (const json* v = f.optional("slices_per_voxel")) {
    s.slices_per_voxel = static_cast<int>(integer(*v, file, "render.gl.slices_per_voxel", 1, 4));
    if (s.slices_per_voxel == 3) f.error_at("slices_per_voxel", "must be 1, 2 or 4");
  }
  if (const json* v = f.optional("mu_max_per_mm")) {
    if (!s.eight_bit()) f.error_at("mu_max_per_mm", "applies to the 8-bit accumulators only");
    s.mu_max_per_mm = number(*v, file, "render.gl.mu_max_per_mm");
    if (!(*s.mu_max_per_mm > 0)) f.error_at("mu_max_per_mm", "must be > 0");
  }
  if (const json* d = f.optional("derivative_step")) {
    Fields df(*d, "render.gl.derivative_step", file);
    auto step = [&](const char* key, double& out) {
      if (const json* v = df.optional(key)) {
        out = number(*v, file, std::string("render.gl.derivative_step.") + key);
        if (!(out > 0)) df.error_at(key, "must be > 0");
      }
    };
    step("translation_mm", s.step_translation_mm);
    step("rotation_deg", s.step_rotation_deg);
    step("quaternion", s.step_quaternion);
    df.finish();
  }
  f.finish();
  validate_gl_settings(s, file);
  return s;
}

}  // namespace drrlab::gl
