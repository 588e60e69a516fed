// AVX-512 kernels: vpdpbusd (VNNI) and vpmaddwd (BW, for CPUs without VNNI) for uint8,
// 8-wide doubles for float, and the normalisation of the uint8 path.
#include "platform.hpp"

#if FGAM_X86

#include <immintrin.h>

#include <cmath>

#include "aligned.hpp"
#include "ncc.hpp"
#include "ncc_f64_impl.hpp"
#include "ncc_u8_impl.hpp"

namespace fgam {

namespace {

// The 16 bytes at p, widened to 16 x int32.
FGAM_TARGET("avx512f,avx512bw") FGAM_ALWAYS_INLINE __m512i widen16(const uint8_t* p) {
  return _mm512_cvtepu8_epi32(_mm_loadu_si128(reinterpret_cast<const __m128i*>(p)));
}

}  // namespace

// Quad words of 16 columns: lane l of plane s holds the bytes I[y][x + 4s .. x + 4s + 3].
FGAM_TARGET("avx512f,avx512bw")
Planes quad_planes(const U8Region& g, AlignedBuffer<int32_t>& buf) {
  constexpr int NP = 4, L = 16;
  Planes P;
  int32_t* out = plane_layout(g, NP, L, buf, P);
  const std::ptrdiff_t words = planes_cols(g.Wr) * NP;  // one row of all planes
  for (std::ptrdiff_t y = 0; y < g.Hr + kPadRows; ++y)
    for (std::ptrdiff_t i = 0; i < words; i += L) {
      // Block j = i / (NP L), plane s = (i / L) % NP: source column j L + 4 s.
      const uint8_t* p = g.I + y * g.istride + (i / (NP * L)) * L + 4 * ((i / L) % NP);
      __m512i word = widen16(p);
      for (int b = 1; b < 4; ++b)
        word = _mm512_or_si512(word, _mm512_slli_epi32(widen16(p + b), 8 * b));
      _mm512_store_si512(out + y * P.stride + i, word);
    }
  return P;
}

// Output rows RB at a time so each broadcast template word feeds RB dot products (enough
// independent accumulators to hide the latency of vpdpbusd).
FGAM_TARGET("avx512f,avx512bw,avx512vnni")
void xcorr_u8_vnni(const Planes& Q, int Hr, int Wr, const int32_t* Tq, int h, int w, int32_t* C,
                   std::ptrdiff_t cstride) {
  constexpr int RB = 8, L = 16, NP = 4;
  const int Ho = Hr - h + 1, Wo = Wr - w + 1;
  const int w4 = (w + 3) / 4, w4p = quad_stride(w);
  const std::ptrdiff_t rs = Q.stride / L;  // vectors per row
  for (int v0 = 0; v0 < Ho; v0 += RB) {
    for (int u0 = 0; u0 < Wo; u0 += L) {
      __m512i acc[RB];
      for (int b = 0; b < RB; ++b) acc[b] = _mm512_setzero_si512();
      for (int r = 0; r < h; ++r) {
        const int32_t* trow = Tq + r * w4p;
        const __m512i* q = reinterpret_cast<const __m512i*>(Q.data + (v0 + r) * Q.stride + u0 * NP);
        for (int k4 = 0; k4 < w4; ++k4, ++q) {
          const __m512i t = _mm512_set1_epi32(trow[k4]);
          for (int b = 0; b < RB; ++b)
            acc[b] = _mm512_dpbusd_epi32(acc[b], _mm512_load_si512(q + b * rs), t);
        }
      }
      for (int b = 0; b < RB; ++b) _mm512_storeu_si512(C + (v0 + b) * cstride + u0, acc[b]);
    }
  }
}

// vpmaddwd on 16-bit pairs, 16 lanes: RB rows x NC vectors per block.
FGAM_TARGET("avx512f,avx512bw")
void xcorr_u8_avx512bw(const Planes& P, int Hr, int Wr, const int32_t* Tp, int h, int w,
                       int32_t* C, std::ptrdiff_t cstride) {
  constexpr int RB = 4, NC = 2, L = 16, NP = 8;
  const int Ho = Hr - h + 1, Wo = Wr - w + 1;
  const int w2 = (w + 1) / 2;
  const std::ptrdiff_t rs = P.stride / L;  // vectors per row
  for (int v0 = 0; v0 < Ho; v0 += RB) {
    for (int u0 = 0; u0 < Wo; u0 += L * NC) {
      __m512i acc[RB][NC];
      for (int b = 0; b < RB; ++b)
        for (int c = 0; c < NC; ++c) acc[b][c] = _mm512_setzero_si512();
      for (int r = 0; r < h; ++r) {
        const int32_t* trow = Tp + r * w2;
        const __m512i* q = reinterpret_cast<const __m512i*>(P.data + (v0 + r) * P.stride + u0 * NP);
        for (int k2 = 0; k2 < w2; ++k2, ++q) {
          const __m512i t = _mm512_set1_epi32(trow[k2]);
          for (int b = 0; b < RB; ++b)
            for (int c = 0; c < NC; ++c)
              acc[b][c] = _mm512_add_epi32(
                  acc[b][c], _mm512_madd_epi16(_mm512_load_si512(q + b * rs + c * NP), t));
        }
      }
      for (int b = 0; b < RB; ++b)
        for (int c = 0; c < NC; ++c)
          _mm512_storeu_si512(C + (v0 + b) * cstride + u0 + L * c, acc[b][c]);
    }
  }
}

FGAM_TARGET("avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")
long long ncc_f64_avx512(const double* D, std::ptrdiff_t dstride, int Hr, int Wr,
                         const double* Tc, int h, int w, double sum_tc, double sst, float* out,
                         std::ptrdiff_t ostride) {
  return ncc_f64_impl<vd8, 2>(D, dstride, Hr, Wr, Tc, h, w, sum_tc, sst, out, ostride);
}

namespace {

// Inclusive prefix sum of the 16 lanes.
FGAM_TARGET("avx512f") inline __m512i prefix16(__m512i x) {
  const __m512i z = _mm512_setzero_si512();
  x = _mm512_add_epi32(x, _mm512_alignr_epi32(x, z, 15));
  x = _mm512_add_epi32(x, _mm512_alignr_epi32(x, z, 14));
  x = _mm512_add_epi32(x, _mm512_alignr_epi32(x, z, 12));
  return _mm512_add_epi32(x, _mm512_alignr_epi32(x, z, 8));
}

}  // namespace

// As window_sums_impl, with the prefix sums 16 lanes at a time; writes round_up(Wo, 16)
// columns.
FGAM_TARGET("avx512f,avx512bw,avx512dq,avx512vl")
void window_sums_avx512(FGAM_WINDOW_SUMS_ARGS) {
  constexpr int L = 16;
  const int Ho = g.Hr - h + 1, Wo = g.Wr - w + 1, Wr = g.Wr;
  const int ccols = static_cast<int>(round_up(Wr + 1, L));  // > Wr: the prefix sums reach Wr
  int32_t* __restrict cs = scratch;
  int32_t* __restrict cq = cs + ccols;
  int32_t* __restrict ps = cq + ccols;  // ccols + L each
  int32_t* __restrict pq = ps + ccols + L;
  for (int x = 0; x < ccols; ++x) cs[x] = cq[x] = 0;
  for (int x = 0; x < ccols + L; ++x) ps[x] = pq[x] = 0;
  for (int r = 0; r < h - 1; ++r) add_row<1>(g.I + r * g.istride, Wr, cs, cq);
  const __m512i last = _mm512_set1_epi32(15);
  for (int v = 0; v < Ho; ++v) {
    add_row<1>(g.I + (v + h - 1) * g.istride, Wr, cs, cq);
    // Wrapping int32: differences below 2^31 stay exact.
    __m512i carry_s = _mm512_setzero_si512(), carry_q = _mm512_setzero_si512();
    for (int x0 = 0; x0 < ccols; x0 += L) {
      const __m512i a = prefix16(_mm512_loadu_si512(cs + x0));
      const __m512i b = prefix16(_mm512_loadu_si512(cq + x0));
      const __m512i sa = _mm512_add_epi32(a, carry_s), sb = _mm512_add_epi32(b, carry_q);
      _mm512_storeu_si512(ps + x0 + 1, sa);
      _mm512_storeu_si512(pq + x0 + 1, sb);
      carry_s = _mm512_permutexvar_epi32(last, sa);
      carry_q = _mm512_permutexvar_epi32(last, sb);
    }
    int32_t* s = S + v * sstride;
    int32_t* q = Q + v * sstride;
    for (int u0 = 0; u0 < Wo; u0 += L) {
      _mm512_storeu_si512(s + u0, _mm512_sub_epi32(_mm512_loadu_si512(ps + u0 + w),
                                                   _mm512_loadu_si512(ps + u0)));
      _mm512_storeu_si512(q + u0, _mm512_sub_epi32(_mm512_loadu_si512(pq + u0 + w),
                                                   _mm512_loadu_si512(pq + u0)));
    }
    add_row<-1>(g.I + v * g.istride, Wr, cs, cq);
  }
}

// Y = 1 / sqrt(n Q - S^2) per window (0 where the window is flat, as normalize_u8_impl
// decides), from a 14-bit estimate and two Newton steps (relative error a few 1e-16). It
// depends on the window only, so the templates of one shape share it.
FGAM_TARGET("avx512f,avx512bw,avx512dq,avx512vl")
void inv_root_var_avx512(int Ho, int Wo, int h, int w, const int32_t* S, const int32_t* Q,
                         std::ptrdiff_t sstride, double* Y) {
  const __m512d vn = _mm512_set1_pd(static_cast<double>(h) * w);
  const __m512d vflat = _mm512_set1_pd(kFlatRel * kFlatRel);
  const __m512d half_d = _mm512_set1_pd(0.5), three_halves = _mm512_set1_pd(1.5);
  const __m512d one = _mm512_set1_pd(1.0), zero = _mm512_setzero_pd();
  const std::ptrdiff_t wo16 = round_up(Wo, 16);
  for (int v = 0; v < Ho; ++v)
    for (int u0 = 0; u0 < wo16; u0 += 8) {
      const std::ptrdiff_t i = v * sstride + u0;
      const __m512d s = _mm512_cvtepi32_pd(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(S + i)));
      const __m512d q = _mm512_cvtepi32_pd(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(Q + i)));
      const __m512d ss = _mm512_mul_pd(s, s);
      const __m512d vari = _mm512_sub_pd(_mm512_mul_pd(vn, q), ss);  // exact integers
      const __mmask8 ok = _mm512_cmp_pd_mask(vari, _mm512_mul_pd(vflat, ss), _CMP_GT_OQ) &
                          _mm512_cmp_pd_mask(vari, zero, _CMP_GT_OQ);
      const __m512d x = _mm512_mask_mov_pd(one, ok, vari);
      const __m512d hx = _mm512_mul_pd(half_d, x);
      __m512d y = _mm512_rsqrt14_pd(x);
      y = _mm512_mul_pd(y, _mm512_fnmadd_pd(hx, _mm512_mul_pd(y, y), three_halves));
      y = _mm512_mul_pd(y, _mm512_fnmadd_pd(hx, _mm512_mul_pd(y, y), three_halves));
      _mm512_storeu_pd(Y + i, _mm512_maskz_mov_pd(ok, y));
    }
}

