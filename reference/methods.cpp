#include "reference/methods.h"

#include "core/scene.h"
#include "reference/analytic.h"
#include "reference/exact_caster.h"
#include "reference/trilinear.h"

namespace drrlab {

namespace {

// One method: its name, summary, capabilities, why derivatives are refused (if they are) and factory.
RenderMethod method(const char* name, const char* summary, MethodCapabilities caps,
                    const char* no_derivatives,
                    std::function<std::unique_ptr<Renderer>(const Scene&, const SceneData&)> make) {
  RenderMethod m;
  m.name = name;
  m.summary = summary;
  m.capabilities = std::move(caps);
  m.no_derivatives_reason = no_derivatives;
  m.make = std::move(make);
  return m;
}

void add_all(RendererRegistry& r) {
  using Input = MethodCapabilities::Input;
  MethodCapabilities voxels, voxels_d, phantom_d;
  voxels_d.derivatives = phantom_d.derivatives = true;
  phantom_d.input = Input::kAnalyticPhantom;
  r.add(method(
      "exact", "exact radiological path through the voxel grid (Amanatides-Woo / Siddon), float64", voxels,
      "the exact caster integrates a piecewise-constant field whose pose derivative is a distribution "
      "(jumps at voxel faces), not an image; use \"trilinear\", \"sampled\" or \"analytic\"",
      [](const Scene&, const SceneData& d) { return std::make_unique<ExactCaster>(*d.mu); }));
  r.add(method(
      "analytic", "closed-form chords through an ellipsoid phantom, with exact pose derivatives", phantom_d,
      "", [](const Scene&, const SceneData& d) { return std::make_unique<AnalyticRenderer>(*d.phantom); }));
  r.add(method(
      "trilinear", "exact integral of the trilinear field per cell, with analytic pose derivatives", voxels_d,
      "", [](const Scene&, const SceneData& d) { return std::make_unique<TrilinearIntegrator>(*d.mu); }));
  r.add(method("sampled", "fixed-step sampling of the trilinear field (render.step_voxels), with derivatives",
               voxels_d, "", [](const Scene& s, const SceneData& d) {
                 return std::make_unique<FixedStepSampler>(*d.mu, s.render.step_voxels);
               }));
}

}  // namespace

void register_reference_methods(RendererRegistry& registry) { registry.add_module("reference", add_all); }

}  // namespace drrlab
