"""Scene files (TOML), mesh loading through trimesh, camera, materials and emitters.

Units: metres, seconds, linear Rec. 709 RGB (see ``color``). The file format is
documented in ``scenes/README.md``; every table rejects keys it does not know.
"""

from __future__ import annotations

import functools
import gzip
import io
import tomllib
import warnings
import zipfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from . import color, shapes, tolerances
from .data import ENV_VAR, builtin_scene_names, builtin_scenes_dir, data_dir as find_data_dir
from .derived import DerivedCache
from .errors import SceneError

METHODS = ("brute", "lightcuts", "coherent")

#: Largest ``max_cut`` and ``block``: the core holds cut sizes and block sides in int32.
CORE_INT_MAX = 2**31 - 1

#: Most VPLs a light asks for: a light tree of k VPLs has 2k - 1 nodes, indexed in int32.
MAX_VPLS = 2**30


# --------------------------------------------------------------------------- parsing help
class _Table:
    """A TOML table that remembers which keys were read, to reject the rest."""

    def __init__(self, raw: dict, where: str, file: Path):
        if not isinstance(raw, dict):
            raise SceneError(f"{file}: {where} must be a table, got {type(raw).__name__}")
        self.raw, self.where, self.file, self.used = raw, where, file, set()

    def error(self, key: str | None, message: str) -> SceneError:
        at = f"{self.where}.{key}" if key else self.where
        return SceneError(f"{self.file}: {at}: {message}")

    def has(self, key: str) -> bool:
        return key in self.raw

    def get(self, key: str, default=None, *, required: bool = False):
        self.used.add(key)
        if key not in self.raw:
            if required:
                raise self.error(key, "is required")
            return default
        return self.raw[key]

    def number(self, key: str, default=None, *, required=False, lo=None, hi=None, integer=False):
        value = self.get(key, default, required=required)
        if value is None:
            return None
        kinds = (int,) if integer else (int, float)
        if isinstance(value, bool) or not isinstance(value, kinds):
            raise self.error(key, f"must be {'an integer' if integer else 'a number'}, got {value!r}")
        if isinstance(value, float) and not np.isfinite(value):  # ints are finite (and may exceed int64)
            raise self.error(key, f"must be finite, got {value!r}")
        if lo is not None and value < lo:
            raise self.error(key, f"must be >= {lo}, got {value!r}")
        if hi is not None and value > hi:
            raise self.error(key, f"must be <= {hi}, got {value!r}")
        return value

    def vector(self, key: str, default=None, *, required=False, shape=(3,), point=False) -> np.ndarray | None:
        """A list of numbers of ``shape``; ``point``: a position, within ±MAX_COORDINATE."""
        value = self.get(key, default, required=required)
        if value is None:
            return None
        array = self._array(key, value, shape)
        if point and np.abs(array).max() > tolerances.MAX_COORDINATE:
            raise self.error(key, f"must lie within ±{tolerances.MAX_COORDINATE:g} m, got {value!r}")
        return array

    def direction(self, key: str, default=None, *, required=False) -> np.ndarray | None:
        """A non-zero 3-vector, made unit length (scaled first, so any magnitude works)."""
        d = self.vector(key, default, required=required)
        if d is None:
            return None
        m = np.abs(d).max()  # |d| lies in [m, √3 m]: no norm of a huge d is needed
        if m < tolerances.ZERO_LENGTH and np.linalg.norm(d) < tolerances.ZERO_LENGTH:
            raise self.error(key, "must be non-zero")
        d = d / m
        return d / np.linalg.norm(d)

    def _array(self, key: str, value, shape) -> np.ndarray:
        if not isinstance(value, list) or not _all_numbers(value):
            raise self.error(key, f"must be a list of numbers of shape {shape}, got {value!r}")
        try:
            array = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise self.error(key, f"must be a list of numbers of shape {shape}") from None
        if array.shape != tuple(shape) and not (shape[0] == -1 and array.shape[1:] == tuple(shape[1:])):
            raise self.error(key, f"must have shape {shape}, got {array.shape}")
        if not np.all(np.isfinite(array)):
            raise self.error(key, "must be finite")
        return array

    def colour(self, key: str, default=None, *, required=False, emission=False, lo=0.0, hi=None):
        """An RGB triple, one number (grey), or {wavelengths_nm, values} converted to RGB."""
        value = self.get(key, default, required=required)
        if value is None:
            return None
        if isinstance(value, dict):
            spec = _Table(value, f"{self.where}.{key}", self.file)
            wl, vals = spec.get("wavelengths_nm", required=True), spec.get("values", required=True)
            spec.finish()
            convert = color.emission_to_rgb if emission else color.reflectance_to_rgb
            try:
                rgb = convert(wl, vals, f"{self.where}.{key}")
            except ValueError as e:
                raise self.error(key, str(e)) from None
            rgb = np.maximum(rgb, 0.0)  # out-of-gamut spectra: clip negative lobes
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            rgb = np.full(3, float(value))
        else:
            rgb = self._array(key, value, (3,))
        if not np.all(np.isfinite(rgb)):
            raise self.error(key, "must be finite")
        if np.any(np.abs(rgb) > tolerances.FLOAT32_MAX):  # stored as float32: it would become inf
            raise self.error(key, f"must be <= {tolerances.FLOAT32_MAX:.7g} (float32) in every channel, got {rgb.tolist()}")
        if lo is not None and np.any(rgb < lo):
            raise self.error(key, f"must be >= {lo} in every channel, got {rgb.tolist()}")
        if hi is not None and np.any(rgb > hi):
            raise self.error(key, f"must be <= {hi} in every channel, got {rgb.tolist()}")
        return rgb

    def table(self, key: str, default=None) -> _Table | None:
        value = self.get(key, default)
        return None if value is None else _Table(value, f"{self.where}.{key}", self.file)

    def finish(self) -> None:
        unknown = sorted(set(self.raw) - self.used)
        if unknown:
            raise self.error(unknown[0], "unknown key" + (f" (also: {', '.join(unknown[1:])})" if unknown[1:] else ""))


