"""The notebooks run headless from start to end with the shipped models."""

from __future__ import annotations

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

import gwm_gym

pytestmark = [pytest.mark.slow, pytest.mark.notebook, pytest.mark.shipped]

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every cell runs without error (outputs land in a temporary working directory)."""
    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # the kernel shares the cores with the other test process (-n 2)
    if "reach-v3" not in gwm_gym.available_models():
        pytest.fail("the quickstart needs the shipped reach-v3 model in gwm_gym/checkpoints")
    notebook = nbformat.read(path, as_version=4)
    resources = {"metadata": {"path": str(tmp_path)}}
    NotebookClient(notebook, timeout=600, kernel_name="python3", resources=resources).execute()
    code = [cell for cell in notebook.cells if cell.cell_type == "code"]
    errors = [o for cell in code for o in cell.outputs if o.output_type == "error"]
    assert not errors
