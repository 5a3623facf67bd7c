"""Warm-started active-set solves of the reduced QP: the hot path of the MPC's structured solve.

    min_w 1/2 w'H w + g'w   s.t.   G w <= h   [and F w = f on the rows that have it]

with H (B, d, d) positive definite and G (k, d), F (m_f, d) shared by the batch.

Which function does what:

* :func:`solve_on_active_set`: the exact minimiser on a given active set (the KKT system
  through its Schur complement), differentiable by autograd; on a fixed active set that
  *is* the implicit-function derivative. The one "solve on the active set" of the
  structured path: the active-set iteration, the polish after a cold solve and the
  differentiable recomputation of u_0 all call it. (:class:`torch_mpcrl.mpc.FixedThetaMPC`
  does the same Schur solve with the Schur complements of all rows formed once per theta.)
* :func:`solve_active_set`: the primal-dual active-set iteration (Hintermueller, Ito and
  Kunisch 2002) from a warm start, each step one :func:`solve_on_active_set`.
* :func:`daqp_active_set`: the active set of each row from DAQP (compiled, CPU), the cold
  solve before the exact re-solve.
* :func:`active_order`: the padded index lists of the active rows that the Schur solves use.
"""

from __future__ import annotations

from typing import cast

import numpy as np
import torch

from torch_mpcrl.qp.base import QPSolveError

__all__ = ["active_order", "solve_on_active_set", "solve_active_set", "daqp_active_set"]


