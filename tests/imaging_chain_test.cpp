// Tests of the simulated imaging chain (src/registration/imaging_chain.h, docs/simulation.md): the exact
// inversion with everything off, Poisson statistics and seeding, the analytic chords of the clutter
// objects, the bias of eq. 2.23 in closed form, photon starvation (stiff), strict parsing, and the
// commands drrlab simulate and drrlab similarity end to end.
#include "registration/imaging_chain.h"

#include <gtest/gtest.h>
#include <tbb/global_control.h>

#include <cmath>
#include <fstream>
#include <limits>
#include <nlohmann/json.hpp>
#include <random>
#include <sstream>

#include "core/error.h"
#include "core/image.h"
#include "core/scene.h"
#include "pipeline/pipeline.h"
#include "tests/test_util.h"

namespace drrlab::registration {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;

// A 41 x 31 AP imager (odd, so that the central pixel lies on the central ray source -> detector centre).
Imager small_imager() { return test::ap_imager(41, 31, 2.0); }

std::vector<double> random_U(const Imager& im, double lo, double hi, uint64_t seed = 7) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> u(lo, hi);
  std::vector<double> U(static_cast<size_t>(im.cols) * im.rows);
  for (double& x : U) x = u(rng);
  return U;
}

double max_abs_diff(const std::vector<double>& a, const std::vector<double>& b) {
  double m = 0;
  for (size_t p = 0; p < a.size(); ++p) m = std::max(m, std::abs(a[p] - b[p]));
  return std::isfinite(m) ? m : std::numeric_limits<double>::infinity();
}

// A voxelised modified Shepp-Logan phantom seen by one AP imager of pixels^2, rendered by "trilinear", its
// simulation by "exact" with 2e4 photons.
json phantom_scene(int pixels, double spacing_mm) {
  json j = json::parse(R"({
    "scene": "drrlab-1",
    "volume": { "phantom": "shepp-logan-modified", "voxels": [40, 40, 40],
                "extent": [[-100, -100, -100], [100, 100, 100]], "supersampling": 2 },
    "imagers": [ { "name": "ap", "source": [0, -1000, 0],
      "detector": { "center": [0, 500, 0], "u": [1, 0, 0], "v": [0, 0, -1],
                    "pixels": [64, 64], "spacing": [5, 5] } } ],
    "poses": [ { "parameterization": "euler", "values": [1.5, -2, 0.5, 2, -1, 3], "center": [0, 10, 0] } ],
    "render": { "method": "trilinear" },
    "output": { "path": "unused.exr" },
    "simulation": { "method": "exact", "photons_per_pixel": 20000 }
  })");
  j["imagers"][0]["detector"]["pixels"] = {pixels, pixels};
  j["imagers"][0]["detector"]["spacing"] = {spacing_mm, spacing_mm};
  return j;
}

// That scene (as parsed, 64^2) with the given simulation section instead.
Scene scene_with(const json& simulation, bool include = true) {
  json j = phantom_scene(64, 5.0);
  j.erase("simulation");
  if (include) j["simulation"] = simulation;
  return parse_scene(j, "s.json");
}

TEST(ImagingChain, CleanChainInvertsExactly) {
  // Everything off but a non-trivial gain model (inverse square, vignetting, dark offset, k0): the
  // nominal gain equals the true one and there is no noise, so U_meas = U_ct to rounding.
  const Imager im = small_imager();
  const auto U_ct = random_U(im, 0.0, 8.0);
  SimulationSettings s;
  s.vignetting_fraction = 0.3;
  s.dark_offset_fraction = 0.05;
  s.k0 = 1.3;
  s.photons_per_pixel = 1e5;
  const SimulatedView v = simulate_view(U_ct, im, preset(ImageType::kClean, s), 1, true);
  EXPECT_EQ(v.clamped_pixels, 0);
  EXPECT_TRUE(max_abs_diff(v.U, U_ct) < 1e-12) << max_abs_diff(v.U, U_ct);
  ASSERT_EQ(v.intensity.size(), U_ct.size());
  // The central pixel: I = N0 exp(-k0 U) + b with b = f_b N0 (x = 0 there).
  const size_t centre = static_cast<size_t>(15) * 41 + 20;
  EXPECT_NEAR(v.intensity[centre], 1e5 * std::exp(-1.3 * U_ct[centre]) + 0.05 * 1e5, 1e-9);
  // The defaults are a clean image too.
  const SimulatedView d = simulate_view(U_ct, im, SimulationSettings{}, 1);
  EXPECT_TRUE(max_abs_diff(d.U, U_ct) < 1e-12) << max_abs_diff(d.U, U_ct);
}

