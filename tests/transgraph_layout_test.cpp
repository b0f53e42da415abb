// Tests of the Transgraph value types and layouts (reference/transgraph/layout.cpp): binary16 and
// quantised16 values, the naive, blocked and offset-major layouts, version-1 files.
#include "tests/transgraph_fixtures.h"

namespace drrlab {
namespace {

using namespace transgraph_fixtures;

// Value types: float16 and quantised16

TEST(TransgraphValueTypes, HalfConversionRoundTripsEveryFiniteHalfAndRoundsToNearestEven) {
  int finite = 0;
  for (uint32_t h = 0; h < 65536; ++h) {
    const float f = half_to_float(uint16_t(h));
    if ((h & 0x7c00u) == 0x7c00u) {  // inf / NaN
      if ((h & 0x3ffu) == 0) {
        EXPECT_TRUE(std::isinf(f) && std::signbit(f) == bool(h & 0x8000u)) << h;
        EXPECT_EQ(half_from_float(f), h);
      } else {
        EXPECT_TRUE(std::isnan(f)) << h;
        const uint16_t back = half_from_float(f);
        EXPECT_EQ(back & 0x7c00u, 0x7c00u);
        EXPECT_NE(back & 0x3ffu, 0u);  // still a NaN, never inf
      }
      continue;
    }
    ++finite;
    ASSERT_EQ(half_from_float(f), h) << h;
    EXPECT_EQ(std::signbit(f), bool(h & 0x8000u));
    // The value: (-1)^s 2^(e - 15) (1 + m / 1024), subnormal 2^-14 m / 1024.
    const int e = int(h >> 10) & 31, m = int(h & 0x3ffu);
    const double expect = (h & 0x8000u ? -1 : 1) * (e ? std::ldexp(1024 + m, e - 25) : std::ldexp(m, -24));
    EXPECT_EQ(double(f), expect) << h;
  }
  EXPECT_EQ(finite, 63488);
  // Midpoints of consecutive finite halves round to the even one, anything off them to the nearer.
  for (uint32_t h = 0; h < 0x7bffu; ++h) {
    const float a = half_to_float(uint16_t(h)), b = half_to_float(uint16_t(h + 1));
    const float mid = (a + b) / 2;  // exact in float (11 significant bits)
    const uint16_t even = (h & 1u) ? uint16_t(h + 1) : uint16_t(h);
    ASSERT_EQ(half_from_float(mid), even) << h;
    ASSERT_EQ(half_from_float(-mid), even | 0x8000u) << h;
    ASSERT_EQ(half_from_float(std::nextafter(mid, 0.0f)), h) << h;
    ASSERT_EQ(half_from_float(std::nextafter(mid, 1e9f)), h + 1) << h;
  }
  // Beyond the range: the largest finite half (65504), never inf; below half the smallest subnormal: 0.
  for (const float big :
       {65504.0f, 65519.99f, 65520.0f, 70000.0f, 1e10f, std::numeric_limits<float>::max()}) {
    EXPECT_EQ(half_from_float(big), 0x7bffu) << big;
    EXPECT_EQ(half_from_float(-big), 0xfbffu) << big;
  }
  EXPECT_EQ(half_from_float(std::ldexp(1.0f, -25)), 0u);  // tie with 2^-24: to even (0)
  EXPECT_EQ(half_from_float(std::nextafter(std::ldexp(1.0f, -25), 1.0f)), 1u);
  EXPECT_EQ(half_from_float(1e-30f), 0u);
  EXPECT_EQ(half_from_float(-1e-30f), 0x8000u);
  EXPECT_EQ(half_from_float(std::numeric_limits<float>::denorm_min()), 0u);
}

TEST(TransgraphValueTypes, SettingsAcceptTheThreeTypes) {
  Scene scene;
  scene.file = "s.json";
  for (const auto& [given, stored] :
       std::vector<std::pair<std::string, std::string>>{{"float32", "float32"},
                                                        {"float16", "float16"},
                                                        {"quantised16", "quantised16"},
                                                        {"quantized16", "quantised16"}}) {
    scene.json = nlohmann::json::parse(R"({"transgraph": {
      "nominal_pose": {"parameterization": "euler", "values": [0, 0, 0, 0, 0, 0]},
      "pose_range": [[-1, 1], [-1, 1], [-1, 1], [-2, 2], [-2, 2], [-2, 2]]}})");
    scene.json["transgraph"]["value_type"] = given;
    EXPECT_EQ(parse_transgraph_settings(scene).value_type, stored);
  }
}

