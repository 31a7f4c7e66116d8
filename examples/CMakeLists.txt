add_executable(pilekit_demo heightmap_demo.cpp)
target_link_libraries(pilekit_demo PRIVATE pilekit_testsupport OpenCVLite::OpenCVLite)
target_include_directories(pilekit_demo PRIVATE ${PROJECT_SOURCE_DIR})

# The simulated world of the reference pick pipeline: Bullet physics, Embree rendering, meshes.
find_package(Bullet REQUIRED)
find_package(embree 3 REQUIRED)
add_library(pilekit_sim STATIC sim/mesh.cpp sim/world.cpp sim/renderer.cpp sim/frame_io.cpp)
target_include_directories(pilekit_sim PUBLIC ${PROJECT_SOURCE_DIR})
target_include_directories(pilekit_sim SYSTEM PUBLIC ${BULLET_INCLUDE_DIRS})
target_link_libraries(pilekit_sim PUBLIC pilekit::pilekit ${BULLET_LIBRARIES} embree assimp::assimp TBB::tbb
  OpenCVLite::OpenCVLite)

add_executable(pilekit_sim_views sim_views.cpp)
target_link_libraries(pilekit_sim_views PRIVATE pilekit_sim OpenCVLite::OpenCVLite)

# Planning for the pick pipeline: OMPL RRT-Connect with FCL validity checks.
find_package(ompl REQUIRED)
find_package(fcl REQUIRED)
add_library(pilekit_pick STATIC pick/planner.cpp)
target_include_directories(pilekit_pick SYSTEM PUBLIC ${OMPL_INCLUDE_DIRS})
target_link_libraries(pilekit_pick PUBLIC pilekit_sim ${OMPL_LIBRARIES} fcl)

find_package(nlohmann_json 3 REQUIRED)
add_executable(pilekit_pick_demo pick_demo.cpp)
target_link_libraries(pilekit_pick_demo PRIVATE pilekit_pick pilekit_testsupport OpenCVLite::OpenCVLite nlohmann_json::nlohmann_json TBB::tbb)

if(PILEKIT_BUILD_TESTS)
  # Smoke runs: one small pile through the whole pipeline, and the sensing front end; each must
  # finish and write its outputs. A bad data folder must give a clear error and a non-zero exit.
  add_test(NAME pick_demo_smoke COMMAND pilekit_pick_demo --piles 1 --objects 5 --seed 3
           --out ${CMAKE_CURRENT_BINARY_DIR}/pick_smoke)
  add_test(NAME pick_demo_qnet_random_smoke COMMAND pilekit_pick_demo --piles 1 --objects 5 --seed 3
           --qnet-random 1 --out ${CMAKE_CURRENT_BINARY_DIR}/pick_qnet_smoke)
  set_tests_properties(pick_demo_qnet_random_smoke PROPERTIES PASS_REGULAR_EXPRESSION "qnet +[0-9]+/1")
  add_test(NAME pick_demo_missing_weights COMMAND pilekit_pick_demo --qnet-weights /nonexistent.safetensors
           --out ${CMAKE_CURRENT_BINARY_DIR}/pick_bad)
  set_tests_properties(pick_demo_missing_weights PROPERTIES PASS_REGULAR_EXPRESSION "error: Q-network weights .* not found")
  file(WRITE ${CMAKE_CURRENT_BINARY_DIR}/corrupt.safetensors "not a safetensors file\n")
  add_test(NAME pick_demo_corrupt_weights COMMAND pilekit_pick_demo
           --qnet-weights ${CMAKE_CURRENT_BINARY_DIR}/corrupt.safetensors --out ${CMAKE_CURRENT_BINARY_DIR}/pick_bad)
  set_tests_properties(pick_demo_corrupt_weights PROPERTIES
                       PASS_REGULAR_EXPRESSION "^error: pilekit: [A-Za-z]+: safetensors: [^\n]*corrupt.safetensors")
  # Without the data folder (Panda URDF) the demo exits 77: these four are then skipped.
  set_tests_properties(pick_demo_smoke pick_demo_qnet_random_smoke pick_demo_missing_weights
                       pick_demo_corrupt_weights PROPERTIES SKIP_RETURN_CODE 77)
  # The simulated world itself: ray hits, kinematic bodies pushing objects, suction.
  find_package(GTest REQUIRED)
  include(GoogleTest)
  add_executable(pilekit_sim_tests sim/test_world.cpp)
  target_link_libraries(pilekit_sim_tests PRIVATE pilekit_sim GTest::gtest GTest::gtest_main)
  gtest_discover_tests(pilekit_sim_tests DISCOVERY_TIMEOUT 60)
  add_test(NAME sim_views_smoke COMMAND pilekit_sim_views --objects 4 --out ${CMAKE_CURRENT_BINARY_DIR}/sim_smoke)
  add_test(NAME pick_demo_bad_data COMMAND pilekit_pick_demo --data /nonexistent --out ${CMAKE_CURRENT_BINARY_DIR}/pick_bad)
  set_tests_properties(pick_demo_bad_data PROPERTIES PASS_REGULAR_EXPRESSION "error: Panda URDF not found")
  add_test(NAME pick_demo_unknown_target COMMAND pilekit_pick_demo --target no_such_class --out ${CMAKE_CURRENT_BINARY_DIR}/pick_bad)
  set_tests_properties(pick_demo_unknown_target PROPERTIES PASS_REGULAR_EXPRESSION "is not a class of the object set; classes: ")
  add_test(NAME pick_demo_bad_ycb COMMAND pilekit_pick_demo --ycb /nonexistent --out ${CMAKE_CURRENT_BINARY_DIR}/pick_bad)
  set_tests_properties(pick_demo_bad_ycb PROPERTIES PASS_REGULAR_EXPRESSION "error: YCB folder .* does not exist")
