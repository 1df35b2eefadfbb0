"""Synthetic occlusion benchmark for visibility-weighted triangulation.

Each frame draws its own rig (V cameras on a jittered ring looking at the origin),
a 21-joint hand in handvis order with random curl and a random rotation, and an
object sphere in front of the palm. A (view, joint) pair is occluded when the ray
from the camera to the joint passes through a bone capsule that does not touch the
joint, through the object sphere, or when the joint projects outside the image.
Detections get small noise where visible and large noise plus frequent gross
errors where occluded; the weights to compare are a per-view confidence, a
predicted per-joint visibility with a chosen ROC-AUC, and oracle weights.
Everything is seeded; units are metres and pixels.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from math import erf, sqrt
from pathlib import Path

import numpy as np

from handvis.io.atomic import atomic_path
from handvis.geometry import random_rotations
from handvis.joints import BONES, FINGERS, NUM_JOINTS

__all__ = ["SyntheticBenchmark", "simulate", "random_hand", "ring_rig", "auc_score"]

# Canonical right hand (metres): fingers along +y, back of the hand towards +z.
_BASES = {"thumb": (0.022, 0.022), "index": (0.024, 0.088), "middle": (0.004, 0.092),
          "ring": (-0.015, 0.087), "pinky": (-0.032, 0.078)}
_DIRS = {"thumb": (0.8, 0.6), "index": (0.08, 1.0), "middle": (0.0, 1.0), "ring": (-0.07, 1.0),
         "pinky": (-0.15, 1.0)}
_LENGTHS = {"thumb": (0.0, 0.038, 0.032, 0.027), "index": (0.0, 0.040, 0.025, 0.021),
            "middle": (0.0, 0.045, 0.028, 0.023), "ring": (0.0, 0.042, 0.027, 0.022),
            "pinky": (0.0, 0.033, 0.020, 0.019)}
# Palm edges between neighbouring knuckles also occlude.
_CAPSULES = tuple(BONES) + ((5, 9), (9, 13), (13, 17), (2, 5))


def random_hand(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n random hands: joints (n, 21, 3) centred on the palm, palm centre (n, 3) = 0 and palm normal (n, 3)."""
    J = np.zeros((n, NUM_JOINTS, 3))
    normal = np.array([0.0, 0.0, 1.0])
    for name, chain in FINGERS.items():
        d = np.array([*_DIRS[name], 0.0])
        d /= np.linalg.norm(d)
        lateral = np.cross(d, normal)
        spread = rng.normal(0, 0.08, n)
        d_n = np.cos(spread)[:, None] * d + np.sin(spread)[:, None] * lateral
        curl = rng.uniform(0.0, 1.5 if name != "thumb" else 0.9, n)
        base = np.array([*_BASES[name], 0.0])
        J[:, chain[0]] = base
        if name == "thumb":  # the CMC sits lower, the chain starts with the metacarpal
            J[:, chain[0]] = base * 0.4
        angle = np.zeros(n)
        for k in range(1, 4):
            angle = angle + curl * rng.uniform(0.6, 1.2, n)
            step = np.cos(angle)[:, None] * d_n - np.sin(angle)[:, None] * normal
            length = _LENGTHS[name][k] if name != "thumb" or k > 1 else 0.038
            J[:, chain[k]] = J[:, chain[k - 1]] + length * step
        if name == "thumb":
            J[:, chain[1]] = J[:, chain[0]] + 0.038 * (np.cos(0.3) * d_n - np.sin(0.3) * normal)
            ang = 0.3 + np.cumsum(curl[:, None] * rng.uniform(0.6, 1.2, (n, 2)), axis=1)
            for k, a in zip((2, 3), ang.T):
                J[:, chain[k]] = J[:, chain[k - 1]] + _LENGTHS[name][k] * (
                    np.cos(a)[:, None] * d_n - np.sin(a)[:, None] * normal)
    palm = J[:, [0, 5, 9, 13, 17]].mean(1, keepdims=True)
    J -= palm
    R = random_rotations(rng, n)
    J = np.einsum("nij,nkj->nki", R, J)
    return J, np.zeros((n, 3)), R[:, :, 2]


