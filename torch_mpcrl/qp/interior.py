"""The batched interior point for the reduced QP, with its rescue: the cold solver of this package.

    min_w 1/2 w'H w + g'w   s.t.   G w <= h          (H (B, d, d) PSD, G (k, d) shared)

Which function does what:

* :func:`interior_point`: Mehrotra predictor-corrector for the whole batch (rows that
  converge stop moving); without inequalities, the closed form (:func:`_unconstrained`).
  Used by the cold solves of :mod:`torch_mpcrl.mpc` (the structured path's fallback and
  the sparse path), which need no certificates.
* :func:`solve_reduced`: the complete solver behind :class:`~torch_mpcrl.qp.NativeQP`:
  rows whose unconstrained minimiser is feasible are solved in closed form, the others by
  :func:`interior_point`, and the rows it does not solve by the rescue (:func:`_rescue`:
  a proximal-point method, each iterate polished exactly on its active set, then verified
  certificates of infeasibility (a Farkas vector) or unboundedness (a ray)). Returns a
  status code per row (:data:`~torch_mpcrl.qp.STATUS`).
* :class:`ReducedKKT`: the exact backward pass of a solution (implicit function theorem on
  the KKT conditions, OptNet's), used by NativeQP's ``derivative_torch_batch``.

:func:`_polish` and ``ReducedKKT.backward`` both solve the bordered KKT system of an
active set by a (pseudo-)inverse, one for the primal correction, the other for the
adjoint; the warm-started active-set solves of :mod:`torch_mpcrl.qp.active_set` solve the
same system through its Schur complement instead, which needs a positive definite H.
"""

from __future__ import annotations

from typing import Any

import torch

from torch_mpcrl.qp.base import _INFEASIBLE, _MAX_ITER, _NON_FINITE, _SOLVED, _UNBOUNDED, bmv

__all__ = ["interior_point", "solve_reduced", "ReducedKKT"]

_PIVOT_RTOL = 1e-13  # a Cholesky pivot below this (relative to max diag H) counts as singular
_NULL_RTOL = 1e-13  # an eigenvalue or singular value below d * this * the largest counts as zero
_CERT_RTOL = 1e-8  # accuracy to which rays and Farkas vectors are verified
_PROX_RHO = (1e-2, 1e-8)  # first and last proximal weight, relative to 1 + max |H_ij|
_PROX_OUTER = 12  # proximal-point iterations at most
_PROX_RAY_CHECK = 2  # after this many, rows still open are tested for a ray of descent
_GUARD = 1e-3  # rescue interior point: keep min(s o z) >= this * mean(s o z)


def _well_conditioned(L: torch.Tensor, H: torch.Tensor) -> torch.Tensor:
    """Rows whose Cholesky factor L has no pivot at rounding level (H numerically regular)."""
    if H.shape[-1] == 0:
        return torch.ones(H.shape[0], dtype=torch.bool, device=H.device)
    piv = L.diagonal(dim1=-2, dim2=-1) ** 2
    top = H.diagonal(dim1=-2, dim2=-1).amax(-1)
    return (piv.amin(-1) > _PIVOT_RTOL * top) & (top > 0)


