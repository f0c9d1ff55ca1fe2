"""The command line: outputs match the Python API; every bad input is one line on stderr and
exit status 2; a failed render leaves existing output files intact."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import coherent_lightcuts
from coherent_lightcuts import cli, film
from coherent_lightcuts.render import render
from coherent_lightcuts.scene import load_scene

PREFIX = "coherent-lightcuts: error:"

SCENE = """
[camera]
position = [0, 0, 3]
look_at = [0, 0, 0]
fov_deg = 50
width = 40
height = 30

[materials.white]
diffuse = 0.8

[materials.red]
diffuse = [0.6, 0.1, 0.1]
specular = 0.3
exponent = 20

[[meshes]]
shape = "quad"
corners = [[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0]]
material = "white"

[[meshes]]
shape = "box"
min = [-0.4, -0.4, 0]
max = [0.2, 0.2, 0.5]
material = "red"

[[lights]]
type = "area"
shape = "quad"
corners = [[-0.5, -0.5, 1.5], [-0.5, 0.5, 1.5], [0.5, 0.5, 1.5], [0.5, -0.5, 1.5]]
radiance = 2.0
vpls = 64

[[lights]]
type = "point"
position = [1, 1, 1]
intensity = 0.5

[[lights]]
type = "directional"
direction = [1, 1, 2]
irradiance = [0.2, 0.2, 0.3]
"""

DESIGN_KEYS = {"method", "width", "height", "vpls", "polygons", "time_total_s", "time_estimate_s",
               "time_error_s", "time_rest_s", "cut_size_mean", "shadow_rays", "bound_evals", "max_cut_pixels"}


def cli_env() -> dict:
    """This process's environment, with this process's package first on the path."""
    package_parent = str(Path(coherent_lightcuts.__file__).resolve().parents[1])
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (package_parent, env.get("PYTHONPATH")) if p)
    return env


def run_cli(*args, cwd, module="coherent_lightcuts.cli") -> subprocess.CompletedProcess:
    """The CLI in a fresh interpreter, with this process's environment and package."""
    return subprocess.run([sys.executable, "-m", module, *map(str, args)],
                          cwd=cwd, env=cli_env(), capture_output=True, text=True, timeout=120)


@pytest.fixture
def scene_file(tmp_path) -> Path:
    path = tmp_path / "scene.toml"
    path.write_text(SCENE)
    return path




