// The instruction set the kernels' hot loops run with, chosen at run time (as PyTorch's CPU
// kernels choose theirs): the widest the CPU has, or a narrower one asked for, so that one
// portable build uses AVX-512 or AVX2 where the CPU has them and every variant can be tested
// on the machine at hand.
#pragma once

#include <string>

// Per-instruction-set clones need GCC/clang's target attribute and __builtin_cpu_supports on
// x86-64; elsewhere (Arm, MSVC) one baseline build with 16-byte vectors.
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__)) && !defined(SSPN_NO_ISA_DISPATCH)
#define SSPN_ISA_DISPATCH 1
#else
#define SSPN_ISA_DISPATCH 0
#endif

namespace sspn {

enum class Isa { Base = 0, Avx2 = 1, Avx512 = 2 };

// The instruction set the kernels use now: best_isa() until set_isa() says otherwise.
Isa cpu_isa();

// The widest instruction set this build can use on this CPU.
Isa best_isa();

// Makes the kernels use `isa`; returns false (and changes nothing) when the CPU or the build
// lacks it. Not meant for use while kernels run on other threads.
bool set_isa(Isa isa);

// "default", "avx2", "avx512": the names SSPN_CPU_CAPABILITY and the Python API use.
const char* isa_name(Isa isa);

// Parses a name of isa_name(); returns false for anything else.
bool parse_isa(const std::string& name, Isa& isa);

}  // namespace sspn
