"""HO3D v3 multi-camera reader (calibration/<SEQ>/calibration, meta pickles read safely).

HO3D's meta files are pickles: they are read with :func:`safe_load_pickle` (numpy arrays and
builtins only). Malformed files raise AnnotationError / CalibrationError naming the file and the field.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from handvis.triangulation.camera import Camera
from handvis.errors import AnnotationError, CalibrationError
from handvis.joints import NUM_JOINTS as J
from handvis.joints import from_mano
from handvis.triangulation.rig import CameraRig
from handvis.triangulation.readers._files import intrinsics, numbers
from handvis.triangulation.readers.frame import MultiViewFrame
from handvis.triangulation.readers.safe_pickle import safe_load_pickle

__all__ = ["HO3D_MULTIVIEW_TEST", "ho3d_rig", "read_ho3d"]

HO3D_MULTIVIEW_TEST = ("AP1", "MPM1", "SB1")


def _ho3d_intrinsics(path: Path) -> np.ndarray:
    try:
        text = path.read_text()
    except OSError as exc:
        raise CalibrationError(f"cannot read ({exc.strerror})", path=path) from None
    vals = {}
    for part in re.split(r"[,\n]", text):
        if ":" in part:
            k, v = part.split(":", 1)
            try:
                vals[k.strip()] = float(v)
            except ValueError:
                raise CalibrationError(f"not a number: {v.strip()!r}", path=path, field=k.strip()) from None
    for k in ("fx", "fy", "ppx", "ppy"):
        if k not in vals or not np.isfinite(vals[k]):
            raise CalibrationError("missing or non-finite", path=path, field=k)
    return intrinsics(vals["fx"], vals["fy"], vals["ppx"], vals["ppy"])


def ho3d_rig(root: str | Path, sequence: str) -> tuple[CameraRig, list[int]]:
    """HO3D multi-camera rig of ``calibration/<SEQ>/calibration``: cam_orders.txt, cam_<i>_intrinsics.txt
    ("fx:..., fy:..., ppx:..., ppy:...") and trans_<i>.txt (4x4 camera i -> reference, OpenCV frame).
    Returns the rig (world = reference camera) and the camera ids (folder = SEQ + str(id))."""
    cdir = Path(root) / "calibration" / sequence / "calibration"
    order_path = cdir / "cam_orders.txt"
    order = [int(x) for x in numbers(order_path, None, CalibrationError, "cam_orders")]
    if not order:
        raise CalibrationError("empty", path=order_path, field="cam_orders")
    cams = []
    for i, cid in enumerate(order):
        tpath = cdir / f"trans_{i}.txt"
        T = numbers(tpath, 16, CalibrationError, f"trans_{i}").reshape(4, 4)
        K = _ho3d_intrinsics(cdir / f"cam_{i}_intrinsics.txt")
        cams.append(Camera.from_camera_to_world(K, T, name=f"{sequence}{cid}", width=640, height=480,
                                                source=str(tpath)))
    return CameraRig(cams), order


_GL_TO_CV = np.array([1.0, -1.0, -1.0])


def read_ho3d(root: str | Path, *, sequences: Sequence[str] = HO3D_MULTIVIEW_TEST,
              subsets: Sequence[str] = ("evaluation", "train"), frame_step: int = 1) -> Iterator[MultiViewFrame]:
    """HO3D v3 multi-camera sequences (default: the evaluation ones AP1, MPM1 (5 views), SB1 (2)).

    ``<subset>/<SEQ><id>/meta/<fid>.pkl`` holds ``handJoints3D`` in OpenGL coordinates of that
    camera and MANO order; converted to OpenCV, to the reference frame with trans_<i>, and to
    handvis order. Evaluation metas with only the root joint give no 3D GT.
    """
    root = Path(root)
    for seq in sequences:
        rig, order = ho3d_rig(root, seq)
        dirs = []
        for cid in order:
            cands = [root / s / f"{seq}{cid}" for s in subsets if (root / s / f"{seq}{cid}").is_dir()]
            if not cands:
                raise AnnotationError(f"no folder {seq}{cid} under {list(subsets)}", path=root)
            dirs.append(cands[0])
        fids = None
        for d in dirs:
            stems = {p.stem for p in (d / "meta").glob("*.pkl")}
            fids = stems if fids is None else fids & stems
        for fid in sorted(fids or [])[::max(1, int(frame_step))]:
            world = None
            images = []
            for i, d in enumerate(dirs):
                img = d / "rgb" / f"{fid}.jpg"
                images.append(str(img if img.exists() or not (d / "rgb" / f"{fid}.png").exists()
                                  else d / "rgb" / f"{fid}.png"))
                if world is not None:
                    continue
                mpath = d / "meta" / f"{fid}.pkl"
                meta = safe_load_pickle(mpath)
                if not isinstance(meta, dict):
                    raise AnnotationError("expected a dict", path=mpath)
                hj = meta.get("handJoints3D")
                if hj is None:
                    continue
                try:
                    hj = np.asarray(hj, dtype=np.float64)
                except (TypeError, ValueError):
                    raise AnnotationError("not numeric", path=mpath, field="handJoints3D") from None
                if hj.shape == (3,) or hj.size == 3:
                    continue  # evaluation meta: root joint only
                if hj.shape != (J, 3):
                    raise AnnotationError(f"expected shape (21, 3), got {hj.shape}", path=mpath,
                                          field="handJoints3D")
                cam = rig[i]
                x_cv = from_mano(hj * _GL_TO_CV)
                world = (x_cv - cam.t) @ cam.R
            gt2d = rig.project(world) if world is not None else None
            yield MultiViewFrame("ho3d", seq, fid, "right", rig, images, gt_joints_3d=world, gt_points_2d=gt2d)
