// Float NCC with double accumulation, written once with GCC vector extensions (a plain
// struct elsewhere, e.g. MSVC) and compiled per instruction set by the target-attributed
// wrappers in kernels_*.cpp.
#pragma once

#include <cmath>
#include <cstring>

#include "ncc.hpp"
#include "platform.hpp"

namespace fgam {

#if defined(__GNUC__) || defined(__clang__)
typedef double vd2 __attribute__((vector_size(16)));
typedef double vd4 __attribute__((vector_size(32)));
typedef double vd8 __attribute__((vector_size(64)));
#else
// N doubles with the few operators ncc_f64_impl uses; the compiler vectorises the loops.
template <int N>
struct VecD {
  double x[N];
  friend VecD operator-(VecD a, const VecD& b) {
    for (int i = 0; i < N; ++i) a.x[i] -= b.x[i];
    return a;
  }
  friend VecD operator*(VecD a, const VecD& b) {
    for (int i = 0; i < N; ++i) a.x[i] *= b.x[i];
    return a;
  }
  friend VecD operator*(double s, VecD a) {
    for (int i = 0; i < N; ++i) a.x[i] *= s;
    return a;
  }
  VecD& operator+=(const VecD& b) {
    for (int i = 0; i < N; ++i) x[i] += b.x[i];
    return *this;
  }
};
using vd2 = VecD<2>;
using vd4 = VecD<4>;
using vd8 = VecD<8>;
#endif

template <class V>
static FGAM_ALWAYS_INLINE V load_v(const double* p) {
  V v;
  std::memcpy(&v, p, sizeof v);
  return v;
}

// Each lane is one window; NV vectors V (of VL doubles, the machine's vector width) per step. Values are taken relative to
// the window's centre pixel m, a value inside the window, so that s2 - s1^2 / n loses at most
// log10(n + 1) digits (any pixel p of a window has (p - mean)^2 <= its sum of squared
// deviations). D must be readable 16 doubles past each row's end (VL * NV <= 16).
template <class V, int NV>
static FGAM_ALWAYS_INLINE long long ncc_f64_impl(
    const double* D, std::ptrdiff_t dstride, int Hr, int Wr, const double* Tc, int h, int w,
    double sum_tc, double sst, float* out, std::ptrdiff_t ostride) {
  constexpr int VL = static_cast<int>(sizeof(V) / sizeof(double));
  constexpr int L = VL * NV;
  static_assert(L <= 16, "the region is padded for 16 lanes");
  const int Ho = Hr - h + 1, Wo = Wr - w + 1;
  const double n = static_cast<double>(h) * w;
  const double flat2 = kFlatRel * kFlatRel * n;
  const int ch = h / 2, cw = w / 2;
  long long nonflat = 0;
  for (int v = 0; v < Ho; ++v) {
    for (int u0 = 0; u0 < Wo; u0 += L) {
      V m[NV], s1[NV], s2[NV], sc[NV];
      const double* crow = D + (v + ch) * dstride + u0 + cw;
      for (int q = 0; q < NV; ++q) {
        m[q] = load_v<V>(crow + VL * q);
        s1[q] = s2[q] = sc[q] = V{};
      }
      for (int r = 0; r < h; ++r) {
        const double* row = D + (v + r) * dstride + u0;
        const double* t = Tc + r * w;
        for (int k = 0; k < w; ++k) {
          const double tk = t[k];
          for (int q = 0; q < NV; ++q) {
            const V d = load_v<V>(row + k + VL * q) - m[q];
            s1[q] += d;
            s2[q] += d * d;
            sc[q] += tk * d;
          }
        }
      }
      double a1[L], a2[L], ac[L], am[L];
      std::memcpy(a1, s1, sizeof a1);
      std::memcpy(a2, s2, sizeof a2);
      std::memcpy(ac, sc, sizeof ac);
      std::memcpy(am, m, sizeof am);
      const int lanes = (Wo - u0) < L ? (Wo - u0) : L;
      float* o = out + v * ostride + u0;
      for (int j = 0; j < lanes; ++j) {
        const double off = a1[j] / n;
        const double ssd = a2[j] - a1[j] * off;
        const double mean = am[j] + off;
        double res = 0.0;
        if (ssd > 0.0 && ssd > flat2 * mean * mean) {
          ++nonflat;
          res = (ac[j] - off * sum_tc) / std::sqrt(sst * ssd);
          res = res > 1.0 ? 1.0 : (res < -1.0 ? -1.0 : res);
        }
        o[j] = static_cast<float>(res);
      }
    }
  }
  return nonflat;
}

}  // namespace fgam
