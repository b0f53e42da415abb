#include "calib/distortion.h"

#include <tbb/parallel_for.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <limits>

#include "calib/geometry.h"
#include "core/error.h"
#include "core/opencv.h"
#include "core/strict_json.h"
#include "registration/optimizer.h"

#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wdeprecated-enum-enum-conversion"
#include <opencv2/calib3d.hpp>
#pragma GCC diagnostic pop

namespace drrlab::calib {

using nlohmann::json;
using Vec2 = Eigen::Vector2d;

DistortionPoints parse_distortion_points(const json& j, const std::string& file) {
  using namespace strict_json;
  Fields f(j, "", file);
  DistortionPoints pts;
  const json& plate = f.required("plate_mm");
  const json& image = f.required("image_px");
  if (!plate.is_array()) fail(file, "plate_mm: must be an array of [r, s]");
  if (!image.is_array()) fail(file, "image_px: must be an array of [u, v] or null");
  if (plate.size() != image.size())
    fail(file, "image_px: " + std::to_string(image.size()) + " entries for " + std::to_string(plate.size()) +
                   " in plate_mm (mismatched counts)");
  for (size_t i = 0; i < plate.size(); ++i) {
    const auto p = numbers(plate[i], file, "plate_mm[" + std::to_string(i) + "]", 2);
    pts.plate_mm.emplace_back(p[0], p[1]);
    if (image[i].is_null()) {
      pts.image_px.emplace_back(std::nullopt);
    } else {
      const auto u = numbers(image[i], file, "image_px[" + std::to_string(i) + "]", 2);
      pts.image_px.emplace_back(Vec2(u[0], u[1]));
    }
  }
  if (const json* px = f.optional("pixels")) {
    if (!px->is_array() || px->size() != 2) fail(file, "pixels: must be [columns, rows]");
    pts.pixels = std::array<int, 2>{static_cast<int>(integer((*px)[0], file, "pixels[0]", 1, 65536)),
                                    static_cast<int>(integer((*px)[1], file, "pixels[1]", 1, 65536))};
  }
  if (const json* c = f.optional("center_px")) {
    const auto v = numbers(*c, file, "center_px", 2);
    pts.center_guess_px = Vec2(v[0], v[1]);
  }
  f.finish();
  return pts;
}

namespace {

struct Pair {
  int index;
  Vec2 u, p;  // image px, plate mm
};

Vec2 project(const Eigen::Matrix3d& H, const Vec2& u) {
  const Eigen::Vector3d h = H * Eigen::Vector3d(u.x(), u.y(), 1.0);
  return h.head<2>() / h.z();
}

// The seed's inner step: H by the DLT on the corrected points. Returns false when it cannot be made.
bool homography_for(const std::vector<Pair>& pairs, double kappa, const Vec2& c, Eigen::Matrix3d* H,
                    double* cond = nullptr) {
  std::vector<Vec2> from, to;
  from.reserve(pairs.size()), to.reserve(pairs.size());
  for (const Pair& q : pairs) from.push_back(radial1_distort(q.u, c, kappa)), to.push_back(q.p);
  try {
    const HomographyFit fit = fit_homography(from, to, "distortion");
    *H = homography_h22_one(fit.H, "distortion");
    if (cond) *cond = fit.condition;
  } catch (const Error&) {
    return false;
  }
  return true;
}

double sum_squares(const std::vector<Pair>& pairs, const Distortion& m) {
  double s = 0;
  for (const Pair& q : pairs)
    s += (project(m.H, radial1_distort(q.u, m.center_px, m.kappa)) - q.p).squaredNorm();
  return s;
}

void stats(const std::vector<Pair>& pairs, const Distortion& m, double* rms, double* max) {
  double s = 0, mx = 0;
  for (const Pair& q : pairs) {
    const double e = (project(m.H, radial1_distort(q.u, m.center_px, m.kappa)) - q.p).norm();
    s += e * e, mx = std::max(mx, e);
  }
  *rms = std::sqrt(s / pairs.size()), *max = mx;
}

// Step 1: Nelder-Mead over (kappa, u0, v0), H linear inside.
DistortionStage fit_nelder_mead(const std::vector<Pair>& pairs, const Vec2& c0, const DistortionFitOptions& o,
                                const std::string& what) {
  double R = 0;
  for (const Pair& q : pairs) R = std::max(R, (q.u - c0).norm());
  R = std::max(R, 1.0);
  registration::Problem prob;
  prob.n = 3;
  prob.scale = {1.0 / (R * R * R), 1.0, 1.0};
  prob.initial_step = {0.5 / (R * R * R), 0.05 * R, 0.05 * R};
  prob.cost = [&](const double* x, double* cost, double*) {
    Eigen::Matrix3d H;
    if (!homography_for(pairs, x[0], Vec2(x[1], x[2]), &H)) return false;
    Distortion m;
    m.kappa = x[0], m.center_px = Vec2(x[1], x[2]), m.H = H;
    *cost = sum_squares(pairs, m);
    return std::isfinite(*cost);
  };
  registration::OptimizerOptions opt;
  opt.kind = registration::OptimizerKind::kNelderMead;
  opt.max_evaluations = o.max_evaluations;
  opt.step_tolerance = 1e-10;
  opt.cost_tolerance = 1e-16;
  const auto sum = registration::minimize(prob, {0.0, c0.x(), c0.y()}, opt);
  if (sum.x.size() != 3 || !std::isfinite(sum.final_cost))
    fail(what, "the Nelder-Mead fit of (kappa, u0, v0) failed: " + sum.detail);
  DistortionStage st;
  st.model.kappa = sum.x[0], st.model.center_px = Vec2(sum.x[1], sum.x[2]);
  if (!homography_for(pairs, st.model.kappa, st.model.center_px, &st.model.H))
    fail(what, "no homography at the Nelder-Mead optimum");
  st.evaluations = sum.evaluations;
  st.termination = sum.termination;
  stats(pairs, st.model, &st.rms_mm, &st.max_mm);
  return st;
}

// Step 2: Levenberg-Marquardt over all 11 parameters with the analytic Jacobian.
DistortionStage fit_levenberg_marquardt(const std::vector<Pair>& pairs, const Distortion& start) {
  const int n = 11, m = 2 * static_cast<int>(pairs.size());
  double R = 1, Rp = 1;
  for (const Pair& q : pairs) R = std::max(R, (q.u - start.center_px).norm()), Rp = std::max(Rp, q.p.norm());
  const double U = std::max(R, start.center_px.norm() + R);  // |u'| ~ the pixel coordinates' size
  registration::Problem prob;
  prob.n = n;
  // z-units: kappa moves the edge by 1 px, the centre 1 px, H's columns move a point by ~1 plate mm.
  prob.scale = {1.0 / (R * R * R), 1.0,     1.0, 1.0 / U,        1.0 / U,       1.0,
                1.0 / U,           1.0 / U, 1.0, 1.0 / (U * Rp), 1.0 / (U * Rp)};
  prob.initial_step = prob.scale;
  prob.residual_count = m;
  prob.residuals = [&](const double* x, double* r, double* J) {
    const double k = x[0];
    const Vec2 c(x[1], x[2]);
    Eigen::Matrix3d H;
    H << x[3], x[4], x[5], x[6], x[7], x[8], x[9], x[10], 1.0;
    for (size_t i = 0; i < pairs.size(); ++i) {
      const Vec2 d = pairs[i].u - c;
      const double d2 = d.squaredNorm();
      const Vec2 up = c + (1 + k * d2) * d;
      const double a = H(0, 0) * up.x() + H(0, 1) * up.y() + H(0, 2);
      const double b = H(1, 0) * up.x() + H(1, 1) * up.y() + H(1, 2);
      const double w = H(2, 0) * up.x() + H(2, 1) * up.y() + 1.0;
      if (!(std::abs(w) > 1e-300)) return false;
      const double rx = a / w, ry = b / w;
      r[2 * i] = rx - pairs[i].p.x(), r[2 * i + 1] = ry - pairs[i].p.y();
      if (!J) continue;
      double* jx = J + 2 * i * n;
      double* jy = jx + n;
      // d(rx, ry)/du' (2 x 2)
      Eigen::Matrix2d Dr;
      Dr << (H(0, 0) - rx * H(2, 0)) / w, (H(0, 1) - rx * H(2, 1)) / w, (H(1, 0) - ry * H(2, 0)) / w,
          (H(1, 1) - ry * H(2, 1)) / w;
      const Vec2 dup_dk = d2 * d;
      const Eigen::Matrix2d dup_dc = -k * d2 * Eigen::Matrix2d::Identity() - 2 * k * d * d.transpose();
      const Vec2 gk = Dr * dup_dk;
      const Eigen::Matrix2d gc = Dr * dup_dc;
      jx[0] = gk.x(), jy[0] = gk.y();
      jx[1] = gc(0, 0), jx[2] = gc(0, 1), jy[1] = gc(1, 0), jy[2] = gc(1, 1);
      jx[3] = up.x() / w, jx[4] = up.y() / w, jx[5] = 1 / w, jx[6] = jx[7] = jx[8] = 0;
      jy[3] = jy[4] = jy[5] = 0, jy[6] = up.x() / w, jy[7] = up.y() / w, jy[8] = 1 / w;
      jx[9] = -rx * up.x() / w, jx[10] = -rx * up.y() / w;
      jy[9] = -ry * up.x() / w, jy[10] = -ry * up.y() / w;
    }
    return true;
  };
  registration::OptimizerOptions opt;
  opt.kind = registration::OptimizerKind::kLevenbergMarquardt;
  opt.max_evaluations = 200;
  opt.step_tolerance = 1e-12;
  opt.cost_tolerance = 1e-16;
  opt.gradient_tolerance = 1e-16;
  const std::vector<double> x0 = {start.kappa,   start.center_px.x(), start.center_px.y(), start.H(0, 0),
                                  start.H(0, 1), start.H(0, 2),       start.H(1, 0),       start.H(1, 1),
                                  start.H(1, 2), start.H(2, 0),       start.H(2, 1)};
  const auto sum = registration::minimize(prob, x0, opt);
  DistortionStage st;
  st.model = start;
  if (sum.x.size() == 11 && std::isfinite(sum.final_cost)) {
    st.model.kappa = sum.x[0], st.model.center_px = Vec2(sum.x[1], sum.x[2]);
    st.model.H << sum.x[3], sum.x[4], sum.x[5], sum.x[6], sum.x[7], sum.x[8], sum.x[9], sum.x[10], 1.0;
  }
  // Never worse than the start (a failed or budget-stopped run keeps the Nelder-Mead model).
  if (!(sum_squares(pairs, st.model) <= sum_squares(pairs, start))) st.model = start;
  st.evaluations = sum.evaluations;
  st.termination = sum.termination;
  stats(pairs, st.model, &st.rms_mm, &st.max_mm);
  return st;
}

}  // namespace

DistortionFit fit_distortion(const DistortionPoints& points, const DistortionFitOptions& o,
                             const std::string& what) {
  const auto t0 = std::chrono::steady_clock::now();
  if (points.plate_mm.size() != points.image_px.size())
    fail(what, "mismatched counts: " + std::to_string(points.plate_mm.size()) + " plate points, " +
                   std::to_string(points.image_px.size()) + " image points");
  DistortionFit fit;
  std::vector<Pair> pairs;
  for (size_t i = 0; i < points.plate_mm.size(); ++i) {
    if (!points.plate_mm[i].allFinite()) fail(what, "plate_mm[" + std::to_string(i) + "]: not finite");
    if (!points.image_px[i]) {
      fit.missing.push_back(static_cast<int>(i));
      continue;
    }
    if (!points.image_px[i]->allFinite()) fail(what, "image_px[" + std::to_string(i) + "]: not finite");
    pairs.push_back({static_cast<int>(i), *points.image_px[i], points.plate_mm[i]});
  }
  constexpr size_t kMin = 6;  // 11 parameters, 2 equations a point
  if (pairs.size() < kMin)
    fail(what, "needs at least " + std::to_string(kMin) + " found points for 11 parameters, got " +
                   std::to_string(pairs.size()));
  Vec2 c0 = Vec2::Zero();
  if (points.center_guess_px) {
    c0 = *points.center_guess_px;
  } else if (points.pixels) {
    c0 = Vec2(0.5 * ((*points.pixels)[0] - 1), 0.5 * ((*points.pixels)[1] - 1));
  } else {
    for (const Pair& q : pairs) c0 += q.u;
    c0 /= static_cast<double>(pairs.size());
  }
  // Collinear (or coincident) points leave the homography undetermined: said before any search. The test
  // is on the spread of each point set (the smaller singular value of its centred 2 x n matrix, relative to
  // the larger), so that a row of balls curved by the distortion in the image is still refused.
  for (const char* side : {"plate_mm", "image_px"}) {
    Vec2 mean = Vec2::Zero();
    for (const Pair& q : pairs) mean += side[0] == 'p' ? q.p : q.u;
    mean /= static_cast<double>(pairs.size());
    Eigen::Matrix2d S = Eigen::Matrix2d::Zero();
    for (const Pair& q : pairs) {
      const Vec2 d = (side[0] == 'p' ? q.p : q.u) - mean;
      S += d * d.transpose();
    }
    const Eigen::SelfAdjointEigenSolver<Eigen::Matrix2d> eig(S);
    const double lo = std::sqrt(std::max(0.0, eig.eigenvalues()(0))), hi = std::sqrt(eig.eigenvalues()(1));
    if (!(lo > 1e-3 * hi))
      fail(what, std::string(side) + ": the found points are (nearly) collinear (spread ratio " +
                     std::to_string(hi > 0 ? lo / hi : 0.0) + "): the homography is not determined");
  }
  {  // and the DLT itself (three of them collinear in a way that leaves it rank-deficient)
    std::vector<Vec2> from, to;
    for (const Pair& q : pairs) from.push_back(q.u), to.push_back(q.p);
    (void)fit_homography(from, to, what);  // throws naming what
  }

  for (;;) {
    fit.nelder_mead = fit_nelder_mead(pairs, c0, o, what);
    fit.levenberg_marquardt =
        o.refine ? fit_levenberg_marquardt(pairs, fit.nelder_mead.model) : fit.nelder_mead;
    const Distortion& m = fit.levenberg_marquardt.model;
    // Residuals and the robust threshold (Rayleigh: median |r| = 1.1774 sigma).
    std::vector<double> e;
    for (const Pair& q : pairs)
      e.push_back((project(m.H, radial1_distort(q.u, m.center_px, m.kappa)) - q.p).norm());
    std::vector<double> sorted = e;
    std::nth_element(sorted.begin(), sorted.begin() + sorted.size() / 2, sorted.end());
    const double sigma = sorted[sorted.size() / 2] / 1.1774;
    fit.outlier_threshold_mm = std::max(o.outlier_sigmas * sigma, o.outlier_floor_mm);
    const size_t worst = std::max_element(e.begin(), e.end()) - e.begin();
    if (!(e[worst] > fit.outlier_threshold_mm) || pairs.size() <= kMin + 1) break;
    fit.outliers.push_back(pairs[worst].index);
    pairs.erase(pairs.begin() + worst);
  }
  fit.model = fit.levenberg_marquardt.model;
  fit.model.origin_w_mm = Vec3::Zero();
  fit.rms_mm = fit.levenberg_marquardt.rms_mm, fit.max_mm = fit.levenberg_marquardt.max_mm;
  fit.points_used = static_cast<int>(pairs.size());
  fit.residual_mm.assign(points.plate_mm.size(), std::nullopt);
  for (size_t i = 0; i < points.plate_mm.size(); ++i)
    if (points.image_px[i])
      fit.residual_mm[i] =
          (project(fit.model.H, radial1_distort(*points.image_px[i], fit.model.center_px, fit.model.kappa)) -
           points.plate_mm[i])
              .norm();
  double R = 0;
  for (const Pair& q : pairs) R = std::max(R, (q.u - fit.model.center_px).norm());
  // The centre moves a point at radius R by about 2 |kappa| R^2 per pixel of centre shift.
  fit.center_identified = std::abs(fit.model.kappa) * R * R > 1e-6;
  {
    Eigen::Matrix3d H;
    homography_for(pairs, fit.model.kappa, fit.model.center_px, &H, &fit.homography_condition);
  }
  // OpenCV's findHomography (least squares, all points) on the corrected points.
  std::vector<cv::Point2d> src, dst;
  for (const Pair& q : pairs) {
    const Vec2 up = radial1_distort(q.u, fit.model.center_px, fit.model.kappa);
    src.emplace_back(up.x(), up.y()), dst.emplace_back(q.p.x(), q.p.y());
  }
  const cv::Mat Hcv = cv::findHomography(src, dst, 0);
  if (!Hcv.empty()) {
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) fit.opencv_H(r, c) = Hcv.at<double>(r, c) / Hcv.at<double>(2, 2);
    for (const Pair& q : pairs) {
      const Vec2 up = radial1_distort(q.u, fit.model.center_px, fit.model.kappa);
      fit.opencv_max_difference_mm = std::max(fit.opencv_max_difference_mm,
                                              (project(fit.opencv_H, up) - project(fit.model.H, up)).norm());
    }
  } else {
    fit.opencv_max_difference_mm = std::numeric_limits<double>::quiet_NaN();
  }
  fit.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return fit;
}