def solve_reduced(
    H: torch.Tensor, g: torch.Tensor, G: torch.Tensor, h: torch.Tensor, tol: float, max_iter: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, int]:
    """Solve min 1/2 w'Hw + g'w s.t. G w <= h for a batch, or say why a row is not solved.

    The complete solver of :class:`~torch_mpcrl.qp.NativeQP` (the reduced QP of the
    cvxpylayers cone program, the module docstring of :mod:`torch_mpcrl.qp.native`).
    Rows whose unconstrained minimiser -H^{-1} g satisfies every inequality are solved
    exactly by it (all multipliers zero, KKT holds); the other rows go to
    :func:`interior_point`, and rows it does not solve to the rescue (:func:`_rescue`).

    Parameters
    ----------
    H : torch.Tensor
        (B, d, d), positive semidefinite (singular allowed).
    g : torch.Tensor
        (B, d).
    G : torch.Tensor
        (k, d), shared by the batch.
    h : torch.Tensor
        (B, k).
    tol : float
        KKT tolerance (scaled residuals and gap).
    max_iter : int
        Interior-point iterations per solve.

    Returns
    -------
    w, z, s : torch.Tensor
        Primal (B, d), multipliers (B, k) >= 0 and slacks h - G w (B, k) >= 0.
    code : torch.Tensor
        (B,) long, an index into :data:`~torch_mpcrl.qp.STATUS` (0: solved).
    iterations : int
        Iterations of the interior point (0 if no row needed it).
    """
    B, d = g.shape
    L, info = torch.linalg.cholesky_ex(H)
    w = -torch.cholesky_solve(g.unsqueeze(-1), L).squeeze(-1)
    s = h - w @ G.T
    free = (info == 0) & _well_conditioned(L, H) & torch.isfinite(w).all(1) & (s >= -tol * (1.0 + h.abs())).all(1)
    z = torch.zeros_like(s)
    code = torch.full((B,), _MAX_ITER, dtype=torch.long, device=g.device).masked_fill(free, _SOLVED)
    iterations = 0
    rows = torch.nonzero(~free).flatten()
    if rows.numel():
        H_r, g_r, h_r = H[rows], g[rows], h[rows]
        if G.shape[0]:
            w_r, z_r, s_r, (ok, iterations) = interior_point(H_r, g_r, G, h_r, tol, max_iter)
        else:  # no inequalities and a singular H: straight to the rescue
            w_r, z_r, s_r = torch.zeros_like(g_r), z[rows], s[rows]
            ok = torch.zeros(rows.numel(), dtype=torch.bool, device=g.device)
        code_r = torch.full_like(rows, _MAX_ITER).masked_fill(ok, _SOLVED)
        bad = torch.nonzero(~ok).flatten()
        if bad.numel():
            w_b, z_b, s_b, code_b = _rescue(H_r[bad], g_r[bad], G, h_r[bad], tol, max_iter)
            w_r, z_r, s_r = w_r.index_copy(0, bad, w_b), z_r.index_copy(0, bad, z_b), s_r.index_copy(0, bad, s_b)
            code_r = code_r.index_copy(0, bad, code_b)
        w, z, s = w.index_copy(0, rows, w_r), z.index_copy(0, rows, z_r), s.index_copy(0, rows, s_r)
        code = code.index_copy(0, rows, code_r)
    return w, z, s.clamp(min=0.0), code, iterations


def _unconstrained(H, g, tol):
    """min 1/2 w'Hw + g'w without constraints, H PSD (possibly singular): (w, code).

    Cholesky where H is numerically regular; otherwise H = V diag(lambda) V' and
    w = -H^+ g (the minimum-norm minimiser). The row is unbounded (code
    ``_UNBOUNDED``) if g has a component larger than the tolerance in the null
    space of H (then d = -P_null g is a descent ray with H d = 0) or if H has a
    negative eigenvalue (a direction of negative curvature).
    """
    B, d = g.shape
    code = torch.full((B,), _SOLVED, dtype=torch.long, device=g.device)
    if d == 0:
        return g.new_zeros(B, 0), code
    L, info = torch.linalg.cholesky_ex(H)
    w = -torch.cholesky_solve(g.unsqueeze(-1), L).squeeze(-1)
    ok = (info == 0) & _well_conditioned(L, H) & torch.isfinite(w).all(1)
    rows = torch.nonzero(~ok).flatten()
    if rows.numel():
        lam, V = torch.linalg.eigh(H[rows])
        thr = _NULL_RTOL * d * lam.abs().amax(1, keepdim=True)
        gv = (g[rows].unsqueeze(1) @ V).squeeze(1)  # V'g
        pos = lam > thr
        w_r = bmv(V, torch.where(pos, -gv / torch.where(pos, lam, torch.ones_like(lam)), torch.zeros_like(gv)))
        slope = torch.where(pos, torch.zeros_like(gv), gv.abs()).amax(1)
        unbounded = (slope > tol * (1.0 + g[rows].abs().amax(1))) | (lam < -thr).any(1)
        w = w.index_copy(0, rows, w_r)
        code = code.index_copy(0, rows, torch.where(unbounded, _UNBOUNDED, _SOLVED))
    return w, code


