// SIMD building blocks of the kernels' hot loops: GCC/clang generic vectors of the width the
// running CPU's instruction set has, with unaligned loads and stores, and the macro that
// compiles a hot loop once per instruction set and calls the one chosen at run time
// (common/cpu_isa.h; docs/design.md, "CPU kernels").
#pragma once

#include <cstdint>
#include <cstring>
#include <type_traits>

#include "common/cpu_isa.h"

namespace sspn {

// A vector of `Bytes` bytes of T: 16 (SSE2, NEON), 32 (AVX2) or 64 (AVX-512). A loop compiled
// for one instruction set uses its native width: a generic vector wider than the registers is
// lowered through the stack (the AVX2 build of 64-byte vectors spent most of its time spilling,
// 2.6x slower than 32-byte ones).
template <typename T, int Bytes>
struct Vec {
  typedef T type __attribute__((vector_size(Bytes)));
  typedef std::conditional_t<sizeof(T) == 4, int32_t, int64_t> index;
  typedef index mask __attribute__((vector_size(Bytes)));  // a lane comparison's result
  static constexpr int lanes = Bytes / static_cast<int>(sizeof(T));
  static inline __attribute__((always_inline)) mask iota() {
    mask m = {};
    for (int i = 0; i < lanes; ++i) m[i] = i;
    return m;
  }
};

// The widest vector any build uses: the slack a kernel leaves past a buffer it reads in blocks.
constexpr int kMaxVectorBytes = 64;

template <typename V, typename T>
inline __attribute__((always_inline)) V load(const T* p) {
  V v;
  std::memcpy(&v, p, sizeof(V));
  return v;
}
template <typename V, typename T>
inline __attribute__((always_inline)) void store(T* p, const V& v) {
  std::memcpy(p, &v, sizeof(V));
}

// SSPN_ISA_CLONES(NAME, PARAMS, ARGS, BODY) defines `void NAME PARAMS`, which runs
// `BODY<Bytes> ARGS` compiled for the instruction set cpu_isa() chose, with that set's vector
// width. BODY is a function template whose first parameter is the vector width in bytes and
// which is always inlined, so that everything it runs is compiled for that instruction set.
// Every clone computes each lane with the same operations in the same order, and the build
// forbids contracting a*b+c into one rounding (-ffp-contract=off, setup.py), so all clones
// give bit-identical results (tests/test_cpu_isa.py). Only in a .cpp, next to the callers.
#if SSPN_ISA_DISPATCH
// The subsets cpu_isa.cpp requires before it picks the AVX-512 clones.
#define SSPN_AVX512_TARGET "avx512f,avx512bw,avx512dq,avx512vl"
#define SSPN_ISA_CLONES(NAME, PARAMS, ARGS, BODY)                                          \
  __attribute__((target(SSPN_AVX512_TARGET))) void NAME##_avx512 PARAMS { BODY<64> ARGS; } \
  __attribute__((target("avx2"))) void NAME##_avx2 PARAMS { BODY<32> ARGS; }               \
  void NAME##_base PARAMS { BODY<16> ARGS; }                                               \
  inline void NAME PARAMS {                                                                \
    switch (cpu_isa()) {                                                                   \
      case Isa::Avx512:                                                                    \
        return NAME##_avx512 ARGS;                                                         \
      case Isa::Avx2:                                                                      \
        return NAME##_avx2 ARGS;                                                           \
      default:                                                                             \
        return NAME##_base ARGS;                                                           \
    }                                                                                      \
  }
#else
#define SSPN_ISA_CLONES(NAME, PARAMS, ARGS, BODY) \
  inline void NAME PARAMS { BODY<16> ARGS; }
#endif

}  // namespace sspn
