#include "reference/mesh/composite.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <limits>

#include "core/error.h"

namespace drrlab {

TriangleMesh make_shape(const MeshShapeSpec& s) {
  if (s.type == "sphere") return make_sphere(s.radius_mm, s.n_azimuth, s.n_polar);
  if (s.type == "ellipsoid")
    return make_ellipsoid(s.semi_axes_mm.x(), s.semi_axes_mm.y(), s.semi_axes_mm.z(), s.n_azimuth, s.n_polar);
  if (s.type == "cylinder") return make_cylinder(s.radius_mm, s.height_mm, s.n_azimuth, s.n_height);
  if (s.type == "cup") return make_cup(s.radius_mm, s.thickness_mm, s.rim_height_mm, s.n_azimuth, s.n_polar);
  if (s.type == "box") return make_box(s.size_mm.x(), s.size_mm.y(), s.size_mm.z());
  fail("volume.meshes", "unknown shape \"" + s.type + "\"");
}

SceneMesh make_scene_mesh(TriangleMesh mesh_ct, double mu_per_mm, const std::string& name) {
  SceneMesh m;
  m.mu_per_mm = mu_per_mm;
  Vec3 lo = Vec3::Constant(std::numeric_limits<double>::infinity()), hi = -lo;
  for (const Vec3& v : mesh_ct.vertices_mm) lo = lo.cwiseMin(v), hi = hi.cwiseMax(v);
  m.chords = std::make_shared<const MeshChords>(std::move(mesh_ct), name);  // validates
  const double pad = 1e-6 * (hi - lo).norm() + 1e-9;
  m.box_lo_ct = lo - Vec3::Constant(pad);
  m.box_hi_ct = hi + Vec3::Constant(pad);
  return m;
}

std::vector<SceneMesh> load_scene_meshes(const std::vector<MeshSpec>& specs) {
  std::vector<SceneMesh> out;
  for (const MeshSpec& spec : specs) {
    TriangleMesh mesh = spec.shape ? make_shape(*spec.shape) : read_mesh(spec.file);
    if (spec.T_ct_mesh != Mat4::Identity())
      transform_mesh(mesh, spec.T_ct_mesh.topLeftCorner<3, 3>(), spec.T_ct_mesh.topRightCorner<3, 1>());
    out.push_back(make_scene_mesh(std::move(mesh), spec.mu_per_mm, spec.name));
  }
  return out;
}

namespace {

// The parameter interval [t0, t1] of the segment a + t d, t in [0, 1], inside the box [lo, hi];
// false when it misses (or touches only where the box is empty).
bool clip_to_box(const Vec3& a, const Vec3& d, const Vec3& lo, const Vec3& hi, double& t0, double& t1) {
  t0 = 0.0, t1 = 1.0;
  for (int k = 0; k < 3; ++k) {
    if (d[k] == 0.0) {
      if (!(a[k] >= lo[k] && a[k] <= hi[k])) return false;
      continue;
    }
    double ta = (lo[k] - a[k]) / d[k], tb = (hi[k] - a[k]) / d[k];
    if (ta > tb) std::swap(ta, tb);
    t0 = std::max(t0, ta);
    t1 = std::min(t1, tb);
    if (!(t0 <= t1)) return false;
  }
  return true;
}

// Sorts and merges `in` into disjoint intervals.
void merge_intervals(Intervals& in, Intervals& out) {
  out.clear();
  std::sort(in.begin(), in.end());
  for (const auto& iv : in) {
    if (!(iv.second > iv.first)) continue;
    if (!out.empty() && iv.first <= out.back().second)
      out.back().second = std::max(out.back().second, iv.second);
    else
      out.push_back(iv);
  }
}

// Measure of the union `m` minus the union `s` (both sorted and disjoint).
double measure_outside(const Intervals& m, const Intervals& s) {
  double total = 0.0;
  size_t j = 0;
  for (const auto& [lo, hi] : m) {
    double covered = 0.0;
    while (j < s.size() && s[j].second <= lo) ++j;
    for (size_t k = j; k < s.size() && s[k].first < hi; ++k)
      covered += std::min(hi, s[k].second) - std::max(lo, s[k].first);
    total += (hi - lo) - covered;
  }
  return std::max(0.0, total);
}

}  // namespace

SupportFunction voxel_box_support(const Volume& mu, double lo_index, double hi_index_beyond_last) {
  const Eigen::Affine3d T_ijk_ct = mu.T_ijk_ct();
  const Vec3 lo = Vec3::Constant(lo_index);
  const Vec3 hi(static_cast<double>(mu.dims[0] - 1) + hi_index_beyond_last,
                static_cast<double>(mu.dims[1] - 1) + hi_index_beyond_last,
                static_cast<double>(mu.dims[2] - 1) + hi_index_beyond_last);
  return [T_ijk_ct, lo, hi](const Vec3& a_ct, const Vec3& b_ct, Intervals& out) {
    out.clear();
    const Vec3 a = T_ijk_ct * a_ct, b = T_ijk_ct * b_ct;  // affine: t is kept
    double t0, t1;
    if (clip_to_box(a, b - a, lo, hi, t0, t1) && t1 > t0) out.emplace_back(t0, t1);
  };
}

void trace_meshes(const std::vector<SceneMesh>& meshes, const Vec3& a_ct, const Vec3& b_ct, const Vec3* da_ct,
                  const Vec3* db_ct, size_t parameters, bool want_union, const SupportFunction* support,
                  MeshRayScratch& scratch, MeshRayResult& out, std::vector<int64_t>* flagged_per_mesh) {
  out.U = out.chord_union_mm = out.beyond_support_mm = 0.0;
  out.flagged = 0;
  out.dU.assign(parameters, 0.0);
  const Vec3 d = b_ct - a_ct;
  const double length = d.norm();
  const bool want_intervals = want_union || support || parameters > 0;
  scratch.intervals.clear();
  for (size_t i = 0; i < meshes.size(); ++i) {
    const SceneMesh& m = meshes[i];
    double c0, c1;
    if (!clip_to_box(a_ct, d, m.box_lo_ct, m.box_hi_ct, c0, c1)) continue;
    const Chord chord = m.chords->chord(a_ct, b_ct, want_intervals ? &scratch.hits : nullptr);
    out.U += m.mu_per_mm * chord.length_mm;
    if (chord.status != ChordStatus::ok) {
      ++out.flagged;
      if (flagged_per_mesh) ++(*flagged_per_mesh)[i];
      continue;  // U keeps the walked length; no intervals, no derivatives (composite.h)
    }
    if (!want_intervals) continue;
    // Intervals from the walked hits: entry .. exit, [0 .. first exit] when the source is inside.
    const TriangleMesh& mesh = m.chords->mesh();
    // A hit's plane, once per hit for every parameter (nd == 0: the end does not move in t, as when the
    // hit is clipped at the pixel, or the plane contains the ray).
    struct HitPlane {
      Vec3 n = Vec3::Zero();
      double nd = 0.0;
    };
    auto hit_plane = [&](const ChordHit& h) {
      HitPlane p;
      if (!(h.t < 1.0)) return p;  // clipped at the pixel
      const auto& tri = mesh.triangles[static_cast<size_t>(h.triangle)];
      const Vec3& v0 = mesh.vertices_mm[static_cast<size_t>(tri[0])];
      p.n = (mesh.vertices_mm[static_cast<size_t>(tri[1])] - v0)
                .cross(mesh.vertices_mm[static_cast<size_t>(tri[2])] - v0);
      p.nd = p.n.dot(d);
      return p;
    };
    auto hit_dt = [&](const HitPlane& p, double t, size_t k) {
      if (p.nd == 0.0) return 0.0;
      return -p.n.dot(da_ct[k] + t * (db_ct[k] - da_ct[k])) / p.nd;
    };
    bool inside = chord.starts_inside;
    const ChordHit* entry = nullptr;  // null with inside: the interval starts at the source
    for (const ChordHit& h : scratch.hits) {
      if (h.facing < 0) {
        entry = &h;
        inside = true;
        continue;
      }
      if (!inside) continue;
      inside = false;
      const double t0 = entry ? std::min(entry->t, 1.0) : 0.0, t1 = std::min(h.t, 1.0);
      if (t1 > t0) {
        scratch.intervals.emplace_back(t0, t1);
        const HitPlane exit_plane = parameters ? hit_plane(h) : HitPlane{};
        const HitPlane entry_plane = parameters && entry ? hit_plane(*entry) : HitPlane{};
        for (size_t k = 0; k < parameters; ++k) {
          const double dt1 = hit_dt(exit_plane, h.t, k), dt0 = entry ? hit_dt(entry_plane, entry->t, k) : 0.0;
          const double dlength = length > 0 ? d.dot(db_ct[k] - da_ct[k]) / length : 0.0;
          out.dU[k] += m.mu_per_mm * (length * (dt1 - dt0) + dlength * (t1 - t0));
        }
      }
      entry = nullptr;
    }
  }
  if (!want_union && !support) return;
  merge_intervals(scratch.intervals, scratch.merged);
  if (want_union) {
    double total = 0.0;
    for (const auto& [lo, hi] : scratch.merged) total += hi - lo;
    out.chord_union_mm = length * total;
  }
  if (support && !scratch.merged.empty()) {
    (*support)(a_ct, b_ct, scratch.support);
    out.beyond_support_mm = length * measure_outside(scratch.merged, scratch.support);
  }
}

MeshCompositor::MeshCompositor(std::string method, std::unique_ptr<Renderer> base,
                               std::vector<SceneMesh> meshes, SupportFunction support)
    : method_(std::move(method)),
      base_(std::move(base)),
      meshes_(std::move(meshes)),
      support_(std::move(support)),
      warned_(new std::atomic<bool>[meshes_.size()]) {
  for (size_t i = 0; i < meshes_.size(); ++i) warned_[i] = false;
}

void MeshCompositor::render_into(const Imager& imager, const Pose& pose, const RenderRequest& request,
                                 Image& image, RenderStats* stats) const {
  const std::vector<std::string> names = render_channel_names(request, pose);
  if (base_)
    base_->render_into(imager, pose, request, image, stats);
  else
    image.reset(imager.cols, imager.rows, names);  // every pixel is written below
  std::vector<double>* U = image.find("U");
  std::vector<double>* L = image.find("L");
  std::vector<std::vector<double>*> dU;
  if (request.derivatives)
    for (const std::string& name : pose.parameter_names()) dU.push_back(image.find("dU/d" + name));
  const std::vector<double>* valid = image.find("valid");

  const Eigen::Isometry3d T_ct_w = pose.T_ct_w();
  const Vec3 a_ct = T_ct_w * imager.source_w_mm;
  PoseJacobian J;
  std::vector<Vec3> da_ct;
  if (request.derivatives) {
    J = pose_jacobian(pose);
    for (size_t k = 0; k < dU.size(); ++k) da_ct.push_back(J.dp_ct(k, imager.source_w_mm));
  }
  const bool want_union = L && !base_;
  const SupportFunction* support = (L && base_ && support_) ? &support_ : nullptr;
  std::vector<std::atomic<int64_t>> flagged(meshes_.size());
  // The base counted the rays and the progress; the mesh pass counts them only for meshes alone.
  RenderRequest pass = request;
  if (base_) pass.progress = nullptr;
  for_each_tile(imager.rows, imager.cols, pass, base_ ? nullptr : stats,
                [&](const auto& rows, const auto& cols) {
                  MeshRayScratch scratch;
                  MeshRayResult ray;
                  std::vector<Vec3> db_ct(dU.size());
                  std::vector<int64_t> flagged_here(meshes_.size(), 0);
                  for (int r = rows.begin(); r < rows.end(); ++r)
                    for (int c = cols.begin(); c < cols.end(); ++c) {
                      const size_t n =
                          static_cast<size_t>(r) * static_cast<size_t>(imager.cols) + static_cast<size_t>(c);
                      if (base_ && valid && !((*valid)[n] > 0.5))
                        continue;  // an invalid pixel stays as the base left it
                      const Vec3 p_w = imager.pixel_center_w(c, r);
                      const Vec3 b_ct = T_ct_w * p_w;
                      for (size_t k = 0; k < dU.size(); ++k) db_ct[k] = J.dp_ct(k, p_w);
                      trace_meshes(meshes_, a_ct, b_ct, da_ct.data(), db_ct.data(), dU.size(), want_union,
                                   support, scratch, ray, &flagged_here);
                      if (base_) {
                        if (U) (*U)[n] += ray.U;
                        if (L) (*L)[n] += ray.beyond_support_mm;
                        for (size_t k = 0; k < dU.size(); ++k) (*dU[k])[n] += ray.dU[k];
                      } else {
                        if (U) (*U)[n] = ray.U;
                        if (L) (*L)[n] = ray.chord_union_mm;
                        for (size_t k = 0; k < dU.size(); ++k) (*dU[k])[n] = ray.dU[k];
                      }
                    }
                  for (size_t i = 0; i < meshes_.size(); ++i)
                    if (flagged_here[i]) flagged[i] += flagged_here[i];
                  return int64_t{0};
                });
  for (size_t i = 0; i < meshes_.size(); ++i) {
    const int64_t count = flagged[i].load();
    if (!count) continue;
    if (stats) stats->flagged_mesh_rays += count;
    if (!warned_[i].exchange(true))
      std::fprintf(
          stderr,
          "drrlab: warning: mesh %s: %lld rays with an odd or inconsistent hit sequence (their chord is "
          "the walked sum, their derivatives 0); is the mesh self-intersecting?\n",
          meshes_[i].chords->name().c_str(), static_cast<long long>(count));
  }
}

std::unique_ptr<Renderer> with_meshes(const Scene& scene, std::unique_ptr<Renderer> base,
                                      SupportFunction support) {
  if (scene.volume.meshes.empty()) return base;
  std::string method = base ? base->method() : scene.render.method;
  return std::make_unique<MeshCompositor>(std::move(method), std::move(base),
                                          load_scene_meshes(scene.volume.meshes), std::move(support));
}

}  // namespace drrlab
