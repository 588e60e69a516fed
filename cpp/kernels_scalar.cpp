// Portable kernels (any architecture; the compiler vectorises them for its baseline: SSE2 on
// x86-64, NEON on aarch64).
#include "ncc.hpp"
#include "ncc_f64_impl.hpp"
#include "ncc_u8_impl.hpp"

namespace fgam {

void xcorr_u8_scalar(const U8Region& g, const int8_t* T, int h, int w, int32_t* C,
                     std::ptrdiff_t cstride) {
  const int Ho = g.Hr - h + 1, Wo = g.Wr - w + 1;
  for (int v = 0; v < Ho; ++v) {
    int32_t* acc = C + v * cstride;
    for (int u = 0; u < Wo; ++u) acc[u] = 0;
    for (int r = 0; r < h; ++r) {
      const uint8_t* row = g.I + (v + r) * g.istride;
      for (int k = 0; k < w; ++k) {
        const int32_t t = T[r * w + k];
        if (t == 0) continue;
        const uint8_t* p = row + k;
        for (int u = 0; u < Wo; ++u) acc[u] += t * static_cast<int32_t>(p[u]);
      }
    }
  }
}

std::vector<int32_t> pair_words(const int8_t* T, int h, int w) {
  const int w2 = (w + 1) / 2;
  std::vector<int32_t> tp(static_cast<std::size_t>(h) * w2, 0);
  for (int r = 0; r < h; ++r)
    for (int k2 = 0; k2 < w2; ++k2) {
      const int k = 2 * k2;
      const uint32_t lo = static_cast<uint16_t>(static_cast<int16_t>(T[r * w + k]));
      const uint32_t hi =
          (k + 1 < w) ? static_cast<uint16_t>(static_cast<int16_t>(T[r * w + k + 1])) : 0u;
      tp[static_cast<std::size_t>(r) * w2 + k2] = static_cast<int32_t>(lo | (hi << 16));
    }
  return tp;
}

std::vector<int32_t> quad_words(const int8_t* T, int h, int w) {
  const int w4p = quad_stride(w);
  std::vector<int32_t> tq(static_cast<std::size_t>(h) * w4p, 0);
  for (int r = 0; r < h; ++r)
    for (int k4 = 0; k4 < w4p; ++k4) {
      uint32_t word = 0;
      for (int b = 0; b < 4; ++b) {
        const int k = 4 * k4 + b;
        if (k < w) word |= static_cast<uint32_t>(static_cast<uint8_t>(T[r * w + k])) << (8 * b);
      }
      tq[static_cast<std::size_t>(r) * w4p + k4] = static_cast<int32_t>(word);
    }
  return tq;
}

void window_sums_scalar(FGAM_WINDOW_SUMS_ARGS) { window_sums_impl(g, h, w, S, Q, sstride, scratch); }

long long normalize_u8_scalar(FGAM_NORMALIZE_U8_ARGS) {
  return normalize_u8_impl(Ho, Wo, h, w, C, cstride, S, Q, sstride, st, sqrt_vart, out, ostride);
}

long long ncc_f64_scalar(const double* D, std::ptrdiff_t dstride, int Hr, int Wr,
                         const double* Tc, int h, int w, double sum_tc, double sst, float* out,
                         std::ptrdiff_t ostride) {
  return ncc_f64_impl<vd2, 4>(D, dstride, Hr, Wr, Tc, h, w, sum_tc, sst, out, ostride);
}

}  // namespace fgam
