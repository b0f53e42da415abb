# drrlab::core: the imaging model and everything every renderer shares.
add_library(drrlab_core
  error.cpp
  atomic_file.cpp
  imaging_model.cpp
  volume.cpp
  volume_io.cpp
  image.cpp
  scene.cpp
  strict_json.cpp
  progress.cpp
  plot.cpp
  renderer.cpp
)
add_library(drrlab::core ALIAS drrlab_core)
target_include_directories(drrlab_core PUBLIC
  $<BUILD_INTERFACE:${PROJECT_SOURCE_DIR}>
  $<BUILD_INTERFACE:${PROJECT_BINARY_DIR}/generated>)
target_link_libraries(drrlab_core
  PUBLIC Eigen3::Eigen TBB::tbb nlohmann_json::nlohmann_json drrlab::fp
  PRIVATE OpenEXR::OpenEXR ${OpenCV_LIBS} ZLIB::ZLIB drrlab::warnings)
target_include_directories(drrlab_core PRIVATE ${OpenCV_INCLUDE_DIRS})
