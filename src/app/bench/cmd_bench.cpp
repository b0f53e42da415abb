// drrlab bench exact: speed and accuracy of the exact caster on the two shared CTs,
// against plastimatch (exact and uniform) and an independent long-double Siddon.
//
// Fairness rules the code keeps:
//   * Both renderers see the same rays. plastimatch is run first and OUR imager is
//     derived from the projection-matrix file it writes beside each image, then checked
//     against the requested geometry (so a misread convention fails loudly).
//   * Both renderers see the same field. plastimatch ignores direction cosines, so it
//     gets the mu volume re-indexed to identity direction (same voxels, same places).
//   * The reference integrates mu computed in double from the file's HU, so the float32
//     storage of our volume is the only loss ours is charged with.
//   * Only the render call is timed for ours (minimum of --repeat, or median with --median).
//     For plastimatch its own "Total time" line is used (the same statistic): it covers the render and writing
//     the image ("I/O time", kept in the CSV) but not process start or reading the
//     volume (checked on 1.9.4: an 8 x 8 DRR of a 5.5 MB volume reports 0.8 ms of a
//     0.19 s run), so it is the closest to a render-only time we can get from outside.
#include <malloc.h>
#include <sys/resource.h>
#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <unistd.h>

#include <algorithm>
#include <array>
#include <bit>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <limits>
#include <optional>
#include <sstream>
#include <string>
#include <vector>

#include "reference/exact_caster.h"
#include "reference/oracle/siddon.h"
#include "core/atomic_file.h"
#include "app/commands.h"
#include "core/error.h"
#include "core/imaging_model.h"
#include "app/bench/plot.h"
#include "core/progress.h"
#include "core/volume.h"

namespace drrlab::cli {

namespace {

namespace fs = std::filesystem;

constexpr double kMuWater = 0.02;          // 1/mm
constexpr double kSourceToIsoMm = 1000.0;  // plastimatch --sad
constexpr double kSourceToDetMm = 1500.0;  // plastimatch --sid
constexpr double kDetectorMm = 409.6;      // square detector side
// plastimatch's pixel values are the line integral divided by 10 (seen on a uniform
// 0.001/mm slab whose 29 integrated 2 mm voxels read 0.0058): x 10 restores mu * mm.
constexpr double kPlastimatchScale = 10.0;
// At most kMaxReferenceSide^2 = 16384 reference rays per image when --reference-stride
// is not given: the long-double Siddon (all plane crossings, sorted) costs far more per
// ray than a traversal, and 16k pixels already give a stable median and a telling maximum.
constexpr int kMaxReferenceSide = 128;
// Pixels whose reference is below this fraction of the image maximum are left out of
// the relative errors: they are rays grazing air, where |x - ref| / ref divides by ~0.
constexpr double kSignificantFraction = 1e-3;

const char* const kCtFiles[] = {"abdomen_pelvis_ct_3mm.nii.gz", "chest_ct_1p5mm.nii.gz"};

struct BenchOptions {
  std::string data;
  std::vector<int> sizes{256, 512, 1024};
  int repeat = 3;
  bool median = false;  // summarise the repeats by their median instead of their minimum
  std::string out = "out/bench";
  bool no_plastimatch = false;
  int reference_stride = 0;  // 0: automatic
  std::string plastimatch;   // empty: searched on PATH
};

// ---------------------------------------------------------------------------------
// Small utilities
// ---------------------------------------------------------------------------------

double seconds_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

double median(std::vector<double> v);
// The statistic of the timed repeats: the minimum by default (the least disturbed run; these
// machines are shared and noisy, and both renderers are summarised the same way), or the median.
double summarise_times(const std::vector<double>& v, bool use_median) {
  return use_median ? median(v) : *std::min_element(v.begin(), v.end());
}

double median(std::vector<double> v) {
  if (v.empty()) return std::numeric_limits<double>::quiet_NaN();
  std::sort(v.begin(), v.end());
  const size_t m = v.size() / 2;
  return v.size() % 2 ? v[m] : 0.5 * (v[m - 1] + v[m]);
}

int64_t peak_rss_bytes() {
  rusage u{};
  if (getrusage(RUSAGE_SELF, &u) != 0) return -1;
  return static_cast<int64_t>(u.ru_maxrss) * 1024;  // Linux reports KiB
}

// Starts a new peak-RSS window, so that ru_maxrss afterwards is the peak of what follows
// rather than of the whole run (the previous CT, the allocator's retained free blocks):
// freed heap goes back to the OS, then the kernel's high-water mark is reset to the
// current RSS ("5" into /proc/self/clear_refs, Linux >= 4.0). False where unsupported;
// the peaks are then monotone over the run.
bool reset_peak_rss() {
  malloc_trim(0);
  std::ofstream f("/proc/self/clear_refs");
  f << "5";
  f.close();
  return static_cast<bool>(f);
}

double mib(int64_t bytes) { return static_cast<double>(bytes) / (1024.0 * 1024.0); }

// Single-quoted for /bin/sh: nothing inside is interpreted.
std::string shell_quote(const std::string& s) {
  std::string q = "'";
  for (char c : s) q += c == '\'' ? std::string("'\\''") : std::string(1, c);
  return q + "'";
}

std::string fmt(const char* format, double v) {
  char buf[64];
  std::snprintf(buf, sizeof buf, format, v);
  return buf;
}

std::string read_text_file(const fs::path& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) fail(path.string(), "cannot open");
  return std::string(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
}

// Written beside the destination and renamed: the file is whole or absent.
void write_text_atomic(const fs::path& path, const std::string& text) { write_file_atomically(path, text, "file"); }

// The executable `name` on $PATH, or empty.
fs::path find_on_path(const std::string& name) {
  const char* path = std::getenv("PATH");
  if (!path) return {};
  std::stringstream dirs(path);
  std::string dir;
  while (std::getline(dirs, dir, ':')) {
    if (dir.empty()) dir = ".";
    const fs::path candidate = fs::path(dir) / name;
    std::error_code ec;
    if (fs::is_regular_file(candidate, ec) && access(candidate.c_str(), X_OK) == 0) return candidate;
  }
  return {};
}

// "abdomen_pelvis_ct_3mm.nii.gz" -> "abdomen_pelvis_ct_3mm" (table, CSV) and "abdomen" (plot).
std::string ct_name(const std::string& file) { return file.substr(0, file.find('.')); }
std::string ct_short_name(const std::string& file) { return file.substr(0, file.find('_')); }

// Removes a scratch folder on every exit path (success or error).
class ScratchDir {
 public:
  explicit ScratchDir(fs::path p) : path_(std::move(p)) {
    std::error_code ec;
    fs::remove_all(path_, ec);
    fs::create_directories(path_, ec);
    if (ec) fail(path_.string(), "cannot create scratch folder: " + ec.message());
  }
  ~ScratchDir() {
    std::error_code ec;
    fs::remove_all(path_, ec);
  }
  ScratchDir(const ScratchDir&) = delete;
  ScratchDir& operator=(const ScratchDir&) = delete;
  const fs::path& path() const { return path_; }

