"""Image and statistics output: EXR (OpenEXR), PNG previews and JSON (colour-science).

Every file is written whole or not at all (``atomic.replacing``), so an interrupted render
leaves any existing output intact.
"""

from __future__ import annotations

import json
import math
import numbers
from pathlib import Path

import numpy as np

from . import color
from .atomic import replacing


#: Largest exposure magnitude, stops. Float32 radiance spans 2^-149 to 2^128, so from 277
#: stops up every pixel is already white or black; and 2^300 times the float32 maximum is
#: still finite in float64, so no exposure in range overflows.
MAX_STOPS = 300

#: What a file of each output suffix holds. Each writer takes only its own suffix: a .jpg
#: written as a PNG, or an EXR named .png, would mislead whatever opens it.
FORMATS = {".exr": "an OpenEXR image of the radiance (float32)", ".png": "an 8-bit sRGB PNG preview",
           ".json": "JSON statistics"}


def check_exposure(exposure, name: str = "exposure") -> float:
    """``exposure`` in stops as a float, or an error naming ``name`` (an option, say)."""
    if not isinstance(exposure, numbers.Real) or isinstance(exposure, bool):
        raise TypeError(f"{name} must be a number of stops, got {exposure!r}")
    if not (math.isfinite(exposure) and abs(exposure) <= MAX_STOPS):
        raise ValueError(f"{name} must be finite stops within [-{MAX_STOPS}, {MAX_STOPS}], got {exposure!r}")
    return float(exposure)


def _rgb(image) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be (h, w, 3), got {image.shape}")
    return image


def check_suffix(path, suffix: str, name: str | None = None) -> None:
    """``path`` ends in ``suffix`` (any case; one of FORMATS), or a ValueError that ``name``
    (the option that gave the path, say) leads."""
    if Path(path).suffix.lower() != suffix:
        lead = f"{name} " if name else ""
        raise ValueError(f"{lead}{path}: this file is {FORMATS[suffix]}; name it *{suffix}")


def _writable(path, image, suffix: str) -> np.ndarray:
    """An image of real numbers a file can hold (EXR and PNG have none of 0 rows or 0
    columns), to a name with the writer's ``suffix``."""
    check_suffix(path, suffix)
    image = _rgb(image)
    if not (np.issubdtype(image.dtype, np.floating) or np.issubdtype(image.dtype, np.integer)):
        raise TypeError(f"{path}: image must hold real numbers, got dtype {image.dtype}")
    if image.size == 0:
        raise ValueError(f"image must have at least one pixel to be written, got {image.shape}")
    return image


def _finite(path, image: np.ndarray, fits=None) -> None:
    """No NaN, no infinity (and none beyond ``fits``, the file's largest value): a file would
    show them as black or white, or hold an infinity the image did not have."""
    bad = ~np.isfinite(image).all(axis=-1)
    if fits is not None:
        bad |= (np.abs(np.nan_to_num(image)) > fits).any(axis=-1)
    if bad.any():
        y, x = np.argwhere(bad)[0]
        beyond = f" or beyond ±{fits:.3g}" if fits is not None else ""
        raise ValueError(f"{path}: {int(bad.sum())} pixels are NaN or infinite{beyond} (the first at row {y}, "
                         f"column {x}: {image[y, x].tolist()}); the file cannot hold them")


def write_exr(path, image) -> None:
    """Linear RGB radiance as a float32 EXR (ZIP compression) named *.exr; every value
    finite and within float32's range. Its header says the RGB is linear Rec. 709 (the
    ``chromaticities`` of its primaries and D65 white) and which software wrote it."""
    import OpenEXR

    from . import __version__

    image = _writable(path, image, ".exr")
    _finite(path, image, float(np.finfo(np.float32).max))
    pixels = np.ascontiguousarray(image, dtype=np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
              "chromaticities": color.REC709_CHROMATICITIES, "software": f"coherent_lightcuts {__version__}"}
    with replacing(path, ".exr") as tmp:
        OpenEXR.File(header, {"RGB": pixels}).write(tmp)


def read_exr(path) -> np.ndarray:
    """(h, w, 3) float32 from an RGB EXR."""
    import OpenEXR

    if not Path(path).is_file():
        raise FileNotFoundError(f"{path}: no such file")
    with OpenEXR.File(str(path)) as f:
        channels = f.channels()
        if "RGB" not in channels:
            raise ValueError(f"{path}: no RGB channels (it has {', '.join(sorted(channels)) or 'none'})")
        return np.asarray(channels["RGB"].pixels, dtype=np.float32)


