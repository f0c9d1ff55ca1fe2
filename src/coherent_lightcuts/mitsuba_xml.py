"""Mitsuba 3 XML scenes, read with the standard library into a ``Scene`` (no Mitsuba needed).

The semantics are Mitsuba 3's: its parser (``src/core/parser.cpp``) and the plugins named
here. What is read:

* the file: ``<scene version>`` (a file older than 2.0 gets Mitsuba's upgrade: camelCase
  names become snake_case), ``<default>`` and ``$name`` substitution (``defines`` override
  the defaults: ``-D name=value`` on the command line), ``<include>``, ``<path>``, ``id``,
  ``<ref>``, ``<alias>``; properties ``float``, ``integer``, ``boolean``, ``string``,
  ``point``, ``vector``, ``rgb``, ``spectrum`` and ``transform`` (``translate``,
  ``rotate``, ``scale``, ``lookat``, ``matrix``, each left-multiplied in document order);
* ``sensor`` ``perspective`` (``fov`` with ``fov_axis`` x, y, smaller, larger or
  diagonal, or ``focal_length``; ``to_world``) and its ``film``'s ``width``, ``height``;
* ``shape`` ``obj``, ``ply``, ``rectangle``, ``cube``, ``sphere``, ``disk`` with
  ``to_world``, ``flip_normals``, ``face_normals`` and a nested or referenced ``bsdf`` and
  area ``emitter``;
* ``bsdf`` ``diffuse``, ``twosided``, and ``plastic``, ``roughplastic``, ``conductor``,
  ``roughconductor``, approximated by this project's material (``mitsuba_bsdf`` states
  how);
* ``emitter`` ``area``, ``point``, ``directional``, ``envmap`` (EXR or HDR), ``constant``.

Colours: ``rgb`` as given; a ``spectrum`` becomes RGB as in Mitsuba's RGB variants
(``color``: emission XYZ / ∫ȳ, reflectance under D65; a single-valued spectrum is grey,
or on an emitter that multiple of XYZ (1, 1, 1)).

Conventions where the two renderers differ. Lengths are the file's units, read as
metres (radiance does not depend on the unit). Every surface reflects on both sides here:
Mitsuba's one-sided BSDFs are black from behind, which shows only where a back face is
both seen and lit. Vertex normals of smooth meshes are computed (area-weighted), not read
from the file. A sphere is an icosphere on it and a disk a polygon of its area. The field of
view is kept as the vertical one of the film's aspect when another resolution is
rendered. An environment map's rows are bands of θ here (pbrt's convention); Mitsuba 3.9
takes them as samples at θ = πj/(H − 1), at most half a row away. Area lights become ``area_vpls`` VPLs in all, shared in proportion to their
power; each environment map ``envmap_vpls``.

Ignored, with one warning each: integrators, samplers, reconstruction filters, the
sensor's clipping planes and unreferenced textures. Anything else that would change the
image and is not supported (a texture on a BSDF, a spot light, a dielectric, ...) is a
``SceneError`` naming the element, its id, its file and its line.
"""

from __future__ import annotations

import math
import re
import reprlib
import warnings
import xml.parsers.expat
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import color, shapes, tolerances
from .assets import AssetError, load_mesh_file, read_radiance_image
from .errors import SceneError, SceneWarning
from .mitsuba_bsdf import blinn_exponent, conductor_material, plastic_material
from .scene import (MAX_IMAGE_SIDE, MAX_VPLS, AreaLight, Camera, DirectionalLight, EnvironmentMap, Material, PointLight,
                    RenderSettings, Scene, SceneParts, constant_environment)

#: Roughness α standing for the delta lobe of a smooth ``conductor`` or ``plastic``: a Blinn
#: lobe of exponent 2/α² − 2 = 19998. (A VPL's reflection in a perfect mirror is a point of
#: no area: no VPL renderer can show it, so the mirror is made slightly glossy.)
SMOOTH_ALPHA = 0.01

#: Deepest ``<include>`` nesting, as Mitsuba's ``max_include_depth``.
MAX_INCLUDE_DEPTH = 15

#: A ``disk`` is a regular polygon of this many sides (scaled to the disk's area); a
#: ``sphere`` an icosphere of this many subdivisions (5120 triangles: its area 0.12% short).
DISK_SEGMENTS = 128
SPHERE_SUBDIVISIONS = 4

#: Default VPL counts: all area lights together, and each environment map.
AREA_VPLS = 1000
ENVMAP_VPLS = 4000

_OBJECT_TAGS = {"scene", "sensor", "film", "sampler", "integrator", "rfilter", "shape", "bsdf", "emitter",
                "texture", "medium", "phase", "volume"}
_VALUE_TAGS = {"float", "integer", "boolean", "string", "point", "vector", "rgb", "spectrum"}
#: A transform whose smallest singular value is below this fraction of its largest is singular
#: up to the rounding of its entries (a rank-2 matrix written in decimals has ~1e-17).
SINGULAR = 1e-12

_TRANSFORM_OPS = {"translate", "rotate", "scale", "lookat", "matrix"}
_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")

#: Mitsuba's named indices of refraction (``include/mitsuba/render/ior.h``: Hecht, Optics).
IOR = {"vacuum": 1.0, "helium": 1.000036, "hydrogen": 1.000132, "air": 1.000277, "carbon dioxide": 1.00045,
       "water": 1.3330, "acetone": 1.36, "ethanol": 1.361, "carbon tetrachloride": 1.461, "glycerol": 1.4729,
       "benzene": 1.501, "silicone oil": 1.52045, "bromine": 1.661, "water ice": 1.31, "fused quartz": 1.458,
       "pyrex": 1.470, "acrylic glass": 1.49, "polypropylene": 1.49, "bk7": 1.5046, "sodium chloride": 1.544,
       "amber": 1.55, "pet": 1.5750, "diamond": 2.419}


def read_mitsuba_scene(path: Path, data: Path | None = None, *, cache: bool = True, defines: dict | None = None,
                       area_vpls: int | None = None, envmap_vpls: int | None = None,
                       indirect_vpls: int | None = None) -> Scene:
    """The scene of the Mitsuba 3 XML file ``path``.

    defines : {name: value} strings, as Mitsuba's ``-D name=value``; they override ``<default>``
    area_vpls : VPLs of all area lights together (default 1000), shared in proportion to power
    envmap_vpls : VPLs of each environment map (default 4000)
    indirect_vpls : indirect VPLs by particle tracing, the scene's ``render.indirect_vpls``
        (default 0: direct light only; Mitsuba's integrator is not read)
    cache : read mesh files through the mesh cache (``assets.load_mesh_file``)
    ``data`` is only recorded: Mitsuba resolves files relative to the scene file.
    """
    for name, value, lo in (("area_vpls", area_vpls, 1), ("envmap_vpls", envmap_vpls, 1),
                            ("indirect_vpls", indirect_vpls, 0)):  # (0 indirect: direct light only)
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer))
                                  or not lo <= value <= MAX_VPLS):
            raise ValueError(f"{name} must be an integer in [{lo}, {MAX_VPLS}], got {value!r}")
    defines = {} if defines is None else dict(defines)
    for name, value in defines.items():
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_]+", name) or not isinstance(value, str):
            raise ValueError(f"defines: {name!r}={value!r}: names are letters, digits and _, values strings")
    parser = _Parser(path, defines)
    root = parser.parse_file(path, depth=0)
    parser.resolve_references()
    unused = sorted(set(defines) - parser.used)
    if unused:
        warnings.warn(f"{path}: unused parameters: {', '.join(f'{k}={defines[k]}' for k in unused)}",
                      SceneWarning, stacklevel=3)
    builder = _Builder(path, root, parser.resolver, data, area_vpls or AREA_VPLS, envmap_vpls or ENVMAP_VPLS, cache,
                       RenderSettings(indirect_vpls=int(indirect_vpls or 0)))
    return builder.build()


