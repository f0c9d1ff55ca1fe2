"""Coherence of the cuts against NumPy computations from the per-pixel final cuts, and the
block engine for every block size.

* Fig. 1: pixels are in one region exactly when their Lightcuts cuts are equal.
* Table II, optimal: per aligned s×s square, the refinements common to all its pixels'
  Lightcuts cuts; the share Σ_p (common + trees) / Σ_p cut size.
* Table II, detected: a refinement a block made is made for all its points and never
  undone, so the cut a point had when it left its block of side ≥ s holds at most the
  refinements common to the final cuts of its aligned s×s square.
* Blocks of 2 to 16 pixels and thin images run the block engine (its counters say so) and
  every pixel meets the Lightcuts criterion (tests/oracle.py); block 1 is Lightcuts, bit for
  bit, also through the block engine.

The refined clusters of a cut are read off the cut itself (``oracle.refined_sets``: the
inner nodes whose VPLs span several of its clusters), never from the engine's records.
"""

from __future__ import annotations

import numpy as np
import pytest

from coherent_lightcuts import load_scene, render
from coherent_lightcuts.cuts import TABLE2_SIDES
from oracle import Pipeline, check_cuts, final_cuts, refined_sets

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
[materials.red]
diffuse = [0.6, 0.1, 0.1]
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
material = "red"
[[meshes]]
shape = "box"
min = [0.8, 0.2, 0]
max = [1.2, 0.6, 0.4]
material = "gloss"
[[lights]]
type = "area"
shape = "quad"
corners = [[-1, -0.5, 2], [-1, 0.5, 2], [0, 0.5, 2], [0, -0.5, 2]]
radiance = 3
vpls = 200
[[lights]]
type = "point"
position = [1.5, -1, 0.6]
intensity = 0.4
"""


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    path = tmp_path_factory.mktemp("coherence") / "scene.toml"
    path.write_text(SCENE)
    return load_scene(path)


@pytest.fixture(scope="module")
def pipe(scene):
    return Pipeline.of(scene)


@pytest.fixture(scope="module")
def lightcuts_cuts(pipe):
    return pipe.lightcuts()


def _squares(pipe: Pipeline, side: int) -> np.ndarray:
    """(n,) index of each point's aligned side×side square of pixels."""
    x, y = pipe.pixel_xy()
    return np.unique((y // side) * (pipe.width + 1) + x // side, return_inverse=True)[1].reshape(-1)


def _common(refined: np.ndarray, square: np.ndarray) -> np.ndarray:
    """(n,) the number of refinements common to every point of each point's square."""
    common = np.ones((square.max() + 1, refined.shape[1]), bool)
    np.logical_and.at(common, square, refined)
    return common.sum(axis=1)[square]


@pytest.mark.parametrize("method", ["lightcuts", "coherent"])
def test_fig1_regions_are_the_classes_of_equal_lightcuts_cuts(scene, pipe, lightcuts_cuts, method):
    labels = render(scene, method, workers=1, optimal=True).maps["fig1_regions"].reshape(-1)
    cut = [tuple(sorted(nodes.tolist())) for nodes, _ in final_cuts(pipe, lightcuts_cuts)]  # its inner clusters
    _, key = np.unique(np.array(cut, dtype=object), return_inverse=True)
    mine = labels[pipe.points.pixel]
    assert np.all(mine > 0) and np.all(np.delete(labels, pipe.points.pixel) == 0)
    pairs = len(set(zip(mine.tolist(), key.tolist())))
    assert pairs == len(np.unique(mine)) == len(np.unique(key)), "regions are not the classes of equal cuts"
    assert 10 < len(np.unique(key)) < len(key) - 10  # both shared and distinct cuts


@pytest.mark.parametrize("method", ["lightcuts", "coherent"])
def test_table2_optimal_is_the_share_of_refinements_common_to_each_square(scene, pipe, lightcuts_cuts, method):
    stats = render(scene, method, workers=1, optimal=True).stats
    refined = refined_sets(pipe, lightcuts_cuts)
    cut = lightcuts_cuts.per_point["cut_size"].astype(np.float64)
    trees = len(pipe.trees)
    regions = pipe.lightcuts(regions=True).per_point["common_refinements"]
    for k, side in enumerate(TABLE2_SIDES):
        common = _common(refined, _squares(pipe, side)) + trees
        np.testing.assert_array_equal(regions[:, k], common)
        assert stats["table2_optimal"][side] == pytest.approx(common.sum() / cut.sum(), rel=1e-12)
    shares = [stats["table2_optimal"][s] for s in TABLE2_SIDES]
    assert 0 < shares[0] < shares[-1] < 1  # neither trivial nor everything


@pytest.mark.parametrize("block", [16, 8])
def test_table2_detected_holds_only_refinements_common_to_each_square(scene, pipe, block):
    cuts = pipe.coherent(block)
    check_cuts(pipe, cuts)
    built, levels = cuts.per_point["built_before_split"], [int(s) for s in cuts.counters["levels"]]
    refined = refined_sets(pipe, cuts)
    trees, cut = len(pipe.trees), cuts.per_point["cut_size"]
    assert np.all(built <= cut[:, None])
    for k, side in enumerate(levels):
        if side > block:  # never in a block that large
            assert not built[:, k].any()
            continue
        common = _common(refined, _squares(pipe, side)) + trees
        over = np.flatnonzero(built[:, k] > common)
        assert not len(over), (f"side {side}: point {over[0]} left its block with {built[over[0], k]} clusters, "
                               f"more than the {common[over[0]]} common to its square")
        in_blocks = built[:, k] > 0  # (points of blocks under 10 points never were in one)
        assert np.all(built[in_blocks, k] >= trees)
        assert built[:, k].sum() > 0.5 * common[in_blocks].sum()  # not vacuous: measured 99.6-100%
    detected = render(scene, "coherent", block=block, workers=1).stats["table2_detected"]
    for k, side in enumerate(levels):
        assert detected[side] == pytest.approx(built[:, k].sum() / cut.sum(), rel=1e-12)


@pytest.mark.parametrize("min_block", [1, 2, 4, 8])
def test_no_block_narrower_than_min_block_is_made(scene, pipe, min_block):
    """A block whose quarters would be narrower than ``min_block`` pixels hands its points to
    per-pixel Lightcuts instead of splitting: a point's cut when it left its last block of
    side >= s is the same for every s down from min_block (no narrower block was between),
    and every pixel still meets its own criterion, against brute force."""
    cuts = pipe.coherent(16, min_block=min_block)
    check_cuts(pipe, cuts)
    built, levels = cuts.per_point["built_before_split"], [int(s) for s in cuts.counters["levels"]]
    assert levels == [16, 8, 4, 2]
    narrowest = levels.index(max(min_block, 2))
    for k in range(narrowest + 1, len(levels)):
        np.testing.assert_array_equal(built[:, k], built[:, narrowest], err_msg=f"a block of side {levels[k]}")
    # Not vacuous: blocks of the narrowest side were made, and refined beyond their parents.
    assert np.any(built[:, narrowest] > built[:, narrowest - 1])


def test_render_passes_min_block_to_the_engine(scene, pipe):
    """render(min_block=m) is the engine's cuts with m bit for bit, for the default and the
    paper's 2 (whose 2x2 blocks give other cuts here), and reports it."""
    images = {}
    for m in (None, 2):
        result = render(scene, "coherent", workers=1, **({} if m is None else {"min_block": m}))
        m = m or scene.render.min_block
        assert result.stats["min_block"] == m
        images[m] = result.image.tobytes()
        assert images[m] == pipe.image(pipe.coherent(scene.render.block, min_block=m).radiance).tobytes()
    assert scene.render.min_block == 4 and images[4] != images[2]


@pytest.mark.parametrize("block, min_points", [(2, 2), (3, 4), (4, 10), (5, 10), (6, 10), (7, 10), (8, 10), (12, 10),
                                               (16, 10)])
def test_blocks_of_2_to_16_pixels_run_the_block_engine(pipe, block, min_points):
    """Blocks under ``min_points`` points go to per-pixel Lightcuts (render() uses 10): blocks of
    2 and 3 pixels reach the block engine only with a lower one. (``min_block`` 1: blocks
    split as far as ``min_points`` lets them.)"""
    cuts = pipe.coherent(block, min_points=min_points, min_block=1)
    c = cuts.counters
    assert c["blocks_refined"] > 0 and c["blocks_split"] > 0, {k: c[k] for k in ("blocks_refined", "blocks_split")}
    check_cuts(pipe, cuts)


#: Straight down onto a floor wide enough for any aspect ratio (every pixel sees it), a box
#: and an area light beside it: shadow edges and a lit floor in every row and column.
THIN = """
[camera]
position = [0, 0, 3]
look_at = [0, 0, 0]
up = [0, 1, 0]
fov_deg = 40
width = 16
height = 16
[materials.white]
diffuse = 0.7
[[meshes]]
shape = "quad"
corners = [[-500, -500, 0], [500, -500, 0], [500, 500, 0], [-500, 500, 0]]
material = "white"
[[meshes]]
shape = "box"
min = [-0.3, -0.3, 0]
max = [0.3, 0.3, 0.5]
material = "white"
[[lights]]
type = "area"
shape = "quad"
corners = [[0.4, -0.4, 1.5], [0.4, 0.4, 1.5], [1.2, 0.4, 1.5], [1.2, -0.4, 1.5]]
radiance = 5
vpls = 150
"""


@pytest.mark.parametrize("width, height", [(40, 1), (1, 40), (2, 33), (33, 2), (17, 3)])
def test_thin_images_run_the_block_engine(tmp_path, width, height):
    path = tmp_path / "thin.toml"
    path.write_text(THIN)
    scene = load_scene(path)
    pipe = Pipeline.of(scene, width=width, height=height)
    assert len(pipe.points) == width * height
    cuts = pipe.coherent(16)
    assert cuts.counters["blocks_refined"] > 0
    check_cuts(pipe, cuts)
    result = render(scene, "coherent", block=16, width=width, height=height, workers=1)
    assert result.image.tobytes() == pipe.image(cuts.radiance).tobytes()


def test_block_1_renders_lightcuts(scene, pipe, lightcuts_cuts):
    """In render(), blocks of one pixel are below its 10 points: per-pixel Lightcuts, bit for bit."""
    coherent = render(scene, "coherent", block=1, workers=1)
    assert coherent.image.tobytes() == render(scene, "lightcuts", workers=1).image.tobytes()
    assert pipe.coherent(1).counters["blocks_refined"] == 0


def test_block_1_through_the_block_engine_is_lightcuts(pipe, lightcuts_cuts):
    """DESIGN.md §6: block size 1 reproduces per-pixel Lightcuts exactly, also when its
    one-pixel blocks go through the block engine (min_points = 1)."""
    cuts = pipe.coherent(1, min_points=1, min_block=1)
    assert cuts.counters["blocks_refined"] > 0  # the block engine ran
    np.testing.assert_array_equal(cuts.per_point["cut_size"], lightcuts_cuts.per_point["cut_size"])
    assert cuts.radiance.tobytes() == lightcuts_cuts.radiance.tobytes()


def test_table2_markdown_says_when_min_block_makes_no_block_of_a_column():
    """With min_block 4 no 2x2 block is made: the "detected 2" column repeats "detected 4",
    which the table must say; with min_block 2 it says nothing."""
    from coherent_lightcuts.coherence import table2_markdown

    stats = {"table2_optimal": {16: 0.5, 8: 0.6, 4: 0.7, 2: 0.8}, "table2_detected": {16: 0.4, 8: 0.5, 4: 0.58, 2: 0.58}}
    assert "min_block" not in table2_markdown("s", {**stats, "min_block": 2})
    note = table2_markdown("s", {**stats, "min_block": 4}).splitlines()[-1]
    assert "min_block 4" in note and "detected 2 is" in note
