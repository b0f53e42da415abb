#include "reference/mesh/mesh.h"

#include <tbb/parallel_sort.h>

#include <Eigen/Dense>
#include <algorithm>
#include <cctype>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <fstream>
#include <map>
#include <sstream>
#include <unordered_map>

#include "core/atomic_file.h"
#include "core/error.h"

namespace drrlab {
namespace {

constexpr double kPiMesh = 3.14159265358979323846;

std::string file_text(const std::filesystem::path& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) fail(path.string(), "cannot open the mesh file");
  std::ostringstream bytes;
  bytes << in.rdbuf();
  return bytes.str();
}

std::vector<std::string> split_words(const std::string& line) {
  std::vector<std::string> words;
  std::istringstream in(line);
  std::string w;
  while (in >> w) words.push_back(w);
  return words;
}

// A whole-word decimal number, or an error naming `where`.
double parse_double(const std::string& word, const std::string& where) {
  char* end = nullptr;
  errno = 0;
  const double v = std::strtod(word.c_str(), &end);
  if (word.empty() || end != word.c_str() + word.size()) fail(where, "\"" + word + "\" is not a number");
  return v;
}

long long parse_integer(const std::string& word, const std::string& where) {
  char* end = nullptr;
  errno = 0;
  const long long v = std::strtoll(word.c_str(), &end, 10);
  if (word.empty() || end != word.c_str() + word.size() || errno == ERANGE)
    fail(where, "\"" + word + "\" is not an integer");
  return v;
}

void add_polygon(TriangleMesh& mesh, const std::vector<int>& polygon, const std::string& where) {
  if (polygon.size() < 3)
    fail(where, "a face needs at least 3 vertices, found " + std::to_string(polygon.size()));
  for (size_t k = 1; k + 1 < polygon.size(); ++k)
    mesh.triangles.push_back({polygon[0], polygon[k], polygon[k + 1]});
}

void check_indices(const TriangleMesh& mesh, const std::string& name) {
  const long long n = static_cast<long long>(mesh.vertices_mm.size());
  for (size_t f = 0; f < mesh.triangles.size(); ++f)
    for (int i : mesh.triangles[f])
      if (i < 0 || i >= n)
        fail(name, "triangle " + std::to_string(f) + " uses vertex " + std::to_string(i) + " of " +
                       std::to_string(n));
}

// --- PLY ---------------------------------------------------------------------------------------
struct PlyProperty {
  std::string name, type;  // scalar type, or the index type of a list
  std::string count_type;  // non-empty for a list
};
struct PlyElement {
  std::string name;
  long long count = 0;
  std::vector<PlyProperty> properties;
};

int ply_type_size(const std::string& type, const std::string& where) {
  static const std::map<std::string, int> sizes = {
      {"char", 1},  {"uchar", 1},   {"int8", 1},   {"uint8", 1},  {"short", 2}, {"ushort", 2},
      {"int16", 2}, {"uint16", 2},  {"int", 4},    {"uint", 4},   {"int32", 4}, {"uint32", 4},
      {"float", 4}, {"float32", 4}, {"double", 8}, {"float64", 8}};
  const auto it = sizes.find(type);
  if (it == sizes.end()) fail(where, "unknown PLY type \"" + type + "\"");
  return it->second;
}

// One little-endian binary value of PLY `type` as double (integers are exact in a double).
double ply_binary_value(const char* p, const std::string& type) {
  auto get = [p](auto v) {
    std::memcpy(&v, p, sizeof(v));
    return static_cast<double>(v);
  };
  if (type == "char" || type == "int8") return get(int8_t{});
  if (type == "uchar" || type == "uint8") return get(uint8_t{});
  if (type == "short" || type == "int16") return get(int16_t{});
  if (type == "ushort" || type == "uint16") return get(uint16_t{});
  if (type == "int" || type == "int32") return get(int32_t{});
  if (type == "uint" || type == "uint32") return get(uint32_t{});
  if (type == "float" || type == "float32") return get(float{});
  return get(double{});
}

bool ply_is_float(const std::string& type) {
  return type == "float" || type == "float32" || type == "double" || type == "float64";
}

}  // namespace

