// Tests of reference/mesh/composite.h: meshes in scenes (volume.meshes), composited with every
// reference method (U = U_base + sum mu_i chord_i, L over the union of supports), and their pose
// derivatives in closed form:
//   - compositing is exactly the base image plus the meshes' image (U, L, every dU/d channel);
//   - L is the union of the base's support and the meshes (a mesh poking out of the CT box adds
//     only its part outside; nested meshes count once);
//   - derivatives against Richardson-extrapolated central differences away from silhouettes and
//     triangle edges (<= 1e-6 relative), with a source inside a mesh too;
//   - the polyhedral chord and its derivative against the smooth ellipsoid (the analytic renderer)
//     as the tessellation refines: the chord's order (2) and the derivative's;
//   - bit-identical images for 1, 2 and 3 threads;
//   - scenes: parsing, one-line errors naming the field or the file, methods that refuse meshes, the CLI
//     end to end (no output file on error), the real pelvis CT with a cup.
// Stiff cases (../shared/stiff-cases.md): coincident faces of two meshes (rays across the shared
// face, through its edges and vertices, and inside its plane), nested meshes, a source inside a
// mesh, rays along the silhouette (left out of the derivative checks, where the chord is not
// differentiable).
#include <gtest/gtest.h>
#include <tbb/global_control.h>

#include <cmath>
#include <cstdio>
#include <random>

#include "core/error.h"
#include "core/image.h"
#include "pipeline/pipeline.h"
#include "reference/analytic.h"
#include "reference/exact_caster.h"
#include "reference/mesh/composite.h"
#include "reference/trilinear.h"
#include "test_util.h"

