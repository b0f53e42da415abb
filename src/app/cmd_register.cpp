// drrlab register SCENE.json [--out RESULT.json]: 2D/3D registration (../shared/register-v1.md).
#include <chrono>
#include <cstdio>
#include <filesystem>

#include "app/commands.h"
#include "core/atomic_file.h"
#include "core/error.h"
#include "core/renderer_registry.h"
#include "core/scene.h"
#include "pipeline/pipeline.h"
#include "registration/objective.h"

namespace drrlab::cli {

void add_register_command(CLI::App& app, Common& common) {
  auto* cmd = app.add_subcommand(
      "register", "Register the CT to measured radiographs (the scene's registration section, register-v1)");
  auto scene_path = std::make_shared<std::string>();
  auto out = std::make_shared<std::string>();
  cmd->add_option("scene", *scene_path, "scene file (scene-v1 with a registration section)")->required();
  cmd->add_option("--out,-o", *out, "result JSON (default out/<scene name>_registration.json)");
  cmd->footer(
      "The start pose is poses[0]; render.method renders the DRRs inside the loop. Exit status 0 when the "
      "optimizer terminated normally (converged or at its budget); 1 on bad input (one line naming the file "
      "or field, no result file), and 2 when it failed (the result file says why).");
  cmd->callback([&common, scene_path, out] {
    const auto guard = apply_common(common);
    Scene scene = read_scene_file(*scene_path);
    const registration::RegistrationSettings settings = registration::parse_registration_settings(scene);
    const std::vector<registration::MeasuredView> views = registration::read_measured_views(scene, settings);
    const std::filesystem::path result_path =
        out->empty() ? std::filesystem::path("out") / (scene.file.stem().string() + "_registration.json")
                     : std::filesystem::path(*out);
    if (out->empty()) std::filesystem::create_directories(result_path.parent_path());
    check_output_folder(result_path);
    const RenderMethod* method = RendererRegistry::global().find(scene.render.method);
    if (registration::uses_gradient(settings.optimizer) && !method->capabilities.derivatives)
      fail(scene.file.string() + ": registration.optimizer",
           registration::to_string(settings.optimizer) +
               " needs derivative channels, which render.method \"" + scene.render.method +
               "\" cannot give (" + method->no_derivatives_reason +
               "): use nelder-mead or a method with derivatives");
    scene.render.derivatives = false;  // decided per evaluation by the optimizer
    const SceneData data = load_scene_data(scene);
    const auto renderer = make_renderer(scene, data);
    std::string why;
    if (!renderer->covers_pose(scene.poses[0], &why)) fail(scene.file.string() + ": poses[0]", why);
    const registration::RegistrationResult result = registration::register_views(
        *renderer, method->capabilities.derivatives, views, scene.poses[0], settings);
    const std::string text = registration::result_json(result, settings).dump(2) + "\n";
    write_file_atomically(result_path, text, "--out");
    if (!common.quiet)
      std::fprintf(stderr, "%s: cost %.6f after %d evaluations (%d with gradient) in %.3f s\n",
                   result.termination.c_str(), result.final_cost, result.evaluations,
                   result.gradient_evaluations, result.seconds);
    std::printf("wrote %s\n", result_path.string().c_str());
    if (!result.ok()) throw CLI::RuntimeError(2);
  });
}

}  // namespace drrlab::cli