namespace {
json matrix_json(const Eigen::Matrix3d& H) {
  json a = json::array();
  for (int r = 0; r < 3; ++r) a.push_back({H(r, 0), H(r, 1), H(r, 2)});
  return a;
}
json stage_json(const DistortionStage& s) {
  return {{"kappa", s.model.kappa},      {"center_px", {s.model.center_px.x(), s.model.center_px.y()}},
          {"H", matrix_json(s.model.H)}, {"rms_mm", s.rms_mm},
          {"max_mm", s.max_mm},          {"evaluations", s.evaluations},
          {"termination", s.termination}};
}
}  // namespace

json distortion_fit_json(const DistortionFit& fit, const DistortionPoints& points) {
  json j = strict_json::distortion_to_json(fit.model);
  j["rms_mm"] = fit.rms_mm;
  j["max_mm"] = fit.max_mm;
  j["points_used"] = fit.points_used;
  if (points.pixels) j["pixels"] = {(*points.pixels)[0], (*points.pixels)[1]};
  j["method"] = "nelder-mead (kappa, u0, v0) with the DLT inside, then levenberg-marquardt (11 parameters)";
  json res = json::array();
  for (const auto& r : fit.residual_mm) res.push_back(r ? json(*r) : json(nullptr));
  j["residuals_mm"] = res;
  j["missing"] = fit.missing;
  json out = json::array();
  for (int i : fit.outliers)
    out.push_back({{"index", i},
                   {"image_px", {points.image_px[i]->x(), points.image_px[i]->y()}},
                   {"residual_mm", *fit.residual_mm[i]}});
  j["outliers"] = out;
  j["outlier_threshold_mm"] = fit.outlier_threshold_mm;
  j["center_identified"] = fit.center_identified;
  j["homography_condition"] = fit.homography_condition;
  j["nelder_mead"] = stage_json(fit.nelder_mead);
  j["levenberg_marquardt"] = stage_json(fit.levenberg_marquardt);
  j["opencv_findHomography"] = {{"H", matrix_json(fit.opencv_H)},
                                {"max_difference_mm", fit.opencv_max_difference_mm}};
  j["seconds"] = fit.seconds;
  return j;
}

