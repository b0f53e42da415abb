// Shared fixtures of the volume reader/writer tests (tests/volume_test.cpp, volume_io_test.cpp,
// nifti_test.cpp, metaimage_test.cpp, nrrd_test.cpp): byte-level builders of hand-made files (not
// the writers under test), the stored-type table, random oblique volumes and the checks.
#pragma once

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
#include "core/volume.h"
#include "tests/test_util.h"

namespace drrlab::volume_fixtures {

namespace fs = std::filesystem;
using Bytes = std::vector<unsigned char>;

// ---------------------------------------------------------------------------------------------
// Helpers.

inline void write_bytes(const fs::path& path, const Bytes& bytes) {
  fs::create_directories(path.parent_path());
  std::ofstream out(path, std::ios::binary);
  out.write(reinterpret_cast<const char*>(bytes.data()), static_cast<std::streamsize>(bytes.size()));
  ASSERT_TRUE(out.good()) << path;
}

inline Bytes read_bytes(const fs::path& path) {
  std::ifstream in(path, std::ios::binary);
  return Bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
}

inline Bytes text_bytes(const std::string& s) { return Bytes(s.begin(), s.end()); }

inline Bytes concat(Bytes a, const Bytes& b) {
  a.insert(a.end(), b.begin(), b.end());
  return a;
}

// window_bits 15: zlib stream; 31: gzip stream.
inline Bytes deflate_bytes(const Bytes& in, int window_bits) {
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
inline Bytes gzip_bytes(const Bytes& in) { return deflate_bytes(in, 31); }

template <typename T>
inline void put_value(Bytes& out, T value, bool big_endian) {
  unsigned char raw[sizeof(T)];
  std::memcpy(raw, &value, sizeof(T));
  if (big_endian) std::reverse(raw, raw + sizeof(T));
  out.insert(out.end(), raw, raw + sizeof(T));
}

inline Bytes float_bytes(const std::vector<float>& values, bool big_endian = false) {
  Bytes out;
  for (float v : values) put_value(out, v, big_endian);
  return out;
}

// True when reading `path` throws drrlab::Error whose one-line message starts with the path
// and contains `phrase`.
inline ::testing::AssertionResult fails_with(const std::function<void()>& action, const fs::path& path,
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

inline ::testing::AssertionResult read_fails(const fs::path& path, const std::string& phrase) {
  return fails_with([&] { (void)read_volume(path); }, path, phrase);
}

// Oblique, anisotropic geometry with random float data that includes the awkward values
// (negative zero, denormals, extremes) a bitwise round trip must keep.
inline Volume random_volume(std::array<int64_t, 3> dims, uint32_t seed, bool left_handed = false) {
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

inline void expect_same_data(const Volume& a, const Volume& b) {
  ASSERT_EQ(a.data.size(), b.data.size());
  EXPECT_EQ(std::memcmp(a.data.data(), b.data.data(), a.data.size() * sizeof(float)), 0)
      << "data differ bitwise";
}

inline void expect_same_geometry(const Volume& expected, const Volume& actual, double tolerance) {
  EXPECT_EQ(expected.dims, actual.dims);
  EXPECT_LE((expected.spacing_mm - actual.spacing_mm).cwiseAbs().maxCoeff(), tolerance)
      << actual.spacing_mm.transpose();
  EXPECT_LE((expected.direction - actual.direction).cwiseAbs().maxCoeff(), tolerance) << "\n"
                                                                                      << actual.direction;
  EXPECT_LE((expected.origin_mm - actual.origin_mm).cwiseAbs().maxCoeff(), tolerance)
      << actual.origin_mm.transpose();
}

// Nothing but `names` in `dir`: writers leave no temporary behind.
inline void expect_folder_holds(const fs::path& dir, std::vector<std::string> names) {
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
inline Bytes nifti_header(const NiftiSpec& s) {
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
inline fs::path write_float_nifti(const fs::path& path, const NiftiSpec& spec,
                                  const std::vector<float>& values, bool gzip = false) {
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

inline const std::vector<TypeCase>& type_cases() {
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
inline void encode_as(Bytes& out, const std::vector<double>& values, bool big, std::vector<float>& expected) {
  for (double v : values) {
    const T stored = static_cast<T>(v);
    put_value(out, stored, big);
    expected.push_back(static_cast<float>(stored));
  }
}

// Raw bytes of `values` in the stored type; `expected` gets the floats a reader must produce.
inline Bytes encode(Stored type, const std::vector<double>& values, bool big, std::vector<float>& expected) {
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

inline std::vector<TypeOrder> all_type_params() {
  std::vector<TypeOrder> params;
  for (size_t n = 0; n < type_cases().size(); ++n) {
    params.push_back({n, false});
    params.push_back({n, true});
  }
  return params;
}

inline std::string type_param_name(const ::testing::TestParamInfo<TypeOrder>& info) {
  return std::string(type_cases()[info.param.case_index].name) + (info.param.big_endian ? "_big" : "_little");
}

}  // namespace drrlab::volume_fixtures
