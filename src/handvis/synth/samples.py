"""Labelled samples: one random hand image, a given pose for tests and figures, multi-view scenes.

Each function draws its scene, renders it and labels every joint from the same z-buffer,
drawing from the generator in a fixed order (a seed fixes the sample bit for bit).
Camera convention: :class:`handvis.triangulation.camera.Camera` (x_cam = R X + t, pixel (i, j) centred at (i, j)).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import handvis.synth.hand_model as hm
from handvis.triangulation.camera import Camera
from handvis.geometry import look_at_rotation, random_rotation
from handvis.synth.appearance import random_background, random_light, random_skin
from handvis.synth.labels import LABELS, OBJECT_BASE, VISIBLE, hand_box, joint_spheres, label_joints
from handvis.synth.render import Lighting, Render, render
from handvis.synth.scenes import (forearm_fits, hand_scene, held_object, place_hand, random_object,
                                  random_occluders)

__all__ = ["pinhole", "look_at", "Sample", "render_posed_hand", "render_hand_sample", "MultiviewSample",
           "sample_multiview"]


def pinhole(f: float, width: int, height: int, R: np.ndarray | None = None, t: np.ndarray | None = None) -> Camera:
    """A distortion-free camera with focal length f (pixels) and the principal point at the image centre.

    R (3, 3) and t (3,) default to the identity pose (camera frame = world frame).
    """
    K = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    return Camera(K, np.eye(3) if R is None else R, np.zeros(3) if t is None else t, width=width, height=height)


def look_at(eye: np.ndarray, target: np.ndarray, f: float, width: int, height: int,
            up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> Camera:
    """A camera at ``eye`` looking at ``target`` with image y pointing away from ``up``."""
    R = look_at_rotation(eye, target, up)
    return pinhole(f, width, height, R, -R @ eye)


def _codes_to_fields(codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Label codes (21,) -> visibility (21,) uint8 (1 = visible) and label names (21,) str."""
    return (codes == VISIBLE).astype(np.uint8), np.array([LABELS[c] for c in codes])


@dataclass
class Sample:
    """One rendered hand.

    image (H, W, 3) uint8 RGB; depth (H, W) float32 (inf = background); part_ids (H, W) int16;
    keypoints_2d (21, 2) pixels; joints_3d (21, 3) camera frame metres; visibility (21,) uint8
    (1 = visible); labels (21,) str (LABELS); box (4,) xyxy pixels; K (3, 3) intrinsics.
    """

    image: np.ndarray
    depth: np.ndarray
    part_ids: np.ndarray
    keypoints_2d: np.ndarray
    joints_3d: np.ndarray
    visibility: np.ndarray
    labels: np.ndarray
    box: np.ndarray
    is_right: bool
    K: np.ndarray
    pose_name: str = ""


def _labelled(out: Render, skel: hm.HandSkeleton, R: np.ndarray, T: np.ndarray, camera: Camera,
              pose_name: str) -> Sample:
    joints_w = skel.joints @ R.T + T
    kp = camera.project(joints_w)
    centres, radii = joint_spheres(skel)
    codes = label_joints(kp, camera.world_to_camera(centres @ R.T + T), radii, camera.K, out.depth, out.part_ids)
    box = hand_box(kp, out.part_ids)
    visibility, labels = _codes_to_fields(codes)
    return Sample(out.image, out.depth, out.part_ids, kp, camera.world_to_camera(joints_w), visibility, labels,
                  box if box is not None else np.zeros(4), skel.is_right, camera.K, pose_name)


