// Normalised cross-correlation (TM_CCOEFF_NORMED) kernels and the per-ROI peak search.
#pragma once

#include <algorithm>
#include <cstddef>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "aligned.hpp"
#include "platform.hpp"

namespace fgam {

// Kernel paths, slowest to fastest per architecture. One build holds all the paths of its
// architecture; the CPU picks at run time: x86 kAvx2 .. kAmx, aarch64 (Linux) kNeonDot, and
// kScalar everywhere.
enum Path : int {
  kScalar = 0,
  kAvx2 = 1,
  kAvx512Bw = 2,
  kAvx512Vnni = 3,
  kAmx = 4,
  kNeonDot = 5,
  kNumPaths = 6
};

const char* path_name(int path);
bool path_supported(int path);  // CPU and OS support it (AMX: permission granted too)
int best_path();

// A 2-D view of caller memory with byte strides (negative strides allowed).
struct View {
  const unsigned char* data = nullptr;
  std::ptrdiff_t stride_row = 0;  // bytes
  std::ptrdiff_t stride_col = 0;  // bytes
  int rows = 0;
  int cols = 0;
  bool is_float = false;  // false: uint8, true: float32
};

// --- The exact uint8 path ------------------------------------------------------------------
//
// A region of Hr x Wr uint8 pixels as the kernels read it: row stride istride (a multiple of
// 64, at least region_stride(Wr)), each row zero from Wr on, and kPadRows zero rows below.
constexpr int kPadRows = 32;
constexpr std::ptrdiff_t region_stride(int Wr) { return round_up(Wr + 96, 64); }
struct U8Region {
  const uint8_t* I = nullptr;
  std::ptrdiff_t istride = 0;
  int Hr = 0, Wr = 0;
};

// The region re-laid for one SIMD path, shared by every template matched in it. Plane p of
// np holds words W_p[y][x]:
//   pair planes (avx512bw: np = 8, L = 16): (I[y][x + 2p], I[y][x + 2p + 1]) as 2 x int16;
//   quad planes (VNNI: np = 4, L = 16; AVX2: np = 2, L = 8): the 4 bytes
//   I[y][x + 4p .. x + 4p + 3].
// They are interleaved in blocks of L columns: W_p[y][jL + l] is at
// data[y * stride + (j * np + p) * L + l]. The vector of tap group k (pair k2 or quad k4) for
// output columns u0 .. u0 + L - 1 (u0 a multiple of L) is then at y * stride + u0 * np + k * L:
// one aligned load, its address linear in k.
struct Planes {
  const int32_t* data = nullptr;
  std::ptrdiff_t stride = 0;  // words per row
  int np = 0, lanes = 0;
};
// Columns (words) per plane row: enough for every kernel's blocks and taps.
constexpr std::ptrdiff_t planes_cols(int Wr) { return round_up(Wr + 48, 16); }
// Planes of np x lanes for g (g.Hr + kPadRows rows of planes_cols(g.Wr) * np words) in buf,
// for a builder to fill: returns the rows' memory, which P.data points to.
int32_t* plane_layout(const U8Region& g, int np, int lanes, AlignedBuffer<int32_t>& buf,
                      Planes& P);
// (Built with AVX2 and AVX-512 instructions respectively; avx2_planes below.)
Planes pair_planes(const U8Region& g, int np, int lanes, AlignedBuffer<int32_t>& buf);
Planes quad_planes(const U8Region& g, AlignedBuffer<int32_t>& buf);

// Template words: pairs Tp[r][k2] = (T[r][2 k2], T[r][2 k2 + 1]) as 2 x int16 (h x w2,
// w2 = (w + 1) / 2); quads Tq[r][k4] = the 4 int8 T[r][4 k4 .. 4 k4 + 3] (h x w4p,
// w4p = 4 * ceil(w / 16)); zero past w.
std::vector<int32_t> pair_words(const int8_t* T, int h, int w);
std::vector<int32_t> quad_words(const int8_t* T, int h, int w);
constexpr int quad_stride(int w) { return 4 * ((w + 15) / 16); }

// Integer cross-correlation C[v * cstride + u] = sum_{r,k} T[r][k] * I[v + r][u + k] for
// v < Ho = Hr - h + 1, u < Wo = Wr - w + 1, T int8 (the uint8 template minus an offset). C has
// round_up(Ho, 32) rows and cstride >= round_up(Wo, 32) + 32; the kernels may write junk into
// its padding. Requires h * w * 255^2 < 2^31 (checked by the caller).
void xcorr_u8_scalar(const U8Region& g, const int8_t* T, int h, int w, int32_t* C,
                     std::ptrdiff_t cstride);
// AVX2 emulates vpdpbusd with vpmaddubsw + vpmaddwd on quad planes (np = 2, L = 8). Its
// 16-bit pair sums must not saturate, so the template is split (avx2_template): quad words
// whose byte pairs hold at most 128 in either sign (exact in int16 against pixels <= 255),
// plus sparse residual quads (r, k4, word) for the pairs that held more.
struct Avx2Template {
  std::vector<int32_t> words;  // h x quad_stride(w)
  std::vector<int32_t> resid;  // (r, k4, word) triples
};
Avx2Template avx2_template(const int8_t* T, int h, int w);
// The offset c in [lo, hi] (the range that keeps T - c in int8) with the fewest residual quads
// for the uint8 template T (h x w); ties go to the one nearest `prefer`.
int avx2_offset(const uint8_t* T, int h, int w, int lo, int hi, int prefer);
Planes avx2_planes(const U8Region& g, AlignedBuffer<int32_t>& buf);
void xcorr_u8_avx2(const Planes& P, int Hr, int Wr, const Avx2Template& t, int h, int w,
                   int32_t* C, std::ptrdiff_t cstride);
void xcorr_u8_avx512bw(const Planes& P, int Hr, int Wr, const int32_t* Tp, int h, int w,
                       int32_t* C, std::ptrdiff_t cstride);
void xcorr_u8_vnni(const Planes& Q, int Hr, int Wr, const int32_t* Tq, int h, int w, int32_t* C,
                   std::ptrdiff_t cstride);
// aarch64 UDOT (ARMv8.2 dot product): uint8 x uint8 quads into uint32 lanes, so the template
// is taken as is (offset 0: C = sum T I), on one quad plane (np = 1, L = 4).
Planes neon_planes(const U8Region& g, AlignedBuffer<int32_t>& buf);
void xcorr_u8_neon_dot(const Planes& P, int Hr, int Wr, const int32_t* Tq, int h, int w,
                       int32_t* C, std::ptrdiff_t cstride);

// AMX (any width: columns in chunks of at most 49), the template prepared once, the region
// as four copies shifted by 16 bytes (amx_image) so that every tile row load is aligned.
struct AmxChunk {
  int k0 = 0, wc = 0;       // template columns k0 .. k0 + wc - 1
  bool two_blocks = false;  // wc <= 33: one A tile feeds two 16-column blocks
  AlignedBuffer<int32_t> btiles;  // B tiles (see amx_template)
};
struct AmxTemplate {
  std::vector<AmxChunk> chunks;
};
struct AmxImage {
  const uint8_t* data = nullptr;
  std::ptrdiff_t stride = 0;  // bytes per row (the region's)
  std::ptrdiff_t copy = 0;    // bytes per copy
};
AmxTemplate amx_template(const int8_t* T, int h, int w);
AmxImage amx_image(const U8Region& g, AlignedBuffer<uint8_t>& buf);
void xcorr_u8_amx(const AmxImage& im, int Hr, int Wr, const AmxTemplate& t, int h, int w,
                  int32_t* C, std::ptrdiff_t cstride);

// Window sums S = sum I and Q = sum I^2 over every h x w window (Ho x Wo, row stride sstride),
// exact in int32. `scratch` holds window_sums_scratch(Wr) int32.
constexpr std::size_t window_sums_scratch(int Wr) { return 4 * (static_cast<std::size_t>(Wr) + 64); }
#define FGAM_WINDOW_SUMS_ARGS                                                           \
  const U8Region &g, int h, int w, int32_t *S, int32_t *Q, std::ptrdiff_t sstride, \
      int32_t *scratch
void window_sums_scalar(FGAM_WINDOW_SUMS_ARGS);
void window_sums_avx2(FGAM_WINDOW_SUMS_ARGS);
void window_sums_avx512(FGAM_WINDOW_SUMS_ARGS);

// NCC values from C = sum (T - offset) I and the window sums. S, Q and C must be readable up to
// round_up(Wo, 16) columns. Returns the number of windows with non-zero variance.
#define FGAM_NORMALIZE_U8_ARGS                                                                  \
  int Ho, int Wo, int h, int w, const int32_t *C, std::ptrdiff_t cstride, const int32_t *S,     \
      const int32_t *Q, std::ptrdiff_t sstride, int offset, int64_t st, double sqrt_vart,        \
      float *out, std::ptrdiff_t ostride
long long normalize_u8_scalar(FGAM_NORMALIZE_U8_ARGS);
long long normalize_u8_avx2(FGAM_NORMALIZE_U8_ARGS);
// AVX-512: 1 / sqrt(n Q - S^2) per window (0: flat), shared by a shape's templates (rows of
// sstride doubles, readable to round_up(Wo, 16)), then the normalisation from it.
void inv_root_var_avx512(int Ho, int Wo, int h, int w, const int32_t* S, const int32_t* Q,
                         std::ptrdiff_t sstride, double* Y);
long long normalize_u8_avx512(FGAM_NORMALIZE_U8_ARGS, const double* Y);

// --- The float path ------------------------------------------------------------------------
//
// Float NCC of a double region D (row stride dstride) against a centred double template Tc
// (contiguous h x w, sum ~ 0, sum of squares sst > 0). Writes Ho x Wo float NCC values into
// out (row stride ostride) and returns the number of windows with non-zero variance.
long long ncc_f64_scalar(const double* D, std::ptrdiff_t dstride, int Hr, int Wr,
                         const double* Tc, int h, int w, double sum_tc, double sst, float* out,
                         std::ptrdiff_t ostride);
long long ncc_f64_avx2(const double* D, std::ptrdiff_t dstride, int Hr, int Wr, const double* Tc,
                       int h, int w, double sum_tc, double sst, float* out,
                       std::ptrdiff_t ostride);
long long ncc_f64_avx512(const double* D, std::ptrdiff_t dstride, int Hr, int Wr,
                         const double* Tc, int h, int w, double sum_tc, double sst, float* out,
                         std::ptrdiff_t ostride);

// A window whose variance is at most kFlatRel^2 * mean^2 (float32 rounding noise) scores 0.
constexpr double kFlatRel = 1e-6;

// Status codes of locate (mirrored in fgam.matcher.STATUS_REASONS).
enum Status : int8_t {
  kOk = 0,
  kRoiOutside = 1,   // the ROI clipped to the image is empty
  kRoiTooSmall = 2,  // no template (plus pooling) fits in the clipped ROI
  kRoiFlat = 3,      // every window in the ROI has zero variance
};

struct LocateParams {
  int pool = 2;
  bool subpixel = true;
  double exclusion = -1.0;  // < 0: half the smaller side of the winning template
  int path = kScalar;
  int candidates = 1;  // peaks kept per ROI (candidate 0 is the main peak)
  int mask_level = -1;  // >= 0: image pixels at or above it leave every window (uint8 only)
  // > 0: a pass at half resolution (2 x 2 box averages) scores each template by its NCC
  // maximum there, and only the `preselect` best get the full match; 0: all of them.
  int preselect = 0;
};

constexpr int kMaxCandidates = 16;
// Largest pooling window (its cost is pool^2 additions per NCC value).
constexpr int kMaxPool = 16;
// Most pixels of one ROI clipped to the image (2048 x 2048): time and memory grow with it.
constexpr int64_t kMaxRoiPixels = int64_t{1} << 22;

struct LocateOutput {
  std::vector<double> points;  // n * 2
  std::vector<double> scores;
  std::vector<double> second;
  std::vector<int64_t> tindex;
  std::vector<int8_t> status;
  // n * candidates (points: n * candidates * 2); NaN / -inf / -1 padding.
  std::vector<double> cand_points;
  std::vector<double> cand_scores;
  std::vector<int64_t> cand_tindex;
};

// Full NCC map of image against one template (valid part), float32 row-major Ho x Wo. With
// mask_level in [1, 255] (uint8 only), image pixels at or above it leave the sums of every
// window that holds them (masked NCC); -1: none.
void match_template(const View& image, const View& templ, int path, float* out,
                    int mask_level = -1);

void locate(const View& image, const std::vector<View>& templates, const int64_t* rois,
            std::size_t n_rois, const LocateParams& params, LocateOutput& out);

}  // namespace fgam
