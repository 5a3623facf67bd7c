"""A run folder: its creation, config.json, atomic checkpoints with checksums, its lock, and Ctrl-C between batches.

============================  =======================================================================
``<agent>/``                  one TensorBoard run per agent
``config.json``               the run's configuration (what ``resume`` continues)
``checkpoint_*.pt``           the whole trainer state, written atomically; the two newest are kept
``checkpoint_*.pt.sha256``    each checkpoint's SHA-256 (a damaged checkpoint is refused on resume)
``.lock``                     held (flock) by the process that trains in the folder; it holds its pid
``results.json``              one record per agent (costs, learned theta) and the resolved settings
``trajectories.npz``          states and actions in exploration and exploitation, per agent
``*.png``                     exploration and exploitation trajectories, mean +- 2 std over seeds
============================  =======================================================================
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import random
import signal
import threading
import warnings
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "RunFolderError",
    "Interrupted",
    "StopOnSigint",
    "new_run_dir",
    "save_checkpoint",
    "newest_step",
    "read_run_config",
    "check_config",
    "check_writable",
    "load_checkpoint",
    "hold_run_folder",
]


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


def _digest_path(path: Path) -> Path:
    return path.with_name(path.name + ".sha256")


def save_checkpoint(run_dir: Path, trainer: Any, run_config: Mapping, keep: int = 2) -> Path:
    """Write the trainer's whole state atomically (temporary file, fsync, rename), its SHA-256 beside it."""
    path = run_dir / f"checkpoint_{trainer.global_step:08d}.pt"
    tmp = path.with_suffix(".pt.tmp")
    digest = _digest_path(path)
    try:
        buf = io.BytesIO()
        task_state = trainer.task.state_dict() if callable(getattr(trainer.task, "state_dict", None)) else None
        torch.save(
            {
                "args": dict(run_config),
                "trainer": trainer.state_dict(),
                "task": task_state,
                "python_random": random.getstate(),
                "numpy_random": np.random.get_state(),
                "torch_random": torch.get_rng_state(),
            },
            buf,
        )
        data = buf.getvalue()
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        digest.unlink(missing_ok=True)  # a checkpoint without its digest is read unchecked, never falsely refused
        os.replace(tmp, path)
        _write_atomically(digest, f"{hashlib.sha256(data).hexdigest()}  {path.name}\n".encode())
    except BaseException:
        tmp.unlink(missing_ok=True)  # a full disk or a kill: the previous checkpoint stays the newest
        raise
    kept = sorted(run_dir.glob("checkpoint_*.pt"))[-keep:]
    for old in sorted(run_dir.glob("checkpoint_*.pt"))[:-keep]:
        old.unlink()
    for stray in run_dir.glob("checkpoint_*.pt.sha256"):  # those of the checkpoints removed
        if stray.name[: -len(".sha256")] not in {k.name for k in kept}:
            stray.unlink(missing_ok=True)
    return path