def render_posed_hand(pose: hm.HandPose, R: np.ndarray, T: np.ndarray, camera: Camera, is_right: bool = True,
                      extra: list | tuple = (), forearm: bool = True, skin: np.ndarray | None = None,
                      light: Lighting | None = None, background: np.ndarray | None = None,
                      rng: np.random.Generator | None = None) -> Sample:
    """Render a given hand pose placed at X_world = R X_hand + T, plus ``extra`` primitives (world frame).

    For constructed cases (tests, figures): the world frame is whatever ``camera`` maps from.
    joints_3d of the result are in the camera frame.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    skel = hm.forward_kinematics(pose, is_right)
    skin = skin if skin is not None else random_skin(rng)
    scene = hand_scene(skel, R, T, skin, 0, forearm)
    scene.prims += list(extra)
    if background is None:
        background = np.full((camera.height, camera.width, 3), 0.3, np.float32)
    out = render(scene, camera, light if light is not None else Lighting(np.array([0.3, -0.5, -1.0])),
                 background, rng)
    return _labelled(out, skel, R, T, camera, pose.name)


def render_hand_sample(rng: np.random.Generator, size: int = 256, is_right: bool | None = None,
                       pose: hm.HandPose | None = None, occluders: bool | None = None,
                       max_tries: int = 8, look: str = "plain") -> Sample:
    """Render one random hand image (size x size) with its keypoints, labels and box.

    The hand usually fills 35-85% of the image; sometimes it is small or truncated by the
    border. occluders: None = random (about half the images), True/False force them.
    Retries (up to max_tries) until the hand box is at least 24 px wide and high and 6
    joints lie inside the image.  look: "plain", "photo" or "small" (``handvis.synth.render.render``).
    """
    if is_right is None:
        is_right = bool(rng.random() < 0.5)
    sample = None
    for _ in range(max_tries):
        p = pose if pose is not None else hm.sample_pose(rng)
        skel = hm.forward_kinematics(p, is_right)
        f = size * rng.uniform(0.9, 1.7)
        cam = pinhole(f, size, size)
        r = rng.random()
        frac = rng.uniform(0.35, 0.85) if r < 0.72 else (rng.uniform(0.15, 0.35) if r < 0.88 else rng.uniform(0.85, 1.3))
        spread = 0.25 if rng.random() < 0.8 else 0.45
        centre_px = (size - 1) * (0.5 + rng.uniform(-spread, spread, 2))
        R, T = place_hand(rng, skel, f, size, size, frac, centre_px)
        skin = random_skin(rng)
        forearm = rng.random() < 0.85 and forearm_fits(R, T, skel, [cam])
        scene = hand_scene(skel, R, T, skin, 0, forearm)
        n_obj = 0
        if p.name in ("grasp", "pinch") and rng.random() < 0.6:
            scene.prims.append(held_object(rng, skel, p.name, OBJECT_BASE).transformed(R, T))
            n_obj = 1
        joints_cam = skel.joints @ R.T + T
        if occluders or (occluders is None and rng.random() < 0.45):
            scene.prims += random_occluders(rng, joints_cam, OBJECT_BASE + n_obj, is_right, skin)
        bg = random_background(rng, size, size)
        out = render(scene, cam, random_light(rng), bg, rng, look=look)
        sample = _labelled(out, skel, R, T, cam, p.name)
        box = sample.box
        if min(box[2] - box[0], box[3] - box[1]) >= 24 and (sample.labels != "outside").sum() >= 6:
            break
    return sample


@dataclass
class MultiviewSample:
    """One hand seen by a calibrated rig: cameras, world joints (21, 3), one view record per camera.

    views[i] has image (H, W, 3) uint8, keypoints_2d (21, 2), visibility (21,) uint8,
    labels (21,) str, box (4,) or None when the hand is not in that view, depth, part_ids.
    """

    cameras: list[Camera]
    joints_3d: np.ndarray
    is_right: bool
    views: list[dict]
    pose_name: str = ""


def sample_multiview(rng: np.random.Generator, n_views: int = 4, width: int = 320, height: int = 240,
                     is_right: bool | None = None, pose: hm.HandPose | None = None,
                     look: str = "plain") -> MultiviewSample:
    """A hand (with objects around it) in world coordinates, seen by a ring of ``n_views`` cameras.

    World frame: z up, hand near the origin. Cameras sit on a ring 0.4-0.8 m from the hand at
    elevations -20..55 degrees, look at the hand, and have a focal length that makes the
    hand span 45-80% of the shorter image side. All views share one scene, so labels agree.
    """
    if is_right is None:
        is_right = bool(rng.random() < 0.5)
    p = pose if pose is not None else hm.sample_pose(rng)
    skel = hm.forward_kinematics(p, is_right)
    R = random_rotation(rng)
    T = rng.normal(0, 0.02, 3) - R @ skel.joints.mean(0)
    joints_w = skel.joints @ R.T + T
    centre = joints_w.mean(0)
    cams = []
    az0 = rng.uniform(0, 2 * np.pi)
    for v in range(n_views):
        az = az0 + 2 * np.pi * v / n_views + rng.uniform(-0.25, 0.25)
        el = rng.uniform(-0.35, 0.95)
        rho = rng.uniform(0.4, 0.8)
        eye = centre + rho * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        f = rng.uniform(0.45, 0.8) * min(width, height) * rho / 0.17  # hand ~ 0.17 m across
        cams.append(look_at(eye, centre + rng.normal(0, 0.015, 3), f, width, height))
    skin = random_skin(rng)
    forearm = rng.random() < 0.85 and forearm_fits(R, T, skel, cams)
    scene = hand_scene(skel, R, T, skin, 0, forearm)
    n_obj = 0
    if p.name in ("grasp", "pinch") and rng.random() < 0.6:
        scene.prims.append(held_object(rng, skel, p.name, OBJECT_BASE).transformed(R, T))
        n_obj = 1
    for _ in range(int(rng.choice(3, p=[0.35, 0.45, 0.2]))):
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        obj_centre = centre + direction * rng.uniform(0.06, 0.14)
        scene.prims.append(random_object(rng, obj_centre, rng.uniform(0.015, 0.04), OBJECT_BASE + n_obj))
        n_obj += 1
    centres, radii = joint_spheres(skel)
    centres_w = centres @ R.T + T
    light_dir_w = rng.normal(size=3)
    views = []
    for cam in cams:
        # One light in the world, seen from each camera; keep it on the camera's side.
        L = cam.R @ light_dir_w
        L[2] = -abs(L[2]) - 0.3
        light = random_light(rng)
        light.direction = L
        out = render(scene, cam, light, random_background(rng, height, width), rng, look=look)
        kp = cam.project(joints_w)
        codes = label_joints(kp, cam.world_to_camera(centres_w), radii, cam.K, out.depth, out.part_ids)
        visibility, labels = _codes_to_fields(codes)
        views.append({"image": out.image, "depth": out.depth, "part_ids": out.part_ids, "keypoints_2d": kp,
                      "visibility": visibility, "labels": labels, "box": hand_box(kp, out.part_ids)})
    return MultiviewSample(cams, joints_w, is_right, views, p.name)
