"""The scene model: camera, materials, emitters and geometry, as the renderer needs them.

Units: metres, seconds, linear Rec. 709 RGB (see ``color``). Scenes come from files, read
by one module per format: ``toml_scene`` (this project's TOML, ``scenes/README.md``) and
``mitsuba_xml`` (Mitsuba 3 XML); ``load_scene`` picks the reader by the file's suffix.
Files a scene refers to (meshes, environment maps) are read by ``assets``.
"""

from __future__ import annotations

import functools
import math
import os
import reprlib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from . import tolerances
from .data import builtin_scene_names, builtin_scenes_dir, data_dir as find_data_dir
from .derived import DerivedCache
from .errors import SceneError
from .shapes import direction, row_times, tame, unit, unit_rows

METHODS = ("brute", "lightcuts", "coherent")

#: Largest ``max_cut`` and ``block``: the core holds cut sizes and block sides in int32.
CORE_INT_MAX = 2**31 - 1

#: Largest Blinn exponent a material may have (beyond, the lobe is a mirror to float32).
MAX_EXPONENT = 1e6

#: Largest image side, pixels, wherever a size is given (scene files, render(), the CLI).
MAX_IMAGE_SIDE = 65536

#: Most VPLs a light asks for: a light tree of k VPLs has 2k - 1 nodes, indexed in int32.
MAX_VPLS = 2**30

#: Memory a VPL takes with its share of the light trees, bytes (measured: 880 B a VPL with
#: 2 M indirect VPLs on the Cornell box; a little less here, so as to refuse only what
#: cannot fit).
BYTES_PER_VPL = 800

#: Memory a pixel's camera ray, gather point, image and maps take at least, bytes: the ray's
#: origin and direction (48, float64), its hit and gather point (~60), the image and the
#: direct light (36) and the maps (~30).
BYTES_PER_PIXEL = 150


