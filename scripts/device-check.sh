#!/usr/bin/env bash
# Runs the bundle of scripts/device-bundle.sh on a GPU machine: the CUDA tests, the CUDA
# benchmarks with pilekit's CPU backend beside them in the same process, then the whole suite,
# each phase under its own time limit, writing its logs to $OUT (default out/device-check).
#
#   scripts/device-check.sh [BUNDLE.tar.xz]   (default out/device/pilekit-device.tar.xz)
#
# With the workplace's `device` tool, from the repository root:
#   run(command="bash scripts/device-check.sh", carry=["out/device/pilekit-device.tar.xz"],
#       timeout_s=600)
# Phase limits (seconds): CUDA_TESTS_S (200), BENCH_S (200), ALL_TESTS_S (120). The binaries run
# through the bundle's own loader and glibc; only the NVIDIA driver (libcuda) and cuBLAS come
# from the machine. The one death test (it re-executes the binary without the bundle's loader) is
# left out. DRY_RUN=1 goes on without a driver (to try the bundle on a machine without a GPU).
# Exit status: 0 when every phase passed with the GPU in use (no CUDA test skipped, the
# CUDA benchmarks registered), 1 otherwise (summary.txt says why), 2 when the bundle, the driver
# or cuBLAS is missing (nothing run).
set -uo pipefail
cd "$(dirname "$0")/.."
bundle=${1:-out/device/pilekit-device.tar.xz}
out=${OUT:-out/device-check}
mkdir -p "$out"
summary=$out/summary.txt
: > "$summary"
say() { echo "$*" | tee -a "$summary"; }
rc=0
fail() { say "FAIL: $*"; rc=1; }

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
tar -C "$work" -xJf "$bundle" || { say "cannot unpack $bundle"; exit 2; }
pk=$work/pilekit-device
say "bundle $(cat "$pk/COMMIT"), $(nproc) CPUs"
if nvidia-smi > "$out/nvidia-smi.txt" 2>&1; then
  say "$(nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader 2>&1)"
else
  say "nvidia-smi failed (see nvidia-smi.txt)"
fi

# The driver's and cuBLAS's folders on this machine (64-bit entries of the loader cache, then the
# usual places).
find_dir() {
  local name=$1 d
  d=$(ldconfig -p 2>/dev/null | awk -v n="$name" '$1 == n && /x86-64/ {print $NF; exit}')
  if [ -n "$d" ]; then dirname "$d"; return; fi
  for d in /usr/local/nvidia/lib64 /usr/lib/x86_64-linux-gnu /usr/local/cuda/lib64 \
           /usr/local/cuda/lib /usr/local/cuda/targets/x86_64-linux/lib /usr/local/cuda-*/lib64 \
           /usr/local/lib/python3*/dist-packages/nvidia/cu*/lib \
           /usr/local/lib/python3*/site-packages/nvidia/cu*/lib; do
    if [ -e "$d/$name" ]; then echo "$d"; return; fi
  done
}
cuda_dir=$(find_dir libcuda.so.1)
cublas_dir=$(find_dir libcublas.so.13)
say "libcuda.so.1 in '${cuda_dir}', libcublas.so.13 in '${cublas_dir}'"
if [ -z "$cuda_dir" ] || [ -z "$cublas_dir" ]; then
  if [ -z "${DRY_RUN:-}" ]; then
    say "the NVIDIA driver or CUDA 13's cuBLAS is not on this machine: nothing run"
    exit 2
  fi
  say "DRY_RUN: going on without them (the plumbing only; every CUDA test will skip)"
fi
libpath=$pk/lib${cublas_dir:+:$cublas_dir}${cuda_dir:+:$cuda_dir}
run_pk() {  # seconds, binary, args...: the binary through the bundle's loader, under a limit
  local limit=$1 bin=$2
  shift 2
  timeout "$limit" "$pk/lib/ld-linux-x86-64.so.2" --library-path "$libpath" "$pk/bin/$bin" "$@"
}
export PILEKIT_DATA=$pk/data

say "--- phase 1: CUDA tests"
run_pk "${CUDA_TESTS_S:-200}" pilekit_tests --gtest_filter='*Cuda*:*CUDA*:Core*' \
  --gtest_output="xml:$out/tests_cuda.xml" > "$out/tests_cuda.log" 2>&1
st=$?
say "phase 1 exit status $st (124: out of time): $(grep -cE '^\[       OK \]' "$out/tests_cuda.log")" \
  "passed, $(grep -cE '^\[  SKIPPED \] [A-Za-z]' "$out/tests_cuda.log") skipped"
grep -E '^\[  FAILED  \] [A-Za-z]' "$out/tests_cuda.log" | head -20 | tee -a "$summary"
[ "$st" -eq 0 ] || fail "CUDA tests"
# (some tests skip because a GPU is there: only the skips for want of one count)
if grep -q 'no CUDA device' "$out/tests_cuda.log"; then
  fail "CUDA tests skipped for want of a usable GPU:"
  grep -A1 'no CUDA device' "$out/tests_cuda.log" | grep -E 'SKIPPED' | head -10 | tee -a "$summary"
fi

say "--- phase 2: benchmarks (CUDA and the CPU backend on this machine)"
run_pk "${BENCH_S:-200}" pilekit_bench --benchmark_min_time=0.2 \
  --benchmark_filter='pilekit_cuda|_dense/pilekit_cpu|CollisionLoss/.*pilekit_cpu|RefinePoses/.*pilekit_cpu' \
  --benchmark_out="$out/bench.json" --benchmark_out_format=json > "$out/bench.log" 2>&1
st=$?
say "phase 2 exit status $st"
[ "$st" -eq 0 ] || fail "benchmarks"
if grep -q 'no CUDA device' "$out/bench.log"; then fail "CUDA benchmarks not registered"; fi
grep -E '/pilekit_(cuda|cpu)' "$out/bench.log" | awk '{print $1, $2, $3}' | tee -a "$summary"

say "--- phase 3: the whole suite"
run_pk "${ALL_TESTS_S:-120}" pilekit_tests --gtest_brief=1 \
  --gtest_filter='-ReliabilityFusion.OutOfMemoryUpdatesLeaveBlocksAndVoxelsUnchanged' \
  > "$out/tests_all.log" 2>&1
st=$?
say "phase 3 exit status $st (124: out of time)"
tail -5 "$out/tests_all.log" | tee -a "$summary"
[ "$st" -eq 0 ] || fail "whole suite"
say "device-check: exit status $rc"
exit "$rc"
