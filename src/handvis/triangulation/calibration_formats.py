"""Calibration file formats -> lists of :class:`handvis.triangulation.camera.Camera` (one implementation each).

Qualisys ``.qca.txt``, Pose2Sim / aniposelib TOML, caliscope's ``camera_array.toml``, OpenCV YAML / JSON,
in handvis's convention
(world-to-camera ``x_cam = R X + t``, OpenCV k1 k2 p1 p2 k3 distortion, units of the file).
This module knows nothing of rigs: :mod:`handvis.triangulation.calibration` (``load_calibration``)
and the ``CameraRig.from_*`` constructors wrap these lists.

Qualisys facts (the ``pose2sim-demo`` calibration is one): each ``camera`` element has
``transform`` = camera centre (x, y, z, mm) and rotation r11..r33 *camera-to-world* (the nine
numbers fill the matrix column by column), with the camera looking along its -z axis (so y and
z are flipped to get OpenCV's camera frame);
``intrinsic`` holds focal lengths, principal point and distortion in 1/64 pixel units
(distortion terms are plain numbers); the principal point is on the full sensor, so the
``fov_video`` left/top offsets are subtracted for video pixels.
"""
from __future__ import annotations

import json
import re
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any, Callable

import numpy as np

from handvis._check import check_array
from handvis._compat import tomllib
from handvis.triangulation.camera import Camera
from handvis.errors import CalibrationError
from handvis.geometry import rodrigues

__all__ = ["load_file", "qualisys_cameras", "toml_cameras", "caliscope_cameras", "opencv_cameras"]

# Qualisys looks along -z with y up; OpenCV looks along +z with y down: flip the camera's y and z.
_QUALISYS_TO_OPENCV = np.diag([1.0, -1.0, -1.0])

_PARSERS: dict[str, tuple[Callable[[bytes], Any], tuple[type[Exception], ...], str]] = {
    "toml": (lambda b: tomllib.loads(b.decode()), (tomllib.TOMLDecodeError, UnicodeDecodeError), "TOML"),
    "json": (json.loads, (json.JSONDecodeError, UnicodeDecodeError), "JSON"),
    "xml": (ET.fromstring, (ET.ParseError,), "Qualisys XML"),
}


def load_file(path: str | Path, kind: str) -> Any:
    """Parsed content of a ``kind`` ("toml", "json", "xml") file; CalibrationError naming the file."""
    parse, errors, what = _PARSERS[kind]
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise CalibrationError(f"cannot read ({exc.strerror})", path=path) from None
    try:
        return parse(raw)
    except errors as exc:
        raise CalibrationError(f"not valid {what} ({exc})", path=path) from None


def _rotation(value: Any, name: str, path: Path, fld: str) -> np.ndarray:
    """(3, 3) rotation from a Rodrigues 3-vector or a 3x3 matrix (9 numbers in any shape)."""
    rot = check_array(value, None, field=fld, path=path, error=CalibrationError, where=f"camera '{name}'",
                      finite=True)
    if rot.size == 3:
        return rodrigues(rot.ravel())
    if rot.size == 9:
        return rot.reshape(3, 3)
    raise CalibrationError(f"camera '{name}': rotation must be a 3x3 matrix or a Rodrigues 3-vector, "
                           f"got {rot.size} numbers", path=path, field=fld)


def _float(elem: ET.Element, key: str, path: Path, where: str) -> float:
    value = elem.get(key)
    if value is None:
        raise CalibrationError(f"{where} has no '{key}'", path=path, field=f"{where}.{key}")
    try:
        out = float(value)
    except ValueError:
        raise CalibrationError(f"{where}: '{key}' is not a number ({value!r})", path=path,
                               field=f"{where}.{key}") from None
    if not np.isfinite(out):
        raise CalibrationError(f"{where}: '{key}' is not finite", path=path, field=f"{where}.{key}")
    return out