def ring_rig(rng: np.random.Generator, n: int, num_views: int, *, focal: float = 610.0, width: int = 640,
             height: int = 480) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n jittered ring rigs: K (n, V, 3, 3), R (n, V, 3, 3), t (n, V, 3) world-to-camera."""
    V = num_views
    az = 2 * np.pi * np.arange(V) / V + rng.normal(0, 0.2, (n, V))
    el = rng.uniform(-0.2, 1.0, (n, V))
    rad = rng.uniform(0.6, 1.1, (n, V))
    C = rad[..., None] * np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)
    target = rng.normal(0, 0.03, (n, V, 3))
    z = target - C
    z /= np.linalg.norm(z, axis=-1, keepdims=True)
    up = np.array([0.0, 0.0, 1.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=-2)
    t = -np.einsum("nvij,nvj->nvi", R, C)
    K = np.broadcast_to(np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1.0]]),
                        (n, V, 3, 3)).copy()
    return K, R, t


def _segment_distance(p0, p1, q0, q1):
    """Closest distance between segments p0p1 and q0q1 (broadcast, (..., 3)); also the parameter s on p."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = np.einsum("...k,...k", d1, d1)
    e = np.einsum("...k,...k", d2, d2)
    f = np.einsum("...k,...k", d2, r)
    c = np.einsum("...k,...k", d1, r)
    b = np.einsum("...k,...k", d1, d2)
    denom = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > 1e-14, np.clip((b * f - c * e) / denom, 0, 1), 0.0)
        tt = (b * s + f) / e
        tt_c = np.clip(tt, 0, 1)
        s = np.where((tt < 0) | (tt > 1), np.clip((b * tt_c - c) / a, 0, 1), s)
    cp = p0 + s[..., None] * d1
    cq = q0 + tt_c[..., None] * d2
    return np.linalg.norm(cp - cq, axis=-1), s


