// Tests of `drrlab register` (../shared/register-v1.md) end to end: measured images made by
// `drrlab drr` at a truth pose with the fixed-step sampler at 1/20 voxel (the trilinear model by another
// renderer) or the exact caster, registered with another renderer (trilinear, exact) from a displaced
// start; the result file's fields; and the bad-input contract
// (one line naming the file or field, exit 1, no result file) for every case the issue names.
#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <nlohmann/json.hpp>

#include "core/image.h"
#include "core/imaging_model.h"
#include "core/renderer_registry.h"
#include "tests/test_util.h"

namespace drrlab {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;
using test::run_cli;

// A voxelised three-ellipsoid phantom seen by an AP and a lateral imager (40 x 40 pixels of 2.5 mm).
json base_scene() {
  return json::parse(R"({
    "scene": "drrlab-1",
    "volume": { "phantom": { "ellipsoids": [
        { "center": [0, 0, 0], "semi_axes": [30, 22, 26], "density": 0.02 },
        { "center": [12, 5, -8], "semi_axes": [8, 10, 6], "density": 0.03, "rotation_deg": [20, 0, 30] },
        { "center": [-10, -6, 12], "semi_axes": [5, 7, 9], "density": -0.01 } ] },
      "voxels": [40, 40, 40], "extent": [[-40, -40, -40], [40, 40, 40]] },
    "imagers": [
      { "name": "ap", "source": [0, -800, 0],
        "detector": { "center": [0, 400, 0], "u": [1, 0, 0], "v": [0, 0, -1], "pixels": [40, 40], "spacing": [2.5, 2.5] } },
      { "name": "lat", "source": [-800, 0, 0],
        "detector": { "center": [400, 0, 0], "u": [0, 1, 0], "v": [0, 0, -1], "pixels": [40, 40], "spacing": [2.5, 2.5] } } ],
    "poses": [ { "parameterization": "euler", "values": [2, -1, 1.5, 2, -1.5, 1], "center": [0, 0, 0] } ],
    "render": { "method": "sampled", "step_voxels": 0.05 },
    "output": { "path": "measured.exr" }
  })");
}

const std::vector<double> kTruth = {2, -1, 1.5, 2, -1.5, 1};

fs::path write_scene(const fs::path& dir, const json& j, const std::string& name) {
  test::write_text(dir / name, j.dump(2));
  return dir / name;
}

// The worst displacement of the corners of a 60 mm cube about the centre between two euler poses.
double corner_error_mm(const std::vector<double>& a, const std::vector<double>& b) {
  const auto Ta = test::euler_pose(a).T_ct_w(), Tb = test::euler_pose(b).T_ct_w();
  double worst = 0;
  for (double x : {-30.0, 30.0})
    for (double y : {-30.0, 30.0})
      for (double z : {-30.0, 30.0})
        worst = std::max(worst, (Ta * Vec3(x, y, z) - Tb * Vec3(x, y, z)).norm());
  return worst;
}

class Register : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = test::scratch_dir();
    const auto r = run_cli("-q drr " + write_scene(dir_, base_scene(), "truth.json").string());
    ASSERT_EQ(r.exit_code, 0) << r.output;
    ASSERT_TRUE(fs::exists(dir_ / "measured.exr"));
    // The same truth by the exact caster: images of another model of the voxels than trilinear's.
    json exact = base_scene();
    exact["render"] = {{"method", "exact"}};
    exact["output"]["path"] = "measured_exact.exr";
    ASSERT_EQ(run_cli("-q drr " + write_scene(dir_, exact, "truth_exact.json").string()).exit_code, 0);
  }
  // The registration scene: trilinear DRRs, the start 4 mm / 3 deg from the truth.
  json registration_scene(const std::string& optimizer = "bfgs", const std::string& metric = "nc") const {
    json j = base_scene();
    j["render"] = {{"method", "trilinear"}};
    j["poses"][0]["values"] = {4.5, -3.0, 4.0, 4.0, 1.0, -1.5};
    j["registration"] = {{"images",
                          {{"ap", {{"path", "measured.exr"}, {"channel", "U"}}},
                           {"lat", {{"path", "measured.exr"}, {"channel", "U"}}}}},
                         {"metric", metric},
                         {"optimizer", optimizer},
                         {"max_evaluations", 200}};
    return j;
  }
  // Runs register and asserts the bad-input contract: exit 1, one line with every needle, no result.
  void expect_bad(const json& scene, const std::vector<std::string>& needles) {
    const fs::path out = dir_ / "result.json";
    const auto r = run_cli("-q register " + write_scene(dir_, scene, "bad.json").string() + " --out " +
                           out.string() + " 2>&1");
    EXPECT_EQ(r.exit_code, 1) << r.output;
    EXPECT_EQ(std::count(r.output.begin(), r.output.end(), '\n'), 1) << r.output;
    for (const auto& n : needles) EXPECT_NE(r.output.find(n), std::string::npos) << n << " in: " << r.output;
    EXPECT_FALSE(fs::exists(out)) << r.output;
  }
  fs::path dir_;
};