endif()

# Fuse a 7-Scenes-layout folder into a TSDF: binary PLY mesh + JSON timings.
add_executable(fuse_frames fuse_frames.cpp)
target_link_libraries(fuse_frames PRIVATE pilekit_testsupport OpenCVLite::OpenCVLite)
target_include_directories(fuse_frames PRIVATE ${PROJECT_SOURCE_DIR})
if(PILEKIT_BUILD_TESTS)
  # Command lines: a bad one is exit status 2 with a message naming the option (the message only
  # appears on that path), --help prints the usage; an output that cannot be created is an error.
  add_test(NAME fuse_frames_bad_number COMMAND fuse_frames --max-frames abc)
  set_tests_properties(fuse_frames_bad_number PROPERTIES
                       PASS_REGULAR_EXPRESSION "--max-frames must be an integer in 1\\.\\.1000000, not 'abc'")
  add_test(NAME fuse_frames_missing_value COMMAND fuse_frames --max-frames)
  set_tests_properties(fuse_frames_missing_value PROPERTIES PASS_REGULAR_EXPRESSION "--max-frames needs a value")
  add_test(NAME fuse_frames_stray_argument COMMAND fuse_frames --max-frames 1 extra)
  set_tests_properties(fuse_frames_stray_argument PROPERTIES PASS_REGULAR_EXPRESSION "unexpected argument 'extra'")
  add_test(NAME fuse_frames_help COMMAND fuse_frames --help)
  set_tests_properties(fuse_frames_help PROPERTIES PASS_REGULAR_EXPRESSION "^usage: fuse_frames")
  add_test(NAME fuse_frames_bad_out COMMAND fuse_frames --in /nonexistent --out /dev/null/x/fuse)
  set_tests_properties(fuse_frames_bad_out PROPERTIES PASS_REGULAR_EXPRESSION "cannot create /dev/null/x")
  add_test(NAME pilekit_demo_unknown_option COMMAND pilekit_demo --bogus)
  set_tests_properties(pilekit_demo_unknown_option PROPERTIES PASS_REGULAR_EXPRESSION "unknown option --bogus")
  add_test(NAME pick_demo_trailing_characters COMMAND pilekit_pick_demo --piles 2x)
  set_tests_properties(pick_demo_trailing_characters PROPERTIES PASS_REGULAR_EXPRESSION "--piles must be an integer in 1\\.\\.1000, not '2x'")
  add_test(NAME pick_demo_bad_noise COMMAND pilekit_pick_demo --noise nan)
  set_tests_properties(pick_demo_bad_noise PROPERTIES PASS_REGULAR_EXPRESSION "--noise must be a number in \\[0, 0\\.05\\]")
  add_test(NAME sim_views_bad_number COMMAND pilekit_sim_views --objects abc)
  set_tests_properties(sim_views_bad_number PROPERTIES PASS_REGULAR_EXPRESSION "--objects must be an integer in 1\\.\\.20")
endif()
# ICC evaluation on Bullet-settled YCB piles (needs libbullet-dev).
find_package(Bullet QUIET)
if(BULLET_FOUND)
  add_executable(pilekit_icc_eval icc_eval.cpp)
  target_link_libraries(pilekit_icc_eval PRIVATE pilekit_testsupport ${BULLET_LIBRARIES})
  target_include_directories(pilekit_icc_eval SYSTEM PRIVATE ${BULLET_INCLUDE_DIRS})
  target_include_directories(pilekit_icc_eval PRIVATE ${PROJECT_SOURCE_DIR})
  if(PILEKIT_BUILD_TESTS)
    add_test(NAME icc_eval_short COMMAND pilekit_icc_eval --scenes 1)
    add_test(NAME icc_eval_no_scenes COMMAND pilekit_icc_eval --scenes 0)
    set_tests_properties(icc_eval_no_scenes PROPERTIES PASS_REGULAR_EXPRESSION "--scenes must be an integer in 1\\.\\.100000, not '0'")
    add_test(NAME icc_eval_unknown_option COMMAND pilekit_icc_eval --bogus)
    set_tests_properties(icc_eval_unknown_option PROPERTIES PASS_REGULAR_EXPRESSION "unknown option --bogus")
  endif()
else()
  message(STATUS "pilekit: Bullet not found, pilekit_icc_eval is not built")
endif()