namespace drrlab {
namespace {

using test::ap_imager;

// A 24^3 volume of 4 mm voxels around the origin with smooth random-ish values (1/mm).
Volume test_volume() {
  Volume v;
  v.dims = {24, 24, 24};
  v.spacing_mm = Vec3(4, 4, 4);
  v.origin_mm = Vec3(-46, -46, -46);
  v.data.resize(24 * 24 * 24);
  std::mt19937_64 rng(7);
  std::uniform_real_distribution<double> u(0.0, 0.03);
  for (float& x : v.data) x = static_cast<float>(u(rng));
  v.format = "test";
  return v;
}

SceneMesh shape_mesh(TriangleMesh mesh, double mu, const Mat3& R = Mat3::Identity(),
                     const Vec3& t = Vec3::Zero(), const std::string& name = "test mesh") {
  transform_mesh(mesh, R, t);
  return make_scene_mesh(std::move(mesh), mu, name);
}

std::vector<SceneMesh> one(SceneMesh m) {
  std::vector<SceneMesh> v;
  v.push_back(std::move(m));
  return v;
}

RenderRequest request(bool L, bool derivatives) {
  RenderRequest r;
  r.want_L = L;
  r.derivatives = derivatives;
  return r;
}

// --- compositing --------------------------------------------------------------------------------

TEST(MeshComposite, MeshesAloneAreMuTimesTheChord) {
  const SceneMesh sphere = shape_mesh(make_sphere(30, 48, 24), 0.5, Mat3::Identity(), Vec3(3, 1, -2));
  const MeshCompositor r("exact", nullptr, one(sphere), nullptr);
  const Imager im = ap_imager(40, 40, 2.5);
  const Pose pose = test::euler_pose({1.5, -2, 0.5, 3, -4, 7});
  const Image img = r.render(im, pose, request(true, false));
  const Eigen::Isometry3d T = pose.T_ct_w();
  int hit = 0;
  for (int row = 0; row < im.rows; ++row)
    for (int c = 0; c < im.cols; ++c) {
      const Chord ch = sphere.chords->chord(T * im.source_w_mm, T * im.pixel_center_w(c, row));
      const size_t n = static_cast<size_t>(row) * im.cols + c;
      EXPECT_EQ(img.channel("U")[n], 0.5 * ch.length_mm);
      EXPECT_NEAR(img.channel("L")[n], ch.length_mm, 1e-12 * (1 + ch.length_mm));
      hit += ch.length_mm > 0;
    }
  EXPECT_GT(hit, 200);
}

TEST(MeshComposite, CompositeIsExactlyBasePlusMeshes) {
  const Volume mu = test_volume();
  // A cup inside the CT box, tilted.
  const SceneMesh cup =
      shape_mesh(make_cup(20, 4, 3, 64, 24), 0.12, rotation_euler_deg(30, -20, 10), Vec3(5, -3, 2));
  const Imager im = ap_imager(48, 40, 2.0);
  const Pose pose = test::euler_pose({2, -1, 3, 1.5, 0.5, -2});
  struct Case {
    std::string method;
    std::unique_ptr<Renderer> base, alone;
    double lo, hi;
    bool derivatives;
  };
  std::vector<Case> cases;
  cases.push_back(
      {"exact", std::make_unique<ExactCaster>(mu), std::make_unique<ExactCaster>(mu), -0.5, 0.5, false});
  cases.push_back({"trilinear", std::make_unique<TrilinearIntegrator>(mu),
                   std::make_unique<TrilinearIntegrator>(mu), -1.0, 1.0, true});
  for (Case& c : cases) {
    SCOPED_TRACE(c.method);
    const MeshCompositor comp(c.method, std::move(c.base), one(cup), voxel_box_support(mu, c.lo, c.hi));
    const MeshCompositor meshes(c.method, nullptr, one(cup), nullptr);
    const RenderRequest req = request(true, c.derivatives);
    const Image both = comp.render(im, pose, req), base = c.alone->render(im, pose, req),
                mesh = meshes.render(im, pose, req);
    ASSERT_EQ(both.names, base.names);
    double added = 0;
    for (size_t n = 0; n < both.channel("U").size(); ++n) {
      EXPECT_EQ(both.channel("U")[n], base.channel("U")[n] + mesh.channel("U")[n]);
      EXPECT_EQ(both.channel("L")[n], base.channel("L")[n]);  // the cup is inside the box
      for (const std::string& name : both.names) {
        if (name.rfind("dU/d", 0) == 0) {
          EXPECT_EQ(both.channel(name)[n], base.channel(name)[n] + mesh.channel(name)[n]);
        }
      }
      added = std::max(added, mesh.channel("U")[n]);
    }
    EXPECT_GT(added, 0.12 * 2 * 4 * 0.9);  // at least both walls of the shell somewhere
  }
}

TEST(MeshComposite, LIsTheUnionOfTheSupportAndTheMeshes) {
  // A box from y = -20 to y = +80 across the CT box (y in [-48, 48]), rays along +y (AP view) with
  // pixels inside the box's x-z section: the segment runs inside the CT box for 96 mm, and the mesh
  // adds 80 - 48 = 32 mm beyond it. A second box nested in the first counts once.
  const Volume mu = test_volume();
  std::vector<SceneMesh> meshes;
  meshes.push_back(shape_mesh(make_box(20, 100, 20), 0.1, Mat3::Identity(), Vec3(0, 30, 0)));
  meshes.push_back(shape_mesh(make_box(10, 40, 10), 0.2, Mat3::Identity(), Vec3(0, 50, 0)));
  const MeshCompositor comp("exact", std::make_unique<ExactCaster>(mu), meshes,
                            voxel_box_support(mu, -0.5, 0.5));
  const MeshCompositor alone("exact", nullptr, meshes, nullptr);
  const Imager im =
      ap_imager(9, 9, 1.0, 1000, 1100);  // pixels at y = 100 (beyond the box), 0.91 mm apart at y = 0
  const Pose id = test::euler_pose({0, 0, 0, 0, 0, 0});
  const Image both = comp.render(im, id, request(true, false)),
              m = alone.render(im, id, request(true, false));
  const ExactCaster ct(mu);
  const Image base = ct.render(im, id, request(true, false));
  for (size_t n = 0; n < both.channel("L").size(); ++n) {
    const double ray_len_per_y =
        (im.pixel_center_w(static_cast<int>(n % 9), static_cast<int>(n / 9)) - im.source_w_mm).norm() /
        1100.0;
    EXPECT_NEAR(base.channel("L")[n], 96.0 * ray_len_per_y, 1e-9);
    EXPECT_NEAR(both.channel("L")[n], 128.0 * ray_len_per_y, 1e-9);
    EXPECT_NEAR(m.channel("L")[n], 100.0 * ray_len_per_y, 1e-9);  // nested: the outer box once
    EXPECT_NEAR(m.channel("U")[n], (0.1 * 100 + 0.2 * 40) * ray_len_per_y, 1e-9);
  }
}

// --- stiff cases ----------------------------------------------------------------------------------

TEST(MeshCompositeStiff, CoincidentFacesOfTwoMeshes) {
  // Two unit-ish boxes sharing the face x = 0 (A: x in [-10, 0], B: x in [0, 10]), and a box C inside
  // A sharing A's face x = -10. Rays along x cross the shared faces (through their interiors, their
  // diagonals, edges and vertices); rays inside the plane x = 0 graze both A and B.
  std::vector<SceneMesh> meshes;
  meshes.push_back(shape_mesh(make_box(10, 8, 8), 0.1, Mat3::Identity(), Vec3(-5, 0, 0), "A"));
  meshes.push_back(shape_mesh(make_box(10, 8, 8), 0.3, Mat3::Identity(), Vec3(5, 0, 0), "B"));
  meshes.push_back(shape_mesh(make_box(4, 4, 4), 0.7, Mat3::Identity(), Vec3(-8, 0, 0), "C"));
  MeshRayScratch scratch;
  MeshRayResult r;
  std::vector<int64_t> flagged(3, 0);
  // Points of the face x = 0: centre, on the diagonal (the box's face is split along it), on edges
  // and at the corners.
  const double ys[] = {0.0, 1.25, 4.0, -4.0, 3.0};
  const double zs[] = {0.0, 1.25, 4.0, -4.0, -3.0};
  for (double y : ys)
    for (double z : zs) {
      const Vec3 a(-50, y, z), b(50, y, z);
      trace_meshes(meshes, a, b, nullptr, nullptr, 0, true, nullptr, scratch, r, &flagged);
      const bool inside_c = std::abs(y) < 2 && std::abs(z) < 2;
      const bool on_boundary = std::abs(y) == 4 || std::abs(z) == 4;
      if (on_boundary) {
        // Along an edge of A and B (outside C): each box's chord is 0 or 10 (one limit, consistently).
        bool allowed = false;
        for (double u : {0.0, 1.0, 3.0, 4.0}) allowed |= std::abs(r.U - u) < 1e-12;
        EXPECT_TRUE(allowed) << y << " " << z << " U " << r.U;
        continue;
      }
      EXPECT_NEAR(r.U, 0.1 * 10 + 0.3 * 10 + (inside_c ? 0.7 * 4 : 0.0), 1e-12) << y << " " << z;
      EXPECT_NEAR(r.chord_union_mm, 20.0, 1e-12) << y << " " << z;
    }
  // Inside the shared plane x = 0, across y: each of A and B is grazed along its face; the
  // perturbation gives each 0 or the full 8 mm, never anything between, and no flags.
  for (double z : {0.0, 1.0, -3.5}) {
    trace_meshes(meshes, Vec3(0, -30, z), Vec3(0, 30, z), nullptr, nullptr, 0, true, nullptr, scratch, r,
                 &flagged);
    bool allowed = false;
    for (double u : {0.0, 0.8, 2.4, 3.2}) allowed |= std::abs(r.U - u) < 1e-12;
    EXPECT_TRUE(allowed) << "z " << z << " U " << r.U;
  }
  EXPECT_EQ(flagged, std::vector<int64_t>(3, 0));
}

TEST(MeshCompositeStiff, SourceInsideAMesh) {
  // The source 100 mm before the origin inside a 400 mm box: every chord starts at the source.
  const SceneMesh box = shape_mesh(make_box(400, 400, 400), 0.01);
  const MeshCompositor r("exact", nullptr, one(box), nullptr);
  const Imager im = ap_imager(8, 8, 4.0, 100, 400);  // detector at y = 300, outside
  const Image img = r.render(im, test::euler_pose({0, 0, 0, 0, 0, 0}), request(true, false));
  for (size_t n = 0; n < img.channel("L").size(); ++n) {
    const Vec3 p = im.pixel_center_w(static_cast<int>(n % 8), static_cast<int>(n / 8));
    const double expected = (p - im.source_w_mm).norm() * 300.0 / 400.0;  // y from -100 to 200
    EXPECT_NEAR(img.channel("L")[n], expected, 1e-10);
    EXPECT_NEAR(img.channel("U")[n], 0.01 * expected, 1e-12);
  }
}

// --- derivatives ----------------------------------------------------------------------------------

// Pixels whose hits are all at least `margin_mm` from their triangle's edges and not grazing
// (|cos| between the ray and the normal >= min_cos): there the chord is smooth in the pose.
std::vector<char> smooth_mask(const std::vector<SceneMesh>& meshes, const Imager& im, const Pose& pose,
                              double margin_mm, double min_cos, int* kept) {
  std::vector<char> mask(static_cast<size_t>(im.cols) * im.rows, 1);
  const Eigen::Isometry3d T = pose.T_ct_w();
  const Vec3 a = T * im.source_w_mm;
  std::vector<ChordHit> hits;
  *kept = 0;
  for (int row = 0; row < im.rows; ++row)
    for (int c = 0; c < im.cols; ++c) {
      const Vec3 b = T * im.pixel_center_w(c, row);
      const Vec3 d = b - a;
      bool ok = true, any = false;
      for (const SceneMesh& m : meshes) {
        m.chords->chord(a, b, &hits);
        const TriangleMesh& mesh = m.chords->mesh();
        for (const ChordHit& h : hits) {
          if (h.t >= 1) continue;
          any = true;
          const auto& tri = mesh.triangles[static_cast<size_t>(h.triangle)];
          const Vec3 v[3] = {mesh.vertices_mm[tri[0]], mesh.vertices_mm[tri[1]], mesh.vertices_mm[tri[2]]};
          const Vec3 n = (v[1] - v[0]).cross(v[2] - v[0]);
          if (std::abs(n.normalized().dot(d.normalized())) < min_cos) ok = false;
          const Vec3 x = a + h.t * d;
          for (int e = 0; e < 3; ++e) {  // distance from x to edge (v[e], v[e+1])
            const Vec3 p = v[e], q = v[(e + 1) % 3];
            const double dist = (x - p).cross(q - p).norm() / (q - p).norm();
            if (dist < margin_mm) ok = false;
          }
        }
      }
      mask[static_cast<size_t>(row) * im.cols + c] = ok && any;
      *kept += ok && any;
    }
  return mask;
}

void check_mesh_derivatives(const std::vector<SceneMesh>& meshes, const Imager& im, const Pose& pose) {
  const MeshCompositor r("trilinear", nullptr, meshes, nullptr);
  GradientCheckOptions opt;
  int kept = 0;
  opt.mask = smooth_mask(meshes, im, pose, 0.05, 0.05, &kept);
  opt.label = "mesh chords";
  opt.scale_floor = 1e-4;  // U per mm or degree: a parameter the chords do not depend on (0 +- rounding)
  ASSERT_GT(kept, 100);
  const auto report =
      test::check_pose_derivatives(r, im, pose, test::pose_steps(pose, 2e-3, 2e-3, 2e-5), opt);
  for (size_t k = 0; k < pose.values.size(); ++k) {
    EXPECT_LT(report.param(k).rel_rms, 1e-6) << report.to_string();
    EXPECT_LT(report.param(k).rel_max, 1e-5) << report.to_string();
  }
}

TEST(MeshDerivatives, MatchRichardsonAwayFromSilhouettesAndEdges) {
  std::vector<SceneMesh> meshes;
  meshes.push_back(shape_mesh(make_sphere(25, 24, 12), 0.2, rotation_euler_deg(10, 20, 30), Vec3(-20, 5, 3)));
  meshes.push_back(
      shape_mesh(make_cup(22, 5, 4, 32, 12), 0.5, rotation_euler_deg(60, -30, 0), Vec3(25, -4, -6)));
  const Imager im = ap_imager(64, 48, 1.6);
  check_mesh_derivatives(meshes, im, test::euler_pose({1.5, -2, 0.5, 3, -4, 7}, Vec3(2, 1, -3)));
  check_mesh_derivatives(meshes, im, test::quaternion_pose({0.9, 0.1, -0.2, 0.3, 2, -1, 4}));
}

TEST(MeshDerivatives, SourceInsideAMeshMatchesRichardson) {
  // The source inside a cylinder (its chord starts at t = 0, which does not move in t).
  std::vector<SceneMesh> meshes;
  meshes.push_back(
      shape_mesh(make_cylinder(60, 300, 24, 3), 0.05, rotation_euler_deg(90, 10, 5), Vec3(3, -10, 2)));
  const Imager im = ap_imager(40, 40, 3.0, 100, 400);
  check_mesh_derivatives(meshes, im, test::euler_pose({0.5, -1, 0.5, 2, -1, 3}));
}

// The smooth ellipsoid (analytic renderer) against its inscribed tessellations.
TEST(MeshDerivatives, ConvergeToTheSmoothEllipsoid) {
  const Vec3 semi(40, 30, 25);
  const double mu = 0.02;
  const EllipsoidPhantom smooth({{Vec3::Zero(), semi, Vec3::Zero(), mu}}, "ellipsoid");
  const AnalyticRenderer analytic(smooth);
  const Imager im = ap_imager(64, 64, 1.6);
  const Pose pose = test::euler_pose({1, 2, -1, 2, -3, 1});
  const Image ref = analytic.render(im, pose, request(false, true));
  // Pixels well inside the silhouette (chord >= 40 % of the largest), where the derivative is bounded.
  std::vector<char> inner(ref.channel("U").size());
  double umax = 0;
  for (double u : ref.channel("U")) umax = std::max(umax, u);
  for (size_t n = 0; n < inner.size(); ++n) inner[n] = ref.channel("U")[n] > 0.4 * umax;
  // Per parameter: U's and each derivative's relative RMS; the order between sizes. ty runs along the
  // central ray (its derivative is small, from the beam's divergence only), so the derivatives are
  // measured against one common scale, the largest RMS of the smooth derivatives.
  const std::vector<std::string> names = pose.parameter_names();
  double scale = 0;
  for (const std::string& p : names) {
    double r2 = 0, count = 0;
    for (size_t q = 0; q < inner.size(); ++q)
      if (inner[q]) r2 += std::pow(ref.channel("dU/d" + p)[q], 2), ++count;
    scale = std::max(scale, std::sqrt(r2 / count));
  }
  std::printf("%8s %10s %6s", "n_polar", "U rel", "order");
  for (const std::string& p : names) std::printf(" %10s %6s", ("dU/d" + p).c_str(), "order");
  std::printf("\n");
  std::vector<double> prev(names.size() + 1, 0.0), order(names.size() + 1, 0.0), last(names.size() + 1, 0.0);
  for (int n : {16, 32, 64, 128}) {
    const MeshCompositor r(
        "analytic", nullptr,
        one(make_scene_mesh(make_ellipsoid(semi.x(), semi.y(), semi.z(), 2 * n, n), mu, "e")), nullptr);
    const Image img = r.render(im, pose, request(false, true));
    auto rms = [&](const std::string& ch, double* ref_rms) {
      double e2 = 0, r2 = 0, count = 0;
      for (size_t q = 0; q < inner.size(); ++q)
        if (inner[q])
          e2 += std::pow(img.channel(ch)[q] - ref.channel(ch)[q], 2), r2 += std::pow(ref.channel(ch)[q], 2),
              ++count;
      if (ref_rms) *ref_rms = std::sqrt(r2 / count);
      return std::sqrt(e2 / count);
    };
    std::vector<double> err;
    double u_ref = 0;
    err.push_back(rms("U", &u_ref) / u_ref);
    for (const std::string& p : names) err.push_back(rms("dU/d" + p, nullptr) / scale);
    std::printf("%8d", n);
    for (size_t k = 0; k < err.size(); ++k) {
      if (prev[k] > 0) order[k] = std::log2(prev[k] / err[k]);
      std::printf(" %10.3e %6.2f", err[k], order[k]);
      prev[k] = last[k] = err[k];
    }
    std::printf("\n");
  }
  EXPECT_GT(order[0], 1.9);  // inscribed polyhedron: U converges as O(1/n^2)
  EXPECT_LT(order[0], 2.1);
  EXPECT_LT(last[0], 2e-4);
  for (size_t k = 1; k < order.size(); ++k) {
    EXPECT_GT(order[k], 0.9) << names[k - 1];  // facet normals: the derivatives converge as O(1/n)
    EXPECT_LT(last[k], 0.05) << names[k - 1];
  }
}

// --- determinism ----------------------------------------------------------------------------------

TEST(MeshComposite, BitIdenticalForEveryThreadCount) {
  const Volume mu = test_volume();
  const SceneMesh cup =
      shape_mesh(make_cup(20, 4, 3, 96, 32), 0.12, rotation_euler_deg(30, -20, 10), Vec3(5, -3, 2));
  const MeshCompositor comp("trilinear", std::make_unique<TrilinearIntegrator>(mu), one(cup),
                            voxel_box_support(mu, -1, 1));
  const Imager im = ap_imager(70, 50, 1.3);
  const Pose pose = test::euler_pose({2, -1, 3, 1.5, 0.5, -2});
  std::vector<Image> images;
  for (int threads : {1, 2, 3}) {
    tbb::global_control c(tbb::global_control::max_allowed_parallelism, threads);
    images.push_back(comp.render(im, pose, request(true, true)));
  }
  for (size_t k = 1; k < images.size(); ++k)
    for (size_t ch = 0; ch < images[0].channels.size(); ++ch)
      EXPECT_EQ(images[k].channels[ch], images[0].channels[ch]);
}

// --- scenes ---------------------------------------------------------------------------------------

nlohmann::json mesh_scene_json(const nlohmann::json& volume, const std::string& method = "analytic") {
  nlohmann::json j = default_scene_json();
  j["volume"] = volume;
  j["render"] = {{"method", method}, {"channels", {"U", "L"}}};
  j["imagers"][0]["detector"]["pixels"] = {32, 32};
  j["imagers"][0]["detector"]["spacing"] = {8.0, 8.0};
  return j;
}

TEST(MeshScene, ParsesShapesFilesAndPlacements) {
  const auto dir = test::scratch_dir();
  write_obj(make_box(10, 20, 30), dir / "box.obj");
  const nlohmann::json cup = {{"type", "cup"},      {"outer_radius_mm", 27}, {"thickness_mm", 5},
                              {"rim_height_mm", 2}, {"n_azimuth", 32},       {"n_polar", 8}};
  const Scene s =
      parse_scene(mesh_scene_json({{"phantom", "shepp-logan-modified"},
                                   {"meshes",
                                    {{{"shape", cup},
                                      {"mu_per_mm", 0.12},
                                      {"T_ct_mesh", {0, -1, 0, 10, 1, 0, 0, 20, 0, 0, 1, 30, 0, 0, 0, 1}}},
                                     {{"file", "box.obj"}, {"mu_per_mm", 0.3}}}}}),
                  dir / "scene.json");
  ASSERT_EQ(s.volume.meshes.size(), 2u);
  EXPECT_TRUE(s.volume.has_base());
  EXPECT_EQ(s.volume.meshes[0].shape->type, "cup");
  EXPECT_EQ(s.volume.meshes[0].shape->n_azimuth, 32);
  EXPECT_EQ(s.volume.meshes[0].T_ct_mesh(1, 3), 20.0);
  EXPECT_EQ(s.volume.meshes[1].file, dir / "box.obj");
  // The renderer: the phantom plus the meshes, the box placed by its file's coordinates.
  const SceneData data = load_scene_data(s);
  const auto r = make_renderer(s, data);
  EXPECT_EQ(r->method(), "analytic");
  const auto* comp = dynamic_cast<const MeshCompositor*>(r.get());
  ASSERT_NE(comp, nullptr);
  EXPECT_NEAR(signed_volume_mm3(comp->meshes()[1].chords->mesh()), 6000.0, 1e-9);
  // Meshes alone.
  const Scene alone =
      parse_scene(mesh_scene_json({{"meshes", {{{"file", "box.obj"}, {"mu_per_mm", 0.3}}}}}, "exact"),
                  dir / "scene.json");
  EXPECT_FALSE(alone.volume.has_base());
  const Image img = make_renderer(alone, load_scene_data(alone))
                        ->render(alone.imagers[0], alone.poses[0], request(true, false));
  double umax = 0;
  for (double u : img.channel("U")) umax = std::max(umax, u);
  EXPECT_NEAR(umax, 0.3 * 20 * (1500.0 / 1500.0), 0.3);  // the box's 20 mm along y, slightly oblique
}

TEST(MeshSceneBadArg, OneLineErrorsNamingTheField) {
  const auto dir = test::scratch_dir();
  const nlohmann::json sphere = {{"type", "sphere"}, {"radius_mm", 10}};
  auto scene_with = [&](const nlohmann::json& mesh, const std::string& method = "analytic") {
    return mesh_scene_json({{"phantom", "shepp-logan"}, {"meshes", {mesh}}}, method);
  };
  auto parse = [&](const nlohmann::json& j) { return [j, &dir] { parse_scene(j, dir / "s.json"); }; };
  test::expect_error(parse(scene_with({{"shape", sphere}})), {"volume.meshes[0]", "mu_per_mm"});
  test::expect_error(parse(scene_with({{"shape", sphere}, {"file", "a.obj"}, {"mu_per_mm", 1}})),
                     {"volume.meshes[0]", "exactly one of"});
  test::expect_error(parse(scene_with({{"shape", {{"type", "torus"}}}, {"mu_per_mm", 1}})),
                     {"volume.meshes[0].shape.type", "torus"});
  test::expect_error(
      parse(scene_with(
          {{"shape", {{"type", "cup"}, {"outer_radius_mm", 10}, {"thickness_mm", 10}}}, {"mu_per_mm", 1}})),
      {"thickness_mm", "outer_radius_mm"});
  test::expect_error(
      parse(scene_with({{"shape", {{"type", "sphere"}, {"radius_mm", -1}}}, {"mu_per_mm", 1}})),
      {"radius_mm", "> 0"});
  test::expect_error(
      parse(scene_with(
          {{"shape", {{"type", "sphere"}, {"radius_mm", 1}, {"n_azimuth", 65536}, {"n_polar", 65536}}},
           {"mu_per_mm", 1}})),
      {"volume.meshes[0].shape", "triangles"});
  test::expect_error(parse(scene_with({{"shape", sphere}, {"mu_per_mm", -0.1}})), {"mu_per_mm", ">= 0"});
  test::expect_error(parse(scene_with({{"shape", sphere},
                                       {"mu_per_mm", 1},
                                       {"T_ct_mesh", {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 1, 1}}})),
                     {"T_ct_mesh", "last row"});
  test::expect_error(parse(scene_with({{"shape", sphere},
                                       {"mu_per_mm", 1},
                                       {"T_ct_mesh", {1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1}}})),
                     {"T_ct_mesh", "not invertible"});
  test::expect_error(parse(scene_with({{"shape", sphere}, {"mu_per_mm", 1}, {"T_ct_mesh", {1, 0, 0}}})),
                     {"T_ct_mesh"});
  test::expect_error(parse(mesh_scene_json({{"meshes", nlohmann::json::array()}})),
                     {"volume.meshes", "non-empty"});
  test::expect_error(parse(mesh_scene_json({{"meshes", {{{"shape", sphere}, {"mu_per_mm", 1}}}},
                                            {"voxels", {4, 4, 4}},
                                            {"extent", {{0, 0, 0}, {1, 1, 1}}}})),
                     {"volume", "voxelise"});
  // Methods that do not composite meshes.
  nlohmann::json tg = scene_with({{"shape", sphere}, {"mu_per_mm", 1}}, "transgraph");
  tg["volume"] = {{"phantom", "shepp-logan"},
                  {"voxels", {8, 8, 8}},
                  {"extent", {{-100, -100, -100}, {100, 100, 100}}},
                  {"meshes", {{{"shape", sphere}, {"mu_per_mm", 1}}}}};
  tg["render"]["transgraph"] = "t.tg";
  test::expect_error(parse(tg), {"volume.meshes", "transgraph", "not in it"});
  if (RendererRegistry::global().find("gl")) {
    nlohmann::json gl = tg;
    gl["render"] = {{"method", "gl"}};
    test::expect_error(parse(gl), {"volume.meshes", "gl", "does not rasterise"});
  }
}

TEST(MeshSceneBadArg, BadMeshFilesAreRefusedNamingTheFile) {
  const auto dir = test::scratch_dir();
  TriangleMesh open = make_box(10, 10, 10);
  open.triangles.pop_back();
  write_obj(open, dir / "open.obj");
  TriangleMesh flipped = make_box(10, 10, 10);
  flip_orientation(flipped);
  write_obj(flipped, dir / "inside_out.obj");
  test::write_text(dir / "nan.obj",
                   "v 0 0 0\nv 1 0 0\nv 0 nan 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 2 3 4\nf 3 1 4\n");
  test::write_text(dir / "garbage.stl", "not a mesh");
  for (const std::string name : {"open.obj", "inside_out.obj", "nan.obj", "garbage.stl", "missing.ply"}) {
    SCOPED_TRACE(name);
    const Scene s = parse_scene(mesh_scene_json({{"meshes", {{{"file", name}, {"mu_per_mm", 1}}}}}, "exact"),
                                dir / "s.json");
    test::expect_error([&] { make_renderer(s, load_scene_data(s)); }, {name});
  }
}

TEST(MeshCli, DrrWithMeshesEndToEndAndErrorsLeaveNoFile) {
  const auto dir = test::scratch_dir();
  write_obj(make_cup(27, 5, 3, 64, 16), dir / "cup.obj");
  nlohmann::json j =
      mesh_scene_json({{"phantom", "shepp-logan-modified"},
                       {"meshes",
                        {{{"file", "cup.obj"},
                          {"mu_per_mm", 0.12},
                          {"T_ct_mesh", {1, 0, 0, 30, 0, 0, -1, 0, 0, 1, 0, -20, 0, 0, 0, 1}}}}}});
  j["render"]["derivatives"] = true;
  j["output"] = {{"path", "out.exr"}};
  test::write_text(dir / "scene.json", j.dump());
  const auto ok = test::run_cli("drr " + (dir / "scene.json").string() + " --quiet");
  ASSERT_EQ(ok.exit_code, 0) << ok.output;
  const auto parts = read_exr(dir / "out.exr");
  ASSERT_EQ(parts.size(), 1u);
  EXPECT_EQ(parts[0].image.names.size(), 8u);  // U, L, six derivatives
  // Two overlapping boxes in one file (valid to the checks, but self-intersecting): the rays through the
  // overlap are flagged, counted in the EXR and warned about, naming the file.
  TriangleMesh overlap = make_box(40, 40, 40);
  TriangleMesh second = make_box(40, 40, 40);
  transform_mesh(second, Mat3::Identity(), Vec3(15, 0, 10));
  append_mesh(overlap, second);
  write_obj(overlap, dir / "overlap.obj");
  nlohmann::json jo = j;
  jo["volume"]["meshes"][0]["file"] = "overlap.obj";
  jo["output"]["path"] = "overlap.exr";
  test::write_text(dir / "overlap.json", jo.dump());
  const auto flagged = test::run_cli("drr " + (dir / "overlap.json").string() + " --quiet");
  ASSERT_EQ(flagged.exit_code, 0) << flagged.output;
  EXPECT_NE(flagged.output.find("warning: mesh " + (dir / "overlap.obj").string()), std::string::npos)
      << flagged.output;
  const auto flagged_parts = read_exr(dir / "overlap.exr");
  ASSERT_TRUE(flagged_parts[0].attributes.count("drrlab.flagged_mesh_rays"));
  EXPECT_GT(std::stoll(flagged_parts[0].attributes.at("drrlab.flagged_mesh_rays")), 0);
  // A file that is not closed: a one-line error naming it, exit 1, no output.
  TriangleMesh open = make_cup(27, 5, 3, 16, 4);
  open.triangles.resize(open.triangles.size() - 1);
  write_obj(open, dir / "bad.obj");
  j["volume"]["meshes"][0]["file"] = "bad.obj";
  j["output"]["path"] = "bad.exr";
  test::write_text(dir / "bad.json", j.dump());
  const auto bad = test::run_cli("drr " + (dir / "bad.json").string() + " --quiet");
  EXPECT_NE(bad.exit_code, 0);
  EXPECT_NE(bad.output.find("bad.obj"), std::string::npos) << bad.output;
  EXPECT_EQ(std::count(bad.output.begin(), bad.output.end(), '\n'), 1) << bad.output;
  EXPECT_FALSE(std::filesystem::exists(dir / "bad.exr"));
  // A Transgraph build refuses meshes.
  j["volume"] = {{"phantom", "shepp-logan"},
                 {"voxels", {8, 8, 8}},
                 {"extent", {{-100, -100, -100}, {100, 100, 100}}},
                 {"meshes", {{{"file", "cup.obj"}, {"mu_per_mm", 0.12}}}}};
  j["render"] = {{"method", "trilinear"}};
  test::write_text(dir / "tg.json", j.dump());
  const auto tg =
      test::run_cli("transgraph build " + (dir / "tg.json").string() + " --out " + (dir / "t.tg").string());
  EXPECT_NE(tg.exit_code, 0);
  EXPECT_NE(tg.output.find("volume.meshes"), std::string::npos) << tg.output;
  EXPECT_FALSE(std::filesystem::exists(dir / "t.tg"));
}

// --- the real CT ----------------------------------------------------------------------------------

// The seed's cup (chapter 8.2: a hemispherical titanium shell, 54 mm across) at the right hip of the
// shared pelvis CT (the femoral head's centre found in the CT, the opening 45 degrees lateral and
// down), mu 0.12 / mm; 128^2 AP view centred 80 mm below the CT's centre (the hips are low in the
// scan), exact caster.
nlohmann::json pelvis_cup_scene(const std::filesystem::path& ct) {
  const double c = std::sqrt(0.5);
  return nlohmann::json::parse(R"({
    "scene": "drrlab-1",
    "volume": { "file": ")" + ct.string() +
                               R"(",
                "meshes": [ { "shape": { "type": "cup", "outer_radius_mm": 27, "thickness_mm": 4,
                                         "rim_height_mm": 2, "n_azimuth": 128, "n_polar": 48 },
                              "mu_per_mm": 0.12,
                              "T_ct_mesh": [)" +
                               std::to_string(-c) + ", 0, " + std::to_string(c) + R"(, 88.0,
                                            0, 1, 0, -134.3,
                                            )" +
                               std::to_string(-c) + ", 0, " + std::to_string(-c) + R"(, 112.3,
                                            0, 0, 0, 1] } ] },
    "attenuation": { "model": "hu", "mu_water": 0.02 },
    "imagers": [ { "name": "ap", "source": [-3.54, -1161.32, 180.0],
                   "detector": { "center": [-3.54, 338.68, 180.0], "u": [1, 0, 0], "v": [0, 0, -1],
                                 "pixels": [128, 128], "spacing": [3.2, 3.2] } } ],
    "poses": [ { "parameterization": "euler", "values": [0, 0, 0, 0, 0, 0], "center": [-3.54, -161.32, 260.80] } ],
    "render": { "method": "exact", "channels": ["U", "L"] },
    "output": { "path": "out.exr" } })");
}

