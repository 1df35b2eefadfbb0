"""Visibility on real data: labelled real hands and real 4-camera footage, one table per data set.

    python benchmarks/real_hands.py [--models lite,synth] [--shared ../shared/data] [--cache .cache/real_hands]
                                    [--frames N] [--threads 1] [--per-hand]
    # other real data: labelled hands in the same JSON-lines format, a calibrated multi-view recording
    python benchmarks/real_hands.py --labelled my/hands.jsonl --footage my/rig --calibration my/rig/calib.toml \
                                    --offsets 0,2,0

Rows: each model given; the ray-cast geometry alone (1 - ``occlusion_geometry.hidden_score``
on the landmark network's 3D joints, nothing learned); the landmark network's instability
(how far each joint's 2D landmark moves when the crop box is jittered: the "uncertainty"
signal, label-free, 8 forwards per hand); and two baselines that carry no
per-joint information: a constant ("all visible") and MediaPipe's per-hand score (its hand
flag on the crop, the same for every joint of a hand).  With ``--prior-from DIR`` (a HInt-layout
folder: ``handvis synth``'s renders or HInt itself) one more row scores every hand with that
data's per-joint visible rate: which joint it is, and nothing of the image.

1. ``real-hands/hands.jsonl`` (labelled COCO-WholeBody hands) or ``--labelled FILE`` (e.g.
   ``real-hands/readable.jsonl``): mAP, within-hand ROC-AUC (mean over hands whose labelled
   joints have both classes; their number is printed), pooled ROC-AUC, the AP of the occluded
   class, F1 at 0.5, F1 of calling everything visible, and the expected calibration error (10
   bins), with a reliability diagram per row in ``--plots``.  A hand whose record has
   ``keypoints_from`` is read at the file's ``keypoints`` (the path of ``handvis predict`` and the
   MediaPipe add-on; readable.jsonl's are predict's, frozen, and its labels judge those points);
   other hands at the model's own landmarks.  hands.jsonl's hands are few and tiny (11-28 px):
   the figures check a model, they cannot select one.

2. ``pose2sim-demo`` (4 synchronised real cameras, offsets (0, 0, 4, 0), no hand ground
   truth), or any calibrated recording given by ``--footage`` (one video per camera, matched
   to the calibration's cameras by name or in order, as ``handvis capture`` does).
   In every view MediaPipe Pose finds the person and MediaPipe Hands the hand in a
   crop around each wrist (the usual route of multi-view rigs); detections are grouped into hands
   across views by geometry (a pair of views is triangulated and the others must reproject
   within a gate; what joins no group, such as the other hand or a swapped label, is dropped);
   hands seen by at least 3 views are kept.  For each kept (hand, view, joint) the joint is
   triangulated from the *other* views and reprojected: it "agrees" when that lands within
   tau = max(8 px, 12 % of the hand box diagonal) of this view's detection.
   - agreement ROC-AUC: does visibility predict agreement? within hands (per hand view, over
     its 21 joints) and pooled;
   - leave-one-view-out error (mean, px): the held-out view's detection against the joint
     triangulated from the other views, unweighted, weighted by the model's visibility, and
     weighted by the oracle (1 where a view's joint agrees, else 0.05); "gain" is the share
     of the oracle's reduction that the visibility weights achieve.

Detections are cached in ``--cache`` (MediaPipe runs once); models run on every call.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

HERE = Path(__file__).resolve().parent
DEFAULT_SHARED = HERE.parent.parent / "shared" / "data"
OFFSETS = (0, 0, 4, 0)  # pose2sim-demo's (README of ../shared/data)
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm")


# ----------------------------------------------------------------------------- models

def load_scorers(names: list[str]):
    """name -> f(image_rgb, boxes (N, 4), is_right (N,), keypoints=None) -> (N, 21) visibility.

    ``keypoints`` (N, 21, 2) image pixels (the footage's detections): where the embedded models
    read each joint, as the package does with a detector's keypoints; the baselines ignore them."""
    import torch

    import handvis
    from handvis import crop as C
    from handvis.models.mediapipe_hand import crop_to_input, load_mediapipe_hand_backbone

    scorers = {}
    for name in names:
        net = handvis.load_model(name)
        scorers[name] = (lambda net: lambda img, boxes, right, keypoints=None:
                         net.predict(img, boxes, right, keypoints=keypoints))(net)
    mp = load_mediapipe_hand_backbone()

    def hand_flag(img, boxes, right, keypoints=None):
        crops, _ = C.crop_hands(img, boxes, right)
        with torch.no_grad():
            flag = mp(crop_to_input(crops), return_landmarks=True)[1]["hand_flag"].numpy()
        return np.repeat(flag[:, None], 21, axis=1)

    def geometry(img, boxes, right, keypoints=None):
        from handvis.models import occlusion_geometry as geo
        from handvis.models.joint_tokens import Z_SCALE

        crops, _ = C.crop_hands(img, boxes, right)
        with torch.no_grad():
            lm = mp(crop_to_input(crops), return_landmarks=True)[1]["landmarks"].float()
        return 1 - geo.hidden_score(torch.cat([lm[..., :2], lm[..., 2:] * Z_SCALE], -1)).numpy()

    def instability(img, boxes, right, keypoints=None, jitters: int = 8):
        """exp(-spread / 3 %): the spread (in box diagonals) of each joint's 2D landmark, in image
        pixels, over crops whose box is shifted by up to 8 % and scaled by up to 10 %."""
        rng = np.random.default_rng(0)
        out = []
        for box, r in zip(np.asarray(boxes, float).reshape(-1, 4), np.broadcast_to(right, len(boxes))):
            centre, size = (box[:2] + box[2:]) / 2, box[2:] - box[:2]
            shift = rng.uniform(-0.08, 0.08, (jitters, 2)) * size.max()
            scale = np.exp(rng.uniform(-0.1, 0.1, (jitters, 1)))
            moved = np.concatenate([centre + shift - size * scale / 2, centre + shift + size * scale / 2], 1)
            crops, windows = C.crop_hands(img, moved, np.repeat(r, jitters))
            with torch.no_grad():
                lm = mp(crop_to_input(crops), return_landmarks=True)[1]["landmarks"][..., :2].float().numpy() / 224
            if not r:
                lm[..., 0] = 1 - lm[..., 0]                          # crops of left hands are mirrored
            origin = np.array([[w.origin_x, w.origin_y] for w in windows], float)[:, None]
            side = np.array([w.side for w in windows], float)[:, None, None]
            xy = origin + lm * side                                  # (jitters, 21, 2) image pixels
            spread = np.linalg.norm(xy.std(0), axis=-1) / np.linalg.norm(size)
            out.append(np.exp(-spread / 0.03))
        return np.array(out)

    scorers["geometry only (ray cast)"] = geometry
    scorers["landmark instability (8 jitters)"] = instability
    scorers["MediaPipe hand score"] = hand_flag
    scorers["constant (all visible)"] = lambda img, boxes, right, keypoints=None: np.ones((len(boxes), 21))
    return scorers


def joint_prior(root: Path, limit: int = 2000) -> np.ndarray:
    """(21,) the share of hands in which each joint is visible, over the ``*.json`` labels of every
    subset folder of a HInt-layout ``root`` (at most ``limit`` per subset), with the training
    labels' rule: visible = existence > 0.5 and occlusion < 0.5."""
    if not root.is_dir():
        raise SystemExit(f"{root}: not a folder (--prior-from wants a HInt-layout folder)")
    files = [f for sub in sorted(p for p in root.iterdir() if p.is_dir()) for f in sorted(sub.glob("*.json"))[:limit]]
    if not files:
        raise SystemExit(f"{root}: no <subset>/*.json labels (--prior-from wants a HInt-layout folder)")
    visible = []
    for f in files:
        try:
            ann = json.loads(f.read_text())
            occ, ex = np.asarray(ann["occlusion"], float), np.asarray(ann["existence"], float)
        except (json.JSONDecodeError, KeyError, ValueError) as exc:
            raise SystemExit(f"{f}: fields 'occlusion' and 'existence' (21 numbers each): {exc!r}") from None
        if occ.shape != (21,) or ex.shape != (21,):
            raise SystemExit(f"{f}: fields 'occlusion' and 'existence' must have 21 values")
        visible.append((ex > 0.5) & (occ < 0.5))
    return np.mean(visible, axis=0)


# ------------------------------------------------------------------------ real hands

def labelled_keypoints(r: dict) -> np.ndarray | None:
    """(1, 21, 2) image pixels where the embedded models read a labelled hand's joints: the record's
    ``keypoints`` when it has ``keypoints_from`` (they are a detector's, frozen, and the labels judge
    the joints there: predict's and the MediaPipe add-on's path), else None (the model's own
    landmarks; e.g. COCO-WholeBody's keypoints are the annotators' and the labels are theirs)."""
    if not r.get("keypoints_from") or r.get("keypoints") is None:
        return None
    kp = np.array([[np.nan, np.nan] if q is None else q for q in r["keypoints"]], float)
    return kp[None] if kp.shape == (21, 2) and np.isfinite(kp).all() else None


def real_hands_table(labelled: Path, scorers: dict, per_hand: bool = False, plots: Path | None = None
                     ) -> list[dict]:
    """labelled: a JSON-lines file, one hand per line: ``image`` (relative to the file), ``box_xyxy``,
    ``side``, ``visible`` (21 of 1 / 0 / null, or null for a hand without labels), and optionally
    ``keypoints`` with ``keypoints_from`` (read there: ``labelled_keypoints``).  per_hand: also
    print the first scorer's figures hand by hand (what a mean over few hands hides).  plots: a
    folder for each scorer's reliability diagram (``reliability_<scorer>.png``)."""
    from handvis import metrics as M

    root = labelled.parent
    rows = []
    for n, line in enumerate(labelled.read_text().splitlines(), 1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise SystemExit(f"{labelled}: line {n}: not JSON ({exc})") from None
    rows = [r for r in rows if r.get("visible") is not None]
    for n, r in enumerate(rows, 1):
        for key in ("image", "box_xyxy"):
            if key not in r:
                raise SystemExit(f"{labelled}: labelled hand {n}: no field {key!r}")
        if not isinstance(r["visible"], list) or len(r["visible"]) != 21:
            raise SystemExit(f"{labelled}: labelled hand {n}: field 'visible' must be a list of 21 (1, 0 or null)")
    if not rows:
        raise SystemExit(f"{labelled}: no hand with visibility labels")
    out = []
    for name, score in scorers.items():
        probs, target, mask = [], [], []
        for r in rows:
            bgr = cv2.imread(str(root / r["image"]))
            if bgr is None:
                raise SystemExit(f"{labelled}: field 'image': cannot read {root / r['image']}")
            img = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            right = r.get("side") != "left"
            probs.append(score(img, np.array([r["box_xyxy"]]), np.array([right]), keypoints=labelled_keypoints(r))[0])
            target.append([0 if v is None else v for v in r["visible"]])
            mask.append([v is not None for v in r["visible"]])
        p, t, m = np.array(probs), np.array(target), np.array(mask)
        if per_hand and not out:  # the first scorer's hands, one row each
            _print_per_hand(rows, p, t, m, name)
        res = M.visibility_metrics(p, t, m)
        out.append({"model": name, "hands": len(rows), "joints": res["n_labelled"], "occluded": res["n_occluded"],
                    "mAP": res["mAP"], "within_hand_auc": res["within_hand_auc"],
                    "hands_both_classes": res["n_within_hand"], "roc_auc": res["roc_auc"],
                    "ap_occluded": res["ap_occluded"], "f1@0.5": res["f1"], "f1_all_visible": res["f1_all_visible"],
                    "ece": res["ece"]})
        if plots is not None:
            from handvis.evaluation.plots import plot_calibration

            safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
            out[-1]["reliability"] = str(plot_calibration(p, t, m, plots / f"reliability_{safe}.png",
                                                          title=f"{name}, {labelled.name}"))
    return out


def _print_per_hand(rows: list[dict], p: np.ndarray, t: np.ndarray, m: np.ndarray, name: str) -> None:
    """One line per labelled hand: its box side, labelled and visible joints, mean score of each
    class and the within-hand ROC-AUC (blank where the hand has one class only)."""
    from handvis import metrics as M

    print(f"\n{name}, hand by hand")
    print(f"{'image':>40}  {'side (px)':>9}  {'labelled':>8}  {'visible':>7}  {'p visible':>9}  {'p hidden':>8}  "
          f"{'within-hand AUC':>15}")
    for r, pi, ti, mi in zip(rows, p, t, m):
        ok = mi > 0
        vis, hid = ok & (ti == 1), ok & (ti == 0)
        box = r["box_xyxy"]
        auc = M.roc_auc(pi[ok], ti[ok]) if vis.any() and hid.any() else float("nan")
        cells = [f"{pi[c].mean():{w}.2f}" if c.any() else f"{'-':>{w}}" for c, w in ((vis, 9), (hid, 8))]
        print(f"{r['image'][-40:]:>40}  {max(box[2] - box[0], box[3] - box[1]):9.1f}  {int(ok.sum()):8d}  "
              f"{int(vis.sum()):7d}  {cells[0]}  {cells[1]}  {'' if np.isnan(auc) else f'{auc:.2f}':>15}")


# ---------------------------------------------------------------------- footage

class Footage:
    """A calibrated recording: videos[v] is seen by camera rig[v]; frame k of the capture is frame
    k + offsets[v] of video v; ``frames`` common frames are used."""

    def __init__(self, folder: Path, calibration: Path | None, offsets: str | None, frames: int | None,
                 detector: str = "pose-crops"):
        from handvis.capture.inputs import match_cameras
        from handvis.capture.sync import parse_offsets
        from handvis.errors import HandvisError
        from handvis.triangulation.calibration import load_calibration

        if not folder.is_dir():
            raise SystemExit(f"{folder}: not a folder (--footage wants a folder of one video per camera)")
        self.folder = folder
        self.videos = sorted(p for p in folder.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES)
        if len(self.videos) < 3:
            raise SystemExit(f"{folder}: {len(self.videos)} videos ({', '.join(VIDEO_SUFFIXES)}); "
                             "the agreement metric needs at least 3 views")
        if calibration is None:
            found = [p for p in folder.iterdir() if p.name.endswith((".qca.txt", ".toml", ".yml", ".yaml"))]
            if len(found) != 1:
                raise SystemExit(f"{folder}: pass --calibration (found {len(found)} calibration files)")
            calibration = found[0]
        try:
            rig = load_calibration(calibration)
            self.rig = rig.subset(match_cameras(self.videos, rig.names))
        except HandvisError as exc:  # names the file and the field
            raise SystemExit(str(exc) if str(calibration) in str(exc) else f"{calibration}: {exc}") from None
        if offsets is None:
            if folder.name != "pose2sim-demo":
                raise SystemExit("pass --offsets (one frame offset per video, 0 for synchronised videos; "
                                 "`handvis capture ... --offsets auto` estimates them)")
            offsets = ",".join(map(str, OFFSETS))
        try:
            self.offsets = parse_offsets(offsets, len(self.videos))
        except HandvisError as exc:  # a ConfigError naming --offsets
            raise SystemExit(str(exc)) from None
        if self.offsets is None:
            raise SystemExit("--offsets auto is not supported here; give the offsets `handvis capture` found")
        lengths = [_frame_count(v) for v in self.videos]
        common = min(n - int(o) for n, o in zip(lengths, self.offsets))
        self.frames = common if frames is None else min(frames, common)
        if self.frames <= 0:
            raise SystemExit(f"the offsets {self.offsets.tolist()} leave no common frame (lengths {lengths})")
        # Names cached detections: the recording, its offsets, the frames used and the detector.
        self.detector = detector
        # "_sides": hands at a body wrist take its side (the package's rule), caches before that do not
        self.key = f"{folder.name}_{'-'.join(map(str, self.offsets))}_{self.frames}" + \
            ("_sides" if detector == "pose-crops" else f"_{detector}")

    def read(self, v: int):
        """The capture's frames of video v, one RGB array at a time (a long recording never sits
        in memory whole)."""
        return iter_frames(self.videos[v], int(self.offsets[v]), self.frames)


def _frame_count(video: Path) -> int:
    cap = cv2.VideoCapture(str(video))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
    cap.release()
    if n <= 0:
        raise SystemExit(f"{video}: cannot read this video (no frames)")
    return n


def iter_frames(video: Path, start: int, count: int):
    """Frames start .. start + count - 1 of a video, RGB, one at a time (fewer if it ends)."""
    cap = cv2.VideoCapture(str(video))
    try:
        k = given = 0
        while given < count:
            ok, bgr = cap.read()
            if not ok:
                break
            if k >= start:
                given += 1
                yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            k += 1
    finally:
        cap.release()


def read_frames(video: Path, start: int, count: int) -> list[np.ndarray]:
    """The same frames as a list (short clips only: 100 frames of 1080p are 0.6 GB)."""
    return list(iter_frames(video, start, count))


def _hand_window(pose_xy: np.ndarray, side: str) -> tuple[np.ndarray, float]:
    """Centre (2,) and side (px) of a square around one hand from MediaPipe Pose's arm landmarks."""
    e, w, p, i = (pose_xy[k] for k in ((13, 15, 17, 19) if side == "left" else (14, 16, 18, 20)))
    knuckles = (p + i) / 2
    centre = w + 0.7 * (knuckles - w)
    size = max(3.2 * np.linalg.norm(knuckles - w), 0.9 * np.linalg.norm(w - e), 48.0)
    return centre, float(size)


def detect_all(footage: Footage, cache: Path) -> dict:
    """Hands in every view and frame, found as users of multi-view rigs do: MediaPipe Pose finds
    the person, each wrist gives a crop, MediaPipe Hands finds the hand's 21 landmarks in it.

    Returns keypoints (V, F, 2, 21, 2) NaN where not found, boxes (V, F, 2, 4), is_right
    (V, F, 2) (slot 0 = the body's left wrist, 1 = right; the association does not trust it).
    """
    f = cache / f"{footage.key}_detections.npz"
    n_frames = footage.frames
    if f.is_file():
        d = np.load(f)
        return {k: d[k] for k in d.files}
    if footage.detector == "body":
        out = _detect_body(footage)
        cache.mkdir(parents=True, exist_ok=True)
        np.savez(f, **out)
        return out
    import mediapipe as mp

    from handvis.detectors.body_guided import body_side
    from handvis.detectors.mediapipe_hands import detection_from_landmarks

    V, D = len(footage.videos), 2
    kp = np.full((V, n_frames, D, 21, 2), np.nan)
    box = np.full((V, n_frames, D, 4), np.nan)
    right = np.zeros((V, n_frames, D), bool)
    for v in range(V):
        pose = mp.solutions.pose.Pose(static_image_mode=False, model_complexity=1)
        hands = mp.solutions.hands.Hands(static_image_mode=True, max_num_hands=1, model_complexity=1,
                                         min_detection_confidence=0.3)
        # no person found (close-up footage of hands): the whole frame, up to two hands
        whole = mp.solutions.hands.Hands(static_image_mode=True, max_num_hands=D, model_complexity=1,
                                         min_detection_confidence=0.3)
        n_read = 0
        for i, img in enumerate(footage.read(v)):
            n_read += 1
            h, w = img.shape[:2]
            res = pose.process(img)
            if not res.pose_landmarks:
                out = whole.process(img)
                for k, (lms, hd) in enumerate(zip(out.multi_hand_landmarks or [], out.multi_handedness or [])):
                    xy = np.array([[lm.x * w, lm.y * h] for lm in lms.landmark])
                    d = detection_from_landmarks(xy, hd.classification[0].label, 1.0)
                    kp[v, i, k], box[v, i, k], right[v, i, k] = xy, d.box, d.is_right
                continue
            body = np.array([[lm.x * w, lm.y * h] for lm in res.pose_landmarks.landmark])
            for k, side in enumerate(("left", "right")):
                centre, size = _hand_window(body, side)
                x0, y0 = (centre - size / 2).astype(int)
                s = int(size)
                M = np.array([[256 / s, 0, -x0 * 256 / s], [0, 256 / s, -y0 * 256 / s]])
                patch = cv2.warpAffine(img, M, (256, 256), flags=cv2.INTER_LINEAR)
                out = hands.process(patch)
                if not out.multi_hand_landmarks:
                    continue
                lms = out.multi_hand_landmarks[0].landmark
                xy = np.array([[lm.x * 256, lm.y * 256] for lm in lms]) * s / 256 + [x0, y0]
                label = out.multi_handedness[0].classification[0].label
                d = detection_from_landmarks(xy, label, 1.0)
                at = body_side(xy, body)  # the side of the wrist it is at, as BodyGuidedHandsDetector sets it
                kp[v, i, k], box[v, i, k], right[v, i, k] = xy, d.box, d.is_right if at is None else at
        pose.close()
        hands.close()
        whole.close()
        print(f"  detected {footage.videos[v].name}: {np.isfinite(box[v, :, :, 0]).sum()} hands in {n_read} frames",
              file=sys.stderr)
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(f, kp=kp, box=box, right=right)
    return {"kp": kp, "box": box, "right": right}


def _detect_body(footage: Footage) -> dict:
    """detect_all's arrays from the package's own detector as ``handvis capture`` runs it
    (``BodyGuidedHandsDetector`` in video mode: MediaPipe Hands tracks each hand in its wrist crop).
    Slots are in score order, not by body side (the association does not use them)."""
    from handvis.detectors.body_guided import BodyGuidedHandsDetector

    V, F = len(footage.videos), footage.frames
    kp, box = np.full((V, F, 2, 21, 2), np.nan), np.full((V, F, 2, 4), np.nan)
    right = np.zeros((V, F, 2), bool)
    for v in range(V):
        det = BodyGuidedHandsDetector(video=True, whole_frame="fallback", max_hands=2)
        for i, img in enumerate(footage.read(v)):
            for k, d in enumerate(det(img)):
                kp[v, i, k], box[v, i, k], right[v, i, k] = d.keypoints, d.box, d.is_right
        det.close()
        print(f"  detected {footage.videos[v].name}: {np.isfinite(box[v, :, :, 0]).sum()} hands in {F} frames",
              file=sys.stderr)
    return {"kp": kp, "box": box, "right": right}


def _reproject(rig, X: np.ndarray) -> np.ndarray:
    """X (..., 3) -> (V, ..., 2) pixels in every camera (with distortion)."""
    return np.stack([cam.project(X) for cam in rig])


def associate(rig, kp: np.ndarray, gate: float = 0.35) -> list[np.ndarray]:
    """Group one frame's detections into hands across views by geometry.

    kp (V, D, 21, 2) NaN where absent.  For every pair of detections in two views, triangulate
    and count the other views that have a detection reprojecting within ``gate`` x its box
    diagonal (median over joints); take the best-supported group, remove its detections,
    repeat.  Returns a list of index arrays (V,) with -1 where a view has no member.
    """
    from handvis.triangulation import triangulate

    V, D = kp.shape[:2]
    present = np.isfinite(kp[..., 0, 0])
    diag = np.linalg.norm(np.nanmax(kp, 2) - np.nanmin(kp, 2), axis=-1)  # (V, D)
    used = ~present.copy()
    groups = []
    while True:
        best = None
        for a in range(V):
            for b in range(a + 1, V):
                for i in np.flatnonzero(~used[a]):
                    for j in np.flatnonzero(~used[b]):
                        pts = np.full((V, 21, 2), np.nan)
                        pts[a], pts[b] = kp[a, i], kp[b, j]
                        w = np.zeros((V, 21))
                        w[a] = w[b] = 1
                        X = triangulate(pts, rig, w).points_3d              # (21, 3)
                        proj = _reproject(rig, X)                          # (V, 21, 2)
                        member = np.full(V, -1)
                        member[a], member[b] = i, j
                        err2 = np.nanmedian(np.linalg.norm(proj[[a, b]] - pts[[a, b]], axis=-1), axis=-1)
                        if np.any(err2 > gate * diag[[a, b], [i, j]]):
                            continue
                        cost = float(err2.sum())
                        for v in range(V):
                            if v in (a, b):
                                continue
                            cand = [(np.nanmedian(np.linalg.norm(proj[v] - kp[v, k], axis=-1)), k)
                                    for k in np.flatnonzero(~used[v])]
                            if cand:
                                e, k = min(cand)
                                if e < gate * diag[v, k]:
                                    member[v] = k
                                    cost += e
                        score = ((member >= 0).sum(), -cost)
                        if best is None or score > best[0]:
                            best = (score, member)
        if best is None or best[0][0] < 2:
            return groups
        member = best[1]
        groups.append(member)
        for v in range(V):
            if member[v] >= 0:
                used[v, member[v]] = True


def footage_instances(footage: Footage, cache: Path):
    """Hands seen by >= 3 views: list of (frame, member (V,)) plus the detections and the rig."""
    rig, n_frames = footage.rig, footage.frames
    det = detect_all(footage, cache)
    f = cache / f"{footage.key}_groups.json"
    if f.is_file():
        groups = [(g["frame"], np.array(g["member"])) for g in json.loads(f.read_text())]
    else:
        groups = []
        for i in range(n_frames):
            for m in associate(rig, det["kp"][:, i]):
                groups.append((i, m))
        f.write_text(json.dumps([{"frame": int(i), "member": m.tolist()} for i, m in groups]))
    kept = [(i, m) for i, m in groups if (m >= 0).sum() >= 3]
    return rig, det, kept


def lovo(rig, pts: np.ndarray, w: np.ndarray) -> np.ndarray:
    """pts (V, 21, 2) NaN-missing, w (V, 21) -> (V, 21) leave-one-view-out error in px (NaN if < 2 others)."""
    from handvis.triangulation import triangulate

    V = pts.shape[0]
    err = np.full((V, 21), np.nan)
    have = np.isfinite(pts[..., 0])
    for v in range(V):
        ww = np.where(have, w, 0.0).copy()
        ww[v] = 0
        ok = (ww > 0).sum(0) >= 2
        if not ok.any():
            continue
        X = triangulate(np.nan_to_num(pts), rig, ww).points_3d         # (21, 3)
        e = np.linalg.norm(rig[v].project(X) - pts[v], axis=-1)
        err[v] = np.where(ok & have[v], e, np.nan)
    return err


def hand_points(frame_kp: np.ndarray, member: np.ndarray) -> np.ndarray:
    """One grouped hand's detections (V, 21, 2), NaN where a view has none, from one frame's
    detections frame_kp (V, D, 21, 2) and the group's member (V,) indices (-1: none)."""
    pts = np.full(frame_kp.shape[:1] + frame_kp.shape[2:], np.nan)
    for v, k in enumerate(member):
        if k >= 0:
            pts[v] = frame_kp[v, k]
    return pts


def agreement(rig, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """pts (V, 21, 2) -> leave-one-view-out error (V, 21) px (NaN where it cannot be measured) and
    whether each joint agrees with the other views: error < tau = max(8 px, 12 % of its view's
    hand box diagonal)."""
    err = lovo(rig, pts, np.ones(pts.shape[:2]))
    diag = np.linalg.norm(np.nanmax(pts, 1) - np.nanmin(pts, 1), axis=-1)   # (V,)
    return err, err < np.maximum(8.0, 0.12 * diag)[:, None]


def footage_table(footage: Footage, scorers: dict, cache: Path, score_at: str = "keypoints"
                  ) -> tuple[list[dict], dict]:
    from handvis import metrics as M

    rig, det, kept = footage_instances(footage, cache)
    if not kept:
        raise SystemExit(f"{footage.folder}: no hand is seen by 3 or more views in {footage.frames} frames "
                         "(detections cached in --cache)")
    V = len(rig)
    # Geometry first: which (hand, view, joint) agree with the other views (unweighted).
    inst = []
    for i, member in kept:
        pts = hand_points(det["kp"][:, i], member)
        err, agree = agreement(rig, pts)
        inst.append({"frame": i, "member": member, "pts": pts, "err": err, "agree": agree})
    info = {"hands": len(inst), "hand_views": int(sum((x["member"] >= 0).sum() for x in inst)),
            "agree_rate": float(np.nanmean(np.concatenate([x["agree"][np.isfinite(x["err"])] for x in inst])))}
    oracle_mean = _lovo_mean(rig, inst, [np.where(x["agree"], 1.0, 0.05) for x in inst])
    plain_mean = _lovo_mean(rig, inst, [np.ones((V, 21)) for _ in inst])
    # Every scorer on every kept hand view, streaming each video once.
    wanted: list[dict[int, list[tuple[int, int]]]] = [{} for _ in range(V)]   # view -> frame -> [(hand, slot)]
    for n, x in enumerate(inst):
        for v, k in enumerate(x["member"]):
            if k >= 0:
                wanted[v].setdefault(x["frame"], []).append((n, int(k)))
    scores = {name: [np.zeros((V, 21)) for _ in inst] for name in scorers}
    for v in range(V):
        for i, img in enumerate(footage.read(v)):
            for n, k in wanted[v].get(i, ()):
                kp = det["kp"][v, i, k][None] if score_at == "keypoints" else None
                for name, score in scorers.items():
                    scores[name][n][v] = score(img, det["box"][v, i, k][None], det["right"][v, i, k][None],
                                               keypoints=kp)[0]
    out = []
    for name in scorers:
        vis = scores[name]
        p = np.concatenate([w[np.isfinite(x["err"][:, 0]) | np.isfinite(x["err"]).any(1)] for w, x in zip(vis, inst)])
        t = np.concatenate([x["agree"][np.isfinite(x["err"][:, 0]) | np.isfinite(x["err"]).any(1)] for x in inst])
        mask = np.concatenate([np.isfinite(x["err"])[np.isfinite(x["err"][:, 0]) | np.isfinite(x["err"]).any(1)]
                               for x in inst])
        within, n_within = M.within_hand_auc(p, t, mask)
        pv, tv = p[mask], t[mask]
        pooled = M.roc_auc(pv, tv) if 0 < tv.sum() < tv.size else float("nan")
        weighted = _lovo_mean(rig, inst, [np.clip(w, 0.05, 1.0) for w in vis])
        gain = (plain_mean - weighted) / (plain_mean - oracle_mean) if plain_mean > oracle_mean else float("nan")
        out.append({"model": name, "within_hand_auc": within, "hand_views_both": n_within, "pooled_auc": pooled,
                    "lovo_unweighted": plain_mean, "lovo_visibility": weighted, "lovo_oracle": oracle_mean,
                    "gain_of_oracle": gain})
    return out, info


def _lovo_mean(rig, inst, weights) -> float:
    errs = [lovo(rig, x["pts"], w) for x, w in zip(inst, weights)]
    return float(np.nanmean(np.concatenate([e.ravel() for e in errs])))


# ------------------------------------------------------------------------------ main

def _print(rows: list[dict], title: str) -> None:
    print(f"\n{title}")
    keys = list(rows[0])
    width = max(len(r["model"]) for r in rows)
    print(f"{'model':>{width}}  " + "  ".join(f"{k:>14}" for k in keys[1:]))
    for r in rows:
        cells = [f"{v:14.3f}" if isinstance(v, float) else f"{v:>14}" for v in list(r.values())[1:]]
        print(f"{r['model']:>{width}}  " + "  ".join(cells))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", default="lite,synth", help="comma-separated model names or folders")
    ap.add_argument("--shared", type=Path, default=DEFAULT_SHARED, help="folder holding real-hands/ and pose2sim-demo/")
    ap.add_argument("--cache", type=Path, default=HERE.parent / ".cache" / "real_hands")
    ap.add_argument("--labelled", type=Path, help="labelled real hands, JSON lines (default: <shared>/real-hands/hands.jsonl)")
    ap.add_argument("--footage", type=Path, help="a folder of one video per camera (default: <shared>/pose2sim-demo)")
    ap.add_argument("--calibration", type=Path, help="the footage's calibration (Qualisys .qca.txt, .toml, OpenCV "
                                                      ".yml; default: the one such file in --footage)")
    ap.add_argument("--offsets", help="frame offset of each video, e.g. 0,0,4,0 (pose2sim-demo's by default)")
    ap.add_argument("--frames", type=int, help="frames of the footage (default: all common frames after the offsets)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--skip-footage", action="store_true")
    ap.add_argument("--detector", choices=("pose-crops", "body"), default="pose-crops",
                    help="footage hands: 'pose-crops' (the figures of the model card: MediaPipe Hands in static "
                         "mode in each Pose wrist crop) or 'body' (the package's detector as `handvis capture` runs it, "
                         "tracking each hand; finds about twice the hands)")
    ap.add_argument("--score-at", choices=("keypoints", "model"), default="keypoints",
                    help="footage: where the embedded models read each joint: at the detected keypoints that are "
                         "triangulated (the package's default) or at their own landmarks (the figures before)")
    ap.add_argument("--per-hand", action="store_true", help="also print the first model's labelled hands one by one")
    ap.add_argument("--plots", type=Path, help="folder for the labelled hands' reliability diagrams (default: "
                                               "<cache>/plots; needs matplotlib)")
    ap.add_argument("--prior-from", type=Path, help="a HInt-layout folder (e.g. `handvis synth` renders): add a row "
                                                    "scoring each joint by its visible rate there")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    labelled = args.labelled or args.shared / "real-hands" / "hands.jsonl"
    footage_dir = args.footage or args.shared / "pose2sim-demo"
    for path in (labelled, footage_dir) if not args.skip_footage else (labelled,):
        if not path.exists():
            print(f"real data not found: {path} (pass --shared, --labelled or --footage)", file=sys.stderr)
            return 2
    footage = None if args.skip_footage else Footage(footage_dir, args.calibration, args.offsets, args.frames,
                                                     args.detector)
    t0 = time.time()
    scorers = load_scorers([m for m in args.models.split(",") if m])
    if args.prior_from is not None:
        prior = joint_prior(args.prior_from)
        scorers[f"per-joint prior ({args.prior_from.name})"] = (lambda img, boxes, right, keypoints=None:
                                                                 np.tile(prior, (len(boxes), 1)))
    try:
        import matplotlib  # noqa: F401
        plots = args.plots or args.cache / "plots"
    except ImportError:
        plots = None
    rows = real_hands_table(labelled, scorers, args.per_hand, plots)
    _print([{k: v for k, v in r.items() if k != "reliability"} for r in rows], f"real labelled hands ({labelled})")
    if plots is not None:
        print(f"reliability diagrams: {plots}")
    if footage is not None:
        rows, info = footage_table(footage, scorers, args.cache, args.score_at)
        _print(rows, f"real {len(footage.videos)}-camera footage ({footage.folder.name}, {footage.frames} frames): "
                     f"{info['hands']} hands seen by >= 3 "
                     f"views, {info['hand_views']} hand views, {100 * info['agree_rate']:.1f} % of joints agree")
    print(f"\n{time.time() - t0:.0f} s, torch threads {args.threads}, load {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
