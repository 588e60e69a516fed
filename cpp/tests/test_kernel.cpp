// Stand-alone test of the matcher kernels without Python: every kernel path this CPU supports
// against a plain double reference of TM_CCOEFF_NORMED (and of the masked NCC, clip level
// 250), on a few shapes, uint8 and float32; on uint8 every path must give the same bits as
// the portable one. Prints one line per case
// and exits 1 on any failure. Built and run under qemu-aarch64 by cpp/tests/run_aarch64.sh.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <random>
#include <vector>

#include "ncc.hpp"

namespace {

// TM_CCOEFF_NORMED in double from the centred sums of each window; flat windows score 0.
std::vector<double> reference(const std::vector<double>& img, int H, int W,
                              const std::vector<double>& tpl, int h, int w) {
  const int Ho = H - h + 1, Wo = W - w + 1;
  const double n = static_cast<double>(h) * w;
  double tm = 0;
  for (double v : tpl) tm += v;
  tm /= n;
  double tss = 0;
  for (double v : tpl) tss += (v - tm) * (v - tm);
  std::vector<double> out(static_cast<std::size_t>(Ho) * Wo);
  for (int v = 0; v < Ho; ++v)
    for (int u = 0; u < Wo; ++u) {
      double m = 0;
      for (int r = 0; r < h; ++r)
        for (int k = 0; k < w; ++k) m += img[(v + r) * W + u + k];
      m /= n;
      double num = 0, iss = 0;
      for (int r = 0; r < h; ++r)
        for (int k = 0; k < w; ++k) {
          const double d = img[(v + r) * W + u + k] - m;
          num += d * (tpl[r * w + k] - tm);
          iss += d * d;
        }
      const bool flat = iss <= 0 || iss <= 1e-12 * n * m * m;
      out[static_cast<std::size_t>(v) * Wo + u] = flat ? 0.0 : num / std::sqrt(tss * iss);
    }
  return out;
}

// Masked NCC in double: each window scored on its pixels below `level` only.
std::vector<double> masked_reference(const std::vector<double>& img, int H, int W,
                                     const std::vector<double>& tpl, int h, int w, int level) {
  const int Ho = H - h + 1, Wo = W - w + 1;
  std::vector<double> out(static_cast<std::size_t>(Ho) * Wo, 0.0);
  for (int v = 0; v < Ho; ++v)
    for (int u = 0; u < Wo; ++u) {
      double nm = 0, mi = 0, mt = 0;
      for (int r = 0; r < h; ++r)
        for (int k = 0; k < w; ++k)
          if (img[(v + r) * W + u + k] < level) {
            nm += 1;
            mi += img[(v + r) * W + u + k];
            mt += tpl[r * w + k];
          }
      if (nm == 0) continue;
      mi /= nm;
      mt /= nm;
      double num = 0, ssi = 0, sst = 0;
      for (int r = 0; r < h; ++r)
        for (int k = 0; k < w; ++k)
          if (img[(v + r) * W + u + k] < level) {
            const double di = img[(v + r) * W + u + k] - mi, dt = tpl[r * w + k] - mt;
            num += di * dt;
            ssi += di * di;
            sst += dt * dt;
          }
      const bool flat = ssi <= 1e-12 * nm * mi * mi || sst <= 1e-12 * nm * mt * mt || ssi <= 0 ||
                        sst <= 0;
      out[static_cast<std::size_t>(v) * Wo + u] = flat ? 0.0 : num / std::sqrt(ssi * sst);
    }
  return out;
}

struct Shape {
  int H, W, h, w;
};

int failures = 0;

void check(bool ok, const char* what, const Shape& s, const char* path, double err) {
  std::printf("%-4s %-28s %3dx%-3d tpl %2dx%-2d %-12s max err %.2e\n", ok ? "ok" : "FAIL", what,
              s.H, s.W, s.h, s.w, path, err);
  if (!ok) ++failures;
}

}  // namespace

