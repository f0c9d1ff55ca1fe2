"""Colour conventions, through colour-science.

All radiometric quantities are linear RGB with Rec. 709 primaries (D65 white). Errors,
thresholds and heap keys compare luminance Y, a weighted sum of the channels.
Spectra given in a scene file are converted here:

* a reflectance spectrum becomes the RGB albedo of that surface under D65, so a perfect
  white reflector maps to (1, 1, 1);
* an emission spectrum (W m^-2 sr^-1 nm^-1) becomes the RGB radiance whose XYZ is
  ``∫ s x̄, ∫ s ȳ, ∫ s z̄`` divided by ``∫ ȳ``, the convention of Mitsuba 3 and pbrt. A flat
  spectrum of value v has luminance v and XYZ ≈ (v, v, v), equal-energy white, which in
  Rec. 709 (white point D65) is the faintly pink (1.20, 0.95, 0.91)·v, as in Mitsuba 3.
"""

from __future__ import annotations

import functools
import warnings

import numpy as np

_SPACE = "ITU-R BT.709"


@functools.cache
def _colour():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import colour
    return colour


#: Y = weights · RGB for linear Rec. 709: the middle row of colour-science's
#: ``RGB_COLOURSPACES["ITU-R BT.709"].matrix_RGB_to_XYZ``, to the last bit (tests/test_color.py
#: checks). Written out because every render needs them and importing colour-science takes
#: seconds (it imports its plotting, and matplotlib with it); the spectral conversions and the
#: sRGB encoding below still import it, when used.
_LUMINANCE_WEIGHTS = (0.2126390058715103, 0.7151686787677559, 0.07219231536073371)


#: CIE (x, y) of linear Rec. 709's red, green and blue primaries and of its D65 white, as
#: colour-science's ``RGB_COLOURSPACES["ITU-R BT.709"]`` gives them (tests/test_color.py
#: checks): what an EXR's ``chromaticities`` says its RGB is.
REC709_CHROMATICITIES = (0.64, 0.33, 0.30, 0.60, 0.15, 0.06, 0.3127, 0.3290)


def luminance_weights() -> np.ndarray:
    """(3,) float64: Y = weights · RGB for linear Rec. 709."""
    return np.array(_LUMINANCE_WEIGHTS, dtype=np.float64)


def xyz_to_rgb(xyz) -> np.ndarray:
    """Linear Rec. 709 RGB of CIE XYZ (..., 3), no chromatic adaptation (as Mitsuba's xyz_to_srgb)."""
    colour = _colour()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return np.asarray(colour.XYZ_to_RGB(np.asarray(xyz, dtype=np.float64), _SPACE), dtype=np.float64)


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Luminance of (..., 3) linear RGB (each row rounded alike, without BLAS: see
    ``shapes.row_times``)."""
    return np.einsum("...j,j->...", np.asarray(rgb, dtype=np.float64), luminance_weights())


#: The wavelengths a spectrum is integrated over, nm (those of the CIE 1931 colour matching
#: functions); outside, a spectrum adds nothing to a colour.
VISIBLE_NM = (360.0, 830.0)


def _spectral_distribution(wavelengths_nm, values, name: str):
    colour = _colour()
    try:
        wl = np.asarray(wavelengths_nm, dtype=np.float64)
        v = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):  # e.g. a table or a string among the numbers
        raise ValueError(f"{name}: wavelengths_nm and values must be lists of numbers") from None
    if wl.ndim != 1 or wl.shape != v.shape or len(wl) < 2:
        raise ValueError(f"{name}: wavelengths_nm and values must be equal-length lists (>= 2)")
    if np.any(np.diff(wl) <= 0):
        raise ValueError(f"{name}: wavelengths_nm must increase")
    if not wl[0] > 0:
        raise ValueError(f"{name}: wavelengths_nm must be positive, got {wl[0]:g}")
    if not (np.isfinite(wl[-1]) and wl[0] <= VISIBLE_NM[1] and wl[-1] >= VISIBLE_NM[0]):  # (a closed range, as the grid)
        # (all of it outside, it would be black: most likely µm or m for nm)
        raise ValueError(f"{name}: wavelengths_nm span [{wl[0]:g}, {wl[-1]:g}] nm, none of it within the "
                         f"{VISIBLE_NM[0]:g}–{VISIBLE_NM[1]:g} nm the colour matching functions cover (nanometres?)")
    if not np.all(np.isfinite(v)) or np.any(v < 0):
        raise ValueError(f"{name}: spectral values must be finite and >= 0")
    # Resample to 1 nm so that irregular tables (e.g. 4 points) integrate sensibly;
    # outside the table the spectrum is zero, as a measured table says nothing there.
    grid = np.arange(VISIBLE_NM[0], VISIBLE_NM[1] + 1.0)
    sampled = np.interp(grid, wl, v, left=0.0, right=0.0)
    return colour.SpectralDistribution(dict(zip(grid, sampled)), name=name)


def reflectance_to_rgb(wavelengths_nm, values, name: str = "reflectance") -> np.ndarray:
    """(3,) linear Rec. 709 albedo of a reflectance spectrum under D65."""
    colour = _colour()
    sd = _spectral_distribution(wavelengths_nm, values, name)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cmfs = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"]
        xyz = colour.sd_to_XYZ(sd, cmfs, colour.SDS_ILLUMINANTS["D65"]) / 100.0
        rgb = colour.XYZ_to_RGB(xyz, _SPACE)
    return np.asarray(rgb, dtype=np.float64)


def emission_to_rgb(wavelengths_nm, values, name: str = "emission") -> np.ndarray:
    """(3,) linear Rec. 709 radiance of an emission spectrum (see module docstring)."""
    colour = _colour()
    sd = _spectral_distribution(wavelengths_nm, values, name)
    cmfs = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"].copy().align(sd.shape)
    s = sd.values
    xyz = np.array([np.trapezoid(s * cmfs.values[:, k], sd.wavelengths) for k in range(3)])
    xyz /= np.trapezoid(cmfs.values[:, 1], sd.wavelengths)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rgb = colour.XYZ_to_RGB(xyz, _SPACE)
    return np.asarray(rgb, dtype=np.float64)
