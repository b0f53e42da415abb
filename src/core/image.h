// drrlab: multi-channel images, OpenEXR files, PNG previews and comparisons.
//
// Images hold double channels in memory (renderers accumulate in double); EXR
// files store float32 channels, one part per imager, with string attributes
// (drrlab.scene, drrlab.pose, drrlab.version, ...). Row 0 is the first row of the
// image and EXR data window y = 0; x is the column.
#pragma once

#include <filesystem>
#include <map>
#include <optional>
#include <string>
#include <vector>

namespace drrlab {

struct Image {
  int width = 0;   // columns
  int height = 0;  // rows
  std::vector<std::string> names;
  std::vector<std::vector<double>> channels;  // row-major, width*height each

  Image() = default;
  Image(int w, int h) : width(w), height(h) {}
  std::vector<double>& add_channel(const std::string& name, double fill = 0.0);
  // Makes this a w x h image with exactly the channels `channel_names`, in that order. When it
  // already is one, nothing is allocated and the values are left as they are (the caller
  // overwrites every pixel): a loop rendering many poses into one Image reuses its buffers,
  // where fresh ones cost a page fault per 4 KiB (about 10 ms for 4 MiB on the virtual machines
  // this is benchmarked on). Otherwise the channels are (re)made, zero-filled.
  void reset(int w, int h, const std::vector<std::string>& channel_names);
  const std::vector<double>* find(const std::string& name) const;
  std::vector<double>* find(const std::string& name);
  const std::vector<double>& channel(const std::string& name) const;  // throws if absent
};

struct ExrPart {
  std::string name;  // the imager's name
  Image image;
  std::map<std::string, std::string> attributes;  // string attributes
};

// The lossless EXR compressions of OpenEXR 3.1 (output.compression): none, RLE, ZIPS (zlib per
// scanline), ZIP (zlib per 16 scanlines), PIZ (wavelet + Huffman, per 32 scanlines). The lossy ones
// (PXR24 for float, B44, DWAA, DWAB) are not offered: golden images are stored exactly as float32.
enum class ExrCompression { none, rle, zips, zip, piz };
inline constexpr ExrCompression kDefaultExrCompression = ExrCompression::zip;
// "none", "rle", "zips", "zip", "piz"; another name throws naming `what` and the known names.
ExrCompression exr_compression_from_name(const std::string& name, const std::string& what);
const char* exr_compression_name(ExrCompression compression);
// OpenEXR's own thread pool, which compresses the scanline blocks of a part in parallel (the bytes do
// not depend on the thread count): n worker threads (0: compress in the calling thread).
void set_exr_threads(int n);

// Writes all parts to `path` via a temporary file in the same folder and a rename:
// the file is whole or absent. Throws drrlab::Error naming the path.
void write_exr(const std::filesystem::path& path, const std::vector<ExrPart>& parts,
               ExrCompression compression = kDefaultExrCompression);
// Reads every part (float channels as double). Throws naming the path.
std::vector<ExrPart> read_exr(const std::filesystem::path& path);

// 8-bit grey PNG of one channel, linear map of [lo, hi] to [0, 255] (clamped).
// Without a window the channel's min and max are used. Atomic.
void write_png_preview(const std::filesystem::path& path, const std::vector<double>& values, int width,
                       int height, std::optional<std::pair<double, double>> window = std::nullopt);

struct ChannelDifference {
  std::string part, channel;
  double max_abs = 0, rms_abs = 0;
  double max_rel = 0, rms_rel = 0;  // relative to max |reference| of the channel
  double ref_max_abs = 0;
  int64_t nonfinite = 0;  // pixels where either value is NaN/inf
  // Per-pixel relative error |a - b| / |b| (b = reference), over the compared pixels
  // where |b| > 1e-6 * ref_max_abs: near-zero reference pixels would divide by ~0.
  double max_rel_pixel = 0, rms_rel_pixel = 0;
  int64_t pixels_compared = 0;  // pixels where both values are finite
  // Every statistic (ref_max_abs included) is over the pixels_compared pixels; max_rel and
  // rms_rel are +inf when the reference is all zero but the images differ.
};
// Compares channel by channel, part by part (matched by name). Throws when parts,
// channels or sizes do not match.
std::vector<ChannelDifference> compare_images(const std::vector<ExrPart>& a, const std::vector<ExrPart>& b);

}  // namespace drrlab
