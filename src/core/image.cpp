#include "core/image.h"

#include <ImfChannelList.h>
#include <ImfFrameBuffer.h>
#include <ImfHeader.h>
#include <ImfInputPart.h>
#include <ImfMultiPartInputFile.h>
#include <ImfMultiPartOutputFile.h>
#include <ImfOutputPart.h>
#include <ImfPartType.h>
#include <ImfStringAttribute.h>
#include <ImfThreading.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <limits>
#include <memory>
#include <optional>
#include <set>
#include <stdexcept>
#include <string_view>
#include <system_error>
#include <tuple>
#include <type_traits>
#include <utility>

#include "core/atomic_file.h"
#include "core/error.h"
#include "core/png.h"

namespace drrlab {

namespace fs = std::filesystem;

namespace {

std::string quote(const std::string& s) { return "\"" + s + "\""; }

// OpenEXR messages sometimes span lines; drrlab errors are one line.
std::string one_line(std::string s) {
  for (char& c : s)
    if (c == '\n' || c == '\r') c = ' ';
  while (!s.empty() && s.back() == ' ') s.pop_back();
  return s;
}

size_t pixel_count(int width, int height) { return static_cast<size_t>(width) * static_cast<size_t>(height); }

// EXR names (parts, channels, attributes) are NUL-terminated and at most 255 bytes;
// OpenEXR silently truncates longer ones, which would change or merge names on disk.
void check_exr_name(const std::string& context, const char* what, const std::string& name) {
  if (name.empty()) fail(context, std::string(what) + " name is empty");
  if (name.size() > 255)
    fail(context,
         std::string(what) + " name " + quote(name.substr(0, 40) + "...") + " is longer than 255 bytes");
  if (name.find('\0') != std::string::npos)
    fail(context, std::string(what) + " name " + quote(name.c_str()) + "... contains a NUL byte");
}

// Shared by the writers and compare_images: an image whose names and buffers disagree
// would otherwise write garbage or read out of bounds.
void check_image(const std::string& context, const Image& image) {
  if (image.width <= 0 || image.height <= 0)
    fail(context,
         "image size " + std::to_string(image.width) + "x" + std::to_string(image.height) + " is empty");
  if (image.names.size() != image.channels.size())
    fail(context, std::to_string(image.names.size()) + " channel names for " +
                      std::to_string(image.channels.size()) + " channels");
  const size_t expected = pixel_count(image.width, image.height);
  std::set<std::string> seen;
  for (size_t c = 0; c < image.names.size(); ++c) {
    const std::string& name = image.names[c];
    if (name.empty()) fail(context, "channel name is empty");
    if (!seen.insert(name).second) fail(context, "duplicate channel " + quote(name));
    if (image.channels[c].size() != expected)
      fail(context, "channel " + quote(name) + " has " + std::to_string(image.channels[c].size()) +
                        " values, expected " + std::to_string(image.width) + "x" +
                        std::to_string(image.height) + " = " + std::to_string(expected));
  }
}

// An EXR encoded in memory, so that its bytes go through the checked writer (AtomicFile) in one
// write. OpenEXR seeks back to fill in the offset tables, hence seekp within the buffer. The buffer
// grows without zero-filling (the bytes are overwritten anyway), can be sized up front, and is the
// calling thread's, kept from file to file (up to kKeepBytes): fresh memory costs a page fault per 4 KiB.
class MemoryOStream : public Imf::OStream {
 public:
  MemoryOStream(const std::string& name, size_t reserve) : Imf::OStream(name.c_str()) {
    std::swap(bytes_, kept().bytes);
    std::swap(capacity_, kept().capacity);
    grow(reserve);
  }
  ~MemoryOStream() override {
    if (capacity_ <= kKeepBytes && capacity_ > kept().capacity) {
      std::swap(bytes_, kept().bytes);
      std::swap(capacity_, kept().capacity);
    }
  }
  MemoryOStream(const MemoryOStream&) = delete;
  MemoryOStream& operator=(const MemoryOStream&) = delete;
  void write(const char c[], int n) override {
    const size_t end = pos_ + static_cast<size_t>(n);
    if (end > capacity_) grow(std::max(end, 2 * capacity_));
    std::memcpy(bytes_.get() + pos_, c, static_cast<size_t>(n));
    pos_ = end;
    size_ = std::max(size_, end);
  }
  uint64_t tellp() override { return pos_; }
  void seekp(uint64_t pos) override { pos_ = static_cast<size_t>(pos); }
  std::string_view bytes() const { return {bytes_.get(), size_}; }

