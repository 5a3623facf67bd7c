"""The MPC (5)-(7) with theta in the model and the bounds: reduced per row, exact gradients.

When a task's parameters enter the prediction model ``x+ = A(theta) x + B(theta) u +
c(theta)`` (5b), the input bounds (5d) or the right-hand sides of the soft
constraints (5c), the equality constraints of (5) differ from row to row, so the
null-space reduction that :class:`~torch_mpcrl.mpc.MPC`'s structured path (:mod:`torch_mpcrl.mpc.structured`) computes
once does not apply. This path keeps the sparse form of (5) in the variables
``xi = [x_0 .. x_N, u_0 .. u_{N-1}, sigma_0 .. sigma_{N-1}, sigma_N]``,

    min 1/2 xi' H xi + g' xi + const   s.t.   F xi = f,   G xi <= h,

(F: x_0 = s, the model (5b), and u_0 = a for Q (7)), and reduces it per row on an
orthonormal basis of the null space of F (a complete QR of F'), which stays well
conditioned for unstable A and long horizons, unlike eliminating the states by
powers of A. The reduced QPs of the batch are solved by the torch interior point of
:func:`torch_mpcrl.qp.interior_point`. Then, with the detached optimum (xi, z) and the equality
multipliers nu from stationarity (``F' nu = -(H xi + g + G' z)``):

* the value is the Lagrangian ``1/2 xi'H xi + g'xi + const + z'(G xi - h) +
  nu'(F xi - f)``, built with autograd from theta, s and a; its gradients are the
  envelope theorem's (exact; the constraint terms are zero in value and are
  subtracted in value, not in gradient);
* the action u_0 is the solution of the KKT system on the optimum's active set,
  solved with autograd: the exact derivative du_0/dtheta where the active set is
  locally constant (strict complementarity).

Why this path keeps its own reduction and KKT solve: here F changes row by row with
theta, so the elimination is a batched QR per row (differentiable, with the triangular
factor that gives nu), where :func:`torch_mpcrl.qp.null_space` serves the constant
equalities once; and the KKT system holds the equalities F too (a dense solve with
autograd), where :func:`torch_mpcrl.qp.solve_on_active_set` works on the already reduced
QP with a shared G.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, NamedTuple, cast

import torch

from torch_mpcrl.mpc.ocp import checked_bounds
from torch_mpcrl.mpc.problem import Bounds, LinearModel, MPCSolution, MPCSolveError, QuadraticCost, _check_finite
from torch_mpcrl.qp import bmv, interior_point

if TYPE_CHECKING:  # annotations only
    from torch_mpcrl.mpc.module import MPC
    from torch_mpcrl.mpc.problem import SoftConstraints

__all__: list[str] = []


def _model_and_bounds(mpc: MPC, theta: torch.Tensor) -> tuple[LinearModel, Bounds]:
    """model(theta) and bounds(theta) (or the constant ones), checked: shapes, finiteness, order."""
    n, m, B = mpc.n_state, mpc.n_action, theta.shape[0]
    if mpc._model_fn is None:
        model = LinearModel(mpc._A.expand(B, n, n), mpc._B.expand(B, n, m), mpc._c.expand(B, n))
    else:
        model = LinearModel(*mpc._model_fn(theta))
        for name, shape in (("A", (B, n, n)), ("B", (B, n, m)), ("c", (B, n))):
            t = getattr(model, name)
            if not isinstance(t, torch.Tensor) or tuple(t.shape) != shape or t.dtype != theta.dtype:
                got = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
                raise ValueError(f"model(theta).{name} must be a {theta.dtype} tensor of shape {shape}; got {got}")
            if not bool(torch.isfinite(t.detach()).all()):
                raise ValueError(f"model(theta).{name} is not finite")
    given = checked_bounds(mpc, theta)
    u_min = mpc._u_min.expand(B, m) if given.u_min is None else given.u_min
    u_max = mpc._u_max.expand(B, m) if given.u_max is None else given.u_max
    if bool((u_min.detach() > u_max.detach()).any()):
        rows = torch.nonzero((u_min.detach() > u_max.detach()).any(1)).flatten().tolist()
        raise ValueError(f"bounds(theta) give u_min > u_max in batch rows {rows}")
    return model, Bounds(u_min, u_max, given.e, given.e_N)


def solve_sparse(
    mpc: MPC,
    state: torch.Tensor,
    theta: torch.Tensor,
    action: torch.Tensor | None,
    fixed: torch.Tensor | None,
    qc: QuadraticCost,
    differentiable_action: bool,
) -> MPCSolution:
    """V (5) and Q (7) rows with theta in the model or bounds: (5) per row in sparse form (module docstring)."""
    n, m, N = mpc.n_state, mpc.n_action, mpc.horizon
    B = state.shape[0]
    model, bounds = _model_and_bounds(mpc, theta)
    assert bounds.u_min is not None and bounds.u_max is not None  # _model_and_bounds gives both
    if action is not None:
        outside = ((action < bounds.u_min.detach() - 1e-9) | (action > bounds.u_max.detach() + 1e-9)).any(1)
        outside = outside if fixed is None else outside & fixed
        if bool(outside.any()):
            bad_rows = torch.nonzero(outside).flatten().tolist()
            raise ValueError(f"action outside the input bounds in batch rows {bad_rows}")
    everything = torch.arange(B, device=state.device)
    if action is None or fixed is None or bool(fixed.all()):
        groups = [(everything, action is not None)]
    else:  # V rows and Q rows have different equalities: one solve each
        groups = [(torch.nonzero(~fixed).flatten(), False), (torch.nonzero(fixed).flatten(), True)]
    opts = mpc.solver_options
    tol, max_iter = float(opts.get("tol", 1e-10)), int(opts.get("max_iter", 60))
    finite_min, finite_max = torch.isfinite(mpc._u_min), torch.isfinite(mpc._u_max)
    value = state.new_zeros(B)
    xi_all: torch.Tensor | None = None
    for rows, with_action in groups:
        if rows.numel() == 0:
            continue
        pick = lambda t: None if t is None else t[rows]  # noqa: E731
        qp = _sparse_qp(
            LinearModel(*(t[rows] for t in model)),
            QuadraticCost(*(t[rows] for t in qc)),
            Bounds(*map(pick, bounds)),
            mpc._soft,
            mpc._discount,
            state[rows],
            action[rows] if with_action and action is not None else None,
            finite_min,
            finite_max,
        )
        xi, z, s, nu, ok, retried = _solve_qp(qp, tol, max_iter)
        mpc.solver_stats["retries"] += int(retried)
        with torch.no_grad():  # the solution's own check: finite, equalities and inequalities hold
            scale = 1.0 + qp.f.detach().abs().amax(1, keepdim=True)
            ok &= torch.isfinite(xi).all(1)
            ok &= ((bmv(qp.F.detach(), xi) - qp.f.detach()).abs() <= 1e-6 * scale).all(1)
            ok &= (xi @ qp.G.T - qp.h.detach() <= 1e-6 * (1.0 + qp.h.detach().abs())).all(1)
        if not bool(ok.all()):
            mpc.solver_stats["failures"] += 1
            bad = rows[~ok].tolist()
            raise MPCSolveError(bad, ["not_solved"] * len(bad), f"MPC solve failed in batch rows {bad}")
        obj, lagr = _lagrangian(qp, xi, z, nu)
        value = value.index_put((rows,), obj.detach() + (lagr - lagr.detach()))  # envelope gradients
        needs = any(t.requires_grad for t in (qp.H, qp.g, qp.F, qp.f, qp.h))
        if not with_action and differentiable_action and torch.is_grad_enabled() and needs:
            xi = _kkt_solution(qp, z, s)  # u_0's exact derivative on the active set
        xi_all = xi.new_zeros(B, xi.shape[1]) if xi_all is None else xi_all
        xi_all = xi_all.index_put((rows,), xi)
    xi_all = cast(torch.Tensor, xi_all)  # None only for an empty batch, which fails here as before
    x = xi_all[:, : n * (N + 1)].reshape(B, N + 1, n)
    u = xi_all[:, n * (N + 1) : n * (N + 1) + N * m].reshape(B, N, m)
    if mpc.storage is not None:
        value = value - mpc.storage(theta, state)
    _check_finite(value)
    return MPCSolution(value, u[:, 0], x, u)


class _SparseQP(NamedTuple):
    """(5)/(7) of a batch in the variables xi; every field differentiable in theta, s, a."""

    H: torch.Tensor  #: (B, D, D)
    g: torch.Tensor  #: (B, D)
    const: torch.Tensor  #: (B,)
    F: torch.Tensor  #: (B, n_eq, D)
    f: torch.Tensor  #: (B, n_eq)
    G: torch.Tensor  #: (k, D), constant
    h: torch.Tensor  #: (B, k)


def _sparse_qp(
    model: LinearModel,
    cost: QuadraticCost,
    bounds: Bounds,
    soft: SoftConstraints | None,
    discount: torch.Tensor,
    state: torch.Tensor,
    action: torch.Tensor | None,
    finite_min: torch.Tensor,
    finite_max: torch.Tensor,
) -> _SparseQP:
    """The QP (5) (or (7) with ``action``) of each row in the variables xi.

    ``cost`` is a batched :class:`~torch_mpcrl.mpc.QuadraticCost`; ``bounds`` has
    u_min, u_max as (B, m) tensors and e / e_N as (B, .) or None (then ``soft``'s);
    ``discount`` is gamma^k, k = 0..N; ``finite_min``/``finite_max`` (m,) say which
    input bounds exist. u_0's bounds are left out when u_0 = a is fixed.
    """
    A, Bm, c = model
    W, z_ref, P, x_ref, V0 = cost
    Bsz, n, m = Bm.shape
    N = discount.numel() - 1
    like: dict[str, Any] = dict(dtype=state.dtype, device=state.device)
    n_c = 0 if soft is None else soft.C.shape[0]
    n_cN = 0 if soft is None or soft.C_N is None else soft.C_N.shape[0]
    nx, nu = n * (N + 1), N * m
    D = nx + nu + N * n_c + n_cN
    x_at = lambda k: torch.arange(k * n, (k + 1) * n, device=state.device)  # noqa: E731
    u_at = lambda k: torch.arange(nx + k * m, nx + (k + 1) * m, device=state.device)  # noqa: E731
    # objective (5a): sum_k gamma^k |z_k - z_ref|_W^2 + gamma^N |x_N - x_ref|_P^2 + V0 + psi' sigma
    zk = torch.stack([torch.cat([x_at(k), u_at(k)]) for k in range(N)])  # (N, n+m) indices of z_k
    rows_i = zk[:, :, None].expand(N, n + m, n + m).reshape(-1)
    cols_i = zk[:, None, :].expand(N, n + m, n + m).reshape(-1)
    blocks = 2.0 * discount[:N, None, None, None] * W[None]  # (N, B, n+m, n+m)
    xN = x_at(N)
    flat = torch.cat([rows_i * D + cols_i, (xN[:, None] * D + xN[None, :]).reshape(-1)])
    H = (
        torch.zeros(Bsz, D * D, **like)
        .index_add(
            1,
            flat,
            torch.cat([blocks.permute(1, 0, 2, 3).reshape(Bsz, -1), (2.0 * discount[N] * P).reshape(Bsz, -1)], 1),
        )
        .reshape(Bsz, D, D)
    )
    Wz = -2.0 * bmv(W, z_ref)
    g = torch.zeros(Bsz, D, **like).index_add(
        1,
        torch.cat([zk.reshape(-1), xN]),
        torch.cat(
            [
                (discount[:N, None, None] * Wz[None]).permute(1, 0, 2).reshape(Bsz, -1),
                -2.0 * discount[N] * bmv(P, x_ref),
            ],
            1,
        ),
    )
    const = V0 + discount[:N].sum() * (z_ref * bmv(W, z_ref)).sum(1) + discount[N] * (x_ref * bmv(P, x_ref)).sum(1)
    # equalities: x_0 = s, x_{k+1} - A x_k - B u_k = c, (7) u_0 = a
    n_eq = nx + (0 if action is None else m)
    F = torch.zeros(Bsz, n_eq, D, **like)
    eye_n = torch.eye(n, **like)
    F[:, :n, :n] = eye_n
    for k in range(N):
        r = slice((k + 1) * n, (k + 2) * n)
        F[:, r, (k + 1) * n : (k + 2) * n] = eye_n
        F[:, r, k * n : (k + 1) * n] = -A
        F[:, r, nx + k * m : nx + (k + 1) * m] = -Bm
    f = torch.cat([state, c.repeat(1, N)] + ([] if action is None else [action]), 1)
    if action is not None:
        F[:, nx:, nx : nx + m] = torch.eye(m, **like)
    # inequalities (constant G): soft constraints (5c), sigma >= 0 (5d), input bounds (5d)
    G_rows: list[torch.Tensor] = []
    h_rows: list[torch.Tensor] = []
    if soft is not None:
        C = torch.as_tensor(soft.C, **like)
        Dm = torch.as_tensor(soft.D, **like)
        e = bounds.e if bounds.e is not None else torch.as_tensor(soft.e, **like).expand(Bsz, -1)
        psi = torch.as_tensor(soft.psi, **like)
        psi_all = [psi.repeat(N)]
        for k in range(N):
            Gk = torch.zeros(n_c, D, **like)
            Gk[:, k * n : (k + 1) * n], Gk[:, nx + k * m : nx + (k + 1) * m] = C, Dm
            Gk[:, nx + nu + k * n_c : nx + nu + (k + 1) * n_c] = -torch.eye(n_c, **like)
            G_rows.append(Gk)
            h_rows.append(e)
        if n_cN:
            C_N = torch.as_tensor(soft.C_N, **like)
            e_N = bounds.e_N if bounds.e_N is not None else torch.as_tensor(soft.e_N, **like).expand(Bsz, -1)
            GN = torch.zeros(n_cN, D, **like)
            GN[:, N * n : (N + 1) * n], GN[:, nx + nu + N * n_c :] = C_N, -torch.eye(n_cN, **like)
            G_rows.append(GN)
            h_rows.append(e_N)
            psi_all.append(torch.as_tensor(soft.psi_N, **like))
        n_s = N * n_c + n_cN
        G_rows.append(torch.cat([torch.zeros(n_s, nx + nu, **like), -torch.eye(n_s, **like)], 1))
        h_rows.append(torch.zeros(Bsz, n_s, **like))
        g = g + torch.cat([torch.zeros(nx + nu, **like)] + psi_all)
    eye_D = torch.eye(D, **like)
    assert bounds.u_min is not None and bounds.u_max is not None  # solve_sparse passes both
    for k in range(0 if action is None else 1, N):
        if bool(finite_max.any()):
            G_rows.append(eye_D[u_at(k)][finite_max])
            h_rows.append(bounds.u_max[:, finite_max])
        if bool(finite_min.any()):
            G_rows.append(-eye_D[u_at(k)][finite_min])
            h_rows.append(-bounds.u_min[:, finite_min])
    G = torch.cat(G_rows, 0) if G_rows else torch.zeros(0, D, **like)
    h = torch.cat(h_rows, 1) if h_rows else torch.zeros(Bsz, 0, **like)
    return _SparseQP(H, g, const, F, f, G, h)


@torch.no_grad()
def _solve_qp(
    qp: _SparseQP, tol: float, max_iter: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, bool]:
    """Optimum of each row: (xi, z, s, nu, converged, retried), all detached.

    The equalities are eliminated on an orthonormal null-space basis Z of F (from a
    complete QR of F'), xi = xi_p + Z w with xi_p the least-norm solution of
    F xi = f; the reduced QPs go to the interior point (one retry with four times
    the iterations); nu solves F' nu = -(H xi + g + G'z) in least squares.
    """
    H, g, F, f, G, h = (t.detach() for t in (qp.H, qp.g, qp.F, qp.f, qp.G, qp.h))
    n_eq = F.shape[1]
    Q, R = torch.linalg.qr(F.mT, mode="complete")
    Y, Z, R1 = Q[:, :, :n_eq], Q[:, :, n_eq:], R[:, :n_eq, :]
    xi_p = bmv(Y, torch.linalg.solve_triangular(R1.mT, f.unsqueeze(-1), upper=False).squeeze(-1))
    Hr = Z.mT @ H @ Z
    Hr = 0.5 * (Hr + Hr.mT)
    gr = bmv(Z.mT, bmv(H, xi_p) + g)
    Gr = G @ Z  # (B, k, d)
    hr = h - xi_p @ G.T
    if G.shape[0] == 0:  # no inequalities: the interior point takes a shared (0, d) G
        Gr = G.new_zeros(0, Z.shape[2])
    w, z, s, (ok, _) = interior_point(Hr, gr, Gr, hr, tol, max_iter)
    retried = not bool(ok.all())
    if retried:
        rows = torch.nonzero(~ok).flatten()
        w2, z2, s2, (ok2, _) = interior_point(
            Hr[rows], gr[rows], Gr[rows] if Gr.dim() == 3 else Gr, hr[rows], tol, 4 * max_iter
        )
        w, z, s = w.index_copy(0, rows, w2), z.index_copy(0, rows, z2), s.index_copy(0, rows, s2)
        ok = ok.index_copy(0, rows, ok2)
    xi = xi_p + bmv(Z, w)
    r = bmv(H, xi) + g + z @ G
    nu = -torch.linalg.solve_triangular(R1, bmv(Y.mT, r).unsqueeze(-1), upper=True).squeeze(-1)
    return xi, z, s, nu, ok, retried


def _lagrangian(
    qp: _SparseQP, xi: torch.Tensor, z: torch.Tensor, nu: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(objective at xi, Lagrangian at (xi, z, nu)), differentiable in the QP data."""
    obj = 0.5 * (xi * bmv(qp.H, xi)).sum(1) + (qp.g * xi).sum(1) + qp.const
    lagr = obj + (z * (xi @ qp.G.T - qp.h)).sum(1) + (nu * (bmv(qp.F, xi) - qp.f)).sum(1)
    return obj, lagr


def _kkt_solution(qp: _SparseQP, z: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """xi of the KKT system on the active set {z > s}, with autograd (exact dxi/d data).

    ``[[H, F', G'], [F, 0, 0], [M G, 0, -(I - M)]] [xi; nu; z] = [-g; f; M h]``,
    M the 0/1 diagonal of the active set: active rows hold with equality,
    inactive multipliers are zero.
    """
    H, F, G = qp.H, qp.F, qp.G
    Bsz, D = qp.g.shape
    n_eq, k = F.shape[1], G.shape[0]
    act = (z > s).to(qp.g.dtype)
    zeros = lambda r, c: H.new_zeros(Bsz, r, c)  # noqa: E731
    K = torch.cat(
        [
            torch.cat([H, F.mT, G.mT.expand(Bsz, D, k)], 2),
            torch.cat([F, zeros(n_eq, n_eq), zeros(n_eq, k)], 2),
            torch.cat([act[..., None] * G, zeros(k, n_eq), -torch.diag_embed(1.0 - act)], 2),
        ],
        1,
    )
    rhs = torch.cat([-qp.g, qp.f, act * qp.h], 1)
    return torch.linalg.solve(K, rhs)[:, :D]
