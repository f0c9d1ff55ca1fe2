"""The on-disk mesh cache (mesh_cache.py): hits give the parse's exact result, any change
to the file or its MTL library misses, corrupt entries are rewritten, writers never leave a
partial entry, and a read-only folder degrades to no cache with one warning."""

from __future__ import annotations

import os
import stat
import threading
import warnings

import numpy as np
import pytest

from coherent_lightcuts import assets, cli, load_scene
from coherent_lightcuts.mesh_cache import ENV_VAR, CacheWarning, MeshCache

OBJ = """mtllib two.mtl
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 0 0 1
usemtl red
f 1 2 3
f 1 3 4
usemtl blue
f 1 2 5
"""
MTL = "newmtl red\nKd 0.8 0.1 0.1\nnewmtl blue\nKd 0.1 0.1 0.8\nKs 0.5 0.5 0.5\nNs 20\n"
SCENE = """
[camera]
position = [0.5, 0.5, 3]
look_at = [0.5, 0.5, 0]
up = [0, 1, 0]
width = 8
height = 6

[[meshes]]
file = "two.obj"

[[lights]]
type = "point"
position = [0.5, 0.5, 2]
intensity = 1
"""


@pytest.fixture
def folder(tmp_path, monkeypatch):
    """A scene reading an OBJ and its MTL, and a cache folder of its own."""
    (tmp_path / "two.obj").write_text(OBJ)
    (tmp_path / "two.mtl").write_text(MTL)
    (tmp_path / "scene.toml").write_text(SCENE)
    monkeypatch.setenv(ENV_VAR, str(tmp_path / "cache"))
    return tmp_path


@pytest.fixture
def parses(monkeypatch):
    """Counts the real parses (cache misses)."""
    calls = []
    real = assets._parse_mesh_file

    def counting(*args, **kwargs):
        calls.append(args[0])
        return real(*args, **kwargs)

    monkeypatch.setattr(assets, "_parse_mesh_file", counting)
    return calls


def same_geometry(a, b) -> None:
    for name in ("vertices", "faces", "face_material", "face_smooth", "face_emission", "vertex_normals"):
        assert np.array_equal(getattr(a.geometry, name), getattr(b.geometry, name)), name
    assert [(m.name, m.diffuse.tolist(), m.specular.tolist(), m.exponent) for m in a.materials] == \
        [(m.name, m.diffuse.tolist(), m.specular.tolist(), m.exponent) for m in b.materials]


def entries(folder) -> list[str]:
    return sorted(p.name for p in (folder / "cache" / "meshes").iterdir())


def test_a_second_load_reads_the_cache_and_gives_the_parse_exactly(folder, parses):
    parsed = load_scene(folder / "scene.toml")
    cached = load_scene(folder / "scene.toml")
    assert len(parses) == 1
    same_geometry(parsed, cached)
    assert sorted(m.name for m in cached.materials) == ["blue", "red"]  # the MTL materials survive
    assert len(entries(folder)) == 1 and entries(folder)[0].endswith(".npz")
    load_scene(folder / "scene.toml", cache=False)
    assert len(parses) == 2


def test_a_changed_file_or_mtl_misses(folder, parses):
    load_scene(folder / "scene.toml")
    (folder / "two.mtl").write_text(MTL.replace("Kd 0.8 0.1 0.1", "Kd 0.2 0.7 0.1"))
    changed = load_scene(folder / "scene.toml")
    assert len(parses) == 2
    assert {m.name: m.diffuse.tolist() for m in changed.materials}["red"] == [0.2, 0.7, 0.1]
    (folder / "two.obj").write_text(OBJ.replace("v 0 0 1", "v 0 0 2"))
    moved = load_scene(folder / "scene.toml")
    assert len(parses) == 3 and moved.geometry.vertices[:, 2].max() == 2
    os.remove(folder / "two.mtl")  # the MTL gone: the faces have no materials any more
    with pytest.raises(Exception, match="material"):
        load_scene(folder / "scene.toml")
    assert len(parses) == 4


