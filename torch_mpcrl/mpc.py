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
vector theta to (W, z_ref, P, x_ref, V0) with a ``cost`` function; theta enters
only the objective, so the constraint data of the QP stay constant.

Values and their gradients (the paper's "sensitivity analysis", [3]) use the
envelope theorem (DESIGN.md, "Exact value gradients"): at a primal-dual optimum,
dV/dtheta is the partial derivative of the Lagrangian with the solution held
fixed, dV/ds is the dual of x_0 = s and dQ/da the dual of u_0 = a. The module
therefore evaluates the objective in torch at the detached optimum, which gives
exact first derivatives through autograd without differentiating the solver.
The action u_0 is differentiated through the layer's backward pass.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Literal, NamedTuple

import cvxpy as cp
import numpy as np
import torch
from cvxpylayers.interfaces.custom_if import _CvxpyLayer as _CustomLayerFunction
from cvxpylayers.torch import CvxpyLayer
from cvxpylayers.torch.cvxpylayer import _flatten_and_batch_params, _recover_results

from torch_mpcrl.qp import NativeQP, QPSolveError

__all__ = ["MPC", "MPCSolution", "MPCSolveError", "QuadraticCost", "SoftConstraints"]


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
    backend : {"native", "diffcp"}
        ``"native"``: :class:`~torch_mpcrl.qp.NativeQP`, batched in torch (default).
        ``"diffcp"``: cvxpylayers' default backend (Clarabel inside diffcp), the
        reference; its action gradients use ``mode="dense"`` (the default lsqr
        mode gives wrong gradients, DESIGN.md).
    solver_options : dict, optional
        Keyword arguments of :class:`~torch_mpcrl.qp.NativeQP` (``tol``,
        ``max_iter``) for the native backend. Retry policy: a call whose native
        solve runs out of iterations is solved once more with four times the
        iteration limit (``solver_stats["retries"]``); if that fails too, or the
        problem is infeasible, ``solver_stats["failures"]`` grows and
        :class:`MPCSolveError` is raised. Solutions that violate the MPC's own
        constraints are never returned.
    dtype : torch.dtype
        Floating type of theta and of all computations (float64 by default).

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
        backend: Literal["native", "diffcp"] = "native",
        solver_options: dict | None = None,
        dtype: torch.dtype = torch.float64,
    ) -> None:
        super().__init__()
        A = np.atleast_2d(np.asarray(A, dtype=float))
        B = np.atleast_2d(np.asarray(B, dtype=float))
        n, m = B.shape
        if A.shape != (n, n):
            raise ValueError(f"A must have shape ({n}, {n}) to match B {B.shape}; got {A.shape}")
        if int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon must be an integer >= 1; got {horizon}")
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma must lie in (0, 1]; got {gamma}")
        if backend not in ("native", "diffcp"):
            raise ValueError(f"backend must be 'native' or 'diffcp'; got {backend!r}")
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
        if backend == "native":
            NativeQP(**self.solver_options)  # validate the options now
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
        return self._solve(state, action, theta, differentiable_action=True)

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

    # ---------------------------------------------------------------- private
    def _solve(self, state, action, theta, differentiable_action: bool) -> MPCSolution:
        n, m, N = self.n_state, self.n_action, self.horizon
        dtype = self.theta.dtype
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
        if action is not None:
            action = action.expand(B, m)
            outside = ((action < self._u_min - 1e-9) | (action > self._u_max + 1e-9)).any(1)
            if bool(outside.any()):
                rows = torch.nonzero(outside).flatten().tolist()
                raise ValueError(f"action outside the input bounds in batch rows {rows}")
        qc = self._cost(theta, B)
        W, z_ref, P, x_ref, V0 = qc

        layer, n_out = self._layer(action is not None)
        w_lin = -2.0 * torch.einsum("bij,bj->bi", W, z_ref)
        p_lin = -2.0 * torch.einsum("bij,bj->bi", P, x_ref)
        if self.backend == "native":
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
        sol = MPCSolution(value, u[:, 0], x, u)
        if unbatched and B == 1:
            sol = MPCSolution(*(t[0] for t in sol))
        return sol

    def _call_layer(self, layer: CvxpyLayer, params: list, solver_args: dict, B: int):
        """Solve; on an iteration-limit failure retry once with 4x the limit (the retry policy)."""
        solve = _native_layer_call if self.backend == "native" else _layer_call
        try:
            return solve(layer, params, solver_args)
        except QPSolveError as err:
            failure = err
            if self.backend == "native" and "max_iter" in err.status:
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

    def _cost(self, theta: torch.Tensor, B: int) -> QuadraticCost:
        n, m = self.n_state, self.n_action
        qc = QuadraticCost(*self.cost(theta))
        expected = {"stage_weight": (B, n + m, n + m), "stage_ref": (B, n + m),
                    "terminal_weight": (B, n, n), "terminal_ref": (B, n), "constant": (B,)}
        for name, shape in expected.items():
            t = getattr(qc, name)
            if tuple(t.shape) != shape:
                raise ValueError(f"cost(theta).{name} must have shape {shape}; got {tuple(t.shape)}")
        if not bool(torch.isfinite(torch.cat([t.detach().reshape(B, -1) for t in qc], 1)).all()):
            bad = [name for name in expected if not torch.isfinite(getattr(qc, name)).all()]
            raise ValueError(f"cost(theta).{bad[0]} is not finite")
        W = qc.stage_weight
        if not torch.allclose(W, W.mT, rtol=1e-10, atol=1e-12):
            raise ValueError("cost(theta).stage_weight must be symmetric")
        _, info = torch.linalg.cholesky_ex(W.detach())
        if bool((info != 0).any()):
            rows = torch.nonzero(info != 0).flatten().tolist()
            raise ValueError(f"stage weight M(theta) is not positive definite in batch rows {rows}")
        return qc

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
        native = self.backend == "native"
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
        solver = NativeQP(**self.solver_options) if native else None
        solver_args = {} if native else {"solve_method": "Clarabel"}
        layer = CvxpyLayer(prob, params, variables, solver=solver, solver_args=solver_args)
        return layer, len(variables)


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


def _discounts(gamma: float, N: int, dtype: torch.dtype) -> torch.Tensor:
    """gamma^k for k = 0..N, the discount of (5a)."""
    return torch.as_tensor(gamma, dtype=dtype) ** torch.arange(N + 1, dtype=dtype)


def _psd_factor(P: torch.Tensor) -> torch.Tensor:
    """F with F'F = P for a PSD P (symmetric square root, allows singular P)."""
    evals, evecs = torch.linalg.eigh(P)
    return (evecs * evals.clamp(min=0).sqrt()[:, None, :]) @ evecs.mT


def _as_batch(t: torch.Tensor, name: str, size: int, dtype: torch.dtype) -> torch.Tensor:
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor; got {type(t).__name__}")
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
