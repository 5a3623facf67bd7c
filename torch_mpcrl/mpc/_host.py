"""Compiled kernels of FixedThetaMPC's host path (few rows on the CPU; Numba).

The host path solves the reduced QP of each row on its warm-started active set in
NumPy (:meth:`torch_mpcrl.mpc.fixed._solve_rows`); these kernels do the parts
whose NumPy form costs more in per-call overhead and temporaries than in arithmetic:
the envelope statistics of the solution with the value and d value / d theta, and
the batched matrix-vector products of the active-set correction. They compute what
:func:`torch_mpcrl.mpc.sensitivity._envelope_statistics` and ``torch.bmm`` compute (to rounding;
tests/test_structured.py compares the host and torch paths at 1e-12).
"""

from __future__ import annotations

import numba
import numpy as np

__all__: list[str] = []


@numba.njit(cache=True, nogil=True)
def statistics(
    xi: np.ndarray,
    W: np.ndarray,
    z_ref: np.ndarray,
    P: np.ndarray,
    x_ref: np.ndarray,  # pragma: no cover
    cw: np.ndarray,
    disc_N: np.ndarray,
    disc_last: float,
    n: int,
    m: int,
    nx: int,
    J: np.ndarray,
    stats: np.ndarray,
    value: np.ndarray,
    grad: np.ndarray,
) -> None:
    """Envelope statistics (R, O) of the solutions xi (R, n_xi), the values (R,) and, if J
    (R, O, p) has rows, d value / d theta = statistics . J (R, p), written into the outputs.

    The statistics are d (5a) / d (W, z_ref, P, x_ref, V0) at xi, flattened as in
    :func:`torch_mpcrl.mpc.sensitivity._envelope_statistics`: sum_k gamma^k z~_k z~_k' (z~_k =
    z_k - z_ref), -2 W sum_k gamma^k z~_k, gamma^N e e' (e = x_N - x_ref), -2 P gamma^N e, 1.
    """
    R, N, nz = xi.shape[0], disc_N.shape[0], n + m
    z = np.empty(nz)
    s1 = np.empty(nz)
    e = np.empty(n)
    for r in range(R):
        o = stats[r]
        o[:] = 0.0
        s1[:] = 0.0
        for k in range(N):
            for i in range(n):
                z[i] = xi[r, k * n + i] - z_ref[r, i]
            for i in range(m):
                z[n + i] = xi[r, nx + k * m + i] - z_ref[r, n + i]
            w = disc_N[k]
            for i in range(nz):
                s1[i] += w * z[i]
                zi = z[i] * w
                for j in range(nz):
                    o[i * nz + j] += zi * z[j]
        b = nz * nz
        for i in range(nz):
            acc = 0.0
            for j in range(nz):
                acc += W[r, i, j] * s1[j]
            o[b + i] = -2.0 * acc
        b += nz
        for i in range(n):
            e[i] = xi[r, N * n + i] - x_ref[r, i]
        for i in range(n):
            for j in range(n):
                o[b + i * n + j] = disc_last * e[i] * e[j]
        b += n * n
        for i in range(n):
            acc = 0.0
            for j in range(n):
                acc += P[r, i, j] * (disc_last * e[j])
            o[b + i] = -2.0 * acc
        o[b + n] = 1.0
        v = 0.0
        for i in range(o.shape[0]):
            v += o[i] * cw[r, i]
        value[r] = v
        if J.shape[0]:
            g = grad[r]
            g[:] = 0.0
            for i in range(o.shape[0]):  # J's rows are contiguous
                oi = o[i]
                if oi != 0.0:
                    for c in range(J.shape[2]):
                        g[c] += oi * J[r, i, c]


@numba.njit(cache=True, nogil=True)
def subtract_bmv(y: np.ndarray, A: np.ndarray, x: np.ndarray) -> None:  # pragma: no cover
    """y (R, a) -= A (R, a, K) @ x (R, K), in place (the active-set correction)."""
    K = A.shape[2]
    for r in range(y.shape[0]):
        if K == 1:  # the common case: one active constraint
            w = x[r, 0]
            for i in range(A.shape[1]):
                y[r, i] -= A[r, i, 0] * w
        else:
            for i in range(A.shape[1]):
                acc = 0.0
                for c in range(K):
                    acc += A[r, i, c] * x[r, c]
                y[r, i] -= acc
