"""Compiled kernels of the interior point's elementwise work on the host (CPU float64; Numba).

:func:`torch_mpcrl.qp.solve_ocp` keeps the slacks, multipliers and masks of its inequality families
packed side by side, (B, K) tensors T, L, M (:func:`torch_mpcrl.qp.ocp_interior._pack`); its stage
products (H_k [x; u], [A B][x; u], [A B]'pi) and the Riccati recursion stay batched matmuls and the
kernels of :mod:`torch_mpcrl.qp._riccati_host`. What is left per iteration is many small torch
operations on (B, N, .) tensors, done here in one pass over the rows each: :func:`_resid` the residuals
and the convergence test's terms (``ocp_interior._residuals``), :func:`_pre` and :func:`_post` the Newton
step's elimination of slacks and multipliers before the Riccati solve and their recovery after it
(``ocp_interior._newton``), :func:`_step` the ratio test and the mean complementarity at the step
(``_max_step``, ``_mu``), :func:`_update` the step of the rows not yet done (``ocp_interior._update``).
They compute what the torch path computes, to rounding (sums in another order):
tests/test_ocp_interior_host.py compares the two (``ocp_interior._HOST = False``), kernel by kernel and
through solve_ocp.
"""

from __future__ import annotations

import functools
from typing import Any

import numba
import numpy as np

__all__: list[str] = []


def _step(
    T: np.ndarray, L: np.ndarray, dT: np.ndarray, dL: np.ndarray, M: np.ndarray, alpha: np.ndarray,
    mu: np.ndarray, with_mu: bool,
) -> None:  # pragma: no cover  # fmt: skip
    """alpha (B,) := the largest step in (0, 1] per row with T + alpha dT >= 0 and L + alpha dL >= 0
    where M > 0 (NaN where a ratio is NaN, as torch's max propagates it); where ``with_mu``, mu (B,) :=
    the mean complementarity sum(M (T + alpha dT)(L + alpha dL)) / max(sum(M), 1) at that step."""
    Bsz, K = T.shape[0], T.shape[1]
    for r in range(Bsz):
        a = 1.0
        nan = False
        for j in range(K):  # branch-free (selects): the signs of the steps are unpredictable
            on = M[r, j] > 0.0
            d = dT[r, j]
            q = -T[r, j] / min(d, -1e-300)
            q = q if on and d < 0.0 else 1.0
            nan |= q != q
            a = q if q < a else a
            d = dL[r, j]
            q = -L[r, j] / min(d, -1e-300)
            q = q if on and d < 0.0 else 1.0
            nan |= q != q
            a = q if q < a else a
        alpha[r] = np.nan if nan else a
        if with_mu:
            a = alpha[r]
            s, c = 0.0, 0.0
            for j in range(K):
                m = M[r, j]
                s += m * (T[r, j] + a * dT[r, j]) * (L[r, j] + a * dL[r, j])
                c += m
            mu[r] = s / max(c, 1.0)


