// End-to-end tests of the drrlab command line: the happy paths, and every bad input of
// the first issue (one-line error naming the file or field, non-zero exit, no output).
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <fstream>
#include <limits>
#include <map>
#include <nlohmann/json.hpp>
#include <set>
#include <sstream>
#include <string>
#include <vector>

#include "core/image.h"
#include "core/volume.h"
#include "tests/test_util.h"

namespace drrlab {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;
using test::run_cli;

json phantom_scene(const std::string& output) {
  json j = json::parse(R"({
    "scene": "drrlab-1",
    "volume": { "phantom": { "ellipsoids": [
        { "center": [0, 0, 0], "semi_axes": [20, 15, 18], "density": 0.02 } ] },
      "voxels": [16, 16, 16], "extent": [[-24, -24, -24], [24, 24, 24]] },
    "imagers": [ { "name": "ap", "source": [0, -500, 0],
      "detector": { "center": [0, 300, 0], "u": [1, 0, 0], "v": [0, 0, -1],
                    "pixels": [24, 20], "spacing": [3, 3] } } ],
    "poses": [ { "parameterization": "euler", "values": [0, 0, 0, 0, 0, 0] } ],
    "render": { "method": "exact" },
    "output": { "path": "" }
  })");
  j["output"]["path"] = output;
  return j;
}

json volume_scene(const fs::path& volume, const std::string& output, const std::string& model = "mu") {
  json j = json::parse(R"({
    "scene": "drrlab-1",
    "attenuation": { "model": "mu" },
    "imagers": [ { "name": "ap", "source": [0, -500, 0],
      "detector": { "center": [0, 300, 0], "u": [1, 0, 0], "v": [0, 0, -1],
                    "pixels": [8, 8], "spacing": [3, 3] } } ],
    "poses": [ { "parameterization": "euler", "values": [0, 0, 0, 0, 0, 0] } ],
    "render": { "method": "exact" }
  })");
  j["volume"] = {{"file", volume.string()}};
  j["attenuation"]["model"] = model;
  j["output"] = {{"path", output}};
  return j;
}

fs::path write_scene(const fs::path& dir, const json& j, const std::string& name = "scene.json") {
  const auto path = dir / name;
  test::write_text(path, j.dump(2));
  return path;
}

// Asserts the bad-input contract: non-zero exit, exactly one line of output that
// contains `needle`, and no file left in `dir` except those listed in `keep`.
void expect_clean_failure(const test::CommandResult& r, const std::string& needle, const fs::path& dir,
                          const std::vector<std::string>& keep) {
  EXPECT_NE(r.exit_code, 0) << r.output;
  EXPECT_EQ(std::count(r.output.begin(), r.output.end(), '\n'), 1) << r.output;
  EXPECT_NE(r.output.find(needle), std::string::npos) << "expected '" << needle << "' in: " << r.output;
  for (const auto& e : fs::recursive_directory_iterator(dir)) {
    if (!e.is_regular_file()) continue;
    const std::string name = e.path().filename().string();
    EXPECT_TRUE(std::find(keep.begin(), keep.end(), name) != keep.end()) << "left behind: " << e.path();
  }
}

Volume small_volume() {
  Volume v;
  v.dims = {6, 5, 4};
  v.spacing_mm = Eigen::Vector3d(2, 2, 2);
  v.origin_mm = Eigen::Vector3d(-5, -4, -3);
  v.data.assign(static_cast<size_t>(v.voxel_count()), 0.01f);
  return v;
}

TEST(Cli, HelpForEveryCommand) {
  for (const char* cmd : {"", "drr", "info", "compare", "golden", "bench"}) {
    const auto r = run_cli(std::string(cmd) + " --help");
    EXPECT_EQ(r.exit_code, 0) << cmd << ": " << r.output;
    EXPECT_NE(r.output.find("Usage"), std::string::npos) << cmd;
  }
}

TEST(Cli, BuiltInSceneRendersWithoutInput) {
  const auto dir = test::scratch_dir();
  const auto out = dir / "default.exr";
  const auto r = run_cli("drr --out " + out.string() + " --quiet");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const auto parts = read_exr(out);
  ASSERT_EQ(parts.size(), 1u);
  EXPECT_EQ(parts[0].name, "ap");
  EXPECT_EQ(parts[0].image.width, 256);
  double peak = 0;
  for (double u : parts[0].image.channel("U")) peak = std::max(peak, u);
  EXPECT_TRUE(peak > 1.0 && peak < 10.0) << peak;  // a head-sized phantom in 1/mm * mm
  EXPECT_NE(parts[0].attributes.at("drrlab.scene").find("shepp-logan"), std::string::npos);
  EXPECT_EQ(parts[0].attributes.count("drrlab.pose"), 1u);
  EXPECT_EQ(parts[0].attributes.count("drrlab.version"), 1u);
}

