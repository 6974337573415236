// Per-thread scratch rows of the propagation kernels, kept across calls. One slot per use, all
// listed here, so that a user called from inside another (a row kernel inside sweep_band) never
// gets the other's buffer.
#pragma once

#include <cstddef>
#include <vector>

namespace sspn {

enum Slot { kRings = 0, kRow = 1, kBackwardRow = 2, kGatherRows = 3, kRingSlots = 4, kPadded = 5 };
template <typename T, int slot>
std::vector<T>& scratch(size_t n) {
  thread_local std::vector<T> buf;
  if (buf.size() < n) buf.resize(n);
  return buf;
}

}  // namespace sspn
