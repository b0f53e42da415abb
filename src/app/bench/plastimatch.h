// drrlab bench exact: plastimatch as a peer renderer, driven from outside. Finding it,
// giving it our volume (re-indexed to identity direction, as it ignores direction cosines),
// running `plastimatch drr` for the benchmarks' AP view, and reading back its timing, its
// image (PFM) and its camera model (the projection-matrix file it writes beside the image).
// The conventions read here are those verified on plastimatch 1.9.4.
#pragma once

#include <array>
#include <cstdint>
#include <filesystem>
#include <string>
#include <vector>

#include "core/imaging_model.h"
#include "core/volume.h"

namespace drrlab::cli::bench {

// ---------------------------------------------------------------------------------
// Finding it
// ---------------------------------------------------------------------------------

// The executable to run (empty: none), else a note for the report saying why not.
struct PlastimatchPeer {
  std::filesystem::path exe;
  std::string note;
  bool found() const { return !exe.empty(); }
};

// `disabled` (--no-plastimatch): none. `explicit_path` (--plastimatch): that file, which must
// be executable. Otherwise plastimatch on $PATH; absent is not an error, only a note.
PlastimatchPeer locate_plastimatch(bool disabled, const std::string& explicit_path);

// First line of `plastimatch --version` (for the report), or "version unknown".
std::string plastimatch_version(const std::filesystem::path& exe);

// A scratch folder, emptied when created and removed on every exit path (success or error).
class ScratchDir {
 public:
  explicit ScratchDir(std::filesystem::path p);
  ~ScratchDir();
  ScratchDir(const ScratchDir&) = delete;
  ScratchDir& operator=(const ScratchDir&) = delete;
  const std::filesystem::path& path() const { return path_; }

 private:
  std::filesystem::path path_;
};

// ---------------------------------------------------------------------------------
// Its input volume
// ---------------------------------------------------------------------------------

// The same voxels with identity direction: axes whose direction is -e_b are reversed,
// permuted axes are put in x, y, z order, and the origin moves to the voxel that becomes
// (0, 0, 0), so every voxel keeps its CT-frame place. plastimatch needs this because it
// places voxels by origin and spacing only.
struct IdentityReindex {
  std::array<int, 3> from_axis{-1, -1, -1};  // new (world) axis b <- volume axis from_axis[b]
  std::array<int, 3> sign{1, 1, 1};          // direction sign, indexed by the volume axis
  std::array<int64_t, 3> dims{};
  Vec3 spacing_mm, origin_mm;
};

// Fails naming the volume when its direction is not a signed permutation of the axes.
IdentityReindex identity_reindex(const Volume& v);

// Streams the re-indexed volume into an uncompressed MetaImage, one x row at a time: a
// full re-indexed copy would raise this process's peak RSS before our renders are
// measured. A scratch file for plastimatch only, hence not atomic.
void write_identity_mha(const std::filesystem::path& path, const Volume& v, const IdentityReindex& m);

// ---------------------------------------------------------------------------------
// Running it, reading its output
// ---------------------------------------------------------------------------------

// The projection-matrix file plastimatch writes beside each image (prefix0000.txt).
struct ProjectionFile {
  double ic[2];  // image centre in pixels: column coordinate, row coordinate
  Eigen::Matrix<double, 3, 4> P;
  double sad = 0, sid = 0;
  Vec3 nrm;
  Mat4 extrinsic;
  Eigen::Matrix<double, 3, 4> intrinsic;
};

struct PlastimatchRun {
  double total_s = 0, io_s = 0;  // its "Total time" and "I/O time", summarised over the repeats
  std::filesystem::path pfm;     // the image, read later (load_plastimatch_image)
  ProjectionFile projection;
};

// `plastimatch drr -i algorithm` ("exact", "uniform") of `mha` for the n x n AP view about
// `iso` (bench_util.h ap_imager), `repeat` times, its files in `dir`; the times summarised
// as summarise_times(use_median). threads > 0 sets OMP_NUM_THREADS. Fails on a non-zero
// exit status (with the end of its log) or a log without "Total time:".
PlastimatchRun run_plastimatch(const std::filesystem::path& exe, const std::string& algorithm, int n,
                               const Vec3& iso, const std::filesystem::path& mha,
                               const std::filesystem::path& dir, int repeat, int threads, bool use_median);

// Whole-process runs: `plastimatch drr -i algorithm` rendering `count` images of (nearly) the AP
// view in ONE process, wall-clocked from spawning it to its exit (process start, reading `mha`,
// rendering, writing every image). plastimatch 1.9.4 writes a single image when -n/--vup are given,
// whatever -a (num-angles) says, so the view is given in its gantry form instead: no -n/--vup (its
// default vup, +z), -y the start angle - which 1.9.4 reads as RADIANS, while -N, the spacing, is
// read in DEGREES (checked: -y 90 gave the normal of 90 rad, -y 0 -N 90 the normals of 0, 90 and 180
// degrees) - and -a count. -y pi/2 is the AP view (the same projection-matrix normal as -n "0 -1 0";
// pi/2 rounded to float puts the source ~4e-5 mm off), and image k is k * spacing_deg further round.
struct PlastimatchViewsRun {
  double wall_s = 0;           // summarised over the repeats
  std::filesystem::path pfm0;  // image 0 of the last run (kept; the others are removed)
  ProjectionFile projection0;  // its camera model
};

// `repeat` runs; each must write exactly `count` images (fails naming plastimatch otherwise).
PlastimatchViewsRun run_plastimatch_views(const std::filesystem::path& exe, const std::string& algorithm,
                                          int n, const Vec3& iso, const std::filesystem::path& mha,
                                          const std::filesystem::path& dir, int count, double spacing_deg,
                                          int repeat, int threads, bool use_median);

// Our imager from plastimatch's camera model (checked: orthonormal rotation, diagonal
// intrinsic matrix, P = K [R|t]); fails naming `ctx` otherwise.
Imager imager_from_projection(const ProjectionFile& f, int cols, int rows, const std::string& ctx);

// Largest distance between the sources and the four corner pixel centres of two imagers.
double imager_distance_mm(const Imager& a, const Imager& b);

// plastimatch's n x n image in mu * mm, in the pixel order of imager_from_projection().
std::vector<double> load_plastimatch_image(const std::filesystem::path& path, int n);

}  // namespace drrlab::cli::bench
