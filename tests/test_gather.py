"""Camera rays and gather points against hand-derived expectations: the camera convention
(image x along forward × up, row 0 at the top, rays through pixel centres), shading with
interpolated vertex normals, and emitters seen directly.

The expected images come from closed forms evaluated at hit points this file computes
itself (its own pixel rays and ray–plane / ray–triangle intersections, not Camera.rays or
embree), so a mirrored, flipped or shifted image, or lost normals, cannot pass.
"""

from __future__ import annotations

import numpy as np
import pytest

from coherent_lightcuts import render
from coherent_lightcuts.gather import _barycentrics, camera_hits
from coherent_lightcuts.visibility import Tracer
from scene_text import load_toml

METHODS = ["brute", "lightcuts", "coherent"]


def pixel_rays(position, right, up, forward, fov_deg: float, width: int, height: int):
    """Origins and unit directions (h*w, 3) of the rays through the pixel centres, row 0 at
    the top, column 0 at the left, for a camera whose right (= forward × up), up and
    forward world axes are given: pixel (r, c) looks along
    forward + (2(c + ½)/w − 1)·tan(fov/2)·(w/h)·right + (1 − 2(r + ½)/h)·tan(fov/2)·up."""
    t = np.tan(np.radians(fov_deg) / 2)
    c, r = np.meshgrid(np.arange(width), np.arange(height))
    sx = (2 * (c + 0.5) / width - 1) * t * width / height
    sy = (1 - 2 * (r + 0.5) / height) * t
    d = np.asarray(forward, float) + sx[..., None] * np.asarray(right, float) + sy[..., None] * np.asarray(up, float)
    d = d.reshape(-1, 3)
    return np.broadcast_to(np.asarray(position, float), d.shape), d / np.linalg.norm(d, axis=1, keepdims=True)


# ----------------------------------------------------------------------------- camera
QUADRANTS = {  # albedo of the quadrant (sign of the first, sign of the second in-plane axis)
    (+1, +1): [0.8, 0.1, 0.1], (-1, +1): [0.1, 0.8, 0.1], (-1, -1): [0.1, 0.1, 0.8], (+1, -1): [0.7, 0.7, 0.7]}

#: Two cameras, each with its world right / up / forward axes worked out by hand:
#: (0, 0, -1) × (0, 1, 0) = (1, 0, 0);  (1, 0, 0) × (0, 0, 1) = (0, -1, 0).
CAMERAS = {
    "down the -z axis, up +y": dict(position=[0, 0, 4], look_at=[0, 0, 0], up=[0, 1, 0],
                                    right=[1, 0, 0], true_up=[0, 1, 0], forward=[0, 0, -1], plane=(2, 0.0)),
    "along +x, up +z": dict(position=[-4, 0, 0], look_at=[0, 0, 0], up=[0, 0, 1],
                            right=[0, -1, 0], true_up=[0, 0, 1], forward=[1, 0, 0], plane=(0, 0.0)),
}


def quadrant_scene(cam: dict, fov: float, width: int, height: int) -> str:
    """Four coloured quadrants on the plane facing the camera (in-plane axes: the camera's
    right and up), lit head-on by a directional light of irradiance π: L = ρ exactly."""
    right, up, back = (np.array(cam[k], float) for k in ("right", "true_up", "forward"))
    text = (f"[camera]\nposition = {cam['position']}\nlook_at = {cam['look_at']}\nup = {cam['up']}\n"
            f"fov_deg = {fov}\nwidth = {width}\nheight = {height}\n")
    for k, ((sr, su), rho) in enumerate(QUADRANTS.items()):
        text += f"[materials.q{k}]\ndiffuse = {rho}\n"
        a, b = sr * right * 5, su * up * 5  # the quadrant spans 0..a along right, 0..b along up
        corners = [0 * a, a, a + b, b] if sr * su > 0 else [0 * a, b, a + b, a]  # facing the camera
        text += (f'[[meshes]]\nshape = "quad"\ncorners = {[list(map(float, c)) for c in corners]}\n'
                 f'material = "q{k}"\n')
    return text + f'[[lights]]\ntype = "directional"\ndirection = {(-back).tolist()}\nirradiance = {np.pi}\n'


