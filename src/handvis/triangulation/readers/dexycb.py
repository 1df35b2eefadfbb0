"""DexYCB reader: 8 calibrated cameras, labels per camera (official toolkit layout).

s0 test = subjects 3-10, sequences i % 5 == 4. Malformed files raise AnnotationError /
CalibrationError naming the file and the field.
"""
from __future__ import annotations

import zipfile

import re
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np

from handvis.triangulation.camera import Camera
from handvis.errors import AnnotationError, CalibrationError
from handvis.joints import NUM_JOINTS as J
from handvis.triangulation.rig import CameraRig
from handvis.triangulation.readers._files import field_array, intrinsics, load_yaml
from handvis.triangulation.readers.frame import MultiViewFrame

__all__ = ["dexycb_rig", "read_dexycb"]


def dexycb_rig(root: str | Path, extrinsics: str, serials: Sequence[str]) -> CameraRig:
    """DexYCB rig: ``calibration/intrinsics/<serial>_640x480.yml`` (color fx fy ppx ppy) and
    ``calibration/extrinsics_<name>/extrinsics.yml`` (camera -> world 3x4 per serial)."""
    root = Path(root)
    ext_path = root / "calibration" / f"extrinsics_{extrinsics}" / "extrinsics.yml"
    ext = load_yaml(ext_path, CalibrationError)
    if not isinstance(ext, dict) or not isinstance(ext.get("extrinsics"), dict):
        raise CalibrationError("missing mapping", path=ext_path, field="extrinsics")
    cams = []
    for s in serials:
        ipath = root / "calibration" / "intrinsics" / f"{s}_640x480.yml"
        intr = load_yaml(ipath, CalibrationError)
        color = intr.get("color") if isinstance(intr, dict) else None
        if not isinstance(color, dict):
            raise CalibrationError("missing mapping", path=ipath, field="color")
        try:
            K = intrinsics(*(float(color[k]) for k in ("fx", "fy", "ppx", "ppy")))
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"needs numeric fx, fy, ppx, ppy ({exc})", path=ipath, field="color") from None
        T = ext["extrinsics"].get(s, ext["extrinsics"].get(int(s)) if s.isdigit() else None)
        if T is None:
            raise CalibrationError(f"no entry for serial {s}", path=ext_path, field=f"extrinsics.{s}")
        try:
            T = np.asarray(T, dtype=np.float64).reshape(3, 4)
        except (TypeError, ValueError):
            raise CalibrationError("expected 12 numbers (3x4)", path=ext_path, field=f"extrinsics.{s}") from None
        cams.append(Camera.from_camera_to_world(K, T, name=s, width=640, height=480, source=str(ext_path)))
    return CameraRig(cams)


def _dexycb_sequences(root: Path, split: str, subjects: Iterable[int] | None) -> list[Path]:
    if split not in ("s0_test", "s0_val", "s0_train", "all"):
        raise AnnotationError(f"unknown split '{split}' (s0_test, s0_val, s0_train, all)", field="split")
    if subjects is None:
        subjects = {"s0_test": range(3, 11), "s0_val": range(1, 3)}.get(split, range(1, 11))
    subjects = set(int(s) for s in subjects)
    out = []
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        m = re.search(r"subject-(\d+)$", d.name)
        if not m or int(m.group(1)) not in subjects:
            continue
        seqs = sorted(p for p in d.iterdir() if p.is_dir())
        for i, s in enumerate(seqs):
            keep = {"s0_test": i % 5 == 4, "s0_val": i % 5 == 4, "s0_train": i % 5 != 4}.get(split, True)
            if keep:
                out.append(s)
    return out


def read_dexycb(root: str | Path, *, split: str = "s0_test", subjects: Iterable[int] | None = None,
                frame_step: int = 1) -> Iterator[MultiViewFrame]:
    """DexYCB frames. s0 test = subjects 3-10, sequences i % 5 == 4, all 8 cameras.

    Labels ``<serial>/labels_%06d.npz``: ``joint_3d`` (1,21,3) in that camera's frame (m) and
    ``joint_2d`` (1,21,2) px, all -1 without a hand (-> NaN in that view).
    """
    root = Path(root)
    if not root.is_dir():
        raise AnnotationError("DexYCB root is not a folder", path=root)
    for seq in _dexycb_sequences(root, split, subjects):
        meta_path = seq / "meta.yml"
        meta = load_yaml(meta_path)
        if not isinstance(meta, dict):
            raise AnnotationError("expected a mapping", path=meta_path)
        for key in ("serials", "num_frames", "extrinsics"):
            if key not in meta:
                raise AnnotationError("missing", path=meta_path, field=key)
        if not isinstance(meta["serials"], list) or not meta["serials"]:
            raise AnnotationError(f"must be a list of camera serials, got {meta['serials']!r}", path=meta_path,
                                  field="serials")
        serials = [str(s) for s in meta["serials"]]
        rig = dexycb_rig(root, str(meta["extrinsics"]), serials)
        side = (meta.get("mano_sides") or ["right"])[0]
        try:
            n = int(meta["num_frames"])
        except (TypeError, ValueError):
            raise AnnotationError("not an integer", path=meta_path, field="num_frames") from None
        for f in range(0, n, max(1, int(frame_step))):
            gt2d = np.full((len(serials), J, 2), np.nan)
            world = None
            images = []
            for v, s in enumerate(serials):
                lab_path = seq / s / f"labels_{f:06d}.npz"
                images.append(str(seq / s / f"color_{f:06d}.jpg"))
                try:
                    with np.load(lab_path, allow_pickle=False) as lab:
                        lab = dict(lab)
                except OSError as exc:
                    raise AnnotationError(f"cannot read labels ({exc})", path=lab_path) from None
                except (ValueError, EOFError, zipfile.BadZipFile) as exc:
                    raise AnnotationError(f"malformed npz ({exc})", path=lab_path) from None
                j3 = field_array(lab, "joint_3d", (1, J, 3), lab_path)[0]
                j2 = field_array(lab, "joint_2d", (1, J, 2), lab_path)[0]
                if np.all(j2 == -1) or not np.all(np.isfinite(j2)):
                    continue
                gt2d[v] = j2
                if world is None and not np.all(j3 == -1) and np.all(np.isfinite(j3)):
                    cam = rig[v]
                    world = (j3 - cam.t) @ cam.R  # camera -> world: R^T (x - t)
            if world is None and np.all(np.isnan(gt2d)):
                continue
            yield MultiViewFrame("dexycb", str(seq.relative_to(root)), f"{f:06d}", str(side), rig, images,
                                 gt_joints_3d=world, gt_points_2d=gt2d)