TriangleMesh read_obj(const std::filesystem::path& path) {
  const std::string name = path.string();
  std::istringstream in(file_text(path));
  TriangleMesh mesh;
  std::string line;
  int line_no = 0;
  while (std::getline(in, line)) {
    ++line_no;
    const std::string where = name + ": line " + std::to_string(line_no);
    if (const auto hash = line.find('#'); hash != std::string::npos) line.resize(hash);
    const auto words = split_words(line);
    if (words.empty()) continue;
    const std::string& key = words[0];
    if (key == "v") {
      if (words.size() != 4 && words.size() != 5) fail(where, "a vertex needs 3 coordinates (x y z [w])");
      Vec3 v(parse_double(words[1], where), parse_double(words[2], where), parse_double(words[3], where));
      if (words.size() == 5) {
        const double w = parse_double(words[4], where);
        if (!(w != 0.0) || !std::isfinite(w)) fail(where, "the vertex weight w must be finite and non-zero");
        v /= w;
      }
      mesh.vertices_mm.push_back(v);
    } else if (key == "f") {
      std::vector<int> polygon;
      for (size_t k = 1; k < words.size(); ++k) {
        const std::string index_word = words[k].substr(0, words[k].find('/'));
        const long long i = parse_integer(index_word, where);
        const long long n = static_cast<long long>(mesh.vertices_mm.size());
        const long long zero_based = i > 0 ? i - 1 : n + i;  // negative: relative to the last vertex
        if (i == 0 || zero_based < 0 || zero_based >= n)
          fail(where, "vertex index " + std::to_string(i) + " is out of range (" + std::to_string(n) +
                          " vertices so far)");
        polygon.push_back(static_cast<int>(zero_based));
      }
      add_polygon(mesh, polygon, where);
    } else if (key == "vt" || key == "vn" || key == "vp" || key == "g" || key == "o" || key == "s" ||
               key == "usemtl" || key == "mtllib") {
      continue;
    } else {
      fail(where, "unsupported OBJ keyword \"" + key + "\"");
    }
  }
  return mesh;
}

