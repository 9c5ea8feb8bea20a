"""Mitsuba 3 renderer for the synthetic data: the only module that imports mitsuba.

One template scene (fixed slots of ``city.SLOTS``, an ``envmap`` sky, a delta ``directional`` sun) is
loaded once per process; scenes and lightings are swapped in through ``mi.traverse`` so kernels compile
once (rendering notes). Camera images and 128x64 probes come from two small Python sensors whose rays
follow SPEC §2.1/§2.2/§2.4 exactly; hits, shadow rays and silhouettes are traced as wavefronts.

Variant: ``llvm_ad_rgb`` when libLLVM 19 works (checked in a subprocess, since a bad LLVM aborts the
process), else ``scalar_rgb`` with a warning. ``URBANLIGHT_MI_VARIANT`` forces a variant.
"""

from __future__ import annotations

import glob
import math
import os
import subprocess
import sys
import warnings
from dataclasses import dataclass

import numpy as np

__all__ = ["Quality", "QUALITIES", "QUALITY_NAMES", "DEFAULT_BY_MACHINE", "get_quality", "machine_class", "select_variant", "Renderer", "HosekWilkie", "llvm_path"]

_LLVM_GLOBS = ("/usr/lib/x86_64-linux-gnu/libLLVM.so.19*", "/lib/x86_64-linux-gnu/libLLVM.so.19*",
               "/usr/lib/llvm-19/lib/libLLVM.so*", "/usr/lib/x86_64-linux-gnu/libLLVM-19.so*",
               "/usr/lib/aarch64-linux-gnu/libLLVM.so.19*", "/usr/lib/aarch64-linux-gnu/libLLVM-19.so*")


@dataclass(frozen=True)
class Quality:
    """Render settings of a quality preset."""

    image_spp: int
    probe_spp: int
    max_depth: int
    env_res: tuple[int, int] = (256, 512)  # (H, W) of the sky envmap
    vis_ss: int = 1  # visibility supersampling per axis (1 = the pixel centre)
    denoise: bool = False  # the photo denoised by OIDN with albedo and normal AOVs (model.synth.denoise)
    aov_spp: int = 32  # samples per pixel of the albedo / normal AOVs that guide the denoiser
    probe_denoise: bool = False  # local-panorama labels denoised on their surfaces (model.synth.denoise.denoise_probe)


QUALITIES = {
    "clean": Quality(16, 16, 3, denoise=True, probe_denoise=True),
    "clean-high": Quality(64, 64, 4, denoise=True, probe_denoise=True),
    "clean-0.4": Quality(16, 16, 3, denoise=True),  # generator 0.4.0's clean quality: probe labels not denoised
    "preview": Quality(8, 8, 3),
    "standard": Quality(16, 32, 3),  # the noisy photos of generator 0.2-0.3 (kept to reproduce old sets)
    "high": Quality(64, 128, 4),
    "test": Quality(2, 2, 3, env_res=(32, 64)),
    "test-clean": Quality(2, 2, 3, env_res=(32, 64), denoise=True, aov_spp=2, probe_denoise=True),
}

DEFAULT_BY_MACHINE = {
    # Every class renders clean photos: 16 spp path-traced, denoised with 32-spp albedo/normal AOVs. Measured on a
    # 2-core AMD EPYC (Zen 4, AVX-512) against a 1,024-spp render of the same scene: mean absolute relative error
    # 0.045 (0.047 without the clean-AOV flag; 0.052 from 8 spp), the un-denoised 16-spp photo 0.163.
    "avx512": QUALITIES["clean"],
    "avx2": QUALITIES["clean"],
}


def machine_class() -> str:
    """"avx512" where the CPU has AVX-512F (or is not x86: no measured class), else "avx2"."""
    from model.runtime import cpu_info

    ci = cpu_info()
    return "avx512" if ci["avx512f"] or not ci["avx2"] else "avx2"


def get_quality(name: str | Quality) -> Quality:
    """A quality preset by name; "default" is the one chosen for this machine's class (see DEFAULT_BY_MACHINE)."""
    if isinstance(name, Quality):
        return name
    if name == "default":
        return DEFAULT_BY_MACHINE[machine_class()]
    if name not in QUALITIES:
        raise ValueError(f"unknown quality {name!r}; choose from {['default', *QUALITIES]}")
    return QUALITIES[name]


QUALITY_NAMES = ("default", *QUALITIES)