TEST(ImagingChain, GainMapsReplaceTheCalibrationOrTheImager) {
  // simulation.gain_maps in memory. The parametric model's own maps (imager_gain_maps) change nothing.
  // Maps with 1.1 Ib and 1.2 k0 as the calibration (step 4 only): U_meas = (k0 U + log 1.1) / (1.2 k0),
  // the calibration's error in closed form. The same maps as the imager too: the chain inverts again.
  const Imager im = small_imager();
  const auto U_ct = random_U(im, 0.0, 6.0);
  SimulationSettings s;
  s.vignetting_fraction = 0.3;
  s.dark_offset_fraction = 0.05;
  s.k0 = 1.3;
  s.photons_per_pixel = 1e5;
  GainMaps maps = imager_gain_maps(im, s);
  EXPECT_EQ(maps.k0, 1.3);
  const ParametricGain gain(im, s);
  EXPECT_EQ(maps.Ib[3 * 41 + 7], gain.Ib(7, 3));
  EXPECT_EQ(maps.btot[3 * 41 + 7], gain.btot(7));
  SimulationSettings with = s;
  with.gain_maps["ap"] = {"maps.json", std::make_shared<GainMaps>(maps)};
  EXPECT_LT(max_abs_diff(simulate_view(U_ct, im, with, 1).U, U_ct), 1e-12);
  for (double& x : maps.Ib) x *= 1.1;
  maps.k0 = 1.2 * s.k0;
  with.gain_maps["ap"].maps = std::make_shared<GainMaps>(maps);
  const auto calibrated = simulate_view(U_ct, im, with, 1).U;
  for (size_t p = 0; p < U_ct.size(); ++p)
    ASSERT_NEAR(calibrated[p], (s.k0 * U_ct[p] + std::log(1.1)) / (1.2 * s.k0), 1e-12);
  with.gain_maps_role = GainMapsRole::kImager;
  EXPECT_LT(max_abs_diff(simulate_view(U_ct, im, with, 1).U, U_ct), 1e-12);
  EXPECT_EQ(imager_gain_maps(im, with).k0, 1.2 * s.k0);
  // An imager of another size fails naming the field.
  Imager other = im;
  other.cols = 40;
  test::expect_error([&] { simulate_view(std::vector<double>(40 * 31, 0.0), other, with, 1); },
                     {"simulation.gain_maps.imagers.ap", "41 x 31"});
  // to_json writes the section back.
  const json j = to_json(with);
  EXPECT_EQ(j["gain_maps"]["role"], "imager");
  EXPECT_EQ(j["gain_maps"]["imagers"]["ap"], "maps.json");
}

TEST(ImagingChain, CleanChainWithClutterAddsTheClutterExactly) {
  const Imager im = small_imager();
  const auto U_ct = random_U(im, 0.0, 6.0);
  Scene scene = scene_with(json::object());
  scene.imagers = {im};
  SimulationSettings s;
  s.clutter = true;
  s.clutter_objects = default_clutter(scene);
  ASSERT_FALSE(s.clutter_objects.empty());
  const std::vector<double> clutter = clutter_image(s.clutter_objects, im);
  double clutter_max = 0;
  for (double x : clutter) clutter_max = std::max(clutter_max, x);
  EXPECT_TRUE(clutter_max > 0.2) << clutter_max;  // the table alone adds 0.2
  const SimulatedView v = simulate_view(U_ct, im, s, 1);
  std::vector<double> expected(U_ct.size());
  for (size_t p = 0; p < U_ct.size(); ++p) expected[p] = U_ct[p] + clutter[p];
  EXPECT_TRUE(max_abs_diff(v.U, expected) < 1e-12) << max_abs_diff(v.U, expected);
  // The `out` overload keeps U_clutter for the next call with the same imager and objects, and
  // recomputes it for another imager.
  SimulatedView reused;
  simulate_view(U_ct, im, s, 1, reused);
  EXPECT_EQ(reused.clutter_U, clutter);
  EXPECT_EQ(reused.U, v.U);
  simulate_view(U_ct, im, s, 1, reused);
  EXPECT_EQ(reused.U, v.U);
  Imager moved = im;
  moved.source_w_mm.x() += 30.0;
  simulate_view(U_ct, moved, s, 1, reused);
  EXPECT_EQ(reused.clutter_U, clutter_image(s.clutter_objects, moved));
  EXPECT_NE(reused.clutter_U, clutter);
}

