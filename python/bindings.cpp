// pybind11 bindings of csrc/ as the module sspn_ops.backends.cpu._C, over plain NumPy buffers (torch hands
// them over zero-copy with Tensor.numpy()), so this module never sees a torch header and does
// not depend on the torch version. Every buffer is checked here: a wrong shape, dtype or
// layout raises ValueError/TypeError instead of reaching the kernels.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <cstdint>
#include <optional>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "common/cpu_isa.h"
#include "common/parallel_for.h"
#include "common/workspace.h"
#include "deformable/deformable.h"
#include "propagate/padded_forward.h"
#include "propagate/propagate.h"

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
T* checked(const std::optional<py::array>& arr, const char* name, const std::vector<py::ssize_t>& expected,
           bool writable, bool required) {
  if (!arr.has_value() || arr->is_none()) {
    if (required) throw py::value_error(std::string(name) + " is required");
    return nullptr;
  }
  const py::array& a = *arr;
  if (!a.dtype().is(py::dtype::of<T>()))
    throw py::type_error(std::string(name) + " has dtype " + std::string(py::str(a.dtype())) + ", expected " +
                         std::string(py::str(py::dtype::of<T>())));
  std::vector<py::ssize_t> shape(a.shape(), a.shape() + a.ndim());
  if (shape != expected)
    throw py::value_error(std::string(name) + " has shape " + shape_str(shape) + ", expected " + shape_str(expected));
  if (!(a.flags() & py::array::c_style)) throw py::value_error(std::string(name) + " must be C-contiguous");
  if (writable && !a.writeable()) throw py::value_error(std::string(name) + " must be writable");
  return static_cast<T*>(const_cast<void*>(a.data()));
}

// --- Pointer entry points -------------------------------------------------------------------
// For sspn_ops' own Python layer, which has checked every buffer (shape, dtype, device and
// contiguity: contract.py, then .contiguous()) before it calls: buffers come as integer
// addresses (Tensor.data_ptr(), 0 for an absent one) and the shape as five ints, so a call
// costs no NumPy views (~1 µs a buffer) and no per-buffer checks. The configuration is still
// validated. The NumPy entry points above remain for direct use.

template <typename T>
const T* cptr(std::uintptr_t p) {
  return reinterpret_cast<const T*>(p);
}
template <typename T>
T* mptr(std::uintptr_t p) {
  return reinterpret_cast<T*>(p);
}
template <typename T>
std::uintptr_t address_of(T* p) {
  return reinterpret_cast<std::uintptr_t>(p);
}

sspn::PropagateConfig raw_config(int64_t B, int64_t C, int64_t H, int64_t W, int K, bool has_conf, bool has_sparse,
                                 int kernel_size, int dilation, int iterations, const std::string& center,
                                 const std::string& padding, const std::string& inject) {
  sspn::PropagateConfig cfg;
  cfg.batch = B;
  cfg.channels = C;
  cfg.height = H;
  cfg.width = W;
  cfg.kernel_size = kernel_size;
  cfg.dilation = dilation;
  cfg.iterations = iterations;
  cfg.affinity_channels = K;
  cfg.center = parse_center(center);
  cfg.padding = parse_padding(padding);
  cfg.inject = parse_inject(inject);
  cfg.has_confidence = has_conf;
  cfg.has_sparse = has_sparse;
  const std::string err = sspn::validate(cfg);
  if (!err.empty()) throw py::value_error(err);
  return cfg;
}

template <typename T>
void forward_raw(const sspn::PropagateConfig& cfg, std::uintptr_t x, std::uintptr_t aff, std::uintptr_t conf,
                 std::uintptr_t sparse, std::uintptr_t sw, std::uintptr_t out, std::uintptr_t states, int num_threads) {
  sspn::ForwardBuffers<T> buf;
  buf.x = cptr<T>(x);
  buf.affinity = cptr<T>(aff);
  buf.confidence = cptr<T>(conf);
  buf.sparse = cptr<T>(sparse);
  buf.sparse_weight = cptr<T>(sw);
  buf.out = mptr<T>(out);
  buf.states = mptr<T>(states);
  py::gil_scoped_release release;
  sspn::propagate_forward<T>(cfg, buf, num_threads);
}

