#include "gl/context.h"

#include <EGL/egl.h>
#include <EGL/eglext.h>
#include <GL/osmesa.h>
#include <dlfcn.h>

#include <cstring>
#include <vector>

#include "core/error.h"

namespace drrlab::gl {

namespace {

// libOSMesa and libEGL are opened when a context is first asked for, not linked: they bring LLVM
// (libLLVM-15, ~100 MB), whose loading and relocation cost every drrlab process ~0.08 s and 50 MB,
// also those that never render with "gl".
void* open_library(const char* name, const char* api) {
  void* h = dlopen(name, RTLD_NOW | RTLD_LOCAL);
  if (!h) {
    const char* why = dlerror();
    throw Error(std::string("gl context (") + api + "): cannot load " + name + " (" + (why ? why : "?") +
                "); install it with bash cmake/install-deps.sh");
  }
  return h;
}

template <class F>
void symbol(void* lib, F*& out, const char* name, const char* api) {
  out = reinterpret_cast<F*>(dlsym(lib, name));
  if (!out) throw Error(std::string("gl context (") + api + "): " + name + " is missing from its library");
}

struct OsmesaLib {
  decltype(&::OSMesaCreateContextAttribs) CreateContextAttribs = nullptr;
  decltype(&::OSMesaDestroyContext) DestroyContext = nullptr;
  decltype(&::OSMesaMakeCurrent) MakeCurrent = nullptr;
  decltype(&::OSMesaGetCurrentContext) GetCurrentContext = nullptr;
  decltype(&::OSMesaGetProcAddress) GetProcAddress = nullptr;
};

const OsmesaLib& osm() {
  static const OsmesaLib lib = [] {
    void* h = open_library("libOSMesa.so.8", "osmesa");
    OsmesaLib l;
    symbol(h, l.CreateContextAttribs, "OSMesaCreateContextAttribs", "osmesa");
    symbol(h, l.DestroyContext, "OSMesaDestroyContext", "osmesa");
    symbol(h, l.MakeCurrent, "OSMesaMakeCurrent", "osmesa");
    symbol(h, l.GetCurrentContext, "OSMesaGetCurrentContext", "osmesa");
    symbol(h, l.GetProcAddress, "OSMesaGetProcAddress", "osmesa");
    return l;
  }();
  return lib;
}

struct EglLib {
  decltype(&::eglGetProcAddress) GetProcAddress = nullptr;
  decltype(&::eglInitialize) Initialize = nullptr;
  decltype(&::eglBindAPI) BindAPI = nullptr;
  decltype(&::eglChooseConfig) ChooseConfig = nullptr;
  decltype(&::eglCreateContext) CreateContext = nullptr;
  decltype(&::eglDestroyContext) DestroyContext = nullptr;
  decltype(&::eglMakeCurrent) MakeCurrent = nullptr;
  decltype(&::eglGetCurrentContext) GetCurrentContext = nullptr;
  decltype(&::eglGetError) GetError = nullptr;
};

const EglLib& egl() {
  static const EglLib lib = [] {
    void* h = open_library("libEGL.so.1", "egl");
    EglLib l;
    symbol(h, l.GetProcAddress, "eglGetProcAddress", "egl");
    symbol(h, l.Initialize, "eglInitialize", "egl");
    symbol(h, l.BindAPI, "eglBindAPI", "egl");
    symbol(h, l.ChooseConfig, "eglChooseConfig", "egl");
    symbol(h, l.CreateContext, "eglCreateContext", "egl");
    symbol(h, l.DestroyContext, "eglDestroyContext", "egl");
    symbol(h, l.MakeCurrent, "eglMakeCurrent", "egl");
    symbol(h, l.GetCurrentContext, "eglGetCurrentContext", "egl");
    symbol(h, l.GetError, "eglGetError", "egl");
    return l;
  }();
  return lib;
}

}  // namespace

void GlApi::load(const std::function<void*(const char*)>& get_proc, const std::string& what) {
#define DRRLAB_GL_LOAD(type, name)                     \
  name = reinterpret_cast<type>(get_proc("gl" #name)); \
  if (!name)                                           \
    throw Error("gl context (" + what +                \
                "): the OpenGL entry point gl" #name   \
                " is missing "                         \
                "(an OpenGL 3.3 core context is needed)");
  DRRLAB_GL_FUNCTIONS(DRRLAB_GL_LOAD)
#undef DRRLAB_GL_LOAD
}

void GlApi::check(const std::string& what) const {
  const GLenum e = GetError();
  for (int n = 0; n < 16 && GetError() != GL_NO_ERROR; ++n) {
  }  // drain the other flags, so that they are not blamed on a later call
  if (e != GL_NO_ERROR) {
    char hex[16];
    std::snprintf(hex, sizeof hex, "0x%04x", e);
    throw Error("gl: " + what + " failed (OpenGL error " + hex + ")");
  }
}

void GlContext::finish_setup(const std::string& kind) {
  kind_ = kind;
  api_.GetIntegerv(GL_MAX_TEXTURE_SIZE, &limits_.max_texture_size);
  api_.GetIntegerv(GL_MAX_ARRAY_TEXTURE_LAYERS, &limits_.max_array_layers);
  api_.GetIntegerv(GL_MAX_RENDERBUFFER_SIZE, &limits_.max_renderbuffer_size);
  api_.GetIntegerv(GL_MAX_VIEWPORT_DIMS, limits_.max_viewport);
  auto str = [&](GLenum e) {
    const GLubyte* s = api_.GetString(e);
    return s ? std::string(reinterpret_cast<const char*>(s)) : std::string("?");
  };
  const std::string renderer = str(GL_RENDERER);
  description_ = kind + ": " + renderer + ", OpenGL " + str(GL_VERSION);
  hardware_ = renderer.find("llvmpipe") == std::string::npos &&
              renderer.find("softpipe") == std::string::npos && renderer.find("swrast") == std::string::npos;
  api_.check("creating the context");
}

namespace {

class OsmesaContext final : public GlContext {
 public:
  OsmesaContext() {
    const int attribs[] = {OSMESA_FORMAT,
                           OSMESA_RGBA,
                           OSMESA_DEPTH_BITS,
                           0,
                           OSMESA_STENCIL_BITS,
                           0,
                           OSMESA_PROFILE,
                           OSMESA_CORE_PROFILE,
                           OSMESA_CONTEXT_MAJOR_VERSION,
                           3,
                           OSMESA_CONTEXT_MINOR_VERSION,
                           3,
                           0};
    ctx_ = osm().CreateContextAttribs(attribs, nullptr);
    if (!ctx_)
      throw Error("gl context (osmesa): OSMesaCreateContextAttribs found no OpenGL 3.3 core profile");
    make_current();
    api_.load([](const char* name) { return reinterpret_cast<void*>(osm().GetProcAddress(name)); }, "osmesa");
    finish_setup("osmesa");
  }
  ~OsmesaContext() override {
    if (!ctx_) return;
    if (osm().GetCurrentContext() == ctx_) osm().MakeCurrent(nullptr, nullptr, 0, 0, 0);
    osm().DestroyContext(ctx_);
  }
  void release() override {
    if (osm().GetCurrentContext() == ctx_) osm().MakeCurrent(nullptr, nullptr, 0, 0, 0);
  }
  void make_current() override {
    if (osm().GetCurrentContext() == ctx_) return;
    if (!osm().MakeCurrent(ctx_, buffer_, GL_UNSIGNED_BYTE, 1, 1))
      throw Error("gl context (osmesa): OSMesaMakeCurrent failed");
  }

 private:
  OSMesaContext ctx_ = nullptr;
  unsigned char buffer_[4] = {0, 0, 0, 0};  // the unused default framebuffer (1 x 1)
};

std::string egl_error_text() {
  char hex[16];
  std::snprintf(hex, sizeof hex, "0x%04x", egl().GetError());
  return std::string("EGL error ") + hex;
}

class EglContext final : public GlContext {
 public:
  // hardware_only: refuse software devices (the "auto" probe).
  explicit EglContext(bool hardware_only) {
    auto query_devices =
        reinterpret_cast<PFNEGLQUERYDEVICESEXTPROC>(egl().GetProcAddress("eglQueryDevicesEXT"));
    auto query_device_string =
        reinterpret_cast<PFNEGLQUERYDEVICESTRINGEXTPROC>(egl().GetProcAddress("eglQueryDeviceStringEXT"));
    auto platform_display =
        reinterpret_cast<PFNEGLGETPLATFORMDISPLAYEXTPROC>(egl().GetProcAddress("eglGetPlatformDisplayEXT"));
    if (!query_devices || !platform_display)
      throw Error("gl context (egl): EGL_EXT_device_enumeration / EGL_EXT_platform_device are not available");
    EGLDeviceEXT devices[16];
    EGLint count = 0;
    if (!query_devices(16, devices, &count) || count == 0)
      throw Error("gl context (egl): no EGL device (" + egl_error_text() + ")");
    // Hardware devices first (those not marked EGL_MESA_device_software).
    std::vector<EGLDeviceEXT> order, software;
    for (EGLint n = 0; n < count; ++n) {
      const char* ext = query_device_string ? query_device_string(devices[n], EGL_EXTENSIONS) : nullptr;
      const bool soft = ext && std::strstr(ext, "EGL_MESA_device_software");
      (soft ? software : order).push_back(devices[n]);
    }
    if (!hardware_only) order.insert(order.end(), software.begin(), software.end());
    if (order.empty()) throw Error("gl context (egl): no hardware EGL device");
    std::string why;
    for (EGLDeviceEXT device : order) {
      display_ = platform_display(EGL_PLATFORM_DEVICE_EXT, device, nullptr);
      EGLint major = 0, minor = 0;
      if (display_ == EGL_NO_DISPLAY || !egl().Initialize(display_, &major, &minor)) {
        why = "eglInitialize failed (" + egl_error_text() + ")";
        display_ = EGL_NO_DISPLAY;
        continue;
      }
      if (!egl().BindAPI(EGL_OPENGL_API)) {
        why = "egl().BindAPI(EGL_OPENGL_API) failed (" + egl_error_text() + ")";
        display_ = EGL_NO_DISPLAY;
        continue;
      }
      const EGLint config_attribs[] = {EGL_RENDERABLE_TYPE, EGL_OPENGL_BIT, EGL_NONE};
      EGLConfig config = nullptr;
      EGLint configs = 0;
      egl().ChooseConfig(display_, config_attribs, &config, 1, &configs);
      const EGLint context_attribs[] = {EGL_CONTEXT_MAJOR_VERSION,
                                        3,
                                        EGL_CONTEXT_MINOR_VERSION,
                                        3,
                                        EGL_CONTEXT_OPENGL_PROFILE_MASK,
                                        EGL_CONTEXT_OPENGL_CORE_PROFILE_BIT,
                                        EGL_NONE};
      context_ = egl().CreateContext(display_, configs > 0 ? config : EGL_NO_CONFIG_KHR, EGL_NO_CONTEXT,
                                     context_attribs);
      if (context_ == EGL_NO_CONTEXT) {
        why = "eglCreateContext (OpenGL 3.3 core) failed (" + egl_error_text() + ")";
        display_ = EGL_NO_DISPLAY;
        continue;
      }
      break;
    }
    if (context_ == EGL_NO_CONTEXT) throw Error("gl context (egl): " + why);
    try {
      make_current();
      api_.load([](const char* name) { return reinterpret_cast<void*>(egl().GetProcAddress(name)); }, "egl");
      finish_setup("egl");
    } catch (...) {
      destroy();
      throw;
    }
  }
  // The display is not terminated: eglGetPlatformDisplayEXT returns one display per device, shared
  // by every context on it, and eglTerminate is not reference-counted.
  ~EglContext() override { destroy(); }
  void release() override {
    if (egl().GetCurrentContext() == context_)
      egl().MakeCurrent(display_, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT);
  }
  void destroy() {
    if (display_ == EGL_NO_DISPLAY || context_ == EGL_NO_CONTEXT) return;
    release();
    egl().DestroyContext(display_, context_);
    context_ = EGL_NO_CONTEXT;
  }
  void make_current() override {
    if (egl().GetCurrentContext() == context_) return;
    if (!egl().MakeCurrent(display_, EGL_NO_SURFACE, EGL_NO_SURFACE, context_))
      throw Error("gl context (egl): eglMakeCurrent without a surface failed (" + egl_error_text() + ")");
  }

 private:
  EGLDisplay display_ = EGL_NO_DISPLAY;
  EGLContext context_ = EGL_NO_CONTEXT;
};

}  // namespace

std::unique_ptr<GlContext> GlContext::create(const std::string& request) {
  if (request == "osmesa") return std::make_unique<OsmesaContext>();
  if (request == "egl") return std::make_unique<EglContext>(false);
  if (request == "auto") {
    try {
      return std::make_unique<EglContext>(true);
    } catch (const Error&) {
      return std::make_unique<OsmesaContext>();
    }
  }
  throw Error("gl context: unknown kind \"" + request + "\" (known: auto, osmesa, egl)");
}

}  // namespace drrlab::gl
