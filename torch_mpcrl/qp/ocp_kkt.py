"""The optimum of the stage-wise QP (5) on its active set: polish, and the exact sensitivity.

:func:`active_set` reads the active set of (5c)-(5d) off an interior-point solution of
:func:`torch_mpcrl.qp.solve_ocp`; :func:`polish` solves (5) exactly on it (one Riccati
factorisation); :class:`OCPSensitivity` is the implicit-function derivative of the optimum
(6) on that active set, whose backward pass :func:`kkt_solve` is one more Riccati
factorisation and solve for any number of parameters behind the QP data.
"""

from __future__ import annotations

from typing import Any

import torch

from torch_mpcrl.qp.ocp_interior import _b, _ct, _cx, _rowmax, _stage_blocks
from torch_mpcrl.qp.riccati import OCPQP, OCPSolution, _mv, riccati_factor, riccati_solve

__all__ = ["active_set", "polish", "solve_ocp_active_set", "OCPSensitivity", "kkt_solve"]


def active_set(sol: OCPSolution, qp: OCPQP) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The optimum's active set of (5c)-(5d): (free inputs, soft rows held as equalities, terminal ones).

    An input is free unless fixed (u_lo == u_hi) or at an active bound (multiplier > slack).
    A soft constraint is an equality C x + D u = e (sigma = 0) when both its multiplier and
    that of sigma >= 0 exceed their slacks (0 < lam < psi); with sigma > 0 (lam = psi) or
    inactive it has no curvature and drops out of the KKT system.
    """
    free = (qp.u_lo < qp.u_hi).expand_as(sol.u) & ~(sol.z_hi > sol.t_hi) & ~(sol.z_lo > sol.t_lo)
    eq = (sol.lam > sol.t) & (sol.lam_s > sol.sigma)
    eqN = (sol.lam_N > sol.t_N) & (sol.lam_sN > sol.sigma_N)
    return free.to(sol.u.dtype), eq.to(sol.u.dtype), eqN.to(sol.u.dtype)


@torch.no_grad()
def polish(qp: OCPQP, sol: OCPSolution, max_sweeps: int = 30, max_changes: int = 5) -> OCPSolution:
    """The optimum of (5) on the interior point's active set, solved exactly; kept per row where it is
    consistent (the inactive constraints hold, the multipliers have their signs), else the iterate.

    One Riccati factorisation: inputs at an active bound are set to it and fixed, soft constraints
    with sigma = 0 and 0 < lam < psi are equalities (augmented-Lagrangian sweeps), those with sigma > 0
    add psi'(C x + D u - e) and drop out of the curvature. The interior point stops at a mean
    complementarity of ``tol``; its slacks of active constraints are then ~tol / lam, not zero, and
    the derivatives of :class:`OCPSensitivity` need the optimum itself.

    Where the interior point's active set is not the optimum's (a constraint nearly weakly active
    when it stops: multiplier and slack both ~1e-4), the polished point is inconsistent; such rows
    change their active set as a primal-dual active-set method does (a bound with a negative
    multiplier is released, a violated one activated; a soft equality with lam < 0 drops out, with
    lam > psi takes a slack; a violated inactive one, or one whose slack would be negative, becomes an
    equality) and are polished again, up to ``max_changes`` times.
    """
    solved = torch.tensor([s == "solved" for s in sol.status], device=sol.x.device)
    if not bool(solved.any()) or not _has_inequalities(qp):  # without any, the solve was one exact Newton step
        return sol
    out, _ = _active_set_steps(qp, sol, _sets_of(sol, qp), solved, max_sweeps, max_changes)
    return OCPSolution(*out, sol.status, sol.iterations)  # type: ignore[arg-type, call-arg]


@torch.no_grad()
def solve_ocp_active_set(
    qp: OCPQP, start: OCPSolution | None = None, max_changes: int = 10, min_progress: float = 0.5,
    max_sweeps: int = 30,
) -> OCPSolution:  # fmt: skip
    """Solve the stage-wise QP (5) of every row by primal-dual active-set steps (the steps of :func:`polish`).

    The first active set is ``start``'s (e.g. the last call's solution shifted by one stage) or, without
    one, the empty set: the first step is then the unconstrained optimum, one Riccati factorisation and
    solve, and where no bound or soft constraint is violated there, it is the QP's optimum. Each further
    step changes the active set of the rows whose point violates the KKT conditions (a violated bound
    or soft constraint activated, a multiplier of the wrong sign released) and solves (5) exactly on
    it. The steps stop after ``max_changes`` changes, where the active set stops changing short of the
    optimum (a cycle), or where a step solves fewer than the fraction ``min_progress`` of the rows still
    unsolved (many changes to come: an interior point is faster there). Without soft constraints a step
    is the lean one of :func:`_box_steps`. Status per row: ``"solved"`` where a step's
    point satisfies the KKT conditions (the exact optimum), ``"infeasible"`` (u_lo > u_hi), else
    ``"max_iter"``: the rows to hand to :func:`~torch_mpcrl.qp.solve_ocp`. Fast where few constraints
    are active or the start's active set is nearly the optimum's.
    """
    Bsz, N = qp.x0.shape[0], qp.A.shape[1]
    n, m, n_c, n_cN = qp.x0.shape[1], qp.B.shape[-1], qp.e.shape[-1], qp.e_N.shape[-1]
    like: dict[str, Any] = dict(dtype=qp.x0.dtype, device=qp.x0.device)
    infeasible = (qp.u_lo > qp.u_hi).expand(Bsz, N, m).reshape(Bsz, -1).any(1)
    if start is not None:
        sets = _sets_of(start, qp)
    else:
        no = lambda *s: torch.zeros(Bsz, *s, dtype=torch.bool, device=qp.x0.device)  # noqa: E731
        sets = (no(N, m), no(N, m), no(N, n_c), no(n_cN), no(N, n_c), no(n_cN))
    if n_c == 0 and n_cN == 0:
        out, conv = _box_steps(qp, sets[0], sets[1], ~infeasible, max_changes, min_progress)
    else:
        status = ["infeasible" if bool(i) else "solved" for i in infeasible.tolist()]
        zu, zc, zN = (torch.zeros(Bsz, *s, **like) for s in ((N, m), (N, n_c), (n_cN,)))
        x = qp.x0[:, None].expand(Bsz, N + 1, n) if start is None else torch.cat([qp.x0[:, None], start.x[:, 1:]], 1)
        first = OCPSolution(x, zu, zc, zN, torch.zeros(Bsz, N, n, **like), zu, zu, zc, zc, zN, zN, zu, zu, zc, zN,
                            status, 0)  # fmt: skip
        out, conv = _active_set_steps(qp, first, sets, ~infeasible, max_sweeps, max_changes, min_progress)
    status = ["infeasible" if bool(i) else "solved" if bool(c) else "max_iter"
              for i, c in zip(infeasible.tolist(), conv.tolist(), strict=True)]  # fmt: skip
    return OCPSolution(*out, status, 1)  # type: ignore[arg-type, call-arg]


def _box_steps(
    qp: OCPQP, at_hi: torch.Tensor, at_lo: torch.Tensor, rows: torch.Tensor, max_changes: int, min_progress: float
) -> tuple[list[torch.Tensor], torch.Tensor]:
    """:func:`_active_set_steps` for a QP without soft constraints, each step one Riccati factorisation and
    solve of (5) with the inputs ``at_hi`` / ``at_lo`` (B, N, m) held on their bound and the others free
    (the rows that no step solves keep the last step's point)."""

    def step(sets: tuple[torch.Tensor, ...]) -> tuple[list[torch.Tensor], torch.Tensor, Any]:
        cand, ok, hi, lo = _box_step(qp, *sets)
        return cand, ok, lambda undone: ((hi, lo), True)

    return _change_loop(step, (at_hi, at_lo), rows, max_changes, min_progress, None)


def _change_loop(
    step: Any, sets: tuple[torch.Tensor, ...], rows: torch.Tensor, max_changes: int, min_progress: float,
    out: list[torch.Tensor] | None,
) -> tuple[list[torch.Tensor], torch.Tensor]:  # fmt: skip
    """The primal-dual active-set loop of :func:`_box_steps` and :func:`_active_set_steps`: ``step(sets)``
    gives a step's OCPSolution fields, (B,) ``ok`` (its point is the optimum) and ``advance(undone)`` ->
    (the next sets, whether they changed); each row keeps the fields of the step that solved it (``out``'s,
    or without it the first step's, where none did). Stops where every row of ``rows`` is solved, after
    ``max_changes`` changes, where a step solves fewer than the fraction ``min_progress`` of the rows left,
    or where the sets stop changing. Returns the fields and which rows a step solved."""
    done, conv = ~rows, torch.zeros_like(rows)
    left = int(rows.sum())
    for change in range(1 + max_changes):
        cand, ok, advance = step(sets)
        new = ok & ~done
        out = cand if out is None else [torch.where(_b(new, c), c, o) for c, o in zip(cand, out, strict=True)]
        conv |= new
        done |= ok
        solved_now = int(new.sum())
        left -= solved_now
        if left == 0 or change == max_changes or solved_now < min_progress * (left + solved_now):
            break
        sets, changed = advance(~done)
        if not changed:
            break
    assert out is not None
    return out, conv


def _box_step(
    qp: OCPQP, at_hi: torch.Tensor, at_lo: torch.Tensor
) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor, torch.Tensor]:
    """(5) without soft constraints on the active set ``at_hi`` / ``at_lo``: the OCPSolution fields, (B,)
    ``ok`` (the KKT conditions hold: free inputs within their bounds, multipliers of the held ones >= 0, so it
    is the optimum) and the next active set (violated bounds added, negative multipliers released).

    Linearised at x = (s, 0, ..., 0) and u = the held values (the fixed inputs, u_lo = u_hi, among them),
    so that one Riccati solve with dx_0 = 0 gives the exact optimum on the active set."""
    Bsz, n = qp.x0.shape
    movable = (qp.u_lo < qp.u_hi).expand_as(at_hi)
    at_hi = at_hi & movable & torch.isfinite(qp.u_hi)
    at_lo = at_lo & movable & torch.isfinite(qp.u_lo) & ~at_hi
    free = (movable & ~at_hi & ~at_lo).to(qp.x0.dtype)
    held = torch.where(at_hi, qp.u_hi, torch.where(at_lo | ~movable, qp.u_lo, 0.0))
    q, r, c = qp.q + _mv(qp.S.mT, held), qp.r + _mv(qp.R, held), qp.c + _mv(qp.B, held)
    # x_0 = s: its terms in the first stage's input gradient and model
    r = torch.cat([r[:, :1] + _mv(qp.S[:, :1], qp.x0[:, None]), r[:, 1:].expand(Bsz, -1, -1)], 1)
    c = torch.cat([c[:, :1] + _mv(qp.A[:, :1], qp.x0[:, None]), c[:, 1:].expand(Bsz, -1, -1)], 1)
    factors = riccati_factor(qp.A, qp.B, qp.Q, qp.S, qp.R, qp.QN, free)
    dx, dv, pi = riccati_solve(factors, qp.A, qp.B, q, r * free, qp.qN, c, free)
    x = torch.cat([qp.x0[:, None], dx[:, 1:]], 1)
    u = dv * free + held
    g = _mv(qp.S, x[:, :-1]) + _mv(qp.R, u) + qp.r + _mv(qp.B.mT, pi)  # stationarity in u, less z_hi - z_lo
    z_hi, z_lo = -g * at_hi, g * at_lo
    tol = 1e-9 * (1.0 + u.abs().reshape(Bsz, -1).amax(1) + g.abs().reshape(Bsz, -1).amax(1))[:, None, None]
    over, under = (u > qp.u_hi + tol) & (free > 0), (u < qp.u_lo - tol) & (free > 0)
    wrong_hi, wrong_lo = at_hi & (z_hi < -tol), at_lo & (z_lo < -tol)
    ok = ~(over | under | wrong_hi | wrong_lo).reshape(Bsz, -1).any(1) & torch.isfinite(x).reshape(Bsz, -1).all(1)
    u = torch.minimum(torch.maximum(u, qp.u_lo), qp.u_hi)
    t_hi = torch.where(torch.isfinite(qp.u_hi), qp.u_hi - u, 1.0) * movable
    t_lo = torch.where(torch.isfinite(qp.u_lo), u - qp.u_lo, 1.0) * movable
    e, eN = u.new_zeros(Bsz, u.shape[1], 0), u.new_zeros(Bsz, 0)
    cand = [x, u, e, eN, pi, z_hi.clamp(min=0.0), z_lo.clamp(min=0.0), e, e, eN, eN, t_hi, t_lo, e, eN]
    return cand, ok, (at_hi & ~wrong_hi) | over, (at_lo & ~wrong_lo) | under


