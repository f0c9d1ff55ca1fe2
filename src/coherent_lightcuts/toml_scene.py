"""This project's scene format: TOML files (``scenes/README.md``), read into a ``Scene``.

Every table rejects keys it does not know, naming the key and the file.
"""

from __future__ import annotations

import difflib
import json
import os
import re
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np

from . import color, shapes, tolerances
from .assets import AssetError, load_mesh_file, read_radiance_image
from .data import ENV_VAR
from .errors import SceneError
from .scene import (MAX_EXPONENT, MAX_VPLS, METHODS, SETTING_LIMITS, AreaLight, Camera,
                    DirectionalLight, EnvironmentMap, Material, PointLight, RenderSettings, Scene, SceneParts,
                    constant_environment)


def read_toml_scene(path: Path, data: Path | None, cache: bool = True) -> Scene:
    """The scene of the TOML file ``path``; ``data``: the data directory (None: not found);
    ``cache``: read mesh files through the mesh cache (``assets.load_mesh_file``)."""
    return _SceneBuilder(path, data, cache).build(_read_tables(path, ()))


def _read_tables(path: Path, extending: tuple) -> dict:
    """The tables of ``path``; with ``extends = "base.toml"``, the base's tables with this
    file's merged over them (tables key by key, any other value replaced: an array of
    tables such as [[meshes]] as a whole). A base's file names stay relative to the base."""
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise SceneError(f"{path}: not valid TOML: {e}") from None
    except ValueError as e:  # an integer of over 4,300 digits, which Python will not convert
        raise SceneError(f"{path}: cannot read: {e}") from None
    if "extends" not in raw:
        return raw
    name = raw.pop("extends")
    if not isinstance(name, str):
        raise SceneError(f"{path}: extends must be a file name (a string), got {name!r}")
    base = (path.parent / name).resolve()
    if base in extending or base == path.resolve():
        chain = (*extending, path.resolve(), base)
        raise SceneError(f"{path}: extends {name!r}: a cycle ({' -> '.join(str(p) for p in chain[chain.index(base):])})")
    if not base.is_file():
        raise SceneError(f"{path}: extends {name!r}: {base} not found")
    tables = _read_tables(base, (*extending, path.resolve()))
    for key in ("meshes", "lights"):  # a base's plain file names are relative to the base
        for table in tables.get(key, []) if isinstance(tables.get(key), list) else []:
            if isinstance(table, dict) and isinstance(table.get("file"), str) and not table["file"].startswith("data:"):
                table["file"] = str(base.parent / table["file"])
    return _merged(tables, raw)


