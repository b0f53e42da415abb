// drrlab: the Transgraph (seed ch. 3.2-3.4): a 4D table of precomputed line integrals of mu,
// looked up by quadrilinear interpolation to render DRRs fast (render.method "transgraph").
//
// Frame TG (fixed to the CT; T_tg_ct maps CT mm to TG mm)
//   Origin at the CT volume centre (Volume::center_ct_mm). At the NOMINAL pose gamma_0
//   (scene transgraph.nominal_pose) the imager's central ray, source -> detector centre,
//   expressed in CT (T_ct_w(gamma_0)), is the z axis; x and y are the imager's u and v
//   expressed in CT, Gram-Schmidt orthonormalised against z (x first, y = z cross x).
//   C0 is the plane z = 0, C1 the plane z = z_t (z_t > 0, default 1 mm; seed sec. 3.2.1).
//
// Ray coordinates
//   A line through the CT is indexed by its crossings (s, t) of C0 and (u, v) of C1, in
//   TG mm (seed fig. 3.3). Lines with |dz| < 1e-6 |d| (nearly parallel to the planes) cannot
//   be represented: such pixels are invalid.
//
// Storage lattice (documented deviation from a C1 lattice in absolute (u, v))
//   C0: samples s_i = s_lo + i ds, t_j = t_lo + j ds, i < ns, j < nt (the active region).
//   C1: each C0 sample (i, j) holds a sub-array (seed fig. 3.5) over the C1 OFFSET
//       (a, b) = (u - s, v - t),   a_k = k dc, b_l = l dc  (k, l integers, a lattice shared by
//   all sub-arrays; each sub-array covers an integer index range [k_lo, k_lo + nk) x
//   [l_lo, l_lo + nl)). (a, b) / z_t is the ray's slope, so neighbouring C0 samples
//   interpolate between PARALLEL rays (same (a, b)), shifted by ds. In absolute (u, v)
//   the neighbours at the same (u, v) would pivot about the C1 point and lie ds (R / z_t)
//   apart at depth R in the volume (R / z_t ~ 100 for z_t = 1 mm): the interpolant would
//   blend unrelated rays, and each sub-array would have to widen by ds in u and v (about
//   (ds / dc)^2 times more samples). The quadrilinear interpolation (eq. 3.8-3.15) is then
//   done in (s, t, a, b); derivatives with respect to (s, t, u, v) follow by the chain rule
//   dU/du = f_a, dU/ds = f_s - f_a (and alike for t, v), with f_* from eq. 3.16-3.19.
//
// Samples
//   T[i, j, k, l] = integral of mu along the whole line through (s_i, t_j, 0) and
//   (s_i + a_k, t_j + b_l, z_t) in TG, mapped to CT and to world at the identity pose,
//   computed as one segment from far before the volume to far behind it by the exact
//   caster or the trilinear integrator (transgraph.integrator). A pixel's segment source ->
//   pixel equals the whole line when source and detector lie outside the volume.
//
// Active region (seed sec. 3.3.1)
//   Poses are sampled on a grid of `pose_samples` points per parameter across the pose
//   range (corners included). For each, the source and the detector corners are mapped to
//   TG; the rectangle of C0 is the bounding box of the projections (from the source) of the
//   corners of the trilinear support box of the volume, intersected with the bounding box of
//   the detector's projection, plus a margin (2 ds + 5%). For each C0 sample the (a, b) box
//   covers the rays from every sampled source through it, intersected with the rays from it to
//   every sampled pose's detector (the bounding box of the four detector corners seen from the
//   sample, over the sampled poses: rays through the sample that land beside the detector at
//   every pose are not stored), then widened by the change of (a, b) over one C0 step, 5% and one
//   sample on each side (interpolation neighbours). Both boxes are bounding boxes of positions
//   that move monotonically across the pose range (sources, detector corners), so the extremes
//   are at sampled corners of the range; a C0 sample whose two boxes do not meet stores nothing.
//
// Value layouts (transgraph.layout; recorded in the file header)
//   naive    the straightforward 2D array of 2D arrays: sub-arrays in C0 order (i fastest), each
//            row-major in (k, l), k fastest: value (k, l) at offset + k + nk l.
//   blocked  sub-arrays in the same C0 order; inside each, bands of 4 rows in l, each
//            band stored k-major with its (up to) 4 values of l contiguous: value (k, l) at
//            offset + 4 floor(l/4) nk + k w + (l mod 4), w = min(4, nl - 4 floor(l/4)) (no padding,
//            same size). The 2 x 2 (a, b) cell of a lookup is then one run of 4 values (k, l..l+1
//            and k+1, l..l+1 within 2 w values) in 3 of 4 cases, instead of two rows nk apart.
//   offset-major  (default: the fastest measured, drrlab bench transgraph) the other nesting
//            (the seed's future work: object-order indexing, locality of reference): a 2D array over the C1
//            offset (k, l) of 2D arrays over C0 (i, j), i fastest. The planner's (a, b) boxes are
//            separable, [k_lo(i), k_lo(i) + nk(i)) x [l_lo(j), l_lo(j) + nl(j)) (the box of a C0
//            sample bounds rays from sources or to detector corners through it, whose a depends on s
//            only and b on t only), so the C0 samples storing offset k are an interval of columns
//            [i0(k), i0(k) + ni(k)) and those storing l an interval of rows [j0(l), j0(l) + nj(l)),
//            and value (i, j, k, l) is at pj(l) NI + nj(l) pi(k) + (i - i0(k)) + ni(k) (j - j0(l))
//            (pi, pj prefix sums of ni, nj; NI = sum of ni): the same values, no padding. A pixel's
//            16 values are then four pairs of pairs (i, i + 1) in four C0 images, and neighbouring
//            pixels (same or next (k, l), next i) walk those images in memory order. The index is
//            rebuilt from the sub-array records on load (which are checked to be separable).
//
// Rendering
//   Per pixel: the world segment at the pose is mapped to TG by T_tg_ct T_ct_w(gamma) and
//   its crossings (s, t, u, v) found (eq. 3.30-3.37). A segment that misses the volume's
//   support box gives U = 0 exactly (valid); one with an end inside the box (source or pixel
//   inside the volume: the stored whole-line value is wrong for it) is invalid. Otherwise the 16 neighbours
//   must exist (inside the C0 grid, and each of the four C0 neighbours' sub-array containing the (a, b)
//   cell): then valid = 1 and U = f, else valid = 0 and U = 0 (never silently wrong). Derivatives:
//   dU/dgamma_n = grad_(s,t,u,v) f . d(s,t,u,v)/dgamma_n, the latter from the TG endpoints' derivatives
//   R_tg_ct (dR[n] (p_w - c) + dt[n]) (pose_jacobian, eq. 2.8-2.12; the seed's eq. 3.44-3.48 for the
//   quaternion) through eq. 3.33-3.37. render.precision "float32" computes U and valid in float32 by the
//   AVX-512 kernel of reference/transgraph/fast_lookup.h (same semantics; pixels it cannot decide safely in
//   float are computed by this float64 code). Channels: U (want_U), L (want_L, Transgraphs built with
//   transgraph.path_length only), dU/d<parameter> (derivatives), valid. TBB tiles, one task per pixel, no
//   shared accumulator: deterministic.
//
// Path length (transgraph.path_length; seed sec. 3.3, eq. 3.3)
//   L is the chord of the pixel's line inside the volume's support box: the trilinear support
//   (-1, n) per index axis for the trilinear integrator, the voxel box [-1/2, n - 1/2] for the exact
//   one (the L channel of the matching reference renderer). Deviation from the seed, which stores
//   L beside each sample: the support box and T_idx_tg are in the header, so L is computed per pixel
//   in closed form (slab intersection of the same segment), exactly, at no memory cost; an
//   interpolated stored L would double the table and add interpolation error at the box edges. A
//   Transgraph built without path_length refuses L (and so attenuation.mu_air_per_mm != 0).
#pragma once

