// Tests for src/scene: the scene-v1 example parses with its exact values, pinhole and
// flat-panel imagers agree, phantom volumes, strictness (every error names the file and
// the JSON path), output paths per pose and the built-in default scene.
#include "core/scene.h"

#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <functional>
#include <limits>
#include <string>
#include <vector>

#include "core/error.h"
#include "core/phantom.h"
#include "tests/test_util.h"

namespace drrlab {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;
using test::scratch_dir;
using test::write_text;

// The example of ../shared/scene-v1.md, verbatim.
constexpr const char* kExampleScene = R"({
  "scene": "drrlab-1",
  "volume": { "file": "../shared/data/abdomen_pelvis_ct_3mm.nii.gz" },
  "attenuation": { "model": "hu", "mu_water": 0.02 },
  "imagers": [
    { "name": "ap",
      "source": [-3.54, -1161.32, 260.80],
      "detector": { "center": [-3.54, 338.68, 260.80],
                    "u": [1.0, 0.0, 0.0], "v": [0.0, 0.0, -1.0],
                    "pixels": [256, 256], "spacing": [1.6, 1.6] } }
  ],
  "poses": [ { "parameterization": "euler", "values": [0, 0, 0, 0, 0, 0],
               "center": [-3.54, -161.32, 260.80] } ],
  "render": { "method": "exact", "derivatives": false },
  "output": { "path": "out/ap.exr" }
})";

json example() { return json::parse(kExampleScene); }

// A small analytic scene (one ellipsoid, analytic method) to build variants on.
json analytic_scene() {
  json j = example();
  j["volume"] = json::parse(R"({ "phantom": { "ellipsoids": [
      { "center": [0, 0, 0], "semi_axes": [50, 40, 30], "density": 0.02 } ] } })");
  j.erase("attenuation");
  j["render"] = json::parse(R"({ "method": "analytic" })");
  return j;
}

std::string one_line(const std::string& s) {
  return s.find('\n') == std::string::npos ? "" : "message has a newline";
}

// Writes `j` to a scratch scene file and reads it, expecting a drrlab::Error whose message
// contains the file's path and every needle. Returns the message.
std::string expect_scene_error(const json& j, const std::vector<std::string>& needles,
                               const std::string& file_name = "bad_scene.json") {
  const fs::path file = scratch_dir() / file_name;
  write_text(file, j.dump(2));
  try {
    read_scene_file(file);
    ADD_FAILURE() << "no drrlab::Error for " << j.dump();
    return "";
  } catch (const Error& e) {
    const std::string message = e.what();
    EXPECT_EQ(one_line(message), "") << message;
    EXPECT_NE(message.find(file.string()), std::string::npos) << message;
    for (const auto& needle : needles) EXPECT_NE(message.find(needle), std::string::npos) << message;
    return message;
  }
}

// Same on raw text (for what JSON values cannot express).
std::string expect_text_error(const std::string& text, const std::vector<std::string>& needles) {
  const fs::path file = scratch_dir() / "bad_text.json";
  write_text(file, text);
  try {
    read_scene_file(file);
    ADD_FAILURE() << "no drrlab::Error for " << text;
    return "";
  } catch (const Error& e) {
    const std::string message = e.what();
    EXPECT_EQ(one_line(message), "") << message;
    EXPECT_NE(message.find(file.string()), std::string::npos) << message;
    for (const auto& needle : needles) EXPECT_NE(message.find(needle), std::string::npos) << message;
    return message;
  } catch (const std::exception& e) {
    ADD_FAILURE() << "a non-drrlab exception escaped read_scene_file: " << e.what();
    return "";
  }
}

json with(json j, const std::string& pointer, const json& value) {
  j[json::json_pointer(pointer)] = value;
  return j;
}

json without(json j, const std::string& pointer) {
  const json::json_pointer p(pointer);
  j[p.parent_pointer()].erase(p.back());
  return j;
}

// ---------------------------------------------------------------------------------
// The example scene
// ---------------------------------------------------------------------------------

TEST(SceneExample, ParsesWithTheExactValues) {
  const fs::path root = scratch_dir();
  const fs::path dir = root / "scenes";
  const fs::path file = dir / "ap.json";
  write_text(file, kExampleScene);
  const Scene s = read_scene_file(file);
  EXPECT_EQ(s.file, file);
  EXPECT_EQ(s.json, example());

  EXPECT_FALSE(s.volume.is_phantom);
  EXPECT_EQ(s.volume.file, dir / "../shared/data/abdomen_pelvis_ct_3mm.nii.gz");
  EXPECT_EQ(s.volume.file.lexically_normal(), root / "shared/data/abdomen_pelvis_ct_3mm.nii.gz");
  EXPECT_EQ(s.attenuation, AttenuationModel::HU);
  EXPECT_EQ(s.mu_water_per_mm, 0.02);

  ASSERT_EQ(s.imagers.size(), 1u);
  const Imager& im = s.imagers[0];
  EXPECT_EQ(im.name, "ap");
  EXPECT_EQ(im.source_w_mm, Vec3(-3.54, -1161.32, 260.80));
  EXPECT_EQ(im.center_w_mm, Vec3(-3.54, 338.68, 260.80));
  EXPECT_EQ(im.u_w, Vec3(1, 0, 0));
  EXPECT_EQ(im.v_w, Vec3(0, 0, -1));
  EXPECT_EQ(im.cols, 256);
  EXPECT_EQ(im.rows, 256);
  EXPECT_EQ(im.du_mm, 1.6);
  EXPECT_EQ(im.dv_mm, 1.6);

  ASSERT_EQ(s.poses.size(), 1u);
  const Pose& p = s.poses[0];
  EXPECT_EQ(p.parameterization, PoseParameterization::Euler);
  EXPECT_EQ(p.values, (std::vector<double>{0, 0, 0, 0, 0, 0}));
  EXPECT_EQ(p.center_w_mm, Vec3(-3.54, -161.32, 260.80));
  EXPECT_EQ(p.T_ct_w().matrix(), Mat4::Identity());

  EXPECT_EQ(s.render.method, "exact");
  EXPECT_FALSE(s.render.derivatives);
  EXPECT_EQ(s.render.channels, (std::vector<std::string>{"U"}));
  EXPECT_TRUE(s.render.wants("U"));
  EXPECT_FALSE(s.render.wants("L"));
  EXPECT_EQ(s.output_path, dir / "out/ap.exr");
  EXPECT_FALSE(s.preview.has_value());
}

