// drrlab: scene files (scene-v1, ../shared/scene-v1.md) parsed strictly.
//
// Every field of the contract is read exactly as written there; unknown fields and
// missing required fields are errors naming the field's JSON path
// ("scene.json: imagers[0].detector.u: ..."). Relative paths are relative to the
// scene file. Additions beyond the contract (documented in the README):
//   volume.supersampling        voxelisation supersampling per axis (default 4)
//   volume.phantom: "shepp-logan" with volume.scale_mm (default 100) and
//                   volume.density_scale_per_mm (default 0.02)
//   render.channels             may list "U", "L" and "fluence"
//   render.fluence              {"f0": 1.0, "r0_mm": 1000.0} for eq. 3.7
//   output.preview              {"path": "a.png", "channel": "U", "window": [lo, hi]}
//   attenuation.mu_air_per_mm   attenuation of air outside the volume (default 0, >= 0)
//   volume.meshes[].shape       the built-in shapes of MeshShapeSpec (sphere, ellipsoid, cylinder, cup, box)
//   output.compression          "none" (default), "rle", "zips", "zip", "piz": the EXR compression (lossless)
//   output.per_pose             multi-pose scenes: true (default) one file per pose (a_0000.exr, ...), false
//   one
//                               multi-part file with a part "<imager>_<pose>" per imager and pose
//   imagers[].distortion        the imager's distortion (core/imaging_model.h, seed eq. 6.1-6.5):
//                               {"kappa", "center_px", "H"} inline, or the path of the MODEL.json that
//                               `drrlab calib distortion` writes
#pragma once

#include <array>
#include <filesystem>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>
#include <vector>

#include "core/image.h"
#include "core/imaging_model.h"
#include "core/volume.h"

