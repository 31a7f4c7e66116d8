# ctest helper: runs PROG with ARGS (one string, split as a Unix command line) and checks both its
# exit status (RC) and that its output (stdout and stderr) matches REGEX; PASS_REGULAR_EXPRESSION
# alone would ignore the status.
#   cmake -DPROG=path -DARGS="--x 1" -DRC=2 -DREGEX="..." -P expect_run.cmake
separate_arguments(args UNIX_COMMAND "${ARGS}")
execute_process(COMMAND "${PROG}" ${args} RESULT_VARIABLE rc OUTPUT_VARIABLE out ERROR_VARIABLE err)
if(NOT rc STREQUAL "${RC}")
  message(FATAL_ERROR "${PROG} ${ARGS}: exit status ${rc}, expected ${RC}\n${out}${err}")
endif()
if(NOT "${out}${err}" MATCHES "${REGEX}")
  message(FATAL_ERROR "${PROG} ${ARGS}: output does not match '${REGEX}':\n${out}${err}")
endif()
