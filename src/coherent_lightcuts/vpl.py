"""Virtual point lights: the struct of arrays the renderer sums over, and their generation.

Three kinds (``KIND_NAMES``):

* omni (point lights): ``position`` in metres, ``intensity`` I in W/sr;
* oriented (area-light samples, indirect VPLs): emits I·max(0, cos) about ``normal``;
* directional (directional lights, environment maps): ``position`` holds the unit direction
  *toward* the light and ``intensity`` the irradiance E in W/m² on a surface facing it.

Conversions conserve power exactly (up to float32 rounding of the stored values):
an area light of radiance L_e and area A gives N VPLs of I = L_e·A/N (Σ flux π·Σ I = π L_e A);
an environment map gives VPLs whose irradiances sum to Σ_texels L·Ω.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from . import color, tolerances
from .errors import SceneError

OMNI, ORIENTED, DIRECTIONAL = 0, 1, 2
KIND_NAMES = {OMNI: "omni", ORIENTED: "oriented", DIRECTIONAL: "directional"}

#: The plastic constant: the R2 low-discrepancy sequence (Roberts 2018) steps by its powers.
_PLASTIC = 1.324717957244746


@dataclass(frozen=True)
class VPLSet:
    """VPLs as C-contiguous float32 arrays, the layout the C++ core reads.

    kind : (n,) uint8, OMNI / ORIENTED / DIRECTIONAL
    position : (n, 3) float32, metres, or unit direction toward the light (directional)
    normal : (n, 3) float32, unit emission normal (oriented), zero otherwise
    intensity : (n, 3) float32, W/sr (omni, oriented) or W/m² (directional), linear RGB
    indirect : the last ``indirect`` VPLs are indirect (oriented) ones
    """

    kind: np.ndarray
    position: np.ndarray
    normal: np.ndarray
    intensity: np.ndarray
    indirect: int = 0

    def __post_init__(self):
        for name in ("kind", "position", "normal", "intensity"):
            if not isinstance(getattr(self, name), np.ndarray):
                raise TypeError(f"VPLSet.{name}: expected a NumPy array, got {type(getattr(self, name)).__name__} "
                                "(VPLSet.make converts)")
        n = len(self.kind)
        for name, shape in (("position", (n, 3)), ("normal", (n, 3)), ("intensity", (n, 3))):
            a = getattr(self, name)
            if a.shape != shape or a.dtype != np.float32 or not a.flags.c_contiguous:
                raise ValueError(f"VPLSet.{name}: expected C-contiguous float32 {shape}, got {a.dtype} {a.shape}")
        if self.kind.dtype != np.uint8 or self.kind.shape != (n,):
            raise ValueError(f"VPLSet.kind: expected uint8 ({n},), got {self.kind.dtype} {self.kind.shape}")

    def __len__(self) -> int:
        return len(self.kind)

    @classmethod
    def make(cls, kind, position, normal=None, intensity=None, indirect=0) -> VPLSet:
        position = np.asarray(position, dtype=np.float32).reshape(-1, 3)
        n = len(position)
        kind = np.broadcast_to(np.asarray(kind, dtype=np.uint8), (n,))
        normal = np.zeros((n, 3), np.float32) if normal is None else normal
        wide = np.asarray(intensity, dtype=np.float64)
        if np.any(wide > tolerances.FLOAT32_MAX):  # (the cast would make it inf)
            raise Float32Overflow(f"a VPL intensity of {wide.max():.7g} is beyond float32's {tolerances.FLOAT32_MAX:.7g}")
        return cls(np.ascontiguousarray(kind), np.ascontiguousarray(position),
                   np.ascontiguousarray(normal, dtype=np.float32).reshape(n, 3),
                   np.ascontiguousarray(wide, dtype=np.float32).reshape(n, 3), indirect)

    @classmethod
    def concatenate(cls, sets: list[VPLSet]) -> VPLSet:
        sets = [s for s in sets if len(s)]
        if not sets:
            raise ValueError("no VPLs: the scene's lights produced none")
        if any(s.indirect for s in sets[:-1]):
            raise ValueError("indirect VPLs must come last")
        return cls(*(np.concatenate([getattr(s, f) for s in sets]) for f in ("kind", "position", "normal", "intensity")),
                   indirect=sets[-1].indirect)

    def subset(self, index) -> VPLSet:
        """The VPLs at ``index`` (an integer array or a boolean mask), direct ones all."""
        return VPLSet(*(np.ascontiguousarray(getattr(self, f)[index]) for f in ("kind", "position", "normal",
                                                                                "intensity")))

    def counts(self) -> dict[str, int]:
        """VPLs per kind, plus how many of the oriented ones are indirect."""
        out = {name: int(np.sum(self.kind == k)) for k, name in KIND_NAMES.items()}
        out["indirect"] = self.indirect
        return out

    def as_core(self) -> dict[str, np.ndarray]:
        return {"kind": self.kind, "position": self.position, "normal": self.normal, "intensity": self.intensity}

    def flux(self) -> np.ndarray:
        """(n, 3) float64 emitted flux in W: 4πI (omni), πI (oriented); E (W/m²) for directional."""
        factor = np.select([self.kind == OMNI, self.kind == ORIENTED], [4 * np.pi, np.pi], 1.0)
        return self.intensity.astype(np.float64) * factor[:, None]

    def power(self, scene_radius: float) -> np.ndarray:
        """(n,) float64 luminance of each VPL's emitted power, W: Y(4πI) omni, Y(πI) oriented;
        a directional VPL's is Y(E)·πR², what of its beam crosses the disc of radius
        ``scene_radius`` (m) bounding the scene, so that kinds compare fairly."""
        weight = color.luminance(self.flux())
        return np.where(self.kind == DIRECTIONAL, weight * np.pi * scene_radius**2, weight)


# --------------------------------------------------------------------------- generation
def generate_vpls(scene, seed: int = 0, indirect_vpls: int = 0, max_bounces: int | None = None) -> VPLSet:
    """All VPLs of a scene: only the kinds it has, indirect ones only when asked."""
    streams = np.random.SeedSequence(seed).spawn(2 + len(scene.area_lights))
    sets = []
    if scene.point_lights:
        sets.append(VPLSet.make(OMNI, [p.position for p in scene.point_lights],
                                intensity=[p.intensity for p in scene.point_lights]))
    for i, (light, stream) in enumerate(zip(scene.area_lights, streams[2:])):
        with _named(scene, f"area light {i} (radiance {light.radiance.tolist()} W m^-2 sr^-1, {light.vpls} VPLs)"):
            sets.append(area_light_vpls(light.triangles, light.radiance, light.vpls, np.random.default_rng(stream)))
    if scene.directional_lights:
        sets.append(VPLSet.make(DIRECTIONAL, [d.direction for d in scene.directional_lights],
                                intensity=[d.irradiance for d in scene.directional_lights]))
    for env in scene.envmaps:
        with _named(scene, f"environment map {env.name!r} ({env.vpls} VPLs)"):
            sets.append(envmap_vpls(env, env.vpls))
    direct = VPLSet.concatenate(sets)
    if indirect_vpls <= 0:
        return direct
    from .indirect import indirect_vpls as trace_indirect

    extra = trace_indirect(scene, direct, indirect_vpls, np.random.default_rng(streams[0]), max_bounces)
    return VPLSet.concatenate([direct, extra])


class Float32Overflow(ValueError):
    """A VPL's intensity, or a light tree cluster's summed intensity, is beyond float32."""


@contextmanager
def _named(scene, light: str):
    """A light's VPL intensity beyond float32 as a SceneError naming the scene and the light."""
    try:
        yield
    except Float32Overflow as e:
        raise SceneError(f"{scene.path or scene.name}: {light}: {e}: lower its radiance or give it more VPLs") from e