TEST(TransgraphValueTypes, MultilinearTableReproducesNodesToThePrecisionOfTheType) {
  const TransgraphTable ref = small_table(multilinear);
  for (const auto type : {TransgraphValueType::kFloat16, TransgraphValueType::kQuantised16}) {
    SCOPED_TRACE(to_string(type));
    TransgraphTable tb = small_table(multilinear);
    encode_transgraph_values(tb, type);
    EXPECT_EQ(tb.value_type, type);
    EXPECT_TRUE(tb.owned_values.empty());
    ASSERT_EQ(int64_t(tb.owned_values16.size()), tb.value_count);
    float lo = 1e30f, hi = -1e30f;
    for (int64_t n = 0; n < ref.value_count; ++n)
      lo = std::min(lo, ref.values[n]), hi = std::max(hi, ref.values[n]);
    if (type == TransgraphValueType::kQuantised16) {
      EXPECT_DOUBLE_EQ(tb.value_offset, lo);
      EXPECT_DOUBLE_EQ(tb.value_scale, (double(hi) - lo) / 65535);
    }
    // Bound on each stored node's error (float16: relative 2^-11; quantised: scale / 2 absolute).
    auto bound = [&](double x) {
      return type == TransgraphValueType::kFloat16
                 ? std::max(std::ldexp(std::abs(x), -11), std::ldexp(1.0, -25))
                 : tb.value_scale / 2 * (1 + 1e-9);
    };
    // Every node, looked up at its own (s, t, a, b) where its neighbours exist.
    int nodes = 0;
    for (int j = 0; j + 1 < tb.nt; ++j)
      for (int i = 0; i + 1 < tb.ns; ++i) {
        const auto& sa = tb.at(i, j);
        for (int l = 0; l < sa.nl; ++l)
          for (int k = 0; k < sa.nk; ++k) {
            const double s = tb.s_lo_mm + i * tb.ds_mm, t = tb.t_lo_mm + j * tb.ds_mm;
            const double a = (sa.k_lo + k) * tb.dc_mm, b = (sa.l_lo + l) * tb.dc_mm;
            double U, Uref;
            if (!ref.interpolate(s, t, s + a, t + b, &Uref, nullptr)) continue;
            ASSERT_TRUE(tb.interpolate(s, t, s + a, t + b, &U, nullptr));
            const double node = ref.values[sa.offset + k + sa.nk * l];
            EXPECT_NEAR(Uref, node, 1e-12 * (1 + std::abs(node)));
            EXPECT_LE(std::abs(U - node), bound(node) + 1e-12) << i << " " << j << " " << k << " " << l;
            ++nodes;
          }
      }
    EXPECT_GT(nodes, 100);
    // Between nodes: a convex combination of node errors, so within the largest node bound.
    const double worst = std::max(bound(lo), bound(hi));
    const int checked = for_random_small_table_rays([&](double s, double t, double a, double b) {
      double U, Uref;
      if (!ref.interpolate(s, t, s + a, t + b, &Uref, nullptr)) return false;
      const bool stored = tb.interpolate(s, t, s + a, t + b, &U, nullptr);
      EXPECT_TRUE(stored);
      if (!stored) return false;
      EXPECT_LE(std::abs(U - Uref), worst * (1 + 1e-9) + 1e-12);
      EXPECT_NEAR(U, multilinear(s, t, a, b), worst + 2e-6 * (1 + std::abs(U)));
      return true;
    });
    EXPECT_GT(checked, 1000);
  }
}

