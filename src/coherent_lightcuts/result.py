"""What a render returns: the image, its statistics and per-pixel maps; how it shows itself
(a one-line summary, and in Jupyter the sRGB preview above it) and saves itself."""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass(repr=False)
class RenderResult:
    """What ``render`` returns.

    ``image``: (h, w, 3) float32 linear RGB radiance, W m⁻² sr⁻¹ (the scene's units).
    ``stats``: a dict; among others ``method``, ``cut_size_mean``, ``shadow_rays``,
    ``time_total_s`` (s) and ``max_cut_pixels`` (pixels whose cut reached ``max_cut`` with an
    error bound still above their threshold: no criterion holds there), ``verify`` with
    ``verify=``; every key in the README's Statistics section.
    ``maps``: per-pixel (h, w) arrays. ``cut_size`` (clusters, or VPLs for brute force); for
    the cut methods also ``threshold`` and ``largest_error`` (luminance, in the image's units:
    the pixel's T(L) and the largest error bound left on its cut), ``error_bound`` (h, w, 3:
    the sum of the cut's error bounds, so |L − L_exact| ≤ it per channel) and, for Coherent
    Lightcuts, ``fig3_share`` (the share of the pixel's cut built before its narrowest block
    split: 2×2, or ``min_block``'s side); with ``optimal=True``, ``fig1_regions`` (labels
    equal where the Lightcuts cuts are).
    A pixel without a gather point holds 0 in every map.
    """

    image: np.ndarray
    stats: dict
    maps: dict = field(default_factory=dict)

    def summary(self) -> str:
        """One line: method, size, VPLs, mean cut, shadow rays, time, and the pixels max_cut
        stopped short of their criterion, if any."""
        s = self.stats
        vpls = s.get("vpls", {})
        count = sum(v for k, v in vpls.items() if k != "indirect")
        indirect = f" ({vpls['indirect']:,} indirect)" if vpls.get("indirect") else ""
        cut = f", mean cut {s['cut_size_mean']:.1f}" if s.get("method") != "brute" and "cut_size_mean" in s else ""
        capped = s.get("max_cut_pixels", 0)
        stopped = (f", {capped:,} pixel{'s' if capped != 1 else ''} stopped by max_cut above "
                   f"{'their' if capped != 1 else 'its'} threshold") if capped else ""
        return (f"{s.get('method', '?')} {s.get('width', self.image.shape[1])}x{s.get('height', self.image.shape[0])}: "
                f"{count:,} VPLs{indirect}{cut}, {s.get('shadow_rays', 0):,} shadow rays, "
                f"{s.get('time_total_s', 0.0):.2f} s{stopped}")

    def __repr__(self) -> str:
        return f"<RenderResult {self.summary()}>"

    def _repr_png_(self) -> bytes:
        """The sRGB preview (automatic exposure) as PNG bytes: Jupyter shows it inline."""
        return png_bytes(self.image)

    def _repr_mimebundle_(self, include=None, exclude=None) -> dict:
        """The preview with the summary line under it (HTML), the PNG alone, and the text."""
        png = self._repr_png_()
        data = base64.b64encode(png).decode("ascii")
        return {"text/html": f'<img src="data:image/png;base64,{data}"/><br><code>{html.escape(self.summary())}</code>',
                "image/png": png, "text/plain": repr(self)}

    def save(self, path, exposure: float | None = None) -> None:
        """Write by the file's suffix: ``.exr`` the linear radiance (float32), ``.png`` an
        8-bit sRGB preview (``exposure`` in stops; None: automatic), ``.json`` the statistics."""
        from . import film

        suffix = Path(path).suffix.lower()
        if suffix not in film.FORMATS:
            raise ValueError(f"{path}: save writes " + "; ".join(f"{s}: {what}" for s, what in film.FORMATS.items())
                             + f"; not {suffix or 'a file without a suffix'}")
        if exposure is not None:
            film.check_exposure(exposure)
            if suffix != ".png":
                raise ValueError(f"{path}: exposure sets a .png preview's; an {suffix} file takes none")
        if suffix == ".exr":
            film.write_exr(path, self.image)
        elif suffix == ".png":
            film.write_png(path, self.image, exposure)
        else:
            film.write_stats(path, self.stats)


def png_bytes(image: np.ndarray) -> bytes:
    """An 8-bit sRGB PNG of linear radiance, in memory (written and read back through film)."""
    import tempfile

    from . import film

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "preview.png"
        try:
            film.write_png(path, image)
        except (TypeError, ValueError) as e:  # (named after a file the caller never sees)
            raise type(e)(str(e).replace(str(path), "the preview")) from None
        return path.read_bytes()
