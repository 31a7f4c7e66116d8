# libFuzzer targets (clang only): built with -fsanitize=fuzzer on top of the build's sanitizers.
set(PILEKIT_FUZZ_TARGETS urdf_chain heightmap_args volume_load occupancy_load safetensors mesh_load
    kinematics_args fusion_args collision_args)
# The network fuzzer builds its random-weight models with the test reference's helpers, which
# exist when tests, bench or examples are configured.
if(TARGET pilekit_testsupport)
  list(APPEND PILEKIT_FUZZ_TARGETS network_args)
endif()
foreach(name ${PILEKIT_FUZZ_TARGETS})
  add_executable(fuzz_${name} fuzz_${name}.cpp)
  target_link_libraries(fuzz_${name} PRIVATE pilekit::pilekit)
  target_include_directories(fuzz_${name} PRIVATE ${PROJECT_SOURCE_DIR}/tests)
  target_compile_options(fuzz_${name} PRIVATE -fsanitize=fuzzer)
  target_link_options(fuzz_${name} PRIVATE -fsanitize=fuzzer)
endforeach()
if(TARGET fuzz_network_args)
  target_link_libraries(fuzz_network_args PRIVATE pilekit_testsupport)
endif()
# The mesh fuzzer reads the mesh's extent with assimp itself (to bound the lattice per input).
target_link_libraries(fuzz_mesh_load PRIVATE assimp::assimp)
