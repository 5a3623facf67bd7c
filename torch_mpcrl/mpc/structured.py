"""The structured path of backend "native": (5) reduced once to its free directions.

:class:`_Program` eliminates the equalities (5b) once (an orthonormal null-space basis
from an SVD) and keeps every constant map; :func:`solve_structured` solves the reduced
V (5) and Q (7) rows of a batch by the warm-started active-set method of
:func:`torch_mpcrl.qp.solve_active_set` (exact KKT check), :func:`_fallback` the rows
whose warm start fails (DAQP or the interior point, then the exact re-solve on their
active set), and the value's gradients come from the envelope theorem
(:mod:`torch_mpcrl.mpc.sensitivity`). The action's gradient is the re-solve on the
optimum's active set with autograd (:func:`torch_mpcrl.qp.solve_on_active_set`).

Null-space reductions in the solver: this one (the MPC's equalities, once per MPC);
:class:`torch_mpcrl.qp.NativeQP` does the same for any cvxpylayers cone program (it
cannot reuse this one: it sees only the canonical matrices); :mod:`torch_mpcrl.mpc.sparse`
reduces per row (a QR) because there the equalities move with theta. The Q rows of the
interior-point fallback drop u_0 = a by the constant basis ``F_null`` formed here.
"""

from __future__ import annotations

from collections.abc import Callable
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from torch_mpcrl.mpc.problem import MPCSolution, MPCSolveError, QuadraticCost, _check_finite, one_thread
from torch_mpcrl.mpc.sensitivity import _cost_vector, _envelope_statistics, _EnvelopeValue
from torch_mpcrl.qp import (
    QPSolveError,
    daqp_active_set,
    interior_point,
    null_space,
    solve_active_set,
    solve_on_active_set,
)

if TYPE_CHECKING:  # annotations only
    from torch_mpcrl.mpc.module import MPC

__all__: list[str] = []


class _OneThreadBackward(torch.autograd.Function):
    """``fn(*inputs)`` with its autograd graph, whose backward pass runs on torch's one thread.

    The forward builds ``fn``'s graph on detached copies of the inputs (the same arithmetic, so the
    same values); the backward differentiates that graph inside :func:`one_thread`, as every solve
    runs: a user's ``.backward()`` outside the solver would otherwise run these small kernels on
    torch's thread pool (one structured adjoint: 0.96 s on one thread, 5.4 s on two, on a loaded
    2-core machine). First derivatives only; the graph is kept for repeated backward passes.
    """

    @staticmethod
    def forward(ctx: Any, fn: Callable[..., torch.Tensor], *inputs: torch.Tensor | None) -> torch.Tensor:
        leaves = [x.detach().requires_grad_(x.requires_grad) if x is not None else None for x in inputs]
        with torch.enable_grad():
            out = fn(*leaves)
        ctx.graph = (leaves, out)
        return out.detach()

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        leaves, out = ctx.graph
        need = [x for x in leaves if x is not None and x.requires_grad]
        with one_thread():
            grads = iter(torch.autograd.grad(out, need, grad, retain_graph=True, allow_unused=True))
        return (None, *(next(grads) if x is not None and x.requires_grad else None for x in leaves))


def program(mpc: MPC, dtype: torch.dtype, device: torch.device) -> _Program:
    """The MPC's reduced program (5) in ``dtype`` on ``device``, built once and cached on the MPC."""
    key = (dtype, device)
    if key not in mpc._programs:
        (A, B, c), (u_min, u_max) = mpc._model, mpc._u_bounds
        mpc._programs[key] = _Program(A, B, c, mpc.horizon, mpc.gamma, u_min, u_max, dtype, device)
    return mpc._programs[key]


def warm_start(mpc: MPC, rows: int, device: torch.device) -> torch.Tensor | None:
    """The active set (rows, k) that the next structured solve of ``rows`` rows on ``device`` starts
    from (the last such solve's, of :meth:`MPC.forward` or :meth:`FixedThetaMPC.solve`), or None."""
    return mpc._warm.get((rows, torch.device(device)))


def set_warm_start(mpc: MPC, active: torch.Tensor) -> None:
    """Make ``active`` (B, k) bool the warm start of the next structured solve of B rows on its
    device (the tests start the active-set method from a wrong set this way)."""
    mpc._warm[(active.shape[0], active.device)] = active


