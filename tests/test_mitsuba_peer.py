"""The Mitsuba 3 peer renders the same thing as our brute force.

Runs only where the ``peers`` extra and an LLVM >= 16 are installed (``.ci/run`` runs it
when it finds one). One VPL, one light sample: Mitsuba's estimate is then exact, so its
image must equal the brute-force image point for point, up to where the two ray tracers
disagree (a silhouette or shadow-edge pixel); with many VPLs it must be unbiased.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from coherent_lightcuts import color, load_scene, mitsuba_peer
from coherent_lightcuts.gather import camera_hits
from coherent_lightcuts.reference import brute_force
from coherent_lightcuts.render import material_arrays
from coherent_lightcuts.visibility import Tracer
from coherent_lightcuts.vpl import DIRECTIONAL, OMNI, ORIENTED, VPLSet

try:
    mitsuba_peer.import_mitsuba(threads=2)
    UNAVAILABLE = ""
except ImportError as e:  # the optional extra, or LLVM, is absent
    UNAVAILABLE = str(e)

WIDTH, HEIGHT = 40, 30


@pytest.fixture(scope="module")
def cornell():
    if UNAVAILABLE:
        pytest.skip(f"Mitsuba peer unavailable: {UNAVAILABLE}")
    scene = load_scene("cornell-direct").with_resolution(WIDTH, HEIGHT)
    tracer = Tracer(scene.geometry.vertices, scene.geometry.faces)
    points, _ = camera_hits(scene, tracer)
    return scene, tracer, points


def ours(cornell, vpls: VPLSet) -> np.ndarray:
    scene, tracer, points = cornell
    value, _ = brute_force(points, material_arrays(scene), vpls, tracer, scene.ray_offset)
    return color.luminance(value)


def theirs(cornell, vpls: VPLSet, samples=1, per_pass=8, emitters="native", seed=0) -> np.ndarray:
    scene, _, points = cornell
    image, stats = mitsuba_peer.MitsubaPeer(scene, vpls, emitters=emitters, threads=2).render(
        samples, per_pass=per_pass, seed=seed)
    assert image.shape == (HEIGHT, WIDTH, 3) and image.dtype == np.float32
    assert stats["samples"] >= samples
    return color.luminance(image.reshape(-1, 3)[points.pixel].astype(np.float64))


ONE_VPL = {
    "omni": VPLSet.make(OMNI, [[0.3, 0.4, 0.25]], intensity=[[0.2, 0.15, 0.1]]),
    "oriented": VPLSet.make(ORIENTED, [[0.278, 0.548, 0.28]], normal=[[0.0, -1.0, 0.0]], intensity=[[0.5, 0.4, 0.3]]),
    # toward the light: out through the open front, up and to the side
    "directional": VPLSet.make(DIRECTIONAL, [np.array([0.3, 0.4, -1.0]) / np.linalg.norm([0.3, 0.4, -1.0])],
                               intensity=[[2.0, 1.5, 1.0]]),
}


@pytest.mark.parametrize("emitters", ["native", "single"])
@pytest.mark.parametrize("kind", list(ONE_VPL))
def test_one_vpl_matches_brute_force(cornell, kind, emitters):
    vpls = ONE_VPL[kind]
    want = ours(cornell, vpls)
    got = theirs(cornell, vpls, emitters=emitters)
    assert want.max() > 0, "the VPL must light the box"
    close = np.abs(got - want) <= 1e-4 * want.max()
    assert close.mean() >= 0.995, f"{kind}: {np.sum(~close)} of {close.size} points differ"
    assert np.sqrt(np.mean((got - want) ** 2)) <= 0.01 * want.mean()


def test_a_pass_averages_its_samples(cornell):
    """Delta emitters: per_pass samples of one VPL must give the one-sample image."""
    vpls = ONE_VPL["omni"]
    np.testing.assert_allclose(theirs(cornell, vpls, samples=8, per_pass=4), theirs(cornell, vpls), rtol=1e-5,
                               atol=1e-9)


def test_many_vpls_unbiased_and_converging(cornell):
    """Power sampling over the box's 1000 VPLs: the mean is right, the error falls as 1/sqrt(n)."""
    scene = cornell[0]
    vpls = scene.vpls(seed=0)
    want = ours(cornell, vpls)
    rms = {}
    for samples in (16, 256):
        got = theirs(cornell, vpls, samples=samples, seed=3)
        rms[samples] = np.sqrt(np.mean((got - want) ** 2)) / want.mean()
        assert abs(got.mean() / want.mean() - 1) < 4 * rms[samples] / np.sqrt(len(want)) + 1e-3
    assert 2.5 < rms[16] / rms[256] < 6.5  # sqrt(16) = 4


