"""The built-in tasks by name: ``ENVS`` and ``make``."""

from __future__ import annotations

import dataclasses
from typing import Any

from torch_mpcrl.envs.cartpole import CartPole
from torch_mpcrl.envs.lqr import LQR

__all__ = ["ENVS", "make"]

ENVS: dict[str, Any] = {"lqr": LQR, "cartpole": CartPole}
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
        hint = (
            " (the device is not the task's: train(task, device=...) or train.py --device moves its MPC; "
            "task.mpc.to(device) by hand)"
            if "device" in unknown
            else ""
        )
        raise ValueError(f"unknown {name} Config field(s) {unknown}; expected some of {fields}{hint}")
    return cls(cls.config_class(**overrides))