# ----------------------------------------------------------------------------- render
def test_render_writes_exr_png_and_stats_matching_the_api(tmp_path, scene_file):
    out, png, stats = tmp_path / "out.exr", tmp_path / "out.png", tmp_path / "stats.json"
    result = run_cli("render", scene_file, "--out", out, "--png", png, "--stats", stats,
                     "--workers", 1, "--seed", 3, "--quiet", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert result.stderr == ""  # --quiet: no progress bar

    expected = render(load_scene(scene_file), width=40, height=30, workers=1, seed=3)  # the default method
    image = film.read_exr(out)
    assert image.shape == (30, 40, 3)
    assert image.max() > 0
    np.testing.assert_array_equal(image, expected.image)

    pixels = film.read_png(png)
    assert pixels.shape == (30, 40, 3)
    film.write_png(tmp_path / "api.png", expected.image)
    np.testing.assert_array_equal(pixels, film.read_png(tmp_path / "api.png"))

    s = json.loads(stats.read_text())
    assert DESIGN_KEYS <= set(s), DESIGN_KEYS - set(s)
    assert (s["method"], s["width"], s["height"], s["polygons"]) == ("coherent", 40, 30, 16)
    assert s["vpls"]["omni"] == 1 and s["vpls"]["oriented"] == 64 and s["vpls"]["directional"] == 1
    for key in ("time_total_s", "time_estimate_s", "time_error_s", "time_rest_s"):
        assert isinstance(s[key], float) and s[key] >= 0, key
    assert s["shadow_rays"] == expected.stats["shadow_rays"] > 0
    assert s["cut_size_mean"] == expected.stats["cut_size_mean"]
    assert isinstance(s["bound_evals"], int) and isinstance(s["max_cut_pixels"], int)

    assert str(out) in result.stdout and "40x30" in result.stdout  # the summary line


def test_render_size_options_override_the_scene(tmp_path, scene_file):
    out = tmp_path / "small.exr"
    assert cli.main(["render", str(scene_file), "--out", str(out), "--width", "20", "--height", "10",
                     "--workers", "1", "--quiet"]) == 0
    assert film.read_exr(out).shape == (10, 20, 3)


def test_one_size_option_keeps_the_scenes_aspect(tmp_path, scene_file):
    """--width alone kept the scene's height: a 160×480 image of a 4:3 camera (review 20b)."""
    camera = load_scene(scene_file).camera
    out = tmp_path / "wide.exr"
    assert cli.main(["render", str(scene_file), "--out", str(out), "--width", "20", "--workers", "1", "--quiet"]) == 0
    assert film.read_exr(out).shape == (round(20 * camera.height / camera.width), 20, 3)
    scene = load_scene(scene_file)
    assert scene.with_resolution(height=7).camera.width == round(7 * camera.width / camera.height)
    assert (scene.with_resolution().camera.width, scene.with_resolution().camera.height) == (40, 30)
    assert (camera.width, camera.height) == (40, 30)
    assert scene.with_resolution(width=6).camera.height == 5  # 4.5: halves up
    with pytest.raises(ValueError, match=r"^height 65536 keeps the camera's 40x30 aspect at width 87381, beyond 65536"):
        scene.with_resolution(height=65536)  # the side made for the aspect obeys the limits too


def test_the_summary_counts_the_pixels_max_cut_stopped(tmp_path, scene_file, capsys):
    """A render whose every pixel the cap stopped printed a normal summary (review 20b). The
    count is checked against the maps: pixels whose largest error left is above threshold."""
    out = tmp_path / "capped.exr"
    assert cli.main(["render", str(scene_file), "--out", str(out), "--width", "12", "--height", "9", "--workers", "1",
                     "--error", "0.0001", "--max-cut", "3", "--quiet"]) == 0
    result = render(load_scene(scene_file), width=12, height=9, workers=1, error=0.0001, max_cut=3)
    stopped = int(np.count_nonzero(result.maps["largest_error"] > result.maps["threshold"]))
    assert stopped > 0
    assert f", {stopped:,} pixels stopped by max_cut above their threshold" in capsys.readouterr().out
    assert "stopped" not in render(load_scene(scene_file), width=12, height=9, workers=1).summary()


def test_an_error_of_1_or_more_is_warned_of(tmp_path, scene_file, capsys):
    """--error 2 meant "2%" to many and rendered a = 200% without a word (review 20b)."""
    assert cli.main(["render", str(scene_file), "--out", str(tmp_path / "a.exr"), "--width", "8", "--height", "6",
                     "--workers", "1", "--error", "2", "--quiet"]) == 0
    assert "warning: --error 2 is a = 200%" in capsys.readouterr().err


def test_an_unknown_option_points_to_its_commands_help(scene_file, capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["render", str(scene_file), "--out", "x.exr", "--widht", "64"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unrecognized arguments: --widht 64 (see `coherent-lightcuts render --help`)" in err
    with pytest.raises(SystemExit):
        cli.main(["--bogus", "render", str(scene_file), "--out", "x.exr"])
    assert "unrecognized arguments: --bogus (see `coherent-lightcuts --help`)" in capsys.readouterr().err


def test_progress_covers_the_set_up_and_the_tiles(scene_file, capsys):
    """The bar started with the tiles: seconds of silence before it on large scenes (the BVH,
    indirect VPLs, trees; review 20b). Without progress, nothing."""
    scene = load_scene(scene_file)
    render(scene, width=12, height=9, workers=1, progress=True)
    err = capsys.readouterr().err
    steps = [s for s in ("BVH", "VPLs", "camera rays, light trees, L_a") if s in err]
    assert steps == ["BVH", "VPLs", "camera rays, light trees, L_a"] and "set-up" in err and "tile" in err
    render(scene, width=12, height=9, workers=1)
    assert capsys.readouterr().err == ""


def test_render_uppercase_exr_suffix(tmp_path, scene_file, capsys):
    out = tmp_path / "OUT.EXR"
    assert cli.main(["render", str(scene_file), "--out", str(out), "--width", "8", "--height", "6",
                     "--workers", "1", "--quiet"]) == 0
    assert film.read_exr(out).shape == (6, 8, 3)


def test_render_verify_prints_the_report_and_writes_it_to_the_stats(tmp_path, scene_file, capsys):
    out, stats = tmp_path / "v.exr", tmp_path / "v.json"
    assert cli.main(["render", str(scene_file), "--out", str(out), "--stats", str(stats), "--method", "lightcuts",
                     "--verify", "100", "--workers", "1", "--quiet"]) == 0
    report = json.loads(stats.read_text())["verify"]
    expected = render(load_scene(scene_file), method="lightcuts", verify=100, workers=1).stats["verify"]
    assert {k: v for k, v in report.items() if k != "time_s"} == {k: v for k, v in expected.items() if k != "time_s"}
    line = capsys.readouterr().out.splitlines()[-1]
    assert line.startswith("verified 100 pixels against brute force")
    assert f"mean {report['mean']:.2%}" in line and f"p99 {report['p99']:.2%}" in line
    assert f"{report['over_error']:.1%} over a = 2.00%" in line


def _srgb_8bit(linear: np.ndarray, stops: float) -> np.ndarray:
    """The PNG a linear image should give at ``stops`` of exposure, written out from the sRGB
    standard (IEC 61966-2-1), not through the package: scale, clip to [0, 1], encode, round."""
    v = np.clip(linear.astype(np.float64) * 2.0**stops, 0.0, 1.0)
    encoded = np.where(v <= 0.0031308, 12.92 * v, 1.055 * v ** (1 / 2.4) - 0.055)
    return np.round(encoded * 255).astype(np.int64)


#: Settings of the cut methods, each other than the default; at max_cut 20 some cuts are capped, some not.
CUT_OPTIONS = dict(method="coherent", error=0.05, max_cut=20, block=4, min_block=2, seed=2)


def test_render_options_of_the_cut_methods_reach_the_renderer(tmp_path):
    """--method, --error, --max-cut, --block and --seed each change the image (checked below
    against the API with that one setting changed), and the CLI's image is the API's with
    all of them. The scene's own [render] method is brute force: --method must override it."""
    scene_file = tmp_path / "scene.toml"
    scene_file.write_text(SCENE + '\n[render]\nmethod = "brute"\n')
    out, stats = tmp_path / "out.exr", tmp_path / "stats.json"
    args = ["render", str(scene_file), "--out", str(out), "--stats", str(stats), "--width", "16", "--height", "12",
            "--workers", "1", "--quiet", "--method", "coherent", "--error", "0.05", "--max-cut", "20", "--block", "4",
            "--min-block", "2", "--seed", "2"]
    assert cli.main(args) == 0
    scene = load_scene(scene_file)
    api = dict(width=16, height=12, workers=1)
    expected = render(scene, **CUT_OPTIONS, **api)
    assert film.read_exr(out).tobytes() == expected.image.tobytes()
    s = json.loads(stats.read_text())
    assert (s["method"], s["error"], s["max_cut"], s["block"], s["min_block"], s["seed"]) == \
        ("coherent", 0.05, 20, 4, 2, 2)
    # Each option matters here: the image with any one of them otherwise (the scene's
    # method; --max-cut and --block swapped) is another image.
    # (Lightcuts, and blocks of 4 and 16 pixels, give the same cuts in this scene: --method,
    # --block and --min-block are seen in the statistics above, the arguments render() was given.)
    for change in [dict(method="brute"), dict(error=0.02), dict(max_cut=4, block=20), dict(max_cut=1000),
                   dict(seed=0)]:
        other = render(scene, **{**CUT_OPTIONS, **change}, **api)
        assert other.image.tobytes() != expected.image.tobytes(), change


def test_maps_options_reach_the_renderer(tmp_path, scene_file):
    out = tmp_path / "maps"
    assert cli.main(["maps", str(scene_file), "--width", "16", "--height", "12", "--workers", "1", "--quiet",
                     "--out", str(out), "--error", "0.05", "--max-cut", "20", "--block", "4", "--min-block", "2",
                     "--seed", "2"]) == 0
    s = json.loads((out / "stats.json").read_text())
    expected = render(load_scene(scene_file), width=16, height=12, workers=1, optimal=True, **CUT_OPTIONS)
    assert (s["method"], s["error"], s["max_cut"], s["block"], s["min_block"], s["seed"]) == \
        ("coherent", 0.05, 20, 4, 2, 2)
    assert s["cut_size_mean"] == expected.stats["cut_size_mean"]
    assert {int(k): v for k, v in s["table2_detected"].items()} == expected.stats["table2_detected"]


def test_png_exposure_is_the_given_stops_and_otherwise_automatic(tmp_path, scene_file, capsys):
    """The PNG's pixels against the sRGB standard applied to the EXR's radiance, with the
    exposure given (two stops above the automatic one, so that dropping it shows) and without;
    the automatic one is printed (two renders' PNGs compare only at one exposure)."""
    exr, png, auto_png = tmp_path / "out.exr", tmp_path / "out.png", tmp_path / "auto.png"
    base = ["render", str(scene_file), "--out", str(exr), "--width", "16", "--height", "12", "--workers", "1",
            "--quiet", "--method", "lightcuts"]
    assert cli.main([*base, "--png", str(auto_png)]) == 0
    image = film.read_exr(exr)
    y = image.astype(np.float64) @ [0.2126, 0.7152, 0.0722]  # Rec. 709 luminance
    auto = float(np.log2(0.18 / np.exp(np.mean(np.log(y[y > 0])))))  # log-average to 0.18
    stops = round(auto) + 2.0
    assert f"{auto_png}: sRGB preview at {auto:+.2f} stops, automatic" in capsys.readouterr().out
    assert cli.main([*base, "--png", str(png), "--exposure", str(stops)]) == 0
    assert "stops, automatic" not in capsys.readouterr().out
    for path, ev in ((png, stops), (auto_png, auto)):
        got = film.read_png(path).astype(np.int64)
        assert np.abs(got - _srgb_8bit(image, ev)).max() <= 1, path  # rounding at .5 may differ
    assert np.abs(film.read_png(png).astype(np.int64) - _srgb_8bit(image, auto)).max() > 20


# ----------------------------------------------------------------------------- info
def test_info_prints_polygons_vpls_and_materials(scene_file, capsys):
    assert cli.main(["info", str(scene_file)]) == 0
    out = capsys.readouterr().out
    assert "16 polygons" in out and "40x30" in out
    assert "omni 1" in out and "oriented 64" in out and "directional 1" in out
    lines = {line.split(":")[0].strip(): line for line in out.splitlines()}
    assert "diffuse [0.8, 0.8, 0.8]" in lines["white"]
    assert "diffuse [0.6, 0.1, 0.1]" in lines["red"] and "specular [0.3, 0.3, 0.3]" in lines["red"]
    assert "exponent 20" in lines["red"]
    assert "emitter" in lines  # the area light's surface


def test_info_counts_indirect_vpls_among_the_oriented(capsys):
    """"oriented 21,000, indirect 20,000" read as 41,000 VPLs (review 18b)."""
    assert cli.main(["info", "cornell"]) == 0
    assert "VPLs: 21,000: oriented 21,000 of which 20,000 indirect\n" in capsys.readouterr().out


def test_info_json(scene_file, capsys):
    assert cli.main(["info", str(scene_file), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["polygons"] == 16
    assert info["vpls"]["omni"] == 1 and info["vpls"]["oriented"] == 64 and info["vpls"]["directional"] == 1
    assert set(info["materials"]) == {"white", "red", "emitter"}
    assert info["materials"]["red"]["exponent"] == 20


def test_python_m_package_runs_the_cli(tmp_path, scene_file):
    """``python -m coherent_lightcuts`` is ``coherent-lightcuts``, exit status included."""
    result = run_cli("info", scene_file, cwd=tmp_path, module="coherent_lightcuts")
    assert result.returncode == 0, result.stderr
    assert "16 polygons" in result.stdout
    result = run_cli("info", "nope.toml", cwd=tmp_path, module="coherent_lightcuts")
    assert result.returncode == 2 and result.stderr.startswith(PREFIX), result.stderr


def test_closed_stdout_exits_quietly(tmp_path, scene_file):
    """`info --json | head -1`: stdout closed before the output is written is no error message."""
    read, write = os.pipe()
    os.close(read)  # no reader from the start: the first write fails, however small the output
    try:
        result = subprocess.run([sys.executable, "-m", "coherent_lightcuts.cli", "info", str(scene_file), "--json"],
                                cwd=tmp_path, env=cli_env(), stdout=write, stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(write)
    assert (result.returncode, result.stderr) == (141, "")


def test_warnings_of_the_package_are_one_line(tmp_path, monkeypatch):
    """A mesh cache that cannot be written (a CacheWarning) is one line, as a SceneWarning is."""
    (tmp_path / "quad.obj").write_text("v -1 -1 0\nv 1 -1 0\nv 1 1 0\nv -1 1 0\nf 1 2 3 4\n")
    (tmp_path / "mesh.toml").write_text(
        SCENE.replace('shape = "box"\nmin = [-0.4, -0.4, 0]\nmax = [0.2, 0.2, 0.5]', 'file = "quad.obj"'))
    (tmp_path / "not-a-folder").write_text("")
    monkeypatch.setenv("COHERENT_LIGHTCUTS_CACHE", str(tmp_path / "not-a-folder" / "cache"))
    result = run_cli("info", "mesh.toml", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("coherent-lightcuts: warning: the mesh cache ") and "not-a-folder" in lines[0]


def test_show_warning_formats_the_package_s_warnings_only(capsys):
    from coherent_lightcuts.errors import SceneWarning
    from coherent_lightcuts.mesh_cache import CacheWarning

    for category in (SceneWarning, CacheWarning):
        cli._show_warning(category("s.xml:3: ignored"), category, "x.py", 1)
        assert capsys.readouterr().err == "coherent-lightcuts: warning: s.xml:3: ignored\n"
    cli._show_warning(RuntimeWarning("overflow"), RuntimeWarning, "x.py", 1, line="y = x * x")
    assert capsys.readouterr().err == "x.py:1: RuntimeWarning: overflow\n  y = x * x\n"


# ----------------------------------------------------------------------------- bad input
BAD_SCENE = SCENE.replace("fov_deg = 50", "fov_deg = 50\nzoom = 2")
CORRUPT_MESH = SCENE.replace('shape = "box"\nmin = [-0.4, -0.4, 0]\nmax = [0.2, 0.2, 0.5]', 'file = "m.ply"')
CORRUPT_ENVMAP = SCENE + '\n[[lights]]\ntype = "envmap"\nfile = "sky.hdr"\n'
DATA_PATH = SCENE.replace('shape = "box"\nmin = [-0.4, -0.4, 0]\nmax = [0.2, 0.2, 0.5]', 'file = "data:m.ply"')


@pytest.fixture
def bad_inputs(tmp_path, scene_file):
    """Files the bad-input cases refer to."""
    (tmp_path / "bad.toml").write_text(BAD_SCENE)
    (tmp_path / "broken.toml").write_text(SCENE[: len(SCENE) // 3])
    (tmp_path / "corrupt_mesh.toml").write_text(CORRUPT_MESH)
    (tmp_path / "m.ply").write_bytes(np.random.default_rng(0).bytes(3000))
    (tmp_path / "corrupt_envmap.toml").write_text(CORRUPT_ENVMAP)
    (tmp_path / "sky.hdr").write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 8 +X 16\n" +
                                       np.random.default_rng(1).bytes(40))
    (tmp_path / "data_path.toml").write_text(DATA_PATH)
    (tmp_path / "folder.png").mkdir()
    return tmp_path


GOOD, OUT = "scene.toml", "out.exr"
BAD_CASES = {
    "unknown key": (["render", "bad.toml", "--out", OUT], ["bad.toml", "camera.zoom"]),
    "malformed TOML": (["render", "broken.toml", "--out", OUT], ["broken.toml", "TOML"]),
    "missing scene file": (["render", "nope.toml", "--out", OUT], ["nope.toml", "not found"]),
    "missing built-in": (["render", "no-such-scene", "--out", OUT], ["no-such-scene", "built-in"]),
    "corrupt mesh": (["render", "corrupt_mesh.toml", "--out", OUT], ["corrupt_mesh.toml", "m.ply", "as PLY (corrupt"]),
    "corrupt envmap": (["render", "corrupt_envmap.toml", "--out", OUT], ["corrupt_envmap.toml", "sky.hdr"]),
    "missing data dir": (["render", "data_path.toml", "--out", OUT, "--data-dir", "no-such-dir"],
                         ["--data-dir no-such-dir: no such folder"]),
    # (a scene that needs no data had the typo ignored)
    "missing data dir, unused": (["render", GOOD, "--out", OUT, "--data-dir", "no-such-dir"],
                                 ["--data-dir no-such-dir: no such folder"]),
    "data dir a file": (["render", GOOD, "--out", OUT, "--data-dir", GOOD], [f"--data-dir {GOOD}: not a folder"]),
    # (a setting's error named the keyword, not the option: "width must be ...")
    "--width 0": (["render", GOOD, "--out", OUT, "--width", "0"],
                  ["--width 0: width must be an integer in [1, 65536], got 0"]),
    "--error -1": (["render", GOOD, "--out", OUT, "--error", "-1"],
                   ["--error -1.0: error must be a finite number in [0, 3.4028235e+38], got -1.0"]),
    "--max-cut 0 (maps)": (["maps", GOOD, "--out", "maps", "--max-cut", "0"], ["--max-cut 0: max_cut must be"]),
    "--out not .exr": (["render", GOOD, "--out", "out.png"], ["--out", ".exr", "out.png"]),
    "--out folder missing": (["render", GOOD, "--out", "no/such/out.exr"], ["--out", "no/such"]),
    "--png folder missing": (["render", GOOD, "--out", OUT, "--png", "no/such/a.png"], ["--png", "no/such"]),
    "--stats folder missing": (["render", GOOD, "--out", OUT, "--stats", "no/such/s.json"], ["--stats", "no/such"]),
    "--png not .png": (["render", GOOD, "--out", OUT, "--png", "a.txt"], ["--png", ".png", "a.txt"]),
    "--stats not .json": (["render", GOOD, "--out", OUT, "--stats", "s.txt"], ["--stats", ".json", "s.txt"]),
    "--png a folder": (["render", GOOD, "--out", OUT, "--png", "folder.png"], ["--png", "folder.png", "folder"]),
    "--png and --stats one file": (["render", GOOD, "--out", OUT, "--png", "a.png", "--stats", "a.png"],
                                   ["--png", "--stats", "a.png"]),
    "--out and --png one file": (["render", GOOD, "--out", OUT, "--png", f"./{OUT}"], ["--out", "--png", OUT]),
    "--height -3": (["render", GOOD, "--out", OUT, "--height", "-3"], ["height", "-3"]),
    "--width abc": (["render", GOOD, "--out", OUT, "--width", "abc"], ["--width", "abc"]),
    "--workers 0": (["render", GOOD, "--out", OUT, "--workers", "0"], ["workers", "0"]),
    "--seed -1": (["render", GOOD, "--out", OUT, "--seed", "-1"], ["seed", "-1"]),
    "--exposure nan": (["render", GOOD, "--out", OUT, "--png", "a.png", "--exposure", "nan"], ["--exposure", "nan"]),
    "--exposure 1e6": (["render", GOOD, "--out", OUT, "--png", "a.png", "--exposure", "1e6"],
                       ["--exposure", "1000000.0"]),
    "--workers and --scheduler": (["render", "nope.toml", "--out", OUT, "--scheduler", "tcp://127.0.0.1:9",
                                   "--workers", "2"], ["--workers", "--scheduler"]),  # before the scene loads
    "maps: --workers and --scheduler": (["maps", "nope.toml", "--out", "maps", "--scheduler", "tcp://127.0.0.1:9",
                                         "--workers", "2"], ["--workers", "--scheduler"]),
    "unknown method": (["render", GOOD, "--out", OUT, "--method", "fast"], ["--method", "fast"]),
    "no --out": (["render", GOOD], ["--out"]),
    "unknown option": (["render", GOOD, "--out", OUT, "--colour", "red"], ["--colour"]),
    "no command": ([], ["command"]),
    "unknown command": (["draw", GOOD], ["draw"]),
    "info: bad scene": (["info", "bad.toml"], ["bad.toml", "camera.zoom"]),
    "maps: bad scene": (["maps", "bad.toml", "--out", "maps"], ["bad.toml", "camera.zoom"]),  # and no folder
    "info: missing scene": (["info", "nope.toml"], ["nope.toml"]),
    "--exposure without --png": (["render", GOOD, "--out", OUT, "--exposure", "1"], ["--exposure", "--png"]),
    "maps: --out a file": (["maps", GOOD, "--out", GOOD], ["--out", GOOD, "is a file"]),  # was "[Errno 17] File exists"
}


def test_bad_cases_are_named_once():
    """A name given twice in BAD_CASES replaces its first case unseen (two did: review 18c)."""
    import ast

    table = next(node.value for node in ast.parse(Path(__file__).read_text(encoding="utf-8")).body
                 if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", None) == "BAD_CASES")
    names = [ast.literal_eval(key) for key in table.keys]
    assert len(names) == len(set(names)), sorted({n for n in names if names.count(n) > 1})


@pytest.mark.parametrize("case", list(BAD_CASES))
def test_bad_input_is_one_line_and_status_2(bad_inputs, case):
    args, culprits = BAD_CASES[case]
    before = sorted(p.name for p in bad_inputs.iterdir())
    result = run_cli(*args, cwd=bad_inputs)
    assert result.returncode == 2, (result.returncode, result.stderr)
    assert "Traceback" not in result.stderr + result.stdout
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith(PREFIX), lines[0]
    for culprit in culprits:
        assert culprit in lines[0], f"{culprit!r} not in {lines[0]!r}"
    assert sorted(p.name for p in bad_inputs.iterdir()) == before  # no output, no temporary files


def test_usage_errors_in_process_exit_2(scene_file, capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["render", str(scene_file), "--out", "x.exr", "--method", "fast"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(PREFIX) and "fast" in err


def test_help_still_works(scene_file, capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["render", "--help"])
    assert info.value.code == 0
    assert "--out" in capsys.readouterr().out


# ----------------------------------------------------------------------------- existing output
def test_existing_output_is_left_intact_when_the_scene_is_broken(bad_inputs):
    out = bad_inputs / "keep.exr"
    out.write_bytes(b"the previous render")
    result = run_cli("render", "bad.toml", "--out", out, cwd=bad_inputs)
    assert result.returncode == 2
    assert out.read_bytes() == b"the previous render"


def test_existing_output_is_left_intact_when_a_later_output_cannot_be_written(tmp_path, scene_file, capsys):
    """--png into a missing folder is refused before rendering: --out is not half-updated."""
    out = tmp_path / "keep.exr"
    out.write_bytes(b"the previous render")
    code = cli.main(["render", str(scene_file), "--out", str(out), "--png", str(tmp_path / "no" / "a.png"),
                     "--width", "8", "--height", "6", "--workers", "1", "--quiet"])
    assert code == 2
    assert out.read_bytes() == b"the previous render"
    assert capsys.readouterr().err.startswith(PREFIX)


def _fail_midway(monkeypatch):
    import OpenEXR

    def write(self, path, *args, **kwargs):
        Path(path).write_bytes(b"half an EXR")  # something was written before the failure
        raise OSError("disk full")

    monkeypatch.setattr(OpenEXR.File, "write", write)


def test_film_write_is_atomic(tmp_path, monkeypatch):
    out = tmp_path / "keep.exr"
    film.write_exr(out, np.full((2, 3, 3), 0.5, np.float32))
    old = out.read_bytes()
    _fail_midway(monkeypatch)
    with pytest.raises(OSError, match="disk full"):
        film.write_exr(out, np.zeros((4, 4, 3), np.float32))
    assert out.read_bytes() == old
    assert [p.name for p in tmp_path.iterdir()] == ["keep.exr"]  # the temporary file is gone
    with pytest.raises(OSError, match="disk full"):
        film.write_exr(tmp_path / "new.exr", np.zeros((4, 4, 3), np.float32))
    assert [p.name for p in tmp_path.iterdir()] == ["keep.exr"]  # a new target is not created either


def test_cli_write_failure_is_one_line_and_keeps_the_old_file(tmp_path, scene_file, monkeypatch, capsys):
    out = tmp_path / "keep.exr"
    out.write_bytes(b"the previous render")
    _fail_midway(monkeypatch)
    code = cli.main(["render", str(scene_file), "--out", str(out), "--width", "8", "--height", "6",
                     "--workers", "1", "--quiet"])
    assert code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(PREFIX) and "disk full" in err
    assert out.read_bytes() == b"the previous render"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.exr", "scene.toml"]


def test_interrupted_render_exits_130_and_keeps_the_old_file(tmp_path, scene_file, monkeypatch, capsys):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(sys.modules["coherent_lightcuts.render"], "render", interrupted)
    out = tmp_path / "keep.exr"
    out.write_bytes(b"the previous render")
    assert cli.main(["render", str(scene_file), "--out", str(out), "--quiet"]) == 130
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "interrupted" in err
    assert out.read_bytes() == b"the previous render"


def test_maps_writes_the_coherent_region_maps_and_table2(tmp_path, scene_file):
    out = tmp_path / "maps"
    assert cli.main(["maps", str(scene_file), "--width", "32", "--height", "24", "--workers", "1",
                     "--out", str(out), "--quiet"]) == 0
    for name in ("image.png", "fig1_regions.png", "fig3_share.png", "cut_size.png"):
        assert film.read_png(out / name).shape == (24, 32, 3)
    stats = json.loads((out / "stats.json").read_text())
    assert set(stats["table2_detected"]) == set(stats["table2_optimal"]) == {"16", "8", "4", "2"}
    assert "optimal 16" in (out / "table2.md").read_text()


def test_maps_pngs_hold_the_maps_display_values(tmp_path, scene_file, capsys):
    """fig3_share as grey levels (share 0.5 is 128: no sRGB encoding on top), fig1's region
    colours as they are, cut_size scaled to its largest cut (said on the output)."""
    from coherent_lightcuts.coherence import region_colours

    out = tmp_path / "maps"
    assert cli.main(["maps", str(scene_file), "--width", "16", "--height", "12", "--workers", "1",
                     "--out", str(out), "--quiet"]) == 0
    expected = render(load_scene(scene_file), width=16, height=12, workers=1, optimal=True)
    share = expected.maps["fig3_share"].astype(np.float64)
    assert np.array_equal(film.read_png(out / "fig3_share.png")[..., 0], np.round(share * 255))
    colours = region_colours(expected.maps["fig1_regions"]).astype(np.float64)
    assert np.array_equal(film.read_png(out / "fig1_regions.png"), np.round(colours * 255))
    cut = expected.maps["cut_size"]
    assert np.array_equal(film.read_png(out / "cut_size.png")[..., 0], np.round(cut / cut.max() * 255))
    assert f"white: a cut of {cut.max()}" in capsys.readouterr().out


def test_an_unwritable_output_folder_is_named_before_the_render(tmp_path, scene_file, monkeypatch, capsys):
    """The temporary file beside the output cannot be made (a read-only folder; root ignores
    the mode bits, so the refusal is simulated): the error names the user's file, and comes
    before the scene is rendered."""
    import errno

    from coherent_lightcuts import atomic

    locked = tmp_path / "locked"
    locked.mkdir()
    real_open = os.open

    def refuse(path, *args, **kwargs):
        if os.path.dirname(os.fspath(path)) == str(locked):
            raise PermissionError(errno.EACCES, "Permission denied", os.fspath(path))
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(atomic.os, "open", refuse)
    monkeypatch.setattr(cli, "_load", lambda args: pytest.fail("the scene loaded before the output was checked"))
    for command in (["render", str(scene_file), "--out", str(locked / "out.exr")],
                    ["render", str(scene_file), "--out", str(tmp_path / "ok.exr"), "--png", str(locked / "p.png")]):
        assert cli.main([*command, "--quiet"]) == 2
        err = capsys.readouterr().err
        assert "cannot write " + str(locked) in err and "Permission denied" in err and "/." not in err, err
    assert not any(locked.iterdir()) and not (tmp_path / "ok.exr").exists()


# ----------------------------------------------------------------------------- bench
def test_bench_runs_the_tradeoff_script_with_out_quick_and_script_options(tmp_path, capsys):
    import csv

    out = tmp_path / "bench"
    assert cli.main(["bench", "tradeoff", "--quick", "--quiet", "--out", str(out), "--",
                     "--scenes", "cornell-direct", "--width", "16", "--height", "12", "--errors", "0.08",
                     "--blocks", "8"]) == 0
    with open(out / "tradeoff.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["method"] for r in rows] == ["brute", "lightcuts", "coherent", "stochastic"]
    assert all(r["width"] == "16" and r["height"] == "12" for r in rows)
    assert float(rows[0]["rel_err_p99"]) == 0.0 and rows[0]["pareto_p99"] == "True"  # brute force: the reference
    assert rows[3]["samples"] == str(round(float(rows[1]["cut_mean"])))  # equal budget: Lightcuts' mean cut
    assert (out / "tradeoff_cornell-direct.png").stat().st_size > 0
    assert "tradeoff.csv" in capsys.readouterr().out


_NO_DASK = pytest.mark.skipif(importlib.util.find_spec("distributed") is None,
                              reason="the distributed extra is not installed (its absence: the next test)")


@pytest.mark.parametrize("name, script", [("table1", "paper_tables.py"), ("table2", "paper_tables.py"),
                                          ("tradeoff", "tradeoff.py"), ("scaling", "scaling.py"),
                                          ("convergence", "vpl_convergence.py"), ("peer", "peer.py"),
                                          pytest.param("distributed", "distributed.py", marks=_NO_DASK),
                                          ("floor", "floor.py"), ("overhead", "overhead.py"),
                                          ("cubemaps", "cubemaps.py"), ("ray-order", "ray_order.py"),
                                          ("examples", "readme_examples.py")])
def test_bench_runs_the_named_script_with_its_options(name, script, monkeypatch, tmp_path):
    import runpy

    seen = {}

    def fake_run_path(path, run_name=None):
        seen.update(path=Path(path), argv=list(sys.argv), run_name=run_name)

    monkeypatch.setattr(runpy, "run_path", fake_run_path)
    argv = sys.argv
    assert cli.main(["bench", name, "--out", str(tmp_path), "--quick"]) == 0
    assert seen["path"] == Path(__file__).resolve().parents[1] / "benchmarks" / script
    assert seen["argv"][1:] == ["--out", str(tmp_path), "--quick"] and seen["run_name"] == "__main__"
    assert sys.argv is argv  # restored


@pytest.mark.parametrize("script", sorted(set(cli.BENCHMARKS.values())))
def test_every_bench_script_takes_the_options_bench_passes_on(script):
    """`bench NAME --out DIR --quick --quiet` hands its options to the script: each script
    must take all three (readme_examples.py had no --quiet: `bench examples --quiet` failed)."""
    path = Path(__file__).resolve().parents[1] / "benchmarks" / script
    done = subprocess.run([sys.executable, str(path), "--help"], capture_output=True, text=True, timeout=120)
    if done.returncode != 0 and "No module named 'distributed'" in done.stderr:
        pytest.skip("needs the distributed extra")
    assert done.returncode == 0, done.stderr
    for option in ("--out", "--quick", "--quiet"):
        assert re.search(rf"(^|[\s\[]){option}\b", done.stdout), (option, done.stdout)


def test_bench_distributed_without_dask_names_the_extra(monkeypatch, capsys):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "distributed" else real(name, *a))
    assert cli.main(["bench", "distributed", "--quick"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "coherent_lightcuts[distributed]" in err


def test_bench_without_the_repository_names_what_is_missing(tmp_path, monkeypatch, capsys):
    # As if pip-installed: the package in site-packages, run outside any checkout.
    monkeypatch.setattr(cli, "__file__", str(tmp_path / "site-packages" / "coherent_lightcuts" / "cli.py"))
    monkeypatch.chdir(tmp_path)
    assert cli.main(["bench", "tradeoff", "--quick"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(PREFIX)
    assert "benchmarks/" in err and "tradeoff.py" in err and "checkout" in err


def test_bench_unknown_name_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["bench", "table3"])
    assert info.value.code == 2
    assert "table3" in capsys.readouterr().err
