"""The sspn-ops command: bench on a small shape, backends, and bad arguments."""
import json
import subprocess
import sys

import pytest

from sspn_ops.cli import main


def test_bench_prints_table_and_json(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "--height", "24", "--width", "32", "--repeat", "2", "--warmup", "1", "--no-compile", "--quiet", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "B=1 32x24 fp32 on" in text and "torch threads" in text
    for word in ("sspn", "cspn", "forward+backward", "cpu", "reference", "vs eager"):
        assert word in text
    data = json.loads(out.read_text())
    rows = {(r["workload"], r["mode"], r["impl"]) for r in data["results"]}
    assert ("sspn", "forward", "cpu") in rows and ("cspn", "forward+backward", "reference") in rows
    assert all(r["median_ms"] > 0 for r in data["results"])


def test_bench_with_compile_on_a_tiny_shape(capsys):
    assert main(["bench", "--height", "16", "--width", "16", "--workloads", "cspn", "--modes", "forward", "--repeat", "1", "--warmup", "1", "--quiet"]) == 0
    assert "compiled" in capsys.readouterr().out


def test_python_dash_m_and_backends():
    result = subprocess.run([sys.executable, "-m", "sspn_ops", "backends"], capture_output=True, text=True, check=True)
    assert "reference" in result.stdout and "cpu" in result.stdout


@pytest.mark.parametrize("argv,message", [
    (["bench", "--height", "0"], "expected a positive integer, got 0"),
    (["bench", "--workloads", "nlspn"], "unknown workload"),
    (["bench", "--impls", "gpu"], "unknown implementation"),
    (["frobnicate"], "invalid choice"),
])
def test_bad_arguments(argv, message, capsys):
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    assert message in capsys.readouterr().err


def test_bench_on_missing_cuda_device_says_so():
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(SystemExit, match="torch sees no CUDA device"):
        main(["bench", "--device", "cuda", "--height", "8", "--width", "8"])
