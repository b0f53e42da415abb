// Hand-written readers and writers for NIfTI-1, MetaImage and NRRD (zlib only, no ITK).
//
// Geometry follows ITK exactly so the CT frame is LPS millimetres as ITK would report it:
// NIfTI world coordinates are RAS and get their first two rows negated; MetaImage is LPS
// already; NRRD is converted from its named space. Voxel data is streamed in 1 MiB chunks
// straight into the float buffer, so a volume is held in memory once, never twice.
#include <unistd.h>
#include <zlib.h>

#include <Eigen/Dense>
#include <algorithm>
#include <atomic>
#include <bit>
#include <cctype>
#include <cerrno>
#include <charconv>
#include <climits>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <functional>
#include <map>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "core/atomic_file.h"
#include "core/error.h"
#include "core/volume.h"

namespace drrlab {

namespace fs = std::filesystem;

namespace {

constexpr size_t kChunkBytes = size_t{1} << 20;  // a multiple of every element size
constexpr size_t kMaxHeaderLine = 1 << 16;       // longer lines mean binary data, not a header
constexpr int kMaxHeaderLines = 4096;
constexpr int kNiftiHeaderBytes = 348;

// ---------------------------------------------------------------------------------------------
// Small text helpers.

std::string lower(std::string_view s) {
  std::string out(s);
  for (auto& c : out) c = static_cast<char>(std::tolower(static_cast<unsigned char>(c)));
  return out;
}

std::string trim(std::string_view s) {
  size_t b = 0, e = s.size();
  while (b < e && std::isspace(static_cast<unsigned char>(s[b]))) ++b;
  while (e > b && std::isspace(static_cast<unsigned char>(s[e - 1]))) --e;
  return std::string(s.substr(b, e - b));
}

// File-supplied text quoted into an error message: messages stay one printable line.
std::string printable(std::string_view s) {
  std::string out;
  for (char c : s.substr(0, 80)) {
    const auto u = static_cast<unsigned char>(c);
    out += (u >= 32 && u < 127) ? c : '?';
  }
  if (s.size() > 80) out += "...";
  return "'" + out + "'";
}

std::vector<std::string> split_ws(std::string_view s) {
  std::vector<std::string> out;
  size_t i = 0;
  while (i < s.size()) {
    while (i < s.size() && std::isspace(static_cast<unsigned char>(s[i]))) ++i;
    size_t j = i;
    while (j < s.size() && !std::isspace(static_cast<unsigned char>(s[j]))) ++j;
    if (j > i) out.emplace_back(s.substr(i, j - i));
    i = j;
  }
  return out;
}

std::optional<double> parse_double(std::string_view s) {
  if (!s.empty() && s[0] == '+') s.remove_prefix(1);  // from_chars rejects an explicit plus
  double value = 0;
  const auto [ptr, ec] = std::from_chars(s.data(), s.data() + s.size(), value);
  if (ec != std::errc() || ptr != s.data() + s.size() || s.empty()) return std::nullopt;
  return value;
}

std::optional<int64_t> parse_int64(std::string_view s) {
  if (!s.empty() && s[0] == '+') s.remove_prefix(1);
  int64_t value = 0;
  const auto [ptr, ec] = std::from_chars(s.data(), s.data() + s.size(), value);
  if (ec != std::errc() || ptr != s.data() + s.size() || s.empty()) return std::nullopt;
  return value;
}

// Shortest text that reads back to the same double (geometry round-trips bit for bit).
std::string format_double(double v) {
  char buffer[64];
  const auto [ptr, ec] = std::to_chars(buffer, buffer + sizeof buffer, v);
  return std::string(buffer, ptr);
}

std::string errno_text() { return std::strerror(errno); }

// ---------------------------------------------------------------------------------------------
// Scalar types shared by the three formats.

enum class ScalarType { U8, I8, I16, U16, I32, U32, I64, U64, F32, F64 };

const char* type_name(ScalarType t) {
  switch (t) {
    case ScalarType::U8:
      return "uint8";
    case ScalarType::I8:
      return "int8";
    case ScalarType::I16:
      return "int16";
    case ScalarType::U16:
      return "uint16";
    case ScalarType::I32:
      return "int32";
    case ScalarType::U32:
      return "uint32";
    case ScalarType::I64:
      return "int64";
    case ScalarType::U64:
      return "uint64";
    case ScalarType::F32:
      return "float32";
    case ScalarType::F64:
      return "float64";
  }
  return "?";
}

int64_t type_bytes(ScalarType t) {
  switch (t) {
    case ScalarType::U8:
    case ScalarType::I8:
      return 1;
    case ScalarType::I16:
    case ScalarType::U16:
      return 2;
    case ScalarType::I32:
    case ScalarType::U32:
    case ScalarType::F32:
      return 4;
    case ScalarType::I64:
    case ScalarType::U64:
    case ScalarType::F64:
      return 8;
  }
  return 1;
}

constexpr bool kHostIsBigEndian = std::endian::native == std::endian::big;

// ---------------------------------------------------------------------------------------------
// Byte sources: where voxel bytes come from (plain file region, zlib/gzip stream, gzFile).

struct FileCloser {
  void operator()(std::FILE* f) const { std::fclose(f); }
};
using FilePtr = std::unique_ptr<std::FILE, FileCloser>;

FilePtr open_for_reading(const std::string& context, const fs::path& path, const std::string& role) {
  std::FILE* f = std::fopen(path.c_str(), "rb");
  if (!f) {
    if (role.empty()) fail(context, "cannot open: " + errno_text());
    fail(context, "cannot open " + role + " " + path.string() + ": " + errno_text());
  }
  return FilePtr(f);
}

int64_t file_size(const std::string& context, std::FILE* f) {
  if (fseeko(f, 0, SEEK_END) != 0) fail(context, "cannot seek: " + errno_text());
  const off_t size = ftello(f);
  if (size < 0) fail(context, "cannot tell file size: " + errno_text());
  return static_cast<int64_t>(size);
}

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
  FileSource(const std::string& context, std::FILE* file, int64_t offset) : context_(context), file_(file) {
    if (fseeko(file_, static_cast<off_t>(offset), SEEK_SET) != 0)
      fail(context_, "cannot seek: " + errno_text());
  }
  size_t read(unsigned char* dst, size_t n) override {
    const size_t got = std::fread(dst, 1, n, file_);
    if (got < n && std::ferror(file_)) fail(context_, "read error: " + errno_text());
    return got;
  }

 private:
  std::string context_;
  std::FILE* file_;
};

// A zlib or gzip stream (windowBits 15 + 32 detects which) starting at `offset`, optionally
// limited to `limit` compressed bytes.
class InflateSource final : public ByteSource {
 public:
  InflateSource(const std::string& context, std::FILE* file, int64_t offset, int64_t limit)
      : context_(context), file_(file), remaining_in_(limit), in_(256 * 1024) {
    if (fseeko(file_, static_cast<off_t>(offset), SEEK_SET) != 0)
      fail(context_, "cannot seek: " + errno_text());
    std::memset(&stream_, 0, sizeof stream_);
    if (inflateInit2(&stream_, 15 + 32) != Z_OK) fail(context_, "zlib inflateInit2 failed");
  }
  ~InflateSource() override { inflateEnd(&stream_); }
  InflateSource(const InflateSource&) = delete;
  InflateSource& operator=(const InflateSource&) = delete;

  size_t read(unsigned char* dst, size_t n) override {
    size_t produced = 0;
    while (produced < n && !ended_) {
      if (stream_.avail_in == 0 && !input_eof_) refill();
      const size_t want = std::min<size_t>(n - produced, UINT_MAX);
      stream_.next_out = dst + produced;
      stream_.avail_out = static_cast<uInt>(want);
      const int rc = inflate(&stream_, Z_NO_FLUSH);
      produced += want - stream_.avail_out;
      if (rc == Z_STREAM_END) {
        ended_ = true;
      } else if (rc == Z_BUF_ERROR) {
        // No progress possible: only legitimate when more input is on its way.
        if (input_eof_ && stream_.avail_in == 0) {
          note_ = " (compressed stream ends early)";
          ended_ = true;
        }
      } else if (rc != Z_OK) {
        fail(context_, std::string("corrupt compressed data: ") + (stream_.msg ? stream_.msg : zError(rc)));
      } else if (input_eof_ && stream_.avail_in == 0 && stream_.avail_out != 0) {
        note_ = " (compressed stream ends early)";
        ended_ = true;
      }
    }
    return produced;
  }
  std::string end_note() const override { return note_; }

