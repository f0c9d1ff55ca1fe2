"""Tiles on a Dask cluster (``cluster.py``): one ``distributed.LocalCluster`` of two worker
processes for the module (it takes seconds to start), against renders on local threads.

What must hold: the image, maps and statistics are the local render's, bit for bit (times
and the dispatch's own figures aside), also when a worker dies in the middle of a render;
each worker keeps one tracer per scene across tiles and renders, and a second render ships
no scene data; Ctrl-C cancels the render's tasks on the scheduler and stops its running
tiles; an unreachable scheduler, one without workers, and a missing ``distributed`` each
give one clear line (the CLI: exit status 2).
"""

from __future__ import annotations

import dataclasses
import functools
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from coherent_lightcuts import RenderError, cli, cluster, load_scene, render, tiles

#: Statistics that may differ between a cluster render and a local one besides times: what
#: dispatched the tiles (an executor's tasks are larger squares, each rendered as the
#: threads' tiles).
DISPATCH = {"workers", "executor", "cluster", "reused", "shadow_rays_per_s_per_core", "task_side"}


@pytest.fixture(scope="module")
def client():
    distributed = pytest.importorskip("distributed", reason="the `distributed` extra is not installed "
                                                            '(pip install ".[distributed]")')
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                                  silence_logs=40) as local, distributed.Client(local, set_as_default=False) as c:
        yield c


@pytest.fixture
def two_workers(client):
    """The module's client once both workers are up (a test may have killed one)."""
    client.wait_for_workers(2, timeout=120)
    return client


def assert_same_render(remote, local):
    assert remote.image.tobytes() == local.image.tobytes()
    assert remote.maps.keys() == local.maps.keys()
    for name in local.maps:
        assert remote.maps[name].tobytes() == local.maps[name].tobytes(), name
    same = {k for k in local.stats if "time_" not in k and k not in DISPATCH}
    assert {k: remote.stats[k] for k in same} == {k: local.stats[k] for k in same}


def test_a_cluster_render_is_the_local_render_and_ships_the_scene_once(two_workers):
    """Coherent Lightcuts with the optimal Table II figures (a second, Lightcuts render with
    per-pixel regions, also on the cluster); then again: nothing of the scene is shipped,
    and each worker still has the one tracer it built for the scene."""
    scene = load_scene("cornell")
    settings = dict(method="coherent", width=128, height=64, optimal=True)
    local = render(scene, workers=1, **settings)
    first = render(scene, executor=two_workers, **settings)
    assert_same_render(first, local)
    info = first.stats["cluster"]
    assert first.stats["executor"] == "dask"
    assert (local.stats["task_side"], first.stats["task_side"]) == (tiles.TILE["coherent"], tiles.TASK_TILE["coherent"])
    assert set(info["workers_used"]) <= set(two_workers.scheduler_info()["workers"]) and first.stats["workers"] >= 1
    geometry = scene.geometry.vertices.nbytes + scene.geometry.faces.nbytes
    assert info["bytes_shipped"]["scene"] >= 2 * geometry  # broadcast: a copy on each worker
    tracers = two_workers.run(lambda: {t: id(v) for t, v in tiles._TRACERS.items()})

    again = render(scene, executor=two_workers, **settings)
    assert_same_render(again, local)
    assert again.stats["cluster"]["bytes_shipped"]["scene"] == 0
    assert again.stats["cluster"]["scene_reused"] == {"geometry": True, "lights": True}
    assert two_workers.run(lambda: {t: id(v) for t, v in tiles._TRACERS.items()}) == tracers
    token = scene._derived.get("geometry_token", None, lambda: None)[0]
    assert all(token in tracers[w] for w in info["workers_used"]), (token, tracers)


