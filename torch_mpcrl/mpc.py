"""The parametric MPC of the paper as a torch module: eqs. (5)-(7).

    V_theta(s) = min_{x,u,sigma}  V0 - lambda_theta(s) + gamma^N T_theta(x_N) + psi_N' sigma_N
                                  + sum_{k<N} gamma^k l_theta(x_k, u_k) + psi' sigma_k        (5a)
                 s.t. x_{k+1} = A x_k + B u_k + c,  x_0 = s                                   (5b)
                      C x_k + D u_k <= e + sigma_k,  C_N x_N <= e_N + sigma_N                  (5c)
                      sigma >= 0,  u_min <= u_k <= u_max                                       (5d)

    Q_theta(s, a) = the same with u_0 = a                                                      (7)
    pi_theta(s)   = u_0                                                                        (6)

with the quadratic stage and terminal costs l_theta(x, u) = (z - z_ref)' W (z - z_ref),
z = [x; u], and T_theta(x) = (x - x_ref)' P (x - x_ref). A task maps its parameter
vector theta to (W, z_ref, P, x_ref, V0) with a ``cost`` function. Optionally
theta also enters the model (``model(theta) -> LinearModel(A, B, c)``) and the
bounds (``bounds(theta) -> Bounds(u_min, u_max, e, e_N)``); such an MPC is solved
row by row in sparse form (:mod:`torch_mpcrl._sparse`). Otherwise the constraint
data of the QP stay constant, which the default path exploits.

Values and their gradients (the paper's "sensitivity analysis", [3]) use the
envelope theorem: at a primal-dual optimum, dV/dtheta is the partial derivative
of the Lagrangian with the solution held fixed, dV/ds is the dual of x_0 = s and
dQ/da the dual of u_0 = a. At a fixed solution (5a) is linear in the cost data,
so dV/dtheta = (statistics of the solution) . d cost(theta) / dtheta, exact
without differentiating the solver. The action u_0 is differentiated through the
exact solve on the solution's active set.

How (5) is solved (backend "native", the default): :class:`_Program` reduces it
once to its free directions; every call solves the reduced QPs of the batch by a
warm-started primal-dual active-set method (exact KKT check) with a compiled (DAQP)
or interior-point cold solve for rows whose warm start fails; :class:`FixedThetaMPC`
(``MPC.at``) keeps everything that depends on theta for many solves (on the CPU, for
up to ``_HOST_ROWS`` rows, in NumPy with the kernels of :mod:`torch_mpcrl._host`). Backends
"native-layer" and "diffcp" solve the same problem through a ``CvxpyLayer``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from types import SimpleNamespace
from typing import Literal, NamedTuple

import cvxpy as cp
import numpy as np
import torch

from torch_mpcrl._cvxpylayers import CustomLayerFunction as _CustomLayerFunction
from torch_mpcrl._cvxpylayers import CvxpyLayer
from torch_mpcrl._cvxpylayers import flatten_and_batch_params as _flatten_and_batch_params
from torch_mpcrl._cvxpylayers import recover_results as _recover_results
from torch_mpcrl import _host, _sparse
from torch_mpcrl._sparse import Bounds, LinearModel
from torch_mpcrl.qp import (NativeQP, QPSolveError, _active_order, _bmv, _daqp_active_set, _interior_point,
                            _schur_solve, _solve_active_set)

__all__ = ["MPC", "FixedThetaMPC", "MPCSolution", "MPCSolveError", "QuadraticCost", "SoftConstraints",
           "LinearModel", "Bounds"]


class QuadraticCost(NamedTuple):
    """Batched cost data of (5a); every field has a leading batch dimension B.

    l(x, u) = (z - stage_ref)' stage_weight (z - stage_ref),  z = [x; u];
    T(x) = (x - terminal_ref)' terminal_weight (x - terminal_ref); V0 = constant.
    """

    stage_weight: torch.Tensor  #: (B, n+m, n+m), positive definite
    stage_ref: torch.Tensor  #: (B, n+m)
    terminal_weight: torch.Tensor  #: (B, n, n), positive semidefinite
    terminal_ref: torch.Tensor  #: (B, n)
    constant: torch.Tensor  #: (B,)


class SoftConstraints(NamedTuple):
    """Polytopic constraints (5c) softened by slacks (5d) with linear penalties.

    C x_k + D u_k <= e + sigma_k for k < N and C_N x_N <= e_N + sigma_N, with
    sigma >= 0 and the penalties psi' sigma_k and psi_N' sigma_N in (5a).
    Leave C_N as None for no terminal constraint.
    """

    C: np.ndarray  #: (n_c, n)
    D: np.ndarray  #: (n_c, m)
    e: np.ndarray  #: (n_c,)
    psi: np.ndarray  #: (n_c,), >= 0
    C_N: np.ndarray | None = None  #: (n_cN, n)
    e_N: np.ndarray | None = None  #: (n_cN,)
    psi_N: np.ndarray | None = None  #: (n_cN,)


class MPCSolution(NamedTuple):
    """What one call of :class:`MPC` returns (batch-first)."""

    value: torch.Tensor  #: (B,) V_theta(s), or Q_theta(s, a) when an action was given
    action: torch.Tensor  #: (B, m) u_0, the policy pi_theta(s) (6)
    states: torch.Tensor  #: (B, N+1, n) predicted states
    inputs: torch.Tensor  #: (B, N, m) predicted inputs


class MPCSolveError(RuntimeError):
    """An MPC of the batch was not solved to tolerance.

    Attributes
    ----------
    rows : list[int]
        The failed batch rows.
    status : list[str]
        The solver's status for each failed row.
    """

    def __init__(self, rows: list[int], status: list[str], message: str) -> None:
        self.rows = list(rows)
        self.status = list(status)
        super().__init__(message)


CostFn = Callable[[torch.Tensor], QuadraticCost]
ModelFn = Callable[[torch.Tensor], LinearModel]
BoundsFn = Callable[[torch.Tensor], Bounds]
StorageFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


class MPC(torch.nn.Module):
    """Parametric MPC (5)-(7) on ``cvxpylayers``, batched over states and parameters.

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
        theta, and every backend gives way to the sparse path
        (``backend == "sparse"``, :mod:`torch_mpcrl._sparse`): (5) reduced per
        row on an orthonormal null-space basis of its equalities, the QPs solved
        by the batched interior point, the value's gradients by the envelope
        theorem (with the model's multipliers) and u_0's by the KKT system on the
        active set, exact as on the other paths; slower than the structured path
        (no warm start, a QR per row).
    backend : {"native", "native-layer", "diffcp"}
        ``"native"`` (default): the QP (5) reduced once to its free directions and
        solved batched in torch by a warm-started active-set method (each row starts
        from the active set of the previous call with the same batch size, so an
        agent's consecutive solves usually take one linear solve), with an
        interior-point fallback; values and duals are exact (a KKT check), the
        action's gradient is the active-set KKT derivative. MPCs with soft
        constraints use ``"native-layer"``.
        ``"native-layer"``: the ``CvxpyLayer`` of (5) with
        :class:`~torch_mpcrl.qp.NativeQP`, the batched interior-point backend.
        ``"diffcp"``: cvxpylayers' default backend (Clarabel inside diffcp), the
        reference; its action gradients use ``mode="dense"`` (the default lsqr
        mode gave action gradients 60-140 % off on the cart pendulum).
    solver_options : dict, optional
        For the native backends: ``tol`` (KKT tolerance, 1e-10), ``max_iter``
        (interior-point iterations, 60) and, for ``"native"``,
        ``active_set_iterations`` (8) and ``fallback`` (``"daqp"``: the compiled
        DAQP solver for rows whose warm start fails, on CPU; ``"ipm"``: the batched
        interior point only). Retry policy: a solve that runs out of
        interior-point iterations is solved once more with four times the limit
        (``solver_stats["retries"]``); if that fails too, ``solver_stats["failures"]``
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
        with u_min > u_max, or an unknown backend.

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
        backend: Literal["native", "native-layer", "diffcp"] = "native",
        model: ModelFn | None = None,
        bounds: BoundsFn | None = None,
        solver_options: dict | None = None,
        dtype: torch.dtype = torch.float64,
        cost_affine: bool = False,
    ) -> None:
        super().__init__()
        self.cost_affine = bool(cost_affine)
        A = np.atleast_2d(np.asarray(A, dtype=float))
        B = np.atleast_2d(np.asarray(B, dtype=float))
        n, m = B.shape
        if A.shape != (n, n):
            raise ValueError(f"A must have shape ({n}, {n}) to match B {B.shape}; got {A.shape}")
        if int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon must be an integer >= 1; got {horizon}")
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma must lie in (0, 1]; got {gamma}")
        if backend not in ("native", "native-layer", "diffcp"):
            raise ValueError(f"backend must be 'native', 'native-layer' or 'diffcp'; got {backend!r}")
        c = np.zeros(n) if c is None else np.asarray(c, dtype=float).reshape(-1)
        if c.shape != (n,):
            raise ValueError(f"c must have shape ({n},); got {c.shape}")
        u_min = np.full(m, -np.inf) if u_min is None else np.asarray(u_min, float).reshape(-1)
        u_max = np.full(m, np.inf) if u_max is None else np.asarray(u_max, float).reshape(-1)
        if u_min.shape != (m,) or u_max.shape != (m,):
            raise ValueError(f"u_min and u_max must have shape ({m},); got {u_min.shape}, {u_max.shape}")
        if np.any(u_min > u_max):
            raise ValueError(f"u_min must be <= u_max; got {u_min} > {u_max}")
        theta0_t = torch.as_tensor(np.asarray(theta0, dtype=float), dtype=dtype).reshape(-1)
        if not torch.isfinite(theta0_t).all():
            raise ValueError("theta0 must be finite")
        names = list(theta_names) if theta_names is not None else [f"theta_{i}" for i in range(theta0_t.numel())]
        if len(names) != theta0_t.numel():
            raise ValueError(f"theta_names must have {theta0_t.numel()} entries; got {len(names)}")
        if soft is not None:
            soft = _check_soft(soft, n, m)

        self.n_state, self.n_action, self.horizon, self.gamma = n, m, int(horizon), float(gamma)
        self.backend = backend
        self.solver_options = dict(solver_options or {})
        #: counts of native solves retried with a larger iteration limit, and of failed calls
        self.solver_stats = {"retries": 0, "failures": 0}
        unknown = sorted(set(self.solver_options) - {"tol", "max_iter", "active_set_iterations", "fallback"})
        if unknown:
            raise ValueError(f"unknown solver_options {unknown}; expected tol, max_iter, active_set_iterations, fallback")
        if self.solver_options.get("fallback", "daqp") not in ("daqp", "ipm"):
            raise ValueError(f"solver_options['fallback'] must be 'daqp' or 'ipm'; got {self.solver_options['fallback']!r}")
        if backend != "diffcp":
            NativeQP(**{k: v for k, v in self.solver_options.items() if k in ("tol", "max_iter")})
        if int(self.solver_options.get("active_set_iterations", 8)) < 0:
            raise ValueError("solver_options['active_set_iterations'] must be >= 0")
        if backend == "native" and soft is not None:
            backend = "native-layer"  # the slacks have no curvature: the reduced H would be singular
            self.backend = backend
        for name, fn in (("model", model), ("bounds", bounds)):
            if fn is not None and not callable(fn):
                raise TypeError(f"{name} must be a callable of theta; got {type(fn).__name__}")
        self._model_fn, self._bounds_fn = model, bounds
        if model is not None or bounds is not None:
            backend = self.backend = "sparse"
        #: the structured path of backend "native"
        self._structured = backend == "native"
        self._programs: dict = {}
        self._warm: dict[tuple, torch.Tensor] = {}  # (batch size, device) -> active set of the last solve
        self.theta_names = names
        self.cost = cost
        self.storage = storage
        self.theta = torch.nn.Parameter(theta0_t.clone())
        self._model = (A, B, c)
        self._u_bounds = (u_min, u_max)
        self._soft = soft
        self._layers: dict[bool, tuple[CvxpyLayer, int]] = {}
        self.register_buffer("_A", torch.as_tensor(A, dtype=dtype), persistent=False)
        self.register_buffer("_B", torch.as_tensor(B, dtype=dtype), persistent=False)
        self.register_buffer("_c", torch.as_tensor(c, dtype=dtype), persistent=False)
        self.register_buffer("_u_min", torch.as_tensor(u_min, dtype=dtype), persistent=False)
        self.register_buffer("_u_max", torch.as_tensor(u_max, dtype=dtype), persistent=False)
        self.register_buffer("_discount", _discounts(self.gamma, self.horizon, dtype), persistent=False)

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
        """V_theta(s) of (5a), (B,); exact gradient via the envelope theorem."""
        return self._solve(state, None, theta, differentiable_action=False).value

    def q_value(
        self, state: torch.Tensor, action: torch.Tensor, theta: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Q_theta(s, a) of (7), (B,); exact gradient via the envelope theorem."""
        return self._solve(state, action, theta, differentiable_action=False).value

    def policy(self, state: torch.Tensor, theta: torch.Tensor | None = None) -> torch.Tensor:
        """pi_theta(s) = u_0 of (6), (B, m), differentiable through the solver."""
        return self._solve(state, None, theta, differentiable_action=True).action

    @property
    def structured(self) -> bool:
        """True when (5) is solved by the structured reduction (theta only in the cost): :meth:`at` is available."""
        return self._structured

    def at(self, theta: torch.Tensor) -> "FixedThetaMPC":
        """The MPC at fixed parameter rows (R, p), for many fast solves: :class:`FixedThetaMPC`."""
        return FixedThetaMPC(self, theta)

    # ---------------------------------------------------------------- private
    def _solve(self, state, action, theta, differentiable_action: bool, fixed=None) -> MPCSolution:
        with _one_thread():
            return self._solve_in_thread(state, action, theta, differentiable_action, fixed)

    def _solve_in_thread(self, state, action, theta, differentiable_action: bool, fixed=None) -> MPCSolution:
        n, m, N = self.n_state, self.n_action, self.horizon
        dtype = self.theta.dtype
        state = _as_tensor(state, "state", dtype, self.theta.device)
        unbatched = state.dim() == 1
        state = _as_batch(state, "state", n, dtype)
        batch = [state.shape[0]]
        if action is not None:
            action = _as_batch(action, "action", m, dtype)
            batch.append(action.shape[0])
        theta = self.theta if theta is None else theta
        theta = _as_batch(theta, "theta", self.theta.numel(), dtype)
        batch.append(theta.shape[0])
        B = max(batch)
        if any(b not in (1, B) for b in batch):
            raise ValueError(f"batch sizes of state, action and theta must agree or be 1; got {batch}")
        state = state.expand(B, n)
        theta = theta.expand(B, -1)
        if fixed is not None:
            if action is None:
                raise ValueError("fixed needs an action")
            fixed = torch.as_tensor(fixed, device=state.device)
            if fixed.dtype != torch.bool or fixed.shape != (B,):
                raise ValueError(f"fixed must be a bool tensor of shape ({B},); got {fixed.dtype} {tuple(fixed.shape)}")
        if action is not None:
            action = action.expand(B, m)
        if action is not None and self._bounds_fn is None:
            outside = ((action < self._u_min - 1e-9) | (action > self._u_max + 1e-9)).any(1)
            if fixed is not None:
                outside &= fixed
            if bool(outside.any()):
                rows = torch.nonzero(outside).flatten().tolist()
                raise ValueError(f"action outside the input bounds in batch rows {rows}")
        qc = self._cost(theta, B)
        if self.backend == "sparse":
            sol = self._solve_sparse(state, theta, action, fixed, qc, differentiable_action)
            return MPCSolution(*(t[0] for t in sol)) if unbatched and B == 1 else sol
        if self._structured:
            if action is not None and fixed is None:
                fixed = torch.ones(B, dtype=torch.bool, device=state.device)
            sol = self._solve_program(state, theta, action, fixed, qc, differentiable_action)
            if unbatched and B == 1:
                sol = MPCSolution(*(t[0] for t in sol))
            return sol
        if fixed is not None and not bool(fixed.all()):
            raise ValueError(f"mixed V and Q rows (fixed) need the structured native backend; this MPC uses {self.backend!r}")
        W, z_ref, P, x_ref, V0 = qc

        layer, n_out = self._layer(action is not None)
        w_lin = -2.0 * torch.einsum("bij,bj->bi", W, z_ref)
        p_lin = -2.0 * torch.einsum("bij,bj->bi", P, x_ref)
        if self.backend != "diffcp":
            weights = (W, P)
        else:
            weights = (torch.linalg.cholesky(W).mT, _psd_factor(P))
        params = [*weights, w_lin, p_lin, state] + ([action] if action is not None else [])
        if not differentiable_action:
            params = [p.detach() for p in params]
        solver_args = {"mode": "dense"} if (self.backend == "diffcp" and torch.is_grad_enabled()
                                            and any(p.requires_grad for p in params)) else {}
        out = self._call_layer(layer, params, solver_args, B)
        x, u, nu_s = out[0], out[1], out[2]
        self._check_solution(x, u, state, action)

        # objective (5a) at the detached optimum: exact value, envelope gradients
        xd, ud = x.detach(), u.detach()
        z = torch.cat([xd[:, :N], ud], dim=2) - z_ref[:, None, :]
        disc = self._discount[:N]
        stage = torch.einsum("bki,bij,bkj->bk", z, W, z) @ disc
        e_N = xd[:, N] - x_ref
        value = V0 + stage + self._discount[N] * torch.einsum("bi,bij,bj->b", e_N, P, e_N)
        if self._soft is not None:
            sig = out[n_out - 1].detach()
            value = value + sig.reshape(B, -1) @ self._soft_penalty(dtype, sig.device)
        if self.storage is not None:
            value = value - self.storage(theta, state)
        # cvxpy's duals of x_0 == s and u_0 == a are -dV/ds and -dQ/da (checked by tests)
        value = value - ((state - state.detach()) * nu_s.detach()).sum(1)
        if action is not None:
            value = value - ((action - action.detach()) * out[3].detach()).sum(1)
        _check_finite(value)
        sol = MPCSolution(value, u[:, 0], x, u)
        if unbatched and B == 1:
            sol = MPCSolution(*(t[0] for t in sol))
        return sol

    def _solve_program(self, state, theta, action, fixed, qc, differentiable_action: bool) -> MPCSolution:
        """The structured native path: reduced QP, warm-started active set, envelope values."""
        n, m, N = self.n_state, self.n_action, self.horizon
        B = state.shape[0]
        prog = self._program(state.dtype, state.device)
        W, z_ref, P, x_ref, V0 = qc
        opts = self.solver_options
        tol = float(opts.get("tol", 1e-10))
        with torch.no_grad():
            Wd, zd, Pd, xd = W.detach(), z_ref.detach(), P.detach(), x_ref.detach()
            s = state.detach()
            xi_p = s @ prog.Y_s.T + prog.xi_c
            H = prog.hessian(Wd, Pd)
            g = prog.gradient(Wd, zd, Pd, xd, xi_p)
            h = prog.h0 - s @ prog.Gs.T
            if action is not None:
                f = action.detach() - (s @ prog.F_s.T + prog.F_c)
                exclude = fixed[:, None] & prog.u0_rows[None, :]
            else:
                f, exclude = None, None
            guess = self._warm.get((B, h.device))
            if guess is None or guess.shape != h.shape:
                guess = torch.zeros_like(h, dtype=torch.bool)
            w, lam, nu, active, ok = _solve_active_set(
                H, g, prog.G, h, guess, prog.F, f, fixed, exclude, tol=tol,
                iterations=int(opts.get("active_set_iterations", 8)))
            if not bool(ok.all()):
                w, lam, nu, active = self._fallback(prog, H, g, h, f, fixed, exclude, ok, w, lam, nu, active, tol)
            self._warm[(B, h.device)] = active
            xi = xi_p + w @ prog.Z.T
        if differentiable_action and torch.is_grad_enabled() and (
                state.requires_grad or W.requires_grad or z_ref.requires_grad or P.requires_grad
                or x_ref.requires_grad or (action is not None and action.requires_grad)):
            # the same solution, recomputed on its active set with autograd: the exact KKT derivative
            xi_p_ = state @ prog.Y_s.T + prog.xi_c
            H_ = prog.hessian(W, P)
            g_ = prog.gradient(W, z_ref, P, x_ref, xi_p_)
            h_ = prog.h0 - state @ prog.Gs.T
            f_ = None if action is None else action - (state @ prog.F_s.T + prog.F_c)
            L_ = torch.linalg.cholesky(H_)
            w_, _, _, _ = _schur_solve(L_, g_, prog.G, h_, active, prog.F, f_, fixed)
            xi_out = xi_p_ + w_ @ prog.Z.T
        else:
            xi_out = xi
        x = xi_out[:, : prog.nx].reshape(B, N + 1, n)
        u = xi_out[:, prog.nx:].reshape(B, N, m)
        if not bool(torch.isfinite(xi).all()):
            rows = torch.nonzero(~torch.isfinite(xi).all(1)).flatten().tolist()
            raise MPCSolveError(rows, ["non_finite"] * len(rows), f"MPC solution is not finite in batch rows {rows}")

        # objective (5a) at the optimum and its exact gradients (envelope theorem), in one thread
        with torch.no_grad():
            stats = _envelope_statistics(prog, xi, Wd, zd, Pd, xd)
            value_d = (stats * _cost_vector(Wd, zd, Pd, xd, V0.detach())).sum(1)
            dV_ds = dV_da = None
            if state.requires_grad or (action is not None and action.requires_grad):
                r = prog.objective_slope(Wd, zd, Pd, xd, xi) + lam @ (prog.G_xi) + nu @ prog.E_u0
                dV_ds = r @ prog.Y_x0  # -nu_{x_0}: minus the multiplier of x_0 = s
                dV_da = -nu  # dQ/da = -mu of u_0 = a
        _check_finite(value_d)
        value = _EnvelopeValue.apply(value_d, stats, dV_ds, dV_da, theta, state, action, self.cost)
        if self.storage is not None:
            value = value - self.storage(theta, state)
        return MPCSolution(value, u[:, 0], x, u)

    def _fallback(self, prog, H, g, h, f, fixed, exclude, ok, w, lam, nu, active, tol):
        """Rows the warm-started active set did not settle: a cold solve, then polish.

        On CPU the cold solve is DAQP (compiled dual active set; ``solver_options
        ["fallback"] = "ipm"`` to skip it); elsewhere, and for rows DAQP does not solve,
        the batched interior point (V rows on the reduced QP; Q rows after eliminating
        u_0 = a). Its active set is where the row is solved exactly once more, with the
        KKT check. Interior-point iteration-limit failures are retried once with four
        times the limit.
        """
        max_iter = int(self.solver_options.get("max_iter", 60))
        rows = torch.nonzero(~ok).flatten()
        is_q = fixed[rows] if fixed is not None else torch.zeros(rows.numel(), dtype=torch.bool, device=rows.device)
        guess = active.clone()
        failed, status = [], []
        compiled = None
        if h.device.type == "cpu" and self.solver_options.get("fallback", "daqp") == "daqp":
            compiled = _daqp_active_set(H[rows], g[rows], prog.G, h[rows], prog.F,
                                        None if f is None else f[rows], is_q,
                                        None if exclude is None else exclude[rows])
        if compiled is not None:  # rows DAQP solved take its active set; the rest go to the interior point
            act_c, ok_c = compiled
            guess[rows[ok_c]] = act_c[ok_c]
            rows_ipm, is_q_ipm = rows[~ok_c], is_q[~ok_c]
        else:
            rows_ipm, is_q_ipm = rows, is_q
        for q_rows in (False, True):
            sub = rows_ipm[is_q_ipm == q_rows] if rows_ipm.numel() else rows_ipm
            if not sub.numel():
                continue
            Hs, gs, hs = H[sub], g[sub], h[sub]
            if q_rows:  # w = F^+ f + F_null v; the bounds on u_0 drop out
                keep = ~prog.u0_rows
                w_f = f[sub] @ prog.F_pinv.T
                Hv = prog.F_null.T @ Hs @ prog.F_null
                gv = (torch.einsum("bij,bj->bi", Hs, w_f) + gs) @ prog.F_null
                Gv = prog.G[keep] @ prog.F_null
                hv = hs[:, keep] - w_f @ prog.G[keep].T
            else:
                Hv, gv, Gv, hv = Hs, gs, prog.G, hs
            v, z, sl, (conv, _) = _interior_point(Hv, gv, Gv, hv, tol, max_iter)
            if not bool(conv.all()):  # the retry policy: once more with four times the limit
                self.solver_stats["retries"] += 1
                v, z, sl, (conv, _) = _interior_point(Hv, gv, Gv, hv, tol, 4 * max_iter)
            act = (z > sl) & conv.unsqueeze(1)
            if q_rows:
                full = torch.zeros(sub.numel(), prog.G.shape[0], dtype=torch.bool, device=h.device)
                full[:, keep] = act
                act = full
            guess[sub] = act
            bad = sub[~conv]
            failed += bad.tolist()
            status += ["max_iter"] * bad.numel()
        if failed:
            self.solver_stats["failures"] += 1
            order = sorted(range(len(failed)), key=failed.__getitem__)
            failed, status = [failed[i] for i in order], [status[i] for i in order]
            raise MPCSolveError(failed, status, f"MPC solve failed: {QPSolveError(failed, status)}")
        # polish every fallback row exactly on the active set the interior point found
        fs = None if f is None else f[rows]
        ex = None if exclude is None else exclude[rows]
        w_r, lam_r, nu_r, act_r, ok_r = _solve_active_set(
            H[rows], g[rows], prog.G, h[rows], guess[rows], prog.F, fs,
            fixed[rows] if fixed is not None else None, ex, tol=tol, iterations=8)
        if not bool(ok_r.all()):
            bad = rows[~ok_r].tolist()
            self.solver_stats["failures"] += 1
            raise MPCSolveError(bad, ["inaccurate"] * len(bad),
                                f"MPC solve failed: no exact active set found in batch rows {bad}")
        w, lam, nu, active = w.clone(), lam.clone(), nu.clone(), active.clone()
        w[rows], lam[rows], active[rows] = w_r, lam_r, act_r
        if nu.shape[1]:
            nu[rows] = nu_r
        return w, lam, nu, active

    def _model_and_bounds(self, theta: torch.Tensor) -> tuple[LinearModel, Bounds]:
        """model(theta) and bounds(theta) (or the constant ones), checked: shapes, finiteness, order."""
        n, m, B = self.n_state, self.n_action, theta.shape[0]
        if self._model_fn is None:
            model = LinearModel(self._A.expand(B, n, n), self._B.expand(B, n, m), self._c.expand(B, n))
        else:
            model = LinearModel(*self._model_fn(theta))
            for name, shape in (("A", (B, n, n)), ("B", (B, n, m)), ("c", (B, n))):
                t = getattr(model, name)
                if not isinstance(t, torch.Tensor) or tuple(t.shape) != shape or t.dtype != theta.dtype:
                    got = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
                    raise ValueError(f"model(theta).{name} must be a {theta.dtype} tensor of shape {shape}; got {got}")
                if not bool(torch.isfinite(t.detach()).all()):
                    raise ValueError(f"model(theta).{name} is not finite")
        given = Bounds(*self._bounds_fn(theta)) if self._bounds_fn is not None else Bounds()
        soft = self._soft
        shapes = {"u_min": (B, m), "u_max": (B, m), "e": (B, 0 if soft is None else soft.C.shape[0]),
                  "e_N": (B, 0 if soft is None or soft.C_N is None else soft.C_N.shape[0])}
        for name, shape in shapes.items():
            t = getattr(given, name)
            if t is None:
                continue
            if not isinstance(t, torch.Tensor) or tuple(t.shape) != shape or t.dtype != theta.dtype:
                got = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
                raise ValueError(f"bounds(theta).{name} must be a {theta.dtype} tensor of shape {shape}; got {got}")
            if name in ("e", "e_N") and (soft is None or shape[1] == 0):
                raise ValueError(f"bounds(theta).{name} needs soft constraints with that right-hand side")
            const = {"u_min": self._u_min, "u_max": self._u_max}.get(name)
            finite = torch.isfinite(t.detach())
            if const is None and not bool(finite.all()):
                raise ValueError(f"bounds(theta).{name} is not finite")
            if const is not None and not bool((finite == torch.isfinite(const)).all()):
                raise ValueError(f"bounds(theta).{name} must be finite exactly where the MPC's {name} is "
                                 f"({torch.isfinite(const).tolist()})")
        u_min = self._u_min.expand(B, m) if given.u_min is None else given.u_min
        u_max = self._u_max.expand(B, m) if given.u_max is None else given.u_max
        if bool((u_min.detach() > u_max.detach()).any()):
            rows = torch.nonzero((u_min.detach() > u_max.detach()).any(1)).flatten().tolist()
            raise ValueError(f"bounds(theta) give u_min > u_max in batch rows {rows}")
        return model, Bounds(u_min, u_max, given.e, given.e_N)

    def _solve_sparse(self, state, theta, action, fixed, qc, differentiable_action: bool) -> MPCSolution:
        """theta in the model or bounds: (5) per row in sparse form (see :mod:`torch_mpcrl._sparse`)."""
        n, m, N = self.n_state, self.n_action, self.horizon
        B = state.shape[0]
        model, bounds = self._model_and_bounds(theta)
        if action is not None:
            outside = ((action < bounds.u_min.detach() - 1e-9) | (action > bounds.u_max.detach() + 1e-9)).any(1)
            outside = outside if fixed is None else outside & fixed
            if bool(outside.any()):
                rows = torch.nonzero(outside).flatten().tolist()
                raise ValueError(f"action outside the input bounds in batch rows {rows}")
        everything = torch.arange(B, device=state.device)
        if action is None or fixed is None or bool(fixed.all()):
            groups = [(everything, action is not None)]
        else:  # V rows and Q rows have different equalities: one solve each
            groups = [(torch.nonzero(~fixed).flatten(), False), (torch.nonzero(fixed).flatten(), True)]
        opts = self.solver_options
        tol, max_iter = float(opts.get("tol", 1e-10)), int(opts.get("max_iter", 60))
        finite_min, finite_max = torch.isfinite(self._u_min), torch.isfinite(self._u_max)
        value, xi_all = state.new_zeros(B), None
        for rows, with_action in groups:
            if rows.numel() == 0:
                continue
            pick = lambda t: None if t is None else t[rows]  # noqa: E731
            qp = _sparse.sparse_qp(LinearModel(*map(pick, model)), QuadraticCost(*map(pick, qc)),
                                   Bounds(*map(pick, bounds)), self._soft, self._discount, state[rows],
                                   action[rows] if with_action else None, finite_min, finite_max)
            xi, z, s, nu, ok, retried = _sparse.solve(qp, tol, max_iter)
            self.solver_stats["retries"] += int(retried)
            with torch.no_grad():  # the solution's own check: finite, equalities and inequalities hold
                scale = 1.0 + qp.f.detach().abs().amax(1, keepdim=True)
                ok &= torch.isfinite(xi).all(1)
                ok &= ((_bmv(qp.F.detach(), xi) - qp.f.detach()).abs() <= 1e-6 * scale).all(1)
                ok &= (xi @ qp.G.T - qp.h.detach() <= 1e-6 * (1.0 + qp.h.detach().abs())).all(1)
            if not bool(ok.all()):
                self.solver_stats["failures"] += 1
                bad = rows[~ok].tolist()
                raise MPCSolveError(bad, ["not_solved"] * len(bad), f"MPC solve failed in batch rows {bad}")
            obj, lagr = _sparse.lagrangian(qp, xi, z, nu)
            value = value.index_put((rows,), obj.detach() + (lagr - lagr.detach()))  # envelope gradients
            needs = any(t.requires_grad for t in (qp.H, qp.g, qp.F, qp.f, qp.h))
            if not with_action and differentiable_action and torch.is_grad_enabled() and needs:
                xi = _sparse.kkt_solution(qp, z, s)  # u_0's exact derivative on the active set
            xi_all = xi.new_zeros(B, xi.shape[1]) if xi_all is None else xi_all
            xi_all = xi_all.index_put((rows,), xi)
        x = xi_all[:, : n * (N + 1)].reshape(B, N + 1, n)
        u = xi_all[:, n * (N + 1): n * (N + 1) + N * m].reshape(B, N, m)
        if self.storage is not None:
            value = value - self.storage(theta, state)
        _check_finite(value)
        return MPCSolution(value, u[:, 0], x, u)

    def _program(self, dtype, device) -> "_Program":
        key = (dtype, device)
        if key not in self._programs:
            (A, B, c), (u_min, u_max) = self._model, self._u_bounds
            self._programs[key] = _Program(A, B, c, self.horizon, self.gamma, u_min, u_max, dtype, device)
        return self._programs[key]

    def _call_layer(self, layer: CvxpyLayer, params: list, solver_args: dict, B: int):
        """Solve; on an iteration-limit failure retry once with 4x the limit (the retry policy)."""
        solve = _native_layer_call if self.backend != "diffcp" else _layer_call
        try:
            return solve(layer, params, solver_args)
        except QPSolveError as err:
            failure = err
            if self.backend != "diffcp" and "max_iter" in err.status:
                self.solver_stats["retries"] += 1
                limit = 4 * int(self.solver_options.get("max_iter", NativeQP().max_iter))
                try:
                    return solve(layer, params, {**solver_args, "max_iter": limit})
                except QPSolveError as err2:
                    failure = err2
            self.solver_stats["failures"] += 1
            raise MPCSolveError(failure.rows, failure.status, f"MPC solve failed: {failure}") from failure
        except (ValueError, TypeError):
            raise
        except Exception as err:  # diffcp / Clarabel failures
            self.solver_stats["failures"] += 1
            raise MPCSolveError(list(range(B)), ["error"] * B, f"MPC solve failed: {err}") from err

    def _cost(self, theta: torch.Tensor, B: int, check_weights: bool = True, check_finite: bool = True) -> QuadraticCost:
        n, m = self.n_state, self.n_action
        qc = QuadraticCost(*self.cost(theta))
        expected = {"stage_weight": (B, n + m, n + m), "stage_ref": (B, n + m),
                    "terminal_weight": (B, n, n), "terminal_ref": (B, n), "constant": (B,)}
        for name, shape in expected.items():
            t = getattr(qc, name)
            if tuple(t.shape) != shape:
                raise ValueError(f"cost(theta).{name} must have shape {shape}; got {tuple(t.shape)}")
        if check_finite and not bool(torch.isfinite(torch.cat([t.detach().reshape(B, -1) for t in qc], 1)).all()):
            bad = [name for name in expected if not torch.isfinite(getattr(qc, name)).all()]
            raise ValueError(f"cost(theta).{bad[0]} is not finite")
        if check_weights:
            self._check_weights(qc.stage_weight)
        return qc

    def _check_weights(self, W: torch.Tensor) -> None:
        """The stage weight of (5a) must be symmetric positive definite in every row."""
        if not torch.allclose(W, W.mT, rtol=1e-10, atol=1e-12):
            raise ValueError("cost(theta).stage_weight must be symmetric")
        _, info = torch.linalg.cholesky_ex(W.detach())
        if bool((info != 0).any()):
            rows = torch.nonzero(info != 0).flatten().tolist()
            raise ValueError(f"stage weight M(theta) is not positive definite in batch rows {rows}")

    def _soft_penalty(self, dtype, device) -> torch.Tensor:
        s = self._soft
        psi = np.tile(s.psi, self.horizon)
        if s.C_N is not None:
            psi = np.concatenate([psi, s.psi_N])
        return torch.as_tensor(psi, dtype=dtype, device=device)

    def _check_solution(self, x, u, state, action) -> None:
        """Independent check of every row: finite, x_0 = s, dynamics and bounds hold."""
        with torch.no_grad():
            x, u = x.detach(), u.detach()
            scale = 1.0 + x.abs().amax(dim=(1, 2))
            pred = x[:, :-1] @ self._A.T + u @ self._B.T + self._c
            err = torch.maximum((x[:, 1:] - pred).abs().amax(dim=(1, 2)), (x[:, 0] - state).abs().amax(1))
            viol = torch.maximum((self._u_min - u).amax(dim=(1, 2)), (u - self._u_max).amax(dim=(1, 2)))
            if action is not None:
                err = torch.maximum(err, (u[:, 0] - action).abs().amax(1))
            bad = ~torch.isfinite(x).all(dim=(1, 2)) | ~torch.isfinite(u).all(dim=(1, 2))
            bad |= (err > 1e-6 * scale) | (viol > 1e-6 * (1 + u.abs().amax(dim=(1, 2))))
            if bool(bad.any()):
                rows = torch.nonzero(bad).flatten().tolist()
                raise MPCSolveError(rows, ["inaccurate"] * len(rows),
                                    f"MPC solution violates its constraints in batch rows {rows}")

    def _layer(self, with_action: bool) -> tuple[CvxpyLayer, int]:
        if with_action not in self._layers:
            self._layers[with_action] = self._build(with_action)
        return self._layers[with_action]

    def _build(self, with_action: bool) -> tuple[CvxpyLayer, int]:
        """The cvxpy problem (5) or (7), DPP in the cost data, state and action."""
        (A, B, c), (u_min, u_max) = self._model, self._u_bounds
        n, m, N, g = self.n_state, self.n_action, self.horizon, self.gamma
        native = self.backend != "diffcp"
        x, u = cp.Variable((N + 1, n)), cp.Variable((N, m))
        nz = n + m
        if native:
            W = cp.Parameter((nz, nz), PSD=True)
            P = cp.Parameter((n, n), PSD=True)
        else:
            W, P = cp.Parameter((nz, nz)), cp.Parameter((n, n))  # factors F with F'F = weight
        w_lin, p_lin, s = cp.Parameter(nz), cp.Parameter(n), cp.Parameter(n)
        init = x[0] == s
        cons = [init]
        obj = 0
        for k in range(N):
            zk = cp.hstack([x[k], u[k]])
            quad = cp.quad_form(zk, W) if native else cp.sum_squares(W @ zk)
            obj += g**k * (quad + w_lin @ zk)
            cons.append(x[k + 1] == A @ x[k] + B @ u[k] + c)
        quad_N = cp.quad_form(x[N], P) if native else cp.sum_squares(P @ x[N])
        obj += g**N * (quad_N + p_lin @ x[N])
        for j in range(m):
            if np.isfinite(u_min[j]):
                cons.append(u[:, j] >= u_min[j])
            if np.isfinite(u_max[j]):
                cons.append(u[:, j] <= u_max[j])
        params = [W, P, w_lin, p_lin, s]
        variables = [x, u, init.dual_variables[0]]
        if with_action:
            a = cp.Parameter(m)
            fix = u[0] == a
            cons.append(fix)
            params.append(a)
            variables.append(fix.dual_variables[0])
        if self._soft is not None:
            sf = self._soft
            n_c = sf.C.shape[0]
            n_cN = 0 if sf.C_N is None else sf.C_N.shape[0]
            sig = cp.Variable(N * n_c + n_cN, nonneg=True)
            for k in range(N):
                cons.append(sf.C @ x[k] + sf.D @ u[k] <= sf.e + sig[k * n_c:(k + 1) * n_c])
            obj += sf.psi @ cp.reshape(sig[: N * n_c], (n_c, N), order="F") @ np.ones(N)
            if n_cN:
                cons.append(sf.C_N @ x[N] <= sf.e_N + sig[N * n_c:])
                obj += sf.psi_N @ sig[N * n_c:]
            variables.append(sig)
        prob = cp.Problem(cp.Minimize(obj), cons)
        solver = NativeQP(**{k: v for k, v in self.solver_options.items() if k in ("tol", "max_iter")}) if native else None
        solver_args = {} if native else {"solve_method": "Clarabel"}
        layer = CvxpyLayer(prob, params, variables, solver=solver, solver_args=solver_args)
        return layer, len(variables)



class FixedThetaMPC:
    """The MPC at fixed parameter rows: everything that depends on theta alone, once.

    Returned by :meth:`MPC.at`. With theta fixed, the reduced QP of every row is
    min 1/2 w'H w + g(s)'w s.t. C_S w = rhs_S(s, a) on its active set S, and the
    unconstrained minimiser, the constraint residuals and the predicted trajectory are
    affine in (s, a). Construction forms those affine maps, the Cholesky factor of H and
    the Schur complements of all constraint rows; :meth:`solve` then costs a few batched
    products per call. The active set of each row starts from the previous call's (its
    factorisation is reused while it does not change); a row whose exact KKT check
    fails goes through the primal-dual active-set iteration and, if needed, the
    interior-point fallback of :class:`MPC`. Values, actions and dV/dtheta equal those of
    :meth:`MPC.forward` (tested to 1e-12). Use it where theta stays fixed across many
    solves: within a batch of Algorithm 1, or for a rollout.

    Parameters
    ----------
    mpc : MPC
        An MPC with the structured native backend (no soft constraints).
    theta : torch.Tensor
        (R, p) parameter rows; row r of every later :meth:`solve` uses theta[r].

    Raises
    ------
    ValueError
        If the MPC uses another backend, or for a bad theta or cost (as :class:`MPC`).
    """

    def __init__(self, mpc: "MPC", theta: torch.Tensor) -> None:
        with _one_thread():
            self._build(mpc, theta)

    def _build(self, mpc: "MPC", theta: torch.Tensor) -> None:
        if not mpc._structured:
            raise ValueError(f"MPC.at needs the structured native backend; this MPC uses {mpc.backend!r}")
        theta = _as_batch(theta, "theta", mpc.theta.numel(), mpc.theta.dtype)
        R = theta.shape[0]
        self.mpc, self.rows = mpc, R
        prog = self.prog = mpc._program(theta.dtype, theta.device)
        self._arange = torch.arange(R, device=theta.device)
        self._masks: tuple | None = None  # (fixed, free rows, active equality rows)
        # few rows on the CPU: the per-call solve in NumPy (a small op costs ~1 us there, ~5 us in torch)
        self._host = theta.device.type == "cpu" and R <= _HOST_ROWS
        self._ops = _HOST_OPS if self._host else _TORCH_OPS
        k = prog.k
        self._tol = float(mpc.solver_options.get("tol", 1e-10))
        # |h| <= h0max + |s|max * gsmax bounds the scale of the bound residuals
        self._h0max = float(prog.h0.abs().max()) if k else 0.0
        self._gsmax = float(prog.Gs.abs().sum(1).max()) if k else 0.0
        self._set_theta(theta)
        if mpc.cost_affine:
            self._check_affine()
            self._affine_refs = self._reference_map()

    def _check_affine(self) -> None:
        """cost_affine: the Jacobian at the rows must be the one at other rows (a necessary condition)."""
        J = self._jacobian()
        theta = self.theta.detach()
        other = (theta + 0.37 * (1.0 + theta.abs())).requires_grad_(True)
        with torch.enable_grad():
            J2 = _cost_jacobian(self.mpc._cost(other, self.rows, check_weights=False), other)
        if not torch.allclose(J, J2, rtol=1e-12, atol=1e-12):
            raise ValueError("cost_affine=True, but d cost(theta) / d theta changes with theta "
                             f"(by up to {float((J - J2).abs().max()):.3g}); leave cost_affine False")

    def _reference_map(self) -> tuple | None:
        """cost_affine with weights W, P that do not depend on theta (a zero Jacobian there, e.g.
        theta holding references and V0): the map ``[z_ref, x_ref, V0] = c + J theta`` per row,
        (J (R, n + m + n + 1, p), c (R, n + m + n + 1)) in the solve's array type, which lets
        :meth:`update` skip the cost function, its checks and the comparison of the weights
        (equal to evaluating the cost to rounding; exactly, where J selects entries of theta)."""
        J, qc = self._jacobian(), self.qc
        R, nz, n = self.rows, qc.stage_ref.shape[1], qc.terminal_ref.shape[1]
        z_end, p_end = nz * nz + nz, nz * nz + nz + n * n  # the layout of _cost_vector: W, z_ref, P, x_ref, V0
        if bool(J[:, : nz * nz].any()) or bool(J[:, z_end:p_end].any()):  # d W / dtheta, d P / dtheta
            return None
        cols = torch.cat([torch.arange(nz * nz, z_end), torch.arange(p_end, p_end + n + 1)]).to(J.device)
        Jr = J[:, cols].contiguous()
        flat = torch.cat([t.detach().reshape(R, -1) for t in qc], 1)[:, cols]
        c = flat - (Jr @ self.theta.detach()[:, :, None])[:, :, 0]
        return (np.ascontiguousarray(Jr.numpy()), np.ascontiguousarray(c.numpy())) if self._host else (Jr, c)

    def _set_theta(self, theta: torch.Tensor, check: bool = True) -> None:
        """Everything that depends on theta: the weights' factorisations and the offsets.

        ``check=False`` skips the finiteness check of the cost data (the trainer's
        updates: a non-finite value still ends in MPCSolveError)."""
        mpc, prog, R = self.mpc, self.prog, self.rows
        if getattr(self, "_affine_refs", None) is not None:  # only z_ref, x_ref, V0 move, affinely in theta
            self.theta = theta.detach()
            ops, (J, c) = self._ops, self._affine_refs
            refs = c + (J @ ops.array(self.theta)[:, :, None])[:, :, 0]  # [z_ref, x_ref, V0] per row
            nz = self.z_ref.shape[1]
            self.z_ref, self.x_ref, self.V0 = (ops.tensor(a) for a in (refs[:, :nz], refs[:, nz:-1], refs[:, -1]))
            self.qc, self._vjp = None, False  # the cost is not evaluated: dV/dtheta uses the Jacobian
            self._set_offsets(refs)
            return
        if mpc.cost_affine and getattr(self, "_J", None) is not None:  # the Jacobian holds for every theta
            self.theta = theta.detach()
            with torch.no_grad():
                self.qc = mpc._cost(self.theta, R, check_weights=False, check_finite=check)
        else:
            self.theta = theta.detach().requires_grad_(True)
            with torch.enable_grad():  # the cost kept with its graph for dV/dtheta
                self.qc = mpc._cost(self.theta, R, check_weights=False, check_finite=check)
            self._J = self._J_arr = None
        W, z_ref, P, x_ref, V0 = (t.detach() for t in self.qc)
        self.z_ref, self.x_ref, self.V0 = z_ref, x_ref, V0
        self._vjp = False
        if getattr(self, "W", None) is not None and torch.equal(W, self.W) and torch.equal(P, self.P):
            self._set_offsets()  # the weights did not move (and were checked): H and its factorisations stay
            return
        mpc._check_weights(W)
        H = prog.hessian(W, P)
        L, info = torch.linalg.cholesky_ex(H)
        if bool((info != 0).any()):
            rows = torch.nonzero(info != 0).flatten().tolist()
            raise ValueError(f"the reduced Hessian of the MPC is not positive definite in batch rows {rows}")
        self.W, self.P = W, P  # only now: the comparison above must see the weights H was formed from
        self._ref_maps = None
        self._v0_col = torch.tensor([W[0].numel() + z_ref.shape[1] + P[0].numel() + x_ref.shape[1]],
                                    device=W.device)
        self.H, self.L = H, L
        disc, N, k, m = prog.disc, prog.N, prog.k, prog.m
        R = self.rows
        # g = s @ Kg + kg, the slope of (5a) at the particular solution xi_p(s)
        WZ = torch.einsum("bij,kja->bkia", W, prog.Zz) * disc[:N, None, None]  # (R, N, n+m, d)
        PZ = torch.einsum("bij,ja->bia", P, prog.ZN) * disc[N]
        self.Kg = 2.0 * (torch.einsum("kin,bkia->bna", prog.Ys_z, WZ) + torch.einsum("in,bia->bna", prog.Ys_N, PZ))
        self.WZ, self.PZ = WZ, PZ
        Kw = -torch.cholesky_solve(self.Kg.mT, L).mT  # w_free = s @ Kw + kw
        C = prog.C  # (k + m, d): the bounds G, then u_0 = F w + u_0,p(s)
        self.HiC = torch.cholesky_solve(C.T.expand(R, -1, -1), L)  # (R, d, k + m)
        self.M = C @ self.HiC  # Schur complements of all constraint rows
        # affine maps of (s, a): the free trajectory xi_free and the residuals C w_free - rhs
        self.X = prog.Y_s.T + Kw @ prog.Z.T  # (R, n, n_xi)
        S_full = torch.cat([prog.Gs, prog.F_s])  # rhs = [h0; -F_c] - s @ S_full' + [0; a]
        top = Kw @ C.T + S_full.T  # (R, n, k + m)
        bottom = torch.cat([prog.G.new_zeros(m, k), -torch.eye(m, dtype=C.dtype, device=C.device)], 1)
        self.T = torch.cat([top, bottom.expand(R, m, k + m)], 1)  # (R, n + m, k + m)
        self.ZHiC = prog.Z @ self.HiC  # (R, n_xi, k + m)
        self._factor: tuple | None = None  # (active pattern, order, valid, Minv, M_S, ZHiC_S)
        self._set_offsets()

    def _set_offsets(self, refs=None) -> None:
        """The parts that move with the references and V0 only (cheap: used by :meth:`update`).

        kg, and so w_free, the free trajectory and the residuals, are affine in
        ref = [z_ref, x_ref] for fixed weights; the maps are formed with the weights.
        ``refs``: [z_ref, x_ref, V0] per row in the solve's array type, if at hand.
        """
        prog = self.prog
        if getattr(self, "_ref_maps", None) is None:
            c_ref = -2.0 * torch.cat([self.WZ.sum(1), self.PZ], 1)  # kg = kg_c + ref @ c_ref
            kg_c = 2.0 * (torch.einsum("ki,bkia->ba", prog.xic_z, self.WZ) + torch.einsum("i,bia->ba", prog.xic_N, self.PZ))
            Hi_ref = -torch.cholesky_solve(c_ref.mT, self.L).mT  # kw = kw_c + ref @ Hi_ref
            kw_c = -torch.cholesky_solve(kg_c.unsqueeze(-1), self.L).squeeze(-1)
            const = torch.cat([prog.h0, -prog.F_c])
            self._kg_maps = (kg_c, c_ref)
            self._ref_maps = (
                (prog.xi_c + kw_c @ prog.Z.T).unsqueeze(1), Hi_ref @ prog.Z.T,  # x0 = x0_c + ref @ X_ref
                (kw_c @ prog.C.T - const).unsqueeze(1), Hi_ref @ prog.C.T,  # t0 = t0_c + ref @ T_ref
                _cost_vector(self.W, self.z_ref, self.P, self.x_ref, torch.zeros_like(self.V0)))
            # the solve's form of the maps (NumPy views on the host path; X and T C-ordered, copied once per H)
            host = self._ref_maps + (self.X, self.T) if self._host else ()
            self._maps = tuple(np.ascontiguousarray(t.numpy()) for t in host) or self._ref_maps + (self.X, self.T)
            self._weights = (self._ops.array(self.W), self._ops.array(self.P))
        x0_c, X_ref, t0_c, T_ref, cw, X, T = self._maps
        ops = self._ops
        z_ref, x_ref = ops.array(self.z_ref), ops.array(self.x_ref)
        if refs is None:
            V0, ref = ops.array(self.V0), ops.xp.concatenate([z_ref, x_ref], 1)[:, None]
        else:  # [z_ref, x_ref] side by side already
            V0, ref = refs[:, -1], refs[:, None, :-1]
        x0 = ops.baddbmm(x0_c, ref, X_ref)  # (R, 1, n_xi)
        t0 = ops.baddbmm(t0_c, ref, T_ref)  # (R, 1, k + m)
        # value = (statistics of the solution) . (the cost data): [W, z_ref, P, x_ref, V0] weights
        if self._host:
            cw = cw.copy()
            cw[:, int(self._v0_col)] = V0
        else:
            cw = cw.index_copy(1, self._v0_col, V0[:, None])
        W, P = self._weights
        self._data = SimpleNamespace(x0=x0, X=X, t0=t0, T=T, W=W, z_ref=z_ref, P=P, x_ref=x_ref, cw=cw)

    def update(self, theta: torch.Tensor, validate: bool = True) -> None:
        """Move to new parameter rows (R, p), reusing the factorisations when the weights
        W(theta), P(theta) did not change (e.g. theta holding only references and V0).

        dV/dtheta after an update is a vector-Jacobian product through the cost (one
        backward per :meth:`solve`) instead of the Jacobian formed once, unless the
        MPC's cost is declared affine (``cost_affine``): then the Jacobian stays.
        """
        if validate:  # the trainer's rows are known to be valid (its update checks finiteness)
            theta = _as_batch(theta, "theta", self.mpc.theta.numel(), self.mpc.theta.dtype)
            if theta.shape[0] != self.rows:
                raise ValueError(f"theta must have {self.rows} rows; got {theta.shape[0]}")
        with _one_thread():
            self._set_theta(theta, check=validate)
        self._vjp = not self.mpc.cost_affine

    def _jacobian(self) -> torch.Tensor:
        """d (W, z_ref, P, x_ref, V0) / d theta per row, (R, O, p): one batched backward."""
        if self._J is None:
            self._J = _cost_jacobian(self.qc, self.theta)
        return self._J

    def _factorise(self, act: torch.Tensor) -> tuple:
        """Schur system of the active rows ``act`` (R, k + m), compacted and inverted."""
        order, valid = _active_order(act)
        valid = valid.to(self.W.dtype)
        Msub = self.M[self._arange[:, None, None], order[:, :, None], order[:, None, :]]
        Msub = Msub * (valid[:, :, None] * valid[:, None, :]) + torch.diag_embed(1.0 - valid)
        Minv, info = torch.linalg.inv_ex(Msub)
        M_S = torch.gather(self.M, 2, order[:, None, :].expand(-1, self.M.shape[1], -1))
        ZHiC_S = torch.gather(self.ZHiC, 2, order[:, None, :].expand(-1, self.ZHiC.shape[1], -1))
        dual = (order < self.prog.k) & (valid > 0)  # inequality multipliers, which must be >= 0
        parts = (act, order, dual, Minv * valid[:, :, None], M_S, ZHiC_S, info != 0)
        return tuple(np.ascontiguousarray(t.numpy()) for t in parts) if self._host else parts

    def solve(self, state: torch.Tensor, action: torch.Tensor | None = None,
              fixed: torch.Tensor | None = None, theta_gradient: bool = False, validate: bool = True):
        """V (5) and Q (7) rows at the fixed theta rows.

        Parameters
        ----------
        state : torch.Tensor
            (R, n).
        action : torch.Tensor, optional
            (R, m); ``fixed`` (R,) bool marks the rows that fix u_0 = a (Q rows,
            default all); the other rows give V and ignore their action.
        theta_gradient : bool
            Also return d value / d theta (R, p), exact by the envelope theorem.
        validate : bool
            Check shapes, dtypes, finiteness and the action bounds (skip only for
            inputs known to be valid, as the trainer's).

        Returns
        -------
        value : torch.Tensor
            (R,) V or Q, detached.
        action : torch.Tensor
            (R, m) u_0 (the given action on Q rows), detached.
        grad : torch.Tensor or None
            (R, p) when ``theta_gradient``.

        Raises
        ------
        ValueError
            For a bad shape, dtype, non-finite input or an action outside the bounds.
        MPCSolveError
            If a row is not solved (after the fallback and its retry).
        """
        mpc, prog, R = self.mpc, self.prog, self.rows
        m = prog.m
        if validate:
            state = _as_batch(state, "state", prog.n, self.W.dtype)
            if state.shape[0] != R:
                raise ValueError(f"state must have {R} rows (the rows of theta); got {state.shape[0]}")
        s = state.detach()
        if action is not None:
            a = action.detach()
            if fixed is None:
                fixed = torch.ones(R, dtype=torch.bool, device=s.device)
            if validate:
                a = _as_batch(a, "action", m, self.W.dtype).expand(R, m)
                if fixed.dtype != torch.bool or tuple(fixed.shape) != (R,):
                    raise ValueError(f"fixed must be a bool tensor of shape ({R},); got {fixed.dtype} {tuple(fixed.shape)}")
                outside = ((a < mpc._u_min - 1e-9) | (a > mpc._u_max + 1e-9)).any(1) & fixed
                if bool(outside.any()):
                    raise ValueError(f"action outside the input bounds in batch rows {torch.nonzero(outside).flatten().tolist()}")
        else:
            a, fixed = s.new_zeros(R, m), torch.zeros(R, dtype=torch.bool, device=s.device)
        ops = self._ops
        J = self._jacobian() if theta_gradient and not self._vjp else None
        with torch.no_grad(), _one_thread(), ops.quiet():  # quiet: overflow is reported as MPCSolveError
            value, u0, stats, grad = map(ops.tensor, self._solve(s, a, fixed, J))
        if theta_gradient and self._vjp:
            flat = torch.cat([t.reshape(R, -1) for t in self.qc], 1)
            grad = (torch.autograd.grad(flat, self.theta, stats, retain_graph=True)[0]
                    if flat.requires_grad else torch.zeros_like(self.theta))
        if mpc.storage is not None:
            theta = self.theta if self.theta.requires_grad else self.theta.detach().requires_grad_(True)
            with torch.enable_grad():
                st = mpc.storage(theta, s)
            value = value - st.detach()
            if theta_gradient and st.requires_grad:
                (g_st,) = torch.autograd.grad(st.sum(), theta, allow_unused=True)
                grad = grad if g_st is None else grad - g_st
        return value, u0, grad

    def _solve(self, s, a, fixed, J=None):
        """(value, u_0, envelope statistics, d value / d theta = statistics . J or None) for
        validated, detached inputs.

        The same arithmetic on torch tensors or, on the host path, NumPy views of them
        (``self._ops``) with the statistics and the correction's products compiled
        (:mod:`torch_mpcrl._host`); the results are in that form. The rare steps (a new
        active set's factorisation, the repair of rows failing the KKT check) run in torch.
        """
        mpc, prog, R, ops, d = self.mpc, self.prog, self.rows, self._ops, self._data
        k, m = prog.k, prog.m
        key = (R, s.device)
        xp, s, a = ops.xp, ops.array(s), ops.array(a)
        xi = ops.baddbmm(d.x0, s[:, None], d.X)[:, 0]  # free trajectory
        res = ops.baddbmm(d.t0, xp.concatenate([s, a], 1)[:, None], d.T)[:, 0]  # C w_free - rhs
        warm = mpc._warm.get(key)
        if warm is None or warm.shape != (R, k):
            warm = torch.zeros(R, k, dtype=torch.bool, device=key[1])
        if self._masks is None or self._masks[0] is not fixed:
            self._masks = (fixed, ops.array(~(fixed[:, None] & prog.u0_rows)), ops.array(fixed[:, None].expand(R, m)))
        _, free, eq = self._masks
        act = xp.concatenate([ops.array(warm) & free, eq], 1)
        tol = self._tol
        f = self._factor
        if f is None or not ops.equal(f[0], act):
            f = self._factor = self._factorise(ops.tensor(act)) if bool(act.any()) else (act, None)
        if f[1] is not None:
            _, order, dual, Minv, M_S, ZHiC_S, singular = f
            mu = Minv @ ops.take(res, order)[:, :, None]  # (R, K, 1)
            if self._host:
                _host.subtract_bmv(xi, ZHiC_S, mu[:, :, 0])
                _host.subtract_bmv(res, M_S, mu[:, :, 0])
            else:
                xi = xi - (ZHiC_S @ mu)[:, :, 0]
                res = res - (M_S @ mu)[:, :, 0]
            neg = ((mu[:, :, 0] < -tol) & dual).any(1) | singular
        else:
            neg = ops.array(torch.zeros(R, dtype=torch.bool, device=key[1]))
        if k:
            tol_p = (tol * (1.0 + self._h0max)) + (tol * self._gsmax) * xp.amax(xp.abs(s), axis=1, keepdims=True)
            viol = ((res[:, :k] > tol_p) & free & ~act[:, :k]).any(1) | neg
        else:
            viol = neg
        ok = ~viol
        act_G = act[:, :k]
        if not bool(ok.all()):
            t = ops.tensor
            xi, act_G = map(ops.array, self._repair(t(s), t(a), fixed, t(ok), t(xi), t(act_G), t(free), tol))
        mpc._warm[key] = ops.tensor(act_G)
        # statistics d value / d (W, z_ref, P, x_ref, V0) at the optimum (envelope theorem)
        if self._host:
            if J is not None and self._J_arr is None:
                self._J_arr = np.ascontiguousarray(J.numpy())
            dt = d.cw.dtype  # the MPC's dtype
            Jh = self._J_arr if J is not None else np.empty((0, 0, 0), dtype=dt)
            stats, value = np.empty(d.cw.shape, dtype=dt), np.empty(R, dtype=dt)
            grad = np.empty((R, Jh.shape[2]), dtype=dt) if J is not None else np.empty((0, 0), dtype=dt)
            h = prog.host
            _host.statistics(xi, d.W, d.z_ref, d.P, d.x_ref, d.cw, h.disc_N, h.disc_last, h.n, h.m, h.nx,
                             Jh, stats, value, grad)
            grad = grad if J is not None else None
        else:
            stats = _envelope_statistics(prog, xi, d.W, d.z_ref, d.P, d.x_ref)
            value = (stats * d.cw).sum(1)
            grad = None if J is None else torch.bmm(stats.unsqueeze(1), J).squeeze(1)
        if not bool(xp.isfinite(value).all()):  # NaN anywhere in xi reaches the value
            rows = torch.nonzero(~torch.isfinite(ops.tensor(value))).flatten().tolist()
            raise MPCSolveError(rows, ["non_finite"] * len(rows), f"MPC solution is not finite in batch rows {rows}")
        return value, xi[:, prog.nx: prog.nx + m], stats, grad

    def _repair(self, s, a, fixed, ok, xi, act_G, free, tol):
        """Rows whose warm-started active set failed the KKT check: active-set iteration, fallback."""
        mpc, prog = self.mpc, self.prog
        rows = torch.nonzero(~ok).flatten()
        sr, ar, fr = s[rows], a[rows], fixed[rows]
        kg_c, c_ref = self._kg_maps
        ref = torch.cat([self.z_ref[rows], self.x_ref[rows]], 1)
        g = torch.einsum("bn,bna->ba", sr, self.Kg[rows]) + kg_c[rows] + torch.einsum("bi,bia->ba", ref, c_ref[rows])
        h = prog.h0 - sr @ prog.Gs.T
        f = ar - (sr @ prog.F_s.T + prog.F_c)
        exclude = ~free[rows]
        H = self.H[rows]
        w, lam, nu, act, ok_r = _solve_active_set(
            H, g, prog.G, h, act_G[rows], prog.F, f, fr, exclude, tol=tol,
            iterations=int(mpc.solver_options.get("active_set_iterations", 8)))
        if not bool(ok_r.all()):
            w, lam, nu, act = mpc._fallback(prog, H, g, h, f, fr, exclude, ok_r, w, lam, nu, act, tol)
        xi, act_G = xi.clone(), act_G.clone()
        xi[rows] = sr @ prog.Y_s.T + prog.xi_c + w @ prog.Z.T
        act_G[rows] = act
        return xi, act_G


_HOST_ROWS = 512
"""FixedThetaMPC solves at most this many rows on the CPU in NumPy (benchmarks/README.md)."""

_identity = lambda t: t  # noqa: E731
_TORCH_OPS = SimpleNamespace(xp=torch, array=_identity, tensor=_identity, baddbmm=torch.baddbmm,
                             take=lambda x, i: torch.gather(x, 1, i), equal=torch.equal,
                             quiet=contextlib.nullcontext)
_HOST_OPS = SimpleNamespace(xp=np, array=lambda t: t.numpy(), tensor=lambda a: None if a is None else torch.from_numpy(a),
                            baddbmm=lambda c, a, b: c + a @ b, take=lambda x, i: x[np.arange(len(x))[:, None], i],
                            equal=np.array_equal, quiet=lambda: np.errstate(over="ignore", invalid="ignore"))


# ----------------------------------------------------------------------------------------------
# The structured native path: (5) reduced once to a small QP in the free directions
# ----------------------------------------------------------------------------------------------
class _Program:
    """Constant data of the MPC's QP (5), reduced once to its free directions.

    Decision vector xi = [x_0..x_N, u_0..u_{N-1}] (MPCs without soft constraints). The equalities (5b), x_0 = s and
    x_{k+1} = A x_k + B u_k + c, are eliminated with an orthonormal basis Z of their null
    space (an SVD: condensing in input coordinates is ill-conditioned for unstable
    models) and the minimum-norm particular solution, xi = xi_p(s) + Z w. What is left is

        min_w 1/2 w'H w + g'w   s.t.  G w <= h(s)    [and F w = a - u_0,p(s) for Q rows (7)]

    with H = Z' P_xi Z linear in the cost weights, g linear in the weights times the
    offsets from the references, G constant. V rows (5) and Q rows (7) share H, g, G; a Q
    row adds the equality u_0 = a and drops the now redundant bounds on u_0. Every
    quantity the layer returns is recovered from (w, multipliers) with constant maps.
    """

    def __init__(self, A, B, c, N, gamma, u_min, u_max, dtype, device):
        n, m = B.shape
        nx, nu_ = (N + 1) * n, N * m
        n_xi = nx + nu_
        ix = lambda k: np.arange(k * n, (k + 1) * n)  # noqa: E731
        iu = lambda k: nx + np.arange(k * m, (k + 1) * m)  # noqa: E731
        # equalities A_eq xi = b_eq = [s; c; ...; c]
        A_eq = np.zeros(((N + 1) * n, n_xi))
        A_eq[np.ix_(ix(0), ix(0))] = np.eye(n)
        for k in range(N):
            r = ix(k + 1)
            A_eq[np.ix_(r, ix(k + 1))] = np.eye(n)
            A_eq[np.ix_(r, ix(k))] = -A
            A_eq[np.ix_(r, iu(k))] = -B
        U, S, Vt = np.linalg.svd(A_eq)
        rank = int((S > S[0] * max(A_eq.shape) * np.finfo(float).eps).sum())
        if rank < A_eq.shape[0]:
            raise ValueError("the prediction model's equalities are rank deficient")
        Z = Vt[rank:].T  # (n_xi, d)
        Y = Vt[:rank].T @ np.diag(1.0 / S[:rank]) @ U[:, :rank].T  # pinv(A_eq)
        Y_s = Y[:, :n]  # xi_p = Y_s s + xi_c
        xi_c = Y[:, n:] @ np.tile(c, N)
        d = Z.shape[1]
        Zz = np.stack([Z[np.concatenate([ix(k), iu(k)])] for k in range(N)])  # (N, n+m, d)
        ZN = Z[ix(N)]  # (n, d)
        disc = gamma ** np.arange(N + 1)
        # H = 2 sum_k g^k Zz_k' W Zz_k + 2 g^N ZN' P ZN as (W, P) flattened @ maps
        S_W = 2 * np.einsum("k,kia,kjb->ijab", disc[:N], Zz, Zz).reshape((n + m) ** 2, d * d)
        S_P = 2 * disc[N] * np.einsum("ia,jb->ijab", ZN, ZN).reshape(n * n, d * d)
        # inequalities G_xi xi <= h_xi: the input bounds (5d)
        rows, rhs, kind = [], [], []  # kind: index of the u_0 entry a row bounds, else -1
        for k in range(N):
            for j in range(m):
                e = np.zeros(n_xi)
                e[iu(k)[j]] = 1.0
                if np.isfinite(u_max[j]):
                    rows.append(e), rhs.append(u_max[j]), kind.append(j if k == 0 else -1)
                if np.isfinite(u_min[j]):
                    rows.append(-e), rhs.append(-u_min[j]), kind.append(j if k == 0 else -1)
        G_xi = np.array(rows).reshape(-1, n_xi)
        t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=dtype, device=device)  # noqa: E731
        self.n, self.m, self.N, self.d = n, m, N, d
        self.Z, self.Y_s, self.xi_c = t(Z), t(Y_s), t(xi_c)
        self.Zz, self.ZN = t(Zz), t(ZN)
        self.S_W, self.S_P = t(S_W), t(S_P)
        self.disc = t(disc)
        self.disc_N, self.disc_last = t(disc[:N]), float(disc[N])
        self.sqrt_disc = t(np.sqrt(disc[:N])[:, None])
        self.ones = t(np.ones(1))
        self.G = t(G_xi @ Z)  # (k, d)
        self.h0 = t(np.asarray(rhs, dtype=float) - G_xi @ xi_c)  # h = h0 - Gs s
        self.Gs = t(G_xi @ Y_s)  # (k, n)
        self.u0_rows = torch.as_tensor(np.asarray(kind) >= 0, device=device)  # bounds on u_0
        self.F = t(Z[iu(0)])  # u_0 = F w + u0_p(s)
        self.F_s, self.F_c = t(Y_s[iu(0)]), t(xi_c[iu(0)])
        # the dual of x_0 = s from stationarity: nu = -pinv(A_eq)' r  (first n rows)
        self.Y_x0 = t(Y[:, :n])  # (n_xi, n)
        self.G_xi = t(G_xi)
        self.E_u0 = t(np.eye(n_xi)[iu(0)])  # (m, n_xi)
        self.ix_N, self.nx, self.nu = torch.as_tensor(ix(N), device=device), nx, nu_
        self.z_index = torch.as_tensor(np.stack([np.concatenate([ix(k), iu(k)]) for k in range(N)]),
                                       device=device)
        Uf, Sf, Vft = np.linalg.svd(Z[iu(0)])
        self.F_null = t(Vft[m:].T)  # (d, d - m): w = F_pinv f + F_null v on Q rows
        self.F_pinv = t(Vft[:m].T @ np.diag(1.0 / Sf) @ Uf.T)  # (d, m)
        # for MPC.at: g = s @ Kg(W, P) + kg(W, z_ref, P, x_ref); all constraint rows C = [G; F]
        zi = np.stack([np.concatenate([ix(k), iu(k)]) for k in range(N)])
        self.Ys_z, self.Ys_N = t(Y_s[zi]), t(Y_s[ix(N)])  # (N, n+m, n), (n, n)
        self.xic_z, self.xic_N = t(xi_c[zi]), t(xi_c[ix(N)])
        self.C = torch.cat([self.G, self.F])  # (k + m, d)
        self.k = self.G.shape[0]
        # the constants of the statistics for FixedThetaMPC's host path (torch_mpcrl._host.statistics)
        self.host = SimpleNamespace(n=n, m=m, nx=nx, disc_N=self.disc_N.cpu().numpy(), disc_last=self.disc_last)

    def hessian(self, W: torch.Tensor, P: torch.Tensor) -> torch.Tensor:
        """H = Z' P_xi Z (B, d, d), linear in the stage and terminal weights."""
        B = W.shape[0]
        return (W.reshape(B, -1) @ self.S_W + P.reshape(B, -1) @ self.S_P).reshape(B, self.d, self.d)

    def gradient(self, W, z_ref, P, x_ref, xi_p) -> torch.Tensor:
        """g = Z' (P_xi xi_p + q) (B, d): the objective's slope at the particular solution."""
        e = xi_p[:, self.z_index] - z_ref[:, None, :]  # (B, N, n+m)
        We = torch.einsum("bij,bkj->bki", W, e) * self.disc[: self.N, None]
        eN = xi_p[:, self.ix_N] - x_ref
        return 2.0 * (torch.einsum("bki,kia->ba", We, self.Zz)
                      + self.disc[self.N] * (torch.einsum("bij,bj->bi", P, eN) @ self.ZN))

    def objective_slope(self, W, z_ref, P, x_ref, xi) -> torch.Tensor:
        """d objective / d xi (B, n_xi) at xi (the stationarity residual without multipliers)."""
        B = xi.shape[0]
        e = xi[:, self.z_index] - z_ref[:, None, :]
        We = 2.0 * torch.einsum("bij,bkj->bki", W, e) * self.disc[: self.N, None]
        eN = xi[:, self.ix_N] - x_ref
        r = xi.new_zeros(B, xi.shape[1])
        r = r.index_add(1, self.z_index.reshape(-1), We.reshape(B, -1))
        return r.index_add(1, self.ix_N,
                           2.0 * self.disc[self.N] * torch.einsum("bij,bj->bi", P, eN))


@contextlib.contextmanager
def one_thread():
    """Run the solver's small kernels on one intra-op thread, then restore the caller's count.

    On a shared machine, torch's default thread pool made these small batched kernels
    up to 40x slower than one thread (threads wake, spin and wait for microsecond-long
    operations); the batch dimension, not intra-op threads, is where this layer's
    parallelism lies. Costs ~2 us per call.
    """
    n = torch.get_num_threads()
    if n == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def _layer_call(layer: CvxpyLayer, params: list, solver_args: dict) -> tuple:
    return layer(*params, solver_args=solver_args)


def _native_layer_call(layer: CvxpyLayer, params: list, solver_args: dict) -> tuple:
    """``layer(*params)`` for a layer with a SolverInterface, without its per-call overhead.

    Does what ``CvxpyLayer.forward`` does on this path (cvxpylayers 1.2.0) but
    maps the parameters to P, q, [A|b] with dense torch matrices built once
    (instead of scipy sparse products and numpy copies of every parameter on
    every call); the autograd Function and the recovery are cvxpylayers' own.
    Tested equal to ``layer(*params)``.
    """
    ctx = layer.ctx
    key = (params[0].dtype, params[0].device)
    cache = layer.__dict__.setdefault("_dense_maps", {})
    if key not in cache:
        cache[key] = tuple(None if m is None else torch.as_tensor(m.toarray(), dtype=key[0], device=key[1])
                           for m in (layer._P_scipy, layer._q_scipy, layer._A_scipy))
    P_map, q_map, A_map = cache[key]
    batch = ctx.validate_params(list(params))
    p_stack = _flatten_and_batch_params(tuple(params), ctx, batch)
    needs_grad = torch.is_grad_enabled() and any(p.requires_grad for p in params)
    primal, dual, _, _ = _CustomLayerFunction.apply(
        None if P_map is None else P_map @ p_stack, q_map @ p_stack, A_map @ p_stack,
        ctx, solver_args, needs_grad, None)
    return _recover_results(primal, dual, ctx, batch)


def _check_finite(value: torch.Tensor) -> None:
    """Never return a non-finite value: e.g. a state of 1e300 overflows the quadratic cost."""
    bad = ~torch.isfinite(value.detach())
    if bool(bad.any()):
        rows = torch.nonzero(bad).flatten().tolist()
        raise MPCSolveError(rows, ["non_finite"] * len(rows),
                            f"MPC value is not finite in batch rows {rows} (inputs too large for float64?)")


def _envelope_statistics(prog: "_Program", xi, W, z_ref, P, x_ref) -> torch.Tensor:
    """d (5a) / d (W, z_ref, P, x_ref, V0) at the solution xi, flattened per row (R, O).

    The objective is linear in these cost data at a fixed solution, so the value is
    ``statistics . cost data`` and, by the envelope theorem, d value / d theta is
    ``statistics . d (cost data) / d theta``. (FixedThetaMPC's host path computes the
    same in :func:`torch_mpcrl._host.statistics`.)
    """
    R, N, n = xi.shape[0], prog.N, prog.n
    x = xi[:, : prog.nx].reshape(R, N + 1, n)  # xi = [x_0..x_N, u_0..u_{N-1}]
    zz = torch.cat([x[:, :N], xi[:, prog.nx:].reshape(R, N, prog.m)], 2) - z_ref[:, None]  # (R, N, n+m)
    zd = zz * prog.sqrt_disc  # sqrt(gamma^k) z_k
    s1 = prog.disc_N @ zz  # sum_k gamma^k z_k, (R, n+m)
    eN = (x[:, N] - x_ref)[:, :, None]  # (R, n, 1)
    gN = prog.disc_last * eN
    return torch.cat([(zd.mT @ zd).reshape(R, -1), -2.0 * (W @ s1[:, :, None])[:, :, 0],
                      (gN @ eN.mT).reshape(R, -1), -2.0 * (P @ gN)[:, :, 0], prog.ones[:1].expand(R, 1)], 1)


def _cost_jacobian(qc: QuadraticCost, theta: torch.Tensor) -> torch.Tensor:
    """d (W, z_ref, P, x_ref, V0) / d theta per row, (R, O, p), of ``qc = cost(theta)`` (with its
    graph; zeros where qc does not depend on theta): one batched backward."""
    R, p = theta.shape
    flat = torch.cat([t.reshape(R, -1) for t in qc], 1)
    O = flat.shape[1]
    if not flat.requires_grad:
        return flat.new_zeros(R, O, p)
    go = torch.eye(O, dtype=flat.dtype, device=flat.device)[:, None, :].expand(O, R, O)
    (J,) = torch.autograd.grad(flat, theta, go, is_grads_batched=True, allow_unused=True)
    return flat.new_zeros(R, O, p) if J is None else J.permute(1, 0, 2).contiguous()


def _cost_vector(W, z_ref, P, x_ref, V0) -> torch.Tensor:
    """[W, 0, P, 0, V0] flattened per row: (5a) = statistics . this vector."""
    R = W.shape[0]
    return torch.cat([W.reshape(R, -1), torch.zeros_like(z_ref), P.reshape(R, -1), torch.zeros_like(x_ref),
                      V0[:, None]], 1)


class _EnvelopeValue(torch.autograd.Function):
    """V or Q with its exact first derivatives (envelope theorem), differentiated in one thread.

    d/dtheta = statistics . d cost(theta) / dtheta (a vector-Jacobian product through the
    user's cost function, recomputed in the backward pass), d/ds = -(multiplier of
    x_0 = s), d/da = -(multiplier of u_0 = a). Running the backward inside the solver's
    one-thread section keeps the layer's speed independent of the caller's thread count.
    """

    @staticmethod
    def forward(ctx, value, stats, dV_ds, dV_da, theta, state, action, cost):  # noqa: D102
        ctx.save_for_backward(stats, theta, dV_ds if dV_ds is not None else stats.new_zeros(0),
                              dV_da if dV_da is not None else stats.new_zeros(0))
        ctx.cost = cost
        return value.clone()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):  # noqa: D102
        stats, theta, dV_ds, dV_da = ctx.saved_tensors
        g_theta = g_state = g_action = None
        with _one_thread():
            if ctx.needs_input_grad[4]:
                with torch.enable_grad():
                    th = theta.detach().requires_grad_(True)
                    qc = QuadraticCost(*ctx.cost(th))
                    flat = torch.cat([t.reshape(th.shape[0], -1) for t in qc], 1)
                    if flat.requires_grad:
                        (g_theta,) = torch.autograd.grad(flat, th, grad[:, None] * stats, allow_unused=True)
            if ctx.needs_input_grad[5] and dV_ds.numel():
                g_state = grad[:, None] * dV_ds
            if ctx.needs_input_grad[6] and dV_da.numel():
                g_action = grad[:, None] * dV_da
        return None, None, None, None, g_theta, g_state, g_action, None


def _discounts(gamma: float, N: int, dtype: torch.dtype) -> torch.Tensor:
    """gamma^k for k = 0..N, the discount of (5a)."""
    return torch.as_tensor(gamma, dtype=dtype) ** torch.arange(N + 1, dtype=dtype)


def _psd_factor(P: torch.Tensor) -> torch.Tensor:
    """F with F'F = P for a PSD P (symmetric square root, allows singular P)."""
    evals, evecs = torch.linalg.eigh(P)
    return (evecs * evals.clamp(min=0).sqrt()[:, None, :]) @ evecs.mT


def _as_tensor(t, name: str, dtype: torch.dtype, device=None) -> torch.Tensor:
    """Tensors pass; numpy arrays, lists and numbers become tensors of ``dtype``; else TypeError."""
    if isinstance(t, torch.Tensor):
        return t
    if isinstance(t, (str, bytes, dict)) or t is None:
        raise TypeError(f"{name} must be a torch.Tensor or an array of numbers; got {type(t).__name__}")
    try:
        arr = np.asarray(t)
    except Exception as err:
        raise TypeError(f"{name} must be a torch.Tensor or an array of numbers; got {type(t).__name__}") from err
    if arr.dtype.kind not in "fiu":
        raise TypeError(f"{name} must be a torch.Tensor or an array of numbers; got an array of {arr.dtype}")
    return torch.as_tensor(arr, dtype=dtype, device=device)


def _as_batch(t, name: str, size: int, dtype: torch.dtype) -> torch.Tensor:
    t = _as_tensor(t, name, dtype)
    if not t.is_floating_point():
        raise ValueError(f"{name} must be a floating tensor of dtype {dtype}; got {t.dtype}")
    if t.dtype != dtype:
        raise ValueError(f"{name} must have dtype {dtype} (the MPC's dtype); got {t.dtype}")
    if t.dim() == 1:
        t = t.unsqueeze(0)
    if t.dim() != 2 or t.shape[1] != size:
        raise ValueError(f"{name} must have shape (B, {size}) or ({size},); got {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} must be finite; got NaN or inf")
    return t


def _check_soft(soft: SoftConstraints, n: int, m: int) -> SoftConstraints:
    C, D = np.atleast_2d(np.asarray(soft.C, float)), np.atleast_2d(np.asarray(soft.D, float))
    e, psi = np.asarray(soft.e, float).reshape(-1), np.asarray(soft.psi, float).reshape(-1)
    n_c = C.shape[0]
    if C.shape != (n_c, n) or D.shape != (n_c, m) or e.shape != (n_c,) or psi.shape != (n_c,):
        raise ValueError(f"soft constraints must have C ({n_c}, {n}), D ({n_c}, {m}), e and psi ({n_c},); "
                         f"got {C.shape}, {D.shape}, {e.shape}, {psi.shape}")
    if np.any(psi < 0):
        raise ValueError("soft-constraint penalties psi must be >= 0")
    if soft.C_N is None:
        return SoftConstraints(C, D, e, psi)
    C_N = np.atleast_2d(np.asarray(soft.C_N, float))
    e_N, psi_N = np.asarray(soft.e_N, float).reshape(-1), np.asarray(soft.psi_N, float).reshape(-1)
    if C_N.shape[1] != n or e_N.shape != (C_N.shape[0],) or psi_N.shape != (C_N.shape[0],):
        raise ValueError("terminal soft constraints must have C_N (n_cN, n), e_N and psi_N (n_cN,)")
    if np.any(psi_N < 0):
        raise ValueError("terminal penalties psi_N must be >= 0")
    return SoftConstraints(C, D, e, psi, C_N, e_N, psi_N)


_one_thread = one_thread
