#include "common/cpu_isa.h"

#include <atomic>

namespace sspn {
namespace {

Isa detect() {
#if SSPN_ISA_DISPATCH
  __builtin_cpu_init();
  // The AVX-512 clones use the subsets every AVX-512 server CPU since Skylake has (as
  // PyTorch's AVX512 capability): without BW/DQ a comparison's mask register cannot become a
  // vector in one instruction, and GCC scalarised such selects (the deformable table, 2x slower).
  if (__builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") && __builtin_cpu_supports("avx512dq") &&
      __builtin_cpu_supports("avx512vl"))
    return Isa::Avx512;
  if (__builtin_cpu_supports("avx2")) return Isa::Avx2;
#endif
  return Isa::Base;
}

}  // namespace

// Detected on first use: reading cpuid once per process, not once per row.
Isa best_isa() {
  static const Isa best = detect();
  return best;
}

namespace {

// The choice in force: best_isa() until set_isa() narrows it.
std::atomic<int>& current() {
  static std::atomic<int> isa{static_cast<int>(best_isa())};
  return isa;
}

}  // namespace

Isa cpu_isa() { return static_cast<Isa>(current().load(std::memory_order_relaxed)); }

bool set_isa(Isa isa) {
  if (static_cast<int>(isa) > static_cast<int>(best_isa())) return false;
  current().store(static_cast<int>(isa));
  return true;
}

const char* isa_name(Isa isa) {
  switch (isa) {
    case Isa::Avx512:
      return "avx512";
    case Isa::Avx2:
      return "avx2";
    default:
      return "default";
  }
}

bool parse_isa(const std::string& name, Isa& isa) {
  for (Isa candidate : {Isa::Base, Isa::Avx2, Isa::Avx512}) {
    if (name == isa_name(candidate)) {
      isa = candidate;
      return true;
    }
  }
  return false;
}

}  // namespace sspn
