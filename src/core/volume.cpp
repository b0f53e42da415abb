#include "core/volume.h"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <string>

#include "core/error.h"

namespace drrlab {

namespace {

std::string format_number(double x) {
  if (std::isnan(x)) return "nan";  // printf would say "-nan" for some NaNs
  char buffer[40];
  std::snprintf(buffer, sizeof buffer, "%.9g", x);
  return buffer;
}

std::string format_vector(const Eigen::Vector3d& v) {
  std::string text = "(";
  text += format_number(v.x()) + ", " + format_number(v.y()) + ", " + format_number(v.z()) + ")";
  return text;
}

std::string format_dims(const std::array<int64_t, 3>& dims) {
  std::string text = "(";
  text += std::to_string(dims[0]) + ", " + std::to_string(dims[1]) + ", " + std::to_string(dims[2]) + ")";
  return text;
}

std::string format_gib(double bytes) {
  char buffer[64];
  std::snprintf(buffer, sizeof buffer, "%.1f", bytes / (1024.0 * 1024.0 * 1024.0));
  return buffer;
}

}  // namespace

Eigen::Affine3d Volume::T_ct_ijk() const {
  Eigen::Affine3d T = Eigen::Affine3d::Identity();
  T.linear() = direction * spacing_mm.asDiagonal();
  T.translation() = origin_mm;
  return T;
}

Eigen::Affine3d Volume::T_ijk_ct() const {
  // The linear part is a general (possibly non-orthogonal) matrix, so ask for a full inverse.
  return T_ct_ijk().inverse(Eigen::Affine);
}

Eigen::Vector3d Volume::center_ct_mm() const {
  const Eigen::Vector3d center_ijk(0.5 * static_cast<double>(dims[0] - 1),
                                   0.5 * static_cast<double>(dims[1] - 1),
                                   0.5 * static_cast<double>(dims[2] - 1));
  return T_ct_ijk() * center_ijk;
}

uint64_t physical_memory_bytes() {
  const long pages = sysconf(_SC_PHYS_PAGES);
  const long page_size = sysconf(_SC_PAGE_SIZE);
  if (pages <= 0 || page_size <= 0) return 0;
  return static_cast<uint64_t>(pages) * static_cast<uint64_t>(page_size);
}

void validate_geometry(const std::string& what, const std::array<int64_t, 3>& dims,
                       const Eigen::Vector3d& spacing_mm, const Eigen::Matrix3d& direction,
                       const Eigen::Vector3d& origin_mm, int64_t bytes_per_voxel) {
  for (int a = 0; a < 3; ++a) {
    if (dims[a] <= 0) fail(what, "invalid size " + format_dims(dims) + ": every dimension must be positive");
  }
  int64_t count = 0;
  int64_t bytes = 0;
  if (__builtin_mul_overflow(dims[0], dims[1], &count) || __builtin_mul_overflow(count, dims[2], &count) ||
      __builtin_mul_overflow(count, std::max<int64_t>(bytes_per_voxel, 1), &bytes)) {
    fail(what, "size " + format_dims(dims) + " overflows: the voxel count does not fit in 64 bits");
  }
  // Checked before any allocation so an absurd header fails with a message instead of bad_alloc
  // or the OOM killer.
  const uint64_t memory = physical_memory_bytes();
  if (memory > 0 && static_cast<uint64_t>(bytes) > memory) {
    fail(what, "size " + format_dims(dims) + " needs " + format_gib(static_cast<double>(bytes)) +
                   " GiB, machine has " + format_gib(static_cast<double>(memory)) + " GiB");
  }
  // isfinite first: an ordered comparison with NaN would raise FE_INVALID under FpTrap.
  for (int a = 0; a < 3; ++a) {
    if (!(std::isfinite(spacing_mm[a]) && spacing_mm[a] > 0)) {
      fail(what, "invalid spacing " + format_vector(spacing_mm) + " mm: must be finite and positive");
    }
  }
  if (!direction.allFinite()) fail(what, "direction matrix has non-finite entries");
  const double det = direction.determinant();
  if (!(std::abs(det) > 1e-6)) {
    fail(what, "direction matrix is singular (|det| = " + std::to_string(std::abs(det)) + ")");
  }
  for (int a = 0; a < 3; ++a) {
    const double norm = direction.col(a).norm();
    if (!(std::abs(norm - 1.0) <= 1e-3)) {
      fail(what, "direction of axis " + std::to_string(a) + " " + format_vector(direction.col(a)) +
                     " has norm " + std::to_string(norm) + ", expected unit length");
    }
  }
  if (!origin_mm.allFinite()) fail(what, "origin " + format_vector(origin_mm) + " is not finite");
}

void apply_attenuation(Volume& volume, AttenuationModel model, double mu_water_per_mm) {
  if (model == AttenuationModel::Mu) return;  // values already are mu in 1/mm; mu_water is not used
  if (!(std::isfinite(mu_water_per_mm) && mu_water_per_mm > 0)) {
    fail(volume.source, "mu_water " + std::to_string(mu_water_per_mm) + " /mm must be finite and positive");
  }
  float* data = volume.data.data();
  tbb::parallel_for(tbb::blocked_range<size_t>(0, volume.data.size(), 1 << 16),
                    [data, mu_water_per_mm](const tbb::blocked_range<size_t>& range) {
                      for (size_t n = range.begin(); n != range.end(); ++n) {
                        // Double so HU -> mu does not depend on float rounding of mu_water / 1000.
                        const double hu = static_cast<double>(data[n]);
                        const double mu = mu_water_per_mm * (1.0 + hu / 1000.0);
                        data[n] = static_cast<float>(mu > 0.0 ? mu : 0.0);
                      }
                    });
}

}  // namespace drrlab
