"""Importing sspn_ops is cheap: no Warp import, no kernel compilation."""
import subprocess
import sys


def test_import_does_not_load_warp():
    code = "import sys, sspn_ops; sspn_ops.available_backends(); print('warp' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"
