"""The builds of the core against each other: they must render the same floats.

- The portable core: csrc/ compiled here with CLC_NO_SIMD (the CMake option of that name),
  the scalar code that a machine without SSE2 runs (an ARM Mac, say), against the build
  under test, which on x86-64 takes the bounds in SSE lanes (VEX-encoded in the x86-64-v3
  build). Built with the system's C++ compiler and pybind11's headers, as
  tests/test_engines_cpp.py builds its checks, with the package's float flags (no fused
  multiply-adds, no fast math: IEEE results, whatever the optimisation level).
- The installed baseline build against the x86-64-v3 one (the same code, compiled for AVX2),
  where this CPU runs the latter: ``COHERENT_LIGHTCUTS_CORE=baseline`` loads the former in a
  process of its own (one build a process, see _core.py).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

import coherent_lightcuts
from coherent_lightcuts import _core, _cpu
from coherent_lightcuts.data import builtin_scenes_dir, data_dir

pybind11 = pytest.importorskip("pybind11")

ROOT = Path(__file__).resolve().parents[1]
COMPILER = os.environ.get("CXX", "c++")
FLAGS = ["-std=c++17", "-O2", "-fPIC", "-fvisibility=hidden", "-fno-math-errno", "-ffp-contract=off", "-DCLC_NO_SIMD"]
SOURCES = ["module", "brute_force", "cut", "block"]

# Both methods on the scenes that need no data file, and on three of the data directory's
# when it is there: two glossy (their points take entry()'s scalar path in both builds, whose
# project() and cluster_upper() still differ between them) and a large diffuse one.
SCENES = ["cornell-direct", "cornell", "shirley6"]
DATA_SCENES = ["conference", "statues", "conference-diffuse"]
SIZE = (64, 48)

# The renders a build makes, run in a process of the build's own (python -c) and in this one:
# images, maps and counts, and the points' float64 radiance straight from the core (an image
# rounds it to float32, which hides how the running sums were rounded).
RENDERS = """
import hashlib, json, sys
import numpy as np
from coherent_lightcuts import _core, load_scene, render
from coherent_lightcuts.cuts import CutSettings, coherent_lightcuts, lightcuts
from coherent_lightcuts.gather import camera_hits
from coherent_lightcuts.light_tree import build_light_trees
from coherent_lightcuts.render import estimate_adaptation_luminance, material_arrays
from coherent_lightcuts.visibility import Tracer


def digest(a):
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


def radiance(scene, method):
    tracer = Tracer(scene.geometry.vertices, scene.geometry.faces)
    points, _ = camera_hits(scene, tracer)
    materials, vpls = material_arrays(scene), scene.vpls(seed=1)
    trees = build_light_trees(vpls, seed=1)
    la = estimate_adaptation_luminance(points, materials, vpls, tracer, scene.ray_offset, 1)
    settings = CutSettings(error=0.02, floor=0.002 * la, max_cut=1000, ray_offset=scene.ray_offset)
    if method == "lightcuts":
        return lightcuts(points, materials, vpls, trees, tracer, settings)[0]
    return coherent_lightcuts(points, materials, vpls, trees, tracer, settings, scene.camera.width, 16)[0]


def renders(width, height, files):
    out = {"simd": _core.simd, "build": _core.build, "core": _core.__file__, "renders": {}}
    for path in files:
        scene = load_scene(path)
        for method in ("lightcuts", "coherent"):
            r = render(scene, method, width=width, height=height, workers=1, seed=1)
            out["renders"][f"{path} {method}"] = {
                "image": digest(r.image), **{k: digest(v) for k, v in sorted(r.maps.items())},
                "radiance": digest(radiance(scene.with_resolution(width, height), method)),
                "shadow_rays": r.stats["shadow_rays"], "bound_evals": r.stats["bound_evals"]}
    return out


if __name__ == "__main__":
    print(json.dumps(renders(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3:])))