def _all_numbers(value) -> bool:
    """Is ``value`` a number or a (nested) list of numbers? (bool is not a number here.)"""
    if isinstance(value, list):
        return all(_all_numbers(v) for v in value)
    return isinstance(value, (int, float)) and not isinstance(value, bool)


# --------------------------------------------------------------------------- scene parts
@dataclass(frozen=True)
class Camera:
    """Pinhole camera. ``fov_deg`` is the vertical field of view in degrees.

    Image x grows along forward × up and row 0 is the top (as Mitsuba 3 and pbrt).
    """

    position: np.ndarray
    look_at: np.ndarray
    up: np.ndarray
    fov_deg: float
    width: int
    height: int

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        forward = self.look_at - self.position
        forward = forward / np.linalg.norm(forward)
        right = np.cross(forward, self.up)
        right /= np.linalg.norm(right)
        return forward, right, np.cross(right, forward)

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Rays through pixel centres, row-major: origins and unit directions, (h*w, 3) float64."""
        forward, right, up = self.basis()
        tan_half = np.tan(np.radians(self.fov_deg) / 2)
        aspect = self.width / self.height
        x = (2 * (np.arange(self.width) + 0.5) / self.width - 1) * tan_half * aspect
        y = (1 - 2 * (np.arange(self.height) + 0.5) / self.height) * tan_half
        xx, yy = np.meshgrid(x, y)
        d = forward + xx[..., None] * right + yy[..., None] * up
        d = d.reshape(-1, 3)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.broadcast_to(self.position, d.shape).copy(), d


@dataclass(frozen=True)
class Material:
    """Lambertian ``diffuse`` albedo plus Torrance–Sparrow/Blinn ``specular`` k_s, ``exponent`` e."""

    name: str
    diffuse: np.ndarray
    specular: np.ndarray = field(default_factory=lambda: np.zeros(3))
    exponent: float = 1.0

    @property
    def glossy(self) -> bool:
        return bool(np.any(self.specular > 0))


@dataclass(frozen=True)
class PointLight:
    position: np.ndarray  # (3,) metres
    intensity: np.ndarray  # (3,) W/sr


@dataclass(frozen=True)
class AreaLight:
    """One-sided emitter: radiance (W m^-2 sr^-1) on the side of its face normals."""

    triangles: np.ndarray  # (t, 3, 3) metres
    radiance: np.ndarray  # (3,)
    vpls: int


@dataclass(frozen=True)
class DirectionalLight:
    direction: np.ndarray  # (3,) unit, toward the light
    irradiance: np.ndarray  # (3,) W/m^2 on a surface facing it


@dataclass(frozen=True)
class EnvironmentMap:
    """Lat-long radiance map (W m^-2 sr^-1, already scaled) and its orientation."""

    radiance: np.ndarray  # (h, w, 3) float32, row 0 = the map's zenith
    rotation: np.ndarray  # (3, 3): map frame -> world
    layout: str  # "pbrt" (zenith +z, phi = atan2(y, x)) or "y-up" (zenith +y, centre -z)
    vpls: int
    name: str = "envmap"

    def texel_directions(self) -> tuple[np.ndarray, np.ndarray]:
        """World directions of texel centres (h*w, 3) and their solid angles (h*w,) in sr."""
        h, w = self.radiance.shape[:2]
        theta = (np.arange(h) + 0.5) * np.pi / h
        u = (np.arange(w) + 0.5) / w
        tt, uu = np.meshgrid(theta, u, indexing="ij")
        dirs = _latlong_to_map(tt, uu, self.layout) @ self.rotation.T
        # Exact solid angle of each texel: dphi * (cos theta0 - cos theta1).
        band = (2 * np.pi / w) * (np.cos(np.arange(h) * np.pi / h) - np.cos(np.arange(1, h + 1) * np.pi / h))
        return dirs.reshape(-1, 3), np.repeat(band, w)

    def lookup(self, directions: np.ndarray) -> np.ndarray:
        """Radiance (n, 3) float32 seen along world directions (n, 3) (nearest texel)."""
        h, w = self.radiance.shape[:2]
        local = np.asarray(directions, dtype=np.float64) @ self.rotation  # world -> map
        theta, u = _map_to_latlong(local, self.layout)
        row = np.clip((theta / np.pi * h).astype(np.int64), 0, h - 1)
        col = np.clip((u * w).astype(np.int64), 0, w - 1)
        return self.radiance[row, col]


def _latlong_to_map(theta, u, layout):
    if layout == "pbrt":
        phi = 2 * np.pi * u
        return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=-1)
    phi = np.pi * (2 * u - 1)  # y-up: u = (1 + atan2(x, -z)/pi) / 2
    return np.stack([np.sin(theta) * np.sin(phi), np.cos(theta), -np.sin(theta) * np.cos(phi)], axis=-1)


def _map_to_latlong(d, layout):
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    if layout == "pbrt":
        theta = np.arccos(np.clip(d[:, 2], -1, 1))
        u = (np.arctan2(d[:, 1], d[:, 0]) / (2 * np.pi)) % 1.0
    else:
        theta = np.arccos(np.clip(d[:, 1], -1, 1))
        u = (1 + np.arctan2(d[:, 0], -d[:, 2]) / np.pi) / 2
    return theta, u


@dataclass
class RenderSettings:
    """The ``[render]`` table. ``error`` is the relative threshold a (0.02 = 2%)."""

    method: str = "brute"
    error: float = 0.02
    max_cut: int = 1000
    block: int = 16
    seed: int = 0
    indirect_vpls: int = 0


@dataclass
class Geometry:
    """All triangles of the scene, emitters included, with per-face attributes."""

    vertices: np.ndarray  # (v, 3) float64, metres
    faces: np.ndarray  # (f, 3) int64
    face_material: np.ndarray  # (f,) int32 index into Scene.materials
    face_smooth: np.ndarray  # (f,) bool: interpolate vertex normals for shading
    face_emission: np.ndarray  # (f, 3) float32 radiance seen on the front side (emitters)
    vertex_normals: np.ndarray  # (v, 3) float64 unit (area-weighted)

    @functools.cached_property
    def face_normals(self) -> np.ndarray:
        """(f, 3) float64 unit normals by the right-hand rule (computed once)."""
        tri = self.vertices[self.faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        return _unit_or_zero(n)


@dataclass
class Scene:
    """A loaded scene: what the renderer needs, and nothing it does not.

    Treated as immutable once loaded: what its renders derive from it (the tracer, VPLs,
    light trees, gather points) is kept in ``_derived`` and reused. ``with_resolution``
    shares it; a copy by ``dataclasses.replace`` (other lights, say) starts afresh.
    """

    name: str
    path: Path | None
    camera: Camera
    materials: list[Material]
    geometry: Geometry
    point_lights: list[PointLight]
    area_lights: list[AreaLight]
    directional_lights: list[DirectionalLight]
    envmaps: list[EnvironmentMap]
    render: RenderSettings
    data_dir: Path | None = None
    _derived: DerivedCache = field(default_factory=DerivedCache, init=False, repr=False, compare=False)

    @property
    def polygons(self) -> int:
        return len(self.geometry.faces)

    @functools.cached_property
    def bounds(self) -> np.ndarray:
        """(2, 3) box of the geometry and finite lights (computed once)."""
        pts = [self.geometry.vertices] + [p.position[None] for p in self.point_lights]
        pts = np.concatenate(pts)
        return np.stack([pts.min(axis=0), pts.max(axis=0)])

    @property
    def diagonal(self) -> float:
        lo, hi = self.bounds
        return float(max(np.linalg.norm(hi - lo), tolerances.ZERO_LENGTH))

    @property
    def ray_offset(self) -> float:
        return tolerances.RAY_OFFSET_RELATIVE * self.diagonal

    def with_resolution(self, width: int | None = None, height: int | None = None) -> Scene:
        """The same scene seen at another resolution; it shares what renders derived."""
        cam = replace(self.camera, width=width or self.camera.width, height=height or self.camera.height)
        other = replace(self, camera=cam)
        other._derived = self._derived
        return other

    def tracer(self):
        """The scene's ``visibility.Tracer`` (one embree BVH over every triangle), built once."""
        from .visibility import Tracer

        geo = self.geometry
        return self._derived.get("tracer", None, lambda: Tracer(geo.vertices, geo.faces))[0]

    def vpls(self, seed: int | None = None, indirect_vpls: int | None = None):
        """The scene's VPLs (``vpl.VPLSet``), generated once per (seed, indirect count)."""
        from .vpl import generate_vpls

        key = self._vpl_key(seed, indirect_vpls)
        return self._derived.get("vpls", key, lambda: generate_vpls(self, seed=key[0], indirect_vpls=key[1]))[0]

    def light_trees(self, seed: int | None = None, indirect_vpls: int | None = None) -> list:
        """The light trees (``light_tree.LightTree``) of ``vpls(seed, indirect_vpls)``, one per
        VPL kind present, built once (the tree's representatives are drawn with ``seed``)."""
        from .light_tree import build_light_trees

        key = self._vpl_key(seed, indirect_vpls)
        return self._derived.get("trees", key, lambda: build_light_trees(self.vpls(*key), seed=key[0]))[0]

    def _vpl_key(self, seed: int | None, indirect_vpls: int | None) -> tuple[int, int]:
        return (self.render.seed if seed is None else seed,
                self.render.indirect_vpls if indirect_vpls is None else indirect_vpls)

    def info(self) -> dict:
        """Polygons, VPLs per kind (before generation: the requested counts) and materials."""
        envmap_vpls = sum(e.vpls for e in self.envmaps)
        return {
            "name": self.name,
            "polygons": self.polygons,
            "resolution": [self.camera.width, self.camera.height],
            "vpls": {
                "omni": len(self.point_lights),
                "oriented": sum(a.vpls for a in self.area_lights),
                "directional": len(self.directional_lights) + envmap_vpls,
                "indirect (oriented)": self.render.indirect_vpls,
            },
            "materials": {
                m.name: {"diffuse": m.diffuse.round(4).tolist(), "specular": m.specular.round(4).tolist(),
                         "exponent": m.exponent}
                for m in self.materials
            },
        }


