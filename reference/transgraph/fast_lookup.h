// drrlab: the Transgraph's float32 lookup (render.precision "float32"; reference/transgraph/transgraph.h,
// "Rendering"), AVX-512: sixteen pixels of a row at a time.
//
// What it computes is the float64 renderer's U and valid, in float32 arithmetic:
//   d = p3 - p0 (TG) and x3 - xs (the support box's index frame) are affine in the pixel column:
//   each row's start is computed in double and rounded to float once, then d = d_row + col du.
//   The support-box test (misses / through / partial) and the parallel-ray test are decided in
//   float with a margin (2e-5 of the segment for t, 1 % for |dz| / |d|; reciprocals by rcp14 and a
//   Newton step); a pixel inside the margin
//   (a ray grazing the support box, a source or pixel on its surface) is handed back to the caller,
//   which computes it with the float64 path.
//   Crossings: rx = dx / dz, ry = dy / dz; grid coordinates fs = (p0x - s_lo) / ds - p0z / ds rx
//   (and alike ft), offsets fk = z_t / dc rx - k_min, fl = z_t / dc ry - l_min (eq. 3.30-3.37
//   with lambda folded in).
//   The 16 neighbours are stored iff columns i and i + 1 store offsets k and k + 1 and rows j and
//   j + 1 store l and l + 1 (the offset-major index: per k an interval of columns, per l one of rows;
//   equivalent to the sub-array test of the float64 path); they are four pairs (i, i + 1) in rows j and
//   j + 1 of the four C0 images (k + dk, l + dl). Quadrilinear interpolation (eq. 3.8-3.15) with fused
//   multiply-adds, over C0 first, then over the offsets.
// A row is done in blocks of 16 pixels and three passes over up to 16 blocks (so that the out-of-order
// core overlaps blocks rather than waiting on each block's long dependency chain): 1. the crossings,
// grid coordinates and support-box decisions; 2. a plan per block; 3. the loads and interpolation
// (passes 2 and 3 in a function of their own, so that the fetch has the whole register file).
//   Silhouettes (Frame::outer, inner; once per render, in float64): a block whose columns lie outside
//   the support box's widened silhouette on its row misses the box (U = 0, valid = 1, no per-pixel
//   work); one inside the narrowed silhouette goes through it for certain and skips the per-pixel box
//   test. Only blocks across the silhouette's edge run that test.
//   Block path (the usual case): the crossings are monotone along a row (ratios of affine
//   functions of the column), so the first and last lanes bound the block: when it spans at most three
//   offsets k, two l, three C0 rows and 31 columns, all stored (per-table tables of the columns and rows
//   that store 2, 3 or 4 consecutive offsets), one 32-value window per C0 image
//   (k0 .. k0 + 1 + sk, l0 .. l0 + 1 + sl) and row is loaded and word-permuted into the lanes' pairs, then
//   blended by the lanes' (k - k0, l - l0, j - j0) (a two-source permute where one axis has two choices;
//   float32 tables: two registers per window, permuted lane-wise): no gathers and no per-lane index data
//   (a plan is the windows' addresses from a per-table (k, l) base table). Each pixel row prefetches the
//   next C0 row of its windows.
//   General path (other blocks): per-lane index data (a 16-entry window permute when
//   the lanes' offsets span at most 15 entries, gathers otherwise), a per-lane validity test, then
//   groups of lanes sharing (k, l, j) reading windows (16-bit values) or gathers (float32 values).
//
// Differences from the float64 path: U agrees to float32 rounding (a few 1e-6 of the range of U;
// measured by drrlab bench transgraph, column f32err, and tested). At the stored
// region's border a pixel can be valid in one path and not in the other (each decides from its own
// coordinates; neither reads a value that is not stored). Requests with L or derivatives run the
// float64 path.
#pragma once

#include <cstdint>
#include <vector>

