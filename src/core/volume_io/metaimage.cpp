// drrlab: MetaImage (.mha with the data attached, .mhd with a separate .raw/.zraw), reader and
// writer. MetaImage geometry is LPS already, as ITK reads it.
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstdio>
#include <initializer_list>
#include <map>
#include <optional>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

#include "core/atomic_file.h"
#include "core/error.h"
#include "core/volume.h"
#include "core/volume_io/byte_io.h"

namespace drrlab {

namespace fs = std::filesystem;
using namespace volume_io;  // byte sources and sinks, decoding, header helpers (byte_io.h)

namespace {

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

bool parse_bool(const std::string& ctx, const std::string& key, const std::string& value) {
  const std::string v = lower(value);
  if (v == "true" || v == "1") return true;
  if (v == "false" || v == "0") return false;
  fail(ctx, key + " must be True or False, got " + printable(value));
}

}  // namespace

Volume volume_io::read_metaimage(const fs::path& path, const std::string& ctx) {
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

namespace {}  // namespace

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
  const fs::path staging_path = temp_path_beside(path);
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

}  // namespace drrlab
