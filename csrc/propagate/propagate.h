// Dilated spatial propagation (the contract in docs/design.md, "The op"): forward and backward
// kernels on plain NCHW buffers. No Python and no torch here, so the compiled part does not
// depend on the torch version a user has.
#pragma once

#include <cstdint>
#include <string>

namespace sspn {

// Largest kernel the kernels take (the per-row neighbour tables live on the stack).
constexpr int kMaxKernel = 15;

enum class Center { Current, Initial };
enum class Padding { Zeros, Replicate };
enum class Inject { After, Before };

// Everything about a call except the buffers.
struct PropagateConfig {
  int64_t batch = 0, channels = 0, height = 0, width = 0;
  int kernel_size = 3;
  int dilation = 1;
  int iterations = 1;
  int affinity_channels = 8;  // k*k-1 (centre weight derived) or k*k (centre weight given)
  Center center = Center::Current;
  Padding padding = Padding::Zeros;
  Inject inject = Inject::After;
  bool has_confidence = false;
  bool has_sparse = false;  // sparse and sparse_weight come together
};

// Returns "" when the configuration is valid, otherwise a message naming the bad field.
std::string validate(const PropagateConfig& cfg);

// Number of elements of the saved-state buffer the backward needs: iterations * B*C*H*W.
int64_t state_elements(const PropagateConfig& cfg);

template <typename T>
struct ForwardBuffers {
  const T* x = nullptr;              // (B,C,H,W)
  const T* affinity = nullptr;       // (B,K,H,W)
  const T* confidence = nullptr;     // (B,1,H,W) or null
  const T* sparse = nullptr;         // (B,C,H,W) or null
  const T* sparse_weight = nullptr;  // (B,1,H,W) or null
  T* out = nullptr;                  // (B,C,H,W)
  // Optional (iterations,B,C,H,W): receives the state each step reads, for the backward.
  T* states = nullptr;
};

template <typename T>
struct BackwardBuffers {
  const T* grad_out = nullptr;  // (B,C,H,W)
  const T* x = nullptr;
  const T* affinity = nullptr;
  const T* confidence = nullptr;
  const T* sparse = nullptr;
  const T* sparse_weight = nullptr;
  const T* states = nullptr;        // as written by the forward; required when iterations > 0
  T* grad_x = nullptr;              // (B,C,H,W)
  T* grad_affinity = nullptr;       // (B,K,H,W)
  T* grad_confidence = nullptr;     // (B,1,H,W), required iff has_confidence
  T* grad_sparse = nullptr;         // (B,C,H,W), required iff has_sparse
  T* grad_sparse_weight = nullptr;  // (B,1,H,W), required iff has_sparse
};

// Both run on `num_threads` threads (<= 1: the calling thread only). Results do not depend on
// the thread count: every output element is written by one thread in a fixed order.
template <typename T>
void propagate_forward(const PropagateConfig& cfg, const ForwardBuffers<T>& buf, int num_threads);

template <typename T>
void propagate_backward(const PropagateConfig& cfg, const BackwardBuffers<T>& buf, int num_threads);

}  // namespace sspn
