include(GoogleTest)
# The shared helpers, compiled once and linked into every test (an object library, so that
# its registration of the render methods is always linked in). The build-folder-specific
# paths are defined here only, so the tests themselves compile the same in every build folder.
add_library(drrlab_test_util OBJECT test_util.cpp)
target_link_libraries(drrlab_test_util PUBLIC drrlab::reference drrlab::gl drrlab::core GTest::gtest PRIVATE drrlab::warnings)
target_compile_definitions(drrlab_test_util PRIVATE
  DRRLAB_DATA_DIR="${DRRLAB_DATA_DIR}"
  DRRLAB_CLI="$<TARGET_FILE:drrlab>")
# One executable per tests/<module>_test.cpp, mirroring the code:
#   drrlab_add_test(module quick [DATA gtest-patterns...] [SLOW gtest-patterns...])
# Every test gets one ctest label: "data" (reads the shared CTs: the DATA patterns), "slow"
# (more than a few seconds: the SLOW patterns) or "quick" (the rest: no data, seconds).
# `ctest -L quick` is the inner loop; `ctest` runs all three.
function(drrlab_add_test module)
  cmake_parse_arguments(ARG "" "" "DATA;SLOW" ${ARGN})
  if(NOT EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/${module}_test.cpp)
    message(WARNING "tests/${module}_test.cpp is missing")
    return()
  endif()
  add_executable(${module}_test ${module}_test.cpp)
  target_link_libraries(${module}_test PRIVATE drrlab_test_util)
  target_link_libraries(${module}_test PRIVATE drrlab::reference drrlab::core GTest::gtest GTest::gtest_main
                                               drrlab::warnings)
  target_link_libraries(${module}_test PRIVATE ZLIB::ZLIB)
  if(module STREQUAL "image" OR module STREQUAL "plot")
    # They read the PNGs back with OpenCV too (tests/test_opencv.h), an independent decoder; the
    # others do without imgcodecs, whose Debian build costs ~0.18 s per process start.
    target_include_directories(${module}_test PRIVATE ${OpenCV_INCLUDE_DIRS})
    target_link_libraries(${module}_test PRIVATE opencv_imgcodecs opencv_imgproc opencv_core)
  endif()
  target_compile_definitions(${module}_test PRIVATE DRRLAB_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
  if(module STREQUAL "plot")
    target_sources(${module}_test PRIVATE ${PROJECT_SOURCE_DIR}/src/app/bench/plot.cpp)  # the benches' plots
  endif()
  if(module STREQUAL "cli" OR module STREQUAL "register" OR module STREQUAL "imaging_chain")
    add_dependencies(${module}_test drrlab)  # runs the executable
  endif()
  set(others "")
  foreach(label data slow)
    string(TOUPPER ${label} key)
    if(ARG_${key})
      list(JOIN ARG_${key} ":" patterns)
      gtest_discover_tests(${module}_test DISCOVERY_MODE PRE_TEST TEST_FILTER "${patterns}"
                           PROPERTIES LABELS ${label})
      list(APPEND others ${patterns})
    endif()
  endforeach()
  if(others)
    list(JOIN others ":" excluded)
    gtest_discover_tests(${module}_test DISCOVERY_MODE PRE_TEST TEST_FILTER "-${excluded}" PROPERTIES LABELS quick)
  else()
    gtest_discover_tests(${module}_test DISCOVERY_MODE PRE_TEST PROPERTIES LABELS quick)
  endif()
endfunction()

drrlab_add_test(atomic_file quick)
drrlab_add_test(gradient_check quick)
drrlab_add_test(imaging_model quick)
drrlab_add_test(volume quick DATA RealData.*)
drrlab_add_test(volume_io quick)
drrlab_add_test(nifti quick)
drrlab_add_test(metaimage quick)
drrlab_add_test(nrrd quick)
drrlab_add_test(image quick SLOW Exr.TensOfMegabytes*)
drrlab_add_test(scene quick)
drrlab_add_test(phantom quick)
drrlab_add_test(analytic quick)
drrlab_add_test(exact_caster quick DATA ExactCasterRealCt.*)
drrlab_add_test(trilinear quick DATA TrilinearRealCt.*)
drrlab_add_test(trilinear_vs_analytic quick)
drrlab_add_test(cli quick DATA CliBenchRealCt.* SLOW CliWriteFailure.* CliOutputLarge.*)
drrlab_add_test(golden quick)
drrlab_add_test(plot quick)
drrlab_add_test(transgraph quick)
drrlab_add_test(transgraph_file quick SLOW *TransgraphShardsLarge.*)
drrlab_add_test(transgraph_layout quick)
drrlab_add_test(transgraph_fast quick)
drrlab_add_test(layers quick)
if(DRRLAB_WITH_GL)  # gl/ is not built without it (its CPU accumulator model included)
  drrlab_add_test(accumulator quick)
  drrlab_add_test(gl quick DATA GlRealCt.*)
endif()
if(DRRLAB_WITH_EMBREE)  # reference/mesh/ is not built without it
  drrlab_add_test(mesh quick)
  drrlab_add_test(mesh_composite quick DATA MeshRealCt.*)
  add_dependencies(mesh_composite_test drrlab)  # MeshCli runs the CLI
endif()
drrlab_add_test(metrics quick)
drrlab_add_test(optimizer quick)
drrlab_add_test(imaging_chain quick)
drrlab_add_test(objective quick)
drrlab_add_test(register quick)
# calib/: the estimators, the calibrations and their `drrlab calib` commands (the tests run the CLI).
foreach(module calib_geometry calib_distortion calib_projection calib_intensity calib_fiducials calib_targets
               calib_detect)
  drrlab_add_test(${module} quick)
  target_link_libraries(${module}_test PRIVATE drrlab::calib)
  add_dependencies(${module}_test drrlab)
endforeach()

# The Slurm job-array scripts (docs/slurm/) on a single-node Slurm started on localhost (.ci/slurm-test.sh;
# without Slurm or root it runs the scripts with the job-array environment set by hand, and says so).
add_test(NAME slurm_job_array COMMAND bash ${PROJECT_SOURCE_DIR}/.ci/slurm-test.sh ${PROJECT_BINARY_DIR})
set_tests_properties(slurm_job_array PROPERTIES LABELS slow TIMEOUT 600)
