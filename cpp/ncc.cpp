// NCC maps (integer-exact for uint8, double-accumulated for float) and the per-ROI search.
#include "ncc.hpp"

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

inline std::ptrdiff_t round_up(std::ptrdiff_t x, std::ptrdiff_t m) { return (x + m - 1) / m * m; }

struct FreeDeleter {
  void operator()(void* p) const { std::free(p); }
};

// A 64-byte aligned, zero-initialised buffer that grows on demand and is reused across ROIs.
template <class T>
class Buffer {
 public:
  T* get(std::size_t n) {
    if (n > cap_) {
      const std::size_t bytes = static_cast<std::size_t>(round_up(
          static_cast<std::ptrdiff_t>(std::max<std::size_t>(n, 1) * sizeof(T)), 64));
      ptr_.reset(static_cast<T*>(std::aligned_alloc(64, bytes)));
      if (!ptr_) throw std::bad_alloc();
      cap_ = bytes / sizeof(T);
    }
    return ptr_.get();
  }

 private:
  std::unique_ptr<T, FreeDeleter> ptr_;
  std::size_t cap_ = 0;
};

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

// A template prepared once per call.
struct Prepared {
  int h = 0, w = 0;
  bool integer = false;  // exact uint8 path
  // integer path
  std::vector<int8_t> t8;  // T - 128
  AmxTemplate amx;         // for the AMX path (empty otherwise)
  int64_t st = 0;          // sum T
  double sqrt_vart = 0.0;  // sqrt(n * sum T^2 - (sum T)^2)
  // float path
  std::vector<double> tc;  // T - mean(T)
  double sum_tc = 0.0, sst = 0.0;
};

// Window sums of squares stay below 2^31 in int32.
constexpr int64_t kMaxIntTerms = (int64_t{1} << 31) / (255 * 255);

