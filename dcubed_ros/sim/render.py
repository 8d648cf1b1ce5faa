"""OpenCV renderer: depth-shaded dough particles and hand primitives from fixed cameras; MP4/GIF writer.

Everything is drawn as spheres in far-to-near order (particles, and capsules as chains of spheres), so
the hand and the dough occlude each other correctly without a rasteriser.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

DOUGH_BGR = np.array([150, 120, 235], float)  # pink plasticine
HAND_BGR = np.array([200, 200, 190], float)
FLOOR_BGR = (235, 235, 235)

VIEWS = {
    # eye, target (unit-cube domain; y is up)
    "front": ((0.5, 0.75, -0.55), (0.5, 0.1, 0.5)),
    "side": ((1.55, 0.7, 0.5), (0.5, 0.1, 0.5)),
    "top": ((0.5, 1.6, 0.499), (0.5, 0.0, 0.5)),
}


class Camera:
    def __init__(self, eye, target, size=(480, 480), fov_deg=40.0):
        self.eye, self.size = np.asarray(eye, float), size
        f = np.asarray(target, float) - self.eye
        f /= np.linalg.norm(f)
        up = np.array([0.0, 1.0, 0.0]) if abs(f[1]) < 0.99 else np.array([0.0, 0.0, 1.0])
        r = np.cross(f, up)
        r /= np.linalg.norm(r)
        u = np.cross(r, f)
        self.R = np.stack([r, -u, f])  # camera axes: x right, y down, z forward
        self.focal = 0.5 * size[1] / np.tan(np.radians(fov_deg) / 2)

    def project(self, pts):
        """World points (M, 3) -> pixel coordinates (M, 2), depth (M,)."""
        c = (np.asarray(pts, float) - self.eye) @ self.R.T
        z = np.maximum(c[:, 2], 1e-6)
        uv = self.focal * c[:, :2] / z[:, None] + np.array([self.size[0] / 2, self.size[1] / 2])
        return uv, z


def primitive_spheres(R, t, kinds, sizes, spacing=0.5):
    """Sample hand primitives as spheres: capsules along their axis, boxes as a lattice filling them."""
    centres, radii = [], []
    for Ri, ti_, k, s in zip(R, t, kinds, sizes):
        if k == 0:
            n = max(2, int(np.ceil(2 * s[1] / (spacing * s[0]))) + 1)
            ys = np.linspace(-s[1], s[1], n)
            local = np.stack([np.zeros(n), ys, np.zeros(n)], 1)
            r = np.full(n, s[0])
        else:
            r0 = min(s)
            axes = [np.linspace(-h + r0, h - r0, max(1, int(np.ceil(2 * (h - r0) / (spacing * r0))) + 1))
                    if h > r0 else np.zeros(1) for h in s]
            local = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
            r = np.full(len(local), r0)
        centres.append(local @ np.asarray(Ri).T + ti_)
        radii.append(r)
    if not centres:
        return np.zeros((0, 3)), np.zeros(0)
    return np.concatenate(centres), np.concatenate(radii)


def render(particles, camera: Camera, prim=None, particle_radius=0.006, title: str | None = None):
    """One image (H, W, 3) uint8 BGR. `prim` = (R (P,3,3), t (P,3), kinds (P,), sizes (P,3)) or None."""
    w, h = camera.size
    img = np.full((h, w, 3), 255, np.uint8)
    # floor grid for orientation
    for a in np.linspace(0, 1, 11):
        for p0, p1 in (((a, 0, 0), (a, 0, 1)), ((0, 0, a), (1, 0, a))):
            (u0, u1), _ = camera.project(np.array([p0, p1]))
            cv2.line(img, tuple(int(v) for v in u0), tuple(int(v) for v in u1), FLOOR_BGR, 1, cv2.LINE_AA)
    pts = np.asarray(particles, float).reshape(-1, 3)
    centres = [pts]
    radii = [np.full(len(pts), particle_radius)]
    colours = [np.tile(DOUGH_BGR, (len(pts), 1))]
    if prim is not None:
        c, r = primitive_spheres(*prim)
        centres.append(c)
        radii.append(r)
        colours.append(np.tile(HAND_BGR, (len(c), 1)))
    centres, radii, colours = np.concatenate(centres), np.concatenate(radii), np.concatenate(colours)
    uv, z = camera.project(centres)
    pix_r = np.maximum(1, np.round(camera.focal * radii / z)).astype(int)
    # depth shading: near is bright, far is dark; spheres drawn far to near
    zn = (z - z.min()) / max(np.ptp(z), 1e-9)
    shade = (1.0 - 0.45 * zn)[:, None]
    cols = np.clip(colours * shade, 0, 255).astype(np.uint8)
    order = np.argsort(-z)
    for i in order:
        u, v = int(round(uv[i, 0])), int(round(uv[i, 1]))
        if -pix_r[i] <= u < w + pix_r[i] and -pix_r[i] <= v < h + pix_r[i]:
            cv2.circle(img, (u, v), int(pix_r[i]), tuple(int(x) for x in cols[i]), -1, cv2.LINE_AA)
    if title:
        cv2.putText(img, title, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (40, 40, 40), 1, cv2.LINE_AA)
    return img


def render_views(particles, prim=None, views=("front", "top"), size=(400, 400), title: str | None = None):
    """Several fixed views side by side."""
    panels = [render(particles, Camera(*VIEWS[v], size=size), prim, title=(title if i == 0 else v))
              for i, v in enumerate(views)]
    return np.concatenate(panels, axis=1)


def write_video(frames, path, fps: int = 20):
    """Write BGR frames as .mp4 (OpenCV's mp4v codec) or .gif (Pillow); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = list(frames)
    if not frames:
        raise ValueError("no frames to write")
    if path.suffix.lower() == ".gif":
        from PIL import Image

        imgs = [Image.fromarray(cv2.cvtColor(f, cv2.COLOR_BGR2RGB)) for f in frames]
        imgs[0].save(path, save_all=True, append_images=imgs[1:], duration=int(1000 / fps), loop=0)
        return path
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV could not open a video writer for {path}")
    for f in frames:
        writer.write(f)
    writer.release()
    return path
