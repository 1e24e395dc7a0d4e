"""Every tutorial executes without error in the small setting (GOIRL_FAST=1), and every committed
notebook holds the same cells as its jupytext source."""
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tutorials"))

SOURCES = sorted((ROOT / "tutorials").glob("[0-9][0-9]_*.py"))


def test_there_are_tutorials():
    assert len(SOURCES) >= 1


@pytest.mark.parametrize("path", SOURCES, ids=[p.stem for p in SOURCES])
def test_notebook_matches_source(path):
    import jupytext
    import nbformat

    ipynb = path.with_suffix(".ipynb")
    assert ipynb.exists(), f"{ipynb.name} missing: run `python tutorials/render.py {path.stem}`"
    source_cells = [(c.cell_type, c.source.strip()) for c in jupytext.read(path).cells]
    committed = nbformat.read(ipynb, as_version=4)
    committed_cells = [(c.cell_type, c.source.strip()) for c in committed.cells]
    assert committed_cells == source_cells, f"{ipynb.name} is stale: re-render it from {path.name}"
    errors = [o for c in committed.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    assert not errors, f"{ipynb.name} holds an error output"
    n_code = sum(c.cell_type == "code" for c in committed.cells)
    n_ran = sum(c.cell_type == "code" and c.get("execution_count") is not None for c in committed.cells)
    assert n_ran == n_code, f"{ipynb.name}: only {n_ran} of {n_code} code cells were executed"


@pytest.mark.parametrize("path", SOURCES, ids=[p.stem for p in SOURCES])
def test_tutorial_executes(path, monkeypatch):
    from render import execute

    monkeypatch.setenv("GOIRL_FAST", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    execute(path, timeout=300)   # raises CellExecutionError (with the cell's traceback) on any error
