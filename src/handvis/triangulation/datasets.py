"""Readers for multi-view hand datasets: DexYCB, HO3D v3 (multi-camera), H2O and handvis-multiview.

Every reader yields :class:`MultiViewFrame` objects: one per (frame, hand), with the rig
for that frame (a new one per frame where a camera moves, e.g. H2O's head camera),
ground truth in handvis joint order and world coordinates (metres), and per-view image
paths. On-disk layouts follow the official toolkits (see the triangulation reference,
section 4). Malformed files raise AnnotationError / CalibrationError naming the file and
the field. HO3D's pickles are read with a restricted unpickler (numpy arrays and plain
builtins only), because unpickling arbitrary files runs arbitrary code.
"""
from __future__ import annotations

import io
import json
import pickle
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import numpy as np

from handvis.errors import AnnotationError, CalibrationError
from handvis.joints import NUM_JOINTS, from_mano
from handvis.triangulation.cameras import Camera, CameraRig

__all__ = ["MultiViewFrame", "read_dexycb", "read_ho3d", "read_h2o", "read_multiview", "read_dataset",
           "stack_frames", "safe_load_pickle", "dexycb_rig", "ho3d_rig", "h2o_rig", "DATASETS"]

DATASETS = ("dexycb", "ho3d", "h2o", "multiview")
J = NUM_JOINTS


@dataclass
class MultiViewFrame:
    """One hand in one synchronised multi-view frame. V = len(rig)."""

    dataset: str
    sequence: str
    frame: str
    hand: str                                  # "right" / "left"
    rig: CameraRig
    images: list[str | None]                   # per view
    gt_joints_3d: np.ndarray | None = None     # (J, 3) world
    gt_points_2d: np.ndarray | None = None     # (V, J, 2), NaN where unknown
    gt_visibility: np.ndarray | None = None    # (V, J), NaN where unknown
    meta: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------- file helpers
class _RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that can only build numpy arrays/dtypes/scalars and plain builtin containers."""

    _ALLOWED = {
        ("numpy", "ndarray"), ("numpy", "dtype"),
        ("numpy.core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "scalar"),
        ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
        ("builtins", "set"), ("builtins", "frozenset"), ("builtins", "complex"), ("builtins", "slice"),
        ("builtins", "bytearray"), ("__builtin__", "set"), ("copy_reg", "_reconstructor"),
        ("builtins", "object"), ("__builtin__", "object"),
        ("_codecs", "encode"),  # protocol-2 pickles of bytes: encode(str, "latin1") only makes bytes
    }

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in self._ALLOWED:
            if module == "copy_reg":
                import copyreg
                return copyreg._reconstructor
            if module == "__builtin__":
                module = "builtins"
            return super().find_class(module, name)
        if module == "numpy" and name.endswith("DType") or module == "numpy.dtypes":
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load '{module}.{name}' (only numpy arrays and builtins)")

    def load(self) -> Any:
        obj = super().load()
        # copy_reg._reconstructor may only rebuild plain objects/ndarrays (Python 2 pickles).
        return obj


def safe_load_pickle(path: str | Path) -> Any:
    """Load a pickle that may contain only numpy arrays and builtin values (AnnotationError otherwise)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise AnnotationError(f"cannot read ({exc.strerror})", path=path) from None
    try:
        return _RestrictedUnpickler(io.BytesIO(data), encoding="latin1").load()
    except pickle.UnpicklingError as exc:
        raise AnnotationError(f"unsafe or malformed pickle: {exc}", path=path) from None
    except Exception as exc:  # truncated or corrupt pickles raise many types
        raise AnnotationError(f"malformed pickle ({type(exc).__name__}: {exc})", path=path) from None


def _load_yaml(path: Path, error: type = AnnotationError) -> Any:
    import yaml

    try:
        return yaml.safe_load(path.read_text())
    except OSError as exc:
        raise error(f"cannot read ({exc.strerror})", path=path) from None
    except yaml.YAMLError as exc:
        raise error(f"not valid YAML ({exc})", path=path) from None


