"""Builds sspn_ops.backends.cpu._C from csrc/ (the kernels) and python/ (the pybind11 bindings).

The flags: -O3 for auto-vectorised row loops; -fno-math-errno lets the compiler vectorise
without errno bookkeeping; -ffp-contract=off keeps a*b+c two roundings in every clone of a hot
loop, so that the AVX2 and AVX-512 clones (which have fused multiply-add) give the results of
the baseline one. No -ffast-math: it would reorder sums and break exactness against the
reference and bit-identical results across machines. No -march=native: a built wheel
must run on any x86-64 (or Arm) machine.
"""

import sys
from pathlib import Path

from pybind11.setup_helpers import Pybind11Extension, build_ext
from setuptools import setup

compile_args = [] if sys.platform == "win32" else ["-O3", "-fno-math-errno", "-ffp-contract=off", "-Wno-psabi"]
link_args = []
# OpenMP on Linux, where torch's own libgomp.so.1 is what the loader binds us to (docs/design.md,
# "CPU kernels"); elsewhere the std::thread pool in csrc/common/parallel_for.cpp.
if sys.platform.startswith("linux"):
    compile_args.append("-fopenmp")
    link_args.append("-fopenmp")

ext = Pybind11Extension(
    "sspn_ops.backends.cpu._C",
    sources=[
        "python/bindings.cpp",
        "csrc/common/cpu_isa.cpp",
        "csrc/common/parallel_for.cpp",
        "csrc/common/workspace.cpp",
        "csrc/propagate/config.cpp",
        "csrc/propagate/forward.cpp",
        "csrc/propagate/padded_forward.cpp",
        "csrc/propagate/backward.cpp",
        "csrc/deformable/deformable.cpp",
    ],
    # Headers hold the hot loops (interior.h, schedule.h): without them listed, editing one
    # leaves an in-place build stale.
    depends=sorted(str(p) for p in Path("csrc").rglob("*.h")),
    include_dirs=["csrc"],
    cxx_std=17,
    extra_compile_args=compile_args,
    extra_link_args=link_args,
)

setup(ext_modules=[ext], cmdclass={"build_ext": build_ext})
