#include "app/bench/plot.h"

#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdio>
#include <limits>
#include <system_error>

#include "core/atomic_file.h"
#include "core/error.h"
#include "core/opencv.h"
#include "core/png.h"

namespace drrlab {

namespace fs = std::filesystem;

namespace {

constexpr int kWidth = 1100, kHeight = 750;
// Plot area; the right margin holds the legend so that it never hides points.
constexpr int kLeft = 95, kRight = kWidth - 240, kTop = 60, kBottom = kHeight - 85;
constexpr int kFont = cv::FONT_HERSHEY_SIMPLEX;

const cv::Scalar kBlack(0, 0, 0), kMajorGrid(205, 205, 205), kMinorGrid(236, 236, 236);

// Colour-blind-friendly-ish palette (BGR), distinct neighbours first.
const cv::Scalar kPalette[] = {
    {180, 119, 31}, {14, 127, 255},  {44, 160, 44},   {40, 39, 214},  {189, 103, 148},
    {75, 86, 140},  {194, 119, 227}, {127, 127, 127}, {34, 189, 188}, {207, 190, 23},
};
constexpr int kPaletteSize = sizeof(kPalette) / sizeof(kPalette[0]);
constexpr int kMarkerShapes = 8;

// One axis in its drawing space: log10 of the value for log axes, the value otherwise.
struct Axis {
  bool log = false;
  double lo = 0, hi = 1;
  std::vector<double> major, minor;
  std::vector<std::string> labels;  // one per major tick
};

bool drawable(double v, bool log) { return std::isfinite(v) && (!log || v > 0); }
double to_axis(double v, bool log) { return log ? std::log10(v) : v; }

// 1, 2 or 5 times a power of ten, close to x (> 0): tick spacings people read at a glance.
double nice_step(double x) {
  const double e = std::floor(std::log10(x));
  const double f = x / std::pow(10.0, e);
  const double n = f < 1.5 ? 1 : f < 3 ? 2 : f < 7 ? 5 : 10;
  return n * std::pow(10.0, e);
}

std::string format_tick(double v) {
  char buf[32];
  std::snprintf(buf, sizeof buf, "%g", v);
  return buf;
}

Axis make_axis(const std::vector<double>& values, bool log) {
  Axis a;
  a.log = log;
  double mn = std::numeric_limits<double>::infinity(), mx = -mn;
  for (double v : values) {
    if (!drawable(v, log)) continue;
    mn = std::min(mn, to_axis(v, log));
    mx = std::max(mx, to_axis(v, log));
  }
  if (log) {
    if (!(mn <= mx)) {  // nothing drawable: one empty decade
      mn = 0;
      mx = 1;
    }
    // Whole decades first so that at least two decade ticks are always visible, then a
    // small pad so that points on a decade do not sit on the frame.
    double lo = std::floor(mn), hi = std::ceil(mx);
    if (hi - lo < 1) hi = lo + 1;
    const double pad = 0.03 * (hi - lo);
    a.lo = lo - pad;
    a.hi = hi + pad;
    const int step = std::max(1, static_cast<int>(std::ceil((hi - lo) / 10.0)));
    for (int d = static_cast<int>(lo); d <= static_cast<int>(hi); ++d) {
      if (d % step == 0) {
        a.major.push_back(d);
        char buf[16];
        std::snprintf(buf, sizeof buf, "1e%d", d);
        a.labels.push_back(buf);
      }
      if (step == 1 && d < static_cast<int>(hi))
        for (int m = 2; m <= 9; ++m) a.minor.push_back(d + std::log10(static_cast<double>(m)));
    }
    return a;
  }
  if (!(mn <= mx)) {
    mn = 0;
    mx = 1;
  }
  if (mn == mx) {
    const double d = mn == 0 ? 1.0 : 0.5 * std::abs(mn);
    mn -= d;
    mx += d;
  }
  const double step = nice_step((mx - mn) / 6.0);
  a.lo = std::floor(mn / step) * step;
  a.hi = std::ceil(mx / step) * step;
  const int n = static_cast<int>(std::llround((a.hi - a.lo) / step));
  for (int k = 0; k <= n; ++k) {
    double v = a.lo + k * step;
    if (std::abs(v) < 1e-9 * step) v = 0;  // "0", not "-1.4e-17"
    a.major.push_back(v);
    a.labels.push_back(format_tick(v));
  }
  return a;
}

int px_x(const Axis& a, double t) {
  return static_cast<int>(std::lround(kLeft + (t - a.lo) / (a.hi - a.lo) * (kRight - kLeft)));
}
int px_y(const Axis& a, double t) {
  return static_cast<int>(std::lround(kBottom - (t - a.lo) / (a.hi - a.lo) * (kBottom - kTop)));
}

void put_text(cv::Mat& img, const std::string& s, cv::Point at, double scale, const cv::Scalar& colour,
              int thickness = 1) {
  cv::putText(img, s, at, kFont, scale, colour, thickness, cv::LINE_AA);
}
cv::Size text_size(const std::string& s, double scale, int thickness = 1) {
  int baseline = 0;
  return cv::getTextSize(s, kFont, scale, thickness, &baseline);
}

void draw_marker(cv::Mat& img, cv::Point p, int shape, const cv::Scalar& c) {
  constexpr int r = 6;
  auto poly = [&](std::vector<cv::Point> pts) { cv::fillConvexPoly(img, pts, c, cv::LINE_AA); };
  using P = cv::Point;
  switch (shape % kMarkerShapes) {
    case 0:
      cv::circle(img, p, r, c, cv::FILLED, cv::LINE_AA);
      break;
    case 1:
      cv::rectangle(img, p - P(r - 1, r - 1), p + P(r - 1, r - 1), c, cv::FILLED);
      break;
    case 2:
      poly({p + P(0, -r), p + P(r, r - 1), p + P(-r, r - 1)});
      break;
    case 3:
      poly({p + P(0, -r), p + P(r, 0), p + P(0, r), p + P(-r, 0)});
      break;
    case 4:
      poly({p + P(0, r), p + P(r, -r + 1), p + P(-r, -r + 1)});
      break;
    case 5:
      cv::line(img, p + cv::Point(-r, -r), p + cv::Point(r, r), c, 2, cv::LINE_AA);
      cv::line(img, p + cv::Point(-r, r), p + cv::Point(r, -r), c, 2, cv::LINE_AA);
      break;
    case 6:
      cv::line(img, p + cv::Point(-r, 0), p + cv::Point(r, 0), c, 2, cv::LINE_AA);
      cv::line(img, p + cv::Point(0, -r), p + cv::Point(0, r), c, 2, cv::LINE_AA);
      break;
    default:
      cv::circle(img, p, r, c, 2, cv::LINE_AA);
      break;
  }
}

// Vertical text reading bottom to top (the y-axis label): drawn level, then rotated.
void put_vertical_text(cv::Mat& img, const std::string& s, int center_x, int center_y, double scale) {
  const cv::Size sz = text_size(s, scale);
  cv::Mat strip(sz.height + 10, sz.width + 4, CV_8UC3, cv::Scalar(255, 255, 255));
  put_text(strip, s, cv::Point(2, sz.height + 3), scale, kBlack);
  cv::Mat rotated;
  cv::rotate(strip, rotated, cv::ROTATE_90_COUNTERCLOCKWISE);
  cv::Rect dst(center_x - rotated.cols / 2, center_y - rotated.rows / 2, rotated.cols, rotated.rows);
  const cv::Rect clipped = dst & cv::Rect(0, 0, img.cols, img.rows);
  if (clipped.area() == 0) return;
  rotated(cv::Rect(clipped.x - dst.x, clipped.y - dst.y, clipped.width, clipped.height)).copyTo(img(clipped));
}

void draw_axes(cv::Mat& img, const Axis& ax, const Axis& ay) {
  for (double t : ax.minor)
    if (t > ax.lo && t < ax.hi) cv::line(img, {px_x(ax, t), kTop}, {px_x(ax, t), kBottom}, kMinorGrid, 1);
  for (double t : ay.minor)
    if (t > ay.lo && t < ay.hi) cv::line(img, {kLeft, px_y(ay, t)}, {kRight, px_y(ay, t)}, kMinorGrid, 1);
  for (size_t n = 0; n < ax.major.size(); ++n) {
    const int x = px_x(ax, ax.major[n]);
    cv::line(img, {x, kTop}, {x, kBottom}, kMajorGrid, 1);
    cv::line(img, {x, kBottom}, {x, kBottom + 6}, kBlack, 1);
    const cv::Size sz = text_size(ax.labels[n], 0.5);
    put_text(img, ax.labels[n], {x - sz.width / 2, kBottom + 12 + sz.height}, 0.5, kBlack);
  }
  for (size_t n = 0; n < ay.major.size(); ++n) {
    const int y = px_y(ay, ay.major[n]);
    cv::line(img, {kLeft, y}, {kRight, y}, kMajorGrid, 1);
    cv::line(img, {kLeft - 6, y}, {kLeft, y}, kBlack, 1);
    const cv::Size sz = text_size(ay.labels[n], 0.5);
    put_text(img, ay.labels[n], {kLeft - 10 - sz.width, y + sz.height / 2}, 0.5, kBlack);
  }
  cv::rectangle(img, {kLeft, kTop}, {kRight, kBottom}, kBlack, 1);
}

}  // namespace

void write_plot_png(const fs::path& path, const std::string& title, const std::string& x_label,
                    const std::string& y_label, const std::vector<Series>& series, bool log_x, bool log_y) {
  const std::string ctx = path.string();
  std::vector<double> xs, ys;
  for (const Series& s : series) {
    if (s.x.size() != s.y.size())
      fail(ctx, "plot series \"" + s.label + "\" has " + std::to_string(s.x.size()) + " x values but " +
                    std::to_string(s.y.size()) + " y values");
    if (!s.point_labels.empty() && s.point_labels.size() != s.x.size())
      fail(ctx, "plot series \"" + s.label + "\" has " + std::to_string(s.point_labels.size()) +
                    " point labels for " + std::to_string(s.x.size()) + " points");
    // Only points drawable on both axes set the ranges: a point with y <= 0 on a log
    // axis would otherwise stretch the x axis to a place where nothing is drawn.
    for (size_t n = 0; n < s.x.size(); ++n)
      if (drawable(s.x[n], log_x) && drawable(s.y[n], log_y)) {
        xs.push_back(s.x[n]);
        ys.push_back(s.y[n]);
      }
  }
  const Axis ax = make_axis(xs, log_x), ay = make_axis(ys, log_y);

  cv::Mat img(kHeight, kWidth, CV_8UC3, cv::Scalar(255, 255, 255));
  draw_axes(img, ax, ay);
  const cv::Size title_size = text_size(title, 0.7, 2);
  put_text(img, title, {(kWidth - title_size.width) / 2, 38}, 0.7, kBlack, 2);
  const cv::Size xl_size = text_size(x_label, 0.6);
  put_text(img, x_label, {(kLeft + kRight - xl_size.width) / 2, kHeight - 25}, 0.6, kBlack);
  put_vertical_text(img, y_label, 28, (kTop + kBottom) / 2, 0.6);

  // Markers first, labels after, so that a label can be placed clear of every marker and
  // of the labels placed before it.
  const cv::Rect area(kLeft, kTop, kRight - kLeft + 1, kBottom - kTop + 1);
  struct LabelJob {
    std::string text;
    cv::Point at;
    cv::Scalar colour;
  };
  std::vector<LabelJob> labels;
  std::vector<cv::Rect> occupied;
  for (size_t si = 0; si < series.size(); ++si) {
    const Series& s = series[si];
    const cv::Scalar colour = kPalette[si % kPaletteSize];
    std::vector<cv::Point> pts;
    std::vector<size_t> idx;
    for (size_t n = 0; n < s.x.size(); ++n) {
      if (!drawable(s.x[n], log_x) || !drawable(s.y[n], log_y)) continue;
      pts.emplace_back(px_x(ax, to_axis(s.x[n], log_x)), px_y(ay, to_axis(s.y[n], log_y)));
      idx.push_back(n);
    }
    if (s.lines)
      for (size_t n = 1; n < pts.size(); ++n) cv::line(img, pts[n - 1], pts[n], colour, 2, cv::LINE_AA);
    for (size_t n = 0; n < pts.size(); ++n) {
      if (!area.contains(pts[n])) continue;
      draw_marker(img, pts[n], static_cast<int>(si), colour);
      occupied.emplace_back(pts[n].x - 7, pts[n].y - 7, 15, 15);
      if (!s.point_labels.empty() && !s.point_labels[idx[n]].empty())
        labels.push_back({s.point_labels[idx[n]], pts[n], colour});
    }
  }
  for (const LabelJob& job : labels) {
    const cv::Size sz = text_size(job.text, 0.4);
    const int w = sz.width, h = sz.height;
    // Baseline-left corners to try, nearest first: right, left, above, below, further out.
    const cv::Point offsets[] = {{8, -6},           {8, 6 + h},          {-8 - w, -6}, {-8 - w, 6 + h},
                                 {-w / 2, -10},     {-w / 2, 12 + h},    {8, -10 - h}, {8, 10 + 2 * h},
                                 {-8 - w, -10 - h}, {-8 - w, 10 + 2 * h}};
    cv::Rect best;
    int best_overlap = -1;
    for (const cv::Point& o : offsets) {
      const cv::Point at = job.at + o;
      const cv::Rect box(at.x, at.y - h - 1, w, h + 4);
      if ((box & area) != box) continue;  // keep labels inside the frame
      int overlap = 0;
      for (const cv::Rect& r : occupied) overlap += (box & r).area();
      if (best_overlap < 0 || overlap < best_overlap) {
        best = box;
        best_overlap = overlap;
      }
      if (overlap == 0) break;
    }
    if (best_overlap < 0) best = cv::Rect(job.at.x + 8, job.at.y - 6 - h - 1, w, h + 4);  // no room anywhere
    occupied.push_back(best);
    put_text(img, job.text, {best.x, best.y + h + 1}, 0.4, job.colour);
  }

  // Legend in the right margin.
  const int lx = kRight + 20;
  int ly = kTop + 14;
  for (size_t si = 0; si < series.size(); ++si) {
    const cv::Scalar colour = kPalette[si % kPaletteSize];
    if (series[si].lines) cv::line(img, {lx, ly}, {lx + 24, ly}, colour, 2, cv::LINE_AA);
    draw_marker(img, {lx + 12, ly}, static_cast<int>(si), colour);
    put_text(img, series[si].label, {lx + 34, ly + 5}, 0.5, kBlack);
    ly += 26;
  }
  if (!series.empty()) cv::rectangle(img, {lx - 10, kTop}, {kWidth - 8, ly - 8}, kMajorGrid, 1);

  // BGR (OpenCV's drawing order) to RGB, encoded by libpng (core/png.h).
  Png8 rgb;
  rgb.width = img.cols;
  rgb.height = img.rows;
  rgb.channels = 3;
  rgb.pixels.resize(static_cast<size_t>(img.cols) * img.rows * 3);
  for (int y = 0; y < img.rows; ++y) {
    const uint8_t* row = img.ptr<uint8_t>(y);
    uint8_t* out = rgb.pixels.data() + static_cast<size_t>(y) * img.cols * 3;
    for (int x = 0; x < img.cols; ++x)
      for (int c = 0; c < 3; ++c) out[3 * x + c] = row[3 * x + 2 - c];
  }
  write_file_atomically(path, encode_png(rgb, ctx), "plot PNG");
}

RgbRaster read_png_rgb(const fs::path& path) {
  std::error_code ec;
  if (!fs::is_regular_file(path, ec)) fail(path.string(), "cannot read PNG: no such file");
  Png8 png = read_png_rgb8(path);
  RgbRaster r;
  r.width = png.width;
  r.height = png.height;
  r.rgb = std::move(png.pixels);
  return r;
}

}  // namespace drrlab
