"""Small random scenes as TOML text (scenes/README.md's format), for tests that sweep what
no built-in scene covers: random triangles and boxes over a floor, diffuse and glossy
materials (Blinn exponents 1 to 300), point, area, directional and environment lights,
indirect VPLs with and without the ``min_distance`` clamp, and three levels of occlusion.
``random_scene(seed)`` is the same text for the same seed."""

from __future__ import annotations

import numpy as np

OCCLUSION = ("none", "some", "heavy")


def _list(v) -> str:
    return "[" + ", ".join(f"{float(x):.6g}" for x in np.ravel(v)) + "]"


def random_scene(seed: int, width: int = 32, height: int = 24) -> str:
    rng = np.random.default_rng(seed)
    occlusion = OCCLUSION[seed % 3]
    kinds = [k for k in ("point", "area", "directional", "envmap") if rng.random() < 0.6] or ["area"]
    eye = np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(1.5, 4)])
    look = [rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 0.3]
    out = [f"[camera]\nposition = {_list(eye)}\nlook_at = {_list(look)}\nup = [0, 0, 1]\n"
           f"fov_deg = {rng.uniform(35, 70):.3f}\nwidth = {width}\nheight = {height}\n"]
    materials = 4
    for i in range(materials):
        kd = rng.uniform(0.05, 0.9, 3)
        text = f"[materials.m{i}]\ndiffuse = {_list(kd)}\n"
        if rng.random() < 0.5:
            ks = rng.uniform(0.05, 0.6, 3) * (1 - kd.max() * 0.5)
            text += f"specular = {_list(ks)}\nexponent = {float(rng.choice([1, 5, 20, 80, 300])):.1f}\n"
        out.append(text)
    out.append('[[meshes]]\nshape = "quad"\ncorners = [[-4,-4,0],[4,-4,0],[4,4,0],[-4,4,0]]\nmaterial = "m0"\n')
    triangles = {"none": 0, "some": 6, "heavy": 40}[occlusion]
    if triangles:
        centre = rng.uniform([-1.5, -1.5, 0.2], [1.5, 1.5, 1.8], (triangles, 1, 3))
        size = 0.6 if occlusion == "some" else 0.35
        v = (centre + rng.normal(0, size, (triangles, 3, 3))).reshape(-1, 3)
        faces = np.arange(3 * triangles).reshape(-1, 3)
        out.append(f'[[meshes]]\nshape = "triangles"\nvertices = [{", ".join(_list(p) for p in v)}]\n'
                   f'faces = [{", ".join(str(f.tolist()) for f in faces)}]\n'
                   f'material = "m{rng.integers(1, materials)}"\n')
    for _ in range(int(rng.integers(1, 3))):
        lo = rng.uniform([-1.5, -1.5, 0], [1.0, 1.0, 0.3])
        hi = lo + rng.uniform(0.2, 0.8, 3)
        out.append(f'[[meshes]]\nshape = "box"\nmin = {_list(lo)}\nmax = {_list(hi)}\n'
                   f'material = "m{rng.integers(0, materials)}"\n')
    if rng.random() < 0.5:
        out.append(f'[[meshes]]\nshape = "sphere"\ncenter = {_list(rng.uniform([-1, -1, 0.4], [1, 1, 1.2]))}\n'
                   f'radius = {rng.uniform(0.15, 0.4):.3f}\nsubdivisions = 2\nmaterial = "m{rng.integers(0, materials)}"\n')
    if "point" in kinds:
        for _ in range(int(rng.integers(1, 6))):
            out.append(f'[[lights]]\ntype = "point"\nposition = {_list(rng.uniform([-2, -2, 1.0], [2, 2, 3.0]))}\n'
                       f"intensity = {_list(rng.uniform(0.5, 5, 3))}\n")
    if "area" in kinds:
        c = rng.uniform([-1, -1, 2.2], [1, 1, 2.8])
        a, b = rng.uniform(0.2, 0.7), rng.uniform(0.2, 0.7)
        corners = [c + [-a, -b, 0], c + [-a, b, 0], c + [a, b, 0], c + [a, -b, 0]]  # facing down
        out.append(f'[[lights]]\ntype = "area"\nshape = "quad"\ncorners = [{", ".join(_list(p) for p in corners)}]\n'
                   f"radiance = {_list(rng.uniform(2, 10, 3))}\nvpls = {int(rng.integers(50, 400))}\n"
                   f"transform = {{ rotate_deg = {_list(rng.uniform(-25, 25, 3))} }}\n")
    if "directional" in kinds:
        d = rng.normal(size=3)
        d[2] = abs(d[2]) + 0.3
        out.append(f'[[lights]]\ntype = "directional"\ndirection = {_list(d / np.linalg.norm(d))}\n'
                   f"irradiance = {_list(rng.uniform(0.5, 3, 3))}\n")
    if "envmap" in kinds:
        out.append(f'[[lights]]\ntype = "envmap"\nradiance = {_list(rng.uniform(0.1, 0.6, 3))}\n'
                   f"vpls = {int(rng.integers(64, 400))}\n")
    indirect = int(rng.integers(50, 300)) if rng.random() < 0.4 else 0
    clamp = 0.0 if indirect == 0 or rng.random() < 0.3 else float(rng.choice([0.02, 0.1]))
    out.append(f"[render]\nindirect_vpls = {indirect}\nmin_distance = {clamp}\nseed = {int(rng.integers(0, 1000))}\n")
    return "\n".join(out)
