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
  # finish with exit 0 and write a summary.json that parses. A bad data folder, weights file, YCB
  # folder or target must give a clear error and its exit status (cmake/expect_run.cmake checks
  # both). Without the data folder (Panda URDF) the demo exits 77: the runs that need it are then
  # reported as skipped.
  function(pilekit_cli_test name target rc regex)
    string(JOIN " " args ${ARGN})
    add_test(NAME ${name} COMMAND ${CMAKE_COMMAND} -DPROG=$<TARGET_FILE:${target}> "-DARGS=${args}"
             -DRC=${rc} "-DREGEX=${regex}" -P ${PROJECT_SOURCE_DIR}/cmake/expect_run.cmake)
  endfunction()
  function(pilekit_pick_test name rc regex json)
    string(JOIN " " args ${ARGN})
    set(json_arg)
    if(json)
      set(json_arg -DJSON=${json})
    endif()
    add_test(NAME ${name} COMMAND ${CMAKE_COMMAND} -DPROG=$<TARGET_FILE:pilekit_pick_demo>
             "-DARGS=${args}" -DRC=${rc} "-DREGEX=${regex}" -DSKIP_RC=77 ${json_arg}
             -P ${PROJECT_SOURCE_DIR}/cmake/expect_run.cmake)
    set_tests_properties(${name} PROPERTIES SKIP_REGULAR_EXPRESSION "pilekit-test-skipped")
  endfunction()
  set(pick_dir ${CMAKE_CURRENT_BINARY_DIR})
  pilekit_pick_test(pick_demo_smoke 0 "wrote [^\n]*summary\\.json" ${pick_dir}/pick_smoke/summary.json
                    --piles 1 --objects 5 --seed 3 --out ${pick_dir}/pick_smoke)
  pilekit_pick_test(pick_demo_qnet_random_smoke 0 "qnet +[0-9]+/1"
                    ${pick_dir}/pick_qnet_smoke/summary.json
                    --piles 1 --objects 5 --seed 3 --qnet-random 1 --out ${pick_dir}/pick_qnet_smoke)
  pilekit_pick_test(pick_demo_missing_weights 1 "error: Q-network weights .* not found" ""
                    --qnet-weights /nonexistent.safetensors --out ${pick_dir}/pick_bad)
  file(WRITE ${CMAKE_CURRENT_BINARY_DIR}/corrupt.safetensors "not a safetensors file\n")
  pilekit_pick_test(pick_demo_corrupt_weights 1
                    "error: pilekit: [A-Za-z]+: safetensors: [^\n]*corrupt\\.safetensors" ""
                    --qnet-weights ${pick_dir}/corrupt.safetensors --out ${pick_dir}/pick_bad)
  # (these three fail before the data folder is needed, or are about it: no skip)
  pilekit_cli_test(pick_demo_bad_data pilekit_pick_demo 77 "error: Panda URDF not found"
                   --data /nonexistent --out ${pick_dir}/pick_bad)
  pilekit_cli_test(pick_demo_unknown_target pilekit_pick_demo 2
                   "is not a class of the object set; classes: "
                   --target no_such_class --out ${pick_dir}/pick_bad_target)
  pilekit_cli_test(pick_demo_bad_ycb pilekit_pick_demo 1 "error: YCB folder .* does not exist"
                   --ycb /nonexistent --out ${pick_dir}/pick_bad)
  # The simulated world itself: ray hits, kinematic bodies pushing objects, suction.
  find_package(GTest REQUIRED)
  include(GoogleTest)
  add_executable(pilekit_sim_tests sim/test_world.cpp)
  target_link_libraries(pilekit_sim_tests PRIVATE pilekit_sim GTest::gtest GTest::gtest_main)
  gtest_discover_tests(pilekit_sim_tests DISCOVERY_TIMEOUT 60)
  add_test(NAME sim_views_smoke COMMAND pilekit_sim_views --objects 4 --out ${CMAKE_CURRENT_BINARY_DIR}/sim_smoke)
