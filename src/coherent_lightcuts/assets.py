"""Files a scene refers to: meshes (through trimesh, and the mesh cache) and radiance
images (EXR, HDR).

Both scene readers call these, so a mesh file reads the same whatever the scene format.
Errors are ``AssetError``: a ``SceneError`` that also says which key of the scene named
the file (``file`` or ``member``), for the reader to place in its own message.
"""

from __future__ import annotations

import functools
import gzip
import io
import warnings
from pathlib import Path

import numpy as np

from .errors import SceneError
from .scene import MAX_EXPONENT, Material


class AssetError(SceneError):
    """A file a scene names cannot be read; ``key``: the scene key that named it."""

    def __init__(self, key: str, message: str):
        super().__init__(message)
        self.key = key


def load_mesh_file(file: Path, member: str | None = None, cache: bool = True):
    """Vertices (v, 3) float64, faces (f, 3) int64 and, for an OBJ whose every face has an
    MTL material, ``(materials by name, the material name of each face)`` (else None).

    Any format trimesh reads; ``.gz`` is decompressed first; ``member`` names the file
    inside a ``.zip``. Read from the mesh cache when the file is unchanged since it was last
    parsed (``cache``). The one function through which every scene reads a mesh file.
    """
    from .mesh_cache import MeshCache

    _check_regular(file)
    store = MeshCache() if cache else None
    key = store.key(file, member, options={}) if store else None
    hit = store.get(key) if store else None
    if hit is not None:
        return hit
    result, depends = _parse_mesh_file(file, member)
    if store:
        store.put(key, result, depends)
    return result


def _check_regular(file: Path) -> None:
    """A folder, a pipe or a device is no mesh or image: reading one would fail, hang (a pipe
    nobody writes to) or never end (/dev/zero)."""
    if not file.is_file():
        raise AssetError("file", f"{file} is not a regular file")


@functools.cache
def _regular_files():
    """trimesh's resolver of the files beside a mesh, serving regular files only: an MTL
    library or a texture that is a pipe would hang the load (``_check_regular``; textures
    are never used here, and one that is no regular file is skipped as a missing one is)."""
    import trimesh

    class RegularFiles(trimesh.resolvers.FilePathResolver):
        def absolute(self, name: str) -> Path:
            path = super().absolute(name)
            if path.exists() and not path.is_file():
                raise ValueError(f"{path} is not a regular file")  # (get() tries the next name)
            return path

    return RegularFiles


def _parse_mesh_file(file: Path, member: str | None):
    """The loader's result, and the other files it read (an OBJ's MTL libraries)."""
    import trimesh
    from trimesh.exchange import obj as trimesh_obj

    try:
        if file.suffix.lower() == ".zip":
            if member is None:
                raise AssetError("member", f"is required to pick a file inside {file.name}")
            archive = trimesh.util.decompress(file.read_bytes(), "zip")  # read eagerly: no open handle left
            if member not in archive:
                raise AssetError("member", f"{member!r} is not in {file} (has: {', '.join(sorted(archive))})")
            data, kind = archive[member].read(), Path(member).suffix.lower().lstrip(".")
            resolver, resolver_is_folder = trimesh.resolvers.ZipResolver(archive), False
        else:
            if member is not None:
                raise AssetError("member", "only applies to .zip files")
            data, resolver = file.read_bytes(), _regular_files()(str(file))
            resolver_is_folder = True
            kind = file.suffix.lower().lstrip(".")
            if kind == "gz":
                data, kind = gzip.decompress(data), Path(file.stem).suffix.lower().lstrip(".")
            for name in _mtllibs(data) if kind == "obj" else ():
                library = file.parent / name
                if library.exists() and not library.is_file():
                    raise AssetError("file", f"{file}: its MTL library {library} is not a regular file")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if kind == "obj":
                vertices, faces, mtl = _load_obj(data, resolver, trimesh_obj, f"{file}{':' + member if member else ''}")
            else:
                mesh = trimesh.load(io.BytesIO(data), file_type=kind, force="mesh", process=False)
                vertices, faces, mtl = mesh.vertices, mesh.faces, None
            vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
            faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    except SceneError:
        raise
    except Exception as e:  # trimesh raises many types for corrupt files, few of them saying so
        suffixes = [s for s in Path(member or file.name).suffixes if s.lower() != ".gz"]
        kind = suffixes[-1].lstrip(".").upper() if suffixes else "mesh"
        raise AssetError("file", f"could not read {file}{':' + member if member else ''} as {kind} (corrupt, or not "
                                 f"{kind}? trimesh: {type(e).__name__}: {e})") from None
    if len(faces) == 0:
        raise AssetError("file", f"{file} has no triangles")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise AssetError("file", f"{file}: face indices must lie in [0, {len(vertices)}) (the vertex count), "
                      f"got [{faces.min()}, {faces.max()}]")
    # A plain OBJ's MTL libraries are files of their own (a zip's are inside the archive).
    depends = [file.parent / name for name in _mtllibs(data)] if kind == "obj" and resolver_is_folder else []
    return (vertices, faces, mtl), depends


def _load_obj(data: bytes, resolver, trimesh_obj, source: str):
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
        table = {n: mtl_material(n, raw_materials[n], source) for n in set(face_names)}
        mtl = (table, face_names)
    return np.concatenate(vertices), np.concatenate(faces), mtl


def _mtllibs(data: bytes) -> list[str]:
    names = []
    for line in data.decode("utf-8", errors="replace").splitlines():
        if line.startswith("mtllib"):
            names += line.split()[1:]
    return names


def mtl_material(name: str, m: dict, source: str = "") -> Material:
    """MTL Kd -> diffuse, Ks -> specular (clipped to [0, 1]), Ns -> Blinn exponent (≥ 0);
    every value finite (``source``, the OBJ, names the file in errors)."""
    kd = np.asarray(m.get("kd", m.get("diffuse", [0.5] * 3)), dtype=np.float64)[:3]
    ks = np.asarray(m.get("ks", m.get("specular", [0.0] * 3)), dtype=np.float64)[:3]
    ns = float(m.get("ns", 1.0) or 1.0)
    for key, value in (("Kd", kd), ("Ks", ks), ("Ns", ns)):
        if not np.all(np.isfinite(value)):  # (np.clip keeps NaN)
            raise AssetError("file", f"{source}: MTL material {name!r}: {key} must be finite, "
                                     f"got {np.ravel(value).tolist()}")
    if ns > MAX_EXPONENT:
        raise AssetError("file", f"{source}: MTL material {name!r}: Ns must be <= {MAX_EXPONENT:g}, got {ns:g}")
    return Material(name, np.clip(kd, 0, 1), np.clip(ks, 0, 1), max(ns, 0.0))


def read_radiance_image(file: Path) -> np.ndarray:
    """(h, w, 3) float32 linear radiance from an EXR (OpenEXR) or Radiance HDR (OpenImageIO)."""
    def fail(msg):
        return AssetError("file", msg)

    _check_regular(file)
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
