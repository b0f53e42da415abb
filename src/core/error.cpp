#include "core/error.h"

namespace drrlab {

void fail(const std::string& context, const std::string& message) {
  if (context.empty()) throw Error(message);
  throw Error(context + ": " + message);
}

}  // namespace drrlab
