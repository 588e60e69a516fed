// NCC maps (integer-exact for uint8, double-accumulated for float) and the per-ROI search.
#include "aligned.hpp"
#include "ncc.hpp"
#include "platform.hpp"

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <memory>
#include <stdexcept>
#include <string>

namespace fgam {

namespace {

inline const unsigned char* at(const View& v, std::ptrdiff_t y, std::ptrdiff_t x) {
  return v.data + y * v.stride_row + x * v.stride_col;
}

inline double read_value(const View& v, std::ptrdiff_t y, std::ptrdiff_t x) {
  const unsigned char* p = at(v, y, x);
  if (v.is_float) {
    float f;
    std::memcpy(&f, p, sizeof f);
    return f;
  }
  return *p;
}

// The integer path's form of a template for one kernel path: T minus an offset that keeps it
// in int8, and that kernel's words of it. Made on first use (kernel_words): a template the
// preselection leaves out never needs it.
struct KernelWords {
  bool ready = false;
  std::vector<int8_t> t8;  // T - offset, for the byte kernels
  int offset = 128;        // C = sum (T - offset) I as the path's kernel computes it (kNeonDot:
                           // 0, its kernel takes T itself)
  std::vector<int32_t> words;  // pair or quad words of t8 for the SIMD path (see ncc.hpp)
  Avx2Template avx2;           // for the AVX2 path
  AmxTemplate amx;             // for the AMX path (empty otherwise)
};

// A template prepared once per call.
struct Prepared {
  int h = 0, w = 0;
  bool integer = false;  // exact uint8 path
  // integer path
  std::vector<uint8_t> raw;  // the template's pixels, row-major
  int lo = 0, hi = 0;        // their range
  int path = kScalar;
  mutable KernelWords kw;    // see kernel_words
  int shape = -1;            // index of (h, w) among the integer templates' shapes
  int64_t st = 0;            // sum T
  double sqrt_vart = 0.0;    // sqrt(n * sum T^2 - (sum T)^2)
  // Masked matching: (made on first use, by square_parts) T^2 >> 8 and T^2 & 255 as
  // templates, whose correlations with the mask give the sums of T^2 over each window's
  // valid pixels.
  mutable std::vector<Prepared> square;
  // float path
  std::vector<double> tc;  // T - mean(T)
  double sum_tc = 0.0, sst = 0.0;
};

// Window sums of squares stay below 2^31 in int32.
constexpr int64_t kMaxIntTerms = (int64_t{1} << 31) / (255 * 255);

// The kernel words of integer template t for its path, made on the first call.
const KernelWords& kernel_words(const Prepared& t) {
  KernelWords& k = t.kw;
  if (k.ready) return k;
  const int64_t n = static_cast<int64_t>(t.h) * t.w;
  // The offset nearest the mean that keeps T - offset in int8: small values leave few byte
  // pairs for the AVX2 kernel's residual. Any such offset gives the same NCC bits.
  const int mean = static_cast<int>((2 * t.st + n) / (2 * n));
  k.offset = std::min(std::max(mean, t.hi - 127), t.lo + 128);
#if FGAM_X86
  if (t.path == kAvx2)
    k.offset = avx2_offset(t.raw.data(), t.h, t.w, t.hi - 127, t.lo + 128, k.offset);
#endif
  k.t8.resize(t.raw.size());
  for (std::size_t i = 0; i < t.raw.size(); ++i)
    k.t8[i] = static_cast<int8_t>(t.raw[i] - k.offset);
#if FGAM_NEON_DOT
  if (t.path == kNeonDot) {
    // UDOT multiplies unsigned bytes: the template as is, offset 0.
    k.offset = 0;
    k.words = quad_words(reinterpret_cast<const int8_t*>(t.raw.data()), t.h, t.w);
  }
#endif
#if FGAM_X86
  if (t.path == kAmx) k.amx = amx_template(k.t8.data(), t.h, t.w);
  if (t.path == kAvx2) k.avx2 = avx2_template(k.t8.data(), t.h, t.w);
  if (t.path == kAvx512Bw) k.words = pair_words(k.t8.data(), t.h, t.w);
  if (t.path == kAvx512Vnni) k.words = quad_words(k.t8.data(), t.h, t.w);
#endif
  k.ready = true;
  return k;
}

Prepared prepare(const View& t, bool image_is_u8, int path, const std::string& what,
                 bool masked = false, bool allow_constant = false) {
  Prepared p;
  p.h = t.rows;
  p.w = t.cols;
  const int64_t n = static_cast<int64_t>(p.h) * p.w;
  if (n <= 0) throw std::invalid_argument(what + " is empty");
  p.integer = image_is_u8 && !t.is_float && n < kMaxIntTerms;
  if (p.integer) {
    p.raw.resize(static_cast<std::size_t>(n));
    for (int r = 0; r < p.h; ++r) {
      uint8_t* dst = p.raw.data() + static_cast<std::size_t>(r) * p.w;
      if (t.stride_col == 1) {
        std::memcpy(dst, at(t, r, 0), static_cast<std::size_t>(p.w));
      } else {
        for (int k = 0; k < p.w; ++k) dst[k] = *at(t, r, k);
      }
    }
    // n < kMaxIntTerms: both sums fit in int32, which lets the loop vectorise.
    int32_t s32 = 0, s2_32 = 0;
    uint8_t lo8 = 255, hi8 = 0;
    for (const uint8_t v : p.raw) {
      s32 += v;
      s2_32 += static_cast<int32_t>(v) * v;
      lo8 = v < lo8 ? v : lo8;
      hi8 = v > hi8 ? v : hi8;
    }
    const int64_t s = s32, s2 = s2_32;
    const int lo = lo8, hi = hi8;
    const int64_t vart = n * s2 - s * s;
    if (!allow_constant &&
        (vart == 0 || static_cast<double>(vart) <= kFlatRel * kFlatRel * double(s) * double(s)))
      throw std::invalid_argument(what +
                                  " is constant (up to float32 rounding): it can match nothing");
    p.lo = lo;
    p.hi = hi;
    p.path = path;
    p.st = s;
    p.sqrt_vart = std::sqrt(static_cast<double>(vart));
    return p;
  }
  if (masked)
    throw std::invalid_argument("mask_level needs a uint8 image and uint8 templates of fewer than " +
                                std::to_string(kMaxIntTerms) + " pixels; " + what +
                                " is not");
  p.tc.resize(static_cast<std::size_t>(n));
  double mean = 0.0;
  for (int r = 0; r < p.h; ++r)
    for (int k = 0; k < p.w; ++k) mean += read_value(t, r, k);
  mean /= static_cast<double>(n);
  for (int r = 0; r < p.h; ++r)
    for (int k = 0; k < p.w; ++k)
      p.tc[static_cast<std::size_t>(r) * p.w + k] = read_value(t, r, k) - mean;
  double s1 = 0.0;
  for (double v : p.tc) s1 += v;
  const double off = s1 / static_cast<double>(n);  // recentre once more
  double sst = 0.0, sum_tc = 0.0;
  for (double& v : p.tc) {
    v -= off;
    sum_tc += v;
    sst += v * v;
  }
  const double true_mean = mean + off;
  if (!(sst > 0.0) || sst <= kFlatRel * kFlatRel * double(n) * true_mean * true_mean)
    throw std::invalid_argument(what +
                                " is constant (up to float32 rounding): it can match nothing");
  if (!std::isfinite(sst)) throw std::invalid_argument(what + " values are too large");
  p.sum_tc = sum_tc;
  p.sst = sst;
  return p;
}

// The uint8 pixels of a region as the kernels read them, with the SIMD path's planes and the
// window sums of each template shape, made on first use and shared by its templates.
struct U8Data {
  AlignedBuffer<uint8_t> u8;
  U8Region region;
  AlignedBuffer<int32_t> plane_buf;
  Planes planes;
  AlignedBuffer<uint8_t> amx_buf;
  AmxImage amx;
  bool have_planes = false;
  std::vector<AlignedBuffer<int32_t>> sums;  // per shape: S then Q, Ho x sstride each
  std::vector<char> have_sums;
  std::vector<AlignedBuffer<double>> roots;  // per shape, AVX-512 paths: inv_root_var_avx512
  std::vector<char> have_roots;

