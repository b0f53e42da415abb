// drrlab: the simulated imaging chain. It turns the clean line-integral image of a CT at its truth
// pose into the image a registration would see after a real X-ray imager and its calibration, so that
// registration can be tested against an image that is not its own model (docs/simulation.md).
//
// One imager at a time, per pixel ray p0 -> p3 (source -> pixel centre, Imager::pixel_center_w):
//   1. Clutter. World-fixed objects that do not move with the CT add their exact line integrals:
//          U_tot = U_ct + U_clutter,
//      boxes (a table), solid cylinders (a wire) and ellipsoids (other anatomy, core/phantom.h).
//   2. Gain and photon counting (seed eq. 3.7 and eq. 6.22). The expected count is
//          lambda = Ib(r) exp(-k0 U_tot),   Ib(r) = N0 (|c - p0| / |p3 - p0|)^2 V(r),
//      eq. 3.7 with f0 = N0 (photons_per_pixel, the unattenuated count at the detector centre c) and
//      r0 = |c - p0|, times the vignetting V(r) = 1 - v (rho / rho_corner)^2 (rho the pixel's distance
//      from c on the detector). The intensity is eq. 6.22,
//          I = n + b(r),   b(r) = f_b N0 (1 + x / 2),
//      n = lambda (poisson_noise false) or a Poisson draw of mean lambda; x, y in [-1, 1] are the pixel's
//      column and row scaled to the detector's edges. Intensities are in photon counts.
//   3. Bias (seed eq. 2.23), what the calibration does not know:
//          I' = W I + B,   W = 1 + g w(x, y),   B = f_B <I> (1 + beta(x, y)),
//          w = 0.5 x + 0.3 y + 0.2 (x^2 - y^2),   beta = 0.5 y - 0.3 x + 0.2 x y   (|w|, |beta| <= 1),
//      <I> the mean over the image of the expected intensity lambda + b (so B >= 0: veiling glare,
//      scatter), g = bias_gain_amplitude, f_B = bias_offset_fraction.
//   4. Back to the U domain (seed eq. 6.35) with the calibrated (nominal) gain and offset, which equal
//      the true Ib and b (the residual bias and the noise stay):
//          U_meas = -log(max(I' - b, eps) / Ib) / k0,   eps = clamp_counts.
//      A pixel with I' - b < eps (photon starvation, or no photon at all) is clamped to eps and counted:
//      never a logarithm of a value <= 0; U_meas <= log(Ib / eps) / k0.
// With poisson_noise, bias and clutter off the chain inverts exactly: U_meas = U_ct to rounding
// (~1e-14) wherever lambda >= eps.
//
// Noise is drawn per row from std::mt19937_64 seeded by a hash of (seed, row), so an image depends on
// its seed only, never on the thread count; the Poisson sampler is the chain's own (exact: Knuth's
// multiplication below a mean of 10, Hoermann's PTRS above), a few times faster than
// std::poisson_distribution, whose set-up per mean costs several lgamma calls.
#pragma once

#include <cstdint>
#include <memory>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "core/image.h"
#include "core/imaging_model.h"
#include "core/phantom.h"

namespace drrlab {
struct Scene;
struct SceneData;
class Renderer;
class ProgressReporter;
}  // namespace drrlab

