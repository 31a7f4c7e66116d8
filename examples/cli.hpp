#pragma once
// The examples' command lines: "--flag value" options and --help, with checked numbers. A missing
// value, a number that is not one (or has trailing characters, or lies outside its range), an
// unknown option and a stray argument are CliError, which main reports with the usage text and
// exit status 2; --help prints the usage to stdout (status 0).
//
//   pilekit_examples::Cli cli(argc, argv, "usage: prog [--n N] [--out DIR]\n");
//   try {
//     while (cli.next()) {
//       if (cli.is("--n")) n = cli.integer(1, 100);
//       else if (cli.is("--out")) out = cli.value();
//       else cli.unknown();
//     }
//   } catch (const pilekit_examples::CliError& e) { return cli.fail(e); }
//   if (cli.help()) return 0;

#include <cctype>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <stdexcept>
#include <string>

namespace pilekit_examples {

struct CliError : std::runtime_error {
  using std::runtime_error::runtime_error;
};

class Cli {
 public:
  Cli(int argc, char** argv, std::string usage)
      : argc_(argc), argv_(argv), usage_(std::move(usage)) {}

  /// Moves to the next option; false when there is none left or after --help (which prints the
  /// usage: check help() after the loop).
  bool next() {
    if (help_ || ++i_ >= argc_) return false;
    flag_ = argv_[i_];
    if (flag_ == "--help" || flag_ == "-h") {
      std::fputs(usage_.c_str(), stdout);
      help_ = true;
      return false;
    }
    if (flag_.size() < 3 || flag_.compare(0, 2, "--") != 0)
      throw CliError("unexpected argument '" + flag_ + "'");
    return true;
  }
  bool is(const char* name) const { return flag_ == name; }
  /// The current option's value (the next argument; one that is itself an option, "--x", is not
  /// taken: a forgotten value then reads as "needs a value", not as the next option's name).
  std::string value() {
    if (i_ + 1 >= argc_ || std::strncmp(argv_[i_ + 1], "--", 2) == 0)
      throw CliError(flag_ + " needs a value");
    return argv_[++i_];
  }
  /// The value as an integer in [lo, hi].
  long long integer(long long lo, long long hi) {
    const std::string v = value();
    errno = 0;
    char* end = nullptr;
    const long long x = std::strtoll(v.c_str(), &end, 10);
    if (!plain_number(v) || *end != '\0' || errno == ERANGE || x < lo || x > hi)
      throw CliError(flag_ + " must be an integer in " + std::to_string(lo) + ".." +
                     std::to_string(hi) + ", not '" + v + "'");
    return x;
  }
  /// The value as a finite number in [lo, hi].
  double real(double lo, double hi) {
    const std::string v = value();
    errno = 0;
    char* end = nullptr;
    const double x = std::strtod(v.c_str(), &end);  // (ERANGE: overflow, or underflow to ~0)
    if (!plain_number(v) || *end != '\0' || errno == ERANGE || !std::isfinite(x) || x < lo ||
        x > hi)
      throw CliError(flag_ + " must be a number in [" + num(lo) + ", " + num(hi) + "], not '" + v +
                     "'");
    return x;
  }
  [[noreturn]] void unknown() const { throw CliError("unknown option " + flag_); }
  /// Prints the error and the usage to stderr; returns the exit status 2.
  int fail(const CliError& e) const {
    std::fprintf(stderr, "%s: %s\n%s", argc_ > 0 ? argv_[0] : "", e.what(), usage_.c_str());
    return 2;
  }
  bool help() const { return help_; }

 private:
  // Digits with an optional leading '-', a decimal point and an exponent: no leading space or
  // '+', no hexadecimal, "inf" or "nan" (which strtod would take).
  static bool plain_number(const std::string& v) {
    if (v.empty() ||
        !(std::isdigit(static_cast<unsigned char>(v[0])) || v[0] == '-' || v[0] == '.'))
      return false;
    for (const char c : v)
      if (!(std::isdigit(static_cast<unsigned char>(c)) || c == '-' || c == '+' || c == '.' ||
            c == 'e' || c == 'E'))
        return false;
    return true;
  }
  static std::string num(double x) {
    char b[32];
    std::snprintf(b, sizeof b, "%g", x);
    return b;
  }
  int argc_;
  char** argv_;
  std::string usage_;
  int i_ = 0;
  std::string flag_;
  bool help_ = false;
};

}  // namespace pilekit_examples
