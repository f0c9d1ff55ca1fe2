"""Failure behaviour: interrupted renders, failed tiles, dead worker processes, plain scripts.

What must hold:
* an interrupted CLI render (SIGINT, as from Ctrl-C) exits with status 130 within about a
  second, says so in one line, and leaves every existing output file byte for byte as it
  was, with no temporary file left beside it (outputs are written atomically, film.py);
* a tile that fails (an exception on a worker thread, or the death of a process executor's
  worker) raises ``RenderError`` naming the tile's pixels and the cause, promptly;
* a script without a ``__main__`` guard renders with the default workers (threads), from a
  file, from stdin and in Jupyter.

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
import threading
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


def _interruptible() -> None:
    """In the child, before Python starts: SIGINT as by default. A job started in the
    background by a shell without job control (a CI script's `cmd &`) inherits SIGINT
    ignored, and Python then installs no KeyboardInterrupt: the scenarios would render on."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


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
                         ids=["in the calling thread, SIGINT to the CLI", "2 threads, SIGINT to the process group (Ctrl-C)"])
def test_interrupted_cli_render_leaves_existing_outputs_intact(tmp_path, slow_scene, workers, to_group):
    outputs = {"out.exr": b"the previous EXR", "out.png": b"the previous PNG", "stats.json": b"{}\n"}
    for name, content in outputs.items():
        (tmp_path / name).write_bytes(content)
    proc = subprocess.Popen(
        [sys.executable, "-m", "coherent_lightcuts.cli", "render", str(slow_scene), "--method", "brute",
         "--out", str(tmp_path / "out.exr"), "--png", str(tmp_path / "out.png"),
         "--stats", str(tmp_path / "stats.json"), "--workers", str(workers)],
        cwd=tmp_path, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
        preexec_fn=_interruptible)
    try:
        seen = _wait_for(proc, b"tile", TIMEOUT)  # the progress bar: the render has started
        if to_group:
            time.sleep(1.0)  # let the threads start their tiles
        t0 = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT) if to_group else proc.send_signal(signal.SIGINT)
        status = proc.wait(timeout=TIMEOUT)
        seconds = time.monotonic() - t0
        err = (seen + proc.stderr.read()).decode(errors="replace")
    finally:
        _kill_group(proc)
    assert status == 130, err
    # "Within about a second": tiles stop between waves (brute force: chunks of pairs, each
    # a fraction of a second); generous, as the machine may be busy.
    assert seconds < 10, f"the render took {seconds:.1f} s to stop"
    # One line after the progress bar (which may end without a newline): no traceback, from
    # the CLI or from a worker.
    assert err.rstrip("\n").split("\n")[-1].endswith("coherent-lightcuts: interrupted; no output was changed"), err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    for name, content in outputs.items():
        assert (tmp_path / name).read_bytes() == content, name
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([*outputs, "slow.toml"])  # no temporary files
    assert _group_is_empty(proc.pid), "worker processes outlived the interrupted render"


#: Ctrl-C in a script rendering on two threads, each tile of which takes tens of seconds
#: (32 x 32 points x 200,000 VPLs): the render must stop within the current wave (here a
#: chunk of pairs, a fraction of a second), not at the end of the tiles. Prints JSON.
INTERRUPTED_SCRIPT = r"""
import json, os, signal, sys, threading, time
from coherent_lightcuts import load_scene, render

scene = load_scene(sys.argv[1])
scene.area_lights[0] = type(scene.area_lights[0])(scene.area_lights[0].triangles, scene.area_lights[0].radiance, 200000)
sent = []

def interrupt():
    time.sleep(3.0)  # both threads well inside their first tile
    sent.append(time.monotonic())
    os.kill(os.getpid(), signal.SIGINT)

threading.Thread(target=interrupt, daemon=True).start()
try:
    render(scene, method="brute", width=64, height=32, workers=2)
    outcome = "completed"
except KeyboardInterrupt:
    outcome = "interrupted"
print(json.dumps({"outcome": outcome, "seconds": time.monotonic() - sent[0] if sent else None,
                  "threads": [t.name for t in threading.enumerate() if t.name.startswith("clc-tile")]}))
"""


