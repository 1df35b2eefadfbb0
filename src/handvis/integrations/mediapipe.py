"""Fill MediaPipe Hands' per-landmark ``visibility`` and ``presence`` with handvis's predictions.

MediaPipe Hands returns 21 landmarks per hand whose ``visibility`` and ``presence`` fields are
always 0.  This add-on takes MediaPipe's results for a frame, crops each hand with handvis's
crop around MediaPipe's own 21 landmarks, runs all hands of the frame through a handvis model
in one batched forward, and writes the probabilities back into the same results object:

    >>> hands = mp.solutions.hands.Hands()
    >>> results = hands.process(image_rgb)
    >>> add_visibility(image_rgb, results)        # in place; also returns results
    >>> results.multi_hand_landmarks[0].landmark[8].visibility   # P(index tip visible)

Both result forms are accepted: the legacy ``mp.solutions.hands.Hands().process`` output
(``multi_hand_landmarks`` / ``multi_handedness``) and the Tasks API ``HandLandmarkerResult``
(``hand_landmarks`` / ``handedness``), or any object with the same attributes.

``visibility`` gets P(joint visible), ``presence`` P(joint inside the frame) when the model
has a presence head (both embedded models, ``"lite"`` and ``"synth"``, have one); with a model that has none,
``presence`` is left as MediaPipe set it and ``MediaPipeVisibility.has_presence`` is False.

Handedness.  handvis crops mirror left hands so that the model always sees a right hand,
so what matters is how the hand *looks in the image passed in*.  MediaPipe's two APIs label
that differently (measured with mediapipe 0.10.14 on rendered hands of known side, and on
the same frames through both APIs):

* ``mp.solutions.hands`` labels hands as if the image were a mirrored selfie: its "Left"
  is a hand that looks like a right hand in the image given (``labels="selfie"``);
* the Tasks ``HandLandmarker`` names the hand as it looks in the image given, the opposite
  label for the same frame (``labels="image"``).

``labels=None`` (default) picks by the result's form.  ``mirrored=True`` says the frames are
a selfie view flipped for display, so the person's hand is the other side of what the image
shows; it changes only ``HandResult.extra["person_is_right"]``, never the crop (the pixels
are what the model sees).  ``HandResult.is_right`` is always the side as seen in the image.

Shared computation.  Neither ``mp.solutions`` nor the Tasks API exposes the landmark
network's internal tensors, so nothing is shared with MediaPipe's own run: the add-on
recomputes MediaPipe's hand-landmark network (ported to PyTorch, ``handvis.models.
mediapipe_hand``; it is the embedded model's backbone) on handvis's own crop.  Because the
port also has MediaPipe's landmark heads, :class:`OnePassTracker` offers a mode where one
forward of that network on handvis's crop gives the 21 landmarks AND the visibility
(features shared); MediaPipe is then only run to find hands when none is being tracked.
"""
from __future__ import annotations

import contextlib
import functools
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from handvis._check import check_bool, check_int, check_number
from handvis.crop import boxes_and_sides, crop_hands, crop_to_image, to_tensor, validate_box
from handvis.detectors.base import Detection
from handvis.detectors.mediapipe_hands import detection_from_landmarks
from handvis.errors import BoxError, ConfigError, ShapeError
from handvis.joints import NUM_JOINTS, VISIBLE_THRESHOLD
from handvis.models.net import DEFAULT_MODEL
from handvis.crop import check_image
from handvis.inference.pipeline import HandResult, HandVisibilityPipeline

__all__ = ["MediaPipeVisibility", "OnePassTracker", "add_visibility", "parse_results", "MediaPipeHand",
           "torch_threads"]

LABEL_CONVENTIONS = ("selfie", "image")
API_LABELS = {"solutions": "selfie", "tasks": "image"}  # measured with mediapipe 0.10.14, see module doc


@dataclass
class MediaPipeHand:
    """One hand read from MediaPipe results.

    landmarks: the 21 landmark objects (written to in place); xyz (21, 3) normalised
    x, y in [0, 1] of the image width/height (may overshoot a little) and MediaPipe's z;
    label "Left"/"Right" as MediaPipe gave it; score its handedness confidence.
    """

    landmarks: Sequence[Any]
    xyz: np.ndarray
    label: str
    score: float


