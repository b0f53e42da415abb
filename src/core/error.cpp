#include "core/error.h"

#include <cstdio>

namespace drrlab {

void fail(const std::string& context, const std::string& message) {
  if (context.empty()) throw Error(message);
  throw Error(context + ": " + message);
}

std::string number_text(double v, int digits) {
  char buf[64];
  std::snprintf(buf, sizeof buf, "%.*g", digits, v);
  return buf;
}

}  // namespace drrlab
