// pybind11 bindings of csrc/ as the module sspn_ops._C, over plain NumPy buffers (torch hands
// them over zero-copy with Tensor.numpy()), so this module never sees a torch header and does
// not depend on the torch version. Every buffer is checked here: a wrong shape, dtype or
// layout raises ValueError/TypeError instead of reaching the kernels.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <optional>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "parallel_for.h"
#include "deformable.h"
#include "propagate.h"
#include "workspace.h"

namespace py = pybind11;

namespace {

sspn::Center parse_center(const std::string& s) {
  if (s == "current") return sspn::Center::Current;
  if (s == "initial") return sspn::Center::Initial;
  throw py::value_error("center must be 'current' or 'initial', got '" + s + "'");
}
sspn::Padding parse_padding(const std::string& s) {
  if (s == "zeros") return sspn::Padding::Zeros;
  if (s == "replicate") return sspn::Padding::Replicate;
  throw py::value_error("padding must be 'zeros' or 'replicate', got '" + s + "'");
}
sspn::Inject parse_inject(const std::string& s) {
  if (s == "after") return sspn::Inject::After;
  if (s == "before") return sspn::Inject::Before;
  throw py::value_error("inject must be 'after' or 'before', got '" + s + "'");
}

std::string shape_str(const std::vector<py::ssize_t>& shape) {
  std::ostringstream os;
  os << "(";
  for (size_t i = 0; i < shape.size(); ++i) os << (i ? ", " : "") << shape[i];
  os << ")";
  return os.str();
}

// Checks one buffer and returns its data pointer; `expected` is the exact shape.
template <typename T>
T* checked(const std::optional<py::array>& arr, const char* name,
           const std::vector<py::ssize_t>& expected, bool writable, bool required) {
  if (!arr.has_value() || arr->is_none()) {
    if (required) throw py::value_error(std::string(name) + " is required");
    return nullptr;
  }
  const py::array& a = *arr;
  if (!a.dtype().is(py::dtype::of<T>()))
    throw py::type_error(std::string(name) + " has dtype " + std::string(py::str(a.dtype())) +
                         ", expected " + std::string(py::str(py::dtype::of<T>())));
  std::vector<py::ssize_t> shape(a.shape(), a.shape() + a.ndim());
  if (shape != expected)
    throw py::value_error(std::string(name) + " has shape " + shape_str(shape) + ", expected " +
                          shape_str(expected));
  if (!(a.flags() & py::array::c_style))
    throw py::value_error(std::string(name) + " must be C-contiguous");
  if (writable && !a.writeable()) throw py::value_error(std::string(name) + " must be writable");
  return static_cast<T*>(const_cast<void*>(a.data()));
}

sspn::PropagateConfig make_config(const py::array& x, const py::array& affinity, bool has_conf,
                                  bool has_sparse, int kernel_size, int dilation, int iterations,
                                  const std::string& center, const std::string& padding,
                                  const std::string& inject) {
  if (x.ndim() != 4)
    throw py::value_error("x must be 4-D (B,C,H,W), got " + std::to_string(x.ndim()) + "-D");
  if (affinity.ndim() != 4)
    throw py::value_error("affinity must be 4-D (B,K,H,W), got " +
                          std::to_string(affinity.ndim()) + "-D");
  sspn::PropagateConfig cfg;
  cfg.batch = x.shape(0);
  cfg.channels = x.shape(1);
  cfg.height = x.shape(2);
  cfg.width = x.shape(3);
  cfg.kernel_size = kernel_size;
  cfg.dilation = dilation;
  cfg.iterations = iterations;
  cfg.affinity_channels = static_cast<int>(affinity.shape(1));
  cfg.center = parse_center(center);
  cfg.padding = parse_padding(padding);
  cfg.inject = parse_inject(inject);
  cfg.has_confidence = has_conf;
  cfg.has_sparse = has_sparse;
  const std::string err = sspn::validate(cfg);
  if (!err.empty()) throw py::value_error(err);
  return cfg;
}

using OptArray = std::optional<py::array>;

bool given(const OptArray& a) { return a.has_value() && !a->is_none(); }

// Whether the call has sparse input; both halves of the pair or neither.
bool sparse_given(const OptArray& sparse, const OptArray& sparse_weight) {
  if (given(sparse) != given(sparse_weight))
    throw py::value_error("sparse and sparse_weight must be given together");
  return given(sparse);
}

template <typename T>
void forward(const py::array& x, const py::array& affinity, const OptArray& confidence,
             const OptArray& sparse, const OptArray& sparse_weight, const py::array& out,
             const OptArray& states, int kernel_size, int dilation, int iterations,
             const std::string& center, const std::string& padding, const std::string& inject,
             int num_threads) {
  const auto cfg = make_config(x, affinity, given(confidence), sparse_given(sparse, sparse_weight),
                               kernel_size, dilation, iterations, center, padding, inject);
  const py::ssize_t B = cfg.batch, C = cfg.channels, H = cfg.height, W = cfg.width;
  sspn::ForwardBuffers<T> buf;
  buf.x = checked<T>(x, "x", {B, C, H, W}, false, true);
  buf.affinity = checked<T>(affinity, "affinity", {B, cfg.affinity_channels, H, W}, false, true);
  buf.confidence = checked<T>(confidence, "confidence", {B, 1, H, W}, false, false);
  buf.sparse = checked<T>(sparse, "sparse", {B, C, H, W}, false, false);
  buf.sparse_weight = checked<T>(sparse_weight, "sparse_weight", {B, 1, H, W}, false, false);
  buf.out = checked<T>(out, "out", {B, C, H, W}, true, true);
  buf.states = checked<T>(states, "states", {iterations, B, C, H, W}, true, false);
  py::gil_scoped_release release;
  sspn::propagate_forward<T>(cfg, buf, num_threads);
}

template <typename T>
void backward(const py::array& grad_out, const py::array& x, const py::array& affinity,
              const OptArray& confidence, const OptArray& sparse, const OptArray& sparse_weight,
              const py::array& states, const py::array& grad_x, const py::array& grad_affinity,
              const OptArray& grad_confidence, const OptArray& grad_sparse,
              const OptArray& grad_sparse_weight, int kernel_size, int dilation, int iterations,
              const std::string& center, const std::string& padding, const std::string& inject,
              int num_threads) {
  const auto cfg = make_config(x, affinity, given(confidence), sparse_given(sparse, sparse_weight),
                               kernel_size, dilation, iterations, center, padding, inject);
  const py::ssize_t B = cfg.batch, C = cfg.channels, H = cfg.height, W = cfg.width;
  const py::ssize_t K = cfg.affinity_channels;
  sspn::BackwardBuffers<T> buf;
  buf.grad_out = checked<T>(grad_out, "grad_out", {B, C, H, W}, false, true);
  buf.x = checked<T>(x, "x", {B, C, H, W}, false, true);
  buf.affinity = checked<T>(affinity, "affinity", {B, K, H, W}, false, true);
  buf.confidence = checked<T>(confidence, "confidence", {B, 1, H, W}, false, false);
  buf.sparse = checked<T>(sparse, "sparse", {B, C, H, W}, false, false);
  buf.sparse_weight = checked<T>(sparse_weight, "sparse_weight", {B, 1, H, W}, false, false);
  buf.states = checked<T>(states, "states", {iterations, B, C, H, W}, false, true);
  buf.grad_x = checked<T>(grad_x, "grad_x", {B, C, H, W}, true, true);
  buf.grad_affinity = checked<T>(grad_affinity, "grad_affinity", {B, K, H, W}, true, true);
  buf.grad_confidence =
      checked<T>(grad_confidence, "grad_confidence", {B, 1, H, W}, true, cfg.has_confidence);
  buf.grad_sparse = checked<T>(grad_sparse, "grad_sparse", {B, C, H, W}, true, cfg.has_sparse);
  buf.grad_sparse_weight =
      checked<T>(grad_sparse_weight, "grad_sparse_weight", {B, 1, H, W}, true, cfg.has_sparse);
  py::gil_scoped_release release;
  sspn::propagate_backward<T>(cfg, buf, num_threads);
}

sspn::DeformableConfig deformable_config(const py::array& x, int kernel_size, int dilation, int iterations,
                                         const std::string& inject, bool has_sparse) {
  if (x.ndim() != 4)
    throw py::value_error("x must be 4-D (B,C,H,W), got " + std::to_string(x.ndim()) + "-D");
  sspn::DeformableConfig cfg;
  cfg.batch = x.shape(0);
  cfg.channels = x.shape(1);
  cfg.height = x.shape(2);
  cfg.width = x.shape(3);
  cfg.kernel_size = kernel_size;
  cfg.dilation = dilation;
  cfg.iterations = iterations;
  cfg.inject_before = parse_inject(inject) == sspn::Inject::Before;
  cfg.has_sparse = has_sparse;
  const std::string err = sspn::validate(cfg);
  if (!err.empty()) throw py::value_error(err);
  return cfg;
}

template <typename T>
void deformable_forward(const py::array& x, const py::array& affinity, const py::array& offset,
                        const OptArray& sparse, const OptArray& sparse_weight, const py::array& out,
                        const OptArray& states, int kernel_size, int dilation, int iterations,
                        const std::string& inject, int num_threads) {
  const auto cfg = deformable_config(x, kernel_size, dilation, iterations, inject,
                                     sparse_given(sparse, sparse_weight));
  const py::ssize_t B = cfg.batch, C = cfg.channels, H = cfg.height, W = cfg.width;
  const py::ssize_t kk = kernel_size * kernel_size;
  sspn::DeformableForward<T> buf;
  buf.x = checked<T>(x, "x", {B, C, H, W}, false, true);
  buf.affinity = checked<T>(affinity, "affinity", {B, kk, H, W}, false, true);
  buf.offset = checked<T>(offset, "offset", {B, 2 * kk, H, W}, false, true);
  buf.sparse = checked<T>(sparse, "sparse", {B, C, H, W}, false, false);
  buf.sparse_weight = checked<T>(sparse_weight, "sparse_weight", {B, 1, H, W}, false, false);
  buf.out = checked<T>(out, "out", {B, C, H, W}, true, true);
  buf.states = checked<T>(states, "states", {2, iterations, B, C, H, W}, true, false);
  py::gil_scoped_release release;
  sspn::deformable_forward<T>(cfg, buf, num_threads);
}

template <typename T>
void deformable_backward(const py::array& grad_out, const py::array& x, const py::array& affinity,
                         const py::array& offset, const OptArray& sparse, const OptArray& sparse_weight,
                         const py::array& states, const py::array& grad_x, const py::array& grad_affinity,
                         const py::array& grad_offset, const OptArray& grad_sparse,
                         const OptArray& grad_sparse_weight, int kernel_size, int dilation, int iterations,
                         const std::string& inject, int num_threads) {
  const auto cfg = deformable_config(x, kernel_size, dilation, iterations, inject,
                                     sparse_given(sparse, sparse_weight));
  const py::ssize_t B = cfg.batch, C = cfg.channels, H = cfg.height, W = cfg.width;
  const py::ssize_t kk = kernel_size * kernel_size;
  sspn::DeformableBackward<T> buf;
  buf.grad_out = checked<T>(grad_out, "grad_out", {B, C, H, W}, false, true);
  buf.x = checked<T>(x, "x", {B, C, H, W}, false, true);
  buf.affinity = checked<T>(affinity, "affinity", {B, kk, H, W}, false, true);
  buf.offset = checked<T>(offset, "offset", {B, 2 * kk, H, W}, false, true);
  buf.sparse = checked<T>(sparse, "sparse", {B, C, H, W}, false, false);
  buf.sparse_weight = checked<T>(sparse_weight, "sparse_weight", {B, 1, H, W}, false, false);
  buf.states = checked<T>(states, "states", {2, iterations, B, C, H, W}, false, true);
  buf.grad_x = checked<T>(grad_x, "grad_x", {B, C, H, W}, true, true);
  buf.grad_affinity = checked<T>(grad_affinity, "grad_affinity", {B, kk, H, W}, true, true);
  buf.grad_offset = checked<T>(grad_offset, "grad_offset", {B, 2 * kk, H, W}, true, true);
  buf.grad_sparse = checked<T>(grad_sparse, "grad_sparse", {B, C, H, W}, true, cfg.has_sparse);
  buf.grad_sparse_weight =
      checked<T>(grad_sparse_weight, "grad_sparse_weight", {B, 1, H, W}, true, cfg.has_sparse);
  py::gil_scoped_release release;
  sspn::deformable_backward<T>(cfg, buf, num_threads);
}

// Dispatches on x's dtype; the per-buffer checks then insist that all buffers match it.
template <typename F32, typename F64>
auto by_dtype(const py::array& x, F32 f32, F64 f64) {
  if (x.dtype().is(py::dtype::of<float>())) return f32();
  if (x.dtype().is(py::dtype::of<double>())) return f64();
  throw py::type_error("x has dtype " + std::string(py::str(x.dtype())) +
                       ", expected float32 or float64");
}

}  // namespace

