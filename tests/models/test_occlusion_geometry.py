"""Self-occlusion geometry: constructed hands whose hidden joints are known by construction."""
import numpy as np
import pytest
import torch

from handvis.models import occlusion_geometry as geo


def flat_hand() -> np.ndarray:
    """An open right hand in the image plane, fingers up (-y), every joint at depth 0: (21, 3)."""
    p = np.zeros((21, 3))
    p[0] = (0.0, 0.0, 0.0)
    for f, x in enumerate((-0.45, -0.15, 0.15, 0.45)):        # index, middle, ring, pinky
        base = 5 + 4 * f
        for k in range(4):
            p[base + k] = (x, -1.0 - 0.35 * k, 0.0)
    thumb = [(-0.35, -0.2), (-0.7, -0.4), (-0.95, -0.6), (-1.15, -0.8)]
    for k, (x, y) in enumerate(thumb):
        p[1 + k] = (x, y, 0.0)
    return p


def fist_from_the_back() -> np.ndarray:
    """The four fingers curled under the palm, seen from the back: their middle and tip joints lie
    inside the palm's outline, farther from the camera than the palm."""
    p = flat_hand()
    for f, x in enumerate((-0.45, -0.15, 0.15, 0.45)):
        base = 5 + 4 * f
        p[base + 1] = (x, -1.15, 0.25)
        p[base + 2] = (x * 0.7, -0.8, 0.45)
        p[base + 3] = (x * 0.4, -0.6, 0.4)
    return p


def score(points: np.ndarray) -> np.ndarray:
    return geo.hidden_score(torch.tensor(points[None], dtype=torch.float32))[0].numpy()


def test_an_open_flat_hand_hides_nothing():
    assert score(flat_hand()).max() < 0.5


def test_curled_fingers_behind_the_palm_are_hidden_and_the_knuckles_are_not():
    s = score(fist_from_the_back())
    hidden = [7, 8, 11, 12, 15, 16, 19, 20]   # DIPs and tips of the four fingers
    assert s[hidden].min() > 0.5, s[hidden]
    assert s[[0, 5, 9, 13, 17]].max() < 0.5   # the wrist and the knuckles face the camera


def test_seen_from_the_palm_side_the_same_fist_hides_less():
    back = fist_from_the_back()
    palm_side = back.copy()
    palm_side[:, 2] = -palm_side[:, 2]         # mirror the depths: now the fingertips are in front
    assert score(palm_side)[[8, 12, 16, 20]].max() < 0.5


def test_a_finger_crossing_in_front_hides_the_joint_behind_it():
    p = flat_hand()
    p[12] = (-0.45, -1.5, 0.4)               # middle fingertip moved behind the index finger's bone 6-7
    caps, cover = geo.capsule_margins(torch.tensor(p[None], dtype=torch.float32))
    assert caps[0, 12] > 0 and cover[0, 12] > 0.5
    p[12, 2] = -0.4                          # the same place in front of it: not hidden
    caps, _ = geo.capsule_margins(torch.tensor(p[None], dtype=torch.float32))
    assert caps[0, 12] < 0


@pytest.mark.parametrize("scale,shift", [(3.0, (0, 0, 0)), (0.2, (50.0, -20.0, 7.0))])
def test_features_do_not_depend_on_scale_or_position(scale, shift):
    p = fist_from_the_back()
    a = geo.occlusion_features(torch.tensor(p[None], dtype=torch.float64))
    b = geo.occlusion_features(torch.tensor((p * scale + np.array(shift))[None], dtype=torch.float64))
    assert torch.allclose(a, b, atol=1e-9)


def test_palm_facing_flips_with_depth():
    p = flat_hand()
    p[[5, 9, 13, 17], 2] = 0.3                 # tilt the knuckles away from the camera
    a = geo.palm_facing(torch.tensor(p[None]))
    p[:, 0] = -p[:, 0]                         # a mirrored (left-looking) hand faces the other way
    b = geo.palm_facing(torch.tensor(p[None]))
    assert float(a) * float(b) < 0


def test_batched_matches_one_by_one():
    rng = np.random.default_rng(0)
    pts = torch.tensor(fist_from_the_back()[None] + rng.normal(0, 0.05, (6, 21, 3)))
    batch = geo.occlusion_features(pts)
    single = torch.cat([geo.occlusion_features(pts[i:i + 1]) for i in range(6)])
    assert torch.allclose(batch, single) and batch.shape == (6, 21, geo.NUM_FEATURES)
