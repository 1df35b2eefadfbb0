"""Rotations and small shared 3D maths (numpy, float64), in one place.

Every function is pure; shapes are in the docstrings. Cameras live in :mod:`handvis.triangulation.camera`.
"""
from __future__ import annotations

import numpy as np

__all__ = ["rodrigues", "rq_decomposition", "random_rotations", "random_rotation", "look_at_rotation"]


def rodrigues(rvec: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) from a Rodrigues (axis * angle) vector (3,), as cv2.Rodrigues."""
    rvec = np.asarray(rvec, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(rvec))
    if theta < 1e-15:
        return np.eye(3)
    k = rvec / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * (kx @ kx)


def rq_decomposition(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a (3, 3) matrix into upper-triangular K (positive diagonal) and rotation R, M = K @ R."""
    # RQ via QR of the row/column-reversed transpose.
    flip = np.eye(3)[::-1]
    q, r = np.linalg.qr((flip @ M).T)
    K = flip @ r.T @ flip
    R = flip @ q.T
    signs = np.diag(np.sign(np.where(np.diag(K) == 0, 1.0, np.diag(K))))
    K, R = K @ signs, signs @ R
    if np.linalg.det(R) < 0:  # P is only defined up to scale: absorb -1 so that R is a rotation
        R = -R
        K = -K
    return K, R


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """n uniformly random rotation matrices (n, 3, 3), from normalised Gaussian quaternions.

    Draws ``rng.normal(size=(n, 4))``, so ``n`` calls with ``n=1`` consume the generator
    exactly like one call with ``n`` (renders stay reproducible whichever is used).
    """
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], axis=1)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """One uniformly random rotation matrix (3, 3)."""
    return random_rotations(rng, 1)[0]


def look_at_rotation(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """World-to-camera rotation (3, 3) of a camera at ``eye`` (3,) looking at ``target`` (3,).

    Rows are the camera's x, y, z axes in world coordinates: z points at the target and
    image y points away from ``up`` (OpenCV convention: y down).
    """
    fwd = np.asarray(target, dtype=np.float64) - np.asarray(eye, dtype=np.float64)
    fwd = fwd / np.linalg.norm(fwd)
    x = np.cross(fwd, up)
    if np.linalg.norm(x) < 1e-6:  # looking straight along up: any perpendicular will do
        x = np.cross(fwd, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(fwd, x)
    return np.stack([x, y, fwd])
