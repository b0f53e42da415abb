#include "pipeline/pipeline.h"

#include <unistd.h>

#include "core/error.h"
#include "core/shard.h"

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
  require_mesh_support(*method, !scene.volume.meshes.empty(), scene.file.string());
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

#include <tbb/task_arena.h>

#include <chrono>
#include <condition_variable>
#include <cstdio>
#include <deque>
#include <fstream>
#include <functional>
#include <future>
#include <mutex>
#include <thread>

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

// A fixed set of writer threads, fed in order. Each job's future carries its error. Threads that live for the
// whole run keep their buffers (the EXR writer's, malloc's arenas) from file to file, where a thread per
// file (std::async) started each file with fresh memory: a page fault per 4 KiB. The destructor drops the
// jobs not yet started and waits for those running, so nothing it was given outlives what it refers to.
class WriterPool {
 public:
  explicit WriterPool(size_t threads) {
    for (size_t t = 0; t < threads; ++t) threads_.emplace_back([this] { work(); });
  }
  ~WriterPool() {
    {
      std::lock_guard<std::mutex> lock(mutex_);
      stop_ = true;
      jobs_.clear();  // their futures report a broken promise; nobody waits for them
    }
    ready_.notify_all();
    for (std::thread& t : threads_) t.join();
  }
  WriterPool(const WriterPool&) = delete;
  WriterPool& operator=(const WriterPool&) = delete;

  std::future<void> submit(std::function<void()> job) {
    std::packaged_task<void()> task(std::move(job));
    std::future<void> done = task.get_future();
    {
      std::lock_guard<std::mutex> lock(mutex_);
      jobs_.push_back(std::move(task));
    }
    ready_.notify_one();
    return done;
  }

 private:
  void work() {
    for (;;) {
      std::packaged_task<void()> task;
      {
        std::unique_lock<std::mutex> lock(mutex_);
        ready_.wait(lock, [this] { return stop_ || !jobs_.empty(); });
        if (jobs_.empty()) return;  // stop_
        task = std::move(jobs_.front());
        jobs_.pop_front();
      }
      task();  // an exception goes to the job's future
    }
  }

  std::mutex mutex_;
  std::condition_variable ready_;
  std::deque<std::packaged_task<void()>> jobs_;
  bool stop_ = false;
  std::vector<std::thread> threads_;
};

}  // namespace