#include <Imath/half.h>

#include <Eigen/Geometry>
#include <algorithm>
#include <array>
#include <atomic>
#include <bit>
#include <cmath>
#include <cstdint>
#include <filesystem>
#include <memory>
#include <string>
#include <vector>

#include "core/renderer.h"
#include "core/scene.h"
#include "core/volume.h"

namespace drrlab {

// Value types of the table (scene-v1 transgraph.value_type; recorded per table in the file header):
//   float32      IEEE binary32.
//   float16      IEEE binary16 (half_from_float / half_to_float: Imath::half).
//   quantised16  uint16 q with value = offset + scale q, per table (imager): offset = the table's
//                minimum, scale = (maximum - minimum) / 65535, q = round((value - offset) / scale)
//                (scale 0 when every value is equal: q = 0). Scale and offset are in the header.
// The spelling "quantized16" is accepted and recorded as "quantised16".
enum class TransgraphValueType : uint8_t { kFloat32, kFloat16, kQuantised16 };
// Value layouts (header "Value layouts"). False for an unknown name.
enum class TransgraphLayout : uint8_t { kNaive, kBlocked, kOffsetMajor };
bool parse_transgraph_layout(const std::string& name, TransgraphLayout* layout);
const char* to_string(TransgraphLayout layout);
// False for an unknown name.
bool parse_transgraph_value_type(const std::string& name, TransgraphValueType* type);
const char* to_string(TransgraphValueType type);
inline size_t transgraph_value_bytes(TransgraphValueType type) {
  return type == TransgraphValueType::kFloat32 ? 4 : 2;
}

// binary16 <-> binary32 by Imath's half (the OpenEXR dependency), measured against the hand-written
// conversion this replaced: bit-identical for all 65536 halves and all 2^32 non-NaN floats, and
// 1.3x (encode) to 2.6x (decode) faster. Decoding is exact for every bit pattern (subnormals,
// signed zeros, inf; NaN stays NaN). The lookup's hot path decodes through a 256 KiB table built
// with it (or vcvtph2ps in the float32 kernel).
inline float half_to_float(uint16_t h) {
  Imath::half x;
  x.setBits(h);
  return static_cast<float>(x);
}

// binary32 -> binary16, rounded to nearest, ties to even. Finite values beyond the half range
// (|x| >= 65520, which IEEE would round to inf) are clamped to the largest finite half +-65504:
// a finite value is never stored as inf. +-inf stays +-inf; NaN stays a NaN (never inf).
inline uint16_t half_from_float(float f) {
  if (std::isfinite(f)) f = std::clamp(f, -65504.0f, 65504.0f);
  return Imath::half(f).bits();
}

// The scene's "transgraph" section, parsed strictly (unknown fields are errors naming
// their JSON path). Fields beyond scene-v1: c0_spacing_mm, c1_spacing_mm (defaults 0:
// derived), pose_samples (grid points per pose parameter, default 3, >= 2).
struct TransgraphSettings {
  Pose nominal_pose;
  std::vector<std::array<double, 2>> pose_range;  // added to the nominal values
  double z_t_mm = 1.0;
  std::string integrator = "trilinear";  // "exact" or "trilinear"
  std::string value_type = "float32";    // "float32", "float16" or "quantised16" (see above)
  double c0_spacing_mm = 0.0;            // 0: the smallest voxel spacing
  double c1_spacing_mm = 0.0;            // 0: z_t ds / R, R = half the support diagonal (one C1 step
                                         // moves the ray by at most ds inside the volume)
  int pose_samples = 3;
  std::string layout = "offset-major";  // "offset-major", "blocked" or "naive" (header "Value layouts")
  bool path_length = false;             // serve channel L (header "Path length")
  // C1 boxes trimmed to the rays that land on the detector (header "Active region"). Not a scene
  // field: false only to measure the trimming (bench).
  bool trim_to_detector = true;
};
TransgraphSettings parse_transgraph_settings(const Scene& scene);

// One sub-array: (a, b) index range and where its values start (laid out per the table's layout).
struct TransgraphSubArray {
  int32_t k_lo = 0, l_lo = 0, nk = 0, nl = 0;
  int64_t offset = 0;
};

// Index of value (kk, ll) (0 <= kk < nk, 0 <= ll < nl) of sub-array sa in a table of layout naive or
// blocked (offset-major: TransgraphOffsetMajor::index).
inline int64_t transgraph_value_index(const TransgraphSubArray& sa, TransgraphLayout layout, int64_t kk,
                                      int64_t ll) {
  if (layout == TransgraphLayout::kNaive) return sa.offset + kk + sa.nk * ll;
  const int64_t band = ll & ~int64_t{3}, w = std::min<int64_t>(4, sa.nl - band);
  return sa.offset + band * sa.nk + kk * w + (ll & 3);
}

// The index of an offset-major table (header "Value layouts"), derived from the sub-array records.
struct TransgraphOffsetMajor {
  int32_t k_min = 0, l_min = 0;         // the (a, b) index ranges [k_min, k_min + i0.size()) and alike l
  std::vector<int32_t> i0, ni, j0, nj;  // per k - k_min: first C0 column and count; per l - l_min: rows
  std::vector<int64_t> pi, pj;          // prefix sums of ni and nj
  int64_t NI = 0;                       // sum of ni
  // The same index for the float32 kernel (reference/transgraph/fast_lookup.h), built with it: per k - k_min
  // (l - l_min) the first column (row), count, max(count - 1, 0) and prefix sum (times NI for rows) as
  // int32, padded by 16 zeros; and E[k][l] (pitch E_pitch, padded by 3 in k and l) = pj NI + nj pi -
  // i0 - ni j0, the element of value (0, 0) of C0 image (k, l): value (i, j) at E + i + ni j.
  // colG[n - 2][k] (n = 2, 3, 4; pairs, pitch colA.size()): the columns [lo, hi) that store every offset
  // k .. k + n - 1, and rowG[n - 2][l] (n = 2, 3) the rows that store l .. l + n - 1 (empty: hi <= lo).
  // fast_ok false (arrays empty) when a value does not fit in int32.
  bool fast_ok = false;
  std::vector<int32_t> colA, colN, colM, colP, rowA, rowN, rowM, rowP, E, colG, rowG;
  int64_t E_pitch = 0;
  // Value (i, j, k, l), k and l absolute; the caller checks that it is stored.
  int64_t index(int64_t i, int64_t j, int64_t k, int64_t l) const {
    const size_t kk = static_cast<size_t>(k - k_min), ll = static_cast<size_t>(l - l_min);
    return pj[ll] * NI + nj[ll] * pi[kk] + (i - i0[kk]) + ni[kk] * (j - j0[ll]);
  }
};

// The 4D table of one imager.
struct TransgraphTable {
  std::string imager;
  Eigen::Isometry3d T_tg_ct = Eigen::Isometry3d::Identity();
  double z_t_mm = 1.0;
  double s_lo_mm = 0, t_lo_mm = 0, ds_mm = 1;  // C0 grid
  int32_t ns = 0, nt = 0;
  double dc_mm = 0.01;  // C1 offset lattice spacing
  // Trilinear support box of the volume in TG (for the "misses the volume" test):
  // the index frame x = T_idx_tg p_tg, support (-1, n) per axis.
  Eigen::Affine3d T_idx_tg = Eigen::Affine3d::Identity();
  std::array<int64_t, 3> dims{0, 0, 0};
  std::vector<TransgraphSubArray> sub;  // ns * nt, index i + ns j
  // How `values` / `values16` hold the table. A complete build stores the settings' value type;
  // a shard's slice (partial) is always float32 (it is converted when the shards are merged).
  TransgraphValueType value_type = TransgraphValueType::kFloat32;
  double value_scale = 0, value_offset = 0;  // quantised16: value = value_offset + value_scale q
  // How each sub-array's values are ordered. Naive by default for tables made by hand; the planner
  // sets the settings' layout.
  TransgraphLayout layout = TransgraphLayout::kNaive;
  TransgraphOffsetMajor om;  // layout offset-major only (index_offset_major)
  // Channel L (header "Path length"): served when true, over the support box (-L_pad, n - 1 + L_pad)
  // per index axis (L_pad 1: trilinear support, 0.5: exact caster's voxel box).
  bool path_length = false;
  double L_pad = 1.0;
  std::vector<float> owned_values;       // float32 values when built in memory
  const float* values = nullptr;         // float32: owned_values.data() or a file mapping
  std::vector<uint16_t> owned_values16;  // float16 / quantised16 values when built in memory
  const uint16_t* values16 = nullptr;    // float16 / quantised16: owned_values16.data() or a mapping
  // Values moved to memory on 2 MiB pages (place_on_huge_pages); values / values16 point into it.
  std::shared_ptr<const void> huge_values;
  int64_t value_count = 0;
  // A shard build's slice (Transgraph::shard_count > 0): only the C0 rows [row_lo, row_hi) are
  // filled, and `values` holds the full table's values [value_lo, value_hi) (value_count and the
  // sub-array offsets stay those of the full table). Such a table cannot be rendered.
  bool partial = false;
  int32_t row_lo = 0, row_hi = 0;
  int64_t value_lo = 0, value_hi = 0;

