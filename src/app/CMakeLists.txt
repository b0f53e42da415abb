# The drrlab executable: the CLI (app/), its benchmarks (app/bench/) and their plots.
add_executable(drrlab
  main.cpp
  cmd_drr.cpp
  cmd_info.cpp
  cmd_compare.cpp
  cmd_golden.cpp
  cmd_transgraph.cpp
  cmd_register.cpp
  cmd_simulate.cpp
  cmd_similarity.cpp
  cmd_study.cpp
  cmd_calib.cpp
  cmd_calib_distortion.cpp
  cmd_calib_projection.cpp
  cmd_calib_intensity.cpp
  cmd_calib_fiducials.cpp
  cmd_calib_detect.cpp
  bench/bench_transgraph_report.cpp
  bench/bench_util.cpp
  bench/cmd_bench.cpp
  bench/cmd_bench_smooth.cpp
  bench/cmd_bench_metrics.cpp
  bench/cmd_bench_calib.cpp
  $<$<BOOL:${DRRLAB_WITH_GL}>:bench/cmd_bench_gl.cpp>
  $<$<BOOL:${DRRLAB_WITH_EMBREE}>:bench/cmd_bench_mesh.cpp>
  bench/cmd_bench_transgraph.cpp
  bench/plastimatch.cpp
  bench/plot.cpp
)
target_link_libraries(drrlab PRIVATE drrlab::reference drrlab::core drrlab::gl drrlab::calib
                                     CLI11::CLI11 drrlab::warnings opencv_core opencv_imgproc)
target_include_directories(drrlab PRIVATE ${OpenCV_INCLUDE_DIRS})
