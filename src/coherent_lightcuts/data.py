"""Where scene data lives: the data directory and the built-in scenes.

Scene files name external files as ``data:PATH``, resolved in the data directory. It is,
in order: the explicit argument (``--data-dir``), the environment variable
``COHERENT_LIGHTCUTS_DATA``, or the first ``shared/scenes-data`` found beside the current
directory or one of its parents (the layout of the project's checkout).
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

ENV_VAR = "COHERENT_LIGHTCUTS_DATA"


def data_dir(explicit: str | os.PathLike | None = None) -> Path | None:
    """The data directory, or None when none is configured or found."""
    if explicit is not None:
        return Path(explicit)
    if os.environ.get(ENV_VAR):
        return Path(os.environ[ENV_VAR])
    here = Path.cwd().resolve()
    for parent in (here, *here.parents):
        candidate = parent / "shared" / "scenes-data"
        if candidate.is_dir():
            return candidate
    return None


def builtin_scenes_dir() -> Path:
    """The folder of the scene files shipped with the package (installed by CMake), or the
    repository's ``scenes/`` when running from a source checkout."""
    installed = Path(str(resources.files("coherent_lightcuts") / "scenes"))
    checkout = Path(__file__).resolve().parents[2] / "scenes"
    return installed if installed.is_dir() or not checkout.is_dir() else checkout


def builtin_scene_names() -> list[str]:
    folder = builtin_scenes_dir()
    return sorted(p.stem for p in folder.glob("*.toml")) if folder.is_dir() else []
