// Run-time choice of the kernel path: cpuid for the instructions, XCR0 for the OS state.
// Elsewhere than on x86 only the portable path exists.
#include "ncc.hpp"
#include "platform.hpp"

#if FGAM_X86
#if defined(_MSC_VER)
#include <immintrin.h>
#include <intrin.h>
#else
#include <cpuid.h>
#endif
#endif

#if FGAM_X86 && defined(__linux__)
#include <sys/syscall.h>
#include <unistd.h>
#endif

#if FGAM_NEON_DOT
#include <asm/hwcap.h>
#include <sys/auxv.h>
#endif

namespace fgam {
namespace {

struct Cpu {
  bool avx2 = false;
  bool avx512bw = false;
  bool avx512vnni = false;
  bool amx = false;
  bool neon_dot = false;
};

#if FGAM_X86

// cpuid leaf / subleaf into r[0..3] = eax, ebx, ecx, edx; false if the leaf does not exist.
bool cpuid(unsigned leaf, unsigned sub, unsigned r[4]) {
#if defined(_MSC_VER)
  int info[4];
  __cpuid(info, 0);
  if (static_cast<unsigned>(info[0]) < leaf) return false;
  __cpuidex(info, static_cast<int>(leaf), static_cast<int>(sub));
  for (int i = 0; i < 4; ++i) r[i] = static_cast<unsigned>(info[i]);
  return true;
#else
  if (__get_cpuid_max(0, nullptr) < leaf) return false;
  __cpuid_count(leaf, sub, r[0], r[1], r[2], r[3]);
  return true;
#endif
}

unsigned long long xgetbv0() {
#if defined(_MSC_VER)
  return _xgetbv(0);
#else
  unsigned int lo = 0, hi = 0;
  __asm__ volatile("xgetbv" : "=a"(lo), "=d"(hi) : "c"(0));
  return (static_cast<unsigned long long>(hi) << 32) | lo;
#endif
}

bool request_amx_permission() {
#if defined(__linux__) && defined(SYS_arch_prctl)
  constexpr int kArchGetXcompPerm = 0x1022;
  constexpr int kArchReqXcompPerm = 0x1023;
  constexpr int kXfeatureXtiledata = 18;
  if (syscall(SYS_arch_prctl, kArchReqXcompPerm, kXfeatureXtiledata) != 0) return false;
  unsigned long long bitmask = 0;
  if (syscall(SYS_arch_prctl, kArchGetXcompPerm, &bitmask) != 0) return false;
  return (bitmask & (1ULL << kXfeatureXtiledata)) != 0;
#else
  return false;  // other systems: AMX state is not requested, the VNNI path runs
#endif
}

Cpu detect() {
  Cpu cpu;
  unsigned r[4];
  if (!cpuid(1, 0, r)) return cpu;
  const unsigned c1 = r[2];
  const bool osxsave = (c1 >> 27) & 1, fma = (c1 >> 12) & 1, avx = (c1 >> 28) & 1;
  if (!osxsave || !avx) return cpu;
  const unsigned long long xcr0 = xgetbv0();
  const bool os_avx = (xcr0 & 0x6) == 0x6;
  const bool os_avx512 = (xcr0 & 0xe6) == 0xe6;
  const bool os_amx = (xcr0 & (3ULL << 17)) == (3ULL << 17);
  if (!cpuid(7, 0, r)) return cpu;
  const unsigned b = r[1], c = r[2], d = r[3];
  const bool avx2 = (b >> 5) & 1, avx512f = (b >> 16) & 1, avx512dq = (b >> 17) & 1;
  const bool avx512bw = (b >> 30) & 1, avx512vl = (b >> 31) & 1;
  const bool vnni = (c >> 11) & 1, amx_tile = (d >> 24) & 1, amx_int8 = (d >> 25) & 1;
  cpu.avx2 = os_avx && avx2 && fma;
  cpu.avx512bw = cpu.avx2 && os_avx512 && avx512f && avx512bw && avx512dq && avx512vl;
  cpu.avx512vnni = cpu.avx512bw && vnni;
  cpu.amx = cpu.avx512vnni && os_amx && amx_tile && amx_int8 && request_amx_permission();
  return cpu;
}

#elif FGAM_NEON_DOT

Cpu detect() {
  Cpu cpu;
  cpu.neon_dot = (getauxval(AT_HWCAP) & HWCAP_ASIMDDP) != 0;
  return cpu;
}

#else

Cpu detect() { return Cpu{}; }

#endif

const Cpu& cpu() {
  static const Cpu c = detect();  // thread-safe, computed once
  return c;
}

}  // namespace

const char* path_name(int path) {
  switch (path) {
    case kScalar: return "scalar";
    case kAvx2: return "avx2";
    case kAvx512Bw: return "avx512bw";
    case kAvx512Vnni: return "avx512_vnni";
    case kAmx: return "amx";
    case kNeonDot: return "neon_dot";
    default: return "unknown";
  }
}

bool path_supported(int path) {
  switch (path) {
    case kScalar: return true;
    case kAvx2: return cpu().avx2;
    case kAvx512Bw: return cpu().avx512bw;
    case kAvx512Vnni: return cpu().avx512vnni;
    case kAmx: return cpu().amx;
    case kNeonDot: return cpu().neon_dot;
    default: return false;
  }
}

int best_path() {
  // avx512bw is left to `path`: without VNNI its 3 instructions per 64 products ran slower
  // than avx2's per 32 on Sapphire Rapids (bench_matcher.py), so avx2 serves such CPUs. On
  // Zen 5 it ran faster than avx2, but Zen 5 has VNNI; no CPU with BW alone was measured.
  for (int p = kNumPaths - 1; p > kScalar; --p)
    if (p != kAvx512Bw && path_supported(p)) return p;
  return kScalar;
}

}  // namespace fgam