def solve_structured(
    mpc: MPC,
    state: torch.Tensor,
    theta: torch.Tensor,
    action: torch.Tensor | None,
    fixed: torch.Tensor | None,
    qc: QuadraticCost,
    differentiable_action: bool,
) -> MPCSolution:
    """V (5) and Q (7) rows of a batch on the structured path: reduced QP, warm-started active set,
    envelope values (module docstring)."""
    n, m, N = mpc.n_state, mpc.n_action, mpc.horizon
    B = state.shape[0]
    prog = program(mpc, state.dtype, state.device)
    W, z_ref, P, x_ref, V0 = qc
    opts = mpc.solver_options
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
            assert fixed is not None  # MPC._solve gives a batch with an action its fixed rows
            exclude = fixed[:, None] & prog.u0_rows[None, :]
        else:
            f, exclude = None, None
        guess = mpc._warm.get((B, h.device))
        if guess is None or guess.shape != h.shape:
            guess = torch.zeros_like(h, dtype=torch.bool)
        w, lam, nu, active, ok = solve_active_set(
            H,
            g,
            prog.G,
            h,
            guess,
            prog.F,
            f,
            fixed,
            exclude,
            tol=tol,
            iterations=int(opts.get("active_set_iterations", 8)),
        )
        if not bool(ok.all()):
            w, lam, nu, active = _fallback(mpc, prog, H, g, h, f, fixed, exclude, ok, w, lam, nu, active, tol)
        mpc._warm[(B, h.device)] = active
        xi = xi_p + w @ prog.Z.T
    if (
        differentiable_action
        and torch.is_grad_enabled()
        and (
            state.requires_grad
            or W.requires_grad
            or z_ref.requires_grad
            or P.requires_grad
            or x_ref.requires_grad
            or (action is not None and action.requires_grad)
        )
    ):
        # the same solution, recomputed on its active set with autograd: the exact KKT derivative,
        # its backward pass on one thread as the solve (_OneThreadBackward)
        def on_active_set(
            state: torch.Tensor,
            W: torch.Tensor,
            z_ref: torch.Tensor,
            P: torch.Tensor,
            x_ref: torch.Tensor,
            action: torch.Tensor | None,
        ) -> torch.Tensor:
            xi_p_ = state @ prog.Y_s.T + prog.xi_c
            H_ = prog.hessian(W, P)
            g_ = prog.gradient(W, z_ref, P, x_ref, xi_p_)
            h_ = prog.h0 - state @ prog.Gs.T
            f_ = None if action is None else action - (state @ prog.F_s.T + prog.F_c)
            L_ = torch.linalg.cholesky(H_)
            w_, _, _, _ = solve_on_active_set(L_, g_, prog.G, h_, active, prog.F, f_, fixed)
            return xi_p_ + w_ @ prog.Z.T

        xi_out = _OneThreadBackward.apply(on_active_set, state, W, z_ref, P, x_ref, action)
    else:
        xi_out = xi
    x = xi_out[:, : prog.nx].reshape(B, N + 1, n)
    u = xi_out[:, prog.nx :].reshape(B, N, m)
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
    value = _EnvelopeValue.apply(value_d, stats, dV_ds, dV_da, theta, state, action, mpc.cost)
    if mpc.storage is not None:
        value = value - mpc.storage(theta, state)
    return MPCSolution(value, u[:, 0], x, u)


