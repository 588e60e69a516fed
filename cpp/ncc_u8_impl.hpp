// Window sums and normalisation of the exact uint8 path, written once and compiled per
// instruction set by the target-attributed wrappers in kernels_*.cpp.
#pragma once

#include <cmath>

#include "ncc.hpp"
#include "platform.hpp"

namespace fgam {

// Adds Sign times one row of Wr pixels (and their squares) to the running column sums.
template <int Sign>
static FGAM_ALWAYS_INLINE void add_row(const uint8_t* row, int Wr, int32_t* __restrict cs,
                                       int32_t* __restrict cq) {
  for (int x = 0; x < Wr; ++x) {
    const int32_t p = row[x];
    cs[x] += Sign * p;
    cq[x] += Sign * p * p;
  }
}

// Running column sums over the h rows of the current windows, then per row a prefix sum whose
// differences are the window sums (int32 wraps only above 2^31, so the differences, which
// are below 2^31, stay exact).
static FGAM_ALWAYS_INLINE void window_sums_impl(FGAM_WINDOW_SUMS_ARGS) {
  const int Ho = g.Hr - h + 1, Wo = g.Wr - w + 1, Wr = g.Wr;
  int32_t* __restrict cs = scratch;
  int32_t* __restrict cq = cs + Wr;
  int32_t* __restrict ps = cq + Wr;       // Wr + 1 prefix sums each
  int32_t* __restrict pq = ps + Wr + 1;
  for (int x = 0; x < Wr; ++x) cs[x] = cq[x] = 0;
  for (int r = 0; r < h - 1; ++r) add_row<1>(g.I + r * g.istride, Wr, cs, cq);
  for (int v = 0; v < Ho; ++v) {
    add_row<1>(g.I + (v + h - 1) * g.istride, Wr, cs, cq);
    uint32_t a = 0, b = 0;
    ps[0] = pq[0] = 0;
    for (int x = 0; x < Wr; ++x) {
      a += static_cast<uint32_t>(cs[x]);
      b += static_cast<uint32_t>(cq[x]);
      ps[x + 1] = static_cast<int32_t>(a);
      pq[x + 1] = static_cast<int32_t>(b);
    }
    int32_t* s = S + v * sstride;
    int32_t* q = Q + v * sstride;
    for (int u = 0; u < Wo; ++u) {
      s[u] = static_cast<int32_t>(static_cast<uint32_t>(ps[u + w]) - static_cast<uint32_t>(ps[u]));
      q[u] = static_cast<int32_t>(static_cast<uint32_t>(pq[u + w]) - static_cast<uint32_t>(pq[u]));
    }
    add_row<-1>(g.I + v * g.istride, Wr, cs, cq);
  }
}

// Window sums are exact in int32 (n * 255^2 < 2^31) and every later quantity is an integer
// below 2^53, so it is exact in double too, up to the final division.
static FGAM_ALWAYS_INLINE long long normalize_u8_impl(FGAM_NORMALIZE_U8_ARGS) {
  const double n = static_cast<double>(h) * w;
  const double dst = static_cast<double>(st);
  const double flat2 = kFlatRel * kFlatRel;
  const double off = offset;
  long long nonflat = 0;
  for (int v = 0; v < Ho; ++v) {
    const int32_t* c = C + v * cstride;
    const int32_t* si = S + v * sstride;
    const int32_t* sq = Q + v * sstride;
    float* o = out + v * ostride;
    int count = 0;
    for (int u = 0; u < Wo; ++u) {
      const double s = si[u], q = sq[u];
      const double vari = n * q - s * s;
      const double num = n * (static_cast<double>(c[u]) + off * s) - dst * s;
      const bool ok = (vari > flat2 * s * s) & (vari > 0.0);
      // |num| <= sqrt(vart * vari) exactly (Cauchy-Schwarz); a few ulp above 1 in double
      // still round to 1.0f, so no clamp is needed.
      const double r = num / (sqrt_vart * std::sqrt(ok ? vari : 1.0));
      o[u] = ok ? static_cast<float>(r) : 0.0f;
      count += ok;
    }
    nonflat += count;
  }
  return nonflat;
}

}  // namespace fgam
