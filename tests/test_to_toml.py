"""Scene.to_toml and ``coherent-lightcuts convert``: the TOML written for a scene (from a
Mitsuba file or a TOML file) loads to the same triangles, materials, lights and camera."""

from __future__ import annotations

import textwrap
import tomllib
import warnings
from pathlib import Path

import numpy as np
import pytest

from coherent_lightcuts import SceneError, SceneWarning, cli, data, load_scene
from scene_text import load_toml


def same_scene(a, b) -> None:
    """Every part of two scenes that a render reads, equal."""
    ga, gb = a.geometry, b.geometry
    np.testing.assert_array_equal(ga.vertices[ga.faces], gb.vertices[gb.faces])
    np.testing.assert_array_equal(ga.vertex_normals[ga.faces], gb.vertex_normals[gb.faces])
    for name in ("face_smooth", "face_emission"):
        np.testing.assert_array_equal(getattr(ga, name), getattr(gb, name), err_msg=name)
    assert [a.materials[m].name for m in ga.face_material] == [b.materials[m].name for m in gb.face_material]
    assert len(a.materials) == len(b.materials)
    for ma, mb in zip(a.materials, b.materials):
        assert ma.name == mb.name and ma.exponent == mb.exponent
        np.testing.assert_array_equal(ma.diffuse, mb.diffuse)
        np.testing.assert_array_equal(ma.specular, mb.specular)
    for field in ("position", "look_at", "up"):
        np.testing.assert_array_equal(getattr(a.camera, field), getattr(b.camera, field), err_msg=field)
    assert (a.camera.fov_deg, a.camera.width, a.camera.height) == (b.camera.fov_deg, b.camera.width, b.camera.height)
    assert len(a.point_lights) == len(b.point_lights) and len(a.directional_lights) == len(b.directional_lights)
    for pa, pb in zip(a.point_lights, b.point_lights):
        np.testing.assert_array_equal(pa.position, pb.position)
        np.testing.assert_array_equal(pa.intensity, pb.intensity)
    for da, db in zip(a.directional_lights, b.directional_lights):
        np.testing.assert_allclose(da.direction, db.direction, rtol=0, atol=1e-15)  # normalised again
        np.testing.assert_array_equal(da.irradiance, db.irradiance)
    assert len(a.area_lights) == len(b.area_lights)
    for la, lb in zip(a.area_lights, b.area_lights):
        np.testing.assert_array_equal(la.triangles, lb.triangles)
        np.testing.assert_array_equal(la.radiance, lb.radiance)
        assert la.vpls == lb.vpls
    assert len(a.envmaps) == len(b.envmaps)
    for ea, eb in zip(a.envmaps, b.envmaps):
        np.testing.assert_array_equal(ea.radiance, eb.radiance)
        np.testing.assert_array_equal(ea.rotation, eb.rotation)
        assert (ea.layout, ea.vpls) == (eb.layout, eb.vpls)
    assert a.render == b.render


def round_trip(scene, folder: Path):
    path = folder / "converted.toml"
    text = scene.to_toml(path)
    assert path.read_text(encoding="utf-8") == text
    tomllib.loads(text)  # valid TOML
    again = load_scene(path)
    same_scene(scene, again)
    return again, text


def quiet(path, **options):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SceneWarning)
        return load_scene(path, **options)


@pytest.mark.data
@pytest.mark.parametrize("name", ["cbox.xml", "cbox-rgb.xml"])
def test_mitsuba_cornell_box_round_trips(tmp_path, name):
    folder = data.data_dir()
    if folder is None or not (folder / "cornell-box/mitsuba-cbox" / name).is_file():
        pytest.skip("needs the shared data directory")
    scene = quiet(folder / "cornell-box/mitsuba-cbox" / name, area_vpls=300)
    _, text = round_trip(scene, tmp_path)
    assert str(folder / "cornell-box/mitsuba-cbox/meshes/cbox_floor.obj") in text  # outside: absolute


