// SIMD building blocks of the kernels' hot loops: GCC/clang generic vectors with unaligned
// loads and stores, and the function multiversioning that compiles a hot loop for several
// instruction sets in one portable build (docs/design.md, "CPU kernels").
#pragma once

#include <cstdint>
#include <cstring>

namespace sspn {

// GCC/clang generic vectors: 64 bytes, lowered to whatever the target clone has (four SSE
// registers by default, one AVX-512 register where available).
template <typename T>
struct Vec64;
template <>
struct Vec64<float> {
  typedef float type __attribute__((vector_size(64)));
  typedef int32_t index;
  typedef int32_t mask __attribute__((vector_size(64)));  // a lane comparison's result
  static constexpr int lanes = 16;
  static mask iota() { return mask{0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15}; }
};
template <>
struct Vec64<double> {
  typedef double type __attribute__((vector_size(64)));
  typedef int64_t index;
  typedef int64_t mask __attribute__((vector_size(64)));
  static constexpr int lanes = 8;
  static mask iota() { return mask{0, 1, 2, 3, 4, 5, 6, 7}; }
};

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

// Compiled for several instruction sets, chosen at load time (GCC/clang function
// multiversioning), so one portable build still runs AVX-512 or AVX2 where the CPU has them.
// Only on functions defined in a .cpp, next to their callers, never in a header: a
// multiversioned function emitted by several translation units can duplicate its ifunc
// resolver.
#if defined(__x86_64__) && defined(__ELF__) && !defined(SSPN_NO_MULTIVERSION)
#define SSPN_MULTIVERSION __attribute__((target_clones("avx512f", "avx2,fma", "default")))
#else
#define SSPN_MULTIVERSION
#endif

}  // namespace sspn