#: Light trees built again and again over cornell's 21,000 VPLs (its 20,000 indirect ones
#: make k-d tree queries on every core, ~12% of a build's 0.3 s), interrupted every 20-300
#: ms: an interrupt lands in such a query about once in ten. Prints the builds finished and
#: the interrupts caught.
TREE_BUILDS = r"""
import faulthandler, os, random, signal, sys, threading, time
faulthandler.enable()
import coherent_lightcuts as clc
from coherent_lightcuts.light_tree import build_light_trees
vpls = clc.load_scene("cornell").vpls()
build_light_trees(vpls)  # (imports and a first build before any interrupt)
built, caught, rng = 0, 0, random.Random(7)
def interrupts():
    while True:
        time.sleep(rng.uniform(0.02, 0.3))
        os.kill(os.getpid(), signal.SIGINT)
threading.Thread(target=interrupts, daemon=True).start()
deadline = time.monotonic() + float(sys.argv[1])
while time.monotonic() < deadline:
    try:
        build_light_trees(vpls)
        built += 1
    except KeyboardInterrupt:
        caught += 1
signal.signal(signal.SIGINT, signal.SIG_IGN)
print(built, caught)
"""


def test_ctrl_c_while_light_trees_are_built_is_a_keyboard_interrupt():
    """SciPy's k-d tree query on every core, interrupted, freed buffers its own threads still
    wrote to: Ctrl-C in a first render of cornell (or a notebook's interrupt) was a
    segmentation fault, after 1 to 36 interrupts in a review's runs (4 of 4). Here 15 s of
    interrupts, ~90 of them."""
    proc = subprocess.run([sys.executable, "-c", TREE_BUILDS, "15"], capture_output=True, text=True, env=_env(),
                          timeout=TIMEOUT, preexec_fn=_interruptible)
    assert proc.returncode == 0, f"status {proc.returncode}: {proc.stderr[-3000:]}"
    built, caught = map(int, proc.stdout.split()[-2:])
    assert caught >= 30, (built, caught)  # (the interrupts landed; on a busy machine few builds finish)


def test_ctrl_c_stops_a_threaded_render_within_a_wave(slow_scene):
    proc = subprocess.run([sys.executable, "-c", INTERRUPTED_SCRIPT, str(slow_scene)], capture_output=True, text=True,
                          env=_env(), timeout=TIMEOUT, preexec_fn=_interruptible)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["outcome"] == "interrupted", report
    # Without the stop flag the threads would finish their tiles: tens of seconds.
    assert report["seconds"] < 5, report
    assert report["threads"] == [], report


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


# ----------------------------------------------------------------------------- failed tiles
def test_a_tile_that_raises_fails_the_render_naming_the_tile_and_the_cause(monkeypatch, slow_scene):
    """An exception in one tile (on a worker thread) is a RenderError naming that tile's pixel
    range and the cause; the other tiles stop, and no render thread outlives the call."""
    from coherent_lightcuts import RenderError, load_scene, reference, render

    def failing(points, *args, **kwargs):
        if points.pixel.min() % 64 >= 32:  # the tiles of the right half of each 64-pixel band
            raise MemoryError("injected by the test")
        return reference_brute(points, *args, **kwargs)

    reference_brute = reference.brute_force
    monkeypatch.setattr(reference, "brute_force", failing)
    with pytest.raises(RenderError) as info:
        render(load_scene(slow_scene), method="brute", width=64, height=32, workers=2)
    assert re.fullmatch(r"tile 1 \(pixels x 32-63, y 0-31; \d+ gather points\) failed: "
                        r"MemoryError: injected by the test", str(info.value)), str(info.value)
    assert isinstance(info.value.__cause__, MemoryError)
    assert not [t.name for t in threading.enumerate() if t.name.startswith("clc-tile")]


#: Renders on a process pool passed as the executor, whose worker SIGKILLs itself in the tile
#: of pixels x >= 64 (a crash, as a segfault or the OOM killer would). The pool forks, so
#: the patched tile function is the one the workers run. Prints JSON.
DEAD_WORKER = r"""
import json, multiprocessing, os, signal, sys, time
from concurrent.futures import ProcessPoolExecutor
from coherent_lightcuts import RenderError, load_scene, render, tiles

real = tiles.render_tile

def crashing(shared, task):
    if task.x[0] >= 64:
        os.kill(os.getpid(), signal.SIGKILL)
    return real(shared, task)

tiles.render_tile = crashing
scene = load_scene(sys.argv[1])
t0 = time.monotonic()
with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("fork")) as pool:
    try:
        render(scene, method="brute", width=128, height=32, executor=pool)
        error = None
    except RenderError as e:
        error = str(e)
print(json.dumps({"error": error, "seconds": time.monotonic() - t0,
                  "alive": [p.pid for p in multiprocessing.active_children()]}))
"""


