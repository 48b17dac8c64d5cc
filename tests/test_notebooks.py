"""Every notebook in notebooks/ runs top to bottom (nbclient, this environment's kernel).

The notebooks read ``WB_FAST=1`` (coarse grids, short runs) and ``WB_MODEL`` (the model
name, default milliroller). The design notebooks 01-04 run on every registered model, which
shows they need no change beyond the model name; 05 works on the committed milli-roller
build. Budget: 120 s per cell.
"""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

import workbench as wb

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))
GENERIC = ("01_", "02_", "03_", "04_")
CASES = [(p, m) for p in NOTEBOOKS
         for m in (wb.available_models() if p.name.startswith(GENERIC) else ["milliroller"])]


@pytest.mark.parametrize("path,model", CASES, ids=[f"{p.stem}-{m}" for p, m in CASES])
def test_notebook_runs_and_is_stripped(path, model, monkeypatch):
    nb = nbformat.read(path, as_version=4)
    # outputs stay out of git
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code")
    monkeypatch.setenv("WB_FAST", "1")
    monkeypatch.setenv("WB_MODEL", model)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    client = NotebookClient(nb, timeout=120, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent)}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
              if o.output_type == "error"]
    assert not errors