def _kkt_holds(H, g, G, h, w, z, s, tol):
    """Rows where (w, z, s) satisfy the KKT conditions to ``tol`` (the interior point's test)."""
    Hw = bmv(H, w)
    r_d = Hw + g + z @ G
    r_p = w @ G.T + s - h
    gap = (s * z).sum(1)
    obj = (w * (0.5 * Hw + g)).sum(1)
    return (
        (r_d.abs().amax(1) <= tol * (1.0 + g.abs().amax(1)))
        & (r_p.abs().amax(1) <= tol * (1.0 + h.abs().amax(1)))
        & (gap <= tol * (1.0 + obj.abs()))
        & (z >= 0).all(1)
        & (s >= 0).all(1)
    )


def _is_ray(H, g, G, ray, tol):
    """Rows where ``ray`` d is a verified direction of unbounded descent.

    With d scaled to |d|_inf = 1 and c = -g'd: c > 10 tol (1 + |g|_inf),
    |H d|_inf <= 1e-8 c (no curvature along d) and max(G d) <= 1e-8 max |G|
    (d stays feasible). With a feasible point w, f(w + t d) -> -inf.
    """
    n = ray.abs().amax(1)
    dn = ray / n.clamp(min=torch.finfo(ray.dtype).tiny).unsqueeze(1)
    c = -(g * dn).sum(1)
    curv = bmv(H, dn).abs().amax(1)
    climb = (dn @ G.T).amax(1)
    return (
        (n > 0)
        & torch.isfinite(n)
        & (c > 10 * tol * (1.0 + g.abs().amax(1)))
        & (curv <= _CERT_RTOL * c)
        & (climb <= _CERT_RTOL * G.abs().amax().clamp(min=1.0))
    )


def _active_kkt(H, G, act):
    """The bordered KKT matrix of the active set ``act`` (B, k) (0/1, Sigma its diagonal):

        [ H          G' Sigma   ]
        [ Sigma G   -(I - Sigma)]

    active rows held with equality, inactive multipliers zero. The one KKT system of the
    interior-point module: :func:`_polish` solves it for the primal correction,
    :meth:`ReducedKKT.backward` for the adjoint (the Schur solves of
    :mod:`torch_mpcrl.qp.active_set` need a positive definite H; here H may be singular).
    """
    B, d = H.shape[0], H.shape[-1]
    k = G.shape[0]
    K = H.new_zeros(B, d + k, d + k)
    K[:, :d, :d] = H
    K[:, :d, d:] = G.T * act.unsqueeze(1)
    K[:, d:, :d] = G * act.unsqueeze(2)
    K[:, d:, d:] = torch.diag_embed(act - 1.0)
    return K


