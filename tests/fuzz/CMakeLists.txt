# libFuzzer targets (clang only): built with -fsanitize=fuzzer on top of the build's sanitizers.
foreach(name urdf_chain heightmap_args volume_load safetensors)
  add_executable(fuzz_${name} fuzz_${name}.cpp)
  target_link_libraries(fuzz_${name} PRIVATE pilekit::pilekit)
  target_compile_options(fuzz_${name} PRIVATE -fsanitize=fuzzer)
  target_link_options(fuzz_${name} PRIVATE -fsanitize=fuzzer)
endforeach()
