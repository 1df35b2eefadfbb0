"""H2O reader: five cameras per frame (cam4, the head camera, moves), hand poses per camera.

Malformed files raise AnnotationError / CalibrationError naming the file and the field.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator, Sequence

from handvis.triangulation.camera import Camera
from handvis.errors import AnnotationError, CalibrationError
from handvis.joints import NUM_JOINTS as J
from handvis.triangulation.rig import CameraRig
from handvis.triangulation.readers._files import intrinsics, numbers
from handvis.triangulation.readers.frame import MultiViewFrame

__all__ = ["h2o_rig", "read_h2o"]


def h2o_rig(seq_dir: str | Path, frame: str, cameras: Sequence[int] = (0, 1, 2, 3, 4)) -> CameraRig:
    """H2O rig of one frame: per camera ``cam_intrinsics.txt`` (fx fy cx cy width height) and
    ``cam_pose/<frame>.txt`` (4x4 camera -> world; cam4, the head camera, moves)."""
    seq_dir = Path(seq_dir)
    cams = []
    for c in cameras:
        cdir = seq_dir / f"cam{c}"
        ipath = cdir / "cam_intrinsics.txt"
        fx, fy, cx, cy, w, h = numbers(ipath, 6, CalibrationError, "cam_intrinsics")
        ppath = cdir / "cam_pose" / f"{frame}.txt"
        T = numbers(ppath, 16, CalibrationError, "cam_pose").reshape(4, 4)
        cams.append(Camera.from_camera_to_world(intrinsics(fx, fy, cx, cy), T, name=f"cam{c}", width=int(w),
                                                height=int(h), source=str(ppath)))
    return CameraRig(cams)


def read_h2o(root: str | Path, *, subject: str = "subject4", cameras: Sequence[int] = (0, 1, 2, 3, 4),
             frame_step: int = 1) -> Iterator[MultiViewFrame]:
    """H2O frames of ``subjectK/<scene>/<n>/cam{0..4}`` (test split = subject4), one per valid hand.

    ``hand_pose/<frame>.txt`` = 128 numbers [valid_L, 21x3 L, valid_R, 21x3 R] in that camera's
    frame (m); world = cam_pose @ hand_pose (taken from the first listed camera).
    """
    root = Path(root)
    sdir = root / subject
    if not sdir.is_dir():
        raise AnnotationError(f"no folder '{subject}'", path=root)
    seqs = sorted(p.parent for p in sdir.glob(f"*/*/cam{cameras[0]}") if p.is_dir())
    for seq in seqs:
        ref = seq / f"cam{cameras[0]}"
        frames = sorted(p.stem for p in (ref / "hand_pose").glob("*.txt"))
        for fr in frames[::max(1, int(frame_step))]:
            rig = h2o_rig(seq, fr, cameras)
            hpath = ref / "hand_pose" / f"{fr}.txt"
            hp = numbers(hpath, 128, AnnotationError, "hand_pose")
            images = [str(seq / f"cam{c}" / "rgb" / f"{fr}.png") for c in cameras]
            for side, off in (("left", 0), ("right", 64)):
                if hp[off] < 0.5:
                    continue
                xc = hp[off + 1:off + 64].reshape(J, 3)
                cam = rig[0]
                world = (xc - cam.t) @ cam.R
                yield MultiViewFrame("h2o", str(seq.relative_to(root)), fr, side, rig, images,
                                     gt_joints_3d=world, gt_points_2d=rig.project(world))
