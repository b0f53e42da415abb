// drrlab: one exception type for every library error, carrying its context.
//
// Library code throws drrlab::Error with a message that already names the file,
// JSON field path or voxel index at fault; the CLI prints what() on one line and
// exits non-zero. DRRLAB_CHECK states invariants and stays on in every build.
#pragma once

#include <stdexcept>
#include <string>

namespace drrlab {

class Error : public std::runtime_error {
 public:
  explicit Error(const std::string& message) : std::runtime_error(message) {}
};

// "context: message" with the context left out when empty.
[[noreturn]] void fail(const std::string& context, const std::string& message);

// A number for a message: printf's "%.<digits>g" ("nan", "inf" as printf writes them).
std::string number_text(double v, int digits = 6);

}  // namespace drrlab

#define DRRLAB_CHECK(cond, msg)                                                  \
  do {                                                                           \
    if (!(cond))                                                                 \
      ::drrlab::fail(std::string(__FILE__) + ":" + std::to_string(__LINE__),     \
                     std::string("internal check failed: " #cond ": ") + (msg)); \
  } while (0)
