"""The MPC (5)-(7) with theta in the model and the bounds: reduced per row, exact gradients.

When a task's parameters enter the prediction model ``x+ = A(theta) x + B(theta) u +
c(theta)`` (5b), the input bounds (5d) or the right-hand sides of the soft
constraints (5c), the equality constraints of (5) differ from row to row, so the
null-space reduction that :class:`torch_mpcrl.mpc.MPC`'s structured path computes
once does not apply. This path keeps the sparse form of (5) in the variables
``xi = [x_0 .. x_N, u_0 .. u_{N-1}, sigma_0 .. sigma_{N-1}, sigma_N]``,

    min 1/2 xi' H xi + g' xi + const   s.t.   F xi = f,   G xi <= h,

(F: x_0 = s, the model (5b), and u_0 = a for Q (7)), and reduces it per row on an
orthonormal basis of the null space of F (a complete QR of F'), which stays well
conditioned for unstable A and long horizons, unlike eliminating the states by
powers of A. The reduced QPs of the batch are solved by the torch interior point of
:mod:`torch_mpcrl.qp`. Then, with the detached optimum (xi, z) and the equality
multipliers nu from stationarity (``F' nu = -(H xi + g + G' z)``):

* the value is the Lagrangian ``1/2 xi'H xi + g'xi + const + z'(G xi - h) +
  nu'(F xi - f)``, built with autograd from theta, s and a; its gradients are the
  envelope theorem's (exact; the constraint terms are zero in value and are
  subtracted in value, not in gradient);
* the action u_0 is the solution of the KKT system on the optimum's active set,
  solved with autograd: the exact derivative du_0/dtheta where the active set is
  locally constant (strict complementarity).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from torch_mpcrl.qp import _bmv, _interior_point

__all__ = ["LinearModel", "Bounds"]


class LinearModel(NamedTuple):
    """Batched prediction model (5b), ``x+ = A x + B u + c``; a leading batch dimension B."""

    A: torch.Tensor  #: (B, n, n)
    B: torch.Tensor  #: (B, n, m)
    c: torch.Tensor  #: (B, n)


class Bounds(NamedTuple):
    """Batched bounds of (5c)-(5d); entries left None keep the MPC's constant ones.

    ``u_min``/``u_max`` must be finite exactly where the MPC's constant input bounds
    are (which bounds exist is part of the problem's structure); ``e`` and ``e_N``
    are the right-hand sides of the soft constraints ``C x_k + D u_k <= e + sigma_k``
    and ``C_N x_N <= e_N + sigma_N``.
    """

    u_min: torch.Tensor | None = None  #: (B, m)
    u_max: torch.Tensor | None = None  #: (B, m)
    e: torch.Tensor | None = None  #: (B, n_c)
    e_N: torch.Tensor | None = None  #: (B, n_cN)


class SparseQP(NamedTuple):
    """(5)/(7) of a batch in the variables xi; every field differentiable in theta, s, a."""

    H: torch.Tensor  #: (B, D, D)
    g: torch.Tensor  #: (B, D)
    const: torch.Tensor  #: (B,)
    F: torch.Tensor  #: (B, n_eq, D)
    f: torch.Tensor  #: (B, n_eq)
    G: torch.Tensor  #: (k, D), constant
    h: torch.Tensor  #: (B, k)


def sparse_qp(model: LinearModel, cost, bounds: Bounds, soft, discount: torch.Tensor,
              state: torch.Tensor, action: torch.Tensor | None, finite_min, finite_max) -> SparseQP:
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
    like = dict(dtype=state.dtype, device=state.device)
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
    H = torch.zeros(Bsz, D * D, **like).index_add(
        1, flat, torch.cat([blocks.permute(1, 0, 2, 3).reshape(Bsz, -1), (2.0 * discount[N] * P).reshape(Bsz, -1)], 1)
    ).reshape(Bsz, D, D)
    Wz = -2.0 * _bmv(W, z_ref)
    g = torch.zeros(Bsz, D, **like).index_add(
        1, torch.cat([zk.reshape(-1), xN]),
        torch.cat([(discount[:N, None, None] * Wz[None]).permute(1, 0, 2).reshape(Bsz, -1),
                   -2.0 * discount[N] * _bmv(P, x_ref)], 1))
    const = V0 + discount[:N].sum() * (z_ref * _bmv(W, z_ref)).sum(1) + discount[N] * (x_ref * _bmv(P, x_ref)).sum(1)
    # equalities: x_0 = s, x_{k+1} - A x_k - B u_k = c, (7) u_0 = a
    n_eq = nx + (0 if action is None else m)
    F = torch.zeros(Bsz, n_eq, D, **like)
    eye_n = torch.eye(n, **like)
    F[:, :n, :n] = eye_n
    for k in range(N):
        r = slice((k + 1) * n, (k + 2) * n)
        F[:, r, (k + 1) * n:(k + 2) * n] = eye_n
        F[:, r, k * n:(k + 1) * n] = -A
        F[:, r, nx + k * m:nx + (k + 1) * m] = -Bm
    f = torch.cat([state, c.repeat(1, N)] + ([] if action is None else [action]), 1)
    if action is not None:
        F[:, nx:, nx:nx + m] = torch.eye(m, **like)
    # inequalities (constant G): soft constraints (5c), sigma >= 0 (5d), input bounds (5d)
    G_rows, h_rows = [], []
    if soft is not None:
        C = torch.as_tensor(soft.C, **like)
        Dm = torch.as_tensor(soft.D, **like)
        e = bounds.e if bounds.e is not None else torch.as_tensor(soft.e, **like).expand(Bsz, -1)
        psi = torch.as_tensor(soft.psi, **like)
        psi_all = [psi.repeat(N)]
        for k in range(N):
            Gk = torch.zeros(n_c, D, **like)
            Gk[:, k * n:(k + 1) * n], Gk[:, nx + k * m:nx + (k + 1) * m] = C, Dm
            Gk[:, nx + nu + k * n_c:nx + nu + (k + 1) * n_c] = -torch.eye(n_c, **like)
            G_rows.append(Gk)
            h_rows.append(e)
        if n_cN:
            C_N = torch.as_tensor(soft.C_N, **like)
            e_N = bounds.e_N if bounds.e_N is not None else torch.as_tensor(soft.e_N, **like).expand(Bsz, -1)
            GN = torch.zeros(n_cN, D, **like)
            GN[:, N * n:(N + 1) * n], GN[:, nx + nu + N * n_c:] = C_N, -torch.eye(n_cN, **like)
            G_rows.append(GN)
            h_rows.append(e_N)
            psi_all.append(torch.as_tensor(soft.psi_N, **like))
        n_s = N * n_c + n_cN
        G_rows.append(torch.cat([torch.zeros(n_s, nx + nu, **like), -torch.eye(n_s, **like)], 1))
        h_rows.append(torch.zeros(Bsz, n_s, **like))
        g = g + torch.cat([torch.zeros(nx + nu, **like)] + psi_all)
    eye_D = torch.eye(D, **like)
    for k in range(0 if action is None else 1, N):
        if bool(finite_max.any()):
            G_rows.append(eye_D[u_at(k)][finite_max])
            h_rows.append(bounds.u_max[:, finite_max])
        if bool(finite_min.any()):
            G_rows.append(-eye_D[u_at(k)][finite_min])
            h_rows.append(-bounds.u_min[:, finite_min])
    G = torch.cat(G_rows, 0) if G_rows else torch.zeros(0, D, **like)
    h = torch.cat(h_rows, 1) if h_rows else torch.zeros(Bsz, 0, **like)
    return SparseQP(H, g, const, F, f, G, h)


@torch.no_grad()
def solve(qp: SparseQP, tol: float, max_iter: int):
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
    xi_p = _bmv(Y, torch.linalg.solve_triangular(R1.mT, f.unsqueeze(-1), upper=False).squeeze(-1))
    Hr = Z.mT @ H @ Z
    Hr = 0.5 * (Hr + Hr.mT)
    gr = _bmv(Z.mT, _bmv(H, xi_p) + g)
    Gr = G @ Z  # (B, k, d)
    hr = h - xi_p @ G.T
    if G.shape[0] == 0:  # no inequalities: the interior point takes a shared (0, d) G
        Gr = G.new_zeros(0, Z.shape[2])
    w, z, s, (ok, _) = _interior_point(Hr, gr, Gr, hr, tol, max_iter)
    retried = not bool(ok.all())
    if retried:
        rows = torch.nonzero(~ok).flatten()
        w2, z2, s2, (ok2, _) = _interior_point(Hr[rows], gr[rows], Gr[rows] if Gr.dim() == 3 else Gr, hr[rows],
                                               tol, 4 * max_iter)
        w, z, s = w.index_copy(0, rows, w2), z.index_copy(0, rows, z2), s.index_copy(0, rows, s2)
        ok = ok.index_copy(0, rows, ok2)
    xi = xi_p + _bmv(Z, w)
    r = _bmv(H, xi) + g + z @ G
    nu = -torch.linalg.solve_triangular(R1, _bmv(Y.mT, r).unsqueeze(-1), upper=True).squeeze(-1)
    return xi, z, s, nu, ok, retried


def lagrangian(qp: SparseQP, xi, z, nu) -> tuple[torch.Tensor, torch.Tensor]:
    """(objective at xi, Lagrangian at (xi, z, nu)), differentiable in the QP data."""
    obj = 0.5 * (xi * _bmv(qp.H, xi)).sum(1) + (qp.g * xi).sum(1) + qp.const
    lagr = obj + (z * (xi @ qp.G.T - qp.h)).sum(1) + (nu * (_bmv(qp.F, xi) - qp.f)).sum(1)
    return obj, lagr


def kkt_solution(qp: SparseQP, z, s) -> torch.Tensor:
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
    K = torch.cat([
        torch.cat([H, F.mT, G.mT.expand(Bsz, D, k)], 2),
        torch.cat([F, zeros(n_eq, n_eq), zeros(n_eq, k)], 2),
        torch.cat([act[..., None] * G, zeros(k, n_eq), -torch.diag_embed(1.0 - act)], 2),
    ], 1)
    rhs = torch.cat([-qp.g, qp.f, act * qp.h], 1)
    return torch.linalg.solve(K, rhs)[:, :D]
