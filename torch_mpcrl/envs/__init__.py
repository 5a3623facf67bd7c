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

from torch_mpcrl.envs.cartpole import CartPole
from torch_mpcrl.envs.gym import GymnasiumTask, from_gymnasium  # registers the gymnasium ids
from torch_mpcrl.envs.lqr import LQR
from torch_mpcrl.envs.registry import ENVS, make

__all__ = ["ENVS", "make", "LQR", "CartPole", "from_gymnasium", "GymnasiumTask"]