TEST(Cli, DrrInfoCompareOnAVoxelisedPhantom) {
  const auto dir = test::scratch_dir();
  json j = phantom_scene((dir / "a.exr").string());
  j["render"]["channels"] = {"U", "L", "fluence"};
  j["poses"].push_back({{"parameterization", "quaternion"}, {"values", {1, 2, 3, 1, 0.1, 0, 0}}});
  j["output"]["preview"] = {{"path", (dir / "a.png").string()}, {"channel", "U"}};
  const auto scene = write_scene(dir, j);
  const auto r = run_cli("drr " + scene.string() + " --threads 2");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  ASSERT_TRUE(fs::exists(dir / "a_0000.exr"));
  ASSERT_TRUE(fs::exists(dir / "a_0001.exr"));
  ASSERT_TRUE(fs::exists(dir / "a_0000.png"));
  const auto parts = read_exr(dir / "a_0000.exr");
  const auto& img = parts[0].image;
  // Fluence of eq. 3.7 with f0 = 1, r0 = 1000 mm: f = (r0 / |p3 - p0|)^2 exp(-U).
  const auto& U = img.channel("U");
  const auto& F = img.channel("fluence");
  const size_t center = static_cast<size_t>(10 * 24 + 12);
  const double dist = std::hypot(std::hypot(1.5, 800.0), 1.5);
  EXPECT_NEAR(F[center], std::pow(1000.0 / dist, 2) * std::exp(-U[center]), 1e-6);
  const auto info = run_cli("info " + (dir / "a_0000.exr").string());
  EXPECT_EQ(info.exit_code, 0);
  EXPECT_NE(info.output.find("channels: L U fluence"), std::string::npos) << info.output;
  const auto cmp = run_cli("compare " + (dir / "a_0000.exr").string() + " " + (dir / "a_0000.exr").string() +
                           " --tolerance 0 --diff " + (dir / "d.exr").string());
  EXPECT_EQ(cmp.exit_code, 0) << cmp.output;
  const auto diff = read_exr(dir / "d.exr");
  for (double x : diff[0].image.channel("U")) EXPECT_EQ(x, 0.0);
  const auto cmp2 = run_cli("compare " + (dir / "a_0001.exr").string() + " " + (dir / "a_0000.exr").string() +
                            " --tolerance 1e-9");
  EXPECT_EQ(cmp2.exit_code, 2) << cmp2.output;
}

TEST(Cli, InfoOnVolumes) {
  const auto dir = test::scratch_dir();
  write_metaimage(dir / "v.mha", small_volume());
  const auto r = run_cli("info " + (dir / "v.mha").string());
  EXPECT_EQ(r.exit_code, 0) << r.output;
  EXPECT_NE(r.output.find("6 x 5 x 4"), std::string::npos) << r.output;
}

// ---- bad input: one line, non-zero exit, no output ---------------------------------

class CliBadInput : public ::testing::Test {
 protected:
  void SetUp() override { dir_ = test::scratch_dir(); }
  std::string out() const { return (dir_ / "out" / "x.exr").string(); }
  test::CommandResult drr_volume(const fs::path& volume) {
    return run_cli("drr " + write_scene(dir_, volume_scene(volume, out())).string());
  }
  fs::path dir_;
};

TEST_F(CliBadInput, TruncatedVolume) {
  write_nifti(dir_ / "v.nii", small_volume());
  fs::resize_file(dir_ / "v.nii", fs::file_size(dir_ / "v.nii") - 40);
  expect_clean_failure(drr_volume(dir_ / "v.nii"), "v.nii", dir_, {"v.nii", "scene.json"});
}

TEST_F(CliBadInput, CorruptGzipVolume) {
  write_nifti(dir_ / "v.nii.gz", small_volume());
  std::string bytes = test::read_text(dir_ / "v.nii.gz");
  for (size_t n = 20; n < bytes.size(); n += 7) bytes[n] = static_cast<char>(bytes[n] ^ 0x5a);
  test::write_text(dir_ / "v.nii.gz", bytes);
  expect_clean_failure(drr_volume(dir_ / "v.nii.gz"), "v.nii.gz", dir_, {"v.nii.gz", "scene.json"});
}

