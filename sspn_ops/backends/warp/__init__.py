"""The ``warp`` backend: NVIDIA Warp kernels (CUDA and Warp's CPU device), launched by launcher.py."""