"""


@pytest.fixture(scope="module")
def portable_package(tmp_path_factory) -> Path:
    """A copy of the installed package with its _core built from csrc/ with CLC_NO_SIMD."""
    if _core.simd == "none":
        pytest.skip("this build is the portable core itself (no SSE2 here)")
    if shutil.which(COMPILER) is None:
        pytest.skip(f"no C++ compiler {COMPILER!r} (set CXX)")
    if not (ROOT / "csrc" / "module.cpp").is_file():
        pytest.skip("no csrc/ beside the tests")
    root = tmp_path_factory.mktemp("portable")
    package = root / "coherent_lightcuts"
    # The package without its builds of the core (an editable install keeps its compiled
    # modules elsewhere: _cpu comes from where it is).
    shutil.copytree(Path(coherent_lightcuts.__file__).parent, package, ignore=shutil.ignore_patterns("_core_*", "_cpu*"))
    shutil.copy2(_cpu.__file__, package)
    includes = [f"-I{pybind11.get_include()}", f"-I{sysconfig.get_paths()['include']}", f"-I{ROOT / 'csrc'}"]

    def compile_one(name: str) -> Path:
        obj = root / f"{name}.o"
        built = subprocess.run([COMPILER, *FLAGS, *includes, "-c", str(ROOT / "csrc" / f"{name}.cpp"), "-o",
                                str(obj)], capture_output=True, text=True)
        assert built.returncode == 0, built.stderr
        return obj

    with ThreadPoolExecutor(max_workers=os.cpu_count() or 2) as pool:
        objects = list(pool.map(compile_one, SOURCES))
    module = package / f"_core_baseline{sysconfig.get_config_var('EXT_SUFFIX')}"
    linked = subprocess.run([COMPILER, "-shared", *map(str, objects), "-o", str(module)], capture_output=True,
                            text=True)
    assert linked.returncode == 0, linked.stderr
    return root


def scene_files() -> list[str]:
    files = [builtin_scenes_dir() / f"{name}.toml" for name in SCENES]
    if data_dir() is not None and data_dir().is_dir():
        files += [builtin_scenes_dir() / f"{name}.toml" for name in DATA_SCENES]
    return [str(f) for f in files]


def renders_of(files: list[str], package_root: Path | None = None) -> dict:
    """The renders of `files` in a process of their own that loads the baseline build: the
    installed one, or the package at `package_root`."""
    env = dict(os.environ, COHERENT_LIGHTCUTS_CORE="baseline")
    args = [sys.executable, "-c", RENDERS]
    if package_root is not None:
        # -S: no site module, so no .pth file runs (an editable install's hook, in one, would
        # import this build instead); site-packages come after the portable package instead.
        site = dict.fromkeys([sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]])
        env["PYTHONPATH"] = os.pathsep.join([str(package_root), *site])
        args.insert(1, "-S")
    if data_dir() is not None:
        env["COHERENT_LIGHTCUTS_DATA"] = str(data_dir())
    run = subprocess.run([*args, *map(str, SIZE), *files], env=env, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout.strip().splitlines()[-1])  # (the last line: an editable build may talk first)


@pytest.fixture(scope="module")
def these_renders() -> dict:
    """The renders of scene_files() by this process's build."""
    script = {"__name__": "renders"}
    exec(RENDERS, script)
    return script["renders"](*SIZE, scene_files())["renders"]


def assert_same(here: dict, there: dict, what: str) -> None:
    assert here.keys() == there.keys()
    for key, values in here.items():
        path, method = key.rsplit(" ", 1)
        assert values == there[key], f"{Path(path).stem}, {method}: {what} differs from this build ({_core.build})"


def test_the_portable_core_renders_the_same_floats_as_this_build(portable_package, these_renders):
    portable = renders_of(scene_files(), portable_package)
    assert portable["simd"] == "none", portable
    assert Path(portable["core"]).is_relative_to(portable_package), portable["core"]
    assert_same(these_renders, portable["renders"], "the portable core")


def test_the_baseline_build_renders_the_same_floats_as_the_x86_64_v3_build(request):
    if _core.build != "x86-64-v3":
        pytest.skip(f"this process runs the {_core.build} build, not x86-64-v3's (its CPU, or how it was built)")
    these_renders = request.getfixturevalue("these_renders")  # (only once the test runs)
    baseline = renders_of(scene_files())
    assert baseline["build"] == "baseline" and baseline["simd"] == _core.simd, baseline
    assert Path(baseline["core"]).name.startswith("_core_baseline"), baseline["core"]
    assert_same(these_renders, baseline["renders"], "the baseline build")