@pytest.mark.parametrize("name", CAMERAS)
@pytest.mark.parametrize("method", METHODS)
def test_image_x_runs_along_forward_cross_up_and_row_0_is_the_top(tmp_path, name, method):
    cam = CAMERAS[name]
    width, height, fov = 8, 6, 40.0
    scene = load_toml(tmp_path, quadrant_scene(cam, fov, width, height))
    image = render(scene, method, workers=1).image
    rows, cols = np.divmod(np.arange(width * height), width)
    expected = np.array([QUADRANTS[(1 if c >= width // 2 else -1, 1 if r < height // 2 else -1)]
                         for r, c in zip(rows, cols)]).reshape(height, width, 3)
    np.testing.assert_allclose(image, expected, rtol=1e-5)
    # Pixel centres: the gather points lie where the hand-derived rays meet the plane.
    origin, direction = pixel_rays(cam["position"], cam["right"], cam["true_up"], cam["forward"], fov, width, height)
    axis, offset = cam["plane"]
    t = (offset - origin[:, axis]) / direction[:, axis]
    points, _ = camera_hits(scene, Tracer(scene.geometry.vertices, scene.geometry.faces))
    np.testing.assert_array_equal(points.pixel, np.arange(width * height))
    np.testing.assert_allclose(points.position, origin + t[:, None] * direction, atol=2e-6)


# ----------------------------------------------------------------------------- smooth shading
#: A square folded along its diagonal A–C into a ridge (C raised; the quad's triangles are
#: A B C and C D A): its two faces have different normals, so interpolated normals vary.
A, B, C, D = (np.array(v, float) for v in ([-1, -1, 0], [1, -1, 0], [1, 1, 0.6], [-1, 1, 0]))
RHO = np.array([0.6, 0.5, 0.4])
LIGHT = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])


def ridge_scene(smooth: bool) -> str:
    return f"""
[camera]
position = [0, 0, 5]
look_at = [0, 0, 0]
up = [0, 1, 0]
fov_deg = 28
width = 24
height = 24
[materials.m]
diffuse = {RHO.tolist()}
[[meshes]]
shape = "quad"
corners = {[v.tolist() for v in (A, B, C, D)]}
material = "m"
smooth = {str(smooth).lower()}
[[lights]]
type = "directional"
direction = {LIGHT.tolist()}
irradiance = {np.pi}
"""


def ridge_closed_form(smooth: bool) -> np.ndarray:
    """(24·24, 3) radiance ρ · max(0, n·l) (E = π) at each pixel's hit point, with n the
    unit area-weighted vertex normals interpolated barycentrically and normalised (smooth),
    or the face normal; 0 where the ray misses. The ridge is convex: nothing shadows it."""
    faces = [(A, B, C), (C, D, A)]
    cross = [np.cross(q - p, r - p) for p, q, r in faces]  # 2·area times the unit normal
    unit = lambda v: v / np.linalg.norm(v)  # noqa: E731
    vertex_normal = {"A": unit(cross[0] + cross[1]), "B": unit(cross[0]), "C": unit(cross[0] + cross[1]),
                     "D": unit(cross[1])}
    vn = [[vertex_normal[k] for k in "ABC"], [vertex_normal[k] for k in "CDA"]]
    origin, d = pixel_rays([0, 0, 5], [1, 0, 0], [0, 1, 0], [0, 0, -1], 28.0, 24, 24)
    out, hits = np.zeros((len(d), 3)), np.zeros(len(d), int)
    for (p, q, r), normals, n_face in zip(faces, vn, cross):
        e1, e2 = q - p, r - p  # Möller–Trumbore
        h = np.cross(d, e2)
        a = h @ e1
        s = origin - p
        u = np.einsum("ij,ij->i", s, h) / a
        v = np.einsum("ij,ij->i", d, np.cross(s, e1)) / a
        hit = (u >= 0) & (v >= 0) & (u + v <= 1)
        bary = np.stack([1 - u - v, u, v], axis=1)
        n = bary @ np.array(normals) if smooth else np.broadcast_to(n_face, (len(d), 3))
        n = n / np.linalg.norm(n, axis=1, keepdims=True)
        out[hit] = RHO * np.maximum(0.0, n[hit] @ LIGHT)[:, None]
        hits += (u >= -1e-5) & (v >= -1e-5) & (u + v <= 1 + 1e-5)  # (float32 may see the other face)
    return out, hits > 1


