"""The statistics of the cut methods (DESIGN.md §7) against counts made from the final cuts.

What the cuts themselves fix (``tests/oracle.py`` reads them from the engines):

* Lightcuts bounds every non-leaf cluster once when it joins a cut: ``bound_evals`` is
  Σ_p (refinements + non-leaf clusters left), refinements = cut size − trees.
* Both methods trace one shadow ray for each cluster ever on a point's cut (the roots and
  the children of every refinement) whose estimate can be non-zero, except a child that
  shares its parent's representative: ``shadow_rays`` is that count, exactly.
* Coherent Lightcuts bounds at least once, in some block or per point, every cluster that
  a point of an initial block refined or kept: ``bound_evals`` ≥ Σ over initial blocks of
  the most such clusters of one of its points, plus 216 cells a cubemap (built only when
  asked, ``cubemaps=True``: at least one a glossy block).
* Memory holds at least the clusters left on the cuts (36-byte entries) and, for a block,
  its points' estimates and running sums; times are positive and within the render's.
"""

from __future__ import annotations

import numpy as np
import pytest

from coherent_lightcuts import load_scene, render
from oracle import Pipeline, check_cuts, final_cuts, refined_sets, shadow_rays_per_point, tree_arrays

SCENE = """
[camera]
position = [0.5, -3, 2]
look_at = [0, 0, 0.3]
up = [0, 0, 1]
fov_deg = 45
width = 32
height = 24
[materials.white]
diffuse = 0.7
[materials.gloss]
diffuse = 0.2
specular = 0.5
exponent = 30
[[meshes]]
shape = "quad"
corners = [[-3, -3, 0], [3, -3, 0], [3, 3, 0], [-3, 3, 0]]
material = "white"
[[meshes]]
shape = "box"
min = [-0.5, -0.5, 0]
max = [0.4, 0.3, 0.7]
material = "gloss"
[[lights]]
type = "area"
shape = "quad"
corners = [[-1, -0.5, 2], [-1, 0.5, 2], [0, 0.5, 2], [0, -0.5, 2]]
radiance = 3
vpls = 300
[[lights]]
type = "point"
position = [1.5, -1, 0.6]
intensity = 0.4
"""

CUT_ENTRY_BYTES = 36  # float key, int32 tree and node, Vec3 estimate and bound (cut.hpp)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    path = tmp_path_factory.mktemp("statistics") / "scene.toml"
    path.write_text(SCENE)
    return load_scene(path)


@pytest.fixture(scope="module")
def pipe(scene):
    return Pipeline.of(scene)


def _common(result, cuts, pipe) -> None:
    """What both methods share: render()'s counters are the engine's (one 32×24 tile), shadow
    rays are the count from the cuts, times are plausible."""
    s = result.stats
    assert s["workers"] == 1 and s["gather_points"] == len(pipe.points)
    assert result.image.tobytes() == pipe.image(cuts.radiance).tobytes()
    assert s["shadow_rays"] == cuts.counters["shadow_rays"] == int(shadow_rays_per_point(pipe, cuts).sum())
    assert s["bound_evals"] == cuts.counters["bound_evals"]
    assert s["cut_size_mean"] == pytest.approx(np.mean([len(a) + len(b) for a, b in final_cuts(pipe, cuts)]))
    assert 0 < s["time_error_s"] and 0 < s["time_estimate_s"] and 0 < s["time_trace_s"]
    assert s["time_error_s"] + s["time_estimate_s"] + s["time_rest_s"] <= 1.05 * s["time_total_s"] + 1e-3
    remaining = len(cuts.counters["remaining"]["point"])
    assert s["tile_memory_bytes_max"] >= CUT_ENTRY_BYTES * remaining + 24 * len(pipe.points)
    assert s["tile_memory_bytes_max"] < 1e8  # a 768-point tile: not gigabytes


def test_lightcuts_statistics_are_the_counts_of_its_cuts(scene, pipe):
    result = render(scene, "lightcuts", workers=1)
    cuts = pipe.lightcuts()
    check_cuts(pipe, cuts)
    _common(result, cuts, pipe)
    refinements = int(np.sum(cuts.per_point["cut_size"] - len(pipe.trees)))
    assert result.stats["bound_evals"] == refinements + len(cuts.counters["remaining"]["point"])
    assert refinements > 10 * len(pipe.points)  # the cuts did refine


#: Point lights in pairs just above and below the floor, far from the box: a pair's cluster
#: merges first, and below the floor its light reaches no floor point (M = 0 behind it).
UNSEEN = SCENE + "".join(f"""
[[lights]]
type = "point"
position = [{x}, {y}, {z}]
intensity = 0.3
""" for x, y in ((-1.5, 1.2), (1.2, 1.5), (-1.8, -1.0)) for z in (0.3, -0.3))


@pytest.mark.parametrize("method", ["lightcuts", "coherent"])
def test_no_shadow_ray_is_traced_for_a_child_whose_estimate_is_zero(tmp_path, method):
    """Refining a pair's cluster leaves, at most floor points, a child below the floor whose
    M·G·I is 0: it needs no shadow ray, and ``shadow_rays`` is still the count from the cuts,
    exactly (SCENE has no such child: every light reaches every point it could refine for)."""
    path = tmp_path / "scene.toml"
    path.write_text(UNSEEN)
    scene = load_scene(path)
    pipe = Pipeline.of(scene)
    if method == "lightcuts":
        result, cuts = render(scene, method, workers=1), pipe.lightcuts()
    else:
        result, cuts = render(scene, method, block=8, min_block=4, workers=1), pipe.coherent(8, min_block=4)
    assert result.image.tobytes() == pipe.image(cuts.radiance).tobytes()
    assert result.stats["shadow_rays"] == int(shadow_rays_per_point(pipe, cuts).sum())
    # The teeth: refined clusters whose other child (not sharing the representative) is unseen.
    arrays, refined = tree_arrays(pipe), refined_sets(pipe, cuts)
    point, node = np.nonzero(refined)
    left, right = arrays["left"][node], arrays["right"][node]
    other = np.where(arrays["rep"][left] == arrays["rep"][node], right, left)
    unseen = (pipe.mg[point, arrays["rep"][other]] * arrays["intensity"][other]).max(axis=1) <= 0
    assert unseen.sum() > len(pipe.points)