  void reset(std::size_t n_shapes) {
    have_planes = false;
    if (sums.size() < n_shapes) sums.resize(n_shapes);
    have_sums.assign(n_shapes, 0);
    if (roots.size() < n_shapes) roots.resize(n_shapes);
    have_roots.assign(n_shapes, 0);
  }
};

// What one region (ROI) holds while its templates are matched. With a mask level, the pixels
// at or above it are zeroed in `img` (so they leave every window's sums) and `mask` is 1 on
// the others.
struct Workspace {
  const View* img = nullptr;
  int y0 = 0, x0 = 0, Hr = 0, Wr = 0;
  int mask_level = -1;
  bool have_u8 = false, have_f64 = false, clipped = false;
  U8Data pix, mask;
  AlignedBuffer<int32_t> scratch, corr, corr_masked;
  AlignedBuffer<double> f64;
  std::ptrdiff_t dstride = 0;

  void begin(const View& image, int ry0, int rx0, int rHr, int rWr, std::size_t n_shapes) {
    img = &image;
    y0 = ry0;
    x0 = rx0;
    Hr = rHr;
    Wr = rWr;
    have_u8 = have_f64 = clipped = false;
    pix.reset(n_shapes);
    mask.reset(n_shapes);
  }
};

void load_u8(Workspace& ws) {
  if (ws.have_u8) return;
  const View& img = *ws.img;
  const std::ptrdiff_t istride = region_stride(ws.Wr);
  const std::size_t bytes = static_cast<std::size_t>(ws.Hr + kPadRows) * istride;
  uint8_t* I = ws.pix.u8.get(bytes);
  for (int y = 0; y < ws.Hr; ++y) {
    uint8_t* dst = I + y * istride;
    if (img.stride_col == 1) {
      std::memcpy(dst, at(img, ws.y0 + y, ws.x0), static_cast<std::size_t>(ws.Wr));
    } else {
      for (int x = 0; x < ws.Wr; ++x) dst[x] = *at(img, ws.y0 + y, ws.x0 + x);
    }
    std::memset(dst + ws.Wr, 0, static_cast<std::size_t>(istride - ws.Wr));
  }
  std::memset(I + static_cast<std::size_t>(ws.Hr) * istride, 0,
              static_cast<std::size_t>(kPadRows) * istride);
  ws.pix.region = U8Region{I, istride, ws.Hr, ws.Wr};
  ws.have_u8 = true;
  if (ws.mask_level < 0) return;
  const int level = ws.mask_level;
  bool any = false;
  for (int y = 0; y < ws.Hr && !any; ++y)
    for (int x = 0; x < ws.Wr; ++x) any |= I[y * istride + x] >= level;
  ws.clipped = any;
  if (!any) return;
  uint8_t* M = ws.mask.u8.get(bytes);
  std::memset(M, 0, bytes);
  for (int y = 0; y < ws.Hr; ++y)
    for (int x = 0; x < ws.Wr; ++x) {
      uint8_t& v = I[y * istride + x];
      const bool valid = v < level;
      M[y * istride + x] = valid;
      v = valid ? v : 0;
    }
  ws.mask.region = U8Region{M, istride, ws.Hr, ws.Wr};
}

// Cross-correlation of d's pixels with t on `path` into C (see xcorr_u8_*).
void xcorr(U8Data& d, const Prepared& t, int path, int32_t* C, std::ptrdiff_t cstride) {
  const U8Region& g = d.region;
  const int h = t.h, w = t.w;
  const KernelWords& k = kernel_words(t);
#if FGAM_X86
  if (!d.have_planes && path != kScalar) {
    if (path == kAmx)
      d.amx = amx_image(g, d.amx_buf);
    else
      d.planes = path == kAvx512Vnni ? quad_planes(g, d.plane_buf)
                 : path == kAvx2     ? avx2_planes(g, d.plane_buf)
                                     : pair_planes(g, 8, 16, d.plane_buf);
    d.have_planes = true;
  }
  switch (path) {
    case kAmx: xcorr_u8_amx(d.amx, g.Hr, g.Wr, k.amx, h, w, C, cstride); break;
    case kAvx512Vnni: xcorr_u8_vnni(d.planes, g.Hr, g.Wr, k.words.data(), h, w, C, cstride); break;
    case kAvx512Bw:
      xcorr_u8_avx512bw(d.planes, g.Hr, g.Wr, k.words.data(), h, w, C, cstride);
      break;
    case kAvx2: xcorr_u8_avx2(d.planes, g.Hr, g.Wr, k.avx2, h, w, C, cstride); break;
    default: xcorr_u8_scalar(g, k.t8.data(), h, w, C, cstride); break;
  }
#elif FGAM_NEON_DOT
  if (path == kNeonDot) {
    if (!d.have_planes) {
      d.planes = neon_planes(g, d.plane_buf);
      d.have_planes = true;
    }
    xcorr_u8_neon_dot(d.planes, g.Hr, g.Wr, k.words.data(), h, w, C, cstride);
  } else {
    xcorr_u8_scalar(g, k.t8.data(), h, w, C, cstride);
  }
#else
  (void)path;  // only the portable path exists
  xcorr_u8_scalar(g, k.t8.data(), h, w, C, cstride);
#endif
}

// Window sums (S, then Q) of d's pixels for t's shape, rows of sstride = round_up(Wo, 16).
int32_t* window_sums(Workspace& ws, U8Data& d, const Prepared& t, int path) {
  const int Ho = ws.Hr - t.h + 1, Wo = ws.Wr - t.w + 1;
  const std::ptrdiff_t sstride = round_up(Wo, 16);
  const std::size_t shape = static_cast<std::size_t>(t.shape);
  int32_t* S = d.sums[shape].get(2 * static_cast<std::size_t>(Ho) * sstride);
  if (d.have_sums[shape]) return S;
  int32_t* Q = S + static_cast<std::size_t>(Ho) * sstride;
  int32_t* scratch = ws.scratch.get(window_sums_scratch(ws.Wr));
#if FGAM_X86
  if (path == kAmx || path == kAvx512Vnni || path == kAvx512Bw)
    window_sums_avx512(d.region, t.h, t.w, S, Q, sstride, scratch);
  else if (path == kAvx2)
    window_sums_avx2(d.region, t.h, t.w, S, Q, sstride, scratch);
  else
    window_sums_scalar(d.region, t.h, t.w, S, Q, sstride, scratch);
#else
  (void)path;
  window_sums_scalar(d.region, t.h, t.w, S, Q, sstride, scratch);
#endif
  d.have_sums[shape] = 1;
  return S;
}

// The two halves of T^2 as prepared templates (see Prepared::square), made once.
void square_parts(const Prepared& t) {
  if (!t.square.empty()) return;
  std::vector<uint8_t> hi8(t.raw.size()), lo8(t.raw.size());
  for (std::size_t i = 0; i < t.raw.size(); ++i) {
    const int v = t.raw[i];
    hi8[i] = static_cast<uint8_t>((v * v) >> 8);
    lo8[i] = static_cast<uint8_t>((v * v) & 255);
  }
  for (const std::vector<uint8_t>* part : {&hi8, &lo8}) {
    const View pv{part->data(), t.w, 1, t.h, t.w, false};
    t.square.push_back(prepare(pv, true, t.path, "template", false, true));
  }
}

// Masked NCC (Padfield 2012) over the valid pixels of every window that holds a masked one,
// from exact integer sums over those pixels (n_M, sum I, sum I^2, sum T, sum T^2, sum T I),
// written over the values of the unmasked normalisation. The same portable arithmetic on
// every path. Returns the corrected count of windows with non-zero variance.
long long apply_mask(Workspace& ws, const Prepared& t, int path, const int32_t* C,
                     std::ptrdiff_t cstride, const int32_t* S, long long nonflat, float* out,
                     std::ptrdiff_t ostride) {
  const int h = t.h, w = t.w;
  const int Ho = ws.Hr - h + 1, Wo = ws.Wr - w + 1;
  const std::ptrdiff_t sstride = round_up(Wo, 16);
  const int32_t* Q = S + static_cast<std::size_t>(Ho) * sstride;
  const int32_t* NM = window_sums(ws, ws.mask, t, path);  // valid pixels per window
  const std::size_t plane = static_cast<std::size_t>(round_up(Ho, 32)) * cstride;
  int32_t* XM = ws.corr_masked.get(3 * plane);
  int32_t* XA = XM + plane;
  int32_t* XB = XA + plane;
  square_parts(t);
  xcorr(ws.mask, t, path, XM, cstride);
  xcorr(ws.mask, t.square[0], path, XA, cstride);
  xcorr(ws.mask, t.square[1], path, XB, cstride);
  const double n = static_cast<double>(h) * w;
  const double flat2 = kFlatRel * kFlatRel;
  const double off = kernel_words(t).offset, off_a = kernel_words(t.square[0]).offset,
               off_b = kernel_words(t.square[1]).offset;
  for (int v = 0; v < Ho; ++v)
    for (int u = 0; u < Wo; ++u) {
      const std::ptrdiff_t si = v * sstride + u, ci = v * cstride + u;
      const double nm = NM[si];
      if (nm == n) continue;  // no masked pixel: the unmasked value stands
      const double s = S[si], q = Q[si];
      const double vari_unmasked = n * q - s * s;
      nonflat -= (vari_unmasked > flat2 * s * s) & (vari_unmasked > 0.0);
      const double st = XM[ci] + off * nm;
      const double st2 = 256.0 * (XA[ci] + off_a * nm) + (XB[ci] + off_b * nm);
      const double num = nm * (C[ci] + off * s) - st * s;
      const double vart = nm * st2 - st * st;
      const double vari = nm * q - s * s;
      const bool ok = (nm > 0.0) & (vart > flat2 * st * st) & (vart > 0.0) &
                      (vari > flat2 * s * s) & (vari > 0.0);
      out[v * ostride + u] = ok ? static_cast<float>(num / (std::sqrt(vart) * std::sqrt(vari))) : 0.0f;
      nonflat += ok;
    }
  return nonflat;
}

// NCC of the current region against t into out (Ho x Wo, row stride ostride). Returns the
// number of windows with non-zero variance.
long long ncc_region(Workspace& ws, const Prepared& t, int path, float* out,
                     std::ptrdiff_t ostride) {
  const int h = t.h, w = t.w, Hr = ws.Hr, Wr = ws.Wr;
  const int Ho = Hr - h + 1, Wo = Wr - w + 1;
  if (Ho <= 0 || Wo <= 0) throw std::logic_error("ncc_region: template larger than region");
  if (t.integer) {
    load_u8(ws);
    const std::ptrdiff_t cstride = round_up(Wo, 32) + 32;
    int32_t* Cm = ws.corr.get(static_cast<std::size_t>(round_up(Ho, 32)) * cstride);
    xcorr(ws.pix, t, path, Cm, cstride);
    const int offset = kernel_words(t).offset;
    const int32_t* S = window_sums(ws, ws.pix, t, path);
    const std::ptrdiff_t sstride = round_up(Wo, 16);
    const int32_t* Q = S + static_cast<std::size_t>(Ho) * sstride;
    long long nonflat;
#if FGAM_X86
    if (path == kAmx || path == kAvx512Vnni || path == kAvx512Bw) {
      const std::size_t shape = static_cast<std::size_t>(t.shape);
      double* Y = ws.pix.roots[shape].get(static_cast<std::size_t>(Ho) * sstride);
      if (!ws.pix.have_roots[shape]) {
        inv_root_var_avx512(Ho, Wo, h, w, S, Q, sstride, Y);
        ws.pix.have_roots[shape] = 1;
      }
      nonflat = normalize_u8_avx512(Ho, Wo, h, w, Cm, cstride, S, Q, sstride, offset, t.st,
                                    t.sqrt_vart, out, ostride, Y);
    } else if (path == kAvx2)
      nonflat = normalize_u8_avx2(Ho, Wo, h, w, Cm, cstride, S, Q, sstride, offset, t.st,
                                  t.sqrt_vart, out, ostride);
    else
#endif
      nonflat = normalize_u8_scalar(Ho, Wo, h, w, Cm, cstride, S, Q, sstride, offset, t.st,
                                    t.sqrt_vart, out, ostride);
    if (ws.clipped) nonflat = apply_mask(ws, t, path, Cm, cstride, S, nonflat, out, ostride);
    return nonflat;
  }
  // Float path: the region in double, padded with zeros for the vector lanes.
  if (!ws.have_f64) {
    ws.dstride = round_up(Wr + 16, 8);
    double* D = ws.f64.get(static_cast<std::size_t>(Hr) * ws.dstride);
    for (int y = 0; y < Hr; ++y) {
      double* dst = D + y * ws.dstride;
      for (int x = 0; x < Wr; ++x) dst[x] = read_value(*ws.img, ws.y0 + y, ws.x0 + x);
      for (std::ptrdiff_t x = Wr; x < ws.dstride; ++x) dst[x] = 0.0;
    }
    ws.have_f64 = true;
  }
  const double* D = ws.f64.get(0);
  const std::ptrdiff_t dstride = ws.dstride;
#if FGAM_X86
  switch (path) {
    case kAmx:
    case kAvx512Vnni:
    case kAvx512Bw:
      return ncc_f64_avx512(D, dstride, Hr, Wr, t.tc.data(), h, w, t.sum_tc, t.sst, out, ostride);
    case kAvx2:
      return ncc_f64_avx2(D, dstride, Hr, Wr, t.tc.data(), h, w, t.sum_tc, t.sst, out, ostride);
    default: break;
  }
#endif
  return ncc_f64_scalar(D, dstride, Hr, Wr, t.tc.data(), h, w, t.sum_tc, t.sst, out, ostride);
}

// Numbers the distinct shapes of the integer templates (Prepared::shape); returns how many.
std::size_t number_shapes(std::vector<Prepared>& prep) {
  std::vector<std::pair<int, int>> shapes;
  for (Prepared& p : prep) {
    if (!p.integer) continue;
    const auto key = std::make_pair(p.h, p.w);
    auto it = std::find(shapes.begin(), shapes.end(), key);
    p.shape = static_cast<int>(it - shapes.begin());
    if (it == shapes.end()) shapes.push_back(key);
  }
  return shapes.size();
}

void check_view(const View& v, const char* what) {
  if (v.data == nullptr || v.rows <= 0 || v.cols <= 0)
    throw std::invalid_argument(std::string(what) + " is empty");
}

void check_mask_level(int level) {
  if (level != -1 && (level < 1 || level > 255))
    throw std::invalid_argument("mask_level must be in [1, 255], got " + std::to_string(level));
}

void check_path(int path) {
  if (path < 0 || path >= kNumPaths || !path_supported(path))
    throw std::invalid_argument(std::string("kernel path '") + path_name(path) +
                                "' is not supported on this machine");
}

// Largest of n > 0 values (four running maxima, so the loop is not one long dependency chain).
float max_of(const float* p, std::size_t n) {
  float m0 = p[0], m1 = p[0], m2 = p[0], m3 = p[0];
  std::size_t i = 0;
  for (; i + 4 <= n; i += 4) {
    m0 = p[i] > m0 ? p[i] : m0;
    m1 = p[i + 1] > m1 ? p[i + 1] : m1;
    m2 = p[i + 2] > m2 ? p[i + 2] : m2;
    m3 = p[i + 3] > m3 ? p[i + 3] : m3;
  }
  for (; i < n; ++i) m0 = p[i] > m0 ? p[i] : m0;
  m0 = m1 > m0 ? m1 : m0;
  m2 = m3 > m2 ? m3 : m2;
  return m2 > m0 ? m2 : m0;
}

// 3x3 quadratic least-squares fit around (i, j) of map P; returns the peak offset if the fit
// has a proper maximum within one pixel.
bool quadratic_peak(const float* P, std::ptrdiff_t stride, int i, int j, double& dx, double& dy) {
  double s = 0, sx = 0, sy = 0, sxx = 0, syy = 0, sxy = 0;
  for (int a = -1; a <= 1; ++a)
    for (int b = -1; b <= 1; ++b) {
      const double f = P[(i + a) * stride + (j + b)];
      s += f;
      sx += b * f;
      sy += a * f;
      sxx += b * b * f;
      syy += a * a * f;
      sxy += a * b * f;
    }
  const double gx = sx / 6.0, gy = sy / 6.0;
  const double cxx = (sxx - 2.0 * s / 3.0) / 2.0;
  const double cyy = (syy - 2.0 * s / 3.0) / 2.0;
  const double cxy = sxy / 4.0;
  const double det = 4.0 * cxx * cyy - cxy * cxy;
  if (!(cxx < 0.0) || !(det > 0.0)) return false;
  const double ox = (-2.0 * cyy * gx + cxy * gy) / det;
  const double oy = (-2.0 * cxx * gy + cxy * gx) / det;
  if (!(std::fabs(ox) <= 1.0) || !(std::fabs(oy) <= 1.0)) return false;
  dx = ox;
  dy = oy;
  return true;
}

// Whether P[i][j] is a local maximum: no 8-neighbour inside the H x W map exceeds it.
inline bool is_local_max(const float* P, int H, int W, int i, int j) {
  const float v = P[static_cast<std::size_t>(i) * W + j];
  for (int a = std::max(i - 1, 0); a <= std::min(i + 1, H - 1); ++a)
    for (int b = std::max(j - 1, 0); b <= std::min(j + 1, W - 1); ++b)
      if (P[static_cast<std::size_t>(a) * W + b] > v) return false;
  return true;
}

// The 2 x 2 box averages of rows y0 .. y0 + 2 rows - 1 and columns x0 .. x0 + 2 cols - 1 of v,
// as a contiguous rows x cols view (in buf) of v's type. uint8 averages are rounded half up,
// so that the exact integer kernel applies. With mask_level >= 1 a uint8 average is taken
// over the four pixels below the level only (so it stays below it), and is 255 (clipped)
// where all four are at or above it: a glare's edge keeps the tip pixels beside it.
View half_resolution(const View& v, std::ptrdiff_t y0, std::ptrdiff_t x0, int rows, int cols,
                     int mask_level, AlignedBuffer<unsigned char>& buf) {
  const std::ptrdiff_t item = v.is_float ? static_cast<std::ptrdiff_t>(sizeof(float)) : 1;
  unsigned char* out = buf.get(static_cast<std::size_t>(rows) * cols * item);
  const std::ptrdiff_t sc = v.stride_col;
  for (int i = 0; i < rows; ++i) {
    const unsigned char* r0 = at(v, y0 + 2 * i, x0);
    const unsigned char* r1 = r0 + v.stride_row;
    unsigned char* o = out + static_cast<std::ptrdiff_t>(i) * cols * item;
    if (v.is_float) {
      for (int j = 0; j < cols; ++j) {
        const std::ptrdiff_t y = y0 + 2 * i, x = x0 + 2 * j;
        const double sum = read_value(v, y, x) + read_value(v, y, x + 1) +
                           read_value(v, y + 1, x) + read_value(v, y + 1, x + 1);
        const float f = static_cast<float>(0.25 * sum);
        std::memcpy(o + j * item, &f, sizeof f);
      }
    } else if (mask_level < 0 && sc == 1) {
      for (int j = 0; j < cols; ++j)
        o[j] = static_cast<unsigned char>(
            (r0[2 * j] + r0[2 * j + 1] + r1[2 * j] + r1[2 * j + 1] + 2) >> 2);
    } else {
      for (int j = 0; j < cols; ++j) {
        const int four[4] = {r0[2 * j * sc], r0[(2 * j + 1) * sc], r1[2 * j * sc],
                             r1[(2 * j + 1) * sc]};
        int sum = 0, valid = 0;
        for (int e : four) {
          const bool in = mask_level < 0 || e < mask_level;
          sum += in ? e : 0;
          valid += in;
        }
        // (2 sum + 4) / 8 is (sum + 2) >> 2: no division where no pixel is clipped.
        o[j] = valid == 4   ? static_cast<unsigned char>((sum + 2) >> 2)
               : valid == 0 ? 255
                            : static_cast<unsigned char>((2 * sum + valid) / (2 * valid));
      }
    }
  }
  return View{out, cols * item, item, rows, cols, v.is_float};
}

// A template and its score in the half-resolution pass.
struct CoarseScore {
  float v;
  std::size_t ti;
};

// A local maximum of one template's pooled map.
struct Peak {
  float v;
  int ti;           // template
  std::size_t idx;  // row-major index in its pooled map
};

// Appends every local maximum of the H x W map P (no 8-neighbour higher) to `out`, in row
// order: the maxima of 3 along the rows (in `rowmax`), then of 3 such maxima down the
// columns, as a byte flag per element (`flags`), skipped 8 at a time where all are 0.
FGAM_NOINLINE void collect_local_maxima(const float* P, int H, int W, int ti,
                                        std::vector<float>& rowmax, std::vector<uint8_t>& flags,
                                        std::vector<Peak>& out) {
  rowmax.resize(static_cast<std::size_t>(H) * W);
  flags.assign(static_cast<std::size_t>(W) + 8, 0);
  for (int i = 0; i < H; ++i) {
    const float* p = P + static_cast<std::size_t>(i) * W;
    float* m = rowmax.data() + static_cast<std::size_t>(i) * W;
    m[0] = W > 1 ? std::max(p[0], p[1]) : p[0];
    for (int j = 1; j + 1 < W; ++j) m[j] = std::max(std::max(p[j - 1], p[j]), p[j + 1]);
    if (W > 1) m[W - 1] = std::max(p[W - 2], p[W - 1]);
  }
  uint8_t* f = flags.data();
  for (int i = 0; i < H; ++i) {
    const float* p = P + static_cast<std::size_t>(i) * W;
    const float* up = rowmax.data() + static_cast<std::size_t>(i > 0 ? i - 1 : i) * W;
    const float* mid = rowmax.data() + static_cast<std::size_t>(i) * W;
    const float* down = rowmax.data() + static_cast<std::size_t>(i + 1 < H ? i + 1 : i) * W;
    for (int j = 0; j < W; ++j) f[j] = p[j] >= std::max(std::max(up[j], mid[j]), down[j]);
    for (int j0 = 0; j0 < W; j0 += 8) {
      unsigned long long any;
      std::memcpy(&any, f + j0, 8);  // zero past W
      if (!any) continue;
      for (int j = j0; j < j0 + 8 && j < W; ++j)
        if (f[j]) out.push_back({p[j], ti, static_cast<std::size_t>(i) * W + j});
    }
  }
}

}  // namespace

void match_template(const View& image, const View& templ, int path, float* out, int mask_level) {
  check_view(image, "image");
  check_view(templ, "template");
  check_path(path);
  if (templ.rows > image.rows || templ.cols > image.cols)
    throw std::invalid_argument("template is larger than the image");
  std::vector<Prepared> prep;
  check_mask_level(mask_level);
  prep.push_back(prepare(templ, !image.is_float, path, "template", mask_level >= 0));
  Workspace ws;
  ws.mask_level = mask_level;
  ws.begin(image, 0, 0, image.rows, image.cols, number_shapes(prep));
  const int Wo = image.cols - templ.cols + 1;
  ncc_region(ws, prep[0], path, out, Wo);
}

void locate(const View& image, const std::vector<View>& templates, const int64_t* rois,
            std::size_t n_rois, const LocateParams& params, LocateOutput& out) {
  check_view(image, "image");
  check_path(params.path);
  if (templates.empty()) throw std::invalid_argument("no template given");
  if (params.pool < 1 || params.pool > kMaxPool)
    throw std::invalid_argument("pool must be in [1, " + std::to_string(kMaxPool) + "]");
  if (params.preselect < 0) throw std::invalid_argument("preselect must be >= 0");
  check_mask_level(params.mask_level);
  if (params.candidates < 1 || params.candidates > kMaxCandidates)
    throw std::invalid_argument("candidates must be in [1, " + std::to_string(kMaxCandidates) +
                                "]");
  for (std::size_t q = 0; q < n_rois; ++q) {
    const int64_t* r = rois + 4 * q;
    if (r[2] <= r[0] || r[3] <= r[1])
      throw std::invalid_argument("ROI " + std::to_string(q) + " (" + std::to_string(r[0]) + ", " +
                                  std::to_string(r[1]) + ", " + std::to_string(r[2]) + ", " +
                                  std::to_string(r[3]) +
                                  ") is malformed: need x1 > x0 and y1 > y0");
    const int64_t w = std::min<int64_t>(r[2], image.cols) - std::max<int64_t>(r[0], 0);
    const int64_t h = std::min<int64_t>(r[3], image.rows) - std::max<int64_t>(r[1], 0);
    if (w > 0 && h > 0 && w * h > kMaxRoiPixels)
      throw std::invalid_argument("ROI " + std::to_string(q) + " clipped to the image is " +
                                  std::to_string(w) + " x " + std::to_string(h) +
                                  " pixels; at most " + std::to_string(kMaxRoiPixels) +
                                  " are matched in one ROI");
  }
  std::vector<Prepared> prep;
  prep.reserve(templates.size());
  for (std::size_t i = 0; i < templates.size(); ++i) {
    const std::string what =
        templates.size() == 1 ? std::string("template") : "template " + std::to_string(i);
    check_view(templates[i], what.c_str());
    prep.push_back(prepare(templates[i], !image.is_float, params.path, what, params.mask_level >= 0));
  }
  const double nan = std::numeric_limits<double>::quiet_NaN();
  const double ninf = -std::numeric_limits<double>::infinity();
  out.points.assign(2 * n_rois, nan);
  out.scores.assign(n_rois, ninf);
  out.second.assign(n_rois, ninf);
  out.tindex.assign(n_rois, -1);
  out.status.assign(n_rois, kOk);
  const int n_cand = params.candidates;
  const std::size_t nm = n_rois * static_cast<std::size_t>(n_cand);
  out.cand_points.assign(2 * nm, nan);
  out.cand_scores.assign(nm, ninf);
  out.cand_tindex.assign(nm, -1);
  std::vector<Peak> peaks;
  std::vector<float> rowmax;
  std::vector<uint8_t> flags;
  std::vector<double> kept;  // x, y of the candidates kept so far (ROI-local)

  const int p = params.pool;
  const double half_pool = (p - 1) / 2.0;
  const std::size_t n_shapes = number_shapes(prep);
  Workspace ws;
  ws.mask_level = params.mask_level;
  AlignedBuffer<float> ncc;
  std::vector<std::vector<float>> pooled(prep.size()), rowmaxima(prep.size());
  std::vector<int> ph(prep.size()), pw(prep.size());

  // Preselection: every template at half resolution, prepared once (h = 0: it cannot be
  // scored there, a side being under 2 px or the template constant at that scale; it then
  // ranks after every scored one).
  const std::size_t n_keep =
      params.preselect > 0 ? static_cast<std::size_t>(params.preselect) : prep.size();
  const bool preselect = n_keep < prep.size();
  std::vector<Prepared> coarse(preselect ? prep.size() : 0);
  AlignedBuffer<unsigned char> coarse_pixels;
  for (std::size_t ti = 0; ti < coarse.size(); ++ti) {
    const View& t = templates[ti];
    if (t.rows < 2 || t.cols < 2) continue;
    const View half = half_resolution(t, 0, 0, t.rows / 2, t.cols / 2, -1, coarse_pixels);
    try {
      coarse[ti] =
          prepare(half, !image.is_float, params.path, "template", params.mask_level >= 0);
    } catch (const std::invalid_argument&) {
      coarse[ti] = Prepared();  // constant at half resolution
    }
  }
  const std::size_t n_coarse_shapes = number_shapes(coarse);
  Workspace coarse_ws;
  coarse_ws.mask_level = params.mask_level;
  View coarse_roi;
  std::vector<CoarseScore> ranking;
  std::vector<char> fits(prep.size()), keep(prep.size());

  for (std::size_t q = 0; q < n_rois; ++q) {
    const int64_t* roi = rois + 4 * q;
    const int64_t x0 = std::max<int64_t>(roi[0], 0), y0 = std::max<int64_t>(roi[1], 0);
    const int64_t x1 = std::min<int64_t>(roi[2], image.cols);
    const int64_t y1 = std::min<int64_t>(roi[3], image.rows);
    if (x1 <= x0 || y1 <= y0) {
      out.status[q] = kRoiOutside;
      continue;
    }
    const int Hr = static_cast<int>(y1 - y0), Wr = static_cast<int>(x1 - x0);
    ws.begin(image, static_cast<int>(y0), static_cast<int>(x0), Hr, Wr, n_shapes);
    std::size_t n_fit = 0;
    for (std::size_t ti = 0; ti < prep.size(); ++ti) {
      fits[ti] = Hr >= prep[ti].h + p - 1 && Wr >= prep[ti].w + p - 1;
      n_fit += fits[ti];
    }
    keep = fits;
    if (preselect && n_fit > n_keep) {
      // A template that fits the ROI fits its half (Hr >= h gives Hr / 2 >= h / 2).
      const int Hc = Hr / 2, Wc = Wr / 2;
      coarse_roi = half_resolution(image, y0, x0, Hc, Wc, params.mask_level, coarse_pixels);
      coarse_ws.begin(coarse_roi, 0, 0, Hc, Wc, n_coarse_shapes);
      ranking.clear();
      for (std::size_t ti = 0; ti < prep.size(); ++ti) {
        if (!fits[ti]) continue;
        const Prepared& c = coarse[ti];
        float v = -std::numeric_limits<float>::infinity();
        if (c.h > 0) {
          const int Ho = Hc - c.h + 1, Wo = Wc - c.w + 1;
          float* m = ncc.get(static_cast<std::size_t>(Ho) * Wo);
          ncc_region(coarse_ws, c, params.path, m, Wo);
          v = max_of(m, static_cast<std::size_t>(Ho) * Wo);
        }
        ranking.push_back({v, ti});
      }
      // Best first; ties keep the lower template index.
      std::stable_sort(ranking.begin(), ranking.end(),
                       [](const CoarseScore& a, const CoarseScore& b) { return a.v > b.v; });
      for (std::size_t k = n_keep; k < ranking.size(); ++k) keep[ranking[k].ti] = 0;
    }
    double best = ninf;
    int bt = -1, bi = 0, bj = 0;
    long long nonflat = 0;
    bool any_fits = false;
    for (std::size_t ti = 0; ti < prep.size(); ++ti) {
      const Prepared& t = prep[ti];
      ph[ti] = pw[ti] = 0;
      if (!fits[ti]) continue;
      any_fits = true;
      if (!keep[ti]) continue;  // left out by the preselection
      const int Ho = Hr - t.h + 1, Wo = Wr - t.w + 1;
      float* m = ncc.get(static_cast<std::size_t>(Ho) * Wo);
      nonflat += ncc_region(ws, t, params.path, m, Wo);
      const int Hp = Ho - p + 1, Wp = Wo - p + 1;
      std::vector<float>& P = pooled[ti];
      P.resize(static_cast<std::size_t>(Hp) * Wp);
      if (p == 1) {
        std::copy(m, m + static_cast<std::size_t>(Ho) * Wo, P.begin());
      } else if (p == 2) {
        for (int i = 0; i < Hp; ++i) {
          const float* a = m + i * Wo;
          const float* b = a + Wo;
          float* dst = P.data() + static_cast<std::size_t>(i) * Wp;
          for (int j = 0; j < Wp; ++j) dst[j] = ((a[j] + a[j + 1]) + (b[j] + b[j + 1])) * 0.25f;
        }
      } else {
        const float inv = 1.0f / static_cast<float>(p * p);
        for (int i = 0; i < Hp; ++i)
          for (int j = 0; j < Wp; ++j) {
            float s = 0.0f;
            for (int a = 0; a < p; ++a)
              for (int b = 0; b < p; ++b) s += m[(i + a) * Wo + (j + b)];
            P[static_cast<std::size_t>(i) * Wp + j] = s * inv;
          }
      }
      ph[ti] = Hp;
      pw[ti] = Wp;
      // Row maxima: the map's maximum, its first row, and rows the rival search can skip.
      std::vector<float>& R = rowmaxima[ti];
      R.resize(static_cast<std::size_t>(Hp));
      for (int i = 0; i < Hp; ++i) R[i] = max_of(P.data() + static_cast<std::size_t>(i) * Wp, Wp);
      const float mx = max_of(R.data(), R.size());
      if (mx > best) {
        const int i = static_cast<int>(std::find(R.begin(), R.end(), mx) - R.begin());
        const float* row = P.data() + static_cast<std::size_t>(i) * Wp;
        best = mx;
        bt = static_cast<int>(ti);
        bi = i;
        bj = static_cast<int>(std::find(row, row + Wp, mx) - row);
      }
    }
    if (!any_fits) {
      out.status[q] = kRoiTooSmall;
      continue;
    }
    if (nonflat == 0) {
      out.status[q] = kRoiFlat;
      continue;
    }
    const Prepared& bt_t = prep[bt];
    // Template centre of the best placement, ROI-local.
    const double bcx = bj + half_pool + (bt_t.w - 1) / 2.0;
    const double bcy = bi + half_pool + (bt_t.h - 1) / 2.0;
    double dx = 0.0, dy = 0.0;
    if (params.subpixel && bi >= 1 && bj >= 1 && bi + 1 < ph[bt] && bj + 1 < pw[bt])
      quadratic_peak(pooled[bt].data(), pw[bt], bi, bj, dx, dy);
    out.points[2 * q] = static_cast<double>(x0) + bcx + dx;
    out.points[2 * q + 1] = static_cast<double>(y0) + bcy + dy;
    out.scores[q] = best;
    out.tindex[q] = bt;
    const double excl =
        params.exclusion >= 0.0 ? params.exclusion : std::min(bt_t.h, bt_t.w) / 2.0;
    const double excl2 = excl * excl;
    // The rival peak: the best local maximum (8-neighbourhood, ties allowed) of any
    // template's pooled map whose centre lies farther than `excl` from the best one. A
    // plain maximum outside the radius would pick the flank of the main peak.
    double second = ninf;
    for (std::size_t ti = 0; ti < prep.size(); ++ti) {
      if (ph[ti] == 0) continue;
      const int H = ph[ti], W = pw[ti];
      const double ox = half_pool + (prep[ti].w - 1) / 2.0 - bcx;
      const double oy = half_pool + (prep[ti].h - 1) / 2.0 - bcy;
      const float* P = pooled[ti].data();
      const float* R = rowmaxima[ti].data();
      for (int i = 0; i < H; ++i) {
        if (!(R[i] > second)) continue;
        const double ddy = i + oy;
        const float* row = P + static_cast<std::size_t>(i) * W;
        for (int j = 0; j < W; ++j) {
          const float v = row[j];
          if (!(v > second)) continue;
          const double ddx = j + ox;
          if (ddx * ddx + ddy * ddy <= excl2) continue;
          if (is_local_max(P, H, W, i, j)) second = v;
        }
      }
    }
    out.second[q] = second;

    // Candidates: every local maximum of every pooled map, by decreasing score (ties: lower
    // template index, then row order, so the main peak comes first), each kept if its centre
    // lies farther than `excl` from every one kept before.
    const std::size_t base = q * static_cast<std::size_t>(n_cand);
    auto emit = [&](int slot, int ti, int i, int j, float v) {
      const Prepared& t = prep[ti];
      double sx = 0.0, sy = 0.0;
      if (params.subpixel && i >= 1 && j >= 1 && i + 1 < ph[ti] && j + 1 < pw[ti])
        quadratic_peak(pooled[ti].data(), pw[ti], i, j, sx, sy);
      const std::size_t c = base + static_cast<std::size_t>(slot);
      out.cand_points[2 * c] = static_cast<double>(x0) + j + half_pool + (t.w - 1) / 2.0 + sx;
      out.cand_points[2 * c + 1] = static_cast<double>(y0) + i + half_pool + (t.h - 1) / 2.0 + sy;
      out.cand_scores[c] = v;
      out.cand_tindex[c] = ti;
    };
    if (n_cand == 1) {
      emit(0, bt, bi, bj, static_cast<float>(best));
      continue;
    }
    peaks.clear();
    for (std::size_t ti = 0; ti < prep.size(); ++ti)
      if (ph[ti] > 0)
        collect_local_maxima(pooled[ti].data(), ph[ti], pw[ti], static_cast<int>(ti), rowmax,
                             flags, peaks);
    // A heap, not a sort: the greedy pass usually stops after a few dozen peaks.
    const auto after = [](const Peak& a, const Peak& b) {
      if (a.v != b.v) return a.v < b.v;
      if (a.ti != b.ti) return a.ti > b.ti;
      return a.idx > b.idx;
    };
    std::make_heap(peaks.begin(), peaks.end(), after);
    kept.clear();
    for (auto end = peaks.end(); end != peaks.begin(); --end) {
      std::pop_heap(peaks.begin(), end, after);
      const Peak& pk = *(end - 1);
      const Prepared& t = prep[pk.ti];
      const int i = static_cast<int>(pk.idx / static_cast<std::size_t>(pw[pk.ti]));
      const int j = static_cast<int>(pk.idx % static_cast<std::size_t>(pw[pk.ti]));
      const double cx = j + half_pool + (t.w - 1) / 2.0, cy = i + half_pool + (t.h - 1) / 2.0;
      bool far = true;
      for (std::size_t k = 0; far && k < kept.size(); k += 2) {
        const double ddx = cx - kept[k], ddy = cy - kept[k + 1];
        far = ddx * ddx + ddy * ddy > excl2;
      }
      if (!far) continue;
      emit(static_cast<int>(kept.size() / 2), pk.ti, i, j, pk.v);
      kept.push_back(cx);
      kept.push_back(cy);
      if (kept.size() / 2 == static_cast<std::size_t>(n_cand)) break;
    }
  }
}

}  // namespace fgam
