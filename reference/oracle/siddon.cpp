#include "reference/oracle/siddon.h"

#include <algorithm>
#include <cmath>

namespace drrlab {

long double siddon_reference(const Volume& v, const Eigen::Vector3d& a_w, const Eigen::Vector3d& b_w,
                             const Eigen::Isometry3d& T_ct_w, const std::vector<double>* values,
                             long double* length_inside) {
  using LD = long double;
  Eigen::Matrix<LD, 3, 3> M;  // index from CT: M (p - origin)
  const Eigen::Matrix3d DS = v.direction * v.spacing_mm.asDiagonal();
  const Eigen::Matrix3d DSinv = DS.inverse();
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) M(r, c) = DSinv(r, c);
  auto to_grid = [&](const Eigen::Vector3d& p_w) {
    const Eigen::Vector3d p_ct = T_ct_w * p_w;
    Eigen::Matrix<LD, 3, 1> q;
    for (int a = 0; a < 3; ++a) q[a] = static_cast<LD>(p_ct[a]) - static_cast<LD>(v.origin_mm[a]);
    Eigen::Matrix<LD, 3, 1> g = M * q;
    for (int a = 0; a < 3; ++a) g[a] += 0.5L;
    return g;
  };
  const auto o = to_grid(a_w), e = to_grid(b_w);
  const Eigen::Matrix<LD, 3, 1> d = e - o;
  std::vector<LD> ts = {0.0L, 1.0L};
  for (int a = 0; a < 3; ++a) {
    if (d[a] == 0) continue;
    for (int64_t k = 0; k <= v.dims[a]; ++k) {
      const LD t = (static_cast<LD>(k) - o[a]) / d[a];
      if (t > 0 && t < 1) ts.push_back(t);
    }
  }
  std::sort(ts.begin(), ts.end());
  LD sum = 0, inside = 0;
  for (size_t n = 0; n + 1 < ts.size(); ++n) {
    const LD dt = ts[n + 1] - ts[n];
    if (!(dt > 0)) continue;
    const LD tm = 0.5L * (ts[n] + ts[n + 1]);
    int64_t idx[3];
    bool in = true;
    for (int a = 0; a < 3; ++a) {
      const LD x = o[a] + tm * d[a];
      idx[a] = static_cast<int64_t>(std::floor(x));
      if (idx[a] < 0 || idx[a] >= v.dims[a]) in = false;
    }
    if (!in) continue;
    const int64_t lin = v.index(idx[0], idx[1], idx[2]);
    const LD mu = values ? static_cast<LD>((*values)[lin]) : static_cast<LD>(v.data[lin]);
    sum += mu * dt;
    inside += dt;
  }
  const LD len = static_cast<LD>((b_w - a_w).norm());
  if (length_inside) *length_inside = inside * len;
  return sum * len;
}

}  // namespace drrlab
