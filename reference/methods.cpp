#include "reference/methods.h"

#include "core/scene.h"
#include "reference/analytic.h"
#include "reference/exact_caster.h"
#include "reference/trilinear.h"
#if DRRLAB_WITH_EMBREE
#include "reference/mesh/composite.h"
#endif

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
  m.no_meshes_reason = "this build has no Embree (configure with -DDRRLAB_WITH_EMBREE=ON)";
  return m;
}

#if DRRLAB_WITH_EMBREE
constexpr bool kWithEmbree = true;
#else
constexpr bool kWithEmbree = false;
#endif

// The base renderer of a voxel method (null for meshes alone) with the scene's meshes composited
// (reference/mesh/composite.h); `lo`/`hi` its support box in voxel index beyond the first and last centre.
template <class Make>
std::unique_ptr<Renderer> voxel_method(const Scene& scene, const SceneData& d, double lo, double hi,
                                       Make make) {
  std::unique_ptr<Renderer> base;
  if (d.mu) base = make(*d.mu);
#if DRRLAB_WITH_EMBREE
  SupportFunction support;
  if (d.mu) support = voxel_box_support(*d.mu, lo, hi);
  return with_meshes(scene, std::move(base), std::move(support));
#else
  (void)scene, (void)lo, (void)hi;
  return base;
#endif
}

std::unique_ptr<Renderer> analytic_method(const Scene& scene, const SceneData& d) {
  std::unique_ptr<Renderer> base;
  if (d.phantom) base = std::make_unique<AnalyticRenderer>(*d.phantom);
#if DRRLAB_WITH_EMBREE
  SupportFunction support;
  if (d.phantom)
    support = [&phantom = *d.phantom](const Vec3& a, const Vec3& b, Intervals& out) {
      out = phantom.support_intervals(a, b);
    };
  return with_meshes(scene, std::move(base), std::move(support));
#else
  (void)scene;
  return base;
#endif
}

void add_all(RendererRegistry& r) {
  using Input = MethodCapabilities::Input;
  MethodCapabilities voxels, voxels_d, phantom_d;
  voxels_d.derivatives = phantom_d.derivatives = true;
  phantom_d.input = Input::kAnalyticPhantom;
  // Every reference method composites volume.meshes when the build has Embree.
  voxels.meshes = voxels_d.meshes = phantom_d.meshes = kWithEmbree;
  r.add(method(
      "exact", "exact radiological path through the voxel grid (Amanatides-Woo / Siddon), float64", voxels,
      "the exact caster integrates a piecewise-constant field whose pose derivative is a distribution "
      "(jumps at voxel faces), not an image; use \"trilinear\", \"sampled\" or \"analytic\"",
      [](const Scene& s, const SceneData& d) {
        return voxel_method(s, d, -0.5, 0.5,
                            [](const Volume& mu) { return std::make_unique<ExactCaster>(mu); });
      }));
  r.add(method("analytic", "closed-form chords through an ellipsoid phantom, with exact pose derivatives",
               phantom_d, "", analytic_method));
  r.add(method("trilinear", "exact integral of the trilinear field per cell, with analytic pose derivatives",
               voxels_d, "", [](const Scene& s, const SceneData& d) {
                 return voxel_method(s, d, -1.0, 1.0, [](const Volume& mu) {
                   return std::make_unique<TrilinearIntegrator>(mu);
                 });
               }));
  r.add(method("sampled", "fixed-step sampling of the trilinear field (render.step_voxels), with derivatives",
               voxels_d, "", [](const Scene& s, const SceneData& d) {
                 return voxel_method(s, d, -1.0, 1.0, [&s](const Volume& mu) {
                   return std::make_unique<FixedStepSampler>(mu, s.render.step_voxels);
                 });
               }));
}

}  // namespace

void register_reference_methods(RendererRegistry& registry) { registry.add_module("reference", add_all); }

}  // namespace drrlab