def test_a_worker_process_that_dies_fails_the_render_naming_a_tile(slow_scene):
    """A process executor's worker that dies: RenderError naming a tile and the broken pool,
    promptly, not a hang and not a partial image."""
    proc = subprocess.Popen([sys.executable, "-c", DEAD_WORKER, str(slow_scene)], env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        pytest.fail(f"the render hung after a worker died (no answer in {TIMEOUT} s)")
    finally:
        _kill_group(proc)
    assert proc.returncode == 0, err.decode(errors="replace")
    report = json.loads(out.decode().strip().splitlines()[-1])
    assert report["error"] is not None, "the render completed although a worker was killed"
    assert re.fullmatch(r"tile \d+ \(pixels x \d+-\d+, y \d+-\d+; \d+ gather points\) failed: "
                        r"BrokenProcessPool: .*", report["error"]), report["error"]
    assert report["alive"] == []


def test_a_process_pool_executor_renders_the_same_image_as_threads():
    """The executor seam: tasks pickled to worker processes (which build their own tracer)
    give the bytes the thread pool gives. A task's square of 64x64 pixels is rendered as the
    threads' tiles of 32x32 (the largest tile held in memory is the threads' largest)."""
    from concurrent.futures import ProcessPoolExecutor

    from coherent_lightcuts import load_scene, render

    scene = load_scene("shirley6")
    threads = render(scene, method="lightcuts", width=80, height=40, workers=2)
    with ProcessPoolExecutor(2) as pool:
        processes = render(scene, method="lightcuts", width=80, height=40, executor=pool)
    assert processes.stats["executor"] == "ProcessPoolExecutor" and threads.stats["executor"] == "threads"
    assert (threads.stats["task_side"], processes.stats["task_side"]) == (32, 64)
    assert threads.stats["tile_side"] == processes.stats["tile_side"] == 32
    assert processes.stats["tile_memory_bytes_max"] == threads.stats["tile_memory_bytes_max"]
    assert processes.image.tobytes() == threads.image.tobytes()
    for name in threads.maps:
        assert np.array_equal(processes.maps[name], threads.maps[name]), name


def test_executor_and_workers_are_exclusive():
    from concurrent.futures import ThreadPoolExecutor

    from coherent_lightcuts import load_scene, render

    scene = load_scene("cornell-direct")
    with ThreadPoolExecutor(2) as pool, pytest.raises(ValueError, match="workers or executor"):
        render(scene, method="brute", width=8, height=6, workers=2, executor=pool)
    with pytest.raises(ValueError, match="executor must be a concurrent.futures.Executor"):
        render(scene, method="brute", width=8, height=6, executor=object())
    with pytest.raises(ValueError, match=r"got the string 'tcp://10.0.0.5:8786': for a scheduler's address, pass "
                                         r"cluster.connect\('tcp://10.0.0.5:8786'\)"):
        render(scene, method="brute", width=8, height=6, executor="tcp://10.0.0.5:8786")


def test_save_checks_the_exposure_it_is_given(tmp_path):
    from coherent_lightcuts import load_scene, render

    result = render(load_scene("cornell-direct"), method="brute", width=4, height=3, workers=1)
    for path in (tmp_path / "a.png", tmp_path / "a.exr"):
        with pytest.raises(TypeError, match="exposure must be a number of stops"):
            result.save(path, exposure="x")
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------- plain scripts
#: The plainest script a new user writes: no __main__ guard, default workers (every core).
PLAIN_SCRIPT = """
import coherent_lightcuts as clc
scene = clc.load_scene("cornell-direct")
result = clc.render(scene, method="coherent", width=96, height=72)
print(result.image.shape, result.stats["workers"])
"""


@pytest.mark.parametrize("how", ["file", "stdin"])
def test_a_plain_script_renders_with_default_workers(tmp_path, how):
    script = tmp_path / "render.py"
    script.write_text(PLAIN_SCRIPT)
    command = [sys.executable, str(script)] if how == "file" else [sys.executable, "-"]
    proc = subprocess.run(command, input=None if how == "file" else PLAIN_SCRIPT, capture_output=True, text=True,
                          cwd=tmp_path, env=_env(), timeout=TIMEOUT)
    assert proc.returncode == 0, proc.stderr
    shape, workers = proc.stdout.strip().rsplit(" ", 1)
    assert shape == "(72, 96, 3)"
    assert int(workers) == min(len(os.sched_getaffinity(0)), 2)  # 96 x 72: nine 32-pixel tiles


@pytest.mark.filterwarnings("ignore:Jupyter is migrating its paths:DeprecationWarning")
def test_a_plain_script_renders_in_jupyter(tmp_path):
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(PLAIN_SCRIPT)])
    NotebookClient(nb, timeout=TIMEOUT, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    (output,) = nb.cells[0].outputs
    assert output.output_type == "stream" and output.text.startswith("(72, 96, 3)"), output
