"""One entry point for the three methods: scene -> VPLs -> gather points -> tiles -> image.

Tiles of pixels bound memory; they run on threads of this process by default, sharing one
tracer, one set of light trees and the VPL and material arrays (``tiles``), or on any
``concurrent.futures.Executor`` or Dask ``Client`` given (``cluster``). What a render derives from its scene (tracer, VPLs,
light trees, gather points, adaptation luminance) is kept on the scene for its next render.
"""

from __future__ import annotations

import contextlib
import os
import reprlib
import time
import uuid
from concurrent.futures import Executor
from dataclasses import replace

import numpy as np

from . import color, tiles, tolerances
from .coherence import coherence_statistics, optimal_shares
from .cuts import CutSettings, floor_fraction as cuts_floor_fraction
from .gather import GatherPoints, camera_hits
from .result import RenderResult
from .scene import METHODS, RenderSettings, Scene, check_render_settings
from .visibility import Tracer
from .vpl import VPLSet


def material_arrays(scene: Scene) -> dict[str, np.ndarray]:
    """The material table in the core's layout: diffuse, specular (m, 3), exponent (m,)."""
    return {
        "diffuse": np.ascontiguousarray([m.diffuse for m in scene.materials], dtype=np.float32),
        "specular": np.ascontiguousarray([m.specular for m in scene.materials], dtype=np.float32),
        "exponent": np.ascontiguousarray([m.exponent for m in scene.materials], dtype=np.float32),
    }


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


# ----------------------------------------------------------------------------- entry point
def render(scene: Scene, method: str | None = None, *, error: float | None = None,
           max_cut: int | None = None, block: int | None = None, min_block: int | None = None,
           seed: int | None = None, width: int | None = None, height: int | None = None, workers: int | None = None,
           executor: Executor | None = None, floor_fraction: float | None = None,
           adaptation_luminance: float | None = None, optimal: bool = False,
           progress: bool = False, verify: int = 0, min_distance: float | None = None) -> RenderResult:
    """Render ``scene`` with ``method`` (``brute``, ``lightcuts`` or ``coherent``).

    Unset settings come from the scene's ``[render]`` table. ``width``, ``height``: the image
    in pixels (default: the camera's; one alone keeps its aspect ratio). ``seed``: of the VPLs
    and light trees, so that the same scene, settings and seed give the same image bit for
    bit. ``progress``: progress bars over the set-up and the tiles (tqdm, on stderr).

    The threshold of a point of estimate L is ``error·Y(L) + floor_fraction·L_a`` (``error``
    a fraction: 0.02 = 2%; default floor_fraction = error/10),
    with L_a the adaptation luminance (default: the log-average luminance of a sparse
    stochastic pre-pass). Tiles run on ``workers`` threads of this process (default: every
    core; 1 renders in the calling thread), or on ``executor``, any
    ``concurrent.futures.Executor`` or a ``dask.distributed.Client`` (``cluster.py``; not
    both). ``optimal`` adds Table II's optimal shares and the Fig. 1 map: for Lightcuts from
    its own cuts, for Coherent Lightcuts from an extra Lightcuts render with the same
    settings. ``verify`` = N > 0 adds ``stats["verify"]``, the measured error at N pixels
    recomputed by brute force (``verify.py``; not in the times). ``min_distance`` (metres,
    default the scene's): the VPL singularity clamp, the same in every method and bound (a
    VPL nearer a point than this lights it as from this far). ``block`` and ``min_block``
    (pixels): Coherent Lightcuts' initial block side and the narrowest block a split makes;
    a narrower one's points go to per-pixel Lightcuts (``RenderSettings``).
    """
    if not isinstance(scene, Scene):
        raise TypeError(f"scene must be a Scene (from load_scene), got {type(scene).__name__} {reprlib.repr(scene)}")
    for name, flag in (("optimal", optimal), ("progress", progress)):
        if not (flag is None or isinstance(flag, (bool, np.bool_))):  # "no" would be true
            raise TypeError(f"{name} must be True or False (None: False), got {flag!r}")
    optimal, progress = bool(optimal), bool(progress)
    method = method or scene.render.method
    _check_arguments(method, executor, error=error, max_cut=max_cut, block=block, min_block=min_block, seed=seed,
                     width=width, height=height, workers=workers, floor_fraction=floor_fraction,
                     adaptation_luminance=adaptation_luminance, verify=verify, min_distance=min_distance)
    settings = _resolve(scene.render, method=method, error=error, max_cut=max_cut, block=block,
                        min_block=min_block, seed=seed,
                        min_distance=None if min_distance is None else float(min_distance))
    # The keywords passed the check above: what fails here came from the scene's [render].
    check_render_settings(**{name: value for name, value in vars(settings).items() if name != "method"})
    scene = scene.with_resolution(width, height)
    scene.camera.check()
    # The tracer first: indirect VPLs are traced through it, and its build is the render's
    # (the VPLs' generation is not: as loading, it is outside the times).
    reused, extra = {}, {}
    with _setup_bar(progress, f"{method} {scene.name}") as step:
        step("BVH")
        t_tracer = time.perf_counter()
        tracer, reused["tracer"] = scene._tracer()
        extra["time_tracer_build_s"] = tracer_s = time.perf_counter() - t_tracer
        step("VPLs")
        vpls = scene.vpls(seed=settings.seed)
        step("camera rays, light trees, L_a")
        t_start = time.perf_counter()
        shared, points, direct = _prepare(scene, tracer, settings, vpls, floor_fraction, adaptation_luminance,
                                          reused, extra, regions=optimal and method == "lightcuts")
    radiance, per_point, counters = _run_tiles(shared, scene, points, workers or default_workers(), executor,
                                               progress)
    image = _image(scene.camera, direct, points, radiance)
    total = tracer_s + time.perf_counter() - t_start
    extra.update(_method_statistics(shared, per_point, counters))
    stats = _statistics(method, scene, vpls, points, per_point, counters, total, settings.max_cut)
    stats.update(seed=settings.seed, reused=reused, min_distance=settings.min_distance, **extra)
    if verify:
        stats["verify"] = _verify(shared, points, radiance, settings, extra, pixels=verify)
    result = RenderResult(image, stats, _maps(scene.camera, points, per_point))
    if optimal and method == "coherent":
        _add_lightcuts_optimum(result, scene, settings, workers=workers, executor=executor,
                               floor_fraction=floor_fraction, progress=progress)
    return result


