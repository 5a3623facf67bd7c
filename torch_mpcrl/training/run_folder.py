"""A run folder: its creation, config.json, atomic checkpoints, and Ctrl-C between batches.

====================  =====================================================================
``<agent>/``           one TensorBoard run per agent
``config.json``        the run's configuration (what ``resume`` continues)
``checkpoint_*.pt``    the whole trainer state, written atomically; the two newest are kept
``results.json``       one record per agent (costs, learned theta) and the resolved settings
``trajectories.npz``   states and actions in exploration and exploitation, per agent
``*.png``              exploration and exploitation trajectories, mean +- 2 std over seeds
====================  =====================================================================
"""

from __future__ import annotations

import json
import os
import random
import signal
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["RunFolderError", "Interrupted", "StopOnSigint", "new_run_dir", "save_checkpoint", "newest_step",
           "read_run_config", "check_config", "load_checkpoint"]


class RunFolderError(ValueError):
    """``resume`` names a folder that cannot be continued (the message says why)."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C stopped :func:`train`; what finished is kept.

    Attributes
    ----------
    run_dir : pathlib.Path or None
        The run folder (None when it was not created yet: nothing was written).
    step : int
        Global step of the newest checkpoint.
    phase : str
        ``"start-up"``, ``"training"`` or ``"exploitation"``.
    """

    def __init__(self, message: str, run_dir: Path | None, step: int, phase: str) -> None:
        super().__init__(message)
        self.run_dir, self.step, self.phase = run_dir, step, phase

    def __str__(self) -> str:
        return str(self.args[0])


class StopOnSigint:
    """While active, the first Ctrl-C asks the loop to stop after the batch under way; a second one raises."""

    def __init__(self) -> None:
        self.requested = False
        self._previous = None

    def _handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
        return False


def new_run_dir(logdir: Path, name: str) -> Path:
    logdir.mkdir(parents=True, exist_ok=True)
    run_dir, k = logdir / name, 1
    while True:
        try:
            run_dir.mkdir(exist_ok=False)
            return run_dir
        except FileExistsError:  # two runs started in the same second
            k += 1
            run_dir = logdir / f"{name}-{k}"


def save_checkpoint(run_dir: Path, trainer: Any, run_config: Mapping, keep: int = 2) -> Path:
    """Write the trainer's whole state atomically: temporary file, fsync, rename."""
    path = run_dir / f"checkpoint_{trainer.global_step:08d}.pt"
    tmp = path.with_suffix(".pt.tmp")
    try:
        with open(tmp, "wb") as f:
            task_state = trainer.task.state_dict() if callable(getattr(trainer.task, "state_dict", None)) else None
            torch.save({"args": dict(run_config), "trainer": trainer.state_dict(), "task": task_state,
                        "python_random": random.getstate(), "numpy_random": np.random.get_state(),
                        "torch_random": torch.get_rng_state()}, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # a full disk or a kill: the previous checkpoint stays the newest
        raise
    for old in sorted(run_dir.glob("checkpoint_*.pt"))[:-keep]:
        old.unlink()
    return path


def newest_step(run_dir: Path) -> int:
    ckpts = sorted(run_dir.glob("checkpoint_*.pt"))
    return int(ckpts[-1].stem.split("_")[1]) if ckpts else 0


def read_run_config(run_dir: str | os.PathLike) -> dict:
    """The ``config.json`` of a run folder.

    Raises
    ------
    RunFolderError
        If the folder is not a run folder or its config.json is not a JSON object.
    """
    run_dir = Path(run_dir)
    config = run_dir / "config.json"
    if not run_dir.is_dir() or not config.is_file():
        raise RunFolderError(f"--resume {run_dir}: no config.json and checkpoint_*.pt in it (not a run folder)")
    try:
        saved = json.loads(config.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise RunFolderError(f"--resume {run_dir}: config.json is not readable JSON ({err})") from err
    if not isinstance(saved, dict):
        raise RunFolderError(f"--resume {run_dir}: config.json must hold a JSON object")
    return saved


def check_config(run_dir: Path, run_config: Mapping) -> dict:
    """The run folder's config.json, checked against ``run_config``."""
    saved = read_run_config(run_dir)
    if saved != dict(run_config):
        raise RunFolderError(f"--resume {run_dir}: its config.json belongs to another configuration than the "
                             "one given (resume with the run's own options)")
    return saved


def load_checkpoint(run_dir: Path, saved: dict) -> dict | None:
    """The newest checkpoint of a run folder that is to be continued (None before the first)."""
    if not os.access(run_dir, os.W_OK | os.X_OK):
        raise RunFolderError(f"--resume {run_dir}: the folder is not writable (permission denied)")
    ckpts = sorted(run_dir.glob("checkpoint_*.pt"))
    if not ckpts:  # killed before its first checkpoint: nothing was done yet
        return None
    try:
        ckpt = torch.load(ckpts[-1], weights_only=False)
    except PermissionError as err:
        raise RunFolderError(f"--resume {run_dir}: checkpoint {ckpts[-1].name} is not readable "
                             "(permission denied)") from err
    except Exception as err:  # truncated or corrupted file
        hint = (f"; the previous checkpoint {ckpts[-2].name} is kept: delete {ckpts[-1].name} to resume from it"
                if len(ckpts) > 1 else "")
        raise RunFolderError(f"--resume {run_dir}: checkpoint {ckpts[-1].name} is unreadable "
                             f"({type(err).__name__}){hint}") from err
    if not isinstance(ckpt, dict) or ckpt.get("args") != saved:
        raise RunFolderError(f"--resume {run_dir}: checkpoint {ckpts[-1].name} belongs to another configuration "
                             f"than {run_dir / 'config.json'}")
    return ckpt
