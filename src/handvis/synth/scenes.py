"""Scene building: the hand's surface as primitives, random and held objects, occluders, hand placement.

Frames: the hand frame of :mod:`handvis.synth.hand_model`; a hand is placed in the world
by X_world = R X_hand + T. Part ids follow :mod:`handvis.synth.labels`.
"""
from __future__ import annotations

import numpy as np

import handvis.synth.hand_model as hm
from handvis.triangulation.camera import Camera
from handvis.geometry import random_rotation
from handvis.synth.appearance import object_material
from handvis.synth.labels import SECOND_HAND_BASE
from handvis.synth.primitives import Box, Cone, Cylinder, Ellipsoid, Material, Primitive, Scene
from handvis.synth.render import NEAR

__all__ = ["hand_scene", "random_object", "held_object", "random_occluders", "place_hand", "forearm_fits"]


def hand_scene(skel: hm.HandSkeleton, R: np.ndarray, T: np.ndarray, skin: np.ndarray,
               part_offset: int = 0, forearm: bool = True) -> Scene:
    """The hand's surface placed in the world: X_world = R X_hand + T.

    skin (3, 3): back-of-hand, palm and nail colours (appearance.random_skin); part ids are
    the hand's own plus ``part_offset`` (SECOND_HAND_BASE for a second hand).
    """
    surf = hm.hand_surface(skel, forearm=forearm)
    tones = skin[1:]
    prims: list[Primitive] = []
    for a, b, ra, rb, pid, pal, nail in zip(surf.cone_a, surf.cone_b, surf.cone_ra, surf.cone_rb,
                                            surf.cone_part, surf.cone_palmar, surf.cone_nail):
        mat = Material(skin[0], int(pid) + part_offset, spec=0.12, shininess=14.0, skin=tones,
                       palmar=pal, nail=bool(nail))
        prims.append(Cone(a, b, float(ra), float(rb), mat))
    for c, A, pid, pal in zip(surf.ell_center, surf.ell_A, surf.ell_part, surf.ell_palmar):
        mat = Material(skin[0], int(pid) + part_offset, spec=0.1, shininess=12.0, skin=tones, palmar=pal)
        prims.append(Ellipsoid(c, A, mat))
    return Scene(prims).transformed(R, T)


def random_object(rng: np.random.Generator, centre: np.ndarray, size: float, part: int) -> Primitive:
    """A box, cylinder or sphere of about ``size`` metres centred at ``centre`` (3,)."""
    kind = rng.choice(["box", "cylinder", "sphere"], p=[0.4, 0.35, 0.25])
    mat = object_material(rng, part)
    if kind == "box":
        half = size * rng.uniform(0.3, 1.0, 3)
        return Box(centre, random_rotation(rng), half, mat)
    if kind == "cylinder":
        axis = random_rotation(rng)[:, 0]
        length = size * rng.uniform(1.5, 4.0)
        return Cylinder(centre - axis * length / 2, centre + axis * length / 2, size * rng.uniform(0.2, 0.6), mat)
    r = size * rng.uniform(0.4, 0.8)
    return Cone(centre, centre, r, r, mat)


def held_object(rng: np.random.Generator, skel: hm.HandSkeleton, pose_name: str, part: int) -> Primitive:
    """An object in the hand frame held by a grasp (cylinder in the fist) or a pinch (small ball)."""
    mat = object_material(rng, part)
    s = skel.scale
    mirror = np.array([1.0 if skel.is_right else -1.0, 1.0, 1.0])
    if pose_name == "grasp":
        centre = s * mirror * np.array([0.0, 0.080, 0.034])
        axis = mirror * np.array([1.0, rng.uniform(-0.35, 0.1), rng.uniform(-0.2, 0.2)])
        axis /= np.linalg.norm(axis)
        length = rng.uniform(0.08, 0.2)
        r = s * rng.uniform(0.016, 0.026)
        off = rng.uniform(-0.3, 0.3) * length
        return Cylinder(centre - axis * (length / 2 + off), centre + axis * (length / 2 - off), r, mat)
    tips = skel.joints[4], skel.joints[8]
    centre = (tips[0] + tips[1]) / 2 + skel.palmar[8] * 0.004
    r = float(np.clip(np.linalg.norm(tips[0] - tips[1]) * 0.45, 0.007, 0.02))
    return Cone(centre, centre, r, r, mat)


def random_occluders(rng: np.random.Generator, targets_cam: np.ndarray, start_part: int, is_right: bool,
                     skin: np.ndarray) -> list[Primitive]:
    """1-2 objects (or the other hand) between the camera and random joints of targets_cam (n, 3).

    The camera frame is the world frame here (camera at the origin looking along +z).
    """
    prims: list[Primitive] = []
    for k in range(int(rng.integers(1, 3))):
        P = targets_cam[int(rng.integers(len(targets_cam)))]
        frac = rng.uniform(0.55, 0.92)
        size = rng.uniform(0.012, 0.045) * P[2] / 0.5
        if k == 0 and rng.random() < 0.2:
            # The other hand, passing just in front (similar apparent size).
            other = hm.forward_kinematics(hm.sample_pose(rng), not is_right)
            R = random_rotation(rng)
            T = P * rng.uniform(0.8, 0.93) + np.append(rng.normal(0, 0.03, 2), 0.0) - R @ other.joints.mean(0)
            prims += hand_scene(other, R, T, skin, SECOND_HAND_BASE, forearm=False).prims
            continue
        lateral = rng.normal(0, 1.0, 2) * size * 0.9
        centre = P * frac + np.array([lateral[0], lateral[1], 0.0])
        centre[2] = max(centre[2], NEAR + 3.5 * size + 0.03)
        prims.append(random_object(rng, centre, size, start_part + len(prims)))
    return prims


def place_hand(rng: np.random.Generator, skel: hm.HandSkeleton, f: float, width: int, height: int,
               frac: float, centre_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (3, 3) and translation (3,) putting the hand at ``frac`` of the image, centred on centre_px (2,).

    For a camera at the origin looking along +z with focal length f (pixels).
    """
    R = random_rotation(rng)
    centre = skel.joints.mean(0)
    extent = 2.0 * np.linalg.norm(skel.joints - centre, axis=1).max()
    z = f * extent / (frac * min(width, height))
    target = np.array([(centre_px[0] - (width - 1) / 2) / f * z, (centre_px[1] - (height - 1) / 2) / f * z, z])
    return R, target - R @ centre


def forearm_fits(R: np.ndarray, T: np.ndarray, skel: hm.HandSkeleton, cameras: list[Camera]) -> bool:
    """The forearm stays well in front of every camera (else leave it out)."""
    far = R @ (np.array([0.0, -0.34, 0.0]) * skel.scale) + T
    near = R @ (np.array([0.0, -0.05, 0.0]) * skel.scale) + T
    return all(min(c.world_to_camera(far)[2], c.world_to_camera(near)[2]) > 0.12 for c in cameras)