# --------------------------------------------------------------------------- loading
def load_scene(scene: str | Path, data_dir: str | Path | None = None, cache: bool = True) -> Scene:
    """Load a scene file, or a built-in scene by name (``cornell``, ``conference``, ...).

    ``cache``: keep parsed mesh files in the on-disk mesh cache (``mesh_cache``) and read
    them from it when unchanged; False parses every file.
    """
    path = Path(scene)
    if not path.suffix and not path.exists():
        candidate = builtin_scenes_dir() / f"{scene}.toml"
        if not candidate.exists():
            names = ", ".join(builtin_scene_names())
            raise SceneError(f"{scene}: no such scene file or built-in scene (built-in: {names})")
        path = candidate
    if not path.is_file():
        raise SceneError(f"{path}: scene file not found")
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise SceneError(f"{path}: not valid TOML: {e}") from None
    return _SceneBuilder(path, find_data_dir(data_dir), cache).build(raw)


class _SceneBuilder:
    def __init__(self, path: Path, data: Path | None, cache: bool = True):
        self.path, self.data = path, data
        self.cache = cache
        self.materials: list[Material] = []
        self.material_index: dict[str, int] = {}
        self.parts: list[tuple] = []  # (vertices, faces, material ids, smooth, emission)

    def build(self, raw: dict) -> Scene:
        top = _Table(raw, "scene", self.path)
        camera = self._camera(top.table("camera", None) or _missing(top, "camera"))
        for name, mat in _Table(top.get("materials", {}), "materials", self.path).raw.items():
            self._add_material(_Table(mat, f"materials.{name}", self.path), name)
        for i, mesh in enumerate(_array_of_tables(top, "meshes")):
            self._mesh(_Table(mesh, f"meshes[{i}]", self.path))
        lights = {"point": [], "area": [], "directional": [], "envmap": []}
        for i, light in enumerate(_array_of_tables(top, "lights")):
            self._light(_Table(light, f"lights[{i}]", self.path), lights)
        render = self._render(top.table("render", {}))
        top.finish()
        if not self.parts:
            raise SceneError(f"{self.path}: the scene has no geometry ([[meshes]] or area lights)")
        if not any(lights.values()):
            raise SceneError(f"{self.path}: the scene has no lights ([[lights]])")
        geometry = self._geometry()
        return Scene(
            name=self.path.stem, path=self.path, camera=camera, materials=self.materials,
            geometry=geometry, point_lights=lights["point"], area_lights=lights["area"],
            directional_lights=lights["directional"], envmaps=lights["envmap"], render=render,
            data_dir=self.data,
        )

    # -- tables
    def _camera(self, t: _Table) -> Camera:
        up = t.vector("up", [0.0, 1.0, 0.0])
        cam = Camera(
            position=t.vector("position", required=True, point=True),
            look_at=t.vector("look_at", required=True, point=True),
            up=up / np.abs(up).max() if np.any(up) else up,  # any length (its squares must not overflow)
            fov_deg=float(t.number("fov_deg", 40.0, lo=1e-3, hi=179.0)),
            width=t.number("width", 640, integer=True, lo=1, hi=65536),
            height=t.number("height", 480, integer=True, lo=1, hi=65536),
        )
        t.finish()
        forward = cam.look_at - cam.position
        if np.linalg.norm(forward) < tolerances.ZERO_LENGTH:
            raise t.error("look_at", "must differ from position")
        if np.linalg.norm(np.cross(forward, cam.up)) < tolerances.ZERO_LENGTH * np.linalg.norm(forward):
            raise t.error("up", "must not be parallel to the viewing direction")
        return cam

    def _add_material(self, t: _Table, name: str) -> int:
        mat = Material(
            name=name,
            diffuse=t.colour("diffuse", [0.0, 0.0, 0.0], hi=1.0),
            specular=t.colour("specular", [0.0, 0.0, 0.0], hi=1.0),
            exponent=float(t.number("exponent", 1.0, lo=0.0, hi=1e6)),
        )
        t.finish()
        return self._register(mat)

    def _register(self, mat: Material) -> int:
        if mat.name in self.material_index:
            return self.material_index[mat.name]
        self.material_index[mat.name] = len(self.materials)
        self.materials.append(mat)
        return self.material_index[mat.name]

    def _render(self, t: _Table) -> RenderSettings:
        method = t.get("method", "brute")
        if method not in METHODS:
            raise t.error("method", f"must be one of {', '.join(METHODS)}, got {method!r}")
        s = RenderSettings(
            method=method,
            error=float(t.number("error", 0.02, lo=0.0)),
            max_cut=t.number("max_cut", 1000, integer=True, lo=1, hi=CORE_INT_MAX),
            block=t.number("block", 16, integer=True, lo=1, hi=CORE_INT_MAX),
            seed=t.number("seed", 0, integer=True, lo=0),
            indirect_vpls=t.number("indirect_vpls", 0, integer=True, lo=0, hi=MAX_VPLS),
        )
        t.finish()
        return s

    # -- geometry
    def _shape(self, t: _Table):
        """Vertices and faces of a `file` or `shape`, plus MTL materials per face if any."""
        if t.has("file") == t.has("shape"):
            raise t.error(None, "needs exactly one of `file` or `shape`")
        fallback = t.table("fallback")
        if t.has("file"):
            file = self._resolve(t, t.get("file"))
            member = t.get("member")
            if file is None:  # data directory missing
                if fallback is None:
                    raise self._missing_data(t, t.raw["file"])
                result = self._primitive(fallback)
                fallback.finish()
                return result
            return _load_mesh_file(file, member, t, self.cache)
        return self._primitive(t)

    def _primitive(self, t: _Table):
        kind = t.get("shape")
        if kind == "quad":
            return (*shapes.quads(t.vector("corners", required=True, shape=(4, 3))), None)
        if kind == "quads":
            return (*shapes.quads(t.vector("corners", required=True, shape=(-1, 4, 3))), None)
        if kind == "box":
            lo, hi = t.vector("min", required=True), t.vector("max", required=True)
            if np.any(hi <= lo):
                raise t.error("max", "must exceed min on every axis")
            return (*shapes.box(lo, hi), None)
        if kind == "sphere":
            c = t.vector("center", required=True)
            r = t.number("radius", required=True, lo=0.0)
            sub = t.number("subdivisions", 3, integer=True, lo=0, hi=7)
            if r <= 0:
                raise t.error("radius", "must be > 0")
            return (*shapes.sphere(c, r, sub), None)
        raise t.error("shape", f"must be quad, quads, box or sphere, got {kind!r}")

    def _resolve(self, t: _Table, name) -> Path | None:
        if not isinstance(name, str):
            raise t.error("file", f"must be a string, got {name!r}")
        if name.startswith("data:"):
            if self.data is None:
                return None
            file = self.data / name[5:]
        else:
            file = (self.path.parent / name).resolve()
        if not file.exists():
            if name.startswith("data:") and not self.data.is_dir():
                raise t.error("file", f"{name!r} not found: the data directory {self.data} does not exist "
                              f"(check --data-dir or ${ENV_VAR})")
            where = "the data directory " + str(self.data) if name.startswith("data:") else str(self.path.parent)
            raise t.error("file", f"{name!r} not found (looked for {file}, in {where})")
        return file

    def _missing_data(self, t: _Table, name) -> SceneError:
        return t.error("file", f"{name!r} needs the data directory, and none was found: pass "
                       "--data-dir or set COHERENT_LIGHTCUTS_DATA (it defaults to a "
                       "'shared/scenes-data' folder beside the current directory or a parent)")

    def _placed(self, t: _Table):
        vertices, faces, mtl = self._shape(t)
        tr = t.table("transform")
        if tr is not None:
            scale = tr.get("scale", 1.0)
            if isinstance(scale, list):
                scale = tr.vector("scale")
            else:
                scale = tr.number("scale", 1.0)
            if np.any(np.asarray(scale) == 0):
                raise tr.error("scale", "must be non-zero")
            with np.errstate(over="ignore", invalid="ignore"):  # overflow: caught as non-finite below
                vertices = shapes.transform(vertices, scale, tr.vector("rotate_deg", [0.0, 0.0, 0.0]),
                                            tr.vector("translate", [0.0, 0.0, 0.0]))
            tr.finish()
            if np.prod(np.sign(np.broadcast_to(scale, 3))) < 0:  # mirrored: keep normals outward
                faces = faces[:, ::-1]
        if not np.all(np.isfinite(vertices)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(vertices), axis=1))[0])
            raise t.error("file" if t.has("file") else "shape", f"vertex {bad} is not finite: {vertices[bad].tolist()}")
        if len(vertices) and np.abs(vertices).max() > tolerances.MAX_COORDINATE:
            bad = int(np.flatnonzero(np.abs(vertices).max(axis=1) > tolerances.MAX_COORDINATE)[0])
            raise t.error("file" if t.has("file") else "shape",
                          f"vertex {bad} lies outside ±{tolerances.MAX_COORDINATE:g} m: {vertices[bad].tolist()}")
        return vertices, np.asarray(faces, dtype=np.int64), mtl

    def _mesh(self, t: _Table) -> None:
        vertices, faces, mtl = self._placed(t)
        name = _material_name(t)
        smooth = t.get("smooth", False)
        if not isinstance(smooth, bool):
            raise t.error("smooth", f"must be true or false, got {smooth!r}")
        diffuse_only = t.get("diffuse_only", False)
        if not isinstance(diffuse_only, bool):
            raise t.error("diffuse_only", f"must be true or false, got {diffuse_only!r}")

        def shaded(mat: Material) -> int:
            """Index of ``mat`` as this mesh shades it: with ``diffuse_only``, a glossy
            material becomes a copy without its specular lobe, named "NAME (diffuse)"."""
            if diffuse_only and mat.glossy:
                mat = replace(mat, name=f"{mat.name} (diffuse)", specular=np.zeros(3))
            return self._register(mat)

        if name is not None:
            if name not in self.material_index:
                raise t.error("material", f"{name!r} is not defined (defined: {', '.join(self.material_index) or 'none'})")
            ids = np.full(len(faces), shaded(self.materials[self.material_index[name]]), dtype=np.int32)
        elif mtl is not None:
            table, face_names = mtl
            index: dict[str, int] = {}
            for n in face_names:  # register in order of first use
                if n not in index:
                    index[n] = shaded(table[n])
            ids = np.array([index[n] for n in face_names], dtype=np.int32)
        else:
            raise t.error("material", "is required (the mesh has no MTL materials)")
        t.finish()
        self.parts.append((vertices, faces, ids, smooth, None))

    def _light(self, t: _Table, lights: dict) -> None:
        kind = t.get("type", required=True)
        if kind == "point":
            lights["point"].append(PointLight(t.vector("position", required=True, point=True),
                                              t.colour("intensity", required=True, emission=True)))
        elif kind == "directional":
            lights["directional"].append(DirectionalLight(t.direction("direction", required=True),
                                                          t.colour("irradiance", required=True, emission=True)))
        elif kind == "area":
            radiance = t.colour("radiance", required=True, emission=True)
            vpls = t.number("vpls", 1000, integer=True, lo=1, hi=MAX_VPLS)
            vertices, faces, _ = self._placed(t)
            name = _material_name(t)
            if name is not None and name not in self.material_index:
                raise t.error("material", f"{name!r} is not defined")
            mat = self.material_index[name] if name else self._register(Material("emitter", np.zeros(3)))
            tri = vertices[faces]
            area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
            if not np.any(area > 0):
                raise t.error("shape" if t.has("shape") else "file", "the emitter has zero area")
            lights["area"].append(AreaLight(tri[area > 0], radiance, vpls))
            self.parts.append((vertices, faces, np.full(len(faces), mat, np.int32), False, radiance))
        elif kind == "envmap":
            lights["envmap"].append(self._envmap(t))
        else:
            raise t.error("type", f"must be point, area, directional or envmap, got {kind!r}")
        t.finish()

    def _envmap(self, t: _Table) -> EnvironmentMap:
        file = self._resolve(t, t.get("file", required=True))
        if file is None:
            raise self._missing_data(t, t.raw["file"])
        layout = t.get("layout", "pbrt")
        if layout not in ("pbrt", "y-up"):
            raise t.error("layout", f"must be 'pbrt' or 'y-up', got {layout!r}")
        scale = t.number("scale", 1.0, lo=0.0, hi=tolerances.FLOAT32_MAX)
        with np.errstate(over="ignore"):  # caught as non-finite below
            image = read_radiance_image(file, t) * np.float32(scale)
        if not np.all(np.isfinite(image)):
            raise t.error("scale", f"{scale!r} takes the map's radiance beyond float32")
        return EnvironmentMap(image, shapes.rotation_matrix(t.vector("rotate_deg", [0.0, 0.0, 0.0])),
                              layout, t.number("vpls", 4000, integer=True, lo=1, hi=MAX_VPLS), file.stem)

    def _geometry(self) -> Geometry:
        vertices, faces, mats, smooth, emission, offset = [], [], [], [], [], 0
        for v, f, m, s, e in self.parts:
            vertices.append(v)
            faces.append(f + offset)
            mats.append(m)
            smooth.append(np.full(len(f), s))
            emission.append(np.broadcast_to(np.zeros(3) if e is None else e, (len(f), 3)))
            offset += len(v)
        v = np.concatenate(vertices)
        f = np.concatenate(faces)
        tri = v[f]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        area2 = np.linalg.norm(cross, axis=1)
        diag = max(np.linalg.norm(v.max(axis=0) - v.min(axis=0)), tolerances.ZERO_LENGTH)
        keep = area2 > 2 * tolerances.DEGENERATE_AREA_RELATIVE * diag**2
        if not np.any(keep):
            raise SceneError(f"{self.path}: every triangle of the scene is degenerate (zero area)")
        normals = np.zeros_like(v)
        for k in range(3):  # area-weighted vertex normals
            np.add.at(normals, f[keep, k], cross[keep])
        normals = _unit_or_zero(normals)
        return Geometry(v, f[keep], np.concatenate(mats)[keep], np.concatenate(smooth)[keep],
                        np.concatenate(emission)[keep].astype(np.float32), normals)


