"""Suite-wide settings: the mesh cache lives in a temporary folder of this test session, so
the tests neither read nor fill the user's cache (subprocesses inherit the variable)."""

from __future__ import annotations

import pytest

from coherent_lightcuts.mesh_cache import ENV_VAR


@pytest.fixture(autouse=True, scope="session")
def _session_mesh_cache(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv(ENV_VAR, str(tmp_path_factory.mktemp("mesh-cache")))
    yield
    mp.undo()