namespace drrlab::registration {

// ---------------------------------------------------------------------------------
// Clutter: world-fixed objects (step 1)
// ---------------------------------------------------------------------------------

// A box of uniform mu (a table): centre, full edge lengths along its axes, the axes the columns of
// R = Rz Ry Rx of rotation_deg (the ellipsoids' convention, core/phantom.h).
struct ClutterBox {
  Vec3 center_w_mm = Vec3::Zero();
  Vec3 size_mm = Vec3::Ones();
  Vec3 rotation_deg = Vec3::Zero();
  double mu_per_mm = 0.0;
};

// A solid cylinder of uniform mu (a wire) from a to b with flat ends.
struct ClutterWire {
  Vec3 a_w_mm = Vec3::Zero(), b_w_mm = Vec3::UnitZ();
  double radius_mm = 1.0;
  double mu_per_mm = 0.0;
};

struct Clutter {
  std::vector<ClutterBox> boxes;
  std::vector<ClutterWire> wires;
  std::vector<Ellipsoid> ellipsoids;  // in the world frame (EllipsoidPhantom's convention)
  bool empty() const { return boxes.empty() && wires.empty() && ellipsoids.empty(); }
};

// Exact length (mm) of the segment a -> b inside the box / the cylinder (0 when it misses).
double chord_length_mm(const ClutterBox& box, const Vec3& a_w, const Vec3& b_w);
double chord_length_mm(const ClutterWire& wire, const Vec3& a_w, const Vec3& b_w);

// U_clutter of every pixel of `imager` (source -> pixel centre), row-major.
std::vector<double> clutter_image(const Clutter& clutter, const Imager& imager);

// ---------------------------------------------------------------------------------
// Settings: the scene's "simulation" section
// ---------------------------------------------------------------------------------

struct SimulationSettings {
  // The renderer of U_ct (a render.method name; step_voxels for "sampled").
  std::string method = "exact";
  double step_voxels = 0.5;
  uint64_t seed = 1;  // drrlab simulate's noise seed (imager n draws with view_seed(seed, n))

  // Step 2 (eq. 3.7, 6.22).
  double photons_per_pixel = 1e4;     // N0: expected unattenuated count at the detector centre
  double k0 = 1.0;                    // eq. 6.22 (unitless)
  double vignetting_fraction = 0.0;   // v: the gain lost at the detector's corners, [0, 1)
  double dark_offset_fraction = 0.0;  // f_b: b(r) = f_b N0 (1 + x / 2), >= 0
  bool poisson_noise = false;

  // Step 3 (eq. 2.23); the amplitudes apply when `bias` is on.
  bool bias = false;
  double bias_gain_amplitude = 0.3;   // g in [0, 1)
  double bias_offset_fraction = 0.3;  // f_B >= 0, in units of the image's mean intensity

  // Step 1; the objects apply when `clutter` is on. parse_simulation_settings fills clutter_objects
  // with default_clutter(scene) when the section does not list them.
  bool clutter = false;
  Clutter clutter_objects;

