// drrlab: what the volume readers and writers share (internal: included only by
// src/core/volume_io/*.cpp).
//
// Byte sources (a plain file region, a zlib/gzip stream, a gzFile) and sinks (AtomicOutput,
// Deflater), the decoding of any stored element type into the float buffer, 1 MiB at a time,
// text helpers for headers and messages, and the per-format readers that read_volume()
// dispatches to. Each format's reader and writer live in nifti.cpp, metaimage.cpp, nrrd.cpp.
#pragma once

#include <zlib.h>

#include <Eigen/Core>
#include <bit>
#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <filesystem>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "core/atomic_file.h"
#include "core/volume.h"

namespace drrlab::volume_io {

inline constexpr size_t kChunkBytes = size_t{1} << 20;  // a multiple of every element size
inline constexpr bool kHostIsBigEndian = std::endian::native == std::endian::big;

// ---------------------------------------------------------------------------------------------
// Small text helpers.

std::string lower(std::string_view s);
std::string trim(std::string_view s);
// File-supplied text quoted into an error message: messages stay one printable line.
std::string printable(std::string_view s);
std::vector<std::string> split_ws(std::string_view s);
std::optional<double> parse_double(std::string_view s);
// Shortest text that reads back to the same double (geometry round-trips bit for bit).
std::string format_double(double v);
std::string errno_text();
bool ends_with(const std::string& s, const std::string& suffix);
std::string join3(const Eigen::Vector3d& v, const char* separator);

// ---------------------------------------------------------------------------------------------
// Scalar types shared by the three formats.

enum class ScalarType { U8, I8, I16, U16, I32, U32, I64, U64, F32, F64 };

const char* type_name(ScalarType t);
int64_t type_bytes(ScalarType t);

// ---------------------------------------------------------------------------------------------
// Byte sources: where voxel bytes come from (plain file region, zlib/gzip stream, gzFile).

struct FileCloser {
  void operator()(std::FILE* f) const { std::fclose(f); }
};
using FilePtr = std::unique_ptr<std::FILE, FileCloser>;

FilePtr open_for_reading(const std::string& context, const std::filesystem::path& path,
                         const std::string& role);
int64_t file_size(const std::string& context, std::FILE* f);

class ByteSource {
 public:
  virtual ~ByteSource() = default;
  // Fills up to n bytes and returns how many; fewer only where the data ends.
  virtual size_t read(unsigned char* dst, size_t n) = 0;
  // Why the data ended, for truncation messages ("" when it simply ended).
  virtual std::string end_note() const { return ""; }
};

class FileSource final : public ByteSource {
 public:
  FileSource(const std::string& context, std::FILE* file, int64_t offset);
  size_t read(unsigned char* dst, size_t n) override;

 private:
  std::string context_;
  std::FILE* file_;
};

// A zlib or gzip stream (windowBits 15 + 32 detects which) starting at `offset`, optionally
// limited to `limit` compressed bytes.
class InflateSource final : public ByteSource {
 public:
  InflateSource(const std::string& context, std::FILE* file, int64_t offset, int64_t limit);
  ~InflateSource() override;
  InflateSource(const InflateSource&) = delete;
  InflateSource& operator=(const InflateSource&) = delete;

  size_t read(unsigned char* dst, size_t n) override;
  std::string end_note() const override { return note_; }

 private:
  void refill();

  std::string context_;
  std::FILE* file_;
  int64_t remaining_in_;  // -1: to the end of the file
  std::vector<unsigned char> in_;
  z_stream stream_;
  bool input_eof_ = false;
  bool ended_ = false;
  std::string note_;
};

// gzread reads gzip and plain files alike, which is what .nii/.nii.gz need.
class GzSource final : public ByteSource {
 public:
  GzSource(const std::string& context, const std::filesystem::path& path);
  ~GzSource() override;
  GzSource(const GzSource&) = delete;
  GzSource& operator=(const GzSource&) = delete;

  size_t read(unsigned char* dst, size_t n) override;
  std::string end_note() const override { return note_; }

