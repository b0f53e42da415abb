#include "gl/gl_renderer.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <limits>

#include "core/error.h"
#include "core/opencv.h"

namespace drrlab::gl {

namespace {

const char* kSliceVertex = R"(#version 330 core
uniform mat4 u_clip_from_index;
uniform int u_axis;
uniform ivec3 u_dims;
uniform float u_first;
uniform float u_spacing;
uniform int u_plane0;
uniform sampler2D u_rects;
uniform vec4 u_eye_z;
uniform vec2 u_z_range;
out vec2 v_uv;
flat out float v_z;
void main() {
  int ia = u_axis == 0 ? 1 : 0;
  int ib = u_axis == 2 ? 1 : 2;
  float na = float(u_dims[ia]), nb = float(u_dims[ib]);
  // The plane's quad: where the field may be non-zero (a_lo, b_lo, a_hi, b_hi); empty planes are
  // degenerate quads.
  vec4 rect = texelFetch(u_rects, ivec2(u_plane0 + gl_InstanceID, 0), 0);
  vec2 ab = vec2((gl_VertexID & 1) != 0 ? rect.z : rect.x, (gl_VertexID & 2) != 0 ? rect.w : rect.y);
  float z = u_first + u_spacing * float(gl_InstanceID);
  vec3 x;
  x[u_axis] = z;
  x[ia] = ab.x;
  x[ib] = ab.y;
  gl_Position = u_clip_from_index * vec4(x, 1.0);
  float ze = dot(u_eye_z, vec4(x, 1.0));
  gl_ClipDistance[0] = ze - u_z_range.x;  // beyond the source
  gl_ClipDistance[1] = u_z_range.y - ze;  // before the detector
  v_uv = (ab + 0.5) / vec2(na, nb);
  v_z = z;
}
)";

// Compiled once per renderer with its settings as #defines, so that the shader holds no branch that
// llvmpipe (which runs both sides of a branch under a mask) would pay for:
//   MODE      0 float sum; 1 8-bit after-interpolation (split in the shader); 2 8-bit before-interpolation
//             (the texture holds the distributed colours)
//   SAMPLING  0 every plane on a slice (trapezoid, 1 plane per voxel): one fetch; 1 the nearest slice;
//             2 linear between the two slices around the plane (zero beyond the first and last)
//   MASKED    1 when the view uses more than one stack: the per-pixel stack test
const char* kSliceFragment = R"(
uniform sampler2DArray u_volume;
uniform usampler2D u_stack_of_pixel;
uniform int u_stack;
uniform int u_layers;
uniform ivec3 u_in_bits;
in vec2 v_uv;
flat in float v_z;
layout(location = 0) out vec4 o_color;
void main() {
#if MASKED
  if (texelFetch(u_stack_of_pixel, ivec2(gl_FragCoord.xy), 0).r != uint(u_stack)) discard;
#endif
  float last = float(u_layers - 1);
#if SAMPLING == 0
  vec4 s = texture(u_volume, vec3(v_uv, v_z));
#elif SAMPLING == 1
  float l = floor(v_z + 0.5);
  vec4 s = (l >= 0.0 && l <= last ? 1.0 : 0.0) * texture(u_volume, vec3(v_uv, clamp(l, 0.0, last)));
#else
  float l0 = floor(v_z);
  float w = v_z - l0;
  float wa = l0 >= 0.0 ? 1.0 - w : 0.0;
  float wb = l0 + 1.0 <= last ? w : 0.0;
  vec4 s = wa * texture(u_volume, vec3(v_uv, max(l0, 0.0))) + wb * texture(u_volume, vec3(v_uv, min(l0 + 1.0, last)));
#endif
#if MODE == 0
  o_color = vec4(s.r, 0.0, 0.0, 0.0);
#elif MODE == 2
  o_color = vec4(s.rgb, 0.0);
#else
  uint code = uint(clamp(floor(s.r * 255.0 + 0.5), 0.0, 255.0));
  uint b = code & ((1u << uint(u_in_bits.z)) - 1u);
  uint g = (code >> uint(u_in_bits.z)) & ((1u << uint(u_in_bits.y)) - 1u);
  uint r = code >> uint(u_in_bits.z + u_in_bits.y);
  o_color = vec4(vec3(float(r), float(g), float(b)) / 255.0, 0.0);
#endif
}
)";

const char* kScreenVertex = R"(#version 330 core
void main() {
  vec2 p = vec2(float((gl_VertexID & 1) * 4 - 1), float((gl_VertexID & 2) * 2 - 1));
  gl_Position = vec4(p, 0.0, 1.0);
}
)";

