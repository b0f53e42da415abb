// The NIfTI-1 reader (core/volume_io/nifti.cpp) on hand-built files: every datatype, qform and
// sform, scaling, offsets, and bad input (truncated, NaN spacing and voxels, huge dims, garbage).
#include "tests/volume_fixtures.h"

namespace drrlab {
namespace {

using namespace volume_fixtures;

// ---------------------------------------------------------------------------------------------
// NIfTI, hand-built.

class NiftiTypes : public ::testing::TestWithParam<TypeOrder> {};

TEST_P(NiftiTypes, ReadsDatatype) {
  const TypeCase& c = type_cases()[GetParam().case_index];
  const bool big = GetParam().big_endian;
  NiftiSpec spec;
  spec.datatype = static_cast<int16_t>(c.nifti_code);
  spec.big_endian = big;
  std::vector<float> expected;
  const Bytes data = encode(c.type, c.values, big, expected);
  spec.bitpix = static_cast<int16_t>(8 * data.size() / c.values.size());
  const fs::path path = test::scratch_dir() / "t.nii";
  write_bytes(path, concat(nifti_header(spec), data));
  const Volume v = read_volume(path);
  EXPECT_EQ(v.stored_type, c.name);
  EXPECT_EQ(v.format, "nifti");
  EXPECT_EQ(v.dims, (std::array<int64_t, 3>{2, 2, 1}));
  EXPECT_EQ(v.data, expected);
}
INSTANTIATE_TEST_SUITE_P(AllDatatypes, NiftiTypes, ::testing::ValuesIn(all_type_params()), type_param_name);

TEST(Nifti, QformOnly) {
  // 90 degrees about z: a = cos 45, d = sin 45; RAS columns R*(2,0,0) = (0,2,0), R*(0,3,0) = (-3,0,0).
  NiftiSpec spec;
  spec.qform_code = 1;
  spec.quatern = {0, 0, static_cast<float>(std::sqrt(0.5))};
  spec.qoffset = {10, 20, 30};
  spec.pixdim = {1, 2, 3, 4, 0, 0, 0, 0};
  const fs::path path = write_float_nifti(test::scratch_dir() / "q.nii", spec, {1, 2, 3, 4});
  const Volume v = read_volume(path);
  Eigen::Matrix3d lps;
  lps << 0, 1, 0,  //
      -1, 0, 0,    //
      0, 0, 1;
  EXPECT_LE((v.direction - lps).cwiseAbs().maxCoeff(), 1e-6) << v.direction;
  EXPECT_LE((v.spacing_mm - Eigen::Vector3d(2, 3, 4)).norm(), 1e-6);
  EXPECT_LE((v.origin_mm - Eigen::Vector3d(-10, -20, 30)).norm(), 1e-6);
}

TEST(Nifti, QformNegativeQfacFlipsThirdAxis) {
  NiftiSpec spec;
  spec.qform_code = 2;
  spec.pixdim = {-1, 1.5, 1.5, 2.5, 0, 0, 0, 0};
  spec.qoffset = {-5, 6, -7};
  const fs::path path = write_float_nifti(test::scratch_dir() / "q.nii.gz", spec, {1, 2, 3, 4}, true);
  const Volume v = read_volume(path);
  EXPECT_LE((v.direction - Eigen::Vector3d(-1, -1, -1).asDiagonal().toDenseMatrix()).cwiseAbs().maxCoeff(),
            1e-12);
  EXPECT_LE((v.spacing_mm - Eigen::Vector3d(1.5, 1.5, 2.5)).norm(), 1e-12);
  EXPECT_LE((v.origin_mm - Eigen::Vector3d(5, -6, -7)).norm(), 1e-12);
}

TEST(Nifti, SformWinsOverQform) {
  NiftiSpec spec;
  spec.qform_code = 1;
  spec.quatern = {0, 0, static_cast<float>(std::sqrt(0.5))};
  spec.qoffset = {1, 2, 3};
  spec.sform_code = 2;
  spec.srow = {{{0, 0, 2, 100}, {0, 3, 0, -50}, {-1, 0, 0, 25}}};  // oblique permutation, RAS
  const fs::path path = write_float_nifti(test::scratch_dir() / "s.nii", spec, {1, 2, 3, 4});
  const Volume v = read_volume(path);
  Eigen::Matrix3d lps;  // columns: RAS steps with x, y negated, normalised
  lps << 0, 0, -1,      //
      0, -1, 0,         //
      -1, 0, 0;
  EXPECT_LE((v.direction - lps).cwiseAbs().maxCoeff(), 1e-12) << v.direction;
  EXPECT_LE((v.spacing_mm - Eigen::Vector3d(1, 3, 2)).norm(), 1e-12);
  EXPECT_LE((v.origin_mm - Eigen::Vector3d(-100, 50, 25)).norm(), 1e-12);
}

TEST(Nifti, PixdimOnlyGetsItkLpsFlip) {
  NiftiSpec spec;
  spec.pixdim = {1, 0.5, 0.75, 2.5, 0, 0, 0, 0};
  const fs::path path = write_float_nifti(test::scratch_dir() / "p.nii", spec, {1, 2, 3, 4});
  const Volume v = read_volume(path);
  EXPECT_EQ(v.direction, Eigen::Vector3d(-1, -1, 1).asDiagonal().toDenseMatrix());
  EXPECT_EQ(v.spacing_mm, Eigen::Vector3d(0.5, 0.75, 2.5));
  EXPECT_EQ(v.origin_mm, Eigen::Vector3d::Zero());
}

TEST(Nifti, ScaleSlopeAndInterceptApplied) {
  NiftiSpec spec;
  spec.datatype = 4;
  spec.bitpix = 16;
  spec.scl_slope = 2.5f;
  spec.scl_inter = -1024.0f;
  std::vector<float> raw_expected;
  const Bytes data = encode(Stored::I16, {-100, 0, 50, 1001}, false, raw_expected);
  const fs::path path = test::scratch_dir() / "s.nii";
  write_bytes(path, concat(nifti_header(spec), data));
  const Volume v = read_volume(path);
  EXPECT_EQ(v.data, (std::vector<float>{-1274.0f, -1024.0f, -899.0f, 1478.5f}));
  EXPECT_EQ(v.stored_type, "int16");
}

TEST(Nifti, SlopeZeroOrNonFiniteMeansUnscaled) {
  NiftiSpec spec;
  spec.scl_slope = 0;
  spec.scl_inter = 7;
  const fs::path dir = test::scratch_dir();
  EXPECT_EQ(read_volume(write_float_nifti(dir / "a.nii", spec, {1, 2, 3, 4})).data,
            (std::vector<float>{1, 2, 3, 4}));
  spec.scl_slope = std::numeric_limits<float>::quiet_NaN();
  EXPECT_EQ(read_volume(write_float_nifti(dir / "b.nii", spec, {1, 2, 3, 4})).data,
            (std::vector<float>{1, 2, 3, 4}));
}

TEST(Nifti, VoxOffsetHonoured) {
  NiftiSpec spec;
  spec.vox_offset = 400;
  Bytes header = nifti_header(spec);
  header[348] = 1;  // an extension is present: its bytes must be skipped, not read as voxels
  for (size_t n = 352; n < 400; ++n) header[n] = static_cast<unsigned char>(n);
  const Bytes file = concat(header, float_bytes({5, 6, 7, 8}));
  const fs::path dir = test::scratch_dir();
  write_bytes(dir / "o.nii", file);
  write_bytes(dir / "o.nii.gz", gzip_bytes(file));
  EXPECT_EQ(read_volume(dir / "o.nii").data, (std::vector<float>{5, 6, 7, 8}));
  EXPECT_EQ(read_volume(dir / "o.nii.gz").data, (std::vector<float>{5, 6, 7, 8}));
}

TEST(Nifti, SingletonFourthDimensionAccepted) {
  NiftiSpec spec;
  spec.dim = {4, 2, 2, 1, 1, 1, 1, 1};
  EXPECT_EQ(read_volume(write_float_nifti(test::scratch_dir() / "t.nii", spec, {1, 2, 3, 4})).voxel_count(),
            4);
  spec.dim = {5, 2, 2, 1, 1, 1, 1, 1};
  EXPECT_EQ(read_volume(write_float_nifti(test::scratch_dir() / "u.nii", spec, {1, 2, 3, 4})).voxel_count(),
            4);
}

TEST(Nifti, PlainBytesUnderGzName) {
  // gzread passes uncompressed files through; a mis-named .nii.gz still reads.
  const fs::path path = write_float_nifti(test::scratch_dir() / "plain.nii.gz", NiftiSpec{}, {1, 2, 3, 4});
  EXPECT_EQ(read_volume(path).data, (std::vector<float>{1, 2, 3, 4}));
}

// ---------------------------------------------------------------------------------------------
// NIfTI, bad input.

TEST(NiftiErrors, TruncatedFile) {
  const fs::path path = test::scratch_dir() / "t.nii";
  write_bytes(path, concat(nifti_header(NiftiSpec{}), float_bytes({1, 2, 3})));
  EXPECT_TRUE(read_fails(path, "truncated: expected 16 bytes of voxel data, got 12"));
}

TEST(NiftiErrors, TruncatedGzip) {
  NiftiSpec spec;
  spec.dim = {3, 64, 64, 16, 1, 1, 1, 1};
  std::vector<float> values(64 * 64 * 16);
  std::mt19937 rng(3);
  for (auto& x : values) x = static_cast<float>(rng() % 100000);
  Bytes gz = gzip_bytes(concat(nifti_header(spec), float_bytes(values)));
  gz.resize(gz.size() / 2);
  const fs::path path = test::scratch_dir() / "t.nii.gz";
  write_bytes(path, gz);
  EXPECT_TRUE(read_fails(path, "truncated: expected 262144 bytes of voxel data, got"));
}

TEST(NiftiErrors, HeaderSizeMismatch) {
  const fs::path dir = test::scratch_dir();
  const Bytes file = concat(nifti_header(NiftiSpec{}), float_bytes({1, 2, 3, 4, 5}));
  write_bytes(dir / "m.nii", file);
  EXPECT_TRUE(
      read_fails(dir / "m.nii", "size mismatch: header describes 16 bytes of voxel data, file holds 20"));
  write_bytes(dir / "m.nii.gz", gzip_bytes(file));
  EXPECT_TRUE(read_fails(dir / "m.nii.gz", "size mismatch"));
}

TEST(NiftiErrors, ZeroSpacing) {
  test::FpTrap trap;
  NiftiSpec spec;
  spec.pixdim = {1, 1, 0, 1, 0, 0, 0, 0};
  EXPECT_TRUE(
      read_fails(write_float_nifti(test::scratch_dir() / "z.nii", spec, {1, 2, 3, 4}), "invalid spacing"));
}

TEST(NiftiErrors, NaNSpacing) {
  test::FpTrap trap;
  NiftiSpec spec;
  spec.pixdim = {1, 1, std::numeric_limits<float>::quiet_NaN(), 1, 0, 0, 0, 0};
  EXPECT_TRUE(
      read_fails(write_float_nifti(test::scratch_dir() / "n.nii", spec, {1, 2, 3, 4}), "invalid spacing"));
}

TEST(NiftiErrors, NaNVoxelsCounted) {
  test::FpTrap trap;
  NiftiSpec spec;
  spec.dim = {3, 4, 2, 1, 1, 1, 1, 1};
  const float nan = std::numeric_limits<float>::quiet_NaN();
  const fs::path path =
      write_float_nifti(test::scratch_dir() / "n.nii.gz", spec, {0, 1, 2, 3, 4, nan, nan, nan}, true);
  EXPECT_TRUE(read_fails(path, "3 NaN voxels (first at (1,1,0))"));
}

TEST(NiftiErrors, InfiniteVoxelsCounted) {
  NiftiSpec spec;
  const float inf = std::numeric_limits<float>::infinity();
  const fs::path path = write_float_nifti(test::scratch_dir() / "i.nii", spec, {0, inf, -inf, 3});
  EXPECT_TRUE(read_fails(path, "2 infinite voxels (first at (1,0,0))"));
}

TEST(NiftiErrors, ScalingOverflowToInfinityIsCaught) {
  NiftiSpec spec;
  spec.scl_slope = 1e38f;
  const fs::path path = write_float_nifti(test::scratch_dir() / "o.nii", spec, {0, 1, 10, 30});
  EXPECT_TRUE(read_fails(path, "2 infinite voxels (first at (0,1,0))"));
}

TEST(NiftiErrors, DimsExceedMemoryBeforeAllocation) {
  NiftiSpec spec;
  spec.dim = {3, 32767, 32767, 32767, 1, 1, 1, 1};  // 128 TiB as float, header only on disk
  const fs::path path = test::scratch_dir() / "big.nii";
  write_bytes(path, nifti_header(spec));
  EXPECT_TRUE(read_fails(path, "GiB, machine has"));
}

TEST(NiftiErrors, NotThreeDimensional) {
  NiftiSpec spec;
  spec.dim = {2, 2, 2, 1, 1, 1, 1, 1};
  EXPECT_TRUE(read_fails(write_float_nifti(test::scratch_dir() / "a.nii", spec, {1, 2, 3, 4}),
                         "expected a 3-D image, dim[0] is 2"));
  spec.dim = {4, 2, 2, 1, 2, 1, 1, 1};
  EXPECT_TRUE(read_fails(write_float_nifti(test::scratch_dir() / "b.nii", spec, {1, 2, 3, 4, 5, 6, 7, 8}),
                         "dim[4] is 2"));
}

TEST(NiftiErrors, NegativeDimension) {
  NiftiSpec spec;
  spec.dim = {3, 2, -2, 1, 1, 1, 1, 1};
  EXPECT_TRUE(read_fails(write_float_nifti(test::scratch_dir() / "a.nii", spec, {1, 2, 3, 4}),
                         "every dimension must be positive"));
}

TEST(NiftiErrors, UnknownDatatype) {
  NiftiSpec spec;
  spec.datatype = 32;  // complex64
  EXPECT_TRUE(read_fails(write_float_nifti(test::scratch_dir() / "c.nii", spec, {1, 2, 3, 4, 5, 6, 7, 8}),
                         "unsupported NIfTI datatype 32"));
  spec.datatype = 77;
  EXPECT_TRUE(read_fails(write_float_nifti(test::scratch_dir() / "d.nii", spec, {1, 2, 3, 4}),
                         "unsupported NIfTI datatype 77"));
}

TEST(NiftiErrors, Nifti2Rejected) {
  Bytes header(540, 0);
  const int32_t size = 540;
  std::memcpy(header.data(), &size, 4);
  std::memcpy(header.data() + 4, "n+2\0", 4);
  const fs::path path = test::scratch_dir() / "two.nii";
  write_bytes(path, header);
  EXPECT_TRUE(read_fails(path, "NIfTI-2 not supported"));
}

TEST(NiftiErrors, TwoFilePairRejected) {
  NiftiSpec spec;
  spec.magic = std::string("ni1\0", 4);
  EXPECT_TRUE(read_fails(write_float_nifti(test::scratch_dir() / "p.nii", spec, {1, 2, 3, 4}), ".hdr/.img"));
}

TEST(NiftiErrors, TruncatedHeader) {
  Bytes header = nifti_header(NiftiSpec{});
  header.resize(200);
  const fs::path path = test::scratch_dir() / "h.nii.gz";
  write_bytes(path, gzip_bytes(header));
  EXPECT_TRUE(read_fails(path, "truncated header: got 200 of 348 bytes"));
}

TEST(NiftiErrors, GarbageBytes) {
  std::mt19937 rng(42);
  Bytes junk(4096);
  for (auto& b : junk) b = static_cast<unsigned char>(rng());
  junk[0] = 'x';  // never the gzip magic by chance
  const fs::path dir = test::scratch_dir();
  write_bytes(dir / "g.nii", junk);
  write_bytes(dir / "g.nii.gz", junk);
  EXPECT_TRUE(read_fails(dir / "g.nii", "not a NIfTI-1 file"));
  EXPECT_TRUE(read_fails(dir / "g.nii.gz", "not a NIfTI-1 file"));
}

TEST(NiftiErrors, CorruptGzipStream) {
  NiftiSpec spec;
  spec.dim = {3, 64, 64, 16, 1, 1, 1, 1};
  std::vector<float> values(64 * 64 * 16);
  std::mt19937 rng(5);
  for (auto& x : values) x = static_cast<float>(rng() % 100000);
  Bytes gz = gzip_bytes(concat(nifti_header(spec), float_bytes(values)));
  // The header still inflates; the voxel stream goes bad halfway.
  for (size_t n = gz.size() / 2; n < gz.size(); ++n) gz[n] = static_cast<unsigned char>(n * 37);
  const fs::path path = test::scratch_dir() / "c.nii.gz";
  write_bytes(path, gz);
  EXPECT_TRUE(read_fails(path, "corrupt"));
}

}  // namespace
}  // namespace drrlab
