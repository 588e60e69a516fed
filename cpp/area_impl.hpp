// The loop of area_downscale_u8, compiled once per instruction set by the wrappers in
// area.cpp (the column sums and the rounding vectorise).
#pragma once

#include <cmath>
#include <cstddef>
#include <cstdint>

#include "platform.hpp"

namespace fgam {

// cs holds W uint16 column sums (scratch). std::nearbyint rounds in the default mode: to
// nearest, ties to even, as OpenCV's cvRound.
static FGAM_ALWAYS_INLINE void area_downscale_impl(const uint8_t* I, std::ptrdiff_t stride,
                                                   int H, int W, int fy, int fx, float* out,
                                                   uint16_t* __restrict cs) {
  const int Ho = H / fy, Wo = W / fx, Wc = Wo * fx;
  const float scale = 1.0f / static_cast<float>(fy * fx);
  const float inv255 = static_cast<float>(1.0 / 255.0);
  for (int i = 0; i < Ho; ++i) {
    const uint8_t* row = I + static_cast<std::ptrdiff_t>(i) * fy * stride;
    for (int x = 0; x < Wc; ++x) cs[x] = row[x];
    for (int a = 1; a < fy; ++a) {
      const uint8_t* r = row + a * stride;
      for (int x = 0; x < Wc; ++x) cs[x] = static_cast<uint16_t>(cs[x] + r[x]);
    }
    float* o = out + static_cast<std::ptrdiff_t>(i) * Wo;
    if (fx == 4) {
      for (int j = 0; j < Wo; ++j) {
        const int s = cs[4 * j] + cs[4 * j + 1] + cs[4 * j + 2] + cs[4 * j + 3];
        o[j] = std::nearbyint(static_cast<float>(s) * scale) * inv255;
      }
    } else {
      for (int j = 0; j < Wo; ++j) {
        int s = 0;
        for (int b = 0; b < fx; ++b) s += cs[j * fx + b];
        o[j] = std::nearbyint(static_cast<float>(s) * scale) * inv255;
      }
    }
  }
}

}  // namespace fgam