 private:
  fs::path path_;
};

// ---------------------------------------------------------------------------------
// Geometry
// ---------------------------------------------------------------------------------

// The requested AP view in LPS: source anterior (-y) of the isocentre, detector
// posterior, image rows running from head (+z, row 0) to feet, columns along +x.
Imager nominal_ap_imager(const Vec3& iso, int n) {
  Imager im;
  im.name = "ap";
  im.source_w_mm = iso - kSourceToIsoMm * Vec3::UnitY();
  im.center_w_mm = im.source_w_mm + kSourceToDetMm * Vec3::UnitY();
  im.u_w = Vec3::UnitX();
  im.v_w = -Vec3::UnitZ();
  im.cols = im.rows = n;
  im.du_mm = im.dv_mm = kDetectorMm / n;
  return im;
}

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

IdentityReindex identity_reindex(const Volume& v) {
  IdentityReindex m;
  for (int a = 0; a < 3; ++a) {
    int b = -1;
    bool ok = true;
    for (int r = 0; r < 3; ++r) {
      const double x = std::abs(v.direction(r, a));
      if (std::abs(x - 1.0) <= 1e-6 && b < 0)
        b = r;
      else if (x > 1e-6)
        ok = false;  // a second non-zero entry: an oblique or sheared axis
    }
    if (!ok || b < 0 || m.from_axis[b] >= 0) {
      std::ostringstream d;
      d << v.direction.format(Eigen::IOFormat(6, Eigen::DontAlignCols, " ", "; ", "", "", "[", "]"));
      fail(v.source, "direction " + d.str() +
                         " is not a signed permutation of the axes; plastimatch ignores direction cosines "
                         "and could not be given the same geometry");
    }
    m.from_axis[b] = a;
    m.sign[a] = v.direction(b, a) > 0 ? 1 : -1;
  }
  Vec3 first_ijk;  // volume index of the new voxel (0, 0, 0)
  for (int b = 0; b < 3; ++b) {
    const int a = m.from_axis[b];
    m.dims[b] = v.dims[a];
    m.spacing_mm[b] = v.spacing_mm[a];
    first_ijk[a] = m.sign[a] > 0 ? 0.0 : static_cast<double>(v.dims[a] - 1);
  }
  m.origin_mm = v.T_ct_ijk() * first_ijk;
  return m;
}

// Streams the re-indexed volume into an uncompressed MetaImage, one x row at a time: a
// full re-indexed copy would raise this process's peak RSS before our renders are
// measured. A scratch file for plastimatch only, hence not atomic.
void write_identity_mha(const fs::path& path, const Volume& v, const IdentityReindex& m) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  if (!out) fail(path.string(), "cannot create");
  char header[1024];
  std::snprintf(header, sizeof header,
                "ObjectType = Image\nNDims = 3\nBinaryData = True\nBinaryDataByteOrderMSB = %s\n"
                "CompressedData = False\nTransformMatrix = 1 0 0 0 1 0 0 0 1\nOffset = %.17g %.17g %.17g\n"
                "CenterOfRotation = 0 0 0\nElementSpacing = %.17g %.17g %.17g\nDimSize = %lld %lld %lld\n"
                "ElementType = MET_FLOAT\nElementDataFile = LOCAL\n",
                std::endian::native == std::endian::big ? "True" : "False", m.origin_mm[0], m.origin_mm[1],
                m.origin_mm[2], m.spacing_mm[0], m.spacing_mm[1], m.spacing_mm[2],
                static_cast<long long>(m.dims[0]), static_cast<long long>(m.dims[1]),
                static_cast<long long>(m.dims[2]));
  out << header;
  std::vector<float> row(static_cast<size_t>(m.dims[0]));
  std::array<int64_t, 3> n{}, old{};
  for (n[2] = 0; n[2] < m.dims[2]; ++n[2])
    for (n[1] = 0; n[1] < m.dims[1]; ++n[1]) {
      for (n[0] = 0; n[0] < m.dims[0]; ++n[0]) {
        for (int b = 0; b < 3; ++b) {
          const int a = m.from_axis[b];
          old[a] = m.sign[a] > 0 ? n[b] : v.dims[a] - 1 - n[b];
        }
        row[static_cast<size_t>(n[0])] = v.at(old[0], old[1], old[2]);
      }
      out.write(reinterpret_cast<const char*>(row.data()), static_cast<std::streamsize>(row.size() * 4));
    }
  out.close();
  if (!out) fail(path.string(), "cannot write");
}

// ---------------------------------------------------------------------------------
// plastimatch
// ---------------------------------------------------------------------------------

struct Pfm {
  int width = 0, height = 0;
  std::vector<float> data;  // in file order: row after row as stored
};

Pfm read_pfm(const fs::path& path) {
  const std::string ctx = path.string();
  std::ifstream in(path, std::ios::binary);
  if (!in) fail(ctx, "cannot open PFM");
  std::string magic;
  Pfm p;
  double scale = 0;
  in >> magic >> p.width >> p.height >> scale;
  if (!in || magic != "Pf") fail(ctx, "not a greyscale PFM (expected magic Pf)");
  if (p.width <= 0 || p.height <= 0 || p.width > 65536 || p.height > 65536 || scale == 0)
    fail(ctx, "bad PFM header");
  in.get();  // the single whitespace byte that ends the header
  p.data.resize(static_cast<size_t>(p.width) * static_cast<size_t>(p.height));
  in.read(reinterpret_cast<char*>(p.data.data()),
          static_cast<std::streamsize>(p.data.size() * sizeof(float)));
  if (in.gcount() != static_cast<std::streamsize>(p.data.size() * sizeof(float)))
    fail(ctx, "truncated PFM data");
  // A negative scale means little-endian samples.
  const bool file_little = scale < 0;
  if (file_little != (std::endian::native == std::endian::little))
    for (float& f : p.data) {
      uint32_t bits;
      std::memcpy(&bits, &f, 4);
      bits = __builtin_bswap32(bits);
      std::memcpy(&f, &bits, 4);
    }
  return p;
}

// The projection-matrix file plastimatch writes beside each image (prefix0000.txt).
struct ProjectionFile {
  double ic[2];  // image centre in pixels: column coordinate, row coordinate
  Eigen::Matrix<double, 3, 4> P;
  double sad = 0, sid = 0;
  Vec3 nrm;
  Mat4 extrinsic;
  Eigen::Matrix<double, 3, 4> intrinsic;
};

ProjectionFile read_projection_file(const fs::path& path) {
  const std::string ctx = path.string();
  std::istringstream in(read_text_file(path));
  ProjectionFile f;
  auto num = [&](const char* what) {
    double x;
    if (!(in >> x)) fail(ctx, std::string("unexpected projection-matrix file layout at ") + what);
    return x;
  };
  auto word = [&](const char* w) {
    std::string s;
    if (!(in >> s) || s != w)
      fail(ctx, std::string("unexpected projection-matrix file layout: expected ") + w);
  };
  f.ic[0] = num("image centre");
  f.ic[1] = num("image centre");
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 4; ++c) f.P(r, c) = num("projection matrix");
  f.sad = num("sad");
  f.sid = num("sid");
  for (int a = 0; a < 3; ++a) f.nrm[a] = num("normal");
  word("Extrinsic");
  for (int r = 0; r < 4; ++r)
    for (int c = 0; c < 4; ++c) f.extrinsic(r, c) = num("extrinsic matrix");
  word("Intrinsic");
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 4; ++c) f.intrinsic(r, c) = num("intrinsic matrix");
  return f;
}

