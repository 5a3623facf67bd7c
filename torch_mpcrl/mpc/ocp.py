"""The MPC (5)-(7) with theta in the model and the bounds on the stage-wise QP core (backend "ocp").

When theta enters the prediction model ``x+ = A_k(theta) x + B_k(theta) u + c_k(theta)``
(5b), the input bounds (5d) or the right-hand sides of the soft constraints (5c), this
path writes (5) stage by stage (:class:`~torch_mpcrl.qp.OCPQP`: the stage blocks of
2 gamma^k W(theta), the model of each stage, the bounds) and solves every row by the
Riccati interior point :func:`~torch_mpcrl.qp.solve_ocp` (O(N) per row, batched). Then, at
the detached primal-dual optimum:

* the value (5a) / (7) is the Lagrangian of (5) built with autograd from theta, s and a,
  with x_0 = s and u_0 = a substituted, the model's multipliers the costates of the
  recursion: its gradients are the envelope theorem's (exact); the constraint terms are
  zero in value and subtracted in value, not in gradient (:func:`_lagrangian`);
* the action u_0 (6) and the predicted trajectory carry the implicit-function derivative
  of the KKT system on the optimum's active set (:class:`~torch_mpcrl.qp.OCPSensitivity`),
  whose backward pass is one more Riccati factorisation and solve, for all parameters
  at once (:func:`_kkt_residuals`).

A theta shared by the batch (a (p,) vector, or rows that are equal and need no per-row
gradient) is recognised: model(theta), cost(theta) and bounds(theta) are formed once, on
one row. The model may be stage-varying: ``model(theta)`` may return A (B, N, n, n),
B (B, N, n, m) and c (B, N, n) instead of (B, n, n), (B, n, m), (B, n).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch

from torch_mpcrl.mpc.problem import Bounds, LinearModel, MPCSolution, MPCSolveError, QuadraticCost, _check_finite
from torch_mpcrl.qp import (
    OCPQP,
    OCPSensitivity,
    OCPSolution,
    active_set,
    polish,
    solve_ocp_active_set,
    solve_ocp_with_retries,
)

if TYPE_CHECKING:  # annotations only
    from torch_mpcrl.mpc.module import MPC

__all__: list[str] = []

#: primal-dual active-set changes before the interior point takes a row (``solver_options["active_set_iterations"]``)
ACTIVE_SET_CHANGES = 8


def _shared(theta: torch.Tensor) -> bool:
    """True when one row of theta stands for all: an expanded vector, or equal rows without gradient."""
    if theta.shape[0] == 1 or theta.stride(0) == 0:
        return True
    return not theta.requires_grad and bool((theta == theta[:1]).all())


def _check(t: object, name: str, shapes: tuple[tuple[int, ...], ...], dtype: torch.dtype) -> torch.Tensor:
    if not isinstance(t, torch.Tensor) or tuple(t.shape) not in shapes or t.dtype != dtype:
        got = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
        want = " or ".join(str(s) for s in shapes)
        raise ValueError(f"{name} must be a {dtype} tensor of shape {want}; got {got}")
    if not bool(torch.isfinite(t.detach()).all()):
        raise ValueError(f"{name} is not finite")
    return t


def model_and_bounds(mpc: MPC, theta: torch.Tensor) -> tuple[LinearModel, Bounds]:
    """model(theta) (5b) as (b, N, .) stage tensors and bounds(theta) (5c)-(5d), checked (shapes,
    finiteness, order)."""
    n, m, N, b = mpc.n_state, mpc.n_action, mpc.horizon, theta.shape[0]
    if mpc._model_fn is None:
        A, Bm, c = mpc._A[None], mpc._B[None], mpc._c[None]
    else:
        got = LinearModel(*mpc._model_fn(theta))
        A = _check(got.A, "model(theta).A", ((b, n, n), (b, N, n, n)), theta.dtype)
        Bm = _check(got.B, "model(theta).B", ((b, n, m), (b, N, n, m)), theta.dtype)
        c = _check(got.c, "model(theta).c", ((b, n), (b, N, n)), theta.dtype)
    stages = LinearModel(
        A if A.dim() == 4 else A[:, None].expand(-1, N, n, n),
        Bm if Bm.dim() == 4 else Bm[:, None].expand(-1, N, n, m),
        c if c.dim() == 3 else c[:, None].expand(-1, N, n),
    )
    given = checked_bounds(mpc, theta)
    soft = mpc._soft
    n_cN = 0 if soft is None or soft.C_N is None else soft.C_N.shape[0]
    out = {k: v for k, v in given._asdict().items() if v is not None}
    u_min = out.get("u_min", mpc._u_min[None])
    u_max = out.get("u_max", mpc._u_max[None])
    crossed = (u_min.detach() > u_max.detach()).any(1)
    if bool(crossed.any()):
        rows = torch.nonzero(crossed).flatten().tolist()
        raise ValueError(f"bounds(theta) give u_min > u_max in batch rows {rows} (no input satisfies (5d))")
    e = out.get("e", theta.new_tensor(soft.e)[None] if soft is not None else theta.new_zeros(1, 0))
    e_N = out.get("e_N", theta.new_tensor(soft.e_N)[None] if soft is not None and n_cN else theta.new_zeros(1, 0))
    return stages, Bounds(u_min, u_max, e, e_N)


def checked_bounds(mpc: MPC, theta: torch.Tensor) -> Bounds:
    """bounds(theta) of (5c)-(5d) as given (fields None where not given), checked: (b, .) shapes and dtype,
    finite (the input bounds exactly where the MPC's constant ones are), e and e_N only with soft
    constraints that have them. The sparse path checks with it too."""
    b, m = theta.shape[0], mpc.n_action
    given = Bounds(*mpc._bounds_fn(theta)) if mpc._bounds_fn is not None else Bounds()
    soft = mpc._soft
    n_c = 0 if soft is None else soft.C.shape[0]
    n_cN = 0 if soft is None or soft.C_N is None else soft.C_N.shape[0]
    for name, size in (("e", n_c), ("e_N", n_cN)):
        if getattr(given, name) is not None and size == 0:
            raise ValueError(f"bounds(theta).{name} needs soft constraints with that right-hand side")
    out = {}
    for name, size in (("u_min", m), ("u_max", m), ("e", n_c), ("e_N", n_cN)):
        t = getattr(given, name)
        if t is None:
            continue
        if not isinstance(t, torch.Tensor) or tuple(t.shape) != (b, size) or t.dtype != theta.dtype:
            got_shape = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
            raise ValueError(
                f"bounds(theta).{name} must be a {theta.dtype} tensor of shape {(b, size)}; got {got_shape}"
            )
        const = {"u_min": mpc._u_min, "u_max": mpc._u_max}.get(name)
        finite = torch.isfinite(t.detach())
        if const is None and not bool(finite.all()):
            raise ValueError(f"bounds(theta).{name} is not finite")
        if const is not None and not bool((finite == torch.isfinite(const)).all()):
            raise ValueError(
                f"bounds(theta).{name} must be finite exactly where the MPC's {name} is "
                f"({torch.isfinite(const).tolist()})"
            )
        out[name] = t
    return Bounds(**{k: out.get(k) for k in Bounds._fields})


def stage_qp(
    mpc: MPC, qc: QuadraticCost, model: LinearModel, bounds: Bounds, state: torch.Tensor, lo: torch.Tensor,
    hi: torch.Tensor,
) -> tuple[OCPQP, torch.Tensor]:  # fmt: skip
    """(5) of the batch as an :class:`OCPQP` (differentiable in its data) and the constant of (5a)."""
    n, m, N = mpc.n_state, mpc.n_action, mpc.horizon
    W, z_ref, P, x_ref, V0 = qc
    # z'Wz = z'((W + W')/2)z: the symmetric part is the Hessian, also for a theta that perturbs W unsymmetrically
    W, P = 0.5 * (W + W.mT), 0.5 * (P + P.mT)
    disc = mpc._discount
    like: dict[str, Any] = dict(dtype=state.dtype, device=state.device)
    H = 2.0 * disc[:N, None, None] * W[:, None]  # (b, N, n+m, n+m)
    g = -2.0 * disc[:N, None] * (W @ z_ref[..., None])[:, None, :, 0]  # (b, N, n+m)
    const = V0 + disc[:N].sum() * (z_ref * (W @ z_ref[..., None])[..., 0]).sum(1)
    const = const + disc[N] * (x_ref * (P @ x_ref[..., None])[..., 0]).sum(1)
    soft = mpc._soft
    if soft is None:
        C, D, psi = torch.zeros(0, n, **like), torch.zeros(0, m, **like), torch.zeros(0, **like)
    else:
        C, D, psi = (torch.as_tensor(t, **like) for t in (soft.C, soft.D, soft.psi))
    if soft is None or soft.C_N is None:
        C_N, psi_N = torch.zeros(0, n, **like), torch.zeros(0, **like)
    else:
        C_N, psi_N = torch.as_tensor(soft.C_N, **like), torch.as_tensor(soft.psi_N, **like)
    assert bounds.e is not None and bounds.e_N is not None  # model_and_bounds gives them
    qp = OCPQP(
        model.A, model.B, model.c, H[..., :n, :n], H[..., n:, :n], H[..., n:, n:], g[..., :n], g[..., n:],
        2.0 * disc[N] * P, -2.0 * disc[N] * (P @ x_ref[..., None])[..., 0], state, lo, hi, C, D,
        bounds.e[:, None].expand(-1, N, -1), psi, C_N, bounds.e_N, psi_N,
    )  # fmt: skip
    return qp, const


def _lagrangian(
    qp: OCPQP, const: torch.Tensor, sol: OCPSolution, x: torch.Tensor, u: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(objective (5a), Lagrangian of (5)) at the detached optimum, x_0 = s and fixed inputs substituted."""
    xk, xN = x[:, :-1], x[:, -1]
    mv = lambda M, v: (M @ v[..., None])[..., 0]  # noqa: E731
    obj = 0.5 * (xk * mv(qp.Q, xk)).sum((1, 2)) + (u * mv(qp.S, xk)).sum((1, 2)) + 0.5 * (u * mv(qp.R, u)).sum((1, 2))
    obj = obj + (qp.q * xk).sum((1, 2)) + (qp.r * u).sum((1, 2)) + 0.5 * (xN * mv(qp.QN, xN)).sum(1)
    obj = obj + (qp.qN * xN).sum(1) + const + (sol.sigma * qp.psi).sum((1, 2)) + (sol.sigma_N * qp.psi_N).sum(1)
    dyn = mv(qp.A, xk) + mv(qp.B, u) + qp.c - x[:, 1:]
    hi = torch.where(torch.isfinite(qp.u_hi), qp.u_hi, 0.0)
    lo = torch.where(torch.isfinite(qp.u_lo), qp.u_lo, 0.0)
    soft = xk @ qp.C.mT + u @ qp.D.mT - sol.sigma - qp.e
    soft_N = xN @ qp.C_N.mT - sol.sigma_N - qp.e_N
    lagr = obj + (sol.pi * dyn).sum((1, 2)) + (sol.z_hi * (u - hi)).sum((1, 2)) + (sol.z_lo * (lo - u)).sum((1, 2))
    lagr = lagr + (sol.lam * soft).sum((1, 2)) + (sol.lam_N * soft_N).sum(1)
    return obj, lagr


def _kkt_residuals(
    qp: OCPQP, sol: OCPSolution, x: torch.Tensor, u: torch.Tensor, free: torch.Tensor, eq: torch.Tensor,
    eqN: torch.Tensor,
) -> tuple[torch.Tensor, ...]:  # fmt: skip
    """The KKT conditions of the active set as functions of the QP data (values ~0; the constant
    soft-constraint and bound terms, with no data in them, are left out)."""
    mv = lambda M, v: (M @ v[..., None])[..., 0]  # noqa: E731
    xk, xN, pi = x[:, :-1], x[:, -1], sol.pi
    gx = mv(qp.Q, xk) + mv(qp.S.mT, u) + qp.q + mv(qp.A.mT, pi)
    Fx = torch.cat([gx[:, 1:] - pi[:, :-1], (mv(qp.QN, xN) + qp.qN - pi[:, -1])[:, None]], 1)
    Fu = free * (mv(qp.S, xk) + mv(qp.R, u) + qp.r + mv(qp.B.mT, pi))
    Fdyn = mv(qp.A, xk) + mv(qp.B, u) + qp.c - x[:, 1:]
    Feq = eq * (xk @ qp.C.mT + u @ qp.D.mT - qp.e)
    FeqN = eqN * (xN @ qp.C_N.mT - qp.e_N)
    return Fx, Fu, Fdyn, Feq, FeqN


def _shifted(last: OCPSolution | None, qp: OCPQP) -> OCPSolution | None:
    """The last solution of the same batch size and kind shifted by one stage (the last stage repeated),
    as the interior point's start (``solver_options["warm_start"]``); None if there is none of these shapes."""
    if last is None or last.x.shape[:2] != (qp.x0.shape[0], qp.A.shape[1] + 1) or last.u.shape[2] != qp.B.shape[3]:
        return None
    sh = lambda t: torch.cat([t[:, 1:], t[:, -1:]], 1)  # noqa: E731
    stage = (last.x, last.u, last.sigma, last.pi, last.z_hi, last.z_lo, last.lam, last.lam_s)
    x, u, sigma, pi, z_hi, z_lo, lam, lam_s = (sh(t) for t in stage)
    return last._replace(x=x, u=u, sigma=sigma, pi=pi, z_hi=z_hi, z_lo=z_lo, lam=lam, lam_s=lam_s)


def _solve_rows(qp: OCPQP, tol: float, max_iter: int, mpc: MPC, start: OCPSolution | None = None) -> OCPSolution:
    """(5) of every row: primal-dual active-set steps from ``start``'s active set or the empty one
    (:func:`~torch_mpcrl.qp.solve_ocp_active_set`, ``solver_options["active_set_iterations"]``,
    default 8, 0 to skip), then, for the rows they leave unsolved, the interior point (from ``start`` where
    given) polished on its active set (:func:`_interior_point`)."""
    changes = int(mpc.solver_options.get("active_set_iterations", ACTIVE_SET_CHANGES))
    if changes > 0:
        sol = solve_ocp_active_set(qp, start, changes)
        rest = torch.tensor([s == "max_iter" for s in sol.status], device=qp.x0.device)
        if not bool(rest.any()):
            return sol
        idx = torch.nonzero(rest).flatten()
        sub = None if start is None else start.rows(idx)
        return sol.with_rows(idx, _interior_point(qp.rows(idx), tol, max_iter, mpc, sub))
    return _interior_point(qp, tol, max_iter, mpc, start)


def _interior_point(qp: OCPQP, tol: float, max_iter: int, mpc: MPC, start: OCPSolution | None) -> OCPSolution:
    """The interior point with its retries (:func:`~torch_mpcrl.qp.solve_ocp_with_retries`, counted in
    ``solver_stats["retries"]``), polished on its active set."""
    sol, retries = solve_ocp_with_retries(qp, tol, max_iter, start)
    mpc.solver_stats["retries"] += retries
    return polish(qp, sol)


def solve_ocp_path(
    mpc: MPC,
    state: torch.Tensor,
    theta: torch.Tensor,
    action: torch.Tensor | None,
    fixed: torch.Tensor | None,
    differentiable_action: bool,
) -> MPCSolution:
    """V (5) and Q (7) rows with theta anywhere in (5): the stage-wise QP core (module docstring)."""
    m, N = mpc.n_action, mpc.horizon
    Bsz = state.shape[0]
    rows = theta[:1] if _shared(theta) else theta
    qc = mpc._cost(rows, rows.shape[0])
    model, bounds = model_and_bounds(mpc, rows)
    assert bounds.u_min is not None and bounds.u_max is not None
    lo = bounds.u_min[:, None].expand(-1, N, m)
    hi = bounds.u_max[:, None].expand(-1, N, m)
    if action is not None:
        fix = torch.ones(Bsz, dtype=torch.bool, device=state.device) if fixed is None else fixed
        outside = ((action < bounds.u_min.detach() - 1e-9) | (action > bounds.u_max.detach() + 1e-9)).any(1) & fix
        if bool(outside.any()):
            bad_rows = torch.nonzero(outside).flatten().tolist()
            raise ValueError(f"action outside the input bounds in batch rows {bad_rows}")
        at0 = torch.zeros(N, dtype=torch.bool, device=state.device)
        at0[0] = True
        mask = (fix[:, None] & at0[None])[..., None]  # (B, N, 1): u_0 = a in the Q rows (7)
        a = action[:, None].expand(Bsz, N, m)
        lo, hi = torch.where(mask, a, lo), torch.where(mask, a, hi)
    qp, const = stage_qp(mpc, qc, model, bounds, state, lo, hi)
    data = OCPQP(*(t.detach() for t in qp))
    opts = mpc.solver_options
    key = ("ocp", Bsz, state.device, action is None)
    start = _shifted(mpc._warm.get(key), data) if opts.get("warm_start", False) else None
    sol = _solve_rows(data, float(opts.get("tol", 1e-10)), int(opts.get("max_iter", 60)), mpc, start)
    failed = [i for i, s in enumerate(sol.status) if s != "solved"]
    if opts.get("warm_start", False):
        mpc._warm[key] = None if failed else sol
    if failed:
        mpc.solver_stats["failures"] += 1
        status = [sol.status[i] for i in failed]
        raise MPCSolveError(failed, status, f"MPC solve failed in batch rows {failed} (status {status})")
    fixed_u = (data.u_lo == data.u_hi).expand_as(sol.u)
    x = torch.cat([state[:, None], sol.x[:, 1:]], 1)  # x_0 = s with its gradient
    u = torch.where(fixed_u, qp.u_lo.expand_as(sol.u), sol.u)  # u_0 = a with its gradient
    obj, lagr = _lagrangian(qp, const, sol, x, u)
    value = obj.detach() + (lagr - lagr.detach())  # envelope gradients
    needs = torch.is_grad_enabled() and (state.requires_grad or any(t.requires_grad for t in qp))
    if differentiable_action and needs:
        free, eq, eqN = active_set(sol, data)
        at_hi = (sol.z_hi > sol.t_hi) & ~fixed_u
        u_data = torch.where(at_hi, qp.u_hi.expand_as(u), qp.u_lo.expand_as(u))
        u_act = torch.where(free > 0, sol.u, u_data)
        residuals = _kkt_residuals(qp, sol, x, u_act, free, eq, eqN)
        xs, us = OCPSensitivity.apply(data, sol, *residuals)
        x = torch.cat([state[:, None], xs], 1)
        u = torch.where(free > 0, us, u_data)
    if mpc.storage is not None:
        value = value - mpc.storage(theta, state)
    _check_finite(value)
    return MPCSolution(value, u[:, 0], x, u)