 private:
  void refill() {
    size_t want = in_.size();
    if (remaining_in_ >= 0)
      want = static_cast<size_t>(std::min<int64_t>(remaining_in_, static_cast<int64_t>(want)));
    const size_t got = want ? std::fread(in_.data(), 1, want, file_) : 0;
    if (got < want && std::ferror(file_)) fail(context_, "read error: " + errno_text());
    if (remaining_in_ >= 0) remaining_in_ -= static_cast<int64_t>(got);
    if (got == 0) input_eof_ = true;
    stream_.next_in = in_.data();
    stream_.avail_in = static_cast<uInt>(got);
  }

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
  GzSource(const std::string& context, const fs::path& path) : context_(context) {
    file_ = gzopen(path.c_str(), "rb");
    if (!file_) fail(context_, "cannot open: " + errno_text());
    gzbuffer(file_, 256 * 1024);
  }
  ~GzSource() override { gzclose(file_); }
  GzSource(const GzSource&) = delete;
  GzSource& operator=(const GzSource&) = delete;

  size_t read(unsigned char* dst, size_t n) override {
    size_t got = 0;
    while (got < n) {
      const unsigned want = static_cast<unsigned>(std::min<size_t>(n - got, 1u << 30));
      const int r = gzread(file_, dst + got, want);
      if (r < 0) {
        int code = 0;
        const char* msg = gzerror(file_, &code);
        fail(context_, std::string("corrupt gzip data: ") + (msg ? msg : "unknown error"));
      }
      if (r == 0) break;
      got += static_cast<size_t>(r);
    }
    if (got < n) {
      int code = Z_OK;
      gzerror(file_, &code);
      if (code == Z_BUF_ERROR) note_ = " (gzip stream ends early)";
    }
    return got;
  }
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

template <typename T>
void convert_chunk(const unsigned char* in, size_t count, bool swap, const Scaling& scaling, float* out) {
  for (size_t n = 0; n < count; ++n) {
    unsigned char bytes[sizeof(T)];
    if (swap) {
      for (size_t b = 0; b < sizeof(T); ++b) bytes[b] = in[n * sizeof(T) + sizeof(T) - 1 - b];
    } else {
      std::memcpy(bytes, in + n * sizeof(T), sizeof(T));
    }
    T value;
    std::memcpy(&value, bytes, sizeof(T));
    if (scaling.active) {
      out[n] = static_cast<float>(scaling.slope * static_cast<double>(value) + scaling.intercept);
    } else {
      out[n] = static_cast<float>(value);
    }
  }
}

void convert(ScalarType type, const unsigned char* in, size_t count, bool swap, const Scaling& s,
             float* out) {
  switch (type) {
    case ScalarType::U8:
      return convert_chunk<uint8_t>(in, count, swap, s, out);
    case ScalarType::I8:
      return convert_chunk<int8_t>(in, count, swap, s, out);
    case ScalarType::I16:
      return convert_chunk<int16_t>(in, count, swap, s, out);
    case ScalarType::U16:
      return convert_chunk<uint16_t>(in, count, swap, s, out);
    case ScalarType::I32:
      return convert_chunk<int32_t>(in, count, swap, s, out);
    case ScalarType::U32:
      return convert_chunk<uint32_t>(in, count, swap, s, out);
    case ScalarType::I64:
      return convert_chunk<int64_t>(in, count, swap, s, out);
    case ScalarType::U64:
      return convert_chunk<uint64_t>(in, count, swap, s, out);
    case ScalarType::F32:
      return convert_chunk<float>(in, count, swap, s, out);
    case ScalarType::F64:
      return convert_chunk<double>(in, count, swap, s, out);
  }
}

[[noreturn]] void fail_truncated(const std::string& context, int64_t expected, int64_t got,
                                 const std::string& note = "") {
  fail(context, "truncated: expected " + std::to_string(expected) + " bytes of voxel data, got " +
                    std::to_string(std::max<int64_t>(got, 0)) + note);
}

// For uncompressed data the file size tells truncation and surplus before anything is allocated.
void check_raw_size(const std::string& context, int64_t expected, int64_t available) {
  if (available < expected) fail_truncated(context, expected, available);
  if (available > expected) {
    fail(context, "size mismatch: header describes " + std::to_string(expected) +
                      " bytes of voxel data, file holds " + std::to_string(available));
  }
}

void discard(ByteSource& source, int64_t bytes, const std::string& context, const std::string& what) {
  std::vector<unsigned char> sink(static_cast<size_t>(std::min<int64_t>(bytes, kChunkBytes)));
  int64_t left = bytes;
  while (left > 0) {
    const size_t want = static_cast<size_t>(std::min<int64_t>(left, static_cast<int64_t>(sink.size())));
    const size_t got = source.read(sink.data(), want);
    if (got < want) fail(context, "truncated: data ends inside the " + what + source.end_note());
    left -= static_cast<int64_t>(got);
  }
}

// Fills volume.data (already validated dims) from `source`. check_surplus: decompressed data
// longer than the header says is an error (a wrong type or size in the header).
void decode_voxels(ByteSource& source, const std::string& context, ScalarType type, bool swap,
                   const Scaling& scaling, bool check_surplus, Volume& volume) {
  const int64_t count = volume.voxel_count();
  const int64_t element = type_bytes(type);
  const int64_t expected = count * element;
  volume.data.resize(static_cast<size_t>(count));
  std::vector<unsigned char> chunk(kChunkBytes);
  int64_t done_bytes = 0;
  float* out = volume.data.data();
  while (done_bytes < expected) {
    const size_t want = static_cast<size_t>(std::min<int64_t>(expected - done_bytes, kChunkBytes));
    const size_t got = source.read(chunk.data(), want);
    if (got < want) {
      volume.data = {};  // release before throwing: the caller may keep going
      fail_truncated(context, expected, done_bytes + static_cast<int64_t>(got), source.end_note());
    }
    const size_t elements = want / static_cast<size_t>(element);
    convert(type, chunk.data(), elements, swap, scaling, out);
    out += elements;
    done_bytes += static_cast<int64_t>(want);
  }
  if (check_surplus) {
    // Reading on to the end also lets gzip verify its CRC. Surplus data is drained so a corrupt
    // stream is reported as corrupt (thrown by the source) rather than as a size mismatch.
    int64_t extra = 0;
    size_t got;
    while ((got = source.read(chunk.data(), chunk.size())) > 0) extra += static_cast<int64_t>(got);
    if (extra > 0 && !source.end_note().empty()) {
      // More data than expected and no proper end: garbage inflating to noise.
      volume.data = {};
      fail(context, "corrupt compressed data: " + std::to_string(expected + extra) +
                        " bytes decompressed for a header that describes " + std::to_string(expected) +
                        source.end_note());
    }
    if (extra > 0) {
      volume.data = {};
      fail(context, "size mismatch: header describes " + std::to_string(expected) +
                        " bytes of voxel data, the decompressed data holds " +
                        std::to_string(expected + extra));
    }
  }
}

void check_finite(const std::string& context, Volume& volume) {
  int64_t nan_count = 0, inf_count = 0, first = -1;
  const float* data = volume.data.data();
  const int64_t count = volume.voxel_count();
  for (int64_t n = 0; n < count; ++n) {
    const float v = data[n];
    if (std::isfinite(v)) continue;
    if (std::isnan(v))
      ++nan_count;
    else
      ++inf_count;
    if (first < 0) first = n;
  }
  if (first < 0) return;
  const int64_t i = first % volume.dims[0];
  const int64_t j = (first / volume.dims[0]) % volume.dims[1];
  const int64_t k = first / (volume.dims[0] * volume.dims[1]);
  std::string what;
  if (nan_count > 0) what = std::to_string(nan_count) + " NaN voxels";
  if (inf_count > 0) what += (what.empty() ? "" : " and ") + std::to_string(inf_count) + " infinite voxels";
  volume.data = {};
  fail(context,
       what + " (first at (" + std::to_string(i) + "," + std::to_string(j) + "," + std::to_string(k) + "))");
}

// Spacing and direction from a 3x3 matrix whose columns are the voxel steps (NIfTI, NRRD).
void split_steps(const Eigen::Matrix3d& steps, Eigen::Vector3d& spacing_mm, Eigen::Matrix3d& direction) {
  for (int a = 0; a < 3; ++a) {
    const double norm = steps.col(a).norm();
    spacing_mm[a] = norm;
    // Zero or non-finite steps stay as they are; validate_geometry reports the spacing. Not
    // dividing keeps FE_INVALID / FE_DIVBYZERO from firing under FpTrap.
    direction.col(a) =
        (std::isfinite(norm) && norm > 0) ? Eigen::Vector3d(steps.col(a) / norm) : steps.col(a);
  }
}

// ---------------------------------------------------------------------------------------------
// Header line reading (MetaImage, NRRD) with the byte offset just past each line.

class LineReader {
 public:
  LineReader(const std::string& context, std::FILE* file) : context_(context), file_(file) {}
  bool next(std::string& line) {
    line.clear();
    int c;
    bool any = false;
    while ((c = std::fgetc(file_)) != EOF) {
      any = true;
      ++offset_;
      if (c == '\n') break;
      line.push_back(static_cast<char>(c));
      if (line.size() > kMaxHeaderLine) fail(context_, "header line too long: not a text header");
    }
    if (std::ferror(file_)) fail(context_, "read error: " + errno_text());
    if (!line.empty() && line.back() == '\r') line.pop_back();
    if (any && ++lines_ > kMaxHeaderLines)
      fail(context_, "header has more than 4096 lines: not a text header");
    return any;
  }
  int64_t offset() const { return offset_; }
  int lines() const { return lines_; }

