cmake_minimum_required(VERSION 3.25)
project(drrlab VERSION 0.1.0 LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

option(DRRLAB_WITH_GL "Build the OpenGL (OSMesa/EGL) cross-check renderer in gl/" ON)
option(DRRLAB_WITH_EMBREE "Build Embree mesh phantoms" ON)
option(DRRLAB_BUILD_TESTS "Build the GoogleTest suite" ON)
set(DRRLAB_DATA_DIR "${CMAKE_CURRENT_SOURCE_DIR}/../shared/data" CACHE PATH
    "Folder holding the real CT scans used by data tests and benchmarks")

include(cmake/Dependencies.cmake)
# Executables record only the shared libraries they use: a test that never calls the registration
# metrics does not load OpenCV (each library costs every process start).
add_link_options(LINKER:--as-needed)
include(cmake/Warnings.cmake)

# Generated version header (written into every EXR and golden manifest).
configure_file(cmake/version.h.in ${CMAKE_CURRENT_BINARY_DIR}/generated/drrlab/version.h @ONLY)

add_subdirectory(src)
add_subdirectory(reference)
add_subdirectory(gl)
add_subdirectory(calib)
add_subdirectory(src/app)

if(DRRLAB_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()