def _unit_or_zero(v: np.ndarray) -> np.ndarray:
    """Rows of ``v`` (n, 3) scaled to unit length; zero rows stay zero.

    Cross products of edges have units of m², so no absolute floor on their length is
    scale-free: a floor such as ZERO_LENGTH shrank the normals of the fine triangles of a
    millimetre-sized scene. Degenerate faces are dropped beforehand, relative to the scene
    diagonal (DEGENERATE_AREA_RELATIVE); only exact zeros are guarded here.
    """
    length = np.linalg.norm(v, axis=1, keepdims=True)
    return v / np.where(length > 0, length, 1.0)


def _missing(t: _Table, key: str):
    raise t.error(key, "is required")


def _material_name(t: _Table) -> str | None:
    name = t.get("material")
    if name is not None and not isinstance(name, str):
        raise t.error("material", f"must be a material name (a string), got {name!r}")
    return name


def _array_of_tables(t: _Table, key: str) -> list:
    value = t.get(key, [])
    if not isinstance(value, list):
        raise t.error(key, f"must be an array of tables ([[{key}]]), got {type(value).__name__}")
    return value


# --------------------------------------------------------------------------- files
def _load_mesh_file(file: Path, member: str | None, t: _Table, cache: bool = True):
    """Vertices, faces and (for OBJ) the MTL materials of each face, through trimesh, or
    from the mesh cache when the file is unchanged since it was last parsed."""
    from .mesh_cache import MeshCache

    store = MeshCache() if cache else None
    key = store.key(file, member, options={}) if store else None
    hit = store.get(key) if store else None
    if hit is not None:
        return hit
    result, depends = _parse_mesh_file(file, member, t)
    if store:
        store.put(key, result, depends)
    return result