TEST(ImagingChain, PoissonCountsHaveTheExpectedMeanAndVariance) {
  // A constant U over 201 x 201 pixels: each count is Poisson of mean lambda_p = Ib_p e^{-U} (Ib = N0 at
  // the detector centre), so z_p = (I_p - lambda_p) / sqrt(lambda_p) has mean 0 and variance 1; with
  // n = 40401 pixels the sample mean is within 4 / sqrt(n) = 0.02 and the sample variance within
  // 4 sqrt((2 + 1 / lambda) / n) <= 0.03 (4 standard errors). Means of ~4.4 (the multiplication
  // sampler, where also the fraction of zero counts must be the mean of e^{-lambda_p}), ~147 and ~1e6
  // (the transformed rejection sampler).
  const Imager im = test::ap_imager(201, 201, 1.0);
  const double n = 201.0 * 201.0;
  for (const auto& [N0, U] : {std::pair{400.0, 4.5}, std::pair{400.0, 1.0}, std::pair{1e6, 0.0}}) {
    const std::vector<double> U_ct(201 * 201, U);
    SimulationSettings s;
    s.photons_per_pixel = N0;
    s.poisson_noise = true;
    const SimulatedView v = simulate_view(U_ct, im, s, 42, true);
    SimulationSettings clean = s;
    clean.poisson_noise = false;
    const SimulatedView expected = simulate_view(U_ct, im, clean, 42, true);
    EXPECT_NEAR(expected.intensity[100 * 201 + 100], N0 * std::exp(-U), 1e-9 * N0);
    double sum = 0, sum2 = 0, zeros = 0, p_zero = 0;
    for (size_t p = 0; p < U_ct.size(); ++p) {
      ASSERT_EQ(v.intensity[p], std::round(v.intensity[p]));  // whole photons
      const double lambda = expected.intensity[p];
      const double z = (v.intensity[p] - lambda) / std::sqrt(lambda);
      sum += z;
      sum2 += z * z;
      zeros += v.intensity[p] == 0;
      p_zero += std::exp(-lambda);
    }
    const double mean = sum / n, var = sum2 / n - mean * mean;
    EXPECT_TRUE(std::abs(mean) < 0.02) << N0 << " " << U << ": " << mean;
    EXPECT_TRUE(std::abs(var - 1.0) < 0.03) << N0 << " " << U << ": " << var;
    EXPECT_TRUE(std::abs(zeros - p_zero) / n < 4 * std::sqrt(std::max(p_zero / n, 1e-9) / n))
        << zeros / n << " vs " << p_zero / n;
  }
}

TEST(ImagingChain, NoiseDependsOnTheSeedOnlyNotOnThreads) {
  const Imager im = test::ap_imager(64, 48, 2.0);
  const auto U_ct = random_U(im, 0.5, 3.0);
  SimulationSettings s = preset(ImageType::kNoisy, SimulationSettings{});
  const SimulatedView a = simulate_view(U_ct, im, s, 5);
  const SimulatedView b = simulate_view(U_ct, im, s, 5);
  const SimulatedView c = simulate_view(U_ct, im, s, 6);
  SimulatedView one;
  {
    tbb::global_control single(tbb::global_control::max_allowed_parallelism, 1);
    one = simulate_view(U_ct, im, s, 5);
  }
  EXPECT_EQ(a.U, b.U);
  EXPECT_EQ(a.U, one.U);
  size_t differ = 0;
  for (size_t p = 0; p < a.U.size(); ++p) differ += a.U[p] != c.U[p];
  EXPECT_GT(differ, a.U.size() / 2);
  EXPECT_NE(view_seed(1, 0), view_seed(1, 1));
  EXPECT_NE(view_seed(1, 0), view_seed(2, 0));
}

TEST(ImagingChain, SlabAddsMuTimesThicknessOnTheCentralRay) {
  const Imager im = small_imager();  // source (0, -1000, 0), detector centre (0, 500, 0)
  const Vec3 a = im.source_w_mm, b = im.center_w_mm;
  ClutterBox slab;
  slab.center_w_mm = Vec3(0, 150, 0);
  slab.size_mm = Vec3(800, 20, 600);  // 20 mm thick along the central ray (y)
  slab.mu_per_mm = 0.01;
  EXPECT_NEAR(chord_length_mm(slab, a, b), 20.0, 1e-12);
  // Turned 30 deg about z: the central ray crosses it over 20 / cos 30.
  slab.rotation_deg = Vec3(0, 0, 30);
  EXPECT_NEAR(chord_length_mm(slab, a, b), 20.0 / std::cos(30 * kDegToRad), 1e-12);
  slab.rotation_deg = Vec3::Zero();
  // Segments ending inside it, starting inside it, and missing it.
  EXPECT_NEAR(chord_length_mm(slab, a, Vec3(0, 145, 0)), 5.0, 1e-12);
  EXPECT_NEAR(chord_length_mm(slab, Vec3(0, 155, 0), b), 5.0, 1e-12);
  EXPECT_EQ(chord_length_mm(slab, a, Vec3(0, 100, 0)), 0.0);
  EXPECT_EQ(chord_length_mm(slab, Vec3(500, -1000, 0), Vec3(500, 500, 0)), 0.0);  // beside it
  // Through clutter_image: the central pixel's ray is the central ray.
  Clutter c;
  c.boxes = {slab};
  const auto U = clutter_image(c, im);
  EXPECT_NEAR(U[static_cast<size_t>(15) * 41 + 20], 0.01 * 20.0, 1e-14);
}

