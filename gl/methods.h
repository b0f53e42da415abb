// drrlab: render.method "gl" (gl/gl_renderer.h) in the RendererRegistry, with its render.gl
// settings (gl/settings.h).
#pragma once

#include "core/renderer_registry.h"

namespace drrlab {

// Adds "gl" to `registry`. Idempotent (RendererRegistry::add_module).
void register_gl_methods(RendererRegistry& registry = RendererRegistry::global());

}  // namespace drrlab