 private:
  std::string context_;
  std::FILE* file_;
  int64_t offset_ = 0;
  int lines_ = 0;
};

bool contains_binary(const std::string& line) {
  for (char c : line) {
    const auto u = static_cast<unsigned char>(c);
    if (u < 32 && c != '\t') return true;
  }
  return false;
}

// Multi-file forms: "LIST ..." or "pattern%03d.raw min max step ..." (a plain name may hold spaces).
bool is_file_list(const std::string& name) {
  const auto words = split_ws(name);
  if (lower(words[0]) == "list") return true;
  return name.find('%') != std::string::npos && words.size() > 1;
}

fs::path resolve_data_file(const fs::path& header, const std::string& name) {
  const fs::path p(name);
  return p.is_absolute() ? p : header.parent_path() / p;
}

// ---------------------------------------------------------------------------------------------
// NIfTI-1.

struct NiftiHeader {
  unsigned char bytes[kNiftiHeaderBytes];
  bool swap = false;

  template <typename T>
  T get(int offset) const {
    unsigned char b[sizeof(T)];
    for (size_t n = 0; n < sizeof(T); ++n) b[n] = bytes[offset + (swap ? sizeof(T) - 1 - n : n)];
    T v;
    std::memcpy(&v, b, sizeof(T));
    return v;
  }
  int16_t i16(int offset) const { return get<int16_t>(offset); }
  int32_t i32(int offset) const { return get<int32_t>(offset); }
  double f32(int offset) const { return static_cast<double>(get<float>(offset)); }
};

std::optional<ScalarType> nifti_type(int code) {
  switch (code) {
    case 2:
      return ScalarType::U8;
    case 4:
      return ScalarType::I16;
    case 8:
      return ScalarType::I32;
    case 16:
      return ScalarType::F32;
    case 64:
      return ScalarType::F64;
    case 256:
      return ScalarType::I8;
    case 512:
      return ScalarType::U16;
    case 768:
      return ScalarType::U32;
    case 1024:
      return ScalarType::I64;
    case 1280:
      return ScalarType::U64;
    default:
      return std::nullopt;
  }
}

std::string nifti_type_label(int code) {
  switch (code) {
    case 1:
      return " (binary)";
    case 32:
      return " (complex64)";
    case 128:
      return " (rgb24)";
    case 1536:
      return " (float128)";
    case 1792:
      return " (complex128)";
    case 2048:
      return " (complex256)";
    case 2304:
      return " (rgba32)";
    default:
      return "";
  }
}

bool file_starts_with_gzip_magic(const std::string& context, const fs::path& path) {
  FilePtr f = open_for_reading(context, path, "");
  unsigned char magic[2] = {0, 0};
  const size_t got = std::fread(magic, 1, 2, f.get());
  return got == 2 && magic[0] == 0x1f && magic[1] == 0x8b;
}

Volume read_nifti(const fs::path& path, const std::string& ctx) {
  const bool gzipped = file_starts_with_gzip_magic(ctx, path);
  GzSource gz(ctx, path);
  NiftiHeader h;
  std::memset(h.bytes, 0, sizeof h.bytes);
  const size_t got = gz.read(h.bytes, kNiftiHeaderBytes);
  if (got < 4) fail(ctx, "not a NIfTI-1 file: only " + std::to_string(got) + " bytes" + gz.end_note());

  const int32_t sizeof_hdr = h.i32(0);
  const auto swapped = static_cast<int32_t>(__builtin_bswap32(static_cast<uint32_t>(sizeof_hdr)));
  if (sizeof_hdr == 540 || swapped == 540)
    fail(ctx, "NIfTI-2 not supported (sizeof_hdr 540); convert to NIfTI-1");
  if (sizeof_hdr == kNiftiHeaderBytes) {
    h.swap = false;
  } else if (swapped == kNiftiHeaderBytes) {
    h.swap = true;
  } else {
    fail(ctx, "not a NIfTI-1 file (sizeof_hdr is " + std::to_string(sizeof_hdr) + ", expected 348)");
  }
  if (got < static_cast<size_t>(kNiftiHeaderBytes)) {
    fail(ctx, "truncated header: got " + std::to_string(got) + " of 348 bytes" + gz.end_note());
  }
  const std::string magic(reinterpret_cast<const char*>(h.bytes + 344), 4);
  if (magic == std::string("ni1\0", 4)) fail(ctx, "two-file NIfTI-1 (.hdr/.img pair) is not supported");
  if (magic != std::string("n+1\0", 4)) fail(ctx, "not a NIfTI-1 file (magic " + printable(magic) + ")");

  // dim[0] is the number of dimensions; trailing singleton dimensions (a 1-frame 4-D file) are fine.
  const int dim0 = h.i16(40);
  if (dim0 < 3 || dim0 > 7) fail(ctx, "expected a 3-D image, dim[0] is " + std::to_string(dim0));
  for (int d = 4; d <= dim0; ++d) {
    const int extent = h.i16(40 + 2 * d);
    if (extent != 1) {
      fail(ctx, "expected a 3-D image, dim[" + std::to_string(d) + "] is " + std::to_string(extent) +
                    " (only 3-D volumes are supported)");
    }
  }
  Volume v;
  v.dims = {h.i16(42), h.i16(44), h.i16(46)};

  const int datatype = h.i16(70);
  const auto type = nifti_type(datatype);
  if (!type) fail(ctx, "unsupported NIfTI datatype " + std::to_string(datatype) + nifti_type_label(datatype));

  const double vox_offset = h.f32(108);
  if (!std::isfinite(vox_offset) || vox_offset < kNiftiHeaderBytes || vox_offset != std::floor(vox_offset) ||
      vox_offset > 1e15) {
    fail(ctx, "invalid vox_offset " + std::to_string(vox_offset) + " (must be an integer >= 348)");
  }
  const auto data_offset = static_cast<int64_t>(vox_offset);

  // nifti1.h: scaling applies when scl_slope is non-zero; a 1/0 pair is the identity and
  // skipping it keeps float data bit for bit (1 * -0.0 + 0 would be +0.0).
  Scaling scaling;
  const double slope = h.f32(112);
  double intercept = h.f32(116);
  if (!std::isfinite(intercept)) intercept = 0;
  if (std::isfinite(slope) && slope != 0 && !(slope == 1 && intercept == 0)) {
    scaling = {true, slope, intercept};
  }

  // Orientation, ITK's order of preference: sform, then qform, then pixdim alone. The affine
  // maps (i, j, k, 1) to RAS millimetres.
  const int qform_code = h.i16(252);
  const int sform_code = h.i16(254);
  double pixdim[8];
  for (int n = 0; n < 8; ++n) pixdim[n] = h.f32(76 + 4 * n);
  Eigen::Matrix<double, 3, 4> affine = Eigen::Matrix<double, 3, 4>::Zero();
  if (sform_code > 0) {
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 4; ++c) affine(r, c) = h.f32(280 + 16 * r + 4 * c);
  } else if (qform_code > 0) {
    // nifti1.h method 2: unit quaternion (a, b, c, d) with a = sqrt(1 - b^2 - c^2 - d^2), the
    // k axis flipped when qfac (pixdim[0]) is negative. Column scales use pixdim as stored, so a
    // zero or NaN pixdim is reported as bad spacing instead of being replaced by 1.
    double b = h.f32(256), c = h.f32(260), d = h.f32(264);
    double a = 1.0 - (b * b + c * c + d * d);
    if (a < 1e-7) {  // b, c, d already (nearly) unit: a 180-degree rotation
      const double norm = std::sqrt(b * b + c * c + d * d);
      if (norm > 0) {
        b /= norm;
        c /= norm;
        d /= norm;
      }
      a = 0;
    } else {
      a = std::sqrt(a);
    }
    Eigen::Matrix3d R;
    R << a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c),  //
        2 * (b * c + a * d), a * a + c * c - b * b - d * d, 2 * (c * d - a * b),   //
        2 * (b * d - a * c), 2 * (c * d + a * b), a * a + d * d - c * c - b * b;
    const double qfac = pixdim[0] < 0 ? -1.0 : 1.0;
    const Eigen::Vector3d scale(pixdim[1], pixdim[2], qfac * pixdim[3]);
    affine.leftCols<3>() = R * scale.asDiagonal();
    affine.col(3) = Eigen::Vector3d(h.f32(268), h.f32(272), h.f32(276));
  } else {
    // nifti1.h method 1 (no orientation): scanner-less grid; ITK still applies the RAS->LPS flip.
    affine(0, 0) = pixdim[1];
    affine(1, 1) = pixdim[2];
    affine(2, 2) = pixdim[3];
  }
  // RAS -> LPS: x and y change sign.
  affine.row(0) *= -1.0;
  affine.row(1) *= -1.0;
  split_steps(affine.leftCols<3>(), v.spacing_mm, v.direction);
  v.origin_mm = affine.col(3);
  validate_geometry(ctx, v.dims, v.spacing_mm, v.direction, v.origin_mm, sizeof(float));

