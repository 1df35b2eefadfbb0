"""Analytic scene primitives (tapered capsule, ellipsoid, box, capped cylinder), their ray casts, and the light.

Every primitive owns its geometry: ``bounds()`` (axis-aligned box), ``intersect(d)`` (ray
cast from the origin), ``local_coords(X)`` (its own frame, for surface patterns) and
``transformed(R, t)`` (the same primitive in another frame). ``intersect`` takes unit rays
d (h, w, 3) from the camera centre (the origin of the current frame) and returns t (h, w)
(inf = miss), unit-or-unnormalised normals (h, w, 3) and a per-ray parameter (the cone's
axial position s in [0, 1]; None for the others).
"""
from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Material", "Primitive", "Cone", "Ellipsoid", "Box", "Cylinder", "Scene"]


@dataclass
class Lighting:
    """Key light direction (3,) in camera frame (towards the light), colours and ambient."""

    direction: np.ndarray
    color: np.ndarray = field(default_factory=lambda: np.ones(3))
    ambient: float = 0.35
    diffuse: float = 0.75


@dataclass
class Material:
    """albedo (3,) RGB in [0,1]; a second colour for checker/stripe patterns; specular.

    skin: palm-side lightening and nails; palmar (3,) world direction of the palm side.
    """

    albedo: np.ndarray
    part: int
    albedo2: np.ndarray | None = None
    pattern: int = 0  # 0 plain, 1 checker, 2 stripes (in the primitive's own frame)
    cell: float = 0.02
    spec: float = 0.1
    shininess: float = 16.0
    skin: np.ndarray | None = None  # (palm colour, nail colour) stacked (2, 3) for skin
    palmar: np.ndarray | None = None
    nail: bool = False

    def rotated(self, R: np.ndarray) -> "Material":
        """The material seen in a frame rotated by R (3, 3): only the palm direction turns."""
        return self if self.palmar is None else dataclasses.replace(self, palmar=R @ self.palmar)


def _sqrt_pos(h: np.ndarray) -> np.ndarray:
    return np.sqrt(np.maximum(h, 0.0))