PYBIND11_MODULE(_C, m) {
  m.doc() = "sspn_ops fused CPU kernels (csrc/) on NumPy buffers";
  m.def(
      "forward",
      [](const py::array& x, const py::array& affinity, const OptArray& confidence,
         const OptArray& sparse, const OptArray& sparse_weight, const py::array& out,
         const OptArray& states, int kernel_size, int dilation, int iterations,
         const std::string& center, const std::string& padding, const std::string& inject,
         int num_threads) {
        by_dtype(
            x,
            [&] {
              forward<float>(x, affinity, confidence, sparse, sparse_weight, out, states,
                             kernel_size, dilation, iterations, center, padding, inject,
                             num_threads);
            },
            [&] {
              forward<double>(x, affinity, confidence, sparse, sparse_weight, out, states,
                              kernel_size, dilation, iterations, center, padding, inject,
                              num_threads);
            });
      },
      py::arg("x"), py::arg("affinity"), py::arg("confidence"), py::arg("sparse"),
      py::arg("sparse_weight"), py::arg("out"), py::arg("states"), py::arg("kernel_size"),
      py::arg("dilation"), py::arg("iterations"), py::arg("center"), py::arg("padding"),
      py::arg("inject"), py::arg("num_threads"),
      "Forward propagation into `out`; `states` (iterations,B,C,H,W) or None receives the "
      "states the backward needs.");
  m.def(
      "backward",
      [](const py::array& grad_out, const py::array& x, const py::array& affinity,
         const OptArray& confidence, const OptArray& sparse, const OptArray& sparse_weight,
         const py::array& states, const py::array& grad_x, const py::array& grad_affinity,
         const OptArray& grad_confidence, const OptArray& grad_sparse,
         const OptArray& grad_sparse_weight, int kernel_size, int dilation, int iterations,
         const std::string& center, const std::string& padding, const std::string& inject,
         int num_threads) {
        by_dtype(
            x,
            [&] {
              backward<float>(grad_out, x, affinity, confidence, sparse, sparse_weight, states,
                              grad_x, grad_affinity, grad_confidence, grad_sparse,
                              grad_sparse_weight, kernel_size, dilation, iterations, center,
                              padding, inject, num_threads);
            },
            [&] {
              backward<double>(grad_out, x, affinity, confidence, sparse, sparse_weight, states,
                               grad_x, grad_affinity, grad_confidence, grad_sparse,
                               grad_sparse_weight, kernel_size, dilation, iterations, center,
                               padding, inject, num_threads);
            });
      },
      py::arg("grad_out"), py::arg("x"), py::arg("affinity"), py::arg("confidence"),
      py::arg("sparse"), py::arg("sparse_weight"), py::arg("states"), py::arg("grad_x"),
      py::arg("grad_affinity"), py::arg("grad_confidence"), py::arg("grad_sparse"),
      py::arg("grad_sparse_weight"), py::arg("kernel_size"), py::arg("dilation"),
      py::arg("iterations"), py::arg("center"), py::arg("padding"), py::arg("inject"),
      py::arg("num_threads"), "Backward of forward(); writes every grad_* buffer.");
  m.def(
      "deformable_forward",
      [](const py::array& x, const py::array& affinity, const py::array& offset, const OptArray& sparse,
         const OptArray& sparse_weight, const py::array& out, const OptArray& states, int kernel_size,
         int dilation, int iterations, const std::string& inject, int num_threads) {
        by_dtype(
            x,
            [&] {
              deformable_forward<float>(x, affinity, offset, sparse, sparse_weight, out, states, kernel_size,
                                        dilation, iterations, inject, num_threads);
            },
            [&] {
              deformable_forward<double>(x, affinity, offset, sparse, sparse_weight, out, states, kernel_size,
                                         dilation, iterations, inject, num_threads);
            });
      },
      py::arg("x"), py::arg("affinity"), py::arg("offset"), py::arg("sparse"), py::arg("sparse_weight"),
      py::arg("out"), py::arg("states"), py::arg("kernel_size"), py::arg("dilation"), py::arg("iterations"),
      py::arg("inject"), py::arg("num_threads"),
      "deformable_propagate forward; states (2,iterations,B,C,H,W) or None for the backward.");
  m.def(
      "deformable_backward",
      [](const py::array& grad_out, const py::array& x, const py::array& affinity, const py::array& offset,
         const OptArray& sparse, const OptArray& sparse_weight, const py::array& states, const py::array& grad_x,
         const py::array& grad_affinity, const py::array& grad_offset, const OptArray& grad_sparse,
         const OptArray& grad_sparse_weight, int kernel_size, int dilation, int iterations,
         const std::string& inject, int num_threads) {
        by_dtype(
            x,
            [&] {
              deformable_backward<float>(grad_out, x, affinity, offset, sparse, sparse_weight, states, grad_x,
                                         grad_affinity, grad_offset, grad_sparse, grad_sparse_weight,
                                         kernel_size, dilation, iterations, inject, num_threads);
            },
            [&] {
              deformable_backward<double>(grad_out, x, affinity, offset, sparse, sparse_weight, states, grad_x,
                                          grad_affinity, grad_offset, grad_sparse, grad_sparse_weight,
                                          kernel_size, dilation, iterations, inject, num_threads);
            });
      },
      py::arg("grad_out"), py::arg("x"), py::arg("affinity"), py::arg("offset"), py::arg("sparse"),
      py::arg("sparse_weight"), py::arg("states"), py::arg("grad_x"), py::arg("grad_affinity"),
      py::arg("grad_offset"), py::arg("grad_sparse"), py::arg("grad_sparse_weight"), py::arg("kernel_size"),
      py::arg("dilation"), py::arg("iterations"), py::arg("inject"), py::arg("num_threads"),
      "Backward of deformable_forward.");
  m.def("threading_backend", &sspn::threading_backend,
        "'openmp' (sharing torch's runtime) or 'pool' (std::thread pool).");
  m.def(
      "empty",
      [](const std::vector<py::ssize_t>& shape, const py::dtype& dtype) {
        // An uninitialised C-contiguous array whose memory comes from, and returns to, the
        // workspace cache: torch.from_numpy over it avoids fresh pages (and their faults) for
        // outputs and saved states on every call.
        py::ssize_t count = 1;
        for (py::ssize_t d : shape) {
          if (d < 0) throw py::value_error("shape must be non-negative");
          count *= d;
        }
        if (!dtype.is(py::dtype::of<float>()) && !dtype.is(py::dtype::of<double>()))
          throw py::type_error("dtype must be float32 or float64");
        auto* ws = new sspn::Workspace(static_cast<size_t>(count) * dtype.itemsize());
        py::capsule owner(ws, [](void* p) { delete static_cast<sspn::Workspace*>(p); });
        return py::array(dtype, shape, ws->data(), owner);
      },
      py::arg("shape"), py::arg("dtype"), "Uninitialised array backed by the workspace cache.");
  m.def("workspace_cached_bytes", &sspn::Workspace::cached_bytes,
        "Bytes of scratch memory the kernels keep cached between calls.");
  m.def("release_workspace", &sspn::Workspace::release_cached,
        "Frees the scratch memory cached between calls.");
  m.def(
      "hardware_threads", [] { return static_cast<int>(std::thread::hardware_concurrency()); },
      "std::thread::hardware_concurrency() as the library sees it.");
}