TEST(SceneExample, GeometryIsTheDocumentedApView) {
  const Scene s = parse_scene(example(), "scene.json");
  const Imager& im = s.imagers[0];
  const Vec3 iso(-3.54, -161.32, 260.80);
  EXPECT_TRUE(std::abs((iso - im.source_w_mm).norm() - 1000.0) < 1e-9);
  EXPECT_TRUE(std::abs((im.center_w_mm - iso).norm() - 500.0) < 1e-9);
  // Without a folder in the file name, relative paths stay as written.
  EXPECT_EQ(s.output_path, fs::path("out/ap.exr"));
}

TEST(SceneExample, AbsolutePathsAreKept) {
  json j = example();
  j["output"]["path"] = "/tmp/drrlab_abs/ap.exr";
  j["volume"]["file"] = "/data/ct.nii.gz";
  const Scene s = parse_scene(j, "/some/folder/scene.json");
  EXPECT_EQ(s.output_path, fs::path("/tmp/drrlab_abs/ap.exr"));
  EXPECT_EQ(s.volume.file, fs::path("/data/ct.nii.gz"));
}

TEST(SceneExample, OptionalFieldsAreRead) {
  json j = example();
  j["attenuation"] = json::parse(R"({ "model": "mu" })");
  j["render"] = json::parse(R"({ "method": "sampled", "derivatives": true, "channels": ["L", "U"],
                                 "step_voxels": 0.25 })");
  j["poses"].push_back(
      json::parse(R"({ "parameterization": "quaternion", "values": [1, 2, 3, 2, 0, 0, 0] })"));
  const Scene s = parse_scene(j, "x/scene.json");
  EXPECT_EQ(s.attenuation, AttenuationModel::Mu);
  EXPECT_EQ(s.render.method, "sampled");
  EXPECT_TRUE(s.render.derivatives);
  EXPECT_EQ(s.render.channels, (std::vector<std::string>{"L", "U"}));
  EXPECT_EQ(s.render.step_voxels, 0.25);
  ASSERT_EQ(s.poses.size(), 2u);
  EXPECT_EQ(s.poses[1].parameterization, PoseParameterization::Quaternion);
  EXPECT_EQ(s.poses[1].center_w_mm, Vec3::Zero());
  EXPECT_EQ(s.poses[1].translation_mm(), Vec3(1, 2, 3));
  EXPECT_EQ(s.poses[1].rotation(), Mat3::Identity());
}

// render.precision (addition): "float64" by default; "float32" for the Transgraph only.
TEST(SceneExample, PrecisionIsFloat64UnlessTheTransgraphAsksForFloat32) {
  json j = example();
  EXPECT_EQ(parse_scene(j, "x/scene.json").render.precision, "float64");
  j["render"] = json::parse(R"({ "method": "transgraph", "transgraph": "t.tg", "precision": "float32" })");
  EXPECT_EQ(parse_scene(j, "x/scene.json").render.precision, "float32");
  expect_scene_error(with(j, "/render/precision", "float16"), {"render.precision", "float64", "float32"});
  expect_scene_error(with(j, "/render/precision", 32), {"render.precision"});
  json exact = example();
  exact["render"]["precision"] = "float32";
  expect_scene_error(exact, {"render.precision", "transgraph", "exact"});
}

// ---------------------------------------------------------------------------------
// Pinhole imagers
// ---------------------------------------------------------------------------------

// The example's AP imager in pinhole form: S at the source, S's x = u, y = v, z = u x v
// (= +y of W, towards the detector), f = 1500 mm, r0 = s0 = 255/2 * 1.6 = 204 mm.
json pinhole_imager(bool nested) {
  const double T[4][4] = {{1, 0, 0, -3.54}, {0, 0, 1, -1161.32}, {0, -1, 0, 260.80}, {0, 0, 0, 1}};
  json t = json::array();
  for (int r = 0; r < 4; ++r)
    for (int c = 0; c < 4; ++c) {
      if (nested) {
        if (c == 0) t.push_back(json::array());
        t[r].push_back(T[r][c]);
      } else {
        t.push_back(T[r][c]);
      }
    }
  json im = json::parse(R"({ "name": "ap",
      "pinhole": { "f": 1500.0, "r0": 204.0, "s0": 204.0, "pixels": [256, 256], "spacing": [1.6, 1.6] } })");
  im["T_w_s"] = t;
  return im;
}