endif()

# Fuse a 7-Scenes-layout folder into a TSDF: binary PLY mesh + JSON timings.
add_executable(fuse_frames fuse_frames.cpp)
target_link_libraries(fuse_frames PRIVATE pilekit_testsupport OpenCVLite::OpenCVLite)
target_include_directories(fuse_frames PRIVATE ${PROJECT_SOURCE_DIR})
if(PILEKIT_BUILD_TESTS)
  # Command lines: a bad one is exit status 2 with a message naming the option, --help prints the
  # usage with status 0, an output folder that cannot be created is status 1 (the status and the
  # output both checked, cmake/expect_run.cmake).
  pilekit_cli_test(fuse_frames_bad_number fuse_frames 2
                   "--max-frames must be an integer in 1\\.\\.1000000, not 'abc'" --max-frames abc)
  pilekit_cli_test(fuse_frames_missing_value fuse_frames 2 "--max-frames needs a value" --max-frames)
  pilekit_cli_test(fuse_frames_option_as_value fuse_frames 2 "--out needs a value" --out --help)
  pilekit_cli_test(fuse_frames_stray_argument fuse_frames 2 "unexpected argument 'extra'"
                   --max-frames 1 extra)
  pilekit_cli_test(fuse_frames_help fuse_frames 0 "^usage: fuse_frames" --help)
  pilekit_cli_test(fuse_frames_bad_occ_voxel fuse_frames 2
                   "--occ-voxel must be a number in \\[0, 1\\], not '-1'" --occ-voxel -1)
  pilekit_cli_test(fuse_frames_tiny_occ_voxel fuse_frames 2
                   "--occ-voxel must be 0 \\(no map\\) or in" --occ-voxel 1e-6)
  pilekit_cli_test(fuse_frames_block_stride_range fuse_frames 2
                   "--block-stride must be an integer in 1\\.\\.16, not '17'" --block-stride 17)
  pilekit_cli_test(fuse_frames_trunc_too_wide fuse_frames 2 "--trunc 5 is more than 1024 voxels"
                   --voxel 0.001 --trunc 5)
  pilekit_cli_test(fuse_frames_out_is_a_folder fuse_frames 2 "--out is a file prefix" --out .)
  pilekit_cli_test(fuse_frames_bad_out fuse_frames 1 "cannot create /dev/null/x"
                   --in /nonexistent --out /dev/null/x/fuse)
  pilekit_cli_test(pilekit_demo_unknown_option pilekit_demo 2 "unknown option --bogus" --bogus)
  pilekit_cli_test(pick_demo_trailing_characters pilekit_pick_demo 2
                   "--piles must be an integer in 1\\.\\.1000, not '2x'" --piles 2x)
  pilekit_cli_test(pick_demo_bad_noise pilekit_pick_demo 2
                   "--noise must be a number in \\[0, 0\\.05\\], not 'nan'" --noise nan)
  pilekit_cli_test(pick_demo_noise_underflow pilekit_pick_demo 2 "--noise must be a number"
                   --noise 1e-400)
  pilekit_cli_test(sim_views_bad_number pilekit_sim_views 2
                   "--objects must be an integer in 1\\.\\.20, not 'abc'" --objects abc)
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
    set_tests_properties(icc_eval_short PROPERTIES SKIP_RETURN_CODE 77)
    pilekit_cli_test(icc_eval_bad_data pilekit_icc_eval 1 "YCB meshes not found in /nonexistent"
                     --data /nonexistent)
    pilekit_cli_test(icc_eval_no_scenes pilekit_icc_eval 2
                     "--scenes must be an integer in 1\\.\\.100000, not '0'" --scenes 0)
    pilekit_cli_test(icc_eval_unknown_option pilekit_icc_eval 2 "unknown option --bogus" --bogus)
  endif()
else()
  message(STATUS "pilekit: Bullet not found, pilekit_icc_eval is not built")
endif()
