"""Image -> [HandResult]: detector + crop + visibility network (+ 2D keypoints).

All hands of all images given to ``predict_batch`` go through the network
together, in chunks of ``batch_size``, so a batch of images costs a few forward
passes rather than one per hand; each chunk's crops are cut just before its forward
pass, so memory stays bounded by ``batch_size`` however many hands there are.
"""
from __future__ import annotations

import inspect
import os
import warnings
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import torch

from handvis._check import as_side, check_array, check_int, check_number
from handvis.io.devices import resolve_device, resolve_dtype
from handvis.crop import boxes_and_sides, check_image, crop_hands, crop_to_image, image_to_crop, to_tensor, validate_box
from handvis.detectors.base import Detection
from handvis.errors import BoxError, ConfigError, HandvisWarning, ShapeError
from handvis.joints import JOINT_NAMES, NUM_JOINTS, VISIBLE_THRESHOLD
from handvis.models.net import DEFAULT_MODEL

# Where HandResult.keypoints come from (HandVisibilityPipeline, `keypoints=`).
KEYPOINT_SOURCES = ("auto", "detector", "model", "none")
# Where the embedded models read each joint (HandVisibilityPipeline, `score_at=`).
SCORE_AT = ("keypoints", "model")


@dataclass
class HandResult:
    """One hand's prediction.

    box (4,) xyxy px; is_right; score (detector confidence); keypoints (21, 2) px or None;
    visibility (21,) probabilities in [0, 1] (1 = visible; smoothed over time in videos);
    presence (21,) probability that the joint is inside the frame, or None when the model
    has no presence output; track_id (videos) or None; visibility_raw (21,) the unsmoothed
    per-frame probabilities when smoothing changed them, else None.
    """

    box: np.ndarray
    is_right: bool
    score: float
    visibility: np.ndarray
    keypoints: np.ndarray | None = None
    presence: np.ndarray | None = None
    track_id: int | None = None
    visibility_raw: np.ndarray | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def visible(self, threshold: float = VISIBLE_THRESHOLD) -> np.ndarray:
        """(21,) bool: visibility >= threshold."""
        return np.asarray(self.visibility) >= check_number(threshold, "threshold", minimum=0.0, maximum=1.0)

    def to_dict(self, threshold: float = VISIBLE_THRESHOLD) -> dict[str, Any]:
        """JSON-ready dict (schema: docs/json_schema.md)."""
        d: dict[str, Any] = {
            "box": [round(float(v), 2) for v in self.box],
            "is_right": bool(self.is_right),
            "score": round(float(self.score), 4),
            "keypoints": None if self.keypoints is None else np.round(self.keypoints, 2).tolist(),
            "visibility": [round(float(v), 4) for v in self.visibility],
            "visible": [bool(v) for v in self.visible(threshold)],
            "joint_names": list(JOINT_NAMES),
        }
        if self.presence is not None:
            d["presence"] = [round(float(v), 4) for v in self.presence]
        if self.track_id is not None:
            d["track_id"] = int(self.track_id)
        if self.visibility_raw is not None:
            d["visibility_raw"] = [round(float(v), 4) for v in self.visibility_raw]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "HandResult":
        """Inverse of ``to_dict`` (used to resume videos)."""
        kp = d.get("keypoints")
        return cls(box=np.asarray(d["box"], np.float64), is_right=bool(d["is_right"]), score=float(d["score"]),
                   visibility=np.asarray(d["visibility"], np.float64),
                   keypoints=None if kp is None else np.asarray(kp, np.float64),
                   presence=None if d.get("presence") is None else np.asarray(d["presence"], np.float64),
                   track_id=d.get("track_id"),
                   visibility_raw=None if d.get("visibility_raw") is None else np.asarray(d["visibility_raw"]))


def image_record(name: str, image_rgb: np.ndarray, hands: Sequence[HandResult], *, model: str,
                 threshold: float = VISIBLE_THRESHOLD) -> dict[str, Any]:
    """The per-image JSON object that `handvis predict` and `handvis demo --image` write
    (docs/json_schema.md)."""
    threshold = check_number(threshold, "threshold", minimum=0.0, maximum=1.0)
    return {"file": name, "width": int(image_rgb.shape[1]), "height": int(image_rgb.shape[0]),
            "model": model, "threshold": threshold, "hands": [h.to_dict(threshold) for h in hands]}