def _frame(axis: np.ndarray) -> np.ndarray:
    """Rows e1, e2, axis (3, 3): an orthonormal frame whose last row is the unit ``axis`` (3,)."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(axis, e1), axis])


class Primitive(ABC):
    """What the renderer asks of a primitive; every subclass is a dataclass ending in ``mat``."""

    mat: Material

    @abstractmethod
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds (lo (3,), hi (3,)) in the primitive's current frame."""

    @abstractmethod
    def intersect(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Nearest hit of unit rays d (h, w, 3) from the origin: t (h, w), normals (h, w, 3), s or None."""

    @abstractmethod
    def local_coords(self, X: np.ndarray) -> np.ndarray:
        """Surface points X (n, 3) in the primitive's own frame (n, 3), for checker/stripe patterns."""

    @abstractmethod
    def transformed(self, R: np.ndarray, t: np.ndarray) -> "Primitive":
        """The same primitive in another frame: X' = R X + t (directions rotate only)."""


@dataclass
class Cone(Primitive):
    """Tapered capsule: spheres (a, ra) and (b, rb) and the cone tangent to both (a == b: a sphere)."""

    a: np.ndarray
    b: np.ndarray
    ra: float
    rb: float
    mat: Material

    def bounds(self):
        return np.minimum(self.a - self.ra, self.b - self.rb), np.maximum(self.a + self.ra, self.b + self.rb)

    def intersect(self, d):
        a, b, ra, rb = self.a, self.b, self.ra, self.rb
        da, db = d @ a, d @ b
        ha = da * da - (a @ a - ra * ra)
        hb = db * db - (b @ b - rb * rb)
        ta = np.where(ha >= 0, da - _sqrt_pos(ha), np.inf)
        tb = np.where(hb >= 0, db - _sqrt_pos(hb), np.inf)
        t = np.minimum(ta, tb)
        s = (tb < ta).astype(float)
        ba = b - a
        rr = ra - rb
        d2 = ba @ ba - rr * rr
        if d2 > 1e-12:
            # Envelope of the spheres c(s) = a + s ba, r(s) = ra - s rr. For a surface point X,
            # with u = X - a and y = u.ba - ra rr, the tangent sphere is s = y / d2 and the
            # envelope is |u|^2 - y^2 / d2 - ra^2 = 0, a quadratic in the ray parameter.
            m2 = d @ ba
            y0 = -(a @ ba) - ra * rr
            k2 = d2 - m2 * m2
            k1 = -d2 * da - y0 * m2
            k0 = d2 * (a @ a - ra * ra) - y0 * y0
            h = k1 * k1 - k0 * k2
            with np.errstate(divide="ignore", invalid="ignore"):
                tc = (-k1 - _sqrt_pos(h)) / k2
            y = y0 + tc * m2
            ok = (h >= 0) & (k2 > 1e-12) & (y > 0) & (y < d2) & (tc < t) & (tc > 0)
            t = np.where(ok, tc, t)
            s = np.where(ok, y / d2, s)
        with np.errstate(invalid="ignore"):  # misses: inf * 0 for a ray with a zero component
            X = t[..., None] * d
            centre = a + s[..., None] * ba
            n = (X - centre) / (ra - s * rr)[..., None]
        return t, n, s

    def local_coords(self, X):
        return X - self.a

    def transformed(self, R, t):
        return Cone(R @ self.a + t, R @ self.b + t, self.ra, self.rb, self.mat.rotated(R))


@dataclass
class Ellipsoid(Primitive):
    """X = center + A u for unit vectors u; A (3, 3) may include a reflection."""

    center: np.ndarray
    A: np.ndarray
    mat: Material

    def bounds(self):
        e = np.sqrt((self.A ** 2).sum(1))
        return self.center - e, self.center + e

    def intersect(self, d):
        Ai = np.linalg.inv(self.A)
        dl = d @ Ai.T
        ol = -Ai @ self.center
        qa = (dl * dl).sum(-1)
        qb = dl @ ol
        h = qb * qb - qa * (ol @ ol - 1.0)
        t = np.where(h >= 0, (-qb - _sqrt_pos(h)) / qa, np.inf)
        w = ol + np.where(np.isfinite(t), t, 0.0)[..., None] * dl
        n = w @ Ai  # gradient of |A^-1 (X - c)|^2
        return t, n, None

    def local_coords(self, X):
        return X - self.center

    def transformed(self, R, t):
        return Ellipsoid(R @ self.center + t, R @ self.A, self.mat.rotated(R))


@dataclass
class Box(Primitive):
    """Oriented box: centre, rotation (columns = box axes), half extents (3,)."""

    center: np.ndarray
    R: np.ndarray
    half: np.ndarray
    mat: Material

    def bounds(self):
        e = np.abs(self.R) @ self.half
        return self.center - e, self.center + e

    def intersect(self, d):
        R, half = self.R, self.half
        dl = d @ R
        dl = np.where(np.abs(dl) < 1e-12, 1e-12, dl)
        ol = -(R.T @ self.center)
        t1 = (-half - ol) / dl
        t2 = (half - ol) / dl
        tmin = np.minimum(t1, t2)
        tn = tmin.max(-1)
        tf = np.maximum(t1, t2).min(-1)
        t = np.where((tn <= tf) & (tn > 0), tn, np.inf)
        axis = tmin.argmax(-1)
        sign = -np.sign(np.take_along_axis(dl, axis[..., None], -1))
        n = R.T[axis] * sign
        return t, n, None

    def local_coords(self, X):
        return (X - self.center) @ self.R

    def transformed(self, R, t):
        return Box(R @ self.center + t, R @ self.R, self.half, self.mat.rotated(R))


@dataclass
class Cylinder(Primitive):
    """Capped cylinder from a to b with radius r."""

    a: np.ndarray
    b: np.ndarray
    r: float
    mat: Material

    def bounds(self):
        return np.minimum(self.a, self.b) - self.r, np.maximum(self.a, self.b) + self.r

    def intersect(self, d):
        a, r = self.a, self.r
        L = np.linalg.norm(self.b - a)
        F = _frame((self.b - a) / L)
        dl = d @ F.T
        ol = F @ (-a)
        qa = dl[..., 0] ** 2 + dl[..., 1] ** 2
        qb = dl[..., 0] * ol[0] + dl[..., 1] * ol[1]
        h = qb * qb - qa * (ol[0] ** 2 + ol[1] ** 2 - r * r)
        with np.errstate(divide="ignore", invalid="ignore"):
            ts = (-qb - _sqrt_pos(h)) / qa
            zs = ol[2] + ts * dl[..., 2]
            t = np.where((h >= 0) & (qa > 1e-12) & (zs >= 0) & (zs <= L) & (ts > 0), ts, np.inf)
            n = np.zeros_like(d)
            for cap, sgn in ((0.0, -1.0), (L, 1.0)):
                tc = (cap - ol[2]) / dl[..., 2]
                px = ol[0] + tc * dl[..., 0]
                py = ol[1] + tc * dl[..., 1]
                ok = (tc > 0) & (px * px + py * py <= r * r) & (tc < t)
                t = np.where(ok, tc, t)
                n = np.where(ok[..., None], sgn * F[2], n)
            side = ~np.isinf(t) & ~(np.abs(n).sum(-1) > 0)
            X = t[..., None] * dl + ol
            radial = np.stack([X[..., 0], X[..., 1], np.zeros_like(t)], -1) @ F
            n = np.where(side[..., None], radial, n)
        return t, n, None

    def local_coords(self, X):
        # (arc length around the axis, height along it, 0): stripes run around the cylinder.
        F = _frame((self.b - self.a) / np.linalg.norm(self.b - self.a))
        loc = (X - self.a) @ F.T
        ang = np.arctan2(loc[:, 1], loc[:, 0]) * self.r
        return np.stack([ang, loc[:, 2], np.zeros_like(ang)], -1)

    def transformed(self, R, t):
        return Cylinder(R @ self.a + t, R @ self.b + t, self.r, self.mat.rotated(R))


@dataclass
class Scene:
    """Primitives in world coordinates."""

    prims: list[Primitive] = field(default_factory=list)

    def transformed(self, R: np.ndarray, t: np.ndarray) -> "Scene":
        """The scene in another frame: X' = R X + t (directions rotate only)."""
        return Scene([p.transformed(R, t) for p in self.prims])