def test_glossy_scene_refused(cornell):
    scene = cornell[0]
    glossy = dataclasses.replace(scene.materials[0], specular=np.array([0.2, 0.2, 0.2]), exponent=20.0)
    scene = dataclasses.replace(scene, materials=[glossy, *scene.materials[1:]])
    with pytest.raises(ValueError, match="white"):
        mitsuba_peer.MitsubaPeer(scene, scene.vpls(seed=0))


def test_clamped_scene_refused(cornell):
    clamped = dataclasses.replace(cornell[0], render=dataclasses.replace(cornell[0].render, min_distance=0.03))
    with pytest.raises(ValueError, match="min_distance"):
        mitsuba_peer.MitsubaPeer(clamped, ONE_VPL["omni"])


def test_bad_arguments(cornell):
    scene = cornell[0]
    with pytest.raises(ValueError, match="emitters"):
        mitsuba_peer.MitsubaPeer(scene, ONE_VPL["omni"], emitters="disks")
    peer = mitsuba_peer.MitsubaPeer(scene, ONE_VPL["omni"])
    with pytest.raises(ValueError, match="samples"):
        peer.render(0)
    with pytest.raises(ValueError, match="threads"):
        mitsuba_peer.MitsubaPeer(scene, ONE_VPL["omni"], threads=0)
    dark = VPLSet.make(OMNI, [[0.3, 0.3, 0.3]], intensity=[[0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="no VPL emits"):
        mitsuba_peer.MitsubaPeer(scene, dark)


def test_find_libllvm_takes_the_newest_recent_enough(tmp_path, monkeypatch):
    patterns = (str(tmp_path / "libLLVM-*.so*"), str(tmp_path / "llvm-*/lib/libLLVM.so*"))
    monkeypatch.setattr(mitsuba_peer, "LLVM_GLOBS", patterns)
    (tmp_path / "libLLVM-15.so").touch()
    assert mitsuba_peer.find_libllvm() is None  # 15 crashes Dr.Jit
    (tmp_path / "libLLVM-17.so.1").touch()
    (tmp_path / "llvm-19" / "lib").mkdir(parents=True)
    (tmp_path / "llvm-19" / "lib" / "libLLVM.so.1").touch()
    assert mitsuba_peer.find_libllvm() == str(tmp_path / "llvm-19" / "lib" / "libLLVM.so.1")


def test_peer_benchmark_writes_its_rows(cornell, tmp_path):
    """benchmarks/peer.py end to end on a tiny Cornell box: every method, Mitsuba's ladder
    converging, and the floor of the comparison small."""
    import csv
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "peer.py"
    spec = importlib.util.spec_from_file_location("peer_benchmark", path)
    peer = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(peer)
    peer.main(["--scenes", "cornell-direct", "--width", "24", "--height", "18", "--errors", "0.04", "--max-samples", "64",
               "--mismatch-vpls", "3", "--out", str(tmp_path), "--quiet"])
    with open(tmp_path / "peer.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    methods = [r["method"] for r in rows]
    assert methods[:3] == ["brute", "lightcuts", "coherent"] and methods[-1] == "mismatch"
    ladder = [r for r in rows if r["method"] == "mitsuba-single"]  # cornell: oriented VPLs only
    assert [int(r["samples"]) for r in ladder] == [1, 2, 4, 8, 16, 32, 64][:len(ladder)] and len(ladder) >= 5
    errors = [float(r["rel_rmse"]) for r in ladder]
    assert errors[-1] < 0.5 * errors[0]
    assert float(rows[-1]["rel_rmse"]) < 0.02
    assert (tmp_path / "peer_cornell-direct.png").stat().st_size > 0
    assert "mismatch floor" in (tmp_path / "peer.md").read_text()


@pytest.mark.parametrize("emitters", ["native", "single"])
def test_vpls_of_no_power_are_left_out(cornell, emitters):
    lit = ONE_VPL["oriented"]
    vpls = VPLSet.concatenate([ONE_VPL["omni"], lit, ONE_VPL["directional"]])
    vpls = VPLSet.make(vpls.kind, vpls.position, vpls.normal, vpls.intensity * np.array([[0.0], [1.0], [0.0]]))
    want = ours(cornell, lit)
    got = theirs(cornell, vpls, emitters=emitters)
    assert np.mean(np.abs(got - want) <= 1e-4 * want.max()) >= 0.995