def auc_score(scores: np.ndarray, labels: np.ndarray) -> float:
    """ROC-AUC of ``scores`` for binary ``labels`` (Mann-Whitney rank statistic, ties averaged)."""
    s = np.asarray(scores, float).ravel()
    y = np.asarray(labels).ravel() > 0.5
    n1, n0 = int(y.sum()), int((~y).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    order = np.argsort(s, kind="mergesort")
    ranks = np.empty(len(s))
    sorted_s = s[order]
    _, first, counts = np.unique(sorted_s, return_index=True, return_counts=True)
    avg = first + (counts - 1) / 2.0 + 1
    ranks[order] = np.repeat(avg, counts)
    return float((ranks[y].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def _probit(p: float) -> float:
    lo, hi = -10.0, 10.0  # invert the normal CDF by bisection (no scipy needed)
    for _ in range(100):
        mid = (lo + hi) / 2
        if 0.5 * (1 + erf(mid / sqrt(2))) < p:
            lo = mid
        else:
            hi = mid
    return (lo + hi) / 2


@dataclass
class SyntheticBenchmark:
    """Arrays of one simulated study (F frames, V views, J = 21 joints; metres, pixels)."""

    K: np.ndarray               # (F, V, 3, 3)
    R: np.ndarray               # (F, V, 3, 3)
    t: np.ndarray               # (F, V, 3)
    joints_3d: np.ndarray       # (F, J, 3) ground truth
    gt_points_2d: np.ndarray    # (F, V, J, 2) projection of the ground truth
    gt_visibility: np.ndarray   # (F, V, J) 1 visible, 0 occluded or outside
    points_2d: np.ndarray       # (F, V, J, 2) simulated detections
    view_conf: np.ndarray       # (F, V) detector confidence
    visibility: np.ndarray      # (F, V, J) predicted visibility in (0, 1)
    width: int = 640
    height: int = 480
    params: dict = field(default_factory=dict)

    @property
    def projections(self) -> np.ndarray:
        """(F, V, 3, 4) per-frame projection matrices."""
        return np.einsum("fvij,fvjk->fvik", self.K, np.concatenate([self.R, self.t[..., None]], axis=-1))

    @property
    def oracle_weights(self) -> np.ndarray:
        return np.where(self.gt_visibility > 0.5, 1.0, 0.02)

    @property
    def occluded_fraction(self) -> float:
        return float(1 - self.gt_visibility.mean())

    @property
    def visibility_auc(self) -> float:
        return auc_score(self.visibility, self.gt_visibility)

    def save_npz(self, path: str | Path) -> None:
        """Write the predictions NPZ of the handvis-multiview format (atomically)."""
        with atomic_path(Path(path)) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, points_2d=self.points_2d, visibility=self.visibility, view_conf=self.view_conf,
                         gt_points_2d=self.gt_points_2d, gt_visibility=self.gt_visibility,
                         gt_joints_3d=self.joints_3d, P=self.projections)


def simulate(num_frames: int = 400, num_views: int = 8, *, seed: int = 0, auc: float = 0.9,
             logit_noise: float = 1.0, width: int = 640, height: int = 480, focal: float = 610.0,
             visible_sigma: float = 2.0, visible_gross: float = 0.02, occluded_sigma: float = 12.0,
             occluded_gross: float = 0.30, gross_px: tuple[float, float] = (25.0, 70.0),
             capsule_radius: float = 0.009, object_radius: tuple[float, float] = (0.025, 0.05)
             ) -> SyntheticBenchmark:
    """Simulate ``num_frames`` frames seen by ``num_views`` cameras.

    Predicted visibility = sigmoid(+-sep + N(0, 2 * logit_noise)) with sep chosen so that
    its ROC-AUC against the true visibility is ``auc`` (in expectation): AUC = Phi(sep*sqrt(2)/sigma).
    """
    rng = np.random.default_rng(seed)
    F, V, J = int(num_frames), int(num_views), NUM_JOINTS
    K, R, t = ring_rig(rng, F, V, focal=focal, width=width, height=height)
    hand, palm, normal = random_hand(rng, F)
    offset = rng.normal(0, 0.03, (F, 1, 3))
    X = hand + offset
    palm = palm[:, None] + offset
    radius = rng.uniform(*object_radius, F)
    # The object sits against the palm side (-normal), partly under the fingers.
    obj = palm[:, 0] - normal * (radius + 0.035)[:, None] + rng.normal(0, 0.01, (F, 3))

    C = -np.einsum("fvji,fvj->fvi", R, t)                                      # (F,V,3) centres
    xc = np.einsum("fvij,fkj->fvki", R, X) + t[:, :, None]                      # (F,V,J,3)
    uv = np.einsum("fvij,fvkj->fvki", K, xc)
    gt2d = uv[..., :2] / uv[..., 2:3]

    # Occlusion by bone capsules that do not touch the joint.
    caps = np.array(_CAPSULES)
    adjacent = (caps[None, :, 0] == np.arange(J)[:, None]) | (caps[None, :, 1] == np.arange(J)[:, None])
    ray0 = np.broadcast_to(C[:, :, None, None], (F, V, J, len(caps), 3))
    ray1 = np.broadcast_to(X[:, None, :, None], (F, V, J, len(caps), 3))
    q0 = np.broadcast_to(X[:, None, None, caps[:, 0]], (F, V, J, len(caps), 3))
    q1 = np.broadcast_to(X[:, None, None, caps[:, 1]], (F, V, J, len(caps), 3))
    dist, s = _segment_distance(ray0, ray1, q0, q1)
    ray_len = np.linalg.norm(X[:, None] - C[:, :, None], axis=-1)[..., None]  # (F,V,J,1)
    in_front = s * ray_len < ray_len - capsule_radius                           # strictly before the joint
    occ_bone = np.any((dist < capsule_radius) & in_front & ~adjacent[None, None], axis=-1)
    # Occlusion by the object sphere.
    d_cam = X[:, None] - C[:, :, None]                                          # (F,V,J,3)
    to_obj = obj[:, None, None] - C[:, :, None]
    s_obj = np.clip(np.einsum("fvjk,fvjk->fvj", to_obj, d_cam) / np.einsum("fvjk,fvjk->fvj", d_cam, d_cam), 0, 1)
    closest = C[:, :, None] + s_obj[..., None] * d_cam
    occ_obj = np.linalg.norm(closest - obj[:, None, None], axis=-1) < radius[:, None, None]
    outside = (gt2d[..., 0] < 0) | (gt2d[..., 0] >= width) | (gt2d[..., 1] < 0) | (gt2d[..., 1] >= height)
    visible = ~(occ_bone | occ_obj | outside) & (xc[..., 2] > 0)

    def gross(n_shape):
        mag = rng.uniform(*gross_px, n_shape)
        ang = rng.uniform(0, 2 * np.pi, n_shape)
        return np.stack([mag * np.cos(ang), mag * np.sin(ang)], -1)

    shape = (F, V, J)
    noise = np.where(visible[..., None], rng.normal(0, visible_sigma, shape + (2,)),
                     rng.normal(0, occluded_sigma, shape + (2,)))
    p_gross = np.where(visible, visible_gross, occluded_gross)
    noise += np.where((rng.random(shape) < p_gross)[..., None], gross(shape), 0.0)
    det = gt2d + noise

    view_conf = np.clip(0.55 + 0.45 * visible.mean(-1) + rng.normal(0, 0.05, (F, V)), 0.0, 1.0)
    sigma = 2 * logit_noise
    sep = sigma * _probit(min(max(auc, 0.5), 1 - 1e-9)) / sqrt(2)
    logit = np.where(visible, sep, -sep) + rng.normal(0, sigma, shape)
    vis_pred = 1 / (1 + np.exp(-logit))
    return SyntheticBenchmark(K=K, R=R, t=t, joints_3d=X, gt_points_2d=gt2d, gt_visibility=visible.astype(float),
                              points_2d=det, view_conf=view_conf, visibility=vis_pred, width=width,
                              height=height, params=dict(num_frames=F, num_views=V, seed=seed, auc=auc,
                                                         logit_noise=logit_noise, occluded_sigma=occluded_sigma,
                                                         occluded_gross=occluded_gross))