int main() {
  using namespace fgam;
  const Shape shapes[] = {{9, 11, 1, 2},    {30, 37, 3, 5},    {100, 100, 40, 30},
                          {100, 100, 30, 40}, {64, 150, 17, 60}, {41, 90, 5, 70}};
  std::mt19937 rng(7);
  for (const Shape& s : shapes) {
    // A smooth image with noise, and a template cut from it with a few pixels changed.
    std::vector<uint8_t> img(static_cast<std::size_t>(s.H) * s.W);
    for (int y = 0; y < s.H; ++y)
      for (int x = 0; x < s.W; ++x) {
        const double v = 128 + 90 * std::sin(x / 3.0) * std::cos(y / 4.0) +
                         static_cast<int>(rng() % 41) - 20;
        img[static_cast<std::size_t>(y) * s.W + x] =
            static_cast<uint8_t>(v < 0 ? 0 : (v > 255 ? 255 : v));
      }
    std::vector<uint8_t> tpl(static_cast<std::size_t>(s.h) * s.w);
    const int ty = (s.H - s.h) / 2, tx = (s.W - s.w) / 3;
    for (int r = 0; r < s.h; ++r)
      for (int k = 0; k < s.w; ++k)
        tpl[static_cast<std::size_t>(r) * s.w + k] = img[(ty + r) * s.W + tx + k];
    for (std::size_t i = 0; i < tpl.size(); i += 7) tpl[i] = static_cast<uint8_t>(rng());
    const std::vector<double> imgd(img.begin(), img.end()), tpld(tpl.begin(), tpl.end());
    const std::vector<double> ref = reference(imgd, s.H, s.W, tpld, s.h, s.w);
    const std::vector<float> imgf(img.begin(), img.end()), tplf(tpl.begin(), tpl.end());

    const View iv{img.data(), s.W, 1, s.H, s.W, false};
    const View tv{tpl.data(), s.w, 1, s.h, s.w, false};
    const View ivf{reinterpret_cast<const unsigned char*>(imgf.data()),
                   static_cast<std::ptrdiff_t>(s.W * sizeof(float)), sizeof(float), s.H, s.W,
                   true};
    const View tvf{reinterpret_cast<const unsigned char*>(tplf.data()),
                   static_cast<std::ptrdiff_t>(s.w * sizeof(float)), sizeof(float), s.h, s.w,
                   true};
    std::vector<float> portable(ref.size());
    match_template(iv, tv, kScalar, portable.data());
    // The same image with a saturated disc over part of the template's place.
    std::vector<uint8_t> glare(img);
    const double cx = tx + s.w * 0.7, cy = ty + s.h * 0.4, rad = 0.3 * (s.h + s.w) / 2 + 1;
    for (int y = 0; y < s.H; ++y)
      for (int x = 0; x < s.W; ++x)
        if ((x - cx) * (x - cx) + (y - cy) * (y - cy) < rad * rad)
          glare[static_cast<std::size_t>(y) * s.W + x] = 255;
    const View gv{glare.data(), s.W, 1, s.H, s.W, false};
    const std::vector<double> glared(glare.begin(), glare.end());
    const std::vector<double> mref = masked_reference(glared, s.H, s.W, tpld, s.h, s.w, 250);
    std::vector<float> mportable(ref.size());
    match_template(gv, tv, kScalar, mportable.data(), 250);
    // locate with the preselection (half-resolution pass) over the template and its mirror
    // image, masked, on the glared image: the portable path's output, to compare with.
    std::vector<uint8_t> mirror(tpl.rbegin(), tpl.rend());
    const View mv{mirror.data(), s.w, 1, s.h, s.w, false};
    const int64_t halves[8] = {0, 0, s.W, s.H, s.W / 3, -2, s.W, s.H - 1};
    const auto preselected = [&](int path, int preselect) {
      LocateParams lp;
      lp.path = path;
      lp.candidates = 3;
      lp.mask_level = 250;
      lp.preselect = preselect;
      lp.pool = std::min(2, std::min(s.h, s.w));
      LocateOutput lo;
      locate(gv, {tv, mv}, halves, 2, lp, lo);
      return lo;
    };
    const LocateOutput pre_portable = preselected(kScalar, 1);
    const auto same_output = [](const LocateOutput& a, const LocateOutput& b) {
      const auto eq = [](const auto& x, const auto& y) {
        return x.size() == y.size() &&
               std::memcmp(x.data(), y.data(), x.size() * sizeof(x[0])) == 0;
      };
      return eq(a.points, b.points) && eq(a.scores, b.scores) && eq(a.second, b.second) &&
             eq(a.tindex, b.tindex) && eq(a.status, b.status) &&
             eq(a.cand_points, b.cand_points) && eq(a.cand_scores, b.cand_scores) &&
             eq(a.cand_tindex, b.cand_tindex);
    };
    for (int p = 0; p < kNumPaths; ++p) {
      if (!path_supported(p)) continue;
      check(same_output(preselected(p, 1), pre_portable), "preselect=1 equals portable", s,
            path_name(p), 0.0);
      check(same_output(preselected(p, 2), preselected(p, 0)), "preselect=2 equals all", s,
            path_name(p), 0.0);
      std::vector<float> got(ref.size()), gotf(ref.size());
      match_template(iv, tv, p, got.data());
      match_template(ivf, tvf, p, gotf.data());
      double err = 0, errf = 0;
      for (std::size_t i = 0; i < ref.size(); ++i) {
        err = std::fmax(err, std::fabs(got[i] - ref[i]));
        errf = std::fmax(errf, std::fabs(gotf[i] - ref[i]));
      }
      check(err < 1e-6, "uint8 vs reference", s, path_name(p), err);
      check(errf < 1e-5, "float32 vs reference", s, path_name(p), errf);
      const bool same = std::memcmp(got.data(), portable.data(), got.size() * sizeof(float)) == 0;
      check(same, "uint8 bits equal portable", s, path_name(p), 0.0);
      std::vector<float> masked(ref.size());
      match_template(gv, tv, p, masked.data(), 250);
      double merr = 0;
      for (std::size_t i = 0; i < ref.size(); ++i)
        merr = std::fmax(merr, std::fabs(masked[i] - mref[i]));
      check(merr < 1e-6, "masked vs reference", s, path_name(p), merr);
      check(std::memcmp(masked.data(), mportable.data(), masked.size() * sizeof(float)) == 0,
            "masked bits equal portable", s, path_name(p), 0.0);
      // locate (no pooling, integer peak) gives the first maximum of the same map.
      const int64_t roi[4] = {0, 0, s.W, s.H};
      LocateParams lp;
      lp.path = p;
      lp.pool = 1;
      lp.subpixel = false;
      LocateOutput lo;
      locate(iv, {tv}, roi, 1, lp, lo);
      std::size_t best = 0;
      for (std::size_t i = 1; i < got.size(); ++i)
        if (got[i] > got[best]) best = i;
      const int Wo = s.W - s.w + 1;
      const double ex = static_cast<double>(best % Wo) + (s.w - 1) / 2.0;
      const double ey = static_cast<double>(best / Wo) + (s.h - 1) / 2.0;
      const double dist = std::hypot(lo.points[0] - ex, lo.points[1] - ey);
      check(dist == 0.0 && lo.scores[0] == got[best], "locate takes the map's peak", s,
            path_name(p), dist);
    }
  }
  std::printf("%s: %d failure(s)\n", failures ? "FAILED" : "passed", failures);
  return failures ? 1 : 0;
}
