// drrlab: NIfTI-1 (.nii, .nii.gz), reader and writer.
//
// NIfTI world coordinates are RAS: the reader negates the first two rows of the voxel-to-world
// affine to get ITK's LPS, the writer negates them back. Written files are float32 with sform
// and qform both set.
#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <optional>
#include <string>
#include <vector>

#include "core/error.h"
#include "core/volume.h"
#include "core/volume_io/byte_io.h"

namespace drrlab {

namespace fs = std::filesystem;
using namespace volume_io;  // byte sources and sinks, decoding, header helpers (byte_io.h)

namespace {

constexpr int kNiftiHeaderBytes = 348;

struct NiftiHeader {
  unsigned char bytes[kNiftiHeaderBytes];
  bool swap = false;

  template <typename T>
  T get(int offset) const {
    unsigned char b[sizeof(T)];
    for (size_t n = 0; n < sizeof(T); ++n) b[n] = bytes[offset + (swap ? sizeof(T) - 1 - n : n)];
    T v;
    std::memcpy(&v, b, sizeof(T));
    return v;
  }
  int16_t i16(int offset) const { return get<int16_t>(offset); }
  int32_t i32(int offset) const { return get<int32_t>(offset); }
  double f32(int offset) const { return static_cast<double>(get<float>(offset)); }
};

std::optional<ScalarType> nifti_type(int code) {
  switch (code) {
    case 2:
      return ScalarType::U8;
    case 4:
      return ScalarType::I16;
    case 8:
      return ScalarType::I32;
    case 16:
      return ScalarType::F32;
    case 64:
      return ScalarType::F64;
    case 256:
      return ScalarType::I8;
    case 512:
      return ScalarType::U16;
    case 768:
      return ScalarType::U32;
    case 1024:
      return ScalarType::I64;
    case 1280:
      return ScalarType::U64;
    default:
      return std::nullopt;
  }
}

std::string nifti_type_label(int code) {
  switch (code) {
    case 1:
      return " (binary)";
    case 32:
      return " (complex64)";
    case 128:
      return " (rgb24)";
    case 1536:
      return " (float128)";
    case 1792:
      return " (complex128)";
    case 2048:
      return " (complex256)";
    case 2304:
      return " (rgba32)";
    default:
      return "";
  }
}

bool file_starts_with_gzip_magic(const std::string& context, const fs::path& path) {
  FilePtr f = open_for_reading(context, path, "");
  unsigned char magic[2] = {0, 0};
  const size_t got = std::fread(magic, 1, 2, f.get());
  return got == 2 && magic[0] == 0x1f && magic[1] == 0x8b;
}
}  // namespace

Volume volume_io::read_nifti(const fs::path& path, const std::string& ctx) {
  const bool gzipped = file_starts_with_gzip_magic(ctx, path);
  GzSource gz(ctx, path);
  NiftiHeader h;
  std::memset(h.bytes, 0, sizeof h.bytes);
  const size_t got = gz.read(h.bytes, kNiftiHeaderBytes);
  if (got < 4) fail(ctx, "not a NIfTI-1 file: only " + std::to_string(got) + " bytes" + gz.end_note());

  const int32_t sizeof_hdr = h.i32(0);
  const auto swapped = static_cast<int32_t>(__builtin_bswap32(static_cast<uint32_t>(sizeof_hdr)));
  if (sizeof_hdr == 540 || swapped == 540)
    fail(ctx, "NIfTI-2 not supported (sizeof_hdr 540); convert to NIfTI-1");
  if (sizeof_hdr == kNiftiHeaderBytes) {
    h.swap = false;
  } else if (swapped == kNiftiHeaderBytes) {
    h.swap = true;
  } else {
    fail(ctx, "not a NIfTI-1 file (sizeof_hdr is " + std::to_string(sizeof_hdr) + ", expected 348)");
  }
  if (got < static_cast<size_t>(kNiftiHeaderBytes)) {
    fail(ctx, "truncated header: got " + std::to_string(got) + " of 348 bytes" + gz.end_note());
  }
  const std::string magic(reinterpret_cast<const char*>(h.bytes + 344), 4);
  if (magic == std::string("ni1\0", 4)) fail(ctx, "two-file NIfTI-1 (.hdr/.img pair) is not supported");
  if (magic != std::string("n+1\0", 4)) fail(ctx, "not a NIfTI-1 file (magic " + printable(magic) + ")");

  // dim[0] is the number of dimensions; trailing singleton dimensions (a 1-frame 4-D file) are fine.
  const int dim0 = h.i16(40);
  if (dim0 < 3 || dim0 > 7) fail(ctx, "expected a 3-D image, dim[0] is " + std::to_string(dim0));
  for (int d = 4; d <= dim0; ++d) {
    const int extent = h.i16(40 + 2 * d);
    if (extent != 1) {
      fail(ctx, "expected a 3-D image, dim[" + std::to_string(d) + "] is " + std::to_string(extent) +
                    " (only 3-D volumes are supported)");
    }
  }
  Volume v;
  v.dims = {h.i16(42), h.i16(44), h.i16(46)};

  const int datatype = h.i16(70);
  const auto type = nifti_type(datatype);
  if (!type) fail(ctx, "unsupported NIfTI datatype " + std::to_string(datatype) + nifti_type_label(datatype));

  const double vox_offset = h.f32(108);
  if (!std::isfinite(vox_offset) || vox_offset < kNiftiHeaderBytes || vox_offset != std::floor(vox_offset) ||
      vox_offset > 1e15) {
    fail(ctx, "invalid vox_offset " + std::to_string(vox_offset) + " (must be an integer >= 348)");
  }
  const auto data_offset = static_cast<int64_t>(vox_offset);

  // nifti1.h: scaling applies when scl_slope is non-zero; a 1/0 pair is the identity and
  // skipping it keeps float data bit for bit (1 * -0.0 + 0 would be +0.0).
  Scaling scaling;
  const double slope = h.f32(112);
  double intercept = h.f32(116);
  if (!std::isfinite(intercept)) intercept = 0;
  if (std::isfinite(slope) && slope != 0 && !(slope == 1 && intercept == 0)) {
    scaling = {true, slope, intercept};
  }

  // Orientation, ITK's order of preference: sform, then qform, then pixdim alone. The affine
  // maps (i, j, k, 1) to RAS millimetres.
  const int qform_code = h.i16(252);
  const int sform_code = h.i16(254);
  double pixdim[8];
  for (int n = 0; n < 8; ++n) pixdim[n] = h.f32(76 + 4 * n);
  Eigen::Matrix<double, 3, 4> affine = Eigen::Matrix<double, 3, 4>::Zero();
  if (sform_code > 0) {
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 4; ++c) affine(r, c) = h.f32(280 + 16 * r + 4 * c);
  } else if (qform_code > 0) {
    // nifti1.h method 2: unit quaternion (a, b, c, d) with a = sqrt(1 - b^2 - c^2 - d^2), the
    // k axis flipped when qfac (pixdim[0]) is negative. Column scales use pixdim as stored, so a
    // zero or NaN pixdim is reported as bad spacing instead of being replaced by 1.
    double b = h.f32(256), c = h.f32(260), d = h.f32(264);
    double a = 1.0 - (b * b + c * c + d * d);
    if (a < 1e-7) {  // b, c, d already (nearly) unit: a 180-degree rotation
      const double norm = std::sqrt(b * b + c * c + d * d);
      if (norm > 0) {
        b /= norm;
        c /= norm;
        d /= norm;
      }
      a = 0;
    } else {
      a = std::sqrt(a);
    }
    Eigen::Matrix3d R;
    R << a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c),  //
        2 * (b * c + a * d), a * a + c * c - b * b - d * d, 2 * (c * d - a * b),   //
        2 * (b * d - a * c), 2 * (c * d + a * b), a * a + d * d - c * c - b * b;
    const double qfac = pixdim[0] < 0 ? -1.0 : 1.0;
    const Eigen::Vector3d scale(pixdim[1], pixdim[2], qfac * pixdim[3]);
    affine.leftCols<3>() = R * scale.asDiagonal();
    affine.col(3) = Eigen::Vector3d(h.f32(268), h.f32(272), h.f32(276));
  } else {
    // nifti1.h method 1 (no orientation): scanner-less grid; ITK still applies the RAS->LPS flip.
    affine(0, 0) = pixdim[1];
    affine(1, 1) = pixdim[2];
    affine(2, 2) = pixdim[3];
  }
  // RAS -> LPS: x and y change sign.
  affine.row(0) *= -1.0;
  affine.row(1) *= -1.0;
  split_steps(affine.leftCols<3>(), v.spacing_mm, v.direction);
  v.origin_mm = affine.col(3);
  validate_geometry(ctx, v.dims, v.spacing_mm, v.direction, v.origin_mm, sizeof(float));

  const int64_t expected = v.voxel_count() * type_bytes(*type);
  const bool swap = h.swap;
  if (!gzipped) {
    FilePtr f = open_for_reading(ctx, path, "");
    const int64_t size = file_size(ctx, f.get());
    check_raw_size(ctx, expected, size - data_offset);
    FileSource source(ctx, f.get(), data_offset);
    decode_voxels(source, ctx, *type, swap, scaling, false, v);
  } else {
    // The extension area between the header and vox_offset is skipped unread.
    std::vector<unsigned char> skip(
        static_cast<size_t>(std::min<int64_t>(data_offset - kNiftiHeaderBytes, 1 << 20)));
    int64_t left = data_offset - kNiftiHeaderBytes;
    while (left > 0) {
      const size_t want = static_cast<size_t>(std::min<int64_t>(left, static_cast<int64_t>(skip.size())));
      if (gz.read(skip.data(), want) < want) fail_truncated(ctx, expected, 0, gz.end_note());
      left -= static_cast<int64_t>(want);
    }
    decode_voxels(gz, ctx, *type, swap, scaling, true, v);
  }
  check_finite(ctx, v);
  v.format = "nifti";
  v.stored_type = type_name(*type);
  v.source = path.string();
  return v;
}