def test_the_scene_stays_on_every_worker_between_renders(two_workers):
    """Dask's active memory manager drops all but one copy of data that no task waits for: a
    scene part scattered into Dask's memory was, between two renders, and each later render
    copied it from worker to worker. The workers hold it outside Dask's memory: after a cycle
    of the manager a render needs no transfer between workers, and ships nothing."""
    scene = load_scene("shirley6")
    settings = dict(method="lightcuts", width=256, height=192)  # 12 tasks: both workers take some
    first = render(scene, executor=two_workers, **settings)
    two_workers.amm.run_once()
    time.sleep(0.5)  # (its drops are asynchronous)

    def transfers(dask_worker):
        return len(dask_worker.transfer_incoming_log)

    before = two_workers.run(transfers)
    again = render(scene, executor=two_workers, **settings)
    assert two_workers.run(transfers) == before
    assert len(again.stats["cluster"]["workers_used"]) == 2
    assert again.stats["cluster"]["bytes_shipped"]["scene"] == 0
    assert again.image.tobytes() == first.image.tobytes()


def test_a_client_gone_leaves_no_record_of_what_it_pushed():
    """What a client pushed is recorded by its id while it lives (so that its next render
    pushes nothing); once it is gone, so is the record."""
    import gc

    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, processes=False, dashboard_address=":0") as local:
        c = distributed.Client(local, set_as_default=False)
        render(load_scene("cornell-direct"), method="brute", width=8, height=6, executor=c)
        key = c.id
        assert cluster._PUSHED[key]
        c.close()
        del c
        gc.collect()
        assert key not in cluster._PUSHED


def test_brute_force_on_the_cluster_is_the_local_brute_force(two_workers):
    scene = load_scene("shirley6")
    local = render(scene, method="brute", width=64, height=48, workers=2)
    assert_same_render(render(scene, method="brute", width=64, height=48, executor=two_workers), local)


def _dies_once(real, marker: str, geometry, lights, settings, task, *rest):
    """The tile task, but the worker running tile 1 first exits its process (as a crash or
    the OOM killer would); ``marker`` makes it happen once."""
    if task.index == 1 and not os.path.exists(marker):
        open(marker, "w").close()
        os._exit(1)
    return real(geometry, lights, settings, task, *rest)


def test_a_worker_that_dies_mid_render_has_its_tiles_rerun_and_the_image_is_the_same(two_workers, tmp_path,
                                                                                   monkeypatch):
    import cloudpickle

    scene = load_scene("cornell")
    local = render(scene, method="lightcuts", width=160, height=120, workers=1)
    marker = tmp_path / "died"
    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this file
    try:
        monkeypatch.setattr(cluster, "_tile", functools.partial(_dies_once, cluster._tile, str(marker)))
        remote = render(scene, method="lightcuts", width=160, height=120, executor=two_workers)
    finally:
        cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    assert marker.exists(), "no worker died: the test tested nothing"
    assert_same_render(remote, local)


def _every_worker_dies_once(real, folder: str, deaths: int, geometry, lights, settings, task, *rest):
    """The tile task, but each worker process exits on its first tile until ``deaths`` have:
    with two workers, both die at once and the scene parts scattered to them are lost."""
    first = os.path.join(folder, f"seen-{os.getpid()}")
    if not os.path.exists(first):
        open(first, "w").close()
        for k in range(deaths):
            try:
                os.close(os.open(os.path.join(folder, f"death-{k}"), os.O_CREAT | os.O_EXCL))
            except FileExistsError:
                continue
            os._exit(1)
    return real(geometry, lights, settings, task, *rest)


def test_when_every_worker_dies_the_scene_is_shipped_again_and_the_image_is_the_same(two_workers, tmp_path,
                                                                                    monkeypatch):
    import cloudpickle

    scene = load_scene("cornell")
    local = render(scene, method="lightcuts", width=128, height=64, workers=1)
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    try:
        monkeypatch.setattr(cluster, "_tile", functools.partial(_every_worker_dies_once, cluster._tile,
                                                                str(tmp_path), 2))
        remote = render(scene, method="lightcuts", width=128, height=64, executor=two_workers)
    finally:
        cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    assert sorted(p.name for p in tmp_path.glob("death-*")) == ["death-0", "death-1"]
    assert remote.stats["cluster"]["tiles_resubmitted"] >= 1
    assert_same_render(remote, local)