def qualisys_cameras(path: str | Path) -> list[Camera]:
    """Cameras of a Qualisys ``.qca.txt`` calibration (XML), in file order, units mm."""
    path = Path(path)
    root = load_file(path, "xml")
    cams = []
    for i, cam in enumerate(root.iter("camera")):
        if cam.get("active", "1") == "0":
            continue
        name = cam.get("serial") or f"camera{i}"
        where = f"camera[{i}]"
        tr, intr, fov = cam.find("transform"), cam.find("intrinsic"), cam.find("fov_video")
        for elem, tag in ((tr, "transform"), (intr, "intrinsic"), (fov, "fov_video")):
            if elem is None:
                raise CalibrationError(f"camera '{name}' has no <{tag}>", path=path, field=f"{where}.{tag}")
        centre = np.array([_float(tr, k, path, f"{where}.transform") for k in ("x", "y", "z")])
        r = np.array([[_float(tr, f"r{a}{b}", path, f"{where}.transform") for b in (1, 2, 3)] for a in (1, 2, 3)])
        # r_ij fill the camera-to-world rotation column by column (checked on pose2sim-demo: read
        # row by row, the four optical axes meet 8 m away from the rig and behind the cameras)
        r_c2w = r.T @ _QUALISYS_TO_OPENCV
        R = r_c2w.T
        t = -R @ centre
        left, top = _float(fov, "left", path, f"{where}.fov_video"), _float(fov, "top", path, f"{where}.fov_video")
        width = int(round(_float(fov, "right", path, f"{where}.fov_video") - left + 1))
        height = int(round(_float(fov, "bottom", path, f"{where}.fov_video") - top + 1))
        g = lambda k: _float(intr, k, path, f"{where}.intrinsic")  # noqa: E731
        K = np.array([[g("focalLengthU") / 64.0, g("skew") / 64.0 if intr.get("skew") else 0.0,
                       g("centerPointU") / 64.0 - left],
                      [0.0, g("focalLengthV") / 64.0, g("centerPointV") / 64.0 - top],
                      [0.0, 0.0, 1.0]])
        dist = [g("radialDistortion1"), g("radialDistortion2"), g("tangentalDistortion1"),
                g("tangentalDistortion2"), g("radialDistortion3") if intr.get("radialDistortion3") else 0.0]
        cams.append(Camera(K=K, R=R, t=t, dist=dist, width=width, height=height, name=name, source=str(path)))
    if not cams:
        raise CalibrationError("no active <camera> elements found", path=path, field="cameras")
    return cams


_TOML_FIELDS = ("matrix", "rotation", "translation")


def _is_camera_table(key: str, value: Any) -> bool:
    # aniposelib names its tables cam_*; Pose2Sim uses any name. A table holding a camera field
    # is a camera, so one missing its 'matrix' is an error rather than silently dropped.
    return isinstance(value, dict) and (key.startswith("cam_") or any(f in value for f in _TOML_FIELDS))


def toml_cameras(path: str | Path) -> list[Camera]:
    """Cameras of a Pose2Sim, aniposelib or caliscope calibration TOML.

    caliscope (``camera_array.toml``) nests its cameras under ``[cameras.<cam_id>]``: see
    :func:`caliscope_cameras`.

    Camera tables: those named ``cam_*`` and those with a ``matrix``, ``rotation`` or
    ``translation`` (``name``, ``size`` [w, h], ``matrix``, ``distortions`` (4 or 5 OpenCV
    terms), ``rotation`` Rodrigues (or 3x3), ``translation``); each needs the three. When all
    are named ``cam_*`` (aniposelib) the order is aniposelib's (``CameraGroup.load`` sorts the
    names as strings: cam_0, cam_1, cam_10, cam_2, ...), so 2D arrays made for aniposelib line
    up view by view; otherwise (Pose2Sim) the file's order. ``fisheye = true`` is refused.
    """
    path = Path(path)
    data = load_file(path, "toml")
    if isinstance(data.get("cameras"), dict) and not _is_camera_table("cameras", data["cameras"]):
        return caliscope_cameras(path, data)
    keys = [k for k, v in data.items() if _is_camera_table(k, v)]
    if keys and all(k.startswith("cam_") for k in keys):
        keys = sorted(keys)
    cams = []
    for key in keys:
        entry = data[key]
        name = str(entry.get("name", key))
        # caliscope's older config.toml keeps its cameras as [cam_<port>] tables, with caliscope's
        # own 'ignore' and 'rotation_count': they mean what they mean in camera_array.toml
        if entry.get("ignore") is True:
            continue
        _refuse_rotated(entry, name, path, key)
        for fld in _TOML_FIELDS:
            if fld not in entry:
                raise CalibrationError(f"camera '{name}' has no '{fld}'", path=path, field=f"{key}.{fld}")
        if entry.get("fisheye"):
            raise CalibrationError(f"camera '{name}' is a fisheye camera, which handvis does not model", path=path,
                                   field=f"{key}.fisheye")
        where = f"camera '{name}'"
        K = check_array(entry["matrix"], (3, 3), field=f"{key}.matrix", path=path, error=CalibrationError,
                        where=where, finite=True)
        t = check_array(entry["translation"], (3,), field=f"{key}.translation", path=path, error=CalibrationError,
                        where=where, finite=True, reshape=True)
        size = entry.get("size") or (None, None)
        cams.append(Camera(K=K, R=_rotation(entry["rotation"], name, path, f"{key}.rotation"), t=t,
                           dist=entry.get("distortions"), width=size[0], height=size[1], name=name,
                           source=str(path)))
    if not cams:
        raise CalibrationError("no camera tables ([cam_*] or tables with a 'matrix') found, or all are ignored",
                               path=path)
    return cams


