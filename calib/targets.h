// drrlab::calib: the calibration targets of the seed's chapter 6, and their images rendered exactly with
// known imaging parameters (docs/calibration-targets.md).
//
// Targets (geometry from the seed; where it is silent the choice is marked "chosen")
//   plate77   fig. 6.2-6.3, 2D<->2D (distortion). A plastic panel 11.25 x 10.5 x 0.375 in with 77 holes
//             of 0.3 in drilled on a regular grid; 0.25 in steel balls rest in 76 of them against the
//             imager face, one hole left empty so that the orientation can be read from the image. Chosen:
//             an 11 x 7 grid on 1.0 x 1.5 in centres (it spans 10 x 9 in of the 11.25 x 10.5 in panel),
//             the empty hole at grid (1, 1) (column 1, row 1: no symmetry of the rectangle maps it onto
//             itself), and gravity along +s: each ball rests against the +s edge of its hole, offset
//             (0.3 - 0.25) / 2 in = 0.635 mm from the hole's centre.
//   target58  fig. 6.6-6.7, 3D<->2D (projection, two imagers). A plastic six-pack cooler about 23 x 20 x
//             15 cm with 58 steel balls of 0.5 in seated in its surface. Chosen: a polyethylene box shell
//             230 x 200 x 150 mm with 3 mm walls; the balls touch the outside of the top (14), front and
//             back (12 each) and side (10 each) faces at positions drawn once by a fixed pseudo-random
//             sequence, kept only where no two balls' images come closer than 2 image diameters in
//             either default view (or the largest separation below 2 in 5 % steps that fits all 58; the
//             seed's balls were placed by hand and measured with a pointer).
//   cube18    fig. 6.15, 3D<->2D (a film imager). A Lexan cube 9 in on a side of 0.375 in sheet; 18 steel
//             balls of 0.125 in, 9 in each of the top and bottom faces on 3.625 in centres (3 x 3).
//             Chosen: the balls at mid-thickness of the sheet (they displace the Lexan: their density is
//             mu_steel - mu_lexan over the plastic's).
//
// Frames. Q is the target's frame (mm). plate77: origin at the centre of the panel's face that lies on the
// imager, x along the 11-hole rows (the contract's plate r), y along the 7-hole columns (s), z into the
// imager (from the source towards the detector): the panel occupies -9.525 <= z <= 0 and the ball centres
// lie at z = -3.175 (they rest on the imager face z = 0). target58: origin at the cooler's centre, x along
// its 230 mm length, y along 200 mm, z up. cube18: origin at the cube's centre, z up.
//
// Materials: attenuation at an effective energy of about 80 keV (NIST XCOM mass attenuation x density):
// steel 0.469 / mm, polycarbonate (Lexan, the plate) 0.021 / mm, polyethylene (the cooler) 0.017 / mm.
//
// Rendering (render_target). The steel balls are spheres of an analytic phantom rendered by the
// registry's "analytic" method (exact chords; one phantom per ball, rendered over its own window of the
// image, window_imager, so that a pixel costs only the balls near it); the plastic is boxes (+mu, and -mu for
// the cooler's hollow and the cube's inside) and the plate's holes cylinders of -mu, whose exact chords come
// from the registration module's clutter (registration/imaging_chain.h). Both follow Imager::pixel_center_w,
// so the imager's distortion (eq. 6.4-6.5, core/imaging_model.h) bends the image. The image is then
//     I = gain exp(-U),   I <- GaussianBlur(I, blur_sigma_px),   I <- I + N(0, (noise gain)^2)
// (OpenCV; the noise from cv::RNG(seed)), so `noise` is the noise sigma as a fraction of the unattenuated
// intensity.
//
// The true image of a ball is the projection of its centre (not the centroid of its shadow, which for an
// oblique ray lies off it by ~ f tan(theta) (R / L)^2): the ray source -> centre meets the detector plane
// at detector coordinates p (mm along u, v from the undistorted pixel-(0, 0) centre, which for the pinhole
// form are eq. 6.13's (r, s)); the pixel is the inverse of the imager's distortion at p
// (Distortion::image_px: eq. 6.5 inverted, then eq. 6.4 by Newton), or (p_u / du, p_v / dv) without one.
#pragma once

#include <Eigen/Dense>
#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include "core/imaging_model.h"
#include "registration/imaging_chain.h"

namespace drrlab::calib {

using Vec2 = Eigen::Vector2d;

inline constexpr double kInchMm = 25.4;
inline constexpr double kMuSteelPerMm = 0.469;
inline constexpr double kMuPolycarbonatePerMm = 0.021;
inline constexpr double kMuPolyethylenePerMm = 0.017;

enum class TargetKind { kPlate77, kTarget58, kCube18 };
// "plate77", "target58", "cube18"; anything else is an error naming `what` and the three names.
TargetKind parse_target_kind(const std::string& name, const std::string& what);
std::string to_string(TargetKind kind);

struct TargetDefinition {
  TargetKind kind = TargetKind::kPlate77;
  std::vector<Vec3> fiducials_q_mm;  // ball centres in Q, in the target's fiducial order
  double ball_radius_mm = 0;
  double ball_mu_per_mm = 0;      // the spheres' density in the phantom (over the plastic's, where embedded)
  registration::Clutter plastic;  // in Q: the panel and its holes, the cooler's shell, the cube's sheets

