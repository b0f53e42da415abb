// drrlab: the scene pipeline: load what a scene images, make its renderer (by the
// RendererRegistry), render every pose for every imager and write the files.
#pragma once

#include <array>
#include <cstdint>
#include <memory>
#include <optional>

#include "core/phantom.h"
#include "core/renderer.h"
#include "core/renderer_registry.h"
#include "core/scene.h"
#include "core/volume.h"

namespace drrlab {

// Loads the scene's volume or phantom (only what its method needs).
SceneData load_scene_data(const Scene& scene);

EllipsoidPhantom make_phantom(const VolumeSpec& spec);

// The renderer for scene.render.method (from the RendererRegistry), prepared on `data` (which
// must outlive it). Requests the method cannot serve (derivatives, the air term) are refused
// with the method's reason.
std::unique_ptr<Renderer> make_renderer(const Scene& scene, const SceneData& data);

// The request a scene asks for (U computed also when only fluence is asked).
RenderRequest request_for(const Scene& scene);

}  // namespace drrlab

namespace drrlab {

// Seed eq. 3.3: U += mu_air (|p3 - p0| - L) per pixel (pixels with valid = 0 stay 0), from the image's U
// and L channels; removes L afterwards when drop_L. render_scene applies it for
// attenuation.mu_air_per_mm != 0 with every method that gives L (exact, trilinear, sampled, analytic, and
// transgraph files built with transgraph.path_length).
void add_air_attenuation(Image& image, const Imager& imager, double mu_air_per_mm, bool drop_L);

struct SceneRenderReport {
  std::vector<std::filesystem::path> written;  // EXR files (then previews)
  double prepare_seconds = 0, render_seconds = 0;
  // Images rendered (poses x imagers) and the wall time of the render-and-write loop (writing overlaps
  // rendering), for images per second.
  int64_t images = 0;
  double loop_seconds = 0;
  int64_t rays = 0, voxel_steps = 0;
  // Pixels whose fixed-point accumulator reached its ceiling (RenderStats::saturated_pixels): their
  // values may be clipped. Each EXR part with any names its count in drrlab.saturated_pixels.
  int64_t saturated_pixels = 0;
};

// The whole `drrlab drr` pipeline: load, prepare, render every pose for every imager,
// write one EXR per pose (one part per imager, scene/pose/version attributes; or, with
// output.per_pose false, one multi-part file of parts "<imager>_<pose>") and the optional PNG
// preview, each file atomically, compressed by output.compression. The files of up to 3 poses are
// written while the next pose renders (a writer each; a file's bytes depend only on its pose, so they are
// those of a serial run). `output` overrides
// scene.output_path. Writability of the output folder is checked before any rendering. shard = {I, N} with N
// > 0 renders only the poses [P I / N, P (I + 1) / N) of the P poses (the split of `transgraph build
// --shard`), each into the file the whole run would write (a_0007.exr): the shards' files together are the
// single run's, byte for byte. Needs output.per_pose.
SceneRenderReport render_scene(const Scene& scene, const std::filesystem::path& output = {},
                               bool progress = true, std::array<int32_t, 2> shard = {0, 0});

}  // namespace drrlab