def test_ctrl_c_cancels_the_render_on_the_cluster_and_stops_its_running_tiles(two_workers, monkeypatch):
    """A real SIGINT, 0.2 s after the first tile came back, of a render of 24 tiles."""
    scene = load_scene("shirley6")
    two_workers.run(lambda: cluster._STOPS.clear())
    real_run = cluster.run

    def interrupted_after_one_tile(*args):
        for k, result in enumerate(real_run(*args)):
            if k == 0:
                threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGINT)).start()
            yield result

    monkeypatch.setattr(cluster, "run", interrupted_after_one_tile)
    with pytest.raises(KeyboardInterrupt):
        render(scene, method="brute", width=192, height=128, executor=two_workers)
        time.sleep(5)  # the render ended before the signal: fail below, not in the next test

    def tile_tasks(dask_scheduler):
        return [str(k) for k in dask_scheduler.tasks if str(k).startswith(cluster.KEY_PREFIX)]

    def busy(dask_worker):
        return len(dask_worker.state.executing)

    deadline = time.monotonic() + 30
    while (two_workers.run_on_scheduler(tile_tasks) or any(two_workers.run(busy).values())) \
            and time.monotonic() < deadline:
        time.sleep(0.1)
    assert two_workers.run_on_scheduler(tile_tasks) == []
    assert not any(two_workers.run(busy).values())
    flags = two_workers.run(lambda: [e.is_set() for e in cluster._STOPS.values()])
    assert any(flags.values()) and all(all(f) for f in flags.values()), flags


def _no_set_up(monkeypatch):
    """A render that gets as far as its set-up (BVH, trees, L_a) fails the test: the
    executor's checks come first."""
    render_module = sys.modules["coherent_lightcuts.render"]  # (the package's `render` is the function)

    def set_up(*args, **kwargs):
        raise AssertionError("the render's set-up ran before the executor was checked")

    monkeypatch.setattr(render_module, "_prepare", set_up)


def test_a_scheduler_without_workers_is_one_clear_error_before_any_work(client, monkeypatch):
    import dask
    import distributed

    _no_set_up(monkeypatch)
    with distributed.LocalCluster(n_workers=0, processes=False, dashboard_address=":0") as empty, \
            distributed.Client(empty, set_as_default=False) as c, \
            dask.config.set({"distributed.comm.timeouts.connect": "1s"}), \
            pytest.raises(RenderError, match=r"^the Dask scheduler at \S+ has no workers after 1 s \(start some "
                                             r"with `dask worker \S+`"):
        render(load_scene("cornell"), method="brute", width=8, height=6, executor=c)


def test_a_closed_client_is_a_value_error_naming_executor_before_any_work(client, monkeypatch):
    import distributed

    _no_set_up(monkeypatch)
    with distributed.LocalCluster(n_workers=1, processes=False, dashboard_address=":0") as local:
        closed = distributed.Client(local, set_as_default=False)
        closed.close()
        with pytest.raises(ValueError, match=r"^executor: the Dask client is closed; pass an open one"):
            render(load_scene("cornell"), method="brute", width=8, height=6, executor=closed)


def _unused_address() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp://127.0.0.1:{s.getsockname()[1]}"


def test_an_unreachable_scheduler_is_one_line_and_exit_status_2(client, tmp_path, capsys):
    import dask

    address = _unused_address()
    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        with pytest.raises(RenderError, match=f"^no Dask scheduler answered at {address} within 1 s"):
            cluster.connect(address)
        capsys.readouterr()
        status = cli.main(["render", "cornell", "--width", "8", "--height", "6", "--scheduler", address,
                           "--out", str(tmp_path / "out.exr"), "--quiet"])
    err = capsys.readouterr().err
    assert status == 2
    assert err.startswith(f"coherent-lightcuts: error: no Dask scheduler answered at {address} within 1 s")
    assert err.count("\n") == 1, err
    assert not (tmp_path / "out.exr").exists()
    assert cli.main(["render", "cornell", "--scheduler", "127.0.0.1", "--out", str(tmp_path / "o.exr")]) == 2
    assert "'127.0.0.1' is not a Dask scheduler address: missing port number" in capsys.readouterr().err


