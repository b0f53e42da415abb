#include "reference/transgraph/methods.h"

#include "core/scene.h"
#include "reference/transgraph/transgraph.h"

namespace drrlab {

namespace {

void add_all(RendererRegistry& r) {
  RenderMethod m;
  m.name = "transgraph";
  m.summary = "lookup in a precomputed Transgraph file (render.transgraph), float64 or float32";
  m.capabilities.derivatives = true;
  m.capabilities.float32 = true;
  m.capabilities.needs_file_field = "transgraph";
  m.no_meshes_reason =
      "a Transgraph holds the line integrals of the CT it was built from, and a mesh is not in it; render "
      "volume.meshes with \"exact\", \"trilinear\", \"sampled\" or \"analytic\"";
  m.make = [](const Scene& s, const SceneData& d) { return make_transgraph_renderer(s, *d.mu); };
  r.add(std::move(m));
}

}  // namespace

void register_transgraph_methods(RendererRegistry& registry) { registry.add_module("transgraph", add_all); }

}  // namespace drrlab
