"""Each primitive's analytic ray cast agrees with a brute-force march through its inside test."""
from __future__ import annotations

import numpy as np
import pytest

from handvis.geometry import random_rotation
from handvis.synth.primitives import Box, Cone, Cylinder, Ellipsoid, Material, Scene

MAT = Material(np.array([0.5, 0.5, 0.5]), 32)


def _inside_cone(p: Cone, X: np.ndarray) -> np.ndarray:
    """Signed-distance-like value (n,): <= 0 inside the union of the swept spheres."""
    s = np.linspace(0.0, 1.0, 41 if np.any(p.a != p.b) else 1)  # 1.5 mm apart: < 30 um short of the envelope
    c = p.a + s[:, None] * (p.b - p.a)  # (S, 3)
    r = p.ra + s * (p.rb - p.ra)
    return (np.linalg.norm(X[:, None, :] - c[None], axis=-1) - r).min(1)


def _inside_ellipsoid(p: Ellipsoid, X: np.ndarray) -> np.ndarray:
    return np.linalg.norm((X - p.center) @ np.linalg.inv(p.A).T, axis=-1) - 1.0


def _inside_box(p: Box, X: np.ndarray) -> np.ndarray:
    return (np.abs((X - p.center) @ p.R) - p.half).max(-1)


def _inside_cylinder(p: Cylinder, X: np.ndarray) -> np.ndarray:
    L = np.linalg.norm(p.b - p.a)
    axis = (p.b - p.a) / L
    z = (X - p.a) @ axis
    radial = np.linalg.norm(X - p.a - z[:, None] * axis, axis=-1)
    return np.maximum(radial - p.r, np.maximum(-z, z - L))


INSIDE = {Cone: _inside_cone, Ellipsoid: _inside_ellipsoid, Box: _inside_box, Cylinder: _inside_cylinder}


def _primitives(rng: np.random.Generator) -> list:
    """One of each kind (and a sphere, a degenerate cone) around (0, 0, 0.4) in the world frame."""
    c = np.array([0.0, 0.0, 0.4])
    axis = random_rotation(rng)[:, 0]
    reflect = np.diag([0.02, 0.035, -0.012]) @ random_rotation(rng)  # det < 0: the A of a left hand's palm
    return [
        Cone(c - 0.03 * axis, c + 0.03 * axis, 0.015, 0.008, MAT),
        Cone(c, c, 0.02, 0.02, MAT),
        Ellipsoid(c, reflect, MAT),
        Box(c, random_rotation(rng), np.array([0.02, 0.012, 0.03]), MAT),
        Cylinder(c - 0.025 * axis, c + 0.025 * axis, 0.012, MAT),
    ]


def _brute_force(inside, origin: np.ndarray, dirs: np.ndarray, t_min: float = 0.3, t_max: float = 0.5,
                 step: float = 1e-3):
    """First ray parameter t (n,) in [t_min, t_max) where ``inside`` <= 0 (inf = none), and the minimum of
    ``inside`` along each ray (how deep it goes: near 0 = a grazing ray)."""
    ts = np.arange(t_min, t_max, step)
    vals = np.stack([inside(origin + t * dirs) for t in ts], 1)  # (n, T)
    hit = (vals <= 0).any(1)
    first = np.where(hit, (vals <= 0).argmax(1), 0)
    lo, hi = ts[np.maximum(first - 1, 0)], ts[first]
    for _ in range(30):  # bisect between the last outside and the first inside sample
        mid = (lo + hi) / 2
        ins = inside(origin + mid[:, None] * dirs) <= 0
        hi, lo = np.where(ins, mid, hi), np.where(ins, lo, mid)
    return np.where(hit, hi, np.inf), vals.min(1)


@pytest.mark.parametrize("kind", range(5), ids=["cone", "sphere", "ellipsoid", "box", "cylinder"])
def test_intersect_matches_brute_force_from_a_moved_camera(kind):
    rng = np.random.default_rng(kind)
    prim = _primitives(rng)[kind]
    # A camera 0.4 m from the primitive, looking at it from a random direction: world -> camera X' = R X + t.
    R = random_rotation(rng)
    centre = np.array([0.0, 0.0, 0.4])
    t = np.array([0.0, 0.0, 0.4]) - R @ centre
    cam_prim = Scene([prim]).transformed(R, t).prims[0]
    # Rays (camera frame) through a 21 x 21 grid spanning the primitive and some empty space around it.
    g = np.linspace(-0.09, 0.09, 21)
    d = np.stack([*np.meshgrid(g, g), np.ones((21, 21))], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    t_hit, n, _ = cam_prim.intersect(d)
    t_hit, n, d = t_hit.ravel(), n.reshape(-1, 3), d.reshape(-1, 3)

    # The same rays in the world frame start at the camera centre -R^T t with directions R^T d.
    inside = INSIDE[type(prim)]
    t_ref, depth = _brute_force(lambda X: inside(prim, X), -R.T @ t, d @ R)
    sure_hit, sure_miss = depth < -1e-3, depth > 1e-3  # rays that graze the surface are not judged
    assert sure_hit.sum() > 20 and sure_miss.sum() > 20
    assert np.all(np.isfinite(t_hit[sure_hit])) and np.all(np.isinf(t_hit[sure_miss]))
    assert np.abs(t_hit[sure_hit] - t_ref[sure_hit]).max() < 2e-4  # metres
    # Normals face the camera where the ray enters the surface.
    nn = n[sure_hit] / np.linalg.norm(n[sure_hit], axis=-1, keepdims=True)
    assert np.all((nn * d[sure_hit]).sum(-1) < 0)
    # Bounds hold every hit point (in the frame the primitive is in).
    lo, hi = cam_prim.bounds()
    X = t_hit[sure_hit, None] * d[sure_hit]
    assert np.all(X >= lo - 1e-9) and np.all(X <= hi + 1e-9)


def test_transformed_keeps_materials_and_turns_only_the_palm_direction():
    R = random_rotation(np.random.default_rng(3))
    skin_mat = Material(np.ones(3), 5, skin=np.ones((2, 3)), palmar=np.array([0.0, 0.0, 1.0]))
    cone = Cone(np.zeros(3), np.array([0.0, 0.0, 0.05]), 0.01, 0.008, skin_mat)
    box = Box(np.zeros(3), np.eye(3), np.full(3, 0.01), MAT)
    moved = Scene([cone, box]).transformed(R, np.array([0.0, 0.0, 0.5])).prims
    assert np.allclose(moved[0].mat.palmar, R[:, 2]) and moved[0].mat.part == 5
    assert np.allclose(moved[0].b - moved[0].a, R @ np.array([0.0, 0.0, 0.05]))
    assert moved[1].mat is MAT  # no palm direction: the material is shared, not copied
    assert np.allclose(moved[1].R, R) and type(moved[1]) is Box