def _polish(H, g, G, h, w, z, s, tol):
    """Exact KKT point on the active set of an approximate solution (w, z, s), and where it holds.

    With S = {i: z_i > s_i} (Sigma its indicator), the minimum-norm correction
    (delta, z) of

        [ H          G' Sigma   ] [delta]   [-(H w + g)      ]
        [ Sigma G   -(I - Sigma)] [ z   ] = [Sigma (h - G w) ]

    (a pseudo-inverse: H may be singular, the active rows dependent) gives
    w + delta with G_S (w + delta) = h_S. Returns the polished (w, z, s) and the
    rows where they satisfy the KKT conditions to ``tol`` (:func:`_kkt_holds`).
    """
    B, d = w.shape
    k = G.shape[0]
    act = (z > s).to(w.dtype)
    K = _active_kkt(H, G, act)
    rhs = torch.cat([-(bmv(H, w) + g), act * (h - w @ G.T)], dim=1)
    fine = torch.isfinite(K).all(2).all(1) & torch.isfinite(rhs).all(1)
    K = torch.where(fine[:, None, None], K, torch.eye(d + k, dtype=K.dtype, device=K.device))
    rhs = torch.where(fine[:, None], rhs, torch.zeros_like(rhs))
    Kp = torch.linalg.pinv(K, hermitian=True)
    sol = bmv(Kp, rhs)
    sol = sol + bmv(Kp, rhs - bmv(K, sol))  # one step of refinement
    w_p = w + sol[:, :d]
    z_p = (sol[:, d:] * act).clamp(min=0.0)
    s_p = (h - w_p @ G.T).clamp(min=0.0)
    return w_p, z_p, s_p, fine & _kkt_holds(H, g, G, h, w_p, z_p, s_p, tol)


def _robust_ipm(H, g, G, h, tol, max_iter):
    """:func:`_mehrotra`, and for the rows it does not solve once more with the step guard."""
    w, z, s, (ok, _) = _mehrotra(H, g, G, h, tol, max_iter)
    bad = torch.nonzero(~ok).flatten()
    if bad.numel():
        Gb = G if G.dim() == 2 else G[bad]
        w_b, z_b, s_b, (ok_b, _) = _mehrotra(H[bad], g[bad], Gb, h[bad], tol, max_iter, guard=True)
        w, z, s = w.index_copy(0, bad, w_b), z.index_copy(0, bad, z_b), s.index_copy(0, bad, s_b)
        ok = ok.index_copy(0, bad, ok_b)
    return w, z, s, ok


def _descent_ray(H, g, G, tol, max_iter):
    """Rays of unbounded descent: (ray (B, d), found (B,)), ``found`` verified by :func:`_is_ray`.

    With N an orthonormal basis of the numerical null space of H (eigenvalues
    below d 1e-13 |lambda|_max), the strongly convex QP min (N'g)'t + 1/2 |t|^2
    s.t. G N t <= 0 has the solution t = 0 exactly when no d = N t with
    G d <= 0 descends (g'd < 0); otherwise d = N t is such a ray.
    """
    B, d = g.shape
    ray = torch.zeros_like(g)
    lam, V = torch.linalg.eigh(H)
    null = lam <= _NULL_RTOL * d * lam.abs().amax(1, keepdim=True)
    rank_null = null.sum(1)  # eigh sorts ascending: the null vectors come first
    for r in torch.unique(rank_null).tolist():
        rows = torch.nonzero(rank_null == r).flatten()
        if r == 0:
            continue
        N = V[rows, :, :r]
        gN = (g[rows].unsqueeze(1) @ N).squeeze(1)
        eye = torch.eye(r, dtype=g.dtype, device=g.device).expand(rows.numel(), r, r)
        t, _, _, _ = _robust_ipm(eye, gN, G @ N, g.new_zeros(rows.numel(), G.shape[0]), tol, max_iter)
        ray[rows] = bmv(N, torch.nan_to_num(t))
    return ray, _is_ray(H, g, G, ray, tol)


