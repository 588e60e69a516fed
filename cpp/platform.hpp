// What differs between compilers and architectures, in one place: every other file uses these
// macros and helpers instead of GCC-only attributes, builtins or x86-only headers.
#pragma once

#if defined(__x86_64__) || defined(_M_X64) || defined(__i386__) || defined(_M_IX86)
#define FGAM_X86 1
#else
#define FGAM_X86 0
#endif

// aarch64 with GCC or Clang on Linux: the dot-product path (ARMv8.2 UDOT), detected at run
// time from the auxiliary vector.
#if defined(__aarch64__) && (defined(__GNUC__) || defined(__clang__)) && defined(__linux__)
#define FGAM_NEON_DOT 1
#else
#define FGAM_NEON_DOT 0
#endif

#if defined(__GNUC__) || defined(__clang__)
// Per-function instruction sets (GCC, Clang): one build holds every x86 path.
#define FGAM_TARGET(isa) __attribute__((target(isa)))
#define FGAM_ALWAYS_INLINE inline __attribute__((always_inline))
#define FGAM_NOINLINE __attribute__((noinline))
#elif defined(_MSC_VER)
// MSVC compiles every intrinsic without a target attribute.
#define FGAM_TARGET(isa)
#define FGAM_ALWAYS_INLINE __forceinline
#define FGAM_NOINLINE __declspec(noinline)
#else
#define FGAM_TARGET(isa)
#define FGAM_ALWAYS_INLINE inline
#define FGAM_NOINLINE
#endif

// Makes the optimiser forget where pointer p points (GCC, Clang; nothing elsewhere). In a kernel
// loop it keeps GCC's predictive commoning (-O3) from carrying loaded vectors over to the next
// iterations, which spills the accumulators to the stack.
#if defined(__GNUC__) || defined(__clang__)
#define FGAM_OPAQUE(p) __asm__("" : "+r"(p))
#else
#define FGAM_OPAQUE(p) ((void)0)
#endif

namespace fgam {

// Number of set bits (portable; the compilers turn it into popcnt where they may).
inline int popcount32(unsigned x) {
  int n = 0;
  for (; x; x &= x - 1) ++n;
  return n;
}

}  // namespace fgam