def _pre(
    T: np.ndarray, L: np.ndarray, M: np.ndarray, W: np.ndarray, rc: np.ndarray, p_hi: np.ndarray,
    p_lo: np.ndarray, p1: np.ndarray, pN: np.ndarray, gx: np.ndarray, gu: np.ndarray, gN: np.ndarray,
    free: np.ndarray, C: np.ndarray, D: np.ndarray, CN: np.ndarray, psi: np.ndarray, psiN: np.ndarray,
    VV: np.ndarray, qt: np.ndarray, rt: np.ndarray, qNt: np.ndarray, gs: np.ndarray, gsN: np.ndarray,
) -> None:  # pragma: no cover  # fmt: skip
    """The Newton step's elimination before the Riccati solve (``ocp_interior._newton``): VV (B, K) :=
    M (L r_p - rc) / T per family, gs (B, N, n_c), gsN (B, n_cN) the eliminated sigma-stationarity, and
    the right-hand sides qt (B, N, n), rt (B, N, m) (masked by ``free``), qNt (B, n). The packed layout
    is that of ``ocp_interior._pack``: [t_hi (N m), t_lo (N m), t1 (N n_c), sig (N n_c), tN (n_cN), sigN].
    C (b, N, n_c, n), D (b, N, n_c, m), CN (b, n_cN, n), b = 1 (shared) or B."""
    Bsz, N, m = free.shape[0], free.shape[1], free.shape[2]
    n, nc, ncN = gx.shape[2], p1.shape[2], pN.shape[1]
    olo, o1 = N * m, 2 * N * m
    os_ = o1 + N * nc
    oN = os_ + N * nc
    osN = oN + ncN
    coef, coefN = np.empty(nc), np.empty(ncN)
    for r in range(Bsz):
        rC, rD, rN = min(r, C.shape[0] - 1), min(r, D.shape[0] - 1), min(r, CN.shape[0] - 1)
        for k in range(N):
            for i in range(m):
                j = k * m + i
                VV[r, j] = M[r, j] * (L[r, j] * p_hi[r, k, i] - rc[r, j]) / T[r, j]
                j = olo + k * m + i
                VV[r, j] = M[r, j] * (L[r, j] * p_lo[r, k, i] - rc[r, j]) / T[r, j]
            for c in range(nc):
                j1, js = o1 + k * nc + c, os_ + k * nc + c
                VV[r, j1] = M[r, j1] * (L[r, j1] * p1[r, k, c] - rc[r, j1]) / T[r, j1]
                VV[r, js] = M[r, js] * (L[r, js] * 0.0 - rc[r, js]) / T[r, js]
                l1, ls = L[r, j1] + VV[r, j1], L[r, js] + VV[r, js]
                g = psi[c] - l1 - ls
                gs[r, k, c] = g
                coef[c] = M[r, j1] * (l1 + W[r, j1] * g / (W[r, j1] + W[r, js]))
            for j in range(n):
                t = 0.0
                for c in range(nc):
                    t += coef[c] * C[rC, k, c, j]
                qt[r, k, j] = gx[r, k, j] + t
            for i in range(m):
                t = 0.0
                for c in range(nc):
                    t += coef[c] * D[rD, k, c, i]
                jh, jl = k * m + i, olo + k * m + i
                rt[r, k, i] = (gu[r, k, i] + t + (L[r, jh] + VV[r, jh]) - (L[r, jl] + VV[r, jl])) * free[r, k, i]
        for c in range(ncN):
            j1, js = oN + c, osN + c
            VV[r, j1] = M[r, j1] * (L[r, j1] * pN[r, c] - rc[r, j1]) / T[r, j1]
            VV[r, js] = M[r, js] * (L[r, js] * 0.0 - rc[r, js]) / T[r, js]
            l1, ls = L[r, j1] + VV[r, j1], L[r, js] + VV[r, js]
            g = psiN[c] - l1 - ls
            gsN[r, c] = g
            coefN[c] = M[r, j1] * (l1 + W[r, j1] * g / (W[r, j1] + W[r, js]))
        for j in range(n):
            t = 0.0
            for c in range(ncN):
                t += coefN[c] * CN[rN, c, j]
            qNt[r, j] = gN[r, j] + t


def _post(
    M: np.ndarray, W: np.ndarray, VV: np.ndarray, p_hi: np.ndarray, p_lo: np.ndarray, p1: np.ndarray,
    pN: np.ndarray, gs: np.ndarray, gsN: np.ndarray, dx: np.ndarray, du: np.ndarray, C: np.ndarray,
    D: np.ndarray, CN: np.ndarray, dT: np.ndarray, dL: np.ndarray,
) -> None:  # pragma: no cover  # fmt: skip
    """The Newton step's recovery after the Riccati solve (``ocp_interior._newton``): with each family's
    step G of its constraint value (du, -du, a - dsigma, -dsigma with a = C dx + D du, and the terminal
    ones), dT := M (-r_p - G) and dL := M (VV + W G), packed (B, K) as in :func:`_pre`."""
    Bsz, N, m = du.shape[0], du.shape[1], du.shape[2]
    n, nc, ncN = dx.shape[2], p1.shape[2], pN.shape[1]
    olo, o1 = N * m, 2 * N * m
    os_ = o1 + N * nc
    oN = os_ + N * nc
    osN = oN + ncN
    for r in range(Bsz):
        rC, rD, rN = min(r, C.shape[0] - 1), min(r, D.shape[0] - 1), min(r, CN.shape[0] - 1)
        for k in range(N):
            for i in range(m):
                j, g = k * m + i, du[r, k, i]
                dT[r, j] = M[r, j] * (-p_hi[r, k, i] - g)
                dL[r, j] = M[r, j] * (VV[r, j] + W[r, j] * g)
                j = olo + k * m + i
                dT[r, j] = M[r, j] * (-p_lo[r, k, i] + g)
                dL[r, j] = M[r, j] * (VV[r, j] - W[r, j] * g)
            for c in range(nc):
                ax, au = 0.0, 0.0
                for j in range(n):
                    ax += C[rC, k, c, j] * dx[r, k, j]
                for i in range(m):
                    au += D[rD, k, c, i] * du[r, k, i]
                a = ax + au
                j1, js = o1 + k * nc + c, os_ + k * nc + c
                dsig = M[r, j1] * (W[r, j1] * a - gs[r, k, c]) / (W[r, j1] + W[r, js])
                g = a - dsig
                dT[r, j1] = M[r, j1] * (-p1[r, k, c] - g)
                dL[r, j1] = M[r, j1] * (VV[r, j1] + W[r, j1] * g)
                dT[r, js] = M[r, js] * dsig
                dL[r, js] = M[r, js] * (VV[r, js] - W[r, js] * dsig)
        for c in range(ncN):
            a = 0.0
            for j in range(n):
                a += CN[rN, c, j] * dx[r, N, j]
            j1, js = oN + c, osN + c
            dsig = M[r, j1] * (W[r, j1] * a - gsN[r, c]) / (W[r, j1] + W[r, js])
            g = a - dsig
            dT[r, j1] = M[r, j1] * (-pN[r, c] - g)
            dL[r, j1] = M[r, j1] * (VV[r, j1] + W[r, j1] * g)
            dT[r, js] = M[r, js] * dsig
            dL[r, js] = M[r, js] * (VV[r, js] - W[r, js] * dsig)


