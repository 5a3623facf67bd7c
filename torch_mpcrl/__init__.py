"""torch_mpcrl: reinforcement learning with MPC as the function approximator, in PyTorch.

An implementation of "Variance-driven exploration for learning-based MPC":
the parametric MPC (5)-(7) as a cvxpylayers module (:class:`MPC`), its native
batched QP backend (:class:`NativeQP`), the IDW variance (18)-(24), (27)-(28)
(:class:`IDWVariance`), and the paper's two tasks (:mod:`torch_mpcrl.envs`).
"""

from torch_mpcrl.idw import IDWVariance
from torch_mpcrl.mpc import MPC, MPCSolution, MPCSolveError, QuadraticCost, SoftConstraints
from torch_mpcrl.qp import NativeQP, QPSolveError

__all__ = [
    "MPC",
    "MPCSolution",
    "MPCSolveError",
    "QuadraticCost",
    "SoftConstraints",
    "NativeQP",
    "QPSolveError",
    "IDWVariance",
]
__version__ = "0.1.0"
