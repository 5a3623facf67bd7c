"""What the trainer needs of a task: the :class:`Task` protocol, its defaults and a runtime check.

A task is a batched true system with its RL stage cost L and a parametric MPC
(5)-(7) that approximates V and Q (Algorithm 1). Every tensor has a leading
batch dimension, one row per agent, in the dtype of ``task.mpc.theta``
(float64 by default). The paper's two tasks (:mod:`torch_mpcrl.envs`) and the
tasks made by :func:`torch_mpcrl.envs.from_gymnasium` implement it; so can any
object with the members below (no base class is needed).

Examples
--------
>>> import torch_mpcrl
>>> task = torch_mpcrl.envs.make("lqr")
>>> isinstance(task, torch_mpcrl.Task)
True
>>> torch_mpcrl.check_task(task)                 # raises TypeError / ValueError if not
>>> task.defaults.alpha, task.defaults.q_update
(0.1, 'step')
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any, Literal, Protocol, runtime_checkable

import torch

from torch_mpcrl.mpc import MPC, NonlinearMPC

__all__ = ["Task", "TaskDefaults", "check_task"]


@dataclasses.dataclass(frozen=True)
class TaskDefaults:
    """Per-task defaults of the training settings (each one a flag of ``train.py`` / an argument of ``train``).

    Parameters
    ----------
    total_batches : int
        Number of batches of a run.
    exploitation_steps : int
        Steps of the final noise-free (greedy) run that gives the exploitation cost.
    alpha : float
        Step size of the update (14).
    p_step : int
        p of the p-step V-targets (26), 1 <= p < batch length.
    idw_max_points : int
        M_max, the size of the IDW data set (27).
    action_noise_std : float
        sigma_a of the Gaussian action noise (15) (explorer ``action``).
    parameter_noise_std : float
        sigma_p of the parameter noise (16) and of the variance explorer (29)-(31).
    q_update : {"step", "batch"}
        ``"step"``: theta~ follows (14) at every step; ``"batch"``: the batch mean
        of the increments is applied at the batch boundary.

    Raises
    ------
    ValueError
        For a value out of range (non-positive counts or step size, negative or
        non-finite noise levels, an unknown ``q_update``).
    """

    total_batches: int = 25
    exploitation_steps: int = 20
    alpha: float = 0.1
    p_step: int = 10
    idw_max_points: int = 5000
    action_noise_std: float = 0.1
    parameter_noise_std: float = 0.1
    q_update: Literal["step", "batch"] = "step"

    def __post_init__(self) -> None:
        for name in ("total_batches", "exploitation_steps", "p_step", "idw_max_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
                raise ValueError(f"TaskDefaults.{name} must be an integer >= 1; got {v!r}")
        if not (isinstance(self.alpha, numbers.Real) and math.isfinite(self.alpha) and self.alpha > 0):
            raise ValueError(f"TaskDefaults.alpha must be finite and > 0; got {self.alpha!r}")
        for name in ("action_noise_std", "parameter_noise_std"):
            v = getattr(self, name)
            if not (isinstance(v, numbers.Real) and math.isfinite(v) and v >= 0):
                raise ValueError(f"TaskDefaults.{name} must be finite and >= 0; got {v!r}")
        if self.q_update not in ("step", "batch"):
            raise ValueError(f"TaskDefaults.q_update must be 'step' or 'batch'; got {self.q_update!r}")


@runtime_checkable
class Task(Protocol):
    """A learning task for :class:`~torch_mpcrl.training.LockstepQLearning` and :func:`torch_mpcrl.train`.

    Attributes
    ----------
    name : str
        Short name, used in run folder names and ``results.json``.
    mpc : torch_mpcrl.MPC
        The parametric MPC (5)-(7); its ``theta`` (p,) is the learned vector's start theta0.
    gamma : float
        Discount factor in (0, 1] of the TD error (12) and the targets (26).
    continuing : bool
        ``True``: one continuing run, the state carries over from batch to batch.
        ``False``: episodic, every batch is one episode started from ``initial_state``.
    batch_length : int
        b, the steps of one batch (one episode for an episodic task), >= 2.
    action_low, action_high : torch.Tensor
        (m,) input bounds used to clip action noise (15); entries may be infinite.
    defaults : TaskDefaults
        Defaults of the training settings (batches, alpha, p, noise levels, ...).

    Notes
    -----
    Optional members, used where present: ``state_names`` (a list of n strings) labels the
    figures; ``state_dict()`` and ``load_state_dict(sd)`` save and restore episode state of
    the task's own (e.g. a reset counter) in every checkpoint; ``reset_run()`` is called by
    :func:`~torch_mpcrl.train` at the start of every new run (not on resume), so that a task
    object reused for a second run starts from its first episode again and gives the same
    result (as :func:`~torch_mpcrl.envs.from_gymnasium`'s tasks do).
    """

    name: str
    mpc: torch.nn.Module
    gamma: float
    continuing: bool
    batch_length: int
    action_low: torch.Tensor
    action_high: torch.Tensor
    defaults: TaskDefaults

    def initial_state(self, batch_size: int) -> torch.Tensor:
        """(batch_size, n) states at the start (of the run, or of every episode)."""
        ...

    def step(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The true system: (B, n) states and (B, m) actions -> (B, n) next states."""
        ...

    def stage_cost(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The RL stage cost L(s, a): (B, n), (B, m) -> (B,)."""
        ...

    def theta_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(p,) lower and upper corners of the parameter box of the IDW scaling (18)."""
        ...

    def state_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(n,) lower and upper corners of the state box of the IDW scaling (18)."""
        ...


_ATTRIBUTES = {  # name -> (accepted types, description)
    "name": ((str,), "a str"),
    "gamma": ((numbers.Real,), "a float in (0, 1]"),
    "continuing": ((bool,), "a bool"),
    "batch_length": ((numbers.Integral,), "an int >= 2"),
    "action_low": ((torch.Tensor,), "a (m,) torch.Tensor"),
    "action_high": ((torch.Tensor,), "a (m,) torch.Tensor"),
    "defaults": ((TaskDefaults,), "a torch_mpcrl.TaskDefaults"),
}
_METHODS = ("initial_state", "step", "stage_cost", "theta_bounds", "state_bounds")


def check_task(task: Any, probe: bool = True) -> None:
    """Check that ``task`` implements :class:`Task`, with one error naming every problem.

    Parameters
    ----------
    task : object
        The task to check.
    probe : bool
        Also call ``initial_state(B)`` (B = ``task.num_envs`` if the task has
        it, else 2), ``step``, ``stage_cost``,
        ``theta_bounds`` and ``state_bounds`` once and check their shapes
        against ``task.mpc`` (n states, m actions, p parameters).

    Raises
    ------
    TypeError
        Listing every missing or ill-typed member.
    ValueError
        Listing every value out of range or result of a wrong shape or dtype.
    """
    missing, typed = [], []
    for name, (types, what) in _ATTRIBUTES.items():
        if not hasattr(task, name):
            missing.append(name)
        elif (
            not isinstance(getattr(task, name), types)
            or (name == "gamma" and isinstance(task.gamma, bool))
            or (name == "batch_length" and isinstance(task.batch_length, bool))
        ):
            typed.append(f"{name} must be {what}, got {type(getattr(task, name)).__name__}")
    if not hasattr(task, "mpc"):
        missing.append("mpc")
    elif not isinstance(task.mpc, (MPC, NonlinearMPC)):
        typed.append(f"mpc must be a torch_mpcrl.MPC, got {type(task.mpc).__name__} (or a NonlinearMPC)")
    for name in _METHODS:
        if not hasattr(task, name):
            missing.append(f"{name}()")
        elif not callable(getattr(task, name)):
            typed.append(f"{name} must be a method, got {type(getattr(task, name)).__name__}")
    if missing or typed:
        parts = ([f"missing {', '.join(missing)}"] if missing else []) + typed
        raise TypeError(f"{type(task).__name__} is not a torch_mpcrl.Task: {'; '.join(parts)}")

    bad = []
    mpc = task.mpc
    n, m, p = mpc.n_state, mpc.n_action, mpc.theta.numel()
    if not 0.0 < float(task.gamma) <= 1.0:
        bad.append(f"gamma must lie in (0, 1], got {task.gamma}")
    if task.batch_length < 2:
        bad.append(f"batch_length must be >= 2, got {task.batch_length}")
    for name in ("action_low", "action_high"):
        if tuple(getattr(task, name).shape) != (m,):
            bad.append(f"{name} must have shape ({m},) (the MPC's inputs), got {tuple(getattr(task, name).shape)}")
    if not bad and (task.action_low > task.action_high).any():
        bad.append("action_low must be <= action_high")
    if probe and not bad:
        saved = task.state_dict() if callable(getattr(task, "state_dict", None)) else None
        bad += _probe(task, n, m, p, mpc.theta.dtype)
        if saved is not None and callable(getattr(task, "load_state_dict", None)):
            task.load_state_dict(saved)  # the probe leaves no trace (e.g. a gymnasium task's reset count)
    if bad:
        raise ValueError(f"{type(task).__name__} is not a valid torch_mpcrl.Task: {'; '.join(bad)}")


def _probe(task, n: int, m: int, p: int, dtype: torch.dtype) -> list[str]:
    bad = []

    def expect(label, x, shape):
        if not isinstance(x, torch.Tensor):
            bad.append(f"{label} must return a torch.Tensor, got {type(x).__name__}")
            return False
        if tuple(x.shape) != shape:
            bad.append(f"{label} must return shape {shape}, got {tuple(x.shape)}")
            return False
        if not x.is_floating_point():
            bad.append(f"{label} must return floating-point values, got {x.dtype}")
            return False
        return True

    B = int(getattr(task, "num_envs", None) or 2)  # a task over B gymnasium envs gives B states
    s = task.initial_state(B)
    if expect(f"initial_state({B})", s, (B, n)):
        a = torch.zeros(B, m, dtype=s.dtype, device=s.device)
        expect("step(state, action)", task.step(s, a), (B, n))
        expect("stage_cost(state, action)", task.stage_cost(s, a), (B,))
    for label, fn, size in (("theta_bounds()", task.theta_bounds, p), ("state_bounds()", task.state_bounds, n)):
        out = fn()
        if not (isinstance(out, tuple) and len(out) == 2):
            bad.append(f"{label} must return a pair (low, high), got {type(out).__name__}")
            continue
        if expect(label + "[0]", out[0], (size,)) and expect(label + "[1]", out[1], (size,)):
            if not (torch.isfinite(out[0]).all() and torch.isfinite(out[1]).all() and (out[0] < out[1]).all()):
                bad.append(f"{label} must be finite with low < high")
    return bad