// Carry passes (seed 5.2.3) on the snapshot: pass 0 outputs the high bits of G and B (subtracted),
// pass 1 the carries into R and G (added).
const char* kCarryFragment = R"(#version 330 core
uniform sampler2D u_snapshot;
uniform usampler2D u_stack_of_pixel;
uniform int u_stack;
uniform int u_pass;
uniform int u_keep_g;
uniform int u_keep_b;
layout(location = 0) out vec4 o_color;
void main() {
  // Only the pixels of the stack being drawn: the others keep the state their own carries left.
  if (texelFetch(u_stack_of_pixel, ivec2(gl_FragCoord.xy), 0).r != uint(u_stack)) discard;
  vec4 t = texelFetch(u_snapshot, ivec2(gl_FragCoord.xy), 0);
  uvec3 c = uvec3(floor(t.rgb * 255.0 + 0.5));
  uint mask_g = (1u << uint(u_keep_g)) - 1u, mask_b = (1u << uint(u_keep_b)) - 1u;
  if (u_pass == 0)
    o_color = vec4(0.0, float(c.g & ~mask_g) / 255.0, float(c.b & ~mask_b) / 255.0, 0.0);
  else
    o_color = vec4(float(c.g >> uint(u_keep_g)) / 255.0, float(c.b >> uint(u_keep_b)) / 255.0, 0.0, 0.0);
}
)";

// A shader or program info log as one line (errors are one line).
std::string one_line(const char* log) {
  std::string line(log);
  std::replace(line.begin(), line.end(), '\n', ' ');
  return line;
}

GLuint compile(const GlApi& gl, GLenum type, const char* source, const char* what) {
  const GLuint s = gl.CreateShader(type);
  gl.ShaderSource(s, 1, &source, nullptr);
  gl.CompileShader(s);
  GLint ok = 0;
  gl.GetShaderiv(s, GL_COMPILE_STATUS, &ok);
  if (!ok) {
    char log[2048] = {0};
    gl.GetShaderInfoLog(s, sizeof log, nullptr, log);
    throw Error(std::string("gl: compiling the ") + what + " shader failed: " + one_line(log));
  }
  return s;
}

GLuint link(const GlApi& gl, const char* vertex, const char* fragment, const char* what) {
  const GLuint vs = compile(gl, GL_VERTEX_SHADER, vertex, what);
  const GLuint fs = compile(gl, GL_FRAGMENT_SHADER, fragment, what);
  const GLuint p = gl.CreateProgram();
  gl.AttachShader(p, vs);
  gl.AttachShader(p, fs);
  gl.LinkProgram(p);
  gl.DeleteShader(vs);
  gl.DeleteShader(fs);
  GLint ok = 0;
  gl.GetProgramiv(p, GL_LINK_STATUS, &ok);
  if (!ok) {
    char log[2048] = {0};
    gl.GetProgramInfoLog(p, sizeof log, nullptr, log);
    throw Error(std::string("gl: linking the ") + what + " program failed: " + one_line(log));
  }
  return p;
}

// The axes of the other two index axes of stack k, in texture (s, t) order.
std::array<int, 2> plane_axes(int k) {
  if (k == 0) return {1, 2};
  if (k == 1) return {0, 2};
  return {0, 1};
}

}  // namespace

struct GlRenderer::Gpu {
  GLuint stacks[3] = {0, 0, 0};
  GLuint rects[3] = {0, 0, 0};  // per stack: one RGBA32F texel per plane, its quad
  GLuint stack_of_pixel = 0;
  GLuint target = 0, snapshot = 0, fbo = 0;
  int width = 0, height = 0;
  GLuint carry_program = 0, vao = 0;
  struct Slice {
    GLuint program = 0;
    GLint clip, axis, dims, first, spacing, volume, stack_of_pixel, stack, layers, in_bits, plane0, rects,
        eye_z, z_range;
  } slices[2]{};  // [0]: every pixel uses this stack; [1]: with the per-pixel stack test
  struct {
    GLint snapshot, pass, keep_g, keep_b, stack_of_pixel, stack;
  } carry{};
};