def _write_atomically(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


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
        raise RunFolderError(
            f"--resume {run_dir}: its config.json belongs to another configuration than the "
            "one given (resume with the run's own options)"
        )
    return saved


def check_writable(run_dir: Path) -> None:
    """Raise a :class:`RunFolderError` if this process cannot write into the run folder it is to continue."""
    if not os.access(run_dir, os.W_OK | os.X_OK):
        raise RunFolderError(f"--resume {run_dir}: the folder is not writable (permission denied)")


def load_checkpoint(run_dir: Path, saved: dict) -> dict | None:
    """The newest intact checkpoint of a run folder that is to be continued (None before the first).

    A checkpoint whose bytes differ from its ``.sha256`` (a flipped bit) is refused with a warning
    and the previous one is taken; one that cannot be read at all (truncated) is an error, which
    says whether the previous one is intact.
    """
    check_writable(run_dir)
    ckpts = sorted(run_dir.glob("checkpoint_*.pt"))
    if not ckpts:  # killed before its first checkpoint: nothing was done yet
        return None
    refused: list[str] = []
    for i in range(len(ckpts) - 1, -1, -1):
        ckpt, problem = _read_checkpoint(ckpts[i])
        if problem is None:
            if refused:
                warnings.warn(
                    f"--resume {run_dir}: {'; '.join(refused)}: resuming from the previous checkpoint {ckpts[i].name}",
                    RuntimeWarning,
                    stacklevel=2,
                )
            break
        if problem == "permission denied":
            raise RunFolderError(f"--resume {run_dir}: checkpoint {ckpts[i].name} is not readable (permission denied)")
        if problem.startswith("unreadable") and not refused:  # truncated: the user decides (the older one?)
            older = [c for c in ckpts[:i] if _read_checkpoint(c)[1] is None]
            hint = (
                f"; the previous checkpoint {older[-1].name} is kept: delete {ckpts[i].name} to resume from it"
                if older
                else (
                    f"; the previous checkpoint{'s' if i > 1 else ''} "
                    f"{', '.join(c.name for c in ckpts[:i])} is not intact either: start a new run"
                    if i
                    else ""
                )
            )
            raise RunFolderError(f"--resume {run_dir}: checkpoint {ckpts[i].name} is {problem}{hint}")
        refused.append(f"checkpoint {ckpts[i].name} is {problem}")
    else:
        raise RunFolderError(f"--resume {run_dir}: no intact checkpoint ({'; '.join(refused)}): start a new run")
    if not isinstance(ckpt, dict) or ckpt.get("args") != saved:
        raise RunFolderError(
            f"--resume {run_dir}: checkpoint {ckpts[i].name} belongs to another configuration "
            f"than {run_dir / 'config.json'}"
        )
    return ckpt


def _read_checkpoint(path: Path) -> tuple[Any, str | None]:
    """A checkpoint's contents, or None and why not: permission denied, unreadable (...), or damaged."""
    try:
        data = path.read_bytes()
    except PermissionError:
        return None, "permission denied"
    except OSError as err:
        return None, f"unreadable ({type(err).__name__})"
    try:
        expected = _digest_path(path).read_text().split()[0]
    except (OSError, IndexError, UnicodeDecodeError):  # no digest (written by an earlier version)
        expected = None
    try:
        ckpt = torch.load(io.BytesIO(data), weights_only=False, map_location="cpu")  # the trainer moves it back
    except Exception as err:  # truncated or corrupted file
        return None, f"unreadable ({type(err).__name__})"
    if expected is not None and hashlib.sha256(data).hexdigest() != expected:
        return None, f"damaged (its bytes differ from {_digest_path(path).name})"
    return ckpt, None


_HELD: dict[Path, int] = {}  # run folders whose lock this process holds -> how many holders


@contextlib.contextmanager
def hold_run_folder(run_dir: Path, wait: bool = False) -> Iterator[None]:
    """Hold the run folder's lock (an flock on ``run_dir/.lock``, which holds the pid) while a run trains in it.

    A second process is refused (``wait=False``: a :class:`RunFolderError` naming the holder's pid) or
    waits (``wait=True``). The lock of a process that died is free again (the system releases it). The
    same process may hold it more than once (a Ray trial holds its group folder, its run then the same).
    """
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        yield
        return
    key = Path(run_dir).resolve()
    if key in _HELD:
        _HELD[key] += 1
        try:
            yield
        finally:
            _HELD[key] -= 1
        return
    with open(key / ".lock", "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            f.seek(0)
            pid = (f.read().split() or ["?"])[-1]
            raise RunFolderError(
                f"--resume {run_dir}: another process (pid {pid}) is training in this run "
                "folder; wait for it to end (or stop it), then resume"
            ) from None
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
        _HELD[key] = 1
        try:
            yield
        finally:
            del _HELD[key]
            fcntl.flock(f, fcntl.LOCK_UN)