TEST(ImagingChain, WireChordsAreAnalytic) {
  ClutterWire wire;  // along x through (0, 0, 0), radius 1.5 mm, 100 mm long
  wire.a_w_mm = Vec3(-50, 0, 0);
  wire.b_w_mm = Vec3(50, 0, 0);
  wire.radius_mm = 1.5;
  wire.mu_per_mm = 0.3;
  const Vec3 src(0, -1000, 0);
  // Through the axis, perpendicular: the diameter.
  EXPECT_NEAR(chord_length_mm(wire, src, Vec3(0, 500, 0)), 3.0, 1e-12);
  // At impact distance d (a ray along y offset in z): 2 sqrt(r^2 - d^2).
  for (double d : {0.5, 1.0, 1.4999}) {
    const double expected = 2.0 * std::sqrt(1.5 * 1.5 - d * d);
    EXPECT_NEAR(chord_length_mm(wire, Vec3(10, -1000, d), Vec3(10, 500, d)), expected, 1e-12) << d;
  }
  EXPECT_EQ(chord_length_mm(wire, Vec3(0, -1000, 1.6), Vec3(0, 500, 1.6)), 0.0);
  EXPECT_EQ(chord_length_mm(wire, Vec3(60, -1000, 0), Vec3(60, 500, 0)), 0.0);  // past its end
  // Along the axis inside it: the length of the wire, clipped to the segment.
  EXPECT_NEAR(chord_length_mm(wire, Vec3(-200, 0, 0.5), Vec3(200, 0, 0.5)), 100.0, 1e-12);
  EXPECT_NEAR(chord_length_mm(wire, Vec3(0, 0, 0.5), Vec3(200, 0, 0.5)), 50.0, 1e-12);
  // Oblique through the axis at 45 deg in the x-y plane: 2 r / sin 45.
  EXPECT_NEAR(chord_length_mm(wire, Vec3(-100, -100, 0), Vec3(100, 100, 0)), 3.0 * std::sqrt(2.0), 1e-12);
  // Stiff: a 0.05 mm wire seen from 1 m, impact 0.03 mm: 2 sqrt(0.05^2 - 0.03^2) = 0.08 mm.
  wire.radius_mm = 0.05;
  EXPECT_NEAR(chord_length_mm(wire, Vec3(3, -1000, 0.03), Vec3(3, 500, 0.03)), 0.08, 1e-12);
  // Through clutter_image, on the central ray of the AP imager (wire 1.5 mm, mu 0.3).
  wire.radius_mm = 1.5;
  Clutter c;
  c.wires = {wire};
  const Imager im = small_imager();
  EXPECT_NEAR(clutter_image(c, im)[static_cast<size_t>(15) * 41 + 20], 0.3 * 3.0, 1e-12);
  // Anatomy: a sphere of radius 10 mm and mu 0.05 / mm on the central ray adds 0.05 * 20.
  Clutter e;
  e.ellipsoids = {test::make(Vec3(0, 40, 0), Vec3(10, 10, 10), 0.05)};
  EXPECT_NEAR(clutter_image(e, im)[static_cast<size_t>(15) * 41 + 20], 1.0, 1e-12);
}

TEST(ImagingChain, MultiplicativeBiasIsAnAdditiveFieldInU) {
  // With only W (bias_offset_fraction 0) and no noise: U_meas = U_ct - log(W(x, y)) / k0, W of the
  // header. At the detector centre W = 1, at the column edge x = 1 (row centre) W = 1 + g (0.5 + 0.2).
  const Imager im = small_imager();
  const auto U_ct = random_U(im, 0.0, 5.0);
  SimulationSettings s = preset(ImageType::kBiased, SimulationSettings{});
  s.bias_gain_amplitude = 0.3;
  s.bias_offset_fraction = 0.0;
  s.k0 = 1.2;  // lambda >= 1e4 exp(-6): nothing clamped
  const SimulatedView v = simulate_view(U_ct, im, s, 1);
  double worst = 0;
  for (int r = 0; r < im.rows; ++r)
    for (int c = 0; c < im.cols; ++c) {
      const double x = (c - 20.0) / 20.0, y = (r - 15.0) / 15.0;
      const double W = 1 + 0.3 * (0.5 * x + 0.3 * y + 0.2 * (x * x - y * y));
      const size_t p = static_cast<size_t>(r) * im.cols + c;
      worst = std::max(worst, std::abs(v.U[p] - (U_ct[p] - std::log(W) / 1.2)));
    }
  EXPECT_TRUE(worst < 1e-12) << worst;
  EXPECT_EQ(v.clamped_pixels, 0);
  // The additive part is >= 0 (veiling glare, 0 only at the corner x = 1, y = -1 where beta = -1): it
  // lowers U everywhere else.
  s.bias_offset_fraction = 0.3;
  s.bias_gain_amplitude = 0.0;
  const SimulatedView o = simulate_view(U_ct, im, s, 1);
  EXPECT_NEAR(o.U[40], U_ct[40], 1e-12);
  for (size_t p = 0; p < U_ct.size(); ++p) {
    if (p == 40) continue;
    ASSERT_LT(o.U[p], U_ct[p]) << p;
  }
}

