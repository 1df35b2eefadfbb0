"""How much each view's joint counts in capture's triangulation: visibility, and each camera's own noise.

Two things make a view's 2D joint less trustworthy than another's, and capture weights by both:

- the joint is hidden in that view (the visibility model's probability p): ``visibility_weight``;
- the camera is worse (blur, compression, distortion left after calibration, a small hand, an
  imperfect extrinsic) at that joint. No model knows this, but the recording does: the
  leave-one-view-out residual of camera v's joint j (the other views' triangulation projected into v)
  is large when v is noisy there. ``CameraNoise`` is the median of those residuals of each
  camera and joint, fitted on one half of the frames (``fit_frames``) so that the other half can judge
  it. Weighting by its inverse square is the usual inverse-variance weighting of least squares.

Measured on the real recordings (benchmarks/capture.py, held-out frames): the cameras of
caliscope-charuco differ 2x (4.1 to 8.5 px median), and there the camera noise times visibility lowers
the leave-one-view-out median from 6.33 px (uniform) to 6.10 px, as low as the oracle's; pose2sim-demo's
differ too (9 to 17 px) and it gains a little (12.38 -> 12.21 px, a third of the oracle's gain); on the
same footage resampled to 10 and 6 fps (16 and 10 frames) what one half of the frames says does not
hold on the other, and it loses (12.46 -> 13.09 px at 10 fps). So ``--weights auto``
(``run.reconstruct``) compares uniform, visibility and this on the held-out frames and keeps the best.
"""
from __future__ import annotations

import numpy as np

__all__ = ["VISIBILITY_FLOOR", "visibility_weight", "CameraNoise", "fit_frames", "MIN_RESIDUALS"]

# The weight of a joint the model calls certainly hidden, relative to a visible one. Measured with
# benchmarks/capture.py (leave-one-view-out median, visibility weights against uniform and the oracle):
# a floor of 0.05 (the probability used as it is) gained 14 % of the oracle's gain on caliscope-charuco
# and lost 0.8 px on pose2sim-demo; 0.3 gains 41 % there and loses 0.7 px. The model's probabilities on
# real hands are off by about 0.12 on average (expected calibration error): a probability of 0.05 is not
# evidence enough to cut a view's say in a joint 20-fold.
VISIBILITY_FLOOR = 0.3

# A camera's joint needs this many residuals for a median of its own; with fewer it takes the camera's
# median over all joints (and a camera with fewer than this in all takes the recording's median).
MIN_RESIDUALS = 20


def visibility_weight(visibility: np.ndarray) -> np.ndarray:
    """Triangulation weight of each view's joint from its visibility probability: floor + (1 - floor) p."""
    return VISIBILITY_FLOOR + (1.0 - VISIBILITY_FLOOR) * np.clip(visibility, 0.0, 1.0)


def fit_frames(num_frames: int) -> np.ndarray:
    """(F,) bool: the frames the camera noise is fitted on (every other frame, from the first); the
    others judge it."""
    return np.arange(num_frames) % 2 == 0


class CameraNoise:
    """Each camera's noise at each joint, from leave-one-view-out residuals; a weight function for
    ``run.reconstruct(weights=...)``.

    leave_one_out (F, V, H, 21) px: a uniform reconstruction's residuals (NaN where a joint has
    fewer than 3 views); frames (F,) bool: which frames to fit on. ``sigma`` (V, 21) px.
    Called as ``(points_2d (F, H, V, 21, 2), visibility (F, H, V, 21), rig) -> (F, H, V, 21)``:
    visibility_weight(p) x (median sigma / sigma[v, j])^2.
    """

    __name__ = "visibility x camera noise"

    def __init__(self, leave_one_out: np.ndarray, frames: np.ndarray):
        loo = np.asarray(leave_one_out, float)[np.asarray(frames, bool)]       # (F', V, H, 21)
        V, J = loo.shape[1], loo.shape[3]
        per_joint = np.moveaxis(loo, 1, 0).transpose(0, 3, 1, 2).reshape(V, J, -1)  # (V, 21, F'H)
        counts = np.isfinite(per_joint).sum(-1)
        finite = np.isfinite(loo)
        overall = float(np.nanmedian(loo)) if finite.any() else 1.0
        sigma = np.full((V, J), overall)
        self.camera_learned = counts.sum(1) >= MIN_RESIDUALS                   # (V,) a median of its own
        for v in range(V):
            own = per_joint[v]
            if self.camera_learned[v]:
                sigma[v] = np.nanmedian(own)
            for j in np.flatnonzero(counts[v] >= MIN_RESIDUALS):
                sigma[v, j] = np.nanmedian(own[j])
        self.sigma = np.maximum(sigma, 0.5)          # below half a pixel is rounding, not a better camera
        self.counts = counts
        # no camera with residuals enough (no joint seen by 3 or more views, e.g. two cameras, or a few
        # frames): nothing was learned, every camera's noise is the same and the weights are visibility's
        self.learned = bool(self.camera_learned.any())

    def __call__(self, points_2d: np.ndarray, visibility: np.ndarray, rig=None) -> np.ndarray:
        scale = (np.median(self.sigma) / self.sigma) ** 2                      # (V, 21)
        return visibility_weight(np.nan_to_num(visibility, nan=0.0)) * scale[None, None]

    def describe(self, names) -> str:
        if not self.learned:
            why = ("no joint of the fitted frames is seen by 3 or more views" if not self.counts.any() else
                   f"fewer than {MIN_RESIDUALS} leave-one-view-out residuals per camera on the fitted frames")
            return f"camera noise: not learned ({why}); its weights are visibility's"
        per_camera = np.median(self.sigma, axis=1)
        return "camera noise (median leave-one-view-out px over joints, fitted on every other frame): " + ", ".join(
            f"{n} {s:.1f}" if ok else f"{n} {s:.1f} (too few residuals: the recording's)"
            for n, s, ok in zip(names, per_camera, self.camera_learned))
