"""What the built-in tasks share: input checks, initial states, parameter bounds, training defaults."""

from __future__ import annotations

import dataclasses

import torch

from torch_mpcrl.task import TaskDefaults


def _check_types(cfg) -> None:
    """Each field of a built-in task's ``Config`` holds a value of its declared kind (int, float, bool, str,
    a tuple of numbers), else a ValueError naming the field: a task option from the command line or a file
    (``--task-option horizon=abc``) is named, not a bare ``int()`` error."""

    def real(v):  # a number: a float, an int, a NumPy or 0-d torch scalar; not a bool or a string
        if isinstance(v, (bool, str, bytes)) or type(v).__name__ in ("bool", "bool_"):
            return False
        try:
            return isinstance(float(v), float)
        except (TypeError, ValueError, RuntimeError):
            return False

    kinds = {
        "int": (lambda v: real(v) and float(v).is_integer(), "an integer"),
        "float": (real, "a number"),
        "bool": (lambda v: isinstance(v, bool) or type(v).__name__ in ("bool", "bool_"), "true or false"),
        "str": (lambda v: isinstance(v, str), "a string"),
    }
    for f in dataclasses.fields(cfg):
        value, kind = getattr(cfg, f.name), str(f.type)
        if kind.startswith("tuple"):
            ok = not isinstance(value, (str, bytes)) and hasattr(value, "__iter__") and all(real(v) for v in value)
            what = f"a list of {kind.count(',') + 1} numbers"
        elif kind in kinds:
            check, what = kinds[kind]
            ok = check(value)
        else:
            continue
        if not ok:
            raise ValueError(f"{f.name} must be {what}; got {value!r}")


def _check_batch(x: torch.Tensor, n: int, name: str) -> None:
    if not isinstance(x, torch.Tensor) or x.ndim != 2 or x.shape[1] != n:
        shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"{name} must have shape (B, {n}); got {shape}")


def _check_pair(state: torch.Tensor, action: torch.Tensor, n: int, m: int) -> None:
    _check_batch(state, n, "state")
    _check_batch(action, m, "action")
    if state.shape[0] != action.shape[0]:
        raise ValueError(f"state and action batch sizes differ: {state.shape[0]} vs {action.shape[0]}")


def _initial_state(
    initial: tuple[float, ...],
    noise_std: float,
    batch_size: int,
    generator: torch.Generator | None,
    device: torch.device | str | None,
) -> torch.Tensor:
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
    return TaskDefaults(
        total_batches=int(cfg.total_batches),
        exploitation_steps=int(cfg.exploitation_steps),
        alpha=float(cfg.alpha),
        p_step=int(cfg.p_step),
        idw_max_points=int(cfg.idw_max_points),
        action_noise_std=float(cfg.action_noise_std),
        parameter_noise_std=float(cfg.parameter_noise_std),
        q_update=cfg.q_update,
    )
