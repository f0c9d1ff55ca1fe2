"""Mitsuba 3 XML scenes: Mitsuba's semantics (checked against formulas from its sources and,
where the ``peers`` extra is installed, against Mitsuba itself), the Cornell box of the
shared data against the built-in one, and every bad input a SceneError naming the element,
its id and its line."""

from __future__ import annotations

import math
import re
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest

from coherent_lightcuts import SceneError, SceneWarning, color, data, load_scene, render
from coherent_lightcuts import mitsuba_bsdf, mitsuba_xml
from coherent_lightcuts.scene import MAX_VPLS
from pipe_reads import load_beside

CBOX = "cornell-box/mitsuba-cbox"


def xml(body: str, version: str = "3.0.0") -> str:
    return f'<scene version="{version}">\n{textwrap.dedent(body)}\n</scene>\n'


SENSOR = """
<sensor type="perspective">
    <float name="fov" value="40"/>
    <transform name="to_world"><lookat origin="0, 0, -4" target="0, 0, 0" up="0, 1, 0"/></transform>
    <film type="hdrfilm"><integer name="width" value="40"/><integer name="height" value="30"/></film>
</sensor>
"""
LIGHT = '<emitter type="point"><point name="position" x="0" y="0" z="-2"/><rgb name="intensity" value="1"/></emitter>'
RECT = '<shape type="rectangle"><bsdf type="diffuse"/></shape>'


def write(folder: Path, text: str, name: str = "scene.xml") -> Path:
    path = folder / name
    path.write_text(text, encoding="utf-8")
    return path


def load(folder: Path, body: str, **options):
    """Load a scene of ``body`` (sensor, light and rectangle added unless given), warnings silenced."""
    parts = [body]
    if "<sensor" not in body:
        parts.append(SENSOR)
    if "<emitter" not in body:
        parts.append(LIGHT)
    if "<shape" not in body:
        parts.append(RECT)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SceneWarning)
        return load_scene(write(folder, xml("\n".join(parts))), **options)


def line_of(text: str, needle: str) -> int:
    return next(k for k, line in enumerate(text.splitlines(), 1) if needle in line)


def cbox_path(name: str) -> Path:
    folder = data.data_dir()
    if folder is None or not (folder / CBOX / name).is_file():
        pytest.skip("needs the shared data directory (cornell-box/mitsuba-cbox)")
    return folder / CBOX / name


def load_quietly(path, **options):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SceneWarning)
        return load_scene(path, **options)


# ----------------------------------------------------------------------------- the Cornell box
@pytest.mark.data
def test_cbox_loads_with_one_warning_per_ignored_element():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        scene = load_scene(cbox_path("cbox.xml"))
    messages = [str(w.message) for w in caught if issubclass(w.category, SceneWarning)]
    assert len(messages) == len(set(messages))
    for what in ('<integrator type="path">', '<sampler type="independent">', '<rfilter type="gaussian">',
                 "near_clip", "far_clip"):
        assert sum(what in m for m in messages) == 1, (what, messages)
    assert (scene.camera.width, scene.camera.height) == (256, 256)
    assert scene.polygons == 38 and len(scene.area_lights) == 1 and scene.area_lights[0].vpls == 1000
    assert [m.name for m in scene.materials] == ["light", "white", "green", "red", "box"]  # order of use


@pytest.mark.data
def test_cbox_is_the_builtin_cornell_box():
    """cbox.xml describes the box of the built-in scene (its TOML follows that file): the same
    triangles (in millimetres there, metres here), camera, spectra and 0.5 mm luminaire offset.
    The renders of both agree to float rounding (radiance does not depend on the unit)."""
    ours = load_scene("cornell-direct")
    theirs = load_quietly(cbox_path("cbox.xml"), defines={"res": "64"})
    np.testing.assert_allclose(theirs.geometry.vertices[theirs.geometry.faces] * 1e-3,
                               ours.geometry.vertices[ours.geometry.faces], rtol=0, atol=1e-9)
    np.testing.assert_allclose(theirs.area_lights[0].triangles * 1e-3, ours.area_lights[0].triangles, atol=1e-9)
    np.testing.assert_allclose(theirs.area_lights[0].radiance, ours.area_lights[0].radiance, rtol=1e-12)
    by_name = {m.name: m for m in ours.materials}
    for m in theirs.materials:
        np.testing.assert_allclose(m.diffuse, by_name[m.name].diffuse, rtol=1e-12)
    np.testing.assert_allclose(theirs.camera.position * 1e-3, ours.camera.position, atol=1e-12)
    assert theirs.camera.fov_deg == pytest.approx(ours.camera.fov_deg, abs=1e-9)
    a = render(ours, "brute", width=64, height=48, workers=1).image
    b = render(theirs, "brute", width=64, height=48, workers=1).image
    y_a, y_b = color.luminance(a), color.luminance(b)
    assert abs(y_b.mean() / y_a.mean() - 1) < 1e-3
    assert np.abs(y_b - y_a).mean() < 0.01 * y_a.mean()


@pytest.mark.data
def test_cbox_rgb_differs_from_cbox_only_in_its_colours():
    """cbox-rgb.xml (fragments included, the emitter by reference) has cbox.xml's triangles,
    camera and materials per face; its colours are its own RGB values: purple boxes
    (0.45, 0.30, 0.90), other RGB albedos, and a light of (18.387, 10.9873, 2.75357), not the
    spectra's RGB (these differ by up to 20%, so its image is not the built-in box's)."""
    spectral = load_quietly(cbox_path("cbox.xml"))
    rgb = load_quietly(cbox_path("cbox-rgb.xml"))
    np.testing.assert_array_equal(rgb.geometry.vertices[rgb.geometry.faces],
                                  spectral.geometry.vertices[spectral.geometry.faces])
    names = lambda s: [s.materials[m].name for m in s.geometry.face_material]  # noqa: E731
    assert names(rgb) == names(spectral)
    albedo = {m.name: m.diffuse.tolist() for m in rgb.materials}
    assert albedo["box"] == [0.45, 0.30, 0.90]
    assert albedo["white"] == [0.885809, 0.698859, 0.666422]
    assert rgb.area_lights[0].radiance.tolist() == [18.387, 10.9873, 2.75357]
    np.testing.assert_array_equal(rgb.area_lights[0].triangles, spectral.area_lights[0].triangles)


# ----------------------------------------------------------------------------- the file
def test_defaults_and_defines(tmp_path):
    body = """
    <default name="res" value="20"/>
    <default name="fov" value="30"/>
    <sensor type="perspective">
        <float name="fov" value="$fov"/>
        <film type="hdrfilm"><integer name="width" value="$res"/><integer name="height" value="$res"/></film>
    </sensor>
    """
    assert load(tmp_path, body).camera.width == 20
    scene = load(tmp_path, body, defines={"res": "12", "fov": "50"})
    assert (scene.camera.width, scene.camera.fov_deg) == (12, pytest.approx(50.0))
    with pytest.warns(SceneWarning, match="unused parameters: nope=1"):
        load_scene(write(tmp_path, xml(body + LIGHT + RECT)), defines={"nope": "1"})


def test_longest_parameter_name_first_and_escaped_dollar(tmp_path):
    body = """
    <default name="w" value="7"/>
    <default name="width" value="9"/>
    <sensor type="perspective">
        <string name="fov_axis" value="x"/>
        <film type="hdrfilm"><integer name="width" value="$width"/><integer name="height" value="$w"/></film>
    </sensor>
    <shape type="obj"><string name="filename" value="\\$x.obj"/></shape>
    """
    write(tmp_path, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "$x.obj")
    scene = load(tmp_path, body)
    assert (scene.camera.width, scene.camera.height) == (9, 7)


