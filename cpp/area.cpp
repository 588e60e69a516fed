// area_downscale_u8: the portable build and, on x86, an AVX2 one.
#include "area.hpp"

#include <stdexcept>
#include <vector>

#include "area_impl.hpp"
#include "ncc.hpp"
#include "platform.hpp"

namespace fgam {

namespace {

void area_scalar(const uint8_t* I, std::ptrdiff_t stride, int H, int W, int fy, int fx,
                 float* out, uint16_t* cs) {
  area_downscale_impl(I, stride, H, W, fy, fx, out, cs);
}

#if FGAM_X86
FGAM_TARGET("avx2,fma")
void area_avx2(const uint8_t* I, std::ptrdiff_t stride, int H, int W, int fy, int fx,
               float* out, uint16_t* cs) {
  area_downscale_impl(I, stride, H, W, fy, fx, out, cs);
}
#endif

}  // namespace

void area_downscale_u8(const uint8_t* I, std::ptrdiff_t stride, int H, int W, int fy, int fx,
                       float* out, int path) {
  if (fy < 1 || fx < 1 || fy * fx > kMaxAreaFactor || H < fy || W < fx)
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