  const TransgraphSubArray& at(int32_t i, int32_t j) const { return sub[static_cast<size_t>(i) + ns * j]; }
  // Quadrilinear interpolation (eq. 3.8-3.15) at TG crossings (s, t, u, v); grad (may be
  // null) receives dU/d(s, t, u, v) (eq. 3.16-3.19 and the chain rule above). Returns false
  // (U and grad untouched) when one of the 16 neighbours is not stored.
  bool interpolate(double s, double t, double u, double v, double* U, double* grad) const;
  // Where the segment a -> b (TG) stands relative to the open support box of the volume:
  // kMisses (U = 0 exactly), kThrough (the line's whole chord lies within the segment, so the
  // stored whole-line integral is the segment's) or kPartial (an end lies inside the box).
  enum SegmentClass { kMisses, kThrough, kPartial };
  SegmentClass classify_segment(const Eigen::Vector3d& a_tg, const Eigen::Vector3d& b_tg) const;
  // Length (mm) of the segment a -> b (TG) inside the box (-L_pad, n - 1 + L_pad) (header "Path length").
  double path_length_mm(const Eigen::Vector3d& a_tg, const Eigen::Vector3d& b_tg) const;
};

// Moves a complete table's values (of at least 8 MiB) into anonymous memory asked to be backed by 2 MiB
// pages (madvise MADV_HUGEPAGE; the kernel's transparent huge pages in "madvise" or "always" mode), freeing
// the owned copies: a render touches a few MiB spread over the whole table, and with 4 KiB pages its
// lookups miss the TLB (measured: 20 % to 25 % of the float32 lookup's time on a 111 MiB table). Called
// by the builder, by read_transgraph (a copy of the file mapping: + ~0.03 s per 100 MB) and by
// relayout_transgraph / convert_transgraph_values. Without huge pages (or if mmap fails) it keeps
// the values where they are.
void place_on_huge_pages(TransgraphTable& tb);

// Builds tb.om from the sub-array records; throws (naming `what`) when they are not separable
// into per-column (k) and per-row (l) ranges or a range's samples are not contiguous.
void index_offset_major(TransgraphTable& tb, const std::string& what);
// Index of value (kk, ll) of the sub-array of C0 sample (i, j), in any layout.
int64_t transgraph_value_index(const TransgraphTable& tb, int32_t i, int32_t j, int64_t kk, int64_t ll);

// The same table with its values re-ordered into `layout` (values bit-identical, owned in memory; a
// complete table of any value type). Renders bit-identically (bench: layout timings).
TransgraphTable relayout_transgraph(const TransgraphTable& table, TransgraphLayout layout);
// A complete table's copy with its values converted to `type` (from float32; owned in memory).
TransgraphTable convert_transgraph_values(const TransgraphTable& table, TransgraphValueType type);

struct Transgraph {
  TransgraphSettings settings;
  std::vector<TransgraphTable> tables;  // one per imager, in scene order
  std::shared_ptr<void> mapping;        // keeps a file mapping alive (loaded files)
  nlohmann::json header;                // a loaded file's header (geometry for the checks)
  // Shard builds (TransgraphBuildOptions::shard_count > 0): shard shard_index of shard_count;
  // every table is partial. 0: a complete Transgraph.
  int32_t shard_index = 0, shard_count = 0;
  const TransgraphTable& table_for(const std::string& imager) const;
};

// The sampling plan of one imager (everything but the values), and its size.
struct TransgraphPlan {
  TransgraphTable table;  // values empty
  int64_t sample_count = 0;
};
TransgraphPlan plan_transgraph(const Volume& mu, const Imager& imager, const TransgraphSettings& settings);

struct TransgraphBuildOptions {
  double max_memory_gib = 4.0;
  bool force = false;  // build past max_memory_gib
  bool progress = true;
  bool verbose = true;  // print the plan (samples, memory, estimated time) on stderr
  // Distributed build: shard_count > 0 fills only shard shard_index's slice of every table
  // (transgraph_shard_rows), the geometry being planned in full (identical in every shard).
  // write_transgraph then writes a shard file; merge_transgraph_shards assembles them.
  int32_t shard_index = 0;
  int32_t shard_count = 0;  // 0: a complete build
};

// The C0 rows [lo, hi) of shard `index` of `count` for a table of nt rows: N contiguous, nearly
// equal parts (lo = nt index / count); empty when count > nt and the part has no row.
std::array<int32_t, 2> transgraph_shard_rows(int32_t nt, int32_t index, int32_t count);
// Parses "I/N" (0 <= I < N, N >= 1) into {I, N}; one-line drrlab::Error naming `what` otherwise.
std::array<int32_t, 2> parse_transgraph_shard(const std::string& text, const std::string& what = "--shard");

// Plans, estimates (times a few hundred sample rays), refuses past the memory limit unless
// forced, then fills every table (TBB over C0 samples; deterministic).
Transgraph build_transgraph(const Volume& mu, const std::vector<Imager>& imagers,
                            const TransgraphSettings& settings, const TransgraphBuildOptions& options = {});

// Fills the values of a planned table from the reference integrator.
void fill_transgraph(TransgraphTable& table, const Volume& mu, const std::string& integrator,
                     ProgressReporter* progress = nullptr);
// Converts a complete table's float32 values (owned_values) to `type` in owned_values16 (quantised16:
// choosing value_scale and value_offset from their minimum and maximum), releasing the float32
// values. float32: nothing to do.
void encode_transgraph_values(TransgraphTable& table, TransgraphValueType type);
// Fills only the C0 rows [row_lo, row_hi) of a planned table and marks it partial (shards).
void fill_transgraph_rows(TransgraphTable& table, const Volume& mu, const std::string& integrator,
                          int32_t row_lo, int32_t row_hi, ProgressReporter* progress = nullptr);

class TransgraphRenderer : public Renderer {
 public:
  // Keeps a reference to `tg`, which must outlive the renderer.
  explicit TransgraphRenderer(const Transgraph& tg) : tg_(tg) {}
  std::string method() const override { return "transgraph"; }
  // render.precision "float32": U and valid in float32 arithmetic by the AVX-512 kernel
  // (reference/transgraph/fast_lookup.h; requests with L or derivatives, other layouts and CPUs without
  // AVX-512 keep the float64 path). Default false (float64).
  void set_float32(bool on) { float32_ = on; }
  bool float32() const { return float32_; }
  // false: no AVX-512 kernel even where the CPU has it (float32 requests run the float64 path; tests).
  void set_simd(bool on) { simd_ = on; }
  // What the float32 kernel did, summed over renders (tests, bench): blocks of 16 pixels by path
  // (reference/transgraph/fast_lookup.h) and pixels it handed back to the float64 code.
  struct FastCounts {
    std::atomic<int64_t> block{0}, general{0}, handed_back{0};
  };
  const FastCounts& fast_counts() const { return fast_counts_; }
  void render_into(const Imager& imager, const Pose& pose, const RenderRequest& request, Image& out,
                   RenderStats* stats = nullptr) const override;
  // The pose range of the build (transgraph.nominal_pose + transgraph.pose_range), the pose expressed in
  // the nominal pose's parameterization and rotation centre (reparameterize), angles compared modulo 360
  // deg, with 1e-9 of slack.
  bool covers_pose(const Pose& pose, std::string* why = nullptr) const override;
  // Renders with an explicit table (tests, benchmarks).
  Image render_table(const TransgraphTable& table, const Imager& imager, const Pose& pose,
                     const RenderRequest& request, RenderStats* stats = nullptr) const;
  void render_table_into(const TransgraphTable& table, const Imager& imager, const Pose& pose,
                         const RenderRequest& request, Image& out, RenderStats* stats = nullptr) const;

