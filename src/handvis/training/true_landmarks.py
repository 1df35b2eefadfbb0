"""Training features on the true 3D joints (``data.landmarks: true_3d | both``).

The joint-token backbone builds its geometry on the landmark network's own joints.  On the
renders those are far off (median 0.45 of the wrist-to-middle-knuckle length, against
0.12-0.28 on real hands the network finds; ``benchmarks/landmark_error.py``), so a head trained
on them alone learns that geometry says little.  Here the training cache can be built on the
renders' true joints instead, jittered by the size of the real error, so that the head learns
to read the geometry that real images give it.
"""
from __future__ import annotations

import warnings
from typing import Sequence

import torch

from handvis.errors import ConfigError
from handvis.models.joint_tokens import jitter_landmarks


def check_true_joints(dataset, root) -> None:
    """Refuse true-landmark training on a dataset without 3D joints (it would silently train on the
    predicted ones twice); warn when only some hands have them."""
    records = getattr(dataset, "records", [])
    have = sum(getattr(r, "depth", None) is not None for r in records)
    if have == 0:
        raise ConfigError(f"needs 3D joints (joints_3d and K in each annotation, which `handvis synth` writes); "
                          f"none of the {len(records)} training hands under {root} has them: re-render, or set "
                          "data.landmarks=predicted", field="data.landmarks")
    if have < len(records):
        warnings.warn(f"data.landmarks: {len(records) - have} of {len(records)} training hands have no 3D joints; "
                      "their true-landmark copy uses the predicted landmarks", stacklevel=2)


def true_landmark_features(net, noise: Sequence[float], seed: int, device, *, first_copy: int = 0):
    """(batch, copy) -> features built on the batch's true 3D joints, jittered (see ``data.landmarks``),
    for copies from ``first_copy`` on; the earlier copies get the backbone's own features.
    """
    backbone = net.backbone
    if not getattr(backbone, "accepts_landmarks", False):
        raise ConfigError(f"data.landmarks: true_3d needs a joint-token backbone (mediapipe_joints), not "
                          f"{type(backbone).__name__}", field="data.landmarks")

    def features(batch: dict, copy: int) -> torch.Tensor:
        if copy < first_copy:
            return net.features(batch["image"])
        points = jitter_landmarks(batch["keypoints_3d"], batch["ids"], xy=noise[0], z=noise[1], seed=seed)
        return backbone.features_and_landmarks(batch["image"].to(device), landmarks=points.to(device))[0]

    return features