def _within(seconds: float, f, *args):
    """f(*args)'s value or the exception it raised, failing the test if it has not returned
    within ``seconds`` (a hang must fail, not stall the suite; the thread is left behind)."""
    out = []

    def call():
        try:
            out.append(f(*args))
        except BaseException as e:  # noqa: BLE001 - handed to the test
            out.append(e)

    thread = threading.Thread(target=call, daemon=True)
    thread.start()
    thread.join(seconds)
    assert out, f"{getattr(f, '__qualname__', f)} did not return within {seconds} s"
    return out[0]


@pytest.mark.parametrize("reply", [None, b"SSH-2.0-OpenSSH_9.6\r\n" + bytes(range(256)) * 64],
                         ids=["silent", "another-protocol"])
def test_a_server_that_is_not_a_scheduler_is_one_line_within_the_timeout(reply, tmp_path, capsys):
    """A port that accepts and never answers, or answers in another protocol (whose first
    bytes Dask reads as a frame length of exabytes), fails like an unreachable one."""
    pytest.importorskip("distributed")
    import dask

    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        address = f"tcp://127.0.0.1:{server.getsockname()[1]}"
        accepted = []

        def answer():
            while True:
                try:
                    conn, _ = server.accept()
                except OSError:
                    return  # closed at the end of the test
                accepted.append(conn)
                if reply:
                    conn.sendall(reply)

        threading.Thread(target=answer, daemon=True).start()
        try:
            with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
                raised = _within(10, cluster.connect, address)
                status = _within(10, cli.main, ["render", "cornell", "--width", "8", "--height", "6",
                                                "--scheduler", address, "--out", str(tmp_path / "out.exr"),
                                                "--quiet"])
        finally:
            server.close()
            for conn in accepted:
                conn.close()
    assert isinstance(raised, RenderError), repr(raised)
    message = str(raised)
    assert address in message and ("within 1 s" in message or "is not a Dask scheduler" in message), message
    err = capsys.readouterr().err
    assert status == 2 and err.count("\n") == 1 and address in err, err
    assert not (tmp_path / "out.exr").exists()


def test_the_command_line_renders_on_the_cluster(two_workers, tmp_path, capsys):
    from coherent_lightcuts import film

    args = ["render", "cornell", "--method", "lightcuts", "--width", "128", "--height", "48"]
    assert cli.main([*args, "--out", str(tmp_path / "local.exr"), "--workers", "1", "--quiet"]) == 0
    address = two_workers.scheduler.address
    capsys.readouterr()
    assert cli.main([*args, "--out", str(tmp_path / "remote.exr"), "--scheduler", address]) == 0
    done = re.findall(r"\b(\d+)/\1 \[", capsys.readouterr().err)  # the progress bar, over the tiles
    assert done and int(done[-1]) > 1, "no progress bar that reached its end over several tiles"
    assert film.read_exr(tmp_path / "remote.exr").tobytes() == film.read_exr(tmp_path / "local.exr").tobytes()
    assert cli.main([*args, "--out", str(tmp_path / "x.exr"), "--scheduler", address, "--workers", "2",
                     "--quiet"]) == 2
    assert "pass --workers or --scheduler, not both" in capsys.readouterr().err


def test_without_the_distributed_extra_the_error_says_what_to_install(monkeypatch, tmp_path, capsys):
    """Runs whether or not the extra is installed: an import of ``distributed`` that fails."""
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    with pytest.raises(RenderError, match=r'needs Dask\'s distributed: pip install "coherent_lightcuts\[distributed\]"'):
        cluster.connect("tcp://127.0.0.1:8786")
    assert cli.main(["render", "cornell", "--scheduler", "tcp://127.0.0.1:8786",
                     "--out", str(tmp_path / "o.exr")]) == 2
    assert "pip install" in capsys.readouterr().err
    assert not tiles.is_dask_client(object())