  const int64_t expected = v.voxel_count() * type_bytes(*type);
  const bool swap = h.swap;
  if (!gzipped) {
    FilePtr f = open_for_reading(ctx, path, "");
    const int64_t size = file_size(ctx, f.get());
    check_raw_size(ctx, expected, size - data_offset);
    FileSource source(ctx, f.get(), data_offset);
    decode_voxels(source, ctx, *type, swap, scaling, false, v);
  } else {
    // The extension area between the header and vox_offset is skipped unread.
    std::vector<unsigned char> skip(
        static_cast<size_t>(std::min<int64_t>(data_offset - kNiftiHeaderBytes, 1 << 20)));
    int64_t left = data_offset - kNiftiHeaderBytes;
    while (left > 0) {
      const size_t want = static_cast<size_t>(std::min<int64_t>(left, static_cast<int64_t>(skip.size())));
      if (gz.read(skip.data(), want) < want) fail_truncated(ctx, expected, 0, gz.end_note());
      left -= static_cast<int64_t>(want);
    }
    decode_voxels(gz, ctx, *type, swap, scaling, true, v);
  }
  check_finite(ctx, v);
  v.format = "nifti";
  v.stored_type = type_name(*type);
  v.source = path.string();
  return v;
}

// ---------------------------------------------------------------------------------------------
// MetaImage.

std::optional<ScalarType> metaimage_type(const std::string& name) {
  static const std::map<std::string, ScalarType> types = {
      {"MET_UCHAR", ScalarType::U8},      {"MET_CHAR", ScalarType::I8},        {"MET_SHORT", ScalarType::I16},
      {"MET_USHORT", ScalarType::U16},    {"MET_INT", ScalarType::I32},        {"MET_UINT", ScalarType::U32},
      {"MET_LONG_LONG", ScalarType::I64}, {"MET_ULONG_LONG", ScalarType::U64}, {"MET_FLOAT", ScalarType::F32},
      {"MET_DOUBLE", ScalarType::F64}};
  const auto it = types.find(name);
  if (it == types.end()) return std::nullopt;
  return it->second;
}

std::vector<double> parse_doubles(const std::string& ctx, const std::string& key, const std::string& value,
                                  size_t count) {
  const auto words = split_ws(value);
  std::vector<double> out;
  for (const auto& w : words) {
    const auto d = parse_double(w);
    if (!d) break;
    out.push_back(*d);
  }
  if (out.size() != words.size() || out.size() != count) {
    fail(ctx, key + " must be " + std::to_string(count) + " numbers, got " + printable(value));
  }
  return out;
}

std::vector<int64_t> parse_ints(const std::string& ctx, const std::string& key, const std::string& value,
                                size_t count) {
  const auto words = split_ws(value);
  std::vector<int64_t> out;
  for (const auto& w : words) {
    const auto d = parse_int64(w);
    if (!d) break;
    out.push_back(*d);
  }
  if (out.size() != words.size() || out.size() != count) {
    fail(ctx, key + " must be " + std::to_string(count) + " integers, got " + printable(value));
  }
  return out;
}

bool parse_bool(const std::string& ctx, const std::string& key, const std::string& value) {
  const std::string v = lower(value);
  if (v == "true" || v == "1") return true;
  if (v == "false" || v == "0") return false;
  fail(ctx, key + " must be True or False, got " + printable(value));
}

