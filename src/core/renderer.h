// drrlab: the one renderer interface.
//
// A renderer is prepared once for a scene (volume loaded, attenuation applied,
// tables built) and then renders any pose for any imager into exactly the channels
// asked for: nothing the request does not name is computed. The registry that maps
// render.method names to implementations lives in pipeline/pipeline.h.
#pragma once

#include <tbb/blocked_range2d.h>
#include <tbb/parallel_for.h>

#include <atomic>
#include <cstdint>
#include <string>
#include <vector>

#include "core/image.h"
#include "core/imaging_model.h"
#include "core/progress.h"

namespace drrlab {

struct RenderRequest {
  bool want_U = true;                    // line integral of mu (log total attenuation, eq. 3.6)
  bool want_L = false;                   // path length inside the volume / phantom support (mm)
  bool derivatives = false;              // dU/d(pose parameter) channels, "dU/d" + Pose::parameter_names()
  ProgressReporter* progress = nullptr;  // counts pixels; may be null
};

struct RenderStats {
  std::atomic<int64_t> rays{0};
  std::atomic<int64_t> voxel_steps{0};  // voxel visits of the traversal (0 for analytic)
  // Pixels whose fixed-point accumulator reached its ceiling, so that their value may be clipped
  // (the GL method's 8-bit accumulators; 0 elsewhere). Reported, never silent.
  std::atomic<int64_t> saturated_pixels{0};
  // Rays whose hit sequence with a mesh was odd or inconsistent (reference/mesh/chords.h), summed over
  // the meshes; the renderer warns, naming the mesh. 0 without meshes.
  std::atomic<int64_t> flagged_mesh_rays{0};
};

class Renderer {
 public:
  virtual ~Renderer() = default;
  virtual std::string method() const = 0;
  // Renders into `out`, reusing its buffers when it already holds the same channels at the same
  // size (Image::reset), as a loop over many poses (registration, benchmarks) wants: fresh ones
  // cost a page fault per 4 KiB. Channels in the order of render_channel_names (those requested).
  virtual void render_into(const Imager& imager, const Pose& pose, const RenderRequest& request, Image& out,
                           RenderStats* stats = nullptr) const = 0;
  // Whether the renderer can serve `pose` at all: a precomputed table (the Transgraph) covers only the
  // pose range it was built for. When it cannot, `why` (if non-null) says so in one line. Poses it
  // covers may still have invalid pixels (channel "valid").
  virtual bool covers_pose(const Pose& pose, std::string* why = nullptr) const {
    (void)pose, (void)why;
    return true;
  }
  // The same, into a new image.
  Image render(const Imager& imager, const Pose& pose, const RenderRequest& request,
               RenderStats* stats = nullptr) const {
    Image image;
    render_into(imager, pose, request, image, stats);
    return image;
  }
};

// The channels a request asks for, in their order: U, L, then dU/d<parameter> of the pose.
inline std::vector<std::string> render_channel_names(const RenderRequest& request, const Pose& pose) {
  std::vector<std::string> names;
  if (request.want_U) names.push_back("U");
  if (request.want_L) names.push_back("L");
  if (request.derivatives)
    for (const std::string& p : pose.parameter_names()) names.push_back("dU/d" + p);
  return names;
}

// The renderers' parallel loop: tiles of (at most about) row_grain x col_grain pixels over TBB, 8 x 64
// unless a renderer asks otherwise. Each pixel is computed by the renderer alone (no shared
// accumulator), so images do not depend on the tiling or the thread count. body(rows, cols) renders
// one tile (tbb::blocked_range<int> each) and returns its voxel steps (0 where not counted); the
// tile's pixels are then added to stats and the progress bar.
template <class Body>
void for_each_tile(int rows, int cols, const RenderRequest& request, RenderStats* stats, const Body& body,
                   int row_grain = 8, int col_grain = 64) {
  tbb::parallel_for(tbb::blocked_range2d<int>(0, rows, row_grain, 0, cols, col_grain),
                    [&](const tbb::blocked_range2d<int>& tile) {
                      const int64_t steps = body(tile.rows(), tile.cols());
                      const int64_t pixels =
                          static_cast<int64_t>(tile.rows().size()) * static_cast<int64_t>(tile.cols().size());
                      if (stats) {
                        stats->rays += pixels;
                        stats->voxel_steps += steps;
                      }
                      if (request.progress) request.progress->add(pixels);
                    });
}

// Photon fluence of eq. 3.7, f = f0 (r0 / |p3 - p0|)^2 exp(-U), as channel "fluence".
void add_fluence_channel(Image& image, const Imager& imager, double f0, double r0_mm);

}  // namespace drrlab
