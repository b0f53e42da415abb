// drrlab: the OpenCV headers the project uses (drawing the benches' plots), in one place. PNG files
// are encoded by libpng (core/png.h), not imgcodecs (see there why).
//
// OpenCV 4.6's inline headers mix enum types, which C++20 deprecates; the warning is about
// OpenCV's code, not ours, so it is silenced here and only here.
#pragma once

#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wdeprecated-enum-enum-conversion"
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>
#pragma GCC diagnostic pop