namespace drrlab {
struct TransgraphTable;
struct TransgraphOffsetMajor;

namespace tgfast {

// Fills the kernel's int32 index of an offset-major table (TransgraphOffsetMajor::fast_ok and after)
// from its ranges and prefix sums; index_offset_major calls it.
void build_index(TransgraphOffsetMajor& om);

// A table's data as the kernel reads it (pointers into the table; no copy).
struct Table {
  const uint16_t* v16 = nullptr;  // float16 / quantised16 values
  const float* v32 = nullptr;     // float32 values
  int type = 0;                   // 0 float32, 1 float16, 2 quantised16
  float q_scale = 0, q_offset = 0;
  int64_t count = 0;  // values
  int32_t ns = 0, nt = 0, nK = 0, nL = 0;
  // TransgraphOffsetMajor's int32 index (colA ... rowP, E; see there).
  const int32_t *colA = nullptr, *colN = nullptr, *colM = nullptr, *colP = nullptr;
  const int32_t *rowA = nullptr, *rowN = nullptr, *rowM = nullptr, *rowP = nullptr, *E = nullptr;
  int64_t E_pitch = 0;
  const int32_t *colG = nullptr, *rowG = nullptr;  // (lo, hi) pairs, pitches G_pitch_k, G_pitch_l (pairs)
  int64_t G_pitch_k = 0, G_pitch_l = 0;
};
// False when the table cannot take this path (not offset-major, more than 2^31 - 64 values, ...).
bool make_table(const TransgraphTable& tb, Table* out);

// Per render: the affine forms of the pixel's segment (see the header comment).
struct Frame {
  double D0[3], Dv[3];  // d = p3 - p0 = D0 + col Du + row Dv (TG, mm)
  float Du[3];
  double X0[3], Xv[3];  // x3 - xs in the support box's index frame
  float Xu[3];
  float box_lo[3], box_hi[3];    // -1 - xs, n - xs per axis
  float Cs, Ct, Ks, Ka, Ck, Cl;  // fs = Cs + Ks rx, ft = Ct + Ks ry, fk = Ck + Ka rx, fl = Cl + Ka ry
  double parallel_limit;         // the float64 code's |dz| / |d| below which a line is not representable
  // Silhouettes of the support box seen from the source, in continuous pixel coordinates (pixel centres
  // at integers): convex polygons of n <= 8 vertices (set_silhouette; n = 0: none).
  //   outer: the box widened by 0.01 voxel. A block whose columns lie outside it on its row holds lines
  //          that miss the box: U = 0, valid = 1, with no per-pixel work.
  //   inner: the box narrowed by delta = 0.05 voxel + 2 e |x3 - xs| (e the t margin below), set only when
  //          every point of the box lies at t in [1e-3, 1 - 1e-3] of every pixel's segment (source and
  //          detector well outside). A line through it crosses the box along more than 2 e in t, entering
  //          after the source and leaving before the pixel: the support-box test is "through" for
  //          certain, and a block inside it on its row skips that test.
  struct Silhouette {
    int n = 0;  // vertices
    // Its non-horizontal edges, for row_span: rows [r_lo, r_hi], column c_lo at r_lo, dcol / drow.
    int ne = 0;
    double r_lo[8], r_hi[8], c_lo[8], slope[8];
  };
  Silhouette outer, inner;
};

// Fills fr.outer and fr.inner: from the support box [box_lo, box_hi] relative to the source (-1 - xs,
// n - xs per axis, in double: Frame::box_lo, box_hi are their float roundings), the pixel (0, 0)'s direction
// X0 = x3(0, 0) - xs and the column and row steps Xu, Xv of x3 in the support box's index frame, and the
// detector's size. No silhouette (n = 0) when a corner is not in front of the source (the source inside or
// beside the box along the detector plane), or the system is singular.
void set_silhouette(Frame& fr, const double box_lo[3], const double box_hi[3], const double X0[3],
                    const double Xu[3], const double Xv[3], int cols, int rows);
// The columns of `row` inside silhouette s: [*lo, *hi] (empty: lo > hi; render_row widens the outer span
// by one column and narrows the inner one by one).
void row_span(const Frame::Silhouette& s, int row, double* lo, double* hi);

// True on CPUs with AVX-512 F/BW/VL/DQ and F16C (and on builds for x86-64).
bool available();

// Blocks of 16 pixels that looked up at least one pixel, by path (tests, bench).
struct PathCounts {
  int64_t block = 0, general = 0;
};

// Pixels [c_begin, c_end) of `row`: writes U_row[c] (when U_row is not null) and valid_row[c] for
// each, and returns how many columns it handed back in `fallback` (room for c_end - c_begin):
// the caller computes those with the float64 path. Adds its blocks to *counts.
int render_row(const Table& tb, const Frame& fr, int row, int c_begin, int c_end, double* U_row,
               double* valid_row, int* fallback, PathCounts* counts);

}  // namespace tgfast
}  // namespace drrlab