# --------------------------------------------------------------------------- XML elements
@dataclass
class _Element:
    """One XML element: its tag, attributes, where it is, and its child elements."""

    tag: str
    attrs: dict
    file: Path
    line: int
    depth: int = 0  # elements above it, through the files that include its file
    children: list = field(default_factory=list)

    def describe(self) -> str:
        keys = [k for k in ("type", "id", "name") if k in self.attrs]
        return "<" + " ".join([self.tag] + [f'{k}="{self.attrs[k]}"' for k in keys]) + ">"

    def error(self, message: str) -> SceneError:
        return SceneError(f"{self.file}:{self.line}: {self.describe()}: {message}")


#: Deepest nesting of elements, counted through includes (a scene's is a few levels: shape,
#: bsdf, twosided...; the reader recurses element by element).
MAX_NESTING = 64


def _read_xml(file: Path, base: int = 0) -> _Element:
    """The root element of ``file``, every element with its line number (expat); ``base``:
    the depth of the element that includes the file."""
    try:  # (a regular file: load_scene and _named_file see to it)
        data = file.read_bytes()
    except OSError as e:
        raise SceneError(f"{file}: cannot read: {e.strerror or e}") from None
    parser = xml.parsers.expat.ParserCreate()
    stack: list[_Element] = []
    roots: list[_Element] = []

    def start(tag, attrs):
        element = _Element(tag, dict(attrs), file, parser.CurrentLineNumber, base + len(stack))
        if element.depth >= MAX_NESTING:
            raise element.error(f"elements nested more than {MAX_NESTING} deep (counting through includes)")
        (stack[-1].children if stack else roots).append(element)
        stack.append(element)

    parser.StartElementHandler = start
    parser.EndElementHandler = lambda tag: stack.pop()
    try:
        parser.Parse(data, True)
    except xml.parsers.expat.ExpatError as e:
        raise SceneError(f"{file}:{e.lineno}: not well-formed XML: {xml.parsers.expat.errors.messages[e.code]} "
                         f"(column {e.offset + 1})") from None
    return roots[0]


# --------------------------------------------------------------------------- parsing
@dataclass
class _Value:
    """A property: ``kind`` is its tag (float, rgb, ..., transform), ``object`` or ``ref``."""

    kind: str
    value: object
    element: _Element


@dataclass(eq=False)
class _Object:
    """An object element (shape, bsdf, ...): its named properties and unnamed children."""

    tag: str
    type: str
    id: str | None
    element: _Element
    version: tuple = (3, 0, 0)  # of the file it is in
    props: dict = field(default_factory=dict)  # name -> _Value
    children: list = field(default_factory=list)  # unnamed _Value of kind object / ref
    members: list = field(default_factory=list)  # every object / ref _Value, named or not, in order
    used: set = field(default_factory=set)
    referenced: bool = False

    def error(self, message: str) -> SceneError:
        return self.element.error(message)


