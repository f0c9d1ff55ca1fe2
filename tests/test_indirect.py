"""Indirect light by particle tracing (``indirect.py``) against closed forms.

* Multiple bounces: inside a closed room whose every surface has albedo ρ, every particle
  hits a surface at each bounce, deposits I = ρΦ/π and continues with probability q =
  max(ρ) and flux ρΦ/q (the Russian-roulette weight). The deposited intensity sums, in
  expectation, to the geometric series Φ/π · Σ_{k≥0} ρ^{k+1} = Φρ / (π(1 − ρ)) per
  channel, whatever the room's shape. A coloured albedo makes each channel's weight ρ/q
  different, so a lost or misapplied weight shows in some channel.
* Each kind of emitter of particles: on a lone floor every particle that hits it deposits
  once and leaves (upward, into nothing or a black emitter), so Σ I = ρ Φ_hit / π, with
  the flux reaching the floor from an oriented (cosine) emitter by the form factor of a
  rectangle, and from a directional one as E·A·cos θ.
* In a render: inside a sphere every pair of surface points sees each other with
  cos θ cos θ' / d² = 1/(4R²), so the indirect radiance of every pixel is
  ρ/(4πR²) · Σ I_indirect = ρ² I / (π R² (1 − ρ)) for a point light I at the centre.
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from coherent_lightcuts import render
from coherent_lightcuts.indirect import indirect_vpls
from coherent_lightcuts.vpl import ORIENTED
from closed_forms import corner_irradiance
from scene_text import load_toml

RHO = np.array([0.8, 0.4, 0.2])  # q = 0.8: roulette weights ρ/q = 1, 0.5, 0.25


CAMERA = """
[camera]
position = [0.3, -0.4, 0.2]
look_at = [0, 0.5, 0]
up = [0, 0, 1]
fov_deg = 60
width = 4
height = 3
"""

ROOM = CAMERA + f"""
[materials.wall]
diffuse = {RHO.tolist()}
[[meshes]]
shape = "box"
min = [-1, -1.5, -0.8]
max = [1.2, 1, 1]
material = "wall"
[[meshes]]
shape = "box"
min = [0.2, 0.1, -0.8]
max = [0.7, 0.6, -0.1]
material = "wall"
"""

LIGHTS = {
    "omni": ('[[lights]]\ntype = "point"\nposition = [-0.2, 0.1, 0.5]\nintensity = 2.0\n', 4 * np.pi * 2.0),
    # an area light in the room, reflecting like the walls (its material): Φ = π L_e A
    "oriented": ('[[lights]]\ntype = "area"\nshape = "quad"\n'
                 'corners = [[-0.5, -0.5, 0.9], [-0.5, 0.0, 0.9], [0.3, 0.0, 0.9], [0.3, -0.5, 0.9]]\n'
                 'radiance = 1.5\nvpls = 64\nmaterial = "wall"\n', np.pi * 1.5 * 0.8 * 0.5),
}


@pytest.mark.parametrize("kind", LIGHTS)
def test_indirect_light_in_a_closed_room_sums_the_geometric_series(tmp_path, kind):
    light, flux = LIGHTS[kind]
    scene = load_toml(tmp_path, ROOM + light)
    direct = scene.vpls(seed=0)
    assert np.isclose(direct.flux().sum(axis=0)[0], flux)
    count = 20000
    vpls = indirect_vpls(scene, direct, count, np.random.default_rng(3))
    assert len(vpls) == count and np.all(vpls.kind == ORIENTED)
    intensity = vpls.intensity.astype(np.float64)
    # Red's roulette weight is 1: each of a path's deposits carries ρ_r·Φ/(π P), P the paths
    # traced (every particle of one light starts with the same flux, oriented ones too).
    per_deposit = intensity[:, 0]
    np.testing.assert_allclose(per_deposit, per_deposit[0], rtol=1e-6)
    paths = RHO[0] * flux / (np.pi * per_deposit[0])
    assert abs(paths - round(paths)) < 1e-3 * paths and count / 8 < paths < count / 3  # ~5 deposits a path
    expected = flux * RHO / (np.pi * (1 - RHO))
    total = intensity.sum(axis=0)
    # Standard error: a path's deposits number K ~ geometric (mean 1/(1 − q), variance
    # q/(1 − q)²), so red's sum has a relative standard deviation √q per path.
    sigma = np.sqrt(0.8 / paths)
    np.testing.assert_allclose(total, expected, rtol=4 * sigma)
    # The test resolves the weight: with flux ρΦ instead of ρΦ/q after a bounce, the sum
    # would be Φρ/(π(1 − qρ)) (red −44%); with Φ kept (no weight), Φρ/(π(1 − q)) (green +200%).
    for wrong in (flux * RHO / (np.pi * (1 - 0.8 * RHO)), flux * RHO / (np.pi * (1 - 0.8))):
        assert np.max(np.abs(wrong / expected - 1)) > 10 * sigma


def test_each_indirect_vpl_carries_its_paths_share_of_the_flux_exactly(tmp_path):
    """The normalisation by the paths started, exactly: with one bounce in the closed room
    every path deposits one VPL at its first hit, so ``count`` VPLs come from exactly
    ``count`` paths, each with the light's whole flux Φ (one light: p = 1), and every VPL's
    intensity is ρΦ/(π·count) to float32 rounding. A count of paths off by one is off by
    1/count (0.3% here), which the statistical tests above cannot see."""
    light, flux = LIGHTS["omni"]
    scene = load_toml(tmp_path, ROOM + light)
    count = 300
    vpls = indirect_vpls(scene, scene.vpls(seed=0), count, np.random.default_rng(7), max_bounces=1)
    expected = RHO * flux / (np.pi * count)
    np.testing.assert_allclose(vpls.intensity, np.broadcast_to(expected, (count, 3)), rtol=1e-6)


def test_a_scene_that_deposits_no_indirect_vpls_is_named_with_the_count(tmp_path):
    scene = load_toml(tmp_path, ROOM.replace(f"diffuse = {RHO.tolist()}", "diffuse = 0") + LIGHTS["omni"][0])
    with pytest.raises(ValueError, match=rf"^{re.escape(str(scene.path))}: indirect_vpls = 4: particle tracing "
                                         "deposits no indirect VPLs"):
        scene.vpls(indirect_vpls=4)


HALF, HEIGHT = 1.0, 0.9  # floor [-1, 1]², emitter 0.9 m above it
FLOOR = CAMERA + f"""
[materials.floor]
diffuse = {RHO.tolist()}
[[meshes]]
shape = "quad"
corners = [[-{HALF}, -{HALF}, 0], [{HALF}, -{HALF}, 0], [{HALF}, {HALF}, 0], [-{HALF}, {HALF}, 0]]
material = "floor"
"""


def test_cosine_emitters_of_particles_reach_the_floor_by_the_form_factor(tmp_path):
    """A small area light facing the floor: each of its VPLs sends the floor I·∫cos cos/r² dA
    (the rectangle's form factor); a uniform hemisphere instead of the cosine would send 40%
    less at this size."""
    light = ('[[lights]]\ntype = "area"\nshape = "quad"\n'
             f'corners = [[-0.2, -0.1, {HEIGHT}], [-0.2, 0.1, {HEIGHT}], [0.2, 0.1, {HEIGHT}], [0.2, -0.1, {HEIGHT}]]\n'
             'radiance = 4.0\nvpls = 16\n')
    scene = load_toml(tmp_path, FLOOR + light)
    direct = scene.vpls(seed=0)
    assert np.allclose(direct.normal, [0, 0, -1])
    received = 0.0
    for (x, y, _), i in zip(direct.position.astype(np.float64), direct.intensity[:, 0].astype(np.float64)):
        received += i * sum(corner_irradiance(abs(dx) / HEIGHT, abs(dy) / HEIGHT)
                            for dx in (HALF - x, HALF + x) for dy in (HALF - y, HALF + y))
    flux = np.pi * direct.intensity[:, 0].astype(np.float64).sum()
    _check_first_bounce(scene, direct, received, flux)


def test_cosine_emitted_particles_spread_evenly_about_the_emitters_normal(tmp_path):
    """A tiny area light facing the centre of the floor, the set-up symmetric about both
    axes: the deposits' centroid lies under the light (a cosine-distributed direction is as
    likely as its mirror image about the normal). The totals above cannot see the azimuth:
    particles sent into half of the azimuths put the centroid ~0.4 m to one side."""
    light = ('[[lights]]\ntype = "area"\nshape = "quad"\n'
             f'corners = [[-0.01, -0.01, {HEIGHT}], [-0.01, 0.01, {HEIGHT}], [0.01, 0.01, {HEIGHT}], '
             f'[0.01, -0.01, {HEIGHT}]]\nradiance = 4.0\nvpls = 4\n')
    scene = load_toml(tmp_path, FLOOR + light)
    count = 20000
    vpls = indirect_vpls(scene, scene.vpls(seed=0), count, np.random.default_rng(11))
    np.testing.assert_allclose(vpls.position[:, 2], 0.0, atol=1e-6)  # one bounce each: all on the floor
    xy = vpls.position[:, :2].astype(np.float64)
    # Standard error of the centroid: the deposits' spread (~0.5 m) / √count ≈ 0.004 m.
    assert np.all(np.abs(xy.mean(axis=0)) < 0.02), xy.mean(axis=0)
    assert np.all(np.abs(np.median(xy, axis=0)) < 0.02), np.median(xy, axis=0)


def test_directional_emitters_of_particles_reach_the_floor_by_its_projected_area(tmp_path):
    to_light = np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0])
    scene = load_toml(tmp_path, FLOOR + f'[[lights]]\ntype = "directional"\ndirection = {to_light.tolist()}\n'
                                         'irradiance = 2.5\n')
    direct = scene.vpls(seed=0)
    received = 2.5 * (2 * HALF) ** 2 * to_light[2]
    radius = np.linalg.norm(scene.bounds[1] - scene.bounds[0]) / 2  # the particles' disk covers the scene
    _check_first_bounce(scene, direct, received, 2.5 * np.pi * radius**2)


def _check_first_bounce(scene, direct, received: float, flux: float, count: int = 20000) -> None:
    """Σ I of the indirect VPLs = ρ·received/π; every one on the floor, facing up. Binomial
    statistics of the particles that hit (probability received/flux)."""
    vpls = indirect_vpls(scene, direct, count, np.random.default_rng(5))
    np.testing.assert_allclose(vpls.position[:, 2], 0.0, atol=1e-6)
    np.testing.assert_array_equal(vpls.normal, np.broadcast_to(np.float32([0, 0, 1]), (count, 3)))
    p = received / flux
    sigma = np.sqrt((1 - p) / count)
    np.testing.assert_allclose(vpls.intensity.astype(np.float64).sum(axis=0), RHO * received / np.pi,
                               rtol=4 * sigma)


def test_indirect_radiance_inside_a_sphere_is_the_closed_form(tmp_path):
    """Brute force over direct and indirect VPLs, minus brute force over the direct ones:
    every pixel's indirect radiance is ρ² I / (π R² (1 − ρ)) (the icosphere is within ~1%
    of a sphere; its facets' creases add rare spikes, hence the median)."""
    intensity, radius = 3.0, 1.0
    text = f"""
[camera]
position = [0, -0.3, -0.4]
look_at = [0.2, 1, 0.3]
up = [0, 0, 1]
fov_deg = 70
width = 12
height = 9
[render]
indirect_vpls = 20000
[materials.wall]
diffuse = {RHO.tolist()}
[[meshes]]
shape = "sphere"
center = [0, 0, 0]
radius = {radius}
subdivisions = 4
material = "wall"
[[lights]]
type = "point"
position = [0, 0, 0]
intensity = {intensity}
"""
    scene = load_toml(tmp_path, text)
    with_indirect = render(scene, "brute", workers=1).image.astype(np.float64)
    direct = dataclasses.replace(scene, render=dataclasses.replace(scene.render, indirect_vpls=0))  # fresh VPLs
    direct_only = render(direct, "brute", workers=1).image.astype(np.float64)
    indirect = (with_indirect - direct_only).reshape(-1, 3)
    expected = RHO**2 * intensity / (np.pi * radius**2 * (1 - RHO))
    np.testing.assert_allclose(np.median(indirect, axis=0), expected, rtol=0.06)  # measured +0.8%, +0.3%, +0.2%