TEST(ImagingChain, PhotonStarvationIsClampedAndCounted) {
  // Stiff: U so large that no photon arrives (exp(-1000) underflows to 0) and U = 50 (lambda ~ 2e-18):
  // never a logarithm of <= 0, U_meas = log(Ib / eps) / k0, and the pixels counted; under FP traps.
  const Imager im = small_imager();
  std::vector<double> U_ct = random_U(im, 0.0, 3.0);
  size_t starved = 0;
  for (size_t p = 0; p < U_ct.size(); p += 3, ++starved) U_ct[p] = (p % 2) ? 1000.0 : 50.0;
  const size_t centre = static_cast<size_t>(15) * 41 + 20;  // not a multiple of 3
  U_ct[centre] = 1000.0;
  ++starved;
  test::FpTrap trap;
  for (ImageType type : kImageTypes) {
    SimulationSettings s = preset(type, SimulationSettings{});
    s.bias_offset_fraction = 0.0;  // B would lift starved pixels above the floor
    const SimulatedView v = simulate_view(U_ct, im, s, 3);
    for (double u : v.U) ASSERT_TRUE(std::isfinite(u));
    if (type == ImageType::kClean) {
      EXPECT_EQ(v.clamped_pixels, static_cast<int64_t>(starved));
      // The central pixel's Ib is N0: U_meas = log(N0 / 0.5); elsewhere Ib < N0.
      EXPECT_NEAR(v.U[centre], std::log(1e4 / 0.5), 1e-12);
      for (size_t p = 0; p < U_ct.size(); ++p) {
        if (U_ct[p] >= 50) {
          EXPECT_TRUE(v.U[p] > 9.0 && v.U[p] < std::log(1e4 / 0.5) + 1e-9) << v.U[p];
        }
      }
    } else {
      EXPECT_GE(v.clamped_pixels, static_cast<int64_t>(starved));
    }
  }
  // Every pixel starved, with the bias: still finite.
  const std::vector<double> all(U_ct.size(), std::numeric_limits<double>::max());
  const SimulatedView v = simulate_view(all, im, preset(ImageType::kNoisy, SimulationSettings{}), 3);
  for (double u : v.U) ASSERT_TRUE(std::isfinite(u));
}

TEST(ImagingChain, SettingsParseStrictlyAndRoundTrip) {
  // Absent: the defaults (clean), with the default clutter ready for the cluttered preset.
  const SimulationSettings d = parse_simulation_settings(scene_with(json(), false));
  EXPECT_EQ(d.method, "exact");
  EXPECT_FALSE(d.poisson_noise || d.bias || d.clutter);
  EXPECT_EQ(d.clutter_objects.boxes.size(), 1u);
  EXPECT_EQ(d.clutter_objects.wires.size(), 1u);
  EXPECT_EQ(d.clutter_objects.ellipsoids.size(), 2u);
  const json given = json::parse(R"({
    "method": "analytic", "seed": 12, "photons_per_pixel": 2500, "k0": 0.9, "vignetting_fraction": 0.2,
    "dark_offset_fraction": 0.01, "poisson_noise": true, "bias": true, "bias_gain_amplitude": 0.1,
    "bias_offset_fraction": 0.2, "clutter": true, "clamp_counts": 1,
    "clutter_objects": {
      "boxes": [ { "center_mm": [0, 200, 0], "size_mm": [500, 10, 500], "mu_per_mm": 0.02,
                   "rotation_deg": [0, 0, 5] } ],
      "wires": [ { "from_mm": [-50, 0, 0], "to_mm": [50, 0, 10], "radius_mm": 0.5, "mu_per_mm": 0.4 } ],
      "ellipsoids": [ { "center_mm": [10, 0, 0], "semi_axes_mm": [5, 6, 7], "density_per_mm": 0.03 } ] }
  })");
  const SimulationSettings s = parse_simulation_settings(scene_with(given));
  EXPECT_EQ(s.method, "analytic");
  EXPECT_EQ(s.seed, 12u);
  EXPECT_EQ(s.photons_per_pixel, 2500);
  EXPECT_TRUE(s.poisson_noise && s.bias && s.clutter);
  ASSERT_EQ(s.clutter_objects.wires.size(), 1u);
  EXPECT_EQ(s.clutter_objects.wires[0].radius_mm, 0.5);
  EXPECT_EQ(s.clutter_objects.boxes[0].rotation_deg.z(), 5.0);
  // to_json reads back to the same settings.
  const SimulationSettings back = parse_simulation_settings(scene_with(to_json(s)));
  EXPECT_EQ(to_json(back), to_json(s));
}

