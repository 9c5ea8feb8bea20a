"""Street-level pinhole camera (SPEC §3): placement, intrinsics and pixel rays; pure numpy.

Convention:
    - the camera sits at (0, 0, height) of the lighting frame (SPEC §2.1) after the city is moved
      with :func:`model.synth.city.to_camera_frame`: forward projected on the ground is +y, right is +x,
      z up; pitch > 0 looks up; roll > 0 lowers the camera's right side (the scene turns counter-clockwise in
      the image).
    - pixel (x, y), x right, y down; the ray of integer pixel (x, y) passes through the continuous image
      position (x + 0.5, y + 0.5) of an image spanning [0, W) x [0, H) (SPEC §2.4).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from model.synth.city import CityScene

__all__ = ["Camera", "sample_camera", "camera_rays", "project", "view_stats", "view_ok", "FOV_H_DEG", "PITCH_DEG",
           "ROLL_DEG", "HEIGHT_M"]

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
    roll_deg: float = 0.0

    @property
    def origin(self) -> np.ndarray:
        return np.array([0.0, 0.0, self.height_m])

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(right, forward, up) unit vectors of the camera in the lighting frame."""
        p = math.radians(self.pitch_deg)
        r = math.radians(self.roll_deg)
        right0 = np.array([1.0, 0.0, 0.0])
        fwd = np.array([0.0, math.cos(p), math.sin(p)])
        up0 = np.array([0.0, -math.sin(p), math.cos(p)])
        right = math.cos(r) * right0 - math.sin(r) * up0
        up = math.sin(r) * right0 + math.cos(r) * up0
        return right, fwd, up

    def meta(self) -> dict:
        return {"fov_h_deg": self.fov_h_deg, "pitch_deg": self.pitch_deg, "height_m": self.height_m,
                "roll_deg": self.roll_deg}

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


FOV_H_DEG = (40.0, 90.0)
PITCH_DEG = (-20.0, 25.0)
ROLL_DEG = (-5.0, 5.0)
HEIGHT_M = (1.2, 2.2)
MIN_SKY_FRACTION = 0.05
"""A view a person would take shows some sky: the camera is re-drawn until at least this fraction of pixels is sky."""
MIN_MEDIAN_DEPTH_M = 5.0
"""... and the median depth over all pixels (sky counted as infinitely far) is at least this."""


def sample_camera(scene: CityScene, seed: int, attempt: int = 0) -> Camera:
    """A random camera in the scene's open area (deterministic in seed and attempt).

    Position: uniform in a walkable rectangle, at least 0.8 m from obstacles; heading: a quarter uniform,
    three quarters along a street (±35°); hfov 40–90° (uniform in the focal length's log), height 1.2–2.2 m,
    pitch −20..+25° (triangular, mode +3°: people tilt up to show buildings and sky more often than down),
    roll ±5°. Later attempts (the view was rejected) tilt up a little more.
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
    if rng.random() < 0.25:
        heading = float(rng.uniform(-math.pi, math.pi))
    else:
        heading = scene.main_axis + (math.pi if rng.random() < 0.5 else 0.0) + (0.5 * math.pi if (
            len(rects) > 1 and rng.random() < 0.3) else 0.0) + math.radians(float(rng.uniform(-35, 35)))
    t_lo, t_hi = (math.log(math.tan(math.radians(v) / 2)) for v in FOV_H_DEG)
    fov = math.degrees(2 * math.atan(math.exp(float(rng.uniform(t_lo, t_hi)))))
    lo, hi = PITCH_DEG
    pitch = float(rng.triangular(lo, 3.0, hi)) + 4.0 * min(int(attempt), 3)
    return Camera(fov_h_deg=fov, pitch_deg=float(min(pitch, hi)), height_m=float(rng.uniform(*HEIGHT_M)),
                  heading_city=float(heading), x_city=float(x), y_city=float(y),
                  roll_deg=float(rng.uniform(*ROLL_DEG)))


def view_stats(t: np.ndarray) -> dict:
    """Sky fraction and median depth (m; sky = inf) of a view from its primary-ray hit distances t (inf = sky)."""
    t = np.asarray(t, np.float64).ravel()
    sky = ~np.isfinite(t)
    med = float(np.median(np.where(sky, np.inf, t)))
    return {"sky_fraction": float(sky.mean()), "median_depth_m": med if math.isfinite(med) else 1e4}


def view_ok(stats: dict) -> bool:
    """Whether a view shows the street a person would photograph (:data:`MIN_SKY_FRACTION`, :data:`MIN_MEDIAN_DEPTH_M`)."""
    return stats["sky_fraction"] >= MIN_SKY_FRACTION and stats["median_depth_m"] >= MIN_MEDIAN_DEPTH_M
