// drrlab: meshes composited with a renderer (issue 15; scene-v1 "volume.meshes"): implants, tools
// and hand-built phantoms of constant attenuation, added to the CT's (or the phantom's) line
// integral by their exact chords (chords.h). Built only with DRRLAB_WITH_EMBREE.
//
// For the pixel's segment a_ct -> b_ct (the world segment source -> pixel centre mapped by T_ct_w,
// as every renderer does; core/imaging_model.h) and meshes i of attenuation mu_i:
//     U = U_base + sum_i mu_i chord_i,
// with U_base the method's own integral of the file or phantom (0 for meshes alone). Each mesh is
// held in the CT frame (its T_ct_mesh applied to the vertices once, when the scene is loaded), so
// it moves with the patient: the pose moves meshes and CT together.
//
// L (seed eq. 3.3's path length inside the volume, the air term's complement) is the length of the
// segment inside the UNION of the base's support (the method's box, or the phantom's ellipsoids)
// and the meshes: L = L_base + |b - a| measure(M \ S), M the union of the meshes' intervals and S
// the base's support intervals. A mesh inside the CT box therefore leaves L (and the air term)
// exactly as without it; overlapping meshes are counted once.
//
// Pose derivatives (render.derivatives), in closed form. A hit on triangle (v0, v1, v2) with plane
// normal n = (v1 - v0) x (v2 - v0) (CT frame, fixed) lies at
//     t = n.(v0 - a) / n.d,   d = b - a,
// and with the ends' velocities da = dp_ct(source), db = dp_ct(pixel) (core/imaging_model.h's
// PoseJacobian) the point x(t) = a + t d moves with dx = da + t (db - da), so
//     dt = -n.(da + t (db - da)) / n.d.
// A chord interval [t0, t1] (t0 = 0 when the source is inside, t1 = 1 when the pixel is; those ends
// do not move in t) has length |d| (t1 - t0) and derivative
//     dchord = |d| (dt1 - dt0) + (d.(db - da) / |d|) (t1 - t0)
// (the second term is 0 for rigid poses up to rounding; kept for exactness). At a silhouette (n.d
// -> 0) dt grows without bound, as the true derivative does: the chord is not differentiable
// there. A flagged ray (odd or inconsistent hit sequence) contributes its walked length to U and
// 0 to the derivatives; flagged rays are counted in RenderStats::flagged_mesh_rays and warned
// about once per mesh per renderer, naming the mesh.
//
// Culling: a segment that misses a mesh's bounding box (enlarged by 1e-6 of its diagonal + 1e-9
// mm, in double) gets chord 0 without Embree. Pixels are independent (TBB tiles), so images are
// bit-identical for every thread count.
#pragma once

#include <atomic>
#include <functional>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "core/renderer.h"
#include "core/scene.h"
#include "core/volume.h"
#include "reference/mesh/chords.h"

namespace drrlab {

// One scene mesh, in the CT frame.
struct SceneMesh {
  std::shared_ptr<const MeshChords> chords;
  double mu_per_mm = 0.0;
  Vec3 box_lo_ct = Vec3::Zero(), box_hi_ct = Vec3::Zero();  // culling box (enlarged)
};

// The tessellation of a built-in shape (scene.h MeshShapeSpec), in the mesh frame.
TriangleMesh make_shape(const MeshShapeSpec& shape);
// Reads (or tessellates) and validates each mesh, applies T_ct_mesh and builds its chords. Errors
// name the file (or volume.meshes[i].shape) and what is wrong.
std::vector<SceneMesh> load_scene_meshes(const std::vector<MeshSpec>& specs);
SceneMesh make_scene_mesh(TriangleMesh mesh_ct, double mu_per_mm, const std::string& name);

// The base's support along a_ct -> b_ct for L: sorted, disjoint intervals (t0, t1) within [0, 1].
using Intervals = std::vector<std::pair<double, double>>;
using SupportFunction = std::function<void(const Vec3& a_ct, const Vec3& b_ct, Intervals& out)>;
// The box [lo, n - 1 + hi] of continuous voxel index (exact caster: lo = -1/2, hi = +1/2;
// trilinear and sampled: -1, +1), clipped to the segment.
SupportFunction voxel_box_support(const Volume& mu, double lo_index, double hi_index_beyond_last);

// One segment through the meshes (a_ct -> b_ct; with derivatives, da/db the ends' velocities per
// pose parameter). The compositor's per-pixel step, public for tests and benchmarks.
struct MeshRayResult {
  double U = 0.0;                  // sum_i mu_i chord_i
  double chord_union_mm = 0.0;     // |d| measure(M) (meshes alone)
  double beyond_support_mm = 0.0;  // |d| measure(M \ S) (when a support is given)
  std::vector<double> dU;          // sum_i mu_i dchord_i per parameter (when derivatives)
  int flagged = 0;                 // meshes whose hit sequence was flagged on this ray
};
struct MeshRayScratch {
  std::vector<ChordHit> hits;
  Intervals intervals, merged, support;
};
void trace_meshes(const std::vector<SceneMesh>& meshes, const Vec3& a_ct, const Vec3& b_ct, const Vec3* da_ct,
                  const Vec3* db_ct, size_t parameters, bool want_union, const SupportFunction* support,
                  MeshRayScratch& scratch, MeshRayResult& out,
                  std::vector<int64_t>* flagged_per_mesh = nullptr);

class MeshCompositor : public Renderer {
 public:
  // `base` may be null (meshes alone); `support` gives the base's support for L (null: none).
  MeshCompositor(std::string method, std::unique_ptr<Renderer> base, std::vector<SceneMesh> meshes,
                 SupportFunction support);
  std::string method() const override { return method_; }
  void render_into(const Imager& imager, const Pose& pose, const RenderRequest& request, Image& out,
                   RenderStats* stats = nullptr) const override;
  bool covers_pose(const Pose& pose, std::string* why = nullptr) const override {
    return base_ ? base_->covers_pose(pose, why) : true;
  }
  const std::vector<SceneMesh>& meshes() const { return meshes_; }

 private:
  std::string method_;
  std::unique_ptr<Renderer> base_;
  std::vector<SceneMesh> meshes_;
  SupportFunction support_;
  mutable std::unique_ptr<std::atomic<bool>[]> warned_;
};

// The method factory's wrapper: the base renderer alone when the scene has no meshes, else the
// compositor (with a null base for meshes alone).
std::unique_ptr<Renderer> with_meshes(const Scene& scene, std::unique_ptr<Renderer> base,
                                      SupportFunction support);

}  // namespace drrlab
