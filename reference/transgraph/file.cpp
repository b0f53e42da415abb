// drrlab: Transgraph files (header "Files"): the container (map_checked, the size by the header,
// the checksum), writing, reading and checking a complete file against a scene.
#include <fcntl.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cmath>
#include <cstdio>
#include <cstring>
#include <string>

#include "core/error.h"
#include "core/hash.h"
#include "core/strict_json.h"
#include "drrlab/version.h"
#include "reference/transgraph/internal.h"
#include "reference/transgraph/transgraph.h"

namespace drrlab {

using nlohmann::json;
using tg_internal::HashedFileWriter;
using tg_internal::kFormat;
using tg_internal::kShardFormat;
using tg_internal::map_checked;
using tg_internal::sub_records;
using tg_internal::with_quantisation;
using tg_internal::write_shard;

namespace {

json mat_json(const Eigen::Matrix4d& m) {
  json a = json::array();
  for (int r = 0; r < 4; ++r)
    for (int c = 0; c < 4; ++c) a.push_back(m(r, c));
  return a;
}
Eigen::Matrix4d json_mat(const json& a) {
  Eigen::Matrix4d m;
  for (int r = 0; r < 4; ++r)
    for (int c = 0; c < 4; ++c) m(r, c) = a.at(size_t(4 * r + c)).get<double>();
  return m;
}
json vec_json(const Vec3& v) { return json::array({v.x(), v.y(), v.z()}); }

json imager_json(const Imager& im) {
  json j = {{"name", im.name},
            {"source", vec_json(im.source_w_mm)},
            {"center", vec_json(im.center_w_mm)},
            {"u", vec_json(im.u_w)},
            {"v", vec_json(im.v_w)},
            {"pixels", {im.cols, im.rows}},
            {"spacing", {im.du_mm, im.dv_mm}}};
  if (im.distortion) j["distortion"] = strict_json::distortion_to_json(*im.distortion);
  return j;
}
json volume_json(const Volume& mu) {
  json dir = json::array();
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) dir.push_back(mu.direction(r, c));
  return {{"dims", {mu.dims[0], mu.dims[1], mu.dims[2]}},
          {"spacing", vec_json(mu.spacing_mm)},
          {"origin", vec_json(mu.origin_mm)},
          {"direction", dir}};
}
json settings_json(const TransgraphSettings& st) {
  return {{"nominal_pose",
           {{"parameterization", to_string(st.nominal_pose.parameterization)},
            {"values", st.nominal_pose.values},
            {"center", vec_json(st.nominal_pose.center_w_mm)}}},
          {"pose_range", st.pose_range},
          {"z_t", st.z_t_mm},
          {"integrator", st.integrator},
          {"value_type", st.value_type},
          {"c0_spacing_mm", st.c0_spacing_mm},
          {"c1_spacing_mm", st.c1_spacing_mm},
          {"pose_samples", st.pose_samples},
          {"layout", st.layout},
          {"path_length", st.path_length},
          {"trim_to_detector", st.trim_to_detector}};
}

bool close_json(const json& a, const json& b) {
  if (a.is_number() && b.is_number())
    return std::abs(a.get<double>() - b.get<double>()) <= 1e-9 * (1 + std::abs(a.get<double>()));
  if (a.is_array() && b.is_array()) {
    if (a.size() != b.size()) return false;
    for (size_t n = 0; n < a.size(); ++n)
      if (!close_json(a[n], b[n])) return false;
    return true;
  }
  if (a.is_object() && b.is_object()) {
    if (a.size() != b.size()) return false;
    for (auto it = a.begin(); it != a.end(); ++it)
      if (!b.contains(it.key()) || !close_json(*it, b.at(it.key()))) return false;
    return true;
  }
  return a == b;
}

std::string byte_count(uint64_t n) {
  char buf[64];
  std::snprintf(buf, sizeof buf, "%llu bytes", static_cast<unsigned long long>(n));
  return buf;
}

// The complete file's header text.
std::string full_header_text(const Transgraph& tg, const std::vector<Imager>& imagers, const Volume& mu) {
  json h;
  h["format"] = kFormat;
  h["drrlab_version"] = kVersion;
  h["settings"] = settings_json(tg.settings);
  h["volume"] = volume_json(mu);
  h["tables"] = json::array();
  for (const auto& tb : tg.tables) {
    const Imager* im = nullptr;
    for (const auto& i : imagers)
      if (i.name == tb.imager) im = &i;
    DRRLAB_CHECK(im != nullptr, "table without its imager");
    h["tables"].push_back({{"imager", imager_json(*im)},
                           {"T_tg_ct", mat_json(tb.T_tg_ct.matrix())},
                           {"T_idx_tg", mat_json(tb.T_idx_tg.matrix())},
                           {"z_t", tb.z_t_mm},
                           {"s_lo", tb.s_lo_mm},
                           {"t_lo", tb.t_lo_mm},
                           {"ds", tb.ds_mm},
                           {"ns", tb.ns},
                           {"nt", tb.nt},
                           {"dc", tb.dc_mm},
                           {"dims", tb.dims},
                           {"value_count", tb.value_count},
                           // A shard's slice may be filled in another order (build_transgraph): the
                           // complete file's layout is the settings'.
                           {"layout", tb.partial ? tg.settings.layout : to_string(tb.layout)},
                           {"path_length", tb.path_length},
                           {"L_pad", tb.L_pad},
                           {"value_type", tb.partial ? tg.settings.value_type : to_string(tb.value_type)}});
  }
  return h.dump();
}

}  // namespace

