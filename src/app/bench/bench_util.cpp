// drrlab CLI: what the benchmarks share (app/bench/bench_util.h).
#include "app/bench/bench_util.h"

#include <malloc.h>
#include <sys/resource.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <limits>

#include "core/atomic_file.h"
#include "core/error.h"

namespace drrlab::cli::bench {

namespace fs = std::filesystem;

fs::path data_folder(const std::string& given) {
  if (!given.empty()) return given;
  if (const char* env = std::getenv("DRRLAB_DATA_DIR"); env && *env) return env;
  return "../shared/data";
}

void require_shared_ct(const fs::path& file) {
  std::error_code ec;
  if (!fs::is_regular_file(file, ec))
    fail(file.string(), "shared CT not found (use --data or DRRLAB_DATA_DIR)");
}

std::string ct_name(const fs::path& file) {
  const std::string name = file.filename().string();
  return name.substr(0, name.find('.'));
}

std::string ct_tag(const std::string& name) {
  if (name.rfind("abdomen", 0) == 0) return "pelvis";
  if (name.rfind("chest", 0) == 0) return "chest";
  return "phantom";
}

Volume read_ct_mu(const fs::path& file) {
  Volume mu = read_volume(file);
  apply_attenuation(mu, AttenuationModel::HU, kMuWaterPerMm);
  return mu;
}

EllipsoidPhantom bench_phantom() {
  return EllipsoidPhantom({{Vec3(0, 0, 0), Vec3(60, 45, 50), Vec3(0, 0, 15), 0.02},
                           {Vec3(15, -10, 8), Vec3(14, 22, 12), Vec3(30, 10, -20), 0.015},
                           {Vec3(-20, 12, -15), Vec3(9, 9, 25), Vec3(0, 45, 0), -0.008}});
}

Volume voxelize_bench_phantom(const EllipsoidPhantom& phantom) {
  return voxelize(phantom, {100, 100, 100}, Vec3(-75, -75, -75), Vec3(75, 75, 75), 4);
}

void make_output_folder(const fs::path& dir) {
  std::error_code ec;
  fs::create_directories(dir, ec);
  if (ec) fail(dir.string(), "cannot create output folder: " + ec.message());
}

Imager ap_imager(const Vec3& iso, int n) {
  Imager im;
  im.name = "ap";
  im.source_w_mm = iso + Vec3(0, -kApSourceToIsoMm, 0);
  im.center_w_mm = iso + Vec3(0, kApSourceToDetectorMm - kApSourceToIsoMm, 0);
  im.u_w = Vec3::UnitX();
  im.v_w = Vec3(0, 0, -1);
  im.cols = im.rows = n;
  im.du_mm = im.dv_mm = kApDetectorMm / n;
  return im;
}

Scene method_scene(const std::string& method, double step_voxels) {
  Scene s;
  s.render.method = method;
  s.render.step_voxels = step_voxels;
  return s;
}

RelativeErrors relative_errors(const std::vector<double>& a, const std::vector<double>& ref) {
  double se = 0, sr = 0, me = 0, mr = 0;
  for (size_t n = 0; n < a.size(); ++n) {
    const double e = a[n] - ref[n];
    se += e * e;
    sr += ref[n] * ref[n];
    me = std::max(me, std::abs(e));
    mr = std::max(mr, std::abs(ref[n]));
  }
  if (sr == 0) return {se == 0 ? 0.0 : INFINITY, me == 0 ? 0.0 : INFINITY};
  return {std::sqrt(se / sr), me / mr};
}

double median(std::vector<double> v) {
  if (v.empty()) return std::numeric_limits<double>::quiet_NaN();
  std::sort(v.begin(), v.end());
  const size_t m = v.size() / 2;
  return v.size() % 2 ? v[m] : 0.5 * (v[m - 1] + v[m]);
}

double minimum(const std::vector<double>& v) {
  if (v.empty()) return std::numeric_limits<double>::quiet_NaN();
  return *std::min_element(v.begin(), v.end());
}

double summarise_times(const std::vector<double>& v, bool use_median) {
  return use_median ? median(v) : minimum(v);
}

std::string fmt(const char* format, double v) {
  char buf[64];
  std::snprintf(buf, sizeof buf, format, v);
  return buf;
}

std::string fmt_or_dash(const char* format, double v) { return std::isfinite(v) ? fmt(format, v) : "-"; }

std::string csv_number(double v, const char* format) { return std::isfinite(v) ? fmt(format, v) : ""; }

Csv& Csv::cell(const std::string& s) {
  if (row_started_) text_ += ',';
  text_ += s;
  row_started_ = true;
  return *this;
}

void Csv::end_row() {
  text_ += '\n';
  row_started_ = false;
}

void Csv::write(const fs::path& path) const { write_file_atomically(path, text_, "CSV"); }

int64_t peak_rss_bytes() {
  rusage u{};
  if (getrusage(RUSAGE_SELF, &u) != 0) return -1;
  return static_cast<int64_t>(u.ru_maxrss) * 1024;  // Linux reports KiB
}

bool reset_peak_rss() {
  malloc_trim(0);
  std::ofstream f("/proc/self/clear_refs");
  f << "5";
  f.close();
  return static_cast<bool>(f);
}

}  // namespace drrlab::cli::bench
