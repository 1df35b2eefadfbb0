"""Ray casting with a z-buffer, shading and image finishing: scene + camera -> image, depth, part ids.

Each primitive is ray cast only inside the pixel box its bounds project to, and the
z-buffer keeps the nearest hit, so depth, surface normals and part ids are exact per pixel.
Depth is the camera z in metres (+inf = background).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from handvis.triangulation.camera import Camera
from handvis.synth.primitives import Lighting, Primitive, Scene  # Lighting: re-exported here

__all__ = ["NEAR", "Lighting", "Render", "window_rays", "rasterize", "shade", "finish_image", "render"]

NEAR = 0.02  # metres: nothing may come closer to a camera than this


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


def _pixel_box(p: Primitive, K: np.ndarray, width: int, height: int) -> tuple[int, int, int, int] | None:
    """Pixel window (x0, y0, x1, y1) holding the projection of primitive p (camera frame)."""
    lo, hi = p.bounds()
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
        t, n, s = p.intersect(d)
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
            loc = p.local_coords(t[m][:, None] * d[m]) / mat.cell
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
           rng: np.random.Generator, cull: bool = True, look: str = "plain") -> Render:
    """Render a scene: image (H, W, 3) uint8, depth (H, W) float32, part ids (H, W) int16.

    look: "plain" (smooth shading, the renders of handvis <= 0.4), "photo" (skin texture,
    ambient occlusion and camera effects, ``handvis.synth.photo``) or "small" (the photo look
    of a hand seen from far away: 3-12x less resolution).
    """
    if look not in ("plain", "photo", "small"):
        raise ValueError(f"look must be 'plain', 'photo' or 'small', got {look!r}")
    depth, part, normal, albedo, spec, shin = rasterize(scene, camera, cull)
    if look == "plain":
        rgb = shade(normal, albedo, spec, shin, part, camera.K, light, background)
        return Render(finish_image(rgb, part, rng), depth.astype(np.float32), part)
    from handvis.synth import photo

    # The photo look draws from its own generator, seeded from this one.
    prng = np.random.default_rng(int(rng.integers(2 ** 63)))
    rgb = shade(normal, albedo, spec, shin, part, camera.K, light, photo.clutter(background, prng))
    rgb = photo.ambient_occlusion(photo.skin_texture(rgb, part, prng), depth, part, float(camera.K[0, 0]), prng)
    image = photo.camera_effects(finish_image(rgb, part, rng), prng, far_away=look == "small")
    return Render(image, depth.astype(np.float32), part)
