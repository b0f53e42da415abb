#include "core/strict_json.h"

#include <algorithm>
#include <cmath>
#include <fstream>

#include "core/error.h"

namespace drrlab::strict_json {

Fields::Fields(const json& j, std::string path, std::string file)
    : j_(j), path_(std::move(path)), file_(std::move(file)) {
  if (!j_.is_object()) error("must be an object");
}

void Fields::error(const std::string& msg) const { fail(file_, (path_.empty() ? "" : path_ + ": ") + msg); }

void Fields::error_at(const std::string& key, const std::string& msg) const {
  fail(file_, child(key) + ": " + msg);
}

std::string Fields::child(const std::string& key) const { return path_.empty() ? key : path_ + "." + key; }

const json* Fields::optional(const std::string& key) {
  used_.insert(key);
  auto it = j_.find(key);
  return it == j_.end() ? nullptr : &*it;
}

const json& Fields::required(const std::string& key) {
  const json* v = optional(key);
  if (!v) fail(file_, child(key) + ": missing required field");
  return *v;
}

void Fields::finish() const {
  for (auto it = j_.begin(); it != j_.end(); ++it)
    if (!used_.count(it.key())) fail(file_, child(it.key()) + ": unknown field");
}

double number(const json& v, const std::string& file, const std::string& path) {
  if (!v.is_number()) fail(file, path + ": must be a number");
  const double x = v.get<double>();
  if (!std::isfinite(x)) fail(file, path + ": must be finite");
  return x;
}

int64_t integer(const json& v, const std::string& file, const std::string& path, int64_t lo, int64_t hi) {
  if (!v.is_number_integer() && !(v.is_number_float() && std::floor(v.get<double>()) == v.get<double>()))
    fail(file, path + ": must be an integer");
  const double x = v.get<double>();
  if (x < static_cast<double>(lo) || x > static_cast<double>(hi))
    fail(file, path + ": must be between " + std::to_string(lo) + " and " + std::to_string(hi));
  return static_cast<int64_t>(x);
}

std::vector<double> numbers(const json& v, const std::string& file, const std::string& path, size_t count) {
  if (!v.is_array()) fail(file, path + ": must be an array of " + std::to_string(count) + " numbers");
  if (count && v.size() != count)
    fail(file, path + ": must have " + std::to_string(count) + " numbers, got " + std::to_string(v.size()));
  std::vector<double> out;
  for (size_t n = 0; n < v.size(); ++n)
    out.push_back(number(v[n], file, path + "[" + std::to_string(n) + "]"));
  return out;
}

Vec3 vec3(const json& v, const std::string& file, const std::string& path) {
  const auto x = numbers(v, file, path, 3);
  return Vec3(x[0], x[1], x[2]);
}

std::string string(const json& v, const std::string& file, const std::string& path) {
  if (!v.is_string()) fail(file, path + ": must be a string");
  return v.get<std::string>();
}

bool boolean(const json& v, const std::string& file, const std::string& path) {
  if (!v.is_boolean()) fail(file, path + ": must be true or false");
  return v.get<bool>();
}

json read_json_file(const std::string& file) {
  std::ifstream in(file, std::ios::binary);
  if (!in) fail(file, "cannot open the file");
  try {
    return json::parse(in);
  } catch (const json::exception& e) {
    std::string msg = e.what();
    std::replace(msg.begin(), msg.end(), '\n', ' ');
    fail(file, "not valid JSON: " + msg);
  }
}

Distortion distortion_from_json(const json& j, const std::string& file, const std::string& path,
                                bool other_keys_allowed) {
  Fields f(j, path, file);
  Distortion d;
  if (const json* m = f.optional("model")) {
    const std::string name = string(*m, file, path + ".model");
    if (name != "radial1-homography")
      f.error_at("model", "unknown distortion model \"" + name + "\" (known: \"radial1-homography\")");
  }
  d.kappa = number(f.required("kappa"), file, path + ".kappa");
  const auto c = numbers(f.required("center_px"), file, path + ".center_px", 2);
  d.center_px = Eigen::Vector2d(c[0], c[1]);
  const json& h = f.required("H");
  if (!h.is_array() || h.size() != 3) f.error_at("H", "must be 3 rows of 3 numbers");
  for (int r = 0; r < 3; ++r) {
    const auto row = numbers(h[r], file, path + ".H[" + std::to_string(r) + "]", 3);
    for (int k = 0; k < 3; ++k) d.H(r, k) = row[k];
  }
  if (!(std::abs(d.H(2, 2) - 1.0) <= 1e-12)) fail(file, path + ".H[2][2]: must be 1");
  d.H(2, 2) = 1.0;
  if (!other_keys_allowed) f.finish();
  return d;
}

json distortion_to_json(const Distortion& d) {
  json H = json::array();
  for (int r = 0; r < 3; ++r) H.push_back({d.H(r, 0), d.H(r, 1), d.H(r, 2)});
  return {{"model", "radial1-homography"},
          {"kappa", d.kappa},
          {"center_px", {d.center_px.x(), d.center_px.y()}},
          {"H", H}};
}

}  // namespace drrlab::strict_json
