"""Compiled kernels of the interior point's elementwise work on the host (CPU float64; Numba).

:func:`torch_mpcrl.qp.solve_ocp` keeps the slacks, multipliers and masks of its inequality families
packed side by side, (B, K) tensors T, L, M (:func:`torch_mpcrl.qp.ocp_interior._pack`). Its ratio
test (the largest step in (0, 1] that keeps every masked slack and multiplier nonnegative) and the mean
complementarity at that step are a dozen small torch operations each; :func:`step` does both in one
pass over the rows. It computes what the torch path (``ocp_interior._max_step`` and ``_mu``) computes,
to rounding (the sums in another order): tests/test_ocp_interior_host.py compares the two, and
solve_ocp with and without the kernel.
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
        for j in range(K):
            if M[r, j] > 0.0:
                d = dT[r, j]
                if d < 0.0:
                    q = -T[r, j] / min(d, -1e-300)
                    if q != q:
                        nan = True
                    elif q < a:
                        a = q
                d = dL[r, j]
                if d < 0.0:
                    q = -L[r, j] / min(d, -1e-300)
                    if q != q:
                        nan = True
                    elif q < a:
                        a = q
        alpha[r] = np.nan if nan else a
        if with_mu:
            a = alpha[r]
            s, c = 0.0, 0.0
            for j in range(K):
                m = M[r, j]
                s += m * (T[r, j] + a * dT[r, j]) * (L[r, j] + a * dL[r, j])
                c += m
            mu[r] = s / max(c, 1.0)


@functools.cache
def kernels() -> Any:
    """The step kernel compiled on first use for its one signature (any strides)."""
    f8 = numba.float64
    data2, out1 = f8[:, :], f8[::1]
    sig = numba.void(data2, data2, data2, data2, data2, out1, out1, numba.boolean)
    return numba.njit(sig, cache=True, nogil=True)(_step)