class _Parser:
    """The XML files of one scene into a tree of ``_Object``: substitution, includes,
    references, in document order as Mitsuba's parser goes."""

    def __init__(self, main: Path, defines: dict):
        self.params = dict(defines)
        self.used: set[str] = set()
        self.ids: dict[str, _Object] = {}
        self.refs: list[tuple[_Object, str | None, _Value]] = []
        self.resolver = [main.resolve().parent]  # folders searched for relative file names

    def parse_file(self, file: Path, depth: int, parent: _Object | None = None, base: int = 0) -> _Object | None:
        """The root object of ``file``; an included ``<scene>``'s children go to ``parent``
        (``base``: the including element's depth)."""
        root = _read_xml(file, base)
        if "version" not in root.attrs:
            raise root.error("the root element needs a version attribute (e.g. version=\"3.0.0\")")
        self._substitute(root)
        version = _version(root)
        if parent is not None and root.tag == "scene":
            self._children(root, parent, version, depth)
            return None
        if root.tag not in _OBJECT_TAGS:
            raise root.error("the root element must be an object such as <scene>")
        obj = self._object(root, version, is_root=True)  # an included file's root too, as in Mitsuba
        self._children(root, obj, version, depth)
        return obj

    def resolve_references(self) -> None:
        """``<ref id>`` to the objects (references may point forward, as in Mitsuba)."""
        for parent, name, value in self.refs:
            target = self.ids.get(value.value)
            if target is None:
                raise value.element.error(f'no object has id="{value.value}"')
            target.referenced = True
            resolved = _Value("object", target, value.element)
            if name is None:
                parent.children[_index(parent.children, value)] = resolved
            else:
                parent.props[name] = resolved
            parent.members[_index(parent.members, value)] = resolved

    # -- elements
    def _children(self, element: _Element, parent: _Object, version, depth: int) -> None:
        for child in element.children:
            self._substitute(child)
            self._node(child, parent, version, depth)
        if version < (2, 0, 0) and parent.type == "diffuse" and "diffuse_reflectance" in parent.props:
            parent.props["reflectance"] = parent.props.pop("diffuse_reflectance")  # Mitsuba's upgrade

    def _node(self, el: _Element, parent: _Object, version, depth: int) -> None:
        tag = el.tag
        name = el.attrs.get("name")
        if name is not None and version < (2, 0, 0):
            name = _snake_case(name)
        if tag in _OBJECT_TAGS or (tag == "spectrum" and "type" in el.attrs):
            obj = self._object(el, version)
            self._attach(parent, name, _Value("object", obj, el))
            self._children(el, obj, version, depth)
        elif tag in _VALUE_TAGS:
            if el.children:
                raise el.children[0].error(f"may not appear inside <{tag}>")
            self._set(parent, name, _Value(tag, _parse_value(el, self.resolver), el))
        elif tag == "transform":
            _check_attributes(el, required={"name"})
            for op in el.children:
                self._substitute(op)
            self._set(parent, name, _Value("transform", _parse_transform(el), el))
        elif tag == "ref":
            _check_attributes(el, required={"id"}, optional={"name"})
            value = _Value("ref", el.attrs["id"], el)
            self._attach(parent, name, value)
            self.refs.append((parent, name, value))
        elif tag == "include":
            self._include(el, parent, depth)
        elif tag == "default":
            _check_attributes(el, required={"name", "value"})
            if not el.attrs["name"]:
                raise el.error("name must not be empty")
            self.params.setdefault(el.attrs["name"], el.attrs["value"])
        elif tag == "alias":
            _check_attributes(el, required={"id", "as"})
            if el.attrs["as"] in self.ids:
                raise el.error(f'id "{el.attrs["as"]}" already exists')
            if el.attrs["id"] not in self.ids:
                raise el.error(f'no object has id="{el.attrs["id"]}" (yet)')
            self.ids[el.attrs["as"]] = self.ids[el.attrs["id"]]
        elif tag == "path":
            _check_attributes(el, required={"value"})
            if parent.tag != "scene":
                raise el.error("<path> may only appear in the root <scene>")
            folder = Path(el.attrs["value"])
            if not folder.is_absolute():
                folder = el.file.resolve().parent / folder
            if not folder.is_dir():
                raise el.error(f"folder {folder} not found")
            self.resolver.insert(0, folder)
        elif tag in _TRANSFORM_OPS:
            raise el.error("a transform operation may only appear inside <transform>")
        else:
            raise el.error("unknown element")

    def _object(self, el: _Element, version, is_root: bool = False) -> _Object:
        if is_root:  # a file's root: its version, and a type unless it is the <scene>
            required = {"version"} if el.tag == "scene" else {"version", "type"}
            _check_attributes(el, required=required, optional={"type", "id", "name"})
        else:
            _check_attributes(el, required={"type"}, optional={"id", "name"})
        obj = _Object(el.tag, el.attrs.get("type", el.tag), el.attrs.get("id"), el, version)
        if obj.id is not None:
            if obj.id in self.ids:
                before = self.ids[obj.id].element
                raise el.error(f'duplicate id (also at {before.file}:{before.line})')
            self.ids[obj.id] = obj
        return obj

    def _attach(self, parent: _Object, name: str | None, value: _Value) -> None:
        if name is None:
            parent.children.append(value)
        else:
            self._set(parent, name, value)
        parent.members.append(value)

    def _set(self, parent: _Object, name: str | None, value: _Value) -> None:
        if name is None:
            raise value.element.error("needs a name attribute")
        if name in parent.props:
            raise value.element.error(f'{parent.element.describe()} already has a property "{name}" '
                                      f"(line {parent.props[name].element.line})")
        parent.props[name] = value

    def _include(self, el: _Element, parent: _Object, depth: int) -> None:
        _check_attributes(el, required={"filename"}, optional={"name"})
        if depth + 1 >= MAX_INCLUDE_DEPTH:
            raise el.error(f"includes nest deeper than {MAX_INCLUDE_DEPTH} (an include cycle?)")
        file = _named_file(el, self.resolver, "included file")
        try:
            obj = self.parse_file(file, depth + 1, parent, base=el.depth)
        except SceneError as e:
            raise SceneError(f"{e}\n  (included from {el.file}:{el.line})") from None
        if obj is not None:
            self._attach(parent, el.attrs.get("name"), _Value("object", obj, el))

    def _substitute(self, el: _Element) -> None:
        """``$name`` in every attribute, longest names first; ``\\$`` is a literal ``$``."""
        for key, value in el.attrs.items():
            if "$" not in value:
                continue
            for name in sorted(self.params, key=len, reverse=True):
                pattern = r"(?<!\\)\$" + re.escape(name)
                if re.search(pattern, value):
                    self.used.add(name)
                    value = re.sub(pattern, lambda m, v=self.params[name]: v, value)
            missing = re.search(r"(?<!\\)\$([A-Za-z0-9_]*)", value)
            if missing:
                raise el.error(f"undefined parameter ${missing.group(1)} in {key}=\"{el.attrs[key]}\" "
                               "(define it with <default> or -D)")
            el.attrs[key] = value.replace("\\$", "$")


def _index(values: list, value: _Value) -> int:
    return next(k for k, v in enumerate(values) if v is value)


def _version(root: _Element) -> tuple:
    m = re.fullmatch(r"\s*(\d+)(?:\.(\d+))?(?:\.(\d+))?\s*", root.attrs["version"])
    if not m:
        raise root.error(f'invalid version "{root.attrs["version"]}"')
    return tuple(int(g or 0) for g in m.groups())


def _snake_case(name: str) -> str:
    """Mitsuba's upgrade of names from files older than 2.0: fovAxis -> fov_axis."""
    return re.sub(r"(?<=[a-z0-9])([A-Z])", r"_\1", name).lower()


def _check_attributes(el: _Element, required=frozenset(), optional=frozenset()) -> None:
    for key in el.attrs:
        if key not in required and key not in optional:
            raise el.error(f'unexpected attribute "{key}"')
    for key in required:
        if key not in el.attrs:
            raise el.error(f'needs the attribute "{key}"')


def _named_file(el: _Element, resolver: list[Path], what: str) -> Path:
    """The file of ``el``'s ``filename`` attribute (an include's, a spectrum's): beside the file
    that names it, then in the ``<path>`` folders, as Mitsuba's file resolver looks."""
    folders = [el.file.resolve().parent, *resolver]
    file = _resolve(el.attrs["filename"], folders)
    if file is None:
        raise el.error(f'{what} "{el.attrs["filename"]}" not found (looked in '
                       f"{', '.join(map(str, dict.fromkeys(folders)))})")
    if not file.is_file():  # a pipe would hang the read, a device never end it
        raise el.error(f"{file}: not a regular file")
    return file


def _resolve(name: str, folders: list[Path]) -> Path | None:
    path = Path(name)
    if path.is_absolute():
        return path if path.exists() else None
    for folder in folders:
        if (folder / path).exists():
            return (folder / path).resolve()
    return None


# --------------------------------------------------------------------------- values
def _numbers(el: _Element, text: str, what: str) -> list[float]:
    """The numbers of a Mitsuba list ("1, 2, 3" or "1 2 3"), finite."""
    tokens = [t for t in re.split(r"[,\s]+", text.strip()) if t]
    for t in tokens:
        if not _NUMBER.fullmatch(t):
            raise el.error(f'{what}: "{t}" is not a number')
    values = [float(t) for t in tokens]
    if not all(math.isfinite(v) for v in values):
        raise el.error(f"{what}: must be finite, got {reprlib.repr(text)}")  # (a long literal, shortened)
    return values


