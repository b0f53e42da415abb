// drrlab: the registration loop (seed 2.3, eq. 2.31-2.32; ../shared/register-v1.md): measured views,
// the multi-view objective over a renderer, the multi-resolution pyramid, and the result.
//
// Parameters. The optimizer works on the six euler values of the start pose's rotation centre,
// x = [tx, ty, tz (mm), rx, ry, rz (deg)] (a quaternion start pose is converted with reparameterize and
// the result converted back, so the pose is returned in the start pose's parameterization and centre).
// Scaling (optimizer.h): 1 mm per translation unit, and per rotation unit the angle that moves a point
// at registration.rotation_radius_mm (default 50 mm, about the radius of the chapter-7 6 cm cube) by
// 1 mm, 57.3 / 50 = 1.15 deg: one unit of any parameter then displaces the anatomy by about 1 mm.
//
// Objective. With R views (imagers) of weights w_r and metrics M_r (metrics.h),
//     cost(x) = - sum_r w_r M_r(DRR_r(x), I_r) / sum_r w_r                     (in [-1, 1]),
// the negated weighted mean similarity (eq. 2.31-2.32 with weights). Its gradient is the weighted sum
// of the metrics' pose gradients through the derivative channels (eq. 2.33-2.40). Levenberg-Marquardt
// minimises 1/2 |r|^2 = 1 + cost over the metric's least-squares residuals (NC, GC) scaled by
// sqrt(w_r / sum w); its final cost is reported on the same scale.
//
// Pixels. Each view's metric runs over the pixels of its mask (registration.images.<imager>.mask and
// .roi) that the renderer marks valid: a renderer with a "valid" channel (the Transgraph) leaves out
// pixels it cannot serve, and the metric's measured sums are rebuilt when that set changes. A pose the
// renderer does not cover (Renderer::covers_pose: outside the Transgraph's range) cannot be evaluated:
// the optimizer sees an infeasible point (a line search shortens its step).
//
// Pyramid (registration.pyramid, default [2, 1]): binning factors, coarse first. At factor b each
// view's measured image is averaged over b x b blocks (the last incomplete row and column of blocks
// dropped) and its imager gets b-fold pixels centred on the blocks; each level starts where the one
// before ended. The DRR at a coarse level samples one ray per block centre.
//
// Work per evaluation. A render asks for derivative channels only when the optimizer asks for the
// gradient (or the Jacobian): a line-search trial that needs only the value renders U only (and
// render.precision "float32" then takes the Transgraph's float32 path).
#pragma once

#include <array>
#include <filesystem>
#include <memory>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>
#include <vector>

#include "core/renderer.h"
#include "core/scene.h"
#include "registration/metrics.h"
#include "registration/optimizer.h"