def active_order(act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices of each row's active constraints, in index order, padded to the largest count.

    Parameters
    ----------
    act : torch.Tensor
        (B, k) bool, the active set of each row.

    Returns
    -------
    order : torch.Tensor
        (B, K) long, K the largest count of active rows in the batch.
    valid : torch.Tensor
        (B, K) bool, False on the padding.
    """
    n_act = act.sum(1)
    K = int(n_act.max()) if act.shape[1] else 0
    order = torch.argsort((~act).to(torch.int8), dim=1, stable=True)[:, :K]
    return order, torch.arange(K, device=act.device) < n_act.unsqueeze(1)


def solve_on_active_set(
    L: torch.Tensor,
    g: torch.Tensor,
    G: torch.Tensor,
    h: torch.Tensor,
    act: torch.Tensor,
    F: torch.Tensor | None,
    f: torch.Tensor | None,
    has_eq: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Minimiser of 1/2 w'Hw + g'w s.t. G_S w = h_S (S = ``act``) and F w = f (rows ``has_eq``).

    One step of the active-set method (and the exact re-solve of the MPC's reduced QP
    (5)/(7) on an optimum's active set). Solved through the Schur complement of the KKT
    system on the active rows only: with C the stacked active rows of a batch row
    (padded to the largest count in the batch) and d their right-hand sides,

        (C H^-1 C') mu = C w_free - d,   w = w_free - H^-1 C' mu,   w_free = -H^-1 g.

    Differentiable by autograd in L, g, h and f: on a fixed active set this *is* the
    implicit-function derivative of the KKT conditions.

    Parameters
    ----------
    L : torch.Tensor
        (B, d, d) Cholesky factor of H = L L'.
    g : torch.Tensor
        (B, d).
    G, h : torch.Tensor
        (k, d) shared inequality rows and (B, k) right-hand sides.
    act : torch.Tensor
        (B, k) bool, the rows of G w <= h held with equality.
    F, f : torch.Tensor or None
        (m_f, d) shared equality rows and (B, m_f) right-hand sides.
    has_eq : torch.Tensor or None
        (B,) bool, the batch rows with F w = f.

    Returns
    -------
    w : torch.Tensor
        (B, d).
    lam : torch.Tensor
        (B, k), the multipliers of G w <= h (0 off the active set; not clamped).
    nu : torch.Tensor
        (B, m_f), the multipliers of F w = f.
    singular : torch.Tensor
        (B,) bool, rows whose active constraints are dependent.
    """
    B, d = g.shape
    k = G.shape[0]
    m_f = 0 if F is None else F.shape[0]
    w = -torch.cholesky_solve(g.unsqueeze(-1), L).squeeze(-1)
    lam = g.new_zeros(B, k)
    nu = g.new_zeros(B, m_f)
    singular = torch.zeros(B, dtype=torch.bool, device=g.device)
    with_eq = bool(m_f) and has_eq is not None and bool(has_eq.any())
    if not (k and bool(act.any())) and not with_eq:
        return w, lam, nu, singular
    order, valid = active_order(act)  # the active inequality rows of each batch row, padded
    K_in = order.shape[1]
    C = G[order] * valid.unsqueeze(-1).to(g.dtype)  # (B, K_in, d)
    rhs_d = torch.gather(h, 1, order)
    if with_eq:  # then the equality rows F w = f of the rows that have them
        assert F is not None and has_eq is not None  # with_eq needs both
        C = torch.cat([C, F.expand(B, m_f, d) * has_eq.to(g.dtype)[:, None, None]], 1)
        rhs_d = torch.cat([rhs_d, cast(torch.Tensor, f)], 1)  # f comes with F; a missing f fails here as before
        valid = torch.cat([valid, has_eq[:, None].expand(B, m_f)], 1)
    vf = valid.to(g.dtype)
    HiCt = torch.cholesky_solve(C.mT, L)  # (B, d, K)
    M = (C @ HiCt) * (vf.unsqueeze(1) * vf.unsqueeze(2)) + torch.diag_embed(1.0 - vf)
    rhs = ((C @ w.unsqueeze(-1)).squeeze(-1) - rhs_d) * vf
    mu, info = torch.linalg.solve_ex(M, rhs.unsqueeze(-1))
    mu = mu.squeeze(-1) * vf
    singular = info != 0
    w = w - (HiCt @ mu.unsqueeze(-1)).squeeze(-1)
    if K_in:
        lam = lam.scatter_add(1, order, mu[:, :K_in])
    if with_eq:
        nu = mu[:, K_in:]
    return w, lam, nu, singular


def solve_active_set(
    H: torch.Tensor,
    g: torch.Tensor,
    G: torch.Tensor,
    h: torch.Tensor,
    guess: torch.Tensor,
    F: torch.Tensor | None = None,
    f: torch.Tensor | None = None,
    has_eq: torch.Tensor | None = None,
    exclude: torch.Tensor | None = None,
    tol: float = 1e-10,
    iterations: int = 10,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Warm-started primal-dual active-set method for min 1/2 w'Hw + g'w s.t. G w <= h [, F w = f].

    The hot solve of the MPC's reduced QP (5)/(7) on the structured path. Starting from
    the active set ``guess`` (e.g. the previous solve's), each iteration solves the
    equality-constrained QP on the current set exactly (:func:`solve_on_active_set`) and
    updates the set the primal-dual way (Hintermueller, Ito and Kunisch 2002): violated
    rows in, rows with negative multipliers out. A row whose KKT conditions hold
    (feasible, all multipliers >= 0) is optimal, and is solved to rounding, not to a
    tolerance.

    Parameters
    ----------
    H : torch.Tensor
        (B, d, d), positive definite.
    g : torch.Tensor
        (B, d).
    G, h : torch.Tensor
        (k, d) shared inequality rows, (B, k) right-hand sides.
    guess : torch.Tensor
        (B, k) bool, the starting active set.
    F, f, has_eq : torch.Tensor, optional
        Equalities F w = f ((m_f, d), (B, m_f)) on the batch rows ``has_eq`` (B,).
    exclude : torch.Tensor, optional
        (B, k) bool, inequality rows that the equalities make redundant (they stay
        inactive and unchecked).
    tol : float
        Primal feasibility tolerance (relative to 1 + max |h|).
    iterations : int
        Updates of the set at most; rows not settled come back with ``ok = False``
        for another method to solve.

    Returns
    -------
    w, lam, nu, active, ok : torch.Tensor
        (B, d), (B, k) >= 0, (B, m_f), (B, k) bool and (B,) bool, all detached.

    Raises
    ------
    QPSolveError
        With status ``"not_positive_definite"`` for rows whose H has no Cholesky factor.
    """
    B, d = g.shape
    k = G.shape[0]
    L, info = torch.linalg.cholesky_ex(H)
    if bool((info != 0).any()):
        rows = torch.nonzero(info != 0).flatten().tolist()
        raise QPSolveError(rows, ["not_positive_definite"] * len(rows), "the reduced Hessian is not positive definite")
    if has_eq is None:
        has_eq = torch.zeros(B, dtype=torch.bool, device=g.device)
    free = torch.ones(B, k, dtype=torch.bool, device=g.device) if exclude is None else ~exclude
    act = guess & free
    tol_p = tol * (1.0 + h.abs().amax(1, keepdim=True)) if k else None
    ok = torch.zeros(B, dtype=torch.bool, device=g.device)
    w = lam = nu = None
    for _ in range(int(iterations) + 1):  # the guess, then up to ``iterations`` updates
        w, lam, nu, singular = solve_on_active_set(L, g, G, h, act, F, f, has_eq)
        if k == 0:
            ok = ~singular
            break
        assert tol_p is not None  # k > 0 here
        viol = (w @ G.T - h) > tol_p
        viol &= free & ~act
        neg = act & (lam < 0)
        ok = ~(viol.any(1) | neg.any(1) | singular)
        if bool(ok.all()):
            break
        act = torch.where(ok.unsqueeze(1), act, (act & ~neg) | viol)
    active = act if k else torch.zeros(B, 0, dtype=torch.bool, device=g.device)
    # w, lam, nu are None only for iterations < 0 (no solve), which fails here as before
    w, lam, nu = cast(torch.Tensor, w), cast(torch.Tensor, lam), cast(torch.Tensor, nu)
    return w, lam.clamp(min=0.0), nu, active, ok


def daqp_active_set(
    H: torch.Tensor,
    g: torch.Tensor,
    G: torch.Tensor,
    h: torch.Tensor,
    F: torch.Tensor | None = None,
    f: torch.Tensor | None = None,
    has_eq: torch.Tensor | None = None,
    exclude: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Active sets of min 1/2 w'Hw + g'w s.t. G w <= h [, F w = f] from DAQP, row by row (CPU).

    The compiled cold solve of the structured path's fallback. DAQP (a dual active-set
    solver in C, ``pip install daqp``) was the fastest and most accurate cold solver
    measured on this project's reduced MPC problems (benchmarks/README.md, "Peers and QP
    cores"). Only its active set is used: the caller re-solves each row exactly on it
    (:func:`solve_active_set`) and checks the KKT conditions.

    Parameters
    ----------
    H, g, G, h, F, f, has_eq, exclude
        As in :func:`solve_active_set`.

    Returns
    -------
    (active, ok) or None
        ``active`` (B, k) bool and ``ok`` (B,) bool (rows DAQP solved); ``None`` if
        DAQP is not installed.
    """
    try:  # optional dependency: imported where it is used, so that the package works without it
        import daqp
    except ImportError:
        return None
    B, k = h.shape
    m_f = 0 if F is None else F.shape[0]
    Hn, gn, hn = H.detach().cpu().numpy(), g.detach().cpu().numpy(), h.detach().cpu().numpy()
    Gn = G.detach().cpu().numpy()
    Fn = None if F is None else F.detach().cpu().numpy()
    fn = None if f is None else f.detach().cpu().numpy()
    eqn = np.zeros(B, bool) if has_eq is None else has_eq.cpu().numpy()
    exn = np.zeros((B, k), bool) if exclude is None else exclude.cpu().numpy()
    active = np.zeros((B, k), bool)
    ok = np.zeros(B, bool)
    for b in range(B):
        rows = np.flatnonzero(~exn[b])
        A_, up = Gn[rows], hn[b, rows]
        sense = np.zeros(rows.size, np.int32)
        if eqn[b] and m_f:
            assert Fn is not None  # m_f > 0: F is given
            A_ = np.vstack([A_, Fn])
            up = np.concatenate([up, cast(np.ndarray, fn)[b]])  # f comes with F; a missing f fails here as before
            sense = np.concatenate([sense, np.full(m_f, 5, np.int32)])  # 5: equality
        lo = np.where(sense == 5, up, -np.inf)
        _, _, flag, info = daqp.solve(Hn[b], gn[b], np.ascontiguousarray(A_), up, lo, sense)
        if flag >= 1:
            active[b, rows] = np.asarray(info["lam"])[: rows.size] > 0
            ok[b] = True
    return torch.from_numpy(active).to(h.device), torch.from_numpy(ok).to(h.device)
