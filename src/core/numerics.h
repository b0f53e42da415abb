// drrlab: small numeric helpers shared by the renderers' hot loops.
#pragma once

#include <cstdint>

namespace drrlab {

// floor(x) as an integer for |x| < 2^62 (callers clamp or check the range first): truncation
// and a correction, with no libm call on the hot path (baseline x86-64 has no floor
// instruction).
inline int64_t floor_small(double x) {
  const auto i = static_cast<int64_t>(x);
  return i - static_cast<int64_t>(x < static_cast<double>(i));
}

}  // namespace drrlab