def test_include_ref_and_alias(tmp_path):
    (tmp_path / "parts").mkdir()
    write(tmp_path / "parts", xml('<bsdf type="diffuse" id="grey"><rgb name="reflectance" value="0.25"/></bsdf>'),
          "bsdfs.xml")
    write(tmp_path / "parts", xml('<include filename="bsdfs.xml"/>'), "nested.xml")  # relative to itself
    body = """
    <include filename="parts/nested.xml"/>
    <alias id="grey" as="gray"/>
    <shape type="rectangle"><ref id="gray"/></shape>
    <shape type="cube"><ref name="bsdf" id="later"/></shape>
    <bsdf type="diffuse" id="later"><float name="reflectance" value="0.75"/></bsdf>
    """
    scene = load(tmp_path, body)
    assert [(m.name, m.diffuse.tolist()) for m in scene.materials] == [("grey", [0.25] * 3), ("later", [0.75] * 3)]
    assert scene.polygons == 2 + 12


def test_an_included_file_may_hold_one_object_as_its_root(tmp_path):
    """As in Mitsuba, every file's root carries a version: an <emitter> or <bsdf> file is
    included as that object; a non-scene root without a type is refused, naming it."""
    write(tmp_path, '<emitter version="3.0.0" type="point"><point name="position" x="0" y="0" z="-2"/>'
                    '<rgb name="intensity" value="3"/></emitter>', "light.xml")
    write(tmp_path, '<bsdf version="3.0.0" type="diffuse" id="paint"><rgb name="reflectance" value="0.5"/></bsdf>',
          "paint.xml")
    scene = load(tmp_path, SENSOR + '<include filename="light.xml"/><include filename="paint.xml"/>'
                 '<shape type="rectangle"><ref id="paint"/></shape>')
    assert [p.intensity.tolist() for p in scene.point_lights][0] == [3.0] * 3  # (then load()'s own light)
    assert [(m.name, m.diffuse.tolist()) for m in scene.materials] == [("paint", [0.5] * 3)]
    write(tmp_path, '<emitter version="3.0.0"/>', "untyped.xml")
    with pytest.raises(SceneError, match=r"untyped\.xml:1.*type"):
        load(tmp_path, SENSOR + RECT + '<include filename="untyped.xml"/>')


def test_old_files_get_mitsubas_upgrade(tmp_path):
    text = xml("""
    <sensor type="perspective">
        <float name="fov" value="40"/><string name="fovAxis" value="y"/>
        <film type="hdrfilm"><integer name="width" value="40"/><integer name="height" value="20"/></film>
    </sensor>
    <shape type="rectangle"><bsdf type="diffuse"><rgb name="diffuseReflectance" value="0.3"/></bsdf></shape>
    """ + LIGHT, version="0.6.0")
    scene = load_scene(write(tmp_path, text))
    assert scene.camera.fov_deg == pytest.approx(40.0)
    assert scene.materials[0].diffuse.tolist() == [0.3] * 3


# ----------------------------------------------------------------------------- camera
def _sensor(fov: float, axis: str, width: int, height: int, transform: str = "") -> str:
    return f"""<sensor type="perspective">
        <float name="fov" value="{fov}"/><string name="fov_axis" value="{axis}"/>
        <transform name="to_world">{transform or '<lookat origin="0,0,0" target="0,0,1" up="0,1,0"/>'}</transform>
        <film type="hdrfilm"><integer name="width" value="{width}"/><integer name="height" value="{height}"/></film>
    </sensor>"""


def _edge_angles(camera) -> tuple[float, float]:
    """Angles (degrees) between the image's outer edges, horizontally and vertically, from
    the rays through the pixel centres (extrapolated by half a pixel)."""
    forward, right, up = camera.basis()
    _, d = camera.rays()
    d = d.reshape(camera.height, camera.width, 3)
    tan_x = (d[0, -1] @ right) / (d[0, -1] @ forward) * camera.width / (camera.width - 1)
    tan_y = (d[0, 0] @ up) / (d[0, 0] @ forward) * camera.height / (camera.height - 1)
    return 2 * math.degrees(math.atan(abs(tan_x))), 2 * math.degrees(math.atan(abs(tan_y)))


@pytest.mark.parametrize("axis, width, height, angle_x", [
    ("x", 60, 30, 50.0), ("y", 60, 30, None), ("smaller", 60, 30, None), ("smaller", 30, 60, 50.0),
    ("larger", 60, 30, 50.0), ("larger", 30, 60, None), ("diagonal", 60, 30, None)])
def test_fov_axis(tmp_path, axis, width, height, angle_x):
    scene = load(tmp_path, _sensor(50, axis, width, height))
    got_x, got_y = _edge_angles(scene.camera)
    if axis == "diagonal":  # the diagonal's half-angle tangent is the hypotenuse of the two
        assert math.hypot(math.tan(math.radians(got_x / 2)), math.tan(math.radians(got_y / 2))) == \
            pytest.approx(math.tan(math.radians(25)), rel=1e-9)
    elif angle_x is not None:
        assert got_x == pytest.approx(angle_x, rel=1e-9)
    else:
        assert got_y == pytest.approx(50.0, rel=1e-9)


def test_image_x_grows_along_forward_cross_up(tmp_path):
    """Mitsuba's lookat has left = up × forward as camera x and its film x grows toward −left
    (perspective_projection scales x by −1/2): a shape on the forward × up side shows on
    the image's right, one above on its top rows."""
    body = _sensor(60, "x", 40, 40, '<lookat origin="0,0,0" target="0,0,1" up="0,1,0"/>') + """
    <emitter type="point"><point name="position" x="0" y="0" z="0"/><rgb name="intensity" value="1"/></emitter>
    <shape type="rectangle">
        <transform name="to_world"><scale value="0.2"/><translate x="-0.5" y="0.5" z="2"/></transform>
    </shape>"""
    scene = load(tmp_path, body)
    forward, right, up = scene.camera.basis()
    np.testing.assert_allclose(right, np.cross([0, 0, 1], [0, 1, 0]), atol=1e-12)  # forward × up = −x
    lit = render(scene, "brute", workers=1).image.sum(axis=2) > 0
    rows, cols = np.nonzero(lit)
    assert cols.min() > 20 and rows.max() < 20  # x < 0 is right, y > 0 is up


def test_sensor_transforms_that_are_not_rigid_are_errors(tmp_path):
    for transform, message in (('<scale value="2"/>', "rotation and a translation"),
                               ('<scale x="-1"/>', "mirrors")):
        text = xml(_sensor(40, "x", 8, 8, transform) + LIGHT + RECT)
        with pytest.raises(SceneError, match=message) as e:
            load_scene(write(tmp_path, text))
        assert f":{line_of(text, '<sensor')}:" in str(e.value) and "<sensor" in str(e.value)


def test_a_sensor_obeys_the_cameras_rules(tmp_path):
    """The camera a sensor gives is checked by Camera.problem, the rules of every camera: a
    sensor 1e13 m out loaded (a TOML camera there was refused, and so is one in code)."""
    text = xml(_sensor(40, "x", 8, 8, '<translate x="1e13"/>') + LIGHT + RECT)
    with pytest.raises(SceneError, match=r"<sensor.*the camera's position must lie within ±1e\+12 m") as e:
        load_scene(write(tmp_path, text))
    assert f":{line_of(text, '<sensor')}:" in str(e.value)


def test_a_sensor_at_the_coordinate_limit_loads(tmp_path):
    """Its look_at (position + forward, made by the reader) lies a metre beyond: the rules
    check the position, where the rays start (review 18c)."""
    text = xml(_sensor(40, "x", 8, 8, '<lookat origin="1e12, 0, 0" target="2e12, 0, 0" up="0, 0, 1"/>') + LIGHT + RECT)
    assert load_scene(write(tmp_path, text)).camera.position[0] == 1e12


# ----------------------------------------------------------------------------- transforms and shapes
def _placed(tmp_path, transform: str, shape: str = "cube", extra: str = ""):
    body = f'<shape type="{shape}"><transform name="to_world">{transform}</transform>{extra}</shape>'
    scene = load(tmp_path, body)
    geo = scene.geometry
    return geo.vertices[np.unique(geo.faces)], scene


