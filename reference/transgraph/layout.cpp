// drrlab: the Transgraph's value types and layouts (header "Value types", "Value layouts"): their
// names, the 16-bit encoding, the offset-major index, huge pages, re-layout and conversion.
#include <sys/mman.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <string>

#include "core/error.h"
#include "reference/transgraph/fast_lookup.h"
#include "reference/transgraph/internal.h"
#include "reference/transgraph/transgraph.h"

namespace drrlab {

bool parse_transgraph_value_type(const std::string& name, TransgraphValueType* type) {
  if (name == "float32")
    *type = TransgraphValueType::kFloat32;
  else if (name == "float16")
    *type = TransgraphValueType::kFloat16;
  else if (name == "quantised16" || name == "quantized16")
    *type = TransgraphValueType::kQuantised16;
  else
    return false;
  return true;
}

const char* to_string(TransgraphValueType type) {
  switch (type) {
    case TransgraphValueType::kFloat32:
      return "float32";
    case TransgraphValueType::kFloat16:
      return "float16";
    case TransgraphValueType::kQuantised16:
      return "quantised16";
  }
  return "?";
}

bool parse_transgraph_layout(const std::string& name, TransgraphLayout* layout) {
  if (name == "naive")
    *layout = TransgraphLayout::kNaive;
  else if (name == "blocked")
    *layout = TransgraphLayout::kBlocked;
  else if (name == "offset-major")
    *layout = TransgraphLayout::kOffsetMajor;
  else
    return false;
  return true;
}

const char* to_string(TransgraphLayout layout) {
  return layout == TransgraphLayout::kBlocked       ? "blocked"
         : layout == TransgraphLayout::kOffsetMajor ? "offset-major"
                                                    : "naive";
}

namespace {

inline uint16_t quantise(float v, double scale, double offset) {
  if (!(scale > 0)) return 0;
  const double q = std::round((static_cast<double>(v) - offset) / scale);
  if (!(q > 0)) return 0;  // NaN too
  return q >= 65535.0 ? uint16_t{65535} : static_cast<uint16_t>(q);
}

}  // namespace

namespace tg_internal {

// n values of a 16-bit `type` from float32 into out.
void encode16(TransgraphValueType type, const float* in, size_t n, double scale, double offset,
              uint16_t* out) {
  if (type == TransgraphValueType::kFloat16)
    for (size_t i = 0; i < n; ++i) out[i] = half_from_float(in[i]);
  else
    for (size_t i = 0; i < n; ++i) out[i] = quantise(in[i], scale, offset);
}

}  // namespace tg_internal

using tg_internal::encode16;
using tg_internal::QuantRange;

void encode_transgraph_values(TransgraphTable& tb, TransgraphValueType type) {
  if (type == TransgraphValueType::kFloat32) return;
  DRRLAB_CHECK(!tb.partial && tb.value_type == TransgraphValueType::kFloat32 &&
                   static_cast<int64_t>(tb.owned_values.size()) == tb.value_count,
               "encode_transgraph_values needs a complete table of owned float32 values");
  const size_t n = tb.owned_values.size();
  QuantRange range;
  if (type == TransgraphValueType::kQuantised16) range.add(tb.owned_values.data(), n);
  tb.value_scale = range.scale();
  tb.value_offset = range.offset();
  tb.owned_values16.resize(n);
  encode16(type, tb.owned_values.data(), n, tb.value_scale, tb.value_offset, tb.owned_values16.data());
  std::vector<float>().swap(tb.owned_values);
  tb.values = nullptr;
  tb.values16 = tb.owned_values16.data();
  tb.value_type = type;
}

void index_offset_major(TransgraphTable& tb, const std::string& what) {
  const std::string why =
      ": the sub-array boxes are not separable into per-column and per-row ranges, which "
      "layout \"offset-major\" needs";
  // Per column i the (k) range and per row j the (l) range, from the first non-empty record.
  std::vector<std::array<int32_t, 2>> K(static_cast<size_t>(tb.ns), {0, 0}),
      L(static_cast<size_t>(tb.nt), {0, 0});
  for (int32_t j = 0; j < tb.nt; ++j)
    for (int32_t i = 0; i < tb.ns; ++i) {
      const TransgraphSubArray& sa = tb.at(i, j);
      if (sa.nk == 0 || sa.nl == 0) continue;
      if (K[i][1] == 0) K[i] = {sa.k_lo, sa.nk};
      if (L[j][1] == 0) L[j] = {sa.l_lo, sa.nl};
    }
  for (int32_t j = 0; j < tb.nt; ++j)
    for (int32_t i = 0; i < tb.ns; ++i) {
      const TransgraphSubArray& sa = tb.at(i, j);
      const bool empty = sa.nk == 0 || sa.nl == 0;
      if (empty != (K[i][1] == 0 || L[j][1] == 0) ||
          (!empty && (sa.k_lo != K[i][0] || sa.nk != K[i][1] || sa.l_lo != L[j][0] || sa.nl != L[j][1])))
        fail(what, "C0 sample (" + std::to_string(i) + ", " + std::to_string(j) + ")" + why);
    }
  // The samples storing each k (columns) and each l (rows): contiguous intervals.
  auto invert = [&](const std::vector<std::array<int32_t, 2>>& R, int32_t* lo_out,
                    std::vector<int32_t>& first, std::vector<int32_t>& count, const char* axis) {
    int32_t lo = std::numeric_limits<int32_t>::max(), hi = std::numeric_limits<int32_t>::min();
    for (const auto& r : R)
      if (r[1] > 0) lo = std::min(lo, r[0]), hi = std::max(hi, r[0] + r[1]);
    if (lo > hi) lo = hi = 0;
    *lo_out = lo;
    first.assign(static_cast<size_t>(hi - lo), 0);
    count.assign(static_cast<size_t>(hi - lo), 0);
    for (int32_t q = 0; q < static_cast<int32_t>(R.size()); ++q)
      for (int32_t k = R[q][0]; k < R[q][0] + R[q][1]; ++k) {
        const size_t kk = static_cast<size_t>(k - lo);
        if (count[kk] == 0) first[kk] = q;
        if (first[kk] + count[kk] != q)
          fail(what, std::string("the C0 samples storing one ") + axis + " offset are not contiguous" + why);
        ++count[kk];
      }
  };
  TransgraphOffsetMajor& om = tb.om;
  invert(K, &om.k_min, om.i0, om.ni, "a");
  invert(L, &om.l_min, om.j0, om.nj, "b");
  om.pi.assign(om.ni.size() + 1, 0);
  om.pj.assign(om.nj.size() + 1, 0);
  for (size_t k = 0; k < om.ni.size(); ++k) om.pi[k + 1] = om.pi[k] + om.ni[k];
  for (size_t l = 0; l < om.nj.size(); ++l) om.pj[l + 1] = om.pj[l] + om.nj[l];
  om.NI = om.pi.back();
  if (om.NI * om.pj.back() != tb.value_count)
    fail(what,
         "offset-major index does not cover the table's " + std::to_string(tb.value_count) + " values" + why);
  tgfast::build_index(om);
}

void place_on_huge_pages(TransgraphTable& tb) {
  if (tb.partial || tb.value_count <= 0) return;
  const bool f32 = tb.value_type == TransgraphValueType::kFloat32;
  const void* from = f32 ? static_cast<const void*>(tb.values) : static_cast<const void*>(tb.values16);
  if (!from) return;
  const size_t bytes = static_cast<size_t>(tb.value_count) * transgraph_value_bytes(tb.value_type);
  constexpr size_t kHuge = size_t{2} << 20;
  if (bytes < 4 * kHuge) return;
  const size_t total = bytes + kHuge;
  void* raw = ::mmap(nullptr, total, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
  if (raw == MAP_FAILED) return;
  char* aligned =
      reinterpret_cast<char*>((reinterpret_cast<uintptr_t>(raw) + kHuge - 1) & ~(uintptr_t{kHuge} - 1));
  (void)::madvise(aligned, (bytes + kHuge - 1) & ~(kHuge - 1), MADV_HUGEPAGE);  // before the first touch
  std::memcpy(aligned, from, bytes);
  tb.huge_values = std::shared_ptr<const void>(aligned, [raw, total](const void*) { ::munmap(raw, total); });
  if (f32)
    tb.values = reinterpret_cast<const float*>(aligned);
  else
    tb.values16 = reinterpret_cast<const uint16_t*>(aligned);
  std::vector<float>().swap(tb.owned_values);
  std::vector<uint16_t>().swap(tb.owned_values16);
}

int64_t transgraph_value_index(const TransgraphTable& tb, int32_t i, int32_t j, int64_t kk, int64_t ll) {
  const TransgraphSubArray& sa = tb.at(i, j);
  if (tb.layout == TransgraphLayout::kOffsetMajor) return tb.om.index(i, j, sa.k_lo + kk, sa.l_lo + ll);
  return transgraph_value_index(sa, tb.layout, kk, ll);
}

TransgraphTable relayout_transgraph(const TransgraphTable& in, TransgraphLayout layout) {
  DRRLAB_CHECK(!in.partial, "relayout_transgraph needs a complete table");
  TransgraphTable out = in;
  out.layout = layout;
  const bool f32 = in.value_type == TransgraphValueType::kFloat32;
  out.owned_values.clear();
  out.owned_values16.clear();
  if (f32)
    out.owned_values.resize(static_cast<size_t>(in.value_count));
  else
    out.owned_values16.resize(static_cast<size_t>(in.value_count));
  if (layout == TransgraphLayout::kOffsetMajor) index_offset_major(out, "relayout_transgraph");
  for (int32_t j = 0; j < in.nt; ++j)
    for (int32_t i = 0; i < in.ns; ++i) {
      const TransgraphSubArray& sa = in.at(i, j);
      for (int32_t l = 0; l < sa.nl; ++l)
        for (int32_t k = 0; k < sa.nk; ++k) {
          const auto from = static_cast<size_t>(transgraph_value_index(in, i, j, k, l));
          const auto to = static_cast<size_t>(transgraph_value_index(out, i, j, k, l));
          if (f32)
            out.owned_values[to] = in.values[from];
          else
            out.owned_values16[to] = in.values16[from];
        }
    }
  out.values = f32 ? out.owned_values.data() : nullptr;
  out.values16 = f32 ? nullptr : out.owned_values16.data();
  out.huge_values.reset();
  place_on_huge_pages(out);
  return out;
}

TransgraphTable convert_transgraph_values(const TransgraphTable& in, TransgraphValueType type) {
  DRRLAB_CHECK(!in.partial && in.value_type == TransgraphValueType::kFloat32,
               "convert_transgraph_values needs a complete float32 table");
  TransgraphTable out = in;
  out.owned_values16.clear();
  out.owned_values.assign(in.values, in.values + in.value_count);
  out.values = out.owned_values.data();
  out.huge_values.reset();
  encode_transgraph_values(out, type);
  place_on_huge_pages(out);
  return out;
}

}  // namespace drrlab
