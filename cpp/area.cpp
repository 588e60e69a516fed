// area_downscale_u8: the portable build and, on x86, an AVX2 one.
#include "area.hpp"

#include <cmath>
#include <stdexcept>
#include <vector>

#include "area_impl.hpp"
#include "ncc.hpp"
#include "platform.hpp"

#if FGAM_X86
#include <immintrin.h>
#endif

namespace fgam {

namespace {

void area_scalar(const uint8_t* I, std::ptrdiff_t stride, int H, int W, int fy, int fx,
                 float* out, uint16_t* cs) {
  area_downscale_impl(I, stride, H, W, fy, fx, out, cs);
}

#if FGAM_X86
// 4 x 4 boxes, 8 per step: vpmaddubsw by ones adds the pixel pairs of each of the 4 rows,
// vpmaddwd by ones the pairs of those sums; then the rounding of area_downscale_impl in
// float32 (sum / 16 is exact, vroundps rounds to nearest, ties to even).
FGAM_TARGET("avx2,fma")
void area4x4_avx2(const uint8_t* I, std::ptrdiff_t stride, int H, int W, float* out) {
  const int Ho = H / 4, Wo = W / 4, W8 = Wo / 8 * 8;
  const __m256i ones8 = _mm256_set1_epi8(1), ones16 = _mm256_set1_epi16(1);
  const __m256 sixteenth = _mm256_set1_ps(1.0f / 16.0f);
  const __m256 inv255 = _mm256_set1_ps(static_cast<float>(1.0 / 255.0));
  for (int i = 0; i < Ho; ++i) {
    const uint8_t* r0 = I + static_cast<std::ptrdiff_t>(4 * i) * stride;
    float* o = out + static_cast<std::ptrdiff_t>(i) * Wo;
    for (int j = 0; j < W8; j += 8) {
      __m256i pairs = _mm256_setzero_si256();
      for (int a = 0; a < 4; ++a) {
        const __m256i px =
            _mm256_loadu_si256(reinterpret_cast<const __m256i*>(r0 + a * stride + 4 * j));
        pairs = _mm256_add_epi16(pairs, _mm256_maddubs_epi16(px, ones8));
      }
      const __m256 sum = _mm256_cvtepi32_ps(_mm256_madd_epi16(pairs, ones16));
      const __m256 r = _mm256_round_ps(_mm256_mul_ps(sum, sixteenth),
                                       _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
      _mm256_storeu_ps(o + j, _mm256_mul_ps(r, inv255));
    }
    for (int j = W8; j < Wo; ++j) {
      int s = 0;
      for (int a = 0; a < 4; ++a)
        for (int b = 0; b < 4; ++b) s += r0[a * stride + 4 * j + b];
      o[j] = std::nearbyint(static_cast<float>(s) * (1.0f / 16.0f)) *
             static_cast<float>(1.0 / 255.0);
    }
  }
}

FGAM_TARGET("avx2,fma")
void area_avx2(const uint8_t* I, std::ptrdiff_t stride, int H, int W, int fy, int fx,
               float* out, uint16_t* cs) {
  if (fy == 4 && fx == 4)
    area4x4_avx2(I, stride, H, W, out);
  else
    area_downscale_impl(I, stride, H, W, fy, fx, out, cs);
}
#endif

}  // namespace

void area_downscale_u8(const uint8_t* I, std::ptrdiff_t stride, int H, int W, int fy, int fx,
                       float* out, int path) {
  if (fy < 1 || fx < 1 || static_cast<long long>(fy) * fx > kMaxAreaFactor || H < fy || W < fx)
    throw std::invalid_argument("area_downscale_u8: bad factors for the image");
  std::vector<uint16_t> cs(static_cast<std::size_t>(W));
#if FGAM_X86
  if (path != kScalar && path != kNeonDot && path_supported(kAvx2)) {
    area_avx2(I, stride, H, W, fy, fx, out, cs.data());
    return;
  }
#endif
  (void)path;
  area_scalar(I, stride, H, W, fy, fx, out, cs.data());
}

}  // namespace fgam