 private:
  static constexpr size_t kKeepBytes = size_t{64} << 20;
  struct Kept {
    std::unique_ptr<char[]> bytes;
    size_t capacity = 0;
  };
  static Kept& kept() {
    thread_local Kept k;
    return k;
  }
  void grow(size_t capacity) {
    if (capacity <= capacity_) return;
    std::unique_ptr<char[]> more(new char[capacity]);
    if (size_ > 0) std::memcpy(more.get(), bytes_.get(), size_);
    bytes_ = std::move(more);
    capacity_ = capacity;
  }
  std::unique_ptr<char[]> bytes_;
  size_t capacity_ = 0, size_ = 0, pos_ = 0;
};

// A string attribute (type "string", the same bytes on disk as Imf::StringAttribute) that refers to
// the caller's string and writes it in one piece. OpenEXR 3.1's StringAttribute writes its value one
// byte at a time through a std::ostringstream (ImfStringAttribute.cpp, Header::writeTo), about 20 ns
// a byte: for drrlab.scene, which holds every pose of the scene, that was most of the time of a
// 256x256 image of a 1000-pose scene. Only for writing: `value` must outlive every copy (the
// headers of one write_exr call).
class StringRefAttribute : public Imf::Attribute {
 public:
  explicit StringRefAttribute(const std::string& value) : value_(&value) {}
  const char* typeName() const override { return Imf::StringAttribute::staticTypeName(); }
  Imf::Attribute* copy() const override { return new StringRefAttribute(*value_); }
  void writeValueTo(Imf::OStream& os, int) const override {
    os.write(value_->data(), static_cast<int>(value_->size()));
  }
  void readValueFrom(Imf::IStream&, int, int) override {
    throw std::logic_error("StringRefAttribute is only written");
  }
  void copyValueFrom(const Imf::Attribute& other) override {
    const auto* o = dynamic_cast<const StringRefAttribute*>(&other);
    if (!o) throw std::logic_error("StringRefAttribute: copy from another type");
    value_ = o->value_;
  }