Volume read_metaimage(const fs::path& path, const std::string& ctx) {
  FilePtr header_file = open_for_reading(ctx, path, "");
  LineReader lines(ctx, header_file.get());
  // Keys compared case-insensitively; the original spelling is kept for messages.
  std::map<std::string, std::pair<std::string, std::string>> fields;
  std::string line;
  bool found_data_file = false;
  while (lines.next(line)) {
    if (contains_binary(line))
      fail(ctx, "not a MetaImage header (binary bytes on line " + std::to_string(lines.lines()) + ")");
    if (trim(line).empty()) continue;
    const size_t eq = line.find('=');
    if (eq == std::string::npos) {
      fail(ctx, "not a MetaImage header (line " + std::to_string(lines.lines()) + " is not 'Key = Value')");
    }
    const std::string key = trim(std::string_view(line).substr(0, eq));
    const std::string value = trim(std::string_view(line).substr(eq + 1));
    fields[lower(key)] = {key, value};
    if (lower(key) == "elementdatafile") {
      found_data_file = true;
      break;  // the data (LOCAL) starts right after this line
    }
  }
  if (!found_data_file) fail(ctx, "not a MetaImage header (no ElementDataFile line)");
  const int64_t header_end = lines.offset();

  auto find = [&](std::initializer_list<const char*> keys) -> const std::pair<std::string, std::string>* {
    for (const char* k : keys) {
      const auto it = fields.find(lower(k));
      if (it != fields.end()) return &it->second;
    }
    return nullptr;
  };
  auto require = [&](const char* key) -> const std::string& {
    const auto* f = find({key});
    if (!f) fail(ctx, std::string("MetaImage header lacks ") + key);
    return f->second;
  };

  if (const auto* f = find({"ObjectType"}); f && lower(f->second) != "image") {
    fail(ctx, "ObjectType is " + printable(f->second) + ", expected Image");
  }
  const auto ndims = parse_ints(ctx, "NDims", require("NDims"), 1)[0];
  if (ndims != 3) fail(ctx, "NDims is " + std::to_string(ndims) + ": only 3-D images are supported");
  if (const auto* f = find({"ElementNumberOfChannels"})) {
    const auto channels = parse_ints(ctx, f->first, f->second, 1)[0];
    if (channels != 1) {
      fail(ctx, "ElementNumberOfChannels is " + std::to_string(channels) +
                    ": only single-channel images are supported");
    }
  }
  if (const auto* f = find({"BinaryData"}); f && !parse_bool(ctx, f->first, f->second)) {
    fail(ctx, "ASCII MetaImage data (BinaryData = False) is not supported");
  }
  const std::string& type_text = require("ElementType");
  const auto type = metaimage_type(type_text);
  if (!type) fail(ctx, "unsupported ElementType " + printable(type_text));

  Volume v;
  const auto dims = parse_ints(ctx, "DimSize", require("DimSize"), 3);
  v.dims = {dims[0], dims[1], dims[2]};
  if (const auto* f = find({"ElementSpacing", "ElementSize"})) {
    const auto s = parse_doubles(ctx, f->first, f->second, 3);
    v.spacing_mm = Eigen::Vector3d(s[0], s[1], s[2]);
  }
  if (const auto* f = find({"Offset", "Origin", "Position"})) {
    const auto o = parse_doubles(ctx, f->first, f->second, 3);
    v.origin_mm = Eigen::Vector3d(o[0], o[1], o[2]);
  }
  if (const auto* f = find({"TransformMatrix", "Rotation", "Orientation"})) {
    // Convention (ITK MetaImageIO): the 9 numbers are the axis directions one after another,
    // i.e. numbers 3a..3a+2 are the CT direction of voxel axis a (column a of `direction`).
    const auto m = parse_doubles(ctx, f->first, f->second, 9);
    for (int a = 0; a < 3; ++a)
      for (int r = 0; r < 3; ++r) v.direction(r, a) = m[static_cast<size_t>(3 * a + r)];
  }
  bool msb = false;
  if (const auto* f = find({"BinaryDataByteOrderMSB", "ElementByteOrderMSB"}))
    msb = parse_bool(ctx, f->first, f->second);
  bool compressed = false;
  if (const auto* f = find({"CompressedData"})) compressed = parse_bool(ctx, f->first, f->second);
  int64_t compressed_size = -1;
  if (const auto* f = find({"CompressedDataSize"})) {
    compressed_size = parse_ints(ctx, f->first, f->second, 1)[0];
    if (compressed_size <= 0) compressed_size = -1;  // 0 is what writers put when they did not know
  }
  int64_t header_size = 0;
  if (const auto* f = find({"HeaderSize"})) {
    header_size = parse_ints(ctx, f->first, f->second, 1)[0];
    if (header_size < -1) fail(ctx, "HeaderSize " + std::to_string(header_size) + " is invalid");
  }
  validate_geometry(ctx, v.dims, v.spacing_mm, v.direction, v.origin_mm, sizeof(float));

  const std::string& data_name = fields["elementdatafile"].second;
  const bool local = lower(data_name) == "local";
  if (data_name.empty()) fail(ctx, "ElementDataFile is empty");
  if (!local && is_file_list(data_name)) {
    fail(ctx, "multi-file MetaImage data (ElementDataFile = " + printable(data_name) + ") is not supported");
  }
  FilePtr data_owner;
  std::FILE* data_file = header_file.get();
  std::string data_ctx = ctx;
  if (!local) {
    const fs::path data_path = resolve_data_file(path, data_name);
    data_owner = open_for_reading(ctx, data_path, "data file");
    data_file = data_owner.get();
  }
  const int64_t size = file_size(ctx, data_file);
  const int64_t expected = v.voxel_count() * type_bytes(*type);
  // HeaderSize counts bytes to skip in an external data file; -1 means the data is the file's
  // last bytes. A LOCAL file's data starts after the ElementDataFile line.
  int64_t offset = local ? header_end : 0;
  if (header_size == -1) {
    if (compressed) fail(ctx, "HeaderSize -1 cannot be combined with CompressedData");
    offset = std::max<int64_t>(size - expected, offset);
  } else if (!local) {
    offset = header_size;
  }
  const bool swap = msb != kHostIsBigEndian;
  if (!compressed) {
    check_raw_size(ctx, expected, size - offset);
    FileSource source(ctx, data_file, offset);
    decode_voxels(source, ctx, *type, swap, Scaling{}, false, v);
  } else {
    if (compressed_size > 0 && offset + compressed_size > size) {
      fail(ctx, "truncated: CompressedDataSize is " + std::to_string(compressed_size) +
                    " bytes, file holds " + std::to_string(std::max<int64_t>(size - offset, 0)));
    }
    InflateSource source(ctx, data_file, offset, compressed_size);
    decode_voxels(source, ctx, *type, swap, Scaling{}, true, v);
  }
  check_finite(ctx, v);
  v.format = "metaimage";
  v.stored_type = type_name(*type);
  v.source = path.string();
  return v;
}

// ---------------------------------------------------------------------------------------------
// NRRD.

std::optional<ScalarType> nrrd_type(const std::string& spelling) {
  // Normalise whitespace so "unsigned  char" and "unsigned char" agree.
  std::string key;
  for (const auto& w : split_ws(lower(spelling))) key += (key.empty() ? "" : " ") + w;
  static const std::map<std::string, ScalarType> types = {
      {"uchar", ScalarType::U8},
      {"unsigned char", ScalarType::U8},
      {"uint8", ScalarType::U8},
      {"uint8_t", ScalarType::U8},
      {"signed char", ScalarType::I8},
      {"int8", ScalarType::I8},
      {"int8_t", ScalarType::I8},
      {"short", ScalarType::I16},
      {"short int", ScalarType::I16},
      {"signed short", ScalarType::I16},
      {"signed short int", ScalarType::I16},
      {"int16", ScalarType::I16},
      {"int16_t", ScalarType::I16},
      {"ushort", ScalarType::U16},
      {"unsigned short", ScalarType::U16},
      {"unsigned short int", ScalarType::U16},
      {"uint16", ScalarType::U16},
      {"uint16_t", ScalarType::U16},
      {"int", ScalarType::I32},
      {"signed int", ScalarType::I32},
      {"int32", ScalarType::I32},
      {"int32_t", ScalarType::I32},
      {"uint", ScalarType::U32},
      {"unsigned int", ScalarType::U32},
      {"uint32", ScalarType::U32},
      {"uint32_t", ScalarType::U32},
      {"longlong", ScalarType::I64},
      {"long long", ScalarType::I64},
      {"long long int", ScalarType::I64},
      {"signed long long", ScalarType::I64},
      {"signed long long int", ScalarType::I64},
      {"int64", ScalarType::I64},
      {"int64_t", ScalarType::I64},
      {"ulonglong", ScalarType::U64},
      {"unsigned long long", ScalarType::U64},
      {"unsigned long long int", ScalarType::U64},
      {"uint64", ScalarType::U64},
      {"uint64_t", ScalarType::U64},
      {"float", ScalarType::F32},
      {"double", ScalarType::F64},
  };
  const auto it = types.find(key);
  if (it == types.end()) return std::nullopt;
  return it->second;
}

// "(x,y,z)" -> vector; nullopt when malformed.
std::optional<Eigen::Vector3d> parse_nrrd_vector(std::string_view text) {
  std::string s;
  for (char c : text)
    if (!std::isspace(static_cast<unsigned char>(c))) s.push_back(c);
  if (s.size() < 2 || s.front() != '(' || s.back() != ')') return std::nullopt;
  s = s.substr(1, s.size() - 2);
  Eigen::Vector3d v;
  size_t start = 0;
  for (int n = 0; n < 3; ++n) {
    const size_t comma = s.find(',', start);
    const size_t end = (n < 2) ? comma : s.size();
    if (end == std::string::npos || (n == 2 && comma != std::string::npos)) return std::nullopt;
    const auto d = parse_double(std::string_view(s).substr(start, end - start));
    if (!d) return std::nullopt;
    v[n] = *d;
    start = end + 1;
  }
  return v;
}