def _infeasible(G, h, tol, max_iter):
    """Rows of the batch h (R, k) for which G w <= h has no solution, with a verified certificate.

    G w <= h is infeasible iff a Farkas vector y >= 0, G'y = 0, h'y < 0 exists.
    With N an orthonormal basis of null(G') (an SVD of G), the strongly convex QP
    min (N'h)'t + 1/2 |t|^2 s.t. N t >= 0 finds one as y = N t (t = 0 when there
    is none). Accepted, scaled to |y|_inf = 1 with c = -h'y, if c > 10 tol (1 + |h|_inf)
    and |G'y|_inf <= 1e-8 c.
    """
    R, k = h.shape
    U, S, _ = torch.linalg.svd(G)
    rank = int((S > _NULL_RTOL * max(G.shape) * S.max()).sum()) if S.numel() else 0
    N = U[:, rank:]  # (k, r) basis of null(G')
    r = N.shape[1]
    if r == 0:  # G has independent rows: G w <= h always has a solution
        return torch.zeros(R, dtype=torch.bool, device=h.device)
    eye = torch.eye(r, dtype=h.dtype, device=h.device).expand(R, r, r)
    t, _, _, _ = _robust_ipm(eye, h @ N, -N, torch.zeros_like(h), tol, max_iter)
    y = (torch.nan_to_num(t) @ N.T).clamp(min=0.0)
    y = y / y.amax(1, keepdim=True).clamp(min=torch.finfo(h.dtype).tiny)
    c = -(h * y).sum(1)
    return (c > 10 * tol * (1.0 + h.abs().amax(1))) & ((y @ G).abs().amax(1) <= _CERT_RTOL * c)


def _proximal(H, g, G, h, tol, max_iter, outer=_PROX_OUTER):
    """Proximal-point method for min f(w) = 1/2 w'Hw + g'w s.t. G w <= h, batched.

    w_{j+1} = argmin f(w) + rho_j/2 |w - w_j|^2 over G w <= h (w_0 = 0), each a
    strongly convex QP solved by the guarded interior point, with rho_j falling
    from 1e-2 to 1e-8 (times 1 + max |H_ij|). The iterates converge to a minimiser
    of f whenever one exists, and the active set settles; every iterate is
    polished on its active set (:func:`_polish`), and a row is solved as soon as
    the polished point satisfies the KKT conditions of the original problem.
    Rows still open after a few iterations are tested for a ray of descent
    (:func:`_descent_ray`; an iterate proves feasibility): those are unbounded.

    Returns w, z, s, code (``_SOLVED``, ``_UNBOUNDED`` or ``_MAX_ITER``) and
    ``feasible`` (B,): rows for which some subproblem was solved (a point with
    G w <= h was found).
    """
    B, d = g.shape
    k = G.shape[0]
    eye = torch.eye(d, dtype=g.dtype, device=g.device)
    scale = 1.0 + H.abs().amax((1, 2))
    w_ref = g.new_zeros(B, d)
    w_out, z_out, s_out = g.new_zeros(B, d), g.new_zeros(B, k), g.new_zeros(B, k)
    code = torch.full((B,), _MAX_ITER, dtype=torch.long, device=g.device)
    feasible = torch.zeros(B, dtype=torch.bool, device=g.device)
    act = torch.arange(B, device=g.device)
    rho_0, rho_min = _PROX_RHO
    for j in range(outer):
        if not act.numel():
            break
        rho = (max(rho_0 * 0.1**j, rho_min) * scale[act]).unsqueeze(1)
        H_a, g_a, h_a, ref = H[act], g[act], h[act], w_ref[act]
        # the subproblem in u = w - w_j: its tolerances scale with the data at w_j, not at 0
        u, z, s, ok = _robust_ipm(H_a + rho.unsqueeze(2) * eye, g_a + bmv(H_a, ref), G, h_a - ref @ G.T, tol, max_iter)
        w = ref + u
        w_p, z_p, s_p, solved = _polish(H_a, g_a, G, h_a, w, z, s, tol)
        keep = solved.unsqueeze(1)
        w_out[act] = torch.where(keep, w_p, w)
        z_out[act] = torch.where(keep, z_p, z)
        s_out[act] = torch.where(keep, s_p, s)
        feasible[act] |= ok | solved
        code[act[solved]] = _SOLVED
        w_ref[act] = torch.where(ok.unsqueeze(1), w, ref)
        open_ = ok & ~solved
        if j + 1 == _PROX_RAY_CHECK and bool(open_.any()):
            sub = torch.nonzero(open_).flatten()
            _, found = _descent_ray(H_a[sub], g_a[sub], G, tol, max_iter)
            code[act[sub[found]]] = _UNBOUNDED
            open_[sub[found]] = False
        act = act[open_]
    return w_out, z_out, s_out, code, feasible