TEST(ImagingChainBadInput, ErrorsNameTheField) {
  auto bad = [](const json& sim, const std::vector<std::string>& needles) {
    test::expect_error([&] { parse_simulation_settings(scene_with(sim)); }, needles);
  };
  bad({{"photon_per_pixel", 100}}, {"s.json", "simulation.photon_per_pixel", "unknown field"});
  bad({{"photons_per_pixel", -5}}, {"s.json", "simulation.photons_per_pixel", "> 0"});
  bad({{"photons_per_pixel", 0}}, {"simulation.photons_per_pixel"});
  bad({{"k0", std::nan("")}}, {"simulation.k0", "finite"});
  bad({{"photons_per_pixel", std::numeric_limits<double>::infinity()}}, {"simulation.photons_per_pixel"});
  bad({{"bias_gain_amplitude", 1.0}}, {"simulation.bias_gain_amplitude", "< 1"});
  bad({{"vignetting_fraction", -0.1}}, {"simulation.vignetting_fraction"});
  bad({{"clamp_counts", 0}}, {"simulation.clamp_counts"});
  bad({{"poisson_noise", 1}}, {"simulation.poisson_noise", "true or false"});
  bad({{"seed", -1}}, {"simulation.seed"});
  bad({{"seed", 1.5}}, {"simulation.seed", "integer"});
  bad({{"method", "nonesuch"}}, {"simulation.method", "unknown method"});
  bad({{"method", "transgraph"}}, {"simulation.method", "precomputed"});
  bad({{"method", "exact"}, {"step_voxels", 0}}, {"simulation.step_voxels"});
  bad(json::array(), {"simulation", "object"});
  bad(json::parse(R"({"clutter_objects": {"wires": [{"from_mm": [0, 0, 0], "to_mm": [1, 0, 0],
                                                       "mu_per_mm": 1}]}})"),
      {"simulation.clutter_objects.wires[0].radius_mm", "missing"});
  bad(json::parse(R"({"clutter_objects": {"wires": [{"from_mm": [0, 0, 0], "to_mm": [0, 0, 0],
                                                       "radius_mm": 1, "mu_per_mm": 1}]}})"),
      {"simulation.clutter_objects.wires[0].to_mm"});
  bad(json::parse(R"({"clutter_objects": {"boxes": [{"center_mm": [0, 0, 0], "size_mm": [1, -1, 1],
                                                       "mu_per_mm": 1}]}})"),
      {"simulation.clutter_objects.boxes[0].size_mm"});
  bad(json::parse(R"({"clutter_objects": {"boxes": [{"center_mm": [0, 0, 0], "size_mm": [1, 1, 1],
                                                       "mu": 1}]}})"),
      {"simulation.clutter_objects.boxes[0].mu"});
  bad(json::parse(R"({"clutter_objects": {"ellipsoids": [{"center_mm": [0, 0, 0], "semi_axes_mm": [1, 1, 1],
                                                            "density_per_mm": 0.1, "rotation": [0, 0, 0]}]}})"),
      {"simulation.clutter_objects.ellipsoids[0].rotation", "unknown"});
  bad(json::parse(R"({"clutter_objects": {"tables": []}})"),
      {"simulation.clutter_objects.tables", "unknown"});
  // The scene renders "trilinear"; simulating with it is registering to its own model.
  const Scene scene = scene_with({{"method", "trilinear"}});
  test::expect_error([&] { require_distinct_model(scene, parse_simulation_settings(scene)); },
                     {"s.json", "simulation.method", "render.method"});
  // simulate_view's own checks.
  SimulationSettings s;
  s.photons_per_pixel = -1;
  test::expect_error([&] { simulate_view(std::vector<double>(41 * 31), small_imager(), s, 1); },
                     {"simulation.photons_per_pixel"});
  test::expect_error([&] { simulate_view(std::vector<double>(5), small_imager(), SimulationSettings{}, 1); },
                     {"U_ct", "41 x 31"});
}

