import os
from pathlib import Path

import pytest
import torch

# ../shared beside the checkout (CI and developer machines); tests skip cleanly without it.
SHARED = Path(os.environ.get("SSPN_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))


@pytest.fixture
def real_data() -> Path:
    path = SHARED / "data" / "real"
    if not path.is_dir():
        pytest.skip(f"real frames not found at {path}")
    return path


@pytest.fixture
def threads():
    """Restores torch's thread count after a test changes it."""
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


@pytest.fixture(params=[False, True], ids=["atomic", "deterministic"])
def deterministic(request):
    """Runs a test with torch.use_deterministic_algorithms off and on (backends that choose
    their backward by it, e.g. the warp deformable one), then restores the setting."""
    before = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(request.param)
    yield request.param
    torch.use_deterministic_algorithms(before)
