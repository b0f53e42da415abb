// drrlab: byte sources and sinks, compression, element conversion and the header and message
// helpers that the NIfTI-1, MetaImage and NRRD readers and writers share (see byte_io.h).
#include "core/volume_io/byte_io.h"

#include <unistd.h>
#include <zlib.h>

#include <Eigen/Dense>
#include <algorithm>
#include <cctype>
#include <cerrno>
#include <charconv>
#include <climits>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <string>
#include <string_view>
#include <vector>

#include "core/error.h"
#include "core/volume.h"

namespace drrlab::volume_io {

namespace fs = std::filesystem;

namespace {

constexpr size_t kMaxHeaderLine = 1 << 16;  // longer lines mean binary data, not a header
constexpr int kMaxHeaderLines = 4096;

}  // namespace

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

namespace {

std::optional<int64_t> parse_int64(std::string_view s) {
  if (!s.empty() && s[0] == '+') s.remove_prefix(1);
  int64_t value = 0;
  const auto [ptr, ec] = std::from_chars(s.data(), s.data() + s.size(), value);
  if (ec != std::errc() || ptr != s.data() + s.size() || s.empty()) return std::nullopt;
  return value;
}

}  // namespace

// Shortest text that reads back to the same double (geometry round-trips bit for bit).
std::string format_double(double v) {
  char buffer[64];
  const auto [ptr, ec] = std::to_chars(buffer, buffer + sizeof buffer, v);
  return std::string(buffer, ptr);
}

std::string errno_text() { return std::strerror(errno); }

// ---------------------------------------------------------------------------------------------
// Scalar types shared by the three formats.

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

// ---------------------------------------------------------------------------------------------
// Byte sources: where voxel bytes come from (plain file region, zlib/gzip stream, gzFile).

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

FileSource::FileSource(const std::string& context, std::FILE* file, int64_t offset)
    : context_(context), file_(file) {
  if (fseeko(file_, static_cast<off_t>(offset), SEEK_SET) != 0)
    fail(context_, "cannot seek: " + errno_text());
}

size_t FileSource::read(unsigned char* dst, size_t n) {
  const size_t got = std::fread(dst, 1, n, file_);
  if (got < n && std::ferror(file_)) fail(context_, "read error: " + errno_text());
  return got;
}

InflateSource::InflateSource(const std::string& context, std::FILE* file, int64_t offset, int64_t limit)
    : context_(context), file_(file), remaining_in_(limit), in_(256 * 1024) {
  if (fseeko(file_, static_cast<off_t>(offset), SEEK_SET) != 0)
    fail(context_, "cannot seek: " + errno_text());
  std::memset(&stream_, 0, sizeof stream_);
  if (inflateInit2(&stream_, 15 + 32) != Z_OK) fail(context_, "zlib inflateInit2 failed");
}

InflateSource::~InflateSource() { inflateEnd(&stream_); }

size_t InflateSource::read(unsigned char* dst, size_t n) {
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

void InflateSource::refill() {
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

GzSource::GzSource(const std::string& context, const fs::path& path) : context_(context) {
  file_ = gzopen(path.c_str(), "rb");
  if (!file_) fail(context_, "cannot open: " + errno_text());
  gzbuffer(file_, 256 * 1024);
}

GzSource::~GzSource() { gzclose(file_); }

size_t GzSource::read(unsigned char* dst, size_t n) {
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

// ---------------------------------------------------------------------------------------------
// Voxel decoding: raw bytes of any stored type -> float, chunk by chunk.

namespace {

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

}  // namespace

[[noreturn]] void fail_truncated(const std::string& context, int64_t expected, int64_t got,
                                 const std::string& note) {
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

bool LineReader::next(std::string& line) {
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
  if (any && ++lines_ > kMaxHeaderLines) fail(context_, "header has more than 4096 lines: not a text header");
  return any;
}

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

// ---------------------------------------------------------------------------------------------
// Writers.

bool ends_with(const std::string& s, const std::string& suffix) {
  return s.size() >= suffix.size() && s.compare(s.size() - suffix.size(), suffix.size(), suffix) == 0;
}

Deflater::Deflater(const std::string& context, int window_bits, ByteSink sink)
    : context_(context), sink_(std::move(sink)), out_(256 * 1024) {
  std::memset(&stream_, 0, sizeof stream_);
  if (deflateInit2(&stream_, 6, Z_DEFLATED, window_bits, 8, Z_DEFAULT_STRATEGY) != Z_OK) {
    fail(context_, "zlib deflateInit2 failed");
  }
}

Deflater::~Deflater() { deflateEnd(&stream_); }

void Deflater::write(const unsigned char* data, size_t n) {
  while (n > 0) {
    const size_t piece = std::min<size_t>(n, 1u << 30);
    stream_.next_in = const_cast<unsigned char*>(data);
    stream_.avail_in = static_cast<uInt>(piece);
    pump(Z_NO_FLUSH);
    data += piece;
    n -= piece;
  }
}

void Deflater::finish() {
  stream_.next_in = nullptr;
  stream_.avail_in = 0;
  pump(Z_FINISH);
}

void Deflater::pump(int flush) {
  int rc;
  do {
    stream_.next_out = out_.data();
    stream_.avail_out = static_cast<uInt>(out_.size());
    rc = deflate(&stream_, flush);
    if (rc == Z_STREAM_ERROR) fail(context_, "zlib deflate failed");
    sink_(out_.data(), out_.size() - stream_.avail_out);
  } while (stream_.avail_out == 0 || (flush == Z_FINISH && rc != Z_STREAM_END));
}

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

}  // namespace drrlab::volume_io
