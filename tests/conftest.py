"""Fixtures shared by the test modules."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.cli_helpers import TINY, run_cli


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    """A finished 1-batch LQR run of train.py (checkpoints at steps 0 and 200), one per test module."""
    logdir = tmp_path_factory.mktemp("finished")
    proc = run_cli(*TINY, "--logdir", str(logdir))
    assert proc.returncode == 0, proc.stderr
    (run_dir,) = logdir.iterdir()
    return run_dir
