"""Compiled kernels of the Riccati recursion on the host (CPU float64; Numba).

:func:`torch_mpcrl.qp.riccati.riccati_factor` and :func:`~torch_mpcrl.qp.riccati.riccati_solve`
loop in Python over the N stages with small batched ``torch`` products; on the CPU their
per-call overhead costs more than the arithmetic. These kernels do the same recursion in
one call over all rows and stages: :func:`factor` the backward Riccati recursion (cost-to-go
Hessians P, gains K, Cholesky factors L of the masked R_k + B_k'P_{k+1}B_k), :func:`solve` the
backward pass of the linear terms and the forward rollout (dx, du, pi).

The factors are kept batch-last, P (N+1, n, n, B) and so on, so that every innermost loop runs
over the B rows (contiguous: it vectorises; matrices of n = 8 do not); the data (b, N, ...)
in torch's layout, b = 1 (shared by the batch) or B, are gathered stage by stage. They compute
what the torch path computes (to rounding; tests/test_riccati_host.py compares the two at
1e-10, and solve_ocp on both).
"""

from __future__ import annotations

import functools
from typing import Any

import numba
import numpy as np

__all__: list[str] = []

REGULARISATION_TRIES = 12
"""How often a stage's primal regularisation is multiplied by 100 while its factor still fails (both paths;
1e-10 (1 + max |diag|) times 100^12 covers an indefinite matrix whose negative eigenvalue is 1e14 its diagonal)."""


@numba.njit(cache=True, nogil=True)
def _gather2(src: np.ndarray, k: int, dst: np.ndarray) -> None:  # pragma: no cover
    """dst (p, q, B) := src[:, k] of src (b, N, p, q), b = 1 (broadcast) or B."""
    p, q, Bsz = dst.shape[0], dst.shape[1], dst.shape[2]
    if src.shape[0] == 1:
        for i in range(p):
            for j in range(q):
                dst[i, j, :] = src[0, k, i, j]
    else:
        for r in range(Bsz):
            for i in range(p):
                for j in range(q):
                    dst[i, j, r] = src[r, k, i, j]


@numba.njit(cache=True, nogil=True)
def _gather1(src: np.ndarray, k: int, dst: np.ndarray) -> None:  # pragma: no cover
    """dst (p, B) := src[:, k] of src (b, N, p)."""
    p, Bsz = dst.shape[0], dst.shape[1]
    if src.shape[0] == 1:
        for i in range(p):
            dst[i, :] = src[0, k, i]
    else:
        for r in range(Bsz):
            for i in range(p):
                dst[i, r] = src[r, k, i]


@numba.njit(cache=True, nogil=True)
def _chol(Re: np.ndarray, eps: np.ndarray, L: np.ndarray, d: np.ndarray, bad: np.ndarray) -> bool:  # pragma: no cover
    """Lower Cholesky factors L (m, m, B) of Re + diag(eps) (m, m, B), from the lower triangle of Re;
    False where a pivot of some row is not positive (``bad[r]`` True; that row's L is then not finite)."""
    m, Bsz = Re.shape[0], Re.shape[2]
    ok = True
    bad[:] = False
    for j in range(m):
        for r in range(Bsz):
            d[r] = Re[j, j, r] + eps[r]
        for c in range(j):
            Ljc = L[j, c]
            for r in range(Bsz):
                d[r] -= Ljc[r] * Ljc[r]
        for r in range(Bsz):
            if not d[r] > 0.0:  # also NaN
                ok = False
                bad[r] = True
        Ljj = L[j, j]
        for r in range(Bsz):
            Ljj[r] = np.sqrt(d[r]) if d[r] > 0.0 else np.nan
        for i in range(j + 1, m):
            Lij = L[i, j]
            Lij[:] = Re[i, j]
            for c in range(j):
                Lic, Ljc = L[i, c], L[j, c]
                for r in range(Bsz):
                    Lij[r] -= Lic[r] * Ljc[r]
            for r in range(Bsz):
                Lij[r] /= Ljj[r]
        for i in range(j):
            L[i, j, :] = 0.0
    return ok


