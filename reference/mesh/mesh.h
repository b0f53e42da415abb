// drrlab: closed triangle meshes of constant attenuation (implants, tools, hand-built phantoms;
// issue 15, scene-v1 "volume.meshes"): the mesh type, its OBJ / PLY / STL readers and writers,
// its validation, and built-in shapes tessellated to any fineness.
//
// A TriangleMesh is a list of vertices (double, mm, in the mesh's own frame) and a list of
// triangles (three 0-based vertex indices each). Outward orientation: seen from outside, a
// triangle's vertices run counter-clockwise, so its normal n = (b - a) x (c - a) points out of
// the solid. The signed volume
//     V = (1/6) sum_triangles a . (b x c)          (divergence theorem)
// is then positive and equals the enclosed volume in mm^3.
//
// Readers (read_mesh picks one by the file's extension, case-insensitive):
//   - OBJ: `v x y z [w]` and `f i j k ...` (indices 1-based, negative ones count back from the last
//     vertex read; `i/t/n`, `i//n` forms accepted, texture and normal indices ignored); polygons of
//     n >= 3 vertices are fan-triangulated (0,1,2), (0,2,3), ... Lines `vt vn vp g o s usemtl mtllib`
//     and comments are ignored; any other keyword is an error.
//   - PLY: `format ascii 1.0` or `binary_little_endian 1.0`; element `vertex` with properties x y z
//     of type float or double (other scalar properties, any type, are skipped); element `face` with
//     one list property `vertex_indices` (or `vertex_index`), count type uchar/ushort/uint/int (and
//     their int8..uint32 names), index type int/uint (int32/uint32); other scalar face properties are
//     skipped; polygons fan-triangulated. Other elements are skipped (in binary only when they have
//     no list property). binary_big_endian is refused.
//   - STL: binary (80-byte header, uint32 count, 50 bytes per facet; recognised by its exact size,
//     even when the header starts with "solid") or ASCII (`solid ... facet normal ... outer loop
//     vertex x y z (x3) endloop endfacet ... endsolid`). STL stores each facet's corners: vertices
//     are welded by exact position (bitwise-equal coordinates become one vertex), so a closed STL
//     becomes a closed indexed mesh. The stored facet normals are ignored (the winding rules).
// Every error is one drrlab::Error line naming the file and the line (text) or element (binary).
//
// Validation (validate_mesh; the readers do not validate, so that a caller can inspect or repair):
//   - every vertex finite (no NaN, no inf), every index in range;
//   - no degenerate triangle: repeated index, or zero area (|(b-a) x (c-a)| <= 1e-14 * longest edge^2);
//   - closed: every undirected edge is used by exactly two triangles;
//   - consistently oriented: every directed edge (i -> j) appears exactly once (then its twin j -> i
//     is the other triangle's), which with closedness makes a 2-manifold-with-orientation edge graph;
//   - outward: signed volume > 0. A negative volume (an inside-out file) is an ERROR, not silently
//     flipped: a mesh that is wrong in one way may be wrong in others, and the user should know.
//     flip_orientation() is there for callers who want to repair explicitly.
// Several disjoint closed components are allowed (a hollow shell is an outer surface plus an
// inward-facing inner surface: one valid mesh). Self-intersections are not detected.
//
// Built-in shapes (centred at the origin, axis along z; each closed, consistently and outwardly
// oriented, and free of degenerate triangles for the documented argument ranges):
//   - make_sphere(r, n_azimuth, n_polar): a UV sphere with n_azimuth >= 3 meridians and
//     n_polar >= 2 latitude bands; 2 n_azimuth (n_polar - 1) triangles, vertices on the sphere.
//   - make_ellipsoid(a, b, c, n_azimuth, n_polar): the UV sphere scaled by (a, b, c).
//   - make_cylinder(r, height, n_azimuth, n_height): side of n_height bands between z = -h/2 and
//     +h/2, capped by triangle fans around the cap centres; 2 n_azimuth (n_height + 1) triangles.
//   - make_cup(outer_radius, thickness, rim_height, n_azimuth, n_polar): the hemispherical shell of
//     an acetabular cup (seed chapter 8.2): outer sphere radius R = outer_radius, inner radius
//     r = R - thickness, both centred at the origin, the dome in z <= 0 (pole at (0, 0, -R)),
//     extended by a cylindrical wall for 0 <= z <= rim_height (rim_height = 0: no wall), and closed
//     by the flat rim annulus r <= rho <= R at z = rim_height. Volume of the smooth solid:
//         (2/3) pi (R^3 - r^3) + pi (R^2 - r^2) rim_height.
//   - make_box(sx, sy, sz): the box [-sx/2, sx/2] x [-sy/2, sy/2] x [-sz/2, sz/2], 12 triangles.
// Polygon vertices on the curved surfaces lie exactly on the smooth surface (inscribed), so the
// tessellated volume approaches the smooth one from below with error O(1/n^2).
#pragma once

