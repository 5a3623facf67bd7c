"""Sequential quadratic programming for the nonlinear MPC (5), on the stage-wise QP core.

One SQP iteration at the iterate (x, u) with the multipliers (pi, z, lambda) of the last step:

* derivatives, batched over rows and stages by autograd (one forward pass of f, l and the
  nonlinear soft constraints h over the B N stage rows, one batched backward pass for
  A_k = df/dx, B_k = df/du, the cost gradient and dh/dx, dh/du, one batched second backward pass
  for the Hessian of the stage Lagrangian gamma^k l + pi_k' f + lam_k' h, lam_k the multipliers of
  h's rows, or of gamma^k l alone for Gauss-Newton; the terminal gamma^N T + lam_N' h_N alike);
* the QP in (dx, du) as an :class:`~torch_mpcrl.qp.OCPQP`: A_k, B_k, the defects
  c_k = f(x_k, u_k) - x_{k+1}, the cost gradient, the stage Hessian blocks (:func:`convexified`: the exact
  ones where the QP with them is strictly convex on its model, by a Riccati recursion with a Cholesky
  check, :func:`convex_rows`; else, per row, a proximal term on the inputs the active set holds on a
  bound, then IPOPT-style delta I, and only then the projection on the positive-definite cone, acados'
  "PROJECT"), the input bounds shifted by u and the soft constraints (5c) linearised at the iterate, per
  row and stage: g(x_k, u_k) + C_k dx_k + D_k du_k <= sigma_k with g = [C x + D u - e; h(x, u)],
  C_k = dg/dx, D_k = dg/du (constant where there is no h); so that near a solution whose reduced Hessian
  is positive definite on its active face the SQP keeps the exact Hessian there and converges
  quadratically; solved on the iterate's active set by one Riccati factorisation and solve where that
  satisfies the QP's KKT conditions (its optimum, then), else by :func:`~torch_mpcrl.qp.solve_ocp` (always
  with soft constraints); the QP's multipliers are the new multipliers;
* a non-monotone Armijo backtracking line search (:func:`line_search`) on the l1 merit
  ``J(x, u) + mu |f(x, u) - x+|_1`` (J with the optimal slacks sigma = max(0, g(x, u)), so that
  J has the soft constraints' exact l1 penalty psi' max(0, g): the slack formulation is always
  feasible, and the dynamics are the only constraints the merit weighs by mu),
  mu = max(mu, 2 |pi|_inf) per row, the decrease measured from the largest merit of the last
  ``NONMONOTONE_MEMORY`` (4) iterates; its directional derivative is the QP model's,
  grad J' d + psi'(sigma_QP - sigma) - mu |f - x+|_1.

Convergence: the KKT residual of the NLP (stationarity of its Lagrangian, defects, the
complementarity of bounds and soft constraints at the iterate's g(x, u), psi - lambda - lambda_sigma)
below ``tol`` (scaled).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch

from torch_mpcrl.qp import (
    OCPQP,
    OCPSolution,
    polish,
    riccati_factor,
    solve_ocp,
    solve_ocp_active_set,
    solve_ocp_with_retries,
)

PDAS_STEPS = 8  # primal-dual active-set steps of a step QP before the interior point takes its rows
WARM_IPM_ITERATIONS = 20  # interior-point iterations from the last QP's multipliers before a cold retry
FACE_WEIGHT = 1e3  # times 1 + max |H|: the curvature added to the inputs the active set holds on a bound (convexified)
NONMONOTONE_MEMORY = 4  # the line search compares with the largest merit of the last 4 iterates (line_search)

__all__ = [
    "Stages",
    "Iterate",
    "Derivatives",
    "derivatives",
    "hessians",
    "convex_rows",
    "convexified",
    "qp_at",
    "sqp",
    "shifted",
    "cold_start",
    "rollout_start",
    "slacks",
    "stage_constraints",
    "terminal_constraints",
]


class Stages(NamedTuple):
    """The data of (5) that the SQP needs, for a batch of B rows."""

    f: Any  #: f(x (R, n), u (R, m), theta (R, p)) -> (R, n)
    cost: Any  #: l(x, u, theta) -> (R,)
    T: Any  #: T(x (B, n), theta (B, p)) -> (B,)
    theta: torch.Tensor  #: (B, p), detached
    discount: torch.Tensor  #: (N + 1,) gamma^k
    u_lo: torch.Tensor  #: (B, N, m); u_lo == u_hi fixes an input (u_0 = a of (7))
    u_hi: torch.Tensor  #: (B, N, m)
    C: torch.Tensor  #: (n_l, n), the linear soft constraints C x + D u - e <= sigma (the first n_l rows)
    D: torch.Tensor  #: (n_l, m)
    e: torch.Tensor  #: (n_l,)
    psi: torch.Tensor  #: (n_c,), n_c = n_l + n_h: the penalties of the linear rows, then of h's
    C_N: torch.Tensor  #: (n_lN, n)
    e_N: torch.Tensor  #: (n_lN,)
    psi_N: torch.Tensor  #: (n_cN,), n_cN = n_lN + n_hN
    h: Any = None  #: h(x (R, n), u (R, m), theta (R, p)) -> (R, n_h) <= sigma, or None
    hN: Any = None  #: h_N(x (B, n), theta (B, p)) -> (B, n_hN) <= sigma_N, or None


class Iterate(NamedTuple):
    """Primal and dual iterate of the SQP (detached)."""

    x: torch.Tensor  #: (B, N+1, n), x_0 = s
    u: torch.Tensor  #: (B, N, m)
    pi: torch.Tensor  #: (B, N, n), multipliers of f(x_k, u_k) - x_{k+1} = 0
    z_hi: torch.Tensor  #: (B, N, m)
    z_lo: torch.Tensor  #: (B, N, m)
    lam: torch.Tensor  #: (B, N, n_c)
    lam_s: torch.Tensor  #: (B, N, n_c)
    lam_N: torch.Tensor  #: (B, n_cN)
    lam_sN: torch.Tensor  #: (B, n_cN)


class Derivatives(NamedTuple):
    """f, the costs and their derivatives at an iterate (detached)."""

    fx: torch.Tensor  #: (B, N, n)
    A: torch.Tensor  #: (B, N, n, n)
    B: torch.Tensor  #: (B, N, n, m)
    cost: torch.Tensor  #: (B, N) gamma^k l
    gx: torch.Tensor  #: (B, N, n)
    gu: torch.Tensor  #: (B, N, m)
    H: torch.Tensor | None  #: (B, N, n+m, n+m), the Hessian asked for (exact or Gauss-Newton); see hessians
    cost_N: torch.Tensor  #: (B,) gamma^N T
    gN: torch.Tensor  #: (B, n)
    HN: torch.Tensor | None  #: (B, n, n)
    con: torch.Tensor  #: (B, N, n_c), g_k = [C x_k + D u_k - e; h(x_k, u_k)] of (5c)
    C: torch.Tensor  #: (n_c, n) constant (no h) or (B, N, n_c, n), dg_k/dx
    D: torch.Tensor  #: (n_c, m) or (B, N, n_c, m), dg_k/du
    con_N: torch.Tensor  #: (B, n_cN), g_N = [C_N x_N - e_N; h_N(x_N)]
    C_N: torch.Tensor  #: (n_cN, n) or (B, n_cN, n)
    later: Any = None  #: computes (H, HN) from the kept graph where they are not formed yet


def hessians(d: Derivatives) -> Derivatives:
    """``d`` with its Hessians formed (the second backward pass, on the graph :func:`derivatives` kept: a
    convergence test or a value needs none)."""
    if d.H is not None:
        return d
    H, HN = d.later()
    return d._replace(H=H, HN=HN, later=None)


def _batched_grad(out: torch.Tensor, wrt: torch.Tensor, basis: torch.Tensor, create_graph: bool) -> torch.Tensor:
    """Vector-Jacobian products of ``out`` with every cotangent of ``basis`` (k, *out.shape): (k, *wrt.shape).

    One batched backward pass (``is_grads_batched``); a loop over the basis where the function is not
    vmap-compatible; zeros where ``out`` does not depend on ``wrt``."""
    if not out.requires_grad:
        return wrt.new_zeros(basis.shape[0], *wrt.shape)
    try:
        (g,) = torch.autograd.grad(
            out, wrt, basis, retain_graph=True, create_graph=create_graph, is_grads_batched=True, allow_unused=True
        )
    except RuntimeError:
        parts = [
            torch.autograd.grad(out, wrt, b, retain_graph=True, create_graph=create_graph, allow_unused=True)[0]
            for b in basis
        ]
        g = None if parts[0] is None else torch.stack([torch.zeros_like(wrt) if p is None else p for p in parts])
    return wrt.new_zeros(basis.shape[0], *wrt.shape) if g is None else g


def stage_constraints(st: Stages, x: torch.Tensor, u: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """g_k = [C x_k + D u_k - e; h_theta(x_k, u_k)] <= sigma_k of (5c), (B, N, n_c), for x (B, N, n) the
    stages' states, u (B, N, m), theta (B, p) (differentiable in all three)."""
    g = x @ st.C.mT + u @ st.D.mT - st.e
    if st.h is None:
        return g
    Bsz, N, m = u.shape
    th = theta[:, None].expand(Bsz, N, -1).reshape(Bsz * N, -1)
    return torch.cat([g, st.h(x.reshape(Bsz * N, -1), u.reshape(Bsz * N, m), th).reshape(Bsz, N, -1)], -1)