@numba.njit(cache=True, nogil=True)
def _chol_solve(L: np.ndarray, X: np.ndarray) -> None:  # pragma: no cover
    """X (m, c, B) := (L L')^{-1} X per row, L (m, m, B) lower."""
    m, nc, Bsz = X.shape[0], X.shape[1], X.shape[2]
    for i in range(m):
        for c in range(i):
            Lic = L[i, c]
            for j in range(nc):
                Xi, Xc = X[i, j], X[c, j]
                for r in range(Bsz):
                    Xi[r] -= Lic[r] * Xc[r]
        Lii = L[i, i]
        for j in range(nc):
            Xi = X[i, j]
            for r in range(Bsz):
                Xi[r] /= Lii[r]
    for i in range(m - 1, -1, -1):
        for c in range(i + 1, m):
            Lci = L[c, i]
            for j in range(nc):
                Xi, Xc = X[i, j], X[c, j]
                for r in range(Bsz):
                    Xi[r] -= Lci[r] * Xc[r]
        Lii = L[i, i]
        for j in range(nc):
            Xi = X[i, j]
            for r in range(Bsz):
                Xi[r] /= Lii[r]


@numba.njit(cache=True, nogil=True)
def _matmul(
    X: np.ndarray, Y: np.ndarray, out: np.ndarray, tx: bool, add: bool, upper: bool
) -> None:  # pragma: no cover
    """out (p, q, B) (+)= X Y per row, X (p, c, B) (or X' for X (c, p, B) where ``tx``), Y (c, q, B);
    ``upper``: only the upper triangle (j >= i), then mirrored (a symmetric product)."""
    p, q, Bsz = out.shape[0], out.shape[1], out.shape[2]
    nc = Y.shape[0]
    for i in range(p):
        for j in range(i if upper else 0, q):
            o = out[i, j]
            if not add:
                o[:] = 0.0
            for c in range(nc):
                x = X[c, i] if tx else X[i, c]
                y = Y[c, j]
                for r in range(Bsz):
                    o[r] += x[r] * y[r]
    if upper:
        for i in range(p):
            for j in range(i):
                out[i, j, :] = out[j, i]


