# drrlab::core, from src/: the imaging model and everything every renderer shares (src/core/),
# and the scene pipeline over the renderer registry (src/pipeline/). The CLI (src/app/) is the
# drrlab executable, built from src/app/CMakeLists.txt.
add_library(drrlab_core
  core/error.cpp
  core/atomic_file.cpp
  core/imaging_model.cpp
  core/volume.cpp
  core/volume_io/byte_io.cpp
  core/volume_io/nifti.cpp
  core/volume_io/metaimage.cpp
  core/volume_io/nrrd.cpp
  core/volume_io/volume_io.cpp
  core/image.cpp
  core/scene.cpp
  core/strict_json.cpp
  core/progress.cpp
  core/renderer.cpp
  core/renderer_registry.cpp
  core/phantom.cpp
  core/png.cpp
  core/gradient_check.cpp
  pipeline/pipeline.cpp
  pipeline/golden.cpp
  registration/metrics.cpp
  registration/optimizer.cpp
  registration/imaging_chain.cpp
  registration/objective.cpp
)
add_library(drrlab::core ALIAS drrlab_core)
# Includes name their module: "core/volume.h", "pipeline/pipeline.h" (root src/), and
# "reference/exact_caster.h", "tests/test_util.h" (root: the project).
target_include_directories(drrlab_core PUBLIC
  $<BUILD_INTERFACE:${PROJECT_SOURCE_DIR}/src>
  $<BUILD_INTERFACE:${PROJECT_SOURCE_DIR}>
  $<BUILD_INTERFACE:${PROJECT_BINARY_DIR}/generated>)
target_link_libraries(drrlab_core
  PUBLIC Eigen3::Eigen TBB::tbb nlohmann_json::nlohmann_json drrlab::fp
  PRIVATE OpenEXR::OpenEXR PNG::PNG ZLIB::ZLIB drrlab::warnings opencv_core opencv_imgproc Ceres::ceres
          NLopt::nlopt)
# The registration metrics' box filters (src/registration/) use OpenCV's imgproc.
target_include_directories(drrlab_core PRIVATE ${OpenCV_INCLUDE_DIRS})
