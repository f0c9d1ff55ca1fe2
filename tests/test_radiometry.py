"""Radiometry of brute force against closed forms.

* a point light over a Lambertian plane: L = ρ/π · I cos θ / d² (and a Blinn mirror case);
* a white furnace: a uniform environment of radiance L over a plane gives L_o = ρ L;
* the form factor of a rectangle: an area light of radiance L_e seen from a parallel point.

`python tests/test_radiometry.py` (or `pytest -s`) prints the measured errors.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from coherent_lightcuts import load_scene, render
from coherent_lightcuts.film import write_exr
from coherent_lightcuts.shapes import rotation_matrix
from closed_forms import corner_irradiance


def _render_pixel(tmp_path: Path, text: str, **kwargs) -> np.ndarray:
    """Write a scene, render it 1×1 with brute force, return the pixel (3,) float64."""
    file = tmp_path / "scene.toml"
    file.write_text(text)
    image = render(load_scene(file), method="brute", workers=1, **kwargs).image
    assert image.shape == (1, 1, 3) and image.dtype == np.float32
    return image[0, 0].astype(np.float64)


def _camera(position, look_at, up=(0, 0, 1)) -> str:
    """A 1×1 camera: its only ray goes through the pixel centre, i.e. exactly to look_at."""
    return f"""
[camera]
position = {list(map(float, position))}
look_at = {list(map(float, look_at))}
up = {list(map(float, up))}
fov_deg = 10
width = 1
height = 1
"""


# --------------------------------------------------------------------------- point light
@pytest.mark.parametrize("light, intensity", [
    ([0.3, -0.2, 1.7], [2.0, 2.0, 2.0]),  # straight above the shaded point: cos θ = 1
    ([1.0, 0.5, 1.5], [2.0, 3.0, 4.0]),  # off-normal (cos θ ≈ 0.85), RGB
    ([-2.5, 1.0, 0.4], [5.0, 0.5, 1.0]),  # grazing (cos θ ≈ 0.14), RGB
])
def test_point_light_over_diffuse_plane(tmp_path, light, intensity):
    rho = np.array([0.6, 0.4, 0.8])
    x = np.array([0.3, -0.2, 0.0])
    text = _camera([0.8, -1.0, 2.0], x) + f"""
[materials.floor]
diffuse = {rho.tolist()}
[[meshes]]
shape = "quad"
corners = [[-10,-10,0],[10,-10,0],[10,10,0],[-10,10,0]]
material = "floor"
[[lights]]
type = "point"
position = {light}
intensity = {intensity}
"""
    d = np.array(light) - x
    d2 = d @ d
    expected = rho / np.pi * np.array(intensity) * (d[2] / np.sqrt(d2)) / d2
    # float32 throughout (hit point from float32 barycentrics, float32 shading): ~1e-6.
    np.testing.assert_allclose(_render_pixel(tmp_path, text), expected, rtol=1e-5)


def test_point_light_in_mirror_direction_of_glossy_plane(tmp_path):
    """At the mirror configuration h = n, so D = (e+2)/(2π), G = 1 (2 n·h n·v / v·h = 2) and
    f_s cos θ_i = k_s D G / (4 cos θ_o): L = k_s (e+2)/(8π cos θ) · I / d² (θ = θ_i = θ_o)."""
    ks, e, intensity = 0.3, 50.0, 2.0
    x = np.array([0.0, 0.0, 0.0])
    light = np.array([1.0, 0.0, 1.0])
    text = _camera([-2.0, 0.0, 2.0], x) + f"""
