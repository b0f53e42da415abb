// The MetaImage reader (core/volume_io/metaimage.cpp) on hand-built .mha/.mhd files: every
// element type, compression, detached data, and bad input.
#include "tests/volume_fixtures.h"

namespace drrlab {
namespace {

using namespace volume_fixtures;

// ---------------------------------------------------------------------------------------------
// MetaImage, hand-built.

std::string mha_header(const std::string& element_type, const std::string& extra,
                       const std::string& data_file) {
  return "ObjectType = Image\nNDims = 3\nDimSize = 2 2 1\nElementSpacing = 0.5 0.25 2\n" + extra +
         "ElementType = " + element_type + "\nElementDataFile = " + data_file + "\n";
}

class MetaImageTypes : public ::testing::TestWithParam<TypeOrder> {};

TEST_P(MetaImageTypes, ReadsElementType) {
  const TypeCase& c = type_cases()[GetParam().case_index];
  const bool big = GetParam().big_endian;
  std::vector<float> expected;
  const Bytes data = encode(c.type, c.values, big, expected);
  const std::string order = std::string("BinaryDataByteOrderMSB = ") + (big ? "True" : "False") + "\n";
  const fs::path path = test::scratch_dir() / "t.mha";
  write_bytes(path, concat(text_bytes(mha_header(c.metaimage, order, "LOCAL")), data));
  const Volume v = read_volume(path);
  EXPECT_EQ(v.stored_type, c.name);
  EXPECT_EQ(v.format, "metaimage");
  EXPECT_EQ(v.data, expected);
  EXPECT_EQ(v.spacing_mm, Eigen::Vector3d(0.5, 0.25, 2));
}
INSTANTIATE_TEST_SUITE_P(AllElementTypes, MetaImageTypes, ::testing::ValuesIn(all_type_params()),
                         type_param_name);

TEST(MetaImage, ElementByteOrderMsbSpellingAccepted) {
  std::vector<float> expected;
  const Bytes data = encode(Stored::I16, {-3, 300, 7, 8}, true, expected);
  const fs::path path = test::scratch_dir() / "t.mha";
  write_bytes(path,
              concat(text_bytes(mha_header("MET_SHORT", "ElementByteOrderMSB = True\n", "LOCAL")), data));
  EXPECT_EQ(read_volume(path).data, expected);
}

TEST(MetaImage, TransformMatrixListsAxisDirections) {
  // ITK convention: numbers 1-3 are the direction of the i axis, 4-6 of j, 7-9 of k.
  const std::string extra = "TransformMatrix = 0 1 0 -1 0 0 0 0 1\nOffset = 1.5 -2.25 100\n";
  const fs::path path = test::scratch_dir() / "t.mha";
  write_bytes(path, concat(text_bytes(mha_header("MET_FLOAT", extra, "LOCAL")), float_bytes({1, 2, 3, 4})));
  const Volume v = read_volume(path);
  EXPECT_EQ(v.direction.col(0), Eigen::Vector3d(0, 1, 0));
  EXPECT_EQ(v.direction.col(1), Eigen::Vector3d(-1, 0, 0));
  EXPECT_EQ(v.direction.col(2), Eigen::Vector3d(0, 0, 1));
  EXPECT_EQ(v.origin_mm, Eigen::Vector3d(1.5, -2.25, 100));  // MetaImage is LPS already: no flip
}

TEST(MetaImage, OriginAndOrientationSynonymsAndUnknownKeys) {
  const std::string header =
      "ObjectType = Image\nNDims = 3\nBinaryData = True\nDimSize = 2 2 1\nElementSize = 3 4 5\n"
      "Position = 7 8 9\nOrientation = 1 0 0 0 0 1 0 -1 0\nAnatomicalOrientation = RAI\n"
      "CenterOfRotation = 0 0 0\nElementMin = -1024\nElementMax = 3000\nModality = MET_MOD_CT\n"
      "ElementNumberOfChannels = 1\nElementType = MET_FLOAT\nElementDataFile = LOCAL\n";
  const fs::path path = test::scratch_dir() / "t.mha";
  write_bytes(path, concat(text_bytes(header), float_bytes({1, 2, 3, 4})));
  const Volume v = read_volume(path);
  EXPECT_EQ(v.spacing_mm, Eigen::Vector3d(3, 4, 5));
  EXPECT_EQ(v.origin_mm, Eigen::Vector3d(7, 8, 9));
  EXPECT_EQ(v.direction.col(2), Eigen::Vector3d(0, -1, 0));
}

TEST(MetaImage, CompressedLocalZlibWithSize) {
  const Bytes z = deflate_bytes(float_bytes({1.5f, -2, 3, 4e20f}), 15);
  const std::string extra = "CompressedData = True\nCompressedDataSize = " + std::to_string(z.size()) + "\n";
  const fs::path path = test::scratch_dir() / "c.mha";
  write_bytes(path, concat(text_bytes(mha_header("MET_FLOAT", extra, "LOCAL")), z));
  EXPECT_EQ(read_volume(path).data, (std::vector<float>{1.5f, -2, 3, 4e20f}));
}

TEST(MetaImage, CompressedLocalGzipWithoutSize) {
  std::vector<float> expected;
  const Bytes z = gzip_bytes(encode(Stored::U16, {1, 2, 60000, 4}, true, expected));
  const std::string extra = "CompressedData = True\nBinaryDataByteOrderMSB = True\n";
  const fs::path path = test::scratch_dir() / "c.mha";
  write_bytes(path, concat(text_bytes(mha_header("MET_USHORT", extra, "LOCAL")), z));
  EXPECT_EQ(read_volume(path).data, expected);
}

TEST(MetaImage, MhdWithSeparateRaw) {
  const fs::path dir = test::scratch_dir();
  write_bytes(dir / "data" / "v.raw", float_bytes({9, 8, 7, 6}));
  write_bytes(dir / "v.mhd", text_bytes(mha_header("MET_FLOAT", "", "data/v.raw")));
  EXPECT_EQ(read_volume(dir / "v.mhd").data, (std::vector<float>{9, 8, 7, 6}));
}

TEST(MetaImage, MhdWithCompressedRaw) {
  const fs::path dir = test::scratch_dir();
  write_bytes(dir / "v.zraw", deflate_bytes(float_bytes({9, 8, 7, 6}), 15));
  write_bytes(dir / "v.mhd", text_bytes(mha_header("MET_FLOAT", "CompressedData = True\n", "v.zraw")));
  EXPECT_EQ(read_volume(dir / "v.mhd").data, (std::vector<float>{9, 8, 7, 6}));
}

TEST(MetaImage, MhdHeaderSizeSkipsBytes) {
  const fs::path dir = test::scratch_dir();
  write_bytes(dir / "v.raw", concat(Bytes(16, 0xAB), float_bytes({9, 8, 7, 6})));
  write_bytes(dir / "v.mhd", text_bytes(mha_header("MET_FLOAT", "HeaderSize = 16\n", "v.raw")));
  EXPECT_EQ(read_volume(dir / "v.mhd").data, (std::vector<float>{9, 8, 7, 6}));
}

TEST(MetaImage, MhdHeaderSizeMinusOneReadsFileTail) {
  const fs::path dir = test::scratch_dir();
  write_bytes(dir / "v.raw", concat(Bytes(7, 0xAB), float_bytes({9, 8, 7, 6})));
  write_bytes(dir / "v.mhd", text_bytes(mha_header("MET_FLOAT", "HeaderSize = -1\n", "v.raw")));
  EXPECT_EQ(read_volume(dir / "v.mhd").data, (std::vector<float>{9, 8, 7, 6}));
}

TEST(MetaImage, CrLfHeaderAccepted) {
  std::string header = mha_header("MET_FLOAT", "", "LOCAL");
  std::string crlf;
  for (char c : header) crlf += (c == '\n') ? std::string("\r\n") : std::string(1, c);
  const fs::path path = test::scratch_dir() / "t.mha";
  write_bytes(path, concat(text_bytes(crlf), float_bytes({1, 2, 3, 4})));
  EXPECT_EQ(read_volume(path).data, (std::vector<float>{1, 2, 3, 4}));
}

// ---------------------------------------------------------------------------------------------
// MetaImage, bad input.

fs::path write_mha(const std::string& name, const std::string& header, const Bytes& data) {
  const fs::path path = test::scratch_dir() / name;
  write_bytes(path, concat(text_bytes(header), data));
  return path;
}

TEST(MetaImageErrors, TruncatedLocalData) {
  EXPECT_TRUE(read_fails(write_mha("t.mha", mha_header("MET_FLOAT", "", "LOCAL"), float_bytes({1, 2})),
                         "truncated: expected 16 bytes of voxel data, got 8"));
}

TEST(MetaImageErrors, TruncatedCompressedData) {
  std::vector<float> values(4096);
  std::mt19937 rng(1);
  for (auto& x : values) x = static_cast<float>(rng());
  Bytes z = deflate_bytes(float_bytes(values), 15);
  z.resize(z.size() / 2);
  const std::string header =
      "NDims = 3\nDimSize = 16 16 16\nCompressedData = True\nElementType = MET_FLOAT\nElementDataFile = "
      "LOCAL\n";
  EXPECT_TRUE(read_fails(write_mha("t.mha", header, z), "compressed stream ends early"));
}

TEST(MetaImageErrors, CompressedDataSizeBeyondFile) {
  const Bytes z = deflate_bytes(float_bytes({1, 2, 3, 4}), 15);
  const std::string extra =
      "CompressedData = True\nCompressedDataSize = " + std::to_string(z.size() + 10) + "\n";
  EXPECT_TRUE(read_fails(write_mha("t.mha", mha_header("MET_FLOAT", extra, "LOCAL"), z),
                         "truncated: CompressedDataSize is"));
}

TEST(MetaImageErrors, HeaderSizeMismatch) {
  const fs::path dir = test::scratch_dir();
  write_bytes(dir / "v.raw",
              float_bytes({1, 2, 3, 4, 5, 6}));  // 6 floats for 4 voxels: wrong DimSize or type
  write_bytes(dir / "v.mhd", text_bytes(mha_header("MET_FLOAT", "", "v.raw")));
  EXPECT_TRUE(
      read_fails(dir / "v.mhd", "size mismatch: header describes 16 bytes of voxel data, file holds 24"));
}

TEST(MetaImageErrors, CompressedDataLongerThanHeaderSays) {
  const std::string extra = "CompressedData = True\n";
  EXPECT_TRUE(read_fails(write_mha("t.mha", mha_header("MET_FLOAT", extra, "LOCAL"),
                                   deflate_bytes(float_bytes({1, 2, 3, 4, 5}), 15)),
                         "size mismatch"));
}

TEST(MetaImageErrors, ZeroSpacing) {
  const std::string header =
      "NDims = 3\nDimSize = 2 2 1\nElementSpacing = 1 0 1\nElementType = MET_FLOAT\nElementDataFile = "
      "LOCAL\n";
  EXPECT_TRUE(read_fails(write_mha("t.mha", header, float_bytes({1, 2, 3, 4})), "invalid spacing"));
}

TEST(MetaImageErrors, NegativeSpacing) {
  const std::string header =
      "NDims = 3\nDimSize = 2 2 1\nElementSpacing = -1 1 1\nElementType = MET_FLOAT\nElementDataFile = "
      "LOCAL\n";
  EXPECT_TRUE(read_fails(write_mha("t.mha", header, float_bytes({1, 2, 3, 4})), "invalid spacing"));
}

TEST(MetaImageErrors, NaNSpacing) {
  test::FpTrap trap;
  const std::string header =
      "NDims = 3\nDimSize = 2 2 1\nElementSpacing = 1 nan 1\nElementType = MET_FLOAT\nElementDataFile = "
      "LOCAL\n";
  EXPECT_TRUE(read_fails(write_mha("t.mha", header, float_bytes({1, 2, 3, 4})), "invalid spacing"));
}

TEST(MetaImageErrors, NaNVoxelsCounted) {
  const float nan = std::numeric_limits<float>::quiet_NaN();
  EXPECT_TRUE(
      read_fails(write_mha("t.mha", mha_header("MET_FLOAT", "", "LOCAL"), float_bytes({1, 2, 3, nan})),
                 "1 NaN voxels (first at (1,1,0))"));
}

TEST(MetaImageErrors, DimsProductOverflowsInt64) {
  const std::string header =
      "NDims = 3\nDimSize = 4000000000 4000000000 4000000000\nElementType = MET_FLOAT\nElementDataFile = "
      "LOCAL\n";
  EXPECT_TRUE(read_fails(write_mha("t.mha", header, {}), "overflows"));
}

TEST(MetaImageErrors, DimsExceedMemoryBeforeAllocation) {
  const std::string header =
      "NDims = 3\nDimSize = 100000 100000 100000\nElementType = MET_FLOAT\nElementDataFile = LOCAL\n";
  EXPECT_TRUE(read_fails(write_mha("t.mha", header, {}), "needs 3725290.3 GiB, machine has"));
}

TEST(MetaImageErrors, NotThreeDimensional) {
  const std::string header = "NDims = 2\nDimSize = 2 2\nElementType = MET_FLOAT\nElementDataFile = LOCAL\n";
  EXPECT_TRUE(read_fails(write_mha("t.mha", header, float_bytes({1, 2, 3, 4})), "NDims is 2"));
}

TEST(MetaImageErrors, UnknownElementType) {
  EXPECT_TRUE(
      read_fails(write_mha("t.mha", mha_header("MET_FLOAT_MATRIX", "", "LOCAL"), float_bytes({1, 2, 3, 4})),
                 "unsupported ElementType 'MET_FLOAT_MATRIX'"));
}

TEST(MetaImageErrors, MultiChannelRejected) {
  EXPECT_TRUE(read_fails(
      write_mha("t.mha", mha_header("MET_UCHAR", "ElementNumberOfChannels = 3\n", "LOCAL"), Bytes(12, 1)),
      "ElementNumberOfChannels is 3"));
}

TEST(MetaImageErrors, NonUnitDirection) {
  EXPECT_TRUE(
      read_fails(write_mha("t.mha", mha_header("MET_FLOAT", "TransformMatrix = 2 0 0 0 1 0 0 0 1\n", "LOCAL"),
                           float_bytes({1, 2, 3, 4})),
                 "expected unit length"));
}

TEST(MetaImageErrors, MissingDataFile) {
  const fs::path dir = test::scratch_dir();
  write_bytes(dir / "v.mhd", text_bytes(mha_header("MET_FLOAT", "", "absent.raw")));
  EXPECT_TRUE(read_fails(dir / "v.mhd", "cannot open data file"));
}

TEST(MetaImageErrors, MissingKey) {
  EXPECT_TRUE(
      read_fails(write_mha("t.mha", "NDims = 3\nElementType = MET_FLOAT\nElementDataFile = LOCAL\n", {}),
                 "lacks DimSize"));
}

TEST(MetaImageErrors, MalformedNumbers) {
  const std::string header =
      "NDims = 3\nDimSize = 2 two 1\nElementType = MET_FLOAT\nElementDataFile = LOCAL\n";
  EXPECT_TRUE(
      read_fails(write_mha("t.mha", header, float_bytes({1, 2, 3, 4})), "DimSize must be 3 integers"));
}

TEST(MetaImageErrors, GarbageBytes) {
  std::mt19937 rng(7);
  Bytes junk(4096);
  for (auto& b : junk) b = static_cast<unsigned char>(rng());
  EXPECT_TRUE(read_fails(write_mha("g.mha", "", junk), "not a MetaImage header"));
  EXPECT_TRUE(read_fails(write_mha("h.mha", "just some text\n", {}), "not a MetaImage header"));
}

}  // namespace
}  // namespace drrlab