TEST(ImagingChain, PresetsSetOnlyTheSwitches) {
  SimulationSettings base;
  base.photons_per_pixel = 123;
  base.bias_gain_amplitude = 0.11;
  for (ImageType t : kImageTypes) {
    const SimulationSettings s = preset(t, base);
    EXPECT_EQ(s.photons_per_pixel, 123);
    EXPECT_EQ(s.bias_gain_amplitude, 0.11);
    EXPECT_EQ(s.bias, t != ImageType::kClean);
    EXPECT_EQ(s.poisson_noise, t == ImageType::kNoisy || t == ImageType::kCluttered);
    EXPECT_EQ(s.clutter, t == ImageType::kCluttered);
    EXPECT_EQ(parse_image_type(to_string(t), "x"), t);
  }
  test::expect_error([] { parse_image_type("dirty", "--type"); }, {"--type", "dirty"});
}

// ---------------------------------------------------------------------------------
// The commands
// ---------------------------------------------------------------------------------

fs::path write_scene(const fs::path& dir, const json& j) {
  const fs::path p = dir / "scene.json";
  test::write_text(p, j.dump(2));
  return p;
}

TEST(SimulateCli, WritesTheMeasuredImageWithItsTruthPose) {
  const fs::path dir = test::scratch_dir();
  json j = phantom_scene(48, 6.0);
  const fs::path scene_path = write_scene(dir, j);
  const auto r = test::run_cli("simulate " + scene_path.string() + " --out " + (dir / "m.exr").string() +
                               " --raw " + (dir / "raw.exr").string() + " --quiet");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const auto parts = read_exr(dir / "m.exr");
  ASSERT_EQ(parts.size(), 1u);
  EXPECT_EQ(parts[0].name, "ap");
  EXPECT_EQ(parts[0].image.names, std::vector<std::string>{"U"});
  // drrlab.truth_pose parses back to poses[0].
  const json pose_json = json::parse(parts[0].attributes.at("drrlab.truth_pose"));
  const Pose truth = parse_pose_json(pose_json, "m.exr", "drrlab.truth_pose");
  const Scene scene = read_scene_file(scene_path);
  EXPECT_EQ(truth.values, scene.poses[0].values);
  EXPECT_EQ(truth.center_w_mm, scene.poses[0].center_w_mm);
  EXPECT_EQ(truth.parameterization, scene.poses[0].parameterization);
  EXPECT_EQ(json::parse(parts[0].attributes.at("drrlab.simulation"))["photons_per_pixel"], 20000.0);
  EXPECT_EQ(parts[0].attributes.count("drrlab.scene"), 1u);
  EXPECT_EQ(parts[0].attributes.count("drrlab.version"), 1u);
  // The defaults are clean: U is the exact caster's DRR at the truth pose (to float32).
  const SimulationSettings s = parse_simulation_settings(scene);
  const SceneData data = load_scene_data(scene);
  const SimulationRenderer renderer(scene, s, data);
  std::vector<double> U_ct;
  renderer.render_U(scene.imagers[0], scene.poses[0], U_ct);
  double peak = 0;
  for (double u : U_ct) peak = std::max(peak, u);
  EXPECT_TRUE(peak > 1.0) << peak;
  EXPECT_TRUE(max_abs_diff(parts[0].image.channel("U"), U_ct) < 1e-6 * peak);
  const auto raw = read_exr(dir / "raw.exr");
  ASSERT_EQ(raw.size(), 1u);
  EXPECT_EQ(raw[0].image.names, std::vector<std::string>{"I"});
  EXPECT_EQ(raw[0].attributes.at("drrlab.truth_pose"), parts[0].attributes.at("drrlab.truth_pose"));

  // Noisy: the seed decides the image; --seed overrides simulation.seed.
  j["simulation"]["poisson_noise"] = true;
  write_scene(dir, j);
  for (const char* name : {"n1.exr", "n2.exr"})
    ASSERT_EQ(test::run_cli("simulate " + scene_path.string() + " --out " + (dir / name).string() + " -q")
                  .exit_code,
              0);
  ASSERT_EQ(test::run_cli("simulate " + scene_path.string() + " --seed 9 --out " + (dir / "n3.exr").string() +
                          " -q")
                .exit_code,
            0);
  const auto n1 = read_exr(dir / "n1.exr"), n2 = read_exr(dir / "n2.exr"), n3 = read_exr(dir / "n3.exr");
  EXPECT_EQ(n1[0].image.channel("U"), n2[0].image.channel("U"));
  EXPECT_NE(n1[0].image.channel("U"), n3[0].image.channel("U"));
}

