"""Image and statistics output: EXR round trips, PNG previews and their exposure, JSON."""

from __future__ import annotations

import json

import numpy as np
import pytest

from coherent_lightcuts import film


def srgb_encode(x):
    """The sRGB transfer function (IEC 61966-2-1), written out independently of colour-science."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)




def named(writer, stem: str) -> str:
    """A file name the writer takes (the image writers refuse another format's suffix)."""
    return stem + {film.write_exr: ".exr", film.write_png: ".png", film.write_display_png: ".png",
                   film.write_stats: ".json", film.write_text: ".txt"}[writer]


# ----------------------------------------------------------------------------- EXR
def test_exr_round_trip_is_exact_for_float32(tmp_path):
    rng = np.random.default_rng(0)
    image = (rng.random((7, 5, 3)) * 10.0 ** rng.integers(-6, 6, (7, 5, 3))).astype(np.float32)
    image[0, 0] = [0.0, 1e-30, 3.4e38]  # zero, a subnormal-ish value, near the float32 maximum
    image[1, 1] = [-1.5, 0.0, 7.0]
    film.write_exr(tmp_path / "a.exr", image)
    back = film.read_exr(tmp_path / "a.exr")
    assert back.dtype == np.float32 and back.shape == (7, 5, 3)  # not transposed
    np.testing.assert_array_equal(back, image)


def test_exr_header_says_its_rgb_is_linear_rec709_and_who_wrote_it(tmp_path):
    """Against colour-science's Rec. 709 (the package's working space, color.py): a colour
    managed reader takes the file's primaries and white from the header."""
    import colour
    import OpenEXR

    film.write_exr(tmp_path / "a.exr", np.full((2, 2, 3), 0.5, np.float32))
    with OpenEXR.File(str(tmp_path / "a.exr")) as f:
        header = dict(f.header())
    space = colour.RGB_COLOURSPACES["ITU-R BT.709"]
    expected = np.concatenate([space.primaries.reshape(-1), space.whitepoint]).astype(np.float32)
    assert "chromaticities" in header, sorted(header)
    np.testing.assert_array_equal(np.asarray(header["chromaticities"], np.float32), expected)
    assert header["software"].startswith("coherent_lightcuts ")


def test_exr_of_float64_stores_its_float32_rounding(tmp_path):
    image = np.random.default_rng(1).random((3, 4, 3))
    film.write_exr(tmp_path / "a.exr", image)
    np.testing.assert_array_equal(film.read_exr(tmp_path / "a.exr"), image.astype(np.float32))


def test_exr_accepts_str_and_non_contiguous(tmp_path):
    image = np.random.default_rng(2).random((6, 8, 3)).astype(np.float32)
    view = image[::2, ::2]
    film.write_exr(str(tmp_path / "a.exr"), view)
    np.testing.assert_array_equal(film.read_exr(str(tmp_path / "a.exr")), view)


def test_exr_overwrites_an_existing_file(tmp_path):
    path = tmp_path / "a.exr"
    film.write_exr(path, np.zeros((2, 2, 3)))
    film.write_exr(path, np.ones((3, 2, 3)))
    np.testing.assert_array_equal(film.read_exr(path), np.ones((3, 2, 3)))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.exr"]


@pytest.mark.parametrize("shape", [(4, 5, 4), (4, 5), (4, 5, 1), (4, 5, 3, 1), (12,)])
@pytest.mark.parametrize("writer", [film.write_exr, film.write_png])
def test_writers_reject_non_rgb_images(tmp_path, shape, writer):
    path = tmp_path / named(writer, "a")
    with pytest.raises(ValueError, match=r"\(h, w, 3\)") as info:
        writer(path, np.zeros(shape, np.float32))
    assert str(shape) in str(info.value)
    assert list(tmp_path.iterdir()) == []  # nothing written, no temporary left


@pytest.mark.parametrize("writer, args", [(film.write_exr, (np.zeros((2, 2, 3)),)),
                                          (film.write_png, (np.zeros((2, 2, 3)),)),
                                          (film.write_stats, ({"a": 1},))])
def test_writing_into_a_missing_folder_names_it(tmp_path, writer, args):
    folder = tmp_path / "no" / "such"
    with pytest.raises(FileNotFoundError) as info:
        writer(folder / named(writer, "out"), *args)
    assert str(folder) in str(info.value)
    assert not (tmp_path / "no").exists()


@pytest.mark.parametrize("shape", [(0, 4, 3), (4, 0, 3), (0, 0, 3)])
@pytest.mark.parametrize("writer", [film.write_exr, film.write_png])
def test_writers_reject_empty_images(tmp_path, shape, writer):
    with pytest.raises(ValueError, match="pixel") as info:
        writer(tmp_path / named(writer, "a"), np.zeros(shape, np.float32))
    assert str(shape) in str(info.value)
    assert list(tmp_path.iterdir()) == []  # nothing written, no temporary left


@pytest.mark.parametrize("writer, args", [(film.write_exr, (np.zeros((2, 2, 3)),)),
                                          (film.write_png, (np.zeros((2, 2, 3)),)),
                                          (film.write_stats, ({"a": 1},)), (film.write_text, ("a",))])
def test_writing_onto_a_folder_names_it(tmp_path, writer, args):
    folder = tmp_path / named(writer, "out")
    folder.mkdir()
    with pytest.raises(IsADirectoryError) as info:
        writer(folder, *args)
    assert str(info.value).startswith(f"{folder} is a folder")
    assert [p.name for p in tmp_path.iterdir()] == [folder.name] and not any(folder.iterdir())


# ----------------------------------------------------------------------------- PNG and exposure
def test_png_of_an_all_black_image(tmp_path):
    image = np.zeros((6, 9, 3), np.float32)
    assert film.auto_exposure(image) == 0.0
    film.write_png(tmp_path / "a.png", image)
    pixels = film.read_png(tmp_path / "a.png")
    assert pixels.shape == (6, 9, 3) and pixels.dtype == np.uint8
    assert np.all(pixels == 0)


@pytest.mark.parametrize("value", [0.18, 5.0, 1e-4])
def test_constant_image_maps_to_mid_grey_with_auto_exposure(tmp_path, value):
    image = np.full((4, 6, 3), value, np.float32)
    np.testing.assert_allclose(film.auto_exposure(image), np.log2(0.18 / value), atol=1e-5)
    display = film.to_srgb(image)
    np.testing.assert_allclose(display, srgb_encode(0.18), atol=1e-4)
    assert abs(display[0, 0, 0] - 0.4614) < 2e-3
    film.write_png(tmp_path / "a.png", image)
    pixels = film.read_png(tmp_path / "a.png")
    assert pixels.shape == (4, 6, 3)
    assert np.all(pixels == 118)  # 0.4614 * 255 = 117.65, rounded (not truncated)


def test_auto_exposure_uses_the_log_average_of_lit_pixels():
    image = np.zeros((2, 2, 3))
    image[0, 0], image[0, 1] = 0.1, 0.4  # geometric mean 0.2; black pixels do not count
    np.testing.assert_allclose(film.auto_exposure(image), np.log2(0.18 / 0.2))


def test_explicit_exposure(tmp_path):
    image = np.full((2, 2, 3), 0.18)
    np.testing.assert_allclose(film.to_srgb(image, exposure=1.0), srgb_encode(0.36), atol=1e-6)
    np.testing.assert_allclose(film.to_srgb(image, exposure=0.0), srgb_encode(0.18), atol=1e-6)
    np.testing.assert_allclose(film.to_srgb(image, exposure=10.0), 1.0)  # clipped


@pytest.mark.parametrize("exposure, error", [(float("nan"), ValueError), (float("inf"), ValueError),
                                             (1e6, ValueError), (-301, ValueError), ("2", TypeError),
                                             (True, TypeError)])
def test_exposure_must_be_finite_stops_in_range(tmp_path, exposure, error):
    image = np.full((2, 2, 3), 0.18)
    with pytest.raises(error, match="exposure") as info:
        film.write_png(tmp_path / "a.png", image, exposure)
    assert repr(exposure) in str(info.value)
    assert list(tmp_path.iterdir()) == []  # nothing written
    with pytest.raises(error, match="exposure"):
        film.to_srgb(image, exposure)


def test_exposure_range_reaches_every_float32_value():
    """At the limits, the smallest float32 radiance shows white (255) and the largest black (0)."""
    tiny, huge = np.finfo(np.float32).smallest_subnormal, np.finfo(np.float32).max
    assert film.to_srgb(np.full((1, 1, 3), tiny, np.float32), film.MAX_STOPS).min() > 1 - 0.5 / 255
    assert film.to_srgb(np.full((1, 1, 3), huge, np.float32), -film.MAX_STOPS).max() < 0.5 / 255
    assert film.to_srgb(np.full((1, 1, 3), huge, np.float32), np.int64(film.MAX_STOPS)).min() > 1 - 0.5 / 255


def test_png_with_non_finite_pixels(tmp_path):
    image = np.full((3, 3, 3), 0.18, np.float32)
    image[0, 0], image[0, 1], image[0, 2] = np.inf, np.nan, -1.0
    np.testing.assert_allclose(film.auto_exposure(image), 0.0, atol=1e-6)  # set by the finite pixels
    display = film.to_srgb(image)
    assert np.all(np.isfinite(display)) and display.min() >= 0 and display.max() <= 1
    np.testing.assert_allclose(display[1:], srgb_encode(0.18), atol=1e-4)


@pytest.mark.parametrize("writer, name", [(film.write_png, "a.png"), (film.write_exr, "a.exr"),
                                          (film.write_display_png, "d.png")])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_writers_refuse_non_finite_pixels_naming_them(tmp_path, writer, name, bad):
    """A PNG would show NaN and infinity as black or white, an EXR keep an infinity: either
    hides a defect. Nothing is written."""
    image = np.full((3, 4, 3), 0.18, np.float32)
    image[1, 2, 0] = image[2, 3, 1] = bad
    with pytest.raises(ValueError, match=r"a\.png|a\.exr|d\.png") as raised:
        writer(tmp_path / name, image)
    assert "2 pixels are NaN or infinite" in str(raised.value) and "row 1, column 2" in str(raised.value)
    assert list(tmp_path.iterdir()) == []


def test_exr_refuses_values_beyond_float32(tmp_path):
    image = np.full((2, 2, 3), 0.5)
    image[0, 1, 2] = 1e39  # finite in float64, infinite in the file's float32
    with pytest.raises(ValueError, match=r"1 pixels are NaN or infinite or beyond ±3.4e\+38"):
        film.write_exr(tmp_path / "a.exr", image)
    image[0, 1, 2] = float(np.finfo(np.float32).max)
    film.write_exr(tmp_path / "a.exr", image)
    assert film.read_exr(tmp_path / "a.exr")[0, 1, 2] == np.finfo(np.float32).max


@pytest.mark.parametrize("writer, name", [(film.write_png, "a.jpg"), (film.write_exr, "a.png"),
                                          (film.write_png, "a"), (film.write_exr, "a.exr.tmp"),
                                          (film.write_display_png, "a.exr")])
def test_writers_refuse_a_name_of_another_format(tmp_path, writer, name):
    with pytest.raises(ValueError, match=r"this file is an (OpenEXR|8-bit sRGB PNG).*; name it \*\.(png|exr)$"):
        writer(tmp_path / name, np.full((2, 2, 3), 0.5, np.float32))
    assert list(tmp_path.iterdir()) == []
    writer(tmp_path / ("A.PNG" if writer is not film.write_exr else "A.EXR"), np.full((2, 2, 3), 0.5, np.float32))


def test_display_png_writes_values_as_grey_levels_without_encoding(tmp_path):
    """Maps already on the display's scale: 0.5 is 128, not sRGB's 188."""
    values = np.array([[[0.0] * 3, [0.15] * 3, [0.5] * 3, [1.0] * 3, [2.0] * 3]])
    film.write_display_png(tmp_path / "d.png", values)
    assert film.read_png(tmp_path / "d.png")[0, :, 0].tolist() == [0, 38, 128, 255, 255]


def test_read_exr_names_a_missing_file_and_one_without_rgb(tmp_path):
    import OpenEXR

    with pytest.raises(FileNotFoundError, match="nothere.exr"):
        film.read_exr(tmp_path / "nothere.exr")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {"Y": np.zeros((2, 2), np.float32)}).write(str(tmp_path / "grey.exr"))
    with pytest.raises(ValueError, match=r"grey\.exr: no RGB channels \(it has Y\)"):
        film.read_exr(tmp_path / "grey.exr")