def _rescue(H, g, G, h, tol, max_iter):
    """Rows the interior-point method did not solve: solve them, or certify why not.

    Without inequalities: :func:`_unconstrained`. Otherwise :func:`_proximal`
    (solved, or unbounded with a verified ray); rows it leaves open are tested
    for infeasibility (:func:`_infeasible`), and the others once more for a ray
    (:func:`_descent_ray`), unbounded once a feasible point is known (from the
    proximal iterations, or else from min |w|^2 s.t. G w <= h). Rows with non-finite data get ``_NON_FINITE``;
    everything not settled stays ``_MAX_ITER``.

    Returns w, z, s and code (B,).
    """
    B, d = g.shape
    k = G.shape[0]
    w, z, s = g.new_zeros(B, d), g.new_zeros(B, k), g.new_zeros(B, k)
    finite = torch.isfinite(H).all(2).all(1) & torch.isfinite(g).all(1) & torch.isfinite(h).all(1)
    code = torch.full((B,), _NON_FINITE, dtype=torch.long, device=g.device)
    rows = torch.nonzero(finite).flatten()
    if not rows.numel():
        return w, z, s, code
    H, g, h = H[rows], g[rows], h[rows]
    if k == 0:
        w_r, code_r = _unconstrained(H, g, tol)
        z_r, s_r = z[rows], s[rows]
    else:
        w_r, z_r, s_r, code_r, feasible = _proximal(H, g, G, h, tol, max_iter)
        open_ = torch.nonzero(code_r == _MAX_ITER).flatten()
        if open_.numel():
            infeasible = _infeasible(G, h[open_], tol, max_iter)
            code_r[open_[infeasible]] = _INFEASIBLE
            again = open_[~infeasible]
            if again.numel():
                _, found = _descent_ray(H[again], g[again], G, tol, max_iter)
                need = again[found & ~feasible[again]]
                if need.numel():  # a ray, but no feasible point yet: min |w|^2 s.t. G w <= h
                    eye = torch.eye(d, dtype=g.dtype, device=g.device).expand(need.numel(), d, d)
                    feasible[need] = _robust_ipm(eye, torch.zeros_like(g[need]), G, h[need], tol, max_iter)[3]
                code_r[again[found & feasible[again]]] = _UNBOUNDED
    return (
        w.index_copy(0, rows, w_r),
        z.index_copy(0, rows, z_r),
        s.index_copy(0, rows, s_r),
        code.index_copy(0, rows, code_r),
    )


def interior_point(
    H: torch.Tensor, g: torch.Tensor, G: torch.Tensor, h: torch.Tensor, tol: float, max_iter: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, tuple[torch.Tensor, int]]:
    """Mehrotra predictor-corrector for min 1/2 w'Hw + g'w s.t. G w <= h, batched.

    The cold solve of the reduced MPC (5) of :mod:`torch_mpcrl.mpc` (structured path's
    fallback, sparse path); no rescue and no certificates (:func:`solve_reduced` has
    them). Rows that have converged stop moving; the loop ends when every row has
    converged or broken down (non-finite). Without inequalities (k = 0) the minimiser
    is computed directly (:func:`_unconstrained`), and a row converges only if it is a
    true minimiser.

    Parameters
    ----------
    H : torch.Tensor
        (B, d, d) positive semidefinite.
    g : torch.Tensor
        (B, d).
    G : torch.Tensor
        (k, d) shared by the batch, or (B, k, d).
    h : torch.Tensor
        (B, k).
    tol : float
        KKT tolerance.
    max_iter : int
        Iteration limit.

    Returns
    -------
    w, z, s : torch.Tensor
        Primal (B, d), multipliers (B, k) >= 0, slacks h - G w (B, k).
    (converged, iterations) : tuple[torch.Tensor, int]
        (B,) bool, and the iterations run.
    """
    if G.shape[0] == 0:
        B = g.shape[0]
        w, code = _unconstrained(H, g, tol)
        ok = (code == _SOLVED) & torch.isfinite(w).all(dim=1)
        return w, g.new_zeros(B, 0), g.new_zeros(B, 0), (ok, 1)
    return _mehrotra(H, g, G, h, tol, max_iter)