def area_light_vpls(triangles: np.ndarray, radiance: np.ndarray, count: int, rng: np.random.Generator) -> VPLSet:
    """``count`` oriented VPLs stratified over the emitter's area, each I = L_e·A/count.

    triangles : (t, 3, 3) float, metres; the emitting side is the right-hand-rule normal
    radiance : (3,) W m^-2 sr^-1
    Positions follow a randomly shifted R2 sequence: its first coordinate picks the
    triangle through the area CDF and, rescaled, its position along with the second.
    """
    tri = np.asarray(triangles, dtype=np.float64)
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    normals = cross / np.maximum(2 * area, 1e-300)[:, None]
    cdf = np.cumsum(area)
    total = cdf[-1]
    k = np.arange(count)
    u = (rng.random(2) + np.outer(k + 1, [1 / _PLASTIC, 1 / _PLASTIC**2])) % 1.0
    target = u[:, 0] * total
    t = np.minimum(np.searchsorted(cdf, target, side="right"), len(tri) - 1)
    w = np.clip((target - (cdf[t] - area[t])) / np.maximum(area[t], 1e-300), 0.0, 1.0)
    s = np.sqrt(w)
    p = (1 - s)[:, None] * tri[t, 0] + (s * (1 - u[:, 1]))[:, None] * tri[t, 1] + (s * u[:, 1])[:, None] * tri[t, 2]
    intensity = np.broadcast_to(np.asarray(radiance, dtype=np.float64) * total / count, (count, 3))
    return VPLSet.make(ORIENTED, p, normals[t], intensity)