TEST(TransgraphValueTypes, RenderErrorAgainstFloat32AndFileSize) {
  Fixture& f = Fixture::get();
  const auto dir = test::scratch_dir();
  RenderRequest req;
  req.derivatives = true;
  std::mt19937_64 rng(21);
  std::vector<Pose> poses;
  for (int n = 0; n < 4; ++n) poses.push_back(random_pose(rng));
  const TransgraphRenderer r32(f.tg);
  double U_max = 0;
  for (float v : f.tg.tables[0].owned_values) U_max = std::max(U_max, double(std::abs(v)));
  const auto f32_file = dir / "vt_float32.tg";
  write_transgraph(f32_file, f.tg, {f.imager}, f.mu);
  std::printf("float32: file %lld bytes, max |value| %.4g\n", (long long)std::filesystem::file_size(f32_file),
              U_max);
  for (const auto type : {TransgraphValueType::kFloat16, TransgraphValueType::kQuantised16}) {
    SCOPED_TRACE(to_string(type));
    const Transgraph tg = converted(f.tg, type);
    const auto file = dir / (std::string("vt_") + to_string(type) + ".tg");
    write_transgraph(file, tg, {f.imager}, f.mu);
    const Transgraph loaded = read_transgraph(file);
    ASSERT_EQ(loaded.tables[0].value_type, type);
    EXPECT_EQ(loaded.tables[0].values, nullptr);
    // Mapped, not copied: the values point into the file mapping.
    EXPECT_TRUE(loaded.tables[0].owned_values16.empty());
    EXPECT_EQ(0, std::memcmp(loaded.tables[0].values16, tg.tables[0].values16,
                             size_t(tg.tables[0].value_count) * sizeof(uint16_t)));
    EXPECT_EQ(loaded.tables[0].value_scale, tg.tables[0].value_scale);
    EXPECT_EQ(loaded.tables[0].value_offset, tg.tables[0].value_offset);
    const TransgraphRenderer r16(loaded);
    double worst_U = 0, worst_dU = 0, d_ref = 0;
    for (const Pose& pose : poses) {
      const Image a = r16.render(f.imager, pose, req), b = r32.render(f.imager, pose, req);
      EXPECT_EQ(a.channel("valid"), b.channel("valid"));
      EXPECT_EQ(TransgraphRenderer(tg).render(f.imager, pose, req).channels, a.channels);  // file = memory
      for (size_t p = 0; p < a.channel("U").size(); ++p) {
        worst_U = std::max(worst_U, std::abs(a.channel("U")[p] - b.channel("U")[p]));
        for (const auto& name : pose.parameter_names()) {
          worst_dU = std::max(worst_dU, std::abs(a.channel("dU/d" + name)[p] - b.channel("dU/d" + name)[p]));
          d_ref = std::max(d_ref, std::abs(b.channel("dU/d" + name)[p]));
        }
      }
    }
    // U is a convex combination of 16 stored values, so |U16 - U32| <= the largest node error:
    // float16 2^-11 max|value| (relative rounding), quantised16 scale / 2.
    const double node_bound =
        type == TransgraphValueType::kFloat16 ? std::ldexp(U_max, -11) : tg.tables[0].value_scale / 2;
    std::printf(
        "%s: file %lld bytes, max |U - U_float32| %.3e (%.3e of max U, node "
        "bound %.3e), max |dU - dU_float32| %.3e of max |dU|\n",
        to_string(type), (long long)std::filesystem::file_size(file), worst_U, worst_U / U_max, node_bound,
        worst_dU / d_ref);
    EXPECT_LE(worst_U, node_bound * (1 + 1e-6));
    // Derivatives: differences of neighbouring nodes over one cell; node errors of one bound each
    // enter over a spacing, a few percent of the derivatives' scale at most (measured well below).
    EXPECT_LT(worst_dU / d_ref, 0.02);  // measured 4.4e-3 (float16), 1.3e-4 (quantised16)
    EXPECT_LT(std::filesystem::file_size(file), std::filesystem::file_size(f32_file) * 0.6);
  }
}