def _refuse_rotated(entry: dict, name: str, path: Path, where: str) -> None:
    """caliscope's ``rotation_count``: a camera calibrated on frames turned by 90 degree steps."""
    if entry.get("rotation_count", 0) not in (0, None):
        raise CalibrationError(f"camera '{name}' is calibrated on frames rotated {90 * int(entry['rotation_count'])}"
                               " degrees, which handvis does not undo", path=path, field=f"{where}.rotation_count")


def caliscope_cameras(path: str | Path, data: dict | None = None) -> list[Camera]:
    """Cameras of caliscope's ``camera_array.toml``, ordered by ``cam_id`` and named ``cam_<id>``.

    caliscope (github mprib/caliscope) writes one ``[cameras.<cam_id>]`` table per camera:
    ``cam_id``, ``size`` [w, h], ``matrix`` (K), ``distortions`` (OpenCV k1 k2 p1 p2 k3),
    ``rotation`` (3x3, or a Rodrigues vector in older files) and ``translation`` (metres),
    world-to-camera like handvis, and ``ignore`` (true: left out of the calibration, so skipped
    here). Its videos are ``cam_<id>.mp4``, hence the names. A camera with intrinsics only
    (caliscope before its extrinsic step) has no rotation / translation and is refused, naming them;
    so is ``rotation_count`` other than 0 (caliscope rotates such a camera's frames by 90 degree
    steps before calibrating; handvis reads the videos unrotated).
    """
    path = Path(path)
    data = load_file(path, "toml") if data is None else data
    tables = data["cameras"]
    cams = []
    for key, entry in tables.items():
        where = f"cameras.{key}"
        if not isinstance(entry, dict):
            raise CalibrationError(f"'{where}' is not a table", path=path, field=where)
        if entry.get("ignore"):
            continue
        cam_id = entry.get("cam_id", key)
        name = f"cam_{cam_id}"
        for fld in ("matrix", "rotation", "translation"):
            if entry.get(fld) is None:
                hint = " (extrinsics missing: run caliscope's extrinsic calibration first)" if fld != "matrix" else ""
                raise CalibrationError(f"camera '{name}' has no '{fld}'{hint}", path=path, field=f"{where}.{fld}")
        _refuse_rotated(entry, name, path, where)
        K = check_array(entry["matrix"], (3, 3), field=f"{where}.matrix", path=path, error=CalibrationError,
                        where=f"camera '{name}'", finite=True)
        t = check_array(entry["translation"], (3,), field=f"{where}.translation", path=path, error=CalibrationError,
                        where=f"camera '{name}'", finite=True, reshape=True)
        size = entry.get("size") or (None, None)
        if len(size) != 2:
            raise CalibrationError(f"camera '{name}': size must be [width, height], got {size!r}", path=path,
                                   field=f"{where}.size")
        cams.append((_sort_key(cam_id), Camera(K=K, R=_rotation(entry["rotation"], name, path, f"{where}.rotation"),
                                               t=t, dist=entry.get("distortions"), width=size[0], height=size[1],
                                               name=name, source=str(path))))
    if not cams:
        raise CalibrationError("no camera under [cameras] that is not ignored", path=path, field="cameras")
    return [cam for _, cam in sorted(cams, key=lambda kc: kc[0])]