GlRenderer::GlRenderer(const Volume& mu, GlSettings settings) : settings_(std::move(settings)) {
  validate_gl_settings(settings_, "gl");  // settings built in code (benches, tests) are checked too
  dims_ = mu.dims;
  grid_.dims = mu.dims;
  grid_.spacing_mm = mu.spacing_mm;
  grid_.direction = mu.direction;
  grid_.origin_mm = mu.origin_mm;
  if (settings_.eight_bit()) {
    scheme_ = &bit_scheme(settings_.accumulator);
    double top = 0;
    for (float v : mu.data) top = std::max(top, static_cast<double>(v));
    mu_max_ = settings_.mu_max_per_mm ? *settings_.mu_max_per_mm : top;
    if (!(mu_max_ > 0)) mu_max_ = 1.0;  // an all-zero volume: every code is 0
    codes_per_mu_ = 255.0 / mu_max_;
    codes_.resize(mu.data.size());
    for (size_t i = 0; i < mu.data.size(); ++i) {
      const double c = std::nearbyint(static_cast<double>(mu.data[i]) * codes_per_mu_);
      if (c > 255 || c < 0) ++clamped_voxels_;
      codes_[i] = static_cast<uint8_t>(std::clamp(c, 0.0, 255.0));
    }
    if (clamped_voxels_ > 0)
      std::fprintf(stderr,
                   "drrlab: warning: gl: %lld voxels outside the 8-bit window [0, %g] 1/mm were clamped "
                   "(render.gl.mu_max_per_mm)\n",
                   static_cast<long long>(clamped_voxels_), mu_max_);
  }

  context_ = GlContext::create(settings_.context);
  const GlApi& gl = context_->api();
  const GlLimits& lim = context_->limits();
  for (int k = 0; k < 3; ++k) {
    const auto ab = plane_axes(k);
    const char* axis = "ijk";
    if (dims_[k] > lim.max_array_layers)
      throw Error(
          "gl: the volume has " + std::to_string(dims_[k]) + " voxels along axis " + axis[k] +
          ", more than this context's GL_MAX_ARRAY_TEXTURE_LAYERS = " + std::to_string(lim.max_array_layers) +
          " (" + context_->description() + "); resample the volume or use another method");
    for (int a : ab)
      if (dims_[a] > lim.max_texture_size)
        throw Error(
            "gl: the volume has " + std::to_string(dims_[a]) + " voxels along axis " + axis[a] +
            ", more than this context's GL_MAX_TEXTURE_SIZE = " + std::to_string(lim.max_texture_size) +
            " (" + context_->description() + "); resample the volume or use another method");
  }

  gpu_ = std::make_unique<Gpu>();
  Gpu& g = *gpu_;
  auto loc = [&](GLuint p, const char* name) { return gl.GetUniformLocation(p, name); };
  const int mode = !settings_.eight_bit() ? 0 : (settings_.feed == "before-interpolation" ? 2 : 1);
  const int sampling = settings_.nearest() && !settings_.allow_interpolated_distribution
                           ? (settings_.slices_per_voxel == 1 ? 0 : 1)
                           : (settings_.slices_per_voxel == 1 && !settings_.midpoint() ? 0 : 2);
  for (int masked = 0; masked < 2; ++masked) {
    const std::string fragment = "#version 330 core\n#define MASKED " + std::to_string(masked) +
                                 "\n#define MODE " + std::to_string(mode) + "\n#define SAMPLING " +
                                 std::to_string(sampling) + "\n" + kSliceFragment;
    Gpu::Slice& sl = g.slices[masked];
    sl.program = link(gl, kSliceVertex, fragment.c_str(), "slice");
    const GLuint p = sl.program;
    sl.clip = loc(p, "u_clip_from_index"), sl.axis = loc(p, "u_axis"), sl.dims = loc(p, "u_dims");
    sl.first = loc(p, "u_first"), sl.spacing = loc(p, "u_spacing"), sl.volume = loc(p, "u_volume");
    sl.stack_of_pixel = loc(p, "u_stack_of_pixel"), sl.stack = loc(p, "u_stack"),
    sl.layers = loc(p, "u_layers");
    sl.in_bits = loc(p, "u_in_bits");
    sl.plane0 = loc(p, "u_plane0"), sl.rects = loc(p, "u_rects");
    sl.eye_z = loc(p, "u_eye_z"), sl.z_range = loc(p, "u_z_range");
  }
  g.carry_program = link(gl, kScreenVertex, kCarryFragment, "carry");
  g.carry = {loc(g.carry_program, "u_snapshot"),       loc(g.carry_program, "u_pass"),
             loc(g.carry_program, "u_keep_g"),         loc(g.carry_program, "u_keep_b"),
             loc(g.carry_program, "u_stack_of_pixel"), loc(g.carry_program, "u_stack")};
  gl.GenVertexArrays(1, &g.vao);

  // The three stacks.
  const bool before = settings_.eight_bit() && settings_.feed == "before-interpolation";
  const GLenum filter =
      (settings_.nearest() && !settings_.allow_interpolated_distribution) ? GL_NEAREST : GL_LINEAR;
  gl.PixelStorei(GL_UNPACK_ALIGNMENT, 1);
  gl.GenTextures(3, g.stacks);
  const float border[4] = {0, 0, 0, 0};
  for (int k = 0; k < 3; ++k) {
    const auto ab = plane_axes(k);
    const int64_t na = dims_[ab[0]], nb = dims_[ab[1]], nk = dims_[k];
    const size_t plane = static_cast<size_t>(na * nb), count = plane * static_cast<size_t>(nk);
    std::vector<float> f32;
    std::vector<uint8_t> u8;
    if (!settings_.eight_bit())
      f32.resize(count);
    else
      u8.resize(count * (before ? 4 : 1));
    int64_t idx[3];
    for (int64_t l = 0; l < nk; ++l)
      for (int64_t b = 0; b < nb; ++b)
        for (int64_t a = 0; a < na; ++a) {
          idx[k] = l, idx[ab[0]] = a, idx[ab[1]] = b;
          const size_t src = static_cast<size_t>(mu.index(idx[0], idx[1], idx[2]));
          const size_t dst = static_cast<size_t>(l) * plane + static_cast<size_t>(b * na + a);
          if (!settings_.eight_bit()) {
            f32[dst] = mu.data[src];
          } else if (!before) {
            u8[dst] = codes_[src];
          } else {
            const Rgb8 c = scheme_->split(codes_[src]);
            u8[4 * dst + 0] = c.r, u8[4 * dst + 1] = c.g, u8[4 * dst + 2] = c.b, u8[4 * dst + 3] = 0;
          }
        }
    gl.BindTexture(GL_TEXTURE_2D_ARRAY, g.stacks[k]);
    gl.TexParameteri(GL_TEXTURE_2D_ARRAY, GL_TEXTURE_MIN_FILTER, static_cast<GLint>(filter));
    gl.TexParameteri(GL_TEXTURE_2D_ARRAY, GL_TEXTURE_MAG_FILTER, static_cast<GLint>(filter));
    gl.TexParameteri(GL_TEXTURE_2D_ARRAY, GL_TEXTURE_WRAP_S, GL_CLAMP_TO_BORDER);
    gl.TexParameteri(GL_TEXTURE_2D_ARRAY, GL_TEXTURE_WRAP_T, GL_CLAMP_TO_BORDER);
    gl.TexParameteri(GL_TEXTURE_2D_ARRAY, GL_TEXTURE_BASE_LEVEL, 0);
    gl.TexParameteri(GL_TEXTURE_2D_ARRAY, GL_TEXTURE_MAX_LEVEL, 0);
    gl.TexParameterfv(GL_TEXTURE_2D_ARRAY, GL_TEXTURE_BORDER_COLOR, border);
    const GLsizei w = static_cast<GLsizei>(na), h = static_cast<GLsizei>(nb), d = static_cast<GLsizei>(nk);
    if (!settings_.eight_bit())
      gl.TexImage3D(GL_TEXTURE_2D_ARRAY, 0, GL_R32F, w, h, d, 0, GL_RED, GL_FLOAT, f32.data());
    else if (!before)
      gl.TexImage3D(GL_TEXTURE_2D_ARRAY, 0, GL_R8, w, h, d, 0, GL_RED, GL_UNSIGNED_BYTE, u8.data());
    else
      gl.TexImage3D(GL_TEXTURE_2D_ARRAY, 0, GL_RGBA8, w, h, d, 0, GL_RGBA, GL_UNSIGNED_BYTE, u8.data());
    const double mb = static_cast<double>(count) * (settings_.eight_bit() ? (before ? 4 : 1) : 4) / 1048576.0;
    char what[128];
    std::snprintf(what, sizeof what, "uploading texture stack %d (%.1f MiB)", k, mb);
    gl.check(what);
  }
  // Per plane, the quad covering where the field may be non-zero: the bounding box of the non-zero
  // voxels of the slices it interpolates, one voxel wider (the tent's reach), within [-1, n].
  // Empty space outside the body costs no fragments.
  gl.GenTextures(3, g.rects);
  for (int k = 0; k < 3; ++k) {
    const auto ab = plane_axes(k);
    const int64_t na = dims_[ab[0]], nb = dims_[ab[1]], nk = dims_[k];
    std::vector<std::array<float, 4>> box(static_cast<size_t>(nk), {1e30f, 1e30f, -1e30f, -1e30f});
    int64_t idx[3];
    for (int64_t l = 0; l < nk; ++l)
      for (int64_t b = 0; b < nb; ++b)
        for (int64_t a = 0; a < na; ++a) {
          idx[k] = l, idx[ab[0]] = a, idx[ab[1]] = b;
          const size_t src = static_cast<size_t>(mu.index(idx[0], idx[1], idx[2]));
          const bool nonzero = settings_.eight_bit() ? codes_[src] != 0 : mu.data[src] != 0.0f;
          if (!nonzero) continue;
          auto& r = box[static_cast<size_t>(l)];
          r[0] = std::min(r[0], static_cast<float>(a)), r[1] = std::min(r[1], static_cast<float>(b));
          r[2] = std::max(r[2], static_cast<float>(a)), r[3] = std::max(r[3], static_cast<float>(b));
        }
    const StackPlanes planes = stack_planes(nk, settings_.slices_per_voxel, settings_.midpoint());
    std::vector<std::array<float, 4>> rects(static_cast<size_t>(planes.count));
    for (int j = 0; j < planes.count; ++j) {
      const double z = planes.first + planes.spacing * j;
      const int64_t l0 = static_cast<int64_t>(std::floor(z));
      std::array<float, 4> r{1e30f, 1e30f, -1e30f, -1e30f};
      for (int64_t l : {l0, l0 + 1}) {
        if (l < 0 || l >= nk || (l == l0 + 1 && z == static_cast<double>(l0))) continue;
        const auto& bl = box[static_cast<size_t>(l)];
        r = {std::min(r[0], bl[0]), std::min(r[1], bl[1]), std::max(r[2], bl[2]), std::max(r[3], bl[3])};
      }
      if (r[2] < r[0])
        r = {-1, -1, -1, -1};  // empty: a degenerate quad
      else
        r = {std::max(-1.0f, r[0] - 1), std::max(-1.0f, r[1] - 1), std::min(static_cast<float>(na), r[2] + 1),
             std::min(static_cast<float>(nb), r[3] + 1)};
      rects[static_cast<size_t>(j)] = r;
    }
    if (planes.count > lim.max_texture_size)
      throw Error("gl: " + std::to_string(planes.count) + " planes along axis " + "ijk"[k] +
                  " exceed this context's GL_MAX_TEXTURE_SIZE = " + std::to_string(lim.max_texture_size) +
                  "; lower render.gl.slices_per_voxel");
    gl.BindTexture(GL_TEXTURE_2D, g.rects[k]);
    gl.TexParameteri(GL_TEXTURE_2D, GL_TEXTURE_MIN_FILTER, GL_NEAREST);
    gl.TexParameteri(GL_TEXTURE_2D, GL_TEXTURE_MAG_FILTER, GL_NEAREST);
    gl.TexParameteri(GL_TEXTURE_2D, GL_TEXTURE_MAX_LEVEL, 0);
    gl.TexImage2D(GL_TEXTURE_2D, 0, GL_RGBA32F, planes.count, 1, 0, GL_RGBA, GL_FLOAT, rects.data());
  }
  gl.GenTextures(1, &g.stack_of_pixel);
  gl.BindTexture(GL_TEXTURE_2D, g.stack_of_pixel);
  gl.TexParameteri(GL_TEXTURE_2D, GL_TEXTURE_MIN_FILTER, GL_NEAREST);
  gl.TexParameteri(GL_TEXTURE_2D, GL_TEXTURE_MAG_FILTER, GL_NEAREST);
  gl.TexParameteri(GL_TEXTURE_2D, GL_TEXTURE_MAX_LEVEL, 0);
  gl.check("preparing the GL renderer");
}

