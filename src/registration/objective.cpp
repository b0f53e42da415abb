#include "registration/objective.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <set>

#include "core/error.h"
#include "core/image.h"
#include "core/strict_json.h"
#include "registration/imaging_chain.h"

namespace drrlab::registration {

using nlohmann::json;
using namespace strict_json;

namespace {

// The part of a measured EXR for `imager`: the one named after it, else the file's only part; null if none.
const ExrPart* part_for(const std::vector<ExrPart>& parts, const std::string& imager) {
  for (const ExrPart& p : parts)
    if (p.name == imager) return &p;
  return parts.size() == 1 ? &parts[0] : nullptr;
}

double positive(const json& v, const std::string& file, const std::string& path) {
  const double x = number(v, file, path);
  if (!(x > 0)) fail(file + ": " + path, "must be > 0, got " + std::to_string(x));
  return x;
}

// The registration parameters x: the euler values at the start pose's centre.
Pose euler_pose(const double* x, const Vec3& center_w_mm) {
  Pose p;
  p.parameterization = PoseParameterization::Euler;
  p.values.assign(x, x + 6);
  p.center_w_mm = center_w_mm;
  return p;
}

}  // namespace

RegistrationSettings parse_registration_settings(const Scene& scene, bool need_images) {
  const std::string file = scene.file.string();
  if (!scene.json.contains("registration"))
    fail(file, "registration: missing required section (../shared/register-v1.md)");
  Fields f(scene.json.at("registration"), "registration", file);
  RegistrationSettings s;
  static const json kNone = json::object();
  const json* images_ptr = need_images ? &f.required("images") : f.optional("images");
  const json& images = images_ptr ? *images_ptr : kNone;
  if (images_ptr && (!images.is_object() || images.empty()))
    f.error_at("images", "must be an object with one entry per imager name");
  for (const auto& [name, entry] : images.items()) {
    const std::string path = "registration.images." + name;
    if (std::none_of(scene.imagers.begin(), scene.imagers.end(),
                     [&](const Imager& im) { return im.name == name; }))
      fail(file + ": " + path, "no imager of this name in the scene");
    Fields e(entry, path, file);
    RegistrationImageSpec spec;
    spec.imager = name;
    spec.path = resolve_scene_path(scene.file, string(e.required("path"), file, path + ".path"));
    if (const json* c = e.optional("channel")) spec.channel = string(*c, file, path + ".channel");
    if (const json* w = e.optional("weight")) spec.weight = positive(*w, file, path + ".weight");
    if (const json* m = e.optional("mask"))
      spec.mask = resolve_scene_path(scene.file, string(*m, file, path + ".mask"));
    if (const json* r = e.optional("roi")) {
      const auto v = numbers(*r, file, path + ".roi", 4);
      std::array<int, 4> roi{};
      for (int k = 0; k < 4; ++k) {
        if (v[k] != std::floor(v[k]) || v[k] < 0 || v[k] > 65536)
          fail(file + ": " + path + ".roi", "must be 4 pixel indices [col_lo, row_lo, col_hi, row_hi]");
        roi[k] = static_cast<int>(v[k]);
      }
      if (roi[2] <= roi[0] || roi[3] <= roi[1])
        fail(file + ": " + path + ".roi", "is empty (col_hi <= col_lo or row_hi <= row_lo)");
      spec.roi = roi;
    }
    e.finish();
    s.images.push_back(spec);
  }
  for (const Imager& im : scene.imagers)
    if (images_ptr && !images.contains(im.name))
      f.error_at("images", "no measured image for imager \"" + im.name + "\" (every imager needs one)");
  // In the scene's imager order.
  std::vector<RegistrationImageSpec> ordered;
  for (const Imager& im : scene.imagers)
    for (const auto& spec : s.images)
      if (spec.imager == im.name) ordered.push_back(spec);
  s.images = ordered;
  if (const json* m = f.optional("metric"))
    s.metric.kind = parse_metric(string(*m, file, "registration.metric"), file + ": registration.metric");
  if (const json* w = f.optional("window")) {
    s.metric.window = static_cast<int>(integer(*w, file, "registration.window", 3, 65535));
    if (s.metric.window % 2 == 0) f.error_at("window", "must be odd, got " + std::to_string(s.metric.window));
  }
  if (const json* o = f.optional("optimizer"))
    s.optimizer =
        parse_optimizer(string(*o, file, "registration.optimizer"), file + ": registration.optimizer");
  if (const json* m = f.optional("max_evaluations"))
    s.max_evaluations = static_cast<int>(integer(*m, file, "registration.max_evaluations", 1, 1000000));
  if (const json* p = f.optional("pyramid")) {
    if (!p->is_array() || p->empty()) f.error_at("pyramid", "must be a non-empty array of binning factors");
    s.pyramid.clear();
    for (size_t k = 0; k < p->size(); ++k) {
      const int b =
          static_cast<int>(integer((*p)[k], file, "registration.pyramid[" + std::to_string(k) + "]", 1, 64));
      if (!s.pyramid.empty() && b >= s.pyramid.back())
        f.error_at("pyramid", "binning factors must decrease (coarse first), got " + std::to_string(b) +
                                  " after " + std::to_string(s.pyramid.back()));
      s.pyramid.push_back(b);
    }
    if (s.pyramid.back() != 1) f.error_at("pyramid", "must end with 1 (the full-resolution images)");
  }
  if (const json* r = f.optional("rotation_radius_mm"))
    s.rotation_radius_mm = positive(*r, file, "registration.rotation_radius_mm");
  if (const json* r = f.optional("simplex_step_mm"))
    s.simplex_step_mm = positive(*r, file, "registration.simplex_step_mm");
  if (const json* r = f.optional("simplex_step_deg"))
    s.simplex_step_deg = positive(*r, file, "registration.simplex_step_deg");
  if (const json* r = f.optional("tolerance_mm"))
    s.tolerance_mm = positive(*r, file, "registration.tolerance_mm");
  if (const json* t = f.optional("trace")) s.trace = boolean(*t, file, "registration.trace");
  f.finish();
  if (uses_residuals(s.optimizer) && !has_residuals(s.metric.kind))
    fail(file + ": registration.optimizer",
         "levenberg-marquardt needs a metric with a least-squares form (nc or gc), not " +
             to_string(s.metric.kind));
  return s;
}

std::vector<MeasuredView> read_measured_views(const Scene& scene, const RegistrationSettings& settings) {
  std::vector<MeasuredView> views;
  for (const RegistrationImageSpec& spec : settings.images) {
    const Imager& imager = *std::find_if(scene.imagers.begin(), scene.imagers.end(),
                                         [&](const Imager& im) { return im.name == spec.imager; });
    const std::string what = spec.path.string();
    if (!std::filesystem::is_regular_file(spec.path))
      fail(what, "measured image of imager \"" + spec.imager + "\" not found (registration.images." +
                     spec.imager + ".path)");
    const std::vector<ExrPart> parts = read_exr(spec.path);
    const ExrPart* part = part_for(parts, spec.imager);
    if (!part)
      fail(what, "has " + std::to_string(parts.size()) + " parts and none named \"" + spec.imager + "\"");
    const std::vector<double>* channel = part->image.find(spec.channel);
    if (!channel)
      fail(what, "has no channel \"" + spec.channel + "\" (registration.images." + spec.imager + ".channel)");
    if (part->image.width != imager.cols || part->image.height != imager.rows)
      fail(what, "is " + std::to_string(part->image.width) + " x " + std::to_string(part->image.height) +
                     " pixels, imager \"" + spec.imager + "\" has " + std::to_string(imager.cols) + " x " +
                     std::to_string(imager.rows));
    for (size_t p = 0; p < channel->size(); ++p)
      if (!std::isfinite((*channel)[p]))
        fail(what, "channel \"" + spec.channel + "\" has a non-finite pixel at (" +
                       std::to_string(p % imager.cols) + ", " + std::to_string(p / imager.cols) + ")");
    MeasuredView v;
    v.imager = imager;
    v.measured = *channel;
    v.weight = spec.weight;
    v.what = what;
    const size_t n = v.measured.size();
    if (!spec.mask.empty()) {
      const std::string mwhat = spec.mask.string();
      if (!std::filesystem::is_regular_file(spec.mask))
        fail(mwhat, "mask not found (registration.images." + spec.imager + ".mask)");
      const std::vector<ExrPart> mparts = read_exr(spec.mask);
      const ExrPart* mp = part_for(mparts, spec.imager);
      const std::vector<double>* m = mp ? mp->image.find("mask") : nullptr;
      if (!m) fail(mwhat, "has no channel \"mask\" for imager \"" + spec.imager + "\"");
      if (mp->image.width != imager.cols || mp->image.height != imager.rows)
        fail(mwhat, "the mask's size differs from imager \"" + spec.imager + "\"'s");
      v.mask.assign(n, 0);
      for (size_t p = 0; p < n; ++p) v.mask[p] = std::isfinite((*m)[p]) && (*m)[p] != 0;
    }
    if (spec.roi) {
      const auto& roi = *spec.roi;
      if (roi[2] > imager.cols || roi[3] > imager.rows)
        fail(scene.file.string() + ": registration.images." + spec.imager + ".roi",
             "reaches outside the " + std::to_string(imager.cols) + " x " + std::to_string(imager.rows) +
                 " image");
      if (v.mask.empty()) v.mask.assign(n, 1);
      for (int r = 0; r < imager.rows; ++r)
        for (int c = 0; c < imager.cols; ++c)
          if (c < roi[0] || c >= roi[2] || r < roi[1] || r >= roi[3])
            v.mask[static_cast<size_t>(r) * imager.cols + c] = 0;
    }
    views.push_back(std::move(v));
  }
  return views;
}

MeasuredView bin_view(const MeasuredView& view, int b) {
  if (b == 1) return view;
  const Imager& im = view.imager;
  const int nc = im.cols / b, nr = im.rows / b;
  if (nc < 1 || nr < 1)
    fail(view.what, "registration.pyramid: binning " + std::to_string(b) + " leaves no pixel of the " +
                        std::to_string(im.cols) + " x " + std::to_string(im.rows) + " image");
  MeasuredView out;
  out.what = view.what;
  out.weight = view.weight;
  out.imager = im;
  out.imager.cols = nc, out.imager.rows = nr;
  out.imager.du_mm = im.du_mm * b, out.imager.dv_mm = im.dv_mm * b;
  // The block (C, R) covers pixels [bC, bC + b) x [bR, bR + b); its centre, in the original grid, is at
  // column b C + (b - 1) / 2; the new grid's centre column (nc - 1) / 2 is at (b nc - 1) / 2, which is
  // (b nc - cols) / 2 pixels from the old centre (cols - 1) / 2 (0 when b divides cols).
  out.imager.center_w_mm = im.center_w_mm + (0.5 * (b * nc - im.cols) * im.du_mm) * im.u_w +
                           (0.5 * (b * nr - im.rows) * im.dv_mm) * im.v_w;
  // A distorted imager keeps its model, seen through the b-fold pixels (Distortion::binned).
  if (im.distortion) out.imager.distortion = im.distortion->binned(b);
  out.measured.assign(static_cast<size_t>(nc) * nr, 0.0);
  if (!view.mask.empty()) out.mask.assign(out.measured.size(), 1);
  const double inv = 1.0 / (static_cast<double>(b) * b);
  for (int R = 0; R < nr; ++R)
    for (int C = 0; C < nc; ++C) {
      double s = 0;
      bool all = true;
      for (int r = R * b; r < R * b + b; ++r)
        for (int c = C * b; c < C * b + b; ++c) {
          const size_t p = static_cast<size_t>(r) * im.cols + c;
          s += view.measured[p];
          if (!view.mask.empty()) all = all && view.mask[p];
        }
      const size_t q = static_cast<size_t>(R) * nc + C;
      out.measured[q] = s * inv;
      if (!view.mask.empty()) out.mask[q] = all;  // a block is used only when all its pixels are
    }
  return out;
}

PoseObjective::PoseObjective(const Renderer& renderer, std::vector<MeasuredView> views, MetricOptions metric,
                             const Vec3& center_w_mm)
    : renderer_(renderer), options_(metric), center_w_mm_(center_w_mm) {
  for (MeasuredView& v : views) {
    ViewState s;
    s.mask_in_use = v.mask;
    s.metric =
        std::make_unique<Similarity>(options_, v.measured, v.imager.cols, v.imager.rows, v.mask, v.what);
    weight_sum_ += v.weight;
    s.view = std::move(v);
    views_.push_back(std::move(s));
  }
}

Pose PoseObjective::pose(const double* x) const { return euler_pose(x, center_w_mm_); }

bool PoseObjective::render(ViewState& v, const Pose& pose, bool derivatives) {
  RenderRequest request;
  request.derivatives = derivatives;
  renderer_.render_into(v.view.imager, pose, request, v.drr);
  // The pixels the metric may use: the view's mask and the renderer's valid set.
  if (const std::vector<double>* valid = v.drr.find("valid")) {
    const size_t n = valid->size();
    bool all_valid = true;
    for (size_t p = 0; p < n && all_valid; ++p) all_valid = (*valid)[p] != 0;
    std::vector<uint8_t> mask;
    if (!all_valid || !v.view.mask.empty()) {
      mask.assign(n, 1);
      for (size_t p = 0; p < n; ++p) mask[p] = (*valid)[p] != 0 && (v.view.mask.empty() || v.view.mask[p]);
    }
    if (mask != v.mask_in_use) {
      try {
        v.metric = std::make_unique<Similarity>(options_, v.view.measured, v.view.imager.cols,
                                                v.view.imager.rows, mask, v.view.what);
      } catch (const Error&) {
        return false;  // the valid pixels leave no window: the pose cannot be evaluated
      }
      v.mask_in_use = std::move(mask);
    }
  }
  return true;
}

bool PoseObjective::cost(const double* x, double* cost, double* gradient) {
  const Pose p = pose(x);
  if (!renderer_.covers_pose(p)) return false;
  ++evaluations_;
  if (gradient) ++gradient_evaluations_;
  double value = 0;
  if (gradient) std::fill(gradient, gradient + 6, 0.0);
  for (ViewState& v : views_) {
    if (!render(v, p, gradient != nullptr)) return false;
    const double w = v.view.weight / weight_sum_;
    if (gradient) {
      std::vector<const std::vector<double>*> d;
      for (const std::string& name : p.parameter_names()) d.push_back(&v.drr.channel("dU/d" + name));
      value += w * v.metric->evaluate(v.drr.channel("U"), d, &gradient_);
      for (int k = 0; k < 6; ++k) gradient[k] -= w * gradient_[k];
    } else {
      value += w * v.metric->evaluate(v.drr.channel("U"));
    }
  }
  *cost = -value;
  return std::isfinite(*cost);
}

int64_t PoseObjective::residual_count() const {
  int64_t m = 0;
  for (const ViewState& v : views_) m += v.metric->residual_count();
  return m;
}

bool PoseObjective::residuals(const double* x, double* r, double* jacobian) {
  const Pose p = pose(x);
  if (!renderer_.covers_pose(p)) return false;
  const int64_t before = residual_count();
  ++evaluations_;
  if (jacobian) ++gradient_evaluations_;
  for (ViewState& v : views_)
    if (!render(v, p, jacobian != nullptr)) return false;
  if (residual_count() != before) return false;  // the valid set changed the residual count: not comparable
  int64_t offset = 0;
  for (ViewState& v : views_) {
    std::vector<const std::vector<double>*> d;
    if (jacobian)
      for (const std::string& name : p.parameter_names()) d.push_back(&v.drr.channel("dU/d" + name));
    v.metric->residuals(v.drr.channel("U"), d, std::sqrt(v.view.weight / weight_sum_), r + offset,
                        jacobian ? jacobian + offset * 6 : nullptr);
    offset += v.metric->residual_count();
  }
  return true;
}

RegistrationResult register_views(const Renderer& renderer, bool renderer_has_derivatives,
                                  const std::vector<MeasuredView>& views, const Pose& start,
                                  const RegistrationSettings& settings) {
  const auto t0 = std::chrono::steady_clock::now();
  std::string why;
  if (!renderer.covers_pose(start, &why)) fail("poses[0]", "the start pose cannot be rendered: " + why);
  if (uses_gradient(settings.optimizer) && !renderer_has_derivatives)
    fail("registration.optimizer",
         to_string(settings.optimizer) + " needs derivative channels, which render.method \"" +
             renderer.method() + "\" cannot give: use nelder-mead, or a method with derivatives");
  const Pose start_euler = reparameterize(start, PoseParameterization::Euler, start.center_w_mm);
  std::vector<double> x = start_euler.values;
  const double deg_per_unit = 1.0 / (settings.rotation_radius_mm * kDegToRad);  // 1 mm at the radius
  Problem problem;
  problem.n = 6;
  problem.scale = {1, 1, 1, deg_per_unit, deg_per_unit, deg_per_unit};
  problem.initial_step = {settings.simplex_step_mm,  settings.simplex_step_mm,  settings.simplex_step_mm,
                          settings.simplex_step_deg, settings.simplex_step_deg, settings.simplex_step_deg};
  RegistrationResult result;
  int budget = settings.max_evaluations;
  for (size_t level = 0; level < settings.pyramid.size(); ++level) {
    const int b = settings.pyramid[level];
    std::vector<MeasuredView> binned;
    for (const MeasuredView& v : views) binned.push_back(bin_view(v, b));
    PoseObjective objective(renderer, std::move(binned), settings.metric, start.center_w_mm);
    Problem p = problem;
    p.cost = [&](const double* xx, double* c, double* g) { return objective.cost(xx, c, g); };
    if (uses_residuals(settings.optimizer)) {
      p.residual_count = static_cast<int>(objective.residual_count());
      p.residuals = [&](const double* xx, double* r, double* J) { return objective.residuals(xx, r, J); };
    }
    OptimizerOptions options;
    options.kind = settings.optimizer;
    const bool last = level + 1 == settings.pyramid.size();
    // Coarse levels get half of what is left; the full-resolution level the rest.
    options.max_evaluations = last ? budget : std::max(1, budget / 2);
    // Coarse levels stop at a coarser step (b times the tolerance).
    options.step_tolerance = settings.tolerance_mm * b;
    options.trace = settings.trace;
    OptimizerSummary s = minimize(p, x, options);
    if (uses_residuals(settings.optimizer)) s.final_cost -= 1.0;  // 1/2 |r|^2 = 1 + cost
    budget -= objective.evaluations();
    result.evaluations += objective.evaluations();
    result.gradient_evaluations += objective.gradient_evaluations();
    if (s.ok() || !s.x.empty()) x = s.x.empty() ? x : s.x;
    result.final_cost = s.final_cost;
    result.termination = s.termination;
    result.levels.push_back({b, s});
    if (!s.ok() || budget <= 0) {
      if (!last && s.ok()) result.termination = "max_evaluations";
      break;
    }
  }
  Pose out = euler_pose(x.data(), start.center_w_mm);
  result.pose = start.parameterization == PoseParameterization::Euler
                    ? out
                    : reparameterize(out, start.parameterization, start.center_w_mm);
  result.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return result;
}

json result_json(const RegistrationResult& result, const RegistrationSettings& settings) {
  const Mat4 T = result.pose.T_ct_w().matrix();
  json Tj = json::array();
  for (int r = 0; r < 4; ++r) Tj.push_back({T(r, 0), T(r, 1), T(r, 2), T(r, 3)});
  json j{{"pose", pose_to_json(result.pose)},
         {"T_ct_w", Tj},
         {"final_cost", result.final_cost},
         {"evaluations", result.evaluations},
         {"gradient_evaluations", result.gradient_evaluations},
         {"termination", result.termination},
         {"seconds", result.seconds},
         {"metric", to_string(settings.metric.kind)},
         {"optimizer", to_string(settings.optimizer)}};
  json levels = json::array();
  for (const LevelSummary& l : result.levels) {
    json lj{{"binning", l.binning},
            {"evaluations", l.summary.evaluations},
            {"gradient_evaluations", l.summary.gradient_evaluations},
            {"iterations", l.summary.iterations},
            {"final_cost", l.summary.final_cost},
            {"termination", l.summary.termination},
            {"detail", l.summary.detail},
            {"seconds", l.summary.seconds}};
    if (settings.trace) {
      json trace = json::array();
      for (const IterationRecord& it : l.summary.trace)
        trace.push_back({{"iteration", it.iteration},
                         {"cost", it.cost},
                         {"evaluations", it.evaluations},
                         {"gradient_evaluations", it.gradient_evaluations},
                         {"values", it.x}});
      lj["trace"] = trace;
    }
    levels.push_back(lj);
  }
  j["levels"] = levels;
  return j;
}

}  // namespace drrlab::registration
