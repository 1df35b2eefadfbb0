"""A procedural hand renderer (ray cast + z-buffer) with exact per-joint visibility labels.

A scene is a list of analytic primitives in world coordinates (tapered capsules, ellipsoids,
boxes, capped cylinders). Each primitive is ray cast only inside the pixel box its bounds
project to, and a z-buffer keeps the nearest hit, so depth, surface normals and part ids
are exact per pixel. A joint is ``visible`` iff the point of its joint sphere nearest to
the camera is not covered in the z-buffer; otherwise the part id at that pixel says who
covers it (``self_occluded`` by the hand itself, ``object_occluded`` by an object or the
second hand); joints projecting outside the image are ``outside``.

Camera convention: pinhole, world-to-camera x_cam = R X + t, pixel = K x_cam / z, pixel
(i, j) has its centre at (u, v) = (i, j). Depth is the camera z in metres (+inf = background).
Part ids: 0 background; 1..31 the annotated hand (1..20 the segment ending at that joint,
see hand_model.PART_*); 32..63 objects; 64..95 the second hand (64 + its hand part id).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from handvis.camera import Camera
from handvis.data import hand_model as hm
from handvis.geometry import look_at_rotation, random_rotation
from handvis.joints import NUM_JOINTS

LABELS: tuple[str, ...] = ("visible", "self_occluded", "object_occluded", "outside")
VISIBLE, SELF_OCCLUDED, OBJECT_OCCLUDED, OUTSIDE = range(4)
OBJECT_BASE = 32
SECOND_HAND_BASE = 64
NEAR = 0.02  # metres: nothing may come closer to a camera than this
# Depth tolerance of the visibility test: a joint counts as covered only if something is
# this much nearer than its front point (absorbs the knuckle bumps and the rounding of
# the cone-to-cap seams).
VIS_TOL = 0.003


# ------------------------------------------------------------------------------ camera
def look_at(eye: np.ndarray, target: np.ndarray, f: float, width: int, height: int,
            up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> Camera:
    """A camera at ``eye`` looking at ``target`` with image y pointing away from ``up``."""
    R = look_at_rotation(eye, target, up)
    K = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    return Camera(K, R, -R @ eye, width=width, height=height)


# --------------------------------------------------------------------------- primitives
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


@dataclass
class Cone:
    """Tapered capsule: spheres (a, ra) and (b, rb) and the cone tangent to both."""

    a: np.ndarray
    b: np.ndarray
    ra: float
    rb: float
    mat: Material


@dataclass
class Ellipsoid:
    """X = center + A u for unit vectors u; A (3, 3) may include a reflection."""

    center: np.ndarray
    A: np.ndarray
    mat: Material


@dataclass
class Box:
    """Oriented box: centre, rotation (columns = box axes), half extents (3,)."""

    center: np.ndarray
    R: np.ndarray
    half: np.ndarray
    mat: Material


@dataclass
class Cylinder:
    """Capped cylinder from a to b with radius r."""

    a: np.ndarray
    b: np.ndarray
    r: float
    mat: Material


@dataclass
class Scene:
    """Primitives in world coordinates."""

    prims: list = field(default_factory=list)

    def transformed(self, R: np.ndarray, t: np.ndarray) -> "Scene":
        """The scene in another frame: X' = R X + t (directions rotate only)."""
        out = []
        for p in self.prims:
            m = p.mat
            if m.palmar is not None:
                m = Material(**{**m.__dict__, "palmar": R @ m.palmar})
            if isinstance(p, Cone):
                out.append(Cone(R @ p.a + t, R @ p.b + t, p.ra, p.rb, m))
            elif isinstance(p, Ellipsoid):
                out.append(Ellipsoid(R @ p.center + t, R @ p.A, m))
            elif isinstance(p, Box):
                out.append(Box(R @ p.center + t, R @ p.R, p.half, m))
            else:
                out.append(Cylinder(R @ p.a + t, R @ p.b + t, p.r, m))
        return Scene(out)