  // Step 4: the floor of I' - b (photon counts), > 0.
  double clamp_counts = 0.5;
};

// From scene.json["simulation"] (absent: the defaults, a clean image), strictly: every field known
// (docs/simulation.md), numbers finite and in range. Throws drrlab::Error
// "<file>: simulation.<field>: <what is wrong>".
SimulationSettings parse_simulation_settings(const Scene& scene);

// The settings as JSON, in the section's own form (parse_simulation_settings reads it back).
nlohmann::json to_json(const SimulationSettings& s);

// Fails "<file>: simulation.method: ..." when simulation.method would render the measured image with
// the model that registers to it (the same method as render.method; "sampled" with the same step):
// no test may register an image to its own model.
void require_distinct_model(const Scene& scene, const SimulationSettings& s);

// The default world-fixed clutter, placed from imagers[0] and the rotation centre of poses[0] (iso,
// the point of the central ray source -> detector centre closest to it), with u, v the detector axes,
// n the central ray's direction and W the half-width of the field of view at iso:
//   a table: a 20 mm box of mu 0.01 / mm, 4 W x 4 W, perpendicular to n, its near face 120 mm beyond iso;
//   a wire: radius 1 mm, mu 0.3 / mm, from iso - 100 n + W (-0.8 u - 0.5 v) to iso - 100 n + W (0.8 u + 0.3
//   v); anatomy: an arm-like ellipsoid (semi-axes 0.12 W, 0.12 W, 0.9 W along u, n, v; mu 0.02 / mm) at iso +
//   0.8 W u, and a dense pellet (radius 0.03 W, mu 0.1 / mm) at iso - 0.3 W u + 0.2 W v.
Clutter default_clutter(const Scene& scene);

// ---------------------------------------------------------------------------------
// Image types (seed fig. 2.6) and presets
// ---------------------------------------------------------------------------------

// kClean: no noise, bias or clutter (fig. 2.6a). kBiased: eq. 2.23 bias (fig. 2.6b). kNoisy: bias and
// Poisson noise. kCluttered: bias, Poisson noise and clutter (fig. 2.6d, with world-fixed objects
// where the seed added other pelvis images).
enum class ImageType { kClean, kBiased, kNoisy, kCluttered };
inline constexpr ImageType kImageTypes[] = {ImageType::kClean, ImageType::kBiased, ImageType::kNoisy,
                                            ImageType::kCluttered};
std::string to_string(ImageType type);  // "clean", "biased", "noisy", "cluttered"
// Throws drrlab::Error "<what>: unknown image type ..." otherwise.
ImageType parse_image_type(const std::string& name, const std::string& what);

// `base` with the switches (poisson_noise, bias, clutter) set for `type`; every amplitude, the gain
// model, the method and the clutter objects are base's.
SimulationSettings preset(ImageType type, const SimulationSettings& base);

// ---------------------------------------------------------------------------------
// The chain
// ---------------------------------------------------------------------------------

struct SimulatedView {
  std::vector<double> U;          // U_meas, row-major (imager.cols x imager.rows)
  std::vector<double> intensity;  // I' (photon counts) when asked for, else empty
  int64_t clamped_pixels = 0;     // pixels with I' - b < clamp_counts (step 4)
  // U_clutter of the last call (world-fixed: the same at every pose), which the `out` overload of
  // simulate_view reuses while the imager and the clutter objects are the same (clutter_key).
  std::vector<double> clutter_U;
  std::string clutter_key;
};

// Steps 1-4 for one imager. U_ct: the clean line-integral image of the CT (cols x rows, row-major).
// Throws drrlab::Error on a size mismatch or settings out of range. About 3 ms for 256^2 with noise on
// 2 cores (docs/simulation.md).
SimulatedView simulate_view(const std::vector<double>& U_ct, const Imager& imager,
                            const SimulationSettings& s, uint64_t seed, bool want_intensity = false);
// The same into `out`, whose buffers are reused when they have the size already (a loop over many truth
// poses: fresh pages cost about as much as the chain itself) and U_clutter is kept between calls.
void simulate_view(const std::vector<double>& U_ct, const Imager& imager, const SimulationSettings& s,
                   uint64_t seed, SimulatedView& out, bool want_intensity = false);

// The seed of imager `index` for a command seed (a hash, so that imagers draw independent noise).
uint64_t view_seed(uint64_t seed, uint64_t index);

// ---------------------------------------------------------------------------------
// The renderer of U_ct
// ---------------------------------------------------------------------------------

// simulation.method prepared on the scene's data (load_scene_data, which must outlive it). A method
// that needs the analytic phantom ("analytic") is given one made from volume.phantom also when the
// scene voxelises it; a method that needs voxels needs the scene's voxel volume. The air term
// (attenuation.mu_air_per_mm) is added as drrlab drr adds it. Not thread-safe (one working image).
class SimulationRenderer {
 public:
  SimulationRenderer(const Scene& scene, const SimulationSettings& s, const SceneData& data);
  ~SimulationRenderer();
  SimulationRenderer(const SimulationRenderer&) = delete;
  SimulationRenderer& operator=(const SimulationRenderer&) = delete;

  // U_ct of `imager` at `pose` into U (resized).
  void render_U(const Imager& imager, const Pose& pose, std::vector<double>& U,
                ProgressReporter* progress = nullptr) const;
  const std::string& method() const;

 private:
  std::unique_ptr<Scene> scene_;    // the scene with render.method = simulation.method
  std::unique_ptr<SceneData> own_;  // the analytic phantom, when made here
  std::unique_ptr<Renderer> renderer_;
  mutable Image image_;
};

// A pose as the scene writes it: {"parameterization", "values", "center"} (parse_pose_json reads it
// back exactly: doubles are written with 17 digits).
nlohmann::json pose_to_json(const Pose& pose);

}  // namespace drrlab::registration
