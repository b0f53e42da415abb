#include "reference/methods.h"

#include <mutex>

#include "core/scene.h"
#include "reference/analytic.h"
#include "reference/exact_caster.h"
#include "reference/transgraph/transgraph.h"
#include "reference/trilinear.h"

namespace drrlab {

namespace {

void add_all(RendererRegistry& r) {
  using Input = MethodCapabilities::Input;
  r.add({"exact",
         "exact radiological path through the voxel grid (Amanatides-Woo / Siddon), float64",
         {Input::kVoxels, false, true, false, ""},
         "the exact caster integrates a piecewise-constant field whose pose derivative is a distribution "
         "(jumps at voxel faces), not an image; use \"trilinear\", \"sampled\" or \"analytic\"",
         [](const Scene&, const SceneData& d) { return std::make_unique<ExactCaster>(*d.mu); }});
  r.add({"analytic",
         "closed-form chords through an ellipsoid phantom, with exact pose derivatives",
         {Input::kAnalyticPhantom, true, true, false, ""},
         "",
         [](const Scene&, const SceneData& d) { return std::make_unique<AnalyticRenderer>(*d.phantom); }});
  r.add({"trilinear",
         "exact integral of the trilinear field per cell, with analytic pose derivatives",
         {Input::kVoxels, true, true, false, ""},
         "",
         [](const Scene&, const SceneData& d) { return std::make_unique<TrilinearIntegrator>(*d.mu); }});
  r.add({"sampled",
         "fixed-step sampling of the trilinear field (render.step_voxels), with derivatives",
         {Input::kVoxels, true, true, false, ""},
         "",
         [](const Scene& s, const SceneData& d) {
           return std::make_unique<FixedStepSampler>(*d.mu, s.render.step_voxels);
         }});
  r.add({"transgraph",
         "lookup in a precomputed Transgraph file (render.transgraph), float64 or float32",
         {Input::kVoxels, true, true, true, "transgraph"},
         "",
         [](const Scene& s, const SceneData& d) { return make_transgraph_renderer(s, *d.mu); }});
}

}  // namespace

void register_reference_methods(RendererRegistry& registry) {
  if (&registry != &RendererRegistry::global()) {
    add_all(registry);
    return;
  }
  static std::once_flag once;
  std::call_once(once, [&] { add_all(registry); });
}

}  // namespace drrlab