def parse_results(results: Any) -> tuple[str, list[MediaPipeHand]]:
    """MediaPipe hand results -> ("solutions" | "tasks", [MediaPipeHand]).

    Raises ConfigError (or ShapeError for a wrong landmark count) naming the field when
    ``results`` is not shaped like either MediaPipe API's output.
    """
    if hasattr(results, "multi_hand_landmarks"):
        api, lm_field, hd_field = "solutions", "multi_hand_landmarks", "multi_handedness"
    elif hasattr(results, "hand_landmarks"):
        api, lm_field, hd_field = "tasks", "hand_landmarks", "handedness"
    else:
        raise ConfigError(f"expected MediaPipe hand results (mp.solutions.hands ...process() output with "
                          f"multi_hand_landmarks, or a Tasks HandLandmarkerResult with hand_landmarks), "
                          f"got {type(results).__name__}", field="results")
    hands_lm = list(getattr(results, lm_field) or [])
    hands_hd = list(getattr(results, hd_field, None) or [])
    if len(hands_hd) != len(hands_lm):
        raise ConfigError(f"{len(hands_lm)} hands in {lm_field} but {len(hands_hd)} in {hd_field}; "
                          "each hand needs its handedness (the crop depends on the side)", field=hd_field)
    out = []
    for i, (lms, hd) in enumerate(zip(hands_lm, hands_hd)):
        where = f"{lm_field}[{i}]"
        points = getattr(lms, "landmark", lms) if api == "solutions" else lms
        try:
            points = list(points)
            xyz = np.array([[float(p.x), float(p.y), float(getattr(p, "z", 0.0) or 0.0)] for p in points])
        except (TypeError, AttributeError, ValueError) as exc:
            raise ConfigError(f"landmarks need numeric .x and .y ({exc})", field=where) from None
        if len(points) != NUM_JOINTS:
            raise ShapeError(f"a MediaPipe hand has {NUM_JOINTS} landmarks, got {len(points)}", field=where)
        if not np.all(np.isfinite(xyz[:, :2])):
            raise ConfigError("landmark coordinates must be finite", field=where)
        out.append(MediaPipeHand(points, xyz, *_read_handedness(hd, api, f"{hd_field}[{i}]")))
    return api, out


def _read_handedness(hd: Any, api: str, where: str) -> tuple[str, float]:
    try:
        if api == "solutions":
            cat = hd.classification[0]
            label, score = cat.label, cat.score
        else:
            cat = hd[0]
            label, score = (getattr(cat, "category_name", None) or getattr(cat, "display_name", None)), cat.score
    except (AttributeError, IndexError, TypeError, KeyError):
        want = ".classification[0].label" if api == "solutions" else "[0].category_name"
        raise ConfigError(f"handedness must have {want} and .score", field=where) from None
    if not isinstance(label, str) or label.lower() not in ("left", "right"):
        raise ConfigError(f"handedness label must be 'Left' or 'Right', got {label!r}", field=where)
    return label, float(score if score is not None else 1.0)