TEST(ScenePinhole, SixteenNumbersAndNestedRowsAgree) {
  json flat16 = example(), nested = example();
  flat16["imagers"][0] = pinhole_imager(false);
  nested["imagers"][0] = pinhole_imager(true);
  ASSERT_EQ(flat16["imagers"][0]["T_w_s"].size(), 16u);
  ASSERT_TRUE(nested["imagers"][0]["T_w_s"][0].is_array());
  const Scene a = parse_scene(flat16, "a.json"), b = parse_scene(nested, "b.json");
  const Imager &ia = a.imagers[0], &ib = b.imagers[0];
  EXPECT_EQ(ia.name, "ap");
  EXPECT_EQ(ia.source_w_mm, ib.source_w_mm);
  EXPECT_EQ(ia.center_w_mm, ib.center_w_mm);
  EXPECT_EQ(ia.u_w, ib.u_w);
  EXPECT_EQ(ia.v_w, ib.v_w);
  EXPECT_EQ(ia.cols, ib.cols);
  EXPECT_EQ(ia.rows, ib.rows);
  EXPECT_EQ(ia.source_w_mm, Vec3(-3.54, -1161.32, 260.80));
}

TEST(ScenePinhole, MatchesTheEquivalentFlatPanelScene) {
  json pin = example();
  pin["imagers"][0] = pinhole_imager(true);
  const Scene sp = parse_scene(pin, "pin.json");
  const Scene sf = parse_scene(example(), "flat.json");
  const Imager &p = sp.imagers[0], &f = sf.imagers[0];
  EXPECT_EQ(p.cols, f.cols);
  EXPECT_EQ(p.rows, f.rows);
  EXPECT_TRUE((p.source_w_mm - f.source_w_mm).norm() < 1e-12);
  EXPECT_TRUE((p.u_w - f.u_w).norm() < 1e-15);
  EXPECT_TRUE((p.v_w - f.v_w).norm() < 1e-15);
  double worst = 0.0;
  for (int r = 0; r < f.rows; ++r)
    for (int c = 0; c < f.cols; ++c)
      worst = std::max(worst, (p.pixel_center_w(c, r) - f.pixel_center_w(c, r)).norm());
  EXPECT_TRUE(worst < 1e-12) << worst;
}

TEST(ScenePinhole, RejectsBadPinholes) {
  json j = example();
  j["imagers"][0] = pinhole_imager(true);
  expect_scene_error(with(j, "/imagers/0/pinhole/f", 0.0), {"imagers[0]", "pinhole.f"});
  expect_scene_error(with(j, "/imagers/0/pinhole/f", -10.0), {"imagers[0]", "pinhole.f"});
  expect_scene_error(with(j, "/imagers/0/T_w_s/0/0", 2.0), {"imagers[0]", "rigid"});
  expect_scene_error(with(j, "/imagers/0/T_w_s/2/1", 1.0), {"imagers[0]", "rigid"});  // reflection
  expect_scene_error(with(j, "/imagers/0/T_w_s/3/3", 2.0), {"imagers[0]", "last row"});
  expect_scene_error(with(j, "/imagers/0/T_w_s/1", json::array({0, 0, 1})), {"imagers[0].T_w_s[1]", "4"});
  expect_scene_error(with(j, "/imagers/0/T_w_s", json::array({1, 0, 0})), {"imagers[0].T_w_s", "16"});
  expect_scene_error(without(j, "/imagers/0/T_w_s"), {"imagers[0].T_w_s", "missing"});
  expect_scene_error(without(j, "/imagers/0/pinhole/r0"), {"imagers[0].pinhole.r0", "missing"});
  expect_scene_error(with(j, "/imagers/0/pinhole/focal", 1.0), {"imagers[0].pinhole.focal", "unknown field"});
  // A pinhole imager has no "source", a flat-panel one no "T_w_s".
  expect_scene_error(with(j, "/imagers/0/source", json::array({0, 0, 0})),
                     {"imagers[0].source", "unknown field"});
  expect_scene_error(with(example(), "/imagers/0/T_w_s", pinhole_imager(true)["T_w_s"]),
                     {"imagers[0].T_w_s", "unknown field"});
  // Both forms at once.
  expect_scene_error(with(j, "/imagers/0/detector", example()["imagers"][0]["detector"]),
                     {"imagers[0]", "exactly one"});
}

// ---------------------------------------------------------------------------------
// Phantom volumes
// ---------------------------------------------------------------------------------

TEST(ScenePhantom, EllipsoidList) {
  json j = analytic_scene();
  j["volume"]["phantom"]["ellipsoids"].push_back(json::parse(R"({
      "center": [1, -2, 3.5], "semi_axes": [10, 20, 30], "rotation_deg": [10, 20, 30],
      "density": -0.005 })"));
  const Scene s = parse_scene(j, "e.json");
  EXPECT_TRUE(s.volume.is_phantom);
  EXPECT_TRUE(s.volume.file.empty());
  EXPECT_EQ(s.volume.phantom_name, "ellipsoids");
  EXPECT_FALSE(s.volume.voxelize);
  ASSERT_EQ(s.volume.ellipsoids.size(), 2u);
  EXPECT_EQ(s.volume.ellipsoids[0].center_mm, Vec3(0, 0, 0));
  EXPECT_EQ(s.volume.ellipsoids[0].semi_axes_mm, Vec3(50, 40, 30));
  EXPECT_EQ(s.volume.ellipsoids[0].rotation_deg, Vec3::Zero());
  EXPECT_EQ(s.volume.ellipsoids[0].density_per_mm, 0.02);
  EXPECT_EQ(s.volume.ellipsoids[1].center_mm, Vec3(1, -2, 3.5));
  EXPECT_EQ(s.volume.ellipsoids[1].semi_axes_mm, Vec3(10, 20, 30));
  EXPECT_EQ(s.volume.ellipsoids[1].rotation_deg, Vec3(10, 20, 30));
  EXPECT_EQ(s.volume.ellipsoids[1].density_per_mm, -0.005);
  EXPECT_EQ(s.render.method, "analytic");
}

