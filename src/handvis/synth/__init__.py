"""A procedural hand renderer (ray cast + z-buffer) with exact per-joint visibility labels.

A scene is a list of analytic primitives in world coordinates; every pixel's depth,
normal and part id is exact, and a joint's label comes from the z-buffer at its front
point. The modules, from the bottom up:

- ``hand_model``: the kinematic hand (skeleton, joint limits, poses, its surface);
- ``primitives``: Material and the primitives (Cone, Ellipsoid, Box, Cylinder), each with
  its own ``bounds`` / ``intersect`` / ``local_coords`` / ``transformed``; Scene;
- ``render``: ray casting into depth / part-id buffers, shading, image finishing;
- ``labels``: joint visibility codes from the depth and part-id buffers, the hand box;
- ``appearance``: skin, object colours and patterns, backgrounds, lights;
- ``scenes``: the hand's surface as primitives, objects, occluders, placement;
- ``samples``: labelled single-hand samples and multi-view scenes;
- ``writer``: the dataset writer (HInt layout, handvis-multiview scenes, in parallel).

Cameras are :class:`handvis.triangulation.camera.Camera`; rotations come from :mod:`handvis.geometry`.
"""
from __future__ import annotations

from handvis.synth.labels import LABELS, hand_box, label_joints
from handvis.synth.primitives import Box, Cone, Cylinder, Ellipsoid, Material, Scene
from handvis.synth.render import Lighting, render
from handvis.synth.samples import (MultiviewSample, Sample, look_at, pinhole, render_hand_sample, render_posed_hand,
                                   sample_multiview)

__all__ = ["LABELS", "hand_box", "label_joints", "Box", "Cone", "Cylinder", "Ellipsoid", "Material", "Scene",
           "Lighting", "render", "MultiviewSample", "Sample", "look_at", "pinhole", "render_hand_sample",
           "render_posed_hand", "sample_multiview"]
