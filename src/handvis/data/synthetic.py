"""Moved to :mod:`handvis.synth`; this module re-exports its public names for old imports."""
from __future__ import annotations

from handvis.camera import Camera
from handvis.joints import NUM_JOINTS
from handvis.synth.appearance import random_background, random_light, random_skin
from handvis.synth.labels import (LABELS, OBJECT_BASE, OBJECT_OCCLUDED, OUTSIDE, SECOND_HAND_BASE, SELF_OCCLUDED,
                                  VIS_TOL, VISIBLE, hand_box, joint_spheres, label_joints)
from handvis.synth.primitives import Box, Cone, Cylinder, Ellipsoid, Material, Scene
from handvis.synth.render import NEAR, Lighting, Render, finish_image, rasterize, render, shade, window_rays
from handvis.synth.samples import (MultiviewSample, Sample, look_at, render_hand_sample, render_posed_hand,
                                   sample_multiview)
from handvis.synth.scenes import hand_scene, held_object, random_object

__all__ = ["Camera", "NUM_JOINTS", "random_background", "random_light", "random_skin", "LABELS", "OBJECT_BASE",
           "OBJECT_OCCLUDED", "OUTSIDE", "SECOND_HAND_BASE", "SELF_OCCLUDED", "VIS_TOL", "VISIBLE", "hand_box",
           "joint_spheres", "label_joints", "Box", "Cone", "Cylinder", "Ellipsoid", "Material", "Scene", "NEAR",
           "Lighting", "Render", "finish_image", "rasterize", "render", "shade", "window_rays", "MultiviewSample",
           "Sample", "look_at", "render_hand_sample", "render_posed_hand", "sample_multiview", "hand_scene",
           "held_object", "random_object"]
