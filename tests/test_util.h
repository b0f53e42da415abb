// Shared test helpers: real-data location, scratch folders, floating-point traps,
// running the CLI.
#pragma once

#include <gtest/gtest.h>

#include <filesystem>
#include <string>

#include "core/phantom.h"
#include "core/imaging_model.h"

namespace drrlab::test {

// Folder with the real CT scans: $DRRLAB_DATA_DIR, else the CMake setting
// (../shared/data beside the source tree).
std::filesystem::path data_dir();
// Path of a shared CT file, or an empty path after GTEST_SKIP-worthy absence.
// Under CI (environment CI=true) missing data is a hard failure instead.
std::filesystem::path require_data(const std::string& file_name);
#define DRRLAB_REQUIRE_DATA(var, name)                                        \
  const auto var = ::drrlab::test::require_data(name);                        \
  if (var.empty()) GTEST_SKIP() << "real CT data not found: " name " (set DRRLAB_DATA_DIR)"

// A fresh, empty scratch folder unique to the running test.
std::filesystem::path scratch_dir();

// Traps FE_INVALID and FE_DIVBYZERO while alive (stiff-case tests run under it).
class FpTrap {
 public:
  FpTrap();
  ~FpTrap();
  FpTrap(const FpTrap&) = delete;
  FpTrap& operator=(const FpTrap&) = delete;

 private:
  int saved_;
};

struct CommandResult {
  int exit_code = -1;
  std::string output;  // stdout and stderr together
};
// The drrlab executable of this build.
std::filesystem::path cli_path();
// Runs the drrlab CLI with the given argument string (shell-quoted by the caller).
CommandResult run_cli(const std::string& args);
// Runs a shell command line as it is (the caller redirects stderr if it wants it).
CommandResult run_shell(const std::string& command);

void write_text(const std::filesystem::path& path, const std::string& text);

// An ellipsoid from its centre, semi-axes (mm), density (1/mm) and rotation (deg).
inline Ellipsoid make(const Eigen::Vector3d& c, const Eigen::Vector3d& semi, double density,
                      const Eigen::Vector3d& rot_deg = Eigen::Vector3d::Zero()) {
  Ellipsoid e;
  e.center_mm = c;
  e.semi_axes_mm = semi;
  e.rotation_deg = rot_deg;
  e.density_per_mm = density;
  return e;
}
std::string read_text(const std::filesystem::path& path);

// The three-ellipsoid phantom of the Transgraph tests (one overlapping, one negative density).
EllipsoidPhantom transgraph_test_phantom();
// The Transgraph tests' AP imager: source (0, 0, -1000), detector centre (0, 0, 500), u = x, v = y.
Imager transgraph_test_imager(int cols, int rows, double spacing_mm);

}  // namespace drrlab::test
