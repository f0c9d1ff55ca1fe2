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
