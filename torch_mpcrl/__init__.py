"""torch_mpcrl: reinforcement learning with MPC as the function approximator, in PyTorch.

An implementation of "Variance-driven exploration for learning-based MPC":
the parametric MPC (5)-(7) as a cvxpylayers module (:class:`MPC`), its native
batched QP backend (:class:`NativeQP`), the IDW variance (18)-(24), (27)-(28)
(:class:`IDWVariance`), the paper's two tasks (:mod:`torch_mpcrl.envs`), the
:class:`Task` protocol a user's system implements, and :func:`train`
(Algorithm 1 with TensorBoard logs, checkpoints and results) with its options
:class:`TrainOptions`.

The names below are imported on first use (``torch_mpcrl.MPC`` imports torch,
cvxpy and the solver then), so that ``import torch_mpcrl`` is quick: the
command line parses and checks its flags before the heavy imports. Importing
the package registers the gymnasium ids ``torch_mpcrl/LQR-v0`` and
``torch_mpcrl/CartPendulum-v0``.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

#: public name -> the module that defines it
_EXPORTS = {
    "MPC": "torch_mpcrl.mpc",
    "NonlinearMPC": "torch_mpcrl.mpc",
    "MPCSolution": "torch_mpcrl.mpc",
    "MPCSolveError": "torch_mpcrl.mpc",
    "QuadraticCost": "torch_mpcrl.mpc",
    "SoftConstraints": "torch_mpcrl.mpc",
    "LinearModel": "torch_mpcrl.mpc",
    "Bounds": "torch_mpcrl.mpc",
    "NativeQP": "torch_mpcrl.qp",
    "QPSolveError": "torch_mpcrl.qp",
    "IDWVariance": "torch_mpcrl.idw",
    "Task": "torch_mpcrl.task",
    "TaskDefaults": "torch_mpcrl.task",
    "check_task": "torch_mpcrl.task",
    "train": "torch_mpcrl.training",
    "TrainOptions": "torch_mpcrl.training",
    "TrainResult": "torch_mpcrl.training",
    "OptionsError": "torch_mpcrl.training",
    "TrainingError": "torch_mpcrl.training",
    "RunFolderError": "torch_mpcrl.training",
    "Interrupted": "torch_mpcrl.training",
    "LockstepQLearning": "torch_mpcrl.training",
    "LockstepDPG": "torch_mpcrl.training",
    "AgentSpec": "torch_mpcrl.training",
}
_SUBPACKAGES = ("envs", "explore", "idw", "mpc", "qp", "task", "training")

__all__ = [
    "MPC",
    "NonlinearMPC",
    "MPCSolution",
    "MPCSolveError",
    "QuadraticCost",
    "SoftConstraints",
    "LinearModel",
    "Bounds",
    "NativeQP",
    "QPSolveError",
    "IDWVariance",
    "Task",
    "TaskDefaults",
    "check_task",
    "train",
    "TrainOptions",
    "TrainResult",
    "OptionsError",
    "TrainingError",
    "RunFolderError",
    "Interrupted",
    "LockstepQLearning",
    "LockstepDPG",
    "AgentSpec",
    "envs",
]  # the names of _EXPORTS and envs (tests/test_architecture.py checks)

if TYPE_CHECKING:  # what type checkers and the API reference see
    from torch_mpcrl import envs
    from torch_mpcrl.idw import IDWVariance
    from torch_mpcrl.mpc import (
        MPC,
        Bounds,
        LinearModel,
        MPCSolution,
        MPCSolveError,
        NonlinearMPC,
        QuadraticCost,
        SoftConstraints,
    )
    from torch_mpcrl.qp import NativeQP, QPSolveError
    from torch_mpcrl.task import Task, TaskDefaults, check_task
    from torch_mpcrl.training import (
        AgentSpec,
        Interrupted,
        LockstepDPG,
        LockstepQLearning,
        OptionsError,
        RunFolderError,
        TrainingError,
        TrainOptions,
        TrainResult,
        train,
    )


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
    elif name in _SUBPACKAGES:
        value = importlib.import_module(f"torch_mpcrl.{name}")
    else:
        raise AttributeError(f"module 'torch_mpcrl' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*__all__, "__version__"])


def _register_gymnasium_ids() -> None:
    """``gymnasium.make("torch_mpcrl/LQR-v0")`` after ``import torch_mpcrl`` (the env classes load on first make)."""
    try:
        import gymnasium
    except ImportError:  # pragma: no cover - gymnasium is a dependency
        return
    for env_id, cls in (("torch_mpcrl/LQR-v0", "LQREnv"), ("torch_mpcrl/CartPendulum-v0", "CartPendulumEnv")):
        if env_id not in gymnasium.registry:  # the episode length is the env's own (Config.episode_length)
            gymnasium.register(id=env_id, entry_point=f"torch_mpcrl.envs.gym:{cls}")


_register_gymnasium_ids()