def _parse_mesh_file(file: Path, member: str | None, t: _Table):
    """The loader's result, and the other files it read (an OBJ's MTL libraries)."""
    import trimesh
    from trimesh.exchange import obj as trimesh_obj

    try:
        if file.suffix.lower() == ".zip":
            if member is None:
                raise t.error("member", f"is required to pick a file inside {file.name}")
            archive = trimesh.util.decompress(file.read_bytes(), "zip")  # read eagerly: no open handle left
            if member not in archive:
                raise t.error("member", f"{member!r} is not in {file} (has: {', '.join(sorted(archive))})")
            data, kind = archive[member].read(), Path(member).suffix.lower().lstrip(".")
            resolver, resolver_is_folder = trimesh.resolvers.ZipResolver(archive), False
        else:
            if member is not None:
                raise t.error("member", "only applies to .zip files")
            data, resolver = file.read_bytes(), trimesh.resolvers.FilePathResolver(str(file))
            resolver_is_folder = True
            kind = file.suffix.lower().lstrip(".")
            if kind == "gz":
                data, kind = gzip.decompress(data), Path(file.stem).suffix.lower().lstrip(".")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if kind == "obj":
                vertices, faces, mtl = _load_obj(data, resolver, trimesh_obj)
            else:
                mesh = trimesh.load(io.BytesIO(data), file_type=kind, force="mesh", process=False)
                vertices, faces, mtl = mesh.vertices, mesh.faces, None
            vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
            faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    except SceneError:
        raise
    except Exception as e:  # trimesh raises many types for corrupt files
        raise t.error("file", f"could not read {file}{':' + member if member else ''}: {type(e).__name__}: {e}") from None
    if len(faces) == 0:
        raise t.error("file", f"{file} has no triangles")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise t.error("file", f"{file}: face indices must lie in [0, {len(vertices)}) (the vertex count), "
                      f"got [{faces.min()}, {faces.max()}]")
    # A plain OBJ's MTL libraries are files of their own (a zip's are inside the archive).
    depends = [file.parent / name for name in _mtllibs(data)] if kind == "obj" and resolver_is_folder else []
    return (vertices, faces, mtl), depends