def _factor(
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
    regularised: np.ndarray,
) -> None:  # pragma: no cover
    """Backward Riccati recursion of riccati_factor on the data (b, N, ...), written batch-last into
    P (N+1, n, n, B), K (N, m, n, B) and L (N, m, m, B) (the closed-loop A_k + B_k K_k are left to
    the torch path, which needs them: the solve rolls out with A_k and B_k); ``regularised`` (B,)
    is set to 1 for the rows whose factor failed at some stage.

    Where any row's factor of a stage fails, every row of that stage is factored again with the
    primal regularisation 1e-10 (1 + max |diag|), that of the rows still failing multiplied by 100 up
    to ``REGULARISATION_TRIES`` times, as the torch path does with its batched Cholesky.
    """
    N, n, m, Bsz = Q.shape[1], Q.shape[3], R.shape[3], P.shape[3]
    a, bm = np.empty((n, n, Bsz)), np.empty((n, m, Bsz))
    Qk, Sk, Rk, f = np.empty((n, n, Bsz)), np.empty((m, n, Bsz)), np.empty((m, m, Bsz)), np.empty((m, Bsz))
    PA, PB, Se, Re = np.empty((n, n, Bsz)), np.empty((n, m, Bsz)), np.empty((m, n, Bsz)), np.empty((m, m, Bsz))
    eps, d, bad = np.zeros(Bsz), np.empty(Bsz), np.zeros(Bsz, dtype=np.bool_)
    if QN.shape[0] == 1:
        for i in range(n):
            for j in range(n):
                P[N, i, j, :] = QN[0, i, j]
    else:
        for r in range(Bsz):
            for i in range(n):
                for j in range(n):
                    P[N, i, j, r] = QN[r, i, j]
    for k in range(N - 1, -1, -1):
        _gather2(A, k, a)
        _gather2(Bm, k, bm)
        _gather2(Q, k, Qk)
        _gather2(S, k, Sk)
        _gather2(R, k, Rk)
        _gather1(free, k, f)
        Pn, Pk, Kk = P[k + 1], P[k], K[k]
        _matmul(Pn, a, PA, False, False, False)  # P A, P B
        _matmul(Pn, bm, PB, False, False, False)
        # Se = f (S + B'PA), Re = f (R + B'PB) f + diag(1 - f)
        _matmul(bm, PA, Se, True, False, False)
        _matmul(bm, PB, Re, True, False, False)
        for i in range(m):
            fi = f[i]
            for j in range(n):
                o, s = Se[i, j], Sk[i, j]
                for r in range(Bsz):
                    o[r] = fi[r] * (s[r] + o[r])
            for j in range(m):
                o, s, fj = Re[i, j], Rk[i, j], f[j]
                for r in range(Bsz):
                    o[r] = fi[r] * (s[r] + o[r]) * fj[r]
            o = Re[i, i]
            for r in range(Bsz):
                o[r] += 1.0 - fi[r]
        if not _chol(Re, eps, L[k], d, bad):
            for r in range(Bsz):
                if bad[r]:
                    regularised[r] = 1.0
            for r in range(Bsz):
                big = 0.0
                for i in range(m):
                    big = max(big, abs(Re[i, i, r]))
                eps[r] = 1e-10 * (1.0 + big)
            tries = 0
            while not _chol(Re, eps, L[k], d, bad) and tries < REGULARISATION_TRIES:
                for r in range(Bsz):
                    if bad[r]:
                        eps[r] *= 100.0
                tries += 1
            eps[:] = 0.0
        # K = -(L L')^{-1} Se
        Kk[:] = Se
        _chol_solve(L[k], Kk)
        for i in range(m):
            for j in range(n):
                o = Kk[i, j]
                for r in range(Bsz):
                    o[r] = -o[r]
        # P = sym(Q + A'PA + Se'K): A'PA is symmetric where P_{k+1} is (all but P_N = Q_N, given)
        _matmul(a, PA, Pk, True, False, k < N - 1)
        _matmul(Se, Kk, Pk, True, True, False)
        for i in range(n):
            for j in range(n):
                Pk[i, j] += Qk[i, j]
        for i in range(n):
            for j in range(i + 1, n):
                u, v = Pk[i, j], Pk[j, i]
                for r in range(Bsz):
                    h = 0.5 * (u[r] + v[r])
                    u[r] = h
                    v[r] = h


