"""An on-disk cache of parsed mesh files: trimesh parses a large OBJ in seconds, at every load.

An entry holds what the mesh loader returns for one file (vertices, faces and, for an OBJ,
its MTL materials and each face's material) as one ``.npz`` without pickles. It is keyed
by the file's resolved path, size and modification time, the zip member read from it,
the loader options and the versions of this package and trimesh, and it lists the files
the parse also read (an OBJ's MTL libraries, found or not) with their sizes and times: a
changed file, a changed or new MTL file, or an upgrade misses. The folder is ``$COHERENT_LIGHTCUTS_CACHE`` if set, else the platform's
user cache folder (``platformdirs``), ``meshes/`` inside it.

* Writers never leave a partial entry (``atomic.replacing``), so concurrent loads of one
  scene are safe.
* A corrupt or truncated entry (bad zip CRC, missing or inconsistent arrays, another key)
  is ignored, and the file parsed and the entry rewritten.
* A folder that cannot be written degrades to no cache, with one ``CacheWarning``.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
import zipfile
from pathlib import Path

import numpy as np

from .atomic import replacing

ENV_VAR = "COHERENT_LIGHTCUTS_CACHE"

#: Bumped whenever what an entry holds, or how the loader computes it, changes.
FORMAT = 1


class CacheWarning(UserWarning):
    """The mesh cache cannot be used (e.g. its folder is read-only); loads parse every file."""


def cache_dir() -> Path:
    """The cache's root folder: ``$COHERENT_LIGHTCUTS_CACHE`` or the user cache folder."""
    explicit = os.environ.get(ENV_VAR)
    if explicit:
        return Path(explicit).expanduser()
    import platformdirs

    return Path(platformdirs.user_cache_dir("coherent_lightcuts", appauthor=False))


_warned: set[str] = set()


def _warn_once(folder: Path, error: OSError) -> None:
    if str(folder) not in _warned:
        _warned.add(str(folder))
        warnings.warn(f"the mesh cache {folder} cannot be written ({error.strerror or error}): "
                      f"meshes are parsed at every load (set ${ENV_VAR}, or pass cache=False / --no-cache)",
                      CacheWarning, stacklevel=4)


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    def of(name):
        try:
            return version(name)
        except PackageNotFoundError:
            return None

    return {"coherent_lightcuts": of("coherent_lightcuts"), "trimesh": of("trimesh")}


class MeshCache:
    """Entries under ``folder`` (default: ``cache_dir() / "meshes"``)."""

    def __init__(self, folder: str | os.PathLike | None = None):
        self.folder = Path(folder) if folder is not None else cache_dir() / "meshes"

    def key(self, file: Path, member: str | None, options: dict) -> str:
        return json.dumps({"format": FORMAT, "file": _stat(file), "member": member, "options": options,
                           **_versions()}, sort_keys=True)

    def _path(self, key: str) -> Path:
        return self.folder / (hashlib.sha256(key.encode()).hexdigest()[:32] + ".npz")

    def get(self, key: str):
        """The loader's result (vertices, faces, mtl) stored under ``key``, or None."""
        path = self._path(key)
        try:
            with open(path, "rb") as file, np.load(file, allow_pickle=False) as entry:
                arrays = {name: entry[name] for name in entry.files}  # reads each member: checks its CRC
        except FileNotFoundError:
            return None
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError):  # corrupt or truncated
            return None
        try:
            deps = json.loads(str(arrays.pop("depends")))
        except (KeyError, ValueError):
            return None
        if [_stat(Path(d[0])) for d in deps] != deps:  # an MTL file changed, appeared or went
            return None
        return _unpack(arrays, key)

    def put(self, key: str, value, depends: list[Path] = ()) -> None:
        """Stores the loader's result (vertices, faces, mtl) under ``key``, atomically, with
        the other files the parse read (``depends``; missing ones count too)."""
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            with replacing(self._path(key), ".npz.tmp") as tmp, open(tmp, "wb") as out:
                np.savez(out, depends=np.array(json.dumps([_stat(Path(d)) for d in depends])), **_pack(value, key))
        except OSError as e:
            _warn_once(self.folder, e)


def _stat(file: Path) -> list:
    """[resolved path, size, modification time in ns], or [path, None, None] if missing."""
    path = file.resolve()
    try:
        stat = path.stat()
    except FileNotFoundError:
        return [str(path), None, None]
    return [str(path), stat.st_size, stat.st_mtime_ns]


def _pack(value, key: str) -> dict[str, np.ndarray]:
    vertices, faces, mtl = value
    arrays = {"key": np.array(key), "vertices": np.asarray(vertices, np.float64),
              "faces": np.asarray(faces, np.int64)}
    if mtl is not None:
        table, face_names = mtl
        names = sorted(table)
        index = {n: k for k, n in enumerate(names)}
        arrays.update(
            material_names=np.array(names, dtype=str),
            material_diffuse=np.array([table[n].diffuse for n in names], np.float64).reshape(-1, 3),
            material_specular=np.array([table[n].specular for n in names], np.float64).reshape(-1, 3),
            material_exponent=np.array([table[n].exponent for n in names], np.float64),
            face_material=np.array([index[n] for n in face_names], np.int32))
    return arrays


def _unpack(arrays: dict, key: str):
    """(vertices, faces, mtl) of a stored entry, or None if it is not a sound entry for ``key``."""
    from .scene import Material

    try:
        if str(arrays["key"]) != key:
            return None
        vertices, faces = arrays["vertices"], arrays["faces"]
        if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
            return None
        if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
            return None
        if "material_names" not in arrays:
            return vertices, faces, None
        names = [str(n) for n in arrays["material_names"]]
        face_material = arrays["face_material"]
        if face_material.shape != (len(faces),) or (len(faces) and not 0 <= face_material.min() <= face_material.max() < len(names)):
            return None
        table = {n: Material(n, arrays["material_diffuse"][k], arrays["material_specular"][k],
                             float(arrays["material_exponent"][k])) for k, n in enumerate(names)}
        return vertices, faces, (table, [names[k] for k in face_material])
    except (KeyError, IndexError, ValueError):
        return None
