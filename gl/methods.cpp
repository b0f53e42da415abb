#include "gl/methods.h"

#include "core/scene.h"
#include "gl/gl_renderer.h"

namespace drrlab {

namespace {

void add_all(RendererRegistry& r) {
  RenderMethod m;
  m.name = "gl";
  m.summary =
      "OpenGL 2D-texture slicing (OSMesa or EGL): float32 or the seed's channel-distributed 8-bit "
      "accumulator (render.gl), derivatives by central differences";
  m.capabilities.input = MethodCapabilities::Input::kVoxels;
  m.capabilities.derivatives = true;
  m.capabilities.path_length = true;
  m.no_meshes_reason =
      "the GL accumulator slices voxel textures and does not rasterise meshes; render volume.meshes with "
      "\"exact\", \"trilinear\", \"sampled\" or \"analytic\" (whose images it is checked against)";
  m.settings_field = "gl";
  m.check_settings = [](const nlohmann::json& j, const std::string& file) { gl::parse_gl_settings(j, file); };
  m.make = [](const Scene& scene, const SceneData& data) -> std::unique_ptr<Renderer> {
    const gl::GlSettings settings =
        scene.render.method_settings.is_null()
            ? gl::GlSettings{}
            : gl::parse_gl_settings(scene.render.method_settings, scene.file.string());
    return std::make_unique<gl::GlRenderer>(*data.mu, settings);
  };
  r.add(std::move(m));
}

}  // namespace

void register_gl_methods(RendererRegistry& registry) { registry.add_module("gl", add_all); }

}  // namespace drrlab
