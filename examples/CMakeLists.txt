add_executable(pilekit_demo heightmap_demo.cpp)
target_link_libraries(pilekit_demo PRIVATE pilekit_testsupport OpenCVLite::OpenCVLite)
target_include_directories(pilekit_demo PRIVATE ${PROJECT_SOURCE_DIR})

add_executable(fuse_frames fuse_frames.cpp)
target_link_libraries(fuse_frames PRIVATE pilekit_testsupport OpenCVLite::OpenCVLite)
target_include_directories(fuse_frames PRIVATE ${PROJECT_SOURCE_DIR})
