#include "app/commands.h"

namespace drrlab::cli {
void add_register_command(CLI::App&, Common&) {}
}  // namespace drrlab::cli