@numba.njit(cache=True, nogil=True)
def _amax(cur: float, a: float) -> float:  # pragma: no cover
    """max(cur, |a|), NaN once either is (as torch's amax)."""
    a = abs(a)
    if cur != cur:
        return cur
    return a if a != a or a > cur else cur


def _resid(
    x: np.ndarray, u: np.ndarray, pi: np.ndarray, gx: np.ndarray, gu: np.ndarray, gN: np.ndarray,
    ABz: np.ndarray, c: np.ndarray, abp: np.ndarray, T: np.ndarray, L: np.ndarray, M: np.ndarray,
    lo: np.ndarray, hi: np.ndarray, free: np.ndarray, C: np.ndarray, D: np.ndarray, CN: np.ndarray,
    e: np.ndarray, eN: np.ndarray, psi: np.ndarray, psiN: np.ndarray, dyn: np.ndarray, p_hi: np.ndarray,
    p_lo: np.ndarray, p1: np.ndarray, pN: np.ndarray, stats: np.ndarray,
) -> None:  # pragma: no cover  # fmt: skip
    """The residuals of ``ocp_interior._residuals`` after its stage products (gx, gu = the objective's
    gradients, gN, ABz = [A B][x; u], abp = [A'pi; B'pi]): the model's dyn (B, N, n), the inequalities'
    p_hi, p_lo (B, N, m), p1 (B, N, n_c), pN (B, n_cN), and per row stats (B, 4): the largest masked primal
    residual, the largest dual residual, the largest |x|, |u|, |sigma| and the largest |gx|, |gu|, |gN|,
    |pi| (the convergence test's terms). Slacks and multipliers packed as in :func:`_pre`."""
    Bsz, N, m = u.shape[0], u.shape[1], u.shape[2]
    n, nc, ncN = x.shape[2], p1.shape[2], pN.shape[1]
    olo, o1 = N * m, 2 * N * m
    os_ = o1 + N * nc
    oN = os_ + N * nc
    osN = oN + ncN
    for r in range(Bsz):
        rc_, rC, rD = min(r, c.shape[0] - 1), min(r, C.shape[0] - 1), min(r, D.shape[0] - 1)
        rN = min(r, CN.shape[0] - 1)
        re, reN = min(r, e.shape[0] - 1), min(r, eN.shape[0] - 1)
        prim, dual, sp, sd = 0.0, 0.0, 0.0, 0.0
        for j in range(n):
            sp = _amax(sp, x[r, 0, j])
            sp = _amax(sp, x[r, N, j])
            sd = _amax(sd, gN[r, j])
        for k in range(N):
            for j in range(n):
                d = ABz[r, k, j] + c[rc_, k, j] - x[r, k + 1, j]
                dyn[r, k, j] = d
                prim = _amax(prim, d)
                if k > 0:
                    sp = _amax(sp, x[r, k, j])
                sd = _amax(sd, gx[r, k, j])
                sd = _amax(sd, pi[r, k, j])
            for i in range(m):
                jh, jl = k * m + i, olo + k * m + i
                ph = u[r, k, i] - hi[r, k, i] + T[r, jh]
                pl = lo[r, k, i] - u[r, k, i] + T[r, jl]
                p_hi[r, k, i], p_lo[r, k, i] = ph, pl
                prim = _amax(prim, ph * M[r, jh])
                prim = _amax(prim, pl * M[r, jl])
                sp = _amax(sp, u[r, k, i])
                sd = _amax(sd, gu[r, k, i])
                t = 0.0
                for cc in range(nc):
                    t += L[r, o1 + k * nc + cc] * D[rD, k, cc, i]
                dual = _amax(dual, free[r, k, i] * (gu[r, k, i] + abp[r, k, n + i] + t + L[r, jh] - L[r, jl]))
            for cc in range(nc):
                j1, js = o1 + k * nc + cc, os_ + k * nc + cc
                ax, au = 0.0, 0.0
                for j in range(n):
                    ax += C[rC, k, cc, j] * x[r, k, j]
                for i in range(m):
                    au += D[rD, k, cc, i] * u[r, k, i]
                p = ax + au - T[r, js] + T[r, j1] - e[re, k, cc]
                p1[r, k, cc] = p
                prim = _amax(prim, p * M[r, j1])
                sp = _amax(sp, T[r, js])
                dual = _amax(dual, psi[cc] - L[r, j1] - L[r, js])
            if k > 0:  # x_0 is fixed: its stationarity is left out
                for j in range(n):
                    t = 0.0
                    for cc in range(nc):
                        t += L[r, o1 + k * nc + cc] * C[rC, k, cc, j]
                    dual = _amax(dual, gx[r, k, j] + abp[r, k, j] + t - pi[r, k - 1, j])
        for cc in range(ncN):
            j1, js = oN + cc, osN + cc
            a = 0.0
            for j in range(n):
                a += CN[rN, cc, j] * x[r, N, j]
            p = a - T[r, js] + T[r, j1] - eN[reN, cc]
            pN[r, cc] = p
            prim = _amax(prim, p * M[r, j1])
            sp = _amax(sp, T[r, js])
            dual = _amax(dual, psiN[cc] - L[r, j1] - L[r, js])
        for j in range(n):
            t = 0.0
            for cc in range(ncN):
                t += L[r, oN + cc] * CN[rN, cc, j]
            dual = _amax(dual, gN[r, j] - pi[r, N - 1, j] + t)
        stats[r, 0], stats[r, 1], stats[r, 2], stats[r, 3] = prim, dual, sp, sd