TriangleMesh read_ply(const std::filesystem::path& path) {
  const std::string name = path.string();
  const std::string bytes = file_text(path);
  // Header: text lines up to "end_header\n".
  size_t pos = 0;
  int line_no = 0;
  auto next_line = [&](std::string& line) {
    if (pos >= bytes.size()) return false;
    size_t end = bytes.find('\n', pos);
    if (end == std::string::npos) end = bytes.size();
    line = bytes.substr(pos, end - pos);
    if (!line.empty() && line.back() == '\r') line.pop_back();
    pos = end + 1;
    ++line_no;
    return true;
  };
  auto where_line = [&] { return name + ": line " + std::to_string(line_no); };
  std::string line;
  if (!next_line(line) || line != "ply") fail(name, "not a PLY file (the first line is not \"ply\")");
  bool binary = false, have_format = false, ended = false;
  std::vector<PlyElement> elements;
  while (next_line(line)) {
    const auto words = split_words(line);
    if (words.empty()) continue;
    if (words[0] == "end_header") {
      ended = true;
      break;
    }
    if (words[0] == "comment" || words[0] == "obj_info") continue;
    if (words[0] == "format") {
      if (words.size() != 3) fail(where_line(), "malformed format line");
      if (words[1] == "ascii")
        binary = false;
      else if (words[1] == "binary_little_endian")
        binary = true;
      else
        fail(where_line(), "unsupported PLY format \"" + words[1] + "\" (ascii or binary_little_endian)");
      have_format = true;
    } else if (words[0] == "element") {
      if (words.size() != 3) fail(where_line(), "malformed element line");
      const long long count = parse_integer(words[2], where_line());
      if (count < 0 || count > (1LL << 31) - 1) fail(where_line(), "element count out of range");
      elements.push_back({words[1], count, {}});
    } else if (words[0] == "property") {
      if (elements.empty()) fail(where_line(), "a property before any element");
      PlyProperty p;
      if (words.size() == 5 && words[1] == "list") {
        p.count_type = words[2];
        p.type = words[3];
        p.name = words[4];
        ply_type_size(p.count_type, where_line());
      } else if (words.size() == 3) {
        p.type = words[1];
        p.name = words[2];
      } else {
        fail(where_line(), "malformed property line");
      }
      ply_type_size(p.type, where_line());
      elements.back().properties.push_back(p);
    } else {
      fail(where_line(), "unknown PLY header keyword \"" + words[0] + "\"");
    }
  }
  if (!ended) fail(name, "the PLY header has no end_header");
  if (!have_format) fail(name, "the PLY header has no format line");

  TriangleMesh mesh;
  bool have_vertices = false, have_faces = false;
  for (const PlyElement& e : elements) {
    const bool is_vertex = e.name == "vertex", is_face = e.name == "face";
    int ix = -1, iy = -1, iz = -1, ilist = -1;
    for (size_t k = 0; k < e.properties.size(); ++k) {
      const PlyProperty& p = e.properties[k];
      if (is_vertex && p.count_type.empty() && (p.name == "x" || p.name == "y" || p.name == "z")) {
        if (!ply_is_float(p.type))
          fail(name, "vertex property " + p.name + " must be float or double, not " + p.type);
        (p.name == "x" ? ix : p.name == "y" ? iy : iz) = static_cast<int>(k);
      }
      if (is_face && !p.count_type.empty() && (p.name == "vertex_indices" || p.name == "vertex_index")) {
        if (ply_is_float(p.type)) fail(name, "face indices must be integers, not " + p.type);
        ilist = static_cast<int>(k);
      }
      if (!p.count_type.empty() && !(is_face && static_cast<int>(k) == ilist) && binary)
        fail(name, "element " + e.name + ": list property " + p.name + " is not supported in binary PLY");
    }
    if (is_vertex && (ix < 0 || iy < 0 || iz < 0)) fail(name, "element vertex needs properties x, y and z");
    if (is_face && ilist < 0) fail(name, "element face needs a list property vertex_indices");
    have_vertices |= is_vertex;
    have_faces |= is_face;
    for (long long item = 0; item < e.count; ++item) {
      const std::string where = name + ": element " + e.name + " " + std::to_string(item);
      std::vector<double> scalars(e.properties.size(), 0.0);
      std::vector<int> polygon;
      if (binary) {
        for (size_t k = 0; k < e.properties.size(); ++k) {
          const PlyProperty& p = e.properties[k];
          if (p.count_type.empty()) {
            const size_t n = ply_type_size(p.type, where);
            if (pos + n > bytes.size()) fail(where, "the file ends early");
            scalars[k] = ply_binary_value(bytes.data() + pos, p.type);
            pos += n;
          } else {
            const size_t nc = ply_type_size(p.count_type, where), ni = ply_type_size(p.type, where);
            if (pos + nc > bytes.size()) fail(where, "the file ends early");
            const double count = ply_binary_value(bytes.data() + pos, p.count_type);
            pos += nc;
            if (count < 0 || count > 1e6) fail(where, "face vertex count out of range");
            if (pos + ni * static_cast<size_t>(count) > bytes.size()) fail(where, "the file ends early");
            for (int c = 0; c < static_cast<int>(count); ++c, pos += ni)
              polygon.push_back(static_cast<int>(ply_binary_value(bytes.data() + pos, p.type)));
          }
        }
      } else {
        if (!next_line(line)) fail(where, "the file ends early");
        const std::string where_text = name + ": line " + std::to_string(line_no);
        const auto words = split_words(line);
        size_t w = 0;
        auto word = [&]() -> const std::string& {
          if (w >= words.size()) fail(where_text, "too few values for element " + e.name);
          return words[w++];
        };
        for (size_t k = 0; k < e.properties.size(); ++k) {
          const PlyProperty& p = e.properties[k];
          if (p.count_type.empty()) {
            scalars[k] = parse_double(word(), where_text);
          } else {
            const long long count = parse_integer(word(), where_text);
            if (count < 0 || count > 1000000) fail(where_text, "face vertex count out of range");
            for (long long c = 0; c < count; ++c) {
              const long long i = parse_integer(word(), where_text);
              if (static_cast<int>(k) == ilist)
                polygon.push_back(static_cast<int>(std::clamp<long long>(i, -1, 1LL << 31)));
            }
          }
        }
        if (w != words.size()) fail(where_text, "too many values for element " + e.name);
      }
      if (is_vertex) mesh.vertices_mm.emplace_back(scalars[ix], scalars[iy], scalars[iz]);
      if (is_face) add_polygon(mesh, polygon, where);
    }
  }
  if (!have_vertices) fail(name, "the PLY file has no vertex element");
  if (!have_faces) fail(name, "the PLY file has no face element");
  check_indices(mesh, name);
  return mesh;
}

