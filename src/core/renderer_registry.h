// drrlab: the one table of render methods (render.method).
//
// Each method is one entry: its name, what it can give (its capabilities) and a factory that
// prepares it for a scene. The scene parser (core/scene.cpp) and the pipeline
// (pipeline/pipeline.cpp) both ask this table; nothing else lists method names. A module adds its
// methods in its own registration function (reference/methods.cpp: exact, trilinear, sampled,
// analytic; reference/transgraph/methods.cpp: transgraph; gl/methods.cpp: gl), which the application calls
// once at start (app/main.cpp; the tests' test_util.cpp). Adding a method edits only its own module.
#pragma once

#include <functional>
#include <memory>
#include <mutex>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>
#include <vector>

#include "core/phantom.h"
#include "core/renderer.h"
#include "core/volume.h"

namespace drrlab {

struct Scene;

// What a scene images, loaded once: a mu volume (file read and HU->mu applied, or a
// voxelised phantom) or an analytic phantom.
struct SceneData {
  std::optional<Volume> mu;
  std::optional<EllipsoidPhantom> phantom;
};

struct MethodCapabilities {
  enum class Input { kVoxels, kAnalyticPhantom };
  Input input = Input::kVoxels;  // what it renders: a voxel volume, or the phantom's closed form
  bool derivatives = false;      // dU/d(pose) channels (render.derivatives)
  bool path_length = true;       // channel L (and so attenuation.mu_air_per_mm); a file-based method may
                                 // still refuse it for a file built without it (the Transgraph)
  bool float32 = false;          // render.precision "float32"
  bool meshes = false;           // composites volume.meshes (reference/mesh/composite.h)
  // The render field naming a precomputed file the method reads ("transgraph": render.transgraph);
  // empty when it needs none.
  std::string needs_file_field;
};

struct RenderMethod {
  std::string name;
  std::string summary;  // one line, for --help and messages
  MethodCapabilities capabilities;
  // Why render.derivatives is refused (when !capabilities.derivatives), said to the user.
  std::string no_derivatives_reason;
  // Why volume.meshes is refused (when !capabilities.meshes), said to the user.
  std::string no_meshes_reason;
  std::function<std::unique_ptr<Renderer>(const Scene&, const SceneData&)> make;
  // The method's own settings object under render (render.<settings_field>, e.g. render.gl), checked
  // strictly by check_settings(value, file) when the scene is parsed and kept in
  // RenderSpec::method_settings; refused with every other method. Empty: the method has none.
  std::string settings_field;
  std::function<void(const nlohmann::json&, const std::string& file)> check_settings;
};

// Fails naming `file` (volume.meshes) when the scene has meshes and `method` does not composite them:
// when the scene is parsed and again when a renderer is made (a scene built in code is not parsed).
void require_mesh_support(const RenderMethod& method, bool has_meshes, const std::string& file);

class RendererRegistry {
 public:
  // The process's table (empty until the modules register their methods).
  static RendererRegistry& global();
  // Adds a method; a second method of the same name is an internal error.
  void add(RenderMethod method);
  // Runs a module's registration `add_methods(*this)` once per module name: the CLI and the tests
  // may both register a module.
  void add_module(const std::string& module, const std::function<void(RendererRegistry&)>& add_methods);
  const RenderMethod* find(const std::string& name) const;
  // The names in registration order, and as "a, b, c" for messages.
  std::vector<std::string> names() const;
  std::string names_text() const;

 private:
  std::vector<RenderMethod> methods_;
  std::vector<std::string> modules_;
  std::mutex mutex_;
};

}  // namespace drrlab