def terminal_constraints(st: Stages, xN: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """g_N = [C_N x_N - e_N; h_N,theta(x_N)] <= sigma_N of (5c), (B, n_cN)."""
    g = xN @ st.C_N.mT - st.e_N
    return g if st.hN is None else torch.cat([g, st.hN(xN, theta)], -1)


def derivatives(
    st: Stages, x: torch.Tensor, u: torch.Tensor, pi: torch.Tensor, exact: bool, lam: torch.Tensor | None = None,
    lam_N: torch.Tensor | None = None,
) -> Derivatives:  # fmt: skip
    """f, A_k, B_k, gamma^k l and its gradient, T's gradient, the soft constraints g of (5c) and their
    Jacobians, all rows and stages in one batched pass; the stage Hessian (of the Lagrangian
    gamma^k l + pi_k' f + lam_k' h if ``exact``, lam the multipliers of (5c), else of gamma^k l) and the
    terminal one (of gamma^N T + lam_N' h_N, or T) when asked for (:func:`hessians`)."""
    Bsz, N, m = u.shape
    n = x.shape[2]
    R = Bsz * N
    th = st.theta[:, None].expand(Bsz, N, -1).reshape(R, -1)
    w = st.discount[:N].repeat(Bsz)
    like = x
    n_l, n_lN = st.C.shape[0], st.C_N.shape[0]
    with torch.enable_grad():
        z = torch.cat([x[:, :N].reshape(R, n), u.reshape(R, m)], 1).requires_grad_(True)
        y = st.f(z[:, :n], z[:, n:], th)
        c = w * st.cost(z[:, :n], z[:, n:], th)
        hv = None if st.h is None else st.h(z[:, :n], z[:, n:], th)
        n_h = 0 if hv is None else hv.shape[1]
        k = n + 1 + n_h
        eye = torch.eye(k, dtype=like.dtype, device=like.device)
        outs = [y, c] + ([] if hv is None else [hv])
        bases = [eye[:, None, :n].expand(k, R, n), eye[:, None, n].expand(k, R)]
        bases.append(eye[:, None, n + 1 :].expand(k, R, n_h))
        try:  # the Jacobians; the graph is kept for the Hessians' pass (later)
            (g,) = torch.autograd.grad(outs, z, bases[: len(outs)], retain_graph=True, is_grads_batched=True)
        except RuntimeError:  # not vmap-compatible, or c independent of z: one pass per row of the basis
            pairs = list(zip(outs, bases, strict=False))
            g = torch.stack([torch.stack([_batched_grad(o, z, b[i : i + 1], False)[0] for o, b in pairs]).sum(0)
                             for i in range(k)])  # fmt: skip
        J, gc, Jh = g[:n].permute(1, 0, 2), g[n], g[n + 1 :].permute(1, 0, 2)
        xN = x[:, N].detach().clone().requires_grad_(True)
        cN = st.discount[N] * st.T(xN, st.theta)
        (gN,) = torch.autograd.grad(cN.sum(), xN, create_graph=True, allow_unused=True)
        gN = torch.zeros_like(xN) if gN is None else gN
        gNL, con_N, C_N = gN, (x[:, N] @ st.C_N.mT - st.e_N).detach(), st.C_N
        if st.hN is not None:
            hNv = st.hN(xN, st.theta)
            n_hN = hNv.shape[1]
            basis = torch.eye(n_hN, dtype=like.dtype, device=like.device)[:, None].expand(n_hN, Bsz, n_hN)
            JhN = _batched_grad(hNv, xN, basis, True).permute(1, 0, 2)
            if exact and lam_N is not None:
                gNL = gN + (lam_N[:, n_lN:, None] * JhN).sum(1)
            con_N = torch.cat([con_N, hNv.detach()], -1)
            C_N = torch.cat([st.C_N.expand(Bsz, n_lN, n), JhN.detach()], -2)

    def later() -> tuple[torch.Tensor, torch.Tensor]:  # the Hessians, on the graph kept above
        # the stage Lagrangian's gradient by one backward pass with its graph, then its Jacobian (n + m passes,
        # batched): cheaper than differentiating the batched Jacobians of the first pass again
        with torch.enable_grad():
            lagr = c.sum()
            if exact:
                lagr = lagr + (pi.reshape(R, n) * y).sum()
                if hv is not None and lam is not None:
                    lagr = lagr + (lam[..., n_l:].reshape(R, n_h) * hv).sum()
            (gL,) = torch.autograd.grad(lagr, z, retain_graph=True, create_graph=True, allow_unused=True)
        gL = torch.zeros_like(z) if gL is None else gL
        basis_z = torch.eye(n + m, dtype=like.dtype, device=like.device)[:, None].expand(n + m, R, n + m)
        H = _batched_grad(gL, z, basis_z, False).permute(1, 0, 2).detach().reshape(Bsz, N, n + m, n + m)
        basis_n = torch.eye(n, dtype=like.dtype, device=like.device)[:, None].expand(n, Bsz, n)
        HN = _batched_grad(gNL, xN, basis_n, False).permute(1, 0, 2).detach()
        return 0.5 * (H + H.mT), 0.5 * (HN + HN.mT)

    J = J.detach().reshape(Bsz, N, n, n + m)
    gc = gc.detach().reshape(Bsz, N, n + m)
    con, C, D = x[:, :N] @ st.C.mT + u @ st.D.mT - st.e, st.C, st.D
    if hv is not None:  # the linear rows' constant matrices, then h's Jacobians, per row and stage
        Jh = Jh.detach().reshape(Bsz, N, n_h, n + m)
        con = torch.cat([con, hv.detach().reshape(Bsz, N, n_h)], -1)
        C = torch.cat([st.C.expand(Bsz, N, n_l, n), Jh[..., :n]], -2)
        D = torch.cat([st.D.expand(Bsz, N, n_l, m), Jh[..., n:]], -2)
    return Derivatives(
        y.detach().reshape(Bsz, N, n), J[..., :n], J[..., n:], c.detach().reshape(Bsz, N), gc[..., :n], gc[..., n:],
        None, cN.detach(), gN.detach(), None, con, C, D, con_N, C_N, later,
    )  # fmt: skip


def project(H: torch.Tensor, floor: float) -> torch.Tensor:
    """H (..., k, k) with the eigenvalues below ``floor (1 + max |eig|)`` raised to it, where there are such
    (the positive-definite ones are left untouched, bit for bit)."""
    evals, evecs = torch.linalg.eigh(H)
    delta = floor * (1.0 + evals.abs().amax(-1, keepdim=True))
    bad = (evals < delta).any(-1)
    if not bool(bad.any()):
        return H
    fixed = (evecs * torch.maximum(evals, delta)[..., None, :]) @ evecs.mT
    return torch.where(bad[..., None, None], 0.5 * (fixed + fixed.mT), H)


def slacks(st: Stages, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The optimal slacks sigma = max(0, g(x, u)) of (5c)-(5d) at (x, u): (B, N, n_c), (B, n_cN)."""
    g = stage_constraints(st, x[:, :-1], u, st.theta)
    gN = terminal_constraints(st, x[:, -1], st.theta)
    return g.clamp(min=0.0), gN.clamp(min=0.0)


def convex_rows(d: Derivatives, free: torch.Tensor) -> torch.Tensor:
    """(B,) True where the QP with the exact Hessian is strictly convex on its model (every reduced input
    Hessian R_k + B_k'P_{k+1}B_k of the Riccati recursion positive definite on the free inputs, P_N = H_N:
    no stage of :func:`~torch_mpcrl.qp.riccati_factor` needed its regularisation)."""
    n = d.gx.shape[2]
    assert d.H is not None and d.HN is not None  # hessians(d)
    H = d.H
    factors = riccati_factor(d.A, d.B, H[..., :n, :n], H[..., n:, :n], H[..., n:, n:], d.HN, free)
    assert factors.regularised is not None
    return ~factors.regularised


def qp_at(st: Stages, it: Iterate, d: Derivatives, convexify: bool) -> OCPQP:
    """The QP of one SQP step in (dx, du) (module docstring). With ``convexify``, the rows whose QP is not
    strictly convex with the exact Hessian get the Hessian blocks of :func:`convexified`."""
    n = it.x.shape[2]
    d = hessians(d)
    H, HN = convexified(st, it, d) if convexify else (d.H, d.HN)
    assert H is not None and HN is not None
    return OCPQP(
        d.A, d.B, d.fx - it.x[:, 1:], H[..., :n, :n], H[..., n:, :n], H[..., n:, n:], d.gx, d.gu, HN, d.gN,
        torch.zeros_like(it.x[:, 0]), st.u_lo - it.u, st.u_hi - it.u, d.C, d.D, -d.con, st.psi, d.C_N, -d.con_N,
        st.psi_N,
    )  # fmt: skip


def convexified(st: Stages, it: Iterate, d: Derivatives) -> tuple[torch.Tensor, torch.Tensor]:
    """The stage and terminal Hessian blocks (H (B, N, n+m, n+m), H_N (B, n, n)) of the step QP: the exact ones
    where the QP with them is strictly convex on its model (H_N >= 0 and :func:`convex_rows`), else per row
    the first of these that makes it so:

    1. ``FACE_WEIGHT`` (1 + max |H|) added to the diagonal entries of the inputs that the iterate's active set
       holds on a bound (on it, with a positive multiplier). Where they stay there, du = 0 on them and the
       QP's solution is that of the exact Hessian; so near a solution whose reduced Hessian is positive
       definite on its active face, though not on all inputs, the SQP converges quadratically.
    2. Also delta I added to every block, delta = 1e-4 (1 + max |H|) times 8^j, j < 12, the smallest that
       makes it convex (the inertia correction of IPOPT, here tested by the Riccati recursion).
    3. The blocks projected on the positive-definite cone (:func:`project`), the terminal block on >= 0.

    On the nonlinear cart pendulum with learned physics, from a state where the pole cannot be caught (22 of
    30 inputs on a bound at the solution), projection alone took 152 SQP iterations from the model's
    rollout; 1 and 2 with the non-monotone line search take 26 (IPOPT 34)."""
    assert d.H is not None and d.HN is not None
    H, HN = d.H, d.HN
    n, k = HN.shape[-1], H.shape[-1]
    # rows whose blocks are not finite (an iterate far out) are left as they are: their QP reports them
    finite = torch.isfinite(H).flatten(1).all(1) & torch.isfinite(HN).flatten(1).all(1)
    psd_N = _psd(HN)
    conv = ~finite | ((torch.linalg.cholesky_ex(H)[1] == 0).all(1) & psd_N)
    if bool(conv.all()):
        return H, HN
    free = (st.u_lo < st.u_hi).to(H.dtype)
    conv = conv | (convex_rows(d, free) & psd_N)
    if bool(conv.all()):
        return H, HN
    rows = torch.nonzero(~conv).flatten()
    Hr, HNr, fr = H[rows], HN[rows], free[rows]
    sub = d._replace(A=d.A[rows], B=d.B[rows])
    on = ((it.z_hi > 0) & (it.u >= st.u_hi)) | ((it.z_lo > 0) & (it.u <= st.u_lo))
    scale = 1.0 + torch.maximum(Hr.abs().amax((1, 2, 3)), HNr.abs().amax((1, 2)))
    Hs = Hr.clone()
    idx = torch.arange(n, k, device=H.device)
    Hs[..., idx, idx] += FACE_WEIGHT * scale[:, None, None] * (on[rows] & (fr > 0)).to(H.dtype)
    eye, eyeN = torch.eye(k, dtype=H.dtype, device=H.device), torch.eye(n, dtype=H.dtype, device=H.device)
    fixed = torch.zeros_like(scale, dtype=torch.bool)
    outH, outHN = Hs, HNr
    for j in range(13):  # j = 0: the face term alone; then delta = 1e-4 (1 + max |H|) 8^(j - 1)
        delta = 1e-4 * scale * 8.0 ** (j - 1) if j else torch.zeros_like(scale)
        Ht, HNt = Hs + delta[:, None, None, None] * eye, HNr + delta[:, None, None] * eyeN
        ok = ~fixed & convex_rows(sub._replace(H=Ht, HN=HNt), fr) & _psd(HNt)
        outH, outHN = torch.where(ok[:, None, None, None], Ht, outH), torch.where(ok[:, None, None], HNt, outHN)
        fixed = fixed | ok
        if bool(fixed.all()):
            break
    if not bool(fixed.all()):
        keep = fixed[:, None, None]
        outH = torch.where(keep[..., None], outH, project(Hr, 1e-8))
        outHN = torch.where(keep, outHN, project(HNr, 0.0))
    return H.index_copy(0, rows, outH), HN.index_copy(0, rows, outHN)


def _psd(M: torch.Tensor) -> torch.Tensor:
    """(B,) True where the symmetric M (B, n, n) is finite and positive semidefinite (torch's eigh raises on a
    row that is not finite: those rows are False instead)."""
    ok = torch.isfinite(M).flatten(1).all(1)
    eye = torch.eye(M.shape[-1], dtype=M.dtype, device=M.device)
    return ok & (torch.linalg.eigvalsh(torch.where(ok[:, None, None], M, eye))[:, 0] >= 0)


def _ct(C: torch.Tensor, lam: torch.Tensor) -> torch.Tensor:
    """C' lam per row (and stage): C constant (r, c) or per row (and stage) (B, [N,] r, c), lam (B, [N,] r)."""
    return lam @ C if C.dim() == 2 else (C.mT @ lam.unsqueeze(-1)).squeeze(-1)


def kkt_residual(st: Stages, it: Iterate, d: Derivatives, comp_scale: float = 1.0) -> torch.Tensor:
    """Scaled KKT residual of the NLP (5) per row (B,): stationarity, defects, complementarity and dual slack
    (those two times ``comp_scale``: the QP core's interior point leaves them at its own tolerance)."""
    Bsz, N, m = it.u.shape
    mv = lambda M, v: (M @ v[..., None])[..., 0]  # noqa: E731
    rx = d.gx + mv(d.A.mT, it.pi) + _ct(d.C, it.lam)
    rx = torch.cat([rx[:, 1:] - it.pi[:, :-1], (d.gN - it.pi[:, -1] + _ct(d.C_N, it.lam_N))[:, None]], 1)
    free = (st.u_lo < st.u_hi).to(it.u.dtype)
    ru = free * (d.gu + mv(d.B.mT, it.pi) + _ct(d.D, it.lam) + it.z_hi - it.z_lo)
    scale_d = 1.0 + torch.cat([d.gx.reshape(Bsz, -1), d.gu.reshape(Bsz, -1), d.gN], 1).abs().amax(1)
    stat = torch.cat([rx.reshape(Bsz, -1), ru.reshape(Bsz, -1)], 1).abs().amax(1) / scale_d
    defect = (d.fx - it.x[:, 1:]).reshape(Bsz, -1).abs().amax(1) / (1.0 + it.x.reshape(Bsz, -1).abs().amax(1))
    sig, sigN = d.con.clamp(min=0.0), d.con_N.clamp(min=0.0)
    t, tN = sig - d.con, sigN - d.con_N
    hi = torch.where(torch.isfinite(st.u_hi), st.u_hi - it.u, 0.0)
    lo = torch.where(torch.isfinite(st.u_lo), it.u - st.u_lo, 0.0)
    comp = [it.z_hi * hi, it.z_lo * lo, it.lam * t, it.lam_s * sig, it.lam_N * tN, it.lam_sN * sigN]
    comp += [st.psi - it.lam - it.lam_s, st.psi_N - it.lam_N - it.lam_sN]
    comp_max = torch.cat([c.reshape(Bsz, -1).abs() for c in comp] + [it.u.new_zeros(Bsz, 1)], 1).amax(1)
    return torch.maximum(torch.maximum(stat, defect), comp_max * comp_scale)


def merit(
    st: Stages, x: torch.Tensor, u: torch.Tensor, mu: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(l1 merit, objective J with the optimal slacks, |defects|_1) per row at (x, u)."""
    Bsz, N, m = u.shape
    n = x.shape[2]
    R = Bsz * N
    th = st.theta[:, None].expand(Bsz, N, -1).reshape(R, -1)
    xk, uk = x[:, :N].reshape(R, n), u.reshape(R, m)
    cost = (st.discount[:N] * st.cost(xk, uk, th).reshape(Bsz, N)).sum(1) + st.discount[N] * st.T(x[:, N], st.theta)
    sig, sigN = slacks(st, x, u)
    cost = cost + (sig * st.psi).sum((1, 2)) + (sigN * st.psi_N).sum(1)
    viol = (st.f(xk, uk, th).reshape(Bsz, N, n) - x[:, 1:]).abs().sum((1, 2))
    return cost + mu * viol, cost, viol


def _merit_of(st: Stages, it: Iterate, d: Derivatives, mu: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """:func:`merit` at the iterate from its derivatives (the same terms, evaluated there already: equal to
    the bit)."""
    cost = d.cost.sum(1) + d.cost_N
    cost = cost + (d.con.clamp(min=0.0) * st.psi).sum((1, 2)) + (d.con_N.clamp(min=0.0) * st.psi_N).sum(1)
    viol = (d.fx - it.x[:, 1:]).abs().sum((1, 2))
    return cost + mu * viol, cost, viol


def _step(it: Iterate, sol: OCPSolution, alpha: torch.Tensor) -> Iterate:
    """The iterate moved by alpha (B,) towards the QP's solution (primal step and multipliers); the rows with
    alpha = 0 (done, or their QP failed: its solution may be NaN) keep theirs exactly."""
    a = lambda t: alpha.reshape(-1, *([1] * (t.dim() - 1)))  # noqa: E731
    qp_mult = (sol.pi, sol.z_hi, sol.z_lo, sol.lam, sol.lam_s, sol.lam_N, sol.lam_sN)
    mult = [old + a(old) * (new - old) for old, new in zip(it[2:], qp_mult, strict=True)]
    moved = Iterate(it.x + a(it.x) * sol.x, it.u + a(it.u) * sol.u, *mult)
    return Iterate(*(torch.where(a(old) > 0, new, old) for old, new in zip(it, moved, strict=True)))


def _snap(st: Stages, it: Iterate) -> Iterate:
    """Inputs within 1e-9 (1 + |bound|) of a bound whose multiplier is positive put on it (the interior point
    leaves them a slack of its tolerance), so that the next QP can hold them there."""
    near = lambda b, z: (z > 0) & ((it.u - b).abs() <= 1e-9 * (1.0 + b.abs())) & torch.isfinite(b)  # noqa: E731
    u = torch.where(near(st.u_hi, it.z_hi), st.u_hi, torch.where(near(st.u_lo, it.z_lo), st.u_lo, it.u))
    return it._replace(u=u)


def line_search(
    st: Stages, it: Iterate, d: Derivatives, sol: OCPSolution, mu: torch.Tensor, active: torch.Tensor,
    history: list[tuple[torch.Tensor, torch.Tensor]] | None = None,
) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:  # fmt: skip
    """Non-monotone Armijo backtracking (factor 1/2, eta = 1e-4, at most 30 halvings) on the l1 merit: alpha (B,), 0
    for the rows not ``active``, and the iterate's (J, |defects|_1) for the next call's ``history``. The sufficient
    decrease is measured from the largest merit, at the current mu, of the iterate and the earlier ones in
    ``history`` ((J, |defects|_1) per row of the last iterates; Grippo, Lampariello and Lucidi's non-monotone rule:
    without it the l1 merit cut the steps of a nonlinear model's SQP to 1/8 for dozens of iterations, the Maratos
    effect). A row whose directional derivative is not below roundoff takes the full step, and a trial point whose
    merit is within roundoff (1e-13 (1 + |phi|)) of the sufficient decrease is accepted (near the optimum the
    estimated derivative, psi'(sigma_QP - sigma) with the QP's slacks at its tolerance, can be of that size with the
    merit flat)."""
    dx, du = sol.x, sol.u
    sig, sigN = d.con.clamp(min=0.0), d.con_N.clamp(min=0.0)
    D = (d.gx * dx[:, :-1]).sum((1, 2)) + (d.gu * du).sum((1, 2)) + (d.gN * dx[:, -1]).sum(1)
    D = D + ((sol.sigma - sig) * st.psi).sum((1, 2)) + ((sol.sigma_N - sigN) * st.psi_N).sum(1)
    phi0, cost0, viol0 = _merit_of(st, it, d, mu)
    ref = phi0
    for cost, viol in history or []:
        ref = torch.maximum(ref, cost + mu * viol)
    D = D - mu * viol0
    noise = 1e-13 * (1.0 + phi0.abs())  # the merit's roundoff (its sum of many terms, psi' max(0, h) among them)
    flat = D.abs() <= noise
    alpha = torch.where(active, 1.0, 0.0).to(phi0.dtype)
    todo = active & ~flat
    for _ in range(30):
        if not bool(todo.any()):
            break
        a = alpha.reshape(-1, 1, 1)
        phi, _, _ = merit(st, it.x + a * dx, it.u + a * du, mu)
        ok = phi <= ref + 1e-4 * alpha * D + noise  # decrease, or no change beyond roundoff
        todo = todo & ~ok
        alpha = torch.where(todo, 0.5 * alpha, alpha)
    return alpha, (cost0, viol0)


def solve_step_qp(qp: OCPQP, it: Iterate, qp_tol: float, qp_max_iter: int) -> tuple[OCPSolution, int]:
    """The SQP step's QP: from the active set of the iterate (inputs on a bound with a positive multiplier)
    by up to ``PDAS_STEPS`` (8) primal-dual active-set steps (:func:`~torch_mpcrl.qp.solve_ocp_active_set`)
    where they reach its optimum, else by the interior point (:func:`~torch_mpcrl.qp.solve_ocp`) for the
    rows where they do not (and always with soft constraints). Returns the solution and the number of
    rows the interior point solved."""
    if qp.e.shape[-1] or qp.e_N.shape[-1]:
        return _interior_point_from(qp, it, qp_tol, qp_max_iter), qp.x0.shape[0]
    zero = torch.zeros_like(it.u)
    e, eN = it.lam, it.lam_N  # no soft constraints: (B, N, 0), (B, 0)
    guess = OCPSolution(it.x, it.u, e, eN, it.pi, it.z_hi * (qp.u_hi == 0), it.z_lo * (qp.u_lo == 0), e, e, eN, eN,
                        zero, zero, e, eN, [], 0)  # fmt: skip
    sol = solve_ocp_active_set(qp, guess, PDAS_STEPS - 1, min_progress=0.0)
    rest = torch.tensor([s == "max_iter" for s in sol.status], device=qp.x0.device)
    if not bool(rest.any()):
        return sol, 0
    return _splice(qp, sol, rest, qp_tol, qp_max_iter), int(rest.sum())


def _interior_point_from(qp: OCPQP, it: Iterate, qp_tol: float, qp_max_iter: int) -> OCPSolution:
    """The step's QP by the interior point started at the zero step with the iterate's multipliers (the
    last QP's: the active set changes little between SQP steps), rows that do not converge in
    ``WARM_IPM_ITERATIONS`` again from Mehrotra's cold start; an iterate without multipliers (a cold
    start's) starts cold (from there the warm start took 66 iterations against Mehrotra's 8)."""
    if not any(bool(t.any()) for t in (it.lam, it.lam_s, it.lam_N, it.lam_sN, it.z_hi, it.z_lo)):
        return solve_ocp(qp, qp_tol, qp_max_iter)
    zx, zu, zs, zN = (torch.zeros_like(t) for t in (it.x, it.u, it.lam, it.lam_N))
    start = OCPSolution(zx, zu, zs, zN, it.pi, it.z_hi, it.z_lo, it.lam, it.lam_s, it.lam_N, it.lam_sN, zu, zu, zs,
                        zN, [], 0)  # fmt: skip
    # polished (exact on its active set): unpolished, the warm-started steps stalled the SQP at a KKT residual
    # of 1e-8 in tests/test_nonlinear.py's Gauss-Newton case (cold: 7e-11; warm and polished: 6e-16)
    sol = polish(qp, solve_ocp(qp, qp_tol, min(qp_max_iter, WARM_IPM_ITERATIONS), start=start))
    again = torch.tensor([s == "max_iter" for s in sol.status], device=qp.x0.device)
    return _splice(qp, sol, again, qp_tol, qp_max_iter) if bool(again.any()) else sol


def _splice(qp: OCPQP, sol: OCPSolution, rows: torch.Tensor, qp_tol: float, qp_max_iter: int) -> OCPSolution:
    """``sol`` with its ``rows`` (B,) bool solved again by the interior point from its cold start, with its
    retries (:func:`~torch_mpcrl.qp.solve_ocp_with_retries`)."""
    idx = torch.nonzero(rows).flatten()
    return sol.with_rows(idx, solve_ocp_with_retries(qp.rows(idx), qp_tol, qp_max_iter)[0])


def sqp(
    st: Stages, it: Iterate, exact: bool, tol: float, max_iter: int, qp_tol: float, qp_max_iter: int,
    rti: bool = False,
) -> tuple[Iterate, Derivatives, list[str], int]:  # fmt: skip
    """Run the SQP from ``it``: (iterate, derivatives at it, status per row, iterations).

    Status: ``"solved"`` (KKT residual <= tol), ``"max_iter"``, ``"qp_<status>"`` (a QP subproblem not
    solved: its status from :func:`~torch_mpcrl.qp.solve_ocp`) or ``"non_finite"``. With ``rti`` one SQP
    step is taken (no convergence asked: status ``"solved"`` unless its QP failed).
    """
    Bsz = it.x.shape[0]
    status = ["max_iter"] * Bsz
    done = torch.zeros(Bsz, dtype=torch.bool, device=it.x.device)
    mu = it.x.new_zeros(Bsz)
    d = derivatives(st, it.x, it.u, it.pi, exact, it.lam, it.lam_N)
    history: list[tuple[torch.Tensor, torch.Tensor]] = []  # (J, |defects|_1) of the last iterates (line_search)
    k = 0
    while True:
        res = kkt_residual(st, it, d, min(1.0, 0.01 * tol / qp_tol))
        bad = ~torch.isfinite(res)
        conv = (res <= tol) & ~done
        for i in torch.nonzero(conv | (bad & ~done)).flatten().tolist():
            status[i] = "non_finite" if bool(bad[i]) else "solved"
        done = done | conv | bad
        if bool(done.all()) or k >= max_iter or (rti and k == 1):
            break
        k += 1
        sol, _ = solve_step_qp(qp_at(st, it, d, convexify=True), it, qp_tol, qp_max_iter)
        failed = torch.tensor([s != "solved" for s in sol.status], device=done.device) & ~done
        for i in torch.nonzero(failed).flatten().tolist():
            status[i] = f"qp_{sol.status[i]}"
        done = done | failed
        mu = torch.maximum(mu, 2.0 * sol.pi.reshape(Bsz, -1).abs().amax(1) + 1e-8)
        alpha, here = line_search(st, it, d, sol, mu, ~done, history)
        history = (history + [here])[-(NONMONOTONE_MEMORY - 1) :]
        it = _snap(st, _step(it, sol, alpha))
        d = derivatives(st, it.x, it.u, it.pi, exact, it.lam, it.lam_N)
    if rti:
        status = [s if s.startswith("qp_") or s == "non_finite" else "solved" for s in status]
    return it, d, status, k


def cold_start(st: Stages, state: torch.Tensor, n_c: int, n_cN: int) -> Iterate:
    """x_k = s for every k, u = 0 projected on the input box (u_0 = a where fixed), zero multipliers."""
    Bsz, N, m = st.u_lo.shape
    n = state.shape[1]
    u = torch.minimum(torch.maximum(state.new_zeros(Bsz, N, m), st.u_lo), st.u_hi)
    x = state[:, None].expand(Bsz, N + 1, n).clone()
    z = state.new_zeros
    return Iterate(x, u, z(Bsz, N, n), z(Bsz, N, m), z(Bsz, N, m), z(Bsz, N, n_c), z(Bsz, N, n_c), z(Bsz, n_cN),
                   z(Bsz, n_cN))  # fmt: skip


def rollout_start(st: Stages, state: torch.Tensor, n_c: int, n_cN: int) -> Iterate:
    """:func:`cold_start`'s inputs with the states the model predicts from s under them, x_{k+1} = f(x_k, u_k),
    zero multipliers (no defects: the SQP starts feasible for (5b)); rows whose rollout is not finite keep
    x_k = s."""
    it = cold_start(st, state, n_c, n_cN)
    Bsz, N, _ = it.u.shape
    xs = [state]
    for k in range(N):
        xs.append(st.f(xs[-1], it.u[:, k], st.theta).detach())
    x = torch.stack(xs, 1)
    ok = torch.isfinite(x).all(2).all(1)
    return it._replace(x=torch.where(ok[:, None, None], x, it.x))


def shifted(st: Stages, prev: Iterate, state: torch.Tensor) -> Iterate:
    """The last solution shifted by one stage (the last stage repeated), x_0 = s, u clipped to the box."""
    sh = lambda t: torch.cat([t[:, 1:], t[:, -1:]], 1)  # noqa: E731
    x = sh(prev.x)
    x[:, 0] = state
    u = torch.minimum(torch.maximum(sh(prev.u), st.u_lo), st.u_hi)
    return Iterate(x, u, sh(prev.pi), sh(prev.z_hi), sh(prev.z_lo), sh(prev.lam), sh(prev.lam_s), prev.lam_N,
                   prev.lam_sN)  # fmt: skip