def _fallback(mpc: MPC, prog: _Program, H, g, h, f, fixed, exclude, ok, w, lam, nu, active, tol):
    """Rows the warm-started active set did not settle: a cold solve, then polish.

    On CPU the cold solve is DAQP (compiled dual active set; ``solver_options
    ["fallback"] = "ipm"`` to skip it); elsewhere, and for rows DAQP does not solve,
    the batched interior point (V rows on the reduced QP; Q rows after eliminating
    u_0 = a). Its active set is where the row is solved exactly once more, with the
    KKT check. Interior-point iteration-limit failures are retried once with four
    times the limit.
    """
    max_iter = int(mpc.solver_options.get("max_iter", 60))
    rows = torch.nonzero(~ok).flatten()
    is_q = fixed[rows] if fixed is not None else torch.zeros(rows.numel(), dtype=torch.bool, device=rows.device)
    guess = active.clone()
    failed, status = [], []
    compiled = None
    choice = mpc.solver_options.get("fallback")  # unset: DAQP on the CPU, the interior point elsewhere
    if choice == "daqp" and h.device.type != "cpu":
        raise ValueError(
            f"solver_options['fallback'] = 'daqp' runs on the CPU only (DAQP is compiled C); this MPC solves on "
            f"{h.device}: use 'ipm' (the batched interior point, any device) or leave it unset"
        )
    if h.device.type == "cpu" and choice in (None, "daqp"):
        compiled = daqp_active_set(
            H[rows],
            g[rows],
            prog.G,
            h[rows],
            prog.F,
            None if f is None else f[rows],
            is_q,
            None if exclude is None else exclude[rows],
        )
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
        v, z, sl, (conv, _) = interior_point(Hv, gv, Gv, hv, tol, max_iter)
        if not bool(conv.all()):  # the retry policy: once more with four times the limit
            mpc.solver_stats["retries"] += 1
            v, z, sl, (conv, _) = interior_point(Hv, gv, Gv, hv, tol, 4 * max_iter)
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
        mpc.solver_stats["failures"] += 1
        order = sorted(range(len(failed)), key=failed.__getitem__)
        failed, status = [failed[i] for i in order], [status[i] for i in order]
        raise MPCSolveError(failed, status, f"MPC solve failed: {QPSolveError(failed, status)}")
    # polish every fallback row exactly on the active set the interior point found
    fs = None if f is None else f[rows]
    ex = None if exclude is None else exclude[rows]
    w_r, lam_r, nu_r, act_r, ok_r = solve_active_set(
        H[rows],
        g[rows],
        prog.G,
        h[rows],
        guess[rows],
        prog.F,
        fs,
        fixed[rows] if fixed is not None else None,
        ex,
        tol=tol,
        iterations=8,
    )
    if not bool(ok_r.all()):
        bad_rows = rows[~ok_r].tolist()
        mpc.solver_stats["failures"] += 1
        raise MPCSolveError(
            bad_rows,
            ["inaccurate"] * len(bad_rows),
            f"MPC solve failed: no exact active set found in batch rows {bad_rows}",
        )
    w, lam, nu, active = w.clone(), lam.clone(), nu.clone(), active.clone()
    w[rows], lam[rows], active[rows] = w_r, lam_r, act_r
    if nu.shape[1]:
        nu[rows] = nu_r
    return w, lam, nu, active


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
        Z, Y, rank = null_space(A_eq)  # Z (n_xi, d), Y = pinv(A_eq)
        if rank < A_eq.shape[0]:
            raise ValueError("the prediction model's equalities are rank deficient")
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
        self.z_index = torch.as_tensor(np.stack([np.concatenate([ix(k), iu(k)]) for k in range(N)]), device=device)
        F_null, F_pinv, _ = null_space(Z[iu(0)])  # u_0 = F w has full row rank m (u_0 is free)
        self.F_null = t(F_null)  # (d, d - m): w = F_pinv f + F_null v on Q rows
        self.F_pinv = t(F_pinv)  # (d, m)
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

    def gradient(
        self, W: torch.Tensor, z_ref: torch.Tensor, P: torch.Tensor, x_ref: torch.Tensor, xi_p: torch.Tensor
    ) -> torch.Tensor:
        """g = Z' (P_xi xi_p + q) (B, d): the objective's slope at the particular solution."""
        e = xi_p[:, self.z_index] - z_ref[:, None, :]  # (B, N, n+m)
        We = torch.einsum("bij,bkj->bki", W, e) * self.disc[: self.N, None]
        eN = xi_p[:, self.ix_N] - x_ref
        return 2.0 * (
            torch.einsum("bki,kia->ba", We, self.Zz) + self.disc[self.N] * (torch.einsum("bij,bj->bi", P, eN) @ self.ZN)
        )

    def objective_slope(
        self, W: torch.Tensor, z_ref: torch.Tensor, P: torch.Tensor, x_ref: torch.Tensor, xi: torch.Tensor
    ) -> torch.Tensor:
        """d objective / d xi (B, n_xi) at xi (the stationarity residual without multipliers)."""
        B = xi.shape[0]
        e = xi[:, self.z_index] - z_ref[:, None, :]
        We = 2.0 * torch.einsum("bij,bkj->bki", W, e) * self.disc[: self.N, None]
        eN = xi[:, self.ix_N] - x_ref
        r = xi.new_zeros(B, xi.shape[1])
        r = r.index_add(1, self.z_index.reshape(-1), We.reshape(B, -1))
        return r.index_add(1, self.ix_N, 2.0 * self.disc[self.N] * torch.einsum("bij,bj->bi", P, eN))