void write_nifti(const fs::path& path, const Volume& volume) {
  const std::string ctx = path.string();
  const std::string name = lower(path.filename().string());
  const bool gz = ends_with(name, ".nii.gz");
  if (!gz && !ends_with(name, ".nii")) fail(ctx, "NIfTI files must end in .nii or .nii.gz");
  check_writable(path, volume);
  for (int a = 0; a < 3; ++a) {
    if (volume.dims[a] > 32767) {
      fail(ctx, "dimension " + std::to_string(volume.dims[a]) + " exceeds the NIfTI-1 limit of 32767");
    }
  }

  unsigned char h[352] = {};  // header + 4-byte extension flag (no extensions)
  auto put = [&](int offset, auto value) { std::memcpy(h + offset, &value, sizeof value); };
  static_assert(!kHostIsBigEndian, "write_nifti writes host byte order and assumes little-endian");
  put(0, int32_t{348});
  put(40, int16_t{3});
  for (int a = 0; a < 3; ++a) put(42 + 2 * a, static_cast<int16_t>(volume.dims[a]));
  for (int d = 4; d < 8; ++d) put(40 + 2 * d, int16_t{1});
  put(70, int16_t{16});  // float32
  put(72, int16_t{32});

  // LPS -> RAS: negate the first two rows of the voxel-to-world affine.
  const Eigen::Vector3d flip(-1, -1, 1);
  const Eigen::Matrix3d steps_ras = flip.asDiagonal() * volume.direction * volume.spacing_mm.asDiagonal();
  const Eigen::Vector3d origin_ras = flip.cwiseProduct(volume.origin_mm);

  // qform: rotation quaternion, with qfac = -1 absorbing a left-handed grid.
  Eigen::Matrix3d rotation = flip.asDiagonal() * volume.direction;
  float qfac = 1;
  if (rotation.determinant() < 0) {
    qfac = -1;
    rotation.col(2) *= -1.0;
  }
  // Nearest rotation (the direction may be slightly non-orthogonal): polar factor via SVD.
  Eigen::JacobiSVD<Eigen::Matrix3d> svd(rotation, Eigen::ComputeFullU | Eigen::ComputeFullV);
  Eigen::Quaterniond q(Eigen::Matrix3d(svd.matrixU() * svd.matrixV().transpose()));
  if (q.w() < 0) q.coeffs() *= -1.0;  // NIfTI stores b, c, d and implies a >= 0

  put(76, qfac);
  for (int a = 0; a < 3; ++a) put(80 + 4 * a, static_cast<float>(volume.spacing_mm[a]));
  for (int d = 4; d < 8; ++d) put(76 + 4 * d, 1.0f);
  put(108, 352.0f);  // vox_offset
  put(112, 0.0f);    // scl_slope 0: values are stored as they are
  put(116, 0.0f);
  h[123] = 2;  // xyzt_units: millimetres
  std::memcpy(h + 148, "drrlab", 6);
  put(252, int16_t{1});  // qform_code: scanner
  put(254, int16_t{1});  // sform_code: scanner
  put(256, static_cast<float>(q.x()));
  put(260, static_cast<float>(q.y()));
  put(264, static_cast<float>(q.z()));
  for (int r = 0; r < 3; ++r) put(268 + 4 * r, static_cast<float>(origin_ras[r]));
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 3; ++c) put(280 + 16 * r + 4 * c, static_cast<float>(steps_ras(r, c)));
    put(280 + 16 * r + 12, static_cast<float>(origin_ras[r]));
  }
  std::memcpy(h + 344, "n+1\0", 4);

  AtomicOutput out(path);
  if (gz) {
    Deflater deflater(ctx, 15 + 16, [&](const unsigned char* d, size_t n) { out.write(d, n); });
    deflater.write(h, sizeof h);
    emit_voxels_le(volume, [&](const unsigned char* d, size_t n) { deflater.write(d, n); });
    deflater.finish();
  } else {
    out.write(h, sizeof h);
    write_payload(out, volume, 0, ctx);
  }
  out.rename();
}

}  // namespace drrlab