@pytest.mark.parametrize("block, min_block", [(4, 2), (8, 4), (16, 4)])  # (4, 4): blocks that never split
def test_coherent_statistics_are_bounded_by_the_counts_of_its_cuts(scene, pipe, block, min_block):
    result = render(scene, "coherent", block=block, min_block=min_block, workers=1)
    cuts = pipe.coherent(block, min_block=min_block)
    check_cuts(pipe, cuts)
    _common(result, cuts, pipe)
    s, c = result.stats, cuts.counters
    assert c["blocks_refined"] > 0 and s["blocks_split"] == c["blocks_split"] > 0  # the block engine ran
    least, glossy_blocks, largest = _block_counts(pipe, cuts, block)
    assert glossy_blocks > 0 and s["cubemaps_built"] == 0  # render() builds no cubemap
    assert s["bound_evals"] >= least
    # A block holds, per point, at least its index, its running sum L and one estimate per tree.
    assert s["block_memory_bytes"] >= largest * (4 + 24 + 12 * len(pipe.trees))
    assert s["block_memory_bytes"] < 1e8
    # With the paper's cubemaps: one per glossy block at least, each counting its 216 cells.
    on = pipe.coherent(block, cubemaps=True, min_block=min_block)
    check_cuts(pipe, on)
    least, glossy_blocks, _ = _block_counts(pipe, on, block)
    built = on.counters["cubemaps_built"]
    assert built >= glossy_blocks and on.counters["bound_evals"] >= least + 216 * built


def _block_counts(pipe, cuts, block):
    """The least bound evaluations of the cuts (per initial block of >= 10 points, the most
    clusters one of its points kept or refined; per point of a smaller block, its own), the
    number of initial blocks with a glossy point, and the most points of an initial block."""
    c = cuts.counters
    x, y = pipe.pixel_xy()
    square = (y // block) * 1000 + x // block
    ids, members = np.unique(square, return_inverse=True)
    counts = np.bincount(members)
    engine = counts[members] >= 10
    kept = cuts.per_point["cut_size"] - len(pipe.trees) + np.bincount(c["remaining"]["point"], minlength=len(x))
    least = sum(kept[members == b].max() for b in range(len(ids)) if counts[b] >= 10)
    least += kept[~engine].sum()  # points of small blocks run Lightcuts alone
    glossy = pipe.materials["specular"].max(axis=1)[pipe.points.material] > 0
    return least, len(np.unique(members[engine & glossy])), counts[counts >= 10].max()



def test_a_benchmarks_fresh_scene_leaves_each_render_its_own_bvh(tmp_path):
    """benchmarks/floor.py's fresh(): VPLs generated outside the timings, nothing else. Indirect
    VPLs are traced through the scene's tracer; had fresh() kept it, the renders of such a
    scene (cornell, conference-diffuse-gi in Table I) would skip the BVH the others pay for."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "floor_benchmark", Path(__file__).resolve().parents[1] / "benchmarks" / "floor.py")
    floor = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(floor)
    path = tmp_path / "scene.toml"
    path.write_text(SCENE + "\n[render]\nindirect_vpls = 40\n")
    scene = floor.fresh(str(path), 16, 12)
    assert scene.vpls().counts()["indirect"] > 0
    assert render(scene, "lightcuts", workers=1).stats["reused"]["tracer"] is False

def test_a_first_render_with_indirect_vpls_builds_and_times_the_tracer(tmp_path):
    """Indirect VPLs are traced through the scene's tracer: generated first, they built it, and
    the first render said it was reused, its build in neither time_tracer_build_s nor
    time_total_s (review 18b)."""
    path = tmp_path / "scene.toml"
    path.write_text(SCENE + "\n[render]\nindirect_vpls = 40\n")
    scene = load_scene(path)
    first = render(scene, "lightcuts", workers=1).stats
    assert first["reused"]["tracer"] is False and scene.vpls().counts()["indirect"] > 0
    assert 0 < first["time_tracer_build_s"] < first["time_total_s"]
    assert render(scene, "lightcuts", workers=1).stats["reused"]["tracer"] is True


def test_reused_says_what_came_from_the_scenes_earlier_renders(tmp_path):
    """stats["reused"]: nothing on a scene's first render, everything on the same render
    again; another resolution keeps the tracer and trees but traces its own camera rays
    and pre-pass; a given L_a skips the pre-pass (no entry)."""
    path = tmp_path / "scene.toml"
    path.write_text(SCENE)
    fresh = load_scene(path)
    first = render(fresh, "lightcuts", workers=1).stats["reused"]
    assert first == {"tracer": False, "gather_points": False, "trees": False, "adaptation_luminance": False}
    again = render(fresh, "lightcuts", workers=1)
    assert again.stats["reused"] == dict.fromkeys(first, True)
    assert again.stats["time_tracer_build_s"] < 0.01
    other = render(fresh, "coherent", width=16, height=12, workers=1).stats["reused"]
    assert other == {"tracer": True, "gather_points": False, "trees": True, "adaptation_luminance": False}
    seeded = render(fresh, "lightcuts", seed=7, workers=1, adaptation_luminance=0.5).stats["reused"]
    assert seeded == {"tracer": True, "gather_points": True, "trees": False}
