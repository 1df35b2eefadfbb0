"""The kinematic hand model: mirror symmetry, realistic sizes, joint limits, surface radii."""
from __future__ import annotations

import numpy as np
import pytest

import handvis.synth.hand_model as hm
from handvis.joints import FINGERS


def test_left_hand_is_the_mirror_of_the_right():
    pose = hm.pose_preset("pinch")
    right = hm.forward_kinematics(pose, True).joints
    left = hm.forward_kinematics(pose, False).joints
    assert np.allclose(left, right * np.array([-1.0, 1.0, 1.0]))
    # Realistic sizes: middle finger MCP->tip and wrist->middle MCP.
    assert 0.085 < np.linalg.norm(right[12] - right[9]) + 0 < 0.11
    assert 0.06 < np.linalg.norm(right[9] - right[0]) < 0.08


def test_sampled_poses_respect_joint_limits():
    rng = np.random.default_rng(1)
    for _ in range(50):
        p = hm.sample_pose(rng)
        assert np.all(p.angles >= hm.JOINT_LIMITS[..., 0] - 1e-12)
        assert np.all(p.angles <= hm.JOINT_LIMITS[..., 1] + 1e-12)


def test_surface_radii_taper_towards_the_tips_and_follow_the_scale():
    small = hm.forward_kinematics(hm.pose_preset("open", scale=0.9))
    big = hm.forward_kinematics(hm.pose_preset("open", scale=1.1))
    assert small.radius.shape == (21,) and np.allclose(big.radius / small.radius, 1.1 / 0.9)
    for name, chain in FINGERS.items():
        r = big.radius[list(chain)]
        assert np.all(np.diff(r) < 0), (name, r)  # base > ... > tip
        assert np.all(r < big.radius[0])  # every finger is thinner than the wrist


def test_unknown_pose_kind_is_a_clear_error():
    with pytest.raises(ValueError, match="'wave'.*open"):
        hm.sample_pose(np.random.default_rng(0), "wave")