@contextlib.contextmanager
def _setup_bar(progress: bool, name: str):
    """With ``progress``, a bar over the set-up's steps (seconds on large scenes before the
    tiles' bar starts): ``step(what)`` enters the next one."""
    from tqdm.auto import tqdm

    with tqdm(total=3, desc=f"{name}: set-up", unit="step", disable=not progress, leave=False) as bar:
        started = False

        def step(what: str) -> None:
            nonlocal started
            if started:  # the step before is done
                bar.update()
            started = True
            bar.set_postfix_str(what)

        yield step
        bar.update()


def _check_arguments(method: str, executor, **settings) -> None:
    """Bad arguments as a ValueError naming the argument, before any work."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    check_render_settings(**settings)
    if settings["verify"] and method == "brute":
        raise ValueError("verify: brute force is the reference itself; verify a lightcuts or coherent render")
    _check_executor(executor, settings["workers"])


def _resolve(defaults: RenderSettings, **given) -> RenderSettings:
    """The render's settings: those ``given`` (not None), else the scene's ``[render]`` table."""
    return replace(defaults, **{name: value for name, value in given.items() if value is not None})


def _prepare(scene: Scene, tracer: Tracer, settings: RenderSettings, vpls: VPLSet, floor_fraction: float | None,
             adaptation_luminance: float | None, reused: dict, extra: dict, regions: bool):
    """What every tile reads (``tiles.SharedRender``), the gather points and what pixels see
    directly; what came from the scene's earlier renders joins ``reused``, and the set-up's
    statistics ``extra``."""
    points, direct = _camera_hits(scene, tracer, reused)
    materials = material_arrays(scene)
    trees, cut = [], None
    if settings.method != "brute":
        trees, cut = _prepare_cuts(scene, settings, points, materials, vpls, tracer, floor_fraction,
                                   adaptation_luminance, extra, reused)
    if settings.method == "coherent":
        extra["block"] = settings.block
        extra["min_block"] = settings.min_block
    shared = tiles.SharedRender(settings.method, materials, vpls, trees, cut, scene.ray_offset, scene.camera.width,
                                settings.block, regions=regions, vertices=tracer.vertices, faces=tracer.faces,
                                token=scene._derived.get("geometry_token", None, _token)[0], tracer=tracer,
                                min_distance=settings.min_distance, min_block=settings.min_block)
    return shared, points, direct


def _camera_hits(scene: Scene, tracer: Tracer, reused: dict) -> tuple[GatherPoints, np.ndarray]:
    """The camera's gather points and directly seen radiance (kept on the scene for its next
    render)."""
    (points, direct), reused["gather_points"] = scene._derived.get("camera_hits", _camera_key(scene.camera),
                                                                   lambda: camera_hits(scene, tracer), keep=2)
    return points, direct


def _image(cam, direct: np.ndarray, points: GatherPoints, radiance: np.ndarray) -> np.ndarray:
    """(h, w, 3) float32: what pixels see directly plus the VPLs' radiance, summed in float64."""
    image = direct.astype(np.float64)
    image[points.pixel] += radiance
    return image.reshape(cam.height, cam.width, 3).astype(np.float32)


