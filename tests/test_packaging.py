"""The source distribution builds a working wheel: sdist -> wheel -> install into a folder of
its own -> import from another directory and run the compiled kernels."""

import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(args, **kw):
    out = subprocess.run(args, capture_output=True, text=True, **kw)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    return out


@pytest.mark.slow
def test_sdist_builds_a_wheel_that_imports_and_runs(tmp_path):
    # The PEP 517 hook itself, in this environment (no isolation: no index needed).
    _run(
        [sys.executable, "-c", f"from setuptools import build_meta; print(build_meta.build_sdist({str(tmp_path)!r}))"],
        cwd=ROOT,
    )
    (sdist,) = tmp_path.glob("sspn_ops-*.tar.gz")
    with tarfile.open(sdist) as tar:
        names = tar.getnames()
    for needed in (
        "csrc/propagate/propagate.h",
        "csrc/deformable/deformable.h",
        "python/bindings.cpp",
        "LICENSE",
        "sspn_ops/py.typed",
    ):
        assert any(n.endswith(needed) for n in names), f"{needed} is not in the sdist"
    _run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "-q",
            "--no-build-isolation",
            "--no-deps",
            str(sdist),
            "-w",
            str(tmp_path / "wheel"),
        ]
    )
    (wheel,) = (tmp_path / "wheel").glob("sspn_ops-*.whl")
    site = tmp_path / "site"
    _run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(wheel)])
    code = (
        "import torch, sspn_ops, pathlib; from sspn_ops.backends.cpu import _C; "
        "assert pathlib.Path(sspn_ops.__file__).parent.joinpath('py.typed').is_file(); "
        "x = torch.rand(1, 1, 5, 6); a = torch.rand(1, 8, 5, 6) / 8; "
        "out = sspn_ops.dilated_propagate(x, a, iterations=2, backend='cpu'); "
        "ref = sspn_ops.reference.dilated_propagate(x, a, iterations=2); "
        "print(sspn_ops.__version__, float((out - ref).abs().max()), pathlib.Path(_C.__file__).resolve())"
    )
    out = _run([sys.executable, "-c", code], cwd=tmp_path, env={"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin"})
    version, err, extension = out.stdout.split()
    assert version == _version() and float(err) < 1e-6
    assert Path(extension).is_relative_to(site.resolve()), f"imported {extension}, not the installed wheel's"


def _version() -> str:
    for line in (ROOT / "sspn_ops" / "__init__.py").read_text().splitlines():
        if line.startswith("__version__"):
            return line.split("=")[1].strip().strip('"')
    raise AssertionError("sspn_ops/__init__.py has no __version__")