TEST(ScenePhantom, SheppLoganByName) {
  json j = analytic_scene();
  j["volume"] = json::parse(R"({ "phantom": "shepp-logan" })");
  const Scene s = parse_scene(j, "sl.json");
  EXPECT_TRUE(s.volume.is_phantom);
  EXPECT_EQ(s.volume.phantom_name, "shepp-logan");
  EXPECT_TRUE(s.volume.ellipsoids.empty());
  EXPECT_EQ(s.volume.scale_mm, 100.0);
  EXPECT_EQ(s.volume.density_scale_per_mm, 0.02);
  j["volume"] = json::parse(R"({ "phantom": "shepp-logan", "scale_mm": 80, "density_scale_per_mm": 0.03 })");
  const Scene s2 = parse_scene(j, "sl.json");
  EXPECT_EQ(s2.volume.scale_mm, 80.0);
  EXPECT_EQ(s2.volume.density_scale_per_mm, 0.03);
  expect_scene_error(with(j, "/volume/phantom", "shepp_logan"), {"volume.phantom", "unknown phantom"});
  expect_scene_error(with(j, "/volume/scale_mm", 0), {"volume.scale_mm", "> 0"});
}

TEST(ScenePhantom, VoxelsAndExtentVoxelise) {
  json j = analytic_scene();
  j["volume"]["voxels"] = json::array({64, 32, 16});
  j["volume"]["extent"] = json::parse("[[-64, -32, -16], [64, 32, 16.5]]");
  j["render"]["method"] = "exact";
  const Scene s = parse_scene(j, "v.json");
  EXPECT_TRUE(s.volume.is_phantom);
  EXPECT_TRUE(s.volume.voxelize);
  EXPECT_EQ(s.volume.voxels, (std::array<int64_t, 3>{64, 32, 16}));
  EXPECT_EQ(s.volume.extent_lo_mm, Vec3(-64, -32, -16));
  EXPECT_EQ(s.volume.extent_hi_mm, Vec3(64, 32, 16.5));
  EXPECT_EQ(s.volume.supersampling, 4);
  j["volume"]["supersampling"] = 2;
  EXPECT_EQ(parse_scene(j, "v.json").volume.supersampling, 2);
  // The trilinear and sampled methods also take a voxelised phantom.
  EXPECT_EQ(parse_scene(with(j, "/render/method", "trilinear"), "v.json").render.method, "trilinear");
  // Shepp-Logan by name voxelised.
  json sl = j;
  sl["volume"]["phantom"] = "shepp-logan";
  EXPECT_EQ(parse_scene(sl, "v.json").volume.phantom_name, "shepp-logan");
}

TEST(ScenePhantom, RejectsBadVoxelisation) {
  json j = analytic_scene();
  j["volume"]["voxels"] = json::array({8, 8, 8});
  j["volume"]["extent"] = json::parse("[[-1, -1, -1], [1, 1, 1]]");
  j["render"]["method"] = "exact";
  expect_scene_error(without(j, "/volume/extent"), {"volume", "go together"});
  expect_scene_error(without(j, "/volume/voxels"), {"volume", "go together"});
  expect_scene_error(with(j, "/volume/voxels/1", 0), {"volume.voxels[1]"});
  expect_scene_error(with(j, "/volume/voxels/2", 2.5), {"volume.voxels[2]", "integer"});
  expect_scene_error(with(j, "/volume/voxels", json::array({8, 8})), {"volume.voxels", "3"});
  expect_scene_error(with(j, "/volume/extent/1/0", -2), {"volume.extent", "exceed"});
  expect_scene_error(with(j, "/volume/supersampling", 0), {"volume.supersampling"});
  expect_scene_error(with(j, "/volume/phantom/ellipsoids/0/semi_axes/1", 0),
                     {"volume.phantom.ellipsoids[0].semi_axes"});
  expect_scene_error(with(j, "/volume/phantom/ellipsoids", json::array()), {"volume.phantom.ellipsoids"});
  expect_scene_error(with(j, "/volume/phantom/ellipsoids/0/colour", 1),
                     {"volume.phantom.ellipsoids[0].colour", "unknown field"});
  expect_scene_error(without(j, "/volume/phantom/ellipsoids/0/density"),
                     {"volume.phantom.ellipsoids[0].density", "missing"});
  // A file volume has no voxelisation fields.
  json f = example();
  f["volume"]["supersampling"] = 2;
  expect_scene_error(f, {"volume.supersampling", "unknown field"});
}

TEST(ScenePhantom, AnalyticMethodWithoutAPhantomIsRefused) {
  expect_scene_error(with(example(), "/render/method", "analytic"), {"render.method", "analytic"});
  // Nor with a voxelised phantom.
  json j = analytic_scene();
  j["volume"]["voxels"] = json::array({8, 8, 8});
  j["volume"]["extent"] = json::parse("[[-1, -1, -1], [1, 1, 1]]");
  expect_scene_error(j, {"render.method", "analytic"});
}