MITSUBA = """<scene version="3.0.0">
    <sensor type="perspective">
        <float name="fov" value="45"/><string name="fov_axis" value="y"/>
        <transform name="to_world"><lookat origin="0, 1, -5" target="0, 0, 0" up="0, 1, 0"/></transform>
        <film type="hdrfilm"><integer name="width" value="32"/><integer name="height" value="24"/></film>
    </sensor>
    <bsdf type="roughconductor" id="metal"><float name="alpha" value="0.2"/></bsdf>
    <shape type="obj"><string name="filename" value="meshes/tri.obj"/>
        <transform name="to_world"><scale x="-2"/><rotate y="1" angle="20"/><translate z="1"/></transform>
        <boolean name="flip_normals" value="true"/><ref id="metal"/></shape>
    <shape type="rectangle"><boolean name="flip_normals" value="true"/>
        <bsdf type="roughplastic"><rgb name="diffuse_reflectance" value="0.2, 0.4, 0.6"/></bsdf></shape>
    <shape type="cube"><transform name="to_world"><matrix value="1 0.2 0 0  0 1 0 0.5  0 0 2 0  0 0 0 1"/></transform>
    </shape>
    <shape type="disk"><bsdf type="diffuse"><float name="reflectance" value="0.3"/></bsdf></shape>
    <shape type="sphere"><point name="center" x="1" y="1" z="1"/><float name="radius" value="0.25"/>
        <emitter type="area"><rgb name="radiance" value="5, 4, 3"/></emitter></shape>
    <shape type="rectangle"><transform name="to_world"><translate y="2"/></transform>
        <emitter type="area"><spectrum name="radiance" value="400:1, 700:2"/></emitter></shape>
    <emitter type="point"><point name="position" x="0" y="3" z="0"/><rgb name="intensity" value="2"/></emitter>
    <emitter type="directional"><vector name="direction" x="1" y="-3" z="0.5"/></emitter>
    <emitter type="envmap"><string name="filename" value="sky.exr"/><float name="scale" value="0.5"/>
        <transform name="to_world"><rotate x="1" angle="25"/></transform></emitter>
    <emitter type="constant"><rgb name="radiance" value="0.1"/></emitter>
</scene>
"""


def test_every_mitsuba_shape_and_emitter_round_trips(tmp_path):
    import OpenEXR

    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / "tri.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n")
    sky = np.random.default_rng(0).uniform(0, 1, (8, 16, 3)).astype(np.float32)
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {"RGB": sky}).write(str(tmp_path / "sky.exr"))
    (tmp_path / "scene.xml").write_text(MITSUBA)
    scene = quiet(tmp_path / "scene.xml", area_vpls=50, envmap_vpls=20)
    again, text = round_trip(scene, tmp_path)
    assert 'file = "meshes/tri.obj"' in text and 'file = "sky.exr"' in text  # inside the folder: relative
    assert len(again.envmaps) == 2 and sum(a.vpls for a in again.area_lights) == 50
    np.testing.assert_array_equal(again.vpls().intensity, scene.vpls().intensity)


@pytest.mark.parametrize("name", ["cornell", "shirley6"])
def test_builtin_scenes_round_trip(tmp_path, name):
    round_trip(load_scene(name), tmp_path)


@pytest.mark.data
@pytest.mark.parametrize("name", ["statues-diffuse", "conference-diffuse"])
def test_data_scenes_round_trip(tmp_path, name):
    """MTL materials, diffuse_only variants, zip members and data: paths."""
    if data.data_dir() is None:
        pytest.skip("needs the shared data directory")
    scene = load_scene(name)
    _, text = round_trip(scene, tmp_path)
    assert 'file = "data:' in text


def test_a_toml_scene_with_relative_files_round_trips_from_elsewhere(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "quad.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n")
    (tmp_path / "a" / "scene.toml").write_text(textwrap.dedent("""
        [camera]
        position = [0.5, 0.5, 3]
        look_at = [0.5, 0.5, 0]
        width = 8
        height = 6
        [materials.grey]
        diffuse = 0.5
        [[meshes]]
        file = "quad.obj"
        material = "grey"
        transform = { scale = [1, -1, 1], rotate_deg = [0, 0, 30] }
        [[lights]]
        type = "area"
        shape = "quad"
        corners = [[0, 0, 1], [0, 1, 1], [1, 1, 1], [1, 0, 1]]
        radiance = { wavelengths_nm = [400, 700], values = [1, 2] }
        vpls = 12
        [render]
        method = "lightcuts"
        error = 0.05
    """))
    scene = load_scene(tmp_path / "a" / "scene.toml")
    (tmp_path / "b").mkdir()
    again, text = round_trip(scene, tmp_path / "b")
    assert str(tmp_path / "a" / "quad.obj") in text and again.render.method == "lightcuts"


def test_convert_command(tmp_path, capsys):
    (tmp_path / "scene.xml").write_text("""<scene version="3.0.0">
        <sensor type="perspective"><film type="hdrfilm"><integer name="width" value="$w"/></film></sensor>
        <shape type="rectangle"><emitter type="area"/></shape></scene>""")
    out = tmp_path / "scene.toml"
    assert cli.main(["convert", str(tmp_path / "scene.xml"), str(out), "-D", "w=10", "--area-vpls", "9"]) == 0
    assert "1 lights" in capsys.readouterr().out
    scene = load_scene(out)
    assert scene.camera.width == 10 and scene.area_lights[0].vpls == 9
    assert cli.main(["convert", str(tmp_path / "scene.xml"), str(tmp_path / "x.json")]) == 2
    assert "must be a .toml file" in capsys.readouterr().err


def test_a_scene_without_sources_is_refused():
    import dataclasses

    scene = dataclasses.replace(load_scene("cornell"), sources=None)
    with pytest.raises(ValueError, match="records no sources"):
        scene.to_toml()


