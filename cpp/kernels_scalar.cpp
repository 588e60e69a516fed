// Baseline kernels (any x86-64; the compiler may use SSE2).
#include "ncc.hpp"
#include "ncc_f64_impl.hpp"
#include "ncc_u8_impl.hpp"

namespace fgam {

void xcorr_u8_scalar(const uint8_t* I, std::ptrdiff_t istride, int Hr, int Wr, const int8_t* T,
                     int h, int w, int32_t* C, std::ptrdiff_t cstride) {
  const int Ho = Hr - h + 1, Wo = Wr - w + 1;
  for (int v = 0; v < Ho; ++v) {
    int32_t* acc = C + v * cstride;
    for (int u = 0; u < Wo; ++u) acc[u] = 0;
    for (int r = 0; r < h; ++r) {
      const uint8_t* row = I + (v + r) * istride;
      for (int k = 0; k < w; ++k) {
        const int32_t t = T[r * w + k];
        if (t == 0) continue;
        const uint8_t* p = row + k;
        for (int u = 0; u < Wo; ++u) acc[u] += t * static_cast<int32_t>(p[u]);
      }
    }
  }
}

long long ncc_f64_scalar(const double* D, std::ptrdiff_t dstride, int Hr, int Wr,
                         const double* Tc, int h, int w, double sum_tc, double sst, float* out,
                         std::ptrdiff_t ostride) {
  return ncc_f64_impl<vd2, 4>(D, dstride, Hr, Wr, Tc, h, w, sum_tc, sst, out, ostride);
}

long long normalize_u8_scalar(FGAM_NORMALIZE_U8_ARGS) {
  return normalize_u8_impl(I, istride, Hr, Wr, h, w, C, cstride, st, sqrt_vart, scratch, out, ostride);
}

}  // namespace fgam
