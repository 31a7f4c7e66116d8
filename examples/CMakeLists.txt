add_executable(pilekit_demo heightmap_demo.cpp)
target_link_libraries(pilekit_demo PRIVATE pilekit_testsupport OpenCVLite::OpenCVLite)
target_include_directories(pilekit_demo PRIVATE ${PROJECT_SOURCE_DIR})

# The simulated world of the reference pick pipeline: Bullet physics, Embree rendering, meshes.
find_package(Bullet REQUIRED)
find_package(embree 3 REQUIRED)
add_library(pilekit_sim STATIC sim/mesh.cpp sim/world.cpp sim/renderer.cpp)
target_include_directories(pilekit_sim PUBLIC ${PROJECT_SOURCE_DIR})
target_include_directories(pilekit_sim SYSTEM PUBLIC ${BULLET_INCLUDE_DIRS})
target_link_libraries(pilekit_sim PUBLIC pilekit::pilekit ${BULLET_LIBRARIES} embree assimp::assimp TBB::tbb)

add_executable(pilekit_sim_views sim_views.cpp)
target_link_libraries(pilekit_sim_views PRIVATE pilekit_sim OpenCVLite::OpenCVLite)