TEST(ScenePhantom, ExactMethodWithANonVoxelisedPhantomIsRefused) {
  for (const char* method : {"exact", "trilinear", "sampled"})
    expect_scene_error(with(analytic_scene(), "/render/method", method), {"render.method", method, "voxels"});
  json sl = analytic_scene();
  sl["volume"] = json::parse(R"({ "phantom": "shepp-logan" })");
  expect_scene_error(with(sl, "/render/method", "exact"), {"render.method", "exact"});
}

// ---------------------------------------------------------------------------------
// Strictness: every error names the file and the JSON path
// ---------------------------------------------------------------------------------

TEST(SceneStrictness, UnknownTopLevelField) {
  expect_scene_error(with(example(), "/imager", json::array()), {"imager", "unknown field"});
  expect_scene_error(with(example(), "/comment", "x"), {"comment", "unknown field"});
}

TEST(SceneStrictness, UnknownNestedField) {
  // The typo next to the right field.
  expect_scene_error(with(example(), "/imagers/0/detector/centre", json::array({0, 0, 0})),
                     {"imagers[0].detector.centre", "unknown field"});
  // The typo instead of the right field: the missing field is named (nothing passes silently).
  json typo = example();
  typo["imagers"][0]["detector"]["centre"] = typo["imagers"][0]["detector"]["center"];
  typo["imagers"][0]["detector"].erase("center");
  expect_scene_error(typo, {"imagers[0].detector.cent"});
  expect_scene_error(with(example(), "/render/derivative", true), {"render.derivative", "unknown field"});
  expect_scene_error(with(example(), "/output/paths", "a.exr"), {"output.paths", "unknown field"});
  expect_scene_error(with(example(), "/volume/files", "a.nii"), {"volume.files", "unknown field"});
  expect_scene_error(with(example(), "/poses/0/centre", json::array({0, 0, 0})),
                     {"poses[0].centre", "unknown field"});
  expect_scene_error(with(example(), "/imagers/0/sourcee", json::array({0, 0, 0})),
                     {"imagers[0].sourcee", "unknown field"});
  expect_scene_error(with(example(), "/attenuation/mu", 0.02), {"attenuation.mu", "unknown field"});
}

TEST(SceneStrictness, MissingRequiredFields) {
  const std::vector<std::pair<std::string, std::string>> cases = {
      {"/scene", "scene"},
      {"/volume", "volume"},
      {"/imagers", "imagers"},
      {"/poses", "poses"},
      {"/render", "render"},
      {"/output", "output"},
      {"/imagers/0/name", "imagers[0].name"},
      {"/imagers/0/source", "imagers[0].source"},
      {"/imagers/0/detector/center", "imagers[0].detector.center"},
      {"/imagers/0/detector/u", "imagers[0].detector.u"},
      {"/imagers/0/detector/v", "imagers[0].detector.v"},
      {"/imagers/0/detector/pixels", "imagers[0].detector.pixels"},
      {"/imagers/0/detector/spacing", "imagers[0].detector.spacing"},
      {"/poses/0/parameterization", "poses[0].parameterization"},
      {"/poses/0/values", "poses[0].values"},
      {"/render/method", "render.method"},
      {"/output/path", "output.path"},
      {"/attenuation/model", "attenuation.model"},
  };
  for (const auto& [pointer, path] : cases) {
    SCOPED_TRACE(pointer);
    expect_scene_error(without(example(), pointer), {path + ": missing required field"});
  }
  // Neither form of a volume or an imager.
  expect_scene_error(without(example(), "/volume/file"), {"volume", "\"file\", \"phantom\" or \"meshes\""});
  expect_scene_error(without(example(), "/imagers/0/detector"), {"imagers[0]", "exactly one"});
}

TEST(SceneStrictness, WrongSceneVersion) {
  expect_scene_error(with(example(), "/scene", "drrlab-2"), {"scene", "drrlab-2", "unsupported"});
  expect_scene_error(with(example(), "/scene", "drrlab-1.0"), {"scene", "unsupported"});
}

