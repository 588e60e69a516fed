// AVX-512 kernels: vpdpbusd (VNNI) for uint8 x int8, 8-wide doubles for float.
#include <immintrin.h>

#include <cstdlib>
#include <cstring>
#include <new>
#include <memory>

#include "ncc.hpp"
#include "ncc_f64_impl.hpp"
#include "ncc_u8_impl.hpp"

namespace fgam {

namespace {
inline std::ptrdiff_t round_up(std::ptrdiff_t x, std::ptrdiff_t m) { return (x + m - 1) / m * m; }

struct FreeDeleter {
  void operator()(void* p) const { std::free(p); }
};
}  // namespace

// Q[s][y][x] holds the 4 bytes I[y][x + 4 s .. x + 4 s + 3], for s = 0..3: four shifted copies
// so that every 64-byte load of the inner loop is aligned (line-crossing loads are slow).
// Output rows are done RB at a time so each broadcast template word feeds RB dot products
// (enough independent accumulators to hide the latency of vpdpbusd).
template <int RB>
__attribute__((target("avx512f,avx512bw,avx512vnni"))) static void xcorr_vnni_rb(
    const uint8_t* I, std::ptrdiff_t istride, int Hr, int Wr, const int8_t* T, int h, int w,
    int32_t* C, std::ptrdiff_t cstride) {
  const int Ho = Hr - h + 1, Wo = Wr - w + 1;
  const int w4 = (w + 3) / 4;
  const int w16 = (w4 + 3) / 4;  // 16-column groups of the template
  const std::ptrdiff_t qcols = round_up(Wo, 16) + 16 * w16;
  const std::ptrdiff_t qrows = round_up(Ho, RB) + h - 1;
  const std::size_t plane = static_cast<std::size_t>(qrows) * qcols;
  std::unique_ptr<int32_t, FreeDeleter> qbuf(
      static_cast<int32_t*>(std::aligned_alloc(64, 4 * plane * sizeof(int32_t))));
  if (!qbuf) throw std::bad_alloc();
  int32_t* Q = qbuf.get();
  for (int s = 0; s < 4; ++s) {
    for (std::ptrdiff_t y = 0; y < qrows; ++y) {
      int32_t* dst = Q + s * plane + y * qcols;
      if (y >= Hr) {
        std::memset(dst, 0, static_cast<std::size_t>(qcols) * sizeof(int32_t));
        continue;
      }
      const uint8_t* src = I + y * istride + 4 * s;
      for (std::ptrdiff_t x = 0; x < qcols; x += 16) {
        const uint8_t* p = src + x;
        __m512i b0 = _mm512_cvtepu8_epi32(_mm_loadu_si128(reinterpret_cast<const __m128i*>(p)));
        __m512i b1 =
            _mm512_cvtepu8_epi32(_mm_loadu_si128(reinterpret_cast<const __m128i*>(p + 1)));
        __m512i b2 =
            _mm512_cvtepu8_epi32(_mm_loadu_si128(reinterpret_cast<const __m128i*>(p + 2)));
        __m512i b3 =
            _mm512_cvtepu8_epi32(_mm_loadu_si128(reinterpret_cast<const __m128i*>(p + 3)));
        b1 = _mm512_slli_epi32(b1, 8);
        b2 = _mm512_slli_epi32(b2, 16);
        b3 = _mm512_slli_epi32(b3, 24);
        _mm512_store_si512(dst + x, _mm512_or_si512(_mm512_or_si512(b0, b1),
                                                    _mm512_or_si512(b2, b3)));
      }
    }
  }
  // Template words: Tq[r][k4] = T[r][4 k4 .. 4 k4 + 3], zero past w.
  const int w4p = 4 * w16;
  std::unique_ptr<int32_t, FreeDeleter> tbuf(static_cast<int32_t*>(
      std::aligned_alloc(64, round_up(static_cast<std::ptrdiff_t>(h) * w4p * 4, 64))));
  if (!tbuf) throw std::bad_alloc();
  int32_t* Tq = tbuf.get();
  for (int r = 0; r < h; ++r)
    for (int k4 = 0; k4 < w4p; ++k4) {
      uint32_t word = 0;
      for (int b = 0; b < 4; ++b) {
        const int k = 4 * k4 + b;
        if (k < w) word |= static_cast<uint32_t>(static_cast<uint8_t>(T[r * w + k])) << (8 * b);
      }
      Tq[r * w4p + k4] = static_cast<int32_t>(word);
    }
  for (int v0 = 0; v0 < Ho; v0 += RB) {
    for (int u0 = 0; u0 < Wo; u0 += 16) {
      __m512i acc[RB];
      for (int b = 0; b < RB; ++b) acc[b] = _mm512_setzero_si512();
      for (int r = 0; r < h; ++r) {
        const int32_t* trow = Tq + r * w4p;
        for (int k4 = 0; k4 < w4; ++k4) {
          const __m512i t = _mm512_set1_epi32(trow[k4]);
          const int32_t* q = Q + (k4 & 3) * plane + (v0 + r) * qcols + u0 + 16 * (k4 >> 2);
          for (int b = 0; b < RB; ++b)
            acc[b] = _mm512_dpbusd_epi32(acc[b], _mm512_load_si512(q + b * qcols), t);
        }
      }
      for (int b = 0; b < RB; ++b) _mm512_storeu_si512(C + (v0 + b) * cstride + u0, acc[b]);
    }
  }
}

void xcorr_u8_vnni(const uint8_t* I, std::ptrdiff_t istride, int Hr, int Wr, const int8_t* T,
                   int h, int w, int32_t* C, std::ptrdiff_t cstride) {
  xcorr_vnni_rb<8>(I, istride, Hr, Wr, T, h, w, C, cstride);
}

__attribute__((target("avx512f,avx512bw,avx512vnni,avx2,fma"))) long long ncc_f64_avx512(
    const double* D, std::ptrdiff_t dstride, int Hr, int Wr, const double* Tc, int h, int w,
    double sum_tc, double sst, float* out, std::ptrdiff_t ostride) {
  return ncc_f64_impl<vd8, 2>(D, dstride, Hr, Wr, Tc, h, w, sum_tc, sst, out, ostride);
}


// Inclusive prefix sum of the 16 lanes.
__attribute__((target("avx512f"))) static inline __m512i prefix16(__m512i x) {
  const __m512i z = _mm512_setzero_si512();
  x = _mm512_add_epi32(x, _mm512_alignr_epi32(x, z, 15));
  x = _mm512_add_epi32(x, _mm512_alignr_epi32(x, z, 14));
  x = _mm512_add_epi32(x, _mm512_alignr_epi32(x, z, 12));
  return _mm512_add_epi32(x, _mm512_alignr_epi32(x, z, 8));
}

// Same arithmetic as normalize_u8_impl, 16 windows per step; window sums from prefix sums.
__attribute__((target("avx512f,avx512bw,avx512dq,avx512vl"))) long long normalize_u8_avx512(
    FGAM_NORMALIZE_U8_ARGS) {
  constexpr int L = 16;
  const int Ho = Hr - h + 1, Wo = Wr - w + 1;
  const int ccols = static_cast<int>(round_up(Wr + L, L));
  int32_t* __restrict cs = scratch;
  int32_t* __restrict cq = cs + ccols;
  int32_t* __restrict ps = cq + ccols;  // ccols + 1 prefix sums each
  int32_t* __restrict pq = ps + ccols + L;
  for (int x = 0; x < ccols; ++x) cs[x] = cq[x] = 0;
  for (int r = 0; r < h - 1; ++r) {
    const uint8_t* row = I + r * istride;
    for (int x = 0; x < Wr; ++x) {
      const int32_t p = row[x];
      cs[x] += p;
      cq[x] += p * p;
    }
  }
  const __m512i last = _mm512_set1_epi32(15);
  const __m512d vn = _mm512_set1_pd(static_cast<double>(h) * w);
  const __m512d vst = _mm512_set1_pd(static_cast<double>(st));
  const __m512d v128 = _mm512_set1_pd(128.0);
  const __m512d vflat = _mm512_set1_pd(kFlatRel * kFlatRel);
  const __m512d vart = _mm512_set1_pd(sqrt_vart * sqrt_vart);
  const __m512d half_d = _mm512_set1_pd(0.5);
  const __m512d three_halves = _mm512_set1_pd(1.5);
  const __m512d one = _mm512_set1_pd(1.0);
  const __m512d zero = _mm512_setzero_pd();
  long long nonflat = 0;
  for (int v = 0; v < Ho; ++v) {
    const uint8_t* add = I + (v + h - 1) * istride;
    for (int x = 0; x < Wr; ++x) {
      const int32_t p = add[x];
      cs[x] += p;
      cq[x] += p * p;
    }
    const int32_t* c = C + v * cstride;
    float* o = out + v * ostride;
    // Prefix sums of the column sums (wrapping int32: differences below 2^31 stay exact).
    __m512i carry_s = _mm512_setzero_si512(), carry_q = _mm512_setzero_si512();
    ps[0] = pq[0] = 0;
    for (int x0 = 0; x0 < ccols; x0 += L) {
      const __m512i a = prefix16(_mm512_loadu_si512(cs + x0));
      const __m512i b = prefix16(_mm512_loadu_si512(cq + x0));
      const __m512i sa = _mm512_add_epi32(a, carry_s), sb = _mm512_add_epi32(b, carry_q);
      _mm512_storeu_si512(ps + x0 + 1, sa);
      _mm512_storeu_si512(pq + x0 + 1, sb);
      carry_s = _mm512_permutexvar_epi32(last, sa);
      carry_q = _mm512_permutexvar_epi32(last, sb);
    }
    for (int u0 = 0; u0 < Wo; u0 += L) {
      const __m512i si =
          _mm512_sub_epi32(_mm512_loadu_si512(ps + u0 + w), _mm512_loadu_si512(ps + u0));
      const __m512i sq =
          _mm512_sub_epi32(_mm512_loadu_si512(pq + u0 + w), _mm512_loadu_si512(pq + u0));
      const __m512i cc = _mm512_loadu_si512(c + u0);
      const int lanes = Wo - u0 < L ? Wo - u0 : L;
      const __mmask16 valid = static_cast<__mmask16>((1u << lanes) - 1u);
      __m256 half[2];
      __mmask8 okm[2];
      for (int part = 0; part < 2; ++part) {
        const __m256i s32 = part ? _mm512_extracti64x4_epi64(si, 1) : _mm512_castsi512_si256(si);
        const __m256i q32 = part ? _mm512_extracti64x4_epi64(sq, 1) : _mm512_castsi512_si256(sq);
        const __m256i c32 = part ? _mm512_extracti64x4_epi64(cc, 1) : _mm512_castsi512_si256(cc);
        const __m512d s = _mm512_cvtepi32_pd(s32), q = _mm512_cvtepi32_pd(q32);
        const __m512d cd = _mm512_cvtepi32_pd(c32);
        const __m512d ss = _mm512_mul_pd(s, s);
        const __m512d vari = _mm512_sub_pd(_mm512_mul_pd(vn, q), ss);  // exact integers
        const __m512d num =
            _mm512_sub_pd(_mm512_mul_pd(vn, _mm512_fmadd_pd(v128, s, cd)), _mm512_mul_pd(vst, s));
        const __mmask8 ok = _mm512_cmp_pd_mask(vari, _mm512_mul_pd(vflat, ss), _CMP_GT_OQ) &
                            _mm512_cmp_pd_mask(vari, zero, _CMP_GT_OQ);
        // 1 / sqrt(vart * vari) from a 14-bit estimate and one Newton step (relative error
        // < 1e-8, far below the final float32 rounding; cheaper than sqrt and divide).
        const __m512d x = _mm512_mul_pd(vart, _mm512_mask_mov_pd(one, ok, vari));
        __m512d y = _mm512_rsqrt14_pd(x);
        y = _mm512_mul_pd(y, _mm512_fnmadd_pd(_mm512_mul_pd(half_d, x), _mm512_mul_pd(y, y),
                                              three_halves));
        half[part] = _mm512_cvtpd_ps(_mm512_maskz_mul_pd(ok, num, y));
        okm[part] = ok;
      }
      const __m512 res = _mm512_insertf32x8(_mm512_castps256_ps512(half[0]), half[1], 1);
      const __mmask16 ok16 = static_cast<__mmask16>((okm[1] << 8) | okm[0]) & valid;
      nonflat += __builtin_popcount(static_cast<unsigned>(ok16));
      _mm512_mask_storeu_ps(o + u0, valid, res);
    }
    const uint8_t* sub = I + v * istride;
    for (int x = 0; x < Wr; ++x) {
      const int32_t p = sub[x];
      cs[x] -= p;
      cq[x] -= p * p;
    }
  }
  return nonflat;
}

}  // namespace fgam
