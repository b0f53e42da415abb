include(GoogleTest)
# The shared helpers, compiled once and linked into every test (an object library, so that
# its registration of the render methods is always linked in). The build-folder-specific
# paths are defined here only, so the tests themselves compile the same in every build folder.
add_library(drrlab_test_util OBJECT test_util.cpp)
target_link_libraries(drrlab_test_util PUBLIC drrlab::reference drrlab::core GTest::gtest PRIVATE drrlab::warnings)
target_compile_definitions(drrlab_test_util PRIVATE
  DRRLAB_DATA_DIR="${DRRLAB_DATA_DIR}"
  DRRLAB_CLI="$<TARGET_FILE:drrlab>")
# One executable per tests/<module>_test.cpp, mirroring the code.
function(drrlab_add_test module)
  if(NOT EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/${module}_test.cpp)
    message(WARNING "tests/${module}_test.cpp is missing")
    return()
  endif()
  add_executable(${module}_test ${module}_test.cpp)
  target_link_libraries(${module}_test PRIVATE drrlab_test_util)
  target_link_libraries(${module}_test PRIVATE drrlab::reference drrlab::core GTest::gtest GTest::gtest_main
                                               drrlab::warnings)
  target_include_directories(${module}_test PRIVATE ${OpenCV_INCLUDE_DIRS})
  target_link_libraries(${module}_test PRIVATE ${OpenCV_LIBS})
  target_compile_definitions(${module}_test PRIVATE DRRLAB_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
  if(module STREQUAL "plot")
    target_sources(${module}_test PRIVATE ${PROJECT_SOURCE_DIR}/src/app/bench/plot.cpp)  # the benches' plots
  endif()
  if(module STREQUAL "cli")
    add_dependencies(${module}_test drrlab)  # runs the executable
  endif()
  gtest_discover_tests(${module}_test DISCOVERY_MODE PRE_TEST PROPERTIES LABELS "${ARGN}")
endfunction()

drrlab_add_test(atomic_file quick)
drrlab_add_test(imaging_model quick)
drrlab_add_test(volume quick)
drrlab_add_test(image quick)
drrlab_add_test(scene quick)
drrlab_add_test(phantom quick)
drrlab_add_test(analytic quick)
drrlab_add_test(exact_caster quick)
drrlab_add_test(trilinear quick)
drrlab_add_test(cli quick)
drrlab_add_test(golden quick)
drrlab_add_test(plot quick)
drrlab_add_test(transgraph quick)
drrlab_add_test(transgraph_fast quick)