#include <Eigen/Geometry>  // cross products for every user
#include <array>
#include <filesystem>
#include <string>
#include <vector>

namespace drrlab {

using Vec3 = Eigen::Vector3d;

struct TriangleMesh {
  std::vector<Vec3> vertices_mm;
  std::vector<std::array<int, 3>> triangles;  // 0-based indices into vertices_mm, outward winding
};

// --- files -------------------------------------------------------------------------------------
TriangleMesh read_obj(const std::filesystem::path& path);
TriangleMesh read_ply(const std::filesystem::path& path);
TriangleMesh read_stl(const std::filesystem::path& path);
// By extension: .obj, .ply, .stl (any case); another extension is an error naming the file.
TriangleMesh read_mesh(const std::filesystem::path& path);

enum class MeshEncoding { ascii, binary };
// Written atomically (core/atomic_file.h). OBJ is always ASCII; coordinates are written with 17
// significant digits (OBJ, ASCII PLY: a double round trip is exact), as double (binary PLY) or float
// (STL, whose format is float: vertices round to float).
void write_obj(const TriangleMesh& mesh, const std::filesystem::path& path);
void write_ply(const TriangleMesh& mesh, const std::filesystem::path& path, MeshEncoding encoding);
void write_stl(const TriangleMesh& mesh, const std::filesystem::path& path, MeshEncoding encoding);

// --- validation --------------------------------------------------------------------------------
// Throws one line "`name`: ..." naming the first violation found (vertex, triangle or edge).
void validate_mesh(const TriangleMesh& mesh, const std::string& name);
double signed_volume_mm3(const TriangleMesh& mesh);
double surface_area_mm2(const TriangleMesh& mesh);
void flip_orientation(TriangleMesh& mesh);  // reverses every triangle's winding
// Appends `other`'s vertices and triangles (an outer and a flipped inner surface make a shell).
void append_mesh(TriangleMesh& mesh, const TriangleMesh& other);
// Rigid or affine placement: v -> A v + t for every vertex. A with det(A) < 0 reverses the
// orientation, so the windings are flipped too and the mesh stays outward.
void transform_mesh(TriangleMesh& mesh, const Eigen::Matrix3d& A, const Vec3& t_mm);

// --- built-in shapes (see the header comment) --------------------------------------------------
TriangleMesh make_sphere(double radius_mm, int n_azimuth, int n_polar);
TriangleMesh make_ellipsoid(double a_mm, double b_mm, double c_mm, int n_azimuth, int n_polar);
TriangleMesh make_cylinder(double radius_mm, double height_mm, int n_azimuth, int n_height);
TriangleMesh make_cup(double outer_radius_mm, double thickness_mm, double rim_height_mm, int n_azimuth,
                      int n_polar);
TriangleMesh make_box(double size_x_mm, double size_y_mm, double size_z_mm);

}  // namespace drrlab