template <typename T>
void backward_raw(const sspn::PropagateConfig& cfg, const std::vector<std::uintptr_t>& p, int num_threads) {
  sspn::BackwardBuffers<T> buf;
  buf.grad_out = cptr<T>(p[0]);
  buf.x = cptr<T>(p[1]);
  buf.affinity = cptr<T>(p[2]);
  buf.confidence = cptr<T>(p[3]);
  buf.sparse = cptr<T>(p[4]);
  buf.sparse_weight = cptr<T>(p[5]);
  buf.states = cptr<T>(p[6]);
  buf.grad_x = mptr<T>(p[7]);
  buf.grad_affinity = mptr<T>(p[8]);
  buf.grad_confidence = mptr<T>(p[9]);
  buf.grad_sparse = mptr<T>(p[10]);
  buf.grad_sparse_weight = mptr<T>(p[11]);
  py::gil_scoped_release release;
  sspn::propagate_backward<T>(cfg, buf, num_threads);
}

sspn::DeformableConfig raw_deformable_config(int64_t B, int64_t C, int64_t H, int64_t W, int kernel_size, int dilation,
                                             int iterations, const std::string& inject, bool has_sparse) {
  sspn::DeformableConfig cfg;
  cfg.batch = B;
  cfg.channels = C;
  cfg.height = H;
  cfg.width = W;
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
void deformable_forward_raw(const sspn::DeformableConfig& cfg, const std::vector<std::uintptr_t>& p, int num_threads) {
  sspn::DeformableForward<T> buf;
  buf.x = cptr<T>(p[0]);
  buf.affinity = cptr<T>(p[1]);
  buf.offset = cptr<T>(p[2]);
  buf.sparse = cptr<T>(p[3]);
  buf.sparse_weight = cptr<T>(p[4]);
  buf.out = mptr<T>(p[5]);
  buf.states = mptr<T>(p[6]);
  py::gil_scoped_release release;
  sspn::deformable_forward<T>(cfg, buf, num_threads);
}

template <typename T>
void deformable_backward_raw(const sspn::DeformableConfig& cfg, const std::vector<std::uintptr_t>& p, int num_threads) {
  sspn::DeformableBackward<T> buf;
  buf.grad_out = cptr<T>(p[0]);
  buf.x = cptr<T>(p[1]);
  buf.affinity = cptr<T>(p[2]);
  buf.offset = cptr<T>(p[3]);
  buf.sparse = cptr<T>(p[4]);
  buf.sparse_weight = cptr<T>(p[5]);
  buf.states = cptr<T>(p[6]);
  buf.grad_x = mptr<T>(p[7]);
  buf.grad_affinity = mptr<T>(p[8]);
  buf.grad_offset = mptr<T>(p[9]);
  buf.grad_sparse = mptr<T>(p[10]);
  buf.grad_sparse_weight = mptr<T>(p[11]);
  py::gil_scoped_release release;
  sspn::deformable_backward<T>(cfg, buf, num_threads);
}

// Calls f(T{}) with T = double or float: the pointer entry points' one dtype switch.
template <typename F>
void with_precision(bool is_double, F&& f) {
  if (is_double) f(double{});
  else f(float{});
}

// Absent buffers that a configuration requires would be null: refuse instead of crashing.
void require(std::uintptr_t p, const char* name) {
  if (p == 0) throw py::value_error(std::string(name) + " is required (got a null address)");
}

// --- NumPy entry points ---------------------------------------------------------------------
// Every buffer checked (dtype, exact shape, C-contiguity, writability), then the pointer entry
// points' functions above run the kernels.

sspn::PropagateConfig make_config(const py::array& x, const py::array& affinity, bool has_conf, bool has_sparse,
                                  int kernel_size, int dilation, int iterations, const std::string& center,
                                  const std::string& padding, const std::string& inject) {
  if (x.ndim() != 4) throw py::value_error("x must be 4-D (B,C,H,W), got " + std::to_string(x.ndim()) + "-D");
  if (affinity.ndim() != 4)
    throw py::value_error("affinity must be 4-D (B,K,H,W), got " + std::to_string(affinity.ndim()) + "-D");
  return raw_config(x.shape(0), x.shape(1), x.shape(2), x.shape(3), static_cast<int>(affinity.shape(1)), has_conf,
                    has_sparse, kernel_size, dilation, iterations, center, padding, inject);
}

using OptArray = std::optional<py::array>;

bool given(const OptArray& a) { return a.has_value() && !a->is_none(); }

// Whether the call has sparse input; both halves of the pair or neither.
bool sparse_given(const OptArray& sparse, const OptArray& sparse_weight) {
  if (given(sparse) != given(sparse_weight)) throw py::value_error("sparse and sparse_weight must be given together");
  return given(sparse);
}

template <typename T>
void forward(const py::array& x, const py::array& affinity, const OptArray& confidence, const OptArray& sparse,
             const OptArray& sparse_weight, const py::array& out, const OptArray& states, int kernel_size, int dilation,
             int iterations, const std::string& center, const std::string& padding, const std::string& inject,
             int num_threads) {
  const auto cfg = make_config(x, affinity, given(confidence), sparse_given(sparse, sparse_weight), kernel_size,
                               dilation, iterations, center, padding, inject);
  const py::ssize_t B = cfg.batch, C = cfg.channels, H = cfg.height, W = cfg.width;
  forward_raw<T>(cfg, address_of(checked<T>(x, "x", {B, C, H, W}, false, true)),
                 address_of(checked<T>(affinity, "affinity", {B, cfg.affinity_channels, H, W}, false, true)),
                 address_of(checked<T>(confidence, "confidence", {B, 1, H, W}, false, false)),
                 address_of(checked<T>(sparse, "sparse", {B, C, H, W}, false, false)),
                 address_of(checked<T>(sparse_weight, "sparse_weight", {B, 1, H, W}, false, false)),
                 address_of(checked<T>(out, "out", {B, C, H, W}, true, true)),
                 address_of(checked<T>(states, "states", {iterations, B, C, H, W}, true, false)), num_threads);
}

template <typename T>
void backward(const py::array& grad_out, const py::array& x, const py::array& affinity, const OptArray& confidence,
              const OptArray& sparse, const OptArray& sparse_weight, const py::array& states, const py::array& grad_x,
              const py::array& grad_affinity, const OptArray& grad_confidence, const OptArray& grad_sparse,
              const OptArray& grad_sparse_weight, int kernel_size, int dilation, int iterations,
              const std::string& center, const std::string& padding, const std::string& inject, int num_threads) {
  const auto cfg = make_config(x, affinity, given(confidence), sparse_given(sparse, sparse_weight), kernel_size,
                               dilation, iterations, center, padding, inject);
  const py::ssize_t B = cfg.batch, C = cfg.channels, H = cfg.height, W = cfg.width;
  const py::ssize_t K = cfg.affinity_channels;
  backward_raw<T>(
      cfg,
      {address_of(checked<T>(grad_out, "grad_out", {B, C, H, W}, false, true)),
       address_of(checked<T>(x, "x", {B, C, H, W}, false, true)),
       address_of(checked<T>(affinity, "affinity", {B, K, H, W}, false, true)),
       address_of(checked<T>(confidence, "confidence", {B, 1, H, W}, false, false)),
       address_of(checked<T>(sparse, "sparse", {B, C, H, W}, false, false)),
       address_of(checked<T>(sparse_weight, "sparse_weight", {B, 1, H, W}, false, false)),
       address_of(checked<T>(states, "states", {iterations, B, C, H, W}, false, true)),
       address_of(checked<T>(grad_x, "grad_x", {B, C, H, W}, true, true)),
       address_of(checked<T>(grad_affinity, "grad_affinity", {B, K, H, W}, true, true)),
       address_of(checked<T>(grad_confidence, "grad_confidence", {B, 1, H, W}, true, cfg.has_confidence)),
       address_of(checked<T>(grad_sparse, "grad_sparse", {B, C, H, W}, true, cfg.has_sparse)),
       address_of(checked<T>(grad_sparse_weight, "grad_sparse_weight", {B, 1, H, W}, true, cfg.has_sparse))},
      num_threads);
}

sspn::DeformableConfig deformable_config(const py::array& x, int kernel_size, int dilation, int iterations,
                                         const std::string& inject, bool has_sparse) {
  if (x.ndim() != 4) throw py::value_error("x must be 4-D (B,C,H,W), got " + std::to_string(x.ndim()) + "-D");
  return raw_deformable_config(x.shape(0), x.shape(1), x.shape(2), x.shape(3), kernel_size, dilation, iterations,
                               inject, has_sparse);
}

template <typename T>
void deformable_forward(const py::array& x, const py::array& affinity, const py::array& offset, const OptArray& sparse,
                        const OptArray& sparse_weight, const py::array& out, const OptArray& states, int kernel_size,
                        int dilation, int iterations, const std::string& inject, int num_threads) {
  const auto cfg = deformable_config(x, kernel_size, dilation, iterations, inject, sparse_given(sparse, sparse_weight));
  const py::ssize_t B = cfg.batch, C = cfg.channels, H = cfg.height, W = cfg.width;
  const py::ssize_t kk = kernel_size * kernel_size;
  deformable_forward_raw<T>(cfg,
                            {address_of(checked<T>(x, "x", {B, C, H, W}, false, true)),
                             address_of(checked<T>(affinity, "affinity", {B, kk, H, W}, false, true)),
                             address_of(checked<T>(offset, "offset", {B, 2 * kk, H, W}, false, true)),
                             address_of(checked<T>(sparse, "sparse", {B, C, H, W}, false, false)),
                             address_of(checked<T>(sparse_weight, "sparse_weight", {B, 1, H, W}, false, false)),
                             address_of(checked<T>(out, "out", {B, C, H, W}, true, true)),
                             address_of(checked<T>(states, "states", {2, iterations, B, C, H, W}, true, false))},
                            num_threads);
}

template <typename T>
void deformable_backward(const py::array& grad_out, const py::array& x, const py::array& affinity,
                         const py::array& offset, const OptArray& sparse, const OptArray& sparse_weight,
                         const py::array& states, const py::array& grad_x, const py::array& grad_affinity,
                         const py::array& grad_offset, const OptArray& grad_sparse, const OptArray& grad_sparse_weight,
                         int kernel_size, int dilation, int iterations, const std::string& inject, int num_threads) {
  const auto cfg = deformable_config(x, kernel_size, dilation, iterations, inject, sparse_given(sparse, sparse_weight));
  const py::ssize_t B = cfg.batch, C = cfg.channels, H = cfg.height, W = cfg.width;
  const py::ssize_t kk = kernel_size * kernel_size;
  deformable_backward_raw<T>(
      cfg,
      {address_of(checked<T>(grad_out, "grad_out", {B, C, H, W}, false, true)),
       address_of(checked<T>(x, "x", {B, C, H, W}, false, true)),
       address_of(checked<T>(affinity, "affinity", {B, kk, H, W}, false, true)),
       address_of(checked<T>(offset, "offset", {B, 2 * kk, H, W}, false, true)),
       address_of(checked<T>(sparse, "sparse", {B, C, H, W}, false, false)),
       address_of(checked<T>(sparse_weight, "sparse_weight", {B, 1, H, W}, false, false)),
       address_of(checked<T>(states, "states", {2, iterations, B, C, H, W}, false, true)),
       address_of(checked<T>(grad_x, "grad_x", {B, C, H, W}, true, true)),
       address_of(checked<T>(grad_affinity, "grad_affinity", {B, kk, H, W}, true, true)),
       address_of(checked<T>(grad_offset, "grad_offset", {B, 2 * kk, H, W}, true, true)),
       address_of(checked<T>(grad_sparse, "grad_sparse", {B, C, H, W}, true, cfg.has_sparse)),
       address_of(checked<T>(grad_sparse_weight, "grad_sparse_weight", {B, 1, H, W}, true, cfg.has_sparse))},
      num_threads);
}

// Dispatches on x's dtype; the per-buffer checks then insist that all buffers match it.
template <typename F32, typename F64>
auto by_dtype(const py::array& x, F32 f32, F64 f64) {
  if (x.dtype().is(py::dtype::of<float>())) return f32();
  if (x.dtype().is(py::dtype::of<double>())) return f64();
  throw py::type_error("x has dtype " + std::string(py::str(x.dtype())) + ", expected float32 or float64");
}

}  // namespace