def test_png_is_oriented_row_0_at_the_top(tmp_path):
    image = np.zeros((4, 5, 3), np.float32)
    image[0, :, 0] = 1.0  # top row red
    image[:, -1, 2] = 1.0  # right column blue
    film.write_png(tmp_path / "a.png", image, exposure=0.0)
    pixels = film.read_png(tmp_path / "a.png")
    assert np.all(pixels[0, :-1] == [255, 0, 0]) and np.all(pixels[1:, -1] == [0, 0, 255])
    assert np.all(pixels[1:, :-1] == 0)


# ----------------------------------------------------------------------------- statistics
def test_write_stats_converts_numpy_values(tmp_path):
    stats = {
        "float32": np.float32(1.5), "float64": np.float64(2.25), "int64": np.int64(3), "uint8": np.uint8(7),
        "bool": np.bool_(True), "array": np.arange(3, dtype=np.int32), "matrix": np.eye(2),
        "nested": {"vpls": {"omni": np.int64(2)}, "list": [np.float32(0.5), 1]}, "plain": "brute",
    }
    film.write_stats(tmp_path / "s.json", stats)
    back = json.loads((tmp_path / "s.json").read_text())
    assert back == {"float32": 1.5, "float64": 2.25, "int64": 3, "uint8": 7, "bool": True, "array": [0, 1, 2],
                    "matrix": [[1.0, 0.0], [0.0, 1.0]], "nested": {"vpls": {"omni": 2}, "list": [0.5, 1]},
                    "plain": "brute"}
    assert type(back["int64"]) is int and type(back["bool"]) is bool


