"""Failure behaviour (issue 6): interrupted renders and dead worker processes.

What must hold:
* an interrupted CLI render (SIGINT, as from Ctrl-C) exits with status 130 within seconds,
  says so in one line, and leaves every existing output file byte for byte as it was, with
  no temporary file left beside it (outputs are written atomically, film.py);
* a worker process that dies mid-render raises ``RenderError`` naming the tile it was
  rendering (with its pid and pixels), promptly, and leaves no worker process behind.

Every scenario runs in a subprocess with a timeout, so that a hang fails the test instead of
stalling the suite; the process group is killed on the way out whatever happens.
"""

from __future__ import annotations

import json
import os
import re
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import coherent_lightcuts
from coherent_lightcuts import film

#: Seconds a scenario may take before it counts as a hang (each takes a few seconds).
TIMEOUT = 90

#: Long enough to be interrupted (minutes of brute force at full size; a 32 x 32 brute-force
#: tile takes about a second), cheap to set up.
SLOW_SCENE = """
[camera]
position = [0, -1.5, 3]
look_at = [0, 0, 0]
up = [0, 0, 1]
fov_deg = 50
width = 240
height = 180

[materials.white]
diffuse = 0.7

[[meshes]]
shape = "quad"
corners = [[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0]]
material = "white"

[[meshes]]
shape = "box"
min = [-0.4, -0.4, 0]
max = [0.4, 0.4, 0.6]
material = "white"

[[lights]]
type = "area"
shape = "quad"
corners = [[-0.5, -0.5, 2], [-0.5, 0.5, 2], [0.5, 0.5, 2], [0.5, -0.5, 2]]
radiance = 3
vpls = 20000
"""


@pytest.fixture
def slow_scene(tmp_path) -> Path:
    path = tmp_path / "slow.toml"
    path.write_text(SLOW_SCENE)
    return path


