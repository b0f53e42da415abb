// drrlab golden check|regenerate: the golden files of golden/manifest.json.
#include <cstdio>

#include "app/commands.h"
#include "core/error.h"
#include "pipeline/golden.h"

namespace drrlab::cli {

void add_golden_command(CLI::App& app, Common& common) {
  auto* cmd =
      app.add_subcommand("golden", "Check or regenerate the golden DRRs listed in golden/manifest.json");
  cmd->require_subcommand(1);
  auto manifest = std::make_shared<std::string>("golden/manifest.json");
  auto* check = cmd->add_subcommand("check", "Render every golden scene and compare it with its golden EXR");
  auto* regen = cmd->add_subcommand(
      "regenerate",
      "Re-render every golden EXR and rewrite the manifest's checksums (the only way they change)");
  for (auto* c : {check, regen})
    c->add_option("--manifest", *manifest, "manifest path (default golden/manifest.json)");
  auto scratch = std::make_shared<std::string>("out/golden_check");
  check->add_option("--scratch", *scratch, "folder for rendered and difference images of failing cases");
  check->callback([&common, manifest, scratch] {
    const auto guard = apply_common(common);
    const auto cases = read_golden_manifest(*manifest);
    const auto dir = std::filesystem::path(*manifest).parent_path();
    int failed = 0;
    for (const auto& c : cases) {
      const GoldenCheck r = check_golden_case(c, dir, *scratch);
      double worst = 0;
      for (const auto& d : r.diffs) worst = std::max(worst, d.max_rel);
      std::printf("%-28s %s  worst max_rel %.3e  %s\n", c.name.c_str(), r.passed ? "ok  " : "FAIL", worst,
                  r.message.c_str());
      failed += !r.passed;
    }
    if (failed) fail(*manifest, std::to_string(failed) + " golden case(s) failed");
  });
  regen->callback([&common, manifest] {
    const auto guard = apply_common(common);
    for (const auto& line : regenerate_golden(*manifest)) std::printf("%s\n", line.c_str());
  });
}

}  // namespace drrlab::cli
