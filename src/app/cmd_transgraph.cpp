// drrlab transgraph build|merge|info: precompute a Transgraph for a scene (seed ch. 3.2-3.3),
// possibly as one shard of a distributed build (--shard I/N), assemble shards, and describe a
// Transgraph file.
#include <array>
#include <cstdio>
#include <filesystem>
#include <vector>

#include "app/commands.h"
#include "core/atomic_file.h"
#include "core/error.h"
#include "pipeline/pipeline.h"
#include "reference/transgraph/transgraph.h"

namespace drrlab::cli {

void add_transgraph_command(CLI::App& app, Common& common) {
  auto* cmd =
      app.add_subcommand("transgraph", "Build or describe Transgraph files (precomputed line integrals)");
  cmd->require_subcommand(1);
  struct Args {
    std::string scene, out, file, shard;
    std::vector<std::string> shards;
    double max_memory_gib = 4.0;
    bool force = false, verify = false;
  };
  auto args = std::make_shared<Args>();
  auto* build =
      cmd->add_subcommand("build", "Build one Transgraph per imager from the scene's \"transgraph\" section");
  build->add_option("SCENE", args->scene, "scene.json")->required();
  build->add_option("--out", args->out, "output Transgraph file")->required();
  build->add_option("--max-memory-gib", args->max_memory_gib, "refuse to build past this size (default 4)");
  build->add_flag("--force", args->force, "build past --max-memory-gib");
  build->add_option(
      "--shard", args->shard,
      "I/N: build only shard I (0 <= I < N) of N, for a job array; assemble with transgraph merge");
  build->callback([&common, args] {
    const auto guard = apply_common(common);
    std::array<int32_t, 2> shard{0, 0};
    if (!args->shard.empty()) shard = parse_transgraph_shard(args->shard, "--shard");
    check_output_folder(args->out);  // before a build that may take hours
    const Scene scene = read_scene_file(args->scene);
    if (!scene.volume.meshes.empty())
      fail(args->scene,
           "volume.meshes: a Transgraph tabulates the CT's line integrals only, and meshes are not in it; "
           "build from a scene without meshes");
    const TransgraphSettings st = parse_transgraph_settings(scene);
    const SceneData data = load_scene_data(scene);
    if (!data.mu)
      fail(args->scene, "volume: the Transgraph needs a voxel volume (give volume.voxels for a phantom)");
    TransgraphBuildOptions opt;
    opt.max_memory_gib = args->max_memory_gib;
    opt.force = args->force;
    opt.progress = !common.quiet;
    opt.shard_index = shard[0];
    opt.shard_count = shard[1];
    const Transgraph tg = build_transgraph(*data.mu, scene.imagers, st, opt);
    write_transgraph(args->out, tg, scene.imagers, *data.mu);
    if (shard[1] > 0)
      std::printf("wrote %s (shard %d of %d)\n", args->out.c_str(), shard[0], shard[1]);
    else
      std::printf("wrote %s\n", args->out.c_str());
  });
  auto* merge = cmd->add_subcommand("merge",
                                    "Assemble the shard files of a distributed build (--shard I/N) into one "
                                    "Transgraph file, identical to a single-machine build");
  merge->add_option("OUT", args->out, "output Transgraph file")->required();
  merge->add_option("SHARDS", args->shards, "every shard file of the build, in any order")->required();
  merge->callback([&common, args] {
    const auto guard = apply_common(common);
    check_output_folder(args->out);
    std::vector<std::filesystem::path> shards(args->shards.begin(), args->shards.end());
    const int32_t n = merge_transgraph_shards(args->out, shards);
    std::printf("wrote %s (merged %d shards)\n", args->out.c_str(), n);
  });
  auto* info = cmd->add_subcommand(
      "info", "Print the header of a Transgraph file after checking its size against the header");
  info->add_option("FILE", args->file, "Transgraph file (complete or shard)")->required();
  info->add_flag("--verify", args->verify, "also verify the checksum over every byte (reads the whole file)");
  info->callback([args] {
    const auto h = read_transgraph_header(args->file, args->verify);
    std::printf("%s\n", h.dump(2).c_str());
    std::fprintf(stderr, "%s: size matches its header; checksum %s\n", args->file.c_str(),
                 args->verify ? "verified" : "not read (--verify reads it)");
  });
}

}  // namespace drrlab::cli