double distortion_recovery_error_px(const Distortion& truth, const Distortion& estimate, int cols, int rows,
                                    int grid) {
  return distortion_recovery_error_px(truth, estimate, 0.0, 0.0, cols - 1.0, rows - 1.0, grid);
}

double distortion_recovery_error_px(const Distortion& truth, const Distortion& estimate, double c0, double r0,
                                    double c1, double r1, int grid) {
  double worst = 0;
  for (int a = 0; a < grid; ++a)
    for (int b = 0; b < grid; ++b) {
      const double c = c0 + (c1 - c0) * static_cast<double>(a) / (grid - 1);
      const double r = r0 + (r1 - r0) * static_cast<double>(b) / (grid - 1);
      const Vec2 q = truth.plate_mm(c, r);
      const Vec2 back = estimate.image_px(q, "recovery");
      worst = std::max(worst, (back - Vec2(c, r)).norm());
    }
  return worst;
}

PlateGridSpec default_plate_grid(const Distortion& model, int cols, int rows) {
  double lo_r = std::numeric_limits<double>::infinity(), hi_r = -lo_r, lo_s = lo_r, hi_s = -lo_r;
  auto add = [&](double c, double r) {
    const Vec2 p = model.plate_mm(c, r);
    lo_r = std::min(lo_r, p.x()), hi_r = std::max(hi_r, p.x()), lo_s = std::min(lo_s, p.y()),
    hi_s = std::max(hi_s, p.y());
  };
  for (int k = 0; k <= 64; ++k) {
    const double a = k / 64.0;
    add(a * (cols - 1), 0), add(a * (cols - 1), rows - 1), add(0, a * (rows - 1)),
        add(cols - 1, a * (rows - 1));
  }
  // The pitch: the plate distance of one pixel step at the image centre (mean of the two axes).
  const double cc = 0.5 * (cols - 1), rc = 0.5 * (rows - 1);
  const double pitch = 0.5 * ((model.plate_mm(cc + 0.5, rc) - model.plate_mm(cc - 0.5, rc)).norm() +
                              (model.plate_mm(cc, rc + 0.5) - model.plate_mm(cc, rc - 0.5)).norm());
  PlateGridSpec g;
  g.pitch_mm = pitch;
  g.r0_mm = lo_r, g.s0_mm = lo_s;
  g.cols = std::max(1, static_cast<int>(std::ceil((hi_r - lo_r) / pitch)));
  g.rows = std::max(1, static_cast<int>(std::ceil((hi_s - lo_s) / pitch)));
  return g;
}

