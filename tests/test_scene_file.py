"""Scene files: every bad input is a SceneError naming the file and the key; good files load
with the right triangles, normals and transforms (scenes/README.md is the specification)."""

from __future__ import annotations

import gzip
import os
import re
from pathlib import Path

import numpy as np
import pytest

from coherent_lightcuts import data as data_module
from coherent_lightcuts import scene as scene_module
from coherent_lightcuts.errors import SceneError
from coherent_lightcuts.scene import load_scene
from pipe_reads import load_beside

# ----------------------------------------------------------------------------- a good scene
CAMERA = """[camera]
position = [0, 0, 3]
look_at = [0, 0, 0]
width = 40
height = 30
"""
MATERIALS = """[materials.white]
diffuse = 0.8
"""
MESH = """[[meshes]]
shape = "quad"
corners = [[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]
material = "white"
"""
LIGHT = """[[lights]]
type = "point"
position = [0, 0, 1]
intensity = 1.0
"""
AREA_LIGHT = """[[lights]]
type = "area"
shape = "quad"
corners = [[-0.5, -0.5, 1], [-0.5, 0.5, 1], [0.5, 0.5, 1], [0.5, -0.5, 1]]
radiance = 1.0
vpls = 16
"""


def scene_text(top="", camera=CAMERA, materials=MATERIALS, meshes=MESH, lights=LIGHT, render=""):
    """A scene file; every part can be replaced. Top-level keys must precede the tables."""
    return "\n".join([top, camera, materials, meshes, lights, render])


def mesh_file(name: str, extra: str = "") -> str:
    """A [[meshes]] table reading ``name`` (no material: an OBJ's MTL may supply them)."""
    return f'[[meshes]]\nfile = "{name}"\n{extra}\n'


def write(folder: Path, text: str, name: str = "scene.toml") -> Path:
    path = folder / name
    path.write_text(text, encoding="utf-8")
    return path


def load(tmp_path: Path, text: str, data_dir=None):
    return load_scene(write(tmp_path, text), data_dir=data_dir)


def scene_error(tmp_path: Path, text: str, *culprits: str, data_dir=None) -> str:
    """Load ``text`` and check the SceneError names the scene file and every culprit."""
    path = write(tmp_path, text)
    with pytest.raises(SceneError) as info:
        load_scene(path, data_dir=data_dir)
    message = str(info.value)
    assert str(path) in message, message
    for culprit in culprits:
        assert culprit in message, f"{culprit!r} not in {message!r}"
    return message


def ascii_ply(vertices, faces) -> str:
    head = (f"ply\nformat ascii 1.0\nelement vertex {len(vertices)}\nproperty float x\nproperty float y\n"
            f"property float z\nelement face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    return head + "".join(" ".join(str(c) for c in v) + "\n" for v in vertices) + \
        "".join(f"3 {a} {b} {c}\n" for a, b, c in faces)


QUAD_V = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]
QUAD_F = [[0, 1, 2], [0, 2, 3]]


def test_the_base_scene_loads(tmp_path):
    """The mutations below start from this file: it must be good."""
    scene = load(tmp_path, scene_text())
    assert scene.polygons == 2
    assert len(scene.point_lights) == 1
    assert scene.camera.width == 40 and scene.camera.height == 30
    assert scene.name == "scene"


# ----------------------------------------------------------------------------- TOML itself
def test_malformed_toml(tmp_path):
    scene_error(tmp_path, "[camera\nposition = [0, 0, 3]\n", "not valid TOML", "line 1")


