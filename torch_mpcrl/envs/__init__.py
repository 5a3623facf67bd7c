"""The paper's two simulation tasks (section VI): true systems, stage costs, their MPCs.

``ENVS`` maps a task name to its class; ``make(name, **overrides)`` builds a
task from its ``Config`` with some fields replaced. Both tasks implement
:class:`torch_mpcrl.Task` (what the trainer needs; ``defaults`` holds the
paper's training settings).

Each task exposes, batched in torch float64 with a leading batch dimension:
``initial_state``, ``step`` (the true system), ``stage_cost`` (the RL cost L),
and for the MPC: ``prediction_model``, ``terminal_weight`` (numpy),
``theta0``, ``theta_names``, ``theta_bounds``, ``state_bounds`` and
``cost(theta) -> QuadraticCost``; ``mpc`` builds the ``torch_mpcrl.mpc.MPC``.

Examples
--------
>>> from torch_mpcrl.envs import ENVS, make
>>> sorted(ENVS)
['cartpole', 'lqr']
>>> task = make("lqr", stage_cost_scale=0.5)
>>> task.cost(task.theta0[None]).stage_weight.shape
torch.Size([1, 4, 4])
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import torch

__all__ = ["ENVS", "make", "LQR", "CartPole", "quadratic_cost_type", "from_gymnasium", "GymnasiumTask"]


class _FallbackQuadraticCost(NamedTuple):
    """Stand-in for ``torch_mpcrl.mpc.QuadraticCost`` while that module is absent (same fields)."""

    stage_weight: torch.Tensor
    stage_ref: torch.Tensor
    terminal_weight: torch.Tensor
    terminal_ref: torch.Tensor
    constant: torch.Tensor


def quadratic_cost_type() -> type:
    """The NamedTuple the tasks' ``cost`` returns.

    Returns
    -------
    type
        ``torch_mpcrl.mpc.QuadraticCost`` when that module exists, else (only
        while ``torch_mpcrl/mpc.py`` is absent) a stand-in with the same fields (``stage_weight``, ``stage_ref``,
        ``terminal_weight``, ``terminal_ref``, ``constant``).
    """
    try:
        from torch_mpcrl.mpc import QuadraticCost
    except ModuleNotFoundError as err:  # only a missing mpc.py falls back; other errors surface
        if err.name not in ("torch_mpcrl.mpc", "torch_mpcrl"):
            raise
        return _FallbackQuadraticCost
    return QuadraticCost


def _check_batch(x: torch.Tensor, n: int, name: str) -> None:
    if not isinstance(x, torch.Tensor) or x.ndim != 2 or x.shape[1] != n:
        shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"{name} must have shape (B, {n}); got {shape}")


def _check_pair(state: torch.Tensor, action: torch.Tensor, n: int, m: int) -> None:
    _check_batch(state, n, "state")
    _check_batch(action, m, "action")
    if state.shape[0] != action.shape[0]:
        raise ValueError(f"state and action batch sizes differ: {state.shape[0]} vs {action.shape[0]}")


def _initial_state(initial: tuple[float, ...], noise_std: float, batch_size: int,
                   generator: torch.Generator | None,
                   device: torch.device | str | None) -> torch.Tensor:
    if isinstance(batch_size, bool) or int(batch_size) != batch_size or batch_size < 1:
        raise ValueError(f"batch_size must be a positive integer; got {batch_size}")
    if device is None:
        device = generator.device if generator is not None else "cpu"
    s0 = torch.tensor(initial, dtype=torch.float64, device=device)
    s0 = s0.expand(int(batch_size), s0.shape[0]).clone()
    if noise_std > 0.0:
        noise = torch.randn(s0.shape, generator=generator, dtype=torch.float64, device=device)
        s0 = s0 + noise_std * noise
    return s0


def _theta_bounds(theta0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    half = torch.clamp(theta0.abs(), min=0.5)
    return theta0 - half, theta0 + half


def _task_defaults(cfg):
    """The training defaults of a built-in task's ``Config`` as a ``TaskDefaults``."""
    from torch_mpcrl.task import TaskDefaults

    return TaskDefaults(total_batches=int(cfg.total_batches), exploitation_steps=int(cfg.exploitation_steps),
                        alpha=float(cfg.alpha), p_step=int(cfg.p_step), idw_max_points=int(cfg.idw_max_points),
                        action_noise_std=float(cfg.action_noise_std),
                        parameter_noise_std=float(cfg.parameter_noise_std), q_update=cfg.q_update)


from torch_mpcrl.envs.cartpole import CartPole  # noqa: E402  (helpers above must exist first)
from torch_mpcrl.envs.lqr import LQR  # noqa: E402

from torch_mpcrl.envs.gym import GymnasiumTask, from_gymnasium  # noqa: E402  (registers the gymnasium ids)

ENVS: dict[str, type] = {"lqr": LQR, "cartpole": CartPole}
"""Task name -> task class; each class has ``config_class``, its ``Config`` dataclass."""


def make(name: str, **overrides):
    """Build a task with its ``Config``, some fields replaced.

    Parameters
    ----------
    name : str
        A key of ``ENVS``: ``"lqr"`` or ``"cartpole"``.
    **overrides
        ``Config`` fields to replace, e.g. ``make("lqr", stage_cost_scale=0.5)``.

    Returns
    -------
    LQR or CartPole

    Raises
    ------
    ValueError
        If ``name`` is not a key of ``ENVS``, or an override names no field of
        the task's ``Config`` (the message lists the choices), or a value is
        out of range.
    """
    if name not in ENVS:
        raise ValueError(f"unknown env {name!r}; expected one of {sorted(ENVS)}")
    cls = ENVS[name]
    fields = [f.name for f in dataclasses.fields(cls.config_class)]
    unknown = sorted(set(overrides) - set(fields))
    if unknown:
        raise ValueError(f"unknown {name} Config field(s) {unknown}; expected some of {fields}")
    return cls(cls.config_class(**overrides))