def test_write_stats_writes_non_finite_numbers_as_null(tmp_path):
    """JSON has no NaN or infinity: Python's json would write NaN, which strict readers refuse."""
    film.write_stats(tmp_path / "s.json", {"a": float("nan"), "b": [np.float32(np.inf), 1.0], "c": -np.inf})

    def refuse(name):
        raise ValueError(f"not JSON: {name}")

    assert json.loads((tmp_path / "s.json").read_text(), parse_constant=refuse) == {"a": None, "b": [None, 1.0],
                                                                                    "c": None}


def test_write_stats_rejects_other_objects_and_keeps_the_old_file(tmp_path):
    path = tmp_path / "s.json"
    path.write_text("old")
    with pytest.raises(TypeError, match="set"):
        film.write_stats(path, {"a": {1, 2}})
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.json"]


@pytest.mark.parametrize("mask", [0o022, 0o077])
def test_written_files_get_the_mode_of_any_new_file(tmp_path, mask):
    """The atomic write goes through a temporary file; what lands must have the mode the
    umask gives a new file, as any other program's output would."""
    import os
    import stat

    image = np.full((2, 3, 3), 0.5, np.float32)
    old = os.umask(mask)
    try:
        film.write_exr(tmp_path / "a.exr", image)
        film.write_png(tmp_path / "a.png", image)
        film.write_stats(tmp_path / "a.json", {"x": 1})
    finally:
        os.umask(old)
    for name in ("a.exr", "a.png", "a.json"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o666 & ~mask, name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.exr", "a.json", "a.png"]  # no temporary left


# ----------------------------------------------------------------------------- RenderResult
def test_a_preview_of_an_image_it_cannot_show_says_so_without_a_temporary_file():
    """_repr_png_ writes through a temporary file, whose name its errors gave."""
    from coherent_lightcuts import load_scene, render

    result = render(load_scene("cornell-direct"), "lightcuts", width=4, height=3, workers=1)
    result.image[1, 2] = np.nan
    with pytest.raises(ValueError, match=r"^the preview: 1 pixels are NaN or infinite \(the first at row 1, column 2"):
        result._repr_png_()


def test_render_result_shows_itself_and_saves(tmp_path):
    """In Jupyter: the sRGB preview (PNG) with a one-line summary; save() by suffix."""
    import base64
    import json

    from coherent_lightcuts import load_scene, render

    result = render(load_scene("cornell-direct"), "coherent", width=16, height=12, workers=1)
    line = result.summary()
    assert line.startswith("coherent 16x12: 1,000 VPLs, mean cut ") and " shadow rays, " in line
    assert repr(result) == f"<RenderResult {line}>"
    png = result._repr_png_()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    bundle = result._repr_mimebundle_()
    assert bundle["image/png"] == png and bundle["text/plain"] == repr(result)
    assert base64.b64encode(png).decode() in bundle["text/html"] and line in bundle["text/html"]
    for name in ("out.exr", "out.png", "out.json"):
        result.save(tmp_path / name)
    np.testing.assert_array_equal(film.read_exr(tmp_path / "out.exr"), result.image)
    np.testing.assert_array_equal(film.read_png(tmp_path / "out.png"),
                                  np.round(film.to_srgb(result.image) * 255).astype(np.uint8))
    png_file = (tmp_path / "out.png").read_bytes()
    assert png_file == png  # the inline preview is the saved one
    assert json.loads((tmp_path / "out.json").read_text())["shadow_rays"] == result.stats["shadow_rays"]
    result.save(tmp_path / "dark.png", exposure=-3)
    assert film.read_png(tmp_path / "dark.png").mean() < film.read_png(tmp_path / "out.png").mean()
    with pytest.raises(ValueError, match=r"out\.tiff: save writes \.exr"):
        result.save(tmp_path / "out.tiff")
    with pytest.raises(FileNotFoundError, match="no/such"):
        result.save(tmp_path / "no" / "such" / "out.exr")
    for name in ("out2.exr", "out2.json"):  # an exposure there was silently ignored
        with pytest.raises(ValueError, match=r"exposure sets a \.png preview's"):
            result.save(tmp_path / name, exposure=2)


def test_render_result_summary_names_indirect_vpls_and_brute_force():
    import dataclasses

    from coherent_lightcuts import load_scene, render

    scene = load_scene("cornell-direct")
    brute = render(scene, "brute", width=4, height=3, workers=1)
    assert brute.summary().startswith("brute 4x3: 1,000 VPLs, ") and "mean cut" not in brute.summary()
    gi = dataclasses.replace(scene, render=dataclasses.replace(scene.render, indirect_vpls=50))
    assert "1,050 VPLs (50 indirect), mean cut" in render(gi, "coherent", width=4, height=3, workers=1).summary()


def test_writing_never_changes_the_umask(tmp_path, monkeypatch):
    """The umask is process-wide: setting it to read it (and back) would give the files that
    other threads create meanwhile the wrong mode."""
    import os

    def refuse(mask):
        raise AssertionError("os.umask called")

    monkeypatch.setattr(os, "umask", refuse)
    image = np.full((2, 3, 3), 0.5, np.float32)
    film.write_exr(tmp_path / "a.exr", image)
    film.write_png(tmp_path / "a.png", image)
    film.write_stats(tmp_path / "a.json", {"x": 1})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.exr", "a.json", "a.png"]


def test_stats_are_written_to_a_json_name_only(tmp_path):
    with pytest.raises(ValueError, match=r"s.txt: this file is JSON statistics; name it \*\.json"):
        film.write_stats(tmp_path / "s.txt", {"x": 1})
    assert list(tmp_path.iterdir()) == []
    film.write_stats(tmp_path / "S.JSON", {"x": 1})