 private:
  std::string context_;
  gzFile file_ = nullptr;
  std::string note_;
};

// ---------------------------------------------------------------------------------------------
// Voxel decoding: raw bytes of any stored type -> float, chunk by chunk.

struct Scaling {
  bool active = false;
  double slope = 1;
  double intercept = 0;
};

[[noreturn]] void fail_truncated(const std::string& context, int64_t expected, int64_t got,
                                 const std::string& note = "");
// For uncompressed data the file size tells truncation and surplus before anything is allocated.
void check_raw_size(const std::string& context, int64_t expected, int64_t available);
void discard(ByteSource& source, int64_t bytes, const std::string& context, const std::string& what);
// Fills volume.data (already validated dims) from `source`. check_surplus: decompressed data
// longer than the header says is an error (a wrong type or size in the header).
void decode_voxels(ByteSource& source, const std::string& context, ScalarType type, bool swap,
                   const Scaling& scaling, bool check_surplus, Volume& volume);
void check_finite(const std::string& context, Volume& volume);
// Spacing and direction from a 3x3 matrix whose columns are the voxel steps (NIfTI, NRRD).
void split_steps(const Eigen::Matrix3d& steps, Eigen::Vector3d& spacing_mm, Eigen::Matrix3d& direction);

// ---------------------------------------------------------------------------------------------
// Header line reading (MetaImage, NRRD) with the byte offset just past each line.

class LineReader {
 public:
  LineReader(const std::string& context, std::FILE* file) : context_(context), file_(file) {}
  bool next(std::string& line);
  int64_t offset() const { return offset_; }
  int lines() const { return lines_; }

 private:
  std::string context_;
  std::FILE* file_;
  int64_t offset_ = 0;
  int lines_ = 0;
};

bool contains_binary(const std::string& line);
// Multi-file forms: "LIST ..." or "pattern%03d.raw min max step ..." (a plain name may hold spaces).
bool is_file_list(const std::string& name);
std::filesystem::path resolve_data_file(const std::filesystem::path& header, const std::string& name);
// `count` whitespace-separated numbers (integers) for `key`, or an error quoting `value`.
std::vector<double> parse_doubles(const std::string& ctx, const std::string& key, const std::string& value,
                                  size_t count);
std::vector<int64_t> parse_ints(const std::string& ctx, const std::string& key, const std::string& value,
                                size_t count);

// ---------------------------------------------------------------------------------------------
// Byte sinks (writers).

// Every volume file goes through the one checked writer (core/atomic_file.h): whole or absent.
struct AtomicOutput : AtomicFile {
  explicit AtomicOutput(const std::filesystem::path& target) : AtomicFile(target, "volume file") {}
  int64_t bytes() const { return static_cast<int64_t>(bytes_written()); }
};

using ByteSink = std::function<void(const unsigned char*, size_t)>;

// zlib (windowBits 15, as MetaIO writes) or gzip (31) compression into a sink.
class Deflater {
 public:
  Deflater(const std::string& context, int window_bits, ByteSink sink);
  ~Deflater();
  Deflater(const Deflater&) = delete;
  Deflater& operator=(const Deflater&) = delete;

  void write(const unsigned char* data, size_t n);
  void finish();

 private:
  void pump(int flush);

  std::string context_;
  ByteSink sink_;
  std::vector<unsigned char> out_;
  z_stream stream_;
};

// Feeds the voxels as little-endian float32 to `sink`, 1 MiB at a time.
void emit_voxels_le(const Volume& volume, const ByteSink& sink);
void check_writable(const std::filesystem::path& path, const Volume& volume);
// Writes the voxel payload (raw or compressed) into `out`.
void write_payload(AtomicOutput& out, const Volume& volume, int window_bits, const std::string& ctx);

// ---------------------------------------------------------------------------------------------
// The readers read_volume() dispatches to; `ctx` names the file in messages.

Volume read_nifti(const std::filesystem::path& path, const std::string& ctx);      // nifti.cpp
Volume read_metaimage(const std::filesystem::path& path, const std::string& ctx);  // metaimage.cpp
Volume read_nrrd(const std::filesystem::path& path, const std::string& ctx,
                 bool detached_header);  // nrrd.cpp

}  // namespace drrlab::volume_io