Volume read_nrrd(const fs::path& path, const std::string& ctx, bool detached_header) {
  FilePtr header_file = open_for_reading(ctx, path, "");
  LineReader lines(ctx, header_file.get());
  std::string line;
  if (!lines.next(line) || line.size() != 8 || line.compare(0, 7, "NRRD000") != 0 || line[7] < '1' ||
      line[7] > '9') {
    fail(ctx, "not a NRRD file (missing NRRD000X magic)");
  }
  std::map<std::string, std::string> fields;
  while (lines.next(line)) {
    if (line.empty()) break;  // the blank line ends the header; attached data follows
    if (contains_binary(line))
      fail(ctx, "malformed NRRD header (binary bytes on line " + std::to_string(lines.lines()) + ")");
    if (line[0] == '#') continue;
    const size_t colon = line.find(':');
    if (colon != std::string::npos && colon + 1 < line.size() && line[colon + 1] == '=')
      continue;  // key:=value
    if (colon == std::string::npos || colon + 1 >= line.size() || line[colon + 1] != ' ') {
      fail(ctx, "malformed NRRD header line " + std::to_string(lines.lines()) + ": " + printable(line));
    }
    fields[lower(trim(std::string_view(line).substr(0, colon)))] =
        trim(std::string_view(line).substr(colon + 2));
  }
  const int64_t header_end = lines.offset();
  auto get = [&](const char* key) -> const std::string* {
    const auto it = fields.find(key);
    return it == fields.end() ? nullptr : &it->second;
  };

  const std::string* type_text = get("type");
  if (!type_text) fail(ctx, "NRRD header lacks 'type'");
  const auto type = nrrd_type(*type_text);
  if (!type) fail(ctx, "unsupported NRRD type " + printable(*type_text));
  const std::string* dimension_text = get("dimension");
  if (!dimension_text) fail(ctx, "NRRD header lacks 'dimension'");
  const auto dimension = parse_ints(ctx, "dimension", *dimension_text, 1)[0];
  if (dimension != 3)
    fail(ctx, "dimension is " + std::to_string(dimension) + ": only 3-D images are supported");
  const std::string* sizes_text = get("sizes");
  if (!sizes_text) fail(ctx, "NRRD header lacks 'sizes'");
  Volume v;
  const auto sizes = parse_ints(ctx, "sizes", *sizes_text, 3);
  v.dims = {sizes[0], sizes[1], sizes[2]};

  // Axis flips that take the named space to LPS.
  Eigen::Vector3d to_lps(1, 1, 1);
  if (const std::string* space = get("space")) {
    const std::string s = lower(*space);
    if (s == "left-posterior-superior" || s == "lps") {
    } else if (s == "right-anterior-superior" || s == "ras") {
      to_lps = Eigen::Vector3d(-1, -1, 1);
    } else if (s == "left-anterior-superior" || s == "las") {
      to_lps = Eigen::Vector3d(1, -1, 1);
    } else {
      fail(ctx, "unsupported NRRD space " + printable(*space) +
                    " (supported: left-posterior-superior, right-anterior-superior, left-anterior-superior)");
    }
  } else if (const std::string* space_dim = get("space dimension")) {
    // An unnamed 3-D space has no anatomical meaning; it is taken as LPS like ITK does.
    if (parse_ints(ctx, "space dimension", *space_dim, 1)[0] != 3) fail(ctx, "space dimension must be 3");
  }
  if (const std::string* dirs = get("space directions")) {
    Eigen::Matrix3d steps;
    int axis = 0;
    size_t pos = 0;
    const std::string& s = *dirs;
    while (pos < s.size()) {
      while (pos < s.size() && std::isspace(static_cast<unsigned char>(s[pos]))) ++pos;
      if (pos >= s.size()) break;
      if (axis >= 3) fail(ctx, "space directions must be 3 vectors, got " + printable(s));
      if (s[pos] != '(') {
        fail(ctx, "space directions: axis " + std::to_string(axis) + " is " +
                      printable(split_ws(s.substr(pos))[0]) + "; all 3 axes must be spatial vectors (x,y,z)");
      }
      const size_t close = s.find(')', pos);
      if (close == std::string::npos) fail(ctx, "space directions malformed: " + printable(s));
      const auto vec = parse_nrrd_vector(std::string_view(s).substr(pos, close - pos + 1));
      if (!vec) fail(ctx, "space directions malformed: " + printable(s));
      steps.col(axis++) = *vec;
      pos = close + 1;
    }
    if (axis != 3) fail(ctx, "space directions must be 3 vectors, got " + printable(s));
    split_steps(to_lps.asDiagonal() * steps, v.spacing_mm, v.direction);
  } else if (const std::string* spacings = get("spacings")) {
    const auto s = parse_doubles(ctx, "spacings", *spacings, 3);
    v.spacing_mm = Eigen::Vector3d(s[0], s[1], s[2]);
  }
  if (const std::string* origin = get("space origin")) {
    const auto o = parse_nrrd_vector(*origin);
    if (!o) fail(ctx, "space origin malformed: " + printable(*origin));
    v.origin_mm = to_lps.cwiseProduct(*o);
  }

  const std::string encoding = get("encoding") ? lower(*get("encoding")) : "";
  bool gzip = false;
  if (encoding == "raw") {
  } else if (encoding == "gzip" || encoding == "gz") {
    gzip = true;
  } else if (encoding.empty()) {
    fail(ctx, "NRRD header lacks 'encoding'");
  } else {
    fail(ctx, "unsupported NRRD encoding " + printable(encoding) + " (supported: raw, gzip)");
  }
  bool big_endian = false;
  if (const std::string* endian = get("endian")) {
    const std::string e = lower(*endian);
    if (e == "big") {
      big_endian = true;
    } else if (e != "little") {
      fail(ctx, "endian must be little or big, got " + printable(*endian));
    }
  } else if (type_bytes(*type) > 1) {
    fail(ctx, "NRRD header lacks 'endian' (required for multi-byte types)");
  }
  int64_t line_skip = 0, byte_skip = 0;
  if (const std::string* t = get("line skip")) line_skip = parse_ints(ctx, "line skip", *t, 1)[0];
  if (const std::string* t = get("byte skip")) byte_skip = parse_ints(ctx, "byte skip", *t, 1)[0];
  if (line_skip < 0) fail(ctx, "line skip must not be negative");
  if (byte_skip < -1) fail(ctx, "byte skip must be -1 or more");
  if (gzip && byte_skip == -1) fail(ctx, "byte skip -1 is not allowed with gzip encoding");
  validate_geometry(ctx, v.dims, v.spacing_mm, v.direction, v.origin_mm, sizeof(float));

  const std::string* data_name = get("data file");
  if (!data_name) data_name = get("datafile");
  FilePtr data_owner;
  std::FILE* data_file = header_file.get();
  int64_t offset = header_end;
  if (data_name) {
    if (data_name->empty()) fail(ctx, "'data file' is empty");
    if (is_file_list(*data_name)) {
      fail(ctx, "multi-file NRRD data (data file: " + printable(*data_name) + ") is not supported");
    }
    data_owner = open_for_reading(ctx, resolve_data_file(path, *data_name), "data file");
    data_file = data_owner.get();
    offset = 0;
  } else if (detached_header) {
    fail(ctx, "detached NRRD header (.nhdr) lacks 'data file'");
  }
  const int64_t size = file_size(ctx, data_file);
  if (line_skip > 0) {
    if (fseeko(data_file, static_cast<off_t>(offset), SEEK_SET) != 0)
      fail(ctx, "cannot seek: " + errno_text());
    for (int64_t n = 0; n < line_skip; ++n) {
      int c;
      while ((c = std::fgetc(data_file)) != EOF && c != '\n') ++offset;
      if (c == EOF)
        fail(ctx, "truncated: data file ends inside the " + std::to_string(line_skip) + " skipped lines");
      ++offset;
    }
  }
  const int64_t expected = v.voxel_count() * type_bytes(*type);
  const bool swap = big_endian != kHostIsBigEndian;
  if (!gzip) {
    offset = byte_skip == -1 ? std::max<int64_t>(size - expected, offset) : offset + byte_skip;
    check_raw_size(ctx, expected, size - offset);
    FileSource source(ctx, data_file, offset);
    decode_voxels(source, ctx, *type, swap, Scaling{}, false, v);
  } else {
    InflateSource source(ctx, data_file, offset, -1);
    if (byte_skip > 0) discard(source, byte_skip, ctx, "skipped bytes");
    decode_voxels(source, ctx, *type, swap, Scaling{}, true, v);
  }
  check_finite(ctx, v);
  v.format = "nrrd";
  v.stored_type = type_name(*type);
  v.source = path.string();
  return v;
}

