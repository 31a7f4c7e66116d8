cmake_minimum_required(VERSION 3.25)
project(pilekit VERSION 0.1.0 LANGUAGES CXX
        DESCRIPTION "Compute kernels for robots that manipulate objects in clutter")

set(PILEKIT_WITH_CUDA "AUTO" CACHE STRING "Build the CUDA backend: AUTO (when nvcc is found), ON, OFF")
set_property(CACHE PILEKIT_WITH_CUDA PROPERTY STRINGS AUTO ON OFF)
option(PILEKIT_BUILD_TESTS "Build the GoogleTest suite" ON)
option(PILEKIT_BUILD_BENCH "Build the Google Benchmark suite" ON)
option(PILEKIT_BUILD_EXAMPLES "Build the examples" ON)
option(PILEKIT_BUILD_FUZZ "Build the libFuzzer targets (clang)" OFF)
option(BUILD_SHARED_LIBS "Build pilekit as a shared library" ON)
if(NOT BUILD_SHARED_LIBS)
  # (found by a review: a static library's export names its private dependencies, which
  # pilekitConfig.cmake does not look up)
  message(WARNING "pilekit: a static build works inside this build tree; its installed CMake "
                  "package and pkg-config file do not list the private dependencies (oneTBB, "
                  "Highway, CHOLMOD, FCL, assimp, ...), so downstream projects must link them "
                  "themselves")
endif()
set(PILEKIT_SANITIZE "" CACHE STRING "Sanitizers for every target, e.g. address,undefined or thread (clang or gcc)")
if(PILEKIT_SANITIZE)
  add_compile_options(-fsanitize=${PILEKIT_SANITIZE} -fno-omit-frame-pointer -fno-sanitize-recover=undefined)
  add_link_options(-fsanitize=${PILEKIT_SANITIZE})
  if(PILEKIT_SANITIZE MATCHES "thread")
    add_compile_definitions(PILEKIT_STD_THREADS=1)  # see backends/cpu/parallel_for.hpp
  endif()
endif()

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()
list(APPEND CMAKE_MODULE_PATH "${CMAKE_CURRENT_SOURCE_DIR}/cmake")

# ---- CUDA detection -------------------------------------------------------------------------
# AUTO / ON / OFF in any case, and CMake's boolean spellings; anything else is an error (only
# upper-case ON and OFF were recognised before, so -DPILEKIT_WITH_CUDA=off built CUDA; found by
# a review).
string(TOUPPER "${PILEKIT_WITH_CUDA}" pilekit_cuda_mode)
if(pilekit_cuda_mode STREQUAL "")
  set(pilekit_cuda_mode AUTO)
elseif(pilekit_cuda_mode MATCHES "^(ON|YES|Y|TRUE|1)$")
  set(pilekit_cuda_mode ON)
elseif(pilekit_cuda_mode MATCHES "^(OFF|NO|N|FALSE|0)$")
  set(pilekit_cuda_mode OFF)
elseif(NOT pilekit_cuda_mode STREQUAL "AUTO")
  message(FATAL_ERROR "PILEKIT_WITH_CUDA must be AUTO, ON or OFF, not '${PILEKIT_WITH_CUDA}'")
endif()
set(PILEKIT_HAS_CUDA OFF)
if(NOT pilekit_cuda_mode STREQUAL "OFF")
  if(NOT CMAKE_CUDA_COMPILER AND EXISTS /usr/local/cuda/bin/nvcc)
    set(CMAKE_CUDA_COMPILER /usr/local/cuda/bin/nvcc)
  endif()
  include(CheckLanguage)
  check_language(CUDA)
  if(CMAKE_CUDA_COMPILER)
    if(NOT DEFINED CMAKE_CUDA_ARCHITECTURES)
      set(CMAKE_CUDA_ARCHITECTURES 80 90)   # A100 and H100
    endif()
    enable_language(CUDA)
    set(CMAKE_CUDA_STANDARD 17)
    set(CMAKE_CUDA_STANDARD_REQUIRED ON)
    find_package(CUDAToolkit REQUIRED)
    set(PILEKIT_HAS_CUDA ON)
  elseif(pilekit_cuda_mode STREQUAL "ON")
    message(FATAL_ERROR "PILEKIT_WITH_CUDA=ON but no CUDA compiler was found")
  endif()