@pytest.mark.parametrize("where", ["sensor", "shape"])
def test_a_projective_transform_is_an_error(tmp_path, where):
    """A matrix whose last row is not 0 0 0 1 loaded with that row ignored."""
    matrix = '<matrix value="1 0 0 0  0 1 0 0  0 0 1 -4  0 0 0.5 1"/>'
    body = (_sensor(40, "x", 8, 8, matrix) if where == "sensor" else
            f'<shape type="cube"><transform name="to_world">{matrix}</transform></shape>')
    with pytest.raises(SceneError, match=r"<transform.*a projective transform is not supported .*got 0 0 0\.5 1"):
        load(tmp_path, body)


@pytest.mark.parametrize("where", ["sensor", "shape"])
@pytest.mark.parametrize("op", ['<scale value="0"/>', '<scale y="0"/>', '<matrix value="1 0 0  0 1 0  1 1 0"/>',
                                '<matrix value="0.1 0.2 0.3  0.4 0.5 0.6  0.7 0.8 0.9"/>', '<scale z="1e-17"/>'])
def test_a_singular_transform_is_an_error(tmp_path, where, op):
    """A shape scaled to no area had vanished without a word (review 21b); TOML's scale 0 is
    an error too."""
    body = (_sensor(40, "x", 8, 8, op) if where == "sensor" else
            f'<shape type="cube"><transform name="to_world">{op}</transform></shape>')
    with pytest.raises(SceneError, match=r"<transform.*the transform is singular"):
        load(tmp_path, body)


def test_a_tiny_uniform_scale_is_not_singular(tmp_path):
    v, _ = _placed(tmp_path, '<scale value="1e-6"/>')
    np.testing.assert_allclose([v.min(axis=0), v.max(axis=0)], [[-1e-6] * 3, [1e-6] * 3], rtol=1e-6)


def test_transform_operations_compose_in_document_order(tmp_path):
    v, _ = _placed(tmp_path, '<translate x="1"/><scale value="2"/>')  # p -> 2 (p + (1, 0, 0))
    np.testing.assert_allclose([v.min(axis=0), v.max(axis=0)], [[0, -2, -2], [4, 2, 2]], atol=1e-12)
    v, _ = _placed(tmp_path, '<scale x="2"/><rotate z="1" angle="90"/>')  # x stretched, then x -> y
    np.testing.assert_allclose([v.min(axis=0), v.max(axis=0)], [[-1, -2, -1], [1, 2, 1]], atol=1e-12)
    v, _ = _placed(tmp_path, '<matrix value="1 0 0 5  0 1 0 0  0 0 1 0  0 0 0 1"/>')  # row-major
    np.testing.assert_allclose(v.min(axis=0), [4, -1, -1], atol=1e-12)
    v, _ = _placed(tmp_path, '<lookat origin="1, 2, 3" target="1, 2, 4" up="0, 1, 0"/>')
    np.testing.assert_allclose(v.mean(axis=0), [1, 2, 3], atol=1e-12)


def test_rotate_keeps_mitsubas_unnormalised_axis(tmp_path):
    """Mitsuba's rotate does not normalise its axis; nor does this reader (a 2·z axis and 90°:
    [[c + 0, −2s, 0], [2s, c, 0], [0, 0, c + 4(1 − c)]] = [[0, −2, 0], [2, 0, 0], [0, 0, 4]])."""
    np.testing.assert_allclose(mitsuba_xml.rotation(np.array([0.0, 0.0, 2.0]), 90.0)[:3, :3],
                               [[0, -2, 0], [2, 0, 0], [0, 0, 4]], atol=1e-12)


def _area_and_normal(scene) -> tuple[float, np.ndarray]:
    geo = scene.geometry
    tri = geo.vertices[geo.faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return 0.5 * np.linalg.norm(cross, axis=1).sum(), cross.sum(axis=0)


@pytest.mark.parametrize("shape, area", [("rectangle", 4.0), ("disk", math.pi), ("cube", 24.0),
                                         ("sphere", 4 * math.pi)])
def test_primitives_have_mitsubas_size_and_orientation(tmp_path, shape, area):
    _, scene = _placed(tmp_path, "", shape)
    got, normal_sum = _area_and_normal(scene)
    assert got == pytest.approx(area, rel=3e-3 if shape == "sphere" else 1e-12)
    if shape in ("rectangle", "disk"):  # in z = 0, normal +z
        assert np.abs(scene.geometry.vertices[:, 2]).max() == 0
        assert normal_sum[2] == pytest.approx(2 * area) and np.allclose(normal_sum[:2], 0, atol=1e-9)
    else:  # closed, outward normals: Σ over faces of (centroid · normal) area = 3·volume > 0
        geo = scene.geometry
        tri = geo.vertices[geo.faces]
        volume = np.einsum("ij,ij->", tri.mean(axis=1), np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])) / 6
        assert volume == pytest.approx(8.0 if shape == "cube" else 4 / 3 * math.pi, rel=3e-3)
    assert bool(scene.geometry.face_smooth.all()) == (shape == "sphere")


def test_sphere_centre_radius_and_to_world(tmp_path):
    v, _ = _placed(tmp_path, '<translate x="1"/>', "sphere",
                   '<point name="center" x="0" y="2" z="0"/><float name="radius" value="0.5"/>')
    np.testing.assert_allclose(np.linalg.norm(v - [1, 2, 0], axis=1), 0.5, rtol=1e-12)


@pytest.mark.parametrize("transform, flip, flipped", [("", "false", False), ("", "true", True),
                                                      ('<scale x="-1"/>', "false", False),
                                                      ('<scale x="-1"/>', "true", True),
                                                      ('<scale z="-1"/>', "false", True)])
def test_flip_normals_and_mirrors(tmp_path, transform, flip, flipped):
    """Mitsuba reverses the winding for flip_normals and for a mirroring to_world (PackedMesh::
    set_transform), so that a face's normal is its transformed normal: a rectangle (normal
    +z) mirrored in x still faces +z, mirrored in z it faces −z."""
    body = f'<boolean name="flip_normals" value="{flip}"/>'
    _, scene = _placed(tmp_path, transform, "rectangle", body)
    assert np.sign(_area_and_normal(scene)[1][2]) == (-1 if flipped else 1)


def test_obj_and_ply_files(tmp_path):
    write(tmp_path, "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n", "quad.obj")
    write(tmp_path, "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                    "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                    "0 0 1\n1 0 1\n0 1 1\n3 0 1 2\n", "tri.ply")
    body = """
    <shape type="obj"><string name="filename" value="quad.obj"/>
        <transform name="to_world"><translate z="3"/></transform></shape>
    <shape type="ply"><string name="filename" value="tri.ply"/><boolean name="face_normals" value="true"/></shape>
    """
    scene = load(tmp_path, body)
    geo = scene.geometry
    assert geo.faces.shape == (3, 3)
    assert geo.face_smooth.tolist() == [True, True, False]  # Mitsuba: vertex normals unless face_normals
    np.testing.assert_allclose(geo.vertices[geo.faces[:2]][..., 2], 3.0)


# ----------------------------------------------------------------------------- materials
def test_diffuse_defaults_and_spectra(tmp_path):
    body = """
    <shape type="rectangle"/>
    <shape type="cube"><bsdf type="twosided"><bsdf type="diffuse">
        <spectrum name="reflectance" value="400:0.2, 700:0.8"/></bsdf></bsdf></shape>
    <shape type="disk"><bsdf type="diffuse"><spectrum name="reflectance" value="0.4"/></bsdf></shape>
    """
    scene = load(tmp_path, body)
    albedo = [m.diffuse for m in scene.materials]
    np.testing.assert_array_equal(albedo[0], [0.5] * 3)  # Mitsuba's default BSDF
    np.testing.assert_allclose(albedo[1], color.reflectance_to_rgb([400, 700], [0.2, 0.8]), rtol=1e-12)
    np.testing.assert_array_equal(albedo[2], [0.4] * 3)  # a uniform spectrum is grey off emitters


