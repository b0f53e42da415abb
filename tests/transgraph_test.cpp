// Tests of the Transgraph (reference/transgraph/: build.cpp, render.cpp, settings.cpp): quadrilinear
// interpolation and its derivatives, the end-to-end accuracy against the trilinear reference, validity
// outside the stored region, edges of the active region, path length, trimming and determinism.
#include "tests/transgraph_fixtures.h"

namespace drrlab {
namespace {

using namespace transgraph_fixtures;

TEST(TransgraphInterpolation, ReproducesNodesAndMultilinearFunctions) {
  const TransgraphTable tb = small_table(multilinear);
  double U = 0;
  // Nodes (inside every neighbour's box): the stored value.
  ASSERT_TRUE(tb.interpolate(-1.5 + 0.7, 2.0 + 0.7, -1.5 + 0.7 + 0.0, 2.0 + 0.7 + 0.0, &U, nullptr));
  EXPECT_NEAR(U, multilinear(-0.8, 2.7, 0, 0), 1e-6);
  const int checked = for_random_small_table_rays([&](double s, double t, double a, double b) {
    if (!tb.interpolate(s, t, s + a, t + b, &U, nullptr)) return false;
    EXPECT_NEAR(U, multilinear(s, t, a, b), 2e-6 * (1 + std::abs(U)))
        << s << " " << t << " " << a << " " << b;
    return true;
  });
  EXPECT_GT(checked, 1000);
}

TEST(TransgraphInterpolation, DerivativesMatchFiniteDifferences) {
  std::mt19937_64 fill_rng(3);
  std::uniform_real_distribution<double> val(0, 5);
  // Arbitrary (non-multilinear) node values.
  const TransgraphTable tb = small_table([&](double, double, double, double) { return val(fill_rng); });
  std::mt19937_64 rng(11);
  std::uniform_real_distribution<double> frac(0.1, 0.9);
  std::uniform_int_distribution<int> ci(0, 2), cj(0, 1), ck(-2, 2), cl(-1, 2);
  const double h = 1e-6;
  int checked = 0;
  for (int n = 0; n < 500; ++n) {
    // Stay h away from the cell faces in s, t, a and b.
    const double s = tb.s_lo_mm + (ci(rng) + frac(rng)) * tb.ds_mm,
                 t = tb.t_lo_mm + (cj(rng) + frac(rng)) * tb.ds_mm;
    const double a = (ck(rng) + frac(rng)) * tb.dc_mm, b = (cl(rng) + frac(rng)) * tb.dc_mm;
    double U, g[4];
    if (!tb.interpolate(s, t, s + a, t + b, &U, g)) continue;
    ++checked;
    // Richardson central differences (core/gradient_check.h) of U(s, t, s + a, t + b), NaN where
    // a stencil point is invalid; relative to the numeric derivative floored at 1, so
    // |g - fd| <= 1e-6 max(1, |fd|).
    const auto U_at = [&](const std::vector<double>& x) {
      double u = 0;
      return tb.interpolate(x[0], x[1], x[2], x[3], &u, nullptr) ? u : std::nan("");
    };
    GradientCheckOptions options;
    options.label = "line " + std::to_string(n);
    options.names = {"s", "t", "s + a", "t + b"};
    options.scale_floor = 1.0;
    const GradientCheckReport report =
        check_scalar_gradient(U_at, {s, t, s + a, t + b}, {h, h, h, h}, {g[0], g[1], g[2], g[3]}, options);
    for (const GradientCheckRow& row : report.rows)
      EXPECT_TRUE(row.rel_rms <= 1e-6) << row.name << "\n" << report.to_string();
  }
  EXPECT_GT(checked, 300);
}

TEST(TransgraphInterpolation, EdgeOfTheC0GridAndSubArrays) {
  const TransgraphTable tb = small_table(multilinear);
  double U;
  const double s_hi = tb.s_lo_mm + (tb.ns - 1) * tb.ds_mm;
  // Inside the last cell: valid; on or past the last sample: invalid (no neighbour i + 1).
  EXPECT_TRUE(tb.interpolate(s_hi - 1e-9, 2.3, s_hi - 1e-9, 2.3, &U, nullptr));
  EXPECT_FALSE(tb.interpolate(s_hi + 1e-9, 2.3, s_hi + 1e-9, 2.3, &U, nullptr));
  EXPECT_TRUE(tb.interpolate(tb.s_lo_mm, 2.3, tb.s_lo_mm, 2.3, &U, nullptr));
  EXPECT_FALSE(tb.interpolate(tb.s_lo_mm - 1e-9, 2.3, tb.s_lo_mm - 1e-9, 2.3, &U, nullptr));
  // Offsets beyond the smallest neighbouring sub-array (k_lo = -3 for even i: a >= -0.15).
  EXPECT_FALSE(tb.interpolate(-1.4, 2.3, -1.4 - 0.2, 2.3, &U, nullptr));
  EXPECT_FALSE(tb.interpolate(NAN, 2.3, 0, 2.3, &U, nullptr));
  EXPECT_FALSE(tb.interpolate(1e300, 2.3, 0, 2.3, &U, nullptr));
}

TEST(TransgraphEndToEnd, MatchesTheTrilinearReferenceInsideThePoseRange) {
  Fixture& f = Fixture::get();
  const TransgraphRenderer tgr(f.tg);
  const TrilinearIntegrator tri(f.mu);
  std::printf("build %.2f s, %lld samples\n", f.build_s, (long long)f.tg.tables[0].value_count);
  std::mt19937_64 rng(1);
  RenderRequest req;
  req.derivatives = true;
  double worst_rms = 0, worst_max = 0, worst_d_rms = 0;
  for (int n = 0; n < 6; ++n) {
    const Pose pose = random_pose(rng);
    const Image a = tgr.render(f.imager, pose, req), b = tri.render(f.imager, pose, req);
    const auto& Ua = a.channel("U");
    const auto& Ub = b.channel("U");
    const auto& valid = a.channel("valid");
    double lo = 1e300, hi = -1e300, sq = 0, mx = 0;
    for (size_t p = 0; p < Ua.size(); ++p) {
      ASSERT_EQ(valid[p], 1.0) << "pixel " << p << " invalid inside the pose range";
      lo = std::min(lo, Ub[p]);
      hi = std::max(hi, Ub[p]);
      sq += (Ua[p] - Ub[p]) * (Ua[p] - Ub[p]);
      mx = std::max(mx, std::abs(Ua[p] - Ub[p]));
    }
    const double range = hi - lo, rms = std::sqrt(sq / Ua.size()) / range, mxr = mx / range;
    worst_rms = std::max(worst_rms, rms);
    worst_max = std::max(worst_max, mxr);
    // Derivatives: RMS difference relative to the RMS of the reference, over all parameters.
    double dsq = 0, ref_sq = 0;
    for (const auto& name : pose.parameter_names()) {
      const auto& da = a.channel("dU/d" + name);
      const auto& db = b.channel("dU/d" + name);
      for (size_t p = 0; p < da.size(); ++p) {
        dsq += (da[p] - db[p]) * (da[p] - db[p]);
        ref_sq += db[p] * db[p];
      }
    }
    worst_d_rms = std::max(worst_d_rms, std::sqrt(dsq / ref_sq));
    std::printf("pose %s: U range %.3f, RMS %.3e, max %.3e of range; derivatives RMS %.3e of reference RMS\n",
                pose.to_string().c_str(), range, rms, mxr, std::sqrt(dsq / ref_sq));
  }
  // Measured at the default spacings (ds = voxel, 4.69 mm): RMS ~0.5%, max ~3.3% of the range
  // of U; derivatives ~26% RMS (the derivative of a piecewise-multilinear interpolant is
  // piecewise constant across cells of one voxel: first-order accurate). Bounds with margin.
  EXPECT_LT(worst_rms, 0.01);
  EXPECT_LT(worst_max, 0.05);
  EXPECT_LT(worst_d_rms, 0.35);
}

// Halving the spacings must shrink both errors (the derivative chain is right, not merely
// close): U second order, derivatives first order.
TEST(TransgraphEndToEnd, ErrorsShrinkWithTheSpacing) {
  Fixture& f = Fixture::get();
  const TrilinearIntegrator tri(f.mu);
  TransgraphSettings fine = f.settings;
  fine.c0_spacing_mm = f.tg.tables[0].ds_mm / 2;
  TransgraphBuildOptions opt;
  opt.progress = false;
  opt.verbose = false;
  const Transgraph tg_fine = build_transgraph(f.mu, {f.imager}, fine, opt);
  RenderRequest req;
  req.derivatives = true;
  std::mt19937_64 rng(2);
  const Pose pose = random_pose(rng);
  const Image ref = tri.render(f.imager, pose, req);
  double err[2][2];
  int n = 0;
  for (const Transgraph* tg : std::array<const Transgraph*, 2>{&f.tg, &tg_fine}) {
    const Image a = TransgraphRenderer(*tg).render(f.imager, pose, req);
    double sq = 0, dsq = 0, dref = 0;
    for (size_t p = 0; p < a.channel("U").size(); ++p) {
      EXPECT_EQ(a.channel("valid")[p], 1.0);
      sq += std::pow(a.channel("U")[p] - ref.channel("U")[p], 2);
      for (const auto& name : pose.parameter_names()) {
        dsq += std::pow(a.channel("dU/d" + name)[p] - ref.channel("dU/d" + name)[p], 2);
        dref += std::pow(ref.channel("dU/d" + name)[p], 2);
      }
    }
    err[n][0] = std::sqrt(sq);
    err[n][1] = std::sqrt(dsq / dref);
    ++n;
  }
  std::printf("U RMS error ratio coarse/fine %.2f, derivative RMS %.3f -> %.3f\n", err[0][0] / err[1][0],
              err[0][1], err[1][1]);
  EXPECT_GT(err[0][0] / err[1][0], 2.0);   // measured 2.58
  EXPECT_GT(err[0][1] / err[1][1], 1.25);  // measured 1.50
}

TEST(TransgraphEndToEnd, OutsideThePoseRangeIsFlaggedNotWrong) {
  Fixture& f = Fixture::get();
  const TransgraphRenderer tgr(f.tg);
  const TrilinearIntegrator tri(f.mu);
  RenderRequest req;
  req.derivatives = true;
  int64_t invalid = 0;
  for (const double big : {40.0, 100.0}) {
    Pose pose;
    pose.values = {big, 0, 0, big / 2, 0, 0};  // rx moves the source sideways
    const Image a = tgr.render(f.imager, pose, req), b = tri.render(f.imager, pose, req);
    const auto& valid = a.channel("valid");
    const auto& Ua = a.channel("U");
    const auto& Ub = b.channel("U");
    double lo = 1e300, hi = -1e300;
    for (double x : Ub) lo = std::min(lo, x), hi = std::max(hi, x);
    for (size_t p = 0; p < Ua.size(); ++p) {
      for (const auto& ch : a.channels) ASSERT_TRUE(std::isfinite(ch[p]));
      if (valid[p] == 0) {
        ++invalid;
        EXPECT_EQ(Ua[p], 0.0);
      } else {
        EXPECT_NEAR(Ua[p], Ub[p], 0.1 * (hi - lo));  // still a faithful value where valid
      }
    }
  }
  EXPECT_GT(invalid, 0);
}

TEST(TransgraphEndToEnd, RaysThatMissTheVolumeAreExactlyZeroAndSourceInsideIsInvalid) {
  Fixture& f = Fixture::get();
  const TransgraphRenderer tgr(f.tg);
  Imager wide = f.imager;
  wide.du_mm = wide.dv_mm = 12.0;  // the corners see past the volume
  RenderRequest req;
  const Image a = tgr.render_table(f.tg.tables[0], wide, Pose{}, req);
  EXPECT_EQ(a.channel("valid")[0], 1.0);
  EXPECT_EQ(a.channel("U")[0], 0.0);
  Imager inside = f.imager;
  inside.source_w_mm = Vec3(0, 0, -10);  // source inside the volume
  const Image b = tgr.render_table(f.tg.tables[0], inside, Pose{}, req);
  EXPECT_EQ(b.channel("valid")[size_t(32 * 64 + 32)], 0.0);
  EXPECT_EQ(b.channel("U")[size_t(32 * 64 + 32)], 0.0);
}

TEST(TransgraphEndToEnd, Deterministic) {
  Fixture& f = Fixture::get();
  TransgraphTable again = plan_transgraph(f.mu, f.imager, f.settings).table;
  fill_transgraph(again, f.mu, f.settings.integrator);
  ASSERT_EQ(again.value_count, f.tg.tables[0].value_count);
  EXPECT_EQ(0, std::memcmp(again.values, f.tg.tables[0].values, size_t(again.value_count) * sizeof(float)));
  const TransgraphRenderer tgr(f.tg);
  std::mt19937_64 rng(5);
  const Pose pose = random_pose(rng);
  RenderRequest req;
  req.derivatives = true;
  const Image a = tgr.render(f.imager, pose, req), b = tgr.render(f.imager, pose, req);
  EXPECT_EQ(a.channels, b.channels);
}

// Stiff case: rays parallel (or nearly) to C0 and C1 have no finite crossings; they are marked
// invalid (U and every derivative 0, all finite), never interpolated. A side view of the fixture
// (its C0/C1 planes are perpendicular to the z axis) with an odd number of rows puts the middle
// row exactly in a plane z = 0; the other rows cross C0 and C1 far outside the stored region.
TEST(TransgraphEndToEnd, RaysParallelToThePlanesAreInvalid) {
  Fixture& f = Fixture::get();
  const TransgraphRenderer tgr(f.tg);
  Imager side = f.imager;
  side.source_w_mm = Vec3(-1000, 0, 0);
  side.center_w_mm = Vec3(500, 0, 0);
  side.u_w = Vec3::UnitY();
  side.v_w = Vec3::UnitZ();
  side.cols = 16;
  side.rows = 15;
  side.du_mm = side.dv_mm = 4.0;
  RenderRequest req;
  req.derivatives = true;
  const Image a = tgr.render_table(f.tg.tables[0], side, Pose{}, req);
  const auto& valid = a.channel("valid");
  for (size_t p = 0; p < valid.size(); ++p) {
    for (const auto& ch : a.channels) ASSERT_TRUE(std::isfinite(ch[p]));
    if (valid[p] == 0) {
      for (const auto& ch : a.channels) EXPECT_EQ(ch[p], 0.0);
    }
  }
  for (int c = 0; c < side.cols; ++c) EXPECT_EQ(valid[static_cast<size_t>(7 * side.cols + c)], 0.0) << c;
}

// render_into reuses the image's buffers and still writes every pixel of every channel: a pose
// with invalid pixels (derivatives 0 there) rendered over an image of a valid pose equals a fresh
// render, and so does the reverse; a different request remakes the channels.
TEST(TransgraphEndToEnd, RenderIntoAReusedImageEqualsAFreshRender) {
  Fixture& f = Fixture::get();
  const TransgraphRenderer tgr(f.tg);
  std::mt19937_64 rng(6);
  Pose inside = random_pose(rng), outside;
  outside.values = {40, 0, 0, 20, 0, 0};  // partly invalid (OutsideThePoseRangeIsFlaggedNotWrong)
  RenderRequest req;
  req.derivatives = true;
  Image reused;
  for (const Pose* pose : {&inside, &outside, &inside}) {
    tgr.render_into(f.imager, *pose, req, reused);
    const Image fresh = tgr.render(f.imager, *pose, req);
    EXPECT_EQ(reused.names, fresh.names);
    EXPECT_EQ(reused.channels, fresh.channels);
  }
  RenderRequest u_only;
  tgr.render_into(f.imager, inside, u_only, reused);
  EXPECT_EQ(reused.names, (std::vector<std::string>{"U", "valid"}));
  EXPECT_EQ(reused.channels, tgr.render(f.imager, inside, u_only).channels);
}

// Against the golden derivative images of golden/ (trilinear, euler and quaternion poses with a
// rotation centre): a Transgraph built around each golden pose renders U and every dU/d<parameter>
// close to the golden channel (interpolation error only), every pixel valid.
TEST(TransgraphEndToEnd, MatchesTheGoldenDerivativeImages) {
  const std::filesystem::path golden = std::filesystem::path(DRRLAB_SOURCE_DIR) / "golden";
  for (const char* name :
       {"ellipsoids_trilinear_derivatives_euler", "ellipsoids_trilinear_derivatives_quaternion"}) {
    SCOPED_TRACE(name);
    const Scene scene = read_scene_file(golden / "scenes" / (std::string(name) + ".json"));
    const SceneData data = load_scene_data(scene);
    ASSERT_TRUE(data.mu.has_value());
    const std::vector<ExrPart> want = read_exr(golden / (std::string(name) + ".exr"));
    TransgraphSettings st;
    st.nominal_pose = scene.poses[0];
    for (size_t n = 0; n < st.nominal_pose.values.size(); ++n)
      st.pose_range.push_back(st.nominal_pose.parameterization == PoseParameterization::Quaternion
                                  ? std::array<double, 2>{-0.02, 0.02}
                                  : std::array<double, 2>{-2, 2});
    st.c0_spacing_mm = 1.0;  // a third of the voxel spacing: the derivatives' accuracy is set by C0
    TransgraphBuildOptions quiet;
    quiet.progress = quiet.verbose = false;
    const Transgraph tg = build_transgraph(*data.mu, scene.imagers, st, quiet);
    const TransgraphRenderer r(tg);
    RenderRequest req;
    req.derivatives = true;
    const Image got = r.render(scene.imagers[0], scene.poses[0], req);
    const Image& ref = want[0].image;
    for (double v : got.channel("valid")) ASSERT_EQ(v, 1.0);
    for (const std::string& ch : ref.names) {
      const auto& a = got.channel(ch);
      const auto& b = ref.channel(ch);
      double lo = 1e300, hi = -1e300, sq = 0;
      for (size_t p = 0; p < b.size(); ++p) {
        lo = std::min(lo, b[p]), hi = std::max(hi, b[p]);
        sq += (a[p] - b[p]) * (a[p] - b[p]);
      }
      const double rms_of_range = std::sqrt(sq / static_cast<double>(b.size())) / (hi - lo);
      std::printf("[ golden ] %s %-10s RMS error %.3f %% of the golden range\n", name, ch.c_str(),
                  100 * rms_of_range);
      // Measured: U 0.06 %, derivatives 0.7 to 2.3 % (1.4x more at C0 1.5 mm: interpolation error).
      EXPECT_LT(rms_of_range, ch == "U" ? 0.005 : 0.03) << ch;
    }
  }
}

TEST(TransgraphSettings, ParsedStrictly) {
  Scene scene;
  scene.file = "s.json";
  scene.json = nlohmann::json::parse(R"({"transgraph": {
      "nominal_pose": {"parameterization": "euler", "values": [0, 0, 0, 0, 0, 0]},
      "pose_range": [[-1, 1], [-1, 1], [-1, 1], [-2, 2], [-2, 2], [-2, 2]],
      "z_t": 2.0, "integrator": "exact", "value_type": "float32", "c0_spacing_mm": 1.5}})");
  const auto st = parse_transgraph_settings(scene);
  EXPECT_EQ(st.z_t_mm, 2.0);
  EXPECT_EQ(st.integrator, "exact");
  EXPECT_EQ(st.c0_spacing_mm, 1.5);
  EXPECT_EQ(st.pose_range[3][0], -2.0);
  auto expect_error = [&](const std::string& patch, const std::string& needle) {
    Scene s = scene;
    s.json["transgraph"].merge_patch(nlohmann::json::parse(patch));
    try {
      parse_transgraph_settings(s);
      ADD_FAILURE() << "accepted " << patch;
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find(needle), std::string::npos) << e.what();
    }
  };
  expect_error(R"({"zt": 1})", "transgraph.zt: unknown field");
  expect_error(R"({"z_t": 0})", "transgraph.z_t");
  expect_error(R"({"integrator": "siddon"})", "transgraph.integrator");
  expect_error(R"({"pose_range": [[0, 1]]})", "transgraph.pose_range");
  expect_error(R"({"nominal_pose": {"extra": 1}})", "transgraph.nominal_pose.extra: unknown field");
  expect_error(R"({"value_type": "float64"})", "transgraph.value_type");
}

