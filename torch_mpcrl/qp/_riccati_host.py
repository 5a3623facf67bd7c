"""Compiled kernels of the Riccati recursion on the host (CPU float64; Numba).

:func:`torch_mpcrl.qp.riccati.riccati_factor` and :func:`~torch_mpcrl.qp.riccati.riccati_solve`
loop in Python over the N stages with small batched ``torch`` products; on the CPU their
per-call overhead costs more than the arithmetic. These kernels do the same recursion in
one call over all rows and stages: :func:`factor` the backward Riccati recursion (cost-to-go
Hessians P, gains K, Cholesky factors L of the masked R_k + B_k'P_{k+1}B_k and closed-loop
matrices A_k + B_k K_k), :func:`solve` the backward pass of the linear terms and the forward
rollout (dx, du, pi). Every input has a leading dimension 1 (shared by the batch) or B. They
compute what the torch path computes (to rounding; tests/test_riccati_host.py compares the
two at 1e-10, and solve_ocp on both).
"""

from __future__ import annotations

import numba
import numpy as np

__all__: list[str] = []


@numba.njit(cache=True, nogil=True)
def _chol(M: np.ndarray, L: np.ndarray, eps: float) -> bool:  # pragma: no cover
    """Lower Cholesky factor of M + eps I (m, m) into L; False where a pivot is not positive
    (as LAPACK's potrf: the rest of L is then left as it is)."""
    m = M.shape[0]
    for j in range(m):
        d = M[j, j] + eps
        for c in range(j):
            d -= L[j, c] * L[j, c]
        if not d > 0.0:  # also NaN
            return False
        d = np.sqrt(d)
        L[j, j] = d
        for i in range(j + 1, m):
            s = M[i, j]
            for c in range(j):
                s -= L[i, c] * L[j, c]
            L[i, j] = s / d
        for i in range(j):
            L[i, j] = 0.0
    return True


@numba.njit(cache=True, nogil=True)
def _chol_solve(L: np.ndarray, x: np.ndarray) -> None:  # pragma: no cover
    """x (m,) := (L L')^{-1} x in place."""
    m = L.shape[0]
    for i in range(m):
        s = x[i]
        for c in range(i):
            s -= L[i, c] * x[c]
        x[i] = s / L[i, i]
    for i in range(m - 1, -1, -1):
        s = x[i]
        for c in range(i + 1, m):
            s -= L[c, i] * x[c]
        x[i] = s / L[i, i]


@numba.njit(cache=True, nogil=True)
def factor(
    A: np.ndarray,
    Bm: np.ndarray,
    Q: np.ndarray,
    S: np.ndarray,
    R: np.ndarray,
    QN: np.ndarray,
    free: np.ndarray,
    P: np.ndarray,
    K: np.ndarray,
    L: np.ndarray,
    Acl: np.ndarray,
) -> None:  # pragma: no cover
    """Backward Riccati recursion of riccati_factor, written into P (B, N+1, n, n), K (B, N, m, n),
    L (B, N, m, m) and Acl (B, N, n, n).

    Stage by stage over all rows: where any row's factor of a stage fails, every row of that
    stage is factored again with the primal regularisation 1e-10 (1 + max |diag|), as the torch
    path does with its batched Cholesky.
    """
    Bsz, N, n, m = P.shape[0], Q.shape[1], Q.shape[3], R.shape[3]
    Re = np.empty((Bsz, m, m))
    Se = np.empty((Bsz, m, n))
    Mxx = np.empty((Bsz, n, n))
    PA = np.empty((n, n))
    PB = np.empty((n, m))
    for r in range(Bsz):
        iq = r if QN.shape[0] > 1 else 0
        for i in range(n):
            for j in range(n):
                P[r, N, i, j] = QN[iq, i, j]
    for k in range(N - 1, -1, -1):
        failed = False
        for r in range(Bsz):
            a = A[r if A.shape[0] > 1 else 0, k]
            bm = Bm[r if Bm.shape[0] > 1 else 0, k]
            f = free[r if free.shape[0] > 1 else 0, k]
            Rk = R[r if R.shape[0] > 1 else 0, k]
            Sk = S[r if S.shape[0] > 1 else 0, k]
            Pn = P[r, k + 1]
            # inner loops over contiguous rows (they vectorise): PA = P A, PB = P B, then
            # Mxx = A'PA, Se = f (S + B'PA), Re = f (R + B'PB) f + diag(1 - f)
            PA[:] = 0.0
            PB[:] = 0.0
            for i in range(n):
                for c in range(n):
                    pic = Pn[i, c]
                    for j in range(n):
                        PA[i, j] += pic * a[c, j]
                    for j in range(m):
                        PB[i, j] += pic * bm[c, j]
            Mr, Sr, Rr = Mxx[r], Se[r], Re[r]
            Mr[:] = 0.0
            Sr[:] = 0.0
            Rr[:] = 0.0
            for c in range(n):
                for i in range(n):
                    aci = a[c, i]
                    for j in range(n):
                        Mr[i, j] += aci * PA[c, j]
                for i in range(m):
                    bci = bm[c, i]
                    for j in range(n):
                        Sr[i, j] += bci * PA[c, j]
                    for j in range(m):
                        Rr[i, j] += bci * PB[c, j]
            for i in range(m):
                for j in range(n):
                    Sr[i, j] = f[i] * (Sk[i, j] + Sr[i, j])
                for j in range(m):
                    Rr[i, j] = f[i] * (Rk[i, j] + Rr[i, j]) * f[j]
                Rr[i, i] += 1.0 - f[i]
            if not failed and not _chol(Re[r], L[r, k], 0.0):
                failed = True
        if failed:
            for r in range(Bsz):
                big = 0.0
                for i in range(m):
                    big = max(big, abs(Re[r, i, i]))
                _chol(Re[r], L[r, k], 1e-10 * (1.0 + big))
        for r in range(Bsz):
            a = A[r if A.shape[0] > 1 else 0, k]
            bm = Bm[r if Bm.shape[0] > 1 else 0, k]
            Qk = Q[r if Q.shape[0] > 1 else 0, k]
            Lk = L[r, k]
            Kk = K[r, k]
            Sr = Se[r]
            # K = -(L L')^{-1} Se, the triangular solves on whole rows
            for i in range(m):
                for j in range(n):
                    Kk[i, j] = Sr[i, j]
                for c in range(i):
                    lic = Lk[i, c]
                    for j in range(n):
                        Kk[i, j] -= lic * Kk[c, j]
                d = Lk[i, i]
                for j in range(n):
                    Kk[i, j] /= d
            for i in range(m - 1, -1, -1):
                for c in range(i + 1, m):
                    lci = Lk[c, i]
                    for j in range(n):
                        Kk[i, j] -= lci * Kk[c, j]
                d = Lk[i, i]
                for j in range(n):
                    Kk[i, j] /= d
            for i in range(m):
                for j in range(n):
                    Kk[i, j] = -Kk[i, j]
            # P = sym(Q + Mxx + Se'K), Acl = A + B K
            Pk = P[r, k]
            Mr = Mxx[r]
            for i in range(n):
                for j in range(n):
                    Pk[i, j] = Qk[i, j] + Mr[i, j]
            for c in range(m):
                for i in range(n):
                    sci = Sr[c, i]
                    for j in range(n):
                        Pk[i, j] += sci * Kk[c, j]
            for i in range(n):
                for j in range(i + 1, n):
                    h = 0.5 * (Pk[i, j] + Pk[j, i])
                    Pk[i, j] = h
                    Pk[j, i] = h
            Ak = Acl[r, k]
            for i in range(n):
                for j in range(n):
                    Ak[i, j] = a[i, j]
                for c in range(m):
                    bic = bm[i, c]
                    for j in range(n):
                        Ak[i, j] += bic * Kk[c, j]


