// drrlab CLI: what the benchmarks share (data folder, timing, the standard AP geometry).
#pragma once

#include <chrono>
#include <cstdlib>
#include <filesystem>
#include <string>

#include "core/imaging_model.h"

namespace drrlab::cli::bench {

// --data, else $DRRLAB_DATA_DIR, else ../shared/data (beside the clone).
inline std::filesystem::path data_folder(const std::string& given) {
  if (!given.empty()) return given;
  if (const char* env = std::getenv("DRRLAB_DATA_DIR"); env && *env) return env;
  return "../shared/data";
}

inline double seconds_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

// The benchmarks' AP view of the first issue: source 1000 mm before the isocentre,
// detector 500 mm behind it, 409.6 mm wide, n x n pixels.
inline Imager ap_imager(const Vec3& iso, int n) {
  Imager im;
  im.name = "ap";
  im.source_w_mm = iso + Vec3(0, -1000, 0);
  im.center_w_mm = iso + Vec3(0, 500, 0);
  im.u_w = Vec3::UnitX();
  im.v_w = Vec3(0, 0, -1);
  im.cols = im.rows = n;
  im.du_mm = im.dv_mm = 409.6 / n;
  return im;
}

}  // namespace drrlab::cli::bench
