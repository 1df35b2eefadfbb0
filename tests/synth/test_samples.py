"""Random labelled samples: determinism for a seed, shapes, label coverage; the cameras they use."""
from __future__ import annotations

import numpy as np

from handvis.synth.labels import LABELS
from handvis.synth.samples import look_at, pinhole, render_hand_sample, sample_multiview


def test_random_samples_are_deterministic_and_cover_all_labels():
    counts = {lab: 0 for lab in LABELS}
    for i in range(16):
        a = render_hand_sample(np.random.default_rng([3, i]), size=128)
        if i < 3:
            b = render_hand_sample(np.random.default_rng([3, i]), size=128)
            assert np.array_equal(a.image, b.image) and np.array_equal(a.labels, b.labels)
        assert a.image.shape == (128, 128, 3) and a.image.dtype == np.uint8
        assert a.depth.shape == (128, 128) and a.part_ids.shape == (128, 128)
        assert a.keypoints_2d.shape == (21, 2) and a.joints_3d.shape == (21, 3)
        x0, y0, x1, y1 = a.box
        assert 0 <= x0 < x1 <= 128 and 0 <= y0 < y1 <= 128
        for lab in a.labels:
            counts[lab] += 1
    assert all(counts[lab] > 0 for lab in ("visible", "self_occluded", "object_occluded")), counts


def test_a_seed_still_gives_the_same_hands():
    # Labels (first letters) of fixed seeds as rendered when handvis.synth was split out of
    # handvis.data.synthetic: the shipped models were trained on such renders, so any change
    # of the generator's consumption order or of the geometry shows up here.
    expected = [("vovvvvvvvvvvvvvvvvvvv", "open", True), ("sssvvssvvssvvssvvsvvv", "relaxed", True),
                ("ssvvvvossoooovvoosovs", "fist", False), ("vsvvvsssvvvvvvoosvooo", "victory", False)]
    for i, want in enumerate(expected):
        s = render_hand_sample(np.random.default_rng([11, i]), size=96)
        assert ("".join(lab[0] for lab in s.labels), s.pose_name, s.is_right) == want, i


def test_cameras_look_where_they_are_told():
    eye, target = np.array([0.3, -0.2, 0.25]), np.array([0.01, 0.02, -0.01])
    cam = look_at(eye, target, 250.0, 120, 90)
    assert np.allclose(cam.center, eye)
    assert np.allclose(cam.project(target), [59.5, 44.5])  # the principal point, at the image centre
    assert cam.world_to_camera(target)[2] > 0
    # Image y points away from "up" (+z): a point above the target is higher in the image.
    assert cam.project(target + [0.0, 0.0, 0.05])[1] < 44.5
    plain = pinhole(100.0, 64, 48)
    assert np.allclose(plain.project(np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0]])), [[31.5, 23.5], [41.5, 23.5]])


def test_multiview_views_are_projections_of_one_hand():
    mv = sample_multiview(np.random.default_rng(4), n_views=3, width=96, height=72)
    assert mv.joints_3d.shape == (21, 3) and len(mv.cameras) == len(mv.views) == 3
    for cam, view in zip(mv.cameras, mv.views):
        assert np.allclose(view["keypoints_2d"], cam.project(mv.joints_3d))
        assert view["image"].shape == (72, 96, 3) and view["part_ids"].shape == (72, 96)
        assert np.array_equal(view["visibility"] == 1, view["labels"] == "visible")