def _method_statistics(shared: tiles.SharedRender, per_point: dict, counters: dict) -> dict:
    """Coherent Lightcuts' block figures (Table II, detected); Table II's optimal shares of a
    Lightcuts render that tracked its cuts' regions."""
    out = {}
    if shared.method == "coherent":
        out.update(coherence_statistics(per_point, counters))
    if shared.regions:
        out["table2_optimal"] = optimal_shares(per_point)
    return out


def _verify(shared: tiles.SharedRender, points: GatherPoints, radiance: np.ndarray, settings: RenderSettings,
            extra: dict, pixels: int) -> dict:
    """``stats["verify"]``: the render's error measured at ``pixels`` gather points."""
    from .verify import verification_report  # scipy.stats: imported only when asked for

    return verification_report(points, radiance, shared.materials, shared.vpls, shared.tracer, shared.ray_offset,
                               shared.width, pixels=pixels, error=settings.error,
                               floor_fraction=extra["floor_fraction"], adaptation_luminance=extra["adaptation_luminance"],
                               seed=settings.seed, min_distance=settings.min_distance)


def _add_lightcuts_optimum(result: RenderResult, scene: Scene, settings: RenderSettings, **options) -> None:
    """Table II's optimal shares and the Fig. 1 map of a Coherent render, from a Lightcuts
    render of the same scene and settings (its L_a too)."""
    stats = result.stats
    lc = render(scene, "lightcuts", error=settings.error, max_cut=settings.max_cut, seed=settings.seed,
                adaptation_luminance=stats["adaptation_luminance"], optimal=True,
                min_distance=settings.min_distance, **options)
    stats["table2_optimal"] = lc.stats["table2_optimal"]
    stats["lightcuts_cut_size_mean"] = lc.stats["cut_size_mean"]
    stats["lightcuts_time_total_s"] = lc.stats["time_total_s"]
    result.maps["fig1_regions"] = lc.maps["fig1_regions"]


def _token() -> str:
    """Names a scene's geometry: a process given tiles of its renders builds one tracer for all."""
    return uuid.uuid4().hex


def _camera_key(cam) -> tuple:
    return (cam.position.tobytes(), cam.look_at.tobytes(), cam.up.tobytes(), cam.fov_deg, cam.width, cam.height)


def _check_executor(executor, workers) -> None:
    if executor is None:
        return
    if isinstance(executor, str):
        raise ValueError(f"executor must be a concurrent.futures.Executor or a Dask Client, got the string "
                         f"{executor!r}: for a scheduler's address, pass cluster.connect({executor!r})")
    if not callable(getattr(executor, "submit", None)):
        raise ValueError(f"executor must be a concurrent.futures.Executor (with submit), got {type(executor).__name__}")
    if workers is not None:
        raise ValueError("pass workers or executor, not both: the executor decides how many workers run tiles")
    if tiles.is_dask_client(executor):
        from . import cluster

        cluster.check_client(executor)


