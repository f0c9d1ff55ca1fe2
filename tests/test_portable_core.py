"""The portable core against this build: csrc/ compiled here with CLC_NO_SIMD (the CMake
option of that name), the scalar code that a machine without SSE2 runs (an ARM Mac, say),
must render the same floats as the build under test, which on x86-64 takes the bounds in
SSE lanes. Built with the system's C++ compiler and pybind11's headers, as
tests/test_engines_cpp.py builds its checks, with the package's float flags (no fused
multiply-adds, no fast math: IEEE results, whatever the optimisation level)."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import sysconfig
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

import coherent_lightcuts
from coherent_lightcuts import _core, load_scene, render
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

RENDERS = """
import hashlib, json, sys
import numpy as np
from coherent_lightcuts import _core, load_scene, render

def digest(a):
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()

out = {"simd": _core.simd, "core": _core.__file__, "renders": {}}
width, height = int(sys.argv[1]), int(sys.argv[2])
for path in sys.argv[3:]:
    scene = load_scene(path)
    for method in ("lightcuts", "coherent"):
        r = render(scene, method, width=width, height=height, workers=1, seed=1)
        out["renders"][f"{path} {method}"] = {
            "image": digest(r.image), **{k: digest(v) for k, v in sorted(r.maps.items())},
            "shadow_rays": r.stats["shadow_rays"], "bound_evals": r.stats["bound_evals"]}
print(json.dumps(out))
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
    shutil.copytree(Path(coherent_lightcuts.__file__).parent, package, ignore=shutil.ignore_patterns("_core*"))
    includes = [f"-I{pybind11.get_include()}", f"-I{sysconfig.get_paths()['include']}", f"-I{ROOT / 'csrc'}"]

    def compile_one(name: str) -> Path:
        obj = root / f"{name}.o"
        built = subprocess.run([COMPILER, *FLAGS, *includes, "-c", str(ROOT / "csrc" / f"{name}.cpp"), "-o",
                                str(obj)], capture_output=True, text=True)
        assert built.returncode == 0, built.stderr
        return obj

    with ThreadPoolExecutor(max_workers=os.cpu_count() or 2) as pool:
        objects = list(pool.map(compile_one, SOURCES))
    module = package / f"_core{sysconfig.get_config_var('EXT_SUFFIX')}"
    linked = subprocess.run([COMPILER, "-shared", *map(str, objects), "-o", str(module)], capture_output=True,
                            text=True)
    assert linked.returncode == 0, linked.stderr
    return root


def scene_files() -> list[str]:
    files = [builtin_scenes_dir() / f"{name}.toml" for name in SCENES]
    if data_dir() is not None and data_dir().is_dir():
        files += [builtin_scenes_dir() / f"{name}.toml" for name in DATA_SCENES]
    return [str(f) for f in files]


def renders_of(package_root: Path, files: list[str]) -> dict:
    # -S: no site module, so no .pth file runs (an editable install's hook, in one, would
    # import this build instead); site-packages come after the portable package instead.
    site = dict.fromkeys([sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]])
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(package_root), *site]))
    if data_dir() is not None:
        env["COHERENT_LIGHTCUTS_DATA"] = str(data_dir())
    run = subprocess.run([sys.executable, "-S", "-c", RENDERS, *map(str, SIZE), *files], env=env,
                         capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout)


def digest(a) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


def test_the_portable_core_renders_the_same_floats_as_this_build(portable_package):
    files = scene_files()
    portable = renders_of(portable_package, files)
    assert portable["simd"] == "none", portable
    assert Path(portable["core"]).is_relative_to(portable_package), portable["core"]
    for path in files:
        scene = load_scene(path)
        for method in ("lightcuts", "coherent"):
            r = render(scene, method, width=SIZE[0], height=SIZE[1], workers=1, seed=1)
            here = {"image": digest(r.image), **{k: digest(v) for k, v in sorted(r.maps.items())},
                    "shadow_rays": r.stats["shadow_rays"], "bound_evals": r.stats["bound_evals"]}
            there = portable["renders"][f"{path} {method}"]
            assert here == there, f"{Path(path).stem}, {method}: the portable core differs from this build"
