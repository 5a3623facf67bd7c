"""The parametric MPC of the paper as a torch module: eqs. (5)-(7).

    V_theta(s) = min_{x,u,sigma}  V0 - lambda_theta(s) + gamma^N T_theta(x_N) + psi_N' sigma_N
                                  + sum_{k<N} gamma^k l_theta(x_k, u_k) + psi' sigma_k        (5a)
                 s.t. x_{k+1} = A x_k + B u_k + c,  x_0 = s                                   (5b)
                      C x_k + D u_k <= e + sigma_k,  C_N x_N <= e_N + sigma_N                  (5c)
                      sigma >= 0,  u_min <= u_k <= u_max                                       (5d)

    Q_theta(s, a) = the same with u_0 = a                                                      (7)
    pi_theta(s)   = u_0                                                                        (6)

:class:`MPC` checks the problem and the inputs and hands each solve to the path of its
backend (``MPC.backend``): the structured reduction (:mod:`~torch_mpcrl.mpc.structured`,
"native"), the cvxpy program in a CvxpyLayer (:mod:`~torch_mpcrl.mpc.layer`,
"native-layer" and "diffcp"), the stage-wise Riccati core (:mod:`~torch_mpcrl.mpc.ocp`,
"ocp", theta in the model or bounds) or the per-row sparse form (:mod:`~torch_mpcrl.mpc.sparse`,
"sparse"). :meth:`MPC.at` gives the
:class:`~torch_mpcrl.mpc.fixed.FixedThetaMPC` of the structured path.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import torch

from torch_mpcrl.mpc.fixed import FixedThetaMPC
from torch_mpcrl.mpc.layer import solve_layer
from torch_mpcrl.mpc.ocp import solve_ocp_path
from torch_mpcrl.mpc.problem import (
    BoundsFn,
    CostFn,
    ModelFn,
    MPCSolution,
    QuadraticCost,
    SoftConstraints,
    StorageFn,
    _batch_inputs,
    _check_problem,
    _check_solver_options,
    _choose_backend,
    _discounts,
    _evaluate_cost,
    one_thread,
)
from torch_mpcrl.mpc.sparse import solve_sparse
from torch_mpcrl.mpc.structured import solve_structured
from torch_mpcrl.qp import NativeQP

if TYPE_CHECKING:  # annotations only
    from torch_mpcrl.mpc.structured import _Program
    from torch_mpcrl.qp import CvxpyLayer

__all__ = ["MPC"]


class MPC(torch.nn.Module):
    """Parametric MPC (5)-(7), batched over states and parameters.

    Parameters
    ----------
    A, B : array_like
        Prediction model x+ = A x + B u + c, shapes (n, n) and (n, m).
    horizon : int
        Prediction horizon N >= 1.
    cost : callable
        ``cost(theta)`` maps parameter rows (B, p) to a :class:`QuadraticCost`.
    theta0 : array_like
        Initial parameter vector (p,); stored as the ``nn.Parameter`` ``theta``.
    theta_names : sequence of str, optional
        One name per entry of theta (for logging); default ``theta_0, ...``.
    gamma : float
        Discount factor in (0, 1].
    c : array_like, optional
        Affine term of the prediction model (n,).
    u_min, u_max : array_like, optional
        Hard input bounds (m,); entries may be infinite.
    soft : SoftConstraints, optional
        Softened polytopic state/input constraints (5c)-(5d).
    storage : callable, optional
        Storage function ``lambda_theta(s)`` as ``storage(theta, state) -> (B,)``;
        subtracted from the value as in (5a). It does not change the minimiser.
    model : callable, optional
        theta in the prediction model (5b): ``model(theta)`` maps rows (B, p) to a
        :class:`LinearModel` ``(A (B, n, n), B (B, n, m), c (B, n))``; ``A``, ``B``
        and ``c`` above then give the shapes (and the nominal model) only.
    bounds : callable, optional
        theta in the bounds (5c)-(5d): ``bounds(theta)`` maps rows (B, p) to a
        :class:`Bounds` (input bounds ``u_min``, ``u_max`` (B, m), finite where the
        constant ones above are; soft-constraint right-hand sides ``e`` (B, n_c)
        and ``e_N`` (B, n_cN)); fields left None keep the constant ones.
        With ``model`` or ``bounds`` the constraint matrix of (5) varies with
        theta, and backends ``"ocp"`` (the default there) and ``"sparse"`` solve it.
        ``"ocp"`` (:mod:`torch_mpcrl.mpc.ocp`): (5) stage by stage, every row solved by
        a batched interior point whose Newton step is a Riccati recursion (O(N)) and
        polished on its active set; the value's gradients by the envelope theorem (with
        the model's multipliers, the recursion's costates), u_0's by the KKT system on the
        active set (one more Riccati solve in the backward pass, for all parameters).
        ``model(theta)`` may also return stage-varying tensors A (B, N, n, n),
        B (B, N, n, m), c (B, N, n). A theta given as one vector (p,) is shared by the
        batch: model, cost and bounds are formed once.
    backend : {None, "native", "native-layer", "diffcp", "sparse", "ocp"}
        The solver of (5); a requested backend is used or raises ValueError, never
        swapped. ``None`` (default) chooses: ``"ocp"`` with ``model`` or ``bounds``,
        else ``"native-layer"`` with soft constraints, else ``"native"``;
        ``MPC.backend`` tells the choice.
        ``"native"``: the QP (5) reduced once to its free directions and
        solved batched in torch by a warm-started active-set method (each row starts
        from the active set of the previous call with the same batch size, so an
        agent's consecutive solves usually take one linear solve), with an
        interior-point fallback; values and duals are exact (a KKT check), the
        action's gradient is the active-set KKT derivative (``MPC.structured``;
        not for soft constraints, whose slacks have no curvature).
        ``"native-layer"``: the ``CvxpyLayer`` of (5) with
        :class:`~torch_mpcrl.qp.NativeQP`, the batched interior-point backend.
        ``"diffcp"``: cvxpylayers' default backend (Clarabel inside diffcp), the
        reference; its action gradients use ``mode="dense"`` (the default lsqr
        mode gave action gradients 60-140 % off on the cart pendulum).
        ``"ocp"``: the stage-wise Riccati interior point (any MPC; above).
        ``"sparse"``: the per-row sparse form (any MPC): a complete QR of each row's
        equalities, dense KKT; kept on request, ~10x slower than ``"ocp"`` on the
        Frey benchmark (``benchmarks/frey_core.py``).
    solver_options : dict, optional
        For the native backends: ``tol`` (KKT tolerance, 1e-10), ``max_iter``
        (interior-point iterations, 60), ``active_set_iterations`` (8: active-set
        steps before the interior point takes a row; ``"ocp"`` stops them early where a
        step solves fewer than half the rows left, 0 skips them) and, for ``"native"``,
        ``fallback`` (``"daqp"``: the compiled
        DAQP solver for rows whose warm start fails, on CPU; ``"ipm"``: the batched
        interior point only); for ``"ocp"``, ``warm_start`` (False): start from the last
        solution of the same batch size and kind (V or Q rows), shifted by one stage:
        the active-set steps from its active set, the interior point from its point
        (closed loop on the Frey problem at umax 1: 12-16 -> 5 interior-point iterations
        a call; with a 5-stage horizon and states leaving the last prediction it took
        more: 55 -> 64); the same optimum either way. Retry policy: a solve that runs out of
        interior-point iterations is solved once more with four times the limit
        (``solver_stats["retries"]``; for ``"ocp"`` cold, first with Mehrotra's corrector,
        then centred); if that fails too, ``solver_stats["failures"]``
        grows and :class:`MPCSolveError` is raised. Solutions that violate the MPC's
        own constraints are never returned.
    dtype : torch.dtype
        Floating type of theta and of all computations (float64 by default).
    cost_affine : bool
        Declare ``cost(theta)`` affine in theta (e.g. theta holds references, V0 and
        weights that are linear in it). Then d (cost data) / d theta is a constant:
        :class:`FixedThetaMPC` forms it once and keeps it through
        :meth:`FixedThetaMPC.update` (the trainer's per-step updates of theta then
        need no autograd pass through ``cost``). Checked when a FixedThetaMPC is
        made: the Jacobian at its rows must equal the one at perturbed rows.

    Raises
    ------
    ValueError
        For inconsistent shapes, a horizon < 1, gamma outside (0, 1], bounds
        with u_min > u_max, an unknown backend, or a backend that cannot solve this
        MPC (``"native"`` with soft constraints; any but ``"ocp"`` or ``"sparse"``
        with ``model`` or ``bounds``).

    Examples
    --------
    >>> import torch
    >>> def cost(theta):  # theta = [x_ref (1), V0 (1)]
    ...     B = theta.shape[0]
    ...     eye = torch.eye(2, dtype=theta.dtype).expand(B, 2, 2)
    ...     z_ref = torch.cat([theta[:, :1], torch.zeros_like(theta[:, :1])], 1)
    ...     return QuadraticCost(eye, z_ref, eye[:, :1, :1], theta[:, :1], theta[:, 1])
    >>> mpc = MPC([[1.0]], [[1.0]], horizon=5, cost=cost, theta0=[0.5, 0.0],
    ...           gamma=0.9, u_min=[-1.0], u_max=[1.0])
    >>> sol = mpc(torch.zeros(3, 1, dtype=torch.float64))   # V(s), pi(s)
    >>> sol.value.shape, sol.action.shape
    (torch.Size([3]), torch.Size([3, 1]))
    >>> q = mpc.q_value(torch.zeros(1, dtype=torch.float64), torch.tensor([0.2], dtype=torch.float64))
    >>> bool(q > mpc.value(torch.zeros(1, dtype=torch.float64)))
    True
    """

    # non-persistent buffers (registered in __init__), in the MPC's dtype
    _A: torch.Tensor  #: (n, n)
    _B: torch.Tensor  #: (n, m)
    _c: torch.Tensor  #: (n,)
    _u_min: torch.Tensor  #: (m,), entries may be -inf
    _u_max: torch.Tensor  #: (m,), entries may be +inf
    _discount: torch.Tensor  #: (N + 1,) gamma^k

    def __init__(
        self,
        A: np.typing.ArrayLike,
        B: np.typing.ArrayLike,
        horizon: int,
        cost: CostFn,
        theta0: np.typing.ArrayLike,
        theta_names: Sequence[str] | None = None,
        gamma: float = 1.0,
        c: np.typing.ArrayLike | None = None,
        u_min: np.typing.ArrayLike | None = None,
        u_max: np.typing.ArrayLike | None = None,
        soft: SoftConstraints | None = None,
        storage: StorageFn | None = None,
        backend: Literal["native", "native-layer", "diffcp", "sparse", "ocp"] | None = None,
        model: ModelFn | None = None,
        bounds: BoundsFn | None = None,
        solver_options: dict | None = None,
        dtype: torch.dtype = torch.float64,
        cost_affine: bool = False,
    ) -> None:
        super().__init__()
        self.cost_affine = bool(cost_affine)
        A, B, c, u_min, u_max, theta0_t, names, soft = _check_problem(
            A, B, horizon, gamma, c, u_min, u_max, theta0, theta_names, soft, dtype
        )
        n, m = B.shape
        self.n_state, self.n_action, self.horizon, self.gamma = n, m, int(horizon), float(gamma)
        self.solver_options = dict(solver_options or {})
        #: counts of native solves retried with a larger iteration limit, and of failed calls
        self.solver_stats = {"retries": 0, "failures": 0}
        _check_solver_options(self.solver_options)
        for name, fn in (("model", model), ("bounds", bounds)):
            if fn is not None and not callable(fn):
                raise TypeError(f"{name} must be a callable of theta; got {type(fn).__name__}")
        #: the backend that solves (5): the one requested, or the one chosen for ``backend=None``
        self.backend = _choose_backend(backend, soft, model, bounds)
        if self.backend != "diffcp":
            NativeQP(**{k: v for k, v in self.solver_options.items() if k in ("tol", "max_iter")})
        if int(self.solver_options.get("active_set_iterations", 8)) < 0:
            raise ValueError("solver_options['active_set_iterations'] must be >= 0")
        self._model_fn, self._bounds_fn = model, bounds
        self._programs: dict[tuple[torch.dtype, torch.device], _Program] = {}
        self._warm: dict[tuple, Any] = {}  # (batch size, device) -> active set of the last structured solve;
        # ("ocp", batch size, device, V rows) -> last solution of backend "ocp" (solver_options["warm_start"])
        self.theta_names = names
        self.cost = cost
        self.storage = storage
        self.theta = torch.nn.Parameter(theta0_t.clone())
        self._model: tuple[np.ndarray, np.ndarray, np.ndarray] = (A, B, c)
        self._u_bounds: tuple[np.ndarray, np.ndarray] = (u_min, u_max)
        self._soft: SoftConstraints | None = soft
        self._layers: dict[bool, tuple[CvxpyLayer, int]] = {}
        self.register_buffer("_A", torch.as_tensor(A, dtype=dtype), persistent=False)
        self.register_buffer("_B", torch.as_tensor(B, dtype=dtype), persistent=False)
        self.register_buffer("_c", torch.as_tensor(c, dtype=dtype), persistent=False)
        self.register_buffer("_u_min", torch.as_tensor(u_min, dtype=dtype), persistent=False)
        self.register_buffer("_u_max", torch.as_tensor(u_max, dtype=dtype), persistent=False)
        self.register_buffer("_discount", _discounts(self.gamma, self.horizon, dtype), persistent=False)

    @property
    def structured(self) -> bool:
        """True when (5) is solved by the structured reduction (backend ``"native"``: no soft
        constraints, theta only in the cost), so that :meth:`at` is available."""
        return self.backend == "native"

    # ----------------------------------------------------------------- public
    def forward(
        self,
        state: torch.Tensor,
        action: torch.Tensor | None = None,
        theta: torch.Tensor | None = None,
        fixed: torch.Tensor | None = None,
    ) -> MPCSolution:
        """Solve (5) for V_theta(s), or (7) for Q_theta(s, a) when ``action`` is given.

        Parameters
        ----------
        state : torch.Tensor
            (B, n) or (n,).
        action : torch.Tensor, optional
            (B, m) or (m,): fix u_0 = a and return Q_theta(s, a) as ``value``.
        theta : torch.Tensor, optional
            Parameter rows (B, p) or one vector (p,); default the module's ``theta``.
        fixed : torch.Tensor, optional
            (B,) bool, with ``action``: the rows that fix u_0 = a and give Q (7); the
            other rows give V (5) and ignore their action. V and Q rows are solved in
            one batched call (the trainer's step does this). Default: every row.

        Returns
        -------
        MPCSolution
            ``value`` (B,) differentiable w.r.t. theta, state and action
            (envelope theorem, exact); ``action`` (B, m) differentiable through
            the solver's backward pass; predicted ``states`` and ``inputs``.
            Unbatched inputs give unbatched outputs.

        Raises
        ------
        ValueError
            For a wrong shape or dtype, a non-finite input, or a stage weight
            that is not positive definite.
        MPCSolveError
            If the QP of any batch row is not solved to tolerance.
        """
        return self._solve(state, action, theta, differentiable_action=True, fixed=fixed)

    def value(self, state: torch.Tensor, theta: torch.Tensor | None = None) -> torch.Tensor:
        """V_theta(s) of (5a), (B,), with exact gradients in theta and s (envelope theorem).

        ``state`` and ``theta`` as in :meth:`forward`; the action is not differentiated
        (cheaper than ``forward(state).value``). Raises as :meth:`forward`.
        """
        return self._solve(state, None, theta, differentiable_action=False).value

    def q_value(self, state: torch.Tensor, action: torch.Tensor, theta: torch.Tensor | None = None) -> torch.Tensor:
        """Q_theta(s, a) of (7), (B,), with exact gradients in theta, s and a (envelope theorem).

        ``state``, ``action`` and ``theta`` as in :meth:`forward`. Raises as :meth:`forward`.
        """
        return self._solve(state, action, theta, differentiable_action=False).value

    def policy(self, state: torch.Tensor, theta: torch.Tensor | None = None) -> torch.Tensor:
        """pi_theta(s) = u_0 of (6), (B, m), differentiable through the solver (the exact
        solve on the optimum's active set).

        ``state`` and ``theta`` as in :meth:`forward`. Raises as :meth:`forward`.
        """
        return self._solve(state, None, theta, differentiable_action=True).action

    def at(self, theta: torch.Tensor) -> FixedThetaMPC:
        """The MPC at fixed parameter rows (R, p), for many fast solves: :class:`FixedThetaMPC`.

        Keeps everything of the structured path (5) that depends on theta alone; its
        :meth:`FixedThetaMPC.solve` gives the values, actions and dV/dtheta of
        :meth:`forward` (to 1e-12).

        Raises
        ------
        ValueError
            If the MPC is not :attr:`structured` (soft constraints, theta in the model
            or bounds, or a layer backend), or for a bad theta or cost.
        """
        return FixedThetaMPC(self, theta)

    # ---------------------------------------------------------------- private
    def _solve(
        self,
        state: torch.Tensor,
        action: torch.Tensor | None,
        theta: torch.Tensor | None,
        differentiable_action: bool,
        fixed: torch.Tensor | None = None,
    ) -> MPCSolution:
        with one_thread():
            state, action, theta, fixed, B, unbatched = _batch_inputs(self, state, action, theta, fixed)
            if self.backend == "ocp":  # forms cost(theta) itself (once for a shared theta)
                sol = solve_ocp_path(self, state, theta, action, fixed, differentiable_action)
                return MPCSolution(*(t[0] for t in sol)) if unbatched and B == 1 else sol
            qc = self._cost(theta, B)
            if self.backend == "sparse":
                sol = solve_sparse(self, state, theta, action, fixed, qc, differentiable_action)
            elif self.structured:
                if action is not None and fixed is None:
                    fixed = torch.ones(B, dtype=torch.bool, device=state.device)
                sol = solve_structured(self, state, theta, action, fixed, qc, differentiable_action)
            else:
                sol = solve_layer(self, state, theta, action, fixed, qc, differentiable_action)
            return MPCSolution(*(t[0] for t in sol)) if unbatched and B == 1 else sol

    def _cost(
        self, theta: torch.Tensor, B: int, check_weights: bool = True, check_finite: bool = True
    ) -> QuadraticCost:
        """``cost(theta)`` checked (:func:`torch_mpcrl.mpc.problem._evaluate_cost`)."""
        return _evaluate_cost(self.cost, theta, B, self.n_state, self.n_action, check_weights, check_finite)
