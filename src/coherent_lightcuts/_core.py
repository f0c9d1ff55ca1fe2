"""The compiled core (csrc/), in the build this CPU runs best: for x86-64-v3 (AVX2 CPUs)
where it has them, else for the baseline (SSE2 lanes on x86-64, scalar code elsewhere). The
two give the same floats (tests/test_portable_core.py). ``COHERENT_LIGHTCUTS_CORE`` names
one: ``baseline`` or ``x86-64-v3``.

Importing this module gives the compiled module itself, so ``_core.LightcutsTile`` and the
rest are the build's. Only one build is loaded in a process (their classes share names).
"""

from __future__ import annotations

import os
import sys
from importlib import import_module

from . import _cpu
from .errors import CoreChoiceError

BUILDS = {"baseline": "_core_baseline", "x86-64-v3": "_core_v3"}
ENV = "COHERENT_LIGHTCUTS_CORE"


def _build() -> tuple[str, bool]:
    """The build to load, and whether the environment asked for it."""
    wanted = os.environ.get(ENV, "").strip()
    if wanted and wanted not in BUILDS:
        raise CoreChoiceError(f"{ENV}={wanted!r}: expected one of {', '.join(BUILDS)} (or unset: the best this CPU runs)")
    if wanted == "x86-64-v3" and not _cpu.x86_64_v3():
        raise CoreChoiceError(f"{ENV}=x86-64-v3, but this CPU does not run x86-64-v3 code (AVX2, FMA, BMI2)")
    if wanted:
        return wanted, True
    return ("x86-64-v3" if _cpu.x86_64_v3() else "baseline"), False


def _load():
    build, asked = _build()
    name = f"{__package__}.{BUILDS[build]}"
    try:
        return import_module(name)
    except ModuleNotFoundError as e:
        if build != "x86-64-v3" or asked or e.name != name:
            raise
        # Built without it (not x86-64, or with CLC_NO_SIMD): the baseline is the build.
        return import_module(f"{__package__}.{BUILDS['baseline']}")


sys.modules[__name__] = _load()