  // plate77 only: the grid. Hole (m, n), m in [0, grid_cols), n in [0, grid_rows), is drilled at
  // ((m - (grid_cols - 1) / 2) pitch_r, (n - (grid_rows - 1) / 2) pitch_s); the balls are listed hole by
  // hole, m fastest, the empty hole skipped; plate_mm[i] = fiducials_q_mm[i].xy (the contract's plate_mm).
  int grid_cols = 0, grid_rows = 0;
  Vec2 pitch_mm = Vec2::Zero();
  int empty_col = -1, empty_row = -1;
  std::vector<Eigen::Vector2i> ball_hole;  // the (m, n) of each ball
  std::vector<Vec2> plate_mm;
  // The index of the ball in hole (m, n), or -1 for the empty hole / outside the grid.
  int ball_at(int m, int n) const;
};

// The three targets (header comment). The target58 layout is computed once per process (a few ms).
TargetDefinition make_target(TargetKind kind);

// Default imagers (pinhole form of eq. 6.13; W = the plate's imager frame S for plate77, W = Q for the
// 3D targets): plate77 one imager "plate" (1024 x 1024 of 0.3 mm, f 1300 mm, the panel on the detector);
// target58 "a" and "b" (1024 x 1024 of 0.5 mm, f 1300 mm, source 1000 mm from the cooler's centre,
// azimuths -40 and +40 deg, 25 deg above it); cube18 "film" (1280 x 1280 of 0.3528 mm = 72 dpi, f 1016 mm =
// 40 in, source 850 mm from the centre, azimuth 35 deg, 45 deg above it: no wall parallel to the rays). Each
// principal point lies 2.5 mm, -1.5 mm off the detector's centre. `cols`, `rows`, `spacing_mm` <= 0 keep the
// defaults; the views keep their source, direction and focal length, so another detector size crops or
// extends the same view.
struct PinholeSpec {
  std::string name;
  double f_mm = 0, r0_mm = 0, s0_mm = 0;
  int cols = 0, rows = 0;
  double du_mm = 0, dv_mm = 0;
  Mat4 T_w_s = Mat4::Identity();
};
std::vector<PinholeSpec> default_imagers(TargetKind kind, int cols = 0, int rows = 0, double spacing_mm = 0);
Imager to_imager(const PinholeSpec& spec, const std::string& what);
// The scene-v1 imager object ({"name", "pinhole": {...}, "T_w_s"}, with "distortion" when it has one).
nlohmann::json imager_json(const PinholeSpec& spec, const std::optional<Distortion>& distortion);

// Where plate77 lies on its imager: T_w_q for the panel flat on the detector plane of `spec`, Q's origin at
// the detector centre moved by offset_mm (along u, v), Q's x axis at rotation_deg from u (about the
// detector normal); Q's z points away from the source.
Mat4 plate_on_detector(const PinholeSpec& spec, const Vec2& offset_mm, double rotation_deg);

// ---------------------------------------------------------------------------------
// Projection of ball centres (the truth)
// ---------------------------------------------------------------------------------

struct ProjectedPoint {
  Vec2 detector_mm = Vec2::Zero();  // p: mm along u, v from the undistorted pixel-(0, 0) centre
  Vec2 image_px = Vec2::Zero();     // column, row (pixel centres at integers)
  bool in_image = false;            // the centre's image lies on the detector (-0.5 .. n - 0.5)
};
// The projection of the world point p_w (header comment); nullopt when it lies behind the source or the
// ray is parallel to the detector. Throws naming `what` where the distortion has no inverse there.
std::optional<ProjectedPoint> project_point(const Imager& imager, const Vec3& p_w, const std::string& what);

// ---------------------------------------------------------------------------------
// Rendering
// ---------------------------------------------------------------------------------

struct ImagingSettings {
  double gain = 1000.0;        // I of an unattenuated ray (> 0)
  double noise = 0.0;          // Gaussian noise sigma / gain (>= 0)
  double blur_sigma_px = 0.0;  // Gaussian blur of the intensity image (>= 0; 0: none)
  uint64_t seed = 1;           // the noise's cv::RNG seed (imager n uses seed + n)
  // Throws naming `what` on non-finite or out-of-range values.
  void validate(const std::string& what) const;
};

// The window of `im` of cols x rows pixels whose pixel (0, 0) is its pixel (c0, r0), with the same rays
// (through the distortion too: its centre shifted and H composed with the shift).
Imager window_imager(const Imager& im, int c0, int r0, int cols, int rows);

// The imaging of step "I = gain exp(-U), blur, noise" (header comment) for a cols x rows line-integral
// image; `seed` seeds the noise.
std::vector<double> apply_imaging(const std::vector<double>& U, int cols, int rows,
                                  const ImagingSettings& settings, uint64_t seed);

struct TargetSceneChanges {
  std::vector<int> removed;         // ball indices left out of the image (they stay in the truth)
  std::vector<Vec3> spurious_q_mm;  // extra steel balls (same radius) that are not fiducials
};
// Spurious balls at positions that are no fiducial: plate77 lying on the panel (its source side) over the
// centres of grid cells (m + 1/2, n + 1/2),
// the 3D targets on the top face where they lie farthest from every fiducial; `count` of them.
std::vector<Vec3> spurious_positions(const TargetDefinition& target, int count);

struct RenderedView {
  std::string name;
  Imager imager;
  std::vector<double> U;                             // the clean line integral (cols x rows, row-major)
  std::vector<double> intensity;                     // the image (gain, blur, noise applied)
  std::vector<std::optional<ProjectedPoint>> truth;  // per fiducial (nullopt: behind the source)
  std::vector<std::optional<ProjectedPoint>> spurious_truth;
};

// Renders every imager's view of `target` placed at T_w_q. Throws drrlab::Error when the "analytic"
// method is not registered (the CLI and the tests register it) or on bad settings.
std::vector<RenderedView> render_target(const TargetDefinition& target, const std::vector<Imager>& imagers,
                                        const Mat4& T_w_q, const ImagingSettings& settings,
                                        const TargetSceneChanges& changes = {});

}  // namespace drrlab::calib