GlRenderer::~GlRenderer() {
  if (!context_ || !gpu_) return;
  try {
    context_->make_current();
  } catch (const Error&) {
    return;
  }
  const GlApi& gl = context_->api();
  Gpu& g = *gpu_;
  gl.DeleteTextures(3, g.stacks);
  gl.DeleteTextures(3, g.rects);
  const GLuint textures[3] = {g.stack_of_pixel, g.target, g.snapshot};
  gl.DeleteTextures(3, textures);
  if (g.fbo) gl.DeleteFramebuffers(1, &g.fbo);
  gl.DeleteProgram(g.slices[0].program);
  gl.DeleteProgram(g.slices[1].program);
  gl.DeleteProgram(g.carry_program);
  gl.DeleteVertexArrays(1, &g.vao);
  context_->release();
}

void GlRenderer::check_size(const Imager& imager) const {
  const GlLimits& lim = context_->limits();
  const int limit =
      std::min({lim.max_texture_size, lim.max_renderbuffer_size, lim.max_viewport[0], lim.max_viewport[1]});
  if (imager.cols > limit || imager.rows > limit)
    throw Error("gl: imager \"" + imager.name + "\" has " + std::to_string(imager.cols) + " x " +
                std::to_string(imager.rows) + " pixels, more than this context's limit of " +
                std::to_string(limit) + " per side (" + context_->description() + ")");
}

