#pragma once
// One assertion for the tests' error checks: `f` throws pilekit::Error with `code` and a message
// containing every one of `needles` (the argument names the library promises to mention).

#include <gtest/gtest.h>

#include <string>
#include <vector>

#include "pilekit/error.hpp"

namespace pilekit {
namespace testdata {

template <typename F>
::testing::AssertionResult ThrowsError(F&& f, ErrorCode code,
                                       const std::vector<std::string>& needles) {
  try {
    f();
  } catch (const Error& e) {
    if (e.code() != code)
      return ::testing::AssertionFailure() << "threw " << to_string(e.code()) << ", expected "
                                           << to_string(code) << " (message: " << e.what() << ")";
    const std::string msg = e.what();
    for (const std::string& n : needles)
      if (msg.find(n) == std::string::npos)
        return ::testing::AssertionFailure()
               << "message \"" << msg << "\" does not name \"" << n << "\"";
    return ::testing::AssertionSuccess();
  } catch (const std::exception& e) {
    return ::testing::AssertionFailure() << "threw a non-pilekit exception: " << e.what();
  }
  return ::testing::AssertionFailure() << "did not throw (expected " << to_string(code) << ")";
}

template <typename F>
::testing::AssertionResult ThrowsError(F&& f, ErrorCode code, const std::string& needle = "") {
  return ThrowsError(std::forward<F>(f), code, std::vector<std::string>{needle});
}

}  // namespace testdata
}  // namespace pilekit