@pytest.mark.parametrize("value, words", [("0.4:0.5, 0.7:0.5", r"span \[0\.4, 0\.7\] nm, none of it within"),
                                          ("1e300:0.5, 2e300:0.5", r"span \[1e\+300, 2e\+300\] nm"),
                                          ("-5:0.5, 700:0.5", r"must be positive, got -5")])
def test_a_spectrum_outside_the_visible_range_is_an_error(tmp_path, value, words):
    """Wholly outside 360-830 nm (micrometres for nanometres, say) a spectrum was black, and
    one from -5 nm was taken: each is an error naming its line now."""
    body = f'<shape type="rectangle"><bsdf type="diffuse"><spectrum name="reflectance" value="{value}"/></bsdf></shape>'
    with pytest.raises(SceneError, match=rf':\d+: <spectrum name="reflectance">: .*{words}'):
        load(tmp_path, body)


@pytest.mark.parametrize("value", ["830:0.5, 900:0.5", "300:0.5, 360:0.5"])
def test_a_spectrum_touching_the_visible_range_at_an_end_loads(tmp_path, value):
    """The range is closed, as the grid it is integrated on: the first version of the check
    above refused these, which had loaded (review 18c)."""
    body = f'<shape type="rectangle"><bsdf type="diffuse"><spectrum name="reflectance" value="{value}"/></bsdf></shape>'
    assert load(tmp_path, body).materials[0].diffuse.max() > 0


def test_spectrum_files_are_found_beside_the_scene_and_in_path_folders(tmp_path):
    """A ``<spectrum filename>`` is resolved as Mitsuba's file resolver does: beside the file
    that names it, then in the ``<path>`` folders (comments and blank lines skipped)."""
    (tmp_path / "spectra").mkdir()
    (tmp_path / "here.spd").write_text("# wavelength value\n400 0.2\n\n700 0.8  # red end\n")
    (tmp_path / "spectra" / "there.spd").write_text("400 0.6\n700 0.1\n")

    def albedo(name, path=""):
        body = f'{path}<shape type="rectangle"><bsdf type="diffuse"><spectrum name="reflectance" filename="{name}"/></bsdf></shape>'
        return load(tmp_path, body).materials[0].diffuse

    np.testing.assert_allclose(albedo("here.spd"), color.reflectance_to_rgb([400, 700], [0.2, 0.8]), rtol=1e-12)
    np.testing.assert_allclose(albedo("there.spd", '<path value="spectra"/>'),
                               color.reflectance_to_rgb([400, 700], [0.6, 0.1]), rtol=1e-12)
    with pytest.raises(SceneError, match=rf'spectrum file "there.spd" not found \(looked in {re.escape(str(tmp_path))}\)'):
        albedo("there.spd")  # without the <path>
    (tmp_path / "bad.spd").write_text("400 0.2\n500\n")
    with pytest.raises(SceneError, match="bad.spd line 2: expected a wavelength and a value"):
        albedo("bad.spd")


def test_uniform_emission_spectrum_is_mitsubas_xyz_white(tmp_path):
    """On an emitter Mitsuba's RGB variants turn a uniform spectrum v into v·xyz_to_srgb(1, 1, 1)."""
    body = '<emitter type="point"><spectrum name="intensity" value="2"/></emitter>'
    scene = load(tmp_path, body)
    xyz_to_rgb = np.array([[3.240479, -1.537150, -0.498535], [-0.969256, 1.875991, 0.041556],
                           [0.055648, -0.204043, 1.057311]])  # sRGB / Rec. 709 (IEC 61966-2-1)
    # (colour-science's matrix, from the primaries, differs from these six digits by 3e-4)
    np.testing.assert_allclose(scene.point_lights[0].intensity, 2 * xyz_to_rgb.sum(axis=1), rtol=5e-4)


@pytest.mark.parametrize("bsdf", ["roughconductor", "roughplastic"])
def test_alpha_above_1_is_the_broadest_blinn_lobe_with_a_warning(tmp_path, bsdf):
    """e = 2/α² − 2 < 0 for α > 1: the scene loaded with a negative exponent and every render
    of it failed in the core, naming no file (and `convert` wrote a TOML file that would not load)."""
    body = f'<shape type="rectangle"><bsdf type="{bsdf}"><float name="alpha" value="1.2"/></bsdf></shape>'
    with pytest.warns(SceneWarning, match=r"alpha 1\.2 > 1 is rougher than a Blinn lobe can be"):
        scene = load_scene(write(tmp_path, xml(SENSOR + LIGHT + body)))
    assert scene.materials[0].exponent == 0.0
    render(scene, "lightcuts", width=4, height=3, workers=1)


def test_conductor_and_plastic_mappings(tmp_path):
    body = """
    <shape type="rectangle"><bsdf type="roughconductor">
        <float name="alpha" value="0.2"/><rgb name="eta" value="0.2, 0.9, 1.1"/><rgb name="k" value="3.9, 2.4, 2.2"/>
    </bsdf></shape>
    <shape type="cube"><bsdf type="roughplastic"><float name="alpha" value="0.3"/>
        <rgb name="diffuse_reflectance" value="0.5, 0.2, 0.1"/></bsdf></shape>
    """
    metal, plastic = load(tmp_path, body).materials
    eta, k = np.array([0.2, 0.9, 1.1]), np.array([3.9, 2.4, 2.2])
    np.testing.assert_allclose(metal.specular, ((eta - 1) ** 2 + k**2) / ((eta + 1) ** 2 + k**2), rtol=1e-12)
    assert metal.exponent == pytest.approx(2 / 0.2**2 - 2) and not metal.diffuse.any()
    f0 = ((1.49 / 1.000277 - 1) / (1.49 / 1.000277 + 1)) ** 2
    np.testing.assert_allclose(plastic.specular, f0, rtol=1e-9)
    assert plastic.exponent == pytest.approx(2 / 0.3**2 - 2)
    # internal diffuse reflectance, by reciprocity 1 − (1 − r_ext)/η² (Mitsuba's fit of d'Eon
    # and Irving gives 0.5904 here); the external one of n = 1.5 is the textbook 0.0918
    eta = 1.49 / 1.000277
    r_int = mitsuba_bsdf.diffuse_fresnel_reflectance(1 / eta)
    assert r_int == pytest.approx(1 - (1 - mitsuba_bsdf.diffuse_fresnel_reflectance(eta)) / eta**2, abs=1e-5)
    assert r_int == pytest.approx(0.5904, abs=5e-4)
    assert mitsuba_bsdf.diffuse_fresnel_reflectance(1.5) == pytest.approx(0.0918, abs=1e-4)
    t = 1 - mitsuba_bsdf.diffuse_fresnel_reflectance(eta)  # mean transmittance into the coating
    np.testing.assert_allclose(plastic.diffuse, np.array([0.5, 0.2, 0.1]) * t**2 / (eta**2 * (1 - r_int)), rtol=1e-9)


def test_smooth_conductor_warns_once(tmp_path):
    body = "".join(f'<shape type="rectangle"><bsdf type="conductor" id="m{k}"/></shape>' for k in range(3))
    text = xml(body + SENSOR + LIGHT)
    with pytest.warns(SceneWarning, match="delta lobe") as caught:
        scene = load_scene(write(tmp_path, text))
    assert sum("delta lobe" in str(w.message) for w in caught) == 1
    assert all(m.exponent == pytest.approx(2 / mitsuba_xml.SMOOTH_ALPHA**2 - 2) for m in scene.materials)
    np.testing.assert_array_equal(scene.materials[0].specular, [1.0] * 3)  # eta 0, k 1: a perfect mirror


