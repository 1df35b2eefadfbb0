"""WiLoR's YOLO hand detector (``detector.pt``) through ultralytics (``pip install handvis[detect]``).

The weights are WiLoR's (HF ``warmshao/WiLoR-mini``, ``pretrained_models/detector.pt``,
CC-BY-NC-ND). Class 1 is a right hand, class 0 a left hand.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from handvis.detectors.base import Detection, cache_dir, resolve_weight_file

INSTALL_HINT = "the YOLO detector needs ultralytics; install it with `pip install handvis[detect]`"
WEIGHT_HINT = ("Get it with `handvis download detector.pt` or from the Hugging Face repo warmshao/WiLoR-mini "
               "(pretrained_models/detector.pt), or pass its path.")


def ultralytics_available() -> bool:
    """True when ultralytics can be imported (without importing it)."""
    import importlib.util  # noqa: PLC0415

    return importlib.util.find_spec("ultralytics") is not None


class YoloHandDetector:
    """``detector(image_rgb) -> [Detection]`` with WiLoR's YOLO model.

    Args:
        weights: path to detector.pt; None resolves it through handvis's weights cache.
        conf: ultralytics' confidence threshold (the pipeline filters again at its own conf).
        device: torch device string for ultralytics.
        hvd_rgb_quirk: feed RGB as the published Hand Visibility Detector does (to reproduce
            its boxes); the default feeds BGR, which is what ultralytics expects.
    """

    def __init__(self, weights: str | Path | None = None, *, conf: float = 0.3, device: str = "cpu",
                 hvd_rgb_quirk: bool = False):
        # The package first: without it the weights are of no use, and looking for them may mean a download.
        if not ultralytics_available():
            raise ImportError(f"{INSTALL_HINT} (it is not installed)")
        path = resolve_weight_file("detector.pt", weights, hint=WEIGHT_HINT)
        # ultralytics writes a settings file at import time; keep it inside handvis's cache.
        os.environ.setdefault("YOLO_CONFIG_DIR", str(cache_dir() / "ultralytics"))
        Path(os.environ["YOLO_CONFIG_DIR"]).mkdir(parents=True, exist_ok=True)
        try:
            from ultralytics import YOLO  # noqa: PLC0415 (optional dependency)
        except ImportError as exc:
            raise ImportError(f"{INSTALL_HINT} ({exc})") from None
        self.model = YOLO(str(path))
        self.conf = float(conf)
        self.device = device
        self.hvd_rgb_quirk = bool(hvd_rgb_quirk)

    def __call__(self, image_rgb: np.ndarray, name: str | None = None) -> list[Detection]:
        # ultralytics treats numpy arrays as BGR (OpenCV order): convert at this edge.
        arr = image_rgb if self.hvd_rgb_quirk else image_rgb[..., ::-1]
        res = self.model.predict(np.ascontiguousarray(arr), conf=self.conf, device=self.device, verbose=False)[0]
        boxes = res.boxes
        if boxes is None or len(boxes) == 0:
            return []
        xyxy = boxes.xyxy.detach().cpu().numpy().astype(np.float64)
        cls = boxes.cls.detach().cpu().numpy()
        conf = boxes.conf.detach().cpu().numpy()
        return [Detection(box=b, is_right=int(c) == 1, score=float(s), extra={"source": "yolo"})
                for b, c, s in zip(xyxy, cls, conf)]
