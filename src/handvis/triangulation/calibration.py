"""Calibration readers returning a :class:`~handvis.triangulation.rig.CameraRig`.

``load_calibration(path)`` picks the reader from the file name: Qualisys ``.qca.txt``,
Pose2Sim / aniposelib TOML, OpenCV YAML / JSON. The formats themselves are parsed in
:mod:`handvis.triangulation.calibration_formats` (one implementation each, shared with
``CameraRig.from_aniposelib_toml``); the rig is in handvis's convention (world-to-camera
``x_cam = R X + t``, OpenCV k1 k2 p1 p2 k3 distortion, units of the file).
"""
from __future__ import annotations

from pathlib import Path

from handvis.errors import CalibrationError
from handvis.triangulation.calibration_formats import opencv_cameras, qualisys_cameras, toml_cameras
from handvis.triangulation.rig import CameraRig

__all__ = ["load_calibration", "read_qualisys", "read_toml", "read_opencv"]


def load_calibration(path: str | Path) -> CameraRig:
    """Rig from a calibration file; the format is chosen by the file name.

    ``.qca.txt`` / ``.qca`` / ``.xml``: Qualisys; ``.toml``: Pose2Sim, aniposelib or caliscope;
    ``.yml`` / ``.yaml`` / ``.json``: OpenCV-style, EasyMocap's intri.yml + extri.yml, CMU Panoptic's
    calibration JSON (see :func:`read_opencv`).
    """
    path = Path(path)
    if not path.is_file():
        raise CalibrationError("calibration file not found", path=path)
    name = path.name.lower()
    if name.endswith((".qca.txt", ".qca", ".xml")):
        return read_qualisys(path)
    if name.endswith(".toml"):
        return read_toml(path)
    if name.endswith((".yml", ".yaml", ".json")):
        return read_opencv(path)
    raise CalibrationError("unknown calibration format (expected .qca.txt, .toml, .yml/.yaml or .json)", path=path)


def read_qualisys(path: str | Path) -> CameraRig:
    """Rig from a Qualisys ``.qca.txt`` calibration (XML), cameras in file order, units mm."""
    return CameraRig(qualisys_cameras(path))


def read_toml(path: str | Path) -> CameraRig:
    """Rig from a Pose2Sim or aniposelib calibration TOML (see :func:`calibration_formats.toml_cameras`)."""
    return CameraRig(toml_cameras(path))


def read_opencv(path: str | Path) -> CameraRig:
    """Rig from OpenCV-style YAML (``cv2.FileStorage``) or JSON (see :func:`calibration_formats.opencv_cameras`)."""
    return CameraRig(opencv_cameras(path))