# ----------------------------------------------------------------------------- emitters
def test_point_and_directional_emitters(tmp_path):
    body = """
    <emitter type="point"><transform name="to_world"><translate x="1" y="2" z="3"/></transform>
        <rgb name="intensity" value="1, 2, 3"/></emitter>
    <emitter type="directional"><vector name="direction" x="0" y="-2" z="0"/><float name="irradiance" value="4"/>
    </emitter>
    """
    scene = load(tmp_path, body)
    assert scene.point_lights[0].position.tolist() == [1, 2, 3]
    assert scene.point_lights[0].intensity.tolist() == [1, 2, 3]
    assert scene.directional_lights[0].direction.tolist() == [0, 1, 0]  # toward the light
    assert scene.directional_lights[0].irradiance.tolist() == [4] * 3


def test_directions_of_any_magnitude(tmp_path):
    """A lookat target or a direction beyond ~1e154 overflowed the norm's squares: the lookat
    was refused as "target equals origin", the directional light pointed nowhere."""
    body = """
    <sensor type="perspective"><transform name="to_world">
        <lookat origin="0, 0, 0" target="0, 0, 1e200" up="0, 1, 0"/></transform></sensor>
    <emitter type="directional"><vector name="direction" x="0" y="-1e200" z="0"/></emitter>
    """
    scene = load(tmp_path, body)
    assert scene.directional_lights[0].direction.tolist() == [0, 1, 0]
    np.testing.assert_array_equal(scene.camera.look_at - scene.camera.position, [0, 0, 1])
    huge_up = mitsuba_xml.look_at(np.zeros(3), np.array([1.0, -1.0, 0.0]), np.array([1.7e308, 1.7e308, 0.0]))
    np.testing.assert_allclose(huge_up, mitsuba_xml.look_at(np.zeros(3), np.array([1.0, -1.0, 0.0]),
                                                          np.array([1.0, 1.0, 0.0])), rtol=0, atol=1e-15)


@pytest.mark.parametrize("y, usable", [(0.0, False), (-9e-13, False), (-1e-12, True)])
def test_a_directional_light_needs_a_direction(tmp_path, y, usable):
    """The readers' one rule (shapes.direction): its largest |component| at least ZERO_LENGTH."""
    body = f'<emitter type="directional"><vector name="direction" x="0" y="{y!r}" z="0"/></emitter>'
    if usable:
        assert load(tmp_path, body).directional_lights[0].direction.tolist() == [0, 1, 0]
    else:
        with pytest.raises(SceneError, match=r"<emitter.*the direction must not be zero"):
            load(tmp_path, body)


def test_area_vpls_are_shared_by_power(tmp_path):
    body = """
    <shape type="rectangle"><emitter type="area"><rgb name="radiance" value="1"/></emitter></shape>
    <shape type="rectangle"><transform name="to_world"><scale value="2"/><translate z="1"/></transform>
        <emitter type="area"><rgb name="radiance" value="1"/></emitter></shape>
    """
    scene = load(tmp_path, body, area_vpls=500)
    assert [a.vpls for a in scene.area_lights] == [100, 400]
    assert scene.geometry.face_emission.any(axis=1).sum() == 4


def test_envmap_orientation_is_mitsubas(tmp_path):
    """Mitsuba's envmap: texel (u, v) is direction (sin 2πu sin πv, cos πv, −cos 2πu sin πv)
    (src/emitters/envmap.cpp), turned by to_world. One bright texel must be seen there."""
    import OpenEXR

    h, w = 32, 64
    image = np.full((h, w, 3), 0.01, np.float32)
    row, col = 10, 21
    image[row, col] = 100.0
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {"RGB": image}).write(str(tmp_path / "sky.exr"))
    body = """<emitter type="envmap"><string name="filename" value="sky.exr"/><float name="scale" value="2"/>
        <transform name="to_world"><rotate x="1" angle="30"/></transform></emitter>"""
    env = load(tmp_path, body).envmaps[0]
    u, v = (col + 0.5) / w, (row + 0.5) / h
    local = np.array([math.sin(2 * math.pi * u) * math.sin(math.pi * v), math.cos(math.pi * v),
                      -math.cos(2 * math.pi * u) * math.sin(math.pi * v)])
    world = mitsuba_xml.rotation(np.array([1.0, 0.0, 0.0]), 30.0)[:3, :3] @ local
    assert env.lookup(world[None])[0].tolist() == [200.0] * 3
    assert env.lookup(-world[None])[0].tolist() == pytest.approx([0.02] * 3)


def test_constant_environment(tmp_path):
    scene = load(tmp_path, '<emitter type="constant"><rgb name="radiance" value="0.5, 1, 2"/></emitter>')
    env = scene.envmaps[0]
    dirs = np.random.default_rng(1).normal(size=(50, 3))
    np.testing.assert_array_equal(env.lookup(dirs), np.broadcast_to([0.5, 1, 2], (50, 3)))
    vpls = scene.vpls()  # a plane facing +y, the map's pole, gathers π·L from the upper hemisphere
    irradiance = (vpls.intensity * np.maximum(vpls.position[:, 1:2], 0)).sum(axis=0)
    np.testing.assert_allclose(irradiance, np.pi * np.array([0.5, 1, 2]), rtol=2e-3)  # (16 rows: +5.2e-3)


# ----------------------------------------------------------------------------- bad input
BAD = [
    # (body, the element's line marker, what the message must say)
    ('<shape type="rectangle"><bsdf type="dielectric" id="glass"/></shape>', 'id="glass"', "dielectric"),
    ('<shape type="rectangle" id="tex"><bsdf type="diffuse" id="d">'
     '<texture name="reflectance" type="bitmap"/></bsdf></shape>', "<texture", "textures are not supported"),
    ('<emitter type="spot" id="s"/>', 'id="s"', "spot VPLs"),
    ('<emitter type="area" id="lonely"/>', 'id="lonely"', "belong to a shape"),
    ('<shape type="cylinder" id="c"/>', 'id="c"', "cylinder"),
    ('<shape type="rectangle" id="r"><float name="radius" value="1"/></shape>', 'name="radius"', "not supported"),
    ('<shape type="rectangle"><bsdf type="roughconductor" id="aniso"><float name="alpha_u" value="0.1"/>'
     '<float name="alpha_v" value="0.2"/></bsdf></shape>', 'id="aniso"', "anisotropic"),
    ('<shape type="rectangle"><bsdf type="conductor" id="gold"><string name="material" value="Au"/>'
     '</bsdf></shape>', 'value="Au"', "preset"),
    ('<shape type="rectangle"><bsdf type="diffuse" id="hot"><rgb name="reflectance" value="1.5"/></bsdf></shape>',
     'value="1.5"', "[0, 1]"),
    ('<shape type="rectangle"><bsdf type="diffuse" id="nan"><float name="reflectance" value="abc"/></bsdf></shape>',
     'value="abc"', "not a number"),
    ('<shape type="rectangle"><bsdf type="diffuse" id="i"><integer name="reflectance" value="1.5"/></bsdf></shape>',
     'value="1.5"', "not an integer"),
    ('<shape type="rectangle"><bsdf type="twosided" id="two"><bsdf type="diffuse"/>'
     '<bsdf type="diffuse"><float name="reflectance" value="0.1"/></bsdf></bsdf></shape>', 'id="two"',
     "front and back"),
    ('<shape type="rectangle"><medium type="homogeneous" id="fog"/></shape>', 'id="fog"', "not supported"),
    ('<shape type="rectangle" id="w"><transform name="to_world"><skew value="1"/></transform></shape>',
     "<skew", "unexpected inside <transform>"),
    ('<translate x="1"/>', "<translate", "only appear inside <transform>"),
    ('<wibble/>', "<wibble", "unknown element"),
    ('<shape type="rectangle" id="a" colour="red"/>', 'colour="red"', 'unexpected attribute "colour"'),
    ('<shape id="untyped"/>', 'id="untyped"', 'needs the attribute "type"'),
    ('<bsdf type="diffuse" id="twice"/><bsdf type="conductor" id="twice"/>', 'type="conductor"', "duplicate id"),
    ('<shape type="rectangle"><ref id="nowhere"/></shape>', 'id="nowhere"', 'no object has id="nowhere"'),
    ('<shape type="rectangle" id="p"><float name="x" value="$undefined"/></shape>', "$undefined",
     "undefined parameter $undefined"),
    ('<shape type="obj" id="gone"><string name="filename" value="gone.obj"/></shape>', "gone.obj", "not found"),
    ('<include filename="missing.xml"/>', "missing.xml", "not found"),
    ('<sensor type="thinlens" id="dof"/>', 'id="dof"', "thinlens"),
    ('<sensor type="perspective" id="crop"><film type="hdrfilm"><integer name="crop_width" value="4"/></film>'
     '</sensor>', '<film', "crop window"),
    ('<sensor type="perspective" id="f"><float name="fov" value="0"/></sensor>', 'name="fov"', "> 0"),
    ('<emitter type="point" id="both"><point name="position" value="0"/>'
     '<transform name="to_world"><translate x="1"/></transform></emitter>', 'id="both"', "not both"),
    ('<shape type="rectangle" id="twice"><float name="a" value="1"/><float name="a" value="2"/></shape>',
     'value="2"', 'already has a property "a"'),
    ('<emitter type="constant" id="squashed"><transform name="to_world"><scale y="0.5"/></transform></emitter>',
     'id="squashed"', "must be a rotation"),
    ('<emitter type="constant" id="mirrored"><transform name="to_world"><scale x="-1"/></transform></emitter>',
     'id="mirrored"', "must be a rotation"),
    ('<emitter type="constant" id="dark"><rgb name="radiance" value="0"/></emitter>', 'value="0"', "black"),
    ('<emitter type="point" id="huge"><integer name="intensity" value="1' + "0" * 400 + '"/></emitter>',
     'name="intensity"', "beyond int64"),  # (was a bare OverflowError)

]