TEST(SceneStrictness, WrongTypes) {
  const std::vector<std::tuple<std::string, json, std::string>> cases = {
      {"/scene", 1, "scene: must be a string"},
      {"/volume", "ct.nii", "volume: must be an object"},
      {"/volume/file", 3, "volume.file: must be a string"},
      {"/imagers", json::object(), "imagers: must be a non-empty array"},
      {"/imagers", json::array(), "imagers: must be a non-empty array"},
      {"/imagers/0", "ap", "imagers[0]: must be an object"},
      {"/imagers/0/name", 5, "imagers[0].name: must be a string"},
      {"/imagers/0/source", "origin", "imagers[0].source: must be an array"},
      {"/imagers/0/source/0", "-3.54", "imagers[0].source[0]: must be a number"},
      {"/imagers/0/source/1", nullptr, "imagers[0].source[1]: must be a number"},
      {"/imagers/0/source", json::array({1, 2}), "imagers[0].source: must have 3 numbers"},
      {"/imagers/0/detector", json::array(), "imagers[0].detector: must be an object"},
      {"/imagers/0/detector/u", json::array({1, 0, 0, 0}), "imagers[0].detector.u: must have 3 numbers"},
      {"/imagers/0/detector/pixels", 256, "imagers[0].detector.pixels: must be [columns, rows]"},
      {"/imagers/0/detector/pixels/0", "256", "imagers[0].detector.pixels[0]: must be an integer"},
      {"/imagers/0/detector/pixels/1", 255.5, "imagers[0].detector.pixels[1]: must be an integer"},
      {"/imagers/0/detector/pixels/1", 0, "imagers[0].detector.pixels[1]: must be between"},
      {"/imagers/0/detector/pixels/0", -4, "imagers[0].detector.pixels[0]: must be between"},
      {"/imagers/0/detector/spacing", 1.6, "imagers[0].detector.spacing: must be an array"},
      {"/imagers/0/detector/spacing/0", 0, "imagers[0].detector.spacing: must be > 0"},
      {"/imagers/0/detector/spacing/1", -1.6, "imagers[0].detector.spacing: must be > 0"},
      {"/poses", json::object(), "poses: must be a non-empty array"},
      {"/poses", json::array(), "poses: must be a non-empty array"},
      {"/poses/0/parameterization", "euler-zyx",
       "poses[0].parameterization: must be \"euler\" or \"quaternion\""},
      {"/poses/0/parameterization", 0, "poses[0].parameterization: must be a string"},
      {"/poses/0/values", "0 0 0 0 0 0", "poses[0].values: must be an array"},
      {"/poses/0/values/3", true, "poses[0].values[3]: must be a number"},
      {"/poses/0/center", json::array({0, 0}), "poses[0].center: must have 3 numbers"},
      {"/render", "exact", "render: must be an object"},
      {"/render/method", 1, "render.method: must be a string"},
      {"/render/derivatives", "false", "render.derivatives: must be true or false"},
      {"/render/derivatives", 0, "render.derivatives: must be true or false"},
      {"/render/channels", "U", "render.channels: must be a non-empty array"},
      {"/render/channels", json::array(), "render.channels: must be a non-empty array"},
      {"/render/channels", json::array({1}), "render.channels[0]: must be a string"},
      {"/output/path", json::array({"a.exr"}), "output.path: must be a string"},
      {"/attenuation/model", "HU", "attenuation.model: must be \"hu\" or \"mu\""},
      {"/attenuation/mu_water", "0.02", "attenuation.mu_water: must be a number"},
      {"/attenuation/mu_water", 0, "attenuation.mu_water: must be > 0"},
  };
  for (const auto& [pointer, value, needle] : cases) {
    SCOPED_TRACE(pointer + " = " + value.dump());
    expect_scene_error(with(example(), pointer, value), {needle});
  }
  // The top level itself.
  expect_scene_error(json::array({example()}), {"must be an object"});
}

TEST(SceneStrictness, NonFiniteNumbers) {
  // JSON text has no NaN or inf; a value built in memory can still hold one.
  json j = example();
  j["imagers"][0]["source"][2] = std::numeric_limits<double>::infinity();
  try {
    parse_scene(j, "mem.json");
    ADD_FAILURE() << "inf accepted";
  } catch (const Error& e) {
    const std::string m = e.what();
    EXPECT_NE(m.find("mem.json"), std::string::npos) << m;
    EXPECT_NE(m.find("imagers[0].source[2]"), std::string::npos) << m;
    EXPECT_NE(m.find("finite"), std::string::npos) << m;
  }
  j = example();
  j["poses"][0]["values"][4] = std::numeric_limits<double>::quiet_NaN();
  try {
    parse_scene(j, "mem.json");
    ADD_FAILURE() << "NaN accepted";
  } catch (const Error& e) {
    const std::string m = e.what();
    EXPECT_NE(m.find("poses[0].values[4]"), std::string::npos) << m;
  }
  // NaN is not JSON: a plain parse error naming the file.
  std::string text = kExampleScene;
  text.replace(text.find("\"mu_water\": 0.02"), 16, "\"mu_water\": NaN");
  expect_text_error(text, {"not valid JSON"});
}

// BUG: src/scene.cpp read_scene_file (line ~360) catches only json::parse_error, but
// nlohmann 3.11 rejects a number too large for a double (1e999) with json::out_of_range
// (406 "number overflow parsing '1e999'"), which escapes as a non-drrlab exception whose
// message names neither the file nor the field. Expected: drrlab::Error naming the file.
TEST(SceneStrictness, HugeNumberLiteralIsAnError) {
  std::string text = kExampleScene;
  text.replace(text.find("\"mu_water\": 0.02"), 16, "\"mu_water\": 1e999");
  expect_text_error(text, {});
  std::string neg = kExampleScene;
  neg.replace(neg.find("260.80],\n      \"detector\""), 6, "-1e999");
  expect_text_error(neg, {});
}

TEST(SceneStrictness, TinyNumberLiteralUnderflowsToZero) {
  // 1e-999 is representable as 0 (no error); as a spacing it is then refused as not > 0.
  std::string text = kExampleScene;
  text.replace(text.find("\"spacing\": [1.6, 1.6]"), 21, "\"spacing\": [1e-999, 1.6]");
  expect_text_error(text, {"imagers[0].detector.spacing"});
}

TEST(SceneStrictness, NonOrthonormalDetectorAxes) {
  expect_scene_error(with(example(), "/imagers/0/detector/u", json::array({1.001, 0, 0})),
                     {"imagers[0].detector", "u", "unit norm"});
  expect_scene_error(with(example(), "/imagers/0/detector/v", json::array({0, 0, -0.999})),
                     {"imagers[0].detector", "v", "unit norm"});
  const double c = std::sqrt(1.0 - 1e-4);
  expect_scene_error(with(example(), "/imagers/0/detector/v", json::array({0.01, 0, -c})),
                     {"imagers[0].detector", "orthogonal"});
  expect_scene_error(with(example(), "/imagers/0/detector/v", json::array({1, 0, 0})),
                     {"imagers[0].detector", "orthogonal"});
  expect_scene_error(with(example(), "/imagers/0/detector/u", json::array({0, 0, 0})),
                     {"imagers[0].detector", "unit norm"});
}