endif()
message(STATUS "pilekit: CUDA backend ${PILEKIT_HAS_CUDA}")

# ---- dependencies (Debian 12 packages, see deps/debian-packages.txt) -------------------------
find_package(Eigen3 3.3 REQUIRED NO_MODULE)
find_package(TBB REQUIRED)
find_package(hwy REQUIRED)
find_package(CHOLMOD REQUIRED)   # cmake/FindCHOLMOD.cmake (SuiteSparse 5 ships no CMake config)
find_package(urdfdom REQUIRED)   # URDF -> kinematic chains
find_package(fcl REQUIRED)       # collision checks of IK solutions
find_package(assimp REQUIRED)    # collision meshes (STL) named by the URDF
find_package(nlohmann_json 3 REQUIRED)  # safetensors headers (issue 6)
find_package(BLAS REQUIRED)      # sgemm for network layers; libblas.so.3 resolves to OpenBLAS (issue 6)

include(GNUInstallDirs)
include(CMakePackageConfigHelpers)

# Bit-exact agreement between the SIMD, threaded, scalar-reference and CUDA paths needs every
# float operation rounded separately: no FMA contraction, no fast-math, anywhere we build.
# --expt-relaxed-constexpr: the public headers the .cu files include bring in Eigen, whose
# host-device helpers call constexpr host functions (nvcc warning #20015-D without the flag;
# Eigen's CUDA support expects it).
set(PILEKIT_FP_FLAGS $<$<COMPILE_LANGUAGE:CXX>:-ffp-contract=off>
  $<$<COMPILE_LANGUAGE:CUDA>:--fmad=false --extended-lambda --expt-relaxed-constexpr
  -Xcompiler=-ffp-contract=off>)