TriangleMesh read_stl(const std::filesystem::path& path) {
  const std::string name = path.string();
  const std::string bytes = file_text(path);
  TriangleMesh mesh;
  // Weld by exact position: bitwise-equal coordinates are one vertex.
  std::map<std::array<double, 3>, int> index_of;
  auto vertex = [&](double x, double y, double z) {
    const std::array<double, 3> key = {x, y, z};
    const auto [it, inserted] = index_of.try_emplace(key, static_cast<int>(mesh.vertices_mm.size()));
    if (inserted) mesh.vertices_mm.emplace_back(x, y, z);
    return it->second;
  };
  bool is_binary = false;
  uint32_t count = 0;
  if (bytes.size() >= 84) {
    std::memcpy(&count, bytes.data() + 80, 4);
    is_binary = bytes.size() == 84 + 50ull * count;
  }
  if (is_binary) {
    for (uint32_t f = 0; f < count; ++f) {
      const char* p = bytes.data() + 84 + 50ull * f + 12;  // skip the stored normal
      int corner[3];
      for (int c = 0; c < 3; ++c) {
        float xyz[3];
        std::memcpy(xyz, p + 12 * c, 12);
        corner[c] = vertex(xyz[0], xyz[1], xyz[2]);
      }
      mesh.triangles.push_back({corner[0], corner[1], corner[2]});
    }
    return mesh;
  }
  if (bytes.compare(0, 5, "solid") != 0)
    fail(name, "neither a binary STL (the size is not 84 + 50 x count) nor an ASCII STL (no \"solid\")");
  std::istringstream in(bytes);
  std::string line;
  int line_no = 0;
  std::vector<int> corners;
  bool in_loop = false, ended = false;
  while (std::getline(in, line)) {
    ++line_no;
    const std::string where = name + ": line " + std::to_string(line_no);
    const auto words = split_words(line);
    if (words.empty()) continue;
    const std::string& key = words[0];
    if (ended) fail(where, "text after endsolid");
    if (key == "solid" && line_no == 1) continue;
    if (key == "facet" || key == "endfacet") continue;
    if (key == "outer") {
      if (in_loop) fail(where, "outer loop inside a loop");
      in_loop = true;
      corners.clear();
    } else if (key == "vertex") {
      if (!in_loop) fail(where, "vertex outside an outer loop");
      if (words.size() != 4) fail(where, "a vertex needs 3 coordinates");
      corners.push_back(vertex(parse_double(words[1], where), parse_double(words[2], where),
                               parse_double(words[3], where)));
    } else if (key == "endloop") {
      if (!in_loop || corners.size() != 3)
        fail(where, "a facet needs exactly 3 vertices, found " + std::to_string(corners.size()));
      mesh.triangles.push_back({corners[0], corners[1], corners[2]});
      in_loop = false;
    } else if (key == "endsolid") {
      ended = true;
    } else {
      fail(where, "unexpected ASCII STL keyword \"" + key + "\"");
    }
  }
  if (in_loop) fail(name, "the file ends inside an outer loop");
  if (!ended) fail(name, "the ASCII STL has no endsolid");
  return mesh;
}

TriangleMesh read_mesh(const std::filesystem::path& path) {
  std::string ext = path.extension().string();
  std::transform(ext.begin(), ext.end(), ext.begin(), [](unsigned char c) { return std::tolower(c); });
  if (ext == ".obj") return read_obj(path);
  if (ext == ".ply") return read_ply(path);
  if (ext == ".stl") return read_stl(path);
  fail(path.string(), "unknown mesh extension \"" + ext + "\" (.obj, .ply or .stl)");
}

// --- writers -------------------------------------------------------------------------------------
namespace {
std::string number17(double v) {
  char text[40];
  std::snprintf(text, sizeof(text), "%.17g", v);
  return text;
}
template <typename T>
void append_binary(std::string& out, T v) {
  char b[sizeof(T)];
  std::memcpy(b, &v, sizeof(T));
  out.append(b, sizeof(T));
}
Vec3 face_normal(const TriangleMesh& mesh, const std::array<int, 3>& t) {
  const Vec3 &a = mesh.vertices_mm[t[0]], &b = mesh.vertices_mm[t[1]], &c = mesh.vertices_mm[t[2]];
  return (b - a).cross(c - a);
}
}  // namespace

void write_obj(const TriangleMesh& mesh, const std::filesystem::path& path) {
  std::string out = "# drrlab triangle mesh (mm)\n";
  for (const Vec3& v : mesh.vertices_mm)
    out += "v " + number17(v.x()) + " " + number17(v.y()) + " " + number17(v.z()) + "\n";
  for (const auto& t : mesh.triangles)
    out += "f " + std::to_string(t[0] + 1) + " " + std::to_string(t[1] + 1) + " " + std::to_string(t[2] + 1) +
           "\n";
  write_file_atomically(path, out, "OBJ mesh");
}

