#include "tests/test_util.h"

#include "reference/methods.h"

#include <cfenv>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <sstream>

namespace drrlab::test {

namespace {
// Every test executable renders through the registry, as the CLI does (app/main.cpp).
const bool kMethodsRegistered = (register_reference_methods(), true);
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

std::string read_text(const std::filesystem::path& path) {
  std::ifstream in(path, std::ios::binary);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

}  // namespace drrlab::test
