// AVX2 + FMA kernels: vpmaddwd on 16-bit pairs for uint8, 4-wide doubles for float.
//
// Why vpmaddwd and not vpmaddubsw: vpmaddubsw (32 u8 x s8 products per instruction) saturates
// its 16-bit pair sums (255 * 128 * 2 > 2^15) unless the template is split, and its results
// still need a vpmaddwd to reach 32 bits, so it issues the same two multiply uops per 32
// products on ports 0 and 1 as two vpmaddwd do: no gain, and exactness at stake. The kernel
// is instead register-blocked (8 accumulators per broadcast template word, aligned loads from
// pre-shifted planes), which is what keeps it near the multiply ports' limit.
#include "platform.hpp"

#if FGAM_X86

#include <immintrin.h>

#include "ncc.hpp"
#include "ncc_f64_impl.hpp"
#include "ncc_u8_impl.hpp"

namespace fgam {

FGAM_TARGET("avx2,fma")
Planes pair_planes(const U8Region& g, int np, int lanes, AlignedBuffer<int32_t>& buf) {
  Planes P;
  P.np = np;
  P.lanes = lanes;
  const std::ptrdiff_t cols = planes_cols(g.Wr);
  P.stride = cols * np;
  const int rows = g.Hr + kPadRows;
  int32_t* out = buf.get(static_cast<std::size_t>(rows * P.stride));
  for (int y = 0; y < rows; ++y) {
    const uint8_t* src = g.I + y * g.istride;
    int32_t* dst = out + y * P.stride;
    for (std::ptrdiff_t j = 0; j < cols / lanes; ++j)
      for (int p = 0; p < np; ++p)
        for (int l = 0; l < lanes; l += 8) {
          const uint8_t* s = src + j * lanes + l + 2 * p;
          const __m256i lo =
              _mm256_cvtepu8_epi32(_mm_loadl_epi64(reinterpret_cast<const __m128i*>(s)));
          const __m256i hi =
              _mm256_cvtepu8_epi32(_mm_loadl_epi64(reinterpret_cast<const __m128i*>(s + 1)));
          _mm256_store_si256(reinterpret_cast<__m256i*>(dst + (j * np + p) * lanes + l),
                             _mm256_or_si256(lo, _mm256_slli_epi32(hi, 16)));
        }
  }
  P.data = out;
  return P;
}

// RB output rows x NC vectors of 8 columns per block: each broadcast template word feeds 8
// vpmaddwd, whose image operands are aligned loads at fixed offsets from four row pointers.
FGAM_TARGET("avx2,fma")
void xcorr_u8_avx2(const Planes& P, int Hr, int Wr, const int32_t* Tp, int h, int w, int32_t* C,
                   std::ptrdiff_t cstride) {
  constexpr int RB = 4, NC = 2, L = 8, NP = 4;
  const int Ho = Hr - h + 1, Wo = Wr - w + 1;
  const int w2 = (w + 1) / 2;
  for (int v0 = 0; v0 < Ho; v0 += RB) {
    for (int u0 = 0; u0 < Wo; u0 += L * NC) {
      __m256i acc[RB][NC];
      for (int b = 0; b < RB; ++b)
        for (int c = 0; c < NC; ++c) acc[b][c] = _mm256_setzero_si256();
      for (int r = 0; r < h; ++r) {
        const int32_t* trow = Tp + r * w2;
        const __m256i* q0 =
            reinterpret_cast<const __m256i*>(P.data + (v0 + r) * P.stride + u0 * NP);
        const std::ptrdiff_t rs = P.stride / L;  // vectors per row
        for (int k2 = 0; k2 < w2; ++k2, ++q0) {
          const __m256i t = _mm256_set1_epi32(trow[k2]);
          for (int b = 0; b < RB; ++b)
            for (int c = 0; c < NC; ++c)
              acc[b][c] = _mm256_add_epi32(
                  acc[b][c], _mm256_madd_epi16(_mm256_load_si256(q0 + b * rs + c * NP), t));
        }
      }
      for (int b = 0; b < RB; ++b)
        for (int c = 0; c < NC; ++c)
          _mm256_storeu_si256(reinterpret_cast<__m256i*>(C + (v0 + b) * cstride + u0 + L * c),
                              acc[b][c]);
    }
  }
}

FGAM_TARGET("avx2,fma") void window_sums_avx2(FGAM_WINDOW_SUMS_ARGS) {
  window_sums_impl(g, h, w, S, Q, sstride, scratch);
}

FGAM_TARGET("avx2,fma") long long normalize_u8_avx2(FGAM_NORMALIZE_U8_ARGS) {
  return normalize_u8_impl(Ho, Wo, h, w, C, cstride, S, Q, sstride, st, sqrt_vart, out, ostride);
}

FGAM_TARGET("avx2,fma")
long long ncc_f64_avx2(const double* D, std::ptrdiff_t dstride, int Hr, int Wr, const double* Tc,
                       int h, int w, double sum_tc, double sst, float* out,
                       std::ptrdiff_t ostride) {
  return ncc_f64_impl<vd4, 2>(D, dstride, Hr, Wr, Tc, h, w, sum_tc, sst, out, ostride);
}

}  // namespace fgam

#endif  // FGAM_X86
