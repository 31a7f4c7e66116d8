find_package(GTest REQUIRED)
include(GoogleTest)

file(GLOB PILEKIT_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/test_*.cpp)
add_executable(pilekit_tests ${PILEKIT_TEST_SOURCES})
target_link_libraries(pilekit_tests PRIVATE pilekit_testsupport pilekit_kdl_peer GTest::gtest GTest::gtest_main TBB::tbb hwy::hwy)
target_include_directories(pilekit_tests PRIVATE ${PROJECT_SOURCE_DIR})
target_compile_options(pilekit_tests PRIVATE -ffp-contract=off)
gtest_discover_tests(pilekit_tests DISCOVERY_TIMEOUT 60
  PROPERTIES ENVIRONMENT "PILEKIT_DATA=$ENV{PILEKIT_DATA}")

# Comparisons against heavy peers (LibTorch, Open3D, OctoMap): a separate binary so the
# sanitizer builds (which build only pilekit_tests) need not link uninstrumented peers.
file(GLOB PILEKIT_PEER_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/peers/test_*.cpp)
if(PILEKIT_PEER_TEST_SOURCES)
  add_executable(pilekit_peer_tests ${PILEKIT_PEER_TEST_SOURCES})
  target_link_libraries(pilekit_peer_tests PRIVATE pilekit_testsupport pilekit_torch_peer
    pilekit_open3d_peer pilekit_octomap_peer GTest::gtest GTest::gtest_main TBB::tbb)
  target_include_directories(pilekit_peer_tests PRIVATE ${PROJECT_SOURCE_DIR})
  target_compile_options(pilekit_peer_tests PRIVATE -ffp-contract=off)
  gtest_discover_tests(pilekit_peer_tests DISCOVERY_TIMEOUT 120
    PROPERTIES ENVIRONMENT "PILEKIT_DATA=$ENV{PILEKIT_DATA}")
endif()

# Each public header must compile on its own, with no CUDA include path (the public API never
# includes CUDA headers).
file(GLOB PILEKIT_PUBLIC_HEADERS ${PROJECT_SOURCE_DIR}/api/include/pilekit/*.hpp)
set(header_sources "")
foreach(h ${PILEKIT_PUBLIC_HEADERS})
  get_filename_component(name ${h} NAME_WE)
  set(src ${CMAKE_CURRENT_BINARY_DIR}/header_check/${name}.cpp)
  file(WRITE ${src} "#include \"pilekit/${name}.hpp\"\n#include \"pilekit/${name}.hpp\"\n#ifdef __CUDACC__\n#error public header pulled in CUDA\n#endif\n#ifdef CUDART_VERSION\n#error public header included the CUDA runtime\n#endif\n")
  list(APPEND header_sources ${src})
endforeach()
add_library(pilekit_header_check OBJECT ${header_sources})
target_include_directories(pilekit_header_check PRIVATE ${PROJECT_SOURCE_DIR}/api/include ${PROJECT_BINARY_DIR}/api/include)
target_link_libraries(pilekit_header_check PRIVATE Eigen3::Eigen)
add_test(NAME public_headers_self_contained
  COMMAND ${CMAKE_COMMAND} --build ${PROJECT_BINARY_DIR} --target pilekit_header_check)

# A downstream project built against the installed tree with find_package(pilekit CONFIG) and
# pkg-config, then run.
add_test(NAME downstream_find_package
  COMMAND ${CMAKE_COMMAND} -DBUILD_DIR=${PROJECT_BINARY_DIR} -DSOURCE_DIR=${CMAKE_CURRENT_SOURCE_DIR}/downstream
          -DWORK_DIR=${CMAKE_CURRENT_BINARY_DIR}/downstream_work -DCXX=${CMAKE_CXX_COMPILER}
          -P ${CMAKE_CURRENT_SOURCE_DIR}/downstream/run.cmake)
set_tests_properties(downstream_find_package PROPERTIES TIMEOUT 600)
