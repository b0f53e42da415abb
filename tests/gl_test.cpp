// Tests of render.method "gl" (gl/gl_renderer.h, seed ch. 4 and 5) under OSMesa (llvmpipe), as CI
// runs it: the projection puts every sample on the imaging model's pixel rays (one voxel lands where
// the exact caster lights it; U against the exact trilinear integral in AP, oblique, pinhole and
// odd-sized views; L exactly), the per-pixel stack choice and its seam, the 8-bit framebuffer equal
// bit for bit to the CPU model of gl/accumulator.h on sequences that force repeated carries, at each
// scheme's limit, one past it, at saturation and with a skipped carry, derivative images by central
// differences against the analytic ones, and bad input (context, texture limits, settings). Every
// 8-bit code is round-tripped through the driver before the accumulator relies on it.
// Stiff cases (../shared/stiff-cases.md): a source inside the volume, a detector cutting it, a
// source in the detector plane, sums at the accumulator's capacity.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdlib>
#include <random>
#include <thread>

#include "core/error.h"
#include "core/phantom.h"
#include "core/scene.h"
#include "gl/gl_renderer.h"
#include "pipeline/pipeline.h"
#include "reference/exact_caster.h"
#include "reference/trilinear.h"
#include "tests/test_util.h"

namespace drrlab::gl {
namespace {

using Vec = Eigen::Vector3d;

GlSettings osmesa(const std::string& accumulator = "float32",
                  const std::string& feed = "after-interpolation") {
  GlSettings s;
  s.context = "osmesa";
  s.accumulator = accumulator;
  s.feed = feed;
  if (feed == "before-interpolation") s.filter = "nearest";
  return s;
}

Volume volume_of(std::array<int64_t, 3> dims, Vec spacing, const std::vector<float>& data) {
  Volume v;
  v.dims = dims;
  v.spacing_mm = spacing;
  v.origin_mm = -0.5 * spacing.cwiseProduct(Vec(dims[0] - 1, dims[1] - 1, dims[2] - 1));  // centred
  v.data = data;
  return v;
}

// A smooth phantom voxelised on 48^3 (the modified Shepp-Logan, 100 mm).
const Volume& phantom_volume() {
  static const Volume v = voxelize(EllipsoidPhantom::shepp_logan_3d_modified(90.0, 0.02), {48, 44, 40},
                                   Vec(-100, -100, -100), Vec(100, 100, 100), 2);
  return v;
}

// ---------------------------------------------------------------------------------
// Projection and pixel placement
// ---------------------------------------------------------------------------------

TEST(GlProjection, OneVoxelLandsWhereTheExactCasterLightsIt) {
  // A single voxel (its trilinear tent reaches one voxel further than the exact caster's cube).
  const Volume v = volume_of({1, 1, 1}, Vec(4, 4, 4), {1.0f});
  GlSettings fine = osmesa();
  fine.slices_per_voxel = 4;  // the tent is 2 voxels long: 7 planes sample it
  const GlRenderer gl(v, fine);
  const ExactCaster exact(v);
  const TrilinearIntegrator tri(v);
  for (const Pose& pose :
       {test::euler_pose({3, -2, 5, 0, 0, 0}), test::euler_pose({-4, 1, 2, 20, -35, 50})}) {
    Imager im = test::ap_imager(33, 29, 0.9);
    const auto U = gl.render(im, pose, {}).channel("U");
    const auto E = exact.render(im, pose, {}).channel("U");
    const auto T = tri.render(im, pose, {}).channel("U");
    double cx_gl = 0, cy_gl = 0, m_gl = 0, cx_t = 0, cy_t = 0, m_t = 0;
    for (int r = 0; r < im.rows; ++r)
      for (int c = 0; c < im.cols; ++c) {
        const size_t p = static_cast<size_t>(r) * im.cols + c;
        if (E[p] > 1e-9) {
          EXPECT_GT(U[p], 0.0) << "exact lights (" << c << ", " << r << ") but gl does not";
        }
        if (T[p] == 0.0) {
          EXPECT_EQ(U[p], 0.0) << "gl lights (" << c << ", " << r << ") outside the field's support";
        }
        cx_gl += c * U[p], cy_gl += r * U[p], m_gl += U[p];
        cx_t += c * T[p], cy_t += r * T[p], m_t += T[p];
      }
    // The same centroid as the exact trilinear integral, to a small fraction of a pixel.
    EXPECT_NEAR(cx_gl / m_gl, cx_t / m_t, 2e-3);
    EXPECT_NEAR(cy_gl / m_gl, cy_t / m_t, 2e-3);
  }
}

struct View {
  const char* name;
  Imager imager;
  Pose pose;
};

std::vector<View> views() {
  std::vector<View> out;
  out.push_back({"ap", test::ap_imager(64, 64, 4.0), test::euler_pose({0, 0, 0, 0, 0, 0})});
  out.push_back(
      {"oblique non-square odd", test::ap_imager(61, 47, 5.0), test::euler_pose({5, -8, 3, 25, 35, -40})});
  // Pinhole form (eq. 6.13): principal point off centre, rectangular pixels.
  Mat4 T_w_s = Mat4::Identity();
  T_w_s.block<3, 3>(0, 0) = rotation_euler_deg(-90, 0, 0);
  T_w_s.block<3, 1>(0, 3) = Vec(10, -900, 5);
  out.push_back({"pinhole", imager_from_pinhole("pin", 1400.0, 150.0, 120.0, 57, 51, 5.2, 4.6, T_w_s, "test"),
                 test::euler_pose({0, 0, 0, 10, 0, 5})});
  return out;
}

TEST(GlFloat32, MatchesTheExactTrilinearIntegralInEveryView) {
  const Volume& v = phantom_volume();
  GlSettings mid = osmesa();
  mid.rule = "midpoint";
  const GlRenderer gl(v, osmesa()), gl_mid(v, mid);
  const TrilinearIntegrator tri(v);
  RenderRequest req;
  req.want_L = true;
  for (const View& view : views()) {
    const Image a = gl.render(view.imager, view.pose, req);
    const Image b = tri.render(view.imager, view.pose, req);
    const double e = test::relative_rms(a.channel("U"), b.channel("U"));
    // The sampler at the same mean step along the rays (the planes are d / cos(phi) apart there).
    const SliceGeometry g = slice_geometry(v, view.imager, view.pose);
    double step_mm = 0;
    int64_t lit = 0;
    for (size_t p = 0; p < g.chord_mm.size(); ++p)
      if (g.chord_mm[p] > 0) step_mm += g.mm_per_index[p], ++lit;
    step_mm /= std::max<int64_t>(lit, 1);
    const FixedStepSampler sampled(v, step_mm / v.spacing_mm.minCoeff());
    const double e_sampled =
        test::relative_rms(sampled.render(view.imager, view.pose, {}).channel("U"), b.channel("U"));
    const double e_mid =
        test::relative_rms(gl_mid.render(view.imager, view.pose, {}).channel("U"), b.channel("U"));
    std::printf(
        "%-24s U relative RMS vs trilinear: trapezoid %.3e, midpoint %.3e (sampled at the same mean "
        "step %.2f mm: %.3e)\n",
        view.name, e, e_mid, step_mm, e_sampled);
    // Both rules are second order along the ray; for a smooth integrand the trapezoid's error constant is
    // twice the midpoint's (the sampler is a midpoint rule).
    EXPECT_LT(e_mid, 1.5 * e_sampled + 1e-4) << view.name;
    EXPECT_LT(e, 2.5 * e_sampled + 1e-4) << view.name;
    // L is the chord through the same support box.
    const auto& La = a.channel("L");
    const auto& Lb = b.channel("L");
    for (size_t p = 0; p < La.size(); ++p)
      ASSERT_NEAR(La[p], Lb[p], 1e-9 * std::max(1.0, Lb[p])) << view.name;
  }
}

TEST(GlFloat32, SlicesPerVoxelConverge) {
  // More planes per voxel reduce the error of the trapezoid rule along oblique rays.
  const Volume& v = phantom_volume();
  const TrilinearIntegrator tri(v);
  const View view = views()[1];
  const auto ref = tri.render(view.imager, view.pose, {}).channel("U");
  double previous = 1e9;
  for (int s : {1, 2, 4}) {
    GlSettings settings = osmesa();
    settings.slices_per_voxel = s;
    const GlRenderer gl(v, settings);
    const double e = test::relative_rms(gl.render(view.imager, view.pose, {}).channel("U"), ref);
    std::printf("slices_per_voxel %d: U relative RMS %.3e\n", s, e);
    EXPECT_LT(e, previous);
    previous = e;
  }
}

TEST(GlFloat32, StiffGeometries) {
  const Volume& v = phantom_volume();
  const GlRenderer gl(v, osmesa());
  const TrilinearIntegrator tri(v);
  // Source inside the volume: only the segment from the source on is integrated.
  Imager inside = test::ap_imager(40, 40, 6.0, 30.0, 400.0);
  // Detector cutting the volume: nothing beyond the pixel is integrated.
  Imager cutting = test::ap_imager(40, 40, 3.0, 900.0, 920.0);
  // Planes are the samples: a segment that starts (source inside) or ends (detector inside) within
  // the support loses the piece between its end and the nearest plane, at most one plane spacing of
  // mu per end. Asserted per pixel on top of the interior error of the oblique views.
  const double mu_max = *std::max_element(v.data.begin(), v.data.end());
  for (const Imager& im : {inside, cutting}) {
    const Pose pose = test::euler_pose({0, 0, 0, 5, 3, 0});
    const auto U = gl.render(im, pose, {}).channel("U");
    const auto T = tri.render(im, pose, {}).channel("U");
    const SliceGeometry g = slice_geometry(v, im, pose);
    int64_t over = 0;
    for (size_t p = 0; p < U.size(); ++p)
      over += std::abs(U[p] - T[p]) > 2.0 * mu_max * g.mm_per_index[p] + 0.02 * T[p];
    std::printf("stiff view: U relative RMS %.3e, %lld pixels past the end-piece bound\n",
                test::relative_rms(U, T), static_cast<long long>(over));
    EXPECT_EQ(over, 0);
  }
  // Source in the detector plane: no projection exists; refused naming the imager.
  Imager flat = test::ap_imager(8, 8, 1.0);
  flat.source_w_mm = flat.center_w_mm + Vec(300, 0, 0);
  test::expect_error(
      [&] {
        gl.render(flat, test::euler_pose({0, 0, 0, 0, 0, 0}), {});
      },
      {"imager \"ap\"", "source lies in the detector plane"});
}

TEST(GlClipping, PlanesStopAtTheDetectorAndStartAtTheSource) {
  // Planes of mu_j = 0.001 (j + 1) across y, constant in x and z, seen along +y; the source and then
  // the detector placed a quarter voxel past a plane inside the volume. The central pixel's sum is
  // exactly that of the planes between them (to float rounding): a clip plane off by more than a
  // quarter voxel (0.5 mm) would add or drop one.
  const int64_t n = 40;
  std::vector<float> data(static_cast<size_t>(8 * n * 8));
  for (int64_t k = 0; k < 8; ++k)
    for (int64_t j = 0; j < n; ++j)
      for (int64_t i = 0; i < 8; ++i) data[static_cast<size_t>(i + 8 * (j + n * k))] = 0.001f * (j + 1);
  const Volume v = volume_of({8, n, 8}, Vec(2, 2, 2), data);  // plane j at y = 2 j - 39
  const GlRenderer gl(v, osmesa());
  auto plane_y = [&](int64_t j) { return 2.0 * static_cast<double>(j) - 39.0; };
  for (const auto& [first, last] : {std::pair<int64_t, int64_t>{0, 24}, {13, 39}, {7, 30}}) {
    Imager im;
    im.name = "ap";
    // The source a quarter voxel before plane `first` (or far away), the detector a quarter voxel after
    // `last`.
    im.source_w_mm = Vec(0, first == 0 ? -2000.0 : plane_y(first) - 0.5, 0);
    im.center_w_mm = Vec(0, plane_y(last) + 0.5, 0);
    im.u_w = Vec::UnitX();
    im.v_w = Vec(0, 0, -1);
    im.cols = im.rows = 5;
    im.du_mm = im.dv_mm = 0.01;
    const RawRender raw = gl.render_raw(im, test::euler_pose({0, 0, 0, 0, 0, 0}));
    double want = 0;
    for (int64_t j = first; j <= last; ++j) want += 0.001 * static_cast<double>(j + 1);
    EXPECT_NEAR(raw.sum[12], want, 1e-5 * want) << "planes " << first << " to " << last;
  }
}

TEST(GlStacks, BestStackChangesAcrossAWideDetectorWithASmallSeam) {
  // A pose at 45 degrees about z: the rays' dominant axis changes from x to y across the detector.
  const Volume& v = phantom_volume();
  const Imager im = test::ap_imager(96, 32, 6.0, 500.0, 900.0);
  const Pose pose = test::euler_pose({0, 0, 0, 0, 0, 45});
  const SliceGeometry g = slice_geometry(v, im, pose);
  EXPECT_GT(g.pixels_per_stack[0], 0);
  EXPECT_GT(g.pixels_per_stack[1], 0);
  EXPECT_EQ(g.pixels_per_stack[2], 0);
  EXPECT_EQ(g.scissor[2][2], 0);  // unused stack: never drawn
  // Seam: the error on the columns next to a stack change is of the size of the error elsewhere.
  const GlRenderer gl(v, osmesa());
  const TrilinearIntegrator tri(v);
  const auto U = gl.render(im, pose, {}).channel("U");
  const auto T = tri.render(im, pose, {}).channel("U");
  double seam = 0, other = 0, peak = 0;
  int64_t n_seam = 0, n_other = 0;
  for (int r = 0; r < im.rows; ++r)
    for (int c = 0; c + 1 < im.cols; ++c) {
      const size_t p = static_cast<size_t>(r) * im.cols + c;
      const double e = std::abs(U[p] - T[p]);
      peak = std::max(peak, T[p]);
      if (g.stack[p] != g.stack[p + 1])
        seam = std::max(seam, e), ++n_seam;
      else
        other = std::max(other, e), ++n_other;
    }
  std::printf("seam pixels %lld: max |error| %.3e; elsewhere %.3e (peak U %.3f)\n",
              static_cast<long long>(n_seam), seam, other, peak);
  EXPECT_GT(n_seam, 0);
  EXPECT_LT(seam, 2e-2 * peak);
  EXPECT_LE(seam, other);  // the seam is no worse than the slicing error elsewhere
}

// ---------------------------------------------------------------------------------
// The 8-bit accumulator against its CPU model, bit for bit
// ---------------------------------------------------------------------------------

// A volume of constant planes along z (code codes[k] on plane k), seen by a near-parallel AP view
// along z whose central pixels' rays stay well inside every plane: each central pixel accumulates
// exactly the sequence `codes`.
struct PlaneStack {
  Volume volume;
  Imager imager;
  std::vector<size_t> central;  // pixels whose sequence is exactly `codes`
};

PlaneStack plane_stack(const std::vector<uint8_t>& codes) {
  PlaneStack s;
  const int64_t n = static_cast<int64_t>(codes.size());
  std::vector<float> data(static_cast<size_t>(16 * 16 * n));
  for (int64_t k = 0; k < n; ++k)
    for (int i = 0; i < 256; ++i)
      data[static_cast<size_t>(k * 256 + i)] = static_cast<float>(codes[k]) / 255.0f;
  s.volume = volume_of({16, 16, n}, Vec(1, 1, 1), data);
  Imager im;
  im.name = "z";
  im.source_w_mm = Vec(0.2, -0.3, -50000.0);
  im.center_w_mm = Vec(0, 0, 1000.0);
  im.u_w = Vec::UnitX();
  im.v_w = Vec::UnitY();
  im.cols = im.rows = 12;
  im.du_mm = im.dv_mm = 0.5;
  s.imager = im;
  for (int r = 2; r < 10; ++r)
    for (int c = 2; c < 10; ++c) s.central.push_back(static_cast<size_t>(r) * 12 + c);
  return s;
}

// The code each plane adds to a central pixel, from the codes of the slices (gl/slicing.h planes):
// the slice itself (1 plane per voxel), the nearest slice, or the 8-bit rounding of the linear
// interpolation between the two slices around the plane (exact when that is an integer).
std::vector<uint8_t> plane_codes(const std::vector<uint8_t>& codes, const GlSettings& s) {
  const int64_t n = static_cast<int64_t>(codes.size());
  const StackPlanes planes = stack_planes(n, s.slices_per_voxel, s.midpoint());
  auto at = [&](int64_t l) {
    return l >= 0 && l < n ? static_cast<double>(codes[static_cast<size_t>(l)]) : 0.0;
  };
  std::vector<uint8_t> out;
  for (int j = 0; j < planes.count; ++j) {
    const double z = planes.first + planes.spacing * j;
    double v;
    if (s.nearest()) {
      v = at(static_cast<int64_t>(std::floor(z + 0.5)));
    } else {
      const double l0 = std::floor(z), w = z - l0;
      v = (1 - w) * at(static_cast<int64_t>(l0)) + w * at(static_cast<int64_t>(l0) + 1);
    }
    out.push_back(static_cast<uint8_t>(std::floor(v + 0.5)));
  }
  return out;
}

// Renders slices of `codes` and checks every central pixel against the model fed the planes'
// codes; returns the recovered sum.
uint64_t check_against_model(const std::vector<uint8_t>& codes, GlSettings settings, int model_override) {
  const PlaneStack s = plane_stack(codes);
  settings.mu_max_per_mm = 1.0;  // code = round(255 mu): the volume holds code / 255
  const GlRenderer gl(s.volume, settings);
  const RawRender raw = gl.render_raw(s.imager, test::euler_pose({0, 0, 0, 0, 0, 0}));
  const std::vector<uint8_t> planes = plane_codes(codes, settings);
  AccumulatorModel model(*gl.scheme());
  model.accumulate(planes, model_override);
  for (size_t p : s.central) {
    EXPECT_EQ(raw.geometry.stack[p], 2);
    const Rgb8 got = raw.rgb[p];
    const Rgb8 want = model.state();
    if (!(got == want)) {
      ADD_FAILURE() << settings.describe() << " pixel " << p << ": framebuffer (" << int(got.r) << ", "
                    << int(got.g) << ", " << int(got.b) << "), model (" << int(want.r) << ", " << int(want.g)
                    << ", " << int(want.b) << ")";
      break;
    }
  }
  EXPECT_EQ(raw.planes, static_cast<int64_t>(planes.size()));
  EXPECT_EQ(raw.carries, settings.carry_every_override < 0
                             ? 0
                             : gl.scheme()->carries_for(static_cast<int64_t>(planes.size())));
  return model.recover();
}

uint64_t sum_of(const std::vector<uint8_t>& codes) {
  uint64_t s = 0;
  for (uint8_t c : codes) s += c;
  return s;
}

TEST(GlAccumulator, EveryCodeRoundTripsThroughTheDriver) {
  // Stiff case (../shared/stiff-cases.md): float-to-8-bit rounding is implementation-defined, so
  // every code k = 0..255 goes through this driver once, as a texel (R8 or distributed RGBA8), through
  // the filter (sampled at the texel centre), the shader's split and the blend, and must come back as k.
  std::vector<float> data(256);
  for (int k = 0; k < 256; ++k) data[static_cast<size_t>(k)] = static_cast<float>(k) / 255.0f;
  const Volume v = volume_of({256, 1, 1}, Vec(1, 1, 1), data);
  // A near-parallel view along z whose pixel centres fall on the voxel centres of the one slice.
  Imager im;
  im.name = "codes";
  im.source_w_mm = Vec(0, 0, -1e7);
  im.center_w_mm = Vec(0, 0, 1.0);
  im.cols = 256, im.rows = 1;
  im.du_mm = im.dv_mm = (1e7 + 1.0) / 1e7;  // the magnification onto the detector
  for (const auto& name : bit_scheme_names())
    for (const char* feed : {"after-interpolation", "before-interpolation"}) {
      GlSettings settings = osmesa(name, feed);
      settings.mu_max_per_mm = 1.0;
      const GlRenderer gl(v, settings);
      const RawRender raw = gl.render_raw(im, test::euler_pose({0, 0, 0, 0, 0, 0}));
      int wrong = 0;
      for (int k = 0; k < 256; ++k) {
        EXPECT_EQ(gl.codes()[static_cast<size_t>(k)], k);
        wrong += gl.scheme()->recover(raw.rgb[static_cast<size_t>(k)]) != static_cast<uint64_t>(k);
      }
      EXPECT_EQ(wrong, 0) << name << " " << feed;
    }
}

TEST(GlAccumulator, BitExactAtEachLimitAndOnePastIt) {
  for (const auto& name : bit_scheme_names())
    for (const char* feed : {"after-interpolation", "before-interpolation"}) {
      const BitScheme& s = bit_scheme(name);
      for (int n : {s.first_carry_after, s.first_carry_after + 1, s.first_carry_after + s.carry_every,
                    s.first_carry_after + s.carry_every + 1}) {
        if (static_cast<uint64_t>(n) * 255 > s.capacity()) continue;  // 2-3-3 holds 64 top codes
        const std::vector<uint8_t> codes(static_cast<size_t>(n), 255);
        EXPECT_EQ(check_against_model(codes, osmesa(name, feed), 0), sum_of(codes))
            << name << " " << feed << " n " << n;
      }
    }
}

TEST(GlAccumulator, BitExactOnLongRandomSequencesWithRepeatedCarries) {
  std::mt19937_64 rng(5);
  for (const auto& name : bit_scheme_names()) {
    const BitScheme& s = bit_scheme(name);
    // Long enough for many carries, short enough not to saturate: n * mean code < capacity.
    const int n = static_cast<int>(std::min<uint64_t>(200, s.capacity() / 200));
    std::uniform_int_distribution<int> code(0, 255);
    std::vector<uint8_t> codes(static_cast<size_t>(n));
    for (auto& c : codes) c = static_cast<uint8_t>(code(rng));
    if (sum_of(codes) > s.capacity()) continue;
    EXPECT_EQ(check_against_model(codes, osmesa(name), 0), sum_of(codes)) << name;
    EXPECT_EQ(check_against_model(codes, osmesa(name, "before-interpolation"), 0), sum_of(codes)) << name;
  }
}

TEST(GlAccumulator, BitExactWithTwoPlanesPerVoxel) {
  // Planes between slices: the nearest slice (before interpolation) or the mean of the two slices
  // (after interpolation; even codes, so the 8-bit rounding of the mean is exact).
  std::mt19937_64 rng(9);
  std::uniform_int_distribution<int> half(0, 50);
  std::vector<uint8_t> codes(40);
  for (auto& c : codes) c = static_cast<uint8_t>(2 * half(rng));
  for (const auto& name : bit_scheme_names())
    for (const char* feed : {"after-interpolation", "before-interpolation"}) {
      GlSettings settings = osmesa(name, feed);
      settings.slices_per_voxel = 2;
      const auto planes = plane_codes(codes, settings);
      EXPECT_EQ(check_against_model(codes, settings, 0), sum_of(planes)) << name << " " << feed;
    }
}

TEST(GlAccumulator, SaturationAtCapacityMatchesTheModel) {
  // Past the capacity R saturates at 255; the framebuffer holds the state the model predicts and the
  // renderer counts the pixels.
  for (const auto& name : bit_scheme_names()) {
    const BitScheme& s = bit_scheme(name);
    const size_t planes = static_cast<size_t>(s.capacity() / 255) * 11 / 10 + 40;
    // 0-3-5 holds 4112 top codes, more slices than a texture array has: 4 planes per slice (nearest
    // slice, before interpolation) then.
    GlSettings settings = planes > 2000 ? osmesa(name, "before-interpolation") : osmesa(name);
    if (planes > 2000) settings.slices_per_voxel = 4;
    const std::vector<uint8_t> codes(planes / static_cast<size_t>(settings.slices_per_voxel) + 1, 255);
    EXPECT_LT(check_against_model(codes, settings, 0), sum_of(plane_codes(codes, settings))) << name;
    const PlaneStack st = plane_stack(codes);
    settings.mu_max_per_mm = 1.0;
    const GlRenderer gl(st.volume, settings);
    RenderStats stats;
    gl.render(st.imager, test::euler_pose({0, 0, 0, 0, 0, 0}), {}, &stats);
    EXPECT_GE(stats.saturated_pixels, static_cast<int64_t>(st.central.size())) << name;
  }
}

TEST(GlAccumulator, SkippedCarryGivesTheWrongSumTheModelPredicts) {
  for (const auto& name : bit_scheme_names()) {
    const BitScheme& s = bit_scheme(name);
    const std::vector<uint8_t> codes(static_cast<size_t>(s.first_carry_after + 1), 255);
    GlSettings settings = osmesa(name);
    settings.carry_every_override = -1;  // never carry
    const uint64_t wrong = check_against_model(codes, settings, 100000);
    EXPECT_LT(wrong, sum_of(codes)) << name;
  }
}

TEST(GlAccumulator, EightBitUWithinTheQuantisationBoundOfFloat32) {
  // The same sampling in float32 and in each scheme: per sample the code differs from 255 mu / mu_max
  // by at most 1/2 (texel rounding) + 1/2 (rounding of the filtered value) + 1/2 (8-bit weights of the
  // hardware filter); the bound per pixel is that times the planes inside times mm per plane.
  const Volume& v = phantom_volume();
  // The oblique view, and a 45-degree view whose pixels use two stacks (each with its own carries).
  const View wide{"two stacks", test::ap_imager(96, 32, 6.0, 500.0, 900.0),
                  test::euler_pose({0, 0, 0, 0, 0, 45})};
  EXPECT_GT(slice_geometry(v, wide.imager, wide.pose).pixels_per_stack[0], 0);
  EXPECT_GT(slice_geometry(v, wide.imager, wide.pose).pixels_per_stack[1], 0);
  for (const View& view : {views()[1], wide})
    for (const char* feed : {"after-interpolation", "before-interpolation"}) {
      GlSettings f32 = osmesa();
      if (std::string(feed) == "before-interpolation") f32.filter = "nearest";
      const GlRenderer ref(v, f32);
      const auto Uf = ref.render(view.imager, view.pose, {}).channel("U");
      for (const auto& name : bit_scheme_names()) {
        const GlRenderer gl(v, osmesa(name, feed));
        const RawRender raw = gl.render_raw(view.imager, view.pose);
        const auto U = gl.recover_U(raw);
        const double per_sample = std::string(feed) == "before-interpolation" ? 0.5 : 1.5;
        int64_t inside = 0;
        for (size_t p = 0; p < U.size(); ++p) {
          const double bound = (per_sample * (raw.geometry.planes_inside[p] + 1) / gl.codes_per_mu()) *
                                   raw.geometry.mm_per_index[p] +
                               1e-5 * Uf[p];
          inside += std::abs(U[p] - Uf[p]) <= bound;
        }
        const double share = static_cast<double>(inside) / static_cast<double>(U.size());
        std::printf("%s, %s %s: %.4f %% of pixels within the quantisation bound, U rel RMS %.3e\n", view.name,
                    name.c_str(), feed, 100 * share, test::relative_rms(U, Uf));
        EXPECT_GE(share, 0.999) << view.name << " " << name << " " << feed;
      }
    }
}

// ---------------------------------------------------------------------------------
// Derivatives
// ---------------------------------------------------------------------------------

// Gaussian blobs several voxels wide: smooth at the voxel scale, where central differences of a
// slicing renderer converge (on sharp edges its sampling error moves with the pose; drrlab bench gl
// measures that on the CTs).
Volume blob_volume() {
  const std::array<int64_t, 3> n{40, 36, 32};
  std::vector<float> data(static_cast<size_t>(n[0] * n[1] * n[2]));
  const Vec centres[3] = {Vec(18, 16, 15), Vec(25, 20, 12), Vec(12, 22, 20)};
  for (int64_t k = 0; k < n[2]; ++k)
    for (int64_t j = 0; j < n[1]; ++j)
      for (int64_t i = 0; i < n[0]; ++i) {
        double mu = 0;
        for (const Vec& c : centres) mu += 0.02 * std::exp(-(Vec(i, j, k) - c).squaredNorm() / (2 * 16.0));
        data[static_cast<size_t>(i + n[0] * (j + n[1] * k))] = static_cast<float>(mu);
      }
  return volume_of(n, Vec(4, 4, 4), data);
}

TEST(GlDerivatives, CentralDifferencesApproachTheAnalyticDerivatives) {
  const Volume v = blob_volume();
  GlSettings settings = osmesa();
  settings.step_translation_mm = 1.0;
  settings.step_rotation_deg = 0.5;
  const GlRenderer gl(v, settings);
  const TrilinearIntegrator tri(v);
  const View view = views()[1];
  RenderRequest req;
  req.derivatives = true;
  const Image a = gl.render(view.imager, view.pose, req);
  const Image b = tri.render(view.imager, view.pose, req);
  for (const auto& name : view.pose.parameter_names()) {
    const double e = test::relative_rms(a.channel("dU/d" + name), b.channel("dU/d" + name));
    std::printf("dU/d%s: relative RMS vs analytic trilinear %.3e\n", name.c_str(), e);
    EXPECT_LT(e, 0.03) << name;
  }
}

// ---------------------------------------------------------------------------------
// Contexts and bad input
// ---------------------------------------------------------------------------------

TEST(GlContext, EglAndOsmesaRenderTheSameImage) {
  const Volume& v = phantom_volume();
  GlSettings egl = osmesa();
  egl.context = "egl";
  std::unique_ptr<GlRenderer> e;
  try {
    e = std::make_unique<GlRenderer>(v, egl);
  } catch (const Error& err) {
    GTEST_SKIP() << "no EGL device here: " << err.what();
  }
  EXPECT_EQ(e->context().kind(), "egl");
  const GlRenderer o(v, osmesa());
  EXPECT_EQ(o.context().kind(), "osmesa");
  const View view = views()[1];
  const auto Ue = e->render(view.imager, view.pose, {}).channel("U");
  const auto Uo = o.render(view.imager, view.pose, {}).channel("U");
  EXPECT_LT(test::relative_rms(Ue, Uo), 1e-6);
}

TEST(GlBadInput, VolumeBeyondTheTextureLimitsIsRefusedNamingTheLimit) {
  const Volume v = volume_of({2, 2, 2100}, Vec(1, 1, 1), std::vector<float>(2 * 2 * 2100, 0.01f));
  test::expect_error([&] { GlRenderer gl(v, osmesa()); }, {"GL_MAX_ARRAY_TEXTURE_LAYERS", "2100"});
}

TEST(GlBadInput, ImagerBeyondTheFramebufferLimitIsRefused) {
  const Volume& v = phantom_volume();
  const GlRenderer gl(v, osmesa());
  Imager im = test::ap_imager(40000, 4, 1.0);
  test::expect_error(
      [&] {
        gl.render(im, test::euler_pose({0, 0, 0, 0, 0, 0}), {});
      },
      {"imager \"ap\"", "40000"});
}

TEST(GlBadInput, SettingsAreCheckedStrictly) {
  nlohmann::json scene = default_scene_json();
  scene["volume"] = {{"phantom", "shepp-logan"},
                     {"voxels", {16, 16, 16}},
                     {"extent", {{-100, -100, -100}, {100, 100, 100}}}};
  scene["render"] = {{"method", "gl"}, {"gl", {{"acumulator", "0-4-4"}}}};
  test::expect_error([&] { parse_scene(scene, "s.json"); }, {"s.json", "render.gl", "acumulator"});
  scene["render"] = {{"method", "exact"}, {"gl", {{"accumulator", "0-4-4"}}}};
  test::expect_error([&] { parse_scene(scene, "s.json"); }, {"render.gl", "belongs to method \"gl\""});
  scene["render"] = {{"method", "gl"}, {"gl", {{"accumulator", "0-4-5"}}}};
  test::expect_error([&] { parse_scene(scene, "s.json"); }, {"render.gl.accumulator", "0-4-5"});
  scene["render"] = {{"method", "gl"}, {"gl", {{"feed", "before-interpolation"}}}};
  test::expect_error([&] { parse_scene(scene, "s.json"); }, {"render.gl.feed", "8-bit"});
  scene["render"] = {
      {"method", "gl"},
      {"gl", {{"accumulator", "0-4-4"}, {"feed", "before-interpolation"}, {"filter", "linear"}}}};
  test::expect_error([&] { parse_scene(scene, "s.json"); }, {"render.gl.filter", "fig. 5.9"});
  scene["render"] = {{"method", "gl"}, {"gl", {{"slices_per_voxel", 3}}}};
  test::expect_error([&] { parse_scene(scene, "s.json"); }, {"render.gl.slices_per_voxel"});
  scene["render"] = {{"method", "gl"}, {"gl", {{"context", "glx"}}}};
  test::expect_error([&] { parse_scene(scene, "s.json"); }, {"render.gl.context", "glx"});
  scene["render"] = {{"method", "gl"}, {"gl", {{"accumulator", "2-3-3"}, {"mu_max_per_mm", 0.05}}}};
  const Scene ok = parse_scene(scene, "s.json");
  EXPECT_EQ(parse_gl_settings(ok.render.method_settings, "s.json").accumulator, "2-3-3");
}

TEST(GlBadInput, SettingsMadeInCodeAreCheckedByTheRenderer) {
  const Volume& v = phantom_volume();
  GlSettings zero = osmesa();
  zero.slices_per_voxel = 0;
  test::expect_error([&] { GlRenderer gl(v, zero); }, {"render.gl.slices_per_voxel"});
  GlSettings mid = osmesa();
  mid.rule = "midpoint";
  mid.filter = "nearest";
  test::expect_error([&] { GlRenderer gl(v, mid); }, {"render.gl.rule", "linear"});
  GlSettings before = osmesa("0-4-4", "before-interpolation");
  before.filter = "linear";
  test::expect_error([&] { GlRenderer gl(v, before); }, {"render.gl.filter", "fig. 5.9"});
}

TEST(GlContext, CallsFromAnotherThreadRenderTheSameImage) {
  // The context is released after each call, so another thread may bind it.
  const Volume& v = phantom_volume();
  const GlRenderer gl(v, osmesa());
  const View view = views()[1];
  const auto here = gl.render(view.imager, view.pose, {}).channel("U");
  std::vector<double> there;
  std::thread t([&] { there = gl.render(view.imager, view.pose, {}).channel("U"); });
  t.join();
  EXPECT_EQ(here, there);
}

TEST(GlCli, ContextFailureIsOneLineExitOneAndNoFile) {
  const auto dir = test::scratch_dir() / "gl_cli_context";
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  nlohmann::json scene = default_scene_json();
  scene["volume"] = {{"phantom", "shepp-logan"},
                     {"voxels", {16, 16, 16}},
                     {"extent", {{-100, -100, -100}, {100, 100, 100}}}};
  scene["render"] = {{"method", "gl"}, {"gl", {{"context", "egl"}}}};
  scene["output"] = {{"path", (dir / "out.exr").string()}};
  test::write_text(dir / "s.json", scene.dump());
  // No EGL vendor library: the EGL context cannot be created.
  const auto r =
      test::run_shell("__EGL_VENDOR_LIBRARY_FILENAMES=/nonexistent.json " + test::cli_path().string() +
                      " drr " + (dir / "s.json").string() + " -q 2>&1");
  EXPECT_EQ(r.exit_code, 1) << r.output;
  EXPECT_NE(r.output.find("gl context (egl)"), std::string::npos) << r.output;
  EXPECT_EQ(std::count(r.output.begin(), r.output.end(), '\n'), 1) << r.output;
  EXPECT_EQ(test::folder_entries(dir), std::vector<std::string>{"s.json"});
  // The same scene under OSMesa renders.
  scene["render"]["gl"]["context"] = "osmesa";
  test::write_text(dir / "s.json", scene.dump());
  const auto ok = test::run_cli("drr " + (dir / "s.json").string() + " -q");
  EXPECT_EQ(ok.exit_code, 0) << ok.output;
  EXPECT_TRUE(std::filesystem::exists(dir / "out.exr"));
}

TEST(GlRealCt, PelvisFloat32WithinOnePerMilleOfTrilinear) {
  const auto path = test::require_data("abdomen_pelvis_ct_3mm.nii.gz");
  Scene scene = read_scene_file(std::filesystem::path(DRRLAB_SOURCE_DIR) / "tests/scenes/pelvis_ap.json");
  scene.volume.file = path;
  const SceneData data = load_scene_data(scene);
  GlSettings settings = osmesa();
  const GlRenderer gl(*data.mu, settings);
  const TrilinearIntegrator tri(*data.mu);
  for (const Pose& pose :
       {scene.poses[0], test::euler_pose({3, -4, 2, 4, -6, 8}, scene.poses[0].center_w_mm)}) {
    const double e = test::relative_rms(gl.render(scene.imagers[0], pose, {}).channel("U"),
                                        tri.render(scene.imagers[0], pose, {}).channel("U"));
    std::printf("pelvis: U relative RMS vs trilinear %.3e\n", e);
    EXPECT_LT(e, 1e-3);
  }
}

}  // namespace
}  // namespace drrlab::gl