// Our imager from plastimatch's camera model. The extrinsic matrix maps room (LPS) points
// to camera coordinates, x_cam = R p + t, with the source at the camera origin and the
// detector in the plane z_cam = sid; the intrinsic diag(1/ps_c, 1/ps_r, 1/sid) and the
// image centre ic then put detector point (x_cam, y_cam, sid) at pixel coordinates
// (ic_c + x_cam / ps_c, ic_r + y_cam / ps_r) - checked on plastimatch 1.9.4: P = K [R|t],
// and a point projects to the column (first coordinate) and row it lands in. Pixel
// (c, r) is therefore centred at camera point ((c - ic_c) ps_c, (r - ic_r) ps_r, sid):
// u = R^T e_x, v = R^T e_y, and the detector centre follows from ic.
Imager imager_from_projection(const ProjectionFile& f, int cols, int rows, const std::string& ctx) {
  const Mat3 R = f.extrinsic.topLeftCorner<3, 3>();
  const Vec3 t = f.extrinsic.topRightCorner<3, 1>();
  if ((R * R.transpose() - Mat3::Identity()).cwiseAbs().maxCoeff() > 1e-6)
    fail(ctx, "extrinsic rotation is not orthonormal");
  const auto& K = f.intrinsic;
  if (K(0, 1) != 0 || K(1, 0) != 0 || K(0, 2) != 0 || K(1, 2) != 0 || K(2, 0) != 0 || K(2, 1) != 0 ||
      K.col(3).cwiseAbs().maxCoeff() != 0 || !(K(0, 0) > 0) || !(K(1, 1) > 0) || !(K(2, 2) > 0))
    fail(ctx, "intrinsic matrix is not diag(1/ps, 1/ps, 1/sid)");
  // The printed P must be K [R|t]: otherwise the reading of the matrices above is wrong.
  const Eigen::Matrix<double, 3, 4> KE = K.leftCols<3>() * f.extrinsic.topRows<3>();
  for (int r = 0; r < 3; ++r) {
    const double scale = KE.row(r).cwiseAbs().maxCoeff();
    if ((KE.row(r) - f.P.row(r)).cwiseAbs().maxCoeff() > 1e-6 * scale)
      fail(ctx, "projection matrix is not intrinsic * extrinsic");
  }
  if (std::abs(1.0 / K(2, 2) - f.sid) > 1e-6 * f.sid) fail(ctx, "intrinsic 1/sid disagrees with sid");
  // Gram-Schmidt: the file's 9 significant digits leave the axes orthonormal only to
  // ~1e-9, and Imager::validate() asks for 1e-9. w (towards the detector) is taken from
  // R, not from u x v, so that the handedness of plastimatch's camera does not matter.
  const Vec3 u = R.row(0).transpose().normalized();
  Vec3 v = R.row(1).transpose();
  v = (v - v.dot(u) * u).normalized();
  Vec3 w = R.row(2).transpose();
  w = (w - w.dot(u) * u - w.dot(v) * v).normalized();
  Imager im;
  im.name = "ap";
  im.source_w_mm = -R.transpose() * t;
  im.du_mm = 1.0 / K(0, 0);
  im.dv_mm = 1.0 / K(1, 1);
  im.cols = cols;
  im.rows = rows;
  im.u_w = u;
  im.v_w = v;
  im.center_w_mm = im.source_w_mm + ((0.5 * (cols - 1) - f.ic[0]) * im.du_mm) * u +
                   ((0.5 * (rows - 1) - f.ic[1]) * im.dv_mm) * v + f.sid * w;
  im.validate(ctx);
  return im;
}

