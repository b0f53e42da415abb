#include "pipeline/pipeline.h"

#include <unistd.h>

#include "core/error.h"

namespace drrlab {

EllipsoidPhantom make_phantom(const VolumeSpec& spec) {
  if (spec.phantom_name == "shepp-logan")
    return EllipsoidPhantom::shepp_logan_3d(spec.scale_mm, spec.density_scale_per_mm);
  if (spec.phantom_name == "shepp-logan-modified")
    return EllipsoidPhantom::shepp_logan_3d_modified(spec.scale_mm, spec.density_scale_per_mm);
  std::vector<Ellipsoid> list;
  for (const auto& e : spec.ellipsoids)
    list.push_back({e.center_mm, e.semi_axes_mm, e.rotation_deg, e.density_per_mm});
  return EllipsoidPhantom(list, "volume.phantom");
}

SceneData load_scene_data(const Scene& scene) {
  SceneData data;
  const VolumeSpec& vs = scene.volume;
  if (!vs.has_base()) return data;  // meshes alone: the method's factory loads them
  if (!vs.is_phantom) {
    data.mu = read_volume(vs.file);
    apply_attenuation(*data.mu, scene.attenuation, scene.mu_water_per_mm);
    return data;
  }
  data.phantom = make_phantom(vs);
  if (vs.voxelize) {
    data.mu = voxelize(*data.phantom, vs.voxels, vs.extent_lo_mm, vs.extent_hi_mm, vs.supersampling);
    data.phantom.reset();  // only the voxels are rendered
  }
  return data;
}

RenderRequest request_for(const Scene& scene) {
  RenderRequest req;
  req.want_U = scene.render.wants("U") || scene.render.wants("fluence");
  req.want_L = scene.render.wants("L");
  req.derivatives = scene.render.derivatives;
  return req;
}

std::unique_ptr<Renderer> make_renderer(const Scene& scene, const SceneData& data) {
  const RenderMethod* method = RendererRegistry::global().find(scene.render.method);
  if (!method)
    fail(scene.file.string(),
         "render.method: \"" + scene.render.method + "\" is not available in this build");
  if (scene.mu_air_per_mm != 0.0 && scene.render.derivatives)
    fail(scene.file.string(),
         "attenuation.mu_air_per_mm: not with render.derivatives (the air term's pose derivative, -mu_air "
         "dL/dpose, "
         "is not computed by any renderer); set mu_air_per_mm to 0 or derivatives to false");
  if (scene.render.derivatives && !method->capabilities.derivatives)
    fail(scene.file.string(), "render.derivatives: " + method->no_derivatives_reason);
  if ((scene.render.wants("L") || scene.mu_air_per_mm != 0.0) && !method->capabilities.path_length)
    fail(scene.file.string(),
         std::string(scene.render.wants("L") ? "render.channels \"L\"" : "attenuation.mu_air_per_mm") +
             ": method \"" + method->name + "\" gives no path length");
  if (!scene.volume.meshes.empty() && !method->capabilities.meshes)
    fail(scene.file.string(), "volume.meshes: method \"" + method->name +
                                  "\" does not composite meshes: " + method->no_meshes_reason);
  using Input = MethodCapabilities::Input;
  if (!scene.volume.has_base()) {
    // Meshes alone.
  } else if (method->capabilities.input == Input::kVoxels)
    DRRLAB_CHECK(data.mu.has_value(), "method " + method->name + " without a voxel volume");
  else
    DRRLAB_CHECK(data.phantom.has_value(), "method " + method->name + " without a phantom");
  return method->make(scene, data);
}

}  // namespace drrlab

#include <chrono>
#include <fstream>

#include "drrlab/version.h"