TEST_F(Register, RecoversTheTruthPoseAndWritesTheContractsResult) {
  const fs::path out = dir_ / "result.json";
  const auto r = run_cli("-q register " + write_scene(dir_, registration_scene(), "reg.json").string() +
                         " --out " + out.string());
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const json j = json::parse(test::read_text(out));
  for (const char* key :
       {"pose", "T_ct_w", "final_cost", "evaluations", "gradient_evaluations", "termination", "seconds"})
    EXPECT_TRUE(j.contains(key)) << key;
  EXPECT_EQ(j["pose"]["parameterization"], "euler");
  EXPECT_EQ(j["termination"], "converged");
  EXPECT_LE(j["evaluations"].get<int>(), 200);
  EXPECT_LE(j["gradient_evaluations"].get<int>(), j["evaluations"].get<int>());
  const auto values = j["pose"]["values"].get<std::vector<double>>();
  EXPECT_LT(corner_error_mm(values, kTruth), 0.2) << j.dump(2);
  // T_ct_w is the pose's matrix.
  const auto T = test::euler_pose(values).T_ct_w().matrix();
  for (int a = 0; a < 4; ++a)
    for (int b = 0; b < 4; ++b) EXPECT_NEAR(j["T_ct_w"][a][b].get<double>(), T(a, b), 1e-12);
}

TEST_F(Register, DerivativeFreeRunsWithTheExactCasterAndGradientRunsRefuseIt) {
  json j = registration_scene("nelder-mead");
  j["render"]["method"] = "exact";
  j["registration"]["images"]["ap"]["path"] = "measured_exact.exr";
  j["registration"]["images"]["lat"]["path"] = "measured_exact.exr";
  j["registration"]["max_evaluations"] = 400;
  j["poses"][0]["values"] = {3.0, -2.0, 2.5, 3.0, -0.5, 2.0};  // 1 mm and 1 deg per parameter away
  const fs::path out = dir_ / "nm.json";
  const auto r =
      run_cli("-q register " + write_scene(dir_, j, "nm_scene.json").string() + " --out " + out.string());
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const json res = json::parse(test::read_text(out));
  EXPECT_EQ(res["gradient_evaluations"], 0);
  EXPECT_LE(res["evaluations"].get<int>(), 400);
  // The measured images are the exact caster's own: the truth is the optimum.
  EXPECT_LT(corner_error_mm(res["pose"]["values"].get<std::vector<double>>(), kTruth), 1.0) << res.dump(2);
  j["registration"]["optimizer"] = "bfgs";
  expect_bad(j, {"registration.optimizer", "derivative", "exact"});
}

TEST_F(Register, TheOpenGlRendererServesTheDerivativeFreeLoop) {
  // render.method "gl" (OSMesa here) inside the loop: Nelder-Mead from 1 mm / 1 deg per parameter away.
  if (!RendererRegistry::global().find("gl")) GTEST_SKIP() << "built without DRRLAB_WITH_GL";
  json j = registration_scene("nelder-mead");
  j["render"] = {{"method", "gl"}};
  j["registration"]["max_evaluations"] = 400;
  j["poses"][0]["values"] = {3.0, -2.0, 2.5, 3.0, -0.5, 2.0};
  const fs::path out = dir_ / "gl.json";
  const auto r =
      run_cli("-q register " + write_scene(dir_, j, "gl_scene.json").string() + " --out " + out.string());
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const json res = json::parse(test::read_text(out));
  EXPECT_EQ(res["gradient_evaluations"], 0);
  EXPECT_LT(corner_error_mm(res["pose"]["values"].get<std::vector<double>>(), kTruth), 0.3) << res.dump(2);
}

