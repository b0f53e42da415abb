// drrlab::calib: intensity calibration of an imager (seed sec. 6.1.3, eq. 6.16-6.35;
// docs/calibration-intensity.md).
//
// The model (eq. 6.16-6.22). The imaging chain (phosphor, image intensifier, camera, frame grabber) is
// a composition of linear gains, so that pixel r reads
//     I3(r) = Ib(r) exp(-k0 U(r)) + btot(r)                                           (eq. 6.22)
// with Ib(r) = atot(r) f0(r) the gain times the unattenuated fluence (intensity units; photon counts
// in drrlab's simulated imager), btot(r) the offset (intensity units), U(r) the line integral of mu
// (unitless) and k0 one unitless scale for the whole image. Ib and btot are per pixel; k0 is global.
// The equation itself is written once, in registration/imaging_chain.h (gain_intensity,
// gain_line_integral), which drrlab simulate applies.
//
// The target (eq. 6.23-6.26). N images T_i of uniform slabs of one material (mu_w, 1/mm) of thickness
// d_i (mm), d_0 = 0 the flat field. A slab parallel to the detector adds along the ray of pixel r
//     U_i(r) = mu_w d_i q(r),   q(r) = |p3 - p0| / l = sqrt(l^2 + rho(r)^2) / l          (eq. 6.23)
// with l the source's distance from the detector plane and rho(r) the pixel's distance from the
// source's foot on it. The seed takes q = 1 (eq. 6.24: 1.003 at its imager's edge); drrlab uses q(r)
// when the slab geometry is given (SlabGeometry), else q = 1.
//
// The estimator, two stages:
//   1. The seed's line fit (eq. 6.27-6.34), valid for q = 1: the T_i lie on the line
//      btot + exp(-k0 mu_w d_i) Ib in pixel space. K = sum (T_i - T)(T_i - T)^T (eq. 6.27-6.28) has
//      the line's direction V as its leading eigenvector (eq. 6.29), found from the N x N Gram matrix
//      of the centred images (the same non-zero eigenvalues, never the P x P matrix K); the images'
//      coordinates along it t_i = (T_i - T) . V (eq. 6.30) obey t_i = c exp(-k0 mu_w d_i) + beta
//      (eq. 6.31), fitted for c, k0, beta by Levenberg-Marquardt (eq. 6.32; registration::minimize)
//      from the best point of a grid over k0 with c and beta solved linearly (variable projection).
//      Back in pixel space Ib = c V and btot = T + beta V (eq. 6.33-6.34; the seed prints "T + c V"
//      for Ib, but Ib is the line's direction scaled, not a point on it: the flat field is
//      T + (c + beta) V = Ib + btot).
//   2. The joint least squares of eq. 6.22 over every pixel and image, with q(r):
//          min over k0, Ib(r), btot(r) of  sum_r sum_i (T_i(r) - Ib(r) s_i(r) - btot(r))^2,
//          s_i(r) = exp(-k0 mu_w d_i q(r)).
//      For a given k0 each pixel's (Ib, btot) is a 2 x 2 linear least-squares solution in closed
//      form, so the cost is a function of k0 alone (variable projection), minimised by BFGS
//      (registration::minimize) from stage 1's k0 with its exact derivative (the envelope theorem:
//      d cost / d k0 = sum 2 r_i(r) Ib(r) mu_w d_i q(r) s_i(r)). Without noise both stages are exact for
//      q = 1; stage 2 also removes the obliquity's bias (2% at the corners of a 1.5 m, 41 cm imager).
//
// Pixels. No logarithm of a measured intensity is taken by the fit (the exponential is fitted in the
// intensity domain), so zero counts behind a thick slab are data, not errors. A pixel is rejected
// (valid = 0 in the maps, counted) when its flat field is <= 0 (a dead pixel: nothing to calibrate, and
// eq. 6.35 would take the logarithm of a value <= 0) or when its fitted Ib is below 1e-3 of the mean
// (a pixel that does not respond to the slabs, e.g. stuck). Non-finite intensities are an error.
//
// Inversion (eq. 6.35): U(r) = -log((I3(r) - btot(r)) / Ib(r)) / k0, defined only where
// I3 - btot > 0: invert_intensity fails naming the pixel, or clamps to a floor when asked.
#pragma once

#include <Eigen/Core>
#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include "core/imaging_model.h"
#include "registration/imaging_chain.h"

