# drrlab::reference: the golden producers (exact voxel caster, trilinear integrator and its
# fixed-step sampler, analytic phantom renderer), the Transgraph built from them (transgraph/),
# the Siddon test oracle (oracle/), and their registration as render methods (methods.cpp).
add_library(drrlab_reference
  exact_caster.cpp
  trilinear.cpp
  analytic.cpp
  methods.cpp
  transgraph/methods.cpp
  oracle/siddon.cpp
  transgraph/settings.cpp
  transgraph/layout.cpp
  transgraph/build.cpp
  transgraph/render.cpp
  transgraph/file.cpp
  transgraph/shards.cpp
  transgraph/fast_lookup.cpp
)
add_library(drrlab::reference ALIAS drrlab_reference)
target_link_libraries(drrlab_reference PUBLIC drrlab::core Imath::Imath PRIVATE drrlab::warnings)
# The exact caster's scalar and AVX-512 paths must perform the same IEEE operations:
# no fused multiply-add contraction (bit-identical pixels whichever path computes them).
set_source_files_properties(exact_caster.cpp PROPERTIES COMPILE_OPTIONS "-ffp-contract=off")
# Mesh phantoms (issue 15): closed triangle meshes, their files and built-in shapes (mesh/mesh.h),
# their exact chords with Embree as the broad phase (mesh/chords.h), and their compositing into
# every reference method (mesh/composite.h). Only with Embree.
if(DRRLAB_WITH_EMBREE)
  target_sources(drrlab_reference PRIVATE mesh/mesh.cpp mesh/chords.cpp mesh/composite.cpp)
  target_link_libraries(drrlab_reference PUBLIC embree)
  target_compile_definitions(drrlab_reference PUBLIC DRRLAB_WITH_EMBREE=1)
  # The exact hit test relies on every shared vertex mapping to the same bits in each triangle:
  # no fused multiply-add contraction (the explicit std::fma of the exact predicate stays).
  set_source_files_properties(mesh/chords.cpp PROPERTIES COMPILE_OPTIONS "-ffp-contract=off")
endif()