TEST_F(CliBadInput, HeaderSizeMismatch) {
  write_metaimage(dir_ / "v.mhd", small_volume());
  fs::path raw;
  for (const auto& e : fs::directory_iterator(dir_))
    if (e.path().extension() == ".raw" || e.path().extension() == ".zraw") raw = e.path();
  ASSERT_FALSE(raw.empty());
  fs::resize_file(raw, fs::file_size(raw) / 2);
  expect_clean_failure(drr_volume(dir_ / "v.mhd"), "v.mhd", dir_,
                       {"v.mhd", raw.filename().string(), "scene.json"});
}

void write_nrrd_header(const fs::path& path, const std::string& fields, size_t data_bytes) {
  std::string text = "NRRD0004\ntype: float\ndimension: 3\nencoding: raw\nendian: little\n" + fields + "\n";
  text.append(data_bytes, '\0');
  test::write_text(path, text);
}

TEST_F(CliBadInput, ZeroNegativeAndNaNSpacing) {
  for (const char* spacing : {"0 1 1", "1 -2 1", "1 1 nan"}) {
    write_nrrd_header(dir_ / "v.nrrd", std::string("sizes: 2 2 2\nspacings: ") + spacing, 32);
    expect_clean_failure(drr_volume(dir_ / "v.nrrd"), "v.nrrd", dir_, {"v.nrrd", "scene.json"});
  }
}

TEST_F(CliBadInput, NaNVoxelsAreCounted) {
  Volume v = small_volume();
  v.data[3] = std::numeric_limits<float>::quiet_NaN();
  v.data[17] = std::numeric_limits<float>::quiet_NaN();
  write_metaimage(dir_ / "v.mha", v);
  const auto r = drr_volume(dir_ / "v.mha");
  expect_clean_failure(r, "v.mha", dir_, {"v.mha", "scene.json"});
  EXPECT_NE(r.output.find("2 NaN"), std::string::npos) << r.output;
}

TEST_F(CliBadInput, DimsThatOverflowOrExceedMemory) {
  write_nrrd_header(dir_ / "big.nrrd", "sizes: 4000000000 4000000000 4000000000\nspacings: 1 1 1", 16);
  expect_clean_failure(drr_volume(dir_ / "big.nrrd"), "big.nrrd", dir_, {"big.nrrd", "scene.json"});
  write_nrrd_header(dir_ / "big.nrrd", "sizes: 100000 100000 100\nspacings: 1 1 1", 16);
  expect_clean_failure(drr_volume(dir_ / "big.nrrd"), "big.nrrd", dir_, {"big.nrrd", "scene.json"});
}

TEST_F(CliBadInput, MissingVolumeFile) {
  expect_clean_failure(drr_volume(dir_ / "nothere.nii.gz"), "nothere.nii.gz", dir_, {"scene.json"});
}

TEST_F(CliBadInput, NonOrthonormalDetectorAxes) {
  json j = phantom_scene(out());
  j["imagers"][0]["detector"]["u"] = {1.0, 0.1, 0.0};
  expect_clean_failure(run_cli("drr " + write_scene(dir_, j).string()), "imagers[0].detector", dir_,
                       {"scene.json"});
}

TEST_F(CliBadInput, ZeroQuaternion) {
  json j = phantom_scene(out());
  j["poses"][0] = {{"parameterization", "quaternion"}, {"values", {0, 0, 0, 0, 0, 0, 0}}};
  expect_clean_failure(run_cli("drr " + write_scene(dir_, j).string()), "zero norm", dir_, {"scene.json"});
}

TEST_F(CliBadInput, UnknownAndMissingSceneFields) {
  json j = phantom_scene(out());
  j["render"]["metod"] = "exact";
  expect_clean_failure(run_cli("drr " + write_scene(dir_, j).string()), "render.metod: unknown field", dir_,
                       {"scene.json"});
  json k = phantom_scene(out());
  k["imagers"][0]["detector"].erase("spacing");
  expect_clean_failure(run_cli("drr " + write_scene(dir_, k).string()),
                       "imagers[0].detector.spacing: missing required field", dir_, {"scene.json"});
}

TEST_F(CliBadInput, NotJson) {
  test::write_text(dir_ / "scene.json", "{ \"scene\": \"drrlab-1\", ");
  expect_clean_failure(run_cli("drr " + (dir_ / "scene.json").string()), "scene.json", dir_, {"scene.json"});
}

TEST_F(CliBadInput, UnwritableOutputPath) {
  test::write_text(dir_ / "afile", "x");
  json j = phantom_scene((dir_ / "afile" / "x.exr").string());
  expect_clean_failure(run_cli("drr " + write_scene(dir_, j).string()), "afile", dir_,
                       {"scene.json", "afile"});
}

TEST_F(CliBadInput, DerivativesOfTheExactCaster) {
  json j = phantom_scene(out());
  j["render"]["derivatives"] = true;
  expect_clean_failure(run_cli("drr " + write_scene(dir_, j).string()), "piecewise-constant", dir_,
                       {"scene.json"});
}

