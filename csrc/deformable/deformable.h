// Propagation at learned offsets (NLSPN-style, deformable_propagate): forward and backward on
// plain NCHW buffers. Per step, x'(p) = sum_n a_n(p) * bilinear(S_t, p + p_n + offset_n(p))
// over the k*k window, centre included; a bilinear corner outside the image contributes 0
// (DCN's rule); offsets are (dy, dx) per window position, row-major.
#pragma once

#include <cstdint>
#include <string>

namespace sspn {

struct DeformableConfig {
  int64_t batch = 0, channels = 0, height = 0, width = 0;
  int kernel_size = 3;
  int dilation = 1;
  int iterations = 1;
  bool inject_before = true;  // blend before each step (NLSPN) rather than after
  bool has_sparse = false;
};

std::string validate(const DeformableConfig& cfg);

template <typename T>
struct DeformableForward {
  const T* x = nullptr;              // (B,C,H,W)
  const T* affinity = nullptr;       // (B,k*k,H,W)
  const T* offset = nullptr;         // (B,2*k*k,H,W)
  const T* sparse = nullptr;         // (B,C,H,W) or null
  const T* sparse_weight = nullptr;  // (B,1,H,W) or null
  T* out = nullptr;                  // (B,C,H,W)
  // Optional (2,iterations,B,C,H,W): [0][t] the input S_t of step t, [1][t] its output y_t.
  T* states = nullptr;
};

template <typename T>
struct DeformableBackward {
  const T* grad_out = nullptr;
  const T* x = nullptr;
  const T* affinity = nullptr;
  const T* offset = nullptr;
  const T* sparse = nullptr;
  const T* sparse_weight = nullptr;
  const T* states = nullptr;  // as written by the forward
  T* grad_x = nullptr;
  T* grad_affinity = nullptr;
  T* grad_offset = nullptr;
  T* grad_sparse = nullptr;         // iff has_sparse
  T* grad_sparse_weight = nullptr;  // iff has_sparse
};

template <typename T>
void deformable_forward(const DeformableConfig& cfg, const DeformableForward<T>& buf, int num_threads);

// The gradient with respect to the propagated state is a scatter to bilinear corners: it is
// split into a fixed number of source chunks with private buffers summed in a fixed order, so
// results are the same for any thread count, without atomics.
template <typename T>
void deformable_backward(const DeformableConfig& cfg, const DeformableBackward<T>& buf, int num_threads);

}  // namespace sspn
