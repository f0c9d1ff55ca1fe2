"""coherent_lightcuts: many-light rendering with Lightcuts and Coherent Lightcuts.

>>> import coherent_lightcuts as clc
>>> scene = clc.load_scene("cornell")
>>> result = clc.render(scene, width=160, height=120)  # Coherent Lightcuts
>>> result.image.shape, result.stats["shadow_rays"] > 0
((120, 160, 3), True)
"""

from __future__ import annotations

import sys
from pathlib import Path

from .errors import CoreChoiceError

try:
    from . import _core  # noqa: F401  (the compiled module: fail early and clearly)
except CoreChoiceError as e:  # its message says which setting to change
    # The command line (its script, or `python -m coherent_lightcuts`) imports the package
    # before its main can catch this: there, one line and status 2, as its other errors.
    # (While `-m` looks for its module, sys.argv[0] is "-m".)
    module = sys.orig_argv[sys.orig_argv.index("-m") + 1] if sys.argv[0] == "-m" else ""
    if Path(sys.argv[0]).stem == "coherent-lightcuts" or module.partition(".")[0] == "coherent_lightcuts":
        sys.stderr.write(f"coherent-lightcuts: error: {e}\n")
        raise SystemExit(2) from None
    raise
except ImportError as e:  # pragma: no cover - depends on the installation
    raise ImportError(
        f"coherent_lightcuts._core (the C++ module) is missing or failed to load ({e}): install the "
        "package with `pip install .` from the repository root, which compiles it"
    ) from e

from .errors import RenderError, SceneError, SceneWarning
from .film import write_exr, write_png, write_stats
from .render import RenderResult, render
from .scene import Scene, load_scene
from .vpl import VPLSet

__all__ = [
    "RenderError", "RenderResult", "Scene", "SceneError", "SceneWarning", "VPLSet", "load_scene", "render",
    "write_exr", "write_png", "write_stats",
]
__version__ = "0.1.0"
