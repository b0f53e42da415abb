#include "app/commands.h"

namespace drrlab::cli {
void add_similarity_command(CLI::App&, Common&) {}
}  // namespace drrlab::cli
