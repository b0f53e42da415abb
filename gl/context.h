// drrlab: an offscreen OpenGL 3.3 core context (render.gl.context).
//
//   "osmesa"  Mesa's OSMesa (llvmpipe on the CPU): everywhere, CI included.
//   "egl"     EGL on a device (EGL_EXT_platform_device), the first hardware device when there is
//             one, else Mesa's software device (llvmpipe through EGL); no window system needed.
//   "auto"    EGL on a hardware device when one is present, else OSMesa.
// The renderer draws into its own framebuffer objects; the context's default framebuffer is never
// read. A context that cannot be created is a drrlab::Error saying which API failed and why.
#pragma once

#include <memory>
#include <string>

#include "gl/gl_api.h"

namespace drrlab::gl {

struct GlLimits {
  int max_texture_size = 0;       // GL_MAX_TEXTURE_SIZE (texture width and height)
  int max_array_layers = 0;       // GL_MAX_ARRAY_TEXTURE_LAYERS (slices per stack)
  int max_renderbuffer_size = 0;  // GL_MAX_RENDERBUFFER_SIZE (image size)
  int max_viewport[2] = {0, 0};   // GL_MAX_VIEWPORT_DIMS
};

class GlContext {
 public:
  // request: "osmesa", "egl" or "auto". Throws drrlab::Error "gl context (<api>): <why>".
  static std::unique_ptr<GlContext> create(const std::string& request);
  virtual ~GlContext() = default;
  // Binds the context to the calling thread; release() unbinds it (so another thread may bind it).
  virtual void make_current() = 0;
  virtual void release() = 0;
  const GlApi& api() const { return api_; }
  const GlLimits& limits() const { return limits_; }
  // "osmesa" or "egl".
  const std::string& kind() const { return kind_; }
  // e.g. "osmesa: llvmpipe (LLVM 15.0.6, 256 bits), OpenGL 4.5 (Core Profile) Mesa 22.3.6".
  const std::string& description() const { return description_; }
  // True on a hardware GPU (not llvmpipe or another software rasteriser).
  bool hardware() const { return hardware_; }

 protected:
  void finish_setup(const std::string& kind);  // loads limits and the description (context current)
  GlApi api_;
  GlLimits limits_;
  std::string kind_, description_;
  bool hardware_ = false;
};

}  // namespace drrlab::gl