def test_elements_nested_too_deep_are_a_scene_error_naming_the_line(tmp_path):
    """600 nested elements were a RecursionError (the CLI: a traceback of 2,008 lines)."""
    body = '<shape type="rectangle">\n' + '<bsdf type="twosided">\n' * 600 + '</bsdf>\n' * 600 + '</shape>'
    text = xml(SENSOR + LIGHT + "\n" + body)
    path = write(tmp_path, text)
    # Below the <scene> and the <shape>, the 63rd <bsdf> is the 65th level.
    line = text.splitlines().index('<shape type="rectangle">') + 1 + 63
    with pytest.raises(SceneError, match=rf"{re.escape(str(path))}:{line}: <bsdf.*nested more than 64 deep \(counting"):
        load_scene(path)


@pytest.mark.parametrize("body, marker, message", BAD, ids=[b[2] for b in BAD])
def test_bad_input_names_the_element_its_id_and_line(tmp_path, body, marker, message):
    parts = [body]
    if "<sensor" not in body:
        parts.insert(0, SENSOR)
    parts.append(LIGHT if "<emitter" not in body else "")
    if "<shape" not in body:
        parts.append(RECT)
    text = xml("\n".join(parts).replace("><", ">\n<"))
    path = write(tmp_path, text)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SceneWarning)
        with pytest.raises(SceneError) as e:
            load_scene(path)
    text_of = str(e.value)
    line = line_of(text, marker)
    assert f"{path}:{line}:" in text_of, (text_of, line)
    assert message in text_of
    ids = re.findall(r'id="([^"]+)"', text.splitlines()[line - 1])
    for name in ids:
        assert f'id="{name}"' in text_of


def test_a_long_literal_is_shortened_in_its_error(tmp_path):
    """A float of 5,001 digits (infinite as a float) was quoted whole in the one-line error."""
    value = "1" + "0" * 5000
    body = f'<emitter type="point"><float name="intensity" value="{value}"/></emitter>'
    with pytest.raises(SceneError, match=r'<float name="intensity">: value: must be finite, got \'1000') as e:
        load_scene(write(tmp_path, xml(SENSOR + body + RECT)))
    assert len(str(e.value)) < 300, len(str(e.value))


def test_nesting_counts_through_includes(tmp_path):
    """12 files each 60 levels deep, each including the next, were a RecursionError."""
    for k in range(12):
        inner = f'<include filename="part{k + 1}.xml"/>\n' if k < 11 else ""
        body = '<bsdf type="twosided">\n' * 10 + inner + '</bsdf>\n' * 10
        write(tmp_path, f'<scene version="3.0.0">\n{body}</scene>\n', f"part{k}.xml")
    path = write(tmp_path, xml(SENSOR + LIGHT + RECT + '\n<include filename="part0.xml"/>'))
    with pytest.raises(SceneError, match=r"part\d+\.xml:\d+: <bsdf.*nested more than 64 deep \(counting"):
        load_scene(path)


def test_not_well_formed_xml_names_the_line(tmp_path):
    path = write(tmp_path, '<scene version="3.0.0">\n<shape type="rectangle">\n</scene>\n')
    with pytest.raises(SceneError, match=rf"{re.escape(str(path))}:3: not well-formed XML: mismatched tag"):
        load_scene(path)


def test_missing_version_and_root(tmp_path):
    with pytest.raises(SceneError, match=r":1: <scene>: the root element needs a version"):
        load_scene(write(tmp_path, "<scene>\n</scene>\n"))
    with pytest.raises(SceneError, match="has no <sensor>"):
        load_scene(write(tmp_path, xml(LIGHT + RECT)))


def test_include_cycle_is_an_error(tmp_path):
    write(tmp_path, xml('<include filename="a.xml"/>'), "a.xml")
    with pytest.raises(SceneError, match="includes nest deeper"):
        load_scene(write(tmp_path, xml(SENSOR + LIGHT + RECT + '<include filename="a.xml"/>')))


def test_options_are_checked():
    with pytest.raises(ValueError, match="area_vpls"):
        mitsuba_xml.read_mitsuba_scene(Path("x.xml"), area_vpls=0)
    with pytest.raises(ValueError, match="only apply to Mitsuba"):
        load_scene("cornell", defines={"a": "1"})
    for name in ("area_vpls", "envmap_vpls"):  # 0 is a count (bad), not "not given": as 10 is, it is refused
        with pytest.raises(ValueError, match=rf"^{name} only apply to Mitsuba"):
            load_scene("cornell", **{name: 0})
    load_scene("cornell", defines={})  # defines nothing



def test_indirect_vpls_of_a_mitsuba_scene_are_asked_for_at_load(tmp_path):
    # Mitsuba's integrator is not read: the integrator warning names the option that adds
    # indirect light, which becomes the scene's render.indirect_vpls and its VPLs.
    body = '<integrator type="path"/>' + RECT.replace("<bsdf", '<transform name="to_world"><scale value="3"/>'
                                                       '</transform><bsdf')
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        direct = load_scene(write(tmp_path, xml(body + SENSOR + LIGHT)))
    (message,) = [str(w.message) for w in caught if "integrator" in str(w.message)]
    assert "load_scene(..., indirect_vpls=N)" in message and "--indirect-vpls" in message
    assert direct.render.indirect_vpls == 0 and direct.vpls().counts()["indirect"] == 0
    lit = load(tmp_path, body, indirect_vpls=50)
    assert lit.render.indirect_vpls == 50 and lit.vpls().counts()["indirect"] > 0
    for bad in (-1, 2.5, True, MAX_VPLS + 1):
        with pytest.raises(ValueError, match=r"^indirect_vpls must be an integer in \[0, "):
            mitsuba_xml.read_mitsuba_scene(Path("x.xml"), indirect_vpls=bad)
    with pytest.raises(ValueError, match=r"^indirect_vpls only apply to Mitsuba"):
        load_scene("cornell", indirect_vpls=10)