def _mehrotra(H, g, G, h, tol, max_iter, guard=False):
    """The interior-point iteration of :func:`interior_point` (k >= 1 inequalities).

    ``G`` is (k, d), shared by the batch, or (B, k, d). With ``guard`` (the
    rescue path) each step is shortened, by halving, until min(s o z) >=
    1e-3 mean(s o z) after it (a wide neighbourhood of the central path), which
    keeps a slack or multiplier from collapsing far from the solution.
    """
    B, d = g.shape
    k = G.shape[-2]
    eye = torch.eye(d, dtype=g.dtype, device=g.device)
    if G.dim() == 2:
        Gt = G.T.contiguous()
        G_w = lambda v: v @ Gt  # noqa: E731  (G v for each row)
        Gt_z = lambda v: v @ G  # noqa: E731  (G'v for each row)
    else:
        Gt = G.mT
        G_w = lambda v: bmv(G, v)  # noqa: E731
        Gt_z = lambda v: bmv(Gt, v)  # noqa: E731
    Gb = G.expand(B, k, d).contiguous()
    tol_d = tol * (1.0 + g.abs().amax(dim=1))
    tol_p = tol * (1.0 + h.abs().amax(dim=1))
    # start: minimiser of the objective plus a quadratic penalty on G w - h, slacks >= 1
    L0 = torch.linalg.cholesky_ex(H + Gt @ G + 1e-10 * eye)[0]
    w = torch.cholesky_solve((Gt_z(h) - g).unsqueeze(-1), L0).squeeze(-1)
    s = (h - G_w(w)).clamp(min=1.0)
    z = torch.ones_like(s)
    done = torch.zeros(B, dtype=torch.bool, device=g.device)
    halving = 0.5 ** torch.arange(30, dtype=g.dtype, device=g.device) if guard else None
    it = 0
    for it in range(1, max_iter + 1):
        Hw = (H * w.unsqueeze(1)).sum(-1)
        r_d = Hw + g + Gt_z(z)
        r_p = G_w(w) + s - h
        sz = s * z
        gap = sz.sum(dim=1)
        obj = (w * (0.5 * Hw + g)).sum(dim=1)
        done = done | ((r_d.abs().amax(1) <= tol_d) & (r_p.abs().amax(1) <= tol_p) & (gap <= tol * (1.0 + obj.abs())))
        if bool((done | ~torch.isfinite(r_d).all(1) | ~torch.isfinite(gap)).all()):
            break
        D = z / s
        L, info = torch.linalg.cholesky_ex(torch.baddbmm(H, Gt * D.unsqueeze(1), Gb))
        Dr_p = D * r_p
        # predictor (affine scaling): complementarity residual r_c = s o z
        dw = torch.cholesky_solve((-r_d - Gt_z(Dr_p - z)).unsqueeze(-1), L).squeeze(-1)
        dz = D * G_w(dw) + Dr_p - z
        ds = -s - dz / D
        a_aff = 1.0 / torch.cat([-ds / s, -dz / z], dim=1).amax(dim=1).clamp(min=1.0)
        a_ = a_aff.unsqueeze(1)
        mu = gap / k
        mu_aff = ((s + a_ * ds) * (z + a_ * dz)).sum(dim=1) / k
        sigma_mu = ((mu_aff / mu).clamp(max=1.0) ** 3 * mu).unsqueeze(1)
        # corrector: r_c = s o z + ds_aff o dz_aff - sigma mu
        rc_s = z + (ds * dz - sigma_mu) / s
        dw = torch.cholesky_solve((-r_d - Gt_z(Dr_p - rc_s)).unsqueeze(-1), L).squeeze(-1)
        dz = D * G_w(dw) + Dr_p - rc_s
        ds = -(rc_s + dz) / D
        alpha = 0.99 / torch.cat([-ds / s, -dz / z], dim=1).amax(dim=1).clamp(min=0.99)
        if guard:  # the largest alpha 2^-i that stays in the neighbourhood
            a = alpha.unsqueeze(1) * halving
            prod = (s.unsqueeze(1) + a.unsqueeze(2) * ds.unsqueeze(1)) * (
                z.unsqueeze(1) + a.unsqueeze(2) * dz.unsqueeze(1)
            )
            inside = prod.amin(2) >= _GUARD * prod.mean(2)
            first = torch.where(inside.any(1), inside.to(torch.int8).argmax(1), halving.numel() - 1)
            alpha = a.gather(1, first.unsqueeze(1)).squeeze(1)
        alpha = alpha.masked_fill(done, 0.0).unsqueeze(1)
        w = w + alpha * dw
        s = (s + alpha * ds).clamp(min=1e-300)
        z = (z + alpha * dz).clamp(min=1e-300)
    ok = done & torch.isfinite(w).all(1) & torch.isfinite(z).all(1)
    return w, z, s, (ok, it)


