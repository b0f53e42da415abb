#include "calib/targets.h"

#include <algorithm>
#include <cmath>
#include <functional>
#include <limits>
#include <random>

#include "core/error.h"
#include "core/opencv.h"
#include "core/phantom.h"
#include "core/renderer.h"
#include "core/renderer_registry.h"
#include "core/scene.h"
#include "core/strict_json.h"

namespace drrlab::calib {

namespace {

using registration::ClutterBox;
using registration::ClutterWire;

Mat4 rigid(const Mat3& R, const Vec3& t) {
  Mat4 T = Mat4::Identity();
  T.topLeftCorner<3, 3>() = R;
  T.topRightCorner<3, 1>() = t;
  return T;
}
Vec3 apply(const Mat4& T, const Vec3& p) { return T.topLeftCorner<3, 3>() * p + T.topRightCorner<3, 1>(); }

// A view of the point `center_q` from azimuth az (about z, 0: from -y) and elevation el (above the
// horizontal plane), the source `source_mm` from it, in the pinhole form; the principal point lies
// (2.5, -1.5) mm off the detector's centre.
PinholeSpec view(const std::string& name, const Vec3& center_q, double az_deg, double el_deg,
                 double source_mm, double f_mm, int cols, int rows, double spacing_mm) {
  const double az = az_deg * kDegToRad, el = el_deg * kDegToRad;
  const Vec3 to_source(std::sin(az) * std::cos(el), -std::cos(az) * std::cos(el), std::sin(el));
  const Vec3 source = center_q + source_mm * to_source;
  const Vec3 d = -to_source;  // S's Z: from the source towards the detector
  const Vec3 x = d.cross(Vec3::UnitZ()).normalized();
  const Vec3 y = d.cross(x);  // x, y, d right-handed; rows run downwards for a horizontal view
  Mat3 R;
  R << x, y, d;
  PinholeSpec s;
  s.name = name;
  s.f_mm = f_mm;
  s.cols = cols;
  s.rows = rows;
  s.du_mm = s.dv_mm = spacing_mm;
  s.r0_mm = 0.5 * (cols - 1) * spacing_mm + 2.5;
  s.s0_mm = 0.5 * (rows - 1) * spacing_mm - 1.5;
  s.T_w_s = rigid(R, source);
  return s;
}

// Uniform double in [0, 1) from the 53 high bits (std::uniform_real_distribution is not the same on
// every standard library; mt19937_64's sequence is).
double unit(std::mt19937_64& rng) { return static_cast<double>(rng() >> 11) * 0x1p-53; }

TargetDefinition plate77() {
  TargetDefinition t;
  t.kind = TargetKind::kPlate77;
  t.grid_cols = 11;
  t.grid_rows = 7;
  t.pitch_mm = Vec2(1.0 * kInchMm, 1.5 * kInchMm);
  t.empty_col = 1;
  t.empty_row = 1;
  t.ball_radius_mm = 0.125 * kInchMm;
  t.ball_mu_per_mm = kMuSteelPerMm;  // in air: the hole holds no plastic
  const double hole_radius = 0.15 * kInchMm, thickness = 0.375 * kInchMm;
  const double gravity_offset = hole_radius - t.ball_radius_mm;  // along +s
  ClutterBox panel;
  panel.center_w_mm = Vec3(0, 0, -0.5 * thickness);
  panel.size_mm = Vec3(11.25 * kInchMm, 10.5 * kInchMm, thickness);
  panel.mu_per_mm = kMuPolycarbonatePerMm;
  t.plastic.boxes.push_back(panel);
  for (int n = 0; n < t.grid_rows; ++n)
    for (int m = 0; m < t.grid_cols; ++m) {
      const Vec2 hole((m - 0.5 * (t.grid_cols - 1)) * t.pitch_mm.x(),
                      (n - 0.5 * (t.grid_rows - 1)) * t.pitch_mm.y());
      ClutterWire w;  // the drilled hole: a cylinder of missing plastic through the panel
      w.a_w_mm = Vec3(hole.x(), hole.y(), -thickness);
      w.b_w_mm = Vec3(hole.x(), hole.y(), 0.0);
      w.radius_mm = hole_radius;
      w.mu_per_mm = -kMuPolycarbonatePerMm;
      t.plastic.wires.push_back(w);
      if (m == t.empty_col && n == t.empty_row) continue;
      t.fiducials_q_mm.emplace_back(hole.x(), hole.y() + gravity_offset, -t.ball_radius_mm);
      t.ball_hole.emplace_back(m, n);
      t.plate_mm.emplace_back(hole.x(), hole.y() + gravity_offset);
    }
  return t;
}

TargetDefinition cube18() {
  TargetDefinition t;
  t.kind = TargetKind::kCube18;
  t.ball_radius_mm = 0.0625 * kInchMm;
  t.ball_mu_per_mm = kMuSteelPerMm - kMuPolycarbonatePerMm;  // it displaces the Lexan it sits in
  const double side = 9.0 * kInchMm, sheet = 0.375 * kInchMm, pitch = 3.625 * kInchMm;
  ClutterBox outer, inner;
  outer.size_mm = Vec3::Constant(side);
  outer.mu_per_mm = kMuPolycarbonatePerMm;
  inner.size_mm = Vec3::Constant(side - 2 * sheet);
  inner.mu_per_mm = -kMuPolycarbonatePerMm;
  t.plastic.boxes = {outer, inner};
  for (double z : {0.5 * side - 0.5 * sheet, -(0.5 * side - 0.5 * sheet)})
    for (int j = 0; j < 3; ++j)
      for (int i = 0; i < 3; ++i) t.fiducials_q_mm.emplace_back((i - 1) * pitch, (j - 1) * pitch, z);
  return t;
}

// The cooler: a 230 x 200 x 150 mm polyethylene shell of 3 mm walls, balls touching its outside.
TargetDefinition target58() {
  TargetDefinition t;
  t.kind = TargetKind::kTarget58;
  t.ball_radius_mm = 0.25 * kInchMm;
  t.ball_mu_per_mm = kMuSteelPerMm;
  const Vec3 half(115.0, 100.0, 75.0);
  const double wall = 3.0, R = t.ball_radius_mm;
  ClutterBox outer, inner;
  outer.size_mm = 2 * half;
  outer.mu_per_mm = kMuPolyethylenePerMm;
  inner.size_mm = 2 * half - Vec3::Constant(2 * wall);
  inner.mu_per_mm = -kMuPolyethylenePerMm;
  t.plastic.boxes = {outer, inner};
  // Faces: normal axis, sign, count (top 14, front 12, back 12, left 10, right 10 = 58).
  struct Face {
    int axis;
    double sign;
    int count;
  };
  const Face faces[] = {{2, 1, 14}, {1, -1, 12}, {1, 1, 12}, {0, -1, 10}, {0, 1, 10}};
  const std::vector<PinholeSpec> specs = default_imagers(TargetKind::kTarget58);
  std::vector<Imager> views;
  for (const auto& s : specs) views.push_back(to_imager(s, "target58 layout"));
  // Sequential random placement; when a ball cannot be placed the separation shrinks by 5 % and the
  // layout starts again (deterministic: the same sequence every time).
  const double margin = R + 8.0;
  for (double separation = 2.0;; separation *= 0.95) {
    DRRLAB_CHECK(separation > 1.2, "the target58 layout did not fit");
    std::mt19937_64 rng(58);
    t.fiducials_q_mm.clear();
    std::vector<std::vector<Vec2>> placed_px(views.size());
    std::vector<std::vector<double>> placed_diameter_px(views.size());
    bool complete = true;
    for (const Face& face : faces) {
      int placed = 0;
      for (int attempt = 0; placed < face.count && complete; ++attempt) {
        if (attempt > 20000) {
          complete = false;
          break;
        }
        Vec3 c;
        for (int k = 0; k < 3; ++k) c[k] = (2 * unit(rng) - 1) * (half[k] - margin);
        c[face.axis] = face.sign * (half[face.axis] + R);
        bool ok = true;
        for (const Vec3& other : t.fiducials_q_mm) ok = ok && (other - c).norm() >= 4 * R;
        std::vector<Vec2> px(views.size());
        std::vector<double> diameter(views.size());
        for (size_t v = 0; ok && v < views.size(); ++v) {
          const auto p = project_point(views[v], c, "target58 layout");
          const double dist = (c - views[v].source_w_mm).norm();
          diameter[v] = 2 * R * specs[v].f_mm / dist / specs[v].du_mm;
          ok = p && p->in_image;
          if (!ok) break;
          px[v] = p->image_px;
          const double edge = 1.5 * diameter[v];
          ok = px[v].x() > edge && px[v].y() > edge && px[v].x() < views[v].cols - 1 - edge &&
               px[v].y() < views[v].rows - 1 - edge;
          for (size_t k = 0; ok && k < placed_px[v].size(); ++k)
            ok = (placed_px[v][k] - px[v]).norm() >=
                 std::max(diameter[v], placed_diameter_px[v][k]) * separation;
        }
        if (!ok) continue;
        t.fiducials_q_mm.push_back(c);
        for (size_t v = 0; v < views.size(); ++v) {
          placed_px[v].push_back(px[v]);
          placed_diameter_px[v].push_back(diameter[v]);
        }
        ++placed;
      }
      if (!complete) break;
    }
    if (complete) break;
  }
  return t;
}

}  // namespace

TargetKind parse_target_kind(const std::string& name, const std::string& what) {
  if (name == "plate77") return TargetKind::kPlate77;
  if (name == "target58") return TargetKind::kTarget58;
  if (name == "cube18") return TargetKind::kCube18;
  fail(what, "unknown target \"" + name + "\" (known: plate77, target58, cube18)");
}

std::string to_string(TargetKind kind) {
  switch (kind) {
    case TargetKind::kPlate77:
      return "plate77";
    case TargetKind::kTarget58:
      return "target58";
    case TargetKind::kCube18:
      return "cube18";
  }
  return "?";
}

int TargetDefinition::ball_at(int m, int n) const {
  if (m < 0 || n < 0 || m >= grid_cols || n >= grid_rows) return -1;
  if (m == empty_col && n == empty_row) return -1;
  const int hole = n * grid_cols + m;
  const int empty = empty_row * grid_cols + empty_col;
  return hole > empty ? hole - 1 : hole;
}

TargetDefinition make_target(TargetKind kind) {
  switch (kind) {
    case TargetKind::kPlate77:
      return plate77();
    case TargetKind::kTarget58: {
      static const TargetDefinition layout = target58();  // the same for every call
      return layout;
    }
    case TargetKind::kCube18:
      return cube18();
  }
  fail("make_target", "unknown target kind");
}

std::vector<PinholeSpec> default_imagers(TargetKind kind, int cols, int rows, double spacing_mm) {
  auto pick = [](int v, int d) { return v > 0 ? v : d; };
  std::vector<PinholeSpec> out;
  switch (kind) {
    case TargetKind::kPlate77: {
      const int c = pick(cols, 1024), r = pick(rows, 1024);
      const double s = spacing_mm > 0 ? spacing_mm : 0.3;
      PinholeSpec p;
      p.name = "plate";
      p.f_mm = 1300.0;
      p.cols = c;
      p.rows = r;
      p.du_mm = p.dv_mm = s;
      p.r0_mm = 0.5 * (c - 1) * s + 2.5;
      p.s0_mm = 0.5 * (r - 1) * s - 1.5;
      out.push_back(p);  // W = S
      break;
    }
    case TargetKind::kTarget58: {
      const int c = pick(cols, 1024), r = pick(rows, 1024);
      const double s = spacing_mm > 0 ? spacing_mm : 0.5;
      out.push_back(view("a", Vec3::Zero(), -40.0, 25.0, 1000.0, 1300.0, c, r, s));
      out.push_back(view("b", Vec3::Zero(), 40.0, 25.0, 1000.0, 1300.0, c, r, s));
      break;
    }
    case TargetKind::kCube18: {
      const int c = pick(cols, 1280), r = pick(rows, 1280);
      const double s = spacing_mm > 0 ? spacing_mm : kInchMm / 72.0;
      out.push_back(view("film", Vec3::Zero(), 35.0, 45.0, 850.0, 40.0 * kInchMm, c, r, s));
      break;
    }
  }
  return out;
}

Imager to_imager(const PinholeSpec& s, const std::string& what) {
  Imager im =
      imager_from_pinhole(s.name, s.f_mm, s.r0_mm, s.s0_mm, s.cols, s.rows, s.du_mm, s.dv_mm, s.T_w_s, what);
  im.validate(what);
  return im;
}

nlohmann::json imager_json(const PinholeSpec& s, const std::optional<Distortion>& distortion) {
  nlohmann::json T = nlohmann::json::array();
  for (int r = 0; r < 4; ++r) T.push_back({s.T_w_s(r, 0), s.T_w_s(r, 1), s.T_w_s(r, 2), s.T_w_s(r, 3)});
  nlohmann::json j = {{"name", s.name},
                      {"pinhole",
                       {{"f", s.f_mm},
                        {"r0", s.r0_mm},
                        {"s0", s.s0_mm},
                        {"pixels", {s.cols, s.rows}},
                        {"spacing", {s.du_mm, s.dv_mm}}}},
                      {"T_w_s", T}};
  if (distortion) j["distortion"] = strict_json::distortion_to_json(*distortion);
  return j;
}

Mat4 plate_on_detector(const PinholeSpec& spec, const Vec2& offset_mm, double rotation_deg) {
  const Imager im = to_imager(spec, "plate_on_detector");
  const double a = rotation_deg * kDegToRad;
  const Vec3 x = std::cos(a) * im.u_w + std::sin(a) * im.v_w;
  const Vec3 y = -std::sin(a) * im.u_w + std::cos(a) * im.v_w;
  Mat3 R;
  R << x, y, x.cross(y);
  return rigid(R, im.center_w_mm + offset_mm.x() * im.u_w + offset_mm.y() * im.v_w);
}

std::optional<ProjectedPoint> project_point(const Imager& im, const Vec3& p_w, const std::string& what) {
  const Vec3 origin = im.distortion ? im.distortion->origin_w_mm
                                    : Vec3(im.center_w_mm - (0.5 * (im.cols - 1) * im.du_mm) * im.u_w -
                                           (0.5 * (im.rows - 1) * im.dv_mm) * im.v_w);
  const Vec3 n = im.u_w.cross(im.v_w);
  const Vec3 ray = p_w - im.source_w_mm;
  const double den = n.dot(ray);
  if (!(std::abs(den) > 1e-12 * ray.norm())) return std::nullopt;
  const double t = n.dot(origin - im.source_w_mm) / den;
  if (!(t > 0)) return std::nullopt;
  const Vec3 x = im.source_w_mm + t * ray - origin;
  ProjectedPoint out;
  out.detector_mm = Vec2(x.dot(im.u_w), x.dot(im.v_w));
  out.image_px = im.distortion ? im.distortion->image_px(out.detector_mm, what)
                               : Vec2(out.detector_mm.x() / im.du_mm, out.detector_mm.y() / im.dv_mm);
  out.in_image = out.image_px.x() >= -0.5 && out.image_px.y() >= -0.5 && out.image_px.x() <= im.cols - 0.5 &&
                 out.image_px.y() <= im.rows - 0.5;
  return out;
}

Imager window_imager(const Imager& im, int c0, int r0, int cols, int rows) {
  Imager sub = im;
  sub.cols = cols;
  sub.rows = rows;
  if (!im.distortion) {
    sub.center_w_mm = im.pixel_center_w(c0 + 0.5 * (cols - 1), r0 + 0.5 * (rows - 1));
    return sub;
  }
  // Pixel (c, r) of the window is pixel (c + c0, r + r0) of the image: eq. 6.4 about the shifted centre
  // is the same map shifted, and H takes the shift back (H' = H T(c0, r0)).
  Distortion& d = *sub.distortion;
  DRRLAB_CHECK(d.px_scale == 1 && d.px_offset == 0, "a window of a binned image");
  d.center_px -= Vec2(c0, r0);
  Mat3 T = Mat3::Identity();
  T(0, 2) = c0;
  T(1, 2) = r0;
  d.H = d.H * T;
  sub.center_w_mm = im.pixel_center_w(c0 + 0.5 * (cols - 1), r0 + 0.5 * (rows - 1));
  return sub;
}

std::vector<double> apply_imaging(const std::vector<double>& U, int cols, int rows,
                                  const ImagingSettings& settings, uint64_t seed) {
  settings.validate("imaging");
  DRRLAB_CHECK(U.size() == static_cast<size_t>(cols) * static_cast<size_t>(rows), "image size");
  cv::Mat I(rows, cols, CV_64F);
  for (int r = 0; r < rows; ++r)
    for (int c = 0; c < cols; ++c)
      I.at<double>(r, c) = settings.gain * std::exp(-U[static_cast<size_t>(r) * cols + c]);
  if (settings.blur_sigma_px > 0)
    cv::GaussianBlur(I, I, cv::Size(0, 0), settings.blur_sigma_px, settings.blur_sigma_px,
                     cv::BORDER_REPLICATE);
  if (settings.noise > 0) {
    cv::RNG rng(seed);
    cv::Mat noise(rows, cols, CV_64F);
    rng.fill(noise, cv::RNG::NORMAL, 0.0, settings.noise * settings.gain);
    I += noise;
  }
  return std::vector<double>(I.begin<double>(), I.end<double>());
}

void ImagingSettings::validate(const std::string& what) const {
  if (!(std::isfinite(gain) && gain > 0)) fail(what, "gain must be finite and > 0");
  if (!(std::isfinite(noise) && noise >= 0)) fail(what, "noise must be finite and >= 0");
  if (!(std::isfinite(blur_sigma_px) && blur_sigma_px >= 0 && blur_sigma_px <= 100))
    fail(what, "blur sigma must be finite, in [0, 100] px");
}

std::vector<Vec3> spurious_positions(const TargetDefinition& t, int count) {
  std::vector<Vec3> out;
  if (count <= 0) return out;
  if (t.kind == TargetKind::kPlate77) {
    const int cells_c = t.grid_cols - 1, cells_r = t.grid_rows - 1;
    for (int k = 0; k < count; ++k) {
      const int m = (3 + 4 * k) % cells_c, n = (2 + 3 * k) % cells_r;
      out.emplace_back((m + 0.5 - 0.5 * (t.grid_cols - 1)) * t.pitch_mm.x(),
                       (n + 0.5 - 0.5 * (t.grid_rows - 1)) * t.pitch_mm.y(),
                       -0.375 * kInchMm - t.ball_radius_mm);
    }
    return out;
  }
  // The top face: the points of a 5 mm grid farthest from every fiducial and every earlier choice.
  double top = -std::numeric_limits<double>::infinity();
  Vec3 lo = Vec3::Constant(std::numeric_limits<double>::infinity()), hi = -lo;
  for (const Vec3& f : t.fiducials_q_mm) {
    top = std::max(top, f.z());
    lo = lo.cwiseMin(f);
    hi = hi.cwiseMax(f);
  }
  std::vector<Vec3> taken = t.fiducials_q_mm;
  for (int k = 0; k < count; ++k) {
    Vec3 best = Vec3::Zero();
    double best_d = -1;
    for (double x = lo.x(); x <= hi.x(); x += 5.0)
      for (double y = lo.y(); y <= hi.y(); y += 5.0) {
        const Vec3 c(x, y, top);
        double d = std::numeric_limits<double>::infinity();
        for (const Vec3& f : taken) d = std::min(d, (f - c).norm());
        if (d > best_d) best_d = d, best = c;
      }
    out.push_back(best);
    taken.push_back(best);
  }
  return out;
}

std::vector<RenderedView> render_target(const TargetDefinition& target, const std::vector<Imager>& imagers,
                                        const Mat4& T_w_q, const ImagingSettings& settings,
                                        const TargetSceneChanges& changes) {
  settings.validate("render-target");
  const RenderMethod* method = RendererRegistry::global().find("analytic");
  if (!method)
    fail("render-target", "the \"analytic\" render method is not registered (known: " +
                              RendererRegistry::global().names_text() + ")");
  const int n_balls = static_cast<int>(target.fiducials_q_mm.size());
  for (int i : changes.removed)
    if (i < 0 || i >= n_balls)
      fail("render-target", "removed ball " + std::to_string(i) + " is not a ball of " +
                                to_string(target.kind) + " (0.." + std::to_string(n_balls - 1) + ")");
  // Everything is rendered in Q: the imagers are moved into it, the phantom and the plastic stay put.
  std::vector<Vec3> centres;
  for (int i = 0; i < n_balls; ++i)
    if (std::find(changes.removed.begin(), changes.removed.end(), i) == changes.removed.end())
      centres.push_back(target.fiducials_q_mm[static_cast<size_t>(i)]);
  for (const Vec3& c : changes.spurious_q_mm) centres.push_back(c);
  if (centres.empty()) fail("render-target", "every ball was removed");
  // One analytic phantom (and renderer) per ball, each rendered over its own window of the image: the
  // densities add, so overlapping windows stay exact, and a pixel costs only the balls near it.
  Scene scene;
  scene.file = "<" + to_string(target.kind) + ">";
  scene.render.method = "analytic";
  scene.volume.is_phantom = true;
  scene.volume.phantom_name = "ellipsoids";
  std::vector<SceneData> data(centres.size());
  std::vector<std::unique_ptr<Renderer>> renderers;
  for (size_t b = 0; b < centres.size(); ++b) {
    Ellipsoid e;
    e.center_mm = centres[b];
    e.semi_axes_mm = Vec3::Constant(target.ball_radius_mm);
    e.density_per_mm = target.ball_mu_per_mm;
    data[b].phantom = EllipsoidPhantom({e}, to_string(target.kind) + " ball " + std::to_string(b));
    renderers.push_back(method->make(scene, data[b]));
  }
  // The plastic: the boxes over the whole image, each cylinder (a hole) over its window.
  registration::Clutter boxes;
  boxes.boxes = target.plastic.boxes;
  boxes.ellipsoids = target.plastic.ellipsoids;

  const Mat4 T_q_w = T_w_q.inverse();
  const Mat3 R_q_w = T_q_w.topLeftCorner<3, 3>();
  std::vector<RenderedView> out;
  for (size_t v = 0; v < imagers.size(); ++v) {
    const Imager& im = imagers[v];
    Imager im_q = im;
    im_q.source_w_mm = apply(T_q_w, im.source_w_mm);
    im_q.center_w_mm = apply(T_q_w, im.center_w_mm);
    im_q.u_w = R_q_w * im.u_w;
    im_q.v_w = R_q_w * im.v_w;
    if (im_q.distortion) im_q.distortion->origin_w_mm = apply(T_q_w, im.distortion->origin_w_mm);
    RenderedView view;
    view.name = im.name;
    view.imager = im;
    view.U = registration::clutter_image(boxes, im_q);
    // A window: the bounding box of the projections of points (Q) grown by 30 % and 2 px, or the whole
    // image where a point does not project.
    struct Window {
      int c0 = 0, r0 = 0, c1 = -1, r1 = -1;
    };
    auto window_of = [&](const std::vector<Vec3>& pts_q) {
      Window w;
      double lo_c = 1e300, lo_r = 1e300, hi_c = -1e300, hi_r = -1e300;
      for (const Vec3& p : pts_q) {
        std::optional<ProjectedPoint> pp;
        try {
          pp = project_point(im_q, p, "window");
        } catch (const Error&) {
        }
        if (!pp) return Window{0, 0, im.cols - 1, im.rows - 1};
        lo_c = std::min(lo_c, pp->image_px.x()), hi_c = std::max(hi_c, pp->image_px.x());
        lo_r = std::min(lo_r, pp->image_px.y()), hi_r = std::max(hi_r, pp->image_px.y());
      }
      const double mc = 0.3 * (hi_c - lo_c) + 2, mr = 0.3 * (hi_r - lo_r) + 2;
      w.c0 = static_cast<int>(std::max(0.0, std::floor(lo_c - mc)));
      w.r0 = static_cast<int>(std::max(0.0, std::floor(lo_r - mr)));
      w.c1 = static_cast<int>(std::min(im.cols - 1.0, std::ceil(hi_c + mc)));
      w.r1 = static_cast<int>(std::min(im.rows - 1.0, std::ceil(hi_r + mr)));
      return w;
    };
    auto add_window = [&](const Window& w, const std::function<std::vector<double>(const Imager&)>& render) {
      if (w.c1 < w.c0 || w.r1 < w.r0) return;
      const Imager sub = window_imager(im_q, w.c0, w.r0, w.c1 - w.c0 + 1, w.r1 - w.r0 + 1);
      const std::vector<double> part = render(sub);
      for (int r = w.r0; r <= w.r1; ++r)
        for (int c = w.c0; c <= w.c1; ++c)
          view.U[static_cast<size_t>(r) * im.cols + c] +=
              part[static_cast<size_t>(r - w.r0) * sub.cols + (c - w.c0)];
    };
    for (size_t b = 0; b < centres.size(); ++b) {
      std::vector<Vec3> pts{centres[b]};
      for (int k = 0; k < 3; ++k)
        for (double sgn : {-1.0, 1.0})
          pts.push_back(centres[b] + sgn * target.ball_radius_mm * Vec3::Unit(k));
      add_window(window_of(pts), [&](const Imager& sub) {
        return renderers[b]->render(sub, Pose{}, RenderRequest{}).channel("U");
      });
    }
    for (const registration::ClutterWire& wire : target.plastic.wires) {
      const Vec3 axis = (wire.b_w_mm - wire.a_w_mm).normalized();
      const Vec3 e1 = axis.unitOrthogonal(), e2 = axis.cross(e1);
      std::vector<Vec3> pts;
      for (const Vec3& end : {wire.a_w_mm, wire.b_w_mm})
        for (double s1 : {-1.0, 1.0})
          for (double s2 : {-1.0, 1.0}) pts.push_back(end + wire.radius_mm * (s1 * e1 + s2 * e2));
      registration::Clutter one;
      one.wires = {wire};
      add_window(window_of(pts), [&](const Imager& sub) { return registration::clutter_image(one, sub); });
    }

    view.intensity = apply_imaging(view.U, im.cols, im.rows, settings, settings.seed + v);
    for (const Vec3& c : target.fiducials_q_mm)
      view.truth.push_back(project_point(im, apply(T_w_q, c), "render-target: " + im.name));
    for (const Vec3& c : changes.spurious_q_mm)
      view.spurious_truth.push_back(project_point(im, apply(T_w_q, c), "render-target: " + im.name));
    out.push_back(std::move(view));
  }
  return out;
}

}  // namespace drrlab::calib