TEST_F(CliBadInput, CompareMismatchedFiles) {
  json j = phantom_scene((dir_ / "a.exr").string());
  ASSERT_EQ(run_cli("drr -q " + write_scene(dir_, j).string()).exit_code, 0);
  j["imagers"][0]["detector"]["pixels"] = {10, 10};
  j["output"]["path"] = (dir_ / "b.exr").string();
  ASSERT_EQ(run_cli("drr -q " + write_scene(dir_, j).string()).exit_code, 0);
  const auto r = run_cli("compare " + (dir_ / "a.exr").string() + " " + (dir_ / "b.exr").string());
  EXPECT_NE(r.exit_code, 0);
  EXPECT_EQ(std::count(r.output.begin(), r.output.end(), '\n'), 1) << r.output;
}

}  // namespace
}  // namespace drrlab

namespace drrlab {
namespace {

// attenuation.mu_air_per_mm (seed eq. 3.3): U gains mu_air (|p3 - p0| - L), for every method that gives L.
// --- the output path (output.compression, output.per_pose, --shard) --------------------------------

// A phantom scene of `poses` poses and two imagers.
json multi_pose_scene(const fs::path& out, int poses) {
  json j = phantom_scene(out.string());
  j["imagers"].push_back(j["imagers"][0]);
  j["imagers"][1]["name"] = "lat";
  j["imagers"][1]["source"] = {-500, 0, 0};
  j["imagers"][1]["detector"]["center"] = {300, 0, 0};
  j["imagers"][1]["detector"]["u"] = {0, 1, 0};
  j["poses"] = json::array();
  for (int p = 0; p < poses; ++p)
    j["poses"].push_back(
        {{"parameterization", "euler"}, {"values", {0.5 * p, -0.3 * p, 0.2, 2.0 * p, -p, 0.5}}});
  return j;
}

std::string file_bytes(const fs::path& path) { return test::read_text(path); }

TEST(CliOutput, EveryCompressionIsLosslessAndOneMultiPartFileHoldsEveryPose) {
  const auto dir = test::scratch_dir();
  std::map<std::string, uintmax_t> sizes;
  std::vector<ExrPart> reference;
  for (const std::string c : {"none", "rle", "zips", "zip", "piz"}) {
    SCOPED_TRACE(c);
    json j = multi_pose_scene(dir / (c + ".exr"), 3);
    j["output"]["compression"] = c;
    const auto r = run_cli("drr " + write_scene(dir, j, c + ".json").string() + " --quiet");
    ASSERT_EQ(r.exit_code, 0) << r.output;
    EXPECT_NE(r.output.find("6 images in"), std::string::npos) << r.output;
    const auto parts = read_exr(dir / (c + "_0002.exr"));
    ASSERT_EQ(parts.size(), 2u);
    if (reference.empty()) reference = parts;
    for (size_t k = 0; k < parts.size(); ++k) EXPECT_EQ(parts[k].image.channels, reference[k].image.channels);
    sizes[c] = fs::file_size(dir / (c + "_0002.exr"));
  }
  EXPECT_LT(sizes["zip"], sizes["none"]);
  EXPECT_LT(sizes["piz"], sizes["none"]);
  // One multi-part file: parts "<imager>_<pose>", the same images as the per-pose files.
  json j = multi_pose_scene(dir / "all.exr", 3);
  j["output"]["per_pose"] = false;
  const auto r = run_cli("drr " + write_scene(dir, j, "all.json").string() + " --quiet");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const auto all = read_exr(dir / "all.exr");
  ASSERT_EQ(all.size(), 6u);
  EXPECT_EQ(all[4].name, "ap_0002");
  EXPECT_EQ(all[5].name, "lat_0002");
  EXPECT_EQ(all[4].image.channels, reference[0].image.channels);
  EXPECT_EQ(all[5].image.channels, reference[1].image.channels);
  EXPECT_FALSE(fs::exists(dir / "all_0000.exr"));
}

TEST(CliOutput, ShardsWriteExactlyTheFilesOfTheWholeRun) {
  const auto dir = test::scratch_dir();
  fs::create_directories(dir / "whole");
  fs::create_directories(dir / "shards");
  const json whole = multi_pose_scene(dir / "whole" / "a.exr", 7);
  ASSERT_EQ(run_cli("drr " + write_scene(dir, whole, "whole.json").string() + " --quiet").exit_code, 0);
  const json sharded = multi_pose_scene(dir / "shards" / "a.exr", 7);
  const auto scene = write_scene(dir, sharded, "shards.json");
  for (int i = 0; i < 3; ++i) {
    const auto r = run_cli("drr " + scene.string() + " --quiet --shard " + std::to_string(i) + "/3");
    ASSERT_EQ(r.exit_code, 0) << r.output;
  }
  ASSERT_EQ(test::folder_entries(dir / "whole"), test::folder_entries(dir / "shards"));
  EXPECT_EQ(test::folder_entries(dir / "whole").size(), 7u);
  for (const std::string& f : test::folder_entries(dir / "whole")) {
    // Byte for byte except the scene text in the header, which names the other output path.
    const auto a = read_exr(dir / "whole" / f), b = read_exr(dir / "shards" / f);
    ASSERT_EQ(a.size(), b.size());
    for (size_t k = 0; k < a.size(); ++k) {
      EXPECT_EQ(a[k].image.channels, b[k].image.channels) << f;
      EXPECT_EQ(a[k].attributes.at("drrlab.pose"), b[k].attributes.at("drrlab.pose")) << f;
    }
  }
  // The same scene file, sharded or not: the same bytes.
  fs::remove_all(dir / "shards");
  fs::create_directories(dir / "shards");
  ASSERT_EQ(run_cli("drr " + scene.string() + " --quiet").exit_code, 0);
  const auto single = test::folder_entries(dir / "shards");
  std::map<std::string, std::string> bytes;
  for (const std::string& f : single) bytes[f] = file_bytes(dir / "shards" / f);
  fs::remove_all(dir / "shards");
  fs::create_directories(dir / "shards");
  for (const std::string i : {"1/2", "0/2"})
    ASSERT_EQ(run_cli("drr " + scene.string() + " --quiet --shard " + i).exit_code, 0);
  ASSERT_EQ(test::folder_entries(dir / "shards"), single);
  for (const std::string& f : single) EXPECT_EQ(file_bytes(dir / "shards" / f), bytes[f]) << f;
}

// At the sizes users write: 4 poses x 2 imagers of 1024^2 with U and L, 64 MB in one multi-part file (and
// the same again as per-pose files, written by the overlapping writers), read back equal.
TEST(CliOutputLarge, TensOfMegabytesInOneMultiPartFileAndPerPoseFiles) {
  const auto dir = test::scratch_dir();
  json j = multi_pose_scene(dir / "big.exr", 4);
  for (auto& im : j["imagers"]) {
    im["detector"]["pixels"] = {1024, 1024};
    im["detector"]["spacing"] = {0.07, 0.07};
  }
  j["render"]["channels"] = {"U", "L"};
  j["output"]["per_pose"] = false;
  ASSERT_EQ(run_cli("drr " + write_scene(dir, j, "one.json").string() + " --quiet").exit_code, 0);
  j["output"]["per_pose"] = true;
  ASSERT_EQ(run_cli("drr " + write_scene(dir, j, "each.json").string() + " --quiet").exit_code, 0);
  EXPECT_GT(fs::file_size(dir / "big.exr"), 60u << 20);
  const auto all = read_exr(dir / "big.exr");
  ASSERT_EQ(all.size(), 8u);
  for (int p = 0; p < 4; ++p) {
    char name[32];
    std::snprintf(name, sizeof name, "big_%04d.exr", p);
    const auto parts = read_exr(dir / name);
    ASSERT_EQ(parts.size(), 2u);
    for (size_t k = 0; k < 2; ++k) {
      EXPECT_EQ(all[2 * p + k].image.channels, parts[k].image.channels) << name;
      double peak = 0;
      for (double u : parts[k].image.channel("U")) peak = std::max(peak, u);
      EXPECT_GT(peak, 0.1) << name;  // the phantom is in the view
    }
  }
}

TEST(CliOutputBadArg, CompressionAndShardErrors) {
  const auto dir = test::scratch_dir();
  json j = multi_pose_scene(dir / "a.exr", 2);
  j["output"]["compression"] = "dwaa";
  expect_clean_failure(run_cli("drr " + write_scene(dir, j).string() + " --quiet"), "output.compression", dir,
                       {"scene.json"});
  j["output"]["compression"] = "zip";
  j["output"]["per_pose"] = false;
  expect_clean_failure(run_cli("drr " + write_scene(dir, j).string() + " --quiet --shard 0/2"),
                       "output.per_pose", dir, {"scene.json"});
  for (const std::string bad : {"2/2", "a/3", "1", "-1/2", "0/0"})
    expect_clean_failure(run_cli("drr " + write_scene(dir, j).string() + " --quiet --shard " + bad),
                         "--shard", dir, {"scene.json"});
}

TEST(CliAirAttenuation, AddsMuAirTimesTheLengthOutsideTheVolume) {
  const auto dir = test::scratch_dir();
  const double mu_air = 1e-3;
  for (const std::string method : {"exact", "trilinear", "sampled", "analytic"}) {
    json j = phantom_scene((dir / (method + "_0.exr")).string());
    j["render"]["method"] = method;
    if (method == "analytic") j["volume"].erase("voxels"), j["volume"].erase("extent");
    j["render"]["channels"] = {"U", "L"};
    const auto r0 = run_cli("drr " + write_scene(dir, j, method + "_0.json").string() + " --quiet");
    ASSERT_EQ(r0.exit_code, 0) << r0.output;
    j["attenuation"] = {{"model", "mu"}, {"mu_air_per_mm", mu_air}};
    j["output"]["path"] = (dir / (method + "_air.exr")).string();
    j["render"]["channels"] = {"U"};  // L asked internally, not written
    const auto r1 = run_cli("drr " + write_scene(dir, j, method + "_air.json").string() + " --quiet");
    ASSERT_EQ(r1.exit_code, 0) << r1.output;
    const auto a = read_exr(dir / (method + "_0.exr"));
    const auto b = read_exr(dir / (method + "_air.exr"));
    EXPECT_EQ(b[0].image.find("L"), nullptr) << method;
    const auto& U0 = a[0].image.channel("U");
    const auto& L = a[0].image.channel("L");
    const auto& U1 = b[0].image.channel("U");
    double worst = 0;
    for (int r = 0; r < 20; ++r)
      for (int c = 0; c < 24; ++c) {
        const size_t px = static_cast<size_t>(r) * 24 + c;
        const double len =
            std::sqrt(std::pow((c - 11.5) * 3, 2) + 800.0 * 800.0 + std::pow((r - 9.5) * 3, 2));
        worst = std::max(worst, std::abs(U1[px] - (U0[px] + mu_air * (len - L[px]))));
      }
    EXPECT_LT(worst, 1e-5) << method;  // float32 EXR of U ~ 1
  }
}

TEST(CliAirAttenuation, BadSettingsAreOneLineErrors) {
  const auto dir = test::scratch_dir();
  json j = phantom_scene((dir / "a.exr").string());
  j["attenuation"] = {{"model", "mu"}, {"mu_air_per_mm", -1e-3}};
  expect_clean_failure(run_cli("drr " + write_scene(dir, j).string() + " --quiet"),
                       "attenuation.mu_air_per_mm", dir, {"scene.json"});
  j["attenuation"]["mu_air_per_mm"] = 1e-3;
  j["render"] = {{"method", "trilinear"}, {"derivatives", true}};
  expect_clean_failure(run_cli("drr " + write_scene(dir, j).string() + " --quiet"),
                       "attenuation.mu_air_per_mm", dir, {"scene.json"});
}

// ---------------------------------------------------------------------------------
// Writes that fail part-way (issue 10): a file-size limit and a full disk leave no file, and
// the command says so in one line and exits 1. Stiff case: the disk fills during the write.
// ---------------------------------------------------------------------------------

// The phantom scene with a Transgraph section whose tables are ~3.7 MB each (7.5 MB file).
json transgraph_scene(const fs::path& out_exr, const fs::path& table) {
  json j = phantom_scene(out_exr.string());
  j["imagers"].push_back(j["imagers"][0]);
  j["imagers"][1]["name"] = "lat";
  j["imagers"][1]["source"] = {-500, 0, 0};
  j["imagers"][1]["detector"]["center"] = {300, 0, 0};
  j["imagers"][1]["detector"]["u"] = {0, 1, 0};
  j["transgraph"] =
      json::parse(R"({"nominal_pose": {"parameterization": "euler", "values": [0, 0, 0, 0, 0, 0]},
    "pose_range": [[-2, 2], [-2, 2], [-2, 2], [-3, 3], [-3, 3], [-3, 3]],
    "c0_spacing_mm": 1.0, "c1_spacing_mm": 0.01, "value_type": "float16"})");
  j["render"] = {{"method", "transgraph"}, {"transgraph", table.string()}};
  return j;
}

// A scratch folder holding a scene, its single build and its two shards.
struct ShardFiles {
  fs::path dir, scene, full, s0, s1;
  ShardFiles() {
    dir = test::scratch_dir();
    full = dir / "full.tg";
    s0 = dir / "s0.tgs";
    s1 = dir / "s1.tgs";
    scene = write_scene(dir, transgraph_scene(dir / "out.exr", full));
    for (const auto& [out, shard] :
         {std::pair{full, std::string()}, {s0, " --shard 0/2"}, {s1, " --shard 1/2"}}) {
      const auto r = run_cli("-q transgraph build " + scene.string() + " --out " + out.string() + shard);
      EXPECT_EQ(r.exit_code, 0) << r.output;
    }
  }
};

TEST(CliWriteFailure, MergePastAFileSizeLimitLeavesNoFile) {
  const ShardFiles f;
  const auto out = f.dir / "out" / "merged.tg";
  fs::create_directories(out.parent_path());
  // ulimit -f counts 512-byte (sh) or 1024-byte (bash) blocks: at most 2 MiB of the 7.5 MB file.
  const std::string cmd = "ulimit -f 2048; \"" + test::cli_path().string() + "\" transgraph merge " +
                          out.string() + " " + f.s1.string() + " " + f.s0.string() + " 2>&1";
  const auto limited = test::run_shell(cmd);
  expect_clean_failure(limited, out.string() + ": cannot write the Transgraph file: File too large",
                       out.parent_path(), {});
  EXPECT_EQ(limited.exit_code, 1);
  // Without the limit the same merge is whole and byte-identical to the single build.
  const auto ok = run_cli("transgraph merge " + out.string() + " " + f.s1.string() + " " + f.s0.string());
  EXPECT_EQ(ok.exit_code, 0) << ok.output;
  EXPECT_TRUE(test::read_text(out) == test::read_text(f.full));
}

// A real full disk: a 2 MiB tmpfs (mounting needs root, which CI is).
class TmpfsMount {
 public:
  TmpfsMount(const fs::path& at, const std::string& size) : at_(at) {
    fs::create_directories(at);
    mounted_ = test::run_shell("mount -t tmpfs -o size=" + size + " drrlab_test " + at.string() + " 2>&1")
                   .exit_code == 0;
  }
  ~TmpfsMount() {
    if (mounted_) test::run_shell("umount " + at_.string() + " 2>&1");
  }
  bool mounted() const { return mounted_; }