def _env() -> dict:
    env = dict(os.environ)
    package_parent = str(Path(coherent_lightcuts.__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (package_parent, env.get("PYTHONPATH")) if p)
    return env


def _kill_group(proc: subprocess.Popen) -> None:
    """Kill what is left of the scenario's process group (the CLI and its workers)."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()
    for stream in (proc.stdout, proc.stderr):
        stream.close()


def _wait_for(proc: subprocess.Popen, marker: bytes, timeout: float) -> bytes:
    """Read the process's stderr until ``marker`` appears (e.g. the progress bar)."""
    seen, deadline = b"", time.monotonic() + timeout
    while marker not in seen:
        left = deadline - time.monotonic()
        assert left > 0 and proc.poll() is None, f"no {marker!r} on stderr: {seen.decode(errors='replace')}"
        ready, _, _ = select.select([proc.stderr], [], [], left)
        if ready:
            seen += os.read(proc.stderr.fileno(), 65536)
    return seen


def _group_is_empty(pgid: int, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.1)
    return False


# ----------------------------------------------------------------------------- interrupts
@pytest.mark.parametrize("workers, to_group", [(1, False), (2, True)],
                         ids=["in-process, SIGINT to the CLI", "2 workers, SIGINT to the process group (Ctrl-C)"])
def test_interrupted_cli_render_leaves_existing_outputs_intact(tmp_path, slow_scene, workers, to_group):
    outputs = {"out.exr": b"the previous EXR", "out.png": b"the previous PNG", "stats.json": b"{}\n"}
    for name, content in outputs.items():
        (tmp_path / name).write_bytes(content)
    proc = subprocess.Popen(
        [sys.executable, "-m", "coherent_lightcuts.cli", "render", str(slow_scene), "--method", "brute",
         "--out", str(tmp_path / "out.exr"), "--png", str(tmp_path / "out.png"),
         "--stats", str(tmp_path / "stats.json"), "--workers", str(workers)],
        cwd=tmp_path, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        seen = _wait_for(proc, b"tile", TIMEOUT)  # the progress bar: the render has started
        if to_group:
            time.sleep(1.0)  # let the workers start their tiles
            os.killpg(proc.pid, signal.SIGINT)
        else:
            proc.send_signal(signal.SIGINT)
        status = proc.wait(timeout=TIMEOUT)
        err = (seen + proc.stderr.read()).decode(errors="replace")
    finally:
        _kill_group(proc)
    assert status == 130, err
    # One line after the progress bar (which may end without a newline): no traceback, from
    # the CLI or from a worker.
    assert err.rstrip("\n").split("\n")[-1].endswith("coherent-lightcuts: interrupted; no output was changed"), err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    for name, content in outputs.items():
        assert (tmp_path / name).read_bytes() == content, name
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([*outputs, "slow.toml"])  # no temporary files
    assert _group_is_empty(proc.pid), "worker processes outlived the interrupted render"


def test_an_interrupt_while_writing_keeps_the_old_file(tmp_path, monkeypatch):
    """A KeyboardInterrupt in the middle of a write (the one moment a SIGINT cannot be timed
    from outside): the old file stays, the half-written temporary file goes."""
    import OpenEXR

    out = tmp_path / "keep.exr"
    film.write_exr(out, np.full((2, 3, 3), 0.5, np.float32))
    old = out.read_bytes()

    def interrupted(self, path, *args, **kwargs):
        Path(path).write_bytes(b"half an EXR")
        raise KeyboardInterrupt

    monkeypatch.setattr(OpenEXR.File, "write", interrupted)
    with pytest.raises(KeyboardInterrupt):
        film.write_exr(out, np.zeros((4, 4, 3), np.float32))
    assert out.read_bytes() == old
    assert [p.name for p in tmp_path.iterdir()] == ["keep.exr"]


# ----------------------------------------------------------------------------- dead workers
#: Renders with two workers and SIGKILLs one of them (a crash, as a segfault or the OOM
#: killer would): at once (`setup`), or once the first tile has come back and the workers
#: are busy with the next ones (`busy`; the parent's progress bar tells when). Prints JSON.
DEAD_WORKER = r"""
import json, multiprocessing, os, signal, sys, threading, time
import tqdm.auto
from coherent_lightcuts import RenderError, load_scene, render

when = sys.argv[2]
first_tile = threading.Event()

class Spy(tqdm.auto.tqdm):  # the parent's progress bar, updated once per finished tile
    def update(self, n=1):
        first_tile.set()
        return super().update(n)

tqdm.auto.tqdm = Spy
killed = []

def kill_a_worker():
    if when == "busy":
        first_tile.wait()
        time.sleep(0.3)  # well inside the next tiles (each takes about a second): both are busy
    while not multiprocessing.active_children():
        time.sleep(0.001)
    child = multiprocessing.active_children()[0]
    killed.append(child.pid)
    os.kill(child.pid, signal.SIGKILL)

threading.Thread(target=kill_a_worker, daemon=True).start()
t0 = time.monotonic()
try:
    render(load_scene(sys.argv[1]), method="brute", width=128, height=96, workers=2)
    error = None
except RenderError as e:
    error = str(e)
seconds = time.monotonic() - t0
deadline = time.monotonic() + 10  # reaping the ended workers may trail the exception a little
while multiprocessing.active_children() and time.monotonic() < deadline:
    time.sleep(0.05)
print(json.dumps({"error": error, "killed": killed, "seconds": seconds,
                  "alive": [p.pid for p in multiprocessing.active_children()]}))
"""


def _dead_worker(scene: Path, when: str) -> dict:
    proc = subprocess.Popen([sys.executable, "-c", DEAD_WORKER, str(scene), when], env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        _kill_group(proc)
        pytest.fail(f"the render hung after a worker died (no answer in {TIMEOUT} s)")
    finally:
        _kill_group(proc)
    assert proc.returncode == 0, err.decode(errors="replace")
    assert _group_is_empty(proc.pid), "worker processes outlived the failed render"
    return json.loads(out.decode().strip().splitlines()[-1])


def test_a_worker_that_dies_mid_tile_is_reported_with_its_tile(slow_scene):
    report = _dead_worker(slow_scene, "busy")
    assert report["error"] is not None, "the render completed although a worker was killed"
    (pid,) = report["killed"]
    assert re.fullmatch(rf"a worker process \(pid {pid}, killed by SIGKILL\) died while rendering tile \d+ "
                        r"\(\d+ gather points, pixels x \d+-\d+, y \d+-\d+\)", report["error"]), report["error"]
    assert report["alive"] == []


def test_a_worker_that_dies_at_once_fails_the_render_promptly(slow_scene):
    """Killed while still starting (or just after taking its first tile): RenderError all
    the same, not a hang and not a partial image."""
    report = _dead_worker(slow_scene, "setup")
    assert report["error"] is not None and report["error"].startswith("a worker process ")
    assert report["alive"] == []