RawRender GlRenderer::render_raw(const Imager& imager, const Pose& pose) const {
  check_size(imager);  // before any per-pixel allocation
  RawRender raw;
  raw.geometry = slice_geometry(grid_, imager, pose);
  const SliceGeometry& geo = raw.geometry;
  const std::lock_guard<std::mutex> lock(mutex_);
  context_->make_current();
  // Released at the end of the call (also on an error), so that the next call may come from another thread.
  struct Release {
    GlContext& c;
    ~Release() { c.release(); }
  } release{*context_};
  const GlApi& gl = context_->api();
  Gpu& g = *gpu_;
  const int W = imager.cols, H = imager.rows;

  // Framebuffer (re)made for this size.
  const bool eight = settings_.eight_bit();
  if (g.width != W || g.height != H) {
    if (g.fbo) gl.DeleteFramebuffers(1, &g.fbo);
    const GLuint old[2] = {g.target, g.snapshot};
    gl.DeleteTextures(2, old);
    gl.GenTextures(1, &g.target);
    gl.BindTexture(GL_TEXTURE_2D, g.target);
    gl.TexParameteri(GL_TEXTURE_2D, GL_TEXTURE_MIN_FILTER, GL_NEAREST);
    gl.TexParameteri(GL_TEXTURE_2D, GL_TEXTURE_MAG_FILTER, GL_NEAREST);
    gl.TexParameteri(GL_TEXTURE_2D, GL_TEXTURE_MAX_LEVEL, 0);
    if (eight)
      gl.TexImage2D(GL_TEXTURE_2D, 0, GL_RGBA8, W, H, 0, GL_RGBA, GL_UNSIGNED_BYTE, nullptr);
    else
      gl.TexImage2D(GL_TEXTURE_2D, 0, GL_R32F, W, H, 0, GL_RED, GL_FLOAT, nullptr);
    g.snapshot = 0;
    if (eight) {
      gl.GenTextures(1, &g.snapshot);
      gl.BindTexture(GL_TEXTURE_2D, g.snapshot);
      gl.TexParameteri(GL_TEXTURE_2D, GL_TEXTURE_MIN_FILTER, GL_NEAREST);
      gl.TexParameteri(GL_TEXTURE_2D, GL_TEXTURE_MAG_FILTER, GL_NEAREST);
      gl.TexParameteri(GL_TEXTURE_2D, GL_TEXTURE_MAX_LEVEL, 0);
      gl.TexImage2D(GL_TEXTURE_2D, 0, GL_RGBA8, W, H, 0, GL_RGBA, GL_UNSIGNED_BYTE, nullptr);
    }
    gl.GenFramebuffers(1, &g.fbo);
    gl.BindFramebuffer(GL_FRAMEBUFFER, g.fbo);
    gl.FramebufferTexture2D(GL_FRAMEBUFFER, GL_COLOR_ATTACHMENT0, GL_TEXTURE_2D, g.target, 0);
    const GLenum status = gl.CheckFramebufferStatus(GL_FRAMEBUFFER);
    if (status != GL_FRAMEBUFFER_COMPLETE) {
      char hex[16];
      std::snprintf(hex, sizeof hex, "0x%04x", status);
      throw Error(std::string("gl: the ") + (eight ? "RGBA8" : "R32F") + " framebuffer of " +
                  std::to_string(W) + " x " + std::to_string(H) + " is incomplete (status " + hex + ")");
    }
    gl.check("making the framebuffer");
    g.width = W, g.height = H;
  }
  gl.BindFramebuffer(GL_FRAMEBUFFER, g.fbo);
  const GLenum draw_buffer = GL_COLOR_ATTACHMENT0;
  gl.DrawBuffers(1, &draw_buffer);
  gl.ReadBuffer(GL_COLOR_ATTACHMENT0);
  gl.Viewport(0, 0, W, H);
  gl.Disable(GL_SCISSOR_TEST);
  gl.ColorMask(GL_TRUE, GL_TRUE, GL_TRUE, GL_TRUE);
  gl.Disable(GL_DITHER);  // the spec allows dithering into RGBA8; the accumulator needs exact bytes
  gl.ClearColor(0, 0, 0, 0);
  gl.Clear(GL_COLOR_BUFFER_BIT);

  gl.ActiveTexture(GL_TEXTURE1);
  gl.BindTexture(GL_TEXTURE_2D, g.stack_of_pixel);
  gl.TexImage2D(GL_TEXTURE_2D, 0, GL_R8UI, W, H, 0, GL_RED_INTEGER, GL_UNSIGNED_BYTE, geo.stack.data());

  gl.BindVertexArray(g.vao);
  gl.Enable(GL_BLEND);
  gl.BlendFunc(GL_ONE, GL_ONE);
  gl.Enable(GL_SCISSOR_TEST);
  Eigen::Matrix4f clip = geo.clip_from_index.cast<float>();

  const Gpu::Slice* sl = &g.slices[0];
  auto use_slice_program = [&](int k) {
    // Only a view whose pixels use more than one stack needs the per-pixel test.
    sl = &g.slices[geo.pixels_per_stack[k] < static_cast<int64_t>(geo.stack.size()) ? 1 : 0];
    gl.UseProgram(sl->program);
    gl.UniformMatrix4fv(sl->clip, 1, GL_FALSE, clip.data());  // column-major, as Eigen stores it
    gl.Uniform1i(sl->axis, k);
    gl.Uniform3i(sl->dims, static_cast<GLint>(dims_[0]), static_cast<GLint>(dims_[1]),
                 static_cast<GLint>(dims_[2]));
    gl.Uniform1i(sl->volume, 0);
    gl.Uniform1i(sl->stack_of_pixel, 1);
    gl.Uniform1i(sl->stack, k);
    gl.Uniform1i(sl->layers, static_cast<GLint>(dims_[k]));
    if (scheme_) gl.Uniform3i(sl->in_bits, scheme_->in_bits[0], scheme_->in_bits[1], scheme_->in_bits[2]);
    gl.ActiveTexture(GL_TEXTURE0);
    gl.BindTexture(GL_TEXTURE_2D_ARRAY, g.stacks[k]);
    gl.ActiveTexture(GL_TEXTURE1);
    gl.BindTexture(GL_TEXTURE_2D, g.stack_of_pixel);
    gl.Uniform1i(sl->rects, 3);
    gl.Uniform4f(sl->eye_z, static_cast<float>(geo.eye_z_from_index[0]),
                 static_cast<float>(geo.eye_z_from_index[1]), static_cast<float>(geo.eye_z_from_index[2]),
                 static_cast<float>(geo.eye_z_from_index[3]));
    gl.Uniform2f(sl->z_range, static_cast<float>(geo.near_mm), static_cast<float>(geo.far_mm));
    gl.Enable(GL_CLIP_DISTANCE0);
    gl.Enable(GL_CLIP_DISTANCE1);
    gl.ActiveTexture(GL_TEXTURE3);
    gl.BindTexture(GL_TEXTURE_2D, g.rects[k]);
  };
  auto carry = [&](const std::array<int, 4>& box, int k) {
    gl.ActiveTexture(GL_TEXTURE2);
    gl.BindTexture(GL_TEXTURE_2D, g.snapshot);
    gl.CopyTexSubImage2D(GL_TEXTURE_2D, 0, box[0], box[1], box[0], box[1], box[2], box[3]);
    gl.Disable(GL_CLIP_DISTANCE0);  // the carry shader writes no clip distances
    gl.Disable(GL_CLIP_DISTANCE1);
    gl.UseProgram(g.carry_program);
    gl.Uniform1i(g.carry.snapshot, 2);
    gl.Uniform1i(g.carry.stack_of_pixel, 1);
    gl.Uniform1i(g.carry.stack, k);
    gl.Uniform1i(g.carry.keep_g, scheme_->keep_G);
    gl.Uniform1i(g.carry.keep_b, scheme_->keep_B);
    gl.BlendEquation(GL_FUNC_REVERSE_SUBTRACT);  // dst - src: clear the high bits
    gl.Uniform1i(g.carry.pass, 0);
    gl.DrawArrays(GL_TRIANGLES, 0, 3);
    gl.BlendEquation(GL_FUNC_ADD);  // add them one channel up
    gl.Uniform1i(g.carry.pass, 1);
    gl.DrawArrays(GL_TRIANGLES, 0, 3);
    ++raw.carries;
  };

  for (int k = 0; k < 3; ++k) {
    const auto& box = geo.scissor[k];
    if (box[2] == 0) continue;
    gl.Scissor(box[0], box[1], box[2], box[3]);
    gl.BlendEquation(GL_FUNC_ADD);
    const StackPlanes planes = stack_planes(dims_[k], settings_.slices_per_voxel, settings_.midpoint());
    use_slice_program(k);
    gl.Uniform1f(sl->spacing, static_cast<float>(planes.spacing));
    int done = 0;
    while (done < planes.count) {
      int batch = planes.count - done;
      if (eight) {
        const int every = settings_.carry_every_override;
        if (every > 0)
          batch = std::min(batch, every);
        else if (every == 0)
          batch = std::min(batch, done == 0 ? scheme_->first_carry_after : scheme_->carry_every);
      }
      gl.Uniform1f(sl->first, static_cast<float>(planes.first + planes.spacing * done));
      gl.Uniform1i(sl->plane0, done);
      gl.DrawArraysInstanced(GL_TRIANGLE_STRIP, 0, 4, batch);
      done += batch;
      raw.planes += batch;
      if (done < planes.count && eight && settings_.carry_every_override >= 0) {
        carry(box, k);
        use_slice_program(k);
        gl.Uniform1f(sl->spacing, static_cast<float>(planes.spacing));
      }
    }
  }
  gl.Disable(GL_BLEND);
  gl.Disable(GL_SCISSOR_TEST);
  gl.Disable(GL_CLIP_DISTANCE0);
  gl.Disable(GL_CLIP_DISTANCE1);

  const size_t pixels = static_cast<size_t>(W) * static_cast<size_t>(H);
  gl.PixelStorei(GL_PACK_ALIGNMENT, 1);
  if (eight) {
    std::vector<uint8_t> bytes(4 * pixels);
    gl.ReadPixels(0, 0, W, H, GL_RGBA, GL_UNSIGNED_BYTE, bytes.data());
    raw.rgb.resize(pixels);
    for (size_t p = 0; p < pixels; ++p) raw.rgb[p] = {bytes[4 * p], bytes[4 * p + 1], bytes[4 * p + 2]};
  } else {
    raw.sum.resize(pixels);
    gl.ReadPixels(0, 0, W, H, GL_RED, GL_FLOAT, raw.sum.data());
  }
  gl.check("rendering imager \"" + imager.name + "\"");
  return raw;
}