def auto_exposure(image) -> float:
    """Exposure in stops that maps the log-average luminance of the lit pixels to 0.18."""
    y = color.luminance(_rgb(image))
    lit = y[np.isfinite(y) & (y > 0)]  # an inf or NaN pixel must not set the exposure
    if lit.size == 0:
        return 0.0
    key = np.exp(np.mean(np.log(lit)))
    return float(np.log2(0.18 / key))


def to_srgb(image, exposure: float | None = None) -> np.ndarray:
    """(h, w, 3) float64 display values in [0, 1]: scale by 2**exposure, clip, sRGB transfer."""
    image = _rgb(image).astype(np.float64)
    ev = auto_exposure(image) if exposure is None else check_exposure(exposure)
    scaled = np.clip(np.nan_to_num(image * 2.0**ev), 0.0, 1.0)
    return np.asarray(color._colour().cctf_encoding(scaled, function="sRGB"), dtype=np.float64)


def write_png(path, image, exposure: float | None = None) -> None:
    """An 8-bit sRGB preview of linear radiance, named *.png (``exposure`` in stops, None:
    automatic; every value finite)."""
    image = _writable(path, image, ".png")
    _finite(path, image)
    _write_png8(path, to_srgb(image, exposure))


def write_display_png(path, values) -> None:
    """An 8-bit PNG of values already on the display's scale, in [0, 1] (colours for regions,
    a map scaled to grey levels): written as they are, without exposure or sRGB encoding."""
    values = _writable(path, values, ".png")
    _finite(path, values)
    _write_png8(path, np.clip(values.astype(np.float64), 0.0, 1.0))


def _write_png8(path, display: np.ndarray) -> None:
    import OpenImageIO as oiio

    # Quantise here, rounding: colour.write_image truncates (1.0 would come out as 254).
    pixels = np.round(display * 255).astype(np.uint8)
    h, w = pixels.shape[:2]
    with replacing(path, ".png") as tmp:
        out = oiio.ImageOutput.create(tmp)
        if out is None or not out.open(tmp, oiio.ImageSpec(w, h, 3, oiio.UINT8)):
            raise OSError(f"{path}: cannot write a PNG: {oiio.geterror().strip()}")
        try:
            if not out.write_image(pixels):
                raise OSError(f"{path}: cannot write a PNG: {out.geterror().strip()}")
        finally:
            out.close()


def read_png(path) -> np.ndarray:
    """(h, w, 3) uint8 pixels of an 8-bit RGB image (e.g. a preview written by write_png)."""
    import OpenImageIO as oiio

    image = oiio.ImageInput.open(str(path))
    if image is None:
        raise OSError(f"{path}: cannot read: {oiio.geterror().strip()}")
    try:
        pixels = image.read_image(format=oiio.UINT8)
    finally:
        image.close()
    if pixels is None or pixels.ndim != 3 or pixels.shape[2] < 3:
        raise OSError(f"{path}: not an RGB image")
    return np.ascontiguousarray(pixels[..., :3])


def write_stats(path, stats: dict) -> None:
    """Statistics as indented JSON (NumPy scalars and arrays converted; NaN and infinities,
    which JSON has not, as null), named *.json."""
    check_suffix(path, ".json")
    with replacing(path, ".json") as tmp:
        Path(tmp).write_text(json.dumps(_json_ready(stats), indent=2, sort_keys=True, allow_nan=False) + "\n")


def _json_ready(v):
    """``v`` with NumPy values as Python's and non-finite floats as None."""
    if isinstance(v, dict):
        return {k: _json_ready(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_ready(x) for x in v]
    if isinstance(v, np.ndarray):
        return _json_ready(v.tolist())
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if v is None or isinstance(v, (str, bool, int, float)):
        return v
    raise TypeError(f"cannot write {type(v).__name__} to JSON")


def write_text(path, text: str) -> None:
    """A text file (a scene file, say), UTF-8, written atomically as every output is."""
    with replacing(path, Path(path).suffix or ".txt") as tmp:
        Path(tmp).write_text(text, encoding="utf-8")
