"""The tile engines of csrc/ without the binding: tests/cpp/engine_checks.cpp, built here
with the system's C++ compiler (the one that builds the package) and, on Linux, with the
address and undefined-behaviour sanitizers, then run. It checks what the binding's own
checks would hide from a Python test: each engine rejects answers that do not match the
rays it issued, and the block engine a tree it cannot reuse representatives in."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = [ROOT / "csrc" / "cut.cpp", ROOT / "csrc" / "block.cpp", ROOT / "tests" / "cpp" / "engine_checks.cpp"]
COMPILER = os.environ.get("CXX", "c++")
SANITIZE = ["-fsanitize=address,undefined", "-fno-sanitize-recover=all"] if sys.platform == "linux" else []


@pytest.fixture(scope="module")
def engine_checks(tmp_path_factory) -> Path:
    if shutil.which(COMPILER) is None:
        pytest.skip(f"no C++ compiler {COMPILER!r} (set CXX)")
    exe = tmp_path_factory.mktemp("cpp") / "engine_checks"
    command = [COMPILER, "-std=c++17", "-O1", "-g", *SANITIZE, f"-I{ROOT / 'csrc'}", *map(str, SOURCES), "-o",
               str(exe)]
    built = subprocess.run(command, capture_output=True, text=True)
    assert built.returncode == 0, built.stderr
    return exe


def test_the_engines_check_their_own_preconditions(engine_checks):
    env = {**os.environ, "ASAN_OPTIONS": "detect_leaks=1", "UBSAN_OPTIONS": "print_stacktrace=1"}
    ran = subprocess.run([str(engine_checks)], capture_output=True, text=True, env=env, timeout=120)
    lines = ran.stdout.splitlines()
    assert ran.returncode == 0 and lines and all(line.startswith("ok ") for line in lines), ran.stdout + ran.stderr
    assert len(lines) == 7, lines
