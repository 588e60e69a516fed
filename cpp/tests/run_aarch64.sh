#!/usr/bin/env bash
# Cross-compiles the matcher kernels (cpp/, without the Python bindings) and
# cpp/tests/test_kernel.cpp for aarch64 with Debian's g++-aarch64-linux-gnu, and runs the test
# under qemu-aarch64 (Debian's qemu-user). Also usable with CXX=g++ RUN= for a native run.
set -euo pipefail
cd "$(dirname "$0")/../.."
CXX=${CXX:-aarch64-linux-gnu-g++}
RUN=${RUN-qemu-aarch64 -L /usr/aarch64-linux-gnu}
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
sources=()
for f in cpp/*.cpp; do
  [ "$f" = cpp/bindings.cpp ] || sources+=("$f")
done
# The extension's warnings, as errors: no x86-only code may leak through. (-Wno-psabi: GCC notes
# the ABI of vector types; -Wno-maybe-uninitialized: GCC 12 warns about its own
# _mm512_undefined_* in avx512fintrin.h on x86.)
"$CXX" -std=c++17 -O2 -fno-math-errno -fno-trapping-math -Wall -Wextra -Werror \
  -Wno-psabi -Wno-maybe-uninitialized -Icpp "${sources[@]}" cpp/tests/test_kernel.cpp -o "$out/test_kernel"
echo "built $("$CXX" -dumpmachine) test_kernel"
$RUN "$out/test_kernel"
if [ -n "$RUN" ]; then
  # A CPU without the dot-product extension: the portable path alone must be chosen.
  echo "again on a Cortex-A53 (no dot product):"
  $RUN -cpu cortex-a53 "$out/test_kernel"
fi
