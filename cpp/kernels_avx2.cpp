// AVX2 + FMA kernels: vpmaddubsw + vpmaddwd for uint8, 4-wide doubles for float.
//
// The uint8 kernel emulates vpdpbusd: vpmaddubsw multiplies 32 pixel bytes by 32 template
// bytes and adds adjacent products into 16-bit lanes, vpmaddwd by ones adds those pairs into
// 32-bit lanes, vpaddd accumulates: three uops per 32 products on ports 0, 1 and 5, against
// vpmaddwd on 16-bit pairs (two uops per 16 products). vpmaddubsw saturates its 16-bit sums,
// which stay exact only while each byte pair of the template holds at most 128 in either sign
// (255 * 128 < 2^15); avx2_template moves the excess of the few pairs that hold more into
// sparse residual words, matched in the same way. Each broadcast template word feeds 4 to 12 blocks
// (4 output rows x 1 to 3 vectors of 8 columns; the last Ho % 4 rows one at a time), whose pixel
// operands are aligned loads at fixed offsets. Those 12 accumulators, the word and the ones fill
// 14 of the 16 ymm registers: FGAM_OPAQUE keeps GCC from carrying loads across the taps, which
// spilled them (about 18% of the kernel's time on a 100x100 ROI).
#include "platform.hpp"

#if FGAM_X86

#include <immintrin.h>

#include "aligned.hpp"
#include "ncc.hpp"
#include "ncc_f64_impl.hpp"
#include "ncc_u8_impl.hpp"