def _sort_key(cam_id: Any) -> tuple:
    """cam_id 2 before 10 (numbers as numbers), names after numbers."""
    try:
        return (0, int(cam_id), "")
    except (TypeError, ValueError):
        return (1, 0, str(cam_id))


_DIST_KEYS = ("dist", "distortions", "distortion_coefficients", "D", "distCoef")
_LOOKS_LIKE_DISTORTION = re.compile(r"^dist(?!ance)|distort", re.IGNORECASE)   # dist_coeffs, lens_distortion


def _camera_from_entry(e: dict, name: str, path: Path, where: str) -> Camera:
    """One camera from {K|matrix, dist|distortions|distCoef, R|rvec|rotation, t|tvec|translation,
    width + height | size | resolution}."""
    def pick(*names: str) -> Any:
        for n in names:
            if n in e and e[n] is not None:
                return e[n]
        return None

    K = pick("K", "matrix", "camera_matrix")
    if K is None:
        raise CalibrationError(f"camera '{name}' has no 'K'", path=path, field=f"{where}.K")
    rot = pick("R", "rotation", "rvec")
    if rot is None:
        raise CalibrationError(f"camera '{name}' has no 'R' or 'rvec'", path=path, field=f"{where}.R")
    t = pick("t", "T", "translation", "tvec")
    if t is None:
        raise CalibrationError(f"camera '{name}' has no 't'", path=path, field=f"{where}.t")
    R = _rotation(rot, name, path, f"{where}.R")
    size = pick("size", "image_size", "resolution")            # resolution: CMU Panoptic's [w, h]
    width, height = (size[0], size[1]) if size is not None else (pick("width"), pick("height"))
    K = check_array(K, (3, 3), field=f"{where}.K", path=path, error=CalibrationError, where=f"camera '{name}'",
                    reshape=True)
    t = check_array(t, (3,), field=f"{where}.t", path=path, error=CalibrationError, where=f"camera '{name}'",
                    reshape=True)
    dist = pick(*_DIST_KEYS)
    unknown = [k for k in e if _LOOKS_LIKE_DISTORTION.search(str(k)) and k not in _DIST_KEYS and e[k] is not None]
    if dist is None and unknown:   # a lens model under another name must not be dropped silently
        raise CalibrationError(f"camera '{name}': distortion field {unknown[0]!r} is not one handvis reads "
                               f"(expected one of {', '.join(_DIST_KEYS)}, OpenCV order k1 k2 p1 p2 [k3])",
                               path=path, field=f"{where}.{unknown[0]}")
    return Camera(K=K, R=R, t=t, dist=dist, width=width, height=height,
                  name=name, source=str(path))


def opencv_cameras(path: str | Path) -> list[Camera]:
    """Cameras of OpenCV-style YAML (``cv2.FileStorage``) or JSON.

    JSON: ``{"cameras": [{"name", "K", "dist", "R" or "rvec", "t", "width", "height"}, ...]}``
    (CMU Panoptic's ``distCoef`` and ``resolution`` too) or ``{name: {...}, ...}``. YAML:
    EasyMocap-style ``names`` plus ``K_<name>``, ``dist_<name>`` (or ``D_<name>``), ``R_<name>``
    (Rodrigues) or ``Rot_<name>`` (3x3), ``T_<name>``, in one file or in EasyMocap's
    ``intri.yml`` + ``extri.yml`` pair (either given, the other read from beside it), or one camera
    as ``K``/``camera_matrix``, ``dist``, ``R``/``rvec``, ``t``/``tvec``.
    """
    path = Path(path)
    if path.suffix.lower() == ".json":
        data = load_file(path, "json")
        if isinstance(data, dict) and isinstance(data.get("cameras"), list):
            entries = [(_json_camera_name(e, i), e, f"cameras[{i}]") for i, e in enumerate(data["cameras"])
                       if isinstance(e, dict)]
        elif isinstance(data, dict):
            entries = [(str(k), v, k) for k, v in data.items() if isinstance(v, dict)]
        else:
            raise CalibrationError("expected an object with 'cameras' or one object per camera", path=path)
        if not entries:
            raise CalibrationError("no cameras found", path=path, field="cameras")
        return [_camera_from_entry(e, n, path, w) for n, e, w in entries]
    return _read_opencv_yaml(path)


