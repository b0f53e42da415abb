// drrlab drr [SCENE.json] [--out PATH]: render a scene (or the built-in phantom scene).
#include <cstdio>
#include <iostream>

#include "app/commands.h"
#include "core/error.h"
#include "core/scene.h"
#include "pipeline/pipeline.h"
#include "reference/transgraph/transgraph.h"  // parse_transgraph_shard: the same I/N as transgraph build

namespace drrlab::cli {

void add_drr_command(CLI::App& app, Common& common) {
  auto* cmd = app.add_subcommand("drr", "Render the DRRs of a scene file (scene-v1) into OpenEXR");
  auto scene_path = std::make_shared<std::string>();
  auto out = std::make_shared<std::string>();
  auto print_scene = std::make_shared<bool>(false);
  auto shard = std::make_shared<std::string>();
  cmd->add_option("scene", *scene_path,
                  "scene file (JSON, scene-v1); without one the built-in 3D Shepp-Logan scene is rendered");
  cmd->add_option("--out,-o", *out, "output EXR path (overrides output.path)");
  cmd->add_flag("--print-default-scene", *print_scene, "print the built-in scene's JSON and exit");
  cmd->add_option("--shard", *shard,
                  "I/N: render only shard I (0 <= I < N) of N of the poses, each into the file the whole run "
                  "writes (for a job array; the shards' files together are the whole run's)");
  cmd->footer(
      "Exit status 0 on success; on error one line on stderr naming the file and field, status 1, and no "
      "output file.");
  cmd->callback([&common, scene_path, out, print_scene, shard] {
    const auto guard = apply_common(common);
    if (*print_scene) {
      std::cout << default_scene_json().dump(2) << "\n";
      return;
    }
    std::array<int32_t, 2> shard_in{0, 0};
    if (!shard->empty()) shard_in = parse_transgraph_shard(*shard, "--shard");
    const Scene scene = scene_path->empty() ? parse_scene(default_scene_json(), "<built-in scene>")
                                            : read_scene_file(*scene_path);
    const SceneRenderReport r = render_scene(scene, *out, !common.quiet, shard_in);
    for (const auto& p : r.written) std::printf("wrote %s\n", p.string().c_str());
    std::printf("method %s: %lld rays in %.4f s (%.3g rays/s)", scene.render.method.c_str(),
                static_cast<long long>(r.rays), r.render_seconds, r.rays / std::max(r.render_seconds, 1e-12));
    if (r.voxel_steps > 0)
      std::printf(", %.3g voxel steps/s", r.voxel_steps / std::max(r.render_seconds, 1e-12));
    std::printf("; prepare %.3f s\n", r.prepare_seconds);
    std::printf("%lld images in %.4f s (%.4g images/s, rendering and writing, %s)\n",
                static_cast<long long>(r.images), r.loop_seconds, r.images / std::max(r.loop_seconds, 1e-12),
                exr_compression_name(scene.output_compression));
    if (r.saturated_pixels > 0)
      std::fprintf(stderr,
                   "drrlab: warning: %lld pixels reached the accumulator's ceiling and may be clipped "
                   "(EXR attribute drrlab.saturated_pixels; see README render.gl)\n",
                   static_cast<long long>(r.saturated_pixels));
  });
}

}  // namespace drrlab::cli