def _load_obj(data: bytes, resolver, trimesh_obj):
    """OBJ through trimesh, keeping each face's MTL material with its raw float values."""
    from trimesh.geometry import triangulate_quads

    try:  # OBJ is ASCII; decode here (trimesh's fallback needs charset_normalizer, not a dependency)
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = data.decode("latin-1")
    kwargs = trimesh_obj.load_obj(io.StringIO(text), resolver=resolver, group_material=True, maintain_order=True)
    raw_materials = {}
    for name in _mtllibs(data):
        try:
            raw_materials.update(trimesh_obj.parse_mtl(resolver.get(name)))
        except Exception:  # noqa: BLE001 - a missing MTL leaves the faces without materials
            pass
    vertices, faces, face_names, offset = [], [], [], 0
    for g in kwargs.get("geometry", {}).values():  # a file of vertices only has no "geometry"
        vis = g.get("visual")
        mat_name = getattr(getattr(vis, "material", None), "name", None)
        # load_obj keeps an all-quad group's faces as (n, 4): split them (diagonal 0-2) as
        # trimesh.Trimesh would.
        tris = triangulate_quads(g["faces"])
        vertices.append(np.asarray(g["vertices"], dtype=np.float64))
        faces.append(np.asarray(tris, dtype=np.int64).reshape(-1, 3) + offset)
        face_names += [mat_name] * len(tris)
        offset += len(g["vertices"])
    if not faces:
        raise ValueError("no triangles")
    mtl = None
    if raw_materials and all(n in raw_materials for n in face_names):
        table = {n: _mtl_material(n, raw_materials[n]) for n in set(face_names)}
        mtl = (table, face_names)
    return np.concatenate(vertices), np.concatenate(faces), mtl