// transgraph.path_length: L equals the matching reference renderer's L (the same box chord, closed form).
TEST(TransgraphPathLength, MatchesTheReferenceRenderersL) {
  Fixture& f = Fixture::get();
  TransgraphSettings st = f.settings;
  st.path_length = true;
  st.c0_spacing_mm = 3 * f.mu.spacing_mm.minCoeff();  // L does not depend on the spacings: keep it small
  TransgraphBuildOptions opt;
  opt.progress = opt.verbose = false;
  RenderRequest req;
  req.want_L = true;
  std::mt19937_64 rng(3);
  for (const std::string integrator : {"trilinear", "exact"}) {
    st.integrator = integrator;
    const Transgraph tg = build_transgraph(f.mu, {f.imager}, st, opt);
    const TransgraphRenderer r(tg);
    std::unique_ptr<Renderer> ref;
    if (integrator == "exact")
      ref = std::make_unique<ExactCaster>(f.mu);
    else
      ref = std::make_unique<TrilinearIntegrator>(f.mu);
    double worst = 0, Lmax = 0;
    for (int n = 0; n < 3; ++n) {
      const Pose pose = random_pose(rng);
      const Image a = r.render(f.imager, pose, req), b = ref->render(f.imager, pose, req);
      const auto &La = a.channel("L"), &Lb = b.channel("L"), &valid = a.channel("valid");
      for (size_t p = 0; p < La.size(); ++p) {
        ASSERT_EQ(valid[p], 1.0);
        worst = std::max(worst, std::abs(La[p] - Lb[p]));
        Lmax = std::max(Lmax, Lb[p]);
      }
    }
    std::printf("%s: max |L_tg - L_ref| %.3e mm (L up to %.1f mm)\n", integrator.c_str(), worst, Lmax);
    EXPECT_GT(Lmax, 100.0);
    EXPECT_LT(worst, 1e-9 * Lmax);
  }
}

