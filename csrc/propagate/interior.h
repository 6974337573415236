// The hot loop of the propagation kernels: columns whose every neighbour lies inside the row, a
// block of columns at a time with the block's weight sum and accumulator held in registers
// across all neighbours (streaming them through memory once per neighbour costs more than the
// arithmetic). Shared by the forward (`interior`, forward.cpp) and the backward (`gather`,
// backward.cpp), each of which compiles it per instruction set (SSPN_ISA_CLONES,
// common/simd.h) in its own .cpp: always inlined, it is compiled into every clone, with the
// clone's vector width `Bytes`.
//
// a[n], q[n], s[n] point at the row of neighbour n, already shifted by its dx, so that
// element `col` is the value for output column `col`. q == nullptr: no confidence.
#pragma once

#include <cstdint>

#include "common/simd.h"

namespace sspn {

// One block of L columns from `col`, summed over the neighbours in registers.
template <typename T, bool kConf, bool kSum, bool kAcc, typename V>
inline __attribute__((always_inline)) void interior_block(int nb, const T* const* a, const T* const* q,
                                                          const T* const* s, int64_t col, V& ws, V& ac) {
  ws = V{}, ac = V{};
  for (int n = 0; n < nb; ++n) {
    V w = load<V>(a[n] + col);
    if (kConf) w *= load<V>(q[n] + col);
    if (kSum) ws += w;
    if (kAcc) ac += w * load<V>(s[n] + col);
  }
}

template <int Bytes, typename T, bool kConf, bool kSum, bool kAcc = true>
inline __attribute__((always_inline)) void interior_impl(int nb, const T* const* a, const T* const* q,
                                                         const T* const* s, int64_t c0, int64_t c1, T* wsum, T* acc) {
  using Traits = Vec<T, Bytes>;
  using V = typename Traits::type;
  using M = typename Traits::mask;
  constexpr int L = Traits::lanes;
  int64_t col = c0;
  for (; col + 2 * L <= c1; col += 2 * L) {
    V ws0 = {}, ws1 = {}, ac0 = {}, ac1 = {};
    for (int n = 0; n < nb; ++n) {
      V w0 = load<V>(a[n] + col), w1 = load<V>(a[n] + col + L);
      if (kConf) {
        w0 *= load<V>(q[n] + col);
        w1 *= load<V>(q[n] + col + L);
      }
      if (kSum) {
        ws0 += w0;
        ws1 += w1;
      }
      if (kAcc) {
        ac0 += w0 * load<V>(s[n] + col);
        ac1 += w1 * load<V>(s[n] + col + L);
      }
    }
    if (kSum) {
      store(wsum + col, load<V>(wsum + col) + ws0);
      store(wsum + col + L, load<V>(wsum + col + L) + ws1);
    }
    if (kAcc) {
      store(acc + col, load<V>(acc + col) + ac0);
      store(acc + col + L, load<V>(acc + col + L) + ac1);
    }
  }
  if (col + L <= c1) {
    V ws, ac;
    interior_block<T, kConf, kSum, kAcc>(nb, a, q, s, col, ws, ac);
    if (kSum) store(wsum + col, load<V>(wsum + col) + ws);
    if (kAcc) store(acc + col, load<V>(acc + col) + ac);
    col += L;
  }
  // The last columns: one block ending at c1 (it overlaps columns already done, whose lanes add
  // zero), rather than a scalar loop that costs more than the vector work of a 64-pixel row.
  if (col < c1 && c1 - c0 >= L) {
    const int64_t base = c1 - L;
    V ws, ac;
    interior_block<T, kConf, kSum, kAcc>(nb, a, q, s, base, ws, ac);
    const M fresh = Traits::iota() >= static_cast<typename Traits::index>(col - base);
    if (kSum) store(wsum + base, load<V>(wsum + base) + (fresh ? ws : V{}));
    if (kAcc) store(acc + base, load<V>(acc + base) + (fresh ? ac : V{}));
    col = c1;
  }
  for (; col < c1; ++col) {
    T ws = 0, ac = 0;
    for (int n = 0; n < nb; ++n) {
      const T w = kConf ? a[n][col] * q[n][col] : a[n][col];
      ws += w;
      if (kAcc) ac += w * s[n][col];
    }
    if (kSum) wsum[col] += ws;
    if (kAcc) acc[col] += ac;
  }
}

}  // namespace sspn