namespace tg_internal {

// The size in bytes a Transgraph file (complete or shard) must have by its header: per table
// the sub-array records, the values and the padding to 8 bytes, then the 8-byte checksum. Throws
// naming `file` when the header lacks what the size needs.
uint64_t file_bytes_by_header(const json& h, size_t data_offset, const std::string& file) {
  uint64_t bytes = data_offset;
  // Hostile headers: every count within the readers' own limits, every sum checked for overflow.
  auto add = [&](uint64_t n) {
    if (__builtin_add_overflow(bytes, n, &bytes))
      fail(file, "corrupt Transgraph header (table sizes overflow)");
  };
  try {
    const bool shard = h.at("format") == "drrlab transgraph shard";
    for (const json& t : h.at("tables")) {
      const int64_t ns = t.at("ns").get<int64_t>(), nt = t.at("nt").get<int64_t>();
      int64_t values = 0;
      size_t value_bytes = sizeof(float);  // shards hold float32
      if (shard) {
        const auto range = t.at("values").get<std::array<int64_t, 2>>();
        if (range[0] < 0 || range[1] < range[0]) fail(file, "corrupt Transgraph header (value range)");
        values = range[1] - range[0];
      } else {
        TransgraphValueType type = TransgraphValueType::kFloat32;
        if (!parse_transgraph_value_type(t.at("value_type").get<std::string>(), &type))
          fail(file, "unknown Transgraph value type " + t.at("value_type").dump());
        value_bytes = transgraph_value_bytes(type);
        values = t.at("value_count").get<int64_t>();
      }
      constexpr int64_t kInt32Max = 2147483647;
      if (ns < 0 || nt < 0 || ns > kInt32Max || nt > kInt32Max || values < 0 || values > (int64_t{1} << 50))
        fail(file, "corrupt Transgraph header (table sizes)");
      uint64_t records = 0;
      if (__builtin_mul_overflow(static_cast<uint64_t>(ns) * static_cast<uint64_t>(nt), uint64_t{24},
                                 &records))
        fail(file, "corrupt Transgraph header (table sizes overflow)");
      add(records);
      add(static_cast<uint64_t>(values) * value_bytes);
      add((8 - bytes % 8) % 8);
    }
  } catch (const Error&) {
    throw;
  } catch (const std::exception& e) {
    fail(file, std::string("corrupt Transgraph header: ") + e.what());
  }
  add(8);
  return bytes;
}

// Maps a Transgraph file and checks its magic, version, header, size (against the size its header
// describes) and, with verify_checksum, its checksum.
std::shared_ptr<Mapping> map_checked(const std::filesystem::path& path, json* header, size_t* data_offset,
                                     uint32_t* version_out, bool verify_checksum) {
  const std::string file = path.string();
  const int fd = ::open(file.c_str(), O_RDONLY);
  if (fd < 0) fail(file, "cannot open the Transgraph file");
  struct stat sb {};
  if (::fstat(fd, &sb) != 0) {
    ::close(fd);
    fail(file, "cannot stat the Transgraph file");
  }
  auto m = std::make_shared<Mapping>();
  m->size = static_cast<size_t>(sb.st_size);
  if (m->size < 32) {
    ::close(fd);
    fail(file, "not a Transgraph file (too short: " + std::to_string(m->size) + " bytes)");
  }
  m->addr = ::mmap(nullptr, m->size, PROT_READ, MAP_PRIVATE, fd, 0);
  ::close(fd);
  if (m->addr == MAP_FAILED) fail(file, "cannot map the Transgraph file");
  const auto* p = static_cast<const unsigned char*>(m->addr);
  if (std::memcmp(p, kMagic, 8) != 0) fail(file, "not a Transgraph file (bad magic)");
  uint32_t version;
  std::memcpy(&version, p + 8, 4);
  if (version != kTransgraphFileVersion && version != 1)
    fail(file, "Transgraph file version " + std::to_string(version) + ", this build reads versions 1 and " +
                   std::to_string(kTransgraphFileVersion));
  if (version_out) *version_out = version;
  uint64_t header_len;
  std::memcpy(&header_len, p + 16, 8);
  if (header_len > m->size - 32) fail(file, "truncated Transgraph file (header runs past the end)");
  try {
    *header = json::parse(std::string(reinterpret_cast<const char*>(p + 24), header_len));
  } catch (const std::exception& e) {
    fail(file, std::string("corrupt Transgraph header: ") + e.what());
  }
  *data_offset = (24 + header_len + 7) / 8 * 8;
  const std::string format =
      header->is_object() && header->contains("format") && (*header)["format"].is_string()
          ? (*header)["format"].get<std::string>()
          : std::string();
  if (format != kFormat && format != kShardFormat)
    fail(file, "not a Transgraph file (header format \"" + format + "\")");
  const uint64_t expect = file_bytes_by_header(*header, *data_offset, file);
  if (m->size < expect)
    fail(file, "truncated Transgraph file: " + byte_count(m->size) + ", its header describes " +
                   byte_count(expect));
  if (m->size > expect)
    fail(file, "corrupt Transgraph file: " + byte_count(m->size) + ", longer than the " + byte_count(expect) +
                   " its header describes");
  if (verify_checksum) {
    uint64_t stored;
    std::memcpy(&stored, p + m->size - 8, 8);
    if (fnv1a(p, m->size - 8) != stored) fail(file, "corrupt Transgraph file (checksum mismatch)");
  }
  return m;
}

// The ns * nt sub-array records of a table, as stored (int32 k_lo, l_lo, nk, nl, int64 offset).
std::string sub_records(const TransgraphTable& tb) {
  std::string r;
  r.reserve(tb.sub.size() * 24);
  for (const auto& sa : tb.sub) {
    r.append(reinterpret_cast<const char*>(&sa.k_lo), 4);
    r.append(reinterpret_cast<const char*>(&sa.l_lo), 4);
    r.append(reinterpret_cast<const char*>(&sa.nk), 4);
    r.append(reinterpret_cast<const char*>(&sa.nl), 4);
    r.append(reinterpret_cast<const char*>(&sa.offset), 8);
  }
  return r;
}

// The header text completed with each quantised16 table's scale and offset ({scale, offset} per
// table); unchanged when no table is quantised16. A single build and a merge both come here.
std::string with_quantisation(const std::string& header_text, const std::vector<std::array<double, 2>>& q) {
  json h = json::parse(header_text);
  json& tables = h.at("tables");
  DRRLAB_CHECK(tables.size() == q.size(), "one scale and offset per table");
  bool any = false;
  for (size_t t = 0; t < tables.size(); ++t)
    if (tables[t].at("value_type") == "quantised16") {
      tables[t]["value_scale"] = q[t][0];
      tables[t]["value_offset"] = q[t][1];
      any = true;
    }
  return any ? h.dump() : header_text;
}

}  // namespace tg_internal

