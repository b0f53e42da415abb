# drrlab::gl: the OpenGL cross-check (render.method "gl"): 2D-texture slicing into a float32 or the
# seed's channel-distributed 8-bit accumulator, through OSMesa (llvmpipe) or EGL. Built by default;
# with DRRLAB_WITH_GL=OFF nothing here is built and "gl" is not registered.
if(NOT DRRLAB_WITH_GL)
  add_library(drrlab_gl INTERFACE)
  add_library(drrlab::gl ALIAS drrlab_gl)
  return()
endif()
find_package(PkgConfig REQUIRED)
pkg_check_modules(OSMESA REQUIRED IMPORTED_TARGET osmesa)
pkg_check_modules(EGL REQUIRED IMPORTED_TARGET egl)
add_library(drrlab_gl STATIC
  accumulator.cpp
  context.cpp
  gl_renderer.cpp
  methods.cpp
  settings.cpp
  slicing.cpp
)
add_library(drrlab::gl ALIAS drrlab_gl)
# libOSMesa and libEGL are opened at run time (gl/context.cpp), only their headers are used here: linked,
# they would load LLVM into every drrlab process.
target_link_libraries(drrlab_gl PUBLIC drrlab::core PRIVATE drrlab::warnings ${CMAKE_DL_LIBS} opencv_core opencv_imgproc)
target_include_directories(drrlab_gl PRIVATE ${OpenCV_INCLUDE_DIRS})
target_include_directories(drrlab_gl PRIVATE ${OSMESA_INCLUDE_DIRS} ${EGL_INCLUDE_DIRS})
target_include_directories(drrlab_gl PUBLIC ${PROJECT_SOURCE_DIR})
target_compile_definitions(drrlab_gl PUBLIC DRRLAB_WITH_GL=1)
