"""Exceptions of the package. Each message names the file, key, argument or tile at fault."""


class SceneError(ValueError):
    """A scene file, or a file it refers to, is malformed, missing or unsupported."""


class SceneWarning(UserWarning):
    """Part of a scene file is ignored because it cannot change the image here (a Mitsuba
    integrator or sampler, say); the message names it, its file and its line."""


class CoreChoiceError(ImportError):
    """``COHERENT_LIGHTCUTS_CORE`` names a build of the core this CPU cannot run or that does
    not exist: a setting to change, not an installation to repair."""


class RenderError(RuntimeError):
    """A render could not complete: a tile failed (the message names it and the cause)."""


class Stopped(Exception):
    """A tile saw its render's stop flag and gave up (Ctrl-C, or another tile failed).
    Internal: ``render`` never lets it escape."""
