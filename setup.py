"""Builds sspn_ops._C from csrc/ (the kernels) and python/ (the pybind11 bindings).

The flags: -O3 for auto-vectorised row loops; -fno-math-errno lets the compiler vectorise
without errno bookkeeping. No -ffast-math: it would reorder sums and break exactness against
the reference and bit-identical results across machines. No -march=native: a built wheel
must run on any x86-64 (or Arm) machine.
"""
import sys

from pybind11.setup_helpers import Pybind11Extension, build_ext
from setuptools import setup

compile_args = [] if sys.platform == "win32" else ["-O3", "-fno-math-errno"]

ext = Pybind11Extension(
    "sspn_ops._C",
    sources=["python/bindings.cpp", "csrc/propagate.cpp", "csrc/parallel_for.cpp"],
    include_dirs=["csrc"],
    cxx_std=17,
    extra_compile_args=compile_args,
)

setup(ext_modules=[ext], cmdclass={"build_ext": build_ext})
