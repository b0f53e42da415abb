// drrlab: small scatter / line plots written as PNG (benchmark reports, tools).
//
// Drawn with OpenCV primitives only, so reports need no plotting stack. Each series
// gets its own colour and marker; axes are linear (ticks at nice numbers) or log10
// (ticks at decades). Points that cannot be placed (non-finite, or <= 0 on a log axis)
// are skipped, never an error: a benchmark row with zero error simply has no point.
#pragma once

#include <cstdint>
#include <filesystem>
#include <string>
#include <vector>

namespace drrlab {

struct Series {
  std::string label;                      // legend entry
  std::vector<double> x, y;               // same length
  std::vector<std::string> point_labels;  // empty, or one (possibly empty) per point
  bool lines = false;                     // connect consecutive drawable points
};

// Writes a 1100 x 750 RGB PNG (drawn with OpenCV, encoded by libpng, written by
// core/atomic_file.h): the file is whole or absent. Throws
// drrlab::Error naming `path` when it cannot be written or a series is malformed.
void write_plot_png(const std::filesystem::path& path, const std::string& title, const std::string& x_label,
                    const std::string& y_label, const std::vector<Series>& series, bool log_x, bool log_y);

// An 8-bit RGB raster read back (libpng, core/png.h), for tests and tools that check a written PNG.
struct RgbRaster {
  int width = 0, height = 0;
  std::vector<uint8_t> rgb;  // row-major, 3 bytes per pixel, R G B
};
// Throws drrlab::Error naming `path` when it cannot be read.
RgbRaster read_png_rgb(const std::filesystem::path& path);

}  // namespace drrlab
