"""The two small built-in scenes: ``cornell`` (the measured Cornell box) and ``shirley6``
(an approximation of Shirley's table scene), both usable with no data directory."""

from __future__ import annotations

import tomllib
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from coherent_lightcuts import color, data, load_scene, render

CBOX = "cornell-box/mitsuba-cbox"


def _data_dir():
    """The configured data directory if it holds the Mitsuba Cornell box, else None."""
    folder = data.data_dir()
    return folder if folder is not None and (folder / CBOX / "cbox.xml").is_file() else None


skip_without_data = pytest.mark.skipif(_data_dir() is None, reason="no data directory with " + CBOX)


@pytest.fixture
def no_data_dir(monkeypatch, tmp_path):
    """No data directory at all: the variable empty, the working directory outside any
    checkout (so no ``shared/scenes-data`` beside it or a parent)."""
    monkeypatch.setenv(data.ENV_VAR, "")
    monkeypatch.chdir(tmp_path)
    assert data.data_dir() is None, f"{tmp_path} has a shared/scenes-data beside a parent"


@pytest.fixture
def cornell_fallback(no_data_dir):
    scene = load_scene("cornell")
    assert scene.data_dir is None
    return scene


def _triangles(scene, material: str) -> np.ndarray:
    """(t, 3, 3) triangles of one material, in metres."""
    geo = scene.geometry
    index = [m.name for m in scene.materials].index(material)
    return geo.vertices[geo.faces[geo.face_material == index]]


def _area_and_vector_area(tri: np.ndarray) -> tuple[float, np.ndarray]:
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return 0.5 * float(np.linalg.norm(cross, axis=1).sum()), 0.5 * cross.sum(axis=0)


def _triangle_set(tri: np.ndarray) -> list:
    """Triangles as sorted vertex triples (rounded to 1e-12 m), independent of vertex order."""
    return sorted(tuple(sorted(map(tuple, np.round(t, 12).tolist()))) for t in tri)