[materials.shiny]
specular = {ks}
exponent = {e}
[[meshes]]
shape = "quad"
corners = [[-10,-10,0],[10,-10,0],[10,10,0],[-10,10,0]]
material = "shiny"
[[lights]]
type = "point"
position = {light.tolist()}
intensity = {intensity}
"""
    cos = light[2] / np.linalg.norm(light)
    expected = ks * (e + 2) / (8 * np.pi * cos) * intensity / (light @ light)
    # (n·h)^50 near its peak: rounding of n·h (~1e-7) times e: ~1e-5.
    np.testing.assert_allclose(_render_pixel(tmp_path, text), expected, rtol=1e-4)


# --------------------------------------------------------------------------- white furnace
FURNACE_TOLERANCE = 5e-3
"""Relative error allowed for the furnace. The map's VPLs are pieces of a partition of its
texels, each along its texels' centre directions, so Σ E cos is a texel-centre quadrature of
∫ L cos dω: for a 64×32 map whose equator lies on the horizon the midpoint rule alone is off
by +1.2e-3 (computed in closed form), and pieces straddling the horizon add to it.
Measured at 4000 VPLs: 1.6e-3 (horizontal plane, pbrt), ≤ 3.2e-4 for tilted planes and for
the y-up layout; the tolerance is ~3× the worst."""

CONSTANT_FURNACE_TOLERANCE = 2e-3
"""The same for a uniform environment given by its radiance: its 64×128 map is off by at
most 6.6e-4 at 4000 VPLs (a plane facing its pole; computed from its VPLs, 200 random
planes ≤ 2.4e-4). Its 16×32 map had been off by +5.2e-3 there."""


def _furnace_error(tmp_path: Path, rotate_deg, layout: str, vpls: int = 4000, constant: bool = False) -> float:
    L, rho = 1.7, 0.5
    write_exr(tmp_path / "white.exr", np.full((32, 64, 3), L, np.float32))
    source = f"radiance = {L}" if constant else 'file = "white.exr"'
    normal = rotation_matrix(rotate_deg) @ [0.0, 0.0, 1.0]  # the plane still contains the origin
    text = _camera(2.0 * normal + [0.2, 0.1, 0.0], [0, 0, 0]) + f"""
[materials.floor]
diffuse = {rho}
[[meshes]]
shape = "quad"
corners = [[-50,-50,0],[50,-50,0],[50,50,0],[-50,50,0]]
material = "floor"
transform = {{ rotate_deg = {list(map(float, rotate_deg))} }}
[[lights]]
type = "envmap"
{source}
layout = "{layout}"
vpls = {vpls}
"""
    pixel = _render_pixel(tmp_path, text)
    # The lower hemisphere adds nothing: its directions have cos < 0 (and the plane hides them).
    np.testing.assert_array_equal(pixel, pixel[0])  # white in, white out
    return float(pixel[0] / (rho * L) - 1)


@pytest.mark.parametrize("constant", [False, True], ids=["map", "constant"])
@pytest.mark.parametrize("layout", ["pbrt", "y-up"])
@pytest.mark.parametrize("rotate_deg", [(0, 0, 0), (-90, 0, 0), (30, 15, 0), (63, 31.5, 0), (180, 0, 0)])
def test_uniform_environment_furnace(tmp_path, rotate_deg, layout, constant):
    """A uniform environment of radiance L, a map or its radiance alone, gives E = π L on any
    unoccluded plane: L_o = ρ L. (Planes 0 and -90 face the pole of one layout each.)"""
    err = _furnace_error(tmp_path, rotate_deg, layout, constant=constant)
    report(f"furnace {'constant' if constant else 'map'} layout={layout} rotate_deg={rotate_deg} err={err:+.2e}")
    assert abs(err) < (CONSTANT_FURNACE_TOLERANCE if constant else FURNACE_TOLERANCE)


# --------------------------------------------------------------------------- area light
def test_corner_formula_limits():
    """The closed form itself: an infinite quadrant receives E = π L / 4 (four: π L); a tiny
    rectangle of area A straight above, E = L A / h² (= L X Y)."""
    np.testing.assert_allclose(corner_irradiance(1e8, 1e8), np.pi / 4, rtol=1e-6)
    np.testing.assert_allclose(corner_irradiance(1e-4, 2e-4), 2e-8, rtol=1e-6)


AREA = {"a": 1.0, "b": 0.6, "h": 0.8, "radiance": 5.0, "rho": 0.7}
SEEDS = range(16)


def area_light_errors(tmp_path: Path, where: str, vpls: int) -> np.ndarray:
    """Relative errors of the receiver radiance over SEEDS, against ρ/π · E (closed form)."""
    a, b, h, le, rho = (AREA[k] for k in ("a", "b", "h", "radiance", "rho"))
    if where == "centre":
        x0, x1, y0, y1 = -a / 2, a / 2, -b / 2, b / 2
        irradiance = 4 * le * corner_irradiance(a / 2 / h, b / 2 / h)
    else:
        x0, x1, y0, y1 = 0.0, a, 0.0, b
        irradiance = le * corner_irradiance(a / h, b / h)
    # The emitter is an occluder too: the camera sits below its plane (z = h/2 < h),
    # looking at the receiver point at the origin. Corners wound so the normal is -z.
    text = _camera([-2.0, -1.5, h / 2], [0, 0, 0]) + f"""