def test_truncated_file_is_invalid_toml(tmp_path):
    full = scene_text()
    cut = full[: len(full) // 2]
    scene_error(tmp_path, cut, "not valid TOML")


@pytest.mark.parametrize("fraction", [0.1, 0.25, 0.4, 0.5, 0.6, 0.75, 0.9])
def test_truncated_file_anywhere_is_a_scene_error(tmp_path, fraction):
    """Wherever a valid file is cut, loading it fails cleanly, naming the file."""
    full = scene_text(materials=MATERIALS + "specular = 0.1\nexponent = 20\n", lights=LIGHT + AREA_LIGHT,
                      render="[render]\nseed = 1\nerror = 0.01\n")
    scene_error(tmp_path, full[: int(len(full) * fraction)])


def test_file_that_is_not_utf8(tmp_path):
    path = tmp_path / "scene.toml"
    path.write_bytes(scene_text().encode() + b"\n# \xff\xfe\n")
    with pytest.raises(SceneError, match="not valid TOML") as info:
        load_scene(path)
    assert str(path) in str(info.value)


def test_missing_scene_file(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(SceneError, match="not found") as info:
        load_scene(path)
    assert str(path) in str(info.value)


def test_scene_path_that_is_a_folder(tmp_path):
    folder = tmp_path / "folder.toml"
    folder.mkdir()
    with pytest.raises(SceneError, match="not found") as info:
        load_scene(folder)
    assert str(folder) in str(info.value)


@pytest.mark.parametrize("scene", [5, None, ["cornell"]])
def test_a_scene_that_is_not_a_name_or_path_is_a_type_error(scene):
    with pytest.raises(TypeError, match=rf"^scene must be a file name, a path or a built-in scene name, got {type(scene).__name__}"):
        load_scene(scene)


# ----------------------------------------------------------------------------- unknown keys
@pytest.mark.parametrize("parts, where", [
    ({"top": "bogus = 1"}, "scene.bogus"),
    ({"camera": CAMERA + "zoom = 2\n"}, "camera.zoom"),
    ({"materials": MATERIALS + "shiny = 1\n"}, "materials.white.shiny"),
    ({"meshes": MESH + "colour = 1\n"}, "meshes[0].colour"),
    ({"lights": LIGHT + "power = 3\n"}, "lights[0].power"),
    ({"lights": LIGHT + AREA_LIGHT + "power = 3\n"}, "lights[1].power"),
    ({"render": "[render]\nmethod = 'brute'\nspeed = 1\n"}, "render.speed"),
    ({"meshes": MESH + "transform = { scale = 2, shear = 1 }\n"}, "meshes[0].transform.shear"),
    ({"lights": AREA_LIGHT + "transform = { rotate = [0, 0, 0] }\n"}, "lights[0].transform.rotate"),
    ({"materials": "[materials.white]\ndiffuse = { wavelengths_nm = [400, 700], values = [0.5, 0.5], unit = 1 }\n"},
     "materials.white.diffuse.unit"),
])
def test_unknown_key(tmp_path, parts, where):
    scene_error(tmp_path, scene_text(**parts), where, "unknown key")


def test_unknown_key_in_a_fallback(tmp_path, monkeypatch):
    monkeypatch.delenv(data_module.ENV_VAR, raising=False)
    monkeypatch.chdir(tmp_path)  # no data directory: the fallback is used
    meshes = mesh_file("data:nope.ply", 'material = "white"\n'
                       'fallback = { shape = "box", min = [0, 0, 0], max = [1, 1, 1], junk = 1 }')
    scene_error(tmp_path, scene_text(meshes=meshes), "meshes[0].fallback.junk", "unknown key")


def test_unknown_key_in_a_fallback_whose_file_is_found(tmp_path):
    (tmp_path / "m.ply").write_text(ascii_ply(QUAD_V, QUAD_F))
    meshes = mesh_file("m.ply", 'material = "white"\nfallback = { shape = "quad", bogus = 1, '
                       "corners = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]] }")
    scene_error(tmp_path, scene_text(meshes=meshes), "meshes[0].fallback.bogus", "unknown key")


def test_several_unknown_keys_are_all_named(tmp_path):
    scene_error(tmp_path, scene_text(camera=CAMERA + "zoom = 2\nfocus = 1\n"), "camera.focus", "also: zoom")


def test_member_outside_a_zip(tmp_path):
    (tmp_path / "m.ply").write_text(ascii_ply(QUAD_V, QUAD_F))
    scene_error(tmp_path, scene_text(meshes=mesh_file("m.ply", 'material = "white"\nmember = "x.ply"')),
                "meshes[0].member")


# ----------------------------------------------------------------------------- wrong types
@pytest.mark.parametrize("parts, culprit", [
    ({"camera": CAMERA.replace("width = 40", 'width = "40"')}, "camera.width"),
    ({"camera": CAMERA.replace("width = 40", "width = 40.5")}, "camera.width"),
    ({"camera": CAMERA.replace("width = 40", "width = true")}, "camera.width"),
    ({"camera": CAMERA.replace("width = 40", "width = 99999999999999999999")}, "camera.width"),
    ({"camera": CAMERA + "fov_deg = true\n"}, "camera.fov_deg"),
    ({"camera": CAMERA + 'fov_deg = "40"\n'}, "camera.fov_deg"),
    ({"camera": CAMERA.replace("position = [0, 0, 3]", "position = [0, 3]")}, "camera.position"),
    ({"camera": CAMERA.replace("position = [0, 0, 3]", "position = [0, 0, 3, 1]")}, "camera.position"),
    ({"camera": CAMERA.replace("position = [0, 0, 3]", "position = [[0, 0, 3]]")}, "camera.position"),
    ({"camera": CAMERA.replace("position = [0, 0, 3]", 'position = ["0", "0", "3"]')}, "camera.position"),
    ({"camera": CAMERA.replace("position = [0, 0, 3]", "position = [true, false, true]")}, "camera.position"),
    ({"camera": CAMERA.replace("position = [0, 0, 3]", 'position = "0 0 3"')}, "camera.position"),
    ({"camera": CAMERA.replace("position = [0, 0, 3]", "position = 3")}, "camera.position"),
    ({"camera": CAMERA.replace("position = [0, 0, 3]", "position = { x = 0 }")}, "camera.position"),
    ({"materials": "[materials.white]\ndiffuse = [0.8, 0.8]\n"}, "materials.white.diffuse"),
    ({"materials": "[materials.white]\ndiffuse = 'white'\n"}, "materials.white.diffuse"),
    ({"materials": "[materials.white]\ndiffuse = true\n"}, "materials.white.diffuse"),
    ({"materials": MATERIALS + "exponent = '20'\n"}, "materials.white.exponent"),
    ({"lights": LIGHT.replace("intensity = 1.0", 'intensity = "bright"')}, "lights[0].intensity"),
    ({"lights": LIGHT.replace("intensity = 1.0", 'intensity = ["1", "1", "1"]')}, "lights[0].intensity"),
    ({"lights": LIGHT.replace("position = [0, 0, 1]", "position = [0, 1]")}, "lights[0].position"),
    ({"lights": AREA_LIGHT.replace("vpls = 16", "vpls = 16.5")}, "lights[0].vpls"),
    ({"meshes": MESH.replace('material = "white"', 'material = ["white"]')}, "meshes[0].material"),
    ({"lights": AREA_LIGHT + "material = 3\n"}, "lights[0].material"),
    ({"meshes": MESH + 'smooth = "yes"\n'}, "meshes[0].smooth"),
    ({"meshes": MESH + "transform = 'big'\n"}, "meshes[0].transform"),
    ({"meshes": MESH + "transform = { scale = '2' }\n"}, "meshes[0].transform.scale"),
    ({"meshes": MESH + "transform = { scale = [1, 2] }\n"}, "meshes[0].transform.scale"),
    ({"meshes": MESH + "transform = { translate = [1, 2] }\n"}, "meshes[0].transform.translate"),
    ({"meshes": MESH.replace("[-1, 1, 0]]", "[-1, 1]]")}, "meshes[0].corners"),
    ({"meshes": MESH.replace("corners = [[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]",
                             "corners = [[-1, -1, 0], [1, -1, 0], [1, 1, 0]]")}, "meshes[0].corners"),
    ({"meshes": mesh_file("3", "").replace('"3"', "3")}, "meshes[0].file"),
    ({"render": "[render]\nerror = 'x'\n"}, "render.error"),
    ({"render": "[render]\nseed = 1.5\n"}, "render.seed"),
    ({"render": "[render]\nmethod = 1\n"}, "render.method"),
])
def test_wrong_type(tmp_path, parts, culprit):
    scene_error(tmp_path, scene_text(**parts), culprit)


@pytest.mark.parametrize("parts, culprit", [
    ({"top": "materials = 3", "materials": ""}, "materials"),
    ({"top": "materials = [1]", "materials": ""}, "materials"),
    ({"top": "meshes = 3", "meshes": ""}, "meshes"),
    ({"meshes": MESH.replace("[[meshes]]", "[meshes]")}, "[[meshes]]"),
    ({"top": "lights = 3", "lights": ""}, "lights"),
    ({"lights": LIGHT.replace("[[lights]]", "[lights]")}, "[[lights]]"),
    ({"top": "camera = 3", "camera": ""}, "camera"),
    ({"top": "render = 3"}, "render"),
    ({"materials": "[materials]\nwhite = 3\n"}, "materials.white"),
])
def test_table_of_the_wrong_kind(tmp_path, parts, culprit):
    scene_error(tmp_path, scene_text(**parts), culprit)


# ----------------------------------------------------------------------------- missing keys
@pytest.mark.parametrize("parts, culprit", [
    ({"camera": CAMERA.replace("position = [0, 0, 3]\n", "")}, "camera.position"),
    ({"camera": CAMERA.replace("look_at = [0, 0, 0]\n", "")}, "camera.look_at"),
    ({"camera": ""}, "camera"),
    ({"lights": LIGHT.replace('type = "point"\n', "")}, "lights[0].type"),
    ({"lights": LIGHT.replace("intensity = 1.0\n", "")}, "lights[0].intensity"),
    ({"lights": AREA_LIGHT.replace("radiance = 1.0\n", "")}, "lights[0].radiance"),
    ({"lights": '[[lights]]\ntype = "envmap"\n'}, "lights[0].file"),
    ({"lights": '[[lights]]\ntype = "directional"\nirradiance = 1\n'}, "lights[0].direction"),
    ({"meshes": MESH.replace("corners = [[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]\n", "")}, "meshes[0].corners"),
    ({"meshes": '[[meshes]]\nshape = "box"\nmin = [0, 0, 0]\nmaterial = "white"\n'}, "meshes[0].max"),
    ({"meshes": '[[meshes]]\nshape = "sphere"\ncenter = [0, 0, 0]\nmaterial = "white"\n'}, "meshes[0].radius"),
    ({"meshes": '[[meshes]]\nmaterial = "white"\n'}, "meshes[0]: needs exactly one of `file` or `shape`"),
    ({"meshes": MESH.replace('material = "white"\n', "")}, "meshes[0].material"),
])
def test_missing_required_key(tmp_path, parts, culprit):
    scene_error(tmp_path, scene_text(**parts), culprit)


def test_file_and_shape_together(tmp_path):
    (tmp_path / "m.ply").write_text(ascii_ply(QUAD_V, QUAD_F))
    scene_error(tmp_path, scene_text(meshes=MESH + 'file = "m.ply"\n'), "meshes[0]", "exactly one of")


def test_unknown_shape(tmp_path):
    scene_error(tmp_path, scene_text(meshes=MESH.replace('"quad"', '"cone"')), "meshes[0].shape", "'cone'")


# ----------------------------------------------------------------------------- external files
def test_missing_mesh_file_relative_path(tmp_path):
    message = scene_error(tmp_path, scene_text(meshes=mesh_file("meshes/nope.ply", 'material = "white"')),
                          "meshes[0].file", "not found")
    assert str(tmp_path / "meshes" / "nope.ply") in message  # where it looked


def test_missing_mesh_file_relative_to_the_scene_not_the_cwd(tmp_path, monkeypatch):
    """A relative path is resolved beside the scene file, whatever the current directory."""
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "m.ply").write_text(ascii_ply(QUAD_V, QUAD_F))
    monkeypatch.chdir(tmp_path)
    scene = load_scene(write(tmp_path / "sub", scene_text(meshes=mesh_file("m.ply", 'material = "white"'))))
    assert scene.polygons == 2


def test_missing_mesh_file_in_explicit_data_dir(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    message = scene_error(tmp_path, scene_text(meshes=mesh_file("data:meshes/nope.ply", 'material = "white"')),
                          "meshes[0].file", "'data:meshes/nope.ply'", "not found", data_dir=data)
    assert str(data / "meshes" / "nope.ply") in message
    assert "data directory" in message


def test_data_path_with_a_missing_data_dir_from_the_environment(tmp_path, monkeypatch):
    missing = tmp_path / "no-such-data"
    monkeypatch.setenv(data_module.ENV_VAR, str(missing))
    scene_error(tmp_path, scene_text(meshes=mesh_file("data:meshes/nope.ply", 'material = "white"')),
                "meshes[0].file", "'data:meshes/nope.ply'", str(missing), "does not exist",
                "--data-dir", data_module.ENV_VAR)


def test_data_path_with_a_data_dir_that_is_a_file(tmp_path):
    not_a_folder = tmp_path / "data.txt"
    not_a_folder.write_text("")
    message = scene_error(tmp_path, scene_text(meshes=mesh_file("data:meshes/nope.ply", 'material = "white"')),
                          "meshes[0].file", str(not_a_folder), "is not a directory", data_dir=not_a_folder)
    assert "does not exist" not in message


def test_data_path_with_no_data_directory_at_all(tmp_path, monkeypatch):
    monkeypatch.delenv(data_module.ENV_VAR, raising=False)
    monkeypatch.chdir(tmp_path)
    assert data_module.data_dir() is None  # tmp_path has no shared/scenes-data above it
    scene_error(tmp_path, scene_text(meshes=mesh_file("data:meshes/m.ply", 'material = "white"')),
                "meshes[0].file", "'data:meshes/m.ply'", "needs the data directory", "--data-dir",
                data_module.ENV_VAR)


def test_data_path_with_no_data_directory_uses_the_fallback(tmp_path, monkeypatch):
    monkeypatch.delenv(data_module.ENV_VAR, raising=False)
    monkeypatch.chdir(tmp_path)
    text = scene_text(meshes=mesh_file("data:meshes/m.ply", 'material = "white"\n'
                                       'fallback = { shape = "box", min = [0, 0, 0], max = [1, 1, 1] }'))
    assert load(tmp_path, text).polygons == 12


def test_data_path_is_read_from_the_data_directory(tmp_path, monkeypatch):
    data = tmp_path / "data"
    (data / "meshes").mkdir(parents=True)
    (data / "meshes" / "m.ply").write_text(ascii_ply(QUAD_V, QUAD_F))
    text = scene_text(meshes=mesh_file("data:meshes/m.ply", 'material = "white"'))
    assert load(tmp_path, text, data_dir=data).polygons == 2
    monkeypatch.setenv(data_module.ENV_VAR, str(data))
    assert load(tmp_path, text).polygons == 2


def _random_bytes(n=4096, seed=7) -> bytes:
    return np.random.default_rng(seed).bytes(n)


@pytest.mark.parametrize("name, content", [
    ("m.ply", _random_bytes()),
    ("m.obj", _random_bytes()),
    ("m.stl", _random_bytes()),
    ("m.off", _random_bytes()),
    ("m.ply.gz", _random_bytes()),  # not gzip at all
    ("m.ply.gz", gzip.compress(_random_bytes())),  # gzip of garbage
    ("m.obj", b""),
    ("m.ply", b"ply\nformat ascii 1.0\nelement vertex 3\n"),  # header cut short
    ("m.zip", _random_bytes()),
])
def test_corrupt_mesh_file(tmp_path, name, content):
    (tmp_path / name).write_bytes(content)
    extra = 'material = "white"' + ('\nmember = "m.ply"' if name.endswith(".zip") else "")
    scene_error(tmp_path, scene_text(meshes=mesh_file(name, extra)), "meshes[0].file", name)


def test_text_file_with_no_triangles(tmp_path):
    (tmp_path / "m.obj").write_text("# nothing here\nv 0 0 0\n")
    scene_error(tmp_path, scene_text(meshes=mesh_file("m.obj", 'material = "white"')),
                "meshes[0].file", "m.obj", "no triangles")


def test_ply_with_face_indices_outside_the_vertices(tmp_path):
    (tmp_path / "m.ply").write_text(ascii_ply(QUAD_V, [[0, 1, 2], [0, 2, 9]]))
    scene_error(tmp_path, scene_text(meshes=mesh_file("m.ply", 'material = "white"')),
                "meshes[0].file", "m.ply", "face indices")


def test_obj_with_face_indices_outside_the_vertices(tmp_path):
    (tmp_path / "m.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    scene_error(tmp_path, scene_text(meshes=mesh_file("m.obj", 'material = "white"')), "meshes[0].file", "m.obj")


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf"])
def test_ply_with_non_finite_vertex(tmp_path, bad):
    vertices = [row[:] for row in QUAD_V]
    vertices[2][1] = bad
    (tmp_path / "m.ply").write_text(ascii_ply(vertices, QUAD_F))
    scene_error(tmp_path, scene_text(meshes=mesh_file("m.ply", 'material = "white"')),
                "meshes[0].file", "vertex 2", "not finite")


def test_obj_with_nan_vertex(tmp_path):
    (tmp_path / "m.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 nan 0\nf 1 2 3\n")
    scene_error(tmp_path, scene_text(meshes=mesh_file("m.obj", 'material = "white"')),
                "meshes[0].file", "vertex 2", "not finite")


@pytest.mark.parametrize("transform, culprit", [
    ("{ scale = nan }", "transform.scale"),
    ("{ scale = [1, inf, 1] }", "transform.scale"),
    ("{ translate = [0, 0, nan] }", "transform.translate"),
    ("{ rotate_deg = [inf, 0, 0] }", "transform.rotate_deg"),
    ("{ scale = 0 }", "transform.scale"),
    ("{ scale = [1, 0, 1] }", "transform.scale"),
])
def test_bad_transform_value(tmp_path, transform, culprit):
    scene_error(tmp_path, scene_text(meshes=MESH + f"transform = {transform}\n"), f"meshes[0].{culprit}")


def test_huge_transform_overflowing_to_inf(tmp_path):
    """Finite parameters, infinite vertices: caught after the transform."""
    scene_error(tmp_path, scene_text(meshes=MESH + "transform = { scale = 1e308, translate = [1e308, 0, 0] }\n"),
                "meshes[0].shape", "not finite")


def test_all_degenerate_mesh(tmp_path):
    collinear = MESH.replace("corners = [[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]",
                             "corners = [[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]]")
    scene_error(tmp_path, scene_text(meshes=collinear), "degenerate")


def test_all_degenerate_mesh_file(tmp_path):
    (tmp_path / "m.ply").write_text(ascii_ply([[0, 0, 0], [1, 1, 1], [2, 2, 2], [0, 0, 0]], QUAD_F))
    scene_error(tmp_path, scene_text(meshes=mesh_file("m.ply", 'material = "white"')), "degenerate")


def test_degenerate_triangles_are_dropped_beside_good_ones(tmp_path):
    (tmp_path / "m.ply").write_text(ascii_ply(QUAD_V + [[5, 5, 5]], QUAD_F + [[4, 4, 4], [0, 1, 1]]))
    assert load(tmp_path, scene_text(meshes=mesh_file("m.ply", 'material = "white"'))).polygons == 2


def test_area_light_with_zero_area(tmp_path):
    flat = AREA_LIGHT.replace("corners = [[-0.5, -0.5, 1], [-0.5, 0.5, 1], [0.5, 0.5, 1], [0.5, -0.5, 1]]",
                              "corners = [[0, 0, 1], [1, 0, 1], [2, 0, 1], [3, 0, 1]]")
    scene_error(tmp_path, scene_text(lights=flat), "lights[0].shape", "zero area")


def test_no_geometry(tmp_path):
    scene_error(tmp_path, scene_text(meshes=""), "no geometry")


# ----------------------------------------------------------------------------- lights
@pytest.mark.parametrize("lights", ["", "lights = []"])
def test_zero_lights(tmp_path, lights):
    if lights:
        scene_error(tmp_path, scene_text(top=lights, lights=""), "no lights")
    else:
        scene_error(tmp_path, scene_text(lights=""), "no lights")


def test_unknown_light_type(tmp_path):
    scene_error(tmp_path, scene_text(lights=LIGHT.replace('"point"', '"spot"')), "lights[0].type", "'spot'")


@pytest.mark.parametrize("lights, culprit", [
    (AREA_LIGHT.replace("radiance = 1.0", "radiance = [1, -1, 1]"), "lights[0].radiance"),
    (AREA_LIGHT.replace("radiance = 1.0", "radiance = -2"), "lights[0].radiance"),
    (LIGHT.replace("intensity = 1.0", "intensity = -1.0"), "lights[0].intensity"),
    ('[[lights]]\ntype = "directional"\ndirection = [0, 0, 1]\nirradiance = [0, 0, -0.1]\n', "lights[0].irradiance"),
])
def test_negative_emission(tmp_path, lights, culprit):
    scene_error(tmp_path, scene_text(lights=lights), culprit, ">= 0")


@pytest.mark.parametrize("value", ["inf", "-inf", "nan", "[1, nan, 1]", "[1, 1, inf]"])
def test_non_finite_intensity(tmp_path, value):
    """(inf had been \"must be a finite number, got an integer beyond float64 (about 10^2)\".)"""
    scene_error(tmp_path, scene_text(lights=LIGHT.replace("intensity = 1.0", f"intensity = {value}")),
                "lights[0].intensity", f"must be finite, got {value}")


@pytest.mark.parametrize("key, value", [("radiance", "inf"), ("vpls", "0"), ("vpls", "-5")])
def test_bad_area_light_value(tmp_path, key, value):
    lines = [line for line in AREA_LIGHT.splitlines() if not line.startswith(key)]
    scene_error(tmp_path, scene_text(lights="\n".join(lines) + f"\n{key} = {value}\n"), f"lights[0].{key}")


def test_zero_direction(tmp_path):
    light = '[[lights]]\ntype = "directional"\ndirection = [0, 0, 0]\nirradiance = 1\n'
    scene_error(tmp_path, scene_text(lights=light), "lights[0].direction", "non-zero")


@pytest.mark.parametrize("y, usable", [(9e-13, False), (1e-12, True)])
def test_a_direction_at_the_edge_of_zero(tmp_path, y, usable):
    """The readers' one rule (shapes.direction): the largest |component| at least ZERO_LENGTH."""
    light = f'[[lights]]\ntype = "directional"\ndirection = [0, {y!r}, 0]\nirradiance = 1\n'
    if usable:
        assert load_scene(write(tmp_path, scene_text(lights=light))).directional_lights[0].direction.tolist() == [0, 1, 0]
    else:
        scene_error(tmp_path, scene_text(lights=light), "lights[0].direction", "non-zero")


@pytest.mark.parametrize("value", ['"ten"', "true"])
def test_a_colour_that_is_no_colour_says_what_one_is(tmp_path, value):
    """``intensity = "ten"`` was told "must be a list of numbers of shape (3,)", though one
    number is a colour too (review 20b)."""
    light = LIGHT.replace("intensity = 1.0", f"intensity = {value}")
    scene_error(tmp_path, scene_text(lights=light), "lights[0].intensity",
                "must be a number, a list of 3 numbers (RGB) or a spectrum table")


def _envmap(file: str, extra: str = "") -> str:
    return f'[[lights]]\ntype = "envmap"\nfile = "{file}"\n{extra}\n'


def test_unsupported_envmap_format(tmp_path):
    from coherent_lightcuts import film

    film.write_png(tmp_path / "sky.png", np.full((4, 8, 3), 0.5, np.float32))
    scene_error(tmp_path, scene_text(lights=_envmap("sky.png")), "lights[0].file", "sky.png", ".png", "unsupported")


def test_missing_envmap(tmp_path):
    message = scene_error(tmp_path, scene_text(lights=_envmap("sky.exr")), "lights[0].file", "sky.exr", "not found")
    assert str(tmp_path / "sky.exr") in message


@pytest.mark.parametrize("name", ["sky.exr", "sky.hdr"])
def test_corrupt_envmap(tmp_path, name):
    (tmp_path / name).write_bytes(_random_bytes(2000))
    scene_error(tmp_path, scene_text(lights=_envmap(name)), "lights[0].file", name, "could not read")


def test_envmap_with_negative_radiance(tmp_path):
    from coherent_lightcuts import film

    image = np.full((4, 8, 3), 0.5, np.float32)
    image[1, 2, 0] = -1
    film.write_exr(tmp_path / "sky.exr", image)
    scene_error(tmp_path, scene_text(lights=_envmap("sky.exr")), "lights[0].file", "sky.exr", ">= 0")


@pytest.mark.parametrize("extra, culprit", [
    ('layout = "z-up"', "lights[0].layout"),
    ("scale = -1", "lights[0].scale"),
    ("scale = inf", "lights[0].scale"),
    ("scale = 0", "lights[0].scale"),  # a black map: no VPL could be placed
    ("vpls = 0", "lights[0].vpls"),
    ("rotate_deg = [0, 90]", "lights[0].rotate_deg"),
    ("rotation = [[2, 0, 0], [0, 2, 0], [0, 0, 2]]", "lights[0].rotation"),  # not orthonormal
    ("rotation = [[-1, 0, 0], [0, 1, 0], [0, 0, 1]]", "lights[0].rotation"),  # a mirror
])
def test_bad_envmap_key(tmp_path, extra, culprit):
    from coherent_lightcuts import film

    film.write_exr(tmp_path / "sky.exr", np.full((4, 8, 3), 0.5, np.float32))
    scene_error(tmp_path, scene_text(lights=_envmap("sky.exr", extra)), culprit)


def test_black_uniform_envmap(tmp_path):
    light = '[[lights]]\ntype = "envmap"\nradiance = 0\n'
    scene_error(tmp_path, scene_text(lights=light), "lights[0].radiance", "black")


def test_is_rotation_takes_rotations_within_the_tolerance_only():
    from coherent_lightcuts import shapes, tolerances

    r = shapes.rotation_matrix([10.0, -35.0, 120.0])
    assert shapes.is_rotation(r) and shapes.is_rotation(np.round(r, 6))  # six digits, as scene files hold
    assert not shapes.is_rotation(r * (1 + 10 * tolerances.ROTATION))  # a scale
    assert not shapes.is_rotation(r @ np.diag([1.0, 1.0, -1.0]))  # a mirror
    assert not shapes.is_rotation(np.zeros((3, 3)))



def test_row_times_rounds_each_row_alike_whatever_the_rows_around_it():
    # Placements and environment lookups go through row_times: a row's result must not
    # depend on how many rows share the call (OpenBLAS's `@` rounds large arrays with FMA,
    # small ones without), and must be the product to the last bits.
    from coherent_lightcuts import shapes

    rng = np.random.default_rng(3)
    rows = rng.normal(size=(100_000, 3)) * 10.0 ** rng.integers(-3, 4, size=(100_000, 1))
    m = shapes.rotation_matrix([10.0, -35.0, 120.0]) * 1.7
    whole = shapes.row_times(rows, m)
    alone = np.concatenate([shapes.row_times(rows[i:i + 1], m) for i in range(0, 100_000, 97)])
    assert whole[::97].tobytes() == alone.tobytes()
    exact = np.einsum("ij,jk->ik", rows.astype(np.longdouble), m.astype(np.longdouble))
    scale = np.abs(rows) @ np.abs(m)  # the terms' size: the rounding is relative to it
    assert np.all(np.abs(whole - exact) <= 4 * np.finfo(np.float64).eps * scale)

def test_good_envmap_loads(tmp_path):
    from coherent_lightcuts import film

    film.write_exr(tmp_path / "sky.exr", np.full((4, 8, 3), 0.5, np.float32))
    scene = load(tmp_path, scene_text(lights=_envmap("sky.exr", "scale = 2\nvpls = 8")))
    (env,) = scene.envmaps
    assert env.radiance.shape == (4, 8, 3)
    np.testing.assert_array_equal(env.radiance, 1.0)
    assert env.vpls == 8


# ----------------------------------------------------------------------------- materials, camera, render
def test_material_not_defined(tmp_path):
    scene_error(tmp_path, scene_text(meshes=MESH.replace('"white"', '"black"')),
                "meshes[0].material", "'black'", "not defined", "white")


def test_area_light_material_not_defined(tmp_path):
    scene_error(tmp_path, scene_text(lights=AREA_LIGHT + 'material = "black"\n'),
                "lights[0].material", "'black'", "not defined")


@pytest.mark.parametrize("materials, culprit", [
    ("[materials.white]\ndiffuse = 1.5\n", "materials.white.diffuse"),
    ("[materials.white]\ndiffuse = -0.1\n", "materials.white.diffuse"),
    ("[materials.white]\nspecular = [0, 0, 2]\n", "materials.white.specular"),
    ("[materials.white]\nexponent = -1\n", "materials.white.exponent"),
    ("[materials.white]\nexponent = nan\n", "materials.white.exponent"),
    ("[materials.white]\ndiffuse = { wavelengths_nm = [400, 700] }\n", "materials.white.diffuse.values"),
    ("[materials.white]\ndiffuse = { wavelengths_nm = [400, 500], values = [0.5] }\n", "materials.white.diffuse"),
    # A table wholly outside the colour matching functions' 360-830 nm was black, without a
    # word (in micrometres, say), and wavelengths of -5 nm were taken:
    ("[materials.white]\ndiffuse = { wavelengths_nm = [0.4, 0.7], values = [0.5, 0.5] }\n",
     "materials.white.diffuse: wavelengths_nm span [0.4, 0.7] nm, none of it within the 360–830 nm"),
    ("[materials.white]\ndiffuse = { wavelengths_nm = [-5, 700], values = [0.5, 0.5] }\n",
     "materials.white.diffuse: wavelengths_nm must be positive, got -5"),
])
def test_bad_material(tmp_path, materials, culprit):
    scene_error(tmp_path, scene_text(materials=materials), culprit)


@pytest.mark.parametrize("parts, culprit", [
    ({"meshes": '[[meshes]]\nshape = "sphere"\ncenter = [0, 0, 0]\nraduis = 0.5\nmaterial = "white"\n'},
     "meshes[0].radius: is required (misspelt as 'raduis'?)"),
    ({"camera": CAMERA.replace("[camera]", "[camra]")}, "scene.camera: is required (misspelt as 'camra'?)"),
    ({"materials": "[materials.white]\ndiffuse = { wavelengths_nm = [400, 700], valuse = [0.5, 0.5] }\n"},
     "materials.white.diffuse.values: is required (misspelt as 'valuse'?)"),
    ({"lights": LIGHT.replace("position", "postion")}, "lights[0].position: is required (misspelt as 'postion'?)"),
])
def test_a_misspelt_required_key_is_named(tmp_path, parts, culprit):
    """A required key misspelt was reported as missing ("is required"), the typo unnamed: the
    check for it comes before the one for unknown keys (review 18b)."""
    scene_error(tmp_path, scene_text(**parts), culprit)


def test_a_bad_spectrum_names_its_key_once(tmp_path):
    materials = "[materials.grey]\nspecular = { wavelengths_nm = [400, 500], values = [0.5] }\n"
    message = scene_error(tmp_path, scene_text(materials=materials, meshes=MESH.replace("white", "grey")),
                          "materials.grey.specular: wavelengths_nm")
    assert message.count("materials.grey.specular") == 1, message


def test_camera_look_at_equals_position(tmp_path):
    scene_error(tmp_path, scene_text(camera=CAMERA.replace("look_at = [0, 0, 0]", "look_at = [0, 0, 3]")),
                "camera.look_at", "position")


@pytest.mark.parametrize("up", ["[0, 0, 1]", "[0, 0, -5]", "[0, 0, 0]"])
def test_camera_up_parallel_to_view(tmp_path, up):
    scene_error(tmp_path, scene_text(camera=CAMERA + f"up = {up}\n"), "camera.up", "parallel")


@pytest.mark.parametrize("key, value", [("width", "0"), ("width", "-1"), ("height", "0"),
                                        ("fov_deg", "0"), ("fov_deg", "180")])
def test_bad_camera_value(tmp_path, key, value):
    lines = [line for line in CAMERA.splitlines() if not line.startswith(key)]
    scene_error(tmp_path, scene_text(camera="\n".join(lines) + f"\n{key} = {value}\n"), f"camera.{key}")


def test_unknown_render_method(tmp_path):
    scene_error(tmp_path, scene_text(render="[render]\nmethod = 'fast'\n"), "render.method", "'fast'", "brute")


@pytest.mark.parametrize("key, value", [("error", "-0.1"), ("error", "nan"), ("max_cut", "0"), ("block", "0"),
                                        ("min_block", "0"), ("min_block", "2.5"), ("seed", "-1"),
                                        ("indirect_vpls", "-1"), ("min_distance", "-0.1"), ("min_distance", "\"far\"")])
def test_bad_render_value(tmp_path, key, value):
    scene_error(tmp_path, scene_text(render=f"[render]\n{key} = {value}\n"), f"render.{key}")


def test_render_settings_are_read(tmp_path):
    scene = load(tmp_path, scene_text(render="[render]\nerror = 0.05\nmax_cut = 50\nblock = 8\nseed = 3\n"))
    s = scene.render
    assert (s.method, s.error, s.max_cut, s.block, s.min_block, s.seed, s.indirect_vpls, s.min_distance) == \
        ("coherent", 0.05, 50, 8, 4, 3, 0, 0.0)  # coherent: the default method
    assert load(tmp_path, scene_text(render="[render]\nmin_block = 2\n")).render.min_block == 2
    clamped = load(tmp_path, scene_text(render='[render]\nmethod = "brute"\nmin_distance = 0.25\n')).render
    assert (clamped.method, clamped.min_distance) == ("brute", 0.25)


# ----------------------------------------------------------------------------- good files: primitives
def _only(tmp_path, meshes: str):
    return load(tmp_path, scene_text(meshes=meshes)).geometry


def _outward(geometry, centre) -> np.ndarray:
    """Per face: normal · (centroid − centre)."""
    centroids = geometry.vertices[geometry.faces].mean(axis=1)
    return np.einsum("ij,ij->i", geometry.face_normals, centroids - np.asarray(centre, float))


def test_quad(tmp_path):
    g = _only(tmp_path, MESH)
    assert len(g.faces) == 2
    np.testing.assert_allclose(g.face_normals, [[0, 0, 1]] * 2, atol=1e-12)  # right-hand rule


def test_quad_reversed_corners_flip_the_normal(tmp_path):
    g = _only(tmp_path, MESH.replace("[[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]",
                                     "[[-1, 1, 0], [1, 1, 0], [1, -1, 0], [-1, -1, 0]]"))
    np.testing.assert_allclose(g.face_normals, [[0, 0, -1]] * 2, atol=1e-12)


def test_quads(tmp_path):
    corners = ("[[[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]],"
               " [[0, 0, 0], [0, 0, 1], [0, 1, 1], [0, 1, 0]],"
               " [[0, 0, 0], [1, 0, 0], [1, 0, 1], [0, 0, 1]]]")
    g = _only(tmp_path, f'[[meshes]]\nshape = "quads"\ncorners = {corners}\nmaterial = "white"\n')
    assert len(g.faces) == 3 * 2
    np.testing.assert_allclose(g.face_normals, [[0, 0, 1]] * 2 + [[-1, 0, 0]] * 2 + [[0, -1, 0]] * 2, atol=1e-12)


def test_box(tmp_path):
    g = _only(tmp_path, '[[meshes]]\nshape = "box"\nmin = [0, 0, 0]\nmax = [1, 2, 3]\nmaterial = "white"\n')
    assert len(g.faces) == 12
    assert np.all(_outward(g, [0.5, 1, 1.5]) > 0)
    n = g.face_normals
    assert np.allclose(np.abs(n).max(axis=1), 1) and np.allclose(np.linalg.norm(n, axis=1), 1)
    # each of the six axis directions appears on two triangles
    directions, counts = np.unique(np.round(n).astype(int), axis=0, return_counts=True)
    assert len(directions) == 6 and np.all(counts == 2)
    np.testing.assert_allclose(g.vertices.min(axis=0), [0, 0, 0])
    np.testing.assert_allclose(g.vertices.max(axis=0), [1, 2, 3])


def test_box_with_max_not_above_min(tmp_path):
    scene_error(tmp_path, scene_text(meshes='[[meshes]]\nshape = "box"\nmin = [0, 0, 0]\nmax = [1, 0, 1]\n'
                                            'material = "white"\n'), "meshes[0].max")


def test_sphere(tmp_path):
    g = _only(tmp_path, '[[meshes]]\nshape = "sphere"\ncenter = [1, 2, 3]\nradius = 0.5\nsubdivisions = 2\n'
                        'material = "white"\n')
    assert len(g.faces) == 320
    np.testing.assert_allclose(np.linalg.norm(g.vertices - [1, 2, 3], axis=1), 0.5, rtol=1e-12)
    assert np.all(_outward(g, [1, 2, 3]) > 0)


def test_sphere_default_subdivisions(tmp_path):
    g = _only(tmp_path, '[[meshes]]\nshape = "sphere"\ncenter = [0, 0, 0]\nradius = 1\nmaterial = "white"\n')
    assert len(g.faces) == 1280  # README: default 3


@pytest.mark.parametrize("extra, culprit", [("radius = 0", "meshes[0].radius"), ("radius = -1", "meshes[0].radius"),
                                            ("radius = 1\nsubdivisions = 10", "meshes[0].subdivisions")])
def test_bad_sphere(tmp_path, extra, culprit):
    scene_error(tmp_path, scene_text(meshes=f'[[meshes]]\nshape = "sphere"\ncenter = [0, 0, 0]\n{extra}\n'
                                            'material = "white"\n'), culprit)


# ----------------------------------------------------------------------------- transforms
TRANSFORM_QUAD = """[[meshes]]
shape = "quad"
corners = [[1, 2, 3], [2, 2, 3], [2, 3, 3], [1, 3, 3]]
material = "white"
"""


def test_transform_order_scale_rotate_xyz_translate(tmp_path):
    """(1, 2, 3) scaled by (2, 3, 4) is (2, 6, 12); 90° about x: (2, −12, 6); about y: (6, −12, −2);
    about z: (12, 6, −2); translated by (10, 20, 30): (22, 26, 28). Any other order differs."""
    g = _only(tmp_path, TRANSFORM_QUAD + "transform = { scale = [2, 3, 4], rotate_deg = [90, 90, 90], "
                                         "translate = [10, 20, 30] }\n")
    np.testing.assert_allclose(g.vertices[0], [22, 26, 28], atol=1e-12)
    np.testing.assert_allclose(g.vertices[2], [22, 29, 26], atol=1e-12)  # (2, 3, 3) the same way


def test_transform_single_rotations_follow_the_right_hand_rule(tmp_path):
    for rotate, expected in (("[90, 0, 0]", [1, -3, 2]), ("[0, 90, 0]", [3, 2, -1]), ("[0, 0, 90]", [-2, 1, 3])):
        g = _only(tmp_path, TRANSFORM_QUAD + f"transform = {{ rotate_deg = {rotate} }}\n")
        np.testing.assert_allclose(g.vertices[0], expected, atol=1e-12, err_msg=rotate)


def test_transform_scalar_scale(tmp_path):
    g = _only(tmp_path, TRANSFORM_QUAD + "transform = { scale = 2 }\n")
    np.testing.assert_allclose(g.vertices[0], [2, 4, 6])


@pytest.mark.parametrize("scale", ["-1", "[-1, 1, 1]", "[1, -2, 1]", "[-1, -1, -1]", "[-1, -1, 1]"])
def test_mirrored_box_keeps_outward_normals(tmp_path, scale):
    g = _only(tmp_path, '[[meshes]]\nshape = "box"\nmin = [0, 0, 0]\nmax = [1, 2, 3]\nmaterial = "white"\n'
                        f"transform = {{ scale = {scale}, translate = [5, 0, 0] }}\n")
    centre = g.vertices.mean(axis=0)
    assert np.all(_outward(g, centre) > 0), scale


def test_area_light_transform_and_one_sided_normal(tmp_path):
    scene = load(tmp_path, scene_text(lights=AREA_LIGHT + "transform = { translate = [0, 0, 1] }\n"))
    (light,) = scene.area_lights
    np.testing.assert_allclose(light.triangles[..., 2], 2.0)
    emitting = scene.geometry.face_emission.any(axis=1)
    np.testing.assert_allclose(scene.geometry.face_normals[emitting], [[0, 0, -1]] * 2, atol=1e-12)


# ----------------------------------------------------------------------------- mesh files
MTL = """newmtl red
Kd 0.8 0.1 0.1
Ks 0.2 0.2 0.2
Ns 50
newmtl glossy
Kd 0.1 0.2 0.3
Ks 0.5 0.4 0.3
Ns 200
"""
OBJ = """mtllib two.mtl
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 0 0 1
v 1 0 1
v 1 1 1
v 0 1 1
usemtl red
f 1 2 3
f 1 3 4
usemtl glossy
f 5 6 7
f 5 7 8
"""


def test_obj_with_mtl_gives_per_face_materials(tmp_path):
    (tmp_path / "two.obj").write_text(OBJ)
    (tmp_path / "two.mtl").write_text(MTL)
    scene = load(tmp_path, scene_text(materials="", meshes=mesh_file("two.obj")))
    g = scene.geometry
    assert len(g.faces) == 4
    by_name = {m.name: m for m in scene.materials}
    np.testing.assert_allclose(by_name["red"].diffuse, [0.8, 0.1, 0.1])
    np.testing.assert_allclose(by_name["red"].specular, [0.2, 0.2, 0.2])
    assert by_name["red"].exponent == 50
    np.testing.assert_allclose(by_name["glossy"].diffuse, [0.1, 0.2, 0.3])
    np.testing.assert_allclose(by_name["glossy"].specular, [0.5, 0.4, 0.3])
    assert by_name["glossy"].exponent == 200
    z = g.vertices[g.faces].mean(axis=1)[:, 2]
    names = np.array([scene.materials[i].name for i in g.face_material])
    assert list(names[z < 0.5]) == ["red", "red"]
    assert list(names[z > 0.5]) == ["glossy", "glossy"]


def test_obj_material_key_overrides_the_mtl(tmp_path):
    (tmp_path / "two.obj").write_text(OBJ)
    (tmp_path / "two.mtl").write_text(MTL)
    scene = load(tmp_path, scene_text(meshes=mesh_file("two.obj", 'material = "white"')))
    assert {scene.materials[i].name for i in scene.geometry.face_material} == {"white"}


def test_obj_without_its_mtl_needs_a_material(tmp_path):
    (tmp_path / "two.obj").write_text(OBJ)  # two.mtl is missing
    scene_error(tmp_path, scene_text(materials="", meshes=mesh_file("two.obj")), "meshes[0].material", "MTL")


def test_gzipped_ply_loads(tmp_path):
    vertices = [[0, 0, 0], [2, 0, 0], [2, 3, 0], [0, 3, 0]]
    (tmp_path / "m.ply").write_text(ascii_ply(vertices, QUAD_F))
    (tmp_path / "m.ply.gz").write_bytes(gzip.compress(ascii_ply(vertices, QUAD_F).encode()))
    plain = _only(tmp_path, mesh_file("m.ply", 'material = "white"'))
    packed = _only(tmp_path, mesh_file("m.ply.gz", 'material = "white"'))
    assert len(packed.faces) == 2
    np.testing.assert_array_equal(packed.vertices, plain.vertices)
    np.testing.assert_array_equal(packed.faces, plain.faces)
    np.testing.assert_allclose(packed.vertices, vertices)


def test_binary_stl_loads(tmp_path):
    import trimesh

    trimesh.creation.box(extents=[1, 1, 1]).export(tmp_path / "box.stl")
    assert _only(tmp_path, mesh_file("box.stl", 'material = "white"')).faces.shape == (12, 3)


# ----------------------------------------------------------------------------- built-in scenes
def test_unknown_builtin_scene_lists_the_builtin_names(tmp_path, monkeypatch):
    folder = tmp_path / "builtin"
    folder.mkdir()
    write(folder, scene_text(), "alpha.toml")
    write(folder, scene_text(), "beta.toml")
    monkeypatch.setattr(scene_module, "builtin_scenes_dir", lambda: folder)
    monkeypatch.setattr(data_module, "builtin_scenes_dir", lambda: folder)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SceneError) as info:
        load_scene("gamma")
    message = str(info.value)
    assert "gamma" in message and "built-in" in message and "alpha, beta" in message
    assert load_scene("alpha").name == "alpha"


def test_unknown_builtin_scene_lists_the_shipped_names(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SceneError) as info:
        load_scene("no-such-scene-xyz")
    message = str(info.value)
    assert "no-such-scene-xyz" in message and "built-in" in message
    for name in data_module.builtin_scene_names():
        assert name in message


def test_zip_member_loads(tmp_path):
    import zipfile

    with zipfile.ZipFile(tmp_path / "pack.zip", "w") as z:
        z.writestr("inner/m.ply", ascii_ply(QUAD_V, QUAD_F))
    g = _only(tmp_path, mesh_file("pack.zip", 'material = "white"\nmember = "inner/m.ply"'))
    np.testing.assert_allclose(g.vertices, QUAD_V)


@pytest.mark.parametrize("member, culprits", [(None, ["meshes[0].member", "is required"]),
                                              ("nope.ply", ["meshes[0].member", "'nope.ply'", "inner/m.ply"])])
def test_zip_member_missing(tmp_path, member, culprits):
    import zipfile

    with zipfile.ZipFile(tmp_path / "pack.zip", "w") as z:
        z.writestr("inner/m.ply", ascii_ply(QUAD_V, QUAD_F))
    extra = 'material = "white"' + (f'\nmember = "{member}"' if member else "")
    scene_error(tmp_path, scene_text(meshes=mesh_file("pack.zip", extra)), *culprits)


# ----------------------------------------------------------------------------- extends
def test_extends_merges_over_the_base(tmp_path):
    (tmp_path / "base").mkdir()
    write(tmp_path / "base", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "tri.obj")
    write(tmp_path / "base", scene_text(meshes=mesh_file("tri.obj", 'material = "white"'),
                                        render="[render]\nerror = 0.05\nseed = 4\n"), "base.toml")
    variant = write(tmp_path, 'extends = "base/base.toml"\n[render]\nseed = 7\n[materials.white]\ndiffuse = 0.25\n')
    scene = load_scene(variant)
    assert (scene.name, scene.render.error, scene.render.seed) == ("scene", 0.05, 7)  # key by key
    assert scene.materials[0].diffuse.tolist() == [0.25] * 3
    assert scene.polygons == 1  # the base's tri.obj, relative to the base


@pytest.mark.parametrize("text, message", [('extends = "nope.toml"', "not found"), ("extends = 3", "file name"),
                                           ('extends = "scene.toml"', "a cycle")])
def test_bad_extends(tmp_path, text, message):
    with pytest.raises(SceneError, match=message):
        load_scene(write(tmp_path, text + "\n"))


def test_extends_cycle_through_two_files(tmp_path):
    write(tmp_path, 'extends = "b.toml"\n', "a.toml")
    write(tmp_path, 'extends = "a.toml"\n', "b.toml")
    a, b = (str((tmp_path / name).resolve()) for name in ("a.toml", "b.toml"))
    with pytest.raises(SceneError, match=re.escape(f"a cycle ({a} -> {b} -> {a})")):  # (b's part was left out)
        load_scene(tmp_path / "a.toml")
    with pytest.raises(SceneError, match=re.escape(f"a cycle ({a} -> {a})")):
        load_scene(write(tmp_path, 'extends = "a.toml"\n', "a.toml"))


def test_the_scene_box_is_computed_once_for_the_scene_and_its_resolutions(monkeypatch):
    """Every render works on a ``with_resolution`` copy of its scene: the copies share the
    scene's box (each computing its own took 75 ms a render on conference), read-only."""
    from coherent_lightcuts import render

    scene = load_scene("cornell")
    built, real = [], scene_module.Scene._bounds

    def counted(s):
        built.append(s)
        return real(s)

    monkeypatch.setattr(scene_module.Scene, "_bounds", counted)
    box = scene.bounds
    assert scene.with_resolution(8, 6).bounds is box
    render(scene, "lightcuts", width=8, height=6, workers=1)
    assert len(built) == 1
    assert not box.flags.writeable
    points = np.concatenate([scene.geometry.vertices] + [p.position[None] for p in scene.point_lights])
    np.testing.assert_array_equal(box, [points.min(axis=0), points.max(axis=0)])


def test_the_scenes_box_holds_every_vertex_and_point_light(tmp_path):
    # Scene.bounds (the ray offset's scale) from the box the loader keeps, against the
    # coordinates themselves: a point light beyond the geometry widens it, on one axis.
    lights = LIGHT + '[[lights]]\ntype = "point"\nposition = [0.5, -3, 0.25]\nintensity = 1.0\n'
    scene = load_scene(write(tmp_path, scene_text(lights=lights)))
    every = np.concatenate([scene.geometry.vertices, [p.position for p in scene.point_lights]])
    assert scene.bounds.tobytes() == np.stack([every.min(axis=0), every.max(axis=0)]).tobytes()
    assert scene.bounds[0, 1] == -3 and scene.bounds[1, 2] == 1


@pytest.mark.parametrize("width, height, culprit", [(-5, 3, "width"), (16.5, 12, "width"), (0, 3, "width"),
                                                    (16, True, "height"), (None, np.float64(12), "height")])
def test_bad_resolutions_are_value_errors_naming_the_side(width, height, culprit):
    scene = load_scene("cornell")
    with pytest.raises(ValueError, match=rf"^{culprit} must be an integer in \[1, 65536\], got "):
        scene.with_resolution(width, height)
    kept = scene.with_resolution(None, None).camera, scene.with_resolution(8).camera  # (one side: the aspect kept)
    assert (kept[0].width, kept[0].height, kept[1].width, kept[1].height) == (640, 480, 8, 6)


@pytest.mark.parametrize("method", ["vpls", "light_trees"])
@pytest.mark.parametrize("options, message", [
    ({"seed": -1}, r"^seed must be an integer >= 0, got -1$"),
    ({"seed": "a"}, r"^seed must be an integer >= 0, got 'a'$"),
    ({"seed": 1.0}, r"^seed must be an integer >= 0, got 1.0$"),
    ({"indirect_vpls": -5}, r"^indirect_vpls must be an integer in \[0, 1073741824\], got -5$"),
    ({"indirect_vpls": 2.5}, r"^indirect_vpls must be an integer in \[0, 1073741824\], got 2.5$"),
])
def test_bad_vpl_seeds_and_counts_are_value_errors_as_in_render(method, options, message):
    scene = load_scene("cornell")
    with pytest.raises(ValueError, match=message):
        getattr(scene, method)(**options)


def test_info_counts_the_vpls_the_scene_generates(tmp_path):
    # info() (before generation) and VPLSet.counts() (after) under the same keys and meaning:
    # the indirect VPLs are oriented ones, counted in both.
    scene = load_scene(write(tmp_path, scene_text(lights=LIGHT + AREA_LIGHT, render="[render]\nindirect_vpls = 40")))
    assert scene.info()["vpls"] == scene.vpls().counts() == {"omni": 1, "oriented": 56, "directional": 0,
                                                             "indirect": 40}


@pytest.mark.parametrize("key, line", [("Kd", "Kd 5 nan -1"), ("Ks", "Ks nan 0 0"), ("Ns", "Ns nan")])
def test_mtl_values_that_are_not_finite_name_the_material(tmp_path, key, line):
    """np.clip keeps NaN: a NaN Kd reached the core, whose error named no file."""
    (tmp_path / "two.obj").write_text(OBJ)
    (tmp_path / "two.mtl").write_text(MTL.replace({"Kd": "Kd 0.8 0.1 0.1", "Ks": "Ks 0.2 0.2 0.2",
                                                   "Ns": "Ns 50"}[key], line, 1))
    with pytest.raises(SceneError, match=rf"two\.obj.*MTL material 'red': {key} must be finite"):
        load(tmp_path, scene_text(materials="", meshes=mesh_file("two.obj")))


@pytest.mark.parametrize("kind", ["fifo", "device", "folder"])
def test_a_mesh_file_that_is_no_regular_file_is_refused_at_once(tmp_path, kind):
    """A pipe nobody writes to made the load hang forever, and /dev/zero read until memory ran
    out (tests/pipe_reads.py: were the pipe read, the test fails rather than hangs)."""
    name = {"fifo": "mesh.obj", "device": "/dev/null", "folder": "mesh.obj"}[kind]
    if kind == "fifo":
        os.mkfifo(tmp_path / "mesh.obj")
    elif kind == "folder":
        (tmp_path / "mesh.obj").mkdir()
    error = load_beside(tmp_path / "mesh.obj", lambda: load(tmp_path, scene_text(meshes=mesh_file(name, 'material = "white"'))))
    assert isinstance(error, SceneError) and re.search(r"meshes\[0\]\.file.*is not a regular file", str(error)), error


@pytest.mark.parametrize("pipe", ["two.mtl", "tex.png"])
def test_an_obj_whose_mtl_library_or_texture_is_a_pipe_loads_at_once(tmp_path, pipe):
    """The mesh file was checked, not the files trimesh reads beside it: an MTL library or a
    texture (map_Kd, never used here) that is a pipe hung the load. The library is refused,
    naming it; the texture is skipped, as a missing one is, and the materials still load
    (tests/pipe_reads.py: were the pipe read, the test fails rather than hangs)."""
    (tmp_path / "two.obj").write_text(OBJ)
    if pipe == "tex.png":
        (tmp_path / "two.mtl").write_text(MTL.replace("Ns 50", "Ns 50\nmap_Kd tex.png"))
    os.mkfifo(tmp_path / pipe)
    outcome = load_beside(tmp_path / pipe, lambda: load(tmp_path, scene_text(materials="", meshes=mesh_file("two.obj"))))
    if pipe == "two.mtl":
        assert isinstance(outcome, SceneError), outcome
        assert re.search(r"meshes\[0\]\.file.*two\.obj: its MTL library .*two\.mtl is not a regular file", str(outcome))
    else:
        assert sorted(m.name for m in outcome.materials) == ["glossy", "red"], outcome


@pytest.mark.parametrize("table, key, value", [("lights", "position", "[0, 0, 1%s]"), ("lights", "intensity", "1%s"),
                                               ("lights", "intensity", "[1%s, 1, 1]"), ("render", "error", "1%s")])
def test_integers_beyond_every_float_are_scene_errors_naming_the_key(tmp_path, table, key, value):
    """TOML integers have no limit: one of 400 digits gave a bare OverflowError (and the CLI a traceback)."""
    huge = value % ("0" * 400)
    if table == "render":
        text = scene_text(render=f"[render]\n{key} = {huge}\n")
    else:
        text = scene_text(lights='[[lights]]\ntype = "point"\nposition = [0, 0, 1]\nintensity = 1.0\n'
                          .replace(f"{key} = " + ("[0, 0, 1]" if key == "position" else "1.0"), f"{key} = {huge}"))
    with pytest.raises(SceneError, match=rf"{key}.*(finite|<=)"):
        load(tmp_path, text)


def test_face_indices_beyond_int64_are_a_scene_error(tmp_path):
    mesh = ('[[meshes]]\nshape = "triangles"\nvertices = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]\n'
            f'faces = [[0, 1, 1{"0" * 30}]]\nmaterial = "white"\n')
    with pytest.raises(SceneError, match=r"faces.*beyond int64"):
        load(tmp_path, scene_text(meshes=mesh))


def test_an_integer_python_will_not_convert_is_a_scene_error_naming_the_file(tmp_path):
    """tomllib refuses integers of over 4,300 digits with a bare ValueError."""
    path = write(tmp_path, scene_text(lights=LIGHT.replace("intensity = 1.0", "intensity = 1" + "0" * 5000)))
    with pytest.raises(SceneError, match=rf"^{re.escape(str(path))}: cannot read: .*4300 digits"):
        load_scene(path)


def test_scene_file_defaults(tmp_path):
    """The documented defaults of keys a scene file leaves out (review 22b): an area light's
    1000 VPLs, a 40° field of view, the pbrt layout of an environment map."""
    lights = AREA_LIGHT.replace("vpls = 16\n", "") + '[[lights]]\ntype = "envmap"\nradiance = 0.5\n'
    scene = load(tmp_path, scene_text(lights=lights))
    assert scene.area_lights[0].vpls == 1000
    assert scene.camera.fov_deg == 40.0
    assert scene.envmaps[0].layout == "pbrt"
