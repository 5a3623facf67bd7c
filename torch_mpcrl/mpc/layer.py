"""Backends "native-layer" and "diffcp": (5) as a cvxpy program in a ``CvxpyLayer``.

:func:`_build` writes the problem (5) or (7), DPP in the cost data, state and action;
:func:`solve_layer` solves a batch through the layer (with :class:`torch_mpcrl.qp.NativeQP`
through :func:`torch_mpcrl.qp.native_layer_call`, or cvxpylayers' default diffcp/Clarabel),
checks every row's solution independently (:func:`_check_solution`) and gives the value its
envelope-theorem gradients from the layer's duals.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import cvxpy as cp
import numpy as np
import torch

from torch_mpcrl.mpc.problem import MPCSolution, MPCSolveError, QuadraticCost, _check_finite, _psd_factor
from torch_mpcrl.qp import CvxpyLayer, NativeQP, QPSolveError, native_layer_call

if TYPE_CHECKING:  # annotations only
    from torch_mpcrl.mpc.module import MPC

__all__: list[str] = []


def solve_layer(
    mpc: MPC,
    state: torch.Tensor,
    theta: torch.Tensor,
    action: torch.Tensor | None,
    fixed: torch.Tensor | None,
    qc: QuadraticCost,
    differentiable_action: bool,
) -> MPCSolution:
    """V (5) or Q (7) for a batch through the MPC's ``CvxpyLayer`` (module docstring)."""
    N, dtype, B = mpc.horizon, theta.dtype, state.shape[0]
    if fixed is not None and not bool(fixed.all()):
        raise ValueError(
            f"mixed V and Q rows (fixed) need the structured native backend; this MPC uses {mpc.backend!r}"
        )
    W, z_ref, P, x_ref, V0 = qc

    layer, n_out = cvxpy_layer(mpc, action is not None)
    w_lin = -2.0 * torch.einsum("bij,bj->bi", W, z_ref)
    p_lin = -2.0 * torch.einsum("bij,bj->bi", P, x_ref)
    if mpc.backend != "diffcp":
        weights = (W, P)
    else:
        weights = (torch.linalg.cholesky(W).mT, _psd_factor(P))
    params = [*weights, w_lin, p_lin, state] + ([action] if action is not None else [])
    if not differentiable_action:
        params = [p.detach() for p in params]
    solver_args = (
        {"mode": "dense"}
        if (mpc.backend == "diffcp" and torch.is_grad_enabled() and any(p.requires_grad for p in params))
        else {}
    )
    out = _call_layer(mpc, layer, params, solver_args, B)
    x, u, nu_s = out[0], out[1], out[2]
    _check_solution(mpc, x, u, state, action)

    # objective (5a) at the detached optimum: exact value, envelope gradients
    xd, ud = x.detach(), u.detach()
    z = torch.cat([xd[:, :N], ud], dim=2) - z_ref[:, None, :]
    disc = mpc._discount[:N]
    stage = torch.einsum("bki,bij,bkj->bk", z, W, z) @ disc
    e_N = xd[:, N] - x_ref
    value = V0 + stage + mpc._discount[N] * torch.einsum("bi,bij,bj->b", e_N, P, e_N)
    if mpc._soft is not None:
        sig = out[n_out - 1].detach()
        value = value + sig.reshape(B, -1) @ _soft_penalty(mpc, dtype, sig.device)
    if mpc.storage is not None:
        value = value - mpc.storage(theta, state)
    # cvxpy's duals of x_0 == s and u_0 == a are -dV/ds and -dQ/da (checked by tests)
    value = value - ((state - state.detach()) * nu_s.detach()).sum(1)
    if action is not None:
        value = value - ((action - action.detach()) * out[3].detach()).sum(1)
    _check_finite(value)
    return MPCSolution(value, u[:, 0], x, u)


def _call_layer(
    mpc: MPC, layer: CvxpyLayer, params: list[torch.Tensor], solver_args: dict[str, Any], B: int
) -> tuple[torch.Tensor, ...]:
    """Solve; on an iteration-limit failure retry once with 4x the limit (the retry policy)."""
    solve = native_layer_call if mpc.backend != "diffcp" else _layer_call
    try:
        return solve(layer, params, solver_args)
    except QPSolveError as err:
        failure = err
        if mpc.backend != "diffcp" and "max_iter" in err.status:
            mpc.solver_stats["retries"] += 1
            limit = 4 * int(mpc.solver_options.get("max_iter", NativeQP().max_iter))
            try:
                return solve(layer, params, {**solver_args, "max_iter": limit})
            except QPSolveError as err2:
                failure = err2
        mpc.solver_stats["failures"] += 1
        raise MPCSolveError(failure.rows, failure.status, f"MPC solve failed: {failure}") from failure
    except (ValueError, TypeError):
        raise
    except Exception as err:  # diffcp / Clarabel failures
        mpc.solver_stats["failures"] += 1
        raise MPCSolveError(list(range(B)), ["error"] * B, f"MPC solve failed: {err}") from err