// ---------------------------------------------------------------------------------------------
// Writers.

bool ends_with(const std::string& s, const std::string& suffix) {
  return s.size() >= suffix.size() && s.compare(s.size() - suffix.size(), suffix.size(), suffix) == 0;
}

// A hidden name in the target's folder (same file system, so rename() is atomic), unique per
// process and call.
fs::path temporary_beside(const fs::path& target) {
  static std::atomic<unsigned> counter{0};
  return target.parent_path() / ("." + target.filename().string() + ".tmp" + std::to_string(getpid()) + "." +
                                 std::to_string(counter++));
}

// Every volume file goes through the one checked writer (src/atomic_file.h): whole or absent.
struct AtomicOutput : AtomicFile {
  explicit AtomicOutput(const fs::path& target) : AtomicFile(target, "volume file") {}
  int64_t bytes() const { return static_cast<int64_t>(bytes_written()); }
};

using ByteSink = std::function<void(const unsigned char*, size_t)>;

// zlib (windowBits 15, as MetaIO writes) or gzip (31) compression into a sink.
class Deflater {
 public:
  Deflater(const std::string& context, int window_bits, ByteSink sink)
      : context_(context), sink_(std::move(sink)), out_(256 * 1024) {
    std::memset(&stream_, 0, sizeof stream_);
    if (deflateInit2(&stream_, 6, Z_DEFLATED, window_bits, 8, Z_DEFAULT_STRATEGY) != Z_OK) {
      fail(context_, "zlib deflateInit2 failed");
    }
  }
  ~Deflater() { deflateEnd(&stream_); }
  Deflater(const Deflater&) = delete;
  Deflater& operator=(const Deflater&) = delete;

  void write(const unsigned char* data, size_t n) {
    while (n > 0) {
      const size_t piece = std::min<size_t>(n, 1u << 30);
      stream_.next_in = const_cast<unsigned char*>(data);
      stream_.avail_in = static_cast<uInt>(piece);
      pump(Z_NO_FLUSH);
      data += piece;
      n -= piece;
    }
  }
  void finish() {
    stream_.next_in = nullptr;
    stream_.avail_in = 0;
    pump(Z_FINISH);
  }

 private:
  void pump(int flush) {
    int rc;
    do {
      stream_.next_out = out_.data();
      stream_.avail_out = static_cast<uInt>(out_.size());
      rc = deflate(&stream_, flush);
      if (rc == Z_STREAM_ERROR) fail(context_, "zlib deflate failed");
      sink_(out_.data(), out_.size() - stream_.avail_out);
    } while (stream_.avail_out == 0 || (flush == Z_FINISH && rc != Z_STREAM_END));
  }

  std::string context_;
  ByteSink sink_;
  std::vector<unsigned char> out_;
  z_stream stream_;
};

// Feeds the voxels as little-endian float32 to `sink`, 1 MiB at a time.
void emit_voxels_le(const Volume& volume, const ByteSink& sink) {
  const size_t per_chunk = kChunkBytes / sizeof(float);
  std::vector<unsigned char> chunk(kChunkBytes);
  for (size_t start = 0; start < volume.data.size(); start += per_chunk) {
    const size_t n = std::min(per_chunk, volume.data.size() - start);
    std::memcpy(chunk.data(), volume.data.data() + start, n * sizeof(float));
    if constexpr (kHostIsBigEndian) {
      for (size_t e = 0; e < n; ++e) std::reverse(chunk.begin() + 4 * e, chunk.begin() + 4 * e + 4);
    }
    sink(chunk.data(), n * sizeof(float));
  }
}

void check_writable(const fs::path& path, const Volume& volume) {
  const std::string ctx = path.string();
  validate_geometry(ctx, volume.dims, volume.spacing_mm, volume.direction, volume.origin_mm, sizeof(float));
  if (static_cast<int64_t>(volume.data.size()) != volume.voxel_count()) {
    fail(ctx, "volume holds " + std::to_string(volume.data.size()) + " values for " +
                  std::to_string(volume.voxel_count()) + " voxels");
  }
}

std::string join3(const Eigen::Vector3d& v, const char* separator) {
  return format_double(v.x()) + separator + format_double(v.y()) + separator + format_double(v.z());
}

// Writes the voxel payload (raw or compressed) into `out`.
void write_payload(AtomicOutput& out, const Volume& volume, int window_bits, const std::string& ctx) {
  if (window_bits == 0) {
    emit_voxels_le(volume, [&](const unsigned char* d, size_t n) { out.write(d, n); });
    return;
  }
  Deflater deflater(ctx, window_bits, [&](const unsigned char* d, size_t n) { out.write(d, n); });
  emit_voxels_le(volume, [&](const unsigned char* d, size_t n) { deflater.write(d, n); });
  deflater.finish();
}

}  // namespace

// ---------------------------------------------------------------------------------------------

Volume read_volume(const fs::path& path) {
  const std::string ctx = path.string();
  const std::string name = lower(path.filename().string());
  enum class Kind { Nifti, Meta, Nrrd, Nhdr } kind;
  if (ends_with(name, ".nii") || ends_with(name, ".nii.gz")) {
    kind = Kind::Nifti;
  } else if (ends_with(name, ".mha") || ends_with(name, ".mhd")) {
    kind = Kind::Meta;
  } else if (ends_with(name, ".nrrd")) {
    kind = Kind::Nrrd;
  } else if (ends_with(name, ".nhdr")) {
    kind = Kind::Nhdr;
  } else {
    fail(ctx, "unsupported file extension " + printable(path.extension().string()) +
                  " (supported: .nii, .nii.gz, .mha, .mhd, .nrrd, .nhdr)");
  }
  std::error_code ec;
  const auto status = fs::status(path, ec);
  if (!fs::exists(status)) fail(ctx, "cannot open: file not found");
  if (fs::is_directory(status)) fail(ctx, "cannot open: is a directory, not an image file");
  switch (kind) {
    case Kind::Nifti:
      return read_nifti(path, ctx);
    case Kind::Meta:
      return read_metaimage(path, ctx);
    case Kind::Nrrd:
      return read_nrrd(path, ctx, false);
    case Kind::Nhdr:
      return read_nrrd(path, ctx, true);
  }
  fail(ctx, "unreachable");
}