// Every value type (in the default layout, offset-major) and the sub-array layouts (whose shard
// slices are runs of values; float32): merged shards are byte-identical to a single build.
TEST(TransgraphValueTypes, ShardsMergeByteIdenticallyForEveryValueTypeAndLayout) {
  const ShardScene sc;
  const auto dir = test::scratch_dir();
  for (const auto& [type, layout] :
       {std::pair{"float16", "offset-major"}, std::pair{"quantised16", "offset-major"},
        std::pair{"float32", "blocked"}, std::pair{"float32", "naive"}}) {
    const std::string name = std::string(type) + "_" + layout;
    SCOPED_TRACE(name);
    TransgraphSettings st = sc.settings;
    st.value_type = type;
    st.layout = layout;
    const Transgraph single = sc.build(0, 0, &st);
    for (const auto& tb : single.tables) {
      EXPECT_EQ(std::string(to_string(tb.value_type)), type);
      EXPECT_EQ(std::string(to_string(tb.layout)), layout);
    }
    if (std::string(type) != "float32") {  // the same values as converting the float32 build
      const Transgraph conv = converted(sc.build(), single.tables[0].value_type);
      for (size_t t = 0; t < single.tables.size(); ++t) {
        EXPECT_EQ(single.tables[t].value_scale, conv.tables[t].value_scale);
        EXPECT_EQ(0, std::memcmp(single.tables[t].values16, conv.tables[t].values16,
                                 size_t(single.tables[t].value_count) * sizeof(uint16_t)));
      }
    }
    const auto single_file = dir / ("single_" + name + ".tg");
    write_transgraph(single_file, single, sc.imagers, sc.mu);
    const std::string single_bytes = test::read_text(single_file);
    for (const int32_t count : {1, 3, single.tables[0].nt + 3}) {
      SCOPED_TRACE("N = " + std::to_string(count));
      const auto files = sc.write_shards(dir, count, name + std::to_string(count) + "_", &st);
      const auto merged = dir / ("merged_" + name + std::to_string(count) + ".tg");
      EXPECT_EQ(merge_transgraph_shards(merged, files), count);
      EXPECT_TRUE(test::read_text(merged) == single_bytes) << "merged file differs from the single build";
    }
    const Transgraph loaded = read_transgraph(single_file);
    EXPECT_NO_THROW(check_transgraph_matches(loaded, single_file, sc.imagers, sc.mu));
    expect_renders_like(loaded, single, sc.imagers);
  }
}

TEST(TransgraphValueTypes, AFileWithAnUnknownValueTypeIsRefused) {
  Fixture& f = Fixture::get();
  const auto dir = test::scratch_dir();
  const auto good = dir / "vt_good.tg";
  write_transgraph(good, f.tg, {f.imager}, f.mu);
  std::string bytes = test::read_text(good);
  // "float32" -> "float64" (same length) in the header, and a valid checksum again.
  uint64_t header_len;
  std::memcpy(&header_len, bytes.data() + 16, 8);
  for (size_t at = bytes.find("\"float32\""); at != std::string::npos && at < 24 + header_len;
       at = bytes.find("\"float32\"", at + 1))
    bytes.replace(at, 9, "\"float64\"");
  uint64_t h = 1469598103934665603ull;
  for (size_t i = 0; i + 8 < bytes.size(); ++i) h = (h ^ uint8_t(bytes[i])) * 1099511628211ull;
  std::memcpy(bytes.data() + bytes.size() - 8, &h, 8);
  const auto bad = dir / "vt_unknown.tg";
  test::write_text(bad, bytes);
  expect_error([&] { read_transgraph(bad); }, {bad.string(), "unknown Transgraph value type \"float64\""});
}

TEST(TransgraphLayout, BlockedIndexIsABijectionWithoutPadding) {
  for (int nk : {1, 2, 3, 7, 50})
    for (int nl : {1, 2, 3, 4, 5, 8, 9, 51}) {
      TransgraphSubArray sa;
      sa.nk = nk;
      sa.nl = nl;
      sa.offset = 17;
      std::vector<int> hit(size_t(nk) * nl, 0);
      for (int l = 0; l < nl; ++l)
        for (int k = 0; k < nk; ++k) {
          const int64_t i = transgraph_value_index(sa, TransgraphLayout::kBlocked, k, l) - 17;
          ASSERT_TRUE(i >= 0 && i < int64_t(hit.size())) << nk << " " << nl;
          ++hit[size_t(i)];
        }
      for (int h : hit) ASSERT_EQ(h, 1) << nk << " x " << nl;
    }
}

