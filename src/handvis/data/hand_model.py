"""Moved to :mod:`handvis.synth.hand_model`; this module re-exports its public names for old imports."""
from __future__ import annotations

from handvis.joints import FINGERS, NUM_JOINTS
from handvis.synth.hand_model import (FINGER_LIMITS, FINGER_ORDER, FINGER_SPLAY, HAND_PART_MAX, JOINT_LIMITS,
                                      JOINT_RADIUS, MCP_X, MCP_Z, METACARPAL_LENGTH, PART_FOREARM, PART_HYPOTHENAR,
                                      PART_PALM, PART_WRIST, PHALANX_LENGTH, POSE_KINDS, PRESETS, THUMB_CMC,
                                      THUMB_LIMITS, WRIST_RADIUS, HandPose, HandSkeleton, Surface, adjacent_parts,
                                      forward_kinematics, hand_surface, pose_preset, sample_pose)

__all__ = ["FINGERS", "NUM_JOINTS", "FINGER_LIMITS", "FINGER_ORDER", "FINGER_SPLAY", "HAND_PART_MAX", "JOINT_LIMITS",
           "JOINT_RADIUS", "MCP_X", "MCP_Z", "METACARPAL_LENGTH", "PART_FOREARM", "PART_HYPOTHENAR", "PART_PALM",
           "PART_WRIST", "PHALANX_LENGTH", "POSE_KINDS", "PRESETS", "THUMB_CMC", "THUMB_LIMITS", "WRIST_RADIUS",
           "HandPose", "HandSkeleton", "Surface", "adjacent_parts", "forward_kinematics", "hand_surface",
           "pose_preset", "sample_pose"]