namespace drrlab {

struct EllipsoidSpec {
  Vec3 center_mm = Vec3::Zero();
  Vec3 semi_axes_mm = Vec3::Ones();
  Vec3 rotation_deg = Vec3::Zero();
  double density_per_mm = 0.0;
};

// The most triangles a built-in shape may have (a larger request is an error, not an allocation).
inline constexpr int64_t kMaxMeshTriangles = int64_t{1} << 25;

// A built-in mesh shape (volume.meshes[i].shape; reference/mesh/mesh.h tessellates it). Fields by type:
//   sphere:    radius_mm, n_azimuth (64), n_polar (32)
//   ellipsoid: semi_axes_mm [a, b, c], n_azimuth (64), n_polar (32)
//   cylinder:  radius_mm, height_mm, n_azimuth (64), n_height (1)
//   cup:       outer_radius_mm, thickness_mm, rim_height_mm (0), n_azimuth (64), n_polar (32): the
//              seed's acetabular cup (chapter 8.2), a hemispherical shell, dome towards -z
//   box:       size_mm [x, y, z]
// centred at the mesh frame's origin, axis along z (defaults in brackets).
struct MeshShapeSpec {
  std::string type;
  double radius_mm = 0.0, height_mm = 0.0, thickness_mm = 0.0, rim_height_mm = 0.0;
  Vec3 semi_axes_mm = Vec3::Zero(), size_mm = Vec3::Zero();
  int n_azimuth = 64, n_polar = 32, n_height = 1;
};

// One entry of volume.meshes (scene-v1 "Mesh phantoms and implants"): a closed triangle mesh of constant
// attenuation, from a file (OBJ, PLY, STL) or a built-in shape, placed in the CT frame by T_ct_mesh.
struct MeshSpec {
  std::filesystem::path file;  // resolved against the scene folder; empty for a shape
  std::optional<MeshShapeSpec> shape;
  double mu_per_mm = 0.0;
  Mat4 T_ct_mesh = Mat4::Identity();  // mesh-frame mm -> CT mm (affine, invertible)
  std::string name;                   // the file, or "volume.meshes[i].shape" (messages, warnings)
};

struct VolumeSpec {
  // At most one of file / phantom; none when the volume is meshes only.
  std::filesystem::path file;  // resolved against the scene folder
  bool is_phantom = false;
  std::string phantom_name;  // "shepp-logan", "shepp-logan-modified" or "ellipsoids"
  std::vector<EllipsoidSpec> ellipsoids;
  double scale_mm = 100.0;
  double density_scale_per_mm = 0.02;
  // Voxelisation of a phantom (both or neither).
  bool voxelize = false;
  std::array<int64_t, 3> voxels{0, 0, 0};
  Vec3 extent_lo_mm = Vec3::Zero(), extent_hi_mm = Vec3::Zero();
  int supersampling = 4;
  std::vector<MeshSpec> meshes;  // volume.meshes, composited with the file or phantom (or alone)
  // Whether a voxel file or a phantom is given (false: the meshes alone are the volume).
  bool has_base() const { return is_phantom || !file.empty(); }
};

struct RenderSpec {
  std::string method = "exact";
  bool derivatives = false;
  std::vector<std::string> channels{"U"};
  double step_voxels = 0.5;
  // render.precision (addition): "float64" (default) or "float32", the per-pixel arithmetic of the
  // Transgraph lookup (the only method with a float32 path; reference/transgraph/fast_lookup.h).
  std::string precision = "float64";
  std::filesystem::path transgraph;
  // render.<field> of the method's own settings (RenderMethod::settings_field, e.g. render.gl),
  // already checked; null when absent.
  nlohmann::json method_settings;
  double fluence_f0 = 1.0;
  double fluence_r0_mm = 1000.0;
  bool wants(const std::string& channel) const;
};

struct PreviewSpec {
  std::filesystem::path path;
  std::string channel = "U";
  std::optional<std::pair<double, double>> window;
};

struct Scene {
  std::filesystem::path file;  // the scene file ("<embedded>" for built-in scenes)
  nlohmann::json json;         // as read (written into EXR headers)
  VolumeSpec volume;
  AttenuationModel attenuation = AttenuationModel::HU;
  double mu_water_per_mm = 0.02;
  // attenuation.mu_air_per_mm (addition, default 0): seed eq. 3.3, U += mu_air (|p3 - p0| - L) with L
  // the renderer's path length inside the volume's support (pipeline/pipeline.h render_scene).
  double mu_air_per_mm = 0.0;
  std::vector<Imager> imagers;
  std::vector<Pose> poses;
  RenderSpec render;
  std::filesystem::path output_path;
  // output.compression: "none" by default, by measurement (docs/datasets.md): on float32 DRRs zlib saves 4-7
  // %, PIZ 2-16 %, and either costs more than rendering an exact image on 2 cores
  ExrCompression output_compression = ExrCompression::none;
  bool output_per_pose = true;  // output.per_pose
  std::optional<PreviewSpec> preview;
};

// Parses and validates a scene. `file` is used for messages and to resolve relative
// paths. Throws drrlab::Error "<file>: <json.path>: <what is wrong>".
Scene parse_scene(const nlohmann::json& json, const std::filesystem::path& file);
Scene read_scene_file(const std::filesystem::path& file);
// A path field of the scene file `scene_file`: relative paths are relative to its folder (every section's
// paths: volume.file, render.transgraph, output.path, registration.images.<imager>.path, ...).
std::filesystem::path resolve_scene_path(const std::filesystem::path& scene_file, const std::string& p);
// Parses one pose object ({"parameterization", "values", "center"}) as strictly as the scene's
// poses[n]; `path` is its JSON path in messages ("poses[0]", "transgraph.nominal_pose"). Throws
// drrlab::Error "<file>: <path>.<field>: <what is wrong>".
Pose parse_pose_json(const nlohmann::json& j, const std::string& file, const std::string& path);

// The README's main job: the built-in 3D Shepp-Logan phantom rendered analytically
// by an AP imager (source 1000 mm before the isocentre, detector 500 mm behind it).
nlohmann::json default_scene_json();

// Output path for pose index `pose` of `count`: ap.exr -> ap_0000.exr when count > 1.
std::filesystem::path output_path_for_pose(const std::filesystem::path& path, size_t pose, size_t count);

}  // namespace drrlab
