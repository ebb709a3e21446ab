"""Every notebook under notebooks/ executes without a cell error (nbclient, kernel python3).

The kernel runs with the notebook's folder as working directory and MPLBACKEND=Agg;
each notebook has 300 s. Notebooks are committed with their outputs stripped (the
tree stays clean and diffs stay readable), which is checked too.
"""

from __future__ import annotations

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
TIMEOUT_S = 300
#: Notebooks run by ``make test-slow`` only, with the reason.
SLOW = {
    # compiles the bent-robot NLP and clearance solver and runs the whole ladder:
    # ~100 s on 2 cores, a sixth of the CI budget (the same solve is checked in
    # tests/test_planner.py, also slow)
    "04_bendable_experiment.ipynb",
}
EXECUTE = [
    pytest.param(p, id=p.name, marks=[pytest.mark.slow] if p.name in SLOW else [])
    for p in NOTEBOOKS
]


@pytest.mark.parametrize("path", EXECUTE)
def test_notebook_executes(path, monkeypatch):
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(
        nb,
        timeout=TIMEOUT_S,
        kernel_name="python3",
        resources={"metadata": {"path": str(path.parent)}},
    )
    client.execute()  # raises CellExecutionError (with the cell and traceback) on error
    errors = [
        out
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.get("outputs", [])
        if out.get("output_type") == "error"
    ]
    assert not errors


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_is_committed_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.get("outputs", []) == [], f"{path.name}: strip the outputs"
            assert cell.get("execution_count") is None, f"{path.name}: strip execution counts"