@pytest.mark.parametrize("method", METHODS)
def test_smooth_shading_interpolates_the_vertex_normals(tmp_path, method):
    image = render(load_toml(tmp_path, ridge_scene(smooth=True)), method, workers=1).image.reshape(-1, 3)
    (smooth, _), (flat, on_edge) = ridge_closed_form(smooth=True), ridge_closed_form(smooth=False)
    hit = smooth.max(axis=1) > 0
    assert hit.sum() > 200
    np.testing.assert_allclose(image, smooth, rtol=1e-4, atol=1e-6)  # continuous across the edge A–C
    assert np.abs(smooth - flat)[hit].max() > 0.05  # the interpolation matters here
    flat_image = render(load_toml(tmp_path, ridge_scene(smooth=False)), method, workers=1).image.reshape(-1, 3)
    np.testing.assert_allclose(flat_image[~on_edge], flat[~on_edge], rtol=1e-4, atol=1e-6)  # either face on it


# ----------------------------------------------------------------------------- emitters seen
EMITTERS = """
[camera]
position = [0, 0, 5]
look_at = [0, 0, 0]
up = [0, 1, 0]
fov_deg = 50
width = 20
height = 20
[materials.floor]
diffuse = 0.5
[[meshes]]
shape = "quad"
corners = [[-3, -3, 0], [3, -3, 0], [3, 3, 0], [-3, 3, 0]]
material = "floor"
[[lights]]
type = "area"
shape = "quad"
corners = [[-1.5, -0.5, 1], [-0.5, -0.5, 1], [-0.5, 0.5, 1], [-1.5, 0.5, 1]]
radiance = [3.0, 2.0, 1.0]
vpls = 16
[[lights]]
type = "area"
shape = "quad"
corners = [[0.5, -0.5, 1], [0.5, 0.5, 1], [1.5, 0.5, 1], [1.5, -0.5, 1]]
radiance = 5.0
vpls = 16
"""


@pytest.mark.parametrize("method", METHODS)
def test_a_pixel_that_sees_an_emitter_shows_its_radiance_on_its_front_side_only(tmp_path, method):
    """The left quad faces the camera (+z): its pixels show L_e = (3, 2, 1) exactly (its
    surface is black: it reflects nothing). The right one faces the floor: from above, its
    back is black."""
    image = render(load_toml(tmp_path, EMITTERS), method, workers=1).image.reshape(-1, 3)
    origin, d = pixel_rays([0, 0, 5], [1, 0, 0], [0, 1, 0], [0, 0, -1], 50.0, 20, 20)
    x, y = (origin + ((1.0 - origin[:, 2]) / d[:, 2])[:, None] * d)[:, :2].T  # where rays cross z = 1
    inside = lambda x0, x1: (x > x0 + 0.05) & (x < x1 - 0.05) & (np.abs(y) < 0.45)  # noqa: E731
    front, back = inside(-1.5, -0.5), inside(0.5, 1.5)
    assert front.sum() >= 9 and back.sum() >= 9
    np.testing.assert_array_equal(image[front], np.broadcast_to(np.float32([3, 2, 1]), (front.sum(), 3)))
    np.testing.assert_array_equal(image[back], 0.0)
    floor = ~(inside(-1.6, -0.4) | inside(0.4, 1.6)) & (np.abs(y) > 0.6)
    assert image[floor].min() > 0  # the floor is lit by both


# ----------------------------------------------------------------------------- hits in float64
@pytest.mark.parametrize("scale", [1.0, 1e-10, 1e10])
def test_the_float64_hit_is_the_point_aimed_at(scale):
    """Rays aimed at known barycentric points of random triangles, from either side: the
    recomputed (u, v) are those points (review 21b: embree's float32 u, v went wrong on
    triangles of 1e-8 m); points beyond an edge land on it, and a triangle of no area (a
    zero determinant) keeps the u, v given."""
    rng = np.random.default_rng(3)
    k = 200
    tri = rng.normal(size=(k, 3, 3)) * scale
    w = rng.dirichlet([1, 1, 1], size=k)
    target = np.einsum("ij,ijk->ik", w, tri)
    origin = target + rng.normal(size=(k, 3)) * 3 * scale
    direction = (target - origin) / np.linalg.norm(target - origin, axis=1, keepdims=True)
    u, v = _barycentrics(origin, direction, tri, np.zeros(k, np.float32), np.zeros(k, np.float32))
    np.testing.assert_allclose(np.c_[u, v], w[:, 1:], atol=1e-9)
    # Aimed beyond the edge from vertex 1 to vertex 2 (u + v = 1.2 on its plane): onto that edge.
    outside = np.einsum("ij,ijk->ik", np.c_[-0.2 * np.ones(k), 0.6 * np.ones(k), 0.6 * np.ones(k)], tri)
    d = (outside - origin) / np.linalg.norm(outside - origin, axis=1, keepdims=True)
    u, v = _barycentrics(origin, d, tri, np.zeros(k, np.float32), np.zeros(k, np.float32))
    np.testing.assert_allclose(np.c_[u, v], 0.5, atol=1e-9)
    flat = np.repeat(tri[:1, :1], 3, axis=1)  # three equal vertices
    assert _barycentrics(origin[:1], direction[:1], flat, np.float32([0.25]), np.float32([0.5])) == (0.25, 0.5)