PYBIND11_MODULE(_C, m) {
  m.doc() = "sspn_ops fused CPU kernels (csrc/) on NumPy buffers";
  m.def(
      "forward",
      [](const py::array& x, const py::array& affinity, const OptArray& confidence, const OptArray& sparse,
         const OptArray& sparse_weight, const py::array& out, const OptArray& states, int kernel_size, int dilation,
         int iterations, const std::string& center, const std::string& padding, const std::string& inject,
         int num_threads) {
        by_dtype(
            x,
            [&] {
              forward<float>(x, affinity, confidence, sparse, sparse_weight, out, states, kernel_size, dilation,
                             iterations, center, padding, inject, num_threads);
            },
            [&] {
              forward<double>(x, affinity, confidence, sparse, sparse_weight, out, states, kernel_size, dilation,
                              iterations, center, padding, inject, num_threads);
            });
      },
      py::arg("x"), py::arg("affinity"), py::arg("confidence"), py::arg("sparse"), py::arg("sparse_weight"),
      py::arg("out"), py::arg("states"), py::arg("kernel_size"), py::arg("dilation"), py::arg("iterations"),
      py::arg("center"), py::arg("padding"), py::arg("inject"), py::arg("num_threads"),
      "Forward propagation into `out`; `states` (iterations,B,C,H,W) or None receives the "
      "states the backward needs.");
  m.def(
      "backward",
      [](const py::array& grad_out, const py::array& x, const py::array& affinity, const OptArray& confidence,
         const OptArray& sparse, const OptArray& sparse_weight, const py::array& states, const py::array& grad_x,
         const py::array& grad_affinity, const OptArray& grad_confidence, const OptArray& grad_sparse,
         const OptArray& grad_sparse_weight, int kernel_size, int dilation, int iterations, const std::string& center,
         const std::string& padding, const std::string& inject, int num_threads) {
        by_dtype(
            x,
            [&] {
              backward<float>(grad_out, x, affinity, confidence, sparse, sparse_weight, states, grad_x, grad_affinity,
                              grad_confidence, grad_sparse, grad_sparse_weight, kernel_size, dilation, iterations,
                              center, padding, inject, num_threads);
            },
            [&] {
              backward<double>(grad_out, x, affinity, confidence, sparse, sparse_weight, states, grad_x, grad_affinity,
                               grad_confidence, grad_sparse, grad_sparse_weight, kernel_size, dilation, iterations,
                               center, padding, inject, num_threads);
            });
      },
      py::arg("grad_out"), py::arg("x"), py::arg("affinity"), py::arg("confidence"), py::arg("sparse"),
      py::arg("sparse_weight"), py::arg("states"), py::arg("grad_x"), py::arg("grad_affinity"),
      py::arg("grad_confidence"), py::arg("grad_sparse"), py::arg("grad_sparse_weight"), py::arg("kernel_size"),
      py::arg("dilation"), py::arg("iterations"), py::arg("center"), py::arg("padding"), py::arg("inject"),
      py::arg("num_threads"), "Backward of forward(); writes every grad_* buffer.");
  m.def(
      "deformable_forward",
      [](const py::array& x, const py::array& affinity, const py::array& offset, const OptArray& sparse,
         const OptArray& sparse_weight, const py::array& out, const OptArray& states, int kernel_size, int dilation,
         int iterations, const std::string& inject, int num_threads) {
        by_dtype(
            x,
            [&] {
              deformable_forward<float>(x, affinity, offset, sparse, sparse_weight, out, states, kernel_size, dilation,
                                        iterations, inject, num_threads);
            },
            [&] {
              deformable_forward<double>(x, affinity, offset, sparse, sparse_weight, out, states, kernel_size, dilation,
                                         iterations, inject, num_threads);
            });
      },
      py::arg("x"), py::arg("affinity"), py::arg("offset"), py::arg("sparse"), py::arg("sparse_weight"), py::arg("out"),
      py::arg("states"), py::arg("kernel_size"), py::arg("dilation"), py::arg("iterations"), py::arg("inject"),
      py::arg("num_threads"), "deformable_propagate forward; states (2,iterations,B,C,H,W) or None for the backward.");
  m.def(
      "deformable_backward",
      [](const py::array& grad_out, const py::array& x, const py::array& affinity, const py::array& offset,
         const OptArray& sparse, const OptArray& sparse_weight, const py::array& states, const py::array& grad_x,
         const py::array& grad_affinity, const py::array& grad_offset, const OptArray& grad_sparse,
         const OptArray& grad_sparse_weight, int kernel_size, int dilation, int iterations, const std::string& inject,
         int num_threads) {
        by_dtype(
            x,
            [&] {
              deformable_backward<float>(grad_out, x, affinity, offset, sparse, sparse_weight, states, grad_x,
                                         grad_affinity, grad_offset, grad_sparse, grad_sparse_weight, kernel_size,
                                         dilation, iterations, inject, num_threads);
            },
            [&] {
              deformable_backward<double>(grad_out, x, affinity, offset, sparse, sparse_weight, states, grad_x,
                                          grad_affinity, grad_offset, grad_sparse, grad_sparse_weight, kernel_size,
                                          dilation, iterations, inject, num_threads);
            });
      },
      py::arg("grad_out"), py::arg("x"), py::arg("affinity"), py::arg("offset"), py::arg("sparse"),
      py::arg("sparse_weight"), py::arg("states"), py::arg("grad_x"), py::arg("grad_affinity"), py::arg("grad_offset"),
      py::arg("grad_sparse"), py::arg("grad_sparse_weight"), py::arg("kernel_size"), py::arg("dilation"),
      py::arg("iterations"), py::arg("inject"), py::arg("num_threads"), "Backward of deformable_forward.");
  m.def(
      "forward_ptr",
      [](bool is_double, int64_t B, int64_t C, int64_t H, int64_t W, int K, std::uintptr_t x, std::uintptr_t aff,
         std::uintptr_t conf, std::uintptr_t sparse, std::uintptr_t sw, std::uintptr_t out, std::uintptr_t states,
         int kernel_size, int dilation, int iterations, const std::string& center, const std::string& padding,
         const std::string& inject, int num_threads) {
        const auto cfg = raw_config(B, C, H, W, K, conf != 0, sparse != 0, kernel_size, dilation, iterations, center,
                                    padding, inject);
        require(x, "x");
        // kernel_size 1 with a derived centre has no neighbour weights: a 0-channel affinity,
        // whose (empty) buffer torch may leave at address 0, and which no kernel reads.
        if (K > 0) require(aff, "affinity");
        require(out, "out");
        if ((sparse != 0) != (sw != 0)) throw py::value_error("sparse and sparse_weight must be given together");
        with_precision(is_double, [&](auto zero) {
          forward_raw<decltype(zero)>(cfg, x, aff, conf, sparse, sw, out, states, num_threads);
        });
      },
      "forward() on checked, C-contiguous buffers given by address (0: absent).");
  m.def(
      "backward_ptr",
      [](bool is_double, int64_t B, int64_t C, int64_t H, int64_t W, int K, const std::vector<std::uintptr_t>& p,
         int kernel_size, int dilation, int iterations, const std::string& center, const std::string& padding,
         const std::string& inject, int num_threads) {
        if (p.size() != 12) throw py::value_error("backward_ptr takes 12 addresses");
        const auto cfg =
            raw_config(B, C, H, W, K, p[3] != 0, p[4] != 0, kernel_size, dilation, iterations, center, padding, inject);
        const char* names[] = {"grad_out", "x",      "affinity", nullptr,        nullptr,
                               nullptr,    "states", "grad_x",   "grad_affinity"};
        for (int i = 0; i < 9; ++i)
          if (names[i] && (i != 6 || iterations > 0) && ((i != 2 && i != 8) || K > 0)) require(p[i], names[i]);
        if (cfg.has_confidence) require(p[9], "grad_confidence");
        if (cfg.has_sparse) {
          require(p[5], "sparse_weight");
          require(p[10], "grad_sparse");
          require(p[11], "grad_sparse_weight");
        }
        with_precision(is_double, [&](auto zero) { backward_raw<decltype(zero)>(cfg, p, num_threads); });
      },
      "backward() on checked buffers given by address: grad_out, x, affinity, confidence, "
      "sparse, sparse_weight, states, grad_x, grad_affinity, grad_confidence, grad_sparse, "
      "grad_sparse_weight.");
  m.def(
      "deformable_forward_ptr",
      [](bool is_double, int64_t B, int64_t C, int64_t H, int64_t W, const std::vector<std::uintptr_t>& p,
         int kernel_size, int dilation, int iterations, const std::string& inject, int num_threads) {
        if (p.size() != 7) throw py::value_error("deformable_forward_ptr takes 7 addresses");
        if ((p[3] != 0) != (p[4] != 0)) throw py::value_error("sparse and sparse_weight must be given together");
        const auto cfg = raw_deformable_config(B, C, H, W, kernel_size, dilation, iterations, inject, p[3] != 0);
        require(p[0], "x");
        require(p[1], "affinity");
        require(p[2], "offset");
        require(p[5], "out");
        with_precision(is_double, [&](auto zero) { deformable_forward_raw<decltype(zero)>(cfg, p, num_threads); });
      },
      "deformable_forward() on checked buffers given by address: x, affinity, offset, sparse, "
      "sparse_weight, out, states.");
  m.def(
      "deformable_backward_ptr",
      [](bool is_double, int64_t B, int64_t C, int64_t H, int64_t W, const std::vector<std::uintptr_t>& p,
         int kernel_size, int dilation, int iterations, const std::string& inject, int num_threads) {
        if (p.size() != 12) throw py::value_error("deformable_backward_ptr takes 12 addresses");
        if ((p[4] != 0) != (p[5] != 0)) throw py::value_error("sparse and sparse_weight must be given together");
        const auto cfg = raw_deformable_config(B, C, H, W, kernel_size, dilation, iterations, inject, p[4] != 0);
        const char* names[] = {"grad_out", "x",      "affinity", "offset",        nullptr,
                               nullptr,    "states", "grad_x",   "grad_affinity", "grad_offset"};
        for (int i = 0; i < 10; ++i)
          if (names[i] && (i != 6 || iterations > 0)) require(p[i], names[i]);
        if (cfg.has_sparse) {
          require(p[10], "grad_sparse");
          require(p[11], "grad_sparse_weight");
        }
        with_precision(is_double, [&](auto zero) { deformable_backward_raw<decltype(zero)>(cfg, p, num_threads); });
      },
      "deformable_backward() on checked buffers given by address: grad_out, x, affinity, offset, "
      "sparse, sparse_weight, states, grad_x, grad_affinity, grad_offset, grad_sparse, "
      "grad_sparse_weight.");
  m.def(
      "set_forward_path",
      [](const std::string& path) {
        static const char* names[] = {"auto", "rows", "padded"};
        const std::string previous = names[static_cast<int>(sspn::forward_path())];
        for (int i = 0; i < 3; ++i)
          if (path == names[i]) {
            sspn::set_forward_path(static_cast<sspn::ForwardPath>(i));
            return previous;
          }
        throw py::value_error("path must be 'auto', 'rows' or 'padded', got '" + path + "'");
      },
      "Chooses the forward the CPU kernels run ('auto': the padded one for small images; 'rows' "
      "or 'padded' force one, for tests and benchmarks); returns the previous choice.");
  m.def(
      "cpu_capability", [] { return std::string(sspn::isa_name(sspn::cpu_isa())); },
      "The instruction set the kernels' hot loops run with: 'default', 'avx2' or 'avx512'.");
  m.def(
      "best_cpu_capability", [] { return std::string(sspn::isa_name(sspn::best_isa())); },
      "The widest instruction set this build can use on this CPU.");
  m.def(
      "set_cpu_capability",
      [](const std::string& name) {
        sspn::Isa isa;
        if (!sspn::parse_isa(name, isa))
          throw py::value_error("capability must be 'default', 'avx2' or 'avx512', got '" + name + "'");
        const std::string previous = sspn::isa_name(sspn::cpu_isa());
        if (!sspn::set_isa(isa))
          throw py::value_error("capability '" + name + "' is not available: this CPU and build go up to '" +
                                sspn::isa_name(sspn::best_isa()) + "'");
        return previous;
      },
      "Makes the kernels use the named instruction set (at most best_cpu_capability()); returns the previous one.");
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
  m.def("release_workspace", &sspn::Workspace::release_cached, "Frees the scratch memory cached between calls.");
  m.def(
      "hardware_threads", [] { return static_cast<int>(std::thread::hardware_concurrency()); },
      "std::thread::hardware_concurrency() as the library sees it.");
}