# ---- the library ----------------------------------------------------------------------------
file(GLOB PILEKIT_API_SOURCES CONFIGURE_DEPENDS api/src/*.cpp)
file(GLOB PILEKIT_CPU_SOURCES CONFIGURE_DEPENDS backends/cpu/*.cpp)
add_library(pilekit ${PILEKIT_API_SOURCES} ${PILEKIT_CPU_SOURCES})
add_library(pilekit::pilekit ALIAS pilekit)
if(PILEKIT_HAS_CUDA)
  file(GLOB PILEKIT_CUDA_SOURCES CONFIGURE_DEPENDS backends/cuda/*.cu)
  target_sources(pilekit PRIVATE ${PILEKIT_CUDA_SOURCES})
  target_compile_definitions(pilekit PRIVATE PILEKIT_HAS_CUDA=1)
  # The oldest compute capability the build has kernels for (Device::is_available() is false on
  # older devices); 0 where the list names none (native, all: left to the runtime).
  set(_pk_min_cc 1000)
  foreach(_pk_arch IN LISTS CMAKE_CUDA_ARCHITECTURES)
    string(REGEX MATCH "^[0-9]+" _pk_n "${_pk_arch}")
    if(_pk_n AND _pk_n LESS _pk_min_cc)
      set(_pk_min_cc ${_pk_n})
    endif()
  endforeach()
  if(_pk_min_cc EQUAL 1000)
    set(_pk_min_cc 0)
  endif()
  target_compile_definitions(pilekit PRIVATE PILEKIT_CUDA_MIN_CC=${_pk_min_cc})
  target_link_libraries(pilekit PRIVATE CUDA::cudart_static CUDA::cublas)  # cuBLAS: scorer MLP (issue 6)
  set_target_properties(pilekit PROPERTIES CUDA_SEPARABLE_COMPILATION OFF)
endif()
target_include_directories(pilekit
  PUBLIC
    $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/api/include>
    $<BUILD_INTERFACE:${CMAKE_CURRENT_BINARY_DIR}/api/include>
    $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>
  PRIVATE
    ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(pilekit
  PUBLIC Eigen3::Eigen
  PRIVATE TBB::tbb hwy::hwy hwy::hwy_contrib CHOLMOD::CHOLMOD ${urdfdom_LIBRARIES} fcl assimp::assimp
          nlohmann_json::nlohmann_json ${BLAS_LIBRARIES})
target_include_directories(pilekit SYSTEM PRIVATE ${urdfdom_INCLUDE_DIRS})
target_compile_options(pilekit PRIVATE ${PILEKIT_FP_FLAGS}
  $<$<COMPILE_LANGUAGE:CXX>:-Wall -Wextra -Wno-unused-parameter>)
# Highway targets that have no operator overloads (SVE, RVV) are left out: kernels/ math is
# written with operators so that the same template serves float and SIMD lanes.
# OctoMap (optional, PRIVATE): OccupancyMap::save_octomap_bt writes .bt files through it.
find_package(octomap QUIET)
if(octomap_FOUND)
  target_link_libraries(pilekit PRIVATE ${OCTOMAP_LIBRARIES})
  target_include_directories(pilekit SYSTEM PRIVATE ${OCTOMAP_INCLUDE_DIRS})
  target_compile_definitions(pilekit PRIVATE PILEKIT_WITH_OCTOMAP=1)
  message(STATUS "pilekit: OctoMap found, .bt export enabled (${octomap_VERSION})")
else()
  message(STATUS "pilekit: OctoMap not found, OccupancyMap::save_octomap_bt throws kUnsupported")
endif()
# Sanitizer builds compile Highway code for AVX2 (plus the emulated baseline Highway always
# builds) instead of every x86 target: they check memory and races in the same loops, tails
# included, in a fraction of the build time; the normal build tests every dispatched target.
# (Baseline-only was tried: the emulated target ran the suite several times slower.)
option(PILEKIT_SIMD_FEW_TARGETS "Compile Highway kernels for AVX2 and the baseline only" OFF)
if(PILEKIT_SIMD_FEW_TARGETS)
  target_compile_definitions(pilekit PRIVATE
    "HWY_DISABLED_TARGETS=(HWY_SVE|HWY_SVE2|HWY_SVE_256|HWY_SVE2_128|HWY_RVV|HWY_AVX3|HWY_AVX3_DL|HWY_SSE4|HWY_SSSE3)")
else()
  target_compile_definitions(pilekit PRIVATE
    "HWY_DISABLED_TARGETS=(HWY_SVE|HWY_SVE2|HWY_SVE_256|HWY_SVE2_128|HWY_RVV)")
endif()
# Fuzz builds instrument the library for coverage too, so libFuzzer is guided inside pilekit and
# not only in the fuzz target's own file.
if(PILEKIT_BUILD_FUZZ AND CMAKE_CXX_COMPILER_ID MATCHES "Clang")
  target_compile_options(pilekit PRIVATE -fsanitize=fuzzer-no-link)
endif()
set_target_properties(pilekit PROPERTIES
  VERSION ${PROJECT_VERSION} SOVERSION ${PROJECT_VERSION_MAJOR}
  CXX_VISIBILITY_PRESET default)

configure_file(cmake/version.hpp.in ${CMAKE_CURRENT_BINARY_DIR}/api/include/pilekit/version.hpp @ONLY)

# ---- install + package files ----------------------------------------------------------------
install(TARGETS pilekit EXPORT pilekitTargets
  LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR}
  ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR}
  RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR}
  INCLUDES DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
install(DIRECTORY api/include/pilekit DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
install(FILES ${CMAKE_CURRENT_BINARY_DIR}/api/include/pilekit/version.hpp
        DESTINATION ${CMAKE_INSTALL_INCLUDEDIR}/pilekit)
install(EXPORT pilekitTargets NAMESPACE pilekit:: DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/pilekit)
configure_package_config_file(cmake/pilekitConfig.cmake.in
  ${CMAKE_CURRENT_BINARY_DIR}/pilekitConfig.cmake
  INSTALL_DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/pilekit)
write_basic_package_version_file(${CMAKE_CURRENT_BINARY_DIR}/pilekitConfigVersion.cmake
  COMPATIBILITY SameMinorVersion)
install(FILES ${CMAKE_CURRENT_BINARY_DIR}/pilekitConfig.cmake
              ${CMAKE_CURRENT_BINARY_DIR}/pilekitConfigVersion.cmake
        DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/pilekit)
# The .pc file finds its prefix from its own folder (${pcfiledir}), so `cmake --install --prefix P`
# gives a working file: CMAKE_INSTALL_PREFIX, filled in at configure time, left /usr/local in it
# (found by a review). Absolute install dirs are written as they are.
if(IS_ABSOLUTE "${CMAKE_INSTALL_LIBDIR}")
  set(PILEKIT_PC_PREFIX "${CMAKE_INSTALL_PREFIX}")
  set(PILEKIT_PC_LIBDIR "${CMAKE_INSTALL_LIBDIR}")
else()
  file(RELATIVE_PATH pilekit_pc_up "/p/${CMAKE_INSTALL_LIBDIR}/pkgconfig" "/p")
  string(REGEX REPLACE "/$" "" pilekit_pc_up "${pilekit_pc_up}")
  set(PILEKIT_PC_PREFIX "\${pcfiledir}/${pilekit_pc_up}")
  set(PILEKIT_PC_LIBDIR "\${prefix}/${CMAKE_INSTALL_LIBDIR}")
endif()
if(IS_ABSOLUTE "${CMAKE_INSTALL_INCLUDEDIR}")
  set(PILEKIT_PC_INCLUDEDIR "${CMAKE_INSTALL_INCLUDEDIR}")
else()
  set(PILEKIT_PC_INCLUDEDIR "\${prefix}/${CMAKE_INSTALL_INCLUDEDIR}")
endif()
configure_file(cmake/pilekit.pc.in ${CMAKE_CURRENT_BINARY_DIR}/pilekit.pc @ONLY)
install(FILES ${CMAKE_CURRENT_BINARY_DIR}/pilekit.pc DESTINATION ${CMAKE_INSTALL_LIBDIR}/pkgconfig)

# ---- tests, bench, examples -----------------------------------------------------------------
if(PILEKIT_BUILD_TESTS OR PILEKIT_BUILD_BENCH OR PILEKIT_BUILD_EXAMPLES)
  if(PILEKIT_BUILD_EXAMPLES)
    find_package(OpenCVLite REQUIRED)  # the examples' images (colour, PNG output)
  endif()
  # 16-bit depth PNGs in the test support: libpng directly, so the test and benchmark binaries
  # need no OpenCV (third_party_notes/libpng.md)
  find_package(PNG REQUIRED)
  # Shared helpers for tests, bench and examples: data loading (7-Scenes) and scalar references.
  add_library(pilekit_testsupport STATIC tests/support/data.cpp tests/reference/heightmap_reference.cpp
    tests/reference/tsdf_reference.cpp tests/reference/network_reference.cpp
    tests/reference/occupancy_reference.cpp tests/reference/collision_loss_reference.cpp)
  target_include_directories(pilekit_testsupport PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/tests
    PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
  target_link_libraries(pilekit_testsupport PUBLIC pilekit::pilekit PRIVATE PNG::PNG)
  target_compile_options(pilekit_testsupport PRIVATE -ffp-contract=off)
  target_compile_definitions(pilekit_testsupport PUBLIC
    PILEKIT_DEFAULT_DATA="${CMAKE_CURRENT_SOURCE_DIR}/../shared/data")
  # Orocos KDL + kdl_parser: the peer for forward/inverse kinematics in tests and bench.
  # (kdl_parser's CMake package drags in ROS 2's ament, so its header and library are found
  # directly.)
  find_package(orocos_kdl QUIET)
  find_path(KDL_PARSER_INCLUDE_DIR kdl_parser/kdl_parser.hpp)
  find_library(KDL_PARSER_LIBRARY kdl_parser)
  if(orocos_kdl_FOUND AND KDL_PARSER_INCLUDE_DIR AND KDL_PARSER_LIBRARY)
    add_library(pilekit_kdl_peer INTERFACE)
    target_link_libraries(pilekit_kdl_peer INTERFACE ${orocos_kdl_LIBRARIES} ${KDL_PARSER_LIBRARY})
    target_include_directories(pilekit_kdl_peer SYSTEM INTERFACE ${orocos_kdl_INCLUDE_DIRS} ${KDL_PARSER_INCLUDE_DIR})
    target_compile_definitions(pilekit_kdl_peer INTERFACE PILEKIT_HAVE_KDL=1)
    message(STATUS "pilekit: Orocos KDL peer found")
  else()
    add_library(pilekit_kdl_peer INTERFACE)
    message(STATUS "pilekit: Orocos KDL peer not found, KDL comparisons are skipped")
  endif()
  # Heavy peers (LibTorch, Open3D, OctoMap) are used only by tests/peers/ (the pilekit_peer_tests
  # binary, not part of the sanitizer runs: these libraries are not instrumented) and by bench/.
  # Each is an INTERFACE target defining PILEKIT_HAVE_<PEER> when found; code guards on it.
  find_package(Torch QUIET)
  add_library(pilekit_torch_peer INTERFACE)
  if(Torch_FOUND)
    target_link_libraries(pilekit_torch_peer INTERFACE ${TORCH_LIBRARIES})
    target_include_directories(pilekit_torch_peer SYSTEM INTERFACE ${TORCH_INCLUDE_DIRS})
    target_compile_definitions(pilekit_torch_peer INTERFACE PILEKIT_HAVE_TORCH=1)
    message(STATUS "pilekit: LibTorch peer found (${Torch_VERSION})")
  else()
    message(STATUS "pilekit: LibTorch peer not found, LibTorch comparisons are skipped")
  endif()
  find_package(Open3D QUIET)
  add_library(pilekit_open3d_peer INTERFACE)
  if(Open3D_FOUND)
    target_link_libraries(pilekit_open3d_peer INTERFACE Open3D::Open3D)
    target_compile_definitions(pilekit_open3d_peer INTERFACE PILEKIT_HAVE_OPEN3D=1)
    message(STATUS "pilekit: Open3D peer found (${Open3D_VERSION})")
  else()
    message(STATUS "pilekit: Open3D peer not found, Open3D comparisons are skipped")
  endif()
  find_package(octomap QUIET)
  add_library(pilekit_octomap_peer INTERFACE)
  if(octomap_FOUND)
    target_link_libraries(pilekit_octomap_peer INTERFACE ${OCTOMAP_LIBRARIES})
    target_include_directories(pilekit_octomap_peer SYSTEM INTERFACE ${OCTOMAP_INCLUDE_DIRS})
    target_compile_definitions(pilekit_octomap_peer INTERFACE PILEKIT_HAVE_OCTOMAP=1)
    message(STATUS "pilekit: OctoMap peer found (${octomap_VERSION})")
  else()
    message(STATUS "pilekit: OctoMap peer not found, OctoMap comparisons are skipped")
  endif()
endif()
if(PILEKIT_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()
if(PILEKIT_BUILD_FUZZ)
  add_subdirectory(tests/fuzz)
endif()
if(PILEKIT_BUILD_BENCH)
  add_subdirectory(bench)
endif()
if(PILEKIT_BUILD_EXAMPLES)
  add_subdirectory(examples)
endif()