def test_an_envmap_scaled_to_black_is_an_error(tmp_path):
    from coherent_lightcuts import film

    film.write_exr(tmp_path / "sky.exr", np.full((4, 8, 3), 0.5, np.float32))
    body = '<emitter type="envmap"><string name="filename" value="sky.exr"/><float name="scale" value="0"/></emitter>'
    with pytest.raises(SceneError, match=r'scene.xml:\d+: <float name="scale">: scale must be > 0.0, got 0.0'):
        load(tmp_path, body)


# ----------------------------------------------------------------------------- against Mitsuba itself
@pytest.fixture(scope="module")
def mitsuba():
    from coherent_lightcuts import mitsuba_peer

    try:
        return mitsuba_peer.import_mitsuba(threads=2)
    except ImportError as e:
        pytest.skip(f"Mitsuba peer unavailable: {e}")


SENSORS = {
    "x, wide": _sensor(50, "x", 24, 12, '<lookat origin="1, 2, 3" target="2, 2.5, 4" up="0, 1, 0.2"/>'),
    "smaller, tall": _sensor(35, "smaller", 12, 24, '<rotate y="1" angle="30"/><translate x="1"/>'),
    "diagonal": _sensor(60, "diagonal", 20, 15, '<lookat origin="0, 0, 0" target="-1, -1, 1" up="0, 0, 1"/>'),
    "focal length": """<sensor type="perspective"><string name="focal_length" value="35mm"/>
        <film type="hdrfilm"><integer name="width" value="16"/><integer name="height" value="9"/></film></sensor>""",
}


@pytest.mark.parametrize("name", list(SENSORS))
def test_camera_rays_are_mitsubas(mitsuba, tmp_path, name):
    """Mitsuba's own sensor, sampled at the pixel centres, gives our camera's rays: the same
    field of view on each axis, and an image neither mirrored nor flipped."""
    mi, _ = mitsuba
    path = write(tmp_path, xml(SENSORS[name] + LIGHT + RECT))
    camera = load_scene(path).camera
    sensor = mi.load_file(str(path)).sensors()[0]
    col, row = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    uv = np.stack([(col.ravel() + 0.5) / camera.width, (row.ravel() + 0.5) / camera.height]).astype(np.float32)
    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(uv), mi.Point2f(0.5, 0.5))
    origins, directions = camera.rays()
    np.testing.assert_allclose(np.asarray(ray.d).T, directions, atol=2e-6)
    offset = np.asarray(ray.o).T - origins  # Mitsuba starts its rays at the near clip plane
    np.testing.assert_allclose(np.cross(offset, directions), 0, atol=1e-6)


def _mitsuba_direct(mi, dr, mi_scene, camera, passes: int, seed: int) -> np.ndarray:
    """Mitsuba's ``direct`` integrator (emitter and BSDF sampling, MIS) along our camera rays."""
    origins, directions = camera.rays()
    rays = mi.RayDifferential3f(mi.Point3f(origins.T.astype(np.float32)), mi.Vector3f(directions.T.astype(np.float32)))
    integrator = mi.load_dict({"type": "direct", "emitter_samples": 4, "bsdf_samples": 4})
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(seed, len(origins))
    total = mi.Color3f(0.0)
    for _ in range(passes):
        value, _, _ = integrator.sample(mi_scene, sampler, rays)
        total += value
        sampler.advance()
        sampler.schedule_state()
        dr.eval(total)
    return np.asarray(total / passes).T.astype(np.float64)


@pytest.mark.data
def test_cbox_matches_mitsubas_own_direct_render(mitsuba):
    """cbox.xml read by Mitsuba and rendered by its ``direct`` integrator (its own area light,
    spectra, shapes), along our camera rays, against ours: our brute force over 1000 VPLs of
    the same file. They differ by Mitsuba's noise (measured from two independent halves),
    our VPLs' discretisation (0.03% here) and where the ray tracers disagree (the peer
    comparison's floor, 0.5-1.6% on the paper's scenes): measured 0.42% against 0.41% of
    noise at 40x30 and 64 passes."""
    from coherent_lightcuts.gather import camera_hits
    from coherent_lightcuts.reference import brute_force
    from coherent_lightcuts.render import material_arrays

    mi, dr = mitsuba
    path = cbox_path("cbox.xml")
    scene = load_quietly(path).with_resolution(40, 30)
    tracer = scene.tracer()
    points, direct = camera_hits(scene, tracer)
    value, _ = brute_force(points, material_arrays(scene), scene.vpls(), tracer, scene.ray_offset)
    ours = direct.astype(np.float64)
    ours[points.pixel] += value
    mi_scene = mi.load_file(str(path))
    a, b = (_mitsuba_direct(mi, dr, mi_scene, scene.camera, 32, seed) for seed in (1, 2))
    y = lambda image: color.luminance(image)[points.pixel]  # noqa: E731
    theirs = (y(a) + y(b)) / 2
    noise = np.sqrt(np.mean((y(a) - y(b)) ** 2)) / 2 / theirs.mean()  # of the mean of the two halves
    error = np.sqrt(np.mean((y(ours) - theirs) ** 2)) / theirs.mean()
    assert abs(y(ours).mean() / theirs.mean() - 1) < 3 * noise / np.sqrt(len(theirs)) * 10 + 2e-3
    assert error < 1.25 * noise + 0.005, (error, noise)


def _hemisphere(n_theta: int = 192, n_phi: int = 384):
    """Light directions over the upper hemisphere (z up) and their solid angles (sr)."""
    theta = (np.arange(n_theta) + 0.5) / n_theta * (np.pi / 2)
    phi = (np.arange(n_phi) + 0.5) / n_phi * 2 * np.pi
    tt, pp = np.meshgrid(theta, phi, indexing="ij")
    d = np.stack([np.sin(tt) * np.cos(pp), np.sin(tt) * np.sin(pp), np.cos(tt)], -1).reshape(-1, 3)
    return d, (np.sin(tt) * (np.pi / 2 / n_theta) * (2 * np.pi / n_phi)).ravel()


def _our_lobe(material, view, lights) -> np.ndarray:
    """M = f_r cos θ_i of ``material`` for unit ``lights`` (n, 3), through the renderer's
    shading (a gather point at the origin, normal +z, directional VPLs of E = 1)."""
    from types import SimpleNamespace

    from coherent_lightcuts.gather import GatherPoints
    from coherent_lightcuts.reference import unoccluded_contributions
    from coherent_lightcuts.render import material_arrays
    from coherent_lightcuts.vpl import DIRECTIONAL, VPLSet

    z = np.array([[0.0, 0.0, 1.0]], np.float32)
    points = GatherPoints(np.zeros(1, np.int64), np.zeros((1, 3), np.float32), z, z,
                          np.asarray([view], np.float32), np.zeros(1, np.int32))
    vpls = VPLSet.make(DIRECTIONAL, lights, intensity=np.ones((len(lights), 3)))
    return unoccluded_contributions(points, material_arrays(SimpleNamespace(materials=[material])), vpls)[0]


def _mitsuba_lobe(mi, bsdf: dict, view, lights) -> np.ndarray:
    """Mitsuba's ``eval`` (f_r cos θ toward the light) in the shading frame, z up."""
    import drjit as dr

    n = len(lights)
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.wi = mi.Vector3f(np.broadcast_to(view, (n, 3)).T.astype(np.float32))
    si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
    si.n = mi.Normal3f(0, 0, 1)
    value = mi.load_dict(bsdf).eval(mi.BSDFContext(), si, mi.Vector3f(lights.T.astype(np.float32)))
    return np.asarray(value).T.astype(np.float64)


