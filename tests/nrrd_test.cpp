// The NRRD reader (core/volume_io/nrrd.cpp) on hand-built .nrrd/.nhdr files: every type
// spelling, spaces, encodings, detached data, and bad input.
#include "tests/volume_fixtures.h"

namespace drrlab {
namespace {

using namespace volume_fixtures;

// ---------------------------------------------------------------------------------------------
// NRRD, hand-built.

std::string nrrd_header(const std::string& type, const std::string& extra) {
  return "NRRD0004\n# a comment\ntype: " + type + "\ndimension: 3\nsizes: 2 2 1\n" + extra;
}

TEST(Nrrd, EveryTypeSpelling) {
  const std::vector<std::pair<std::vector<std::string>, size_t>> spellings = {
      {{"uchar", "unsigned char", "uint8", "uint8_t"}, 0},
      {{"signed char", "int8", "int8_t"}, 1},
      {{"short", "short int", "signed short", "signed short int", "int16", "int16_t"}, 2},
      {{"ushort", "unsigned short", "unsigned short int", "uint16", "uint16_t"}, 3},
      {{"int", "signed int", "int32", "int32_t"}, 4},
      {{"uint", "unsigned int", "uint32", "uint32_t"}, 5},
      {{"longlong", "long long", "long long int", "signed long long", "signed long long int", "int64",
        "int64_t"},
       6},
      {{"ulonglong", "unsigned long long", "unsigned long long int", "uint64", "uint64_t"}, 7},
      {{"float"}, 8},
      {{"double"}, 9},
  };
  const fs::path dir = test::scratch_dir();
  for (const auto& [names, index] : spellings) {
    const TypeCase& c = type_cases()[index];
    for (const auto& name : names) {
      for (bool big : {false, true}) {
        SCOPED_TRACE(name + (big ? " big" : " little"));
        std::vector<float> expected;
        const Bytes data = encode(c.type, c.values, big, expected);
        const std::string extra = std::string("encoding: raw\nendian: ") + (big ? "big" : "little") + "\n\n";
        write_bytes(dir / "t.nrrd", concat(text_bytes(nrrd_header(name, extra)), data));
        const Volume v = read_volume(dir / "t.nrrd");
        EXPECT_EQ(v.stored_type, c.name);
        EXPECT_EQ(v.data, expected);
      }
    }
  }
}

TEST(Nrrd, LpsSpaceDirectionsAndOrigin) {
  const std::string extra =
      "space: left-posterior-superior\nspace directions: (0,1.5,0) (-2,0,0) (0,0,2.5)\n"
      "space origin: (10,-20,30.5)\nkinds: domain domain domain\nencoding: raw\nendian: little\n\n";
  const fs::path path = test::scratch_dir() / "t.nrrd";
  write_bytes(path, concat(text_bytes(nrrd_header("float", extra)), float_bytes({1, 2, 3, 4})));
  const Volume v = read_volume(path);
  EXPECT_EQ(v.spacing_mm, Eigen::Vector3d(1.5, 2, 2.5));
  EXPECT_EQ(v.direction.col(0), Eigen::Vector3d(0, 1, 0));
  EXPECT_EQ(v.direction.col(1), Eigen::Vector3d(-1, 0, 0));
  EXPECT_EQ(v.origin_mm, Eigen::Vector3d(10, -20, 30.5));
  EXPECT_EQ(v.format, "nrrd");
}

TEST(Nrrd, RasSpaceConvertedToLps) {
  const std::string extra =
      "space: right-anterior-superior\nspace directions: (1.5,0,0) (0,2,0) (0,0,2.5)\n"
      "space origin: (10,20,30)\nencoding: raw\nendian: little\n\n";
  const fs::path path = test::scratch_dir() / "t.nrrd";
  write_bytes(path, concat(text_bytes(nrrd_header("float", extra)), float_bytes({1, 2, 3, 4})));
  const Volume v = read_volume(path);
  EXPECT_EQ(v.direction, Eigen::Vector3d(-1, -1, 1).asDiagonal().toDenseMatrix());
  EXPECT_EQ(v.spacing_mm, Eigen::Vector3d(1.5, 2, 2.5));
  EXPECT_EQ(v.origin_mm, Eigen::Vector3d(-10, -20, 30));
}

TEST(Nrrd, LasSpaceConvertedToLps) {
  const std::string extra =
      "space: LAS\nspace directions: (1,0,0) (0,1,0) (0,0,1)\nspace origin: (10,20,30)\nencoding: raw\n"
      "endian: little\n\n";
  const fs::path path = test::scratch_dir() / "t.nrrd";
  write_bytes(path, concat(text_bytes(nrrd_header("float", extra)), float_bytes({1, 2, 3, 4})));
  const Volume v = read_volume(path);
  EXPECT_EQ(v.direction, Eigen::Vector3d(1, -1, 1).asDiagonal().toDenseMatrix());
  EXPECT_EQ(v.origin_mm, Eigen::Vector3d(10, -20, 30));
}

TEST(Nrrd, GzipEncoding) {
  const std::string extra = "space: LPS\nspacings: 0.5 0.5 3\nencoding: gzip\nendian: big\n\n";
  const fs::path path = test::scratch_dir() / "t.nrrd";
  write_bytes(path,
              concat(text_bytes(nrrd_header("float", extra)), gzip_bytes(float_bytes({1, -2, 3, 4}, true))));
  const Volume v = read_volume(path);
  EXPECT_EQ(v.data, (std::vector<float>{1, -2, 3, 4}));
  EXPECT_EQ(v.spacing_mm, Eigen::Vector3d(0.5, 0.5, 3));
  EXPECT_EQ(v.direction, Eigen::Matrix3d::Identity());
}

TEST(Nrrd, DetachedNhdrWithLineAndByteSkip) {
  const fs::path dir = test::scratch_dir();
  write_bytes(dir / "sub" / "v.dat",
              concat(text_bytes("first line\nsecond\nXXXXX"), float_bytes({4, 3, 2, 1})));
  const std::string extra =
      "encoding: raw\nendian: little\nline skip: 2\nbyte skip: 5\nspace origin: (1,2,3)\ndata file: "
      "sub/v.dat\n";
  write_bytes(dir / "v.nhdr", text_bytes(nrrd_header("float", extra)));
  const Volume v = read_volume(dir / "v.nhdr");
  EXPECT_EQ(v.data, (std::vector<float>{4, 3, 2, 1}));
  EXPECT_EQ(v.origin_mm, Eigen::Vector3d(1, 2, 3));
}

TEST(Nrrd, DetachedGzipWithByteSkipAfterDecompression) {
  const fs::path dir = test::scratch_dir();
  write_bytes(dir / "v.raw.gz", gzip_bytes(concat(Bytes(3, 0), float_bytes({4, 3, 2, 1}))));
  write_bytes(dir / "v.nhdr", text_bytes(nrrd_header("float",
                                                     "encoding: gz\nendian: little\nbyte skip: 3\n"
                                                     "datafile: v.raw.gz\n")));
  EXPECT_EQ(read_volume(dir / "v.nhdr").data, (std::vector<float>{4, 3, 2, 1}));
}

TEST(Nrrd, ByteSkipMinusOneReadsFileTail) {
  const fs::path dir = test::scratch_dir();
  write_bytes(dir / "v.raw", concat(Bytes(100, 7), float_bytes({4, 3, 2, 1})));
  write_bytes(dir / "v.nhdr", text_bytes(nrrd_header("float",
                                                     "encoding: raw\nendian: little\nbyte skip: -1\n"
                                                     "data file: v.raw\n")));
  EXPECT_EQ(read_volume(dir / "v.nhdr").data, (std::vector<float>{4, 3, 2, 1}));
}

TEST(Nrrd, KeyValuePairsAndUnknownFieldsIgnored) {
  const std::string extra =
      "content: test: with colon\nmy key:=my: value\nthicknesses: 1 1 1\nspace units: \"mm\" \"mm\" \"mm\"\n"
      "encoding: raw\nendian: little\n\n";
  const fs::path path = test::scratch_dir() / "t.nrrd";
  write_bytes(path, concat(text_bytes(nrrd_header("float", extra)), float_bytes({1, 2, 3, 4})));
  EXPECT_EQ(read_volume(path).data, (std::vector<float>{1, 2, 3, 4}));
}

// ---------------------------------------------------------------------------------------------
// NRRD, bad input.

fs::path write_nrrd_file(const std::string& name, const std::string& header, const Bytes& data) {
  const fs::path path = test::scratch_dir() / name;
  write_bytes(path, concat(text_bytes(header), data));
  return path;
}

TEST(NrrdErrors, MissingMagic) {
  EXPECT_TRUE(read_fails(write_nrrd_file("t.nrrd", "NRRD\ntype: float\n\n", {}), "missing NRRD000X magic"));
}

TEST(NrrdErrors, GarbageBytes) {
  std::mt19937 rng(9);
  Bytes junk(4096);
  for (auto& b : junk) b = static_cast<unsigned char>(rng());
  EXPECT_TRUE(read_fails(write_nrrd_file("g.nrrd", "", junk), "not a NRRD file"));
}

TEST(NrrdErrors, NotThreeDimensional) {
  EXPECT_TRUE(read_fails(
      write_nrrd_file("t.nrrd", "NRRD0004\ntype: float\ndimension: 4\nsizes: 1 2 2 1\nencoding: raw\n\n", {}),
      "dimension is 4"));
}

TEST(NrrdErrors, UnsupportedEncoding) {
  EXPECT_TRUE(
      read_fails(write_nrrd_file("t.nrrd", nrrd_header("float", "encoding: bzip2\nendian: little\n\n"), {}),
                 "unsupported NRRD encoding 'bzip2'"));
}

TEST(NrrdErrors, UnsupportedType) {
  EXPECT_TRUE(read_fails(write_nrrd_file("t.nrrd", nrrd_header("block", "encoding: raw\n\n"), {}),
                         "unsupported NRRD type 'block'"));
}

TEST(NrrdErrors, NonSpatialAxis) {
  const std::string extra =
      "space: LPS\nspace directions: none (0,1,0) (0,0,1)\nencoding: raw\nendian: little\n\n";
  EXPECT_TRUE(read_fails(write_nrrd_file("t.nrrd", nrrd_header("float", extra), float_bytes({1, 2, 3, 4})),
                         "axis 0 is 'none'"));
}

TEST(NrrdErrors, NegativeSpacings) {
  EXPECT_TRUE(read_fails(
      write_nrrd_file("t.nrrd", nrrd_header("float", "spacings: 1 -1 1\nencoding: raw\nendian: little\n\n"),
                      float_bytes({1, 2, 3, 4})),
      "invalid spacing"));
}

TEST(NrrdErrors, TruncatedRaw) {
  EXPECT_TRUE(read_fails(write_nrrd_file("t.nrrd", nrrd_header("float", "encoding: raw\nendian: little\n\n"),
                                         float_bytes({1, 2, 3})),
                         "truncated: expected 16 bytes of voxel data, got 12"));
}

TEST(NrrdErrors, TruncatedGzip) {
  Bytes z = gzip_bytes(float_bytes({1, 2, 3, 4}));
  z.resize(z.size() - 12);
  EXPECT_TRUE(read_fails(
      write_nrrd_file("t.nrrd", nrrd_header("float", "encoding: gzip\nendian: little\n\n"), z), "truncated"));
}

TEST(NrrdErrors, SizeMismatch) {
  EXPECT_TRUE(read_fails(write_nrrd_file("t.nrrd", nrrd_header("short", "encoding: raw\nendian: little\n\n"),
                                         float_bytes({1, 2, 3, 4})),
                         "size mismatch: header describes 8 bytes of voxel data, file holds 16"));
}

TEST(NrrdErrors, MissingEndianForMultiByteType) {
  EXPECT_TRUE(read_fails(
      write_nrrd_file("t.nrrd", nrrd_header("float", "encoding: raw\n\n"), float_bytes({1, 2, 3, 4})),
      "lacks 'endian'"));
}

TEST(NrrdErrors, NhdrWithoutDataFile) {
  EXPECT_TRUE(
      read_fails(write_nrrd_file("t.nhdr", nrrd_header("float", "encoding: raw\nendian: little\n"), {}),
                 "lacks 'data file'"));
}

TEST(NrrdErrors, DimsExceedMemoryBeforeAllocation) {
  EXPECT_TRUE(read_fails(write_nrrd_file("t.nrrd",
                                         "NRRD0004\ntype: float\ndimension: 3\nsizes: 100000 100000 100000\n"
                                         "encoding: raw\nendian: little\n\n",
                                         {}),
                         "GiB, machine has"));
}

}  // namespace
}  // namespace drrlab
