// drrlab: the one content hash (FNV-1a, 64 bit) of Transgraph files, shard fingerprints and
// golden checksums. Not cryptographic: it detects truncation, corruption and mix-ups.
#pragma once

#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <string>

namespace drrlab {

constexpr uint64_t kFnv1aSeed = 1469598103934665603ull;

// Continues the hash `h` over n bytes.
inline uint64_t fnv1a(const void* data, size_t n, uint64_t h = kFnv1aSeed) {
  const auto* p = static_cast<const unsigned char*>(data);
  for (size_t i = 0; i < n; ++i) h = (h ^ p[i]) * 1099511628211ull;
  return h;
}

// 16 lower-case hex digits.
inline std::string hex64(uint64_t x) {
  char buf[17];
  std::snprintf(buf, sizeof buf, "%016llx", static_cast<unsigned long long>(x));
  return buf;
}

}  // namespace drrlab
