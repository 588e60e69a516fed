// Python bindings of the matcher kernels (fgam._matcher). Inputs are validated in
// fgam.matcher; the checks here only keep the interpreter safe.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <stdexcept>
#include <string>
#include <vector>

#include "area.hpp"
#include "ncc.hpp"

namespace py = pybind11;

namespace {

fgam::View to_view(const py::array& a, const char* what) {
  if (a.ndim() != 2) throw std::invalid_argument(std::string(what) + " must be 2-D");
  fgam::View v;
  // Compare by kind and size, not identity: an unpickled array carries an equal dtype
  // object that is not numpy's singleton.
  const py::dtype dt = a.dtype();
  if (dt.kind() == 'u' && dt.itemsize() == 1) {
    v.is_float = false;
  } else if (dt.kind() == 'f' && dt.itemsize() == 4 && dt.byteorder() != '>') {
    v.is_float = true;
  } else {
    throw std::invalid_argument(std::string(what) + " must be uint8 or float32, got " +
                                std::string(py::str(a.dtype())));
  }
  if (a.shape(0) <= 0 || a.shape(1) <= 0)
    throw std::invalid_argument(std::string(what) + " is empty");
  if (a.shape(0) > (1 << 30) || a.shape(1) > (1 << 30))
    throw std::invalid_argument(std::string(what) + " is too large");
  v.data = static_cast<const unsigned char*>(a.data());
  v.rows = static_cast<int>(a.shape(0));
  v.cols = static_cast<int>(a.shape(1));
  v.stride_row = a.strides(0);
  v.stride_col = a.strides(1);
  return v;
}

int path_from_name(const std::string& name) {
  if (name.empty()) return fgam::best_path();
  for (int p = 0; p < fgam::kNumPaths; ++p)
    if (name == fgam::path_name(p)) {
      if (!fgam::path_supported(p))
        throw std::invalid_argument("kernel path '" + name + "' is not supported on this CPU");
      return p;
    }
  throw std::invalid_argument("unknown kernel path '" + name + "'");
}

py::array_t<float> match_template(const py::array& image, const py::array& templ,
                                  const std::string& path, int mask_level) {
  const fgam::View iv = to_view(image, "image");
  const fgam::View tv = to_view(templ, "template");
  const int p = path_from_name(path);
  if (tv.rows > iv.rows || tv.cols > iv.cols)
    throw std::invalid_argument("template is larger than the image");
  py::array_t<float> out({iv.rows - tv.rows + 1, iv.cols - tv.cols + 1});
  float* o = out.mutable_data();
  {
    py::gil_scoped_release release;
    fgam::match_template(iv, tv, p, o, mask_level);
  }
  return out;
}

py::tuple locate(const py::array& image, const std::vector<py::array>& templates,
                 const py::array_t<int64_t, py::array::c_style>& rois, int pool, bool subpixel,
                 double exclusion, const std::string& path, int candidates, int mask_level,
                 int preselect) {
  const fgam::View iv = to_view(image, "image");
  std::vector<fgam::View> tv;
  tv.reserve(templates.size());
  for (const py::array& t : templates) tv.push_back(to_view(t, "template"));
  if (rois.ndim() != 2 || rois.shape(1) != 4)
    throw std::invalid_argument("rois must have shape (n, 4)");
  fgam::LocateParams params;
  params.pool = pool;
  params.subpixel = subpixel;
  params.exclusion = exclusion;
  params.path = path_from_name(path);
  params.candidates = candidates;
  params.mask_level = mask_level;
  params.preselect = preselect;
  const std::size_t n = static_cast<std::size_t>(rois.shape(0));
  const int64_t* r = rois.data();
  fgam::LocateOutput out;
  {
    py::gil_scoped_release release;
    fgam::locate(iv, tv, r, n, params, out);
  }
  const py::ssize_t nn = static_cast<py::ssize_t>(n);
  py::array_t<double> points({nn, py::ssize_t{2}});
  py::array_t<double> scores(nn), second(nn);
  py::array_t<int64_t> tindex(nn);
  py::array_t<int8_t> status(nn);
  std::copy(out.points.begin(), out.points.end(), points.mutable_data());
  std::copy(out.scores.begin(), out.scores.end(), scores.mutable_data());
  std::copy(out.second.begin(), out.second.end(), second.mutable_data());
  std::copy(out.tindex.begin(), out.tindex.end(), tindex.mutable_data());
  std::copy(out.status.begin(), out.status.end(), status.mutable_data());
  const py::ssize_t mm = static_cast<py::ssize_t>(params.candidates);
  py::array_t<double> cpoints({nn, mm, py::ssize_t{2}});
  py::array_t<double> cscores({nn, mm});
  py::array_t<int64_t> ctindex({nn, mm});
  std::copy(out.cand_points.begin(), out.cand_points.end(), cpoints.mutable_data());
  std::copy(out.cand_scores.begin(), out.cand_scores.end(), cscores.mutable_data());
  std::copy(out.cand_tindex.begin(), out.cand_tindex.end(), ctindex.mutable_data());
  return py::make_tuple(points, scores, tindex, second, status, cpoints, cscores, ctindex);
}

py::array_t<float> area_downscale(const py::array_t<uint8_t, py::array::c_style>& image, int fy,
                                  int fx, const std::string& path) {
  if (image.ndim() != 2) throw std::invalid_argument("image must be 2-D");
  const int p = path_from_name(path);
  if (fy < 1 || fx < 1 || static_cast<long long>(fy) * fx > fgam::kMaxAreaFactor)
    throw std::invalid_argument("factors must be >= 1 with fy * fx <= " +
                                std::to_string(fgam::kMaxAreaFactor));
  const py::ssize_t H = image.shape(0), W = image.shape(1);
  if (H < fy || W < fx || H > (1 << 30) || W > (1 << 30))
    throw std::invalid_argument("the image does not hold one box of the factors");
  py::array_t<float> out({H / fy, W / fx});
  float* o = out.mutable_data();
  const uint8_t* src = image.data();
  {
    py::gil_scoped_release release;
    fgam::area_downscale_u8(src, W, static_cast<int>(H), static_cast<int>(W), fy, fx, o, p);
  }
  return out;
}

}  // namespace

