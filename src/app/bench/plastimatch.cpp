// drrlab bench exact: plastimatch as a peer renderer (app/bench/plastimatch.h).
#include "app/bench/plastimatch.h"

#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <bit>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <iterator>
#include <sstream>

#include "app/bench/bench_util.h"
#include "core/error.h"

namespace drrlab::cli::bench {

namespace fs = std::filesystem;

namespace {

// plastimatch's pixel values are the line integral divided by 10 (seen on a uniform
// 0.001/mm slab whose 29 integrated 2 mm voxels read 0.0058): x 10 restores mu * mm.
constexpr double kPlastimatchScale = 10.0;

// Single-quoted for /bin/sh: nothing inside is interpreted.
std::string shell_quote(const std::string& s) {
  std::string q = "'";
  for (char c : s) q += c == '\'' ? std::string("'\\''") : std::string(1, c);
  return q + "'";
}

std::string read_text_file(const fs::path& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) fail(path.string(), "cannot open");
  return std::string(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
}

// The executable `name` on $PATH, or empty.
fs::path find_on_path(const std::string& name) {
  const char* path = std::getenv("PATH");
  if (!path) return {};
  std::stringstream dirs(path);
  std::string dir;
  while (std::getline(dirs, dir, ':')) {
    const fs::path candidate = (dir.empty() ? fs::path(".") : fs::path(dir)) / name;
    std::error_code ec;
    if (fs::is_regular_file(candidate, ec) && access(candidate.c_str(), X_OK) == 0) return candidate;
  }
  return {};
}

}  // namespace

// ---------------------------------------------------------------------------------
// Finding it
// ---------------------------------------------------------------------------------

PlastimatchPeer locate_plastimatch(bool disabled, const std::string& explicit_path) {
  PlastimatchPeer peer;
  if (disabled) {
    peer.note = "plastimatch: not run (--no-plastimatch); only ours and the reference are reported";
  } else if (!explicit_path.empty()) {
    peer.exe = explicit_path;
    if (access(peer.exe.c_str(), X_OK) != 0)
      fail(peer.exe.string(), "--plastimatch is not an executable file");
  } else {
    peer.exe = find_on_path("plastimatch");
    if (peer.exe.empty())
      peer.note = "plastimatch: not found on PATH; only ours and the reference are reported";
  }
  return peer;
}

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

ScratchDir::ScratchDir(fs::path p) : path_(std::move(p)) {
  std::error_code ec;
  fs::remove_all(path_, ec);
  fs::create_directories(path_, ec);
  if (ec) fail(path_.string(), "cannot create scratch folder: " + ec.message());
}

ScratchDir::~ScratchDir() {
  std::error_code ec;
  fs::remove_all(path_, ec);
}

// ---------------------------------------------------------------------------------
// Its input volume
// ---------------------------------------------------------------------------------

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
// Running it, reading its output
// ---------------------------------------------------------------------------------

namespace {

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

double parse_seconds(const std::string& log, const std::string& key, const std::string& ctx) {
  const size_t at = log.rfind(key);
  if (at == std::string::npos) fail(ctx, "plastimatch printed no \"" + key + "\" line");
  return std::strtod(log.c_str() + at + key.size(), nullptr);
}

}  // namespace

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

double imager_distance_mm(const Imager& a, const Imager& b) {
  double d = (a.source_w_mm - b.source_w_mm).norm();
  for (double c : {0.0, a.cols - 1.0})
    for (double r : {0.0, a.rows - 1.0})
      d = std::max(d, (a.pixel_center_w(c, r) - b.pixel_center_w(c, r)).norm());
  return d;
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
                n, n, kApDetectorMm, kApDetectorMm, iso[0], iso[1], iso[2], kApSourceToIsoMm,
                kApSourceToDetectorMm);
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
      const std::string last = last_log_line(log_path);
      // std::system returns a wait status.
      const int status = rc != -1 && WIFEXITED(rc) ? WEXITSTATUS(rc) : rc;
      fail("plastimatch", "exit status " + std::to_string(status) + " for: " + cmd +
                              (last.empty() ? std::string() : " (last output: " + last + ")"));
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

PlastimatchViewsRun run_plastimatch_views(const fs::path& exe, const std::string& algorithm, int n,
                                          const Vec3& iso, const fs::path& mha, const fs::path& dir,
                                          int count, double spacing_deg, int repeat, int threads,
                                          bool use_median) {
  const std::string tag = "views_" + algorithm + "_" + std::to_string(n) + "_" + std::to_string(count);
  const fs::path prefix = dir / (tag + "_");
  const fs::path log_path = dir / (tag + ".log");
  auto image_file = [&](int k, const char* ext) {
    char num[32];
    std::snprintf(num, sizeof num, "%04d", k);
    return fs::path(prefix.string() + num + ext);
  };
  auto remove_images = [&](int from) {
    std::error_code ec;
    for (int k = from; k <= count; ++k)
      for (const char* ext : {".pfm", ".txt"}) fs::remove(image_file(k, ext), ec);
  };
  auto g = [](double x) { return fmt("%.17g", x); };
  const double start_rad = 1.5707963267948966;  // pi / 2: the AP view (see plastimatch.h)
  std::vector<std::string> argv{exe.string(), "drr",
                                "-i",         algorithm,
                                "-P",         "none",
                                "-t",         "pfm",
                                "-r",         std::to_string(n) + " " + std::to_string(n),
                                "-z",         g(kApDetectorMm) + " " + g(kApDetectorMm),
                                "-o",         g(iso[0]) + " " + g(iso[1]) + " " + g(iso[2]),
                                "-y",         g(start_rad),
                                "-N",         g(spacing_deg),
                                "-a",         std::to_string(count),
                                "--sad",      g(kApSourceToIsoMm),
                                "--sid",      g(kApSourceToDetectorMm),
                                "-O",         prefix.string(),
                                mha.string()};
  std::vector<std::string> env;
  if (threads > 0) env.push_back("OMP_NUM_THREADS=" + std::to_string(threads));
  std::vector<double> walls;
  for (int r = 0; r < repeat; ++r) {
    remove_images(0);
    walls.push_back(run_process_timed(argv, log_path, env, "plastimatch"));
    std::error_code ec;
    int written = 0;
    while (written <= count && fs::exists(image_file(written, ".pfm"), ec)) ++written;
    if (written != count)
      fail("plastimatch", "asked for " + std::to_string(count) + " images with -a " + std::to_string(count) +
                              " (gantry form -y/-N) but it wrote " + std::to_string(written) + " (" +
                              prefix.string() + "NNNN.pfm)");
    remove_images(1);  // image 0 is read later
  }
  PlastimatchViewsRun res;
  res.wall_s = summarise_times(walls, use_median);
  res.pfm0 = image_file(0, ".pfm");
  res.projection0 = read_projection_file(image_file(0, ".txt"));
  return res;
}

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

}  // namespace drrlab::cli::bench