def _prepare_cuts(scene: Scene, settings: RenderSettings, points, materials, vpls, tracer, floor_fraction,
                  adaptation_luminance, extra: dict, reused: dict):
    """Light trees and the cut settings (the threshold's floor f·L_a) of the cut methods;
    their statistics go into ``extra``, and what came from the scene's cache into ``reused``."""
    seed, error, min_distance = settings.seed, settings.error, settings.min_distance
    t0 = time.perf_counter()
    trees, reused["trees"] = scene._light_trees(seed)
    extra["time_tree_build_s"] = time.perf_counter() - t0
    if adaptation_luminance is None:
        key = (_camera_key(scene.camera), scene._vpl_key(seed, None), min_distance,
               *(a.tobytes() for a in materials.values()))
        adaptation_luminance, reused["adaptation_luminance"] = scene._derived.get(
            "adaptation_luminance", key,
            lambda: estimate_adaptation_luminance(points, materials, vpls, tracer, scene.ray_offset, seed,
                                                  min_distance=min_distance), keep=8)
    f = cuts_floor_fraction(error, floor_fraction)
    if not f * adaptation_luminance <= tolerances.FLOAT32_MAX:  # each is within range, not so their product
        raise ValueError(f"the threshold's floor floor_fraction × adaptation_luminance = {f:g} × "
                         f"{adaptation_luminance:g} exceeds float32's range, which the core computes in")
    cut = CutSettings(error=error, floor=f * adaptation_luminance, max_cut=settings.max_cut,
                      ray_offset=scene.ray_offset, min_distance=min_distance)
    extra.update(error=error, max_cut=settings.max_cut, floor_fraction=f, adaptation_luminance=adaptation_luminance)
    return trees, cut


def _statistics(method, scene, vpls, points, per_point, counters, total, max_cut) -> dict:
    """The statistics (README: Statistics). Times: total is wall-clock; the split estimate / error /
    rest is of the core-seconds spent (summed over the threads or workers that ran tiles)."""
    cut_size = per_point.get("cut_size", np.zeros(0))
    busy = counters["time_tile_s"] + (total - counters["time_tiles_wall_s"])
    return {
        "method": method,
        "width": scene.camera.width,
        "height": scene.camera.height,
        "vpls": vpls.counts(),
        "polygons": scene.polygons,
        "gather_points": len(points),
        "time_total_s": total,
        "time_estimate_s": counters["time_estimate_s"],
        "time_error_s": counters["time_error_s"],
        "time_rest_s": max(0.0, busy - counters["time_estimate_s"] - counters["time_error_s"]),
        "time_trace_s": counters["time_trace_s"],
        # Before and after the tiles: embree scene, camera rays, light trees, L_a pre-pass, image.
        "time_setup_s": max(0.0, total - counters["time_tiles_wall_s"]),
        "cut_size_mean": float(cut_size.mean()) if len(cut_size) else 0.0,
        "shadow_rays": counters["shadow_rays"],
        "shadow_rays_per_s_per_core": counters["shadow_rays"] / max(counters["time_trace_s"], 1e-12),
        "bound_evals": counters["bound_evals"],
        "max_cut_pixels": _capped(cut_size, per_point, max_cut) if method != "brute" else 0,
        "tile_memory_bytes_max": counters["memory_bytes"],
        "tile_side": counters["tile_side"],
        "task_side": counters["task_side"],
        "workers": counters["workers"],
        "executor": counters["executor"],
        **({"cluster": counters["cluster"]} if "cluster" in counters else {}),
    }


def _capped(cut: np.ndarray, per_point: dict, max_cut: int) -> int:
    """Pixels whose refinement the max_cut cap stopped with a cluster's error bound still above
    their threshold (a cut of max_cut clusters that meets the criterion, every VPL alone say,
    was not stopped by the cap). ``cut``: the points' cut sizes."""
    if not len(cut):
        return 0
    return int(np.sum((cut >= max_cut) & (per_point["largest_error"] > per_point["threshold"])))


