"""Mitsuba 3 as a peer: the same triangles, materials, camera rays and VPLs, rendered by
Mitsuba's ``direct`` integrator with emitter sampling in proportion to power.

Optional (``pip install "coherent_lightcuts[peers]"``), never imported by the renderer.
Mitsuba runs its ``llvm_ad_rgb`` variant, which JIT-compiles through LLVM: Dr.Jit picks
the system's ``libLLVM``, and the LLVM 15 of Debian 12 crashes it, so ``import_mitsuba``
points ``DRJIT_LIBLLVM_PATH`` at an LLVM >= 16 (Debian's ``libllvm19`` package) unless
the variable is already set.

What is mapped to what:

* triangles: one Mitsuba mesh per (material, smooth) group; smooth groups carry the
  scene's vertex normals, flat ones shade with the face normal, as ``gather.camera_hits``;
* materials: ``twosided`` ``diffuse`` with the albedo. Mitsuba's two-sided wrapper flips
  the shading frame toward the viewer, the convention of ``shading.hpp``. Glossy materials
  are refused: Mitsuba has no Torrance–Sparrow/Blinn model to match ours;
* VPLs: omni as ``point`` (I in W/sr), directional as ``directional`` (E in W/m², the
  direction reversed: Mitsuba's points along propagation), each with ``sampling_weight``
  = its power (``VPLSet.power``). Mitsuba has no point emitter with a cosine lobe, so the
  oriented VPLs go in one Python emitter (``VPLEmitter``) that picks one of them ∝ power;
  ``emitters="single"`` puts every VPL in that one emitter instead;
* camera: the scene's own rays through pixel centres (``Camera.rays``), handed to the
  integrator's ``sample``, so both renderers shade the same points. Emitters seen directly
  are hidden (``hide_emitters``): the error is measured on what the VPLs give.

Per light sample Mitsuba traces one shadow ray; each pass of the integrator takes
``per_pass`` light samples per pixel from one camera ray. Every emitter is a delta
emitter, so BSDF sampling could never hit one: ``bsdf_samples`` is 0.
"""

from __future__ import annotations

import glob
import os
import re
import time

import numpy as np

from .vpl import DIRECTIONAL, OMNI, ORIENTED, VPLSet

VARIANT = "llvm_ad_rgb"
#: The oldest LLVM accepted: 15 (Debian 12's default) crashes Dr.Jit, 19 is the one tested
#: here, 16–18 are newer than what crashes and untested.
MIN_LLVM = 16
LLVM_GLOBS = ("/usr/lib/*/libLLVM-[0-9]*.so*", "/usr/lib/llvm-[0-9]*/lib/libLLVM*.so*",
              "/usr/lib*/libLLVM-[0-9]*.so*", "/usr/local/lib/libLLVM-[0-9]*.so*")
_PLUGIN = "coherent_lightcuts_vpls"
_registered: dict = {}


def find_libllvm() -> str | None:
    """The newest libLLVM of version >= ``MIN_LLVM`` on this system, or None."""
    found = []
    for pattern in LLVM_GLOBS:
        for path in glob.glob(pattern):
            m = re.search(r"(?:llvm-|LLVM-|\.so\.)(\d+)", path)
            if m and int(m.group(1)) >= MIN_LLVM:
                found.append((int(m.group(1)), path))
    return max(found)[1] if found else None


def import_mitsuba(threads: int | None = None):
    """``(mitsuba, drjit)`` with the ``llvm_ad_rgb`` variant set and ``threads`` worker
    threads (None: Dr.Jit's default, every core). Raises ImportError saying what to install."""
    if threads is not None and (isinstance(threads, bool) or int(threads) != threads or threads < 1):
        raise ValueError(f"threads must be an integer >= 1, got {threads!r}")
    if "DRJIT_LIBLLVM_PATH" not in os.environ:
        lib = find_libllvm()
        if lib is None:
            raise ImportError(f"the Mitsuba peer needs LLVM >= {MIN_LLVM} for Mitsuba's {VARIANT} variant "
                              "(Debian: `apt install libllvm19`), or DRJIT_LIBLLVM_PATH set to a libLLVM.so")
        os.environ["DRJIT_LIBLLVM_PATH"] = lib
    try:
        import drjit as dr
        import mitsuba as mi
    except ImportError as e:
        raise ImportError('the Mitsuba peer needs Mitsuba 3: pip install "coherent_lightcuts[peers]"') from e
    mi.set_variant(VARIANT)
    if threads is not None:
        dr.set_thread_count(int(threads))
    return mi, dr