class MediaPipeVisibility:
    """``MediaPipeVisibility(model)(image_rgb, results)``: fill MediaPipe results' visibility/presence.

    Args:
        model: "lite" (the embedded default, offline), any name or folder ``handvis.load_model`` accepts,
            or a ready VisibilityNet / nn.Module.
        threshold: the cut for each hand's ``extra["visible"]`` (``HandResult.visible(t)`` takes
            its own, default 0.5; the MediaPipe fields get the probabilities, not the cut).
        device, dtype: where and in which precision the network runs.
        labels: how to read MediaPipe's handedness labels, "selfie" (mp.solutions) or
            "image" (Tasks API); None picks by the results' form (see module doc).
        mirrored: the frames are a selfie view flipped for display (only changes
            ``extra["person_is_right"]``).
        box_margin: the landmark bounding box grows by this fraction of its longer side on
            each side (as ``MediaPipeHandsDetector`` does) before handvis's 1.25 crop.
        num_threads: torch CPU threads for the forward (restored afterwards); None keeps
            torch's setting.  1 by default: the few small crops of a frame gain nothing from
            more threads, and on a busy CPU (or next to MediaPipe's own threads) torch's
            multi-threaded kernels were measured 30-70x slower (benchmarks/mediapipe_addon.py).
    """

    def __init__(self, model: Any = DEFAULT_MODEL, *, threshold: float = VISIBLE_THRESHOLD, device: str = "cpu",
                 dtype: str | torch.dtype | None = None, labels: str | None = None, mirrored: bool = False,
                 box_margin: float = 0.12, batch_size: int = 32, num_threads: int | None = 1):
        if labels is not None and labels not in LABEL_CONVENTIONS:
            raise ConfigError(f"labels must be one of {LABEL_CONVENTIONS} or None, got {labels!r}", field="labels")
        self.threshold = check_number(threshold, "threshold", minimum=0.0, maximum=1.0)
        self.mirrored = check_bool(mirrored, "mirrored")
        self.box_margin = check_number(box_margin, "box_margin", minimum=0.0, maximum=10.0)
        self.num_threads = None if num_threads is None else check_int(num_threads, "num_threads", minimum=1)
        self.pipeline = HandVisibilityPipeline(model=_as_model(model), device=device, dtype=dtype,
                                               batch_size=batch_size)
        self.net = self.pipeline.net
        self.labels = labels
        self.has_presence: bool | None = _model_has_presence(self.net)

    def detections(self, image_rgb: np.ndarray, results: Any) -> tuple[list[MediaPipeHand], list[Detection]]:
        """The parsed hands and one handvis Detection per hand (box from its landmarks)."""
        h, w = image_rgb.shape[:2]
        api, hands = parse_results(results)
        labels = self.labels or API_LABELS[api]
        dets = []
        for hand in hands:
            kp = hand.xyz[:, :2] * (w, h)  # (21, 2) px
            # detection_from_landmarks reads labels the mp.solutions way; mirrored=False = no swap afterwards
            label = hand.label if labels == "selfie" else ("Left" if hand.label.lower() == "right" else "Right")
            det = detection_from_landmarks(kp, label, hand.score, mirrored=False, box_margin=self.box_margin)
            det.extra.update(mediapipe_label=hand.label, mediapipe_api=api, labels=labels,
                             person_is_right=det.is_right != self.mirrored, z=hand.xyz[:, 2].copy())
            dets.append(det)
        return hands, dets

    def __call__(self, image_rgb: np.ndarray, results: Any, *, return_hands: bool = False):
        """Fill ``results`` in place (and return it; with ``return_hands``, ``(results, [HandResult])``).

        One forward pass for all hands of the frame.  A hand whose landmark box lies
        entirely outside the image gets visibility and presence 0 (with a warning).
        """
        check_image(image_rgb)
        hands, dets = self.detections(image_rgb, results)
        usable = []
        for i, d in enumerate(dets):
            try:
                validate_box(d.box, image_rgb.shape)
            except BoxError as exc:
                why = ("its joints are all outside the image" if "outside" in str(exc)
                       else "its landmarks give no usable box")
                warnings.warn(f"MediaPipe hand {i}: {exc}; {why}: visibility and presence 0", stacklevel=2)
                continue
            usable.append(i)
        with torch_threads(self.num_threads):
            predicted = self.pipeline.predict_detections([image_rgb], [[dets[i] for i in usable]])[0]
        by_index = dict(zip(usable, predicted))
        out = []
        for i, (hand, det) in enumerate(zip(hands, dets)):
            res = by_index.get(i)
            if res is None:  # nothing of the hand is in the frame
                zeros = np.zeros(NUM_JOINTS)
                res = HandResult(box=det.box.copy(), is_right=det.is_right, score=det.score, visibility=zeros,
                                 keypoints=det.keypoints, presence=zeros if self.has_presence else None,
                                 extra=dict(det.extra))
            if self.has_presence is None:
                self.has_presence = res.presence is not None
            res.extra["visible"] = res.visible(self.threshold)
            _write(hand.landmarks, res.visibility, res.presence)
            out.append(res)
        return (results, out) if return_hands else results


