"""The 21-joint hand layout used everywhere in handvis, and converters from other orders.

Order (OpenPose / COCO-WholeBody / HInt): 0 wrist; 1-4 thumb (CMC, MCP, IP, tip);
5-8 index (MCP, PIP, DIP, tip); 9-12 middle; 13-16 ring; 17-20 pinky.
Converters for other orders live here and nowhere else.
"""
from __future__ import annotations

import numpy as np

NUM_JOINTS = 21
# The probability at or above which a joint is called visible (the paper's F1@0.5), the default everywhere.
VISIBLE_THRESHOLD = 0.5

FINGERS: dict[str, tuple[int, int, int, int]] = {
    "thumb": (1, 2, 3, 4),
    "index": (5, 6, 7, 8),
    "middle": (9, 10, 11, 12),
    "ring": (13, 14, 15, 16),
    "pinky": (17, 18, 19, 20),
}

JOINT_NAMES: tuple[str, ...] = (
    "wrist",
    "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip",
    "index_mcp", "index_pip", "index_dip", "index_tip",
    "middle_mcp", "middle_pip", "middle_dip", "middle_tip",
    "ring_mcp", "ring_pip", "ring_dip", "ring_tip",
    "pinky_mcp", "pinky_pip", "pinky_dip", "pinky_tip",
)

# (parent, child) pairs: each finger is a chain from the wrist.
BONES: tuple[tuple[int, int], ...] = tuple(
    pair for chain in FINGERS.values() for pair in zip((0,) + chain[:-1], chain)
)

# PARENT[j] is the joint that j hangs from (-1 for the wrist).
PARENT: tuple[int, ...] = tuple([-1] + [p for p, _ in sorted(BONES, key=lambda b: b[1])])

FINGERTIPS: tuple[int, ...] = (4, 8, 12, 16, 20)

# MANO's 16 joints followed by the 5 fingertip vertices (thumb, index, middle, ring, pinky)
# -> handvis order. Used by WiLoR/HaMeR (`mano_to_openpose`) and HO3D (`jointsMapManoToSimple`).
MANO_TO_OPENPOSE: tuple[int, ...] = (0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20)

# MANO's 15 pose joints (index, middle, pinky, ring, thumb; 3 each) -> handvis joint index.
MANO_POSE_TO_OPENPOSE: tuple[int, ...] = (5, 6, 7, 9, 10, 11, 17, 18, 19, 13, 14, 15, 1, 2, 3)


def from_mano(x: np.ndarray, axis: int = -2) -> np.ndarray:
    """Reorder an array whose ``axis`` holds 21 joints in MANO(+tips) order into handvis order."""
    return np.take(np.asarray(x), MANO_TO_OPENPOSE, axis=axis)

