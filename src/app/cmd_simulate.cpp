// drrlab simulate SCENE.json --out X.exr [--raw RAW.exr] [--seed N]: the measured images of a scene's
// truth pose (poses[0]) through the simulated imaging chain (registration/imaging_chain.h), ready for
// drrlab register (registration.images entries {"path": X.exr, "channel": "U"}, part = imager name).
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <map>

#include "app/commands.h"
#include "core/atomic_file.h"
#include "core/error.h"
#include "core/progress.h"
#include "core/scene.h"
#include "drrlab/version.h"
#include "pipeline/pipeline.h"
#include "registration/imaging_chain.h"

namespace drrlab::cli {

namespace {

// Fails naming `path` unless it ends in .exr and a file can be created in its folder (made if missing).
void check_exr_output(const std::filesystem::path& path, const std::string& option) {
  if (path.extension() != ".exr") fail(path.string(), option + ": must end in .exr");
  std::error_code ec;
  if (path.has_parent_path()) std::filesystem::create_directories(path.parent_path(), ec);
  AtomicFile probe(path, "EXR");  // creates and removes a temporary beside it: the folder is writable
}

}  // namespace

void add_simulate_command(CLI::App& app, Common& common) {
  auto* cmd = app.add_subcommand("simulate",
                                 "Simulate the measured images of a scene's truth pose (poses[0]): "
                                 "simulation.method's DRR through clutter, gain, photon noise and bias "
                                 "(docs/simulation.md)");
  struct Args {
    std::string scene, out, raw;
    uint64_t seed = 0;
    CLI::Option* seed_option = nullptr;
  };
  auto args = std::make_shared<Args>();
  cmd->add_option("scene", args->scene, "scene file with a \"simulation\" section (absent: a clean image)")
      ->required();
  cmd->add_option("--out,-o", args->out, "output EXR: one part per imager, channel U (the measured image)")
      ->required();
  cmd->add_option("--raw", args->raw, "also write the intensity images I' (photon counts), channel I");
  args->seed_option =
      cmd->add_option("--seed", args->seed, "noise seed (overrides simulation.seed), 0 to 2^53 - 1")
          ->check(CLI::Range(uint64_t{0}, (uint64_t{1} << 53) - 1));
  cmd->footer(
      "Exit status 0 on success; on error one line on stderr naming the file and field, status 1, and no "
      "output file.");
  cmd->callback([&common, args] {
    const auto guard = apply_common(common);
    const Scene scene = read_scene_file(args->scene);
    registration::SimulationSettings settings = registration::parse_simulation_settings(scene);
    if (args->seed_option->count() > 0) settings.seed = args->seed;
    registration::require_distinct_model(scene, settings);
    check_exr_output(args->out, "--out");
    if (!args->raw.empty()) check_exr_output(args->raw, "--raw");

    const auto t0 = std::chrono::steady_clock::now();
    const SceneData data = load_scene_data(scene);
    const registration::SimulationRenderer renderer(scene, settings, data);
    const auto t1 = std::chrono::steady_clock::now();

    int64_t pixels = 0;
    for (const auto& im : scene.imagers) pixels += static_cast<int64_t>(im.cols) * im.rows;
    ProgressReporter bar("simulate " + settings.method, pixels, !common.quiet);
    const Pose& truth = scene.poses.front();
    std::map<std::string, std::string> attributes{
        {"drrlab.truth_pose", registration::pose_to_json(truth).dump()},
        {"drrlab.simulation", registration::to_json(settings).dump()},
        {"drrlab.scene", scene.json.dump()},
        {"drrlab.version", kVersion},
        {"drrlab.method", settings.method}};
    std::vector<ExrPart> parts, raw_parts;
    std::vector<double> U_ct;
    double chain_s = 0;
    int64_t clamped = 0;
    for (size_t n = 0; n < scene.imagers.size(); ++n) {
      const Imager& imager = scene.imagers[n];
      renderer.render_U(imager, truth, U_ct, &bar);
      const auto tc = std::chrono::steady_clock::now();
      registration::SimulatedView view = registration::simulate_view(
          U_ct, imager, settings, registration::view_seed(settings.seed, n), !args->raw.empty());
      chain_s += std::chrono::duration<double>(std::chrono::steady_clock::now() - tc).count();
      clamped += view.clamped_pixels;
      ExrPart part;
      part.name = imager.name;
      part.attributes = attributes;
      part.attributes["drrlab.clamped_pixels"] = std::to_string(view.clamped_pixels);
      if (!args->raw.empty()) {
        ExrPart raw = part;
        raw.image = Image(imager.cols, imager.rows);
        raw.image.names = {"I"};
        raw.image.channels = {std::move(view.intensity)};
        raw_parts.push_back(std::move(raw));
      }
      part.image = Image(imager.cols, imager.rows);
      part.image.names = {"U"};
      part.image.channels = {std::move(view.U)};
      parts.push_back(std::move(part));
    }
    bar.done();
    const double render_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t1).count();
    write_exr(args->out, parts);
    if (!args->raw.empty()) {
      try {
        write_exr(args->raw, raw_parts);
      } catch (...) {  // both files or neither
        std::error_code ec;
        std::filesystem::remove(args->out, ec);
        throw;
      }
    }
    std::printf("wrote %s\n", args->out.c_str());
    if (!args->raw.empty()) std::printf("wrote %s\n", args->raw.c_str());
    std::printf(
        "simulation.method %s: %zu imager(s), prepare %.3f s, render and chain %.3f s (chain %.4f s)\n",
        settings.method.c_str(), scene.imagers.size(), std::chrono::duration<double>(t1 - t0).count(),
        render_s, chain_s);
    if (clamped > 0)
      std::fprintf(stderr,
                   "drrlab: warning: %lld pixels had I' - b below simulation.clamp_counts and were clamped "
                   "(EXR attribute drrlab.clamped_pixels)\n",
                   static_cast<long long>(clamped));
  });
}

}  // namespace drrlab::cli