namespace drrlab::registration {

struct RegistrationImageSpec {
  std::string imager;
  std::filesystem::path path;  // resolved against the scene folder
  std::string channel = "U";
  double weight = 1.0;                    // addition: the view's weight w_r (> 0)
  std::filesystem::path mask;             // addition: an EXR whose "mask" channel != 0 marks pixels used
  std::optional<std::array<int, 4>> roi;  // addition: [col_lo, row_lo, col_hi, row_hi), pixels used
};

// The scene's "registration" section (../shared/register-v1.md, with the additions documented in the
// README and docs/registration.md), parsed strictly: errors "<file>: registration.<field>: <what>".
struct RegistrationSettings {
  std::vector<RegistrationImageSpec> images;  // one per imager, in the scene's imager order
  MetricOptions metric{MetricKind::kGC, 11};  // metric (default "gc": the study's best), window (11)
  OptimizerKind optimizer = OptimizerKind::kBFGS;
  int max_evaluations = 200;         // DRR renders per imager, all pyramid levels together
  std::vector<int> pyramid{2, 1};    // binning factors, coarse first, ending at 1
  double rotation_radius_mm = 50.0;  // the rotation scale (above)
  double simplex_step_mm = 2.0, simplex_step_deg = 2.0;  // Nelder-Mead's initial simplex
  double tolerance_mm = 0.01;  // convergence: a step below this (mm at the rotation radius)
  bool trace = false;          // per-iteration trace in the result
};
// need_images false (drrlab study, which simulates its measured images): registration.images may be absent.
RegistrationSettings parse_registration_settings(const Scene& scene, bool need_images = true);

// One imager's measured image and the pixels its metric uses.
struct MeasuredView {
  Imager imager;
  std::vector<double> measured;  // imager.cols x imager.rows, row 0 = the imager's first row
  std::vector<uint8_t> mask;     // empty (all pixels) or one byte per pixel
  double weight = 1.0;
  std::string what;  // the file, for messages
};

// Reads every registration.images entry: the EXR's part named after the imager (or its only part),
// the channel, the imager's pixel grid, finite pixels; the mask and roi. Errors name the file.
std::vector<MeasuredView> read_measured_views(const Scene& scene, const RegistrationSettings& settings);

// The view at binning factor b (above). b = 1 returns the view unchanged.
MeasuredView bin_view(const MeasuredView& view, int factor);

// The objective of one pyramid level over `renderer` (prepared once, reused for every pose).
class PoseObjective {
 public:
  // centre: the rotation centre of x. Throws drrlab::Error when a view's metric cannot be built
  // (a window larger than the image, a mask leaving nothing).
  PoseObjective(const Renderer& renderer, std::vector<MeasuredView> views, MetricOptions metric,
                const Vec3& center_w_mm);
  // cost(x) and, when gradient is non-null, d cost / dx (6 values, per mm and per degree). false when
  // the renderer does not cover the pose.
  bool cost(const double* x, double* cost, double* gradient);
  // The least-squares form (has_residuals(metric)); jacobian residual_count() x 6, row-major.
  int64_t residual_count() const;
  bool residuals(const double* x, double* r, double* jacobian);
  Pose pose(const double* x) const;
  int evaluations() const { return evaluations_; }                    // renders per view
  int gradient_evaluations() const { return gradient_evaluations_; }  // of them, with derivatives

 private:
  struct ViewState {
    MeasuredView view;
    std::vector<uint8_t> mask_in_use;  // the view's mask and the last valid set
    std::unique_ptr<Similarity> metric;
    Image drr;
  };
  bool render(ViewState& v, const Pose& pose, bool derivatives);
  const Renderer& renderer_;
  MetricOptions options_;
  Vec3 center_w_mm_;
  std::vector<ViewState> views_;
  double weight_sum_ = 0;
  int evaluations_ = 0, gradient_evaluations_ = 0;
  std::vector<double> gradient_;
};

struct LevelSummary {
  int binning = 1;
  OptimizerSummary summary;
};

struct RegistrationResult {
  Pose pose;  // in the start pose's parameterization and centre
  double final_cost = 0;
  int evaluations = 0, gradient_evaluations = 0;  // per view, all levels
  std::string termination;                        // the last level's
  double seconds = 0;
  std::vector<LevelSummary> levels;
  bool ok() const { return termination == "converged" || termination == "max_evaluations"; }
};

// Registers the views from `start` (the pyramid, then the optimizer at each level). Throws
// drrlab::Error when the renderer does not cover the start pose, or the optimizer needs derivatives
// or residuals that the method or metric cannot give (`method` names the render method for that).
RegistrationResult register_views(const Renderer& renderer, bool renderer_has_derivatives,
                                  const std::vector<MeasuredView>& views, const Pose& start,
                                  const RegistrationSettings& settings);

// The result file of ../shared/register-v1.md, with additions: metric, optimizer, levels, trace.
nlohmann::json result_json(const RegistrationResult& result, const RegistrationSettings& settings);

}  // namespace drrlab::registration