def _sets_of(sol: OCPSolution, qp: OCPQP) -> tuple[torch.Tensor, ...]:
    """The active set of ``sol`` as :func:`_polish_on` takes it (:func:`active_set`)."""
    free, eq, eqN = active_set(sol, qp)
    at_hi, at_lo = (sol.z_hi > sol.t_hi) & (free == 0), (sol.z_lo > sol.t_lo) & (free == 0)
    return (
        at_hi, at_lo, eq > 0, eqN > 0, (sol.lam > sol.t) & (eq == 0), (sol.lam_N > sol.t_N) & (eqN == 0),
    )  # fmt: skip


def _active_set_steps(
    qp: OCPQP, sol: OCPSolution, sets: tuple[torch.Tensor, ...], rows: torch.Tensor, max_sweeps: int,
    max_changes: int, min_progress: float = 0.0,
) -> tuple[list[torch.Tensor], torch.Tensor]:  # fmt: skip
    """Exact solves of (5) on ``sets`` and primal-dual active-set changes of the ``rows`` (B,) bool whose
    point is not yet consistent, up to ``max_changes`` times, and only while a step solves at least the
    fraction ``min_progress`` of the rows left: the OCPSolution fields
    (``sol``'s where no step was consistent) and which rows reached a consistent point."""
    blocks = _stage_blocks(qp)

    def step(sets: tuple[torch.Tensor, ...]) -> tuple[list[torch.Tensor], torch.Tensor, Any]:
        cand, ok, raw = _polish_on(qp, sol, sets, max_sweeps, blocks)
        return cand, ok, lambda undone: _next_active_set(qp, sets, raw, undone)

    return _change_loop(step, sets, rows, max_changes, min_progress, list(sol[:-2]))


