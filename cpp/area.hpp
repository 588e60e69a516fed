// The network input: a uint8 image shrunk by integer factors with box averages, as float32.
#pragma once

#include <cstddef>
#include <cstdint>

namespace fgam {

// out[i][j] (Ho x Wo, contiguous; Ho = H / fy, Wo = W / fx) = r / 255 in float32, where r is
// the box average of the fy x fx pixels I[i fy + a][j fx + b] rounded as OpenCV's INTER_AREA
// does for integer factors: the float32 product sum * (1 / (fy fx)), to nearest, ties to even.
// fy * fx <= kMaxAreaFactor keeps the column sums in uint16. `path` (a Path of ncc.hpp) picks
// the AVX2 build where it is kAvx2 or above on x86; every build gives the same bits.
constexpr int kMaxAreaFactor = 257;  // 257 * 255 < 2^16
void area_downscale_u8(const uint8_t* I, std::ptrdiff_t stride, int H, int W, int fy, int fx,
                       float* out, int path);

}  // namespace fgam
