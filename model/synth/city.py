"""Procedural urban scenes (streets, crossings, squares) as plain numpy data; no mitsuba here.

A scene is a fixed-size *template*: ``SLOTS`` lists one mesh per material slot, each with a fixed
capacity of boxes. A generated scene fills the slots with oriented boxes (buildings, facade detail,
sidewalks, furniture, trees, cars) and gives every slot a procedural texture. Unused boxes collapse
to a degenerate point below the ground, so the renderer's kernels never change between scenes
(rendering notes: template scene + ``mi.traverse``).

Convention:
    - metres, z up, ground top at z = 0; the city is generated in its own frame (main street along x)
      and moved into the camera's lighting frame (SPEC §2.1) by :func:`to_camera_frame`.
    - a box is (centre (3,), half extents (3,), rotation (3, 3) whose columns are its local axes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["SlotSpec", "SLOTS", "SLOT_INDEX", "Material", "CityScene", "generate_city", "to_camera_frame",
           "box_meshes", "slot_mesh", "fbm"]

CATEGORIES = ("bricks", "concrete", "pavement", "grass")
"""The paper's four material categories for ground and facades (other slots are 'object')."""


@dataclass(frozen=True)
class SlotSpec:
    """One material slot of the template: a single mesh of ``capacity`` boxes with one BSDF."""

    name: str
    kind: str  # texture family: ground_asphalt, pavement, grass, facade, trim, shopfront, object
    mapping: str  # uv mapping: "facade", "planar" (world), "object" (box-local)
    capacity: int
    tex_res: int


SLOTS: tuple[SlotSpec, ...] = (
    SlotSpec("ground", "ground", "planar", 4, 256),
    SlotSpec("sidewalk", "pavement", "planar", 32, 256),
    SlotSpec("plaza", "pavement", "planar", 12, 256),
    SlotSpec("grass", "grass", "planar", 32, 128),
    *(SlotSpec(f"facade{i}", "facade", "facade", 44, 256) for i in range(6)),
    SlotSpec("trim", "trim", "planar", 360, 64),
    SlotSpec("shopfront", "shopfront", "facade", 40, 128),
    SlotSpec("awning", "object", "object", 30, 32),
    SlotSpec("metal", "object", "object", 360, 32),
    SlotSpec("wood", "object", "object", 40, 64),
    SlotSpec("bark", "object", "object", 40, 32),
    SlotSpec("foliage", "foliage", "object", 200, 64),
    SlotSpec("carpaint0", "object", "object", 24, 32),
    SlotSpec("carpaint1", "object", "object", 24, 32),
    SlotSpec("cardark", "object", "object", 150, 32),
    SlotSpec("paint", "object", "planar", 60, 32),
    SlotSpec("roof", "roof", "object", 60, 64),
)
SLOT_INDEX = {s.name: i for i, s in enumerate(SLOTS)}
FACADE_SLOTS = tuple(i for i, s in enumerate(SLOTS) if s.kind == "facade")
DEGENERATE_Z = -50.0
"""Unused boxes collapse to the point (0, 0, DEGENERATE_Z), far below the ground."""


@dataclass
class Material:
    """Per-slot appearance: base colour texture, roughness texture, uv scale and principled params."""

    category: str  # bricks | concrete | pavement | grass | object
    color: np.ndarray  # (T, T, 3) float32 linear reflectance in [0, 1]
    roughness: np.ndarray  # (T, T) float32 in [0, 1]
    uv_scale: tuple[float, float] = (1.0, 1.0)  # metres per texture tile (u, v)
    specular: float = 0.5
    metallic: float = 0.0
    desc: str = ""


@dataclass
class CityScene:
    """A generated scene: boxes per slot, materials per slot, open areas and metadata."""

    boxes: list[list[tuple[np.ndarray, np.ndarray, np.ndarray]]]  # per slot: [(c, h, R), ...]
    materials: list[Material]
    walkable: list[tuple[float, float, float, float]]  # (x0, y0, x1, y1) rectangles for the camera
    obstacles: list[tuple[float, float, float, float]]  # 2D bounds of solid things at eye level
    layout: str
    main_axis: float  # direction (radians, ccw from +x) of the main street
    info: dict = field(default_factory=dict)

    def count(self) -> int:
        return sum(len(b) for b in self.boxes)


# --------------------------------------------------------------------------------------------- noise

