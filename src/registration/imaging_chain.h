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
//   With simulation.gain_maps (measured maps of drrlab calib intensity, one imager each), step 4 uses
//   the maps' Ib, btot and k0 (role "calibration"), and in role "imager" step 2 does too.
// With poisson_noise, bias and clutter off the chain inverts exactly: U_meas = U_ct to rounding
// (~1e-14) wherever lambda >= eps.
//
// Noise is drawn per row from std::mt19937_64 seeded by a hash of (seed, row), so an image depends on
// its seed only, never on the thread count; the Poisson sampler is the chain's own (exact: Knuth's
// multiplication below a mean of 10, Hoermann's PTRS above), a few times faster than
// std::poisson_distribution, whose set-up per mean costs several lgamma calls.
#pragma once

#include <cmath>
#include <cstdint>
#include <filesystem>
#include <map>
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
// The gain model (eq. 6.22), written once: the chain, calib/intensity.h and the maps use it
// ---------------------------------------------------------------------------------

// Eq. 6.22: the expected intensity of a pixel of gain Ib and offset btot behind a line integral U
// (Ib, btot in intensity units: photon counts in the chain; U unitless; k0 unitless).
inline double gain_intensity(double Ib, double btot, double k0, double U) {
  return Ib * std::exp(-k0 * U) + btot;
}
// Eq. 6.35, its inverse: U = -log((I - btot) / Ib) / k0. Defined only for I - btot > 0 and Ib > 0: the
// caller checks or clamps (never a logarithm of a value <= 0).
inline double gain_line_integral(double I, double Ib, double btot, double k0) {
  return std::log(Ib / (I - btot)) / k0;
}

// Eq. 6.22's per-pixel gain of one imager, cols x rows, row-major: Ib(r) = atot(r) f0(r) (eq. 6.21,
// the intensity at U = 0 less the offset), btot(r) (the offset) and k0 (one for the image). Either
// the chain's parametric model (parametric_gain_maps) or measured maps (drrlab calib intensity,
// read_gain_maps).
struct GainMaps {
  int cols = 0, rows = 0;
  std::vector<double> Ib, btot;  // intensity units, per pixel
  std::vector<uint8_t> valid;    // per pixel, 1 where the calibration holds; empty: everywhere
  double k0 = 1.0;
  size_t pixels() const { return static_cast<size_t>(cols) * static_cast<size_t>(rows); }
  bool is_valid(size_t p) const { return valid.empty() || valid[p] != 0; }
  int64_t invalid_count() const;
};

// The files of a GainMaps (docs/calibration-intensity.md): a model JSON
//   {"model": "gain-maps-1", "maps": "<EXR, relative to the JSON's folder>", "k0": k0,
//    "pixels": [cols, rows], ...}
// whose other fields (the calibration's summary) are not read, and the EXR with float32 channels
// "Ib", "btot" and "valid" (1 or 0) in its one part. Throws drrlab::Error "<what>: <file>: <field>: ...".
GainMaps read_gain_maps(const std::filesystem::path& model_json, const std::string& what);
// Writes `maps_exr` (channels Ib, btot, valid, then `extra_channels`, part `part_name`) and then
// `model_json` = `summary` with the four fields above set; both files or neither (atomic writes, the EXR
// removed when the JSON fails). "maps" is the EXR's path relative to the JSON's folder.
void write_gain_maps(const std::filesystem::path& model_json, const std::filesystem::path& maps_exr,
                     const GainMaps& maps, nlohmann::json summary,
                     const std::vector<std::pair<std::string, std::vector<double>>>& extra_channels = {},
                     const std::string& part_name = "gain");

// Which gain simulation.gain_maps replaces: kCalibration, step 4's nominal gain only (the imager
// stays the parametric model, so the calibration's error reaches U_meas); kImager, the imager's
// gain of step 2 too (the simulated imager is the calibrated one).
enum class GainMapsRole { kCalibration, kImager };

struct GainMapsSource {
  std::string path;  // as resolved from the scene
  std::shared_ptr<const GainMaps> maps;
};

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

  // Steps 2 and 4 with measured maps instead of the parametric gain, per imager name
  // (simulation.gain_maps: {"role": "calibration" | "imager", "imagers": {"<name>": "maps.json"}}).
  std::map<std::string, GainMapsSource> gain_maps;
  GainMapsRole gain_maps_role = GainMapsRole::kCalibration;
};

// The parametric gain of step 2 for one imager (the header comment):
//   Ib(r) = N0 (|c - p0| / |p3 - p0|)^2 V(r),  V(r) = 1 - v (rho / rho_corner)^2,
//   btot(r) = f_b N0 (1 + x / 2),  k0 = simulation.k0.
class ParametricGain {
 public:
  ParametricGain(const Imager& imager, const SimulationSettings& s);
  double Ib(int c, int r) const { return Ib_at(c, r, imager_.pixel_center_w(c, r)); }
  double Ib_at(int c, int r, const Vec3& p3_w) const {
    const double dist_sq = (p3_w - imager_.source_w_mm).squaredNorm();
    const double dc = (c - half_c_) * imager_.du_mm, dr = (r - half_r_) * imager_.dv_mm;
    return N0_ * (r0_sq_ / dist_sq) * (1.0 - vignetting_ * (dc * dc + dr * dr));
  }
  double btot(int c) const { return offset_ * (1.0 + 0.5 * (half_c_ > 0 ? (c - half_c_) / half_c_ : 0.0)); }

 private:
  Imager imager_;
  double N0_, r0_sq_, half_c_, half_r_, vignetting_, offset_;
};

// The maps of the imager's gain in step 2: the parametric model, or simulation.gain_maps' maps for
// this imager in the role kImager.
GainMaps imager_gain_maps(const Imager& imager, const SimulationSettings& s);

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