@contextlib.contextmanager
def torch_threads(n: int | None):
    """Run the block with ``n`` torch CPU threads (None: unchanged), then restore the old count."""
    old = torch.get_num_threads()
    if n is not None and n != old:
        torch.set_num_threads(int(n))
    try:
        yield
    finally:
        if torch.get_num_threads() != old:
            torch.set_num_threads(old)


def _write(landmarks: Sequence[Any], visibility: np.ndarray, presence: np.ndarray | None) -> None:
    for j, lm in enumerate(landmarks):
        lm.visibility = float(visibility[j])
        if presence is not None:
            lm.presence = float(presence[j])


def _as_model(model: Any) -> Any:
    if isinstance(model, torch.nn.Module):
        return model
    if isinstance(model, (str, Path)):
        return str(model)
    raise ConfigError(f"model must be a model name, a folder or a VisibilityNet, got {type(model).__name__}",
                      field="model")


def _model_has_presence(net: Any) -> bool | None:
    cfg = getattr(net, "config", None)
    return bool(cfg.presence) if cfg is not None and hasattr(cfg, "presence") else None  # None: learn on 1st call


@functools.lru_cache(maxsize=4)
def _default_instance(model: str, device: str) -> MediaPipeVisibility:
    return MediaPipeVisibility(model, device=device)


def add_visibility(image_rgb: np.ndarray, results: Any, *, model: Any = DEFAULT_MODEL, threshold: float = VISIBLE_THRESHOLD,
                   device: str = "cpu", return_hands: bool = False):
    """Fill MediaPipe results' landmark visibility/presence in place; returns ``results``.

    ``model`` given by name or path is loaded once and cached; a passed module is used as is.
    With ``return_hands=True`` returns ``(results, [HandResult])``.  See MediaPipeVisibility.
    """
    if isinstance(model, torch.nn.Module):
        addon = MediaPipeVisibility(model, device=device)
    else:
        addon = _default_instance(str(_as_model(model)), str(device))
    addon.threshold = check_number(threshold, "threshold", minimum=0.0, maximum=1.0)
    return addon(image_rgb, results, return_hands=return_hands)


# --------------------------------------------------------------------------- one pass

