// Tests of the fiducial measurements (calib/fiducials.h) and their commands (`drrlab calib pivot`,
// `fiducials`, `backproject`, `fiducial-registration`), analytic truths first:
//   - centre of mass (eq. 7.1-7.2): a sphere centred on a voxel centre or corner is found to rounding
//     (symmetry); the phantom voxeliser's sphere and off-lattice spheres to a small fraction of a voxel;
//     stiff cases: anisotropic 0.7 x 0.7 x 3 mm voxels, oblique and sheared direction matrices, a sphere
//     off the voxel centres, a sphere reaching outside the volume (an error), noise (the reported
//     standard error matches the scatter);
//   - back-projection (eq. 7.3-7.6): a known point's images give it back exactly; two skew rays give
//     the midpoint and their distance; stiff cases: nearly parallel and opposed rays (refused, with the
//     conditioning), a point behind a source (refused);
//   - registration from fiducials: T_ct_w round trip, FRE^2 = (1 - 2/N) FLE^2 and Fitzpatrick's TRE
//     against Monte Carlo; pivot (appendix B) round trip through the CLI, near-rotations accepted;
//   - every command: bad input is one line, exit 1, no output file.
#include <gtest/gtest.h>

#include <cmath>
#include <fstream>
#include <nlohmann/json.hpp>
#include <random>

#include "calib/fiducials.h"
#include "core/error.h"
#include "core/phantom.h"
#include "tests/test_util.h"

