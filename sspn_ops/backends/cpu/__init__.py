"""The ``cpu`` backend: the fused C++ kernels of csrc/, loaded once by extension.py."""
