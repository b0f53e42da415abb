// drrlab: Transgraph shard files (header "Shard files"): writing a shard, reading and checking one,
// and merging the shards of a distributed build into the complete file.
#include <cstring>
#include <filesystem>
#include <string>
#include <string_view>
#include <vector>

#include "core/error.h"
#include "core/hash.h"
#include "drrlab/version.h"
#include "reference/transgraph/internal.h"
#include "reference/transgraph/transgraph.h"

namespace drrlab {

using nlohmann::json;
using tg_internal::encode16;
using tg_internal::HashedFileWriter;
using tg_internal::kFormat;
using tg_internal::kShardFormat;
using tg_internal::map_checked;
using tg_internal::Mapping;
using tg_internal::QuantRange;
using tg_internal::sub_records;
using tg_internal::with_quantisation;

namespace {

// Writes n float32 values (unaligned bytes allowed) converted to `type`, in chunks.
void put_values(HashedFileWriter& w, TransgraphValueType type, const unsigned char* p, size_t n, double scale,
                double offset) {
  if (type == TransgraphValueType::kFloat32) {
    w.put(p, n * sizeof(float));
    return;
  }
  constexpr size_t kChunk = 1 << 16;
  std::vector<float> in(std::min(n, kChunk));
  std::vector<uint16_t> out(in.size());
  for (size_t i = 0; i < n; i += kChunk) {
    const size_t m = std::min(kChunk, n - i);
    std::memcpy(in.data(), p + i * sizeof(float), m * sizeof(float));
    encode16(type, in.data(), m, scale, offset, out.data());
    w.put(out.data(), m * sizeof(uint16_t));
  }
}

// Shard fingerprint (header "Shard files").
uint64_t shard_fingerprint(const std::string& header_text, const std::vector<std::string_view>& records,
                           uint64_t volume_data_hash) {
  uint64_t h = fnv1a(reinterpret_cast<const unsigned char*>(header_text.data()), header_text.size());
  for (const auto& r : records) h = fnv1a(reinterpret_cast<const unsigned char*>(r.data()), r.size(), h);
  return fnv1a(reinterpret_cast<const unsigned char*>(&volume_data_hash), 8, h);
}

}  // namespace

namespace tg_internal {

void write_shard(const std::filesystem::path& path, const Transgraph& tg, const std::string& header_text,
                 const Volume& mu) {
  const uint64_t vol_hash =
      fnv1a(reinterpret_cast<const unsigned char*>(mu.data.data()), mu.data.size() * sizeof(float));
  std::vector<std::string> records;
  for (const auto& tb : tg.tables) {
    DRRLAB_CHECK(tb.partial, "a shard Transgraph with a complete table");
    records.push_back(sub_records(tb));
  }
  const uint64_t fp = shard_fingerprint(header_text, {records.begin(), records.end()}, vol_hash);
  json h;
  h["format"] = kShardFormat;
  h["drrlab_version"] = kVersion;
  h["shard"] = {{"index", tg.shard_index}, {"count", tg.shard_count}, {"fingerprint", hex64(fp)}};
  h["volume_data_fnv1a"] = hex64(vol_hash);
  h["transgraph_header"] = header_text;
  h["tables"] = json::array();
  for (const auto& tb : tg.tables)
    h["tables"].push_back({{"imager", tb.imager},
                           {"ns", tb.ns},
                           {"nt", tb.nt},
                           {"value_count", tb.value_count},
                           {"layout", to_string(tb.layout)},
                           {"path_length", tb.path_length},
                           {"L_pad", tb.L_pad},
                           {"rows", {tb.row_lo, tb.row_hi}},
                           {"values", {tb.value_lo, tb.value_hi}}});
  HashedFileWriter w(path);
  w.head(h.dump());
  for (size_t t = 0; t < tg.tables.size(); ++t) {
    const auto& tb = tg.tables[t];
    w.put(records[t].data(), records[t].size());
    w.put(tb.values, static_cast<size_t>(tb.value_hi - tb.value_lo) * sizeof(float));
    w.pad8();
  }
  w.commit();
}

}  // namespace tg_internal

namespace {

// One shard file, mapped and checked (header "Shard files").
struct ShardFile {
  std::string file;
  std::shared_ptr<Mapping> mapping;
  int32_t index = 0, count = 0;
  std::string fingerprint, header_text;
  struct Table {
    const unsigned char* records = nullptr;
    size_t records_bytes = 0;
    const unsigned char* values = nullptr;
    size_t values_bytes = 0;
  };
  std::vector<Table> tables;
};

ShardFile read_shard(const std::filesystem::path& path) {
  ShardFile sf;
  sf.file = path.string();
  const std::string& file = sf.file;
  json h;
  size_t off;
  uint32_t version = 0;
  sf.mapping = map_checked(path, &h, &off, &version);
  if (version != kTransgraphFileVersion)
    fail(file, "Transgraph shard file version " + std::to_string(version) + ", this build merges version " +
                   std::to_string(kTransgraphFileVersion) + " shards only (rebuild the shards)");
  const auto* base = static_cast<const unsigned char*>(sf.mapping->addr);
  const size_t end = sf.mapping->size - 8;
  const std::string format =
      h.is_object() && h.contains("format") && h["format"].is_string() ? h["format"] : "";
  if (format == kFormat)
    fail(file, "not a Transgraph shard but a complete Transgraph file (nothing to merge)");
  if (format != kShardFormat) fail(file, "not a Transgraph shard file (header format \"" + format + "\")");
  std::vector<std::string_view> records;
  try {
    sf.index = h.at("shard").at("index").get<int32_t>();
    sf.count = h.at("shard").at("count").get<int32_t>();
    sf.fingerprint = h.at("shard").at("fingerprint").get<std::string>();
    sf.header_text = h.at("transgraph_header").get<std::string>();
    const uint64_t vol_hash = std::stoull(h.at("volume_data_fnv1a").get<std::string>(), nullptr, 16);
    if (sf.count < 1 || sf.index < 0 || sf.index >= sf.count)
      fail(file, "corrupt Transgraph shard header (shard " + std::to_string(sf.index) + " of " +
                     std::to_string(sf.count) + ")");
    const json full = json::parse(sf.header_text);
    if (full.at("format") != kFormat) fail(file, "corrupt Transgraph shard header (bad complete header)");
    const json& tables = h.at("tables");
    if (tables.size() != full.at("tables").size())
      fail(file, "corrupt Transgraph shard header (table count)");
    for (size_t t = 0; t < tables.size(); ++t) {
      const json& st = tables[t];
      const json& ft = full.at("tables")[t];
      const int32_t ns = ft.at("ns").get<int32_t>(), nt = ft.at("nt").get<int32_t>();
      const int64_t value_count = ft.at("value_count").get<int64_t>();
      if (ns < 2 || nt < 2 || value_count < 0 || st.at("ns") != ns || st.at("nt") != nt ||
          st.at("value_count") != value_count)
        fail(file, "corrupt Transgraph shard header (grid of table " + std::to_string(t) + ")");
      const auto rows = st.at("rows").get<std::array<int32_t, 2>>();
      const auto vals = st.at("values").get<std::array<int64_t, 2>>();
      if (rows != transgraph_shard_rows(nt, sf.index, sf.count))
        fail(file, "corrupt Transgraph shard header (rows of table " + std::to_string(t) +
                       " are not those of shard " + std::to_string(sf.index) + " of " +
                       std::to_string(sf.count) + ")");
      const size_t n_sub = static_cast<size_t>(ns) * static_cast<size_t>(nt);
      if (off + n_sub * 24 > end) fail(file, "truncated Transgraph shard (sub-array table)");
      ShardFile::Table tb;
      tb.records = base + off;
      tb.records_bytes = n_sub * 24;
      // Offsets must be the running sum of the sub-array sizes, ending at value_count.
      int64_t expect = 0, lo = -1, hi = -1;
      for (size_t n = 0; n < n_sub; ++n) {
        int32_t nk, nl;
        int64_t offset;
        std::memcpy(&nk, tb.records + 24 * n + 8, 4);
        std::memcpy(&nl, tb.records + 24 * n + 12, 4);
        std::memcpy(&offset, tb.records + 24 * n + 16, 8);
        if (nk < 0 || nl < 0 || offset != expect)
          fail(file, "corrupt Transgraph shard sub-array table (entry " + std::to_string(n) + ")");
        if (n == static_cast<size_t>(rows[0]) * ns) lo = offset;
        if (n == static_cast<size_t>(rows[1]) * ns) hi = offset;
        expect += static_cast<int64_t>(nk) * nl;
      }
      if (expect != value_count) fail(file, "corrupt Transgraph shard sub-array table (value count)");
      if (lo < 0) lo = value_count;
      if (hi < 0) hi = value_count;
      if (vals[0] != lo || vals[1] != hi) fail(file, "corrupt Transgraph shard header (value range)");
      off += tb.records_bytes;
      tb.values = base + off;
      tb.values_bytes = static_cast<size_t>(hi - lo) * sizeof(float);
      if (off + tb.values_bytes > end) fail(file, "truncated Transgraph shard (values)");
      off = (off + tb.values_bytes + 7) / 8 * 8;
      records.emplace_back(reinterpret_cast<const char*>(tb.records), tb.records_bytes);
      sf.tables.push_back(tb);
    }
    if (off != end) fail(file, "corrupt Transgraph shard (size does not match its header)");
    if (hex64(shard_fingerprint(sf.header_text, records, vol_hash)) != sf.fingerprint)
      fail(file, "corrupt Transgraph shard (its fingerprint does not match its contents)");
  } catch (const Error&) {
    throw;
  } catch (const std::exception& e) {
    fail(file, std::string("corrupt Transgraph shard header: ") + e.what());
  }
  return sf;
}

std::string shard_name(const ShardFile& s) {
  return "shard " + std::to_string(s.index) + " of " + std::to_string(s.count) + " (" + s.file + ")";
}

}  // namespace

int32_t merge_transgraph_shards(const std::filesystem::path& out,
                                const std::vector<std::filesystem::path>& shards) {
  const std::string out_file = out.string();
  if (shards.empty()) fail(out_file, "transgraph merge: no shard files given");
  std::vector<ShardFile> sf;
  for (const auto& p : shards) {
    std::error_code ec;
    if (std::filesystem::exists(out, ec) && std::filesystem::equivalent(out, p, ec))
      fail(out_file, "transgraph merge: the output is one of the shard files");
    sf.push_back(read_shard(p));
  }
  const ShardFile& first = sf[0];
  const int32_t N = first.count;
  std::vector<int> by_index(static_cast<size_t>(N), -1);
  for (size_t n = 0; n < sf.size(); ++n) {
    const ShardFile& s = sf[n];
    if (s.fingerprint != first.fingerprint)
      fail(s.file, shard_name(s) + " belongs to another build than " + shard_name(first) +
                       " (different scene, settings or drrlab version: fingerprint " + s.fingerprint +
                       " vs " + first.fingerprint + ")");
    if (s.count != N)
      fail(s.file, shard_name(s) + " is from a build into " + std::to_string(s.count) + " shards, but " +
                       shard_name(first) + " into " + std::to_string(N));
    int& slot = by_index[static_cast<size_t>(s.index)];
    if (slot >= 0)
      fail(s.file, "shard " + std::to_string(s.index) + " of " + std::to_string(N) +
                       " is given twice: " + sf[static_cast<size_t>(slot)].file + " and " + s.file);
    slot = static_cast<int>(n);
  }
  std::string missing;
  for (int32_t i = 0; i < N; ++i)
    if (by_index[static_cast<size_t>(i)] < 0) missing += (missing.empty() ? "" : ", ") + std::to_string(i);
  if (!missing.empty()) {
    std::string given;
    for (const auto& s : sf) given += (given.empty() ? "" : ", ") + s.file + " = " + std::to_string(s.index);
    fail(out_file, "transgraph merge: shard" +
                       std::string(missing.find(',') == std::string::npos ? " " : "s ") + missing + " of " +
                       std::to_string(N) + " missing (given: " + given + ")");
  }
  // Value types (the shards hold float32); quantised16: the scale and offset from the whole table.
  const json full = json::parse(first.header_text);
  std::vector<TransgraphValueType> types;
  std::vector<std::array<double, 2>> q;
  for (size_t t = 0; t < first.tables.size(); ++t) {
    const std::string name = full.at("tables").at(t).at("value_type").get<std::string>();
    TransgraphValueType type;
    if (!parse_transgraph_value_type(name, &type))
      fail(first.file, shard_name(first) + ": unknown Transgraph value type \"" + name + "\"");
    types.push_back(type);
    QuantRange range;
    if (type == TransgraphValueType::kQuantised16)
      for (const ShardFile& s : sf) {
        const ShardFile::Table& part = s.tables[t];
        std::vector<float> v(part.values_bytes / sizeof(float));
        if (!v.empty()) std::memcpy(v.data(), part.values, v.size() * sizeof(float));
        range.add(v.data(), v.size());
      }
    q.push_back({range.scale(), range.offset()});
  }
  HashedFileWriter w(out);
  w.head(with_quantisation(first.header_text, q));
  for (size_t t = 0; t < first.tables.size(); ++t) {
    w.put(first.tables[t].records, first.tables[t].records_bytes);
    const json& ft = full.at("tables").at(t);
    if (ft.value("layout", std::string()) == "offset-major") {
      // The shards hold C0 rows in naive order: the whole table, re-ordered (header "Value layouts").
      TransgraphTable tb;
      tb.ns = ft.at("ns").get<int32_t>();
      tb.nt = ft.at("nt").get<int32_t>();
      tb.value_count = ft.at("value_count").get<int64_t>();
      tb.sub.resize(static_cast<size_t>(tb.ns) * static_cast<size_t>(tb.nt));
      if (first.tables[t].records_bytes != tb.sub.size() * 24)
        fail(first.file, shard_name(first) + ": sub-array table size does not match its header");
      for (size_t n = 0; n < tb.sub.size(); ++n) {
        const unsigned char* r = first.tables[t].records + 24 * n;
        std::memcpy(&tb.sub[n].k_lo, r, 4);
        std::memcpy(&tb.sub[n].l_lo, r + 4, 4);
        std::memcpy(&tb.sub[n].nk, r + 8, 4);
        std::memcpy(&tb.sub[n].nl, r + 12, 4);
        std::memcpy(&tb.sub[n].offset, r + 16, 8);
      }
      tb.owned_values.reserve(static_cast<size_t>(tb.value_count));
      for (int32_t i = 0; i < N; ++i) {
        const ShardFile::Table& part = sf[static_cast<size_t>(by_index[static_cast<size_t>(i)])].tables[t];
        const size_t at = tb.owned_values.size(), n = part.values_bytes / sizeof(float);
        tb.owned_values.resize(at + n);
        if (n) std::memcpy(tb.owned_values.data() + at, part.values, n * sizeof(float));
      }
      if (static_cast<int64_t>(tb.owned_values.size()) != tb.value_count)
        fail(out_file, "transgraph merge: the shards' values do not add up to the table's");
      tb.values = tb.owned_values.data();
      // om.values, not om.owned_values: a table of 8 MiB or more is moved onto huge pages
      // (place_on_huge_pages) and its owned vector is emptied.
      const TransgraphTable om = relayout_transgraph(tb, TransgraphLayout::kOffsetMajor);
      put_values(w, types[t], reinterpret_cast<const unsigned char*>(om.values),
                 static_cast<size_t>(om.value_count), q[t][0], q[t][1]);
    } else {
      for (int32_t i = 0; i < N; ++i) {
        const ShardFile::Table& part = sf[static_cast<size_t>(by_index[static_cast<size_t>(i)])].tables[t];
        put_values(w, types[t], part.values, part.values_bytes / sizeof(float), q[t][0], q[t][1]);
      }
    }
    w.pad8();
  }
  w.commit();
  return N;
}

}  // namespace drrlab
