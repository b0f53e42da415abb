#include "core/renderer_registry.h"

#include <algorithm>

#include "core/error.h"

namespace drrlab {

RendererRegistry& RendererRegistry::global() {
  static RendererRegistry registry;
  return registry;
}

void RendererRegistry::add(RenderMethod method) {
  DRRLAB_CHECK(!method.name.empty() && method.make, "a render method needs a name and a factory");
  DRRLAB_CHECK(find(method.name) == nullptr, "render method \"" + method.name + "\" registered twice");
  methods_.push_back(std::move(method));
}

void RendererRegistry::add_module(const std::string& module,
                                  const std::function<void(RendererRegistry&)>& add_methods) {
  const std::lock_guard<std::mutex> lock(mutex_);
  for (const auto& m : modules_)
    if (m == module) return;
  modules_.push_back(module);
  add_methods(*this);
}

const RenderMethod* RendererRegistry::find(const std::string& name) const {
  for (const auto& m : methods_)
    if (m.name == name) return &m;
  return nullptr;
}

std::vector<std::string> RendererRegistry::names() const {
  std::vector<std::string> out;
  for (const auto& m : methods_) out.push_back(m.name);
  return out;
}

std::string RendererRegistry::names_text() const {
  std::string out;
  for (const auto& m : methods_) out += (out.empty() ? "" : ", ") + m.name;
  return out;
}

void require_mesh_support(const RenderMethod& method, bool has_meshes, const std::string& file) {
  if (has_meshes && !method.capabilities.meshes)
    fail(file, "volume.meshes: method \"" + method.name +
                   "\" does not composite meshes: " + method.no_meshes_reason);
}

}  // namespace drrlab
