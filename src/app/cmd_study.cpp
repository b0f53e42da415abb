#include "app/commands.h"

namespace drrlab::cli {
void add_study_command(CLI::App&, Common&) {}
}  // namespace drrlab::cli
