#!/usr/bin/env bash
# Packs the CUDA build of the test suite and the benchmarks, with every shared library they load
# (Debian's, glibc and its loader included) except the NVIDIA driver and cuBLAS, plus the data they
# read, into out/device/pilekit-device.tar.xz: what a GPU machine without Debian's packages (the
# `device` machines of this workplace) needs to run them. scripts/device-check.sh runs it there.
#
#   scripts/device-bundle.sh [BUILD_DIR]     (default build-device; about 10 min on 2 cores)
#
# The build: Release, CUDA for sm_90 (H100/H200) only, no examples, and without the LibTorch and
# Open3D peers (hundreds of MB of libraries; the CUDA figures are compared with pilekit's CPU
# backend in the same process instead). Data: the 7-Scenes frames and the Panda URDF from
# PILEKIT_DATA (the bundle lives under out/, which git ignores; nothing is copied into the
# repository).
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
build=${1:-build-device}
data=${PILEKIT_DATA:-$root/../shared/data}
out=$root/out/device
stage=$out/pilekit-device

cmake -S . -B "$build" -DCMAKE_BUILD_TYPE=Release -DPILEKIT_WITH_CUDA=ON \
  -DCMAKE_CUDA_ARCHITECTURES=90 -DPILEKIT_BUILD_EXAMPLES=OFF \
  -DCMAKE_DISABLE_FIND_PACKAGE_Torch=ON -DCMAKE_DISABLE_FIND_PACKAGE_Open3D=ON >/dev/null
cmake --build "$build" -j"${JOBS:-2}" --target pilekit_tests pilekit_bench

rm -rf "$stage"
mkdir -p "$stage/bin" "$stage/lib" "$stage/data"
cp "$build/tests/pilekit_tests" "$build/bench/pilekit_bench" "$stage/bin/"
# Every library the two binaries resolve here, but the CUDA ones (the machine's own driver and
# cuBLAS are used there), then all of glibc's pieces from the folder of libc.so.6 and its loader,
# which device-check.sh runs the binaries through: one glibc, the bundle's, whatever the machine's
# is (libcuda and cuBLAS need libpthread, libdl and librt even where our binaries do not).
for bin in "$stage"/bin/*; do
  ldd "$bin" | awk '/=> \// {print $3}'
done | sort -u | while read -r lib; do
  case "$(basename "$lib")" in
    libcuda.so*|libcublas*|libcudart*|libnvidia*) continue ;;
  esac
  cp -L "$lib" "$stage/lib/"
done
libc_dir=$(dirname "$(ldd "$stage/bin/pilekit_tests" | awk '$1 == "libc.so.6" {print $3}')")
for l in libc.so.6 libm.so.6 libpthread.so.0 libdl.so.2 librt.so.1 libresolv.so.2 libutil.so.1 \
         libanl.so.1; do
  if [ -e "$libc_dir/$l" ]; then cp -L "$libc_dir/$l" "$stage/lib/"; fi
done
cp -L /lib64/ld-linux-x86-64.so.2 "$stage/lib/"
missing=$(for bin in "$stage"/bin/*; do ldd "$bin"; done | grep 'not found' || true)
if [ -n "$missing" ]; then
  echo "device-bundle: unresolved libraries: $missing" >&2
  exit 1
fi
if [ -d "$data/7scenes-redkitchen" ]; then  # depth, poses, intrinsics (no test reads the colour)
  mkdir -p "$stage/data/7scenes-redkitchen"
  cp "$data"/7scenes-redkitchen/*.depth.png "$data"/7scenes-redkitchen/*.pose.txt \
    "$data/7scenes-redkitchen/camera-intrinsics.txt" "$stage/data/7scenes-redkitchen/"
else
  echo "device-bundle: no 7-Scenes frames under $data: the data tests and benchmarks will skip" >&2
fi
if [ -d "$data/panda" ]; then cp -r "$data/panda" "$stage/data/"; fi
git describe --always --dirty > "$stage/COMMIT"
cp scripts/device-check.sh "$stage/"
tar -C "$out" -cJf "$out/pilekit-device.tar.xz" pilekit-device
echo "device-bundle: $(du -h "$out/pilekit-device.tar.xz" | cut -f1) in out/device/pilekit-device.tar.xz" \
  "($(ls "$stage/lib" | wc -l) libraries, commit $(cat "$stage/COMMIT"))"
