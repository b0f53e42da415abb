// The OpenCV headers for the tests that cross-check a PNG with cv::imread (an independent decoder:
// the library writes PNGs with libpng, core/png.h); only image_test and plot_test link imgcodecs.
// DRRLAB_TEST_HAVE_OPENCV is 1 when they are included, 0 when the PNG can only be checked
// another way (a test's own decoder, or the library's readers).
#pragma once

#if __has_include(<opencv2/imgcodecs.hpp>)
#include "core/opencv.h"
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wdeprecated-enum-enum-conversion"
#include <opencv2/imgcodecs.hpp>
#pragma GCC diagnostic pop
#define DRRLAB_TEST_HAVE_OPENCV 1
#else
#define DRRLAB_TEST_HAVE_OPENCV 0
#endif
