// Tests of the Transgraph file and its shards (reference/transgraph/file.cpp, shards.cpp): round trips,
// bad, truncated and corrupt files, distributed builds and their merge (byte-identical to a single build,
// also at 23 MB for every value type and layout: label slow).
#include "tests/transgraph_fixtures.h"

namespace drrlab {
namespace {

using namespace transgraph_fixtures;

TEST(TransgraphFile, RoundTripIsBitIdenticalAndRendersTheSame) {
  Fixture& f = Fixture::get();
  const auto path = test::scratch_dir() / "tg.drrtg";
  write_transgraph(path, f.tg, {f.imager}, f.mu);
  const Transgraph loaded = read_transgraph(path);
  ASSERT_EQ(loaded.tables.size(), 1u);
  const auto& a = loaded.tables[0];
  const auto& b = f.tg.tables[0];
  ASSERT_EQ(a.value_count, b.value_count);
  EXPECT_EQ(0, std::memcmp(a.values, b.values, size_t(a.value_count) * sizeof(float)));
  EXPECT_NO_THROW(check_transgraph_matches(loaded, path, {f.imager}, f.mu));
  std::mt19937_64 rng(9);
  const Pose pose = random_pose(rng);
  RenderRequest req;
  req.derivatives = true;
  EXPECT_EQ(TransgraphRenderer(loaded).render(f.imager, pose, req).channels,
            TransgraphRenderer(f.tg).render(f.imager, pose, req).channels);
}

TEST(TransgraphFile, BadFilesAreRefusedNamingTheFile) {
  Fixture& f = Fixture::get();
  const auto dir = test::scratch_dir();
  const auto good = dir / "good.drrtg";
  write_transgraph(good, f.tg, {f.imager}, f.mu);
  const std::string bytes = test::read_text(good);
  auto expect_refused = [&](const std::string& name, const std::string& content, const std::string& needle) {
    const auto p = dir / name;
    test::write_text(p, content);
    try {
      read_transgraph(p);
      ADD_FAILURE() << name << " accepted";
    } catch (const Error& e) {
      const std::string msg = e.what();
      EXPECT_NE(msg.find(p.string()), std::string::npos) << msg;
      EXPECT_NE(msg.find(needle), std::string::npos) << msg;
      EXPECT_EQ(msg.find('\n'), std::string::npos) << msg;
    }
  };
  expect_refused("empty.drrtg", "", "too short");
  expect_refused("magic.drrtg", "NOTATGXX" + bytes.substr(8), "bad magic");
  std::string v = bytes;
  v[8] = 9;
  expect_refused("version.drrtg", v, "version 9");
  expect_refused("truncated.drrtg", bytes.substr(0, bytes.size() / 2), "");
  std::string flipped = bytes;
  flipped[bytes.size() / 2] ^= 0x40;
  expect_refused("flipped.drrtg", flipped, "checksum");
  std::string hdr = bytes;
  hdr[30] ^= 0x01;
  expect_refused("header.drrtg", hdr, "checksum");
  EXPECT_THROW(read_transgraph(dir / "missing.drrtg"), Error);
  // Geometry mismatch with the scene.
  const Transgraph loaded = read_transgraph(good);
  Imager moved = f.imager;
  moved.source_w_mm.x() += 1;
  EXPECT_THROW(check_transgraph_matches(loaded, good, {moved}, f.mu), Error);
  Imager other = f.imager;
  other.name = "lat";
  EXPECT_THROW(check_transgraph_matches(loaded, good, {other}, f.mu), Error);
  Volume mu2 = f.mu;
  mu2.spacing_mm.x() *= 1.01;
  EXPECT_THROW(check_transgraph_matches(loaded, good, {f.imager}, mu2), Error);
}

TEST(TransgraphShards, RowsSplitIntoContiguousNearlyEqualParts) {
  for (int32_t nt : {2, 7, 22, 100})
    for (int32_t count : {1, 2, 3, 5, 30, 150}) {
      int32_t next = 0, smallest = nt, largest = 0;
      for (int32_t i = 0; i < count; ++i) {
        const auto r = transgraph_shard_rows(nt, i, count);
        EXPECT_EQ(r[0], next);
        EXPECT_LE(r[0], r[1]);
        next = r[1];
        smallest = std::min(smallest, r[1] - r[0]);
        largest = std::max(largest, r[1] - r[0]);
      }
      EXPECT_EQ(next, nt);
      EXPECT_LE(largest - smallest, 1) << nt << " rows in " << count;
    }
  EXPECT_EQ(parse_transgraph_shard("0/1"), (std::array<int32_t, 2>{0, 1}));
  EXPECT_EQ(parse_transgraph_shard("7/12"), (std::array<int32_t, 2>{7, 12}));
  for (const char* bad : {"", "3", "3/3", "1/0", "-1/2", "a/b", "1/2/3", "1 /2", "/2", "1/", "99999999999/1"})
    expect_error([&] { parse_transgraph_shard(bad); }, {"--shard", "I/N"});
}

TEST(TransgraphShards, MergedShardsAreByteIdenticalToASingleBuild) {
  const ShardScene sc;
  const auto dir = test::scratch_dir();
  const Transgraph single = sc.build();
  const auto single_file = dir / "single.tg";
  write_transgraph(single_file, single, sc.imagers, sc.mu);
  const std::string single_bytes = test::read_text(single_file);
  const int32_t nt = single.tables[0].nt;
  ASSERT_GT(nt, 3);
  std::mt19937_64 rng(42);
  for (const int32_t count : {1, 3, nt + 3}) {  // nt + 3: more shards than C0 rows (some empty)
    SCOPED_TRACE("N = " + std::to_string(count));
    auto files = sc.write_shards(dir, count, "n" + std::to_string(count) + "_");
    // A shard holds its slice only (C0 rows in naive order: the default layout offset-major is
    // re-ordered by the merge), and its memory is that of the slice.
    const Transgraph s1 = sc.build(count - 1, count);
    for (size_t t = 0; t < s1.tables.size(); ++t) {
      const auto& tb = s1.tables[t];
      const TransgraphTable naive = relayout_transgraph(single.tables[t], TransgraphLayout::kNaive);
      EXPECT_TRUE(tb.partial);
      EXPECT_EQ(tb.value_count, single.tables[t].value_count);
      EXPECT_EQ(int64_t(tb.owned_values.size()), tb.value_hi - tb.value_lo);
      EXPECT_EQ(0, std::memcmp(tb.values, naive.values + tb.value_lo,
                               size_t(tb.value_hi - tb.value_lo) * sizeof(float)));
    }
    std::shuffle(files.begin(), files.end(), rng);
    const auto merged = dir / ("merged" + std::to_string(count) + ".tg");
    EXPECT_EQ(merge_transgraph_shards(merged, files), count);
    const std::string merged_bytes = test::read_text(merged);
    ASSERT_EQ(merged_bytes.size(), single_bytes.size());
    EXPECT_TRUE(merged_bytes == single_bytes) << "merged file differs from the single-machine build";
    // It is a normal Transgraph file: loads, matches the scene and renders like the single build.
    const Transgraph loaded = read_transgraph(merged);
    EXPECT_NO_THROW(check_transgraph_matches(loaded, merged, sc.imagers, sc.mu));
    expect_renders_like(loaded, single, sc.imagers);
  }
  // No temporary files left beside the outputs.
  for (const auto& e : std::filesystem::directory_iterator(dir))
    EXPECT_EQ(e.path().string().find(".tmp"), std::string::npos) << e.path();
}

// Issue 10's data loss: tables of 8 MiB and more are moved onto huge pages, and the merge wrote
// the emptied vector of the re-laid-out table (0 values) instead of the table. Tables here are
// ~11 MiB each (23 MB as float32), above that size, for every value type and layout, in 2 and 3
// shards given out of order; the merge must be byte-identical to the single-machine build.
class TransgraphShardsLarge : public ::testing::TestWithParam<std::tuple<std::string, std::string>> {};

TEST_P(TransgraphShardsLarge, MergesAreByteIdenticalToASingleBuild) {
  const auto& [value_type, layout] = GetParam();
  const ShardScene sc;
  TransgraphSettings st = sc.settings;
  st.c0_spacing_mm = 1.0;
  st.c1_spacing_mm = 0.005;
  st.value_type = value_type;
  st.layout = layout;
  const auto dir = test::scratch_dir();
  const auto single_file = dir / "single.tg";
  {
    const Transgraph single = sc.build(0, 0, &st);
    for (const auto& tb : single.tables)
      EXPECT_GT(tb.value_count * int64_t(sizeof(float)), int64_t{8} << 20) << "table below the failing size";
    write_transgraph(single_file, single, sc.imagers, sc.mu);
  }
  const std::string single_bytes = test::read_text(single_file);
  EXPECT_GT(single_bytes.size(), size_t{11} << 20);
  for (const int32_t count : {2, 3}) {
    SCOPED_TRACE("N = " + std::to_string(count));
    auto files = sc.write_shards(dir, count, "n" + std::to_string(count) + "_", &st);
    std::reverse(files.begin(), files.end());
    const auto merged = dir / ("merged" + std::to_string(count) + ".tg");
    EXPECT_EQ(merge_transgraph_shards(merged, files), count);
    const std::string merged_bytes = test::read_text(merged);
    ASSERT_EQ(merged_bytes.size(), single_bytes.size());
    EXPECT_TRUE(merged_bytes == single_bytes) << "merged file differs from the single-machine build";
    EXPECT_NO_THROW(read_transgraph(merged));
  }
}

INSTANTIATE_TEST_SUITE_P(EveryValueTypeAndLayout, TransgraphShardsLarge,
                         ::testing::Combine(::testing::Values("float32", "float16", "quantised16"),
                                            ::testing::Values("offset-major", "blocked", "naive")),
                         [](const auto& info) {
                           std::string name = std::get<0>(info.param) + "_" + std::get<1>(info.param);
                           for (char& c : name)
                             if (c == '-') c = '_';
                           return name;
                         });

// A truncated or altered file is reported as such by the header check (`transgraph info`): the
// size against the header's, and the checksum with verify_checksum.
// Stiff case: a hostile header whose sizes would overflow the size computation (ns * nt past
// 2^64, a negative value range) is refused as corrupt, not accepted as matching some file size.
TEST(TransgraphFile, HeadersWhoseSizesOverflowAreRefused) {
  const ShardScene sc;
  const auto dir = test::scratch_dir();
  const auto good = dir / "good.tg";
  write_transgraph(good, sc.build(), sc.imagers, sc.mu);
  const std::string bytes = test::read_text(good);
  uint64_t len = 0;
  std::memcpy(&len, bytes.data() + 16, 8);
  const size_t data_at = (24 + len + 7) / 8 * 8;
  // The same file with its header replaced (magic, version, new length, header, padding, rest).
  auto with_header = [&](const nlohmann::json& h, const std::string& name) {
    const std::string text = h.dump();
    std::string out = bytes.substr(0, 16);
    const uint64_t n = text.size();
    out.append(reinterpret_cast<const char*>(&n), 8);
    out += text;
    out.append((8 - out.size() % 8) % 8, '\0');
    out += bytes.substr(data_at);
    test::write_text(dir / name, out);
    return dir / name;
  };
  const nlohmann::json h = read_transgraph_header(good, false);
  for (const auto& [field, value] :
       std::vector<std::pair<std::string, nlohmann::json>>{{"ns", int64_t{1} << 32},
                                                           {"nt", int64_t{1} << 40},
                                                           {"ns", -3},
                                                           {"value_count", int64_t{1} << 60}}) {
    nlohmann::json bad = h;
    bad["tables"][0][field] = value;
    const auto file = with_header(bad, "bad.tg");
    expect_error([&] { read_transgraph_header(file, false); }, {file.string(), "corrupt Transgraph header"});
  }
  // Many tables whose sizes add past 2^64.
  nlohmann::json many = h;
  for (int n = 0; n < 40; ++n) {
    nlohmann::json t = h["tables"][0];
    t["ns"] = 2147483647;
    t["nt"] = 2147483647;
    many["tables"].push_back(t);
  }
  const auto file = with_header(many, "many.tg");
  expect_error([&] { read_transgraph_header(file, false); }, {file.string(), "overflow"});
}

TEST(TransgraphFile, TruncatedAndCorruptFilesAreReportedAsSuch) {
  const ShardScene sc;
  const auto dir = test::scratch_dir();
  const auto full = dir / "full.tg";
  write_transgraph(full, sc.build(), sc.imagers, sc.mu);
  const auto shards = sc.write_shards(dir, 2);
  for (const auto& good : {full, shards[0]}) {
    SCOPED_TRACE(good.string());
    const std::string bytes = test::read_text(good);
    EXPECT_NO_THROW(read_transgraph_header(good, false));
    EXPECT_NO_THROW(read_transgraph_header(good, true));
    // Cut anywhere after the header (the merge bug cut after the sub-array records).
    for (const size_t keep : {bytes.size() - 1, bytes.size() / 2, bytes.size() / 10}) {
      const auto cut = dir / "cut.tg";
      test::write_text(cut, bytes.substr(0, keep));
      expect_error([&] { read_transgraph_header(cut, false); },
                   {cut.string(), "truncated Transgraph file", std::to_string(keep) + " bytes",
                    "its header describes " + std::to_string(bytes.size()) + " bytes"});
    }
    const auto longer = dir / "longer.tg";
    test::write_text(longer, bytes + std::string(8, '\0'));
    expect_error([&] { read_transgraph_header(longer, false); }, {longer.string(), "longer than"});
    // One byte changed inside the values: the size is right, the checksum is not.
    std::string flipped = bytes;
    flipped[bytes.size() - 100] ^= 0x10;
    const auto bad = dir / "flipped.tg";
    test::write_text(bad, flipped);
    EXPECT_NO_THROW(read_transgraph_header(bad, false));
    expect_error([&] { read_transgraph_header(bad, true); }, {bad.string(), "checksum mismatch"});
  }
}

TEST(TransgraphShards, BadShardSetsAreRefusedNamingTheFile) {
  const ShardScene sc;
  const auto dir = test::scratch_dir();
  const auto files = sc.write_shards(dir, 3);
  const auto out = dir / "out.tg";
  auto refused = [&](const std::vector<std::filesystem::path>& shards,
                     const std::vector<std::string>& needles) {
    expect_error([&] { merge_transgraph_shards(out, shards); }, needles);
    EXPECT_FALSE(std::filesystem::exists(out));
  };
  // Missing: names the missing shard and the files given.
  refused({files[2], files[0]}, {out.string(), "shard 1 of 3 missing", files[0].string(), files[2].string()});
  refused({files[1]}, {"shards 0, 2 of 3 missing"});
  // Duplicate (also under another name): names the shard and both files.
  const auto copy = dir / "copy_of_1.tgs";
  std::filesystem::copy_file(files[1], copy);
  refused({files[0], files[1], copy, files[2]},
          {"shard 1 of 3 is given twice", files[1].string(), copy.string()});
  refused({}, {"no shard files"});
  // Wrong N: a shard of a 4-way split of the same build.
  const auto four = sc.write_shards(dir, 4, "four");
  refused({files[0], files[1], four[2]}, {four[2].string(), "shard 2 of 4", "4 shards", "into 3"});
  // Another build: other settings, and the same geometry with other voxel values.
  TransgraphSettings other = sc.settings;
  other.z_t_mm = 2.0;
  const auto z2 = sc.write_shards(dir, 3, "z2_", &other);
  refused({files[0], z2[1], files[2]}, {z2[1].string(), "another build"});
  TransgraphSettings range = sc.settings;
  range.pose_range[0] = {-3, 3};
  const auto r3 = sc.write_shards(dir, 3, "range_", &range);
  refused({r3[0], files[1], files[2]}, {"another build"});
  Volume mu2 = sc.mu;
  mu2.data[mu2.data.size() / 2] += 0.5f;
  const auto v2 = sc.write_shards(dir, 3, "mu2_", nullptr, &mu2);
  refused({files[0], files[1], v2[2]}, {v2[2].string(), "another build"});
  // Corrupt and truncated shards.
  const std::string bytes = test::read_text(files[1]);
  std::string flipped = bytes;
  flipped[bytes.size() - 100] ^= 0x10;
  const auto bad = dir / "flipped.tgs";
  test::write_text(bad, flipped);
  refused({files[0], bad, files[2]}, {bad.string(), "checksum"});
  const auto cut = dir / "cut.tgs";
  test::write_text(cut, bytes.substr(0, bytes.size() - 16));
  refused({files[0], cut, files[2]}, {cut.string()});
  std::string v = bytes;
  v[8] = 9;
  const auto ver = dir / "version.tgs";
  test::write_text(ver, v);
  refused({files[0], ver, files[2]}, {ver.string(), "version 9"});
  refused({files[0], dir / "nonexistent.tgs", files[2]}, {(dir / "nonexistent.tgs").string()});
  // A complete Transgraph is not a shard.
  const auto full = dir / "full.tg";
  write_transgraph(full, sc.build(), sc.imagers, sc.mu);
  refused({full}, {full.string(), "not a Transgraph shard"});
  // The output must not be one of the shards.
  expect_error([&] { merge_transgraph_shards(files[0], files); }, {"one of the shard files"});
  // The good set still merges.
  EXPECT_EQ(merge_transgraph_shards(out, {files[1], files[2], files[0]}), 3);
}

TEST(TransgraphShards, AShardCannotBeLoadedOrRendered) {
  const ShardScene sc;
  const auto dir = test::scratch_dir();
  const Transgraph shard = sc.build(1, 3);
  const auto file = dir / "s1.tgs";
  write_transgraph(file, shard, sc.imagers, sc.mu);
  expect_error([&] { read_transgraph(file); }, {file.string(), "shard 1 of 3", "transgraph merge"});
  // `info` still describes it.
  const auto h = read_transgraph_header(file);
  EXPECT_EQ(h.at("format"), "drrlab transgraph shard");
  EXPECT_EQ(h.at("shard").at("index"), 1);
  EXPECT_EQ(h.at("shard").at("count"), 3);
  // In memory: the renderer refuses it.
  RenderRequest req;
  expect_error([&] { TransgraphRenderer(shard).render(sc.imagers[0], Pose{}, req); }, {"shard", "merge"});
  expect_error(
      [&] { TransgraphRenderer(sc.build()).render_table(shard.tables[0], sc.imagers[0], Pose{}, req); },
      {"shard"});
  // Bad shard options.
  expect_error([&] { sc.build(3, 3); }, {"shard"});
  expect_error([&] { sc.build(-1, 2); }, {"shard"});
}
}  // namespace
}  // namespace drrlab