class ReducedKKT(torch.autograd.Function):
    """Identity on the solved (w, z) whose backward is the implicit-function VJP.

    KKT of min 1/2 w'Hw + g'w s.t. Gw <= h:  H w + g + G'z = 0,  z o (G w - h) = 0.
    With the active set S (z_i > s_i at the solution, Sigma its indicator) and
    output gradients (gw, gz), solve the bordered system

        [ H          G' Sigma   ] [a]   [gw      ]
        [ Sigma G   -(I - Sigma)] [c] = [Sigma gz]

    (the limit of the interior-point Newton system, without its 1/s scaling),
    then dH = -a w',  dg = -a,  dG = -(z a' + c w'),  dh = c. Where the system is
    singular (a free direction of a non-unique optimum, dependent active rows) its
    minimum-norm solution is used.
    """

    @staticmethod
    def forward(
        H: torch.Tensor,
        g: torch.Tensor,
        G: torch.Tensor,
        h: torch.Tensor,
        w: torch.Tensor,  # noqa: D102
        z: torch.Tensor,
        s: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return w.clone(), z.clone()

    @staticmethod
    def setup_context(
        ctx: Any,
        inputs: tuple[torch.Tensor, ...],
        output: tuple[torch.Tensor, torch.Tensor],  # noqa: D102
    ) -> None:
        H, g, G, h, w, z, s = inputs
        ctx.save_for_backward(H, G, w, z, s)

    @staticmethod
    def backward(
        ctx: Any,
        gw: torch.Tensor,
        gz: torch.Tensor,  # noqa: D102
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, None, None, None]:
        H, G, w, z, s = ctx.saved_tensors
        B, d = w.shape
        act = (z > s).to(H.dtype)  # (B, k)
        K = _active_kkt(H, G, act)
        rhs = torch.cat([gw, act * gz], dim=1).unsqueeze(-1)
        sol, info = torch.linalg.solve_ex(K, rhs)
        bad = torch.nonzero((info != 0) | ~torch.isfinite(sol).all(2).all(1)).flatten()
        if bad.numel():  # degenerate active set or free directions: minimum-norm solution
            sol = sol.index_copy(0, bad, torch.linalg.pinv(K[bad], hermitian=True) @ rhs[bad])
        a, c = sol[:, :d, 0], sol[:, d:, 0]
        dH = -a.unsqueeze(2) * w.unsqueeze(1)
        dG = -(z.unsqueeze(2) * a.unsqueeze(1) + c.unsqueeze(2) * w.unsqueeze(1)).sum(0)
        return dH, -a, dG, c, None, None, None


# ----------------------------------------------------------------------------------------------