def test_gather_points_of_a_tiny_scene_lie_on_its_surface(tmp_path):
    """A floor at z = 0 of a scene 4e-10 m across, seen obliquely: every gather point is on the
    floor where its pixel's ray meets it (embree's own barycentrics put them off it by up to
    a tenth of the scene at 1e-10: review 21b). At 64×48 some of embree's hits are off by less
    than a tenth of their distance and more than RAY_AGREEMENT: a looser agreement keeps
    them (a point half the scene off at 0.1: review 22b)."""
    s = 1e-10
    scene = load_toml(tmp_path, f"""
[camera]
position = [0.0, {-3 * s}, {2 * s}]
look_at = [0.0, 0.0, 0.0]
up = [0.0, 0.0, 1.0]
fov_deg = 40
width = 64
height = 48
[materials.white]
diffuse = 0.5
[[meshes]]
shape = "quad"
corners = [[{-2 * s}, {-2 * s}, 0.0], [{2 * s}, {-2 * s}, 0.0], [{2 * s}, {2 * s}, 0.0], [{-2 * s}, {2 * s}, 0.0]]
material = "white"
[[lights]]
type = "point"
position = [0.0, 0.0, {s}]
intensity = 1e-20
""")
    points, _ = camera_hits(scene, Tracer(scene.geometry.vertices, scene.geometry.faces))
    origin, direction = scene.camera.rays()
    o, d = origin[points.pixel], direction[points.pixel]
    expected = o - (o[:, 2] / d[:, 2])[:, None] * d  # the ray meets z = 0
    assert len(points) > 100
    np.testing.assert_allclose(points.position, expected, rtol=0, atol=1e-6 * s)


# ----------------------------------------------------------------------------- shading normals
# Gather points' shading normals on a smooth mesh whose triangles have a distinct vertex
# normal at every corner, against normals interpolated by hand.
#
# (tests/test_gather.py's ridge is a quad: its triangles A B C and C D A put the diagonal's
# two vertices, whose normals are equal, at corners 0 and 2 of both, so a swap of those two
# barycentric weights, or any error that pairs weight 0 with corner 2, cannot show there.)
#
# A tall four-sided tent seen from low on one side: near its apex the interpolated normal
# leans toward the apex's vertical normal and so away from a viewer below it, while the face
# itself faces the viewer. The shading normal must then be flipped on its own (gather.py: "unit
# shading normal facing the viewer"), not with the geometric normal. (review 22b)
TENT_APEX = np.array([0.0, 0.0, 3.0])
TENT_BASE = np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]])
#: The four sides, counter-clockwise seen from outside; the apex is a different corner of each.
TENT_FACES = [(TENT_BASE[0], TENT_BASE[1], TENT_APEX), (TENT_APEX, TENT_BASE[1], TENT_BASE[2]), (TENT_BASE[3], TENT_APEX, TENT_BASE[2]), (TENT_BASE[3], TENT_BASE[0], TENT_APEX)]
TENT_CAMERA = dict(position=[0.4, -5.0, 0.5], look_at=[0.0, 0.0, 1.8], up=[0.0, 0.0, 1.0], fov_deg=40.0, width=40, height=40)


def tent_obj() -> str:
    vertices = [*TENT_BASE, TENT_APEX]
    index = {tuple(v): i + 1 for i, v in enumerate(vertices)}
    lines = [f"v {v[0]} {v[1]} {v[2]}" for v in vertices]
    lines += ["f " + " ".join(str(index[tuple(p)]) for p in face) for face in TENT_FACES]
    return "\n".join(lines) + "\n"


