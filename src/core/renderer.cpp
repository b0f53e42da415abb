#include "core/renderer.h"

#include <cmath>

namespace drrlab {

void add_fluence_channel(Image& image, const Imager& imager, double f0, double r0_mm) {
  const std::vector<double> U = image.channel("U");  // copy: add_channel may reallocate
  auto& F = image.add_channel("fluence");
  for (int r = 0; r < image.height; ++r)
    for (int c = 0; c < image.width; ++c) {
      const double dist = (imager.pixel_center_w(c, r) - imager.source_w_mm).norm();
      const size_t n = static_cast<size_t>(r) * image.width + c;
      F[n] = f0 * (r0_mm / dist) * (r0_mm / dist) * std::exp(-U[n]);  // eq. 3.7
    }
}

}  // namespace drrlab
