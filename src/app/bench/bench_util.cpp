// drrlab CLI: what the benchmarks share (app/bench/bench_util.h).
#include "app/bench/bench_util.h"

#include <fcntl.h>
#include <malloc.h>
#include <spawn.h>
#include <sys/resource.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <limits>

#include "core/atomic_file.h"
#include "core/error.h"

extern char** environ;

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

fs::path self_executable() {
  std::error_code ec;
  const fs::path p = fs::read_symlink("/proc/self/exe", ec);
  if (ec || p.empty()) fail("/proc/self/exe", "cannot find this executable: " + ec.message());
  return p;
}

std::string last_log_line(const fs::path& log) {
  std::ifstream in(log);
  std::string line, last;
  while (std::getline(in, line)) {
    while (!line.empty() && (line.back() == '\r' || line.back() == ' ')) line.pop_back();
    if (!line.empty()) last = line;
  }
  return last.size() > 300 ? last.substr(0, 300) + "..." : last;
}

double run_process_timed(const std::vector<std::string>& argv, const fs::path& log,
                         const std::vector<std::string>& env_extra, const std::string& what) {
  if (argv.empty()) fail(what, "no command to run");
  std::vector<char*> args;
  for (const std::string& a : argv) args.push_back(const_cast<char*>(a.c_str()));
  args.push_back(nullptr);
  // The environment: this process's, with each NAME=value of env_extra replacing its NAME.
  std::vector<std::string> env_store;
  for (char** e = environ; e && *e; ++e) {
    const std::string entry(*e);
    const std::string name = entry.substr(0, entry.find('='));
    bool replaced = false;
    for (const std::string& x : env_extra) replaced = replaced || x.substr(0, x.find('=')) == name;
    if (!replaced) env_store.push_back(entry);
  }
  env_store.insert(env_store.end(), env_extra.begin(), env_extra.end());
  std::vector<char*> envp;
  for (const std::string& e : env_store) envp.push_back(const_cast<char*>(e.c_str()));
  envp.push_back(nullptr);

  std::string cmd;  // for messages
  for (const std::string& a : argv) cmd += (cmd.empty() ? "" : " ") + a;
  posix_spawn_file_actions_t actions;
  posix_spawn_file_actions_init(&actions);
  posix_spawn_file_actions_addopen(&actions, STDOUT_FILENO, log.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
  posix_spawn_file_actions_adddup2(&actions, STDOUT_FILENO, STDERR_FILENO);
  posix_spawn_file_actions_addopen(&actions, STDIN_FILENO, "/dev/null", O_RDONLY, 0);
  pid_t pid = 0;
  const auto t0 = Clock::now();
  const int err = posix_spawn(&pid, args[0], &actions, nullptr, args.data(), envp.data());
  posix_spawn_file_actions_destroy(&actions);
  if (err != 0) fail(what, "cannot start " + cmd + ": " + std::strerror(err));
  int status = 0;
  while (waitpid(pid, &status, 0) < 0)
    if (errno != EINTR) fail(what, "cannot wait for " + cmd + ": " + std::strerror(errno));
  const double wall = seconds_since(t0);
  if (!WIFEXITED(status) || WEXITSTATUS(status) != 0) {
    const std::string why = WIFEXITED(status) ? "exit status " + std::to_string(WEXITSTATUS(status))
                                              : "killed by signal " + std::to_string(WTERMSIG(status));
    const std::string last = last_log_line(log);
    fail(what, why + " for: " + cmd + (last.empty() ? std::string() : " (last output: " + last + ")"));
  }
  return wall;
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