Prepared prepare(const View& t, bool image_is_u8, int path, const std::string& what) {
  Prepared p;
  p.h = t.rows;
  p.w = t.cols;
  const int64_t n = static_cast<int64_t>(p.h) * p.w;
  if (n <= 0) throw std::invalid_argument(what + " is empty");
  p.integer = image_is_u8 && !t.is_float && n < kMaxIntTerms;
  if (p.integer) {
    p.t8.resize(static_cast<std::size_t>(n));
    int64_t s = 0, s2 = 0;
    for (int r = 0; r < p.h; ++r)
      for (int k = 0; k < p.w; ++k) {
        const int v = *at(t, r, k);
        s += v;
        s2 += static_cast<int64_t>(v) * v;
        p.t8[static_cast<std::size_t>(r) * p.w + k] = static_cast<int8_t>(v - 128);
      }
    const int64_t vart = n * s2 - s * s;
    if (vart == 0 || static_cast<double>(vart) <= kFlatRel * kFlatRel * double(s) * double(s))
      throw std::invalid_argument(what +
                                  " is constant (up to float32 rounding): it can match nothing");
    p.st = s;
    p.sqrt_vart = std::sqrt(static_cast<double>(vart));
    if (path == kAmx && xcorr_u8_amx_fits(p.w)) p.amx = amx_template(p.t8.data(), p.h, p.w);
    return p;
  }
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

struct Workspace {
  Buffer<uint8_t> u8;
  Buffer<int32_t> scratch;
  Buffer<int32_t> corr;
  Buffer<double> f64;
};

// NCC of the region (y0, x0, Hr, Wr) of img against t, into out (Ho x Wo, row stride ostride).
// Returns the number of windows with non-zero variance.
long long ncc_region(const View& img, int y0, int x0, int Hr, int Wr, const Prepared& t, int path,
                     Workspace& ws, float* out, std::ptrdiff_t ostride) {
  const int h = t.h, w = t.w;
  const int Ho = Hr - h + 1, Wo = Wr - w + 1;
  if (Ho <= 0 || Wo <= 0) throw std::logic_error("ncc_region: template larger than region");
  if (t.integer) {
    const std::ptrdiff_t istride = round_up(Wr + 64, 64);
    // 32 more zero rows for the AMX tiles.
    uint8_t* I = ws.u8.get(static_cast<std::size_t>(Hr + 32) * istride);
    std::memset(I + static_cast<std::size_t>(Hr) * istride, 0, 32 * static_cast<std::size_t>(istride));
    for (int y = 0; y < Hr; ++y) {
      uint8_t* dst = I + y * istride;
      if (img.stride_col == 1) {
        std::memcpy(dst, at(img, y0 + y, x0), static_cast<std::size_t>(Wr));
      } else {
        for (int x = 0; x < Wr; ++x) dst[x] = *at(img, y0 + y, x0 + x);
      }
      std::memset(dst + Wr, 0, static_cast<std::size_t>(istride - Wr));
    }
    const std::ptrdiff_t cstride = round_up(Wo, 32) + 32;
    int32_t* Cm = ws.corr.get(static_cast<std::size_t>(round_up(Ho, 32)) * cstride);
    switch (path) {
      case kAmx:
        if (!t.amx.words.empty()) {
          xcorr_u8_amx(I, istride, Hr, Wr, t.amx, h, w, Cm, cstride);
          break;
        }
        xcorr_u8_vnni(I, istride, Hr, Wr, t.t8.data(), h, w, Cm, cstride);
        break;
      case kAvx512Vnni: xcorr_u8_vnni(I, istride, Hr, Wr, t.t8.data(), h, w, Cm, cstride); break;
      case kAvx2: xcorr_u8_avx2(I, istride, Hr, Wr, t.t8.data(), h, w, Cm, cstride); break;
      default: xcorr_u8_scalar(I, istride, Hr, Wr, t.t8.data(), h, w, Cm, cstride); break;
    }
    int32_t* scratch = ws.scratch.get(normalize_scratch(Wr));
    switch (path) {
      case kAmx:
      case kAvx512Vnni:
        return normalize_u8_avx512(I, istride, Hr, Wr, h, w, Cm, cstride, t.st, t.sqrt_vart,
                                   scratch, out, ostride);
      case kAvx2:
        return normalize_u8_avx2(I, istride, Hr, Wr, h, w, Cm, cstride, t.st, t.sqrt_vart,
                                 scratch, out, ostride);
      default:
        return normalize_u8_scalar(I, istride, Hr, Wr, h, w, Cm, cstride, t.st, t.sqrt_vart,
                                   scratch, out, ostride);
    }
  }
  // Float path: the region in double, padded with zeros for the vector lanes.
  const std::ptrdiff_t dstride = round_up(Wr + 16, 8);
  double* D = ws.f64.get(static_cast<std::size_t>(Hr) * dstride);
  for (int y = 0; y < Hr; ++y) {
    double* dst = D + y * dstride;
    for (int x = 0; x < Wr; ++x) dst[x] = read_value(img, y0 + y, x0 + x);
    for (std::ptrdiff_t x = Wr; x < dstride; ++x) dst[x] = 0.0;
  }
  switch (path) {
    case kAmx:
    case kAvx512Vnni:
      return ncc_f64_avx512(D, dstride, Hr, Wr, t.tc.data(), h, w, t.sum_tc, t.sst, out, ostride);
    case kAvx2:
      return ncc_f64_avx2(D, dstride, Hr, Wr, t.tc.data(), h, w, t.sum_tc, t.sst, out, ostride);
    default:
      return ncc_f64_scalar(D, dstride, Hr, Wr, t.tc.data(), h, w, t.sum_tc, t.sst, out, ostride);
  }
}

void check_view(const View& v, const char* what) {
  if (v.data == nullptr || v.rows <= 0 || v.cols <= 0)
    throw std::invalid_argument(std::string(what) + " is empty");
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

// A local maximum of one template's pooled map.
struct Peak {
  float v;
  int ti;           // template
  std::size_t idx;  // row-major index in its pooled map
};

}  // namespace

void match_template(const View& image, const View& templ, int path, float* out) {
  check_view(image, "image");
  check_view(templ, "template");
  check_path(path);
  if (templ.rows > image.rows || templ.cols > image.cols)
    throw std::invalid_argument("template is larger than the image");
  const Prepared t = prepare(templ, !image.is_float, path, "template");
  Workspace ws;
  const int Wo = image.cols - templ.cols + 1;
  ncc_region(image, 0, 0, image.rows, image.cols, t, path, ws, out, Wo);
}

void locate(const View& image, const std::vector<View>& templates, const int64_t* rois,
            std::size_t n_rois, const LocateParams& params, LocateOutput& out) {
  check_view(image, "image");
  check_path(params.path);
  if (templates.empty()) throw std::invalid_argument("no template given");
  if (params.pool < 1) throw std::invalid_argument("pool must be >= 1");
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
  }
  std::vector<Prepared> prep;
  prep.reserve(templates.size());
  for (std::size_t i = 0; i < templates.size(); ++i) {
    const std::string what =
        templates.size() == 1 ? std::string("template") : "template " + std::to_string(i);
    check_view(templates[i], what.c_str());
    prep.push_back(prepare(templates[i], !image.is_float, params.path, what));
  }
  const double nan = std::numeric_limits<double>::quiet_NaN();
  const double ninf = -std::numeric_limits<double>::infinity();
  out.points.assign(2 * n_rois, nan);
  out.scores.assign(n_rois, ninf);
  out.second.assign(n_rois, ninf);
  out.tindex.assign(n_rois, -1);
  out.status.assign(n_rois, kOk);
  const int m = params.candidates;
  const std::size_t nm = n_rois * static_cast<std::size_t>(m);
  out.cand_points.assign(2 * nm, nan);
  out.cand_scores.assign(nm, ninf);
  out.cand_tindex.assign(nm, -1);
  std::vector<Peak> peaks;
  std::vector<double> kept;  // x, y of the candidates kept so far (ROI-local)

  const int p = params.pool;
  const double half_pool = (p - 1) / 2.0;
  Workspace ws;
  Buffer<float> ncc;
  std::vector<std::vector<float>> pooled(prep.size());
  std::vector<int> ph(prep.size()), pw(prep.size());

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
    double best = ninf;
    int bt = -1, bi = 0, bj = 0;
    long long nonflat = 0;
    bool any_fits = false;
    for (std::size_t ti = 0; ti < prep.size(); ++ti) {
      const Prepared& t = prep[ti];
      ph[ti] = pw[ti] = 0;
      if (Hr < t.h + p - 1 || Wr < t.w + p - 1) continue;
      any_fits = true;
      const int Ho = Hr - t.h + 1, Wo = Wr - t.w + 1;
      float* m = ncc.get(static_cast<std::size_t>(Ho) * Wo);
      nonflat += ncc_region(image, static_cast<int>(y0), static_cast<int>(x0), Hr, Wr, t,
                            params.path, ws, m, Wo);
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
      const std::size_t np = static_cast<std::size_t>(Hp) * Wp;
      const float mx = max_of(P.data(), np);
      if (mx > best) {
        const std::size_t at = static_cast<std::size_t>(
            std::find(P.begin(), P.begin() + static_cast<std::ptrdiff_t>(np), mx) - P.begin());
        best = mx;
        bt = static_cast<int>(ti);
        bi = static_cast<int>(at / static_cast<std::size_t>(Wp));
        bj = static_cast<int>(at % static_cast<std::size_t>(Wp));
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
      for (int i = 0; i < H; ++i) {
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
    const std::size_t base = q * static_cast<std::size_t>(m);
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
    if (m == 1) {
      emit(0, bt, bi, bj, static_cast<float>(best));
      continue;
    }
    peaks.clear();
    for (std::size_t ti = 0; ti < prep.size(); ++ti) {
      const int H = ph[ti], W = pw[ti];
      const float* P = pooled[ti].data();
      for (int i = 0; i < H; ++i)
        for (int j = 0; j < W; ++j)
          if (is_local_max(P, H, W, i, j))
            peaks.push_back({P[static_cast<std::size_t>(i) * W + j], static_cast<int>(ti),
                             static_cast<std::size_t>(i) * W + j});
    }
    std::sort(peaks.begin(), peaks.end(), [](const Peak& a, const Peak& b) {
      if (a.v != b.v) return a.v > b.v;
      if (a.ti != b.ti) return a.ti < b.ti;
      return a.idx < b.idx;
    });
    kept.clear();
    for (const Peak& pk : peaks) {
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
      if (kept.size() / 2 == static_cast<std::size_t>(m)) break;
    }
  }
}

}  // namespace fgam
