"""The notebooks in notebooks/ execute from top to bottom with small settings, without errors.

Each notebook runs in a fresh ``python3`` kernel (ipykernel) through nbclient with
``JMVPS_NB_SMALL=1``, which its first code cell reads. A cell that raises (including the
notebooks' own asserts: the finite-difference check, the loss going down) fails the test.
The executed notebook is not written back: the stored files keep no outputs.
"""

import importlib.util
import json
import time
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
NAMES = ["quickstart.ipynb", "differentiable_refinement.ipynb"]
CELL_TIMEOUT_S = 600  # per cell; a whole small run takes 1-4 minutes on a shared 2-core CPU


def test_notebooks_are_stored_without_outputs():
    for name in NAMES:
        nb = json.loads((NOTEBOOKS / name).read_text())
        code = [c for c in nb["cells"] if c["cell_type"] == "code"]
        assert code, name
        for c in code:
            assert c.get("outputs", []) == [] and c.get("execution_count") is None, f"{name}: a cell has stored outputs"
        assert "JMVPS_NB_SMALL" in "".join(code[0]["source"]), f"{name}: the first code cell must read JMVPS_NB_SMALL"


def test_notebooks_match_their_generator():
    spec = importlib.util.spec_from_file_location("notebooks_build", NOTEBOOKS / "_build.py")
    build = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(build)
    for name, cells in (("quickstart.ipynb", build.QUICKSTART), ("differentiable_refinement.ipynb", build.REFINEMENT)):
        stored = nbformat.read(NOTEBOOKS / name, as_version=4)
        assert stored == build.build(cells), f"{name} differs from notebooks/_build.py: run python notebooks/_build.py"


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_notebook_executes(name, tmp_path, monkeypatch):
    monkeypatch.setenv("JMVPS_NB_SMALL", "1")
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    client = NotebookClient(nb, kernel_name="python3", timeout=CELL_TIMEOUT_S, allow_errors=False,
                            resources={"metadata": {"path": str(tmp_path)}})
    t0 = time.perf_counter()
    try:
        client.execute()
    except CellExecutionError as e:  # the message holds the failing cell and its traceback
        pytest.fail(f"{name}: {e}")
    print(f"{name}: executed in {time.perf_counter() - t0:.1f} s")
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors, errors
