"""Scene files written as TOML text into a test's folder, and loaded."""

from __future__ import annotations

from pathlib import Path

from coherent_lightcuts import load_scene


def load_toml(folder: Path, text: str, name: str = "scene"):
    """The scene of ``text``, written to ``folder / f"{name}.toml"`` (paths in it are beside it)."""
    path = Path(folder) / f"{name}.toml"
    path.write_text(text)
    return load_scene(path)
