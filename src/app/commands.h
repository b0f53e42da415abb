// drrlab CLI: one file per subcommand; each registers itself on the app and runs
// through a callback that may throw drrlab::Error (printed on one line by main).
#pragma once

#include <tbb/global_control.h>

#include <CLI/CLI.hpp>
#include <memory>
#include <string>

namespace drrlab::cli {

struct Common {
  int threads = 0;  // 0: all cores
  bool quiet = false;
};

void add_drr_command(CLI::App& app, Common& common);
void add_info_command(CLI::App& app, Common& common);
void add_compare_command(CLI::App& app, Common& common);
void add_bench_command(CLI::App& app, Common& common);
void add_golden_command(CLI::App& app, Common& common);
void add_transgraph_command(CLI::App& app, Common& common);
void add_register_command(CLI::App& app, Common& common);            // drrlab register
void add_simulate_command(CLI::App& app, Common& common);            // drrlab simulate
void add_similarity_command(CLI::App& app, Common& common);          // drrlab similarity
void add_study_command(CLI::App& app, Common& common);               // drrlab study
void add_calib_command(CLI::App& app, Common& common);               // drrlab calib (calib_commands.h)
void add_bench_smooth_command(CLI::App* bench, Common& common);      // drrlab bench smooth
void add_bench_gl_command(CLI::App* bench, Common& common);          // drrlab bench gl, gl-derivatives
void add_bench_metrics_command(CLI::App* bench, Common& common);     // drrlab bench metrics
void add_bench_transgraph_command(CLI::App* bench, Common& common);  // drrlab bench transgraph
void add_bench_calib_command(CLI::App* bench, Common& common);       // drrlab bench calib-distortion
void add_bench_mesh_command(CLI::App* bench, Common& common);        // drrlab bench mesh (DRRLAB_WITH_EMBREE)

// Applies --threads and --quiet for the duration of a command.
std::unique_ptr<tbb::global_control> apply_common(const Common& common);

}  // namespace drrlab::cli
