"""Registers, spills and shared memory of every Warp kernel, for a GPU architecture, without a GPU.

Warp's NVRTC builds each kernel module to PTX (``wp.compile_aot_module``), and ``ptxas -v``
(from a CUDA toolkit on the PATH) reports what the machine code needs: the numbers that decide
occupancy, read at no device time.

    python benchmarks/kernel_resources.py [--arch 90] [--kernel-size 3] [--dtype float32]
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path


def ptxas_report(ptx: Path, arch: int, ptxas: str) -> str:
    text = ptx.read_bytes().replace(b"\0", b"").decode()
    # NVRTC may be newer than the ptxas at hand: the kernels use nothing of the newer PTX ISA.
    text = re.sub(r"^\.version \d+\.\d+", ".version 8.0", text, count=1, flags=re.M)
    clean = ptx.with_suffix(".clean.ptx")
    clean.write_text(text)
    out = subprocess.run(
        [ptxas, f"-arch=sm_{arch}", "-v", str(clean), "-o", "/dev/null"], capture_output=True, text=True
    )
    lines = out.stderr.splitlines()
    for i, line in enumerate(lines):  # the forward entry point, not the adjoint
        if "Compiling entry function" in line and "cuda_kernel_forward" in line:
            parts = [l.split("ptxas info    :", 1)[-1].strip() for l in lines[i + 1 : i + 4]]
            return "; ".join(p for p in parts if p and not p.startswith("Function properties"))
    return out.stderr.strip().splitlines()[-1] if out.stderr.strip() else "no report"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", type=int, default=90, help="compute capability x10 (default 90: H100/H200)")
    ap.add_argument("--kernel-size", type=int, default=3)
    ap.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    args = ap.parse_args()
    ptxas = shutil.which("ptxas") or next((str(p) for p in Path("/usr/local").glob("cuda*/bin/ptxas")), None)
    if ptxas is None:
        print("error: ptxas not found (install a CUDA toolkit or put its bin/ on the PATH)", file=sys.stderr)
        return 2
    import warp as wp

    wp.config.quiet = True
    wp.init()
    from sspn_ops.backends.warp import deformable_kernels as deformable_warp_kernels
    from sspn_ops.backends.warp import dilated_kernels as warp_kernels

    dtype = getattr(wp, args.dtype)
    groups = {
        "dilated": warp_kernels.kernels(dtype, args.kernel_size, 1),
        "deformable": deformable_warp_kernels.kernels(dtype, args.kernel_size),
    }
    with tempfile.TemporaryDirectory() as tmp:
        for group, ks in groups.items():
            for name, k in ks.items():
                d = Path(tmp) / f"{group}_{name}"
                wp.compile_aot_module(k.module, arch=args.arch, module_dir=str(d), use_ptx=True)
                ptx = next(d.glob("*.ptx"))
                print(f"{group:10s} {name:16s} {ptxas_report(ptx, args.arch, ptxas)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
