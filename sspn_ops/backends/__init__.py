"""Backends of the ops: the one registry that chooses a backend (registry.py), the one helper
that registers an op's kernels as torch custom ops and as an eager autograd.Function (custom_op.py),
and the kernels themselves: cpu/ (C++ through pybind11) and warp/ (NVIDIA Warp)."""
