#include "reference/mesh/chords.h"

#include <embree3/rtcore.h>

#include <algorithm>
#include <cmath>
#include <limits>

#include "core/error.h"

namespace drrlab {
namespace {

// --- exact sign of a*b - c*d ---------------------------------------------------------------------
inline void two_sum(double a, double b, double& s, double& e) {
  s = a + b;
  const double bv = s - a;
  e = (a - (s - bv)) + (b - bv);
}

// Sign (-1, 0, +1) of the exact value of a*b - c*d, and its double approximation in `value`.
int exact_sign_of_difference(double a, double b, double c, double d, double& value) {
  const double p = a * b, q = c * d;
  const double diff = p - q;
  value = diff;
  if (std::abs(diff) > 1e-15 * (std::abs(p) + std::abs(q))) return diff > 0 ? 1 : -1;
  const double ep = std::fma(a, b, -p), eq = std::fma(c, d, -q);
  // Grow the nonoverlapping expansion {p} by -q, ep, -eq (Shewchuk); its sign is its largest
  // nonzero component's.
  double e[4] = {p, 0, 0, 0};
  int n = 1;
  for (double b_add : {-q, ep, -eq}) {
    double Q = b_add;
    for (int i = 0; i < n; ++i) two_sum(Q, e[i], Q, e[i]);
    e[n++] = Q;
  }
  value = diff + (ep - eq);
  for (int i = n - 1; i >= 0; --i)
    if (e[i] != 0) return e[i] > 0 ? 1 : -1;
  return 0;
}

struct Point2 {
  double x, y, z;  // sheared 2D position and scaled depth
};

// The ray in Woop's sheared frame.
struct ShearedRay {
  Vec3 origin;
  int kx, ky, kz;
  double Sx, Sy, Sz;
  explicit ShearedRay(const Vec3& o, const Vec3& d) : origin(o) {
    kz = 0;
    if (std::abs(d[1]) > std::abs(d[kz])) kz = 1;
    if (std::abs(d[2]) > std::abs(d[kz])) kz = 2;
    kx = (kz + 1) % 3;
    ky = (kx + 1) % 3;
    if (d[kz] < 0) std::swap(kx, ky);  // keep the winding: sign(U + V + W) = sign(d . n)
    Sx = d[kx] / d[kz];
    Sy = d[ky] / d[kz];
    Sz = 1.0 / d[kz];
  }
  Point2 map(const Vec3& v) const {
    const Vec3 a = v - origin;
    return {a[kx] - Sx * a[kz], a[ky] - Sy * a[kz], Sz * a[kz]};
  }
};

// Perturbed sign of E(P, Q) = Px Qy - Py Qx at the point (eps, eps^2); `value` gets E.
int edge_sign(const Point2& P, const Point2& Q, double& value) {
  const int s = exact_sign_of_difference(P.x, Q.y, P.y, Q.x, value);
  if (s != 0) return s;
  if (P.y != Q.y) return P.y > Q.y ? 1 : -1;
  if (Q.x != P.x) return Q.x > P.x ? 1 : -1;
  return 0;
}

struct ExactHit {
  bool hit = false;
  int facing = 0;
  double t = 0.0;
  bool near_edge = false;  // within float precision of an edge: look at the neighbours too
};

ExactHit exact_hit(const ShearedRay& ray, const Vec3& a, const Vec3& b, const Vec3& c) {
  const Point2 A = ray.map(a), B = ray.map(b), C = ray.map(c);
  double U, V, W;
  const int su = edge_sign(B, C, U), sv = edge_sign(C, A, V), sw = edge_sign(A, B, W);
  ExactHit h;
  const double sum_abs = std::abs(U) + std::abs(V) + std::abs(W);
  h.near_edge = std::min({std::abs(U), std::abs(V), std::abs(W)}) <= 1e-6 * sum_abs;
  if (su == 0 || su != sv || sv != sw) return h;
  const double det = U + V + W;
  if (det == 0) return h;  // cannot happen for a claimed triangle; kept as a guard
  h.hit = true;
  h.facing = su;
  h.t = (U * A.z + V * B.z + W * C.z) / det;
  return h;
}

struct HitCollector {
  RTCIntersectContext context;  // first: Embree passes &context to the filter
  std::vector<unsigned>* triangles;
};

void collect_all_hits(const RTCFilterFunctionNArguments* args) {
  auto* collector = reinterpret_cast<HitCollector*>(args->context);
  for (unsigned i = 0; i < args->N; ++i) {
    if (args->valid[i] == 0) continue;
    collector->triangles->push_back(RTCHitN_primID(args->hit, args->N, i));
    args->valid[i] = 0;  // reject: traversal goes on to the next hit
  }
}

// 3. Pairing by facing, along t; length_mm in units of t (the caller scales).
Chord pair_hits(std::vector<ChordHit>& hits, double cluster_t, std::vector<ChordHit>* hits_out) {
  Chord result;
  if (hits_out) hits_out->clear();
  if (hits.empty()) return result;
  // The state at p0 follows from the count (outside at infinity):
  // inside = #exits - #entries, which must be 0 or 1.
  std::sort(hits.begin(), hits.end(), [](const ChordHit& x, const ChordHit& y) {
    if (x.t != y.t) return x.t < y.t;
    if (x.facing != y.facing) return x.facing < y.facing;
    return x.triangle < y.triangle;
  });
  int net = 0;
  for (const ChordHit& h : hits) net += h.facing;
  if (net != 0 && net != 1) result.status = ChordStatus::odd;
  int inside = std::clamp(net, 0, 1);
  result.starts_inside = inside == 1;
  // Hits within `cluster_t` of each other (a ray touching a vertex or an edge on the silhouette:
  // entry and exit at one point, their t rounded apart) are taken in the order the state needs:
  // an entry when outside, an exit when inside. What remains of a cluster with the wrong facing
  // is a duplicate (the same crossing claimed twice) or, failing that, an inconsistency.
  double t_entry = 0.0, sum = 0.0;
  std::vector<ChordHit> cluster;
  for (size_t begin = 0; begin < hits.size();) {
    size_t end = begin + 1;
    while (end < hits.size() && hits[end].t - hits[end - 1].t <= cluster_t) ++end;
    cluster.assign(hits.begin() + begin, hits.begin() + end);
    begin = end;
    int last_facing = 0;
    while (!cluster.empty()) {
      const int want = inside == 0 ? -1 : 1;
      auto it = std::find_if(cluster.begin(), cluster.end(),
                             [want](const ChordHit& h) { return h.facing == want; });
      if (it == cluster.end()) {
        if (cluster.front().facing == last_facing) {
          ++result.duplicates;
          cluster.erase(cluster.begin());
          continue;
        }
        result.status = ChordStatus::inconsistent;
        it = cluster.begin();
      }
      const ChordHit h = *it;
      cluster.erase(it);
      if (h.facing < 0) {
        ++inside;
        t_entry = h.t;
      } else {
        --inside;
        sum += std::min(h.t, 1.0) - std::min(t_entry, 1.0);
      }
      last_facing = h.facing;
      ++result.hits;
      if (hits_out) hits_out->push_back(h);
    }
  }
  if (inside != 0 && result.status == ChordStatus::ok) result.status = ChordStatus::odd;
  result.length_mm = sum;
  return result;
}

}  // namespace

const char* chord_status_name(ChordStatus status) {
  switch (status) {
    case ChordStatus::ok:
      return "ok";
    case ChordStatus::odd:
      return "odd";
    case ChordStatus::inconsistent:
      return "inconsistent";
  }
  return "?";
}

struct MeshChords::Embree {
  RTCDevice device = nullptr;
  RTCScene scene = nullptr;
  ~Embree() {
    if (scene) rtcReleaseScene(scene);
    if (device) rtcReleaseDevice(device);
  }
};

MeshChords::MeshChords(TriangleMesh mesh, std::string name)
    : mesh_(std::move(mesh)), name_(std::move(name)), embree_(std::make_unique<Embree>()) {
  validate_mesh(mesh_, name_);
  const int nv = static_cast<int>(mesh_.vertices_mm.size()), nt = static_cast<int>(mesh_.triangles.size());
  // Vertex -> incident triangles.
  ring_start_.assign(nv + 1, 0);
  for (const auto& t : mesh_.triangles)
    for (int i : t) ++ring_start_[i + 1];
  for (int i = 0; i < nv; ++i) ring_start_[i + 1] += ring_start_[i];
  ring_triangles_.resize(ring_start_[nv]);
  std::vector<int> fill(ring_start_.begin(), ring_start_.end() - 1);
  for (int f = 0; f < nt; ++f)
    for (int i : mesh_.triangles[f]) ring_triangles_[fill[i]++] = f;
  Vec3 lo = mesh_.vertices_mm[0], hi = lo;
  for (const Vec3& v : mesh_.vertices_mm) {
    lo = lo.cwiseMin(v);
    hi = hi.cwiseMax(v);
  }
  scale_mm_ = std::max((hi - lo).norm(), 1e-300);
  center_mm_ = 0.5 * (lo + hi);

  embree_->device = rtcNewDevice("threads=0");
  if (!embree_->device)
    fail(name_, "Embree: rtcNewDevice failed (error " + std::to_string(rtcGetDeviceError(nullptr)) + ")");
  embree_->scene = rtcNewScene(embree_->device);
  rtcSetSceneFlags(embree_->scene, RTC_SCENE_FLAG_ROBUST);
  rtcSetSceneBuildQuality(embree_->scene, RTC_BUILD_QUALITY_MEDIUM);
  RTCGeometry geometry = rtcNewGeometry(embree_->device, RTC_GEOMETRY_TYPE_TRIANGLE);
  // The broad phase must not miss: Embree's float ray is not the double ray, and a float ray
  // through a vertex or an edge can pass between the float triangles. Each triangle is given its
  // own three corners, pushed away from its centroid by kInflate (relative) plus margin_mm, so
  // that neighbouring triangles overlap around every edge and vertex by more than the float
  // error of a ray from up to ~1 m away (~1e-7 x 1000 mm). The exact test then decides.
  constexpr double kInflate = 1e-3;
  const double margin_mm = 1e-4 + 1e-6 * scale_mm_;
  auto* vertices = static_cast<float*>(rtcSetNewGeometryBuffer(geometry, RTC_BUFFER_TYPE_VERTEX, 0,
                                                               RTC_FORMAT_FLOAT3, 3 * sizeof(float), 3 * nt));
  auto* indices = static_cast<unsigned*>(rtcSetNewGeometryBuffer(geometry, RTC_BUFFER_TYPE_INDEX, 0,
                                                                 RTC_FORMAT_UINT3, 3 * sizeof(unsigned), nt));
  if (!vertices || !indices) fail(name_, "Embree: cannot allocate the geometry buffers");
  for (int f = 0; f < nt; ++f) {
    const auto& tri = mesh_.triangles[f];
    const Vec3 centroid =
        (mesh_.vertices_mm[tri[0]] + mesh_.vertices_mm[tri[1]] + mesh_.vertices_mm[tri[2]]) / 3.0;
    for (int k = 0; k < 3; ++k) {
      const Vec3 out = mesh_.vertices_mm[tri[k]] - centroid;
      const Vec3 v = centroid + out * (1 + kInflate) + out.normalized() * margin_mm;
      for (int c = 0; c < 3; ++c) vertices[9 * f + 3 * k + c] = static_cast<float>(v[c]);
      indices[3 * f + k] = static_cast<unsigned>(3 * f + k);
    }
  }
  rtcSetGeometryIntersectFilterFunction(geometry, collect_all_hits);
  rtcCommitGeometry(geometry);
  rtcAttachGeometry(embree_->scene, geometry);
  rtcReleaseGeometry(geometry);
  rtcCommitScene(embree_->scene);
  if (const RTCError e = rtcGetDeviceError(embree_->device); e != RTC_ERROR_NONE)
    fail(name_, "Embree: building the scene failed (error " + std::to_string(static_cast<int>(e)) + ")");
}

MeshChords::~MeshChords() = default;

Chord MeshChords::chord(const Vec3& p0_mm, const Vec3& p1_mm, std::vector<ChordHit>* hits_out) const {
  Chord result;
  if (hits_out) hits_out->clear();
  const Vec3 d = p1_mm - p0_mm;
  const double length = d.norm();
  if (!(length > 0) || !std::isfinite(length)) return result;  // an empty segment has no chord

  // 1. Broad phase: every triangle Embree's float ray meets, from a little before p0.
  std::vector<unsigned> candidates;
  candidates.reserve(16);
  {
    const Vec3 dir = d / length;
    const double back_mm = 1e-4 * (scale_mm_ + (p0_mm - center_mm_).norm());
    const Vec3 origin = p0_mm - back_mm * dir;
    HitCollector collector;
    rtcInitIntersectContext(&collector.context);
    collector.triangles = &candidates;
    RTCRayHit rayhit;
    rayhit.ray.org_x = static_cast<float>(origin.x());
    rayhit.ray.org_y = static_cast<float>(origin.y());
    rayhit.ray.org_z = static_cast<float>(origin.z());
    rayhit.ray.dir_x = static_cast<float>(dir.x());
    rayhit.ray.dir_y = static_cast<float>(dir.y());
    rayhit.ray.dir_z = static_cast<float>(dir.z());
    rayhit.ray.tnear = 0.0f;
    rayhit.ray.tfar = std::numeric_limits<float>::infinity();
    rayhit.ray.mask = 0xffffffffu;
    rayhit.ray.flags = 0;
    rayhit.ray.time = 0.0f;
    rayhit.hit.geomID = RTC_INVALID_GEOMETRY_ID;
    rayhit.hit.instID[0] = RTC_INVALID_GEOMETRY_ID;
    rtcIntersect1(embree_->scene, &collector.context, &rayhit);
  }
  if (candidates.empty()) return result;

  // 2. Exact test of each candidate; near an edge or vertex (or where the exact test rejects
  // it), of the triangles around its vertices too. `widen` adds the triangles around every
  // candidate: the second pass, for a sequence that does not pair up (a ray clipping a corner
  // whose vertex the float ray passed on the other side), or that starts inside.
  const ShearedRay ray(p0_mm, d);
  std::sort(candidates.begin(), candidates.end());
  candidates.erase(std::unique(candidates.begin(), candidates.end()), candidates.end());
  std::vector<ChordHit> hits;
  std::vector<unsigned> ring;
  auto gather = [&](bool widen) {
    hits.clear();
    ring.clear();
    auto test = [&](unsigned f, bool expand) {
      const auto& tri = mesh_.triangles[f];
      const ExactHit h =
          exact_hit(ray, mesh_.vertices_mm[tri[0]], mesh_.vertices_mm[tri[1]], mesh_.vertices_mm[tri[2]]);
      if (h.hit && h.t >= 0) hits.push_back({h.t, h.facing, static_cast<int>(f)});
      if (expand && (widen || h.near_edge || !h.hit))
        for (int i : tri)
          for (int k = ring_start_[i]; k < ring_start_[i + 1]; ++k)
            ring.push_back(static_cast<unsigned>(ring_triangles_[k]));
    };
    for (unsigned f : candidates) test(f, true);
    std::sort(ring.begin(), ring.end());
    ring.erase(std::unique(ring.begin(), ring.end()), ring.end());
    for (unsigned f : ring)
      if (!std::binary_search(candidates.begin(), candidates.end(), f)) test(f, false);
  };
  const double cluster_t = 1e-9 * scale_mm_ / length;
  gather(false);
  result = pair_hits(hits, cluster_t, hits_out);
  if (result.status != ChordStatus::ok || result.starts_inside) {
    gather(true);
    result = pair_hits(hits, cluster_t, hits_out);
  }
  result.length_mm *= length;
  return result;
}

}  // namespace drrlab
