"""The stage-wise (OCP-structured) QP and the Riccati recursion of its Newton / KKT system.

Per batch row and stage k < N the QP (the MPC (5) of the paper in its sparse form)

    min  sum_k 1/2 [x_k; u_k]' [[Q_k, S_k'], [S_k, R_k]] [x_k; u_k] + q_k'x_k + r_k'u_k + psi'sigma_k
         + 1/2 x_N' Q_N x_N + q_N'x_N + psi_N'sigma_N                                       (5a)
    s.t. x_0 = s,  x_{k+1} = A_k x_k + B_k u_k + c_k                                        (5b)
         C_k x_k + D_k u_k <= e_k + sigma_k,  C_N x_N <= e_N + sigma_N                      (5c)
         sigma >= 0,  u_lo_k <= u_k <= u_hi_k                                               (5d)

(:class:`OCPQP`; a component with ``u_lo == u_hi`` is fixed, which gives u_0 = a of (7)), solved
by the interior point of :mod:`torch_mpcrl.qp.ocp_interior` (:func:`~torch_mpcrl.qp.solve_ocp`).
Its Newton steps, and the exact solves of :mod:`torch_mpcrl.qp.ocp_kkt` (polish, the
implicit-function derivative), are equality-constrained QPs in (dx, du) solved here by a backward
Riccati recursion and a forward rollout (:func:`riccati_factor`, :func:`riccati_solve`): O(N) in
the horizon, batched over rows with ``torch.linalg`` (Cholesky factors of (B, m, m) matrices), on
any device; on the CPU in float64 outside autograd the two run as compiled kernels instead
(:mod:`torch_mpcrl.qp._riccati_host`, the same recursion in one call, the per-stage torch calls'
overhead gone). The costates of the recursion are the model's multipliers.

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

__all__ = ["OCPQP", "OCPSolution", "RiccatiFactors", "riccati_factor", "riccati_solve"]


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

    def rows(self, idx: torch.Tensor) -> OCPQP:
        """The QP of the batch rows ``idx`` (indices, (k,)): the per-row tensors indexed, those shared by
        the batch (leading dimension 1, psi, psi_N, constant C, D, C_N) kept."""
        Bsz = self.x0.shape[0]

        def per_row(name: str, t: torch.Tensor) -> bool:
            constant = name in ("psi", "psi_N") or (name in ("C", "D", "C_N") and t.dim() == 2)
            return not constant and t.shape[0] == Bsz

        return OCPQP(*(t[idx] if per_row(name, t) else t for name, t in zip(OCPQP._fields, self, strict=True)))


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

    def rows(self, idx: torch.Tensor) -> OCPSolution:
        """The solution of the batch rows ``idx`` (indices, (k,))."""
        status = [self.status[i] for i in idx.tolist()]
        return OCPSolution(*(t[idx] for t in self[:-2]), status, self.iterations)  # type: ignore[arg-type, call-arg]

    def with_rows(self, rows: torch.Tensor, sub: OCPSolution) -> OCPSolution:
        """This solution with its ``rows`` (indices, (k,)) replaced by those of ``sub`` (k rows, e.g. a
        retry of them); the iterations are both solves'."""
        fields = [t.index_copy(0, rows, t2) for t, t2 in zip(self[:-2], sub[:-2], strict=True)]
        status = list(self.status)
        for j, i in enumerate(rows.tolist()):
            status[i] = sub.status[j]
        return OCPSolution(*fields, status, self.iterations + sub.iterations)  # type: ignore[arg-type, call-arg]