def tent_scene() -> str:
    c = TENT_CAMERA
    return f"""
[camera]
position = {c['position']}
look_at = {c['look_at']}
up = {c['up']}
fov_deg = {c['fov_deg']}
width = {c['width']}
height = {c['height']}
[materials.m]
diffuse = [0.5, 0.5, 0.5]
[[meshes]]
file = "tent.obj"
material = "m"
smooth = true
[[lights]]
type = "directional"
direction = [0.0, -1.0, 1.0]
irradiance = 1.0
"""


def tent_pixel_rays():
    """The tent camera's rays through pixel centres, its axes from its definition."""
    c = TENT_CAMERA
    pos, target, up = (np.array(c[k], float) for k in ("position", "look_at", "up"))
    forward = (target - pos) / np.linalg.norm(target - pos)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    true_up = np.cross(right, forward)
    _, d = pixel_rays(pos, right, true_up, forward, c["fov_deg"], c["width"], c["height"])
    return pos, d


def tent_normals():
    """Per pixel: the hand-interpolated unit shading normal (area-weighted vertex normals,
    keyed by position), the face normal, and whether the hit is well inside a face."""
    vertex_normal = {}
    for p, q, r in TENT_FACES:
        cross = np.cross(q - p, r - p)
        for v in (p, q, r):
            vertex_normal[tuple(v)] = vertex_normal.get(tuple(v), 0) + cross
    vertex_normal = {v: n / np.linalg.norm(n) for v, n in vertex_normal.items()}  # unit, then interpolated
    origin, d = tent_pixel_rays()
    best = np.full(len(d), np.inf)
    shading, geo, inner = np.zeros((len(d), 3)), np.zeros((len(d), 3)), np.zeros(len(d), bool)
    for p, q, r in TENT_FACES:
        e1, e2 = q - p, r - p
        h = np.cross(d, e2)
        a = h @ e1
        s = origin - p
        u = (h @ s) / a  # Möller–Trumbore, in float64
        qv = np.cross(s, e1)
        v = (d @ qv) / a
        t = (e2 @ qv) / a
        hit = (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0) & (t < best)
        n = (1 - u - v)[:, None] * vertex_normal[tuple(p)] + u[:, None] * vertex_normal[tuple(q)] \
            + v[:, None] * vertex_normal[tuple(r)]
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        g = np.cross(e1, e2) / np.linalg.norm(np.cross(e1, e2))
        best[hit], shading[hit], geo[hit] = t[hit], n[hit], g
        inner[hit] = np.minimum(np.minimum(u, v), 1 - u - v)[hit] > 0.02
    return shading, geo, inner, np.isfinite(best), -d


def test_shading_normals_are_the_interpolated_vertex_normals_facing_the_viewer(tmp_path):
    (tmp_path / "tent.obj").write_text(tent_obj())
    scene = load_toml(tmp_path, tent_scene())
    points, _ = camera_hits(scene, Tracer(scene.geometry.vertices, scene.geometry.faces))
    shading, geo, inner, hit, wo = tent_normals()
    assert np.array_equal(np.sort(points.pixel), np.flatnonzero(hit))  # the same pixels see the tent
    k = points.pixel
    sel = inner[k]
    assert sel.sum() > 300
    # Facing the viewer: each flipped on its own side of wo.
    want = shading[k] * np.where(np.einsum("ij,ij->i", shading[k], wo[k]) >= 0, 1.0, -1.0)[:, None]
    want_geo = geo[k] * np.where(np.einsum("ij,ij->i", geo[k], wo[k]) >= 0, 1.0, -1.0)[:, None]
    np.testing.assert_allclose(points.normal[sel], want[sel], atol=2e-5)
    np.testing.assert_allclose(points.geo_normal[sel], want_geo[sel], atol=2e-5)
    assert np.all(np.einsum("ij,ij->i", points.normal, points.wo) >= -1e-6)
    # The case that matters is there: the interpolated normal faces away while the face does not.
    away = (np.einsum("ij,ij->i", shading[k], wo[k]) < -0.05) & (np.einsum("ij,ij->i", geo[k], wo[k]) > 0.05)
    assert (away & sel).sum() >= 10
