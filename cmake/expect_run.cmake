# ctest helper: runs PROG with ARGS (one string, split as a Unix command line) and checks both its
# exit status (RC) and that its output (stdout and stderr) matches REGEX; PASS_REGULAR_EXPRESSION
# alone would ignore the status.
#   cmake -DPROG=path -DARGS="--x 1" -DRC=2 -DREGEX="..." [-DSKIP_RC=77] [-DJSON=file]
#         -P expect_run.cmake
# SKIP_RC: an exit status that means "data missing": the script prints "pilekit-test-skipped"
# and succeeds (the test's SKIP_REGULAR_EXPRESSION reports it as skipped). JSON: a file the run
# must leave behind holding a JSON object.
separate_arguments(args UNIX_COMMAND "${ARGS}")
if(DEFINED JSON AND EXISTS "${JSON}")
  file(REMOVE "${JSON}")  # (a file left by an earlier run must not pass this one)
endif()
execute_process(COMMAND "${PROG}" ${args} RESULT_VARIABLE rc OUTPUT_VARIABLE out ERROR_VARIABLE err)
if(DEFINED SKIP_RC AND rc STREQUAL "${SKIP_RC}")
  message("pilekit-test-skipped: ${PROG} exited ${rc} (data missing)\n${out}${err}")
  return()
endif()
if(NOT rc STREQUAL "${RC}")
  message(FATAL_ERROR "${PROG} ${ARGS}: exit status ${rc}, expected ${RC}\n${out}${err}")
endif()
if(NOT "${out}${err}" MATCHES "${REGEX}")
  message(FATAL_ERROR "${PROG} ${ARGS}: output does not match '${REGEX}':\n${out}${err}")
endif()
if(DEFINED JSON)
  if(NOT EXISTS "${JSON}")
    message(FATAL_ERROR "${PROG} ${ARGS}: wrote no ${JSON}")
  endif()
  file(READ "${JSON}" text)
  string(JSON kind ERROR_VARIABLE json_error TYPE "${text}")
  if(json_error OR NOT kind STREQUAL "OBJECT")
    message(FATAL_ERROR "${PROG} ${ARGS}: ${JSON} is not a JSON object: ${json_error}")
  endif()
endif()
