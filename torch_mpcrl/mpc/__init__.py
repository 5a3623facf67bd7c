"""The parametric MPC (5)-(7) of the paper, above :mod:`torch_mpcrl.qp` (which it imports, never the reverse).

Modules, from the top:

* :mod:`~torch_mpcrl.mpc.module`: :class:`MPC`, the ``nn.Module`` (checks, backend
  choice, dispatch to a solve path).
* :mod:`~torch_mpcrl.mpc.structured`: backend "native", (5) reduced once to its free
  directions, warm-started active set with a DAQP / interior-point fallback.
* :mod:`~torch_mpcrl.mpc.fixed`: :class:`FixedThetaMPC` (``MPC.at``), the structured
  path with everything that depends on theta formed once; its host (NumPy) form runs
  the kernels of :mod:`~torch_mpcrl.mpc._host` (Numba).
* :mod:`~torch_mpcrl.mpc.layer`: backends "native-layer" and "diffcp", the cvxpy
  program (5) in a ``CvxpyLayer``.
* :mod:`~torch_mpcrl.mpc.ocp`: backend "ocp" (the default with theta in the model (5b)
  or the bounds (5c)-(5d)), (5) stage by stage on the Riccati interior point of
  :mod:`torch_mpcrl.qp.ocp_interior`.
* :mod:`~torch_mpcrl.mpc.sparse`: backend "sparse" (on request only), (5) reduced per
  row by a QR of its equalities.
* :mod:`~torch_mpcrl.mpc.sensitivity`: the envelope-theorem gradients of the value.
* :mod:`~torch_mpcrl.mpc.nonlinear`: :class:`NonlinearMPC`, (5) with a nonlinear model and costs,
  solved by the SQP of :mod:`~torch_mpcrl.mpc.sqp` on the stage-wise QP core.
* :mod:`~torch_mpcrl.mpc.problem`: the data types, :class:`MPCSolveError`, input checks
  and :func:`one_thread`.

How (5) is solved (backend "native", the default where it applies): the reduced QPs
of the batch by a warm-started primal-dual active-set method (exact KKT check) with a
compiled (DAQP) or interior-point cold solve for rows whose warm start fails; values
and their gradients by the envelope theorem, the action's gradient by the exact solve
on the solution's active set.
"""

from torch_mpcrl.mpc.fixed import FixedThetaMPC
from torch_mpcrl.mpc.module import MPC
from torch_mpcrl.mpc.nonlinear import NonlinearMPC
from torch_mpcrl.mpc.problem import (
    Bounds,
    LinearModel,
    MPCSolution,
    MPCSolveError,
    QuadraticCost,
    SoftConstraints,
    one_thread,
)

__all__ = [
    "MPC",
    "NonlinearMPC",
    "FixedThetaMPC",
    "MPCSolution",
    "MPCSolveError",
    "QuadraticCost",
    "SoftConstraints",
    "LinearModel",
    "Bounds",
    "one_thread",
]