std::vector<double> GlRenderer::recover_U(const RawRender& raw) const {
  const SliceGeometry& geo = raw.geometry;
  const size_t pixels = geo.stack.size();
  std::vector<double> U(pixels, 0.0);
  const double per_plane = 1.0 / settings_.slices_per_voxel;
  for (size_t p = 0; p < pixels; ++p) {
    const double w = geo.mm_per_index[p] * per_plane;
    U[p] = settings_.eight_bit() ? w * static_cast<double>(scheme_->recover(raw.rgb[p])) / codes_per_mu_
                                 : w * static_cast<double>(raw.sum[p]);
  }
  return U;
}

namespace {

// A distorted imager (core/imaging_model.h, Distortion) through a projective pipeline: the ideal flat
// panel covering the plate points of every pixel, at the nominal pitch, plus one pixel of margin; its
// render is then resampled (bilinear, cv::remap) at each pixel's plate point. Interpolation makes this
// an approximation: the exact renderers place one ray per distorted pixel.
struct PlateGrid {
  Imager flat;
  cv::Mat map_c, map_r;  // per distorted pixel: its column and row in `flat` (CV_32F)
};

PlateGrid plate_grid(const Imager& imager) {
  const Distortion& d = *imager.distortion;
  PlateGrid g;
  g.map_c.create(imager.rows, imager.cols, CV_32F);
  g.map_r.create(imager.rows, imager.cols, CV_32F);
  double lo_r = std::numeric_limits<double>::infinity(), hi_r = -lo_r, lo_s = lo_r, hi_s = -lo_r;
  for (int r = 0; r < imager.rows; ++r)
    for (int c = 0; c < imager.cols; ++c) {
      const Eigen::Vector2d p = d.plate_mm(c, r);
      lo_r = std::min(lo_r, p.x()), hi_r = std::max(hi_r, p.x());
      lo_s = std::min(lo_s, p.y()), hi_s = std::max(hi_s, p.y());
    }
  const int nc = static_cast<int>(std::ceil((hi_r - lo_r) / imager.du_mm)) + 3;
  const int nr = static_cast<int>(std::ceil((hi_s - lo_s) / imager.dv_mm)) + 3;
  if (nc > 65536 || nr > 65536) fail(imager.name, "the distorted image's plate region is too large for gl");
  g.flat = imager;
  g.flat.distortion.reset();
  g.flat.cols = nc, g.flat.rows = nr;
  const double r0 = lo_r - imager.du_mm, s0 = lo_s - imager.dv_mm;  // plate point of flat pixel (0, 0)
  g.flat.center_w_mm = d.origin_w_mm + (r0 + 0.5 * (nc - 1) * imager.du_mm) * imager.u_w +
                       (s0 + 0.5 * (nr - 1) * imager.dv_mm) * imager.v_w;
  for (int r = 0; r < imager.rows; ++r)
    for (int c = 0; c < imager.cols; ++c) {
      const Eigen::Vector2d p = d.plate_mm(c, r);
      g.map_c.at<float>(r, c) = static_cast<float>((p.x() - r0) / imager.du_mm);
      g.map_r.at<float>(r, c) = static_cast<float>((p.y() - s0) / imager.dv_mm);
    }
  return g;
}

}  // namespace

