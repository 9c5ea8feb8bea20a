"""Street-level pinhole camera (SPEC §3): placement, intrinsics and pixel rays; pure numpy.

Convention:
    - the camera sits at (0, 0, height) of the lighting frame (SPEC §2.1) after the city is moved
      with :func:`model.synth.city.to_camera_frame`: forward projected on the ground is +y, right is +x,
      z up; pitch > 0 looks up; no roll.
    - pixel (x, y), x right, y down; the ray of integer pixel (x, y) passes through the continuous image
      position (x + 0.5, y + 0.5) of an image spanning [0, W) x [0, H) (SPEC §2.4).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from model.synth.city import CityScene

__all__ = ["Camera", "sample_camera", "camera_rays", "project"]

WIDTH, HEIGHT = 320, 240


@dataclass(frozen=True)
class Camera:
    """Intrinsics and pose in the lighting frame (position (0, 0, height_m))."""

    fov_h_deg: float
    pitch_deg: float
    height_m: float
    width: int = WIDTH
    height: int = HEIGHT
    heading_city: float = 0.0  # azimuth (radians, ccw from the city's +x) of forward, for bookkeeping
    x_city: float = 0.0
    y_city: float = 0.0

    @property
    def origin(self) -> np.ndarray:
        return np.array([0.0, 0.0, self.height_m])

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(right, forward, up) unit vectors of the camera in the lighting frame."""
        p = math.radians(self.pitch_deg)
        right = np.array([1.0, 0.0, 0.0])
        fwd = np.array([0.0, math.cos(p), math.sin(p)])
        up = np.array([0.0, -math.sin(p), math.cos(p)])
        return right, fwd, up

    def meta(self) -> dict:
        return {"fov_h_deg": self.fov_h_deg, "pitch_deg": self.pitch_deg, "height_m": self.height_m}

    def with_resolution(self, width: int, height: int) -> "Camera":
        d = asdict(self)
        d.update(width=width, height=height)
        return Camera(**d)


def camera_rays(cam: Camera, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Unit ray directions through continuous image positions (xs, ys) in [0, W) x [0, H), shape (*, 3)."""
    t = math.tan(math.radians(cam.fov_h_deg) / 2)
    xn = (np.asarray(xs, np.float64) / cam.width) * 2 - 1
    yn = (np.asarray(ys, np.float64) / cam.height) * 2 - 1
    a = cam.height / cam.width
    right, fwd, up = cam.basis()
    d = xn[..., None] * t * right + fwd - yn[..., None] * t * a * up
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def project(cam: Camera, p: np.ndarray) -> np.ndarray:
    """Continuous image positions (x, y) of world points p (*, 3) (inverse of :func:`camera_rays`)."""
    right, fwd, up = cam.basis()
    v = np.asarray(p, np.float64) - cam.origin
    z = v @ fwd
    t = math.tan(math.radians(cam.fov_h_deg) / 2)
    a = cam.height / cam.width
    xn = (v @ right) / (z * t)
    yn = -(v @ up) / (z * t * a)
    return np.stack([(xn + 1) / 2 * cam.width, (yn + 1) / 2 * cam.height], -1)


def _free(x, y, obstacles, margin):
    for x0, y0, x1, y1 in obstacles:
        if x0 - margin < x < x1 + margin and y0 - margin < y < y1 + margin:
            return False
    return True


def sample_camera(scene: CityScene, seed: int, attempt: int = 0) -> Camera:
    """A random camera in the scene's open area (deterministic in seed and attempt).

    Position: uniform in a walkable rectangle, at least 0.8 m from obstacles; heading: half uniform,
    half along the street (±35°); hfov 50–70°, height 1.4–2.0 m, pitch −15..+10°.
    """
    rng = np.random.default_rng([int(seed), 0xCA, int(attempt)])
    rects = scene.walkable
    c, s = math.cos(scene.main_axis), math.sin(scene.main_axis)
    x = y = 0.0
    for _ in range(200):
        x0, y0, x1, y1 = rects[int(rng.integers(0, len(rects)))]
        lx, ly = rng.uniform(x0, x1), rng.uniform(y0, y1)
        x, y = c * lx - s * ly, s * lx + c * ly
        if _free(x, y, scene.obstacles, 0.8):
            break
    if rng.random() < 0.5:
        heading = float(rng.uniform(-math.pi, math.pi))
    else:
        heading = scene.main_axis + (math.pi if rng.random() < 0.5 else 0.0) + (0.5 * math.pi if (
            len(rects) > 1 and rng.random() < 0.3) else 0.0) + math.radians(float(rng.uniform(-35, 35)))
    return Camera(fov_h_deg=float(rng.uniform(50, 70)), pitch_deg=float(rng.uniform(-15, 10)),
                  height_m=float(rng.uniform(1.4, 2.0)), heading_city=float(heading), x_city=float(x),
                  y_city=float(y))
