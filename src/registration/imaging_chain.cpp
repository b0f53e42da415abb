#include "registration/imaging_chain.h"

#include <tbb/parallel_for.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <limits>
#include <random>

#include "core/atomic_file.h"
#include "core/error.h"
#include "core/renderer.h"
#include "core/renderer_registry.h"
#include "core/scene.h"
#include "core/strict_json.h"
#include "pipeline/pipeline.h"

namespace drrlab::registration {

using nlohmann::json;

// ---------------------------------------------------------------------------------
// Clutter
// ---------------------------------------------------------------------------------

namespace {

// Clips [t0, t1] to the parameters t where lo <= p + t d <= hi (one slab); false when empty.
bool clip_slab(double p, double d, double lo, double hi, double& t0, double& t1) {
  if (d == 0.0) return p >= lo && p <= hi;
  double ta = (lo - p) / d, tb = (hi - p) / d;
  if (ta > tb) std::swap(ta, tb);
  t0 = std::max(t0, ta);
  t1 = std::min(t1, tb);
  return t0 < t1;
}

// The clutter ready for many rays: the boxes' rotations computed once, the ellipsoids prepared
// (core/phantom.h).
class PreparedClutter {
 public:
  explicit PreparedClutter(const Clutter& c)
      : clutter_(c), anatomy_(c.ellipsoids, "simulation.clutter_objects.ellipsoids") {
    for (const auto& b : c.boxes)
      box_R_T_.push_back(
          rotation_euler_deg(b.rotation_deg.x(), b.rotation_deg.y(), b.rotation_deg.z()).transpose());
  }
  // The line integral of every object along a -> b.
  double line_integral(const Vec3& a, const Vec3& b) const {
    double U = clutter_.ellipsoids.empty() ? 0.0 : anatomy_.line_integral(a, b);
    for (size_t n = 0; n < clutter_.boxes.size(); ++n)
      U += clutter_.boxes[n].mu_per_mm * box_chord_mm(clutter_.boxes[n], box_R_T_[n], a, b);
    for (const auto& w : clutter_.wires) U += w.mu_per_mm * chord_length_mm(w, a, b);
    return U;
  }
  static double box_chord_mm(const ClutterBox& box, const Mat3& R_T, const Vec3& a_w, const Vec3& b_w) {
    const Vec3 p = R_T * (a_w - box.center_w_mm), d = R_T * (b_w - a_w);
    double t0 = 0.0, t1 = 1.0;
    for (int k = 0; k < 3; ++k)
      if (!clip_slab(p[k], d[k], -0.5 * box.size_mm[k], 0.5 * box.size_mm[k], t0, t1)) return 0.0;
    return (t1 - t0) * (b_w - a_w).norm();
  }

