"""A batched interior point for stage-wise (OCP-structured) QPs, its Newton step a Riccati recursion.

Per batch row and stage k < N the QP (the MPC (5) of the paper in its sparse form)

    min  sum_k 1/2 [x_k; u_k]' [[Q_k, S_k'], [S_k, R_k]] [x_k; u_k] + q_k'x_k + r_k'u_k + psi'sigma_k
         + 1/2 x_N' Q_N x_N + q_N'x_N + psi_N'sigma_N                                       (5a)
    s.t. x_0 = s,  x_{k+1} = A_k x_k + B_k u_k + c_k                                        (5b)
         C_k x_k + D_k u_k <= e_k + sigma_k,  C_N x_N <= e_N + sigma_N                      (5c)
         sigma >= 0,  u_lo_k <= u_k <= u_hi_k                                               (5d)

(:class:`OCPQP`; a component with ``u_lo == u_hi`` is fixed, which gives u_0 = a of (7)).
:func:`solve_ocp` solves it by Mehrotra's predictor-corrector primal-dual interior point.
Each Newton step eliminates the slacks sigma (a diagonal, per constraint) and the
inequality multipliers, and solves the remaining equality-constrained QP in (dx, du) by a
backward Riccati recursion and a forward rollout (:func:`riccati_factor`,
:func:`riccati_solve`): O(N) in the horizon, batched over rows with ``torch.linalg``
(Cholesky factors of (B, m, m) matrices), on any device; on the CPU in float64 outside
autograd the two run as compiled kernels instead (:mod:`torch_mpcrl.qp._riccati_host`, the
same recursion in one call, the per-stage torch calls' overhead gone). The predictor and the
corrector share one factorisation. The costates of the recursion are the model's multipliers.

:mod:`torch_mpcrl.qp.ocp_kkt` holds :func:`polish` and :class:`OCPSensitivity`, the exact
derivative of the optimum (x, u) by the implicit
function theorem on the KKT system of the optimum's active set (7)-(6): active input
bounds and fixed inputs are masked out of the Riccati recursion per row and stage, soft
constraints that hold with sigma = 0 and a multiplier strictly between 0 and psi are
equalities (solved by a few augmented-Lagrangian sweeps on one factorisation), the others
drop out. Its backward pass is one more Riccati factorisation and solve, for any number of
parameters behind the QP data.

The soft-constraint matrices are either constant, C (n_c, n), D (n_c, m), C_N (n_cN, n) (the
linear MPC), or per row and stage, C (b, N, n_c, n), D (b, N, n_c, m), C_N (b, n_cN, n): the
linearisation C_k = dh/dx, D_k = dh/du of a nonlinear constraint h_theta(x_k, u_k) <= sigma_k
at an SQP iterate, or a linear one with theta in C, D (the two forms may be mixed: C, D
constant and C_N per row). Every input except psi, psi_N and the constant C, D, C_N may have
a leading dimension 1 (shared by the batch: a theta shared by all rows forms its model once)
or B.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import torch

from torch_mpcrl.qp import _riccati_host

__all__ = ["OCPQP", "OCPSolution", "solve_ocp", "RiccatiFactors", "riccati_factor", "riccati_solve"]


class OCPQP(NamedTuple):
    """The stage-wise QP (5) of a batch; dimension ``b`` is 1 (shared) or B, ``B`` the batch."""

    A: torch.Tensor  #: (b, N, n, n)
    B: torch.Tensor  #: (b, N, n, m)
    c: torch.Tensor  #: (b, N, n)
    Q: torch.Tensor  #: (b, N, n, n)
    S: torch.Tensor  #: (b, N, m, n)
    R: torch.Tensor  #: (b, N, m, m), positive definite
    q: torch.Tensor  #: (b, N, n)
    r: torch.Tensor  #: (b, N, m)
    QN: torch.Tensor  #: (b, n, n), positive semidefinite
    qN: torch.Tensor  #: (b, n)
    x0: torch.Tensor  #: (B, n)
    u_lo: torch.Tensor  #: (b, N, m), -inf for none; u_lo == u_hi fixes the input
    u_hi: torch.Tensor  #: (b, N, m), +inf for none
    C: torch.Tensor  #: (n_c, n) constant, or (b, N, n_c, n) per row and stage
    D: torch.Tensor  #: (n_c, m) constant, or (b, N, n_c, m)
    e: torch.Tensor  #: (b, N, n_c)
    psi: torch.Tensor  #: (n_c,), >= 0
    C_N: torch.Tensor  #: (n_cN, n) constant, or (b, n_cN, n)
    e_N: torch.Tensor  #: (b, n_cN)
    psi_N: torch.Tensor  #: (n_cN,), >= 0


class OCPSolution(NamedTuple):
    """The optimum of each row and its multipliers (all detached), with the status per row."""

    x: torch.Tensor  #: (B, N+1, n)
    u: torch.Tensor  #: (B, N, m)
    sigma: torch.Tensor  #: (B, N, n_c)
    sigma_N: torch.Tensor  #: (B, n_cN)
    pi: torch.Tensor  #: (B, N, n), multipliers of x_{k+1} = A_k x_k + B_k u_k + c_k
    z_hi: torch.Tensor  #: (B, N, m), multipliers of u <= u_hi (0 where none)
    z_lo: torch.Tensor  #: (B, N, m), multipliers of u >= u_lo
    lam: torch.Tensor  #: (B, N, n_c), multipliers of C_k x + D_k u <= e + sigma
    lam_s: torch.Tensor  #: (B, N, n_c), multipliers of sigma >= 0
    lam_N: torch.Tensor  #: (B, n_cN)
    lam_sN: torch.Tensor  #: (B, n_cN)
    t_hi: torch.Tensor  #: (B, N, m), slacks u_hi - u
    t_lo: torch.Tensor  #: (B, N, m)
    t: torch.Tensor  #: (B, N, n_c), slacks e + sigma - C_k x - D_k u
    t_N: torch.Tensor  #: (B, n_cN)
    status: list[str]  #: per row: "solved", "max_iter", "infeasible" or "non_finite"
    iterations: int


def _mv(M: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """M v per row; a matrix shared by the batch (M (1, r, c), v (B, c)) as one product."""
    if M.dim() == 3 and M.shape[0] == 1 and v.dim() == 2:
        return v @ M[0].mT
    return (M @ v.unsqueeze(-1)).squeeze(-1)


def _rmul(X: torch.Tensor, M: torch.Tensor) -> torch.Tensor:
    """X @ M for X (B, r, c) and M (b, c, s), b = 1 (shared: one product) or B."""
    if M.shape[0] == 1 and X.shape[0] > 1:
        return (X.reshape(-1, X.shape[-1]) @ M[0]).reshape(*X.shape[:-1], M.shape[-1])
    return X @ M


def _lmul(M: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """M @ X for M (b, r, c) and X (B, c, s), b = 1 (shared: one product) or B."""
    if M.shape[0] == 1 and X.shape[0] > 1:
        return _rmul(X.mT, M.mT).mT
    return M @ X


class RiccatiFactors(NamedTuple):
    """What :func:`riccati_solve` needs of one factorisation of the Newton / KKT system of (5)."""

    P: torch.Tensor  #: (B, N+1, n, n), cost-to-go Hessians, P[:, N] = Q_N
    K: torch.Tensor  #: (B, N, m, n), feedback gains (du = K dx + k)
    L: list[torch.Tensor]  #: N Cholesky factors (B, m, m) of the masked R_k + B_k'P_{k+1}B_k
    #: N closed-loop matrices A_k + B_k K_k (B, n, n) (formed on first use where the host kernels made the factors)
    Acl: Sequence[torch.Tensor]
    AB: torch.Tensor  #: (b, N, n, n+m), [A_k, B_k]
    #: where the host kernels made the factors: (P, K, L) batch-last, (N+1, n, n, B) and so on (P, K
    #: and L above are views of them)
    host: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None


class _ClosedLoop(Sequence[torch.Tensor]):
    """The A_k + B_k K_k of host-made factors, formed on first use: only the torch form of
    :func:`riccati_solve` needs them (the host kernel rolls out with A_k and B_k)."""

    def __init__(self, A: torch.Tensor, Bm: torch.Tensor, K: torch.Tensor) -> None:
        self._data = (A, Bm, K)
        self._mats: list[torch.Tensor] | None = None

    def _list(self) -> list[torch.Tensor]:
        if self._mats is None:
            A, Bm, K = self._data
            self._mats = [A[:, k] + _lmul(Bm[:, k], K[:, k]) for k in range(K.shape[1])]
        return self._mats

    def __len__(self) -> int:
        return self._data[2].shape[1]

    def __getitem__(self, k: Any) -> Any:
        return self._list()[k]


#: the compiled host path (:mod:`torch_mpcrl.qp._riccati_host`) for CPU float64 data outside autograd;
#: False forces the torch path (the tests compare the two)
_HOST = True


def _on_host(*ts: torch.Tensor) -> bool:
    """Whether the host kernels can take these tensors: CPU float64, no autograd graph through them."""
    if not _HOST:
        return False
    grad = torch.is_grad_enabled()
    return all(t.device.type == "cpu" and t.dtype == torch.float64 and not (grad and t.requires_grad) for t in ts)


def _np(t: torch.Tensor) -> Any:
    """A NumPy view of t for the host kernels; a batch dimension expanded from 1 stays 1."""
    t = t.detach()
    if t.dim() and t.shape[0] > 1 and t.stride(0) == 0:
        t = t[:1]
    return t.numpy()  # any strides: the kernels gather the data stage by stage


def _batch(*ts: torch.Tensor) -> int:
    """The broadcast batch size of leading dimensions 1 and B (0 where one is 0)."""
    sizes = [t.shape[0] for t in ts]
    return 0 if 0 in sizes else max(sizes)


def riccati_factor(
    A: torch.Tensor, Bm: torch.Tensor, Q: torch.Tensor, S: torch.Tensor, R: torch.Tensor, QN: torch.Tensor,
    free: torch.Tensor,
) -> RiccatiFactors:  # fmt: skip
    """Backward Riccati recursion of the Newton / KKT system of (5) (:class:`RiccatiFactors`).

    ``A`` (b, N, n, n), ``Bm`` (b, N, n, m), ``Q``, ``S``, ``R`` (B, N, .), ``QN`` (B, n, n);
    ``free`` (B, N, m) is 1.0 for the inputs that move and 0.0 for those fixed (their step is
    zero: the masked rows and columns of R_k + B_k'P B_k become the identity). A row whose
    factor fails gets a primal regularisation 1e-10 (1 + max |diag|) (it never happens with
    R_k positive definite, which the MPC checks).
    """
    AB = torch.cat([A, Bm], -1)
    if _on_host(A, Bm, Q, S, R, QN, free):
        Bsz, N, n, m = _batch(A, Bm, Q, S, R, QN, free), Q.shape[1], Q.shape[-1], R.shape[-1]
        P = torch.empty(N + 1, n, n, Bsz, dtype=Q.dtype)
        K = torch.empty(N, m, n, Bsz, dtype=Q.dtype)
        L = torch.empty(N, m, m, Bsz, dtype=Q.dtype)
        factor, _ = _riccati_host.kernels()
        factor(_np(A), _np(Bm), _np(Q), _np(S), _np(R), _np(QN), _np(free), P.numpy(), K.numpy(), L.numpy())
        Pt, Kt, Lt = (t.permute(3, 0, 1, 2) for t in (P, K, L))
        return RiccatiFactors(Pt, Kt, list(Lt.unbind(1)), _ClosedLoop(A, Bm, Kt), AB, (P, K, L))
    return _factor_torch(A, Bm, Q, S, R, QN, free, AB)


def _factor_torch(
    A: torch.Tensor, Bm: torch.Tensor, Q: torch.Tensor, S: torch.Tensor, R: torch.Tensor, QN: torch.Tensor,
    free: torch.Tensor, AB: torch.Tensor,
) -> RiccatiFactors:  # fmt: skip
    """:func:`riccati_factor` in torch (any device, differentiable)."""
    N, n = Q.shape[1], Q.shape[-1]
    P = QN
    Ps, Ks, Ls, Acl = [P] * (N + 1), [P] * N, [P] * N, [P] * N
    for k in range(N - 1, -1, -1):
        ABk, Mk = AB[:, k], free[:, k]
        M = _lmul(ABk.mT, _rmul(P, ABk))  # [[A'PA, A'PB], [B'PA, B'PB]]
        Re = R[:, k] + M[..., n:, n:]
        Se = Mk[..., :, None] * (S[:, k] + M[..., n:, :n])
        Re = Mk[..., :, None] * Re * Mk[..., None, :] + torch.diag_embed(1.0 - Mk)
        L, info = torch.linalg.cholesky_ex(Re)
        if bool((info != 0).any()):
            eps = 1e-10 * (1.0 + Re.diagonal(dim1=-2, dim2=-1).abs().amax(-1))
            L, _ = torch.linalg.cholesky_ex(
                Re + eps[:, None, None] * torch.eye(Re.shape[-1], dtype=Re.dtype, device=Re.device)
            )
        K = -torch.cholesky_solve(Se, L)
        P = Q[:, k] + M[..., :n, :n] + Se.mT @ K
        P = 0.5 * (P + P.mT)
        Ps[k], Ks[k], Ls[k], Acl[k] = P, K, L, A[:, k] + _lmul(Bm[:, k], K)
    return RiccatiFactors(torch.stack(Ps, 1), torch.stack(Ks, 1), Ls, Acl, AB)


def riccati_solve(
    factors: RiccatiFactors, A: torch.Tensor, Bm: torch.Tensor, q: torch.Tensor, r: torch.Tensor, qN: torch.Tensor,
    b: torch.Tensor, free: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:  # fmt: skip
    """The Newton / KKT step of (5) on the factors of :func:`riccati_factor`: (dx, du, pi).

    Minimises sum_k 1/2 [dx;du]'H_k[dx;du] + q_k'dx_k + r_k'du_k + 1/2 dx_N'Q_N dx_N + q_N'dx_N
    subject to dx_0 = 0, dx_{k+1} = A_k dx_k + B_k du_k + b_k (5b; b_k = the model's residual
    A_k x_k + B_k u_k + c_k - x_{k+1} in the interior point, so that a full step satisfies it)
    and du = 0 where ``free`` is 0; pi_k (B, N, n) are the multipliers of the model (the
    costates, P_{k+1} dx_{k+1} + p_{k+1}).
    """
    Bsz = _batch(factors.P, q, r, qN, b, free)
    if factors.host is not None and factors.P.shape[0] == Bsz and _on_host(A, Bm, q, r, qN, b, free):
        N, n, m = q.shape[1], q.shape[-1], r.shape[-1]
        X = torch.empty(Bsz, N + 1, n, dtype=q.dtype)
        du = torch.empty(Bsz, N, m, dtype=q.dtype)
        pi = torch.empty(Bsz, N, n, dtype=q.dtype)
        P, K, L = (t.numpy() for t in factors.host)
        _, solve = _riccati_host.kernels()
        solve(
            P, K, L, _np(A), _np(Bm), _np(q), _np(r), _np(qN), _np(b), _np(free), X.numpy(), du.numpy(),
            pi.numpy(),
        )  # fmt: skip
        return X, du, pi
    return _solve_torch(factors, A, Bm, q, r, qN, b, free)


def _solve_torch(
    factors: RiccatiFactors, A: torch.Tensor, Bm: torch.Tensor, q: torch.Tensor, r: torch.Tensor, qN: torch.Tensor,
    b: torch.Tensor, free: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:  # fmt: skip
    """:func:`riccati_solve` in torch (any device, differentiable)."""
    P, K, AB = factors.P, factors.K, factors.AB
    N, n = q.shape[1], q.shape[-1]
    p = qN
    ps, kff = [p] * (N + 1), [p] * N
    for k in range(N - 1, -1, -1):
        w = _mv(P[:, k + 1], b[:, k]) + p
        abw = _mv(AB[:, k].mT, w)  # [A'w; B'w]
        ge = free[:, k] * (r[:, k] + abw[..., n:])
        kff[k] = -torch.cholesky_solve(ge.unsqueeze(-1), factors.L[k]).squeeze(-1)
        p = q[:, k] + abw[..., :n] + _mv(K[:, k].mT, ge)
        ps[k] = p
    kk = torch.stack(kff, 1)
    drift = _mv(Bm, kk) + b  # B_k k_k + b_k
    dx = [torch.zeros_like(qN)]
    for k in range(N):
        dx.append(_mv(factors.Acl[k], dx[k]) + drift[:, k])
    X = torch.stack(dx, 1)
    du = _mv(K, X[:, :-1]) + kk
    pi = _mv(P[:, 1:], X[:, 1:]) + torch.stack(ps[1:], 1)
    return X, du, pi


def _max_step(v: torch.Tensor, dv: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Largest alpha in (0, 1] per row with v + alpha dv >= 0 on the masked entries; v, dv (B, ...)."""
    ratio = torch.where((dv < 0) & mask, -v / dv.clamp(max=-1e-300), torch.ones_like(v))
    return -_rowmax(-ratio.reshape(v.shape[0], -1).clamp(max=1.0), -1.0)


def _rowmax(t: torch.Tensor, floor: float = 0.0) -> torch.Tensor:
    """max over dim 1 of a (B, k) tensor, ``floor`` where k = 0 or below it."""
    return torch.cat([t, t.new_full((t.shape[0], 1), floor)], 1).amax(1)


def _cx(C: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """C x of (5c) per row (and stage): C constant (r, c), or per row and stage (b, N, r, c) with x (B, N, c),
    or per row (b, r, c) with x (B, c); b = 1 (shared) or B."""
    return x @ C.mT if C.dim() == 2 else (C @ x.unsqueeze(-1)).squeeze(-1)


def _ct(C: torch.Tensor, lam: torch.Tensor) -> torch.Tensor:
    """C' lam of (5c) per row (and stage), C as in :func:`_cx`, lam (B, N, r) or (B, r)."""
    return lam @ C if C.dim() == 2 else (C.mT @ lam.unsqueeze(-1)).squeeze(-1)


def _residuals(qp: OCPQP, v: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Gradients of the objective, model and inequality residuals of the current iterate."""
    x, u, pi = v["x"], v["u"], v["pi"]
    xk = x[:, :-1]
    gx = _mv(qp.Q, xk) + _mv(qp.S.mT, u) + qp.q
    gu = _mv(qp.S, xk) + _mv(qp.R, u) + qp.r
    gN = _mv(qp.QN, x[:, -1]) + qp.qN
    dyn = _mv(qp.A, xk) + _mv(qp.B, u) + qp.c - x[:, 1:]
    out = {"gx": gx, "gu": gu, "gN": gN, "dyn": dyn}
    out["p_hi"] = u - v["hi"] + v["t_hi"]
    out["p_lo"] = v["lo"] - u + v["t_lo"]
    out["p1"] = _cx(qp.C, xk) + _cx(qp.D, u) - v["sig"] + v["t1"] - qp.e
    out["pN"] = _cx(qp.C_N, x[:, -1]) - v["sigN"] + v["tN"] - qp.e_N
    # dual residuals (x_0 is fixed, so its row is left out; fixed inputs too)
    rx = gx + _mv(qp.A.mT, pi) + _ct(qp.C, v["lam1"])
    rx = torch.cat([rx[:, 1:] - pi[:, :-1], (gN - pi[:, -1] + _ct(qp.C_N, v["lamN"]))[:, None]], 1)
    ru = v["free"] * (gu + _mv(qp.B.mT, pi) + _ct(qp.D, v["lam1"]) + v["z_hi"] - v["z_lo"])
    rs = qp.psi - v["lam1"] - v["lam2"]
    rsN = qp.psi_N - v["lamN"] - v["lam2N"]
    out["dual"] = torch.cat([t.reshape(t.shape[0], -1) for t in (rx, ru, rs, rsN)], 1)
    return out


def _pairs(v: dict[str, torch.Tensor]) -> list[tuple[str, str, str]]:
    """(slack, multiplier, mask) of each inequality family."""
    return [("t_hi", "z_hi", "m_hi"), ("t_lo", "z_lo", "m_lo"), ("t1", "lam1", "m1"), ("sig", "lam2", "m1"),
            ("tN", "lamN", "mN"), ("sigN", "lam2N", "mN")]  # fmt: skip


def _newton(
    qp: OCPQP, v: dict[str, torch.Tensor], res: dict[str, torch.Tensor], rc: dict[str, torch.Tensor],
    factors: Any, W: dict[str, torch.Tensor],
) -> dict[str, torch.Tensor]:  # fmt: skip
    """One Newton direction of the interior point for complementarity residuals ``rc`` (per multiplier)."""
    # v = (lam r_p - r_c) / t for each family (r_p of sigma >= 0 is zero: its slack is sigma)
    pr = {"z_hi": res["p_hi"], "z_lo": res["p_lo"], "lam1": res["p1"], "lamN": res["pN"]}
    vv = {}
    for t, lam, mask in _pairs(v):
        rp = pr.get(lam, torch.zeros_like(v[t]))
        vv[lam] = v[mask] * (v[lam] * rp - rc[lam]) / v[t]
    d1, dN = W["lam1"] + W["lam2"], W["lamN"] + W["lam2N"]
    gs = qp.psi - (v["lam1"] + vv["lam1"]) - (v["lam2"] + vv["lam2"])
    gsN = qp.psi_N - (v["lamN"] + vv["lamN"]) - (v["lam2N"] + vv["lam2N"])
    coef = v["m1"] * ((v["lam1"] + vv["lam1"]) + W["lam1"] * gs / d1)
    coefN = v["mN"] * ((v["lamN"] + vv["lamN"]) + W["lamN"] * gsN / dN)
    qt = res["gx"] + _ct(qp.C, coef)
    rt = res["gu"] + _ct(qp.D, coef) + (v["z_hi"] + vv["z_hi"]) - (v["z_lo"] + vv["z_lo"])
    qNt = res["gN"] + _ct(qp.C_N, coefN)
    dx, du, pi_new = riccati_solve(factors, qp.A, qp.B, qt, rt * v["free"], qNt, res["dyn"], v["free"])
    a1 = _cx(qp.C, dx[:, :-1]) + _cx(qp.D, du)
    aN = _cx(qp.C_N, dx[:, -1])
    dsig = v["m1"] * (W["lam1"] * a1 - gs) / d1
    dsigN = v["mN"] * (W["lamN"] * aN - gsN) / dN
    d = {"x": dx, "u": du, "pi": pi_new - v["pi"], "sig": dsig, "sigN": dsigN}
    d["t_hi"] = v["m_hi"] * (-res["p_hi"] - du)
    d["z_hi"] = v["m_hi"] * (vv["z_hi"] + W["z_hi"] * du)
    d["t_lo"] = v["m_lo"] * (-res["p_lo"] + du)
    d["z_lo"] = v["m_lo"] * (vv["z_lo"] - W["z_lo"] * du)
    d["t1"] = v["m1"] * (-res["p1"] - (a1 - dsig))
    d["lam1"] = v["m1"] * (vv["lam1"] + W["lam1"] * (a1 - dsig))
    d["lam2"] = v["m1"] * (vv["lam2"] - W["lam2"] * dsig)
    d["tN"] = v["mN"] * (-res["pN"] - (aN - dsigN))
    d["lamN"] = v["mN"] * (vv["lamN"] + W["lamN"] * (aN - dsigN))
    d["lam2N"] = v["mN"] * (vv["lam2N"] - W["lam2N"] * dsigN)
    return d


def _start(qp: OCPQP) -> dict[str, torch.Tensor]:
    """A strictly interior start: inputs inside their box, x_0 = s and the other states 0 (an
    unstable model rolled out over the horizon would start from huge states), slacks >= 1."""
    Bsz, (N, m), n_c, n_cN = qp.x0.shape[0], qp.R.shape[-3:-1], qp.e.shape[-1], qp.e_N.shape[-1]
    like = qp.x0
    shape_u = (Bsz, N, m)
    lo, hi = qp.u_lo.expand(shape_u), qp.u_hi.expand(shape_u)
    fin_lo, fin_hi = torch.isfinite(lo), torch.isfinite(hi)
    free = lo < hi
    v: dict[str, torch.Tensor] = {"free": free.to(like.dtype)}
    v["m_hi"] = (fin_hi & free).to(like.dtype)
    v["m_lo"] = (fin_lo & free).to(like.dtype)
    v["lo"], v["hi"] = torch.where(fin_lo, lo, 0.0), torch.where(fin_hi, hi, 0.0)
    width = torch.where(fin_lo & fin_hi, hi - lo, torch.ones_like(lo))
    delta = (0.25 * width).clamp(max=1.0)
    u = torch.minimum(
        torch.maximum(torch.zeros_like(lo), v["lo"] + delta), torch.where(fin_hi, v["hi"] - delta, torch.inf)
    )
    u = torch.where(fin_lo | fin_hi, u, 0.0)
    u = torch.where(free, u, torch.where(fin_lo, lo, 0.0))
    x = torch.cat([qp.x0[:, None], qp.x0.new_zeros(Bsz, N, qp.x0.shape[1])], 1)
    v.update(x=x, u=u, pi=like.new_zeros(Bsz, N, like.shape[1]))
    one = torch.ones_like(u)
    v["t_hi"] = torch.where(v["m_hi"] > 0, (v["hi"] - u).clamp(min=1e-8), one)
    v["t_lo"] = torch.where(v["m_lo"] > 0, (u - v["lo"]).clamp(min=1e-8), one)
    v["z_hi"], v["z_lo"] = v["m_hi"].clone(), v["m_lo"].clone()
    viol = _cx(qp.C, x[:, :-1]) + _cx(qp.D, u) - qp.e
    violN = _cx(qp.C_N, x[:, -1]) - qp.e_N
    v["m1"] = like.new_ones(Bsz, N, n_c)
    v["mN"] = like.new_ones(Bsz, n_cN)
    v["sig"] = viol.clamp(min=0.0) + 1.0
    v["t1"] = v["sig"] - viol
    v["sigN"] = violN.clamp(min=0.0) + 1.0
    v["tN"] = v["sigN"] - violN
    half, halfN = (0.5 * qp.psi).clamp(min=1e-2), (0.5 * qp.psi_N).clamp(min=1e-2)
    v["lam1"], v["lam2"] = half.expand(Bsz, N, n_c).clone(), half.expand(Bsz, N, n_c).clone()
    v["lamN"], v["lam2N"] = halfN.expand(Bsz, n_cN).clone(), halfN.expand(Bsz, n_cN).clone()
    return v


def _mu(v: dict[str, torch.Tensor], extra: dict[str, torch.Tensor] | None = None, alpha: Any = None) -> torch.Tensor:
    """Mean complementarity t'lam per row (of the point v + alpha * extra when given)."""
    Bsz = v["x"].shape[0]
    total, count = v["x"].new_zeros(Bsz), v["x"].new_zeros(Bsz)
    for t, lam, mask in _pairs(v):
        tt, ll = v[t], v[lam]
        if extra is not None:
            a = alpha.reshape(-1, *([1] * (tt.dim() - 1)))
            tt, ll = tt + a * extra[t], ll + a * extra[lam]
        total = total + (v[mask] * tt * ll).reshape(Bsz, -1).sum(1)
        count = count + v[mask].reshape(Bsz, -1).sum(1)
    return total / count.clamp(min=1.0)


@torch.no_grad()
def solve_ocp(
    qp: OCPQP, tol: float = 1e-10, max_iter: int = 60, centring: float = 0.0, start: OCPSolution | None = None
) -> OCPSolution:
    """Solve the stage-wise QP (5) of every row by a Mehrotra predictor-corrector interior point.

    Status per row: ``"solved"`` (the residuals of (5b)-(5d), of stationarity and the mean
    complementarity all <= ``tol`` relative to the size of their terms), ``"max_iter"``, ``"infeasible"`` (a fixed or
    boxed input with u_lo > u_hi: the only way this QP can be infeasible, since the soft
    constraints (5c) always hold with a large enough sigma) or ``"non_finite"``. Rows that
    have converged keep their iterate; the others go on. ``centring`` > 0 makes every step
    a centred one (sigma >= ``centring``, no second-order correction): slower, the retry for
    rows on which Mehrotra's heuristic stalls. :func:`torch_mpcrl.qp.polish` then solves the
    solved rows exactly on their active set.

    ``start`` (a solution of a nearby QP of the same shapes, e.g. the last call's shifted by one
    stage, or an SQP iterate's multipliers) replaces Mehrotra's starting point: its states, inputs and
    multipliers, moved into the interior (inputs at least 1e-2 inside their box where it is that wide,
    slacks and multipliers at least 1e-2; the IPM starts infeasible, as from any point).

    Examples
    --------
    >>> import torch
    >>> one = lambda *shape: torch.ones(*shape, dtype=torch.float64)
    >>> N = 3  # x+ = x + u, cost x^2 + u^2, |u| <= 0.5, x_0 = 2: the bound binds at k = 0
    >>> qp = OCPQP(A=one(1, N, 1, 1), B=one(1, N, 1, 1), c=0 * one(1, N, 1), Q=2 * one(1, N, 1, 1),
    ...            S=0 * one(1, N, 1, 1), R=2 * one(1, N, 1, 1), q=0 * one(1, N, 1), r=0 * one(1, N, 1),
    ...            QN=2 * one(1, 1, 1), qN=0 * one(1, 1), x0=2 * one(1, 1), u_lo=-0.5 * one(1, N, 1),
    ...            u_hi=0.5 * one(1, N, 1), C=one(0, 1), D=one(0, 1), e=one(1, N, 0), psi=one(0),
    ...            C_N=one(0, 1), e_N=one(1, 0), psi_N=one(0))
    >>> sol = solve_ocp(qp)
    >>> sol.status, round(float(sol.u[0, 0, 0]), 6)
    (['solved'], -0.5)
    """
    v = _start(qp)
    if start is None:
        _mehrotra_start(qp, v)
    else:
        _warm_start(qp, v, start)
    Bsz = v["x"].shape[0]
    infeasible = (qp.u_lo > qp.u_hi).expand_as(v["u"]).reshape(Bsz, -1).any(1)
    scale_p = 1.0 + torch.cat([t.expand(Bsz, *t.shape[1:]).reshape(Bsz, -1).abs() for t in
                               (qp.x0, qp.c, qp.e, qp.e_N, v["lo"], v["hi"])], 1).amax(1)  # fmt: skip
    psis = (qp.psi.expand(Bsz, -1), qp.psi_N.expand(Bsz, -1))
    scale_d = 1.0 + torch.cat([t.expand(Bsz, *t.shape[1:]).reshape(Bsz, -1).abs() for t in
                               (qp.q, qp.r, qp.qN, *psis)], 1).amax(1)  # fmt: skip
    done = infeasible.clone()
    bad = torch.zeros_like(done)
    mu_last = torch.full_like(scale_p, torch.inf)[:, None].repeat(1, 3)  # the last three
    it = 0
    while True:
        res = _residuals(qp, v)
        mu = _mu(v)
        prim = torch.cat([(res[k] * w).reshape(Bsz, -1) for k, w in (("dyn", 1.0), ("p_hi", v["m_hi"]),
                          ("p_lo", v["m_lo"]), ("p1", v["m1"]), ("pN", v["mN"]))], 1)  # fmt: skip
        prim = _rowmax(prim.abs())
        dual = _rowmax(res["dual"].abs())
        # relative to the size of the terms in each residual (states far from the origin and
        # unstable models make them large, and the round-off floor with them)
        flat = lambda *ts: torch.cat([t.reshape(Bsz, -1).abs() for t in ts], 1)  # noqa: E731
        sp = torch.maximum(scale_p, 1.0 + _rowmax(flat(v["x"], v["u"], v["sig"], v["sigN"])))
        sd = torch.maximum(scale_d, 1.0 + _rowmax(flat(res["gx"], res["gu"], res["gN"], v["pi"])))
        conv = (prim <= tol * sp) & (dual <= tol * sd) & (mu <= tol * sp)
        bad |= ~(torch.isfinite(prim) & torch.isfinite(dual) & torch.isfinite(mu))
        done |= conv | bad
        if bool(done.all()) or it == max_iter:
            break
        it += 1
        W, factors = _factor(qp, v)
        # predictor (affine scaling), then Mehrotra's corrector on the same factors
        rc = {lam: v[t] * v[lam] for t, lam, _ in _pairs(v)}
        d_aff = _newton(qp, v, res, rc, factors, W)
        a_aff = _step(v, d_aff)
        mu_aff = _mu(v, d_aff, a_aff)
        sigma = (mu_aff / mu.clamp(min=1e-300)).clamp(max=1.0) ** 3
        # safeguard: a row whose mean complementarity did not halve in its last three steps after 15
        # (Mehrotra's heuristic can cycle) takes a centred step without the second-order term
        slow = ((mu > 0.5 * mu_last[:, 0]) & (it > 15)) | (centring > 0)
        sigma = torch.where(slow, sigma.clamp(min=centring if centring > 0 else 0.3), sigma)
        so = (~slow).to(mu.dtype)
        rc = {lam: v[t] * v[lam] + _b(so, d_aff[t]) * d_aff[t] * d_aff[lam] - _b(sigma * mu, v[t])
              for t, lam, _ in _pairs(v)}  # fmt: skip
        d = _newton(qp, v, res, rc, factors, W)
        alpha = 0.995 * _step(v, d)
        mu_last = torch.where(done[:, None], mu_last, torch.cat([mu_last[:, 1:], mu[:, None]], 1))
        alpha = torch.where(done, 0.0, alpha)
        for key, dk in d.items():
            v[key] = v[key] + alpha.reshape(-1, *([1] * (dk.dim() - 1))) * dk
    status = [
        "infeasible" if bool(i) else "non_finite" if bool(b) else "solved" if bool(c) else "max_iter"
        for i, b, c in zip(infeasible.tolist(), bad.tolist(), conv.tolist(), strict=True)
    ]
    z = {k: v[k] * v[m] for k, m in (("z_hi", "m_hi"), ("z_lo", "m_lo"))}
    sol = OCPSolution(
        v["x"], v["u"], v["sig"], v["sigN"], v["pi"], z["z_hi"], z["z_lo"], v["lam1"], v["lam2"], v["lamN"],
        v["lam2N"], v["t_hi"], v["t_lo"], v["t1"], v["tN"], status, it,
    )  # fmt: skip
    return sol


def _factor(qp: OCPQP, v: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], RiccatiFactors]:
    """The barrier weights lam / t of each family and the Riccati factors of the Newton system."""
    Bsz = v["x"].shape[0]
    W = {lam: v[mask] * v[lam] / v[t] for t, lam, mask in _pairs(v)}
    Weff = v["m1"] * W["lam1"] * W["lam2"] / (W["lam1"] + W["lam2"])
    WeffN = v["mN"] * W["lamN"] * W["lam2N"] / (W["lamN"] + W["lam2N"])
    Qt = qp.Q + (qp.C.mT * Weff[..., None, :]) @ qp.C
    St = qp.S + (qp.D.mT * Weff[..., None, :]) @ qp.C
    Rt = qp.R + (qp.D.mT * Weff[..., None, :]) @ qp.D + torch.diag_embed(W["z_hi"] + W["z_lo"])
    QNt = qp.QN + (qp.C_N.mT * WeffN[..., None, :]) @ qp.C_N
    Qt, St, QNt = (t.expand(Bsz, *t.shape[1:]) for t in (Qt, St, QNt))
    return W, riccati_factor(qp.A, qp.B, Qt, St, Rt, QNt, v["free"])


def _mehrotra_start(qp: OCPQP, v: dict[str, torch.Tensor]) -> None:
    """Mehrotra's starting point (as in OOQP): the full affine Newton step from ``_start``'s point
    for the primal variables (it satisfies the model (5b)), slacks and multipliers shifted per row
    to be positive and then balanced (each by half their complementarity over the other's sum)."""
    W, factors = _factor(qp, v)
    res = _residuals(qp, v)
    d = _newton(qp, v, res, {lam: v[t] * v[lam] for t, lam, _ in _pairs(v)}, factors, W)
    for key in ("x", "u", "pi"):
        v[key] = v[key] + d[key]
    pairs = _pairs(v)
    new = {k: v[k] + d[k] for t, lam, _ in pairs for k in (t, lam)}
    Bsz = v["x"].shape[0]
    low_t, low_l = v["x"].new_zeros(Bsz), v["x"].new_zeros(Bsz)
    for t, lam, mask in pairs:
        m = v[mask] > 0
        low_t = torch.maximum(low_t, _rowmax(torch.where(m, -new[t], 0.0).reshape(Bsz, -1)))
        low_l = torch.maximum(low_l, _rowmax(torch.where(m, -new[lam], 0.0).reshape(Bsz, -1)))
    shift_t, shift_l = 1.5 * low_t + 1e-2, 1.5 * low_l + 1e-2
    tl, st, sl = v["x"].new_zeros(Bsz), v["x"].new_zeros(Bsz), v["x"].new_zeros(Bsz)
    for t, lam, mask in pairs:
        m = v[mask]
        tt, ll = new[t] + _b(shift_t, new[t]), new[lam] + _b(shift_l, new[lam])
        new[t], new[lam] = tt, ll
        tl = tl + (m * tt * ll).reshape(Bsz, -1).sum(1)
        st = st + (m * tt).reshape(Bsz, -1).sum(1)
        sl = sl + (m * ll).reshape(Bsz, -1).sum(1)
    dt, dl = 0.5 * tl / sl.clamp(min=1e-300), 0.5 * tl / st.clamp(min=1e-300)
    for t, lam, mask in pairs:
        m = v[mask] > 0
        v[t] = torch.where(m, new[t] + _b(dt, new[t]), v[t])
        v[lam] = torch.where(m, new[lam] + _b(dl, new[lam]), v[lam])


def _warm_start(qp: OCPQP, v: dict[str, torch.Tensor], start: OCPSolution, floor: float = 1e-2) -> None:
    """``start``'s primal and dual point moved into the interior (:func:`solve_ocp`): x_0 = s, free inputs
    ``floor`` inside their box (or its middle, if narrower), slacks recomputed from the primal point and
    at least ``floor``, multipliers at least ``floor``."""
    x = torch.cat([qp.x0[:, None], start.x[:, 1:]], 1)
    lo, hi, free = v["lo"], v["hi"], v["free"] > 0
    width = torch.where((v["m_lo"] > 0) & (v["m_hi"] > 0), hi - lo, torch.inf)
    gap = torch.minimum(torch.full_like(width, floor), 0.5 * width)
    u = torch.where(v["m_lo"] > 0, torch.maximum(start.u, lo + gap), start.u)
    u = torch.where(v["m_hi"] > 0, torch.minimum(u, hi - gap), u)
    v.update(x=x, u=torch.where(free, u, v["u"]), pi=start.pi.clone())
    v["t_hi"] = torch.where(v["m_hi"] > 0, (hi - v["u"]).clamp(min=floor), v["t_hi"])
    v["t_lo"] = torch.where(v["m_lo"] > 0, (v["u"] - lo).clamp(min=floor), v["t_lo"])
    v["z_hi"] = v["m_hi"] * start.z_hi.clamp(min=floor)
    v["z_lo"] = v["m_lo"] * start.z_lo.clamp(min=floor)
    viol = _cx(qp.C, x[:, :-1]) + _cx(qp.D, v["u"]) - qp.e
    violN = _cx(qp.C_N, x[:, -1]) - qp.e_N
    v["sig"] = torch.maximum(start.sigma, viol).clamp(min=0.0) + floor
    v["t1"] = v["sig"] - viol
    v["sigN"] = torch.maximum(start.sigma_N, violN).clamp(min=0.0) + floor
    v["tN"] = v["sigN"] - violN
    v["lam1"], v["lam2"] = start.lam.clamp(min=floor), start.lam_s.clamp(min=floor)
    v["lamN"], v["lam2N"] = start.lam_N.clamp(min=floor), start.lam_sN.clamp(min=floor)


def _b(row: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """A per-row (B,) tensor shaped to broadcast against ``like`` (B, ...)."""
    return row.reshape(-1, *([1] * (like.dim() - 1)))


def _step(v: dict[str, torch.Tensor], d: dict[str, torch.Tensor]) -> torch.Tensor:
    """The largest step in (0, 1] that keeps every slack and multiplier nonnegative, per row."""
    alpha = v["x"].new_ones(v["x"].shape[0])
    for t, lam, mask in _pairs(v):
        m = v[mask] > 0
        alpha = torch.minimum(alpha, torch.minimum(_max_step(v[t], d[t], m), _max_step(v[lam], d[lam], m)))
    return alpha