def _has_inequalities(qp: OCPQP) -> bool:
    """Whether (5) has an inequality: a finite bound on an input that moves, or a soft constraint."""
    moves = qp.u_lo < qp.u_hi
    bounded = moves & (torch.isfinite(qp.u_lo) | torch.isfinite(qp.u_hi))
    return bool(bounded.any()) or qp.e.shape[-1] > 0 or qp.e_N.shape[-1] > 0


def _polish_on(
    qp: OCPQP, sol: OCPSolution, sets: tuple[torch.Tensor, ...], max_sweeps: int, blocks: dict[str, Any]
) -> tuple[list[torch.Tensor], torch.Tensor, tuple[torch.Tensor, ...]]:
    """The exact optimum of (5) on one active set ``sets`` = (at u_hi, at u_lo, soft equalities, terminal
    ones, soft rows with sigma > 0, terminal ones) (:func:`polish`): its OCPSolution fields, whether each
    row is consistent, and what :func:`_next_active_set` reads (multipliers and unclamped residuals)."""
    at_hi, at_lo, eq_b, eqN_b, over, overN = sets
    solved = torch.tensor([s == "solved" for s in sol.status], device=sol.x.device)
    lo, hi = qp.u_lo.expand_as(sol.u), qp.u_hi.expand_as(sol.u)
    free = ((lo < hi) & ~at_hi & ~at_lo).to(sol.u.dtype)
    eq, eqN = eq_b.to(sol.u.dtype), eqN_b.to(sol.u.dtype)
    u = torch.where(at_hi, hi, torch.where(at_lo, lo, sol.u))
    u = torch.where(lo == hi, lo, u)
    x = sol.x
    lin = over * qp.psi
    linN = overN * qp.psi_N
    xk = x[:, :-1]
    n = x.shape[-1]
    z = torch.cat([xk, u], -1)
    g = _mv(blocks["H"], z) + blocks["h"]  # the stage products of (5a)-(5b) as in the interior point
    gx = g[..., :n] + _ct(qp.C, lin)
    gu = g[..., n:] + _ct(qp.D, lin)
    gN = _mv(qp.QN, x[:, -1]) + qp.qN + _ct(qp.C_N, linN)
    dyn = _mv(blocks["AB"], z) + qp.c - x[:, 1:]
    req = -eq * (_cx(qp.C, xk) + _cx(qp.D, u) - qp.e)  # C dx + D du = req on the equalities
    reqN = -eqN * (_cx(qp.C_N, x[:, -1]) - qp.e_N)
    Bsz = x.shape[0]
    scale = 1.0 + max(float(t.abs().max()) for t in (qp.Q, qp.S, qp.R, qp.QN))
    rho = 1e4 * scale
    Qt, St, Rt, QNt = _penalised(qp, rho, eq, eqN, Bsz)
    factors = riccati_factor(qp.A, qp.B, Qt, St, Rt, QNt, free)
    nu, nuN = torch.zeros_like(sol.lam), torch.zeros_like(sol.lam_N)
    for _ in range(max_sweeps if bool(eq.any() or eqN.any()) else 1):
        q = gx + _ct(qp.C, nu - rho * req)
        r = gu + _ct(qp.D, nu - rho * req)
        qN = gN + _ct(qp.C_N, nuN - rho * reqN)
        dx, du, pi = riccati_solve(factors, qp.A, qp.B, q, free * r, qN, dyn, free)
        ceq = eq * (_cx(qp.C, dx[:, :-1]) + _cx(qp.D, du)) - req
        ceqN = eqN * _cx(qp.C_N, dx[:, -1]) - reqN
        nu, nuN = nu + rho * ceq, nuN + rho * ceqN
        if float(_rowmax(torch.cat([ceq.reshape(1, -1), ceqN.reshape(1, -1)], 1).abs())) <= 1e-14 * float(scale):
            break
    x, u = x + dx, u + du * free
    xk = x[:, :-1]
    lam = eq * nu + over * qp.psi
    lamN = eqN * nuN + overN * qp.psi_N
    cz = _cx(qp.C, xk) + _cx(qp.D, u) - qp.e
    czN = _cx(qp.C_N, x[:, -1]) - qp.e_N
    sigma = over * cz.clamp(min=0.0)
    sigmaN = overN * czN.clamp(min=0.0)
    gu = (_mv(blocks["H"], torch.cat([xk, u], -1)) + blocks["h"])[..., n:]
    ru = gu + _mv(blocks["ABt"], pi)[..., n:] + _ct(qp.D, lam)  # + z_hi - z_lo = 0
    z_hi, z_lo = torch.where(at_hi, -ru, 0.0), torch.where(at_lo, ru, 0.0)
    fin_hi, fin_lo = torch.isfinite(hi), torch.isfinite(lo)
    t_hi = torch.where(fin_hi, hi - u, 1.0) * (lo < hi)
    t_lo = torch.where(fin_lo, u - lo, 1.0) * (lo < hi)
    t = sigma - cz
    tN = sigmaN - czN
    tiny = 1e-9 * (1.0 + x.abs().amax((1, 2)))
    rows = lambda c: c.reshape(Bsz, -1).all(1)  # noqa: E731
    ok = solved & rows(torch.isfinite(x)) & rows(torch.isfinite(u))
    ok &= rows(t_hi >= -tiny[:, None, None]) & rows(t_lo >= -tiny[:, None, None])
    ok &= rows(t >= -tiny[:, None, None]) & rows(tN >= -tiny[:, None])
    ok &= rows(z_hi >= -1e-9) & rows(z_lo >= -1e-9)
    ok &= rows((lam >= -1e-9) & (lam <= qp.psi + 1e-9)) & rows((lamN >= -1e-9) & (lamN <= qp.psi_N + 1e-9))
    ok &= rows(~(over & (cz < -tiny[:, None, None]))) & rows(~(overN & (czN < -tiny[:, None])))  # sigma >= 0
    cand = [
        x, u, sigma, sigmaN, pi, z_hi, z_lo, lam, qp.psi - lam, lamN, qp.psi_N - lamN, t_hi.clamp(min=0.0),
        t_lo.clamp(min=0.0), t.clamp(min=0.0), tN.clamp(min=0.0),
    ]  # fmt: skip
    return cand, ok, (z_hi, z_lo, t_hi, t_lo, lam, lamN, cz, czN, tiny)


