"""Every numerical tolerance of the package, with the reason for its value.

Distances are relative to the scene's bounding-box diagonal so that a 1 mm and a 10 km
scene behave alike (embree works in float32: about 6e-8 of the coordinate magnitude).
"""

#: Shadow-ray origins move this far along the geometric normal, times the scene diagonal,
#: and shadow rays stop this far short of their VPL. 1e-5 is ~170 float32 ulps of the
#: largest coordinate: far above embree's intersection error, far below any feature size.
RAY_OFFSET_RELATIVE = 1e-5

#: Lower clamp of n.v in the specular term k_s D G / (4 n.v); the same clamp is used by the
#: bounds. Keeps silhouettes finite (at 1e-2, an 89.4 degree view) without changing
#: anything a pixel can resolve.
MIN_COS_VIEW = 1e-2

#: Floor of v.h in the masking term's divisions by it (the core's ``kMinViewHalfCos``): v.h
#: is |v + l| / 2 > 0 wherever there is a half vector; the floor keeps the division finite
#: under rounding.
MIN_COS_VIEW_HALF = 1e-20

#: Triangles whose area is below this fraction of diagonal^2 are dropped as degenerate:
#: they have no well-defined normal and can never be hit by a float32 ray.
DEGENERATE_AREA_RELATIVE = 1e-14

#: Length below which a vector (normal, up, direction) is treated as zero.
ZERO_LENGTH = 1e-12

#: Angle (radians) added to the half-angle of every merged normal cone of a light tree
#: before its cosine is stored (rounded down to float32). It covers the float32 rounding
#: of the stored axis (~1e-7 rad) and of the VPL normals, so the stored cone contains
#: every normal below it; it widens no cone measurably (cos changes by < 1e-6).
CONE_MARGIN = 1e-6

#: Largest coordinate magnitude of a scene, metres (camera, vertices, point lights). Geometry
#: is float32 (embree, the core): a 4 m scene scaled by any factor in [1e-9, 1e12] rendered the
#: same image (measured; tests/test_extremes.py checks 1e-9 to 1e4; 1e-12 is within 1e-3, as
#: float32 products of lengths near its smallest normal lose digits); from ~2e12 m embree starts
#: to miss hits (a 1e13 m triangle seen from 1e13 m away), and from ~1e19 m squared distances
#: overflow float32. (Embree's own hit points go wrong below ~1e-8 m: gather points are
#: recomputed in float64, gather._barycentrics.)
MAX_COORDINATE = 1e12

#: A 3x3 matrix is taken as a rotation when each entry of RᵀR is within this of the identity's:
#: room for matrices written out with six or seven significant digits (scene files).
ROTATION = 1e-5

#: Largest float32 (colours and intensities are stored as float32: beyond, they become inf).
FLOAT32_MAX = 3.4028234663852886e38

#: Largest float64: a scene file's integer beyond it (TOML's and XML's integers have no
#: limit) is no number a float can hold.
FLOAT64_MAX = 1.7976931348623157e308
