// Volume geometry and attenuation (core/volume.h), the reader dispatch by extension
// (core/volume_io/volume_io.cpp) and the two real CT scans (label data).
#include "tests/volume_fixtures.h"

namespace drrlab {
namespace {

using namespace volume_fixtures;

// ---------------------------------------------------------------------------------------------
// Geometry.

TEST(VolumeGeometry, TransformsMapVoxelCentresAndInvert) {
  Volume v = random_volume({4, 5, 6}, 1);
  const Eigen::Affine3d T = v.T_ct_ijk();
  EXPECT_LE((T * Eigen::Vector3d::Zero() - v.origin_mm).norm(), 1e-12);
  const Eigen::Vector3d step_j = T * Eigen::Vector3d(0, 1, 0) - v.origin_mm;
  EXPECT_LE((step_j - v.direction.col(1) * v.spacing_mm[1]).norm(), 1e-12);
  const Eigen::Vector3d ijk(1.25, -3.5, 7.0);
  EXPECT_LE((v.T_ijk_ct() * (T * ijk) - ijk).norm(), 1e-12);
  EXPECT_LE((v.T_ijk_ct().matrix() * T.matrix() - Eigen::Matrix4d::Identity()).cwiseAbs().maxCoeff(), 1e-12);
}

TEST(VolumeGeometry, CenterIsMidpointOfFirstAndLastVoxelCentres) {
  Volume v = random_volume({4, 5, 7}, 2);
  const Eigen::Vector3d first = v.T_ct_ijk() * Eigen::Vector3d(0, 0, 0);
  const Eigen::Vector3d last = v.T_ct_ijk() * Eigen::Vector3d(3, 4, 6);
  EXPECT_LE((v.center_ct_mm() - 0.5 * (first + last)).norm(), 1e-12);
  EXPECT_LE((v.extent_mm() - Eigen::Vector3d(2.8, 6.5, 14.7)).norm(), 1e-12);
}

TEST(ValidateGeometry, AcceptsObliqueUnitDirection) {
  const Volume v = random_volume({3, 3, 3}, 3, true);
  EXPECT_NO_THROW(validate_geometry("x", v.dims, v.spacing_mm, v.direction, v.origin_mm, 4));
}

TEST(ValidateGeometry, RejectsNonPositiveDims) {
  const Eigen::Matrix3d I = Eigen::Matrix3d::Identity();
  EXPECT_TRUE(fails_with(
      [&] {
        validate_geometry("f.mha", {4, 0, 4}, {1, 1, 1}, I, {0, 0, 0}, 4);
      },
      "f.mha", "every dimension must be positive"));
  EXPECT_TRUE(fails_with(
      [&] {
        validate_geometry("f.mha", {4, 4, -2}, {1, 1, 1}, I, {0, 0, 0}, 4);
      },
      "f.mha", "every dimension must be positive"));
}

TEST(ValidateGeometry, RejectsVoxelCountOverflow) {
  const Eigen::Matrix3d I = Eigen::Matrix3d::Identity();
  EXPECT_TRUE(fails_with(
      [&] {
        validate_geometry("f.mha", {4000000000, 4000000000, 4000000000}, {1, 1, 1}, I, {0, 0, 0}, 4);
      },
      "f.mha", "overflows"));
  // The count fits but the byte count does not.
  EXPECT_TRUE(fails_with(
      [&] {
        validate_geometry("f.mha", {2097152, 2097152, 2097152}, {1, 1, 1}, I, {0, 0, 0}, 4);
      },
      "f.mha", "overflows"));
}

TEST(ValidateGeometry, RejectsSizeBeyondPhysicalMemory) {
  const Eigen::Matrix3d I = Eigen::Matrix3d::Identity();
  EXPECT_TRUE(fails_with(
      [&] {
        validate_geometry("f.mha", {100000, 100000, 100000}, {1, 1, 1}, I, {0, 0, 0}, 4);
      },
      "f.mha", "GiB, machine has"));
}

TEST(ValidateGeometry, RejectsBadSpacing) {
  test::FpTrap trap;  // NaN must be caught without an FP exception
  const Eigen::Matrix3d I = Eigen::Matrix3d::Identity();
  const double nan = std::numeric_limits<double>::quiet_NaN();
  const double inf = std::numeric_limits<double>::infinity();
  for (const Eigen::Vector3d& s : {Eigen::Vector3d(0, 1, 1), Eigen::Vector3d(1, -1, 1),
                                   Eigen::Vector3d(1, 1, nan), Eigen::Vector3d(inf, 1, 1)}) {
    EXPECT_TRUE(fails_with(
        [&] {
          validate_geometry("f.nrrd", {2, 2, 2}, s, I, {0, 0, 0}, 4);
        },
        "f.nrrd", "invalid spacing"));
  }
}

TEST(ValidateGeometry, RejectsBadDirection) {
  Eigen::Matrix3d nan_dir = Eigen::Matrix3d::Identity();
  nan_dir(1, 2) = std::numeric_limits<double>::quiet_NaN();
  EXPECT_TRUE(fails_with(
      [&] {
        validate_geometry("f", {2, 2, 2}, {1, 1, 1}, nan_dir, {0, 0, 0}, 4);
      },
      "f", "non-finite"));
  Eigen::Matrix3d singular = Eigen::Matrix3d::Identity();
  singular.col(2) = singular.col(0);
  EXPECT_TRUE(fails_with(
      [&] {
        validate_geometry("f", {2, 2, 2}, {1, 1, 1}, singular, {0, 0, 0}, 4);
      },
      "f", "singular"));
  Eigen::Matrix3d long_axis = Eigen::Matrix3d::Identity();
  long_axis(0, 0) = 1.01;
  EXPECT_TRUE(fails_with(
      [&] {
        validate_geometry("f", {2, 2, 2}, {1, 1, 1}, long_axis, {0, 0, 0}, 4);
      },
      "f", "expected unit length"));
  Eigen::Matrix3d nearly_unit = Eigen::Matrix3d::Identity();
  nearly_unit(0, 0) = 1.0005;  // within the 1e-3 tolerance
  EXPECT_NO_THROW(validate_geometry("f", {2, 2, 2}, {1, 1, 1}, nearly_unit, {0, 0, 0}, 4));
}

TEST(ValidateGeometry, RejectsNonFiniteOrigin) {
  EXPECT_TRUE(fails_with(
      [&] {
        validate_geometry("f", {2, 2, 2}, {1, 1, 1}, Eigen::Matrix3d::Identity(),
                          {0, std::numeric_limits<double>::infinity(), 0}, 4);
      },
      "f", "origin"));
}

TEST(PhysicalMemory, IsPlausible) {
  const uint64_t bytes = physical_memory_bytes();
  EXPECT_GT(bytes, uint64_t{256} << 20);
  EXPECT_LT(bytes, uint64_t{1} << 50);
}

// ---------------------------------------------------------------------------------------------
// Attenuation.

TEST(Attenuation, HuBecomesMuWithClampAtZero) {
  Volume v;
  v.dims = {6, 1, 1};
  v.data = {-1000.0f, 0.0f, 1000.0f, -1200.0f, 250.0f, 3000.0f};
  const double mu_water = 0.0195;
  apply_attenuation(v, AttenuationModel::HU, mu_water);
  EXPECT_EQ(v.data[0], 0.0f);
  EXPECT_EQ(v.data[1], static_cast<float>(mu_water));
  EXPECT_EQ(v.data[2], static_cast<float>(2 * mu_water));
  EXPECT_EQ(v.data[3], 0.0f);  // below air: clamped, never negative
  EXPECT_EQ(v.data[4], static_cast<float>(mu_water * 1.25));
  EXPECT_EQ(v.data[5], static_cast<float>(mu_water * 4.0));
}

TEST(Attenuation, MuModelLeavesValuesUnchanged) {
  Volume v;
  v.dims = {3, 1, 1};
  v.data = {-0.5f, 0.0f, 0.02f};
  apply_attenuation(v, AttenuationModel::Mu, 0.02);
  EXPECT_EQ(v.data, (std::vector<float>{-0.5f, 0.0f, 0.02f}));
}

TEST(Attenuation, RejectsBadMuWater) {
  Volume v;
  v.dims = {1, 1, 1};
  v.data = {0.0f};
  v.source = "scan.nii";
  for (double mu :
       {0.0, -0.02, std::numeric_limits<double>::quiet_NaN(), std::numeric_limits<double>::infinity()}) {
    EXPECT_TRUE(fails_with([&] { apply_attenuation(v, AttenuationModel::HU, mu); }, "scan.nii", "mu_water"));
  }
}

// ---------------------------------------------------------------------------------------------
// Dispatch.

TEST(ReadVolume, UnknownExtension) {
  const fs::path path = test::scratch_dir() / "scan.dcm";
  write_bytes(path, Bytes(10, 0));
  EXPECT_TRUE(read_fails(
      path, "unsupported file extension '.dcm' (supported: .nii, .nii.gz, .mha, .mhd, .nrrd, .nhdr)"));
}

TEST(ReadVolume, MissingFile) {
  const fs::path path = test::scratch_dir() / "absent.nii.gz";
  EXPECT_TRUE(read_fails(path, "file not found"));
}

TEST(ReadVolume, DirectoryIsNotAnImage) {
  const fs::path path = test::scratch_dir() / "folder.mha";
  fs::create_directories(path);
  EXPECT_TRUE(read_fails(path, "is a directory"));
}

TEST(ReadVolume, ExtensionMatchIsCaseInsensitive) {
  const fs::path path = test::scratch_dir() / "UPPER.NII";
  write_bytes(path, concat(nifti_header(NiftiSpec{}), float_bytes({1, 2, 3, 4})));
  EXPECT_EQ(read_volume(path).data, (std::vector<float>{1, 2, 3, 4}));
}

// ---------------------------------------------------------------------------------------------
// Real CT scans (shared data; skipped when absent outside CI).

// srow translation parsed independently of the reader, from the decompressed header bytes.
Eigen::Vector3d sform_translation(const fs::path& path, int16_t& sform_code) {
  gzFile f = gzopen(path.c_str(), "rb");
  EXPECT_NE(f, nullptr);
  unsigned char header[348];
  EXPECT_EQ(gzread(f, header, sizeof header), 348);
  gzclose(f);
  std::memcpy(&sform_code, header + 254, 2);
  Eigen::Vector3d t;
  for (int r = 0; r < 3; ++r) {
    float value;
    std::memcpy(&value, header + 280 + 16 * r + 12, 4);
    t[r] = value;
  }
  return t;
}

void check_real_scan(const fs::path& path, std::array<int64_t, 3> dims, double spacing,
                     const char* stored_type, float hu_min, float hu_max) {
  const Volume v = read_volume(path);
  EXPECT_EQ(v.format, "nifti");
  EXPECT_EQ(v.stored_type, stored_type);
  EXPECT_EQ(v.dims, dims);
  EXPECT_LE((v.spacing_mm - Eigen::Vector3d::Constant(spacing)).cwiseAbs().maxCoeff(), 1e-9);
  EXPECT_LE((v.extent_mm() - Eigen::Vector3d(dims[0], dims[1], dims[2]) * spacing).cwiseAbs().maxCoeff(),
            1e-6);
  const auto [lo, hi] = std::minmax_element(v.data.begin(), v.data.end());
  EXPECT_EQ(*lo, hu_min);
  EXPECT_EQ(*hi, hu_max);
  int16_t sform_code = 0;
  const Eigen::Vector3d t = sform_translation(path, sform_code);
  EXPECT_EQ(sform_code, 2);
  EXPECT_LE((v.origin_mm - Eigen::Vector3d(-t.x(), -t.y(), t.z())).cwiseAbs().maxCoeff(), 1e-9);
  // Axis-aligned: each direction column is a signed unit axis.
  EXPECT_LE((v.direction.cwiseAbs() - Eigen::Matrix3d::Identity()).cwiseAbs().maxCoeff(), 1e-12);
}

TEST(RealData, AbdomenPelvisLoads) {
  DRRLAB_REQUIRE_DATA(path, "abdomen_pelvis_ct_3mm.nii.gz");
  check_real_scan(path, {122, 101, 112}, 3.0, "int32", -1207.0f, 3382.0f);
}

TEST(RealData, ChestLoads) {
  DRRLAB_REQUIRE_DATA(path, "chest_ct_1p5mm.nii.gz");
  check_real_scan(path, {120, 126, 164}, 1.5, "int16", -1078.0f, 3343.0f);
}

}  // namespace
}  // namespace drrlab
