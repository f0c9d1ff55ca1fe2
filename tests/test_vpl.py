"""VPL generation: power conservation, placement, determinism, and indirect VPLs against an
independent one-bounce computation."""

from __future__ import annotations

import numpy as np
import pytest

from coherent_lightcuts import color, load_scene
from coherent_lightcuts.indirect import indirect_vpls
from coherent_lightcuts.scene import EnvironmentMap
from coherent_lightcuts.shapes import box, quads, rotation_matrix, sphere
from coherent_lightcuts.vpl import (DIRECTIONAL, OMNI, ORIENTED, VPLSet, area_light_vpls, envmap_vpls,
                                    generate_vpls)


def _triangles(vertices, faces):
    return np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]


def _area(tri):
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


EMITTERS = {
    "quad": _triangles(*quads(np.array([[0, 0, 2], [0, 1.5, 2], [0.8, 1.5, 2], [0.8, 0, 2]]))),
    "box": _triangles(*box(np.array([-0.3, 0.1, 0.5]), np.array([0.4, 0.2, 1.7]))),
    # irregular soup: areas spread over two orders of magnitude, arbitrary orientations
    "soup": np.random.default_rng(5).uniform(-1, 1, (37, 3, 3)) * np.geomspace(0.1, 1, 37)[:, None, None],
}
RADIANCE = np.array([3.0, 1.5, 0.25])


# --------------------------------------------------------------------------- area lights
@pytest.mark.parametrize("name", EMITTERS)
@pytest.mark.parametrize("count", [1, 7, 1000])
def test_area_light_power_is_conserved(name, count):
    tri = EMITTERS[name]
    area = _area(tri).sum()
    vpls = area_light_vpls(tri, RADIANCE, count, np.random.default_rng(0))
    assert len(vpls) == count and np.all(vpls.kind == ORIENTED)
    # float32 storage of identical values, summed in float64: relative error ~6e-8.
    np.testing.assert_allclose(vpls.intensity.astype(np.float64).sum(axis=0), RADIANCE * area, rtol=1e-6)
    np.testing.assert_allclose(vpls.flux().sum(axis=0), np.pi * RADIANCE * area, rtol=1e-6)
    np.testing.assert_allclose(vpls.intensity, np.broadcast_to(RADIANCE * area / count, (count, 3)), rtol=1e-6)


@pytest.mark.parametrize("subdivisions, short", [(1, 0.072), (3, 0.0048), (4, 0.0012), (5, 0.0003)])
def test_a_sphere_lights_power_falls_short_of_the_spheres_as_documented(subdivisions, short):
    """Φ = π L · A of its icosphere, whose vertices lie on the sphere: A is short of 4πr² by
    the shares shapes.sphere and scenes/README.md state (to two digits)."""
    vertices, faces = sphere(np.array([1.0, -2.0, 0.5]), 0.3, subdivisions)
    vpls = area_light_vpls(_triangles(vertices, faces), RADIANCE, 500, np.random.default_rng(0))
    ratio = vpls.flux().sum(axis=0) / (np.pi * RADIANCE * 4 * np.pi * 0.3**2)
    np.testing.assert_allclose(1 - ratio, short, rtol=0.05)


@pytest.mark.parametrize("name", EMITTERS)
def test_area_vpls_lie_on_the_emitter_with_its_face_normals(name):
    tri = EMITTERS[name]
    vpls = area_light_vpls(tri, RADIANCE, 2000, np.random.default_rng(3))
    p = vpls.position.astype(np.float64)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    normal = np.cross(e1, e2)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    # Barycentrics of every VPL in every triangle's plane (least squares on the edges).
    rel = p[:, None] - tri[None, :, 0]
    gram = np.stack([np.stack([np.sum(e1 * e1, 1), np.sum(e1 * e2, 1)], -1),
                     np.stack([np.sum(e1 * e2, 1), np.sum(e2 * e2, 1)], -1)], -2)
    rhs = np.stack([np.sum(rel * e1, -1), np.sum(rel * e2, -1)], -1)
    uv = np.linalg.solve(gram[None], rhs[..., None])[..., 0]
    height = np.abs(np.sum(rel * normal[None], -1))
    # float32 positions of coordinates <= 2 m: ~2.4e-7 m; 1e-6 allows a few ulps.
    inside = (height < 1e-6) & np.all(uv > -1e-5, -1) & (uv.sum(-1) < 1 + 1e-5)
    assert np.all(inside.any(axis=1)), f"{np.sum(~inside.any(axis=1))} VPLs off the emitter"
    host = np.argmax(inside, axis=1)
    np.testing.assert_allclose(vpls.normal, normal[host], atol=1e-6)  # unit float32 vectors
    if name == "box":  # emitters emit on the side of their face normals: outward for a box
        assert np.all(np.sum(vpls.normal * (p - tri.reshape(-1, 3).mean(axis=0)), axis=1) > 0)
    # Stratified over the area: each triangle's share of the VPLs is its share of the area.
    # A Kronecker sequence picks triangles; its discrepancy keeps every count within a few
    # units of N·A_t/A (measured: <= 2), where independent samples would be off by ~sqrt(N·p).
    counts = np.bincount(host, minlength=len(tri))
    np.testing.assert_allclose(counts, 2000 * _area(tri) / _area(tri).sum(), atol=4)


