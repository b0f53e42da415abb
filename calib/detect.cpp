#include "calib/detect.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdio>
#include <map>
#include <numeric>
#include <tuple>

#include "calib/geometry.h"
#include "core/error.h"
#include "core/opencv.h"
#include "registration/optimizer.h"

namespace drrlab::calib {

namespace {

std::string num(double v) { return number_text(v, 4); }

double median(std::vector<double> v) {
  if (v.empty()) return 0.0;
  const size_t h = v.size() / 2;
  std::nth_element(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(h), v.end());
  return v[h];
}

// Robust noise sigma of an image: the MAD of horizontal neighbour differences (structure-blind: a
// difference sees the noise of two pixels and almost no signal), over at most ~250k pixels.
double noise_sigma(const cv::Mat& m) {
  std::vector<double> d;
  const int step = std::max(1, static_cast<int>(std::sqrt(static_cast<double>(m.total()) / 250000.0)));
  for (int r = 0; r < m.rows; r += step)
    for (int c = 0; c + 1 < m.cols; c += step)
      d.push_back(std::abs(m.at<double>(r, c + 1) - m.at<double>(r, c)));
  return 1.4826 * median(d) / std::sqrt(2.0);
}

cv::Mat as_mat(const AttenuationImage& a) {
  return cv::Mat(a.height, a.width, CV_64F, const_cast<double*>(a.A.data()));
}

// Pixels of the disk |x - c| < radius inside the image, with their values.
struct Sample {
  double x, y, value;
};
std::vector<Sample> disk(const cv::Mat& A, const Vec2& c, double r_in, double r_out) {
  std::vector<Sample> out;
  const int c0 = static_cast<int>(std::floor(c.x() - r_out)), c1 = static_cast<int>(std::ceil(c.x() + r_out));
  const int r0 = static_cast<int>(std::floor(c.y() - r_out)), r1 = static_cast<int>(std::ceil(c.y() + r_out));
  for (int r = std::max(0, r0); r <= std::min(A.rows - 1, r1); ++r)
    for (int col = std::max(0, c0); col <= std::min(A.cols - 1, c1); ++col) {
      const double d2 = (col - c.x()) * (col - c.x()) + (r - c.y()) * (r - c.y());
      if (d2 >= r_in * r_in && d2 < r_out * r_out)
        out.push_back({double(col), double(r), A.at<double>(r, col)});
    }
  return out;
}

bool inside(const cv::Mat& A, const Vec2& c, double r) {
  return c.x() - r >= 0 && c.y() - r >= 0 && c.x() + r <= A.cols - 1 && c.y() + r <= A.rows - 1;
}

std::optional<BallMeasurement> centroid(const cv::Mat& A, Vec2 c, double rho) {
  BallMeasurement m;
  double b = 0, peak = 0;
  for (int iteration = 0; iteration < 3; ++iteration) {
    if (!inside(A, c, 2.2 * rho) || !(rho > 0.5)) return std::nullopt;
    std::vector<double> ring;
    for (const Sample& s : disk(A, c, 1.5 * rho, 2.2 * rho)) ring.push_back(s.value);
    b = median(ring);
    const std::vector<Sample> in = disk(A, c, 0.0, 1.25 * rho);
    peak = 0;
    // The peak: the mean of the pixels within 0.3 rho (a chord profile's mean there is 0.985 a).
    double sum_core = 0;
    int n_core = 0;
    for (const Sample& s : in)
      if ((Vec2(s.x, s.y) - c).squaredNorm() < 0.09 * rho * rho) sum_core += s.value - b, ++n_core;
    peak = n_core > 0 ? sum_core / n_core / 0.985 : 0;
    if (!(peak > 0)) return std::nullopt;
    const double tau = 0.2 * peak;
    double sw = 0, sx = 0, sy = 0, total = 0;
    for (const Sample& s : in) {
      total += s.value - b;
      const double w = s.value - b - tau;
      if (w <= 0) continue;
      sw += w, sx += w * s.x, sy += w * s.y;
    }
    if (!(sw > 0)) return std::nullopt;
    c = Vec2(sx / sw, sy / sw);
    if (total > 0) rho = std::max(0.75, std::sqrt(3.0 * total / (2.0 * kPi * peak)));
  }
  m.image_px = c;
  m.radius_px = rho;
  m.peak = peak;
  double se = 0;
  const std::vector<Sample> in = disk(A, c, 0.0, 1.25 * rho);
  for (const Sample& s : in) {
    const double q = 1.0 - (Vec2(s.x, s.y) - c).squaredNorm() / (rho * rho);
    const double model = b + peak * std::sqrt(std::max(0.0, q));
    se += (s.value - model) * (s.value - model);
  }
  m.fit_rms = in.empty() ? 0 : std::sqrt(se / in.size());
  return m;
}

std::optional<BallMeasurement> fit(const cv::Mat& A, const Vec2& c0, double rho0) {
  const std::optional<BallMeasurement> start = centroid(A, c0, rho0);
  if (!start) return std::nullopt;
  const double rho_s = start->radius_px;
  if (!inside(A, start->image_px, 1.6 * rho_s)) return std::nullopt;
  const std::vector<Sample> px = disk(A, start->image_px, 0.0, 1.6 * rho_s);
  std::vector<double> ring;
  for (const Sample& s : disk(A, start->image_px, 1.5 * rho_s, 2.2 * rho_s)) ring.push_back(s.value);
  const double b0 = median(ring);
  registration::Problem p;
  p.n = 5;  // cx, cy, rho, a, b
  const double a_scale = std::max(1e-6, 0.1 * start->peak);
  p.scale = {0.1, 0.1, 0.1, a_scale, a_scale};
  p.initial_step = p.scale;
  p.residual_count = static_cast<int>(px.size());
  p.residuals = [&](const double* x, double* r, double* J) {
    const double cx = x[0], cy = x[1], rho = x[2], a = x[3], b = x[4];
    if (!(rho > 0.25)) return false;
    for (size_t k = 0; k < px.size(); ++k) {
      const double dx = px[k].x - cx, dy = px[k].y - cy, d2 = dx * dx + dy * dy;
      const double q = 1.0 - d2 / (rho * rho);
      const double s = q > 0 ? std::sqrt(q) : 0.0;
      r[k] = px[k].value - (b + a * s);
      if (J) {
        double* row = J + 5 * k;
        // ds/dc = (x - c) / (rho^2 s), ds/drho = d^2 / (rho^3 s): the edge's 1/s capped at 1/0.05.
        const double inv_s = q > 0 ? 1.0 / std::max(s, 0.05) : 0.0;
        row[0] = -a * dx / (rho * rho) * inv_s;
        row[1] = -a * dy / (rho * rho) * inv_s;
        row[2] = -a * d2 / (rho * rho * rho) * inv_s;
        row[3] = -s;
        row[4] = -1.0;
      }
    }
    return true;
  };
  p.cost = [&](const double* x, double* cost, double*) {
    std::vector<double> r(px.size());
    if (!p.residuals(x, r.data(), nullptr)) return false;
    double s = 0;
    for (double v : r) s += v * v;
    *cost = 0.5 * s;
    return true;
  };
  registration::OptimizerOptions o;
  o.kind = registration::OptimizerKind::kLevenbergMarquardt;
  o.max_evaluations = 60;
  o.step_tolerance = 1e-5;
  o.cost_tolerance = 1e-12;
  const registration::OptimizerSummary s =
      registration::minimize(p, {start->image_px.x(), start->image_px.y(), rho_s, start->peak, b0}, o);
  if (!s.ok()) return start;
  BallMeasurement m = *start;
  const Vec2 c(s.x[0], s.x[1]);
  if (!((c - start->image_px).norm() < 0.5 * rho_s) || !(s.x[2] > 0.5 * rho_s && s.x[2] < 2 * rho_s))
    return start;  // the fit ran away (a neighbour in the window): keep the centroid
  m.image_px = c;
  m.radius_px = s.x[2];
  m.peak = s.x[3];
  m.fit_rms = std::sqrt(2.0 * s.final_cost / std::max<size_t>(1, px.size()));
  return m;
}

// The affine map lattice (i, j) -> pixel by least squares; false when the sites are collinear.
bool fit_affine(const std::vector<Eigen::Vector2i>& sites, const std::vector<Vec2>& px,
                Eigen::Matrix<double, 2, 3>& M) {
  if (sites.size() < 3) return false;
  Eigen::MatrixXd X(sites.size(), 3);
  Eigen::MatrixXd Y(sites.size(), 2);
  for (size_t k = 0; k < sites.size(); ++k) {
    X.row(static_cast<Eigen::Index>(k)) << sites[k].x(), sites[k].y(), 1.0;
    Y.row(static_cast<Eigen::Index>(k)) = px[k].transpose();
  }
  const Eigen::JacobiSVD<Eigen::MatrixXd> svd(X, Eigen::ComputeThinU | Eigen::ComputeThinV);
  if (!(svd.singularValues()(2) > 1e-6 * svd.singularValues()(0))) return false;
  M = svd.solve(Y).transpose();
  return true;
}

// The 3 x 4 projection x ~ P [X; 1] by the DLT on Hartley-normalised points (>= 6, not coplanar).
bool fit_projection(const std::vector<Vec3>& X, const std::vector<Vec2>& x, Eigen::Matrix<double, 3, 4>& P) {
  const size_t n = X.size();
  if (n < 6) return false;
  Vec3 cX = Vec3::Zero();
  Vec2 cx = Vec2::Zero();
  for (size_t k = 0; k < n; ++k) cX += X[k], cx += x[k];
  cX /= n, cx /= n;
  double dX = 0, dx = 0;
  for (size_t k = 0; k < n; ++k) dX += (X[k] - cX).norm(), dx += (x[k] - cx).norm();
  const double sX = std::sqrt(3.0) * n / dX, sx = std::sqrt(2.0) * n / dx;
  Eigen::MatrixXd A(2 * n, 12);
  for (size_t k = 0; k < n; ++k) {
    const Vec3 p = sX * (X[k] - cX);
    const Vec2 q = sx * (x[k] - cx);
    const Eigen::RowVector4d h(p.x(), p.y(), p.z(), 1.0);
    A.row(2 * k) << h, Eigen::RowVector4d::Zero(), -q.x() * h;
    A.row(2 * k + 1) << Eigen::RowVector4d::Zero(), h, -q.y() * h;
  }
  const Eigen::JacobiSVD<Eigen::MatrixXd> svd(A, Eigen::ComputeFullV);
  const Eigen::VectorXd sv = svd.singularValues();
  if (!(sv(10) > 1e-8 * sv(0))) return false;
  const Eigen::VectorXd h = svd.matrixV().col(11);
  Eigen::Matrix<double, 3, 4> Pn;
  Pn << h.segment<4>(0).transpose(), h.segment<4>(4).transpose(), h.segment<4>(8).transpose();
  Eigen::Matrix3d Tx = Eigen::Matrix3d::Identity();
  Tx(0, 0) = Tx(1, 1) = sx;
  Tx.block<2, 1>(0, 2) = -sx * cx;
  Eigen::Matrix4d TX = Eigen::Matrix4d::Identity();
  TX.topLeftCorner<3, 3>() *= sX;
  TX.block<3, 1>(0, 3) = -sX * cX;
  P = Tx.inverse() * Pn * TX;
  return true;
}

}  // namespace

CentreMethod parse_centre_method(const std::string& name, const std::string& what) {
  if (name == "centroid") return CentreMethod::kCentroid;
  if (name == "fit") return CentreMethod::kFit;
  fail(what, "unknown centre method \"" + name + "\" (known: centroid, fit)");
}

std::string to_string(CentreMethod method) { return method == CentreMethod::kCentroid ? "centroid" : "fit"; }

AttenuationImage attenuation_image(const std::vector<double>& image, int width, int height,
                                   const DetectOptions& options, const std::string& what) {
  if (width < 16 || height < 16 || static_cast<size_t>(width) * static_cast<size_t>(height) != image.size())
    fail(what, "the image must be at least 16 x 16 pixels (got " + std::to_string(width) + " x " +
                   std::to_string(height) + ")");
  for (size_t p = 0; p < image.size(); ++p)
    if (!std::isfinite(image[p]))
      fail(what,
           "pixel (" + std::to_string(p % width) + ", " + std::to_string(p / width) + ") is not finite");
  const int side =
      options.max_diameter_px > 0 ? options.max_diameter_px : std::max(15, std::min(width, height) / 12);
  if (side > std::min(width, height)) fail(what, "the largest ball diameter exceeds the image");
  const cv::Mat kernel = cv::getStructuringElement(cv::MORPH_RECT, cv::Size(side | 1, side | 1));
  const cv::Mat in(height, width, CV_64F, const_cast<double*>(image.data()));
  cv::Mat in32, bg32, A;
  in.convertTo(in32, CV_32F);  // OpenCV's morphology has no double path on every build
  if (options.intensity) {
    cv::morphologyEx(in32, bg32, cv::MORPH_CLOSE, kernel, cv::Point(-1, -1), 1, cv::BORDER_REPLICATE);
    cv::Mat bg;
    bg32.convertTo(bg, CV_64F);
    std::vector<double> bgv(bg.begin<double>(), bg.end<double>());
    const double bg_median = median(bgv);
    if (!(bg_median > 0))
      fail(what, "the intensity image has no positive background (is it a U image? use --channel U)");
    const double floor = std::max(1e-6 * bg_median, 2.0 * noise_sigma(in));
    A.create(height, width, CV_64F);
    for (int r = 0; r < height; ++r)
      for (int c = 0; c < width; ++c)
        A.at<double>(r, c) =
            -std::log(std::max(in.at<double>(r, c), floor) / std::max(bg.at<double>(r, c), floor));
  } else {
    cv::morphologyEx(in32, bg32, cv::MORPH_OPEN, kernel, cv::Point(-1, -1), 1, cv::BORDER_REPLICATE);
    cv::Mat bg;
    bg32.convertTo(bg, CV_64F);
    A = in - bg;
  }
  AttenuationImage out;
  out.width = width;
  out.height = height;
  out.A.assign(A.begin<double>(), A.end<double>());
  out.noise_sigma = noise_sigma(A);
  return out;
}

std::optional<BallMeasurement> refine_ball(const AttenuationImage& image, const Vec2& c0, double rho0,
                                           CentreMethod method) {
  const cv::Mat A = as_mat(image);
  return method == CentreMethod::kCentroid ? centroid(A, c0, rho0) : fit(A, c0, rho0);
}

std::vector<BallMeasurement> find_balls(const AttenuationImage& image, const DetectOptions& options,
                                        std::vector<BallMeasurement>& rejected) {
  const cv::Mat A = as_mat(image);
  cv::Mat smooth;
  cv::GaussianBlur(A, smooth, cv::Size(0, 0), 1.0, 1.0, cv::BORDER_REPLICATE);
  double lo, hi;
  cv::minMaxLoc(smooth, &lo, &hi);
  const double threshold =
      options.threshold > 0 ? options.threshold : std::max(6.0 * noise_sigma(smooth), 0.2 * hi);
  if (!(hi > threshold)) return {};
  cv::Mat mask = smooth > threshold;
  cv::Mat labels, stats, centroids;
  const int n = cv::connectedComponentsWithStats(mask, labels, stats, centroids, 8, CV_32S);
  std::vector<BallMeasurement> found;
  for (int label = 1; label < n; ++label) {
    const int area = stats.at<int>(label, cv::CC_STAT_AREA);
    if (area < 4) continue;  // a noise speck
    const int x0 = stats.at<int>(label, cv::CC_STAT_LEFT), y0 = stats.at<int>(label, cv::CC_STAT_TOP);
    const int w = stats.at<int>(label, cv::CC_STAT_WIDTH), h = stats.at<int>(label, cv::CC_STAT_HEIGHT);
    double sw = 0, sx = 0, sy = 0, sxx = 0, syy = 0, sxy = 0;
    for (int r = y0; r < y0 + h; ++r)
      for (int c = x0; c < x0 + w; ++c) {
        if (labels.at<int>(r, c) != label) continue;
        const double v = smooth.at<double>(r, c) - threshold;
        sw += v, sx += v * c, sy += v * r, sxx += v * c * c, syy += v * r * r, sxy += v * c * r;
      }
    BallMeasurement m;
    m.area_px = area;
    m.image_px = Vec2(sx / sw, sy / sw);
    const double cxx = sxx / sw - m.image_px.x() * m.image_px.x(),
                 cyy = syy / sw - m.image_px.y() * m.image_px.y();
    const double cxy = sxy / sw - m.image_px.x() * m.image_px.y();
    const double tr = cxx + cyy, det = cxx * cyy - cxy * cxy;
    const double disc = std::sqrt(std::max(0.0, 0.25 * tr * tr - det));
    const double l1 = 0.5 * tr + disc, l2 = std::max(1e-12, 0.5 * tr - disc);
    m.elongation = std::sqrt(l1 / l2);
    m.radius_px = std::sqrt(area / kPi);
    if (x0 == 0 || y0 == 0 || x0 + w == image.width || y0 + h == image.height) {
      m.reason = "touches the image border";
      rejected.push_back(m);
      continue;
    }
    if (m.elongation > 1.6) {
      m.reason = "not round (elongation " + num(m.elongation) + ")";
      rejected.push_back(m);
      continue;
    }
    std::optional<BallMeasurement> refined = refine_ball(image, m.image_px, m.radius_px, options.method);
    if (!refined) {
      m.reason = "its window leaves the image or holds no shadow";
      rejected.push_back(m);
      continue;
    }
    refined->area_px = area;
    refined->elongation = m.elongation;
    found.push_back(*refined);
  }
  // All balls of a target are alike: the peak (mu x diameter) and the radius agree to a few tens of
  // per cent (magnification); the rest is not a ball of this target.
  std::vector<double> peaks, radii;
  for (const auto& m : found) peaks.push_back(m.peak), radii.push_back(m.radius_px);
  const double peak_median = median(peaks), radius_median = median(radii);
  std::vector<BallMeasurement> kept;
  for (auto& m : found) {
    if (std::abs(m.peak / peak_median - 1.0) > 0.35)
      m.reason = "peak " + num(m.peak) + " differs from the balls' median " + num(peak_median) + " by > 35 %";
    else if (std::abs(m.radius_px / radius_median - 1.0) > 0.35)
      m.reason = "radius " + num(m.radius_px) + " px differs from the balls' median " + num(radius_median) +
                 " px by > 35 %";
    (m.reason.empty() ? kept : rejected).push_back(m);
  }
  return kept;
}

// ---------------------------------------------------------------------------------
// plate77: the grid
// ---------------------------------------------------------------------------------

TargetDetection match_plate(const std::vector<BallMeasurement>& balls, const TargetDefinition& plate,
                            const std::vector<std::optional<Vec2>>* expected, const std::string& what) {
  TargetDetection out;
  const size_t n = balls.size();
  if (n < 6) fail(what, std::to_string(n) + " balls found: plate77 needs at least 6 to read its grid");
  std::vector<Vec2> P(n);
  for (size_t k = 0; k < n; ++k) P[k] = balls[k].image_px;
  // The shortest pitch: the median distance to the nearest neighbour.
  std::vector<double> nn(n, std::numeric_limits<double>::infinity());
  for (size_t k = 0; k < n; ++k)
    for (size_t l = 0; l < n; ++l)
      if (k != l) nn[k] = std::min(nn[k], (P[l] - P[k]).norm());
  const double s0 = median(nn);
  // Direction a: the mode of the folded directions of the neighbour vectors near s0 (2 deg bins).
  std::vector<Vec2> near;
  for (size_t k = 0; k < n; ++k)
    for (size_t l = k + 1; l < n; ++l) {
      Vec2 v = P[l] - P[k];
      if (v.norm() < 0.7 * s0 || v.norm() > 1.3 * s0) continue;
      if (v.x() < 0 || (v.x() == 0 && v.y() < 0)) v = -v;
      near.push_back(v);
    }
  if (near.size() < 4) fail(what, "the balls do not form a grid (too few neighbours at a common pitch)");
  std::array<int, 90> hist{};
  auto bin = [](const Vec2& v) {
    const double deg = std::atan2(v.y(), v.x()) / kDegToRad;  // (-90, 90]
    return std::clamp(static_cast<int>(std::floor((deg + 90.0) / 2.0)), 0, 89);
  };
  for (const Vec2& v : near) ++hist[static_cast<size_t>(bin(v))];
  int best_bin = 0, best_count = -1;
  for (int b = 0; b < 90; ++b) {
    const int c = hist[static_cast<size_t>(b)] + hist[static_cast<size_t>((b + 1) % 90)] +
                  hist[static_cast<size_t>((b + 89) % 90)];
    if (c > best_count) best_count = c, best_bin = b;
  }
  const double mode_rad = ((best_bin + 0.5) * 2.0 - 90.0) * kDegToRad;
  const Vec2 mode_dir(std::cos(mode_rad), std::sin(mode_rad));
  Vec2 a = Vec2::Zero();
  int na = 0;
  for (const Vec2& v : near) {
    const Vec2 w = v.dot(mode_dir) < 0 ? Vec2(-v) : v;
    if (std::abs(w.normalized().dot(mode_dir)) > std::cos(8 * kDegToRad)) a += w, ++na;
  }
  a /= na;
  // Direction b: each ball's nearest neighbour more than 25 deg off a, folded to cross(a, b) > 0.
  std::vector<double> bx, by;
  for (size_t k = 0; k < n; ++k) {
    double best = std::numeric_limits<double>::infinity();
    Vec2 bv = Vec2::Zero();
    for (size_t l = 0; l < n; ++l) {
      if (l == k) continue;
      Vec2 v = P[l] - P[k];
      if (std::abs(v.normalized().dot(a.normalized())) > std::cos(25 * kDegToRad)) continue;
      if (a.x() * v.y() - a.y() * v.x() < 0) v = -v;
      if (v.norm() < best) best = v.norm(), bv = v;
    }
    if (std::isfinite(best)) bx.push_back(bv.x()), by.push_back(bv.y());
  }
  const Vec2 b(median(bx), median(by));
  const double pitch_min = std::min(a.norm(), b.norm()), pitch_max = std::max(a.norm(), b.norm());
  const double gate = 0.3 * pitch_min;

  // The seed: the ball nearest the centre of them all that has neighbours at +-a and +-b.
  Vec2 centre = Vec2::Zero();
  for (const Vec2& p : P) centre += p;
  centre /= static_cast<double>(n);
  std::vector<size_t> order(n);
  std::iota(order.begin(), order.end(), 0);
  std::sort(order.begin(), order.end(),
            [&](size_t x, size_t y) { return (P[x] - centre).norm() < (P[y] - centre).norm(); });
  auto nearest_to = [&](const Vec2& q, double within) -> int {
    int best = -1;
    double d = within;
    for (size_t k = 0; k < n; ++k)
      if ((P[k] - q).norm() < d) d = (P[k] - q).norm(), best = static_cast<int>(k);
    return best;
  };
  std::vector<std::optional<Eigen::Vector2i>> site(n);
  std::map<std::pair<int, int>, size_t> taken;
  auto assign = [&](size_t k, const Eigen::Vector2i& s) {
    site[k] = s;
    taken[{s.x(), s.y()}] = k;
  };
  for (size_t k : order) {
    const std::array<Vec2, 4> steps = {a, Vec2(-a), b, Vec2(-b)};
    const std::array<Eigen::Vector2i, 4> sites = {Eigen::Vector2i(1, 0), Eigen::Vector2i(-1, 0),
                                                  Eigen::Vector2i(0, 1), Eigen::Vector2i(0, -1)};
    std::array<int, 4> found{};
    int count = 0;
    for (size_t s = 0; s < 4; ++s) count += (found[s] = nearest_to(P[k] + steps[s], gate)) >= 0;
    if (count < 3) continue;
    assign(k, Eigen::Vector2i(0, 0));
    for (size_t s = 0; s < 4; ++s)
      if (found[s] >= 0) assign(static_cast<size_t>(found[s]), sites[s]);
    break;
  }
  if (taken.empty()) fail(what, "the balls do not form a grid (no ball has grid neighbours on both axes)");
  // Growth: local affine fits to the 8 nearest assigned balls.
  for (bool changed = true; changed;) {
    changed = false;
    for (size_t k = 0; k < n; ++k) {
      if (site[k]) continue;
      std::vector<std::pair<double, size_t>> by_distance;
      for (size_t l = 0; l < n; ++l)
        if (site[l]) by_distance.emplace_back((P[l] - P[k]).norm(), l);
      std::sort(by_distance.begin(), by_distance.end());
      if (by_distance.size() < 3 || by_distance[0].first > 2.2 * pitch_max) continue;
      std::vector<Eigen::Vector2i> s;
      std::vector<Vec2> q;
      for (size_t m = 0; m < std::min<size_t>(8, by_distance.size()); ++m) {
        s.push_back(*site[by_distance[m].second]);
        q.push_back(P[by_distance[m].second]);
      }
      Eigen::Matrix<double, 2, 3> M;
      if (!fit_affine(s, q, M)) continue;
      const Eigen::Matrix2d L = M.leftCols<2>();
      const Vec2 ij = L.inverse() * (P[k] - M.col(2));
      const Eigen::Vector2i r(static_cast<int>(std::lround(ij.x())), static_cast<int>(std::lround(ij.y())));
      if ((ij - r.cast<double>()).cwiseAbs().maxCoeff() > 0.3) continue;
      const double residual = (L * r.cast<double>() + M.col(2) - P[k]).norm();
      if (residual > gate) continue;
      const auto it = taken.find({r.x(), r.y()});
      if (it != taken.end()) continue;  // a second blob at an assigned site: rejected below
      assign(k, r);
      changed = true;
    }
  }
  for (size_t k = 0; k < n; ++k)
    if (!site[k]) {
      BallMeasurement m = balls[k];
      m.reason = "off the plate's grid";
      out.rejected.push_back(m);
    }

  // The lattice onto the holes: (m, n) = S (i, j) + o over the 8 signed axis maps S.
  int imin = 1 << 30, imax = -(1 << 30), jmin = imin, jmax = imax;
  for (const auto& [ij, k] : taken) {
    imin = std::min(imin, ij.first), imax = std::max(imax, ij.first);
    jmin = std::min(jmin, ij.second), jmax = std::max(jmax, ij.second);
  }
  // The global lattice -> pixel map's handedness, for preferring an unmirrored plate.
  std::vector<Eigen::Vector2i> all_sites;
  std::vector<Vec2> all_px;
  for (const auto& [ij, k] : taken) all_sites.emplace_back(ij.first, ij.second), all_px.push_back(P[k]);
  Eigen::Matrix<double, 2, 3> Mg;
  if (!fit_affine(all_sites, all_px, Mg)) fail(what, "the grid's balls are collinear");
  const double lattice_det = Mg.leftCols<2>().determinant();
  struct Placement {
    Eigen::Matrix2i S;
    Eigen::Vector2i o;
    int missing;
    bool proper;
    double expected_error;
  };
  std::vector<Placement> candidates;
  const int M = plate.grid_cols, N = plate.grid_rows;
  for (int swap = 0; swap < 2; ++swap)
    for (int s1 : {1, -1})
      for (int s2 : {1, -1}) {
        Eigen::Matrix2i S = Eigen::Matrix2i::Zero();
        if (swap)
          S(0, 1) = s1, S(1, 0) = s2;
        else
          S(0, 0) = s1, S(1, 1) = s2;
        // Ranges of S (i, j) over the assigned sites fix the offsets' ranges.
        int mlo = 1 << 30, mhi = -(1 << 30), nlo = mlo, nhi = mhi;
        for (const auto& [ij, k] : taken) {
          const Eigen::Vector2i t = S * Eigen::Vector2i(ij.first, ij.second);
          mlo = std::min(mlo, t.x()), mhi = std::max(mhi, t.x()), nlo = std::min(nlo, t.y()),
          nhi = std::max(nhi, t.y());
        }
        for (int o1 = -mlo; o1 <= M - 1 - mhi; ++o1)
          for (int o2 = -nlo; o2 <= N - 1 - nhi; ++o2) {
            bool valid = true;
            int matched = 0;
            double err = 0;
            for (const auto& [ij, k] : taken) {
              const Eigen::Vector2i h = S * Eigen::Vector2i(ij.first, ij.second) + Eigen::Vector2i(o1, o2);
              const int ball = plate.ball_at(h.x(), h.y());
              if (ball < 0) {
                valid = false;
                break;
              }
              ++matched;
              if (expected && (*expected)[static_cast<size_t>(ball)])
                err += ((*(*expected)[static_cast<size_t>(ball)]) - P[k]).norm();
            }
            if (!valid) continue;
            const bool proper = lattice_det * S.cast<double>().determinant() * plate.pitch_mm.prod() > 0;
            candidates.push_back(
                {S, Eigen::Vector2i(o1, o2), static_cast<int>(plate.plate_mm.size()) - matched, proper, err});
          }
      }
  if (candidates.empty())
    fail(what, "the grid found (" + std::to_string(imax - imin + 1) + " x " +
                   std::to_string(jmax - jmin + 1) +
                   " sites) does not fit plate77's 11 x 7 holes with the empty hole empty");
  auto key = [&](const Placement& p) {
    return std::make_tuple(p.missing, expected ? p.expected_error : 0.0, p.proper ? 0 : 1);
  };
  std::sort(candidates.begin(), candidates.end(),
            [&](const Placement& x, const Placement& y) { return key(x) < key(y); });
  if (candidates.size() > 1 && key(candidates[0]) == key(candidates[1]))
    fail(what, "the plate's orientation is ambiguous: " + std::to_string(candidates[0].missing) +
                   " balls are missing and more than one placement of the 11 x 7 grid leaves the empty hole "
                   "empty; give --expect with approximate positions");
  const Placement& best = candidates[0];
  {
    const Eigen::Matrix2i& S = best.S;
    std::string o = "lattice (i, j) -> hole (";
    auto term = [](int v, const char* name) { return std::string(v < 0 ? "-" : "") + name; };
    o += S(0, 0) != 0 ? term(S(0, 0), "i") : term(S(0, 1), "j");
    o += " + " + std::to_string(best.o.x()) + ", ";
    o += S(1, 1) != 0 ? term(S(1, 1), "j") : term(S(1, 0), "i");
    o += " + " + std::to_string(best.o.y()) + ")" + (best.proper ? "" : ", mirrored (plate face up)");
    out.orientation = o;
  }
  out.balls.assign(plate.plate_mm.size(), std::nullopt);
  std::map<int, size_t> ball_of_detection;
  std::vector<Eigen::Vector2i> hole_of(n, Eigen::Vector2i(-1, -1));
  for (const auto& [ij, k] : taken) {
    const Eigen::Vector2i h = best.S * Eigen::Vector2i(ij.first, ij.second) + best.o;
    const int ball = plate.ball_at(h.x(), h.y());
    out.balls[static_cast<size_t>(ball)] = balls[k];
    hole_of[k] = h;
    ball_of_detection[ball] = k;
  }
  // Each ball's residual: its distance from the affine fit of its 8 nearest grid neighbours (itself left
  // out).
  for (const auto& [ball, k] : ball_of_detection) {
    std::vector<std::pair<int, size_t>> by_distance;
    for (const auto& [other, l] : ball_of_detection)
      if (l != k) by_distance.emplace_back((hole_of[l] - hole_of[k]).squaredNorm(), l);
    std::sort(by_distance.begin(), by_distance.end());
    std::vector<Eigen::Vector2i> s;
    std::vector<Vec2> q;
    for (size_t m = 0; m < std::min<size_t>(8, by_distance.size()); ++m)
      s.push_back(hole_of[by_distance[m].second]), q.push_back(P[by_distance[m].second]);
    Eigen::Matrix<double, 2, 3> L;
    if (fit_affine(s, q, L))
      out.balls[static_cast<size_t>(ball)]->residual_px =
          (L.leftCols<2>() * hole_of[k].cast<double>() + L.col(2) - P[k]).norm();
  }
  for (size_t i = 0; i < out.balls.size(); ++i)
    if (!out.balls[i]) out.missing.push_back(static_cast<int>(i));
  return out;
}

// ---------------------------------------------------------------------------------
// 3D targets: expected positions
// ---------------------------------------------------------------------------------

TargetDetection match_expected(const std::vector<BallMeasurement>& balls, const TargetDefinition& target,
                               const std::vector<std::optional<Vec2>>& expected, const std::string& what) {
  const size_t nf = target.fiducials_q_mm.size(), nd = balls.size();
  if (expected.size() != nf)
    fail(what, "the expected positions list " + std::to_string(expected.size()) + " points, " +
                   to_string(target.kind) + " has " + std::to_string(nf) + " fiducials");
  std::vector<size_t> idx;  // fiducials with an expected position
  for (size_t i = 0; i < nf; ++i)
    if (expected[i]) idx.push_back(i);
  if (idx.size() < 4) fail(what, "fewer than 4 fiducials have an expected position");
  // The expected points' spacing sets the gates.
  std::vector<double> nn;
  for (size_t a : idx) {
    double d = std::numeric_limits<double>::infinity();
    for (size_t b : idx)
      if (a != b) d = std::min(d, (*expected[a] - *expected[b]).norm());
    nn.push_back(d);
  }
  const double spacing = median(nn), gate = 0.35 * spacing;
  // 1. The translation that most pairs agree on.
  std::vector<Vec2> votes;
  for (size_t i : idx)
    for (size_t j = 0; j < nd; ++j) votes.push_back(balls[j].image_px - *expected[i]);
  Vec2 shift = Vec2::Zero();
  size_t best = 0;
  for (const Vec2& v : votes) {
    size_t count = 0;
    for (const Vec2& w : votes) count += (w - v).norm() < gate;
    if (count > best) best = count, shift = v;
  }
  {
    Vec2 sum = Vec2::Zero();
    int c = 0;
    for (const Vec2& w : votes)
      if ((w - shift).norm() < gate) sum += w, ++c;
    if (c > 0) shift = sum / c;
  }
  std::vector<Vec2> predicted(nf, Vec2::Zero());
  for (size_t i : idx) predicted[i] = *expected[i] + shift;
  // 2-3. Mutual nearest neighbours within the gate, the model refitted from them.
  std::vector<int> match(nf, -1);
  for (int iteration = 0; iteration < 8; ++iteration) {
    std::vector<int> next(nf, -1);
    for (size_t i : idx) {
      int j_best = -1;
      double d_best = gate;
      for (size_t j = 0; j < nd; ++j) {
        const double d = (balls[j].image_px - predicted[i]).norm();
        if (d < d_best) d_best = d, j_best = static_cast<int>(j);
      }
      if (j_best < 0) continue;
      // Mutual: no other fiducial is nearer to this detection.
      bool mutual = true;
      for (size_t k : idx)
        if (k != i && (balls[static_cast<size_t>(j_best)].image_px - predicted[k]).norm() < d_best)
          mutual = false;
      if (mutual) next[i] = j_best;
    }
    const bool same = next == match;
    match = next;
    std::vector<Vec3> X;
    std::vector<Vec2> x, e;
    for (size_t i : idx)
      if (match[i] >= 0) {
        X.push_back(target.fiducials_q_mm[i]);
        x.push_back(balls[static_cast<size_t>(match[i])].image_px);
        e.push_back(*expected[i]);
      }
    Eigen::Matrix<double, 3, 4> P;
    if (x.size() >= 8 && fit_projection(X, x, P)) {
      for (size_t i : idx) {
        const Vec3 h = P * target.fiducials_q_mm[i].homogeneous();
        predicted[i] = h.head<2>() / h.z();
      }
    } else if (x.size() >= 3) {
      // An affine map expected -> found.
      Eigen::MatrixXd A(x.size(), 3), Y(x.size(), 2);
      for (size_t k = 0; k < x.size(); ++k) {
        A.row(static_cast<Eigen::Index>(k)) << e[k].x(), e[k].y(), 1.0;
        Y.row(static_cast<Eigen::Index>(k)) = x[k].transpose();
      }
      const Eigen::MatrixXd T = A.colPivHouseholderQr().solve(Y);
      for (size_t i : idx)
        predicted[i] = (Eigen::RowVector3d(expected[i]->x(), expected[i]->y(), 1.0) * T).transpose();
    }
    if (same && iteration > 0) break;
  }
  TargetDetection out;
  out.balls.assign(nf, std::nullopt);
  std::vector<bool> used(nd, false);
  for (size_t i = 0; i < nf; ++i)
    if (match[i] >= 0) {
      BallMeasurement m = balls[static_cast<size_t>(match[i])];
      m.residual_px = (m.image_px - predicted[i]).norm();
      out.balls[i] = m;
      used[static_cast<size_t>(match[i])] = true;
    } else {
      out.missing.push_back(static_cast<int>(i));
    }
  for (size_t j = 0; j < nd; ++j)
    if (!used[j]) {
      BallMeasurement m = balls[j];
      m.reason = "matches no expected fiducial";
      out.rejected.push_back(m);
    }
  return out;
}

TargetDetection detect_target(const std::vector<double>& image, int width, int height,
                              const TargetDefinition& target,
                              const std::vector<std::optional<Vec2>>* expected, const DetectOptions& options,
                              const std::string& what) {
  if (target.kind != TargetKind::kPlate77 && !expected)
    fail(what, to_string(target.kind) + " needs the expected positions of its fiducials (--expect)");
  const AttenuationImage A = attenuation_image(image, width, height, options, what);
  std::vector<BallMeasurement> rejected;
  const std::vector<BallMeasurement> balls = find_balls(A, options, rejected);
  if (balls.empty())
    fail(what, "no balls found (" + std::to_string(rejected.size()) + " candidates rejected)");
  TargetDetection out = target.kind == TargetKind::kPlate77 ? match_plate(balls, target, expected, what)
                                                            : match_expected(balls, target, *expected, what);
  out.candidates = static_cast<int>(balls.size() + rejected.size());
  out.rejected.insert(out.rejected.begin(), rejected.begin(), rejected.end());
  const size_t found = out.balls.size() - out.missing.size();
  if (found < 4) fail(what, "only " + std::to_string(found) + " balls matched the target's fiducials");
  return out;
}

}  // namespace drrlab::calib
