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
    """``image`` (h, w, 3) float32 linear RGB radiance, ``stats`` (see README, DESIGN §7),
    ``maps``: (h, w) arrays, at least ``cut_size`` (VPLs or clusters summed per pixel)."""

    image: np.ndarray
    stats: dict
    maps: dict = field(default_factory=dict)

    def summary(self) -> str:
        """One line: method, size, VPLs, mean cut, shadow rays, time."""
        s = self.stats
        vpls = s.get("vpls", {})
        count = sum(v for k, v in vpls.items() if k != "indirect")
        indirect = f" ({vpls['indirect']:,} indirect)" if vpls.get("indirect") else ""
        cut = f", mean cut {s['cut_size_mean']:.1f}" if s.get("method") != "brute" and "cut_size_mean" in s else ""
        return (f"{s.get('method', '?')} {s.get('width', self.image.shape[1])}x{s.get('height', self.image.shape[0])}: "
                f"{count:,} VPLs{indirect}{cut}, {s.get('shadow_rays', 0):,} shadow rays, "
                f"{s.get('time_total_s', 0.0):.2f} s")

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
