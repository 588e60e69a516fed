// Window sums and normalisation of the exact uint8 path, written once and compiled per
// instruction set by the target-attributed wrappers in kernels_*.cpp.
#pragma once

#include <cmath>

#include "ncc.hpp"

namespace fgam {

// Turns the cross-correlation C = sum (T - 128) * I into NCC values. Window sums are exact
// in int32 (n * 255^2 < 2^31) and every later quantity is an integer below 2^53, so it is
// exact in double too, up to the final division.
static inline __attribute__((always_inline)) long long normalize_u8_impl(
    const uint8_t* I, std::ptrdiff_t istride, int Hr, int Wr, int h, int w, const int32_t* C,
    std::ptrdiff_t cstride, int64_t st, double sqrt_vart, int32_t* scratch, float* out,
    std::ptrdiff_t ostride) {
  constexpr int L = 16;  // windows per block
  const int Ho = Hr - h + 1, Wo = Wr - w + 1;
  const double n = static_cast<double>(h) * w;
  const double dst = static_cast<double>(st);
  const double flat2 = kFlatRel * kFlatRel;
  // Column sums over the h rows of the current windows, zero past Wr.
  const int ccols = Wr + L;
  int32_t* __restrict cs = scratch;
  int32_t* __restrict cq = cs + ccols;
  for (int x = 0; x < ccols; ++x) cs[x] = cq[x] = 0;
  for (int r = 0; r < h - 1; ++r) {
    const uint8_t* row = I + r * istride;
    for (int x = 0; x < Wr; ++x) {
      const int32_t p = row[x];
      cs[x] += p;
      cq[x] += p * p;
    }
  }
  long long nonflat = 0;
  for (int v = 0; v < Ho; ++v) {
    const uint8_t* add = I + (v + h - 1) * istride;
    for (int x = 0; x < Wr; ++x) {
      const int32_t p = add[x];
      cs[x] += p;
      cq[x] += p * p;
    }
    const int32_t* c = C + v * cstride;
    float* o = out + v * ostride;
    for (int u0 = 0; u0 < Wo; u0 += L) {
      int32_t si[L], sq[L];
      for (int j = 0; j < L; ++j) si[j] = sq[j] = 0;
      for (int k = 0; k < w; ++k) {
        const int32_t* a = cs + u0 + k;
        const int32_t* b = cq + u0 + k;
        for (int j = 0; j < L; ++j) {
          si[j] += a[j];
          sq[j] += b[j];
        }
      }
      float res[L];
      int count = 0;
      for (int j = 0; j < L; ++j) {
        const double s = si[j], q = sq[j];
        const double vari = n * q - s * s;
        const double num = n * (static_cast<double>(c[u0 + j]) + 128.0 * s) - dst * s;
        const bool ok = (vari > flat2 * s * s) & (vari > 0.0) & (u0 + j < Wo);
        // |num| <= sqrt(vart * vari) exactly (Cauchy-Schwarz); a few ulp above 1 in double
        // still round to 1.0f, so no clamp is needed.
        const double r = num / (sqrt_vart * std::sqrt(ok ? vari : 1.0));
        res[j] = ok ? static_cast<float>(r) : 0.0f;
        count += ok;
      }
      nonflat += count;
      const int lanes = Wo - u0 < L ? Wo - u0 : L;
      for (int j = 0; j < lanes; ++j) o[u0 + j] = res[j];
    }
    const uint8_t* sub = I + v * istride;
    for (int x = 0; x < Wr; ++x) {
      const int32_t p = sub[x];
      cs[x] -= p;
      cq[x] -= p * p;
    }
  }
  return nonflat;
}

}  // namespace fgam
