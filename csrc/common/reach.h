// The reach of a dilated window, shared by both ops' configuration checks.
#pragma once

#include <algorithm>
#include <cstdint>
#include <limits>
#include <string>

namespace sspn {

// How far a dilated window reaches from its centre: dilation*(kernel_size/2) pixels, in int64
// (the product of two ints can pass int32's range).
inline int64_t window_reach(int kernel_size, int dilation) {
  return static_cast<int64_t>(dilation) * (kernel_size / 2);
}

// "" when every neighbour coordinate r + dilation*(kernel_size/2), r < max(H, W), fits in an
// int32, else the message. The window offsets (u - k/2)*d are C ints (propagate/geometry.h,
// deformable/deformable.cpp) and the Warp kernels index in int32; spec/contract.py's
// max_dilation refuses the same calls before any backend runs, this keeps the kernels' own
// entry points as safe.
inline std::string validate_reach(int kernel_size, int dilation, int64_t height, int64_t width) {
  const int64_t reach = window_reach(kernel_size, dilation);
  if (reach + std::max(height, width) <= std::numeric_limits<int32_t>::max()) return "";
  return "dilation*(kernel_size/2) + max(H, W) must be <= 2147483647, got dilation " + std::to_string(dilation) +
         " with kernel_size " + std::to_string(kernel_size) + " and a " + std::to_string(height) + "x" +
         std::to_string(width) + " image";
}

}  // namespace sspn