TEST_F(Register, BadInputIsOneLineExitOneAndNoResultFile) {
  json j = registration_scene();
  j["registration"]["images"]["ap"]["path"] = "missing.exr";
  expect_bad(j, {"missing.exr", "not found"});

  j = registration_scene();
  j["registration"]["images"]["ap"]["channel"] = "Q";
  expect_bad(j, {"measured.exr", "no channel \"Q\""});

  j = registration_scene();
  j["registration"]["images"].erase("lat");
  expect_bad(j, {"registration.images", "lat"});

  // A measured image of another size.
  json small = base_scene();
  small["imagers"][0]["detector"]["pixels"] = {30, 40};
  small["imagers"][1]["detector"]["pixels"] = {30, 40};
  small["output"]["path"] = "small.exr";
  ASSERT_EQ(run_cli("-q drr " + write_scene(dir_, small, "small.json").string()).exit_code, 0);
  j = registration_scene();
  j["registration"]["images"]["lat"]["path"] = "small.exr";
  expect_bad(j, {"small.exr", "30 x 40", "40 x 40"});

  // A NaN pixel.
  {
    auto parts = read_exr(dir_ / "measured.exr");
    parts[1].image.channels[0][123] = std::nan("");
    write_exr(dir_ / "nan.exr", parts);
  }
  j = registration_scene();
  j["registration"]["images"]["lat"]["path"] = "nan.exr";
  expect_bad(j, {"nan.exr", "non-finite", "(3, 3)"});

  j = registration_scene("bfgs", "slnc");
  j["registration"]["window"] = 41;
  expect_bad(j, {"registration.window", "larger than the image"});

  j = registration_scene();
  j["registration"]["window"] = 8;
  expect_bad(j, {"registration.window", "odd"});

  j = registration_scene("bfgs", "mutual-information");
  expect_bad(j, {"registration.metric", "mutual-information"});

  j = registration_scene("levenberg-marquardt", "slnc");
  expect_bad(j, {"registration.optimizer", "least-squares"});

  j = registration_scene("simplex");
  expect_bad(j, {"registration.optimizer", "simplex"});

  j = registration_scene();
  j["registration"]["typo"] = 1;
  expect_bad(j, {"registration.typo"});

  j = registration_scene();
  j["registration"]["pyramid"] = {4, 2};
  expect_bad(j, {"registration.pyramid", "end with 1"});

  j = registration_scene();
  j.erase("registration");
  expect_bad(j, {"registration", "missing"});
}

TEST_F(Register, AStartPoseOutsideTheTransgraphsRangeIsRefused) {
  json j = registration_scene();
  j["transgraph"] =
      json::parse(R"({"nominal_pose": {"parameterization": "euler", "values": [0, 0, 0, 0, 0, 0]},
    "pose_range": [[-1, 1], [-1, 1], [-1, 1], [-1, 1], [-1, 1], [-1, 1]],
    "c0_spacing_mm": 4.0, "c1_spacing_mm": 0.04, "value_type": "float16"})");
  j["render"] = {{"method", "transgraph"}, {"transgraph", "small.tg"}};
  const auto scene = write_scene(dir_, j, "tg.json");
  const auto b = run_cli("-q transgraph build " + scene.string() + " --out " + (dir_ / "small.tg").string());
  ASSERT_EQ(b.exit_code, 0) << b.output;
  expect_bad(j, {"poses[0]", "outside the Transgraph's pose range", "tx"});
}

TEST_F(Register, StudyWritesItsTablesAndPlotsAndRefusesTheSameModel) {
  // drrlab study on the phantom: 3 truth poses (+-4 mm / +-3 deg), starts up to 3 mm / 2 deg away,
  // clean images from the exact caster, trilinear DRRs.
  json j = registration_scene();
  j["registration"].erase("images");
  j["poses"][0]["values"] = {0, 0, 0, 0, 0, 0};
  j["simulation"] = {{"method", "exact"}};
  const auto scene = write_scene(dir_, j, "study.json");
  const fs::path out = dir_ / "study";
  const auto r =
      run_cli("-q study " + scene.string() + " --out-dir " + out.string() +
              " --poses 3 --optimizers bfgs,levenberg-marquardt --metrics nc,slnc --image-type clean"
              " --truth-mm 4 --truth-deg 3 --start-mm 3 --start-deg 2");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  // bfgs x {nc, slnc} and levenberg-marquardt x nc (slnc has no least-squares form): 3 pairs x 3 trials.
  const std::string csv = test::read_text(out / "study.csv");
  EXPECT_EQ(std::count(csv.begin(), csv.end(), '\n'), 1 + 9) << csv;
  const std::string summary = test::read_text(out / "summary.csv");
  EXPECT_EQ(std::count(summary.begin(), summary.end(), '\n'), 1 + 3) << summary;
  for (const char* png : {"mtre_cdf.png", "mtre_histogram.png", "error_vs_start.png"})
    EXPECT_GT(fs::file_size(out / png), 1000u) << png;
  EXPECT_NE(r.output.find("100.0%"), std::string::npos) << r.output;  // clean images: every trial < 1 mm

  j["simulation"]["method"] = "trilinear";  // the loop's own model
  const auto bad = run_cli("-q study " + write_scene(dir_, j, "same.json").string() + " --out-dir " +
                           (dir_ / "same").string() + " --poses 2 2>&1");
  EXPECT_EQ(bad.exit_code, 1) << bad.output;
  EXPECT_NE(bad.output.find("simulation.method"), std::string::npos) << bad.output;
}

}  // namespace
}  // namespace drrlab
