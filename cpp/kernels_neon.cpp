// aarch64 dot-product kernel (ARMv8.2 UDOT, run-time detected): each vdotq_u32 adds four
// uint8 x uint8 products into each of 4 uint32 lanes, where the portable kernel, vectorised
// by the compiler, multiplies one pair per lane. Output blocks of 4 rows x 4 vectors (16
// columns) keep 16 accumulators per broadcast template word.
#include "platform.hpp"

#if FGAM_NEON_DOT

#include <arm_neon.h>

#include <cstring>

#include "aligned.hpp"
#include "ncc.hpp"

namespace fgam {

Planes neon_planes(const U8Region& g, AlignedBuffer<int32_t>& buf) {
  Planes P;
  int32_t* out = plane_layout(g, 1, 4, buf, P);
  for (int y = 0; y < g.Hr + kPadRows; ++y) {
    const uint8_t* src = g.I + y * g.istride;
    int32_t* dst = out + y * P.stride;
    for (std::ptrdiff_t x = 0; x < P.stride; ++x) std::memcpy(dst + x, src + x, 4);
  }
  return P;
}

__attribute__((target("arch=armv8.2-a+dotprod"))) void xcorr_u8_neon_dot(
    const Planes& P, int Hr, int Wr, const int32_t* Tq, int h, int w, int32_t* C,
    std::ptrdiff_t cstride) {
  constexpr int RB = 4, NC = 4, L = 4;
  const int Ho = Hr - h + 1, Wo = Wr - w + 1;
  const int w4 = (w + 3) / 4, w4p = quad_stride(w);
  for (int v0 = 0; v0 < Ho; v0 += RB) {
    for (int u0 = 0; u0 < Wo; u0 += L * NC) {
      uint32x4_t acc[RB][NC];
      for (int b = 0; b < RB; ++b)
        for (int c = 0; c < NC; ++c) acc[b][c] = vdupq_n_u32(0);
      for (int r = 0; r < h; ++r) {
        const int32_t* trow = Tq + r * w4p;
        const int32_t* base = P.data + (v0 + r) * P.stride + u0;
        for (int k4 = 0; k4 < w4; ++k4) {
          const uint8x16_t t = vreinterpretq_u8_u32(vdupq_n_u32(static_cast<uint32_t>(trow[k4])));
          const int32_t* q = base + 4 * k4;
          for (int b = 0; b < RB; ++b)
            for (int c = 0; c < NC; ++c)
              acc[b][c] = vdotq_u32(
                  acc[b][c],
                  vld1q_u8(reinterpret_cast<const uint8_t*>(q + b * P.stride + L * c)), t);
        }
      }
      for (int b = 0; b < RB; ++b)
        for (int c = 0; c < NC; ++c)
          vst1q_s32(C + (v0 + b) * cstride + u0 + L * c, vreinterpretq_s32_u32(acc[b][c]));
    }
  }
}

}  // namespace fgam

#endif  // FGAM_NEON_DOT
