// drrlab: the scene's "transgraph" section (parse_transgraph_settings) and the shard helpers
// (--shard I/N, the C0 rows of a shard).
#include <array>
#include <cstdint>
#include <string>
#include <utility>

#include "core/error.h"
#include "core/scene.h"
#include "core/shard.h"
#include "core/strict_json.h"
#include "reference/transgraph/transgraph.h"

namespace drrlab {

using nlohmann::json;

namespace {

// Strict JSON reading shared with the scene parser (src/strict_json.h).
using StrictObject = strict_json::Fields;
using strict_json::number;
using strict_json::string;

}  // namespace

TransgraphSettings parse_transgraph_settings(const Scene& scene) {
  const std::string file = scene.file.string();
  if (!scene.json.is_object() || !scene.json.contains("transgraph"))
    fail(file, "transgraph: missing (drrlab transgraph build needs the scene's \"transgraph\" section)");
  StrictObject f(scene.json.at("transgraph"), "transgraph", file);
  TransgraphSettings st;
  st.nominal_pose = parse_pose_json(f.required("nominal_pose"), file, "transgraph.nominal_pose");
  const json& range = f.required("pose_range");
  const size_t P = st.nominal_pose.values.size();
  if (!range.is_array() || range.size() != P)
    fail(file, "transgraph.pose_range: must be an array of " + std::to_string(P) +
                   " [lo, hi] intervals (one per nominal_pose value)");
  for (size_t n = 0; n < P; ++n) {
    const std::string path = "transgraph.pose_range[" + std::to_string(n) + "]";
    if (!range[n].is_array() || range[n].size() != 2) fail(file, path + ": must be [lo, hi]");
    const double lo = number(range[n][0], file, path + "[0]"), hi = number(range[n][1], file, path + "[1]");
    if (lo > hi) fail(file, path + ": lo must not exceed hi");
    st.pose_range.push_back({lo, hi});
  }
  if (const json* z = f.optional("z_t")) {
    st.z_t_mm = number(*z, file, "transgraph.z_t");
    if (!(st.z_t_mm > 0)) fail(file, "transgraph.z_t: must be > 0 (mm)");
  }
  if (const json* i = f.optional("integrator")) {
    st.integrator = string(*i, file, "transgraph.integrator");
    if (st.integrator != "exact" && st.integrator != "trilinear")
      fail(file, "transgraph.integrator: must be \"exact\" or \"trilinear\", got \"" + st.integrator + "\"");
  }
  if (const json* v = f.optional("value_type")) {
    st.value_type = string(*v, file, "transgraph.value_type");
    TransgraphValueType type;
    if (!parse_transgraph_value_type(st.value_type, &type))
      fail(file, "transgraph.value_type: must be \"float32\", \"float16\" or \"quantised16\", got \"" +
                     st.value_type + "\"");
    st.value_type = to_string(type);  // quantized16 -> quantised16
  }
  for (auto [key, out] :
       {std::pair{"c0_spacing_mm", &st.c0_spacing_mm}, std::pair{"c1_spacing_mm", &st.c1_spacing_mm}})
    if (const json* v = f.optional(key)) {
      *out = number(*v, file, f.child(key));
      if (!(*out > 0)) fail(file, f.child(key) + ": must be > 0 (mm)");
    }
  if (const json* v = f.optional("layout")) {
    st.layout = string(*v, file, "transgraph.layout");
    TransgraphLayout layout;
    if (!parse_transgraph_layout(st.layout, &layout))
      fail(file, "transgraph.layout: must be \"offset-major\", \"blocked\" or \"naive\", got \"" + st.layout +
                     "\"");
  }
  if (const json* v = f.optional("path_length")) {
    if (!v->is_boolean()) fail(file, "transgraph.path_length: must be true or false");
    st.path_length = v->get<bool>();
  }
  if (const json* v = f.optional("pose_samples")) {
    if (!v->is_number_integer() || v->get<int64_t>() < 2 || v->get<int64_t>() > 9)
      fail(file, "transgraph.pose_samples: must be an integer from 2 to 9");
    st.pose_samples = v->get<int>();
  }
  f.finish();
  return st;
}

std::array<int32_t, 2> transgraph_shard_rows(int32_t nt, int32_t index, int32_t count) {
  const auto [first, end] = shard_range(nt, index, count);
  return {static_cast<int32_t>(first), static_cast<int32_t>(end)};
}

std::array<int32_t, 2> parse_transgraph_shard(const std::string& text, const std::string& what) {
  const std::string usage =
      "expected I/N with integers 0 <= I < N (shard I of N, e.g. 0/4), got \"" + text + "\"";
  const size_t slash = text.find('/');
  auto number = [&](const std::string& part) {
    if (part.empty() || part.size() > 9 || part.find_first_not_of("0123456789") != std::string::npos)
      fail(what, usage);
    return static_cast<int32_t>(std::stol(part));
  };
  if (slash == std::string::npos) fail(what, usage);
  const int32_t i = number(text.substr(0, slash)), n = number(text.substr(slash + 1));
  if (n < 1) fail(what, usage + ": N must be >= 1");
  if (i >= n) fail(what, usage + ": I must be below N");
  return {i, n};
}

}  // namespace drrlab