def llvm_path() -> str | None:
    """Path of a libLLVM 19 shared library, or None."""
    env = os.environ.get("DRJIT_LIBLLVM_PATH")
    if env and os.path.exists(env):
        return env
    for g in _LLVM_GLOBS:
        hits = sorted(glob.glob(g))
        if hits:
            return hits[0]
    return None


_PROBE = r"""
import drjit as dr, mitsuba as mi
mi.set_variant('llvm_ad_rgb')
s = mi.load_dict({'type': 'scene', 'integrator': {'type': 'path', 'max_depth': 3},
    'e': {'type': 'directional', 'direction': [0.3, 0.2, -1], 'irradiance': {'type': 'rgb', 'value': [1, 1, 1]}},
    'b': {'type': 'cube', 'bsdf': {'type': 'principled'}},
    'k': {'type': 'constant'},
    'sensor': {'type': 'perspective', 'to_world': mi.ScalarTransform4f().look_at([0, -5, 2], [0, 0, 0], [0, 0, 1]),
               'film': {'type': 'hdrfilm', 'width': 8, 'height': 8}}})
img = mi.render(s, spp=4)
import numpy as np
print('OK', float(np.mean(np.array(img))))
"""


def select_variant(prefer: str | None = None) -> str:
    """'llvm_ad_rgb' if libLLVM 19 is found and renders in a subprocess, else 'scalar_rgb' (warns)."""
    prefer = prefer or os.environ.get("URBANLIGHT_MI_VARIANT")
    if prefer:
        if prefer.startswith("llvm"):
            p = llvm_path()
            if p:
                os.environ.setdefault("DRJIT_LIBLLVM_PATH", p)
        return prefer
    p = llvm_path()
    if p is None:
        warnings.warn("libLLVM 19 not found (apt-get install libllvm19): falling back to scalar_rgb, ~3x slower",
                      RuntimeWarning, stacklevel=2)
        return "scalar_rgb"
    env = dict(os.environ, DRJIT_LIBLLVM_PATH=p)
    try:
        r = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=300)
        ok = r.returncode == 0 and "OK" in r.stdout
    except (subprocess.TimeoutExpired, OSError):
        ok = False
    if not ok:
        warnings.warn(f"llvm_ad_rgb failed with {p}: falling back to scalar_rgb", RuntimeWarning, stacklevel=2)
        return "scalar_rgb"
    os.environ["DRJIT_LIBLLVM_PATH"] = p
    return "llvm_ad_rgb"


_mi = None
_dr = None


def _init(variant: str, threads: int | None):
    global _mi, _dr
    if _mi is None:
        if variant.startswith("llvm"):
            p = llvm_path()
            if p:
                os.environ.setdefault("DRJIT_LIBLLVM_PATH", p)
        import drjit as dr
        import mitsuba as mi

        mi.set_variant(variant)
        _mi, _dr = mi, dr
        _register_sensors()
    elif _mi.variant() != variant:
        raise RuntimeError(f"mitsuba already initialised with {_mi.variant()}, asked for {variant}")
    _dr.set_thread_count(int(threads or os.environ.get("URBANLIGHT_THREADS", 0) or os.cpu_count() or 1))
    return _mi, _dr


