"""Peak-memory measurement for the benchmarks: CUDA through torch's allocator statistics, CPU
through the process's peak resident set (Linux ``VmHWM``, reset with ``/proc/self/clear_refs``).

The CPU figure is the growth of the peak RSS over the RSS before the region, after returning
freed heap memory to the OS (``malloc_trim``) and emptying the kernels' workspace cache, so that
memory reused from earlier runs is counted again. It is a process-level measure: anything else
the process allocates meanwhile counts too.
"""

from __future__ import annotations

import ctypes
import ctypes.util
from contextlib import contextmanager
from typing import Iterator, Optional

import torch

_MIB = 1 << 20


def _status_kib(field: str) -> Optional[int]:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _trim_heap() -> None:
    name = ctypes.util.find_library("c")
    if name is None:
        return
    try:
        ctypes.CDLL(name).malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _reset_peak_rss() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


class PeakMemory:
    """Result holder: ``mib`` is the extra peak in MiB, or None where it cannot be measured."""

    mib: Optional[float] = None


@contextmanager
def peak_memory(device: torch.device) -> Iterator[PeakMemory]:
    """Measures the extra peak memory of the ``with`` body on `device`."""
    result = PeakMemory()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        base = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
        yield result
        torch.cuda.synchronize(device)
        result.mib = (torch.cuda.max_memory_allocated(device) - base) / _MIB
        return
    from ..backends.cpu.extension import release_workspace

    release_workspace()
    _trim_heap()
    before = _status_kib("VmRSS")
    ok = before is not None and _reset_peak_rss()
    yield result
    peak = _status_kib("VmHWM")
    if ok and peak is not None:
        result.mib = max(0.0, (peak - before) / 1024)