namespace drrlab::calib {
namespace {

using nlohmann::json;
using test::expect_error;
using test::run_cli;

// A cube of n^3 voxels (n_z along k) whose voxel `mid + offset` (continuous index) holds the sphere centre.
struct SphereCase {
  Vec3 spacing = Vec3(1, 1, 1);
  Mat3 direction = Mat3::Identity();
  Vec3 offset = Vec3::Zero();  // of the centre from the middle voxel, in voxels
  double radius = 5;
  Volume vol;
  Vec3 centre = Vec3::Zero();
  void build(int supersampling = 16, double inside = 2500, double background = 40) {
    const Mat3 A = direction * spacing.asDiagonal();
    const int64_t n = static_cast<int64_t>(std::ceil(4 * radius / spacing.minCoeff())) + 8;
    const int64_t nz = static_cast<int64_t>(std::ceil(4 * radius / spacing.z())) + 8;
    const std::array<int64_t, 3> dims{n, n, nz};
    const Vec3 mid(double(n / 2), double(n / 2), double(nz / 2));
    const Vec3 origin = Vec3(-120, 35, 410) - A * mid;  // far from the origin, like a real CT
    centre = origin + A * (mid + offset);
    vol =
        voxelise_sphere(dims, spacing, direction, origin, centre, radius, inside, background, supersampling);
  }
};

FiducialSearch search(double radius = 5) {
  FiducialSearch s;
  s.radius_mm = radius;
  return s;
}

TEST(FiducialCentre, SphereOnAVoxelCentreOrCornerIsFoundToRounding) {
  // Symmetry: the voxelised sphere is mirror-symmetric about its centre, so eq. 7.1 is exact.
  for (const Vec3& offset : {Vec3(0, 0, 0), Vec3(0.5, 0.5, 0.5), Vec3(0.5, 0, 0)}) {
    SphereCase sc;
    sc.offset = offset;
    sc.build();
    const FiducialCentre c = fiducial_centre(sc.vol, sc.centre + Vec3(1.5, -2.0, 1.0), search(), "f");
    EXPECT_LT((c.centre_ct_mm - sc.centre).norm(), 1e-9) << offset.transpose();
    EXPECT_TRUE(c.converged);
    EXPECT_NEAR(c.background, 40, 1e-9);
    EXPECT_NEAR(c.plateau, 2500, 1e-9);
    EXPECT_NEAR(c.volume_ratio, 1.0, 0.01);  // the partial volumes hold the sphere's matter
    EXPECT_NEAR(c.radius_mm, 5.0, 0.05);
    EXPECT_EQ(c.noise_sigma, 0);
  }
}

TEST(FiducialCentre, ThePhantomVoxelisersSphereIsFoundToAHundredthOfAVoxel) {
  // core/phantom.h voxelises exactly along i and supersampled along j, k: an independent sphere.
  const Vec3 c(0.37, -0.21, 0.44);
  const EllipsoidPhantom ph({test::make(c, Vec3(5, 5, 5), 0.05)});
  const Volume vol = voxelize(ph, {32, 32, 32}, Vec3(-16, -16, -16), Vec3(16, 16, 16), 16);
  const FiducialCentre f = fiducial_centre(vol, Vec3(2, 2, -2), search(), "phantom");
  EXPECT_LT((f.centre_ct_mm - c).norm(), 0.01);
  EXPECT_NEAR(f.volume_ratio, 1.0, 0.01);
}

TEST(FiducialCentre, StiffAnisotropicObliqueShearedAndOffLatticeSpheres) {
  std::mt19937_64 rng(7);
  std::uniform_real_distribution<double> u(-0.5, 0.5);
  struct Grid {
    Vec3 spacing;
    Mat3 direction;
    double tol_mm;
  };
  Mat3 shear = rotation_euler_deg(10, 20, -35);
  shear.col(2) = (shear.col(2) + 0.2 * shear.col(0)).normalized();  // a gantry-tilt-like skew
  const std::vector<Grid> grids = {{Vec3(1, 1, 1), Mat3::Identity(), 0.01},
                                   {Vec3(0.7, 0.7, 3), Mat3::Identity(), 0.03},  // the seed's CT: 3 mm slices
                                   {Vec3(0.7, 0.7, 3), rotation_euler_deg(17, -23, 31), 0.03},  // oblique
                                   {Vec3(0.8, 0.8, 2), shear, 0.03}};  // non-orthogonal direction
  for (const Grid& g : grids)
    for (int rep = 0; rep < 4; ++rep) {
      SphereCase sc;
      sc.spacing = g.spacing, sc.direction = g.direction, sc.offset = Vec3(u(rng), u(rng), u(rng));
      sc.build();
      const FiducialCentre c = fiducial_centre(sc.vol, sc.centre + Vec3(-1.0, 2.0, 1.5), search(), "f");
      EXPECT_LT((c.centre_ct_mm - sc.centre).norm(), g.tol_mm)
          << g.spacing.transpose() << " offset " << sc.offset.transpose();
      EXPECT_NEAR(c.volume_ratio, 1.0, 0.02);
      EXPECT_NEAR(c.radius_mm, 5.0, 0.1);
    }
}

TEST(FiducialCentre, TheCentreIsInTheVolumesPhysicalFrame) {
  // One sphere, two grids (axis-aligned and oblique, different origins): the same CT point.
  SphereCase a, b;
  a.offset = b.offset = Vec3(0.2, -0.3, 0.1);
  b.direction = rotation_euler_deg(90, 0, 30);
  a.build(), b.build();
  const Vec3 shift = a.centre - b.centre;
  b.vol.origin_mm += shift;  // move b's grid so that its sphere sits where a's does
  const Vec3 ca = fiducial_centre(a.vol, a.centre, search(), "a").centre_ct_mm;
  const Vec3 cb = fiducial_centre(b.vol, a.centre, search(), "b").centre_ct_mm;
  EXPECT_LT((ca - a.centre).norm(), 0.01);
  EXPECT_LT((cb - a.centre).norm(), 0.01);
}

TEST(FiducialCentre, NoiseTheReportedStandardErrorMatchesTheScatter) {
  SphereCase sc;
  sc.spacing = Vec3(0.7, 0.7, 3);
  sc.offset = Vec3(0.1, 0.3, -0.2);
  sc.build();
  std::mt19937_64 rng(3);
  std::normal_distribution<double> noise(0, 100);  // HU
  Vec3 sum = Vec3::Zero(), sum2 = Vec3::Zero(), sigma = Vec3::Zero();
  const int trials = 40;
  for (int t = 0; t < trials; ++t) {
    Volume v = sc.vol;
    for (float& x : v.data) x = static_cast<float>(x + noise(rng));
    const FiducialCentre c = fiducial_centre(v, sc.centre + Vec3(1, 1, 1), search(), "noisy");
    const Vec3 e = c.centre_ct_mm - sc.centre;
    sum += e, sum2 += e.cwiseProduct(e), sigma += c.sigma_ct_mm;
    EXPECT_NEAR(c.noise_sigma, 100, 15);
  }
  // The scatter about the mean against the reported standard error; the mean (the bias of the threshold
  // c0 = b + 4 sigma, which drops the thinnest partial volumes) stays a small fraction of a slice.
  const Vec3 mean = sum / trials;
  const Vec3 scatter = (sum2 / trials - mean.cwiseProduct(mean)).cwiseSqrt(), reported = sigma / trials;
  for (int a = 0; a < 3; ++a) {
    EXPECT_GT(scatter(a), 0.5 * reported(a)) << a;
    EXPECT_LT(scatter(a), 2.0 * reported(a)) << a;
  }
  EXPECT_LT(mean.norm(), 0.1);
  EXPECT_GT(reported.z(), reported.x());  // 3 mm slices: less certain along k
}

TEST(FiducialCentre, StiffASphereReachingOutsideTheVolumeIsAnError) {
  SphereCase sc;
  sc.build();
  // Move the sphere 2 mm past the first slice along k: its centre of mass would be pulled inwards.
  const Vec3 near_edge = sc.vol.T_ct_ijk() * Vec3(20, 20, 3.0);
  Volume v = voxelise_sphere(sc.vol.dims, sc.vol.spacing_mm, sc.vol.direction, sc.vol.origin_mm, near_edge, 5,
                             2500, 40, 8);
  expect_error([&] { fiducial_centre(v, near_edge, search(), "points[2]"); },
               {"points[2]", "outside the volume", "axis k"});
  // Just inside (the support ends half a voxel before the faces) is fine.
  const Vec3 inside = sc.vol.T_ct_ijk() * Vec3(20, 20, 4.6);
  v = voxelise_sphere(sc.vol.dims, sc.vol.spacing_mm, sc.vol.direction, sc.vol.origin_mm, inside, 5, 2500, 40,
                      8);
  FiducialSearch s = search();
  s.margin_mm = 0.5;  // the background shell is clipped by the face
  EXPECT_LT((fiducial_centre(v, inside, s, "f").centre_ct_mm - inside).norm(), 0.02);
}

TEST(FiducialCentre, TheSeedsIntensityWeightingAndExplicitThresholds) {
  SphereCase sc;
  sc.offset = Vec3(0.3, -0.4, 0.25);
  sc.spacing = Vec3(0.7, 0.7, 3);
  sc.build(16, 2500, 0);  // background 0: eq. 7.1 as written weights the same as above-background
  FiducialSearch s = search();
  s.weighting = FiducialWeighting::Intensity;
  s.threshold_lo = 1.0;
  const FiducialCentre c = fiducial_centre(sc.vol, sc.centre, s, "f");
  EXPECT_LT((c.centre_ct_mm - sc.centre).norm(), 0.03);
  EXPECT_EQ(c.threshold_lo, 1.0);
  // An upper threshold c1 below the plateau keeps only the partial-volume rim.
  s = search();
  s.threshold_lo = 100, s.threshold_hi = 2400, s.background = 0;
  const FiducialCentre rim = fiducial_centre(sc.vol, sc.centre, s, "rim");
  EXPECT_EQ(rim.threshold_hi, 2400);
  EXPECT_LT(rim.voxels_used, c.voxels_used);  // the interior (2500) is left out
  EXPECT_GT(rim.radius_mm, 5.0);              // a shell: more second moment than the ball
}

TEST(FiducialCentre, BadInputIsOneLine) {
  SphereCase sc;
  sc.build(4);
  expect_error([&] { fiducial_centre(sc.vol, sc.centre, search(0), "f"); }, {"f", "radius"});
  expect_error([&] { fiducial_centre(sc.vol, Vec3(NAN, 0, 0), search(), "f"); }, {"f", "not finite"});
  FiducialSearch s = search();
  s.threshold_lo = 10, s.threshold_hi = 5;
  expect_error([&] { fiducial_centre(sc.vol, sc.centre, s, "f"); }, {"f", "c1"});
  s = search();
  s.threshold_lo = 1e6;
  expect_error([&] { fiducial_centre(sc.vol, sc.centre, s, "f"); }, {"f", "passes the threshold"});
  s = search();
  s.weighting = FiducialWeighting::Intensity;
  s.threshold_lo = -5;
  expect_error([&] { fiducial_centre(sc.vol, sc.centre, s, "f"); }, {"f", "c0 > 0"});
  expect_error([&] { fiducial_centre(sc.vol, sc.centre, search(500), "f"); }, {"f", "radius in mm"});
  // Far from the sphere: nothing but background.
  expect_error([&] { fiducial_centre(sc.vol, sc.vol.T_ct_ijk() * Vec3(5, 5, 5), search(1), "f"); },
               {"f", "nothing brighter"});
}

// ---------------------------------------------------------------------------------
// Back-projection
// ---------------------------------------------------------------------------------

// A pinhole imager 1000 mm from the isocentre, its S z axis towards it, rotated `angle_deg` about y.
Mat4 T_w_s(double angle_deg) {
  const Mat3 R = rotation_euler_deg(0, angle_deg, 0);
  Mat4 T = Mat4::Identity();
  T.topLeftCorner<3, 3>() = R;
  T.topRightCorner<3, 1>() = -1000.0 * (R * Vec3::UnitZ());
  return T;
}
Imager pinhole(const std::string& name, double angle_deg) {
  return imager_from_pinhole(name, 1500, 200, 190, 1000, 960, 0.4, 0.4, T_w_s(angle_deg), name);
}
// Eq. 6.13 by hand: S coordinates (x, y, z) -> (r, s) = (f x / z + r0, f y / z + s0) mm -> pixels.
Vec2 project_px(double angle_deg, const Vec3& p_w) {
  const Vec3 p = T_w_s(angle_deg).inverse().topLeftCorner<3, 4>() * p_w.homogeneous();
  return Vec2((1500 * p.x() / p.z() + 200) / 0.4, (1500 * p.y() / p.z() + 190) / 0.4);
}

TEST(BackProject, AKnownPointsImagesGiveItBackExactly) {
  const Imager a = pinhole("a", -45), b = pinhole("b", 45), c = pinhole("c", 10);
  std::mt19937_64 rng(2);
  std::uniform_real_distribution<double> u(-80, 80);
  for (int k = 0; k < 50; ++k) {
    const Vec3 p(u(rng), u(rng), u(rng));
    const BackProjection bp = back_project(
        {ray_through_pixel(a, project_px(-45, p), "a"), ray_through_pixel(b, project_px(45, p), "b")}, "p");
    EXPECT_LT((bp.point_w_mm - p).norm(), 1e-9);
    EXPECT_LT(bp.residual_mm, 1e-9);
    // Eigenvalues 2, 1 + |cos theta|, 1 - |cos theta| (lines: theta and 180 - theta are alike).
    const double cos_ab = std::abs((p - a.source_w_mm).normalized().dot((p - b.source_w_mm).normalized()));
    EXPECT_NEAR(bp.angle_deg, std::acos(cos_ab) / kDegToRad, 1e-9);
    EXPECT_NEAR(bp.condition, 2.0 / (1.0 - cos_ab), 1e-9);
    EXPECT_NEAR(bp.depth_mm[0], (p - a.source_w_mm).norm(), 1e-9);
    // The plate form (eq. 6.13's detector mm: pixel times pitch) is the same ray; three views too.
    const Vec2 pl = 0.4 * project_px(10, p);
    const BackProjection b3 =
        back_project({ray_through_pixel(a, project_px(-45, p), "a"),
                      ray_through_pixel(b, project_px(45, p), "b"), ray_through_plate(c, pl, "c")},
                     "p3");
    EXPECT_LT((b3.point_w_mm - p).norm(), 1e-9);
  }
}

TEST(BackProject, TwoSkewRaysGiveTheMidpointAndTheirDistance) {
  // x axis at z = 0 and a line along y at z = 3 through x = 7: closest points (7, 0, 0) and (7, 0, 3).
  Ray r0, r1;
  r0.origin_w_mm = Vec3(-500, 0, 0), r0.direction_w = Vec3::UnitX(), r0.detector_w_mm = Vec3(1000, 0, 0);
  r1.origin_w_mm = Vec3(7, -800, 3), r1.direction_w = Vec3::UnitY(), r1.detector_w_mm = Vec3(7, 700, 3);
  const BackProjection bp = back_project({r0, r1}, "skew");
  EXPECT_LT((bp.point_w_mm - Vec3(7, 0, 1.5)).norm(), 1e-12);
  EXPECT_NEAR(bp.residual_mm, 3.0, 1e-12);
  EXPECT_NEAR(bp.distance_mm[0], 1.5, 1e-12);
  EXPECT_NEAR(bp.depth_mm[1], 800, 1e-12);
  EXPECT_NEAR(bp.detector_error_mm[0], 1.5 * 1500 / 507, 1e-9);  // magnified to the detector
}

TEST(BackProject, StiffNearlyParallelRaysAreRefusedWithTheirConditioning) {
  const Vec3 p(10, -20, 30);
  for (double sep : {0.5, 2.0, 10.0}) {
    std::vector<Ray> rays = {ray_through_pixel(pinhole("a", 0), project_px(0, p), "a"),
                             ray_through_pixel(pinhole("b", sep), project_px(sep, p), "b")};
    if (sep < 1) {
      expect_error([&] { back_project(rays, "points[4]"); }, {"points[4]", "parallel", "condition number"});
      EXPECT_LT((back_project(rays, "p", 0.1).point_w_mm - p).norm(), 1e-6);  // allowed when asked
    } else {
      const BackProjection bp = back_project(rays, "p");
      const double theta = bp.angle_deg * kDegToRad;
      EXPECT_NEAR(bp.condition, 2 / (1 - std::cos(theta)), 1e-6 * bp.condition);  // ~ 4 / theta^2
      EXPECT_LT((bp.point_w_mm - p).norm(), 1e-7);
    }
  }
  // Opposed views (sources facing each other) are parallel lines too.
  Ray r0, r1;
  r0.origin_w_mm = Vec3(0, 0, -1000), r0.direction_w = Vec3::UnitZ(), r0.detector_w_mm = Vec3(0, 0, 500);
  r1.origin_w_mm = Vec3(0, 0, 1000), r1.direction_w = -Vec3::UnitZ(), r1.detector_w_mm = Vec3(0, 0, -500);
  expect_error([&] { back_project({r0, r1}, "opposed"); }, {"opposed", "parallel"});
}

TEST(BackProject, StiffAPointBehindASourceIsRefused) {
  // Two rays that cross only behind the first source.
  Ray r0, r1;
  r0.origin_w_mm = Vec3(0, 0, 0), r0.direction_w = Vec3::UnitZ(), r0.detector_w_mm = Vec3(0, 0, 1500);
  r1.origin_w_mm = Vec3(-1000, 0, -1000), r1.direction_w = Vec3::UnitX(),
  r1.detector_w_mm = Vec3(500, 0, -1000);
  expect_error([&] { back_project({r0, r1}, "points[1]"); }, {"points[1]", "view 0", "behind its source"});
}

TEST(BackProject, BadInputIsOneLine) {
  const Imager a = pinhole("a", 0);
  expect_error([&] { back_project({ray_through_pixel(a, Vec2(1, 2), "a")}, "p"); },
               {"p", "at least 2 views"});
  expect_error([&] { ray_through_pixel(a, Vec2(NAN, 2), "points[0].image_px.a"); },
               {"points[0].image_px.a", "not finite"});
  expect_error([&] { ray_through_plate(a, Vec2(1, INFINITY), "q"); }, {"q", "not finite"});
}

// ---------------------------------------------------------------------------------
// Registration from fiducials, pivot helpers
// ---------------------------------------------------------------------------------

std::vector<Vec3> fiducial_layout() {  // 6 spheres on a head-sized cradle (world mm)
  return {Vec3(80, 0, 0),   Vec3(-80, 10, 5), Vec3(0, 90, -10),
          Vec3(5, -85, 20), Vec3(10, 5, 95),  Vec3(-40, 40, -60)};
}

TEST(FiducialRegistration, RecoversAKnownTransformAndItsResiduals) {
  std::mt19937_64 rng(5);
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.linear() = test::random_rotation(rng);
  T.translation() = Vec3(120, -300, 850);  // a CT far from the world origin
  const auto w = fiducial_layout();
  std::vector<Vec3> ct;
  for (const Vec3& p : w) ct.push_back(T * p);
  const FiducialRegistration reg = register_fiducials(ct, w, "f");
  EXPECT_LT((reg.T_ct_w.matrix() - T.matrix()).norm(), 1e-9);
  EXPECT_LT(reg.fre_mm, 1e-9);
  ASSERT_EQ(reg.residual_ct_mm.size(), w.size());
  // One fiducial displaced by 2 mm shows as the largest residual.
  ct[3] += Vec3(0, 2, 0);
  const FiducialRegistration bad = register_fiducials(ct, w, "f");
  size_t worst = 0;
  for (size_t i = 0; i < w.size(); ++i)
    if (bad.residual_ct_mm[i].norm() > bad.residual_ct_mm[worst].norm()) worst = i;
  EXPECT_EQ(worst, 3u);
  expect_error(
      [&] {
        register_fiducials({Vec3(0, 0, 0), Vec3(1, 0, 0), Vec3(2, 0, 0)},
                           {Vec3(0, 0, 0), Vec3(1, 0, 0), Vec3(2, 0, 0)}, "w.json: points_w_mm");
      },
      {"w.json: points_w_mm", "collinear"});
}

TEST(FiducialRegistration, FreAndExpectedTreMatchMonteCarlo) {
  // Fitzpatrick, West & Maurer: <FRE^2> = (1 - 2/N) FLE^2 and the expected TRE at a target.
  std::mt19937_64 rng(11);
  const double fle = 0.4;  // mm, isotropic: per axis fle / sqrt(3)
  std::normal_distribution<double> g(0, fle / std::sqrt(3.0));
  const auto w = fiducial_layout();
  const Vec3 target(30, -20, 150);  // beyond the fiducials: TRE grows
  double fre2 = 0, tre2 = 0, expected2 = 0;
  const int trials = 2000;
  for (int t = 0; t < trials; ++t) {
    std::vector<Vec3> ct;
    for (const Vec3& p : w) ct.push_back(p + Vec3(g(rng), g(rng), g(rng)));
    const FiducialRegistration reg = register_fiducials(ct, w, "mc");
    fre2 += reg.fre_mm * reg.fre_mm;
    tre2 += (reg.T_ct_w * target - target).squaredNorm();
    expected2 += std::pow(reg.expected_tre_mm(target), 2);
  }
  const double n = static_cast<double>(w.size());
  EXPECT_NEAR(fre2 / trials, (1 - 2 / n) * fle * fle, 0.05 * fle * fle);
  EXPECT_NEAR(std::sqrt(expected2 / trials), std::sqrt(tre2 / trials), 0.1 * std::sqrt(tre2 / trials));
}

TEST(Pivot, NearRotationsAreMadeExactAndOthersRefused) {
  std::mt19937_64 rng(4);
  const Mat3 R = test::random_rotation(rng);
  Mat3 printed = R;
  for (int i = 0; i < 9; ++i) printed(i / 3, i % 3) = std::round(R(i / 3, i % 3) * 1e5) / 1e5;  // 5 digits
  const Mat3 exact = nearest_rotation(printed, 1e-4, "poses[0]");
  EXPECT_LT((exact.transpose() * exact - Mat3::Identity()).norm(), 1e-14);
  EXPECT_LT((exact - R).norm(), 1e-4);
  expect_error([&] { nearest_rotation(2.0 * R, 1e-4, "poses[3]"); }, {"poses[3]", "not a rotation"});
  expect_error([&] { nearest_rotation(-R, 1e-4, "poses[3]"); }, {"poses[3]", "det"});
}

// ---------------------------------------------------------------------------------
// The commands
// ---------------------------------------------------------------------------------

class CalibFiducialsCli : public ::testing::Test {
 protected:
  void SetUp() override { dir_ = test::scratch_dir(); }
  std::string path(const std::string& name) const { return (dir_ / name).string(); }
  std::string write(const std::string& name, const json& j) const {
    test::write_text(dir_ / name, j.dump(1));
    return path(name);
  }
  json read(const std::string& name) const { return json::parse(test::read_text(dir_ / name)); }
  // Bad input: exit 1, one line "drrlab: error: ..." holding every needle, no output file.
  void expect_bad(const std::string& args, const std::string& out,
                  const std::vector<std::string>& needles) const {
    const auto r = run_cli("-q " + args);
    EXPECT_EQ(r.exit_code, 1) << r.output;
    std::string line = r.output;
    while (!line.empty() && line.back() == '\n') line.pop_back();
    EXPECT_EQ(line.find('\n'), std::string::npos) << r.output;
    EXPECT_EQ(line.rfind("drrlab: error: ", 0), 0u) << r.output;
    for (const auto& n : needles)
      EXPECT_NE(line.find(n), std::string::npos) << "missing \"" << n << "\" in " << line;
    EXPECT_FALSE(std::filesystem::exists(out)) << out;
  }
  std::filesystem::path dir_;
};

TEST_F(CalibFiducialsCli, PivotRecoversTheTipFromBothPoseForms) {
  std::mt19937_64 rng(9);
  std::uniform_real_distribution<double> ang(-30, 30);
  const Vec3 tip(2, -1, 160), pivot(50, 20, -900);
  json poses = json::array();
  for (int i = 0; i < 60; ++i) {
    const Mat3 R = rotation_euler_deg(ang(rng), ang(rng), ang(rng));
    const Vec3 t = pivot - R * tip;
    if (i % 2) {
      json rows = json::array();
      for (int r = 0; r < 3; ++r) rows.push_back({R(r, 0), R(r, 1), R(r, 2), t(r)});
      rows.push_back({0, 0, 0, 1});
      poses.push_back(rows);
    } else {
      poses.push_back(
          {{"R", {{R(0, 0), R(0, 1), R(0, 2)}, {R(1, 0), R(1, 1), R(1, 2)}, {R(2, 0), R(2, 1), R(2, 2)}}},
           {"t", {t.x(), t.y(), t.z()}}});
    }
  }
  const std::string in = write("poses.json", {{"poses", poses}});
  const auto r = run_cli("-q calib pivot " + in + " --out " + path("tip.json"));
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const json out = read("tip.json");
  for (int a = 0; a < 3; ++a) {
    EXPECT_NEAR(out["tip_mm"][a].get<double>(), tip(a), 1e-8);
    EXPECT_NEAR(out["pivot_mm"][a].get<double>(), pivot(a), 1e-8);
  }
  EXPECT_LT(out["rms_mm"].get<double>(), 1e-8);
  EXPECT_EQ(out["residuals_mm"].size(), 60u);
  EXPECT_GT(out["condition"].get<double>(), 1.0);

  // Bad input: identical poses (a perfect but meaningless fit), a non-rotation, a malformed file.
  json same = json::array();
  for (int i = 0; i < 5; ++i) same.push_back(poses[0]);
  expect_bad("calib pivot " + write("same.json", {{"poses", same}}) + " --out " + path("o.json"),
             path("o.json"), {"same.json", "poses", "do not rotate"});
  json scaled = poses;
  scaled[1][0][0] = 3.0;
  expect_bad("calib pivot " + write("scaled.json", {{"poses", scaled}}) + " --out " + path("o.json"),
             path("o.json"), {"scaled.json", "poses[1]", "not a rotation"});
  json last_row = poses;
  last_row[1][3][3] = 2.0;
  expect_bad("calib pivot " + write("row.json", {{"poses", last_row}}) + " --out " + path("o.json"),
             path("o.json"), {"row.json", "poses[1][3]"});
  test::write_text(dir_ / "broken.json", "{\"poses\": [");
  expect_bad("calib pivot " + path("broken.json") + " --out " + path("o.json"), path("o.json"),
             {"broken.json", "not valid JSON"});
  expect_bad(
      "calib pivot " + write("few.json", {{"poses", {poses[0], poses[1]}}}) + " --out " + path("o.json"),
      path("o.json"), {"few.json", "at least 3"});
  expect_bad(
      "calib pivot " + write("typo.json", {{"poses", poses}, {"pose", 1}}) + " --out " + path("o.json"),
      path("o.json"), {"typo.json", "pose", "unknown field"});
}

TEST_F(CalibFiducialsCli, FiducialsThenRegistrationRecoverTheCtPose) {
  // A 0.7 x 0.7 x 3 mm oblique CT (MetaImage, direction written out) with 4 aluminium spheres whose
  // world positions are known: calib fiducials finds them, calib fiducial-registration the pose.
  const Vec3 spacing(0.7, 0.7, 3);
  const Mat3 D = rotation_euler_deg(0, 0, 12);
  const std::array<int64_t, 3> dims{150, 150, 40};
  const Vec3 origin(-50, -60, -40);
  const Mat3 A = D * spacing.asDiagonal();
  const std::vector<Vec3> ijk = {Vec3(30.3, 40.2, 10.4), Vec3(110.6, 35.1, 20.7), Vec3(70.2, 115.8, 15.1),
                                 Vec3(75.5, 70.4, 30.2)};
  Volume vol = voxelise_sphere(dims, spacing, D, origin, origin + A * ijk[0], 5, 2500, 40, 8);
  for (size_t n = 1; n < ijk.size(); ++n) {
    const Volume s = voxelise_sphere(dims, spacing, D, origin, origin + A * ijk[n], 5, 2500, 40, 8);
    for (size_t v = 0; v < vol.data.size(); ++v) vol.data[v] += s.data[v] - 40.0f;
  }
  write_metaimage(dir_ / "ct.mha", vol);
  json approx = json::array(), world = json::array();
  Eigen::Isometry3d T_w_ct = Eigen::Isometry3d::Identity();
  T_w_ct.linear() = rotation_euler_deg(5, -8, 20);
  T_w_ct.translation() = Vec3(10, 400, -30);
  for (const Vec3& q : ijk) {
    const Vec3 c = origin + A * q;
    approx.push_back({c.x() + 1.5, c.y() - 1.0, c.z() + 2.0});  // a priori, ~3 mm off
    const Vec3 w = T_w_ct * c;
    world.push_back({w.x(), w.y(), w.z()});
  }
  const std::string at = write("at.json", {{"approx_ct_mm", approx}, {"names", {"f1", "f2", "f3", "f4"}}});
  auto r = run_cli("-q calib fiducials " + path("ct.mha") + " --at " + at + " --radius-mm 5 --out " +
                   path("centres.json"));
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const json centres = read("centres.json");
  ASSERT_EQ(centres["centres_ct_mm"].size(), 4u);
  for (size_t n = 0; n < 4; ++n) {
    Vec3 c;
    for (int a = 0; a < 3; ++a) c(a) = centres["centres_ct_mm"][n][a].get<double>();
    EXPECT_LT((c - (origin + A * ijk[n])).norm(), 0.03) << n;
    EXPECT_TRUE(centres["fiducials"][n]["converged"].get<bool>());
  }
  // The world points, with a target (the CT centre) to report the TRE at.
  const Vec3 target_ct = vol.center_ct_mm(), target_w = T_w_ct * target_ct;
  const std::string wp =
      write("world.json", {{"points_w_mm", world},
                           {"targets_w_mm", {{target_w.x(), target_w.y(), target_w.z()}}},
                           {"targets_ct_mm", {{target_ct.x(), target_ct.y(), target_ct.z()}}}});
  r = run_cli("-q calib fiducial-registration " + path("centres.json") + " " + wp + " --out " +
              path("pose.json"));
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const json pose = read("pose.json");
  Mat4 T;
  for (int i = 0; i < 16; ++i) T(i / 4, i % 4) = pose["T_ct_w"][i / 4][i % 4].get<double>();
  EXPECT_LT((T.topLeftCorner<3, 3>() - T_w_ct.inverse().linear()).norm(), 1e-3);  // ~0.03 mm over ~100 mm
  EXPECT_LT(pose["fre_mm"].get<double>(), 0.03);
  EXPECT_EQ(pose["residuals"].size(), 4u);
  EXPECT_LT(pose["targets"][0]["tre_mm"].get<double>(), 0.05);
  EXPECT_GT(pose["targets"][0]["expected_tre_mm"].get<double>(), 0.0);
  EXPECT_EQ(pose["pose"]["parameterization"], "euler");
  // The scene pose is the same transform: p_ct = R (p_w - c) + c + t.
  EXPECT_EQ(pose["pose"]["values"].size(), 6u);

  // Bad input.
  expect_bad("calib fiducials " + path("ct.mha") + " --at " +
                 write("edge.json", {{"approx_ct_mm", {approx[0], {origin.x(), origin.y(), origin.z()}}}}) +
                 " --radius-mm 5 --out " + path("o.json"),
             path("o.json"), {"edge.json", "approx_ct_mm[1]"});
  expect_bad("calib fiducials " + path("ct.mha") + " --at " +
                 write("names.json", {{"approx_ct_mm", approx}, {"names", {"a"}}}) + " --radius-mm 5 --out " +
                 path("o.json"),
             path("o.json"), {"names.json", "names", "one per point"});
  expect_bad("calib fiducials " + path("ct.mha") + " --at " +
                 write("nan.json", {{"approx_ct_mm", {{1, 2}}}}) + " --radius-mm 5 --out " + path("o.json"),
             path("o.json"), {"nan.json", "approx_ct_mm[0]"});
  expect_bad(
      "calib fiducials " + path("missing.nii.gz") + " --at " + at + " --radius-mm 5 --out " + path("o.json"),
      path("o.json"), {"missing.nii.gz"});
  expect_bad("calib fiducials " + path("ct.mha") + " --at " + at + " --radius-mm -2 --out " + path("o.json"),
             path("o.json"), {"--radius-mm"});
  json three = world;
  three.erase(3);
  expect_bad("calib fiducial-registration " + path("centres.json") + " " +
                 write("w3.json", {{"points_w_mm", three}}) + " --out " + path("o.json"),
             path("o.json"), {"w3.json", "points_w_mm", "3 points for the 4 centres"});
  json nulls = world;
  nulls[0] = nullptr, nulls[1] = nullptr;
  expect_bad("calib fiducial-registration " + path("centres.json") + " " +
                 write("wnull.json", {{"points_w_mm", nulls}}) + " --out " + path("o.json"),
             path("o.json"), {"wnull.json", "2 fiducials measured in both frames"});
  // One null (a fiducial the pointer did not reach) is skipped.
  nulls[1] = world[1];
  r = run_cli("-q calib fiducial-registration " + path("centres.json") + " " +
              write("w1.json", {{"points_w_mm", nulls}}) + " --out " + path("pose3.json"));
  ASSERT_EQ(r.exit_code, 0) << r.output;
  EXPECT_EQ(read("pose3.json")["fiducials_used"].get<int>(), 3);
}

TEST_F(CalibFiducialsCli, SpheresBlendedIntoTheRealChestCtAreFound) {
  // Realistic size and background: 1 cm aluminium spheres (2500 HU) blended into the real chest CT
  // (1.5 mm voxels, NIfTI) beside lung, soft tissue and bone, found from starts ~2 mm off.
  DRRLAB_REQUIRE_DATA(file, "chest_ct_1p5mm.nii.gz");
  Volume ct = read_volume(file);
  const Mat3 A = ct.direction * ct.spacing_mm.asDiagonal();
  const std::vector<Vec3> ijk = {Vec3(30.3, 60.7, 40.2), Vec3(60.5, 63.1, 82.8), Vec3(90.1, 40.4, 120.6),
                                 Vec3(59.8, 100.2, 60.3)};
  json approx = json::array();
  for (const Vec3& q : ijk) {
    const Vec3 c = ct.origin_mm + A * q;
    const Volume f = voxelise_sphere(ct.dims, ct.spacing_mm, ct.direction, ct.origin_mm, c, 5, 1, 0, 8);
    for (size_t k = 0; k < ct.data.size(); ++k)
      ct.data[k] = (1 - f.data[k]) * ct.data[k] + f.data[k] * 2500.0f;
    approx.push_back({c.x() + 1.2, c.y() - 1.1, c.z() + 0.9});
  }
  write_nifti(dir_ / "chest_spheres.nii.gz", ct);
  const auto r =
      run_cli("-q calib fiducials " + path("chest_spheres.nii.gz") + " --at " +
              write("at.json", {{"approx_ct_mm", approx}}) + " --radius-mm 5 --out " + path("c.json"));
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const json out = read("c.json");
  for (size_t n = 0; n < ijk.size(); ++n) {
    const Vec3 truth = ct.origin_mm + A * ijk[n];
    Vec3 c;
    for (int a = 0; a < 3; ++a) c(a) = out["centres_ct_mm"][n][a].get<double>();
    EXPECT_LT((c - truth).norm(), 0.3) << n;
    EXPECT_NEAR(out["fiducials"][n]["radius_mm"].get<double>(), 5.0, 0.5) << n;
  }
  // Where there is no sphere the estimate wanders after anatomy: refused, not reported as a fiducial.
  const Vec3 none = ct.origin_mm + A * Vec3(3, 3, 3);  // air and the scanner's table
  expect_bad("calib fiducials " + path("chest_spheres.nii.gz") + " --at " +
                 write("none.json", {{"approx_ct_mm", {approx[0], {none.x(), none.y(), none.z()}}}}) +
                 " --radius-mm 5 --out " + path("o.json"),
             path("o.json"), {"none.json", "approx_ct_mm[1]", "is there a sphere"});
}

TEST_F(CalibFiducialsCli, BackprojectReadsTheImagersOfCalibProjection) {
  auto imager_json = [](const std::string& name, double angle_deg) {
    const Mat4 T = T_w_s(angle_deg);
    json rows = json::array();
    for (int r = 0; r < 4; ++r) rows.push_back({T(r, 0), T(r, 1), T(r, 2), T(r, 3)});
    return json{{"name", name},
                {"pinhole",
                 {{"f", 1500}, {"r0", 200}, {"s0", 190}, {"pixels", {1000, 960}}, {"spacing", {0.4, 0.4}}}},
                {"T_w_s", rows}};
  };
  const std::string imagers = write(
      "imagers.json", {{"imagers", {imager_json("a", -45), imager_json("b", 45)}}, {"rms_mm", {{"a", 0.1}}}});
  const Vec3 p(12, -30, 45), q(-60, 20, 5);
  const Vec2 pa = project_px(-45, p), pb = project_px(45, p), qa = project_px(-45, q), qb = project_px(45, q);
  const json points = {
      {"points",
       {{{"name", "vertex"}, {"image_px", {{"a", {pa.x(), pa.y()}}, {"b", {pb.x(), pb.y()}}}}},
        {{"name", "q"},
         {"plate_mm", {{"a", {0.4 * qa.x(), 0.4 * qa.y()}}, {"b", {0.4 * qb.x(), 0.4 * qb.y() + 0.5}}}}}}}};
  auto r = run_cli("-q calib backproject " + imagers + " " + write("points.json", points) + " --out " +
                   path("p3.json"));
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const json out = read("p3.json");
  for (int a = 0; a < 3; ++a) EXPECT_NEAR(out["points"][0]["point_w_mm"][a].get<double>(), p(a), 1e-8);
  EXPECT_LT(out["points"][0]["residual_mm"].get<double>(), 1e-8);
  // 0.5 mm off on b's plate, ~1000/1500 of it at the point, shared between the rays: a residual.
  EXPECT_GT(out["points"][1]["residual_mm"].get<double>(), 0.2);
  EXPECT_LT(out["points"][1]["residual_mm"].get<double>(), 0.5);
  EXPECT_NEAR(out["points"][1]["angle_deg"].get<double>(), 90, 5);
  EXPECT_EQ(out["points"][0]["views"].size(), 2u);

  // Bad input.
  const std::string o = path("o.json");
  expect_bad("calib backproject " + imagers + " " +
                 write("one.json", {{"points", {{{"image_px", {{"a", {1, 2}}, {"b", nullptr}}}}}}}) +
                 " --out " + o,
             o, {"one.json", "points[0].image_px", "seen by 1"});
  expect_bad("calib backproject " + imagers + " " +
                 write("who.json", {{"points", {{{"image_px", {{"a", {1, 2}}, {"c", {3, 4}}}}}}}}) +
                 " --out " + o,
             o, {"who.json", "points[0].image_px.c", "unknown field"});
  expect_bad(
      "calib backproject " + imagers + " " +
          write("both.json", {{"points", {{{"image_px", {{"a", {1, 2}}}}, {"plate_mm", {{"a", {1, 2}}}}}}}}) +
          " --out " + o,
      o, {"both.json", "points[0]", "exactly one"});
  expect_bad("calib backproject " + imagers + " " +
                 write("short.json", {{"points", {{{"image_px", {{"a", {1}}, {"b", {3, 4}}}}}}}}) +
                 " --out " + o,
             o, {"short.json", "points[0].image_px.a"});
  json bad_imagers = {{"imagers", {imager_json("a", -45), imager_json("b", 45)}}};
  bad_imagers["imagers"][1]["pinhole"]["f"] = -3;
  expect_bad(
      "calib backproject " + write("badim.json", bad_imagers) + " " + path("points.json") + " --out " + o, o,
      {"badim.json", "imagers[1]"});
  const std::string parallel = write("par.json", {{"imagers", {imager_json("a", 0), imager_json("b", 0.3)}}});
  const Vec2 p0 = project_px(0, p), p1 = project_px(0.3, p);
  expect_bad("calib backproject " + parallel + " " +
                 write("pp.json",
                       {{"points", {{{"image_px", {{"a", {p0.x(), p0.y()}}, {"b", {p1.x(), p1.y()}}}}}}}}) +
                 " --out " + o,
             o, {"pp.json", "points[0]", "parallel"});
  expect_bad(
      "calib backproject " + write("noim.json", {{"cameras", 1}}) + " " + path("points.json") + " --out " + o,
      o, {"noim.json", "imagers"});
}

}  // namespace
}  // namespace drrlab::calib