def _update(X: np.ndarray, D: np.ndarray, alpha: np.ndarray, done: np.ndarray) -> None:  # pragma: no cover
    """X (B, k) += alpha D in place on the rows that are not ``done`` (those keep their iterate, also
    where their step is not finite)."""
    for r in range(X.shape[0]):
        if not done[r]:
            a = alpha[r]
            for j in range(X.shape[1]):
                X[r, j] += a * D[r, j]


@functools.cache
def kernels() -> tuple[Any, Any, Any, Any, Any]:
    """(step, pre, post, resid, update) compiled on first use for their one signature each (any strides)."""
    f8, b1 = numba.float64, numba.boolean
    d1, d2, d3, d4, o1 = f8[:], f8[:, :], f8[:, :, :], f8[:, :, :, :], f8[::1]
    jit = functools.partial(numba.njit, cache=True, nogil=True)
    step = jit(numba.void(d2, d2, d2, d2, d2, o1, o1, b1))(_step)
    pre_sig = numba.void(d2, d2, d2, d2, d2, d3, d3, d3, d2, d3, d3, d2, d3, d4, d4, d3, d1, d1, d2, d3, d3, d2, d3, d2)
    pre = jit(pre_sig)(_pre)
    post = jit(numba.void(d2, d2, d2, d3, d3, d3, d2, d3, d2, d3, d3, d4, d4, d3, d2, d2))(_post)
    resid_sig = numba.void(
        d3, d3, d3, d3, d3, d2, d3, d3, d3, d2, d2, d2, d3, d3, d3, d4, d4, d3, d3, d2, d1, d1, d3, d3, d3, d3, d2,
        f8[:, ::1],
    )  # fmt: skip
    update = jit(numba.void(f8[:, ::1], d2, o1, numba.boolean[::1]))(_update)
    return step, pre, post, jit(resid_sig)(_resid), update