namespace fgam {

FGAM_TARGET("avx2,fma")
Planes pair_planes(const U8Region& g, int np, int lanes, AlignedBuffer<int32_t>& buf) {
  Planes P;
  int32_t* out = plane_layout(g, np, lanes, buf, P);
  const std::ptrdiff_t blocks = planes_cols(g.Wr) / lanes;
  for (int y = 0; y < g.Hr + kPadRows; ++y) {
    const uint8_t* src = g.I + y * g.istride;
    int32_t* dst = out + y * P.stride;
    for (std::ptrdiff_t j = 0; j < blocks; ++j)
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
  return P;
}

// Quad words of 8 columns: lane l of plane p holds the bytes I[y][x + 4p .. x + 4p + 3]. The
// 16 bytes from x + 4p, in both 128-bit halves, give all 8 words in one byte shuffle (the row
// is readable that far: its stride exceeds the planes' columns by more than 16).
FGAM_TARGET("avx2,fma")
Planes avx2_planes(const U8Region& g, AlignedBuffer<int32_t>& buf) {
  constexpr int NP = 2, L = 8;
  Planes P;
  int32_t* out = plane_layout(g, NP, L, buf, P);
  const std::ptrdiff_t words = planes_cols(g.Wr) * NP;  // one row of all planes
  const __m256i quads = _mm256_setr_epi8(0, 1, 2, 3, 1, 2, 3, 4, 2, 3, 4, 5, 3, 4, 5, 6,  //
                                         4, 5, 6, 7, 5, 6, 7, 8, 6, 7, 8, 9, 7, 8, 9, 10);
  for (std::ptrdiff_t y = 0; y < g.Hr + kPadRows; ++y)
    for (std::ptrdiff_t i = 0; i < words; i += L) {
      // Block j = i / (NP L), plane p = (i / L) % NP: source column j L + 4 p.
      const uint8_t* s = g.I + y * g.istride + (i / (NP * L)) * L + 4 * ((i / L) % NP);
      const __m256i b =
          _mm256_broadcastsi128_si256(_mm_loadu_si128(reinterpret_cast<const __m128i*>(s)));
      _mm256_store_si256(reinterpret_cast<__m256i*>(out + y * P.stride + i),
                         _mm256_shuffle_epi8(b, quads));
    }
  return P;
}

namespace {

// acc[b][c] += dot4(pixels at q + b rows + c vectors, t) for the RB x NC block.
template <int RB, int NC>
FGAM_TARGET("avx2,fma") FGAM_ALWAYS_INLINE void dot_block(__m256i (&acc)[RB][NC], const __m256i* q,
                                                         std::ptrdiff_t rs, __m256i t,
                                                         __m256i ones) {
  for (int b = 0; b < RB; ++b)
    for (int c = 0; c < NC; ++c) {
      const __m256i x = _mm256_load_si256(q + b * rs + 2 * c);
      acc[b][c] = _mm256_add_epi32(acc[b][c], _mm256_madd_epi16(_mm256_maddubs_epi16(x, t), ones));
    }
}

}  // namespace

// One block of RB output rows x NC vectors of 8 columns from (v0, u0): every template word
// broadcast once and used on the RB x NC pixel vectors beside it.
template <int RB, int NC>
FGAM_TARGET("avx2,fma")
FGAM_NOINLINE void xcorr_avx2_block(const Planes& P, const Avx2Template& t, int h, int w, int v0,
                                    int u0, int32_t* C, std::ptrdiff_t cstride) {
  constexpr int NP = 2, L = 8;
  const int w4 = (w + 3) / 4, w4p = quad_stride(w);
  const std::ptrdiff_t rs = P.stride / L;  // vectors per row
  const __m256i ones = _mm256_set1_epi16(1);
  __m256i acc[RB][NC];
  for (int b = 0; b < RB; ++b)
    for (int c = 0; c < NC; ++c) acc[b][c] = _mm256_setzero_si256();
  const __m256i* block = reinterpret_cast<const __m256i*>(P.data + v0 * P.stride + u0 * NP);
  for (int r = 0; r < h; ++r) {
    const int32_t* trow = t.words.data() + r * w4p;
    const __m256i* q = block + r * rs;
    for (int k4 = 0; k4 < w4; ++k4, ++q) {
      FGAM_OPAQUE(q);
      dot_block<RB, NC>(acc, q, rs, _mm256_set1_epi32(trow[k4]), ones);
    }
  }
  const std::size_t nres = t.resid.size() / 3;
  for (std::size_t e = 0; e < nres; ++e) {
    const int32_t* rk = t.resid.data() + 3 * e;
    dot_block<RB, NC>(acc, block + rk[0] * rs + rk[1], rs, _mm256_set1_epi32(rk[2]), ones);
  }
  for (int b = 0; b < RB; ++b)
    for (int c = 0; c < NC; ++c)
      _mm256_storeu_si256(reinterpret_cast<__m256i*>(C + (v0 + b) * cstride + u0 + L * c),
                          acc[b][c]);
}

// Blocks of RB rows (the last rows one at a time) across the output in blocks of NC vectors.
template <int RB, int NC>
void xcorr_avx2_nc(const Planes& P, int Hr, int Wr, const Avx2Template& t, int h, int w,
                   int32_t* C, std::ptrdiff_t cstride) {
  const int Ho = Hr - h + 1, Wo = Wr - w + 1;
  const int full = Ho / RB * RB;
  for (int u0 = 0; u0 < Wo; u0 += 8 * NC) {
    for (int v0 = 0; v0 < full; v0 += RB) xcorr_avx2_block<RB, NC>(P, t, h, w, v0, u0, C, cstride);
    for (int v0 = full; v0 < Ho; ++v0) xcorr_avx2_block<1, NC>(P, t, h, w, v0, u0, C, cstride);
  }
}

// Blocks of 1, 2 or 3 vectors across, whichever covers the output row with the fewest
// (ties: the wider block, whose broadcast template words feed more products).
void xcorr_u8_avx2(const Planes& P, int Hr, int Wr, const Avx2Template& t, int h, int w,
                   int32_t* C, std::ptrdiff_t cstride) {
  const int Wo = Wr - w + 1;
  const int v1 = (Wo + 7) / 8, v2 = (Wo + 15) / 16 * 2, v3 = (Wo + 23) / 24 * 3;
  if (v3 <= v2 && v3 <= v1)
    xcorr_avx2_nc<4, 3>(P, Hr, Wr, t, h, w, C, cstride);
  else if (v2 <= v1)
    xcorr_avx2_nc<4, 2>(P, Hr, Wr, t, h, w, C, cstride);
  else
    xcorr_avx2_nc<4, 1>(P, Hr, Wr, t, h, w, C, cstride);
}

FGAM_TARGET("avx2,fma") void window_sums_avx2(FGAM_WINDOW_SUMS_ARGS) {
  window_sums_impl(g, h, w, S, Q, sstride, scratch);
}

FGAM_TARGET("avx2,fma") long long normalize_u8_avx2(FGAM_NORMALIZE_U8_ARGS) {
  return normalize_u8_impl(Ho, Wo, h, w, C, cstride, S, Q, sstride, offset, st, sqrt_vart, out,
                           ostride);
}

FGAM_TARGET("avx2,fma")
long long ncc_f64_avx2(const double* D, std::ptrdiff_t dstride, int Hr, int Wr, const double* Tc,
                       int h, int w, double sum_tc, double sst, float* out,
                       std::ptrdiff_t ostride) {
  return ncc_f64_impl<vd4, 2>(D, dstride, Hr, Wr, Tc, h, w, sum_tc, sst, out, ostride);
}

}  // namespace fgam

#endif  // FGAM_X86
