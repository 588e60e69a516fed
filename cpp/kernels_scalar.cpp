// Portable kernels (any architecture; the compiler vectorises them for its baseline: SSE2 on
// x86-64, NEON on aarch64).
#include <algorithm>
#include <cstdlib>

#include "aligned.hpp"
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

int32_t* plane_layout(const U8Region& g, int np, int lanes, AlignedBuffer<int32_t>& buf,
                      Planes& P) {
  P.np = np;
  P.lanes = lanes;
  P.stride = planes_cols(g.Wr) * np;
  int32_t* out = buf.get(static_cast<std::size_t>((g.Hr + kPadRows) * P.stride));
  P.data = out;
  return out;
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

// A byte pair (a - c, b - c) needs a residual for c <= pos(a, b) (both positive, sum > 128)
// or c >= neg(a, b) (both negative, sum < -128); a quad for c <= max of its pairs' pos or
// c >= min of their neg. Counting the quads by those limits gives every c's count at once.
int avx2_offset(const uint8_t* T, int h, int w, int lo, int hi, int prefer) {
  const int span = hi - lo + 1;
  std::vector<int> below(static_cast<std::size_t>(span) + 1, 0), above(below.size(), 0);
  for (int r = 0; r < h; ++r)
    for (int k4 = 0; k4 < (w + 3) / 4; ++k4) {
      int pos = -1000, neg = 1000;
      for (int pr = 0; pr < 2; ++pr) {
        const int k = 4 * k4 + 2 * pr;
        if (k + 1 >= w) continue;  // a pair with a zero pad never saturates
        const int a = T[r * w + k], b = T[r * w + k + 1];
        const int floor_half_lo = (a + b - 129) >= 0 ? (a + b - 129) / 2 : -((130 - a - b) / 2);
        pos = std::max(pos, std::min(std::min(a - 1, b - 1), floor_half_lo));
        neg = std::min(neg, std::max(std::max(a + 1, b + 1), (a + b + 128) / 2 + 1));
      }
      // Residual for c <= pos: counted at index pos - lo (then summed downwards); for c >= neg:
      // at neg - lo (summed upwards).
      if (pos >= lo) ++below[static_cast<std::size_t>(std::min(pos, hi) - lo)];
      if (neg <= hi) ++above[static_cast<std::size_t>(std::max(neg, lo) - lo)];
    }
  for (int i = span - 2; i >= 0; --i) below[i] += below[i + 1];
  for (int i = 1; i < span; ++i) above[i] += above[i - 1];
  int best = prefer, best_count = -1;
  for (int i = 0; i < span; ++i) {
    const int c = lo + i, count = below[i] + above[i];
    if (best_count < 0 || count < best_count ||
        (count == best_count && std::abs(c - prefer) < std::abs(best - prefer))) {
      best = c;
      best_count = count;
    }
  }
  return best;
}

Avx2Template avx2_template(const int8_t* T, int h, int w) {
  Avx2Template t;
  const int w4p = quad_stride(w);
  t.words.assign(static_cast<std::size_t>(h) * w4p, 0);
  for (int r = 0; r < h; ++r)
    for (int k4 = 0; k4 < (w + 3) / 4; ++k4) {
      uint32_t main = 0, resid = 0;
      for (int pr = 0; pr < 2; ++pr) {
        const int k = 4 * k4 + 2 * pr;
        int a = k < w ? T[r * w + k] : 0, b = k + 1 < w ? T[r * w + k + 1] : 0;
        int ra = 0;
        // Same sign and more than 128 together: keep 128 - |b| of a, the rest is residual.
        if ((a > 0 && b > 0 && a + b > 128) || (a < 0 && b < 0 && a + b < -128)) {
          const int keep = a > 0 ? 128 - b : -128 - b;
          ra = a - keep;
          a = keep;
        }
        main |= (static_cast<uint32_t>(static_cast<uint8_t>(a)) |
                 static_cast<uint32_t>(static_cast<uint8_t>(b)) << 8)
                << (16 * pr);
        resid |= static_cast<uint32_t>(static_cast<uint8_t>(ra)) << (16 * pr);
      }
      t.words[static_cast<std::size_t>(r) * w4p + k4] = static_cast<int32_t>(main);
      if (resid) {
        t.resid.push_back(r);
        t.resid.push_back(k4);
        t.resid.push_back(static_cast<int32_t>(resid));
      }
    }
  return t;
}

void window_sums_scalar(FGAM_WINDOW_SUMS_ARGS) { window_sums_impl(g, h, w, S, Q, sstride, scratch); }

long long normalize_u8_scalar(FGAM_NORMALIZE_U8_ARGS) {
  return normalize_u8_impl(Ho, Wo, h, w, C, cstride, S, Q, sstride, offset, st, sqrt_vart, out,
                           ostride);
}

long long ncc_f64_scalar(const double* D, std::ptrdiff_t dstride, int Hr, int Wr,
                         const double* Tc, int h, int w, double sum_tc, double sst, float* out,
                         std::ptrdiff_t ostride) {
  return ncc_f64_impl<vd2, 4>(D, dstride, Hr, Wr, Tc, h, w, sum_tc, sst, out, ostride);
}

}  // namespace fgam