def _parse_value(el: _Element, resolver: list[Path]):
    """A value element; a spectrum's ``filename`` is looked up as an include's is (beside the
    file that names it, then in the ``<path>`` folders of ``resolver``)."""
    tag = el.tag
    if tag == "spectrum":
        _check_attributes(el, required={"name"}, optional={"value", "filename"})
        if ("value" in el.attrs) == ("filename" in el.attrs):
            raise el.error('needs exactly one of "value" and "filename"')
        if "filename" in el.attrs:
            return _spectrum_file(el, resolver)
        return _spectrum(el, el.attrs["value"])
    if tag in ("point", "vector"):
        return _vector3(el, {"name"}, default=0.0, required_xyz=True)
    _check_attributes(el, required={"name", "value"})
    text = el.attrs["value"]
    if tag == "float":
        if not _NUMBER.fullmatch(text.strip()):
            _bad(el, text, "a number")
        return _numbers(el, text, "value")[0]
    if tag == "integer":
        if not re.fullmatch(r"\s*[+-]?\d+\s*", text):
            _bad(el, text, "an integer")
        digits = text.strip().lstrip("+-").lstrip("0")
        # Mitsuba's integers are int64 (and Python refuses int() of over 4,300 digits)
        if len(digits) > 19 or not -2**63 <= int(text) < 2**63:
            raise el.error(f"integer {text.strip()[:24]}{'...' if len(text.strip()) > 24 else ''} "
                           f"is beyond int64's range")
        return int(text)
    if tag == "boolean":
        if text.strip().lower() not in ("true", "false"):
            _bad(el, text, "true or false")
        return text.strip().lower() == "true"
    if tag == "rgb":
        values = _numbers(el, text, "value")
        if len(values) not in (1, 3):
            raise el.error(f"needs one or three values, got {len(values)}")
        return np.array(values * 3 if len(values) == 1 else values, dtype=np.float64)
    return text  # string


def _bad(el: _Element, text: str, what: str):
    raise el.error(f'value "{text}" is not {what}')


def _vector3(el: _Element, names: set, default: float, required_xyz: bool = False,
             optional=frozenset()) -> np.ndarray:
    """x/y/z attributes, or ``value`` with one or three numbers (Mitsuba's expand_value_to_xyz)."""
    _check_attributes(el, required=names, optional={"x", "y", "z", "value"} | set(optional))
    if "value" in el.attrs:
        if any(k in el.attrs for k in "xyz"):
            raise el.error('give "value" or "x"/"y"/"z", not both')
        values = _numbers(el, el.attrs["value"], "value")
        if len(values) not in (1, 3):
            raise el.error(f"value needs one or three numbers, got {len(values)}")
        return np.array(values * 3 if len(values) == 1 else values, dtype=np.float64)
    if required_xyz and not all(k in el.attrs for k in "xyz"):
        raise el.error('needs "x", "y" and "z" (or "value")')
    out = []
    for k in "xyz":
        if k not in el.attrs:
            out.append(default)
        elif not _NUMBER.fullmatch(el.attrs[k].strip()):
            _bad(el, el.attrs[k], "a number")
        else:
            out += _numbers(el, el.attrs[k], k)
    return np.array(out, dtype=np.float64)


@dataclass(frozen=True)
class _Spectrum:
    """Wavelengths (nm) and values, or one value (a uniform spectrum: ``wavelengths`` None)."""

    wavelengths: tuple | None
    values: tuple


def _spectrum(el: _Element, text: str) -> _Spectrum:
    tokens = [t for t in re.split(r"[,\s]+", text.strip()) if t]
    if len(tokens) == 1 and ":" not in tokens[0]:
        return _Spectrum(None, tuple(_numbers(el, tokens[0], "value")))
    wl, values = [], []
    for t in tokens:
        pair = t.split(":")
        if len(pair) != 2:
            raise el.error(f'"{t}" is not a wavelength:value pair')
        wl += _numbers(el, pair[0], "wavelength")
        values += _numbers(el, pair[1], "value")
    return _spectrum_checked(el, wl, values)


def _spectrum_file(el: _Element, resolver: list[Path]) -> _Spectrum:
    file = _named_file(el, resolver, "spectrum file")
    try:
        lines = file.read_text(encoding="utf-8").splitlines()
    except OSError as e:
        raise el.error(f"cannot read {file}: {e.strerror or e}") from None
    wl, values = [], []
    for k, line in enumerate(lines, 1):
        line = line.split("#")[0].strip()
        if line:
            pair = _numbers(el, line, f"{file.name} line {k}")
            if len(pair) != 2:
                raise el.error(f"{file} line {k}: expected a wavelength and a value")
            wl.append(pair[0])
            values.append(pair[1])
    return _spectrum_checked(el, wl, values)


def _spectrum_checked(el: _Element, wl: list, values: list) -> _Spectrum:
    if len(wl) < 2:
        raise el.error("a spectrum needs at least two wavelength:value pairs (or one value)")
    if any(b <= a for a, b in zip(wl, wl[1:])):
        raise el.error("wavelengths must increase")
    return _Spectrum(tuple(wl), tuple(values))


# --------------------------------------------------------------------------- transforms
def _parse_transform(el: _Element) -> np.ndarray:
    """(4, 4) float64 object-to-world matrix: each operation left-multiplies (Mitsuba)."""
    m = np.eye(4)
    for op in el.children:
        if op.tag == "translate":
            t = np.eye(4)
            t[:3, 3] = _vector3(op, set(), default=0.0)
        elif op.tag == "scale":
            t = np.diag([*_vector3(op, set(), default=1.0), 1.0])
        elif op.tag == "rotate":
            axis = _vector3(op, {"angle"}, default=0.0)
            if not np.any(axis):
                raise op.error("the rotation axis must not be zero")
            angle = _numbers(op, op.attrs["angle"], "angle")
            if len(angle) != 1:
                raise op.error("angle must be one number (degrees)")
            t = rotation(axis, angle[0])
        elif op.tag == "lookat":
            _check_attributes(op, required={"origin", "target"}, optional={"up"})
            points = {}
            for k in ("origin", "target", "up"):
                points[k] = np.array(_numbers(op, op.attrs[k], k)) if k in op.attrs else np.zeros(3)
                if points[k].shape != (3,):
                    raise op.error(f"{k} needs three numbers, got {len(points[k])}")
            t = look_at(points["origin"], points["target"], points["up"], op)
        elif op.tag == "matrix":
            _check_attributes(op, required={"value"})
            values = _numbers(op, op.attrs["value"], "value")
            if len(values) not in (9, 16):
                raise op.error(f"a matrix needs 9 or 16 values, got {len(values)}")
            t = np.eye(4)
            n = 4 if len(values) == 16 else 3
            t[:n, :n] = np.reshape(values, (n, n))  # row-major
        else:
            raise op.error("unexpected inside <transform> (translate, rotate, scale, lookat, matrix)")
        m = t @ m
    if not np.all(np.isfinite(m)):
        raise el.error("the transform is not finite")
    if not np.array_equal(m[3], [0.0, 0.0, 0.0, 1.0]):  # (else its last row was ignored)
        raise el.error(f"a projective transform is not supported (its last row must be 0 0 0 1, got "
                       f"{' '.join(f'{x:g}' for x in m[3])})")
    sv = np.linalg.svd(m[:3, :3], compute_uv=False)  # (a shape flattened to no area would vanish unsaid)
    if not sv[2] > SINGULAR * sv[0]:
        raise el.error(f"the transform is singular (a scale of 0, or a matrix of rank < 3: singular values "
                       f"{' '.join(f'{x:.3g}' for x in sv)})")
    return m


