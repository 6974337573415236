// The geometry of one call of dilated propagation, shared by the forward and the backward: the
// neighbours of the dilated window (their offsets and affinity channels) and the index
// arithmetic at the image borders.
#pragma once

#include <algorithm>
#include <cstdint>
#include <vector>

#include "propagate/propagate.h"

namespace sspn {

struct Geometry {
  int64_t B, C, H, W, P;  // P = H*W
  int K;                  // affinity channels
  int neighbours;         // k*k-1
  bool derived_centre;
  int centre_channel;                // valid when !derived_centre
  std::vector<int> dy, dx, channel;  // per neighbour
  bool zeros, current, confidence, sparse;
  int iterations;
  int kernel_size, dilation;

  explicit Geometry(const PropagateConfig& cfg)
      : B(cfg.batch), C(cfg.channels), H(cfg.height), W(cfg.width), P(cfg.height * cfg.width), K(cfg.affinity_channels),
        iterations(cfg.iterations), kernel_size(cfg.kernel_size), dilation(cfg.dilation) {
    const int k = cfg.kernel_size, d = cfg.dilation, kk = k * k, c = kk / 2;
    neighbours = kk - 1;
    derived_centre = (K == kk - 1);
    centre_channel = c;
    for (int n = 0; n < neighbours; ++n) {
      const int p = n < c ? n : n + 1;  // window position, row-major, centre skipped
      dy.push_back((p / k - k / 2) * d);
      dx.push_back((p % k - k / 2) * d);
      channel.push_back(derived_centre ? n : p);
    }
    zeros = cfg.padding == Padding::Zeros;
    current = cfg.center == Center::Current;
    confidence = cfg.has_confidence;
    sparse = cfg.has_sparse;
  }

  // Does step t blend its output with the sparse input?
  bool blends(int t, Inject inject) const { return sparse && (inject == Inject::After || t + 1 < iterations); }
};

constexpr int kMaxNb = kMaxKernel * kMaxKernel - 1;

inline int64_t clamp_index(int64_t v, int64_t n) { return v < 0 ? 0 : (v >= n ? n - 1 : v); }

// Columns [lo, hi) are those whose neighbour col+dx lies inside [0, W).
inline void inside_columns(int64_t W, int dx, int64_t& lo, int64_t& hi) {
  lo = std::min<int64_t>(std::max<int64_t>(0, -dx), W);
  hi = std::max<int64_t>(std::min<int64_t>(W, W - dx), lo);
}

}  // namespace sspn
