"""The nonlinear MPC (5)-(7) of the paper as a torch module, solved by SQP (:mod:`~torch_mpcrl.mpc.sqp`).

    V_theta(s) = min_{x,u,sigma}  sum_{k<N} gamma^k l_theta(x_k, u_k) + psi' sigma_k
                                  + gamma^N T_theta(x_N) + psi_N' sigma_N - lambda_theta(s)      (5a)
                 s.t. x_{k+1} = f_theta(x_k, u_k),  x_0 = s                                       (5b)
                      g_theta(x_k, u_k) = [C x_k + D u_k - e; h_theta(x_k, u_k)] <= sigma_k          (5c)
                      g_N,theta(x_N) = [C_N x_N - e_N; h_N,theta(x_N)] <= sigma_N
                      sigma >= 0,  u_min <= u_k <= u_max                                           (5d)

    Q_theta(s, a) = the same with u_0 = a (7),  pi_theta(s) = u_0 (6).

Sensitivities of the converged NLP:

* V, Q and their gradients in theta, s and a by the envelope theorem: the NLP's Lagrangian at the
  detached primal-dual optimum, built with autograd in theta, s (through x_0 = s) and a (u_0 = a);
* u_0 (and the predicted trajectory) with the implicit-function derivative of the KKT system on
  the optimum's active set, with the exact Lagrangian Hessian: the local QP's data at the optimum
  (detached) and the KKT residuals (stationarity of the Lagrangian, the model's defects, the soft
  equalities) built by autograd as functions of theta, s, a, through
  :class:`~torch_mpcrl.qp.OCPSensitivity` (one more Riccati factorisation and solve).

The soft constraints (5c) are the rows of the linear ``soft`` ones (constant C, D, e), then those of
the nonlinear ``constraint`` h_theta(x, u) (and ``terminal_constraint`` h_N,theta(x)), any
twice-differentiable function of x, u and theta (a linear constraint with theta in C, D, e
included); psi' sigma_k is not discounted. The SQP linearises h at the iterate (C_k = dh/dx,
D_k = dh/du per row and stage in the QP core); the exact Hessian has the constraints' curvature
lam_k' d^2 h; the value's Lagrangian has lam' (g_theta - sigma), so theta inside h is
differentiated (envelope theorem); u_0's KKT residuals have the soft equalities g_theta = 0 and the
stationarity with dg/dx' lam (implicit function theorem, as for the dynamics).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Literal, cast

import numpy as np
import torch

from torch_mpcrl.mpc.problem import (
    MPCSolution,
    MPCSolveError,
    SoftConstraints,
    StorageFn,
    _batch_inputs,
    _check_finite,
    _check_input_bounds,
    _check_soft,
    _check_theta0,
    _discounts,
    one_thread,
)
from torch_mpcrl.mpc.sqp import (
    Derivatives,
    Iterate,
    Stages,
    cold_start,
    derivatives,
    qp_at,
    rollout_start,
    shifted,
    sqp,
    stage_constraints,
    terminal_constraints,
)
from torch_mpcrl.qp import OCPSensitivity, OCPSolution, active_set

__all__ = ["NonlinearMPC"]

DynamicsFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
StageCostFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
TerminalCostFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
ConstraintFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
TerminalConstraintFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
_OPTIONS = {"tol": 1e-8, "max_iter": 50, "qp_tol": 1e-10, "qp_max_iter": 100}


class NonlinearMPC(torch.nn.Module):
    """Nonlinear parametric MPC (5)-(7), solved by SQP on the stage-wise QP core, batched.

    Parameters
    ----------
    dynamics : callable
        ``f(x (R, n), u (R, m), theta (R, p)) -> x+ (R, n)``, row by row (R rows, any R), twice
        differentiable by autograd.
    stage_cost : callable
        ``l(x (R, n), u (R, m), theta (R, p)) -> (R,)``.
    terminal_cost : callable
        ``T(x (B, n), theta (B, p)) -> (B,)``.
    n_state, n_action, horizon : int
        n, m and N >= 1.
    theta0 : array_like
        Initial parameter vector (p,); stored as the ``nn.Parameter`` ``theta``.
    theta_names : sequence of str, optional
        One name per entry of theta; default ``theta_0, ...``.
    gamma : float
        Discount in (0, 1] of (5a) (the soft-constraint penalties are not discounted).
    u_min, u_max : array_like, optional
        Input bounds (m,), entries may be infinite.
    soft : SoftConstraints, optional
        Linear soft constraints (5c)-(5d), constant: C x_k + D u_k - e <= sigma_k (the special case of
        ``constraint`` with a constant linear h, kept for its shorter form; both may be given: the QP
        then has the rows of ``soft`` first, then those of h).
    storage : callable, optional
        ``lambda_theta(s)`` as ``storage(theta, state) -> (B,)``, subtracted from the value.
    hessian : {"exact", "gauss-newton"}
        The QP's Hessian in the SQP iterations: the stage Lagrangian's (cost plus the costate-weighted
        second derivatives of f), convexified where the QP with it is not strictly convex (a proximal
        term on the inputs held on a bound, delta I, at last a projection per stage on the
        positive-definite cone: :func:`torch_mpcrl.mpc.sqp.convexified`), or the cost's alone. The
        sensitivities always use the exact Hessian at the optimum.
    rti : bool
        Real-time iteration: one SQP step per call from the shifted last solution (closed loop);
        the result is that iterate, not a converged optimum, and its gradients are those of the
        formulas above at that iterate.
    warm_start : bool
        Start each call from the last solution of the same batch size and kind (V or Q), shifted
        by one stage. Rows that fail from it are retried from a cold start (x_k = s, u_k = 0 clipped),
        and rows that fail from a cold start from the model's rollout of those inputs with 4x
        ``max_iter``.
    solver_options : dict, optional
        ``tol`` (scaled KKT residual, 1e-8; >= ``qp_tol``), ``max_iter`` (SQP iterations, 50), ``qp_tol``
        (1e-10) and ``qp_max_iter`` (100) of the QP core's interior point.
    dtype : torch.dtype
        float64 by default.
    constraint : callable, optional
        Nonlinear soft constraints (5c) of every stage k < N, h_theta(x_k, u_k) <= sigma_k,
        sigma_k >= 0: ``h(x (R, n), u (R, m), theta (R, p)) -> (R, n_h)``, row by row as ``dynamics``,
        twice differentiable by autograd (a state-dependent input limit, an obstacle, a linear
        constraint with theta in it ...). The SQP linearises it at each iterate.
    constraint_penalty : array_like, optional
        psi (n_h,) >= 0 of h's slacks in (5a), psi' sigma_k per stage, not discounted; required with
        ``constraint``. Large enough (above the constraint's multiplier) it makes the constraint hold
        exactly wherever it can (an exact penalty); where it cannot, sigma_k takes the violation.
    terminal_constraint : callable, optional
        h_N,theta(x_N) <= sigma_N: ``h_N(x (B, n), theta (B, p)) -> (B, n_hN)``.
    terminal_constraint_penalty : array_like, optional
        psi_N (n_hN,) >= 0, required with ``terminal_constraint``.

    Raises
    ------
    ValueError
        For a horizon < 1, gamma outside (0, 1], u_min > u_max, bad soft constraints, an unknown
        ``hessian`` or solver option, a constraint without its penalty (or the reverse), a penalty that is
        not a finite vector >= 0, or functions (dynamics, costs, constraints) that return the wrong shapes
        (checked once at build).

    Examples
    --------
    >>> import torch
    >>> f = lambda x, u, th: x + 0.1 * torch.sin(x) + th[:, :1] * u
    >>> l = lambda x, u, th: (x**2).sum(1) + (u**2).sum(1)
    >>> T = lambda x, th: (x**2).sum(1)
    >>> mpc = NonlinearMPC(f, l, T, 1, 1, horizon=5, theta0=[0.5], u_min=[-1.0], u_max=[1.0])
    >>> sol = mpc(torch.ones(3, 1, dtype=torch.float64))   # V(s), pi(s)
    >>> sol.value.shape, sol.action.shape
    (torch.Size([3]), torch.Size([3, 1]))
    """

    _u_min: torch.Tensor  #: (m,)
    _u_max: torch.Tensor  #: (m,)
    _discount: torch.Tensor  #: (N + 1,)

    structured = False  #: the trainer's fast fixed-theta path does not apply
    cost_affine = False
    backend = "sqp"
    _bounds_fn = None  # the bounds do not depend on theta (read by the shared input checks)

    def __init__(
        self,
        dynamics: DynamicsFn,
        stage_cost: StageCostFn,
        terminal_cost: TerminalCostFn,
        n_state: int,
        n_action: int,
        horizon: int,
        theta0: np.typing.ArrayLike,
        theta_names: Sequence[str] | None = None,
        gamma: float = 1.0,
        u_min: np.typing.ArrayLike | None = None,
        u_max: np.typing.ArrayLike | None = None,
        soft: SoftConstraints | None = None,
        storage: StorageFn | None = None,
        hessian: Literal["exact", "gauss-newton"] = "exact",
        rti: bool = False,
        warm_start: bool = True,
        solver_options: dict | None = None,
        dtype: torch.dtype = torch.float64,
        constraint: ConstraintFn | None = None,
        constraint_penalty: np.typing.ArrayLike | None = None,
        terminal_constraint: TerminalConstraintFn | None = None,
        terminal_constraint_penalty: np.typing.ArrayLike | None = None,
    ) -> None:
        super().__init__()
        n, m = int(n_state), int(n_action)
        if int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon must be an integer >= 1; got {horizon}")
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma must lie in (0, 1]; got {gamma}")
        if hessian not in ("exact", "gauss-newton"):
            raise ValueError(f"hessian must be 'exact' or 'gauss-newton'; got {hessian!r}")
        for name, fn in (("dynamics", dynamics), ("stage_cost", stage_cost), ("terminal_cost", terminal_cost)):
            if not callable(fn):
                raise TypeError(f"{name} must be a callable; got {type(fn).__name__}")
        unknown = sorted(set(solver_options or {}) - set(_OPTIONS))
        if unknown:
            raise ValueError(f"unknown solver_options {unknown}; expected {', '.join(_OPTIONS)}")
        self.solver_options = {**_OPTIONS, **(solver_options or {})}
        if not float(self.solver_options["tol"]) >= float(self.solver_options["qp_tol"]):
            raise ValueError(
                f"solver_options['tol'] must be >= 'qp_tol' (the QP core's accuracy bounds the KKT residual); "
                f"got {self.solver_options['tol']} < {self.solver_options['qp_tol']}"
            )
        u_lo, u_hi = _check_input_bounds(u_min, u_max, m)
        self.soft = None if soft is None else _check_soft(soft, n, m)
        theta0_t, names = _check_theta0(theta0, theta_names, dtype)
        self.constraint, self.terminal_constraint = constraint, terminal_constraint
        self._psi_h = _check_penalty("constraint", constraint, constraint_penalty, dtype)
        self._psi_hN = _check_penalty("terminal_constraint", terminal_constraint, terminal_constraint_penalty, dtype)
        self.n_state, self.n_action, self.horizon, self.gamma = n, m, int(horizon), float(gamma)
        self.dynamics, self.stage_cost, self.terminal_cost, self.storage = dynamics, stage_cost, terminal_cost, storage
        self.hessian, self.rti, self.warm_start = hessian, bool(rti), bool(warm_start)
        self.theta_names = names
        self.theta = torch.nn.Parameter(theta0_t.clone())
        #: retries (from a cold start, from the model's rollout), failed calls, SQP iterations of all calls
        self.solver_stats = {"retries": 0, "failures": 0, "iterations": 0}
        self._warm: dict[tuple, Iterate] = {}
        self.register_buffer("_u_min", torch.as_tensor(u_lo, dtype=dtype), persistent=False)
        self.register_buffer("_u_max", torch.as_tensor(u_hi, dtype=dtype), persistent=False)
        self.register_buffer("_discount", _discounts(self.gamma, self.horizon, dtype), persistent=False)
        self._check_functions()

    # ----------------------------------------------------------------- public
    def forward(
        self,
        state: torch.Tensor,
        action: torch.Tensor | None = None,
        theta: torch.Tensor | None = None,
        fixed: torch.Tensor | None = None,
        initial_guess: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> MPCSolution:
        """Solve (5) for V_theta(s), or (7) for Q_theta(s, a) when ``action`` is given.

        Parameters
        ----------
        state : torch.Tensor
            (B, n) or (n,).
        action : torch.Tensor, optional
            (B, m) or (m,): u_0 = a, and ``value`` is Q_theta(s, a).
        theta : torch.Tensor, optional
            Parameter rows (B, p) or (p,); default the module's ``theta``.
        fixed : torch.Tensor, optional
            (B,) bool with ``action``: the rows that fix u_0 = a (the others give V).
        initial_guess : (states (B, N+1, n), inputs (B, N, m)), optional
            The SQP's primal start (x_0 is replaced by s, the inputs clipped to the box); default the
            shifted last solution (``warm_start``) or x_k = s, u_k = 0 clipped.

        Returns
        -------
        MPCSolution
            ``value`` (B,) with exact gradients in theta, s, a (envelope theorem); ``action`` (B, m)
            differentiable in theta and s (implicit function theorem, exact Hessian); ``states``,
            ``inputs``. Unbatched inputs give unbatched outputs.

        Raises
        ------
        ValueError
            For a wrong shape, dtype or non-finite input, or an action outside the input bounds.
        MPCSolveError
            With the rows and their status (``"max_iter"``, ``"qp_<status>"``, ``"non_finite"``) when the
            SQP does not converge in some row.
        """
        return self._solve(state, action, theta, True, fixed, initial_guess)

    def value(self, state: torch.Tensor, theta: torch.Tensor | None = None) -> torch.Tensor:
        """V_theta(s) of (5a), (B,), with exact gradients in theta and s. Raises as :meth:`forward`."""
        return self._solve(state, None, theta, False).value

    def q_value(self, state: torch.Tensor, action: torch.Tensor, theta: torch.Tensor | None = None) -> torch.Tensor:
        """Q_theta(s, a) of (7), (B,), with exact gradients in theta, s and a. Raises as :meth:`forward`."""
        return self._solve(state, action, theta, False).value

    def policy(self, state: torch.Tensor, theta: torch.Tensor | None = None) -> torch.Tensor:
        """pi_theta(s) = u_0 of (6), (B, m), differentiable in theta and s. Raises as :meth:`forward`."""
        return self._solve(state, None, theta, True).action

    # ---------------------------------------------------------------- private
    def _check_functions(self) -> None:
        n, m, p = self.n_state, self.n_action, self.theta.numel()
        like = self.theta.detach()
        x, u, th = like.new_zeros(2, n), like.new_zeros(2, m), like.expand(2, p)
        checks = [
            ("dynamics", self.dynamics(x, u, th), (2, n)),
            ("stage_cost", self.stage_cost(x, u, th), (2,)),
            ("terminal_cost", self.terminal_cost(x, th), (2,)),
        ]
        if self.constraint is not None:
            checks.append(("constraint", self.constraint(x, u, th), (2, self._psi_h.numel())))
        if self.terminal_constraint is not None:
            checks.append(("terminal_constraint", self.terminal_constraint(x, th), (2, self._psi_hN.numel())))
        for name, out, shape in checks:
            if not isinstance(out, torch.Tensor) or tuple(out.shape) != shape or out.dtype != like.dtype:
                got = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
                raise ValueError(f"{name} must return a {like.dtype} tensor of shape {shape} for 2 rows; got {got}")

    def _stages(self, theta: torch.Tensor, action: torch.Tensor | None, fixed: torch.Tensor | None) -> Stages:
        Bsz, N, m, n = theta.shape[0], self.horizon, self.n_action, self.n_state
        like: dict[str, Any] = dict(dtype=theta.dtype, device=theta.device)
        lo = self._u_min.expand(Bsz, N, m).clone()
        hi = self._u_max.expand(Bsz, N, m).clone()
        if action is not None:
            rows = torch.ones(Bsz, dtype=torch.bool, device=theta.device) if fixed is None else fixed
            lo[:, 0] = torch.where(rows[:, None], action.detach(), lo[:, 0])
            hi[:, 0] = torch.where(rows[:, None], action.detach(), hi[:, 0])
        soft = self.soft
        z = lambda *shape: torch.zeros(*shape, **like)  # noqa: E731
        t = lambda a: torch.as_tensor(a, **like)  # noqa: E731
        C, D, e, psi = (z(0, n), z(0, m), z(0), z(0)) if soft is None else map(t, soft[:4])
        if soft is None or soft.C_N is None:
            C_N, e_N, psi_N = z(0, n), z(0), z(0)
        else:
            C_N, e_N, psi_N = t(soft.C_N), t(soft.e_N), t(soft.psi_N)
        psi, psi_N = torch.cat([psi, t(self._psi_h)]), torch.cat([psi_N, t(self._psi_hN)])  # linear rows, then h's
        return Stages(
            self.dynamics, self.stage_cost, self.terminal_cost, theta.detach(), self._discount, lo, hi, C, D, e, psi,
            C_N, e_N, psi_N, self.constraint, self.terminal_constraint,
        )  # fmt: skip

    def _start(self, st: Stages, state: torch.Tensor, key: tuple, guess: tuple | None) -> Iterate:
        n_c, n_cN = st.psi.shape[0], st.psi_N.shape[0]
        cold = cold_start(st, state, n_c, n_cN)
        if guess is not None:
            x, u = (torch.as_tensor(g, dtype=state.dtype, device=state.device).detach() for g in guess)
            Bsz, N, n, m = state.shape[0], self.horizon, self.n_state, self.n_action
            if tuple(x.shape[-2:]) != (N + 1, n) or tuple(u.shape[-2:]) != (N, m):
                raise ValueError(f"initial_guess must be states (B, {N + 1}, {n}) and inputs (B, {N}, {m})")
            x = x.expand(Bsz, N + 1, n).clone()
            x[:, 0] = state
            u = torch.minimum(torch.maximum(u.expand(Bsz, N, m), st.u_lo), st.u_hi)
            return cold._replace(x=x, u=u)
        prev = self._warm.get(key) if self.warm_start else None
        return cold if prev is None else shifted(st, prev, state)

    def _run(self, st: Stages, state: torch.Tensor, start: Iterate, cold: bool) -> tuple[Iterate, Derivatives]:
        """The SQP from ``start``; the rows it does not solve once more from the cold start (where ``start``
        was not it), then from the model's rollout of the cold start's inputs with 4x ``max_iter``
        (``rollout_start``: where x_k = s linearises the model far from the trajectory, e.g. a falling pole
        at every stage, the SQP, and IPOPT from the same point, can fail; from the rollout both converge)."""
        o, exact = self.solver_options, self.hessian == "exact"
        tols = (float(o["tol"]), int(o["max_iter"]), float(o["qp_tol"]), int(o["qp_max_iter"]))
        it, d, status, k = sqp(st, start, exact, *tols, rti=self.rti)
        self.solver_stats["iterations"] += k
        n_c, n_cN = st.psi.shape[0], st.psi_N.shape[0]
        retries, retried = [(cold_start, 1)] * (not cold) + [(rollout_start, 4)], False
        for make_start, more in retries:
            failed = [i for i, s in enumerate(status) if s != "solved"]
            if not failed:
                break
            self.solver_stats["retries"] += 1
            rows = torch.as_tensor(failed, device=state.device)
            sub = st._replace(theta=st.theta[rows], u_lo=st.u_lo[rows], u_hi=st.u_hi[rows])
            args = (tols[0], more * tols[1], *tols[2:])
            it2, _, status2, k2 = sqp(sub, make_start(sub, state[rows], n_c, n_cN), exact, *args, rti=self.rti)
            self.solver_stats["iterations"] += k2
            it = Iterate(*(a.index_copy(0, rows, b) for a, b in zip(it, it2, strict=True)))
            for j, i in enumerate(failed):
                status[i] = status2[j]
            retried = True
        if retried:  # the derivatives at the spliced iterate
            d = derivatives(st, it.x, it.u, it.pi, exact, it.lam, it.lam_N)
        failed = [i for i, s in enumerate(status) if s != "solved"]
        if failed:
            self.solver_stats["failures"] += 1
            why = [status[i] for i in failed]
            raise MPCSolveError(failed, why, f"nonlinear MPC not solved in batch rows {failed} (status {why})")
        return it, d

    def _solve(
        self,
        state: torch.Tensor,
        action: torch.Tensor | None,
        theta: torch.Tensor | None,
        differentiable_action: bool,
        fixed: torch.Tensor | None = None,
        guess: tuple | None = None,
    ) -> MPCSolution:
        with one_thread():
            state, action, theta, fixed, Bsz, unbatched = _batch_inputs(cast(Any, self), state, action, theta, fixed)
            st = self._stages(theta, action, fixed)
            key = (Bsz, action is not None, state.device)
            start = self._start(st, state.detach(), key, guess)
            cold = guess is None and key not in self._warm
            it, d = self._run(st, state.detach(), start, cold or not self.warm_start)
            self._warm[key] = it
            sol = self._sensitivities(st, it, d, state, action, theta, differentiable_action)
            return MPCSolution(*(t[0] for t in sol)) if unbatched and Bsz == 1 else sol

    def _sensitivities(
        self, st: Stages, it: Iterate, d: Derivatives, state: torch.Tensor, action: torch.Tensor | None,
        theta: torch.Tensor, differentiable_action: bool,
    ) -> MPCSolution:  # fmt: skip
        """Value (envelope theorem) and, where asked, u's implicit-function derivative (module docstring)."""
        Bsz, N, m = it.u.shape
        n = self.n_state
        R = Bsz * N
        fixed_u = st.u_lo == st.u_hi
        a0 = it.u if action is None else torch.cat([action[:, None], it.u[:, 1:]], 1)
        x = torch.cat([state[:, None], it.x[:, 1:]], 1)  # x_0 = s with its gradient
        u = torch.where(fixed_u, a0, it.u)  # u_0 = a with its gradient
        th = theta[:, None].expand(Bsz, N, -1).reshape(R, -1)
        sig, sigN = d.con.clamp(min=0.0), d.con_N.clamp(min=0.0)
        needs = torch.is_grad_enabled() and any(t.requires_grad for t in (state, theta, u))
        if not needs:
            obj = d.cost.sum(1) + d.cost_N + (sig * st.psi).sum((1, 2)) + (sigN * st.psi_N).sum(1)
            value = obj
        else:
            xk, uk = x[:, :N].reshape(R, n), u.reshape(R, m)
            obj = (st.discount[:N] * self.stage_cost(xk, uk, th).reshape(Bsz, N)).sum(1)
            obj = obj + st.discount[N] * self.terminal_cost(x[:, N], theta)
            obj = obj + (sig * st.psi).sum((1, 2)) + (sigN * st.psi_N).sum(1)
            dyn = self.dynamics(xk, uk, th).reshape(Bsz, N, n) - x[:, 1:]
            soft = stage_constraints(st, x[:, :-1], u, theta) - sig  # h_theta differentiated in theta, s, a
            soft_N = terminal_constraints(st, x[:, -1], theta) - sigN
            lagr = obj + (it.pi * dyn).sum((1, 2)) + (it.lam * soft).sum((1, 2)) + (it.lam_N * soft_N).sum(1)
            value = obj.detach() + (lagr - lagr.detach())
        if differentiable_action and needs:
            x, u = self._action_sensitivity(st, it, d, x, u, th, theta)
        if self.storage is not None:
            value = value - self.storage(theta, state)
        _check_finite(value)
        return MPCSolution(value, u[:, 0], x, u)

    def _action_sensitivity(
        self, st: Stages, it: Iterate, d: Derivatives, x: torch.Tensor, u: torch.Tensor, th: torch.Tensor,
        theta: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
        """(x, u) with the implicit-function derivative of the NLP's KKT system on its active set."""
        Bsz, N, m = it.u.shape
        n, R = self.n_state, Bsz * N
        if self.hessian != "exact":  # the sensitivities need the exact Hessian
            d = derivatives(st, it.x, it.u, it.pi, True, it.lam, it.lam_N)
        data = qp_at(st, it, d, convexify=False)  # the local QP with the exact Hessian at the optimum
        sol = self._solution(st, it, d)
        free, eq, eqN = active_set(sol, data)
        at_hi = (sol.z_hi > sol.t_hi) & ~(st.u_lo == st.u_hi)
        u_data = torch.where(at_hi, st.u_hi, torch.where(st.u_lo == st.u_hi, u, st.u_lo))
        X = it.x[:, :N].clone().requires_grad_(True)
        U = it.u.clone().requires_grad_(True)
        shift_x = torch.cat([(x[:, :1] - x[:, :1].detach()), torch.zeros_like(X[:, 1:])], 1)
        Xs, Us = X + shift_x, U + (u - u.detach())
        xk, uk = Xs.reshape(R, n), Us.reshape(R, m)
        y = self.dynamics(xk, uk, th).reshape(Bsz, N, n)
        c = (st.discount[:N] * self.stage_cost(xk, uk, th).reshape(Bsz, N)).sum()
        g = stage_constraints(st, Xs, Us, theta)  # (5c): the linear rows, then h's
        lagr = c + (it.pi * y).sum() + (it.lam * g).sum()  # the stage Lagrangian, h's curvature with it
        gX, gU = torch.autograd.grad(lagr, (X, U), create_graph=True, allow_unused=True)
        gX = torch.zeros_like(X) if gX is None else gX
        gU = torch.zeros_like(U) if gU is None else gU
        XN = it.x[:, N].clone().requires_grad_(True)
        gNv = terminal_constraints(st, XN, theta)
        (gN,) = torch.autograd.grad(
            (st.discount[N] * self.terminal_cost(XN, theta)).sum() + (it.lam_N * gNv).sum(), XN, create_graph=True,
            allow_unused=True,
        )  # fmt: skip
        gN = torch.zeros_like(XN) if gN is None else gN
        Fx = torch.cat([gX[:, 1:] - it.pi[:, :-1], (gN - it.pi[:, -1])[:, None]], 1)
        Fu = free * gU
        Fdyn = y - it.x[:, 1:]
        Feq = eq * g
        FeqN = eqN * gNv
        xs, us = OCPSensitivity.apply(data, sol, Fx, Fu, Fdyn, Feq, FeqN)
        return torch.cat([x[:, :1], xs], 1), torch.where(free > 0, us, u_data)

    @staticmethod
    def _solution(st: Stages, it: Iterate, d: Derivatives) -> OCPSolution:
        """The optimum as the QP core's :class:`~torch_mpcrl.qp.OCPSolution` (slacks at the iterate)."""
        sig, sigN = d.con.clamp(min=0.0), d.con_N.clamp(min=0.0)
        t, tN = sig - d.con, sigN - d.con_N
        t_hi = torch.where(torch.isfinite(st.u_hi), st.u_hi - it.u, 1.0)
        t_lo = torch.where(torch.isfinite(st.u_lo), it.u - st.u_lo, 1.0)
        return OCPSolution(
            it.x, it.u, sig, sigN, it.pi, it.z_hi, it.z_lo, it.lam, it.lam_s, it.lam_N, it.lam_sN, t_hi, t_lo,
            t, tN, ["solved"] * it.x.shape[0], 0,
        )  # fmt: skip


def _check_penalty(name: str, fn: Any, penalty: Any, dtype: torch.dtype) -> torch.Tensor:
    """The penalty psi (n_h,) of ``name``'s slacks in (5a): a finite vector >= 0, given with the function."""
    if fn is None:
        if penalty is not None:
            raise ValueError(f"{name}_penalty is given without {name}")
        return torch.zeros(0, dtype=dtype)
    if not callable(fn):
        raise TypeError(f"{name} must be a callable; got {type(fn).__name__}")
    if penalty is None:
        raise ValueError(f"{name} needs {name}_penalty (psi, one entry >= 0 per row of {name}'s output)")
    psi = torch.as_tensor(np.asarray(penalty, dtype=float), dtype=dtype)
    if psi.dim() != 1 or psi.numel() == 0 or not bool(torch.isfinite(psi).all()) or bool((psi < 0).any()):
        raise ValueError(f"{name}_penalty must be a non-empty finite vector >= 0; got {penalty!r}")
    return psi