def envmap_vpls(env, count: int) -> VPLSet:
    """``count`` directional VPLs from a lat-long map, by an exact partition of its energy.

    Texels are ordered along a Hilbert curve (so runs are compact on the sphere) and the run
    is cut into ``count`` pieces of equal luminance·solid angle; a texel straddling a cut is
    shared in proportion. Each VPL carries the summed L·Ω (RGB) of its piece, so Σ E equals
    Σ_texels L·Ω exactly, along the luminance-weighted mean direction of the piece.
    """
    dirs, omega = env.texel_directions()
    h, w = env.radiance.shape[:2]
    energy = env.radiance.reshape(-1, 3).astype(np.float64) * omega[:, None]
    weight = np.maximum(color.luminance(energy), 0.0)
    total = weight.sum()
    if not total > 0:
        raise ValueError(f"environment map {env.name!r} is black: it cannot light the scene")
    rows, cols = np.divmod(np.arange(h * w), w)
    order = np.argsort(_hilbert_index(rows, cols, max(h, w)), kind="stable")
    order = order[weight[order] > 0]
    ends = np.cumsum(weight[order])
    ends[-1] = total = ends[-1]
    cuts = total * np.arange(1, count) / count
    edges = np.union1d(np.concatenate([[0.0], ends]), cuts)
    mid = 0.5 * (edges[1:] + edges[:-1])
    seg = np.diff(edges)
    texel = order[np.minimum(np.searchsorted(ends, mid, side="right"), len(order) - 1)]
    vpl = np.minimum((mid / total * count).astype(np.int64), count - 1)
    frac = seg / weight[texel]
    rgb = np.stack([np.bincount(vpl, frac * energy[texel, c], minlength=count) for c in range(3)], axis=1)
    mean = np.stack([np.bincount(vpl, seg * dirs[texel, c], minlength=count) for c in range(3)], axis=1)
    mean /= np.linalg.norm(mean, axis=1, keepdims=True)
    return VPLSet.make(DIRECTIONAL, mean, intensity=rgb)


def _hilbert_index(row: np.ndarray, col: np.ndarray, size: int) -> np.ndarray:
    """Index along a Hilbert curve over a 2^k grid covering ``size`` (vectorised xy2d)."""
    n = 1 << int(np.ceil(np.log2(max(size, 2))))
    x, y = col.astype(np.int64).copy(), row.astype(np.int64).copy()
    d = np.zeros_like(x)
    s = n // 2
    while s > 0:
        rx = (x & s) > 0
        ry = (y & s) > 0
        d += s * s * ((3 * rx) ^ ry)
        flip = ~ry
        swap_x = np.where(flip & rx, s - 1 - x, x)
        swap_y = np.where(flip & rx, s - 1 - y, y)
        x, y = np.where(flip, swap_y, swap_x), np.where(flip, swap_x, swap_y)
        s //= 2
    return d
