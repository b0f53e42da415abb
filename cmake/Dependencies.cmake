# All dependencies are Debian 12 packages (cmake/install-deps.sh; README, "What is written by hand, and why").
find_package(Eigen3 3.4 REQUIRED CONFIG)
find_package(TBB 2021 REQUIRED CONFIG)
find_package(OpenEXR 3.1 REQUIRED CONFIG)
find_package(OpenCV 4.5 REQUIRED COMPONENTS core imgproc imgcodecs calib3d features2d)
find_package(nlohmann_json 3.10 REQUIRED CONFIG)
find_package(CLI11 2.1 REQUIRED CONFIG)
find_package(ZLIB REQUIRED)
find_package(PNG REQUIRED)
# The registration optimizers (src/registration/optimizer.cpp): Ceres for BFGS, L-BFGS (Wolfe line
# searches) and Levenberg-Marquardt, NLopt for Nelder-Mead.
find_package(Ceres 2.1 REQUIRED CONFIG)
find_package(NLopt 2.7 REQUIRED CONFIG)
if(DRRLAB_BUILD_TESTS)
  find_package(GTest 1.12 REQUIRED CONFIG)
endif()
if(DRRLAB_WITH_EMBREE)
  find_package(embree 3 REQUIRED CONFIG)
endif()
