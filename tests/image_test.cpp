// Tests for src/image: Image channels, EXR round trips and on-disk layout, atomic writes,
// rejection of bad files, compare_images statistics and PNG previews.
#include "core/image.h"

#include <gtest/gtest.h>
#include <zlib.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <fstream>
#include <functional>
#include <iterator>
#include <limits>
#include <map>
#include <string>
#include <vector>

#include "core/error.h"
#include "tests/test_opencv.h"  // without OpenCV, PNGs are checked with the decoder below only
#include "tests/test_util.h"

namespace drrlab {
namespace {

namespace fs = std::filesystem;
using test::expect_error;    // a one-line drrlab::Error containing every needle
using test::folder_entries;  // sorted names in a folder
using test::scratch_dir;

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();
constexpr double kInf = std::numeric_limits<double>::infinity();

std::vector<uint8_t> read_bytes(const fs::path& path) {
  std::ifstream in(path, std::ios::binary);
  return {std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>()};
}

void write_bytes(const fs::path& path, const std::vector<uint8_t>& bytes) {
  std::ofstream out(path, std::ios::binary);
  out.write(reinterpret_cast<const char*>(bytes.data()), static_cast<std::streamsize>(bytes.size()));
}

uint64_t bits(double v) {
  uint64_t b;
  std::memcpy(&b, &v, sizeof b);
  return b;
}

// Values every one of which is exactly a float, so the round trip must keep their bits.
std::vector<double> float_exact_values(size_t n, float seed) {
  std::vector<double> v(n);
  for (size_t i = 0; i < n; ++i) v[i] = static_cast<double>(seed * static_cast<float>(i + 1) / 7.0f - 3.1f);
  return v;
}

ExrPart make_part(const std::string& name, int w, int h, const std::vector<std::string>& channels,
                  std::map<std::string, std::string> attributes = {}) {
  ExrPart part;
  part.name = name;
  part.image = Image(w, h);
  float seed = 1.37f;
  for (const auto& c : channels) {
    part.image.add_channel(c) = float_exact_values(static_cast<size_t>(w) * h, seed);
    seed += 0.71f;
  }
  part.attributes = std::move(attributes);
  return part;
}

// ---- Image ----------------------------------------------------------------------------

TEST(Image, AddFindChannel) {
  Image image(3, 2);
  auto& mu = image.add_channel("mu", 1.5);
  ASSERT_EQ(mu.size(), 6u);
  EXPECT_EQ(mu[5], 1.5);
  image.add_channel("count");
  EXPECT_EQ(image.names, (std::vector<std::string>{"mu", "count"}));
  ASSERT_NE(image.find("mu"), nullptr);
  EXPECT_EQ((*image.find("mu"))[0], 1.5);
  EXPECT_EQ(image.find("nope"), nullptr);
  image.find("count")->at(2) = 4.0;
  EXPECT_EQ(image.channel("count")[2], 4.0);
  expect_error([&] { image.add_channel("mu"); }, {"mu"});
  EXPECT_EQ(image.names.size(), 2u);
  expect_error([&] { (void)image.channel("absent"); }, {"no channel absent"});
}

// ---- EXR round trip -------------------------------------------------------------------

// reset keeps the buffers (no allocation, values left) for the same size and channels, and
// remakes zeroed channels otherwise.
TEST(Image, ResetReusesMatchingBuffers) {
  Image im;
  im.reset(3, 2, {"U", "L"});
  ASSERT_EQ(im.channels.size(), 2u);
  EXPECT_EQ(im.channels[0], std::vector<double>(6, 0.0));
  im.channels[0][4] = 7.0;
  const double* before = im.channels[0].data();
  im.reset(3, 2, {"U", "L"});
  EXPECT_EQ(im.channels[0].data(), before);
  EXPECT_EQ(im.channels[0][4], 7.0);
  im.reset(3, 2, {"U"});
  EXPECT_EQ(im.names, std::vector<std::string>{"U"});
  EXPECT_EQ(im.channels[0], std::vector<double>(6, 0.0));
  im.reset(2, 2, {"U"});
  EXPECT_EQ(im.width, 2);
  EXPECT_EQ(im.channels[0].size(), 4u);
}

TEST(Exr, RoundTripPartsChannelsAttributesOddSizes) {
  const auto path = scratch_dir() / "multi.exr";
  std::vector<ExrPart> parts;
  parts.push_back(
      make_part("ap", 7, 3, {"mu", "count", "dose.primary"},
                {{"drrlab.scene", "{\"a\": 1}"}, {"drrlab.pose", "0 0 1"}, {"drrlab.version", "0.1"}}));
  parts.push_back(make_part("lat", 1, 1, {"mu"}, {{"drrlab.empty", ""}}));
  parts.push_back(make_part("wide", 13, 1, {"z", "a"}));
  // Float edge values must survive bit for bit.
  auto& mu = *parts[0].image.find("mu");
  mu[0] = 0.0;
  mu[1] = -0.0;
  mu[2] = std::numeric_limits<float>::max();
  mu[3] = std::numeric_limits<float>::denorm_min();
  mu[4] = -std::numeric_limits<float>::min();
  mu[5] = kInf;
  mu[6] = -kInf;
  mu[7] = kNaN;
  write_exr(path, parts);

  const auto back = read_exr(path);
  ASSERT_EQ(back.size(), parts.size());
  for (size_t p = 0; p < parts.size(); ++p) {
    SCOPED_TRACE(parts[p].name);
    EXPECT_EQ(back[p].name, parts[p].name);
    EXPECT_EQ(back[p].attributes, parts[p].attributes);
    EXPECT_EQ(back[p].image.width, parts[p].image.width);
    EXPECT_EQ(back[p].image.height, parts[p].image.height);
    ASSERT_EQ(back[p].image.names.size(), parts[p].image.names.size());
    for (size_t c = 0; c < parts[p].image.names.size(); ++c) {
      const auto& name = parts[p].image.names[c];
      const auto* got = back[p].image.find(name);
      ASSERT_NE(got, nullptr) << name;
      const auto& want = parts[p].image.channels[c];
      ASSERT_EQ(got->size(), want.size());
      for (size_t i = 0; i < want.size(); ++i) {
        if (std::isnan(want[i]))
          EXPECT_TRUE(std::isnan((*got)[i])) << name << "[" << i << "]";
        else
          EXPECT_EQ(bits((*got)[i]), bits(want[i])) << name << "[" << i << "] " << want[i];
      }
    }
  }
  // EXR keeps channel lists sorted by name, so that is the order read back.
  EXPECT_EQ(back[2].image.names, (std::vector<std::string>{"a", "z"}));
}

TEST(Exr, DoublesAreRoundedToNearestFloat) {
  const auto path = scratch_dir() / "round.exr";
  ExrPart part{"p", Image(3, 1), {}};
  part.image.add_channel("v") = {0.1, 1.0 / 3.0, 1e300};
  write_exr(path, {part});
  const auto back = read_exr(path);
  const auto& v = back.at(0).image.channel("v");
  EXPECT_EQ(v[0], static_cast<double>(0.1f));
  EXPECT_EQ(v[1], static_cast<double>(1.0f / 3.0f));
  EXPECT_EQ(v[2], kInf);  // beyond float range
}

// Minimal walk over the EXR header(s) so the on-disk layout is checked independently of
// read_exr: version flags, and per part its name, type, compression, channel types,
// data window and the type of each drrlab attribute.
struct RawPart {
  std::map<std::string, std::string> types;  // attribute name -> type name
  std::map<std::string, std::vector<uint8_t>> values;
};
struct RawExr {
  uint32_t version = 0;
  std::vector<RawPart> parts;
};

RawExr parse_headers(const std::vector<uint8_t>& bytes) {
  RawExr raw;
  size_t at = 0;
  auto u32 = [&](size_t pos) {
    uint32_t v = 0;
    for (int k = 3; k >= 0; --k) v = (v << 8) | bytes.at(pos + static_cast<size_t>(k));
    return v;
  };
  auto cstr = [&]() {
    std::string s;
    while (bytes.at(at) != 0) s.push_back(static_cast<char>(bytes.at(at++)));
    ++at;
    return s;
  };
  EXPECT_EQ(u32(0), 20000630u);  // the EXR magic number
  raw.version = u32(4);
  at = 8;
  const bool multipart = (raw.version & 0x1000) != 0;
  while (true) {
    RawPart part;
    while (true) {
      const std::string name = cstr();
      if (name.empty()) break;
      const std::string type = cstr();
      const uint32_t size = u32(at);
      at += 4;
      part.types[name] = type;
      part.values[name].assign(bytes.begin() + static_cast<std::ptrdiff_t>(at),
                               bytes.begin() + static_cast<std::ptrdiff_t>(at + size));
      at += size;
    }
    raw.parts.push_back(std::move(part));
    if (!multipart || bytes.at(at) == 0) break;  // an empty header ends the list
  }
  return raw;
}

std::string as_string(const std::vector<uint8_t>& v) { return {v.begin(), v.end()}; }

TEST(Exr, OnDiskLayoutIsMultiPartZipFloat) {
  const auto path = scratch_dir() / "layout.exr";
  // A single part still goes through the multi-part writer, so it carries its name.
  write_exr(path, {make_part("only", 7, 3, {"b", "a"}, {{"drrlab.scene", "s"}})});
  const RawExr raw = parse_headers(read_bytes(path));
  EXPECT_EQ(raw.version & 0xff, 2u);
  // OpenEXR stores a one-part file in the single-part layout, name and type included.
  ASSERT_EQ(raw.parts.size(), 1u);
  const RawPart& part = raw.parts[0];
  EXPECT_EQ(as_string(part.values.at("name")), "only");
  EXPECT_EQ(as_string(part.values.at("type")), "scanlineimage");
  EXPECT_EQ(part.types.at("compression"), "compression");
  EXPECT_EQ(part.values.at("compression"), std::vector<uint8_t>{3});  // ZIP_COMPRESSION
  EXPECT_EQ(part.types.at("drrlab.scene"), "string");
  EXPECT_EQ(as_string(part.values.at("drrlab.scene")), "s");
  // Box2i (0,0)-(6,2) as four little-endian int32.
  const std::vector<uint8_t> window = {0, 0, 0, 0, 0, 0, 0, 0, 6, 0, 0, 0, 2, 0, 0, 0};
  EXPECT_EQ(part.values.at("dataWindow"), window);
  EXPECT_EQ(part.values.at("displayWindow"), window);
  // chlist: name\0, int32 pixel type (2 = FLOAT), 4 bytes pLinear+reserved, 2 x int32 sampling.
  const auto& chlist = part.values.at("channels");
  ASSERT_EQ(chlist.size(), 2 * (2 + 16) + 1u);
  EXPECT_EQ(chlist[0], 'a');
  EXPECT_EQ(chlist[2], 2);
  EXPECT_EQ(chlist[18], 'b');
  EXPECT_EQ(chlist[20], 2);
}

TEST(Exr, SeveralPartsOnDiskAreNamed) {
  const auto path = scratch_dir() / "named.exr";
  write_exr(path, {make_part("ap", 2, 2, {"mu"}), make_part("lat", 3, 1, {"mu"})});
  const RawExr raw = parse_headers(read_bytes(path));
  EXPECT_NE(raw.version & 0x1000, 0u) << "multi-part bit";
  ASSERT_EQ(raw.parts.size(), 2u);
  EXPECT_EQ(as_string(raw.parts[0].values.at("name")), "ap");
  EXPECT_EQ(as_string(raw.parts[1].values.at("name")), "lat");
  EXPECT_EQ(as_string(raw.parts[1].values.at("type")), "scanlineimage");
  // Parts must share the display window (it spans the largest part); data windows are each part's own.
  const std::vector<uint8_t> display = {0, 0, 0, 0, 0, 0, 0, 0, 2, 0, 0, 0, 1, 0, 0, 0};
  EXPECT_EQ(raw.parts[0].values.at("displayWindow"), display);
  EXPECT_EQ(raw.parts[1].values.at("displayWindow"), display);
  EXPECT_EQ(raw.parts[0].values.at("dataWindow"),
            (std::vector<uint8_t>{0, 0, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0}));
  EXPECT_EQ(raw.parts[1].values.at("dataWindow"),
            (std::vector<uint8_t>{0, 0, 0, 0, 0, 0, 0, 0, 2, 0, 0, 0, 0, 0, 0, 0}));
}

// A single-part, uncompressed EXR built byte by byte, as another tool might write it: no
// part name, HALF and UINT channels, a data window away from the origin (negative x).
std::vector<uint8_t> foreign_exr() {
  std::vector<uint8_t> out;
  auto i32 = [&](int32_t v) {
    for (int k = 0; k < 4; ++k) out.push_back(static_cast<uint8_t>(static_cast<uint32_t>(v) >> (8 * k)));
  };
  auto f32 = [&](float v) {
    int32_t b;
    std::memcpy(&b, &v, sizeof b);
    i32(b);
  };
  auto str = [&](const std::string& s) {
    out.insert(out.end(), s.begin(), s.end());
    out.push_back(0);
  };
  auto attr = [&](const std::string& name, const std::string& type, int32_t size) {
    str(name);
    str(type);
    i32(size);
  };
  i32(20000630);  // magic
  i32(2);         // version 2, single part, no flags
  attr("channels", "chlist", 2 * 18 + 1);
  for (const auto& [name, type] : {std::pair{"h", 1}, std::pair{"u", 0}}) {  // HALF, UINT
    str(name);
    i32(type);
    i32(0);  // pLinear + reserved
    i32(1);
    i32(1);
  }
  out.push_back(0);
  attr("compression", "compression", 1);
  out.push_back(0);  // NO_COMPRESSION
  attr("dataWindow", "box2i", 16);
  for (int v : {-3, 5, -2, 6}) i32(v);
  attr("displayWindow", "box2i", 16);
  for (int v : {-3, 5, -2, 6}) i32(v);
  attr("lineOrder", "lineOrder", 1);
  out.push_back(0);
  attr("owner", "string", 5);
  out.insert(out.end(), {'t', 'o', 'o', 'l', 'X'});
  attr("pixelAspectRatio", "float", 4);
  f32(1.0f);
  attr("screenWindowCenter", "v2f", 8);
  f32(0.0f);
  f32(0.0f);
  attr("screenWindowWidth", "float", 4);
  f32(1.0f);
  out.push_back(0);  // end of header
  // Offset table (one chunk per scan line), then the chunks: y, size, h row, u row.
  const size_t table = out.size(), chunk = 4 + 4 + 2 * 2 + 2 * 4;
  for (size_t line = 0; line < 2; ++line) {
    const uint64_t offset = table + 16 + line * chunk;
    for (int k = 0; k < 8; ++k) out.push_back(static_cast<uint8_t>(offset >> (8 * k)));
  }
  const uint16_t halves[2][2] = {{0x3E00, 0xC000}, {0x3400, 0x7BFF}};  // 1.5 -2 / 0.25 65504
  const uint32_t uints[2][2] = {{0, 1}, {4294967295u, 16777217u}};
  for (int line = 0; line < 2; ++line) {
    i32(5 + line);
    i32(2 * 2 + 2 * 4);
    for (uint16_t h : halves[line]) {
      out.push_back(static_cast<uint8_t>(h));
      out.push_back(static_cast<uint8_t>(h >> 8));
    }
    for (uint32_t u : uints[line]) i32(static_cast<int32_t>(u));
  }
  return out;
}

TEST(Exr, ReadsHalfUintAndOffsetDataWindow) {
  const auto path = scratch_dir() / "foreign.exr";
  write_bytes(path, foreign_exr());
  const auto parts = read_exr(path);
  ASSERT_EQ(parts.size(), 1u);
  EXPECT_EQ(parts[0].name, "");
  EXPECT_EQ(parts[0].attributes, (std::map<std::string, std::string>{{"owner", "toolX"}}));
  const Image& image = parts[0].image;
  EXPECT_EQ(image.width, 2);
  EXPECT_EQ(image.height, 2);
  EXPECT_EQ(image.channel("h"), (std::vector<double>{1.5, -2, 0.25, 65504}));
  // 2^24 + 1 is not a float: UINT must not pass through float.
  EXPECT_EQ(image.channel("u"), (std::vector<double>{0, 1, 4294967295.0, 16777217.0}));
}

// ---- atomic writes --------------------------------------------------------------------

TEST(Exr, AtomicWriteLeavesOnlyTheFile) {
  const auto dir = scratch_dir();
  const auto path = dir / "out.exr";
  write_exr(path, {make_part("a", 4, 4, {"mu"})});
  EXPECT_EQ(folder_entries(dir), std::vector<std::string>{"out.exr"});
  // Overwriting replaces the old file.
  write_exr(path, {make_part("b", 2, 2, {"mu"})});
  EXPECT_EQ(folder_entries(dir), std::vector<std::string>{"out.exr"});
  EXPECT_EQ(read_exr(path).at(0).name, "b");
}

// At the sizes users write (a 2048^2 image with U and six derivative channels, ~60 MB): the EXR is
// encoded in memory (OpenEXR seeks back to fill its offset tables) and written through the
// checked writer; it reads back bit for bit, and only the file is left.
TEST(Exr, TensOfMegabytesRoundTripThroughTheCheckedWriter) {
  const fs::path dir = test::scratch_dir();
  const int n = 2048;
  ExrPart part;
  part.name = "ap";
  part.image = Image(n, n);
  uint32_t state = 12345u;
  for (const char* name : {"U", "dU/dtx", "dU/dty", "dU/dtz", "dU/drx", "dU/dry", "dU/drz"}) {
    std::vector<double>& c = part.image.add_channel(name);
    for (double& v : c) {  // float-exact values with noisy low bits: little for ZIP to remove
      state = state * 1664525u + 1013904223u;
      v = static_cast<float>(static_cast<double>(state >> 8) * 0x1p-20);
    }
  }
  const fs::path path = dir / "big.exr";
  write_exr(path, {part});
  EXPECT_GT(fs::file_size(path), uintmax_t{40} << 20);
  EXPECT_EQ(folder_entries(dir), std::vector<std::string>{"big.exr"});
  const auto back = read_exr(path);
  ASSERT_EQ(back.size(), 1u);
  for (const std::string& name : part.image.names)
    EXPECT_TRUE(back[0].image.channel(name) == part.image.channel(name)) << name;
}

TEST(Exr, LongFileNameStillGetsATemporary) {
  // The temporary's name adds a prefix and suffix; near NAME_MAX it must be shortened.
  const auto dir = scratch_dir();
  const std::string name = std::string(250, 'n') + ".exr";
  write_exr(dir / name, {make_part("a", 2, 2, {"mu"})});
  EXPECT_EQ(folder_entries(dir), std::vector<std::string>{name});
}

TEST(Exr, UnwritableFolderLeavesNoFile) {
  const auto dir = scratch_dir();
  const auto missing = dir / "no" / "such" / "out.exr";
  expect_error([&] { write_exr(missing, {make_part("a", 2, 2, {"mu"})}); }, {missing.string()});
  EXPECT_FALSE(fs::exists(dir / "no"));
  // chmod does not stop root, so "read-only" is a parent that is a regular file.
  test::write_text(dir / "plain", "not a folder");
  const auto under_file = dir / "plain" / "out.exr";
  expect_error([&] { write_exr(under_file, {make_part("a", 2, 2, {"mu"})}); }, {under_file.string()});
  EXPECT_EQ(folder_entries(dir), std::vector<std::string>{"plain"});
}

TEST(Exr, FailedWriteKeepsOldFileAndRemovesTemporary) {
  const auto dir = scratch_dir();
  const auto path = dir / "keep.exr";
  write_exr(path, {make_part("old", 2, 2, {"mu"})});
  const auto before = read_bytes(path);

  ExrPart bad = make_part("new", 3, 3, {"mu"});
  bad.image.channels[0].pop_back();  // 8 values for 3x3
  expect_error([&] { write_exr(path, {bad}); }, {path.string(), "mu", "8 values"});
  // OpenEXR would silently truncate a name over 255 bytes.
  ExrPart long_name = make_part("new", 3, 3, {"mu"}, {{std::string(300, 'x'), "v"}});
  expect_error([&] { write_exr(path, {long_name}); }, {path.string(), "255"});
  EXPECT_EQ(read_bytes(path), before);
  EXPECT_EQ(folder_entries(dir), std::vector<std::string>{"keep.exr"});

  // The rename itself failing (destination is a folder) must not leave the temporary.
  fs::create_directory(dir / "taken.exr");
  expect_error([&] { write_exr(dir / "taken.exr", {make_part("a", 2, 2, {"mu"})}); },
               {(dir / "taken.exr").string()});
  EXPECT_EQ(folder_entries(dir), (std::vector<std::string>{"keep.exr", "taken.exr"}));
}

TEST(Exr, RejectsBadPartLists) {
  const auto dir = scratch_dir();
  const auto path = dir / "bad.exr";
  expect_error(
      [&] {
        write_exr(path, {make_part("ap", 2, 2, {"mu"}), make_part("ap", 2, 2, {"mu"})});
      },
      {path.string(), "duplicate part name", "ap"});
  expect_error([&] { write_exr(path, {make_part("", 2, 2, {"mu"})}); }, {path.string(), "empty"});
  expect_error([&] { write_exr(path, {}); }, {path.string(), "no parts"});
  expect_error([&] { write_exr(path, {make_part("ap", 0, 2, {})}); }, {path.string(), "0x2"});
  expect_error(
      [&] {
        write_exr(path, {make_part("ap", 2, 2, {"mu"}, {{"name", "x"}})});
      },
      {path.string(), "reserved"});
  expect_error(
      [&] {
        write_exr(path, {make_part("ap", 2, 2, {"mu"}, {{"dataWindow", "x"}})});
      },
      {path.string(), "reserved"});
  ExrPart dup = make_part("ap", 2, 2, {"mu"});
  dup.image.names.push_back("mu");
  dup.image.channels.push_back(dup.image.channels[0]);
  expect_error([&] { write_exr(path, {dup}); }, {path.string(), "duplicate channel"});
  expect_error([&] { write_exr(path, {make_part("ap", 2, 2, {std::string(256, 'c')})}); },
               {path.string(), "channel name", "255"});
  expect_error([&] { write_exr(path, {make_part(std::string(256, 'p'), 2, 2, {"mu"})}); },
               {path.string(), "part name", "255"});
  expect_error([&] { write_exr(path, {make_part(std::string("a\0b", 3), 2, 2, {"mu"})}); },
               {path.string(), "NUL"});
  EXPECT_TRUE(folder_entries(dir).empty());
}

// ---- bad input files ------------------------------------------------------------------

TEST(Exr, RejectsCorruptTruncatedAndForeignFiles) {
  const auto dir = scratch_dir();
  const auto good = dir / "good.exr";
  // Constant values compress well, so pixel chunks really are zlib streams.
  ExrPart part{"p", Image(64, 64), {}};
  part.image.add_channel("mu", 0.25);
  write_exr(good, {part});
  const auto bytes = read_bytes(good);
  ASSERT_GT(bytes.size(), 200u);

  const auto missing = dir / "missing.exr";
  expect_error([&] { read_exr(missing); }, {missing.string()});
  expect_error([&] { read_exr(dir); }, {dir.string()});

  const auto text = dir / "text.exr";
  test::write_text(text, "this is not an EXR file\n");
  expect_error([&] { read_exr(text); }, {text.string()});

  const auto empty = dir / "empty.exr";
  write_bytes(empty, {});
  expect_error([&] { read_exr(empty); }, {empty.string()});

  for (size_t keep : {size_t{4}, size_t{8}, size_t{60}, bytes.size() / 2, bytes.size() - 1}) {
    SCOPED_TRACE(keep);
    const auto cut = dir / ("cut" + std::to_string(keep) + ".exr");
    write_bytes(cut, std::vector<uint8_t>(bytes.begin(), bytes.begin() + static_cast<std::ptrdiff_t>(keep)));
    expect_error([&] { read_exr(cut); }, {cut.string()});
  }

  // Garbage over the last pixel chunk's compressed data.
  auto damaged = bytes;
  for (size_t i = damaged.size() - 8; i < damaged.size(); ++i) damaged[i] ^= 0x5a;
  const auto corrupt = dir / "corrupt.exr";
  write_bytes(corrupt, damaged);
  expect_error([&] { read_exr(corrupt); }, {corrupt.string()});
}

// ---- compare_images -------------------------------------------------------------------

ExrPart part_with(const std::string& name, int w, int h,
                  const std::map<std::string, std::vector<double>>& ch) {
  ExrPart part{name, Image(w, h), {}};
  for (const auto& [n, values] : ch) part.image.add_channel(n) = values;
  return part;
}

TEST(Compare, StatisticsMatchHandComputedValues) {
  // Pixel by pixel (image a, reference b):
  //   0: 2.5 vs 2     diff .5, rel .25
  //   1: -4 vs -4     diff 0,  rel 0
  //   2: 1 vs 0       diff 1,  |b| below the floor: not in per-pixel rel
  //   3: NaN vs 8     nonfinite (and 8 must not set ref_max_abs)
  //   4: 3 vs inf     nonfinite
  //   5: 1 vs 1       diff 0,  rel 0
  //   6: 0 vs 1e-6    diff 1e-6, |b| <= 1e-6 * 4: not in per-pixel rel
  const std::vector<double> a = {2.5, -4, 1, kNaN, 3, 1, 0};
  const std::vector<double> b = {2, -4, 0, 8, kInf, 1, 1e-6};
  const std::vector<double> same = {1, 2, 3, 4, 5, 6, 7};
  const std::vector<ExrPart> image = {part_with("ap", 7, 1, {{"mu", a}, {"flat", same}}),
                                      part_with("lat", 7, 1, {{"mu", same}})};
  // Reference parts in another order: matching is by name.
  const std::vector<ExrPart> reference = {part_with("lat", 7, 1, {{"mu", same}}),
                                          part_with("ap", 7, 1, {{"mu", b}, {"flat", same}})};
  const auto diffs = compare_images(image, reference);
  ASSERT_EQ(diffs.size(), 3u);

  const ChannelDifference* mu = nullptr;
  for (const auto& d : diffs)
    if (d.part == "ap" && d.channel == "mu") mu = &d;
  ASSERT_NE(mu, nullptr);
  EXPECT_EQ(mu->nonfinite, 2);
  EXPECT_EQ(mu->pixels_compared, 5);
  EXPECT_DOUBLE_EQ(mu->max_abs, 1.0);
  EXPECT_DOUBLE_EQ(mu->rms_abs, std::sqrt((0.25 + 1.0 + 1e-12) / 5.0));
  EXPECT_DOUBLE_EQ(mu->ref_max_abs, 4.0);
  EXPECT_DOUBLE_EQ(mu->max_rel, 0.25);
  EXPECT_DOUBLE_EQ(mu->rms_rel, std::sqrt((0.25 + 1.0 + 1e-12) / 5.0) / 4.0);
  EXPECT_DOUBLE_EQ(mu->max_rel_pixel, 0.25);
  EXPECT_DOUBLE_EQ(mu->rms_rel_pixel, std::sqrt(0.0625 / 3.0));

  for (const auto& d : diffs) {
    if (&d == mu) continue;
    SCOPED_TRACE(d.part + "/" + d.channel);
    EXPECT_EQ(d.max_abs, 0.0);
    EXPECT_EQ(d.rms_abs, 0.0);
    EXPECT_EQ(d.max_rel, 0.0);
    EXPECT_EQ(d.max_rel_pixel, 0.0);
    EXPECT_EQ(d.nonfinite, 0);
    EXPECT_EQ(d.pixels_compared, 7);
    EXPECT_EQ(d.ref_max_abs, 7.0);
  }
}

TEST(Compare, ZeroReferenceAndAllNonfinite) {
  const auto zero =
      compare_images({part_with("p", 2, 1, {{"c", {0.5, 0}}})}, {part_with("p", 2, 1, {{"c", {0, 0}}})});
  ASSERT_EQ(zero.size(), 1u);
  EXPECT_EQ(zero[0].max_abs, 0.5);
  EXPECT_EQ(zero[0].ref_max_abs, 0.0);
  EXPECT_EQ(zero[0].max_rel, kInf);  // no scale to relate a difference to
  EXPECT_EQ(zero[0].max_rel_pixel, 0.0);

  const auto same_zero =
      compare_images({part_with("p", 2, 1, {{"c", {0, 0}}})}, {part_with("p", 2, 1, {{"c", {0, 0}}})});
  EXPECT_EQ(same_zero.at(0).max_rel, 0.0);

  const auto nan =
      compare_images({part_with("p", 2, 1, {{"c", {kNaN, 1}}})}, {part_with("p", 2, 1, {{"c", {1, -kInf}}})});
  EXPECT_EQ(nan.at(0).nonfinite, 2);
  EXPECT_EQ(nan.at(0).pixels_compared, 0);
  EXPECT_EQ(nan.at(0).max_abs, 0.0);
  EXPECT_EQ(nan.at(0).rms_abs, 0.0);
}

TEST(Compare, MismatchesAreErrors) {
  const auto ap = part_with("ap", 2, 1, {{"mu", {1, 2}}});
  const auto lat = part_with("lat", 2, 1, {{"mu", {1, 2}}});
  expect_error([&] { compare_images({ap, lat}, {ap}); }, {"lat", "missing"});
  expect_error([&] { compare_images({ap}, {ap, lat}); }, {"lat", "missing"});
  expect_error(
      [&] {
        compare_images({ap}, {part_with("ap", 2, 1, {{"mu", {1, 2}}, {"dose", {0, 0}}})});
      },
      {"dose", "missing"});
  expect_error(
      [&] {
        compare_images({part_with("ap", 2, 1, {{"mu", {1, 2}}, {"extra", {0, 0}}})}, {ap});
      },
      {"extra", "missing"});
  expect_error([&] { compare_images({ap}, {part_with("ap", 1, 2, {{"mu", {1, 2}}})}); }, {"2x1", "1x2"});
}

TEST(Compare, ReadBackFromExr) {
  // The usual pipeline: two EXR files compared after reading.
  const auto dir = scratch_dir();
  write_exr(dir / "a.exr", {part_with("p", 2, 2, {{"mu", {1, 2, 3, 4}}})});
  write_exr(dir / "b.exr", {part_with("p", 2, 2, {{"mu", {1, 2, 3, 5}}})});
  const auto d = compare_images(read_exr(dir / "a.exr"), read_exr(dir / "b.exr"));
  ASSERT_EQ(d.size(), 1u);
  EXPECT_DOUBLE_EQ(d[0].max_abs, 1.0);
  EXPECT_DOUBLE_EQ(d[0].max_rel, 0.2);
  EXPECT_DOUBLE_EQ(d[0].max_rel_pixel, 0.2);
  EXPECT_DOUBLE_EQ(d[0].rms_abs, 0.5);
}

// ---- PNG preview ----------------------------------------------------------------------

struct GreyPng {
  int width = 0, height = 0, bit_depth = 0, colour_type = -1;
  std::vector<uint8_t> pixels;
};

// Independent decoder for non-interlaced 8-bit grey PNGs (signature, IHDR, IDAT, filters).
GreyPng decode_grey_png(const std::vector<uint8_t>& bytes) {
  GreyPng png;
  static const std::array<uint8_t, 8> kSignature = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1a, '\n'};
  if (bytes.size() < 8 || !std::equal(kSignature.begin(), kSignature.end(), bytes.begin())) {
    ADD_FAILURE() << "no PNG signature";
    return png;
  }
  auto be32 = [&](size_t pos) {
    return (uint32_t{bytes.at(pos)} << 24) | (uint32_t{bytes.at(pos + 1)} << 16) |
           (uint32_t{bytes.at(pos + 2)} << 8) | uint32_t{bytes.at(pos + 3)};
  };
  std::vector<uint8_t> idat;
  int interlace = -1;
  for (size_t at = 8; at + 12 <= bytes.size();) {
    const uint32_t length = be32(at);
    const std::string type(bytes.begin() + static_cast<std::ptrdiff_t>(at + 4),
                           bytes.begin() + static_cast<std::ptrdiff_t>(at + 8));
    const size_t data = at + 8;
    if (type == "IHDR") {
      png.width = static_cast<int>(be32(data));
      png.height = static_cast<int>(be32(data + 4));
      png.bit_depth = bytes.at(data + 8);
      png.colour_type = bytes.at(data + 9);
      interlace = bytes.at(data + 12);
    } else if (type == "IDAT") {
      idat.insert(idat.end(), bytes.begin() + static_cast<std::ptrdiff_t>(data),
                  bytes.begin() + static_cast<std::ptrdiff_t>(data + length));
    } else if (type == "IEND") {
      break;
    }
    at = data + length + 4;  // skip the CRC
  }
  if (png.bit_depth != 8 || png.colour_type != 0 || interlace != 0) return png;
  const size_t stride = static_cast<size_t>(png.width);
  std::vector<uint8_t> raw((stride + 1) * static_cast<size_t>(png.height));
  uLongf raw_size = static_cast<uLongf>(raw.size());
  if (uncompress(raw.data(), &raw_size, idat.data(), static_cast<uLong>(idat.size())) != Z_OK ||
      raw_size != raw.size()) {
    ADD_FAILURE() << "bad IDAT stream";
    return png;
  }
  png.pixels.assign(stride * static_cast<size_t>(png.height), 0);
  for (size_t y = 0; y < static_cast<size_t>(png.height); ++y) {
    const uint8_t filter = raw[y * (stride + 1)];
    const uint8_t* in = &raw[y * (stride + 1) + 1];
    uint8_t* out = &png.pixels[y * stride];
    const uint8_t* up = y > 0 ? &png.pixels[(y - 1) * stride] : nullptr;
    for (size_t x = 0; x < stride; ++x) {
      const int left = x > 0 ? out[x - 1] : 0, above = up ? up[x] : 0, corner = (x > 0 && up) ? up[x - 1] : 0;
      int predictor = 0;
      switch (filter) {
        case 0:
          predictor = 0;
          break;
        case 1:
          predictor = left;
          break;
        case 2:
          predictor = above;
          break;
        case 3:
          predictor = (left + above) / 2;
          break;
        case 4: {
          const int p = left + above - corner, pa = std::abs(p - left), pb = std::abs(p - above),
                    pc = std::abs(p - corner);
          predictor = (pa <= pb && pa <= pc) ? left : (pb <= pc ? above : corner);
          break;
        }
        default:
          ADD_FAILURE() << "bad filter " << int{filter};
          return png;
      }
      out[x] = static_cast<uint8_t>(in[x] + predictor);
    }
  }
  return png;
}

std::vector<uint8_t> read_preview(const fs::path& path, int width, int height) {
  const GreyPng png = decode_grey_png(read_bytes(path));
  EXPECT_EQ(png.bit_depth, 8);
  EXPECT_EQ(png.colour_type, 0) << "grey";
  EXPECT_EQ(png.width, width);
  EXPECT_EQ(png.height, height);
#if DRRLAB_TEST_HAVE_OPENCV
  const cv::Mat mat = cv::imread(path.string(), cv::IMREAD_UNCHANGED);
  EXPECT_EQ(mat.type(), CV_8UC1);
  EXPECT_EQ(mat.cols, width);
  EXPECT_EQ(mat.rows, height);
  if (mat.type() == CV_8UC1 && static_cast<size_t>(mat.total()) == png.pixels.size()) {
    for (int y = 0; y < mat.rows; ++y) {
      for (int x = 0; x < mat.cols; ++x) {
        EXPECT_EQ(mat.at<uint8_t>(y, x), png.pixels[static_cast<size_t>(y * width + x)]);
      }
    }
  }
#endif
  return png.pixels;
}

TEST(Png, WindowMapping) {
  const auto dir = scratch_dir();
  const auto path = dir / "window.png";
  // Row 0 then row 1, 4 columns.
  const std::vector<double> values = {0, 10, 5, -3, 13, kNaN, 2.5, kInf};
  write_png_preview(path, values, 4, 2, std::pair{0.0, 10.0});
  EXPECT_EQ(read_preview(path, 4, 2), (std::vector<uint8_t>{0, 255, 128, 0, 255, 0, 64, 255}));
  EXPECT_EQ(folder_entries(dir), std::vector<std::string>{"window.png"});
}

TEST(Png, AutoWindowIsFiniteMinMax) {
  const auto path = scratch_dir() / "auto.png";
  // min -2, max 8 over the finite values; -inf clamps to 0.
  write_png_preview(path, {-2, 8, 3, -kInf, kNaN, 0}, 3, 2);
  EXPECT_EQ(read_preview(path, 3, 2), (std::vector<uint8_t>{0, 255, 128, 0, 0, 51}));
}

TEST(Png, DegenerateWindowIsBlack) {
  const auto dir = scratch_dir();
  write_png_preview(dir / "flat.png", {4, 4, 4}, 3, 1);
  EXPECT_EQ(read_preview(dir / "flat.png", 3, 1), (std::vector<uint8_t>{0, 0, 0}));
  write_png_preview(dir / "lo_eq_hi.png", {1, 2, 3}, 1, 3, std::pair{2.0, 2.0});
  EXPECT_EQ(read_preview(dir / "lo_eq_hi.png", 1, 3), (std::vector<uint8_t>{0, 0, 0}));
  write_png_preview(dir / "nan.png", {kNaN}, 1, 1);
  EXPECT_EQ(read_preview(dir / "nan.png", 1, 1), (std::vector<uint8_t>{0}));
}

TEST(Png, ErrorsNameThePathAndLeaveNothing) {
  const auto dir = scratch_dir();
  const auto missing = dir / "no" / "p.png";
  expect_error([&] { write_png_preview(missing, {1, 2}, 2, 1); }, {missing.string()});
  const auto path = dir / "p.png";
  expect_error([&] { write_png_preview(path, {1, 2, 3}, 2, 1); }, {path.string(), "3 values"});
  expect_error([&] { write_png_preview(path, {1, 2}, 2, 1, std::pair{1.0, kNaN}); }, {path.string()});
  expect_error([&] { write_png_preview(path, {1, 2}, 2, 1, std::pair{3.0, 1.0}); }, {path.string()});
  EXPECT_TRUE(folder_entries(dir).empty());
}

}  // namespace
}  // namespace drrlab
