// AVX2 + FMA kernels: 16-bit pairs and vpmaddwd for uint8, 4-wide doubles for float.
#include <immintrin.h>

#include <vector>

#include "ncc.hpp"
#include "ncc_f64_impl.hpp"
#include "ncc_u8_impl.hpp"

namespace fgam {

namespace {
inline std::ptrdiff_t round_up(std::ptrdiff_t x, std::ptrdiff_t m) { return (x + m - 1) / m * m; }
}  // namespace

__attribute__((target("avx2,fma"))) void xcorr_u8_avx2(const uint8_t* I, std::ptrdiff_t istride,
                                                        int Hr, int Wr, const int8_t* T, int h,
                                                        int w, int32_t* C,
                                                        std::ptrdiff_t cstride) {
  const int Ho = Hr - h + 1, Wo = Wr - w + 1;
  const int w2 = (w + 1) / 2;
  // P[y][x] holds the int16 pair (I[y][x], I[y][x + 1]); zero past the region.
  const std::ptrdiff_t pcols = round_up(Wo, 16) + 2 * w2 + 8;
  std::vector<int32_t> P(static_cast<std::size_t>(Hr) * pcols, 0);
  for (int y = 0; y < Hr; ++y) {
    const uint8_t* src = I + y * istride;
    int32_t* dst = P.data() + y * pcols;
    for (int x = 0; x < Wr; ++x) {
      const uint32_t lo = src[x], hi = (x + 1 < Wr) ? src[x + 1] : 0;
      dst[x] = static_cast<int32_t>(lo | (hi << 16));
    }
  }
  std::vector<int32_t> Tp(static_cast<std::size_t>(h) * w2, 0);
  for (int r = 0; r < h; ++r)
    for (int k2 = 0; k2 < w2; ++k2) {
      const int k = 2 * k2;
      const uint16_t lo = static_cast<uint16_t>(static_cast<int16_t>(T[r * w + k]));
      const uint16_t hi =
          (k + 1 < w) ? static_cast<uint16_t>(static_cast<int16_t>(T[r * w + k + 1])) : 0;
      Tp[r * w2 + k2] = static_cast<int32_t>(static_cast<uint32_t>(lo) | (uint32_t(hi) << 16));
    }
  for (int v = 0; v < Ho; ++v) {
    for (int u0 = 0; u0 < Wo; u0 += 16) {
      __m256i a0 = _mm256_setzero_si256(), a1 = _mm256_setzero_si256();
      for (int r = 0; r < h; ++r) {
        const int32_t* prow = P.data() + (v + r) * pcols + u0;
        const int32_t* trow = Tp.data() + r * w2;
        for (int k2 = 0; k2 < w2; ++k2) {
          const __m256i t = _mm256_set1_epi32(trow[k2]);
          const int32_t* p = prow + 2 * k2;
          a0 = _mm256_add_epi32(
              a0, _mm256_madd_epi16(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(p)), t));
          a1 = _mm256_add_epi32(
              a1,
              _mm256_madd_epi16(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(p + 8)), t));
        }
      }
      int32_t* c = C + v * cstride + u0;
      _mm256_storeu_si256(reinterpret_cast<__m256i*>(c), a0);
      _mm256_storeu_si256(reinterpret_cast<__m256i*>(c + 8), a1);
    }
  }
}

__attribute__((target("avx2,fma"))) long long ncc_f64_avx2(
    const double* D, std::ptrdiff_t dstride, int Hr, int Wr, const double* Tc, int h, int w,
    double sum_tc, double sst, float* out, std::ptrdiff_t ostride) {
  return ncc_f64_impl<vd4, 2>(D, dstride, Hr, Wr, Tc, h, w, sum_tc, sst, out, ostride);
}

__attribute__((target("avx2,fma"))) long long normalize_u8_avx2(FGAM_NORMALIZE_U8_ARGS) {
  return normalize_u8_impl(I, istride, Hr, Wr, h, w, C, cstride, st, sqrt_vart, scratch, out, ostride);
}

}  // namespace fgam