Image correct_image(const Image& in, const Distortion& model, const PlateGridSpec& g,
                    const std::string& what) {
  if (!(g.pitch_mm > 0) || !std::isfinite(g.pitch_mm) || !std::isfinite(g.r0_mm) || !std::isfinite(g.s0_mm))
    fail(what, "the plate grid's origin and pitch must be finite, the pitch > 0");
  if (g.cols < 1 || g.rows < 1 || g.cols > 65536 || g.rows > 65536 ||
      static_cast<double>(g.cols) * g.rows > 4e8)
    fail(what, "the plate grid must have 1..65536 pixels per side (got " + std::to_string(g.cols) + " x " +
                   std::to_string(g.rows) + ")");
  cv::Mat map_c(g.rows, g.cols, CV_32F), map_r(g.rows, g.cols, CV_32F);
  cv::Mat inside(g.rows, g.cols, CV_64F);
  tbb::parallel_for(0, g.rows, [&](int r) {
    for (int c = 0; c < g.cols; ++c) {
      const Vec2 p(g.r0_mm + (c + 0.5) * g.pitch_mm, g.s0_mm + (r + 0.5) * g.pitch_mm);
      float mc = -1e6f, mr = -1e6f;
      bool ok = false;
      try {
        const Vec2 u = model.image_px(p, what);
        if (u.x() >= -0.5 && u.y() >= -0.5 && u.x() <= in.width - 0.5 && u.y() <= in.height - 0.5) {
          mc = static_cast<float>(u.x()), mr = static_cast<float>(u.y());
          ok = true;
        }
      } catch (const Error&) {  // beyond the invertible region: no image there
      }
      map_c.at<float>(r, c) = mc, map_r.at<float>(r, c) = mr;
      inside.at<double>(r, c) = ok ? 1.0 : 0.0;
    }
  });
  Image out(g.cols, g.rows);
  for (size_t k = 0; k < in.names.size(); ++k) {
    const cv::Mat src(in.height, in.width, CV_64F, const_cast<double*>(in.channels[k].data()));
    cv::Mat res;
    cv::remap(src, res, map_c, map_r, cv::INTER_LINEAR, cv::BORDER_REPLICATE);
    std::vector<double>& dst = out.add_channel(in.names[k]);
    for (int r = 0; r < g.rows; ++r)
      for (int c = 0; c < g.cols; ++c)
        dst[static_cast<size_t>(r) * g.cols + c] = inside.at<double>(r, c) > 0 ? res.at<double>(r, c) : 0.0;
  }
  std::vector<double>& ins = out.add_channel("inside");
  for (int r = 0; r < g.rows; ++r)
    for (int c = 0; c < g.cols; ++c) ins[static_cast<size_t>(r) * g.cols + c] = inside.at<double>(r, c);
  return out;
}

}  // namespace drrlab::calib
