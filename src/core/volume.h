// drrlab: the voxel grid and its place in the CT frame.
//
// CT frame: LPS millimetres exactly as ITK reads the file (see imaging_model.h).
// Voxel (i, j, k) is centred at
//     p_ct = origin_mm + direction * diag(spacing_mm) * (i, j, k)^T
// and covers +-spacing/2 along each of its axes: the piecewise-constant field
// of the exact caster. Storage is x fastest: index = i + nx * (j + ny * k).
// Values are float32 (HU as read, or mu in 1/mm after apply_attenuation()).
#pragma once

#include <Eigen/Geometry>
#include <array>
#include <cstdint>
#include <filesystem>
#include <string>
#include <vector>

namespace drrlab {

struct Volume {
  std::array<int64_t, 3> dims{0, 0, 0};
  Eigen::Vector3d spacing_mm{1, 1, 1};
  Eigen::Matrix3d direction = Eigen::Matrix3d::Identity();  // columns: i, j, k axes in CT
  Eigen::Vector3d origin_mm = Eigen::Vector3d::Zero();      // CT point of voxel (0,0,0)
  std::vector<float> data;

  // What the reader found (for `drrlab info`).
  std::string format;       // "nifti", "metaimage", "nrrd", "phantom"
  std::string stored_type;  // e.g. "int16", "float32"
  std::string source;       // file path or phantom description

  int64_t voxel_count() const { return dims[0] * dims[1] * dims[2]; }
  int64_t index(int64_t i, int64_t j, int64_t k) const { return i + dims[0] * (j + dims[1] * k); }
  float at(int64_t i, int64_t j, int64_t k) const { return data[static_cast<size_t>(index(i, j, k))]; }

  // CT mm from continuous voxel index (voxel centres at integers).
  Eigen::Affine3d T_ct_ijk() const;
  // Continuous voxel index from CT mm.
  Eigen::Affine3d T_ijk_ct() const;
  // CT-frame centre of the voxel grid (mean of the first and last voxel centres).
  Eigen::Vector3d center_ct_mm() const;
  // Physical size along each axis: dims * spacing (faces to faces).
  Eigen::Vector3d extent_mm() const {
    return spacing_mm.cwiseProduct(Eigen::Vector3d(dims[0], dims[1], dims[2]));
  }
};

// Throws unless dims are positive, their product does not overflow, the buffer
// (bytes_per_voxel each) fits in the memory of this machine, spacing is finite and
// positive and direction is finite and invertible. `what` names the file.
void validate_geometry(const std::string& what, const std::array<int64_t, 3>& dims,
                       const Eigen::Vector3d& spacing_mm, const Eigen::Matrix3d& direction,
                       const Eigen::Vector3d& origin_mm, int64_t bytes_per_voxel);

// Physical memory of this machine in bytes.
uint64_t physical_memory_bytes();

// Attenuation models of scene-v1 ("hu": mu = max(0, mu_water (1 + HU/1000)); "mu": as is).
enum class AttenuationModel { HU, Mu };
void apply_attenuation(Volume& volume, AttenuationModel model, double mu_water_per_mm);

// Reads .nii, .nii.gz, .mha, .mhd, .nrrd, .nhdr by extension. Every failure throws
// drrlab::Error naming the file (truncated data, header/size mismatch, bad spacing,
// NaN voxels with their count, sizes that overflow or exceed memory, ...).
Volume read_volume(const std::filesystem::path& path);

// Writers used by tests, benchmarks (plastimatch input) and tools. Atomic.
void write_metaimage(const std::filesystem::path& path, const Volume& volume, bool compressed = false);
void write_nifti(const std::filesystem::path& path, const Volume& volume);  // .nii or .nii.gz, float32
void write_nrrd(const std::filesystem::path& path, const Volume& volume, bool gzip = false);

}  // namespace drrlab