def _emitter_class(mi, dr):
    """The ``VPLEmitter`` class for the current variant (Mitsuba classes are per variant)."""
    if VARIANT in _registered:
        return _registered[VARIANT]

    class VPLEmitter(mi.Emitter):
        """Many VPLs of any kind in one emitter, one picked per sample ∝ ``weight``.

        A delta emitter: the direct integrator weighs its samples by 1 (no MIS) and traces
        one shadow ray to ``ds.p``; a directional VPL's ``ds.p`` is placed ``far`` metres
        away along its direction, outside the scene.
        """

        def __init__(self, props):
            mi.Emitter.__init__(self, props)
            self.m_flags = mi.EmitterFlags.DeltaPosition

        def set_vpls(self, vpls: VPLSet, weight: np.ndarray, far: float) -> None:
            self.kind = mi.UInt32(vpls.kind.astype(np.uint32))
            self.position = mi.Point3f(vpls.position.T)
            self.normal = mi.Vector3f(vpls.normal.T)
            self.intensity = mi.Color3f(vpls.intensity.T)
            self.distribution = mi.DiscreteDistribution(mi.Float(weight.astype(np.float32)))
            self.far = float(far)

        def sample_direction(self, it, sample, active=True):
            index = self.distribution.sample(sample.x, active)
            pmf = self.distribution.eval_pmf_normalized(index, active)
            kind = dr.gather(mi.UInt32, self.kind, index, active)
            p = dr.gather(mi.Point3f, self.position, index, active)
            n = dr.gather(mi.Vector3f, self.normal, index, active)
            intensity = dr.gather(mi.Color3f, self.intensity, index, active)
            directional = kind == DIRECTIONAL
            d = dr.select(directional, mi.Vector3f(p), p - it.p)
            dist2 = dr.squared_norm(d)
            dist = dr.sqrt(dist2)
            wi = d / dist
            cosine = dr.select(kind == ORIENTED, dr.maximum(0.0, -dr.dot(n, wi)), 1.0)
            ds = dr.zeros(mi.DirectionSample3f)
            ds.d = wi
            ds.dist = dr.select(directional, self.far, dist)
            ds.p = dr.select(directional, it.p + wi * self.far, p)
            ds.n = dr.select(directional, -wi, n)
            ds.time = it.time
            ds.pdf = pmf
            ds.delta = True
            ds.emitter = mi.EmitterPtr(self)
            geometric = dr.select(directional, 1.0, cosine / dist2)
            return ds, intensity * (geometric / pmf)

        def pdf_direction(self, it, ds, active=True):
            return mi.Float(0.0)  # delta: never hit by a BSDF sample

        def eval_direction(self, it, ds, active=True):
            return mi.Color3f(0.0)

        def eval(self, si, active=True):
            return mi.Color3f(0.0)

        def to_string(self):
            return "VPLEmitter"

    mi.register_emitter(_PLUGIN, lambda props: VPLEmitter(props))
    _registered[VARIANT] = VPLEmitter
    return VPLEmitter


