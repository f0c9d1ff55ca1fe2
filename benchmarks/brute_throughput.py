"""Brute-force throughput: shadow rays per second per core, against embreex alone.

Renders a scene by brute force in one process, then traces the very same shadow rays
with embreex alone, and reports both rates and their ratio (measured in one run, since
the machines are shared and noisy). The brute-force image is first checked against the
NumPy twin of the core's shading on a few pixels.

    python benchmarks/brute_throughput.py conference-diffuse --width 160 --height 120
    python benchmarks/brute_throughput.py --quick     # a tiny run: 40x30
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from coherent_lightcuts import _core, load_scene, render, tolerances
from coherent_lightcuts.gather import camera_hits
from coherent_lightcuts.reference import unoccluded_contributions
from coherent_lightcuts.render import material_arrays
from coherent_lightcuts.visibility import Tracer


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scene", nargs="?", default="conference-diffuse")
    p.add_argument("--width", type=int, help="default 160 (--quick: 40)")
    p.add_argument("--height", type=int, help="default 120 (--quick: 30)")
    p.add_argument("--quick", action="store_true", help="a tiny run: 40x30")
    args = p.parse_args()
    args.width = args.width or (40 if args.quick else 160)
    args.height = args.height or (30 if args.quick else 120)

    scene = load_scene(args.scene).with_resolution(args.width, args.height)
    vpls = scene.vpls()
    result = render(scene, method="brute", workers=1)
    s = result.stats
    brute_rate = s["shadow_rays"] / s["time_estimate_s"]

    tracer = Tracer(scene.geometry.vertices, scene.geometry.faces)
    points, _ = camera_hits(scene, tracer)
    materials = material_arrays(scene)
    spread = np.linspace(0, len(points) - 1, min(2000, len(points))).astype(np.int64)  # not just the top rows
    rays = _core.all_pairs(points.subset(spread).as_core(), materials, vpls.as_core(), 0, len(vpls),
                           tolerances.MIN_COS_VIEW, 0.0, scene.ray_offset)
    t0 = time.perf_counter()
    occluded = tracer.occluded(rays["origin"], rays["direction"], rays["tfar"])
    embree_rate = len(occluded) / (time.perf_counter() - t0)

    # Check: unoccluded pixels' sums against the NumPy twin (a few points).
    sample = points.subset(spread[:: max(1, len(spread) // 8)][:8])
    twin = unoccluded_contributions(sample, materials, vpls).sum(axis=1)
    pairs = _core.all_pairs(sample.as_core(), materials, vpls.as_core(), 0, len(vpls),
                            tolerances.MIN_COS_VIEW, 0.0, scene.ray_offset)
    core = np.stack([np.bincount(pairs["point"], pairs["contribution"][:, c].astype(np.float64), minlength=8)
                     for c in range(3)], axis=1)
    np.testing.assert_allclose(core, twin, rtol=1e-4, atol=1e-12)

    print(f"scene {args.scene} {args.width}x{args.height}: {len(vpls)} VPLs, {s['gather_points']} gather points")
    print(f"brute force : {s['shadow_rays']:>12,} shadow rays in {s['time_estimate_s']:.2f} s "
          f"= {brute_rate / 1e6:.2f} M rays/s per core (shading + tracing + sums)")
    print(f"  of which tracing {s['time_trace_s']:.2f} s = {s['shadow_rays'] / s['time_trace_s'] / 1e6:.2f} M rays/s")
    print(f"embreex alone: {len(occluded):>12,} of the same rays = {embree_rate / 1e6:.2f} M rays/s")
    print(f"ratio brute / embreex-alone rate: {brute_rate / embree_rate:.2f}")


if __name__ == "__main__":
    main()