TEST(MeshRealCt, PelvisWithACupIsTheCtPlusTheCup) {
  DRRLAB_REQUIRE_DATA(path, "abdomen_pelvis_ct_3mm.nii.gz");
  const nlohmann::json j = pelvis_cup_scene(path);
  const Scene with = parse_scene(j, "pelvis_cup.json");
  nlohmann::json jn = j;
  jn["volume"].erase("meshes");
  const Scene without = parse_scene(jn, "pelvis.json");
  const SceneData data = load_scene_data(without);
  const auto comp = make_renderer(with, data), ct = make_renderer(without, data);
  const MeshCompositor cup("exact", nullptr, load_scene_meshes(with.volume.meshes), nullptr);
  const RenderRequest req = request(true, false);
  const Image a = comp->render(with.imagers[0], with.poses[0], req),
              b = ct->render(with.imagers[0], with.poses[0], req),
              m = cup.render(with.imagers[0], with.poses[0], req);
  int covered = 0;
  double umax = 0;
  for (size_t n = 0; n < a.channel("U").size(); ++n) {
    EXPECT_EQ(a.channel("U")[n], b.channel("U")[n] + m.channel("U")[n]);
    EXPECT_EQ(a.channel("L")[n], b.channel("L")[n]);  // the cup is inside the CT box
    covered += m.channel("U")[n] > 0;
    umax = std::max(umax, m.channel("U")[n]);
  }
  EXPECT_GT(covered, 100);  // ~ pi 27^2 mm^2 x 1.5^2 magnification / 3.2^2 mm^2 per pixel
  EXPECT_GT(umax, 0.12 * 2 * 4);
  EXPECT_LT(umax, 0.12 * 2 * 27);
}

}  // namespace
}  // namespace drrlab
