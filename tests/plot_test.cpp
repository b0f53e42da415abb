// PNG plots (app/bench/plot.h): written whole, readable, not blank, robust to values a log axis
// cannot show, and failing with the path named.
#include "app/bench/plot.h"

#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <limits>
#include <set>
#include <string>
#include <tuple>
#include <vector>

#include "core/error.h"
#include "tests/test_opencv.h"  // without OpenCV, plots are read back through read_png_rgb only
#include "tests/test_util.h"

namespace drrlab {
namespace {

namespace fs = std::filesystem;
using test::scratch_dir;

std::vector<Series> two_series() {
  Series a{
      "ours", {0.01, 0.1, 1.0}, {1e-7, 3e-7, 2e-6}, {"abdomen 256", "abdomen 512", "abdomen 1024"}, false};
  Series b{"peer", {0.05, 0.4, 3.0}, {1e-2, 2e-2, 8e-3}, {}, true};
  return {a, b};
}

using Rgb = std::tuple<int, int, int>;

std::set<Rgb> colours_of(const RgbRaster& r) {
  std::set<Rgb> out;
  for (size_t n = 0; n + 2 < r.rgb.size(); n += 3) out.insert({r.rgb[n], r.rgb[n + 1], r.rgb[n + 2]});
  return out;
}

int64_t non_white_pixels(const RgbRaster& r) {
  int64_t count = 0;
  for (size_t n = 0; n + 2 < r.rgb.size(); n += 3)
    if (r.rgb[n] != 255 || r.rgb[n + 1] != 255 || r.rgb[n + 2] != 255) ++count;
  return count;
}

TEST(Plot, TwoSeriesRoundTrip) {
  const fs::path dir = scratch_dir();
  const fs::path path = dir / "plot.png";
  write_plot_png(path, "max error vs time", "time (s)", "max relative error", two_series(), true, true);
  ASSERT_TRUE(fs::exists(path));
  // Only the final file is left: the temporary was renamed, not copied.
  EXPECT_EQ(test::folder_entries(dir), std::vector<std::string>{"plot.png"});

  const RgbRaster r = read_png_rgb(path);
  EXPECT_EQ(r.width, 1100);
  EXPECT_EQ(r.height, 750);
  // Text, grid, axes and markers: far more than a stray line, far less than a flood.
  const int64_t ink = non_white_pixels(r);
  EXPECT_GT(ink, 5000);
  EXPECT_LT(ink, int64_t{r.width} * r.height / 2);
  // The filled markers carry the first two palette colours exactly (RGB).
  const std::set<Rgb> colours = colours_of(r);
  EXPECT_TRUE(colours.count({31, 119, 180})) << "first series colour missing";
  EXPECT_TRUE(colours.count({255, 127, 14})) << "second series colour missing";
  EXPECT_TRUE(colours.count({0, 0, 0})) << "axes / text missing";

#if DRRLAB_TEST_HAVE_OPENCV
  const cv::Mat mat = cv::imread(path.string(), cv::IMREAD_COLOR);
  EXPECT_EQ(mat.cols, 1100);
  EXPECT_EQ(mat.rows, 750);
#endif
}

TEST(Plot, LinearAxesAndSingletons) {
  const fs::path dir = scratch_dir();
  // One point, and a series whose values are all equal: the ranges must not collapse.
  std::vector<Series> s = {{"one", {3.0}, {3.0}, {"p"}, false}, {"flat", {1, 2, 3}, {5, 5, 5}, {}, true}};
  write_plot_png(dir / "lin.png", "linear", "x", "y", s, false, false);
  EXPECT_GT(non_white_pixels(read_png_rgb(dir / "lin.png")), 3000);
  write_plot_png(dir / "empty.png", "no series", "x", "y", {}, false, true);
  EXPECT_TRUE(fs::exists(dir / "empty.png"));
}

TEST(Plot, LogAxisSkipsNonPositiveAndNonFinite) {
  const fs::path dir = scratch_dir();
  const double nan = std::numeric_limits<double>::quiet_NaN(), inf = std::numeric_limits<double>::infinity();
  std::vector<Series> s = {{"mixed",
                            {0.0, -1.0, 1.0, 10.0, nan, 5.0},
                            {1e-3, 1.0, 0.0, 1e-2, 1.0, inf},
                            {"a", "b", "c", "d", "e", "f"},
                            true},
                           {"none drawable", {0.0, -2.0}, {-1.0, 0.0}, {}, false}};
  ASSERT_NO_THROW(write_plot_png(dir / "log.png", "log", "x", "y", s, true, true));
  const RgbRaster r = read_png_rgb(dir / "log.png");
  EXPECT_EQ(r.width, 1100);
  // Nothing drawable at all still gives axes (one empty decade each).
  std::vector<Series> nothing = {{"zeros", {0.0, 0.0}, {0.0, -1.0}, {}, true}};
  ASSERT_NO_THROW(write_plot_png(dir / "nothing.png", "nothing", "x", "y", nothing, true, true));
  EXPECT_GT(non_white_pixels(read_png_rgb(dir / "nothing.png")), 2000);
}

TEST(Plot, UnwritablePathThrowsNamingIt) {
  const fs::path dir = scratch_dir();
  const fs::path path = dir / "no" / "such" / "folder" / "plot.png";
  test::expect_error([&] { write_plot_png(path, "t", "x", "y", two_series(), true, true); }, {path.string()});
  EXPECT_FALSE(fs::exists(path));
  EXPECT_TRUE(fs::is_empty(dir)) << "no temporary left behind";
}

TEST(Plot, MalformedSeriesThrows) {
  const fs::path dir = scratch_dir();
  std::vector<Series> bad = {{"bad", {1, 2, 3}, {1, 2}, {}, false}};
  EXPECT_THROW(write_plot_png(dir / "bad.png", "t", "x", "y", bad, false, false), Error);
  std::vector<Series> bad_labels = {{"bad", {1, 2}, {1, 2}, {"only one"}, false}};
  EXPECT_THROW(write_plot_png(dir / "bad2.png", "t", "x", "y", bad_labels, false, false), Error);
  EXPECT_TRUE(fs::is_empty(dir));
}

TEST(Plot, ReadingAMissingFileThrows) { EXPECT_THROW(read_png_rgb(scratch_dir() / "missing.png"), Error); }

}  // namespace
}  // namespace drrlab
