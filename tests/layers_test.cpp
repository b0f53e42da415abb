// The layers (README, "Layers"): no file includes a header of a layer above its own, and every
// quoted include names its module ("core/volume.h", "reference/exact_caster.h"). The layers,
// bottom to top:
//   core        src/core/             imaging model, volumes, images, scenes, renderer interface
//                                     and registry, phantoms, shared utilities
//   pipeline    src/pipeline/         scene -> renders via the registry; golden files
//   registration src/registration/    the registration loop: metrics, optimizers, objective, simulation;
//                                     above the pipeline (it makes renderers for scenes through it)
//   reference   reference/            golden producers (exact, trilinear, sampled, analytic)
//   oracle      reference/oracle/     the float64 Siddon test oracle
//   transgraph  reference/transgraph/ the Transgraph, built by the golden producers
//   gl, calib   gl/, calib/           the OpenGL cross-check, imager calibration
//   app         src/app/              the drrlab CLI and its benches
#include <gtest/gtest.h>

#include <filesystem>
#include <fstream>
#include <map>
#include <regex>
#include <set>
#include <sstream>
#include <string>
#include <vector>

namespace drrlab {
namespace {

namespace fs = std::filesystem;

// The layer a module path names ("core/volume.h", "reference/oracle/siddon.h"; "" when none). An
// include is a module path; a source file's module path is its path from the root without "src/".
std::string layer_of(const std::string& module_path) {
  if (module_path == "drrlab/version.h") return "generated";
  static const std::pair<const char*, const char*> kPrefixes[] = {{"core/", "core"},
                                                                  {"pipeline/", "pipeline"},
                                                                  {"registration/", "registration"},
                                                                  {"app/", "app"},
                                                                  {"reference/oracle/", "oracle"},
                                                                  {"reference/transgraph/", "transgraph"},
                                                                  {"reference/", "reference"},
                                                                  {"gl/", "gl"},
                                                                  {"calib/", "calib"},
                                                                  {"tests/", "tests"}};
  for (const auto& [prefix, layer] : kPrefixes)
    if (module_path.rfind(prefix, 0) == 0) return layer;
  return "";
}
std::string layer_of_file(const std::string& rel) {
  return layer_of(rel.rfind("src/", 0) == 0 ? rel.substr(4) : rel);
}

const std::map<std::string, std::set<std::string>>& allowed() {
  static const std::map<std::string, std::set<std::string>> kAllowed = {
      {"core", {"core", "generated"}},
      {"pipeline", {"core", "pipeline", "generated"}},
      {"registration", {"core", "pipeline", "registration", "generated"}},
      {"reference", {"core", "reference", "generated"}},
      {"oracle", {"core", "oracle", "generated"}},
      {"transgraph", {"core", "reference", "transgraph", "generated"}},
      {"gl", {"core", "gl", "generated"}},
      {"calib", {"core", "registration", "calib", "generated"}},  // registration: the optimizers
      {"app",
       {"core", "pipeline", "registration", "reference", "oracle", "transgraph", "gl", "calib", "app",
        "generated"}},
  };
  return kAllowed;
}

// The violations in one file's text: "file:line: includes X (layer a -> b)".
std::vector<std::string> violations(const std::string& rel, const std::string& text) {
  std::vector<std::string> out;
  const std::string layer = layer_of_file(rel);
  if (layer.empty()) return out;
  static const std::regex kInclude(R"(^\s*#\s*include\s*"([^"]+)\")");
  std::istringstream in(text);
  std::string line;
  for (int n = 1; std::getline(in, line); ++n) {
    std::smatch m;
    if (!std::regex_search(line, m, kInclude)) continue;
    const std::string inc = m[1];
    const std::string to = layer_of(inc);
    const std::string where = rel + ":" + std::to_string(n) + ": includes \"" + inc + "\"";
    if (to.empty())
      out.push_back(where + " (name the module: \"core/...\", \"reference/...\")");
    else if (!allowed().at(layer).count(to))
      out.push_back(where + " (layer " + layer + " may not include layer " + to + ")");
  }
  return out;
}

TEST(Layers, NoIncludeCrossesALayerUpward) {
  const fs::path root = DRRLAB_SOURCE_DIR;
  int files = 0;
  std::vector<std::string> all;
  for (const char* top : {"src", "reference", "gl", "calib"}) {
    if (!fs::exists(root / top)) continue;
    for (const auto& e : fs::recursive_directory_iterator(root / top)) {
      const std::string ext = e.path().extension().string();
      if (!e.is_regular_file() || (ext != ".h" && ext != ".cpp" && ext != ".hpp" && ext != ".cc")) continue;
      const std::string rel = fs::relative(e.path(), root).generic_string();
      ASSERT_FALSE(layer_of_file(rel).empty())
          << rel << " is in no layer (a new folder? add it here and to the README)";
      std::ifstream f(e.path());
      const std::string text((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
      for (auto& v : violations(rel, text)) all.push_back(v);
      ++files;
    }
  }
  EXPECT_GT(files, 40);
  std::string list;
  for (const auto& v : all) list += "\n  " + v;
  EXPECT_TRUE(all.empty()) << all.size() << " upward or unnamed includes:" << list;
}

// The check itself catches what it must (so an empty result above means something).
TEST(Layers, TheCheckFindsUpwardAndUnnamedIncludes) {
  EXPECT_EQ(violations("src/core/scene.cpp", "#include \"pipeline/pipeline.h\"\n").size(), 1u);
  EXPECT_EQ(violations("src/core/scene.cpp", "#include \"reference/trilinear.h\"\n").size(), 1u);
  EXPECT_EQ(violations("reference/trilinear.cpp", "#include \"reference/transgraph/transgraph.h\"\n").size(),
            1u);
  EXPECT_EQ(violations("reference/exact_caster.cpp", "  #  include \"pipeline/golden.h\"\n").size(), 1u);
  EXPECT_EQ(violations("gl/accumulator.cpp", "#include \"reference/exact_caster.h\"\n").size(), 1u);
  EXPECT_EQ(violations("src/pipeline/golden.cpp", "#include \"app/commands.h\"\n").size(), 1u);
  EXPECT_EQ(violations("src/core/image.cpp", "#include \"volume.h\"\n").size(), 1u);  // names no module
  EXPECT_TRUE(violations("src/app/main.cpp", "#include \"reference/methods.h\"\n#include \"core/error.h\"\n")
                  .empty());
  EXPECT_TRUE(violations("reference/transgraph/build.cpp", "#include \"reference/trilinear.h\"\n").empty());
  EXPECT_TRUE(violations("src/core/scene.cpp", "#include <vector>\n#include \"drrlab/version.h\"\n").empty());
}

}  // namespace
}  // namespace drrlab
