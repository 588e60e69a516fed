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

#include "aligned.hpp"
#include "ncc.hpp"

namespace fgam {

namespace {

struct alignas(64) TileConfig {
  uint8_t palette_id;
  uint8_t start_row;
  uint8_t reserved[14];
  uint16_t colsb[16];
  uint8_t rows[16];
};

// Tiles: 0-3 accumulators (row block a, column block s -> tile 2 a + s), 4-5 A, 6-7 B.
// noinline: GCC 12 may lose the tile configuration when this is inlined into a caller.
FGAM_TARGET("amx-tile,amx-int8") FGAM_NOINLINE void amx_xcorr(const AmxImage& im,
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
  const std::ptrdiff_t bs = im.stride, cs = cstride * 4;
  // Image column X of row 0, from the copy in which it starts a 64-byte line.
  const auto col = [&im](int X) {
    const int j = (X >> 4) & 3;
    return im.data + j * im.copy + (X - 16 * j);
  };
  for (int v0 = 0; v0 < Ho; v0 += 32) {
    for (int u0 = 0; u0 < Wo; u0 += 32) {
      _tile_zero(0);
      _tile_zero(1);
      _tile_zero(2);
      _tile_zero(3);
      // A last block of at most 16 rows or columns needs only half of the products.
      const bool rows2 = Ho - v0 > 16, cols2 = Wo - u0 > 16;
      for (const AmxChunk& ch : t.chunks) {
        const uint8_t* a = col(u0 + ch.k0) + v0 * bs;
        const uint8_t* a16 = col(u0 + ch.k0 + 16) + v0 * bs;  // one A tile per column block
        const int32_t* bt = ch.btiles.data();
        const std::ptrdiff_t step = ch.two_blocks ? 512 : 256;
        if (!rows2 || !cols2) {
          for (int r = 0; r < h; ++r) {
            const int32_t* q = bt + r * step;
            _tile_loadd(6, q, 64);
            _tile_loadd(4, a + r * bs, bs);
            _tile_dpbusd(0, 4, 6);
            if (rows2) {
              _tile_loadd(5, a + (r + 16) * bs, bs);
              _tile_dpbusd(2, 5, 6);
            }
            if (cols2) {
              if (ch.two_blocks) {
                _tile_loadd(7, q + 256, 64);
                _tile_dpbusd(1, 4, 7);
              } else {
                _tile_loadd(4, a16 + r * bs, bs);
                _tile_dpbusd(1, 4, 6);
              }
            }
          }
        } else if (ch.two_blocks) {
          for (int r = 0; r < h; ++r) {
            const int32_t* q = bt + r * step;
            _tile_loadd(4, a + r * bs, bs);
            _tile_loadd(6, q, 64);
            _tile_dpbusd(0, 4, 6);
            _tile_loadd(7, q + 256, 64);
            _tile_dpbusd(1, 4, 7);
            _tile_loadd(5, a + (r + 16) * bs, bs);
            _tile_dpbusd(2, 5, 6);
            _tile_dpbusd(3, 5, 7);
          }
        } else {
          for (int r = 0; r < h; ++r) {
            const int32_t* q = bt + r * step;
            _tile_loadd(6, q, 64);
            _tile_loadd(4, a + r * bs, bs);
            _tile_loadd(5, a + (r + 16) * bs, bs);
            _tile_dpbusd(0, 4, 6);
            _tile_dpbusd(2, 5, 6);
            _tile_loadd(4, a16 + r * bs, bs);
            _tile_loadd(5, a16 + (r + 16) * bs, bs);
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

// Four copies of the region, copy j shifted left by 16 j bytes: every A tile row the kernel
// loads (64 bytes from a column that is a multiple of 16) then starts a cache line.
AmxImage amx_image(const U8Region& g, AlignedBuffer<uint8_t>& buf) {
  AmxImage im;
  im.stride = g.istride;
  const int rows = g.Hr + kPadRows;
  im.copy = g.istride * rows;
  uint8_t* out = buf.get(static_cast<std::size_t>(4 * im.copy));
  for (int j = 0; j < 4; ++j)
    for (int y = 0; y < rows; ++y) {
      uint8_t* dst = out + j * im.copy + y * g.istride;
      std::memcpy(dst, g.I + y * g.istride + 16 * j, static_cast<std::size_t>(g.istride - 16 * j));
      std::memset(dst + g.istride - 16 * j, 0, static_cast<std::size_t>(16 * j));
    }
  im.data = out;
  return im;
}

// Per chunk, QR[i] = the 4 bytes tp[M - i .. M - i + 3] of the chunk of a template row,
// zero-padded by 64 (tp[j + 64] = T[r][k0 + j]): B_s row j4, column n =
// T[r][k0 + 4 j4 + b - n - 16 s], b < 4, is QR[M - 64 - 4 j4 + n + 16 s]. The B tiles are
// stored as such, 16 rows of 16 words, 64-byte aligned: for row r, B_s at r * step + 256 s.
AmxTemplate amx_template(const int8_t* T, int h, int w) {
  AmxTemplate t;
  const int nchunks = w <= 33 ? 1 : (w + 48) / 49;
  for (int c = 0; c < nchunks; ++c) {
    AmxChunk ch;
    ch.k0 = c * w / nchunks;
    ch.wc = (c + 1) * w / nchunks - ch.k0;
    ch.two_blocks = ch.wc <= 33;
    const int S = ch.two_blocks ? 2 : 1, M = 127 + ch.wc;
    std::vector<int32_t> qr(static_cast<std::size_t>(M + 1));
    std::vector<uint8_t> tp(static_cast<std::size_t>(M + 4), 0);
    int32_t* bt = ch.btiles.get(static_cast<std::size_t>(h) * 256 * S);
    for (int r = 0; r < h; ++r) {
      std::memcpy(tp.data() + 64, T + r * w + ch.k0, static_cast<std::size_t>(ch.wc));
      for (int i = 0; i <= M; ++i) std::memcpy(&qr[static_cast<std::size_t>(i)], tp.data() + (M - i), 4);
      int32_t* dst = bt + r * 256 * S;
      for (int s = 0; s < S; ++s)
        for (int j4 = 0; j4 < 16; ++j4)
          std::memcpy(dst + 256 * s + 16 * j4, &qr[static_cast<std::size_t>(M - 64 - 4 * j4 + 16 * s)],
                      64);
    }
    t.chunks.push_back(std::move(ch));
  }
  return t;
}

void xcorr_u8_amx(const AmxImage& im, int Hr, int Wr, const AmxTemplate& t, int h, int w,
                  int32_t* C, std::ptrdiff_t cstride) {
  amx_xcorr(im, t, h, Hr - h + 1, Wr - w + 1, C, cstride);
}

}  // namespace fgam

#endif  // FGAM_X86