SceneRenderReport render_scene(const Scene& scene, const std::filesystem::path& output, bool progress,
                               std::array<int32_t, 2> shard) {
  SceneRenderReport report;
  const std::filesystem::path out_path = output.empty() ? scene.output_path : output;
  if (out_path.extension() != ".exr") fail(out_path.string(), "output must end in .exr");
  check_writable(out_path, "output.path");
  if (scene.preview) check_writable(scene.preview->path, "output.preview.path");

  const bool one_file = !scene.output_per_pose && scene.poses.size() > 1;
  size_t first_pose = 0, end_pose = scene.poses.size();
  if (shard[1] > 0) {
    if (one_file)
      fail(scene.file.string(),
           "output.per_pose: false writes one file of every pose, which --shard cannot split; "
           "set output.per_pose to true");
    // As `transgraph build --shard` splits C0 rows (transgraph_shard_rows).
    const auto [first, end] = shard_range(static_cast<int64_t>(scene.poses.size()), shard[0], shard[1]);
    first_pose = static_cast<size_t>(first);
    end_pose = static_cast<size_t>(end);
  }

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
                       total_pixels * static_cast<int64_t>(end_pose - first_pose), progress);
  request.progress = &bar;
  RenderStats stats;
  const std::string scene_text = scene.json.dump();
  // OpenEXR compresses a part's scanline blocks on its own threads, as many as TBB may use (none without
  // compression: handing uncompressed blocks to threads only adds wake-ups).
  set_exr_threads(scene.output_compression == ExrCompression::none ? 0
                                                                   : tbb::this_task_arena::max_concurrency());
  // n_sets sets of images: pose p renders into set p % n_sets while the files of up to n_sets - 1 earlier
  // poses are written from the others, by n_sets - 1 writer threads, so that the fsyncs of several files
  // overlap (one fsync waits for the disk, not for a core: 256^2 U files came out 10-30 % faster with 7
  // writers than with 3). Large images get 4 sets, as many as before, to bound the memory (a set holds a
  // pose's float64 images, a writer a file's float32 copy and its bytes). Each file's bytes depend only on
  // its pose, so they are those of a serial run. A set's images and attributes are reused from pose to
  // pose (Renderer::render_into), so the loop allocates nothing; the scene's text, the same in every
  // file, is copied into a set once.
  constexpr size_t kMaxSets = 8;
  const size_t channels_per_pose =
      3 +
      (scene.render.derivatives ? scene.poses.empty() ? 0 : scene.poses.front().parameter_names().size() : 0);
  const bool small_poses = total_pixels * static_cast<int64_t>(channels_per_pose) * 8 <= (int64_t{32} << 20);
  const size_t n_sets = small_poses ? kMaxSets : 4;
  std::vector<ExrPart> sets[kMaxSets], all;
  auto write_pose = [&](size_t p, const std::vector<ExrPart>& parts) {
    write_exr(output_path_for_pose(out_path, p, scene.poses.size()), parts, scene.output_compression);
    if (scene.preview) {
      const Image& img = parts.front().image;
      write_png_preview(output_path_for_pose(scene.preview->path, p, scene.poses.size()),
                        img.channel(scene.preview->channel), img.width, img.height, scene.preview->window);
    }
  };
  std::deque<std::future<void>> writing;  // in pose order
  // After what its jobs use (sets, write_pose): its destructor, which waits for the running jobs, runs first.
  std::optional<WriterPool> writers;
  if (!one_file) writers.emplace(std::min(n_sets - 1, end_pose - first_pose));
  const auto t_loop = std::chrono::steady_clock::now();
  for (size_t p = first_pose; p < end_pose; ++p) {
    if (writing.size() == n_sets) {  // the write of pose p - n_sets, whose set pose p renders into
      writing.front().get();         // (rethrows its error)
      writing.pop_front();
    }
    std::vector<ExrPart>& parts = sets[p % n_sets];
    parts.resize(scene.imagers.size());
    const auto t_render = std::chrono::steady_clock::now();
    for (size_t k = 0; k < scene.imagers.size(); ++k) {
      const Imager& imager = scene.imagers[k];
      ExrPart& part = parts[k];
      part.name = one_file ? imager.name + pose_suffix(p) : imager.name;
      part.attributes.erase("drrlab.saturated_pixels");
      part.attributes.erase("drrlab.flagged_mesh_rays");
      const int64_t saturated_before = stats.saturated_pixels, flagged_before = stats.flagged_mesh_rays;
      renderer->render_into(imager, scene.poses[p], request, part.image, &stats);
      if (const int64_t saturated = stats.saturated_pixels - saturated_before; saturated > 0)
        part.attributes["drrlab.saturated_pixels"] = std::to_string(saturated);
      // Rays whose hit sequence with a mesh was odd or inconsistent (the compositor warned, naming the mesh).
      if (const int64_t flagged = stats.flagged_mesh_rays - flagged_before; flagged > 0)
        part.attributes["drrlab.flagged_mesh_rays"] = std::to_string(flagged);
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
      std::string& scene_attribute = part.attributes["drrlab.scene"];
      if (scene_attribute.empty()) scene_attribute = scene_text;  // a fresh set's part (never empty after)
      part.attributes["drrlab.pose"] = scene.poses[p].to_string();
      part.attributes["drrlab.version"] = kVersion;
      part.attributes["drrlab.method"] = scene.render.method;
    }
    report.render_seconds += seconds_since(t_render);
    if (one_file) {
      for (ExrPart& part : parts) all.push_back(std::move(part));
      parts.clear();
      continue;
    }
    writing.push_back(writers->submit([&write_pose, &parts, p] { write_pose(p, parts); }));
    report.written.push_back(output_path_for_pose(out_path, p, scene.poses.size()));
    if (scene.preview)
      report.written.push_back(output_path_for_pose(scene.preview->path, p, scene.poses.size()));
  }
  for (auto& w : writing) w.get();  // in pose order: the first error is the earliest pose's
  if (one_file) {
    write_exr(out_path, all, scene.output_compression);
    report.written.push_back(out_path);
    if (scene.preview) {
      const Image& img = all.front().image;
      write_png_preview(scene.preview->path, img.channel(scene.preview->channel), img.width, img.height,
                        scene.preview->window);
      report.written.push_back(scene.preview->path);
    }
  }
  report.images = static_cast<int64_t>((end_pose - first_pose) * scene.imagers.size());
  report.loop_seconds = seconds_since(t_loop);
  bar.done();
  report.rays = stats.rays;
  report.saturated_pixels = stats.saturated_pixels;
  report.voxel_steps = stats.voxel_steps;
  return report;
}

}  // namespace drrlab