def rotation(axis: np.ndarray, degrees: float) -> np.ndarray:
    """(4, 4) rotation by ``degrees`` about ``axis``, counter-clockwise looking down the axis.

    As Mitsuba (Dr.Jit's ``rotate``), the axis is *not* normalised: a non-unit axis gives
    Mitsuba's (non-rigid) matrix too.
    """
    s, c = math.sin(math.radians(degrees)), math.cos(math.radians(degrees))
    x, y, z = axis
    m = np.eye(4)
    m[:3, :3] = [[x * x * (1 - c) + c, x * y * (1 - c) - z * s, x * z * (1 - c) + y * s],
                 [x * y * (1 - c) + z * s, y * y * (1 - c) + c, y * z * (1 - c) - x * s],
                 [x * z * (1 - c) - y * s, y * z * (1 - c) + x * s, z * z * (1 - c) + c]]
    return m


def look_at(origin: np.ndarray, target: np.ndarray, up: np.ndarray, el: _Element | None = None) -> np.ndarray:
    """(4, 4) camera-to-world of Mitsuba's ``lookat``: columns left = up × dir, up' = dir ×
    left, dir, origin (so image x, which grows toward −left, is along dir × up)."""
    direction = shapes.unit(target - origin)
    if not np.any(up):  # Mitsuba makes one up: coordinate_system(dir)
        up = shapes.tangents(direction)[0]
    left = shapes.unit(np.cross(shapes.tame(up), direction))
    if not (np.any(direction) and np.any(left)):
        raise (el.error("invalid lookat: target equals origin, or up is along the view")
               if el else SceneError("invalid lookat"))
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = left, np.cross(direction, left), direction, origin
    return m