TEST(SceneStrictness, ZeroQuaternionPose) {
  json j = example();
  j["poses"][0] = json::parse(R"({ "parameterization": "quaternion", "values": [0, 0, 0, 0, 0, 0, 0] })");
  expect_scene_error(j, {"poses[0]", "zero norm"});
  j["poses"][0]["values"] = json::array({1, 2, 3, 0, -0.0, 0, 0});
  expect_scene_error(j, {"poses[0]", "zero norm"});
  // Tiny but non-zero is fine.
  j["poses"][0]["values"] = json::array({1, 2, 3, 1e-300, 0, 0, 0});
  EXPECT_EQ(parse_scene(j, "q.json").poses[0].rotation(), Mat3::Identity());
}

TEST(SceneStrictness, EulerPoseWithSevenValues) {
  expect_scene_error(with(example(), "/poses/0/values", json::array({0, 0, 0, 0, 0, 0, 0})),
                     {"poses[0]", "values", "6", "7"});
  json q = example();
  q["poses"][0]["parameterization"] = "quaternion";  // with 6 values
  expect_scene_error(q, {"poses[0]", "values", "7", "6"});
  // The error names the right pose.
  json two = example();
  two["poses"].push_back(two["poses"][0]);
  two["poses"][1]["values"] = json::array({0, 0, 0});
  expect_scene_error(two, {"poses[1]", "values"});
}

TEST(SceneStrictness, UnknownMethod) {
  expect_scene_error(with(example(), "/render/method", "opengl"),
                     {"render.method", "unknown method", "opengl"});
  expect_scene_error(with(example(), "/render/method", "Exact"), {"render.method", "unknown method"});
  // transgraph needs its file.
  expect_scene_error(with(example(), "/render/method", "transgraph"), {"render.transgraph"});
}

TEST(SceneStrictness, UnknownChannel) {
  expect_scene_error(with(example(), "/render/channels", json::array({"U", "mu"})),
                     {"render.channels[1]", "unknown channel", "mu"});
  expect_scene_error(with(example(), "/render/channels", json::array({"U", "U"})),
                     {"render.channels[1]", "duplicate"});
}

TEST(SceneStrictness, DuplicateImagerNames) {
  json j = example();
  j["imagers"].push_back(j["imagers"][0]);
  expect_scene_error(j, {"imagers[1].name", "duplicate", "ap"});
  j["imagers"][1]["name"] = "lat";
  EXPECT_EQ(parse_scene(j, "two.json").imagers.size(), 2u);
  expect_scene_error(with(j, "/imagers/1/name", ""), {"imagers[1].name", "empty"});
}

TEST(SceneStrictness, OutputPathNotExr) {
  expect_scene_error(with(example(), "/output/path", "out/ap.png"), {"output.path", ".exr"});
  expect_scene_error(with(example(), "/output/path", "out/ap"), {"output.path", ".exr"});
  expect_scene_error(with(example(), "/output/path", "out/ap.exr.tmp"), {"output.path", ".exr"});
}

TEST(SceneStrictness, BothFileAndPhantom) {
  expect_scene_error(with(example(), "/volume/phantom", "shepp-logan"), {"volume", "at most one of"});
  expect_scene_error(with(example(), "/volume", json::object()), {"volume", "\"meshes\""});
}

TEST(SceneStrictness, InvalidJsonTextNamesTheFile) {
  expect_text_error("{ \"scene\": \"drrlab-1\", ", {"not valid JSON"});
  expect_text_error("", {"not valid JSON"});
  expect_text_error("{ \"scene\": \"drrlab-1\" } trailing", {"not valid JSON"});
  std::string trailing_comma = kExampleScene;
  trailing_comma.replace(trailing_comma.find("\"out/ap.exr\" }"), 14, "\"out/ap.exr\", }");
  expect_text_error(trailing_comma, {"not valid JSON"});
}

TEST(SceneStrictness, MissingSceneFile) {
  const fs::path file = scratch_dir() / "no_such_scene.json";
  try {
    read_scene_file(file);
    ADD_FAILURE() << "no error";
  } catch (const Error& e) {
    const std::string m = e.what();
    EXPECT_NE(m.find(file.string()), std::string::npos) << m;
    EXPECT_NE(m.find("cannot open"), std::string::npos) << m;
  }
}

TEST(SceneStrictness, PreviewChannelMustBeRendered) {
  expect_scene_error(
      with(example(), "/output/preview", json::parse(R"({ "path": "a.png", "channel": "L" })")),
      {"output.preview.channel", "L"});
  expect_scene_error(with(example(), "/output/preview", json::parse(R"({ "path": "a.jpg" })")),
                     {"output.preview.path", ".png"});
  expect_scene_error(
      with(example(), "/output/preview", json::parse(R"({ "path": "a.png", "window": [1, 0] })")),
      {"output.preview.window"});
  const Scene s =
      parse_scene(with(example(), "/output/preview", json::parse(R"({ "path": "p/a.png" })")), "d/s.json");
  ASSERT_TRUE(s.preview.has_value());
  EXPECT_EQ(s.preview->path, fs::path("d/p/a.png"));
  EXPECT_EQ(s.preview->channel, "U");
}

