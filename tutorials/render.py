"""Execute the tutorials and write them as notebooks with their outputs.

The source of every tutorial is the jupytext ``py:percent`` file ``tutorials/NN_name.py`` (diff-friendly,
reviewed like code); the ``.ipynb`` beside it is generated from it by this script, executed, so
readers see the plots without running anything. The test suite (``tests/test_tutorials.py``) executes
the ``.py`` sources again in the small setting and checks that each ``.ipynb`` holds the same cells.

    python tutorials/render.py              # all tutorials, full settings
    python tutorials/render.py 01_maxent    # those whose name starts with the argument
    GOIRL_FAST=1 python tutorials/render.py # small settings (what CI runs)
"""
import os
import sys
from pathlib import Path

import jupytext
import nbformat
from nbclient import NotebookClient

HERE = Path(__file__).resolve().parent
CELL_TIMEOUT = 600


def tutorial_sources(prefixes=()):
    paths = sorted(p for p in HERE.glob("[0-9][0-9]_*.py"))
    if prefixes:
        paths = [p for p in paths if any(p.stem.startswith(s) for s in prefixes)]
    return paths


def execute(path: Path, timeout: int = CELL_TIMEOUT) -> nbformat.NotebookNode:
    """Read a py:percent tutorial, execute it with the ``python3`` kernel in its folder, return the notebook."""
    nb = jupytext.read(path)
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    # the kernel's default backend (inline) embeds the figures in the notebook; an inherited
    # MPLBACKEND=Agg (as CI sets for the test run) would silently drop them
    os.environ.pop("MPLBACKEND", None)
    # the kernel imports goirl_ref from this checkout even when it is not pip-installed
    root = str(HERE.parent)
    paths = os.environ.get("PYTHONPATH", "").split(os.pathsep)
    if root not in paths:
        os.environ["PYTHONPATH"] = os.pathsep.join([root] + [p for p in paths if p])
    client = NotebookClient(nb, timeout=timeout, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent)}})
    client.execute()
    return nb


def main(argv):
    for path in tutorial_sources(argv):
        print(f"executing {path.name} ...", flush=True)
        nb = execute(path)
        out = path.with_suffix(".ipynb")
        nbformat.write(nb, out)
        print(f"  wrote {out.relative_to(HERE.parent)}")


if __name__ == "__main__":
    main(sys.argv[1:])
