#include "core/scene.h"

#include <cmath>
#include <fstream>
#include <set>
#include <sstream>

#include "core/error.h"
#include "core/renderer_registry.h"
#include "core/shard.h"
#include "core/strict_json.h"

namespace drrlab {

using nlohmann::json;
using namespace strict_json;  // Fields, number, vec3, ... (src/strict_json.h)

std::filesystem::path resolve_scene_path(const std::filesystem::path& scene_file, const std::string& p) {
  std::filesystem::path path(p);
  if (path.is_relative() && scene_file.has_parent_path()) return scene_file.parent_path() / path;
  return path;
}

namespace {

// volume.meshes[i].shape (MeshShapeSpec in scene.h).
MeshShapeSpec parse_mesh_shape(const json& j, const std::string& path, const std::string& file) {
  Fields f(j, path, file);
  MeshShapeSpec s;
  s.type = string(f.required("type"), file, path + ".type");
  auto positive = [&](const char* field) {
    const double v = number(f.required(field), file, path + "." + field);
    if (!(v > 0)) f.error_at(field, "must be > 0 (mm)");
    return v;
  };
  auto positive3 = [&](const char* field) {
    const Vec3 v = vec3(f.required(field), file, path + "." + field);
    if (!(v.minCoeff() > 0)) f.error_at(field, "must be > 0 (mm) along every axis");
    return v;
  };
  auto count = [&](const char* field, int& n, int lo) {
    if (const json* v = f.optional(field))
      n = static_cast<int>(integer(*v, file, path + "." + field, lo, 1 << 16));
  };
  int64_t triangles = 12;
  if (s.type == "sphere" || s.type == "ellipsoid" || s.type == "cup") {
    if (s.type == "sphere") s.radius_mm = positive("radius_mm");
    if (s.type == "ellipsoid") s.semi_axes_mm = positive3("semi_axes_mm");
    if (s.type == "cup") {
      s.radius_mm = positive("outer_radius_mm");
      s.thickness_mm = positive("thickness_mm");
      if (!(s.thickness_mm < s.radius_mm)) f.error_at("thickness_mm", "must be < outer_radius_mm");
      if (const json* v = f.optional("rim_height_mm")) {
        s.rim_height_mm = number(*v, file, path + ".rim_height_mm");
        if (!(s.rim_height_mm >= 0)) f.error_at("rim_height_mm", "must be >= 0 (mm)");
      }
    }
    count("n_azimuth", s.n_azimuth, 3);
    count("n_polar", s.n_polar, s.type == "cup" ? 1 : 2);
    // sphere, ellipsoid: 2 n_azimuth (n_polar - 1); cup: two surfaces, the wall and the rim, fewer than
    // 4 n_azimuth (n_polar + 2)
    triangles = s.type == "cup" ? int64_t{4} * s.n_azimuth * (s.n_polar + 2)
                                : int64_t{2} * s.n_azimuth * (s.n_polar - 1);
  } else if (s.type == "cylinder") {
    s.radius_mm = positive("radius_mm");
    s.height_mm = positive("height_mm");
    count("n_azimuth", s.n_azimuth, 3);
    count("n_height", s.n_height, 1);
    triangles = int64_t{2} * s.n_azimuth * (s.n_height + 1);
  } else if (s.type == "box") {
    s.size_mm = positive3("size_mm");
  } else {
    f.error_at("type", "unknown shape \"" + s.type + "\" (known: sphere, ellipsoid, cylinder, cup, box)");
  }
  if (triangles > kMaxMeshTriangles)
    f.error("the tessellation has about " + std::to_string(triangles) + " triangles, more than " +
            std::to_string(kMaxMeshTriangles));
  f.finish();
  return s;
}

void parse_meshes(const json& list, Scene& scene, const std::string& file) {
  if (!list.is_array() || list.empty()) fail(file, "volume.meshes: must be a non-empty array");
  for (size_t n = 0; n < list.size(); ++n) {
    const std::string path = "volume.meshes[" + std::to_string(n) + "]";
    Fields f(list[n], path, file);
    MeshSpec m;
    const bool has_file = f.has("file"), has_shape = f.has("shape");
    if (has_file == has_shape) f.error("give exactly one of \"file\" and \"shape\"");
    if (has_file) {
      m.file = resolve_scene_path(scene.file, string(f.required("file"), file, path + ".file"));
      m.name = m.file.string();
    } else {
      m.shape = parse_mesh_shape(f.required("shape"), path + ".shape", file);
      m.name = path + ".shape (" + m.shape->type + ")";
    }
    m.mu_per_mm = number(f.required("mu_per_mm"), file, path + ".mu_per_mm");
    if (!(m.mu_per_mm >= 0)) f.error_at("mu_per_mm", "must be >= 0 (1/mm)");
    if (const json* t = f.optional("T_ct_mesh")) {
      const auto v = numbers(*t, file, path + ".T_ct_mesh", 16);
      for (int k = 0; k < 16; ++k) m.T_ct_mesh(k / 4, k % 4) = v[k];
      if (m.T_ct_mesh.row(3) != Eigen::RowVector4d(0, 0, 0, 1))
        f.error_at("T_ct_mesh", "the last row must be 0 0 0 1 (an affine map, row-major)");
      const double det = m.T_ct_mesh.topLeftCorner<3, 3>().determinant();
      if (!(std::abs(det) > 1e-12))
        f.error_at("T_ct_mesh", "is not invertible (determinant " + number_text(det, 3) + ")");
    }
    f.finish();
    scene.volume.meshes.push_back(std::move(m));
  }
}

void parse_volume(const json& j, Scene& scene, const std::string& file) {
  Fields f(j, "volume", file);
  VolumeSpec& vs = scene.volume;
  const bool has_file = f.has("file"), has_phantom = f.has("phantom");
  if (const json* m = f.optional("meshes")) parse_meshes(*m, scene, file);
  if (has_file && has_phantom) f.error("give at most one of \"file\" and \"phantom\"");
  if (!has_file && !has_phantom && vs.meshes.empty())
    f.error("give \"file\", \"phantom\" or \"meshes\" (or meshes beside one of the first two)");
  if (!has_file && !has_phantom) {
    if (f.has("voxels") || f.has("extent"))
      f.error("\"voxels\" and \"extent\" voxelise a phantom; there is none");
  } else if (has_file) {
    vs.file = resolve_scene_path(scene.file, string(f.required("file"), file, "volume.file"));
  } else {
    vs.is_phantom = true;
    const json& p = f.required("phantom");
    if (p.is_string()) {
      vs.phantom_name = p.get<std::string>();
      if (vs.phantom_name != "shepp-logan" && vs.phantom_name != "shepp-logan-modified")
        f.error_at("phantom", "unknown phantom \"" + vs.phantom_name +
                                  "\" (known: \"shepp-logan\", \"shepp-logan-modified\")");
      if (const json* s = f.optional("scale_mm")) {
        vs.scale_mm = number(*s, file, "volume.scale_mm");
        if (!(vs.scale_mm > 0)) f.error_at("scale_mm", "must be > 0");
      }
      if (const json* s = f.optional("density_scale_per_mm"))
        vs.density_scale_per_mm = number(*s, file, "volume.density_scale_per_mm");
    } else {
      vs.phantom_name = "ellipsoids";
      Fields pf(p, "volume.phantom", file);
      const json& list = pf.required("ellipsoids");
      if (!list.is_array() || list.empty()) pf.error_at("ellipsoids", "must be a non-empty array");
      for (size_t n = 0; n < list.size(); ++n) {
        const std::string path = "volume.phantom.ellipsoids[" + std::to_string(n) + "]";
        Fields ef(list[n], path, file);
        EllipsoidSpec e;
        e.center_mm = vec3(ef.required("center"), file, path + ".center");
        e.semi_axes_mm = vec3(ef.required("semi_axes"), file, path + ".semi_axes");
        if (!(e.semi_axes_mm.minCoeff() > 0)) ef.error_at("semi_axes", "must be > 0");
        if (const json* r = ef.optional("rotation_deg"))
          e.rotation_deg = vec3(*r, file, path + ".rotation_deg");
        e.density_per_mm = number(ef.required("density"), file, path + ".density");
        ef.finish();
        vs.ellipsoids.push_back(e);
      }
      pf.finish();
    }
    const bool has_vox = f.has("voxels"), has_ext = f.has("extent");
    if (has_vox != has_ext) f.error("\"voxels\" and \"extent\" go together");
    if (has_vox) {
      vs.voxelize = true;
      const json& v = f.required("voxels");
      if (!v.is_array() || v.size() != 3) f.error_at("voxels", "must be 3 integers");
      for (int a = 0; a < 3; ++a)
        vs.voxels[a] = integer(v[a], file, "volume.voxels[" + std::to_string(a) + "]", 1, 1 << 20);
      const json& e = f.required("extent");
      if (!e.is_array() || e.size() != 2) f.error_at("extent", "must be [[x0,y0,z0],[x1,y1,z1]]");
      vs.extent_lo_mm = vec3(e[0], file, "volume.extent[0]");
      vs.extent_hi_mm = vec3(e[1], file, "volume.extent[1]");
      if (!((vs.extent_hi_mm - vs.extent_lo_mm).minCoeff() > 0))
        f.error_at("extent", "the second corner must exceed the first along every axis");
      if (const json* s = f.optional("supersampling"))
        vs.supersampling = static_cast<int>(integer(*s, file, "volume.supersampling", 1, 64));
    }
  }
  f.finish();
}

Imager parse_imager(const json& j, size_t index, const std::string& file,
                    const std::filesystem::path& scene_file) {
  const std::string path = "imagers[" + std::to_string(index) + "]";
  Fields f(j, path, file);
  Imager im;
  im.name = string(f.required("name"), file, path + ".name");
  if (im.name.empty()) f.error_at("name", "must not be empty");
  const bool flat = f.has("detector"), pin = f.has("pinhole");
  if (flat == pin)
    f.error("give exactly one of \"detector\" (with \"source\") and \"pinhole\" (with \"T_w_s\")");
  auto pixels = [&](const json& v, const std::string& p, int& c, int& r) {
    if (!v.is_array() || v.size() != 2) fail(file, p + ": must be [columns, rows]");
    c = static_cast<int>(integer(v[0], file, p + "[0]", 1, 65536));
    r = static_cast<int>(integer(v[1], file, p + "[1]", 1, 65536));
  };
  auto spacing = [&](const json& v, const std::string& p, double& du, double& dv) {
    const auto s = numbers(v, file, p, 2);
    if (!(s[0] > 0) || !(s[1] > 0)) fail(file, p + ": must be > 0");
    du = s[0], dv = s[1];
  };
  if (flat) {
    im.source_w_mm = vec3(f.required("source"), file, path + ".source");
    const std::string dp = path + ".detector";
    Fields d(f.required("detector"), dp, file);
    im.center_w_mm = vec3(d.required("center"), file, dp + ".center");
    im.u_w = vec3(d.required("u"), file, dp + ".u");
    im.v_w = vec3(d.required("v"), file, dp + ".v");
    pixels(d.required("pixels"), dp + ".pixels", im.cols, im.rows);
    spacing(d.required("spacing"), dp + ".spacing", im.du_mm, im.dv_mm);
    d.finish();
    im.validate(file + ": " + dp);
  } else {
    const std::string pp = path + ".pinhole";
    Fields p(f.required("pinhole"), pp, file);
    const double fm = number(p.required("f"), file, pp + ".f");
    const double r0 = number(p.required("r0"), file, pp + ".r0");
    const double s0 = number(p.required("s0"), file, pp + ".s0");
    int c, r;
    double du, dv;
    pixels(p.required("pixels"), pp + ".pixels", c, r);
    spacing(p.required("spacing"), pp + ".spacing", du, dv);
    p.finish();
    const json& t = f.required("T_w_s");
    Mat4 T;
    if (t.is_array() && t.size() == 4 && t[0].is_array()) {
      for (int row = 0; row < 4; ++row) {
        const auto vals = numbers(t[row], file, path + ".T_w_s[" + std::to_string(row) + "]", 4);
        for (int col = 0; col < 4; ++col) T(row, col) = vals[col];
      }
    } else {
      const auto vals = numbers(t, file, path + ".T_w_s", 16);
      for (int n = 0; n < 16; ++n) T(n / 4, n % 4) = vals[n];
    }
    im = imager_from_pinhole(im.name, fm, r0, s0, c, r, du, dv, T, file + ": " + path);
    im.validate(file + ": " + path);
  }
  if (const json* d = f.optional("distortion")) {
    // Inline ({"kappa", "center_px", "H"}) or the path of a `drrlab calib distortion` MODEL.json.
    Distortion model;
    if (d->is_string()) {
      const std::filesystem::path model_file =
          resolve_scene_path(scene_file, string(*d, file, path + ".distortion"));
      std::ifstream in(model_file);
      if (!in) fail(file, path + ".distortion: cannot open " + model_file.string());
      json mj;
      try {
        mj = json::parse(in);
      } catch (const json::exception& e) {
        fail(model_file.string(), std::string("not valid JSON: ") + e.what());
      }
      model = distortion_from_json(mj, model_file.string(), "model", true);
    } else {
      model = distortion_from_json(*d, file, path + ".distortion", false);
    }
    model.origin_w_mm = im.pixel_center_w(0, 0);  // the undistorted pixel-(0, 0) centre
    im.distortion = model;
    im.validate(file + ": " + path);
  }
  f.finish();
  return im;
}

void parse_render(const json& j, Scene& scene, const std::string& file) {
  Fields f(j, "render", file);
  RenderSpec& r = scene.render;
  r.method = string(f.required("method"), file, "render.method");
  const RendererRegistry& methods = RendererRegistry::global();
  const RenderMethod* method = methods.find(r.method);
  if (!method)
    f.error_at("method", "unknown method \"" + r.method + "\" (known: " + methods.names_text() + ")");
  if (const json* d = f.optional("derivatives")) r.derivatives = boolean(*d, file, "render.derivatives");
  if (const json* c = f.optional("channels")) {
    if (!c->is_array() || c->empty()) f.error_at("channels", "must be a non-empty array of channel names");
    r.channels.clear();
    std::set<std::string> seen;
    for (size_t n = 0; n < c->size(); ++n) {
      const std::string name = string((*c)[n], file, "render.channels[" + std::to_string(n) + "]");
      if (name != "U" && name != "L" && name != "fluence")
        f.error_at("channels[" + std::to_string(n) + "]",
                   "unknown channel \"" + name + "\" (known: U, L, fluence)");
      if (!seen.insert(name).second) f.error_at("channels[" + std::to_string(n) + "]", "duplicate channel");
      r.channels.push_back(name);
    }
  }
  if (const json* s = f.optional("step_voxels")) {
    r.step_voxels = number(*s, file, "render.step_voxels");
    if (!(r.step_voxels > 0)) f.error_at("step_voxels", "must be > 0");
  }
  if (const json* p = f.optional("precision")) {
    r.precision = string(*p, file, "render.precision");
    if (r.precision != "float64" && r.precision != "float32")
      f.error_at("precision", "must be \"float64\" or \"float32\", got \"" + r.precision + "\"");
    if (r.precision == "float32" && !method->capabilities.float32) {
      std::string with;
      for (const auto& name : methods.names())
        if (methods.find(name)->capabilities.float32) with += (with.empty() ? "\"" : ", \"") + name + "\"";
      f.error_at("precision", "\"float32\" is implemented for method " + with + " only (method \"" +
                                  r.method + "\" computes in float64)");
    }
  }
  if (const json* t = f.optional("transgraph"))
    r.transgraph = resolve_scene_path(scene.file, string(*t, file, "render.transgraph"));
  if (const json* fl = f.optional("fluence")) {
    Fields ff(*fl, "render.fluence", file);
    if (const json* v = ff.optional("f0")) r.fluence_f0 = number(*v, file, "render.fluence.f0");
    if (const json* v = ff.optional("r0_mm")) r.fluence_r0_mm = number(*v, file, "render.fluence.r0_mm");
    if (!(r.fluence_r0_mm > 0)) ff.error_at("r0_mm", "must be > 0");
    ff.finish();
  }
  for (const std::string& name : methods.names()) {
    const RenderMethod* m = methods.find(name);
    if (m->settings_field.empty()) continue;
    const json* settings = f.optional(m->settings_field);
    if (!settings) continue;
    if (m != method)
      f.error_at(m->settings_field,
                 "belongs to method \"" + m->name + "\" (render.method is \"" + r.method + "\")");
    m->check_settings(*settings, file);
    r.method_settings = *settings;
  }
  if (method->capabilities.needs_file_field == "transgraph" && r.transgraph.empty())
    f.error_at("transgraph", "method \"" + r.method + "\" needs render.transgraph (the file to look up)");
  f.finish();
}

void parse_output(const json& j, Scene& scene, const std::string& file) {
  Fields f(j, "output", file);
  scene.output_path = resolve_scene_path(scene.file, string(f.required("path"), file, "output.path"));
  if (scene.output_path.extension() != ".exr") f.error_at("path", "must end in .exr");
  if (const json* c = f.optional("compression"))
    scene.output_compression =
        exr_compression_from_name(string(*c, file, "output.compression"), file + ": output.compression");
  if (const json* p = f.optional("per_pose")) scene.output_per_pose = boolean(*p, file, "output.per_pose");
  if (const json* p = f.optional("preview")) {
    Fields pf(*p, "output.preview", file);
    PreviewSpec ps;
    ps.path = resolve_scene_path(scene.file, string(pf.required("path"), file, "output.preview.path"));
    if (ps.path.extension() != ".png") pf.error_at("path", "must end in .png");
    if (const json* c = pf.optional("channel")) ps.channel = string(*c, file, "output.preview.channel");
    if (const json* w = pf.optional("window")) {
      const auto v = numbers(*w, file, "output.preview.window", 2);
      if (!(v[1] > v[0])) pf.error_at("window", "must be [lo, hi] with hi > lo");
      ps.window = std::make_pair(v[0], v[1]);
    }
    pf.finish();
    scene.preview = ps;
  }
  f.finish();
}

}  // namespace

Pose parse_pose_json(const json& j, const std::string& file, const std::string& path) {
  Fields f(j, path, file);
  Pose pose;
  const std::string p = string(f.required("parameterization"), file, path + ".parameterization");
  if (p == "euler")
    pose.parameterization = PoseParameterization::Euler;
  else if (p == "quaternion")
    pose.parameterization = PoseParameterization::Quaternion;
  else
    f.error_at("parameterization", "must be \"euler\" or \"quaternion\", got \"" + p + "\"");
  pose.values = numbers(f.required("values"), file, path + ".values", 0);
  if (const json* c = f.optional("center")) pose.center_w_mm = vec3(*c, file, path + ".center");
  f.finish();
  pose.validate(file + ": " + path);
  return pose;
}

bool RenderSpec::wants(const std::string& channel) const {
  for (const auto& c : channels)
    if (c == channel) return true;
  return false;
}

Scene parse_scene(const json& j, const std::filesystem::path& file_path) {
  const std::string file = file_path.string();
  Scene scene;
  scene.file = file_path;
  scene.json = j;
  Fields f(j, "", file);
  const std::string version = string(f.required("scene"), file, "scene");
  if (version != "drrlab-1")
    f.error_at("scene", "unsupported scene version \"" + version + "\" (this is drrlab-1)");
  parse_volume(f.required("volume"), scene, file);
  if (const json* a = f.optional("attenuation")) {
    Fields af(*a, "attenuation", file);
    const std::string model = string(af.required("model"), file, "attenuation.model");
    if (model == "hu")
      scene.attenuation = AttenuationModel::HU;
    else if (model == "mu")
      scene.attenuation = AttenuationModel::Mu;
    else
      af.error_at("model", "must be \"hu\" or \"mu\", got \"" + model + "\"");
    if (const json* m = af.optional("mu_water")) {
      scene.mu_water_per_mm = number(*m, file, "attenuation.mu_water");
      if (!(scene.mu_water_per_mm > 0)) af.error_at("mu_water", "must be > 0");
    }
    if (const json* m = af.optional("mu_air_per_mm")) {
      scene.mu_air_per_mm = number(*m, file, "attenuation.mu_air_per_mm");
      if (!(scene.mu_air_per_mm >= 0)) af.error_at("mu_air_per_mm", "must be >= 0 (1/mm)");
    }
    af.finish();
  }
  const json& imagers = f.required("imagers");
  if (!imagers.is_array() || imagers.empty()) f.error_at("imagers", "must be a non-empty array");
  std::set<std::string> names;
  for (size_t n = 0; n < imagers.size(); ++n) {
    scene.imagers.push_back(parse_imager(imagers[n], n, file, scene.file));
    if (!names.insert(scene.imagers.back().name).second)
      fail(file, "imagers[" + std::to_string(n) + "].name: duplicate imager name \"" +
                     scene.imagers.back().name + "\"");
  }
  const json& poses = f.required("poses");
  if (!poses.is_array() || poses.empty()) f.error_at("poses", "must be a non-empty array");
  for (size_t n = 0; n < poses.size(); ++n)
    scene.poses.push_back(parse_pose_json(poses[n], file, "poses[" + std::to_string(n) + "]"));
  parse_render(f.required("render"), scene, file);
  parse_output(f.required("output"), scene, file);
  // The transgraph section belongs to `drrlab transgraph build` (a later issue); it is
  // accepted here only as an object so that one scene can serve both commands.
  if (const json* t = f.optional("transgraph"))
    if (!t->is_object()) f.error_at("transgraph", "must be an object");
  // Likewise the registration section (../shared/register-v1.md; `drrlab register`, parsed by
  // src/registration/objective.h) and the simulation section (`drrlab simulate`,
  // src/registration/imaging_chain.h).
  for (const char* section : {"registration", "simulation"})
    if (const json* t = f.optional(section))
      if (!t->is_object()) f.error_at(section, "must be an object");
  f.finish();
  using Input = MethodCapabilities::Input;
  const RenderMethod* method = RendererRegistry::global().find(scene.render.method);
  require_mesh_support(*method, !scene.volume.meshes.empty(), file);
  const Input input = method->capabilities.input;
  if (!scene.volume.has_base()) {
    // Meshes alone: every method that composites meshes renders them.
  } else if (input == Input::kAnalyticPhantom && (!scene.volume.is_phantom || scene.volume.voxelize))
    fail(file, "render.method: \"" + scene.render.method +
                   "\" needs an analytic phantom volume (without \"voxels\")");
  if (input == Input::kVoxels && scene.volume.is_phantom && !scene.volume.voxelize)
    fail(file, "render.method: \"" + scene.render.method +
                   "\" needs a voxel volume: give volume.voxels and volume.extent to voxelise the phantom");
  if (scene.preview && !scene.render.wants(scene.preview->channel))
    fail(file, "output.preview.channel: \"" + scene.preview->channel + "\" is not among render.channels");
  return scene;
}

Scene read_scene_file(const std::filesystem::path& file) {
  std::ifstream in(file, std::ios::binary);
  if (!in) fail(file.string(), "cannot open scene file");
  json j;
  try {
    j = json::parse(in);
  } catch (const json::exception& e) {  // parse_error, and out_of_range for 1e999
    std::string what = e.what();
    for (auto& c : what)
      if (c == '\n') c = ' ';
    fail(file.string(), "not valid JSON: " + what);
  }
  return parse_scene(j, file);
}

json default_scene_json() {
  return json::parse(R"({
    "scene": "drrlab-1",
    "volume": { "phantom": "shepp-logan-modified", "scale_mm": 100.0 },
    "imagers": [
      { "name": "ap",
        "source": [0.0, -1000.0, 0.0],
        "detector": { "center": [0.0, 500.0, 0.0],
                      "u": [1.0, 0.0, 0.0], "v": [0.0, 0.0, -1.0],
                      "pixels": [256, 256], "spacing": [1.6, 1.6] } }
    ],
    "poses": [ { "parameterization": "euler", "values": [0, 0, 0, 0, 0, 0] } ],
    "render": { "method": "analytic", "channels": ["U", "L"] },
    "output": { "path": "out/shepp_logan_ap.exr",
                "preview": { "path": "out/shepp_logan_ap.png", "channel": "U" } }
  })");
}

std::filesystem::path output_path_for_pose(const std::filesystem::path& path, size_t pose, size_t count) {
  if (count <= 1) return path;
  std::filesystem::path out = path;
  out.replace_filename(path.stem().string() + pose_suffix(pose) + path.extension().string());
  return out;
}

}  // namespace drrlab