TEST(SimulateCli, BadInputFailsWithOneLineAndNoFile) {
  const fs::path dir = test::scratch_dir();
  auto expect_failure = [&](const json& j, const std::string& needle, const std::string& extra = "") {
    const fs::path scene_path = write_scene(dir, j);
    const auto r = test::run_cli("simulate " + scene_path.string() + " --out " + (dir / "m.exr").string() +
                                 extra + " -q");
    EXPECT_EQ(r.exit_code, 1) << r.output;
    EXPECT_EQ(std::count(r.output.begin(), r.output.end(), '\n'), 1) << r.output;
    EXPECT_NE(r.output.find(needle), std::string::npos) << "expected '" << needle << "' in: " << r.output;
    EXPECT_EQ(test::folder_entries(dir), std::vector<std::string>{"scene.json"});
  };
  json j = phantom_scene(16, 20.0);
  j["simulation"]["photons"] = 5;
  expect_failure(j, "simulation.photons: unknown field");
  j = phantom_scene(16, 20.0);
  j["simulation"]["photons_per_pixel"] = -5;
  expect_failure(j, "simulation.photons_per_pixel");
  j = phantom_scene(16, 20.0);
  j["simulation"]["method"] = "trilinear";  // render.method too
  expect_failure(j, "simulation.method");
  j = phantom_scene(16, 20.0);
  expect_failure(j, "--raw: must end in .exr", " --raw " + (dir / "raw.png").string());
  const auto r = test::run_cli("simulate " + (dir / "missing.json").string() + " --out " +
                               (dir / "m.exr").string() + " -q");
  EXPECT_EQ(r.exit_code, 1);
  EXPECT_NE(r.output.find("missing.json"), std::string::npos) << r.output;
}

TEST(SimilarityCli, CleanCurvesPeakAtTheTruth) {
  const fs::path dir = test::scratch_dir();
  const fs::path scene_path = write_scene(dir, phantom_scene(64, 5.0));
  const fs::path out = dir / "sim";
  const auto r = test::run_cli("similarity " + scene_path.string() + " --out-dir " + out.string() +
                               " --steps 5 --quiet");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  // Rows: 1 imager x 4 image types x 3 metrics x 6 parameters x 5 offsets, and the header.
  std::ifstream in(out / "similarity.csv");
  std::string line;
  std::getline(in, line);
  EXPECT_EQ(line, "imager,image_type,metric,parameter,offset,value");
  int rows = 0;
  std::map<std::string, std::pair<double, double>> best;  // clean nc: parameter -> (offset, value)
  while (std::getline(in, line)) {
    ++rows;
    std::stringstream ss(line);
    std::vector<std::string> cells;
    for (std::string c; std::getline(ss, c, ',');) cells.push_back(c);
    ASSERT_EQ(cells.size(), 6u) << line;
    const double offset = std::stod(cells[4]), value = std::stod(cells[5]);
    ASSERT_TRUE(std::isfinite(value) && value <= 1.0 && value >= -1.0) << line;
    if (cells[1] == "clean" && cells[2] == "nc") {
      auto it = best.find(cells[3]);
      if (it == best.end() || value > it->second.second) best[cells[3]] = {offset, value};
    }
  }
  EXPECT_EQ(rows, 4 * 4 * 6 * 5);  // image types x metrics (nc, slnc, vlnc, gc) x parameters x steps
  ASSERT_EQ(best.size(), 6u);
  for (const auto& [param, peak] : best) {
    EXPECT_EQ(peak.first, 0.0) << param;
    // The exact caster's image against trilinear DRRs of 5 mm voxels: 0.996.
    EXPECT_TRUE(peak.second > 0.99) << param << " " << peak.second;
  }
  const auto entries = test::folder_entries(out);
  EXPECT_EQ(entries.size(), 2u + 4u * 4u) << r.output;  // the CSVs and one PNG per (type, metric)
  EXPECT_TRUE(fs::exists(out / "ap_cluttered_vlnc.png"));
  EXPECT_NE(r.output.find("peak"), std::string::npos) << r.output;
}

TEST(SimilarityCli, BadOptionsFail) {
  const fs::path dir = test::scratch_dir();
  const fs::path scene_path = write_scene(dir, phantom_scene(16, 20.0));
  for (const char* opt : {"--steps 4", "--window 4", "--metrics nc,foo"}) {
    const auto r = test::run_cli("similarity " + scene_path.string() + " --out-dir " + (dir / "o").string() +
                                 " " + opt + " -q");
    EXPECT_EQ(r.exit_code, 1) << opt << ": " << r.output;
    EXPECT_EQ(std::count(r.output.begin(), r.output.end(), '\n'), 1) << r.output;
    EXPECT_FALSE(fs::exists(dir / "o" / "similarity.csv"));
  }
}

}  // namespace
}  // namespace drrlab::registration