def _bounds(p) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounds (lo, hi) of a primitive in its current frame."""
    if isinstance(p, Cone):
        return np.minimum(p.a - p.ra, p.b - p.rb), np.maximum(p.a + p.ra, p.b + p.rb)
    if isinstance(p, Ellipsoid):
        e = np.sqrt((p.A ** 2).sum(1))
        return p.center - e, p.center + e
    if isinstance(p, Box):
        e = np.abs(p.R) @ p.half
        return p.center - e, p.center + e
    return np.minimum(p.a, p.b) - p.r, np.maximum(p.a, p.b) + p.r


# ------------------------------------------------------------------ ray intersections
# Every function takes unit rays d (h, w, 3) from the camera centre (the origin) and returns
# t (h, w) (inf = miss), unit normals (h, w, 3) and a per-ray parameter (the cone's axial s).
def _sqrt_pos(h: np.ndarray) -> np.ndarray:
    return np.sqrt(np.maximum(h, 0.0))


def _hit_cone(d, a, b, ra, rb):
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
    X = t[..., None] * d
    centre = a + s[..., None] * ba
    with np.errstate(invalid="ignore"):
        n = (X - centre) / (ra - s * rr)[..., None]
    return t, n, s


def _hit_ellipsoid(d, c, A):
    Ai = np.linalg.inv(A)
    dl = d @ Ai.T
    ol = -Ai @ c
    qa = (dl * dl).sum(-1)
    qb = dl @ ol
    h = qb * qb - qa * (ol @ ol - 1.0)
    t = np.where(h >= 0, (-qb - _sqrt_pos(h)) / qa, np.inf)
    w = ol + np.where(np.isfinite(t), t, 0.0)[..., None] * dl
    n = w @ Ai  # gradient of |A^-1 (X - c)|^2
    return t, n, None


def _hit_box(d, c, R, half):
    dl = d @ R
    dl = np.where(np.abs(dl) < 1e-12, 1e-12, dl)
    ol = -(R.T @ c)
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


def _frame(axis: np.ndarray) -> np.ndarray:
    """Rows e1, e2, axis: an orthonormal frame whose last row is ``axis``."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(axis, e1), axis])


def _hit_cylinder(d, a, b, r):
    L = np.linalg.norm(b - a)
    F = _frame((b - a) / L)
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


# ------------------------------------------------------------------------------ render
@dataclass
class Lighting:
    """Key light direction (3,) in camera frame (towards the light), colours and ambient."""

    direction: np.ndarray
    color: np.ndarray = field(default_factory=lambda: np.ones(3))
    ambient: float = 0.35
    diffuse: float = 0.75


@dataclass
class Render:
    """image (H, W, 3) uint8 RGB; depth (H, W) float32 metres (inf = nothing); part_ids (H, W) int16."""

    image: np.ndarray
    depth: np.ndarray
    part_ids: np.ndarray


