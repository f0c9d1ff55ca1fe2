"""Exceptions of the package. Each message names the file, key, argument or tile at fault."""


class SceneError(ValueError):
    """A scene file, or a file it refers to, is malformed, missing or unsupported."""


class RenderError(RuntimeError):
    """A render could not complete: a tile failed (the message names it and the cause)."""


class Stopped(Exception):
    """A tile saw its render's stop flag and gave up (Ctrl-C, or another tile failed).
    Internal: ``render`` never lets it escape."""