// Largest distance between the sources and the four corner pixel centres of two imagers.
double imager_distance_mm(const Imager& a, const Imager& b) {
  double d = (a.source_w_mm - b.source_w_mm).norm();
  for (double c : {0.0, a.cols - 1.0})
    for (double r : {0.0, a.rows - 1.0})
      d = std::max(d, (a.pixel_center_w(c, r) - b.pixel_center_w(c, r)).norm());
  return d;
}

// First line of `plastimatch --version` (for the report: the conventions verified in
// this file are those of 1.9.4).
std::string plastimatch_version(const fs::path& exe) {
  const std::string cmd = shell_quote(exe.string()) + " --version 2>&1";
  FILE* pipe = popen(cmd.c_str(), "r");
  if (!pipe) return "version unknown";
  char line[256] = {0};
  const bool got = std::fgets(line, sizeof line, pipe) != nullptr;
  pclose(pipe);
  std::string v = got ? line : "version unknown";
  while (!v.empty() && (v.back() == '\n' || v.back() == '\r')) v.pop_back();
  return v;
}

struct PlastimatchRun {
  double total_s = 0, io_s = 0;  // medians over the repeats
  fs::path pfm;                  // the image, read later (load_plastimatch_image)
  ProjectionFile projection;
};

double parse_seconds(const std::string& log, const std::string& key, const std::string& ctx) {
  const size_t at = log.rfind(key);
  if (at == std::string::npos) fail(ctx, "plastimatch printed no \"" + key + "\" line");
  return std::strtod(log.c_str() + at + key.size(), nullptr);
}

PlastimatchRun run_plastimatch(const fs::path& exe, const std::string& algorithm, int n, const Vec3& iso,
                               const fs::path& mha, const fs::path& dir, int repeat, int threads,
                               bool use_median) {
  PlastimatchRun res;
  const fs::path prefix = dir / (algorithm + "_" + std::to_string(n) + "_");
  const fs::path log_path = dir / (algorithm + "_" + std::to_string(n) + ".log");
  char geometry[512];
  // -n is the detector normal pointing towards the source (here anterior, -y); --vup
  // points from the detector centre to the top row (head, +z). %.17g: the isocentre
  // reaches plastimatch as the exact double we use.
  std::snprintf(geometry, sizeof geometry,
                "-r \"%d %d\" -z \"%.17g %.17g\" -o \"%.17g %.17g %.17g\" -n \"0 -1 0\" --vup \"0 0 1\" "
                "--sad %.17g --sid %.17g",
                n, n, kDetectorMm, kDetectorMm, iso[0], iso[1], iso[2], kSourceToIsoMm, kSourceToDetMm);
  std::string cmd = threads > 0 ? "OMP_NUM_THREADS=" + std::to_string(threads) + " " : std::string();
  cmd += shell_quote(exe.string()) + " drr -i " + algorithm + " -P none -t pfm " + geometry + " -O " +
         shell_quote(prefix.string()) + " " + shell_quote(mha.string()) + " > " +
         shell_quote(log_path.string()) + " 2>&1";
  std::vector<double> totals, ios;
  for (int k = 0; k < repeat; ++k) {
    const int rc = std::system(cmd.c_str());
    std::string log;
    std::error_code ec;
    if (fs::exists(log_path, ec)) log = read_text_file(log_path);
    if (rc != 0) {
      const std::string tail = log.size() > 600 ? log.substr(log.size() - 600) : log;
      fail("plastimatch", "exit status " + std::to_string(rc) + " for: " + cmd + "\n" + tail);
    }
    totals.push_back(parse_seconds(log, "Total time:", log_path.string()));
    ios.push_back(log.find("I/O time:") != std::string::npos
                      ? parse_seconds(log, "I/O time:", log_path.string())
                      : 0.0);
  }
  res.total_s = summarise_times(totals, use_median);
  res.io_s = summarise_times(ios, use_median);

  res.pfm = prefix.string() + "0000.pfm";
  res.projection = read_projection_file(prefix.string() + "0000.txt");
  return res;
}

// plastimatch's image in mu * mm, in the pixel order of imager_from_projection().
std::vector<double> load_plastimatch_image(const fs::path& path, int n) {
  const Pfm pfm = read_pfm(path);
  if (pfm.width != n || pfm.height != n)
    fail(path.string(), "expected " + std::to_string(n) + " x " + std::to_string(n) + " pixels, got " +
                            std::to_string(pfm.width) + " x " + std::to_string(pfm.height));
  // Row order: plastimatch writes its pixel row 0 (row coordinate 0 of the projection
  // matrix, the --vup side) FIRST, ignoring the PFM convention that the first stored row
  // is the bottom of the image; columns are stored in increasing column coordinate. File
  // sample r * width + c is therefore pixel (c, r) of the imager imager_from_projection()
  // derives, with c, r the pixel centre's coordinates (ic = (N-1)/2 is the middle).
  // Verified at N = 256 against our render of that imager, relative difference over
  // pixels above 1e-3 of the maximum (max / median):
  //   this mapping                abdomen 1.6e-2 / 6.7e-4   chest 0.84 / 8.8e-3
  //   rows flipped (PFM order)            0.31 / 5.4e-2           84 / 0.25
  //   columns flipped                     0.47 / 2.7e-2           49 / 0.22
  //   transposed (any flips)           >= 0.61 / 6.0e-2       >= 367 / 0.70
  //   our imager moved by half a pixel (u, v or both): median x3 to x6 worse on both CTs.
  // The chest's remaining maximum sits on rays that graze the box's side faces (4e-2 on
  // rays entering and leaving through the y faces 1.5 voxels inside the edges); its median
  // is one 1.5 mm voxel of its ~189 mm path: plastimatch's exact mode drops the last voxel
  // of a ray (a uniform 30-voxel slab integrates as 29), which costs little where the
  // volume ends in air (the abdomen) and ~1/n_y where it ends in tissue (the chest).
  std::vector<double> U(pfm.data.size());
  for (size_t i = 0; i < pfm.data.size(); ++i) U[i] = kPlastimatchScale * static_cast<double>(pfm.data[i]);
  return U;
}

