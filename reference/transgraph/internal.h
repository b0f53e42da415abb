// drrlab: what the Transgraph's sources (reference/transgraph/*.cpp) share, included by them only
// (the API is reference/transgraph/transgraph.h): the quantised16 range and the 16-bit encoding, and
// the file container (magic, formats, mapping and checks, the hashed writer, header pieces) shared by
// complete files (file.cpp) and shards (shards.cpp).
#pragma once

#include <sys/mman.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <filesystem>
#include <limits>
#include <memory>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "core/atomic_file.h"
#include "core/hash.h"
#include "reference/transgraph/transgraph.h"

namespace drrlab::tg_internal {

using nlohmann::json;

// ---------------------------------------------------------------------------------
// Values (layout.cpp)
// ---------------------------------------------------------------------------------

// quantised16 (header "Value types"): the scale and offset from the minimum and maximum of
// finite values (accumulated over parts: shards), and the rounding of one value.
struct QuantRange {
  double lo = std::numeric_limits<double>::infinity(), hi = -std::numeric_limits<double>::infinity();
  void add(const float* v, size_t n) {
    for (size_t i = 0; i < n; ++i)
      if (std::isfinite(v[i])) lo = std::min<double>(lo, v[i]), hi = std::max<double>(hi, v[i]);
  }
  double offset() const { return lo <= hi ? lo : 0.0; }
  double scale() const { return lo < hi ? (hi - lo) / 65535.0 : 0.0; }
};
// n values of a 16-bit `type` from float32 into out.
void encode16(TransgraphValueType type, const float* in, size_t n, double scale, double offset,
              uint16_t* out);

// ---------------------------------------------------------------------------------
// Files (file.cpp; shards.cpp)
// ---------------------------------------------------------------------------------

inline constexpr char kMagic[8] = {'D', 'R', 'R', 'L', 'A', 'B', 'T', 'G'};

inline constexpr const char* kFormat = "drrlab transgraph";
inline constexpr const char* kShardFormat = "drrlab transgraph shard";

struct Mapping {
  void* addr = nullptr;
  size_t size = 0;
  ~Mapping() {
    if (addr && addr != MAP_FAILED) ::munmap(addr, size);
  }
};

// The size in bytes a Transgraph file (complete or shard) must have by its header: per table
// the sub-array records, the values and the padding to 8 bytes, then the 8-byte checksum. Throws
// naming `file` when the header lacks what the size needs.
uint64_t file_bytes_by_header(const json& h, size_t data_offset, const std::string& file);

// Maps a Transgraph file and checks its magic, version, header, size (against the size its header
// describes) and, with verify_checksum, its checksum.
std::shared_ptr<Mapping> map_checked(const std::filesystem::path& path, json* header, size_t* data_offset,
                                     uint32_t* version_out = nullptr, bool verify_checksum = true);

// Writes a Transgraph file (complete or shard) through an AtomicFile, hashing every byte (FNV-1a
// 64). commit() appends the checksum; the file is renamed into place only when its byte count is
// the one its header describes and it reads back: header, size and checksum (map_checked).
class HashedFileWriter {
 public:
  explicit HashedFileWriter(const std::filesystem::path& path) : out_(path, "Transgraph file") {}
  void put(const void* p, size_t n) {
    if (n == 0) return;
    hash_ = fnv1a(p, n, hash_);
    out_.write(p, n);
  }
  void pad8() {
    static const char kZeros[8] = {};
    put(kZeros, (8 - out_.bytes_written() % 8) % 8);
  }
  // magic | version | 0 | header bytes | header | padding.
  void head(const std::string& header) {
    const uint32_t version = kTransgraphFileVersion, zero = 0;
    const uint64_t header_len = header.size();
    put(kMagic, 8);
    put(&version, 4);
    put(&zero, 4);
    put(&header_len, 8);
    put(header.data(), header.size());
    pad8();
    expected_bytes_ = file_bytes_by_header(json::parse(header), out_.bytes_written(), out_.target().string());
  }
  void commit() {
    const uint64_t sum = hash_;
    out_.write(&sum, 8);
    out_.commit(expected_bytes_, [](const std::filesystem::path& temp) {
      json h;
      size_t off;
      map_checked(temp, &h, &off);
    });
  }

 private:
  AtomicFile out_;
  uint64_t hash_ = kFnv1aSeed;
  uint64_t expected_bytes_ = 0;
};

// The ns * nt sub-array records of a table, as stored (int32 k_lo, l_lo, nk, nl, int64 offset).
std::string sub_records(const TransgraphTable& tb);

// The header text completed with each quantised16 table's scale and offset ({scale, offset} per
// table); unchanged when no table is quantised16. A single build and a merge both come here.
std::string with_quantisation(const std::string& header_text, const std::vector<std::array<double, 2>>& q);

// Writes a shard Transgraph's file (shards.cpp); header_text is the complete file's header.
void write_shard(const std::filesystem::path& path, const Transgraph& tg, const std::string& header_text,
                 const Volume& mu);

}  // namespace drrlab::tg_internal