class HandVisibilityPipeline:
    """Detect hands, crop them and predict per-joint visibility.

    Args:
        model: "lite" (the embedded offline default), a model name or folder for
            ``handvis.models.net.load_model``, or a ready ``nn.Module`` whose
            ``forward_outputs(x)`` (or ``forward``) maps (B, 3, 256, 256) crops in 0..255 to
            {"visible": (B, 21) logits, "presence": (B, 21) logits (optional)}.
        detector: callable ``detector(image_rgb, name=None) -> [Detection]`` (handvis.detectors).
        keypoints: where each hand's 2D joints (drawn and written) come from: "auto" (the
            detector's, else the model's own landmarks, which the embedded models score their
            visibility on), "detector" (only the detector's), "model" (always the model's own),
            "none", or a keypoint source ``source(image_rgb, detections) -> [(21, 2) | None]``.
        score_at: where a model on MediaPipe's landmark network (the embedded ones) reads each
            joint: "keypoints" (at the hand's keypoints when the detector or keypoint source gives
            them, so the visibility belongs to the points drawn, written and triangulated; else at
            its own landmarks) or "model" (always at its own landmarks; the keypoints returned are
            still the detector's under "auto"). Other models see only the crop.
        device, dtype: where and in which precision the network runs (a passed module is moved);
            dtype "auto" is bf16 where the device runs it natively, else fp32 (handvis.io.devices).
        conf: detections with a lower score are dropped (a number in [0, 1]).
        batch_size: most crops per forward pass, and most crops held in memory at once.
    """

    def __init__(self, model: Any = DEFAULT_MODEL, detector=None, *, keypoints: Any = "auto",
                 score_at: str = "keypoints", device: str = "cpu", dtype: str | torch.dtype | None = None,
                 conf: float = 0.5, batch_size: int = 32):
        self.device = resolve_device(device)
        self.dtype = resolve_dtype(dtype, self.device)
        if isinstance(model, torch.nn.Module):
            net = model.to(self.device)
            if self.dtype is not None:  # VisibilityNet casts only its backbone; the head stays float32
                net = net.to_dtype(self.dtype) if hasattr(net, "to_dtype") else net.to(self.dtype)
        elif not isinstance(model, (str, os.PathLike)):
            raise ConfigError(f"model must be a model name ('lite', 'synth', 'wilor', ...), a model folder or file, or "
                              f"an nn.Module, got {type(model).__name__} {_short_repr(model)}", field="model")
        else:
            from handvis.models.net import load_model  # noqa: PLC0415 (heavy; only when loading by name)

            net = load_model(model, device=str(self.device), dtype=self.dtype)
        self.net = net.eval()
        self.detector = _as_detector(detector, self.device)
        if not (keypoints in KEYPOINT_SOURCES or keypoints is None or callable(keypoints)):
            raise ConfigError(f"keypoints must be one of {', '.join(KEYPOINT_SOURCES)} or a keypoint source, "
                              f"got {keypoints!r}", field="keypoints")
        self.keypoints = keypoints
        if score_at not in SCORE_AT:
            raise ConfigError(f"score_at must be one of {', '.join(SCORE_AT)}, got {score_at!r}", field="score_at")
        self.score_at = score_at
        self.conf = check_number(conf, "conf", minimum=0.0, maximum=1.0)  # conf=2 would drop every hand
        self.batch_size = check_int(batch_size, "batch_size", minimum=1)

    # -- detection -----------------------------------------------------------------------
    def detect(self, image_rgb: np.ndarray, name: str | None = None) -> list[Detection]:
        """Run the detector, drop low scores and unusable boxes (with a warning), add keypoints."""
        if self.detector is None:
            raise ConfigError("this pipeline has no detector: HandVisibilityPipeline(detector=\"body\") finds the "
                              "hands as `handvis predict` does (MediaPipe Hands at MediaPipe Pose's wrists), or give "
                              "your own boxes with predict_boxes(image, boxes, is_right)", field="detector")
        check_image(image_rgb)
        found = self.detector(image_rgb, name=name)
        if not isinstance(found, (list, tuple)) or not all(isinstance(d, Detection) for d in found):
            raise ConfigError(f"the detector must return a list of Detection, got {type(found).__name__}"
                              + (f" of {type(found[0]).__name__}" if isinstance(found, (list, tuple)) and found else ""),
                              field="detector")
        dets = self._usable([d for d in found if d.score >= self.conf], image_rgb.shape, name)
        if callable(self.keypoints) and dets:
            given = self.keypoints(image_rgb, dets)
            if not isinstance(given, (list, tuple)) or len(given) != len(dets):
                raise ConfigError(f"the keypoint source must return one (21, 2) array or None per detection "
                                  f"({len(dets)}), got {type(given).__name__}"
                                  + (f" of {len(given)}" if isinstance(given, (list, tuple)) else ""),
                                  field="keypoints")
            for j, (d, kp) in enumerate(zip(dets, given)):
                if kp is not None:
                    kp = check_array(kp, None, field=f"keypoints[{j}]")
                    if kp.size != NUM_JOINTS * 2:
                        raise ShapeError(f"the keypoint source gave keypoints[{j}] of shape {kp.shape}, not "
                                         f"({NUM_JOINTS}, 2)", field="keypoints")
                d.keypoints = None if kp is None else kp.reshape(NUM_JOINTS, 2)
        return dets

    @staticmethod
    def _usable(dets: list[Detection], shape, name) -> list[Detection]:
        keep = []
        for d in dets:
            try:
                validate_box(d.box, shape)
            except BoxError as exc:
                warnings.warn(f"{name or 'image'}: dropped a hand box: {exc}", HandvisWarning, stacklevel=3)
                continue
            keep.append(d)
        return keep

    # -- prediction ----------------------------------------------------------------------
    def __call__(self, image_rgb: np.ndarray, name: str | None = None) -> list[HandResult]:
        """(H, W, 3) uint8 RGB image -> one HandResult per detected hand."""
        return self.predict_batch([image_rgb], names=[name])[0]

    def predict_batch(self, images: Sequence[np.ndarray], names: Sequence[str | None] | None = None
                      ) -> list[list[HandResult]]:
        """Detect in every image, then run all hands of all images through the network together."""
        if isinstance(images, np.ndarray) and images.ndim == 3:
            raise ShapeError("images must be a list of images (one (H, W, 3) array was given: pass [image])",
                             field="images")
        names = list(names) if names is not None else [None] * len(images)
        if len(names) != len(images):
            raise ShapeError(f"one name per image: {len(images)} images, {len(names)} names", field="names")
        dets = [self.detect(img, name) for img, name in zip(images, names)]
        return self.predict_detections(images, dets)

    def predict_detections(self, images: Sequence[np.ndarray], detections: Sequence[Sequence[Detection]]
                           ) -> list[list[HandResult]]:
        """Visibility for given detections per image (no detector involved).

        The hands go through the network ``batch_size`` at a time, each chunk cropped just
        before its forward pass: 10,000 hands hold ``batch_size`` crops in memory, not 10,000
        (the results are those of the same forward passes over all crops at once)."""
        if isinstance(images, np.ndarray) and images.ndim == 3:
            raise ShapeError("images must be a list of images (one (H, W, 3) array was given: pass [image])",
                             field="images")
        if isinstance(detections, (str, bytes, dict)) or not hasattr(detections, "__len__"):
            raise ShapeError(f"detections must be one list of Detection per image, got {type(detections).__name__}",
                             field="detections")
        if len(images) != len(detections):
            raise ShapeError(f"one list of detections per image: {len(images)} images, {len(detections)} lists",
                             field="detections")
        hands: list[tuple[int, Detection, bool]] = []  # (image index, detection, is_right) in output order
        for i, (img, dets) in enumerate(zip(images, detections)):
            check_image(img)
            for d, side in _checked_detections(dets, i):
                validate_box(d.box, img.shape)  # every box before the first forward pass, not mid-way
                hands.append((i, d, side))
        # (with keypoints="none" the detector's keypoints are still where the joints are read, only not returned)
        read_at = (self.score_at == "keypoints" and self.keypoints != "model"
                   and any(d.keypoints is not None for _, d, _ in hands))
        n = len(hands)
        vis, pres, landmarks = np.zeros((n, NUM_JOINTS)), [], []
        windows: list = []
        for start in range(0, n, self.batch_size):
            chunk = hands[start:start + self.batch_size]
            crops, wins = [], []
            for i in sorted({i for i, _, _ in chunk}):  # the hands of one image are consecutive
                mine = [(d, side) for j, d, side in chunk if j == i]
                c, w = crop_hands(images[i], np.stack([d.box for d, _ in mine]), np.array([s for _, s in mine]))
                crops.append(c)
                wins += w
            at = None
            if read_at:
                at = np.stack([np.full((NUM_JOINTS, 2), np.nan) if d.keypoints is None
                               else image_to_crop(np.asarray(d.keypoints, np.float64).reshape(NUM_JOINTS, 2), win)
                               for (_, d, _), win in zip(chunk, wins)])
            v, p, lm = self._run_crops(np.concatenate(crops), landmarks=self.keypoints in ("auto", "model"),
                                       keypoints=at)
            vis[start:start + len(chunk)] = v
            pres.append(p)
            landmarks.append(lm)
            windows += wins
        pres = np.concatenate(pres) if pres and all(p is not None for p in pres) else None
        landmarks = np.concatenate(landmarks) if landmarks and all(lm is not None for lm in landmarks) else None
        out: list[list[HandResult]] = [[] for _ in detections]
        for k, (i, d, side) in enumerate(hands):
            kp = d.keypoints
            if landmarks is not None and (self.keypoints == "model" or kp is None):
                kp = crop_to_image(landmarks[k], windows[k])
            if self.keypoints in ("none", None):
                kp = None
            out[i].append(HandResult(box=d.box.copy(), is_right=side, score=d.score, visibility=vis[k],
                                     keypoints=kp, presence=None if pres is None else pres[k], extra=dict(d.extra)))
        return out

    def predict_boxes(self, image_rgb: np.ndarray, boxes, is_right, scores=None) -> list[HandResult]:
        """Visibility for hand boxes (N, 4) xyxy with sides (N,), skipping the detector."""
        check_image(image_rgb)
        boxes, sides = boxes_and_sides(boxes, is_right)
        scores = np.ones(len(boxes)) if scores is None else check_array(scores, None, field="scores").reshape(-1)
        if len(scores) != len(boxes) or not np.all((scores >= 0) & (scores <= 1)):  # (NaN fails too)
            raise ShapeError(f"scores must be one confidence in [0, 1] per box ({len(boxes)}), got "
                             f"{scores.tolist()}", field="scores")
        dets = self._usable([Detection(b, s, sc) for b, s, sc in zip(boxes, sides, scores)], image_rgb.shape, None)
        return self.predict_detections([image_rgb], [dets])[0]

    def predict_crops(self, crops: np.ndarray, keypoints: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray | None]:
        """(N, 256, 256, 3) uint8 crops -> visibility (N, 21) and presence (N, 21) or None.

        ``keypoints`` (N, 21, 2) in crop pixels (NaN rows: none), with ``score_at="keypoints"``:
        where the embedded models read each joint (see the class).
        """
        if isinstance(crops, torch.Tensor):
            crops = crops.cpu().numpy()
        if not isinstance(crops, np.ndarray) or crops.dtype != np.uint8 or crops.ndim != 4 or crops.shape[-1] != 3:
            raise ConfigError("crops must be an (N, 256, 256, 3) uint8 RGB array (handvis.crop.crop_hands), got "
                              + (f"{crops.dtype} {crops.shape}" if isinstance(crops, np.ndarray)
                                 else type(crops).__name__), field="crops")
        if keypoints is not None:
            keypoints = check_array(keypoints, None, field="keypoints")
            if keypoints.shape != (len(crops), NUM_JOINTS, 2):
                raise ConfigError(f"keypoints must be ({len(crops)}, {NUM_JOINTS}, 2) crop pixels, got "
                                  f"{keypoints.shape}", field="keypoints")
        vis, pres, _ = self._run_crops(crops, landmarks=False,
                                       keypoints=keypoints if self.score_at == "keypoints" else None)
        return vis, pres

    @torch.inference_mode()
    def _run_crops(self, crops: np.ndarray, *, landmarks: bool, keypoints: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Crops -> visibility (N, 21), presence (N, 21) or None, and with ``landmarks`` the 2D
        joints (N, 21, 2) in crop pixels the model read, or None where the model predicts none.
        ``keypoints`` (N, 21, 2) crop pixels, NaN rows for none: where a model that reads keypoints
        reads each joint."""
        n = len(crops)
        if n == 0:
            return np.zeros((0, NUM_JOINTS)), None, None
        param = next(iter(self.net.parameters()), None)
        dtype = param.dtype if param is not None else torch.float32
        if not getattr(self.net, "reads_keypoints", False):
            keypoints = None
        with_landmarks = (landmarks or keypoints is not None) and hasattr(self.net, "outputs_and_landmarks")
        vis, pres, lms = [], [], []
        for i in range(0, n, self.batch_size):
            x = to_tensor(crops[i:i + self.batch_size]).to(self.device, dtype)
            lm = None
            if with_landmarks:
                kp = None if keypoints is None else torch.as_tensor(keypoints[i:i + self.batch_size], dtype=torch.float32)
                outs, lm = self.net.outputs_and_landmarks(x, kp)
            elif hasattr(self.net, "forward_outputs"):
                outs = self.net.forward_outputs(x)
            else:
                outs = {"visible": self.net(x)}
            vis.append(torch.sigmoid(outs["visible"].float()).cpu().numpy())
            if outs.get("presence") is not None:
                pres.append(torch.sigmoid(outs["presence"].float()).cpu().numpy())
            if lm is not None:
                lms.append(lm.float().cpu().numpy())
        presence = np.concatenate(pres).astype(np.float64) if len(pres) == len(vis) else None
        joints = np.concatenate(lms).astype(np.float64) if lms and len(lms) == len(vis) else None
        return np.concatenate(vis).astype(np.float64), presence, joints



def _as_detector(detector: Any, device: torch.device):
    """The pipeline's detector from what a caller passes (ConfigError naming ``detector`` otherwise):
    None (no detector: predict_boxes / predict_detections only), a detector name of
    ``handvis.detectors.make_detector`` ('body', 'mediapipe', 'yolo', 'whole', ...), a boxes file
    (``.json``), or a callable ``detector(image_rgb, name=None) -> [Detection]`` (handvis.detectors.base)."""
    if detector is None:
        return None
    if isinstance(detector, (str, os.PathLike)):
        from handvis.detectors import DETECTORS, make_detector  # noqa: PLC0415 (heavy; only when a name is given)

        text = os.fspath(detector)
        if isinstance(detector, str) and text in DETECTORS:
            return make_detector(text, device=str(device))
        if text.lower().endswith(".json") or not isinstance(detector, str) or os.path.isfile(text):
            return make_detector("boxes", boxes=text)
        return make_detector(text, device=str(device))  # an unknown name: the error lists the detectors
    accepts = ("a detector name (boxes file .json, body, mediapipe, yolo, whole) or a callable "
               "detector(image_rgb, name=None) -> [Detection] (handvis.detectors)")
    if not callable(detector):
        raise ConfigError(f"detector must be {accepts}, got {type(detector).__name__} {_short_repr(detector)}",
                          field="detector")
    try:
        signature = inspect.signature(detector)
    except (TypeError, ValueError):  # a builtin or C callable: nothing to check before the first image
        return detector
    try:
        signature.bind(None, name=None)
    except TypeError:
        hint = (f" (a class was given: pass an instance, {detector.__name__}(...))" if isinstance(detector, type)
                else "")
        raise ConfigError(f"detector {_short_repr(detector)} cannot be called as detector(image_rgb, name=None) "
                          f"-> [Detection]{hint}; it takes {signature}", field="detector") from None
    return detector


def _short_repr(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _checked_detections(dets: Any, i: int) -> list[tuple[Detection, bool]]:
    """One image's detections with their sides (ShapeError / ArgumentError naming ``detections[i][j]``)."""
    if dets is None or isinstance(dets, (str, bytes, dict, Detection)) or not hasattr(dets, "__iter__"):
        raise ShapeError(f"detections[{i}] must be a list of Detection (one list per image), got "
                         f"{type(dets).__name__}", field="detections")
    out = []
    for j, d in enumerate(dets):
        if not isinstance(d, Detection):
            raise ShapeError(f"detections[{i}][{j}] must be a handvis.detectors.Detection(box, is_right, score), "
                             f"got {type(d).__name__}", field="detections")
        out.append((d, as_side(d.is_right, f"detections[{i}][{j}].is_right")))
    return out
