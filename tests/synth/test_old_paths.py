"""The renderer's old module paths (handvis.data.synthetic, .hand_model, .synth_writer) still work."""
from __future__ import annotations

import importlib

import numpy as np
import pytest

from handvis import synth
from handvis.synth import samples

# What code written against the old modules uses (README, benchmarks, tests before the move).
OLD_NAMES = {
    "handvis.data.synthetic": [
        "Box", "Camera", "Cone", "Cylinder", "Ellipsoid", "LABELS", "Lighting", "Material", "MultiviewSample",
        "NEAR", "NUM_JOINTS", "OBJECT_BASE", "OBJECT_OCCLUDED", "OUTSIDE", "Render", "SECOND_HAND_BASE",
        "SELF_OCCLUDED", "Sample", "Scene", "VISIBLE", "VIS_TOL", "finish_image", "hand_box", "hand_scene",
        "held_object", "joint_spheres", "label_joints", "look_at", "random_background", "random_light",
        "random_object", "random_skin", "rasterize", "render", "render_hand_sample", "render_posed_hand",
        "sample_multiview", "shade", "window_rays"],
    "handvis.data.hand_model": [
        "FINGERS", "FINGER_LIMITS", "FINGER_ORDER", "FINGER_SPLAY", "HAND_PART_MAX", "HandPose", "HandSkeleton",
        "JOINT_LIMITS", "JOINT_RADIUS", "MCP_X", "MCP_Z", "METACARPAL_LENGTH", "NUM_JOINTS", "PART_FOREARM",
        "PART_HYPOTHENAR", "PART_PALM", "PART_WRIST", "PHALANX_LENGTH", "POSE_KINDS", "PRESETS", "Surface",
        "THUMB_CMC", "THUMB_LIMITS", "WRIST_RADIUS", "adjacent_parts", "forward_kinematics", "hand_surface",
        "pose_preset", "sample_pose"],
    "handvis.data.synth_writer": [
        "MULTIVIEW_DIR", "SPLITS", "SUBSET_SUFFIX", "encode_jpeg", "hint_paths", "hint_record", "multiview_record",
        "run_parallel", "sample_rng", "sample_spec", "write_hint_dataset", "write_hint_sample",
        "write_multiview_dataset", "write_multiview_scene"],
}


@pytest.mark.parametrize("module", sorted(OLD_NAMES))
def test_old_modules_re_export_the_same_objects(module):
    old = importlib.import_module(module)
    missing = [n for n in OLD_NAMES[module] if not hasattr(old, n)]
    assert not missing, f"{module} lost {missing}"
    assert sorted(old.__all__) == sorted(OLD_NAMES[module])
    # The same objects, not copies: isinstance checks and monkeypatching see one class / one function.
    new_modules = [importlib.import_module(f"handvis.synth.{m}") for m in
                   ("appearance", "hand_model", "labels", "primitives", "render", "samples", "scenes", "writer")]
    new_modules += [importlib.import_module("handvis.camera"), importlib.import_module("handvis.joints")]
    for name in OLD_NAMES[module]:
        homes = [m for m in new_modules if getattr(m, name, None) is getattr(old, name)]
        assert homes, f"{module}.{name} is not the object of its new module"


def test_old_path_renders_what_the_new_one_does():
    from handvis.data import synthetic

    assert synthetic.render_hand_sample is samples.render_hand_sample is synth.render_hand_sample
    a = synthetic.render_hand_sample(np.random.default_rng([2, 1]), size=64)
    b = synth.render_hand_sample(np.random.default_rng([2, 1]), size=64)
    assert np.array_equal(a.image, b.image) and np.array_equal(a.labels, b.labels)