class MitsubaPeer:
    """``scene`` with ``vpls`` as a Mitsuba scene, rendered through the scene's camera rays.

    emitters : "native" (point and directional plugins, oriented VPLs in a ``VPLEmitter``)
        or "single" (every VPL in one ``VPLEmitter``).
    threads : Dr.Jit worker threads (None: every core).
    """

    def __init__(self, scene, vpls: VPLSet, *, emitters: str = "native", threads: int | None = None):
        if emitters not in ("native", "single"):
            raise ValueError(f"emitters must be 'native' or 'single', got {emitters!r}")
        used = np.unique(scene.geometry.face_material)
        glossy = [scene.materials[m].name for m in used if scene.materials[m].glossy]
        if glossy:
            raise ValueError(f"the Mitsuba peer renders diffuse scenes only; {scene.name} has glossy "
                             f"materials {glossy} (use its -diffuse variant)")
        if scene.render.min_distance > 0:
            raise ValueError(f"{scene.name} clamps VPL distances (min_distance {scene.render.min_distance} m), which "
                             "Mitsuba's emitters cannot; compare a scene without the clamp (cornell-direct, say)")
        self.mi, self.dr = import_mitsuba(threads)
        self.scene = scene
        t0 = time.perf_counter()
        self._keep = []  # Python emitters, alive as long as the Mitsuba scene
        items = {"type": "scene", **self._meshes(), **self._emitters(vpls, emitters)}
        self.mi_scene = self.mi.load_dict(items)
        origins, directions = scene.camera.rays()
        self.rays = self.mi.RayDifferential3f(self.mi.Point3f(origins.T.astype(np.float32)),
                                              self.mi.Vector3f(directions.T.astype(np.float32)))
        self.time_load_s = time.perf_counter() - t0

    def _meshes(self) -> dict:
        mi, geo = self.mi, self.scene.geometry
        out = {}
        groups = np.stack([geo.face_material, geo.face_smooth.astype(np.int32)], axis=1)
        for material, smooth in np.unique(groups, axis=0):
            faces = geo.faces[(geo.face_material == material) & (geo.face_smooth == bool(smooth))]
            used, local = np.unique(faces, return_inverse=True)
            props = mi.Properties()
            albedo = [float(c) for c in self.scene.materials[material].diffuse]
            props["bsdf"] = mi.load_dict({"type": "twosided", "bsdf": {
                "type": "diffuse", "reflectance": {"type": "rgb", "value": albedo}}})
            name = f"mesh_{material}_{'smooth' if smooth else 'flat'}"
            mesh = mi.Mesh(name, len(used), len(faces), has_vertex_normals=bool(smooth),
                           has_vertex_texcoords=False, props=props)
            params = mi.traverse(mesh)
            params["vertex_positions"] = mi.Float(geo.vertices[used].astype(np.float32).ravel())
            params["faces"] = mi.UInt32(local.astype(np.uint32).ravel())
            if smooth:
                params["vertex_normals"] = mi.Float(geo.vertex_normals[used].astype(np.float32).ravel())
            params.update()
            out[name] = mesh
        return out

    def _emitters(self, vpls: VPLSet, mode: str) -> dict:
        power = vpls.power(0.5 * self.scene.diagonal)
        lit = power > 0  # a VPL of no power adds nothing, and Mitsuba refuses weights of 0
        out = {}
        if mode == "native":
            for j in np.flatnonzero(lit & (vpls.kind == OMNI)):
                out[f"omni_{j}"] = {"type": "point", "position": [float(v) for v in vpls.position[j]],
                                    "intensity": _rgb(vpls.intensity[j]), "sampling_weight": float(power[j])}
            for j in np.flatnonzero(lit & (vpls.kind == DIRECTIONAL)):
                out[f"directional_{j}"] = {"type": "directional",
                                           "direction": [-float(v) for v in vpls.position[j]],
                                           "irradiance": _rgb(vpls.intensity[j]),
                                           "sampling_weight": float(power[j])}
            rest = np.flatnonzero(lit & (vpls.kind == ORIENTED))
        else:
            rest = np.flatnonzero(lit)
        if len(rest):
            _emitter_class(self.mi, self.dr)
            emitter = self.mi.load_dict({"type": _PLUGIN, "sampling_weight": float(power[rest].sum())})
            emitter.set_vpls(vpls.subset(rest), power[rest], far=2.0 * self.scene.diagonal)
            self._keep.append(emitter)
            out["vpls"] = emitter
        if not out:
            raise ValueError(f"{self.scene.name}: no VPL emits power; nothing for Mitsuba to sample")
        return out

    def render(self, samples: int, *, per_pass: int = 8, seed: int = 0) -> tuple[np.ndarray, dict]:
        """Image (h, w, 3) float32 of ``samples`` light samples per pixel, and its statistics.

        ``samples`` is rounded up to whole passes of ``min(per_pass, samples)`` samples.
        ``time_render_s`` is the wall time of the passes, Mitsuba's kernel compilation
        included (Dr.Jit caches kernels, so a repeated render compiles nothing).
        """
        mi, dr = self.mi, self.dr
        if int(samples) < 1 or int(per_pass) < 1:
            raise ValueError(f"samples and per_pass must be >= 1, got {samples} and {per_pass}")
        per_pass = min(int(per_pass), int(samples))
        passes = -(-int(samples) // per_pass)
        integrator = mi.load_dict({"type": "direct", "emitter_samples": per_pass, "bsdf_samples": 0,
                                   "hide_emitters": True})
        cam = self.scene.camera
        n = cam.width * cam.height
        t0 = time.perf_counter()
        sampler = mi.load_dict({"type": "independent"})
        sampler.seed(seed, n)
        total = mi.Color3f(0.0)
        for _ in range(passes):
            value, _, _ = integrator.sample(self.mi_scene, sampler, self.rays)
            total += value
            sampler.advance()
            sampler.schedule_state()  # else the generator's state grows into the next kernel
            dr.eval(total)
        # The integrator weighs a delta emitter's samples by 1, not 1/emitter_samples
        # (direct.cpp: select(ds.delta, 1, mis * m_weight_lum)): a pass sums its samples,
        # and every emitter here is a delta emitter.
        image = np.asarray(total / (passes * per_pass)).T.reshape(cam.height, cam.width, 3).astype(np.float32)
        stats = {"time_render_s": time.perf_counter() - t0, "samples": passes * per_pass, "passes": passes,
                 "per_pass": per_pass, "time_load_s": self.time_load_s}
        return image, stats


def _rgb(value) -> dict:
    return {"type": "rgb", "value": [float(v) for v in value]}