TEST(TransgraphPathLength, WithoutTheChannelLAndMuAirAreRefused) {
  Fixture& f = Fixture::get();
  RenderRequest req;
  req.want_L = true;
  try {
    (void)TransgraphRenderer(f.tg).render(f.imager, Pose{}, req);
    ADD_FAILURE() << "L served without path_length";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("transgraph.path_length"), std::string::npos) << e.what();
  }
  const auto dir = test::scratch_dir();
  write_transgraph(dir / "t.drrtg", f.tg, {f.imager}, f.mu);
  Scene scene;
  scene.file = dir / "s.json";
  scene.imagers = {f.imager};
  scene.render.method = "transgraph";
  scene.render.transgraph = dir / "t.drrtg";
  EXPECT_NO_THROW(make_transgraph_renderer(scene, f.mu));
  for (int which = 0; which < 2; ++which) {
    Scene s = scene;
    if (which == 0)
      s.render.channels = {"U", "L"};
    else
      s.mu_air_per_mm = 1e-4;
    try {
      (void)make_transgraph_renderer(s, f.mu);
      ADD_FAILURE() << "accepted";
    } catch (const Error& e) {
      const std::string msg = e.what();
      EXPECT_NE(msg.find((dir / "t.drrtg").string()), std::string::npos) << msg;
      EXPECT_NE(msg.find(which == 0 ? "\"L\"" : "mu_air_per_mm"), std::string::npos) << msg;
      EXPECT_NE(msg.find("transgraph.path_length"), std::string::npos) << msg;
    }
  }
}

TEST(TransgraphTrimming, TrimmedBoxesAreSmallerAndEveryPixelStaysValid) {
  Fixture& f = Fixture::get();
  TransgraphSettings untrimmed = f.settings;
  untrimmed.trim_to_detector = false;
  const int64_t n_trim = plan_transgraph(f.mu, f.imager, f.settings).sample_count;
  const int64_t n_full = plan_transgraph(f.mu, f.imager, untrimmed).sample_count;
  std::printf("samples: %lld trimmed, %lld untrimmed\n", (long long)n_trim, (long long)n_full);
  EXPECT_LE(n_trim, n_full);
  // Every pixel valid at the 64 corners of the pose range.
  const TransgraphRenderer r(f.tg);
  for (int c = 0; c < 64; ++c) {
    Pose pose;
    for (int n = 0; n < 6; ++n) pose.values[size_t(n)] = (c >> n) & 1 ? 5.0 : -5.0;
    const Image img = r.render(f.imager, pose, {});
    for (double v : img.channel("valid")) ASSERT_EQ(v, 1.0) << pose.to_string();
  }
}
}  // namespace
}  // namespace drrlab