void write_ply(const TriangleMesh& mesh, const std::filesystem::path& path, MeshEncoding encoding) {
  const bool binary = encoding == MeshEncoding::binary;
  std::string out = std::string("ply\nformat ") + (binary ? "binary_little_endian" : "ascii") +
                    " 1.0\ncomment drrlab triangle mesh (mm)\nelement vertex " +
                    std::to_string(mesh.vertices_mm.size()) + "\nproperty double x\nproperty double y\n" +
                    "property double z\nelement face " + std::to_string(mesh.triangles.size()) +
                    "\nproperty list uchar int vertex_indices\nend_header\n";
  for (const Vec3& v : mesh.vertices_mm) {
    if (binary)
      for (int k = 0; k < 3; ++k) append_binary(out, v[k]);
    else
      out += number17(v.x()) + " " + number17(v.y()) + " " + number17(v.z()) + "\n";
  }
  for (const auto& t : mesh.triangles) {
    if (binary) {
      append_binary(out, uint8_t{3});
      for (int i : t) append_binary(out, int32_t{i});
    } else {
      out += "3 " + std::to_string(t[0]) + " " + std::to_string(t[1]) + " " + std::to_string(t[2]) + "\n";
    }
  }
  write_file_atomically(path, out, "PLY mesh");
}

void write_stl(const TriangleMesh& mesh, const std::filesystem::path& path, MeshEncoding encoding) {
  std::string out;
  if (encoding == MeshEncoding::binary) {
    out.assign(80, '\0');
    std::memcpy(out.data(), "drrlab binary STL (mm)", 22);
    append_binary(out, static_cast<uint32_t>(mesh.triangles.size()));
    for (const auto& t : mesh.triangles) {
      const Vec3 n = face_normal(mesh, t).normalized();
      for (int k = 0; k < 3; ++k) append_binary(out, static_cast<float>(n[k]));
      for (int i : t)
        for (int k = 0; k < 3; ++k) append_binary(out, static_cast<float>(mesh.vertices_mm[i][k]));
      append_binary(out, uint16_t{0});
    }
  } else {
    out = "solid drrlab\n";
    for (const auto& t : mesh.triangles) {
      const Vec3 n = face_normal(mesh, t).normalized();
      out += "  facet normal " + number17(n.x()) + " " + number17(n.y()) + " " + number17(n.z()) +
             "\n    outer loop\n";
      for (int i : t) {
        const Vec3& v = mesh.vertices_mm[i];
        // STL is a float format: write the float value, so ASCII and binary read back alike.
        out += "      vertex " + number17(static_cast<float>(v.x())) + " " +
               number17(static_cast<float>(v.y())) + " " + number17(static_cast<float>(v.z())) + "\n";
      }
      out += "    endloop\n  endfacet\n";
    }
    out += "endsolid drrlab\n";
  }
  write_file_atomically(path, out, "STL mesh");
}

// --- validation ----------------------------------------------------------------------------------
double signed_volume_mm3(const TriangleMesh& mesh) {
  double v = 0.0;
  for (const auto& t : mesh.triangles)
    v += mesh.vertices_mm[t[0]].dot(mesh.vertices_mm[t[1]].cross(mesh.vertices_mm[t[2]]));
  return v / 6.0;
}

double surface_area_mm2(const TriangleMesh& mesh) {
  double a = 0.0;
  for (const auto& t : mesh.triangles) a += 0.5 * face_normal(mesh, t).norm();
  return a;
}

void flip_orientation(TriangleMesh& mesh) {
  for (auto& t : mesh.triangles) std::swap(t[1], t[2]);
}

void append_mesh(TriangleMesh& mesh, const TriangleMesh& other) {
  const int offset = static_cast<int>(mesh.vertices_mm.size());
  mesh.vertices_mm.insert(mesh.vertices_mm.end(), other.vertices_mm.begin(), other.vertices_mm.end());
  for (const auto& t : other.triangles)
    mesh.triangles.push_back({t[0] + offset, t[1] + offset, t[2] + offset});
}

void transform_mesh(TriangleMesh& mesh, const Eigen::Matrix3d& A, const Vec3& t_mm) {
  for (Vec3& v : mesh.vertices_mm) v = A * v + t_mm;
  if (A.determinant() < 0) flip_orientation(mesh);
}

