// Shared test helpers: real-data location, scratch folders, floating-point traps,
// running the CLI, expected errors, and the fixtures several tests build (poses, the AP
// imager, random rotations, the Transgraph tests' phantom and imager).
#pragma once

#include <gtest/gtest.h>

#include <filesystem>
#include <functional>
#include <random>
#include <string>
#include <vector>

#include "core/gradient_check.h"
#include "core/imaging_model.h"
#include "core/phantom.h"

namespace drrlab {
class Renderer;
}  // namespace drrlab

namespace drrlab::test {

// Folder with the real CT scans: $DRRLAB_DATA_DIR, else the CMake setting
// (../shared/data beside the source tree).
std::filesystem::path data_dir();
// Path of a shared CT file, or an empty path after GTEST_SKIP-worthy absence.
// Under CI (environment CI=true) missing data is a hard failure instead.
std::filesystem::path require_data(const std::string& file_name);
#define DRRLAB_REQUIRE_DATA(var, name)                 \
  const auto var = ::drrlab::test::require_data(name); \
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
std::string read_text(const std::filesystem::path& path);
// Names of the entries of `folder`, sorted.
std::vector<std::string> folder_entries(const std::filesystem::path& folder);

// |a - ref|_2 / |ref|_2: the relative RMS error of an image against a reference.
double relative_rms(const std::vector<double>& a, const std::vector<double>& ref);

// Runs `fn`, expecting a drrlab::Error whose message is one line and contains every `needle`.
void expect_error(const std::function<void()>& fn, const std::vector<std::string>& needles);

// Poses from their values (euler: tx ty tz in mm, rx ry rz in degrees; quaternion: tx ty tz,
// s i j k) and rotation centre. The count is not checked (validation tests build bad ones).
Pose euler_pose(std::vector<double> values, const Eigen::Vector3d& center = Eigen::Vector3d::Zero());
Pose quaternion_pose(std::vector<double> values, const Eigen::Vector3d& center = Eigen::Vector3d::Zero());
// An euler pose about the origin with every value uniform in [-half_range, half_range].
Pose random_euler_pose(std::mt19937_64& rng, double half_range);
// A uniformly distributed rotation (a normalised quaternion of four standard normals).
Eigen::Matrix3d random_rotation(std::mt19937_64& rng);

// Finite-difference steps for the values of `pose`: translation_h (mm) for tx ty tz, then
// rotation_h (deg) for rx ry rz, or quaternion_h for each of s i j k.
std::vector<double> pose_steps(const Pose& pose, double translation_h, double rotation_h,
                               double quaternion_h);

// The pose derivatives dU/d<parameter> that `renderer` renders at `pose` against Richardson-
// extrapolated central differences of its U (core/gradient_check.h), steps h (one per value of
// the pose). Sets options.names (the channel names) and options.cols (the image width); the
// label, mask and scale are the caller's. Prints the report's table.
GradientCheckReport check_pose_derivatives(const Renderer& renderer, const Imager& im, const Pose& pose,
                                           const std::vector<double>& h, GradientCheckOptions options = {});

// The tests' AP view, looking along +y: the source `source_distance_mm` before `iso` (at
// iso - source_distance_mm y), the detector centre `detector_distance_mm` beyond the source
// (the source-to-detector distance: at source + detector_distance_mm y), u = x, v = -z (row 0
// at the top), cols x rows square pixels of `spacing_mm`; named "ap". The defaults (1 m to the
// isocentre, 1.5 m to the detector) give a magnification of 1.5.
Imager ap_imager(int cols, int rows, double spacing_mm, double source_distance_mm = 1000.0,
                 double detector_distance_mm = 1500.0, const Eigen::Vector3d& iso = Eigen::Vector3d::Zero());
// The same by the detector's width: n x n pixels of width_mm / n around `iso`.
Imager ap_imager_of_width(const Eigen::Vector3d& iso, int n, double width_mm,
                          double source_distance_mm = 1000.0, double detector_distance_mm = 1500.0);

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

// The three-ellipsoid phantom of the Transgraph tests (one overlapping, one negative density).
EllipsoidPhantom transgraph_test_phantom();
// The Transgraph tests' AP imager: source (0, 0, -1000), detector centre (0, 0, 500), u = x, v = y.
Imager transgraph_test_imager(int cols, int rows, double spacing_mm);

}  // namespace drrlab::test