void write_metaimage(const fs::path& path, const Volume& volume, bool compressed) {
  const std::string ctx = path.string();
  const std::string name = lower(path.filename().string());
  const bool local = ends_with(name, ".mha");
  if (!local && !ends_with(name, ".mhd")) fail(ctx, "MetaImage files must end in .mha or .mhd");
  check_writable(path, volume);

  auto header = [&](int64_t compressed_bytes, const std::string& data_file) {
    std::string h;
    h += "ObjectType = Image\nNDims = 3\nBinaryData = True\nBinaryDataByteOrderMSB = False\n";
    h += std::string("CompressedData = ") + (compressed ? "True" : "False") + "\n";
    if (compressed) h += "CompressedDataSize = " + std::to_string(compressed_bytes) + "\n";
    // Axis directions one after another (ITK's convention, see read_metaimage).
    h += "TransformMatrix =";
    for (int a = 0; a < 3; ++a)
      for (int r = 0; r < 3; ++r) {
        h += ' ';
        h += format_double(volume.direction(r, a));
      }
    h += "\nOffset = " + join3(volume.origin_mm, " ") + "\n";
    h += "CenterOfRotation = 0 0 0\n";
    h += "ElementSpacing = " + join3(volume.spacing_mm, " ") + "\n";
    h += "DimSize = " + std::to_string(volume.dims[0]) + " " + std::to_string(volume.dims[1]) + " " +
         std::to_string(volume.dims[2]) + "\n";
    h += "ElementType = MET_FLOAT\nElementDataFile = " + data_file + "\n";
    return h;
  };
  const int window_bits = compressed ? 15 : 0;

  if (!local) {
    const fs::path data_path = path.parent_path() / (path.stem().string() + (compressed ? ".zraw" : ".raw"));
    AtomicOutput data(data_path);
    write_payload(data, volume, window_bits, data_path.string());
    data.close();
    AtomicOutput head(path);
    head.write(header(data.bytes(), data_path.filename().string()));
    head.close();
    data.rename();
    head.rename();
    return;
  }
  AtomicOutput out(path);
  if (!compressed) {
    out.write(header(0, "LOCAL"));
    write_payload(out, volume, 0, ctx);
    out.rename();
    return;
  }
  // CompressedDataSize precedes the data, so the stream is staged in a temporary file (not in
  // memory: the volume is held once) and copied in after the header. It sits beside the target,
  // where the space is needed anyway, and is unlinked at once so nothing can be left behind.
  const fs::path staging_path = temporary_beside(path);
  FilePtr staging(std::fopen(staging_path.c_str(), "w+b"));
  if (!staging) fail(ctx, "cannot create: " + errno_text());
  std::error_code unlink_error;
  fs::remove(staging_path, unlink_error);
  int64_t staged = 0;
  {
    Deflater deflater(ctx, 15, [&](const unsigned char* d, size_t n) {
      if (n && std::fwrite(d, 1, n, staging.get()) != n)
        fail(ctx, "write failed (temporary file): " + errno_text());
      staged += static_cast<int64_t>(n);
    });
    emit_voxels_le(volume, [&](const unsigned char* d, size_t n) { deflater.write(d, n); });
    deflater.finish();
  }
  out.write(header(staged, "LOCAL"));
  std::rewind(staging.get());
  std::vector<unsigned char> buffer(kChunkBytes);
  size_t n;
  while ((n = std::fread(buffer.data(), 1, buffer.size(), staging.get())) > 0) out.write(buffer.data(), n);
  if (std::ferror(staging.get())) fail(ctx, "read failed (temporary file): " + errno_text());
  if (out.bytes() != static_cast<int64_t>(header(staged, "LOCAL").size()) + staged) {
    fail(ctx, "write failed: temporary file came back short");
  }
  out.rename();
}

void write_nifti(const fs::path& path, const Volume& volume) {
  const std::string ctx = path.string();
  const std::string name = lower(path.filename().string());
  const bool gz = ends_with(name, ".nii.gz");
  if (!gz && !ends_with(name, ".nii")) fail(ctx, "NIfTI files must end in .nii or .nii.gz");
  check_writable(path, volume);
  for (int a = 0; a < 3; ++a) {
    if (volume.dims[a] > 32767) {
      fail(ctx, "dimension " + std::to_string(volume.dims[a]) + " exceeds the NIfTI-1 limit of 32767");
    }
  }

  unsigned char h[352] = {};  // header + 4-byte extension flag (no extensions)
  auto put = [&](int offset, auto value) { std::memcpy(h + offset, &value, sizeof value); };
  static_assert(!kHostIsBigEndian, "write_nifti writes host byte order and assumes little-endian");
  put(0, int32_t{348});
  put(40, int16_t{3});
  for (int a = 0; a < 3; ++a) put(42 + 2 * a, static_cast<int16_t>(volume.dims[a]));
  for (int d = 4; d < 8; ++d) put(40 + 2 * d, int16_t{1});
  put(70, int16_t{16});  // float32
  put(72, int16_t{32});

  // LPS -> RAS: negate the first two rows of the voxel-to-world affine.
  const Eigen::Vector3d flip(-1, -1, 1);
  const Eigen::Matrix3d steps_ras = flip.asDiagonal() * volume.direction * volume.spacing_mm.asDiagonal();
  const Eigen::Vector3d origin_ras = flip.cwiseProduct(volume.origin_mm);

  // qform: rotation quaternion, with qfac = -1 absorbing a left-handed grid.
  Eigen::Matrix3d rotation = flip.asDiagonal() * volume.direction;
  float qfac = 1;
  if (rotation.determinant() < 0) {
    qfac = -1;
    rotation.col(2) *= -1.0;
  }
  // Nearest rotation (the direction may be slightly non-orthogonal): polar factor via SVD.
  Eigen::JacobiSVD<Eigen::Matrix3d> svd(rotation, Eigen::ComputeFullU | Eigen::ComputeFullV);
  Eigen::Quaterniond q(Eigen::Matrix3d(svd.matrixU() * svd.matrixV().transpose()));
  if (q.w() < 0) q.coeffs() *= -1.0;  // NIfTI stores b, c, d and implies a >= 0

  put(76, qfac);
  for (int a = 0; a < 3; ++a) put(80 + 4 * a, static_cast<float>(volume.spacing_mm[a]));
  for (int d = 4; d < 8; ++d) put(76 + 4 * d, 1.0f);
  put(108, 352.0f);  // vox_offset
  put(112, 0.0f);    // scl_slope 0: values are stored as they are
  put(116, 0.0f);
  h[123] = 2;  // xyzt_units: millimetres
  std::memcpy(h + 148, "drrlab", 6);
  put(252, int16_t{1});  // qform_code: scanner
  put(254, int16_t{1});  // sform_code: scanner
  put(256, static_cast<float>(q.x()));
  put(260, static_cast<float>(q.y()));
  put(264, static_cast<float>(q.z()));
  for (int r = 0; r < 3; ++r) put(268 + 4 * r, static_cast<float>(origin_ras[r]));
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 3; ++c) put(280 + 16 * r + 4 * c, static_cast<float>(steps_ras(r, c)));
    put(280 + 16 * r + 12, static_cast<float>(origin_ras[r]));
  }
  std::memcpy(h + 344, "n+1\0", 4);

  AtomicOutput out(path);
  if (gz) {
    Deflater deflater(ctx, 15 + 16, [&](const unsigned char* d, size_t n) { out.write(d, n); });
    deflater.write(h, sizeof h);
    emit_voxels_le(volume, [&](const unsigned char* d, size_t n) { deflater.write(d, n); });
    deflater.finish();
  } else {
    out.write(h, sizeof h);
    write_payload(out, volume, 0, ctx);
  }
  out.rename();
}

void write_nrrd(const fs::path& path, const Volume& volume, bool gzip) {
  const std::string ctx = path.string();
  const std::string name = lower(path.filename().string());
  const bool attached = ends_with(name, ".nrrd");
  if (!attached && !ends_with(name, ".nhdr")) fail(ctx, "NRRD files must end in .nrrd or .nhdr");
  check_writable(path, volume);

  std::string h =
      "NRRD0004\n# written by drrlab\ntype: float\ndimension: 3\nspace: left-posterior-superior\n";
  h += "sizes: " + std::to_string(volume.dims[0]) + " " + std::to_string(volume.dims[1]) + " " +
       std::to_string(volume.dims[2]) + "\n";
  h += "space directions:";
  for (int a = 0; a < 3; ++a) h += " (" + join3(volume.direction.col(a) * volume.spacing_mm[a], ",") + ")";
  h += "\nkinds: domain domain domain\nendian: little\n";
  h += std::string("encoding: ") + (gzip ? "gzip" : "raw") + "\n";
  h += "space origin: (" + join3(volume.origin_mm, ",") + ")\n";
  const int window_bits = gzip ? 15 + 16 : 0;

  if (attached) {
    AtomicOutput out(path);
    out.write(h + "\n");
    write_payload(out, volume, window_bits, ctx);
    out.rename();
    return;
  }
  const fs::path data_path = path.parent_path() / (path.stem().string() + (gzip ? ".raw.gz" : ".raw"));
  AtomicOutput data(data_path);
  write_payload(data, volume, window_bits, data_path.string());
  data.close();
  AtomicOutput head(path);
  head.write(h + "data file: " + data_path.filename().string() + "\n");
  head.close();
  data.rename();
  head.rename();
}

}  // namespace drrlab