# --------------------------------------------------------------------------- cornell
def test_cornell_builds_itself_without_data(cornell_fallback):
    scene = cornell_fallback
    assert scene.polygons == 38  # 5 walls (the ceiling has a second quad) + 2 boxes + light
    lo, hi = scene.bounds
    np.testing.assert_allclose(lo, [0.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(hi, [0.556, 0.5488, 0.5592], atol=1e-12)
    (light,) = scene.area_lights
    assert light.vpls == 1000
    np.testing.assert_allclose(light.triangles[..., 1], 0.5483, atol=1e-12)  # 0.5 mm down
    vpls = scene.vpls(indirect_vpls=0)  # the luminaire's (cornell adds 20,000 indirect ones)
    assert vpls.counts()["oriented"] == 1000
    np.testing.assert_allclose(vpls.normal, np.tile([0.0, -1.0, 0.0], (1000, 1)), atol=1e-6)


@pytest.mark.data
@skip_without_data
def test_cornell_fallback_equals_the_obj_files(monkeypatch, tmp_path):
    folder = _data_dir()
    from_data = load_scene("cornell", data_dir=folder)
    assert from_data.data_dir == folder
    monkeypatch.setenv(data.ENV_VAR, "")
    monkeypatch.chdir(tmp_path)
    assert data.data_dir() is None
    fallback = load_scene("cornell")
    assert fallback.data_dir is None

    assert from_data.polygons == fallback.polygons == 38
    np.testing.assert_allclose(from_data.bounds, fallback.bounds, rtol=0, atol=1e-9)
    for m in from_data.materials:
        a, b = _triangles(from_data, m.name), _triangles(fallback, m.name)
        area_a, vector_a = _area_and_vector_area(a)
        area_b, vector_b = _area_and_vector_area(b)
        assert area_a == pytest.approx(area_b, rel=1e-12, abs=1e-15), m.name
        # the same winding: the summed vector areas (normals by the right-hand rule) agree
        np.testing.assert_allclose(vector_a, vector_b, rtol=0, atol=1e-12, err_msg=m.name)
        assert _triangle_set(a) == _triangle_set(b), m.name
    assert [a.vpls for a in from_data.area_lights] == [a.vpls for a in fallback.area_lights] == [1000]
    va, vb = from_data.vpls(), fallback.vpls()
    assert va.counts() == vb.counts()
    np.testing.assert_allclose(va.flux().sum(axis=0), vb.flux().sum(axis=0), rtol=1e-6)
    np.testing.assert_allclose(va.normal, vb.normal, atol=1e-6)  # all facing down


def _mitsuba_spectrum(text: str) -> tuple[list[float], list[float]]:
    pairs = [item.split(":") for item in text.split(",")]
    return [float(w) for w, _ in pairs], [float(v) for _, v in pairs]


@pytest.mark.data
@skip_without_data
def test_cornell_spectra_are_those_of_cbox_xml():
    root = ET.parse(_data_dir() / CBOX / "cbox.xml").getroot()
    toml = tomllib.loads((data.builtin_scenes_dir() / "cornell.toml").read_text(encoding="utf-8"))
    bsdfs = {b.get("id"): b.find("spectrum[@name='reflectance']").get("value") for b in root.iter("bsdf")}
    assert set(bsdfs) == {"box", "white", "red", "green", "light"}
    for name, text in bsdfs.items():
        spectrum = toml["materials"][name]["diffuse"]
        assert ([float(w) for w in spectrum["wavelengths_nm"]], [float(v) for v in spectrum["values"]]) \
            == _mitsuba_spectrum(text), name

    # each OBJ keeps the material cbox.xml gives it; the luminaire carries the emitter
    by_file = {m["file"].rsplit("/", 1)[-1]: m for m in toml["meshes"]}
    (light,) = toml["lights"]
    for shape in root.iter("shape"):
        obj = shape.find("string[@name='filename']").get("value").rsplit("/", 1)[-1]
        bsdf = shape.find("ref").get("id")
        emitter = shape.find("emitter")
        if emitter is None:
            assert by_file[obj]["material"] == bsdf, obj
            continue
        assert light["file"].endswith(obj) and light["material"] == bsdf
        spectrum = light["radiance"]
        assert ([float(w) for w in spectrum["wavelengths_nm"]], [float(v) for v in spectrum["values"]]) \
            == _mitsuba_spectrum(emitter.find("spectrum[@name='radiance']").get("value"))
        dy = float(shape.find("transform/translate").get("y"))
        assert light["transform"]["translate"] == [0.0, dy * light["transform"]["scale"], 0.0]


def test_cornell_albedos_and_light_colour(cornell_fallback):
    albedo = {m.name: m.diffuse for m in cornell_fallback.materials}
    r, g, b = albedo["red"]
    assert r > 5 * g and r > 5 * b and 0.4 < r < 0.6
    r, g, b = albedo["green"]
    assert g > 3 * r and g > 3 * b and 0.3 < g < 0.5
    for name in ("white", "box"):
        assert np.all((albedo[name] > 0.6) & (albedo[name] < 0.8)), name
        assert np.ptp(albedo[name]) < 0.01, name  # nearly grey
    np.testing.assert_array_equal(albedo["white"], albedo["box"])  # the same measurement
    np.testing.assert_allclose(albedo["light"], 0.78, atol=0.01)
    r, g, b = cornell_fallback.area_lights[0].radiance
    assert r > g > b > 0  # the warm measured luminaire


# --------------------------------------------------------------------------- shirley6
def test_shirley6_counts():
    scene = load_scene("shirley6")  # primitives only: no data directory involved
    assert 700 <= scene.polygons <= 900
    vpls = scene.vpls()
    assert vpls.counts() == {"omni": 0, "oriented": 1000, "directional": 0, "indirect": 0}
    np.testing.assert_allclose(vpls.normal, np.tile([0.0, -1.0, 0.0], (1000, 1)), atol=1e-6)
    assert not any(m.glossy for m in scene.materials)
    assert all(np.all(m.diffuse <= 0.8) for m in scene.materials)
    assert (scene.camera.width, scene.camera.height) == (640, 480)


# --------------------------------------------------------------------------- rendering
@pytest.mark.parametrize("name", ["cornell-direct", "shirley6"])
def test_small_render(name, no_data_dir):
    result = render(load_scene(name), method="brute", width=32, height=24, workers=1)
    image = result.image
    assert image.shape == (24, 32, 3)
    assert np.all(np.isfinite(image)) and np.all(image >= 0)
    # Direct light only: surfaces turned away from the light (the ceiling, the Cornell
    # boxes' front faces) are black, and the 4:3 Cornell view misses the box at the sides.
    lit = int(np.count_nonzero(np.any(image > 0, axis=2)))
    seen = result.stats["gather_points"]
    assert lit > 0.5 * image.shape[0] * image.shape[1], f"only {lit} pixels are lit"
    assert lit > 0.65 * seen, f"only {lit} of the {seen} pixels that see a surface are lit"


# --------------------------------------------------------------------------- cornell with indirect light
def test_cornell_renders_coherent_with_indirect_light_and_cornell_direct_without():
    gi, direct = load_scene("cornell"), load_scene("cornell-direct")
    assert (gi.render.method, gi.render.indirect_vpls, gi.render.min_distance) == ("coherent", 20000, 0.03)
    assert (direct.render.method, direct.render.indirect_vpls, direct.render.min_distance) == ("coherent", 0, 0.0)
    assert direct.name == "cornell-direct" and direct.polygons == gi.polygons  # the same box (extends)
    np.testing.assert_array_equal(direct.geometry.vertices, gi.geometry.vertices)
    counts = gi.vpls().counts()
    assert counts["oriented"] == 21000 and counts["indirect"] == 20000


def test_cornell_indirect_light_is_smooth_thanks_to_the_clamp():
    """The ceiling is lit, and smoothly: instant radiosity's artefact is the change of the
    image from one set of VPLs to another (splotches where a VPL sits near a surface).
    Between two seeds the clamped image changes by at most 9% of its mean (measured), the
    unclamped one by 44%, in single pixels near the edges of the box."""
    scene = load_scene("cornell")
    direct = render(load_scene("cornell-direct"), width=64, height=48, workers=1).image
    ceiling = (slice(1, 6), slice(20, 44))  # above the luminaire's rows
    assert color.luminance(direct)[ceiling].max() == 0  # direct light never reaches it
    change = {}
    for min_distance in (0.03, 0.0):
        y0, y1 = (color.luminance(render(scene, width=64, height=48, workers=1, seed=seed,
                                         min_distance=min_distance).image) for seed in (0, 1))
        assert y0[ceiling].min() > 0
        lit = y0 > 0
        change[min_distance] = float(np.abs(y0 - y1)[lit].max() / y0[lit].mean())
    assert change[0.03] < 0.15 and change[0.0] > 2 * change[0.03], change


def test_clamped_cuts_stay_within_their_bounds_of_the_clamped_brute_force():
    """min_distance is applied alike in brute force, estimates and bounds: each pixel's
    Lightcuts error against the clamped brute force is within its summed cluster bounds."""
    scene = load_scene("cornell")
    brute = render(scene, "brute", width=16, height=12, workers=1)
    cuts = render(scene, "lightcuts", width=16, height=12, workers=1)
    bound = cuts.maps["error_bound"]
    assert np.all(np.abs(cuts.image.astype(np.float64) - brute.image) <= bound + 1e-5 * brute.image + 1e-9)
    unclamped = render(scene, "brute", width=16, height=12, workers=1, min_distance=0.0)
    assert np.abs(unclamped.image - brute.image).max() > 1e-3 * brute.image.max()  # the clamp changes the sum

