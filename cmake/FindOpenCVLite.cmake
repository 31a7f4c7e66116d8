# Finds OpenCV core + imgcodecs + imgproc from Debian's per-module -dev packages, which ship no
# OpenCVConfig.cmake (that comes only with the libopencv-dev meta package and its 45 packages).
# Defines OpenCVLite::OpenCVLite. Used by tests, bench and examples only, never by the library.
find_path(OpenCVLite_INCLUDE_DIR opencv2/core.hpp PATH_SUFFIXES opencv4)
find_library(OpenCVLite_core opencv_core)
find_library(OpenCVLite_imgcodecs opencv_imgcodecs)
find_library(OpenCVLite_imgproc opencv_imgproc)
include(FindPackageHandleStandardArgs)
find_package_handle_standard_args(OpenCVLite REQUIRED_VARS OpenCVLite_INCLUDE_DIR OpenCVLite_core
                                  OpenCVLite_imgcodecs OpenCVLite_imgproc)
if(OpenCVLite_FOUND AND NOT TARGET OpenCVLite::OpenCVLite)
  add_library(OpenCVLite::OpenCVLite INTERFACE IMPORTED)
  set_target_properties(OpenCVLite::OpenCVLite PROPERTIES
    INTERFACE_INCLUDE_DIRECTORIES "${OpenCVLite_INCLUDE_DIR}"
    INTERFACE_LINK_LIBRARIES "${OpenCVLite_imgcodecs};${OpenCVLite_imgproc};${OpenCVLite_core}")
endif()
mark_as_advanced(OpenCVLite_INCLUDE_DIR OpenCVLite_core OpenCVLite_imgcodecs OpenCVLite_imgproc)
