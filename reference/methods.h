// drrlab: the render methods of drrlab::reference, registered in the RendererRegistry
// (core/renderer_registry.h): exact, analytic, trilinear and sampled. The Transgraph, a layer
// above, registers its own (reference/transgraph/methods.h).
#pragma once

#include "core/renderer_registry.h"

namespace drrlab {

// Adds this module's methods to `registry` (the process's table by default). Idempotent
// (RendererRegistry::add_module): the CLI and the tests may both call it.
void register_reference_methods(RendererRegistry& registry = RendererRegistry::global());

}  // namespace drrlab