def test_area_vpls_are_deterministic_per_seed():
    tri = EMITTERS["soup"]
    a = area_light_vpls(tri, RADIANCE, 500, np.random.default_rng(42))
    b = area_light_vpls(tri, RADIANCE, 500, np.random.default_rng(42))
    c = area_light_vpls(tri, RADIANCE, 500, np.random.default_rng(43))
    for field in ("kind", "position", "normal", "intensity"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert np.mean(np.any(a.position != c.position, axis=1)) > 0.99


SCENE = """
[camera]
position = [0, -3, 1]
look_at = [0, 0, 0.5]
up = [0, 0, 1]
[materials.grey]
diffuse = 0.5
[[meshes]]
shape = "quad"
corners = [[-2,-2,0],[2,-2,0],[2,2,0],[-2,2,0]]
material = "grey"
[[lights]]
type = "point"
position = [0.1, 0.2, 1.5]
intensity = [1, 2, 3]
[[lights]]
type = "point"
position = [-1, 0.5, 0.7]
intensity = 4
[[lights]]
type = "directional"
direction = [1, 2, 2]
irradiance = [0.5, 0.25, 0.125]
[[lights]]
type = "area"
shape = "quad"
corners = [[-0.5,-0.5,1.9],[-0.5,0.5,1.9],[0.5,0.5,1.9],[0.5,-0.5,1.9]]
radiance = 2
vpls = 300
[[lights]]
type = "area"
shape = "box"
min = [1.0, 1.0, 0.2]
max = [1.2, 1.3, 0.4]
radiance = [1, 0, 0]
vpls = 50
"""


def test_scene_vpls_point_directional_one_to_one_and_seeded(tmp_path):
    file = tmp_path / "lights.toml"
    file.write_text(SCENE)
    scene = load_scene(file)
    vpls = scene.vpls(seed=3)
    assert vpls.counts() == {"omni": 2, "oriented": 350, "directional": 1, "indirect": 0}
    omni = vpls.kind == OMNI
    np.testing.assert_array_equal(vpls.position[omni], np.float32([[0.1, 0.2, 1.5], [-1, 0.5, 0.7]]))
    np.testing.assert_array_equal(vpls.intensity[omni], np.float32([[1, 2, 3], [4, 4, 4]]))
    d = vpls.kind == DIRECTIONAL
    np.testing.assert_allclose(vpls.position[d], [[1 / 3, 2 / 3, 2 / 3]], rtol=1e-6)  # normalised
    np.testing.assert_array_equal(vpls.intensity[d], np.float32([[0.5, 0.25, 0.125]]))
    ori = vpls.intensity[vpls.kind == ORIENTED].astype(np.float64)
    box_area = 2 * (0.2 * 0.3 + 0.2 * 0.2 + 0.3 * 0.2)
    np.testing.assert_allclose(ori.sum(axis=0), [2 * 1 + box_area, 2, 2], rtol=1e-6)

    again = load_scene(file)  # a fresh scene: no cache shared
    same = generate_vpls(again, seed=3)
    other = generate_vpls(again, seed=4)
    for field in ("kind", "position", "normal", "intensity"):
        np.testing.assert_array_equal(getattr(vpls, field), getattr(same, field))
    np.testing.assert_array_equal(vpls.position[omni | d], other.position[omni | d])  # not sampled
    assert np.mean(np.any(vpls.position[~(omni | d)] != other.position[~(omni | d)], axis=1)) > 0.99


def test_a_scenes_vpls_and_light_trees_are_read_only(tmp_path):
    """Renders reuse a scene's VPLs with light trees whose clusters hold their VPLs' summed
    intensity, packed once for the core: an edit in place (intensity *= 2) would leave the
    trees or their packing stale, and Lightcuts would then disagree with brute force without
    an error. The edit is refused instead."""
    file = tmp_path / "lights.toml"
    file.write_text(SCENE)
    scene = load_scene(file)
    vpls = scene.vpls(seed=3)
    trees = scene.light_trees(seed=3)
    arrays = [getattr(vpls, f) for f in ("kind", "position", "normal", "intensity")]
    arrays += [a for tree in trees for a in vars(tree).values() if isinstance(a, np.ndarray)]
    assert len(arrays) == 4 + 8 * len(trees) and len(trees) == 3
    for a in arrays:
        with pytest.raises(ValueError, match="read-only"):
            a[0] = 0
    assert scene.vpls(seed=3) is vpls and scene.light_trees(seed=3) is trees


# --------------------------------------------------------------------------- environment maps
def random_envmap(layout: str, seed: int = 0, vpls: int = 4000) -> EnvironmentMap:
    """A 32×64 map of log-normal radiance with a black band and a bright sun-like patch."""
    rng = np.random.default_rng(seed)
    radiance = np.exp(rng.normal(0, 1, (32, 64, 3))).astype(np.float32)
    radiance[20:24] = 0  # black texels carry no energy and get no VPL
    radiance[5:7, 10:12] *= 500
    return EnvironmentMap(radiance, rotation_matrix([20, -35, 110]), layout, vpls)


@pytest.mark.parametrize("layout", ["pbrt", "y-up"])
def test_texel_solid_angles_sum_to_4pi(layout):
    env = random_envmap(layout)
    dirs, omega = env.texel_directions()
    assert dirs.shape == (32 * 64, 3) and omega.shape == (32 * 64,)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1, rtol=1e-12)
    np.testing.assert_allclose(omega.sum(), 4 * np.pi, rtol=1e-12)
    # Each texel: Δφ·(cos θ0 − cos θ1) ≈ sin θ_centre Δθ Δφ (midpoint rule, O(Δθ²) relative).
    theta = np.repeat((np.arange(32) + 0.5) * np.pi / 32, 64)
    np.testing.assert_allclose(omega, np.sin(theta) * (np.pi / 32) * (2 * np.pi / 64), rtol=1e-3)
    # The lookup inverts the texel directions: each centre finds its own texel.
    np.testing.assert_array_equal(env.lookup(dirs), env.radiance.reshape(-1, 3))