PYBIND11_MODULE(_matcher, m) {
  m.doc() = "NCC template matching kernels of fgam (see fgam.matcher).";
  m.def("kernel_path", []() { return std::string(fgam::path_name(fgam::best_path())); },
        "Name of the fastest kernel path this CPU supports (never avx512bw: see best_path).");
  m.def(
      "available_paths",
      []() {
        std::vector<std::string> names;
        for (int p = 0; p < fgam::kNumPaths; ++p)
          if (fgam::path_supported(p)) names.emplace_back(fgam::path_name(p));
        return names;
      },
      "Names of the kernel paths this CPU supports, slowest first.");
  m.def("match_template", &match_template, py::arg("image"), py::arg("template"),
        py::arg("path") = std::string(), py::arg("mask_level") = -1,
        "Full TM_CCOEFF_NORMED map (float32); mask_level >= 1: masked NCC.");
  m.def("locate", &locate, py::arg("image"), py::arg("templates"), py::arg("rois"),
        py::arg("pool"), py::arg("subpixel"), py::arg("exclusion"),
        py::arg("path") = std::string(), py::arg("candidates") = 1, py::arg("mask_level") = -1,
        py::arg("preselect") = 0,
        "Per-ROI peak search; returns (points, scores, template_index, second_scores, status, "
        "candidate_points, candidate_scores, candidate_templates).");
  m.def("area_downscale", &area_downscale, py::arg("image"), py::arg("fy"), py::arg("fx"),
        py::arg("path") = std::string(),
        "Box averages of fy x fx pixels, rounded as cv2.INTER_AREA, divided by 255 (float32).");
  m.attr("MAX_AREA_FACTOR") = fgam::kMaxAreaFactor;
  m.attr("MAX_ROI_PIXELS") = fgam::kMaxRoiPixels;
  m.attr("MAX_POOL") = fgam::kMaxPool;
}