def fbm(rng: np.random.Generator, res: int | tuple[int, int], beta: float = 2.0, lo: float = 1.0) -> np.ndarray:
    """Tileable fractal noise with power spectrum 1/f^beta, zero mean, unit std, shape (res, res).

    Periodic in both axes (made in the Fourier domain), so textures repeat without seams.
    ``lo`` suppresses frequencies below ``lo`` cycles per tile.
    """
    h, w = (res, res) if isinstance(res, int) else res
    fy = np.fft.fftfreq(h)[:, None] * h
    fx = np.fft.rfftfreq(w)[None, :] * w
    f = np.sqrt(fx ** 2 + fy ** 2)
    amp = np.where(f >= lo, np.maximum(f, 1e-6) ** (-beta / 2.0), 0.0)
    spec = (rng.standard_normal((h, w // 2 + 1)) + 1j * rng.standard_normal((h, w // 2 + 1))) * amp
    n = np.fft.irfft2(spec, s=(h, w))
    s = n.std()
    return ((n - n.mean()) / (s if s > 0 else 1.0)).astype(np.float32)


def _lognormal_color(rng, base, sigma=0.12):
    c = np.asarray(base, np.float64) * np.exp(rng.normal(0.0, sigma, 3))
    return np.clip(c, 0.01, 0.9)


def _hsv(h, s, v):
    """HSV (all in [0,1]) to a linear-ish RGB reflectance."""
    i = int(h * 6.0) % 6
    f = h * 6.0 - math.floor(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    rgb = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]
    return np.array(rgb) ** 2.2  # perceptual -> linear reflectance


# ------------------------------------------------------------------------------------------ textures

def _uniform_tex(rng, res, color, rough, noise=0.06):
    n = fbm(rng, res, 2.2)
    col = np.clip(np.asarray(color)[None, None, :] * (1 + noise * n[..., None]), 0, 1)
    r = np.clip(rough + 0.05 * n, 0.02, 1.0)
    return col.astype(np.float32), r.astype(np.float32)


def _window(rng, res, u0, u1, v0, v1, col, rough, glass, glass_rough, frame_col, frame_w, mullion):
    """Paint a window (frame + glass, optional mullions) into col/rough over [u0,u1]x[v0,v1] (tile fractions)."""
    u = (np.arange(res) + 0.5) / res
    U, V = np.meshgrid(u, u)  # V rows, U cols
    inside = (U >= u0) & (U <= u1) & (V >= v0) & (V <= v1)
    fw_u, fw_v = frame_w
    pane = (U >= u0 + fw_u) & (U <= u1 - fw_u) & (V >= v0 + fw_v) & (V <= v1 - fw_v)
    if mullion:
        um = 0.5 * (u0 + u1)
        pane &= np.abs(U - um) > fw_u * 0.5
        if mullion > 1:
            vm = v0 + 0.62 * (v1 - v0)
            pane &= np.abs(V - vm) > fw_v * 0.5
    frame = inside & ~pane
    g = glass[None, None, :] * (1 + 0.25 * fbm(rng, res, 3.0, lo=1)[..., None] * 0.5)
    col[pane] = np.clip(g, 0, 1)[pane]
    rough[pane] = glass_rough
    col[frame] = frame_col
    rough[frame] = 0.45


def _glass_color(rng):
    base = rng.choice(4)
    c = [np.array([0.03, 0.04, 0.06]), np.array([0.05, 0.07, 0.07]), np.array([0.02, 0.025, 0.03]),
         np.array([0.10, 0.11, 0.12])][base]
    return c * np.exp(rng.normal(0, 0.2, 3))


def _facade_tex(rng, res):
    """A facade bay tile: wall (bricks or concrete/plaster/glass curtain) + a window. Returns Material."""
    cat = "bricks" if rng.random() < 0.45 else "concrete"
    bay_w = float(rng.uniform(2.4, 4.8))
    bay_h = float(rng.uniform(2.8, 4.0))
    u = (np.arange(res) + 0.5) / res
    U, V = np.meshgrid(u, u)
    desc = cat
    if cat == "bricks":
        hue = rng.choice(5, p=[0.45, 0.2, 0.15, 0.1, 0.1])
        base = [np.array([0.35, 0.12, 0.07]), np.array([0.45, 0.28, 0.16]), np.array([0.25, 0.10, 0.07]),
                np.array([0.55, 0.48, 0.38]), np.array([0.18, 0.15, 0.14])][hue]
        base = _lognormal_color(rng, base, 0.12)
        mortar = _lognormal_color(rng, [0.45, 0.43, 0.40], 0.15)
        n_c = max(8, int(round(bay_h / rng.uniform(0.07, 0.09))))
        n_b = max(4, int(round(bay_w / rng.uniform(0.22, 0.30))))
        ci = np.floor(V * n_c)
        off = 0.5 * (ci % 2)
        bj = np.floor(U * n_b + off)
        fu = (U * n_b + off) % 1.0
        fv = (V * n_c) % 1.0
        mw = rng.uniform(0.04, 0.1)
        is_mortar = (fu < mw * 0.5) | (fu > 1 - mw * 0.5) | (fv < mw * 1.5)
        brick_id = (ci * 977 + bj * 131) % 1009
        jitter = np.sin(brick_id * 12.9898) * 43758.5453
        jitter = (jitter - np.floor(jitter)) - 0.5  # [-0.5, 0.5)
        var = rng.uniform(0.15, 0.45)
        col = base[None, None, :] * (1 + var * jitter[..., None]) * (1 + 0.08 * fbm(rng, res, 2.5)[..., None])
        col[is_mortar] = mortar
        rough = np.full((res, res), float(rng.uniform(0.7, 1.0)), np.float32)
    else:
        style = rng.choice(4, p=[0.45, 0.3, 0.1, 0.15])  # plaster, concrete panels, curtain glass, stone
        if style == 0:
            h = rng.random()
            base = _hsv(h, rng.uniform(0.05, 0.4), rng.uniform(0.55, 0.92))
            desc = "concrete:plaster"
        elif style == 3:
            base = _lognormal_color(rng, [0.5, 0.45, 0.36], 0.12)
            desc = "concrete:stone"
        else:
            g = rng.uniform(0.25, 0.6)
            base = _lognormal_color(rng, [g, g * 0.98, g * 0.94], 0.05)
            desc = "concrete:panels" if style == 1 else "concrete:curtain"
        n = fbm(rng, res, 2.0)
        stains = fbm(rng, res, 3.0, lo=1)
        col = base[None, None, :] * (1 + 0.05 * n[..., None] + 0.08 * stains[..., None])
        if style in (1, 3):  # panel / stone joints
            nj = int(rng.integers(1, 4))
            joint = ((U * nj) % 1.0 < 0.012) | ((V * (nj if style == 1 else 3)) % 1.0 < 0.012)
            col[joint] *= 0.6
        rough = np.full((res, res), float(rng.uniform(0.55, 0.95)), np.float32)
    col = np.clip(col, 0, 1).astype(np.float32)
    glass = _glass_color(rng)
    frame_col = _lognormal_color(rng, [[0.7, 0.7, 0.68], [0.08, 0.08, 0.08], [0.25, 0.15, 0.08]][rng.choice(3)], 0.1)
    if desc == "concrete:curtain":
        _window(rng, res, 0.0, 1.0, 0.0, 1.0, col, rough, glass, float(rng.uniform(0.02, 0.1)),
                frame_col, (0.02, 0.02), int(rng.integers(0, 3)))
    elif rng.random() < 0.92:
        if rng.random() < 0.2:  # ribbon window
            w, hh = 1.0, rng.uniform(0.3, 0.5)
        else:
            w, hh = rng.uniform(0.3, 0.62), rng.uniform(0.4, 0.65)
        sill = rng.uniform(0.22, 0.36)
        u0, u1 = 0.5 - w / 2, 0.5 + w / 2
        if w >= 1.0:
            u0, u1 = -0.01, 1.01
        _window(rng, res, u0, u1, sill, min(0.97, sill + hh), col, rough, glass, float(rng.uniform(0.03, 0.2)),
                frame_col, (0.05 / bay_w, 0.05 / bay_h), int(rng.choice(3, p=[0.4, 0.3, 0.3])))
    return Material(cat, col, rough, (bay_w, bay_h), specular=float(rng.uniform(0.35, 0.6)), desc=desc)


def _pavement_tex(rng, res, asphalt_ok=False):
    u = (np.arange(res) + 0.5) / res
    U, V = np.meshgrid(u, u)
    style = rng.choice(3, p=[0.5, 0.3, 0.2]) if not asphalt_ok else rng.choice(4, p=[0.2, 0.15, 0.1, 0.55])
    grain = fbm(rng, res, 1.0)
    if style == 3:  # asphalt
        g = rng.uniform(0.05, 0.16)
        base = _lognormal_color(rng, [g, g, g * 1.02], 0.04)
        col = base[None, None, :] * (1 + 0.25 * grain[..., None] + 0.15 * fbm(rng, res, 3.0)[..., None])
        tile = float(rng.uniform(2.0, 4.0))
        rough = 0.85 + 0.1 * grain
        desc = "pavement:asphalt"
    else:
        tone = rng.choice(3, p=[0.6, 0.25, 0.15])
        base = [np.array([0.32, 0.31, 0.29]), np.array([0.45, 0.38, 0.3]), np.array([0.35, 0.15, 0.1])][tone]
        base = _lognormal_color(rng, base, 0.15)
        if style == 0:  # slabs
            n = int(rng.integers(3, 8))
            tile = float(n * rng.uniform(0.3, 0.6))
            fu, fv = (U * n) % 1.0, (V * n) % 1.0
            iu, iv = np.floor(U * n), np.floor(V * n)
            joint = (fu < 0.03) | (fv < 0.03)
            desc = "pavement:slabs"
        elif style == 1:  # cobbles / pavers, running bond
            n = int(rng.integers(10, 24))
            tile = float(n * rng.uniform(0.1, 0.2))
            iv = np.floor(V * n)
            off = 0.5 * (iv % 2)
            fu, fv = (U * n / 2 + off) % 1.0, (V * n) % 1.0
            iu = np.floor(U * n / 2 + off)
            joint = (fu < 0.06) | (fv < 0.1)
            desc = "pavement:pavers"
        else:  # concrete sidewalk
            n = int(rng.integers(1, 3))
            tile = float(n * rng.uniform(1.2, 2.0))
            iu, iv = np.floor(U * n), np.floor(V * n)
            joint = ((U * n) % 1.0 < 0.01) | ((V * n) % 1.0 < 0.01)
            desc = "pavement:concrete"
        idv = (iu * 131 + iv * 977) % 1013
        jit = (np.sin(idv * 12.9898) * 43758.5453) % 1.0 - 0.5
        col = base[None, None, :] * (1 + 0.18 * jit[..., None]) * (1 + 0.1 * grain[..., None])
        col[joint] *= 0.55
        rough = np.where(joint, 0.95, rng.uniform(0.6, 0.9) + 0.05 * grain)
    return Material("pavement", np.clip(col, 0, 1).astype(np.float32), np.clip(rough, 0.02, 1).astype(np.float32),
                    (tile, tile), specular=float(rng.uniform(0.3, 0.5)), desc=desc)


def _grass_tex(rng, res):
    base = _lognormal_color(rng, [0.07, 0.16, 0.04], 0.2)
    dry = _lognormal_color(rng, [0.2, 0.17, 0.08], 0.15)
    n = fbm(rng, res, 1.2)
    m = 1 / (1 + np.exp(-(fbm(rng, res, 3.5) - rng.uniform(0.3, 1.8)) * 3))
    col = (base[None, None] * (1 - m[..., None]) + dry[None, None] * m[..., None]) * (1 + 0.3 * n[..., None])
    tile = float(rng.uniform(1.5, 5.0))
    return Material("grass", np.clip(col, 0, 1).astype(np.float32),
                    np.clip(0.9 + 0.05 * n, 0, 1).astype(np.float32), (tile, tile), specular=0.3, desc="grass")


def _object_tex(rng, name, res):
    if name.startswith("carpaint"):
        c = _hsv(rng.random(), rng.uniform(0, 0.9), rng.uniform(0.1, 0.9)) if rng.random() < 0.6 else \
            np.full(3, rng.uniform(0.02, 0.7) ** 1.5)
        col, r = _uniform_tex(rng, res, c, rng.uniform(0.1, 0.35), 0.02)
        return Material("object", col, r, (2, 2), specular=0.6, metallic=float(rng.uniform(0, 0.5)), desc=name)
    if name == "cardark":
        col, r = _uniform_tex(rng, res, np.full(3, rng.uniform(0.02, 0.06)), 0.3, 0.1)
        return Material("object", col, r, (1, 1), specular=0.5, desc=name)
    if name == "metal":
        g = rng.choice([0.04, 0.08, 0.25, 0.45]) * rng.uniform(0.7, 1.3)
        col, r = _uniform_tex(rng, res, _lognormal_color(rng, [g, g, g * 1.05], 0.08), rng.uniform(0.3, 0.7), 0.05)
        return Material("object", col, r, (1, 1), specular=0.5, metallic=float(rng.uniform(0.0, 0.6)), desc=name)
    if name == "wood":
        col, r = _uniform_tex(rng, res, _lognormal_color(rng, [0.3, 0.17, 0.08], 0.2), 0.7, 0.15)
        return Material("object", col, r, (1, 1), desc=name)
    if name == "bark":
        col, r = _uniform_tex(rng, res, _lognormal_color(rng, [0.12, 0.09, 0.07], 0.2), 0.9, 0.2)
        return Material("object", col, r, (1, 1), desc=name)
    if name == "awning":
        col, r = _uniform_tex(rng, res, _hsv(rng.random(), rng.uniform(0.3, 0.9), rng.uniform(0.3, 0.8)), 0.8, 0.04)
        return Material("object", col, r, (1, 1), desc=name)
    if name == "paint":
        c = [0.7, 0.7, 0.68] if rng.random() < 0.75 else [0.75, 0.55, 0.1]
        col, r = _uniform_tex(rng, res, _lognormal_color(rng, c, 0.05), 0.6, 0.1)
        return Material("object", col, r, (1, 1), desc=name)
    raise ValueError(name)


def _foliage_tex(rng, res):
    base = _lognormal_color(rng, [0.05, 0.12, 0.03], 0.25)
    n = fbm(rng, res, 0.8)
    col = base[None, None] * np.exp(0.45 * n[..., None])
    return Material("object", np.clip(col, 0, 1).astype(np.float32), np.full((res, res), 0.8, np.float32), (1.5, 1.5),
                    specular=0.35, desc="foliage")


def _trim_tex(rng, res):
    g = rng.uniform(0.35, 0.8)
    base = _lognormal_color(rng, [g, g * 0.97, g * 0.92], 0.08)
    col, r = _uniform_tex(rng, res, base, rng.uniform(0.5, 0.9), 0.08)
    return Material("concrete", col, r, (2, 2), desc="concrete:trim")


def _shopfront_tex(rng, res):
    u = (np.arange(res) + 0.5) / res
    U, V = np.meshgrid(u, u)
    frame = _lognormal_color(rng, [[0.05, 0.05, 0.05], [0.6, 0.6, 0.6], [0.3, 0.05, 0.05]][rng.choice(3)], 0.2)
    col = np.broadcast_to(frame, (res, res, 3)).copy()
    rough = np.full((res, res), 0.4, np.float32)
    _window(rng, res, 0.04, 0.96, 0.02, 0.78, col, rough, _glass_color(rng) * 1.5, float(rng.uniform(0.03, 0.15)),
            frame, (0.03, 0.02), int(rng.integers(0, 2)))
    sign = _hsv(rng.random(), rng.uniform(0.2, 1), rng.uniform(0.3, 0.95))
    col[V > 0.82] = sign
    return Material("concrete", np.clip(col, 0, 1).astype(np.float32), rough,
                    (float(rng.uniform(3, 6)), float(rng.uniform(3.2, 4.5))), desc="shopfront")


def _roof_tex(rng, res):
    u = (np.arange(res) + 0.5) / res
    U, V = np.meshgrid(u, u)
    tone = rng.choice(4, p=[0.4, 0.25, 0.2, 0.15])
    base = [np.array([0.35, 0.12, 0.07]), np.array([0.12, 0.12, 0.13]), np.array([0.3, 0.22, 0.15]),
            np.array([0.25, 0.3, 0.28])][tone]
    base = _lognormal_color(rng, base, 0.15)
    n = int(rng.integers(4, 10))
    rows = (V * n) % 1.0
    col = base[None, None] * (0.75 + 0.35 * rows[..., None]) * (1 + 0.1 * fbm(rng, res, 2.0)[..., None])
    return Material("object", np.clip(col, 0, 1).astype(np.float32), np.full((res, res), float(rng.uniform(0.5, 0.9)),
                    np.float32), (float(rng.uniform(1.5, 3.0)),) * 2, specular=0.45, desc="roof")


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _materials(rng: np.random.Generator) -> list[Material]:
    mats = []
    for s in SLOTS:
        r = s.tex_res
        if s.kind == "ground":
            m = _pavement_tex(rng, r, asphalt_ok=True)
            if rng.random() < 0.15:  # wet / polished ground: glossy reflections
                m.roughness = np.clip(m.roughness * float(rng.uniform(0.15, 0.4)), 0.03, 1).astype(np.float32)
                m.desc += ":wet"
            mats.append(m)
        elif s.kind == "pavement":
            mats.append(_pavement_tex(rng, r))
        elif s.kind == "grass":
            mats.append(_grass_tex(rng, r))
        elif s.kind == "facade":
            mats.append(_facade_tex(rng, r))
        elif s.kind == "trim":
            mats.append(_trim_tex(rng, r))
        elif s.kind == "shopfront":
            mats.append(_shopfront_tex(rng, r))
        elif s.kind == "foliage":
            mats.append(_foliage_tex(rng, r))
        elif s.kind == "roof":
            mats.append(_roof_tex(rng, r))
        else:
            mats.append(_object_tex(rng, s.name, r))
    return mats


# ---------------------------------------------------------------------------------------- geometry

def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rand_rot(rng) -> np.ndarray:
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


class _Builder:
    """Collects boxes per slot, silently dropping boxes beyond a slot's capacity."""

    def __init__(self):
        self.boxes: list[list] = [[] for _ in SLOTS]
        self.obstacles: list[tuple[float, float, float, float]] = []
        self.dropped = 0
        self.shift = np.zeros(3)

    def add(self, slot: str, c, h, R=None, obstacle=False) -> bool:
        i = SLOT_INDEX[slot]
        if len(self.boxes[i]) >= SLOTS[i].capacity:
            self.dropped += 1
            return False
        c = np.asarray(c, np.float64) + self.shift
        h = np.abs(np.asarray(h, np.float64))
        R = np.eye(3) if R is None else np.asarray(R, np.float64)
        self.boxes[i].append((c, h, R))
        if obstacle:
            ext = np.abs(R[:2, :2]) @ h[:2]
            self.obstacles.append((c[0] - ext[0], c[1] - ext[1], c[0] + ext[0], c[1] + ext[1]))
        return True

    def add_xy(self, slot, x0, y0, x1, y1, z0, z1, yaw=0.0, obstacle=False):
        """Axis-aligned (in a frame rotated by ``yaw`` about the origin) box from bounds."""
        cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
        R = _rz(yaw)
        c = R @ np.array([cx, cy, 0.0])
        c[2] = 0.5 * (z0 + z1)
        return self.add(slot, c, [0.5 * abs(x1 - x0), 0.5 * abs(y1 - y0), 0.5 * abs(z1 - z0)], R, obstacle)


def _building(b: _Builder, rng, x0, x1, front, depth, side, height, slot, yaw, style):
    """A building on lot x in [x0, x1]; its front face at y = front, extending away from the street.

    ``side`` = +1: the building lies at y >= front (street at smaller y); -1: y <= front. Coordinates
    are in the frontage frame rotated by ``yaw``.
    """
    w = x1 - x0
    fac = f"facade{slot}"

    def yb(off, d):  # y-range from an offset behind the front line and a depth
        a, c = front + side * off, front + side * (off + d)
        return min(a, c), max(a, c)

    # main volume, optionally split into segments with different recesses
    nseg = 1 if (w < 10 or rng.random() < 0.6) else int(rng.integers(2, 4))
    edges = np.sort(np.concatenate([[x0, x1], rng.uniform(x0 + 2, x1 - 2, nseg - 1)])) if nseg > 1 else [x0, x1]
    for s in range(len(edges) - 1):
        rec = 0.0 if (nseg == 1 or rng.random() < 0.5) else float(rng.uniform(0.4, 2.0))
        hh = height if rng.random() < 0.8 else height * float(rng.uniform(0.7, 1.2))
        ya, yb_ = yb(rec, depth - rec)
        b.add_xy(fac, edges[s], ya, edges[s + 1], yb_, 0.0, hh, yaw, obstacle=True)
    # pitched (gable) roof on low buildings: two tilted slabs plus an attic block under the ridge
    if height < 16 and nseg == 1 and rng.random() < 0.35:
        a = math.radians(float(rng.uniform(20, 45)))
        D = depth
        ov = float(rng.uniform(0.1, 0.5))
        Ry = _rz(yaw)
        cx = 0.5 * (x0 + x1)
        for k in (1, -1):  # k = 1: the slab on the street side
            yc = front + side * (D / 4 if k == 1 else 3 * D / 4)
            zc = height + (D / 4) * math.tan(a)
            tilt = _rx(side * k * a)
            c = Ry @ np.array([cx, yc, 0.0])
            c[2] = zc
            b.add("roof", c, [w / 2 + ov, (D / 2) / math.cos(a) / 2 + ov, 0.08], Ry @ tilt)
        ya, yb_ = yb(D / 4, D / 2)
        b.add_xy(fac, x0 + 0.05, ya, x1 - 0.05, yb_, height, height + (D / 4) * math.tan(a), yaw)
    # stepped upper floors
    if height > 12 and rng.random() < 0.3:
        h2 = height * float(rng.uniform(0.2, 0.8))
        sb = float(rng.uniform(1.5, 5.0))
        ya, yb_ = yb(sb, max(2.0, depth - sb))
        m = float(rng.uniform(0, 0.3)) * w
        b.add_xy(fac if rng.random() < 0.7 else f"facade{(slot + 1) % 6}", x0 + m, ya, x1 - m, yb_, height,
                 height + h2, yaw)
    # cornice / parapet
    if rng.random() < 0.55:
        p = float(rng.uniform(0.1, 0.5))
        ya, yb_ = yb(-p, depth + p)
        b.add_xy("trim", x0 - p, ya, x1 + p, yb_, height - float(rng.uniform(0.2, 0.8)), height + 0.05, yaw)
    floor_h = float(rng.uniform(2.9, 3.8))
    nfl = max(1, int(height / floor_h))
    if min(abs(x0), abs(x1)) > 75 and x0 * x1 > 0:  # far from the camera area: no small detail
        return
    # floor ledges
    if rng.random() < 0.25:
        p = float(rng.uniform(0.05, 0.3))
        for f in range(1, min(nfl, 8)):
            ya, yb_ = yb(-p, p + 0.01)
            b.add_xy("trim", x0, ya, x1, yb_, f * floor_h - 0.15, f * floor_h + 0.05, yaw)
    # pilasters
    if rng.random() < 0.15 and w > 8:
        n = int(rng.integers(2, 5))
        for xp in np.linspace(x0 + 0.3, x1 - 0.3, n):
            ya, yb_ = yb(-0.25, 0.26)
            b.add_xy("trim", xp - 0.25, ya, xp + 0.25, yb_, 0.0, height, yaw)
    # balconies
    if style != "commercial" and rng.random() < 0.35 and nfl > 1:
        bw = float(rng.uniform(1.5, 4.0))
        bd = float(rng.uniform(0.8, 1.6))
        xs = np.arange(x0 + 1.0, x1 - bw - 0.5, bw + float(rng.uniform(1.0, 4.0)))
        for f in range(1, min(nfl, 7)):
            for xb in xs[:4]:
                ya, yb_ = yb(-bd, bd)
                z = f * floor_h
                b.add_xy("trim", xb, ya, xb + bw, yb_, z - 0.18, z, yaw)
                ya2, yb2 = yb(-bd, 0.05)
                b.add_xy("metal", xb, ya2, xb + bw, yb2, z, z + 1.0, yaw)
    # shop fronts and awnings on the ground floor
    if rng.random() < (0.75 if style == "commercial" else 0.3):
        sh = float(rng.uniform(3.0, 4.5))
        p = float(rng.uniform(0.05, 0.35))
        xs = np.sort(rng.uniform(x0, x1, int(rng.integers(0, 3)))) if w > 12 else []
        cuts = [x0 + 0.3, *xs, x1 - 0.3]
        for a, c in zip(cuts[:-1], cuts[1:]):
            if c - a < 2.0:
                continue
            ya, yb_ = yb(-p, p + 0.02)
            b.add_xy("shopfront", a + 0.15, ya, c - 0.15, yb_, 0.0, sh, yaw)
            if rng.random() < 0.4:
                ad = float(rng.uniform(1.0, 2.5))
                ya2, yb2 = yb(-ad, ad)
                b.add_xy("awning", a + 0.3, ya2, c - 0.3, yb2, sh - 0.5, sh - 0.35, yaw)


def _frontage(b: _Builder, rng, xa, xb, line, side, yaw, style, hrange, setback_p, gap_p, skip=()):
    """Buildings along a street edge (frontage frame: street runs along x; lots from xa to xb)."""
    x = xa
    while x < xb:
        w = float(rng.uniform(6, 28))
        if rng.random() < gap_p:
            x += float(rng.uniform(2, 14))
            continue
        x1 = min(x + w, xb)
        if any(not (x1 <= s0 or x >= s1) for s0, s1 in skip):
            x = max(s1 for s0, s1 in skip if not (x1 <= s0 or x >= s1)) + 0.5
            continue
        if x1 - x > 3:
            setback = 0.0 if rng.random() > setback_p else float(rng.uniform(1, 8))
            h = float(np.exp(rng.uniform(np.log(hrange[0]), np.log(hrange[1]))))
            depth = float(rng.uniform(8, 25))
            slot = int(rng.integers(0, 6))
            _building(b, rng, x, x1, line + side * setback, depth, side, h, slot, yaw, style)
            if setback > 0.5:  # front yard
                a, c = line, line + side * setback
                yard = "grass" if rng.random() < 0.6 else "plaza"
                b.add_xy(yard, x, min(a, c), x1, max(a, c), -0.1, 0.04, yaw)
        x = x1 + (float(rng.uniform(0, 1.5)) if rng.random() < 0.3 else 0.0)


def _tree(b: _Builder, rng, x, y, z0=0.0):
    th = float(rng.uniform(2.0, 5.0))
    tr = float(rng.uniform(0.1, 0.25))
    b.add("bark", [x, y, z0 + th / 2], [tr, tr, th / 2], _rz(float(rng.uniform(0, 3.14))), obstacle=True)
    cr = float(rng.uniform(1.2, 3.5))
    n = int(rng.integers(3, 6))
    for _ in range(n):
        o = rng.normal(0, cr * 0.35, 3)
        s = cr * rng.uniform(0.45, 0.8, 3)
        zc = z0 + th + cr * 0.7 + o[2] * 0.6
        # crowns reaching down to eye level keep the camera out (their rotated extent is at most |s|)
        b.add("foliage", [x + o[0], y + o[1], zc], s, _rand_rot(rng), obstacle=bool(zc - np.linalg.norm(s) < 2.3))


def _car(b: _Builder, rng, x, y, yaw):
    L, W = float(rng.uniform(3.8, 5.0)), float(rng.uniform(1.7, 2.0))
    H = float(rng.uniform(1.3, 1.9))
    R = _rz(yaw)
    paint = "carpaint0" if rng.random() < 0.5 else "carpaint1"
    b.add(paint, [x, y, 0.3 + 0.3 * H], [L / 2, W / 2, 0.3 * H], R, obstacle=True)
    f = R[:, 0]
    off = float(rng.uniform(-0.4, 0.1))
    b.add("cardark", np.array([x, y, 0.3 + 0.6 * H + 0.2 * H]) + f * off, [L * 0.3, W * 0.45, 0.2 * H], R)
    for sx in (-0.33, 0.33):
        for sy in (-0.5, 0.5):
            c = np.array([x, y, 0.32]) + f * sx * L + R[:, 1] * sy * W * 0.92
            b.add("cardark", c, [0.32, 0.1, 0.32], R)


def _furniture_line(b: _Builder, rng, xa, xb, y, yaw, outward):
    """Lamps, trees, benches, bins, bollards along a sidewalk line (frontage frame)."""
    R = _rz(yaw)

    def world(x, yy):
        p = R @ np.array([x, yy, 0.0])
        return float(p[0]), float(p[1])

    if rng.random() < 0.8:
        sp = float(rng.uniform(12, 30))
        lh = float(rng.uniform(4, 9))
        for x in np.arange(xa + rng.uniform(0, sp), xb, sp):
            px, py = world(x, y)
            b.add("metal", [px, py, lh / 2], [0.07, 0.07, lh / 2], R, obstacle=True)
            ax, ay = world(x, y - outward * 0.7)
            b.add("metal", [ax, ay, lh], [0.15, 0.8, 0.06], R)
    if rng.random() < 0.6:
        sp = float(rng.uniform(7, 15))
        for x in np.arange(xa + rng.uniform(0, sp), xb, sp):
            px, py = world(x + rng.normal(0, 0.5), y + outward * 0.3)
            _tree(b, rng, px, py)
    for _ in range(int(rng.integers(0, 4))):
        x = float(rng.uniform(xa, xb))
        kind = rng.choice(4)
        px, py = world(x, y + outward * rng.uniform(0.2, 1.5))
        if kind == 0:  # bench
            b.add("wood", [px, py, 0.45], [0.9, 0.25, 0.04], R, obstacle=True)
            b.add("metal", [px, py, 0.22], [0.8, 0.2, 0.22], R)
        elif kind == 1:  # bin
            b.add("metal", [px, py, 0.45], [0.25, 0.25, 0.45], R, obstacle=True)
        elif kind == 2:  # bollards
            for k in range(int(rng.integers(2, 6))):
                qx, qy = world(x + 1.5 * k, y)
                b.add("metal", [qx, qy, 0.45], [0.08, 0.08, 0.45], R)
        else:  # sign / bus shelter
            if rng.random() < 0.5:
                b.add("metal", [px, py, 1.3], [0.04, 0.04, 1.3], R)
                b.add("paint", [px, py, 2.5], [0.3, 0.02, 0.3], R)
            else:
                b.add("metal", [px, py, 2.5], [1.8, 0.8, 0.05], R, obstacle=True)
                b.add("metal", [px, py, 1.25], [1.8, 0.03, 1.2], R)


def _street(b: _Builder, rng, axis_len, road_w, sw, yaw, style, hrange, cross=None):
    """A street along x in its frame (rotated by yaw): road markings, sidewalks, frontages, furniture."""
    curb = float(rng.uniform(0.1, 0.2))
    half = road_w / 2
    skip = [] if cross is None else [(cross[0] - cross[1] / 2 - sw, cross[0] + cross[1] / 2 + sw)]
    segs = [(-axis_len, axis_len)] if cross is None else [(-axis_len, skip[0][0]), (skip[0][1], axis_len)]
    for side in (-1, 1):
        for xa, xb in segs:
            y0, y1 = side * half, side * (half + sw)
            b.add_xy("sidewalk", xa, min(y0, y1), xb, max(y0, y1), -0.2, curb, yaw)
    # lane markings
    if rng.random() < 0.7 and road_w > 6:
        dash, gap = float(rng.uniform(2, 4)), float(rng.uniform(3, 8))
        for x in np.arange(-min(axis_len, 60), min(axis_len, 60), dash + gap):
            if any(s0 < x < s1 for s0, s1 in skip):
                continue
            b.add_xy("paint", x, -0.07, x + dash, 0.07, -0.05, 0.006, yaw)
    gap_p = float(rng.uniform(0.0, 0.25))
    setback_p = float(rng.uniform(0.0, 0.5))
    for side in (-1, 1):
        line = side * (half + sw)
        _frontage(b, rng, -axis_len, axis_len, line, side, yaw, style, hrange, setback_p, gap_p, skip)
        for xa, xb in segs:
            xa_, xb_ = max(xa, -60), min(xb, 60)
            if xb_ > xa_:
                _furniture_line(b, rng, xa_, xb_, side * (half + 0.6), yaw, side)
        if rng.random() < 0.6:  # parked cars
            sp = float(rng.uniform(5.5, 9))
            dens = float(rng.uniform(0.3, 0.9))
            for x in np.arange(-50 + rng.uniform(0, sp), 50, sp):
                if rng.random() < dens and not any(s0 - 3 < x < s1 + 3 for s0, s1 in skip):
                    p = _rz(yaw) @ np.array([x, side * (half - 1.2), 0])
                    _car(b, rng, p[0], p[1], yaw + (0 if rng.random() < 0.9 else math.pi))


LAYOUTS = {"train": ("street", "crossing", "square"), "ood": ("alley",)}
"""Layout families of each data domain: the out-of-domain sets add narrow alleys between tall walls, which no
training scene has (half of their scenes are alleys, the rest the training families with OOD materials)."""


def _ood_materials(mats: list[Material], rng: np.random.Generator) -> list[Material]:
    """The reserved OOD material set: facades, trim and shopfronts repainted in saturated pastel hues and the ground
    in ochre or terracotta paving, keeping each texture's own luminance pattern and roughness."""
    out = []
    for spec, m in zip(SLOTS, mats):
        if spec.kind in ("facade", "trim", "shopfront", "ground", "pavement"):
            lum = np.clip(m.color @ np.array([0.2126, 0.7152, 0.0722], np.float32), 0, 1)[..., None]
            if spec.kind in ("ground", "pavement"):
                h, sat, val = float(rng.uniform(0.02, 0.1)), float(rng.uniform(0.35, 0.6)), float(rng.uniform(0.5, 0.8))
            else:
                h, sat, val = float(rng.uniform(0, 1)), float(rng.uniform(0.3, 0.6)), float(rng.uniform(0.65, 0.95))
            tint = np.asarray(_hsv(h, sat, val), np.float32)
            color = np.clip(lum * tint / max(_lum_of(tint), 1e-4), 0, 1)  # the texel's luminance, the tint's chroma
            m = Material(**{**m.__dict__, "color": color.astype(np.float32), "desc": m.desc + ":ood-paint"})
        out.append(m)
    return out


def _lum_of(rgb) -> float:
    r = np.asarray(rgb, np.float64)
    return float(0.2126 * r[0] + 0.7152 * r[1] + 0.0722 * r[2])


def generate_city(seed: int, domain: str = "train") -> CityScene:
    """A random street, crossing or square scene from a scene seed (deterministic). ``domain`` "ood" draws the
    reserved layout family and material set (:data:`LAYOUTS`, :func:`_ood_materials`) for the out-of-domain sets."""
    if domain not in LAYOUTS:
        raise ValueError(f"domain must be one of {sorted(LAYOUTS)}, got {domain!r}")
    rng = np.random.default_rng([int(seed), 0xC1])
    ood_rng = np.random.default_rng([int(seed), 0x00D])
    b = _Builder()
    layout = str(rng.choice(["street", "crossing", "square"], p=[0.45, 0.3, 0.25]))
    style = str(rng.choice(["residential", "commercial", "mixed"]))
    hr = [(4.0, 14.0), (8.0, 30.0), (15.0, 70.0)][rng.choice(3, p=[0.35, 0.45, 0.2])]
    road_w = float(rng.uniform(5, 16))
    sw = float(rng.uniform(1.5, 5.0))
    if domain == "ood" and ood_rng.random() < 0.5:
        layout, hr = "alley", (10.0, 40.0)
        road_w, sw = float(ood_rng.uniform(2.5, 4.5)), float(ood_rng.uniform(0.6, 1.2))
    yaw = float(rng.uniform(-math.pi, math.pi))
    walk: list[tuple[float, float, float, float]] = []
    b.add("ground", [0, 0, -0.5], [1500, 1500, 0.5])
    L = 140.0
    if layout in ("street", "crossing", "alley"):
        cross = None
        if layout == "crossing":
            cross = (float(rng.uniform(-25, 25)), float(rng.uniform(6, 14)))
        _street(b, rng, L, road_w, sw, yaw, style, hr, cross)
        walk.append((-40, -road_w / 2 - sw + 0.3, 40, road_w / 2 + sw - 0.3))
        if cross is not None:
            # the cross street: its frame is rotated by 90 degrees and centred at x = cross[0]
            b.shift = _rz(yaw) @ np.array([cross[0], 0.0, 0.0])
            _street(b, rng, L, cross[1], sw, yaw + math.pi / 2, style, hr, (0.0, road_w))
            b.shift = np.zeros(3)
            walk.append((cross[0] - cross[1] / 2 - sw + 0.3, -40, cross[0] + cross[1] / 2 + sw - 0.3, 40))
    else:
        a, c = float(rng.uniform(14, 45)), float(rng.uniform(14, 40))
        b.add_xy("plaza", -a, -c, a, c, -0.2, 0.03, yaw)
        walk.append((-a + 2, -c + 2, a - 2, c - 2))
        for side_axis in range(4):
            ya = yaw + side_axis * math.pi / 2
            half_len = a if side_axis % 2 == 0 else c
            dist = c if side_axis % 2 == 0 else a
            # frontage frame: x along the side, buildings beyond y = dist
            nopen = int(rng.integers(0, 3))
            skip = [(float(s) - 5, float(s) + 5) for s in rng.uniform(-half_len + 5, half_len - 5, nopen)]
            _frontage(b, rng, -half_len - 10, half_len + 10, dist, 1, ya, style, hr,
                      0.15, 0.08, skip)
            if rng.random() < 0.6:
                _furniture_line(b, rng, -half_len + 2, half_len - 2, dist - 1.0, ya, 1)
        # plaza interior: grass beds, trees, a monument/fountain, benches
        for _ in range(int(rng.integers(0, 5))):
            gx, gy = rng.uniform(-a + 4, a - 4), rng.uniform(-c + 4, c - 4)
            gw, gh = rng.uniform(2, 10), rng.uniform(2, 10)
            p = _rz(yaw) @ np.array([gx, gy, 0])
            b.add("grass", [p[0], p[1], 0.06], [gw / 2, gh / 2, 0.08], _rz(yaw))
            if rng.random() < 0.5:
                _tree(b, rng, p[0], p[1], 0.1)
        if rng.random() < 0.5:
            p = _rz(yaw) @ np.array([rng.uniform(-a / 2, a / 2), rng.uniform(-c / 2, c / 2), 0])
            s = rng.uniform(1, 4)
            b.add("trim", [p[0], p[1], 0.3], [s, s, 0.3], _rz(yaw), obstacle=True)
            b.add("trim", [p[0], p[1], 1.5], [0.4, 0.4, 1.5], _rz(yaw), obstacle=True)
    # distant skyline
    if rng.random() < 0.6:
        for _ in range(int(rng.integers(6, 25))):
            ang = rng.uniform(-math.pi, math.pi)
            r = rng.uniform(160, 400)
            hh = float(np.exp(rng.uniform(np.log(15), np.log(120))))
            s = rng.uniform(8, 30, 2)
            b.add(f"facade{int(rng.integers(0, 6))}", [r * math.cos(ang), r * math.sin(ang), hh / 2],
                  [s[0], s[1], hh / 2], _rz(float(rng.uniform(0, 3.14))))
    mats = _materials(rng)
    if domain == "ood":
        mats = _ood_materials(mats, ood_rng)
    # obstacles/walkable are in the city frame; walkable rectangles are in the street frame (rotated by yaw)
    return CityScene(b.boxes, mats, walk, b.obstacles, layout, yaw,
                     {"style": style, "road_w": road_w, "sidewalk_w": sw, "height_range": hr, "dropped": b.dropped,
                      "boxes": sum(len(x) for x in b.boxes)})


def to_camera_frame(scene: CityScene, cam_xy: tuple[float, float], heading: float) -> CityScene:
    """Move a scene into the lighting frame of a camera at ``cam_xy`` whose horizontal forward has
    azimuth ``heading`` (radians, ccw from the city's +x): camera ground point -> origin, forward -> +y."""
    # rotate the city so that the forward direction (cos h, sin h) maps to (0, 1): angle pi/2 - h
    R = _rz(math.pi / 2 - heading)
    t = np.array([cam_xy[0], cam_xy[1], 0.0])
    boxes = [[(R @ (c - t), h, R @ Rb) for (c, h, Rb) in lst] for lst in scene.boxes]
    return CityScene(boxes, scene.materials, scene.walkable, scene.obstacles, scene.layout, scene.main_axis,
                     dict(scene.info, camera_xy=list(map(float, cam_xy)), heading=float(heading)))


# ----------------------------------------------------------------------------------------- meshing

_FACES = []
for _a in range(3):
    for _s in (1, -1):
        _u, _v = (_a + 1) % 3, (_a + 2) % 3
        if _s < 0:
            _u, _v = _v, _u
        n = np.zeros(3); n[_a] = _s
        eu = np.zeros(3); eu[_u] = 1
        ev = np.zeros(3); ev[_v] = 1
        _FACES.append([n - eu - ev, n + eu - ev, n + eu + ev, n - eu + ev])
_UNIT = np.array(_FACES).reshape(24, 3)  # corners of the unit cube [-1,1]^3, 4 per face, CCW from outside
_TRIS = np.array([[4 * f, 4 * f + 1, 4 * f + 2] for f in range(6)] + [[4 * f, 4 * f + 2, 4 * f + 3] for f in range(6)],
                 np.uint32)


def box_meshes(c: np.ndarray, h: np.ndarray, R: np.ndarray):
    """Vertices of N boxes: c (N,3), h (N,3), R (N,3,3) -> (N, 24, 3) world positions, (N, 24, 3) local."""
    local = _UNIT[None] * h[:, None, :]  # (N, 24, 3)
    world = np.einsum("nij,nvj->nvi", R, local) + c[:, None, :]
    return world, local


def slot_mesh(slot: int, boxes, material: Material):
    """The fixed-size mesh of a slot: positions (24*cap, 3) float32, uvs (24*cap, 2), faces (12*cap, 3).

    Unused capacity is a degenerate point at (0, 0, DEGENERATE_Z) (zero-area triangles never hit).
    """
    spec = SLOTS[slot]
    cap = spec.capacity
    pos = np.zeros((cap, 24, 3), np.float64)
    pos[..., 2] = DEGENERATE_Z
    uv = np.zeros((cap, 24, 2), np.float64)
    n = min(len(boxes), cap)
    if n:
        c = np.stack([b[0] for b in boxes[:n]])
        h = np.stack([b[1] for b in boxes[:n]])
        R = np.stack([b[2] for b in boxes[:n]])
        world, local = box_meshes(c, h, R)
        pos[:n] = world
        su, sv = material.uv_scale
        # face normals in world space (per face, 4 vertices each)
        fn = np.einsum("nij,fj->nfi", R, _UNIT.reshape(6, 4, 3).mean(1))  # (n, 6, 3)
        fn = np.repeat(fn, 4, axis=1)  # (n, 24, 3)
        p = world if spec.mapping != "object" else local
        nn = fn if spec.mapping != "object" else np.repeat(_UNIT.reshape(6, 4, 3).mean(1)[None], n, 0).repeat(4, 1)
        side = np.abs(nn[..., 2]) < 0.5
        t = np.stack([-nn[..., 1], nn[..., 0], np.zeros_like(nn[..., 0])], -1)  # horizontal tangent z x n
        t /= np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-9)
        s_coord = (p * t).sum(-1)
        u_side, v_side = s_coord / su, p[..., 2] / sv
        if spec.mapping == "facade":
            u_top = np.full_like(u_side, 0.03)
            v_top = np.full_like(v_side, 0.03)
        else:
            u_top, v_top = p[..., 0] / su, p[..., 1] / sv
        uv[:n, :, 0] = np.where(side, u_side, u_top)
        uv[:n, :, 1] = np.where(side, v_side, v_top)
    faces = (_TRIS[None] + 24 * np.arange(cap, dtype=np.uint32)[:, None, None]).reshape(-1, 3)
    return pos.reshape(-1, 3).astype(np.float32), uv.reshape(-1, 2).astype(np.float32), faces
