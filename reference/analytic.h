// drrlab: the analytic renderer (render.method "analytic"): closed-form line integrals of an
// ellipsoid phantom (core/phantom.h) and their exact pose derivatives.
//
// Every pixel's ray is the world segment source -> pixel centre, mapped to CT by T_ct_w:
//     a_ct = T_ct_w source_w,   b_ct = T_ct_w pixel_w.
// The source and the detector are fixed in the world; the pose moves the phantom. By the
// pose Jacobian (src/imaging_model.h, seed eq. 2.8-2.12 / 2.17) the ends move with
//     d a_ct / d gamma_n = dR[n] (source_w - c) + dt[n],   d b_ct / d gamma_n = dR[n] (pixel_w - c) + dt[n],
// and the chain rule through the chord (seed eq. 3.40-3.48, here with the ellipsoid chord of
// EllipsoidPhantom::line_integral_gradient instead of the Transgraph coordinates) gives
//     dU / d gamma_n = (dU/da) . d a_ct/d gamma_n + (dU/db) . d b_ct/d gamma_n,
// exact up to rounding, per millimetre for translations, per DEGREE for euler angles and
// per unit component for quaternions (matching the channels). Conventions (empty or tangent
// chords give 0; near-tangent rays are capped, never NaN or inf) are those of phantom.h.
//
// Channels, in order: U, L (those requested), then with request.derivatives
// "dU/d" + Pose::parameter_names()[n] for every pose parameter n. Pixels are rendered in
// TBB tiles, each pixel independently, so the image does not depend on the thread count.
#pragma once

#include <string>

#include "core/phantom.h"
#include "core/renderer.h"

namespace drrlab {

class AnalyticRenderer : public Renderer {
 public:
  // Keeps a reference to `phantom`, which must outlive the renderer.
  explicit AnalyticRenderer(const EllipsoidPhantom& phantom) : phantom_(phantom) {}
  std::string method() const override { return "analytic"; }
  void render_into(const Imager& imager, const Pose& pose, const RenderRequest& request, Image& out,
                   RenderStats* stats = nullptr) const override;

 private:
  const EllipsoidPhantom& phantom_;
};

}  // namespace drrlab