ETA, K = [0.2, 0.92, 1.1], [3.9, 2.45, 2.14]  # a gold-like conductor, RGB
#: (BSDF, views up to this angle, the largest albedo error and L1 error of the lobe over
#: the hemisphere allowed): the measured errors of the mapping, rounded up (scenes/README.md).
LOBES = [
    ({"type": "roughconductor", "alpha": 0.1}, 60, 0.01, 0.015),
    ({"type": "roughconductor", "alpha": 0.2}, 60, 0.02, 0.04),
    ({"type": "roughconductor", "alpha": 0.4}, 60, 0.06, 0.08),
    ({"type": "roughconductor", "alpha": 0.1}, 75, 0.075, 0.08),
    ({"type": "roughconductor", "alpha": 0.1, "distribution": "ggx"}, 60, 0.025, 0.41),
    ({"type": "roughconductor", "alpha": 0.2, "distribution": "ggx"}, 60, 0.075, 0.44),
    ({"type": "roughplastic", "alpha": 0.1}, 30, 0.025, 0.075),
    ({"type": "roughplastic", "alpha": 0.3}, 30, 0.08, 0.08),
    ({"type": "roughplastic", "alpha": 0.1}, 60, 0.11, 0.17),
]


@pytest.mark.parametrize("bsdf, max_view, albedo_error, lobe_error", LOBES,
                         ids=[f"{b['type']} {b.get('distribution', 'beckmann')} {b['alpha']} <= {v} deg"
                              for b, v, _, _ in LOBES])
def test_glossy_mapping_error_against_mitsuba(mitsuba, tmp_path, bsdf, max_view, albedo_error, lobe_error):
    """The Torrance–Sparrow–Blinn approximation of Mitsuba's microfacet BSDFs, measured: for
    views from 0 to ``max_view`` degrees, the hemispherical albedo ∫M dω and the L1 error of
    the lobe ∫|M − M_mitsuba| dω / ∫M_mitsuba dω (luminance)."""
    mi, _ = mitsuba
    if bsdf["type"] == "roughconductor":
        bsdf = {**bsdf, "eta": {"type": "rgb", "value": ETA}, "k": {"type": "rgb", "value": K}}
        body = "".join(f'<rgb name="{n}" value="{", ".join(map(str, v))}"/>' for n, v in (("eta", ETA), ("k", K)))
    else:
        bsdf = {**bsdf, "diffuse_reflectance": {"type": "rgb", "value": [0.5, 0.3, 0.2]}}
        body = '<rgb name="diffuse_reflectance" value="0.5, 0.3, 0.2"/>'
    body += f'<float name="alpha" value="{bsdf["alpha"]}"/>'
    if "distribution" in bsdf:
        body += f'<string name="distribution" value="{bsdf["distribution"]}"/>'
    material = load(tmp_path, f'<shape type="rectangle"><bsdf type="{bsdf["type"]}">{body}</bsdf></shape>').materials[0]
    lights, omega = _hemisphere()
    for degrees in range(0, max_view + 1, 15):
        view = np.array([math.sin(math.radians(degrees)), 0.0, math.cos(math.radians(degrees))])
        ours = color.luminance(_our_lobe(material, view, lights))
        theirs = color.luminance(_mitsuba_lobe(mi, bsdf, view, lights))
        assert abs(ours @ omega / (theirs @ omega) - 1) <= albedo_error, degrees
        assert np.abs(ours - theirs) @ omega / (theirs @ omega) <= lobe_error, degrees


@pytest.mark.data
def test_spectra_become_mitsubas_rgb(mitsuba):
    """The cbox's reflectance and emission spectra, as Mitsuba's RGB variant converts them
    (its bsdf's albedo, its area emitter's radiance), equal ours to 0.5% (0.3% measured: its
    1000-step integration, CIE and D65 tables and six-digit XYZ-to-sRGB matrix against
    colour-science's)."""
    mi, _ = mitsuba
    import drjit as dr

    path = cbox_path("cbox.xml")
    ours = load_quietly(path)
    by_name = {m.name: m.diffuse for m in ours.materials}
    si = dr.zeros(mi.SurfaceInteraction3f, 1)
    si.wi, si.sh_frame = mi.Vector3f(0, 0, 1), mi.Frame3f(mi.Vector3f(0, 0, 1))
    for shape in mi.load_file(str(path)).shapes():
        bsdf = shape.bsdf()
        albedo = np.asarray(bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(0, 0, 1))).ravel() * np.pi
        np.testing.assert_allclose(albedo, by_name[bsdf.id()], rtol=3e-3, atol=1e-3)
        if shape.emitter() is not None:
            si.wi = mi.Vector3f(0, 0, 1)
            radiance = np.asarray(shape.emitter().eval(si)).ravel()
            np.testing.assert_allclose(radiance, ours.area_lights[0].radiance, rtol=5e-3)


def test_envmap_matches_mitsubas(mitsuba, tmp_path):
    """Mitsuba's envmap emitter, seen along our texel centres' directions, gives each texel:
    the same longitude (the half turn between Mitsuba's u and this project's y-up layout) and
    to_world; row 0 up (+y). The map's rows are constant within each half: Mitsuba 3.9 reads
    rows as samples at θ = πj/(H − 1) and this project as bands of θ, which differ by up
    to half a row (see mitsuba_xml)."""
    import OpenEXR
    import drjit as dr

    mi, _ = mitsuba
    h, w = 16, 32
    columns = np.random.default_rng(3).uniform(0.5, 2.0, (1, w, 3))
    image = (columns * np.where(np.arange(h) < h // 2, 2.0, 1.0)[:, None, None]).astype(np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {"RGB": image}).write(str(tmp_path / "sky.exr"))
    body = """<emitter type="envmap" id="sky"><string name="filename" value="sky.exr"/>
        <transform name="to_world"><rotate x="0.6" y="0.8" angle="40"/></transform></emitter>"""
    path = write(tmp_path, xml(SENSOR + body + RECT))
    env = load_scene(path).envmaps[0]
    directions, _ = env.texel_directions()
    rows = np.r_[2:6, 10:14]  # away from the poles and from the step between the halves
    pick = (rows[:, None] * w + np.arange(w)).ravel()
    emitter = next(e for e in mi.load_file(str(path)).emitters() if e.id() == "sky")
    si = dr.zeros(mi.SurfaceInteraction3f, len(pick))
    si.wi = mi.Vector3f((-directions[pick]).T.astype(np.float32))
    theirs = np.asarray(emitter.eval(si)).T
    np.testing.assert_allclose(theirs, image.reshape(-1, 3)[pick], rtol=2e-3)
    np.testing.assert_allclose(env.lookup(directions[pick]), image.reshape(-1, 3)[pick])


def test_command_line_defines_and_vpls(tmp_path, capsys):
    import json

    from coherent_lightcuts import cli

    body = """<default name="res" value="20"/>
    <sensor type="perspective"><film type="hdrfilm"><integer name="width" value="$res"/>
        <integer name="height" value="$res"/></film></sensor>
    <shape type="rectangle"><emitter type="area"/></shape>"""
    path = write(tmp_path, xml(body))
    assert cli.main(["info", str(path), "-D", "res=12", "--area-vpls", "77", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["resolution"] == [12, 12] and info["vpls"]["oriented"] == 77
    assert cli.main(["info", str(path), "-D", "res"]) == 2
    assert "-D res: expected NAME=VALUE" in capsys.readouterr().err
    assert cli.main(["render", str(path), "--out", str(tmp_path / "a.exr"), "--quiet", "--method", "brute"]) == 0
    assert (tmp_path / "a.exr").stat().st_size > 0


@pytest.mark.parametrize("kind", ["include", "spectrum"])
def test_an_include_or_spectrum_file_that_is_a_pipe_is_refused(tmp_path, kind):
    """Reading a pipe nobody writes to would hang (tests/pipe_reads.py: were it read, the test
    fails rather than hangs)."""
    import os

    os.mkfifo(tmp_path / "pipe")
    body = ('<include filename="pipe"/>' if kind == "include" else
            '<shape type="rectangle"><bsdf type="diffuse"><spectrum name="reflectance" filename="pipe"/></bsdf></shape>')
    path = write(tmp_path, xml(SENSOR + LIGHT + RECT + body))
    error = load_beside(tmp_path / "pipe", lambda: load_scene(path))
    assert isinstance(error, SceneError) and "pipe: not a regular file" in str(error), error
