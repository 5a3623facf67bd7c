"""The QP solvers of torch_mpcrl: the lowest floor (it imports nothing of :mod:`torch_mpcrl.mpc`).

Every solver here works on a reduced, batched QP

    min_w 1/2 w'H w + g'w   s.t.   G w <= h   [and F w = f]

and :mod:`torch_mpcrl.mpc` reduces the MPC (5)-(7) of the paper to that form. Modules:

* :mod:`~torch_mpcrl.qp.native`: :class:`NativeQP`, a cvxpylayers ``SolverInterface``
  (the equalities of the cone program eliminated once, the QPs solved in torch).
* :mod:`~torch_mpcrl.qp.interior`: :func:`solve_reduced` (interior point with its
  proximal rescue and verified infeasibility / unboundedness certificates, NativeQP's
  solver) and :func:`interior_point` (the bare Mehrotra iteration, the MPC's cold solve).
* :mod:`~torch_mpcrl.qp.active_set`: :func:`solve_active_set` (warm-started primal-dual
  active set), :func:`solve_on_active_set` (the exact Schur solve on a given active set),
  :func:`daqp_active_set` (the compiled cold solve) and :func:`active_order`.
* :mod:`~torch_mpcrl.qp.riccati`: the stage-wise (OCP-structured) QP :class:`OCPQP` and the
  Riccati recursion of its Newton / KKT system (:func:`riccati_factor`, :func:`riccati_solve`;
  compiled on the CPU by :mod:`~torch_mpcrl.qp._riccati_host`).
* :mod:`~torch_mpcrl.qp.ocp_interior`: :func:`solve_ocp`, the batched interior point for that QP
  (cold or warm-started), and :func:`solve_ocp_with_retries` (its cold retries).
* :mod:`~torch_mpcrl.qp.ocp_kkt`: :func:`polish` (that QP solved exactly on its active set),
  :func:`solve_ocp_active_set` (primal-dual active-set steps, the first try of the MPC and the SQP)
  and :class:`OCPSensitivity`, the implicit-function derivative of its optimum on the
  active set (:func:`kkt_solve`).
* :mod:`~torch_mpcrl.qp._cvxpylayers`: the one module that imports cvxpylayers' private
  names (:data:`SUPPORTED` says which release), with :func:`native_layer_call`.
* :mod:`~torch_mpcrl.qp.base`: :class:`QPSolveError`, :data:`STATUS`, :func:`bmv` and
  :func:`null_space` (the one equality elimination of the constant QPs, NativeQP's and the MPC's).

The names below are this package's public seam, for :mod:`torch_mpcrl.mpc`, the tests
and the benchmarks.
"""

from torch_mpcrl.qp._cvxpylayers import SUPPORTED, CvxpyLayer, native_layer_call
from torch_mpcrl.qp.active_set import active_order, daqp_active_set, solve_active_set, solve_on_active_set
from torch_mpcrl.qp.base import STATUS, QPSolveError, bmv, null_space
from torch_mpcrl.qp.interior import interior_point, solve_reduced
from torch_mpcrl.qp.native import NativeQP
from torch_mpcrl.qp.ocp_interior import solve_ocp, solve_ocp_with_retries
from torch_mpcrl.qp.ocp_kkt import OCPSensitivity, active_set, kkt_solve, polish, solve_ocp_active_set
from torch_mpcrl.qp.riccati import OCPQP, OCPSolution, RiccatiFactors, riccati_factor, riccati_solve

__all__ = [
    "NativeQP",
    "QPSolveError",
    "STATUS",
    "SUPPORTED",
    "CvxpyLayer",
    "native_layer_call",
    "bmv",
    "null_space",
    "solve_reduced",
    "interior_point",
    "solve_active_set",
    "solve_on_active_set",
    "daqp_active_set",
    "active_order",
    "OCPQP",
    "OCPSolution",
    "OCPSensitivity",
    "solve_ocp",
    "solve_ocp_with_retries",
    "solve_ocp_active_set",
    "kkt_solve",
    "riccati_factor",
    "riccati_solve",
    "active_set",
    "polish",
    "RiccatiFactors",
]
