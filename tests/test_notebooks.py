"""The notebooks in notebooks/ run top to bottom in a fresh kernel and draw their figures.
The gradient-decay physics they illustrate is tested in tests/test_gradient_decay.py."""
import glob
import os

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NOTEBOOK_DIR = os.path.join(REPO, "notebooks")
NOTEBOOKS = sorted(glob.glob(os.path.join(NOTEBOOK_DIR, "*.ipynb")))
EXPECTED_FIGURES = {"gradient_decay.ipynb": 4, "training.ipynb": 7, "scenes_and_depth.ipynb": 8}
"""Least number of image/png outputs per notebook (any other notebook: 1)."""
CELL_TIMEOUT_S = 300
MAX_COMMITTED_BYTES = 500_000
"""Notebooks are committed with outputs stripped or small."""


# -- the notebooks ---------------------------------------------------------------------------
def test_every_contracted_notebook_exists():
    names = {os.path.basename(p) for p in NOTEBOOKS}
    assert set(EXPECTED_FIGURES) <= names, f"missing: {sorted(set(EXPECTED_FIGURES) - names)}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=os.path.basename)
def test_committed_notebook_is_small(path):
    assert os.path.getsize(path) < MAX_COMMITTED_BYTES, "strip the outputs before committing"


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=os.path.basename)
def test_notebook_runs_top_to_bottom_and_draws_its_figures(path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    monkeypatch.setenv("TAICHI_QUAD_THREADS", "1")  # the kernel inherits the environment
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [REPO, os.environ.get("PYTHONPATH")])))
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                                     resources={"metadata": {"path": NOTEBOOK_DIR}})
    client.execute()  # raises CellExecutionError, naming the cell, on any error
    figures = sum("image/png" in out.get("data", {})
                  for cell in nb.cells if cell.cell_type == "code" for out in cell.get("outputs", []))
    expected = EXPECTED_FIGURES.get(os.path.basename(path), 1)
    assert figures >= expected, f"{os.path.basename(path)} drew {figures} figures, expected >= {expected}"
