"""Every notebook in notebooks/ runs top to bottom at small size, and is stored without outputs.

Each notebook runs in a fresh kernel on this interpreter, with its working
directory set to notebooks/ and small sizes given by environment variables
(the notebooks default to full size). A cell that raises fails the test with
that cell's traceback. So does a Python warning printed by a cell, the
notebook's counterpart of the suite's ``filterwarnings = error``.
"""

import json
import os
import pathlib
import re
import sys

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOK_DIR = pathlib.Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))

# Small sizes for the test run. The duration does not change the compiled
# programs, and compiling them takes most of the time.
SMALL = {"JAXMPC_NB_DURATION": "1.0"}
# Without XLA's CPU backend (LLVM) optimisation the batched loop compiles in
# about a third less time (26 s instead of 39 s on 2 loaded cores). The test
# kernel only has to run the notebook, not run it fast.
FAST_COMPILE_XLA_FLAG = "--xla_backend_optimization_level=0"
CELL_TIMEOUT_S = 300

# How warnings.showwarning prints a warning: "file:line: SomeWarning: message".
_PRINTED_WARNING = re.compile(r"^\S.*:\d+: \w*Warning: ", re.MULTILINE)


def _kernel_for_this_interpreter(root: pathlib.Path) -> str:
    """Register a kernelspec that runs ``sys.executable`` and return its name.

    A user-level ``python3`` kernelspec (``~/.local/share/jupyter``) would
    otherwise shadow the environment's and could run another Python.
    """
    name = "jaxmpc-tests"
    spec = root / "kernels" / name
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "jaxmpc tests",
        "language": "python",
    }))
    return name


def test_notebooks_found():
    assert NOTEBOOKS, f"no notebooks in {NOTEBOOK_DIR}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_is_clean(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    for k, cell in enumerate(nb.cells):
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, f"{path.name}: code cell {k} has outputs"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_runs(path, tmp_path, monkeypatch):
    # JUPYTER_PATH comes first in the kernelspec search path.
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path / "jupyter"))
    kernel = _kernel_for_this_interpreter(tmp_path / "jupyter")
    for key, value in {**SMALL, "JAXMPC_NB_OUT": str(tmp_path / "out")}.items():
        monkeypatch.setenv(key, value)  # the kernel inherits this environment
    monkeypatch.setenv("XLA_FLAGS", f"{os.environ.get('XLA_FLAGS', '')} {FAST_COMPILE_XLA_FLAG}".strip())

    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name=kernel,
                            resources={"metadata": {"path": str(NOTEBOOK_DIR)}})
    client.execute()  # raises CellExecutionError, with the traceback, if a cell raises

    for k, cell in enumerate(nb.cells):
        for out in cell.get("outputs", []):
            if out.output_type == "stream" and out.name == "stderr" and _PRINTED_WARNING.search(out.text):
                pytest.fail(f"{path.name}: code cell {k} printed a warning:\n{out.text}")
