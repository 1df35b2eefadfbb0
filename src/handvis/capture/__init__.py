"""``handvis capture``: 3D hands from synchronised, calibrated videos (see docs/capture.md).

    >>> from handvis.capture import run_capture
    >>> result = run_capture(["cam01.mp4", "cam02.mp4"], "Calib.qca.txt", "capture/")
    >>> result.points_3d.shape          # (frames, 2 hands, 21 joints, 3)

Modules, one step each: detect (per-view 2D), sync (frame offsets), body (3D body, sides),
associate (which detection is which hand, by geometry), filters (temporal), metrics, outputs,
run (the steps in order), cli (the verb).
"""
from __future__ import annotations

from handvis.capture.run import CaptureResult, reconstruct, run_capture

__all__ = ["run_capture", "reconstruct", "CaptureResult"]
