#include "pipeline/golden.h"

#include <cstdio>
#include <cstring>
#include <fstream>
#include <nlohmann/json.hpp>

#include "core/atomic_file.h"
#include "core/error.h"
#include "core/hash.h"
#include "core/scene.h"
#include "drrlab/version.h"
#include "pipeline/pipeline.h"

namespace drrlab {

using nlohmann::json;

std::vector<GoldenCase> read_golden_manifest(const std::filesystem::path& manifest) {
  std::ifstream in(manifest);
  if (!in) fail(manifest.string(), "cannot open the golden manifest");
  json j;
  try {
    j = json::parse(in);
  } catch (const json::exception& e) {
    fail(manifest.string(), std::string("not valid JSON: ") + e.what());
  }
  std::vector<GoldenCase> cases;
  try {
    for (const auto& c : j.at("cases")) {
      GoldenCase g;
      g.name = c.at("name").get<std::string>();
      g.scene = c.at("scene").get<std::string>();
      g.exr = c.at("exr").get<std::string>();
      g.checksum = c.value("checksum", "");
      g.generator_version = c.value("generator_version", "");
      g.note = c.value("note", "");
      for (const auto& [ch, tol] : c.at("tolerance").at("max_rel").items()) g.max_rel[ch] = tol.get<double>();
      cases.push_back(g);
    }
  } catch (const json::exception& e) {
    fail(manifest.string(), std::string("malformed manifest: ") + e.what());
  }
  return cases;
}

void write_golden_manifest(const std::filesystem::path& manifest, const std::vector<GoldenCase>& cases) {
  json j;
  j["about"] =
      "Golden DRRs of analytic-phantom scenes. Regenerate only with `drrlab golden regenerate`; "
      "tests/golden_test.cpp renders every scene and compares within the tolerance (max |a-b| / max |ref| "
      "per "
      "channel). checksum: FNV-1a 64 of the float32 pixel data.";
  j["cases"] = json::array();
  for (const auto& c : cases) {
    json cj;
    cj["name"] = c.name;
    cj["scene"] = c.scene.string();
    cj["exr"] = c.exr.string();
    cj["checksum"] = c.checksum;
    cj["generator_version"] = c.generator_version;
    cj["tolerance"]["max_rel"] = c.max_rel;
    if (!c.note.empty()) cj["note"] = c.note;
    j["cases"].push_back(cj);
  }
  write_file_atomically(manifest, j.dump(2) + "\n", "golden manifest");
}

std::string data_checksum(const std::vector<ExrPart>& parts) {
  uint64_t h = kFnv1aSeed;
  auto mix = [&h](const void* p, size_t n) { h = fnv1a(p, n, h); };
  for (const auto& part : parts) {
    mix(part.name.data(), part.name.size());
    for (size_t c = 0; c < part.image.names.size(); ++c) {
      mix(part.image.names[c].data(), part.image.names[c].size());
      for (double v : part.image.channels[c]) {
        const float f = static_cast<float>(v);
        uint32_t bits;
        std::memcpy(&bits, &f, 4);
        mix(&bits, 4);
      }
    }
  }
  return hex64(h);
}

GoldenCheck check_golden_case(const GoldenCase& c, const std::filesystem::path& dir,
                              const std::filesystem::path& scratch) {
  GoldenCheck out;
  out.name = c.name;
  const auto golden = read_exr(dir / c.exr);
  const std::string sum = data_checksum(golden);
  if (sum != c.checksum) {
    out.message =
        "golden file " + (dir / c.exr).string() + " has checksum " + sum + ", manifest says " + c.checksum;
    return out;
  }
  const Scene scene = read_scene_file(dir / c.scene);
  std::filesystem::create_directories(scratch);
  const auto rendered_path = scratch / (c.name + "_rendered.exr");
  render_scene(scene, rendered_path, false);
  const auto rendered = read_exr(rendered_path);
  out.diffs = compare_images(rendered, golden);
  out.passed = true;
  for (const auto& d : out.diffs) {
    auto it = c.max_rel.find(d.channel);
    if (it == c.max_rel.end()) {
      out.passed = false;
      out.message += "no tolerance for channel " + d.channel + "; ";
      continue;
    }
    if (!(d.max_rel <= it->second) || d.nonfinite > 0) {
      out.passed = false;
      char buf[256];
      std::snprintf(buf, sizeof buf, "%s/%s: max_rel %.3e > tolerance %.1e; ", d.part.c_str(),
                    d.channel.c_str(), d.max_rel, it->second);
      out.message += buf;
    }
  }
  if (out.passed) {
    std::filesystem::remove(rendered_path);
  } else {
    std::vector<ExrPart> diff = rendered;
    for (size_t p = 0; p < diff.size(); ++p)
      for (size_t ch = 0; ch < diff[p].image.channels.size(); ++ch) {
        const auto& ref = golden[p].image.channel(diff[p].image.names[ch]);
        for (size_t n = 0; n < ref.size(); ++n) diff[p].image.channels[ch][n] -= ref[n];
      }
    write_exr(scratch / (c.name + "_difference.exr"), diff);
    out.message += "rendered and difference images in " + scratch.string();
  }
  return out;
}

std::vector<std::string> regenerate_golden(const std::filesystem::path& manifest) {
  auto cases = read_golden_manifest(manifest);
  const auto dir = manifest.parent_path();
  std::vector<std::string> lines;
  for (auto& c : cases) {
    const Scene scene = read_scene_file(dir / c.scene);
    render_scene(scene, dir / c.exr, false);
    c.checksum = data_checksum(read_exr(dir / c.exr));
    c.generator_version = kVersion;
    lines.push_back(c.name + ": " + (dir / c.exr).string() + " checksum " + c.checksum);
  }
  write_golden_manifest(manifest, cases);
  return lines;
}

}  // namespace drrlab
