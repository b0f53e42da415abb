// drrlab::calib: the balls of a calibration target found in its X-ray image, with sub-pixel centres, and
// matched to the target's known fiducials (docs/calibration-targets.md).
//
// 1. Attenuation. Steel balls are dark in an intensity image I (bright in a line-integral image U). The
//    background is removed by a morphological filter whose square is wider than a ball (OpenCV
//    morphologyEx; side max_diameter_px, default min(width, height) / 12): for intensities
//        A = -log(max(I, I_floor) / B),   B = closing(I)   (I_floor = max(1e-6 B_median, 2 sigma_I)),
//    for a U image A = U - opening(U). A is the background-subtracted attenuation: about mu x chord
//    over a ball's shadow, ~0 elsewhere (noise sigma_A from the MAD of neighbour differences).
// 2. Candidates: connected components (cv::connectedComponentsWithStats) of GaussianBlur(A, 1 px) above
//    max(6 sigma_A, 0.2 x its maximum), rejected (and reported) when they touch the image border or are
//    not round (elongation sqrt(l1 / l2) of their second moments > 1.6: merged balls, lines).
// 3. The centre of each, within a disk about it:
//      centroid  the intensity-weighted centroid of w = A - b - 0.2 a, w > 0, over |x - c| < 1.25 rho,
//                with b the median of A on the annulus 1.5 rho .. 2.2 rho and a the peak above b,
//                iterated three times (the window re-centred); rho from the shadow's integral
//                sum (A - b) = (2 / 3) pi a rho^2 (the volume under a sphere's chord profile);
//      fit       Levenberg-Marquardt (registration/optimizer.h) of the sphere's chord-length profile
//                    A(x) = b + a sqrt(max(0, 1 - |x - c|^2 / rho^2))
//                over |x - c0| < 1.6 rho0 from the centroid's answer (c, rho, a, b free).
//    The profile is that of a sphere in parallel projection: the ellipticity of an oblique ray's shadow
//    (and the shadow centre's offset from the projected centre, ~ f tan(theta) (R / L)^2) is ignored.
//    Candidates whose peak or radius differs from the median of all by more than 35 % are rejected.
// 4. Correspondence.
//      plate77   the grid is read from the image alone: the two lattice directions from the histogram of
//                neighbour vectors, then integer lattice sites grown from a seed near the centre by
//                local affine fits to the 8 nearest assigned balls (so that the distortion bends the
//                lattice freely); a candidate that fits no site (or is farther than 0.3 pitch from it) is
//                rejected as off the grid. The lattice is mapped onto the 11 x 7 holes by whichever of the
//                8 axis maps and offsets leaves the empty hole empty and the fewest balls missing (a
//                mirrored plate last); a tie is an error unless `expected` decides it.
//      3D        the expected image positions (an approximate imager's projection of the fiducials, in
//                the target's order): a translation voted by all pairs, then mutual nearest neighbours
//                within 0.35 of the expected points' median spacing, refitted (affine, then the 11-dof
//                projection of the 3D fiducials by the DLT) until the matches stop changing.
//    Every candidate not matched is listed with the reason; a fiducial without a match is null.
#pragma once

#include <limits>
#include <optional>
#include <string>
#include <vector>

#include "calib/targets.h"

namespace drrlab::calib {

enum class CentreMethod { kCentroid, kFit };
CentreMethod parse_centre_method(const std::string& name, const std::string& what);  // "centroid", "fit"
std::string to_string(CentreMethod method);

struct DetectOptions {
  CentreMethod method = CentreMethod::kFit;
  bool intensity = true;    // the image is an intensity image (dark balls); false: a U image (bright)
  int max_diameter_px = 0;  // the background filter's side; 0: min(width, height) / 12 (at least 15)
  double threshold = 0;     // the candidates' threshold on A; 0: automatic (header)
};

struct BallMeasurement {
  Vec2 image_px = Vec2::Zero();  // column, row (pixel centres at integers)
  double radius_px = 0;          // the shadow's radius
  double peak = 0;               // the attenuation at its centre above the local background
  double fit_rms = 0;            // RMS of A - model over the disk (units of A)
  double residual_px = std::numeric_limits<double>::quiet_NaN();  // matching: distance to the prediction
  int area_px = 0;                                                // the candidate's component
  double elongation = 1;
  std::string reason;  // why it was rejected (empty: kept)
};

// Step 1: A from an image of width x height values (row-major). Throws naming `what` on a wrong size, a
// non-finite pixel (its column and row) or an intensity image without positive values.
struct AttenuationImage {
  int width = 0, height = 0;
  std::vector<double> A;
  double noise_sigma = 0;
};
AttenuationImage attenuation_image(const std::vector<double>& image, int width, int height,
                                   const DetectOptions& options, const std::string& what);

// Steps 2-3: the kept candidates; the rejected ones are appended to `rejected`.
std::vector<BallMeasurement> find_balls(const AttenuationImage& image, const DetectOptions& options,
                                        std::vector<BallMeasurement>& rejected);

// One ball's centre refined from c0 (step 3), by `method`. nullopt when its window leaves the image.
std::optional<BallMeasurement> refine_ball(const AttenuationImage& image, const Vec2& c0, double rho0,
                                           CentreMethod method);

struct TargetDetection {
  std::vector<std::optional<BallMeasurement>> balls;  // per fiducial, in the target's order
  std::vector<BallMeasurement> rejected;
  std::vector<int> missing;  // fiducials not found
  int candidates = 0;        // components examined
  std::string orientation;   // plate77: how the lattice maps onto the holes
};

// Step 4 for plate77 (expected: optional, per ball).
TargetDetection match_plate(const std::vector<BallMeasurement>& balls, const TargetDefinition& plate,
                            const std::vector<std::optional<Vec2>>* expected, const std::string& what);
// Step 4 for the 3D targets (expected: required, per fiducial; null where the fiducial is not expected in
// the image).
TargetDetection match_expected(const std::vector<BallMeasurement>& balls, const TargetDefinition& target,
                               const std::vector<std::optional<Vec2>>& expected, const std::string& what);

// Steps 1-4. Throws naming `what` when no ball is found, when too few match, or when the 3D targets come
// without `expected`.
TargetDetection detect_target(const std::vector<double>& image, int width, int height,
                              const TargetDefinition& target,
                              const std::vector<std::optional<Vec2>>* expected, const DetectOptions& options,
                              const std::string& what);

}  // namespace drrlab::calib