namespace drrlab {

void add_air_attenuation(Image& image, const Imager& imager, double mu_air_per_mm, bool drop_L) {
  std::vector<double>* U = image.find("U");
  std::vector<double>* L = image.find("L");
  DRRLAB_CHECK(U && L, "the air term needs channels U and L");
  const std::vector<double>* valid = image.find("valid");
  for (int r = 0; r < image.height; ++r)
    for (int c = 0; c < image.width; ++c) {
      const size_t px = static_cast<size_t>(r) * image.width + c;
      if (valid && !((*valid)[px] > 0.5)) continue;  // an invalid pixel stays 0
      const double length = (imager.pixel_center_w(c, r) - imager.source_w_mm).norm();
      (*U)[px] += mu_air_per_mm * (length - (*L)[px]);
    }
  if (drop_L)
    for (size_t n = 0; n < image.names.size(); ++n)
      if (image.names[n] == "L") {
        image.names.erase(image.names.begin() + static_cast<long>(n));
        image.channels.erase(image.channels.begin() + static_cast<long>(n));
        break;
      }
}

namespace {

double seconds_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

// Fails (naming the path) unless a file can be created in the folder of `path`;
// creates missing parent folders first.
void check_writable(const std::filesystem::path& path, const std::string& field) {
  std::error_code ec;
  const auto dir = path.has_parent_path() ? path.parent_path() : std::filesystem::path(".");
  std::filesystem::create_directories(dir, ec);
  if (!std::filesystem::is_directory(dir)) fail(path.string(), field + ": cannot create the output folder");
  const auto probe = dir / (".drrlab_write_probe_" + std::to_string(::getpid()));
  {
    std::ofstream out(probe);
    if (!out) fail(path.string(), field + ": output folder is not writable");
  }
  std::filesystem::remove(probe, ec);
}

}  // namespace

SceneRenderReport render_scene(const Scene& scene, const std::filesystem::path& output, bool progress) {
  SceneRenderReport report;
  const std::filesystem::path out_path = output.empty() ? scene.output_path : output;
  if (out_path.extension() != ".exr") fail(out_path.string(), "output must end in .exr");
  check_writable(out_path, "output.path");
  if (scene.preview) check_writable(scene.preview->path, "output.preview.path");

  const auto t_prepare = std::chrono::steady_clock::now();
  const SceneData data = load_scene_data(scene);
  const auto renderer = make_renderer(scene, data);
  report.prepare_seconds = seconds_since(t_prepare);

  RenderRequest request = request_for(scene);
  const bool air = scene.mu_air_per_mm != 0.0;
  if (air) request.want_L = request.want_U = true;  // U += mu_air (|p3 - p0| - L)
  int64_t total_pixels = 0;
  for (const auto& im : scene.imagers) total_pixels += static_cast<int64_t>(im.cols) * im.rows;
  ProgressReporter bar("render " + scene.render.method,
                       total_pixels * static_cast<int64_t>(scene.poses.size()), progress);
  request.progress = &bar;
  RenderStats stats;
  const std::string scene_text = scene.json.dump();
  for (size_t p = 0; p < scene.poses.size(); ++p) {
    std::vector<ExrPart> parts;
    const auto t_render = std::chrono::steady_clock::now();
    for (const auto& imager : scene.imagers) {
      ExrPart part;
      part.name = imager.name;
      const int64_t saturated_before = stats.saturated_pixels;
      part.image = renderer->render(imager, scene.poses[p], request, &stats);
      if (const int64_t saturated = stats.saturated_pixels - saturated_before; saturated > 0)
        part.attributes["drrlab.saturated_pixels"] = std::to_string(saturated);
      if (air) add_air_attenuation(part.image, imager, scene.mu_air_per_mm, !scene.render.wants("L"));
      if (scene.render.wants("fluence"))
        add_fluence_channel(part.image, imager, scene.render.fluence_f0, scene.render.fluence_r0_mm);
      if (!scene.render.wants("U") && part.image.find("U")) {  // U was only the fluence's input
        for (size_t c = 0; c < part.image.names.size(); ++c)
          if (part.image.names[c] == "U") {
            part.image.names.erase(part.image.names.begin() + static_cast<long>(c));
            part.image.channels.erase(part.image.channels.begin() + static_cast<long>(c));
            break;
          }
      }
      part.attributes["drrlab.scene"] = scene_text;
      part.attributes["drrlab.pose"] = scene.poses[p].to_string();
      part.attributes["drrlab.version"] = kVersion;
      part.attributes["drrlab.method"] = scene.render.method;
      parts.push_back(std::move(part));
    }
    report.render_seconds += seconds_since(t_render);
    const auto path = output_path_for_pose(out_path, p, scene.poses.size());
    write_exr(path, parts);
    report.written.push_back(path);
    if (scene.preview) {
      const auto png = output_path_for_pose(scene.preview->path, p, scene.poses.size());
      const Image& img = parts.front().image;
      write_png_preview(png, img.channel(scene.preview->channel), img.width, img.height,
                        scene.preview->window);
      report.written.push_back(png);
    }
  }
  bar.done();
  report.rays = stats.rays;
  report.saturated_pixels = stats.saturated_pixels;
  report.voxel_steps = stats.voxel_steps;
  return report;
}

}  // namespace drrlab