def _physical_memory() -> int:
    """This machine's memory in bytes (0 where the system does not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 0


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

    def problem(self) -> tuple[str, str] | None:
        """The first field no render can use and what is wrong with it, or None: the one set
        of camera rules, which the scene readers apply to the cameras they build (naming
        their keys) and ``check`` to any other."""
        for name in ("width", "height"):
            value = getattr(self, name)
            if not (isinstance(value, (int, np.integer)) and not isinstance(value, bool)
                    and 1 <= value <= MAX_IMAGE_SIDE):
                return name, f"must be an integer in [1, {MAX_IMAGE_SIDE}], got {value!r}"
        fov = self.fov_deg
        if not (isinstance(fov, (int, float, np.number)) and not isinstance(fov, (bool, np.bool_)) and 0 < fov < 180):
            return "fov_deg", f"must be in (0, 180) degrees, got {fov!r}"
        vectors = {}
        for name in ("position", "look_at", "up"):
            value = getattr(self, name)
            try:
                vectors[name] = np.asarray(value, np.float64)
            except (TypeError, ValueError):
                vectors[name] = np.empty(0)
            shown = value.tolist() if isinstance(value, np.ndarray) else value
            if vectors[name].shape != (3,) or not np.all(np.isfinite(vectors[name])):
                return name, f"must be 3 finite numbers, got {shown!r}"
            if name == "position" and np.abs(vectors[name]).max() > tolerances.MAX_COORDINATE:  # (the rays' origin)
                return name, f"must lie within ±{tolerances.MAX_COORDINATE:g} m, got {shown!r}"
        forward = vectors["look_at"] - vectors["position"]
        if direction(forward) is None:
            return "look_at", f"must differ from position by at least {tolerances.ZERO_LENGTH:g} m in some coordinate"
        if not np.linalg.norm(np.cross(unit(forward), unit(vectors["up"]))) >= tolerances.ZERO_LENGTH:
            return "up", "must not be zero or parallel to the viewing direction"
        return None

    def check(self) -> None:
        """A ValueError naming the field that no render can use (``problem``), or a
        MemoryError if its pixels alone would not fit this machine."""
        problem = self.problem()
        if problem:
            raise ValueError(f"camera.{problem[0]} {problem[1]}")
        pixels = int(self.width) * int(self.height)  # (NumPy integers would wrap)
        need, have = pixels * BYTES_PER_PIXEL, _physical_memory()
        if have and need > have:
            raise MemoryError(f"{self.width}×{self.height} pixels need at least {need / 2**30:,.0f} GiB "
                              f"({BYTES_PER_PIXEL} B each), more than this machine's {have / 2**30:,.0f} GiB")

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        forward = unit(self.look_at - self.position)
        right = unit(np.cross(forward, tame(self.up)))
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
        dirs = row_times(_latlong_to_map(tt, uu, self.layout).reshape(-1, 3), self.rotation.T)
        # Exact solid angle of each texel: dphi * (cos theta0 - cos theta1).
        band = (2 * np.pi / w) * (np.cos(np.arange(h) * np.pi / h) - np.cos(np.arange(1, h + 1) * np.pi / h))
        return dirs, np.repeat(band, w)

    def lookup(self, directions: np.ndarray) -> np.ndarray:
        """Radiance (n, 3) float32 seen along world directions (n, 3) (nearest texel)."""
        h, w = self.radiance.shape[:2]
        local = row_times(directions, self.rotation)  # world -> map
        theta, u = _map_to_latlong(local, self.layout)
        row = np.clip((theta / np.pi * h).astype(np.int64), 0, h - 1)
        col = np.clip((u * w).astype(np.int64), 0, w - 1)
        return self.radiance[row, col]


def constant_environment(radiance: np.ndarray, rotation: np.ndarray, layout: str, vpls: int) -> EnvironmentMap:
    """A uniform environment of ``radiance`` (3,) as a constant lat-long map (its VPLs spread
    evenly over the sphere; ``rotation`` turns their pattern). Its 64 rows put the irradiance
    its VPLs give a plane within 6.6e-4 of π·L at 4000 VPLs, a plane facing the map's pole the
    worst (16 rows: 5.2e-3, the texel centres' quadrature)."""
    image = np.broadcast_to(np.asarray(radiance, dtype=np.float32), (64, 128, 3)).copy()
    return EnvironmentMap(image, np.asarray(rotation, dtype=np.float64), layout, vpls, "constant")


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
    """The ``[render]`` table. ``error`` is the relative threshold a (0.02 = 2%).

    ``max_cut``: a pixel's refinement stops once its cut holds this many clusters. Every cut
    starts from the root of each light tree (one a VPL kind the scene has: up to 3), so a
    ``max_cut`` below their number leaves the cuts at the roots.

    ``min_distance`` (metres) clamps the VPL singularity: a VPL nearer a point than this
    lights it as from this distance (G ≤ 1/min_distance²), in every method and bound alike,
    so that indirect VPLs near a surface light it smoothly instead of in splotches; 0: exact.

    Coherent Lightcuts: ``block`` is the side of the initial blocks in pixels, and
    ``min_block`` the narrowest a split makes: a block whose quarters would be narrower hands
    its points to per-pixel Lightcuts instead of splitting (as does one of fewer than 10
    points, the paper's rule). The paper splits down to 2×2 blocks (``min_block`` 2); a
    2×2 block's refinement costs a point about what Lightcuts' does, and 4 makes the seven
    scenes of Table I 1–6% faster (the core 4–13%; docs/core-performance.md). Either way
    every pixel meets its own criterion.
    """

    method: str = "coherent"
    error: float = 0.02
    max_cut: int = 1000
    block: int = 16
    min_block: int = 4
    seed: int = 0
    indirect_vpls: int = 0
    min_distance: float = 0.0


#: The limits of the render settings (``RenderSettings``' fields) and of ``render()``'s other
#: numbers: name -> (least, greatest or None, integer?). Real numbers reach the core as
#: float32 (at most FLOAT32_MAX); min_distance, squared there, is capped as coordinates are.
SETTING_LIMITS = {
    "error": (0, tolerances.FLOAT32_MAX, False), "max_cut": (1, CORE_INT_MAX, True),
    "block": (1, CORE_INT_MAX, True), "min_block": (1, CORE_INT_MAX, True), "indirect_vpls": (0, MAX_VPLS, True),
    "seed": (0, None, True), "width": (1, MAX_IMAGE_SIDE, True), "height": (1, MAX_IMAGE_SIDE, True),
    "workers": (1, None, True), "floor_fraction": (0, tolerances.FLOAT32_MAX, False),
    "adaptation_luminance": (0, tolerances.FLOAT32_MAX, False), "verify": (0, None, True),
    "min_distance": (0, tolerances.MAX_COORDINATE, False),
}


def check_render_settings(**values) -> None:
    """Render settings and ``render()``'s other numbers, each given by name, as a ValueError
    naming the first outside ``SETTING_LIMITS``; None is unset. The one set of rules for
    ``render()``'s keywords and the scene's own ``with_resolution``, ``vpls`` and
    ``light_trees``; a scene file's ``[render]`` table reads its numbers within the same
    limits."""
    for name, value in values.items():
        if value is None:
            continue
        lo, hi, integer = SETTING_LIMITS[name]
        # Integer settings must be integers (16.0 would reach the core, which takes int32, as a
        # TypeError); bools are not numbers here.
        types = (int, np.integer) if integer else (int, float, np.integer, np.floating)
        ok = isinstance(value, types) and not isinstance(value, bool)
        ok = ok and (integer or _finite(value)) and value >= lo and (hi is None or value <= hi)
        if not ok:
            kind = "an integer" if integer else "a finite number"
            shown = hi if hi is None or isinstance(hi, int) else f"{hi:.8g}"  # (float32's largest: 3.4028235e+38)
            limit = f">= {lo}" if hi is None else f"in [{lo}, {shown}]"
            raise ValueError(f"{name} must be {kind} {limit}, got {value!r}")


def _finite(value) -> bool:
    """Is ``value`` a finite float? (An int too large for a float is not: np.isfinite raised
    TypeError on it and math.isfinite OverflowError.)"""
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


@dataclass
class Geometry:
    """All triangles of the scene, emitters included, with per-face attributes."""

    vertices: np.ndarray  # (v, 3) float64, metres
    faces: np.ndarray  # (f, 3) int64
    face_material: np.ndarray  # (f,) int32 index into Scene.materials
    face_smooth: np.ndarray  # (f,) bool: interpolate vertex normals for shading
    face_emission: np.ndarray  # (f, 3) float32 radiance seen on the front side (emitters)
    vertex_normals: np.ndarray  # (v, 3) float64 unit (area-weighted)
    box: np.ndarray  # (2, 3) float64: the vertices' least and greatest coordinates, metres

    @functools.cached_property
    def face_normals(self) -> np.ndarray:
        """(f, 3) float64 unit normals by the right-hand rule (computed once)."""
        return triangle_normals(self.vertices[self.faces])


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
    #: Where the meshes, area lights and environment maps came from: per kind ("meshes",
    #: "area", "envmap"), one TOML table each that rebuilds it (``to_toml`` writes them).
    sources: dict | None = field(default=None, repr=False, compare=False)
    _derived: DerivedCache = field(default_factory=DerivedCache, init=False, repr=False, compare=False)

    @property
    def polygons(self) -> int:
        return len(self.geometry.faces)

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) box of the geometry and finite lights, computed once for the scene and the
        copies ``with_resolution`` makes of it (every render makes one, and on conference, 331k
        triangles, the box takes 75 ms: a copy of its own would cost each render that)."""
        return self._derived.get("bounds", None, self._bounds)[0]

    def _bounds(self) -> np.ndarray:
        box = np.concatenate([self.geometry.box] + [p.position[None] for p in self.point_lights])
        box = np.stack([box.min(axis=0), box.max(axis=0)])
        box.flags.writeable = False  # shared by every copy
        return box

    @property
    def diagonal(self) -> float:
        lo, hi = self.bounds
        return float(max(np.linalg.norm(hi - lo), tolerances.ZERO_LENGTH))

    @property
    def ray_offset(self) -> float:
        return tolerances.RAY_OFFSET_RELATIVE * self.diagonal

    def with_resolution(self, width: int | None = None, height: int | None = None) -> Scene:
        """The same scene seen at another resolution; it shares what renders derived. Both
        None: the camera's; one alone keeps the camera's aspect ratio (the other side rounded
        to the nearest pixel, halves up, at least 1; the vertical field of view is the
        camera's either way)."""
        check_render_settings(width=width, height=height)
        w, h = self.camera.width, self.camera.height
        if (width is None) != (height is None):
            given, value, made, ratio = (("width", int(width), "height", h / w) if height is None else
                                         ("height", int(height), "width", w / h))
            side = max(1, math.floor(value * ratio + 0.5))
            if side > MAX_IMAGE_SIDE:
                raise ValueError(f"{given} {value} keeps the camera's {w}x{h} aspect at {made} {side}, beyond "
                                 f"{MAX_IMAGE_SIDE}: give both sides")
            width, height = (value, side) if given == "width" else (side, value)
        cam = replace(self.camera, width=w if width is None else int(width), height=h if height is None else int(height))
        other = replace(self, camera=cam)
        other._derived = self._derived
        return other

    def tracer(self):
        """The scene's ``visibility.Tracer`` (one embree BVH over every triangle), built once."""
        return self._tracer()[0]

    def _tracer(self) -> tuple:
        """(tracer, reused): reused is True if an earlier call built it."""
        from .visibility import Tracer

        geo = self.geometry
        return self._derived.get("tracer", None, lambda: Tracer(geo.vertices, geo.faces))

    def vpls(self, seed: int | None = None, indirect_vpls: int | None = None):
        """The scene's VPLs (``vpl.VPLSet``), generated once per (seed, indirect count). Their
        arrays are read-only: renders reuse them with light trees built from them, which an
        edit in place would leave stale (each cluster's intensity is its VPLs' sum)."""
        from .vpl import generate_vpls

        key = self._vpl_key(seed, indirect_vpls)
        self._check_vpl_memory(key[1])

        def generate():
            vpls = generate_vpls(self, seed=key[0], indirect_vpls=key[1])
            for a in (vpls.kind, vpls.position, vpls.normal, vpls.intensity):
                a.flags.writeable = False
            return vpls

        return self._derived.get("vpls", key, generate)[0]

    def _check_vpl_memory(self, indirect: int) -> None:
        """A MemoryError naming the counts when the VPLs and their trees alone would exceed
        this machine's memory: past it the system's out-of-memory killer ends the process
        without a word, long before NumPy could raise."""
        count = (len(self.point_lights) + sum(a.vpls for a in self.area_lights) + len(self.directional_lights)
                 + sum(e.vpls for e in self.envmaps) + indirect)
        need, have = count * BYTES_PER_VPL, _physical_memory()
        if have and need > have:
            raise MemoryError(f"{count:,} VPLs ({indirect:,} of them indirect) need about {need / 2**30:,.0f} GiB "
                              f"({BYTES_PER_VPL} B each, with their light trees), more than this machine's "
                              f"{have / 2**30:,.0f} GiB: ask for fewer (vpls, indirect_vpls)")

    def light_trees(self, seed: int | None = None, indirect_vpls: int | None = None) -> list:
        """The light trees (``light_tree.LightTree``) of ``vpls(seed, indirect_vpls)``, one per
        VPL kind present, built once (the tree's representatives are drawn with ``seed``);
        read-only, as the VPLs."""
        return self._light_trees(seed, indirect_vpls)[0]

    def _light_trees(self, seed: int | None = None, indirect_vpls: int | None = None) -> tuple[list, bool]:
        """(trees, reused): reused is True if an earlier call built them."""
        from .light_tree import build_light_trees
        from .vpl import Float32Overflow

        key = self._vpl_key(seed, indirect_vpls)

        def build() -> list:
            vpls = self.vpls(*key)
            try:
                trees = build_light_trees(vpls, seed=key[0])
            except Float32Overflow as e:  # lights that fit float32 one by one, not together
                raise SceneError(f"{self.path or self.name}: {e}") from e
            for tree in trees:  # read-only, as the VPLs: renders reuse them, packed for the core
                for a in vars(tree).values():
                    if isinstance(a, np.ndarray):
                        a.flags.writeable = False
            return trees

        return self._derived.get("trees", key, build)

    def _vpl_key(self, seed: int | None, indirect_vpls: int | None) -> tuple[int, int]:
        """(seed, indirect VPLs): those given, else the scene's [render]; checked as render() checks them."""
        key = (self.render.seed if seed is None else seed,
               self.render.indirect_vpls if indirect_vpls is None else indirect_vpls)
        check_render_settings(seed=key[0], indirect_vpls=key[1])
        return key

    def to_toml(self, path: str | Path | None = None) -> str:
        """The scene in this project's TOML format (``scenes/README.md``): it loads to the
        same triangles, materials, lights and camera. Written to ``path`` if given (its
        file names relative to that file's folder, else absolute); returned either way."""
        from .toml_scene import scene_to_toml

        if path is not None and Path(path).suffix.lower() != ".toml":  # load_scene reads by the suffix
            raise ValueError(f"{path}: to_toml writes a .toml file; name it *.toml")
        return scene_to_toml(self, None if path is None else Path(path))

    def info(self) -> dict:
        """Polygons, VPLs per kind (before generation: the requested counts, with the keys of
        ``VPLSet.counts()``: ``oriented`` includes the ``indirect`` ones) and materials."""
        envmap_vpls = sum(e.vpls for e in self.envmaps)
        return {
            "name": self.name,
            "polygons": self.polygons,
            "resolution": [self.camera.width, self.camera.height],
            "vpls": {
                "omni": len(self.point_lights),
                "oriented": sum(a.vpls for a in self.area_lights) + self.render.indirect_vpls,
                "directional": len(self.directional_lights) + envmap_vpls,
                "indirect": self.render.indirect_vpls,
            },
            "materials": {
                m.name: {"diffuse": m.diffuse.round(4).tolist(), "specular": m.specular.round(4).tolist(),
                         "exponent": m.exponent}
                for m in self.materials
            },
        }



# --------------------------------------------------------------------------- loading
def load_scene(scene: str | Path, data_dir: str | Path | None = None, cache: bool = True, *,
               defines: dict[str, str] | None = None, area_vpls: int | None = None,
               envmap_vpls: int | None = None, indirect_vpls: int | None = None) -> Scene:
    """Load a scene file, or a built-in scene by name (``cornell``, ``conference``, ...).

    A ``.xml`` file is a Mitsuba 3 scene (``mitsuba_xml``), anything else this project's
    TOML (``toml_scene``). ``cache``: keep parsed mesh files in the on-disk mesh cache
    (``mesh_cache``) and read them from it when unchanged; False parses every file.
    Mitsuba scenes only: ``defines`` {name: value} override their ``<default>`` parameters
    (Mitsuba's ``-D``); ``area_vpls`` VPLs for all area lights together (default 1000),
    ``envmap_vpls`` for each environment map (default 4000), ``indirect_vpls`` by particle
    tracing (default 0; a TOML scene states its own in ``[render]``).
    """
    if not isinstance(scene, (str, os.PathLike)):
        raise TypeError(f"scene must be a file name, a path or a built-in scene name, got {type(scene).__name__} "
                        f"{reprlib.repr(scene)}")
    path = Path(scene)
    if not path.suffix and not path.exists():
        candidate = builtin_scenes_dir() / f"{scene}.toml"
        if not candidate.exists():
            names = ", ".join(builtin_scene_names())
            raise SceneError(f"{scene}: no such scene file or built-in scene (built-in: {names})")
        path = candidate
    if not path.is_file():
        raise SceneError(f"{path}: scene file not found")
    if path.suffix.lower() == ".xml":
        from .mitsuba_xml import read_mitsuba_scene

        return read_mitsuba_scene(path, find_data_dir(data_dir), cache=cache, defines=defines,
                                  area_vpls=area_vpls, envmap_vpls=envmap_vpls, indirect_vpls=indirect_vpls)
    # A count of 0 is given (and refused, as 10 is), not absent; an empty defines sets nothing.
    given = [k for k, v in (("defines", defines or None), ("area_vpls", area_vpls), ("envmap_vpls", envmap_vpls),
                            ("indirect_vpls", indirect_vpls)) if v is not None]
    if given:
        raise ValueError(f"{', '.join(given)} only apply to Mitsuba scenes (.xml); {path} states its own")
    from .toml_scene import read_toml_scene

    return read_toml_scene(path, find_data_dir(data_dir), cache)


class SceneParts:
    """What a scene reader gathers before the scene exists: the material table (by name)
    and the triangles of every mesh and emitter, merged into one ``Geometry`` at the end."""

    def __init__(self, file: Path):
        self.file = file
        self.materials: list[Material] = []
        self.material_index: dict[str, int] = {}
        self.parts: list[tuple] = []  # (vertices, faces, material ids, smooth, emission)
        self.sources: dict[str, list] = {"meshes": [], "area": [], "envmap": []}

    def register(self, mat: Material) -> int:
        """Index of ``mat`` in the table; a name already there keeps its first definition."""
        if mat.name in self.material_index:
            return self.material_index[mat.name]
        self.material_index[mat.name] = len(self.materials)
        self.materials.append(mat)
        return self.material_index[mat.name]

    def add(self, vertices: np.ndarray, faces: np.ndarray, material_ids: np.ndarray, smooth: bool,
            emission: np.ndarray | None, source: dict) -> None:
        """One mesh: ``vertices (v, 3)`` metres, ``faces (f, 3)``, ``material_ids (f,)``;
        ``emission (3,)``: its radiance if it is an emitter; ``source``: the TOML table that
        rebuilds it (``Scene.sources``). Meshes come before emitters, as in a TOML file."""
        if emission is None and self.sources["area"]:
            raise ValueError("SceneParts: every mesh must be added before the emitters")
        self.parts.append((vertices, faces, material_ids, smooth, emission))
        self.sources["meshes" if emission is None else "area"].append(source)

    def geometry(self) -> Geometry:
        """Every part in one ``Geometry``; degenerate triangles (relative to the diagonal) dropped."""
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
        box = coordinate_box(v)
        diag = max(np.linalg.norm(box[1] - box[0]), tolerances.ZERO_LENGTH)
        keep = area2 > 2 * tolerances.DEGENERATE_AREA_RELATIVE * diag**2
        if not np.any(keep):
            raise SceneError(f"{self.file}: every triangle of the scene is degenerate (zero area)")
        normals = np.zeros_like(v)
        for k in range(3):  # area-weighted vertex normals
            np.add.at(normals, f[keep, k], cross[keep])
        normals = unit_rows(normals)
        return Geometry(v, f[keep], np.concatenate(mats)[keep], np.concatenate(smooth)[keep],
                        np.concatenate(emission)[keep].astype(np.float32), normals, box)


def coordinate_box(points: np.ndarray) -> np.ndarray:
    """(2, 3): the least and the greatest coordinates of ``points`` (n >= 1, 3), exactly.

    Coordinates as rows: NumPy reduces a contiguous row ~8x faster than a column of (n, 3)
    (conference, 1.6M vertices: 25 ms against 130 ms)."""
    rows = np.ascontiguousarray(np.asarray(points).T)
    return np.stack([rows.min(axis=1), rows.max(axis=1)])


def triangle_normals(tri: np.ndarray) -> np.ndarray:
    """(n, 3) float64 unit normals of triangles ``tri`` (n, 3 corners, 3) by the right-hand
    rule (zero for a degenerate one)."""
    return unit_rows(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))


