// drrlab: PNG encoding and decoding by libpng's simplified API (png_image).
//
// Why not OpenCV's imgcodecs: Debian's build links it to GDAL, GDCM, Poppler and ~130 other
// libraries, whose loading costs ~0.18 s at every process start (measured: `drrlab --version`
// 0.19 s with it, `drrlab drr` of the main job 0.25 s, of which the render is 0.07 s). The CLI and
// every test process paid it for one PNG call. libpng is the reference PNG library and costs
// nothing at start.
#pragma once

#include <cstdint>
#include <filesystem>
#include <string>
#include <vector>

namespace drrlab {

// 8-bit pixels, row-major, `channels` 1 (grey) or 3 (RGB) per pixel, no row padding.
struct Png8 {
  int width = 0, height = 0, channels = 0;
  std::vector<uint8_t> pixels;
};

// The PNG file's bytes. Throws drrlab::Error naming `context` when libpng refuses.
std::string encode_png(const Png8& image, const std::string& context);

// Reads any PNG as 8-bit RGB (channels = 3). Throws naming the file when it cannot.
Png8 read_png_rgb8(const std::filesystem::path& path);

}  // namespace drrlab
