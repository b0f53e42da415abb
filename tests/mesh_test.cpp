// Tests of reference/mesh/: the mesh files (OBJ, PLY, STL: round trips, bad files), validation,
// the built-in shapes, and the exact chords against an independent reference written here:
//   - a convex polyhedron's chord by half-space clipping of the segment against every face
//     plane (sphere, ellipsoid, cylinder);
//   - the cup shell (not convex) as the difference of two convex polyhedra: the solid bounded by
//     the outer surface and the rim plane, minus the one bounded by the inner surface and the rim
//     plane (the inner lies inside the outer).
// Stiff cases (../shared/stiff-cases.md, "Analytic phantoms and meshes"): rays through vertices
// (exactly, through the poles and through ring vertices along an axis) and near edges, rays along
// an edge and inside a face plane (grazing), rays touching a vertex on the silhouette, a source
// inside the mesh, nested meshes and a shell (two components in one mesh), 1e5 random rays.
#include "reference/mesh/mesh.h"

#include <gtest/gtest.h>
#include <tbb/parallel_for.h>
#include <unistd.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <mutex>
#include <random>

#include "core/error.h"
#include "reference/mesh/chords.h"

namespace drrlab {
namespace {

constexpr double kPiTest = 3.14159265358979323846;

std::filesystem::path scratch_dir() {
  const auto dir =
      std::filesystem::temp_directory_path() / ("drrlab_mesh_test_" + std::to_string(::getpid()));
  std::filesystem::create_directories(dir);
  return dir;
}

void write_text(const std::filesystem::path& path, const std::string& text) {
  std::ofstream out(path, std::ios::binary);
  out << text;
}

// The error message of `f`, or "" when it does not throw.
template <typename F>
std::string error_of(F&& f) {
  try {
    f();
  } catch (const Error& e) {
    return e.what();
  }
  return "";
}

// --- the independent reference: clipping a segment by half-spaces ------------------------------
struct Plane {
  Vec3 n;         // outward
  double offset;  // n . x <= offset inside
};

std::vector<Plane> face_planes(const TriangleMesh& m, const std::vector<int>& faces) {
  std::vector<Plane> planes;
  for (int f : faces) {
    const auto& t = m.triangles[f];
    const Vec3 &a = m.vertices_mm[t[0]], &b = m.vertices_mm[t[1]], &c = m.vertices_mm[t[2]];
    const Vec3 n = (b - a).cross(c - a).normalized();
    planes.push_back({n, n.dot((a + b + c) / 3.0)});
  }
  return planes;
}

std::vector<int> all_faces(const TriangleMesh& m) {
  std::vector<int> f(m.triangles.size());
  for (size_t i = 0; i < f.size(); ++i) f[i] = static_cast<int>(i);
  return f;
}

// The chord of p0 -> p1 inside the convex polyhedron {x : n_i . x <= offset_i}.
double clipped_chord(const std::vector<Plane>& planes, const Vec3& p0, const Vec3& p1) {
  const Vec3 d = p1 - p0;
  double t0 = 0.0, t1 = 1.0;
  for (const Plane& p : planes) {
    const double num = p.offset - p.n.dot(p0), den = p.n.dot(d);
    if (den == 0) {
      if (num < 0) return 0.0;
    } else if (den > 0) {
      t1 = std::min(t1, num / den);
    } else {
      t0 = std::max(t0, num / den);
    }
  }
  return t1 > t0 ? (t1 - t0) * d.norm() : 0.0;
}

struct CupReference {
  std::vector<Plane> outer, inner;
  double chord(const Vec3& p0, const Vec3& p1) const {
    return clipped_chord(outer, p0, p1) - clipped_chord(inner, p0, p1);
  }
};

// make_cup lays out the outer surface's vertices first, then the inner's (the same count).
CupReference cup_reference(const TriangleMesh& cup, double rim_z) {
  const int half = static_cast<int>(cup.vertices_mm.size() / 2);
  std::vector<int> outer, inner;
  for (size_t f = 0; f < cup.triangles.size(); ++f) {
    const auto& t = cup.triangles[f];
    const bool all_outer = t[0] < half && t[1] < half && t[2] < half;
    const bool all_inner = t[0] >= half && t[1] >= half && t[2] >= half;
    if (all_outer) outer.push_back(static_cast<int>(f));
    if (all_inner) inner.push_back(static_cast<int>(f));
  }
  CupReference r;
  r.outer = face_planes(cup, outer);
  r.inner = face_planes(cup, inner);
  for (Plane& p : r.inner) {  // the inner surface faces into the hollow: flip to bound the inner solid
    p.n = -p.n;
    p.offset = -p.offset;
  }
  r.outer.push_back({Vec3(0, 0, 1), rim_z});
  r.inner.push_back({Vec3(0, 0, 1), rim_z});
  return r;
}

Vec3 random_unit(std::mt19937_64& rng) {
  std::normal_distribution<double> g;
  Vec3 v(g(rng), g(rng), g(rng));
  return v.normalized();
}

// --- files -------------------------------------------------------------------------------------
TEST(MeshFiles, RoundTripEveryFormat) {
  const TriangleMesh cup = make_cup(25.0, 4.0, 3.0, 24, 8);
  const auto dir = scratch_dir();
  write_obj(cup, dir / "cup.obj");
  write_ply(cup, dir / "cup_ascii.ply", MeshEncoding::ascii);
  write_ply(cup, dir / "cup_binary.ply", MeshEncoding::binary);
  write_stl(cup, dir / "cup_ascii.stl", MeshEncoding::ascii);
  write_stl(cup, dir / "cup_binary.stl", MeshEncoding::binary);
  // OBJ and PLY keep doubles exactly (17 digits, or binary doubles) and the indexing.
  for (const char* file : {"cup.obj", "cup_ascii.ply", "cup_binary.ply"}) {
    SCOPED_TRACE(file);
    const TriangleMesh back = read_mesh(dir / file);
    ASSERT_EQ(back.vertices_mm.size(), cup.vertices_mm.size());
    ASSERT_EQ(back.triangles, cup.triangles);
    for (size_t i = 0; i < cup.vertices_mm.size(); ++i) EXPECT_EQ(back.vertices_mm[i], cup.vertices_mm[i]);
  }
  // STL stores float corners: welding by exact position gives back a closed mesh with the same
  // vertex count and triangle count, float-rounded vertices, the same volume to float precision.
  for (const char* file : {"cup_ascii.stl", "cup_binary.stl"}) {
    SCOPED_TRACE(file);
    const TriangleMesh back = read_mesh(dir / file);
    EXPECT_EQ(back.vertices_mm.size(), cup.vertices_mm.size());
    EXPECT_EQ(back.triangles.size(), cup.triangles.size());
    EXPECT_NO_THROW(validate_mesh(back, file));
    EXPECT_NEAR(signed_volume_mm3(back), signed_volume_mm3(cup), 1e-5 * signed_volume_mm3(cup));
  }
  const TriangleMesh a = read_mesh(dir / "cup_ascii.stl"), b = read_mesh(dir / "cup_binary.stl");
  EXPECT_EQ(a.triangles, b.triangles);
  EXPECT_EQ(a.vertices_mm, b.vertices_mm);
  std::filesystem::remove_all(dir);
}

TEST(MeshFiles, ObjPolygonsNegativeIndicesAndSlashForms) {
  const auto dir = scratch_dir();
  // A unit cube: quads (fan-triangulated), negative indices, v/t/n forms, comments, groups.
  write_text(dir / "cube.obj",
             "# cube\no cube\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nv 1 0 1\nv 1 1 1\nv 0 1 1\n"
             "vt 0 0\nvn 0 0 1\ng faces\ns off\n"
             "f 1 4 3 2\nf 5 6 7 8\nf 1/1 2/1 6/1 5/1\nf 2//1 3//1 7//1 6//1\nf -5 -1 -2 -6\nf 4 1 5 8\n");
  const TriangleMesh cube = read_obj(dir / "cube.obj");
  EXPECT_EQ(cube.vertices_mm.size(), 8u);
  EXPECT_EQ(cube.triangles.size(), 12u);
  EXPECT_NO_THROW(validate_mesh(cube, "cube.obj"));
  EXPECT_NEAR(signed_volume_mm3(cube), 1.0, 1e-15);
  EXPECT_NEAR(surface_area_mm2(cube), 6.0, 1e-15);
  std::filesystem::remove_all(dir);
}

TEST(MeshFiles, PlyWithExtraPropertiesAndFloatVertices) {
  const auto dir = scratch_dir();
  // A tetrahedron: float x y z with an extra property, uchar/int lists, a face property.
  write_text(dir / "tet.ply",
             "ply\nformat ascii 1.0\ncomment hand-written\nelement vertex 4\nproperty float x\n"
             "property float y\nproperty float z\nproperty uchar red\nelement face 4\n"
             "property list uchar int vertex_indices\nproperty int flags\nend_header\n"
             "0 0 0 255\n1 0 0 0\n0 1 0 0\n0 0 1 0\n3 0 2 1 7\n3 0 1 3 7\n3 0 3 2 7\n3 1 2 3 7\n");
  const TriangleMesh tet = read_ply(dir / "tet.ply");
  EXPECT_EQ(tet.triangles.size(), 4u);
  EXPECT_NO_THROW(validate_mesh(tet, "tet.ply"));
  EXPECT_NEAR(signed_volume_mm3(tet), 1.0 / 6.0, 1e-15);
  // The same in binary_little_endian with float vertices, uchar extra and int count type.
  std::string bin =
      "ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
      "property float z\nproperty uchar red\nelement face 4\nproperty list int int vertex_indices\n"
      "end_header\n";
  const float v[4][3] = {{0, 0, 0}, {1, 0, 0}, {0, 1, 0}, {0, 0, 1}};
  for (const auto& p : v) {
    bin.append(reinterpret_cast<const char*>(p), 12);
    bin.push_back('\x01');
  }
  const int32_t f[4][4] = {{3, 0, 2, 1}, {3, 0, 1, 3}, {3, 0, 3, 2}, {3, 1, 2, 3}};
  for (const auto& q : f) bin.append(reinterpret_cast<const char*>(q), 16);
  write_text(dir / "tet_bin.ply", bin);
  const TriangleMesh tet_bin = read_ply(dir / "tet_bin.ply");
  EXPECT_EQ(tet_bin.triangles, tet.triangles);
  EXPECT_EQ(tet_bin.vertices_mm, tet.vertices_mm);
  std::filesystem::remove_all(dir);
}

// Bad files: one line, naming the file, and the line or element at fault.
TEST(MeshFilesBadArg, OneLineErrorsNamingTheFile) {
  const auto dir = scratch_dir();
  struct Case {
    std::string file, text, expect;
  };
  const std::vector<Case> cases = {
      {"bad_number.obj", "v 0 0 0\nv 1 x 0\n", "line 2: \"x\" is not a number"},
      {"bad_index.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", "line 4: vertex index 4 is out of range"},
      {"zero_index.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", "line 4: vertex index 0"},
      {"two_vertices.obj", "v 0 0 0\nv 1 0 0\nf 1 2\n", "line 3: a face needs at least 3 vertices"},
      {"keyword.obj", "v 0 0 0\ncurv 1 2\n", "line 2: unsupported OBJ keyword \"curv\""},
      {"no_header.ply", "plx\n", "not a PLY file"},
      {"big_endian.ply", "ply\nformat binary_big_endian 1.0\nend_header\n", "line 2: unsupported PLY format"},
      {"no_end.ply", "ply\nformat ascii 1.0\nelement vertex 0\n", "no end_header"},
      {"short.ply",
       "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
       "element face 0\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n",
       "element vertex 1: the file ends early"},
      {"short_bin.ply",
       "ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
       "property float z\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n0123456789",
       "element vertex 0: the file ends early"},
      {"ply_index.ply",
       "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
       "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 9\n",
       "triangle 0 uses vertex 9 of 3"},
      {"int_xyz.ply",
       "ply\nformat ascii 1.0\nelement vertex 1\nproperty int x\nproperty float y\nproperty float z\n"
       "element face 0\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n",
       "vertex property x must be float or double"},
      {"neither.stl", "hello", "neither a binary STL"},
      {"loop.stl", "solid a\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nendloop\n",
       "line 6: a facet needs exactly 3 vertices, found 2"},
      {"no_end.stl", "solid a\n", "no endsolid"},
      {"mesh.off", "OFF\n", "unknown mesh extension"},
  };
  for (const Case& c : cases) {
    SCOPED_TRACE(c.file);
    write_text(dir / c.file, c.text);
    const std::string message = error_of([&] { read_mesh(dir / c.file); });
    EXPECT_NE(message.find((dir / c.file).string()), std::string::npos) << message;
    EXPECT_NE(message.find(c.expect), std::string::npos) << message;
    EXPECT_EQ(message.find('\n'), std::string::npos) << message;
  }
  const std::string missing = error_of([&] { read_mesh(dir / "missing.obj"); });
  EXPECT_NE(missing.find("missing.obj: cannot open"), std::string::npos) << missing;
  std::filesystem::remove_all(dir);
}

// --- validation --------------------------------------------------------------------------------
TEST(MeshValidationBadArg, OpenFlippedNanDegenerateInsideOut) {
  const TriangleMesh good = make_sphere(10.0, 8, 5);
  EXPECT_NO_THROW(validate_mesh(good, "sphere"));
  {
    TriangleMesh open = good;
    open.triangles.pop_back();
    EXPECT_NE(error_of([&] { validate_mesh(open, "open.obj"); }).find("open.obj: not closed: the edge"),
              std::string::npos);
  }
  {
    TriangleMesh flipped = good;
    std::swap(flipped.triangles[3][1], flipped.triangles[3][2]);
    const std::string m = error_of([&] { validate_mesh(flipped, "flipped.obj"); });
    EXPECT_NE(m.find("flipped.obj: not consistently oriented"), std::string::npos) << m;
  }
  {
    TriangleMesh nan = good;
    nan.vertices_mm[5].y() = std::nan("");
    EXPECT_NE(error_of([&] { validate_mesh(nan, "nan.ply"); }).find("nan.ply: vertex 5 is not finite"),
              std::string::npos);
    nan.vertices_mm[5].y() = INFINITY;
    EXPECT_NE(error_of([&] { validate_mesh(nan, "inf.ply"); }).find("inf.ply: vertex 5 is not finite"),
              std::string::npos);
  }
  {
    TriangleMesh inside_out = good;
    flip_orientation(inside_out);
    const std::string m = error_of([&] { validate_mesh(inside_out, "inv.stl"); });
    EXPECT_NE(m.find("inv.stl: the signed volume is -"), std::string::npos) << m;
    // A reflection keeps it outward (transform_mesh flips the windings with det < 0).
    TriangleMesh mirrored = good;
    transform_mesh(mirrored, Eigen::Vector3d(-1, 1, 1).asDiagonal(), Vec3(1, 2, 3));
    EXPECT_NO_THROW(validate_mesh(mirrored, "mirrored"));
  }
  {
    TriangleMesh repeat = good;
    repeat.triangles[0][1] = repeat.triangles[0][0];
    EXPECT_NE(error_of([&] { validate_mesh(repeat, "rep"); }).find("rep: triangle 0"), std::string::npos);
    // A zero-area triangle: three collinear vertices in an otherwise closed mesh (a flat tetra).
    TriangleMesh flat;
    flat.vertices_mm = {Vec3(0, 0, 0), Vec3(1, 0, 0), Vec3(2, 0, 0), Vec3(0, 1, 0)};
    flat.triangles = {{0, 1, 2}, {0, 2, 3}, {1, 0, 3}, {2, 1, 3}};
    EXPECT_NE(error_of([&] { validate_mesh(flat, "flat"); }).find("has zero area"), std::string::npos);
  }
  TriangleMesh empty;
  EXPECT_NE(error_of([&] { validate_mesh(empty, "empty"); }).find("no triangles"), std::string::npos);
  EXPECT_NE(error_of([&] { MeshChords chords(TriangleMesh{}, "e.obj"); }).find("e.obj"), std::string::npos);
}

// --- built-in shapes ---------------------------------------------------------------------------
TEST(MeshShapes, ClosedOutwardAndConvergingVolumes) {
  const double R = 20.0, a = 30.0, b = 20.0, c = 10.0, h = 40.0, t = 5.0, rim = 4.0;
  const double r = R - t;
  const double v_sphere = 4.0 / 3.0 * kPiTest * R * R * R, v_ellipsoid = 4.0 / 3.0 * kPiTest * a * b * c;
  const double v_cylinder = kPiTest * R * R * h;
  const double v_cup = 2.0 / 3.0 * kPiTest * (R * R * R - r * r * r) + kPiTest * (R * R - r * r) * rim;
  double previous[4] = {1e300, 1e300, 1e300, 1e300};
  for (int n : {8, 16, 32, 64, 128}) {
    const TriangleMesh shapes[4] = {make_sphere(R, n, n / 2), make_ellipsoid(a, b, c, n, n / 2),
                                    make_cylinder(R, h, n, 3), make_cup(R, t, rim, n, n / 4)};
    const double truth[4] = {v_sphere, v_ellipsoid, v_cylinder, v_cup};
    for (int s = 0; s < 4; ++s) {
      SCOPED_TRACE("shape " + std::to_string(s) + " n " + std::to_string(n));
      EXPECT_NO_THROW(validate_mesh(shapes[s], "shape"));
      const double err = truth[s] - signed_volume_mm3(shapes[s]);
      EXPECT_GT(err, 0.0);  // inscribed: below the smooth volume
      if (n > 8) {
        // O(1/n^2): doubling n divides the error by ~4.
        EXPECT_GT(previous[s] / err, 3.5);
        EXPECT_LT(previous[s] / err, 4.5);
      }
      previous[s] = err;
    }
  }
  EXPECT_EQ(make_sphere(R, 10, 6).triangles.size(), 2u * 10 * 5);
  EXPECT_EQ(make_cylinder(R, h, 10, 4).triangles.size(), 2u * 10 * 5);
  EXPECT_NO_THROW(validate_mesh(make_cup(R, t, 0.0, 3, 1), "coarsest cup"));
  EXPECT_NE(error_of([] { make_cup(10, 10, 0, 8, 4); }).find("thickness"), std::string::npos);
  EXPECT_NE(error_of([] { make_sphere(10, 2, 4); }).find("n_azimuth"), std::string::npos);
}

// --- chords ------------------------------------------------------------------------------------
struct RayStats {
  int flagged = 0;
  double worst_relative = 0.0, worst_absolute_mm = 0.0;
  double worst_relative_1pct = 0.0;  // over chords longer than 1 % of the mesh's size
};

template <typename Reference>
void check_ray(const MeshChords& chords, const Reference& reference, const Vec3& p0, const Vec3& p1,
               double scale_mm, RayStats& stats) {
  const Chord c = chords.chord(p0, p1);
  const double truth = reference(p0, p1);
  if (c.status != ChordStatus::ok) ++stats.flagged;
  const double err = std::abs(c.length_mm - truth);
  stats.worst_absolute_mm = std::max(stats.worst_absolute_mm, err);
  if (truth > 1e-3 * scale_mm) stats.worst_relative = std::max(stats.worst_relative, err / truth);
  if (truth > 1e-2 * scale_mm) stats.worst_relative_1pct = std::max(stats.worst_relative_1pct, err / truth);
}

// Rays from a sphere of radius 4 scale around the mesh: to random points, to vertices (the line
// through the vertex, rounded), to points on edges; 1e5 in all.
template <typename Reference>
RayStats random_rays(const MeshChords& chords, const Reference& reference, double scale_mm, int n_rays,
                     uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> u(0.0, 1.0);
  const TriangleMesh& m = chords.mesh();
  RayStats stats;
  for (int i = 0; i < n_rays; ++i) {
    const Vec3 p0 = 4.0 * scale_mm * random_unit(rng);
    Vec3 aim;
    const int kind = i % 3;
    if (kind == 0) {
      aim = 1.2 * scale_mm * Vec3(2 * u(rng) - 1, 2 * u(rng) - 1, 2 * u(rng) - 1);
    } else if (kind == 1) {
      aim = m.vertices_mm[static_cast<size_t>(u(rng) * m.vertices_mm.size()) % m.vertices_mm.size()];
    } else {
      const auto& t = m.triangles[static_cast<size_t>(u(rng) * m.triangles.size()) % m.triangles.size()];
      const int e = (i / 3) % 3;
      aim = m.vertices_mm[t[e]] + u(rng) * (m.vertices_mm[t[(e + 1) % 3]] - m.vertices_mm[t[e]]);
    }
    check_ray(chords, reference, p0, p0 + 2.0 * (aim - p0), scale_mm, stats);
  }
  return stats;
}

TEST(MeshChords, SphereAndEllipsoidMatchHalfSpaceClipping1e5Rays) {
  const TriangleMesh sphere = make_sphere(20.0, 48, 24);
  const TriangleMesh ellipsoid = make_ellipsoid(30.0, 20.0, 10.0, 40, 20);
  for (const TriangleMesh* m : {&sphere, &ellipsoid}) {
    const MeshChords chords(*m, "shape");
    const auto planes = face_planes(*m, all_faces(*m));
    auto reference = [&](const Vec3& p0, const Vec3& p1) { return clipped_chord(planes, p0, p1); };
    const RayStats s = random_rays(chords, reference, 20.0, 50000, 7);
    std::printf("[mesh] %zu triangles, 5e4 rays: flagged %d, worst relative %.3g, worst absolute %.3g mm\n",
                m->triangles.size(), s.flagged, s.worst_relative, s.worst_absolute_mm);
    EXPECT_EQ(s.flagged, 0);
    EXPECT_LE(s.worst_relative, 1e-9);
    EXPECT_LE(s.worst_absolute_mm, 1e-9 * 20.0);
  }
}

// The figure: 1e6 rays (a third random, a third aimed at vertices, a third at points on
// edges) on a sphere and a cup shell, none flagged and every chord within 1e-9 of the
// independent reference. In parallel (each chunk its own seed), so it takes seconds.
TEST(MeshChords, MillionRaysIncludingVerticesAndEdgesNoneMispaired) {
  const TriangleMesh sphere = make_sphere(20.0, 24, 12);
  const double rim = 3.0;
  const TriangleMesh cup = make_cup(25.0, 4.0, rim, 32, 10);
  const MeshChords sphere_chords(sphere, "sphere"), cup_chords(cup, "cup");
  const auto planes = face_planes(sphere, all_faces(sphere));
  const CupReference cup_ref = cup_reference(cup, rim);
  auto sphere_reference = [&](const Vec3& p0, const Vec3& p1) { return clipped_chord(planes, p0, p1); };
  auto cup_reference_fn = [&](const Vec3& p0, const Vec3& p1) { return cup_ref.chord(p0, p1); };
  constexpr int kChunks = 100, kPerChunk = 5000;  // 5e5 rays per mesh
  std::mutex mutex;
  RayStats total_sphere, total_cup;
  tbb::parallel_for(0, kChunks, [&](int chunk) {
    const RayStats a = random_rays(sphere_chords, sphere_reference, 20.0, kPerChunk, 1000 + chunk);
    const RayStats b = random_rays(cup_chords, cup_reference_fn, 25.0, kPerChunk, 5000 + chunk);
    std::lock_guard<std::mutex> lock(mutex);
    for (auto [total, s] : {std::pair{&total_sphere, &a}, std::pair{&total_cup, &b}}) {
      total->flagged += s->flagged;
      total->worst_relative = std::max(total->worst_relative, s->worst_relative);
      total->worst_absolute_mm = std::max(total->worst_absolute_mm, s->worst_absolute_mm);
      total->worst_relative_1pct = std::max(total->worst_relative_1pct, s->worst_relative_1pct);
    }
  });
  for (auto [name, s] : {std::pair{"sphere", &total_sphere}, std::pair{"cup", &total_cup}}) {
    std::printf(
        "[mesh] %s, %d rays (1/3 at vertices, 1/3 at edges): flagged %d, worst relative %.3g (chords > 1 %% "
        "of the size), %.3g (> 0.1 %%), worst absolute %.3g mm\n",
        name, kChunks * kPerChunk, s->flagged, s->worst_relative_1pct, s->worst_relative,
        s->worst_absolute_mm);
    EXPECT_EQ(s->flagged, 0) << name;
    EXPECT_LE(s->worst_relative_1pct, 1e-9) << name;
    // Shorter chords of grazing rays: the hit parameter t is conditioned by 1 / cos(ray, face), in this
    // test and in the reference alike (measured: a 0.067 mm chord 4e-10 mm apart, 2e-12 of the segment).
    EXPECT_LE(s->worst_relative, 1e-8) << name;
    EXPECT_LE(s->worst_absolute_mm, 1e-10 * 25.0 * 4) << name;
  }
}

TEST(MeshChords, CupShellMatchesDifferenceOfConvexPieces) {
  const double rim = 4.0;
  const TriangleMesh cup = make_cup(25.0, 4.0, rim, 40, 12);
  const MeshChords chords(cup, "cup");
  const CupReference ref = cup_reference(cup, rim);
  auto reference = [&](const Vec3& p0, const Vec3& p1) { return ref.chord(p0, p1); };
  const RayStats s = random_rays(chords, reference, 25.0, 30000, 11);
  std::printf("[mesh] cup %zu triangles, 3e4 rays: flagged %d, worst relative %.3g, worst absolute %.3g mm\n",
              cup.triangles.size(), s.flagged, s.worst_relative, s.worst_absolute_mm);
  EXPECT_EQ(s.flagged, 0);
  EXPECT_LE(s.worst_relative, 1e-9);
  EXPECT_LE(s.worst_absolute_mm, 1e-9 * 25.0);
  // Down the axis, through both poles (exact vertex hits on fans of 40 triangles): 2 thicknesses.
  const Chord axis = chords.chord(Vec3(0, 0, -100), Vec3(0, 0, 100));
  EXPECT_EQ(axis.status, ChordStatus::ok);
  EXPECT_EQ(axis.hits, 2);
  EXPECT_NEAR(axis.length_mm, 4.0, 1e-12);
}

// Stiff case: rays exactly through vertices (axis-parallel, so the vertex projects to the ray's
// point with no rounding) and through both poles; a source inside; grazing rays.
TEST(MeshChords, RaysExactlyThroughVerticesAndPoles) {
  const double R = 20.0;
  const TriangleMesh sphere = make_sphere(R, 32, 16);
  const MeshChords chords(sphere, "sphere");
  const auto planes = face_planes(sphere, all_faces(sphere));
  int flagged = 0;
  double worst = 0.0;
  for (size_t i = 0; i < sphere.vertices_mm.size(); ++i) {
    const Vec3& v = sphere.vertices_mm[i];
    for (int axis = 0; axis < 3; ++axis)
      for (double sign : {1.0, -1.0}) {
        Vec3 p0 = v, p1 = v;
        p0[axis] -= sign * 64.0;
        p1[axis] += sign * 64.0;
        const Chord c = chords.chord(p0, p1);
        flagged += c.status != ChordStatus::ok;
        worst = std::max(worst, std::abs(c.length_mm - clipped_chord(planes, p0, p1)));
      }
  }
  EXPECT_EQ(flagged, 0);
  EXPECT_LE(worst, 1e-9 * R);
  const Chord poles = chords.chord(Vec3(0, 0, 50), Vec3(0, 0, -50));
  EXPECT_EQ(poles.status, ChordStatus::ok);
  EXPECT_EQ(poles.hits, 2);  // 32 triangles meet at each pole: one claims the ray
  EXPECT_NEAR(poles.length_mm, 2 * R, 1e-12);
}

TEST(MeshChords, SourceInsideAndSegmentEndingInside) {
  const TriangleMesh sphere = make_sphere(20.0, 32, 16);
  const MeshChords chords(sphere, "sphere");
  const auto planes = face_planes(sphere, all_faces(sphere));
  std::mt19937_64 rng(3);
  for (int i = 0; i < 1000; ++i) {
    const Vec3 p0 = 5.0 * random_unit(rng), p1 = 80.0 * random_unit(rng);
    const Chord out = chords.chord(p0, p1);
    EXPECT_EQ(out.status, ChordStatus::ok);
    EXPECT_TRUE(out.starts_inside);
    EXPECT_NEAR(out.length_mm, clipped_chord(planes, p0, p1), 1e-11);
    const Chord in = chords.chord(p1, p0);  // the pixel inside: ends inside
    EXPECT_EQ(in.status, ChordStatus::ok);
    EXPECT_FALSE(in.starts_inside);
    EXPECT_NEAR(in.length_mm, out.length_mm, 1e-11);
  }
  // Both ends inside: no hit on the segment, the whole segment is inside.
  const Chord whole = chords.chord(Vec3(-3, 1, 2), Vec3(4, -2, 1));
  EXPECT_EQ(whole.status, ChordStatus::ok);
  EXPECT_NEAR(whole.length_mm, (Vec3(4, -2, 1) - Vec3(-3, 1, 2)).norm(), 1e-12);
  // Segment outside, pointing away; and a segment of length zero.
  EXPECT_EQ(chords.chord(Vec3(0, 0, 30), Vec3(0, 0, 60)).length_mm, 0.0);
  EXPECT_EQ(chords.chord(Vec3(0, 0, 0), Vec3(0, 0, 0)).length_mm, 0.0);
}

// Grazing: a ray along a side edge of the cylinder, a ray in its cap plane, rays touching the
// sphere's equator vertex on the silhouette, and near-tangent rays (absolute error).
TEST(MeshChords, GrazingRaysAlongEdgesAndFaces) {
  const double R = 10.0, h = 30.0;
  const TriangleMesh cylinder = make_cylinder(R, h, 16, 2);
  const MeshChords chords(cylinder, "cylinder");
  for (int j = 0; j < 16; ++j) {
    const Vec3& v = cylinder.vertices_mm[j];  // bottom ring: vertical side edges through it
    const Chord along = chords.chord(Vec3(v.x(), v.y(), -100), Vec3(v.x(), v.y(), 100));
    EXPECT_EQ(along.status, ChordStatus::ok) << j;
    // On the boundary: the exact test sees the ray moved infinitesimally (mesh/chords.h), to
    // one side or the other, so the chord is one of the two limits, 0 or the full height.
    EXPECT_TRUE(along.length_mm <= 1e-9 || std::abs(along.length_mm - h) <= 1e-9)
        << j << " " << along.length_mm;
  }
  // In the cap plane z = h/2 through the cap centre: the surface moved infinitesimally, the
  // chord is 0 or 2R (the ray lies in the face: both are the limit of nearby rays).
  const Chord cap = chords.chord(Vec3(-50, 0, h / 2), Vec3(50, 0, h / 2));
  EXPECT_EQ(cap.status, ChordStatus::ok);
  EXPECT_TRUE(std::abs(cap.length_mm) < 1e-9 || std::abs(cap.length_mm - 2 * R) < 1e-6) << cap.length_mm;
  // Touching the equator vertex (R, 0, 0) of a sphere (n_polar even) from outside.
  const TriangleMesh sphere = make_sphere(R, 16, 8);
  const MeshChords sphere_chords(sphere, "sphere");
  const Chord touch = sphere_chords.chord(Vec3(R, 0, -50), Vec3(R, 0, 50));
  EXPECT_EQ(touch.status, ChordStatus::ok);
  EXPECT_LE(touch.length_mm, 1e-9);
  // Near-tangent rays just inside the silhouette: absolute error against the clipping.
  const auto planes = face_planes(sphere, all_faces(sphere));
  for (double eps : {1e-3, 1e-6, 1e-9, 1e-12}) {
    const Vec3 p0(R - eps, 0, -50), p1(R - eps, 0, 50);
    const Chord c = sphere_chords.chord(p0, p1);
    EXPECT_EQ(c.status, ChordStatus::ok) << eps;
    EXPECT_NEAR(c.length_mm, clipped_chord(planes, p0, p1), 1e-9) << eps;
  }
}

// Nested meshes: a shell as one mesh (outer surface + flipped inner surface) equals the outer
// sphere's chord minus the inner's; two separate meshes sum.
TEST(MeshChords, NestedMeshesAndShell) {
  const TriangleMesh outer = make_sphere(20.0, 32, 16);
  TriangleMesh inner = make_sphere(12.0, 24, 12);
  const MeshChords outer_chords(outer, "outer"), inner_chords(inner, "inner");
  TriangleMesh shell = outer;
  flip_orientation(inner);
  append_mesh(shell, inner);
  const MeshChords shell_chords(shell, "shell");
  std::mt19937_64 rng(5);
  for (int i = 0; i < 2000; ++i) {
    const Vec3 p0 = 60.0 * random_unit(rng), p1 = 25.0 * random_unit(rng) * (i % 2 ? 1.0 : 0.3);
    const Chord s = shell_chords.chord(p0, p1);
    ASSERT_EQ(s.status, ChordStatus::ok);
    const double expect = outer_chords.chord(p0, p1).length_mm - inner_chords.chord(p0, p1).length_mm;
    EXPECT_NEAR(s.length_mm, expect, 1e-11);
  }
  // Through the centre: two walls of 8 mm.
  EXPECT_NEAR(shell_chords.chord(Vec3(0, 0, -50), Vec3(0, 0, 50)).length_mm, 16.0, 1e-12);
  // A source inside the hollow starts outside the shell.
  const Chord hollow = shell_chords.chord(Vec3(1, 2, 3), Vec3(0, 0, 60));
  EXPECT_EQ(hollow.status, ChordStatus::ok);
  EXPECT_FALSE(hollow.starts_inside);
}

// One MeshChords, many threads: bit-identical to the serial results.
TEST(MeshChords, ThreadSafeAndDeterministic) {
  const TriangleMesh cup = make_cup(25.0, 4.0, 2.0, 64, 16);
  const MeshChords chords(cup, "cup");
  const int n = 20000;
  std::vector<Vec3> p0(n), p1(n);
  std::mt19937_64 rng(9);
  for (int i = 0; i < n; ++i) {
    p0[i] = 100.0 * random_unit(rng);
    p1[i] = -p0[i] + 20.0 * random_unit(rng);
  }
  std::vector<double> serial(n), parallel(n);
  for (int i = 0; i < n; ++i) serial[i] = chords.chord(p0[i], p1[i]).length_mm;
  tbb::parallel_for(0, n, [&](int i) { parallel[i] = chords.chord(p0[i], p1[i]).length_mm; });
  for (int i = 0; i < n; ++i) ASSERT_EQ(std::memcmp(&serial[i], &parallel[i], sizeof(double)), 0) << i;
  // The hits a chord reports pair up and reproduce its length.
  std::vector<ChordHit> hits;
  const Vec3 a(-80, 1, -10), b(80, 0.5, -10);  // through both side walls of the dome
  const Chord c = chords.chord(a, b, &hits);
  ASSERT_EQ(hits.size(), 4u);
  for (int k = 0; k < 4; ++k) EXPECT_EQ(hits[k].facing, k % 2 ? 1 : -1);
  EXPECT_NEAR(((hits[1].t - hits[0].t) + (hits[3].t - hits[2].t)) * (b - a).norm(), c.length_mm, 1e-12);
}

// Error and time per ray against the triangle count (1e2 .. 1e6): printed, not asserted beyond
// the chord error. The sphere of radius 50 mm seen from 1 m (a DRR's geometry), rays to a
// 100 mm detector patch behind it. Run it alone: mesh_test --gtest_filter=*Sweep*
TEST(MeshChords, SweepErrorAndTimeAgainstTriangleCount) {
  std::printf("[mesh] triangles  build_s  ns_per_ray  worst_rel_err  flagged\n");
  for (int n_az : {10, 32, 100, 316, 1000}) {
    const int n_polar = n_az / 2 + 1;
    const TriangleMesh sphere = make_sphere(50.0, n_az, n_polar);
    const auto t0 = std::chrono::steady_clock::now();
    const MeshChords chords(sphere, "sphere");
    const auto t1 = std::chrono::steady_clock::now();
    const int n_rays = 20000;
    std::vector<Vec3> p1(n_rays);
    std::mt19937_64 rng(13);
    std::uniform_real_distribution<double> u(-60.0, 60.0);
    for (auto& p : p1) p = Vec3(u(rng), u(rng), 500.0);
    const Vec3 p0(0, 0, -500.0);
    double total = 0;
    int flagged = 0;
    const auto t2 = std::chrono::steady_clock::now();
    for (const Vec3& p : p1) {
      const Chord c = chords.chord(p0, p);
      total += c.length_mm;
      flagged += c.status != ChordStatus::ok;
    }
    const auto t3 = std::chrono::steady_clock::now();
    const auto planes = face_planes(sphere, all_faces(sphere));
    const int n_check = std::max(20, static_cast<int>(2e7 / sphere.triangles.size()));
    double worst = 0;
    for (int i = 0; i < std::min(n_check, n_rays); ++i) {
      const double truth = clipped_chord(planes, p0, p1[i]);
      if (truth > 1.0) worst = std::max(worst, std::abs(chords.chord(p0, p1[i]).length_mm - truth) / truth);
    }
    std::printf("[mesh] %9zu  %7.3f  %10.0f  %13.3g  %7d\n", sphere.triangles.size(),
                std::chrono::duration<double>(t1 - t0).count(),
                1e9 * std::chrono::duration<double>(t3 - t2).count() / n_rays, worst, flagged);
    EXPECT_EQ(flagged, 0);
    EXPECT_LE(worst, 1e-9);
    EXPECT_GT(total, 0.0);
  }
}

// A self-intersecting mesh passes validation (closed, oriented, positive volume) but its hit
// sequence through the overlap is entry, entry, exit, exit: flagged, never guessed.
TEST(MeshChords, OverlappingComponentsAreFlaggedInconsistent) {
  TriangleMesh two = make_sphere(10.0, 24, 12);
  TriangleMesh other = make_sphere(10.0, 24, 12);
  transform_mesh(other, Eigen::Matrix3d::Identity(), Vec3(5.0, 0.3, 0.2));
  append_mesh(two, other);
  const MeshChords chords(two, "overlap.obj");
  const Chord through = chords.chord(Vec3(-50, 0.1, 0.1), Vec3(50, 0.1, 0.1));
  EXPECT_EQ(through.status, ChordStatus::inconsistent);
  EXPECT_STREQ(chord_status_name(through.status), "inconsistent");
  const Chord apart = chords.chord(Vec3(-7, -50, 0.1), Vec3(-7, 50, 0.1));  // only the first sphere
  EXPECT_EQ(apart.status, ChordStatus::ok);
}

}  // namespace
}  // namespace drrlab