def _mtllibs(data: bytes) -> list[str]:
    names = []
    for line in data.decode("utf-8", errors="replace").splitlines():
        if line.startswith("mtllib"):
            names += line.split()[1:]
    return names


def _mtl_material(name: str, m: dict) -> Material:
    """MTL Kd -> diffuse, Ks -> specular, Ns -> Blinn exponent (clipped to [0, 1])."""
    kd = np.clip(np.asarray(m.get("kd", m.get("diffuse", [0.5] * 3)), dtype=np.float64)[:3], 0, 1)
    ks = np.clip(np.asarray(m.get("ks", m.get("specular", [0.0] * 3)), dtype=np.float64)[:3], 0, 1)
    ns = float(m.get("ns", 1.0) or 1.0)
    return Material(name, kd, ks, max(ns, 0.0))


def read_radiance_image(file: Path, t: _Table | None = None) -> np.ndarray:
    """(h, w, 3) float32 linear radiance from an EXR (OpenEXR) or Radiance HDR (colour-science)."""
    def fail(msg):
        return t.error("file", msg) if t else SceneError(f"{file}: {msg}")

    suffix = file.suffix.lower()
    try:
        if suffix == ".exr":
            import OpenEXR

            with OpenEXR.File(str(file)) as exr:
                channels = exr.channels()
                if "RGB" in channels:
                    image = channels["RGB"].pixels
                elif all(c in channels for c in "RGB"):
                    image = np.stack([channels[c].pixels for c in "RGB"], axis=-1)
                else:
                    raise fail(f"{file} has no R, G, B channels (has {', '.join(channels)})")
        elif suffix in (".hdr", ".rgbe", ".pic"):
            import OpenImageIO as oiio

            reader = oiio.ImageInput.open(str(file))
            if reader is None:
                raise fail(f"could not read {file}: {oiio.geterror().strip() or 'not a Radiance HDR image'}")
            try:
                image = reader.read_image(format=oiio.FLOAT)
                if image is None:
                    raise fail(f"could not read {file}: {reader.geterror().strip() or 'truncated image'}")
            finally:
                reader.close()
        else:
            raise fail(f"{file}: unsupported image format {suffix!r} (use .exr or .hdr)")
    except SceneError:
        raise
    except Exception as e:  # noqa: BLE001
        raise fail(f"could not read {file}: {type(e).__name__}: {e}") from None
    image = np.asarray(image, dtype=np.float32)
    if image.ndim != 3 or image.shape[2] < 3:
        raise fail(f"{file}: expected an RGB image, got shape {image.shape}")
    image = np.ascontiguousarray(image[..., :3])
    if not np.all(np.isfinite(image)) or np.any(image < 0):
        raise fail(f"{file}: radiance must be finite and >= 0")
    return image
