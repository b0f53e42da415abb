#include "app/commands.h"

namespace drrlab::cli {
void add_simulate_command(CLI::App&, Common&) {}
}  // namespace drrlab::cli
