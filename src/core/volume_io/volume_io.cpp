// Hand-written readers and writers for NIfTI-1, MetaImage and NRRD (zlib only, no ITK):
// read_volume() picks the reader by extension; each format's reader and writer live in
// nifti.cpp, metaimage.cpp and nrrd.cpp, what they share in byte_io.h.
//
// Geometry follows ITK exactly so the CT frame is LPS millimetres as ITK would report it:
// NIfTI world coordinates are RAS and get their first two rows negated; MetaImage is LPS
// already; NRRD is converted from its named space. Voxel data is streamed in 1 MiB chunks
// straight into the float buffer, so a volume is held in memory once, never twice.
#include <filesystem>
#include <string>
#include <system_error>

#include "core/error.h"
#include "core/volume.h"
#include "core/volume_io/byte_io.h"

namespace drrlab {

namespace fs = std::filesystem;
using namespace volume_io;  // byte sources and sinks, decoding, header helpers (byte_io.h)

Volume read_volume(const fs::path& path) {
  const std::string ctx = path.string();
  const std::string name = lower(path.filename().string());
  enum class Kind { Nifti, Meta, Nrrd, Nhdr } kind;
  if (ends_with(name, ".nii") || ends_with(name, ".nii.gz")) {
    kind = Kind::Nifti;
  } else if (ends_with(name, ".mha") || ends_with(name, ".mhd")) {
    kind = Kind::Meta;
  } else if (ends_with(name, ".nrrd")) {
    kind = Kind::Nrrd;
  } else if (ends_with(name, ".nhdr")) {
    kind = Kind::Nhdr;
  } else {
    fail(ctx, "unsupported file extension " + printable(path.extension().string()) +
                  " (supported: .nii, .nii.gz, .mha, .mhd, .nrrd, .nhdr)");
  }
  std::error_code ec;
  const auto status = fs::status(path, ec);
  if (!fs::exists(status)) fail(ctx, "cannot open: file not found");
  if (fs::is_directory(status)) fail(ctx, "cannot open: is a directory, not an image file");
  switch (kind) {
    case Kind::Nifti:
      return read_nifti(path, ctx);
    case Kind::Meta:
      return read_metaimage(path, ctx);
    case Kind::Nrrd:
      return read_nrrd(path, ctx, false);
    case Kind::Nhdr:
      return read_nrrd(path, ctx, true);
  }
  fail(ctx, "unreachable");
}

}  // namespace drrlab
