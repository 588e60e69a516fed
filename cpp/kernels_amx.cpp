// AMX kernel for the uint8 cross-correlation (tdpbusd on 16 x 64-byte tiles).
//
// For template row r, output rows v0..v0+15 and output columns u0 + 16 s + n (n < 16):
//   C[m][n] += sum_j A[m][j] * B_s[j][n],   A[m][j] = I[v0 + m + r][u0 + j]   (j < 64),
//                                            B_s[j][n] = T[r][j - n - 16 s]    (0 if outside),
// i.e. A is 16 image rows of 64 bytes (an ordinary strided tile load) and B_s a Toeplitz
// matrix of one template row, which in the 4-byte (VNNI) layout is read straight out of a
// reversed, zero-padded copy of that row with a row stride of -16 bytes. Two output-row
// blocks x two column blocks (S = 2, needs 16 S - 1 + w <= 64) use the four accumulator tiles.
#include <immintrin.h>

#include <algorithm>
#include <cstring>
#include <new>
#include <vector>

#include "ncc.hpp"

namespace fgam {

namespace {

inline std::ptrdiff_t round_up(std::ptrdiff_t x, std::ptrdiff_t m) { return (x + m - 1) / m * m; }

struct alignas(64) TileConfig {
  uint8_t palette_id;
  uint8_t start_row;
  uint8_t reserved[14];
  uint16_t colsb[16];
  uint8_t rows[16];
};

// Tiles: 0-3 accumulators (row block a, column block s -> tile 2 a + s), 4-5 A, 6-7 B.
// noinline: GCC 12 may lose the tile configuration when this is inlined into a caller.
__attribute__((target("amx-tile,amx-int8"), noinline)) void amx_xcorr(
    const uint8_t* buf, std::ptrdiff_t bstride, const int32_t* QR, std::ptrdiff_t qstride,
    int qbase, int h, int Ho, int Wo, int32_t* C, std::ptrdiff_t cstride) {
  TileConfig cfg;
  std::memset(&cfg, 0, sizeof cfg);
  cfg.palette_id = 1;
  for (int t = 0; t < 8; ++t) {
    cfg.rows[t] = 16;
    cfg.colsb[t] = 64;
  }
  _tile_loadconfig(&cfg);
  const std::ptrdiff_t bs = bstride, cs = cstride * 4;
  for (int v0 = 0; v0 < Ho; v0 += 32) {
    for (int u0 = 0; u0 < Wo; u0 += 32) {
      _tile_zero(0);
      _tile_zero(1);
      _tile_zero(2);
      _tile_zero(3);
      const uint8_t* a = buf + v0 * bs + u0;
      for (int r = 0; r < h; ++r) {
        const int32_t* q = QR + r * qstride + qbase;
        _tile_loadd(4, a + r * bs, bs);
        _tile_loadd(5, a + (r + 16) * bs, bs);
        _tile_loadd(6, q, -16);
        _tile_loadd(7, q + 16, -16);
        _tile_dpbusd(0, 4, 6);
        _tile_dpbusd(1, 4, 7);
        _tile_dpbusd(2, 5, 6);
        _tile_dpbusd(3, 5, 7);
      }
      int32_t* c = C + v0 * cstride + u0;
      _tile_stored(0, c, cs);
      _tile_stored(1, c + 16, cs);
      _tile_stored(2, c + 16 * cstride, cs);
      _tile_stored(3, c + 16 * cstride + 16, cs);
    }
  }
  _tile_release();
}

}  // namespace

bool xcorr_u8_amx_fits(int w) { return w <= 33; }

// QR[r][i] = the 4 bytes tp[M - i .. M - i + 3] of template row r, zero-padded by 64
// (tp[t + 64] = T[r][t]). B_s row j4, column n = T[r][4 j4 + b - n - 16 s], b < 4, is then
// QR[r][M - 64 - 4 j4 + n + 16 s]: rows 16 bytes apart, going down.
AmxTemplate amx_template(const int8_t* T, int h, int w) {
  AmxTemplate t;
  const int M = 127 + w;
  t.qstride = round_up(M + 1, 16);
  t.qbase = M - 64;
  t.words.assign(static_cast<std::size_t>(h * t.qstride), 0);
  std::vector<uint8_t> tp(static_cast<std::size_t>(M + 4), 0);
  for (int r = 0; r < h; ++r) {
    std::memcpy(tp.data() + 64, T + r * w, static_cast<std::size_t>(w));
    int32_t* qr = t.words.data() + r * t.qstride;
    for (int i = 0; i <= M; ++i) std::memcpy(qr + i, tp.data() + (M - i), 4);
  }
  return t;
}

void xcorr_u8_amx(const uint8_t* I, std::ptrdiff_t istride, int Hr, int Wr, const AmxTemplate& t,
                  int h, int w, int32_t* C, std::ptrdiff_t cstride) {
  const int Ho = Hr - h + 1, Wo = Wr - w + 1;
  amx_xcorr(I, istride, t.words.data(), t.qstride, t.qbase, h, Ho, Wo, C, cstride);
}

}  // namespace fgam