// ---------------------------------------------------------------------------------
// Accuracy
// ---------------------------------------------------------------------------------

struct ErrorStats {
  double max_rel = std::numeric_limits<double>::quiet_NaN();
  double median_rel = std::numeric_limits<double>::quiet_NaN();
  double rms_rel = std::numeric_limits<double>::quiet_NaN();
  int64_t significant = 0;
};

// x and ref over the sampled pixels (same order).
ErrorStats error_stats(const std::vector<double>& x, const std::vector<double>& ref) {
  ErrorStats s;
  double ref_max = 0;
  for (double r : ref) ref_max = std::max(ref_max, r);
  if (!(ref_max > 0) || x.empty()) return s;
  std::vector<double> rel;
  double sq = 0;
  for (size_t i = 0; i < ref.size(); ++i) {
    const double d = x[i] - ref[i];
    sq += d * d;
    if (ref[i] > kSignificantFraction * ref_max) rel.push_back(std::abs(d) / ref[i]);
  }
  s.significant = static_cast<int64_t>(rel.size());
  s.rms_rel = std::sqrt(sq / static_cast<double>(ref.size())) / ref_max;
  if (!rel.empty()) {
    s.max_rel = *std::max_element(rel.begin(), rel.end());
    s.median_rel = median(std::move(rel));
  }
  return s;
}

// Median of |x - y| / y over the pixels where y > kSignificantFraction * max(y).
double median_relative_difference(const std::vector<double>& x, const std::vector<double>& y) {
  double y_max = 0;
  for (double v : y) y_max = std::max(y_max, v);
  std::vector<double> rel;
  for (size_t i = 0; i < y.size() && i < x.size(); ++i)
    if (y[i] > kSignificantFraction * y_max) rel.push_back(std::abs(x[i] - y[i]) / y[i]);
  return median(std::move(rel));
}

// ---------------------------------------------------------------------------------
// Results
// ---------------------------------------------------------------------------------

struct Row {
  std::string ct, ct_short, renderer, renderer_id;
  int n = 0;
  double time_s = 0;
  int64_t rays = 0, voxel_steps = -1;  // -1: not known
  double speedup = std::numeric_limits<double>::quiet_NaN();
  ErrorStats err;
  bool is_reference = false;
  int64_t ref_pixels = 0;
  int stride = 1;
  int64_t peak_rss = 0, volume_bytes = 0, image_bytes = 0;
  double io_s = std::numeric_limits<double>::quiet_NaN();
};

std::string csv_num(double v) {
  if (!std::isfinite(v)) return "";
  char buf[40];
  std::snprintf(buf, sizeof buf, "%.9g", v);
  return buf;
}

std::string csv_text(const std::vector<Row>& rows) {
  std::string s =
      "ct,n,renderer,time_s,rays,rays_per_s,voxel_steps,voxel_steps_per_s,speedup_vs_plastimatch_exact,"
      "max_rel,median_rel,rms_rel,ref_pixels,ref_significant_pixels,reference_stride,peak_rss_bytes,"
      "volume_bytes,image_bytes,plastimatch_io_s\n";
  for (const Row& r : rows) {
    s += r.ct + "," + std::to_string(r.n) + "," + r.renderer_id + "," + csv_num(r.time_s) + "," +
         std::to_string(r.rays) + "," + csv_num(r.rays / r.time_s) + ",";
    s += (r.voxel_steps >= 0 ? std::to_string(r.voxel_steps) : "") + "," +
         (r.voxel_steps >= 0 ? csv_num(r.voxel_steps / r.time_s) : "") + "," + csv_num(r.speedup) + ",";
    s += r.is_reference
             ? ",,,"
             : csv_num(r.err.max_rel) + "," + csv_num(r.err.median_rel) + "," + csv_num(r.err.rms_rel) + ",";
    s += std::to_string(r.ref_pixels) + "," + (r.is_reference ? "" : std::to_string(r.err.significant)) +
         "," + std::to_string(r.stride) + "," +
         (r.peak_rss >= 0 ? std::to_string(r.peak_rss) : std::string()) + "," +
         std::to_string(r.volume_bytes) + "," + std::to_string(r.image_bytes) + "," + csv_num(r.io_s) + "\n";
  }
  return s;
}

void print_table(const std::vector<Row>& rows) {
  std::printf("%-22s %5s  %-20s %9s %10s %10s %8s %10s %10s %10s\n", "ct", "N", "renderer", "time_s",
              "rays/s", "vsteps/s", "speedup", "max_rel", "median_rel", "rms_rel");
  std::string last;
  for (const Row& r : rows) {
    const std::string block = r.ct + std::to_string(r.n);
    if (!last.empty() && block != last) std::printf("\n");
    last = block;
    std::printf("%-22s %5d  %-20s %9.4f %10.3g %10s %8s ", r.ct.c_str(), r.n, r.renderer.c_str(), r.time_s,
                r.rays / r.time_s, r.voxel_steps >= 0 ? fmt("%.3g", r.voxel_steps / r.time_s).c_str() : "-",
                std::isfinite(r.speedup) ? fmt("%.2f", r.speedup).c_str() : "-");
    if (r.is_reference)
      std::printf("%10s %10s %10s\n", "(ref)", "(ref)", "(ref)");
    else
      std::printf("%10.3g %10.3g %10.3g\n", r.err.max_rel, r.err.median_rel, r.err.rms_rel);
  }
}

// ---------------------------------------------------------------------------------
// The benchmark
// ---------------------------------------------------------------------------------