void validate_mesh(const TriangleMesh& mesh, const std::string& name) {
  if (mesh.triangles.empty()) fail(name, "the mesh has no triangles");
  for (size_t i = 0; i < mesh.vertices_mm.size(); ++i)
    if (!mesh.vertices_mm[i].allFinite())
      fail(name, "vertex " + std::to_string(i) + " is not finite (" + number_text(mesh.vertices_mm[i].x()) +
                     ", " + number_text(mesh.vertices_mm[i].y()) + ", " +
                     number_text(mesh.vertices_mm[i].z()) + ")");
  check_indices(mesh, name);
  // Directed edges (i -> j) as 64-bit keys, sorted (a hash map's nodes cost more than the check at
  // 1e5 triangles); each must appear once and its twin once.
  std::vector<std::pair<uint64_t, int>> directed;  // key, triangle
  directed.reserve(mesh.triangles.size() * 3);
  auto key = [](int i, int j) {
    return (static_cast<uint64_t>(static_cast<uint32_t>(i)) << 32) | static_cast<uint32_t>(j);
  };
  for (size_t f = 0; f < mesh.triangles.size(); ++f) {
    const auto& t = mesh.triangles[f];
    auto tri = [&] {
      return "triangle " + std::to_string(f) + " (" + std::to_string(t[0]) + ", " + std::to_string(t[1]) +
             ", " + std::to_string(t[2]) + ")";
    };
    if (t[0] == t[1] || t[1] == t[2] || t[2] == t[0]) fail(name, tri() + " repeats a vertex (degenerate)");
    const Vec3 &a = mesh.vertices_mm[t[0]], &b = mesh.vertices_mm[t[1]], &c = mesh.vertices_mm[t[2]];
    const double longest2 = std::max({(b - a).squaredNorm(), (c - b).squaredNorm(), (a - c).squaredNorm()});
    if (!((b - a).cross(c - a).norm() > 1e-14 * longest2)) fail(name, tri() + " has zero area (degenerate)");
    for (int e = 0; e < 3; ++e) directed.emplace_back(key(t[e], t[(e + 1) % 3]), static_cast<int>(f));
  }
  tbb::parallel_sort(directed.begin(), directed.end());
  for (size_t n = 1; n < directed.size(); ++n)
    if (directed[n].first == directed[n - 1].first) {
      const uint64_t k = directed[n].first;
      fail(name, "not consistently oriented: the directed edge " + std::to_string(k >> 32) + " -> " +
                     std::to_string(k & 0xffffffffu) + " is used by triangles " +
                     std::to_string(directed[n - 1].second) + " and " + std::to_string(directed[n].second) +
                     " (a flipped face, or an edge shared by more than two)");
    }
  // Closed: the sorted twins (j -> i) are the same keys as the edges (a merge walk, not a search per edge).
  std::vector<uint64_t> twins(directed.size());
  for (size_t n = 0; n < directed.size(); ++n)
    twins[n] = (directed[n].first >> 32) | (directed[n].first << 32);
  tbb::parallel_sort(twins.begin(), twins.end());
  for (size_t n = 0; n < directed.size(); ++n)
    if (twins[n] != directed[n].first) {
      // The smaller of the two keys is an edge without its twin: either an edge whose twin is missing,
      // or a twin whose edge is missing.
      const bool edge_missing_twin = directed[n].first < twins[n];
      const uint64_t k = edge_missing_twin ? directed[n].first : (twins[n] >> 32) | (twins[n] << 32);
      const int i = static_cast<int>(k >> 32), j = static_cast<int>(k & 0xffffffffu);
      const auto it = std::lower_bound(directed.begin(), directed.end(), std::pair<uint64_t, int>{k, -1});
      fail(name, "not closed: the edge " + std::to_string(i) + " - " + std::to_string(j) + " of triangle " +
                     std::to_string(it->second) + " has no neighbour across it");
    }
  const double volume = signed_volume_mm3(mesh);
  if (!(volume > 0))
    fail(name, "the signed volume is " + number_text(volume) +
                   " mm^3: the triangles wind inward (outward normals are required; flip the file's faces)");
}