def _register_sensors():
    mi, dr = _mi, _dr

    class PinholeSensor(mi.Sensor):
        """Pinhole camera of camera.Camera: film (x, y) in [0,1)^2, x right, y down, no roll."""

        def __init__(self, props):
            super().__init__(props)
            self.set_pose([0, 0, 1.6], [1, 0, 0], [0, 1, 0], [0, 0, 1], 0.6, 0.45)

        def set_pose(self, origin, right, fwd, up, tx, ty):
            self.o = mi.Point3f(*[float(v) for v in origin])
            self.r = mi.Vector3f(*[float(v) for v in right])
            self.f = mi.Vector3f(*[float(v) for v in fwd])
            self.u = mi.Vector3f(*[float(v) for v in up])
            self.t = mi.Vector2f(float(tx), float(ty))
            if dr.is_jit_v(mi.Float):
                dr.make_opaque(self.o, self.r, self.f, self.u, self.t)

        def sample_ray(self, time, s1, s2, s3, active=True):
            xn = 2.0 * s2.x - 1.0
            yn = 2.0 * s2.y - 1.0
            d = dr.normalize(self.r * (xn * self.t.x) + self.f - self.u * (yn * self.t.y))
            ray = mi.Ray3f(self.o, d)
            ray.time = time
            return ray, mi.Spectrum(1.0)

        def sample_ray_differential(self, time, s1, s2, s3, active=True):
            r, w = self.sample_ray(time, s1, s2, s3, active)
            return mi.RayDifferential3f(r), w

        def bbox(self):
            return mi.ScalarBoundingBox3f()

        def traverse(self, cb):
            pass

        def to_string(self):
            return "PinholeSensor"

    class LatLongSensor(mi.Sensor):
        """P stacked SPEC §2.2 full-sphere panoramas (film 128 x 64P) in the lighting frame, one origin each.

        Film x -> az in [-pi, pi); film y -> probe index, then rows top (zenith) to bottom, uniform in
        sin(el) within each of the 64 rows (so a pixel is its solid-angle average)."""

        def __init__(self, props):
            super().__init__(props)
            self.n = int(props.get("n_probes", 1))
            self.set_origins(np.zeros((self.n, 3)) + [0, 0, 1])

        def set_origins(self, origins):
            o = np.asarray(origins, np.float32).reshape(-1, 3)
            if o.shape[0] != self.n:
                raise ValueError(f"expected {self.n} probe origins, got {o.shape[0]}")
            if dr.is_jit_v(mi.Float):
                self.ox, self.oy, self.oz = mi.Float(o[:, 0]), mi.Float(o[:, 1]), mi.Float(o[:, 2])
                dr.make_opaque(self.ox, self.oy, self.oz)
            else:
                self.olist = [mi.Point3f(*map(float, v)) for v in o]

        def sample_ray(self, time, s1, s2, s3, active=True):
            az = s2.x * (2.0 * dr.pi) - dr.pi
            yy = s2.y * float(self.n)
            if dr.is_jit_v(mi.Float):
                k = mi.UInt32(dr.minimum(dr.floor(yy), float(self.n - 1)))
                o = mi.Point3f(dr.gather(mi.Float, self.ox, k), dr.gather(mi.Float, self.oy, k),
                               dr.gather(mi.Float, self.oz, k))
                y = (yy - mi.Float(k)) * 64.0
            else:
                k = min(int(yy), self.n - 1)
                o = self.olist[k]
                y = (yy - k) * 64.0
            r = dr.floor(y)
            f = y - r
            z_top = dr.cos(r * (dr.pi / 64.0))
            z_bot = dr.cos((r + 1.0) * (dr.pi / 64.0))
            z = z_top + f * (z_bot - z_top)
            c = dr.safe_sqrt(1.0 - z * z)
            sa, ca = dr.sincos(az)
            ray = mi.Ray3f(o, mi.Vector3f(c * sa, c * ca, z))
            ray.time = time
            return ray, mi.Spectrum(1.0)

        def sample_ray_differential(self, time, s1, s2, s3, active=True):
            r, w = self.sample_ray(time, s1, s2, s3, active)
            return mi.RayDifferential3f(r), w

        def bbox(self):
            return mi.ScalarBoundingBox3f()

        def traverse(self, cb):
            pass

        def to_string(self):
            return "LatLongSensor"

    mi.register_sensor("ul_pinhole", lambda p: PinholeSensor(p))
    mi.register_sensor("ul_latlong", lambda p: LatLongSensor(p))


def _sensor_dict(kind, w, h):
    return {"type": kind, "film": {"type": "hdrfilm", "width": w, "height": h, "rfilter": {"type": "box"},
                                   "pixel_format": "rgb"},
            "sampler": {"type": "independent", "sample_count": 4}}


def _eval_emitter(em, d: np.ndarray) -> np.ndarray:
    """Radiance (N, 3) of an emitter seen along directions d (N, 3) (toward the emitter)."""
    mi, dr = _mi, _dr
    d = np.asarray(d, np.float32).reshape(-1, 3)
    if dr.is_jit_v(mi.Float):
        si = dr.zeros(mi.SurfaceInteraction3f, d.shape[0])
        si.wi = mi.Vector3f(-d[:, 0], -d[:, 1], -d[:, 2])
        return np.array(em.eval(si)).T.reshape(-1, 3)
    out = np.zeros((d.shape[0], 3), np.float32)
    si = dr.zeros(mi.SurfaceInteraction3f)
    for i in range(d.shape[0]):
        si.wi = mi.Vector3f(float(-d[i, 0]), float(-d[i, 1]), float(-d[i, 2]))
        out[i] = np.array(em.eval(si))
    return out


