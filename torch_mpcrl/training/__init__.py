"""Training: Q-learning (14) with the paper's explorers for agents in lockstep, run folders, TensorBoard, Ray.

Floors, lowest first (each module imports only from those above it in this list):

=================  ===================================================================
``options``        :class:`TrainOptions`, the one list of a run's options (no torch)
``qlearning``      TD error (12)/(14), p-step targets (26), Gauss-Newton step, records
``agents``         the agents, their generators, explorers and IDW data sets
``optim``          the optimiser of theta_tilde
``steps``          the MPC solves of one step
``lockstep``       :class:`LockstepQLearning`, Algorithm 1 for agents in lockstep
``dpg``            LSTD-DPG's equations: compatible and monomial features, LSTD solves, policy gradient
``lockstep_dpg``   :class:`LockstepDPG`, LSTD-DPG with the MPC as actor for agents in lockstep
``results``        tables, results.json, figures, :class:`TrainResult`
``run_folder``     run folders, config.json, checkpoints, Ctrl-C
``logs``           TensorBoard scalars and figures
``loop``           one run in this process, top to bottom
``cluster``        the agents as lockstep groups on Ray Tune
``api``            :func:`train`
``cli``            ``train.py``'s command line, derived from :class:`TrainOptions`
=================  ===================================================================
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

#: public name -> the module that defines it (imported on first use: ``cli`` and ``options`` need no torch)
_EXPORTS = {
    "train": "api",
    "TrainOptions": "options",
    "OptionsError": "options",
    "TrainResult": "results",
    "TrainingError": "qlearning",
    "RunFolderError": "run_folder",
    "Interrupted": "run_folder",
    "GroupFailed": "cluster",
    "LockstepQLearning": "lockstep",
    "LockstepDPG": "lockstep_dpg",
    "AgentSpec": "qlearning",
    "BatchLog": "qlearning",
}

__all__ = [
    "train",
    "TrainOptions",
    "OptionsError",
    "TrainResult",
    "TrainingError",
    "RunFolderError",
    "Interrupted",
    "GroupFailed",
    "LockstepQLearning",
    "LockstepDPG",
    "AgentSpec",
    "BatchLog",
]  # the names of _EXPORTS

if TYPE_CHECKING:
    from torch_mpcrl.training.api import train
    from torch_mpcrl.training.cluster import GroupFailed
    from torch_mpcrl.training.lockstep import LockstepQLearning
    from torch_mpcrl.training.lockstep_dpg import LockstepDPG
    from torch_mpcrl.training.options import OptionsError, TrainOptions
    from torch_mpcrl.training.qlearning import AgentSpec, BatchLog, TrainingError
    from torch_mpcrl.training.results import TrainResult
    from torch_mpcrl.training.run_folder import Interrupted, RunFolderError


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'torch_mpcrl.training' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"torch_mpcrl.training.{_EXPORTS[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
