"""Exceptions raised for bad input. Each message names the file, key or argument."""


class SceneError(ValueError):
    """A scene file, or a file it refers to, is malformed, missing or unsupported."""


class RenderError(RuntimeError):
    """A render could not complete (e.g. a worker process died)."""
