// drrlab: the one renderer interface.
//
// A renderer is prepared once for a scene (volume loaded, attenuation applied,
// tables built) and then renders any pose for any imager into exactly the channels
// asked for: nothing the request does not name is computed. The registry that maps
// render.method names to implementations lives in reference/renderers.h.
#pragma once

#include <atomic>
#include <cstdint>
#include <string>

#include "image.h"
#include "imaging_model.h"
#include "progress.h"

namespace drrlab {

struct RenderRequest {
  bool want_U = true;          // line integral of mu (log total attenuation, eq. 3.6)
  bool want_L = false;         // path length inside the volume / phantom support (mm)
  bool derivatives = false;    // dU/d(pose parameter) channels, "dU/d" + Pose::parameter_names()
  ProgressReporter* progress = nullptr;  // counts pixels; may be null
};

struct RenderStats {
  std::atomic<int64_t> rays{0};
  std::atomic<int64_t> voxel_steps{0};  // voxel visits of the traversal (0 for analytic)
};

class Renderer {
 public:
  virtual ~Renderer() = default;
  virtual std::string method() const = 0;
  // Channels appear in the order U, L (those requested).
  virtual Image render(const Imager& imager, const Pose& pose, const RenderRequest& request,
                       RenderStats* stats = nullptr) const = 0;
  // The same image, into `out`: renderers that override it reuse out's buffers when it already
  // holds the same channels (Image::reset), as a loop over many poses (registration,
  // benchmarks) wants. The default renders a new image and moves it in.
  virtual void render_into(const Imager& imager, const Pose& pose, const RenderRequest& request, Image& out,
                           RenderStats* stats = nullptr) const {
    out = render(imager, pose, request, stats);
  }
};

// Photon fluence of eq. 3.7, f = f0 (r0 / |p3 - p0|)^2 exp(-U), as channel "fluence".
void add_fluence_channel(Image& image, const Imager& imager, double f0, double r0_mm);

}  // namespace drrlab