@numba.njit(cache=True, nogil=True)
def solve(
    P: np.ndarray,
    K: np.ndarray,
    L: np.ndarray,
    Acl: np.ndarray,
    A: np.ndarray,
    Bm: np.ndarray,
    q: np.ndarray,
    r_: np.ndarray,
    qN: np.ndarray,
    b: np.ndarray,
    free: np.ndarray,
    X: np.ndarray,
    du: np.ndarray,
    pi: np.ndarray,
) -> None:  # pragma: no cover
    """riccati_solve on the factors of :func:`factor`: X (B, N+1, n), du (B, N, m), pi (B, N, n).

    Per row, the backward pass of the linear terms p_k (kept in pi: pi_k = P_{k+1} dx_{k+1} +
    p_{k+1}) and feedforward terms k_k (kept in du), then the forward rollout.
    """
    Bsz, N, n, m = X.shape[0], q.shape[1], q.shape[2], r_.shape[2]
    p = np.empty(n)
    w = np.empty(n)
    ge = np.empty(m)
    for r in range(Bsz):
        jr = r if P.shape[0] > 1 else 0  # the factors' row
        iq = r if qN.shape[0] > 1 else 0
        for i in range(n):
            p[i] = qN[iq, i]
        for k in range(N - 1, -1, -1):
            a = A[r if A.shape[0] > 1 else 0, k]
            bm = Bm[r if Bm.shape[0] > 1 else 0, k]
            bk = b[r if b.shape[0] > 1 else 0, k]
            f = free[r if free.shape[0] > 1 else 0, k]
            qk = q[r if q.shape[0] > 1 else 0, k]
            rk = r_[r if r_.shape[0] > 1 else 0, k]
            Pn = P[jr, k + 1]
            for i in range(n):
                pi[r, k, i] = p[i]  # p_{k+1}, the costate's offset
                s = p[i]
                for c in range(n):
                    s += Pn[i, c] * bk[c]
                w[i] = s
            for i in range(m):
                s = 0.0
                for c in range(n):
                    s += bm[c, i] * w[c]
                ge[i] = f[i] * (rk[i] + s)
            Kk = K[jr, k]
            for i in range(n):
                s = qk[i]
                for c in range(n):
                    s += a[c, i] * w[c]
                for c in range(m):
                    s += Kk[c, i] * ge[c]
                p[i] = s
            _chol_solve(L[jr, k], ge)
            for i in range(m):
                du[r, k, i] = -ge[i]
        for i in range(n):
            X[r, 0, i] = 0.0
        for k in range(N):
            bm = Bm[r if Bm.shape[0] > 1 else 0, k]
            bk = b[r if b.shape[0] > 1 else 0, k]
            Ak = Acl[jr, k]
            Kk = K[jr, k]
            x = X[r, k]
            for i in range(m):
                s = du[r, k, i]
                for c in range(n):
                    s += Kk[i, c] * x[c]
                ge[i] = s
            for i in range(n):
                s = bk[i]
                for c in range(m):
                    s += bm[i, c] * du[r, k, c]  # the feedforward k_k: drift B_k k_k + b_k
                for c in range(n):
                    s += Ak[i, c] * x[c]
                X[r, k + 1, i] = s
            for i in range(m):
                du[r, k, i] = ge[i]
            Pn = P[jr, k + 1]
            for i in range(n):
                s = pi[r, k, i]
                for c in range(n):
                    s += Pn[i, c] * X[r, k + 1, c]
                pi[r, k, i] = s
