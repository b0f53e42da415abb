// drrlab: the Transgraph's render method ("transgraph": a lookup in render.transgraph), registered
// in the RendererRegistry (core/renderer_registry.h) after the golden producers'.
#pragma once

#include "core/renderer_registry.h"

namespace drrlab {

// Adds "transgraph" to `registry` (the process's table by default). Idempotent (add_module).
void register_transgraph_methods(RendererRegistry& registry = RendererRegistry::global());

}  // namespace drrlab