def _unaligned(a: np.ndarray) -> np.ndarray:
    """A copy of ``a`` at an odd address, as Dask may hand a worker an array in a network frame."""
    raw = np.zeros(a.nbytes + 1, np.uint8)
    b = np.frombuffer(raw.data, a.dtype, a.size, offset=1).reshape(a.shape)
    b[...] = a
    assert not b.flags.aligned
    return b


def test_arrays_received_unaligned_reach_the_core_aligned():
    import pickle

    from coherent_lightcuts.gather import GatherPoints

    scene = load_scene("cornell")
    vpls, trees = scene.vpls(0), scene.light_trees(0)
    def received(obj):
        """``obj`` pickled as Dask sends it (protocol 5, arrays out of band), its arrays
        unpickled from frames at odd offsets."""
        buffers, odd = [], []
        data = pickle.dumps(obj, protocol=5, buffer_callback=buffers.append)
        for b in buffers:
            frame = bytearray(b.raw().nbytes + 1)
            frame[1:] = b.raw()
            odd.append(memoryview(frame)[1:])
        return pickle.loads(data, buffers=odd)

    assert not received(vpls).intensity.flags.aligned  # what a worker would get without care
    lights = received(cluster._Lights(vpls, trees))
    assert lights.vpls.intensity.flags.aligned and all(t.box_min.flags.aligned for t in lights.trees)
    assert lights.vpls.intensity.tobytes() == vpls.intensity.tobytes()
    scene_points = _some_points(scene)
    points = GatherPoints(*(_unaligned(a) for a in dataclasses.astuple(scene_points)))
    fixed = cluster._aligned({"points": points, "list": [points.position]})
    assert all(a.flags.aligned for a in dataclasses.astuple(fixed["points"])) and fixed["list"][0].flags.aligned
    assert all(np.array_equal(a, b) for a, b in zip(dataclasses.astuple(fixed["points"]),
                                                    dataclasses.astuple(scene_points)))
    same = {"points": scene_points}
    assert cluster._aligned(same) is same  # nothing copied when nothing needs it


def _some_points(scene):
    from coherent_lightcuts.gather import camera_hits

    small = scene.with_resolution(8, 6)
    return camera_hits(small, small.tracer())[0]


def test_a_render_on_threads_imports_no_dask(tmp_path):
    """The extra is imported only when a cluster is asked for (Dask's import costs seconds)."""
    script = ("import sys; from coherent_lightcuts import cli; "
              f"assert cli.main(['render', 'cornell', '--width', '16', '--height', '12', '--quiet', "
              f"'--out', {str(tmp_path / 'o.exr')!r}]) == 0; "
              "print(sorted(m for m in ('dask', 'distributed') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "[]", out


def test_a_worker_running_other_code_is_refused_by_name(two_workers, monkeypatch):
    """Before the first tile; and by the tile itself (a worker that joined after the check)."""
    scene = load_scene("cornell")
    monkeypatch.setattr(cluster, "_FINGERPRINT", "0.0.0 (not-this-one)")
    with pytest.raises(RenderError, match=r"^Dask worker tcp://\S+ \(and 1 more\) does not run this process's "
                                          r"coherent_lightcuts 0.0.0 \(not-this-one\): it has \d\S* \(\w+; numpy "):
        render(scene, method="brute", width=8, height=6, executor=two_workers)
    monkeypatch.setattr(cluster, "_check_workers", lambda client: None)
    with pytest.raises(RenderError, match=r"^tile 0 \(pixels .*\) failed on the Dask cluster: RuntimeError: this "
                                          r"worker runs coherent_lightcuts \d\S* \(\w+; numpy .*\), the client "
                                          r"0.0.0 \(not-this-one\): install the same wheel on every machine$"):
        render(scene, method="brute", width=8, height=6, executor=two_workers)
