import os
from pathlib import Path

import pytest
import torch

# ../shared beside the checkout (CI and developer machines); tests skip cleanly without it.
SHARED = Path(os.environ.get("SSPN_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))


def pytest_collection_modifyitems(session, config, items):
    """Files holding a test marked slow first, the rest in their collection order: pytest-xdist
    hands out whole files in this order (--dist loadfile with --no-loadscope-reorder, which
    scripts/run-tests.sh passes: by default xdist re-sorts files by their number of tests), so
    the long ones start at once and the short ones fill the gaps, instead of one worker
    finishing long files alone at the end."""
    slow = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow)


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


HOLOLENS = SHARED / "data" / "multiview" / "hololens_deepvideomvs_000"


@pytest.fixture(scope="session")
def hololens_sfm(tmp_path_factory):
    """pycolmap SfM on the 40 HoloLens frames, run once per test run (~30 s on 2 cores) for the
    tests that need it: (images folder, model folder, work folder, seconds).

    Under pytest-xdist each worker has its own session, so the run is shared through the
    run's common temporary folder (the parent of each worker's) under a file lock: the first
    worker to ask runs it, a second one waits (its core then serves the SfM run) and reads it."""
    import json
    import time

    from filelock import FileLock  # a dependency of torch

    pytest.importorskip("pycolmap")
    images = HOLOLENS / "images"
    if not images.is_dir():
        pytest.skip(f"HoloLens sample not found at {HOLOLENS}")
    from sspn_ops.multiview.sfm import run_sfm

    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent
    work, done = root / "hololens_sfm", root / "hololens_sfm.json"
    with FileLock(str(root / "hololens_sfm.lock")):
        if done.is_file():
            record = json.loads(done.read_text())
            return images, Path(record["model"]), work, record["seconds"]
        work.mkdir(exist_ok=True)
        start = time.perf_counter()
        model = run_sfm(images, work, progress=False)
        seconds = time.perf_counter() - start
        done.write_text(json.dumps({"model": str(model), "seconds": seconds}))
        return images, model, work, seconds
