"""The reconstruction pipeline end to end: the rendered room with its known poses (targets of
docs/reconstruction.md, "What is checked"), the ``sspn-ops reconstruct`` command, and the
split of the views over torchrun processes."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sspn_ops.cli.main import main
from sspn_ops.multiview.cloud import read_ply
from sspn_ops.multiview.fusion import FusionSettings
from sspn_ops.multiview.pipeline import reconstruct
from sspn_ops.multiview.rendered_scene import rendered_scene

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def room():
    return rendered_scene()


@pytest.fixture(scope="module")
def out_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("room")


@pytest.fixture(scope="module")
def room_result(room, out_dir):
    return reconstruct(
        scene=room,
        out=out_dir / "room.ply",
        methods=("ours", "cspn", "linear"),
        preview=out_dir / "room.png",
        device="cpu",
        progress=False,
    )


def small_room():
    return rendered_scene(n_views=6, height=120, width=160)


def f1(evaluation, tau=0.05):
    return evaluation[tau]["f1"]


def test_ours_beats_the_cspn_schedule_and_the_sparse_cloud(room_result):
    ours, cspn = room_result.results["ours"], room_result.results["cspn"]
    sparse = room_result.sparse_evaluation
    assert f1(ours.evaluation) > f1(cspn.evaluation) > f1(sparse)


def test_the_linear_interpolation_row(room_result, room):
    """Views completed by triangulating their points: a row of its own, depth only inside the
    points' convex hull (no invented surfaces), and still far more complete than the points."""
    from sspn_ops.completion.baselines import triangulated
    from sspn_ops.multiview.sparse_depth import sparse_depth

    linear = room_result.results["linear"].evaluation
    assert f1(linear) > f1(room_result.sparse_evaluation)
    assert "linear interpolation" in room_result.table()
    sparse, mask = sparse_depth(room.views[0])
    depth, inside = triangulated(sparse, mask)
    assert inside.any() and not inside.all() and (depth[~inside] == 0).all() and (depth[inside] > 0).all()
    np.testing.assert_allclose(depth[mask > 0], sparse[mask > 0], rtol=1e-6)


def test_completion_triples_the_sparse_clouds_completeness(room_result):
    ours = room_result.results["ours"].evaluation[0.05]["completeness"]
    assert ours >= 3 * room_result.sparse_evaluation[0.05]["completeness"]


def test_fused_exact_depths_are_the_ground_truth(room):
    """The pipeline's ceiling: with exact depth maps the fused cloud is the surface."""
    from sspn_ops.multiview.evaluation import evaluate_cloud
    from sspn_ops.multiview.fusion import fuse_depths

    cloud = fuse_depths(room.views, [v.depth for v in room.views], FusionSettings())
    ev = evaluate_cloud(cloud.points, room.gt_points)
    assert ev[0.02]["accuracy"] > 0.999 and ev[0.05]["f1"] > 0.98


def test_results_carry_timing_and_table(room_result):
    r = room_result.results["ours"]
    assert r.seconds > 0 and r.views_per_second > 0 and len(r.cloud) > 10_000
    table = room_result.table()
    assert table.splitlines()[2].startswith("sparse (SfM)") and "CSPN schedule" in table and "F1@5cm" in table


def test_clouds_and_preview_are_written(room_result, out_dir):
    assert room_result.files == [
        out_dir / "room.ply",
        out_dir / "room_cspn.ply",
        out_dir / "room_linear.ply",
        out_dir / "room.png",
    ]
    cloud = read_ply(out_dir / "room.ply")
    np.testing.assert_allclose(cloud.points, room_result.results["ours"].cloud.points)
    assert cloud.normals is not None and (out_dir / "room.png").stat().st_size > 10_000


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(), "nothing to reconstruct"),
        (dict(colmap="x"), "needs its images"),
        (dict(methods=("nlspn",)), "method must be one of"),
        (dict(methods=()), "at least one"),
    ],
)
def test_reconstruct_argument_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        reconstruct(**kwargs, progress=False)


def test_reference_poses_align_a_moved_scene():
    """A copy of the room moved by a similarity (as SfM leaves it) comes back to the ground truth."""
    room = small_room()
    a = np.radians(25)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    moved = room.transformed(0.37, R, np.array([3.0, -1.0, 2.0]), metric=False)
    poses = {v.name: v.cam_to_world for v in room.views}
    rec = reconstruct(scene=moved, reference_poses=poses, device="cpu", progress=False)
    s, R2, t = rec.alignment
    assert abs(s * 0.37 - 1) < 1e-3 and rec.scene.metric
    np.testing.assert_allclose(rec.scene.points, room.points, atol=1e-3)


