"""The reconstruction's accuracy / completeness / F1 tables (docs/reconstruction.md): the rendered
room with its known poses, the same room through pycolmap SfM on its photos, and the real
HoloLens frames of ../shared through SfM, each next to the sparse cloud, linear interpolation of
each view's points and the CSPN schedule.

    python benchmarks/reconstruct_quality.py [--cases known,sfm,hololens]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2

from sspn_ops.multiview.pipeline import reconstruct
from sspn_ops.multiview.posed_rgbd import load_posed_rgbd, reference_cloud
from sspn_ops.multiview.rendered_scene import rendered_scene

HOLOLENS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "multiview" / "hololens_deepvideomvs_000"
METHODS = ("ours", "linear", "sspn", "cspn")


def report(title: str, rec, seconds: float) -> None:
    sc = rec.scene
    print(f"\n{title}: {len(sc.views)} views registered, {len(sc.points)} sparse points, {seconds:.0f} s in all")
    print(rec.table())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="known,sfm,hololens")
    cases = ap.parse_args().cases.split(",")
    room = rendered_scene()
    poses = {v.name: v.cam_to_world for v in room.views}
    if "known" in cases:
        t = time.perf_counter()
        rec = reconstruct(scene=room, methods=METHODS, device="cpu", progress=False)
        report(
            "rendered room, known poses, noise-free SfM-like points (12 views 320x240)", rec, time.perf_counter() - t
        )
    with tempfile.TemporaryDirectory() as tmp:
        if "sfm" in cases:
            images = Path(tmp) / "room"
            images.mkdir()
            for v in room.views:
                cv2.imwrite(str(images / v.name), cv2.cvtColor(v.image, cv2.COLOR_RGB2BGR))
            t = time.perf_counter()
            rec = reconstruct(
                images,
                gt=room.gt_points,
                reference_poses=poses,
                methods=METHODS,
                long_side=None,
                work_dir=Path(tmp) / "room_work",
                device="cpu",
                progress=False,
            )
            report("rendered room through pycolmap SfM, aligned to the known poses", rec, time.perf_counter() - t)
        if "hololens" in cases and HOLOLENS.is_dir():
            ref = load_posed_rgbd(HOLOLENS)
            t = time.perf_counter()
            gt = reference_cloud(ref)
            rec = reconstruct(
                HOLOLENS / "images",
                gt=gt,
                reference_poses={v.name: v.cam_to_world for v in ref.views},
                methods=METHODS,
                long_side=None,
                work_dir=Path(tmp) / "holo_work",
                device="cpu",
                progress=False,
            )
            report(
                f"HoloLens frames (40 x 540x360) through pycolmap SfM, aligned to the sensor poses; reference: "
                f"their depth maps fused ({len(gt)} points)",
                rec,
                time.perf_counter() - t,
            )


if __name__ == "__main__":
    main()
