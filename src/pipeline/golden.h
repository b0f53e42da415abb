// drrlab: golden files. golden/manifest.json lists cases; each names its scene (an
// analytic-phantom scene, never a shared CT), its EXR, the checksum of the EXR's
// pixel data, the generator version that wrote it and the tolerance a renderer must
// meet against it. Golden EXRs are rewritten only by `drrlab golden regenerate`.
#pragma once

#include <filesystem>
#include <map>
#include <string>
#include <vector>

#include "core/image.h"

namespace drrlab {

struct GoldenCase {
  std::string name;
  std::filesystem::path scene;  // relative to the manifest's folder
  std::filesystem::path exr;    // relative to the manifest's folder
  std::string checksum;         // data_checksum() of the EXR
  std::string generator_version;
  std::map<std::string, double> max_rel;  // channel -> tolerance on max |a-b| / max |ref|
  std::string note;
};

std::vector<GoldenCase> read_golden_manifest(const std::filesystem::path& manifest);
void write_golden_manifest(const std::filesystem::path& manifest, const std::vector<GoldenCase>& cases);

// FNV-1a 64 over part names, channel names and the float32 bits of every pixel, as
// 16 hex digits: independent of the EXR compressor, sensitive to any pixel change.
std::string data_checksum(const std::vector<ExrPart>& parts);

struct GoldenCheck {
  std::string name;
  bool passed = false;
  std::string message;  // why it failed (or a summary)
  std::vector<ChannelDifference> diffs;
};

// Renders the case's scene into `scratch` and compares it with the golden EXR. On
// failure the rendered image and the difference are left in `scratch`.
GoldenCheck check_golden_case(const GoldenCase& c, const std::filesystem::path& manifest_dir,
                              const std::filesystem::path& scratch);

// Re-renders every case, rewrites the EXRs and the manifest's checksum and version.
std::vector<std::string> regenerate_golden(const std::filesystem::path& manifest);

}  // namespace drrlab