TEST(TransgraphLayout, BlockedAndNaiveRenderBitIdenticallyAndTheBuildIsOffsetMajor) {
  Fixture& f = Fixture::get();
  EXPECT_EQ(f.tg.tables[0].layout, TransgraphLayout::kOffsetMajor);  // the default
  const TransgraphTable blocked = relayout_transgraph(f.tg.tables[0], TransgraphLayout::kBlocked);
  const TransgraphTable naive = relayout_transgraph(blocked, TransgraphLayout::kNaive);
  const TransgraphTable back = relayout_transgraph(naive, TransgraphLayout::kBlocked);
  ASSERT_EQ(0, std::memcmp(back.values, blocked.values, size_t(blocked.value_count) * sizeof(float)));
  expect_same_renders(f, blocked, naive, 7);
  // The multilinear table: both layouts reproduce it (the hand-made table is naive).
  TransgraphTable tb = small_table(multilinear);
  const TransgraphTable tbb = relayout_transgraph(tb, TransgraphLayout::kBlocked);
  expect_same_interpolation(tb, tbb);
}

// Offset-major (header "Value layouts"): the index is a bijection onto the values, the table renders
// bit-identically to the sub-array layouts (U and derivatives), survives a file round trip, and
// records that are not separable, or a sharded build, are refused.
TEST(TransgraphLayout, OffsetMajorIsABijectionAndRendersBitIdentically) {
  Fixture& f = Fixture::get();
  const TransgraphTable& built = f.tg.tables[0];
  const TransgraphTable om = relayout_transgraph(built, TransgraphLayout::kOffsetMajor);
  ASSERT_EQ(om.layout, TransgraphLayout::kOffsetMajor);
  std::vector<uint8_t> hit(static_cast<size_t>(om.value_count), 0);
  for (int32_t j = 0; j < om.nt; ++j)
    for (int32_t i = 0; i < om.ns; ++i)
      for (int32_t l = 0; l < om.at(i, j).nl; ++l)
        for (int32_t k = 0; k < om.at(i, j).nk; ++k) {
          const int64_t x = transgraph_value_index(om, i, j, k, l);
          ASSERT_TRUE(x >= 0 && x < om.value_count);
          ASSERT_EQ(hit[static_cast<size_t>(x)]++, 0);
        }
  expect_same_renders(f, built, om, 8);
  const TransgraphRenderer r(f.tg);
  RenderRequest req;
  req.derivatives = true;
  std::mt19937_64 rng(8);
  // Back to the sub-array layout: the same bytes.
  const TransgraphTable back = relayout_transgraph(om, built.layout);
  ASSERT_EQ(0, std::memcmp(back.values, built.values, size_t(built.value_count) * sizeof(float)));
  // The multilinear table (hand-made, naive) reproduced alike.
  TransgraphTable tb = small_table(multilinear, true);
  const TransgraphTable tom = relayout_transgraph(tb, TransgraphLayout::kOffsetMajor);
  expect_same_interpolation(tb, tom);
  // A build in the layout, written and read back (the index is rebuilt on load).
  TransgraphSettings st = f.settings;
  st.layout = "offset-major";
  TransgraphBuildOptions quiet;
  quiet.progress = quiet.verbose = false;
  const Transgraph tg = build_transgraph(f.mu, {f.imager}, st, quiet);
  ASSERT_EQ(tg.tables[0].layout, TransgraphLayout::kOffsetMajor);
  const auto dir = test::scratch_dir();
  write_transgraph(dir / "om.drrtg", tg, {f.imager}, f.mu);
  const Transgraph loaded = read_transgraph(dir / "om.drrtg");
  EXPECT_EQ(read_transgraph_header(dir / "om.drrtg")["tables"][0]["layout"], "offset-major");
  const TransgraphRenderer rl(loaded);
  const Pose pose = random_pose(rng);
  const Image a = r.render_table(built, f.imager, pose, req), b = rl.render(f.imager, pose, req);
  for (const auto& name : a.names) EXPECT_EQ(a.channel(name), b.channel(name)) << name;
  // Not separable: one record's (a) range moved; the (b) ranges of the general hand-made table.
  TransgraphTable broken = built;
  broken.sub[static_cast<size_t>(broken.ns) * 3 + 2].k_lo += 1;
  broken.layout = TransgraphLayout::kOffsetMajor;
  for (TransgraphTable* t : {&broken, &tb}) {
    TransgraphTable general = small_table(multilinear);
    try {
      if (t == &broken)
        index_offset_major(broken, "t.drrtg");
      else
        (void)relayout_transgraph(general, TransgraphLayout::kOffsetMajor);
      ADD_FAILURE() << "accepted a non-separable table";
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find("separable"), std::string::npos) << e.what();
    }
  }
}