@pytest.mark.parametrize("layout", ["pbrt", "y-up"])
@pytest.mark.parametrize("count", [1, 100, 4000, 5000])
def test_envmap_vpls_conserve_energy(layout, count):
    env = random_envmap(layout)
    dirs, omega = env.texel_directions()
    total = (env.radiance.reshape(-1, 3).astype(np.float64) * omega[:, None]).sum(axis=0)
    vpls = envmap_vpls(env, count)
    assert len(vpls) == count and np.all(vpls.kind == DIRECTIONAL)
    # Exact partition in float64, stored in float32: ~1e-7 relative.
    np.testing.assert_allclose(vpls.intensity.astype(np.float64).sum(axis=0), total, rtol=1e-6)
    np.testing.assert_allclose(vpls.flux().sum(axis=0), total, rtol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(vpls.position, axis=1), 1, atol=1e-6)
    # Equal luminance per VPL (the partition cuts the luminance·Ω run into equal pieces).
    y = color.luminance(vpls.intensity.astype(np.float64))
    np.testing.assert_allclose(y, color.luminance(total) / count, rtol=1e-5)
    assert np.all(np.isfinite(vpls.position))


@pytest.mark.parametrize("layout", ["pbrt", "y-up"])
def test_envmap_vpls_preserve_irradiance_on_planes(layout):
    """Σ_k E_k max(0, n·ω_k) ≈ Σ_texels L Ω max(0, n·ω_t) for random planes: the VPLs point
    where the map's energy is. The only error is the partition's: pieces straddling a plane's
    horizon, and pieces spanning texels of different colours (their one direction is the
    luminance-weighted mean). Measured at 4000 VPLs over this 2048-texel map, 200 planes:
    luminance 4.3e-4, per channel 2.3e-3 (both fall ~4× per 4× VPLs); tolerances ~4.5× that.
    A VPL set pointing elsewhere (an unrotated map, a flipped axis) is off by 100–360%."""
    env = random_envmap(layout)
    dirs, omega = env.texel_directions()
    energy = env.radiance.reshape(-1, 3).astype(np.float64) * omega[:, None]
    vpls = envmap_vpls(env, 4000)
    normals = np.random.default_rng(1).normal(size=(200, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    exact = np.maximum(0, normals @ dirs.T) @ energy
    got = np.maximum(0, normals @ vpls.position.astype(np.float64).T) @ vpls.intensity.astype(np.float64)
    np.testing.assert_allclose(color.luminance(got), color.luminance(exact), rtol=2e-3)
    np.testing.assert_allclose(got, exact, rtol=1e-2)


def test_black_envmap_is_rejected():
    env = EnvironmentMap(np.zeros((8, 16, 3), np.float32), np.eye(3), "pbrt", 10, "black")
    with pytest.raises(ValueError, match="'black' is black"):
        envmap_vpls(env, 10)


# --------------------------------------------------------------------------- indirect VPLs
I_LIGHT, H_LIGHT, H_CEIL, RHO, HALF = 3.0, 1.0, 2.0, 0.6, 4.0
LIGHT = np.array([0.3, 0.2, H_LIGHT])
INDIRECT_SCENE = f"""
[camera]
position = [0, 0, 1.5]
look_at = [0, 0, 0]
up = [0, 1, 0]
[materials.floor]
diffuse = {RHO}
[materials.black]
diffuse = 0
[[meshes]]
shape = "quad"
corners = [[-{HALF},-{HALF},0],[{HALF},-{HALF},0],[{HALF},{HALF},0],[-{HALF},{HALF},0]]
material = "floor"
[[meshes]]
shape = "quad"
corners = [[-{HALF},-{HALF},{H_CEIL}],[-{HALF},{HALF},{H_CEIL}],[{HALF},{HALF},{H_CEIL}],[{HALF},-{HALF},{H_CEIL}]]
material = "black"
[[lights]]
type = "point"
position = {LIGHT.tolist()}
intensity = {I_LIGHT}
"""


def rectangle_solid_angle(x0, x1, y0, y1, h):
    """Solid angle of the rectangle [x0, x1]×[y0, y1] at distance h below the origin
    (inclusion–exclusion of corner rectangles: Ω = atan(xy / (h √(x²+y²+h²))))."""
    def corner(x, y):
        return np.sign(x) * np.sign(y) * np.arctan(abs(x * y) / (h * np.sqrt(x * x + y * y + h * h)))
    return corner(x1, y1) - corner(x0, y1) - corner(x1, y0) + corner(x0, y0)


def one_bounce_irradiance_quadrature(receiver, m=2000):
    """Irradiance at `receiver` (facing −z) from the floor lit by the point light: midpoint
    rule on an m×m grid of ∫ L_floor(y) cos_y cos_x / r² dA, L_floor = ρ/π · I cos θ / d².
    The integrand is smooth (every distance ≥ 1 m): m = 1000 and 2000 agree to 2e-8 relative."""
    g = (np.arange(m) + 0.5) / m * 2 * HALF - HALF
    x, y = np.meshgrid(g, g, indexing="ij")
    d2 = (LIGHT[0] - x) ** 2 + (LIGHT[1] - y) ** 2 + H_LIGHT**2
    radiance = RHO / np.pi * I_LIGHT * (H_LIGHT / np.sqrt(d2)) / d2
    r2 = (receiver[0] - x) ** 2 + (receiver[1] - y) ** 2 + receiver[2] ** 2
    cos = receiver[2] / np.sqrt(r2)  # the same at both ends: floor and receiver are parallel
    return float(np.sum(radiance * cos * cos / r2) * (2 * HALF / m) ** 2)


def test_indirect_vpls_match_one_bounce_quadrature(tmp_path):
    file = tmp_path / "floor.toml"
    file.write_text(INDIRECT_SCENE)
    scene = load_scene(file)
    direct = scene.vpls(seed=0)
    count = 40000
    vpls = indirect_vpls(scene, direct, count, np.random.default_rng(1), max_bounces=1)
    assert len(vpls) == count and vpls.indirect == count and np.all(vpls.kind == ORIENTED)
    # Deposited on the floor only (the ceiling is black), normal facing the light's side.
    np.testing.assert_allclose(vpls.position[:, 2], 0, atol=1e-6)
    assert np.all(np.abs(vpls.position[:, :2]) <= HALF + 1e-6)
    np.testing.assert_array_equal(vpls.normal, np.broadcast_to(np.float32([0, 0, 1]), (count, 3)))
    intensity = vpls.intensity.astype(np.float64)
    np.testing.assert_array_equal(intensity, intensity[:1].repeat(count, 0))  # one light: equal weights
    # Each VPL has I = ρ Φ / (π P), Φ = 4π I_light the light's flux and P the paths traced.
    paths = 4 * I_LIGHT * RHO / intensity[0, 0]
    assert abs(paths - round(paths)) < 1e-3 * paths and paths > count
    paths = round(paths)

    # (1) Power: the floor reflects ρ × the flux it receives, I_light·Ω_floor (closed form).
    # Binomial: the relative standard error is sqrt((1 − p)/count), p = Ω/4π the hit rate.
    omega = rectangle_solid_angle(-HALF - LIGHT[0], HALF - LIGHT[0], -HALF - LIGHT[1], HALF - LIGHT[1], H_LIGHT)
    expected_power = RHO * I_LIGHT * omega
    power = vpls.flux().sum(axis=0)
    p_hit = omega / (4 * np.pi)
    np.testing.assert_allclose(count / paths, p_hit, rtol=4 * np.sqrt((1 - p_hit) / count))
    np.testing.assert_allclose(power, expected_power, rtol=4 * np.sqrt((1 - p_hit) / count))  # ~1.6%

    # (2) Irradiance at a downward-facing receiver on the ceiling from the VPLs,
    #     Σ I_k max(0, cos_k) max(0, cos_x) / r², against the quadrature.
    receiver = np.array([1.0, -0.5, H_CEIL])
    to = receiver - vpls.position.astype(np.float64)
    r2 = np.sum(to * to, axis=1)
    w = to / np.sqrt(r2)[:, None]
    term = intensity[:, 0] * np.maximum(0, np.sum(vpls.normal * w, axis=1)) * np.maximum(0, w[:, 2]) / r2
    estimate = term.sum()
    # The estimate is the mean over the P paths of P·term (zero for paths that missed):
    # its standard error comes from the sample itself.
    z = np.zeros(paths)
    z[:count] = term * paths
    standard_error = z.std(ddof=1) / np.sqrt(paths)
    reference = one_bounce_irradiance_quadrature(receiver)
    print(f"indirect: irradiance {estimate:.6f} vs quadrature {reference:.6f} "
          f"(err {estimate / reference - 1:+.2e}, standard error {standard_error / reference:.2e}); "
          f"power {power[0]:.5f} vs {expected_power:.5f} (err {power[0] / expected_power - 1:+.2e})")
    assert standard_error < 0.01 * reference  # measured 0.52%: the test has resolution
    assert abs(estimate - reference) < 4 * standard_error, (estimate, reference, standard_error)
    # measured: estimate/reference − 1 = −0.26%, 0.5 standard errors


def test_rectangle_solid_angle():
    """The closed form used above: the whole plane below a point is 2π; a tiny patch A/h²."""
    np.testing.assert_allclose(rectangle_solid_angle(-1e7, 1e7, -1e7, 1e7, 1.0), 2 * np.pi, rtol=1e-6)
    np.testing.assert_allclose(rectangle_solid_angle(0.5, 0.5001, -0.2, -0.1999, 2.0),
                               1e-8 * 2 / (0.25 + 0.04 + 4) ** 1.5, rtol=1e-3)  # A cos / r²


def test_subset_and_power():
    vpls = VPLSet.make([OMNI, ORIENTED, DIRECTIONAL], [[0, 0, 1], [1, 0, 0], [0, 1, 0]],
                       normal=[[0, 0, 0], [0, 0, -1], [0, 0, 0]], intensity=[[1, 1, 1], [2, 2, 2], [3, 3, 3]])
    picked = vpls.subset(np.array([False, True, True]))
    assert len(picked) == 2 and list(picked.kind) == [ORIENTED, DIRECTIONAL] and picked.indirect == 0
    np.testing.assert_array_equal(picked.intensity, vpls.intensity[1:])
    assert vpls.subset([2, 0]).position.flags.c_contiguous
    # grey light: Y(I) = I; omni 4πI, oriented πI, directional E·πR²
    np.testing.assert_allclose(vpls.power(2.0), [4 * np.pi, 2 * np.pi, 3 * np.pi * 4], rtol=1e-6)
