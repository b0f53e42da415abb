// Golden files: every case of golden/manifest.json renders to within its tolerance,
// its golden EXR matches the manifest's checksum, and the checker does notice drift.
#include "pipeline/golden.h"

#include <gtest/gtest.h>

#include <cmath>

#include "core/error.h"
#include "tests/test_util.h"

namespace drrlab {
namespace {

const std::filesystem::path kManifest = std::filesystem::path(DRRLAB_SOURCE_DIR) / "golden" / "manifest.json";

TEST(Golden, ManifestListsAnalyticPhantomScenesWithTolerances) {
  const auto cases = read_golden_manifest(kManifest);
  ASSERT_GE(cases.size(), 3u);
  for (const auto& c : cases) {
    EXPECT_EQ(c.checksum.size(), 16u) << c.name;
    EXPECT_FALSE(c.generator_version.empty()) << c.name;
    EXPECT_FALSE(c.max_rel.empty()) << c.name;
    const std::string scene = test::read_text(kManifest.parent_path() / c.scene);
    EXPECT_EQ(scene.find("shared/data"), std::string::npos)
        << c.name << ": golden scenes use analytic phantoms";
    EXPECT_LT(std::filesystem::file_size(kManifest.parent_path() / c.exr), 200u * 1024u) << c.name;
  }
}

// One test per manifest entry (ctest names the case that fails):
// Manifest/GoldenCases.ReproducesWithinTolerance/<case>.
class GoldenCases : public ::testing::TestWithParam<GoldenCase> {};

TEST_P(GoldenCases, ReproducesWithinTolerance) {
  const GoldenCase& c = GetParam();
  const GoldenCheck r =
      check_golden_case(c, kManifest.parent_path(), test::cli_path().parent_path() / "golden_failures");
  EXPECT_TRUE(r.passed) << c.name << ": " << r.message;
  for (const auto& d : r.diffs)
    std::printf("%-44s %-8s %-3s max_rel %.3e\n", c.name.c_str(), d.part.c_str(), d.channel.c_str(),
                d.max_rel);
}

INSTANTIATE_TEST_SUITE_P(Manifest, GoldenCases, ::testing::ValuesIn(read_golden_manifest(kManifest)),
                         [](const ::testing::TestParamInfo<GoldenCase>& info) { return info.param.name; });

// The checker must fail when the renderer drifts: perturb one golden pixel by more than
// the tolerance (in a scratch copy) and expect a failure naming the channel.
TEST(Golden, DriftIsDetected) {
  const auto cases = read_golden_manifest(kManifest);
  const auto dir = test::scratch_dir();
  GoldenCase c = cases.front();
  auto parts = read_exr(kManifest.parent_path() / c.exr);
  auto& U = *parts[0].image.find("U");
  double peak = 0;
  for (double u : U) peak = std::max(peak, u);
  U[U.size() / 2] += 1e-4 * peak;
  write_exr(dir / c.exr, parts);
  c.checksum = data_checksum(parts);
  std::filesystem::create_directories(dir / c.scene.parent_path());
  std::filesystem::copy_file(kManifest.parent_path() / c.scene, dir / c.scene);
  const GoldenCheck r = check_golden_case(c, dir, dir / "failures");
  EXPECT_FALSE(r.passed);
  EXPECT_NE(r.message.find("/U"), std::string::npos) << r.message;
  EXPECT_TRUE(std::filesystem::exists(dir / "failures" / (c.name + "_difference.exr")));
  // A golden file that no longer matches its manifest checksum is reported as such.
  c.checksum = "0000000000000000";
  const GoldenCheck bad = check_golden_case(c, dir, dir / "failures");
  EXPECT_FALSE(bad.passed);
  EXPECT_NE(bad.message.find("checksum"), std::string::npos) << bad.message;
}

TEST(Golden, ChecksumDependsOnEveryPixelBit) {
  ExrPart p;
  p.name = "ap";
  p.image = Image(3, 2);
  p.image.add_channel("U", 0.25);
  const std::string a = data_checksum({p});
  p.image.channels[0][5] = std::nextafter(0.25f, 1.0f);
  EXPECT_NE(a, data_checksum({p}));
  EXPECT_EQ(a.size(), 16u);
}

}  // namespace
}  // namespace drrlab
