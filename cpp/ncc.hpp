// Normalised cross-correlation (TM_CCOEFF_NORMED) kernels and the per-ROI peak search.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

namespace fgam {

// Kernel paths, slowest to fastest. One build holds all; the CPU picks at run time.
enum Path : int { kScalar = 0, kAvx2 = 1, kAvx512Vnni = 2, kAmx = 3, kNumPaths = 4 };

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

// Integer cross-correlation: C[v * cstride + u] = sum_{r,k} T[r][k] * I[v + r][u + k] for
// v < Ho = Hr - h + 1, u < Wo = Wr - w + 1. I is uint8 with row stride istride >= Wr + 64,
// each row zero from Wr to istride; T is int8 (contiguous h x w).
// The kernels may write junk into C's padding (rows up to round_up(Ho, 32), columns up to
// round_up(Wo, 32)); cstride must be >= round_up(Wo, 32).
// Requires h * w * 255^2 < 2^31 (checked by the caller).
void xcorr_u8_scalar(const uint8_t* I, std::ptrdiff_t istride, int Hr, int Wr, const int8_t* T,
                     int h, int w, int32_t* C, std::ptrdiff_t cstride);
void xcorr_u8_avx2(const uint8_t* I, std::ptrdiff_t istride, int Hr, int Wr, const int8_t* T,
                   int h, int w, int32_t* C, std::ptrdiff_t cstride);
void xcorr_u8_vnni(const uint8_t* I, std::ptrdiff_t istride, int Hr, int Wr, const int8_t* T,
                   int h, int w, int32_t* C, std::ptrdiff_t cstride);
// AMX: templates up to 33 columns wide (wider ones go to the VNNI kernel), prepared once by
// amx_template. I must also have round_up(Ho, 32) + h - 1 rows (zero past Hr).
bool xcorr_u8_amx_fits(int w);
struct AmxTemplate {
  std::vector<int32_t> words;
  std::ptrdiff_t qstride = 0;
  int qbase = 0;
};
AmxTemplate amx_template(const int8_t* T, int h, int w);
void xcorr_u8_amx(const uint8_t* I, std::ptrdiff_t istride, int Hr, int Wr, const AmxTemplate& t,
                  int h, int w, int32_t* C, std::ptrdiff_t cstride);

// NCC values from the integer cross-correlation C of xcorr_u8_* (see normalize_u8_impl).
// `scratch` holds normalize_scratch(Wr) int32. Returns the number of windows with non-zero
// variance.
constexpr std::size_t normalize_scratch(int Wr) { return 4 * (static_cast<std::size_t>(Wr) + 64); }
#define FGAM_NORMALIZE_U8_ARGS                                                             \
  const uint8_t *I, std::ptrdiff_t istride, int Hr, int Wr, int h, int w, const int32_t *C, \
      std::ptrdiff_t cstride, int64_t st, double sqrt_vart, int32_t *scratch, float *out,   \
      std::ptrdiff_t ostride
long long normalize_u8_scalar(FGAM_NORMALIZE_U8_ARGS);
long long normalize_u8_avx2(FGAM_NORMALIZE_U8_ARGS);
long long normalize_u8_avx512(FGAM_NORMALIZE_U8_ARGS);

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

// Whether xcorr_u8_amx is a real AMX kernel in this build.
constexpr bool kAmxImplemented = true;

// Status codes of locate (mirrored in fgam.matcher.STATUS_REASONS).
enum Status : int8_t {
  kOk = 0,
  kRoiOutside = 1,   // the ROI clipped to the image is empty
  kRoiTooSmall = 2,  // no template (plus pooling) fits in the clipped ROI
  kRoiFlat = 3,      // every window in the ROI has zero variance
};

struct Template {
  View view;  // caller memory
};

struct LocateParams {
  int pool = 2;
  bool subpixel = true;
  double exclusion = -1.0;  // < 0: half the smaller side of the winning template
  int path = kScalar;
  int candidates = 1;  // peaks kept per ROI (candidate 0 is the main peak)
};

constexpr int kMaxCandidates = 16;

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

// Full NCC map of image against one template (valid part), float32 row-major Ho x Wo.
void match_template(const View& image, const View& templ, int path, float* out);

void locate(const View& image, const std::vector<View>& templates, const int64_t* rois,
            std::size_t n_rois, const LocateParams& params, LocateOutput& out);

}  // namespace fgam