def _next_active_set(
    qp: OCPQP, sets: tuple[torch.Tensor, ...], raw: tuple[torch.Tensor, ...], rows: torch.Tensor
) -> tuple[tuple[torch.Tensor, ...], bool]:
    """One primal-dual active-set change of the inconsistent ``rows`` (:func:`polish`), and whether any
    entry changed."""
    at_hi, at_lo, eq, eqN, over, overN = sets
    z_hi, z_lo, t_hi, t_lo, lam, lamN, cz, czN, tiny = raw
    t3, t2 = tiny[:, None, None], tiny[:, None]
    inside = (qp.u_lo < qp.u_hi).expand_as(at_hi) & ~at_hi & ~at_lo
    new_hi = (at_hi & ~(z_hi < -1e-9)) | (inside & (t_hi < -t3))
    new_lo = (at_lo & ~(z_lo < -1e-9)) | (inside & (t_lo < -t3))

    def soft(eq: torch.Tensor, over: torch.Tensor, lam: torch.Tensor, cz: torch.Tensor, psi: torch.Tensor, tol):
        up = eq & (lam > psi + 1e-9)  # lam above its penalty: the slack takes the violation
        under = over & (cz < -tol)  # a slack that would be negative: sigma = 0
        new_eq = (eq & ~(lam < -1e-9) & ~up) | (~eq & ~over & (cz > tol)) | under
        return new_eq, (over & ~under) | up

    new_eq, new_over = soft(eq, over, lam, cz, qp.psi, t3)
    new_eqN, new_overN = soft(eqN, overN, lamN, czN, qp.psi_N, t2)
    new = (new_hi, new_lo, new_eq, new_eqN, new_over, new_overN)
    out = tuple(torch.where(_b(rows, n), n, o) for n, o in zip(new, sets, strict=True))
    return out, any(bool((n != o).any()) for n, o in zip(out, sets, strict=True))