class HosekWilkie:
    """Mitsuba's ``sunsky`` as two evaluators: the clear sky (sun disk off) and the solar irradiance."""

    def __init__(self, variant: str | None = None, threads: int | None = None):
        self.variant = variant or (_mi.variant() if _mi is not None else select_variant())
        mi, _ = _init(self.variant, threads)
        self.sky = mi.load_dict({"type": "sunsky", "sun_scale": 0.0, "sun_direction": [0.0, 0.3, 0.9]})
        self.sun = mi.load_dict({"type": "sunsky", "sky_scale": 0.0, "sun_direction": [0.0, 0.3, 0.9]})
        self.sky_p = mi.traverse(self.sky)
        self.sun_p = mi.traverse(self.sun)

    def evaluate(self, sun_dir, turbidity: float, albedo: float, dirs: np.ndarray):
        """(clear-sky radiance on dirs (..., 3) -> (..., 3), 0 below the horizon; solar irradiance (3,)
        at normal incidence: sunsky's sun radiance averaged over the 0.5338° disk times its solid angle)."""
        mi = _mi
        s = [float(v) for v in np.asarray(sun_dir, np.float64) / np.linalg.norm(sun_dir)]
        for prm in (self.sky_p, self.sun_p):
            prm["sun_direction"] = mi.Vector3f(*s)
            prm["turbidity"] = float(np.clip(turbidity, 1.0, 10.0))
            prm["albedo.value"] = float(np.clip(albedo, 0.0, 1.0))
            prm.update()
        grid = np.asarray(dirs)
        flat = grid.reshape(-1, 3)
        up = flat[:, 2] > 0
        rad = np.zeros((flat.shape[0], 3), np.float32)
        rad[up] = _eval_emitter(self.sky, flat[up])
        r_ang = math.radians(0.5338 / 2)
        n = 64
        a = (np.arange(n) + 0.5) / n
        rr = r_ang * np.sqrt(a)
        ph = np.arange(n) * 2.399963
        sv = np.array(s)
        t1 = np.cross(sv, [0.0, 0.0, 1.0] if abs(sv[2]) < 0.9 else [1.0, 0.0, 0.0])
        t1 /= np.linalg.norm(t1)
        t2 = np.cross(sv, t1)
        dd = np.cos(rr)[:, None] * sv + np.sin(rr)[:, None] * (np.cos(ph)[:, None] * t1 + np.sin(ph)[:, None] * t2)
        sun_rad = _eval_emitter(self.sun, dd).mean(0)
        omega = 2 * math.pi * (1 - math.cos(r_ang))
        return rad.reshape(grid.shape), (sun_rad * omega).astype(np.float64)