def _json_camera_name(entry: dict, i: int) -> str:
    """A JSON camera's name. CMU Panoptic's calibration names cameras "00_03" with a ``type``
    ("hd", "vga"), and its videos are ``hd_00_03.mp4`` / ``vga_01_01.mp4``: those are named so."""
    name = str(entry.get("name", f"cam{i}"))
    kind = entry.get("type")
    if kind in ("hd", "vga") and "panel" in entry and not name.startswith(f"{kind}_"):
        return f"{kind}_{name}"
    return name


# EasyMocap writes a rig as two OpenCV YAML files side by side: intri.yml (K_<name>, dist_<name>) and
# extri.yml (R_<name> Rodrigues, Rot_<name> 3x3, T_<name>); either may be given.
_EASYMOCAP_PAIR = {"intri": "extri", "extri": "intri"}


def _open_yaml(path: Path):
    """(cv2.FileStorage, mat(key) -> array or None) of an OpenCV YAML file."""
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    if not fs.isOpened():
        raise CalibrationError("cannot open as an OpenCV YAML file", path=path)

    def mat(key: str):
        node = fs.getNode(key)
        if node.empty():
            return None
        try:
            m = node.mat()
        except cv2.error:   # e.g. "rows: 3, cols: 3" with 5 numbers in "data"
            rows, cols, data = node.getNode("rows"), node.getNode("cols"), node.getNode("data")
            got = data.size() if not data.empty() else 0
            shape = f"{int(rows.real())}x{int(cols.real())}" if not rows.empty() and not cols.empty() else "?"
            raise CalibrationError(f"the matrix is declared {shape} but its 'data' holds {got} numbers",
                                   path=path, field=key) from None
        if m is None and node.isSeq():
            m = np.array([node.at(i).real() for i in range(node.size())])
        return m

    return fs, mat


def _easymocap_partner(path: Path) -> Path | None:
    """extri.yml beside intri.yml (and the other way round), if it is there."""
    stem = path.stem.lower()
    if stem not in _EASYMOCAP_PAIR:
        return None
    for suffix in (path.suffix, ".yml", ".yaml"):
        other = path.with_name(_EASYMOCAP_PAIR[stem] + suffix)
        if other.is_file():
            return other
    return None


def _read_opencv_yaml(path: Path) -> list[Camera]:
    fs, mat = _open_yaml(path)
    partner = None
    try:
        names_node = fs.getNode("names")
        if not names_node.empty():
            names = [names_node.at(i).string() for i in range(names_node.size())]
            sources = [(path, mat)]
            other = _easymocap_partner(path)
            if other is not None:
                partner = _open_yaml(other)
                sources.append((other, partner[1]))

            def first(*keys: str):
                for _, get in sources:
                    for key in keys:
                        m = get(key)
                        if m is not None:
                            return m
                return None

            cams = []
            for n in names:
                e = {"K": first(f"K_{n}"), "dist": first(f"dist_{n}", f"D_{n}"),
                     "R": first(f"Rot_{n}", f"R_{n}"), "t": first(f"T_{n}")}
                if path.stem.lower() in _EASYMOCAP_PAIR and other is None and (e["K"] is None or e["R"] is None):
                    wanted = _EASYMOCAP_PAIR[path.stem.lower()]
                    raise CalibrationError(f"camera '{n}' has no {'K' if e['K'] is None else 'R / T'}: EasyMocap keeps "
                                           f"them in {wanted}.yml beside {path.name}, which is not there",
                                           path=path, field=f"{'K' if e['K'] is None else 'R'}_{n}")
                cams.append(_camera_from_entry(e, n, path, n))
            return cams
        e = {k: mat(k) for k in ("K", "camera_matrix", "dist", "distortion_coefficients", "D", "R", "rvec", "t",
                                 "T", "tvec")}
        w, h = fs.getNode("image_width"), fs.getNode("image_height")
        e["width"] = None if w.empty() else int(w.real())
        e["height"] = None if h.empty() else int(h.real())
        return [_camera_from_entry(e, path.stem, path, "root")]
    finally:
        fs.release()
        if partner is not None:
            partner[0].release()