def test_the_cpu_check_agrees_with_the_kernels_cpu_flags():
    """_cpu.x86_64_v3() against /proc/cpuinfo (Linux): the flags of x86-64-v3, which the
    kernel lists only where the OS saves the AVX registers."""
    cpuinfo = Path("/proc/cpuinfo")
    if not cpuinfo.is_file():
        pytest.skip("no /proc/cpuinfo")
    flags = next((set(line.split(":", 1)[1].split()) for line in cpuinfo.read_text().splitlines()
                  if line.startswith("flags")), set())
    if not flags:
        pytest.skip("/proc/cpuinfo lists no x86 flags")
    v3 = {"avx", "avx2", "fma", "bmi1", "bmi2", "f16c", "movbe", "abm", "xsave"} <= flags  # (abm: LZCNT)
    assert _cpu.x86_64_v3() == v3, sorted(flags)
    built = any(Path(_core.__file__).parent.glob("_core_v3*"))
    asked = os.environ.get("COHERENT_LIGHTCUTS_CORE", "").strip()  # (the suite run on one build)
    assert _core.build == (asked or ("x86-64-v3" if v3 and built else "baseline"))


@pytest.mark.parametrize("value, message", [
    ("avx2", "COHERENT_LIGHTCUTS_CORE='avx2': expected one of baseline, x86-64-v3"),
    ("baseline", None),
])
def test_the_core_build_is_picked_by_its_environment_variable(value, message):
    run = subprocess.run([sys.executable, "-c", "import coherent_lightcuts as c; print(c._core.build)"],
                         env=dict(os.environ, COHERENT_LIGHTCUTS_CORE=value), capture_output=True, text=True)
    if message is None:
        assert run.returncode == 0, run.stderr
        assert run.stdout.strip().splitlines()[-1] == value
    else:  # a setting to change: no advice to reinstall
        assert run.returncode != 0 and message in run.stderr, run.stderr
        assert "CoreChoiceError" in run.stderr and "pip install" not in run.stderr, run.stderr


@pytest.mark.parametrize("command", [["coherent-lightcuts", "--help"], ["-m", "coherent_lightcuts", "info", "cornell"]])
def test_a_bad_core_choice_is_one_line_and_status_2_on_the_command_line(command):
    """The package imports the core before the CLI's main can catch its error: a 16-line
    traceback and status 1, --help included (reviews 17a, 18b)."""
    script = Path(sys.executable).with_name("coherent-lightcuts")
    if command[0] == "coherent-lightcuts" and not script.exists():
        pytest.skip(f"no {script} (the package is not installed in this Python's environment)")
    argv = [str(script), *command[1:]] if command[0] == "coherent-lightcuts" else [sys.executable, *command]
    run = subprocess.run(argv, env=dict(os.environ, COHERENT_LIGHTCUTS_CORE="avx2"), capture_output=True, text=True)
    assert run.returncode == 2 and run.stderr == ("coherent-lightcuts: error: COHERENT_LIGHTCUTS_CORE='avx2': expected "
                                                  "one of baseline, x86-64-v3 (or unset: the best this CPU runs)\n"), run


def test_a_bad_core_choice_in_another_programs_import_stays_an_exception(tmp_path):
    """Only the command line turns it into one line and status 2: another package run with
    -m that imports this one gets the exception (review 18c)."""
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "__init__.py").write_text("import coherent_lightcuts\n")
    (tmp_path / "other" / "__main__.py").write_text("")
    run = subprocess.run([sys.executable, "-m", "other"], cwd=tmp_path, capture_output=True, text=True,
                         env=dict(os.environ, COHERENT_LIGHTCUTS_CORE="avx2"))
    assert run.returncode == 1 and "CoreChoiceError" in run.stderr, run


def test_a_package_without_the_x86_64_v3_build_loads_the_baseline(portable_package):
    """The portable package has one build (as a non-x86 wheel has): with nothing asked,
    it loads that one; asked for x86-64-v3 on a CPU that runs it, it says what is missing."""
    site = dict.fromkeys([sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]])
    env = {k: v for k, v in os.environ.items() if k != "COHERENT_LIGHTCUTS_CORE"}
    env["PYTHONPATH"] = os.pathsep.join([str(portable_package), *site])
    code = "import coherent_lightcuts as c; print(c._core.build, c._core.simd)"
    run = subprocess.run([sys.executable, "-S", "-c", code], env=env, capture_output=True, text=True)
    assert run.returncode == 0 and run.stdout.split() == ["baseline", "none"], run.stderr
    if _cpu.x86_64_v3():
        run = subprocess.run([sys.executable, "-S", "-c", code], env=dict(env, COHERENT_LIGHTCUTS_CORE="x86-64-v3"),
                             capture_output=True, text=True)
        assert run.returncode != 0 and "_core_v3" in run.stderr, run.stderr