def window_rays(K: np.ndarray, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
    """Unit ray directions (y1-y0, x1-x0, 3) in the camera frame through those pixel centres."""
    u, v = np.meshgrid(np.arange(x0, x1, dtype=float), np.arange(y0, y1, dtype=float))
    pix = np.stack([u, v, np.ones_like(u)], -1)
    rays = pix @ np.linalg.inv(K).T
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    return rays


def camera_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Unit ray directions (H, W, 3) in the camera frame through every pixel centre."""
    return window_rays(K, 0, 0, width, height)


def _pixel_box(p, K: np.ndarray, width: int, height: int) -> tuple[int, int, int, int] | None:
    """Pixel window (x0, y0, x1, y1) holding the projection of primitive p (camera frame)."""
    lo, hi = _bounds(p)
    if hi[2] <= NEAR:
        return None
    if lo[2] <= NEAR:
        return 0, 0, width, height
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    uv = corners @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    x0, y0 = np.floor(uv.min(0)).astype(int)
    x1, y1 = np.ceil(uv.max(0)).astype(int) + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
    if x0 >= x1 or y0 >= y1:
        return None
    return x0, y0, x1, y1


def _intersect(p, d):
    if isinstance(p, Cone):
        return _hit_cone(d, p.a, p.b, p.ra, p.rb)
    if isinstance(p, Ellipsoid):
        return _hit_ellipsoid(d, p.center, p.A)
    if isinstance(p, Box):
        return _hit_box(d, p.center, p.R, p.half)
    return _hit_cylinder(d, p.a, p.b, p.r)


def _local_coords(p, X: np.ndarray) -> np.ndarray:
    """Hit points (n, 3) in the primitive's own frame (for checker/stripe patterns)."""
    if isinstance(p, Box):
        return (X - p.center) @ p.R
    if isinstance(p, Cylinder):
        F = _frame((p.b - p.a) / np.linalg.norm(p.b - p.a))
        loc = (X - p.a) @ F.T
        ang = np.arctan2(loc[:, 1], loc[:, 0]) * p.r
        return np.stack([ang, loc[:, 2], np.zeros_like(ang)], -1)
    if isinstance(p, Ellipsoid):
        return (X - p.center)
    return X - p.a


def rasterize(scene: Scene, camera: Camera, cull: bool = True):
    """Ray cast ``scene`` (world frame) into depth (H, W), part ids, normals and albedo.

    Returns depth (H, W) float64, part_ids (H, W) int16, normals (H, W, 3) camera frame,
    albedo (H, W, 3), spec (H, W), shininess (H, W). With cull=False every primitive is
    cast over the full image (the slow reference path used by the benchmark).
    """
    W, H = camera.width, camera.height
    cam_scene = scene.transformed(camera.R, camera.t)
    depth = np.full((H, W), np.inf)
    part = np.zeros((H, W), np.int16)
    normal = np.zeros((H, W, 3), np.float32)
    albedo = np.zeros((H, W, 3), np.float32)
    spec = np.zeros((H, W), np.float32)
    shin = np.ones((H, W), np.float32)
    for p in cam_scene.prims:
        win = _pixel_box(p, camera.K, W, H) if cull else (0, 0, W, H)
        if win is None:
            continue
        x0, y0, x1, y1 = win
        d = window_rays(camera.K, x0, y0, x1, y1)
        t, n, s = _intersect(p, d)
        z = t * d[..., 2]
        zb = depth[y0:y1, x0:x1]
        m = (z < zb) & (z > NEAR)
        if not m.any():
            continue
        nm = n[m]
        nm /= np.linalg.norm(nm, axis=-1, keepdims=True) + 1e-12
        mat = p.mat
        alb = np.broadcast_to(mat.albedo, nm.shape).copy()
        if mat.pattern and mat.albedo2 is not None:
            loc = _local_coords(p, t[m][:, None] * d[m]) / mat.cell
            if mat.pattern == 1:
                sel = (np.floor(loc[:, 0]) + np.floor(loc[:, 1]) + np.floor(loc[:, 2])) % 2 == 1
            else:
                sel = np.floor(loc[:, 1] * 1.0) % 2 == 1
            alb[sel] = mat.albedo2
        if mat.skin is not None:
            # Palms are lighter and pinker than the back of the hand; nails on the dorsal tips.
            palm_side = np.clip(nm @ mat.palmar, 0.0, 1.0)[:, None]
            alb = alb + (mat.skin[0] - alb) * (0.85 * palm_side)
            if mat.nail and s is not None:
                nail = (s[m] > 0.35) & (nm @ mat.palmar < -0.45)
                alb[nail] = mat.skin[1]
        zb[m] = z[m]
        part[y0:y1, x0:x1][m] = mat.part
        normal[y0:y1, x0:x1][m] = nm
        albedo[y0:y1, x0:x1][m] = alb
        spec[y0:y1, x0:x1][m] = mat.spec
        shin[y0:y1, x0:x1][m] = mat.shininess
    return depth, part, normal, albedo, spec, shin


def shade(normal, albedo, spec, shin, part, K: np.ndarray, light: Lighting, background: np.ndarray) -> np.ndarray:
    """Lambert (wrapped, for a soft skin look) + hemispheric ambient + Blinn specular -> float RGB."""
    fg = part > 0
    n = normal[fg]
    L = (light.direction / np.linalg.norm(light.direction)).astype(np.float32)
    yy, xx = np.nonzero(fg)
    V = -np.stack([xx, yy, np.ones_like(xx)], -1) @ np.linalg.inv(K).T
    V = (V / np.linalg.norm(V, axis=-1, keepdims=True)).astype(np.float32)
    wrap = 0.25
    lam = np.clip((n @ L + wrap) / (1 + wrap), 0.0, 1.0)
    sky = 0.85 + 0.15 * (-n[:, 1])  # surfaces facing up (image -y) get a little more ambient
    Hv = L + V
    Hv /= np.linalg.norm(Hv, axis=-1, keepdims=True)
    sp = spec[fg] * np.clip((n * Hv).sum(-1), 0, 1) ** shin[fg] * (lam > 0)
    col = albedo[fg] * (light.ambient * sky[:, None] + light.diffuse * lam[:, None] * light.color)
    col += sp[:, None] * light.color
    out = background.copy()
    out[fg] = col
    return out


def finish_image(rgb: np.ndarray, part: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Anti-alias object edges, add camera blur and noise, and quantise to uint8 RGB."""
    pid = part.astype(np.uint8)
    edge = cv2.dilate(pid, np.ones((3, 3), np.uint8)) != cv2.erode(pid, np.ones((3, 3), np.uint8))
    rgb = rgb.astype(np.float32)
    blurred = cv2.GaussianBlur(rgb, (3, 3), 0.7)
    rgb[edge] = blurred[edge]
    if rng.random() < 0.3:
        rgb = cv2.GaussianBlur(rgb, (0, 0), float(rng.uniform(0.4, 1.1)))
    rgb += rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(rng.uniform(0.003, 0.02))
    return (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def render(scene: Scene, camera: Camera, light: Lighting, background: np.ndarray,
           rng: np.random.Generator, cull: bool = True) -> Render:
    """Render a scene: image (H, W, 3) uint8, depth (H, W) float32, part ids (H, W) int16."""
    depth, part, normal, albedo, spec, shin = rasterize(scene, camera, cull)
    rgb = shade(normal, albedo, spec, shin, part, camera.K, light, background)
    return Render(finish_image(rgb, part, rng), depth.astype(np.float32), part)


# ------------------------------------------------------------------------- visibility
def joint_spheres(skel: hm.HandSkeleton) -> tuple[np.ndarray, np.ndarray]:
    """Centres (21, 3) and radii (21,) of the joint spheres in the hand frame.

    Fingertip keypoints lie on the end of the surface, so their sphere is the tip cap.
    """
    centres = skel.joints.copy()
    for tip in (4, 8, 12, 16, 20):
        centres[tip] = skel.joints[tip] - skel.direction[tip] * skel.radius[tip]
    return centres, skel.radius.copy()


def label_joints(keypoints_2d: np.ndarray, centres_cam: np.ndarray, radii: np.ndarray, K: np.ndarray,
                 depth: np.ndarray, part_ids: np.ndarray, part_offset: int = 0) -> np.ndarray:
    """Per-joint label codes (21,) in LABELS order from a rendered z-buffer.

    keypoints_2d (21, 2) pixels; centres_cam (21, 3) joint sphere centres in the camera frame;
    radii (21,); depth (H, W) and part_ids (H, W) from the same render. A joint is covered
    when the z-buffer at its front point's pixel is nearer than that point by more than
    VIS_TOL; covering by the joint's own adjacent segments counts only beyond its radius
    (those segments enclose the joint, they do not hide it).
    """
    H, W = depth.shape
    labels = np.full(NUM_JOINTS, VISIBLE, np.int64)
    front = centres_cam - radii[:, None] * centres_cam / np.linalg.norm(centres_cam, axis=1, keepdims=True)
    uvf = front @ K.T
    uvf = uvf[:, :2] / uvf[:, 2:]
    for j in range(NUM_JOINTS):
        u, v = keypoints_2d[j]
        if not (0.0 <= u <= W - 1 and 0.0 <= v <= H - 1) or centres_cam[j, 2] <= NEAR:
            labels[j] = OUTSIDE
            continue
        i = int(np.clip(np.rint(uvf[j, 0]), 0, W - 1))
        k = int(np.clip(np.rint(uvf[j, 1]), 0, H - 1))
        zb, pid = float(depth[k, i]), int(part_ids[k, i])
        gap = front[j, 2] - zb  # > 0: something is in front of the joint's front point
        if gap <= VIS_TOL:
            continue
        own = pid - part_offset
        if 0 < own <= hm.HAND_PART_MAX:
            if own in hm.adjacent_parts(j) and gap <= radii[j] + VIS_TOL:
                continue
            labels[j] = SELF_OCCLUDED
        else:
            labels[j] = OBJECT_OCCLUDED
    return labels


# ------------------------------------------------------------------------- appearance
# Skin albedos (linear-ish RGB in [0,1]) from very light to very dark.
_SKIN_ANCHORS = np.array([
    [0.96, 0.80, 0.71], [0.92, 0.72, 0.60], [0.84, 0.62, 0.48], [0.74, 0.52, 0.38],
    [0.60, 0.40, 0.28], [0.46, 0.30, 0.20], [0.34, 0.21, 0.14],
])


def random_skin(rng: np.random.Generator) -> np.ndarray:
    """(3, 3): back-of-hand skin, palm skin and nail colours."""
    x = rng.uniform(0, len(_SKIN_ANCHORS) - 1)
    i = int(x)
    j = min(i + 1, len(_SKIN_ANCHORS) - 1)
    skin = _SKIN_ANCHORS[i] * (1 - (x - i)) + _SKIN_ANCHORS[j] * (x - i)
    skin = np.clip(skin * rng.uniform(0.92, 1.05) + rng.normal(0, 0.015, 3), 0.05, 1.0)
    palm = np.clip(skin + (np.array([1.0, 0.78, 0.70]) - skin) * 0.35, 0, 1)
    nail = np.clip(skin * 0.55 + np.array([0.92, 0.78, 0.76]) * 0.45, 0, 1)
    return np.stack([skin, palm, nail])


def hand_scene(skel: hm.HandSkeleton, R: np.ndarray, T: np.ndarray, skin: np.ndarray,
               part_offset: int = 0, forearm: bool = True) -> Scene:
    """The hand's surface placed in the world: X_world = R X_hand + T."""
    surf = hm.hand_surface(skel, forearm=forearm)
    tones = skin[1:]
    prims = []
    for a, b, ra, rb, pid, pal, nail in zip(surf.cone_a, surf.cone_b, surf.cone_ra, surf.cone_rb,
                                            surf.cone_part, surf.cone_palmar, surf.cone_nail):
        mat = Material(skin[0], int(pid) + part_offset, spec=0.12, shininess=14.0, skin=tones,
                       palmar=pal, nail=bool(nail))
        prims.append(Cone(a, b, float(ra), float(rb), mat))
    for c, A, pid, pal in zip(surf.ell_center, surf.ell_A, surf.ell_part, surf.ell_palmar):
        forearm_part = pid == hm.PART_FOREARM
        mat = Material(skin[0] * (0.97 if forearm_part else 1.0), int(pid) + part_offset, spec=0.1,
                       shininess=12.0, skin=None if forearm_part else tones, palmar=pal)
        prims.append(Ellipsoid(c, A, mat))
    return Scene(prims).transformed(R, T)


def _random_color(rng: np.random.Generator) -> np.ndarray:
    hsv = np.uint8([[[rng.integers(0, 180), rng.integers(30, 255), rng.integers(40, 255)]]])
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(float) / 255.0


def random_background(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A textured background (H, W, 3) float32 in [0, 1]: noise, gradient, stripes, checker, blobs.

    Drawn at half resolution and upsampled (backgrounds are smooth; this halves the cost).
    """
    full_h, full_w = height, width
    height, width = max(16, (height + 1) // 2), max(16, (width + 1) // 2)

    def one(kind: str) -> np.ndarray:
        c1, c2 = _random_color(rng), _random_color(rng)
        yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
        ang = rng.uniform(0, np.pi)
        along = (xx * np.cos(ang) + yy * np.sin(ang)) / max(height, width)
        if kind == "gradient":
            w = np.clip(along - along.min(), 0, None)
            w = (w / max(w.max(), 1e-6))[..., None]
        elif kind == "noise":
            w = np.zeros((height, width), np.float32)
            for octave, amp in ((4, 0.5), (12, 0.3), (40, 0.2)):
                small = rng.random((octave, octave)).astype(np.float32)
                w += amp * cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
            w = np.clip(w, 0, 1)[..., None]
        elif kind == "stripes":
            freq = rng.uniform(3, 25)
            w = (0.5 + 0.5 * np.sin(along * freq * 2 * np.pi))[..., None]
            if rng.random() < 0.5:
                w = (w > 0.5).astype(np.float32)
        elif kind == "checker":
            cell = rng.uniform(4, 24) / max(height, width)
            ortho = (-xx * np.sin(ang) + yy * np.cos(ang)) / max(height, width)
            w = ((np.floor(along / cell) + np.floor(ortho / cell)) % 2)[..., None].astype(np.float32)
        else:  # blobs
            img = np.empty((height, width, 3), np.float32)
            img[:] = c1
            for _ in range(int(rng.integers(3, 12))):
                centre = (int(rng.integers(0, width)), int(rng.integers(0, height)))
                rad = int(rng.integers(max(height, width) // 20, max(height, width) // 4))
                cv2.circle(img, centre, rad, _random_color(rng).tolist(), -1)
            return cv2.GaussianBlur(img, (0, 0), rng.uniform(2, 12))
        return (c1 * (1 - w) + c2 * w).astype(np.float32)

    kinds = ("gradient", "noise", "stripes", "checker", "blobs")
    bg = one(kinds[int(rng.integers(len(kinds)))])
    if rng.random() < 0.5:
        bg = bg * (1 - 0.4) + one(kinds[int(rng.integers(len(kinds)))]) * 0.4
    if rng.random() < 0.4:
        bg = cv2.GaussianBlur(bg, (0, 0), rng.uniform(0.5, 1.5))
    bg = np.clip(bg * rng.uniform(0.6, 1.1), 0, 1).astype(np.float32)
    if (bg.shape[0], bg.shape[1]) != (full_h, full_w):
        bg = cv2.resize(bg, (full_w, full_h), interpolation=cv2.INTER_LINEAR)
    return bg


def random_light(rng: np.random.Generator) -> Lighting:
    """A key light from the camera's side of the scene, slightly tinted."""
    direction = np.array([rng.uniform(-1, 1), rng.uniform(-1, 0.4), -rng.uniform(0.35, 1.3)])
    tint = np.clip(1.0 + rng.normal(0, 0.05, 3), 0.85, 1.1)
    return Lighting(direction, tint, ambient=float(rng.uniform(0.22, 0.42)), diffuse=float(rng.uniform(0.6, 0.9)))


def _object_material(rng: np.random.Generator, part: int) -> Material:
    pattern = int(rng.choice(3, p=[0.6, 0.2, 0.2]))
    return Material(_random_color(rng), part, _random_color(rng), pattern, float(rng.uniform(0.008, 0.03)),
                    spec=float(rng.uniform(0.1, 0.5)), shininess=float(rng.uniform(20, 60)))


def random_object(rng: np.random.Generator, centre: np.ndarray, size: float, part: int):
    """A box, cylinder or sphere of about ``size`` metres centred at ``centre``."""
    kind = rng.choice(["box", "cylinder", "sphere"], p=[0.4, 0.35, 0.25])
    mat = _object_material(rng, part)
    if kind == "box":
        half = size * rng.uniform(0.3, 1.0, 3)
        return Box(centre, random_rotation(rng), half, mat)
    if kind == "cylinder":
        axis = random_rotation(rng)[:, 0]
        length = size * rng.uniform(1.5, 4.0)
        return Cylinder(centre - axis * length / 2, centre + axis * length / 2, size * rng.uniform(0.2, 0.6), mat)
    r = size * rng.uniform(0.4, 0.8)
    return Cone(centre, centre, r, r, mat)


def held_object(rng: np.random.Generator, skel: hm.HandSkeleton, pose_name: str, part: int):
    """An object in the hand frame held by a grasp (cylinder in the fist) or a pinch (small ball)."""
    mat = _object_material(rng, part)
    s = skel.scale
    mirror = np.array([1.0 if skel.is_right else -1.0, 1.0, 1.0])
    if pose_name == "grasp":
        centre = s * mirror * np.array([0.0, 0.080, 0.034])
        axis = mirror * np.array([1.0, rng.uniform(-0.35, 0.1), rng.uniform(-0.2, 0.2)])
        axis /= np.linalg.norm(axis)
        length = rng.uniform(0.08, 0.2)
        r = s * rng.uniform(0.016, 0.026)
        off = rng.uniform(-0.3, 0.3) * length
        return Cylinder(centre - axis * (length / 2 + off), centre + axis * (length / 2 - off), r, mat)
    tips = skel.joints[4], skel.joints[8]
    centre = (tips[0] + tips[1]) / 2 + skel.palmar[8] * 0.004
    r = float(np.clip(np.linalg.norm(tips[0] - tips[1]) * 0.45, 0.007, 0.02))
    return Cone(centre, centre, r, r, mat)


# ---------------------------------------------------------------------------- samples
@dataclass
class Sample:
    """One rendered hand.

    image (H, W, 3) uint8 RGB; depth (H, W) float32 (inf = background); part_ids (H, W) int16;
    keypoints_2d (21, 2) pixels; joints_3d (21, 3) camera frame metres; visibility (21,) uint8
    (1 = visible); labels (21,) str (LABELS); box (4,) xyxy pixels; K (3, 3) intrinsics.
    """

    image: np.ndarray
    depth: np.ndarray
    part_ids: np.ndarray
    keypoints_2d: np.ndarray
    joints_3d: np.ndarray
    visibility: np.ndarray
    labels: np.ndarray
    box: np.ndarray
    is_right: bool
    K: np.ndarray
    pose_name: str = ""


def hand_box(keypoints_2d: np.ndarray, part_ids: np.ndarray, part_offset: int = 0) -> np.ndarray | None:
    """Tight xyxy box (4,) of the hand's rendered pixels (forearm excluded) and its joints.

    Joints outside the image are clipped onto its border; None if no part of the hand is in view.
    """
    H, W = part_ids.shape
    own = part_ids.astype(np.int32) - part_offset
    mask = (own > 0) & (own <= hm.HAND_PART_MAX) & (own != hm.PART_FOREARM)
    kp = keypoints_2d
    inside = (kp[:, 0] >= 0) & (kp[:, 0] <= W - 1) & (kp[:, 1] >= 0) & (kp[:, 1] <= H - 1)
    if not mask.any() and not inside.any():
        return None
    xs, ys = [np.clip(kp[:, 0], 0, W)], [np.clip(kp[:, 1], 0, H)]
    if mask.any():
        yy, xx = np.nonzero(mask)
        xs += [np.array([xx.min() - 0.5, xx.max() + 0.5])]
        ys += [np.array([yy.min() - 0.5, yy.max() + 0.5])]
    x = np.concatenate(xs)
    y = np.concatenate(ys)
    return np.array([max(x.min(), 0.0), max(y.min(), 0.0), min(x.max(), W), min(y.max(), H)])


def _place_hand(rng: np.random.Generator, skel: hm.HandSkeleton, f: float, width: int, height: int,
                frac: float, centre_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and translation putting the hand at ``frac`` of the image, centred on centre_px."""
    R = random_rotation(rng)
    centre = skel.joints.mean(0)
    extent = 2.0 * np.linalg.norm(skel.joints - centre, axis=1).max()
    z = f * extent / (frac * min(width, height))
    target = np.array([(centre_px[0] - (width - 1) / 2) / f * z, (centre_px[1] - (height - 1) / 2) / f * z, z])
    return R, target - R @ centre


def _forearm_fits(R: np.ndarray, T: np.ndarray, skel: hm.HandSkeleton, cameras: list[Camera]) -> bool:
    """The forearm stays well in front of every camera (else leave it out)."""
    far = R @ (np.array([0.0, -0.34, 0.0]) * skel.scale) + T
    near = R @ (np.array([0.0, -0.05, 0.0]) * skel.scale) + T
    return all(min(c.world_to_camera(far)[2], c.world_to_camera(near)[2]) > 0.12 for c in cameras)


def _occluders(rng: np.random.Generator, targets_cam: np.ndarray, camera: Camera, start_part: int,
               is_right: bool, skin: np.ndarray) -> list:
    """1-2 objects (or the other hand) between the camera and random joints (camera frame = world)."""
    prims = []
    for k in range(int(rng.integers(1, 3))):
        P = targets_cam[int(rng.integers(len(targets_cam)))]
        frac = rng.uniform(0.55, 0.92)
        size = rng.uniform(0.012, 0.045) * P[2] / 0.5
        if k == 0 and rng.random() < 0.2:
            # The other hand, passing just in front (similar apparent size).
            other = hm.forward_kinematics(hm.sample_pose(rng), not is_right)
            R = random_rotation(rng)
            T = P * rng.uniform(0.8, 0.93) + np.append(rng.normal(0, 0.03, 2), 0.0) - R @ other.joints.mean(0)
            prims += hand_scene(other, R, T, skin, SECOND_HAND_BASE, forearm=False).prims
            continue
        lateral = rng.normal(0, 1.0, 2) * size * 0.9
        centre = P * frac + np.array([lateral[0], lateral[1], 0.0])
        centre[2] = max(centre[2], NEAR + 3.5 * size + 0.03)
        prims.append(random_object(rng, centre, size, start_part + len(prims)))
    return prims


def render_posed_hand(pose: hm.HandPose, R: np.ndarray, T: np.ndarray, camera: Camera, is_right: bool = True,
                      extra: list | tuple = (), forearm: bool = True, skin: np.ndarray | None = None,
                      light: Lighting | None = None, background: np.ndarray | None = None,
                      rng: np.random.Generator | None = None) -> Sample:
    """Render a given hand pose placed at X_world = R X_hand + T, plus ``extra`` primitives (world frame).

    For constructed cases (tests, figures): the world frame is whatever ``camera`` maps from.
    joints_3d of the result are in the camera frame.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    skel = hm.forward_kinematics(pose, is_right)
    skin = skin if skin is not None else random_skin(rng)
    scene = hand_scene(skel, R, T, skin, 0, forearm)
    scene.prims += list(extra)
    if background is None:
        background = np.full((camera.height, camera.width, 3), 0.3, np.float32)
    out = render(scene, camera, light if light is not None else Lighting(np.array([0.3, -0.5, -1.0])),
                 background, rng)
    return _labelled(out, skel, R, T, camera, pose.name)


def _labelled(out: Render, skel: hm.HandSkeleton, R: np.ndarray, T: np.ndarray, camera: Camera,
              pose_name: str) -> Sample:
    joints_w = skel.joints @ R.T + T
    kp = camera.project(joints_w)
    centres, radii = joint_spheres(skel)
    codes = label_joints(kp, camera.world_to_camera(centres @ R.T + T), radii, camera.K, out.depth, out.part_ids)
    box = hand_box(kp, out.part_ids)
    return Sample(out.image, out.depth, out.part_ids, kp, camera.world_to_camera(joints_w),
                  (codes == VISIBLE).astype(np.uint8), np.array([LABELS[c] for c in codes]),
                  box if box is not None else np.zeros(4), skel.is_right, camera.K, pose_name)


def render_hand_sample(rng: np.random.Generator, size: int = 256, is_right: bool | None = None,
                       pose: hm.HandPose | None = None, occluders: bool | None = None,
                       max_tries: int = 8) -> Sample:
    """Render one random hand image (size x size) with its keypoints, labels and box.

    The hand usually fills 35-85% of the image; sometimes it is small or truncated by the
    border. occluders: None = random (about half the images), True/False force them.
    Retries (up to max_tries) until the hand box is at least 24 px wide and high and 6
    joints lie inside the image.
    """
    if is_right is None:
        is_right = bool(rng.random() < 0.5)
    sample = None
    for _ in range(max_tries):
        p = pose if pose is not None else hm.sample_pose(rng)
        skel = hm.forward_kinematics(p, is_right)
        f = size * rng.uniform(0.9, 1.7)
        cam = Camera(np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1.0]]),
                     np.eye(3), np.zeros(3), width=size, height=size)
        r = rng.random()
        frac = rng.uniform(0.35, 0.85) if r < 0.72 else (rng.uniform(0.15, 0.35) if r < 0.88 else rng.uniform(0.85, 1.3))
        spread = 0.25 if rng.random() < 0.8 else 0.45
        centre_px = (size - 1) * (0.5 + rng.uniform(-spread, spread, 2))
        R, T = _place_hand(rng, skel, f, size, size, frac, centre_px)
        skin = random_skin(rng)
        forearm = rng.random() < 0.85 and _forearm_fits(R, T, skel, [cam])
        scene = hand_scene(skel, R, T, skin, 0, forearm)
        n_obj = 0
        if p.name in ("grasp", "pinch") and rng.random() < 0.6:
            scene.prims.append(held_object(rng, skel, p.name, OBJECT_BASE))
            scene.prims[-1] = Scene([scene.prims[-1]]).transformed(R, T).prims[0]
            n_obj = 1
        joints_cam = skel.joints @ R.T + T
        if occluders or (occluders is None and rng.random() < 0.45):
            scene.prims += _occluders(rng, joints_cam, cam, OBJECT_BASE + n_obj, is_right, skin)
        bg = random_background(rng, size, size)
        out = render(scene, cam, random_light(rng), bg, rng)
        sample = _labelled(out, skel, R, T, cam, p.name)
        box = sample.box
        if min(box[2] - box[0], box[3] - box[1]) >= 24 and (sample.labels != "outside").sum() >= 6:
            break
    return sample


# ------------------------------------------------------------------------- multi-view
@dataclass
class MultiviewSample:
    """One hand seen by a calibrated rig: cameras, world joints (21, 3), one view record per camera.

    views[i] has image (H, W, 3) uint8, keypoints_2d (21, 2), visibility (21,) uint8,
    labels (21,) str, box (4,) or None when the hand is not in that view, depth, part_ids.
    """

    cameras: list[Camera]
    joints_3d: np.ndarray
    is_right: bool
    views: list[dict]
    pose_name: str = ""


def sample_multiview(rng: np.random.Generator, n_views: int = 4, width: int = 320, height: int = 240,
                     is_right: bool | None = None, pose: hm.HandPose | None = None) -> MultiviewSample:
    """A hand (with objects around it) in world coordinates, seen by a ring of ``n_views`` cameras.

    World frame: z up, hand near the origin. Cameras sit on a ring 0.4-0.8 m from the hand at
    elevations -20..55 degrees, look at the hand, and have a focal length that makes the
    hand span 45-80% of the shorter image side. All views share one scene, so labels agree.
    """
    if is_right is None:
        is_right = bool(rng.random() < 0.5)
    p = pose if pose is not None else hm.sample_pose(rng)
    skel = hm.forward_kinematics(p, is_right)
    R = random_rotation(rng)
    T = rng.normal(0, 0.02, 3) - R @ skel.joints.mean(0)
    joints_w = skel.joints @ R.T + T
    centre = joints_w.mean(0)
    cams = []
    az0 = rng.uniform(0, 2 * np.pi)
    for v in range(n_views):
        az = az0 + 2 * np.pi * v / n_views + rng.uniform(-0.25, 0.25)
        el = rng.uniform(-0.35, 0.95)
        rho = rng.uniform(0.4, 0.8)
        eye = centre + rho * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        f = rng.uniform(0.45, 0.8) * min(width, height) * rho / 0.17  # hand ~ 0.17 m across
        cams.append(look_at(eye, centre + rng.normal(0, 0.015, 3), f, width, height))
    skin = random_skin(rng)
    forearm = rng.random() < 0.85 and _forearm_fits(R, T, skel, cams)
    scene = hand_scene(skel, R, T, skin, 0, forearm)
    n_obj = 0
    if p.name in ("grasp", "pinch") and rng.random() < 0.6:
        scene.prims += Scene([held_object(rng, skel, p.name, OBJECT_BASE)]).transformed(R, T).prims
        n_obj = 1
    for _ in range(int(rng.choice(3, p=[0.35, 0.45, 0.2]))):
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        obj_centre = centre + direction * rng.uniform(0.06, 0.14)
        scene.prims.append(random_object(rng, obj_centre, rng.uniform(0.015, 0.04), OBJECT_BASE + n_obj))
        n_obj += 1
    centres, radii = joint_spheres(skel)
    centres_w = centres @ R.T + T
    light_dir_w = rng.normal(size=3)
    views = []
    for cam in cams:
        # One light in the world, seen from each camera; keep it on the camera's side.
        L = cam.R @ light_dir_w
        L[2] = -abs(L[2]) - 0.3
        light = random_light(rng)
        light.direction = L
        out = render(scene, cam, light, random_background(rng, height, width), rng)
        kp = cam.project(joints_w)
        codes = label_joints(kp, cam.world_to_camera(centres_w), radii, cam.K, out.depth, out.part_ids)
        views.append({"image": out.image, "depth": out.depth, "part_ids": out.part_ids, "keypoints_2d": kp,
                      "visibility": (codes == VISIBLE).astype(np.uint8),
                      "labels": np.array([LABELS[c] for c in codes]), "box": hand_box(kp, out.part_ids)})
    return MultiviewSample(cams, joints_w, is_right, views, p.name)