void write_transgraph(const std::filesystem::path& path, const Transgraph& tg,
                      const std::vector<Imager>& imagers, const Volume& mu) {
  const std::string header = full_header_text(tg, imagers, mu);
  if (tg.shard_count > 0) {
    write_shard(path, tg, header, mu);
    return;
  }
  std::vector<std::array<double, 2>> q;
  for (const auto& tb : tg.tables) {
    if (tb.partial)
      fail(path.string(),
           "cannot write a shard's slice of imager \"" + tb.imager + "\" as a complete Transgraph");
    q.push_back({tb.value_scale, tb.value_offset});
  }
  HashedFileWriter w(path);
  w.head(with_quantisation(header, q));
  for (const auto& tb : tg.tables) {
    const std::string records = sub_records(tb);
    w.put(records.data(), records.size());
    if (tb.value_type == TransgraphValueType::kFloat32)
      w.put(tb.values, static_cast<size_t>(tb.value_count) * sizeof(float));
    else
      w.put(tb.values16, static_cast<size_t>(tb.value_count) * sizeof(uint16_t));
    w.pad8();
  }
  w.commit();
}

nlohmann::json read_transgraph_header(const std::filesystem::path& path, bool verify_checksum) {
  json h;
  size_t off;
  map_checked(path, &h, &off, nullptr, verify_checksum);
  return h;
}