def _maps(cam, points: GatherPoints, per_point: dict) -> dict:
    """(h, w) maps of the per-point arrays; pixels without a gather point hold 0."""
    maps = {}
    for name, values in per_point.items():
        full = np.zeros((cam.width * cam.height, *values.shape[1:]), values.dtype)
        full[points.pixel] = values
        maps[name] = full.reshape(cam.height, cam.width, *values.shape[1:])
    return maps


def estimate_adaptation_luminance(points: GatherPoints, materials: dict, vpls: VPLSet, tracer: Tracer,
                                  ray_offset: float, seed: int, stride: int = 64, samples: int = 256,
                                  min_distance: float = 0.0, max_points: int = 2048) -> float:
    """Log-average luminance of a sparse, unbiased pre-pass (the image's L_a).

    One gather point in ``stride``, at most ``max_points``, drawn at random over the whole
    image (a regular stride in raster order would see one column when the width divides
    it), sums ``samples`` VPLs drawn uniformly, scaled by N/samples; points whose estimate
    is 0 are left out of the log-average. Seeded: the same scene and seed give the same L_a.

    The cap keeps the pre-pass from growing with the image: 4,800 points at 640x480 cost
    ~3% of a Coherent render (0.05-0.12 s; 0.03-0.05 s at 2,048), for an L_a whose spread
    over seeds is 1-3%, against 2% at 2,048 points (conference-diffuse and cornell-direct,
    8 seeds; 1,200 points, 320x240's: 4%).
    """
    from .reference import brute_force

    if len(points) == 0:
        return 0.0
    rng = np.random.default_rng([seed, 0x1A])
    count = max(1, min(len(points), -(-len(points) // stride), max_points))
    sparse = points.subset(np.sort(rng.choice(len(points), size=count, replace=False)))
    k = min(samples, len(vpls))
    pick = np.sort(rng.choice(len(vpls), size=k, replace=False))
    subset = VPLSet(vpls.kind[pick], vpls.position[pick], vpls.normal[pick],
                    np.ascontiguousarray(vpls.intensity[pick] * np.float32(len(vpls) / k)))
    radiance, _ = brute_force(sparse, materials, subset, tracer, ray_offset, min_distance)
    y = color.luminance(radiance)
    lit = y[y > 0]
    return float(np.exp(np.mean(np.log(lit)))) if lit.size else 0.0


def _run_tiles(shared: tiles.SharedRender, scene: Scene, points: GatherPoints, workers: int,
               executor: Executor | None, progress: bool):
    """Every tile's results, gathered into per-point arrays and summed counters."""
    from tqdm.auto import tqdm

    if executor is not None:  # how many tasks run at once
        workers = tiles.executor_workers(executor, workers)
    side = tiles.tile_side(shared.method, shared.block, executor, scene.camera.width, scene.camera.height, workers)
    planned = tiles.plan(points, scene.camera.width, scene.camera.height, side)
    radiance = np.zeros((len(points), 3))
    per_point: dict = {}
    counters = {"shadow_rays": 0, "bound_evals": 0, "time_estimate_s": 0.0, "time_error_s": 0.0,
                "time_trace_s": 0.0, "time_tile_s": 0.0, "memory_bytes": 0, "cubemaps_built": 0,
                "blocks_split": 0, "block_memory_bytes": 0}
    workers = min(workers, len(planned))
    t0 = time.perf_counter()
    report: dict = {}  # what a cluster's dispatch adds: workers used, data shipped
    with tqdm(total=len(planned), desc=f"{shared.method} {scene.name}", unit="tile", disable=not progress) as bar:
        for k, value, arrays, stats in tiles.run(shared, planned, points, workers, executor, report):
            index = planned[k].gather
            radiance[index] = value
            tiles.scatter(per_point, arrays, index, len(points))
            tiles.add_counters(counters, stats)
            bar.update()
    counters["time_tiles_wall_s"] = time.perf_counter() - t0
    counters["workers"] = workers
    counters["executor"] = "threads" if executor is None else type(executor).__name__
    counters["tile_side"] = tiles.tile_side(shared.method, shared.block)
    counters["task_side"] = side
    counters.update(report)
    return radiance, per_point, counters
