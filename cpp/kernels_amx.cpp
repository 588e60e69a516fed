// AMX kernel for the uint8 cross-correlation (tdpbusd on 16 x 64-byte tiles).
//
// For template row r, output rows v0..v0+15 and output columns u0 + 16 s + n (n < 16):
//   C[m][n] += sum_j A[m][j] * B_s[j][n],   A[m][j] = I[v0 + m + r][u0 + k0 + j]   (j < 64),
//                                            B_s[j][n] = T[r][k0 + j - n - 16 s]  (0 if outside
//                                                                              the chunk),
// i.e. A is 16 image rows of 64 bytes (an ordinary strided tile load) and B_s a Toeplitz
// matrix of one template row, which in the 4-byte (VNNI) layout is read straight out of a
// reversed, zero-padded copy of that row with a row stride of -16 bytes. Each block is 32 x 32
// outputs in the four accumulator tiles. A template is cut into column chunks: one of up to
// 33 columns lets one A tile feed both 16-column blocks (B_0 and B_1: 16 + 15 + 33 <= 64);
// one of up to 49 columns (15 + 49 <= 64) needs an A tile per column block and B_0 alone;
// wider templates take several chunks, whose products add up in the same tiles.
#include "platform.hpp"

#if FGAM_X86

#include <immintrin.h>

#include <algorithm>
#include <cstring>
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
FGAM_TARGET("amx-tile,amx-int8") FGAM_NOINLINE void amx_xcorr(const uint8_t* buf,
                                                              std::ptrdiff_t bstride,
                                                              const AmxTemplate& t, int h,
                                                              int Ho, int Wo, int32_t* C,
                                                              std::ptrdiff_t cstride) {
  TileConfig cfg;
  std::memset(&cfg, 0, sizeof cfg);
  cfg.palette_id = 1;
  for (int i = 0; i < 8; ++i) {
    cfg.rows[i] = 16;
    cfg.colsb[i] = 64;
  }
  _tile_loadconfig(&cfg);
  const std::ptrdiff_t bs = bstride, cs = cstride * 4;
  for (int v0 = 0; v0 < Ho; v0 += 32) {
    for (int u0 = 0; u0 < Wo; u0 += 32) {
      _tile_zero(0);
      _tile_zero(1);
      _tile_zero(2);
      _tile_zero(3);
      // A last block of at most 16 rows or columns needs only half of the products.
      const bool rows2 = Ho - v0 > 16, cols2 = Wo - u0 > 16;
      for (const AmxChunk& ch : t.chunks) {
        const uint8_t* a = buf + v0 * bs + u0 + ch.k0;
        if (!rows2 || !cols2) {
          for (int r = 0; r < h; ++r) {
            const int32_t* q = ch.words.data() + r * ch.qstride + ch.qbase;
            _tile_loadd(6, q, -16);
            _tile_loadd(4, a + r * bs, bs);
            _tile_dpbusd(0, 4, 6);
            if (rows2) {
              _tile_loadd(5, a + (r + 16) * bs, bs);
              _tile_dpbusd(2, 5, 6);
            }
            if (cols2) {
              if (ch.two_blocks) {
                _tile_loadd(7, q + 16, -16);
                _tile_dpbusd(1, 4, 7);
              } else {
                _tile_loadd(4, a + r * bs + 16, bs);
                _tile_dpbusd(1, 4, 6);
              }
            }
          }
        } else if (ch.two_blocks) {
          for (int r = 0; r < h; ++r) {
            const int32_t* q = ch.words.data() + r * ch.qstride + ch.qbase;
            _tile_loadd(4, a + r * bs, bs);
            _tile_loadd(5, a + (r + 16) * bs, bs);
            _tile_loadd(6, q, -16);
            _tile_loadd(7, q + 16, -16);
            _tile_dpbusd(0, 4, 6);
            _tile_dpbusd(1, 4, 7);
            _tile_dpbusd(2, 5, 6);
            _tile_dpbusd(3, 5, 7);
          }
        } else {
          for (int r = 0; r < h; ++r) {
            const int32_t* q = ch.words.data() + r * ch.qstride + ch.qbase;
            _tile_loadd(6, q, -16);
            _tile_loadd(4, a + r * bs, bs);
            _tile_loadd(5, a + (r + 16) * bs, bs);
            _tile_dpbusd(0, 4, 6);
            _tile_dpbusd(2, 5, 6);
            _tile_loadd(4, a + r * bs + 16, bs);
            _tile_loadd(5, a + (r + 16) * bs + 16, bs);
            _tile_dpbusd(1, 4, 6);
            _tile_dpbusd(3, 5, 6);
          }
        }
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

// Per chunk, QR[r][i] = the 4 bytes tp[M - i .. M - i + 3] of the chunk of template row r,
// zero-padded by 64 (tp[j + 64] = T[r][k0 + j]). B_s row j4, column n =
// T[r][k0 + 4 j4 + b - n - 16 s], b < 4, is then QR[r][M - 64 - 4 j4 + n + 16 s]: rows 16
// bytes apart, going down.
AmxTemplate amx_template(const int8_t* T, int h, int w) {
  AmxTemplate t;
  const int nchunks = w <= 33 ? 1 : (w + 48) / 49;
  for (int c = 0; c < nchunks; ++c) {
    AmxChunk ch;
    ch.k0 = c * w / nchunks;
    ch.wc = (c + 1) * w / nchunks - ch.k0;
    ch.two_blocks = ch.wc <= 33;
    const int M = 127 + ch.wc;
    ch.qstride = round_up(M + 1, 16);
    ch.qbase = M - 64;
    ch.words.assign(static_cast<std::size_t>(h * ch.qstride), 0);
    std::vector<uint8_t> tp(static_cast<std::size_t>(M + 4), 0);
    for (int r = 0; r < h; ++r) {
      std::memcpy(tp.data() + 64, T + r * w + ch.k0, static_cast<std::size_t>(ch.wc));
      int32_t* qr = ch.words.data() + r * ch.qstride;
      for (int i = 0; i <= M; ++i) std::memcpy(qr + i, tp.data() + (M - i), 4);
    }
    t.chunks.push_back(std::move(ch));
  }
  return t;
}

void xcorr_u8_amx(const U8Region& g, const AmxTemplate& t, int h, int w, int32_t* C,
                  std::ptrdiff_t cstride) {
  const int Ho = g.Hr - h + 1, Wo = g.Wr - w + 1;
  amx_xcorr(g.I, g.istride, t, h, Ho, Wo, C, cstride);
}

}  // namespace fgam

#endif  // FGAM_X86
