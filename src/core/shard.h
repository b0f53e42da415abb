// drrlab: splitting work into shards (job arrays: `drrlab drr --shard`, `drrlab transgraph build
// --shard`) and naming the pieces of a multi-pose run.
#pragma once

#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <string>
#include <utility>

#include "core/error.h"

namespace drrlab {

// Items [first, end) of shard `index` of `count` over `total` items. The edges are
// floor(total * i / count), so the shards tile [0, total) in order and differ in size by at most one.
inline std::pair<int64_t, int64_t> shard_range(int64_t total, int64_t index, int64_t count) {
  DRRLAB_CHECK(count >= 1 && index >= 0 && index < count && total >= 0, "bad shard");
  const auto edge = [total, count](int64_t i) { return total * i / count; };
  return {edge(index), edge(index + 1)};
}

// "_0007": what pose 7 adds to its file's name (output_path_for_pose) and to its EXR part's name (one
// multi-part file) in a multi-pose run.
inline std::string pose_suffix(size_t pose) {
  char suffix[32];
  std::snprintf(suffix, sizeof suffix, "_%04zu", pose);
  return suffix;
}

}  // namespace drrlab
