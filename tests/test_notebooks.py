"""The notebooks are documentation that runs: each executes from top to bottom at tiny
settings (``CLC_NOTEBOOK_SMALL=1``, read by their first cell) in a ``python3`` kernel of
this interpreter, and each is committed without outputs."""

from __future__ import annotations

from pathlib import Path

import nbformat
import pytest

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
NAMES = ["coherent_regions.ipynb", "speed_vs_accuracy.ipynb"]
#: Seconds a single cell may take at the tiny settings (the first import of matplotlib
#: builds its font cache).
CELL_TIMEOUT = 300


def test_every_notebook_is_executed_here():
    assert sorted(p.name for p in NOTEBOOKS.glob("*.ipynb")) == sorted(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_committed_notebook_has_no_outputs(name):
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    nbformat.validate(nb)
    for k, cell in enumerate(nb.cells):
        if cell.cell_type == "code":
            assert cell.outputs == [], f"{name}: cell {k} has outputs"
            assert cell.execution_count is None, f"{name}: cell {k} has an execution count"
    assert "widgets" not in nb.metadata, f"{name}: widget state is saved in the metadata"


# jupyter_core 5.0 to at least 5.7 warns, when jupyter_client imports its paths module, that "Jupyter
# is migrating its paths to use standard platformdirs" (a DeprecationWarning about its own
# defaults, jupyter/jupyter_core#398): harmless here, but pytest's filterwarnings = error
# would fail on it. Ignored for this message only and in this test only, which is why
# nbclient is imported inside the test (an import at the top would warn at collection,
# outside the filter). The versions installed now do not warn at all.
@pytest.mark.filterwarnings("ignore:Jupyter is migrating its paths:DeprecationWarning")
@pytest.mark.parametrize("name", NAMES)
def test_notebook_runs(name, monkeypatch):
    from nbclient import NotebookClient

    monkeypatch.setenv("CLC_NOTEBOOK_SMALL", "1")  # the kernel inherits the environment
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    client = NotebookClient(nb, timeout=CELL_TIMEOUT, kernel_name="python3",
                            resources={"metadata": {"path": str(NOTEBOOKS)}})
    client.execute()  # raises CellExecutionError, with the cell and its traceback, on an error
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    assert any("image/png" in o.get("data", {}) for o in outputs), f"{name} showed no figure"


@pytest.mark.filterwarnings("ignore:Jupyter is migrating its paths:DeprecationWarning")
def test_coherent_regions_runs_with_its_parameters_edited(monkeypatch):
    """Its first cell holds the parameters to change (notebooks/README.md): values that none
    of the widgets' choices had (an error of 3%, blocks of 12) must run too."""
    from nbclient import NotebookClient

    monkeypatch.setenv("CLC_NOTEBOOK_SMALL", "1")
    nb = nbformat.read(NOTEBOOKS / "coherent_regions.ipynb", as_version=4)
    source = nb.cells[1].source
    for old, new in (("ERROR = 0.02 ", "ERROR = 0.03 "), ("BLOCK = 16 ", "BLOCK = 12 ")):
        assert old in source, f"the parameters cell no longer sets {old.strip()}"
        source = source.replace(old, new)
    nb.cells[1].source = source
    client = NotebookClient(nb, timeout=CELL_TIMEOUT, kernel_name="python3",
                            resources={"metadata": {"path": str(NOTEBOOKS)}})
    client.execute()
    assert not [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]


@pytest.mark.filterwarnings("ignore:Jupyter is migrating its paths:DeprecationWarning")
def test_speed_vs_accuracy_runs_from_another_folder_of_the_checkout(monkeypatch):
    """It reads benchmarks/, found as the command line's `bench` finds it (beside the package,
    or in the kernel's folder or above it), not as the folder above the kernel's: papermill,
    say, starts the kernel where it is called (here the checkout's root)."""
    from nbclient import NotebookClient

    monkeypatch.setenv("CLC_NOTEBOOK_SMALL", "1")
    nb = nbformat.read(NOTEBOOKS / "speed_vs_accuracy.ipynb", as_version=4)
    NotebookClient(nb, timeout=CELL_TIMEOUT, kernel_name="python3",
                   resources={"metadata": {"path": str(NOTEBOOKS.parent)}}).execute()
