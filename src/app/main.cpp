// drrlab: ground-truth DRRs from CT. `drrlab --help` lists the subcommands.
#include <csignal>
#include <cstdio>
#include <functional>
#include <memory>

#include "app/commands.h"
#include "core/error.h"
#include "core/progress.h"
#include "drrlab/version.h"
#include "reference/methods.h"
#ifdef DRRLAB_WITH_GL
#include "gl/methods.h"
#endif
#include "reference/transgraph/methods.h"

namespace drrlab::cli {
std::unique_ptr<tbb::global_control> apply_common(const Common& common) {
  ProgressReporter::set_globally_enabled(!common.quiet);
  if (common.threads <= 0) return nullptr;
  return std::make_unique<tbb::global_control>(tbb::global_control::max_allowed_parallelism,
                                               static_cast<size_t>(common.threads));
}
}  // namespace drrlab::cli

int main(int argc, char** argv) {
  // A write past the file-size limit (ulimit -f) fails with EFBIG and is reported like a full
  // disk, instead of SIGXFSZ killing the process with a core dump and a temporary left behind.
  std::signal(SIGXFSZ, SIG_IGN);
  drrlab::register_reference_methods();  // the render methods (core/renderer_registry.h)
  drrlab::register_transgraph_methods();
#ifdef DRRLAB_WITH_GL
  drrlab::register_gl_methods();
#endif
  CLI::App app{
      "drrlab: golden digitally reconstructed radiographs (DRRs) from CT, and tools to check fast "
      "renderers against them"};
  app.set_version_flag("--version", std::string("drrlab ") + drrlab::kVersion);
  app.require_subcommand(1);
  drrlab::cli::Common common;
  app.add_option("--threads", common.threads, "worker threads (default: all cores)")
      ->check(CLI::Range(0, 4096));
  app.add_flag("--quiet,-q", common.quiet, "no progress bar");
  drrlab::cli::add_drr_command(app, common);
  drrlab::cli::add_info_command(app, common);
  drrlab::cli::add_compare_command(app, common);
  drrlab::cli::add_bench_command(app, common);
  drrlab::cli::add_golden_command(app, common);
  drrlab::cli::add_transgraph_command(app, common);
  drrlab::cli::add_register_command(app, common);
  drrlab::cli::add_simulate_command(app, common);
  drrlab::cli::add_similarity_command(app, common);
  drrlab::cli::add_study_command(app, common);
  drrlab::cli::add_calib_command(app, common);
  // Global options are also accepted after the subcommand (drrlab drr s.json --threads 2).
  // Nested ones too (drrlab calib distortion P.json -q), where the command does not define them itself.
  std::function<void(CLI::App*)> add_globals = [&](CLI::App* parent) {
    for (auto* sub : parent->get_subcommands({})) {
      if (!sub->get_option_no_throw("--threads"))
        sub->add_option("--threads", common.threads, "worker threads (default: all cores)")
            ->check(CLI::Range(0, 4096));
      if (!sub->get_option_no_throw("--quiet")) sub->add_flag("--quiet,-q", common.quiet, "no progress bar");
      add_globals(sub);
    }
  };
  add_globals(&app);
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e);
  } catch (const drrlab::Error& e) {
    std::fprintf(stderr, "drrlab: error: %s\n", e.what());
    return 1;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "drrlab: error: %s\n", e.what());
    return 1;
  }
  return 0;
}