namespace drrlab::calib {

using registration::GainMaps;

// The slabs' geometry for eq. 6.23: slabs parallel to the detector plane, covering it.
struct SlabGeometry {
  double source_to_detector_mm = 0;                              // l, > 0
  Eigen::Vector2d principal_point_px = Eigen::Vector2d::Zero();  // the source's foot (column, row)
  Eigen::Vector2d spacing_mm = Eigen::Vector2d::Ones();          // pixel pitch (du, dv)
  // q(c, r) = sqrt(l^2 + ((c - u0) du)^2 + ((r - v0) dv)^2) / l >= 1.
  double obliquity(double c, double r) const;
};
// The geometry of an imager's flat panel (distortion ignored: the images are geometry-corrected, as
// the seed's). Throws naming `what` when the source lies in the detector plane.
SlabGeometry slab_geometry_of(const Imager& imager, const std::string& what);

// One image of the target: a flat field (thickness 0) or a slab.
struct SlabImage {
  std::string name;  // its file, for messages
  double thickness_mm = 0;
  std::vector<double> I;  // cols x rows, row-major, intensity units
};

struct IntensityProblem {
  int cols = 0, rows = 0;
  double mu_per_mm = 0;           // mu_w, the slabs' linear attenuation (1/mm), > 0
  std::vector<SlabImage> images;  // the flat field first (thickness 0), thicknesses strictly increasing
  std::optional<SlabGeometry> geometry;  // none: q = 1 (eq. 6.24)
  std::string what;                      // names the input in messages (its file)
};

// Stage 1, the seed's line fit (eq. 6.27-6.32).
struct LineFit {
  double c = 0, k0 = 0, beta = 0;  // eq. 6.31 (c, beta in intensity units along V)
  std::vector<double> t;           // eq. 6.30, one per image
  double rms = 0;                  // RMS of eq. 6.32's residuals (intensity units)
  double explained_fraction = 0;   // leading eigenvalue of K over its trace (1: the images lie on a line)
  int evaluations = 0;
  std::string termination;
};

struct IntensityCalibration {
  GainMaps maps;                  // Ib, btot, valid and k0 (stage 2)
  LineFit line;                   // stage 1
  double k0_line = 0;             // stage 1's k0 (= line.k0)
  int evaluations = 0;            // stage 2's cost evaluations
  std::string termination;        // stage 2's
  std::vector<double> pixel_rms;  // per pixel, RMS of T_i - eq. 6.22 over the images (0 when rejected)
  std::vector<double> image_rms;  // per image, RMS over the valid pixels
  double rms = 0, max_abs = 0;    // over valid pixels and images (intensity units)
  double flat_mean = 0;           // mean flat field over the valid pixels (to make rms relative)
  int64_t pixels_used = 0, rejected_dead = 0, rejected_no_gain = 0;
  double seconds = 0;
};

// Validates `problem` (throws drrlab::Error "<what>: ..." naming the image and pixel: fewer than 4
// images, mismatched sizes, a non-finite intensity, a first image that is not the flat field, a thickness
// that does not increase, mu <= 0, no usable pixel, intensities that do not fall with thickness) and runs
// both stages.
IntensityCalibration calibrate_intensity(const IntensityProblem& problem);

// Errors of estimated maps against the truth, over the pixels valid in both: k0 relative, Ib relative
// per pixel (RMS and max), btot relative to the true Ib (btot may be 0).
struct GainMapsError {
  double k0_rel = 0;
  double Ib_rel_rms = 0, Ib_rel_max = 0;
  double btot_rel_rms = 0, btot_rel_max = 0;
  int64_t pixels = 0;
};
// Throws naming `what` when the sizes differ.
GainMapsError compare_gain_maps(const GainMaps& estimate, const GainMaps& truth, const std::string& what);

// Eq. 6.35 over an image of the maps' size.
struct Inversion {
  std::vector<double> U;       // NaN where the maps are not valid
  int64_t invalid_pixels = 0;  // the maps' rejected pixels
  int64_t clamped_pixels = 0;  // I - btot below the floor (clamp_counts only)
};
// Throws naming `what` and the pixel on a size mismatch, a non-finite intensity, or (without
// clamp_counts) I - btot <= 0 at a valid pixel; with clamp_counts eps > 0, I - btot is floored at eps and
// counted, as drrlab simulate's step 4 does.
Inversion invert_intensity(const std::vector<double>& I, const GainMaps& maps,
                           std::optional<double> clamp_counts, const std::string& what);

// The predicted variance of U from eq. 6.35 at one pixel for Poisson counts (intensity in photon counts,
// variance = mean): the measured image's noise plus that of the pixel's calibration (the 2 x 2 least
// squares of stage 2 on images of the same counts), linearised:
//     var U = (lambda + a^T Cov a) / (k0 lambda)^2,   lambda = Ib exp(-k0 U),   a = (exp(-k0 U), 1),
//     Cov = (A^T A)^-1 A^T diag(Ib s_i) A (A^T A)^-1,   A = [s_i 1],   s_i = exp(-k0 mu_w d_i q).
double predicted_U_variance(double Ib, double k0, double U, const std::vector<double>& s);

// The target's images through drrlab's imaging chain (registration::simulate_view with bias and clutter
// off): the slab of thickness d adds U = mu d |p3 - p0| / |(p3 - p0) . n| along the ray of every pixel
// (closed form, n the detector's normal; through Imager::pixel_center_w), then eq. 6.22 with
// `settings`' gain and Poisson noise when settings.poisson_noise (image i draws with
// view_seed(seed, i)). Returns the intensity images I (settings' units: photon counts).
std::vector<std::vector<double>> render_slab_intensities(const Imager& imager,
                                                         const registration::SimulationSettings& settings,
                                                         double mu_per_mm,
                                                         const std::vector<double>& thicknesses_mm,
                                                         uint64_t seed);
// The slab's U image itself (the closed form above).
std::vector<double> slab_line_integrals(const Imager& imager, double mu_per_mm, double thickness_mm);

}  // namespace drrlab::calib