class Renderer:
    """The template scene and everything traced in it (one instance per process).

    Args:
        quality: a :class:`Quality` or the name of one.
        variant: mitsuba variant (default: :func:`select_variant`).
        width, height: camera image size (320x240 for data; tiny in tests).
        threads: Dr.Jit thread count (default: $URBANLIGHT_THREADS or all cores).
        n_probes: probes rendered per render call (stacked into one film).
    """

    def __init__(self, quality: Quality | str = "default", variant: str | None = None, width: int = 320,
                 height: int = 240, threads: int | None = None, n_probes: int = 4):
        from model.synth import city

        self.quality = get_quality(quality)
        self.variant = variant or select_variant()
        mi, dr = _init(self.variant, threads)
        self.mi, self.dr = mi, dr
        self.jit = dr.is_jit_v(mi.Float)
        self.width, self.height = width, height
        eh, ew = self.quality.env_res
        self.env_res = (eh, ew)
        d = {"type": "scene", "integrator": {"type": "path", "max_depth": self.quality.max_depth}}
        d["sky"] = {"type": "envmap", "bitmap": mi.Bitmap(np.ones((eh, ew, 3), np.float32) * 0.1),
                    "to_world": mi.ScalarTransform4f().rotate([1, 0, 0], 90)}
        d["sun"] = {"type": "directional", "direction": [0.0, 0.0, -1.0],
                    "irradiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}
        self.slot_names = []
        self.meshes = []
        for i, spec in enumerate(city.SLOTS):
            r = spec.tex_res
            bsdf = mi.load_dict({
                "type": "principled",
                "base_color": {"type": "bitmap", "bitmap": mi.Bitmap(np.full((r, r, 3), 0.5, np.float32)),
                               "wrap_mode": "repeat", "raw": True},
                "roughness": {"type": "bitmap", "bitmap": mi.Bitmap(np.full((r, r, 1), 0.5, np.float32)),
                              "wrap_mode": "repeat", "raw": True},
                "specular": 0.5, "metallic": 0.0})
            props = mi.Properties()
            props["bsdf"] = bsdf
            name = f"slot{i:02d}"
            m = mi.Mesh(name, 24 * spec.capacity, 12 * spec.capacity, props=props, has_vertex_normals=False,
                        has_vertex_texcoords=True)
            pos, uv, faces = city.slot_mesh(i, [], None)
            mp = mi.traverse(m)
            mp["vertex_positions"] = self._buf(pos)
            mp["vertex_texcoords"] = self._buf(uv)
            mp["faces"] = self._buf(faces, mi.UInt32 if self.jit else None)
            mp.update()
            d[name] = m
            self.slot_names.append(name)
            self.meshes.append(m)
        self.scene = mi.load_dict(d, parallel=False)
        self.params = mi.traverse(self.scene)
        self.cam_sensor = mi.load_dict(_sensor_dict("ul_pinhole", width, height), parallel=False)
        self.n_probes = int(n_probes)
        pd = _sensor_dict("ul_latlong", 128, 64 * self.n_probes)
        pd["n_probes"] = self.n_probes
        self.probe_sensor = mi.load_dict(pd, parallel=False)
        self.hw = HosekWilkie(variant=self.variant, threads=threads)
        self.aov_integrator = mi.load_dict({"type": "aov", "aovs": "al:albedo,nn:sh_normal"})
        self._shape_ids = None
        self._env_dirs = None

    def _buf(self, a, kind=None):
        """A flat mesh buffer (Float / UInt32) from a numpy array, in both JIT and scalar variants."""
        mi, dr = self.mi, self.dr
        a = np.ascontiguousarray(a).ravel()
        if self.jit:
            return (kind or mi.Float)(a)
        t = dr.scalar.ArrayXu if a.dtype.kind == "u" else dr.scalar.ArrayXf
        return t(a)

    # ----------------------------------------------------------------------------- scene updates
    def set_city(self, scene) -> None:
        """Upload a city (already in the camera's lighting frame): geometry, uvs and textures of every slot."""
        from model.synth import city

        mi, p = self.mi, self.params
        for i, name in enumerate(self.slot_names):
            mat = scene.materials[i]
            pos, uv, _ = city.slot_mesh(i, scene.boxes[i], mat)
            p[f"{name}.vertex_positions"] = self._buf(pos)
            p[f"{name}.vertex_texcoords"] = self._buf(uv)
            p[f"{name}.bsdf.base_color.data"] = mi.TensorXf(np.ascontiguousarray(mat.color, np.float32))
            p[f"{name}.bsdf.roughness.data"] = mi.TensorXf(np.ascontiguousarray(mat.roughness[..., None], np.float32))
            p[f"{name}.bsdf.specular"] = float(mat.specular)
            p[f"{name}.bsdf.metallic.value"] = float(mat.metallic)
        p.update()
        self.city = scene

    def set_lighting(self, env: np.ndarray, sun_dir: np.ndarray, sun_irradiance: np.ndarray) -> None:
        """Upload the sky envmap (H, W, 3) (sky.py convention) and the directional sun (toward-sun direction)."""
        mi, p = self.mi, self.params
        env = np.asarray(env, np.float32)
        padded = np.concatenate([env[:, -1:], env, env[:, :1]], axis=1)
        if tuple(p["sky.data"].shape) != padded.shape:  # other mitsuba versions pad differently
            extra = p["sky.data"].shape[1] - env.shape[1]
            padded = np.concatenate([env, env[:, :extra]], axis=1) if extra > 0 else env
        p["sky.data"] = mi.TensorXf(np.ascontiguousarray(padded))
        s = np.asarray(sun_dir, np.float64)
        s = s / np.linalg.norm(s)
        up = [1.0, 0.0, 0.0] if abs(s[0]) < 0.9 else [0.0, 1.0, 0.0]
        p["sun.to_world"] = mi.ScalarTransform4f().look_at(origin=[0.0, 0.0, 0.0],
                                                           target=[float(-s[0]), float(-s[1]), float(-s[2])], up=up)
        p["sun.irradiance.value"] = mi.Color3f(*[float(v) for v in sun_irradiance])
        p.update()

    # ---------------------------------------------------------------------------------- sky models
    def env_directions(self) -> np.ndarray:
        from model.synth import sky

        if self._env_dirs is None:
            self._env_dirs = sky.envmap_directions(*self.env_res)
        return self._env_dirs

    def hosek_wilkie(self, sun_dir, turbidity: float, albedo: float, dirs: np.ndarray | None = None):
        """(clear-sky radiance on the envmap grid (H, W, 3) [or on dirs (*, 3)], solar irradiance (3,))."""
        grid = self.env_directions() if dirs is None else np.asarray(dirs)
        return self.hw.evaluate(sun_dir, turbidity, albedo, grid)

    def _eval_emitter(self, em, d):
        return _eval_emitter(em, d)

    def eval_envmap(self, d: np.ndarray) -> np.ndarray:
        """Radiance of the scene's sky emitter in directions d (*, 3) (for tests)."""
        flat = np.asarray(d).reshape(-1, 3)
        return self._eval_emitter(self.scene.environment(), flat).reshape(np.asarray(d).shape)

    # ------------------------------------------------------------------------------------- tracing
    def _shape_table(self):
        if self._shape_ids is None:
            mi, dr = self.mi, self.dr
            if self.jit:
                ptr = mi.ShapePtr(self.scene.shapes())
                ids = np.array(dr.reinterpret_array(mi.UInt32, ptr)) if hasattr(dr, "reinterpret_array") else None
                self._shape_ids = {int(v): i for i, v in enumerate(ids)} if ids is not None else {}
            else:
                self._shape_ids = {}
            self._shape_list = list(self.scene.shapes())
        return self._shape_ids

    def _slot_of(self) -> list[int]:
        names = [s.id() for s in self._shape_list]
        idx = [self.slot_names.index(n) if n in self.slot_names else -1 for n in names]
        return idx

    def trace(self, o: np.ndarray, d: np.ndarray) -> dict:
        """Closest hits of rays o (N,3) + t d (N,3): hit (N,) bool, t, p (N,3), n (N,3) geometric normal facing
        the ray origin, slot (N,) int (-1 = miss)."""
        mi, dr = self.mi, self.dr
        o = np.asarray(o, np.float32).reshape(-1, 3)
        d = np.asarray(d, np.float32).reshape(-1, 3)
        N = d.shape[0]
        o = np.broadcast_to(o, d.shape)
        table = self._shape_table()
        slot_of_shape = self._slot_of()
        if self.jit:
            ray = mi.Ray3f(mi.Point3f(o[:, 0], o[:, 1], o[:, 2]), mi.Vector3f(d[:, 0], d[:, 1], d[:, 2]))
            si = self.scene.ray_intersect(ray)
            hit = np.array(si.is_valid()).astype(bool)
            t = np.array(si.t)
            n = np.array(si.n).T.reshape(-1, 3)
            if table:
                sid = np.array(dr.reinterpret_array(mi.UInt32, si.shape)).astype(np.int64)
                keys = np.array(sorted(table), np.int64)
                vals = np.array([table[k] for k in keys], np.int64)
                j = np.clip(np.searchsorted(keys, sid), 0, len(keys) - 1)
                shape_idx = np.where(keys[j] == sid, vals[j], -1)
            else:
                shape_idx = np.full(N, -1)
        else:
            hit = np.zeros(N, bool)
            t = np.full(N, np.inf, np.float32)
            n = np.zeros((N, 3), np.float32)
            shape_idx = np.full(N, -1)
            for i in range(N):
                ray = mi.Ray3f(mi.Point3f(*map(float, o[i])), mi.Vector3f(*map(float, d[i])))
                si = self.scene.ray_intersect(ray)
                if si.is_valid():
                    hit[i] = True
                    t[i] = si.t
                    n[i] = np.array(si.n)
                    shp = si.shape
                    shape_idx[i] = next((k for k, s in enumerate(self._shape_list) if s == shp), -1)
        t = np.where(hit, t, np.inf)
        flip = (n * d).sum(-1) > 0
        backface = hit & flip & (t > 1e-3)
        n = np.where(flip[:, None], -n, n)
        p = o + d * np.where(hit, t, 0)[:, None]
        lut = np.array(slot_of_shape + [-1], np.int64)  # index -1 -> the appended -1
        slot = lut[np.where(shape_idx >= 0, shape_idx, len(slot_of_shape))]
        slot = np.where(hit, slot, -1)
        return {"hit": hit, "t": t, "p": p, "n": n, "slot": slot, "backface": backface}

    def occluded(self, o: np.ndarray, d: np.ndarray, tmax: np.ndarray | float = np.inf) -> np.ndarray:
        """Whether rays o + t d, 0 < t < tmax, hit anything (N,) bool. Origins are used as given."""
        mi = self.mi
        o = np.asarray(o, np.float32).reshape(-1, 3)
        d = np.asarray(d, np.float32).reshape(-1, 3)
        o, d = np.broadcast_arrays(o, d)
        N = d.shape[0]
        tm = np.broadcast_to(np.asarray(tmax, np.float32), (N,))
        tm = np.where(np.isfinite(tm), tm, 1e30).astype(np.float32)
        if self.jit:
            ray = mi.Ray3f(mi.Point3f(o[:, 0], o[:, 1], o[:, 2]), mi.Vector3f(d[:, 0], d[:, 1], d[:, 2]))
            ray.maxt = mi.Float(tm)
            return np.array(self.scene.ray_test(ray)).astype(bool)
        out = np.zeros(N, bool)
        for i in range(N):
            ray = mi.Ray3f(mi.Point3f(*map(float, o[i])), mi.Vector3f(*map(float, d[i])))
            ray.maxt = float(tm[i])
            out[i] = bool(self.scene.ray_test(ray))
        return out

    # ------------------------------------------------------------------------------------ renders
    def _render(self, sensor, spp: int, seed: int) -> np.ndarray:
        img = self.mi.render(self.scene, sensor=sensor, spp=int(spp), seed=int(seed) & 0x7FFFFFFF)
        return np.array(img, dtype=np.float32)[..., :3]

    def render_image(self, cam, spp: int, seed: int) -> np.ndarray:
        """Linear HDR camera image (H, W, 3) for a camera.Camera (its resolution must match the renderer's)."""
        right, fwd, up = cam.basis()
        t = math.tan(math.radians(cam.fov_h_deg) / 2)
        self.cam_sensor.set_pose(cam.origin, right, fwd, up, t, t * self.height / self.width)
        return self._render(self.cam_sensor, spp, seed)

    def render_aovs(self, cam, spp: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """Albedo (H, W, 3) in [0, 1] and shading normal (H, W, 3) in [-1, 1] of the camera view (0 where it sees sky)."""
        right, fwd, up = cam.basis()
        t = math.tan(math.radians(cam.fov_h_deg) / 2)
        self.cam_sensor.set_pose(cam.origin, right, fwd, up, t, t * self.height / self.width)
        img = self.mi.render(self.scene, sensor=self.cam_sensor, integrator=self.aov_integrator, spp=int(spp),
                             seed=int(seed) & 0x7FFFFFFF)
        a = np.array(img, dtype=np.float32)
        return np.clip(a[..., 0:3], 0.0, 1.0), np.clip(a[..., 3:6], -1.0, 1.0)

    def render_photo(self, cam, seed: int, quality: Quality | str | None = None) -> np.ndarray:
        """The camera image at ``quality`` (default: the renderer's): path-traced, then denoised when the quality
        says so."""
        q = self.quality if quality is None else get_quality(quality)
        img = self.render_image(cam, q.image_spp, seed)
        if not q.denoise:
            return img
        from model.synth.denoise import denoise

        albedo, normal = self.render_aovs(cam, q.aov_spp, seed + 1)
        return denoise(img, albedo, normal)

    def render_probes(self, origins: np.ndarray, spp: int, seed: int) -> np.ndarray:
        """Linear HDR 128x64 panoramas (P, 64, 128, 3) from ``origins`` (P, 3) (SPEC §2.2 grid, lighting frame),
        no sun splat; one render call for all of them. P <= n_probes (the rest repeat the last origin)."""
        o = np.asarray(origins, np.float64).reshape(-1, 3)
        P = o.shape[0]
        if P > self.n_probes:
            return np.concatenate([self.render_probes(o[i:i + self.n_probes], spp, seed + i)
                                   for i in range(0, P, self.n_probes)])
        full = np.concatenate([o, np.repeat(o[-1:], self.n_probes - P, 0)])
        self.probe_sensor.set_origins(full)
        img = self._render(self.probe_sensor, spp, seed)
        return img.reshape(self.n_probes, 64, 128, 3)[:P]