// ---------------------------------------------------------------------------------
// Output paths and the default scene
// ---------------------------------------------------------------------------------

TEST(OutputPathForPose, OnePoseKeepsThePath) {
  EXPECT_EQ(output_path_for_pose("ap.exr", 0, 1), fs::path("ap.exr"));
  EXPECT_EQ(output_path_for_pose("/tmp/out/ap.exr", 0, 1), fs::path("/tmp/out/ap.exr"));
}

TEST(OutputPathForPose, SeveralPosesInsertTheIndexBeforeTheExtension) {
  EXPECT_EQ(output_path_for_pose("ap.exr", 0, 3), fs::path("ap_0000.exr"));
  EXPECT_EQ(output_path_for_pose("ap.exr", 2, 3), fs::path("ap_0002.exr"));
  EXPECT_EQ(output_path_for_pose("out/ap.exr", 1, 3), fs::path("out/ap_0001.exr"));
  EXPECT_EQ(output_path_for_pose("/tmp/a.b/ap.exr", 2, 3), fs::path("/tmp/a.b/ap_0002.exr"));
  EXPECT_EQ(output_path_for_pose("/x/y/ap.exr", 12345, 20000), fs::path("/x/y/ap_12345.exr"));
  EXPECT_EQ(output_path_for_pose("/x/y/ap.exr", 2, 3).parent_path(), fs::path("/x/y"));
}

TEST(DefaultScene, ParsesAsAnalyticSheppLogan) {
  const Scene s = parse_scene(default_scene_json(), "<embedded>");
  EXPECT_EQ(s.render.method, "analytic");
  EXPECT_TRUE(s.volume.is_phantom);
  EXPECT_EQ(s.volume.phantom_name, "shepp-logan-modified");
  EXPECT_FALSE(s.volume.voxelize);
  ASSERT_EQ(s.imagers.size(), 1u);
  EXPECT_EQ(s.imagers[0].name, "ap");
  // AP: source 1000 mm before the isocentre (origin), detector 500 mm behind it.
  EXPECT_TRUE(std::abs(s.imagers[0].source_w_mm.norm() - 1000.0) < 1e-12);
  EXPECT_TRUE(std::abs(s.imagers[0].center_w_mm.norm() - 500.0) < 1e-12);
  ASSERT_EQ(s.poses.size(), 1u);
  EXPECT_EQ(s.poses[0].T_ct_w().matrix(), Mat4::Identity());
  EXPECT_EQ(s.output_path.extension(), ".exr");
  // It also survives a round trip through a file.
  const fs::path file = scratch_dir() / "default.json";
  write_text(file, default_scene_json().dump(2));
  const Scene r = read_scene_file(file);
  EXPECT_EQ(r.render.method, "analytic");
  EXPECT_EQ(r.output_path, file.parent_path() / s.output_path);
}

}  // namespace
}  // namespace drrlab

namespace drrlab {
namespace {

// The main job's phantom: the Kak-Slaney geometry with the Yu-Ye-Wang densities, whose inner
// structures differ from the brain by 10 to 20 % of the skull's density instead of 1 %, so
// they show in the preview's window. The golden case keeps "shepp-logan" (the original table).
TEST(DefaultScene, TheModifiedSheppLoganHasTheOriginalGeometryAndHigherContrast) {
  const EllipsoidPhantom original = EllipsoidPhantom::shepp_logan_3d(100.0, 0.02);
  const EllipsoidPhantom modified = EllipsoidPhantom::shepp_logan_3d_modified(100.0, 0.02);
  ASSERT_EQ(original.ellipsoids().size(), 10u);
  ASSERT_EQ(modified.ellipsoids().size(), 10u);
  const double yu_ye_wang[10] = {1.0, -0.8, -0.2, -0.2, 0.2, 0.2, 0.1, 0.1, 0.2, -0.2};
  for (size_t n = 0; n < 10; ++n) {
    const Ellipsoid &a = original.ellipsoids()[n], &b = modified.ellipsoids()[n];
    EXPECT_EQ(a.center_mm, b.center_mm) << n;
    EXPECT_EQ(a.semi_axes_mm, b.semi_axes_mm) << n;
    EXPECT_EQ(a.rotation_deg, b.rotation_deg) << n;
    EXPECT_DOUBLE_EQ(b.density_per_mm, 0.02 * yu_ye_wang[n]) << n;
  }
  // Inner contrast relative to the skull: ellipsoid e (index 4) against the skull (index 0).
  EXPECT_NEAR(original.ellipsoids()[4].density_per_mm / original.ellipsoids()[0].density_per_mm, 0.01, 1e-12);
  EXPECT_NEAR(modified.ellipsoids()[4].density_per_mm / modified.ellipsoids()[0].density_per_mm, 0.2, 1e-12);
  // The scene names reach the right table.
  json j = default_scene_json();
  EXPECT_EQ(j["volume"]["phantom"], "shepp-logan-modified");
  j["volume"]["phantom"] = "shepp-logan";
  EXPECT_EQ(parse_scene(j, "<embedded>").volume.phantom_name, "shepp-logan");
  j["volume"]["phantom"] = "shepp-logan-2";
  try {
    parse_scene(j, "<embedded>");
    ADD_FAILURE() << "unknown phantom accepted";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("\"shepp-logan-modified\""), std::string::npos) << e.what();
  }
}

}  // namespace
}  // namespace drrlab