 private:
  const std::string* value_;
};

// Encodes with `encode()` (which returns the bytes: a std::string, or a std::string_view of storage that
// outlives the call), then writes them atomically: the destination is either the complete new file or
// untouched. Foreign exceptions (Iex, cv, std) become a drrlab::Error naming `path`.
template <class Encode>
void write_encoded(const fs::path& path, const char* what, Encode&& encode) {
  check_output_folder(path);
  std::decay_t<decltype(encode())> bytes{};
  try {
    bytes = encode();
  } catch (const Error&) {
    throw;
  } catch (const std::exception& e) {  // Iex::BaseExc derives from it
    fail(path.string(), std::string("cannot write ") + what + ": " + one_line(e.what()));
  }
  write_file_atomically(path, bytes, what);
}

// Attributes the EXR format or the multi-part writer owns; a string attribute under one of
// these names would clash with (or silently replace) the real one.
bool reserved_attribute(const Imf::Header& header, const std::string& name) {
  static const char* const kReserved[] = {"name",       "type",  "version",
                                          "chunkCount", "tiles", "maxSamplesPerPixel"};
  for (const char* r : kReserved)
    if (name == r) return true;
  return header.find(name) != header.end();
}

}  // namespace

// ---------------------------------------------------------------------------------------
// Image

void Image::reset(int w, int h, const std::vector<std::string>& channel_names) {
  if (w == width && h == height && names == channel_names) return;
  *this = Image(w, h);
  for (const std::string& n : channel_names) add_channel(n);
}

std::vector<double>& Image::add_channel(const std::string& name, double fill) {
  if (name.empty()) fail("", "channel name is empty");
  if (width < 0 || height < 0)
    fail("", "image size " + std::to_string(width) + "x" + std::to_string(height) + " is negative");
  if (find(name)) fail("", "duplicate channel " + name);
  names.push_back(name);
  channels.emplace_back(pixel_count(width, height), fill);
  return channels.back();
}

const std::vector<double>* Image::find(const std::string& name) const {
  for (size_t c = 0; c < names.size() && c < channels.size(); ++c)
    if (names[c] == name) return &channels[c];
  return nullptr;
}

std::vector<double>* Image::find(const std::string& name) {
  return const_cast<std::vector<double>*>(std::as_const(*this).find(name));
}

const std::vector<double>& Image::channel(const std::string& name) const {
  const std::vector<double>* values = find(name);
  if (!values) fail("", "no channel " + name);
  return *values;
}

// ---------------------------------------------------------------------------------------
// EXR

namespace {
struct CompressionEntry {
  ExrCompression ours;
  const char* name;
  Imf::Compression imf;
};
constexpr CompressionEntry kCompressions[] = {
    {ExrCompression::none, "none", Imf::NO_COMPRESSION},   {ExrCompression::rle, "rle", Imf::RLE_COMPRESSION},
    {ExrCompression::zips, "zips", Imf::ZIPS_COMPRESSION}, {ExrCompression::zip, "zip", Imf::ZIP_COMPRESSION},
    {ExrCompression::piz, "piz", Imf::PIZ_COMPRESSION},
};
const CompressionEntry& compression_entry(ExrCompression c) {
  for (const CompressionEntry& e : kCompressions)
    if (e.ours == c) return e;
  return kCompressions[3];
}
}  // namespace

ExrCompression exr_compression_from_name(const std::string& name, const std::string& what) {
  for (const CompressionEntry& e : kCompressions)
    if (name == e.name) return e.ours;
  fail(what, "unknown EXR compression \"" + name + "\" (lossless ones: none, rle, zips, zip, piz)");
}

const char* exr_compression_name(ExrCompression c) { return compression_entry(c).name; }

void set_exr_threads(int n) { Imf::setGlobalThreadCount(std::max(0, n)); }

void write_exr(const fs::path& path, const std::vector<ExrPart>& parts, ExrCompression compression) {
  const std::string context = path.string();
  if (parts.empty()) fail(context, "no parts to write");

  // Everything is validated before a temporary exists, so bad input never touches disk.
  std::set<std::string> part_names;
  int max_width = 0, max_height = 0;
  for (const ExrPart& part : parts) {
    check_exr_name(context, "part", part.name);
    if (!part_names.insert(part.name).second) fail(context, "duplicate part name " + quote(part.name));
    const std::string where = context + ": part " + quote(part.name);
    check_image(where, part.image);
    for (const std::string& name : part.image.names) check_exr_name(where, "channel", name);
    max_width = std::max(max_width, part.image.width);
    max_height = std::max(max_height, part.image.height);
  }

  std::vector<Imf::Header> headers;
  headers.reserve(parts.size());
  size_t header_bytes = 0, pixel_bytes = 0;
  // The display window is an attribute every part of a multi-part file must share, so it
  // covers the largest part; each part's own size is its data window.
  const Imath::Box2i display(Imath::V2i(0, 0), Imath::V2i(max_width - 1, max_height - 1));
  for (const ExrPart& part : parts) {
    const std::string where = context + ": part " + quote(part.name);
    const Imath::Box2i data(Imath::V2i(0, 0), Imath::V2i(part.image.width - 1, part.image.height - 1));
    Imf::Header header(display, data);
    header.setName(part.name);
    header.setType(Imf::SCANLINEIMAGE);
    header.compression() = compression_entry(compression).imf;
    header.lineOrder() = Imf::INCREASING_Y;
    for (const std::string& name : part.image.names) header.channels().insert(name, Imf::Channel(Imf::FLOAT));
    for (const auto& [key, value] : part.attributes) {
      check_exr_name(where, "attribute", key);
      if (reserved_attribute(header, key))
        fail(where, "attribute name " + quote(key) + " is reserved by EXR");
      // An attribute's size is an int in the file.
      if (value.size() > static_cast<size_t>(std::numeric_limits<int>::max()))
        fail(where, "attribute " + quote(key) + " is longer than 2 GiB");
      header.insert(key, StringRefAttribute(value));
      header_bytes += key.size() + value.size() + 16;
    }
    headers.push_back(std::move(header));
    // Uncompressed: per scanline its y and size (8 bytes), 4 bytes a float, and an 8-byte offset.
    for (size_t c = 0; c < part.image.channels.size(); ++c) header_bytes += 64 + part.image.names[c].size();
    pixel_bytes += static_cast<size_t>(part.image.height) *
                   (16 + 4 * static_cast<size_t>(part.image.width) * part.image.channels.size());
  }

  std::optional<MemoryOStream> stream;  // the bytes, alive until they are written
  write_encoded(path, "EXR", [&]() -> std::string_view {
    // Sized for the uncompressed file, so that the buffer is not regrown (a compressed file is smaller).
    stream.emplace(context, header_bytes + pixel_bytes + 4096);
    {
      Imf::MultiPartOutputFile file(*stream, headers.data(), static_cast<int>(headers.size()));
      for (size_t p = 0; p < parts.size(); ++p) {
        const Image& image = parts[p].image;
        // Converted one part at a time so peak memory stays near one part's float copy; the buffer is the
        // calling thread's, reused from file to file (a fresh one costs a page fault per 4 KiB).
        thread_local std::vector<float> data;
        const size_t n = pixel_count(image.width, image.height);
        data.resize(n * image.channels.size());
        Imf::FrameBuffer frame;
        for (size_t c = 0; c < image.channels.size(); ++c) {
          float* dst = data.data() + c * n;
          const double* src = image.channels[c].data();
          for (size_t i = 0; i < n; ++i) dst[i] = static_cast<float>(src[i]);
          frame.insert(image.names[c], Imf::Slice(Imf::FLOAT, reinterpret_cast<char*>(dst), sizeof(float),
                                                  sizeof(float) * image.width));
        }
        Imf::OutputPart out(file, static_cast<int>(p));
        out.setFrameBuffer(frame);
        out.writePixels(image.height);
        if (data.size() > (size_t{16} << 20)) std::vector<float>().swap(data);  // keep no more than 64 MiB
      }
    }  // the file object writes its offset tables when it goes
    return stream->bytes();
  });
}

std::vector<ExrPart> read_exr(const fs::path& path) {
  const std::string context = path.string();
  std::error_code ec;
  const fs::file_status st = fs::status(path, ec);
  if (!fs::exists(st)) fail(context, "cannot read EXR: no such file");
  if (fs::is_directory(st)) fail(context, "cannot read EXR: is a folder");

  try {
    Imf::MultiPartInputFile file(path.c_str());
    std::vector<ExrPart> parts;
    parts.reserve(static_cast<size_t>(file.parts()));
    for (int p = 0; p < file.parts(); ++p) {
      const Imf::Header& header = file.header(p);
      ExrPart part;
      part.name = header.hasName() ? header.name() : "";
      const std::string where =
          "part " + std::to_string(p) + (part.name.empty() ? "" : " " + quote(part.name));
      if (header.hasType() && Imf::isDeepData(header.type()))
        fail(context, where + " holds deep data, which drrlab does not read");
      if (!file.partComplete(p)) fail(context, where + " is incomplete (truncated file?)");

      const Imath::Box2i window = header.dataWindow();
      const int64_t w = int64_t{window.max.x} - window.min.x + 1;
      const int64_t h = int64_t{window.max.y} - window.min.y + 1;
      // A corrupt header can claim any size; refuse before allocating.
      constexpr int64_t kMaxPixels = int64_t{1} << 32;
      if (w <= 0 || h <= 0 || w > std::numeric_limits<int>::max() || h > std::numeric_limits<int>::max() ||
          w * h > kMaxPixels)
        fail(context, where + " has an unusable data window " + std::to_string(w) + "x" + std::to_string(h));
      part.image = Image(static_cast<int>(w), static_cast<int>(h));

      struct Buffer {
        std::string name;
        bool is_uint = false;
        std::vector<float> f;
        std::vector<uint32_t> u;
      };
      std::vector<Buffer> buffers;  // sized before slices point into it, never reallocated after
      for (auto it = header.channels().begin(); it != header.channels().end(); ++it) {
        const Imf::Channel& ch = it.channel();
        if (ch.xSampling != 1 || ch.ySampling != 1)
          fail(context,
               where + " channel " + quote(it.name()) + " is subsampled, which drrlab does not read");
        if (ch.type != Imf::HALF && ch.type != Imf::FLOAT && ch.type != Imf::UINT)
          fail(context, where + " channel " + quote(it.name()) + " has an unknown pixel type");
        buffers.push_back({it.name(), ch.type == Imf::UINT, {}, {}});
      }
      Imf::FrameBuffer frame;
      const size_t count = pixel_count(part.image.width, part.image.height);
      for (Buffer& b : buffers) {
        // UINT read as UINT: through float it would lose integers above 2^24. HALF is
        // widened to float by the library.
        if (b.is_uint) {
          b.u.resize(count);
          frame.insert(b.name, Imf::Slice::Make(Imf::UINT, b.u.data(), window));
        } else {
          b.f.resize(count);
          frame.insert(b.name, Imf::Slice::Make(Imf::FLOAT, b.f.data(), window));
        }
      }
      if (!buffers.empty()) {
        Imf::InputPart in(file, p);
        in.setFrameBuffer(frame);
        in.readPixels(window.min.y, window.max.y);
      }
      // ChannelList is sorted by name, so channels come back in alphabetical order.
      for (Buffer& b : buffers) {
        std::vector<double>& values = part.image.add_channel(b.name);
        if (b.is_uint)
          std::copy(b.u.begin(), b.u.end(), values.begin());
        else
          std::copy(b.f.begin(), b.f.end(), values.begin());
      }

      for (auto it = header.begin(); it != header.end(); ++it) {
        const std::string key = it.name();
        if (key == "name" || key == "type") continue;  // the part's identity, not user data
        if (std::strcmp(it.attribute().typeName(), Imf::StringAttribute::staticTypeName()) != 0) continue;
        if (const auto* s = dynamic_cast<const Imf::StringAttribute*>(&it.attribute()))
          part.attributes[key] = s->value();
      }
      parts.push_back(std::move(part));
    }
    return parts;
  } catch (const Error&) {
    throw;
  } catch (const std::exception& e) {  // Iex::BaseExc, std::bad_alloc, ...
    fail(context, "cannot read EXR: " + one_line(e.what()));
  }
}

// ---------------------------------------------------------------------------------------
// PNG preview

void write_png_preview(const fs::path& path, const std::vector<double>& values, int width, int height,
                       std::optional<std::pair<double, double>> window) {
  const std::string context = path.string();
  if (width <= 0 || height <= 0)
    fail(context, "preview size " + std::to_string(width) + "x" + std::to_string(height) + " is empty");
  const size_t count = pixel_count(width, height);
  if (values.size() != count)
    fail(context, "preview has " + std::to_string(values.size()) + " values, expected " +
                      std::to_string(width) + "x" + std::to_string(height) + " = " + std::to_string(count));

  double lo = 0, hi = 0;
  if (window) {
    std::tie(lo, hi) = *window;
    if (!std::isfinite(lo) || !std::isfinite(hi))
      fail(context, "preview window [" + std::to_string(lo) + ", " + std::to_string(hi) + "] is not finite");
    if (lo > hi)
      fail(context, "preview window [" + std::to_string(lo) + ", " + std::to_string(hi) + "] has lo > hi");
  } else {
    bool any = false;
    for (double v : values) {
      if (!std::isfinite(v)) continue;
      lo = any ? std::min(lo, v) : v;
      hi = any ? std::max(hi, v) : v;
      any = true;
    }
  }

  Png8 image;
  image.width = width;
  image.height = height;
  image.channels = 1;
  image.pixels.resize(count);
  // Halves keep (v - lo) and (hi - lo) finite for any finite inputs, so no inf/inf NaN
  // (and no FE_INVALID under the tests' floating-point traps).
  const double half_lo = 0.5 * lo, half_range = 0.5 * hi - 0.5 * lo;
  for (int y = 0; y < height; ++y) {
    uint8_t* row = image.pixels.data() + static_cast<size_t>(y) * width;
    for (int x = 0; x < width; ++x) {
      const double v = values[static_cast<size_t>(y) * width + x];
      uint8_t g = 0;  // NaN and a degenerate window map to black
      if (!std::isnan(v) && half_range > 0) {
        double t;
        if (std::isinf(v))
          t = v > 0 ? 255.0 : 0.0;
        else
          t = std::clamp((0.5 * v - half_lo) / half_range * 255.0, 0.0, 255.0);
        g = static_cast<uint8_t>(std::lround(t));
      }
      row[x] = g;
    }
  }

  write_encoded(path, "PNG", [&] { return encode_png(image, context); });
}

// ---------------------------------------------------------------------------------------
// Comparison

std::vector<ChannelDifference> compare_images(const std::vector<ExrPart>& a, const std::vector<ExrPart>& b) {
  // Matching by name needs names that identify one part each.
  auto index = [](const std::vector<ExrPart>& parts, const char* which) {
    std::map<std::string, const ExrPart*> by_name;
    for (const ExrPart& part : parts)
      if (!by_name.emplace(part.name, &part).second)
        fail("compare", std::string("duplicate part name ") + quote(part.name) + " in the " + which);
    return by_name;
  };
  const auto a_parts = index(a, "image");
  const auto b_parts = index(b, "reference");
  for (const auto& [name, part] : b_parts)
    if (!a_parts.count(name))
      fail("compare", "part " + quote(name) + " of the reference is missing from the image");

  std::vector<ChannelDifference> result;
  for (const ExrPart& pa : a) {
    const auto found = b_parts.find(pa.name);
    if (found == b_parts.end())
      fail("compare", "part " + quote(pa.name) + " of the image is missing from the reference");
    const ExrPart& pb = *found->second;
    const std::string where = "compare: part " + quote(pa.name);
    check_image(where + " (image)", pa.image);
    check_image(where + " (reference)", pb.image);
    if (pa.image.width != pb.image.width || pa.image.height != pb.image.height)
      fail(where, "size " + std::to_string(pa.image.width) + "x" + std::to_string(pa.image.height) +
                      " differs from the reference's " + std::to_string(pb.image.width) + "x" +
                      std::to_string(pb.image.height));
    for (const std::string& name : pb.image.names)
      if (!pa.image.find(name))
        fail(where, "channel " + quote(name) + " of the reference is missing from the image");

    for (size_t c = 0; c < pa.image.names.size(); ++c) {
      const std::string& name = pa.image.names[c];
      const std::vector<double>* ref = pb.image.find(name);
      if (!ref) fail(where, "channel " + quote(name) + " of the image is missing from the reference");
      const std::vector<double>& img = pa.image.channels[c];

      ChannelDifference d;
      d.part = pa.name;
      d.channel = name;
      // Pass 1: absolute statistics and the reference's scale over the finite pairs.
      double sum_sq = 0;
      for (size_t i = 0; i < img.size(); ++i) {
        const double x = img[i], r = (*ref)[i];
        if (!std::isfinite(x) || !std::isfinite(r)) {
          ++d.nonfinite;
          continue;
        }
        const double diff = std::abs(x - r);
        d.max_abs = std::max(d.max_abs, diff);
        sum_sq += diff * diff;
        d.ref_max_abs = std::max(d.ref_max_abs, std::abs(r));
        ++d.pixels_compared;
      }
      if (d.pixels_compared > 0) d.rms_abs = std::sqrt(sum_sq / static_cast<double>(d.pixels_compared));
      if (d.ref_max_abs > 0) {
        d.max_rel = d.max_abs / d.ref_max_abs;
        d.rms_rel = d.rms_abs / d.ref_max_abs;
      } else if (d.max_abs > 0) {
        // An all-zero reference gives no scale; any difference is infinitely large.
        d.max_rel = d.rms_rel = std::numeric_limits<double>::infinity();
      }
      // Pass 2: per-pixel relative error, skipping reference values too small to divide by.
      const double floor = 1e-6 * d.ref_max_abs;
      double rel_sum_sq = 0;
      int64_t rel_count = 0;
      for (size_t i = 0; i < img.size(); ++i) {
        const double x = img[i], r = (*ref)[i];
        if (!std::isfinite(x) || !std::isfinite(r) || !(std::abs(r) > floor)) continue;
        const double rel = std::abs(x - r) / std::abs(r);
        d.max_rel_pixel = std::max(d.max_rel_pixel, rel);
        rel_sum_sq += rel * rel;
        ++rel_count;
      }
      if (rel_count > 0) d.rms_rel_pixel = std::sqrt(rel_sum_sq / static_cast<double>(rel_count));
      result.push_back(std::move(d));
    }
  }
  return result;
}

}  // namespace drrlab