void run_bench_exact(const BenchOptions& opt, const Common& common) {
  const auto guard = apply_common(common);
  const auto start = std::chrono::steady_clock::now();
  fs::path data_dir = opt.data;
  if (data_dir.empty()) {
    const char* env = std::getenv("DRRLAB_DATA_DIR");
    data_dir = env && *env ? fs::path(env) : fs::path("../shared/data");
  }
  for (int n : opt.sizes)
    if (n < 1 || n > 16384) fail("--sizes", "detector size " + std::to_string(n) + " is outside 1..16384");
  if (opt.sizes.empty()) fail("--sizes", "no detector sizes given");
  for (const char* file : kCtFiles) {
    std::error_code ec;
    if (!fs::is_regular_file(data_dir / file, ec))
      fail((data_dir / file).string(), "CT not found (set --data or DRRLAB_DATA_DIR)");
  }

  // plastimatch: explicit path, else $PATH; absent is not an error, only a note.
  fs::path exe;
  std::string peer_note;
  if (opt.no_plastimatch) {
    peer_note = "plastimatch: not run (--no-plastimatch); only ours and the reference are reported";
  } else if (!opt.plastimatch.empty()) {
    exe = opt.plastimatch;
    if (access(exe.c_str(), X_OK) != 0) fail(exe.string(), "--plastimatch is not an executable file");
  } else {
    exe = find_on_path("plastimatch");
    if (exe.empty()) peer_note = "plastimatch: not found on PATH; only ours and the reference are reported";
  }
  const bool with_peer = !exe.empty();

  const fs::path out_dir = opt.out;
  {
    std::error_code ec;
    fs::create_directories(out_dir, ec);
    if (ec) fail(out_dir.string(), "cannot create output folder: " + ec.message());
  }
  std::optional<ScratchDir> scratch;
  if (with_peer) scratch.emplace(out_dir / ("tmp-plastimatch-" + std::to_string(getpid())));

  // One detector size of one CT. Phase 1 renders and times everything and keeps only the
  // sampled pixels; phase 2 computes the reference for them. The reference's double mu
  // (8 bytes a voxel) is thus allocated only after every render of ours was measured,
  // and no full image outlives its size: the peak RSS of each of our rows is our own.
  struct Case {
    std::string file, name, short_name;
    int n = 0, stride = 1;
    Imager imager;
    std::vector<int64_t> pixels;               // sampled pixels, r * n + c
    std::vector<std::vector<double>> sampled;  // one per row in `rows`, at `pixels`
    std::vector<Row> rows;                     // ours, then plastimatch exact and uniform when run
    double pm_exact_s = std::numeric_limits<double>::quiet_NaN();
  };
  auto sample = [](const std::vector<double>& image, const std::vector<int64_t>& pixels) {
    std::vector<double> v(pixels.size());
    for (size_t i = 0; i < pixels.size(); ++i) v[i] = image[static_cast<size_t>(pixels[i])];
    return v;
  };

  bool rss_windows = reset_peak_rss();
  const int64_t rss_start = peak_rss_bytes();
  std::vector<std::pair<std::string, int64_t>> load_peaks;  // per CT: reading + preparing
  double max_geometry_mm = 0;                               // derived imagers vs the requested view
  const Pose pose;                                          // identity: world = CT frame
  std::vector<Case> cases;
  for (const char* file : kCtFiles) {
    const fs::path path = data_dir / file;
    rss_windows = reset_peak_rss() && rss_windows;
    Volume mu = read_volume(path);
    apply_attenuation(mu, AttenuationModel::HU, kMuWater);
    const Vec3 iso = mu.center_ct_mm();
    const int64_t volume_bytes = mu.voxel_count() * static_cast<int64_t>(sizeof(float));
    fs::path mha;
    if (with_peer) {
      mha = scratch->path() / (ct_name(file) + "_mu.mha");
      write_identity_mha(mha, mu, identity_reindex(mu));
    }
    const ExactCaster caster(mu);
    load_peaks.emplace_back(ct_name(file), peak_rss_bytes());

    for (int n : opt.sizes) {
      Case c;
      c.file = file;
      c.name = ct_name(file);
      c.short_name = ct_short_name(file);
      c.n = n;
      // Automatic: the smallest K with ceil(n / K) <= kMaxReferenceSide.
      c.stride = opt.reference_stride > 0 ? opt.reference_stride
                                          : std::max(1, (n + kMaxReferenceSide - 1) / kMaxReferenceSide);
      for (int r = 0; r < n; r += c.stride)
        for (int col = 0; col < n; col += c.stride) c.pixels.push_back(int64_t{r} * n + col);
      c.imager = nominal_ap_imager(iso, n);
      PlastimatchRun pm_exact, pm_uniform;
      if (with_peer) {
        pm_exact = run_plastimatch(exe, "exact", n, iso, mha, scratch->path(), opt.repeat, common.threads, opt.median);
        const std::string ctx = c.name + " N=" + std::to_string(n) + ": plastimatch projection file";
        c.imager = imager_from_projection(pm_exact.projection, n, n, ctx);
        // The requested view, as we understand plastimatch's options: if this fails, the
        // options or the reading of its camera model are wrong, not the renderers.
        const double d = imager_distance_mm(c.imager, nominal_ap_imager(iso, n));
        max_geometry_mm = std::max(max_geometry_mm, d);
        if (d > 1e-3)
          fail(ctx, "plastimatch's geometry is " + fmt("%.3g", d) + " mm away from the requested AP view");
        c.pm_exact_s = pm_exact.total_s;
      }

      // Ours: only the render call is timed; the previous image is released first so
      // that two never coexist.
      std::vector<double> times;
      int64_t rays = 0, steps = 0;
      Image image;
      // This row's peak: the renders, on top of what is resident (the volume).
      rss_windows = reset_peak_rss() && rss_windows;
      for (int k = 0; k < opt.repeat; ++k) {
        image = Image();
        RenderStats stats;
        const auto t0 = std::chrono::steady_clock::now();
        image = caster.render(c.imager, pose, RenderRequest{}, &stats);
        times.push_back(seconds_since(t0));
        rays = stats.rays;
        steps = stats.voxel_steps;
      }
      Row r;
      r.ct = c.name;
      r.ct_short = c.short_name;
      r.n = n;
      r.renderer = "ours (exact)";
      r.renderer_id = "ours";
      r.time_s = summarise_times(times, opt.median);
      r.rays = rays;
      r.voxel_steps = steps;
      r.stride = c.stride;
      r.ref_pixels = static_cast<int64_t>(c.pixels.size());
      r.volume_bytes = volume_bytes;
      r.image_bytes = static_cast<int64_t>(image.channels.size()) * image.width * image.height *
                      static_cast<int64_t>(sizeof(double));
      r.peak_rss = peak_rss_bytes();
      // The same renders into the one image kept from the last (Renderer::render_into), as a batch
      // or registration loop renders: the fresh output buffer's page faults (about 10 us per 4 KiB
      // on these virtual machines) are then not part of the time. Same pixels.
      std::vector<double> reuse_times;
      for (int k = 0; k < opt.repeat; ++k) {
        const auto t0 = std::chrono::steady_clock::now();
        caster.render_into(c.imager, pose, RenderRequest{}, image);
        reuse_times.push_back(seconds_since(t0));
      }
      Row reused = r;
      reused.renderer = "ours, reused image";
      reused.renderer_id = "ours_reused";
      reused.time_s = summarise_times(reuse_times, opt.median);
      std::vector<double> ours = std::move(*image.find("U"));
      image = Image();
      c.sampled.push_back(sample(ours, c.pixels));
      c.rows.push_back(r);
      c.sampled.push_back(c.sampled.back());
      c.rows.push_back(reused);

      if (with_peer) {
        pm_uniform =
            run_plastimatch(exe, "uniform", n, iso, mha, scratch->path(), opt.repeat, common.threads, opt.median);
        {
          const std::vector<double> U = load_plastimatch_image(pm_exact.pfm, n);
          // Guard against a plastimatch whose conventions differ from the one verified
          // in load_plastimatch_image(): a wrong flip showed a median of 2.7e-2 or more.
          const double m = median_relative_difference(U, ours);
          if (!(m < 0.02))
            std::fprintf(stderr,
                         "drrlab: warning: %s N=%d: plastimatch exact differs from ours by a median %.3g; "
                         "its image orientation may not be the one this benchmark assumes\n",
                         c.name.c_str(), n, m);
          c.sampled.push_back(sample(U, c.pixels));
        }
        c.sampled.push_back(sample(load_plastimatch_image(pm_uniform.pfm, n), c.pixels));
        for (const PlastimatchRun* pm : {&pm_exact, &pm_uniform}) {
          Row q = r;
          const bool is_exact = pm == &pm_exact;
          q.renderer = is_exact ? "plastimatch exact" : "plastimatch uniform";
          q.renderer_id = is_exact ? "plastimatch_exact" : "plastimatch_uniform";
          q.time_s = pm->total_s;
          q.io_s = pm->io_s;
          q.rays = int64_t{n} * n;
          q.voxel_steps = -1;
          q.image_bytes = int64_t{n} * n * static_cast<int64_t>(sizeof(float));
          // Not measured: RUSAGE_CHILDREN's ru_maxrss counts the RSS each child had as
          // a fork of this process before exec, so it reports ours, not plastimatch's.
          q.peak_rss = -1;
          c.rows.push_back(q);
        }
        for (Row& row : c.rows) row.speedup = c.pm_exact_s / row.time_s;
      }
      cases.push_back(std::move(c));
    }
    if (with_peer) {
      std::error_code ec;
      fs::remove(mha, ec);
    }
  }

  // Phase 2: the reference. mu in double from the file's HU (read again, attenuation
  // model Mu: values as stored), so that ours is charged only with its float32 storage.
  std::vector<Row> rows;
  for (const char* file : kCtFiles) {
    rss_windows = reset_peak_rss() && rss_windows;
    Volume geometry = read_volume(data_dir / file);
    apply_attenuation(geometry, AttenuationModel::Mu, kMuWater);
    std::vector<double> mu_ref(geometry.data.size());
    for (size_t i = 0; i < mu_ref.size(); ++i)
      mu_ref[i] = std::max(0.0, kMuWater * (1.0 + static_cast<double>(geometry.data[i]) / 1000.0));
    // siddon_reference() reads `values` instead of the float data when given them.
    geometry.data = std::vector<float>();
    const Eigen::Isometry3d T_ct_w = pose.T_ct_w();
    for (Case& c : cases) {
      if (c.file != file) continue;
      const int n = c.n;
      std::vector<double> ref(c.pixels.size());
      ProgressReporter progress("reference " + c.short_name + " " + std::to_string(n),
                                static_cast<int64_t>(c.pixels.size()));
      const auto t0 = std::chrono::steady_clock::now();
      tbb::parallel_for(
          tbb::blocked_range<size_t>(0, c.pixels.size(), 64), [&](const tbb::blocked_range<size_t>& b) {
            for (size_t i = b.begin(); i != b.end(); ++i) {
              const int col = static_cast<int>(c.pixels[i] % n);
              const int row = static_cast<int>(c.pixels[i] / n);
              ref[i] = static_cast<double>(siddon_reference(
                  geometry, c.imager.source_w_mm, c.imager.pixel_center_w(col, row), T_ct_w, &mu_ref));
            }
            progress.add(static_cast<int64_t>(b.size()));
          });
      const double ref_time = seconds_since(t0);
      progress.done();
      for (size_t k = 0; k < c.rows.size(); ++k) c.rows[k].err = error_stats(c.sampled[k], ref);
      Row q = c.rows.front();
      q.renderer = "reference (Siddon)";
      q.renderer_id = "reference";
      q.is_reference = true;
      q.time_s = ref_time;
      q.rays = static_cast<int64_t>(c.pixels.size());
      q.voxel_steps = -1;
      q.speedup = std::numeric_limits<double>::quiet_NaN();  // a sample of the rays: not comparable
      q.err = ErrorStats();
      q.image_bytes = q.rays * static_cast<int64_t>(sizeof(double));
      q.peak_rss = peak_rss_bytes();
      c.rows.push_back(q);
    }
  }
  for (const Case& c : cases) rows.insert(rows.end(), c.rows.begin(), c.rows.end());

  // Report.
  std::printf(
      "drrlab bench exact: AP view, source %.0f mm from the volume centre, detector at %.0f mm, "
      "%.1f mm square; %s of %d run(s)\n",
      kSourceToIsoMm, kSourceToDetMm, kDetectorMm, opt.median ? "median" : "minimum", opt.repeat);
  std::printf(
      "reference: independent long-double Siddon on mu computed in double from HU, every K-th pixel "
      "(K = reference_stride in the CSV); errors over pixels with ref > %.0e * max(ref), RMS relative to "
      "max(ref)\n",
      kSignificantFraction);
  if (!peer_note.empty())
    std::printf("%s\n", peer_note.c_str());
  else
    std::printf(
        "plastimatch: %s (%s); time_s = its \"Total time\" (render + writing its image, not reading the "
        "volume); speedup = plastimatch exact time / row time\n",
        exe.c_str(), plastimatch_version(exe).c_str());
  if (with_peer)
    std::printf(
        "geometry: our imager is derived from plastimatch's projection-matrix files; it lies within %.2g mm "
        "of the requested view (source and corner pixel centres)\n",
        max_geometry_mm);
  std::printf("\n");
  print_table(rows);
  if (rss_windows)
    std::printf(
        "\nmemory: peak RSS (ru_maxrss) of this process, the high-water mark reset before each CT's load and "
        "each size's renders; %.1f MiB before any CT was read (libraries, thread pool)\n",
        mib(rss_start));
  else
    std::printf(
        "\nmemory: peak RSS (ru_maxrss) of this process, monotone over the run (the high-water mark could "
        "not be reset); %.1f MiB before any CT was read\n",
        mib(rss_start));
  for (const auto& [name, peak] : load_peaks)
    std::printf("  %-22s        load peak %7.1f MiB (reading the CT, mu, caster)\n", name.c_str(), mib(peak));
  for (const Row& r : rows)
    if (r.renderer_id == "ours")
      std::printf(
          "  %-22s %5d  render peak %7.1f MiB = start %.1f + %6.1f MiB; volume %5.1f MiB + image "
          "%5.1f MiB = %5.1f MiB\n",
          r.ct.c_str(), r.n, mib(r.peak_rss), mib(rss_start), mib(r.peak_rss - rss_start),
          mib(r.volume_bytes), mib(r.image_bytes), mib(r.volume_bytes + r.image_bytes));

  const fs::path csv = out_dir / "bench_exact.csv";
  write_text_atomic(csv, csv_text(rows));

  std::vector<Series> series;
  for (const char* id : {"ours", "ours_reused", "plastimatch_exact", "plastimatch_uniform"}) {
    Series s;
    for (const Row& r : rows) {
      if (r.renderer_id != id) continue;
      s.label = r.renderer;
      s.x.push_back(r.time_s);
      s.y.push_back(r.err.max_rel);
      s.point_labels.push_back(r.ct_short + " " + std::to_string(r.n));
    }
    if (!s.x.empty()) series.push_back(std::move(s));
  }
  const fs::path png = out_dir / "bench_exact_error_vs_time.png";
  write_plot_png(png, "drrlab bench exact: max relative error vs run time", "run time (s)",
                 "max relative error vs long-double Siddon", series, true, true);
  std::printf("\nwrote %s\nwrote %s\n(total %.1f s)\n", csv.c_str(), png.c_str(), seconds_since(start));
}

}  // namespace