Transgraph read_transgraph(const std::filesystem::path& path) {
  const std::string file = path.string();
  json h;
  size_t off;
  uint32_t version = 0;
  auto m = map_checked(path, &h, &off, &version);
  const auto* base = static_cast<const unsigned char*>(m->addr);
  const size_t end = m->size - 8;
  const std::string format =
      h.is_object() && h.contains("format") && h["format"].is_string() ? h["format"] : "";
  if (format == kShardFormat) {
    const json* sh = h.contains("shard") ? &h["shard"] : nullptr;
    const std::string which = sh && sh->is_object() ? "shard " + sh->value("index", json()).dump() + " of " +
                                                          sh->value("count", json()).dump() + " of "
                                                    : "one shard of ";
    fail(file, "is " + which +
                   "a distributed build, not a complete Transgraph: assemble the shards with "
                   "`drrlab transgraph merge OUT SHARDS...`");
  }
  if (format != kFormat) fail(file, "not a Transgraph file (header format \"" + format + "\")");
  Transgraph tg;
  tg.header = h;
  try {
    const json& st = h.at("settings");
    tg.settings.z_t_mm = st.at("z_t").get<double>();
    tg.settings.integrator = st.at("integrator").get<std::string>();
    tg.settings.value_type = st.at("value_type").get<std::string>();
    tg.settings.pose_range = st.at("pose_range").get<std::vector<std::array<double, 2>>>();
    const json& nominal = st.at("nominal_pose");
    tg.settings.nominal_pose.values = nominal.at("values").get<std::vector<double>>();
    // The parameterization and rotation centre of the range (Renderer::covers_pose).
    tg.settings.nominal_pose.parameterization =
        nominal.value("parameterization", std::string("euler")) == "quaternion"
            ? PoseParameterization::Quaternion
            : PoseParameterization::Euler;
    if (nominal.contains("center")) {
      const auto c = nominal.at("center").get<std::vector<double>>();
      if (c.size() == 3) tg.settings.nominal_pose.center_w_mm = Vec3(c[0], c[1], c[2]);
    }
    tg.settings.layout = st.value("layout", std::string("naive"));
    tg.settings.path_length = st.value("path_length", false);
    for (const json& t : h.at("tables")) {
      TransgraphTable tb;
      tb.imager = t.at("imager").at("name").get<std::string>();
      tb.T_tg_ct.matrix() = json_mat(t.at("T_tg_ct"));
      tb.T_idx_tg.matrix() = json_mat(t.at("T_idx_tg"));
      tb.z_t_mm = t.at("z_t").get<double>();
      tb.s_lo_mm = t.at("s_lo").get<double>();
      tb.t_lo_mm = t.at("t_lo").get<double>();
      tb.ds_mm = t.at("ds").get<double>();
      tb.dc_mm = t.at("dc").get<double>();
      tb.ns = t.at("ns").get<int32_t>();
      tb.nt = t.at("nt").get<int32_t>();
      tb.dims = t.at("dims").get<std::array<int64_t, 3>>();
      tb.value_count = t.at("value_count").get<int64_t>();
      if (version >= 2) {  // version 1: naive, no path length
        const std::string layout = t.at("layout").get<std::string>();
        if (!parse_transgraph_layout(layout, &tb.layout))
          fail(file, "unknown Transgraph layout \"" + layout + "\" of imager \"" + tb.imager +
                         "\" (this build reads offset-major, blocked and naive)");
        tb.path_length = t.at("path_length").get<bool>();
        tb.L_pad = t.at("L_pad").get<double>();
        if (!(tb.L_pad == 0.5 || tb.L_pad == 1.0))
          fail(file, "corrupt Transgraph header (L_pad of imager \"" + tb.imager + "\")");
      }
      const std::string type_name = t.at("value_type").get<std::string>();
      if (!parse_transgraph_value_type(type_name, &tb.value_type) || type_name == "quantized16")
        fail(file, "unknown Transgraph value type \"" + type_name + "\" of imager \"" + tb.imager +
                       "\" (this build reads float32, float16 and quantised16)");
      if (tb.value_type == TransgraphValueType::kQuantised16) {
        tb.value_scale = t.at("value_scale").get<double>();
        tb.value_offset = t.at("value_offset").get<double>();
        if (!(tb.value_scale >= 0) || !std::isfinite(tb.value_scale) || !std::isfinite(tb.value_offset))
          fail(file, "corrupt Transgraph header (quantisation of imager \"" + tb.imager + "\")");
      }
      if (tb.ns < 2 || tb.nt < 2 || tb.value_count < 0 || !(tb.ds_mm > 0) || !(tb.dc_mm > 0))
        fail(file, "corrupt Transgraph header (bad grid)");
      const size_t n_sub = static_cast<size_t>(tb.ns) * static_cast<size_t>(tb.nt);
      if (off + n_sub * 24 > end) fail(file, "truncated Transgraph file (sub-array table)");
      tb.sub.resize(n_sub);
      for (size_t n = 0; n < n_sub; ++n) {
        const unsigned char* r = base + off + 24 * n;
        auto& sa = tb.sub[n];
        std::memcpy(&sa.k_lo, r, 4);
        std::memcpy(&sa.l_lo, r + 4, 4);
        std::memcpy(&sa.nk, r + 8, 4);
        std::memcpy(&sa.nl, r + 12, 4);
        std::memcpy(&sa.offset, r + 16, 8);
        if (sa.nk < 0 || sa.nl < 0 || sa.offset < 0 ||
            sa.offset + static_cast<int64_t>(sa.nk) * sa.nl > tb.value_count)
          fail(file, "corrupt Transgraph sub-array table (entry " + std::to_string(n) + ")");
      }
      off += n_sub * 24;
      if (tb.layout == TransgraphLayout::kOffsetMajor) index_offset_major(tb, file);
      const size_t value_bytes = static_cast<size_t>(tb.value_count) * transgraph_value_bytes(tb.value_type);
      if (off + value_bytes > end) fail(file, "truncated Transgraph file (values)");
      if (tb.value_type == TransgraphValueType::kFloat32)  // mapped in place (offsets are 8-aligned)
        tb.values = reinterpret_cast<const float*>(base + off);
      else
        tb.values16 = reinterpret_cast<const uint16_t*>(base + off);
      place_on_huge_pages(tb);
      if (tb.huge_values) {  // the mapping's copy of the values leaves this process's resident set
        const uintptr_t page = static_cast<uintptr_t>(::sysconf(_SC_PAGESIZE));
        const uintptr_t lo = (reinterpret_cast<uintptr_t>(base + off) + page - 1) & ~(page - 1);
        const uintptr_t hi = reinterpret_cast<uintptr_t>(base + off + value_bytes) & ~(page - 1);
        if (hi > lo) (void)::madvise(reinterpret_cast<void*>(lo), hi - lo, MADV_DONTNEED);
      }
      off = (off + value_bytes + 7) / 8 * 8;
      tg.tables.push_back(std::move(tb));
    }
  } catch (const Error&) {
    throw;
  } catch (const std::exception& e) {
    fail(file, std::string("corrupt Transgraph header: ") + e.what());
  }
  if (off != end) fail(file, "corrupt Transgraph file (size does not match its header)");
  tg.mapping = m;
  return tg;
}

void check_transgraph_matches(const Transgraph& tg, const std::filesystem::path& file,
                              const std::vector<Imager>& imagers, const Volume& mu) {
  const std::string f = file.string();
  if (!tg.header.contains("volume") || !close_json(tg.header.at("volume"), volume_json(mu)))
    fail(f, "the Transgraph was built for another volume geometry than the scene's");
  for (const auto& im : imagers) {
    const json* found = nullptr;
    for (const json& t : tg.header.at("tables"))
      if (t.at("imager").at("name") == im.name) found = &t.at("imager");
    if (!found) fail(f, "the Transgraph has no table for imager \"" + im.name + "\"");
    if (!close_json(*found, imager_json(im)))
      fail(f, "the Transgraph was built for another geometry of imager \"" + im.name + "\" than the scene's");
  }
}

}  // namespace drrlab
