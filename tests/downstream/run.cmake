# Installs the built pilekit into a scratch prefix, then configures, builds and runs the
# downstream project against it (CMake config package), and checks the pkg-config file.
file(REMOVE_RECURSE ${WORK_DIR})
execute_process(COMMAND ${CMAKE_COMMAND} --install ${BUILD_DIR} --prefix ${WORK_DIR}/prefix
                RESULT_VARIABLE rc OUTPUT_QUIET)
if(rc)
  message(FATAL_ERROR "install failed: ${rc}")
endif()
foreach(f include/pilekit/pilekit.hpp include/pilekit/version.hpp)
  if(NOT EXISTS ${WORK_DIR}/prefix/${f})
    message(FATAL_ERROR "missing installed file ${f}")
  endif()
endforeach()
file(GLOB cfg ${WORK_DIR}/prefix/lib*/cmake/pilekit/pilekitConfigVersion.cmake)
file(GLOB pc ${WORK_DIR}/prefix/lib*/pkgconfig/pilekit.pc)
if(NOT cfg OR NOT pc)
  message(FATAL_ERROR "pilekitConfigVersion.cmake or pilekit.pc not installed")
endif()
execute_process(COMMAND ${CMAKE_COMMAND} -S ${SOURCE_DIR} -B ${WORK_DIR}/build -DCMAKE_PREFIX_PATH=${WORK_DIR}/prefix
                RESULT_VARIABLE rc)
if(rc)
  message(FATAL_ERROR "downstream configure failed: ${rc}")
endif()
execute_process(COMMAND ${CMAKE_COMMAND} --build ${WORK_DIR}/build RESULT_VARIABLE rc)
if(rc)
  message(FATAL_ERROR "downstream build failed: ${rc}")
endif()
file(GLOB libdir ${WORK_DIR}/prefix/lib*)
execute_process(COMMAND ${CMAKE_COMMAND} -E env LD_LIBRARY_PATH=${libdir} ${WORK_DIR}/build/downstream
                RESULT_VARIABLE rc)
if(rc)
  message(FATAL_ERROR "downstream program failed: ${rc}")
endif()
get_filename_component(pcdir ${pc} DIRECTORY)
execute_process(COMMAND ${CMAKE_COMMAND} -E env PKG_CONFIG_PATH=${pcdir} pkg-config --libs --cflags pilekit
                RESULT_VARIABLE rc OUTPUT_VARIABLE flags)
if(rc)
  message(FATAL_ERROR "pkg-config pilekit failed: ${rc}")
endif()
message(STATUS "pkg-config pilekit: ${flags}")
# The flags must build and run the same program (the file named /usr/local before the install
# prefix was taken from its folder; found by a review).
separate_arguments(flag_list UNIX_COMMAND "${flags}")
execute_process(COMMAND ${CXX} -std=c++17 ${SOURCE_DIR}/main.cpp ${flag_list}
                        -o ${WORK_DIR}/downstream_pc RESULT_VARIABLE rc)
if(rc)
  message(FATAL_ERROR "downstream build with the pkg-config flags failed: ${rc}")
endif()
execute_process(COMMAND ${CMAKE_COMMAND} -E env LD_LIBRARY_PATH=${libdir} ${WORK_DIR}/downstream_pc
                RESULT_VARIABLE rc)
if(rc)
  message(FATAL_ERROR "downstream program built with pkg-config failed: ${rc}")
endif()