@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty", "other key"])
def test_a_corrupt_entry_is_ignored_and_rewritten(folder, parses, damage):
    good = load_scene(folder / "scene.toml")
    (name,) = entries(folder)
    path = folder / "cache" / "meshes" / name
    data = path.read_bytes()
    if damage == "truncate":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        path.write_bytes(data[:200] + bytes(len(data) - 200))  # zeros over the arrays: bad CRC
    elif damage == "empty":
        path.write_bytes(b"")
    else:  # a sound entry of another file under this name
        other = folder / "other.obj"
        other.write_text("v 0 0 0\nv 2 0 0\nv 0 2 0\nf 1 2 3\n")
        store = MeshCache()
        value, _ = assets._parse_mesh_file(other, None)
        store.put(store.key(other, None, {}), value)
        (other_entry,) = set(entries(folder)) - {name}
        os.replace(folder / "cache" / "meshes" / other_entry, path)
    again = load_scene(folder / "scene.toml")
    assert len(parses) == 2 + (damage == "other key")
    same_geometry(good, again)
    load_scene(folder / "scene.toml")
    assert len(parses) == 2 + (damage == "other key")  # rewritten: the next load hits


def test_concurrent_writers_never_expose_a_partial_entry(folder):
    """Writers store an entry again and again while a reader reads it: every read finds the
    whole entry (a writer renames a finished file into place), and no temporary file is left."""
    store = MeshCache()
    key = store.key(folder / "two.obj", None, {})
    rng = np.random.default_rng(1)
    value = (rng.random((100_000, 3)), rng.integers(0, 100_000, (150_000, 3)), None)
    store.put(key, value)
    writers = [threading.Thread(target=lambda: [store.put(key, value) for _ in range(4)]) for _ in range(3)]
    for t in writers:
        t.start()
    reads = []
    while any(t.is_alive() for t in writers) or not reads:
        reads.append(store.get(key))
    for t in writers:
        t.join()
    assert all(r is not None for r in reads), f"{sum(r is None for r in reads)} of {len(reads)} reads found a partial entry"
    vertices, faces, mtl = reads[-1]
    assert np.array_equal(vertices, value[0]) and np.array_equal(faces, value[1]) and mtl is None
    assert len(entries(folder)) == 1 and not entries(folder)[0].startswith(".")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_cache_folder_warns_once_and_loads(folder, parses):
    cache = folder / "cache"
    cache.mkdir()
    cache.chmod(stat.S_IRUSR | stat.S_IXUSR)
    try:
        with pytest.warns(CacheWarning, match="cannot be written"):
            a = load_scene(folder / "scene.toml")
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            b = load_scene(folder / "scene.toml")
    finally:
        cache.chmod(stat.S_IRWXU)
    assert len(parses) == 2
    same_geometry(a, b)


def test_an_unwritable_cache_path_warns_once_and_loads(folder, parses, monkeypatch):
    """(Also as root:) the cache folder's place is taken by a file."""
    (folder / "blocked").write_text("not a folder")
    monkeypatch.setenv(ENV_VAR, str(folder / "blocked"))
    with pytest.warns(CacheWarning, match="cannot be written") as record:
        load_scene(folder / "scene.toml")
    assert len(record) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_scene(folder / "scene.toml")
    assert len(parses) == 2


def test_cli_no_cache_parses(folder, parses, capsys):
    assert cli.main(["info", str(folder / "scene.toml")]) == 0
    assert cli.main(["info", str(folder / "scene.toml")]) == 0
    assert len(parses) == 1
    assert cli.main(["info", str(folder / "scene.toml"), "--no-cache"]) == 0
    assert len(parses) == 2
    assert cli.main(["render", str(folder / "scene.toml"), "--no-cache", "--method", "brute", "--quiet",
                     "--out", str(folder / "out.exr")]) == 0
    assert len(parses) == 3
