#include "reference/analytic.h"

#include <vector>

#include "core/imaging_model.h"

namespace drrlab {

void AnalyticRenderer::render_into(const Imager& imager, const Pose& pose, const RenderRequest& request,
                                   Image& image, RenderStats* stats) const {
  image.reset(imager.cols, imager.rows, render_channel_names(request, pose));  // every pixel is written below
  std::vector<double>* U = image.find("U");
  std::vector<double>* L = image.find("L");
  std::vector<std::vector<double>*> dU;
  if (request.derivatives)
    for (const std::string& name : pose.parameter_names()) dU.push_back(image.find("dU/d" + name));

  const Eigen::Isometry3d T_ct_w = pose.T_ct_w();
  const Eigen::Vector3d a_ct = T_ct_w * imager.source_w_mm;
  // The source is fixed in the world, so its CT velocity per parameter is one per image.
  PoseJacobian J;
  std::vector<Eigen::Vector3d> da_ct;
  if (request.derivatives) {
    J = pose_jacobian(pose);
    for (size_t n = 0; n < dU.size(); ++n) da_ct.push_back(J.dp_ct(n, imager.source_w_mm));
  }
  for_each_tile(imager.rows, imager.cols, request, stats, [&](const auto& rows, const auto& cols) {
    for (int r = rows.begin(); r < rows.end(); ++r)
      for (int c = cols.begin(); c < cols.end(); ++c) {
        const Eigen::Vector3d p_w = imager.pixel_center_w(c, r);
        const Eigen::Vector3d b_ct = T_ct_w * p_w;
        const size_t n = static_cast<size_t>(r) * imager.cols + c;
        if (!dU.empty()) {
          // One gradient per ray, then two dot products per parameter.
          Eigen::Vector3d grad_a, grad_b;
          const double u = phantom_.line_integral_gradient(a_ct, b_ct, grad_a, grad_b);
          if (U) (*U)[n] = u;
          for (size_t k = 0; k < dU.size(); ++k)
            (*dU[k])[n] = grad_a.dot(da_ct[k]) + grad_b.dot(J.dp_ct(k, p_w));
        } else if (U) {
          (*U)[n] = phantom_.line_integral(a_ct, b_ct);
        }
        if (L) (*L)[n] = phantom_.path_length(a_ct, b_ct);
      }
    return int64_t{0};
  });
}

}  // namespace drrlab
