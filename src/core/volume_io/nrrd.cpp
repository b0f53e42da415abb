// drrlab: NRRD (.nrrd with the data attached, .nhdr with a separate data file), reader and
// writer. Geometry is converted from the named space (LPS, RAS, LAS) to LPS; files are written
// in left-posterior-superior.
#include <Eigen/Dense>
#include <algorithm>
#include <cctype>
#include <cstdint>
#include <cstdio>
#include <map>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "core/error.h"
#include "core/volume.h"
#include "core/volume_io/byte_io.h"

namespace drrlab {

namespace fs = std::filesystem;
using namespace volume_io;  // byte sources and sinks, decoding, header helpers (byte_io.h)

namespace {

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

}  // namespace

Volume volume_io::read_nrrd(const fs::path& path, const std::string& ctx, bool detached_header) {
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
