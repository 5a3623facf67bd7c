"""notebooks/analysis.ipynb runs top to bottom on short runs of train.py (and is stored without outputs)."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "notebooks" / "analysis.ipynb"


def train(logdir: Path, *argv: str) -> Path:
    """One train.py run into an empty logdir; returns its run folder."""
    subprocess.run(
        [sys.executable, str(ROOT / "train.py"), "--env", "lqr", *argv, "--no-progress", "--logdir", str(logdir)],
        cwd=ROOT,
        check=True,
        capture_output=True,
        text=True,
        timeout=300,
    )
    (run_dir,) = logdir.iterdir()
    return run_dir


def pin_kernel(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Make kernel "python3" this interpreter: a kernelspec first on JUPYTER_PATH."""
    spec = tmp_path / "jupyter" / "kernels" / "python3"
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(
        json.dumps(
            {
                "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
                "display_name": "Python 3 (test)",
                "language": "python",
            }
        )
    )
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path / "jupyter"))


def test_stored_notebook_is_generated_and_has_no_outputs():
    spec = importlib.util.spec_from_file_location("make_analysis", ROOT / "notebooks" / "make_analysis.py")
    make_analysis = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(make_analysis)
    stored = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(stored)
    assert [c.source for c in stored.cells] == [c.source for c in make_analysis.build().cells], (
        "analysis.ipynb is stale: run python notebooks/make_analysis.py"
    )
    assert all(not c.get("outputs") and c.get("execution_count") is None for c in stored.cells if c.cell_type == "code")
    first = stored.cells[0]
    assert first.cell_type == "code" and "RUN_DIRS" in first.source and "TORCH_MPCRL_RUNS" in first.source


def test_notebook_runs_on_short_runs(tmp_path, monkeypatch):
    full = train(tmp_path / "all", "--explore", "all", "--seeds", "2", "--batches", "2")
    no_variance = train(tmp_path / "param", "--explore", "param", "--seeds", "1", "--batches", "1")
    pin_kernel(tmp_path, monkeypatch)
    monkeypatch.setenv("TORCH_MPCRL_RUNS", f"{full}:{no_variance}")
    monkeypatch.delenv("MPLBACKEND", raising=False)

    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(
        nb, kernel_name="python3", timeout=240, resources={"metadata": {"path": str(NOTEBOOK.parent)}}
    )
    client.execute()  # raises CellExecutionError on the first failing cell

    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    assert f"python: {sys.executable}" in text  # the kernel is this interpreter
    assert str(full) in text and str(no_variance) in text
    assert f"{no_variance.name}: no variance agent: Fig. 2 skipped" in text
    assert "max relative difference" in text
    images = sum("image/png" in o.get("data", {}) for o in outputs)
    # Fig. 1; for the full run: Fig. 2, exploration, exploitation, update norms, table, costs (6);
    # for the param-only run the same without Fig. 2 (5)
    assert images >= 1 + 6 + 5, images


def test_notebook_draws_a_users_run_found_from_the_working_directory(tmp_path, monkeypatch):
    """examples/mass_spring.py writes into runs/ of where it runs; TORCH_MPCRL_RUNS=runs (relative) is taken from
    that working directory, not from notebooks/; what needs a built-in task is skipped with a note."""
    work = tmp_path / "work"
    work.mkdir()
    subprocess.run(
        [
            sys.executable,
            str(ROOT / "examples" / "mass_spring.py"),
            "--batches",
            "2",
            "--episode-length",
            "10",
            "--seeds",
            "1",
        ],
        cwd=work,
        check=True,
        capture_output=True,
        text=True,
        timeout=600,
    )
    (run_dir,) = (work / "runs").iterdir()
    pin_kernel(tmp_path, monkeypatch)
    monkeypatch.setenv("TORCH_MPCRL_RUNS", "runs:nowhere")
    monkeypatch.setenv("PWD", str(work))  # as a shell in work/ sets it for jupyter
    monkeypatch.delenv("MPLBACKEND", raising=False)

    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(
        nb, kernel_name="python3", timeout=240, resources={"metadata": {"path": str(NOTEBOOK.parent)}}
    )
    client.execute()

    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    assert str(run_dir) in text
    assert f"warning: TORCH_MPCRL_RUNS entry {work / 'nowhere'}: no such folder" in text
    assert f"{run_dir.name}: note: task 'mass_spring' is not a built-in one" in text
    assert "drawn from trajectories.npz" in text
    images = sum("image/png" in o.get("data", {}) for o in outputs)
    # Fig. 1, Fig. 2 (its variance agent), exploration, exploitation, update norms, table, costs
    assert images >= 7, images
