"""21 2D keypoints from WiLoR (optional; through the ``wilor-mini`` package).

WiLoR regresses MANO parameters; turning them into joints needs the MANO hand model
``MANO_RIGHT.pkl``, which is under the MANO licence and cannot be shipped: register at
https://mano.is.tue.mpg.de, download "Models & Code" and pass the file's path (or put it
in handvis's cache folder). Without it this source raises WeightsNotFoundError.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from handvis.errors import WeightsNotFoundError
from handvis.detectors.base import Detection, cache_dir

MANO_HINT = ("WiLoR keypoints need the licensed MANO hand model MANO_RIGHT.pkl: register at "
             "https://mano.is.tue.mpg.de, download 'Models & Code', and pass --mano PATH or copy it to {cache}.")
INSTALL_HINT = "WiLoR keypoints need the wilor-mini package (`pip install wilor-mini`) and its dependencies"


def find_mano(path: str | Path | None = None) -> Path:
    """Locate MANO_RIGHT.pkl (explicit path, else handvis's cache) or raise WeightsNotFoundError."""
    hint = MANO_HINT.format(cache=cache_dir() / "mano" / "MANO_RIGHT.pkl")
    if path is not None:
        p = Path(path).expanduser()
        if p.is_dir():
            p = p / "MANO_RIGHT.pkl"
        if p.is_file():
            return p
        raise WeightsNotFoundError(f"MANO_RIGHT.pkl not found. {hint}", path=p)
    for cand in (cache_dir() / "mano" / "MANO_RIGHT.pkl", cache_dir() / "MANO_RIGHT.pkl"):
        if cand.is_file():
            return cand
    raise WeightsNotFoundError(f"MANO_RIGHT.pkl not found. {hint}")


class WiLoRKeypoints:
    """``source(image_rgb, detections) -> [(21, 2) keypoints]`` from WiLoR on the given boxes.

    Args:
        mano: path to MANO_RIGHT.pkl (or its folder); None looks in the cache.
        device, dtype: passed to wilor-mini's pipeline.
    """

    def __init__(self, mano: str | Path | None = None, *, device: str = "cpu", dtype=None):
        self.mano_path = find_mano(mano)  # first: the licensed file is the usual blocker
        try:
            from wilor_mini.pipelines.wilor_hand_pose3d_estimation_pipeline import (  # noqa: PLC0415
                WiLorHandPose3dEstimationPipeline,
            )
        except ImportError as exc:
            raise ImportError(f"{INSTALL_HINT} ({exc})") from None
        import torch  # noqa: PLC0415

        self._pipe = WiLorHandPose3dEstimationPipeline(device=torch.device(device), dtype=dtype or torch.float32)
        if not hasattr(self._pipe, "predict_with_bboxes"):
            raise ImportError("this wilor-mini version has no predict_with_bboxes; upgrade wilor-mini")

    def __call__(self, image_rgb: np.ndarray, detections: Sequence[Detection]) -> list[np.ndarray | None]:
        if not detections:
            return []
        boxes = np.stack([d.box for d in detections]).astype(np.float32)
        sides = np.array([1.0 if d.is_right else 0.0 for d in detections], dtype=np.float32)
        # WiLoR was trained on BGR-ordered crops through OpenCV (the published HVD passes RGB; see reference).
        bgr = np.ascontiguousarray(image_rgb[..., ::-1])
        outputs = self._pipe.predict_with_bboxes(bgr, boxes, sides)
        out: list[np.ndarray | None] = []
        for o in outputs:
            kp = o.get("wilor_preds", {}).get("pred_keypoints_2d") if isinstance(o, dict) else None
            out.append(None if kp is None else np.asarray(kp, dtype=np.float64).reshape(21, 2))
        # wilor-mini returns one result per box in order; pad if it dropped any.
        out += [None] * (len(detections) - len(out))
        return out[: len(detections)]
