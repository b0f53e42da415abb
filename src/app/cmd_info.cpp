// drrlab info FILE: what a volume or an EXR file holds.
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <fstream>

#include "app/commands.h"
#include "core/error.h"
#include "core/image.h"
#include "core/volume.h"
#include "reference/transgraph/transgraph.h"

namespace drrlab::cli {

namespace {

bool starts_with(const std::string& path, const std::string& magic) {
  std::ifstream in(path, std::ios::binary);
  std::string head(magic.size(), '\0');
  in.read(head.data(), static_cast<std::streamsize>(head.size()));
  return in && head == magic;
}

bool is_exr(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  unsigned char magic[4] = {0, 0, 0, 0};
  in.read(reinterpret_cast<char*>(magic), 4);
  return in && magic[0] == 0x76 && magic[1] == 0x2f && magic[2] == 0x31 && magic[3] == 0x01;
}

void print_exr(const std::string& path) {
  const auto parts = read_exr(path);
  std::printf("%s: OpenEXR, %zu part(s)\n", path.c_str(), parts.size());
  for (const auto& p : parts) {
    std::printf("part \"%s\": %d x %d, channels:", p.name.c_str(), p.image.width, p.image.height);
    for (const auto& n : p.image.names) std::printf(" %s", n.c_str());
    std::printf("\n");
    for (size_t c = 0; c < p.image.names.size(); ++c) {
      const auto& v = p.image.channels[c];
      double lo = INFINITY, hi = -INFINITY, sum = 0;
      int64_t nonfinite = 0;
      for (double x : v) {
        if (!std::isfinite(x)) {
          ++nonfinite;
          continue;
        }
        lo = std::min(lo, x), hi = std::max(hi, x), sum += x;
      }
      std::printf("  %-10s min %.9g  max %.9g  mean %.9g  non-finite %lld\n", p.image.names[c].c_str(), lo,
                  hi, sum / std::max<size_t>(1, v.size() - nonfinite), static_cast<long long>(nonfinite));
    }
    for (const auto& [k, v] : p.attributes) {
      std::string shown =
          v.size() > 200 ? v.substr(0, 200) + "... (" + std::to_string(v.size()) + " chars)" : v;
      std::printf("  %s = %s\n", k.c_str(), shown.c_str());
    }
  }
}

void print_volume(const std::string& path) {
  const Volume v = read_volume(path);
  double lo = INFINITY, hi = -INFINITY;
  for (float x : v.data) lo = std::min<double>(lo, x), hi = std::max<double>(hi, x);
  const auto ext = v.extent_mm();
  const auto c = v.center_ct_mm();
  std::printf("%s: %s volume, stored %s\n", path.c_str(), v.format.c_str(), v.stored_type.c_str());
  std::printf("  voxels     %lld x %lld x %lld\n", static_cast<long long>(v.dims[0]),
              static_cast<long long>(v.dims[1]), static_cast<long long>(v.dims[2]));
  std::printf("  spacing    %.9g %.9g %.9g mm\n", v.spacing_mm.x(), v.spacing_mm.y(), v.spacing_mm.z());
  std::printf("  origin     %.9g %.9g %.9g mm (LPS, centre of voxel 0,0,0)\n", v.origin_mm.x(),
              v.origin_mm.y(), v.origin_mm.z());
  for (int a = 0; a < 3; ++a)
    std::printf("  axis %c     %.9g %.9g %.9g\n", "ijk"[a], v.direction(0, a), v.direction(1, a),
                v.direction(2, a));
  std::printf("  extent     %.9g x %.9g x %.9g mm (face to face)\n", ext.x(), ext.y(), ext.z());
  std::printf("  centre     %.9g %.9g %.9g mm (LPS)\n", c.x(), c.y(), c.z());
  std::printf("  values     %.9g .. %.9g\n", lo, hi);
}

}  // namespace

void add_info_command(CLI::App& app, Common& common) {
  auto* cmd = app.add_subcommand(
      "info", "Print what a volume (.nii, .nii.gz, .mha, .mhd, .nrrd), EXR or Transgraph file holds");
  auto file = std::make_shared<std::string>();
  cmd->add_option("file", *file, "the file")->required();
  cmd->callback([&common, file] {
    const auto guard = apply_common(common);
    if (is_exr(*file))
      print_exr(*file);
    else if (starts_with(*file, "DRRLABTG"))  // the Transgraph file magic
      std::printf("%s: Transgraph\n%s\n", file->c_str(), read_transgraph_header(*file).dump(2).c_str());
    else
      print_volume(*file);
  });
}

}  // namespace drrlab::cli
