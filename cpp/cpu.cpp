// Run-time choice of the kernel path: cpuid for the instructions, XCR0 for the OS state.
#include <cpuid.h>

#include "ncc.hpp"

#if defined(__linux__)
#include <sys/syscall.h>
#include <unistd.h>
#endif

namespace fgam {
namespace {

struct Cpu {
  bool avx2 = false;
  bool avx512vnni = false;
  bool amx = false;
};

unsigned long long xgetbv0() {
  unsigned int lo = 0, hi = 0;
  __asm__ volatile("xgetbv" : "=a"(lo), "=d"(hi) : "c"(0));
  return (static_cast<unsigned long long>(hi) << 32) | lo;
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
  return false;
#endif
}

Cpu detect() {
  Cpu cpu;
  unsigned int a, b, c, d;
  if (!__get_cpuid(1, &a, &b, &c, &d)) return cpu;
  const bool osxsave = (c >> 27) & 1, fma = (c >> 12) & 1, avx = (c >> 28) & 1;
  if (!osxsave || !avx) return cpu;
  const unsigned long long xcr0 = xgetbv0();
  const bool os_avx = (xcr0 & 0x6) == 0x6;
  const bool os_avx512 = (xcr0 & 0xe6) == 0xe6;
  const bool os_amx = (xcr0 & (3ULL << 17)) == (3ULL << 17);
  if (__get_cpuid_max(0, nullptr) < 7) return cpu;
  __cpuid_count(7, 0, a, b, c, d);
  const bool avx2 = (b >> 5) & 1, avx512f = (b >> 16) & 1, avx512bw = (b >> 30) & 1;
  const bool vnni = (c >> 11) & 1, amx_tile = (d >> 24) & 1, amx_int8 = (d >> 25) & 1;
  cpu.avx2 = os_avx && avx2 && fma;
  cpu.avx512vnni = cpu.avx2 && os_avx512 && avx512f && avx512bw && vnni;
  cpu.amx = cpu.avx512vnni && os_amx && amx_tile && amx_int8 && request_amx_permission();
  return cpu;
}

const Cpu& cpu() {
  static const Cpu c = detect();  // thread-safe, computed once
  return c;
}

}  // namespace

const char* path_name(int path) {
  switch (path) {
    case kScalar: return "scalar";
    case kAvx2: return "avx2";
    case kAvx512Vnni: return "avx512_vnni";
    case kAmx: return "amx";
    default: return "unknown";
  }
}

bool path_supported(int path) {
  switch (path) {
    case kScalar: return true;
    case kAvx2: return cpu().avx2;
    case kAvx512Vnni: return cpu().avx512vnni;
    case kAmx: return kAmxImplemented && cpu().amx;
    default: return false;
  }
}

int best_path() {
  for (int p = kNumPaths - 1; p > kScalar; --p)
    if (path_supported(p)) return p;
  return kScalar;
}

}  // namespace fgam