// --- shapes --------------------------------------------------------------------------------------
TriangleMesh make_sphere(double radius_mm, int n_azimuth, int n_polar) {
  if (!(radius_mm > 0) || n_azimuth < 3 || n_polar < 2)
    fail("make_sphere", "needs radius > 0, n_azimuth >= 3, n_polar >= 2");
  TriangleMesh m;
  m.vertices_mm.emplace_back(0, 0, radius_mm);  // north pole: 0
  for (int i = 1; i < n_polar; ++i) {
    const double theta = kPiMesh * i / n_polar;
    for (int j = 0; j < n_azimuth; ++j) {
      const double phi = 2 * kPiMesh * j / n_azimuth;
      m.vertices_mm.emplace_back(radius_mm * std::sin(theta) * std::cos(phi),
                                 radius_mm * std::sin(theta) * std::sin(phi), radius_mm * std::cos(theta));
    }
  }
  const int south = static_cast<int>(m.vertices_mm.size());
  m.vertices_mm.emplace_back(0, 0, -radius_mm);
  auto ring = [n_azimuth](int i, int j) { return 1 + (i - 1) * n_azimuth + (j % n_azimuth); };
  for (int j = 0; j < n_azimuth; ++j) m.triangles.push_back({0, ring(1, j), ring(1, j + 1)});
  for (int i = 1; i + 1 < n_polar; ++i)
    for (int j = 0; j < n_azimuth; ++j) {
      m.triangles.push_back({ring(i, j), ring(i + 1, j), ring(i + 1, j + 1)});
      m.triangles.push_back({ring(i, j), ring(i + 1, j + 1), ring(i, j + 1)});
    }
  for (int j = 0; j < n_azimuth; ++j)
    m.triangles.push_back({south, ring(n_polar - 1, j + 1), ring(n_polar - 1, j)});
  return m;
}

TriangleMesh make_ellipsoid(double a_mm, double b_mm, double c_mm, int n_azimuth, int n_polar) {
  if (!(a_mm > 0 && b_mm > 0 && c_mm > 0)) fail("make_ellipsoid", "the semi-axes must be > 0");
  TriangleMesh m = make_sphere(1.0, n_azimuth, n_polar);
  for (Vec3& v : m.vertices_mm) v = Vec3(a_mm * v.x(), b_mm * v.y(), c_mm * v.z());
  return m;
}

TriangleMesh make_cylinder(double radius_mm, double height_mm, int n_azimuth, int n_height) {
  if (!(radius_mm > 0 && height_mm > 0) || n_azimuth < 3 || n_height < 1)
    fail("make_cylinder", "needs radius > 0, height > 0, n_azimuth >= 3, n_height >= 1");
  TriangleMesh m;
  for (int i = 0; i <= n_height; ++i)
    for (int j = 0; j < n_azimuth; ++j) {
      const double phi = 2 * kPiMesh * j / n_azimuth;
      m.vertices_mm.emplace_back(radius_mm * std::cos(phi), radius_mm * std::sin(phi),
                                 -0.5 * height_mm + height_mm * i / n_height);
    }
  const int bottom = static_cast<int>(m.vertices_mm.size());
  m.vertices_mm.emplace_back(0, 0, -0.5 * height_mm);
  m.vertices_mm.emplace_back(0, 0, 0.5 * height_mm);
  const int top = bottom + 1;
  auto at = [n_azimuth](int i, int j) { return i * n_azimuth + (j % n_azimuth); };
  for (int i = 0; i < n_height; ++i)
    for (int j = 0; j < n_azimuth; ++j) {
      m.triangles.push_back({at(i, j), at(i, j + 1), at(i + 1, j + 1)});
      m.triangles.push_back({at(i, j), at(i + 1, j + 1), at(i + 1, j)});
    }
  for (int j = 0; j < n_azimuth; ++j) {
    m.triangles.push_back({bottom, at(0, j + 1), at(0, j)});
    m.triangles.push_back({top, at(n_height, j), at(n_height, j + 1)});
  }
  return m;
}

