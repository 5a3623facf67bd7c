"""torch_mpcrl: reinforcement learning with MPC as the function approximator, in PyTorch.

An implementation of "Variance-driven exploration for learning-based MPC":
the parametric MPC (5)-(7) as a cvxpylayers module (:class:`MPC`), its native
batched QP backend (:class:`NativeQP`), the IDW variance (18)-(24), (27)-(28)
(:class:`IDWVariance`), the paper's two tasks (:mod:`torch_mpcrl.envs`), the
:class:`Task` protocol a user's system implements, and :func:`train`
(Algorithm 1 with TensorBoard logs, checkpoints and results).
"""

from torch_mpcrl.idw import IDWVariance
from torch_mpcrl.mpc import MPC, Bounds, LinearModel, MPCSolution, MPCSolveError, QuadraticCost, SoftConstraints
from torch_mpcrl.qp import NativeQP, QPSolveError
from torch_mpcrl.task import Task, TaskDefaults, check_task
from torch_mpcrl.training import (AgentSpec, Interrupted, LockstepQLearning, OptionsError, RunFolderError,
                                  TrainingError, TrainOptions, TrainResult, train)
from torch_mpcrl import envs  # noqa: E402  (torch_mpcrl.envs.make works after import torch_mpcrl)

__all__ = [
    "MPC",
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
    "TrainResult",
    "envs",
]
__version__ = "0.1.0"