def _soft_penalty(mpc: MPC, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    s = mpc._soft
    assert s is not None  # called only for an MPC with soft constraints
    psi = np.tile(s.psi, mpc.horizon)
    if s.C_N is not None:
        psi = np.concatenate([psi, s.psi_N])
    return torch.as_tensor(psi, dtype=dtype, device=device)


def _check_solution(
    mpc: MPC, x: torch.Tensor, u: torch.Tensor, state: torch.Tensor, action: torch.Tensor | None
) -> None:
    """Independent check of every row: finite, x_0 = s, dynamics and bounds hold."""
    with torch.no_grad():
        x, u = x.detach(), u.detach()
        scale = 1.0 + x.abs().amax(dim=(1, 2))
        pred = x[:, :-1] @ mpc._A.T + u @ mpc._B.T + mpc._c
        err = torch.maximum((x[:, 1:] - pred).abs().amax(dim=(1, 2)), (x[:, 0] - state).abs().amax(1))
        viol = torch.maximum((mpc._u_min - u).amax(dim=(1, 2)), (u - mpc._u_max).amax(dim=(1, 2)))
        if action is not None:
            err = torch.maximum(err, (u[:, 0] - action).abs().amax(1))
        bad = ~torch.isfinite(x).all(dim=(1, 2)) | ~torch.isfinite(u).all(dim=(1, 2))
        bad |= (err > 1e-6 * scale) | (viol > 1e-6 * (1 + u.abs().amax(dim=(1, 2))))
        if bool(bad.any()):
            rows = torch.nonzero(bad).flatten().tolist()
            raise MPCSolveError(
                rows, ["inaccurate"] * len(rows), f"MPC solution violates its constraints in batch rows {rows}"
            )


def cvxpy_layer(mpc: MPC, with_action: bool) -> tuple[CvxpyLayer, int]:
    """The MPC's ``CvxpyLayer`` of (5), or of (7) ``with_action``, built once, and its number of
    outputs (x, u, the dual of x_0 = s[, of u_0 = a][, the slacks]): the layer backends' program,
    also the seam through which the tests compare :func:`torch_mpcrl.qp.native_layer_call` with
    ``CvxpyLayer.forward``."""
    if with_action not in mpc._layers:
        mpc._layers[with_action] = _build(mpc, with_action)
    return mpc._layers[with_action]


def _build(mpc: MPC, with_action: bool) -> tuple[CvxpyLayer, int]:
    """The cvxpy problem (5) or (7), DPP in the cost data, state and action."""
    (A, B, c), (u_min, u_max) = mpc._model, mpc._u_bounds
    n, m, N, g = mpc.n_state, mpc.n_action, mpc.horizon, mpc.gamma
    native = mpc.backend != "diffcp"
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
    if mpc._soft is not None:
        sf = mpc._soft
        n_c = sf.C.shape[0]
        n_cN = 0 if sf.C_N is None else sf.C_N.shape[0]
        sig = cp.Variable(N * n_c + n_cN, nonneg=True)
        for k in range(N):
            cons.append(sf.C @ x[k] + sf.D @ u[k] <= sf.e + sig[k * n_c : (k + 1) * n_c])
        obj += sf.psi @ cp.reshape(sig[: N * n_c], (n_c, N), order="F") @ np.ones(N)
        if n_cN:
            cons.append(sf.C_N @ x[N] <= sf.e_N + sig[N * n_c :])
            obj += sf.psi_N @ sig[N * n_c :]
        variables.append(sig)
    prob = cp.Problem(cp.Minimize(obj), cons)
    solver = NativeQP(**{k: v for k, v in mpc.solver_options.items() if k in ("tol", "max_iter")}) if native else None
    solver_args = {} if native else {"solve_method": "Clarabel"}
    layer = CvxpyLayer(prob, params, variables, solver=solver, solver_args=solver_args)
    return layer, len(variables)


def _layer_call(layer: CvxpyLayer, params: list[torch.Tensor], solver_args: dict[str, Any]) -> tuple[torch.Tensor, ...]:
    return layer(*params, solver_args=solver_args)