def _solve(
    P: np.ndarray,
    K: np.ndarray,
    L: np.ndarray,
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
    """riccati_solve on the factors of the factor kernel (batch-last): X (B, N+1, n), du (B, N, m),
    pi (B, N, n) in torch's layout.

    The backward pass of the linear terms p_k and feedforward terms k_k, then the forward rollout
    du_k = K_k dx_k + k_k, dx_{k+1} = A_k dx_k + B_k du_k + b_k, pi_k = P_{k+1} dx_{k+1} + p_{k+1}.
    """
    N, n, m, Bsz = K.shape[0], K.shape[2], K.shape[1], K.shape[3]
    a, bm = np.empty((n, n, Bsz)), np.empty((n, m, Bsz))
    bk, qk, rk, f = np.empty((n, Bsz)), np.empty((n, Bsz)), np.empty((m, Bsz)), np.empty((m, Bsz))
    p = np.empty((N + 1, n, Bsz))  # p_k, p_N = q_N
    kk = np.empty((N, m, 1, Bsz))
    w, x, xn, u = np.empty((n, Bsz)), np.empty((n, Bsz)), np.empty((n, Bsz)), np.empty((m, Bsz))
    for r in range(Bsz):
        ir = r if qN.shape[0] > 1 else 0
        for i in range(n):
            p[N, i, r] = qN[ir, i]
    for k in range(N - 1, -1, -1):
        _gather2(A, k, a)
        _gather2(Bm, k, bm)
        _gather1(b, k, bk)
        _gather1(q, k, qk)
        _gather1(r_, k, rk)
        _gather1(free, k, f)
        Pn, Kk, pn, ge = P[k + 1], K[k], p[k + 1], kk[k]
        for i in range(n):  # w = P_{k+1} b_k + p_{k+1}
            o = w[i]
            o[:] = pn[i]
            for c in range(n):
                y, z = Pn[i, c], bk[c]
                for s in range(Bsz):
                    o[s] += y[s] * z[s]
        for i in range(m):  # ge = f (r_k + B'w)
            o = ge[i, 0]
            o[:] = 0.0
            for c in range(n):
                y, z = bm[c, i], w[c]
                for s in range(Bsz):
                    o[s] += y[s] * z[s]
            fi, ri = f[i], rk[i]
            for s in range(Bsz):
                o[s] = fi[s] * (ri[s] + o[s])
        for i in range(n):  # p_k = q_k + A'w + K'ge
            o = p[k, i]
            o[:] = qk[i]
            for c in range(n):
                y, z = a[c, i], w[c]
                for s in range(Bsz):
                    o[s] += y[s] * z[s]
            for c in range(m):
                y, z = Kk[c, i], ge[c, 0]
                for s in range(Bsz):
                    o[s] += y[s] * z[s]
        _chol_solve(L[k], ge)  # k_k = -(L L')^{-1} ge
        for i in range(m):
            o = ge[i, 0]
            for s in range(Bsz):
                o[s] = -o[s]
    x[:] = 0.0
    for r in range(Bsz):
        for i in range(n):
            X[r, 0, i] = 0.0
    for k in range(N):
        _gather2(A, k, a)
        _gather2(Bm, k, bm)
        _gather1(b, k, bk)
        Kk, Pn = K[k], P[k + 1]
        for i in range(m):  # du_k = K_k dx_k + k_k
            o = u[i]
            o[:] = kk[k, i, 0]
            for c in range(n):
                y, z = Kk[i, c], x[c]
                for s in range(Bsz):
                    o[s] += y[s] * z[s]
            for s in range(Bsz):
                du[s, k, i] = o[s]
        for i in range(n):  # dx_{k+1}
            o = xn[i]
            o[:] = bk[i]
            for c in range(n):
                y, z = a[i, c], x[c]
                for s in range(Bsz):
                    o[s] += y[s] * z[s]
            for c in range(m):
                y, z = bm[i, c], u[c]
                for s in range(Bsz):
                    o[s] += y[s] * z[s]
        x[:] = xn
        for i in range(n):  # pi_k
            o = w[i]
            o[:] = p[k + 1, i]
            for c in range(n):
                y, z = Pn[i, c], x[c]
                for s in range(Bsz):
                    o[s] += y[s] * z[s]
        for s in range(Bsz):
            for i in range(n):
                X[s, k + 1, i] = x[i, s]
                pi[s, k, i] = w[i, s]


@functools.cache
def kernels() -> tuple[Any, Any]:
    """(factor, solve) compiled on first use for their one signature: the data (b, N, ...) of any
    strides (transposed, broadcast: the QP data often are, and a copy to C order costs more than
    gathering them stage by stage), the factors and outputs C-contiguous."""
    f8 = numba.float64
    data4, data3, data2 = f8[:, :, :, :], f8[:, :, :], f8[:, :]
    out4, out3 = f8[:, :, :, ::1], f8[:, :, ::1]
    factor_sig = numba.void(data4, data4, data4, data4, data4, data3, data3, out4, out4, out4, f8[::1])
    solve_sig = numba.void(out4, out4, out4, data4, data4, data3, data3, data2, data3, data3, out3, out3, out3)
    jit = functools.partial(numba.njit, cache=True, nogil=True)
    return jit(factor_sig)(_factor), jit(solve_sig)(_solve)
