"""Importing sspn_ops is cheap: no Warp import, no kernel compilation."""

import subprocess
import sys


def test_import_does_not_load_warp():
    code = "import sys, sspn_ops; sspn_ops.available_backends(); print('warp' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"


def test_import_loads_none_of_the_optional_libraries():
    """The core op needs torch and numpy only: OpenCV, matplotlib, h5py and torchvision are
    imported by the modules that use them, when they are used."""
    code = (
        "import sys, sspn_ops; print(sorted(m for m in ('cv2', 'matplotlib', 'h5py', 'torchvision', 'warp') "
        "if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"