 private:
  const Transgraph& tg_;
  bool float32_ = false, simd_ = true;
  mutable FastCounts fast_counts_;
};

}  // namespace drrlab

namespace drrlab {

// ---------------------------------------------------------------------------------
// Files (version 2; version 1 files, written before layouts existed, are read as layout "naive"
// without path length)
//   "DRRLABTG" | uint32 version | uint32 0 | uint64 header bytes | header (JSON text: drrlab
//   version, settings, per table its imager and volume geometry, T_tg_ct, grids, value type,
//   value count, "layout", "path_length", "L_pad") | zero padding to 8 bytes | per table: ns * nt sub-array
//   records (int32 k_lo, l_lo, nk, nl, int64 offset) then value_count values of the table's "value_type"
//   (float32, float16 = IEEE binary16, quantised16 = uint16 with the table's "value_scale" and "value_offset"
//   in the header) | uint64 FNV-1a 64 of every byte before it. An unknown value type is refused.
//   Little-endian. Written to a temporary name and renamed; read by mmap (the mapping lives as long as the
//   Transgraph). Anything wrong: one-line drrlab::Error naming the file.
// ---------------------------------------------------------------------------------
inline constexpr uint32_t kTransgraphFileVersion = 2;

// Shard files (same container, version 2 only): header {"format": "drrlab transgraph shard",
//   "drrlab_version", "shard": {"index", "count", "fingerprint"}, "volume_data_fnv1a",
//   "transgraph_header" (the complete file's header text, verbatim), "tables": per table
//   {"imager", "ns", "nt", "value_count", "rows": [lo, hi], "values": [lo, hi]}} | zero padding |
//   per table: all ns * nt sub-array records, then the values [lo, hi) as float32 whatever the
//   value type | padding | FNV-1a 64. The complete header names each table's value type, but a
//   quantised16 table's scale and offset (from the whole table's minimum and maximum) are added
//   by the merge, which also converts the values: the result is byte-identical to a single build.
//   fingerprint = FNV-1a 64 (hex) of the complete header text, every table's sub-array records
//   and the voxel data's FNV-1a: shards of different scenes, settings or versions differ.
//
// `imagers` and `mu` are recorded so that a scene can be checked against the file. A shard
// Transgraph (shard_count > 0) is written as a shard file.
void write_transgraph(const std::filesystem::path& path, const Transgraph& tg,
                      const std::vector<Imager>& imagers, const Volume& mu);
// Refuses shard files (merge them first) and any other format.
Transgraph read_transgraph(const std::filesystem::path& path);
// Checks the shards (checksums, one fingerprint and N, every index 0..N-1 exactly once; errors
// name the shard and its file) and writes `out` atomically as the complete Transgraph file,
// byte-identical to a single-machine build. Returns N.
int32_t merge_transgraph_shards(const std::filesystem::path& out,
                                const std::vector<std::filesystem::path>& shards);
// The header JSON of a file (complete or shard), for `drrlab transgraph info`. Checks the magic,
// version and header, and the file's size against the size its header describes (a truncated
// file is reported as truncated, naming both sizes); with verify_checksum also the checksum over
// every byte (read_transgraph always verifies it).
nlohmann::json read_transgraph_header(const std::filesystem::path& path, bool verify_checksum = true);
// Refuses (naming the file) a Transgraph whose imager or volume geometry differs from the scene's.
void check_transgraph_matches(const Transgraph& tg, const std::filesystem::path& file,
                              const std::vector<Imager>& imagers, const Volume& mu);

// render.method "transgraph": loads scene.render.transgraph, checks it against the scene,
// and returns a renderer that owns it.
std::unique_ptr<Renderer> make_transgraph_renderer(const Scene& scene, const Volume& mu);

}  // namespace drrlab
