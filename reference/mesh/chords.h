// drrlab: the exact chord of a segment inside a closed triangle mesh (issue 15), with Embree as
// the broad phase and an exact, watertight double-precision test deciding every hit.
// Built only with DRRLAB_WITH_EMBREE (the macro is defined for drrlab_reference then).
//
// For the segment p(t) = p0 + t (p1 - p0), t in [0, 1], the chord is
//     chord = |p1 - p0| * integral_0^1 w(t) dt,
// w(t) = 1 inside the mesh, 0 outside (seed eq. 3.4, the line integral, of a constant mu).
//
// Algorithm, per segment:
//  1. Broad phase: Embree (float, RTC_SCENE_FLAG_ROBUST) traces the ray from slightly before p0
//     to infinity; an intersection filter rejects every hit, so traversal visits all of them,
//     and records each triangle id. Embree's float ray is not the double ray, and measured on
//     rays aimed at vertices it does miss whole vertex fans, so Embree holds each triangle
//     INFLATED (its corners pushed from the centroid by 1e-3 relative + 1e-4 mm + 1e-6 x the mesh
//     size; neighbours overlap around every edge and vertex). Where a candidate lies within 1e-6
//     (relative edge function) of one of its edges, or the exact test rejects it, the triangles
//     around its three vertices are tested too. When the hits then do not pair up, or say the
//     segment starts inside, a second pass tests the triangles around every candidate (a ray
//     clipping a corner, one hit on a fan that the float ray passed on the other side).
//  2. Exact test, each candidate once, in double: the watertight ray-triangle test of Woop,
//     Benthin and Wald (JCGT 2013): translate to p0, permute so that the ray's dominant axis is z,
//     shear so that the ray becomes the z axis; each vertex maps to a 2D point (the same bits in
//     every triangle that shares it). The edge functions E(P, Q) = Px Qy - Py Qx are evaluated with
//     an EXACT sign (two-product + expansion sum), and an exact zero (the ray through an edge or a
//     vertex) is decided by symbolic perturbation of the ray's 2D point to (eps, eps^2):
//         sign E~ = sign E, else sign(Py - Qy), else sign(Qx - Px).
//     E~(P, Q) = -E~(Q, P) exactly, so across every shared edge exactly one side claims the ray,
//     and around every vertex the projected fan is claimed exactly as many times as the winding
//     number demands: no hit is lost, none is counted twice, at edges and vertices alike. A
//     triangle seen edge-on (zero projected area) is never claimed; a ray running along an edge or
//     inside a face plane therefore sees the surface as if moved by an infinitesimal amount.
//     The hit's facing is the common sign s of its three E~: s = sign(d . n), +1 an exit (leaving
//     through an outward face), -1 an entry. t = (U Az + V Bz + W Cz) / (U + V + W) (a convex
//     combination of the sheared vertex depths).
//  3. Pairing: hits with t >= 0 sorted by (t, facing); the segment starts inside when the first
//     hit is an exit (a source inside the mesh). Walking the hits, an entry must find w = 0 and an
//     exit w = 1. A hit that would break this and repeats the previous hit's facing within
//     tolerance (|dt| |p1 - p0| <= 1e-9 mm relative to the mesh size) is a duplicate and dropped
//     (counted); anything else makes the ray `inconsistent`; a sequence that ends inside is `odd`.
//     The chord is summed pair by pair, each (min(t_exit, 1) - min(t_entry, 1)) |p1 - p0|.
//     On a flagged ray length_mm is the same sum over the hits as walked (not a guess at the
//     truth): callers count the flags and warn, naming the mesh.
// Valid meshes (mesh.h's validate_mesh: closed, consistently and outwardly oriented, finite,
// no degenerate triangles) are required: the constructor validates. With the exact predicates a
// valid mesh gives no flags; they would reveal self-intersecting meshes or a broad-phase miss.
// Left undetected (not seen in the tests' 1.3e5 random rays): a broad phase missing BOTH hits of
// a ray clipping a corner, which loses a chord no longer than the float error's reach (~1e-3 mm).
// A ray running exactly along an edge or inside a face plane has two limits (0, or the length
// along the surface): the perturbation picks one of them, consistently.
//
// Thread safety: one MeshChords (one committed RTCScene, immutable afterwards) serves chord()
// from any number of threads at once; each call keeps its own state. Results depend only on the
// segment (bit-identical whatever the thread count or call order).
#pragma once

#include <memory>
#include <string>
#include <vector>

#include "reference/mesh/mesh.h"

namespace drrlab {

enum class ChordStatus {
  ok,            // a valid entry/exit sequence
  odd,           // the sequence ends inside (an entry without its exit)
  inconsistent,  // two entries or two exits in a row that are not duplicates
};
const char* chord_status_name(ChordStatus status);

struct ChordHit {
  double t;      // segment parameter (0 at p0, 1 at p1; may exceed 1)
  int facing;    // +1 exit (d . n > 0), -1 entry
  int triangle;  // index into TriangleMesh::triangles
};

struct Chord {
  double length_mm = 0.0;
  ChordStatus status = ChordStatus::ok;
  bool starts_inside = false;  // p0 inside the mesh
  int hits = 0;                // kept hits with t >= 0 (after removing duplicates)
  int duplicates = 0;          // hits dropped as duplicates
};

class MeshChords {
 public:
  // Validates `mesh` (errors name `name`, the file or the shape) and builds the Embree scene.
  MeshChords(TriangleMesh mesh, std::string name);
  ~MeshChords();
  MeshChords(const MeshChords&) = delete;
  MeshChords& operator=(const MeshChords&) = delete;

  // The chord of the segment p0 -> p1 (mm, the mesh's frame). `hits`, when given, receives the
  // kept hits with t >= 0 in walking order (the next layer's pose derivatives need them).
  Chord chord(const Vec3& p0_mm, const Vec3& p1_mm, std::vector<ChordHit>* hits = nullptr) const;

  const TriangleMesh& mesh() const { return mesh_; }
  const std::string& name() const { return name_; }

 private:
  struct Embree;
  TriangleMesh mesh_;
  std::string name_;
  std::vector<int> ring_start_, ring_triangles_;  // vertex -> incident triangles (CSR)
  double scale_mm_ = 1.0;                         // bounding-box diagonal
  Vec3 center_mm_ = Vec3::Zero();
  std::unique_ptr<Embree> embree_;
};

}  // namespace drrlab