# --------------------------------------------------------------------------- building the scene
class _Builder:
    def __init__(self, path: Path, root: _Object, resolver: list[Path], data: Path | None, area_vpls: int,
                 envmap_vpls: int, cache: bool, render: RenderSettings):
        self.path, self.root, self.resolver, self.data, self.cache = path, root, resolver, data, cache
        self.render = render
        self.area_vpls, self.envmap_vpls = area_vpls, envmap_vpls
        self.out = SceneParts(path)
        self.materials: dict[int, int] = {}  # id(bsdf object) -> material index
        self.warned: set = set()
        self.emitting: list[tuple] = []  # (vertices, faces, material, radiance, shape) of area lights
        self.lights = {"point": [], "directional": [], "envmap": []}

    def build(self) -> Scene:
        root = self.root
        if root.tag != "scene":
            raise root.error("the root element must be <scene>")
        sensors = []
        for name, value in root.props.items():
            if value.kind != "object":
                raise value.element.error("the scene takes objects (sensor, shape, emitter, ...), not values")
        for value in root.members:
            obj = value.value
            if obj.tag == "sensor":
                sensors.append(obj)
            elif obj.tag == "shape":
                self._shape(obj)
            elif obj.tag == "emitter":
                if obj.type == "area":
                    if not obj.referenced:
                        raise obj.error("an area emitter must belong to a shape (nest it in, or <ref> it from, one)")
                else:
                    self._emitter(obj)
            elif obj.tag in ("bsdf", "texture", "spectrum"):
                if not obj.referenced and obj.tag != "bsdf":
                    self._warn(obj, "ignored: no BSDF uses it")
            elif obj.tag == "integrator":
                self._warn(obj, "ignored: this renderer sums the VPLs of the scene's emitters (direct light; "
                                "indirect light with load_scene(..., indirect_vpls=N) or --indirect-vpls N)")
            elif obj.tag in ("sampler", "rfilter", "film"):
                self._warn(obj, "ignored outside a <sensor>")
            else:
                raise obj.error("not supported (it would change the image)")
        if not sensors:
            raise SceneError(f"{self.path}: the scene has no <sensor>")
        for extra in sensors[1:]:
            self._warn(extra, "ignored: only the first sensor is rendered")
        camera = self._sensor(sensors[0])
        area_lights = self._area_lights()
        if not self.out.parts:
            raise SceneError(f"{self.path}: the scene has no shapes")
        if not (area_lights or any(self.lights.values())):
            raise SceneError(f"{self.path}: the scene has no emitters")
        return Scene(name=self.path.stem, path=self.path, camera=camera, materials=self.out.materials,
                     geometry=self.out.geometry(), point_lights=self.lights["point"], area_lights=area_lights,
                     directional_lights=self.lights["directional"], envmaps=self.lights["envmap"],
                     render=self.render, data_dir=self.data, sources=self.out.sources)

    def _warn(self, obj: _Object, message: str, key=None) -> None:
        """One warning per kind of thing ignored, per scene."""
        key = key or (obj.tag, obj.type)
        if key not in self.warned:
            self.warned.add(key)
            el = obj.element
            warnings.warn(f"{el.file}:{el.line}: {el.describe()}: {message}", SceneWarning, stacklevel=2)

    # -- properties
    def _get(self, obj: _Object, name: str, kinds: tuple) -> _Value | None:
        obj.used.add(name)
        value = obj.props.get(name)
        if value is not None and value.kind not in kinds:
            what = "a texture" if value.kind == "object" else f"<{value.kind}>"
            raise value.element.error(f"{obj.element.describe()} (line {obj.element.line}): {name} must be "
                                      f"{' or '.join(f'<{k}>' for k in kinds)}, not {what}"
                                      + (" (textures are not supported)" if value.kind == "object" else ""))
        return value

    def _number(self, obj, name, default=None, *, lo=None, hi=None, integer=False, open_lo=False):
        value = self._get(obj, name, ("integer",) if integer else ("float", "integer"))
        if value is None:
            return default
        v = value.value
        if (lo is not None and (v < lo or (open_lo and v == lo))) or (hi is not None and v > hi):
            raise value.element.error(f"{name} must be {'>' if open_lo else '>='} {lo}"
                                      + (f" and <= {hi}" if hi is not None else "") + f", got {v}")
        return v

    def _bool(self, obj, name, default):
        value = self._get(obj, name, ("boolean",))
        return default if value is None else value.value

    def _string(self, obj, name, default=None):
        value = self._get(obj, name, ("string",))
        return default if value is None else value.value

    def _transform(self, obj, name="to_world") -> np.ndarray | None:
        value = self._get(obj, name, ("transform",))
        return None if value is None else value.value

    def _point(self, obj, name, default=None) -> np.ndarray | None:
        value = self._get(obj, name, ("point", "vector"))
        return default if value is None else value.value

    def _colour(self, obj, name, default, kind: str) -> np.ndarray:
        """RGB of a colour property: ``kind`` reflectance (clipped to [0, 1] from spectra, as
        Mitsuba, and must lie in [0, 1] when given as RGB), emission or ior (unbounded)."""
        value = self._get(obj, name, ("rgb", "spectrum", "float", "integer"))
        if value is None:
            return np.full(3, float(default))
        v = value.value
        if value.kind in ("float", "integer"):
            rgb = np.full(3, float(v))
        elif value.kind == "rgb":
            rgb = np.asarray(v, dtype=np.float64)
        elif v.wavelengths is None:  # uniform: on an emitter Mitsuba takes XYZ = (v, v, v)
            rgb = v.values[0] * color.xyz_to_rgb(np.ones(3)) if kind == "emission" else np.full(3, v.values[0])
        else:
            convert = color.emission_to_rgb if kind == "emission" else color.reflectance_to_rgb
            try:
                rgb = convert(list(v.wavelengths), list(v.values), name)
            except ValueError as e:
                raise value.element.error(str(e)) from None
            rgb = np.clip(rgb, 0.0, 1.0) if kind == "reflectance" else np.maximum(rgb, 0.0)  # Mitsuba clamps
        if np.any(rgb < 0) or (kind == "reflectance" and np.any(rgb > 1)):
            raise value.element.error(f"{name} must lie in {'[0, 1]' if kind == 'reflectance' else '[0, inf)'} "
                                      f"in every channel, got {rgb.tolist()}")
        if np.any(rgb > tolerances.FLOAT32_MAX):
            raise value.element.error(f"{name} exceeds float32: {rgb.tolist()}")
        return rgb

    def _ior(self, obj, name, default: str) -> float:
        value = self._get(obj, name, ("float", "integer", "string"))
        if value is None:
            return IOR[default]
        if value.kind == "string":
            if value.value.lower() not in IOR:
                raise value.element.error(f'unknown index of refraction "{value.value}" '
                                          f"(known: {', '.join(IOR)})")
            return IOR[value.value.lower()]
        if value.value <= 0:
            raise value.element.error(f"{name} must be > 0, got {value.value}")
        return float(value.value)

    def _file(self, obj, name="filename") -> Path:
        value = self._get(obj, name, ("string",))
        if value is None:
            raise obj.error(f'needs <string name="{name}">')
        file = _resolve(value.value, self.resolver)
        if file is None:
            raise value.element.error(f'file "{value.value}" not found (looked in '
                                      f"{', '.join(map(str, self.resolver))})")
        return file

    def _nested(self, obj: _Object, tag: str) -> list[_Object]:
        """Objects of ``tag`` among ``obj``'s unnamed children and object properties."""
        found = []
        for value in obj.members:
            if value.value.tag == tag:
                found.append(value.value)
        for name, value in obj.props.items():
            if value.kind == "object" and value.value.tag == tag:
                obj.used.add(name)
        return found

    def _finish(self, obj: _Object, allowed_children=(), silent=(), warn=()) -> None:
        """Every property must have been read; ``silent`` ones change nothing here, ``warn``
        ones are ignored with a warning; unnamed children must be of ``allowed_children``."""
        for value in obj.children:
            if value.value.tag not in allowed_children:
                child = value.value
                raise child.error(f"not supported inside {obj.element.describe()} (line {obj.element.line})")
        for name, value in obj.props.items():
            if name in obj.used or name in silent:
                continue
            if name in warn:
                self._warn(obj, f"{name} ignored", key=(obj.tag, obj.type, name))
                continue
            if value.kind == "object" and value.value.tag in allowed_children:
                continue
            raise value.element.error(f"{obj.element.describe()} (line {obj.element.line}): "
                                      f"property {name} is not supported")

    # -- sensor
    def _sensor(self, obj: _Object) -> Camera:
        if obj.type != "perspective":
            raise obj.error(f'sensor type "{obj.type}" is not supported (perspective is)')
        films = self._nested(obj, "film")
        if len(films) > 1:
            raise films[1].error("a sensor has one film")
        width, height = self._film(films[0]) if films else (768, 576)  # Mitsuba's default film
        for sampler in self._nested(obj, "sampler"):
            self._warn(sampler, "ignored: one gather point per pixel, through its centre")
        m = self._transform(obj)
        m = np.eye(4) if m is None else m
        rot = m[:3, :3]
        if not np.allclose(rot.T @ rot, np.eye(3), atol=tolerances.ROTATION):
            raise obj.error("to_world must be a rotation and a translation (Mitsuba refuses scale factors too)")
        if np.linalg.det(rot) < 0:
            raise obj.error("to_world mirrors the image (its determinant is negative): not supported")
        for name in ("principal_point_offset_x", "principal_point_offset_y"):
            if self._number(obj, name, 0.0) != 0.0:
                raise obj.props[name].element.error("an off-centre principal point is not supported")
        aspect = width / height
        fov_x = self._fov_x(obj, aspect)
        fov_y = math.degrees(2 * math.atan(math.tan(math.radians(fov_x) / 2) / aspect))
        self._finish(obj, allowed_children=("film", "sampler"), silent=("focus_distance", "shutter_open",
                                                                         "shutter_close"),
                     warn=("near_clip", "far_clip"))
        position = m[:3, 3].copy()
        up = rot[:, 1] / np.abs(rot[:, 1]).max()  # as the TOML reader stores it: to_toml round-trips
        camera = Camera(position=position, look_at=position + rot[:, 2], up=up, fov_deg=fov_y, width=width,
                        height=height)
        problem = camera.problem()  # (the film and the field of view were checked: its placement)
        if problem:
            raise obj.error(f"the camera's {problem[0]} {problem[1]}")
        return camera

    def _fov_x(self, obj: _Object, aspect: float) -> float:
        """Horizontal field of view in degrees (Mitsuba's ``parse_fov``, src/render/sensor.cpp)."""
        if "fov" in obj.props and "focal_length" in obj.props:
            raise obj.error("give fov or focal_length, not both")
        axis = self._string(obj, "fov_axis", "x").lower()  # read either way: without fov it does nothing
        if "fov" in obj.props:
            fov = self._number(obj, "fov", lo=0.0, open_lo=True)
        else:  # a focal length on a 36 x 24 mm film, along its diagonal (default 50mm)
            text = self._string(obj, "focal_length", "50mm")
            m = re.fullmatch(r"\s*(\d+\.?\d*|\.\d+)\s*(mm)?\s*", text)
            if not m or float(m.group(1)) <= 0:
                raise obj.props["focal_length"].element.error(f'focal_length "{text}" is not of the form 50mm')
            fov, axis = 2 * math.degrees(math.atan(math.hypot(36, 24) / (2 * float(m.group(1))))), "diagonal"
        if axis == "smaller":
            axis = "y" if aspect > 1 else "x"
        elif axis == "larger":
            axis = "x" if aspect > 1 else "y"
        half = math.tan(math.radians(fov) / 2)
        if axis == "x":
            fov_x = fov
        elif axis == "y":
            fov_x = math.degrees(2 * math.atan(half * aspect))
        elif axis == "diagonal":
            fov_x = math.degrees(2 * math.atan(half / math.sqrt(1 + 1 / aspect**2)))
        else:
            raise obj.props["fov_axis"].element.error(f'fov_axis "{axis}" must be x, y, smaller, larger or diagonal')
        if not 0 < fov_x < 180:
            raise obj.error(f"the horizontal field of view must lie in (0, 180) degrees, got {fov_x}")
        return fov_x

    def _film(self, obj: _Object) -> tuple[int, int]:
        if obj.type not in ("hdrfilm",):
            raise obj.error(f'film type "{obj.type}" is not supported (hdrfilm is)')
        width = self._number(obj, "width", 768, lo=1, hi=MAX_IMAGE_SIDE, integer=True)
        height = self._number(obj, "height", 576, lo=1, hi=MAX_IMAGE_SIDE, integer=True)
        crop = (self._number(obj, "crop_offset_x", 0, integer=True), self._number(obj, "crop_offset_y", 0, integer=True),
                self._number(obj, "crop_width", width, integer=True),
                self._number(obj, "crop_height", height, integer=True))
        if crop != (0, 0, width, height):
            raise obj.error("a crop window is not supported")
        for rfilter in self._nested(obj, "rfilter"):
            self._warn(rfilter, "ignored: each pixel is its centre's gather point, unfiltered")
        self._finish(obj, allowed_children=("rfilter",),
                     silent=("pixel_format", "component_format", "file_format", "banner", "sample_border",
                             "compensate"))
        return width, height

    # -- shapes
    def _shape(self, obj: _Object) -> None:
        m = self._transform(obj)
        m = np.eye(4) if m is None else m
        flip = self._bool(obj, "flip_normals", False)
        smooth, file = False, None
        if obj.type in ("obj", "ply"):
            file = self._file(obj)
            smooth = not self._bool(obj, "face_normals", False)
            try:
                vertices, faces, _ = load_mesh_file(file, None, self.cache)  # MTL: Mitsuba ignores it too
            except AssetError as e:
                raise obj.props["filename"].element.error(str(e)) from None
            silent = ("flip_tex_coords",)
        elif obj.type == "rectangle":
            vertices, faces = shapes.quads([[[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]])
            silent = ()
        elif obj.type == "cube":
            vertices, faces = shapes.box([-1.0, -1.0, -1.0], [1.0, 1.0, 1.0])
            silent = ("face_normals",)  # flat either way
        elif obj.type == "disk":
            vertices, faces = shapes.disk(DISK_SEGMENTS)
            silent = ()
        elif obj.type == "sphere":
            centre = self._point(obj, "center", np.zeros(3))
            radius = self._number(obj, "radius", 1.0, lo=0.0, open_lo=True)
            vertices, faces = shapes.sphere(np.zeros(3), 1.0, SPHERE_SUBDIVISIONS)
            to_centre = np.eye(4)
            to_centre[:3, 3] = centre
            m = m @ to_centre @ np.diag([radius, radius, radius, 1.0])  # as Mitsuba's sphere.cpp
            smooth, silent = True, ()
        else:
            raise obj.error(f'shape type "{obj.type}" is not supported '
                            "(obj, ply, rectangle, cube, sphere, disk are)")
        with np.errstate(over="ignore", invalid="ignore"):
            vertices = shapes.apply_matrix(vertices, m)
        faces = np.asarray(faces, dtype=np.int64)
        if (np.linalg.det(m[:3, :3]) < 0) != flip:  # Mitsuba: a mirror or flip_normals reverses the winding
            faces = np.ascontiguousarray(faces[:, ::-1])
        if file is not None:  # the TOML reader applies the same matrix and winding rule
            source = {"file": file} if np.array_equal(m, np.eye(4)) else {"file": file, "transform": {"matrix": m.tolist()}}
            if flip:
                source["flip_normals"] = True
        else:
            source = {"shape": "triangles", "vertices": vertices.tolist(), "faces": faces.tolist()}
        if not np.all(np.isfinite(vertices)) or (len(vertices) and np.abs(vertices).max() > tolerances.MAX_COORDINATE):
            raise obj.error(f"vertices must be finite and within ±{tolerances.MAX_COORDINATE:g} after to_world")
        bsdfs, emitters = self._nested(obj, "bsdf"), self._nested(obj, "emitter")
        if len(bsdfs) > 1:
            raise bsdfs[1].error("a shape has one BSDF")
        if len(emitters) > 1:
            raise emitters[1].error("a shape has one emitter")
        self._finish(obj, allowed_children=("bsdf", "emitter"), silent=(*silent, "silhouette_sampling_weight"))
        material = self._material(bsdfs[0] if bsdfs else None)
        ids = np.full(len(faces), material, np.int32)
        source.update(material=self.out.materials[material].name, smooth=smooth)
        if emitters:
            emitter = emitters[0]
            if emitter.type != "area":
                raise emitter.error(f'a shape\'s emitter must be "area", not "{emitter.type}"')
            radiance = self._colour(emitter, "radiance", 1.0, "emission")
            self._finish(emitter, silent=("sampling_weight",))
            self.emitting.append((vertices, faces, ids, smooth, radiance, obj, source))
        else:
            self.out.add(vertices, faces, ids, smooth, None, source)

    def _area_lights(self) -> list[AreaLight]:
        """The emitting shapes, added after every other shape (the order a TOML file gives
        its meshes and lights), with ``area_vpls`` VPLs shared in proportion to power."""
        lights, power = [], []
        for vertices, faces, ids, smooth, radiance, obj, source in self.emitting:
            tri = vertices[faces]
            area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
            if not np.any(area > 0):
                raise obj.error("the emitter has zero area")
            self.out.add(vertices, faces, ids, smooth, radiance, source)
            lights.append((tri[area > 0], radiance))
            power.append(float(color.luminance(radiance)) * area.sum())
        if not lights:
            return []
        counts = _shares(np.array(power), self.area_vpls)
        return [AreaLight(tri, radiance, int(n)) for (tri, radiance), n in zip(lights, counts)]

    # -- materials
    def _material(self, obj: _Object | None) -> int:
        if obj is None:  # Mitsuba's default BSDF
            return self.out.register(Material("default (diffuse 0.5)", np.full(3, 0.5)))
        if id(obj) not in self.materials:
            self.materials[id(obj)] = self.out.register(self._bsdf(obj, _material_name(obj)))
        return self.materials[id(obj)]

    def _bsdf(self, obj: _Object, name: str) -> Material:
        kind = obj.type
        if kind == "diffuse":
            mat = Material(name, self._colour(obj, "reflectance", 0.5, "reflectance"))
        elif kind == "twosided":
            inner = self._nested(obj, "bsdf")
            if not inner or len(inner) > 2:
                raise obj.error("twosided needs one nested BSDF (or two, front and back)")
            mats = [self._bsdf(b, name) for b in inner]
            if len(mats) == 2 and not _same_material(*mats):
                raise obj.error("different front and back BSDFs: surfaces here reflect alike on both sides")
            mat = mats[0]
            self._finish(obj, allowed_children=("bsdf",))
            return mat
        elif kind in ("plastic", "roughplastic"):
            if "eta" in obj.props:
                eta = self._number(obj, "eta", lo=0.0, open_lo=True)
            else:
                eta = self._ior(obj, "int_ior", "polypropylene") / self._ior(obj, "ext_ior", "air")
            if eta == 1:
                raise obj.error("the interior and exterior indices of refraction must differ")
            alpha = self._alpha(obj) if kind == "roughplastic" else self._smooth(obj)
            mat = plastic_material(name, self._colour(obj, "diffuse_reflectance", 0.5, "reflectance"),
                                   self._colour(obj, "specular_reflectance", 1.0, "reflectance"), eta, alpha,
                                   self._bool(obj, "nonlinear", False))
        elif kind in ("conductor", "roughconductor"):
            preset = self._string(obj, "material", "none")
            if preset.lower() != "none":
                raise obj.props["material"].element.error(
                    f'conductor preset "{preset}" is not supported: give eta and k (as <rgb> or <spectrum>)')
            eta = self._colour(obj, "eta", 0.0, "ior")
            k = self._colour(obj, "k", 1.0, "ior")
            alpha = self._alpha(obj) if kind == "roughconductor" else self._smooth(obj)
            mat = conductor_material(name, eta, k, self._colour(obj, "specular_reflectance", 1.0, "reflectance"), alpha)
        else:
            raise obj.error(f'bsdf type "{kind}" is not supported '
                            "(diffuse, twosided, plastic, roughplastic, conductor, roughconductor are)")
        self._finish(obj, silent=("sample_visible",))
        return mat

    def _alpha(self, obj: _Object) -> float:
        distribution = self._string(obj, "distribution", "beckmann").lower()
        if distribution not in ("beckmann", "ggx"):
            raise obj.props["distribution"].element.error(f'distribution "{distribution}" must be beckmann or ggx')
        if "alpha_u" in obj.props or "alpha_v" in obj.props:
            if "alpha" in obj.props:
                raise obj.error("give alpha or alpha_u/alpha_v, not both")
            au = self._number(obj, "alpha_u", None, lo=0.0, open_lo=True)
            av = self._number(obj, "alpha_v", None, lo=0.0, open_lo=True)
            if au is None or av is None:
                raise obj.error("give both alpha_u and alpha_v")
            if au != av:
                raise obj.error(f"anisotropic roughness (alpha_u {au} != alpha_v {av}) is not supported")
            alpha = au
        else:
            alpha = self._number(obj, "alpha", 0.1, lo=0.0, open_lo=True)
        if alpha > 1.0:  # e = 2/α² − 2 < 0: no Blinn lobe; exponent 0 is the broadest one
            self._warn(obj, f"alpha {alpha:g} > 1 is rougher than a Blinn lobe can be: taken as 1 (exponent 0)",
                       key="alpha > 1")
            alpha = 1.0
        return max(float(alpha), SMOOTH_ALPHA)

    def _smooth(self, obj: _Object) -> float:
        self._warn(obj, f"its delta lobe is approximated by a glossy one (alpha {SMOOTH_ALPHA}, Blinn exponent "
                        f"{blinn_exponent(SMOOTH_ALPHA):g}): VPLs cannot be seen in a perfect mirror")
        return SMOOTH_ALPHA

    # -- emitters
    def _emitter(self, obj: _Object) -> None:
        kind = obj.type
        silent = ("sampling_weight",)
        if kind == "point":
            position = self._point(obj, "position")
            m = self._transform(obj)
            if position is not None and m is not None:
                raise obj.error("give position or to_world, not both")
            position = m[:3, 3].copy() if m is not None else (np.zeros(3) if position is None else position)
            if np.abs(position).max() > tolerances.MAX_COORDINATE:
                raise obj.error(f"position must lie within ±{tolerances.MAX_COORDINATE:g}")
            self.lights["point"].append(PointLight(position, self._colour(obj, "intensity", 1.0, "emission")))
        elif kind == "directional":
            direction = self._point(obj, "direction")
            m = self._transform(obj)
            if direction is not None and m is not None:
                raise obj.error("give direction or to_world, not both")
            direction = m[:3, 2] if m is not None else (np.array([0.0, 0.0, 1.0]) if direction is None else direction)
            along = shapes.direction(direction)  # Mitsuba's points along propagation
            if along is None:
                raise obj.error("the direction must not be zero")
            toward = -along
            self.lights["directional"].append(DirectionalLight(toward, self._colour(obj, "irradiance", 1.0, "emission")))
        elif kind in ("envmap", "constant"):
            self.lights["envmap"].append(self._environment(obj))
            silent = (*silent, "mis_compensation")
        elif kind == "spot":
            raise obj.error("spot lights are not supported: this renderer has no spot VPLs")
        else:
            raise obj.error(f'emitter type "{kind}" is not supported '
                            "(area on a shape, point, directional, envmap, constant are)")
        self._finish(obj, silent=silent)

    def _environment(self, obj: _Object) -> EnvironmentMap:
        """An ``envmap`` (lat-long, Mitsuba's frame: +y up, u = atan2(x, −z)/2π) or a
        ``constant`` environment, as this project's "y-up" map (u = 1/2 + atan2(x, −z)/2π):
        the two differ by a half turn about y, folded into the rotation."""
        m = self._transform(obj)
        rot = np.eye(3) if m is None else m[:3, :3]
        if not shapes.is_rotation(rot):
            raise obj.error("to_world of an environment must be a rotation")
        rotation = rot @ np.diag([-1.0, 1.0, -1.0])
        if obj.type == "constant":
            radiance = self._colour(obj, "radiance", 1.0, "emission")
            if not np.any(radiance > 0):  # envmap_vpls would refuse it at render time
                raise obj.props["radiance"].element.error(f"radiance must be > 0 in some channel (a black "
                                                          f"environment lights nothing), got {radiance.tolist()}")
            self.out.sources["envmap"].append({"radiance": radiance.tolist(), "layout": "y-up",
                                               "rotation": rotation.tolist()})
            return constant_environment(radiance, rotation, "y-up", self.envmap_vpls)
        if "bitmap" in obj.props:
            raise obj.props["bitmap"].element.error("a bitmap object is not supported (give filename)")
        file = self._file(obj)
        scale = self._number(obj, "scale", 1.0, lo=0.0, open_lo=True)  # 0: a black map, lighting nothing
        try:
            image = read_radiance_image(file)
        except AssetError as e:
            raise obj.props["filename"].element.error(str(e)) from None
        with np.errstate(over="ignore"):
            image = image * np.float32(scale)
        if not np.all(np.isfinite(image)):
            raise obj.props["scale"].element.error(f"scale {scale} takes the radiance beyond float32")
        self.out.sources["envmap"].append({"file": file, "scale": float(scale), "layout": "y-up",
                                           "rotation": rotation.tolist()})
        return EnvironmentMap(image, rotation, "y-up", self.envmap_vpls, file.stem)


def _material_name(obj: _Object) -> str:
    return obj.id or f"{obj.type} ({obj.element.file.name}:{obj.element.line})"


def _same_material(a: Material, b: Material) -> bool:
    return (np.array_equal(a.diffuse, b.diffuse) and np.array_equal(a.specular, b.specular)
            and a.exponent == b.exponent)


def _shares(weights: np.ndarray, total: int) -> np.ndarray:
    """``total`` split in proportion to ``weights`` (largest remainders), at least 1 each."""
    n = len(weights)
    if weights.sum() <= 0:
        weights = np.ones(n)
    exact = weights / weights.sum() * max(total, n)
    counts = np.maximum(np.floor(exact).astype(np.int64), 1)
    left = max(total, n) - counts.sum()
    if left > 0:
        counts[np.argsort(-(exact - np.floor(exact)), kind="stable")[:left]] += 1
    return counts
