"""Every notebook in ``notebooks/`` runs top to bottom (small mode) without an error.

Each notebook is one test: it is executed with nbclient in a fresh ``python3``
kernel, in a temporary working directory (the files a notebook writes land there),
with ``JAXFLEX_NOTEBOOK_SMALL=1`` so horizons and batches shrink. JAX's persistent
compilation cache (on by default in jaxflex) makes repeated runs faster.

The stored notebooks must hold no outputs (they are run, not read back), and must
start with the small-size switch.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))

#: Seconds allowed per cell (compiles are slow on a loaded 2-core machine).
CELL_TIMEOUT = 600

SWITCH = 'SMALL = os.environ.get("JAXFLEX_NOTEBOOK_SMALL", "0") == "1"'


def _kernel_name() -> str:
    """The ``python3`` kernel (jupyter_client runs its ``python`` as this interpreter);
    its spec is installed into this environment first if it is missing."""
    import subprocess

    from jupyter_client.kernelspec import KernelSpecManager

    if "python3" not in KernelSpecManager().find_kernel_specs():
        done = subprocess.run([sys.executable, "-m", "ipykernel", "install", "--sys-prefix"],
                              capture_output=True, text=True)
        if done.returncode != 0 or "python3" not in KernelSpecManager().find_kernel_specs():
            pytest.skip(f"no python3 Jupyter kernel and none could be installed: {done.stderr}")
    return "python3"


EXPECTED = ["01_reproduce_paper", "02_model", "03_monte_carlo", "04_tuning", "05_explore"]


@pytest.mark.parametrize("name", EXPECTED)
def test_the_notebook_exists(name):
    present = [p.stem for p in NOTEBOOKS]
    assert name in present, present


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_is_stored_clean(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    first = nb.cells[0]
    assert first.cell_type == "code" and SWITCH in first.source, "first cell: the SMALL switch"
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert not cell.get("outputs") and cell.get("execution_count") is None, (
                "notebooks are stored without outputs"
            )
            for line in cell.source.splitlines():
                words = line.split()
                if words[:1] in (["import"], ["from"]) and len(words) > 1:
                    assert not words[1].startswith(("jaxflex._", "tuning._")), (
                        f"{path.name} imports a private module: {line!r}"
                    )


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, monkeypatch):
    kernel = _kernel_name()
    nb = nbformat.read(path, as_version=4)
    repo = str(path.parents[1])
    monkeypatch.setenv("JAXFLEX_NOTEBOOK_SMALL", "1")
    # `tuning` is a sibling package of jaxflex at the repository root.
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(
        [repo] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    client = nbclient.NotebookClient(
        nb, timeout=CELL_TIMEOUT, kernel_name=kernel, allow_errors=False,
        resources={"metadata": {"path": str(tmp_path)}},  # the kernel's working directory
    )
    client.execute()  # raises CellExecutionError, naming the cell, on the first error
