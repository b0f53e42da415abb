// Volume geometry, attenuation and the NIfTI / MetaImage / NRRD readers and writers.
//
// Files are built byte by byte here (not with the writers under test) so each reader is checked
// against the formats as specified, and every bad input is its own test with the phrase the
// message must carry.
#include "core/volume.h"

#include <gtest/gtest.h>
#include <zlib.h>

#include <Eigen/Geometry>
#include <algorithm>
#include <cfloat>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <functional>
#include <limits>
#include <random>
#include <string>
#include <vector>

#include "core/error.h"
#include "tests/test_util.h"

namespace drrlab {
namespace {

namespace fs = std::filesystem;
using Bytes = std::vector<unsigned char>;

// ---------------------------------------------------------------------------------------------
// Helpers.

void write_bytes(const fs::path& path, const Bytes& bytes) {
  fs::create_directories(path.parent_path());
  std::ofstream out(path, std::ios::binary);
  out.write(reinterpret_cast<const char*>(bytes.data()), static_cast<std::streamsize>(bytes.size()));
  ASSERT_TRUE(out.good()) << path;
}

Bytes read_bytes(const fs::path& path) {
  std::ifstream in(path, std::ios::binary);
  return Bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
}

Bytes text_bytes(const std::string& s) { return Bytes(s.begin(), s.end()); }

Bytes concat(Bytes a, const Bytes& b) {
  a.insert(a.end(), b.begin(), b.end());
  return a;
}

// window_bits 15: zlib stream; 31: gzip stream.
Bytes deflate_bytes(const Bytes& in, int window_bits) {
  z_stream s{};
  EXPECT_EQ(deflateInit2(&s, 6, Z_DEFLATED, window_bits, 8, Z_DEFAULT_STRATEGY), Z_OK);
  Bytes out(deflateBound(&s, static_cast<uLong>(in.size())) + 64);
  s.next_in = const_cast<unsigned char*>(in.data());
  s.avail_in = static_cast<uInt>(in.size());
  s.next_out = out.data();
  s.avail_out = static_cast<uInt>(out.size());
  EXPECT_EQ(deflate(&s, Z_FINISH), Z_STREAM_END);
  out.resize(s.total_out);
  deflateEnd(&s);
  return out;
}
Bytes gzip_bytes(const Bytes& in) { return deflate_bytes(in, 31); }

template <typename T>
void put_value(Bytes& out, T value, bool big_endian) {
  unsigned char raw[sizeof(T)];
  std::memcpy(raw, &value, sizeof(T));
  if (big_endian) std::reverse(raw, raw + sizeof(T));
  out.insert(out.end(), raw, raw + sizeof(T));
}

Bytes float_bytes(const std::vector<float>& values, bool big_endian = false) {
  Bytes out;
  for (float v : values) put_value(out, v, big_endian);
  return out;
}

// True when reading `path` throws drrlab::Error whose one-line message starts with the path
// and contains `phrase`.
::testing::AssertionResult fails_with(const std::function<void()>& action, const fs::path& path,
                                      const std::string& phrase) {
  try {
    action();
  } catch (const Error& e) {
    const std::string what = e.what();
    if (what.rfind(path.string() + ": ", 0) != 0) {
      return ::testing::AssertionFailure() << "message does not start with the path: " << what;
    }
    if (what.find('\n') != std::string::npos)
      return ::testing::AssertionFailure() << "multi-line message: " << what;
    if (what.find(phrase) == std::string::npos) {
      return ::testing::AssertionFailure() << "message lacks '" << phrase << "': " << what;
    }
    return ::testing::AssertionSuccess() << what;
  } catch (const std::exception& e) {
    return ::testing::AssertionFailure() << "not a drrlab::Error: " << e.what();
  }
  return ::testing::AssertionFailure() << "no error thrown";
}

::testing::AssertionResult read_fails(const fs::path& path, const std::string& phrase) {
  return fails_with([&] { (void)read_volume(path); }, path, phrase);
}

// Oblique, anisotropic geometry with random float data that includes the awkward values
// (negative zero, denormals, extremes) a bitwise round trip must keep.
Volume random_volume(std::array<int64_t, 3> dims, uint32_t seed, bool left_handed = false) {
  Volume v;
  v.dims = dims;
  v.spacing_mm = Eigen::Vector3d(0.7, 1.3, 2.1);
  Eigen::Matrix3d rotation = Eigen::AngleAxisd(0.4, Eigen::Vector3d(1, 2, 3).normalized()).toRotationMatrix();
  if (left_handed) rotation.col(2) *= -1.0;
  v.direction = rotation;
  v.origin_mm = Eigen::Vector3d(-120.25, 33.5, 401.125);
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> hu(-2000.0f, 4000.0f);
  v.data.resize(static_cast<size_t>(v.voxel_count()));
  for (auto& x : v.data) x = hu(rng);
  const float specials[] = {-0.0f, std::numeric_limits<float>::denorm_min(), FLT_MAX, -FLT_MAX, FLT_MIN,
                            1e-30f};
  for (size_t n = 0; n < std::size(specials) && n < v.data.size(); ++n) v.data[n] = specials[n];
  return v;
}

void expect_same_data(const Volume& a, const Volume& b) {
  ASSERT_EQ(a.data.size(), b.data.size());
  EXPECT_EQ(std::memcmp(a.data.data(), b.data.data(), a.data.size() * sizeof(float)), 0)
      << "data differ bitwise";
}

void expect_same_geometry(const Volume& expected, const Volume& actual, double tolerance) {
  EXPECT_EQ(expected.dims, actual.dims);
  EXPECT_LE((expected.spacing_mm - actual.spacing_mm).cwiseAbs().maxCoeff(), tolerance)
      << actual.spacing_mm.transpose();
  EXPECT_LE((expected.direction - actual.direction).cwiseAbs().maxCoeff(), tolerance) << "\n"
                                                                                      << actual.direction;
  EXPECT_LE((expected.origin_mm - actual.origin_mm).cwiseAbs().maxCoeff(), tolerance)
      << actual.origin_mm.transpose();
}

// Nothing but `names` in `dir`: writers leave no temporary behind.
void expect_folder_holds(const fs::path& dir, std::vector<std::string> names) {
  std::vector<std::string> found;
  for (const auto& entry : fs::directory_iterator(dir)) found.push_back(entry.path().filename().string());
  std::sort(found.begin(), found.end());
  std::sort(names.begin(), names.end());
  EXPECT_EQ(found, names);
}

// ---------------------------------------------------------------------------------------------
// Hand-built NIfTI-1 headers.

struct NiftiSpec {
  int32_t sizeof_hdr = 348;
  std::array<int16_t, 8> dim{3, 2, 2, 1, 1, 1, 1, 1};
  int16_t datatype = 16;
  int16_t bitpix = 32;
  std::array<float, 8> pixdim{1, 1, 1, 1, 0, 0, 0, 0};
  float vox_offset = 352;
  float scl_slope = 0;
  float scl_inter = 0;
  int16_t qform_code = 0;
  int16_t sform_code = 0;
  std::array<float, 3> quatern{0, 0, 0};
  std::array<float, 3> qoffset{0, 0, 0};
  std::array<std::array<float, 4>, 3> srow{};
  std::string magic{"n+1\0", 4};
  bool big_endian = false;
};

// Header bytes up to vox_offset (or 352 when vox_offset points inside the header).
Bytes nifti_header(const NiftiSpec& s) {
  Bytes h(s.vox_offset >= 352 ? static_cast<size_t>(s.vox_offset) : 352, 0);
  auto put = [&](size_t offset, auto value) {
    Bytes raw;
    put_value(raw, value, s.big_endian);
    std::copy(raw.begin(), raw.end(), h.begin() + static_cast<std::ptrdiff_t>(offset));
  };
  put(0, s.sizeof_hdr);
  for (int n = 0; n < 8; ++n) put(40 + 2 * n, s.dim[n]);
  put(70, s.datatype);
  put(72, s.bitpix);
  for (int n = 0; n < 8; ++n) put(76 + 4 * n, s.pixdim[n]);
  put(108, s.vox_offset);
  put(112, s.scl_slope);
  put(116, s.scl_inter);
  put(252, s.qform_code);
  put(254, s.sform_code);
  for (int n = 0; n < 3; ++n) put(256 + 4 * n, s.quatern[n]);
  for (int n = 0; n < 3; ++n) put(268 + 4 * n, s.qoffset[n]);
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 4; ++c) put(280 + 16 * r + 4 * c, s.srow[r][c]);
  std::copy(s.magic.begin(), s.magic.end(), h.begin() + 344);
  return h;
}

// A 2x2x1 float32 NIfTI with the given header tweaks and voxel values.
fs::path write_float_nifti(const fs::path& path, const NiftiSpec& spec, const std::vector<float>& values,
                           bool gzip = false) {
  Bytes file = concat(nifti_header(spec), float_bytes(values, spec.big_endian));
  write_bytes(path, gzip ? gzip_bytes(file) : file);
  return path;
}

// ---------------------------------------------------------------------------------------------
// Stored types, shared by the per-type tests of all three formats.

enum class Stored { U8, I8, I16, U16, I32, U32, I64, U64, F32, F64 };

struct TypeCase {
  Stored type;
  const char* name;  // Volume::stored_type
  int nifti_code;
  const char* metaimage;
  const char* nrrd;
  std::vector<double> values;  // exactly representable in the type
};

const std::vector<TypeCase>& type_cases() {
  static const std::vector<TypeCase> cases = {
      {Stored::U8, "uint8", 2, "MET_UCHAR", "uchar", {0, 1, 200, 255}},
      {Stored::I8, "int8", 256, "MET_CHAR", "signed char", {-128, -1, 0, 127}},
      {Stored::I16, "int16", 4, "MET_SHORT", "short", {-32768, -1000, 0, 32767}},
      {Stored::U16, "uint16", 512, "MET_USHORT", "ushort", {0, 1234, 40000, 65535}},
      {Stored::I32, "int32", 8, "MET_INT", "int", {-2147483648.0, -5, 7, 16777216}},
      {Stored::U32, "uint32", 768, "MET_UINT", "uint", {0, 3, 3000000000.0, 4294967040.0}},
      {Stored::I64,
       "int64",
       1024,
       "MET_LONG_LONG",
       "int64",
       {-1099511627776.0, -1, 12345, 9007199254740992.0}},
      {Stored::U64, "uint64", 1280, "MET_ULONG_LONG", "uint64", {0, 99, 1e15, 9223372036854775808.0}},
      {Stored::F32, "float32", 16, "MET_FLOAT", "float", {-1.5, 3.25e-20, 1e30, 0.1}},
      {Stored::F64, "float64", 64, "MET_DOUBLE", "double", {-2.5, 0.1, 1e30, 123456.789}},
  };
  return cases;
}

template <typename T>
void encode_as(Bytes& out, const std::vector<double>& values, bool big, std::vector<float>& expected) {
  for (double v : values) {
    const T stored = static_cast<T>(v);
    put_value(out, stored, big);
    expected.push_back(static_cast<float>(stored));
  }
}

// Raw bytes of `values` in the stored type; `expected` gets the floats a reader must produce.
Bytes encode(Stored type, const std::vector<double>& values, bool big, std::vector<float>& expected) {
  Bytes out;
  switch (type) {
    case Stored::U8:
      encode_as<uint8_t>(out, values, big, expected);
      break;
    case Stored::I8:
      encode_as<int8_t>(out, values, big, expected);
      break;
    case Stored::I16:
      encode_as<int16_t>(out, values, big, expected);
      break;
    case Stored::U16:
      encode_as<uint16_t>(out, values, big, expected);
      break;
    case Stored::I32:
      encode_as<int32_t>(out, values, big, expected);
      break;
    case Stored::U32:
      encode_as<uint32_t>(out, values, big, expected);
      break;
    case Stored::I64:
      encode_as<int64_t>(out, values, big, expected);
      break;
    case Stored::U64:
      encode_as<uint64_t>(out, values, big, expected);
      break;
    case Stored::F32:
      encode_as<float>(out, values, big, expected);
      break;
    case Stored::F64:
      encode_as<double>(out, values, big, expected);
      break;
  }
  return out;
}

struct TypeOrder {
  size_t case_index;
  bool big_endian;
};

std::vector<TypeOrder> all_type_params() {
  std::vector<TypeOrder> params;
  for (size_t n = 0; n < type_cases().size(); ++n) {
    params.push_back({n, false});
    params.push_back({n, true});
  }
  return params;
}

std::string type_param_name(const ::testing::TestParamInfo<TypeOrder>& info) {
  return std::string(type_cases()[info.param.case_index].name) + (info.param.big_endian ? "_big" : "_little");
}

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
// Writer round trips: data bit for bit, geometry to 1e-12 (NIfTI: its float32 header).

constexpr double kExact = 1e-12;
constexpr double kNiftiFloat = 1e-4;  // float32 srow: ~6e-8 relative on a 400 mm origin

void round_trip(const std::string& file_name,
                const std::function<void(const fs::path&, const Volume&)>& write, double tolerance,
                const std::string& format, std::vector<std::string> files, bool left_handed = false) {
  const fs::path dir = test::scratch_dir();
  const Volume v = random_volume({7, 5, 3}, 11, left_handed);
  write(dir / file_name, v);
  const Volume r = read_volume(dir / file_name);
  expect_same_geometry(v, r, tolerance);
  expect_same_data(v, r);
  EXPECT_EQ(r.format, format);
  EXPECT_EQ(r.stored_type, "float32");
  EXPECT_EQ(r.source, (dir / file_name).string());
  expect_folder_holds(dir, files);
}

TEST(RoundTrip, MetaImageMha) {
  round_trip("v.mha", [](const fs::path& p, const Volume& v) { write_metaimage(p, v); }, kExact, "metaimage",
             {"v.mha"});
}
TEST(RoundTrip, MetaImageMhaCompressed) {
  round_trip("v.mha", [](const fs::path& p, const Volume& v) { write_metaimage(p, v, true); }, kExact,
             "metaimage", {"v.mha"});
}
TEST(RoundTrip, MetaImageMhdRaw) {
  round_trip("v.mhd", [](const fs::path& p, const Volume& v) { write_metaimage(p, v); }, kExact, "metaimage",
             {"v.mhd", "v.raw"});
}
TEST(RoundTrip, MetaImageMhdCompressed) {
  round_trip("v.mhd", [](const fs::path& p, const Volume& v) { write_metaimage(p, v, true); }, kExact,
             "metaimage", {"v.mhd", "v.zraw"});
}
TEST(RoundTrip, NiftiNii) {
  round_trip("v.nii", [](const fs::path& p, const Volume& v) { write_nifti(p, v); }, kNiftiFloat, "nifti",
             {"v.nii"});
}
TEST(RoundTrip, NiftiNiiGz) {
  round_trip("v.nii.gz", [](const fs::path& p, const Volume& v) { write_nifti(p, v); }, kNiftiFloat, "nifti",
             {"v.nii.gz"});
}
TEST(RoundTrip, NiftiLeftHandedGrid) {
  round_trip(
      "v.nii.gz", [](const fs::path& p, const Volume& v) { write_nifti(p, v); }, kNiftiFloat, "nifti",
      {"v.nii.gz"}, true);
}
TEST(RoundTrip, NrrdRaw) {
  round_trip("v.nrrd", [](const fs::path& p, const Volume& v) { write_nrrd(p, v); }, kExact, "nrrd",
             {"v.nrrd"});
}
TEST(RoundTrip, NrrdGzip) {
  round_trip("v.nrrd", [](const fs::path& p, const Volume& v) { write_nrrd(p, v, true); }, kExact, "nrrd",
             {"v.nrrd"});
}
TEST(RoundTrip, NhdrDetachedRaw) {
  round_trip("v.nhdr", [](const fs::path& p, const Volume& v) { write_nrrd(p, v); }, kExact, "nrrd",
             {"v.nhdr", "v.raw"});
}
TEST(RoundTrip, NhdrDetachedGzip) {
  round_trip(
      "v.nhdr", [](const fs::path& p, const Volume& v) { write_nrrd(p, v, true); }, kExact, "nrrd",
      {"v.nhdr", "v.raw.gz"}, true);
}

// More than one 1 MiB chunk, in every writer and compressed reader path.
TEST(RoundTrip, VolumeLargerThanOneChunk) {
  const fs::path dir = test::scratch_dir();
  const Volume v = random_volume({130, 70, 41}, 5);  // 1.49 MB of float
  write_nifti(dir / "a.nii.gz", v);
  write_metaimage(dir / "b.mha", v, true);
  write_nrrd(dir / "c.nrrd", v, true);
  write_metaimage(dir / "d.mhd", v, false);
  for (const char* name : {"a.nii.gz", "b.mha", "c.nrrd", "d.mhd"}) {
    SCOPED_TRACE(name);
    const Volume r = read_volume(dir / name);
    expect_same_data(v, r);
    expect_same_geometry(v, r, std::string(name) == "a.nii.gz" ? kNiftiFloat : kExact);
  }
}

// The qform the NIfTI writer adds must say what the sform says (readers that prefer qform).
TEST(RoundTrip, NiftiQformAgreesWithSform) {
  const fs::path dir = test::scratch_dir();
  for (bool left_handed : {false, true}) {
    const Volume v = random_volume({4, 3, 2}, 9, left_handed);
    write_nifti(dir / "v.nii", v);
    Bytes file = read_bytes(dir / "v.nii");
    file[254] = 0;  // sform_code = 0: the reader falls back to the qform
    file[255] = 0;
    write_bytes(dir / "q.nii", file);
    const Volume r = read_volume(dir / "q.nii");
    expect_same_geometry(v, r, kNiftiFloat);
  }
}

TEST(Writers, OverwriteReplacesFileAndLeavesNoTemporary) {
  const fs::path dir = test::scratch_dir();
  write_nrrd(dir / "v.nrrd", random_volume({3, 3, 3}, 1));
  const Volume second = random_volume({2, 2, 2}, 2);
  write_nrrd(dir / "v.nrrd", second);
  expect_same_data(second, read_volume(dir / "v.nrrd"));
  expect_folder_holds(dir, {"v.nrrd"});
}

TEST(Writers, FailedRenameRemovesTemporaryAndNamesPath) {
  const fs::path dir = test::scratch_dir();
  fs::create_directories(dir / "v.nii");  // a folder where the file should go: rename must fail
  const Volume v = random_volume({2, 2, 2}, 1);
  EXPECT_TRUE(fails_with([&] { write_nifti(dir / "v.nii", v); }, dir / "v.nii", "rename failed"));
  EXPECT_TRUE(fs::is_empty(dir / "v.nii"));
  expect_folder_holds(dir, {"v.nii"});
}

TEST(Writers, MissingFolderNamesPath) {
  const fs::path dir = test::scratch_dir();
  const Volume v = random_volume({2, 2, 2}, 1);
  EXPECT_TRUE(fails_with([&] { write_metaimage(dir / "nope" / "v.mha", v); }, dir / "nope" / "v.mha",
                         "does not exist"));
  expect_folder_holds(dir, {});
}

TEST(Writers, RejectWrongExtensionAndInconsistentVolume) {
  const fs::path dir = test::scratch_dir();
  Volume v = random_volume({2, 2, 2}, 1);
  EXPECT_TRUE(fails_with([&] { write_nifti(dir / "v.mha", v); }, dir / "v.mha", ".nii"));
  EXPECT_TRUE(fails_with([&] { write_metaimage(dir / "v.nii", v); }, dir / "v.nii", ".mha"));
  EXPECT_TRUE(fails_with([&] { write_nrrd(dir / "v.raw", v); }, dir / "v.raw", ".nrrd"));
  v.data.pop_back();
  EXPECT_TRUE(fails_with([&] { write_nrrd(dir / "v.nrrd", v); }, dir / "v.nrrd", "7 values for 8 voxels"));
  expect_folder_holds(dir, {});
}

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