# ----------------------------------------------------------------------------- the keys to_toml needs
CAMERA = "[camera]\nposition = [0, 0, 3]\nlook_at = [0, 0, 0]\nwidth = 8\nheight = 6\n[materials.m]\ndiffuse = 0.5\n"
LIGHT = '[[lights]]\ntype = "point"\nposition = [0, 0, 1]\nintensity = 1\n'
TRIANGLE = 'shape = "triangles"\nvertices = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]\nfaces = [[0, 1, 2]]\nmaterial = "m"\n'


def scene_of(tmp_path, text):
    return load_toml(tmp_path, CAMERA + text + LIGHT, "s")


def test_matrix_transform_flip_normals_and_triangles(tmp_path):
    matrix = "[[0, -1, 0, 1], [1, 0, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]]"  # a rotation and a mirror in z
    scene = scene_of(tmp_path, f"[[meshes]]\n{TRIANGLE}transform = {{ matrix = {matrix} }}\n")
    tri = scene.geometry.vertices[scene.geometry.faces][0]
    np.testing.assert_array_equal(np.sort(tri, axis=0), np.sort([[1, 0, 0], [1, 1, 0], [0, 0, 0]], axis=0))
    assert np.cross(tri[1] - tri[0], tri[2] - tri[0])[2] < 0  # mirrored: its normal follows, to -z
    flipped = scene_of(tmp_path, f"[[meshes]]\n{TRIANGLE}transform = {{ matrix = {matrix} }}\nflip_normals = true\n")
    tri = flipped.geometry.vertices[flipped.geometry.faces][0]
    assert np.cross(tri[1] - tri[0], tri[2] - tri[0])[2] > 0


@pytest.mark.parametrize("mesh, key, message", [
    ('transform = { matrix = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]] }', "matrix", "affine"),
    ('transform = { matrix = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1]] }', "matrix", "invertible"),
    ('transform = { matrix = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], scale = 2 }', "matrix",
     "excludes"),
    ("flip_normals = 1", "flip_normals", "true or false"),
])
def test_bad_matrix_and_flag(tmp_path, mesh, key, message):
    with pytest.raises(SceneError, match=rf"meshes\[0\]\.(transform\.)?{key}: .*{message}"):
        scene_of(tmp_path, f"[[meshes]]\n{TRIANGLE}{mesh}\n")


@pytest.mark.parametrize("faces, message", [("[[0, 1, 3]]", "must index the 3 vertices"),
                                            ("[[0, 1]]", "list of"), ("[[0, 1, 2.0]]", "list of"),
                                            ("[]", "at least one face")])
def test_bad_triangles(tmp_path, faces, message):
    text = TRIANGLE.replace("faces = [[0, 1, 2]]", f"faces = {faces}")
    with pytest.raises(SceneError, match=rf"meshes\[0\]\.faces: .*{message}"):
        scene_of(tmp_path, f"[[meshes]]\n{text}")


@pytest.mark.parametrize("env, key, message", [
    ('radiance = 1\nrotation = [[1, 0, 0], [0, 2, 0], [0, 0, 1]]', "rotation", "rotation matrix"),
    ('radiance = 1\nrotation = [[1, 0, 0], [0, 1, 0], [0, 0, -1]]', "rotation", "rotation matrix"),
    ('radiance = 1\nrotation = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]\nrotate_deg = [0, 0, 0]', "rotation", "excludes"),
    ('file = "sky.exr"\nradiance = 1', "radiance", "excludes `file`"),
    ("vpls = 3", "file", "is required"),
])
def test_bad_environment(tmp_path, env, key, message):
    at = rf"lights\[0\]\.{key}" if key else r"lights\[0\]"
    with pytest.raises(SceneError, match=rf"{at}: .*{message}"):
        scene_of(tmp_path, f'[[meshes]]\n{TRIANGLE}[[lights]]\ntype = "envmap"\n{env}\n')


def test_constant_environment_in_toml(tmp_path):
    scene = scene_of(tmp_path, f'[[meshes]]\n{TRIANGLE}[[lights]]\ntype = "envmap"\nradiance = [1, 2, 3]\nvpls = 8\n')
    env = scene.envmaps[0]
    np.testing.assert_array_equal(env.lookup(np.array([[0.3, -0.2, 0.9]])), [[1, 2, 3]])
    assert env.vpls == 8


def test_to_toml_writes_a_toml_name_only(tmp_path):
    """load_scene reads by the suffix: TOML in x.xml would be parsed as Mitsuba."""
    scene = load_scene("cornell-direct")
    with pytest.raises(ValueError, match=r"x\.xml: to_toml writes a \.toml file"):
        scene.to_toml(tmp_path / "x.xml")
    assert list(tmp_path.iterdir()) == []
