// drrlab: the OpenCV headers the project uses (PNG I/O and drawing), in one place.
//
// OpenCV 4.6's inline headers mix enum types, which C++20 deprecates; the warning is about
// OpenCV's code, not ours, so it is silenced here and only here.
#pragma once

#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wdeprecated-enum-enum-conversion"
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#pragma GCC diagnostic pop