// The values of normalize_u8_impl, bit for bit, 16 windows per step, from Y of
// inv_root_var_avx512: r = num Y / sqrt_vart (relative error a few 1e-16); where a float32
// rounding boundary lies within 1e-13 of r (about one window in 10^6), the lane is
// recomputed exactly as normalize_u8_impl does.
FGAM_TARGET("avx512f,avx512bw,avx512dq,avx512vl")
long long normalize_u8_avx512(FGAM_NORMALIZE_U8_ARGS, const double* Y) {
  constexpr int L = 16;
  const double n = static_cast<double>(h) * w;
  const __m512d vn = _mm512_set1_pd(n);
  const __m512d vst = _mm512_set1_pd(static_cast<double>(st));
  const __m512d voff = _mm512_set1_pd(static_cast<double>(offset));
  const __m512d inv_t = _mm512_set1_pd(1.0 / sqrt_vart);
  const __m512d zero = _mm512_setzero_pd();
  const __m512d below = _mm512_set1_pd(1.0 - 1e-13), above = _mm512_set1_pd(1.0 + 1e-13);
  long long nonflat = 0;
  for (int v = 0; v < Ho; ++v) {
    const int32_t* c = C + v * cstride;
    const int32_t* srow = S + v * sstride;
    const int32_t* qrow = Q + v * sstride;
    const double* yrow = Y + v * sstride;
    float* o = out + v * ostride;
    for (int u0 = 0; u0 < Wo; u0 += L) {
      const __m512i si = _mm512_loadu_si512(srow + u0);
      const __m512i cc = _mm512_loadu_si512(c + u0);
      const int lanes = Wo - u0 < L ? Wo - u0 : L;
      const __mmask16 valid = static_cast<__mmask16>((1u << lanes) - 1u);
      __m256 half[2];
      __mmask8 okm[2], ambm[2];
      for (int part = 0; part < 2; ++part) {
        const __m256i s32 = part ? _mm512_extracti64x4_epi64(si, 1) : _mm512_castsi512_si256(si);
        const __m256i c32 = part ? _mm512_extracti64x4_epi64(cc, 1) : _mm512_castsi512_si256(cc);
        const __m512d s = _mm512_cvtepi32_pd(s32), cd = _mm512_cvtepi32_pd(c32);
        const __m512d y = _mm512_loadu_pd(yrow + u0 + 8 * part);
        const __m512d num =
            _mm512_sub_pd(_mm512_mul_pd(vn, _mm512_fmadd_pd(voff, s, cd)), _mm512_mul_pd(vst, s));
        const __mmask8 ok = _mm512_cmp_pd_mask(y, zero, _CMP_NEQ_OQ);
        const __m512d r = _mm512_mul_pd(_mm512_mul_pd(num, y), inv_t);
        // r rounds to the same float32 as the exact quotient unless a rounding boundary lies
        // within 1e-13 of it: r (1 - 1e-13) and r (1 + 1e-13) then round apart.
        const __m256 f = _mm512_cvtpd_ps(_mm512_mul_pd(r, below));
        const __m256 g = _mm512_cvtpd_ps(_mm512_mul_pd(r, above));
        ambm[part] = static_cast<__mmask8>(ok & ~_mm256_cmp_ps_mask(f, g, _CMP_EQ_OQ));
        half[part] = f;
        okm[part] = ok;
      }
      const __m512 res = _mm512_insertf32x8(_mm512_castps256_ps512(half[0]), half[1], 1);
      const __mmask16 ok16 = static_cast<__mmask16>((okm[1] << 8) | okm[0]) & valid;
      const unsigned amb = static_cast<unsigned>((ambm[1] << 8) | ambm[0]) & valid;
      nonflat += popcount32(static_cast<unsigned>(ok16));
      _mm512_mask_storeu_ps(o + u0, valid, res);
      for (unsigned bits = amb; bits; bits &= bits - 1) {
        int j = 0;
        while (!((bits >> j) & 1u)) ++j;
        const double sj = srow[u0 + j], qj = qrow[u0 + j];
        const double vari = n * qj - sj * sj;
        const double num = n * (static_cast<double>(c[u0 + j]) + offset * sj) -
                           static_cast<double>(st) * sj;
        o[u0 + j] = static_cast<float>(num / (sqrt_vart * std::sqrt(vari)));
      }
    }
  }
  return nonflat;
}

}  // namespace fgam

#endif  // FGAM_X86
