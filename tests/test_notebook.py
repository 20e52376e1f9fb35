"""docs/notebooks/quickstart.ipynb runs headless from top to bottom and writes what it promises.

The notebook is executed with nbclient in a kernel of this interpreter, its working folder and its
output folder (``FOARJAX_NOTEBOOK_OUT``) both temporary, so nothing lands in the repository. Its time is
nearly all XLA compilation of programs that then run for seconds, so the kernel compiles with LLVM's
optimizations off (``--xla_backend_optimization_level=0``: about 40 % less compile time, steps about twice
as slow); what the notebook computes does not depend on it.
"""

import json
import os
import re
import shutil
import sys
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOK = Path(__file__).resolve().parents[1] / "docs" / "notebooks" / "quickstart.ipynb"
KERNEL = "foarjax-notebook-test"


def test_notebook_is_stored_without_outputs():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(nb)
    code = [cell for cell in nb.cells if cell.cell_type == "code"]
    assert code and code[0].source.lstrip().startswith("import foarjax"), \
        "the first code cell must import foarjax before jax (the MJX CPU XLA flags)"
    assert all(not cell.outputs and cell.execution_count is None for cell in code), \
        "store the notebook without outputs (Kernel > Restart & Clear Output, or nbstripout)"


def _kernel_of_this_interpreter(folder: Path) -> None:
    """A kernel spec that starts ``sys.executable`` (not whatever ``python`` is first on PATH)."""
    spec = folder / "kernels" / KERNEL
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "foarjax notebook test", "language": "python"}))


def _stream_text(nb) -> str:
    return "".join(output.get("text", "") for cell in nb.cells if cell.cell_type == "code"
                   for output in cell.outputs if output.output_type == "stream")


# 3-6 min on a 2-core CPU, nearly all of it compiling the simulator, train step and closed loop: a fifth of
# the default suite's time, so it runs with -m slow (run it after any change to the notebook or the calls it
# makes); test_notebook_is_stored_without_outputs runs every time
@pytest.mark.slow
def test_quickstart_notebook_runs(tmp_path, monkeypatch):
    out, work, jupyter = tmp_path / "out", tmp_path / "work", tmp_path / "jupyter"
    work.mkdir()
    _kernel_of_this_interpreter(jupyter)
    monkeypatch.setenv("JUPYTER_PATH", str(jupyter))
    monkeypatch.setenv("FOARJAX_NOTEBOOK_OUT", str(out))
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    monkeypatch.setenv("XLA_FLAGS", " ".join([os.environ.get("XLA_FLAGS", ""), "--xla_backend_optimization_level=0"]))

    nb = nbformat.read(NOTEBOOK, as_version=4)
    # A failing cell raises CellExecutionError with its traceback.
    NotebookClient(nb, timeout=600, kernel_name=KERNEL, resources={"metadata": {"path": str(work)}}).execute()

    text = _stream_text(nb)
    assert re.search(r"^score: \d\.\d{3} over \d+ episodes", text, re.M), text[-2000:]
    assert re.search(r"^\d+ steps in \d+ s .* final loss \d+\.\d+", text, re.M), text[-2000:]
    for name in ("frame.png", "phi_force.png", "episode0.png"):
        assert (out / name).stat().st_size > 1000, name
    videos = {name: [p for p in out.iterdir() if p.stem == name and p.suffix in (".mp4", ".gif")]
              for name in ("episode0", "demo0")}
    for name, found in videos.items():
        assert len(found) == 1 and found[0].stat().st_size > 1000, (name, sorted(os.listdir(out)))
    assert (out / "data" / "wipe" / "meta.json").is_file()
    runs = [p for p in (out / "runs").iterdir() if p.is_dir()]
    assert len(runs) == 1 and (runs[0] / "config.json").is_file() and (runs[0] / "checkpoints").is_dir()
    images = sum(1 for cell in nb.cells if cell.cell_type == "code" for output in cell.outputs
                 if "image/png" in output.get("data", {}))
    assert images >= 2, "the frame and the φ/force figures are shown inline"
    assert not any(work.iterdir()), f"the notebook wrote into its working folder: {sorted(os.listdir(work))}"
    shutil.rmtree(out)  # passed: the run folder's checkpoint alone is over 100 MB