 private:
  const Clutter& clutter_;
  EllipsoidPhantom anatomy_;
  std::vector<Mat3> box_R_T_;
};

}  // namespace

double chord_length_mm(const ClutterBox& box, const Vec3& a_w, const Vec3& b_w) {
  const Mat3 R = rotation_euler_deg(box.rotation_deg.x(), box.rotation_deg.y(), box.rotation_deg.z());
  return PreparedClutter::box_chord_mm(box, R.transpose(), a_w, b_w);
}

double chord_length_mm(const ClutterWire& wire, const Vec3& a_w, const Vec3& b_w) {
  const Vec3 axis = wire.b_w_mm - wire.a_w_mm;
  const double h = axis.norm();
  const Vec3 e = axis / h;
  const Vec3 w = a_w - wire.a_w_mm, d = b_w - a_w;
  // Along the axis: 0 <= (w + t d).e <= h.
  double t0 = 0.0, t1 = 1.0;
  if (!clip_slab(w.dot(e), d.dot(e), 0.0, h, t0, t1)) return 0.0;
  // Across it: |w_perp + t d_perp| <= r, by closest approach (the impact distance first, then the half
  // chord), which does not cancel for a thin wire seen from far away.
  const Vec3 wp = w - w.dot(e) * e, dp = d - d.dot(e) * e;
  const double A = dp.squaredNorm(), r = wire.radius_mm;
  if (!(A > 1e-300 * std::max(1.0, d.squaredNorm()))) {  // parallel to the axis
    if (wp.squaredNorm() > r * r) return 0.0;
  } else {
    const double t_star = -wp.dot(dp) / A;
    const double impact = (wp + t_star * dp).norm();
    if (impact >= r) return 0.0;
    const double half = std::sqrt((r - impact) * (r + impact) / A);
    t0 = std::max(t0, t_star - half);
    t1 = std::min(t1, t_star + half);
    if (!(t0 < t1)) return 0.0;
  }
  return (t1 - t0) * d.norm();
}

std::vector<double> clutter_image(const Clutter& clutter, const Imager& imager) {
  const size_t n = static_cast<size_t>(imager.cols) * static_cast<size_t>(imager.rows);
  std::vector<double> out(n, 0.0);
  if (clutter.empty()) return out;
  const PreparedClutter prepared(clutter);
  tbb::parallel_for(0, imager.rows, [&](int r) {
    for (int c = 0; c < imager.cols; ++c)
      out[static_cast<size_t>(r) * imager.cols + c] =
          prepared.line_integral(imager.source_w_mm, imager.pixel_center_w(c, r));
  });
  return out;
}

// ---------------------------------------------------------------------------------
// Settings
// ---------------------------------------------------------------------------------

namespace {

using strict_json::Fields;

double number_in(Fields& f, const std::string& key, double value, double lo, bool lo_open, double hi,
                 bool hi_open, const std::string& unit) {
  const json* v = f.optional(key);
  if (!v) return value;
  const double x = strict_json::number(*v, f.file(), f.child(key));
  const bool ok_lo = lo_open ? x > lo : x >= lo;
  const bool ok_hi = hi_open ? x < hi : x <= hi;
  if (!ok_lo || !ok_hi) {
    std::string range = std::string(lo_open ? "> " : ">= ") + json(lo).dump();
    if (std::isfinite(hi)) range += std::string(hi_open ? " and < " : " and <= ") + json(hi).dump();
    f.error_at(key, "must be " + range + (unit.empty() ? "" : " (" + unit + ")") + ", got " + v->dump());
  }
  return x;
}

bool flag(Fields& f, const std::string& key, bool value) {
  const json* v = f.optional(key);
  return v ? strict_json::boolean(*v, f.file(), f.child(key)) : value;
}

Vec3 vec3_field(Fields& f, const std::string& key, const Vec3& value, bool required) {
  const json* v = required ? &f.required(key) : f.optional(key);
  return v ? strict_json::vec3(*v, f.file(), f.child(key)) : value;
}

Vec3 positive_vec3(Fields& f, const std::string& key) {
  const Vec3 x = vec3_field(f, key, Vec3::Ones(), true);
  if (!(x.minCoeff() > 0)) f.error_at(key, "every component must be > 0 (mm)");
  return x;
}

double required_number(Fields& f, const std::string& key, double lo, const std::string& unit) {
  f.required(key);
  return number_in(f, key, 0.0, lo, false, std::numeric_limits<double>::infinity(), false, unit);
}

template <class ParseOne>
void parse_array(Fields& f, const std::string& key, ParseOne&& parse_one) {
  const json* v = f.optional(key);
  if (!v) return;
  if (!v->is_array()) f.error_at(key, "must be an array of objects");
  for (size_t n = 0; n < v->size(); ++n) {
    Fields g((*v)[n], f.child(key) + "[" + std::to_string(n) + "]", f.file());
    parse_one(g);
    g.finish();
  }
}

Clutter parse_clutter(const json& j, const std::string& file) {
  Fields f(j, "simulation.clutter_objects", file);
  Clutter c;
  parse_array(f, "boxes", [&](Fields& g) {
    ClutterBox b;
    b.center_w_mm = vec3_field(g, "center_mm", Vec3::Zero(), true);
    b.size_mm = positive_vec3(g, "size_mm");
    b.rotation_deg = vec3_field(g, "rotation_deg", Vec3::Zero(), false);
    b.mu_per_mm = required_number(g, "mu_per_mm", 0.0, "1/mm");
    c.boxes.push_back(b);
  });
  parse_array(f, "wires", [&](Fields& g) {
    ClutterWire w;
    w.a_w_mm = vec3_field(g, "from_mm", Vec3::Zero(), true);
    w.b_w_mm = vec3_field(g, "to_mm", Vec3::Zero(), true);
    if (!((w.b_w_mm - w.a_w_mm).norm() > 0)) g.error_at("to_mm", "must differ from from_mm");
    g.required("radius_mm");
    w.radius_mm =
        number_in(g, "radius_mm", 1.0, 0.0, true, std::numeric_limits<double>::infinity(), false, "mm");
    w.mu_per_mm = required_number(g, "mu_per_mm", 0.0, "1/mm");
    c.wires.push_back(w);
  });
  parse_array(f, "ellipsoids", [&](Fields& g) {
    Ellipsoid e;
    e.center_mm = vec3_field(g, "center_mm", Vec3::Zero(), true);
    e.semi_axes_mm = positive_vec3(g, "semi_axes_mm");
    e.rotation_deg = vec3_field(g, "rotation_deg", Vec3::Zero(), false);
    g.required("density_per_mm");
    e.density_per_mm = strict_json::number(*g.optional("density_per_mm"), file, g.child("density_per_mm"));
    c.ellipsoids.push_back(e);
  });
  f.finish();
  return c;
}

json vec_json(const Vec3& v) { return json::array({v.x(), v.y(), v.z()}); }

const char* to_string(GainMapsRole role) { return role == GainMapsRole::kImager ? "imager" : "calibration"; }

// simulation.gain_maps: {"role": "calibration" | "imager", "imagers": {"<imager name>": "maps.json"}}, each
// maps file read now, of its imager's size and valid at every pixel (the chain has no other gain there).
void parse_gain_maps(const json& j, const Scene& scene, SimulationSettings& s) {
  const std::string file = scene.file.string();
  Fields f(j, "simulation.gain_maps", file);
  if (const json* r = f.optional("role")) {
    const std::string role = strict_json::string(*r, file, f.child("role"));
    if (role == "calibration")
      s.gain_maps_role = GainMapsRole::kCalibration;
    else if (role == "imager")
      s.gain_maps_role = GainMapsRole::kImager;
    else
      f.error_at("role", "must be \"calibration\" or \"imager\", got \"" + role + "\"");
  }
  const json& imagers = f.required("imagers");
  if (!imagers.is_object() || imagers.empty())
    f.error_at("imagers",
               "must be an object {\"<imager name>\": \"<maps.json>\"} naming at least one imager");
  for (auto it = imagers.begin(); it != imagers.end(); ++it) {
    const std::string path = f.child("imagers") + "." + it.key();
    const std::string value = strict_json::string(it.value(), file, path);
    const auto im = std::find_if(scene.imagers.begin(), scene.imagers.end(),
                                 [&](const Imager& x) { return x.name == it.key(); });
    if (im == scene.imagers.end()) fail(file, path + ": the scene has no imager \"" + it.key() + "\"");
    GainMapsSource source;
    source.path = resolve_scene_path(scene.file, value).string();
    auto maps = std::make_shared<GainMaps>(read_gain_maps(source.path, file + ": " + path));
    if (maps->cols != im->cols || maps->rows != im->rows)
      fail(file, path + ": " + source.path + " holds " + std::to_string(maps->cols) + " x " +
                     std::to_string(maps->rows) + " maps, the imager has " + std::to_string(im->cols) +
                     " x " + std::to_string(im->rows) + " pixels");
    if (const int64_t bad = maps->invalid_count(); bad > 0)
      fail(file, path + ": " + source.path + " has " + std::to_string(bad) +
                     " pixels the calibration rejected (valid = 0): the chain needs a gain at every pixel");
    source.maps = std::move(maps);
    s.gain_maps[it.key()] = std::move(source);
  }
  f.finish();
}

}  // namespace

// ---------------------------------------------------------------------------------
// The gain model
// ---------------------------------------------------------------------------------

int64_t GainMaps::invalid_count() const {
  return static_cast<int64_t>(std::count(valid.begin(), valid.end(), uint8_t{0}));
}

ParametricGain::ParametricGain(const Imager& imager, const SimulationSettings& s)
    : imager_(imager),
      N0_(s.photons_per_pixel),
      r0_sq_((imager.center_w_mm - imager.source_w_mm).squaredNorm()),
      half_c_(0.5 * (imager.cols - 1)),
      half_r_(0.5 * (imager.rows - 1)),
      offset_(s.dark_offset_fraction * s.photons_per_pixel) {
  const double rho_corner_sq =
      half_c_ * imager.du_mm * half_c_ * imager.du_mm + half_r_ * imager.dv_mm * half_r_ * imager.dv_mm;
  vignetting_ = rho_corner_sq > 0 ? s.vignetting_fraction / rho_corner_sq : 0.0;
}

GainMaps imager_gain_maps(const Imager& imager, const SimulationSettings& s) {
  if (s.gain_maps_role == GainMapsRole::kImager)
    if (const auto it = s.gain_maps.find(imager.name); it != s.gain_maps.end()) return *it->second.maps;
  const ParametricGain gain(imager, s);
  GainMaps m;
  m.cols = imager.cols;
  m.rows = imager.rows;
  m.k0 = s.k0;
  m.Ib.resize(m.pixels());
  m.btot.resize(m.pixels());
  tbb::parallel_for(0, imager.rows, [&](int r) {
    for (int c = 0; c < imager.cols; ++c) {
      const size_t p = static_cast<size_t>(r) * imager.cols + c;
      m.Ib[p] = gain.Ib(c, r);
      m.btot[p] = gain.btot(c);
    }
  });
  return m;
}

namespace {

// The maps' EXR path in the model JSON: relative to the JSON's folder when it lies inside it.
std::string maps_reference(const std::filesystem::path& model_json, const std::filesystem::path& maps_exr) {
  const std::filesystem::path base = std::filesystem::absolute(model_json).parent_path().lexically_normal();
  const std::filesystem::path exr = std::filesystem::absolute(maps_exr).lexically_normal();
  const std::filesystem::path rel = exr.lexically_relative(base);
  return rel.empty() ? exr.string() : rel.string();
}

}  // namespace

GainMaps read_gain_maps(const std::filesystem::path& model_json, const std::string& what) {
  const std::string file = model_json.string();
  auto bad = [&](const std::string& msg) { fail(what, file + ": " + msg); };
  json j;
  try {
    j = strict_json::read_json_file(file);
  } catch (const Error& e) {
    fail(what, e.what());
  }
  if (!j.is_object()) bad("must be a JSON object (a gain-maps model written by drrlab calib intensity)");
  GainMaps m;
  try {
    if (!j.contains("model")) bad("model: missing required field");
    const std::string model = strict_json::string(j["model"], file, "model");
    if (model != "gain-maps-1") bad("model: must be \"gain-maps-1\", got \"" + model + "\"");
    if (!j.contains("k0")) bad("k0: missing required field");
    m.k0 = strict_json::number(j["k0"], file, "k0");
    if (!(m.k0 > 0)) bad("k0: must be > 0");
    if (!j.contains("pixels")) bad("pixels: missing required field");
    const std::vector<double> px = strict_json::numbers(j["pixels"], file, "pixels", 2);
    if (!j.contains("maps")) bad("maps: missing required field");
    const std::string maps = strict_json::string(j["maps"], file, "maps");
    const std::filesystem::path exr = resolve_scene_path(model_json, maps);
    const std::vector<ExrPart> parts = read_exr(exr);
    if (parts.size() != 1) bad("maps: " + exr.string() + " must hold one part");
    const Image& im = parts[0].image;
    if (im.width != px[0] || im.height != px[1])
      bad("pixels: [" + json(px[0]).dump() + ", " + json(px[1]).dump() + "] but " + exr.string() + " is " +
          std::to_string(im.width) + " x " + std::to_string(im.height));
    m.cols = im.width;
    m.rows = im.height;
    for (const char* name : {"Ib", "btot", "valid"})
      if (!im.find(name)) bad("maps: " + exr.string() + " has no channel " + name);
    m.Ib = im.channel("Ib");
    m.btot = im.channel("btot");
    const std::vector<double>& valid = im.channel("valid");
    m.valid.resize(m.pixels());
    for (size_t p = 0; p < m.pixels(); ++p) {
      m.valid[p] = valid[p] != 0.0 ? 1 : 0;
      if (m.valid[p] && !(std::isfinite(m.Ib[p]) && m.Ib[p] > 0 && std::isfinite(m.btot[p])))
        bad("maps: " + exr.string() + ": pixel (" + std::to_string(p % m.cols) + ", " +
            std::to_string(p / m.cols) + ") is valid but Ib = " + json(m.Ib[p]).dump() +
            ", btot = " + json(m.btot[p]).dump() + " (Ib must be finite and > 0, btot finite)");
    }
  } catch (const Error& e) {
    const std::string msg = e.what();
    if (msg.rfind(what, 0) == 0) throw;
    fail(what, msg);
  }
  return m;
}

void write_gain_maps(const std::filesystem::path& model_json, const std::filesystem::path& maps_exr,
                     const GainMaps& maps, json summary,
                     const std::vector<std::pair<std::string, std::vector<double>>>& extra_channels,
                     const std::string& part_name) {
  DRRLAB_CHECK(maps.Ib.size() == maps.pixels() && maps.btot.size() == maps.pixels(), "map sizes");
  ExrPart part;
  part.name = part_name;
  part.image = Image(maps.cols, maps.rows);
  part.image.names = {"Ib", "btot", "valid"};
  std::vector<double> valid(maps.pixels(), 1.0);
  for (size_t p = 0; p < maps.pixels(); ++p) valid[p] = maps.is_valid(p) ? 1.0 : 0.0;
  part.image.channels = {maps.Ib, maps.btot, std::move(valid)};
  for (const auto& [name, values] : extra_channels) {
    DRRLAB_CHECK(values.size() == maps.pixels(), "extra channel " + name);
    part.image.names.push_back(name);
    part.image.channels.push_back(values);
  }
  part.attributes["drrlab.k0"] = json(maps.k0).dump();
  summary["model"] = "gain-maps-1";
  summary["maps"] = maps_reference(model_json, maps_exr);
  summary["k0"] = maps.k0;
  summary["pixels"] = {maps.cols, maps.rows};
  const std::string text = summary.dump(2) + "\n";
  write_exr(maps_exr, {part});
  try {
    write_file_atomically(model_json, text, "gain-maps model");
  } catch (...) {  // both files or neither
    std::error_code ec;
    std::filesystem::remove(maps_exr, ec);
    throw;
  }
}

SimulationSettings parse_simulation_settings(const Scene& scene) {
  SimulationSettings s;
  const std::string file = scene.file.string();
  const bool given = scene.json.is_object() && scene.json.contains("simulation");
  const json empty = json::object();
  Fields f(given ? scene.json.at("simulation") : empty, "simulation", file);
  constexpr double kInf = std::numeric_limits<double>::infinity();
  if (const json* m = f.optional("method")) {
    s.method = strict_json::string(*m, file, "simulation.method");
    const RendererRegistry& methods = RendererRegistry::global();
    const RenderMethod* method = methods.find(s.method);
    if (!method)
      f.error_at("method", "unknown method \"" + s.method + "\" (known: " + methods.names_text() + ")");
    if (!method->capabilities.needs_file_field.empty())
      f.error_at("method", "\"" + s.method + "\" needs a precomputed file (render." +
                               method->capabilities.needs_file_field +
                               "); the measured image needs a golden renderer such as \"exact\"");
  }
  s.step_voxels = number_in(f, "step_voxels", s.step_voxels, 0.0, true, kInf, false, "voxels");
  if (const json* v = f.optional("seed"))
    s.seed =
        static_cast<uint64_t>(strict_json::integer(*v, file, "simulation.seed", 0, (int64_t{1} << 53) - 1));
  s.photons_per_pixel =
      number_in(f, "photons_per_pixel", s.photons_per_pixel, 0.0, true, 1e15, false, "photon counts");
  s.k0 = number_in(f, "k0", s.k0, 0.0, true, kInf, false, "");
  s.vignetting_fraction =
      number_in(f, "vignetting_fraction", s.vignetting_fraction, 0.0, false, 1.0, true, "");
  s.dark_offset_fraction =
      number_in(f, "dark_offset_fraction", s.dark_offset_fraction, 0.0, false, kInf, false, "of N0");
  s.poisson_noise = flag(f, "poisson_noise", s.poisson_noise);
  s.bias = flag(f, "bias", s.bias);
  s.bias_gain_amplitude =
      number_in(f, "bias_gain_amplitude", s.bias_gain_amplitude, 0.0, false, 1.0, true, "");
  s.bias_offset_fraction = number_in(f, "bias_offset_fraction", s.bias_offset_fraction, 0.0, false, kInf,
                                     false, "of the mean intensity");
  s.clutter = flag(f, "clutter", s.clutter);
  if (const json* c = f.optional("clutter_objects"))
    s.clutter_objects = parse_clutter(*c, file);
  else
    s.clutter_objects = default_clutter(scene);
  s.clamp_counts = number_in(f, "clamp_counts", s.clamp_counts, 0.0, true, kInf, false, "photon counts");
  if (const json* g = f.optional("gain_maps")) parse_gain_maps(*g, scene, s);
  f.finish();
  // The method must be able to render what the scene images.
  using Input = MethodCapabilities::Input;
  const Input input = RendererRegistry::global().find(s.method)->capabilities.input;
  if (!scene.volume.has_base()) {
    // Meshes alone: every method that composites meshes renders them (make_renderer refuses the others).
  } else if (input == Input::kAnalyticPhantom && !scene.volume.is_phantom)
    fail(file, "simulation.method: \"" + s.method + "\" needs an analytic phantom volume (volume.phantom)");
  else if (input == Input::kVoxels && scene.volume.is_phantom && !scene.volume.voxelize)
    fail(file, "simulation.method: \"" + s.method +
                   "\" needs a voxel volume: give volume.voxels and volume.extent, or use \"analytic\"");
  return s;
}

json to_json(const SimulationSettings& s) {
  json boxes = json::array(), wires = json::array(), ellipsoids = json::array();
  for (const auto& b : s.clutter_objects.boxes)
    boxes.push_back({{"center_mm", vec_json(b.center_w_mm)},
                     {"size_mm", vec_json(b.size_mm)},
                     {"rotation_deg", vec_json(b.rotation_deg)},
                     {"mu_per_mm", b.mu_per_mm}});
  for (const auto& w : s.clutter_objects.wires)
    wires.push_back({{"from_mm", vec_json(w.a_w_mm)},
                     {"to_mm", vec_json(w.b_w_mm)},
                     {"radius_mm", w.radius_mm},
                     {"mu_per_mm", w.mu_per_mm}});
  for (const auto& e : s.clutter_objects.ellipsoids)
    ellipsoids.push_back({{"center_mm", vec_json(e.center_mm)},
                          {"semi_axes_mm", vec_json(e.semi_axes_mm)},
                          {"rotation_deg", vec_json(e.rotation_deg)},
                          {"density_per_mm", e.density_per_mm}});
  json j = {{"method", s.method},
            {"step_voxels", s.step_voxels},
            {"seed", s.seed},
            {"photons_per_pixel", s.photons_per_pixel},
            {"k0", s.k0},
            {"vignetting_fraction", s.vignetting_fraction},
            {"dark_offset_fraction", s.dark_offset_fraction},
            {"poisson_noise", s.poisson_noise},
            {"bias", s.bias},
            {"bias_gain_amplitude", s.bias_gain_amplitude},
            {"bias_offset_fraction", s.bias_offset_fraction},
            {"clutter", s.clutter},
            {"clutter_objects", {{"boxes", boxes}, {"wires", wires}, {"ellipsoids", ellipsoids}}},
            {"clamp_counts", s.clamp_counts}};
  if (!s.gain_maps.empty()) {
    json imagers = json::object();
    for (const auto& [name, source] : s.gain_maps) imagers[name] = source.path;
    j["gain_maps"] = {{"role", to_string(s.gain_maps_role)}, {"imagers", imagers}};
  }
  return j;
}

void require_distinct_model(const Scene& scene, const SimulationSettings& s) {
  if (s.method != scene.render.method) return;
  if (s.method == "sampled" && s.step_voxels != scene.render.step_voxels) return;
  fail(scene.file.string(), "simulation.method: \"" + s.method +
                                "\" is render.method too (the registration's model): the measured image "
                                "must come from another renderer (e.g. \"exact\" against \"trilinear\")" +
                                (s.method == "sampled" ? " or another simulation.step_voxels" : ""));
}

namespace {

// Euler angles (deg) of R = Rz Ry Rx (R a rotation).
Vec3 euler_deg_of(const Mat3& R) {
  // reparameterize works on poses: a quaternion pose of R about the origin.
  Pose p;
  const Eigen::Quaterniond q(R);
  p.parameterization = PoseParameterization::Quaternion;
  p.values = {0, 0, 0, q.w(), q.x(), q.y(), q.z()};
  const Pose e = reparameterize(p, PoseParameterization::Euler, Vec3::Zero());
  return Vec3(e.values[3], e.values[4], e.values[5]);
}

}  // namespace

Clutter default_clutter(const Scene& scene) {
  Clutter c;
  if (scene.imagers.empty()) return c;
  const Imager& im = scene.imagers.front();
  const Vec3 p0 = im.source_w_mm;
  const Vec3 ray = im.center_w_mm - p0;
  const double sdd = ray.norm();
  if (!(sdd > 0)) return c;
  const Vec3 n = ray / sdd;
  const Vec3 centre = scene.poses.empty() ? Vec3(p0 + 0.5 * ray) : scene.poses.front().center_w_mm;
  const double depth = std::clamp((centre - p0).dot(n), 0.05 * sdd, 0.95 * sdd);
  const Vec3 iso = p0 + depth * n;
  const double half_detector_mm = 0.5 * std::min(im.cols * im.du_mm, im.rows * im.dv_mm);
  const double W = half_detector_mm * depth / sdd;  // half field of view at iso
  const Vec3 u = im.u_w, v = im.v_w, normal = u.cross(v).dot(n) >= 0 ? u.cross(v) : Vec3(-u.cross(v));
  Mat3 R;
  R.col(0) = u;
  R.col(1) = v;
  R.col(2) = u.cross(v);
  ClutterBox table;
  table.size_mm = Vec3(4 * W, 4 * W, 20.0);
  table.center_w_mm = iso + (120.0 + 10.0) * normal;
  table.rotation_deg = euler_deg_of(R);
  table.mu_per_mm = 0.01;
  c.boxes.push_back(table);
  ClutterWire wire;
  const Vec3 front = iso - 100.0 * n;
  wire.a_w_mm = front + W * (-0.8 * u - 0.5 * v);
  wire.b_w_mm = front + W * (0.8 * u + 0.3 * v);
  wire.radius_mm = 1.0;
  wire.mu_per_mm = 0.3;
  c.wires.push_back(wire);
  Ellipsoid arm;
  arm.center_mm = iso + 0.8 * W * u;
  arm.semi_axes_mm = Vec3(0.12 * W, 0.9 * W, 0.12 * W);  // along u, v, u x v
  arm.rotation_deg = table.rotation_deg;
  arm.density_per_mm = 0.02;
  c.ellipsoids.push_back(arm);
  Ellipsoid pellet;
  pellet.center_mm = iso + W * (-0.3 * u + 0.2 * v);
  pellet.semi_axes_mm = Vec3::Constant(0.03 * W);
  pellet.density_per_mm = 0.1;
  c.ellipsoids.push_back(pellet);
  return c;
}

// ---------------------------------------------------------------------------------
// Image types
// ---------------------------------------------------------------------------------

std::string to_string(ImageType type) {
  switch (type) {
    case ImageType::kClean:
      return "clean";
    case ImageType::kBiased:
      return "biased";
    case ImageType::kNoisy:
      return "noisy";
    case ImageType::kCluttered:
      return "cluttered";
  }
  return "?";
}

ImageType parse_image_type(const std::string& name, const std::string& what) {
  for (ImageType t : kImageTypes)
    if (to_string(t) == name) return t;
  fail(what, "unknown image type \"" + name + "\" (known: clean, biased, noisy, cluttered)");
}

SimulationSettings preset(ImageType type, const SimulationSettings& base) {
  SimulationSettings s = base;
  s.bias = type != ImageType::kClean;
  s.poisson_noise = type == ImageType::kNoisy || type == ImageType::kCluttered;
  s.clutter = type == ImageType::kCluttered;
  return s;
}

// ---------------------------------------------------------------------------------
// The chain
// ---------------------------------------------------------------------------------

namespace {

uint64_t splitmix64(uint64_t x) {
  x += 0x9e3779b97f4a7c15ULL;
  x = (x ^ (x >> 30)) * 0xbf58476d1ce4e5b9ULL;
  x = (x ^ (x >> 27)) * 0x94d049bb133111ebULL;
  return x ^ (x >> 31);
}

void check_settings(const SimulationSettings& s) {
  auto bad = [](const char* field, const std::string& what) {
    fail("simulation." + std::string(field), what);
  };
  if (!(s.photons_per_pixel > 0 && s.photons_per_pixel <= 1e15))
    bad("photons_per_pixel", "must be > 0 and <= 1e15");
  if (!(s.k0 > 0 && std::isfinite(s.k0))) bad("k0", "must be finite and > 0");
  if (!(s.vignetting_fraction >= 0 && s.vignetting_fraction < 1))
    bad("vignetting_fraction", "must be in [0, 1)");
  if (!(s.dark_offset_fraction >= 0 && std::isfinite(s.dark_offset_fraction)))
    bad("dark_offset_fraction", "must be finite and >= 0");
  if (!(s.bias_gain_amplitude >= 0 && s.bias_gain_amplitude < 1))
    bad("bias_gain_amplitude", "must be in [0, 1)");
  if (!(s.bias_offset_fraction >= 0 && std::isfinite(s.bias_offset_fraction)))
    bad("bias_offset_fraction", "must be finite and >= 0");
  if (!(s.clamp_counts > 0 && std::isfinite(s.clamp_counts))) bad("clamp_counts", "must be finite and > 0");
}

// A uniform double in (0, 1): 53 random bits, never 0 (so that its logarithm is finite).
double uniform_open(std::mt19937_64& rng) { return (static_cast<double>(rng() >> 11) + 0.5) * 0x1p-53; }

// log Gamma(x) for x >= 1 (Stirling's series after shifting x above 7; numpy's random_loggam), here
// rather than std::lgamma, which writes the global signgam (a data race between threads).
double log_gamma(double x) {
  static constexpr double a[10] = {8.333333333333333e-02,  -2.777777777777778e-03, 7.936507936507937e-04,
                                   -5.952380952380952e-04, 8.417508417508418e-04,  -1.917526917526918e-03,
                                   6.410256410256410e-03,  -2.955065359477124e-02, 1.796443723688307e-01,
                                   -1.39243221690590e+00};
  if (x == 1.0 || x == 2.0) return 0.0;
  int n = 0;
  double x0 = x;
  if (x <= 7.0) {
    n = static_cast<int>(7 - x);
    x0 = x + n;
  }
  const double x2 = 1.0 / (x0 * x0);
  double gl0 = a[9];
  for (int k = 8; k >= 0; --k) gl0 = gl0 * x2 + a[k];
  double gl = gl0 / x0 + 0.5 * std::log(2 * kPi) + (x0 - 0.5) * std::log(x0) - x0;
  for (int k = 1; k <= n; ++k) {
    gl -= std::log(x0 - 1.0);
    x0 -= 1.0;
  }
  return gl;
}

// A Poisson draw of mean lambda > 0: multiplication of uniforms below 10 (Knuth), above it Hoermann's
// transformed rejection PTRS ("The transformed rejection method for generating Poisson random
// variables", Insurance: Mathematics and Economics 12, 1993), whose quick acceptance needs no
// transcendental function for most draws. Both are exact samplers (numpy's random_poisson).
double poisson(double lambda, std::mt19937_64& rng) {
  if (lambda < 10.0) {
    const double limit = std::exp(-lambda);
    double prod = uniform_open(rng), k = 0.0;
    while (prod > limit) {
      prod *= uniform_open(rng);
      k += 1.0;
    }
    return k;
  }
  const double slam = std::sqrt(lambda);
  const double b = 0.931 + 2.53 * slam, a = -0.059 + 0.02483 * b;
  const double inv_alpha = 1.1239 + 1.1328 / (b - 3.4), vr = 0.9277 - 3.6224 / (b - 2);
  double log_lambda = 0.0;
  bool have_log = false;
  for (;;) {
    const double U = uniform_open(rng) - 0.5, V = uniform_open(rng);
    const double us = 0.5 - std::abs(U);
    const double k = std::floor((2 * a / us + b) * U + lambda + 0.43);
    if (us >= 0.07 && V <= vr) return k;
    if (k < 0 || (us < 0.013 && V > us)) continue;
    if (!have_log) log_lambda = std::log(lambda), have_log = true;
    if (std::log(V) + std::log(inv_alpha) - std::log(a / (us * us) + b) <=
        -lambda + k * log_lambda - log_gamma(k + 1))
      return k;
  }
}

}  // namespace

uint64_t view_seed(uint64_t seed, uint64_t index) { return splitmix64(splitmix64(seed) ^ (index + 1)); }

void simulate_view(const std::vector<double>& U_ct, const Imager& imager, const SimulationSettings& s,
                   uint64_t seed, SimulatedView& out, bool want_intensity) {
  check_settings(s);
  const int cols = imager.cols, rows = imager.rows;
  const size_t n = static_cast<size_t>(cols) * static_cast<size_t>(rows);
  if (U_ct.size() != n)
    fail("simulate_view", "U_ct has " + std::to_string(U_ct.size()) + " pixels, imager \"" + imager.name +
                              "\" " + std::to_string(cols) + " x " + std::to_string(rows));
  out.U.resize(n);  // no-ops when out is reused at the same size: fresh pages cost more than the chain
  if (want_intensity)
    out.intensity.resize(n);
  else
    out.intensity.clear();
  // Step 1: U_clutter, kept in `out` for the next call with the same imager and objects.
  const bool with_clutter = s.clutter && !s.clutter_objects.empty();
  if (with_clutter) {
    json key = to_json(s)["clutter_objects"];
    key["imager"] = {vec_json(imager.source_w_mm),
                     vec_json(imager.center_w_mm),
                     vec_json(imager.u_w),
                     vec_json(imager.v_w),
                     cols,
                     rows,
                     imager.du_mm,
                     imager.dv_mm};
    std::string text = key.dump();
    if (out.clutter_key != text || out.clutter_U.size() != n) {
      out.clutter_U = clutter_image(s.clutter_objects, imager);
      out.clutter_key = std::move(text);
    }
  }

  // The gain: the imager's (step 2) and the calibration's (step 4). Without gain_maps both are the
  // parametric model: the nominal gain equals the true one.
  const ParametricGain parametric(imager, s);
  const GainMaps* maps = nullptr;
  if (const auto it = s.gain_maps.find(imager.name); it != s.gain_maps.end()) {
    maps = it->second.maps.get();
    if (!maps) fail("simulation.gain_maps.imagers." + imager.name, "the maps were not read");
    if (maps->cols != cols || maps->rows != rows)
      fail("simulation.gain_maps.imagers." + imager.name,
           "the maps are " + std::to_string(maps->cols) + " x " + std::to_string(maps->rows) +
               ", the imager " + std::to_string(cols) + " x " + std::to_string(rows) + " pixels");
  }
  const GainMaps* imager_maps = s.gain_maps_role == GainMapsRole::kImager ? maps : nullptr;
  const double k0 = imager_maps ? imager_maps->k0 : s.k0;
  const double k0_nominal = maps ? maps->k0 : s.k0;
  auto x_of = [&](int c) { return cols > 1 ? (c - 0.5 * (cols - 1)) / (0.5 * (cols - 1)) : 0.0; };
  auto y_of = [&](int r) { return rows > 1 ? (r - 0.5 * (rows - 1)) / (0.5 * (rows - 1)) : 0.0; };

  // Step 2: I = n + b, kept in out.U until step 4; the rows' sums of the expected intensity for B.
  std::vector<double> row_sums(static_cast<size_t>(rows), 0.0);
  const bool need_mean = s.bias && s.bias_offset_fraction > 0;
  tbb::parallel_for(0, rows, [&](int r) {
    std::mt19937_64 rng(splitmix64(seed ^ splitmix64(static_cast<uint64_t>(r))));
    double sum = 0.0;
    for (int c = 0; c < cols; ++c) {
      const size_t p = static_cast<size_t>(r) * cols + c;
      const Vec3 p3 = imager.pixel_center_w(c, r);
      const double U_tot = U_ct[p] + (with_clutter ? out.clutter_U[p] : 0.0);
      // Eq. 6.22: the expected count lambda (its attenuated part), then the offset.
      const double Ib = imager_maps ? imager_maps->Ib[p] : parametric.Ib_at(c, r, p3);
      const double b = imager_maps ? imager_maps->btot[p] : parametric.btot(c);
      const double lambda = gain_intensity(Ib, 0.0, k0, U_tot);
      double counts = lambda;
      if (s.poisson_noise) counts = lambda > 0 ? poisson(std::min(lambda, 1e18), rng) : 0.0;  // none expected
      out.U[p] = counts + b;
      if (need_mean) sum += lambda + b;
    }
    row_sums[static_cast<size_t>(r)] = sum;
  });
  double B_scale = 0.0;  // step 3: B relative to the mean expected intensity (summed in row order)
  if (need_mean) {
    double sum = 0.0;
    for (double x : row_sums) sum += x;
    B_scale = s.bias_offset_fraction * sum / static_cast<double>(n);
  }
  // Steps 3 and 4: I' = W I + B, U_meas = -log(max(I' - b, eps) / Ib) / k0.
  std::atomic<int64_t> clamped{0};
  tbb::parallel_for(0, rows, [&](int r) {
    int64_t row_clamped = 0;
    const double y = y_of(r);
    for (int c = 0; c < cols; ++c) {
      const size_t p = static_cast<size_t>(r) * cols + c;
      double I = out.U[p];
      if (s.bias) {
        const double x = x_of(c);
        const double w = 0.5 * x + 0.3 * y + 0.2 * (x * x - y * y);
        const double beta = 0.5 * y - 0.3 * x + 0.2 * x * y;
        I = (1.0 + s.bias_gain_amplitude * w) * I + B_scale * (1.0 + beta);
      }
      if (want_intensity) out.intensity[p] = I;
      // Eq. 6.35 with the calibration's gain, I' - b floored at eps.
      const double Ib = maps ? maps->Ib[p] : parametric.Ib(c, r);
      const double b = maps ? maps->btot[p] : parametric.btot(c);
      double signal = I - b;
      if (!(signal >= s.clamp_counts)) {  // also NaN
        signal = s.clamp_counts;
        ++row_clamped;
      }
      out.U[p] = gain_line_integral(signal, Ib, 0.0, k0_nominal);
    }
    clamped += row_clamped;
  });
  out.clamped_pixels = clamped;
}

SimulatedView simulate_view(const std::vector<double>& U_ct, const Imager& imager,
                            const SimulationSettings& s, uint64_t seed, bool want_intensity) {
  SimulatedView view;
  simulate_view(U_ct, imager, s, seed, view, want_intensity);
  return view;
}

// ---------------------------------------------------------------------------------
// The renderer of U_ct
// ---------------------------------------------------------------------------------

SimulationRenderer::SimulationRenderer(const Scene& scene, const SimulationSettings& s, const SceneData& data)
    : scene_(std::make_unique<Scene>(scene)) {
  Scene& sc = *scene_;
  if (sc.render.method != s.method) sc.render.method_settings = nullptr;  // the model's own settings
  sc.render.method = s.method;
  sc.render.step_voxels = s.step_voxels;
  sc.render.derivatives = false;
  sc.render.channels = {"U"};
  sc.render.transgraph.clear();
  sc.preview.reset();
  using Input = MethodCapabilities::Input;
  const RenderMethod* method = RendererRegistry::global().find(s.method);
  if (!method)
    fail(sc.file.string(), "simulation.method: \"" + s.method + "\" is not available in this build");
  const SceneData* use = &data;
  if (method->capabilities.input == Input::kAnalyticPhantom && !data.phantom && sc.volume.has_base()) {
    if (!sc.volume.is_phantom)
      fail(sc.file.string(), "simulation.method: \"" + s.method + "\" needs an analytic phantom volume");
    own_ = std::make_unique<SceneData>();
    own_->phantom = make_phantom(sc.volume);
    use = own_.get();
  }
  if (method->capabilities.input == Input::kVoxels && !data.mu && sc.volume.has_base())
    fail(sc.file.string(),
         "simulation.method: \"" + s.method +
             "\" needs a voxel volume: give volume.voxels and volume.extent, or use \"analytic\"");
  renderer_ = make_renderer(sc, *use);
}

SimulationRenderer::~SimulationRenderer() = default;

const std::string& SimulationRenderer::method() const { return scene_->render.method; }

void SimulationRenderer::render_U(const Imager& imager, const Pose& pose, std::vector<double>& U,
                                  ProgressReporter* progress) const {
  RenderRequest request;
  request.want_U = true;
  const bool air = scene_->mu_air_per_mm != 0.0;
  request.want_L = air;
  request.progress = progress;
  renderer_->render_into(imager, pose, request, image_);
  if (air) add_air_attenuation(image_, imager, scene_->mu_air_per_mm, false);
  const std::vector<double>& u = image_.channel("U");
  U.assign(u.begin(), u.end());
}

json pose_to_json(const Pose& pose) {
  return {{"parameterization", to_string(pose.parameterization)},
          {"values", pose.values},
          {"center", vec_json(pose.center_w_mm)}};
}

}  // namespace drrlab::registration