void add_bench_command(CLI::App& app, Common& common) {
  auto* bench = app.add_subcommand("bench", "Benchmarks: speed and accuracy against peers and references");
  bench->require_subcommand(1);
  auto opt = std::make_shared<BenchOptions>();
  auto* exact = bench->add_subcommand(
      "exact", "Exact caster vs plastimatch (exact, uniform) and a long-double Siddon on the shared CTs");
  exact->add_option("--data", opt->data,
                    "folder with abdomen_pelvis_ct_3mm.nii.gz and chest_ct_1p5mm.nii.gz (default: "
                    "$DRRLAB_DATA_DIR, else ../shared/data)");
  exact->add_option("--sizes", opt->sizes, "detector sizes N (N x N pixels), comma separated")
      ->delimiter(',')
      ->capture_default_str();
  exact->add_flag("--median", opt->median, "summarise the timed runs by their median (default: minimum)");
  exact->add_option("--repeat", opt->repeat, "timed runs per renderer (minimum, or median with --median)")
      ->check(CLI::Range(1, 1000))
      ->capture_default_str();
  exact->add_option("--out", opt->out, "output folder (CSV, PNG, scratch)")->capture_default_str();
  exact->add_flag("--no-plastimatch", opt->no_plastimatch, "do not run plastimatch");
  exact->add_option("--plastimatch", opt->plastimatch, "plastimatch executable (default: found on PATH)");
  exact
      ->add_option("--reference-stride", opt->reference_stride,
                   "reference on every K-th pixel in both directions (default: at most 16384 rays per image)")
      ->check(CLI::Range(1, 65536));
  // The global options also after the sub-subcommand (drrlab bench exact --threads 2).
  exact->add_option("--threads", common.threads, "worker threads (default: all cores)")
      ->check(CLI::Range(0, 4096));
  exact->add_flag("--quiet,-q", common.quiet, "no progress bar");
  exact->footer(
      "Writes OUT/bench_exact.csv and OUT/bench_exact_error_vs_time.png; prints the table on stdout.");
  exact->callback([opt, &common] { run_bench_exact(*opt, common); });
  add_bench_smooth_command(bench, common);
  add_bench_transgraph_command(bench, common);
}

}  // namespace drrlab::cli