 private:
  fs::path at_;
  bool mounted_ = false;
};

TEST(CliWriteFailure, AFullDiskLeavesNoFileForTheTransgraphAndTheExr) {
  const ShardFiles f;
  const TmpfsMount disk(f.dir / "disk", "2m");
  if (!disk.mounted())
    GTEST_SKIP() << "cannot mount a tmpfs here (not root); the file-size-limit test covers it";
  const auto merged = f.dir / "disk" / "merged.tg";
  const auto r = run_cli("transgraph merge " + merged.string() + " " + f.s0.string() + " " + f.s1.string());
  expect_clean_failure(r, merged.string() + ": cannot write the Transgraph file: No space left on device",
                       f.dir / "disk", {});
  EXPECT_EQ(r.exit_code, 1);
  // The build prints its table sizes first; its error is the last line.
  const auto build = run_cli("-q transgraph build " + f.scene.string() + " --out " + merged.string());
  EXPECT_EQ(build.exit_code, 1) << build.output;
  EXPECT_NE(build.output.rfind("drrlab: error: " + merged.string() +
                               ": cannot write the Transgraph file: No space"),
            std::string::npos)
      << build.output;
  EXPECT_TRUE(fs::is_empty(f.dir / "disk"));
  // An EXR larger than the space left: fill the disk to a few KiB first.
  test::write_text(f.dir / "disk" / "filler", std::string((2 << 20) - 6000, 'x'));
  json j = transgraph_scene(f.dir / "disk" / "big.exr", f.full);
  j["render"] = {{"method", "exact"}};
  j["imagers"][0]["detector"]["pixels"] = {256, 256};
  j["imagers"][1]["detector"]["pixels"] = {256, 256};
  const auto drr = run_cli("-q drr " + write_scene(f.dir, j, "big.json").string());
  expect_clean_failure(drr, "big.exr: cannot write the EXR: No space left on device", f.dir / "disk",
                       {"filler"});
}

TEST(CliWriteFailure, InfoReportsATruncatedTransgraph) {
  const ShardFiles f;
  const std::string bytes = test::read_text(f.full);
  for (const auto& [name, keep] :
       {std::pair{"cut.tg", bytes.size() / 3}, {"cut_shard.tgs", size_t{100000}}}) {
    const auto cut = f.dir / name;
    const std::string& from = std::string(name) == "cut.tg" ? bytes : test::read_text(f.s0);
    test::write_text(cut, from.substr(0, keep));
    const auto r = run_cli("transgraph info " + cut.string());
    EXPECT_EQ(r.exit_code, 1) << r.output;
    EXPECT_NE(r.output.find(cut.string() + ": truncated Transgraph file: " + std::to_string(keep) + " bytes"),
              std::string::npos)
        << r.output;
    EXPECT_EQ(std::count(r.output.begin(), r.output.end(), '\n'), 1) << r.output;
  }
  // --verify reads the checksum: a changed value byte passes the size check only.
  std::string flipped = bytes;
  flipped[bytes.size() / 2] ^= 1;
  test::write_text(f.dir / "flipped.tg", flipped);
  EXPECT_EQ(run_cli("transgraph info " + (f.dir / "flipped.tg").string()).exit_code, 0);
  const auto v = run_cli("transgraph info --verify " + (f.dir / "flipped.tg").string());
  EXPECT_EQ(v.exit_code, 1);
  EXPECT_NE(v.output.find("checksum mismatch"), std::string::npos) << v.output;
  const auto good = run_cli("transgraph info --verify " + f.full.string());
  EXPECT_EQ(good.exit_code, 0) << good.output;
  EXPECT_NE(good.output.find("checksum verified"), std::string::npos) << good.output;
}

// `drrlab bench exact` on the shared CTs, tiny (16^2): a row for every other exact-caster path this CPU runs
// and for the other skipping choice, the whole-process columns filled for ours (and for plastimatch where
// it is installed), the scratch folder gone; a bad --paths is one line naming it, and nothing is written.
TEST(CliBenchRealCt, ExactReportsPathsAndWholeProcessTimes) {
  DRRLAB_REQUIRE_DATA(pelvis, "abdomen_pelvis_ct_3mm.nii.gz");
  DRRLAB_REQUIRE_DATA(chest, "chest_ct_1p5mm.nii.gz");
  const auto dir = test::scratch_dir();
  const fs::path out = dir / "bench";
  const auto r = run_cli("-q bench exact --data " + pelvis.parent_path().string() +
                         " --sizes 16 --repeat 1 --whole-poses 2 --out " + out.string());
  ASSERT_EQ(r.exit_code, 0) << r.output;
  std::istringstream csv(test::read_text(out / "bench_exact.csv"));
  std::string line;
  std::getline(csv, line);
  auto split = [](const std::string& text) {
    std::vector<std::string> cells;
    std::stringstream ss(text);
    for (std::string cell; std::getline(ss, cell, ',');) cells.push_back(cell);
    if (!text.empty() && text.back() == ',') cells.emplace_back();
    return cells;
  };
  const std::vector<std::string> header = split(line);
  const auto column = [&](const std::string& name) {
    const auto it = std::find(header.begin(), header.end(), name);
    EXPECT_NE(it, header.end()) << name;
    return static_cast<size_t>(it - header.begin());
  };
  const size_t renderer = column("renderer"), whole = column("whole_process_per_image_s"),
               t1 = column("whole_process_1_image_s");
  column("whole_vs_in_process");
  column("whole_speedup_vs_plastimatch");
  std::set<std::string> rows;
  int ours_whole = 0;
  while (std::getline(csv, line)) {
    const std::vector<std::string> cells = split(line);
    ASSERT_GT(cells.size(), std::max(whole, t1)) << line;
    rows.insert(cells[renderer]);
    if (cells[renderer] == "ours") {
      // At 16^2 the per-image difference (T(2) - T(1)) is within the noise of starting a process: a number,
      // of either sign; T(1) itself is a time.
      EXPECT_TRUE(std::isfinite(std::stod(cells[whole]))) << line;
      EXPECT_GT(std::stod(cells[t1]), 0.0) << line;
      ++ours_whole;
    }
  }
  EXPECT_EQ(ours_whole, 2);  // both CTs
  EXPECT_TRUE(rows.count("ours_skip") || rows.count("ours_no_skip"));
  for (const char* path : {"scalar", "avx2", "avx512"})
    if (rows.count(std::string("ours_") + path) == 0)
      std::printf("[ bench ] no row for path %s (the default, or not run by this CPU)\n", path);
  EXPECT_TRUE(rows.count("ours_scalar") || !rows.count("ours_avx2")) << "the scalar path runs everywhere";
  for (const auto& e : fs::directory_iterator(out))
    EXPECT_TRUE(e.is_regular_file()) << "left behind: " << e.path();

  const fs::path bad = dir / "bad";
  const auto b = run_cli("-q bench exact --data " + pelvis.parent_path().string() +
                         " --sizes 16 --repeat 1 --paths avx9 --out " + bad.string());
  EXPECT_NE(b.exit_code, 0);
  EXPECT_EQ(std::count(b.output.begin(), b.output.end(), '\n'), 1) << b.output;
  EXPECT_NE(b.output.find("--paths"), std::string::npos) << b.output;
  EXPECT_FALSE(fs::exists(bad / "bench_exact.csv"));
}

}  // namespace
}  // namespace drrlab