void GlRenderer::render_into(const Imager& imager, const Pose& pose, const RenderRequest& request, Image& out,
                             RenderStats* stats) const {
  if (imager.distortion) {
    const PlateGrid g = plate_grid(imager);
    Image flat;
    render_into(g.flat, pose, request, flat, stats);
    out.reset(imager.cols, imager.rows, render_channel_names(request, pose));
    for (const std::string& name : render_channel_names(request, pose)) {
      std::vector<double>& src = *flat.find(name);
      const cv::Mat in(g.flat.rows, g.flat.cols, CV_64F, src.data());
      cv::Mat res;
      cv::remap(in, res, g.map_c, g.map_r, cv::INTER_LINEAR, cv::BORDER_REPLICATE);
      std::vector<double>& dst = *out.find(name);
      for (int r = 0; r < imager.rows; ++r)
        for (int c = 0; c < imager.cols; ++c)
          dst[static_cast<size_t>(r) * imager.cols + c] = res.at<double>(r, c);
    }
    return;
  }
  check_size(imager);  // before the output image is allocated
  out.reset(imager.cols, imager.rows, render_channel_names(request, pose));
  const RawRender raw = render_raw(imager, pose);
  const size_t pixels = raw.geometry.stack.size();
  if (request.want_U) *out.find("U") = recover_U(raw);
  if (request.want_L) *out.find("L") = raw.geometry.chord_mm;
  // Saturated pixels: of the base render, or of the worst of the derivative renders if more.
  auto count_saturated = [](const RawRender& r) {
    int64_t n = 0;
    for (const Rgb8& c : r.rgb) n += c.r == 255;
    return n;
  };
  int64_t saturated = count_saturated(raw);
  if (request.derivatives) {
    const auto names = pose.parameter_names();
    for (size_t n = 0; n < names.size(); ++n) {
      double step = settings_.step_translation_mm;
      if (n >= 3)
        step = pose.parameterization == PoseParameterization::Euler ? settings_.step_rotation_deg
                                                                    : settings_.step_quaternion;
      Pose plus = pose, minus = pose;
      plus.values[n] += step;
      minus.values[n] -= step;
      const RawRender rp = render_raw(imager, plus), rm = render_raw(imager, minus);
      const std::vector<double> up = recover_U(rp), um = recover_U(rm);
      saturated = std::max({saturated, count_saturated(rp), count_saturated(rm)});
      std::vector<double>& d = *out.find("dU/d" + names[n]);
      for (size_t p = 0; p < pixels; ++p) d[p] = (up[p] - um[p]) / (2.0 * step);
    }
  }
  if (stats) {
    stats->rays += static_cast<int64_t>(pixels);
    stats->saturated_pixels += saturated;
  }
  if (request.progress) request.progress->add(static_cast<int64_t>(pixels));
}

}  // namespace drrlab::gl
