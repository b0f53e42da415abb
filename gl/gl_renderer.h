// drrlab: render.method "gl", the OpenGL cross-check. DRRs by 2D-texture slicing (seed ch. 4) into
// a float32 framebuffer or the seed's channel-distributed 8-bit accumulator (ch. 5), verified
// against the golden references (docs/gl.md has the error figures).
//
// Preparation: three texture stacks (GL_TEXTURE_2D_ARRAY, one per index axis, gl/slicing.h), in the
//   format of the accumulator: R32F mu (float32), R8 mu codes (8-bit, after-interpolation) or RGBA8
//   channel-distributed codes (8-bit, before-interpolation). Every texture has a zero border
//   (GL_CLAMP_TO_BORDER), so bilinear filtering is the zero-padded trilinear field on each plane.
// 8-bit codes: code = round(255 min(mu, mu_max) / mu_max), mu_max = render.gl.mu_max_per_mm or the
//   volume's largest mu; voxels above mu_max are counted (clamped_voxels) and reported.
// Rendering a view: the CPU computes the per-pixel stack, path-length factor and chord
//   (slice_geometry); each stack is drawn as one instanced draw of its planes (a triangle strip per
//   plane) inside the scissor box of its pixels, and fragments of pixels belonging to another stack
//   are discarded (a per-pixel R8UI stack texture). The fragment shader samples the plane at the
//   pixel's ray: linear (bilinear in the plane, linear between the two slices around an
//   intermediate plane) or nearest.
//   float32: additive blending of mu into an R32F framebuffer; U = mm_per_index / s * sum.
//   8-bit: additive blending of the split code into an RGBA8 framebuffer (each channel saturating),
//     with carry passes at the scheme's limits (BitScheme::carry_before, counting the planes of the
//     stack): glCopyTexSubImage2D into a snapshot texture, a pass with GL_FUNC_REVERSE_SUBTRACT that
//     removes the high bits of G and B, and a pass with GL_FUNC_ADD that adds them to the channel
//     above. The shaders work on the 8-bit values (every colour they output is an exact multiple of
//     1/255). Recovery on readback: U = mm_per_index / s * (w_R R + w_G G + w_B B) / codes_per_mu.
//     Pixels whose R reached 255 are counted as saturated (RenderStats::saturated_pixels).
// Derivatives (render.derivatives): central differences of U over the pose parameters, seed 4.4.1
//   (there forward differences), with the steps of render.gl.derivative_step: 2 renders per
//   parameter.
// Channel L: the chord through the support box (-1, n)^3, computed on the CPU (as "trilinear").
// Thread safety: one GL context per renderer, bound to the calling thread for each call under a
//   mutex and released at its end; calls from several threads are serialised.
#pragma once

#include <cstdint>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "core/renderer.h"
#include "core/volume.h"
#include "gl/accumulator.h"
#include "gl/context.h"
#include "gl/settings.h"
#include "gl/slicing.h"

namespace drrlab::gl {

// What one view left in the framebuffer, before recovery (for tests of the accumulator).
struct RawRender {
  SliceGeometry geometry;
  std::vector<float> sum;  // float32: the sum of mu samples per pixel
  std::vector<Rgb8> rgb;   // 8-bit: the accumulator state per pixel
  int64_t carries = 0;     // carry passes run
  int64_t planes = 0;      // planes drawn
};

class GlRenderer : public Renderer {
 public:
  // Creates the context, uploads the stacks and compiles the shaders. Throws drrlab::Error naming the
  // limit when the volume does not fit this context's textures.
  GlRenderer(const Volume& mu, GlSettings settings);
  ~GlRenderer() override;
  std::string method() const override { return "gl"; }
  void render_into(const Imager& imager, const Pose& pose, const RenderRequest& request, Image& out,
                   RenderStats* stats = nullptr) const override;

  // One view's framebuffer, unrecovered.
  RawRender render_raw(const Imager& imager, const Pose& pose) const;
  // U from a raw render (the recovery above).
  std::vector<double> recover_U(const RawRender& raw) const;

  const GlSettings& settings() const { return settings_; }
  const GlContext& context() const { return *context_; }
  double codes_per_mu() const { return codes_per_mu_; }  // 8-bit: codes per 1/mm
  double mu_max_per_mm() const { return mu_max_; }
  int64_t clamped_voxels() const { return clamped_voxels_; }
  const BitScheme* scheme() const { return scheme_; }
  // The code of each voxel (8-bit accumulators; empty for float32), x fastest.
  const std::vector<uint8_t>& codes() const { return codes_; }

 private:
  struct Gpu;
  // Throws naming the imager and the limit when it exceeds this context's framebuffer size.
  void check_size(const Imager& imager) const;
  GlSettings settings_;
  std::array<int64_t, 3> dims_{0, 0, 0};
  Volume grid_;  // the volume's geometry (no data)
  const BitScheme* scheme_ = nullptr;
  double mu_max_ = 0, codes_per_mu_ = 0;
  int64_t clamped_voxels_ = 0;
  std::vector<uint8_t> codes_;
  std::unique_ptr<GlContext> context_;
  std::unique_ptr<Gpu> gpu_;
  mutable std::mutex mutex_;
};

}  // namespace drrlab::gl
