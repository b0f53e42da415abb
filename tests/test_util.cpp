#include "tests/test_util.h"

#include <algorithm>
#include <cfenv>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <sstream>

#include "core/error.h"
#include "core/renderer.h"
#include "reference/methods.h"
#include "reference/transgraph/methods.h"
#ifdef DRRLAB_WITH_GL
#include "gl/methods.h"
#endif

namespace drrlab::test {

namespace {
// Every test executable renders through the registry, as the CLI does (app/main.cpp).
const bool kMethodsRegistered = (register_reference_methods(), register_transgraph_methods(),
#ifdef DRRLAB_WITH_GL
                                 register_gl_methods(),
#endif
                                 true);
}  // namespace

std::filesystem::path data_dir() {
  if (const char* env = std::getenv("DRRLAB_DATA_DIR"); env && *env) return env;
  return DRRLAB_DATA_DIR;
}

std::filesystem::path require_data(const std::string& file_name) {
  const auto path = data_dir() / file_name;
  if (std::filesystem::exists(path)) return path;
  const char* ci = std::getenv("CI");
  if (ci && std::string(ci) == "true") {
    ADD_FAILURE() << "real CT data missing under CI: " << path;
  }
  return {};
}

std::filesystem::path scratch_dir() {
  const auto* info = ::testing::UnitTest::GetInstance()->current_test_info();
  std::string name = info ? std::string(info->test_suite_name()) + "." + info->name() : "scratch";
  for (auto& c : name)
    if (c == '/') c = '_';
  const auto dir = std::filesystem::temp_directory_path() / "drrlab_tests" / name;
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  return dir;
}

FpTrap::FpTrap() {
  saved_ = fegetexcept();
  feclearexcept(FE_ALL_EXCEPT);
  feenableexcept(FE_INVALID | FE_DIVBYZERO);
}
FpTrap::~FpTrap() {
  fedisableexcept(FE_ALL_EXCEPT);
  feclearexcept(FE_ALL_EXCEPT);
  feenableexcept(saved_);
}

CommandResult run_shell(const std::string& command) {
  CommandResult result;
  FILE* pipe = popen(command.c_str(), "r");
  if (!pipe) return result;
  char buffer[4096];
  size_t n;
  while ((n = fread(buffer, 1, sizeof buffer, pipe)) > 0) result.output.append(buffer, n);
  const int status = pclose(pipe);
  result.exit_code = WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
  return result;
}

std::filesystem::path cli_path() { return DRRLAB_CLI; }

CommandResult run_cli(const std::string& args) {
  return run_shell(std::string("\"") + DRRLAB_CLI + "\" " + args + " 2>&1");
}

void write_text(const std::filesystem::path& path, const std::string& text) {
  std::filesystem::create_directories(path.parent_path());
  std::ofstream out(path, std::ios::binary);
  out << text;
}

EllipsoidPhantom transgraph_test_phantom() {
  using Eigen::Vector3d;
  return EllipsoidPhantom({{Vector3d(0, 0, 0), Vector3d(60, 50, 65), Vector3d(0, 0, 0), 0.02},
                           {Vector3d(15, -10, 5), Vector3d(20, 15, 25), Vector3d(10, 20, 30), 0.015},
                           {Vector3d(-20, 15, -10), Vector3d(12, 18, 10), Vector3d(-15, 5, 40), -0.01}},
                          "test phantom");
}

Imager transgraph_test_imager(int cols, int rows, double spacing_mm) {
  Imager imager;
  imager.name = "ap";
  imager.source_w_mm = Eigen::Vector3d(0, 0, -1000);
  imager.center_w_mm = Eigen::Vector3d(0, 0, 500);
  imager.u_w = Eigen::Vector3d::UnitX();
  imager.v_w = Eigen::Vector3d::UnitY();
  imager.cols = cols;
  imager.rows = rows;
  imager.du_mm = imager.dv_mm = spacing_mm;
  return imager;
}

std::vector<std::string> folder_entries(const std::filesystem::path& folder) {
  std::vector<std::string> names;
  for (const auto& entry : std::filesystem::directory_iterator(folder))
    names.push_back(entry.path().filename().string());
  std::sort(names.begin(), names.end());
  return names;
}

void expect_error(const std::function<void()>& fn, const std::vector<std::string>& needles) {
  try {
    fn();
    ADD_FAILURE() << "no drrlab::Error thrown; expected one containing \""
                  << (needles.empty() ? "" : needles[0]) << "\"";
  } catch (const Error& e) {
    const std::string message = e.what();
    EXPECT_EQ(message.find('\n'), std::string::npos) << message;
    for (const auto& needle : needles)
      EXPECT_NE(message.find(needle), std::string::npos) << "missing \"" << needle << "\" in: " << message;
  }
}

namespace {
Pose make_pose(PoseParameterization parameterization, std::vector<double> values,
               const Eigen::Vector3d& center) {
  Pose p;
  p.parameterization = parameterization;
  p.values = std::move(values);
  p.center_w_mm = center;
  return p;
}
}  // namespace

Pose euler_pose(std::vector<double> values, const Eigen::Vector3d& center) {
  return make_pose(PoseParameterization::Euler, std::move(values), center);
}

Pose quaternion_pose(std::vector<double> values, const Eigen::Vector3d& center) {
  return make_pose(PoseParameterization::Quaternion, std::move(values), center);
}

Pose random_euler_pose(std::mt19937_64& rng, double half_range) {
  std::uniform_real_distribution<double> u(-half_range, half_range);
  Pose p;
  for (auto& v : p.values) v = u(rng);
  return p;
}

Eigen::Matrix3d random_rotation(std::mt19937_64& rng) {
  std::normal_distribution<double> n(0.0, 1.0);
  Eigen::Quaterniond q(n(rng), n(rng), n(rng), n(rng));
  return q.normalized().toRotationMatrix();
}

std::vector<double> pose_steps(const Pose& pose, double translation_h, double rotation_h,
                               double quaternion_h) {
  std::vector<double> h(pose.values.size(), translation_h);
  const bool quaternion = pose.parameterization == PoseParameterization::Quaternion;
  for (size_t n = 3; n < h.size(); ++n) h[n] = quaternion ? quaternion_h : rotation_h;
  return h;
}

GradientCheckReport check_pose_derivatives(const Renderer& renderer, const Imager& im, const Pose& pose,
                                           const std::vector<double>& h, GradientCheckOptions options) {
  RenderRequest req;
  req.derivatives = true;
  const Image rendered = renderer.render(im, pose, req);
  options.names.clear();
  options.cols = im.cols;
  std::vector<std::vector<double>> analytic;
  for (const std::string& name : pose.parameter_names()) {
    options.names.push_back("dU/d" + name);
    analytic.push_back(rendered.channel("dU/d" + name));
  }
  const auto U = [&](const std::vector<double>& values) {
    Pose p = pose;
    p.values = values;
    return renderer.render(im, p, RenderRequest{}).channel("U");
  };
  const GradientCheckReport report = check_gradient(U, pose.values, h, analytic, options);
  std::printf("%s", report.to_string().c_str());
  return report;
}

Imager ap_imager(int cols, int rows, double spacing_mm, double source_distance_mm,
                 double detector_distance_mm, const Eigen::Vector3d& iso) {
  Imager im;
  im.name = "ap";
  im.source_w_mm = iso + Eigen::Vector3d(0, -source_distance_mm, 0);
  im.center_w_mm = im.source_w_mm + Eigen::Vector3d(0, detector_distance_mm, 0);
  im.u_w = Eigen::Vector3d::UnitX();
  im.v_w = Eigen::Vector3d(0, 0, -1);
  im.cols = cols;
  im.rows = rows;
  im.du_mm = im.dv_mm = spacing_mm;
  return im;
}

Imager ap_imager_of_width(const Eigen::Vector3d& iso, int n, double width_mm, double source_distance_mm,
                          double detector_distance_mm) {
  return ap_imager(n, n, width_mm / n, source_distance_mm, detector_distance_mm, iso);
}

double relative_rms(const std::vector<double>& a, const std::vector<double>& ref) {
  double se = 0, sr = 0;
  for (size_t n = 0; n < a.size(); ++n) {
    se += (a[n] - ref[n]) * (a[n] - ref[n]);
    sr += ref[n] * ref[n];
  }
  return std::sqrt(se / sr);
}

std::string read_text(const std::filesystem::path& path) {
  std::ifstream in(path, std::ios::binary);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

}  // namespace drrlab::test