TriangleMesh make_cup(double outer_radius_mm, double thickness_mm, double rim_height_mm, int n_azimuth,
                      int n_polar) {
  if (!(outer_radius_mm > 0 && thickness_mm > 0 && thickness_mm < outer_radius_mm && rim_height_mm >= 0) ||
      n_azimuth < 3 || n_polar < 1)
    fail("make_cup", "needs 0 < thickness < outer radius, rim height >= 0, n_azimuth >= 3, n_polar >= 1");
  const double R = outer_radius_mm, r = outer_radius_mm - thickness_mm;
  TriangleMesh m;
  // Rings k = 0..n_polar from the pole (theta = pi, z = -rho) to the equator (theta = pi/2), plus
  // the rim ring at z = rim_height when there is a wall. Outer rings first, then inner ones.
  const int rings = n_polar + (rim_height_mm > 0 ? 1 : 0);  // rings beyond the pole
  auto add_surface = [&](double rho) {
    const int pole = static_cast<int>(m.vertices_mm.size());
    m.vertices_mm.emplace_back(0, 0, -rho);
    for (int k = 1; k <= rings; ++k) {
      const double theta = kPiMesh - 0.5 * kPiMesh * std::min(k, n_polar) / n_polar;  // polar angle from +z
      const double z = k <= n_polar ? rho * std::cos(theta) : rim_height_mm;
      const double s = k <= n_polar ? rho * std::sin(theta) : rho;
      for (int j = 0; j < n_azimuth; ++j) {
        const double phi = 2 * kPiMesh * j / n_azimuth;
        m.vertices_mm.emplace_back(s * std::cos(phi), s * std::sin(phi), k == n_polar ? 0.0 : z);
      }
    }
    return pole;
  };
  const int outer = add_surface(R), inner = add_surface(r);
  auto at = [n_azimuth](int pole, int k, int j) { return pole + 1 + (k - 1) * n_azimuth + (j % n_azimuth); };
  // Outer surface, outward (away from the centre): seen from below the pole, counter-clockwise.
  for (int j = 0; j < n_azimuth; ++j) m.triangles.push_back({outer, at(outer, 1, j + 1), at(outer, 1, j)});
  for (int k = 1; k < rings; ++k)
    for (int j = 0; j < n_azimuth; ++j) {
      m.triangles.push_back({at(outer, k, j), at(outer, k, j + 1), at(outer, k + 1, j + 1)});
      m.triangles.push_back({at(outer, k, j), at(outer, k + 1, j + 1), at(outer, k + 1, j)});
    }
  // Inner surface: the same with the winding reversed (its normals point into the cup's hollow).
  for (int j = 0; j < n_azimuth; ++j) m.triangles.push_back({inner, at(inner, 1, j), at(inner, 1, j + 1)});
  for (int k = 1; k < rings; ++k)
    for (int j = 0; j < n_azimuth; ++j) {
      m.triangles.push_back({at(inner, k, j), at(inner, k + 1, j + 1), at(inner, k, j + 1)});
      m.triangles.push_back({at(inner, k, j), at(inner, k + 1, j), at(inner, k + 1, j + 1)});
    }
  // Rim annulus at the top ring, facing +z.
  for (int j = 0; j < n_azimuth; ++j) {
    m.triangles.push_back({at(outer, rings, j), at(outer, rings, j + 1), at(inner, rings, j + 1)});
    m.triangles.push_back({at(outer, rings, j), at(inner, rings, j + 1), at(inner, rings, j)});
  }
  return m;
}

TriangleMesh make_box(double size_x_mm, double size_y_mm, double size_z_mm) {
  if (!(size_x_mm > 0) || !(size_y_mm > 0) || !(size_z_mm > 0)) fail("make_box", "needs sizes > 0");
  TriangleMesh m;
  const Vec3 h(0.5 * size_x_mm, 0.5 * size_y_mm, 0.5 * size_z_mm);
  for (int n = 0; n < 8; ++n)
    m.vertices_mm.emplace_back((n & 1) ? h.x() : -h.x(), (n & 2) ? h.y() : -h.y(), (n & 4) ? h.z() : -h.z());
  // Each face: the four corners with bit `axis` equal to `side`, as a quad in bit order, split in two
  // and wound so that the normal points along +-axis.
  for (int axis = 0; axis < 3; ++axis)
    for (int side = 0; side < 2; ++side) {
      const int a1 = (axis + 1) % 3, a2 = (axis + 2) % 3;
      auto corner = [&](int i, int j) { return (side << axis) | (i << a1) | (j << a2); };
      const int q[4] = {corner(0, 0), corner(1, 0), corner(1, 1), corner(0, 1)};
      // (e_a1 x e_a2) = e_axis: counter-clockwise around +axis; reverse for the -axis face.
      if (side == 1) {
        m.triangles.push_back({q[0], q[1], q[2]});
        m.triangles.push_back({q[0], q[2], q[3]});
      } else {
        m.triangles.push_back({q[0], q[2], q[1]});
        m.triangles.push_back({q[0], q[3], q[2]});
      }
    }
  return m;
}

}  // namespace drrlab