def _numbers(path: Path, count: int | None, error: type, fld: str) -> np.ndarray:
    """All whitespace/comma-separated numbers of a text file, checked for count and finiteness."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise error(f"cannot read ({exc.strerror})", path=path, field=fld) from None
    try:
        vals = np.array([float(x) for x in re.split(r"[\s,]+", text.strip()) if x], dtype=np.float64)
    except ValueError as exc:
        raise error(f"not a list of numbers ({exc})", path=path, field=fld) from None
    if count is not None and vals.size != count:
        raise error(f"expected {count} numbers, found {vals.size}", path=path, field=fld)
    if not np.all(np.isfinite(vals)):
        raise error("contains NaN or inf", path=path, field=fld)
    return vals


def _K(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _to_world(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    return X @ T[:3, :3].T + T[:3, 3]


def _field_array(obj: dict, key: str, shape: tuple[int, ...], path: Path) -> np.ndarray:
    if key not in obj:
        raise AnnotationError("missing", path=path, field=key)
    try:
        a = np.asarray(obj[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise AnnotationError("not numeric", path=path, field=key) from None
    if a.shape != shape:
        if a.size == int(np.prod(shape)):
            a = a.reshape(shape)
        else:
            raise AnnotationError(f"expected shape {shape}, got {a.shape}", path=path, field=key)
    return a


# ----------------------------------------------------------------------------- DexYCB
DEXYCB_SERIALS = ("836212060125", "839512060362", "840412060917", "841412060263",
                  "932122060857", "932122060861", "932122061900", "932122062010")


def dexycb_rig(root: str | Path, extrinsics: str, serials: Sequence[str]) -> CameraRig:
    """DexYCB rig: ``calibration/intrinsics/<serial>_640x480.yml`` (color fx fy ppx ppy) and
    ``calibration/extrinsics_<name>/extrinsics.yml`` (camera -> world 3x4 per serial)."""
    root = Path(root)
    ext_path = root / "calibration" / f"extrinsics_{extrinsics}" / "extrinsics.yml"
    ext = _load_yaml(ext_path, CalibrationError)
    if not isinstance(ext, dict) or not isinstance(ext.get("extrinsics"), dict):
        raise CalibrationError("missing mapping", path=ext_path, field="extrinsics")
    cams = []
    for s in serials:
        ipath = root / "calibration" / "intrinsics" / f"{s}_640x480.yml"
        intr = _load_yaml(ipath, CalibrationError)
        color = intr.get("color") if isinstance(intr, dict) else None
        if not isinstance(color, dict):
            raise CalibrationError("missing mapping", path=ipath, field="color")
        try:
            K = _K(*(float(color[k]) for k in ("fx", "fy", "ppx", "ppy")))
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
        meta = _load_yaml(meta_path)
        if not isinstance(meta, dict):
            raise AnnotationError("expected a mapping", path=meta_path)
        for key in ("serials", "num_frames", "extrinsics"):
            if key not in meta:
                raise AnnotationError("missing", path=meta_path, field=key)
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
                except ValueError as exc:
                    raise AnnotationError(f"malformed npz ({exc})", path=lab_path) from None
                j3 = _field_array(lab, "joint_3d", (1, J, 3), lab_path)[0]
                j2 = _field_array(lab, "joint_2d", (1, J, 2), lab_path)[0]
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


# ----------------------------------------------------------------------------- HO3D v3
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
    return _K(vals["fx"], vals["fy"], vals["ppx"], vals["ppy"])


def ho3d_rig(root: str | Path, sequence: str) -> tuple[CameraRig, list[int]]:
    """HO3D multi-camera rig of ``calibration/<SEQ>/calibration``: cam_orders.txt, cam_<i>_intrinsics.txt
    ("fx:..., fy:..., ppx:..., ppy:...") and trans_<i>.txt (4x4 camera i -> reference, OpenCV frame).
    Returns the rig (world = reference camera) and the camera ids (folder = SEQ + str(id))."""
    cdir = Path(root) / "calibration" / sequence / "calibration"
    order_path = cdir / "cam_orders.txt"
    order = [int(x) for x in _numbers(order_path, None, CalibrationError, "cam_orders")]
    if not order:
        raise CalibrationError("empty", path=order_path, field="cam_orders")
    cams = []
    for i, cid in enumerate(order):
        tpath = cdir / f"trans_{i}.txt"
        T = _numbers(tpath, 16, CalibrationError, f"trans_{i}").reshape(4, 4)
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


# ----------------------------------------------------------------------------- H2O
def h2o_rig(seq_dir: str | Path, frame: str, cameras: Sequence[int] = (0, 1, 2, 3, 4)) -> CameraRig:
    """H2O rig of one frame: per camera ``cam_intrinsics.txt`` (fx fy cx cy width height) and
    ``cam_pose/<frame>.txt`` (4x4 camera -> world; cam4, the head camera, moves)."""
    seq_dir = Path(seq_dir)
    cams = []
    for c in cameras:
        cdir = seq_dir / f"cam{c}"
        ipath = cdir / "cam_intrinsics.txt"
        fx, fy, cx, cy, w, h = _numbers(ipath, 6, CalibrationError, "cam_intrinsics")
        ppath = cdir / "cam_pose" / f"{frame}.txt"
        T = _numbers(ppath, 16, CalibrationError, "cam_pose").reshape(4, 4)
        cams.append(Camera.from_camera_to_world(_K(fx, fy, cx, cy), T, name=f"cam{c}", width=int(w),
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
            hp = _numbers(hpath, 128, AnnotationError, "hand_pose")
            images = [str(seq / f"cam{c}" / "rgb" / f"{fr}.png") for c in cameras]
            for side, off in (("left", 0), ("right", 64)):
                if hp[off] < 0.5:
                    continue
                xc = hp[off + 1:off + 64].reshape(J, 3)
                cam = rig[0]
                world = (xc - cam.t) @ cam.R
                yield MultiViewFrame("h2o", str(seq.relative_to(root)), fr, side, rig, images,
                                     gt_joints_3d=world, gt_points_2d=rig.project(world))


# ----------------------------------------------------------------------------- handvis-multiview
def read_multiview(scene: str | Path) -> Iterator[MultiViewFrame]:
    """Frames of a handvis-multiview ``scene.json`` (a folder holding it, or the file itself)."""
    path = Path(scene)
    if path.is_dir():
        path = path / "scene.json"
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise AnnotationError(f"cannot read ({exc.strerror})", path=path) from None
    except json.JSONDecodeError as exc:
        raise AnnotationError(f"not valid JSON ({exc})", path=path) from None
    if not isinstance(data, dict) or data.get("format") != "handvis-multiview":
        raise AnnotationError("not a handvis-multiview file", path=path, field="format")
    if data.get("version") != 1:
        raise AnnotationError(f"unsupported version {data.get('version')!r}", path=path, field="version")
    rig = CameraRig.from_dicts(data.get("cameras"), source=str(path))
    V = len(rig)
    frames = data.get("frames")
    if not isinstance(frames, list):
        raise AnnotationError("must be a list", path=path, field="frames")
    for fi, fr in enumerate(frames):
        for hi, hand in enumerate(fr.get("hands") or []):
            where = f"frames[{fi}].hands[{hi}]"
            views = hand.get("views") or []
            if len(views) != V:
                raise AnnotationError(f"has {len(views)} views but there are {V} cameras", path=path,
                                      field=f"{where}.views")
            j3 = hand.get("joints_3d")
            if j3 is not None:
                j3 = _field_array(hand, "joints_3d", (J, 3), path)
            gt2d = np.full((V, J, 2), np.nan)
            gvis = np.full((V, J), np.nan)
            images = []
            for v, view in enumerate(views):
                img = view.get("image")
                images.append(None if img is None else str(path.parent / img))
                if view.get("keypoints_2d") is not None:
                    try:
                        gt2d[v] = _field_array(view, "keypoints_2d", (J, 2), path)
                    except AnnotationError:
                        raise AnnotationError("expected 21 [u, v] pairs", path=path,
                                              field=f"{where}.views[{v}].keypoints_2d") from None
                if view.get("visibility") is not None:
                    try:
                        gvis[v] = _field_array(view, "visibility", (J,), path)
                    except AnnotationError:
                        raise AnnotationError("expected 21 numbers", path=path,
                                              field=f"{where}.views[{v}].visibility") from None
            if j3 is not None and np.all(np.isnan(gt2d)):
                gt2d = rig.project(j3)
            yield MultiViewFrame("multiview", path.parent.name, str(fr.get("index", fi)),
                                 "right" if hand.get("is_right", True) else "left", rig, images,
                                 gt_joints_3d=j3, gt_points_2d=gt2d,
                                 gt_visibility=None if np.all(np.isnan(gvis)) else gvis)


def read_dataset(name: str, root: str | Path, **kwargs: Any) -> Iterator[MultiViewFrame]:
    """Dispatch to the reader of ``name`` (one of DATASETS)."""
    readers = {"dexycb": read_dexycb, "ho3d": read_ho3d, "h2o": read_h2o, "multiview": read_multiview}
    if name not in readers:
        raise AnnotationError(f"unknown dataset '{name}' (choose from {', '.join(DATASETS)})", field="dataset")
    return readers[name](root, **kwargs)


def stack_frames(frames: Sequence[MultiViewFrame]) -> dict[str, np.ndarray | None]:
    """Stack frames into arrays: P (F, Vmax, 3, 4) per-frame projections, gt_points_2d (F, Vmax, J, 2),
    gt_joints_3d (F, J, 3), gt_visibility (F, Vmax, J). Frames with fewer views are padded with
    copies of their first camera and NaN points (which triangulation ignores)."""
    if not frames:
        raise AnnotationError("no frames to stack", field="frames")
    Vmax = max(len(f.rig) for f in frames)
    F = len(frames)
    P = np.empty((F, Vmax, 3, 4))
    g2 = np.full((F, Vmax, J, 2), np.nan)
    g3 = np.full((F, J, 3), np.nan)
    gv = np.full((F, Vmax, J), np.nan)
    has2 = has3 = hasv = False
    for i, fr in enumerate(frames):
        p = fr.rig.projections()
        P[i, :len(p)] = p
        P[i, len(p):] = p[0]
        if fr.gt_points_2d is not None:
            g2[i, :len(p)] = fr.gt_points_2d
            has2 = True
        if fr.gt_joints_3d is not None:
            g3[i] = fr.gt_joints_3d
            has3 = True
        if fr.gt_visibility is not None:
            gv[i, :len(p)] = fr.gt_visibility
            hasv = True
    return {"P": P, "gt_points_2d": g2 if has2 else None, "gt_joints_3d": g3 if has3 else None,
            "gt_visibility": gv if hasv else None, "num_views": np.array([len(f.rig) for f in frames])}
