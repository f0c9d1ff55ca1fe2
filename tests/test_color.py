"""Colour conventions (color.py) against colour-science itself."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from coherent_lightcuts import color


def test_luminance_weights_are_colour_sciences_bit_for_bit():
    import colour

    expected = np.asarray(colour.RGB_COLOURSPACES["ITU-R BT.709"].matrix_RGB_to_XYZ[1], dtype=np.float64)
    assert color.luminance_weights().tobytes() == expected.tobytes()
    assert abs(color.luminance_weights().sum() - 1.0) < 1e-12  # white has luminance 1



def test_luminance_rounds_each_pixel_alike_whatever_the_image_around_it():
    # An image's luminance and that of one of its pixels (verify, the maps) must agree to the
    # bit: OpenBLAS's `@` rounds a large array with FMA and a small one without.
    rng = np.random.default_rng(5)
    rgb = rng.random((100_000, 3)) * 10.0 ** rng.integers(-3, 4, size=(100_000, 1))
    whole = color.luminance(rgb)
    alone = np.array([color.luminance(rgb[i]) for i in range(0, 100_000, 97)])
    assert whole[::97].tobytes() == alone.tobytes()
    exact = rgb.astype(np.longdouble) @ color.luminance_weights().astype(np.longdouble)
    assert np.all(np.abs(whole - exact) <= 4 * np.finfo(np.float64).eps * whole)

SCENE = """
[camera]
position = [0, -2, 2]
look_at = [0, 0, 0]
up = [0, 0, 1]
width = 16
height = 12

[materials.grey]
diffuse = [0.5, 0.4, 0.3]

[[meshes]]
shape = "quad"
corners = [[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]
material = "grey"

[[lights]]
type = "area"
shape = "quad"
corners = [[-0.2, -0.2, 1], [-0.2, 0.2, 1], [0.2, 0.2, 1], [0.2, -0.2, 1]]
radiance = 5
vpls = 64
"""


def test_a_render_does_not_import_colour_science(tmp_path):
    """Importing colour-science costs seconds (it imports matplotlib); a scene without spectra,
    rendered to EXR, needs none of it."""
    (tmp_path / "s.toml").write_text(SCENE)
    script = ("import sys; import coherent_lightcuts as clc; "
              f"clc.write_exr({str(tmp_path / 'o.exr')!r}, "
              f"clc.render(clc.load_scene({str(tmp_path / 's.toml')!r}), method='coherent').image); "
              "print(sorted(m for m in ('colour', 'matplotlib') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out


def test_a_flat_emission_spectrum_of_value_v_has_luminance_v():
    """color.py's closed form (review 22b): a flat spectrum of value v has luminance v and
    XYZ ≈ (v, v, v)."""
    for v in (1.0, 2.5):
        rgb = color.emission_to_rgb([360.0, 830.0], [v, v])
        np.testing.assert_allclose(color.luminance(rgb), v, rtol=1e-3)
        np.testing.assert_allclose(rgb, np.array([1.20, 0.95, 0.91]) * v, rtol=0.02)  # Mitsuba 3's pink
