# drrlab::calib: imager calibration (seed chapter 6, appendix B, 7.2.1): the estimators in
# geometry.h (homography DLT, first-order radial distortion, Horn's absolute orientation, pivot
# calibration); the calibrations and the `drrlab calib` commands build on them.
add_library(drrlab_calib geometry.cpp distortion.cpp projection.cpp intensity.cpp fiducials.cpp targets.cpp
                         detect.cpp)
add_library(drrlab::calib ALIAS drrlab_calib)
target_link_libraries(drrlab_calib PUBLIC drrlab::core PRIVATE drrlab::warnings opencv_core opencv_imgproc opencv_calib3d
                                           opencv_features2d)
target_include_directories(drrlab_calib PRIVATE ${OpenCV_INCLUDE_DIRS})
