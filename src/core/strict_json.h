// drrlab: strict reading of JSON objects (scene files, the Transgraph section, manifests).
//
// Every key of an object must be asked for: Fields::finish() reports the first key nobody
// asked for, so typos never pass silently. Every error names the file and the JSON path
// ("scene.json: imagers[0].detector.u: must be an array of 3 numbers").
#pragma once

#include <cstdint>
#include <nlohmann/json.hpp>
#include <set>
#include <string>
#include <vector>

#include "core/imaging_model.h"

namespace drrlab::strict_json {

using nlohmann::json;

class Fields {
 public:
  Fields(const json& j, std::string path, std::string file);
  [[noreturn]] void error(const std::string& msg) const;
  [[noreturn]] void error_at(const std::string& key, const std::string& msg) const;
  std::string child(const std::string& key) const;
  const std::string& file() const { return file_; }
  const json* optional(const std::string& key);  // marks the key as asked for
  const json& required(const std::string& key);  // error "missing required field" if absent
  bool has(const std::string& key) const { return j_.contains(key); }
  void finish() const;  // error on the first key never asked for

 private:
  const json& j_;
  std::string path_, file_;
  std::set<std::string> used_;
};

// Typed values; `path` is the JSON path for the message.
double number(const json& v, const std::string& file, const std::string& path);  // finite
int64_t integer(const json& v, const std::string& file, const std::string& path, int64_t lo, int64_t hi);
std::vector<double> numbers(const json& v, const std::string& file, const std::string& path,
                            size_t count);  // count 0: any length
Vec3 vec3(const json& v, const std::string& file, const std::string& path);
std::string string(const json& v, const std::string& file, const std::string& path);
bool boolean(const json& v, const std::string& file, const std::string& path);

// A whole JSON file; throws naming the file when it cannot be read or parsed (one line).
json read_json_file(const std::string& file);

// The distortion model (core/imaging_model.h) from its JSON object, the contract's MODEL.json
// form (../shared/calib-v1.md): {"model": "radial1-homography", "kappa", "center_px", "H"}.
// `other_keys_allowed`: MODEL.json's other fields (rms_mm, ...) are ignored (a model file);
// otherwise (inline in a scene) only "model" is allowed besides the three. origin_w_mm is left 0.
Distortion distortion_from_json(const json& j, const std::string& file, const std::string& path,
                                bool other_keys_allowed);
// {"model": "radial1-homography", "kappa", "center_px", "H"} (H with H[2][2] = 1).
json distortion_to_json(const Distortion& d);

}  // namespace drrlab::strict_json