def _mv(M: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """M v per row; a matrix shared by the batch (M (1, r, c), v (B, c)) as one product, and one
    shared per stage (M (1, N, r, c), v (B, N, c)) as N products (a broadcast batched matrix-vector
    product costs twice that on the CPU)."""
    if M.shape[0] == 1 and v.shape[0] > 1 and v.dim() == M.dim() - 1:
        if v.dim() == 2:
            return v @ M[0].mT
        if v.dim() == 3:
            return (v.transpose(0, 1) @ M[0].mT).transpose(0, 1)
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
    #: (B,) True where some stage's factor needed the primal regularisation: the masked
    #: R_k + B_k'P_{k+1}B_k not positive definite, so the QP is not strictly convex on its model
    regularised: torch.Tensor | None = None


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
    if t.requires_grad:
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
    factor fails gets a primal regularisation 1e-10 (1 + max |diag|), multiplied by 100 while it
    still fails (at most ``REGULARISATION_TRIES`` times; ``regularised`` says which rows). With R_k
    positive definite, which the MPC
    checks, a factor fails only by rounding: interior-point barrier weights of 1e22 made a stage's
    R_k + B_k'P B_k indefinite in one row of the 1000-problem sweep (benchmarks/ocp_sweep.py).
    """
    AB = torch.cat([A, Bm], -1)
    if _on_host(A, Bm, Q, S, R, QN, free):
        Bsz, N, n, m = _batch(A, Bm, Q, S, R, QN, free), Q.shape[1], Q.shape[-1], R.shape[-1]
        P = torch.empty(N + 1, n, n, Bsz, dtype=Q.dtype)
        K = torch.empty(N, m, n, Bsz, dtype=Q.dtype)
        L = torch.empty(N, m, m, Bsz, dtype=Q.dtype)
        reg = torch.zeros(Bsz, dtype=Q.dtype)
        factor, _ = _riccati_host.kernels()
        factor(
            _np(A), _np(Bm), _np(Q), _np(S), _np(R), _np(QN), _np(free), P.numpy(), K.numpy(), L.numpy(), reg.numpy()
        )  # fmt: skip
        Pt, Kt, Lt = (t.permute(3, 0, 1, 2) for t in (P, K, L))
        return RiccatiFactors(Pt, Kt, list(Lt.unbind(1)), _ClosedLoop(A, Bm, Kt), AB, (P, K, L), reg > 0)
    return _factor_torch(A, Bm, Q, S, R, QN, free, AB)


def _factor_torch(
    A: torch.Tensor, Bm: torch.Tensor, Q: torch.Tensor, S: torch.Tensor, R: torch.Tensor, QN: torch.Tensor,
    free: torch.Tensor, AB: torch.Tensor,
) -> RiccatiFactors:  # fmt: skip
    """:func:`riccati_factor` in torch (any device, differentiable)."""
    N, n = Q.shape[1], Q.shape[-1]
    P = QN
    Ps, Ks, Ls, Acl = [P] * (N + 1), [P] * N, [P] * N, [P] * N
    regularised = torch.zeros(_batch(A, Bm, Q, S, R, QN, free), dtype=torch.bool, device=Q.device)
    for k in range(N - 1, -1, -1):
        ABk, Mk = AB[:, k], free[:, k]
        M = _lmul(ABk.mT, _rmul(P, ABk))  # [[A'PA, A'PB], [B'PA, B'PB]]
        Re = R[:, k] + M[..., n:, n:]
        Se = Mk[..., :, None] * (S[:, k] + M[..., n:, :n])
        Re = Mk[..., :, None] * Re * Mk[..., None, :] + torch.diag_embed(1.0 - Mk)
        L, info = torch.linalg.cholesky_ex(Re)
        regularised = regularised | (info != 0)
        if bool((info != 0).any()):
            eps = 1e-10 * (1.0 + Re.diagonal(dim1=-2, dim2=-1).abs().amax(-1))
            eye = torch.eye(Re.shape[-1], dtype=Re.dtype, device=Re.device)
            L, info = torch.linalg.cholesky_ex(Re + eps[:, None, None] * eye)
            for _ in range(_riccati_host.REGULARISATION_TRIES):  # an indefinite Re: more, on the failing rows
                if not bool((info != 0).any()):
                    break
                eps = torch.where(info != 0, 100.0 * eps, eps)
                L, info = torch.linalg.cholesky_ex(Re + eps[:, None, None] * eye)
        K = -torch.cholesky_solve(Se, L)
        P = Q[:, k] + M[..., :n, :n] + Se.mT @ K
        P = 0.5 * (P + P.mT)
        Ps[k], Ks[k], Ls[k], Acl[k] = P, K, L, A[:, k] + _lmul(Bm[:, k], K)
    return RiccatiFactors(torch.stack(Ps, 1), torch.stack(Ks, 1), Ls, Acl, AB, None, regularised)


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