TEST(TransgraphLayout, SettingParsedAndRecordedInTheFile) {
  Scene scene;
  scene.file = "s.json";
  scene.json = nlohmann::json::parse(R"({"transgraph": {
      "nominal_pose": {"parameterization": "euler", "values": [0, 0, 0, 0, 0, 0]},
      "pose_range": [[-1, 1], [-1, 1], [-1, 1], [-2, 2], [-2, 2], [-2, 2]], "layout": "naive",
      "path_length": true}})");
  const auto st = parse_transgraph_settings(scene);
  EXPECT_EQ(st.layout, "naive");
  EXPECT_TRUE(st.path_length);
  for (const char* bad : {R"({"layout": "morton"})", R"({"path_length": 1})"}) {
    Scene s = scene;
    s.json["transgraph"].merge_patch(nlohmann::json::parse(bad));
    try {
      parse_transgraph_settings(s);
      ADD_FAILURE() << "accepted " << bad;
    } catch (const Error& e) {
      EXPECT_NE(
          std::string(e.what()).find(std::string("transgraph.") + (bad[2] == 'l' ? "layout" : "path_length")),
          std::string::npos)
          << e.what();
    }
  }
  Fixture& f = Fixture::get();
  const auto dir = test::scratch_dir();
  write_transgraph(dir / "b.drrtg", f.tg, {f.imager}, f.mu);
  const Transgraph loaded = read_transgraph(dir / "b.drrtg");
  EXPECT_EQ(loaded.tables[0].layout, TransgraphLayout::kOffsetMajor);
  EXPECT_EQ(read_transgraph_header(dir / "b.drrtg")["tables"][0]["layout"], "offset-major");
}

// A version-1 file (written before layouts and path lengths) is read as layout naive.
TEST(TransgraphLayout, VersionOneFilesStayReadable) {
  Fixture& f = Fixture::get();
  Transgraph tg = f.tg;
  tg.tables[0] = relayout_transgraph(f.tg.tables[0], TransgraphLayout::kNaive);
  const auto dir = test::scratch_dir();
  write_transgraph(dir / "v2.drrtg", tg, {f.imager}, f.mu);
  const std::string bytes = test::read_text(dir / "v2.drrtg");
  uint64_t header_len;
  std::memcpy(&header_len, bytes.data() + 16, 8);
  nlohmann::json h = nlohmann::json::parse(bytes.substr(24, header_len));
  for (auto& t : h["tables"]) t.erase("layout"), t.erase("path_length"), t.erase("L_pad");
  for (const char* k : {"layout", "path_length", "trim_to_detector"}) h["settings"].erase(k);
  const size_t data = (24 + header_len + 7) / 8 * 8;
  std::string head = h.dump();
  std::string v1(24, '\0');
  std::memcpy(v1.data(), bytes.data(), 8);
  const uint32_t version = 1;
  const uint64_t len = head.size();
  std::memcpy(v1.data() + 8, &version, 4);
  std::memcpy(v1.data() + 16, &len, 8);
  v1 += head;
  v1.append((8 - v1.size() % 8) % 8, '\0');
  v1 += bytes.substr(data, bytes.size() - 8 - data);
  uint64_t hash = 1469598103934665603ull;
  for (unsigned char c : v1) hash = (hash ^ c) * 1099511628211ull;
  v1.append(reinterpret_cast<const char*>(&hash), 8);
  test::write_text(dir / "v1.drrtg", v1);
  const Transgraph old = read_transgraph(dir / "v1.drrtg");
  EXPECT_EQ(old.tables[0].layout, TransgraphLayout::kNaive);
  EXPECT_FALSE(old.tables[0].path_length);
  const TransgraphRenderer a(f.tg), b(old);
  Pose pose;
  pose.values = {1, -2, 0.5, 2, -1, 3};
  EXPECT_EQ(a.render(f.imager, pose, {}).channel("U"), b.render(f.imager, pose, {}).channel("U"));
}
}  // namespace
}  // namespace drrlab