def test_cli_demo(tmp_path, capsys):
    out = tmp_path / "demo.ply"
    assert main(["reconstruct", "--demo", "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "sparse (SfM)" in printed and "CSPN schedule" in printed and "views/s" in printed
    assert out.is_file() and (tmp_path / "demo_cspn.ply").is_file() and (tmp_path / "demo.png").is_file()


@pytest.mark.parametrize(
    "argv, match",
    [
        ([], "give --images"),
        (["--demo", "--images", "."], "--demo renders its own scene"),
        (["--images", "no/such/folder"], "is not a folder"),
        (["--demo", "--gt", "a.ply", "--reference", "b"], "not both"),
        (["--demo", "--gt", "no/such.ply"], "--gt 'no/such.ply' is not a file"),
        (["--demo", "--reference", "no/such"], "is not a folder"),
        (["--demo", "--out", "no/such/x.ply"], "its folder does not exist"),
        (["--demo", "--out", "x.png"], "--out must name a .ply file"),
        (["--demo", "--checkpoint", "no.pt"], "is not a file"),
    ],
)
def test_cli_errors_are_one_line(argv, match, capsys):
    assert main(["reconstruct", *argv, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("sspn-ops reconstruct: error: ") and match in err and len(err.splitlines()) == 1


@pytest.mark.slow
def test_torchrun_splits_the_views_and_fuses_the_same_cloud(tmp_path):
    """Two CPU processes complete half the views each; rank 0 fuses: the same cloud as one process."""
    script = tmp_path / "run.py"
    script.write_text(
        "import sys, torch.distributed as dist\n"
        "from sspn_ops.multiview.pipeline import reconstruct\n"
        "from sspn_ops.multiview.rendered_scene import rendered_scene\n"
        "dist.init_process_group('gloo')\n"
        "rec = reconstruct(scene=rendered_scene(n_views=6, height=120, width=160), out=sys.argv[1], "
        "work_dir=sys.argv[2], "
        "device='cpu', progress=False)\n"
        "print('rank', dist.get_rank(), 'result', rec is not None)\n"
        "dist.destroy_process_group()\n"
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    run = subprocess.run(
        [*cmd, str(script), str(tmp_path / "dist.ply"), str(tmp_path / "work")],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert "rank 0 result True" in run.stdout and "rank 1 result False" in run.stdout
    single = reconstruct(scene=small_room(), device="cpu", progress=False)
    np.testing.assert_array_equal(read_ply(tmp_path / "dist.ply").points, single.results["ours"].cloud.points)


def test_a_checkpoint_completes_the_views_in_batches(tmp_path):
    """--checkpoint: the trained model's depth, batch by batch, is what fusion receives."""
    import torch

    from sspn_ops.models import build_model
    from sspn_ops.multiview.depth_store import DepthStore
    from sspn_ops.multiview.sparse_depth import sparse_depth
    from sspn_ops.multiview.view_completion import complete_views
    from sspn_ops.training.checkpoint import save_checkpoint
    from sspn_ops.training.runner import model_runner

    torch.manual_seed(0)
    model = build_model("sspn", max_depth=10.0).eval()
    save_checkpoint(tmp_path / "m.pt", {"model": model.state_dict(), "config": {"model": "sspn", "max_depth": 10.0}})
    room = rendered_scene(n_views=3, height=64, width=96)
    store = DepthStore(3)
    complete_views(room.views, store, runner=model_runner(str(tmp_path / "m.pt"), "cpu"), batch_size=2)
    v = room.views[2]
    sparse, mask = sparse_depth(v)
    with torch.no_grad():
        want = model(
            torch.from_numpy(v.image.astype(np.float32).transpose(2, 0, 1) / 255)[None],
            torch.from_numpy(sparse)[None, None],
            torch.from_numpy(mask.astype(np.float32))[None, None],
        )["depth"][0, 0].numpy()
    np.testing.assert_allclose(store[2], want, rtol=1e-4, atol=1e-4)
    rec = reconstruct(scene=room, checkpoint=tmp_path / "m.pt", device="cpu", progress=False)
    assert list(rec.results) == ["model"] and rec.table().splitlines()[3].startswith("trained model")


@pytest.mark.parametrize(
    "argv, match",
    [(["--long-side", "4"], "expected an integer >= 8"), (["--threshold", "inf"], "finite positive number")],
)
def test_cli_argument_types(argv, match, capsys):
    with pytest.raises(SystemExit):
        main(["reconstruct", "--demo", *argv])
    assert match in capsys.readouterr().err


def test_a_bad_ground_truth_fails_before_any_work(tmp_path):
    (tmp_path / "empty.ply").write_bytes(
        b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    )
    with pytest.raises(ValueError, match="at least one point"):
        reconstruct(scene=small_room(), gt=tmp_path / "empty.ply", progress=False)
    with pytest.raises(FileNotFoundError, match="gt: no such PLY file"):
        reconstruct(scene=small_room(), gt=tmp_path / "missing.ply", progress=False)
    with pytest.raises(ValueError, match="not both"):
        reconstruct("images", scene=small_room(), progress=False)


def test_cuda_asked_for_where_there_is_none():
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(ValueError, match="sees no CUDA device"):
        reconstruct(scene=small_room(), device="cuda", progress=False)


def test_views_without_sparse_points_give_an_empty_cloud_and_a_warning(tmp_path):
    from dataclasses import replace

    room = small_room()
    bare = replace(
        room, views=[replace(v, points=np.zeros((0, 3)), track_lengths=None, errors=None) for v in room.views]
    )
    rec = reconstruct(scene=bare, out=tmp_path / "c.ply", preview=tmp_path / "c.png", device="cpu", progress=False)
    assert len(rec.results["ours"].cloud) == 0 and read_ply(tmp_path / "c.ply").points.shape == (0, 3)
    assert any("not in the preview: ours" in w for w in rec.warnings)


def test_torchrun_without_a_process_group_is_refused(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(RuntimeError, match="no process group is joined"):
        reconstruct(scene=small_room(), progress=False)


@pytest.mark.slow
def test_the_command_under_torchrun_splits_the_work(tmp_path):
    """sspn-ops reconstruct under torchrun joins the group itself: one report, one set of files."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    run = subprocess.run(
        [
            *cmd,
            "-m",
            "sspn_ops",
            "reconstruct",
            "--demo",
            "--methods",
            "ours",
            "--quiet",
            "--work-dir",
            str(tmp_path / "work"),
            "--out",
            str(tmp_path / "c.ply"),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.count("wrote ") == 2 and run.stdout.count("views, ") == 1, run.stdout
    assert (tmp_path / "work" / "depth_ours").is_dir() and (tmp_path / "c.ply").is_file()
