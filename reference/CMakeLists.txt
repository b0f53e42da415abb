# drrlab::reference: the golden producers (exact voxel caster, analytic phantoms, ...).
add_library(drrlab_reference
  phantom.cpp
  exact_caster.cpp
  trilinear.cpp
  renderers.cpp
  analytic.cpp
  golden.cpp
  siddon.cpp
  transgraph.cpp
  transgraph_fast.cpp
)
add_library(drrlab::reference ALIAS drrlab_reference)
target_link_libraries(drrlab_reference PUBLIC drrlab::core PRIVATE drrlab::warnings)
# The exact caster's scalar and AVX-512 paths must perform the same IEEE operations:
# no fused multiply-add contraction (bit-identical pixels whichever path computes them).
set_source_files_properties(exact_caster.cpp PROPERTIES COMPILE_OPTIONS "-ffp-contract=off")