class OnePassTracker:
    """Landmarks AND visibility from one forward of the ported MediaPipe landmark network.

    On each frame every tracked hand is cropped with handvis's crop around its previous
    landmarks; one batched forward of the model's MediaPipe backbone gives the feature map
    (-> visibility/presence head) and MediaPipe's own landmark heads (-> 21 landmarks, hand
    flag), so visibility costs only the small head on top of landmark tracking.  MediaPipe
    itself (``detect``) only finds hands when none is tracked, or every ``redetect_every``
    frames.  Crops are axis-aligned (MediaPipe's own tracker rotates them upright), so
    landmarks are a little less precise on strongly rotated hands.

    Args:
        model: a VisibilityNet on MediaPipe's landmark network (the default "lite", or "synth").
        detect: ``detect(image_rgb) -> MediaPipe results`` (e.g. ``Hands().process``), used to
            find hands; its handedness sets each track's side.
        min_hand_flag: a track ends when MediaPipe's hand-flag head falls below this.
        redetect_every: also run ``detect`` every N frames to pick up new hands (0 = never).
        num_threads: torch CPU threads for the forward (see MediaPipeVisibility).
    """

    def __init__(self, model: Any = DEFAULT_MODEL, detect: Callable[[np.ndarray], Any] | None = None, *,
                 device: str = "cpu", threshold: float = VISIBLE_THRESHOLD, min_hand_flag: float = 0.5, redetect_every: int = 0,
                 labels: str | None = None, mirrored: bool = False, box_margin: float = 0.12,
                 num_threads: int | None = 1):
        self.addon = MediaPipeVisibility(model, device=device, threshold=threshold, labels=labels,
                                         mirrored=mirrored, box_margin=box_margin, num_threads=num_threads)
        self.net = self.addon.net
        backbone = getattr(self.net, "backbone", None)
        if not hasattr(backbone, "features_and_landmarks"):
            raise ConfigError("OnePassTracker needs a model on MediaPipe's landmark network (backbone mediapipe_joints "
                              "or mediapipe_hand, e.g. the default 'lite' or 'synth'), got "
                              f"{getattr(getattr(self.net, 'config', None), 'backbone', type(self.net).__name__)}",
                              field="model")
        if detect is not None and not callable(detect):
            raise ConfigError(f"detect must be a callable detect(image_rgb) -> MediaPipe results (e.g. "
                              f"mp.solutions.hands.Hands().process), got {type(detect).__name__}", field="detect")
        self.detect = detect
        self.min_hand_flag = check_number(min_hand_flag, "min_hand_flag", minimum=0.0, maximum=1.0)
        self.redetect_every = check_int(redetect_every, "redetect_every", minimum=0)
        self.frame = 0
        self.tracks: list[Detection] = []

    def reset(self) -> None:
        self.tracks, self.frame = [], 0

    def __call__(self, image_rgb: np.ndarray) -> list[HandResult]:
        """One frame -> tracked hands (keypoints from the ported network, visibility, presence)."""
        check_image(image_rgb)
        due = self.redetect_every > 0 and self.frame % self.redetect_every == 0
        if (not self.tracks or due) and self.detect is not None:
            _, dets = self.addon.detections(image_rgb, self.detect(image_rgb))
            self.tracks = [d for d in dets if _inside(d.box, image_rgb.shape)]
        self.frame += 1
        if not self.tracks:
            return []
        hands = self.predict(image_rgb, [d.box for d in self.tracks], [d.is_right for d in self.tracks],
                             extras=[d.extra for d in self.tracks])
        keep = [h for h in hands if h.extra["hand_flag"] >= self.min_hand_flag]
        self.tracks = []
        for h in keep:
            lo, hi = h.keypoints.min(0), h.keypoints.max(0)
            pad = self.addon.box_margin * max(float((hi - lo).max()), 1.0)
            box = np.concatenate([lo - pad, hi + pad])
            if _inside(box, image_rgb.shape):
                self.tracks.append(Detection(box, h.is_right, h.score, h.keypoints, extra=dict(h.extra)))
        return keep

    @torch.inference_mode()
    def predict(self, image_rgb: np.ndarray, boxes, is_right, extras: Sequence[dict] | None = None
                ) -> list[HandResult]:
        """One forward for hand boxes (N, 4) xyxy with sides (N,): landmarks + visibility + presence."""
        check_image(image_rgb)
        boxes, sides = boxes_and_sides(boxes, is_right)  # "left" is a left hand, never a true value
        if len(boxes) == 0:
            return []
        crops, windows = crop_hands(image_rgb, boxes, sides)
        net = self.net
        with torch_threads(self.addon.num_threads):
            x = to_tensor(crops).to(net.device, net.backbone_dtype)
            feats, heads = net.backbone.features_and_landmarks(x)
            outs = net.head_outputs(feats)
        vis = torch.sigmoid(outs["visible"].float()).cpu().numpy().astype(np.float64)
        pres = outs.get("presence")
        pres = None if pres is None else torch.sigmoid(pres.float()).cpu().numpy().astype(np.float64)
        lm = heads["landmarks"].float().cpu().numpy()  # (N, 21, 3) in 224-px units of the crop
        flag = heads["hand_flag"].float().cpu().numpy()
        out = []
        for i, win in enumerate(windows):
            # landmark units are edge-based (0..224 across the crop); crop pixels are centre-based
            uv = lm[i, :, :2] * (win.size / 224.0) - 0.5
            kp = crop_to_image(uv, win)
            extra = dict(extras[i]) if extras is not None else {}
            extra.update(hand_flag=float(flag[i]), source="handvis_one_pass")
            h = HandResult(box=boxes[i].copy(), is_right=bool(sides[i]), score=float(flag[i]), visibility=vis[i],
                           keypoints=kp, presence=None if pres is None else pres[i], extra=extra)
            h.extra["visible"] = h.visible(self.addon.threshold)
            out.append(h)
        return out


def _inside(box, shape) -> bool:
    try:
        validate_box(box, shape)
    except BoxError:
        return False
    return True
