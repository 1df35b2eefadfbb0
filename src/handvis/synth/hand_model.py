"""A kinematic adult hand: skeleton, bone lengths, joint limits, poses and its surface.

Hand frame (metres), for a right hand: origin at the wrist joint, +y distal (along
the middle finger), +z palmar (out of the palm), +x radial (towards the thumb). This
is right-handed; a left hand is the mirror image (x -> -x).

Joints are in handvis order (0 wrist, 1-4 thumb CMC/MCP/IP/tip, 5-8 index MCP/PIP/DIP/tip,
...). A pose is a (5, 4) array of angles in radians, one row per finger
(thumb, index, middle, ring, pinky):
- fingers: (MCP flexion, MCP abduction, PIP flexion, DIP flexion);
- thumb: (CMC spread in the palm plane, CMC elevation out of the palm plane,
  MCP flexion, IP flexion).
Flexion bends a segment towards the palm side of the finger; negative = hyperextension.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from handvis.joints import FINGERS, NUM_JOINTS

FINGER_ORDER: tuple[str, ...] = tuple(FINGERS)  # thumb, index, middle, ring, pinky

# Wrist -> MCP (metacarpal) lengths and the lateral position of each MCP, metres.
# Index..pinky metacarpals of an adult (~ 65-72 mm from the wrist crease centre).
METACARPAL_LENGTH: dict[str, float] = {"index": 0.071, "middle": 0.070, "ring": 0.066, "pinky": 0.061}
MCP_X: dict[str, float] = {"index": 0.024, "middle": 0.004, "ring": -0.015, "pinky": -0.031}
# The metacarpal heads form a transverse arch: ring and pinky sit a little palmar.
MCP_Z: dict[str, float] = {"index": 0.0, "middle": 0.0, "ring": 0.002, "pinky": 0.005}
# Rest direction of each finger in the palm plane, radians from +y towards +x (radial).
FINGER_SPLAY: dict[str, float] = {"index": 0.12, "middle": 0.0, "ring": -0.10, "pinky": -0.22}

# Phalanx lengths (proximal, middle, distal-to-tip), metres. The thumb row is
# (metacarpal CMC->MCP, proximal MCP->IP, distal IP->tip).
PHALANX_LENGTH: dict[str, tuple[float, float, float]] = {
    "thumb": (0.044, 0.032, 0.027),
    "index": (0.042, 0.025, 0.021),
    "middle": (0.046, 0.028, 0.022),
    "ring": (0.043, 0.027, 0.022),
    "pinky": (0.034, 0.020, 0.020),
}
THUMB_CMC = np.array([0.021, 0.020, 0.011])  # CMC joint position in the hand frame

WRIST_RADIUS = 0.020
# Surface radius (21,) at each joint in handvis order, metres.
JOINT_RADIUS = np.array([
    WRIST_RADIUS,
    0.0150, 0.0112, 0.0100, 0.0086,  # thumb CMC, MCP, IP, tip
    0.0100, 0.0089, 0.0078, 0.0069,  # index MCP, PIP, DIP, tip
    0.0104, 0.0092, 0.0081, 0.0071,  # middle
    0.0097, 0.0086, 0.0076, 0.0067,  # ring
    0.0086, 0.0076, 0.0068, 0.0060,  # pinky
])

# Joint limits (radians), rows as in a pose: (low, high) per column.
FINGER_LIMITS = np.array([[-0.35, 1.60], [-0.30, 0.30], [0.0, 1.90], [-0.10, 1.40]])
THUMB_LIMITS = np.array([[0.05, 1.10], [0.0, 1.25], [-0.20, 1.00], [-0.35, 1.40]])
JOINT_LIMITS = np.stack([THUMB_LIMITS] + [FINGER_LIMITS] * 4)  # (5, 4, 2)

# Part ids of the hand's own surface pieces (the renderer adds offsets for other hands).
# The segment that ends at joint j has id j (1..20); the rest are below.
PART_PALM = 21
PART_FOREARM = 22
PART_HYPOTHENAR = 23
PART_WRIST = 24
HAND_PART_MAX = 31


@dataclass(frozen=True)
class HandPose:
    """Joint angles (5, 4) in radians (see module doc), a size factor and a name."""

    angles: np.ndarray
    scale: float = 1.0
    name: str = "custom"


@dataclass(frozen=True)
class HandSkeleton:
    """Forward kinematics result in the hand frame.

    joints (21, 3) metres; radius (21,) surface radius at each joint; palmar (21, 3)
    unit vector towards the palm side of the segment ending at each joint (the wrist row
    is the palm normal); direction (21, 3) unit direction of that segment.
    """

    joints: np.ndarray
    radius: np.ndarray
    palmar: np.ndarray
    direction: np.ndarray
    is_right: bool
    scale: float


@dataclass(frozen=True)
class Surface:
    """The hand's closed surface as primitives in the hand frame (metres).

    cones: (N,) records of tapered capsules: a (N,3), b (N,3), ra (N,), rb (N,),
    part (N,) int, palmar (N,3), nail (N,) bool (distal segments carry a nail).
    ellipsoids: center (M,3), A (M,3,3) mapping the unit sphere onto it, part (M,).
    """

    cone_a: np.ndarray
    cone_b: np.ndarray
    cone_ra: np.ndarray
    cone_rb: np.ndarray
    cone_part: np.ndarray
    cone_palmar: np.ndarray
    cone_nail: np.ndarray
    ell_center: np.ndarray
    ell_A: np.ndarray
    ell_part: np.ndarray
    ell_palmar: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _flex(d: np.ndarray, p: np.ndarray, angle: float) -> tuple[np.ndarray, np.ndarray]:
    """Rotate the (direction, palmar) pair about their common normal: bends d towards p."""
    c, s = np.cos(angle), np.sin(angle)
    return c * d + s * p, c * p - s * d


def _abduct(d: np.ndarray, p: np.ndarray, angle: float) -> np.ndarray:
    """Rotate d about p (sideways swing of a finger)."""
    side = np.cross(d, p)  # +x (radial) for a finger pointing +y with palm +z
    return np.cos(angle) * d + np.sin(angle) * side


def forward_kinematics(pose: HandPose, is_right: bool = True) -> HandSkeleton:
    """Joint positions (21, 3) in the hand frame for ``pose`` (see module doc)."""
    ang = np.clip(np.asarray(pose.angles, float), JOINT_LIMITS[..., 0], JOINT_LIMITS[..., 1])
    joints = np.zeros((NUM_JOINTS, 3))
    radius = JOINT_RADIUS.copy()
    palmar = np.zeros((NUM_JOINTS, 3))
    direction = np.zeros((NUM_JOINTS, 3))
    palmar[0] = (0.0, 0.0, 1.0)
    direction[0] = (0.0, 1.0, 0.0)
    z = np.array([0.0, 0.0, 1.0])
    for f, name in enumerate(FINGER_ORDER):
        chain = FINGERS[name]
        lengths = PHALANX_LENGTH[name]
        if name == "thumb":
            spread, elev, mcp, ip = ang[f]
            # In the palm plane the thumb points radially-distally; elevation lifts it palmar.
            d = np.array([np.sin(0.25 + spread), np.cos(0.25 + spread), 0.0])
            d = np.cos(elev) * d + np.sin(elev) * z
            # The thumb's palmar side faces the fingers (ulnar) and turns palmar as it opposes.
            towards = _unit(np.array([-1.0, 0.15, 0.5 + 0.9 * elev]))
            p = _unit(towards - d * (towards @ d))
            base = THUMB_CMC.copy()
            flex = (0.0, mcp, ip)
        else:
            mcp, abd, pip, dip = ang[f]
            base = np.array([MCP_X[name], 0.0, MCP_Z[name]])
            base[1] = np.sqrt(METACARPAL_LENGTH[name] ** 2 - base[0] ** 2)
            splay = FINGER_SPLAY[name]
            d = np.array([np.sin(splay), np.cos(splay), 0.0])
            p = z.copy()
            d = _abduct(d, p, abd)
            flex = (mcp, pip, dip)
        joints[chain[0]] = base
        direction[chain[0]] = _unit(base)
        palmar[chain[0]] = p
        pos = base
        for k in range(3):
            d, p = _flex(d, p, flex[k])
            pos = pos + lengths[k] * d
            joints[chain[k + 1]] = pos
            palmar[chain[k + 1]] = p
            direction[chain[k + 1]] = d
    s = float(pose.scale)
    joints *= s
    radius *= s
    if not is_right:
        mirror = np.array([-1.0, 1.0, 1.0])
        joints, palmar, direction = joints * mirror, palmar * mirror, direction * mirror
    return HandSkeleton(joints, radius, palmar, direction, is_right, s)


def hand_surface(skel: HandSkeleton, forearm: bool = True) -> Surface:
    """Tapered capsules along every bone plus a filled palm, wrist and (optionally) forearm."""
    J, r, s = skel.joints, skel.radius, skel.scale
    mirror = np.array([1.0 if skel.is_right else -1.0, 1.0, 1.0])
    a, b, ra, rb, part, palm_dir, nail = [], [], [], [], [], [], []

    def cone(p0, p1, r0, r1, pid, pal, has_nail=False):
        a.append(p0), b.append(p1), ra.append(r0), rb.append(r1)
        part.append(pid), palm_dir.append(pal), nail.append(has_nail)

    up = np.array([0.0, 0.0, 1.0])
    for name in FINGER_ORDER:
        chain = FINGERS[name]
        for k in range(3):
            j0, j1 = chain[k], chain[k + 1]
            end = J[j1]
            if k == 2:  # the tip keypoint is the end of the surface, so the cap centre sits back by r
                end = J[j1] - skel.direction[j1] * r[j1]
            r0 = r[j0] if not (name == "thumb" and k == 0) else r[j0] * 1.05
            cone(J[j0], end, r0, r[j1], j1, skel.palmar[j1], k == 2)
            if k in (1, 2):  # knuckle bumps at PIP/DIP (thumb MCP/IP)
                cone(J[j0], J[j0], r[j0] * 1.07, r[j0] * 1.07, j1, skel.palmar[j1])
        if name == "thumb":
            # Thenar eminence: the fleshy base of the thumb, from near the wrist to the thumb MCP.
            cone(s * mirror * np.array([0.006, 0.012, 0.006]), J[chain[1]] * 0.55 + J[chain[0]] * 0.45,
                 0.017 * s, 0.014 * s, chain[0], up)
        else:
            # Metacarpal: from the carpus to the knuckle, thick enough to fill the palm.
            base = s * mirror * np.array([MCP_X[name] * 0.45, 0.012, -0.002])
            cone(base, J[chain[0]], 0.0125 * s, r[chain[0]] * 1.08, chain[0], up)
    # Ulnar edge of the palm (hypothenar) and the wrist, across.
    cone(s * mirror * np.array([-0.022, 0.010, 0.003]), s * mirror * np.array([-0.030, 0.050, 0.002]),
         0.0135 * s, 0.011 * s, PART_HYPOTHENAR, up)
    # Palm: a flattened ellipsoid filling the space between the metacarpals; the wrist: a
    # flatter, narrower one bridging palm and forearm.
    ell_c = [s * mirror * np.array([-0.003, 0.038, 0.0015]), s * mirror * np.array([0.0, 0.004, -0.001])]
    ell_A = [np.diag(mirror) @ np.diag([0.034, 0.036, 0.0125]) * s, np.diag(mirror) @ np.diag([0.028, 0.02, 0.0165]) * s]
    ell_part = [PART_PALM, PART_WRIST]
    ell_pal = [up, up]
    if forearm:
        # Forearm: a tapered capsule from inside the wrist to the elbow, thickening towards it.
        cone(s * np.array([0.0, -0.004, -0.001]), s * np.array([0.0, -0.30, -0.002]),
             0.0205 * s, 0.031 * s, PART_FOREARM, up)
    return Surface(
        np.array(a, float), np.array(b, float), np.array(ra, float), np.array(rb, float),
        np.array(part, int), np.array(palm_dir, float), np.array(nail, bool),
        np.array(ell_c, float), np.array(ell_A, float), np.array(ell_part, int), np.array(ell_pal, float),
    )


def adjacent_parts(j: int) -> frozenset[int]:
    """Part ids that enclose joint ``j`` itself: covering by these within a radius is not occlusion."""
    if j == 0:
        return frozenset({1, 5, 9, 13, 17, PART_PALM, PART_FOREARM, PART_HYPOTHENAR, PART_WRIST})
    parts = {j}
    if j not in (4, 8, 12, 16, 20):
        parts.add(j + 1)
    if j in (1, 5, 9, 13, 17):
        parts |= {PART_PALM, PART_WRIST, PART_HYPOTHENAR}
    if j == 2:
        parts.add(PART_PALM)
    return frozenset(parts)


# ---------------------------------------------------------------------------------- poses
# Preset angle tables (rows thumb, index, middle, ring, pinky; columns as in the module doc).
PRESETS: dict[str, np.ndarray] = {
    "open": np.array([[0.85, 0.25, 0.10, 0.10], [0.0, 0.15, 0.05, 0.05], [0.0, 0.0, 0.05, 0.05],
                      [0.0, -0.10, 0.05, 0.05], [0.0, -0.22, 0.05, 0.05]]),
    "relaxed": np.array([[0.55, 0.45, 0.25, 0.30], [0.35, 0.05, 0.45, 0.30], [0.40, 0.0, 0.55, 0.35],
                         [0.45, -0.05, 0.60, 0.35], [0.50, -0.10, 0.60, 0.35]]),
    "fist": np.array([[0.25, 0.75, 0.55, 0.55], [1.50, 0.0, 1.75, 1.10], [1.55, 0.0, 1.80, 1.10],
                      [1.55, 0.0, 1.80, 1.05], [1.50, -0.05, 1.75, 1.05]]),
    "point": np.array([[0.30, 0.70, 0.55, 0.50], [0.05, 0.05, 0.05, 0.05], [1.50, 0.0, 1.75, 1.10],
                       [1.55, 0.0, 1.80, 1.05], [1.50, -0.05, 1.75, 1.05]]),
    "pinch": np.array([[0.45, 0.95, 0.30, 0.25], [0.75, 0.05, 0.75, 0.45], [0.35, 0.0, 0.45, 0.30],
                       [0.45, -0.05, 0.55, 0.35], [0.55, -0.12, 0.60, 0.40]]),
    "grasp": np.array([[0.40, 1.00, 0.35, 0.30], [0.85, 0.05, 1.05, 0.60], [0.90, 0.0, 1.10, 0.60],
                       [0.95, -0.05, 1.10, 0.60], [1.00, -0.10, 1.05, 0.60]]),
    "victory": np.array([[0.30, 0.70, 0.55, 0.50], [0.05, 0.22, 0.05, 0.05], [0.05, -0.10, 0.05, 0.05],
                         [1.55, 0.0, 1.80, 1.05], [1.50, -0.05, 1.75, 1.05]]),
}
POSE_KINDS: tuple[str, ...] = tuple(PRESETS) + ("random",)
_POSE_WEIGHTS = np.array([0.18, 0.16, 0.14, 0.10, 0.12, 0.14, 0.04, 0.12])


def sample_pose(rng: np.random.Generator, kind: str | None = None) -> HandPose:
    """A random pose: a preset with jitter, or uniformly random within the joint limits.

    kind: one of POSE_KINDS (open, relaxed, fist, point, pinch, grasp, victory, random) or
    None to draw one (presets are weighted towards the common open/relaxed/grasp hands).
    """
    if kind is None:
        kind = POSE_KINDS[int(rng.choice(len(POSE_KINDS), p=_POSE_WEIGHTS / _POSE_WEIGHTS.sum()))]
    lo, hi = JOINT_LIMITS[..., 0], JOINT_LIMITS[..., 1]
    if kind == "random":
        angles = rng.uniform(lo, hi)
        # The DIP mostly follows the PIP (tendon coupling): keep DIP ~ 2/3 PIP.
        angles[1:, 3] = np.clip(0.67 * angles[1:, 2] + rng.normal(0, 0.15, 4), lo[1:, 3], hi[1:, 3])
    elif kind in PRESETS:
        angles = PRESETS[kind] + rng.normal(0.0, 0.09, (5, 4))
        angles[1:, 1] = PRESETS[kind][1:, 1] + rng.normal(0.0, 0.04, 4)
    else:
        raise ValueError(f"unknown pose kind {kind!r}; expected one of {POSE_KINDS}")
    angles = np.clip(angles, lo, hi)
    scale = float(np.clip(rng.normal(1.0, 0.06), 0.84, 1.16))
    return HandPose(angles, scale, kind)


def pose_preset(name: str, scale: float = 1.0) -> HandPose:
    """The exact preset ``name`` without jitter (for tests and figures)."""
    return HandPose(PRESETS[name].copy(), scale, name)
