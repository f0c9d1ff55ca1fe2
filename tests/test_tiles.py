"""Tile dispatch (tiles.py): the tiles cover the image once, only the tiles in flight hold
copies of their gather points, and the shared part of a render pickles without its tracer."""

from __future__ import annotations

import pickle
import threading

import numpy as np
import pytest

from coherent_lightcuts import load_scene, render, tiles
from coherent_lightcuts.gather import camera_hits


def test_the_plan_covers_every_gather_point_once_in_whole_squares():
    scene = load_scene("cornell-direct").with_resolution(150, 70)
    points, _ = camera_hits(scene, scene.tracer())
    planned = tiles.plan(points, 150, 70, 32)
    gathered = np.concatenate([t.gather for t in planned])
    assert np.array_equal(np.sort(gathered), np.arange(len(points)))
    row, col = np.divmod(points.pixel, 150)
    for t in planned:
        assert t.x[0] % 32 == 0 and t.y[0] % 32 == 0
        assert t.x[1] == min(t.x[0] + 31, 149) and t.y[1] == min(t.y[0] + 31, 69)
        assert np.all((col[t.gather] >= t.x[0]) & (col[t.gather] <= t.x[1]))
        assert np.all((row[t.gather] >= t.y[0]) & (row[t.gather] <= t.y[1]))
    assert [t.index for t in planned] == list(range(len(planned)))


def test_at_most_in_flight_tasks_per_worker_exist_at_once(monkeypatch):
    lock, alive, peak = threading.Lock(), [0], [0]
    real_task, real_render = tiles.Tile.task, tiles.render_tile

    def task(self, points):
        with lock:
            alive[0] += 1
            peak[0] = max(peak[0], alive[0])
        return real_task(self, points)

    def render_tile(shared, t):
        try:
            return real_render(shared, t)
        finally:
            with lock:
                alive[0] -= 1

    monkeypatch.setattr(tiles.Tile, "task", task)
    monkeypatch.setattr(tiles, "render_tile", render_tile)
    result = render(load_scene("cornell-direct"), method="brute", width=256, height=128, workers=2)  # 32 tiles
    assert result.stats["workers"] == 2
    assert alive[0] == 0 and 2 <= peak[0] <= tiles.IN_FLIGHT * 2, peak


def test_the_shared_render_pickles_without_tracer_or_stop_flag():
    scene = load_scene("cornell-direct")
    render(scene, method="lightcuts", width=8, height=6, workers=1)
    shared = tiles.SharedRender("lightcuts", {}, scene.vpls(), scene.light_trees(), None, 0.0, 8, 16, False,
                                scene.tracer().vertices, scene.tracer().faces, token="t" * 32, tracer=scene.tracer())
    shared.stop.set()
    copy = pickle.loads(pickle.dumps(shared))
    assert copy.tracer is None and not copy.stop.is_set()
    assert copy.token == shared.token and np.array_equal(copy.vertices, shared.vertices)
    assert len(pickle.dumps(shared)) < shared.vertices.nbytes + shared.faces.nbytes + 10**6
    first = copy.get_tracer()
    assert pickle.loads(pickle.dumps(shared)).get_tracer() is first  # one tracer per token and process
    with pytest.raises(Exception):
        pickle.dumps(shared.tracer)  # the tracer itself cannot travel: it wraps embree objects


def test_an_executors_tasks_are_twice_as_large_where_every_worker_still_gets_enough_of_them():
    """TASK_TILE, or twice it where the image makes TASKS_PER_WORKER tasks a worker of those;
    threads' tiles and brute force's tasks keep their sides; Coherent's stay whole blocks."""
    pool = object()
    per = tiles.TASKS_PER_WORKER
    assert tiles.tile_side("lightcuts", 16, pool, 640, 480, workers=20 // per) == 128  # 5 x 4 tasks of 128
    assert tiles.tile_side("lightcuts", 16, pool, 640, 480, workers=20 // per + 1) == 64
    assert tiles.tile_side("coherent", 16, pool, 128, 64, workers=1) == 64
    assert tiles.tile_side("coherent", 48, pool, 4096, 4096, workers=1) == 144  # 128 in whole blocks
    assert tiles.tile_side("brute", 16, pool, 4096, 4096, workers=1) == tiles.TASK_TILE["brute"]
    assert tiles.tile_side("lightcuts", 16, None, 4096, 4096, workers=1) == tiles.TILE["lightcuts"]


def test_a_process_pools_larger_tasks_render_the_threads_image():
    """A task of 128x128 pixels (a one-process pool, an image of 8 such squares) renders the
    threads' 32x32 tiles: the same image, maps and largest tile."""
    from concurrent.futures import ProcessPoolExecutor

    scene = load_scene("cornell-direct")
    threads = render(scene, method="lightcuts", width=512, height=256, workers=2)
    with ProcessPoolExecutor(1) as pool:
        processes = render(scene, method="lightcuts", width=512, height=256, executor=pool)
    assert (processes.stats["task_side"], processes.stats["tile_side"]) == (128, 32)
    assert processes.stats["tile_memory_bytes_max"] == threads.stats["tile_memory_bytes_max"]
    assert processes.image.tobytes() == threads.image.tobytes()
    for name in threads.maps:
        assert processes.maps[name].tobytes() == threads.maps[name].tobytes(), name