def _penalised(
    qp: OCPQP, rho: float, eq: torch.Tensor, eqN: torch.Tensor, Bsz: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Q, S, R, Q_N with the penalty rho C'C (and so on) of the soft equalities ``eq``, ``eqN``, (B, ...)
    (as views of the QP's where there are no soft constraints: their terms are zero)."""
    Qt, St, Rt, QNt = qp.Q, qp.S, qp.R, qp.QN
    if qp.C.shape[-2]:
        Qt = Qt + rho * (qp.C.mT * eq[..., None, :]) @ qp.C
        St = St + rho * (qp.D.mT * eq[..., None, :]) @ qp.C
        Rt = Rt + rho * (qp.D.mT * eq[..., None, :]) @ qp.D
    if qp.C_N.shape[-2]:
        QNt = QNt + rho * (qp.C_N.mT * eqN[..., None, :]) @ qp.C_N
    return tuple(t.expand(Bsz, *t.shape[1:]) for t in (Qt, St, Rt, QNt))  # type: ignore[return-value]


class OCPSensitivity(torch.autograd.Function):
    """(x, u) of the optimum with the implicit-function derivative of the active-set KKT system.

    ``apply(qp, sol, Fx, Fu, Fdyn, Feq, FeqN)`` returns ``(x (B, N, n) of x_1..x_N, u (B, N, m))``,
    equal to ``sol``'s; the residual tensors are the KKT conditions of the optimum as functions
    of the QP data (built with autograd by the caller, their values ~0): stationarity in
    x_1..x_N (B, N, n) and in the free inputs (B, N, m), the model (B, N, n) and the soft
    equalities (B, N, n_c), (B, n_cN). Backward: with K the (symmetric) KKT matrix, the
    gradient of each residual is -K^{-1} [g_x; g_u; 0], one Riccati factorisation and solve
    (the soft equalities by augmented-Lagrangian sweeps with penalty rho on the same factors,
    until they hold to 1e-13).
    """

    @staticmethod
    def forward(ctx: Any, qp: OCPQP, sol: OCPSolution, *residuals: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        ctx.qp, ctx.sol = qp, sol
        return sol.x[:, 1:].clone(), sol.u.clone()

    @staticmethod
    def backward(ctx: Any, gx: torch.Tensor, gu: torch.Tensor) -> tuple[Any, ...]:
        qp, sol = ctx.qp, ctx.sol
        threads = torch.get_num_threads()  # small kernels: one thread (as the MPC's one_thread)
        torch.set_num_threads(1)
        try:
            with torch.no_grad():
                a_x, a_u, pi, nu, nuN = kkt_solve(qp, sol, gx, gu)
        finally:
            torch.set_num_threads(threads)
        return None, None, -a_x, -a_u, -pi, -nu, -nuN


@torch.no_grad()
def kkt_solve(
    qp: OCPQP, sol: OCPSolution, gx: torch.Tensor, gu: torch.Tensor, max_sweeps: int = 30
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Solve K [a; b] = [g_x; g_u; 0] on the optimum's active set: (a_x, a_u, pi, nu, nu_N).

    K is the KKT matrix of (5) (or (7)) on the active set; -a is the adjoint of the optimum's
    inputs (6) and states, used by :class:`OCPSensitivity`.
    """
    Bsz = sol.x.shape[0]
    free, eq, eqN = active_set(sol, qp)
    gx = torch.zeros_like(sol.x[:, 1:]) if gx is None else gx
    gu = torch.zeros_like(sol.u) if gu is None else gu
    H = [qp.Q, qp.S, qp.R, qp.QN]
    scale = 1.0 + max(float(t.detach().abs().max()) for t in H)
    rho = 1e4 * scale
    Qt, St, Rt, QNt = _penalised(qp, rho, eq, eqN, Bsz)
    factors = riccati_factor(qp.A, qp.B, Qt, St, Rt, QNt, free)
    nu, nuN = torch.zeros_like(sol.lam), torch.zeros_like(sol.lam_N)
    q0 = torch.cat([torch.zeros_like(gx[:, :1]), -gx[:, :-1]], 1)
    b = torch.zeros_like(gx)
    for _ in range(max_sweeps if bool(eq.any() or eqN.any()) else 1):
        q = q0 + _ct(qp.C, eq * nu)
        r = -gu + _ct(qp.D, eq * nu)
        qN = -gx[:, -1] + _ct(qp.C_N, eqN * nuN)
        dx, du, pi = riccati_solve(factors, qp.A, qp.B, q, free * r, qN, b, free)
        ceq = eq * (_cx(qp.C, dx[:, :-1]) + _cx(qp.D, du))
        ceqN = eqN * _cx(qp.C_N, dx[:, -1])
        nu, nuN = nu + rho * ceq, nuN + rho * ceqN
        size = 1.0 + dx.abs().amax() + du.abs().amax()
        if float(_rowmax(torch.cat([ceq.reshape(1, -1), ceqN.reshape(1, -1)], 1).abs())) <= 1e-13 * float(size):
            break
    return dx[:, 1:], du * free, pi, nu, nuN