[materials.floor]
diffuse = {rho}
[[meshes]]
shape = "quad"
corners = [[-5,-5,0],[5,-5,0],[5,5,0],[-5,5,0]]
material = "floor"
[[lights]]
type = "area"
shape = "quad"
corners = [[{x0},{y0},{h}],[{x0},{y1},{h}],[{x1},{y1},{h}],[{x1},{y0},{h}]]
radiance = {le}
vpls = {vpls}
"""
    file = tmp_path / f"area-{where}-{vpls}.toml"
    file.write_text(text)
    scene = load_scene(file)
    assert np.allclose(scene.vpls(seed=0).normal, [0, 0, -1])
    pixels = np.array([render(scene, method="brute", workers=1, seed=s).image[0, 0] for s in SEEDS])
    np.testing.assert_array_equal(pixels, pixels[:, :1].repeat(3, axis=1))  # grey in, grey out
    return pixels[:, 0].astype(np.float64) / (rho / np.pi * irradiance) - 1


#: RMS relative error allowed at 10⁴ VPLs. Measured (16 seeds): 8.1e-5 under the centre,
#: 2.2e-4 under a corner (the R2-stratified VPLs beat Monte Carlo's ~5e-3 by far).
AREA_TOLERANCE_1E4 = 1e-3


@pytest.mark.parametrize("where", ["centre", "corner"])
def test_area_light_form_factor_converges(tmp_path, where):
    rms = {}
    for vpls in (100, 1000, 10000):
        err = area_light_errors(tmp_path, where, vpls)
        rms[vpls] = float(np.sqrt(np.mean(err**2)))
        report(f"area {where} vpls={vpls} err={rms[vpls]:.2e} (rms over {len(err)} seeds, "
               f"max {np.abs(err).max():.2e}, mean {err.mean():+.2e})")
    # Measured RMS: centre 3.3e-3, 5.8e-4, 8.1e-5; corner 9.9e-3, 3.4e-3, 2.2e-4.
    assert rms[100] > rms[1000] > rms[10000]
    assert rms[10000] < AREA_TOLERANCE_1E4
    assert rms[100] < 3e-2  # 100 VPLs already within a few percent


# --------------------------------------------------------------------------- reporting
def report(line: str) -> None:
    """Print a measurement (shown by `pytest -s` and by running this file)."""
    print(line, file=sys.stdout, flush=True)


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for where in ("centre", "corner"):
            for vpls in (100, 1000, 10000):
                err = area_light_errors(tmp, where, vpls)
                report(f"area {where} vpls={vpls} err={np.sqrt(np.mean(err**2)):.2e} "
                       f"(rms over {len(err)} seeds, max {np.abs(err).max():.2e})")
        for layout in ("pbrt", "y-up"):
            for rot in ((0, 0, 0), (30, 15, 0), (63, 31.5, 0), (180, 0, 0)):
                report(f"furnace layout={layout} rotate_deg={rot} "
                       f"err={_furnace_error(tmp, rot, layout):+.2e}")


if __name__ == "__main__":
    main()