def _merged(base: dict, over: dict) -> dict:
    out = dict(base)
    for key, value in over.items():
        out[key] = _merged(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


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

    def missing(self, key: str, why: str = "") -> SceneError:
        """``key`` is required; a key of this table not yet read that is close to it is named
        (a misspelt required key was reported missing, not misspelt)."""
        near = difflib.get_close_matches(key, [k for k in self.raw if k not in self.used], n=1, cutoff=0.7)
        return self.error(key, "is required" + (f" {why}" if why else "") + (f" (misspelt as {near[0]!r}?)" if near else ""))

    def has(self, key: str) -> bool:
        return key in self.raw

    def get(self, key: str, default=None, *, required: bool = False):
        self.used.add(key)
        if key not in self.raw:
            if required:
                raise self.missing(key)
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
        if not integer:
            self._float_sized(key, value)
        if lo is not None and value < lo:
            raise self.error(key, f"must be >= {lo}, got {value!r}")
        if hi is not None and value > hi:
            raise self.error(key, f"must be <= {hi}, got {value!r}")
        return value

    def _float_sized(self, key: str, value) -> None:
        """A number a float can hold (TOML's integers have no limit; its inf is a float)."""
        if isinstance(value, int) and abs(value) > tolerances.FLOAT64_MAX:
            raise self.error(key, f"must be a finite number, got an integer beyond float64 (about 10^{len(str(abs(value))) - 1})")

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
        unit = shapes.direction(d)
        if unit is None:
            raise self.error(key, "must be non-zero")
        return unit

    def _array(self, key: str, value, shape) -> np.ndarray:
        if not isinstance(value, list) or not _all_numbers(value):
            raise self.error(key, f"must be a list of numbers of shape {shape}, got {value!r}")
        try:
            array = np.asarray(value, dtype=np.float64)
        except OverflowError:  # an int beyond every float
            raise self.error(key, "must be a list of finite numbers (an integer exceeds float64)") from None
        except (TypeError, ValueError):
            raise self.error(key, f"must be a list of numbers of shape {shape}") from None
        if array.shape != tuple(shape) and not (shape[0] == -1 and array.shape[1:] == tuple(shape[1:])):
            raise self.error(key, f"must have shape {shape}, got {array.shape}")
        if not np.all(np.isfinite(array)):
            raise self.error(key, f"must be finite, got {value!r}")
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
            except ValueError as e:  # the message starts with the key (the name given)
                raise SceneError(f"{self.file}: {e}") from None
            rgb = np.maximum(rgb, 0.0)  # out-of-gamut spectra: clip negative lobes
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            self._float_sized(key, value)
            rgb = np.full(3, float(value))
        elif isinstance(value, list):
            rgb = self._array(key, value, (3,))
        else:
            raise self.error(key, f"must be a number, a list of 3 numbers (RGB) or a spectrum table, got {value!r}")
        if not np.all(np.isfinite(rgb)):
            raise self.error(key, f"must be finite, got {value!r}")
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


class _SceneBuilder:
    def __init__(self, path: Path, data: Path | None, cache: bool = True):
        self.path, self.data = path, data
        self.cache = cache
        self.out = SceneParts(path)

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
        if not self.out.parts:
            raise SceneError(f"{self.path}: the scene has no geometry ([[meshes]] or area lights)")
        if not any(lights.values()):
            raise SceneError(f"{self.path}: the scene has no lights ([[lights]])")
        geometry = self.out.geometry()
        return Scene(
            name=self.path.stem, path=self.path, camera=camera, materials=self.out.materials,
            geometry=geometry, point_lights=lights["point"], area_lights=lights["area"],
            directional_lights=lights["directional"], envmaps=lights["envmap"], render=render,
            data_dir=self.data, sources=self.out.sources,
        )

    # -- tables
    def _camera(self, t: _Table) -> Camera:
        cam = Camera(
            position=t.vector("position", required=True),  # (bounded by the camera rules below)
            look_at=t.vector("look_at", required=True),
            up=t.vector("up", [0.0, 1.0, 0.0]),
            fov_deg=float(t.number("fov_deg", 40.0)),
            width=t.number("width", 640, integer=True),
            height=t.number("height", 480, integer=True),
        )
        t.finish()
        problem = cam.problem()  # (the keys are the Camera's fields)
        if problem:
            raise t.error(*problem)
        return cam

    def _add_material(self, t: _Table, name: str) -> int:
        mat = Material(
            name=name,
            diffuse=t.colour("diffuse", [0.0, 0.0, 0.0], hi=1.0),
            specular=t.colour("specular", [0.0, 0.0, 0.0], hi=1.0),
            exponent=float(t.number("exponent", 1.0, lo=0.0, hi=MAX_EXPONENT)),
        )
        t.finish()
        return self.out.register(mat)

    def _render(self, t: _Table) -> RenderSettings:
        d = RenderSettings()  # the defaults
        method = t.get("method", d.method)
        if method not in METHODS:
            raise t.error("method", f"must be one of {', '.join(METHODS)}, got {method!r}")
        def setting(name: str):
            lo, hi, integer = SETTING_LIMITS[name]
            value = t.number(name, getattr(d, name), integer=integer, lo=lo, hi=hi)
            return value if integer else float(value)

        names = ("error", "max_cut", "block", "min_block", "seed", "indirect_vpls", "min_distance")
        s = RenderSettings(method=method, **{name: setting(name) for name in names})
        t.finish()
        return s

    # -- geometry
    def _shape(self, t: _Table):
        """Vertices and faces of a `file` or `shape`, plus MTL materials per face if any."""
        if t.has("file") == t.has("shape"):
            raise t.error(None, "needs exactly one of `file` or `shape`")
        fallback = t.table("fallback")
        if fallback is not None:  # built and checked even when unused: its keys are rejected at load
            spare = self._primitive(fallback)
            fallback.finish()
        if t.has("file"):
            file = self._resolve(t, t.get("file"))
            member = t.get("member")
            if file is None:  # data directory missing
                if fallback is None:
                    raise self._missing_data(t, t.raw["file"])
                return spare
            try:
                return load_mesh_file(file, member, self.cache)
            except AssetError as e:
                raise t.error(e.key, str(e)) from None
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
        if kind == "triangles":
            vertices = t.vector("vertices", required=True, shape=(-1, 3))
            faces = t.get("faces", required=True)
            if (not isinstance(faces, list) or not all(isinstance(f, list) and len(f) == 3 for f in faces)
                    or not all(isinstance(i, int) and not isinstance(i, bool) for f in faces for i in f)):
                raise t.error("faces", "must be a list of [i, j, k] vertex indices (integers)")
            try:
                faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
            except OverflowError:
                raise t.error("faces", f"must index the {len(vertices)} vertices (0-based), got an index beyond int64") from None
            if len(faces) == 0 or faces.min() < 0 or faces.max() >= len(vertices):
                raise t.error("faces", f"must index the {len(vertices)} vertices (0-based), at least one face")
            return vertices, faces, None
        if kind == "sphere":
            c = t.vector("center", required=True)
            r = t.number("radius", required=True)
            sub = t.number("subdivisions", 3, integer=True, lo=0, hi=7)
            if not r > 0:
                raise t.error("radius", f"must be > 0, got {r!r}")
            return (*shapes.sphere(c, r, sub), None)
        raise t.error("shape", f"must be quad, quads, box, sphere or triangles, got {kind!r}")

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
                state = "is not a directory" if self.data.exists() else "does not exist"
                raise t.error("file", f"{name!r} not found: the data directory {self.data} {state} "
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
        if tr is not None and tr.has("matrix"):
            if any(tr.has(k) for k in ("scale", "rotate_deg", "translate")):
                raise tr.error("matrix", "excludes scale, rotate_deg and translate")
            m = tr.vector("matrix", shape=(4, 4))
            if not np.array_equal(m[3], [0.0, 0.0, 0.0, 1.0]):
                raise tr.error("matrix", f"must be affine (last row 0, 0, 0, 1), got {m[3].tolist()}")
            det = np.linalg.det(m[:3, :3])
            if not abs(det) > 0:
                raise tr.error("matrix", "must be invertible")
            with np.errstate(over="ignore", invalid="ignore"):
                vertices = shapes.apply_matrix(vertices, m)
            tr.finish()
            if det < 0:  # mirrored: keep normals outward
                faces = faces[:, ::-1]
        elif tr is not None:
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
        if _flag(t, "flip_normals"):
            faces = faces[:, ::-1]
        return vertices, np.ascontiguousarray(faces, dtype=np.int64), mtl

    def _source(self, t: _Table) -> dict:
        """The table, with a plain file name made absolute (``data:`` names stay as they are)."""
        table = dict(t.raw)
        if isinstance(table.get("file"), str) and not table["file"].startswith("data:"):
            table["file"] = (self.path.parent / table["file"]).resolve()
        return table

    def _mesh(self, t: _Table) -> None:
        vertices, faces, mtl = self._placed(t)
        name = _material_name(t)
        smooth = _flag(t, "smooth")
        diffuse_only = _flag(t, "diffuse_only")

        def shaded(mat: Material) -> int:
            """Index of ``mat`` as this mesh shades it: with ``diffuse_only``, a glossy
            material becomes a copy without its specular lobe, named "NAME (diffuse)"."""
            if diffuse_only and mat.glossy:
                mat = replace(mat, name=f"{mat.name} (diffuse)", specular=np.zeros(3))
            return self.out.register(mat)

        if name is not None:
            if name not in self.out.material_index:
                raise t.error("material", f"{name!r} is not defined (defined: {', '.join(self.out.material_index) or 'none'})")
            ids = np.full(len(faces), shaded(self.out.materials[self.out.material_index[name]]), dtype=np.int32)
        elif mtl is not None:
            table, face_names = mtl
            index: dict[str, int] = {}
            for n in face_names:  # register in order of first use
                if n not in index:
                    index[n] = shaded(table[n])
            ids = np.array([index[n] for n in face_names], dtype=np.int32)
        else:
            raise t.missing("material", "(the mesh has no MTL materials)")
        t.finish()
        self.out.add(vertices, faces, ids, smooth, None, self._source(t))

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
            if name is not None and name not in self.out.material_index:
                raise t.error("material", f"{name!r} is not defined")
            mat = self.out.material_index[name] if name else self.out.register(Material("emitter", np.zeros(3)))
            tri = vertices[faces]
            area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
            if not np.any(area > 0):
                raise t.error("shape" if t.has("shape") else "file", "the emitter has zero area")
            lights["area"].append(AreaLight(tri[area > 0], radiance, vpls))
            self.out.add(vertices, faces, np.full(len(faces), mat, np.int32), _flag(t, "smooth"), radiance,
                         self._source(t))
        elif kind == "envmap":
            lights["envmap"].append(self._envmap(t))
        else:
            raise t.error("type", f"must be point, area, directional or envmap, got {kind!r}")
        t.finish()

    def _envmap(self, t: _Table) -> EnvironmentMap:
        layout = t.get("layout", "pbrt")
        if layout not in ("pbrt", "y-up"):
            raise t.error("layout", f"must be 'pbrt' or 'y-up', got {layout!r}")
        if t.has("rotation") and t.has("rotate_deg"):
            raise t.error("rotation", "excludes rotate_deg")
        if t.has("rotation"):
            rotation = t.vector("rotation", shape=(3, 3))
            if not shapes.is_rotation(rotation):
                raise t.error("rotation", "must be a rotation matrix (orthonormal, determinant 1)")
        else:
            rotation = shapes.rotation_matrix(t.vector("rotate_deg", [0.0, 0.0, 0.0]))
        vpls = t.number("vpls", 4000, integer=True, lo=1, hi=MAX_VPLS)
        self.out.sources["envmap"].append(self._source(t))
        if t.has("radiance") and t.has("file"):
            raise t.error("radiance", "excludes `file` (a uniform environment, or a map)")
        if not t.has("radiance") and not t.has("file"):
            raise t.missing("file", "(or `radiance`, for a uniform environment)")
        if t.has("radiance"):
            radiance = t.colour("radiance", emission=True)
            if not np.any(radiance > 0):  # envmap_vpls would refuse it at render time
                raise t.error("radiance", f"must be > 0 in some channel (a black environment lights nothing), "
                              f"got {radiance.tolist()}")
            return constant_environment(radiance, rotation, layout, vpls)
        file = self._resolve(t, t.get("file", required=True))
        if file is None:
            raise self._missing_data(t, t.raw["file"])
        scale = t.number("scale", 1.0, lo=0.0, hi=tolerances.FLOAT32_MAX)
        if scale == 0:  # a black map: envmap_vpls would refuse it at render time
            raise t.error("scale", f"must be > 0 (a black environment lights nothing), got {scale!r}")
        with np.errstate(over="ignore"):  # caught as non-finite below
            try:
                image = read_radiance_image(file) * np.float32(scale)
            except AssetError as e:
                raise t.error(e.key, str(e)) from None
        if not np.all(np.isfinite(image)):
            raise t.error("scale", f"{scale!r} takes the map's radiance beyond float32")
        return EnvironmentMap(image, rotation, layout, vpls, file.stem)


def _flag(t: _Table, key: str) -> bool:
    value = t.get(key, False)
    if not isinstance(value, bool):
        raise t.error(key, f"must be true or false, got {value!r}")
    return value


def _missing(t: _Table, key: str):
    raise t.missing(key)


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




# --------------------------------------------------------------------------- writing
def scene_to_toml(scene: Scene, path: Path | None = None) -> str:
    """``scene`` as a TOML scene file that loads to the same triangles, materials, lights
    and camera (``Scene.to_toml``): the meshes, area lights and environment maps from the
    tables recorded when it was read (``Scene.sources``), the rest from the scene itself.
    File names are written relative to ``path``'s folder (absolute if ``path`` is None)."""
    if scene.sources is None:
        raise ValueError(f"{scene.name}: the scene records no sources (it was not read from a file)")
    folder = None if path is None else path.resolve().parent
    cam = scene.camera
    out = [f"# {scene.name}, written by coherent_lightcuts (Scene.to_toml) from {scene.path}.",
           "# Units and keys: scenes/README.md.", "",
           _table("camera", {"position": cam.position, "look_at": cam.look_at, "up": cam.up,
                             "fov_deg": cam.fov_deg, "width": cam.width, "height": cam.height}, folder)]
    for m in scene.materials:
        out.append(_table(f"materials.{_key(m.name)}", {"diffuse": m.diffuse, "specular": m.specular,
                                                         "exponent": m.exponent}, folder))
    for source in scene.sources["meshes"]:
        out.append(_table("[meshes]", source, folder))
    for p in scene.point_lights:
        out.append(_table("[lights]", {"type": "point", "position": p.position, "intensity": p.intensity}, folder))
    for d in scene.directional_lights:
        out.append(_table("[lights]", {"type": "directional", "direction": d.direction,
                                       "irradiance": d.irradiance}, folder))
    for light, source in zip(scene.area_lights, scene.sources["area"]):
        table = {"type": "area", **{k: v for k, v in source.items() if k not in ("type", "radiance", "vpls")},
                 "radiance": light.radiance, "vpls": light.vpls}
        out.append(_table("[lights]", table, folder))
    for env, source in zip(scene.envmaps, scene.sources["envmap"]):
        table = {"type": "envmap", **{k: v for k, v in source.items() if k not in ("type", "vpls")}, "vpls": env.vpls}
        out.append(_table("[lights]", table, folder))
    out.append(_table("render", {f: getattr(scene.render, f) for f in scene.render.__dataclass_fields__}, folder))
    text = "\n".join(out)
    if path is not None:
        from .film import write_text

        write_text(path, text)
    return text


def _table(header: str, values: dict, folder: Path | None) -> str:
    lines = [f"[{header}]"]
    for key, value in values.items():
        lines.append(f"{_key(key)} = {_value(value, folder, top=True)}")
    return "\n".join(lines) + "\n"


def _key(name: str) -> str:
    return name if re.fullmatch(r"[A-Za-z0-9_-]+", name) else json.dumps(name)


def _value(value, folder: Path | None, top: bool = False) -> str:
    """One TOML value: a JSON string is a TOML basic string; floats by ``repr`` (exact);
    long arrays of arrays one row per line."""
    if isinstance(value, Path):
        value = str(value if folder is None else _relative(value, folder))
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return repr(float(value))
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_value(v, folder)}" for k, v in value.items()) + " }"
    if isinstance(value, (list, tuple)):
        items = [_value(v, folder) for v in value]
        if top and len(items) > 4 and all(isinstance(v, (list, tuple, np.ndarray)) for v in value):
            return "[\n" + "".join(f"  {item},\n" for item in items) + "]"
        return "[" + ", ".join(items) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def _relative(file: Path, folder: Path) -> Path:
    """``file`` relative to ``folder`` if it lies inside it, else as it is (absolute)."""
    try:
        relative = Path(os.path.relpath(file, folder))
    except ValueError:  # another drive (Windows)
        return file
    return file if relative.parts[:1] == ("..",) else relative
